"""The vehicle's side of the daemon's wires, sans-IO: sensor bytes and frames out, set-points in.

Theory of operation
-------------------
:class:`VehicleSide` is what the daemon talks to, without the wires: it never reads a clock,
opens a port or sleeps. The caller hands it the simulated time ``t`` (s since the start) and
the vehicle's state, as a :class:`Sensors` object that is read only when a sensor falls due
(:class:`~implementd.sim.vehicle.SimulatedVehicle`, whose noise is drawn per reading, or
:class:`ExactSensors`, a noise-free state); it returns the bytes for the GNSS serial port and
the CAN frames for the bus, and takes the daemon's frames back. The live simulator
(:mod:`implementd.sim.live`), the benchmarks and the tests' fixtures all use it, so there is one
vehicle side. Units are SI; signs follow docs/conventions.md (yaw CCW from east, delta > 0
steers left, speed > 0 forward).

Per :meth:`VehicleSide.poll`, in this order: queued injections (raw NMEA, raw frames) come out
first; a GNSS epoch when due; the simulated ECU (:class:`SimulatedEcu`) turns the latest
set-point into the actuator request; the encoder, speed and ECU-status frames when due.
Sensor schedules (:class:`RateSchedule`) put event n at n / rate s on the caller's tick grid, at
most one per poll, so rates up to the poll rate are exact when they divide it.

GNSS. One epoch is one GGA (the antenna's ENU position -> WGS84 with the datum, height
``antenna.z`` above the datum's ellipsoid with a zero geoid separation, so the GGA height is
ellipsoidal), one HDT (heading in degrees clockwise from north) and, if asked for, one VTG
(speed over ground, course = heading). Quality 0 prints a no-fix GGA (empty position) and an
empty HDT, as receivers do. The UTC time of day printed is ``utc0 + t`` modulo one day.

CAN. Frames are built by :mod:`implementd.protocol.can` from the DBC: CRC-8 and a 4-bit
rolling counter per message, one counter step per encoded frame (sent or not, so a failed send
looks like a lost frame). A reading the DBC cannot carry (a wheel angle past its range) goes
out as an invalid frame, as a real sensor would flag it, and is counted. Received frames go
through ``CanReceiver(node=VEHICLE_ECU)``: a STEER_CMD with a bad checksum, counter or range is
rejected and counted, never applied.

ECU. The simulated ECU steers to an enabled set-point while one arrived within
``setpoint_timeout`` and the ECU is available, not faulty and not overridden. Otherwise it is in
manual: the actuator request is latched to the wheel angle at the moment the ECU went manual
(the driver holds it). After an override or an ECU fault it re-engages only after a disabled
set-point or a silence of ``setpoint_timeout``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Final, Protocol

import can
from can.typechecking import CanFilter

from implementd.core.angles import yaw_to_heading_deg
from implementd.core.estimation import LeverArm, Pose2D, antenna_from_rear_axle
from implementd.core.geodesy import Datum, enu_to_geodetic
from implementd.errors import CanEncodeError, ConfigError
from implementd.formats.config import default_dbc
from implementd.protocol.can import (
    CanProtocol,
    CanReceiver,
    ControllerStatus,
    MessageKind,
    Node,
    RollingCounter,
    SetpointCommand,
    Verdict,
)
from implementd.protocol.nmea import format_gga, format_hdt, format_vtg, with_checksum
from implementd.sim.vehicle import GnssSample

__all__ = [
    "DEFAULT_DATUM",
    "DEFAULT_DBC",
    "SENSOR_MESSAGES",
    "EcuDecision",
    "ExactSensors",
    "GnssOutput",
    "ManualReason",
    "PeerCounts",
    "PeerSettings",
    "RateSchedule",
    "SensorFrame",
    "SensorSettings",
    "Sensors",
    "SimulatedEcu",
    "VehicleOutput",
    "VehicleSide",
    "epoch_sentences",
]

# The installed DBC (<prefix>/share/implementd) when there is one, as the daemon finds it; a
# path from this file into the source tree is missing from every non-editable install.
DEFAULT_DBC: Final = default_dbc()
DEFAULT_DATUM: Final = Datum(45.7597, 3.1106, 400.0)
SECONDS_PER_DAY: Final = 86400.0
MAX_RATE: Final = 1000.0  # Hz, any sensor schedule
SENSOR_MESSAGES: Final = (
    MessageKind.STEER_ANGLE_SENSOR,
    MessageKind.VEHICLE_SPEED,
    MessageKind.ECU_STATUS,
)


# --------------------------------------------------------------------------------------------
# Schedules and the ECU


class RateSchedule:
    """Events at t = n / rate (n = 0, 1, ...), polled on a tick grid: :meth:`due` says whether
    one fell due since the previous poll. Missed events are skipped, never bunched up."""

    __slots__ = ("_next", "rate")

    def __init__(self, rate: float) -> None:
        if not (math.isfinite(rate) and rate > 0.0):
            raise ConfigError("rate", f"must be > 0 Hz, got {rate!r}")
        self.rate = float(rate)
        self._next = 0

    def due(self, t: float) -> bool:
        # A relative epsilon: k / physics_rate and n / rate land on the same instant in exact
        # arithmetic but not always in floating point.
        position = t * self.rate + 1e-6
        if position < self._next:
            return False
        self._next = math.floor(position) + 1
        return True


class ManualReason(StrEnum):
    """Why the simulated ECU is not steering to a set-point."""

    NO_SETPOINT = "no-setpoint"  # never received an enabled one
    DISABLED = "disabled"  # the latest set-point has STEER_ENABLE = 0
    TIMEOUT = "timeout"  # no valid set-point within setpoint_timeout
    OVERRIDE = "override"  # the operator is turning the wheel
    FAULT = "fault"  # the ECU has a fault of its own
    UNAVAILABLE = "unavailable"  # autosteer not available
    REARM = "rearm"  # after an override/fault: waiting for a disable (or silence) first


@dataclass(frozen=True, slots=True)
class EcuDecision:
    """What the ECU asks of the actuator this tick (rad)."""

    engaged: bool
    request: float
    setpoint: float | None  # the set-point angle being followed, None in manual
    reason: ManualReason | None  # None when engaged


class SimulatedEcu:
    """The steering ECU's set-point handling (sans-IO; times are the caller's monotonic s).

    Feed valid set-points with :meth:`on_setpoint` (checksum and counter already checked), then
    call :meth:`decide` once per tick with the current wheel angle.
    """

    __slots__ = (
        "_hold",
        "_last",
        "_rearm",
        "autosteer_available",
        "fault",
        "override",
        "setpoint_timeout",
    )

    def __init__(self, setpoint_timeout: float) -> None:
        if not (math.isfinite(setpoint_timeout) and setpoint_timeout > 0.0):
            raise ConfigError("setpoint_timeout", f"must be > 0 s, got {setpoint_timeout!r}")
        self.setpoint_timeout = float(setpoint_timeout)
        self.override = False
        self.fault = False
        self.autosteer_available = True
        self._last: SetpointCommand | None = None
        self._hold: float | None = None
        self._rearm = False

    @property
    def last_setpoint(self) -> SetpointCommand | None:
        """The latest valid set-point received (enabled or not)."""
        return self._last

    def on_setpoint(self, command: SetpointCommand) -> None:
        self._last = command
        if not command.enable:
            self._rearm = False

    def decide(self, now: float, wheel_angle: float) -> EcuDecision:
        last = self._last
        fresh = last is not None and now - last.received_at <= self.setpoint_timeout
        if not fresh:
            self._rearm = False  # a silence also re-arms
        reason: ManualReason | None
        if self.override:
            reason = ManualReason.OVERRIDE
        elif self.fault:
            reason = ManualReason.FAULT
        elif not self.autosteer_available:
            reason = ManualReason.UNAVAILABLE
        elif last is None:
            reason = ManualReason.NO_SETPOINT
        elif not fresh:
            reason = ManualReason.TIMEOUT
        elif not last.enable:
            reason = ManualReason.DISABLED
        elif self._rearm:
            reason = ManualReason.REARM
        else:
            reason = None
        if reason in (ManualReason.OVERRIDE, ManualReason.FAULT, ManualReason.UNAVAILABLE):
            self._rearm = True
        if reason is None and last is not None:
            self._hold = None
            return EcuDecision(True, last.angle, last.angle, None)
        if self._hold is None:
            self._hold = wheel_angle
        return EcuDecision(False, self._hold, None, reason)


# --------------------------------------------------------------------------------------------
# NMEA epochs


def epoch_sentences(
    east: float,
    north: float,
    up: float,
    yaw: float,
    *,
    datum: Datum,
    utc_seconds: float,
    quality: int = 4,
    satellites: int = 14,
    hdop: float = 0.7,
    correction_age: float | None = 1.0,
    talker: str = "GP",
) -> bytes:
    """One receiver epoch as NMEA bytes: GGA (antenna ENU position -> WGS84) then HDT.

    ``up`` is the antenna height above the datum's ellipsoid height (m); it is printed as the
    GGA altitude with a zero geoid separation, so the decoded ``height_m`` is ellipsoidal.
    Quality 0 gives a no-fix GGA (empty position, 00 satellites) and an empty HDT. The
    correction age is printed only for the differential qualities 2, 4 and 5.
    """
    utc = math.fmod(utc_seconds, SECONDS_PER_DAY)
    if quality == 0:
        gga = format_gga(latitude_deg=0.0, longitude_deg=0.0, utc_seconds=utc, quality=0)
        fields = gga[1 : gga.index("*")].split(",")
        fields[2:6] = ["", "", "", ""]
        fields[7:12] = ["00", "", "", "M", ""]
        fields[0] = f"{talker}GGA"
        return (with_checksum(",".join(fields)) + with_checksum(f"{talker}HDT,,T")).encode("ascii")
    lat, lon, height = enu_to_geodetic(east, north, up, datum)
    differential = quality in (2, 4, 5)
    gga = format_gga(
        latitude_deg=lat,
        longitude_deg=lon,
        utc_seconds=utc,
        quality=quality,
        satellites=satellites,
        hdop=hdop,
        altitude_m=height,
        geoid_separation_m=0.0,
        correction_age_s=correction_age if differential else None,
        station_id="0001" if differential else None,
        talker=talker,
    )
    return (gga + format_hdt(yaw_to_heading_deg(yaw), talker=talker)).encode("ascii")


# --------------------------------------------------------------------------------------------
# Sensors, settings, outputs


class Sensors(Protocol):
    """What the vehicle side reads when a sensor falls due (SimulatedVehicle is one)."""

    def measure_gnss(self) -> GnssSample: ...

    def measure_steering(self) -> float: ...

    def measure_speed(self) -> float: ...


@dataclass(frozen=True, slots=True)
class ExactSensors:
    """Noise-free sensors of one state: O's pose, the wheel angle (rad), the speed (m/s)."""

    pose: Pose2D
    steering_angle: float
    speed: float
    antenna: LeverArm

    def measure_gnss(self) -> GnssSample:
        east, north = antenna_from_rear_axle(self.pose, self.antenna)
        return GnssSample(east, north, self.pose.yaw)

    def measure_steering(self) -> float:
        return self.steering_angle

    def measure_speed(self) -> float:
        return self.speed


def _check_rate(key: str, value: float) -> None:
    if isinstance(value, bool) or not (isinstance(value, int | float) and 0.0 < value <= MAX_RATE):
        raise ConfigError(key, f"must be a rate in (0, {MAX_RATE:g}] Hz, got {value!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class SensorSettings:
    """How often each sensor frame goes out (Hz), the ECU's set-point timeout (s) and what the
    receiver prints in GGA (``correction_age`` s for the differential qualities 2, 4 and 5).

    The settings of the vehicle side that do not come from a scenario: :class:`PeerSettings`
    and the live simulator's :class:`~implementd.sim.live.LiveSettings` both have them, with
    these defaults and checks. Keyword-only, so each subclass keeps its own fields in front.
    """

    encoder_rate: float = 100.0
    speed_rate: float = 50.0
    ecu_rate: float = 20.0
    setpoint_timeout: float = 0.1
    satellites: int = 14
    hdop: float = 0.7
    correction_age: float = 1.0
    talker: str = "GP"

    def __post_init__(self) -> None:
        for key in ("encoder_rate", "speed_rate", "ecu_rate"):
            _check_rate(key, getattr(self, key))
        if not (
            isinstance(self.setpoint_timeout, int | float) and 0.0 < self.setpoint_timeout <= 10.0
        ):
            raise ConfigError(
                "setpoint_timeout", f"must be in (0, 10] s, got {self.setpoint_timeout!r}"
            )
        if isinstance(self.satellites, bool) or not (
            isinstance(self.satellites, int) and 0 <= self.satellites <= 99
        ):
            raise ConfigError("satellites", f"must be 0..99, got {self.satellites!r}")
        if not (isinstance(self.hdop, int | float) and 0.0 <= self.hdop <= 99.0):
            raise ConfigError("hdop", f"must be in [0, 99], got {self.hdop!r}")
        if not (
            isinstance(self.correction_age, int | float) and 0.0 <= self.correction_age <= 999.0
        ):
            raise ConfigError(
                "correction_age", f"must be in [0, 999] s, got {self.correction_age!r}"
            )
        if not (len(self.talker) == 2 and self.talker.isascii() and self.talker.isupper()):
            raise ConfigError("talker", f"must be two upper-case letters, got {self.talker!r}")


@dataclass(frozen=True, slots=True)
class PeerSettings(SensorSettings):
    """The vehicle side's wiring: where the vehicle is (datum, antenna lever arm), how often
    the receiver gives an epoch (Hz) and the :class:`SensorSettings`. ``vtg`` adds a VTG to
    each epoch."""

    datum: Datum = DEFAULT_DATUM
    antenna: LeverArm = field(default_factory=lambda: LeverArm(0.6, 0.0, 1.5))
    gnss_rate: float = 10.0
    vtg: bool = False

    def __post_init__(self) -> None:
        _check_rate("gnss_rate", self.gnss_rate)
        # A slots dataclass is a new class: zero-argument super() does not find it (3.11).
        SensorSettings.__post_init__(self)


@dataclass(frozen=True, slots=True)
class GnssOutput:
    """One epoch produced: what was measured and the bytes that carry it."""

    t: float  # simulated s since the start
    utc_seconds: float  # as printed in the GGA (seconds of the UTC day)
    quality: int
    measured: GnssSample
    data: bytes


@dataclass(frozen=True, slots=True)
class SensorFrame:
    """A frame for the bus; ``kind`` None for an injected one."""

    kind: MessageKind | None
    message: can.Message

    @property
    def name(self) -> str:
        """The DBC message name, or ``"injected"``."""
        return "injected" if self.kind is None else self.kind.value


@dataclass(frozen=True, slots=True)
class VehicleOutput:
    """What the vehicle sends at one poll, in sending order, and what its ECU decided."""

    t: float
    injected_nmea: tuple[bytes, ...]  # one serial write each
    epoch: GnssOutput | None  # None: no epoch due (or GNSS paused)
    frames: tuple[SensorFrame, ...]  # injected first, then encoder, speed, ECU status
    decision: EcuDecision

    @property
    def nmea(self) -> bytes:
        """Every byte for the serial port, as one chunk."""
        epoch = b"" if self.epoch is None else self.epoch.data
        return b"".join(self.injected_nmea) + epoch

    @property
    def messages(self) -> tuple[can.Message, ...]:
        return tuple(f.message for f in self.frames)


@dataclass(slots=True)
class PeerCounts:
    """Counts since construction (:attr:`VehicleSide.counts` is a copy)."""

    epochs: int = 0  # produced
    epochs_paused: int = 0  # due but not produced: pause_gnss(True)
    nmea_injected: int = 0
    encode_errors: int = 0  # readings the DBC cannot carry (sent flagged invalid)
    setpoints_enabled: int = 0
    setpoints_disabled: int = 0
    setpoints_rejected: int = 0
    status_frames: int = 0  # CTRL_STATUS accepted
    frames: dict[str, int] = field(default_factory=dict)  # made, per DBC name + "injected"
    rejections: dict[str, int] = field(default_factory=dict)  # rejected received, per reason


def _bump(counts: dict[str, int], key: str, n: int = 1) -> None:
    counts[key] = counts.get(key, 0) + n


# --------------------------------------------------------------------------------------------
# The vehicle side


class VehicleSide:
    """The vehicle's end of the NMEA and CAN wires, sans-IO (see the module doc).

    Fault hooks (:meth:`pause_gnss` ... :meth:`inject_can`) may be called at any time and act
    from the next poll. ``utc0`` (UTC seconds of the day at t = 0) may be set before the first
    poll, e.g. from a wall clock by the I/O shell.
    """

    def __init__(
        self, protocol: CanProtocol, settings: PeerSettings | None = None, *, utc0: float = 0.0
    ) -> None:
        s = PeerSettings() if settings is None else settings
        self.protocol = protocol
        self.settings = s
        self.utc0 = float(utc0)
        self.ecu = SimulatedEcu(s.setpoint_timeout)
        self.receiver = CanReceiver(protocol, node=Node.VEHICLE_ECU)
        self._gnss = RateSchedule(s.gnss_rate)
        self._schedules: dict[MessageKind, RateSchedule] = {
            MessageKind.STEER_ANGLE_SENSOR: RateSchedule(s.encoder_rate),
            MessageKind.VEHICLE_SPEED: RateSchedule(s.speed_rate),
            MessageKind.ECU_STATUS: RateSchedule(s.ecu_rate),
        }
        self._counters: dict[MessageKind, RollingCounter] = {
            kind: RollingCounter() for kind in SENSOR_MESSAGES
        }
        self._last_counter: dict[MessageKind, RollingCounter | None] = dict.fromkeys(
            SENSOR_MESSAGES
        )
        self._silent: set[MessageKind] = set()
        self._nmea_queue: deque[bytes] = deque()
        self._can_queue: deque[can.Message] = deque()
        self.gnss_paused = False
        self.quality = 4
        self.encoder_valid = True
        self.speed_valid = True
        self.last_steering: float | None = None  # the latest encoder reading sent
        self.last_speed: float | None = None
        self.controller_status: ControllerStatus | None = None
        self.last_encode_error: str | None = None
        # Called with every valid STEER_CMD once the ECU has it (a recorder, a benchmark).
        self.setpoint_listener: Callable[[SetpointCommand], None] | None = None
        self._counts = PeerCounts()

    # -- fault injection -------------------------------------------------------------------

    def pause_gnss(self, paused: bool) -> None:
        """Stop (True) or resume (False) the NMEA epochs, as if the receiver went silent."""
        self.gnss_paused = bool(paused)

    def set_fix_quality(self, quality: int) -> None:
        """GGA fix quality from now on (0..9; 4 = RTK fixed, the default; 0 = no fix)."""
        if isinstance(quality, bool) or not (isinstance(quality, int) and 0 <= quality <= 9):
            raise ConfigError("fix_quality", f"must be 0..9, got {quality!r}")
        self.quality = quality

    def set_override(self, on: bool) -> None:
        """The operator grabs (True) or releases (False) the wheel: ECU_STATUS.OPERATOR_OVERRIDE."""
        self.ecu.override = bool(on)

    def set_ecu_fault(self, on: bool) -> None:
        """ECU_STATUS.ECU_FAULT; while set the ECU ignores set-points."""
        self.ecu.fault = bool(on)

    def set_autosteer_available(self, on: bool) -> None:
        """ECU_STATUS.AUTOSTEER_AVAILABLE; while cleared the ECU ignores set-points."""
        self.ecu.autosteer_available = bool(on)

    def set_encoder_valid(self, valid: bool) -> None:
        """STEER_ANGLE_SENSOR.WHEEL_ANGLE_VALID."""
        self.encoder_valid = bool(valid)

    def set_speed_valid(self, valid: bool) -> None:
        """VEHICLE_SPEED.SPEED_VALID."""
        self.speed_valid = bool(valid)

    def set_silent(self, kind: MessageKind, silent: bool) -> None:
        """Cut (True) or restore (False) one sensor message's wire: none of its frames is made
        (nor its counter advanced) while cut; the first poll after restoring sends one."""
        if kind not in self._schedules:
            raise ConfigError("message", f"must be one of {[k.value for k in SENSOR_MESSAGES]}")
        if silent:
            self._silent.add(kind)
        else:
            self._silent.discard(kind)

    def inject_nmea(self, raw: bytes) -> None:
        """Send ``raw`` verbatim at the next poll (garbage, bad checksums)."""
        self._nmea_queue.append(bytes(raw))

    def inject_can(self, msg: can.Message) -> None:
        """Send ``msg`` verbatim at the next poll (forged or broken frames)."""
        self._can_queue.append(msg)

    # -- building what the vehicle sends ---------------------------------------------------

    def exact(self, pose: Pose2D, steering_angle: float = 0.0, speed: float = 0.0) -> ExactSensors:
        """Noise-free sensors of this state, with this side's antenna lever arm."""
        return ExactSensors(pose, steering_angle, speed, self.settings.antenna)

    def utc_at(self, t: float) -> float:
        """The UTC time of day printed for simulated time ``t``."""
        return math.fmod(self.utc0 + t, SECONDS_PER_DAY)

    def epoch_bytes(self, t: float, sample: GnssSample, *, quality: int | None = None) -> bytes:
        """One epoch for ``sample`` at ``t``: GGA then HDT (no schedule, no counting)."""
        s = self.settings
        return epoch_sentences(
            sample.east,
            sample.north,
            s.antenna.z,
            sample.yaw,
            datum=s.datum,
            utc_seconds=self.utc_at(t),
            quality=self.quality if quality is None else quality,
            satellites=s.satellites,
            hdop=s.hdop,
            correction_age=s.correction_age,
            talker=s.talker,
        )

    def epoch_lines(
        self, t: float, sample: GnssSample, *, quality: int | None = None
    ) -> tuple[str, ...]:
        """The lines of :meth:`epoch_bytes` (GGA, HDT), to corrupt or reorder one of them."""
        text = self.epoch_bytes(t, sample, quality=quality).decode("ascii")
        return tuple(text.splitlines(keepends=True))

    def vtg_line(self, speed: float, yaw: float) -> str:
        """A VTG for ``speed`` (m/s, clipped at 0: VTG has no reverse) along ``yaw``."""
        return format_vtg(max(0.0, speed), yaw_to_heading_deg(yaw), talker=self.settings.talker)

    def last_counter(self, kind: MessageKind) -> RollingCounter | None:
        """The counter of the latest ``kind`` frame made (None before the first)."""
        return self._last_counter[kind]

    def _encode(
        self,
        kind: MessageKind,
        encode: Callable[[RollingCounter], can.Message],
        fallback: Callable[[RollingCounter], can.Message] | None,
        counter: RollingCounter | None,
    ) -> can.Message | None:
        if counter is None:
            counter = self._counters[kind]
            self._counters[kind] = counter.next()
        self._last_counter[kind] = counter
        try:
            msg = encode(counter)
        except CanEncodeError as err:
            self._counts.encode_errors += 1
            self.last_encode_error = f"{kind.value}: {err}"
            if fallback is None:
                return None
            msg = fallback(counter)
        _bump(self._counts.frames, kind.value)
        return msg

    def steering_frame(
        self, angle: float, *, valid: bool | None = None, counter: RollingCounter | None = None
    ) -> can.Message | None:
        """STEER_ANGLE_SENSOR for ``angle`` (rad). ``valid`` defaults to the hook's state;
        ``counter`` None takes (and advances) this message's own. None only if even the
        invalid frame cannot be encoded (never with the shipped DBC)."""
        ok = self.encoder_valid if valid is None else valid
        encode = self.protocol.encode_steering_angle
        return self._reading_frame(MessageKind.STEER_ANGLE_SENSOR, encode, angle, ok, counter)

    def speed_frame(
        self, speed: float, *, valid: bool | None = None, counter: RollingCounter | None = None
    ) -> can.Message | None:
        """VEHICLE_SPEED for ``speed`` (m/s); as :meth:`steering_frame`."""
        ok = self.speed_valid if valid is None else valid
        return self._reading_frame(
            MessageKind.VEHICLE_SPEED, self.protocol.encode_speed, speed, ok, counter
        )

    def _reading_frame(
        self,
        kind: MessageKind,
        encode: Callable[[float, bool, RollingCounter], can.Message],
        value: float,
        valid: bool,
        counter: RollingCounter | None,
    ) -> can.Message | None:
        # A value the DBC cannot carry goes out as an invalid reading of 0.
        return self._encode(
            kind, lambda c: encode(value, valid, c), lambda c: encode(0.0, False, c), counter
        )

    def ecu_status_frame(
        self,
        *,
        autosteer_available: bool | None = None,
        override: bool | None = None,
        fault: bool | None = None,
        counter: RollingCounter | None = None,
    ) -> can.Message | None:
        """ECU_STATUS; each flag defaults to the ECU's state."""
        ecu = self.ecu
        flags = {
            "autosteer_available": ecu.autosteer_available
            if autosteer_available is None
            else autosteer_available,
            "override": ecu.override if override is None else override,
            "fault": ecu.fault if fault is None else fault,
        }
        return self._encode(
            MessageKind.ECU_STATUS,
            lambda c: self.protocol.encode_ecu_status(counter=c, **flags),
            None,
            counter,
        )

    # -- one poll --------------------------------------------------------------------------

    def poll(
        self, t: float, sensors: Sensors, *, wheel_angle: float, now: float | None = None
    ) -> VehicleOutput:
        """Everything the vehicle sends at simulated time ``t`` and the ECU's decision.

        ``wheel_angle`` (rad) is the true wheel angle the ECU holds when it goes manual; ``now``
        is the caller's monotonic time of the set-points' receive stamps (default ``t``).
        """
        frames = [SensorFrame(None, msg) for msg in self._can_queue]
        self._can_queue.clear()
        if frames:
            _bump(self._counts.frames, "injected", len(frames))
        injected = tuple(self._nmea_queue)
        self._nmea_queue.clear()
        self._counts.nmea_injected += len(injected)

        epoch: GnssOutput | None = None
        if self._gnss.due(t):
            if self.gnss_paused:
                self._counts.epochs_paused += 1
            else:
                epoch = self._epoch(t, sensors)

        decision = self.ecu.decide(t if now is None else now, wheel_angle)

        schedules = self._schedules
        silent = self._silent
        kind = MessageKind.STEER_ANGLE_SENSOR
        if kind not in silent and schedules[kind].due(t):
            self.last_steering = sensors.measure_steering()
            self._append(frames, kind, self.steering_frame(self.last_steering))
        kind = MessageKind.VEHICLE_SPEED
        if kind not in silent and schedules[kind].due(t):
            self.last_speed = sensors.measure_speed()
            self._append(frames, kind, self.speed_frame(self.last_speed))
        kind = MessageKind.ECU_STATUS
        if kind not in silent and schedules[kind].due(t):
            self._append(frames, kind, self.ecu_status_frame())
        return VehicleOutput(t, injected, epoch, tuple(frames), decision)

    def step(
        self,
        t: float,
        pose: Pose2D,
        *,
        steering_angle: float = 0.0,
        speed: float = 0.0,
        now: float | None = None,
    ) -> VehicleOutput:
        """:meth:`poll` for a noise-free state (tests, benchmarks)."""
        return self.poll(
            t, self.exact(pose, steering_angle, speed), wheel_angle=steering_angle, now=now
        )

    @staticmethod
    def _append(frames: list[SensorFrame], kind: MessageKind, msg: can.Message | None) -> None:
        if msg is not None:
            frames.append(SensorFrame(kind, msg))

    def _epoch(self, t: float, sensors: Sensors) -> GnssOutput:
        sample = sensors.measure_gnss()
        data = self.epoch_bytes(t, sample)
        if self.settings.vtg:
            data += self.vtg_line(sensors.measure_speed(), sample.yaw).encode("ascii")
        self._counts.epochs += 1
        return GnssOutput(t, self.utc_at(t), self.quality, sample, data)

    # -- what the daemon sends -------------------------------------------------------------

    def receive_filters(self) -> list[CanFilter]:
        """The frames this side reads (the DBC's, for the vehicle ECU's node)."""
        return self.protocol.receive_filters(Node.VEHICLE_ECU)

    def on_frame(self, msg: can.Message, at: float) -> Verdict:
        """Take one frame from the bus, received at the caller's monotonic ``at`` (s).

        A valid STEER_CMD goes to the ECU (applied by the next poll); a valid CTRL_STATUS is
        kept in :attr:`controller_status`; anything else is counted per reject reason.
        """
        verdict = self.receiver.classify(msg, at)
        reading = verdict.reading
        counts = self._counts
        if isinstance(reading, SetpointCommand):
            self.ecu.on_setpoint(reading)
            if reading.enable:
                counts.setpoints_enabled += 1
            else:
                counts.setpoints_disabled += 1
            if self.setpoint_listener is not None:
                self.setpoint_listener(reading)
        elif isinstance(reading, ControllerStatus):
            self.controller_status = reading
            counts.status_frames += 1
        elif verdict.reason is not None:
            _bump(counts.rejections, verdict.reason.value)
            if verdict.kind is MessageKind.STEER_CMD:
                counts.setpoints_rejected += 1
        return verdict

    @property
    def encode_errors(self) -> int:
        return self._counts.encode_errors

    @property
    def setpoint(self) -> SetpointCommand | None:
        """The latest valid STEER_CMD (enabled or not)."""
        return self.ecu.last_setpoint

    @property
    def counts(self) -> PeerCounts:
        c = self._counts
        return replace(c, frames=dict(c.frames), rejections=dict(c.rejections))
