"""systemd's notification protocol (sd_notify(3)) with the standard library only.

A service started with ``Type=notify`` gets ``$NOTIFY_SOCKET``: the path of an ``AF_UNIX``
datagram socket, or, when it starts with ``@``, a name in the Linux abstract namespace (the ``@``
stands for a leading NUL byte). One datagram carries newline-separated ``KEY=VALUE`` assignments:
``READY=1``, ``STOPPING=1``, ``WATCHDOG=1``, ``STATUS=...``. ``$WATCHDOG_USEC`` (and
``$WATCHDOG_PID``) say how often the manager expects ``WATCHDOG=1`` (sd_watchdog_enabled(3):
send at half that period).

Outside systemd (no ``$NOTIFY_SOCKET``) every call is a no-op that returns False, so the service
runs the same way from a terminal.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


class NotifyError(Exception):
    """``$NOTIFY_SOCKET`` is malformed (not an absolute path nor an ``@`` abstract name)."""


def socket_address(value: str) -> str | bytes:
    """``$NOTIFY_SOCKET`` -> an address for ``socket.sendto``; raises NotifyError.

    ``@name`` is the abstract socket ``\\0name``; a path must be absolute. (``vsock:`` addresses
    exist for VMs; a board never gets one, so they are rejected with a message.)
    """
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    raise NotifyError(f"NOTIFY_SOCKET={value!r} is neither an absolute path nor an @abstract name")


def format_message(fields: Mapping[str, str | int]) -> bytes:
    """``{"READY": 1, "STATUS": "ok"}`` -> ``b"READY=1\\nSTATUS=ok"``; newlines inside a value
    would start a new assignment, so they are flattened to spaces (STATUS is one line)."""
    parts = []
    for key, value in fields.items():
        text = str(value).replace("\r", " ").replace("\n", " ")
        parts.append(f"{key}={text}")
    return "\n".join(parts).encode("utf-8")


def watchdog_period_s(env: Mapping[str, str] | None = None) -> float | None:
    """The watchdog timeout systemd asked for (``$WATCHDOG_USEC``, s), or None when the watchdog
    is off or meant for another process (``$WATCHDOG_PID`` names a different PID)."""
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 1e6 if value > 0 else None


class Notifier:
    """Sends notifications to systemd. Thread-safe (one datagram per call).

    ``Notifier()`` reads ``$NOTIFY_SOCKET`` once; ``enabled`` is False outside systemd.
    """

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        raw = env.get("NOTIFY_SOCKET", "")
        self._address: str | bytes | None = socket_address(raw) if raw else None
        self._sock: socket.socket | None = None
        self.ready_sent = False

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def notify(self, **fields: str | int) -> bool:
        """Send one datagram of ``KEY=VALUE`` lines. True if sent, False when not under systemd.

        Raises OSError when the socket exists in the environment but cannot be reached (the
        manager went away): the caller logs it and carries on, it never stops recording.
        """
        if self._address is None or not fields:
            return False
        if self._sock is None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.sendto(format_message(fields), self._address)
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1 (once; later calls only update STATUS)."""
        fields: dict[str, str | int] = {}
        if not self.ready_sent:
            fields["READY"] = 1
        if status is not None:
            fields["STATUS"] = status
        sent = self.notify(**fields)
        self.ready_sent = self.ready_sent or sent
        return sent

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text)

    def stopping(self, status: str | None = None) -> bool:
        fields: dict[str, str | int] = {"STOPPING": 1}
        if status is not None:
            fields["STATUS"] = status
        return self.notify(**fields)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
