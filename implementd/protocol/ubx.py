"""u-blox UBX input: a sans-IO framer and decoder for NAV-PVT, NAV-HPPOSLLH and NAV-RELPOSNED.

Theory of operation
-------------------
Like :class:`implementd.protocol.nmea.NmeaReceiver`, everything here is a state machine fed
bytes with their monotonic time of receipt (float seconds; no clock is read, nothing does I/O)
and nothing raises into the caller for any byte input: every frame that does not decode is
counted under a :class:`UbxRejectReason` and dropped. Field layouts: u-blox ZED-F9P Interface
Description (UBX-18010854), sections UBX-NAV-PVT, UBX-NAV-HPPOSLLH and UBX-NAV-RELPOSNED;
pyubx2 1.4.0 decodes the same bytes in the tests (it is not a runtime dependency: this module
needs three fixed layouts and strict checks that a generic parser does not make).

Framing (:class:`UbxFramer`)
    A frame is ``B5 62 class id len_lo len_hi payload[len] ck_a ck_b``. The checksum is the
    8-bit Fletcher sum over class, id, length and payload (:func:`ubx_checksum`) and is
    required. A declared length above ``max_payload`` is ``TOO_LONG`` as soon as the header is
    in, so memory never exceeds one bounded frame. When a candidate fails (bad checksum, too
    long, or cut off by the end of the stream), its first byte is dropped and *the rest is
    scanned again*: a chance ``B5 62`` inside RTCM or noise, whose bogus length would swallow
    the NMEA sentences and UBX frames behind it, loses nothing. The replayed bytes are at most
    one frame, so memory stays bounded (two frames); the work per failed candidate is at most
    one frame length. Bytes outside frames are handed on (to the NMEA framer in
    :mod:`implementd.protocol.gnss`), and every ``B5`` ends whatever NMEA line was in progress,
    as any other non-printable byte would.

Decoding (:class:`UbxDecoder`)
    * Units out are the NMEA module's: degrees at the interface (WGS-84 latitude/longitude),
      metres, m/s; yaw in radians CCW from east (conventions.md, "World frame").
    * NAV-PVT (92 bytes; the 84-byte u-blox 7 layout is accepted without ``headVeh``) gives a
      :class:`~implementd.protocol.nmea.GgaFix` (``source="NAV-PVT"``) and a
      :class:`~implementd.protocol.nmea.SpeedReading` (``gSpeed``, ``headMot``). Quality, in
      the order of the checks: fixType 0 or 5 (time only) or ``gnssFixOK`` clear is
      ``NO_FIX``; ``flags3.invalidLlh`` is ``INVALID_POSITION``; fixType 1 (dead reckoning
      only) is ESTIMATED; otherwise ``carrSoln`` 2 is RTK_FIXED, 1 RTK_FLOAT, ``diffSoln``
      DGPS, else GPS (what gpsd's driver_ubx.c reports as status RTK_FIX / RTK_FLT / DGPS).
      ``numSV`` 0 with a satellite fix is ``NO_SATELLITES``; a zero position is
      ``ZERO_POSITION``. The UTC time of day is given only when ``validTime`` is set.
      The speed's FAA mode letter follows the quality (R, F, D, A; E for dead reckoning);
      ``headMot`` is the course over ground and, as for VTG, is noise at walking speed.
    * NAV-HPPOSLLH (36 bytes) has the position to 0.1 mm but no fix type. It is used with the
      quality of the NAV-PVT of the same epoch (same ``iTOW``); without one it is
      ``NO_EPOCH``. Once an HPPOSLLH has been paired, NAV-PVT stops emitting positions (one
      position per epoch, the better one); a NAV-PVT epoch that ends without its HPPOSLLH
      turns this off again, so at most one epoch's position is lost when the receiver stops
      sending HPPOSLLH.
    * NAV-RELPOSNED version 1 (64 bytes, u-blox 9; version 0 of the M8P has no heading and is
      ``UNSUPPORTED``) gives a :class:`~implementd.protocol.nmea.HeadingReading`
      (``source="RELPOSNED"``) only when all of ``gnssFixOK``, ``relPosValid``,
      ``relPosHeadingValid`` and ``isMoving`` (moving-base mode: with a fixed base station the
      vector points at the base, kilometres away, and is no vehicle heading) are set
      (``INVALID_HEADING`` otherwise) and ``carrSoln`` is 2, fixed ambiguities
      (``HEADING_NOT_FIXED`` otherwise: a float 1 m baseline can be off by degrees).

Geometry of the baseline (RELPOSNED)
    The vector b runs from the moving base's antenna to the rover's, in NED at the base:
    (N, E, D) in cm + 0.1 mm. Its azimuth is ``relPosHeading`` (degrees clockwise from north)
    and its elevation ``eps = atan2(-D, hypot(N, E))`` (> 0: the rover antenna is higher).
    Mounted on the vehicle, b points at ``baseline_azimuth`` alpha in the vehicle frame
    (x forward, y left; alpha CCW from x: 0 = rover ahead of the base, +pi/2 = rover to the
    left, -pi/2 = to the right). With roll phi (right-handed about x: phi > 0 lowers the
    right side) and pitch theta (right-handed about y: theta > 0 lowers the nose), the up
    component of the unit baseline is

        sin(eps) = cos(theta) sin(phi) sin(alpha) - sin(theta) cos(alpha)        (B1)

    and the vehicle yaw is psi = psi_b - alpha, with psi_b the yaw of the baseline's
    horizontal projection, exact when phi = 0 or theta = 0 and within phi * theta (rad)
    otherwise (0.44 deg at 5 deg of roll and 5 deg of pitch). One baseline gives one tilt:
    within ``tilt_tolerance`` of a lateral mount (|sin alpha| >= cos(tolerance)),
    phi = asin(sin(eps) / sin(alpha)) with theta taken as 0, an error of at most
    theta * cot(alpha) from (B1); within the tolerance of a fore-aft mount,
    theta = -asin(sin(eps) / cos(alpha)) with phi taken as 0. Otherwise neither is reported.

Statistics keys (:attr:`UbxDecoder.stats`, prefixed ``ubx.`` by the combined receiver):
``accepted.<NAV-PVT|NAV-HPPOSLLH|NAV-RELPOSNED>``, ``rejected.<UbxRejectReason>``,
``ignored.<message name>`` (at most 64 names, then ``ignored.OTHER``), ``frames`` (checksum-
valid frames) and ``bytes_discarded`` (the ``B5`` of failed candidates and lone ``B5`` bytes).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from itertools import accumulate
from types import MappingProxyType
from typing import Final

from implementd.core.angles import heading_deg_to_yaw, wrap_angle
from implementd.errors import UbxFormatError
from implementd.protocol.nmea import (
    SPEED_MAX_MPS,
    FixQuality,
    GgaFix,
    HeadingReading,
    NmeaEvent,
    SpeedReading,
    count_ignored,
)

__all__ = [
    "DEFAULT_MAX_PAYLOAD",
    "SYNC",
    "UbxDecoder",
    "UbxFormatError",
    "UbxFrame",
    "UbxFramer",
    "UbxReceiver",
    "UbxRejectReason",
    "encode_frame",
    "message_name",
    "ubx_checksum",
]

SYNC: Final = b"\xb5\x62"
DEFAULT_MAX_PAYLOAD: Final = 4096
"""Longest payload framed: NAV-SIG with 120 signals is 1928 bytes, NAV-SAT with 100 is 1208."""
_MIN_MAX_PAYLOAD: Final = 92  # must hold a NAV-PVT
_MAX_MAX_PAYLOAD: Final = 65535

NAV: Final = 0x01
NAV_PVT: Final = 0x07
NAV_HPPOSLLH: Final = 0x14
NAV_RELPOSNED: Final = 0x3C

_NAMES: Final[Mapping[tuple[int, int], str]] = MappingProxyType(
    {
        (0x01, 0x01): "NAV-POSECEF",
        (0x01, 0x02): "NAV-POSLLH",
        (0x01, 0x03): "NAV-STATUS",
        (0x01, 0x04): "NAV-DOP",
        (0x01, 0x07): "NAV-PVT",
        (0x01, 0x11): "NAV-VELECEF",
        (0x01, 0x12): "NAV-VELNED",
        (0x01, 0x13): "NAV-HPPOSECEF",
        (0x01, 0x14): "NAV-HPPOSLLH",
        (0x01, 0x20): "NAV-TIMEGPS",
        (0x01, 0x21): "NAV-TIMEUTC",
        (0x01, 0x22): "NAV-CLOCK",
        (0x01, 0x26): "NAV-TIMELS",
        (0x01, 0x35): "NAV-SAT",
        (0x01, 0x36): "NAV-COV",
        (0x01, 0x3C): "NAV-RELPOSNED",
        (0x01, 0x43): "NAV-SIG",
        (0x01, 0x61): "NAV-EOE",
        (0x02, 0x13): "RXM-SFRBX",
        (0x02, 0x15): "RXM-RAWX",
        (0x02, 0x32): "RXM-RTCM",
        (0x05, 0x00): "ACK-NAK",
        (0x05, 0x01): "ACK-ACK",
        (0x06, 0x8A): "CFG-VALSET",
        (0x06, 0x8B): "CFG-VALGET",
        (0x0A, 0x04): "MON-VER",
        (0x0A, 0x09): "MON-HW",
        (0x0A, 0x38): "MON-RF",
        (0x10, 0x03): "ESF-RAW",
        (0x10, 0x14): "ESF-ALG",
        (0x10, 0x15): "ESF-INS",
        (0x10, 0x10): "ESF-STATUS",
    }
)

# Documented ranges (beyond them a field is OUT_OF_RANGE).
HEIGHT_RANGE_M: Final = (-2000.0, 100_000.0)  # the NMEA module's altitude range
BASELINE_MAX_M: Final = 100.0  # a vehicle's antennas are not 100 m apart
DEFAULT_TILT_TOLERANCE: Final = math.radians(10.0)


class UbxRejectReason(StrEnum):
    """Why a frame produced no event. Values equal names (they appear in JSON and stats)."""

    BAD_CHECKSUM = "BAD_CHECKSUM"  # Fletcher-8 mismatch
    TOO_LONG = "TOO_LONG"  # declared payload above max_payload
    TRUNCATED = "TRUNCATED"  # the stream ended (flush) inside a frame
    BAD_LENGTH = "BAD_LENGTH"  # wrong payload length for its class/id/version
    UNSUPPORTED = "UNSUPPORTED"  # a version this module does not decode (RELPOSNED v0)
    BAD_FIELD = "BAD_FIELD"  # a field outside its defined values (hour 25, HP part 120...)
    NO_FIX = "NO_FIX"  # fixType 0/5 or gnssFixOK clear
    INVALID_POSITION = "INVALID_POSITION"  # invalidLlh set
    NO_SATELLITES = "NO_SATELLITES"  # a satellite fix from 0 satellites
    ZERO_POSITION = "ZERO_POSITION"  # lat = lon = 0
    NO_EPOCH = "NO_EPOCH"  # HPPOSLLH without the NAV-PVT of its epoch
    INVALID_HEADING = "INVALID_HEADING"  # RELPOSNED validity flags or not moving-base
    HEADING_NOT_FIXED = "HEADING_NOT_FIXED"  # RELPOSNED carrSoln not fixed
    OUT_OF_RANGE = "OUT_OF_RANGE"  # lat > 90, speed > 1000 m/s, baseline > 100 m, ...


_R = UbxRejectReason


@dataclass(frozen=True, slots=True)
class UbxFrame:
    """A checksum-valid frame."""

    msg_class: int
    msg_id: int
    payload: bytes

    @property
    def name(self) -> str:
        return message_name(self.msg_class, self.msg_id)


def message_name(msg_class: int, msg_id: int) -> str:
    """``NAV-PVT`` for the known messages, else ``0x01-0x35`` style."""
    return _NAMES.get((msg_class, msg_id), f"0x{msg_class:02X}-0x{msg_id:02X}")


def ubx_checksum(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """The 8-bit Fletcher checksum (CK_A, CK_B) of class, id, length and payload.

    CK_A is the sum of the bytes and CK_B the sum of the running CK_A values, both mod 256;
    reducing once at the end is the same (the sums are linear), so both are C-level sums.
    """
    running = list(accumulate(data))
    ck_a = running[-1] & 0xFF if running else 0
    return ck_a, sum(running) & 0xFF


def encode_frame(msg_class: int, msg_id: int, payload: bytes) -> bytes:
    """A complete frame (sync, header, payload, checksum), for the simulator and the tests."""
    if not (0 <= msg_class <= 0xFF and 0 <= msg_id <= 0xFF):
        raise UbxFormatError(f"class and id must be bytes, got {msg_class!r}, {msg_id!r}")
    if len(payload) > _MAX_MAX_PAYLOAD:
        raise UbxFormatError(f"payload of {len(payload)} bytes exceeds 65535")
    body = bytes((msg_class, msg_id)) + struct.pack("<H", len(payload)) + payload
    ck_a, ck_b = ubx_checksum(body)
    return SYNC + body + bytes((ck_a, ck_b))


# --------------------------------------------------------------------------------------------
# Framing.

_HUNT: Final = 0
_SYNC2: Final = 1  # saw B5
_HEADER: Final = 2  # saw B5 62, collecting class, id, length
_BODY: Final = 3  # collecting payload and checksum

_B5, _62 = 0xB5, 0x62
_HEADER_LEN: Final = 6  # sync, class, id, length


class _Break:
    """Marker: a UBX sync byte arrived; any NMEA line in progress has ended."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "BREAK"


BREAK: Final = _Break()
FramerItem = bytes | UbxFrame | _Break
"""What :meth:`UbxFramer.split` yields: a run of non-UBX bytes, a frame, or :data:`BREAK`."""


class UbxFramer:
    """Splits a byte stream into UBX frames and the runs of other bytes between them.

    ``stats``: ``frames``, ``rejected.<BAD_CHECKSUM|TOO_LONG|TRUNCATED>``, ``bytes_discarded``.
    """

    __slots__ = ("_buf", "_counts", "_need", "_replay", "_state", "max_payload")

    def __init__(self, *, max_payload: int = DEFAULT_MAX_PAYLOAD) -> None:
        if isinstance(max_payload, bool) or not isinstance(max_payload, int):
            raise UbxFormatError(f"max_payload must be an int, got {max_payload!r}")
        if not _MIN_MAX_PAYLOAD <= max_payload <= _MAX_MAX_PAYLOAD:
            raise UbxFormatError(
                f"max_payload must be {_MIN_MAX_PAYLOAD}..{_MAX_MAX_PAYLOAD}, got {max_payload}"
            )
        self.max_payload: Final = max_payload
        self._state = _HUNT
        self._buf = bytearray()
        self._need = 0  # total frame length once the header is in
        self._replay = bytearray()  # bytes of a failed candidate to scan again
        self._counts: dict[str, int] = {
            "frames": 0,
            "rejected.BAD_CHECKSUM": 0,
            "rejected.TOO_LONG": 0,
            "rejected.TRUNCATED": 0,
            "bytes_discarded": 0,
        }

    @property
    def stats(self) -> Mapping[str, int]:
        return MappingProxyType(dict(self._counts))

    @property
    def buffered(self) -> int:
        """Bytes held for an incomplete frame (bounded by two frames)."""
        return len(self._buf) + len(self._replay)

    def split(self, data: bytes) -> list[FramerItem]:
        """Consume a chunk; return the frames and other-byte runs it completed, in order."""
        items: list[FramerItem] = []
        pos = 0
        n = len(data)
        while True:
            if self._replay:
                segment = bytes(self._replay)
                self._replay.clear()
                stop = self._scan(segment, 0, items)
                if stop < len(segment):  # a candidate failed inside the replay
                    self._replay += segment[stop:]
                continue
            if pos >= n:
                return items
            pos = self._scan(data, pos, items)

    def flush(self) -> list[FramerItem]:
        """End of stream: a frame in progress is ``TRUNCATED`` and its bytes scanned again."""
        items: list[FramerItem] = []
        while self._state != _HUNT or self._replay:
            if self._state != _HUNT:
                self._fail("TRUNCATED")
            items += self.split(b"")
        return items

    def _fail(self, reason: str) -> None:
        """Drop the candidate's B5 and queue the rest of it to be scanned again."""
        self._counts[f"rejected.{reason}"] += 1
        self._counts["bytes_discarded"] += 1
        self._replay[:0] = self._buf[1:]
        self._buf.clear()
        self._state = _HUNT

    def _scan(self, data: bytes, pos: int, items: list[FramerItem]) -> int:
        """Scan ``data`` from ``pos``; stop at its end or right after a candidate failed."""
        n = len(data)
        buf = self._buf
        while pos < n:
            state = self._state
            if state == _HUNT:
                start = data.find(b"\xb5", pos)
                if start < 0:
                    items.append(data[pos:])
                    return n
                if start > pos:
                    items.append(data[pos:start])
                items.append(BREAK)
                buf.clear()
                buf.append(_B5)
                self._state = _SYNC2
                pos = start + 1
            elif state == _SYNC2:
                if data[pos] == _62:
                    buf.append(_62)
                    self._state = _HEADER
                    pos += 1
                else:  # a lone B5: discard it and scan the byte again
                    self._counts["bytes_discarded"] += 1
                    buf.clear()
                    self._state = _HUNT
            elif state == _HEADER:
                take = min(_HEADER_LEN - len(buf), n - pos)
                buf += data[pos : pos + take]
                pos += take
                if len(buf) == _HEADER_LEN:
                    length = buf[4] | (buf[5] << 8)
                    if length > self.max_payload:
                        self._fail("TOO_LONG")
                        return pos
                    self._need = _HEADER_LEN + length + 2
                    self._state = _BODY
            else:  # _BODY
                take = min(self._need - len(buf), n - pos)
                buf += data[pos : pos + take]
                pos += take
                if len(buf) == self._need:
                    ck_a, ck_b = ubx_checksum(memoryview(buf)[2:-2])
                    if ck_a != buf[-2] or ck_b != buf[-1]:
                        self._fail("BAD_CHECKSUM")
                        return pos
                    self._counts["frames"] += 1
                    items.append(UbxFrame(buf[2], buf[3], bytes(buf[_HEADER_LEN:-2])))
                    buf.clear()
                    self._state = _HUNT
        return pos


# --------------------------------------------------------------------------------------------
# Decoding.


class _RejectError(Exception):
    """Internal: a frame failed; carries the reason (never escapes this module)."""

    def __init__(self, reason: UbxRejectReason, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True, slots=True)
class UbxRejected:
    """A frame that produced no event, and why."""

    reason: UbxRejectReason
    detail: str
    message: str  # "NAV-PVT"
    received_at: float


_PVT = struct.Struct("<IHBBBBBBIiBBBBiiiiIIiiiiiIIHH")  # through flags3 (80 bytes used)
_HPPOSLLH = struct.Struct("<BBBBIiiiibbbbII")
_RELPOSNED = struct.Struct("<BBHIiiiii4xbbbbIIIII4xI")

_FAA_BY_QUALITY: Final[Mapping[FixQuality, str]] = MappingProxyType(
    {
        FixQuality.RTK_FIXED: "R",
        FixQuality.RTK_FLOAT: "F",
        FixQuality.DGPS: "D",
        FixQuality.GPS: "A",
        FixQuality.ESTIMATED: "E",
    }
)


@dataclass(frozen=True, slots=True)
class _PvtEpoch:
    itow: int
    quality: FixQuality
    satellites: int
    utc_seconds: float | None
    had_hp: bool


def _time_of_day(hour: int, minute: int, second: int, nano: int) -> float:
    if hour > 23 or minute > 59 or second > 60 or (second == 60 and (hour, minute) != (23, 59)):
        raise _RejectError(_R.BAD_FIELD, f"time {hour}:{minute}:{second} is not UTC")
    if not -1_000_000_000 <= nano <= 1_000_000_000:
        raise _RejectError(_R.BAD_FIELD, f"nano {nano} outside +-1e9")
    seconds = hour * 3600.0 + minute * 60.0 + second + nano * 1e-9
    # nano may be negative: 00:00:00 - 0.2 ms is the end of the previous day.
    return seconds + 86400.0 if seconds < 0.0 else seconds


def _lat_lon(lat_e7: float, lon_e7: float) -> tuple[float, float]:
    lat, lon = lat_e7 * 1e-7, lon_e7 * 1e-7
    if abs(lat) > 90.0 or abs(lon) > 180.0:
        raise _RejectError(_R.OUT_OF_RANGE, f"position {lat}, {lon} outside the globe")
    if lat == 0.0 and lon == 0.0:
        raise _RejectError(_R.ZERO_POSITION, "zero position")
    return lat, lon


def _height(mm: float, what: str) -> float:
    metres = mm * 1e-3
    if not HEIGHT_RANGE_M[0] <= metres <= HEIGHT_RANGE_M[1]:
        raise _RejectError(_R.OUT_OF_RANGE, f"{what} {metres} m outside {HEIGHT_RANGE_M}")
    return metres


class UbxDecoder:
    """Checked frames in, GgaFix / HeadingReading / SpeedReading out. See the module docstring.

    ``baseline_azimuth`` (rad, CCW from the vehicle's x axis) is where the RELPOSNED vector
    (moving base -> rover) points on the vehicle; ``tilt_tolerance`` (rad) how far from a
    lateral or fore-aft mount a roll or pitch is still derived from it.
    """

    __slots__ = (
        "_alpha",
        "_cos_alpha",
        "_counts",
        "_hp_active",
        "_last_rejected",
        "_pvt",
        "_sin_alpha",
        "_tilt_cos",
    )

    def __init__(
        self,
        *,
        baseline_azimuth: float = 0.0,
        tilt_tolerance: float = DEFAULT_TILT_TOLERANCE,
    ) -> None:
        for name, value in (
            ("baseline_azimuth", baseline_azimuth),
            ("tilt_tolerance", tilt_tolerance),
        ):
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not math.isfinite(value)
            ):
                raise UbxFormatError(f"{name} must be a finite number of radians, got {value!r}")
        if not 0.0 <= tilt_tolerance <= math.radians(45.0):
            raise UbxFormatError(f"tilt_tolerance must be within [0, pi/4], got {tilt_tolerance}")
        self._alpha = wrap_angle(float(baseline_azimuth))
        self._cos_alpha = math.cos(self._alpha)
        self._sin_alpha = math.sin(self._alpha)
        self._tilt_cos = math.cos(tilt_tolerance)
        self._pvt: _PvtEpoch | None = None
        self._hp_active = False
        self._counts: dict[str, int] = {
            "accepted.NAV-PVT": 0,
            "accepted.NAV-HPPOSLLH": 0,
            "accepted.NAV-RELPOSNED": 0,
        }
        self._counts.update({f"rejected.{r.value}": 0 for r in UbxRejectReason})
        self._last_rejected: UbxRejected | None = None

    @property
    def stats(self) -> Mapping[str, int]:
        return MappingProxyType(dict(self._counts))

    @property
    def last_rejected(self) -> UbxRejected | None:
        return self._last_rejected

    def reset(self) -> None:
        """Forget the epoch (a new connection may be another receiver)."""
        self._pvt = None
        self._hp_active = False

    def count(self, key: str, n: int = 1) -> None:
        """Add to a framing counter (the framer's rejections share this table)."""
        self._counts[key] = self._counts.get(key, 0) + n

    def decode(self, frame: UbxFrame, received_at: float) -> list[NmeaEvent]:
        """Decode one checked frame. Never raises."""
        name = frame.name
        try:
            if frame.msg_class == NAV and frame.msg_id == NAV_PVT:
                events = self._nav_pvt(frame.payload, received_at)
            elif frame.msg_class == NAV and frame.msg_id == NAV_HPPOSLLH:
                events = self._nav_hpposllh(frame.payload, received_at)
            elif frame.msg_class == NAV and frame.msg_id == NAV_RELPOSNED:
                events = self._nav_relposned(frame.payload, received_at)
            else:
                count_ignored(self._counts, name)
                return []
        except _RejectError as err:
            self._counts[f"rejected.{err.reason.value}"] += 1
            self._last_rejected = UbxRejected(err.reason, err.detail, name, received_at)
            return []
        self._counts[f"accepted.{name}"] += 1
        return events

    # -- NAV-PVT ----------------------------------------------------------------------------

    def _nav_pvt(self, payload: bytes, received_at: float) -> list[NmeaEvent]:
        if len(payload) not in (84, 92):
            raise _RejectError(_R.BAD_LENGTH, f"NAV-PVT of {len(payload)} bytes")
        (
            itow,
            _year,
            _month,
            _day,
            hour,
            minute,
            second,
            valid,
            _tacc,
            nano,
            fix_type,
            flags,
            _flags2,
            num_sv,
            lon,
            lat,
            height,
            hmsl,
            _hacc,
            _vacc,
            _vel_n,
            _vel_e,
            _vel_d,
            g_speed,
            head_mot,
            _sacc,
            _head_acc,
            _pdop,
            flags3,
        ) = _PVT.unpack_from(payload)
        previous = self._pvt
        if previous is not None and previous.itow != itow and not previous.had_hp:
            self._hp_active = False  # the last epoch ended without its HPPOSLLH
        self._pvt = None
        if fix_type > 5:
            raise _RejectError(_R.BAD_FIELD, f"fixType {fix_type} is not 0..5")
        gnss_fix_ok = bool(flags & 0x01)
        if fix_type in (0, 5) or not gnss_fix_ok:
            raise _RejectError(
                UbxRejectReason.NO_FIX, f"fixType {fix_type}, gnssFixOK {int(gnss_fix_ok)}"
            )
        if len(payload) == 92 and flags3 & 0x01:
            raise _RejectError(_R.INVALID_POSITION, "invalidLlh set")
        carr_soln = (flags >> 6) & 0x03
        if carr_soln == 3:
            raise _RejectError(_R.BAD_FIELD, "carrSoln 3 is reserved")
        if fix_type == 1:
            quality = FixQuality.ESTIMATED
        elif carr_soln == 2:
            quality = FixQuality.RTK_FIXED
        elif carr_soln == 1:
            quality = FixQuality.RTK_FLOAT
        elif flags & 0x02:
            quality = FixQuality.DGPS
        else:
            quality = FixQuality.GPS
        if num_sv == 0 and quality is not FixQuality.ESTIMATED:
            raise _RejectError(_R.NO_SATELLITES, f"{quality.name} from 0 satellites")
        latitude, longitude = _lat_lon(lat, lon)
        altitude = _height(hmsl, "hMSL")
        ellipsoidal = _height(height, "height")
        utc = _time_of_day(hour, minute, second, nano) if valid & 0x02 else None
        speed = g_speed * 1e-3
        if not 0.0 <= speed <= SPEED_MAX_MPS:
            raise _RejectError(_R.OUT_OF_RANGE, f"gSpeed {speed} m/s")
        if not 0 <= head_mot < 36_000_000:
            raise _RejectError(_R.OUT_OF_RANGE, f"headMot {head_mot * 1e-5} deg")
        self._pvt = _PvtEpoch(itow, quality, num_sv, utc, had_hp=False)
        events: list[NmeaEvent] = []
        if not self._hp_active:
            events.append(
                GgaFix(
                    talker="",
                    utc_seconds=utc,
                    latitude_deg=latitude,
                    longitude_deg=longitude,
                    altitude_m=altitude,
                    geoid_separation_m=ellipsoidal - altitude,
                    quality=quality,
                    satellites=num_sv,
                    hdop=None,
                    correction_age_s=None,
                    station_id=None,
                    received_at=received_at,
                    source="NAV-PVT",
                )
            )
        events.append(
            SpeedReading(
                talker="",
                speed_mps=speed + 0.0,
                course_deg=head_mot * 1e-5 + 0.0,
                mode=_FAA_BY_QUALITY[quality],
                received_at=received_at,
                source="NAV-PVT",
            )
        )
        return events

    # -- NAV-HPPOSLLH -----------------------------------------------------------------------

    def _nav_hpposllh(self, payload: bytes, received_at: float) -> list[NmeaEvent]:
        if len(payload) != _HPPOSLLH.size:
            raise _RejectError(_R.BAD_LENGTH, f"NAV-HPPOSLLH of {len(payload)} bytes")
        (
            version,
            _r1,
            _r2,
            flags,
            itow,
            lon,
            lat,
            height,
            hmsl,
            lon_hp,
            lat_hp,
            height_hp,
            hmsl_hp,
            _hacc,
            _vacc,
        ) = _HPPOSLLH.unpack(payload)
        if version != 0:
            raise _RejectError(_R.UNSUPPORTED, f"NAV-HPPOSLLH version {version}")
        if flags & 0x01:
            raise _RejectError(_R.INVALID_POSITION, "invalidLlh set")
        if not (
            abs(lon_hp) <= 99 and abs(lat_hp) <= 99 and abs(height_hp) <= 9 and abs(hmsl_hp) <= 9
        ):
            raise _RejectError(_R.BAD_FIELD, "high-precision part out of its range")
        epoch = self._pvt
        if epoch is None or epoch.itow != itow:
            raise _RejectError(_R.NO_EPOCH, f"no NAV-PVT for iTOW {itow}")
        latitude, longitude = _lat_lon(lat + lat_hp * 0.01, lon + lon_hp * 0.01)
        altitude = _height(hmsl + hmsl_hp * 0.1, "hMSL")
        ellipsoidal = _height(height + height_hp * 0.1, "height")
        self._pvt = _PvtEpoch(epoch.itow, epoch.quality, epoch.satellites, epoch.utc_seconds, True)
        self._hp_active = True
        return [
            GgaFix(
                talker="",
                utc_seconds=epoch.utc_seconds,
                latitude_deg=latitude,
                longitude_deg=longitude,
                altitude_m=altitude,
                geoid_separation_m=ellipsoidal - altitude,
                quality=epoch.quality,
                satellites=epoch.satellites,
                hdop=None,
                correction_age_s=None,
                station_id=None,
                received_at=received_at,
                source="NAV-HPPOSLLH",
            )
        ]

    # -- NAV-RELPOSNED ----------------------------------------------------------------------

    def _nav_relposned(self, payload: bytes, received_at: float) -> list[NmeaEvent]:
        if len(payload) < 1:
            raise _RejectError(_R.BAD_LENGTH, "empty NAV-RELPOSNED")
        version = payload[0]
        if version == 0:
            raise _RejectError(_R.UNSUPPORTED, "NAV-RELPOSNED version 0 has no heading")
        if version != 1:
            raise _RejectError(_R.UNSUPPORTED, f"NAV-RELPOSNED version {version}")
        if len(payload) != _RELPOSNED.size:
            raise _RejectError(_R.BAD_LENGTH, f"NAV-RELPOSNED of {len(payload)} bytes")
        (
            _version,
            _r0,
            _station,
            _itow,
            rel_n,
            rel_e,
            rel_d,
            _length,
            heading,
            hp_n,
            hp_e,
            hp_d,
            _hp_length,
            _acc_n,
            _acc_e,
            _acc_d,
            _acc_length,
            _acc_heading,
            flags,
        ) = _RELPOSNED.unpack(payload)
        if not (abs(hp_n) <= 99 and abs(hp_e) <= 99 and abs(hp_d) <= 99):
            raise _RejectError(_R.BAD_FIELD, "high-precision part out of its range")
        missing = [
            name
            for bit, name in (
                (0, "gnssFixOK"),
                (2, "relPosValid"),
                (8, "relPosHeadingValid"),
                (5, "isMoving"),
            )
            if not flags & (1 << bit)
        ]
        if missing:
            raise _RejectError(_R.INVALID_HEADING, f"{', '.join(missing)} clear")
        carr_soln = (flags >> 3) & 0x03
        if carr_soln != 2:
            raise _RejectError(_R.HEADING_NOT_FIXED, f"carrSoln {carr_soln}, not fixed")
        if not -18_000_000 <= heading <= 36_000_000:  # [0, 360]; (-180, 180] also read
            raise _RejectError(_R.OUT_OF_RANGE, f"relPosHeading {heading * 1e-5} deg")
        north = (rel_n + hp_n * 0.01) * 0.01
        east = (rel_e + hp_e * 0.01) * 0.01
        down = (rel_d + hp_d * 0.01) * 0.01
        horizontal = math.hypot(north, east)
        if math.hypot(horizontal, down) > BASELINE_MAX_M:
            raise _RejectError(_R.OUT_OF_RANGE, "baseline longer than 100 m")
        if horizontal == 0.0:
            raise _RejectError(_R.INVALID_HEADING, "zero horizontal baseline")
        yaw = wrap_angle(heading_deg_to_yaw(heading * 1e-5) - self._alpha)
        sin_eps = -down / math.hypot(horizontal, down)
        roll: float | None = None
        pitch: float | None = None
        if abs(self._sin_alpha) >= self._tilt_cos:
            roll = math.asin(max(-1.0, min(1.0, sin_eps / self._sin_alpha)))
        elif abs(self._cos_alpha) >= self._tilt_cos:
            pitch = -math.asin(max(-1.0, min(1.0, sin_eps / self._cos_alpha)))
        heading_deg = math.fmod(90.0 - math.degrees(yaw), 360.0)
        if heading_deg < 0.0:
            heading_deg += 360.0
        if heading_deg >= 360.0:
            heading_deg = 0.0
        return [
            HeadingReading(
                talker="",
                heading_deg=heading_deg,
                yaw=yaw,
                source="RELPOSNED",
                received_at=received_at,
                mode=None,
                roll=roll,
                pitch=pitch,
            )
        ]


# --------------------------------------------------------------------------------------------
# UBX alone (gnss.protocol = "ubx" uses the combined receiver with NMEA off; this is the
# same thing for callers that only have UBX).


class UbxReceiver:
    """Bytes in, UBX events out; bytes outside frames are counted in ``bytes_discarded``."""

    __slots__ = ("_decoder", "_framer")

    def __init__(
        self,
        *,
        max_payload: int = DEFAULT_MAX_PAYLOAD,
        baseline_azimuth: float = 0.0,
        tilt_tolerance: float = DEFAULT_TILT_TOLERANCE,
    ) -> None:
        self._framer = UbxFramer(max_payload=max_payload)
        self._decoder = UbxDecoder(baseline_azimuth=baseline_azimuth, tilt_tolerance=tilt_tolerance)

    @property
    def stats(self) -> Mapping[str, int]:
        counts = dict(self._decoder.stats)
        for key, value in self._framer.stats.items():
            counts[key] = counts.get(key, 0) + value
        return MappingProxyType(counts)

    @property
    def last_rejected(self) -> UbxRejected | None:
        return self._decoder.last_rejected

    def feed(self, data: bytes, received_at: float) -> list[NmeaEvent]:
        return self._handle(self._framer.split(data), received_at)

    def flush(self, received_at: float) -> list[NmeaEvent]:
        events = self._handle(self._framer.flush(), received_at)
        self._decoder.reset()
        return events

    def _handle(self, items: list[FramerItem], received_at: float) -> list[NmeaEvent]:
        events: list[NmeaEvent] = []
        for item in items:
            if isinstance(item, UbxFrame):
                events += self._decoder.decode(item, received_at)
            elif isinstance(item, bytes):
                self._decoder.count("bytes_discarded", len(item))
        return events
