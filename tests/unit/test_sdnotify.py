"""edge.service.sdnotify against real AF_UNIX datagram sockets (path and abstract namespace)."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from edge.service.sdnotify import (
    Notifier,
    NotifyError,
    format_message,
    socket_address,
    watchdog_period_s,
)


@pytest.fixture
def path_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(2.0)
    yield s, path
    s.close()


@pytest.fixture
def abstract_socket() -> Iterator[tuple[socket.socket, str]]:
    name = f"kinefuse-test-{os.getpid()}-{id(object())}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(b"\0" + name.encode())
    s.settimeout(2.0)
    yield s, "@" + name
    s.close()


def test_address_forms() -> None:
    assert socket_address("/run/systemd/notify") == "/run/systemd/notify"
    assert socket_address("@abc") == b"\0abc"
    with pytest.raises(NotifyError, match="relative"):
        socket_address("relative")


def test_format_message_flattens_newlines() -> None:
    assert format_message({"READY": 1, "STATUS": "a\nb"}) == b"READY=1\nSTATUS=a b"


def test_not_under_systemd_is_a_noop() -> None:
    n = Notifier(env={})
    assert not n.enabled
    assert n.ready("x") is False and n.watchdog() is False
    assert not n.ready_sent


def test_ready_watchdog_status_over_a_path_socket(path_socket: tuple[socket.socket, str]) -> None:
    server, path = path_socket
    n = Notifier(env={"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("recording 5 imu + camera")
    assert server.recv(4096) == b"READY=1\nSTATUS=recording 5 imu + camera"
    assert n.ready("again")  # READY is sent once only
    assert server.recv(4096) == b"STATUS=again"
    assert n.watchdog()
    assert server.recv(4096) == b"WATCHDOG=1"
    assert n.stopping("bye")
    assert server.recv(4096) == b"STOPPING=1\nSTATUS=bye"
    n.close()


def test_abstract_namespace(abstract_socket: tuple[socket.socket, str]) -> None:
    server, name = abstract_socket
    n = Notifier(env={"NOTIFY_SOCKET": name})
    assert n.status("hello")
    assert server.recv(4096) == b"STATUS=hello"
    n.close()


def test_vanished_manager_raises_oserror(tmp_path: Path) -> None:
    n = Notifier(env={"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    with pytest.raises(OSError):
        n.watchdog()
    n.close()


def test_watchdog_period() -> None:
    assert watchdog_period_s({}) is None
    assert watchdog_period_s({"WATCHDOG_USEC": "10000000"}) == 10.0
    assert watchdog_period_s({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}) is None
    me = str(os.getpid())
    assert watchdog_period_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": me}) == 2.0
    assert watchdog_period_s({"WATCHDOG_USEC": "junk"}) is None
