"""The time-ordered bus: a bounded reorder window over samples from several devices.

Reader threads deliver each device's samples in that device's order, but devices differ in
latency (a USB serial node's packet arrives a few ms after the sample; a capture dongle delivers a
frame 40-80 ms after its exposure). Downstream (recorder channels, the fusion's IMU integration up
to a frame's time) wants one stream in ``t_sample_ns`` order, so items wait here up to
``window_ns`` of host time and then leave in time order.

An item leaves as soon as every *active* source (one that pushed within the last ``window_ns``)
has delivered something at least as recent (a watermark, so a camera frame waits only for the
IMUs' few ms of latency, not for the whole window), or at the latest once it is ``window_ns`` old
(so an unplugged node holds nothing back for longer than that).

Pure: no threads and no clock. The caller passes ``now_ns`` (host monotonic time) explicitly, so
the ordering rule is tested exactly. Nothing is ever dropped here: an item arriving later than the
window allows (its time is before something already released) leaves at once and is counted as
``late``; when more than ``max_items`` wait, the oldest leave early (``forced``).
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class BusStats:
    pushed: int
    released: int
    late: int  # released out of order because they came after the window closed on them
    forced: int  # released before their window expired because the buffer was full
    waiting: int
    max_waiting: int


class ReorderBuffer(Generic[T]):
    """Holds ``(t_sample_ns, item)`` for up to ``window_ns`` of host time; releases in time order.

    ``window_ns`` >= 0 ns; ``max_items`` >= 1 bounds memory (a stalled consumer cannot make it
    grow without limit). Raises ValueError on bad parameters.
    """

    def __init__(self, window_ns: int, max_items: int = 100_000) -> None:
        if window_ns < 0:
            raise ValueError(f"window_ns must be >= 0, got {window_ns}")
        if max_items < 1:
            raise ValueError(f"max_items must be >= 1, got {max_items}")
        self.window_ns = int(window_ns)
        self.max_items = int(max_items)
        self._heap: list[tuple[int, int, int, T]] = []  # (t_sample, arrival order, t_push, item)
        self._high: dict[str, tuple[int, int]] = {}  # source -> (newest t_sample, its t_push)
        self._order = itertools.count()
        self._last_released_ns: int | None = None
        self._pushed = 0
        self._released = 0
        self._late = 0
        self._forced = 0
        self._max_waiting = 0

    def push(self, t_sample_ns: int, item: T, now_ns: int, source: str = "") -> list[T]:
        """Add one item of ``source``; returns the items that must leave right away (a late one,
        or the oldest when the buffer is full), in order."""
        self._pushed += 1
        prev = self._high.get(source)
        if prev is None or t_sample_ns >= prev[0]:
            self._high[source] = (int(t_sample_ns), int(now_ns))
        else:
            self._high[source] = (prev[0], int(now_ns))
        if self._last_released_ns is not None and t_sample_ns < self._last_released_ns:
            # Its place in the order is already gone; holding it back would only delay it.
            self._late += 1
            self._released += 1
            return [item]
        heapq.heappush(self._heap, (int(t_sample_ns), next(self._order), int(now_ns), item))
        self._max_waiting = max(self._max_waiting, len(self._heap))
        out: list[T] = []
        while len(self._heap) > self.max_items:
            self._forced += 1
            out.append(self._pop())
        return out

    def push_many(self, items: list[tuple[int, T, str]], now_ns: int) -> list[T]:
        """``push(t, item, now_ns, source)`` for each ``(t, item, source)`` in order, in one
        call (the bus pushes every delivery of a 20 ms tick at once); returns what they return,
        concatenated."""
        out: list[T] = []
        high = self._high
        heap = self._heap
        order = self._order
        last = self._last_released_ns
        now = int(now_ns)
        for t_sample_ns, item, source in items:
            prev = high.get(source)
            if prev is None or t_sample_ns >= prev[0]:
                high[source] = (int(t_sample_ns), now)
            else:
                high[source] = (prev[0], now)
            if last is not None and t_sample_ns < last:
                self._late += 1
                self._released += 1
                out.append(item)
                continue
            heapq.heappush(heap, (int(t_sample_ns), next(order), now, item))
            if len(heap) > self._max_waiting:
                self._max_waiting = len(heap)
            if len(heap) > self.max_items:
                self._forced += 1
                out.append(self._pop())
                last = self._last_released_ns
        self._pushed += len(items)
        return out

    def release(self, now_ns: int) -> list[T]:
        """Items that are due at ``now_ns``, in time order: passed by every active source's
        newest sample, or sample time or push time at least ``window_ns`` before ``now_ns``
        (the second so a device whose clock estimate runs ahead cannot hold the others back)."""
        out: list[T] = []
        horizon = now_ns - self.window_ns
        mark = self.watermark_ns(now_ns)
        while self._heap:
            t_sample, _, t_push, _ = self._heap[0]
            if t_sample > mark and t_sample > horizon and t_push > horizon:
                break
            out.append(self._pop())
        return out

    def watermark_ns(self, now_ns: int) -> int:
        """The newest sample time that every active source has reached (-inf-like when none)."""
        horizon = now_ns - self.window_ns
        active = [t for t, pushed in self._high.values() if pushed > horizon]
        return min(active) if active else -(1 << 62)

    def drain(self) -> list[T]:
        """Everything still waiting, in time order (at shutdown)."""
        out = []
        while self._heap:
            out.append(self._pop())
        return out

    def next_due_ns(self) -> int | None:
        """Host time at which the oldest waiting item becomes due (None: nothing waits)."""
        if not self._heap:
            return None
        t_sample, _, t_push, _ = self._heap[0]
        return min(t_sample, t_push) + self.window_ns

    def stats(self) -> BusStats:
        return BusStats(self._pushed, self._released, self._late, self._forced,
                        len(self._heap), self._max_waiting)

    def __len__(self) -> int:
        return len(self._heap)

    def _pop(self) -> T:
        t_sample, _, _, item = heapq.heappop(self._heap)
        if self._last_released_ns is None or t_sample > self._last_released_ns:
            self._last_released_ns = t_sample
        self._released += 1
        return item
