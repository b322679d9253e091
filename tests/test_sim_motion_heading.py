"""The offline loop with a single antenna: heading from motion instead of the dual-antenna yaw."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from test_offline import CURVED, load, scenario_toml

from implementd.core.estimation import LeverArm
from implementd.core.motion_heading import MotionHeadingConfig
from implementd.sim.motion_heading import SimulatedMotionHeading
from implementd.sim.offline import error_stats, simulate, tool_errors


def _heading(scenario_wheelbase: float, antenna: LeverArm, **kwargs: Any) -> SimulatedMotionHeading:
    config = MotionHeadingConfig(wheelbase=scenario_wheelbase, lever_arm=antenna, **kwargs)
    return SimulatedMotionHeading(config, seed=3)


def test_single_antenna_tracks_after_acquiring(tmp_path: Path) -> None:
    text = scenario_toml(
        CURVED,
        ["backstepping"],
        sensors={"position_noise": 0.015, "heading_noise_deg": 0.1, "seed": 2},
        control={"speed": 1.0},
        start={"s": 3.0, "tool_offset": 0.0},
    )
    scenario = load(tmp_path, text)
    (run,) = scenario.runs
    heading = _heading(scenario.vehicle.wheelbase, scenario.sensors.antenna, min_distance=3.0)
    motion = simulate(scenario, run, heading=heading)
    dual = simulate(scenario, run)
    assert motion.completed
    assert dual.completed
    assert heading.first_usable_at is not None
    # nothing is controlled before the heading is usable: min_distance at 1 m/s, plus the
    # first course update
    assert 3.0 <= heading.first_usable_at <= 3.5
    # the daemon's supervisor: a whole epoch (position + heading) only once the heading is
    # usable, then the fix debounce (2 s) before READY, and the operator engages at READY
    assert motion.verdict is not None
    engaged = motion.verdict.engaged_at
    assert engaged is not None
    assert 2.0 <= engaged - heading.first_usable_at <= 2.2
    first = next(i for i, r in enumerate(motion.rows) if r.t >= engaged)
    assert all(r.delta_cmd is None for r in motion.rows[:first])
    assert all(r.delta_cmd is not None for r in motion.rows[first : first + 50])
    # once usable it stays usable on this drive
    assert heading.lost_after_first == 0
    assert heading.last is not None
    assert heading.last.usable
    assert heading.last.sigma < math.radians(2.0)
    tracked = error_stats(tool_errors(motion)[first:])
    reference = error_stats(tool_errors(dual)[first:])
    # this short field is dominated by the curve's transient (p95 about 0.54 m either way):
    # the single antenna must cost little on top of it, from the same point on
    assert tracked.median <= reference.median + 0.03
    assert tracked.p95 <= reference.p95 + 0.03
    assert tracked.max <= reference.max + 0.05


def test_the_heading_simulation_is_deterministic(tmp_path: Path) -> None:
    scenario = load(tmp_path, scenario_toml(CURVED, ["backstepping"], control={"speed": 1.0}))
    (run,) = scenario.runs
    a = simulate(
        scenario, run, heading=_heading(scenario.vehicle.wheelbase, scenario.sensors.antenna)
    )
    b = simulate(
        scenario, run, heading=_heading(scenario.vehicle.wheelbase, scenario.sensors.antenna)
    )
    assert np.array_equal(tool_errors(a), tool_errors(b), equal_nan=True)
    assert [r.delta_cmd for r in a.rows] == [r.delta_cmd for r in b.rows]
