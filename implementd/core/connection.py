"""The daemon's sans-IO connection object: bytes and frames in, one snapshot per tick out.

Theory of operation
-------------------
Modelled on h11's ``Connection``: one object owns every input's state, and the I/O edge only
moves bytes and frames into it and frames out of it. Entry points, each with the monotonic time
of receipt:

- :meth:`Connection.on_gnss_bytes` -- a chunk from the GNSS serial port, framed by the
  configured :class:`~implementd.core.inputs.GnssFramer` (NMEA by default);
  :meth:`Connection.on_gnss_lost` when the port is lost (the framer is flushed);
- :meth:`Connection.on_can_frame` -- any CAN frame: error frames go to :class:`BusHealth`,
  the others to the :class:`~implementd.core.inputs.VehicleProtocol` (the DBC contract by
  default), which validates them into readings;
- :meth:`Connection.on_send_result` -- the outcome of each ``bus.send`` of a frame it produced;
- operator requests (:meth:`request_engage`, :meth:`request_disengage`, :meth:`load_path`,
  :meth:`apply_settings`), between ticks.

Every control tick, :meth:`Connection.tick` computes, for the instant ``now``, once:

    estimator (pose of O predicted to now)  ->  controller (projection + law)
        ->  supervisor (mode, faults, what may be commanded)  ->  set-point frames,

and returns it as one flat, immutable :class:`Snapshot` that the daemon (frames to send, mode
transitions to log), the telemetry, status replies and CTRL_STATUS all read.

What goes on the wire follows the supervisor's decision only:

- LAW (ENGAGED, no fault): the law's saturated angle, enable set;
- HOLD (ENGAGED, the law refuses only because the vehicle is (nearly) stopped): the angle
  measured when the hold began, enable set;
- DISABLED (STANDBY, READY, FAULT): enable cleared and the angle at the *measured* angle (the
  last plausible one once the encoder is stale, 0 when it was never heard), never the last
  commanded angle, so an ECU that ignored the enable bit would still not move the wheel.

One owner per fact: the vehicle protocol owns each CAN input's receive state (freshness,
counters, rejections); the estimator owns the GNSS epoch (pairing, fix quality, receipt
times); the connection owns the latest plausible steering angle and speed (the estimator gets
them as arguments); :class:`BusHealth` owns the bus state and the send outcomes.

y_T (:attr:`Snapshot.tool_lateral`, one definition, :attr:`TickResult.tool_lateral`): the
projection of the estimated T when it falls on the path, else the law's y_T (eq. RelationEcart
with ``tool_error = "formula"``). The supervisor, CTRL_STATUS, status replies and telemetry all
use this value; what the law itself used is :attr:`Snapshot.law_tool_lateral`.

Geodesy: GGA positions are converted to the path's local ENU frame at its datum (a path without
a datum cannot be driven from GNSS). A new epoch that lands more than ``max_position_jump`` m
from where dead reckoning put O is not used: the estimator restarts from the next epoch and the
jump is counted (RTK re-fixes and multipath produce such jumps; a controller must not steer
half a metre in one tick because of them).

Settings (law, gains, implement) are one frozen value swapped between ticks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from types import MappingProxyType
from typing import Final, NamedTuple, Protocol

import can

from implementd.core.controller import Controller, ControlSettings, TickResult
from implementd.core.estimation import (
    EstimatorConfig,
    Pose2D,
    PoseEstimate,
    PoseEstimator,
    antenna_from_rear_axle,
    dead_reckoning_limit,
)
from implementd.core.geodesy import Datum, geodetic_to_enu
from implementd.core.inputs import (
    ControllerReport,
    GnssFramer,
    InputKind,
    VehicleProtocol,
)
from implementd.core.laws import CannotCommand, LawName, SteeringCommand
from implementd.core.motion_heading import HeadingState, MotionHeadingInput
from implementd.core.path import Path, PathMatch
from implementd.core.sliding import ObserverState, SlidingObserver
from implementd.core.sliding_laws import Compensation
from implementd.core.states import BusState, MatchStatus
from implementd.core.supervisor import (
    CommandKind,
    Fault,
    Mode,
    RequestResult,
    Supervisor,
    SupervisorInputs,
    Transition,
    describe_faults,
    first_root,
    root_faults,
)
from implementd.errors import CanEncodeError, ConfigError
from implementd.formats.config import DaemonConfig
from implementd.protocol.can import BusHealth, EcuStatus, SpeedReading, SteeringReading
from implementd.protocol.gnss import make_receiver
from implementd.protocol.nmea import FixQuality, GgaFix, HeadingReading
from implementd.protocol.nmea import SpeedReading as VtgSpeed

__all__ = [
    "CanInputs",
    "Connection",
    "Counters",
    "GnssStamps",
    "Snapshot",
    "law_refusal",
    "supervisor_inputs",
]

# How far past the configured steering limit a measured angle may be (mechanical compliance,
# encoder offset) before it is taken for a broken encoder.
_ENCODER_MARGIN: Final = math.radians(5.0)
# |y_T| at or beyond this is not reported on CTRL_STATUS (its Y_T signal spans +-30 m).
_STATUS_MAX_Y_T: Final = 30.0
_FAULT_ORDER: Final = tuple(Fault)
# An enum's .value is a property (a call each read): the tick maps its members instead.
_SLIDING_STATE: Final[Mapping[ObserverState, str]] = MappingProxyType(
    {state: state.value for state in ObserverState}
)
_COMPENSATION: Final[Mapping[Compensation, str]] = MappingProxyType(
    {form: form.value for form in Compensation}
)
# Enum members the tick reads, bound once: an enum class attribute costs ~0.17 us a read on
# CPython 3.11 (EnumType lookup), a module global ~0.01 us (timeit on this machine).
_STEERING: Final = InputKind.STEERING
_SPEED: Final = InputKind.SPEED
_READINESS: Final = InputKind.READINESS
_LAW: Final = CommandKind.LAW
_HOLD: Final = CommandKind.HOLD
_IDLE: Final = ObserverState.IDLE
_SPEED_TOO_LOW: Final = CannotCommand.SPEED_TOO_LOW


class _InForce(NamedTuple):
    """What a tick reads that changes only with the settings or the path (between ticks).

    Rebuilt by load_path, unload_path and apply_settings, the only ways they change (the
    controller is not to be replaced or re-applied behind the connection's back).
    """

    controller: Controller | None
    settings: ControlSettings
    h5_ok: bool  # the controller's h5_ok() (False without a path); computed once per change
    path: Path | None


class Snapshot(NamedTuple):
    """Everything one tick computed, flat. None = the daemon did not have it (never NaN).

    Angles in radians, lengths in metres, times in monotonic seconds. Pose of O in the path's
    local ENU frame; ``s``..``path_status`` its projection; ``tool_lateral`` is y_T (see the
    module doc); ``law_*`` what the law returned. ``frames`` are to be sent now, in order.

    A named tuple (immutable, typed, like :class:`~implementd.core.inputs.InputStatus`): built
    once per tick, a frozen dataclass of this many fields cost about a tenth of the tick
    (``object.__setattr__`` per field); read by attribute like one (docs/performance.md).
    """

    at: float
    frames: tuple[can.Message, ...]
    # the decision
    mode: Mode
    faults: frozenset[Fault]
    first_fault: Fault | None  # the first root cause in Fault order (CTRL_STATUS, telemetry)
    law_reason: str | None
    command_kind: CommandKind
    transitions: tuple[Transition, ...]
    hold_since: float | None
    angle: float
    enabled: bool
    # the estimate and the measurements
    x: float | None
    y: float | None
    yaw: float | None
    speed: float | None
    estimate_age: float | None
    fix_quality: int | None
    measured_angle: float | None
    # projection and law
    path_loaded: bool
    s: float | None
    lateral: float | None
    angular: float | None
    curvature: float | None
    curvature_rate: float | None
    path_status: MatchStatus | None
    tool_lateral: float | None
    law_tool_lateral: float | None
    law: LawName
    law_angle: float | None
    law_unsaturated: float | None
    saturated: bool | None
    cannot_command: CannotCommand | None
    h5_ok: bool
    # the bus
    can_state: BusState
    # counts since start (the breakdown per reason: Connection.counters())
    ticks: int
    epochs: int
    can_rejected: int
    sends_failed: int
    # the sliding observer (core.sliding) and the law's form (core.sliding_laws.Compensation)
    beta_rear: float | None = None
    beta_front: float | None = None
    sliding_state: str = "idle"
    compensation: str = "off"
    # For the telemetry's law columns and sidecar (references, not copies; not in as_dict):
    # the settings in force, the controller's result (the law's inputs and outputs), the path.
    settings: ControlSettings | None = None
    law_tick: TickResult | None = None
    path: Path | None = None
    # the name of the path segment at s, when the path names its segments (core.path)
    segment: str | None = None

    @property
    def reasons(self) -> tuple[str, ...]:
        """Human-readable fault lines, in :class:`Fault` order (built on demand)."""
        return describe_faults(self.faults, self.law_reason)

    @property
    def root_faults(self) -> frozenset[Fault]:
        """The root causes among ``faults``; the others are their symptoms (supervisor)."""
        return root_faults(self.faults)

    def as_dict(self) -> dict[str, object]:
        """The snapshot as one flat JSON-able mapping: enums as their values, no frames."""
        out: dict[str, object] = {}
        for f in _SNAPSHOT_FIELDS:
            value = getattr(self, f)
            if isinstance(value, frozenset):
                value = [fault.value for fault in _FAULT_ORDER if fault in value]
            elif isinstance(value, tuple):
                continue
            elif hasattr(value, "value"):
                value = value.value
            out[f] = value
        return out


_SNAPSHOT_FIELDS: Final = tuple(
    name for name in Snapshot._fields if name not in ("settings", "law_tick", "path")
)


@dataclass(frozen=True, slots=True)
class Counters:
    """Counts since start, each from its one owner (for status replies and summaries)."""

    ticks: int
    gnss: Mapping[str, int]  # framer stats, epochs, unpaired, jumps, ignored events
    can_rejected: Mapping[str, int]  # per reason, non-zero only (error frames included)
    bus: Mapping[str, int]  # BusHealth counters (error frames per class, sends ok/failed)
    core: Mapping[str, int]  # encoder implausible, encode errors


class GnssStamps(Protocol):
    """What the supervisor reads of the GNSS side (:class:`PoseEstimator` is one)."""

    @property
    def gnss_at(self) -> float | None: ...

    @property
    def fix_quality(self) -> int | None: ...

    @property
    def heading_at(self) -> float | None: ...


class CanInputs(NamedTuple):
    """The vehicle side of a tick's supervisor inputs: CAN receipt times (monotonic s, None =
    never), the readings' flags, the bus: :class:`SupervisorInputs`' fields ``encoder_at`` ..
    ``can_send_failed_at``, in its order (tested). A named tuple: built every tick."""

    encoder_at: float | None
    encoder_valid: bool
    speed_at: float | None
    speed_from_can: bool
    ecu_at: float | None
    autosteer_available: bool
    ecu_override: bool
    ecu_fault: bool
    can_state: BusState | None
    can_send_failed_at: float | None


def supervisor_inputs(
    gnss: GnssStamps,
    result: TickResult | None,
    can_side: CanInputs,
    *,
    path_loaded: bool = True,
    sliding_fault: str | None = None,
    h5_ok: bool = True,
    heading_uncertain: bool = False,
    position_jump: bool = False,
) -> SupervisorInputs:
    """One tick's supervisor inputs from its pieces: the GNSS stamps, the controller's tick
    (``result`` None: no projection, no law), the vehicle side. The one mapping from a
    controller result to what the supervisor judges (y, y_T, the law's refusal), shared by
    :meth:`Connection.tick` and the offline simulator."""
    match = None if result is None else result.match
    command = None if result is None else result.command
    law_reason, speed_too_low = law_refusal(
        None if command is None else command.cannot_command, sliding_fault
    )
    return SupervisorInputs(
        gnss.gnss_at,  # gnss_at
        gnss.fix_quality,  # fix_quality
        gnss.heading_at,  # heading_at
        *can_side,  # encoder_at .. can_send_failed_at, in SupervisorInputs' order (tested)
        path_loaded,  # path_loaded
        None if match is None else match.status,  # path_status
        None if match is None else match.lateral,  # lateral
        None if result is None else result.tool_lateral,  # tool_lateral
        law_reason,  # law_cannot_command
        speed_too_low,  # law_speed_too_low
        h5_ok,  # h5_ok
        heading_uncertain,  # heading_uncertain
        position_jump,  # position_jump
    )


def law_refusal(cannot: CannotCommand | None, sliding_fault: str | None) -> tuple[str | None, bool]:
    """What the supervisor reads of the law's answer: ``(law_cannot_command, law_speed_too_low)``.

    The low-speed refusal is not a fault (the supervisor HOLDs); any other refusal, or a sliding
    fault of the observer the law is compensating with (``sliding_fault``: an implausible
    estimate is a fault, never a command, core.sliding), is the reason of a fault. Shared by
    :meth:`Connection.tick` and the offline simulator (one mapping, one supervisor).
    """
    if cannot is _SPEED_TOO_LOW:
        return sliding_fault, True
    if cannot is not None:
        return cannot.value, False
    return sliding_fault, False


class Connection:
    """Owns every input's state and makes one decision per tick; no I/O, no clock."""

    def __init__(
        self,
        config: DaemonConfig,
        vehicle: VehicleProtocol,
        path: Path | None,
        *,
        gnss: GnssFramer | None = None,
    ) -> None:
        self.config = config
        self.vehicle = vehicle
        self.gnss: GnssFramer = (
            gnss
            if gnss is not None
            else make_receiver(
                config.gnss.protocol,
                max_line_length=config.gnss.max_line_length,
                baseline_azimuth=config.gnss.baseline_azimuth,
            )
        )
        motion = config.motion_heading
        self._motion: MotionHeadingInput | None = (
            MotionHeadingInput(motion, speed_from_can=config.can.speed_from_can)
            if config.heading_source == "motion" and motion is not None
            else None
        )
        self.bus_health = BusHealth()
        self.supervisor = Supervisor(config.supervisor)
        self.estimator = PoseEstimator(
            EstimatorConfig(
                wheelbase=config.vehicle.wheelbase,
                lever_arm=config.vehicle.antenna,
                receiver_latency=config.gnss.receiver_latency,
                pairing_window=config.gnss.pairing_window,
                max_prediction=dead_reckoning_limit(
                    config.max_prediction, config.supervisor.gnss_max_age
                ),
                speed_from_can=config.can.speed_from_can,
            )
        )
        self._settings = ControlSettings(
            law=config.control.law,
            gains=config.control.gains,
            wheelbase=config.vehicle.wheelbase,
            implement=config.implement,
            limits=config.limits,
            tool_error=config.control.tool_error,
            slip_compensation=config.control.slip_compensation,
        )
        self.sliding = SlidingObserver(config.sliding_observer)
        self.controller: Controller | None = None
        self._datum: Datum | None = None
        self.max_position_jump = 0.5
        self._encoder_limit = config.vehicle.max_steering_angle + _ENCODER_MARGIN
        # read every tick; fixed for the daemon's life (config is not reloaded, settings are)
        self._encoder_max_age = config.supervisor.encoder_max_age
        self._speed_from_can = config.can.speed_from_can
        self._steering: SteeringReading | None = None  # last plausible encoder reading
        self._steering_implausible = False
        self._speed: SpeedReading | None = None
        self._ecu: EcuStatus | None = None
        self._hold_angle: float | None = None
        self._jumped = False  # the pose was dropped for a position jump, no epoch since
        self._ticks = 0
        self._counts: dict[str, int] = dict.fromkeys(
            (
                "fix_without_path",
                "position_jumps",
                "vtg_ignored",
                "receiver_headings_ignored",
                "encoder_implausible",
                "setpoint_encode_errors",
                "status_encode_errors",
            ),
            0,
        )
        self._ignored: dict[str, int] = {}
        period = vehicle.status_period
        self._status_period = period
        self._next_status_at: float | None = None
        self._last: Snapshot | None = None
        self._in_force = _InForce(None, self._settings, False, None)
        if path is not None:
            self.load_path(path)

    # -- configuration ------------------------------------------------------------------------

    @property
    def settings(self) -> ControlSettings:
        return self._settings

    @property
    def mode(self) -> Mode:
        return self.supervisor.mode

    @property
    def snapshot(self) -> Snapshot | None:
        """The last tick's snapshot; None before the first tick."""
        return self._last

    def load_path(self, path: Path) -> None:
        """Install a path (between ticks); the estimator and trackers start afresh."""
        if path.datum is None:
            raise ConfigError(
                "path.file",
                f"path '{path.name}' has no datum: GNSS positions cannot be placed on it",
            )
        self._datum = path.datum
        self.controller = Controller(
            path, self._settings, capture_distance=self.config.path.capture_distance
        )
        self.estimator.invalidate()
        self._jumped = False
        self._settings_changed()

    def unload_path(self) -> None:
        """Drop the path (between ticks): no_path until one is loaded."""
        self.controller = None
        self._datum = None
        self.estimator.invalidate()
        self._jumped = False
        self._settings_changed()

    def apply_settings(self, settings: ControlSettings) -> None:
        self._settings = settings
        if self.controller is not None:
            self.controller.apply(settings)
        self._settings_changed()

    def _settings_changed(self) -> None:
        controller = self.controller
        self._in_force = _InForce(
            controller,
            self._settings,
            controller.h5_ok() if controller is not None else False,
            controller.path if controller is not None else None,
        )

    # -- inputs ---------------------------------------------------------------------------------

    def on_gnss_bytes(self, data: bytes, at: float) -> None:
        """A chunk read from the GNSS port at ``at``; complete sentences are used at once."""
        for event in self.gnss.feed(data, at):
            self.on_gnss_event(event)

    def on_gnss_lost(self, at: float, keep_pending: bool = True) -> None:
        """The GNSS port was lost (or closed: ``keep_pending`` False).

        The framer is flushed so that its pending bytes cannot join those of the next
        connection; a complete pending sentence is still used unless ``keep_pending`` is False.
        """
        events = self.gnss.flush(at)
        if keep_pending:
            for event in events:
                self.on_gnss_event(event)

    def on_gnss_event(self, event: object) -> None:
        """One decoded GNSS event (what the framer produced; also for replays and tests)."""
        motion = self._motion
        if isinstance(event, HeadingReading):
            if motion is not None:  # [heading] source = "motion": the receiver's is not used
                self._counts["receiver_headings_ignored"] += 1
                return
            epoch = self.estimator.on_heading(
                event.yaw, event.received_at, roll=event.roll, pitch=event.pitch
            )
            if epoch is not None:
                self.sliding.on_epoch(epoch.rear_axle, epoch.valid_at, epoch.received_at)
        elif isinstance(event, GgaFix):
            self._on_fix(event)
        elif isinstance(event, VtgSpeed):
            if motion is None:
                self._counts["vtg_ignored"] += 1  # course/speed unused with a receiver heading
                return
            motion.on_course(
                event.course_deg,
                event.speed_mps,
                event.received_at,
                steering=self._steering_angle(),
                can_speed=self._can_speed(),
            )
        else:
            name = type(event).__name__
            self._ignored[name] = self._ignored.get(name, 0) + 1

    def _on_fix(self, fix: GgaFix) -> None:
        datum = self._datum
        if datum is None:
            self._counts["fix_without_path"] += 1
            return
        height = fix.height_m if fix.height_m is not None else datum.height_m
        east, north, _ = geodetic_to_enu(fix.latitude_deg, fix.longitude_deg, height, datum)
        estimator = self.estimator
        predicted = estimator.predict(
            fix.received_at - self.config.gnss.receiver_latency,
            steering_angle=self._steering_angle(),
            can_speed=self._can_speed(),
        )
        if predicted is not None:
            epoch = predicted.epoch
            ax, ay = antenna_from_rear_axle(
                predicted.pose, self.config.vehicle.antenna, epoch.roll, epoch.pitch
            )
            if math.hypot(east - ax, north - ay) > self.max_position_jump:
                self._counts["position_jumps"] += 1
                estimator.invalidate()
                self._jumped = True
                return
        estimator.on_position(east, north, int(fix.quality), fix.received_at)
        if self._motion is not None:
            yaw = self._motion.on_position(
                east,
                north,
                fix.quality is FixQuality.RTK_FIXED,
                fix.received_at,
                steering=self._steering_angle(),
                can_speed=self._can_speed(),
            )
            if yaw is not None:
                estimator.on_heading(yaw, fix.received_at)

    def on_can_frame(self, msg: can.Message, at: float) -> None:
        """Any received CAN frame, stamped when it was read. Never raises."""
        if msg.is_error_frame and math.isfinite(at):
            self.bus_health.on_error_frame(msg, at)
            return
        verdict = self.vehicle.receive(msg, at)
        reading = verdict.reading
        if reading is None:
            return
        self._on_reading(reading)
        for more in verdict.extra:
            self._on_reading(more)

    def _on_reading(self, reading: object) -> None:
        if isinstance(reading, SteeringReading):
            # Within the protocol's range but past what the wheels can do: a broken encoder, not
            # a measurement. Not used, and reported invalid until a plausible one arrives.
            implausible = abs(reading.angle) > self._encoder_limit
            self._steering_implausible = implausible
            if implausible:
                self._counts["encoder_implausible"] += 1
                return
            self._steering = reading
        elif isinstance(reading, SpeedReading):
            self._speed = reading
        elif isinstance(reading, EcuStatus):
            self._ecu = reading

    def on_send_result(self, ok: bool, reason: str | None, at: float) -> None:
        """The outcome of one send of a frame this connection produced."""
        if ok:
            self.bus_health.send_ok(at)
        else:
            self.bus_health.send_failed(reason or "send failed", at)

    # -- operator -------------------------------------------------------------------------------

    def request_engage(self, now: float) -> RequestResult:
        if self.sliding.estimate().fault is not None:
            self.sliding.reset()  # the operator's re-engage clears a sliding fault
        result = self.supervisor.request_engage(now)
        controller = self.controller
        if Fault.H5_VIOLATED in result.faults and controller is not None:
            # The supervisor knows only that H5 fails; say where, by how much, for which laws.
            line = f"{Fault.H5_VIOLATED.value}: law {self._settings.law.value} needs H5; "
            detail = line + controller.h5().message
            reasons = tuple(
                detail if r.startswith(f"{Fault.H5_VIOLATED.value}:") else r for r in result.reasons
            )
            result = replace(result, reasons=reasons)
        return result

    def request_disengage(self, now: float) -> RequestResult:
        return self.supervisor.request_disengage(now)

    # -- the tick -------------------------------------------------------------------------------

    def _heading_uncertain(self) -> bool:
        motion = self._motion
        if motion is None or motion.last is None:
            return False  # no heading at all: heading_stale says it
        return motion.last.state in (HeadingState.ACQUIRING, HeadingState.UNCERTAIN)

    def _steering_angle(self) -> float | None:
        steering = self._steering
        return None if steering is None else steering.angle

    def _can_speed(self) -> float | None:
        speed = self._speed
        return None if speed is None else speed.speed

    def measured_angle(self, now: float) -> float | None:
        """The encoder's angle if it is fresh enough to steer by, else None."""
        steering = self._steering
        if steering is None or now - steering.received_at > self._encoder_max_age:
            return None
        return steering.angle

    def estimate(self, now: float) -> PoseEstimate | None:
        """O's pose predicted to ``now`` from the current inputs."""
        return self.estimator.predict(
            now, steering_angle=self._steering_angle(), can_speed=self._can_speed()
        )

    def tick(self, now: float) -> Snapshot:
        """Decide for ``now``: the frames to send and everything the decision was made from."""
        # What changes only with the settings or the path is read from _in_force.
        self._ticks += 1
        measured = self.measured_angle(now)
        estimate = self.estimate(now)
        estimator = self.estimator
        controller, settings, h5_ok, path = self._in_force
        sliding = self.sliding
        pose: Pose2D | None = None
        x: float | None = None
        y = yaw = est_speed = age = None
        if estimate is not None:
            self._jumped = False
            pose, est_speed = estimate.pose, estimate.speed
            x, y, yaw, age = pose.x, pose.y, pose.yaw, estimate.age
            if est_speed is not None and measured is not None:
                sliding.predict(est_speed, measured, now)
        slip = sliding.estimate()
        result: TickResult | None = None
        if controller is not None and pose is not None and measured is not None:
            speed = est_speed if est_speed is not None else 0.0
            result = controller.tick(pose, speed, measured, slip)
        # Flattened once, here: every consumer reads the snapshot's fields.
        match: PathMatch | None = None
        command: SteeringCommand | None = None
        tool = law_tool = None
        compensation = "off"
        s = lateral = angular = curvature = curvature_rate = None
        path_status: MatchStatus | None = None
        law_angle = law_unsaturated = None
        saturated: bool | None = None
        cannot: CannotCommand | None = None
        if result is not None:
            match, _, _, command, _, form, _, _ = result
            tool, law_tool = result.tool_lateral, result.law_tool_lateral
            compensation = _COMPENSATION[form]
            if match is not None:
                s, lateral, angular = match.s, match.lateral, match.angular
                curvature, curvature_rate, path_status = (
                    match.curvature,
                    match.curvature_rate,
                    match.status,
                )
            if command is not None:
                law_angle, law_unsaturated = command.angle, command.unsaturated
                saturated, cannot = command.saturated, command.cannot_command
        fault = slip.fault if settings.slip_compensation else None
        vehicle = self.vehicle
        input_status = vehicle.input_status
        encoder = input_status(_STEERING)
        ecu = self._ecu
        available = override = ecu_fault = False
        if ecu is not None:
            available, override, ecu_fault = ecu.autosteer_available, ecu.override, ecu.fault
        health = self.bus_health
        can_state = health.state
        can_side = CanInputs(
            encoder.fresh_at,  # encoder_at
            encoder.value_ok and not self._steering_implausible,  # encoder_valid
            input_status(_SPEED).accepted_at,  # speed_at
            self._speed_from_can,  # speed_from_can
            input_status(_READINESS).accepted_at,  # ecu_at
            available,  # autosteer_available
            override,  # ecu_override
            ecu_fault,  # ecu_fault
            can_state,  # can_state
            health.last_send_failure_at,  # can_send_failed_at
        )
        inputs = supervisor_inputs(
            estimator,
            result,
            can_side,
            path_loaded=controller is not None,
            sliding_fault=None if fault is None else fault.value,
            h5_ok=h5_ok,
            heading_uncertain=self._heading_uncertain(),
            position_jump=self._jumped,
        )
        decision = self.supervisor.step(inputs, now)
        # Disabled frames carry the measured angle; once the encoder is stale, the last one it
        # gave (an ECU ignoring the enable bit must not be sent to straight ahead).
        if measured is not None:
            angle = measured
        else:
            last = self._steering_angle()
            angle = last if last is not None else 0.0
        enabled = False
        kind = decision.command
        if kind is _LAW:
            if law_angle is not None:
                angle, enabled = law_angle, True
            self._hold_angle = None
        elif kind is _HOLD:
            if self._hold_angle is None:
                self._hold_angle = angle
            angle, enabled = self._hold_angle, True
        else:
            self._hold_angle = None
        frames = self._command_frames(angle, enabled, now)
        faults = decision.faults
        first_fault = first_root(faults) if faults else None
        mode = decision.mode
        if self._status_due(now):
            frames = frames + self._status_frames(mode, first_fault, tool, settings)
        state = slip.state
        idle = state is _IDLE
        snapshot = Snapshot(
            decision.at,  # at
            frames,  # frames
            mode,  # mode
            faults,  # faults
            first_fault,  # first_fault
            decision.law_reason,  # law_reason
            kind,  # command_kind
            decision.transitions,  # transitions
            decision.hold_since,  # hold_since
            angle,  # angle
            enabled,  # enabled
            x,  # x
            y,  # y
            yaw,  # yaw
            est_speed,  # speed
            age,  # estimate_age
            estimator.fix_quality,  # fix_quality
            measured,  # measured_angle
            controller is not None,  # path_loaded
            s,  # s
            lateral,  # lateral
            angular,  # angular
            curvature,  # curvature
            curvature_rate,  # curvature_rate
            path_status,  # path_status
            tool,  # tool_lateral
            law_tool,  # law_tool_lateral
            settings.law,  # law
            law_angle,  # law_angle
            law_unsaturated,  # law_unsaturated
            saturated,  # saturated
            cannot,  # cannot_command
            h5_ok,  # h5_ok
            can_state,  # can_state
            self._ticks,  # ticks
            estimator.epochs_paired,  # epochs
            sum(vehicle.rejections.values()) + health.error_frames,  # can_rejected
            health.sends_failed,  # sends_failed
            None if idle else slip.beta_rear,  # beta_rear
            None if idle else slip.beta_front,  # beta_front
            _SLIDING_STATE[state],  # sliding_state
            compensation,  # compensation
            settings,  # settings
            result,  # law_tick
            path,  # path
            None if path is None or s is None else path.segment_name_at(s),  # segment
        )
        self._last = snapshot
        return snapshot

    def let_go(self, now: float) -> tuple[can.Message, ...]:
        """Disengage and return a disabled set-point at the measured angle (for shutdown)."""
        self.supervisor.request_disengage(now)
        steering = self._steering
        return self._command_frames(steering.angle if steering is not None else 0.0, False, now)

    def _command_frames(self, angle: float, enabled: bool, at: float) -> tuple[can.Message, ...]:
        try:
            return self.vehicle.command_frames(angle, enabled, at)
        except CanEncodeError:
            # Out of the protocol's range (a measured angle can't be, a law's is saturated):
            # never clip silently into an enabled frame; send a disabled one at zero instead.
            self._counts["setpoint_encode_errors"] += 1
            return self.vehicle.command_frames(0.0, False, at)

    def _status_due(self, now: float) -> bool:
        period = self._status_period
        if period is None or not math.isfinite(now):
            return False
        due = self._next_status_at
        if due is not None and now < due:
            return False
        # Keep the cadence; after a stall (or on the first tick) restart it from now.
        self._next_status_at = now + period if due is None or now - due >= period else due + period
        return True

    def _status_frames(
        self, mode: Mode, fault: Fault | None, tool: float | None, settings: ControlSettings
    ) -> tuple[can.Message, ...]:
        report = ControllerReport(
            mode=mode,
            law=settings.law,
            fault=fault,
            tool_lateral=tool if tool is not None and abs(tool) < _STATUS_MAX_Y_T else None,
            implement=settings.implement,
        )
        try:
            return self.vehicle.status_frames(report)
        except CanEncodeError:
            self._counts["status_encode_errors"] += 1
            return ()

    # -- counters -------------------------------------------------------------------------------

    def counters(self) -> Counters:
        """Counts since start, per owner and reason (built on demand, not every tick)."""
        estimator = self.estimator
        gnss = {str(k): int(v) for k, v in self.gnss.stats.items()}
        gnss.update(
            epochs=estimator.epochs_paired,
            positions_unpaired=estimator.positions_unpaired,
            headings_unpaired=estimator.headings_unpaired,
            position_jumps=self._counts["position_jumps"],
            fix_without_path=self._counts["fix_without_path"],
            vtg_ignored=self._counts["vtg_ignored"],
        )
        for name, count in self._ignored.items():
            gnss[f"ignored.{name}"] = count
        if self._motion is not None:
            for name, count in self._motion.filter.counts.items():
                gnss[f"motion_heading.{name}"] = count
            gnss["receiver_headings_ignored"] = self._counts["receiver_headings_ignored"]
        bus = self.bus_health.counters
        rejected = {str(k): int(v) for k, v in self.vehicle.rejections.items() if v}
        if bus.error_frames:
            rejected["error_frame"] = bus.error_frames
        return Counters(
            ticks=self._ticks,
            gnss=MappingProxyType(gnss),
            can_rejected=MappingProxyType(rejected),
            bus=MappingProxyType({f.name: getattr(bus, f.name) for f in fields(bus)}),
            core=MappingProxyType(
                {
                    k: v
                    for k, v in self._counts.items()
                    if k
                    in ("encoder_implausible", "setpoint_encode_errors", "status_encode_errors")
                }
            ),
        )
