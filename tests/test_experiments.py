"""Tests for implementd.sim.experiments: the linearised settling distance against an independent
integration, and the reproduction's tables and checks (small fields here, the real one slow)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from implementd.core.laws import (
    BacksteppingGains,
    ClassicalGains,
    Gains,
    LawName,
    theoretical_settling_distance,
)
from implementd.sim.experiments import (
    Reproduction,
    format_tables,
    linear_tool_settling,
    reproduce,
    run_scenario,
)
from implementd.sim.judge import Failure
from implementd.sim.offline import error_stats, settling_distance, stats_by_segment, tool_errors

REPO = Path(__file__).resolve().parents[1]
PAPER = Gains.paper()
TY = -0.5  # any Ty: on a straight it only shifts where O sits


def _last_outside(law: LawName, gains: Gains, ts: float, band: float = 0.05) -> float:
    """Last distance at which |y_T| >= band, integrating the small-angle straight-line loop in
    O's own states (y, theta~), with y_T = y + Ts theta~ + Ty and y' = theta~:

    - backstepping: theta~' = -k_theta (theta~ - theta~_d), theta~_d = -k_y y_T;
    - desired-deviation / line-shift: theta~' = y'' = -Kd theta~ - Kp (y - y_d), y_d = -Ty.
    """
    k_y, k_t = gains.backstepping.k_y, gains.backstepping.k_theta
    kp, kd = gains.classical.kp, gains.classical.kd

    def tool(y: np.ndarray, th: np.ndarray) -> np.ndarray:
        offset: np.ndarray = y + ts * th + TY
        return offset

    def rhs(_: float, state: np.ndarray) -> list[float]:
        y, th = state
        if law is LawName.BACKSTEPPING:
            dth = -k_t * (th + k_y * (y + ts * th + TY))
        else:
            dth = -kd * th - kp * (y + TY)
        return [th, dth]

    horizon = 400.0
    solution = solve_ivp(
        rhs,
        (0.0, horizon),
        [1.0 - TY, 0.0],
        method="DOP853",
        rtol=1e-11,
        atol=1e-13,
        dense_output=True,
    )
    assert solution.success
    s = np.linspace(0.0, horizon, 400_001)  # 1 mm
    y, th = solution.sol(s)
    outside = np.nonzero(np.abs(tool(y, th)) >= band)[0]
    assert outside[-1] < len(s) - 100_000, "not settled well inside the horizon"
    # refine the crossing between the last outside sample and the next one
    lo, hi = s[outside[-1]], s[outside[-1] + 1]
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        ym, thm = solution.sol(mid)
        lo, hi = (mid, hi) if abs(float(tool(ym, thm))) >= band else (lo, mid)
    return float(lo)


@pytest.mark.parametrize("ts", [-2.5, 0.0, 1.0])
@pytest.mark.parametrize(
    "law", [LawName.BACKSTEPPING, LawName.DESIRED_DEVIATION, LawName.LINE_SHIFT]
)
def test_linear_tool_settling_matches_an_independent_integration(law: LawName, ts: float) -> None:
    got = linear_tool_settling(law, PAPER, ts)
    assert got is not None
    crossing = _last_outside(law, PAPER, ts)
    # the module reports the last 1 cm grid point outside the band
    assert crossing - 0.01 - 1e-6 <= got <= crossing + 1e-6


def test_paper_ts_halves_the_backstepping_damping() -> None:
    # with Ts = -2.5 m the damping drops to 0.475 of its value: settling about doubles
    near = linear_tool_settling(LawName.BACKSTEPPING, PAPER, 0.0)
    far = linear_tool_settling(LawName.BACKSTEPPING, PAPER, -2.5)
    assert near is not None
    assert far is not None
    assert 1.8 * near < far < 2.6 * near


@pytest.mark.parametrize("law", [LawName.BACKSTEPPING, LawName.DESIRED_DEVIATION])
def test_equals_the_theoretical_distance_at_ts_zero(law: LawName) -> None:
    theory = theoretical_settling_distance(PAPER.classical.kp, PAPER.classical.kd)
    got = linear_tool_settling(law, PAPER, 0.0)
    assert got is not None
    assert theory - 0.01 - 1e-9 <= got <= theory + 1e-9


@settings(max_examples=15, deadline=None)
@given(k_y=st.floats(0.1, 1.0), ratio=st.floats(1.5, 6.0), band=st.sampled_from([0.02, 0.05, 0.1]))
def test_ts_zero_property(k_y: float, ratio: float, band: float) -> None:
    bs = BacksteppingGains(k_y=k_y, k_theta=ratio * k_y)
    gains = Gains(ClassicalGains.matching(bs), bs)
    theory = theoretical_settling_distance(gains.classical.kp, gains.classical.kd, band=band)
    got = linear_tool_settling(LawName.BACKSTEPPING, gains, 0.0, band=band)
    assert got is not None
    assert theory - 0.01 - 1e-9 <= got <= theory + 1e-9


def test_classical_never_settles() -> None:
    for ts in (-2.5, 0.0, 1.0):
        assert linear_tool_settling(LawName.CLASSICAL, PAPER, ts) is None


@pytest.mark.parametrize("k_y", [0.21, 0.1, 0.3, 0.7])
def test_unstable_backstepping_gives_none(k_y: float) -> None:
    gains = Gains(ClassicalGains(0.13, 0.63), BacksteppingGains(k_y=k_y, k_theta=0.63))
    limit = -1.0 / k_y
    # Regression: at the stability limit the loop ran to its horizon and reported ~1000 m.
    for ts in (limit, limit - 0.5, 2.0 * limit):
        assert linear_tool_settling(LawName.BACKSTEPPING, gains, ts) is None
    # just inside the limit it still converges, slowly, and is finite for the others
    assert linear_tool_settling(LawName.DESIRED_DEVIATION, gains, limit) is not None


def test_initial_inside_the_band_is_zero() -> None:
    assert linear_tool_settling(LawName.BACKSTEPPING, PAPER, -2.5, initial=0.01) == 0.0


# ---- small reproduction -------------------------------------------------------------------------

_COMMON = """
[vehicle]
wheelbase = 1.2
antenna = [0.6, 0.0, 1.5]

[sensors]
position_noise = 0.005
heading_noise_deg = 0.05
encoder_noise_deg = 0.02
speed_noise = 0.0
seed = {seed}

[control]
speed = 3.0
k_y = 0.21
k_theta = 0.63
"""

_FIELD_PATH = """
[path]
spacing = 0.1
smoothing_length = 1.0

[[path.segments]]
name = "L1"
kind = "straight"
length = 12.0

[[path.segments]]
name = "C1"
kind = "arc"
radius = 8.0
angle_deg = 90.0

[[path.segments]]
name = "L2"
kind = "straight"
length = 12.0

[[path.segments]]
name = "C2"
kind = "arc"
radius = 10.0
angle_deg = -90.0

[[path.segments]]
name = "L3"
kind = "straight"
length = 12.0
"""

# The paper's four laws (predictive and mpc, issue 12, have their own study: sim/limits.py).
PAPER_LAWS = [
    LawName.CLASSICAL,
    LawName.DESIRED_DEVIATION,
    LawName.BACKSTEPPING,
    LawName.LINE_SHIFT,
]
_RUNS = "".join(f'\n[[runs]]\nlaw = "{law.value}"\n' for law in PAPER_LAWS)

SMALL = {
    "paper-field.toml": 'name = "small-field"\ndescription = "short"\n'
    + _FIELD_PATH
    + _COMMON.format(seed=1)
    + "\n[start]\ns = 3.0\ntool_offset = 0.0\n"
    # as config/scenarios/paper-field.toml; at 3 m/s in R 8 m backstepping takes O 1.01 m off
    + "\n[supervisor]\nmax_tool_error = 1.0\ncapture_distance = 2.0\n"
    + '\n[implement]\nts = -2.5\nty = -0.5\nname = "rear-weeder"\n'
    + _RUNS,
    "convergence.toml": 'name = "small-convergence"\n'
    + "\n[path]\nspacing = 0.1\nsmoothing_length = 0.0\n"
    + '\n[[path.segments]]\nname = "L1"\nkind = "straight"\nlength = 40.0\n'
    + _COMMON.format(seed=2)
    + "\n[start]\ns = 3.0\ntool_offset = 1.0\n"
    + "\n[supervisor]\nmax_tool_error = 1.5\ncapture_distance = 2.0\n"  # as convergence.toml
    + _RUNS,
    "ts-sweep.toml": 'name = "small-sweep"\n'
    + _FIELD_PATH
    + _COMMON.format(seed=3)
    + "\n[start]\ns = 3.0\ntool_offset = 0.0\n"
    + "\n[supervisor]\nmax_tool_error = 1.0\n"
    + '\n[sweep]\nts = [-2.0, -1.0, 0.0, 1.0, 2.0]\nty = -0.5\nlaws = ["backstepping"]\n',
}


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Reproduction:
    folder = tmp_path_factory.mktemp("scenarios")
    for name, text in SMALL.items():
        (folder / name).write_text(text, encoding="utf-8")
    seen: list[str] = []
    reproduction = reproduce(folder, progress=seen.append)
    assert len(seen) == 4 + 4 + 5
    assert seen[0].startswith("small-field: classical")
    return reproduction


def test_reproduction_runs_every_scenario(small: Reproduction) -> None:
    assert small.field.name == "small-field"
    assert [r.run.law for r in small.field_runs] == PAPER_LAWS
    assert [r.run.law for r in small.convergence_runs] == PAPER_LAWS
    assert [r.run.implement.ts for r in small.sweep_runs] == [-2.0, -1.0, 0.0, 1.0, 2.0]
    runs = small.field_runs + small.convergence_runs + small.sweep_runs
    assert all(r.completed for r in runs)
    assert [r.outcome for r in runs] == ["ok"] * len(runs)
    assert small.theoretical_distance == pytest.approx(
        theoretical_settling_distance(PAPER.classical.kp, PAPER.classical.kd)
    )


def test_checks_agree_with_the_numbers(small: Reproduction) -> None:
    checks = {check.claim: check for check in small.checks}
    by_law = {r.run.law: r for r in small.field_runs}
    classical = error_stats(tool_errors(by_law[LawName.CLASSICAL])).median
    claim = "classical: median |y_T| equals |Ty| within 2 cm"
    assert checks[claim].passed == (abs(classical - 0.5) <= 0.02)
    names = ("L1", "C1", "L2", "C2", "L3")
    segments = stats_by_segment(by_law[LawName.CLASSICAL], names)
    claim = "classical: larger in the left curve C1 than in the right curve C2"
    assert checks[claim].passed == (segments["C1"].median > segments["C2"].median)
    for law in (LawName.DESIRED_DEVIATION, LawName.BACKSTEPPING):
        median = error_stats(tool_errors(by_law[law])).median
        assert checks[f"{law.value}: median |y_T| below 3 cm"].passed == (median < 0.03)
    conv = {r.run.law: r for r in small.convergence_runs}
    onto = checks["both offset laws bring the implement onto the line from 1 m"]
    assert onto.passed == (
        settling_distance(conv[LawName.DESIRED_DEVIATION]) is not None
        and settling_distance(conv[LawName.BACKSTEPPING]) is not None
    )
    p95 = {r.run.implement.ts: error_stats(tool_errors(r)).p95 for r in small.sweep_runs}
    growing = p95[-2.0] > p95[-1.0] > p95[0.0] and p95[2.0] > p95[1.0] > p95[0.0]
    assert checks["the error (p95 |y_T|) grows with |Ts| on each side"].passed == growing
    rear = (p95[-2.0] + p95[-1.0]) / 2.0
    front = (p95[2.0] + p95[1.0]) / 2.0
    claim = "larger behind the vehicle than ahead of it (paper, field)"
    assert checks[claim].passed == (rear > front)
    assert len(checks) == 7


def test_format_tables_contains_each_law_and_the_checks(small: Reproduction) -> None:
    text = format_tables(small)
    lines = text.splitlines()
    assert "| law | all | L1 | C1 | L2 | C2 | L3 | judged as the daemon would |" in lines
    for law in PAPER_LAWS:
        field_rows = [line for line in lines if line.startswith(f"| {law.value} |")]
        # one row in each of the field, convergence and recovery tables
        assert len(field_rows) == 3, law
    assert "| law | C1 -> L2 | C2 -> L3 |" in lines
    for ts in (-2.0, -1.0, 0.0, 1.0, 2.0):
        assert any(line.startswith(f"| {ts:+.1f} | ") for line in lines)
    for check in small.checks:
        mark = "PASS" if check.passed else "FAIL"
        assert f"- [{mark}] {check.claim}: {check.evidence}" in lines
    # the numbers are the statistics of the runs, in cm
    classical = small.field_runs[0]
    stats = stats_by_segment(classical, ("L1", "C1", "L2", "C2", "L3"))["all"]
    row = next(line for line in lines if line.startswith("| classical |"))
    assert f"{stats.median * 100:5.1f} / {stats.p95 * 100:5.1f} / {stats.max * 100:5.1f}" in row
    conv_row = [line for line in lines if line.startswith("| classical |")][1]
    assert "never (y_T -> Ty)" in conv_row
    bs_conv = [line for line in lines if line.startswith("| backstepping |")][1]
    with_ts = linear_tool_settling(LawName.BACKSTEPPING, small.field.gains, -2.5)
    assert with_ts is not None
    assert bs_conv.endswith(f"| {with_ts:.1f} m | ok |")
    assert "FAIL as the daemon would judge them" not in text
    assert f"| {small.theoretical_distance:.1f} m |" in bs_conv


def test_a_run_the_daemon_would_stop_says_so_in_the_tables(small: Reproduction) -> None:
    result = small.sweep_runs[0]
    assert result.verdict is not None
    failure = Failure("disengaged", "fault condition: tool_deviation", 12.5, 30.25)
    failed = replace(result, verdict=replace(result.verdict, failures=(failure,)))
    text = format_tables(replace(small, sweep_runs=(failed, *small.sweep_runs[1:])))
    row = next(line for line in text.splitlines() if line.startswith("| -2.0 | "))
    outcome = "FAIL (disengaged: fault condition: tool_deviation (t 12.50 s, s 30.25 m))"
    assert row.endswith(f"| {outcome} |")
    assert "1 run(s) FAIL as the daemon would judge them:" in text
    assert f"- {failed.label}: {outcome}" in text


def test_run_scenario_reports_progress(small: Reproduction) -> None:
    seen: list[str] = []
    results = run_scenario(small.field, progress=seen.append)
    assert len(results) == len(small.field.runs)
    assert seen == [
        f"small-field: {run.law.value} Ts={run.implement.ts:+.2f} Ty={run.implement.ty:+.2f}"
        for run in small.field.runs
    ]
    # deterministic: the same rows as inside the reproduction
    assert results[2].rows == small.field_runs[2].rows


# ---- the paper reproduction ---------------------------------------------------------------------


@pytest.mark.slow
def test_paper_reproduction_passes_every_check() -> None:
    reproduction = reproduce(REPO / "config" / "scenarios")
    failed = [f"{c.claim}: {c.evidence}" for c in reproduction.checks if not c.passed]
    assert not failed, failed
    assert len(reproduction.checks) == 7
    text = format_tables(reproduction)
    assert text.count("[PASS]") == 7
    assert math.isfinite(reproduction.theoretical_distance)
