"""sd_notify: real AF_UNIX datagram sockets (filesystem and abstract), exact payloads."""

from __future__ import annotations

import itertools
import os
import socket
import struct
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from implementd.io.sd_notify import (
    SdNotifier,
    parse_notify_socket,
    watchdog_interval,
    watchdog_timeout,
)

_ENV = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    # The test run itself may live under systemd (CI in a unit): never notify the real manager.
    for name in _ENV:
        monkeypatch.delenv(name, raising=False)


def _server(address: str | bytes) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(2.0)
    return sock


@pytest.fixture
def path_server(tmp_path: Path) -> Iterator[tuple[socket.socket, Path]]:
    path = tmp_path / "notify"
    sock = _server(str(path))
    yield sock, path
    sock.close()


@pytest.fixture
def abstract_server() -> Iterator[tuple[socket.socket, str]]:
    name = f"implementd-test/{uuid.uuid4().hex}"
    sock = _server("\0" + name)
    yield sock, name
    sock.close()


def _drain(sock: socket.socket) -> list[bytes]:
    got: list[bytes] = []
    sock.setblocking(False)
    try:
        while True:
            got.append(sock.recv(4096))
    except BlockingIOError:
        pass
    finally:
        sock.settimeout(2.0)
    return got


# -- addresses and environment -----------------------------------------------------------------


def test_parse_notify_socket_forms() -> None:
    assert parse_notify_socket("/run/systemd/notify") == b"/run/systemd/notify"
    assert parse_notify_socket("@/org/freedesktop/systemd1/notify") == (
        b"\0/org/freedesktop/systemd1/notify"
    )
    assert parse_notify_socket(None) is None
    assert parse_notify_socket("") is None
    assert parse_notify_socket("run/systemd/notify") is None  # relative
    assert parse_notify_socket("vsock:2:1234") is None
    assert parse_notify_socket("@") is None
    assert parse_notify_socket("/" + "x" * 106) == b"/" + b"x" * 106  # 107 bytes + NUL fits
    assert parse_notify_socket("/" + "x" * 107) is None
    assert parse_notify_socket("@" + "x" * 107) == b"\0" + b"x" * 107
    assert parse_notify_socket("@" + "x" * 108) is None


@pytest.mark.parametrize(
    ("usec", "pid", "expected"),
    [
        ("2000000", None, 1.0),
        ("2000000", "self", 1.0),
        ("2000000", "other", None),
        ("2000000", "garbage", None),
        ("500000", None, 0.25),
        ("1", None, 0.5e-6),
        ("0", None, None),
        ("-2000000", None, None),
        ("2s", None, None),
        ("", None, None),
        ("18446744073709551615", None, None),  # USEC_INFINITY
    ],
)
def test_watchdog_interval_parsing(usec: str, pid: str | None, expected: float | None) -> None:
    environ = {"WATCHDOG_USEC": usec}
    me = 4242
    if pid == "self":
        environ["WATCHDOG_PID"] = str(me)
    elif pid == "other":
        environ["WATCHDOG_PID"] = str(me + 1)
    elif pid is not None:
        environ["WATCHDOG_PID"] = pid
    got = watchdog_interval(environ, pid=me)
    if expected is None:
        assert got is None
        assert watchdog_timeout(environ, pid=me) is None
    else:
        assert got == pytest.approx(expected, rel=1e-12)
        assert watchdog_timeout(environ, pid=me) == pytest.approx(2 * expected, rel=1e-12)


def test_watchdog_interval_defaults_to_process_environment(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    assert watchdog_interval() is None
    monkeypatch.setenv("WATCHDOG_USEC", "3000000")
    assert watchdog_interval() == pytest.approx(1.5)
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert watchdog_interval() == pytest.approx(1.5)
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
    assert watchdog_interval() is None


# -- no socket: no-op --------------------------------------------------------------------------


def test_unset_notify_socket_is_a_noop(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")  # a watchdog with nowhere to send is off
    with structlog.testing.capture_logs() as logs:
        notifier = SdNotifier.from_environment()
        assert not notifier.enabled
        assert notifier.watchdog_interval() is None
        assert notifier.watchdog_timeout() is None
        assert notifier.ready(status="mode=INIT") is False
        assert notifier.status("mode=READY") is False
        assert notifier.watchdog() is False
        assert notifier.watchdog_tick(0.0) is False
        assert notifier.stopping() is False
        assert notifier.notify("FOO=1") is False
    stats = notifier.stats
    assert (stats.sent, stats.failed, stats.rejected, stats.watchdog_pings) == (0, 0, 0, 0)
    assert [e for e in logs if e["log_level"] != "debug"] == []


@pytest.mark.parametrize("value", ["relative/notify", "vsock:2:1234", "@"])
def test_unsupported_address_disables_with_one_warning(
    monkeypatch: pytest.MonkeyPatch, value: str
) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", value)
    with structlog.testing.capture_logs() as logs:
        notifier = SdNotifier.from_environment()
        assert notifier.ready() is False
        assert notifier.ready() is False
    assert not notifier.enabled
    warnings = [e for e in logs if e["log_level"] == "warning"]
    assert [e["event"] for e in warnings] == ["sd_notify_socket_unsupported"]
    assert warnings[0]["notify_socket"] == value


# -- exact datagrams ---------------------------------------------------------------------------


def test_path_socket_exact_datagrams(
    monkeypatch: pytest.MonkeyPatch, path_server: tuple[socket.socket, Path]
) -> None:
    server, path = path_server
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    notifier = SdNotifier.from_environment()
    assert notifier.enabled
    assert notifier.ready(status="mode=INIT law=backstepping") is True
    assert server.recv(4096) == b"READY=1\nSTATUS=mode=INIT law=backstepping\n"
    assert notifier.status("mode=READY") is True
    assert server.recv(4096) == b"STATUS=mode=READY\n"
    assert notifier.status("mode=READY") is False  # unchanged: not re-sent
    assert notifier.status("mode=ENGAGED") is True
    assert server.recv(4096) == b"STATUS=mode=ENGAGED\n"
    assert notifier.stopping(status="stopping: letting go") is True
    assert server.recv(4096) == b"STOPPING=1\nSTATUS=stopping: letting go\n"
    assert notifier.stopping() is True
    assert server.recv(4096) == b"STOPPING=1\n"
    assert notifier.notify("EXTEND_TIMEOUT_USEC=5000000") is True
    assert server.recv(4096) == b"EXTEND_TIMEOUT_USEC=5000000\n"
    assert notifier.reloading(123456789) is True
    assert server.recv(4096) == b"RELOADING=1\nMONOTONIC_USEC=123456789\n"
    assert _drain(server) == []
    assert notifier.stats.sent == 7
    assert notifier.stats.failed == 0


def test_abstract_socket_exact_datagrams(
    monkeypatch: pytest.MonkeyPatch, abstract_server: tuple[socket.socket, str]
) -> None:
    server, name = abstract_server
    monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    notifier = SdNotifier.from_environment()
    assert notifier.watchdog_interval() == pytest.approx(1.0)
    assert notifier.watchdog_timeout() == pytest.approx(2.0)
    assert notifier.ready() is True
    assert server.recv(4096) == b"READY=1\n"
    assert notifier.watchdog_tick(10.0) is True
    assert server.recv(4096) == b"WATCHDOG=1\n"
    assert notifier.stats.watchdog_pings == 1


def test_datagram_carries_our_pid(
    monkeypatch: pytest.MonkeyPatch, path_server: tuple[socket.socket, Path]
) -> None:
    # The manager attributes a message to the unit by the sender's credentials.
    server, path = path_server
    server.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    assert SdNotifier.from_environment().ready() is True
    data, ancillary, _, _ = server.recvmsg(4096, socket.CMSG_SPACE(struct.calcsize("3i")))
    assert data == b"READY=1\n"
    creds = [
        struct.unpack("3i", payload[: struct.calcsize("3i")])
        for level, kind, payload in ancillary
        if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS
    ]
    assert creds == [(os.getpid(), os.getuid(), os.getgid())]


def test_newlines_cannot_inject_assignments(
    monkeypatch: pytest.MonkeyPatch, path_server: tuple[socket.socket, Path]
) -> None:
    server, path = path_server
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    notifier = SdNotifier.from_environment()
    assert notifier.status("mode=FAULT\nREADY=1\r\nWATCHDOG=trigger\0") is True
    assert server.recv(4096) == b"STATUS=mode=FAULT READY=1 WATCHDOG=trigger\n"


@pytest.mark.parametrize("assignment", ["READY", "ready=1", "=1", "MY KEY=1", "1KEY=1"])
def test_malformed_assignment_rejected(
    monkeypatch: pytest.MonkeyPatch, path_server: tuple[socket.socket, Path], assignment: str
) -> None:
    server, path = path_server
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    notifier = SdNotifier.from_environment()
    assert notifier.notify("STATUS=ok", assignment) is False
    assert _drain(server) == []
    assert notifier.stats.rejected == 1
    assert notifier.stats.sent == 0


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(text=st.text(st.characters(exclude_categories=["Cs"]), max_size=200))
def test_status_is_always_one_assignment(
    path_server: tuple[socket.socket, Path], text: str
) -> None:
    server, path = path_server
    notifier = SdNotifier(parse_notify_socket(str(path)))
    assert notifier.status(text) is True
    payload = server.recv(65536).decode("utf-8")
    assert payload.startswith("STATUS=")
    assert payload.endswith("\n")
    assert payload.count("\n") == 1
    assert "\r" not in payload
    assert "\0" not in payload
    body = payload[len("STATUS=") : -1]
    # Line breaks become spaces, NUL goes; every other character survives, in order.
    dropped = str.maketrans("", "", "\r\n\0 ")
    assert body.translate(dropped) == text.translate(dropped)
    notifier.close()


# -- watchdog pacing ---------------------------------------------------------------------------


def test_watchdog_tick_paced_to_half_the_timeout(
    path_server: tuple[socket.socket, Path],
) -> None:
    server, path = path_server
    notifier = SdNotifier(parse_notify_socket(str(path)), watchdog_usec=2_000_000)
    assert notifier.watchdog_interval() == pytest.approx(1.0)
    sent_at = [
        t
        for t in (100.0, 100.02, 100.5, 100.999, 101.0, 101.02, 102.7, 103.0, 103.7)
        if notifier.watchdog_tick(t)
    ]
    assert sent_at == [100.0, 101.0, 102.7, 103.7]
    assert _drain(server) == [b"WATCHDOG=1\n"] * 4


@settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    usec=st.integers(min_value=10_000, max_value=10_000_000),
    steps=st.lists(st.floats(min_value=0.0, max_value=0.5), min_size=1, max_size=200),
)
def test_watchdog_tick_property(
    path_server: tuple[socket.socket, Path], usec: int, steps: list[float]
) -> None:
    server, path = path_server
    notifier = SdNotifier(parse_notify_socket(str(path)), watchdog_usec=usec)
    interval = usec / 2e6
    now = 50.0
    pings: list[float] = []
    received = 0
    for step in steps:
        now += step
        due = not pings or now >= pings[-1] + interval
        assert notifier.watchdog_tick(now) is due
        if due:
            pings.append(now)
        received += len(_drain(server))  # keep the queue empty: EAGAIN is another test
    # Never faster than the interval; the first tick always pings.
    assert pings[0] == 50.0 + steps[0]
    assert all(b - a >= interval for a, b in itertools.pairwise(pings))
    assert received == len(pings) == notifier.stats.watchdog_pings
    assert notifier.stats.failed == 0
    notifier.close()


def test_watchdog_off_without_usec(path_server: tuple[socket.socket, Path]) -> None:
    server, path = path_server
    notifier = SdNotifier(parse_notify_socket(str(path)))
    assert notifier.watchdog_interval() is None
    assert notifier.watchdog_tick(0.0) is False
    assert notifier.watchdog() is False
    assert _drain(server) == []


def test_watchdog_for_another_pid_is_off(
    monkeypatch: pytest.MonkeyPatch, path_server: tuple[socket.socket, Path]
) -> None:
    server, path = path_server
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
    notifier = SdNotifier.from_environment()
    assert notifier.enabled
    assert notifier.watchdog_interval() is None
    assert notifier.watchdog_tick(0.0) is False
    assert notifier.ready() is True  # notifications still go out, only the keep-alive is off
    assert _drain(server) == [b"READY=1\n"]


# -- failures: counted, logged sparingly, never raised -----------------------------------------


def test_socket_gone_is_counted_and_recovers(tmp_path: Path) -> None:
    path = tmp_path / "notify"
    server = _server(str(path))
    notifier = SdNotifier(parse_notify_socket(str(path)), watchdog_usec=1_000_000)
    assert notifier.ready() is True
    server.close()
    path.unlink()
    with structlog.testing.capture_logs() as logs:
        results = [notifier.watchdog() for _ in range(10)]
        assert notifier.status("mode=READY") is False
    assert results == [False] * 10
    stats = notifier.stats
    assert stats.failed == 11
    assert stats.sent == 1
    assert stats.last_error is not None
    assert stats.last_error.startswith("ENOENT")
    # Logged on the 1st, 2nd, 4th and 8th failure of the streak only.
    assert [e["streak"] for e in logs if e["event"] == "sd_notify_send_failed"] == [1, 2, 4, 8]
    # The manager re-creates its socket (daemon-reexec): the next send reaches it.
    server = _server(str(path))
    try:
        with structlog.testing.capture_logs() as logs:
            assert notifier.status("mode=READY") is True
        assert server.recv(4096) == b"STATUS=mode=READY\n"
        assert [e["event"] for e in logs] == ["sd_notify_send_recovered"]
        assert logs[0]["after_failures"] == 11
    finally:
        server.close()


def test_socket_without_reader_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "notify"
    server = _server(str(path))
    server.close()  # the path stays, nobody listens: ECONNREFUSED
    notifier = SdNotifier(parse_notify_socket(str(path)))
    assert notifier.ready() is False
    assert notifier.stats.last_error is not None
    assert notifier.stats.last_error.startswith("ECONNREFUSED")


def test_failed_watchdog_ping_retried_sooner(tmp_path: Path) -> None:
    path = tmp_path / "notify"
    notifier = SdNotifier(parse_notify_socket(str(path)), watchdog_usec=2_000_000)
    assert notifier.watchdog_tick(0.0) is False  # nobody there yet
    server = _server(str(path))
    try:
        assert notifier.watchdog_tick(0.2) is False  # retry not before a quarter interval
        assert notifier.watchdog_tick(0.25) is True
        assert notifier.watchdog_tick(1.0) is False
        assert notifier.watchdog_tick(1.25) is True
        assert _drain(server) == [b"WATCHDOG=1\n"] * 2
    finally:
        server.close()


def test_full_queue_never_blocks(tmp_path: Path) -> None:
    # A manager that stops reading: sends fail with EAGAIN instead of blocking the loop.
    path = tmp_path / "notify"
    server = _server(str(path))
    try:
        notifier = SdNotifier(parse_notify_socket(str(path)), watchdog_usec=1_000_000)
        started = time.monotonic()
        results = [notifier.watchdog() for _ in range(5000)]
        elapsed = time.monotonic() - started
        assert elapsed < 2.0
        assert False in results
        assert notifier.stats.failed == results.count(False)
        assert notifier.stats.sent == results.count(True) > 0
        assert notifier.stats.last_error is not None
        assert notifier.stats.last_error.startswith("EAGAIN")
        assert len(_drain(server)) == notifier.stats.sent
    finally:
        server.close()


def test_close_makes_later_calls_noops(path_server: tuple[socket.socket, Path]) -> None:
    server, path = path_server
    with SdNotifier(parse_notify_socket(str(path)), watchdog_usec=1_000_000) as notifier:
        assert notifier.ready() is True
    assert not notifier.enabled
    assert notifier.watchdog_interval() is None
    assert notifier.watchdog_tick(5.0) is False
    assert notifier.stopping() is False
    notifier.close()  # idempotent
    assert _drain(server) == [b"READY=1\n"]


# -- the real control loop ---------------------------------------------------------------------


@pytest.mark.integration
def test_paced_by_the_daemon_control_loop(tmp_path: Path) -> None:
    """The wiring the daemon uses: READY from on_ready, WATCHDOG from each tick, STOPPING.

    Runs the real Daemon (python-can's virtual bus, a pty for GNSS) for ~1.5 s with a 0.4 s
    watchdog; one tick blocks the loop for 0.6 s, as a hang would, and the pings must stop for
    longer than the timeout there -- which is what lets systemd restart a hung daemon.
    """
    import asyncio
    import pty

    from implementd.formats.config import load_config
    from implementd.io.daemon import Daemon

    root = Path(__file__).resolve().parents[1]
    master, slave = pty.openpty()
    try:
        text = (root / "config" / "implementd.toml").read_text()
        text = text.replace('interface = "socketcan"', 'interface = "virtual"')
        text = text.replace('"../dbc/implementd.dbc"', f'"{root / "dbc" / "implementd.dbc"}"')
        text = text.replace('"/dev/ttyUSB0"', f'"{os.ttyname(slave)}"')
        text = text.replace('socket = "/run/implementd/control.sock"', 'socket = ""')
        config_file = tmp_path / "implementd.toml"
        config_file.write_text(text)
        server = _server(str(tmp_path / "notify"))
        server.setblocking(False)
        notifier = SdNotifier(parse_notify_socket(str(tmp_path / "notify")), watchdog_usec=400_000)
        daemon = Daemon(load_config(config_file))
        received: list[tuple[float, bytes]] = []
        hung = False

        def collect() -> None:
            while True:
                try:
                    received.append((time.monotonic(), server.recv(4096)))
                except BlockingIOError:
                    return

        def on_tick(_: object) -> None:
            nonlocal hung
            notifier.watchdog_tick(daemon.clock())
            collect()
            if not hung and daemon.stats.ticks == 25:
                hung = True
                time.sleep(0.6)  # the loop is stuck: no tick, so no ping

        def ready() -> None:
            notifier.ready(status=f"mode={daemon.core.mode.value}")

        daemon.on_ready(ready)
        daemon.on_tick(on_tick)

        async def main() -> None:
            async def stop_later() -> None:
                await asyncio.sleep(1.5)
                notifier.stopping()
                daemon.stop()

            stopper = asyncio.create_task(stop_later())
            await daemon.run()
            await stopper

        asyncio.run(main())
        collect()
        server.close()
    finally:
        os.close(master)
        os.close(slave)
    payloads = [payload for _, payload in received]
    assert payloads[0] == b"READY=1\nSTATUS=mode=standby\n"
    assert payloads[-1] == b"STOPPING=1\n"
    pings = [at for at, payload in received if payload == b"WATCHDOG=1\n"]
    assert payloads[1:-1] == [b"WATCHDOG=1\n"] * len(pings)
    gaps = [b - a for a, b in itertools.pairwise(pings)]
    assert len(pings) >= 4
    # Paced: never faster than half the timeout (minus receive-timestamp jitter) ...
    assert min(gaps) >= 0.2 - 0.02
    # ... and the 0.6 s hang shows as a silence longer than the 0.4 s timeout.
    assert max(gaps) >= 0.6
    assert sorted(gaps)[-2] < 0.6  # only there (a loaded machine may still stretch the others)
    assert notifier.stats.failed == 0
