"""Tests for the fields part of the scenario format: clothoid and profile segments, per-segment
speed/grip/slope, [vehicle] model, [grip.NAME], [sensors] latency, [[events]], sweeps and seeds,
every bad key named; and the offline loop's use of them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from implementd.core.laws import LawName
from implementd.errors import ScenarioError
from implementd.sim.offline import simulate
from implementd.sim.scenario import EventKind, load_scenario

HEAD = """
name = "t"
[path]
spacing = 0.05
smoothing_length = 0.0
"""
TAIL = """
[start]
s = 4.0
[[runs]]
law = "backstepping"
"""


def scenario_file(tmp_path: Path, segments: str, extra: str = "") -> Path:
    file = tmp_path / "s.toml"
    file.write_text(HEAD + segments + extra + TAIL)
    return file


STRAIGHT = """
[[path.segments]]
name = "L1"
kind = "straight"
length = 20.0
"""


def test_clothoid_starts_from_the_previous_curvature_and_turns_as_its_integral(
    tmp_path: Path,
) -> None:
    segments = (
        STRAIGHT
        + """
[[path.segments]]
name = "A"
kind = "arc"
radius = 20.0
angle_deg = 30.0
[[path.segments]]
name = "T"
kind = "clothoid"
length = 10.0
curvature_end = -0.05
[[path.segments]]
name = "L2"
kind = "straight"
length = 10.0
"""
    )
    scenario = load_scenario(scenario_file(tmp_path, segments))
    names = [s.name for s in scenario.segments]
    assert names == ["L1", "A", "T", "L2"]
    clothoid = scenario.segments[2]
    assert clothoid.curvature == pytest.approx(0.05)
    assert clothoid.curvature_end == -0.05
    # Heading change over a clothoid: the mean curvature times its length (here 0).
    path = scenario.path
    start = path.heading_at(clothoid.start + 0.01)
    end = path.heading_at(clothoid.end - 0.01)
    assert end - start == pytest.approx(0.0, abs=2e-3)
    mid = 0.5 * (clothoid.start + clothoid.end)
    assert path.curvature_at(mid) == pytest.approx(0.0, abs=2e-3)
    assert path.curvature_at(clothoid.start + 2.5) == pytest.approx(0.025, abs=2e-3)


def test_profile_segment_reads_its_csv(tmp_path: Path) -> None:
    (tmp_path / "row.csv").write_text("s,curvature\n0,0\n10,0.05\n20,0.05\n30,0\n")
    segments = (
        STRAIGHT
        + """
[[path.segments]]
name = "P"
kind = "profile"
file = "row.csv"
"""
    )
    scenario = load_scenario(scenario_file(tmp_path, segments))
    p = scenario.segments[1]
    assert p.end - p.start == pytest.approx(30.0)
    # Turn = integral of c ds = 0.25 + 0.5 + 0.25 = 1.0 rad.
    turn = scenario.path.heading_at(p.end - 0.01) - scenario.path.heading_at(p.start + 0.01)
    assert turn == pytest.approx(1.0, abs=3e-3)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("x,y\n0,0\n", "header"),
        ("s,curvature\n0,0\n", "two rows"),
        ("s,curvature\n0,0\n5,0\n4,0\n", "s must increase"),
        ("s,curvature\n1,0\n5,0\n", "start at 0"),
        ("s,curvature\n0,0\n5,3\n", "|c| <= 2"),
        ("s,curvature\n0,0\n5,x\n", "numbers"),
    ],
)
def test_bad_profiles_name_the_key(tmp_path: Path, content: str, message: str) -> None:
    (tmp_path / "row.csv").write_text(content)
    segments = STRAIGHT + '[[path.segments]]\nname = "P"\nkind = "profile"\nfile = "row.csv"\n'
    with pytest.raises(ScenarioError, match=r"path\.segments\[1\]\.file") as info:
        load_scenario(scenario_file(tmp_path, segments))
    assert message in str(info.value)


def test_per_segment_speed_grip_slope_and_the_speed_profile(tmp_path: Path) -> None:
    segments = """
[[path.segments]]
name = "L1"
kind = "straight"
length = 30.0
speed = 2.0
grip = "mud"
slope_deg = 5.0
[[path.segments]]
name = "L2"
kind = "straight"
length = 30.0
speed = 0.5
"""
    extra = '[control]\nacceleration = 0.25\n[vehicle]\nmodel = "dynamic"\ngrip = "grass"\n'
    scenario = load_scenario(scenario_file(tmp_path, segments, extra))
    l1, l2 = scenario.segments
    assert l1.grip == "mud"
    assert l1.slope == pytest.approx(math.radians(5.0))
    run = scenario.runs[0]
    assert scenario.grip_at(l2, run).name == "grass"
    # Braking ahead of L2: v^2 = 0.5^2 + 2 a d.
    assert scenario.target_speed(29.0, run) == pytest.approx(math.sqrt(0.25 + 0.5))
    assert scenario.target_speed(5.0, run) == 2.0
    assert scenario.target_speed(40.0, run) == 0.5


def test_grip_tables_and_dynamic_parameters(tmp_path: Path) -> None:
    extra = """
[grip.clay]
friction = 0.4
front_stiffness = 9000.0
rear_stiffness = 10000.0
[vehicle]
model = "dynamic"
grip = "clay"
mass = 820.0
implement_draft = 500.0
"""
    scenario = load_scenario(scenario_file(tmp_path, STRAIGHT, extra))
    assert scenario.grips["clay"].rear_stiffness == 10000.0
    assert scenario.dynamics.params.mass == 820.0
    assert scenario.dynamics.grip == "clay"


@pytest.mark.parametrize(
    ("extra", "key"),
    [
        ("[grip.clay]\nfriction = 0.4\nfront_stiffness = 9000.0\n", "grip.clay.rear_stiffness"),
        (
            "[grip.clay]\nfriction = 5.0\nfront_stiffness = 1.0e4\nrear_stiffness = 1.0e4\n",
            "grip.clay.friction",
        ),
        ('[vehicle]\nmodel = "rigid"\n', "vehicle.model"),
        ('[vehicle]\ngrip = "ice"\n', "vehicle.grip"),
        ("[sensors]\ngnss_latency = 3.0\n", "sensors.gnss_latency"),
        ("[control]\nslip_compensation = 1\n", "control.slip_compensation"),
        ("[sliding]\nmax_beta_deg = 90.0\n", "sliding.max_beta_deg"),
        ("[sliding]\nbandwith = 1.0\n", "sliding.bandwith"),
        ("[supervisor]\nmin_fix_quality = 3\n", "supervisor.min_fix_quality"),
        ('[[events]]\nkind = "gnss-outage"\nduration = 1.0\n', "events[0].at_s"),
        (
            '[[events]]\nkind = "gnss-outage"\nat_s = 1.0\nat_t = 2.0\nduration = 1.0\n',
            "events[0].at_s",
        ),
        ('[[events]]\nkind = "solar-flare"\nat_s = 1.0\nduration = 1.0\n', "events[0].kind"),
        ('[[events]]\nkind = "position-jump"\nat_t = 1.0\nduration = 1.0\n', "events[0].offset"),
        ("[sweep]\nspeed = [0.5, 40.0]\n", "sweep.speed"),
        ('[sweep]\ngrip = ["dry", "ice"]\n', "sweep.grip"),
        ("[sweep]\nslip_compensation = [1]\n", "sweep.slip_compensation"),
    ],
)
def test_bad_keys_are_named(tmp_path: Path, extra: str, key: str) -> None:
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.").replace("[", r"\[")):
        load_scenario(scenario_file(tmp_path, STRAIGHT, extra))


def test_bad_segment_keys_are_named(tmp_path: Path) -> None:
    bad = STRAIGHT + '[[path.segments]]\nname = "T"\nkind = "clothoid"\nlength = 5.0\n'
    with pytest.raises(ScenarioError, match=r"path\.segments\[1\]\.curvature_end"):
        load_scenario(scenario_file(tmp_path, bad))
    bad = STRAIGHT.replace("length = 20.0", 'length = 20.0\ngrip = "ice"')
    with pytest.raises(ScenarioError, match=r"path\.segments\[0\]\.grip"):
        load_scenario(scenario_file(tmp_path, bad))


def test_events_and_sweeps(tmp_path: Path) -> None:
    extra = """
[[events]]
kind = "rtk-float"
at_t = 3.0
duration = 2.0
noise = 0.2
[[events]]
kind = "position-jump"
at_s = 10.0
duration = 0.5
offset = [0.0, 0.3]
[sweep]
laws = ["backstepping", "desired-deviation"]
ts = [-2.0, 1.0]
ty = [-0.5, 0.5]
speed = [0.75, 2.0]
grip = ["dry", "mud"]
seed = [1, 2]
slip_compensation = [false, true]
"""
    scenario = load_scenario(scenario_file(tmp_path, STRAIGHT, extra))
    assert [e.kind for e in scenario.events] == [EventKind.RTK_FLOAT, EventKind.POSITION_JUMP]
    assert scenario.events[1].offset == (0.0, 0.3)
    swept = scenario.runs[1:]
    assert len(swept) == 2 * 2 * 2 * 2 * 2 * 2 * 2
    assert {r.seed for r in swept} == {1, 2}
    assert {r.grip for r in swept} == {"dry", "mud"}
    assert {r.slip_compensation for r in swept} == {False, True}


def test_old_sweep_keeps_its_runs() -> None:
    root = Path(__file__).resolve().parents[1] / "config" / "scenarios"
    sweep = load_scenario(root / "ts-sweep.toml")
    assert [r.implement.ts for r in sweep.runs] == [-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0]
    assert all(r.speed is None and r.grip is None and r.seed is None for r in sweep.runs)


def quick(tmp_path: Path, extra: str, length: float = 30.0) -> Path:
    segments = STRAIGHT.replace("length = 20.0", f"length = {length}")
    return scenario_file(tmp_path, segments, extra)


def test_gnss_outage_is_a_daemon_stop_with_default_thresholds(tmp_path: Path) -> None:
    extra = (
        '[[events]]\nkind = "gnss-outage"\nat_s = 10.0\nduration = 1.0\n[control]\nspeed = 2.0\n'
    )
    scenario = load_scenario(quick(tmp_path, extra))
    result = simulate(scenario, scenario.runs[0])
    assert not result.completed
    assert "gnss_stale" in result.stop_reason
    ride = load_scenario(
        quick(
            tmp_path,
            extra
            + "[supervisor]\ngnss_late = 1.2\nheading_max_age = 1.3\n"
            + "[estimation]\nmax_prediction = 1.5\n",
        )
    )
    assert simulate(ride, ride.runs[0]).completed
    # gnss_late alone is not enough: the heading comes with the epoch, the daemon would stop
    # on heading_stale (the old simulator rode through and printed ok)
    half = load_scenario(
        quick(
            tmp_path, extra + "[supervisor]\ngnss_late = 1.2\n[estimation]\nmax_prediction = 1.5\n"
        )
    )
    stopped = simulate(half, half.runs[0])
    assert not stopped.completed
    assert "heading_stale" in stopped.stop_reason
    assert not stopped.passed


def test_rtk_float_is_a_daemon_stop_unless_float_is_accepted(tmp_path: Path) -> None:
    extra = '[[events]]\nkind = "rtk-float"\nat_t = 2.0\nduration = 1.0\n[control]\nspeed = 2.0\n'
    scenario = load_scenario(quick(tmp_path, extra))
    assert "fix_quality" in simulate(scenario, scenario.runs[0]).stop_reason
    accepting = load_scenario(quick(tmp_path, extra + "[supervisor]\nmin_fix_quality = 5\n"))
    assert simulate(accepting, accepting.runs[0]).completed


def test_position_jump_moves_the_vehicle_off_line(tmp_path: Path) -> None:
    extra = (
        '[[events]]\nkind = "position-jump"\nat_t = 3.0\nduration = 2.0\noffset = [0.0, 0.2]\n'
        "[control]\nspeed = 2.0\n"
    )
    scenario = load_scenario(quick(tmp_path, extra, 40.0))
    result = simulate(scenario, scenario.runs[0])
    assert result.completed
    # The law believes it is 20 cm left and steers right: the true T goes right of the line.
    tool = [row.tool_err for row in result.rows if row.tool_err is not None]
    assert min(tool) < -0.08


def test_latency_delays_the_fixes(tmp_path: Path) -> None:
    base = load_scenario(quick(tmp_path, "[control]\nspeed = 2.0\n"))
    late = load_scenario(quick(tmp_path, "[control]\nspeed = 2.0\n[sensors]\ngnss_latency = 0.2\n"))
    assert late.receiver_latency == 0.2
    assert simulate(late, late.runs[0]).completed
    assert simulate(base, base.runs[0]).completed


def test_dynamic_slope_run_with_compensation(tmp_path: Path) -> None:
    segments = STRAIGHT.replace(
        "length = 20.0", 'length = 40.0\nslope_deg = 8.0\ngrip = "wet-grass"'
    )
    extra = (
        '[vehicle]\nmodel = "dynamic"\n[sensors]\nroll_source = true\n'
        "[control]\nspeed = 1.0\nslip_compensation = true\n"
    )
    file = scenario_file(tmp_path, segments, extra)
    file.write_text(file.read_text().replace("s = 4.0", "s = 4.0\nrun_in = 10.0"))
    scenario = load_scenario(file)
    result = simulate(scenario, scenario.runs[0])
    assert result.completed
    active = [row for row in result.sliding if row.compensation.value == "active"]
    assert len(active) == len(result.sliding)  # converged during the run-in
    est = np.array([row.estimate_rear for row in active])
    true = np.array([row.beta_rear for row in active])
    assert abs(float(np.mean(est - true))) < math.radians(0.3)
    errors = np.abs([row.tool_err for row in result.rows if row.tool_err is not None])
    assert float(np.median(errors)) < 0.03
    plain = simulate(
        scenario,
        scenario.runs[0].__class__(
            LawName.BACKSTEPPING, scenario.runs[0].implement, slip_compensation=False
        ),
    )
    plain_errors = np.abs([row.tool_err for row in plain.rows if row.tool_err is not None])
    assert float(np.median(plain_errors)) > 0.2  # 33 cm measured
