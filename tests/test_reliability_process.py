"""Failure behaviour of ``implementd run`` as a real process: signals, kill -9, socket floods.

The daemon runs as the CLI runs it under systemd (``python -m implementd.cli run --config``) in
a child process. CAN has to cross the process boundary without a network: python-can's
``virtual`` bus is in-process, ``udp_multicast`` needs a multicast group and there is no vcan on
this machine, so the daemon speaks **slcan** (python-can's serial-line CAN, the protocol of
USB-CAN adapters) over a pseudo-terminal. This test process plays the adapter and the bus: it
relays the slcan lines between the daemon's pty and a second pty on which the live vehicle
simulator (also slcan) sits, and records every STEER_CMD the daemon puts on the wire with its
time of arrival. NMEA reaches the daemon over the simulator's own pty, as in the live tests.

Cases that do not need a vehicle (kill -9 while saving, configuration errors) run the daemon on
a virtual bus of its own with no receiver at all.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import random
import select
import signal
import sys
import tempfile
import time
import tty
from collections import Counter
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any

import can
import pytest
from conftest import Pace, assert_kept_pace, cpu_share, tolerant

from implementd.formats.state import state_from_json
from implementd.io.dbc_file import load_protocol
from implementd.protocol.can import CanReceiver, MessageKind, Node, SetpointCommand
from implementd.sim.demo import DEFAULT_DATUM, write_daemon_config, write_path_csv
from implementd.sim.live import LiveSettings, LiveVehicle
from implementd.sim.scenario import load_scenario

pytestmark = pytest.mark.integration

REPO = FilePath(__file__).resolve().parents[1]
SCENARIO = REPO / "config" / "scenarios" / "live-short.toml"
DBC = REPO / "dbc" / "implementd.dbc"
# The daemon's slcan writes flush (tcdrain) on every frame: its loop depends on this process
# reading the pty promptly, so the input thresholds get the same headroom as in the live tests
# (conftest's tolerant: 1 s; none of these tests is about an input's staleness).
EXTRA = tolerant()
STARTUP = 60.0  # s: a wait for a daemon to start (imports), not a timing claim
BASELINE = 2.0  # s of undisturbed set-points before and after a disturbance, to compare with


def short_dir() -> FilePath:
    """AF_UNIX paths are limited to 107 bytes: pytest's tmp_path may be longer."""
    return FilePath(tempfile.mkdtemp(prefix="impd-p-"))


@dataclass
class Pty:
    master: int
    slave: int
    link: FilePath

    @classmethod
    def open(cls, link: FilePath) -> Pty:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no CR/LF translation before the daemon opens it
        os.set_blocking(master, False)
        link.symlink_to(os.ttyname(slave))
        return cls(master, slave, link)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(OSError):
            self.link.unlink()


@dataclass
class Wire:
    """The bus between the daemon's slcan pty and the vehicle's: a relay that records."""

    daemon: Pty
    vehicle: Pty
    protocol: object
    setpoints: list[tuple[float, bool, float]] = field(default_factory=list)
    # slcan commands written to the adapter (open "O", close "C", bit rate "S6"), with times
    commands: list[tuple[float, str]] = field(default_factory=list)
    rejected: int = 0
    eof: float | None = None
    _pending: bytearray = field(default_factory=bytearray)

    def __post_init__(self) -> None:
        protocol = load_protocol(DBC)
        self.receiver = CanReceiver(protocol, node=Node.VEHICLE_ECU)
        self.steer_id = f"t{protocol.frame_id(MessageKind.STEER_CMD):03X}"

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        loop.add_reader(self.daemon.master, self._from_daemon)
        loop.add_reader(self.vehicle.master, self._from_vehicle)
        self.loop = loop

    def stop(self) -> None:
        for fd in (self.daemon.master, self.vehicle.master):
            with contextlib.suppress(Exception):
                self.loop.remove_reader(fd)

    def drain(self) -> None:
        """Read (and record) what the daemon has written so far, now."""
        readable, _, _ = select.select([self.daemon.master], [], [], 0.0)
        if readable:
            self._from_daemon()

    def _from_daemon(self) -> None:
        try:
            data = os.read(self.daemon.master, 65536)
        except OSError:
            data = b""
        if not data:  # the daemon closed its end (EIO on a pty master): nothing more comes
            self.eof = time.monotonic()
            self.loop.remove_reader(self.daemon.master)
            return
        now = time.monotonic()
        self._pending += data
        *lines, rest = self._pending.split(b"\r")
        self._pending = bytearray(rest)
        for line in lines:
            text = line.decode("ascii", "replace")
            if text.startswith(self.steer_id) and len(text) == 5 + 16:
                msg = can.Message(
                    arbitration_id=int(text[1:4], 16),
                    data=bytes.fromhex(text[5:]),
                    is_extended_id=False,
                )
                reading = self.receiver.accept(msg, now)
                if isinstance(reading, SetpointCommand):
                    self.setpoints.append((now, reading.enable, reading.angle))
                else:
                    self.rejected += 1
            elif text and text[0] not in "tTrR":
                self.commands.append((now, text))
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self.vehicle.master, data)

    def _from_vehicle(self) -> None:
        try:
            data = os.read(self.vehicle.master, 65536)
        except OSError:
            return
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self.daemon.master, data)


async def control(
    socket: FilePath, payload: dict[str, object], timeout: float = 5.0
) -> dict[str, Any]:
    reader, writer = await asyncio.wait_for(asyncio.open_unix_connection(str(socket)), timeout)
    try:
        writer.write(json.dumps(payload).encode() + b"\n")
        await writer.drain()
        reply = json.loads(await asyncio.wait_for(reader.readline(), timeout))
    finally:
        writer.close()
        with contextlib.suppress(Exception):
            await writer.wait_closed()
    assert isinstance(reply, dict)
    return reply


async def wait_for_status(
    socket: FilePath,
    condition: Callable[[dict[str, Any]], bool],
    timeout: float,
) -> dict[str, Any] | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError, asyncio.TimeoutError, ValueError):
            status = await control(socket, {"cmd": "status"}, timeout=1.0)
            if condition(status):
                return status
        await asyncio.sleep(0.05)
    return None


async def spawn(config: FilePath, log: FilePath) -> asyncio.subprocess.Process:
    handle = log.open("ab")
    try:
        return await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "implementd.cli",
            "run",
            "--config",
            str(config),
            "--log-level",
            "warning",
            stdin=asyncio.subprocess.DEVNULL,
            stdout=handle,
            stderr=handle,
        )
    finally:
        handle.close()


@dataclass
class Rig:
    wire: Wire
    vehicle: LiveVehicle
    process: asyncio.subprocess.Process
    socket: FilePath
    log: FilePath
    rate: float


@contextlib.asynccontextmanager
async def rig(
    workdir: FilePath,
    *,
    before_can: Callable[[FilePath, FilePath], Awaitable[None]] | None = None,
) -> AsyncIterator[Rig]:
    """The daemon (child process, slcan) engaged on the live vehicle (this process).

    ``before_can(socket, log)``: the daemon starts with its CAN port missing; once it answers on
    its control socket this is awaited, and only then does the port appear.
    """
    scenario = load_scenario(SCENARIO)
    run = scenario.runs[0]
    datum = scenario.path.datum or DEFAULT_DATUM
    can_link = workdir / "can-daemon"
    daemon_pty = Pty.open(can_link if before_can is None else workdir / "can-daemon.later")
    vehicle_pty = Pty.open(workdir / "can-vehicle")
    wire = Wire(daemon_pty, vehicle_pty, None)
    loop = asyncio.get_running_loop()
    wire.start(loop)
    vehicle = LiveVehicle(
        scenario,
        run,
        LiveSettings(
            serial_link=workdir / "gnss-tty",
            can_interface="slcan",
            can_channel=str(vehicle_pty.link),
            datum=datum,
            speed=1.0,
        ),
    )
    path_file = workdir / "path.csv"
    write_path_csv(scenario.path, path_file, datum)
    socket = workdir / "control.sock"
    config = workdir / "implementd.toml"
    write_daemon_config(
        config,
        serial_link=workdir / "gnss-tty",
        can_interface="slcan",
        can_channel=str(can_link),
        path_file=path_file,
        scenario=scenario,
        run=run,
        control_rate=50.0,
        control_socket=socket,
        extra=EXTRA,
    )
    log = workdir / "daemon.log"
    # The daemon first, the vehicle once it answers: a loaded machine takes a while to start a
    # Python process (imports), and the vehicle drives from its first moment; it would have
    # left the path before a slow daemon was up. The daemon waits for the serial port.
    process = await spawn(config, log)
    vehicle_task: asyncio.Task[object] | None = None
    try:
        # waits, not timing claims: how long a loaded machine takes to start
        up = await wait_for_status(socket, lambda s: True, STARTUP)
        assert up is not None, log.read_text()[-3000:]
        if before_can is not None:
            await before_can(socket, log)
            daemon_pty.link.rename(can_link)  # the adapter appears
            daemon_pty.link = can_link
        vehicle_task = asyncio.create_task(vehicle.run(duration=120.0))
        await vehicle.wait_ready()  # python-can's slcan sleeps 2 s after opening the port
        ready = await wait_for_status(socket, lambda s: s["mode"] == "ready", 20.0)
        assert ready is not None, log.read_text()[-3000:]
        reply = await control(socket, {"cmd": "engage"})
        assert reply["ok"], reply
        yield Rig(wire, vehicle, process, socket, log, 50.0)
    finally:
        if process.returncode is None:
            process.kill()
            await process.wait()
        vehicle.stop()
        if vehicle_task is not None:
            await vehicle_task
        wire.stop()
        daemon_pty.close()
        vehicle_pty.close()


def test_sigterm_while_engaged_sends_disabled_frames_before_letting_go() -> None:
    workdir = short_dir()

    async def main() -> tuple[float, list[tuple[float, bool, float]], int, float, float | None]:
        async with rig(workdir) as r:
            await asyncio.sleep(1.5)
            assert r.wire.setpoints[-1][1], "not steering before the signal"
            wheel = r.vehicle.truth.steering_angle
            # what the daemon wrote before the signal is read now, not stamped after it (a
            # loaded machine may leave this process's reads behind the daemon's writes)
            r.wire.drain()
            sent = time.monotonic()
            r.process.send_signal(signal.SIGTERM)
            code = await asyncio.wait_for(r.process.wait(), 10.0)
            await asyncio.sleep(0.2)
            return sent, list(r.wire.setpoints), code, wheel, r.wire.eof

    sent, frames, code, wheel, eof = asyncio.run(main())
    assert code == 0
    after = [f for f in frames if f[0] >= sent]
    off = [f for f in after if not f[1]]
    print(
        f"observed: SIGTERM, {len(after)} frames after the signal, first disabled "
        f"{(off[0][0] - sent) if off else float('nan'):.3f} s later, {len(off)} disabled, "
        f"exit {code}"
    )
    assert after, "no frame after the signal"
    first_off = next(i for i, f in enumerate(after) if not f[1])
    # At most the tick already under way goes out enabled; then disabled frames only. A loaded
    # machine lets the daemon write several frames before this process reads them (one read,
    # one time stamp): as many as it ever did in one read while engaged before the signal, a
    # baseline from the same run (1 on an idle machine), may have been written before it.
    before = Counter(t for t, _, _ in frames if sent - 1.5 <= t < sent)
    behind = max(before.values(), default=1)
    assert first_off <= max(1, behind), (after[:5], behind)
    assert not any(enabled for _, enabled, _ in after[first_off:])
    assert len(after) - first_off >= 3  # the daemon's let-go burst
    # Counted in the daemon's own frames (above: at most one enabled), not wall seconds: a
    # loaded machine may hold the signal's delivery or the daemon's next tick for a while,
    # which stretches the time, not the order (the wall time is the print's).
    for _, _, angle in after[first_off:]:
        assert angle == pytest.approx(wheel, abs=math.radians(1.0))  # the measured angle
    if eof is not None:  # the bus closed after the last frame, not before
        assert eof >= after[-1][0]


FLOODER = r"""
import asyncio, random, sys, time
socket, duration, clients = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
garbage = [
    b"\x00\xff" * 100 + b"\n",
    b"{" * 500 + b"\n",
    b'{"cmd": "geometry", "ts": 1e999, "ty": 0}\n',
    b'{"cmd": "engage", "cmd": "engage"}\n',
    b'{"cmd": "law", "law": "' + b"x" * 1000 + b'"}\n',
    b"[1, 2, 3]\n",
    bytes(random.Random(1).randrange(256) for _ in range(2000)).replace(b"\n", b"") + b"\n",
]
replies = [0]
async def client(stop):
    while time.monotonic() < stop:
        try:
            reader, writer = await asyncio.open_unix_connection(socket)
        except OSError:
            await asyncio.sleep(0.01)
            continue
        try:
            while time.monotonic() < stop:
                for line in garbage:
                    writer.write(line)
                await writer.drain()
                for _ in garbage:
                    if not await asyncio.wait_for(reader.readline(), 2.0):
                        raise ConnectionError
                    replies[0] += 1
        except (OSError, ConnectionError, asyncio.TimeoutError):
            pass
        finally:
            writer.close()
async def main():
    began = time.monotonic()
    stop = began + duration
    await asyncio.gather(*(client(stop) for _ in range(clients)))
    return began, time.monotonic()
began, ended = asyncio.run(main())
# the flood's own window (CLOCK_MONOTONIC is the machine's): without this interpreter's start
print(replies[0], began, ended)
"""


def test_control_socket_flood_while_engaged_keeps_the_loop_rate() -> None:
    """Four clients (another process) send garbage as fast as the socket takes it for 3 s.

    The loop's pace through the flood is compared with its pace over 2 s before and after it,
    in the same run under the same load (the set-points' times as the bus saw them). The flood's
    window is the one the flooder measured itself: on a busy machine its interpreter takes
    seconds to start, a CPU competitor that has nothing to do with the socket.
    """
    workdir = short_dir()
    duration = 3.0
    windows: list[float] = []
    # the flood's intensity in replies, for a core of its own (4 clients get 1,500-3,000 on an
    # idle development machine), scaled by the share of a core a process gets now
    share = cpu_share()

    async def main() -> tuple[list[tuple[float, bool, float]], float, float, int, dict[str, Any]]:
        async with rig(workdir) as r:
            await asyncio.sleep(0.5)
            windows.append(time.monotonic())
            await asyncio.sleep(BASELINE)
            flooder = await asyncio.create_subprocess_exec(
                sys.executable,
                "-c",
                FLOODER,
                str(r.socket),
                str(duration),
                "4",
                stdout=asyncio.subprocess.PIPE,
            )
            out, _ = await asyncio.wait_for(flooder.communicate(), duration + 20.0)
            count, began, ended = out.decode().split()
            await asyncio.sleep(BASELINE)
            windows.append(time.monotonic())
            status = await control(r.socket, {"cmd": "status"})
            return list(r.wire.setpoints), float(began), float(ended), int(count), status

    frames, began, ended, replies, status = asyncio.run(main())
    window = [f for f in frames if began <= f[0] <= ended]
    times = [f[0] for f in frames]
    flooded = Pace.of(times, began, ended)
    print(f"observed: socket flood, {replies} error replies; set-points: {flooded}")
    assert_kept_pace(flooded, Pace.of(times, windows[0], began), Pace.of(times, ended, windows[1]))
    assert replies > 1000 * share, (replies, share)
    assert all(enabled for _, enabled, _ in window)
    assert status["mode"] == "engaged"
    assert status["geometry"]["ts"] == -2.5
    assert status["requests"]["error.bad_json"] > 0


def _state_config(workdir: FilePath, state: FilePath, socket: FilePath) -> FilePath:
    path_file = workdir / "path.csv"
    path_file.write_text(
        f"# datum: {DEFAULT_DATUM.latitude_deg}, {DEFAULT_DATUM.longitude_deg}, 0\n"
        "x,y\n0,0\n100,0\n"
    )
    config = workdir / "implementd.toml"
    config.write_text(
        f"""
[gnss]
port = "{workdir / "no-receiver"}"
[can]
interface = "virtual"
channel = "kill-{os.getpid()}-{id(workdir)}"
dbc = "{DBC}"
[control]
socket = "{socket}"
[path]
file = "{path_file}"
[state]
file = "{state}"
"""
    )
    return config


@pytest.mark.slow
def test_sigkill_while_saving_never_leaves_a_half_written_state_file() -> None:
    """kill -9 at random instants while geometry changes are being saved, then restart."""
    workdir = short_dir()
    state = workdir / "state.json"
    socket = workdir / "control.sock"
    config = _state_config(workdir, state, socket)
    log = workdir / "daemon.log"
    rng = random.Random(7)
    rounds = 5

    async def one_round(index: int) -> tuple[float | None, float | None, float | None]:
        """Returns (last acknowledged ts, in-flight ts, ts the restarted daemon reports)."""
        process = await spawn(config, log)
        try:
            assert await wait_for_status(socket, lambda s: True, STARTUP) is not None, (
                log.read_text()
            )
            acked: float | None = None
            in_flight: float | None = None
            kill_at = time.monotonic() + rng.uniform(0.05, 0.6)
            reader, writer = await asyncio.open_unix_connection(str(socket))
            k = 0
            try:
                while time.monotonic() < kill_at:
                    k += 1
                    ts = round(-1.0 - (index * 1000 + k) % 997 / 1000.0, 3)
                    in_flight = ts
                    writer.write(json.dumps({"cmd": "geometry", "ts": ts, "ty": -0.5}).encode())
                    writer.write(b"\n")
                    await writer.drain()
                    reply = json.loads(await reader.readline())
                    assert reply["ok"], reply
                    assert reply["persisted"], reply
                    acked, in_flight = ts, None
                # one more request on the wire, then kill -9 before (or while) it is answered
                ts = round(-1.0 - (index * 1000 + k + 1) % 997 / 1000.0, 3)
                in_flight = ts
                writer.write(json.dumps({"cmd": "geometry", "ts": ts, "ty": -0.5}).encode() + b"\n")
                await writer.drain()
                await asyncio.sleep(rng.uniform(0.0, 0.004))
                process.send_signal(signal.SIGKILL)
                await process.wait()
            finally:
                writer.close()
        finally:
            if process.returncode is None:
                process.kill()
                await process.wait()
        # the file is whole: it parses and validates (a temp file may be left; never read)
        saved = state_from_json(state.read_text(encoding="utf-8")).implement.ts
        assert saved in {acked, in_flight}, (saved, acked, in_flight)
        # and the restarted daemon runs on it
        process = await spawn(config, log)
        try:
            status = await wait_for_status(socket, lambda s: True, STARTUP)
            assert status is not None, log.read_text()
            assert status["state"]["problem"] is None, status["state"]
            reported = status["geometry"]["ts"]
            process.send_signal(signal.SIGTERM)
            assert await asyncio.wait_for(process.wait(), 10.0) == 0
        finally:
            if process.returncode is None:
                process.kill()
                await process.wait()
        return acked, in_flight, reported

    async def main() -> list[tuple[float | None, float | None, float | None]]:
        return [await one_round(i) for i in range(rounds)]

    results = asyncio.run(main())
    print(f"observed: kill -9 rounds (acked, in flight, restored): {results}")
    for acked, in_flight, reported in results:
        assert reported in {acked, in_flight}
    assert sum(1 for a, _, _ in results if a is not None) >= rounds - 1


@pytest.mark.parametrize(
    ("section", "line", "key"),
    [
        ("control", 'rate = "fast"', "control.rate"),
        ("supervisor", "gnss_late = -1.0", "supervisor.gnss_late"),
        ("vehicle", "wheelbase_m = 1.2", "vehicle.wheelbase_m"),
        ("can", 'dbc = "/nonexistent/implementd.dbc"', "implementd.dbc"),
    ],
)
def test_bad_configuration_exits_2_with_one_line_naming_the_key(
    tmp_path: FilePath, section: str, line: str, key: str
) -> None:
    import subprocess

    socket = short_dir() / "control.sock"
    base = _state_config(tmp_path, tmp_path / "state.json", socket).read_text()
    if line.startswith("dbc = "):
        text = base.replace(f'dbc = "{DBC}"', line)
    elif f"[{section}]" in base:
        text = base.replace(f"[{section}]\n", f"[{section}]\n{line}\n", 1)
    else:
        text = base + f"\n[{section}]\n{line}\n"
    file = tmp_path / "bad.toml"
    file.write_text(text)
    done = subprocess.run(
        [sys.executable, "-m", "implementd.cli", "run", "--config", str(file)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert key in lines[0]
    assert "Traceback" not in done.stderr
