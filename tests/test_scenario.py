"""Tests for implementd.sim.scenario (and offline.start_state): files load, segments are built
to their closed forms, every bad key is named, sweeps multiply runs, T starts where asked."""

from __future__ import annotations

import copy
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from implementd.core.angles import wrap_angle
from implementd.core.geometry import ImplementGeometry, tool_point
from implementd.core.laws import BacksteppingGains, ClassicalGains, LawName
from implementd.core.path import MatchStatus, PathTracker
from implementd.errors import ImplementdError, ScenarioError
from implementd.sim.offline import start_state
from implementd.sim.scenario import Run, Scenario, StartPose, build_segments, load_scenario

REPO = Path(__file__).resolve().parents[1]
SCENARIO_FILES = sorted((REPO / "config" / "scenarios").glob("*.toml"))


# ---- a tiny TOML writer (scalars, arrays of scalars, tables, arrays of tables) ----------------


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_value(item) for item in value) + "]"
    raise TypeError(value)


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def to_toml(data: dict[str, Any], prefix: str = "") -> str:
    lines: list[str] = []
    nested: list[tuple[str, Any]] = []
    for key, value in data.items():
        if isinstance(value, dict) or _is_table_array(value):
            nested.append((key, value))
        else:
            lines.append(f"{key} = {_value(value)}")
    text = "\n".join(lines) + ("\n" if lines else "")
    for key, value in nested:
        name = f"{prefix}.{key}" if prefix else key
        if isinstance(value, dict):
            text += f"\n[{name}]\n" + to_toml(value, name)
        else:
            for item in value:
                text += f"\n[[{name}]]\n" + to_toml(item, name)
    return text


BASE: dict[str, Any] = {
    "name": "unit",
    "description": "a test field",
    "path": {
        "spacing": 0.05,
        "smoothing_length": 0.0,
        "segments": [
            {"name": "L1", "kind": "straight", "length": 20.0},
            {"name": "C1", "kind": "arc", "radius": 10.0, "angle_deg": 90.0},
            {"name": "L2", "kind": "straight", "length": 10.0},
            {"name": "C2", "kind": "arc", "radius": 15.0, "angle_deg": -90.0},
            {"name": "L3", "kind": "straight", "length": 10.0},
        ],
    },
    "vehicle": {"wheelbase": 1.2, "antenna": [0.6, 0.0, 1.5]},
    "sensors": {"gnss_rate": 10.0, "position_noise": 0.0, "seed": 5},
    "control": {"speed": 2.0, "k_y": 0.21, "k_theta": 0.63},
    "start": {"s": 4.0, "tool_offset": 0.0},
    "implement": {"ts": -2.5, "ty": -0.5, "name": "rear-weeder"},
    "runs": [{"law": "classical"}, {"law": "backstepping", "ts": 1.0}],
}


def write(tmp_path: Path, data: dict[str, Any], name: str = "scenario.toml") -> Path:
    file = tmp_path / name
    file.write_text(to_toml(data), encoding="utf-8")
    return file


def variant(**changes: Any) -> dict[str, Any]:
    """BASE with dotted-key changes; a value of None deletes the key."""
    data = copy.deepcopy(BASE)
    for dotted, value in changes.items():
        parts = dotted.split("__")
        node: Any = data
        for part in parts[:-1]:
            node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
        if value is None:
            del node[parts[-1]]
        elif isinstance(node, list):
            node[int(parts[-1])] = value
        else:
            node[parts[-1]] = value
    return data


def load(tmp_path: Path, data: dict[str, Any]) -> Scenario:
    return load_scenario(write(tmp_path, data))


def load_error(tmp_path: Path, data: dict[str, Any]) -> ScenarioError:
    with pytest.raises(ScenarioError) as excinfo:
        load(tmp_path, data)
    return excinfo.value


# ---- the shipped scenarios ---------------------------------------------------------------------


@pytest.mark.parametrize("file", SCENARIO_FILES, ids=[f.stem for f in SCENARIO_FILES])
def test_every_shipped_scenario_loads(file: Path) -> None:
    scenario = load_scenario(file)
    assert scenario.runs
    assert scenario.segments[0].start == 0.0
    for before, after in zip(scenario.segments, scenario.segments[1:], strict=False):
        assert after.start == pytest.approx(before.end)
    total = scenario.segments[-1].end
    # smoothing_length = 2 m rounds the curvature steps; the length stays within a millimetre
    assert scenario.path.length == pytest.approx(total, abs=1e-3)
    assert scenario.start.s < scenario.path.length
    for run in scenario.runs:
        assert run.implement.reach < 1.0 / max(scenario.path.max_abs_curvature, 1e-9)


def test_paper_field_matches_its_description() -> None:
    scenario = load_scenario(REPO / "config" / "scenarios" / "paper-field.toml")
    names = [segment.name for segment in scenario.segments]
    assert names == ["L1", "C1", "L2", "C2", "L3"]
    c1, c2 = scenario.segments[1], scenario.segments[3]
    assert c1.curvature == pytest.approx(0.1)
    assert c2.curvature == pytest.approx(-1.0 / 15.0)
    assert c1.end - c1.start == pytest.approx(10.0 * math.pi / 2.0)
    assert c2.end - c2.start == pytest.approx(15.0 * math.pi / 2.0)
    # the paper field runs the four laws of the paper; predictive and mpc are issue 12's study
    assert [run.law for run in scenario.runs] == [
        law for law in LawName if law not in (LawName.PREDICTIVE, LawName.MPC)
    ]
    assert scenario.speed == 0.75
    assert scenario.gains.backstepping == BacksteppingGains(0.21, 0.63)
    assert scenario.gains.classical == ClassicalGains.matching(BacksteppingGains(0.21, 0.63))


def test_ts_sweep_expands_to_nine_backstepping_runs() -> None:
    scenario = load_scenario(REPO / "config" / "scenarios" / "ts-sweep.toml")
    assert [run.implement.ts for run in scenario.runs] == [-2.0 + 0.5 * i for i in range(9)]
    assert {run.law for run in scenario.runs} == {LawName.BACKSTEPPING}
    assert {run.implement.ty for run in scenario.runs} == {-0.5}


# ---- built segments: closed forms --------------------------------------------------------------


def test_segments_closed_form(tmp_path: Path) -> None:
    scenario = load(tmp_path, BASE)
    expected = [
        ("L1", 20.0, 0.0),
        ("C1", 10.0 * math.pi / 2.0, 0.1),
        ("L2", 10.0, 0.0),
        ("C2", 15.0 * math.pi / 2.0, -1.0 / 15.0),
        ("L3", 10.0, 0.0),
    ]
    start = 0.0
    for segment, (name, length, curvature) in zip(scenario.segments, expected, strict=True):
        assert segment.name == name
        assert segment.start == pytest.approx(start)
        assert segment.end - segment.start == pytest.approx(length)
        assert segment.curvature == pytest.approx(curvature)
        start += length
    assert scenario.path.length == pytest.approx(start, abs=1e-6)


def test_path_curvature_and_heading_follow_the_segments(tmp_path: Path) -> None:
    scenario = load(tmp_path, BASE)
    path = scenario.path
    for segment in scenario.segments:
        middle = 0.5 * (segment.start + segment.end)
        assert path.curvature_at(middle) == pytest.approx(segment.curvature, abs=1e-6)
    l2 = scenario.segments[2]
    l3 = scenario.segments[4]
    # +90 deg (left) from east: north; then -90 deg (right): east again.
    assert path.heading_at(0.5 * (l2.start + l2.end)) == pytest.approx(math.pi / 2.0, abs=1e-6)
    assert path.heading_at(0.5 * (l3.start + l3.end)) == pytest.approx(0.0, abs=1e-6)
    # end point: 20 + 10 (C1) east, 10 (C1) + 10 (L2) north, then C2 +15 east +15 north, L3 +10
    end = path.point_at(path.length)
    assert end[0] == pytest.approx(20.0 + 10.0 + 15.0 + 10.0, abs=1e-6)
    assert end[1] == pytest.approx(10.0 + 10.0 + 15.0, abs=1e-6)


def test_smoothed_shipped_path_keeps_segment_headings(tmp_path: Path) -> None:
    scenario = load(tmp_path, variant(path__smoothing_length=2.0))
    l2 = scenario.segments[2]
    assert scenario.path.heading_at(0.5 * (l2.start + l2.end)) == pytest.approx(
        math.pi / 2.0, abs=1e-4
    )
    assert scenario.path.length == pytest.approx(scenario.segments[-1].end, abs=1e-3)


def test_segment_at_labels(tmp_path: Path) -> None:
    scenario = load(tmp_path, BASE)
    segs = scenario.segments
    for segment in segs:
        assert scenario.segment_at(0.5 * (segment.start + segment.end)) == segment.name
        assert scenario.segment_at(segment.start) == segment.name  # half-open [start, end)
    assert scenario.segment_at(math.nextafter(segs[1].start, -math.inf)) == "L1"
    assert scenario.segment_at(-1.0) == "L1"
    assert scenario.segment_at(segs[-1].end) == "L3"
    assert scenario.segment_at(segs[-1].end + 50.0) == "L3"


def _chord_end(specs: list[tuple[str, str, float, float]]) -> tuple[float, float, float]:
    """End point and heading by chords: an arc of radius R, angle a moves 2 R sin(|a|/2)
    along heading + a/2 (independent of the module's sin/cos-difference form)."""
    x = y = heading = 0.0
    for _, kind, size, angle in specs:
        if kind == "straight":
            x += size * math.cos(heading)
            y += size * math.sin(heading)
        else:
            chord = 2.0 * size * math.sin(abs(angle) / 2.0)
            x += chord * math.cos(heading + angle / 2.0)
            y += chord * math.sin(heading + angle / 2.0)
            heading += angle
    return x, y, heading


SPEC = st.one_of(
    st.tuples(st.just("straight"), st.floats(0.5, 40.0), st.just(0.0)),
    st.tuples(
        st.just("arc"),
        st.floats(2.0, 40.0),
        st.floats(0.1, 3.0).flatmap(lambda a: st.sampled_from([a, -a])),
    ),
)


@settings(max_examples=60, deadline=None)
@given(st.lists(SPEC, min_size=1, max_size=5))
def test_build_segments_property(raw: list[tuple[str, float, float]]) -> None:
    specs = [(f"S{i}", kind, size, angle) for i, (kind, size, angle) in enumerate(raw)]
    points, segments = build_segments(specs, 0.25)
    expected_lengths = [size if kind == "straight" else size * abs(a) for _, kind, size, a in specs]
    assert [seg.end - seg.start for seg in segments] == pytest.approx(expected_lengths)
    assert segments[-1].end == pytest.approx(sum(expected_lengths))
    for seg, (_, kind, size, angle) in zip(segments, specs, strict=True):
        assert seg.curvature == (
            0.0 if kind == "straight" else pytest.approx(math.copysign(1 / size, angle))
        )
    x, y, heading = _chord_end(specs)
    assert points[0] == pytest.approx([0.0, 0.0])
    assert points[-1] == pytest.approx([x, y], abs=1e-7)
    steps = np.hypot(*np.diff(points, axis=0).T)
    assert steps.max() <= 0.25 + 1e-9  # no chord longer than the spacing
    last = points[-1] - points[-2]
    assert wrap_angle(math.atan2(last[1], last[0]) - heading) == pytest.approx(0.0, abs=0.25 / 2)


# ---- errors naming the key ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("where", "key"),
    [
        ("colour", "colour"),
        ("path__colour", "path.colour"),
        ("path__segments__1__colour", "path.segments[1].colour"),
        ("vehicle__colour", "vehicle.colour"),
        ("sensors__colour", "sensors.colour"),
        ("control__colour", "control.colour"),
        ("start__colour", "start.colour"),
        ("implement__colour", "implement.colour"),
        ("runs__0__colour", "runs[0].colour"),
        ("sweep__colour", "sweep.colour"),
    ],
)
def test_unknown_key_in_each_table(tmp_path: Path, where: str, key: str) -> None:
    err = load_error(tmp_path, variant(**{where: "blue"}))
    assert err.key == key
    assert "unknown key" in err.reason


@pytest.mark.parametrize(
    ("where", "value", "key"),
    [
        ("control__speed", "fast", "control.speed"),
        ("vehicle__wheelbase", True, "vehicle.wheelbase"),
        ("sensors__seed", 1.5, "sensors.seed"),
        ("path__segments__0__length", "20", "path.segments[0].length"),
        ("vehicle__antenna", [0.6, 0.0], "vehicle.antenna"),
        ("runs__0__law", "pid", "runs[0].law"),
        ("path__segments__0__kind", "spiral", "path.segments[0].kind"),
        ("control__tool_error", "guess", "control.tool_error"),
        ("implement__name", 3, "implement.name"),
        ("path", 3, "path"),
    ],
)
def test_wrong_type_or_choice(tmp_path: Path, where: str, value: Any, key: str) -> None:
    assert load_error(tmp_path, variant(**{where: value})).key == key


@pytest.mark.parametrize(
    ("where", "value", "key"),
    [
        ("control__speed", 0.0, "control.speed"),
        ("control__speed", 40.0, "control.speed"),
        ("control__k_y", 0.0, "control.k_y"),  # low_open
        ("control__k_theta", -0.1, "control.k_theta"),
        ("control__rate", 5.0, "control.rate"),
        ("vehicle__max_steering_deg", 85.0, "vehicle.max_steering_deg"),
        ("sensors__gnss_rate", 0.1, "sensors.gnss_rate"),
        ("sensors__seed", -1, "sensors.seed"),
        ("path__spacing", 2.0, "path.spacing"),
        ("path__segments__1__radius", 0.1, "path.segments[1].radius"),
        ("path__segments__1__angle_deg", 800.0, "path.segments[1].angle_deg"),
        ("path__segments__0__length", 0.0, "path.segments[0].length"),
        ("start__heading_offset_deg", 95.0, "start.heading_offset_deg"),
        ("start__tool_offset", 60.0, "start.tool_offset"),
        ("implement__ts", 25.0, "implement.ts"),
        ("runs__1__ty", -21.0, "runs[1].ty"),
    ],
)
def test_out_of_range(tmp_path: Path, where: str, value: Any, key: str) -> None:
    err = load_error(tmp_path, variant(**{where: value}))
    assert err.key == key
    assert "must be in" in err.reason


def test_arc_with_zero_angle(tmp_path: Path) -> None:
    err = load_error(tmp_path, variant(path__segments__1__angle_deg=0.0))
    assert err.key == "path.segments[1].angle_deg"
    assert "0" in err.reason


def test_missing_segment_fields(tmp_path: Path) -> None:
    assert load_error(tmp_path, variant(path__segments__1__radius=None)).key == (
        "path.segments[1].radius"
    )
    assert load_error(tmp_path, variant(path__segments__0__name=None)).key == (
        "path.segments[0].name"
    )
    assert load_error(tmp_path, variant(path__segments=None)).key == "path.segments"
    assert load_error(tmp_path, variant(path=None)).key == "path"


def test_straight_with_a_radius_is_an_unknown_key(tmp_path: Path) -> None:
    err = load_error(tmp_path, variant(path__segments__0__radius=5.0))
    assert err.key == "path.segments[0].radius"


def test_path_file_and_segments_together(tmp_path: Path) -> None:
    err = load_error(tmp_path, variant(path__file="track.csv"))
    assert err.key == "path.file"
    assert "not both" in err.reason


def test_both_start_offsets(tmp_path: Path) -> None:
    err = load_error(tmp_path, variant(start__lateral_offset=0.2))
    assert err.key == "start.lateral_offset"


def test_missing_file_names_it(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError) as excinfo:
        load_scenario(tmp_path / "absent.toml")
    assert excinfo.value.key == str(tmp_path / "absent.toml")


# ---- values read -------------------------------------------------------------------------------


def test_values_are_converted_to_si(tmp_path: Path) -> None:
    data = variant(
        vehicle__max_steering_deg=25.0,
        vehicle__max_steering_rate_deg_s=45.0,
        vehicle__side_slip_deg=-2.0,
        sensors__heading_noise_deg=0.2,
        sensors__encoder_noise_deg=0.1,
        start__heading_offset_deg=10.0,
        control__kp=0.5,
    )
    scenario = load(tmp_path, data)
    assert scenario.vehicle.max_steering_angle == pytest.approx(math.radians(25.0))
    assert scenario.vehicle.max_steering_rate == pytest.approx(math.radians(45.0))
    assert scenario.vehicle.side_slip == pytest.approx(math.radians(-2.0))
    assert scenario.sensors.heading_noise == pytest.approx(math.radians(0.2))
    assert scenario.sensors.encoder_noise == pytest.approx(math.radians(0.1))
    assert scenario.start.heading_offset == pytest.approx(math.radians(10.0))
    assert scenario.gains.classical.kp == 0.5
    assert scenario.gains.classical.kd == 0.63  # matched to k_theta when not given
    assert scenario.sensors.antenna.x == 0.6
    assert scenario.sensors.antenna.z == 1.5
    assert scenario.name == "unit"
    assert scenario.description == "a test field"


def test_runs_inherit_the_implement(tmp_path: Path) -> None:
    scenario = load(tmp_path, BASE)
    assert scenario.runs == (
        Run(LawName.CLASSICAL, ImplementGeometry(-2.5, -0.5, "rear-weeder")),
        Run(LawName.BACKSTEPPING, ImplementGeometry(1.0, -0.5, "rear-weeder")),
    )


def test_no_runs_means_one_backstepping_run(tmp_path: Path) -> None:
    scenario = load(tmp_path, variant(runs=None))
    assert [run.law for run in scenario.runs] == [LawName.BACKSTEPPING]
    assert scenario.runs[0].implement.ts == -2.5


def test_name_defaults_to_file_stem(tmp_path: Path) -> None:
    data = variant(name=None)
    scenario = load_scenario(write(tmp_path, data, "my-field.toml"))
    assert scenario.name == "my-field"


def test_sweep_multiplies_runs(tmp_path: Path) -> None:
    data = variant(
        sweep={"ts": [-1.0, 0.0, 2.0], "ty": 0.3, "laws": ["backstepping", "desired-deviation"]}
    )
    scenario = load(tmp_path, data)
    assert len(scenario.runs) == 2 + 2 * 3  # the two [[runs]] plus laws x Ts
    swept = scenario.runs[2:]
    assert [(run.law, run.implement.ts) for run in swept] == [
        (law, ts)
        for law in (LawName.BACKSTEPPING, LawName.DESIRED_DEVIATION)
        for ts in (-1.0, 0.0, 2.0)
    ]
    assert {run.implement.ty for run in swept} == {0.3}


def test_sweep_defaults_to_backstepping_and_implement_ty(tmp_path: Path) -> None:
    scenario = load(tmp_path, variant(runs=None, sweep={"ts": [0.5, 1.5]}))
    assert [(r.law, r.implement.ts, r.implement.ty) for r in scenario.runs] == [
        (LawName.BACKSTEPPING, 0.5, -0.5),
        (LawName.BACKSTEPPING, 1.5, -0.5),
    ]


@pytest.mark.parametrize("bad", [25.0, -100.0])
def test_sweep_ts_out_of_range_names_the_key(tmp_path: Path, bad: float) -> None:
    # Regression: a sweep Ts beyond the runs' bounds was accepted up to 50 m and beyond that
    # failed as a GeometryError without any key.
    err = load_error(tmp_path, variant(sweep={"ts": [0.0, bad]}))
    assert err.key == "sweep.ts"


def test_sweep_bad_law(tmp_path: Path) -> None:
    err = load_error(tmp_path, variant(sweep={"ts": [0.0], "laws": ["backstepping", "pid"]}))
    assert err.key == "sweep.laws"


def test_path_file_relative_to_the_scenario(tmp_path: Path) -> None:
    (tmp_path / "fields").mkdir()
    track = tmp_path / "fields" / "track.csv"
    xs = np.linspace(0.0, 30.0, 61)
    track.write_text("x,y\n" + "".join(f"{x:.3f},0.0\n" for x in xs), encoding="utf-8")
    data = variant(path={"file": "track.csv", "smoothing_length": 0.0})
    scenario = load_scenario(write(tmp_path / "fields", data))
    assert scenario.path.length == pytest.approx(30.0, abs=1e-6)
    assert [(s.name, s.start) for s in scenario.segments] == [("path", 0.0)]
    assert scenario.segments[0].end == pytest.approx(30.0, abs=1e-6)


def test_missing_path_file_is_an_implementd_error(tmp_path: Path) -> None:
    with pytest.raises(ImplementdError):
        load(tmp_path, variant(path={"file": "nowhere.csv"}))


# ---- start_state: T exactly at the requested offset --------------------------------------------


def _tool_match(scenario: Scenario, run: Run) -> tuple[float, float, MatchStatus]:
    pose = start_state(scenario, run).pose
    tx, ty = tool_point(pose.x, pose.y, pose.yaw, run.implement)
    match = PathTracker(scenario.path, capture_distance=100.0).project(tx, ty, pose.yaw)
    assert match is not None
    return match.lateral, match.s, match.status


@pytest.fixture(scope="module")
def straight(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    data = variant(
        path={
            "smoothing_length": 0.0,
            "segments": [{"name": "L1", "kind": "straight", "length": 30.0}],
        }
    )
    return load_scenario(write(tmp_path_factory.mktemp("straight"), data))


@settings(max_examples=40, deadline=None)
@given(
    ts=st.floats(-3.0, 3.0),
    ty=st.floats(-2.0, 2.0),
    offset=st.floats(-1.5, 1.5),
    heading_deg=st.floats(-30.0, 30.0),
)
def test_start_state_puts_t_at_tool_offset(
    straight: Scenario, ts: float, ty: float, offset: float, heading_deg: float
) -> None:
    scenario = replace(straight, start=StartPose(10.0, offset, None, math.radians(heading_deg)))
    run = Run(LawName.BACKSTEPPING, ImplementGeometry(ts, ty))
    lateral, _, status = _tool_match(scenario, run)
    assert status is MatchStatus.ON_PATH
    assert lateral == pytest.approx(offset, abs=1e-9)
    pose = start_state(scenario, run).pose
    assert wrap_angle(pose.yaw - math.radians(heading_deg)) == pytest.approx(0.0, abs=1e-12)


def test_start_state_with_heading_offset_regression(tmp_path: Path) -> None:
    # Regression: with a heading offset O was placed at tool_offset - Ty, which puts T at
    # tool_offset + Ts sin(h) + Ty (cos(h) - 1) instead (-0.32 m instead of +0.5 m here).
    scenario = load(
        tmp_path, variant(start={"s": 10.0, "tool_offset": 0.5, "heading_offset_deg": 20.0})
    )
    run = scenario.runs[0]
    lateral, _, _ = _tool_match(scenario, run)
    assert lateral == pytest.approx(0.5, abs=1e-9)


def test_start_state_on_the_shipped_field() -> None:
    scenario = load_scenario(REPO / "config" / "scenarios" / "convergence.toml")
    for run in scenario.runs:
        lateral, s, _ = _tool_match(scenario, run)
        assert lateral == pytest.approx(1.0, abs=1e-9)
        assert s == pytest.approx(4.0 + run.implement.ts, abs=1e-9)


def test_start_state_lateral_offset_places_o(tmp_path: Path) -> None:
    scenario = load(tmp_path, variant(start={"s": 8.0, "lateral_offset": -0.7}))
    run = scenario.runs[0]
    pose = start_state(scenario, run).pose
    match = PathTracker(scenario.path).project(pose.x, pose.y, pose.yaw)
    assert match is not None
    assert match.lateral == pytest.approx(-0.7, abs=1e-9)
    assert match.s == pytest.approx(8.0, abs=1e-9)
    assert (pose.x, pose.y) == pytest.approx((8.0, -0.7))


def test_start_state_beyond_the_end_is_clamped(tmp_path: Path) -> None:
    scenario = load(tmp_path, variant(start={"s": 1000.0, "lateral_offset": 0.0}))
    pose = start_state(scenario, scenario.runs[0]).pose
    assert (pose.x, pose.y) == pytest.approx(scenario.path.point_at(scenario.path.length))


def test_the_scenario_path_carries_its_segment_names(tmp_path: Path) -> None:
    scenario = load(tmp_path, copy.deepcopy(BASE))
    path = scenario.path
    assert [label for _, label in path.named_segments] == [s.name for s in scenario.segments]
    for seg in scenario.segments:
        middle = 0.5 * (seg.start + seg.end)
        assert path.segment_name_at(middle) == scenario.segment_at(middle) == seg.name
        start = next(s for s, label in path.named_segments if label == seg.name)
        assert start == pytest.approx(seg.start, abs=0.1)


def test_a_segment_name_that_a_path_csv_cannot_carry_is_refused(tmp_path: Path) -> None:
    data = copy.deepcopy(BASE)
    data["path"]["segments"][0]["name"] = "row 1, west"
    with pytest.raises(ScenarioError, match=r"path\.segments\[0\]\.name"):
        load(tmp_path, data)
