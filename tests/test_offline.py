"""Tests for implementd.sim.offline: the closed loop on short fields, determinism, the telemetry
it records, and the distance/statistics helpers on synthetic results with known answers."""

from __future__ import annotations

import math
import statistics
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import LawName
from implementd.formats.telemetry import TELEMETRY_HEADER, TelemetryRow
from implementd.sim.offline import (
    ErrorStats,
    RunResult,
    error_stats,
    recovery_distance,
    run_label,
    settling_distance,
    simulate,
    stats_by_segment,
    tool_errors,
)
from implementd.sim.scenario import Run, Scenario, load_scenario

TOOL = ImplementGeometry(-2.5, -0.5, "rear-weeder")


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list):
        return "[" + ", ".join(_value(item) for item in value) + "]"
    return repr(value)


def scenario_toml(segments: list[dict[str, Any]], laws: list[str], **tables: dict[str, Any]) -> str:
    """A scenario file: noise-free sensors, 2 m/s, the paper's implement, unless overridden."""
    base: dict[str, dict[str, Any]] = {
        "path": {"spacing": 0.05, "smoothing_length": 0.0},
        "sensors": {
            "position_noise": 0.0,
            "heading_noise_deg": 0.0,
            "encoder_noise_deg": 0.0,
            "speed_noise": 0.0,
            "seed": 1,
        },
        "control": {"speed": 2.0},
        "start": {"s": 3.0, "tool_offset": 0.5},
        "implement": {"ts": TOOL.ts, "ty": TOOL.ty, "name": TOOL.name},
        # the daemon set up for these starting offsets (T 0.5 m off, O 1 m off the path)
        "supervisor": {"max_tool_error": 1.5, "capture_distance": 2.0},
    }
    for name, values in tables.items():
        if name == "start":
            base[name] = dict(values)  # tool_offset and lateral_offset exclude each other
        else:
            base.setdefault(name, {}).update(values)
    text = 'name = "short"\ndescription = "a short test field"\n'
    for name, values in base.items():
        text += f"\n[{name}]\n" + "".join(f"{k} = {_value(v)}\n" for k, v in values.items())
    for segment in segments:
        text += "\n[[path.segments]]\n" + "".join(
            f"{k} = {_value(v)}\n" for k, v in segment.items()
        )
    for law in laws:
        text += f'\n[[runs]]\nlaw = "{law}"\n'
    return text


STRAIGHT = [{"name": "L1", "kind": "straight", "length": 40.0}]
CURVED = [
    {"name": "L1", "kind": "straight", "length": 12.0},
    {"name": "C1", "kind": "arc", "radius": 8.0, "angle_deg": 90.0},
    {"name": "L2", "kind": "straight", "length": 12.0},
]
ALL_LAWS = [law.value for law in LawName]


def load(tmp_path: Path, text: str, name: str = "s.toml") -> Scenario:
    file = tmp_path / name
    file.write_text(text, encoding="utf-8")
    return load_scenario(file)


@pytest.fixture(scope="module")
def straight(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    return load(tmp_path_factory.mktemp("straight"), scenario_toml(STRAIGHT, ALL_LAWS))


@pytest.fixture(scope="module")
def straight_results(straight: Scenario) -> dict[LawName, RunResult]:
    return {run.law: simulate(straight, run) for run in straight.runs}


# ---- closed loop on a straight ------------------------------------------------------------------


@pytest.mark.parametrize(
    "law", [LawName.DESIRED_DEVIATION, LawName.BACKSTEPPING, LawName.LINE_SHIFT]
)
def test_offset_laws_bring_the_implement_onto_the_line(
    straight_results: dict[LawName, RunResult], law: LawName
) -> None:
    result = straight_results[law]
    assert result.completed
    assert result.stop_reason == "path end"
    errors = tool_errors(result)
    assert errors[0] == pytest.approx(0.5, abs=1e-6)  # T starts exactly 0.5 m left
    assert abs(errors[-1]) < 0.02
    # T is behind O: turning O back first swings T further out, but never past twice the start
    assert np.nanmax(np.abs(errors)) < 1.0
    distance = settling_distance(result, band=0.05)
    assert distance is not None
    assert distance < 30.0
    assert result.cannot_command_ticks == 1  # the first tick only, from standstill


def test_classical_leaves_the_implement_at_ty(
    straight_results: dict[LawName, RunResult],
) -> None:
    result = straight_results[LawName.CLASSICAL]
    errors = tool_errors(result)
    assert abs(errors[-1]) == pytest.approx(abs(TOOL.ty), abs=0.02)
    assert errors[-1] == pytest.approx(TOOL.ty, abs=0.02)  # O on the line, T 0.5 m right
    assert abs(result.rows[-1].lat_err) < 0.02
    assert settling_distance(result) is None


def test_desired_deviation_regulates_o_to_minus_ty(
    straight_results: dict[LawName, RunResult],
) -> None:
    last = straight_results[LawName.DESIRED_DEVIATION].rows[-1]
    assert last.lat_err == pytest.approx(-TOOL.ty, abs=0.02)


def test_runs_end_at_the_path_end(
    straight: Scenario, straight_results: dict[LawName, RunResult]
) -> None:
    for result in straight_results.values():
        assert result.rows[-1].s >= straight.path.length - straight.end_margin - 0.1
        assert result.rows[-1].s < straight.path.length


def test_telemetry_rows_on_a_straight(
    straight: Scenario, straight_results: dict[LawName, RunResult]
) -> None:
    result = straight_results[LawName.BACKSTEPPING]
    period = 1.0 / straight.control_rate
    limit = straight.vehicle.max_steering_angle
    assert set(TELEMETRY_HEADER) == set(TelemetryRow.__slots__)
    for index, row in enumerate(result.rows):
        assert row.t == index * period
        # the path runs east from the origin: s = x, y = lateral, psi = angular
        assert row.s == pytest.approx(row.x, abs=1e-9)
        assert row.lat_err == pytest.approx(row.y, abs=1e-9)
        assert row.ang_err == pytest.approx(row.psi, abs=1e-12)
        assert row.curvature == 0.0
        assert row.segment == "L1"
        # the vehicle starts from rest: v = 0 at the first tick, where no law can command: the
        # daemon HOLDs the measured angle there, sent enabled, so delta_cmd is that angle
        assert row.v == (2.0 if index else 0.0)
        assert row.delta_cmd is not None
        if index == 0:
            assert row.delta_cmd == row.delta_meas
            assert result.law_columns[0].endswith(",speed-too-low,hold")
        assert result.supervisor[index] == ("engaged", "")
        assert row.delta_cmd is None or abs(row.delta_cmd) <= limit + 1e-12
        assert abs(row.delta_meas) <= limit + 1e-12
        # exact T lateral on a straight
        tool = row.y + TOOL.ts * math.sin(row.psi) + TOOL.ty * math.cos(row.psi)
        assert row.tool_err == pytest.approx(tool, abs=1e-9)
    ticks = [row.t for row in result.rows]
    assert ticks == sorted(ticks)


def test_meta_describes_the_run(
    straight: Scenario, straight_results: dict[LawName, RunResult]
) -> None:
    result = straight_results[LawName.DESIRED_DEVIATION]
    assert result.meta["law"] == "desired-deviation"
    assert result.meta["ts"] == -2.5
    assert result.meta["ty"] == -0.5
    assert result.meta["implement"] == "rear-weeder"
    assert result.meta["scenario"] == "short"
    assert result.meta["seed"] == 1
    assert result.meta["speed"] == 2.0
    assert result.meta["control_rate"] == 50.0
    assert result.meta["tool_error"] == "formula"
    assert result.meta["segments"] == [["L1", 0.0, 40.0]]
    assert result.meta["label"] == "desired-deviation Ts=-2.50 Ty=-0.50"
    assert result.label == result.meta["label"]
    assert run_label(Run(LawName.LINE_SHIFT, ImplementGeometry(1.0, 0.25))) == (
        "line-shift Ts=+1.00 Ty=+0.25"
    )


# ---- determinism --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def noisy(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    text = scenario_toml(
        [{"name": "L1", "kind": "straight", "length": 12.0}],
        ["backstepping"],
        sensors={
            "position_noise": 0.02,
            "heading_noise_deg": 0.2,
            "encoder_noise_deg": 0.1,
            "speed_noise": 0.01,
            "seed": 7,
        },
    )
    return load(tmp_path_factory.mktemp("noisy"), text)


def test_same_seed_same_rows(noisy: Scenario) -> None:
    first = simulate(noisy, noisy.runs[0])
    second = simulate(noisy, noisy.runs[0])
    assert first.rows == second.rows
    assert len(first.rows) > 100


def test_other_seed_other_rows(noisy: Scenario) -> None:
    first = simulate(noisy, noisy.runs[0])
    other = simulate(replace(noisy, sensors=replace(noisy.sensors, seed=8)), noisy.runs[0])
    assert first.rows != other.rows
    assert [r.delta_meas for r in first.rows[:50]] != [r.delta_meas for r in other.rows[:50]]
    # the noise is small: both still end near the line
    assert abs(tool_errors(first)[-1]) < 0.2
    assert abs(tool_errors(other)[-1]) < 0.2


# ---- telemetry on a curved field ----------------------------------------------------------------


@pytest.fixture(scope="module")
def curved(tmp_path_factory: pytest.TempPathFactory) -> tuple[Scenario, RunResult]:
    text = scenario_toml(CURVED, ["backstepping"], start={"s": 1.0, "tool_offset": 0.0})
    scenario = load(tmp_path_factory.mktemp("curved"), text)
    return scenario, simulate(scenario, scenario.runs[0])


def test_segment_labels_follow_s(curved: tuple[Scenario, RunResult]) -> None:
    scenario, result = curved
    labels = [row.segment for row in result.rows]
    for row in result.rows:
        assert row.segment == scenario.segment_at(row.s)
    order = [name for index, name in enumerate(labels) if index == 0 or labels[index - 1] != name]
    assert order == ["L1", "C1", "L2"]
    in_curve = [row.curvature for row in result.rows if row.segment == "C1"]
    assert np.median(in_curve) == pytest.approx(1.0 / 8.0, rel=1e-3)


def test_tool_err_is_none_only_where_t_is_off_the_path(curved: tuple[Scenario, RunResult]) -> None:
    _, result = curved
    off = []
    for row in result.rows:
        # T's along-track position on L1 (east from the origin), while O is still on L1
        tx = row.x + TOOL.ts * math.cos(row.psi) - TOOL.ty * math.sin(row.psi)
        if row.s < 6.0 and abs(tx) > 1e-6:
            assert (row.tool_err is None) == (tx < 0.0), row
        if row.tool_err is None:
            off.append(row.s)
    # O starts at s = 1 m with T 2.5 m behind it: T is off the path until O reaches 2.5 m
    assert min(off) == pytest.approx(1.0, abs=1e-6)
    assert max(off) == pytest.approx(2.5, abs=0.05)
    assert all(row.tool_err is not None for row in result.rows if row.s > 2.6)


def test_exact_tool_error_cannot_command_while_t_is_off_the_path(tmp_path: Path) -> None:
    text = scenario_toml(
        CURVED,
        ["backstepping"],
        start={"s": 1.0, "tool_offset": 0.0},
        control={"tool_error": "exact"},
    )
    scenario = load(tmp_path, text)
    result = simulate(scenario, scenario.runs[0])
    off = sum(row.tool_err is None for row in result.rows)
    assert off > 10
    assert abs(result.cannot_command_ticks - off) <= 3  # estimate vs truth at the boundary
    held = [row for row in result.rows if row.delta_cmd is None]
    assert len(held) == result.cannot_command_ticks
    assert result.completed


def test_duration_limit_stops_the_run(tmp_path: Path) -> None:
    scenario = load(
        tmp_path, scenario_toml(STRAIGHT, ["backstepping"], control={"duration_limit": 1.0})
    )
    result = simulate(scenario, scenario.runs[0])
    assert not result.completed
    assert result.stop_reason == "duration limit"
    assert len(result.rows) == 50


def test_leaving_the_capture_distance_stops_the_run(tmp_path: Path) -> None:
    text = scenario_toml(STRAIGHT, ["backstepping"], start={"s": 3.0, "lateral_offset": 30.0})
    scenario = load(tmp_path, text)
    result = simulate(scenario, scenario.runs[0])
    assert not result.completed
    assert result.stop_reason == "vehicle left the path's capture distance"
    assert result.rows == ()


# ---- helpers on synthetic results ---------------------------------------------------------------


def synthetic(
    errors: list[float | None], s: list[float] | None = None, segments: list[str] | None = None
) -> RunResult:
    s = [float(i) for i in range(len(errors))] if s is None else s
    segments = ["L1"] * len(errors) if segments is None else segments
    rows = tuple(
        TelemetryRow(
            t=0.1 * i,
            s=s[i],
            segment=segments[i],
            x=s[i],
            y=0.0,
            psi=0.0,
            lat_err=0.0,
            ang_err=0.0,
            curvature=0.0,
            tool_err=errors[i],
            delta_cmd=0.0,
            delta_meas=0.0,
            v=1.0,
        )
        for i in range(len(errors))
    )
    return RunResult(
        run=Run(LawName.BACKSTEPPING, TOOL),
        rows=rows,
        completed=True,
        stop_reason="path end",
        cannot_command_ticks=0,
        saturated_ticks=0,
    )


@pytest.mark.parametrize(
    ("errors", "s", "band", "want"),
    [
        ([0.5, 0.3, 0.1, 0.04, 0.06, 0.03, 0.01, 0.0], None, 0.05, 5.0),
        ([0.5, 0.3, 0.1, 0.04, 0.06, 0.03, 0.01, 0.0], None, 0.2, 2.0),
        ([0.5, 0.3, 0.1, 0.04, 0.06, 0.03, 0.01, 0.0], None, 0.02, 6.0),
        ([0.01, -0.02, 0.0], None, 0.05, 0.0),  # never outside
        ([0.5, -0.3, 0.01], [10.0, 12.5, 15.0], 0.05, 5.0),  # from the first s
        ([0.01, None, 0.01], None, 0.05, 2.0),  # T off the path counts as outside
        ([0.5, -0.05, 0.0], None, 0.05, 2.0),  # the band itself is outside
        ([0.5, 0.01, 0.2], None, 0.05, None),  # ends outside
        ([0.5, 0.01, None], None, 0.05, None),  # ends off the path
        ([], None, 0.05, None),
    ],
)
def test_settling_distance(
    errors: list[float | None], s: list[float] | None, band: float, want: float | None
) -> None:
    assert settling_distance(synthetic(errors, s), band=band) == want


def _brute_settling(errors: list[float | None], s: list[float], band: float) -> float | None:
    inside = [e is not None and abs(e) < band for e in errors]
    if not inside or not inside[-1]:
        return None
    k = len(inside) - 1
    while k > 0 and inside[k - 1]:
        k -= 1
    return s[k] - s[0]


ERR = st.one_of(st.none(), st.floats(-1.0, 1.0))


@given(st.lists(st.tuples(ERR, st.floats(0.01, 2.0)), max_size=40), st.floats(0.01, 0.5))
def test_settling_distance_property(data: list[tuple[float | None, float]], band: float) -> None:
    errors = [e for e, _ in data]
    s = list(np.cumsum([step for _, step in data])) if data else []
    want = _brute_settling(errors, [float(v) for v in s], band)
    got = settling_distance(synthetic(errors, [float(v) for v in s]), band=band)
    assert got == (None if want is None else pytest.approx(want))


def test_recovery_distance() -> None:
    segments = ["C1"] * 3 + ["L2"] * 6 + ["C2"] * 2
    errors: list[float | None] = [0.3, 0.2, 0.2, 0.2, 0.1, 0.06, 0.01, 0.02, 0.0, 0.3, 0.3]
    s = [float(10 + i) for i in range(len(errors))]
    result = synthetic(errors, s, segments)
    assert recovery_distance(result, "L2") == 3.0  # L2 starts at s = 13, inside from s = 16
    assert recovery_distance(result, "L2", band=0.15) == 1.0
    assert recovery_distance(result, "C2") is None  # ends outside
    assert recovery_distance(result, "L3") is None  # not driven
    calm = synthetic([0.3, 0.01, 0.0], [0.0, 1.0, 2.0], ["C1", "L2", "L2"])
    assert recovery_distance(calm, "L2") == 0.0
    off = synthetic([0.3, 0.01, None], [0.0, 1.0, 2.0], ["C1", "L2", "L2"])
    assert recovery_distance(off, "L2") is None


@given(
    st.lists(st.tuples(ERR, st.sampled_from(["A", "B"])), min_size=1, max_size=40),
    st.floats(0.01, 0.5),
)
def test_recovery_distance_property(data: list[tuple[float | None, str]], band: float) -> None:
    errors = [e for e, _ in data]
    labels = [label for _, label in data]
    s = [0.5 * i for i in range(len(data))]
    result = synthetic(errors, s, labels)
    for name in ("A", "B"):
        picked = [i for i, label in enumerate(labels) if label == name]
        want = (
            _brute_settling([errors[i] for i in picked], [s[i] for i in picked], band)
            if picked
            else None
        )
        got = recovery_distance(result, name, band=band)
        assert got == (None if want is None else pytest.approx(want))


def test_error_stats_known_values() -> None:
    stats = error_stats(np.array([-3.0, 1.0, 2.0, math.nan, 4.0]))
    # |values| sorted: 1, 2, 3, 4; p95 by linear interpolation at rank 0.95 * 3 = 2.85
    assert stats == ErrorStats(count=4, median=2.5, p95=pytest.approx(3.85), max=4.0)  # type: ignore[arg-type]  # approx in ==
    empty = error_stats(np.array([math.nan, math.inf]))
    assert empty.count == 0
    assert math.isnan(empty.median)
    assert math.isnan(empty.p95)
    assert math.isnan(empty.max)


def _percentile(sorted_values: list[float], q: float) -> float:
    rank = q * (len(sorted_values) - 1)
    low = math.floor(rank)
    high = min(low + 1, len(sorted_values) - 1)
    return sorted_values[low] + (rank - low) * (sorted_values[high] - sorted_values[low])


@given(st.lists(st.one_of(st.floats(-10.0, 10.0), st.just(math.nan)), max_size=60))
def test_error_stats_property(values: list[float]) -> None:
    stats = error_stats(np.array(values, dtype=float))
    finite = sorted(abs(v) for v in values if math.isfinite(v))
    assert stats.count == len(finite)
    if finite:
        assert stats.median == pytest.approx(statistics.median(finite))
        assert stats.p95 == pytest.approx(_percentile(finite, 0.95))
        assert stats.max == max(finite)
        assert stats.median <= stats.p95 <= stats.max


def test_stats_by_segment_and_tool_errors() -> None:
    result = synthetic([0.1, -0.2, None, 0.4, -0.6], segments=["L1", "L1", "C1", "C1", "C1"])
    errors = tool_errors(result)
    assert errors[:2] == pytest.approx([0.1, -0.2])
    assert math.isnan(errors[2])
    stats = stats_by_segment(result, ("L1", "C1", "L2"))
    assert set(stats) == {"all", "L1", "C1", "L2"}
    assert stats["all"].count == 4
    assert stats["L1"].median == pytest.approx(0.15)
    assert stats["C1"].count == 2
    assert stats["C1"].max == pytest.approx(0.6)
    assert stats["L2"].count == 0
