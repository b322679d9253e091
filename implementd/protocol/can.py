"""CAN protocol layer (sans-IO): DBC loading, frame encoding, receive validation, bus health.

Theory of operation
-------------------
``dbc/implementd.dbc`` is the wire contract (classic CAN 2.0A, 8-byte frames, little-endian
signals). Message and signal names are fixed here; IDs, scaling and ranges are read from the
DBC and checked once by :func:`load_protocol`, so a DBC the daemon cannot use stops it at
start-up with a :class:`~implementd.errors.DbcError` naming the problem. SI inside (rad, m/s,
m); the DBC's units exist only on the wire. Signs follow conventions.md (delta > 0 steers left,
Ts > 0 ahead of O, Ty > 0 left, y_T > 0 left of the path).

Sending: ``encode_*`` build one :class:`can.Message` with cantools strict encoding (a value
outside the DBC's range raises :class:`~implementd.errors.CanEncodeError`, nothing is clipped),
a 4-bit :class:`RollingCounter` advanced once per encoded frame and a CRC-8 SAE J1850 checksum
over the ID and the payload. Receiving: :class:`CanReceiver` checks each frame in a fixed order
(receive time, frame type, DLC, ID, length, checksum, rolling counter, validity flag, range),
stops at the first failure, counts it under a :class:`RejectReason` and never raises.
:class:`BusHealth` follows the controller state from SocketCAN error frames. The DBC
requirements, the checksum, the counter rules (gap, repeat, stale, resynchronisation) and the
error-frame decoding are specified in docs/can.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import Enum, IntEnum, StrEnum
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar, Final, TypeAlias, cast

import can
import cantools
import crc
from can.typechecking import CanFilter
from cantools.database.can import Message as DbcMessage
from cantools.errors import Error as CantoolsError

from implementd.core.geometry import ImplementGeometry
from implementd.core.inputs import ControllerReport, InputKind, InputStatus
from implementd.core.laws import LawName
from implementd.core.states import BusState as BusState  # re-exported: the CAN side's name for it
from implementd.core.supervisor import Fault, Mode
from implementd.errors import CanEncodeError, DbcError

# --------------------------------------------------------------------------------------------
# Names on the wire
# --------------------------------------------------------------------------------------------

CAN_SFF_MASK: Final = 0x7FF
CAN_ERR_MASK: Final = 0x1FFFFFFF

# linux/can/error.h: error class bits, in the arbitration ID of an error frame.
CAN_ERR_TX_TIMEOUT: Final = 0x001
CAN_ERR_LOSTARB: Final = 0x002
CAN_ERR_CRTL: Final = 0x004
CAN_ERR_PROT: Final = 0x008
CAN_ERR_TRX: Final = 0x010
CAN_ERR_ACK: Final = 0x020
CAN_ERR_BUSOFF: Final = 0x040
CAN_ERR_BUSERROR: Final = 0x080
CAN_ERR_RESTARTED: Final = 0x100
CAN_ERR_CNT: Final = 0x200
# data[1] of a CAN_ERR_CRTL frame.
CAN_ERR_CRTL_RX_OVERFLOW: Final = 0x01
CAN_ERR_CRTL_TX_OVERFLOW: Final = 0x02
CAN_ERR_CRTL_RX_WARNING: Final = 0x04
CAN_ERR_CRTL_TX_WARNING: Final = 0x08
CAN_ERR_CRTL_RX_PASSIVE: Final = 0x10
CAN_ERR_CRTL_TX_PASSIVE: Final = 0x20
CAN_ERR_CRTL_ACTIVE: Final = 0x40

COUNTER_MODULUS: Final = 16


class Node(StrEnum):
    """DBC nodes (BU_)."""

    IMPLEMENTD = "IMPLEMENTD"
    VEHICLE_ECU = "VEHICLE_ECU"


class MessageKind(StrEnum):
    """The DBC messages the daemon uses; values are the DBC message names."""

    STEER_CMD = "STEER_CMD"
    STEER_ANGLE_SENSOR = "STEER_ANGLE_SENSOR"
    VEHICLE_SPEED = "VEHICLE_SPEED"
    ECU_STATUS = "ECU_STATUS"
    CTRL_STATUS = "CTRL_STATUS"


class ControllerMode(IntEnum):
    """CTRL_STATUS.CTRL_MODE (VAL_ table in the DBC; must match)."""

    STANDBY = 0
    READY = 1
    ENGAGED = 2
    FAULT = 3


class LawCode(IntEnum):
    """CTRL_STATUS.CTRL_LAW (VAL_ table in the DBC; must match)."""

    CLASSICAL = 0
    DESIRED_DEVIATION = 1
    BACKSTEPPING = 2
    LINE_SHIFT = 3
    PREDICTIVE = 4
    MPC = 5


class FaultCode(IntEnum):
    """CTRL_STATUS.FAULT_CODE (VAL_ table in the DBC; must match). 0 = no fault.

    Reached from :class:`implementd.core.supervisor.Fault` through :data:`FAULT_CODE` only;
    255 is for anything else.
    """

    NONE = 0
    CLOCK = 1
    GNSS_STALE = 2
    FIX_QUALITY = 3
    FIX_UNSETTLED = 4
    HEADING_STALE = 5
    ENCODER_STALE = 6
    ENCODER_INVALID = 7
    SPEED_STALE = 8
    ECU_STALE = 9
    ECU_OVERRIDE = 10
    ECU_FAULT = 11
    AUTOSTEER_UNAVAILABLE = 12
    CAN_STATE_UNKNOWN = 13
    CAN_ERROR_PASSIVE = 14
    CAN_BUS_OFF = 15
    CAN_SEND_FAILED = 16
    NO_PATH = 17
    PATH_BEFORE_START = 18
    PATH_AFTER_END = 19
    OFF_PATH = 20
    TOOL_DEVIATION = 21
    H5_VIOLATED = 22
    LAW_CANNOT_COMMAND = 23
    HEADING_UNCERTAIN = 24
    POSITION_JUMP = 25
    INTERNAL = 255


# Domain enum -> wire code, explicitly (never by name): a renamed member cannot silently change
# what goes on the bus, and a test checks that every member has exactly one code.
MODE_CODE: Final[Mapping[Mode, ControllerMode]] = MappingProxyType(
    {
        Mode.STANDBY: ControllerMode.STANDBY,
        Mode.READY: ControllerMode.READY,
        Mode.ENGAGED: ControllerMode.ENGAGED,
        Mode.FAULT: ControllerMode.FAULT,
    }
)
LAW_CODE: Final[Mapping[LawName, LawCode]] = MappingProxyType(
    {
        LawName.CLASSICAL: LawCode.CLASSICAL,
        LawName.DESIRED_DEVIATION: LawCode.DESIRED_DEVIATION,
        LawName.BACKSTEPPING: LawCode.BACKSTEPPING,
        LawName.LINE_SHIFT: LawCode.LINE_SHIFT,
        LawName.PREDICTIVE: LawCode.PREDICTIVE,
        LawName.MPC: LawCode.MPC,
    }
)
FAULT_CODE: Final[Mapping[Fault, FaultCode]] = MappingProxyType(
    {
        Fault.CLOCK: FaultCode.CLOCK,
        Fault.GNSS_STALE: FaultCode.GNSS_STALE,
        Fault.FIX_QUALITY: FaultCode.FIX_QUALITY,
        Fault.FIX_UNSETTLED: FaultCode.FIX_UNSETTLED,
        Fault.POSITION_JUMP: FaultCode.POSITION_JUMP,
        Fault.HEADING_STALE: FaultCode.HEADING_STALE,
        Fault.HEADING_UNCERTAIN: FaultCode.HEADING_UNCERTAIN,
        Fault.ENCODER_STALE: FaultCode.ENCODER_STALE,
        Fault.ENCODER_INVALID: FaultCode.ENCODER_INVALID,
        Fault.SPEED_STALE: FaultCode.SPEED_STALE,
        Fault.ECU_STALE: FaultCode.ECU_STALE,
        Fault.ECU_OVERRIDE: FaultCode.ECU_OVERRIDE,
        Fault.ECU_FAULT: FaultCode.ECU_FAULT,
        Fault.AUTOSTEER_UNAVAILABLE: FaultCode.AUTOSTEER_UNAVAILABLE,
        Fault.CAN_STATE_UNKNOWN: FaultCode.CAN_STATE_UNKNOWN,
        Fault.CAN_ERROR_PASSIVE: FaultCode.CAN_ERROR_PASSIVE,
        Fault.CAN_BUS_OFF: FaultCode.CAN_BUS_OFF,
        Fault.CAN_SEND_FAILED: FaultCode.CAN_SEND_FAILED,
        Fault.NO_PATH: FaultCode.NO_PATH,
        Fault.PATH_BEFORE_START: FaultCode.PATH_BEFORE_START,
        Fault.PATH_AFTER_END: FaultCode.PATH_AFTER_END,
        Fault.OFF_PATH: FaultCode.OFF_PATH,
        Fault.TOOL_DEVIATION: FaultCode.TOOL_DEVIATION,
        Fault.H5_VIOLATED: FaultCode.H5_VIOLATED,
        Fault.LAW_CANNOT_COMMAND: FaultCode.LAW_CANNOT_COMMAND,
    }
)
# Wire code -> domain enum (decoding CTRL_STATUS on the vehicle side); FaultCode.NONE and
# FaultCode.INTERNAL have no domain fault.
MODE_FROM_CODE: Final[Mapping[ControllerMode, Mode]] = MappingProxyType(
    {code: mode for mode, code in MODE_CODE.items()}
)
LAW_FROM_CODE: Final[Mapping[LawCode, LawName]] = MappingProxyType(
    {code: law for law, code in LAW_CODE.items()}
)
FAULT_FROM_CODE: Final[Mapping[FaultCode, Fault]] = MappingProxyType(
    {code: fault for fault, code in FAULT_CODE.items()}
)


# --------------------------------------------------------------------------------------------
# What the daemon needs from the DBC
# --------------------------------------------------------------------------------------------


class _Role(Enum):
    FLAG = "a 1-bit flag"
    COUNTER = "a 4-bit rolling counter"
    CHECKSUM = "an 8-bit checksum"
    ENUM = "an enumeration"
    PHYSICAL = "a physical value"


# SI value of one DBC unit, per quantity.
_UNITS: Final[Mapping[str, Mapping[str, float]]] = MappingProxyType(
    {
        "angle": MappingProxyType({"deg": math.pi / 180.0, "rad": 1.0}),
        "speed": MappingProxyType({"m/s": 1.0, "km/h": 1.0 / 3.6}),
        "length": MappingProxyType({"mm": 1e-3, "cm": 1e-2, "m": 1.0}),
    }
)


@dataclass(frozen=True, slots=True)
class _SignalSpec:
    name: str
    role: _Role
    length: int
    signed: bool = False
    quantity: str = ""  # PHYSICAL: a key of _UNITS
    resolution: float = 0.0  # PHYSICAL: coarsest acceptable factor, SI
    span: float = 0.0  # PHYSICAL: the DBC range must include [-span, +span], SI
    limit: float = math.inf  # PHYSICAL: and stay inside [-limit, +limit], SI
    enum: type[IntEnum] | None = None


@dataclass(frozen=True, slots=True)
class _MessageSpec:
    kind: MessageKind
    sender: Node
    signals: tuple[_SignalSpec, ...]
    validity: str | None = None  # flag whose 0 means "the sender says the value is invalid"


def _flag(name: str) -> _SignalSpec:
    return _SignalSpec(name, _Role.FLAG, 1)


_COUNTER = _SignalSpec("COUNTER", _Role.COUNTER, 4)
_CHECKSUM = _SignalSpec("CHECKSUM", _Role.CHECKSUM, 8)
_DEG = math.pi / 180.0


def _wheel_angle(name: str) -> _SignalSpec:
    # 0.01 deg or finer; at least +-30 deg; a front wheel never exceeds 90 deg.
    return _SignalSpec(name, _Role.PHYSICAL, 16, True, "angle", 0.01 * _DEG, 30 * _DEG, 90 * _DEG)


_SPECS: Final[tuple[_MessageSpec, ...]] = (
    _MessageSpec(
        MessageKind.STEER_CMD,
        Node.IMPLEMENTD,
        (_wheel_angle("STEER_ANGLE_REQ"), _flag("STEER_ENABLE"), _COUNTER, _CHECKSUM),
    ),
    _MessageSpec(
        MessageKind.STEER_ANGLE_SENSOR,
        Node.VEHICLE_ECU,
        (_wheel_angle("WHEEL_ANGLE"), _flag("WHEEL_ANGLE_VALID"), _COUNTER, _CHECKSUM),
        validity="WHEEL_ANGLE_VALID",
    ),
    _MessageSpec(
        MessageKind.VEHICLE_SPEED,
        Node.VEHICLE_ECU,
        (
            _SignalSpec("SPEED", _Role.PHYSICAL, 16, True, "speed", 0.01, 10.0, 100.0),
            _flag("SPEED_VALID"),
            _COUNTER,
            _CHECKSUM,
        ),
        validity="SPEED_VALID",
    ),
    _MessageSpec(
        MessageKind.ECU_STATUS,
        Node.VEHICLE_ECU,
        (
            _flag("AUTOSTEER_AVAILABLE"),
            _flag("OPERATOR_OVERRIDE"),
            _flag("ECU_FAULT"),
            _COUNTER,
            _CHECKSUM,
        ),
    ),
    _MessageSpec(
        MessageKind.CTRL_STATUS,
        Node.IMPLEMENTD,
        (
            _SignalSpec("CTRL_MODE", _Role.ENUM, 3, enum=ControllerMode),
            _SignalSpec("CTRL_LAW", _Role.ENUM, 3, enum=LawCode),
            _flag("Y_T_VALID"),
            _SignalSpec("FAULT_CODE", _Role.ENUM, 8, enum=FaultCode),
            _SignalSpec("Y_T", _Role.PHYSICAL, 16, True, "length", 0.01, 10.0),
            # +-50 m: every ImplementGeometry (its sanity bound) must be encodable.
            _SignalSpec("IMPL_TS", _Role.PHYSICAL, 14, True, "length", 0.01, 50.0),
            _SignalSpec("IMPL_TY", _Role.PHYSICAL, 14, True, "length", 0.01, 50.0),
            _COUNTER,
        ),
    ),
)

# The messages of one physical value, one 0/1 flag and COUNTER (and CHECKSUM), as
# (value signal, what the value is called in errors, flag signal).
_ONE_VALUE: Final[Mapping[MessageKind, tuple[str, str, str]]] = MappingProxyType(
    {
        MessageKind.STEER_CMD: ("STEER_ANGLE_REQ", "angle", "STEER_ENABLE"),
        MessageKind.STEER_ANGLE_SENSOR: ("WHEEL_ANGLE", "angle", "WHEEL_ANGLE_VALID"),
        MessageKind.VEHICLE_SPEED: ("SPEED", "speed", "SPEED_VALID"),
    }
)

# --------------------------------------------------------------------------------------------
# Compiled view of the DBC
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _SignalCodec:
    name: str
    role: _Role
    scale: float
    offset: float
    si: float  # SI per DBC unit; 1.0 for non-physical signals
    raw_lo: int  # raw range allowed by the DBC's [min|max]
    raw_hi: int
    choices: frozenset[int] | None

    def to_si(self, raw: int) -> float:
        return (raw * self.scale + self.offset) * self.si


@dataclass(frozen=True, slots=True)
class _MessageCodec:
    kind: MessageKind
    sender: Node
    frame_id: int
    length: int
    cycle_time: float  # s
    message: DbcMessage
    signals: Mapping[str, _SignalCodec]
    checksum_byte: int | None
    id_prefix: bytes  # frame ID as the checksum sees it
    validity: str | None
    fields: tuple[_Field, ...]  # every signal's bit layout, in DBC order


@dataclass(frozen=True, slots=True)
class _Field:
    """One little-endian integer signal's place in the payload, for the table-free codec.

    Encoding replicates cantools' strict encode exactly (its own conversion object computes the
    raw value, the same range test with its 1e-6 LSB tolerance, value-table entries exempt);
    ``tests/test_canproto.py`` checks both agree, frame for frame, on random values.
    """

    name: str
    start: int  # bit of the LSB (cantools' numbering for little-endian signals)
    length: int
    signed: bool
    mask: int  # (1 << length) - 1
    sign: int  # the sign bit, 1 << (length - 1), if signed; else 0
    conversion: Any  # cantools' BaseConversion of the signal
    minimum: float | None
    maximum: float | None
    tolerance: float  # |scale| * 1e-6, as cantools
    choices: frozenset[int] | None  # raw values of the value table, if any

    def raw(self, value: int | float) -> int:
        """The raw field for a physical value; raises CanEncodeError as cantools would refuse."""
        raw = self.conversion.numeric_scaled_to_raw(value)
        choices = self.choices
        if choices is None or raw not in choices:
            if self.minimum is not None and value < self.minimum - self.tolerance:
                raise CanEncodeError(f"{self.name}: {value} is below {self.minimum}")
            if self.maximum is not None and value > self.maximum + self.tolerance:
                raise CanEncodeError(f"{self.name}: {value} is above {self.maximum}")
        length = self.length
        if self.signed:
            if not -(1 << (length - 1)) <= raw < 1 << (length - 1):
                raise CanEncodeError(f"{self.name}: {raw} does not fit {length} signed bits")
        elif not 0 <= raw < 1 << length:
            raise CanEncodeError(f"{self.name}: {raw} does not fit {length} bits")
        return int(raw)


def _field_raw(word: int, shift: int, mask: int, sign: int) -> int:
    """One field of a payload read as a little-endian integer ``word``.

    ``sign`` is the field's sign bit (0 if unsigned): ``(x ^ sign) - sign`` is the two's
    complement value without a branch, and leaves an unsigned field as it is.
    """
    return (((word >> shift) & mask) ^ sign) - sign


def _decode_raw(fields: tuple[_Field, ...], data: bytes) -> dict[str, int]:
    """The raw fields of a payload of the right length, as cantools' decode(scaling=False)."""
    word = int.from_bytes(data, "little")
    return {f.name: _field_raw(word, f.start, f.mask, f.sign) for f in fields}


def _fields(msg: DbcMessage) -> tuple[_Field, ...]:
    out = []
    for sig in msg.signals:
        conversion = sig.conversion
        choices = conversion.choices
        out.append(
            _Field(
                name=sig.name,
                start=sig.start,
                length=sig.length,
                signed=bool(sig.is_signed),
                mask=(1 << sig.length) - 1,
                sign=1 << (sig.length - 1) if sig.is_signed else 0,
                conversion=conversion,
                minimum=sig.minimum,
                maximum=sig.maximum,
                tolerance=abs(float(conversion.scale)) * 1e-6,
                choices=frozenset(int(k) for k in choices) if choices else None,
            )
        )
    return tuple(out)


def _num(value: Any) -> float | None:
    return None if value is None else float(value)


def _check_signal(msg: DbcMessage, spec: _SignalSpec, problems: list[str]) -> _SignalCodec | None:
    where = f"signal {msg.name}.{spec.name}"
    try:
        sig = msg.get_signal_by_name(spec.name)
    except KeyError:
        problems.append(f"{where} is missing (needed as {spec.role.value})")
        return None
    found = len(problems)
    if sig.byte_order != "little_endian":
        problems.append(f"{where} is {sig.byte_order}, but the protocol is little-endian (Intel)")
    if sig.length != spec.length:
        problems.append(f"{where} is {sig.length} bits long, expected {spec.length}")
    if bool(sig.is_signed) != spec.signed:
        kind = "signed" if spec.signed else "unsigned"
        problems.append(f"{where} must be {kind}")
    if sig.is_float:
        problems.append(f"{where} must be an integer signal, not IEEE float")
    scale, offset = float(sig.scale), float(sig.offset)
    lo, hi = _num(sig.minimum), _num(sig.maximum)
    if spec.role is not _Role.PHYSICAL and (scale != 1.0 or offset != 0.0):
        problems.append(f"{where} must have factor 1 and offset 0, has ({scale:g},{offset:g})")
    si = 1.0
    if spec.role is _Role.PHYSICAL:
        units = _UNITS[spec.quantity]
        unit = sig.unit or ""
        if unit not in units:
            problems.append(f"{where} has unit {unit!r}, expected one of {sorted(units)}")
        else:
            si = units[unit]
        if not scale > 0.0:
            problems.append(f"{where} must have a positive factor, has {scale:g}")
        elif scale * si > spec.resolution * (1 + 1e-9):
            problems.append(
                f"{where} factor {scale:g} {unit} is coarser than {spec.resolution / si:g} {unit}"
            )
        if lo is None or hi is None:
            problems.append(f"{where} needs a [min|max] range")
        elif lo * si > -spec.span * (1 - 1e-9) or hi * si < spec.span * (1 - 1e-9):
            problems.append(
                f"{where} range [{lo:g}|{hi:g}] {unit} does not cover +-{spec.span / si:g} {unit}"
            )
        elif max(abs(lo), abs(hi)) * si > spec.limit:
            problems.append(
                f"{where} range [{lo:g}|{hi:g}] {unit} exceeds +-{spec.limit / si:g} {unit}"
            )
    choices: frozenset[int] | None = None
    if spec.enum is not None:
        expected = {int(e.value): e.name for e in spec.enum}
        table = {int(k): str(v) for k, v in (sig.choices or {}).items()}
        if table != expected:
            problems.append(
                f"{where} value table {table} differs from the daemon's {spec.enum.__name__} "
                f"{expected}"
            )
        choices = frozenset(expected)
    if spec.role is _Role.CHECKSUM and sig.start % 8 != 0:
        problems.append(f"{where} must fill one whole byte (start bit {sig.start})")
    if len(problems) > found:
        return None

    field_lo = -(1 << (spec.length - 1)) if spec.signed else 0
    field_hi = (1 << (spec.length - 1)) - 1 if spec.signed else (1 << spec.length) - 1
    if scale <= 0.0:  # pragma: no cover - reported above for physical signals
        return None
    raw_lo = field_lo if lo is None else math.ceil((lo - offset) / scale - 1e-6)
    raw_hi = field_hi if hi is None else math.floor((hi - offset) / scale + 1e-6)
    if raw_lo < field_lo or raw_hi > field_hi or raw_lo > raw_hi:
        problems.append(
            f"{where} range [{lo}|{hi}] does not fit its {spec.length}-bit "
            f"{'signed' if spec.signed else 'unsigned'} field"
        )
        return None
    return _SignalCodec(spec.name, spec.role, scale, offset, si, raw_lo, raw_hi, choices)


def _check_message(
    db: cantools.database.Database, spec: _MessageSpec, problems: list[str]
) -> _MessageCodec | None:
    name = spec.kind.value
    try:
        msg = db.get_message_by_name(name)
    except KeyError:
        problems.append(f"message {name} is missing")
        return None
    found = len(problems)
    if msg.is_extended_frame or msg.frame_id > CAN_SFF_MASK:
        problems.append(
            f"message {name} must have an 11-bit standard ID, has extended ID 0x{msg.frame_id:X}"
        )
    if msg.is_fd:
        problems.append(f"message {name} is CAN FD, but the bus is classic CAN")
    if msg.length != 8:
        problems.append(f"message {name} is {msg.length} bytes long, expected 8")
    if msg.is_multiplexed() or msg.is_container:
        problems.append(f"message {name} must not be multiplexed or a container")
    cycle_ms = msg.cycle_time
    if cycle_ms is None or cycle_ms <= 0:
        problems.append(f"message {name} needs a positive GenMsgCycleTime")
    wanted = {s.name for s in spec.signals}
    extra = sorted(s.name for s in msg.signals if s.name not in wanted)
    if extra:
        problems.append(f"message {name} has signals the daemon does not know: {extra}")
    codecs = {s.name: _check_signal(msg, s, problems) for s in spec.signals}
    if len(problems) > found:
        return None
    checksum_byte = None
    for sig_spec in spec.signals:
        if sig_spec.role is _Role.CHECKSUM:
            checksum_byte = msg.get_signal_by_name(sig_spec.name).start // 8
    return _MessageCodec(
        kind=spec.kind,
        sender=spec.sender,
        frame_id=msg.frame_id,
        length=msg.length,
        cycle_time=float(cycle_ms or 0) / 1000.0,
        message=msg,
        signals=MappingProxyType({k: v for k, v in codecs.items() if v is not None}),
        checksum_byte=checksum_byte,
        id_prefix=msg.frame_id.to_bytes(2, "little"),
        validity=spec.validity,
        fields=_fields(msg),
    )


def parse_protocol(data: bytes, source: str) -> CanProtocol:
    """Parse a DBC's bytes (cantools strict mode) and check it gives everything the daemon needs.

    ``source`` names the file in messages. Raises :class:`DbcError` naming it and every problem
    found: a DBC cantools refuses (syntax, overlapping signals, unused value tables...), a
    missing message or signal, or a signal whose layout or scaling the daemon cannot use.
    Reading the file is the I/O edge's job (:func:`implementd.io.files.load_protocol`).
    """
    path = source
    try:
        # cp1252 is the DBC encoding cantools assumes when it reads a file itself.
        db = cantools.database.load_string(
            data.decode("cp1252"), database_format="dbc", strict=True
        )
    except (CantoolsError, ValueError, LookupError, TypeError) as err:
        # cantools wraps parse errors in UnsupportedDatabaseFormatError; a non-text file can
        # surface as UnicodeDecodeError (a ValueError).
        raise DbcError(f"{path}: cantools refuses this DBC (strict mode): {err}") from err
    if not isinstance(db, cantools.database.Database):
        raise DbcError(f"{path}: not a CAN database")
    problems: list[str] = []
    codecs = [_check_message(db, spec, problems) for spec in _SPECS]
    ids: dict[int, str] = {}
    for codec in codecs:
        if codec is None:
            continue
        other = ids.setdefault(codec.frame_id, codec.kind.value)
        if other != codec.kind.value:
            problems.append(f"messages {other} and {codec.kind} share ID 0x{codec.frame_id:X}")
    if problems:
        raise DbcError(f"{path}: unusable DBC: " + "; ".join(problems))
    bitrate = None
    if db.buses and db.buses[0].baudrate:
        bitrate = int(db.buses[0].baudrate)
    return CanProtocol(Path(path), {c.kind: c for c in codecs if c is not None}, bitrate)


# --------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RollingCounter:
    """A 4-bit rolling counter value; :meth:`next` wraps 15 -> 0."""

    value: int = 0
    MODULUS: ClassVar[int] = COUNTER_MODULUS

    def __post_init__(self) -> None:
        if type(self.value) is not int or not 0 <= self.value < self.MODULUS:
            raise CanEncodeError(f"rolling counter must be an int in 0..15, got {self.value!r}")

    def next(self) -> RollingCounter:
        return RollingCounter((self.value + 1) % self.MODULUS)


def _counter_value(counter: RollingCounter | int) -> int:
    if isinstance(counter, RollingCounter):
        return counter.value
    return RollingCounter(counter).value


def _finite(what: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CanEncodeError(f"{what} must be a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True, slots=True)
class _Crc8:
    """CRC-8 SAE J1850, table-driven.

    The table is built with the ``crc`` package (each entry is its CRC of one byte with zero
    init and xor-out), so the polynomial has a single source; only the byte loop is ours,
    because crc.Calculator costs 10-20 us per 9-byte frame against about 1 us here. The tests
    check this against crc.Calculator(crc.Crc8.SAEJ1850) on random data.
    """

    table: tuple[int, ...]
    init: int
    xor_out: int

    @classmethod
    def sae_j1850(cls) -> _Crc8:
        cfg = crc.Crc8.SAEJ1850.value
        if cfg.width != 8 or cfg.reverse_input or cfg.reverse_output:  # pragma: no cover
            raise DbcError(f"crc package: unexpected SAE J1850 configuration {cfg}")
        bare = crc.Calculator(crc.Configuration(8, cfg.polynomial, 0, 0, False, False), True)
        table = tuple(bare.checksum(bytes((i,))) for i in range(256))
        return cls(table, cfg.init_value, cfg.final_xor_value)

    def __call__(self, data: bytes | bytearray) -> int:
        return self.register(data) ^ self.xor_out

    def register(self, data: bytes | bytearray, reg: int | None = None) -> int:
        """The register after ``data``, from ``reg`` (default: the initial value), before the
        final xor: the receiver computes it once for each message's ID prefix."""
        reg = self.init if reg is None else reg
        table = self.table
        for byte in data:
            reg = table[reg ^ byte]
        return reg

    def resume_skipping(self, reg: int, data: bytes, skip: int) -> int:
        """The CRC from register ``reg`` (see :meth:`register`) over ``data`` without its byte
        ``skip`` (the CHECKSUM's own), without joining the pieces into a new buffer."""
        table = self.table
        for byte in data[:skip]:
            reg = table[reg ^ byte]
        for byte in data[skip + 1 :]:
            reg = table[reg ^ byte]
        return reg ^ self.xor_out


class CanProtocol:
    """The checked DBC: frame IDs, encoders for every message, CRC. Build with parse_protocol.

    Immutable after construction; encoding holds no state (the caller owns the counters).
    """

    __slots__ = ("_by_id", "_codecs", "_crc", "bitrate", "path")

    def __init__(
        self, path: Path, codecs: Mapping[MessageKind, _MessageCodec], bitrate: int | None
    ) -> None:
        self.path = path
        self.bitrate = bitrate  # from the DBC's Baudrate attribute, bit/s
        self._codecs: Mapping[MessageKind, _MessageCodec] = MappingProxyType(dict(codecs))
        self._by_id: Mapping[int, _MessageCodec] = MappingProxyType(
            {c.frame_id: c for c in codecs.values()}
        )
        self._crc = _Crc8.sae_j1850()

    # -- description -----------------------------------------------------------------------

    def frame_id(self, kind: MessageKind) -> int:
        return self._codecs[kind].frame_id

    def cycle_time(self, kind: MessageKind) -> float:
        """Nominal period in seconds (GenMsgCycleTime)."""
        return self._codecs[kind].cycle_time

    def sent_by(self, node: Node) -> tuple[MessageKind, ...]:
        return tuple(k for k, c in self._codecs.items() if c.sender is node)

    def received_by(self, node: Node) -> tuple[MessageKind, ...]:
        return tuple(k for k, c in self._codecs.items() if c.sender is not node)

    def receive_filters(self, node: Node = Node.IMPLEMENTD) -> list[CanFilter]:
        """python-can ``can_filters`` passing exactly the standard IDs ``node`` receives.

        On SocketCAN these become kernel filters; error frames are governed separately by the
        error mask (python-can enables all error classes), so they still reach BusHealth.
        """
        return [
            {"can_id": self._codecs[k].frame_id, "can_mask": CAN_SFF_MASK, "extended": False}
            for k in self.received_by(node)
        ]

    def checksum(self, kind: MessageKind, data: bytes | bytearray) -> int:
        """CRC-8 SAE J1850 of ``data`` (a full payload) as the DBC defines it for ``kind``."""
        codec = self._codecs[kind]
        k = codec.checksum_byte
        if k is None:
            raise CanEncodeError(f"message {kind} carries no CHECKSUM")
        return self._crc(codec.id_prefix + bytes(data[:k]) + bytes(data[k + 1 :]))

    # -- encoding --------------------------------------------------------------------------

    def _encode(self, kind: MessageKind, values: dict[str, int | float]) -> can.Message:
        codec = self._codecs[kind]
        if codec.checksum_byte is not None:
            values["CHECKSUM"] = 0
        fields = codec.fields
        if len(values) != len(fields):
            raise CanEncodeError(f"{kind}: signals {sorted(values)} are not the message's")
        word = 0
        try:
            for f in fields:
                word |= (f.raw(values[f.name]) & ((1 << f.length) - 1)) << f.start
        except CanEncodeError as err:
            raise CanEncodeError(f"{kind}: {err}") from err
        except (ValueError, KeyError, TypeError, OverflowError) as err:
            raise CanEncodeError(f"{kind}: {err!r}") from err
        data = bytearray(word.to_bytes(codec.length, "little"))
        k = codec.checksum_byte
        if k is not None:
            data[k] = self._crc(codec.id_prefix + data[:k] + data[k + 1 :])
        return can.Message(
            arbitration_id=codec.frame_id,
            is_extended_id=False,
            dlc=codec.length,
            data=data,
            check=False,
        )

    def _dbc_value(self, kind: MessageKind, signal: str, si_value: float, what: str) -> float:
        return _finite(what, si_value) / self._codecs[kind].signals[signal].si

    def _encode_one_value(
        self, kind: MessageKind, si_value: float, flag: bool, counter: RollingCounter | int
    ) -> can.Message:
        """A message of one SI value, one 0/1 flag and COUNTER (:data:`_ONE_VALUE`)."""
        signal, what, flag_signal = _ONE_VALUE[kind]
        return self._encode(
            kind,
            {
                signal: self._dbc_value(kind, signal, si_value, what),
                flag_signal: 1 if flag else 0,
                "COUNTER": _counter_value(counter),
            },
        )

    def encode_setpoint(
        self, angle_rad: float, enable: bool, counter: RollingCounter | int
    ) -> can.Message:
        """STEER_CMD: front-wheel angle request (rad, > 0 left), enable, counter, CRC."""
        return self._encode_one_value(MessageKind.STEER_CMD, angle_rad, enable, counter)

    def encode_status(
        self,
        *,
        mode: ControllerMode,
        law: LawCode,
        fault: FaultCode,
        y_t: float | None,
        geometry: ImplementGeometry,
        counter: RollingCounter | int,
    ) -> can.Message:
        """CTRL_STATUS. ``y_t`` in metres, None when unknown (Y_T_VALID = 0)."""
        kind = MessageKind.CTRL_STATUS
        try:
            codes = (ControllerMode(mode), LawCode(law), FaultCode(fault))
        except ValueError as err:
            raise CanEncodeError(f"{kind}: {err}") from err
        return self._encode(
            kind,
            {
                "CTRL_MODE": int(codes[0]),
                "CTRL_LAW": int(codes[1]),
                "FAULT_CODE": int(codes[2]),
                "Y_T_VALID": 0 if y_t is None else 1,
                "Y_T": 0.0 if y_t is None else self._dbc_value(kind, "Y_T", y_t, "y_t"),
                "IMPL_TS": self._dbc_value(kind, "IMPL_TS", geometry.ts, "ts"),
                "IMPL_TY": self._dbc_value(kind, "IMPL_TY", geometry.ty, "ty"),
                "COUNTER": _counter_value(counter),
            },
        )

    def encode_steering_angle(
        self, angle_rad: float, valid: bool, counter: RollingCounter | int
    ) -> can.Message:
        """STEER_ANGLE_SENSOR, as the vehicle sends it (simulator, tests)."""
        return self._encode_one_value(MessageKind.STEER_ANGLE_SENSOR, angle_rad, valid, counter)

    def encode_speed(self, speed: float, valid: bool, counter: RollingCounter | int) -> can.Message:
        """VEHICLE_SPEED (m/s, > 0 forward), as the vehicle sends it."""
        return self._encode_one_value(MessageKind.VEHICLE_SPEED, speed, valid, counter)

    def encode_ecu_status(
        self,
        *,
        autosteer_available: bool,
        override: bool,
        fault: bool,
        counter: RollingCounter | int,
    ) -> can.Message:
        """ECU_STATUS, as the vehicle sends it."""
        return self._encode(
            MessageKind.ECU_STATUS,
            {
                "AUTOSTEER_AVAILABLE": 1 if autosteer_available else 0,
                "OPERATOR_OVERRIDE": 1 if override else 0,
                "ECU_FAULT": 1 if fault else 0,
                "COUNTER": _counter_value(counter),
            },
        )


# --------------------------------------------------------------------------------------------
# Readings
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SteeringReading:
    """A valid measured front-wheel angle (rad, > 0 left)."""

    angle: float
    counter: int
    received_at: float


@dataclass(frozen=True, slots=True)
class SpeedReading:
    """A valid vehicle speed (m/s, > 0 forward)."""

    speed: float
    counter: int
    received_at: float


@dataclass(frozen=True, slots=True)
class EcuStatus:
    autosteer_available: bool
    override: bool
    fault: bool
    counter: int
    received_at: float


@dataclass(frozen=True, slots=True)
class SetpointCommand:
    """STEER_CMD as the vehicle receives it (simulator side)."""

    angle: float
    enable: bool
    counter: int
    received_at: float


@dataclass(frozen=True, slots=True)
class ControllerStatus:
    """CTRL_STATUS as the vehicle receives it. Lengths in metres; y_t None when unknown."""

    mode: ControllerMode
    law: LawCode
    fault: FaultCode
    y_t: float | None
    ts: float
    ty: float
    counter: int
    received_at: float


Reading: TypeAlias = SteeringReading | SpeedReading | EcuStatus | SetpointCommand | ControllerStatus


# (payload word, counter, received_at) -> the reading of a frame that passed every check.
_ReadingBuilder: TypeAlias = Callable[[int, int, float], Reading]


def _reading_builder(codec: _MessageCodec) -> _ReadingBuilder:
    """The function that turns an accepted payload of ``codec``'s message into its reading.

    Everything per message is looked up here, once: each signal's place in the payload word
    (see :func:`_field_raw`) and its scaling. A physical value is ``(raw * scale + offset) * si``,
    the same operations in the same order as :meth:`_SignalCodec.to_si`, so the same float.
    """
    layout = {f.name: (f.start, f.mask, f.sign) for f in codec.fields}

    def flag(name: str) -> int:  # the shift of a 1-bit unsigned signal (checked by the specs)
        return layout[name][0]

    def one_signal(
        name: str, reading: Callable[[float, int, float], SteeringReading | SpeedReading]
    ) -> _ReadingBuilder:
        """The builder of a reading that carries one physical signal (wheel angle, speed)."""
        shift, mask, sign = layout[name]
        sig = codec.signals[name]
        scale, offset, si_factor = sig.scale, sig.offset, sig.si

        def build(word: int, counter: int, t: float) -> Reading:
            raw = _field_raw(word, shift, mask, sign)
            return reading((raw * scale + offset) * si_factor, counter, t)

        return build

    kind = codec.kind
    if kind is MessageKind.STEER_ANGLE_SENSOR:
        return one_signal("WHEEL_ANGLE", SteeringReading)
    if kind is MessageKind.VEHICLE_SPEED:
        return one_signal("SPEED", SpeedReading)
    if kind is MessageKind.ECU_STATUS:
        available = flag("AUTOSTEER_AVAILABLE")
        override = flag("OPERATOR_OVERRIDE")
        fault = flag("ECU_FAULT")

        def ecu(word: int, counter: int, t: float) -> Reading:
            return EcuStatus(
                bool((word >> available) & 1),
                bool((word >> override) & 1),
                bool((word >> fault) & 1),
                counter,
                t,
            )

        return ecu

    # The vehicle side's messages (simulator, tests): not on the daemon's path.
    def si(word: int, name: str) -> float:
        return codec.signals[name].to_si(_field_raw(word, *layout[name]))

    def raw(word: int, name: str) -> int:
        return _field_raw(word, *layout[name])

    if kind is MessageKind.STEER_CMD:

        def setpoint(word: int, counter: int, t: float) -> Reading:
            enable = bool(raw(word, "STEER_ENABLE"))
            return SetpointCommand(si(word, "STEER_ANGLE_REQ"), enable, counter, t)

        return setpoint

    def status(word: int, counter: int, t: float) -> Reading:
        return ControllerStatus(
            ControllerMode(raw(word, "CTRL_MODE")),
            LawCode(raw(word, "CTRL_LAW")),
            FaultCode(raw(word, "FAULT_CODE")),
            si(word, "Y_T") if raw(word, "Y_T_VALID") else None,
            si(word, "IMPL_TS"),
            si(word, "IMPL_TY"),
            counter,
            t,
        )

    return status


# --------------------------------------------------------------------------------------------
# Bus health
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BusCounters:
    error_frames: int = 0
    unspecified: int = 0  # error frames carrying no error class (e.g. read from ASC logs)
    malformed: int = 0  # error frames too short for the data their class announces
    bus_off: int = 0
    restarted: int = 0
    controller: int = 0
    protocol: int = 0
    bus_error: int = 0
    no_ack: int = 0
    lost_arbitration: int = 0
    transceiver: int = 0
    tx_timeout: int = 0
    rx_overflow: int = 0
    tx_overflow: int = 0
    send_ok: int = 0
    send_failed: int = 0


@dataclass(frozen=True, slots=True)
class BusHealthSnapshot:
    state: BusState
    state_since: float | None  # time of the last state change, None if never changed
    counters: BusCounters
    tx_error_count: int | None  # from CAN_ERR_CNT, None until reported
    rx_error_count: int | None
    last_error_frame_at: float | None
    last_send_ok_at: float | None
    last_send_failure_at: float | None
    last_send_failure_reason: str | None
    recent_send_failure: bool  # a send failed within the configured window


_CLASS_COUNTERS: Final = (
    (CAN_ERR_TX_TIMEOUT, "tx_timeout"),
    (CAN_ERR_LOSTARB, "lost_arbitration"),
    (CAN_ERR_CRTL, "controller"),
    (CAN_ERR_PROT, "protocol"),
    (CAN_ERR_TRX, "transceiver"),
    (CAN_ERR_ACK, "no_ack"),
    (CAN_ERR_BUSOFF, "bus_off"),
    (CAN_ERR_BUSERROR, "bus_error"),
    (CAN_ERR_RESTARTED, "restarted"),
)


class BusHealth:
    """Controller state from SocketCAN error frames, plus send outcomes. See the module doc."""

    def __init__(self, send_failure_window: float = 1.0) -> None:
        if not (math.isfinite(send_failure_window) and send_failure_window > 0.0):
            raise ValueError(f"send_failure_window must be > 0 s, got {send_failure_window!r}")
        self.send_failure_window = send_failure_window
        self._state = BusState.ERROR_ACTIVE
        self._state_since: float | None = None
        self._counts: dict[str, int] = dict.fromkeys(BusCounters.__dataclass_fields__, 0)
        self._tx_errors: int | None = None
        self._rx_errors: int | None = None
        self._last_error_at: float | None = None
        self._last_ok_at: float | None = None
        self._last_fail_at: float | None = None
        self._last_fail_reason: str | None = None

    @property
    def state(self) -> BusState:
        return self._state

    @property
    def counters(self) -> BusCounters:
        return BusCounters(**self._counts)

    @property
    def last_send_failure_at(self) -> float | None:
        return self._last_fail_at

    @property
    def error_frames(self) -> int:
        return self._counts["error_frames"]

    @property
    def sends_failed(self) -> int:
        return self._counts["send_failed"]

    def _set_state(self, state: BusState, now: float) -> None:
        if state is not self._state:
            self._state = state
            self._state_since = now

    def on_error_frame(self, msg: can.Message, received_at: float) -> None:
        """Account one error frame (``msg.is_error_frame``). Never raises."""
        self._counts["error_frames"] += 1
        self._last_error_at = received_at
        classes = msg.arbitration_id & CAN_ERR_MASK
        data = bytes(msg.data or b"")
        if classes == 0:
            self._counts["unspecified"] += 1
            return
        for bit, name in _CLASS_COUNTERS:
            if classes & bit:
                self._counts[name] += 1
        if classes & CAN_ERR_CNT:
            if len(data) >= 8:
                self._tx_errors, self._rx_errors = data[6], data[7]
            else:
                self._counts["malformed"] += 1
        if classes & CAN_ERR_BUSOFF:
            self._set_state(BusState.BUS_OFF, received_at)
            return
        if classes & CAN_ERR_RESTARTED:
            self._set_state(BusState.ERROR_ACTIVE, received_at)
        if classes & CAN_ERR_CRTL:
            if len(data) < 2:
                self._counts["malformed"] += 1
                return
            status = data[1]
            if status & CAN_ERR_CRTL_RX_OVERFLOW:
                self._counts["rx_overflow"] += 1
            if status & CAN_ERR_CRTL_TX_OVERFLOW:
                self._counts["tx_overflow"] += 1
            if status & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                self._set_state(BusState.ERROR_PASSIVE, received_at)
            elif status & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
                self._set_state(BusState.ERROR_WARNING, received_at)
            elif status & CAN_ERR_CRTL_ACTIVE:
                self._set_state(BusState.ERROR_ACTIVE, received_at)

    def send_ok(self, now: float) -> None:
        self._counts["send_ok"] += 1
        self._last_ok_at = now

    def send_failed(self, reason: str, now: float) -> None:
        """A send raised (ENOBUFS, CanOperationError...); ``reason`` is kept for the log."""
        self._counts["send_failed"] += 1
        self._last_fail_at = now
        self._last_fail_reason = reason

    def send_failed_within(self, now: float, window: float | None = None) -> bool:
        """True if a send failed in the last ``window`` seconds (default: the configured one)."""
        span = self.send_failure_window if window is None else window
        return self._last_fail_at is not None and now - self._last_fail_at <= span

    def snapshot(self, now: float) -> BusHealthSnapshot:
        return BusHealthSnapshot(
            state=self._state,
            state_since=self._state_since,
            counters=self.counters,
            tx_error_count=self._tx_errors,
            rx_error_count=self._rx_errors,
            last_error_frame_at=self._last_error_at,
            last_send_ok_at=self._last_ok_at,
            last_send_failure_at=self._last_fail_at,
            last_send_failure_reason=self._last_fail_reason,
            recent_send_failure=self.send_failed_within(now),
        )


# --------------------------------------------------------------------------------------------
# Receiving
# --------------------------------------------------------------------------------------------


class RejectReason(StrEnum):
    BAD_TIMESTAMP = "bad_timestamp"
    ERROR_FRAME = "error_frame"
    REMOTE_FRAME = "remote_frame"
    FD_FRAME = "fd_frame"
    DLC_MISMATCH = "dlc_mismatch"
    EXTENDED_ID = "extended_id"
    UNKNOWN_ID = "unknown_id"
    OWN_ID = "own_id"
    WRONG_DLC = "wrong_dlc"
    BAD_CHECKSUM = "bad_checksum"
    UNDECODABLE = "undecodable"
    REPEATED_COUNTER = "repeated_counter"
    STALE_COUNTER = "stale_counter"
    INVALID_FLAG = "invalid_flag"
    OUT_OF_RANGE = "out_of_range"


class Freshness(StrEnum):
    NO_DATA = "no_data"  # no fresh frame ever
    STALE = "stale"  # no fresh frame within the timeout
    REPORTS_INVALID = "reports_invalid"  # fresh frames, but the sender flags its value invalid
    VALUE_REJECTED = "value_rejected"  # fresh frames, but the latest value was out of range
    OK = "ok"


@dataclass(frozen=True, slots=True)
class Verdict:
    """What the receiver made of one frame: a reading, or the reason it was rejected."""

    reading: Reading | None
    reason: RejectReason | None
    kind: MessageKind | None  # the message the frame's ID belongs to, if any
    # More readings carried by the same frame (a protocol whose one message reports several
    # inputs, e.g. ISOBUS Guidance Machine Status: angle and readiness); empty for the DBC.
    extra: tuple[Reading, ...] = ()


@dataclass(frozen=True, slots=True)
class SourceStatus:
    """Per-message receive state. "Fresh" = passed the integrity and counter checks.

    For the supervisor: ``last_fresh_at`` says the sender is alive (it goes stale when frames
    stop, fail their checksum or repeat their counter); ``latest_value_ok`` is False while the
    sender flags its value invalid (or sends it out of range), which is not staleness.
    """

    kind: MessageKind
    accepted: int
    last_fresh_at: float | None
    last_accepted_at: float | None
    last_invalid_at: float | None
    last_outcome: RejectReason | None  # of the latest fresh frame; None = accepted
    gaps: int
    frames_lost: int
    resyncs: int  # resynchronisations after a silence (the first frame is not counted)
    rejected: Mapping[RejectReason, int]

    @property
    def reports_invalid(self) -> bool:
        """The latest fresh frame had its validity flag cleared."""
        return self.last_outcome is RejectReason.INVALID_FLAG

    @property
    def latest_value_ok(self) -> bool:
        """The latest fresh frame was accepted as a reading."""
        return self.last_fresh_at is not None and self.last_outcome is None

    def freshness(self, now: float, timeout: float) -> Freshness:
        if self.last_fresh_at is None:
            return Freshness.NO_DATA
        if now - self.last_fresh_at > timeout:
            return Freshness.STALE
        if self.last_outcome is RejectReason.INVALID_FLAG:
            return Freshness.REPORTS_INVALID
        if self.last_outcome is not None:
            return Freshness.VALUE_REJECTED
        return Freshness.OK


@dataclass(slots=True)
class _Track:
    """Mutable per-message receive state (private to one CanReceiver)."""

    resync_after: float
    counter: int | None = None
    last_heard_at: float = -math.inf
    last_fresh_at: float | None = None
    last_accepted_at: float | None = None
    last_invalid_at: float | None = None
    last_outcome: RejectReason | None = None
    accepted: int = 0
    gaps: int = 0
    lost: int = 0
    resyncs: int = 0
    rejected: dict[RejectReason, int] = field(default_factory=dict)


# One signal whose DBC range is narrower than its field: (shift, mask, sign, raw_lo, raw_hi,
# value table); see _field_raw.
_RangeCheck: TypeAlias = tuple[int, int, int, int, int, frozenset[int] | None]


@dataclass(frozen=True, slots=True)
class _RxPlan:
    """One received message's checks, compiled from its codec when the receiver is built.

    The payload is read once as a little-endian integer (``word``). Before the reading is built
    only what the checks need is decoded: the counter, the validity flag and the signals whose
    DBC range is narrower than their bit field (a 1-bit flag or the 4-bit counter spanning their
    field cannot be out of range, and the CHECKSUM byte is checked by the CRC). The CRC resumes
    from the register after the frame ID's two bytes, which are the same for every frame.
    """

    kind: MessageKind
    track: _Track
    length: int
    checksum_byte: int | None
    crc_seed: int  # the CRC register after id_prefix
    counter_shift: int
    validity_shift: int | None
    ranged: tuple[_RangeCheck, ...]
    build: _ReadingBuilder

    @classmethod
    def compile(cls, codec: _MessageCodec, track: _Track, crc: _Crc8) -> _RxPlan:
        layout = {f.name: f for f in codec.fields}
        # parse_protocol guarantees it (every spec'd signal is in the DBC, nothing else is):
        # the check the per-frame "undecodable" test made, done once.
        if set(layout) != set(codec.signals):  # pragma: no cover - see _check_message
            raise DbcError(f"{codec.kind}: signals {sorted(layout)} != {sorted(codec.signals)}")
        ranged = []
        for name, sig in codec.signals.items():
            f = layout[name]
            lowest, highest = -f.sign, f.mask - 2 * f.sign  # what the field can hold
            if sig.choices is not None or sig.raw_lo > lowest or sig.raw_hi < highest:
                ranged.append((f.start, f.mask, f.sign, sig.raw_lo, sig.raw_hi, sig.choices))
        validity = None if codec.validity is None else layout[codec.validity].start
        return cls(
            kind=codec.kind,
            track=track,
            length=codec.length,
            checksum_byte=codec.checksum_byte,
            crc_seed=crc.register(codec.id_prefix),
            counter_shift=layout["COUNTER"].start,
            validity_shift=validity,
            ranged=tuple(ranged),
            build=_reading_builder(codec),
        )


_COUNTER_MASK: Final = COUNTER_MODULUS - 1


class CanReceiver:
    """Validates received frames for one node into typed readings (see the module doc).

    ``max_counter_jump``: largest counter step accepted as a gap (2..15).
    ``resync_after``: silence (s) after which any counter resynchronises, per message;
    default ``max_counter_jump`` cycle times.
    """

    def __init__(
        self,
        protocol: CanProtocol,
        *,
        node: Node = Node.IMPLEMENTD,
        bus_health: BusHealth | None = None,
        max_counter_jump: int = 7,
        resync_after: Mapping[MessageKind, float] | None = None,
    ) -> None:
        if not 2 <= max_counter_jump <= COUNTER_MODULUS - 1:
            raise ValueError(f"max_counter_jump must be in 2..15, got {max_counter_jump}")
        self.protocol = protocol
        self.node = node
        self.bus_health = BusHealth() if bus_health is None else bus_health
        self.max_counter_jump = max_counter_jump
        codecs = protocol._codecs
        self._rx: dict[int, _MessageCodec] = {
            codecs[k].frame_id: codecs[k] for k in protocol.received_by(node)
        }
        self._own_ids = frozenset(codecs[k].frame_id for k in protocol.sent_by(node))
        self._tracks: dict[MessageKind, _Track] = {}
        for codec in self._rx.values():
            after = (resync_after or {}).get(codec.kind, max_counter_jump * codec.cycle_time)
            if not (math.isfinite(after) and after > 0.0):
                raise ValueError(f"resync_after[{codec.kind}] must be > 0 s, got {after!r}")
            self._tracks[codec.kind] = _Track(after)
        self._plans: dict[int, _RxPlan] = {
            frame_id: _RxPlan.compile(codec, self._tracks[codec.kind], protocol._crc)
            for frame_id, codec in self._rx.items()
        }
        self._rejections: dict[RejectReason, int] = dict.fromkeys(RejectReason, 0)
        # A rejection's verdict carries no reading: one immutable object per (reason, message).
        self._rejected: dict[tuple[RejectReason, MessageKind | None], Verdict] = {
            (reason, kind): Verdict(None, reason, kind)
            for reason in RejectReason
            for kind in (None, *self._tracks)
        }

    @property
    def rejections(self) -> Mapping[RejectReason, int]:
        """Rejected frames per reason since construction (a copy)."""
        return MappingProxyType(dict(self._rejections))

    def source_status(self, kind: MessageKind) -> SourceStatus:
        tr = self._tracks[kind]
        return SourceStatus(
            kind=kind,
            accepted=tr.accepted,
            last_fresh_at=tr.last_fresh_at,
            last_accepted_at=tr.last_accepted_at,
            last_invalid_at=tr.last_invalid_at,
            last_outcome=tr.last_outcome,
            gaps=tr.gaps,
            frames_lost=tr.lost,
            resyncs=tr.resyncs,
            rejected=MappingProxyType(dict(tr.rejected)),
        )

    def accept(self, msg: can.Message, received_at: float) -> Reading | None:
        """The reading ``msg`` carries, or None if rejected (reason counted)."""
        return self.classify(msg, received_at).reading

    def classify(self, msg: can.Message, received_at: float) -> Verdict:
        """Like :meth:`accept`, also telling why a frame was rejected."""
        # isinstance with a tuple: the same test as int | float, cheaper to evaluate.
        if not (isinstance(received_at, (int, float)) and math.isfinite(received_at)):
            return self._reject(RejectReason.BAD_TIMESTAMP)
        if msg.is_error_frame:
            self.bus_health.on_error_frame(msg, received_at)
            return self._reject(RejectReason.ERROR_FRAME)
        if msg.is_remote_frame:
            return self._reject(RejectReason.REMOTE_FRAME)
        if msg.is_fd:
            return self._reject(RejectReason.FD_FRAME)
        data = bytes(msg.data or b"")
        if msg.dlc != len(data):
            return self._reject(RejectReason.DLC_MISMATCH)
        if msg.is_extended_id:
            return self._reject(RejectReason.EXTENDED_ID)
        plan = self._plans.get(msg.arbitration_id)
        if plan is None:
            if msg.arbitration_id in self._own_ids:
                return self._reject(RejectReason.OWN_ID)
            return self._reject(RejectReason.UNKNOWN_ID)
        track = plan.track
        kind = plan.kind
        if len(data) != plan.length:
            return self._reject(RejectReason.WRONG_DLC, track, kind)
        k = plan.checksum_byte
        if k is not None and data[k] != self.protocol._crc.resume_skipping(plan.crc_seed, data, k):
            return self._reject(RejectReason.BAD_CHECKSUM, track, kind)
        word = int.from_bytes(data, "little")

        counter = (word >> plan.counter_shift) & _COUNTER_MASK
        silent = received_at - track.last_heard_at > track.resync_after
        track.last_heard_at = received_at
        if track.counter is None or silent:
            if track.counter is not None:
                track.resyncs += 1
        else:
            step = (counter - track.counter) % COUNTER_MODULUS
            if step == 0:
                return self._reject(RejectReason.REPEATED_COUNTER, track, kind)
            if step > self.max_counter_jump:
                return self._reject(RejectReason.STALE_COUNTER, track, kind)
            if step > 1:
                track.gaps += 1
                track.lost += step - 1
        track.counter = counter
        track.last_fresh_at = received_at

        validity = plan.validity_shift
        if validity is not None and not (word >> validity) & 1:
            track.last_invalid_at = received_at
            return self._reject(RejectReason.INVALID_FLAG, track, kind, fresh=True)
        for shift, mask, sign, lo, hi, choices in plan.ranged:
            value = _field_raw(word, shift, mask, sign)
            if value not in choices if choices is not None else not lo <= value <= hi:
                return self._reject(RejectReason.OUT_OF_RANGE, track, kind, fresh=True)

        track.last_outcome = None
        track.last_accepted_at = received_at
        track.accepted += 1
        return Verdict(plan.build(word, counter, received_at), None, kind)

    def _reject(
        self,
        reason: RejectReason,
        track: _Track | None = None,
        kind: MessageKind | None = None,
        *,
        fresh: bool = False,
    ) -> Verdict:
        self._rejections[reason] += 1
        if track is not None:
            track.rejected[reason] = track.rejected.get(reason, 0) + 1
            if fresh:
                track.last_outcome = reason
        return self._rejected[reason, kind]


# --------------------------------------------------------------------------------------------
# The DBC contract as the connection's vehicle protocol
# --------------------------------------------------------------------------------------------

_INPUT_MESSAGES: Final[Mapping[InputKind, MessageKind]] = MappingProxyType(
    {
        InputKind.STEERING: MessageKind.STEER_ANGLE_SENSOR,
        InputKind.SPEED: MessageKind.VEHICLE_SPEED,
        InputKind.READINESS: MessageKind.ECU_STATUS,
    }
)


class DbcVehicle:
    """The DBC contract (``dbc/implementd.dbc``) as a connection's ``VehicleProtocol``.

    Frames in: a :class:`CanReceiver` for the IMPLEMENTD node (the one owner of each input's
    receive state and of the rejection counts). Frames out: STEER_CMD for each set-point and
    CTRL_STATUS every ``1 / status_rate`` seconds, with their rolling counters (advanced once
    per encoded frame, sent or not).
    """

    name = "dbc"

    def __init__(self, protocol: CanProtocol, *, status_rate: float | None = 10.0) -> None:
        self.protocol = protocol
        self.receiver = CanReceiver(protocol, node=Node.IMPLEMENTD)
        self.status_period: Final = None if status_rate is None else 1.0 / status_rate
        self._tracks = self.receiver._tracks
        self._setpoint_counter = 0
        self._status_counter = 0

    @property
    def rejections(self) -> Mapping[str, int]:
        # RejectReason is a StrEnum: its members are the str keys (a read-only live view).
        return MappingProxyType(cast("dict[str, int]", self.receiver._rejections))

    def receive_filters(self) -> list[CanFilter]:
        return self.protocol.receive_filters(self.receiver.node)

    def receive(self, msg: can.Message, at: float) -> Verdict:
        return self.receiver.classify(msg, at)

    def input_status(self, kind: InputKind) -> InputStatus:
        track = self._tracks[_INPUT_MESSAGES[kind]]
        fresh = track.last_fresh_at
        return InputStatus(
            fresh, track.last_accepted_at, fresh is not None and track.last_outcome is None
        )

    def command_frames(
        self, angle: float, enabled: bool, at: float = 0.0
    ) -> tuple[can.Message, ...]:
        frame = self.protocol.encode_setpoint(angle, enabled, self._setpoint_counter)
        self._setpoint_counter = (self._setpoint_counter + 1) % COUNTER_MODULUS
        return (frame,)

    def status_frames(self, report: ControllerReport) -> tuple[can.Message, ...]:
        counter = self._status_counter
        self._status_counter = (counter + 1) % COUNTER_MODULUS
        fault = FaultCode.NONE if report.fault is None else FAULT_CODE[report.fault]
        return (
            self.protocol.encode_status(
                mode=MODE_CODE[report.mode],
                law=LAW_CODE[report.law],
                fault=fault,
                y_t=report.tool_lateral,
                geometry=report.implement,
                counter=counter,
            ),
        )
