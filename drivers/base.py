"""One driver protocol, many backends (DESIGN.md): ``open()``, ``read(timeout)``, idempotent
``close()``, context manager, an ``info`` string and a queue of :class:`DriverEvent`.

Backends are chosen by URI through :mod:`drivers.registry`.
"""

from __future__ import annotations

import threading
from collections import deque
from types import TracebackType
from typing import Generic, Self, TypeVar

from edge.types import DriverEvent, Frame, ImuSample

T = TypeVar("T")


class Driver(Generic[T]):
    """Base class: subclasses implement ``_open``, ``_read`` and ``_close``."""

    #: URI scheme(s) served by this backend, for error messages and docs.
    schemes: tuple[str, ...] = ()

    def __init__(self, uri: str) -> None:
        self.uri = uri
        self._opened = False
        self._closed = False
        self._events: deque[DriverEvent] = deque(maxlen=10_000)
        self._events_lock = threading.Lock()

    @property
    def info(self) -> str:
        """One human-readable line naming the device."""
        return self.uri

    def open(self) -> None:
        if self._opened:
            return
        self._open()
        self._opened = True

    def read(self, timeout: float) -> T:
        """Block at most ``timeout`` seconds; see the subclass for what is returned."""
        if not self._opened:
            self.open()
        return self._read(timeout)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._opened:
            self._close()

    def poll_events(self) -> list[DriverEvent]:
        """Events since the last call (connects, drops, reboots, clock fits, ...)."""
        with self._events_lock:
            out = list(self._events)
            self._events.clear()
        return out

    def _emit(self, event: DriverEvent) -> None:
        with self._events_lock:
            self._events.append(event)

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- for subclasses
    def _open(self) -> None:
        raise NotImplementedError

    def _read(self, timeout: float) -> T:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError


class ImuDriver(Driver[list[ImuSample]]):
    """``read(timeout)`` returns the samples that arrived (possibly none), in order."""


class CameraDriver(Driver[Frame | None]):
    """``read(timeout)`` returns the next frame, or None when none came within ``timeout``."""
