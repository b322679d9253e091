"""The simulated vehicle behind the wires, stepped by the caller: plant, vehicle side, truth.

Theory of operation
-------------------
:class:`SimulatedPlant` joins the plant (:class:`~implementd.sim.vehicle.SimulatedVehicle`:
kinematic bicycle, steering actuator, seeded sensor noise), started at
:func:`~implementd.sim.offline.start_state` and driven at a constant forward speed, to its
:class:`~implementd.sim.peer.VehicleSide` (sensor bytes and frames, the ECU's set-point
handling) and keeps the ground truth. It is sans-IO: the caller owns time and the wires.
Units SI; signs per docs/conventions.md (yaw CCW from east, delta > 0 left, y > 0 left of
the path).

Per :meth:`SimulatedPlant.tick` at simulated time t (the caller's ``now`` stamps set-point
timeouts): the vehicle side is polled (injections, the GNSS epoch, the ECU's decision, the
sensor frames when due); the ECU's request goes to the actuator; a telemetry row is taken from
the truth. :meth:`SimulatedPlant.advance` then moves the plant on.

Ground truth. Rows (:class:`~implementd.formats.telemetry.TelemetryRow`) come from the true
pose projected onto the path by one tracker for O and one for T
(:func:`~implementd.core.geometry.tool_point`), so ``tool_err`` is the exact implement error
y_T whatever the daemon believes. The run ends ("path end") once O passes the path's end or O
or T reaches ``path.length - end_margin``.
"""

from __future__ import annotations

from array import array
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from implementd.core.estimation import Pose2D, antenna_from_rear_axle
from implementd.formats.telemetry import TelemetryRow
from implementd.sim.dynamic import DynamicVehicle
from implementd.sim.offline import (
    ErrorStats,
    TruthTrackers,
    error_stats,
    ground_at,
    make_vehicle,
    start_state,
    true_tool_error,
    truth_row,
)
from implementd.sim.peer import EcuDecision, ManualReason, VehicleOutput, VehicleSide
from implementd.sim.scenario import Run, Scenario
from implementd.sim.vehicle import SimulatedVehicle

__all__ = ["LiveTruth", "PlantTick", "SimulatedPlant"]


@dataclass(frozen=True, slots=True)
class LiveTruth:
    """The plant's true state now (SI). ``s``/``lateral``/``tool_error`` are None off the path."""

    t: float
    pose: Pose2D  # of O
    steering_angle: float
    speed: float
    antenna: tuple[float, float]  # ENU m
    tool: tuple[float, float]  # T, ENU m
    s: float | None
    lateral: float | None  # y of O
    tool_error: float | None  # exact y_T
    segment: str | None
    engaged: bool  # the ECU is steering to a set-point
    steering_request: float  # what the ECU asks of the actuator
    manual_reason: ManualReason | None


@dataclass(frozen=True, slots=True)
class PlantTick:
    """One tick's output: what to send, whether the ECU changed state, and why to stop."""

    output: VehicleOutput
    ecu_changed: bool  # engaged or manual reason differs from the previous tick's
    end: str | None  # "path end", or None to go on


class SimulatedPlant:
    """Plant + vehicle side + ground truth; see the module doc. ``now`` is the caller's
    monotonic time at construction (the ECU latches the initial wheel angle then)."""

    def __init__(
        self,
        scenario: Scenario,
        run: Run,
        side: VehicleSide,
        *,
        speed: float,
        now: float = 0.0,
        max_rows: int | None = None,
    ) -> None:
        self.scenario = scenario
        self.run_spec = run
        self.side = side
        self.speed = speed
        if scenario.dynamics.model == "dynamic":
            # The dynamic single-track plant (sliding, slope) -- sim.dynamic; its ground follows
            # the segment under O in advance().
            # Live runs engage at the start itself (no run-in), already sliding in equilibrium.
            at_start = replace(scenario, start=replace(scenario.start, run_in=0.0))
            self.vehicle, _ = make_vehicle(
                at_start, run, scenario.sensors, speed, settled=scenario.start.run_in > 0.0
            )
            # A roll source, live: the receiver's fix is tilt-compensated (the daemon has no
            # roll input of its own yet; issue 13 levels the lever arm in the estimator).
            if isinstance(self.vehicle, DynamicVehicle):
                self.vehicle.tilt_compensated = scenario.roll_source
            state = self.vehicle.state
        else:
            state = start_state(scenario, run)
            self.vehicle = SimulatedVehicle(
                model=scenario.vehicle, sensors=scenario.sensors, state=state
            )
        state.speed = speed
        self._trackers = TruthTrackers(scenario, run)
        self._rows: deque[TelemetryRow] = deque(maxlen=max_rows)
        self._abs_tool_errors = array("d")
        self._initial_steering = state.steering_angle
        self._decision: EcuDecision = side.ecu.decide(now, state.steering_angle)
        self.engaged_ticks = 0
        self.manual_ticks = 0
        self.disengagements = 0  # engaged -> manual transitions
        self.off_path_ticks = 0  # no row: O outside the tracker's capture distance
        self._truth = self._observe(0.0)

    @property
    def truth(self) -> LiveTruth:
        """Ground truth at the latest tick."""
        return self._truth

    @property
    def decision(self) -> EcuDecision:
        return self._decision

    @property
    def rows(self) -> tuple[TelemetryRow, ...]:
        return tuple(self._rows)

    def tool_error_stats(self) -> ErrorStats:
        """|y_T| over every row with a y_T (also those dropped by ``max_rows``)."""
        return error_stats(np.frombuffer(self._abs_tool_errors, dtype=np.float64))

    def tick(self, t: float, now: float) -> PlantTick:
        state = self.vehicle.state
        output = self.side.poll(t, self.vehicle, wheel_angle=state.steering_angle, now=now)
        decision = output.decision
        previous = self._decision
        changed = decision.engaged != previous.engaged or decision.reason != previous.reason
        if previous.engaged and not decision.engaged:
            self.disengagements += 1
        self._decision = decision
        if decision.engaged:
            self.engaged_ticks += 1
        else:
            self.manual_ticks += 1
        self.vehicle.command(decision.request, state.time)
        return PlantTick(output, changed, self._record(t))

    def advance(self, duration: float) -> None:
        """Move the plant on by ``duration`` s at the run's speed."""
        vehicle = self.vehicle
        if isinstance(vehicle, DynamicVehicle) and self._truth.s is not None:
            vehicle.set_ground(ground_at(self.scenario, self.run_spec, self._truth.s))
        vehicle.step(duration, self.speed)

    def _observe(self, t: float) -> LiveTruth:
        state = self.vehicle.state
        pose = state.pose
        match_o, tool, match_t = self._trackers.project(pose)
        decision = self._decision
        return LiveTruth(
            t=t,
            pose=pose,
            steering_angle=state.steering_angle,
            speed=state.speed,
            antenna=antenna_from_rear_axle(pose, self.scenario.sensors.antenna),
            tool=tool,
            s=None if match_o is None else match_o.s,
            lateral=None if match_o is None else match_o.lateral,
            tool_error=true_tool_error(match_t),
            segment=None if match_o is None else self.scenario.segment_at(match_o.s),
            engaged=decision.engaged,
            steering_request=decision.request,
            manual_reason=decision.reason,
        )

    def _record(self, t: float) -> str | None:
        truth = self._observe(t)
        self._truth = truth
        if truth.s is None or truth.lateral is None:
            self.off_path_ticks += 1
            return None
        match_o = self._trackers.o.last
        match_t = self._trackers.t.last
        if match_o is None:  # pragma: no cover - _observe just matched
            return None
        pose = truth.pose
        side = self.side
        self._rows.append(
            truth_row(
                t,
                match_o,
                pose,
                truth.segment or "",
                truth.tool_error,
                (
                    self._decision.setpoint,
                    self._initial_steering if side.last_steering is None else side.last_steering,
                    self.speed if side.last_speed is None else side.last_speed,
                ),
            )
        )
        if truth.tool_error is not None:
            self._abs_tool_errors.append(abs(truth.tool_error))
        if self._trackers.at_end(match_o, match_t):
            return "path end"
        return None
