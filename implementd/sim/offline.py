"""The offline closed loop: simulated vehicle + estimator + controller, faster than real time.

Theory of operation
-------------------
Time advances in control ticks of 1/rate seconds (t = k / rate, no accumulated drift). At each
tick: a GNSS epoch is produced when one is due (at the GNSS rate, from the true pose, with noise);
the encoder and speed sensor are read; the estimator predicts O's pose for the tick from the last
epoch by dead reckoning (exactly what the daemon does); the controller projects it and runs the
law; the request goes to the actuator (dead time, lag, rate limit, saturation); the plant moves
on to the next tick. The daemon's supervisor decides each tick from the same inputs
(:mod:`implementd.sim.judge`): the law's angle only while ENGAGED (LAW), the angle latched at a
HOLD, otherwise the measured angle (DISABLED: the ECU in manual); where the supervisor would
disengage, the run stops, and its verdict says why, where and when.

Ground truth for telemetry is computed from the true pose with separate path trackers for O and
for T, so ``tool_err`` is the exact y_T whatever the law used. Every row also carries what the
daemon's telemetry has for the same tick (:data:`SIM_EXTRA_HEADER`): the supervisor's mode and
first root fault, ``delta_cmd`` as sent enabled (the law's angle, or HOLD's latched one), the
observer's estimate and the law columns; then the true sliding angles.
"""

from __future__ import annotations

import math
import os
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Final

import numpy as np

from implementd.core.angles import wrap_angle
from implementd.core.controller import Controller, ControlSettings, TickResult
from implementd.core.estimation import EstimatorConfig, Pose2D, PoseEstimator
from implementd.core.geometry import tool_point
from implementd.core.laws import SteeringLimits, ToolErrorSource
from implementd.core.motion_heading import HeadingState
from implementd.core.path import MatchStatus, PathMatch, PathTracker
from implementd.core.sliding import SlidingObserver, SlidingObserverConfig
from implementd.core.sliding_laws import Compensation
from implementd.core.supervisor import CommandKind
from implementd.formats.audit import TICK_HEADER, LawColumns, path_fields, settings_fields
from implementd.formats.telemetry import TelemetryRow, first_fault, write_telemetry
from implementd.sim.dynamic import DynamicVehicle, Ground, slope_equilibrium
from implementd.sim.judge import RunJudge, Verdict, offline_inputs
from implementd.sim.motion_heading import SimulatedMotionHeading
from implementd.sim.scenario import Event, EventKind, Run, Scenario
from implementd.sim.vehicle import GnssSample, SensorModel, SimulatedVehicle, VehicleState

TRUTH_CAPTURE: Final = 20.0  # m, the truth trackers' capture distance (T's adds the reach)


class TruthTrackers:
    """The ground truth of a run, as every simulator judges it (offline, optimal, the plant).

    O's and T's projections on the path from the *true* pose (T exact, from the run's
    implement), each tracked from tick to tick; the run has reached the path's end when O is
    past it or O or T is within ``end_margin`` of it.
    """

    __slots__ = ("_end_s", "_implement", "o", "t")

    def __init__(self, scenario: Scenario, run: Run) -> None:
        path = scenario.path
        self._implement = run.implement
        self._end_s = path.length - scenario.end_margin
        self.o = PathTracker(path, capture_distance=TRUTH_CAPTURE)
        self.t = PathTracker(path, capture_distance=TRUTH_CAPTURE + run.implement.reach)

    def project(
        self, pose: Pose2D
    ) -> tuple[PathMatch | None, tuple[float, float], PathMatch | None]:
        """O's match, T's position and T's match (a match is None beyond the capture)."""
        match_o = self.o.project(pose.x, pose.y, pose.yaw)
        tool = tool_point(pose.x, pose.y, pose.yaw, self._implement)
        return match_o, tool, self.t.project(tool[0], tool[1], pose.yaw)

    def at_end(self, match_o: PathMatch, match_t: PathMatch | None) -> bool:
        """Whether the run is at the path's end, from this tick's matches (see the class)."""
        furthest = max(match_o.s, match_t.s if match_t is not None else -math.inf)
        return match_o.status is MatchStatus.AFTER_END or furthest >= self._end_s


def true_tool_error(match_t: PathMatch | None) -> float | None:
    """y_T, the truth: T's lateral deviation while T projects onto the path, else None."""
    if match_t is None or match_t.status is not MatchStatus.ON_PATH:
        return None
    return match_t.lateral


@dataclass(frozen=True, slots=True)
class RunResult:
    run: Run
    rows: tuple[TelemetryRow, ...]
    completed: bool
    stop_reason: str
    cannot_command_ticks: int
    saturated_ticks: int
    meta: dict[str, object] = field(default_factory=dict)
    sliding: tuple[SlidingSample, ...] = ()
    law_columns: tuple[str, ...] = ()  # per row: formats.audit's law columns (empty: none)
    # per row: the supervisor's mode and first root fault, as the daemon's telemetry has them
    supervisor: tuple[tuple[str, str], ...] = ()
    verdict: Verdict | None = None  # None: not judged (the offline limit, sim.optimal)

    @property
    def label(self) -> str:
        return run_label(self.run)

    @property
    def passed(self) -> bool:
        """The daemon would have driven it through: judged and no failure."""
        return self.verdict is not None and self.verdict.passed

    @property
    def outcome(self) -> str:
        """``ok``, ``FAIL (first failure)`` or, for an unjudged run, how it ended."""
        if self.verdict is None:
            return "ok" if self.completed else self.stop_reason
        if self.verdict.passed:
            return "ok"
        first = self.verdict.failures[0]
        return f"FAIL ({first.describe()})"


def run_label(run: Run) -> str:
    return f"{run.law.value} Ts={run.implement.ts:+.2f} Ty={run.implement.ty:+.2f}"


def start_state(scenario: Scenario, run: Run, crab: float = 0.0) -> VehicleState:
    """O's pose such that T starts at the requested offset (or O at its own offset).

    ``crab`` (rad) turns the body by -crab from the requested heading, for a vehicle whose
    velocity makes the angle ``crab`` (= beta_R) with its body; ``start.run_in`` > 0 moves
    O back by that distance along its velocity (the law engages once it is driven).
    """
    path = scenario.path
    start = replace(scenario.start, heading_offset=scenario.start.heading_offset - crab)
    s0 = min(start.s, path.length)
    px, py = path.point_at(s0)
    heading = path.heading_at(s0)
    if start.lateral_offset is not None:
        lateral = start.lateral_offset
    else:
        # On a straight T's lateral is y_O + Ts sin(h) + Ty cos(h) for a heading offset h.
        heading_offset = start.heading_offset
        lateral = (
            (start.tool_offset or 0.0)
            - run.implement.ts * math.sin(heading_offset)
            - run.implement.ty * math.cos(heading_offset)
        )
    x = px - lateral * math.sin(heading)
    y = py + lateral * math.cos(heading)
    course = heading + start.heading_offset + crab
    x -= start.run_in * math.cos(course)
    y -= start.run_in * math.sin(course)
    return VehicleState(pose=Pose2D(x, y, wrap_angle(heading + start.heading_offset)))


@dataclass(frozen=True, slots=True)
class SlidingSample:
    """Per telemetry row: true and estimated sliding angles (rad) and the law's form."""

    beta_rear: float
    beta_front: float
    estimate_rear: float | None
    estimate_front: float | None
    compensation: Compensation


def make_vehicle(
    scenario: Scenario,
    run: Run,
    sensors: SensorModel,
    speed: float,
    *,
    settled: bool | None = None,
) -> tuple[SimulatedVehicle, float]:
    """The plant at its start, and the steering angle to hold during ``start.run_in``.

    ``settled`` (default: with a run-in) starts the dynamic vehicle in its slope equilibrium
    (eq. D8): already driving along the slope, crabbing, its steering holding it straight.
    """
    if scenario.dynamics.model != "dynamic":
        state = start_state(scenario, run)
        return SimulatedVehicle(model=scenario.vehicle, sensors=sensors, state=state), 0.0
    s0 = min(scenario.start.s, scenario.path.length)
    first = scenario.segment_object_at(s0)
    grip = scenario.grip_at(first, run)
    params = scenario.dynamics.params
    delta, beta = 0.0, 0.0
    if scenario.start.run_in > 0.0 if settled is None else settled:
        delta, beta = slope_equilibrium(params, grip, scenario.vehicle.wheelbase, first.slope)
    state = start_state(scenario, run, crab=beta)
    state.steering_angle = delta
    vehicle = DynamicVehicle(
        model=scenario.vehicle,
        sensors=sensors,
        state=state,
        params=params,
        ground=Ground(grip, first.slope, scenario.path.heading_at(s0) + 0.5 * math.pi),
        implement_ts=run.implement.ts,
        implement_ty=run.implement.ty,
        lateral_velocity=speed * math.tan(beta),
    )
    return vehicle, delta


def ground_at(scenario: Scenario, run: Run, s: float) -> Ground:
    """The ground under O at abscissa ``s``: the segment's grip and slope, uphill to the left."""
    segment = scenario.segment_object_at(s)
    uphill = scenario.path.heading_at(min(max(s, 0.0), scenario.path.length)) + 0.5 * math.pi
    return Ground(scenario.grip_at(segment, run), segment.slope, uphill)


def _event_active(event: Event, t: float, s: float, started: dict[int, float]) -> bool:
    """Whether ``event`` covers time ``t`` (events placed by abscissa start when O passes it)."""
    key = id(event)
    if event.at_t is not None:
        return event.at_t <= t < event.at_t + event.duration
    if key not in started and event.at_s is not None and s >= event.at_s:
        started[key] = t
    return key in started and t < started[key] + event.duration


def simulate(
    scenario: Scenario, run: Run, *, heading: SimulatedMotionHeading | None = None
) -> RunResult:
    """Drive ``run`` through ``scenario`` and return its telemetry.

    ``heading``: a single-antenna receiver whose heading comes from motion
    (:mod:`implementd.sim.motion_heading`) instead of the dual-antenna yaw sample.

    The run is judged as the daemon would (:mod:`implementd.sim.judge`): the daemon's supervisor
    decides every tick from the same inputs; it stops (``completed`` False) where the supervisor
    would disengage (stale GNSS, fix quality, an implausible sliding estimate, |y_T| over
    ``supervisor.max_tool_error``, ...), and :attr:`RunResult.verdict` says ok or FAIL, why,
    where and when.
    """
    vehicle_model = scenario.vehicle
    sensors: SensorModel = scenario.sensors
    if run.seed is not None:
        sensors = replace(sensors, seed=run.seed)
    path = scenario.path
    speed_now = scenario.target_speed(min(scenario.start.s, path.length), run)
    vehicle, held_angle = make_vehicle(scenario, run, sensors, speed_now)
    run_in_left = scenario.start.run_in
    dynamic = vehicle if isinstance(vehicle, DynamicVehicle) else None
    daemon = scenario.daemon
    estimator = PoseEstimator(
        EstimatorConfig(
            wheelbase=vehicle_model.wheelbase,
            lever_arm=sensors.antenna,
            speed_from_can=True,
            receiver_latency=scenario.receiver_latency,
            max_prediction=daemon.prediction_limit(sensors.gnss_rate),
        )
    )
    compensate = (
        run.slip_compensation if run.slip_compensation is not None else scenario.slip_compensation
    )
    settings = ControlSettings(
        law=run.law,
        gains=scenario.gains,
        wheelbase=vehicle_model.wheelbase,
        implement=run.implement,
        limits=SteeringLimits(max_angle=vehicle_model.max_steering_angle),
        tool_error=ToolErrorSource(scenario.tool_error),
        slip_compensation=compensate,
    )
    controller = Controller(path, settings)
    observer: SlidingObserver | None = None
    if compensate:
        observer = SlidingObserver(
            scenario.sliding or SlidingObserverConfig(wheelbase=vehicle_model.wheelbase)
        )
    truth = TruthTrackers(scenario, run)
    # Event noise and the roll sensor draw from their own generator: the main sensor noise
    # sequence stays the same with or without them.
    side_rng = np.random.default_rng([sensors.seed, 7919])

    period = 1.0 / scenario.control_rate
    gnss_every = max(1, round(scenario.control_rate / sensors.gnss_rate))
    latency_ticks = round(scenario.gnss_latency * scenario.control_rate)
    judge = RunJudge(daemon.thresholds(sensors.gnss_rate), scenario.judging, period)
    judge.prime()
    pending: deque[tuple[int, GnssSample, int]] = deque()  # delivery tick, sample, quality
    started: dict[int, float] = {}
    rows: list[TelemetryRow] = []
    extras: list[SlidingSample] = []
    law_columns: list[str] = []
    supervisor: list[tuple[str, str]] = []
    format_law = LawColumns()
    cannot_command = 0
    saturated = 0
    stop_reason = "duration limit"
    completed = False
    max_ticks = int(scenario.duration_limit * scenario.control_rate)
    s_now = scenario.start.s
    prev_inputs: tuple[float, float] | None = None
    for tick in range(max_ticks):
        t = tick * period
        if tick % gnss_every == 0:
            sample = vehicle.measure_gnss()
            quality = 4
            outage = False
            for event in scenario.events:
                if not _event_active(event, t, s_now, started):
                    continue
                if event.kind is EventKind.GNSS_OUTAGE:
                    outage = True
                elif event.kind is EventKind.RTK_FLOAT:
                    quality = 5
                    sample = GnssSample(
                        sample.east + float(side_rng.normal(0.0, event.noise)),
                        sample.north + float(side_rng.normal(0.0, event.noise)),
                        sample.yaw,
                    )
                else:
                    sample = GnssSample(
                        sample.east + event.offset[0], sample.north + event.offset[1], sample.yaw
                    )
            if dynamic is not None and scenario.roll_source:
                sample = _levelled(sample, dynamic, sensors, scenario.roll_noise, side_rng)
            if not outage:
                pending.append((tick + latency_ticks, sample, quality))
        delivered: GnssSample | None = None
        while pending and pending[0][0] <= tick:
            _, delivered, quality = pending.popleft()
            estimator.on_position(delivered.east, delivered.north, quality, t)
            yaw = delivered.yaw if heading is None else _motion_yaw(heading, vehicle, delivered, t)
            epoch_done = estimator.on_heading(yaw, t) if yaw is not None else None
            if observer is not None and epoch_done is not None:
                if prev_inputs is not None:
                    observer.predict(prev_inputs[0], prev_inputs[1], t)
                observer.on_epoch(epoch_done.rear_axle, epoch_done.valid_at, t)
        steering_measured = vehicle.measure_steering()
        speed_measured = vehicle.measure_speed()
        sliding_estimate = None
        if observer is not None:
            if prev_inputs is not None:
                observer.predict(prev_inputs[0], prev_inputs[1], t)
            sliding_estimate = observer.estimate()
        prev_inputs = (speed_measured, steering_measured)
        uncertain = _heading_uncertain(heading)
        if run_in_left > 0.0:
            # Driving up to the start: steering held, law not engaged, nothing recorded; the
            # supervisor sees the GNSS (its fix debounce), not engaged.
            judge.decide(
                offline_inputs(t, estimator, None, heading_uncertain=uncertain),
                t,
                s_now,
                started=False,
            )
            vehicle.command(held_angle, t)
            vehicle.step(period, speed_now)
            run_in_left -= speed_now * period
            continue
        estimate = estimator.predict(t, steering_angle=steering_measured, can_speed=speed_measured)
        result: TickResult | None = None
        if estimate is not None:
            result = controller.tick(
                estimate.pose, speed_measured, steering_measured, sliding_estimate
            )
        true_pose = vehicle.state.pose
        match_o, _tool, match_t = truth.project(true_pose)
        if match_o is None:
            stop_reason = "vehicle left the path's capture distance"
            break
        s_now = match_o.s
        fault = None if sliding_estimate is None else sliding_estimate.fault
        inputs = offline_inputs(
            t,
            estimator,
            result,
            sliding_fault=None if fault is None else fault.value,
            h5_ok=controller.h5_ok(),
            heading_uncertain=uncertain,
        )
        source = None if result is None else result.tool_lateral_source
        decision = judge.decide(inputs, t, s_now, started=True, tool_source=source)
        command = None if result is None else result.command
        law_angle = None if command is None else command.angle
        angle = judge.angle(decision, law_angle, steering_measured)
        command_angle = law_angle if decision.command is CommandKind.LAW else None
        saturated_now = command_angle is not None and command is not None and command.saturated
        saturated += saturated_now
        if command_angle is None:
            cannot_command += 1
        vehicle.command(angle, t)
        compensation = Compensation.OFF if result is None else result.compensation
        tool_err = true_tool_error(match_t)
        judge.observe(decision, t, s_now, tool_err, saturated_now)
        # delta_cmd as the daemon's: what is sent enabled (the law's angle, HOLD's latched one)
        held = decision.command is CommandKind.HOLD
        sent = angle if held or command_angle is not None else None
        rows.append(
            truth_row(
                t,
                match_o,
                true_pose,
                scenario.segment_at(match_o.s),
                tool_err,
                (sent, steering_measured, speed_measured),
            )
        )
        law_columns.append(format_law(settings, result, decision.command.value))
        supervisor.append((decision.mode.value, first_fault(decision.faults)))
        true_beta = (
            dynamic.sliding_angles() if dynamic is not None else (vehicle_model.side_slip, 0.0)
        )
        extras.append(
            SlidingSample(
                true_beta[0],
                true_beta[1],
                None if sliding_estimate is None else sliding_estimate.beta_rear,
                None if sliding_estimate is None else sliding_estimate.beta_front,
                compensation,
            )
        )
        stopped = judge.stopped
        if stopped is not None:
            stop_reason = f"the daemon would stop: {stopped.reason}"
            break
        if truth.at_end(match_o, match_t):
            stop_reason = "path end"
            completed = True
            break
        if dynamic is not None:
            dynamic.set_ground(ground_at(scenario, run, match_o.s))
        target = scenario.target_speed(match_o.s, run)
        step = scenario.acceleration * period
        speed_now = min(max(target, speed_now - step), speed_now + step)
        vehicle.step(period, speed_now)
    meta: dict[str, object] = {
        # the figures' legend: a compensated run must not look like its plain twin
        "label": run_label(run) + (" slip-compensated" if compensate else ""),
        "law": run.law.value,
        "ts": run.implement.ts,
        "ty": run.implement.ty,
        "implement": run.implement.name,
        "scenario": scenario.name,
        "seed": sensors.seed,
        "speed": scenario.speed if run.speed is None else run.speed,
        "control_rate": scenario.control_rate,
        "tool_error": scenario.tool_error,
        "segments": [[seg.name, seg.start, seg.end] for seg in scenario.segments],
        "vehicle_model": scenario.dynamics.model,
        "slip_compensation": compensate,
        "settings": {"t": 0.0, **settings_fields(settings), **path_fields(path)},
    }
    if run.grip is not None:
        meta["grip"] = run.grip
    return RunResult(
        run=run,
        rows=tuple(rows),
        completed=completed,
        stop_reason=stop_reason,
        cannot_command_ticks=cannot_command,
        saturated_ticks=saturated,
        meta=meta,
        sliding=tuple(extras),
        law_columns=tuple(law_columns),
        supervisor=tuple(supervisor),
        verdict=judge.verdict(),
    )


# The daemon's columns after the base ones (the same names, order and encoding: a daemon's
# header is a prefix of a simulator's), then the truth the daemon does not have.
SIM_EXTRA_HEADER: tuple[str, ...] = (*TICK_HEADER, "true_beta_rear", "true_beta_front")


def write_result(file: str | os.PathLike[str], result: RunResult) -> None:
    """``result``'s telemetry file and sidecar: the truth, the supervisor's mode and first root
    fault, the observer's sliding angles and the law's form, the law columns, then the true
    sliding angles (docs/telemetry.md)."""

    def angle(value: float | None) -> str:
        return "" if value is None or not math.isfinite(value) else f"{value:.6f}"

    extra: tuple[str, ...] = ()
    count = len(result.rows)
    if result.law_columns and len(result.sliding) == len(result.supervisor) == count:
        extra = tuple(
            f"{mode},{fault},{angle(b.estimate_rear)},{angle(b.estimate_front)},"
            f"{b.compensation.value},{law},{angle(b.beta_rear)},{angle(b.beta_front)}"
            for (mode, fault), b, law in zip(
                result.supervisor, result.sliding, result.law_columns, strict=True
            )
        )
    write_telemetry(
        file,
        result.rows,
        result.meta,
        extra_header=SIM_EXTRA_HEADER if extra else (),
        extra=extra,
    )


def truth_row(
    t: float,
    match: PathMatch,
    pose: Pose2D,
    segment: str,
    tool_err: float | None,
    steering: tuple[float | None, float, float],
) -> TelemetryRow:
    """A telemetry row of the truth: O's true ``pose`` and its projection ``match``, the true
    y_T, and ``steering`` = (commanded angle or None, measured angle, speed)."""
    delta_cmd, delta_meas, v = steering
    return TelemetryRow(
        t=t,
        s=match.s,
        segment=segment,
        x=pose.x,
        y=pose.y,
        psi=pose.yaw,
        lat_err=match.lateral,
        ang_err=match.angular if match.angular is not None else math.nan,
        curvature=match.curvature,
        tool_err=tool_err,
        delta_cmd=delta_cmd,
        delta_meas=delta_meas,
        v=v,
    )


def _heading_uncertain(heading: SimulatedMotionHeading | None) -> bool:
    """A heading from motion that the filter has but not usable yet (as Connection says)."""
    last = None if heading is None else heading.last
    return last is not None and last.state in (HeadingState.ACQUIRING, HeadingState.UNCERTAIN)


def _levelled(
    sample: GnssSample,
    vehicle: DynamicVehicle,
    sensors: SensorModel,
    roll_noise: float,
    rng: np.random.Generator,
) -> GnssSample:
    """The antenna position a receiver reporting roll gives the estimator on a slope: the
    lever arm levelled with the measured roll (issue 13's tilt-compensated lever arm)."""
    roll = vehicle.roll() + float(rng.normal(0.0, roll_noise)) if roll_noise else vehicle.roll()
    arm = sensors.antenna
    across = arm.y * math.cos(roll) - arm.z * math.sin(roll) - arm.y
    c, s = math.cos(sample.yaw), math.sin(sample.yaw)
    return GnssSample(sample.east + across * s, sample.north - across * c, sample.yaw)


def _motion_yaw(
    heading: SimulatedMotionHeading, vehicle: SimulatedVehicle, sample: GnssSample, t: float
) -> float | None:
    state = vehicle.state
    return heading.epoch(
        t=t,
        antenna_east=sample.east,
        antenna_north=sample.north,
        true_yaw=state.pose.yaw,
        true_speed=state.speed,
        true_steering=state.steering_angle,
        measured_speed=vehicle.measure_speed(),
        measured_steering=vehicle.measure_steering(),
    )


@dataclass(frozen=True, slots=True)
class ErrorStats:
    """|y_T| statistics over a set of samples (m)."""

    count: int
    median: float
    p95: float
    max: float


def error_stats(values: np.ndarray) -> ErrorStats:
    finite = np.abs(values[np.isfinite(values)])
    if finite.size == 0:
        return ErrorStats(0, math.nan, math.nan, math.nan)
    return ErrorStats(
        count=int(finite.size),
        median=float(np.median(finite)),
        p95=float(np.percentile(finite, 95.0)),
        max=float(np.max(finite)),
    )


def tool_errors(result: RunResult) -> np.ndarray:
    return np.asarray(
        [math.nan if r.tool_err is None else r.tool_err for r in result.rows], dtype=float
    )


def stats_by_segment(result: RunResult, segment_names: tuple[str, ...]) -> dict[str, ErrorStats]:
    errors = tool_errors(result)
    labels = np.asarray([r.segment for r in result.rows])
    stats = {"all": error_stats(errors)}
    for name in segment_names:
        stats[name] = error_stats(errors[labels == name])
    return stats


def settling_distance(result: RunResult, band: float = 0.05) -> float | None:
    """Distance travelled by O from the start until |y_T| stays within ``band`` for good."""
    errors = tool_errors(result)
    if errors.size == 0 or not np.isfinite(errors[-1]) or abs(errors[-1]) >= band:
        return None
    outside = np.nonzero(~(np.abs(errors) < band))[0]
    s = np.asarray([r.s for r in result.rows])
    if outside.size == 0:
        return 0.0
    last = int(outside[-1]) + 1
    return float(s[last] - s[0])


def recovery_distance(result: RunResult, segment: str, band: float = 0.05) -> float | None:
    """Distance from the start of ``segment`` until |y_T| stays within ``band`` within it."""
    rows = [row for row in result.rows if row.segment == segment]
    if not rows:
        return None
    errors = np.asarray([math.nan if r.tool_err is None else r.tool_err for r in rows])
    if not np.isfinite(errors[-1]) or abs(errors[-1]) >= band:
        return None
    outside = np.nonzero(~(np.abs(errors) < band))[0]
    if outside.size == 0:
        return 0.0
    return float(rows[min(int(outside[-1]) + 1, len(rows) - 1)].s - rows[0].s)
