"""The offline simulator judges a run as the daemon would (implementd.sim.judge, issue 10 item 2).

The daemon's own supervisor runs in the loop, in simulated time: a run FAILs (``implementd sim``
exits 1, the summary names the reason, the time and O's abscissa) when the supervisor would
disengage or never engage, when the true |y_T| leaves the band, or when the command stays
saturated too long. Each case of the issue that used to print ``ok`` is here, closed-form where
the answer is known (a straight with a known constant error, a GNSS outage of known timing).
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from implementd.cli import main
from implementd.core.laws import BacksteppingGains, ClassicalGains, Gains, LawName
from implementd.core.supervisor import Fault, Mode
from implementd.errors import ScenarioError
from implementd.formats.telemetry import read_telemetry
from implementd.io.telemetry_writer import DAEMON_TELEMETRY_HEADER
from implementd.sim.offline import RunResult, error_stats, simulate, tool_errors, write_result
from implementd.sim.scenario import Judging, Scenario, load_scenario

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "config" / "scenarios"
PERIOD = 0.02  # s, the scenarios' 50 Hz


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list):
        return "[" + ", ".join(_value(item) for item in value) + "]"
    return repr(value)


def write(
    tmp_path: Path,
    segments: list[dict[str, Any]],
    laws: list[str],
    **tables: dict[str, Any],
) -> Path:
    """A noise-free scenario at 1 m/s with the paper's implement (Ts -2.5 m, Ty -0.5 m)."""
    base: dict[str, dict[str, Any]] = {
        "path": {"spacing": 0.05, "smoothing_length": 0.0},
        "sensors": {
            "position_noise": 0.0,
            "heading_noise_deg": 0.0,
            "encoder_noise_deg": 0.0,
            "speed_noise": 0.0,
        },
        "control": {"speed": 1.0},
        "start": {"s": 3.0, "tool_offset": 0.0},
    }
    for table, values in tables.items():
        if table == "start":
            base[table] = dict(values)  # tool_offset and lateral_offset exclude each other
        else:
            base.setdefault(table, {}).update(values)
    text = 'name = "judged"\ndescription = "a judged run"\n'
    for table, values in base.items():
        text += f"\n[{table}]\n" + "".join(f"{k} = {_value(v)}\n" for k, v in values.items())
    for segment in segments:
        text += "\n[[path.segments]]\n" + "".join(
            f"{k} = {_value(v)}\n" for k, v in segment.items()
        )
    for law in laws:
        text += f'\n[[runs]]\nlaw = "{law}"\n'
    file = tmp_path / "s.toml"
    file.write_text(text, encoding="utf-8")
    return file


def straight(length: float) -> list[dict[str, Any]]:
    return [{"name": "L1", "kind": "straight", "length": length}]


def tight(radius: float) -> list[dict[str, Any]]:
    return [
        {"name": "L1", "kind": "straight", "length": 10.0},
        {"name": "C1", "kind": "arc", "radius": radius, "angle_deg": 90.0},
        {"name": "L2", "kind": "straight", "length": 10.0},
    ]


def sim(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    code = main(["sim", *args])
    return code, capsys.readouterr().out.splitlines()


def row_of(lines: list[str], law: str) -> list[str]:
    return next(line for line in lines if line.startswith(f"{law} ")).split()


def run_of(scenario: Scenario, law: LawName) -> RunResult:
    return simulate(scenario, next(run for run in scenario.runs if run.law is law))


# ---- the cases of the issue ---------------------------------------------------------------------


def test_a_path_tighter_than_the_implements_reach_fails_not_engaged(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # R 2.4 m < sqrt(2.5^2 + 0.5^2) = 2.55 m: H5 fails. The old simulator held the measured
    # angle, drove the implement metres off the path and printed ok. Now `sim` refuses a law
    # that needs H5 before running (exit 2, the one H5 policy); run anyway, the supervisor
    # never engages it.
    file = write(tmp_path, tight(2.4), ["backstepping"])
    code, lines = sim([str(file)], capsys)
    assert code == 2
    assert not any(line.startswith("backstepping ") for line in lines)
    scenario = load_scenario(file, check_runs=False)
    result = run_of(scenario, LawName.BACKSTEPPING)
    assert result.verdict is not None
    assert not result.passed
    (failure,) = result.verdict.failures
    assert failure.describe() == "not engaged: the daemon refuses: h5_violated (t 0.00 s, s 3.00 m)"
    assert result.verdict.engaged_at is None
    assert all(row.delta_cmd is None for row in result.rows)  # never commanded


def test_a_law_without_h5_on_the_tight_path_fails_where_the_implement_leaves_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # classical regulates the rear axle and may run (no H5): engaged at once, the implement
    # swings out in the R 2.4 m turn (from s = 10 m) and the supervisor disengages there.
    file = write(tmp_path, tight(2.4), ["classical"])
    code, lines = sim([str(file)], capsys)
    assert code == 1
    assert row_of(lines, "classical")[6] == "FAIL"
    result = run_of(load_scenario(file), LawName.CLASSICAL)
    assert result.verdict is not None
    (failure,) = result.verdict.failures
    assert failure.kind == "disengaged"
    assert "tool_deviation" in failure.reason
    assert failure.s is not None
    assert 10.0 <= failure.s <= 10.0 + 2.4 * math.pi / 2
    assert f"  FAIL {failure.describe()}" in lines
    assert lines[-1] == "FAIL: 1 of 1 runs (judged as the daemon would)"


def test_a_rear_implement_far_beyond_an_r8_curve_fails(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # --ts -12 on the R 8 m S-curve: reach 12 m > 8 m; the old simulator printed ok at a median
    # of 14.7 m. (A stability check at the start may refuse it earlier, exit 2: never ok.)
    # `sim` refuses it before running (unstable: k_y < 0.08 /m needed; exit 2); run anyway,
    # the supervisor never engages it.
    args = [str(SCENARIOS / "s-curve-r8.toml"), "--ts", "-12", "--law", "backstepping"]
    code, lines = sim(args, capsys)
    assert code == 2
    assert not any(line.startswith("backstepping ") for line in lines)
    scenario = load_scenario(SCENARIOS / "s-curve-r8.toml")
    run = replace(scenario.runs[0], implement=replace(scenario.runs[0].implement, ts=-12.0))
    result = simulate(scenario, run)
    assert result.verdict is not None
    assert not result.passed
    assert result.verdict.failures[0].kind == "not engaged"
    assert "h5_violated" in result.verdict.failures[0].reason


@pytest.mark.parametrize("k_y", [0.5, 1.0])
def test_high_gains_with_the_rear_weeder_fail_on_the_paper_field(k_y: float) -> None:
    # k_y above -1/Ts = 0.4 /m with Ts = -2.5 m: median |y_T| 0.94 m (k_y 0.5), 2.29 m (1.0),
    # each reported ok before. The daemon's supervisor disengages on tool_deviation.
    field = load_scenario(SCENARIOS / "paper-field.toml")
    gains = BacksteppingGains(k_y=k_y, k_theta=0.63)
    field = replace(
        field, gains=Gains(classical=ClassicalGains.matching(gains), backstepping=gains)
    )
    result = run_of(field, LawName.BACKSTEPPING)
    assert result.verdict is not None
    assert not result.passed
    assert not result.completed
    first = result.verdict.failures[0]
    assert first.kind in ("band", "disengaged")
    disengaged = next(f for f in result.verdict.failures if f.kind == "disengaged")
    assert "tool_deviation" in disengaged.reason or "off_path" in disengaged.reason
    assert result.stop_reason == f"the daemon would stop: {disengaged.reason}"
    assert result.rows[-1].t == pytest.approx(disengaged.t)
    assert disengaged.s == pytest.approx(result.rows[-1].s)


def test_the_plain_run_on_the_slope_fails_at_the_band(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # The plain backstepping run on the 8 deg slope reached |y_T| 0.69 m, above the 0.5 m band,
    # and printed ok.
    file = SCENARIOS / "paper-field-slope.toml"
    code, lines = sim([str(file), "--law", "backstepping"], capsys)
    assert code == 1
    assert row_of(lines, "backstepping")[6] == "FAIL"
    result = run_of(load_scenario(file), LawName.BACKSTEPPING)
    assert result.verdict is not None
    assert result.verdict.band == 0.5
    assert result.verdict.engaged_at is not None  # after the 10 m run-in
    assert any("tool_deviation" in f.reason for f in result.verdict.failures)
    truth = error_stats(tool_errors(result))
    assert truth.max <= 0.55  # stopped where the daemon would, not 0.69 m later


# ---- closed-form verdicts -----------------------------------------------------------------------


def test_a_band_below_a_known_constant_error_fails_at_the_first_tick(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The classical law keeps O on a straight it starts on: T stays at Ty = -0.5 m, exactly.
    file = write(
        tmp_path,
        straight(20.0),
        ["classical"],
        start={"s": 3.0, "lateral_offset": 0.0},
        supervisor={"max_tool_error": 1.0},
    )
    code, lines = sim([str(file)], capsys)
    assert code == 0  # within the supervisor's 1.0 m: the band defaults to it
    code, lines = sim([str(file), "--band", "0.4"], capsys)
    assert code == 1
    assert "  FAIL band: |y_T| 0.500 m > band 0.400 m (t 0.00 s, s 3.00 m)" in lines
    # the daemon would carry on: the run is driven to its end, only judged
    assert not any(line.startswith("  stopped:") for line in lines)
    scenario = load_scenario(file)
    result = simulate(replace(scenario, judging=Judging(band=0.5 + 1e-9)), scenario.runs[0])
    assert result.passed  # |y_T| = 0.5 m is inside a band of 0.5 m
    tool = tool_errors(result)
    assert float(abs(tool).max()) == pytest.approx(0.5, abs=1e-6)


def test_a_band_in_the_scenario_file(tmp_path: Path) -> None:
    file = write(
        tmp_path,
        straight(20.0),
        ["classical"],
        start={"s": 3.0, "lateral_offset": 0.0},
        supervisor={"max_tool_error": 1.0},
        judge={"band": 0.45},
    )
    scenario = load_scenario(file)
    assert scenario.judging == Judging(band=0.45, max_saturation=2.0)
    result = simulate(scenario, scenario.runs[0])
    assert result.verdict is not None
    assert [f.kind for f in result.verdict.failures] == ["band"]
    assert result.completed


def test_a_tool_error_past_the_daemons_maximum_disengages(tmp_path: Path) -> None:
    # Default max_tool_error 0.5 m; T starts 0.6 m off on a straight: never READY.
    file = write(tmp_path, straight(20.0), ["backstepping"], start={"s": 3.0, "tool_offset": 0.6})
    result = simulate(load_scenario(file), load_scenario(file).runs[0])
    assert result.verdict is not None
    assert result.verdict.failures[0].kind == "not engaged"
    assert "tool_deviation" in result.verdict.failures[0].reason


def test_a_command_saturated_too_long_fails(tmp_path: Path) -> None:
    # 5 deg of steering cannot hold R 5 m (atan(1.2 / 5) = 13.5 deg): saturated from the arc on.
    segments = [
        {"name": "L1", "kind": "straight", "length": 8.0},
        {"name": "C1", "kind": "arc", "radius": 5.0, "angle_deg": 90.0},
    ]
    loose = {"max_tool_error": 50.0, "capture_distance": 50.0}
    file = write(
        tmp_path,
        segments,
        ["desired-deviation"],
        vehicle={"max_steering_deg": 5.0},
        start={"s": 3.0, "tool_offset": 0.0},
        supervisor=loose,
        judge={"band": 50.0, "max_saturation": 1.0},
    )
    scenario = load_scenario(file)
    result = simulate(scenario, scenario.runs[0])
    assert result.verdict is not None
    assert [f.kind for f in result.verdict.failures] == ["saturation"]
    failure = result.verdict.failures[0]
    # the arc starts 5 m (5 s) after the start; the law anticipates it by at most Ts + preview
    assert 2.0 < failure.t < 7.0
    assert "> 1.00 s" in failure.reason
    assert result.verdict.longest_saturation > 1.0
    patient = simulate(
        replace(scenario, judging=Judging(band=50.0, max_saturation=1e4)), scenario.runs[0]
    )
    assert patient.passed
    assert patient.verdict is not None
    assert patient.verdict.longest_saturation == pytest.approx(result.verdict.longest_saturation)


def test_a_gnss_outage_disengages_at_the_supervisors_threshold(tmp_path: Path) -> None:
    # 10 Hz epochs: the last one before the outage (from t = 2.0 s) at 1.9 s; stale past
    # 0.1 + 0.15 = 0.25 s, so the first 50 Hz tick that faults is t = 2.16 s (age 0.26 s).
    file = write(tmp_path, straight(30.0), ["backstepping"])
    text = file.read_text() + '\n[[events]]\nkind = "gnss-outage"\nat_t = 2.0\nduration = 1.0\n'
    file.write_text(text)
    result = simulate(load_scenario(file), load_scenario(file).runs[0])
    assert result.verdict is not None
    (failure,) = result.verdict.failures
    assert failure.kind == "disengaged"
    assert failure.t == pytest.approx(2.16)
    assert "gnss_stale" in failure.reason
    assert failure.s == pytest.approx(3.0 + 2.16, abs=0.01)
    assert result.rows[-1].t == pytest.approx(2.16)
    assert result.rows[-1].delta_cmd is None  # the stopping tick is a disabled one
    modes = [(tr.from_mode, tr.to_mode) for tr in result.verdict.transitions]
    assert modes == [
        (Mode.STANDBY, Mode.READY),
        (Mode.READY, Mode.ENGAGED),
        (Mode.ENGAGED, Mode.FAULT),
    ]
    assert dict(result.verdict.faults)[Fault.GNSS_STALE] == pytest.approx(2.16)


def test_the_telemetry_shows_the_mode_change_and_the_fault_at_their_tick(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The outage above, through `sim --out`: every row carries the supervisor's mode and first
    # root fault as the daemon's telemetry writes them (same columns, same encoding); engaged
    # and fault-free up to t = 2.14 s, then the tick at 2.16 s: fault, gnss_stale (the root;
    # fix_unsettled, off_path and tool_deviation are its symptoms), disabled, nothing sent.
    file = write(tmp_path, straight(30.0), ["backstepping"])
    file.write_text(
        file.read_text() + '\n[[events]]\nkind = "gnss-outage"\nat_t = 2.0\nduration = 1.0\n'
    )
    out = tmp_path / "outage.csv"
    code, _ = sim([str(file), "--out", str(out)], capsys)
    assert code == 1
    header = out.read_text(encoding="utf-8").splitlines()[0].split(",")
    assert tuple(header[: len(DAEMON_TELEMETRY_HEADER)]) == DAEMON_TELEMETRY_HEADER
    telemetry = read_telemetry(out)
    t = telemetry.columns["t"]
    modes, faults = telemetry.extra["mode"], telemetry.extra["fault"]
    kinds = telemetry.extra["command_kind"]
    last = len(telemetry) - 1
    assert t[last] == pytest.approx(2.16)
    assert set(modes[:last]) == {"engaged"}
    assert set(faults[:last]) == {""}
    assert set(kinds[:last]) <= {"law", "hold"}
    assert (modes[last], faults[last], kinds[last]) == ("fault", "gnss_stale", "disabled")
    assert math.isnan(telemetry.columns["delta_cmd"][last])
    # ... and the file audits to 0, its supervisor columns included.
    assert main(["audit", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(f"the supervisor's contract on {len(telemetry)} rows" in line for line in lines)
    assert lines[-1] == "largest discrepancy: 0 rad"


def test_a_run_never_engaged_logs_standby_and_the_root_fault(tmp_path: Path) -> None:
    # H5 fails on the tight path: standby on every row, the fault column h5_violated (the root;
    # law_cannot_command is its symptom), as CTRL_STATUS and the daemon's telemetry report it;
    # once the uncommanded vehicle leaves the path, off_path (a root too, first in Fault order).
    file = write(tmp_path, tight(2.4), ["backstepping"])
    result = run_of(load_scenario(file, check_runs=False), LawName.BACKSTEPPING)
    assert result.rows
    assert result.supervisor[0] == ("standby", "h5_violated")
    assert {mode for mode, _ in result.supervisor} == {"standby"}
    assert {fault for _, fault in result.supervisor} == {"h5_violated", "off_path"}
    for row, (_, fault) in zip(result.rows, result.supervisor, strict=True):
        if abs(row.lat_err) < 0.9:  # the truth; the supervisor judges the estimate (1 m)
            assert fault == "h5_violated"
    out = tmp_path / "refused.csv"
    write_result(out, result)
    assert main(["audit", str(out)]) == 0


def test_a_healthy_run_is_engaged_from_its_first_tick_and_passes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    file = write(tmp_path, straight(20.0), ["backstepping"])
    code, lines = sim([str(file)], capsys)
    assert code == 0
    assert row_of(lines, "backstepping")[6] == "ok"
    summary = next(line for line in lines if line.startswith("  modes:"))
    assert summary.startswith("  modes: standby->ready 0.00 s, ready->engaged 0.00 s; faults: none")
    result = simulate(load_scenario(file), load_scenario(file).runs[0])
    assert result.verdict is not None
    assert result.verdict.engaged_at == 0.0
    assert result.rows[1].delta_cmd is not None


@settings(max_examples=15, deadline=None)
@given(offset=st.floats(0.0, 0.45), band=st.floats(0.05, 0.6))
def test_the_band_verdict_matches_the_truth(offset: float, band: float) -> None:
    # A straight, desired-deviation from a known offset: FAIL on the band exactly when the true
    # |y_T| (the telemetry's tool_err) ever leaves it, at its first such tick.
    scenario = _straight_scenario(offset)
    result = simulate(replace(scenario, judging=Judging(band=band)), scenario.runs[0])
    assert result.verdict is not None
    outside = [r for r in result.rows if r.tool_err is not None and abs(r.tool_err) > band]
    kinds = [f.kind for f in result.verdict.failures]
    assert ("band" in kinds) is bool(outside)
    if outside:
        failure = next(f for f in result.verdict.failures if f.kind == "band")
        assert failure.t == outside[0].t
        assert failure.s == outside[0].s


_CACHE: dict[float, Scenario] = {}


def _straight_scenario(offset: float) -> Scenario:
    import tempfile

    key = round(offset, 3)
    if key not in _CACHE:
        folder = Path(tempfile.mkdtemp())
        file = write(
            folder,
            straight(12.0),
            ["desired-deviation"],
            control={"speed": 2.0},
            start={"s": 3.0, "tool_offset": key},
            supervisor={"max_tool_error": 2.0, "capture_distance": 2.0},
        )
        _CACHE[key] = load_scenario(file)
    return _CACHE[key]


# ---- options and keys ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("option", "value"),
    [("--band", "0"), ("--band", "nan"), ("--max-saturation", "-1"), ("--max-saturation", "inf")],
)
def test_bad_judging_options_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str, value: str
) -> None:
    file = write(tmp_path, straight(10.0), ["backstepping"])
    assert main(["sim", str(file), option, value]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert option in err


@pytest.mark.parametrize(
    ("table", "key", "value"),
    [
        ("judge", "band", 0.0),
        ("judge", "max_saturation", 0.0),
        ("judge", "bandwidth", 1.0),
        ("supervisor", "max_tool_error", -1.0),
        ("supervisor", "capture_distance", 0.0),
    ],
)
def test_bad_judging_keys_name_the_key(tmp_path: Path, table: str, key: str, value: float) -> None:
    tables: dict[str, dict[str, Any]] = {table: {key: value}}
    file = write(tmp_path, straight(10.0), ["backstepping"], **tables)
    with pytest.raises(ScenarioError, match=f"{table}.{key}"):
        load_scenario(file)


def test_every_shipped_scenario_still_loads_and_is_judged() -> None:
    for file in sorted(SCENARIOS.glob("*.toml")):
        scenario = load_scenario(file)
        assert scenario.judging.max_saturation == 2.0, file
        assert math.isfinite(scenario.daemon.max_tool_error), file


def test_an_implement_never_projectable_is_said_in_words_not_nan(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """--ts -12 classical on the R 8 m S-curve: T is 12 m behind O, before the path's start
    until the daemon stops; the row printed nan for median, p95 and max and nothing said why."""
    args = [str(SCENARIOS / "s-curve-r8.toml"), "--ts", "-12", "--law", "classical"]
    code, lines = sim(args, capsys)
    assert code == 1
    assert not any("nan" in line for line in lines), lines
    row = row_of(lines, "classical")
    assert row[3:7] == ["-", "-", "-", "FAIL"]
    (words,) = [line for line in lines if "projectable implement" in line]
    assert words.startswith("  no tick with a projectable implement (")
    (fail,) = [line for line in lines if line.startswith("  FAIL ")]
    # the daemon's own y_T rested on T beyond the path's start when it stopped: said so
    assert fail.startswith("  FAIL disengaged: fault condition: tool_deviation; ")
    assert "; the implement not projectable onto the path: y_T from T's projection beyond " in fail


def test_ticks_without_a_projectable_implement_are_counted(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """--ts -5: T behind the start for the first metres, then on the path: N of M ticks."""
    args = [str(SCENARIOS / "s-curve-r8.toml"), "--ts", "-5", "--law", "classical"]
    code, lines = sim(args, capsys)
    assert code == 1
    row = row_of(lines, "classical")
    assert all(math.isfinite(float(value)) for value in row[3:6])
    scenario = load_scenario(SCENARIOS / "s-curve-r8.toml", check_runs=False)
    run = replace(scenario.runs[0], law=LawName.CLASSICAL)
    run = replace(run, implement=replace(run.implement, ts=-5.0))
    result = simulate(scenario, run)
    assert result.verdict is not None
    missing = int(np.count_nonzero(~np.isfinite(tool_errors(result))))
    assert 0 < missing < len(result.rows)
    assert (result.verdict.unprojectable, result.verdict.ticks) == (missing, len(result.rows))
    assert (
        f"  implement not projectable on {missing} of {len(result.rows)} ticks (T off the "
        "path's ends or beyond the capture distance; |y_T| over the others)"
    ) in lines
    # a run whose T is on the path on every tick says nothing of it
    code, lines = sim([str(SCENARIOS / "s-curve-r8.toml"), "--law", "classical"], capsys)
    assert not any("projectable" in line for line in lines)
