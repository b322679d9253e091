"""Tests for implementd.protocol.nmea: closed-form sentences, framing edge cases, properties."""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from functools import reduce
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from implementd.core.angles import heading_deg_to_yaw
from implementd.errors import ImplementdError
from implementd.protocol.nmea import (
    ALTITUDE_RANGE_M,
    CORRECTION_AGE_MAX_S,
    DEFAULT_MAX_LINE_LENGTH,
    GEOID_SEPARATION_RANGE_M,
    HDOP_MAX,
    KMH_MPS,
    KNOT_MPS,
    SATELLITES_MAX,
    SPEED_MAX_MPS,
    UTF16_HINT,
    FixQuality,
    GgaFix,
    HeadingReading,
    Ignored,
    NmeaEvent,
    NmeaFormatError,
    NmeaReceiver,
    Rejected,
    RejectReason,
    SpeedReading,
    decode_sentence,
    format_gga,
    format_hdt,
    format_ths,
    format_vtg,
    nmea_checksum,
    with_checksum,
)

# A real Trimble line (gpsd nmea-rtk.log, BSD-2).
RTK_GGA = (
    "$GNGGA,132819.60,4134.49795459,N,09345.03431408,W,2,10,0.9,278.161,M,-31.442,M,6.6,0133*6A"
)


def line(body: str) -> str:
    """A checksummed line without the CR LF, for decode_sentence."""
    return with_checksum(body).rstrip("\r\n")


def gga_body(
    *,
    time: str = "120000.00",
    lat: str = "4807.0380000",
    ns: str = "N",
    lon: str = "01131.0000000",
    ew: str = "E",
    quality: str = "4",
    sats: str = "12",
    hdop: str = "0.8",
    alt: str = "545.4",
    alt_unit: str = "M",
    sep: str = "46.9",
    sep_unit: str = "M",
    age: str = "1.0",
    station: str = "0001",
    talker: str = "GP",
) -> str:
    fields = [time, lat, ns, lon, ew, quality, sats, hdop, alt, alt_unit, sep, sep_unit, age]
    return ",".join([f"{talker}GGA", *fields, station])


def decode(body: str) -> GgaFix | HeadingReading | SpeedReading | Rejected | Ignored:
    return decode_sentence(line(body), 7.5)


def rejected_reason(body: str) -> RejectReason:
    result = decode(body)
    assert isinstance(result, Rejected), result
    return result.reason


def feed_all(data: bytes, **kwargs: int) -> tuple[list[NmeaEvent], NmeaReceiver]:
    receiver = NmeaReceiver(**kwargs)
    return receiver.feed(data, 1.0) + receiver.flush(2.0), receiver


# --------------------------------------------------------------------------------------------
# Checksums


def test_checksum_of_known_sentence() -> None:
    # "GPHDT,274.07,T" is published with *03 in hemi.log.
    assert nmea_checksum(b"GPHDT,274.07,T") == 0x03
    assert with_checksum("GPHDT,274.07,T") == "$GPHDT,274.07,T*03\r\n"


@given(st.binary(max_size=300))
def test_checksum_equals_bytewise_xor(data: bytes) -> None:
    assert nmea_checksum(data) == reduce(operator.xor, data, 0)


def test_missing_checksum_is_rejected() -> None:
    result = decode_sentence("$GPHDT,274.07,T", 0.0)
    assert isinstance(result, Rejected)
    assert result.reason is RejectReason.NO_CHECKSUM


def test_wrong_checksum_is_rejected() -> None:
    result = decode_sentence("$GPHDT,274.07,T*04", 0.0)
    assert isinstance(result, Rejected)
    assert result.reason is RejectReason.BAD_CHECKSUM


def test_lower_case_checksum_digits_are_accepted() -> None:
    good = line("GPHDT,12.5,T")
    assert good[-2:].isdigit() or good[-2:].upper() == good[-2:]
    result = decode_sentence(good[:-2] + good[-2:].lower(), 0.0)
    assert isinstance(result, HeadingReading)


@pytest.mark.parametrize(
    "text",
    [
        "$GPHDT,274.07,T*0",  # one digit
        "$GPHDT,274.07,T*033",  # three digits
        "$GPHDT,274.07,T*0G",  # not hex
        "$GPGSA,A,1,,,*1E0,*4E",  # a '*' inside the body (gp-320fw)
        "$*00",  # no address
        "GPHDT,274.07,T*03",  # no '$'
        "$GPHDT,27\x004.07,T*03",  # binary inside
        "$GPHDT,274.07,T*03$GPHDT,1,T*00",  # two lines in one
    ],
)
def test_malformed_lines(text: str) -> None:
    result = decode_sentence(text, 0.0)
    assert isinstance(result, Rejected)
    assert result.reason is RejectReason.MALFORMED


def test_bad_address_with_valid_checksum_is_malformed() -> None:
    # gp-320fw.log's "$GPN,..." lines, had their checksum been right.
    assert rejected_reason("GPN,00000.0000,E,0,00,0.0,,M,,M,,") is RejectReason.MALFORMED
    assert rejected_reason("gpgga,1") is RejectReason.MALFORMED


# --------------------------------------------------------------------------------------------
# GGA


def test_real_rtk_gga_decodes_to_closed_form_values() -> None:
    fix = decode_sentence(RTK_GGA, 3.25)
    assert isinstance(fix, GgaFix)
    assert fix.talker == "GN"
    assert fix.utc_seconds == pytest.approx(13 * 3600 + 28 * 60 + 19.60, abs=1e-9)
    assert fix.latitude_deg == pytest.approx(41 + 34.49795459 / 60, abs=1e-12)
    assert fix.longitude_deg == pytest.approx(-(93 + 45.03431408 / 60), abs=1e-12)
    assert fix.quality is FixQuality.DGPS
    assert fix.satellites == 10
    assert fix.hdop == pytest.approx(0.9)
    assert fix.altitude_m == pytest.approx(278.161)
    assert fix.geoid_separation_m == pytest.approx(-31.442)
    assert fix.height_m == pytest.approx(278.161 - 31.442)
    assert fix.correction_age_s == pytest.approx(6.6)
    assert fix.station_id == "0133"
    assert fix.received_at == 3.25


@pytest.mark.parametrize(
    ("ns", "ew", "sign_lat", "sign_lon"),
    [("N", "E", 1, 1), ("S", "E", -1, 1), ("N", "W", 1, -1), ("S", "W", -1, -1)],
)
def test_hemispheres(ns: str, ew: str, sign_lat: int, sign_lon: int) -> None:
    fix = decode(gga_body(lat="4530.0000", ns=ns, lon="12015.0000", ew=ew))
    assert isinstance(fix, GgaFix)
    assert fix.latitude_deg == pytest.approx(sign_lat * 45.5)
    assert fix.longitude_deg == pytest.approx(sign_lon * 120.25)


@pytest.mark.parametrize("talker", ["GP", "GN", "GL", "GA", "GB", "BD", "QZ", "HE", "IN", "GI"])
def test_any_talker(talker: str) -> None:
    fix = decode(gga_body(talker=talker))
    assert isinstance(fix, GgaFix)
    assert fix.talker == talker
    heading = decode(f"{talker}HDT,10.0,T")
    assert isinstance(heading, HeadingReading)
    assert heading.talker == talker


@pytest.mark.parametrize("quality", ["", "0"])
def test_no_fix_quality(quality: str) -> None:
    assert rejected_reason(gga_body(quality=quality)) is RejectReason.NO_FIX


def test_hemisphere_no_fix_sentence() -> None:
    # hemi.log before the first fix.
    assert rejected_reason("GPGGA,,,,,,0,,,,M,,M,,") is RejectReason.NO_FIX


@pytest.mark.parametrize("quality", list(FixQuality)[1:])
def test_every_nonzero_quality_is_decoded_with_its_quality(quality: FixQuality) -> None:
    fix = decode(gga_body(quality=str(int(quality))))
    assert isinstance(fix, GgaFix)
    assert fix.quality is quality


def test_quality_out_of_table() -> None:
    assert rejected_reason(gga_body(quality="12")) is RejectReason.OUT_OF_RANGE
    assert rejected_reason(gga_body(quality="A")) is RejectReason.BAD_FIELD


def test_zero_satellites_contradict_a_satellite_fix() -> None:
    # hemi.log: "1,00,3.3" while gpsd and the receiver's own HDT say there is no fix yet.
    assert rejected_reason(gga_body(quality="1", sats="00")) is RejectReason.NO_SATELLITES
    assert rejected_reason(gga_body(quality="4", sats="0")) is RejectReason.NO_SATELLITES
    # Dead reckoning needs no satellite; an empty count is unknown, not zero.
    assert isinstance(decode(gga_body(quality="6", sats="00")), GgaFix)
    unknown = decode(gga_body(quality="2", sats=""))
    assert isinstance(unknown, GgaFix)
    assert unknown.satellites is None


@pytest.mark.parametrize(
    ("lat", "lon"),
    [("0000.0000", "00000.0000"), ("", ""), ("", "01131.0000"), ("4807.0380", "")],
)
def test_zero_or_empty_position_is_never_a_position(lat: str, lon: str) -> None:
    assert rejected_reason(gga_body(lat=lat, lon=lon, quality="1")) is RejectReason.ZERO_POSITION


def test_equator_and_prime_meridian_alone_are_positions() -> None:
    on_equator = decode(gga_body(lat="0000.0000", lon="00130.0000"))
    assert isinstance(on_equator, GgaFix)
    assert on_equator.latitude_deg == 0.0
    on_meridian = decode(gga_body(lat="4500.0000", lon="00000.0000"))
    assert isinstance(on_meridian, GgaFix)
    assert on_meridian.longitude_deg == 0.0


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"lat": "48O7.038"}, RejectReason.BAD_FIELD),  # letter O for zero
        ({"lat": "4860.0000"}, RejectReason.BAD_FIELD),  # minutes = 60
        ({"lon": "01175.0000"}, RejectReason.BAD_FIELD),  # minutes = 75
        ({"lat": "-4807.038"}, RejectReason.BAD_FIELD),  # sign is the hemisphere's job
        ({"lat": "807.038"}, RejectReason.BAD_FIELD),  # degrees need two digits
        ({"lon": "1131.000"}, RejectReason.BAD_FIELD),  # and three for longitude
        ({"ns": "X"}, RejectReason.BAD_FIELD),
        ({"ew": ""}, RejectReason.BAD_FIELD),
        ({"lat": "9100.0000"}, RejectReason.OUT_OF_RANGE),
        ({"lat": "9000.0001"}, RejectReason.OUT_OF_RANGE),
        ({"lon": "18100.0000"}, RejectReason.OUT_OF_RANGE),
        ({"hdop": "-0.5"}, RejectReason.OUT_OF_RANGE),
        ({"hdop": "nan"}, RejectReason.BAD_FIELD),
        ({"hdop": "inf"}, RejectReason.BAD_FIELD),
        ({"alt": "1e3"}, RejectReason.BAD_FIELD),
        ({"alt": "1_0"}, RejectReason.BAD_FIELD),
        ({"alt": "9" * 150}, RejectReason.OUT_OF_RANGE),
        ({"alt": "545.4", "alt_unit": "F"}, RejectReason.BAD_FIELD),
        ({"sep_unit": "ft"}, RejectReason.BAD_FIELD),
        ({"sats": "1a"}, RejectReason.BAD_FIELD),
        ({"sats": "1000"}, RejectReason.OUT_OF_RANGE),
        ({"age": "-1"}, RejectReason.OUT_OF_RANGE),
        ({"time": "12000"}, RejectReason.BAD_FIELD),
        ({"time": "240000.00"}, RejectReason.BAD_FIELD),
        ({"time": "126000.00"}, RejectReason.BAD_FIELD),
        ({"time": "125960.00"}, RejectReason.BAD_FIELD),  # second 60 outside 23:59
        ({"time": "ab0000"}, RejectReason.BAD_FIELD),
        ({"station": "X" * 17}, RejectReason.BAD_FIELD),
    ],
)
def test_gga_field_errors(changes: dict[str, str], reason: RejectReason) -> None:
    assert rejected_reason(gga_body(**changes)) is reason


def test_leap_second_is_the_last_second_of_the_day() -> None:
    fix = decode(gga_body(time="235960.25"))
    assert isinstance(fix, GgaFix)
    assert fix.utc_seconds == pytest.approx(86400.25)
    normal = decode(gga_body(time="235959.75"))
    assert isinstance(normal, GgaFix)
    assert normal.utc_seconds is not None
    assert fix.utc_seconds is not None
    assert fix.utc_seconds > normal.utc_seconds
    assert rejected_reason(gga_body(time="235961.00")) is RejectReason.BAD_FIELD


def test_time_without_fraction_and_empty_time() -> None:
    fix = decode(gga_body(time="214350"))  # Garmin prints whole seconds
    assert isinstance(fix, GgaFix)
    assert fix.utc_seconds == 21 * 3600 + 43 * 60 + 50
    empty = decode(gga_body(time=""))
    assert isinstance(empty, GgaFix)
    assert empty.utc_seconds is None


def test_short_gga_without_age_and_station() -> None:
    # saab-r4.log: "$GPGGA,130711,5012.790800,N,00806.879600,W,2,,,,,,,*6A" has 13 fields.
    fix = decode_sentence("$GPGGA,130711,5012.790800,N,00806.879600,W,2,,,,,,,*6A", 0.0)
    assert isinstance(fix, GgaFix)
    assert fix.quality is FixQuality.DGPS
    assert fix.latitude_deg == pytest.approx(50 + 12.7908 / 60)
    assert fix.longitude_deg == pytest.approx(-(8 + 6.8796 / 60))
    assert (fix.satellites, fix.hdop, fix.altitude_m, fix.height_m) == (None, None, None, None)
    assert fix.station_id is None
    assert rejected_reason(gga_body() + ",extra") is RejectReason.MALFORMED
    assert rejected_reason("GPGGA,120000,4807.038,N,01131.000,E,1,08,0.9") is (
        RejectReason.MALFORMED
    )


def test_height_needs_both_parts() -> None:
    fix = decode(gga_body(sep=""))
    assert isinstance(fix, GgaFix)
    assert fix.altitude_m == pytest.approx(545.4)
    assert fix.height_m is None


# --------------------------------------------------------------------------------------------
# HDT / THS


def test_hdt_heading_and_yaw() -> None:
    reading = decode("GPHDT,274.07,T")
    assert isinstance(reading, HeadingReading)
    assert reading.heading_deg == pytest.approx(274.07)
    assert reading.yaw == pytest.approx(math.pi / 2 - math.radians(274.07) + 2 * math.pi)
    assert reading.source == "HDT"
    assert reading.mode is None
    assert reading.received_at == 7.5


@pytest.mark.parametrize(
    ("heading", "yaw"), [("0", math.pi / 2), ("90", 0.0), ("180", -math.pi / 2), ("270", math.pi)]
)
def test_hdt_cardinal_yaws(heading: str, yaw: float) -> None:
    reading = decode(f"GPHDT,{heading},T")
    assert isinstance(reading, HeadingReading)
    assert reading.yaw == pytest.approx(yaw, abs=1e-12)


def test_empty_hdt_is_no_heading_not_zero() -> None:
    assert rejected_reason("GPHDT,,T") is RejectReason.EMPTY_HEADING
    assert decode_sentence("$GPHDT,,T*1B", 0.0) == Rejected(
        RejectReason.EMPTY_HEADING, "heading field is empty", "GPHDT", 0.0
    )


def test_heading_360_is_north() -> None:
    reading = decode("GPHDT,360.0,T")
    assert isinstance(reading, HeadingReading)
    assert reading.heading_deg == 0.0
    negative_zero = decode("GPHDT,-0.0,T")
    assert isinstance(negative_zero, HeadingReading)
    assert math.copysign(1.0, negative_zero.heading_deg) == 1.0


@pytest.mark.parametrize(
    ("heading", "reason"),
    [
        ("-5", RejectReason.OUT_OF_RANGE),
        ("360.01", RejectReason.OUT_OF_RANGE),
        ("abc", RejectReason.BAD_FIELD),
        ("1e2", RejectReason.BAD_FIELD),
        ("nan", RejectReason.BAD_FIELD),
    ],
)
def test_bad_headings(heading: str, reason: RejectReason) -> None:
    assert rejected_reason(f"GPHDT,{heading},T") is reason
    assert rejected_reason(f"GNTHS,{heading},A") is reason


def test_hdt_reference_must_be_true() -> None:
    assert rejected_reason("GPHDT,12.0,M") is RejectReason.BAD_FIELD
    assert rejected_reason("GPHDT,12.0") is RejectReason.MALFORMED


@pytest.mark.parametrize("mode", ["A", "E", "M", "S"])
def test_ths_modes_are_passed_on(mode: str) -> None:
    reading = decode(f"GNTHS,244.28,{mode}")
    assert isinstance(reading, HeadingReading)
    assert reading.source == "THS"
    assert reading.mode == mode
    assert reading.heading_deg == pytest.approx(244.28)
    assert reading.yaw == pytest.approx(heading_deg_to_yaw(244.28))


def test_ths_invalid_mode() -> None:
    assert rejected_reason("GNTHS,244.28,V") is RejectReason.INVALID_HEADING_MODE
    assert rejected_reason("GNTHS,,V") is RejectReason.INVALID_HEADING_MODE
    assert rejected_reason("GNTHS,,A") is RejectReason.EMPTY_HEADING
    assert rejected_reason("GNTHS,244.28,") is RejectReason.BAD_FIELD
    assert rejected_reason("GNTHS,244.28,X") is RejectReason.BAD_FIELD
    assert rejected_reason("GNTHS,244.28,AA") is RejectReason.BAD_FIELD


# --------------------------------------------------------------------------------------------
# VTG


def test_vtg_speed_from_kmh() -> None:
    reading = decode("GPVTG,054.7,T,034.4,M,005.5,N,010.2,K,A")
    assert isinstance(reading, SpeedReading)
    assert reading.speed_mps == pytest.approx(10.2 / 3.6)
    assert reading.course_deg == pytest.approx(54.7)
    assert reading.mode == "A"


def test_vtg_speed_from_knots_when_they_are_finer_or_alone() -> None:
    # et-332.log: "0.12,N,0.2,K": the knots carry the precision (gpsd reads them too).
    finer = decode("GPVTG,87.21,T,,M,0.12,N,0.2,K")
    assert isinstance(finer, SpeedReading)
    assert finer.speed_mps == pytest.approx(0.12 * 1852 / 3600)
    assert finer.mode is None  # NMEA before 2.3 has no mode field
    alone = decode("GPVTG,3.0,T,,,0.50,N,,,D")  # saab-r4.log
    assert isinstance(alone, SpeedReading)
    assert alone.speed_mps == pytest.approx(0.5 * KNOT_MPS)
    assert alone.mode == "D"


def test_vtg_invalid_and_empty() -> None:
    assert rejected_reason("GPVTG,,T,,M,,N,,K,N") is RejectReason.INVALID_SPEED_MODE
    assert rejected_reason("GPVTG,,T,,M,,N,,K,A") is RejectReason.EMPTY_SPEED
    assert rejected_reason("GPVTG,10,T,,M,-1.0,N,-1.9,K,A") is RejectReason.OUT_OF_RANGE
    assert rejected_reason("GPVTG,400,T,,M,1.0,N,1.9,K,A") is RejectReason.OUT_OF_RANGE
    assert rejected_reason("GPVTG,10,T,,M,1.0,N,x,K,A") is RejectReason.BAD_FIELD
    assert rejected_reason("GPVTG,10,T,,M,x,N,1.85,K,A") is RejectReason.BAD_FIELD
    assert rejected_reason("GPVTG,10,T,,M,1.0,N,1.9,K,Q") is RejectReason.BAD_FIELD
    # the pre-NMEA-2.0 layout without unit letters
    assert rejected_reason("GPVTG,054.7,034.4,005.5,010.2") is RejectReason.MALFORMED
    assert rejected_reason("GPVTG,054.7,034.4,005.5,010.2,1,2,3,4") is RejectReason.BAD_FIELD


def test_vtg_course_optional_and_normalised() -> None:
    no_course = decode("GNVTG,,T,,M,0.013,N,0.025,K,D")  # ublox-zed-f9r.log
    assert isinstance(no_course, SpeedReading)
    assert no_course.course_deg is None
    assert no_course.speed_mps == pytest.approx(0.025 * KMH_MPS)
    north = decode("GPVTG,360.0,T,,M,1.0,N,1.852,K,A")
    assert isinstance(north, SpeedReading)
    assert north.course_deg == 0.0


# --------------------------------------------------------------------------------------------
# Ignored sentences


def test_other_sentences_are_ignored_not_rejected() -> None:
    gsa = decode("GNGSA,A,3,30,11,09,07,05,13,20,,,,,,1.42,0.82,1.17,1")
    assert gsa == Ignored("GSA", "GN", 7.5)
    psti = decode("PSTI,036,003832.000,290322,244.28,2.77,0.00,R")
    assert psti == Ignored("PSTI", "", 7.5)
    garmin = decode("PGRME,15.0,M,45.0,M,25.0,M")
    assert garmin == Ignored("PGRME", "", 7.5)


def test_ignored_counters_are_bounded() -> None:
    receiver = NmeaReceiver()
    names = [f"{a}{b}{c}" for a in "QWX" for b in "ABCDEFGH" for c in "JKLM"]
    for name in names:
        receiver.feed(with_checksum(f"GP{name},1").encode(), 0.0)
    stats = receiver.stats
    ignored = {k: v for k, v in stats.items() if k.startswith("ignored.")}
    assert len(ignored) <= 65
    assert sum(ignored.values()) == len(names)
    assert ignored["ignored.OTHER"] == len(names) - 64


# --------------------------------------------------------------------------------------------
# Framing


def test_receiver_decodes_a_stream_and_counts() -> None:
    stream = (
        with_checksum(gga_body())
        + with_checksum("GPHDT,10.0,T")
        + "$GPHDT,,T*1B\r\n"
        + "$GPHDT,10.0,T*00\r\n"
        + with_checksum("GPVTG,10.0,T,,M,1.0,N,1.852,K,A")
        + with_checksum("GPZDA,1")
    ).encode()
    events, receiver = feed_all(stream)
    assert [type(e) for e in events] == [GgaFix, HeadingReading, SpeedReading]
    stats = receiver.stats
    assert stats["accepted.GGA"] == 1
    assert stats["accepted.HDT"] == 1
    assert stats["accepted.VTG"] == 1
    assert stats["rejected.EMPTY_HEADING"] == 1
    assert stats["rejected.BAD_CHECKSUM"] == 1
    assert stats["ignored.ZDA"] == 1
    assert stats["lines"] == 6
    assert stats["bytes_discarded"] == 0
    assert isinstance(receiver.last_rejected, Rejected)
    assert receiver.last_rejected.reason is RejectReason.BAD_CHECKSUM


def test_stats_is_a_read_only_snapshot() -> None:
    receiver = NmeaReceiver()
    snapshot = receiver.stats
    with pytest.raises(TypeError):
        snapshot["lines"] = 5  # type: ignore[index]  # read-only on purpose
    receiver.feed(with_checksum("GPHDT,1,T").encode(), 0.0)
    assert snapshot["accepted.HDT"] == 0
    assert receiver.stats["accepted.HDT"] == 1


def test_glued_sentences_lose_the_broken_first_only() -> None:
    # triton400.log line 19
    gll = with_checksum("GPGLL,2638.1728,N,08011.3893,W,030131.000,A,A")
    hdt = with_checksum("GPHDT,1.5,T")
    events, receiver = feed_all(f"$GPGGA,030130{gll}$GPGGA,0301{hdt}".encode())
    assert len(events) == 1
    assert isinstance(events[0], HeadingReading)
    assert receiver.stats["rejected.MALFORMED"] == 2
    assert receiver.stats["ignored.GLL"] == 1


def test_complete_sentence_glued_to_the_next_is_kept() -> None:
    # gp-320fw.log: "$GPGSA,A,1,,,,,,,,,,,,,,,*1E$GPRMC,..." -- only the CR LF was lost.
    first = with_checksum("GPHDT,1.5,T").rstrip("\r\n")
    events, _ = feed_all((first + with_checksum("GPHDT,2.5,T")).encode())
    assert [e.heading_deg for e in events if isinstance(e, HeadingReading)] == [1.5, 2.5]


def test_binary_noise_between_and_inside_sentences() -> None:
    hdt = with_checksum("GPHDT,1.5,T").encode()
    ubx = bytes([0xB5, 0x62, 0x01, 0x07, 0x5C, 0x00]) + bytes(range(256)) + b"\x00" * 40
    escapes = b"\x1b[H\x1b[J" * 3
    nul_broken = b"$GPRMC,000346.03,A,4808" + b"\x00" * 12 + b"        \r\n"
    et332 = b"$GPGSA,A,3,26,15,1.9,1.3,1.4*3" + escapes + b"3\r\n"
    stream = ubx + hdt + escapes + hdt + nul_broken + hdt + et332 + ubx + hdt
    events, receiver = feed_all(stream)
    assert [e.heading_deg for e in events if isinstance(e, HeadingReading)] == [1.5] * 4
    # ubx's "$%&'()...~" run is framed (and rejected at 0x7f), the rest of it is skipped;
    # the RMC is cut by its NULs, the GSA by the escape inside its checksum.
    assert receiver.stats["rejected.MALFORMED"] == 2 + 2
    framed = len(bytes(range(0x24, 0x7F)))
    skipped_ubx = len(ubx) - framed - 2  # CR and LF are terminators, not discards
    skipped_rmc_tail = 12 + 8
    skipped_gsa_tail = len(escapes) + 1
    assert receiver.stats["bytes_discarded"] == (
        2 * skipped_ubx + len(escapes) + skipped_rmc_tail + skipped_gsa_tail
    )


def test_overlong_line_is_discarded_without_growing_memory() -> None:
    receiver = NmeaReceiver()
    receiver.feed(b"$GPGGA,", 0.0)
    for _ in range(100):
        receiver.feed(b"A" * 1000, 0.0)
        # White-box: the line buffer is what the bound is about.
        assert len(receiver._buf) <= receiver.max_line_length
    events = receiver.feed(with_checksum("GPHDT,3.0,T").encode(), 1.0)
    assert len(events) == 1
    stats = receiver.stats
    assert stats["rejected.TOO_LONG"] == 1
    assert stats["bytes_discarded"] == 7 + 100_000


def test_line_length_limit_is_configurable() -> None:
    long_body = "PABCD," + "1," * 60  # 127 characters: proprietary sentences run long
    sentence = with_checksum(long_body).encode()
    _, default = feed_all(sentence)
    assert default.stats["ignored.PABCD"] == 1
    _, strict = feed_all(sentence, max_line_length=82)
    assert strict.stats["rejected.TOO_LONG"] == 1
    exact = with_checksum("GPHDT,1.000,T")
    _, tight = feed_all(exact.encode(), max_line_length=len(exact) - 2)
    assert tight.stats["accepted.HDT"] == 1
    _, tighter = feed_all(exact.encode(), max_line_length=len(exact) - 3)
    assert tighter.stats["rejected.TOO_LONG"] == 1


@pytest.mark.parametrize("bad", [0, 15, -1, True, 2.5, "200"])
def test_invalid_line_length_limit(bad: object) -> None:
    with pytest.raises(NmeaFormatError) as info:
        NmeaReceiver(max_line_length=bad)  # type: ignore[arg-type]  # bad types on purpose
    assert isinstance(info.value, ImplementdError)
    assert isinstance(info.value, ValueError)


def test_received_at_is_the_time_of_the_chunk_with_the_last_byte() -> None:
    receiver = NmeaReceiver()
    data = with_checksum("GPHDT,1.5,T").encode()
    assert receiver.feed(data[:5], 10.0) == []
    assert receiver.feed(data[5:-2], 11.0) == []
    (event,) = receiver.feed(data[-2:], 12.0)
    assert event.received_at == 12.0


def test_flush_decides_the_pending_line() -> None:
    receiver = NmeaReceiver()
    complete = with_checksum("GPHDT,1.5,T").rstrip("\r\n").encode()
    assert receiver.feed(complete, 1.0) == []
    (event,) = receiver.flush(2.0)
    assert event.received_at == 2.0
    receiver.feed(b"$GPGGA,012530.562,4131.7353,N,09336.8150,W,0,00,50.", 3.0)
    assert receiver.flush(4.0) == []
    assert receiver.stats["rejected.MALFORMED"] == 1
    assert receiver.flush(5.0) == []
    assert receiver.stats["lines"] == 2


def test_lf_only_and_cr_only_terminators() -> None:
    body = "GPHDT,1.5,T"
    text = with_checksum(body).rstrip("\r\n")
    events, _ = feed_all(f"{text}\n{text}\r{text}\r\n\r\n\n{text}\n".encode())
    assert len(events) == 4


def test_only_dollar_starts_a_sentence() -> None:
    aivdm = "!AIVDM,1,1,,B,13aGhtw0R<OJf=6LgQ?Ad1FF05`L,0*24\r\n"  # saab-r4.log
    events, receiver = feed_all(aivdm.encode())
    assert events == []
    assert receiver.stats["lines"] == 0
    assert receiver.stats["bytes_discarded"] == len(aivdm) - 2


# --------------------------------------------------------------------------------------------
# Properties


def _check_ranges(event: NmeaEvent) -> None:
    if isinstance(event, GgaFix):
        assert -90.0 <= event.latitude_deg <= 90.0
        assert -180.0 <= event.longitude_deg <= 180.0
        assert (event.latitude_deg, event.longitude_deg) != (0.0, 0.0)
        assert event.quality is not FixQuality.INVALID
        assert event.utc_seconds is None or 0.0 <= event.utc_seconds < 86401.0
        assert event.altitude_m is None or (
            ALTITUDE_RANGE_M[0] <= event.altitude_m <= ALTITUDE_RANGE_M[1]
        )
        assert event.geoid_separation_m is None or (
            GEOID_SEPARATION_RANGE_M[0] <= event.geoid_separation_m <= GEOID_SEPARATION_RANGE_M[1]
        )
        assert event.hdop is None or 0.0 <= event.hdop <= HDOP_MAX
        assert event.correction_age_s is None or 0.0 <= event.correction_age_s <= (
            CORRECTION_AGE_MAX_S
        )
        assert event.satellites is None or 0 <= event.satellites <= SATELLITES_MAX
        height = event.height_m
        assert height is None or math.isfinite(height)
    elif isinstance(event, HeadingReading):
        assert 0.0 <= event.heading_deg < 360.0
        assert -math.pi < event.yaw <= math.pi
        assert event.source in ("HDT", "THS")
        assert event.mode in (None, "A", "E", "M", "S")
    else:
        assert isinstance(event, SpeedReading)
        assert 0.0 <= event.speed_mps <= SPEED_MAX_MPS
        assert event.course_deg is None or 0.0 <= event.course_deg < 360.0


# Bytes biased towards NMEA-looking content, so the decoders are reached, not only the framer.
_nmea_alphabet = st.sampled_from(
    [b"$", b"\r\n", b",", b"*", b".", b"-", b"GPGGA", b"GNHDT", b"GNTHS", b"GPVTG", b"T", b"N"]
    + [bytes([c]) for c in b"0123456789ABCDEFKMSVWE"]
)
_nmea_bytes = st.lists(st.one_of(_nmea_alphabet, st.binary(max_size=4)), max_size=80).map(b"".join)


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.binary(max_size=600), _nmea_bytes), st.integers(min_value=16, max_value=300))
def test_arbitrary_bytes_never_raise(data: bytes, max_line: int) -> None:
    receiver = NmeaReceiver(max_line_length=max_line)
    events = receiver.feed(data, 0.0) + receiver.flush(1.0)
    for event in events:
        _check_ranges(event)
    stats = receiver.stats
    assert all(v >= 0 for v in stats.values())
    assert stats["bytes_discarded"] <= len(data)


_printable = st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=100)


@given(st.text(max_size=120), _printable, st.sampled_from(["GPGGA", "GPHDT", "GNTHS", "GPVTG"]))
def test_decode_sentence_never_raises(text: str, fields: str, address: str) -> None:
    body = address + "," + fields.replace("$", "").replace("*", "")
    for candidate in (text, "$" + text, line(body)):
        result = decode_sentence(candidate, 0.0)
        if isinstance(result, GgaFix | HeadingReading | SpeedReading):
            _check_ranges(result)


_lat = st.floats(min_value=-90.0, max_value=90.0, allow_nan=False)
_lon = st.floats(min_value=-180.0, max_value=180.0, allow_nan=False)
_utc = st.floats(min_value=0.0, max_value=86400.99, allow_nan=False)
_quality = st.sampled_from([q for q in FixQuality if q is not FixQuality.INVALID])


@st.composite
def _gga_sentences(draw: st.DrawFn) -> tuple[str, dict[str, object]]:
    values: dict[str, Any] = {
        "utc_seconds": draw(st.one_of(st.none(), _utc)),
        "quality": draw(_quality),
        "satellites": draw(st.one_of(st.none(), st.integers(min_value=4, max_value=99))),
        "hdop": draw(st.one_of(st.none(), st.floats(min_value=0.0, max_value=99.0))),
        "altitude_m": draw(st.one_of(st.none(), st.floats(min_value=-400.0, max_value=9000.0))),
        "geoid_separation_m": draw(
            st.one_of(st.none(), st.floats(min_value=-110.0, max_value=90.0))
        ),
        "correction_age_s": draw(st.one_of(st.none(), st.floats(min_value=0.0, max_value=999.0))),
        "station_id": draw(st.one_of(st.none(), st.from_regex(r"[0-9]{4}", fullmatch=True))),
        "talker": draw(st.sampled_from(["GP", "GN", "GL", "GA", "GB", "BD"])),
    }
    lat, lon = draw(_lat), draw(_lon)
    if abs(lat) < 1e-6 and abs(lon) < 1e-6:  # would print as the zero-filled position
        lat = 1.0
    values["latitude_deg"], values["longitude_deg"] = lat, lon
    return format_gga(**values), values


@given(_gga_sentences())
def test_gga_round_trip(case: tuple[str, dict[str, object]]) -> None:
    sentence, values = case
    assert sentence.startswith("$")
    assert sentence.endswith("\r\n")
    (fix,) = NmeaReceiver().feed(sentence.encode(), 5.0)
    assert isinstance(fix, GgaFix)
    assert fix.latitude_deg == pytest.approx(values["latitude_deg"], abs=1e-9)
    assert fix.longitude_deg == pytest.approx(values["longitude_deg"], abs=1e-9)
    assert fix.quality == values["quality"]
    assert fix.satellites == values["satellites"]
    assert fix.talker == values["talker"]
    assert fix.station_id == values["station_id"]
    for name, attr, tol in [
        ("utc_seconds", fix.utc_seconds, 0.005),
        ("hdop", fix.hdop, 0.005),
        ("altitude_m", fix.altitude_m, 5e-5),
        ("geoid_separation_m", fix.geoid_separation_m, 5e-5),
        ("correction_age_s", fix.correction_age_s, 0.05),
    ]:
        expected = values[name]
        if expected is None:
            assert attr is None, name
        else:
            # tol is half the last printed digit; 1e-9 more for the float arithmetic at an exact
            # half (0.125 printed as "0.12": |0.12 - 0.125| is 0.005000000000000004)
            assert attr == pytest.approx(expected, abs=tol + 1e-9), name
    assert fix.received_at == 5.0
    assert len(sentence) - 2 <= DEFAULT_MAX_LINE_LENGTH


def test_format_gga_carries_rounded_minutes_into_degrees() -> None:
    sentence = format_gga(latitude_deg=10.99999999999, longitude_deg=-0.5, utc_seconds=86399.999)
    assert ",1100.0000000,N," in sentence
    assert ",00030.0000000,W," in sentence
    assert sentence.startswith("$GPGGA,235959.99,")
    leap = format_gga(latitude_deg=1.0, longitude_deg=1.0, utc_seconds=86400.5)
    assert leap.startswith("$GPGGA,235960.50,")


@given(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False), st.sampled_from(["GP", "HE"]))
def test_hdt_and_ths_round_trip(heading: float, talker: str) -> None:
    expected = heading % 360.0
    for sentence in (format_hdt(heading, talker=talker), format_ths(heading, talker=talker)):
        (reading,) = NmeaReceiver().feed(sentence.encode(), 0.0)
        assert isinstance(reading, HeadingReading)
        # compare on the circle: 359.9996 may be written as 0.000
        diff = (reading.heading_deg - expected + 180.0) % 360.0 - 180.0
        assert abs(diff) <= 0.0005 + 1e-9
        assert reading.talker == talker


@given(
    st.floats(min_value=0.0, max_value=SPEED_MAX_MPS, allow_nan=False),
    st.one_of(st.none(), st.floats(min_value=0.0, max_value=359.99)),
    st.sampled_from([None, "A", "D", "R", "F"]),
)
def test_vtg_round_trip(speed: float, course: float | None, mode: str | None) -> None:
    (reading,) = NmeaReceiver().feed(format_vtg(speed, course, mode=mode).encode(), 0.0)
    assert isinstance(reading, SpeedReading)
    assert reading.speed_mps == pytest.approx(speed, abs=0.00005 * KMH_MPS + 1e-12)
    if course is None:
        assert reading.course_deg is None
    else:
        assert reading.course_deg is not None
        diff = (reading.course_deg - course + 180.0) % 360.0 - 180.0
        assert abs(diff) <= 0.005 + 1e-9
    assert reading.mode == mode


@st.composite
def _valid_lines(draw: st.DrawFn) -> str:
    kind = draw(st.sampled_from(["gga", "hdt", "ths", "vtg"]))
    if kind == "gga":
        return draw(_gga_sentences())[0]
    heading = draw(st.floats(min_value=0.0, max_value=359.0))
    if kind == "hdt":
        return format_hdt(heading)
    if kind == "ths":
        return format_ths(heading, mode=draw(st.sampled_from("AEMS")))
    return format_vtg(draw(st.floats(min_value=0.0, max_value=50.0)), heading)


_garbage = st.binary(max_size=40).map(
    lambda b: b.replace(b"$", b"").replace(b"\r", b"").replace(b"\n", b"")
)


@settings(max_examples=150)
@given(st.lists(st.tuples(_garbage, _valid_lines()), min_size=1, max_size=8), _garbage, st.data())
def test_valid_sentences_survive_noise_and_any_chunking(
    items: list[tuple[bytes, str]], tail: bytes, data: st.DataObject
) -> None:
    stream = b"".join(noise + sentence.encode() for noise, sentence in items) + tail
    events, reference = feed_all(stream)
    assert len(events) == len(items)
    for event, (_, sentence) in zip(events, items, strict=True):
        assert event == decode_sentence(sentence, event.received_at)
    # The same stream cut anywhere gives the same events and counters.
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    receiver = NmeaReceiver()
    chunked: list[NmeaEvent] = []
    for start, end in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        chunked += receiver.feed(stream[start:end], 1.0)
    chunked += receiver.flush(2.0)
    assert chunked == events
    assert receiver.stats == reference.stats


# --------------------------------------------------------------------------------------------
# Writers' errors


@pytest.mark.parametrize(
    "call",
    [
        lambda: with_checksum("GP$HDT"),
        lambda: with_checksum("GPHDT*"),
        lambda: with_checksum(""),
        lambda: with_checksum("GPHDT,\n"),
        lambda: format_hdt(math.nan),
        lambda: format_hdt(1.0, talker="gps"),
        lambda: format_ths(1.0, mode="X"),
        lambda: format_vtg(-1.0, 0.0),
        lambda: format_vtg(1.0, math.inf),
        lambda: format_vtg(1.0, 0.0, mode="N2"),
        lambda: format_gga(latitude_deg=91.0, longitude_deg=0.0, utc_seconds=0.0),
        lambda: format_gga(latitude_deg=0.0, longitude_deg=180.5, utc_seconds=0.0),
        lambda: format_gga(latitude_deg=0.0, longitude_deg=1.0, utc_seconds=86401.0),
        lambda: format_gga(latitude_deg=0.0, longitude_deg=1.0, utc_seconds=-1.0),
        lambda: format_gga(latitude_deg=0.0, longitude_deg=1.0, utc_seconds=0.0, quality=10),
        lambda: format_gga(latitude_deg=0.0, longitude_deg=1.0, utc_seconds=0.0, hdop=-1.0),
        lambda: format_gga(latitude_deg=0.0, longitude_deg=1.0, utc_seconds=0.0, station_id="a,b"),
        lambda: format_gga(latitude_deg=0.0, longitude_deg=1.0, utc_seconds=0.0, satellites=100),
        lambda: format_gga(latitude_deg=0.0, longitude_deg=1.0, utc_seconds=0.0, decimals=11),
    ],
)
def test_writers_reject_bad_values(call: Callable[[], object]) -> None:
    with pytest.raises(NmeaFormatError):
        call()


# --------------------------------------------------------------------------------------------
# UTF-16 text: each line is "$" then NUL; counted, never raised, the same however it is cut


@settings(max_examples=60, deadline=None)
@given(
    headings=st.lists(st.floats(0.0, 359.99, allow_nan=False), min_size=1, max_size=8),
    big_endian=st.booleans(),
    data=st.data(),
)
def test_utf16_text_is_counted_line_by_line_however_it_is_cut(
    headings: list[float], big_endian: bool, data: st.DataObject
) -> None:
    text = "".join(with_checksum(f"GPHDT,{h:.2f},T") for h in headings)
    stream = text.encode("utf-16-be" if big_endian else "utf-16")
    events, whole = feed_all(stream)
    assert events == []
    assert whole.stats["nul_after_dollar"] == len(headings)
    assert whole.stats["rejected.MALFORMED"] == len(headings)
    assert whole.last_rejected is not None
    assert whole.last_rejected.detail == UTF16_HINT
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    chunked = NmeaReceiver()
    for start, end in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        assert chunked.feed(stream[start:end], 1.0) == []
    assert chunked.flush(2.0) == []
    assert chunked.stats == whole.stats


def test_nul_after_dollar_counts_that_pattern_only() -> None:
    sentence = with_checksum("GPHDT,274.07,T").encode()
    for tail, count in ((b"", 0), (b"$GP\x00", 0), (b"\x00\x00", 0), (b"$\x00", 1)):
        events, receiver = feed_all(sentence + tail)
        assert len(events) == 1
        assert receiver.stats["nul_after_dollar"] == count, tail
