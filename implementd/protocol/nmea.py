"""NMEA 0183 input: a sans-IO framer and decoder for GGA, HDT, THS, VTG, RMC, PTNL,AVR, PSSN,HRP.

Theory of operation
-------------------
The receiver is a state machine in the style of h11: the caller feeds it bytes as they arrive
together with the monotonic time of receipt (float seconds; this module never reads a clock),
and gets back the decoded events. Nothing here does I/O and nothing raises into the caller for
any byte input: every line that does not decode is counted in :attr:`NmeaReceiver.stats` under
a :class:`RejectReason` and dropped. Memory is bounded: at most ``max_line_length`` characters
of a line are buffered, whatever arrives.

``feed`` frames lines (from ``$`` to CR/LF, printable ASCII, checksum required, resync on the
next ``$``); :func:`decode_sentence` decodes one line strictly (pynmea2 1.19.0 gives the field
layout, the conversions are done here). Out come :class:`GgaFix` (WGS-84 degrees, metres, UTC
seconds of the day), :class:`HeadingReading` (true heading in degrees and yaw in radians CCW
from east, conventions.md "World frame"; from HDT, THS, Trimble PTNL,AVR and Septentrio
PSSN,HRP, the last two with roll and pitch in the vehicle frame: roll > 0 lowers the right side,
pitch > 0 the nose) and :class:`SpeedReading` (m/s, course in degrees; from VTG and RMC), each
with the ``received_at`` of the chunk that completed its line; use that, never the UTC field,
for time differences. The framing rules, each field's accepted form and range, and what each
:class:`RejectReason` means are specified in docs/nmea.md.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from types import MappingProxyType
from typing import Final

import pynmea2

from implementd.core.angles import heading_deg_to_yaw
from implementd.errors import NmeaFormatError

__all__ = [
    "DEFAULT_MAX_LINE_LENGTH",
    "UTF16_HINT",
    "FixQuality",
    "GgaFix",
    "HeadingReading",
    "Ignored",
    "NmeaEvent",
    "NmeaFormatError",
    "NmeaReceiver",
    "RejectReason",
    "Rejected",
    "SpeedReading",
    "decode_sentence",
    "format_gga",
    "format_hdt",
    "format_ths",
    "format_vtg",
    "nmea_checksum",
    "with_checksum",
]

DEFAULT_MAX_LINE_LENGTH: Final = 200
"""NMEA 0183 allows 82 characters including CR LF; proprietary sentences run longer."""

_MIN_LINE_LENGTH: Final = 16
UTF16_HINT: Final = "a NUL byte right after '$': binary, or UTF-16 text (NMEA is ASCII)"
_MAX_IGNORED_KEYS: Final = 64  # bounds the stats dict against checksum-valid noise

KNOT_MPS: Final = 1852.0 / 3600.0
KMH_MPS: Final = 1.0 / 3.6

# Documented ranges of decoded values (beyond them a field is OUT_OF_RANGE).
ALTITUDE_RANGE_M: Final = (-2000.0, 100_000.0)
GEOID_SEPARATION_RANGE_M: Final = (-200.0, 200.0)
HDOP_MAX: Final = 1000.0
CORRECTION_AGE_MAX_S: Final = 86_400.0
SATELLITES_MAX: Final = 999
SPEED_MAX_MPS: Final = 1000.0
STATION_ID_MAX_LEN: Final = 16
_ALTITUDE_LOW, _ALTITUDE_HIGH = ALTITUDE_RANGE_M
_SEPARATION_LOW, _SEPARATION_HIGH = GEOID_SEPARATION_RANGE_M


class FixQuality(IntEnum):
    """GGA field 6, the fix quality indicator."""

    INVALID = 0
    GPS = 1
    DGPS = 2
    PPS = 3
    RTK_FIXED = 4
    RTK_FLOAT = 5
    ESTIMATED = 6
    MANUAL = 7
    SIMULATION = 8  # a receiver in simulator/demo mode: never a real fix
    SBAS = 9


class RejectReason(StrEnum):
    """Why a line produced no event. Values equal names (they appear in JSON and stats)."""

    BAD_CHECKSUM = "BAD_CHECKSUM"  # *hh present but does not match
    NO_CHECKSUM = "NO_CHECKSUM"  # terminated line without *hh
    TOO_LONG = "TOO_LONG"  # longer than max_line_length; discarded unread
    MALFORMED = "MALFORMED"  # truncated, binary inside, bad *hh syntax, bad address, field count
    BAD_FIELD = "BAD_FIELD"  # a field does not parse: letters in a number, minutes >= 60...
    NO_FIX = "NO_FIX"  # GGA quality 0 or empty
    NO_SATELLITES = "NO_SATELLITES"  # GGA satellite fix (quality 1-5, 9) from 0 satellites
    ZERO_POSITION = "ZERO_POSITION"  # GGA lat/lon empty or zero-filled
    EMPTY_HEADING = "EMPTY_HEADING"  # HDT/THS/AVR/HRP heading field empty
    INVALID_HEADING_MODE = "INVALID_HEADING_MODE"  # THS mode V, AVR quality 0, HRP mode 0
    EMPTY_SPEED = "EMPTY_SPEED"  # VTG with neither km/h nor knots
    INVALID_SPEED_MODE = "INVALID_SPEED_MODE"  # VTG/RMC mode N
    HEADING_NOT_FIXED = "HEADING_NOT_FIXED"  # AVR quality / HRP mode without fixed ambiguities
    OUT_OF_RANGE = "OUT_OF_RANGE"  # lat > 90, lon > 180, heading outside [0, 360], ...


@dataclass(frozen=True, slots=True)
class GgaFix:
    """A GGA position with a fix. Degrees at this interface; metres; seconds."""

    talker: str
    utc_seconds: float | None  # seconds of the UTC day, [0, 86401); >= 86400 only in a leap s
    latitude_deg: float  # [-90, 90], north positive
    longitude_deg: float  # [-180, 180], east positive
    altitude_m: float | None  # above mean sea level
    geoid_separation_m: float | None  # ellipsoid minus geoid
    quality: FixQuality  # never INVALID
    satellites: int | None
    hdop: float | None
    correction_age_s: float | None
    station_id: str | None
    received_at: float
    source: str = "GGA"  # "GGA", or the UBX message ("NAV-PVT", "NAV-HPPOSLLH")

    @property
    def height_m(self) -> float | None:
        """Ellipsoidal (WGS-84) height: altitude + geoid separation, when both are known."""
        if self.altitude_m is None or self.geoid_separation_m is None:
            return None
        return self.altitude_m + self.geoid_separation_m


@dataclass(frozen=True, slots=True)
class HeadingReading:
    """A true heading of the vehicle from a dual-antenna receiver, with roll/pitch if it has them.

    Roll and pitch follow the vehicle frame (x forward, y left, z up), right-handed: roll > 0
    lowers the right side, pitch > 0 lowers the nose. None when the source does not give it.
    """

    talker: str  # "" for proprietary sentences and UBX
    heading_deg: float  # clockwise from true north, [0, 360)
    yaw: float  # rad, counter-clockwise from east, (-pi, pi]
    source: str  # "HDT" | "THS" | "AVR" (PTNL) | "HRP" (PSSN) | "RELPOSNED" (UBX)
    received_at: float
    mode: str | None = None  # THS mode A/E/M/S; None for the others
    roll: float | None = None  # rad, [-pi/2, pi/2]
    pitch: float | None = None  # rad, [-pi/2, pi/2]


@dataclass(frozen=True, slots=True)
class SpeedReading:
    """Speed and course over ground from VTG, RMC or UBX NAV-PVT."""

    talker: str
    speed_mps: float  # [0, SPEED_MAX_MPS]
    course_deg: float | None  # true course, clockwise from north, [0, 360)
    mode: str | None  # FAA mode (A, D, E, F, M, P, R, S); None before NMEA 2.3
    received_at: float
    source: str = "VTG"  # "VTG" | "RMC" | "NAV-PVT"
    nav_status: str | None = None  # RMC's NMEA 4.1 navigational status (S, C, U, V) or None


@dataclass(frozen=True, slots=True)
class Rejected:
    """A line that produced no event, and why."""

    reason: RejectReason
    detail: str
    sentence: str  # the address ("GPGGA") when it was read, else ""
    received_at: float


@dataclass(frozen=True, slots=True)
class Ignored:
    """A valid sentence of a type this module does not use."""

    sentence_type: str  # "RMC", "GSV", or the whole address of a proprietary one ("PSTI")
    talker: str  # "" for proprietary sentences
    received_at: float


NmeaEvent = GgaFix | HeadingReading | SpeedReading


# --------------------------------------------------------------------------------------------
# Field layouts from pynmea2 (names -> index), read once.


def _layout(cls: type) -> tuple[dict[str, int], int]:
    fields = cls.fields  # type: ignore[attr-defined]
    return {f[1]: i for i, f in enumerate(fields)}, len(fields)


_GGA, _GGA_NFIELDS = _layout(pynmea2.GGA)  # 14
_HDT, _HDT_NFIELDS = _layout(pynmea2.HDT)  # 2
_VTG, _VTG_NFIELDS = _layout(pynmea2.VTG)  # 9 (8 before NMEA 2.3: no mode)
_THS_NFIELDS: Final = 2
_GGA_MIN_FIELDS: Final = 12  # through the geoid separation unit

_GGA_TIME = _GGA["timestamp"]
_GGA_LAT = _GGA["lat"]
_GGA_LAT_DIR = _GGA["lat_dir"]
_GGA_LON = _GGA["lon"]
_GGA_LON_DIR = _GGA["lon_dir"]
_GGA_QUAL = _GGA["gps_qual"]
_GGA_SATS = _GGA["num_sats"]
_GGA_HDOP = _GGA["horizontal_dil"]
_GGA_ALT = _GGA["altitude"]
_GGA_ALT_UNITS = _GGA["altitude_units"]
_GGA_SEP = _GGA["geo_sep"]
_GGA_SEP_UNITS = _GGA["geo_sep_units"]
_GGA_AGE = _GGA["age_gps_data"]
_GGA_STATION = _GGA["ref_station_id"]
_HDT_HEADING = _HDT["heading"]
_HDT_TRUE = _HDT["hdg_true"]
_VTG_TRACK = _VTG["true_track"]
_VTG_TRACK_SYM = _VTG["true_track_sym"]
_VTG_MAG_SYM = _VTG["mag_track_sym"]
_VTG_KTS = _VTG["spd_over_grnd_kts"]
_VTG_KTS_SYM = _VTG["spd_over_grnd_kts_sym"]
_VTG_KMH = _VTG["spd_over_grnd_kmph"]
_VTG_KMH_SYM = _VTG["spd_over_grnd_kmph_sym"]
_VTG_MODE = _VTG["faa_mode"]

_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)")
_LAT = re.compile(r"(\d{2})(\d{2}(?:\.\d*)?)")
_LON = re.compile(r"(\d{3})(\d{2}(?:\.\d*)?)")
_TIME = re.compile(r"(\d{2})(\d{2})(\d{2}(?:\.\d*)?)")
_LINE = re.compile(r"\$[\x20-\x23\x25-\x7e]*")  # printable ASCII, no second '$'
_TALKER_ADDRESS = re.compile(r"[A-Z]{5}")
_PROPRIETARY_ADDRESS = re.compile(r"P[A-Z0-9]{1,9}")
_HEX = "0123456789ABCDEFabcdef"
_THS_MODES: Final = frozenset("AEMSV")
_VTG_MODES: Final = frozenset("ADEFMNPRS")
# Qualities that claim a satellite solution: with 0 satellites in use they are contradictory
# (hemi.log prints "1,00" while it has no fix; gpsd also reads 0 satellites as no fix).
# Dead reckoning, manual and simulation need no satellites.
_SATELLITE_QUALITIES: Final = frozenset(
    {
        FixQuality.GPS,
        FixQuality.DGPS,
        FixQuality.PPS,
        FixQuality.RTK_FIXED,
        FixQuality.RTK_FLOAT,
        FixQuality.SBAS,
    }
)


# Indexed by the value: 0..9, every one a member. The members the decoder compares with are
# module constants: an enum member read as a class attribute costs a lookup of its own.
_FIX_QUALITIES: Final = tuple(FixQuality)
_NO_FIX: Final = FixQuality.INVALID
if [q.value for q in _FIX_QUALITIES] != list(range(len(_FIX_QUALITIES))):  # pragma: no cover
    raise AssertionError("FixQuality values must be 0..9 in order")


class _FieldError(Exception):
    """Internal: a field failed; carries the reason (never escapes this module)."""

    def __init__(self, reason: RejectReason, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


def nmea_checksum(body: bytes) -> int:
    """XOR of the bytes between ``$`` and ``*``.

    Folds the bytes as one big integer (halves XORed together) instead of a Python loop per
    byte: about 4x faster on an 80-byte sentence.
    """
    n = len(body)
    x = int.from_bytes(body, "little")
    while n > 1:
        half = (n + 1) // 2
        shift = 8 * half
        x = (x & ((1 << shift) - 1)) ^ (x >> shift)
        n = half
    return x


def _number(text: str, what: str) -> float:
    if _NUMBER.fullmatch(text) is None:
        raise _FieldError(RejectReason.BAD_FIELD, f"{what} {text!r} is not a number")
    value = float(text)
    if not math.isfinite(value):
        raise _FieldError(RejectReason.OUT_OF_RANGE, f"{what} {text!r} overflows")
    return value


def _optional_number(text: str, what: str, low: float, high: float) -> float | None:
    if not text:
        return None
    value = _number(text, what)
    if not low <= value <= high:
        raise _FieldError(RejectReason.OUT_OF_RANGE, f"{what} {value} outside [{low}, {high}]")
    return value


def _angle(text: str, direction: str, pattern: re.Pattern[str], limit: float, hemi: str) -> float:
    """``ddmm.mmmm`` / ``dddmm.mmmm`` plus hemisphere letter to signed degrees."""
    match = pattern.fullmatch(text)
    if match is None:
        raise _FieldError(RejectReason.BAD_FIELD, f"coordinate {text!r} is not d(d)dmm.mmmm")
    degrees_text, minutes_text = match.groups()
    minutes = float(minutes_text)
    if minutes >= 60.0:
        raise _FieldError(RejectReason.BAD_FIELD, f"coordinate {text!r} has minutes >= 60")
    degrees = int(degrees_text) + minutes / 60.0
    if degrees > limit:
        raise _FieldError(RejectReason.OUT_OF_RANGE, f"coordinate {text!r} beyond {limit} deg")
    if direction == hemi[1]:
        return -degrees
    if direction != hemi[0]:
        raise _FieldError(RejectReason.BAD_FIELD, f"hemisphere {direction!r} is not {hemi}")
    return degrees


def _utc_seconds(text: str) -> float | None:
    if not text:
        return None
    match = _TIME.fullmatch(text)
    if match is None:
        raise _FieldError(RejectReason.BAD_FIELD, f"time {text!r} is not hhmmss.ss")
    hours_text, minutes_text, seconds_text = match.groups()
    hours, minutes = int(hours_text), int(minutes_text)
    seconds = float(seconds_text)
    leap = hours == 23 and minutes == 59 and seconds < 61.0  # 23:59:60.xx is a leap second
    if hours > 23 or minutes > 59 or (seconds >= 60.0 and not leap):
        raise _FieldError(RejectReason.BAD_FIELD, f"time {text!r} is not a UTC time of day")
    return hours * 3600.0 + minutes * 60.0 + seconds


def _heading(text: str) -> float:
    if not text:
        raise _FieldError(RejectReason.EMPTY_HEADING, "heading field is empty")
    value = _number(text, "heading")
    if not 0.0 <= value <= 360.0:
        raise _FieldError(RejectReason.OUT_OF_RANGE, f"heading {value} outside [0, 360]")
    return 0.0 if value >= 360.0 else value + 0.0  # + 0.0 turns -0.0 into 0.0


def _decimals(text: str) -> int:
    dot = text.find(".")
    return 0 if dot < 0 else len(text) - dot - 1


def _check_unit(text: str, expected: str, what: str) -> None:
    if text and text != expected:
        raise _FieldError(RejectReason.BAD_FIELD, f"{what} unit {text!r} is not {expected!r}")


def _decode_gga(talker: str, f: list[str], received_at: float) -> GgaFix:
    if not _GGA_MIN_FIELDS <= len(f) <= _GGA_NFIELDS:
        raise _FieldError(RejectReason.MALFORMED, f"GGA has {len(f)} fields, not 12..14")
    if len(f) < _GGA_NFIELDS:  # age and station id omitted (Saab R4): read as empty
        f = f + [""] * (_GGA_NFIELDS - len(f))
    qual = f[_GGA_QUAL]
    if not qual:
        raise _FieldError(RejectReason.NO_FIX, "quality field is empty")
    if not qual.isdigit() or not qual.isascii():
        raise _FieldError(RejectReason.BAD_FIELD, f"quality {qual!r} is not a digit")
    code = int(qual)
    if code >= len(_FIX_QUALITIES):  # > FixQuality.SBAS
        raise _FieldError(RejectReason.OUT_OF_RANGE, f"quality {qual} is not 0..9")
    quality = _FIX_QUALITIES[code]  # FixQuality(code) without the enum's call
    if quality is _NO_FIX:
        raise _FieldError(RejectReason.NO_FIX, "quality 0 (no fix)")
    lat_text, lon_text = f[_GGA_LAT], f[_GGA_LON]
    if not lat_text or not lon_text:
        raise _FieldError(RejectReason.ZERO_POSITION, "latitude or longitude is empty")
    lat = _angle(lat_text, f[_GGA_LAT_DIR], _LAT, 90.0, "NS")
    lon = _angle(lon_text, f[_GGA_LON_DIR], _LON, 180.0, "EW")
    if lat == 0.0 and lon == 0.0:
        raise _FieldError(RejectReason.ZERO_POSITION, "zero-filled position")
    sats_text = f[_GGA_SATS]
    satellites: int | None = None
    if sats_text:
        if not sats_text.isdigit() or not sats_text.isascii():
            raise _FieldError(RejectReason.BAD_FIELD, f"satellites {sats_text!r}")
        satellites = int(sats_text)
        if satellites > SATELLITES_MAX:
            raise _FieldError(RejectReason.OUT_OF_RANGE, f"satellites {satellites}")
        if satellites == 0 and quality in _SATELLITE_QUALITIES:
            raise _FieldError(RejectReason.NO_SATELLITES, f"quality {quality.name} from 0 sats")
    _check_unit(f[_GGA_ALT_UNITS], "M", "altitude")
    _check_unit(f[_GGA_SEP_UNITS], "M", "geoid separation")
    station = f[_GGA_STATION]
    if len(station) > STATION_ID_MAX_LEN:
        raise _FieldError(RejectReason.BAD_FIELD, f"station id {station!r} is too long")
    # Positional, in GgaFix's field order (a keyword call of 12 arguments costs more); the
    # fields are decoded in the same order as before, so the first bad one is still reported.
    utc_seconds = _utc_seconds(f[_GGA_TIME])
    altitude = _optional_number(f[_GGA_ALT], "altitude", _ALTITUDE_LOW, _ALTITUDE_HIGH)
    separation = _optional_number(
        f[_GGA_SEP], "geoid separation", _SEPARATION_LOW, _SEPARATION_HIGH
    )
    hdop = _optional_number(f[_GGA_HDOP], "HDOP", 0.0, HDOP_MAX)
    age = _optional_number(f[_GGA_AGE], "correction age", 0.0, CORRECTION_AGE_MAX_S)
    return GgaFix(
        talker,
        utc_seconds,
        lat,
        lon,
        altitude,
        separation,
        quality,
        satellites,
        hdop,
        age,
        station or None,
        received_at,
    )


def _decode_hdt(talker: str, f: list[str], received_at: float) -> HeadingReading:
    if len(f) != _HDT_NFIELDS:
        raise _FieldError(RejectReason.MALFORMED, f"HDT has {len(f)} fields, not {_HDT_NFIELDS}")
    heading = _heading(f[_HDT_HEADING])
    if f[_HDT_TRUE] != "T":
        raise _FieldError(RejectReason.BAD_FIELD, f"HDT reference {f[_HDT_TRUE]!r} is not 'T'")
    return HeadingReading(talker, heading, heading_deg_to_yaw(heading), "HDT", received_at)


def _decode_ths(talker: str, f: list[str], received_at: float) -> HeadingReading:
    if len(f) != _THS_NFIELDS:
        raise _FieldError(RejectReason.MALFORMED, f"THS has {len(f)} fields, not {_THS_NFIELDS}")
    mode = f[1]
    if len(mode) != 1 or mode not in _THS_MODES:
        raise _FieldError(RejectReason.BAD_FIELD, f"THS mode {mode!r} is not one of AEMSV")
    if mode == "V":
        raise _FieldError(RejectReason.INVALID_HEADING_MODE, "THS mode V (invalid)")
    heading = _heading(f[0])
    return HeadingReading(talker, heading, heading_deg_to_yaw(heading), "THS", received_at, mode)


def _decode_vtg(talker: str, f: list[str], received_at: float) -> SpeedReading:
    if len(f) not in (_VTG_NFIELDS - 1, _VTG_NFIELDS):
        raise _FieldError(RejectReason.MALFORMED, f"VTG has {len(f)} fields, not 8 or 9")
    mode: str | None = None
    if len(f) == _VTG_NFIELDS:
        mode = f[_VTG_MODE]
        if len(mode) != 1 or mode not in _VTG_MODES:
            raise _FieldError(RejectReason.BAD_FIELD, f"VTG mode {mode!r} is not a FAA mode")
        if mode == "N":
            raise _FieldError(RejectReason.INVALID_SPEED_MODE, "VTG mode N (not valid)")
    # A pre-2.3 VTG without unit letters ("054.7,034.4,005.5,010.2") fails here, on purpose.
    _check_unit(f[_VTG_TRACK_SYM], "T", "course")
    _check_unit(f[_VTG_MAG_SYM], "M", "magnetic course")
    _check_unit(f[_VTG_KTS_SYM], "N", "speed")
    _check_unit(f[_VTG_KMH_SYM], "K", "speed")
    kmh, kts = f[_VTG_KMH], f[_VTG_KTS]
    # km/h unless the knots field is printed with more decimals ("0.12,N,0.2,K": 0.005 m/s
    # resolution in knots against 0.028 m/s in km/h; gpsd reads the knots there too).
    # Both fields must parse when present, whichever is used.
    speed_kmh = _number(kmh, "speed km/h") * KMH_MPS if kmh else None
    speed_kts = _number(kts, "speed knots") * KNOT_MPS if kts else None
    if speed_kmh is not None and (speed_kts is None or _decimals(kts) <= _decimals(kmh)):
        speed = speed_kmh
    elif speed_kts is not None:
        speed = speed_kts
    else:
        raise _FieldError(RejectReason.EMPTY_SPEED, "VTG has no speed")
    if not 0.0 <= speed <= SPEED_MAX_MPS:
        raise _FieldError(RejectReason.OUT_OF_RANGE, f"speed {speed} m/s")
    course: float | None = None
    if f[_VTG_TRACK]:
        course = _number(f[_VTG_TRACK], "course")
        if not 0.0 <= course <= 360.0:
            raise _FieldError(RejectReason.OUT_OF_RANGE, f"course {course} outside [0, 360]")
        course = 0.0 if course >= 360.0 else course + 0.0
    return SpeedReading(talker, speed + 0.0, course, mode, received_at)


_RMC, _RMC_NFIELDS = _layout(pynmea2.RMC)  # 13 (NMEA 4.1); 12 with NMEA 2.3; 11 before
_RMC_MIN_FIELDS: Final = 11
_RMC_STATUS = _RMC["status"]
_RMC_TIME = _RMC["timestamp"]
_RMC_LAT = _RMC["lat"]
_RMC_LAT_DIR = _RMC["lat_dir"]
_RMC_LON = _RMC["lon"]
_RMC_LON_DIR = _RMC["lon_dir"]
_RMC_SPEED = _RMC["spd_over_grnd"]
_RMC_COURSE = _RMC["true_course"]
_RMC_DATE = _RMC["datestamp"]
_RMC_MAGVAR = _RMC["mag_variation"]
_RMC_MAGVAR_DIR = _RMC["mag_var_dir"]
_RMC_MODE = _RMC["mode_indicator"]
_RMC_NAV_STATUS = _RMC["nav_status"]
_NAV_STATUSES: Final = frozenset("SCUV")
_DATE = re.compile(r"(\d{2})(\d{2})(\d{2})")


def _course(text: str) -> float | None:
    if not text:
        return None
    course = _number(text, "course")
    if not 0.0 <= course <= 360.0:
        raise _FieldError(RejectReason.OUT_OF_RANGE, f"course {course} outside [0, 360]")
    return 0.0 if course >= 360.0 else course + 0.0


def _decode_rmc(talker: str, f: list[str], received_at: float) -> SpeedReading:
    if not _RMC_MIN_FIELDS <= len(f) <= _RMC_NFIELDS:
        raise _FieldError(RejectReason.MALFORMED, f"RMC has {len(f)} fields, not 11..13")
    status = f[_RMC_STATUS]
    if status not in ("A", "V"):
        raise _FieldError(RejectReason.BAD_FIELD, f"RMC status {status!r} is not A or V")
    mode: str | None = None
    if len(f) > _RMC_MODE:
        mode = f[_RMC_MODE]
        if len(mode) != 1 or mode not in _VTG_MODES:
            raise _FieldError(RejectReason.BAD_FIELD, f"RMC mode {mode!r} is not a FAA mode")
    nav_status: str | None = None
    if len(f) > _RMC_NAV_STATUS:
        nav_status = f[_RMC_NAV_STATUS]
        if len(nav_status) != 1 or nav_status not in _NAV_STATUSES:
            raise _FieldError(RejectReason.BAD_FIELD, f"RMC nav status {nav_status!r}")
    if status == "V":
        raise _FieldError(RejectReason.NO_FIX, "RMC status V (not valid)")
    if mode == "N":
        raise _FieldError(RejectReason.INVALID_SPEED_MODE, "RMC mode N (not valid)")
    # The position, time and date are not used (GGA has them with the quality) but must be
    # well-formed: a sentence with a broken field is not trusted for its speed either.
    _utc_seconds(f[_RMC_TIME])
    if f[_RMC_LAT] or f[_RMC_LON]:
        _angle(f[_RMC_LAT], f[_RMC_LAT_DIR], _LAT, 90.0, "NS")
        _angle(f[_RMC_LON], f[_RMC_LON_DIR], _LON, 180.0, "EW")
    date = f[_RMC_DATE]
    if date:
        match = _DATE.fullmatch(date)
        if match is None or not (1 <= int(match.group(1)) <= 31 and 1 <= int(match.group(2)) <= 12):
            raise _FieldError(RejectReason.BAD_FIELD, f"RMC date {date!r} is not ddmmyy")
    _optional_number(f[_RMC_MAGVAR], "magnetic variation", 0.0, 180.0)
    if f[_RMC_MAGVAR_DIR] not in ("", "E", "W"):
        raise _FieldError(RejectReason.BAD_FIELD, f"variation {f[_RMC_MAGVAR_DIR]!r} not E/W")
    knots = f[_RMC_SPEED]
    if not knots:
        raise _FieldError(RejectReason.EMPTY_SPEED, "RMC has no speed")
    speed = _number(knots, "speed knots") * KNOT_MPS
    if not 0.0 <= speed <= SPEED_MAX_MPS:
        raise _FieldError(RejectReason.OUT_OF_RANGE, f"speed {speed} m/s")
    return SpeedReading(
        talker, speed + 0.0, _course(f[_RMC_COURSE]), mode, received_at, "RMC", nav_status
    )


def _tilt(text: str, what: str) -> float | None:
    if not text:
        return None
    value = _number(text, what)
    if not -90.0 <= value <= 90.0:
        raise _FieldError(RejectReason.OUT_OF_RANGE, f"{what} {value} outside [-90, 90]")
    return math.radians(value) + 0.0


def _signed_heading(text: str) -> float:
    """A heading that may be printed signed ("+149.4688", "-12.5"): to [0, 360)."""
    if not text:
        raise _FieldError(RejectReason.EMPTY_HEADING, "heading field is empty")
    value = _number(text, "heading")
    if not -360.0 <= value <= 360.0:
        raise _FieldError(RejectReason.OUT_OF_RANGE, f"heading {value} outside [-360, 360]")
    value = math.fmod(value, 360.0)
    if value < 0.0:
        value += 360.0
    return 0.0 if value >= 360.0 else value + 0.0


def _attitude_mode(value: str, what: str, none: str) -> str:
    """A one-digit 0..4 attitude quality/mode field; 0 (no attitude: ``none``) is refused."""
    if len(value) != 1 or value not in "01234":
        raise _FieldError(RejectReason.BAD_FIELD, f"{what} {value!r} is not 0..4")
    if value == "0":
        raise _FieldError(RejectReason.INVALID_HEADING_MODE, f"{what} 0 ({none})")
    return value


_AVR_NFIELDS: Final = 12  # AVR, time, yaw, "Yaw", tilt, "Tilt", roll, "Roll", range, q, pdop, sats


def _decode_avr(f: list[str], received_at: float) -> HeadingReading:
    """Trimble ``$PTNL,AVR``: yaw, tilt (pitch) or roll of the moving-baseline vector."""
    if len(f) != _AVR_NFIELDS:
        raise _FieldError(RejectReason.MALFORMED, f"PTNL,AVR has {len(f) - 1} fields, not 11")
    for index, label in ((3, "Yaw"), (5, "Tilt"), (7, "Roll")):
        if f[index] not in ("", label) or (label == "Yaw" and f[index] != label):
            raise _FieldError(RejectReason.BAD_FIELD, f"AVR label {f[index]!r} is not {label!r}")
        if label != "Yaw" and bool(f[index]) != bool(f[index - 1]):
            raise _FieldError(RejectReason.BAD_FIELD, f"AVR {label} value and label disagree")
    _utc_seconds(f[1])
    quality = _attitude_mode(f[9], "AVR quality", "no vector")
    if quality != "3":
        raise _FieldError(RejectReason.HEADING_NOT_FIXED, f"AVR quality {quality}, not RTK fixed")
    heading = _signed_heading(f[2])
    _optional_number(f[8], "AVR range", 0.0, 1000.0)
    tilt = _tilt(f[4], "AVR tilt")
    roll = _tilt(f[6], "AVR roll")
    return HeadingReading(
        "",
        heading,
        heading_deg_to_yaw(heading),
        "AVR",
        received_at,
        None,
        roll=roll,
        pitch=None if tilt is None else -tilt + 0.0,  # AVR tilt is nose-up positive
    )


def _decode_hrp(f: list[str], received_at: float) -> HeadingReading:
    """Septentrio ``$PSSN,HRP``: heading, roll, pitch of the multi-antenna attitude."""
    if len(f) not in (12, 13):
        raise _FieldError(RejectReason.MALFORMED, f"PSSN,HRP has {len(f) - 1} fields, not 11/12")
    _utc_seconds(f[1])
    mode = _attitude_mode(f[10], "HRP attitude mode", "none")
    if mode in "13":
        raise _FieldError(RejectReason.HEADING_NOT_FIXED, f"HRP mode {mode}: float ambiguities")
    heading = _heading(f[3])
    roll = _tilt(f[4], "HRP roll")
    pitch = _tilt(f[5], "HRP pitch")
    for index, what in ((6, "heading"), (7, "roll"), (8, "pitch")):
        _optional_number(f[index], f"HRP {what} std", 0.0, 180.0)
    sats = f[9]
    if sats and (not sats.isdigit() or not sats.isascii()):
        raise _FieldError(RejectReason.BAD_FIELD, f"HRP satellites {sats!r}")
    return HeadingReading(
        "",
        heading,
        heading_deg_to_yaw(heading),
        "HRP",
        received_at,
        None,
        roll=roll,  # Septentrio: right side down positive, as here
        pitch=None if pitch is None else -pitch + 0.0,  # Septentrio: nose up positive
    )


_PROPRIETARY_DECODERS: Final[
    dict[tuple[str, str], Callable[[list[str], float], HeadingReading]]
] = {
    ("PTNL", "AVR"): _decode_avr,
    ("PSSN", "HRP"): _decode_hrp,
}


_DECODERS: Final[dict[str, Callable[[str, list[str], float], NmeaEvent]]] = {
    "GGA": _decode_gga,
    "HDT": _decode_hdt,
    "THS": _decode_ths,
    "VTG": _decode_vtg,
    "RMC": _decode_rmc,
}


def decode_sentence(
    line: str, received_at: float
) -> GgaFix | HeadingReading | SpeedReading | Rejected | Ignored:
    """Decode one line ``$...*hh`` (a trailing CR/LF is allowed). Never raises."""
    text = line.rstrip("\r\n")
    if _LINE.fullmatch(text) is None:
        return Rejected(RejectReason.MALFORMED, "not a printable ASCII $-line", "", received_at)
    return _decode_line(text, received_at)


def _decode_line(
    text: str, received_at: float
) -> GgaFix | HeadingReading | SpeedReading | Rejected | Ignored:
    """:func:`decode_sentence` of a line known to match ``_LINE`` without CR/LF: what the
    framer's buffer always is (it stops a line at '$', CR, LF or any non-printable byte), so
    the framer does not test it again."""
    star = text.rfind("*")
    if star < 0:
        return Rejected(RejectReason.NO_CHECKSUM, "no *hh checksum", "", received_at)
    body = text[1:star]
    digits = text[star + 1 :]
    if (
        len(digits) != 2
        or digits[0] not in _HEX
        or digits[1] not in _HEX
        or "*" in body
        or len(body) < 2
    ):
        return Rejected(RejectReason.MALFORMED, "checksum is not *hh", "", received_at)
    if int(digits, 16) != nmea_checksum(body.encode("ascii")):
        return Rejected(RejectReason.BAD_CHECKSUM, "checksum mismatch", "", received_at)
    fields = body.split(",")
    address = fields[0]
    if _TALKER_ADDRESS.fullmatch(address) is None or address[0] == "P":
        if _PROPRIETARY_ADDRESS.fullmatch(address) is not None:
            proprietary = _PROPRIETARY_DECODERS.get((address, fields[1] if len(fields) > 1 else ""))
            if proprietary is None:
                return Ignored(address, "", received_at)
            try:
                return proprietary(fields[1:], received_at)
            except _FieldError as err:
                return Rejected(err.reason, err.detail, f"{address},{fields[1]}", received_at)
        return Rejected(RejectReason.MALFORMED, f"bad address {address!r}", "", received_at)
    talker, kind = address[:2], address[2:]
    decoder = _DECODERS.get(kind)
    if decoder is None:
        return Ignored(kind, talker, received_at)
    try:
        return decoder(talker, fields[1:], received_at)
    except _FieldError as err:
        return Rejected(err.reason, err.detail, address, received_at)


# --------------------------------------------------------------------------------------------
# The framer.

_HUNT: Final = 0  # looking for '$'
_LINE_STATE: Final = 1  # inside a line
_DISCARD: Final = 2  # inside an overlong line: drop until '$' or CR/LF

_STOP = re.compile(rb"[^\x20-\x23\x25-\x7e]")  # ends or breaks a line: $, CR, LF, non-printable
_RESYNC = re.compile(rb"[$\r\n]")
_DOLLAR, _CR, _LF = 0x24, 0x0D, 0x0A
_TERMINATORS: Final = (_CR, _LF)

_ACCEPTED_KEYS: Final = ("GGA", "HDT", "THS", "VTG", "RMC", "AVR", "HRP")
_ACCEPTED_KEY: Final = {source: f"accepted.{source}" for source in _ACCEPTED_KEYS}  # per line


def _non_terminator_count(segment: bytes) -> int:
    return len(segment) - segment.count(b"\r") - segment.count(b"\n")


class NmeaReceiver:
    """Bytes in, decoded GGA/HDT/THS/VTG/RMC/AVR/HRP events out. See the module docstring.

    ``stats`` keys: ``accepted.<GGA|HDT|THS|VTG|RMC|AVR|HRP>``, ``rejected.<RejectReason>``,
    ``ignored.<type>`` (at most 64 distinct types, then ``ignored.OTHER``), ``lines``
    (lines framed, including rejected ones), ``bytes_discarded`` (bytes outside any line,
    CR/LF excluded, plus the bytes of overlong lines) and ``nul_after_dollar`` (``MALFORMED``
    lines that were a ``$`` then a NUL byte: every line of UTF-16 text, :data:`UTF16_HINT`).
    """

    __slots__ = ("_buf", "_counts", "_last_rejected", "_state", "max_line_length")

    def __init__(self, *, max_line_length: int = DEFAULT_MAX_LINE_LENGTH) -> None:
        if isinstance(max_line_length, bool) or not isinstance(max_line_length, int):
            raise NmeaFormatError(f"max_line_length must be an int, got {max_line_length!r}")
        if max_line_length < _MIN_LINE_LENGTH:
            raise NmeaFormatError(
                f"max_line_length must be >= {_MIN_LINE_LENGTH}, got {max_line_length}"
            )
        self.max_line_length: Final = max_line_length
        self._state = _HUNT
        self._buf = bytearray()
        self._counts: dict[str, int] = {f"accepted.{k}": 0 for k in _ACCEPTED_KEYS}
        self._counts.update({f"rejected.{r.value}": 0 for r in RejectReason})
        self._counts["lines"] = 0
        self._counts["bytes_discarded"] = 0
        self._counts["nul_after_dollar"] = 0
        self._last_rejected: Rejected | None = None

    @property
    def last_rejected(self) -> Rejected | None:
        """The most recent rejection, for logging (None until one happens)."""
        return self._last_rejected

    @property
    def stats(self) -> Mapping[str, int]:
        """A read-only snapshot of the counters."""
        return MappingProxyType(dict(self._counts))

    def feed(self, data: bytes, received_at: float) -> list[NmeaEvent]:
        """Consume a chunk; return the events of the lines it completed, in order."""
        events: list[NmeaEvent] = []
        buf = self._buf
        counts = self._counts
        state = self._state  # kept in a local while the chunk is read; stored back at the end
        n = len(data)
        pos = 0
        while pos < n:
            if state == _HUNT:
                start = data.find(b"$", pos)
                if start < 0:
                    counts["bytes_discarded"] += _non_terminator_count(data[pos:])
                    break
                if start > pos:
                    counts["bytes_discarded"] += _non_terminator_count(data[pos:start])
                buf.clear()
                buf.append(_DOLLAR)
                state = _LINE_STATE
                pos = start + 1
            elif state == _LINE_STATE:
                match = _STOP.search(data, pos)
                end = n if match is None else match.start()
                if len(buf) + (end - pos) > self.max_line_length:
                    self._reject(
                        Rejected(
                            RejectReason.TOO_LONG,
                            f"over {self.max_line_length} chars",
                            "",
                            received_at,
                        )
                    )
                    counts["bytes_discarded"] += len(buf)
                    buf.clear()
                    state = _DISCARD
                    continue
                buf += data[pos:end]
                if match is None:
                    break
                stop = data[end]
                if stop in _TERMINATORS:
                    self._emit(events, terminated=True, received_at=received_at)
                    state = _HUNT
                    pos = end + 1
                elif stop == _DOLLAR:
                    self._emit(events, terminated=False, received_at=received_at)
                    buf.clear()
                    buf.append(_DOLLAR)
                    pos = end + 1
                else:  # binary byte: the line is broken; HUNT will count the byte
                    # "$" then NUL is how UTF-16 text ("$\0G\0", "\0$\0G") frames: say so
                    utf16 = stop == 0 and len(buf) == 1
                    if utf16:
                        counts["nul_after_dollar"] += 1
                    self._emit(events, terminated=False, received_at=received_at, utf16=utf16)
                    state = _HUNT
                    pos = end
            else:  # _DISCARD
                match = _RESYNC.search(data, pos)
                end = n if match is None else match.start()
                counts["bytes_discarded"] += end - pos
                if match is None:
                    break
                state = _HUNT  # HUNT starts a new line at '$' or skips the CR/LF
                pos = end
        self._state = state
        return events

    def flush(self, received_at: float) -> list[NmeaEvent]:
        """End of stream: decide the pending unterminated line (if any) and reset."""
        events: list[NmeaEvent] = []
        if self._state == _LINE_STATE:
            self._emit(events, terminated=False, received_at=received_at)
        self._state = _HUNT
        self._buf.clear()
        return events

    def _reject(self, rejected: Rejected) -> None:
        self._counts["lines"] += 1
        self._counts[f"rejected.{rejected.reason.value}"] += 1
        self._last_rejected = rejected

    def _emit(
        self, events: list[NmeaEvent], *, terminated: bool, received_at: float, utf16: bool = False
    ) -> None:
        buf = self._buf
        if not terminated and (len(buf) < 4 or buf[-3] != 0x2A):  # no "*hh" at the end
            detail = UTF16_HINT if utf16 else "truncated: no terminator and no *hh"
            self._reject(Rejected(RejectReason.MALFORMED, detail, "", received_at))
            return
        result = _decode_line(buf.decode("ascii"), received_at)
        if isinstance(result, Rejected):
            self._reject(result)
            return
        self._counts["lines"] += 1
        if isinstance(result, Ignored):
            count_ignored(self._counts, result.sentence_type)
            return
        self._counts[_ACCEPTED_KEY[result.source]] += 1
        events.append(result)


def count_ignored(counts: dict[str, int], name: str) -> None:
    """Count a well-formed message nobody reads as ``ignored.<name>``; past
    ``_MAX_IGNORED_KEYS`` distinct names, as ``ignored.OTHER`` (the stats stay bounded against
    checksum-valid noise). Shared by the NMEA receiver and the UBX decoder."""
    key = f"ignored.{name}"
    if key not in counts:
        ignored = sum(1 for k in counts if k.startswith("ignored."))
        if ignored >= _MAX_IGNORED_KEYS:
            key = "ignored.OTHER"
    counts[key] = counts.get(key, 0) + 1


# --------------------------------------------------------------------------------------------
# Writers, for the simulator and the tests.

_TALKER = re.compile(r"[A-Z]{2}")
_BODY = re.compile(r"[\x20-\x23\x25-\x29\x2b-\x7e]+")  # printable, no '$' or '*'


def with_checksum(body: str) -> str:
    """``body`` (between ``$`` and ``*``) to a complete line ``$body*hh\\r\\n``."""
    if _BODY.fullmatch(body) is None:
        raise NmeaFormatError(f"NMEA body must be printable ASCII without '$' or '*': {body!r}")
    return f"${body}*{nmea_checksum(body.encode('ascii')):02X}\r\n"


def _finite(value: float, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise NmeaFormatError(f"{what} must be a finite number, got {value!r}")
    return float(value)


def _check_talker(talker: str) -> None:
    if _TALKER.fullmatch(talker) is None:
        raise NmeaFormatError(f"talker must be two upper-case letters, got {talker!r}")


def _coordinate(value_deg: float, limit: float, width: int, hemi: str, decimals: int) -> str:
    value_deg = _finite(value_deg, "coordinate")
    if abs(value_deg) > limit:
        raise NmeaFormatError(f"coordinate {value_deg} beyond +-{limit} deg")
    scale = 10**decimals
    # Integer units of 10^-decimals minutes, so rounding 59.99999999' carries into the degrees.
    total = round(abs(value_deg) * 60.0 * scale)
    degrees, rest = divmod(total, 60 * scale)
    minutes_int, minutes_frac = divmod(rest, scale)
    frac = f".{minutes_frac:0{decimals}d}" if decimals > 0 else ""
    letter = hemi[1] if value_deg < 0.0 and total > 0 else hemi[0]
    return f"{degrees:0{width}d}{minutes_int:02d}{frac},{letter}"


def _time_of_day(utc_seconds: float | None) -> str:
    if utc_seconds is None:
        return ""
    utc_seconds = _finite(utc_seconds, "utc_seconds")
    if not 0.0 <= utc_seconds < 86401.0:
        raise NmeaFormatError(f"utc_seconds {utc_seconds} outside [0, 86401)")
    # Never round a normal second into a leap second (or a leap second into the next day).
    limit = 8_639_999 if utc_seconds < 86400.0 else 8_640_099
    centis = min(round(utc_seconds * 100.0), limit)
    if centis >= 8_640_000:
        return f"235960.{centis - 8_640_000:02d}"
    hours, rest = divmod(centis, 360_000)
    minutes, rest = divmod(rest, 6000)
    return f"{hours:02d}{minutes:02d}{rest // 100:02d}.{rest % 100:02d}"


def _optional(value: float | None, what: str, fmt: str) -> str:
    return "" if value is None else format(_finite(value, what), fmt)


def format_gga(
    *,
    latitude_deg: float,
    longitude_deg: float,
    utc_seconds: float | None,
    quality: FixQuality | int = FixQuality.RTK_FIXED,
    satellites: int | None = 12,
    hdop: float | None = 0.8,
    altitude_m: float | None = 0.0,
    geoid_separation_m: float | None = 0.0,
    correction_age_s: float | None = None,
    station_id: str | None = None,
    talker: str = "GP",
    decimals: int = 7,
) -> str:
    """A GGA line from degrees, metres and seconds.

    ``decimals`` minute digits: 7 gives 1e-7' = 0.19 mm of latitude (rounding <= 8.4e-10 deg).
    """
    _check_talker(talker)
    if not 0 <= decimals <= 10:
        raise NmeaFormatError(f"decimals must be 0..10, got {decimals}")
    if isinstance(quality, bool) or not 0 <= int(quality) <= 9:
        raise NmeaFormatError(f"quality must be 0..9, got {quality!r}")
    if satellites is not None and not 0 <= satellites <= 99:
        raise NmeaFormatError(f"satellites must be 0..99, got {satellites}")
    if hdop is not None and _finite(hdop, "hdop") < 0.0:
        raise NmeaFormatError(f"hdop must be >= 0, got {hdop}")
    if correction_age_s is not None and _finite(correction_age_s, "correction_age_s") < 0.0:
        raise NmeaFormatError(f"correction_age_s must be >= 0, got {correction_age_s}")
    if station_id is not None and re.fullmatch(r"[0-9A-Za-z]{1,16}", station_id) is None:
        raise NmeaFormatError(f"station_id must be 1..16 letters or digits, got {station_id!r}")
    fields = [
        f"{talker}GGA",
        _time_of_day(utc_seconds),
        _coordinate(latitude_deg, 90.0, 2, "NS", decimals),
        _coordinate(longitude_deg, 180.0, 3, "EW", decimals),
        str(int(quality)),
        "" if satellites is None else f"{satellites:02d}",
        _optional(hdop, "hdop", ".2f"),
        _optional(altitude_m, "altitude_m", ".4f"),
        "M",
        _optional(geoid_separation_m, "geoid_separation_m", ".4f"),
        "M",
        _optional(correction_age_s, "correction_age_s", ".1f"),
        station_id or "",
    ]
    return with_checksum(",".join(fields))


def _heading_text(heading_deg: float, decimals: int) -> str:
    heading = math.fmod(_finite(heading_deg, "heading_deg"), 360.0)
    if heading < 0.0:
        heading += 360.0
    text = f"{heading:.{decimals}f}"
    return f"{0.0:.{decimals}f}" if float(text) >= 360.0 else text


def format_hdt(heading_deg: float, *, talker: str = "GP", decimals: int = 3) -> str:
    """An HDT line; the heading (degrees clockwise from north) is normalised to [0, 360)."""
    _check_talker(talker)
    return with_checksum(f"{talker}HDT,{_heading_text(heading_deg, decimals)},T")


def format_ths(
    heading_deg: float, *, mode: str = "A", talker: str = "GN", decimals: int = 3
) -> str:
    """A THS line with mode A/E/M/S/V."""
    _check_talker(talker)
    if mode not in _THS_MODES or len(mode) != 1:
        raise NmeaFormatError(f"THS mode must be one of AEMSV, got {mode!r}")
    return with_checksum(f"{talker}THS,{_heading_text(heading_deg, decimals)},{mode}")


def format_vtg(
    speed_mps: float,
    course_deg: float | None,
    *,
    mode: str | None = "A",
    talker: str = "GP",
    decimals: int = 4,
) -> str:
    """A VTG line: course true (magnetic left empty), speed in knots and km/h."""
    _check_talker(talker)
    speed = _finite(speed_mps, "speed_mps")
    if not 0.0 <= speed <= SPEED_MAX_MPS:
        raise NmeaFormatError(f"speed_mps must be in [0, {SPEED_MAX_MPS}], got {speed}")
    if mode is not None and (len(mode) != 1 or mode not in _VTG_MODES):
        raise NmeaFormatError(f"VTG mode must be a FAA mode letter, got {mode!r}")
    course = "" if course_deg is None else _heading_text(course_deg, 2)
    fields = [
        f"{talker}VTG",
        course,
        "T",
        "",
        "M",
        f"{speed / KNOT_MPS:.{decimals}f}",
        "N",
        f"{speed / KMH_MPS:.{decimals}f}",
        "K",
    ]
    if mode is not None:
        fields.append(mode)
    return with_checksum(",".join(fields))
