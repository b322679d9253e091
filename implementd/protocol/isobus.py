"""ISO 11783 (ISOBUS) automatic steering, sans-IO: NAME, address claim, guidance messages.

Theory of operation
-------------------
Frames. ISOBUS is J1939 on 29-bit identifiers: priority (bits 26-28), extended data page (25),
data page (24), PDU format PF (16-23), PDU specific PS (8-15), source address SA (0-7). When
PF < 240 (PDU1) PS is the destination address and the PGN is ``DP<<16 | PF<<8``; otherwise
(PDU2) PS belongs to the PGN and the frame goes to everyone. ISO 11783 leaves EDP at 0; a frame
with EDP set is not ISOBUS and is rejected. Address 254 is the null address (a CF without one,
"cannot claim"), 255 the global (broadcast) destination. Payload fields are little-endian.

NAME (ISO 11783-5, 64 bits, sent little-endian as the Address Claimed payload): identity number
bits 0-20, manufacturer code 21-31, ECU instance 32-34, function instance 35-39, function 40-47,
reserved 48 (0), device class 49-55, device class instance 56-59, industry group 60-62,
self-configurable address 63. The *lower* NAME value has the higher priority.

Address claim (:class:`AddressClaimer`; states in :class:`ClaimState`). At start the CF sends a
Request (PGN 0xEA00, from the null address, to global) for Address Claimed (PGN 0xEE00) and
listens for ``contention_time`` (250 ms), learning who holds which address. It then claims its
preferred address when that is free or held by a NAME it beats; otherwise, if self-configurable,
the first free address of the dynamic range (128 up to 235 for agriculture, 247 for global,
207 for construction/marine/industrial, 158 on-highway); otherwise it sends Cannot Claim
(Address Claimed from 254) and stays silent. After sending a claim it waits ``contention_time``
before normal traffic (CLAIMING -> CLAIMED). A later
claim of its address by another NAME is contention: the lower NAME keeps the address (we re-send
our claim when we win; when we lose we move on as above, and stop sending guidance at once). A
Request for Address Claimed to global or to us is answered with our claim (Cannot Claim, after a
NAME-derived pseudo-random 0-153 ms delay, when we have none); a non-claim frame from another
CF that uses our address makes us re-send our claim (address violation). Commanded Address
(PGN 0xFED8) is not supported: it is counted and ignored.

Guidance (ISO 11783-7 as implemented in AgIsoStack++; byte layouts in docs/isobus.md). Guidance
System Command (GSC, PGN 0xAD00, from the guidance system, every 100 ms, priority 3): the
commanded curvature and the command status (not intended to steer / intended to steer / error /
not available). Guidance Machine Status (GMS, PGN 0xAC00, from the steering controller, every
100 ms): the estimated curvature, mechanical lockout, readiness, steering input position, request
reset command status, limit status, exit reason code, remote engage switch. Curvature is 0.25
km^-1 per bit with an offset of -8032 km^-1 (raw 0 = -8032, 32128 = 0, 0xFAFF = +8031.75
km^-1); raw values above 0xFAFF are J1939's error (0xFExx) and not-available (0xFFxx)
indicators and carry no curvature. Wheel-Based Speed and Distance (WBSD, PGN 0xFE48, 100 ms):
0.001 m/s per bit and a direction (reverse / forward / error / not available).

Signs. ISO 11783-7 curvature is positive when the machine moves forward and turns to the
driver's *right*; conventions.md has delta > 0 steering *left* and c > 0 for a left turn. So on
the wire kappa_iso = -kappa, and for the bicycle model kappa = tan(delta) / L (eq. of
conventions.md: omega = v tan(delta) / L = v kappa), delta = atan(L kappa). The conversions are
:func:`curvature_from_angle` and :func:`angle_from_curvature`; km^-1 and the sign flip exist only
in :func:`encode_gsc` / :func:`decode_gms` and friends. Inside: SI (1/m, rad, m/s, s).

Every input is untrusted: :class:`GuidanceClient` accepts a GMS or WBSD only as a 29-bit data
frame of DLC 8 from the address currently claimed by the steering controller it bound to (the
only CF whose claimed NAME has the configured function code; none when two have it), with a
curvature field that is a number (a WBSD from any one CF that claimed its address); anything
else is counted by :class:`IsobusReject` and dropped.
It never raises for bad input.

Why our own code and not can-j1939 / python-can-j1939 (evaluated in docs/isobus.md): the
library's ECU starts a background thread in its constructor and times claims with
``time.time()`` (the wall clock) in that thread, takes frames through python-can's threaded
Notifier and sends from there; the daemon is one asyncio loop with a deadline-scheduled tick and
a sans-IO core whose time is an argument, so it would add threads, locks and a second clock to
the control path. Its claim announces the preferred address without learning which are taken,
steps to ``address + 1`` on a lost contention without a range check, and it has no guidance
PGNs: what we need (a claim state machine and three 8-byte PGNs) is small enough to own.

Checked against AgIsoStack++ (github.com/Open-Agriculture/AgIsoStack-plus-plus, commit
509a920cadff634612e8972158e1c293c9f372c7): isobus/src/isobus_guidance_interface.cpp and
isobus/include/isobus/isobus/isobus_guidance_interface.hpp (GSC/GMS layout, scaling, 100 ms
period, 150 ms timeout), isobus/src/can_NAME.cpp (NAME bits), isobus/src/
can_internal_control_function.cpp and can_network_manager.cpp (claim procedure, 250 ms,
arbitration ranges, cannot-claim from 254), isobus/src/isobus_speed_distance_messages.cpp
(WBSD). Two deliberate differences: we round the curvature to the nearest bit (AgIsoStack
rounds to a quarter bit, then truncates), and we treat raw values above 0xFAFF as "no value".
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from types import MappingProxyType
from typing import TYPE_CHECKING, Final

from implementd.errors import CanEncodeError, ConfigError

if TYPE_CHECKING:
    import can
    from can.typechecking import CanFilter

__all__ = [
    "GLOBAL_ADDRESS",
    "NULL_ADDRESS",
    "PGN_ADDRESS_CLAIMED",
    "PGN_COMMANDED_ADDRESS",
    "PGN_GUIDANCE_MACHINE_STATUS",
    "PGN_GUIDANCE_SYSTEM_COMMAND",
    "PGN_REQUEST",
    "PGN_WHEEL_BASED_SPEED",
    "AddressClaimer",
    "ClaimState",
    "CommandStatus",
    "ExitReason",
    "GuidanceClient",
    "GuidanceCommand",
    "Identifier",
    "IsobusReject",
    "IsobusSettings",
    "LimitStatus",
    "Lockout",
    "MachineStatus",
    "Name",
    "ResetRequest",
    "SlotState",
    "WheelSpeed",
    "address_claimed_frame",
    "angle_from_curvature",
    "arbitration_range",
    "check_frame",
    "curvature_from_angle",
    "decode_gms",
    "decode_gsc",
    "decode_id",
    "decode_wbsd",
    "encode_gms",
    "encode_gsc",
    "encode_id",
    "encode_wbsd",
    "is_due",
    "make_frame",
    "next_deadline",
    "request_frame",
]

PGN_GUIDANCE_MACHINE_STATUS: Final = 0xAC00
PGN_GUIDANCE_SYSTEM_COMMAND: Final = 0xAD00
PGN_REQUEST: Final = 0xEA00
PGN_ADDRESS_CLAIMED: Final = 0xEE00
PGN_COMMANDED_ADDRESS: Final = 0xFED8
PGN_WHEEL_BASED_SPEED: Final = 0xFE48

NULL_ADDRESS: Final = 0xFE
GLOBAL_ADDRESS: Final = 0xFF
FIRST_DYNAMIC_ADDRESS: Final = 128

GUIDANCE_PERIOD: Final = 0.1  # s, ISO 11783-7 (GSC, GMS)
GUIDANCE_TIMEOUT: Final = 0.15  # s, AgIsoStack's GUIDANCE_MESSAGE_TIMEOUT_MS
CONTENTION_TIME: Final = 0.25  # s, ISO 11783-5
MAX_CANNOT_CLAIM_DELAY: Final = 0.153  # s, ISO 11783-5 pseudo-random delay 0..153 ms
PRIORITY_GUIDANCE: Final = 3
PRIORITY_DEFAULT: Final = 6

CURVATURE_RESOLUTION: Final = 0.25  # km^-1 per bit
CURVATURE_OFFSET: Final = -8032.0  # km^-1 at raw 0
RAW_MAX_VALID_16: Final = 0xFAFF  # J1939: 0xFB00.. reserved, 0xFExx error, 0xFFxx not available
SPEED_RESOLUTION: Final = 0.001  # m/s per bit (WBSD)
# In our sign (1/m, > 0 left): ISO's -8032 km^-1 (raw 0) is 8.032 1/m to the left.
MAX_CURVATURE: Final = -CURVATURE_OFFSET / 1000.0
MIN_CURVATURE: Final = -(RAW_MAX_VALID_16 * CURVATURE_RESOLUTION + CURVATURE_OFFSET) / 1000.0

_ID_MASK: Final = 0x1FFFFFFF
_PDU2_THRESHOLD: Final = 240


# --------------------------------------------------------------------------------------------
# Identifiers
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Identifier:
    """A decoded 29-bit J1939/ISOBUS identifier. ``destination`` is 255 for PDU2 PGNs."""

    priority: int
    pgn: int
    source: int
    destination: int = GLOBAL_ADDRESS

    @property
    def pdu1(self) -> bool:
        return ((self.pgn >> 8) & 0xFF) < _PDU2_THRESHOLD


def encode_id(priority: int, pgn: int, source: int, destination: int = GLOBAL_ADDRESS) -> int:
    """The 29-bit identifier; raises :class:`CanEncodeError` for a field out of range."""
    for what, value, high in (
        ("priority", priority, 7),
        ("source address", source, 255),
        ("destination address", destination, 255),
        ("PGN", pgn, 0x1FFFF),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= high:
            raise CanEncodeError(f"J1939 {what} must be an int in 0..{high}, got {value!r}")
    pf = (pgn >> 8) & 0xFF
    if pf < _PDU2_THRESHOLD:
        if pgn & 0xFF:
            raise CanEncodeError(f"PDU1 PGN 0x{pgn:X} must have a zero PS byte")
        ps = destination
    else:
        if destination != GLOBAL_ADDRESS:
            raise CanEncodeError(f"PDU2 PGN 0x{pgn:X} is broadcast only")
        ps = pgn & 0xFF
    return (priority << 26) | ((pgn >> 16) << 24) | (pf << 16) | (ps << 8) | source


def decode_id(arbitration_id: int) -> Identifier | None:
    """Split a 29-bit identifier; None when it is not one (or has the extended data page set)."""
    if not 0 <= arbitration_id <= _ID_MASK or arbitration_id & (1 << 25):
        return None
    priority = (arbitration_id >> 26) & 0x7
    dp = (arbitration_id >> 24) & 0x1
    pf = (arbitration_id >> 16) & 0xFF
    ps = (arbitration_id >> 8) & 0xFF
    source = arbitration_id & 0xFF
    if pf < _PDU2_THRESHOLD:
        return Identifier(priority, (dp << 16) | (pf << 8), source, ps)
    return Identifier(priority, (dp << 16) | (pf << 8) | ps, source, GLOBAL_ADDRESS)


def make_frame(priority: int, pgn: int, source: int, destination: int, data: bytes) -> can.Message:
    """A 29-bit data frame (raises :class:`CanEncodeError` for an identifier out of range)."""
    # python-can is imported with the first frame, not with this module: the configuration
    # (which holds IsobusSettings) loads without paying for it.
    import can

    return can.Message(
        arbitration_id=encode_id(priority, pgn, source, destination),
        is_extended_id=True,
        data=data,
        dlc=len(data),
    )


# --------------------------------------------------------------------------------------------
# NAME
# --------------------------------------------------------------------------------------------

# (field, low bit, width)
_NAME_FIELDS: Final = (
    ("identity_number", 0, 21),
    ("manufacturer_code", 21, 11),
    ("ecu_instance", 32, 3),
    ("function_instance", 35, 5),
    ("function", 40, 8),
    ("device_class", 49, 7),
    ("device_class_instance", 56, 4),
    ("industry_group", 60, 3),
)


@dataclass(frozen=True, slots=True)
class Name:
    """An ISO 11783-5 NAME. Field ranges are checked; errors name ``isobus.<field>``."""

    identity_number: int = 0
    manufacturer_code: int = 0
    ecu_instance: int = 0
    function_instance: int = 0
    function: int = 0
    device_class: int = 0
    device_class_instance: int = 0
    industry_group: int = 2
    self_configurable: bool = True

    def __post_init__(self) -> None:
        for key, _, width in _NAME_FIELDS:
            value = getattr(self, key)
            high = (1 << width) - 1
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= high:
                raise ConfigError(
                    f"isobus.{key}", f"must be an integer in 0..{high}, got {value!r}"
                )
        if not isinstance(self.self_configurable, bool):
            raise ConfigError(
                "isobus.self_configurable", f"must be true or false, got {self.self_configurable!r}"
            )

    @property
    def value(self) -> int:
        """The 64-bit NAME (bit 48, reserved, is 0)."""
        raw = int(self.self_configurable) << 63
        for key, low, _ in _NAME_FIELDS:
            raw |= getattr(self, key) << low
        return raw

    def to_bytes(self) -> bytes:
        return self.value.to_bytes(8, "little")

    @classmethod
    def from_value(cls, value: int) -> Name:
        """Decode a 64-bit NAME (the reserved bit is ignored)."""
        if not 0 <= value < 1 << 64:
            raise ValueError(f"a NAME is 64 bits, got {value!r}")
        fields = {key: (value >> low) & ((1 << width) - 1) for key, low, width in _NAME_FIELDS}
        return cls(**fields, self_configurable=bool(value >> 63))

    @classmethod
    def from_bytes(cls, data: bytes | bytearray) -> Name:
        if len(data) != 8:
            raise ValueError(f"a NAME is 8 bytes, got {len(data)}")
        return cls.from_value(int.from_bytes(data, "little"))


def arbitration_range(industry_group: int) -> range:
    """Addresses a self-configurable CF may take (AgIsoStack's table; ISO 11783-5 / J1939)."""
    end = {0: 247, 1: 158, 2: 235, 3: 207, 4: 207, 5: 207}.get(industry_group, 128)
    return range(FIRST_DYNAMIC_ADDRESS, end + 1)


def address_claimed_frame(name: Name, address: int) -> can.Message:
    """Address Claimed from ``address`` (254 = Cannot Claim) to global, NAME as payload."""
    return make_frame(
        PRIORITY_DEFAULT, PGN_ADDRESS_CLAIMED, address, GLOBAL_ADDRESS, name.to_bytes()
    )


def request_frame(pgn: int, source: int, destination: int = GLOBAL_ADDRESS) -> can.Message:
    """A Request (PGN 0xEA00) for ``pgn``: 3 bytes, little-endian."""
    return make_frame(PRIORITY_DEFAULT, PGN_REQUEST, source, destination, pgn.to_bytes(3, "little"))


# --------------------------------------------------------------------------------------------
# Untrusted input: what a frame was rejected for
# --------------------------------------------------------------------------------------------


class IsobusReject(StrEnum):
    """Why a received frame was not used (counted, never raised)."""

    BAD_TIMESTAMP = "bad_timestamp"
    NOT_DATA_FRAME = "not_data_frame"  # error, remote or CAN FD frame
    STANDARD_ID = "standard_id"  # 11-bit: not ISOBUS
    EXTENDED_DATA_PAGE = "extended_data_page"
    DLC_MISMATCH = "dlc_mismatch"  # DLC disagrees with the data length
    WRONG_DLC = "wrong_dlc"
    BAD_SOURCE = "bad_source"  # from 254/255 where a real address is needed
    NOT_FOR_US = "not_for_us"  # PDU1 to another destination
    UNKNOWN_PGN = "unknown_pgn"
    NO_PARTNER = "no_partner"  # no steering controller bound (none or several claimed)
    NOT_PARTNER = "not_partner"  # from an address other than the bound controller's
    NOT_CLAIMED = "not_claimed"  # from an address nobody claimed
    NO_VALUE = "no_value"  # error / not-available indicator where a number is needed
    ADDRESS_VIOLATION = "address_violation"  # another CF sent from our address
    DUPLICATE_NAME = "duplicate_name"  # a claim with our own NAME from elsewhere
    COMMANDED_ADDRESS = "commanded_address"  # not supported


def check_frame(msg: can.Message, at: float) -> tuple[Identifier | None, IsobusReject | None]:
    """The checks every ISOBUS frame passes first: its identifier, or why it is unusable."""
    if not math.isfinite(at):
        return None, IsobusReject.BAD_TIMESTAMP
    if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
        return None, IsobusReject.NOT_DATA_FRAME
    if not msg.is_extended_id:
        return None, IsobusReject.STANDARD_ID
    if msg.dlc != len(msg.data):
        return None, IsobusReject.DLC_MISMATCH
    ident = decode_id(msg.arbitration_id)
    if ident is None:
        return None, IsobusReject.EXTENDED_DATA_PAGE
    return ident, None


# --------------------------------------------------------------------------------------------
# Address claim
# --------------------------------------------------------------------------------------------


class ClaimState(StrEnum):
    IDLE = "idle"  # not started
    LISTENING = "listening"  # request sent, learning who holds which address
    CLAIMING = "claiming"  # claim sent, 250 ms before normal traffic
    CLAIMED = "claimed"
    CANNOT_CLAIM = "cannot_claim"


class AddressClaimer:
    """ISO 11783-5 address claim for one internal CF (sans-IO; times are monotonic s).

    Feed every received ISOBUS frame to :meth:`on_frame`; call :meth:`poll` often (every
    control tick) and send what it returns. :attr:`address` is the address to send from, None
    until CLAIMED; guidance must not be sent while it is None.
    """

    __slots__ = (
        "_address",
        "_claim_until",
        "_outbox",
        "_random_delay",
        "_state",
        "_table",
        "contention_time",
        "counters",
        "name",
        "preferred",
        "transitions",
    )

    def __init__(
        self, name: Name, preferred: int, *, contention_time: float = CONTENTION_TIME
    ) -> None:
        if (
            isinstance(preferred, bool)
            or not isinstance(preferred, int)
            or not 0 <= preferred <= 253
        ):
            raise ConfigError("isobus.preferred_address", f"must be 0..253, got {preferred!r}")
        if not (math.isfinite(contention_time) and 0.0 < contention_time <= 5.0):
            raise ConfigError("contention_time", f"must be in (0, 5] s, got {contention_time!r}")
        self.name = name
        self.preferred = preferred
        self.contention_time = float(contention_time)
        self._state = ClaimState.IDLE
        self._address: int | None = None  # announced (CLAIMING) or held (CLAIMED)
        self._claim_until = 0.0
        self._table: dict[int, int] = {}  # address -> NAME value, from claims heard
        self._outbox: list[tuple[float, can.Message]] = []  # (not before, frame)
        # ISO 11783-5's pseudo-random 0..153 ms, derived from the NAME: reproducible, and two
        # CFs with different NAMEs rarely collide.
        self._random_delay = (
            ((name.value * 0x9E3779B97F4A7C15 >> 56) & 0xFF) / 255.0 * MAX_CANNOT_CLAIM_DELAY
        )
        self.counters: Counter[str] = Counter()
        self.transitions: list[tuple[float, ClaimState, ClaimState]] = []

    # -- state ----------------------------------------------------------------------------------

    @property
    def state(self) -> ClaimState:
        return self._state

    @property
    def address(self) -> int | None:
        """Our source address for normal traffic: only once CLAIMED."""
        return self._address if self._state is ClaimState.CLAIMED else None

    @property
    def announced(self) -> int | None:
        """The address claimed or being claimed (CLAIMING or CLAIMED)."""
        if self._state in (ClaimState.CLAIMING, ClaimState.CLAIMED):
            return self._address
        return None

    @property
    def table(self) -> Mapping[int, int]:
        """Address -> NAME value of every other CF heard claiming (a read-only view)."""
        return MappingProxyType(self._table)

    def holder(self, address: int) -> Name | None:
        value = self._table.get(address)
        return None if value is None else Name.from_value(value)

    def _set(self, state: ClaimState, now: float) -> None:
        if state is not self._state:
            self.transitions.append((now, self._state, state))
            del self.transitions[:-32]
            self._state = state

    def _queue(self, frame: can.Message, not_before: float) -> None:
        self._outbox.append((not_before, frame))
        del self._outbox[:-16]  # bounded: a request flood cannot grow it

    # -- driving it ---------------------------------------------------------------------------

    def start(self, now: float) -> None:
        """Begin (or restart) the claim: request everyone's claims, then listen."""
        self._table.clear()
        self._address = None
        self._queue(request_frame(PGN_ADDRESS_CLAIMED, NULL_ADDRESS), now)
        self._claim_until = now + self.contention_time
        self._set(ClaimState.LISTENING, now)

    def poll(self, now: float) -> list[can.Message]:
        """Advance the timers; the frames to send now, in order."""
        if self._state is ClaimState.LISTENING and now >= self._claim_until:
            self._choose(now)
        elif self._state is ClaimState.CLAIMING and now >= self._claim_until:
            self._set(ClaimState.CLAIMED, now)
        due = [frame for at, frame in self._outbox if at <= now]
        self._outbox = [(at, frame) for at, frame in self._outbox if at > now]
        return due

    def _free(self, address: int) -> bool:
        return address not in self._table

    def _choose(self, now: float, exclude: int | None = None) -> None:
        """Pick an address: the preferred one if we may, else a free dynamic one, else none."""
        ours = self.name.value
        holder = self._table.get(self.preferred)
        if self.preferred != exclude and (holder is None or ours < holder):
            self._claim(self.preferred, now)
            return
        if self.name.self_configurable:
            for address in arbitration_range(self.name.industry_group):
                if address not in (exclude, self.preferred) and self._free(address):
                    self._claim(address, now)
                    return
        self._address = None
        self.counters["cannot_claim"] += 1
        self._queue(address_claimed_frame(self.name, NULL_ADDRESS), now)
        self._set(ClaimState.CANNOT_CLAIM, now)

    def _claim(self, address: int, now: float) -> None:
        self._address = address
        self._table.pop(address, None)
        self._queue(address_claimed_frame(self.name, address), now)
        self._claim_until = now + self.contention_time
        self.counters["claims_sent"] += 1
        self._set(ClaimState.CLAIMING, now)

    def on_frame(self, msg: can.Message, at: float) -> IsobusReject | None:
        """Handle one received frame for address management.

        Returns a reason when the frame concerns address management and is malformed or
        hostile; None otherwise (including frames that are not about addresses at all).
        """
        ident, reason = check_frame(msg, at)
        if ident is None:
            return reason
        data = bytes(msg.data)
        if ident.pgn == PGN_ADDRESS_CLAIMED:
            return self._on_claim(ident, data, at)
        if ident.pgn == PGN_REQUEST:
            return self._on_request(ident, data, at)
        if ident.pgn == PGN_COMMANDED_ADDRESS:
            self.counters["commanded_address_ignored"] += 1
            return IsobusReject.COMMANDED_ADDRESS
        mine = self.announced
        if mine is not None and ident.source == mine:
            # Someone else transmits with our address: re-assert it (do not move).
            self.counters["address_violations"] += 1
            self._queue(address_claimed_frame(self.name, mine), at)
            return IsobusReject.ADDRESS_VIOLATION
        return None

    def _on_claim(self, ident: Identifier, data: bytes, at: float) -> IsobusReject | None:
        if len(data) != 8:
            return IsobusReject.WRONG_DLC
        if ident.source == GLOBAL_ADDRESS:
            return IsobusReject.BAD_SOURCE
        if ident.destination != GLOBAL_ADDRESS:
            return IsobusReject.NOT_FOR_US
        theirs = int.from_bytes(data, "little")
        ours = self.name.value
        if theirs == ours:
            self.counters["duplicate_name"] += 1
            return IsobusReject.DUPLICATE_NAME
        # The NAME moves (or gives up): forget where it was.
        for address in [a for a, v in self._table.items() if v == theirs]:
            del self._table[address]
        if ident.source == NULL_ADDRESS:
            return None  # Cannot Claim from someone else
        mine = self.announced
        if mine is None or ident.source != mine:
            self._table[ident.source] = theirs
            return None
        # Contention for our address.
        self.counters["contentions"] += 1
        if ours < theirs:
            self.counters["contentions_won"] += 1
            self._queue(address_claimed_frame(self.name, mine), at)
            return None
        self.counters["contentions_lost"] += 1
        self._table[mine] = theirs
        self._address = None
        self._choose(at, exclude=mine)
        return None

    def _on_request(self, ident: Identifier, data: bytes, at: float) -> IsobusReject | None:
        if not 3 <= len(data) <= 8:
            return IsobusReject.WRONG_DLC
        if int.from_bytes(data[:3], "little") != PGN_ADDRESS_CLAIMED:
            return None  # a request for something else: not ours to answer
        mine = self.announced
        if ident.destination != GLOBAL_ADDRESS and (mine is None or ident.destination != mine):
            return None
        if mine is not None:
            self.counters["requests_answered"] += 1
            self._queue(address_claimed_frame(self.name, mine), at)
        elif self._state is ClaimState.CANNOT_CLAIM:
            self.counters["requests_answered"] += 1
            self._queue(address_claimed_frame(self.name, NULL_ADDRESS), at + self._random_delay)
        return None


# --------------------------------------------------------------------------------------------
# Guidance messages
# --------------------------------------------------------------------------------------------


class CommandStatus(IntEnum):
    """GSC curvature command status (SPN 5282)."""

    NOT_INTENDED_TO_STEER = 0
    INTENDED_TO_STEER = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class Lockout(IntEnum):
    """GMS mechanical system lockout (SPN 5243)."""

    NOT_ACTIVE = 0
    ACTIVE = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class SlotState(IntEnum):
    """A generic J1939 2-bit state (readiness SPN 5242, input position SPN 5241, switch)."""

    OFF = 0
    ON = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class ResetRequest(IntEnum):
    """GMS request reset command status (SPN 5240): the steering controller asks the
    guidance system to go back to "not intended to steer" (e.g. after an operator override)."""

    NOT_REQUIRED = 0
    REQUIRED = 1
    ERROR = 2
    NOT_AVAILABLE = 3


class LimitStatus(IntEnum):
    """GMS guidance limit status (SPN 5726)."""

    NOT_LIMITED = 0
    OPERATOR_LIMITED = 1  # operator limited/controlled: the request cannot be implemented
    LIMITED_HIGH = 2
    LIMITED_LOW = 3
    RESERVED_4 = 4
    RESERVED_5 = 5
    NON_RECOVERABLE_FAULT = 6
    NOT_AVAILABLE = 7


class ExitReason(IntEnum):
    """GMS guidance system command exit reason code (SPN 5725), the values we use."""

    ALL_CLEAR = 0
    OPERATOR_OVERRIDE = 3
    REMOTE_COMMAND_TIMEOUT = 5
    FUNCTION_FAULT = 9
    NOT_AVAILABLE = 63


def curvature_from_angle(angle: float, wheelbase: float) -> float:
    """Bicycle model: kappa = tan(delta) / L (1/m, > 0 turning left; conventions.md)."""
    return math.tan(angle) / wheelbase


def angle_from_curvature(curvature: float, wheelbase: float) -> float:
    """Bicycle model: delta = atan(L kappa) (rad, > 0 steers left)."""
    return math.atan(wheelbase * curvature)


def _encode_curvature(curvature: float, what: str) -> int:
    """1/m (> 0 left) -> the raw ISO field (km^-1, > 0 right); refuses what does not fit."""
    if isinstance(curvature, bool) or not isinstance(curvature, int | float):
        raise CanEncodeError(f"{what} must be a number, got {curvature!r}")
    if not math.isfinite(curvature):
        raise CanEncodeError(f"{what} must be finite, got {curvature!r}")
    raw = round((-curvature * 1000.0 - CURVATURE_OFFSET) / CURVATURE_RESOLUTION)
    if not 0 <= raw <= RAW_MAX_VALID_16:
        raise CanEncodeError(
            f"{what} {curvature:g} 1/m is outside the ISO 11783-7 range "
            f"[{MIN_CURVATURE:g}, {MAX_CURVATURE:g}] 1/m"
        )
    return raw


def _decode_curvature(raw: int) -> float | None:
    if raw > RAW_MAX_VALID_16:
        return None
    return -(raw * CURVATURE_RESOLUTION + CURVATURE_OFFSET) / 1000.0


@dataclass(frozen=True, slots=True)
class GuidanceCommand:
    """A decoded GSC. ``curvature`` in 1/m, > 0 left (None: error / not available)."""

    curvature: float | None
    status: CommandStatus


def encode_gsc(curvature: float, status: CommandStatus) -> bytes:
    """GSC payload (8 bytes) for ``curvature`` (1/m, > 0 left) and ``status``."""
    raw = _encode_curvature(curvature, "commanded curvature")
    return bytes(
        (raw & 0xFF, raw >> 8, 0xFC | int(CommandStatus(status)), 0xFF, 0xFF, 0xFF, 0xFF, 0xFF)
    )


def decode_gsc(data: bytes | bytearray) -> GuidanceCommand | None:
    """A GSC payload; None unless it is 8 bytes."""
    if len(data) != 8:
        return None
    raw = data[0] | data[1] << 8
    return GuidanceCommand(_decode_curvature(raw), CommandStatus(data[2] & 0x03))


@dataclass(frozen=True, slots=True)
class MachineStatus:
    """A decoded GMS. ``curvature``: the estimated course curvature, 1/m, > 0 left (None:
    error / not available)."""

    curvature: float | None
    lockout: Lockout = Lockout.NOT_ACTIVE
    readiness: SlotState = SlotState.ON
    input_position: SlotState = SlotState.NOT_AVAILABLE
    reset_request: ResetRequest = ResetRequest.NOT_REQUIRED
    limit: LimitStatus = LimitStatus.NOT_LIMITED
    exit_reason: int = int(ExitReason.ALL_CLEAR)
    remote_engage: SlotState = SlotState.NOT_AVAILABLE

    @property
    def ready(self) -> bool:
        """The controller says it can steer: readiness on and no lockout engaged (a machine
        without a lockout switch reports it not available)."""
        return self.readiness is SlotState.ON and self.lockout in (
            Lockout.NOT_ACTIVE,
            Lockout.NOT_AVAILABLE,
        )

    @property
    def override(self) -> bool:
        """The operator has the wheel: a reset is requested or the operator limits guidance."""
        return (
            self.reset_request is ResetRequest.REQUIRED
            or self.limit is LimitStatus.OPERATOR_LIMITED
            or self.exit_reason == ExitReason.OPERATOR_OVERRIDE
        )

    @property
    def fault(self) -> bool:
        """The controller reports an error in any state field or a non-recoverable fault."""
        return (
            self.limit is LimitStatus.NON_RECOVERABLE_FAULT
            or self.lockout is Lockout.ERROR
            or self.readiness is SlotState.ERROR
            or self.reset_request is ResetRequest.ERROR
        )


def encode_gms(status: MachineStatus) -> bytes:
    """GMS payload (8 bytes); the curvature must be a number (the simulator always has one)."""
    if status.curvature is None:
        raw = 0xFFFF
    else:
        raw = _encode_curvature(status.curvature, "estimated curvature")
    if not 0 <= status.exit_reason <= 0x3F:
        raise CanEncodeError(f"exit reason code must be 0..63, got {status.exit_reason!r}")
    return bytes(
        (
            raw & 0xFF,
            raw >> 8,
            int(status.lockout)
            | int(status.readiness) << 2
            | int(status.input_position) << 4
            | int(status.reset_request) << 6,
            0x1F | int(status.limit) << 5,
            status.exit_reason | int(status.remote_engage) << 6,
            0xFF,
            0xFF,
            0xFF,
        )
    )


def decode_gms(data: bytes | bytearray) -> MachineStatus | None:
    """A GMS payload; None unless it is 8 bytes."""
    if len(data) != 8:
        return None
    raw = data[0] | data[1] << 8
    b2 = data[2]
    return MachineStatus(
        curvature=_decode_curvature(raw),
        lockout=Lockout(b2 & 0x03),
        readiness=SlotState((b2 >> 2) & 0x03),
        input_position=SlotState((b2 >> 4) & 0x03),
        reset_request=ResetRequest((b2 >> 6) & 0x03),
        limit=LimitStatus(data[3] >> 5),
        exit_reason=data[4] & 0x3F,
        remote_engage=SlotState(data[4] >> 6),
    )


@dataclass(frozen=True, slots=True)
class WheelSpeed:
    """A decoded WBSD: ``speed`` in m/s, signed by the direction (> 0 forward)."""

    speed: float | None


def encode_wbsd(speed: float) -> bytes:
    """WBSD payload: |speed| at 0.001 m/s, direction forward/reverse, distance not available."""
    if isinstance(speed, bool) or not isinstance(speed, int | float) or not math.isfinite(speed):
        raise CanEncodeError(f"speed must be a finite number, got {speed!r}")
    raw = round(abs(speed) / SPEED_RESOLUTION)
    if raw > RAW_MAX_VALID_16:
        raise CanEncodeError(f"speed {speed:g} m/s exceeds {RAW_MAX_VALID_16 * SPEED_RESOLUTION:g}")
    direction = 1 if speed >= 0.0 else 0
    return bytes((raw & 0xFF, raw >> 8, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFC | direction))


def decode_wbsd(data: bytes | bytearray) -> WheelSpeed | None:
    """A WBSD payload; None unless 8 bytes. Speed None when not a number or direction unknown
    (except at 0 m/s, which needs no direction)."""
    if len(data) != 8:
        return None
    raw = data[0] | data[1] << 8
    if raw > RAW_MAX_VALID_16:
        return WheelSpeed(None)
    magnitude = raw * SPEED_RESOLUTION
    direction = data[7] & 0x03
    if direction == 1:
        return WheelSpeed(magnitude)
    if direction == 0:
        return WheelSpeed(-magnitude)
    return WheelSpeed(0.0 if raw == 0 else None)


# --------------------------------------------------------------------------------------------
# Periodic messages (both sides)

_TICK_SLACK: Final = 1e-3  # s: a deadline this close counts as reached (tick jitter)


def is_due(deadline: float | None, now: float) -> bool:
    """A periodic message is due: none sent yet (None) or its deadline reached (within 1 ms)."""
    return deadline is None or now >= deadline - _TICK_SLACK


def next_deadline(deadline: float | None, now: float, period: float) -> float:
    """The deadline after a send at ``now``: whole periods on from the last one (the cadence
    is kept, missed slots are skipped), or ``now + period`` when ``deadline`` is None."""
    if deadline is None:
        return now + period
    while deadline <= now + _TICK_SLACK:
        deadline += period
    return deadline


# --------------------------------------------------------------------------------------------
# The guidance system's side (the daemon)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class IsobusSettings:
    """``[isobus]``: our NAME and preferred address, and whom we steer."""

    name: Name = field(default_factory=lambda: Name(function=23, industry_group=2))
    preferred_address: int = 0x80
    steering_function: int = 16  # NAME function of the steering controller (steering control)
    status_timeout: float = GUIDANCE_TIMEOUT

    def __post_init__(self) -> None:
        p = self.preferred_address
        if isinstance(p, bool) or not isinstance(p, int) or not 0 <= p <= 253:
            raise ConfigError(
                "isobus.preferred_address", f"must be an integer in 0..253, got {p!r}"
            )
        f = self.steering_function
        if isinstance(f, bool) or not isinstance(f, int) or not 0 <= f <= 255:
            raise ConfigError(
                "isobus.steering_function", f"must be an integer in 0..255, got {f!r}"
            )
        t = self.status_timeout
        if not (isinstance(t, int | float) and math.isfinite(t) and GUIDANCE_PERIOD < t <= 2.0):
            raise ConfigError(
                "isobus.status_timeout",
                f"must be above the {GUIDANCE_PERIOD:g} s status period and at most 2 s, got {t!r}",
            )


@dataclass(frozen=True, slots=True)
class ReceivedStatus:
    """A GMS accepted from the bound steering controller, with its receive time."""

    status: MachineStatus
    received_at: float


@dataclass(frozen=True, slots=True)
class ReceivedSpeed:
    """A WBSD accepted from the bound steering controller's address, with its receive time."""

    speed: float
    received_at: float


IsobusReading = ReceivedStatus | ReceivedSpeed


class GuidanceClient:
    """The guidance system's ISOBUS node (sans-IO): claim, GSC out, GMS and WBSD in.

    :meth:`on_frame` takes every received frame and returns the reading it produced, if any
    (reasons for rejections are counted in :attr:`rejected`). :meth:`frames` is called on
    every control tick with the angle the supervisor allows (``enabled`` False whenever it is
    not commanding) and returns what to send now: address-claim traffic, and a GSC when one is
    due (every 100 ms on a fixed grid, and at once when "intended to steer" is withdrawn).
    "Intended to steer" needs a steering controller, our claimed address, and a tick with
    ``enabled`` False since either last changed (so a re-claimed address or a controller that
    moved never gets a command it did not see start from "not intended").
    """

    __slots__ = (
        "_armed",
        "_intended",
        "_last_gms",
        "_next_gsc",
        "_speed_source",
        "_steering",
        "claimer",
        "rejected",
        "sent",
        "settings",
        "wheelbase",
    )

    def __init__(self, settings: IsobusSettings, wheelbase: float) -> None:
        if not (math.isfinite(wheelbase) and wheelbase > 0.0):
            raise ConfigError("vehicle.wheelbase", f"must be > 0 m, got {wheelbase!r}")
        self.settings = settings
        self.wheelbase = float(wheelbase)
        self.claimer = AddressClaimer(settings.name, settings.preferred_address)
        self._speed_source: tuple[int, float] | None = None  # (address, last accepted at)
        self._intended = False
        self._armed = False  # a "not intended" was sent since the address or partner changed
        self._steering: int | None = None  # the partner the arming was for
        self._next_gsc: float | None = None
        self._last_gms: ReceivedStatus | None = None
        self.rejected: Counter[IsobusReject] = Counter()
        self.sent: Counter[str] = Counter()

    # -- who steers ----------------------------------------------------------------------------

    @property
    def partner(self) -> int | None:
        """The steering controller's address: the one CF whose claimed NAME has the configured
        function code (None when there is none, or more than one)."""
        found = [
            address
            for address, value in self.claimer.table.items()
            if (value >> 40) & 0xFF == self.settings.steering_function
        ]
        return found[0] if len(found) == 1 else None

    @property
    def address(self) -> int | None:
        return self.claimer.address

    @property
    def last_status(self) -> ReceivedStatus | None:
        return self._last_gms

    @staticmethod
    def receive_filters() -> list[CanFilter]:
        """Kernel filters: the PGNs this node reads (29-bit; PS is masked for PDU1 PGNs)."""
        pdu1 = 0x03FF0000  # DP + PF
        pdu2 = 0x03FFFF00  # DP + PF + PS
        return [
            {"can_id": PGN_ADDRESS_CLAIMED << 8, "can_mask": pdu1, "extended": True},
            {"can_id": PGN_REQUEST << 8, "can_mask": pdu1, "extended": True},
            {"can_id": PGN_GUIDANCE_MACHINE_STATUS << 8, "can_mask": pdu1, "extended": True},
            {"can_id": PGN_WHEEL_BASED_SPEED << 8, "can_mask": pdu2, "extended": True},
            {"can_id": PGN_COMMANDED_ADDRESS << 8, "can_mask": pdu2, "extended": True},
        ]

    # -- receiving -----------------------------------------------------------------------------

    def _reject(self, reason: IsobusReject) -> None:
        self.rejected[reason] += 1

    def on_frame(self, msg: can.Message, at: float) -> IsobusReading | None:
        """One received frame; never raises. Returns an accepted reading or None."""
        if self.claimer.state is ClaimState.IDLE:
            self.claimer.start(at if math.isfinite(at) else 0.0)
        ident, reason = check_frame(msg, at)
        if ident is None:
            self._reject(reason or IsobusReject.NOT_DATA_FRAME)
            return None
        claim_reason = self.claimer.on_frame(msg, at)
        if claim_reason is not None:
            self._reject(claim_reason)
            return None
        if ident.pgn in (PGN_ADDRESS_CLAIMED, PGN_REQUEST):
            return None
        if ident.pgn == PGN_GUIDANCE_MACHINE_STATUS:
            return self._on_gms(ident, bytes(msg.data), at)
        if ident.pgn == PGN_WHEEL_BASED_SPEED:
            return self._on_speed(ident, bytes(msg.data), at)
        self._reject(IsobusReject.UNKNOWN_PGN)
        return None

    def _from_partner(self, ident: Identifier, length: int) -> IsobusReject | None:
        if length != 8:
            return IsobusReject.WRONG_DLC
        if ident.source >= NULL_ADDRESS:
            return IsobusReject.BAD_SOURCE
        if ident.pdu1 and ident.destination not in (GLOBAL_ADDRESS, self.claimer.announced):
            return IsobusReject.NOT_FOR_US
        partner = self.partner
        if partner is None:
            return IsobusReject.NO_PARTNER
        if ident.source != partner:
            return (
                IsobusReject.NOT_CLAIMED
                if ident.source not in self.claimer.table
                else IsobusReject.NOT_PARTNER
            )
        return None

    def _on_gms(self, ident: Identifier, data: bytes, at: float) -> ReceivedStatus | None:
        reason = self._from_partner(ident, len(data))
        status = decode_gms(data) if reason is None else None
        if status is None:
            self._reject(reason or IsobusReject.WRONG_DLC)
            return None
        received = ReceivedStatus(status, at)
        self._last_gms = received
        if status.curvature is None:
            self._reject(IsobusReject.NO_VALUE)  # fresh, but no steering measurement
        return received

    def _speed_source_ok(self, ident: Identifier, length: int, at: float) -> IsobusReject | None:
        """WBSD comes from the tractor ECU, not necessarily the steering controller: accept it
        from any CF that claimed its address, but from one at a time (the first heard, until
        it is silent for the status timeout)."""
        if length != 8:
            return IsobusReject.WRONG_DLC
        if ident.source >= NULL_ADDRESS:
            return IsobusReject.BAD_SOURCE
        if ident.source not in self.claimer.table:
            return IsobusReject.NOT_CLAIMED
        latched = self._speed_source
        if (
            latched is not None
            and latched[0] != ident.source
            and 0.0 <= at - latched[1] <= self.settings.status_timeout
        ):
            return IsobusReject.NOT_PARTNER
        self._speed_source = (ident.source, at)
        return None

    def _on_speed(self, ident: Identifier, data: bytes, at: float) -> ReceivedSpeed | None:
        reason = self._speed_source_ok(ident, len(data), at)
        decoded = decode_wbsd(data) if reason is None else None
        if decoded is None:
            self._reject(reason or IsobusReject.WRONG_DLC)
            return None
        if decoded.speed is None:
            self._reject(IsobusReject.NO_VALUE)
            return None
        return ReceivedSpeed(decoded.speed, at)

    # -- the steering measurement -------------------------------------------------------------

    def measured_angle(self, now: float) -> float | None:
        """The front-wheel angle from the latest GMS curvature, None when stale or absent."""
        last = self._last_gms
        if last is None or last.status.curvature is None:
            return None
        if not 0.0 <= now - last.received_at <= self.settings.status_timeout:
            return None
        return angle_from_curvature(last.status.curvature, self.wheelbase)

    # -- sending -------------------------------------------------------------------------------

    def frames(self, now: float, angle: float, enabled: bool) -> list[can.Message]:
        """What to send at this tick. ``angle`` is the set-point (rad, > 0 left); ``enabled``
        whether the supervisor commands it. Never raises: an angle whose curvature cannot be
        encoded (not finite) gives "not intended to steer" at zero curvature, counted in
        ``sent["encode_errors"]``."""
        if self.claimer.state is ClaimState.IDLE:
            self.claimer.start(now)
        out = self.claimer.poll(now)
        source = self.claimer.address
        if source is None:
            # Our address is gone (contention lost, or still claiming): no command at all, and
            # none "intended" again before one "not intended" from the new address.
            self._intended = False
            self._next_gsc = None
            self._armed = False
            return out
        partner = self.partner
        if partner != self._steering:
            # The controller changed address (or appeared/vanished): re-arm first.
            self._steering = partner
            self._armed = False
        if not enabled:
            self._armed = True
        intended = enabled and partner is not None and self._armed
        withdrawn = self._intended and not intended
        if not (withdrawn or is_due(self._next_gsc, now)):
            return out
        status = (
            CommandStatus.INTENDED_TO_STEER if intended else CommandStatus.NOT_INTENDED_TO_STEER
        )
        try:
            data = encode_gsc(curvature_from_angle(angle, self.wheelbase), status)
        except (CanEncodeError, TypeError, ValueError, OverflowError):
            # Never clip into an intended command: withdraw the intent, at zero curvature.
            self.sent["encode_errors"] += 1
            intended = False
            withdrawn = self._intended
            status = CommandStatus.NOT_INTENDED_TO_STEER
            data = encode_gsc(0.0, status)
        destination = partner if partner is not None else GLOBAL_ADDRESS
        out.append(
            make_frame(PRIORITY_GUIDANCE, PGN_GUIDANCE_SYSTEM_COMMAND, source, destination, data)
        )
        self.sent["gsc_intended" if intended else "gsc_not_intended"] += 1
        self._intended = intended
        # A withdrawn intent restarts the cadence from now.
        self._next_gsc = next_deadline(None if withdrawn else self._next_gsc, now, GUIDANCE_PERIOD)
        return out
