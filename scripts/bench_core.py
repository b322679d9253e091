#!/usr/bin/env python3
"""Per-call cost of the sans-IO pieces on the daemon's hot paths, in microseconds.

What is timed (each a real object fed real inputs, as the daemon feeds them):

- ``PathTracker.project`` on meandering paths of 10^3 and 10^5 resampled points (the fixes of
  ``bench_projection.py``: one every 1.5 cm, 0.3 m off the path, 2 cm noise);
- each law through ``laws.compute_command`` (mid-curve deviations, formula y_T and exact y_T);
- each law in its extended-model form (``sliding_laws.compute_command_sliding``, beta_R = -3 deg,
  beta_F = -3.5 deg), and the sliding observer's per-tick ``predict`` and per-epoch
  ``on_epoch`` (``core.sliding``);
- ``CanProtocol.encode_setpoint`` (cantools-strict encode + CRC-8) and ``CanReceiver.accept``
  of a STEER_ANGLE_SENSOR frame (decode, CRC, counter, range);
- ``NmeaReceiver.feed`` of one GGA + HDT pair (framing, checksum, decode);
- ``geodesy.geodetic_to_enu`` (pymap3d) of one GGA position;
- ``Connection.on_gnss_bytes`` of one epoch's GGA + HDT bytes (framing, geodesy, jump check,
  pairing, estimator);
- ``gc.collect()`` (a full collection) once a whole ``Daemon`` is built (imports, DBC, path),
  and again after ``gc.freeze()``;
- ``Connection.tick`` of an engaged connection on a 500 m straight (estimator -> projection of
  O and T -> law -> supervisor -> STEER_CMD, and CTRL_STATUS every 10th tick), fed
  encoder/speed/ECU frames and 20 Hz GNSS bytes between ticks (not timed), like
  ``tests/test_connection.py``'s World; then its parts alone at the same operating point
  (two projections, the law, ``Supervisor.step`` with the tick's inputs, the STEER_CMD encode)
  and the ratio of the tick to their sum (the target is 2 at most).

Each row: the median and minimum over ``--repeats`` batches of the per-call time (a batch of
``--number`` calls timed with ``perf_counter_ns``), and the p99 of single calls timed one by one
(which includes the ~0.05 us of the timer itself). ``Connection.tick, 10 ms apart`` times the
same tick with a 10 ms sleep before each call, as the daemon runs it at 100 Hz: the gap lets
other work evict its code and data from the caches, which the back-to-back rows never see.
``Connection.tick, G ms busy wait`` (G = 0.1, 1, 10) puts a busy wait of G ms instead of the
sleep: the process keeps its CPU and touches almost nothing, so what slows those ticks is what
else the machine runs on the caches meanwhile, not an idle state or this process's own work.
``reference: ...`` rows time a tick's arithmetic written out in one function, back to back and
after the same 10 ms busy wait: what the gap costs code that touches little; and each part has
a row after a 10 ms busy wait too.
Prints the machine context (Python, cores, load average at start and end): numbers taken while
other processes load the machine are slower, look at the minimum column then.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path as FsPath

import numpy as np

ROOT = FsPath(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from bench_projection import follow_points, meander  # noqa: E402

from implementd.core.connection import Connection, Snapshot  # noqa: E402
from implementd.core.controller import Controller, ControlSettings  # noqa: E402
from implementd.core.estimation import Pose2D, antenna_from_rear_axle  # noqa: E402
from implementd.core.geodesy import Datum, enu_to_geodetic, geodetic_to_enu  # noqa: E402
from implementd.core.geometry import ImplementGeometry, tool_point  # noqa: E402
from implementd.core.laws import (  # noqa: E402
    ControlGeometry,
    Deviation,
    Gains,
    LawName,
    Measurement,
    SteeringLimits,
    compute_command,
)
from implementd.core.mpc import MpcLaw  # noqa: E402
from implementd.core.path import Path, PathTracker  # noqa: E402
from implementd.core.predictive import (  # noqa: E402
    CurvaturePreview,
    PredictiveGains,
    predictive,
)
from implementd.core.sliding import SlidingObserver, SlidingObserverConfig  # noqa: E402
from implementd.core.sliding_laws import SlidingAngles, compute_command_sliding  # noqa: E402
from implementd.core.supervisor import Mode, Supervisor  # noqa: E402
from implementd.formats.config import load_config  # noqa: E402
from implementd.io.dbc_file import load_protocol  # noqa: E402
from implementd.protocol.can import (  # noqa: E402
    CanReceiver,
    DbcVehicle,
    RollingCounter,
)
from implementd.protocol.nmea import GgaFix, NmeaReceiver, format_gga, format_hdt  # noqa: E402

DBC = ROOT / "dbc" / "implementd.dbc"
DATUM = Datum(45.7597, 3.1106, 400.0)


def machine_context() -> str:
    load = os.getloadavg()
    return (
        f"python {platform.python_version()} ({sys.executable}), {os.cpu_count()} cores, "
        f"{platform.machine()}, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )


class Row:
    def __init__(self, name: str, median: float, minimum: float, p99: float, note: str) -> None:
        self.name, self.median, self.minimum, self.p99, self.note = (
            name,
            median,
            minimum,
            p99,
            note,
        )


def measure(
    name: str,
    call: Callable[[int], object],
    *,
    number: int,
    repeats: int,
    note: str = "",
    setup: Callable[[int], object] | None = None,
) -> Row:
    """Time ``call(i)`` for i = 0, 1, 2, ...; ``setup(i)`` (not timed) runs before each call."""
    ns = time.perf_counter_ns
    i = 0
    batches: list[float] = []
    for _ in range(repeats):
        if setup is None:
            t0 = ns()
            for _ in range(number):
                call(i)
                i += 1
            batches.append((ns() - t0) / number / 1e3)
        else:
            total = 0
            for _ in range(number):
                setup(i)
                t0 = ns()
                call(i)
                total += ns() - t0
                i += 1
            batches.append(total / number / 1e3)
    singles: list[int] = []
    for _ in range(number * 2):
        if setup is not None:
            setup(i)
        t0 = ns()
        call(i)
        singles.append(ns() - t0)
        i += 1
    p99 = float(np.percentile(np.asarray(singles, dtype=float), 99)) / 1e3
    return Row(name, statistics.median(batches), min(batches), p99, note)


# -- the pieces ---------------------------------------------------------------------------------


def projection_rows(args: argparse.Namespace) -> list[Row]:
    rows = []
    for n in (1_000, 100_000):
        path = Path.from_enu(meander(n, 0.1), spacing=0.1, smoothing_length=4.0)
        steps = args.number * (args.repeats + 3)
        points = follow_points(path, steps, 0.015, seed=n)
        tracker = PathTracker(path)
        tracker.project(*points[0])
        project = tracker.project

        def call(
            i: int,
            project: Callable[..., object] = project,
            pts: list[tuple[float, float, float]] = points,
        ) -> object:
            return project(*pts[1 + i])

        rows.append(
            measure(
                f"PathTracker.project, {len(path.s)} points",
                call,
                number=args.number,
                repeats=args.repeats,
                note="1.5 cm steps",
            )
        )
        if tracker.last is None or tracker.last.relocalised:
            raise RuntimeError("the tracker lost the path during the benchmark")
    return rows


def law_rows(args: argparse.Namespace) -> list[Row]:
    geometry = ControlGeometry(1.2, ImplementGeometry(-2.5, -0.5, "rear-weeder"))
    gains = Gains.paper()
    limits = SteeringLimits(max_angle=math.radians(30.0))
    meas = Measurement(speed=0.75, steering_angle=0.1)
    rows = []
    for tool in (None, -0.45):
        dev = Deviation(
            lateral=0.08, angular=0.03, curvature=0.1, curvature_rate=0.0, tool_lateral=tool
        )
        for law in LawName:
            if law in (LawName.PREDICTIVE, LawName.MPC):
                continue  # with their preview in predictive_rows
            command = compute_command(law, dev, geometry, gains, limits, meas)
            if command.angle is None:
                raise RuntimeError(f"{law} cannot command: {command.cannot_command}")

            def call(_: int, law: LawName = law, dev: Deviation = dev) -> object:
                return compute_command(law, dev, geometry, gains, limits, meas)

            rows.append(
                measure(
                    f"compute_command {law.value}",
                    call,
                    number=args.number,
                    repeats=args.repeats,
                    note="formula y_T" if tool is None else "exact y_T",
                )
            )
    return rows


def predictive_rows(args: argparse.Namespace) -> list[Row]:
    """predictive and mpc as the controller feeds them: a real preview of a curve entry.

    O 1 m before a left curve of R 10 m (the paper field's C1), the implement 2.5 m behind; the
    preview sampled from the path exactly as ``Controller.preview`` does. ``Controller.tick``
    (projection of O and T, preview, law) is timed on the same path for backstepping,
    predictive and mpc. mpc's row is its solve time per tick (the figure the daemon's budget
    check uses: median and p99).
    """
    implement = ImplementGeometry(-2.5, -0.5, "rear-weeder")
    geometry = ControlGeometry(1.2, implement)
    limits = SteeringLimits(max_angle=math.radians(30.0))
    meas = Measurement(speed=0.75, steering_angle=0.02)
    x = np.concatenate(
        [np.linspace(0.0, 50.0, 1001), 50.0 + 10.0 * np.sin(np.linspace(0, 1.5, 300))]
    )
    y = np.concatenate([np.zeros(1001), 10.0 - 10.0 * np.cos(np.linspace(0, 1.5, 300))])
    path = Path.from_enu(np.column_stack([x, y]), spacing=0.05, smoothing_length=0.0)
    settings = ControlSettings(
        law=LawName.PREDICTIVE,
        gains=Gains.paper(),
        wheelbase=1.2,
        implement=implement,
        limits=limits,
    )
    controller = Controller(path, settings)
    s0 = 49.0
    preview = controller.preview(s0)
    dev = Deviation(lateral=0.5, angular=0.01, curvature=0.0)
    rows = []
    gains = PredictiveGains()

    def pred(_: int) -> object:
        return predictive(dev, geometry, gains, limits, meas, preview)

    rows.append(
        measure(
            "predictive (one call)",
            pred,
            number=max(1, args.number // 10),
            repeats=args.repeats,
            note=f"preview of {len(preview.curvatures)} samples",
        )
    )
    mpc_law = MpcLaw()
    mpc_preview = replace_preview(controller, s0, LawName.MPC)

    def mpc_call(_: int) -> object:
        return mpc_law.command(dev, geometry, gains, limits, meas, mpc_preview)

    if mpc_call(0).angle is None:  # type: ignore[attr-defined]
        raise RuntimeError("mpc cannot command in the benchmark state")
    rows.append(
        measure(
            "mpc (one solve, warm)",
            mpc_call,
            number=max(1, args.number // 40),
            repeats=args.repeats,
            note=f"{mpc_law.gains.steps} steps, OSQP, last {mpc_law.last_iterations} iterations",
        )
    )
    px, py = path.point_at(s0)
    pose = Pose2D(px, py + 0.5, 0.01)
    for law in (LawName.BACKSTEPPING, LawName.PREDICTIVE, LawName.MPC):
        ctl = Controller(path, replace(settings, law=law))
        ctl.tick(pose, 0.75, 0.02)

        def tick(_: int, ctl: Controller = ctl) -> object:
            return ctl.tick(pose, 0.75, 0.02)

        rows.append(
            measure(
                f"Controller.tick {law.value}",
                tick,
                number=max(1, args.number // (40 if law is LawName.MPC else 10)),
                repeats=args.repeats,
                note="projection of O and T, preview, law",
            )
        )
    return rows


def replace_preview(controller: Controller, s: float, law: LawName) -> CurvaturePreview:
    """The preview the controller samples for ``law`` (mpc asks for its horizon ahead)."""
    ctl = Controller(controller.path, replace(controller.settings, law=law))
    return ctl.preview(s)


def sliding_rows(args: argparse.Namespace) -> list[Row]:
    geometry = ControlGeometry(1.2, ImplementGeometry(-2.5, -0.5, "rear-weeder"))
    gains = Gains.paper()
    limits = SteeringLimits(max_angle=math.radians(30.0))
    meas = Measurement(speed=0.75, steering_angle=0.1)
    sliding = SlidingAngles(math.radians(-3.0), math.radians(-3.5))
    dev = Deviation(lateral=0.08, angular=0.03, curvature=0.1, curvature_rate=0.0)
    rows = []
    for law in LawName:
        if law is LawName.MPC:
            continue  # it keeps a solver workspace: its row is in predictive_rows
        command = compute_command_sliding(law, dev, geometry, gains, limits, meas, sliding)
        if command.angle is None:
            raise RuntimeError(f"{law} cannot command: {command.cannot_command}")

        def call(_: int, law: LawName = law) -> object:
            return compute_command_sliding(law, dev, geometry, gains, limits, meas, sliding)

        rows.append(
            measure(
                f"compute_command_sliding {law.value}",
                call,
                number=args.number,
                repeats=args.repeats,
                note="formula y_T, extended form",
            )
        )
    observer = SlidingObserver(SlidingObserverConfig(wheelbase=1.2))
    period = 0.02
    observer.on_epoch(Pose2D(0.0, 0.0, 0.0), 0.0, 0.0)  # started: predict integrates

    def predict(i: int) -> object:
        observer.predict(0.75, 0.05, i * period)
        return None

    # Drive it on a circle, one epoch every 5 ticks, so on_epoch does its full update.
    def setup(i: int) -> None:
        for k in range(1, 6):
            observer.predict(0.75, 0.0, (5 * i + k) * period)

    def epoch(i: int) -> object:
        t = (5 * i + 5) * period
        return observer.on_epoch(Pose2D(0.75 * t, 0.0, 0.0), t, t)

    rows.append(
        measure(
            "SlidingObserver.predict",
            predict,
            number=args.number,
            repeats=args.repeats,
            note="per control tick",
        )
    )
    observer.reset()
    rows.append(
        measure(
            "SlidingObserver.on_epoch",
            epoch,
            number=args.number // 4 or 1,
            repeats=args.repeats,
            setup=setup,
            note="per GNSS epoch",
        )
    )
    return rows


def can_rows(args: argparse.Namespace) -> list[Row]:
    protocol = load_protocol(DBC)
    encode = protocol.encode_setpoint

    def enc(i: int) -> object:
        return encode(0.01 * math.sin(i), True, i & 0xF)

    rows = [
        measure(
            "CanProtocol.encode_setpoint",
            enc,
            number=args.number,
            repeats=args.repeats,
            note="STEER_CMD + CRC",
        )
    ]
    receiver = CanReceiver(protocol)
    frames = [protocol.encode_steering_angle(0.02, True, c) for c in range(16)]
    accept = receiver.accept

    def acc(i: int) -> object:
        # Counters in sequence, 10 ms apart: every frame is accepted.
        return accept(frames[i & 0xF], 1.0 + 0.01 * i)

    rows.append(
        measure(
            "CanReceiver.accept",
            acc,
            number=args.number,
            repeats=args.repeats,
            note="STEER_ANGLE_SENSOR",
        )
    )
    if receiver.rejections and any(receiver.rejections.values()):
        raise RuntimeError(f"frames were rejected: {dict(receiver.rejections)}")
    return rows


def gga_hdt(east: float, north: float, t: float, yaw_deg: float) -> bytes:
    lat, lon, h = enu_to_geodetic(east, north, 1.5, DATUM)
    return (
        format_gga(
            latitude_deg=lat,
            longitude_deg=lon,
            utc_seconds=t % 86400.0,
            quality=4,
            satellites=14,
            hdop=0.7,
            altitude_m=h,
            correction_age_s=1.0,
            station_id="0001",
        )
        + format_hdt(yaw_deg)
    ).encode("ascii")


def nmea_rows(args: argparse.Namespace) -> list[Row]:
    pair = gga_hdt(12.345, 0.5, 43210.0, 90.0)
    receiver = NmeaReceiver()
    feed = receiver.feed

    def call(i: int) -> object:
        return feed(pair, 1.0 + 0.05 * i)

    check = feed(pair, 0.0)
    if len(check) != 2:
        raise RuntimeError(f"a GGA + HDT pair gave {check}")
    rows = [
        measure(
            "NmeaReceiver.feed",
            call,
            number=args.number,
            repeats=args.repeats,
            note=f"GGA + HDT, {len(pair)} bytes",
        )
    ]
    fix = check[0]
    assert isinstance(fix, GgaFix)
    height = fix.height_m if fix.height_m is not None else 0.0

    def geo(_: int) -> object:
        return geodetic_to_enu(fix.latitude_deg, fix.longitude_deg, height, DATUM)

    rows.append(
        measure("geodetic_to_enu", geo, number=args.number, repeats=args.repeats, note="pymap3d")
    )
    return rows


class World:
    """A Connection on a 500 m east-bound straight, driven at 1 m/s with real bytes and frames."""

    def __init__(self, workdir: FsPath) -> None:
        file = workdir / "implementd.toml"
        file.write_text(
            f"""
[gnss]
port = "/dev/null"
rate = 20.0
receiver_latency = 0.0
[can]
interface = "virtual"
channel = "unused"
dbc = "{DBC}"
[vehicle]
wheelbase = 1.2
antenna = [0.6, 0.0, 1.5]
[control]
rate = 100.0
law = "backstepping"
[implement]
ts = -2.5
ty = -0.5
[supervisor]
fix_debounce = 0.2
max_tool_error = 1.0
""",
            encoding="utf-8",
        )
        self.config = load_config(file)
        self.protocol = load_protocol(self.config.can.dbc)
        xs = np.linspace(0.0, 500.0, 5001)
        self.path = Path.from_enu(
            np.column_stack([xs, np.zeros_like(xs)]), datum=DATUM, smoothing_length=0.0
        )
        self.core = Connection(
            self.config,
            DbcVehicle(self.protocol, status_rate=self.config.can.status_rate),
            self.path,
        )
        self.counters = {k: RollingCounter(0) for k in ("steer", "speed", "ecu")}
        self.speed = 1.0
        self.lateral = 0.5  # T on the path: y_T = y + Ty on a straight

    def pose(self, now: float) -> Pose2D:
        return Pose2D(10.0 + self.speed * now, self.lateral, 0.0)

    def gnss_bytes(self, now: float) -> bytes:
        east, north = antenna_from_rear_axle(self.pose(now), self.config.vehicle.antenna)
        return gga_hdt(east, north, now, 90.0)

    def frames(self, now: float) -> None:
        protocol = self.protocol
        for name, msg in (
            ("steer", protocol.encode_steering_angle(0.0, True, self.counters["steer"])),
            ("speed", protocol.encode_speed(self.speed, True, self.counters["speed"])),
            (
                "ecu",
                protocol.encode_ecu_status(
                    autosteer_available=True,
                    override=False,
                    fault=False,
                    counter=self.counters["ecu"],
                ),
            ),
        ):
            self.counters[name] = self.counters[name].next()
            self.core.on_can_frame(msg, now)

    def step(self, k: int, period: float) -> float:
        now = k * period
        if k % round(0.05 / period) == 0:
            self.core.on_gnss_bytes(self.gnss_bytes(now), now)
        self.frames(now)
        return now


def busy_wait(seconds: float) -> None:
    """Spin for ``seconds`` without sleeping: the process keeps its CPU and touches almost
    nothing, so what a call timed after it loses is what the machine ran on the caches."""
    perf = time.perf_counter
    end = perf() + seconds
    while perf() < end:
        pass


def after_busy_wait(
    name: str,
    call: Callable[[int], object],
    args: argparse.Namespace,
    *,
    note: str,
    gap: float = 0.01,
    setup: Callable[[int], object] | None = None,
) -> Row:
    """``call`` timed with a busy wait of ``gap`` s before each call (after ``setup``, if any),
    as many calls as the paced tick row."""

    def wait(i: int) -> None:
        if setup is not None:
            setup(i)
        busy_wait(gap)

    return measure(name, call, number=busy_wait_calls(args), repeats=3, setup=wait, note=note)


def busy_wait_calls(args: argparse.Namespace) -> int:
    """Calls per batch of an after_busy_wait() row (3 batches, then twice as many singles)."""
    return max(50, args.paced // 3)


def fused_reference(x: float, y: float, yaw: float, speed: float) -> float:
    """A reference, not the daemon's code: about a backstepping tick's arithmetic written out in
    one function (a lateral error, a heading error, y_T, the law, the clamp) with no calls but
    math. Its cost after a gap shows how much of the tick's own cost after a gap comes from the
    amount of code and data a tick touches."""
    c, s = math.cos(yaw), math.sin(yaw)
    lateral = -s * (x - 10.0) + c * (y - 0.5)
    heading = math.atan2(math.sin(yaw - 0.1), math.cos(yaw - 0.1))
    y_t = lateral + 2.5 * math.sin(heading) + 0.5 * math.cos(heading)
    u = -0.21 * y_t - 0.63 * math.tan(heading) * speed
    return max(-0.5, min(0.5, math.atan(2.8 * u / max(speed, 0.1))))


def fused_rows(args: argparse.Namespace) -> list[Row]:
    """``fused_reference`` back to back and after a 10 ms busy wait (as the tick's rows)."""

    def call(i: int) -> object:
        return fused_reference(1.0 + i * 1e-3, 0.2, 0.05, 1.0)

    return [
        measure(
            "reference: one fused function",
            call,
            number=args.number,
            repeats=args.repeats,
            note="a tick's arithmetic in one function, back to back",
        ),
        after_busy_wait(
            "reference: fused, 10 ms busy wait", call, args, note="the same after a 10 ms busy wait"
        ),
    ]


def core_rows(args: argparse.Namespace) -> list[Row]:
    period = 0.01
    with tempfile.TemporaryDirectory() as tmp:
        world = World(FsPath(tmp))
        k = 0
        for k in range(100):
            world.core.tick(world.step(k, period))
        if world.core.mode is not Mode.READY:
            raise RuntimeError(f"not READY: {world.core.snapshot}")
        if not world.core.request_engage(k * period).accepted:
            raise RuntimeError("engage refused")
        next_k = [k + 1]  # time only moves forward, across the rows below
        now_box = [0.0]

        def setup(_: int) -> None:
            now_box[0] = world.step(next_k[0], period)
            next_k[0] += 1

        tick = world.core.tick

        def call(_: int) -> object:
            return tick(now_box[0])

        # 1 cm per tick (1 m/s, 100 Hz): at most 17,000 ticks (+ paced) on the 500 m path.
        number = min(args.number, 1000)
        repeats = max(3, min(args.repeats, 15))
        row_tick = measure(
            "Connection.tick",
            call,
            number=number,
            repeats=repeats,
            setup=setup,
            note="engaged, backstepping, formula y_T",
        )
        # The same tick paced as the daemon paces it: a 10 ms sleep before each call, so
        # whatever else runs on the core meanwhile evicts the tick's code and data.
        sleep = time.sleep

        def paced(i: int) -> None:
            setup(i)
            sleep(period)

        row_paced = measure(
            "Connection.tick, 10 ms apart",
            call,
            number=max(50, args.paced // 3),
            repeats=3,
            setup=paced,
            note="a 10 ms sleep before each call (100 Hz)",
        )
        # The same gap as a busy wait instead of a sleep: the process keeps its core and runs
        # a loop that touches almost nothing, so a tick that is still slower after it was
        # slowed by what the machine ran on the caches meanwhile (other tenants of a VM's
        # host), not by an idle state of this CPU or by this process's own work.
        row_gaps = [
            after_busy_wait(
                f"Connection.tick, {gap * 1e3:g} ms busy wait",
                call,
                args,
                gap=gap,
                setup=setup,
                note=f"a {gap * 1e3:g} ms busy wait (no sleep) before each call",
            )
            for gap in (0.0001, 0.001, 0.01)
        ]
        snap = world.core.snapshot
        if snap is None or not snap.enabled:
            raise RuntimeError(f"the core let go during the benchmark: {snap}")
        # Back to back at one instant, like the parts' rows below: the same inputs each call,
        # nothing else run in between (the rows above interleave a world step, not timed, whose
        # work evicts part of the tick's code and data from the caches).
        instant = now_box[0]

        def hot(_: int) -> object:
            return tick(instant)

        row_hot = measure(
            "Connection.tick, back to back",
            hot,
            number=args.number,
            repeats=args.repeats,
            note="one instant, inputs unchanged (as the parts)",
        )
        parts = part_rows(args, world, snap)

        # on_gnss_bytes of one epoch's GGA + HDT (framing, geodesy, jump check, epoch pairing,
        # estimator update); a fresh epoch 50 ms later per call.
        epochs: list[tuple[bytes, float]] = []
        t0 = next_k[0] * period + 1.0
        for j in range(args.number * (args.repeats + 3)):
            now = t0 + 0.05 * j
            epochs.append((world.gnss_bytes(now), now))
        on_gnss_bytes = world.core.on_gnss_bytes
        before = world.core.counters().gnss["epochs"]

        def gnss(i: int) -> object:
            on_gnss_bytes(*epochs[i])
            return None

        row_gnss = measure(
            "Connection.on_gnss_bytes",
            gnss,
            number=args.number,
            repeats=args.repeats,
            note="GGA + HDT bytes: framer + geodesy + estimator",
        )
        counts = world.core.counters().gnss
        if counts["epochs"] - before < args.number * args.repeats:
            raise RuntimeError(f"epochs were not paired: {dict(counts)}")
        if counts["position_jumps"]:
            raise RuntimeError(f"position jumps: {dict(counts)}")
    return [row_tick, row_paced, *row_gaps, row_hot, *parts, row_gnss, *fused_rows(args)]


def part_rows(args: argparse.Namespace, world: World, snap: Snapshot) -> list[Row]:
    """The tick's parts, alone, at the tick's own operating point; and tick / their sum."""
    settings = world.core.settings
    pose0 = Pose2D(snap.x or 0.0, snap.y or 0.0, snap.yaw or 0.0)
    # Enough poses for measure() and for after_busy_wait(), which calls as often as the paced row.
    steps = max(args.number * (args.repeats + 3), 5 * busy_wait_calls(args) + 2)
    trackers = (
        PathTracker(world.path, capture_distance=world.config.path.capture_distance),
        PathTracker(
            world.path,
            capture_distance=world.config.path.capture_distance + settings.implement.reach,
        ),
    )
    poses = [Pose2D(pose0.x + 0.01 * i, pose0.y, pose0.yaw) for i in range(steps)]
    tools = [tool_point(p.x, p.y, p.yaw, settings.implement) for p in poses]
    for tracker, (x, y) in zip(trackers, ((pose0.x, pose0.y), tools[0]), strict=True):
        tracker.project(x, y, pose0.yaw)

    def project(i: int) -> object:
        p = poses[1 + i]
        trackers[0].project(p.x, p.y, p.yaw)
        tx, ty = tools[1 + i]
        return trackers[1].project(tx, ty, p.yaw)

    row_projection = measure(
        "  part: projection of O and T",
        project,
        number=args.number,
        repeats=args.repeats,
        note="2 x PathTracker.project",
    )
    deviation = Deviation(
        lateral=snap.lateral or 0.0,
        angular=snap.angular or 0.0,
        curvature=snap.curvature or 0.0,
        curvature_rate=snap.curvature_rate or 0.0,
    )
    measurement = Measurement(speed=snap.speed or 0.0, steering_angle=snap.measured_angle or 0.0)
    geometry = settings.geometry

    def law(_: int) -> object:
        return compute_command(
            settings.law, deviation, geometry, settings.gains, settings.limits, measurement
        )

    row_law = measure(
        "  part: law", law, number=args.number, repeats=args.repeats, note=settings.law.value
    )
    inputs = world.core.supervisor.last_inputs
    if inputs is None:
        raise RuntimeError("the supervisor has not stepped")
    supervisor = Supervisor(world.config.supervisor)
    t_box = [snap.at]

    def supervise(_: int) -> object:
        t_box[0] += 0.01
        return supervisor.step(inputs, t_box[0])

    row_supervisor = measure(
        "  part: supervisor",
        supervise,
        number=args.number,
        repeats=args.repeats,
        note="Supervisor.step, the tick's inputs",
    )
    vehicle = DbcVehicle(world.protocol)
    angle = snap.angle

    def encode(_: int) -> object:
        return vehicle.command_frames(angle, True)

    row_encode = measure(
        "  part: encode", encode, number=args.number, repeats=args.repeats, note="STEER_CMD"
    )
    # Each part again after a 10 ms busy wait, as the tick's own row: what each costs with its
    # code and data no longer in the caches (each row also pays the refill every call pays,
    # about the fused reference's row).
    cold = [
        after_busy_wait(
            f"  {name}, 10 ms busy wait", call, args, note="alone, after a 10 ms busy wait"
        )
        for name, call in (
            ("projection", project),
            ("law", law),
            ("supervisor", supervise),
            ("encode", encode),
        )
    ]
    return [row_projection, row_law, row_supervisor, row_encode, *cold]


def gc_rows(args: argparse.Namespace) -> list[Row]:
    """A full collection with a whole Daemon built (imports, DBC, path), then after freeze."""
    import gc

    from implementd.io.daemon import Daemon

    with tempfile.TemporaryDirectory() as tmp:
        workdir = FsPath(tmp)
        xs = np.arange(0.0, 300.0 + 1e-9, 0.1)
        path_file = workdir / "path.csv"
        lines = [f"# datum: {DATUM.latitude_deg}, {DATUM.longitude_deg}, {DATUM.height_m}", "x,y"]
        lines += [f"{x:.3f},0.0" for x in xs]
        path_file.write_text("\n".join(lines) + "\n", encoding="utf-8")
        file = workdir / "implementd.toml"
        file.write_text(
            f"""
[gnss]
port = "{workdir / "tty"}"
[can]
interface = "virtual"
channel = "bench-core-gc"
dbc = "{DBC}"
[control]
socket = ""
[path]
file = "{path_file}"
smoothing_length = 0.0
""",
            encoding="utf-8",
        )
        import logging

        import structlog

        structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
        daemon = Daemon(load_config(file))
        tracked = len(gc.get_objects())
        repeats = max(3, args.repeats // 3)

        def collect(_: int) -> object:
            return gc.collect()

        before = measure(
            "gc.collect(), Daemon built",
            collect,
            number=1,
            repeats=repeats,
            note=f"full collection, {tracked} objects tracked",
        )
        gc.freeze()
        after = measure(
            "gc.collect() after gc.freeze()",
            collect,
            number=1,
            repeats=repeats,
            note=f"{gc.get_freeze_count()} objects frozen",
        )
        gc.unfreeze()
        del daemon
    return [before, after]


SECTIONS = {
    "projection": projection_rows,
    "laws": law_rows,
    "predictive": predictive_rows,
    "sliding": sliding_rows,
    "can": can_rows,
    "nmea": nmea_rows,
    "core": core_rows,
    "gc": gc_rows,
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--number", type=int, default=2000, help="calls per batch")
    parser.add_argument("--repeats", type=int, default=21, help="batches per row")
    parser.add_argument(
        "--paced", type=int, default=300, help="paced Connection.tick calls (10 ms apart)"
    )
    parser.add_argument(
        "--only", choices=sorted(SECTIONS), nargs="+", help="run only these sections"
    )
    args = parser.parse_args()
    print("bench_core:", machine_context())
    print(f"numpy {np.__version__}; timer perf_counter_ns; {args.repeats} x {args.number} calls")
    rows: list[Row] = []
    for name, part in SECTIONS.items():
        if args.only is None or name in args.only:
            rows += part(args)
    width = max(len(r.name) for r in rows)
    print(f"{'call':<{width}} {'median':>8} {'min':>8} {'p99':>8}  note")
    print(f"{'':<{width}} {'us':>8} {'us':>8} {'us':>8}")
    for r in rows:
        print(f"{r.name:<{width}} {r.median:>8.2f} {r.minimum:>8.2f} {r.p99:>8.2f}  {r.note}")
    by_name = {r.name: r for r in rows}
    hot = by_name.get("Connection.tick, back to back")
    parts = [r for r in rows if r.name.startswith("  part: ")]
    if hot is not None and parts:
        total = sum(r.median for r in parts)
        ratio = hot.median / total
        low = sum(r.minimum for r in parts)
        verdict = "ok" if ratio <= 2.0 else "MISSED"
        print(
            f"Connection.tick / sum of its parts (projection + law + supervisor + encode), "
            f"both back to back: medians {hot.median:.1f} / {total:.1f} us = {ratio:.2f}, "
            f"minima {hot.minimum:.1f} / {low:.1f} us = {hot.minimum / low:.2f}  "
            f"target <= 2 (medians): {verdict}"
        )
    print("end:", machine_context())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
