"""A simulated ISOBUS tractor steering controller (sans-IO): the other end of the guidance link.

Theory of operation
-------------------
What a steering controller on an ISO 11783 tractor does with automatic guidance, reduced to the
part the daemon can see (protocol details: :mod:`implementd.protocol.isobus`). Times are the
caller's monotonic seconds; angles rad (delta > 0 steers left), curvature 1/m (> 0 turning
left; the ISO sign flip happens in the codec), speed m/s.

Address. It claims ``preferred_address`` with its own NAME (function 16, steering control, by
default) through the same :class:`~implementd.protocol.isobus.AddressClaimer` as the daemon, and
sends nothing but claim traffic until the claim holds.

Command. A Guidance System Command is taken from a CF that claimed its address (the first
heard; another is ignored until the first is silent for ``guidance_timeout``), 8 bytes, to
global or to us, with a numeric curvature. The controller steers (``engaged``) while the latest
command is fresh (received within ``guidance_timeout``, 150 ms as AgIsoStack), says "intended to
steer", and neither lockout, override, fault nor a pending reset stands in the way. Then the
actuator request is delta = atan(L kappa) with the tractor's own wheelbase L (the plant's), which
the caller hands to the same actuator model as the DBC simulator
(:meth:`implementd.sim.vehicle.SimulatedVehicle.command`: dead time, lag, rate limit,
saturation). Otherwise the request is latched to the wheel angle at the moment it stopped
steering (the driver holds the wheel).

Reset. A controller must not resume steering by itself after it stopped while commanded: an
operator override, a lockout, a fault or a command timeout while intended-to-steer latches
"request reset command status = reset required" (with the exit reason), and only a fresh command
saying "not intended to steer" clears it. The daemon sends exactly that whenever it is not
commanding, so its supervisor's FAULT -> READY -> explicit ENGAGE sequence is what re-arms the
tractor.

Status. Every ``status_period`` (100 ms) on a fixed grid, a Guidance Machine Status with the
estimated curvature tan(delta_measured) / L, lockout (``lockout``), readiness (on unless lockout
or fault), reset request, limit status (operator limited during an override, non-recoverable
fault during a fault, limited high/low while the command exceeds what the wheels reach) and the
exit reason; every ``speed_period`` a Wheel-Based Speed and Distance with the measured speed.
Lockout, override, fault and ``angle_valid`` (False: the curvature field says "not available")
are plain attributes a test or the simulator sets.

In the live simulator. :class:`TractorSide` is the vehicle side
(:class:`~implementd.sim.peer.VehicleSide`) with this controller on the bus in place of the DBC
ECU (``LiveSettings(protocol="isobus")``): GNSS is the vehicle side's, the DBC sensor frames are
never made, and the fault hooks act on the tractor (override, fault, auto-steer unavailable ->
lockout, encoder invalid -> curvature not available).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Final

import can
from can.typechecking import CanFilter

from implementd.errors import CanEncodeError, ConfigError
from implementd.protocol.can import CanProtocol, Verdict
from implementd.protocol.isobus import (
    GLOBAL_ADDRESS,
    GUIDANCE_PERIOD,
    GUIDANCE_TIMEOUT,
    NULL_ADDRESS,
    PGN_ADDRESS_CLAIMED,
    PGN_GUIDANCE_MACHINE_STATUS,
    PGN_GUIDANCE_SYSTEM_COMMAND,
    PGN_REQUEST,
    PGN_WHEEL_BASED_SPEED,
    PRIORITY_GUIDANCE,
    AddressClaimer,
    ClaimState,
    CommandStatus,
    ExitReason,
    GuidanceCommand,
    IsobusReject,
    LimitStatus,
    Lockout,
    MachineStatus,
    Name,
    ResetRequest,
    SlotState,
    angle_from_curvature,
    check_frame,
    curvature_from_angle,
    decode_gsc,
    encode_gms,
    encode_wbsd,
    is_due,
    make_frame,
    next_deadline,
)
from implementd.sim.peer import (
    SENSOR_MESSAGES,
    EcuDecision,
    ManualReason,
    PeerSettings,
    SensorFrame,
    Sensors,
    VehicleOutput,
    VehicleSide,
)

__all__ = ["SimulatedTractor", "StopReason", "TractorDecision", "TractorSettings"]


def _period(key: str, value: float, low: float, high: float) -> None:
    if isinstance(value, bool) or not (
        isinstance(value, int | float) and math.isfinite(value) and low < value <= high
    ):
        raise ConfigError(key, f"must be in ({low:g}, {high:g}] s, got {value!r}")


@dataclass(frozen=True, slots=True)
class TractorSettings:
    """The simulated steering controller. ``wheelbase`` and ``max_steering_angle`` are the
    plant's (:class:`~implementd.sim.vehicle.VehicleModel`)."""

    wheelbase: float = 1.2
    max_steering_angle: float = math.radians(30.0)
    name: Name = field(
        default_factory=lambda: Name(
            identity_number=0x1A57, manufacturer_code=0, function=16, industry_group=2
        )
    )
    preferred_address: int = 0x1C
    guidance_timeout: float = GUIDANCE_TIMEOUT
    status_period: float = GUIDANCE_PERIOD
    speed_period: float = GUIDANCE_PERIOD

    def __post_init__(self) -> None:
        if not (math.isfinite(self.wheelbase) and 0.2 <= self.wheelbase <= 20.0):
            raise ConfigError(
                "tractor.wheelbase", f"must be in [0.2, 20] m, got {self.wheelbase!r}"
            )
        if not (math.isfinite(self.max_steering_angle) and 0.0 < self.max_steering_angle < 1.5):
            raise ConfigError(
                "tractor.max_steering_angle",
                f"must be in (0, 1.5) rad, got {self.max_steering_angle!r}",
            )
        _period("tractor.guidance_timeout", self.guidance_timeout, 0.0, 5.0)
        _period("tractor.status_period", self.status_period, 0.0, 1.0)
        _period("tractor.speed_period", self.speed_period, 0.0, 1.0)


class StopReason(StrEnum):
    """Why the controller is not steering."""

    NOT_CLAIMED = "not_claimed"
    LOCKOUT = "lockout"
    OVERRIDE = "override"
    FAULT = "fault"
    NO_COMMAND = "no_command"
    TIMEOUT = "timeout"
    NOT_INTENDED = "not_intended"
    RESET_REQUIRED = "reset_required"


@dataclass(frozen=True, slots=True)
class TractorDecision:
    """One tick: whether it steers, the actuator request (rad) and why not."""

    engaged: bool
    request: float
    reason: StopReason | None


class SimulatedTractor:
    """The steering controller (sans-IO). Per tick: :meth:`on_frame` for each received frame,
    :meth:`decide` with the true wheel angle (apply ``request`` to the actuator), then
    :meth:`frames` with the measured angle and speed (send what it returns)."""

    __slots__ = (
        "_command",
        "_engaged",
        "_exit",
        "_hold",
        "_next_speed",
        "_next_status",
        "_reset_required",
        "angle_valid",
        "claimer",
        "counters",
        "fault",
        "last_angle",
        "last_speed",
        "lockout",
        "override",
        "rejected",
        "settings",
    )

    def __init__(self, settings: TractorSettings) -> None:
        self.settings = settings
        self.claimer = AddressClaimer(settings.name, settings.preferred_address)
        self.lockout = False
        self.override = False
        self.fault = False
        self.angle_valid = True  # False: GMS carries "not available" instead of a curvature
        self.last_angle: float | None = None  # the latest measured angle reported (rad)
        self.last_speed: float | None = None  # the latest speed reported (m/s)
        self._command: tuple[int, GuidanceCommand, float] | None = None  # source, command, at
        self._engaged = False
        self._hold: float | None = None
        self._reset_required = False
        self._exit = ExitReason.ALL_CLEAR
        self._next_status: float | None = None
        self._next_speed: float | None = None
        self.counters: Counter[str] = Counter()
        self.rejected: Counter[IsobusReject] = Counter()

    @property
    def engaged(self) -> bool:
        return self._engaged

    @property
    def reset_required(self) -> bool:
        return self._reset_required

    @property
    def address(self) -> int | None:
        return self.claimer.address

    @property
    def command(self) -> GuidanceCommand | None:
        """The latest accepted Guidance System Command."""
        return self._command[1] if self._command is not None else None

    @property
    def command_received_at(self) -> float | None:
        return self._command[2] if self._command is not None else None

    # -- receiving -----------------------------------------------------------------------------

    def on_frame(self, msg: can.Message, at: float) -> None:
        if self.claimer.state is ClaimState.IDLE:
            self.claimer.start(at if math.isfinite(at) else 0.0)
        ident, reason = check_frame(msg, at)
        if ident is None:
            self.rejected[reason or IsobusReject.NOT_DATA_FRAME] += 1
            return
        claim_reason = self.claimer.on_frame(msg, at)
        if claim_reason is not None:
            self.rejected[claim_reason] += 1
            return
        if ident.pgn != PGN_GUIDANCE_SYSTEM_COMMAND:
            return
        mine = self.claimer.announced
        data = bytes(msg.data)
        command = decode_gsc(data)
        if command is None:
            self.rejected[IsobusReject.WRONG_DLC] += 1
        elif ident.source >= NULL_ADDRESS:
            self.rejected[IsobusReject.BAD_SOURCE] += 1
        elif ident.destination not in (GLOBAL_ADDRESS, mine):
            self.rejected[IsobusReject.NOT_FOR_US] += 1
        elif ident.source not in self.claimer.table:
            self.rejected[IsobusReject.NOT_CLAIMED] += 1
        elif command.curvature is None:
            self.rejected[IsobusReject.NO_VALUE] += 1
        elif (
            self._command is not None
            and self._command[0] != ident.source
            and 0.0 <= at - self._command[2] <= self.settings.guidance_timeout
        ):
            self.rejected[IsobusReject.NOT_PARTNER] += 1
        else:
            self._command = (ident.source, command, at)
            self.counters["commands"] += 1
            if command.status is CommandStatus.NOT_INTENDED_TO_STEER and self._reset_required:
                self._reset_required = False
                self._exit = ExitReason.ALL_CLEAR
                self.counters["resets"] += 1

    # -- deciding ------------------------------------------------------------------------------

    def _latch(self, exit_reason: ExitReason) -> None:
        self._reset_required = True
        self._exit = exit_reason

    def decide(self, now: float, wheel_angle: float) -> TractorDecision:
        held = self._command
        fresh = held is not None and 0.0 <= now - held[2] <= self.settings.guidance_timeout
        intended = fresh and held is not None and held[1].status is CommandStatus.INTENDED_TO_STEER
        reason: StopReason | None
        if self.claimer.address is None:
            reason = StopReason.NOT_CLAIMED
        elif self.lockout:
            reason = StopReason.LOCKOUT
        elif self.override:
            reason = StopReason.OVERRIDE
        elif self.fault:
            reason = StopReason.FAULT
        elif held is None:
            reason = StopReason.NO_COMMAND
        elif not fresh:
            reason = StopReason.TIMEOUT
        elif self._reset_required:
            reason = StopReason.RESET_REQUIRED
        elif not intended:
            reason = StopReason.NOT_INTENDED
        else:
            reason = None
        # Stopping while the guidance system meant to steer needs a reset from it.
        if self._engaged or intended:
            if reason is StopReason.OVERRIDE or reason is StopReason.LOCKOUT:
                self._latch(ExitReason.OPERATOR_OVERRIDE)
            elif reason is StopReason.FAULT:
                self._latch(ExitReason.FUNCTION_FAULT)
            elif reason is StopReason.TIMEOUT and self._engaged:
                self._latch(ExitReason.REMOTE_COMMAND_TIMEOUT)
        if reason is None and held is not None and held[1].curvature is not None:
            if not self._engaged:
                self.counters["engagements"] += 1
            self._engaged = True
            self._hold = None
            return TractorDecision(
                True, angle_from_curvature(held[1].curvature, self.settings.wheelbase), None
            )
        if self._hold is None or self._engaged:
            self._hold = wheel_angle
        self._engaged = False
        return TractorDecision(False, self._hold, reason)

    # -- sending -------------------------------------------------------------------------------

    def machine_status(self, measured_angle: float) -> MachineStatus:
        """The GMS content for the present state and the measured wheel angle."""
        limit = LimitStatus.NOT_LIMITED
        held = self._command
        max_curvature = curvature_from_angle(
            self.settings.max_steering_angle, self.settings.wheelbase
        )
        if self.fault:
            limit = LimitStatus.NON_RECOVERABLE_FAULT
        elif self.override:
            limit = LimitStatus.OPERATOR_LIMITED
        elif self._engaged and held is not None and held[1].curvature is not None:
            # ISO's "high"/"low" refer to its own sign: > 0 is a right turn.
            if -held[1].curvature > max_curvature:
                limit = LimitStatus.LIMITED_HIGH
            elif -held[1].curvature < -max_curvature:
                limit = LimitStatus.LIMITED_LOW
        curvature = (
            curvature_from_angle(measured_angle, self.settings.wheelbase)
            if math.isfinite(measured_angle)
            else None
        )
        exit_reason = self._exit
        if self.override:
            exit_reason = ExitReason.OPERATOR_OVERRIDE
        elif self.fault:
            exit_reason = ExitReason.FUNCTION_FAULT
        return MachineStatus(
            curvature=curvature,
            lockout=Lockout.ACTIVE if self.lockout else Lockout.NOT_ACTIVE,
            readiness=SlotState.OFF if (self.lockout or self.fault) else SlotState.ON,
            input_position=SlotState.ON,
            reset_request=(
                ResetRequest.REQUIRED if self._reset_required else ResetRequest.NOT_REQUIRED
            ),
            limit=limit,
            exit_reason=int(exit_reason),
            remote_engage=SlotState.NOT_AVAILABLE,
        )

    def frames(
        self,
        now: float,
        measure_angle: Callable[[], float],
        measure_speed: Callable[[], float],
    ) -> list[can.Message]:
        """Claim traffic, and GMS / WBSD when due (fixed grids). The sensors are read only for
        a message that is due (so a seeded noise sequence does not depend on the poll rate)."""
        if self.claimer.state is ClaimState.IDLE:
            self.claimer.start(now)
        out = self.claimer.poll(now)
        source = self.claimer.address
        if source is None:
            self._next_status = self._next_speed = None
            return out
        if is_due(self._next_status, now):
            angle = measure_angle() if self.angle_valid else math.nan
            self.last_angle = angle
            try:
                data = encode_gms(self.machine_status(angle))
            except CanEncodeError:
                self.counters["encode_errors"] += 1
                data = encode_gms(self.machine_status(math.nan))
            out.append(
                make_frame(
                    PRIORITY_GUIDANCE, PGN_GUIDANCE_MACHINE_STATUS, source, GLOBAL_ADDRESS, data
                )
            )
            self.counters["gms"] += 1
            self._next_status = next_deadline(self._next_status, now, self.settings.status_period)
        if is_due(self._next_speed, now):
            speed = measure_speed()
            self.last_speed = speed
            try:
                data = encode_wbsd(speed)
            except CanEncodeError:
                self.counters["encode_errors"] += 1
            else:
                out.append(
                    make_frame(
                        PRIORITY_GUIDANCE, PGN_WHEEL_BASED_SPEED, source, GLOBAL_ADDRESS, data
                    )
                )
                self.counters["wbsd"] += 1
            self._next_speed = next_deadline(self._next_speed, now, self.settings.speed_period)
        return out


# --------------------------------------------------------------------------------------------
# The live simulator's vehicle side with the tractor on the bus


_STOP_TO_MANUAL: Final = {
    StopReason.NOT_CLAIMED: ManualReason.UNAVAILABLE,
    StopReason.LOCKOUT: ManualReason.UNAVAILABLE,
    StopReason.OVERRIDE: ManualReason.OVERRIDE,
    StopReason.FAULT: ManualReason.FAULT,
    StopReason.NO_COMMAND: ManualReason.NO_SETPOINT,
    StopReason.TIMEOUT: ManualReason.TIMEOUT,
    StopReason.NOT_INTENDED: ManualReason.DISABLED,
    StopReason.RESET_REQUIRED: ManualReason.REARM,
}


class TractorSide(VehicleSide):
    """:class:`~implementd.sim.peer.VehicleSide` with the ISOBUS tractor in place of the DBC ECU.

    GNSS (epochs, pause, fix quality, injected NMEA) and injected frames are the vehicle
    side's; the DBC's sensor frames are never made. On the bus the :class:`SimulatedTractor`
    claims its address, takes Guidance System Commands and sends Guidance Machine Status and
    Wheel-Based Speed every 100 ms; its decision drives the actuator. The fault hooks map to
    the tractor: override -> operator override, ECU fault -> fault, auto-steer unavailable ->
    mechanical lockout, encoder invalid -> curvature "not available".
    """

    def __init__(
        self,
        protocol: CanProtocol,
        settings: PeerSettings | None = None,
        tractor: TractorSettings | None = None,
        *,
        utc0: float = 0.0,
    ) -> None:
        super().__init__(protocol, settings, utc0=utc0)
        self.tractor = SimulatedTractor(tractor if tractor is not None else TractorSettings())
        for kind in SENSOR_MESSAGES:
            super().set_silent(kind, True)

    def receive_filters(self) -> list[CanFilter]:
        pdu1 = 0x03FF0000
        return [
            {"can_id": pgn << 8, "can_mask": pdu1, "extended": True}
            for pgn in (PGN_ADDRESS_CLAIMED, PGN_REQUEST, PGN_GUIDANCE_SYSTEM_COMMAND)
        ]

    def set_override(self, on: bool) -> None:
        self.tractor.override = bool(on)

    def set_ecu_fault(self, on: bool) -> None:
        self.tractor.fault = bool(on)

    def set_autosteer_available(self, on: bool) -> None:
        self.tractor.lockout = not on

    def set_encoder_valid(self, valid: bool) -> None:
        self.tractor.angle_valid = bool(valid)

    def poll(
        self, t: float, sensors: Sensors, *, wheel_angle: float, now: float | None = None
    ) -> VehicleOutput:
        base = super().poll(t, sensors, wheel_angle=wheel_angle, now=now)
        at = t if now is None else now
        tractor = self.tractor
        decision = tractor.decide(at, wheel_angle)
        frames = list(base.frames)
        frames += [
            SensorFrame(None, msg)
            for msg in tractor.frames(at, sensors.measure_steering, sensors.measure_speed)
        ]
        if tractor.last_angle is not None and math.isfinite(tractor.last_angle):
            self.last_steering = tractor.last_angle
        if tractor.last_speed is not None:
            self.last_speed = tractor.last_speed
        ecu = EcuDecision(
            decision.engaged,
            decision.request,
            decision.request if decision.engaged else None,
            None if decision.reason is None else _STOP_TO_MANUAL[decision.reason],
        )
        return replace(base, frames=tuple(frames), decision=ecu)

    def on_frame(self, msg: can.Message, at: float) -> Verdict:
        """A frame from the bus to the tractor; Guidance System Commands are counted as the
        DBC's set-points are (intended to steer = enabled, otherwise disabled; refused =
        rejected), so the live report reads the same."""
        tractor = self.tractor
        commands, refused = tractor.counters["commands"], sum(tractor.rejected.values())
        tractor.on_frame(msg, at)
        counts = self._counts  # the vehicle side's own tallies (a subclass may keep them)
        if tractor.counters["commands"] > commands:
            command = tractor.command
            if command is not None and command.status is CommandStatus.INTENDED_TO_STEER:
                counts.setpoints_enabled += 1
            else:
                counts.setpoints_disabled += 1
        elif sum(tractor.rejected.values()) > refused:
            counts.setpoints_rejected += 1
        return Verdict(None, None, None)
