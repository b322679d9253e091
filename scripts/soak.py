#!/usr/bin/env python3
"""Soak: the daemon and the live simulator for minutes at 100 Hz, with faults injected at random.

Not part of CI. Both run in this process on one event loop (``LiveSession``: NMEA over a real
pseudo-terminal, CAN over python-can's virtual bus), on a serpentine field long enough for the
whole run. While the daemon is engaged, a fault is picked at random and injected through the
simulator's hooks or the daemon's real control socket:

- safety faults, which must reach the safe state (a disabled STEER_CMD) within their bound:
  GNSS gap, fix quality drop (float, DGPS, dead reckoning, no fix), encoder invalid, operator
  override, ECU fault, serial link removed (unplug) and re-created;
- tolerated faults, which must change nothing (steering goes on): CAN garbage (bad CRC, wrong
  DLC, unknown IDs, forged angles), NMEA garbage, a valid geometry change and back, an
  H5-violating geometry change (refused).

The time to the safe state is measured on the vehicle side: a separate bus on the same channel
records every STEER_CMD the ECU receives. After a safety fault is cleared the soak checks that
the daemon returns to READY and never re-engages by itself, then engages it again through the
control socket. The report: ticks run and missed, faults injected vs detected, the worst time
to the safe state per kind against its bound, and the tick log rows written vs ticks.

Usage::

    .venv/bin/python scripts/soak.py --minutes 10 --rate 100 --seed 1 [--report FILE]
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import contextlib
import csv
import json
import logging
import math
import os
import random
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import structlog

from implementd.core.connection import Snapshot
from implementd.core.supervisor import Mode
from implementd.protocol.can import MessageKind, RollingCounter, SetpointCommand
from implementd.sim.demo import LiveSession
from implementd.sim.scenario import load_scenario

REPO = Path(__file__).resolve().parents[1]
JITTER = 0.05  # s of scheduling slack allowed on a shared machine (reported separately)

SCENARIO = """
name = "soak-serpentine"
description = "{laps} laps of two {straight} m straights joined by 180 deg turns of R {radius} m"

[path]
spacing = 0.05
smoothing_length = 2.0
{segments}

[vehicle]
wheelbase = 1.2
max_steering_deg = 30.0
max_steering_rate_deg_s = 60.0
steering_time_constant = 0.1
steering_dead_time = 0.04
antenna = [0.6, 0.0, 1.5]

[sensors]
gnss_rate = 10.0
position_noise = 0.015
heading_noise_deg = 0.1
encoder_noise_deg = 0.05
seed = {seed}

[control]
rate = {rate}
speed = {speed}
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


def serpentine(laps: int, straight: float, radius: float) -> str:
    parts = []
    for lap in range(laps):
        for name, sign in (("a", 1), ("b", -1)):
            parts.append(
                f'[[path.segments]]\nname = "L{lap}{name}"\nkind = "straight"\n'
                f"length = {straight}\n"
            )
            parts.append(
                f'[[path.segments]]\nname = "C{lap}{name}"\nkind = "arc"\nradius = {radius}\n'
                f"angle_deg = {180 * sign}\n"
            )
    return "\n".join(parts)


@dataclass(slots=True)
class Outcome:
    kind: str
    injected_at: float
    safety: bool
    bound: float | None = None  # s from injection to the first disabled frame
    reference: str = ""
    disabled_after: float | None = None  # s from injection, vehicle side
    daemon_disabled_after: float | None = None  # s from injection, daemon side
    faults: list[str] = field(default_factory=list)
    detected: bool = False
    within_bound: bool | None = None
    ready_after: float | None = None
    reengaged_by_itself: bool = False
    note: str = ""


class SteerLog:
    """STEER_CMD frames as the vehicle's ECU accepted them (the live vehicle side's own checks:
    CRC, counter, range), with its receive times."""

    def __init__(self, session: LiveSession) -> None:
        self.side = session.vehicle.side
        self.frames: list[tuple[float, bool, float]] = []
        self.side.setpoint_listener = self.on_setpoint

    def on_setpoint(self, command: SetpointCommand) -> None:
        self.frames.append((command.received_at, command.enable, command.angle))

    @property
    def rejected(self) -> int:
        return self.side.counts.setpoints_rejected

    def first_disabled_after(self, t: float) -> float | None:
        start = bisect.bisect_left(self.frames, (t, False, -math.inf))
        for at, enabled, _ in self.frames[start:]:
            if at >= t and not enabled:
                return at
        return None

    def enabled_between(self, t0: float, t1: float) -> int:
        return sum(1 for at, enabled, _ in self.frames if t0 < at < t1 and enabled)


class TickLog:
    """One CSV row per daemon tick (the daemon itself writes no telemetry)."""

    def __init__(self, file: Path, clock: Callable[[], float]) -> None:
        self.file = file
        self.clock = clock
        self.handle = file.open("w", newline="", encoding="utf-8")
        self.writer = csv.writer(self.handle)
        self.writer.writerow(["t", "mode", "enabled", "angle", "measured", "y", "y_t", "faults"])
        self.rows = 0
        self.last: Snapshot | None = None
        self.disabled_since: float | None = None
        self.first_faults: list[str] = []

    def record(self, out: Snapshot) -> None:
        now = self.clock()
        self.writer.writerow(
            [
                f"{now:.4f}",
                out.mode.value,
                int(out.enabled),
                f"{out.angle:.5f}",
                "" if out.measured_angle is None else f"{out.measured_angle:.5f}",
                "" if out.lateral is None else f"{out.lateral:.4f}",
                "" if out.tool_lateral is None else f"{out.tool_lateral:.4f}",
                " ".join(sorted(f.value for f in out.faults)),
            ]
        )
        self.rows += 1
        if not out.enabled and self.disabled_since is None:
            self.disabled_since = now
            self.first_faults = sorted(f.value for f in out.faults)
        self.last = out

    def arm(self) -> None:
        self.disabled_since = None
        self.first_faults = []

    def close(self) -> None:
        self.handle.close()


async def request(socket: Path, payload: dict[str, Any]) -> dict[str, Any]:
    reader, writer = await asyncio.open_unix_connection(str(socket))
    try:
        writer.write(json.dumps(payload).encode() + b"\n")
        await writer.drain()
        reply = json.loads(await asyncio.wait_for(reader.readline(), 5.0))
    finally:
        writer.close()
        with contextlib.suppress(Exception):
            await writer.wait_closed()
    assert isinstance(reply, dict)
    return reply


async def wait_for(condition: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        await asyncio.sleep(0.01)
    return condition()


SAFETY = (
    "gnss_gap",
    "quality_float",
    "quality_dgps",
    "quality_dead_reckoning",
    "quality_no_fix",
    "encoder_invalid",
    "override",
    "ecu_fault",
    "serial_unplug",
)
TOLERATED = ("can_garbage", "nmea_garbage", "geometry_change", "geometry_h5_violation")


class Soak:
    def __init__(self, session: LiveSession, rng: random.Random, workdir: Path) -> None:
        self.session = session
        self.rng = rng
        self.daemon = session.daemon
        self.vehicle = session.vehicle
        self.clock = self.daemon.clock
        self.config = session.config
        self.period = 1.0 / self.config.control.rate
        self.steer = SteerLog(session)
        self.ticks = TickLog(workdir / "ticks.csv", self.clock)
        self.daemon.on_tick(self.ticks.record)
        self.outcomes: list[Outcome] = []
        self.dropouts: list[Outcome] = []
        self.socket = self.config.control_socket.socket
        self.stuck: str | None = None
        self.started = self.clock()

    # -- the bound of each safety fault, from its injection -----------------------------------

    def bound(self, kind: str) -> tuple[float, str]:
        th = self.config.supervisor
        two = 2 * self.period
        gnss_period = th.gnss_period
        ecu_period = 1.0 / self.vehicle.settings.ecu_rate
        encoder_period = 1.0 / self.vehicle.settings.encoder_rate
        if kind == "gnss_gap" or kind == "quality_no_fix":
            return th.gnss_max_age + two, "gnss_max_age + 2T (last epoch <= injection)"
        if kind.startswith("quality_"):
            return gnss_period + two, "next epoch (gnss_period) + 2T"
        if kind == "encoder_invalid":
            return encoder_period + two, "next encoder frame + 2T"
        if kind in ("override", "ecu_fault"):
            return ecu_period + two, "next ECU_STATUS + 2T"
        if kind == "serial_unplug":
            interval = self.daemon.gnss.settings.path_check_interval
            return interval + th.gnss_max_age + two, "path_check_interval + gnss_max_age + 2T"
        raise ValueError(kind)

    # -- injection -----------------------------------------------------------------------------

    async def inject(self, kind: str) -> Callable[[], None]:
        v = self.vehicle
        if kind == "gnss_gap":
            v.pause_gnss(True)
            return lambda: v.pause_gnss(False)
        if kind.startswith("quality_"):
            quality = {"float": 5, "dgps": 2, "dead_reckoning": 6, "no_fix": 0}[
                kind.removeprefix("quality_")
            ]
            v.set_fix_quality(quality)
            return lambda: v.set_fix_quality(4)
        if kind == "encoder_invalid":
            v.set_encoder_valid(False)
            return lambda: v.set_encoder_valid(True)
        if kind == "override":
            v.set_override(True)
            return lambda: v.set_override(False)
        if kind == "ecu_fault":
            v.set_ecu_fault(True)
            return lambda: v.set_ecu_fault(False)
        if kind == "serial_unplug":
            link = v.settings.serial_link
            device = v.device
            link.unlink()

            def replug() -> None:
                if device is not None and not link.exists():
                    os.symlink(device, link)

            return replug
        raise ValueError(kind)

    async def tolerated(self, kind: str) -> str:
        v = self.vehicle
        protocol = self.daemon.protocol
        if protocol is None:  # the soak's configuration is a DBC vehicle; ISOBUS has no DBC
            raise RuntimeError("soak: the daemon has no DBC protocol (can.protocol is not dbc)")
        if kind == "can_garbage":
            for i in range(self.rng.randint(20, 200)):
                choice = self.rng.randrange(4)
                if choice == 0:
                    msg = protocol.encode_steering_angle(
                        math.radians(self.rng.uniform(-30, 30)), True, RollingCounter(i % 16)
                    )
                    msg.data[7] ^= 1 + self.rng.randrange(255)
                elif choice == 1:
                    msg = can.Message(
                        arbitration_id=protocol.frame_id(MessageKind.VEHICLE_SPEED),
                        data=bytes(self.rng.randrange(256) for _ in range(self.rng.randrange(8))),
                        is_extended_id=False,
                    )
                elif choice == 2:
                    msg = can.Message(
                        arbitration_id=self.rng.randrange(0x200, 0x7FF),
                        data=bytes(8),
                        is_extended_id=False,
                    )
                else:
                    msg = can.Message(
                        arbitration_id=protocol.frame_id(MessageKind.ECU_STATUS),
                        data=bytes(self.rng.randrange(256) for _ in range(8)),
                        is_extended_id=False,
                    )
                v.inject_can(msg)
            return "injected"
        if kind == "nmea_garbage":
            junk = bytes(self.rng.randrange(256) for _ in range(self.rng.randint(10, 2000)))
            v.inject_nmea(junk + b"$GPGGA,1,2,3*00\r\n\x00\x1b[2J$GPHDT,,T*1B\r\n")
            return "injected"
        if kind == "geometry_change":
            reply = await request(self.socket, {"cmd": "geometry", "ts": -2.3, "ty": -0.45})
            await asyncio.sleep(1.0)
            back = await request(self.socket, {"cmd": "geometry", "ts": -2.5, "ty": -0.5})
            return f"change ok={reply.get('ok')} back ok={back.get('ok')}"
        if kind == "geometry_h5_violation":
            reply = await request(self.socket, {"cmd": "geometry", "ts": -12.0, "ty": -0.5})
            code = reply.get("error", {}).get("code") if not reply.get("ok") else "accepted"
            implement = self.daemon.core.settings.implement
            return f"reply={code} implement=({implement.ts}, {implement.ty})"
        raise ValueError(kind)

    # -- the run -------------------------------------------------------------------------------

    def on_straight(self, margin: float) -> bool:
        truth = self.vehicle.truth
        if truth.segment is None or not truth.segment.startswith("L") or truth.s is None:
            return False
        path = self.vehicle.scenario.path
        for segment in self.vehicle.scenario.segments:
            if segment.name == truth.segment:
                return segment.end - truth.s >= margin and path.length - truth.s > 2 * margin
        return False

    async def engage(self) -> bool:
        for _ in range(3):
            if not await wait_for(lambda: self.daemon.core.mode is Mode.READY, 20.0):
                return False
            reply = await request(self.socket, {"cmd": "engage"})
            if reply.get("ok"):
                return True
            await asyncio.sleep(0.5)
        return False

    async def watch(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        """Wait ``seconds`` (or until ``until()``) while engaged, handling any drop-out the
        soak did not cause at once, before the vehicle, steered by nobody, leaves the path."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if self.daemon.core.mode is not Mode.ENGAGED and not await self.dropout():
                return False
            if until is not None and until():
                return True
            await asyncio.sleep(0.01)
        return until is None

    async def dropout(self) -> bool:
        """A fault the daemon found on its own (on a shared machine, a stall of this process
        makes the encoder look silent). It must still be handled safely: disabled, READY, and
        never re-engaged by itself."""
        since = self.ticks.disabled_since or self.clock()
        dropout = Outcome("not_injected", since, False, detected=True)
        dropout.faults = self.ticks.first_faults
        dropout.note = f"max lateness so far {self.daemon.stats.max_lateness * 1e3:.0f} ms"
        ready = await wait_for(lambda: self.daemon.core.mode is Mode.READY, 20.0)
        dropout.ready_after = (self.clock() - since) if ready else None
        # ECU-side stamps lag the daemon's ticks by as much as the stall that caused the
        # drop-out: start from the first disabled frame *on the bus* at or after it.
        first = self.steer.first_disabled_after(since)
        dropout.reengaged_by_itself = (
            first is not None and self.steer.enabled_between(first, self.clock()) > 0
        )
        self.dropouts.append(dropout)
        self.ticks.arm()
        if not await self.engage():
            self.stuck = f"could not re-engage after a fault not injected: {dropout.faults}"
            return False
        self.ticks.arm()
        return True

    async def run(self, duration: float) -> None:
        end = time.monotonic() + duration
        if not await self.engage():
            self.stuck = "never engaged at start"
            return
        self.ticks.arm()
        while time.monotonic() < end:
            if not await self.watch(self.rng.uniform(2.0, 6.0)):
                return
            if time.monotonic() >= end:
                break
            if not await self.watch(60.0, until=lambda: self.on_straight(12.0)):
                if self.stuck is None:
                    self.stuck = "no straight with room ahead"
                return
            kind = self.rng.choice(SAFETY + TOLERATED)
            self.ticks.arm()
            injected = self.clock()
            outcome = Outcome(kind, injected, kind in SAFETY)
            if kind in SAFETY:
                bound, reference = self.bound(kind)
                outcome.bound, outcome.reference = bound, reference
                clear = await self.inject(kind)
                await wait_for(lambda: self.daemon.core.mode is Mode.FAULT, 3.0)
                await asyncio.sleep(self.rng.uniform(0.3, 2.0))
                cleared = self.clock()
                clear()
                ready = await wait_for(lambda: self.daemon.core.mode is Mode.READY, 20.0)
                first = self.steer.first_disabled_after(injected)
                if first is not None:
                    outcome.disabled_after = first - injected
                if self.ticks.disabled_since is not None:
                    outcome.daemon_disabled_after = self.ticks.disabled_since - injected
                outcome.faults = self.ticks.first_faults
                outcome.detected = first is not None and first < cleared
                outcome.within_bound = (
                    outcome.disabled_after is not None and outcome.disabled_after <= bound + JITTER
                )
                outcome.ready_after = (self.clock() - cleared) if ready else None
                outcome.reengaged_by_itself = (
                    self.steer.enabled_between(first, self.clock()) > 0 if first else False
                )
                self.outcomes.append(outcome)
                if not await self.engage():
                    self.stuck = f"could not re-engage after {kind}: {self.ticks.first_faults}"
                    return
                self.ticks.arm()
            else:
                outcome.note = await self.tolerated(kind)
                await asyncio.sleep(1.5)
                outcome.detected = self.ticks.disabled_since is not None
                outcome.faults = self.ticks.first_faults
                self.outcomes.append(outcome)
                if outcome.detected:
                    if not await self.engage():
                        self.stuck = f"could not re-engage after {kind}"
                        return
                    self.ticks.arm()

    def close(self) -> None:
        self.ticks.close()


def report(soak: Soak, args: argparse.Namespace, wall: float, live: Any) -> dict[str, Any]:
    stats = soak.daemon.stats.summary()
    per_kind: dict[str, dict[str, Any]] = {}
    for o in soak.outcomes:
        entry = per_kind.setdefault(
            o.kind,
            {
                "safety": o.safety,
                "injected": 0,
                "detected": 0,
                "within_bound": 0,
                "worst_s": None,
                "bound_s": o.bound,
                "reference": o.reference,
                "reengaged_by_itself": 0,
                "faults": set(),
                "worst_ready_s": None,
            },
        )
        entry["injected"] += 1
        entry["detected"] += int(o.detected)
        entry["within_bound"] += int(bool(o.within_bound))
        entry["reengaged_by_itself"] += int(o.reengaged_by_itself)
        entry["faults"].update(o.faults)
        if o.disabled_after is not None:
            entry["worst_s"] = max(entry["worst_s"] or 0.0, o.disabled_after)
        if o.ready_after is not None:
            entry["worst_ready_s"] = max(entry["worst_ready_s"] or 0.0, o.ready_after)
    for entry in per_kind.values():
        entry["faults"] = sorted(entry["faults"])
    safety = [o for o in soak.outcomes if o.safety]
    tolerated = [o for o in soak.outcomes if not o.safety]
    expected_frames = wall * soak.config.control.rate
    return {
        "command": " ".join(sys.argv),
        "minutes": args.minutes,
        "rate_hz": soak.config.control.rate,
        "seed": args.seed,
        "wall_s": round(wall, 1),
        "stopped_early": soak.stuck,
        "vehicle_stop": live.stop_reason if live is not None else None,
        "ticks_run": stats["ticks"],
        "ticks_missed": stats["overruns"],
        "lateness_p50_ms": stats["lateness_p50_ms"],
        "lateness_p99_ms": stats["lateness_p99_ms"],
        "lateness_max_ms": stats["lateness_max_ms"],
        "setpoints_seen_by_ecu": len(soak.steer.frames),
        "setpoints_expected": round(expected_frames),
        "setpoints_rejected_by_ecu": soak.steer.rejected,
        "telemetry_rows": soak.ticks.rows,
        "safety_faults_injected": len(safety),
        "safety_faults_detected": sum(o.detected for o in safety),
        "safety_faults_within_bound": sum(bool(o.within_bound) for o in safety),
        "reengaged_by_itself": sum(o.reengaged_by_itself for o in safety),
        "tolerated_injected": len(tolerated),
        "tolerated_dropped_out": sum(o.detected for o in tolerated),
        "not_injected_dropouts": [
            {
                "at_s": round(o.injected_at - soak.started, 1),
                "faults": o.faults,
                "ready_after_s": None if o.ready_after is None else round(o.ready_after, 2),
                "reengaged_by_itself": o.reengaged_by_itself,
                "note": o.note,
            }
            for o in soak.dropouts
        ],
        "per_kind": per_kind,
        "vehicle_late_ticks": live.late_ticks if live is not None else None,
        "vehicle_skipped_ticks": live.skipped_ticks if live is not None else None,
        "ok": soak.stuck is None
        and all(o.detected and o.within_bound and not o.reengaged_by_itself for o in safety)
        and not any(o.reengaged_by_itself for o in soak.dropouts),
    }


def telemetry_rows(file: Path) -> int | None:
    """Rows in the daemon's telemetry file and its rotated backups; None without a file."""
    files = [file, *sorted(file.parent.glob(file.name + ".[0-9]*"))]
    files = [f for f in files if f.is_file() and not f.name.endswith(".json")]
    if not files:
        return None
    rows = 0
    for f in files:
        with f.open(encoding="utf-8", errors="replace") as handle:
            rows += max(0, sum(1 for _ in handle) - 1)
    return rows


def print_report(data: dict[str, Any]) -> None:
    print(f"soak: {data['minutes']} min at {data['rate_hz']:g} Hz, seed {data['seed']}")
    print(f"  wall time {data['wall_s']} s; stopped early: {data['stopped_early'] or 'no'}")
    print(
        f"  ticks run {data['ticks_run']}, ticks missed {data['ticks_missed']} "
        f"(lateness p50 {data['lateness_p50_ms']} ms, p99 {data['lateness_p99_ms']} ms, "
        f"max {data['lateness_max_ms']} ms)"
    )
    print(
        f"  set-points seen by the ECU {data['setpoints_seen_by_ecu']} of "
        f"{data['setpoints_expected']} expected, {data['setpoints_rejected_by_ecu']} rejected"
    )
    print(f"  tick log rows written {data['telemetry_rows']} vs ticks {data['ticks_run']}")
    daemon_rows = data.get("daemon_telemetry_rows")
    print(
        "  daemon telemetry rows "
        + ("(no file written)" if daemon_rows is None else str(daemon_rows))
        + f" vs ticks {data['ticks_run']}"
    )
    print(
        f"  safety faults: injected {data['safety_faults_injected']}, detected "
        f"{data['safety_faults_detected']}, within bound {data['safety_faults_within_bound']}, "
        f"re-engaged by itself {data['reengaged_by_itself']}"
    )
    print(
        f"  tolerated faults: injected {data['tolerated_injected']}, dropped out "
        f"{data['tolerated_dropped_out']}"
    )
    for d in data["not_injected_dropouts"]:
        print(
            f"  not injected: at {d['at_s']} s, faults {','.join(d['faults'])}, READY after "
            f"{d['ready_after_s']} s, re-engaged by itself: {d['reengaged_by_itself']} "
            f"({d['note']})"
        )
    print("  kind                      n  det  in-bound  worst (s)  bound (s)  faults named")
    for kind, e in sorted(data["per_kind"].items()):
        worst = "-" if e["worst_s"] is None else f"{e['worst_s']:.3f}"
        bound = "-" if e["bound_s"] is None else f"{e['bound_s']:.3f}"
        print(
            f"  {kind:24s} {e['injected']:3d} {e['detected']:4d} {e['within_bound']:9d}"
            f" {worst:>10s} {bound:>10s}  {','.join(e['faults']) or '-'}"
        )
    print(f"  outcome: {'OK' if data['ok'] else 'FAILED'}")


async def main_async(args: argparse.Namespace) -> dict[str, Any]:
    rng = random.Random(args.seed)
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="implementd-soak-"))
    workdir.mkdir(parents=True, exist_ok=True)
    straight, radius = 80.0, 10.0
    lap = 2 * straight + 2 * math.pi * radius
    laps = max(1, math.ceil((args.speed * args.minutes * 60.0 * 1.25 + 20.0) / lap))
    scenario_file = workdir / "soak.toml"
    scenario_file.write_text(
        SCENARIO.format(
            laps=laps,
            straight=straight,
            radius=radius,
            segments=serpentine(laps, straight, radius),
            seed=args.seed,
            rate=args.rate,
            speed=args.speed,
        )
    )
    scenario = load_scenario(scenario_file)
    telemetry = workdir / "telemetry.csv"
    session = LiveSession.create(
        scenario,
        scenario.runs[0],
        workdir,
        speed=args.speed,
        control_rate=args.rate,
        config_extra=f'[telemetry]\nfile = "{telemetry}"\n',
    )
    soak = Soak(session, rng, workdir)
    duration = args.minutes * 60.0
    vehicle = asyncio.create_task(session.vehicle.run(duration=duration + 60.0))
    await session.vehicle.wait_ready()
    daemon = asyncio.create_task(session.daemon.run())
    began = time.monotonic()
    live = None
    try:
        await soak.run(duration)
    finally:
        wall = time.monotonic() - began
        session.vehicle.stop()
        live = await vehicle
        session.daemon.stop()
        await daemon
        soak.close()
    data = report(soak, args, wall, live)
    data["workdir"] = str(workdir)
    data["daemon_telemetry_rows"] = telemetry_rows(telemetry)
    return data


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=100.0, help="control rate, Hz")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--speed", type=float, default=1.0, help="m/s")
    parser.add_argument("--workdir", help="directory for the tick log and the sockets")
    parser.add_argument("--report", help="also write the report as JSON to this file")
    args = parser.parse_args(argv)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    data = asyncio.run(main_async(args))
    print_report(data)
    if args.report:
        Path(args.report).write_text(json.dumps(data, indent=2, default=str) + "\n")
    return 0 if data["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
