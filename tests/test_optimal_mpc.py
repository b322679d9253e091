"""The offline limit (sim/optimal.py), the mpc law (core/mpc.py) and short closed loops per law."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from implementd.core.estimation import Pose2D
from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import (
    CannotCommand,
    ControlGeometry,
    Deviation,
    LawName,
    Measurement,
    SteeringLimits,
)
from implementd.core.mpc import MpcGains, MpcLaw, budget_refusal
from implementd.core.predictive import (
    CurvaturePreview,
    PredictiveGains,
    preview_window,
    steady_curvature,
)
from implementd.errors import ConfigError
from implementd.sim.limits import unjudged
from implementd.sim.offline import error_stats, simulate, tool_errors
from implementd.sim.optimal import optimal_run
from implementd.sim.scenario import Run, Scenario, load_scenario
from implementd.sim.vehicle import VehicleState

SCENARIOS = Path(__file__).resolve().parent.parent / "config" / "scenarios"
L = 1.2
REAR = ImplementGeometry(-2.5, -0.5, "rear-weeder")
LIMITS = SteeringLimits(max_angle=math.radians(30.0))


def quiet(scenario: Scenario) -> Scenario:
    sensors = replace(
        scenario.sensors, position_noise=0.0, heading_noise=0.0, encoder_noise=0.0, speed_noise=0.0
    )
    return replace(scenario, sensors=sensors)


def short_uturn(speed: float = 2.0) -> Scenario:
    """The U-turn at 2 m/s: ~1500 ticks, enough for a closed loop, fast enough for the suite.

    The laws are compared over the whole turn: the supervisor does not stop a run on the
    deviations (with the daemon's defaults it would, O > 1 m off in the turn: test_sim_judge).
    """
    return unjudged(replace(load_scenario(SCENARIOS / "uturn-r6.toml"), speed=speed))


# ---- the limit ------------------------------------------------------------------------------


def test_optimal_on_a_constant_arc_from_the_steady_state_is_the_steady_angle() -> None:
    """Known answer: T on an arc, O on its steady circle (eq. R2): J = 0 at delta = const."""
    base = quiet(load_scenario(SCENARIOS / "uturn-r6.toml"))
    arc = base.path
    radius = 6.0
    c = 1.0 / radius
    kappa = steady_curvature(c, REAR)
    assert kappa is not None
    delta = math.atan(L * kappa)
    # Start 3 m into the U (both O and T on the arc): O at R_O from the centre, tangent.
    s0 = base.segments[1].start + 3.0
    px, py = arc.point_at(s0)
    heading = arc.heading_at(s0)
    offset = radius - 1.0 / kappa  # O's lateral offset, left positive
    start = Pose2D(px - offset * math.sin(heading), py + offset * math.cos(heading), heading)
    initial = VehicleState(pose=start, steering_angle=delta)
    # Only the arc: stop before its end (duration limited).
    scenario = replace(base, duration_limit=8.0 / base.speed)
    wrong = optimal_run(scenario, Run(LawName.PREDICTIVE, REAR), initial=initial, guess=(0.0,))
    stats = error_stats(tool_errors(wrong.result))
    assert stats.max < 0.005, stats
    # The middle of the run (the last knots act beyond the cost's window, so they are free).
    rows = wrong.result.rows
    settled = [r.delta_meas for r in rows[len(rows) // 4 : 3 * len(rows) // 4]]
    assert max(abs(d - delta) for d in settled) < math.radians(0.3)
    assert wrong.costs[-1] < wrong.costs[0]


@pytest.mark.slow
def test_optimal_is_never_worse_than_the_laws_on_the_uturn() -> None:
    scenario = quiet(short_uturn())
    laws = {}
    for law in (LawName.BACKSTEPPING, LawName.PREDICTIVE):
        result = simulate(scenario, Run(law, REAR))
        errors = tool_errors(result)
        laws[law] = float(sum(e * e for e in errors if math.isfinite(e)))
    guess = tuple(
        r.delta_cmd or 0.0 for r in simulate(scenario, Run(LawName.PREDICTIVE, REAR)).rows
    )
    limit = optimal_run(scenario, Run(LawName.PREDICTIVE, REAR), guess=guess)
    errors = tool_errors(limit.result)
    best = float(sum(e * e for e in errors if math.isfinite(e)))
    assert best <= min(laws.values()) * 1.05


# ---- mpc ------------------------------------------------------------------------------------


def test_budget_refusal_names_the_figure_and_the_budget() -> None:
    assert budget_refusal(0.002, 100.0) is None
    message = budget_refusal(0.008, 100.0)
    assert message is not None
    assert "8.00 ms" in message
    assert "5.00 ms" in message
    assert budget_refusal(math.nan, 50.0) is not None


def test_mpc_gains_validated() -> None:
    with pytest.raises(ConfigError, match=r"mpc\.steps"):
        MpcGains(steps=1)
    with pytest.raises(ConfigError, match=r"mpc\.horizon"):
        MpcGains(horizon=math.inf)


def _preview(c: float, last: float | None = 0.0) -> CurvaturePreview:
    gains = PredictiveGains()
    start, count = preview_window(gains, REAR, MpcGains().horizon + 1.0)
    return CurvaturePreview(start, gains.preview_step, (c,) * count, last)


def test_mpc_steers_towards_the_line_and_respects_the_rate_constraint() -> None:
    law = MpcLaw()
    geometry = ControlGeometry(L, REAR)
    # T 0.3 m right of the line (Ty = -0.5 so O at +0.2): bring it left in the long run.
    command = law.command(
        Deviation(0.2, 0.0, 0.0),
        geometry,
        PredictiveGains(),
        LIMITS,
        Measurement(0.75, 0.0),
        _preview(0.0),
    )
    assert command.angle is not None
    assert command.diagnostics.tool_lateral == pytest.approx(-0.3, abs=1e-6)
    # A rear implement is brought left by first steering... the plan ends heading back: the
    # first move is bounded by the rate constraint (60 deg/s over one step of dt).
    dt = MpcGains().horizon / MpcGains().steps / 0.75
    assert abs(math.tan(command.angle) / L) <= math.radians(60.0) * dt / L + 1e-6


def test_mpc_refusals_are_typed() -> None:
    law = MpcLaw()
    geometry = ControlGeometry(L, REAR)
    slow = law.command(
        Deviation(0.0, 0.0, 0.0),
        geometry,
        PredictiveGains(),
        LIMITS,
        Measurement(0.0, 0.0),
        _preview(0.0),
    )
    assert slow.cannot_command is CannotCommand.SPEED_TOO_LOW
    tight = law.command(
        Deviation(0.0, 0.0, 0.0),
        geometry,
        PredictiveGains(),
        LIMITS,
        Measurement(1.0, 0.0),
        _preview(0.5),
    )
    assert tight.cannot_command is CannotCommand.H5_VIOLATED
    bad = law.command(
        Deviation(math.nan, 0.0, 0.0),
        geometry,
        PredictiveGains(),
        LIMITS,
        Measurement(1.0, 0.0),
        _preview(0.0),
    )
    assert bad.cannot_command is CannotCommand.NON_FINITE_INPUT


# ---- closed loops ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("law", "max_cm"),
    [
        (LawName.BACKSTEPPING, 80.0),
        (LawName.DESIRED_DEVIATION, 80.0),
        (LawName.LINE_SHIFT, 80.0),
    ],
)
def test_closed_loop_uturn(law: LawName, max_cm: float) -> None:
    result = simulate(short_uturn(), Run(law, REAR))
    assert result.completed
    stats = error_stats(tool_errors(result))
    assert stats.max * 100.0 < max_cm, stats


def test_predictive_beats_backstepping_on_the_uturn_at_2_m_s() -> None:
    run = simulate(short_uturn(), Run(LawName.PREDICTIVE, REAR))
    assert run.completed
    pred = error_stats(tool_errors(run))
    back = error_stats(tool_errors(simulate(short_uturn(), Run(LawName.BACKSTEPPING, REAR))))
    assert pred.max < 0.05, pred
    assert pred.p95 <= 0.2 * back.p95
    assert pred.max <= 0.2 * back.max


@pytest.mark.slow
def test_closed_loop_mpc_uturn() -> None:
    result = simulate(short_uturn(), Run(LawName.MPC, REAR))
    assert result.completed
    stats = error_stats(tool_errors(result))
    assert stats.max < 0.3, stats


def test_closed_loop_front_implement_predictive_s_curve() -> None:
    front = ImplementGeometry(2.5, -0.5, "front")
    scenario = unjudged(replace(load_scenario(SCENARIOS / "s-curve-r8.toml"), speed=2.0))
    result = simulate(scenario, Run(LawName.PREDICTIVE, front))
    assert result.completed
    stats = error_stats(tool_errors(result))
    assert stats.max < 0.05, stats
