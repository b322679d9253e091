"""Tests for implementd.cli.gnss against real captures, with gpsd's decoding as the oracle.

The captures (tests/data/captures/nmea, README there; gpsd logs BSD-2, ROS nmea_navsat_driver
log BSD-3, licence files beside them) are read in place. Each gpsd ``.log`` has a ``.chk``
beside it: gpsd's own output for the log, in which every sentence gpsd framed and
checksum-verified is echoed, followed by the JSON reports (TPV, SKY, ATT...) it emitted after
processing that sentence. The chk is therefore an independent oracle both for framing (which
sentences are good) and for the decoded values.

Where gpsd and this decoder legitimately disagree, the rule that explains it is written out in
the test that allows it (never a silent tolerance):

* gpsd builds fixes from RMC and GLL too; we use only GGA for position (RMC has no quality, no
  altitude, no satellite count). gpsd epochs without an accepted GGA of ours must have no
  checksum-valid GGA at that time at all (firefly-II: every GGA has a bad checksum; triton400:
  the GGA of 03:01:30 is glued to a GLL).
* gpsd reports a GGA quality 8 (simulator) epoch as "status 8" and, after the first one, mode 1
  (no fix). We pass the fix on as FixQuality.SIMULATION for the supervisor to refuse.
* gpsd reports at the end of a cycle it has to learn first: ublox-zed-f9r's first epoch gets no
  TPV at all.
* gpsd reads VTG speed from knots; we read km/h unless knots has more decimals. Both are the
  same speed rounded to the printed resolution of the two fields (hemi.log: 0.04 kn / 0.07 km/h).
* gpsd does not decode THS (no ATT follows a GNTHS echo); skytraq's THS is checked against the
  ATT heading that gpsd decodes from the proprietary $PSTI,036 of the same epoch.
"""

from __future__ import annotations

import argparse
import io
import json
import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from implementd.cli.gnss import (
    EXIT_OK,
    EXIT_UNREADABLE,
    add_arguments,
    add_decode_arguments,
    decode,
)
from implementd.protocol.nmea import RejectReason, format_gga, format_hdt, with_checksum

CAPTURES = Path(__file__).resolve().parent / "data" / "captures"
NMEA_DIR = CAPTURES / "nmea"
LOGS = sorted(p.relative_to(NMEA_DIR).as_posix() for p in NMEA_DIR.glob("**/*.log"))
CHECKED = [
    name for name in LOGS if (NMEA_DIR / "gpsd-expected" / f"{Path(name).name}.chk").is_file()
]

POSITION_TOL_DEG = 1e-9  # gpsd prints lat/lon with 9 decimals
ALTITUDE_TOL_M = 5e-4 + 1e-9  # and altitudes with 4
HEADING_TOL_DEG = 5e-4 + 1e-9  # and ATT headings with 3
# TPV status gpsd derives from the GGA quality (gpsd_json.c STATUS_*); plain GPS prints none.
GPSD_STATUS = {"GPS": None, "DGPS": 2, "RTK_FIXED": 3, "RTK_FLOAT": 4, "SIMULATION": 8}


@pytest.fixture(scope="module")
def corpus() -> Path:
    assert LOGS, f"no NMEA captures in {NMEA_DIR}"
    return NMEA_DIR


@pytest.fixture(scope="module")
def decoded(corpus: Path) -> dict[str, list[dict[str, Any]]]:
    """decode() over every log at once, NMEA only; records grouped by log (relative name).

    The UBX side of the same logs (``--protocol auto/ubx``) is tested in test_ubx_capture.py.
    """
    out = io.StringIO()
    err = io.StringIO()
    status = decode([corpus / name for name in LOGS], out, err=err, protocol="nmea")
    assert status == EXIT_OK, err.getvalue()
    assert err.getvalue() == ""
    grouped: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for text in out.getvalue().splitlines():
        record = json.loads(text)
        grouped[Path(record["file"]).relative_to(corpus).as_posix()].append(record)
    return grouped


def _records(
    decoded: dict[str, list[dict[str, Any]]], name: str, kind: str
) -> list[dict[str, Any]]:
    return [r for r in decoded[name] if r["type"] == kind]


def _summary(decoded: dict[str, list[dict[str, Any]]], name: str) -> dict[str, Any]:
    (summary,) = _records(decoded, name, "summary")
    return summary


# --------------------------------------------------------------------------------------------
# The gpsd oracle


@dataclass
class Echo:
    sentence: str
    reports: list[dict[str, Any]] = field(default_factory=list)

    @property
    def kind(self) -> str:
        return self.sentence[3:6] if self.sentence.startswith("$") else ""


def _parse_chk(path: Path) -> list[Echo]:
    echoes: list[Echo] = [Echo("")]  # reports before the first echo
    for raw in path.read_bytes().split(b"\n"):
        text = raw.rstrip(b"\r")
        if text.startswith(b"{"):
            echoes[-1].reports.append(json.loads(text))
        elif text.startswith((b"$", b"!")):
            echoes.append(Echo(text.decode("ascii")))
        else:
            assert not text.strip(), f"{path.name}: unexpected chk line {text[:60]!r}"
    return echoes


def _seconds_of_day(hhmmss: str) -> float:
    return round(int(hhmmss[0:2]) * 3600 + int(hhmmss[2:4]) * 60 + float(hhmmss[4:]), 3)


def _tpv_time(report: dict[str, Any]) -> float | None:
    if "time" not in report:
        return None
    match = re.search(r"T(\d\d):(\d\d):(\d\d(?:\.\d+)?)Z", report["time"])
    assert match is not None, report["time"]
    return _seconds_of_day(match[1] + match[2] + match[3])


@dataclass
class Oracle:
    log: bytes
    echoes: list[Echo]
    tpvs: dict[float, list[dict[str, Any]]]  # every TPV by epoch time
    fixes: dict[float, list[dict[str, Any]]]  # TPVs with mode >= 2 and a position
    gga_times: set[float]  # epochs of GGA sentences gpsd accepted that are in the log
    statuses: set[int | None]  # the status of every TPV, timed or not

    def echoes_of(self, sentence: str) -> list[Echo]:
        return [e for e in self.echoes if e.sentence == sentence]


def _oracle(corpus: Path, name: str) -> Oracle:
    log = (corpus / name).read_bytes()
    echoes = _parse_chk(corpus / "gpsd-expected" / f"{Path(name).name}.chk")
    tpvs: dict[float, list[dict[str, Any]]] = defaultdict(list)
    fixes: dict[float, list[dict[str, Any]]] = defaultdict(list)
    gga_times: set[float] = set()
    statuses: set[int | None] = set()
    for echo in echoes:
        # gpsd also writes pseudo-NMEA of its own (from UBX); keep what the receiver sent.
        in_log = echo.sentence.encode() in log
        gga_time = None
        if echo.kind == "GGA" and in_log and echo.sentence.split(",")[1]:
            gga_time = _seconds_of_day(echo.sentence.split(",")[1])
            gga_times.add(gga_time)
        for report in echo.reports:
            if report["class"] != "TPV":
                continue
            statuses.add(report.get("status"))
            # A TPV before the first date (RMC/ZDA) has no time: it is the GGA's own epoch.
            when = _tpv_time(report)
            when = gga_time if when is None else when
            if when is None:
                continue
            tpvs[when].append(report)
            if report.get("mode", 0) >= 2 and "lat" in report:
                fixes[when].append(report)
    return Oracle(log, echoes, dict(tpvs), dict(fixes), gga_times, statuses)


def _sentence_of(record: dict[str, Any], log: bytes) -> str:
    """The last sentence on the physical line where the record's sentence ended."""
    line_no: int = record["line"]
    text = log.split(b"\n")[line_no - 1].rstrip(b"\r").decode("ascii", "replace")
    return text[text.rfind("$") :]


# --------------------------------------------------------------------------------------------
# Every log


@pytest.mark.parametrize("name", LOGS or ["<missing>"])
def test_every_log_decodes_within_documented_ranges(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path, name: str
) -> None:
    records = decoded[name]
    summary = _summary(decoded, name)
    assert records[-1] is summary
    assert summary["bytes"] == (corpus / name).stat().st_size
    assert set(summary["rejected"]) == {r.value for r in RejectReason}
    for record in records[:-1]:
        assert record["file"] == str(corpus / name)
        kind = record["source"]
        if record["type"] == "fix":
            assert -90.0 <= record["lat"] <= 90.0
            assert -180.0 <= record["lon"] <= 180.0
            assert (record["lat"], record["lon"]) != (0.0, 0.0)
            assert 1 <= record["quality"] <= 9
        elif record["type"] == "heading":
            assert 0.0 <= record["heading_deg"] < 360.0
        else:
            assert record["speed_mps"] >= 0.0
        # each record's sentence is on the line it names
        sentence = _sentence_of(record, (corpus / name).read_bytes())
        assert sentence[3:6] == kind, (record, sentence)
    counted = {t: sum(1 for r in records[:-1] if r["source"] == t) for t in summary["accepted"]}
    assert counted == summary["accepted"]
    assert set(summary["accepted"]) == {"GGA", "HDT", "THS", "VTG", "RMC", "AVR", "HRP"}


@pytest.mark.parametrize("name", CHECKED or ["<missing>"])
def test_fix_epochs_and_positions_agree_with_gpsd(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path, name: str
) -> None:
    oracle = _oracle(corpus, name)
    fixes = _records(decoded, name, "fix")
    ours = {round(f["utc"], 3): f for f in fixes}
    assert len(ours) == len(fixes), "two fixes with one time"
    first = min(ours) if ours else None

    for when in sorted(ours.keys() & oracle.fixes.keys()):
        fix = ours[when]
        for tpv in oracle.fixes[when]:
            assert abs(tpv["lat"] - fix["lat"]) <= POSITION_TOL_DEG, (when, tpv, fix)
            assert abs(tpv["lon"] - fix["lon"]) <= POSITION_TOL_DEG, (when, tpv, fix)
            if "altMSL" in tpv and fix["alt"] is not None:
                assert abs(tpv["altMSL"] - fix["alt"]) <= ALTITUDE_TOL_M, (when, tpv, fix)
            assert tpv.get("status") == GPSD_STATUS[fix["quality_name"]], (when, tpv, fix)

    unexplained_ours = []
    for when in sorted(ours.keys() - oracle.fixes.keys()):
        tpvs = oracle.tpvs.get(when, [])
        if ours[when]["quality_name"] == "SIMULATION":
            # gpsd: status 8 (simulator) and mode 1 in untimed TPVs (its RMC says V), ours:
            # FixQuality.SIMULATION for the supervisor to refuse.
            assert oracle.statuses - {None} == {8}, oracle.statuses
        elif when == first and not tpvs:
            pass  # gpsd emits nothing for the first cycle while it learns the cycle's end
        else:
            unexplained_ours.append(when)
    assert unexplained_ours == [], "fixes gpsd does not have"

    # gpsd epochs we lack must have no checksum-valid GGA at all: gpsd took them from RMC/GLL.
    missed = sorted((oracle.fixes.keys() - ours.keys()) & oracle.gga_times)
    assert missed == [], "gpsd accepted a GGA fix that we rejected"


@pytest.mark.parametrize("name", CHECKED or ["<missing>"])
def test_every_accepted_sentence_was_accepted_by_gpsd(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path, name: str
) -> None:
    oracle = _oracle(corpus, name)
    echoed = {e.sentence for e in oracle.echoes}
    for record in decoded[name][:-1]:
        sentence = _sentence_of(record, oracle.log)
        assert sentence in echoed, (record, sentence)


@pytest.mark.parametrize("name", CHECKED or ["<missing>"])
def test_headings_agree_with_gpsd_att(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path, name: str
) -> None:
    oracle = _oracle(corpus, name)
    headings = _records(decoded, name, "heading")
    compared = 0
    for record in headings:
        for echo in oracle.echoes_of(_sentence_of(record, oracle.log)):
            for report in echo.reports:
                if report["class"] == "ATT" and "heading" in report:
                    assert abs(report["heading"] - record["heading_deg"]) <= HEADING_TOL_DEG
                    compared += 1
    # every gpsd ATT that follows an HDT echo was compared with one of ours
    att_after_hdt = sum(
        1
        for e in oracle.echoes
        if e.kind == "HDT" and e.sentence.encode() in oracle.log
        for r in e.reports
        if r["class"] == "ATT" and "heading" in r
    )
    hdt_sentences = {_sentence_of(r, oracle.log) for r in headings if r["source"] == "HDT"}
    att_after_ours = sum(
        1
        for e in oracle.echoes
        if e.sentence in hdt_sentences
        for r in e.reports
        if r["class"] == "ATT" and "heading" in r
    )
    assert att_after_ours == att_after_hdt
    assert compared >= att_after_hdt


@pytest.mark.parametrize("name", CHECKED or ["<missing>"])
def test_vtg_speeds_agree_with_gpsd_within_field_resolution(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path, name: str
) -> None:
    oracle = _oracle(corpus, name)
    for record in _records(decoded, name, "speed"):
        sentence = _sentence_of(record, oracle.log)
        fields = sentence.split("*")[0].split(",")
        knots, kmh = fields[5], fields[7]
        # gpsd reads knots, we may read km/h: both round the same speed to their printed digits
        tol = 0.0005 + 1e-9
        for text, unit in ((knots, 1852.0 / 3600.0), (kmh, 1.0 / 3.6)):
            if "." in text:
                tol += 0.5 * 10.0 ** -(len(text) - text.index(".") - 1) * unit
            elif text:
                tol += 0.5 * unit
        for echo in oracle.echoes_of(sentence):
            for report in echo.reports:
                if report["class"] == "TPV" and "speed" in report:
                    assert abs(report["speed"] - record["speed_mps"]) <= tol, (sentence, report)


# --------------------------------------------------------------------------------------------
# What each capture is in the corpus for (README)


def _log(corpus: Path, name: str) -> bytes:
    return (corpus / name).read_bytes()


def test_firefly_bad_checksums_give_no_fix(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path
) -> None:
    name = "gpsd/firefly-II.log"
    summary = _summary(decoded, name)
    assert _records(decoded, name, "fix") == []
    assert summary["rejected"]["BAD_CHECKSUM"] == _log(corpus, name).count(b"$GPGGA")
    # ... while gpsd, which also reads RMC, has a fix every epoch (see the module docstring)
    assert len(_oracle(corpus, name).fixes) == _log(corpus, name).count(b"$GPRMC")


def test_hemisphere_empty_hdt_is_no_heading(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path
) -> None:
    name = "gpsd/hemi.log"
    log = _log(corpus, name)
    empty = log.count(b"$GPHDT,,T*")
    assert (empty, log.count(b"$GPHDT")) == (211, 215)  # the README's numbers, checked
    headings = _records(decoded, name, "heading")
    assert len(headings) == 4
    assert _summary(decoded, name)["rejected"]["EMPTY_HEADING"] == empty
    att = [
        r["heading"] for e in _oracle(corpus, name).echoes for r in e.reports if r["class"] == "ATT"
    ]
    assert [h["heading_deg"] for h in headings] == pytest.approx(att, abs=HEADING_TOL_DEG)


def test_hemisphere_no_satellite_fixes_are_refused_like_gpsd(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path
) -> None:
    name = "gpsd/hemi.log"
    sats_zero = len(
        re.findall(rb"\$GPGGA,[^,]*,[^,]+,[NS],[^,]+,[EW],[1-5],00,", _log(corpus, name))
    )
    assert sats_zero > 0
    assert _summary(decoded, name)["rejected"]["NO_SATELLITES"] == sats_zero
    assert all(f["sats"] for f in _records(decoded, name, "fix"))


def test_skytraq_ths_and_hdt_with_rtk_float(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path
) -> None:
    name = "gpsd/skytraq-PX1172RH_DS.log"
    log = _log(corpus, name)
    headings = _records(decoded, name, "heading")
    ths = [h["heading_deg"] for h in headings if h["source"] == "THS"]
    hdt = [h["heading_deg"] for h in headings if h["source"] == "HDT"]
    assert len(ths) == log.count(b"$GNTHS") > 0
    assert len(hdt) == log.count(b"$GNHDT") > 0
    assert {h["mode"] for h in headings if h["source"] == "THS"} == {"A"}
    # gpsd's timed ATT reports come from $PSTI,036, one per epoch: an independent heading.
    psti = [
        r["heading"]
        for e in _oracle(corpus, name).echoes
        for r in e.reports
        if r["class"] == "ATT" and "time" in r
    ]
    assert ths == pytest.approx(psti, abs=HEADING_TOL_DEG)
    assert hdt == pytest.approx(psti, abs=HEADING_TOL_DEG)
    fixes = _records(decoded, name, "fix")
    assert len(fixes) == log.count(b"GGA,")
    assert {f["quality"] for f in fixes} == {5}
    assert {f["quality_name"] for f in fixes} == {"RTK_FLOAT"}


def test_trimble_dgps_then_rtk_fixed_after_talker_switch(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path
) -> None:
    name = "gpsd/nmea-rtk.log"
    fixes = _records(decoded, name, "fix")
    assert len(fixes) == _log(corpus, name).count(b"GGA,")
    qualities = [f["quality"] for f in fixes]
    switch = qualities.index(4)
    assert switch == 104
    assert qualities == [2] * 104 + [4] * (len(fixes) - 104)
    assert (fixes[switch - 1]["talker"], fixes[switch]["talker"]) == ("GP", "GN")
    assert {f["talker"] for f in fixes[switch:]} == {"GN"}
    assert fixes[switch]["utc"] - fixes[switch - 1]["utc"] > 600.0  # the 10-minute gap
    assert all(f["station"] == "0133" for f in fixes[:switch])
    assert all(f["height"] == pytest.approx(f["alt"] + f["geoid_sep"]) for f in fixes)


@pytest.mark.parametrize("name", ["gpsd/garmin-geko201.log", "gpsd/GPSmap-76S.log"])
def test_garmin_simulation_mode_is_quality_8(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path, name: str
) -> None:
    fixes = _records(decoded, name, "fix")
    assert len(fixes) == _log(corpus, name).count(b"$GPGGA")
    assert {(f["quality"], f["quality_name"]) for f in fixes} == {(8, "SIMULATION")}


def test_gp320fw_zero_filled_and_broken_lines_are_rejected(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path
) -> None:
    name = "gpsd/gp-320fw-2019-04-07-coldboot.log"
    log = _log(corpus, name)
    fixes = _records(decoded, name, "fix")
    zero_filled = log.count(b",0000.0000,N,00000.0000,E,")
    assert zero_filled > 10
    assert all(abs(f["lat"]) > 1.0 and abs(f["lon"]) > 1.0 for f in fixes)
    # only the two GGAs before the reboot are fixes; gpsd agrees (mode 3 at both)
    oracle = _oracle(corpus, name)
    assert sorted(round(f["utc"], 3) for f in fixes) == sorted(oracle.fixes)
    rejected = _summary(decoded, name)["rejected"]
    assert rejected["BAD_CHECKSUM"] > 0
    assert rejected["MALFORMED"] > 0
    assert rejected["NO_FIX"] > 0
    # the commented-out sentence with a good checksum in the header is not decoded
    assert _summary(decoded, name)["comments"] == sum(
        1 for text in log.split(b"\n") if text.startswith(b"#")
    )


def test_triton_glued_sentences(decoded: dict[str, list[dict[str, Any]]], corpus: Path) -> None:
    name = "gpsd/triton400.log"
    log = _log(corpus, name)
    assert b"$GPGGA,030130$GPGLL" in log
    fixes = _records(decoded, name, "fix")
    assert 3 * 3600 + 60 + 30 not in [f["utc"] for f in fixes]
    assert len(fixes) == log.count(b"$GPGGA") - 1
    summary = _summary(decoded, name)
    assert summary["rejected"]["MALFORMED"] == 1
    assert summary["ignored"]["GLL"] == log.count(b"$GPGLL")  # the GLL after it survives


def test_ublox_binary_between_sentences(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path
) -> None:
    name = "gpsd/ublox-zed-f9r.log"
    log = _log(corpus, name)
    fixes = _records(decoded, name, "fix")
    assert len(fixes) == log.count(b"$GNGGA") == 30
    assert {f["quality_name"] for f in fixes} == {"RTK_FLOAT"}
    speeds = _records(decoded, name, "speed")
    assert sum(1 for s in speeds if s["source"] == "VTG") == log.count(b"$GNVTG") == 30
    assert sum(1 for s in speeds if s["source"] == "RMC") == log.count(b"$GNRMC") == 30
    summary = _summary(decoded, name)
    nmea_bytes = sum(len(m) for m in re.findall(rb"\$G[NPLAB][A-Z]{3},[ -~]*\r?\n", log))
    assert summary["bytes_discarded"] > (len(log) - nmea_bytes) // 2


def test_et332_terminal_escapes(decoded: dict[str, list[dict[str, Any]]], corpus: Path) -> None:
    name = "gpsd/et-332.log"
    log = _log(corpus, name)
    assert b"\x1b[H" in log
    assert len(_records(decoded, name, "fix")) == log.count(b"$GPGGA")
    assert _summary(decoded, name)["rejected"]["MALFORMED"] == 1  # the GSA with the escape


def test_holux_truncated_lines_give_nothing(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path
) -> None:
    name = "gpsd/holux-gm-210.log"
    assert _records(decoded, name, "fix") == []  # quality 0 throughout
    rejected = _summary(decoded, name)["rejected"]
    # every complete GGA (quality 0) and RMC (status V) is a NO_FIX
    log = _log(corpus, name)
    assert rejected["NO_FIX"] == log.count(b"$GPGGA") - 1 + log.count(b"$GPRMC")
    assert rejected["NO_CHECKSUM"] + rejected["MALFORMED"] == 1  # the partial last sentence


def test_saab_heading_from_a_non_gnss_talker(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path
) -> None:
    name = "gpsd/saab-r4.log"
    headings = _records(decoded, name, "heading")
    assert len(headings) == _log(corpus, name).count(b"$HEHDT") > 0
    assert {h["talker"] for h in headings} == {"HE"}
    # its GGA lacks age and station fields: still a DGPS fix
    fixes = _records(decoded, name, "fix")
    assert len(fixes) == _log(corpus, name).count(b"$GPGGA")
    assert {(f["quality_name"], f["sats"], f["alt"]) for f in fixes} == {("DGPS", None, None)}


def test_navsat_driver_rtk_fixed_gga_despite_invalid_looking_rmc(
    decoded: dict[str, list[dict[str, Any]]], corpus: Path
) -> None:
    # ROS nmea_navsat_driver's log: NMEA 4.1 RMC ",R,V" tails look invalid, GGA says RTK fixed.
    # The navigational status V does not invalidate an RMC (u-blox prints V whatever the fix):
    # each RMC gives a speed in mode R, and the GGA alone decides the position.
    name = "nmea_navsat_driver/nmea.log"
    log = _log(corpus, name)
    assert len(log.splitlines()) == 240
    fixes = _records(decoded, name, "fix")
    assert len(fixes) == log.count(b"$GNGGA") == 120
    assert {f["quality"] for f in fixes} == {4}
    summary = _summary(decoded, name)
    assert summary["ignored"] == {}
    assert summary["accepted"]["RMC"] == log.count(b"$GNRMC")
    speeds = [s for s in _records(decoded, name, "speed") if s["source"] == "RMC"]
    assert len(speeds) == log.count(b"$GNRMC")
    assert {s["mode"] for s in speeds} == {"R"}
    assert sum(summary["rejected"].values()) == 0


# --------------------------------------------------------------------------------------------
# The command itself (synthetic files)


def test_comments_quoting_sentences_are_skipped_but_binary_hash_lines_are_data(
    tmp_path: Path,
) -> None:
    gga = format_gga(latitude_deg=45.0, longitude_deg=7.0, utc_seconds=100.0)
    hdt = format_hdt(12.5)
    path = tmp_path / "capture.log"
    path.write_bytes(
        b"# Name: test\r\n"
        + b"#   "
        + gga.encode()  # a quoted sentence inside a comment
        + gga.encode()
        + b"#\xb5b\x01\x22"
        + hdt.encode()  # UBX bytes starting with '#', then a sentence
    )
    out = io.StringIO()
    assert decode([path], out) == EXIT_OK
    records = [json.loads(t) for t in out.getvalue().splitlines()]
    assert [r["type"] for r in records] == ["fix", "heading", "summary"]
    assert records[0]["line"] == 3
    assert records[0]["utc"] == pytest.approx(100.0)
    assert records[1]["line"] == 4
    assert records[1]["heading_deg"] == pytest.approx(12.5)
    assert records[2]["comments"] == 2
    assert records[2]["bytes"] == path.stat().st_size
    assert records[1]["offset"] == path.stat().st_size


def test_unterminated_last_sentence_is_decided_at_end_of_file(tmp_path: Path) -> None:
    path = tmp_path / "cut.log"
    path.write_bytes(with_checksum("GPHDT,1.5,T").rstrip("\r\n").encode())
    out = io.StringIO()
    assert decode([path], out) == EXIT_OK
    first = json.loads(out.getvalue().splitlines()[0])
    assert (first["type"], first["line"], first["heading_deg"]) == ("heading", 1, 1.5)


def test_missing_file_exits_2_and_names_it(tmp_path: Path) -> None:
    good = tmp_path / "good.log"
    good.write_bytes(format_hdt(3.0).encode())
    missing = tmp_path / "nope.log"
    out, err = io.StringIO(), io.StringIO()
    assert decode([missing, good, tmp_path], out, err=err) == EXIT_UNREADABLE
    assert str(missing) in err.getvalue()
    assert str(tmp_path) in err.getvalue()
    # the readable file was still decoded
    kinds = [json.loads(t)["type"] for t in out.getvalue().splitlines()]
    assert kinds == ["heading", "summary"]


def test_bad_line_length_option_exits_2() -> None:
    err = io.StringIO()
    assert decode([], io.StringIO(), max_line_length=3, err=err) == EXIT_UNREADABLE
    assert "max_line_length" in err.getvalue()


def test_add_decode_arguments() -> None:
    parser = argparse.ArgumentParser()
    add_decode_arguments(parser)
    args = parser.parse_args(["a.log", "b.log", "--max-line-length", "90"])
    assert args.files == ["a.log", "b.log"]
    assert args.max_line_length == 90
    assert parser.parse_args(["x"]).max_line_length == 200
    with pytest.raises(SystemExit):
        parser.parse_args([])


def test_add_arguments_has_the_decode_tool() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["decode", "a.log", "--protocol", "nmea"])
    assert (args.gnss_command, args.files, args.protocol) == ("decode", ["a.log"], "nmea")
    with pytest.raises(SystemExit):
        parser.parse_args([])  # a tool is required
