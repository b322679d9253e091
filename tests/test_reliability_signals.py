"""Signals, start-up and the control socket's crowd, against ``implementd run`` as a real process.

Issue 10 items 6 and 7. The daemon runs as systemd starts it (a child process, slcan over a
pseudo-terminal to the live vehicle of this process: the rig of test_reliability_process), with
real signals, a real sd_notify datagram socket (``NOTIFY_SOCKET``) and real Unix-socket clients.
Cases that need no vehicle run the daemon on a bus that has no receiver.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import signal
import socket
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path as FilePath
from typing import IO, Any

import pytest
from test_reliability_process import (
    STARTUP,
    Rig,
    _state_config,
    control,
    rig,
    short_dir,
    spawn,
    wait_for_status,
)

pytestmark = pytest.mark.integration


class NotifySink:
    """The service manager's end of sd_notify(3): a datagram socket; what the daemon sent."""

    def __init__(self, path: FilePath) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.setblocking(False)
        self.messages: list[tuple[float, dict[str, str]]] = []

    def read(self) -> list[tuple[float, dict[str, str]]]:
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return self.messages
            fields = dict(
                line.partition("=")[::2] for line in data.decode().splitlines() if "=" in line
            )
            self.messages.append((time.monotonic(), fields))

    def times(self, key: str) -> list[float]:
        return [t for t, fields in self.read() if key in fields]

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def notify(monkeypatch: pytest.MonkeyPatch) -> Iterator[NotifySink]:
    """NOTIFY_SOCKET for the daemons this test starts (they inherit the environment)."""
    sink = NotifySink(short_dir() / "notify")
    monkeypatch.setenv("NOTIFY_SOCKET", str(sink.path))
    yield sink
    sink.close()


def socketcan_config(
    workdir: FilePath, sock: FilePath, channel: str, rate: float = 50.0
) -> FilePath:
    """A daemon configuration with no vehicle (no GNSS receiver, nothing on the bus) on a
    SocketCAN ``channel``, its control socket at ``sock``."""
    config = _state_config(workdir, workdir / "state.json", sock)
    text, n = re.subn(
        r'interface = "virtual"\nchannel = "[^"]*"',
        f'interface = "socketcan"\nchannel = "{channel}"',
        config.read_text(),
    )
    assert n == 1
    config.write_text(text.replace("[control]\n", f"[control]\nrate = {rate}\n", 1))
    return config


async def cli(
    *args: str,
    stdout: int | IO[bytes] = asyncio.subprocess.PIPE,
    stderr: int = asyncio.subprocess.PIPE,
) -> asyncio.subprocess.Process:
    """``python -m implementd.cli ARGS``, its output piped (or to the file given)."""
    return await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "implementd.cli",
        *args,
        stdin=asyncio.subprocess.DEVNULL,
        stdout=stdout,
        stderr=stderr,
    )


def events(log: FilePath, name: str) -> list[dict[str, Any]]:
    found = []
    for line in log.read_text(errors="replace").splitlines():
        with contextlib.suppress(ValueError):
            event = json.loads(line)
            if isinstance(event, dict) and event.get("event") == name:
                found.append(event)
    return found


def let_go_checks(frames: list[tuple[float, bool, float]], sent: float) -> tuple[int, int]:
    """(enabled frames after the signal before the first disabled one, disabled ones after).

    At most the tick under way goes out enabled; a loaded machine lets the daemon write several
    frames before this process reads them (one read, one time stamp): as many as it ever did in
    one read in the 1.5 s before the signal, a baseline of the same run, may precede it.
    """
    after = [f for f in frames if f[0] >= sent]
    assert after, "no frame after the signal"
    first_off = next((i for i, f in enumerate(after) if not f[1]), None)
    assert first_off is not None, f"no disabled frame after the signal: {after[-5:]}"
    assert not any(enabled for _, enabled, _ in after[first_off:])
    behind = max(Counter(t for t, _, _ in frames if sent - 1.5 <= t < sent).values(), default=1)
    assert first_off <= max(1, behind), (after[:5], behind)
    return first_off, len(after) - first_off


# -- signals ---------------------------------------------------------------------------------------


async def terminate(r: Rig) -> dict[str, Any]:
    """SIGTERM to the rig's daemon, its exit awaited: ``code``, every set-point on the wire
    (``frames``), the signal's time (``stop``), the ``socket`` and ``log`` paths."""
    r.wire.drain()
    stop = time.monotonic()
    r.process.send_signal(signal.SIGTERM)
    code = await asyncio.wait_for(r.process.wait(), 10.0)
    await asyncio.sleep(0.2)
    r.wire.drain()
    return {
        "code": code,
        "frames": list(r.wire.setpoints),
        "stop": stop,
        "socket": r.socket,
        "log": r.log,
    }


def test_sighup_while_engaged_reloads_presets_and_keeps_steering(notify: NotifySink) -> None:
    """Before: SIGHUP killed the engaged daemon at once (exit 129: the last frame enabled, no
    disabled frame, nothing logged, the socket file left). Now it reloads the presets (a new
    one is offered), names what needs a restart (a changed control rate, not applied) and goes
    on steering; a SIGTERM afterwards still lets go and removes the socket."""
    workdir = short_dir()

    async def main() -> dict[str, Any]:
        async with rig(workdir) as r:
            await asyncio.sleep(1.0)
            assert r.wire.setpoints[-1][1], "not steering before the signal"
            presets = workdir / "implements"
            presets.mkdir()
            (presets / "hup-hoe.toml").write_text(
                'name = "hup-hoe"\ndescription = "added before SIGHUP"\nts = -1.0\nty = 0.0\n'
            )
            config = workdir / "implementd.toml"
            text, n = re.subn(r"(?m)^rate = 50\.0$", "rate = 40.0", config.read_text())
            assert n == 1
            config.write_text(text + "\n[logging]\nsummary_interval = 2.0\n")
            r.wire.drain()
            sent = time.monotonic()
            r.process.send_signal(signal.SIGHUP)
            await asyncio.sleep(1.5)
            r.wire.drain()
            assert r.process.returncode is None, "the daemon died of SIGHUP"
            status = await control(r.socket, {"cmd": "status"})
            listed = await control(r.socket, {"cmd": "presets"})
            after = [f for f in r.wire.setpoints if f[0] >= sent]
            # and a stop afterwards is still a let-go
            return {
                "status": status,
                "presets": listed,
                "after": after,
                "sent": sent,
                **await terminate(r),
            }

    out = asyncio.run(main())
    after = out["after"]
    print(f"observed: SIGHUP while engaged, {len(after)} set-points in the 1.5 s after it")
    assert out["status"]["mode"] == "engaged", out["status"]
    assert len(after) >= 10
    assert all(enabled for _, enabled, _ in after), "steering let go at a reload"
    assert "hup-hoe" in {p["name"] for p in out["presets"]["presets"]}
    restart = events(out["log"], "reload_needs_restart")
    assert [e["sections"] for e in restart] == [["control"]], restart
    reloading = [t for t in notify.times("RELOADING") if t >= out["sent"]]
    ready_again = [t for t in notify.times("READY") if reloading and t > reloading[0]]
    assert reloading, notify.messages
    assert ready_again, notify.messages
    assert out["code"] == 0
    let_go_checks(out["frames"], out["stop"])
    assert not out["socket"].exists(), "control socket file left behind"


@pytest.mark.parametrize(
    "signum", [signal.SIGTERM, signal.SIGINT, signal.SIGQUIT], ids=lambda s: s.name
)
def test_stop_signals_let_go_notify_and_remove_the_socket(
    notify: NotifySink, signum: signal.Signals
) -> None:
    """SIGTERM, SIGINT and SIGQUIT while engaged: STOPPING=1, disabled frames at the measured
    angle before the bus closes, exit 0, the socket file removed (before: SIGQUIT dumped core,
    exit 131, the last frame enabled)."""
    workdir = short_dir()

    async def main() -> tuple[float, list[tuple[float, bool, float]], int, FilePath]:
        async with rig(workdir) as r:
            await asyncio.sleep(1.0)
            assert r.wire.setpoints[-1][1], "not steering before the signal"
            r.wire.drain()
            sent = time.monotonic()
            r.process.send_signal(signum)
            code = await asyncio.wait_for(r.process.wait(), 10.0)
            await asyncio.sleep(0.2)
            r.wire.drain()
            return sent, list(r.wire.setpoints), code, r.socket

    sent, frames, code, sock = asyncio.run(main())
    enabled_first, disabled = let_go_checks(frames, sent)
    print(f"observed: {signum.name}, {enabled_first} enabled then {disabled} disabled, exit {code}")
    assert code == 0
    assert disabled >= 3
    assert notify.times("READY"), notify.messages
    assert [t for t in notify.times("STOPPING") if t >= sent], notify.messages
    assert not sock.exists(), "control socket file left behind"


@pytest.mark.parametrize(
    "signum",
    [int(signal.SIGUSR1), int(signal.SIGALRM), signal.SIGRTMIN + 2],
    ids=["SIGUSR1", "SIGALRM", "SIGRTMIN+2"],
)
def test_signals_that_would_kill_by_default_are_logged_and_ignored(signum: int) -> None:
    """Before: SIGUSR1, SIGUSR2, SIGALRM (and the other signals whose default action is to
    terminate) killed the engaged daemon at once (exit -10 for SIGUSR1), the last frame on the
    wire enabled, no disabled frame, the socket file left: as SIGHUP did. Now it keeps steering
    and logs one ``signal_ignored`` line per signal and 5 s however many arrive; SIGTERM
    afterwards still lets go."""
    workdir = short_dir()

    async def main() -> dict[str, Any]:
        async with rig(workdir) as r:
            await asyncio.sleep(1.0)
            assert r.wire.setpoints[-1][1], "not steering before the signal"
            r.wire.drain()
            sent = time.monotonic()
            for _ in range(3):
                r.process.send_signal(signum)
                await asyncio.sleep(0.1)
            await asyncio.sleep(1.0)
            r.wire.drain()
            alive = r.process.returncode is None
            status = await control(r.socket, {"cmd": "status"}) if alive else {}
            after = [f for f in r.wire.setpoints if f[0] >= sent]
            return {"alive": alive, "status": status, "after": after, **await terminate(r)}

    out = asyncio.run(main())
    assert out["alive"], f"the daemon died of signal {signum} (exit {out['code']})"
    after = out["after"]
    print(f"observed: signal {signum} x3 while engaged, {len(after)} set-points in the 1.3 s after")
    assert out["status"]["mode"] == "engaged", out["status"]
    assert len(after) >= 10
    assert all(enabled for _, enabled, _ in after), "steering let go at an ignored signal"
    ignored = events(out["log"], "signal_ignored")
    expected = signal.Signals(signum).name if signum < signal.SIGRTMIN else "SIGRTMIN+2"
    assert [(e["signal"], e["received"]) for e in ignored] == [(expected, 1)], ignored
    assert out["code"] == 0
    let_go_checks(out["frames"], out["stop"])


def test_sighup_switches_the_log_level_without_a_restart() -> None:
    """``[logging] level`` is re-read on SIGHUP (no --log-level on the command line): a daemon
    started at warning logs no info line; after the file says info and a SIGHUP, it does. A
    file that does not load on SIGHUP is one ``reload_failed`` line, and nothing changes."""
    workdir = short_dir()
    sock = workdir / "control.sock"
    config = _state_config(workdir, workdir / "state.json", sock)
    text = config.read_text()
    config.write_text(text + '\n[logging]\nlevel = "warning"\nsummary_interval = 0.5\n')
    log = workdir / "daemon.log"

    async def main() -> tuple[int, int, int]:
        with log.open("wb") as out:
            process = await cli("run", "--config", str(config), stdout=out, stderr=out.fileno())
        try:
            assert await wait_for_status(sock, lambda s: True, STARTUP) is not None
            await asyncio.sleep(1.5)  # three summaries' time: none at warning
            before = len(events(log, "summary"))
            # a file that no longer loads changes nothing: one line naming the key
            config.write_text(text + '\n[logging]\nlevel = "loud"\n')
            process.send_signal(signal.SIGHUP)
            deadline = time.monotonic() + 20.0
            while not events(log, "reload_failed") and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
            failed = events(log, "reload_failed")
            assert len(failed) == 1, log.read_text()[-2000:]
            assert "logging.level" in failed[0]["error"]
            assert process.returncode is None
            config.write_text(text + '\n[logging]\nlevel = "info"\nsummary_interval = 0.5\n')
            process.send_signal(signal.SIGHUP)
            deadline = time.monotonic() + 20.0
            while not events(log, "summary") and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
            assert process.returncode is None, "the daemon died of SIGHUP"
            after = len(events(log, "summary"))
            reloaded = len(events(log, "reloaded"))
            process.send_signal(signal.SIGTERM)
            assert await asyncio.wait_for(process.wait(), 10.0) == 0
            return before, after, reloaded
        finally:
            if process.returncode is None:
                process.kill()
                await process.wait()

    before, after, reloaded = asyncio.run(main())
    print(f"observed: info summaries before the reload {before}, after {after}")
    assert before == 0
    assert after >= 1, log.read_text()[-2000:]
    assert reloaded == 1


# -- start-up --------------------------------------------------------------------------------------


def test_slcan_port_missing_at_start_is_waited_out(notify: NotifySink) -> None:
    """Before: `implementd run` with its slcan port absent crashed with chained tracebacks
    (exit 1). Now: up and answering in STANDBY, READY=1 sent, one warning; the port appears
    later and the daemon opens it, reaches READY and steers."""
    workdir = short_dir()
    seen: dict[str, Any] = {}

    async def before_can(sock: FilePath, log: FilePath) -> None:
        status = await wait_for_status(sock, lambda s: True, 5.0)
        assert status is not None
        seen["mode"] = status["mode"]
        # it stays up while the port is missing (the retries back off; nothing crashes)
        await asyncio.sleep(2.0)
        seen["alive"] = (await control(sock, {"cmd": "status"}))["mode"]
        seen["ready"] = notify.times("READY")
        seen["log"] = log.read_text(errors="replace")

    async def main() -> list[tuple[float, bool, float]]:
        async with rig(workdir, before_can=before_can) as r:
            await asyncio.sleep(1.0)
            r.wire.drain()
            return list(r.wire.setpoints)

    frames = asyncio.run(main())
    log = seen["log"]
    print(f"observed: slcan port missing at start: mode {seen['mode']}, READY=1 sent")
    assert seen["mode"] == "standby"
    assert seen["alive"] == "standby"
    assert seen["ready"], "no READY=1 while waiting for the CAN port"
    assert "Traceback" not in log, log[-3000:]
    assert "can_link_unavailable" in log
    assert frames, "no set-point once the port appeared"
    assert frames[-1][1], "not steering once the port appeared"


def test_socketcan_interface_missing_at_start_is_waited_out(notify: NotifySink) -> None:
    """SocketCAN without the interface (no such link on this machine; vcan's test has it
    appear later): the daemon starts, answers in STANDBY, sends READY=1, no traceback."""
    workdir = short_dir()
    sock = workdir / "control.sock"
    config = socketcan_config(workdir, sock, "impdnone0")
    log = workdir / "daemon.log"

    async def main() -> tuple[dict[str, Any] | None, int]:
        process = await spawn(config, log)
        try:
            status = await wait_for_status(sock, lambda s: True, STARTUP)
            await asyncio.sleep(1.0)
            alive = process.returncode is None
            process.send_signal(signal.SIGTERM)
            code = await asyncio.wait_for(process.wait(), 10.0)
            assert alive
            return status, code
        finally:
            if process.returncode is None:
                process.kill()
                await process.wait()

    status, code = asyncio.run(main())
    text = log.read_text(errors="replace")
    assert status is not None, text[-3000:]
    assert status["mode"] == "standby"
    assert notify.times("READY"), notify.messages
    assert "Traceback" not in text, text[-3000:]
    assert "can_link_unavailable" in text
    assert code == 0


def test_a_second_daemon_refuses_before_opening_the_can_port() -> None:
    """Before: a second `implementd run` on the same configuration opened the slcan port (its
    C/S6/O commands went out on the first daemon's adapter, whose receive broke in 2 of 4 tries)
    and only then refused. Now it refuses first: exit 2, one line naming the other instance and
    the lock, nothing written to the adapter, the first daemon steering on."""
    workdir = short_dir()

    async def main() -> dict[str, Any]:
        async with rig(workdir) as r:
            await asyncio.sleep(0.5)
            r.wire.drain()
            opens_before = [c for _, c in r.wire.commands]
            began = time.monotonic()
            second = await cli("run", "--config", str(workdir / "implementd.toml"))
            _, err = await asyncio.wait_for(second.communicate(), STARTUP)
            await asyncio.sleep(1.5)  # the first daemon's receive must still work
            r.wire.drain()
            status = await control(r.socket, {"cmd": "status"})
            return {
                "code": second.returncode,
                "stderr": err.decode(errors="replace"),
                "commands": [c for t, c in r.wire.commands if t >= began],
                "opens_before": opens_before,
                "pid": r.process.pid,
                "status": status,
                "after": [f for f in r.wire.setpoints if f[0] >= began],
            }

    out = asyncio.run(main())
    print(f"observed: second daemon: exit {out['code']}, {out['stderr'].strip()!r}")
    assert "O" in out["opens_before"], out["opens_before"]  # the wire sees an open
    assert out["code"] == 2
    lines = out["stderr"].strip().splitlines()
    assert len(lines) == 1, out["stderr"]
    assert f"pid {out['pid']}" in lines[0], lines[0]
    assert "lock" in lines[0], lines[0]
    assert "Traceback" not in out["stderr"]
    assert out["commands"] == [], f"the second daemon wrote to the adapter: {out['commands']}"
    assert out["status"]["mode"] == "engaged", out["status"]
    assert out["after"]
    assert all(enabled for _, enabled, _ in out["after"])


# -- the control socket's crowd --------------------------------------------------------------------


def test_idle_connections_never_lock_the_operator_out() -> None:
    """Before: 8 idle connections made every other client, `ctl disengage` included, get
    too_many_clients for up to 30 s (renewable by reconnecting), one warning per refusal. Now
    the operator's request is answered at once (the client idle the longest is dropped); 200
    newcomers that each stay connected, idle, evict one another in turn, are all answered, and
    the evictions cost a summary line per 5 s, not a warning each."""
    workdir = short_dir()
    sock = workdir / "control.sock"
    config = _state_config(workdir, workdir / "state.json", sock)
    log = workdir / "daemon.log"

    async def main() -> tuple[int, str, float, int, float]:
        process = await spawn(config, log)
        held: list[asyncio.StreamWriter] = []
        try:
            assert await wait_for_status(sock, lambda s: True, STARTUP) is not None
            for _ in range(8):
                _, writer = await asyncio.open_unix_connection(str(sock))
                held.append(writer)
            await asyncio.sleep(0.2)
            began = time.monotonic()
            ctl = await cli(
                "ctl", "--socket", str(sock), "disengage", stderr=asyncio.subprocess.STDOUT
            )
            out, _ = await asyncio.wait_for(ctl.communicate(), STARTUP)
            took = time.monotonic() - began
            answered = 0
            for _ in range(200):
                reader, writer = await asyncio.open_unix_connection(str(sock))
                held.append(writer)
                writer.write(b'{"cmd": "status"}\n')
                reply = json.loads(await asyncio.wait_for(reader.readline(), 10.0))
                answered += bool(reply["ok"])
            flood = time.monotonic() - began
            process.send_signal(signal.SIGTERM)
            assert await asyncio.wait_for(process.wait(), 10.0) == 0
            assert ctl.returncode is not None
            return ctl.returncode, out.decode(errors="replace"), took, answered, flood
        finally:
            for writer in held:
                writer.close()
            if process.returncode is None:
                process.kill()
                await process.wait()

    code, out, took, answered, flood = asyncio.run(main())
    crowded = events(log, "control_clients_crowded")
    print(
        f"observed: ctl disengage past 8 idle connections: exit {code} in {took:.2f} s; "
        f"{answered} of 200 newcomers answered; {len(crowded)} crowd log lines in {flood:.1f} s"
    )
    assert code == 0, out
    assert "mode:" in out
    assert answered == 200
    assert not events(log, "control_client_refused")
    # ctl's eviction, then one per newcomer once all 8 slots hold idle newcomers again
    assert sum(e["evicted_idle"] for e in crowded) == 200, crowded
    # rate-limited: the first at once, then at most one line per 5 s (and what is left at stop)
    assert 1 <= len(crowded) <= 2 + flood / 5.0, crowded
