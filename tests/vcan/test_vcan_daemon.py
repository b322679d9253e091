"""The daemon and the simulator as separate processes on a real SocketCAN interface (vcan0).

The deployment topology: ``implementd run`` (``[can] interface = "socketcan"``, ``channel =
"vcan0"``) and the live vehicle simulator are two processes, started once for the whole module;
NMEA goes over the simulator's pseudo-terminal, CAN over vcan0. This test process is a third
party on the bus: can-utils ``candump`` records what the two send and the frames are decoded
here with the project's DBC; ``cansend`` and ``canplayer`` inject broken frames; the daemon is
driven and observed over its control socket (a tiny JSON client below) and through its JSON log
(the ``summary`` line carries the receiver's rejection counts, which the status reply does not).

Rates suit the emulated guest, about 13x slower than the host and shared by three Python
processes: the daemon at 10 Hz, the simulator (``live_sim.py``: ``implementd sim --live``'s
LiveVehicle with its rates as options) at a fifth of its defaults, GNSS at 5 Hz, walking pace
on a long straight, staleness thresholds of about 2 s. In a slower guest (SCALE > 1: a loaded
host) the simulator's rates and the speed go down together (SLOW_MOTION) and the thresholds
up (STALE).

What the kernel does with the daemon's socket
---------------------------------------------
The daemon installs the DBC's receive IDs (0x110, 0x120, 0x130, standard frames only) as
``CAN_RAW_FILTER`` kernel filters, and keeps ``CAN_RAW_ERR_FILTER`` at all error classes. So
foreign IDs (unknown, the daemon's own, extended) never reach the process: its ``unknown_id`` /
``own_id`` / ``extended_id`` counters stay at zero while candump, on the same bus, records
those frames. Frames with a *known* ID do reach it, and a wrong DLC, a repeated or stale
rolling counter or an out-of-range value is counted under its reason and ignored. Error frames
(which vcan never generates, but a raw socket may send: ``cansend vcan0 20000040#...`` sets
CAN_ERR_FLAG) pass the error filter and drive bus-health monitoring.

Counters and the live stream
----------------------------
The simulator keeps sending every ID the daemon receives, so an injected frame's counter
races the real sender's. For the counter and range cases the simulator's VEHICLE_SPEED frames
are cut for a fraction of a second (SIGUSR1 to ``live_sim.py``, which then sends a marker
frame; SIGUSR2 restores them): candump then shows its last counter p exactly, and one
``canplayer`` run replays a sequence whose outcome does not depend on timing: p+1 (accepted:
in sequence, or resynchronised after the pause), p+1 again (repeated), p-3 (stale), p+2 with an
out-of-range value, then valid frames up to p, so the simulator's next frame, p+1, is in
sequence again. The cut is far below the daemon's speed staleness threshold, and GNSS, encoder
and ECU status go on meanwhile, so it stays engaged. (The whole simulator used to be frozen
with SIGSTOP: that also stopped the GNSS epochs, and in a guest slow enough for the freeze to
outlast the daemon's dead reckoning, 0.5 s after the last epoch, the pose was gone and the
daemon faulted on off_path.)
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cantools
import pytest

from implementd.io.dbc_file import load_protocol
from implementd.protocol.can import (
    CAN_ERR_MASK,
    CanProtocol,
    CanReceiver,
    ControllerMode,
    ControllerStatus,
    FaultCode,
    LawCode,
    MessageKind,
    Node,
    SetpointCommand,
)

from .conftest import (
    ENV_VAR,
    SCALE,
    WAIT,
    Candump,
    CandumpFrame,
    VcanLink,
    _problem,
)
from .live_sim import CUT_MARKER_DATA, CUT_MARKER_ID

# The module's first test also starts both processes (up to STARTUP s in a loaded guest)
pytestmark = pytest.mark.timeout(600 * SCALE)

REPO = Path(__file__).resolve().parents[2]
DBC = REPO / "dbc" / "implementd.dbc"
# Slow motion for a slower guest. The rates below were set for the guest at TUNED_SLOWNESS;
# SCALE times slower still (a loaded host), the two processes and pytest need more CPU than
# the guest has: the simulator ran up to 2.6 s behind its schedule, over and over, and each
# GNSS gap of more than 0.5 s (the daemon's dead-reckoning limit, which its configuration does
# not expose) left the daemon without a pose: off_path, and it let go. So the simulator's
# rates and the vehicle's speed go down by SLOW_MOTION (SCALE, at most 5): the same sensor
# frames per metre driven, and the guest's CPU keeps up; its ECU waits SLOW_MOTION times longer
# for a set-point. The daemon stays at 10 Hz (its configuration's minimum), GNSS at 5 Hz (the
# scenario's) and the physics at 10 Hz or more (LiveSettings' minimum).
SLOW_MOTION = min(SCALE, 5.0)
SPEED = 0.5 / SLOW_MOTION  # m/s (0.1 at the slowest; the laws command from 0.05)
CONTROL_RATE = 10.0  # Hz
# The simulator's rates (Hz) and its ECU's set-point timeout (s): a fifth of its defaults, or
# less in slow motion, so that the emulated guest keeps up (see live_sim.py)
SIM_RATES = (
    "--physics-rate", f"{max(20.0 / SLOW_MOTION, 10.0):.3f}",
    "--encoder-rate", f"{20.0 / SLOW_MOTION:.3f}",
    "--speed-rate", f"{10.0 / SLOW_MOTION:.3f}",
    "--ecu-rate", f"{5.0 / SLOW_MOTION:.3f}",
    "--setpoint-timeout", f"{0.5 * SLOW_MOTION:.3f}",
)  # fmt: skip
# How often the tests poll the control socket and the logs: fewer polls in a slower guest,
# where each one takes CPU from the daemon and the simulator
POLL = 0.05 * SCALE
MAX_STEERING_DEG = 30.0
# Each new Python process imports implementd (numpy, scipy, cantools...) over 9p in the guest:
# 10-60 s each, more on a loaded machine. Both start at once.
STARTUP = 240.0 * SCALE
# Longest the simulator's speed frames may be cut for the counter injections; the daemon's
# speed threshold (STALE, below: 2 s x SCALE) is well above it.
MAX_PAUSE = min(1.0 * SCALE, 4.0)

StartCandump = Callable[..., Candump]

SCENARIO = """\
name = "vcan-straight"
description = "one long straight at walking pace, for the daemon on vcan0"

[path]
spacing = 0.1
smoothing_length = 2.0

[[path.segments]]
name = "L1"
kind = "straight"
length = 300.0

[vehicle]
wheelbase = 1.2
max_steering_deg = 30.0
max_steering_rate_deg_s = 60.0
steering_time_constant = 0.1
steering_dead_time = 0.04
antenna = [0.6, 0.0, 1.5]

[sensors]
gnss_rate = 5.0
position_noise = 0.015
heading_noise_deg = 0.1
encoder_noise_deg = 0.05
seed = 7

[control]
rate = 10.0
speed = 0.5
k_y = 0.21
k_theta = 0.63

[start]
s = 4.0
tool_offset = 0.0

[implement]
ts = -2.5
ty = -0.5
name = "rear-weeder"

[[runs]]
law = "backstepping"
"""

# Keys write_daemon_config does not set (appended to its [supervisor] table), then a table of
# our own. Its own encoder/speed ages and [can] are adjusted in _daemon_config.
# staleness thresholds stretched with the time limits (SCALE: the guest's measured slowness),
# within the configuration's 10 s limit and above MAX_PAUSE
STALE = min(2.0 * SCALE, 8.0)
CONFIG_EXTRA = f"""\
ecu_max_age = {min(2.5 * SCALE, 9.0):.3f}
gnss_late = {STALE:.3f}
heading_max_age = {STALE:.3f}
fault_hold = 0.5

[logging]
summary_interval = 0.5
"""


# -- processes and their logs --------------------------------------------------------------------


class JsonLog:
    """A child's output file, read as it grows: JSON log lines become events, the rest is text."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._offset = 0
        self._partial = b""
        self._events: list[dict[str, Any]] = []

    def events(self) -> list[dict[str, Any]]:
        with self.path.open("rb") as f:
            f.seek(self._offset)
            data = f.read()
        self._offset += len(data)
        *lines, self._partial = (self._partial + data).split(b"\n")
        for line in lines:
            with contextlib.suppress(ValueError):
                event = json.loads(line)
                if isinstance(event, dict) and "event" in event:
                    self._events.append(event)
        return self._events

    def mark(self) -> int:
        return len(self.events())

    def since(self, mark: int, name: str | None = None) -> list[dict[str, Any]]:
        return [e for e in self.events()[mark:] if name is None or e["event"] == name]

    def tail(self, n: int = 40) -> str:
        lines = self.path.read_text(errors="replace").splitlines()
        return "\n".join(lines[-n:])


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log: JsonLog

    @classmethod
    def spawn(cls, name: str, argv: list[str], log_file: Path) -> Child:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.pop("JOURNAL_STREAM", None)
        with log_file.open("wb") as out:
            proc = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=env
            )
        return cls(name, proc, JsonLog(log_file))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> int:
        if self.alive():
            self.proc.send_signal(signal.SIGCONT)  # in case a test left it frozen
            self.proc.terminate()
            try:
                self.proc.wait(timeout=WAIT)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def control(socket_path: Path, request: Mapping[str, object], timeout: float = 10.0) -> Any:
    """One request on the daemon's control socket (newline-delimited JSON), its reply."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(str(socket_path))
        s.sendall(json.dumps(request).encode() + b"\n")
        reply = b""
        while not reply.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                raise ConnectionError(f"control socket closed after {reply!r}")
            reply += chunk
    return json.loads(reply)


def _fault_names(status: Mapping[str, Any]) -> set[str]:
    return {f["name"] for f in status["faults"]}


@dataclass
class Rig:
    daemon: Child
    sim: Child
    socket_path: Path
    workdir: Path
    channel: str
    protocol: CanProtocol
    dbc: Any  # cantools Database: raw signal values, also ones outside the DBC's ranges
    statuses: list[dict[str, Any]] = field(default_factory=list)

    def frame_id(self, kind: MessageKind) -> int:
        return self.protocol.frame_id(kind)

    def _check_alive(self) -> None:
        for child in (self.daemon, self.sim):
            if not child.alive():
                pytest.fail(
                    f"{child.name} exited with {child.proc.returncode}:\n{child.log.tail()}",
                    pytrace=False,
                )

    def status(self) -> dict[str, Any]:
        reply = control(self.socket_path, {"cmd": "status"})
        assert reply["ok"], reply
        self.statuses.append(reply)
        return dict(reply)

    def wait_status(
        self, predicate: Callable[[dict[str, Any]], bool], what: str, timeout: float = WAIT
    ) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        last: object = None
        while time.monotonic() < deadline:
            self._check_alive()
            try:
                status = self.status()
            except (OSError, ValueError) as err:  # socket not there yet, daemon starting
                last = err
            else:
                if predicate(status):
                    return status
                last = {k: status[k] for k in ("mode", "faults", "tick_age")}
            time.sleep(POLL)
        raise AssertionError(
            f"no status with {what} in {timeout} s; last: {last}\n"
            f"daemon log:\n{self.daemon.log.tail()}"
        )

    def wait_mode(self, *modes: str, timeout: float = WAIT) -> dict[str, Any]:
        return self.wait_status(lambda s: s["mode"] in modes, f"mode in {modes}", timeout)

    def engage(self) -> dict[str, Any]:
        """From whatever mode: wait for READY, engage, wait for ENGAGED."""
        self.wait_mode("ready", "engaged")
        reply = control(self.socket_path, {"cmd": "engage"})
        if not reply["ok"]:  # already engaged is refused too; anything else is a failure
            assert self.status()["mode"] == "engaged", reply
        status = self.wait_mode("engaged")
        # The status may say ENGAGED before the daemon's log has the transition (a slow guest:
        # seen 2026-12-24, a test's log mark taken after engage() then had ready -> engaged in
        # it): wait for the line, so that a mark taken after engage() follows it.
        deadline = time.monotonic() + WAIT
        while True:
            moves = [e for e in self.daemon.log.events() if e["event"] == "mode_transition"]
            if moves and moves[-1]["to_mode"] == "engaged":
                return status
            if time.monotonic() > deadline:
                raise AssertionError(f"ENGAGED, but not in the daemon's log in {WAIT} s: {moves}")
            self._check_alive()
            time.sleep(POLL)

    def wait_event(
        self,
        log: JsonLog,
        predicate: Callable[[dict[str, Any]], bool],
        what: str,
        *,
        after: int = 0,
        timeout: float = WAIT,
    ) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            for event in log.events()[after:]:
                if predicate(event):
                    return event
            if time.monotonic() > deadline:
                raise AssertionError(f"no log event {what} in {timeout} s:\n{log.tail()}")
            self._check_alive()
            time.sleep(POLL)

    def rejections(
        self, *, after: int, until: Callable[[Mapping[str, int]], bool] = lambda _: True
    ) -> dict[str, int]:
        """``can_rejected`` (per reason, cumulative) of the first summary after ``after``
        satisfying ``until``."""
        event = self.wait_event(
            self.daemon.log,
            lambda e: e["event"] == "summary" and until(e["can_rejected"]),
            "summary with the expected rejections",
            after=after,
        )
        return dict(event["can_rejected"])

    def cansend(self, frame: str) -> None:
        subprocess.run(["cansend", self.channel, frame], check=True, timeout=WAIT)


def _daemon_config(rig_dir: Path, scenario_file: Path, socket_path: Path, channel: str) -> Path:
    # imported here, not at collection: scipy & co. take long to import in the guest, and here
    # it overlaps with the simulator's start
    from implementd.sim.demo import DEFAULT_DATUM, write_daemon_config, write_path_csv
    from implementd.sim.scenario import load_scenario

    scenario = load_scenario(scenario_file)
    run = scenario.runs[0]
    path_file = rig_dir / "path.csv"
    write_path_csv(scenario.path, path_file, scenario.path.datum or DEFAULT_DATUM)
    config = rig_dir / "implementd.toml"
    write_daemon_config(
        config,
        serial_link=rig_dir / "gnss-tty",
        can_interface="socketcan",
        can_channel=channel,
        path_file=path_file,
        scenario=scenario,
        run=run,
        control_rate=CONTROL_RATE,
        control_socket=socket_path,
        extra=CONFIG_EXTRA,
    )
    text = config.read_text()
    # write_daemon_config tunes these for one shared process; two processes on a slow guest,
    # where either may stall for a second, get more headroom, and so does the CAN link's
    # missing-frames watchdog. Faults the tests provoke (send failures, bus-off) are immediate.
    for key in ("encoder_max_age", "speed_max_age"):
        text, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {STALE:.3f}", text)
        assert n == 1, key
    text, n = re.subn(r"(?m)^\[can\]$", f"[can]\nmissing_frames_timeout = {STALE:.3f}", text)
    assert n == 1
    config.write_text(text)
    return config


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    # The conftest fixtures are per test; this one starts two processes once per module, so it
    # repeats vcan_link's opt-in and checks itself.
    channel = os.environ.get(ENV_VAR, "").strip()
    if not channel:
        pytest.skip(f"needs a SocketCAN interface: run scripts/vcan-suite (or set {ENV_VAR})")
    problem = _problem(channel)
    if problem is not None:
        pytest.fail(f"{ENV_VAR}={channel} but {problem}", pytrace=False)
    link = VcanLink(channel)
    if not link.is_up():
        link.set_up()

    workdir = tmp_path_factory.mktemp("vcan-daemon")
    # AF_UNIX paths are limited to 107 bytes; pytest's tmp_path may be longer
    socket_dir = Path(tempfile.mkdtemp(prefix="impd-v-"))
    socket_path = socket_dir / "ctl.sock"
    scenario_file = workdir / "vcan-straight.toml"
    scenario_file.write_text(SCENARIO)
    python = sys.executable
    # nearly at once: each takes long to start in the guest; the daemon retries the serial port
    # until the simulator has created it
    t0 = time.monotonic()
    sim = Child.spawn(
        "simulator",
        [
            python,
            str(Path(__file__).with_name("live_sim.py")),
            str(scenario_file),
            "--serial-link",
            str(workdir / "gnss-tty"),
            "--can-channel",
            channel,
            "--speed",
            str(SPEED),
            *SIM_RATES,
        ],
        workdir / "sim.log",
    )
    config = _daemon_config(workdir, scenario_file, socket_path, channel)
    daemon = Child.spawn(
        "daemon",
        [python, "-m", "implementd.cli", "run", "--config", str(config), "--json-logs"],
        workdir / "daemon.log",
    )
    rig = Rig(
        daemon=daemon,
        sim=sim,
        socket_path=socket_path,
        workdir=workdir,
        channel=channel,
        protocol=load_protocol(DBC),
        dbc=cantools.database.load_file(str(DBC)),
    )
    try:
        started = time.monotonic() - t0
        rig.wait_mode("ready", timeout=STARTUP)
        print(
            f"\nvcan daemon rig: daemon started {started:.1f} s after the simulator, READY "
            f"{time.monotonic() - t0:.1f} s after the simulator started"
        )
        yield rig
    finally:
        rc_daemon = daemon.stop()
        sim.stop()
        print(f"\nvcan daemon rig: daemon exit status {rc_daemon}; logs in {workdir}")
        _print_load(rig)
        with contextlib.suppress(OSError):
            socket_path.unlink()
        with contextlib.suppress(OSError):
            socket_dir.rmdir()


def _print_load(rig: Rig) -> None:
    """How the two processes kept up (for tuning rates to the guest)."""
    with contextlib.suppress(OSError, KeyError, IndexError):
        stats = [e for e in rig.daemon.log.events() if e["event"] in ("summary", "daemon_stopped")]
        last = stats[-1]
        print(
            f"  daemon: {last['ticks']} ticks, {last['overruns']} overruns, lateness p50 "
            f"{last['lateness_p50_ms']} ms, p99 {last['lateness_p99_ms']} ms, max "
            f"{last['lateness_max_ms']} ms, work p99 {last['work_p99_ms']} ms"
        )
        stalls = [e["seconds"] for e in rig.sim.log.events() if e["event"] == "live.stalled"]
        flips = [e for e in rig.sim.log.events() if e["event"] == "live.ecu"]
        print(
            f"  simulator: {len(stalls)} stalls > 0.25 s (longest {max(stalls, default=0.0)} s), "
            f"{len(flips)} ECU engage/release changes"
        )
        link = [
            e
            for e in rig.daemon.log.events()
            if e["event"].startswith("can_") and e["event"] != "can_frames_rejected"
        ]
        for e in link[:40]:
            extra = {k: e[k] for k in ("error", "opens", "kernel_filters", "reason") if k in e}
            print(f"  daemon {e.get('timestamp', '')} {e['event']} {extra}")
    _print_closed_loop(rig)


def _print_closed_loop(rig: Rig) -> None:
    """The closed loop around each transition out of ENGAGED: why a test saw a fault it did not
    provoke (a drift of the loop or a late input reads differently in these lines)."""
    with contextlib.suppress(OSError, KeyError, IndexError, TypeError):
        events = rig.daemon.log.events()
        # the ECU's changes and the simulator's stalls long enough to starve the daemon's dead
        # reckoning (0.5 s without a GNSS epoch), at most 40 lines
        sim = [
            e
            for e in rig.sim.log.events()
            if e["event"] == "live.ecu" or (e["event"] == "live.stalled" and e["seconds"] > 0.3)
        ]
        for e in sim[:40]:
            extra = {k: e[k] for k in ("t", "engaged", "reason", "seconds") if k in e}
            print(f"  sim {e.get('timestamp', '')} {e['event']} {extra}")
        for i, e in enumerate(events):
            if e["event"] != "mode_transition" or e["from_mode"] != "engaged":
                continue
            print(
                f"  daemon {e.get('timestamp', '')} engaged -> {e['to_mode']} "
                f"roots {e['root_faults']} faults {e['faults']} ({e['reason']})"
            )
            before = [s for s in events[:i] if s["event"] == "summary"][-8:]
            for s in before:
                print(
                    f"    summary {s.get('timestamp', '')} y {s['lateral_m']} y_T "
                    f"{s['tool_lateral_m']} cmd {s['command_rad']} ticks {s['ticks']} "
                    f"late max {s['lateness_max_ms']} ms p99 {s['lateness_p99_ms']} ms"
                )


# -- decoding captures ---------------------------------------------------------------------------


def _raw(rig: Rig, frame: CandumpFrame) -> dict[str, int]:
    """Raw signal values of a captured frame (no scaling, no range check)."""
    values = rig.dbc.decode_message(
        frame.arbitration_id, frame.data, decode_choices=False, scaling=False
    )
    return {str(k): int(v) for k, v in values.items()}


def _wait_count(
    dump: Candump, predicate: Callable[[CandumpFrame], bool], n: int, timeout: float = WAIT
) -> list[CandumpFrame]:
    """Wait until ``n`` captured frames satisfy ``predicate``; return them all."""
    seen: list[CandumpFrame] = []

    def count(frame: CandumpFrame) -> bool:
        if predicate(frame):
            seen.append(frame)
        return len(seen) >= n

    dump.wait_for(count, timeout)
    return seen


def _of(rig: Rig, kind: MessageKind) -> Callable[[CandumpFrame], bool]:
    frame_id = rig.frame_id(kind)
    return lambda f: not f.is_extended_id and f.arbitration_id == frame_id


def _enabled(rig: Rig, frame: CandumpFrame) -> bool:
    """STEER_CMD.STEER_ENABLE of a captured set-point."""
    return _raw(rig, frame)["STEER_ENABLE"] == 1


def _in_sequence(counters: list[int]) -> bool:
    return all((b - a) % 16 == 1 for a, b in itertools.pairwise(counters))


def _setpoints(rig: Rig, frames: list[CandumpFrame]) -> list[SetpointCommand]:
    """STEER_CMD frames as the vehicle ECU decodes them; every one must pass (CRC, counter)."""
    ecu = CanReceiver(rig.protocol, node=Node.VEHICLE_ECU)
    commands = []
    for frame in frames:
        verdict = ecu.classify(frame.to_message(), frame.timestamp)
        assert verdict.reason is None, (verdict.reason, frame.line)
        assert isinstance(verdict.reading, SetpointCommand)
        commands.append(verdict.reading)
    return commands


# -- the tests -----------------------------------------------------------------------------------


def test_engaged_setpoints_on_the_bus_decode_with_the_dbc(rig: Rig, candump: StartCandump) -> None:
    dump = candump()
    rig.engage()
    steer = _of(rig, MessageKind.STEER_CMD)
    frames = _wait_count(dump, lambda f: steer(f) and _enabled(rig, f), 20)
    steer_frames = [f for f in dump.frames() if steer(f)]
    commands = _setpoints(rig, steer_frames)
    # one counter step per frame: the capture has every frame the daemon sent
    assert _in_sequence([c.counter for c in commands])
    enables = [c.enable for c in commands]
    first_enabled = enables.index(True)
    assert all(enables[first_enabled:]), "a disabled set-point while engaged"
    assert len(frames) >= 20
    for command in commands[first_enabled:]:
        assert math.isfinite(command.angle)
        assert abs(math.degrees(command.angle)) <= MAX_STEERING_DEG + 1e-9
    # the control rate (the kernel's receive timestamps; a generous band for the guest)
    span = steer_frames[-1].timestamp - steer_frames[first_enabled].timestamp
    rate = (len(steer_frames) - 1 - first_enabled) / span
    assert 0.3 * CONTROL_RATE < rate < 1.5 * CONTROL_RATE, rate

    # CTRL_STATUS says the same as the control socket: engaged, backstepping, the rear weeder
    vehicle = CanReceiver(rig.protocol, node=Node.VEHICLE_ECU)
    captured = dump.frames()
    engaged_at = captured.index(steer_frames[first_enabled])
    reports = [f for f in captured[engaged_at:] if _of(rig, MessageKind.CTRL_STATUS)(f)]
    assert reports, "no CTRL_STATUS since the first enabled set-point"
    for report in reports:
        reading = vehicle.classify(report.to_message(), report.timestamp).reading
        assert isinstance(reading, ControllerStatus), report.line
        assert reading.mode is ControllerMode.ENGAGED
        assert reading.law is LawCode.BACKSTEPPING
        assert reading.fault is FaultCode.NONE
        assert math.isclose(reading.ts, -2.5, abs_tol=0.005)
        assert math.isclose(reading.ty, -0.5, abs_tol=0.005)

    # the simulator's frames, decoded as the daemon decodes them: all valid, counters in sequence
    daemon_side = CanReceiver(rig.protocol, node=Node.IMPLEMENTD)
    for kind in (
        MessageKind.STEER_ANGLE_SENSOR,
        MessageKind.VEHICLE_SPEED,
        MessageKind.ECU_STATUS,
    ):
        sent = [f for f in dump.frames() if _of(rig, kind)(f)]
        assert len(sent) >= 5, kind
        assert _in_sequence([_raw(rig, f)["COUNTER"] for f in sent]), kind
        for f in sent:
            verdict = daemon_side.classify(f.to_message(), f.timestamp)
            assert verdict.reason is None, (kind, verdict.reason, f.line)

    # the simulated ECU, in the other process, steers to the daemon's set-points...
    rig.wait_event(
        rig.sim.log,
        lambda e: e["event"] == "live.ecu" and e.get("engaged") is True,
        "live.ecu engaged",
    )
    # ...and the vehicle drives along the path, still engaged
    s0 = rig.status()["deviation"]["s"]
    _wait_count(dump, steer, len(steer_frames) + 10)
    after = rig.status()
    assert after["mode"] == "engaged"
    assert after["deviation"]["s"] > s0
    assert abs(after["deviation"]["y_t"]) < 0.3


def _speed_frame(rig: Rig, counter: int, raw_speed: int) -> str:
    """A VEHICLE_SPEED frame with a valid CRC-8 in candump -L form (value not range-checked)."""
    kind = MessageKind.VEHICLE_SPEED
    message = rig.dbc.get_message_by_name(kind.value)
    data = bytearray(
        message.encode(
            {"SPEED": raw_speed, "SPEED_VALID": 1, "COUNTER": counter % 16, "CHECKSUM": 0},
            scaling=False,
            strict=False,
        )
    )
    data[message.get_signal_by_name("CHECKSUM").start // 8] = rig.protocol.checksum(kind, data)
    return f"(0.000000) {rig.channel} {message.frame_id:03X}#{data.hex().upper()}"


def test_injected_frames_are_counted_by_reason_and_ignored(rig: Rig, candump: StartCandump) -> None:
    rig.engage()
    opened = [e for e in rig.daemon.log.events() if e["event"] == "can_bus_opened"]
    assert opened
    assert all(e["kernel_filters"] is True for e in opened), opened
    mark = rig.daemon.log.mark()
    base = rig.rejections(after=mark)
    mark = rig.daemon.log.mark()
    dump = candump()
    encoder = rig.frame_id(MessageKind.STEER_ANGLE_SENSOR)
    speed = rig.frame_id(MessageKind.VEHICLE_SPEED)

    # a wrong DLC on the encoder's ID: 5 bytes, then none
    rig.cansend(f"{encoder:03X}#0102030405")
    rig.cansend(f"{encoder:03X}#")
    # IDs the daemon does not receive: unknown, next to a known one, its own STEER_CMD and
    # CTRL_STATUS, a known ID as an extended frame. The kernel filters drop them all.
    foreign = [
        "200#0011223344556677",
        "7FF#01",
        f"{encoder + 1:03X}#0000000000000000",
        f"{rig.frame_id(MessageKind.STEER_CMD):03X}#0000000000000000",
        f"{rig.frame_id(MessageKind.CTRL_STATUS):03X}#0000000000000000",
        f"{encoder:08X}#0000000000000000",
    ]
    for frame in foreign:
        rig.cansend(frame)

    # counters and range on VEHICLE_SPEED, with the simulator's speed frames cut (see the
    # module doc).
    # An out-of-range *speed* is rejected without touching the supervisor's inputs (speed
    # freshness counts accepted frames); an out-of-range encoder value would rightly trip
    # encoder_invalid until the next good frame.
    speed_max_raw = round(30.0 / 0.001)  # the DBC's [-30|30] m/s, 0.001 m/s per bit
    assert rig.dbc.get_message_by_name("VEHICLE_SPEED").get_signal_by_name("SPEED").maximum == 30
    good = round(SPEED / 0.001)
    # canplayer reads the frames from stdin: started before the cut, so that the cut lasts
    # only as long as the frames take
    player = subprocess.Popen(["canplayer", "-t", "-g", "0"], stdin=subprocess.PIPE)
    paused = time.monotonic()
    os.kill(rig.sim.proc.pid, signal.SIGUSR1)  # live_sim.py: VEHICLE_SPEED cut, then its marker
    try:
        # once candump has the simulator's marker, it has every speed frame sent before the cut
        dump.wait_for(
            lambda f: (
                f.is_extended_id and f.arbitration_id == CUT_MARKER_ID and f.data == CUT_MARKER_DATA
            )
        )
        last = [f for f in dump.frames() if f.arbitration_id == speed and not f.is_extended_id]
        p = _raw(rig, last[-1])["COUNTER"] if last else None
        assert p is not None, "candump saw no VEHICLE_SPEED from the simulator"
        lines = [
            _speed_frame(rig, p + 1, good),  # in sequence (or resynchronised): accepted
            _speed_frame(rig, p + 1, good),  # repeated_counter
            _speed_frame(rig, p - 3, good),  # 12 steps ahead = 4 behind: stale_counter
            _speed_frame(rig, p + 2, speed_max_raw + 1000),  # in sequence: out_of_range
            *(_speed_frame(rig, c, good) for c in range(p + 3, p + 17)),  # accepted, up to p
        ]
        player.communicate(("\n".join(lines) + "\n").encode(), timeout=WAIT)
        assert player.returncode == 0, player.returncode
    finally:
        os.kill(rig.sim.proc.pid, signal.SIGUSR2)  # its next speed frame: counter p + 1
        if player.poll() is None:
            player.kill()
            player.wait()
    pause = time.monotonic() - paused
    print(f"\nVEHICLE_SPEED cut for {pause:.3f} s")
    # the last frame in bus order: once it is counted, every frame before it was handled
    rig.cansend(f"{encoder:03X}#00")

    expected = {"wrong_dlc": 3, "repeated_counter": 1, "stale_counter": 1, "out_of_range": 1}
    counted = rig.rejections(
        after=mark, until=lambda r: r.get("wrong_dlc", 0) >= base.get("wrong_dlc", 0) + 3
    )
    delta = {k: counted.get(k, 0) - base.get(k, 0) for k in set(counted) | set(base)}
    assert {k: v for k, v in delta.items() if v} == expected, (base, counted)
    for reason in ("unknown_id", "own_id", "extended_id"):
        assert counted.get(reason, 0) == 0, counted

    # they were on the bus: candump, with no filter, has every injected frame
    lines_seen = [f.line.split(" ", 2)[2] for f in dump.frames()]
    for frame in foreign:
        ident, data = frame.split("#")
        assert f"{ident}#{data}".upper() in lines_seen, frame
    for line in lines:
        assert line.split(" ", 2)[2] in lines_seen

    # ignored: the daemon never left ENGAGED and still is
    assert pause < MAX_PAUSE, f"VEHICLE_SPEED was cut for {pause:.3f} s"
    assert rig.daemon.log.since(mark, "mode_transition") == []
    assert rig.status()["mode"] == "engaged"
    # the simulator is in sequence again: no rejection after the sentinel
    steer_after = len([f for f in dump.frames() if _of(rig, MessageKind.STEER_CMD)(f)]) + 5
    _wait_count(dump, _of(rig, MessageKind.STEER_CMD), steer_after)
    later = rig.rejections(after=rig.daemon.log.mark())
    assert later == counted


def test_error_frames_reach_bus_health(rig: Rig, candump: StartCandump) -> None:
    rig.engage()
    mark = rig.daemon.log.mark()
    base = rig.rejections(after=mark)
    # a second candump socket on the interface that passes no data frame (inverted 0:0) and
    # every error class (candump's -e cannot be combined with -L)
    dump = candump(f"{rig.channel},0~0,#{CAN_ERR_MASK:X}")
    steer = _of(rig, MessageKind.STEER_CMD)

    def error_frames_counted(n: int) -> dict[str, int]:
        return rig.rejections(
            after=mark,
            until=lambda r: r.get("error_frame", 0) >= base.get("error_frame", 0) + n,
        )

    # CAN_ERR_CRTL, data[1] = CAN_ERR_CRTL_RX_WARNING: error-warning is not a fault
    rig.cansend("20000004#0004000000000000")
    error_frames_counted(1)
    seen = len([f for f in dump.frames() if steer(f)])
    later = _wait_count(dump, steer, seen + 3)[-3:]
    assert all(c.enable for c in _setpoints(rig, later)), "disengaged by an error-warning"
    assert rig.status()["mode"] == "engaged"

    # CAN_ERR_BUSOFF: bus-off is a fault; the daemon lets go
    rig.cansend("20000040#0000000000000000")
    faulted = rig.wait_status(
        lambda s: s["mode"] == "fault" and "can_bus_off" in _fault_names(s), "can_bus_off"
    )
    assert faulted["command"]["enabled"] is False
    dump.wait_for(
        lambda f: (
            f.arbitration_id == rig.frame_id(MessageKind.CTRL_STATUS)
            and not f.is_extended_id
            and _raw(rig, f)["CTRL_MODE"] == ControllerMode.FAULT
            and _raw(rig, f)["FAULT_CODE"] == FaultCode.CAN_BUS_OFF
        )
    )
    dump.wait_for(lambda f: steer(f) and not _enabled(rig, f))

    # CAN_ERR_RESTARTED: error-active again; the fault clears, and the daemon is READY, not
    # ENGAGED
    rig.cansend("20000100#0000000000000000")
    recovered = rig.wait_mode("ready", "standby")
    assert "can_bus_off" not in _fault_names(recovered)
    counted = error_frames_counted(3)
    assert counted.get("error_frame", 0) - base.get("error_frame", 0) == 3, (base, counted)
    transitions = [
        (e["from_mode"], e["to_mode"])
        for e in rig.daemon.log.since(mark)
        if e["event"] == "mode_transition"
    ]
    assert transitions[0] == ("engaged", "fault"), transitions
    assert ("fault", "engaged") not in transitions
    # a raw socket may send error frames on vcan, and the kernel delivers them to every socket
    # whose error mask has the class: candump's error socket recorded all three
    errors = [
        f.arbitration_id
        for f in dump.frames()
        if f.is_extended_id and f.arbitration_id & 0x20000000
    ]
    assert errors == [0x20000004, 0x20000040, 0x20000100], errors


def test_link_down_while_engaged_faults_then_standby(
    rig: Rig, vcan_link: VcanLink, candump: StartCandump
) -> None:
    rig.engage()
    dump = candump("-D")  # -D: candump keeps running while the interface is down
    steer = _of(rig, MessageKind.STEER_CMD)
    _wait_count(dump, lambda f: steer(f) and _enabled(rig, f), 3)
    mark = rig.daemon.log.mark()

    vcan_link.set_down()
    went_down = time.monotonic()
    down = rig.wait_status(
        lambda s: s["mode"] == "fault" and "can_send_failed" in _fault_names(s),
        "fault with can_send_failed while the link is down",
    )
    assert down["command"]["enabled"] is False
    # still running while the link stays down: 2 s of control ticks (the summary counts them)
    ticks = rig.wait_event(
        rig.daemon.log, lambda e: e["event"] == "summary", "summary", after=rig.daemon.log.mark()
    )["ticks"]
    rig.wait_event(
        rig.daemon.log,
        lambda e: e["event"] == "summary" and e["ticks"] >= ticks + 2 * CONTROL_RATE,
        "2 s of ticks with the link down",
    )
    assert rig.daemon.alive()
    again = rig.status()
    assert again["mode"] == "fault"
    assert again["tick_age"] is not None
    assert again["tick_age"] < 1.0

    vcan_link.set_up()
    down_for = time.monotonic() - went_down
    # A socket bound to a down interface gets ENETDOWN at once, so each reopen fails again
    # straight away; the reopens must back off (CanSettings: 0.1 s doubling to 2 s) instead of
    # churning sockets (and log lines) every recovery-loop pass (0.1 s) for as long as it is down.
    opens = len(rig.daemon.log.since(mark, "can_bus_opened"))
    bound = 2 + math.log2(1 + down_for / 0.1) + down_for / 2.0
    assert opens <= bound, f"{opens} reopens in {down_for:.1f} s with the link down"
    rig.wait_mode("ready", "standby")
    steer_frames = [f for f in dump.frames() if steer(f)]
    # watch 2 s of set-points after recovery: all disabled
    frames = _wait_count(dump, steer, len(steer_frames) + round(2 * CONTROL_RATE))
    commands = _setpoints(rig, frames[len(steer_frames) :])
    assert not any(c.enable for c in commands)
    enables = [_enabled(rig, f) for f in frames]
    # enabled until the link went down, disabled ever since: never enabled again by itself
    assert enables == sorted(enables, reverse=True), enables
    transitions = [
        (e["from_mode"], e["to_mode"]) for e in rig.daemon.log.since(mark, "mode_transition")
    ]
    assert transitions[0] == ("engaged", "fault"), transitions
    assert all(to != "engaged" for _, to in transitions), transitions
    assert rig.status()["mode"] in ("ready", "standby")
    # and an operator's engage is accepted again: the link is fully back
    rig.engage()
    n = len([f for f in dump.frames() if steer(f) and _enabled(rig, f)])
    _wait_count(dump, lambda f: steer(f) and _enabled(rig, f), n + 3)
    assert rig.daemon.alive()
    assert rig.sim.alive()


def test_recreated_interface_is_reopened(
    rig: Rig, vcan_link: VcanLink, candump: StartCandump
) -> None:
    # Last but one: the simulator does not reopen its bus, so after this the daemon has no
    # vehicle (a deleted interface takes every socket bound to it along).
    rig.engage()
    mark = rig.daemon.log.mark()
    vcan_link.delete()
    # The transition, from the daemon's log: FAULT lasts fault_hold (1 s) before STANDBY, which
    # a status poll in a guest 30x slower than the host can miss (it did, under load).
    rig.wait_event(
        rig.daemon.log,
        lambda e: (
            e["event"] == "mode_transition"
            and (e["from_mode"], e["to_mode"]) == ("engaged", "fault")
        ),
        "engaged -> fault with the interface gone",
        after=mark,
    )
    # the receive side hears ENODEV once; the link is marked failed and reopened with backoff
    failed = rig.wait_event(
        rig.daemon.log,
        lambda e: e["event"] == "can_receive_failed",
        "can_receive_failed",
        after=mark,
    )
    # deleting an up interface takes it down first: ENETDOWN or ENODEV, whichever is pending
    assert "ENODEV" in failed["error"] or "ENETDOWN" in failed["error"], failed
    vcan_link.create()
    opened = rig.wait_event(
        rig.daemon.log, lambda e: e["event"] == "can_bus_opened", "can_bus_opened", after=mark
    )
    assert opened["kernel_filters"] is True
    dump = candump()
    steer = _of(rig, MessageKind.STEER_CMD)
    commands = _setpoints(rig, _wait_count(dump, steer, 10))
    assert not any(c.enable for c in commands)
    assert rig.daemon.alive()
    assert rig.status()["mode"] != "engaged"


def test_sigterm_lets_go_and_exits_zero(rig: Rig, candump: StartCandump) -> None:
    dump = candump()
    steer = _of(rig, MessageKind.STEER_CMD)
    dump.wait_for(steer)
    rig.daemon.proc.terminate()
    assert rig.daemon.proc.wait(timeout=WAIT) == 0, rig.daemon.log.tail()
    frames = [f for f in dump.frames() if steer(f)]
    assert not any(c.enable for c in _setpoints(rig, frames))
    stopped = rig.wait_event(
        rig.daemon.log, lambda e: e["event"] == "daemon_stopped", "daemon_stopped"
    )
    assert stopped["ticks"] > 0
