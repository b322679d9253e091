"""The daemon against the live simulator, in real time, through a real pty and python-can.

The simulator writes NMEA to a pseudo-terminal that the daemon opens as its serial port;
both share a python-can virtual bus; the daemon's set-points steer the simulated wheel.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path as FilePath

import can
import numpy as np
import pytest
from conftest import Pace, assert_kept_pace, ticks_after, tolerant

from implementd.core.connection import Snapshot
from implementd.core.supervisor import Fault, Mode
from implementd.io.daemon import Daemon
from implementd.protocol.can import MessageKind, RejectReason, RollingCounter
from implementd.sim.demo import LiveSession, offline_twin
from implementd.sim.live import LiveReport
from implementd.sim.offline import error_stats, simulate, tool_errors
from implementd.sim.scenario import load_scenario

pytestmark = pytest.mark.integration

REPO = FilePath(__file__).resolve().parents[1]
SCENARIO = REPO / "config" / "scenarios" / "live-short.toml"
# The daemon and the simulator share one event loop here, on a 2-core machine that may be busy:
# the input thresholds get a second's headroom (conftest's ``tolerant``) so that the tests are
# about driving and about the GNSS bound, which keeps its default where it is the subject (the
# thresholds themselves are unit-tested in test_supervisor and test_runtime with exact times).
RELAXED = tolerant("gnss_late", "heading_max_age")
DRIVE = tolerant()


class Recorder:
    """Every tick's (time, enabled, mode, faults) from the daemon, as handed to the bus."""

    def __init__(self, daemon: Daemon) -> None:
        self.ticks: list[tuple[float, bool, Mode, frozenset[Fault]]] = []
        self.overruns: list[int] = []  # the daemon's running overrun count at each tick
        # per tick: the instant the decision was made for, and the daemon's last fix then
        self.decisions: list[tuple[float, float | None]] = []
        self.stats = daemon.stats
        self.estimator = daemon.core.estimator
        daemon.on_tick(self.record)
        self.clock = daemon.clock

    def overruns_between(self, start: float, end: float) -> int:
        counts = [
            n for (t, *_), n in zip(self.ticks, self.overruns, strict=True) if start <= t <= end
        ]
        return counts[-1] - counts[0]

    def record(self, output: Snapshot) -> None:
        self.overruns.append(self.stats.overruns)
        self.ticks.append((self.clock(), output.enabled, output.mode, output.faults))
        self.decisions.append((output.at, self.estimator.gnss_at))


async def start(
    session: LiveSession,
) -> tuple[asyncio.Task[LiveReport], asyncio.Task[None], Recorder]:
    recorder = Recorder(session.daemon)
    vehicle = asyncio.create_task(session.vehicle.run(duration=60.0))
    await session.vehicle.wait_ready()
    daemon = asyncio.create_task(session.daemon.run())
    assert await session.wait_for_mode(Mode.READY, 10.0), session.daemon.core.snapshot
    assert session.daemon.engage()["accepted"]
    return vehicle, daemon, recorder


async def finish(
    session: LiveSession, vehicle: asyncio.Task[LiveReport], daemon: asyncio.Task[None]
) -> None:
    session.vehicle.stop()
    await vehicle
    session.daemon.stop()
    await daemon


def test_drives_the_field_within_the_offline_bounds(tmp_path: FilePath) -> None:
    scenario = load_scenario(SCENARIO)
    run = scenario.runs[0]
    speed = 3.0

    async def main() -> tuple[LiveReport, list[float], int]:
        session = LiveSession.create(scenario, run, tmp_path, speed=speed, config_extra=DRIVE)
        vehicle, daemon, recorder = await start(session)
        report = await vehicle
        session.daemon.stop()
        await daemon
        engaged = [t for t, enabled, mode, _ in recorder.ticks if mode is Mode.ENGAGED]
        # overruns counted while engaged (the recorder notes the running total each tick)
        overruns = recorder.overruns_between(engaged[0], engaged[-1])
        return report, engaged, overruns

    report, engaged, overruns = asyncio.run(main())
    assert report.stop_reason == "path end"
    live = error_stats(np.asarray([r.tool_err for r in report.rows if r.tool_err is not None]))
    offline = error_stats(tool_errors(simulate(offline_twin(scenario, speed), run)))
    # Same scenario, another noise realisation and real-time jitter: the live run stays within
    # the offline envelope (measured here: live max 0.60 m vs offline 0.58 m at 2 m/s).
    assert live.max <= offline.max * 1.25 + 0.05
    assert live.median <= offline.median + 0.05
    # The loop's timekeeping: every deadline while engaged is a tick or a counted overrun (no
    # drift, nothing lost). Its rate on a given machine is a benchmark figure
    # (scripts/bench_latency.py: lateness, overruns), not a test's: a busy machine lowers it.
    duration = engaged[-1] - engaged[0]
    print(f"observed: {len(engaged)} ticks and {overruns} overruns in {duration:.2f} s engaged")
    assert abs(len(engaged) + overruns - duration * 50.0) <= 3


def test_nmea_cut_disables_within_the_bound(tmp_path: FilePath) -> None:
    scenario = load_scenario(SCENARIO)

    async def main() -> tuple[float, float, Recorder]:
        session = LiveSession.create(
            scenario, scenario.runs[0], tmp_path, speed=1.0, config_extra=RELAXED
        )
        vehicle, daemon, recorder = await start(session)
        await asyncio.sleep(1.0)
        session.vehicle.pause_gnss(True)
        cut_at = session.daemon.clock()
        await asyncio.sleep(1.0)
        await finish(session, vehicle, daemon)
        return cut_at, session.config.supervisor.gnss_max_age, recorder

    cut_at, max_age, recorder = asyncio.run(main())
    index = next(
        i for i, (t, enabled, _, _) in enumerate(recorder.ticks) if t >= cut_at and not enabled
    )
    assert recorder.ticks[index - 1][1], "not steering when the receiver went silent"
    # Judged on the daemon's own clock: each decision's instant and its last fix then (a
    # loaded machine delays the callback that records a tick, not the decision).
    decided = [at for at, _ in recorder.decisions]
    first_disabled, last_fix = recorder.decisions[index]
    assert last_fix is not None
    bound = last_fix + max_age
    # Enabled until the staleness threshold, disabled at the first decision past it (ticks,
    # not wall seconds: a busy machine stretches ticks, not their order).
    assert first_disabled > bound
    assert all(at <= bound for at in decided[:index] if at >= last_fix)
    assert ticks_after(decided, bound, first_disabled) == 0
    faults = recorder.ticks[index][3]
    assert Fault.GNSS_STALE in faults
    # It stays disabled: never re-engaged by itself.
    assert not any(enabled for _, enabled, _, _ in recorder.ticks[index:])


def test_malformed_input_is_counted_and_ignored(tmp_path: FilePath) -> None:
    scenario = load_scenario(SCENARIO)

    async def main() -> tuple[Daemon, Recorder, float]:
        session = LiveSession.create(
            scenario, scenario.runs[0], tmp_path, speed=1.0, config_extra=RELAXED
        )
        vehicle, daemon, recorder = await start(session)
        protocol = session.daemon.protocol
        assert protocol is not None  # the DBC protocol of the default session
        await asyncio.sleep(1.0)  # the loop's pace undisturbed, to compare with
        windows.append(session.daemon.clock())
        for k in range(50):
            session.vehicle.inject_nmea(
                b"$GPGGA,garbage*00\r\n\x00\x1b[2J$GPHDT,,T*1B\r\n" + bytes(range(256))
            )
            bad = protocol.encode_steering_angle(math.radians(10.0), True, RollingCounter(k % 16))
            bad.data[7] ^= 0xFF  # corrupt the checksum
            session.vehicle.inject_can(bad)
            session.vehicle.inject_can(
                can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False)
            )
            short = protocol.frame_id(MessageKind.VEHICLE_SPEED)
            session.vehicle.inject_can(
                can.Message(arbitration_id=short, data=bytes(3), is_extended_id=False)
            )
            await asyncio.sleep(0.02)
        windows.append(session.daemon.clock())
        await asyncio.sleep(1.0)
        windows.append(session.daemon.clock())
        await finish(session, vehicle, daemon)
        return session.daemon, recorder, windows[1]

    windows: list[float] = []
    daemon, recorder, _ = asyncio.run(main())
    rejected = daemon.core.counters().can_rejected
    assert rejected[RejectReason.BAD_CHECKSUM] >= 50
    assert rejected[RejectReason.UNKNOWN_ID] >= 50
    assert rejected[RejectReason.WRONG_DLC] >= 50
    nmea = daemon.core.gnss.stats
    assert nmea["rejected.BAD_CHECKSUM"] >= 50
    # Never disengaged by garbage, and the loop kept its rate.
    engaged = [(t, enabled, mode) for t, enabled, mode, _ in recorder.ticks if mode is Mode.ENGAGED]
    assert all(enabled for _, enabled, _ in engaged)
    assert recorder.ticks[-1][2] in (Mode.ENGAGED, Mode.READY, Mode.FAULT)
    times = [t for t, *_ in recorder.ticks]
    before, injected, after = (
        Pace.of(times, windows[0] - 1.0, windows[0]),
        Pace.of(times, windows[0], windows[1]),
        Pace.of(times, windows[1], windows[2]),
    )
    assert_kept_pace(injected, before, after)


def test_control_socket_changes_geometry_while_engaged(tmp_path: FilePath) -> None:
    """An operator switches the implement at run time over the daemon's real control socket."""
    import json

    scenario = load_scenario(SCENARIO)

    async def request(socket: FilePath, payload: dict[str, object]) -> dict[str, object]:
        reader, writer = await asyncio.open_unix_connection(str(socket))
        writer.write(json.dumps(payload).encode() + b"\n")
        await writer.drain()
        reply = json.loads(await reader.readline())
        writer.close()
        await writer.wait_closed()
        assert isinstance(reply, dict)
        return reply

    async def main() -> tuple[dict[str, object], dict[str, object], dict[str, object], Mode]:
        session = LiveSession.create(
            scenario, scenario.runs[0], tmp_path, speed=1.0, config_extra=RELAXED
        )
        vehicle, daemon, _ = await start(session)
        socket = session.config.control_socket.socket
        await asyncio.sleep(0.5)
        status = await request(socket, {"id": 1, "cmd": "status"})
        change = await request(socket, {"id": 2, "cmd": "geometry", "ts": -2.0, "ty": -0.4})
        refused = await request(socket, {"id": 3, "cmd": "geometry", "ts": 19.0, "ty": 19.0})
        await asyncio.sleep(0.2)
        mode = session.daemon.core.mode
        implement = session.daemon.core.settings.implement
        await finish(session, vehicle, daemon)
        assert (implement.ts, implement.ty) == (-2.0, -0.4)
        return status, change, refused, mode

    status, change, refused, mode = asyncio.run(main())
    assert status["ok"]
    assert status["mode"] == "engaged"
    assert change["ok"], change
    tool_error = change["tool_error"]
    assert isinstance(tool_error, dict)
    assert {"y_t_old", "y_t_new"} <= tool_error.keys()
    assert not refused["ok"]
    error = refused["error"]
    assert isinstance(error, dict)
    assert error["code"] == "h5_violated"
    assert mode is Mode.ENGAGED  # a valid change while engaged does not drop out
