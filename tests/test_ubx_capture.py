"""``implementd gnss decode`` on the real u-blox ZED-F9R capture (UBX binary inside NMEA).

tests/data/captures/nmea/gpsd/ublox-zed-f9r.log and gpsd's decoding of it
(gpsd-expected/ublox-zed-f9r.log.chk) come from gpsd's regression suite, BSD-2-Clause
(COPYING.gpsd beside them). The receiver sends, per 1 s epoch, GGA/RMC/VTG/GSA/GSV/GST/ZDA/GBS
and UBX NAV-POSECEF/PVT/VELECEF/DOP/TIMEGPS/CLOCK/SAT/SIG/EOE, with RTCM3 between them; it is
in RTK float throughout. There is no HPPOSLLH or RELPOSNED in it (those are tested against
pyubx2 in test_ubx.py).

Three independent oracles for the 30 NAV-PVT positions:

* pyubx2 1.4.0 decoding the same frames (exact: both read the same 1e-7 deg integers);
* the receiver's own GGA of the same epoch, printed with 5 decimals of minutes (1.7e-7 deg);
* gpsd's TPV reports. gpsd merges the NMEA and UBX of an epoch and its TPV carries the GGA's
  position (45.065771833 = 4503.94631' / 60), so the tolerance is the GGA's print
  resolution plus NAV-PVT's half unit: 1e-5' / 60 + 0.5e-7 = 2.2e-7 deg (2.4 cm). gpsd emits
  nothing for the first epoch (it learns the end of the cycle first), so 29 are compared.
"""

from __future__ import annotations

import io
import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from pyubx2 import UBXReader

from implementd.cli.gnss import EXIT_OK, decode

CAPTURES = Path(__file__).resolve().parent / "data" / "captures" / "nmea"
LOG = CAPTURES / "gpsd" / "ublox-zed-f9r.log"
CHK = CAPTURES / "gpsd-expected" / "ublox-zed-f9r.log.chk"
GGA_RESOLUTION_DEG = 1e-5 / 60.0
PVT_RESOLUTION_DEG = 1e-7


def _decode(protocol: str) -> list[dict[str, Any]]:
    out = io.StringIO()
    assert decode([LOG], out, protocol=protocol) == EXIT_OK
    return [json.loads(line) for line in out.getvalue().splitlines()]


@pytest.fixture(scope="module")
def ubx_rows() -> list[dict[str, Any]]:
    return _decode("ubx")


def _gpsd_tpvs() -> dict[float, dict[str, Any]]:
    tpvs: dict[float, dict[str, Any]] = {}
    for line in CHK.read_text().splitlines():
        if line.startswith('{"class":"TPV"') and '"lat"' in line:
            tpv = json.loads(line)
            match = re.search(r"T(\d\d):(\d\d):(\d\d\.\d+)Z", tpv["time"])
            assert match is not None
            when = int(match[1]) * 3600 + int(match[2]) * 60 + float(match[3])
            tpvs.setdefault(round(when, 1), tpv)  # gpsd prints two TPVs per epoch, same fix
    return tpvs


def _pyubx2_pvts() -> list[Any]:
    reader = UBXReader(io.BytesIO(LOG.read_bytes()), protfilter=2, quitonerror=0)
    return [msg for _raw, msg in reader if msg is not None and msg.identity == "NAV-PVT"]


def test_every_nav_pvt_decodes_as_pyubx2_does(ubx_rows: list[dict[str, Any]]) -> None:
    fixes = [r for r in ubx_rows if r["type"] == "fix"]
    reference = _pyubx2_pvts()
    assert len(fixes) == len(reference) == 30
    for fix, ref in zip(fixes, reference, strict=True):
        assert fix["source"] == "NAV-PVT"
        assert fix["lat"] == pytest.approx(ref.lat, abs=1e-12)
        assert fix["lon"] == pytest.approx(ref.lon, abs=1e-12)
        assert fix["alt"] == pytest.approx(ref.hMSL / 1000.0)
        assert fix["height"] == pytest.approx(ref.height / 1000.0)
        assert fix["sats"] == ref.numSV
        assert (ref.fixType, ref.carrSoln) == (3, 1)
        assert fix["quality_name"] == "RTK_FLOAT"
        utc = ref.hour * 3600 + ref.min * 60 + ref.second + ref.nano * 1e-9
        assert fix["utc"] == pytest.approx(utc, abs=1e-9)
    speeds = [r for r in ubx_rows if r["type"] == "speed"]
    assert len(speeds) == 30
    for speed, ref in zip(speeds, reference, strict=True):
        assert speed["speed_mps"] == pytest.approx(ref.gSpeed / 1000.0)
        assert speed["course_deg"] == pytest.approx(ref.headMot)
        assert speed["mode"] == "F"


def test_positions_match_gpsd(ubx_rows: list[dict[str, Any]]) -> None:
    tpvs = _gpsd_tpvs()
    fixes = {round(r["utc"], 1): r for r in ubx_rows if r["type"] == "fix"}
    common = sorted(fixes.keys() & tpvs.keys())
    assert len(common) == 29
    assert min(fixes) not in tpvs  # the first epoch, which gpsd does not report
    tolerance = GGA_RESOLUTION_DEG + PVT_RESOLUTION_DEG / 2 + 1e-12
    worst = 0.0
    for when in common:
        fix, tpv = fixes[when], tpvs[when]
        worst = max(worst, abs(fix["lat"] - tpv["lat"]), abs(fix["lon"] - tpv["lon"]))
        assert abs(fix["lat"] - tpv["lat"]) <= tolerance, (when, fix, tpv)
        assert abs(fix["lon"] - tpv["lon"]) <= tolerance, (when, fix, tpv)
        # GGA prints altitude and geoid separation to 0.1 m each: +-0.1 m for their sum
        assert abs(fix["height"] - tpv["altHAE"]) <= 0.1 + 1e-3
        assert tpv["status"] == 4  # gpsd's RTK float
    assert worst > 0.0  # the two decoders did not read the same bytes


def test_nav_pvt_agrees_with_the_receivers_own_gga(ubx_rows: list[dict[str, Any]]) -> None:
    gga = {round(r["utc"], 1): r for r in _decode("nmea") if r["type"] == "fix"}
    fixes = {round(r["utc"], 1): r for r in ubx_rows if r["type"] == "fix"}
    assert gga.keys() == fixes.keys()
    for when, fix in fixes.items():
        assert abs(fix["lat"] - gga[when]["lat"]) <= GGA_RESOLUTION_DEG
        assert abs(fix["lon"] - gga[when]["lon"]) <= GGA_RESOLUTION_DEG
        assert gga[when]["quality_name"] == fix["quality_name"]


def test_summary_counts_every_frame(ubx_rows: list[dict[str, Any]]) -> None:
    (summary,) = [r for r in ubx_rows if r["type"] == "summary"]
    ubx = summary["ubx"]
    expected = {
        "NAV-POSECEF": 30,
        "NAV-VELECEF": 30,
        "NAV-DOP": 30,
        "NAV-TIMEGPS": 30,
        "NAV-CLOCK": 30,
        "NAV-SAT": 30,
        "NAV-SIG": 30,
        "NAV-EOE": 30,
        "MON-RF": 7,
    }
    assert ubx["ignored"] == expected
    assert ubx["accepted"] == {"NAV-PVT": 30, "NAV-HPPOSLLH": 0, "NAV-RELPOSNED": 0}
    assert ubx["frames"] == 30 + sum(expected.values())
    assert set(ubx["rejected"].values()) == {0}
    assert summary["superseded"] == {}


def test_auto_prefers_ubx_and_counts_what_it_dropped() -> None:
    rows = _decode("auto")
    (summary,) = [r for r in rows if r["type"] == "summary"]
    assert {r["source"] for r in rows if r["type"] != "summary"} == {"NAV-PVT"}
    assert summary["superseded"] == {"GGA": 30, "RMC": 30, "VTG": 30}
    assert summary["accepted"]["GGA"] == 30  # decoded, then dropped in favour of NAV-PVT


def test_the_command_line_decodes_ubx() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "implementd.cli", "gnss", "decode", "--protocol", "ubx", str(LOG)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    rows = [json.loads(line) for line in result.stdout.splitlines()]
    assert sum(1 for r in rows if r["type"] == "fix" and r["source"] == "NAV-PVT") == 30
    bad = subprocess.run(
        [sys.executable, "-m", "implementd.cli", "gnss", "decode", "--protocol", "sbf", str(LOG)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert bad.returncode == 2
    assert "--protocol" in bad.stderr
    assert "Traceback" not in bad.stderr
