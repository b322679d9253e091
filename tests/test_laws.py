"""Tests for implementd.core.laws: closed forms, independent transcriptions, singularities, loops.

The reference implementations below are written straight from the paper / conventions.md with
numpy, deliberately not sharing code with implementd.core.laws or implementd.core.geometry.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import (
    BacksteppingGains,
    CannotCommand,
    ClassicalGains,
    ControlGeometry,
    Deviation,
    Gains,
    LawDiagnostics,
    LawName,
    Measurement,
    SteeringCommand,
    SteeringLimits,
    backstepping,
    classical,
    compute_command,
    desired_deviation,
    finish,
    line_shift,
    refuse,
    theoretical_settling_distance,
)
from implementd.errors import ConfigError, ImplementdError

L = 1.2
PAPER_TOOL = ImplementGeometry(ts=-2.5, ty=-0.5, name="paper")
GEOM = ControlGeometry(wheelbase=L, implement=PAPER_TOOL)
CENTRE = ControlGeometry(wheelbase=L, implement=ImplementGeometry(ts=0.0, ty=0.0))
LIMITS = SteeringLimits(max_angle=0.6)
WIDE = SteeringLimits(max_angle=math.pi / 2)  # effectively unsaturated
GAINS = Gains.paper()
MEAS = Measurement(speed=1.0, steering_angle=0.0)

Law = Callable[..., SteeringCommand]
# The reactive laws of laws.py; predictive (it models the actuator, so its steady command
# depends on the measured angle) and mpc have their own tests (test_predictive.py,
# test_optimal_mpc.py).
ALL_LAWS = [law for law in LawName if law not in (LawName.PREDICTIVE, LawName.MPC)]
CLASSICAL_FAMILY = [LawName.CLASSICAL, LawName.DESIRED_DEVIATION, LawName.LINE_SHIFT]


def run(
    law: LawName,
    dev: Deviation,
    geometry: ControlGeometry = GEOM,
    limits: SteeringLimits = LIMITS,
    meas: Measurement = MEAS,
    gains: Gains = GAINS,
) -> SteeringCommand:
    return compute_command(law, dev, geometry, gains, limits, meas)


# ----------------------------------------------------------------------------------------------
# Independent transcriptions (numpy)


def ref_tool_lateral(y: float, th: float, c: float, ts: float, ty: float) -> float:
    """Eq. RelationEcart with the conventions.md sign, paper's own form of e."""
    along = ts * np.cos(th) - ty * np.sin(th)
    e = 0.0 if c == 0.0 else -(1.0 / c) * (1.0 - np.cos(np.arcsin(c * along)))
    return float(y + ts * np.sin(th) + ty * np.cos(th) + e)


def ref_desired_lateral(c: float, ts: float, ty: float) -> float:
    """Eqs. DefYD / DefEAlphaD."""
    e_d = 0.0 if c == 0.0 else -(1.0 / c) * (1.0 - np.cos(np.arcsin(ts * c)))
    return float(-ty - e_d)


def ref_classical(
    y: float, th: float, c: float, dc: float, kp: float, kd: float, y_d: float = 0.0
) -> float:
    """Lenain 2004 as printed in conventions.md (the Kp term regulates y - y_d)."""
    alpha = 1.0 - c * y
    t = np.tan(th)
    inner = dc * y * t - kd * alpha * t - kp * (y - y_d) + c * alpha * t**2
    return float(np.arctan(L * (np.cos(th) ** 3 / alpha**2 * inner + c * np.cos(th) / alpha)))


def ref_backstepping(
    y: float, th: float, c: float, y_t: float, ty: float, delta_meas: float, ky: float, kt: float
) -> float:
    """Eqs. DotTheata (gamma), Step01, ControlLawB."""
    alpha = 1.0 - c * y
    v = 1.7  # any speed: gamma = omega_bar / v does not depend on it
    omega_bar = v * (np.tan(delta_meas) / L - c * np.cos(th) / alpha)
    gamma = omega_bar / v
    theta_d = np.arctan((-ky * y_t / alpha) / (1.0 - gamma * ty))
    e_theta = th - theta_d
    return float(np.arctan(L * (-kt * e_theta + c) * np.cos(th) / alpha))


def ref_reference(
    law: LawName, y: float, th: float, c: float, dc: float, ts: float, ty: float, dm: float
) -> float:
    cg = GAINS.classical
    bg = GAINS.backstepping
    if law is LawName.CLASSICAL:
        return ref_classical(y, th, c, dc, cg.kp, cg.kd)
    if law is LawName.LINE_SHIFT:
        return ref_classical(y, th, c, dc, cg.kp, cg.kd, y_d=-ty)
    if law is LawName.DESIRED_DEVIATION:
        return ref_classical(y, th, c, dc, cg.kp, cg.kd, y_d=ref_desired_lateral(c, ts, ty))
    y_t = ref_tool_lateral(y, th, c, ts, ty)
    return ref_backstepping(y, th, c, y_t, ty, dm, bg.k_y, bg.k_theta)


# Curvatures are either exactly 0 or |c| >= 1e-3, so the reference's direct (1 - cos) form is
# accurate to ~1e-12.
curvatures = st.floats(-0.3, 0.3).map(lambda c: 0.0 if abs(c) < 1e-3 else c)
# (y, theta~, c, dc/ds, Ts, Ty, measured steering angle)
State = tuple[float, float, float, float, float, float, float]
states = st.tuples(
    st.floats(-3.0, 3.0),  # y
    st.floats(-1.2, 1.2),  # theta~
    curvatures,  # c
    st.floats(-0.05, 0.05),  # dc/ds
    st.floats(-3.0, 3.0),  # Ts
    st.floats(-1.5, 1.5),  # Ty
    st.floats(-0.6, 0.6),  # measured steering angle
)


# ----------------------------------------------------------------------------------------------
# Closed forms


@pytest.mark.parametrize("law", ALL_LAWS)
@pytest.mark.parametrize("c", [0.1, -0.1, 0.02, -0.25])
def test_on_circle_with_zero_deviation_and_centred_tool_gives_atan_lc(
    law: LawName, c: float
) -> None:
    cmd = run(law, Deviation(lateral=0.0, angular=0.0, curvature=c), geometry=CENTRE)
    assert cmd.ok
    assert cmd.angle == pytest.approx(math.atan(L * c), abs=1e-12)
    assert not cmd.saturated


@pytest.mark.parametrize("law", ALL_LAWS)
def test_centred_on_a_straight_gives_zero(law: LawName) -> None:
    # T = O so every law's target is O itself.
    cmd = run(law, Deviation(lateral=0.0, angular=0.0, curvature=0.0), geometry=CENTRE)
    assert cmd.angle == 0.0


@pytest.mark.parametrize("law", CLASSICAL_FAMILY)
def test_classical_family_on_straight_at_its_target_gives_zero(law: LawName) -> None:
    # On a straight, the line-shift and desired-deviation targets are both y_d = -Ty.
    y = 0.0 if law is LawName.CLASSICAL else -PAPER_TOOL.ty
    cmd = run(law, Deviation(lateral=y, angular=0.0, curvature=0.0))
    assert cmd.angle == pytest.approx(0.0, abs=1e-15)


def test_backstepping_with_tool_on_straight_gives_zero() -> None:
    # y_T = y + Ty = 0 at theta~ = 0 on a straight.
    cmd = run(LawName.BACKSTEPPING, Deviation(lateral=0.5, angular=0.0, curvature=0.0))
    assert cmd.diagnostics.tool_lateral == pytest.approx(0.0, abs=1e-15)
    assert cmd.angle == pytest.approx(0.0, abs=1e-15)


@pytest.mark.parametrize("c", [0.05, -0.05, 0.2, -0.3])
def test_desired_deviation_at_its_target_gives_atan_lc(c: float) -> None:
    y_d = ref_desired_lateral(c, PAPER_TOOL.ts, PAPER_TOOL.ty)
    cmd = run(LawName.DESIRED_DEVIATION, Deviation(lateral=y_d, angular=0.0, curvature=c))
    assert cmd.diagnostics.desired_lateral == pytest.approx(y_d, abs=1e-12)
    assert cmd.diagnostics.tracking_error == pytest.approx(0.0, abs=1e-12)
    assert cmd.diagnostics.alpha == pytest.approx(1.0 - c * y_d, abs=1e-15)
    # tan(delta) = L c cos / alpha with the *true* alpha = 1 - c y_d, not 1.
    assert cmd.angle == pytest.approx(math.atan(L * c / (1.0 - c * y_d)), abs=1e-12)


@pytest.mark.parametrize("c", [0.05, -0.05, 0.2])
def test_backstepping_with_tool_on_the_circle_gives_the_curve_feedforward(c: float) -> None:
    # y = y_d puts T on the circle (y_T = 0) at theta~ = 0, so theta~_d = 0 and delta is the
    # pure curvature feed-forward.
    y_d = ref_desired_lateral(c, PAPER_TOOL.ts, PAPER_TOOL.ty)
    cmd = run(LawName.BACKSTEPPING, Deviation(lateral=y_d, angular=0.0, curvature=c))
    assert cmd.diagnostics.tool_lateral == pytest.approx(0.0, abs=1e-12)
    assert cmd.diagnostics.theta_desired == pytest.approx(0.0, abs=1e-12)
    assert cmd.angle == pytest.approx(math.atan(L * c / (1.0 - c * y_d)), abs=1e-12)


def test_left_of_path_steers_right_and_vice_versa() -> None:
    for law in ALL_LAWS:
        left = run(law, Deviation(lateral=2.0, angular=0.0, curvature=0.0))
        right = run(law, Deviation(lateral=-2.0, angular=0.0, curvature=0.0))
        assert left.angle is not None, law
        assert left.angle < 0.0, law
        assert right.angle is not None, law
        assert right.angle > 0.0, law


def test_line_shift_ignores_ts_and_desired_deviation_does_not() -> None:
    dev = Deviation(lateral=0.3, angular=0.05, curvature=0.1)
    front = ControlGeometry(L, ImplementGeometry(ts=2.0, ty=-0.5))
    back = ControlGeometry(L, ImplementGeometry(ts=-2.0, ty=-0.5))
    assert run(LawName.LINE_SHIFT, dev, front).angle == run(LawName.LINE_SHIFT, dev, back).angle
    assert run(LawName.LINE_SHIFT, dev).diagnostics.desired_lateral == 0.5
    dd_front = run(LawName.DESIRED_DEVIATION, dev, front)
    dd_back = run(LawName.DESIRED_DEVIATION, dev, back)
    # e_d depends on Ts^2 only, so front/back give the same y_d, different from -Ty in a curve.
    assert dd_front.diagnostics.desired_lateral == pytest.approx(
        dd_back.diagnostics.desired_lateral, abs=1e-15
    )
    assert dd_front.diagnostics.desired_lateral != pytest.approx(0.5, abs=1e-3)


def test_diagnostics_are_none_where_a_law_does_not_use_them() -> None:
    dev = Deviation(lateral=0.2, angular=0.1, curvature=0.05)
    d = run(LawName.CLASSICAL, dev).diagnostics
    assert d.tracking_error == 0.2
    assert d.alpha == pytest.approx(0.99)
    assert (d.tool_lateral, d.desired_lateral, d.theta_desired, d.e_theta, d.gamma) == (None,) * 5
    d = run(LawName.BACKSTEPPING, dev).diagnostics
    assert d.desired_lateral is None
    assert d.tracking_error is None
    assert None not in (d.tool_lateral, d.theta_desired, d.e_theta, d.alpha, d.gamma)
    assert d.theta_desired is not None  # (asserted above; narrows for the type checker)
    assert d.e_theta == pytest.approx(0.1 - d.theta_desired)


# ----------------------------------------------------------------------------------------------
# Against the independent transcriptions, at random states


@pytest.mark.parametrize("law", ALL_LAWS)
@given(state=states)
@settings(max_examples=150, deadline=None)
def test_laws_match_the_papers_equations(law: LawName, state: State) -> None:
    y, th, c, dc, ts, ty, dm = state
    geometry = ControlGeometry(L, ImplementGeometry(ts=ts, ty=ty))
    alpha = 1.0 - c * y
    uses_tool = law in (LawName.DESIRED_DEVIATION, LawName.BACKSTEPPING)
    reach = math.hypot(ts, ty)
    # Stay away from threshold boundaries, where the two sides may round differently.
    assume(abs(alpha - LIMITS.min_alpha) > 1e-9)
    assume(not uses_tool or abs(reach * abs(c) - 1.0) > 1e-9)
    gamma = math.tan(dm) / L - c * math.cos(th) / alpha
    turn = 1.0 - gamma * ty
    assume(law is not LawName.BACKSTEPPING or abs(abs(turn) - LIMITS.min_turn_factor) > 1e-9)
    cmd = run(
        law,
        Deviation(lateral=y, angular=th, curvature=c, curvature_rate=dc),
        geometry=geometry,
        limits=WIDE,
        meas=Measurement(speed=1.0, steering_angle=dm),
    )
    expect_singular = (
        (uses_tool and reach * abs(c) >= 1.0)
        or alpha < LIMITS.min_alpha
        or (law is LawName.BACKSTEPPING and abs(turn) < LIMITS.min_turn_factor)
    )
    assert cmd.ok is not expect_singular, cmd
    if cmd.ok:
        expected = ref_reference(law, y, th, c, dc, ts, ty, dm)
        assert cmd.unsaturated == pytest.approx(expected, abs=1e-9)
        assert cmd.angle == cmd.unsaturated


def test_desired_deviation_alpha_and_dc_term_use_true_y() -> None:
    # If y_d leaked into alpha or the dc/ds term the result would differ from this value.
    y, th, c, dc = 0.4, 0.15, 0.08, 0.01
    y_d = ref_desired_lateral(c, PAPER_TOOL.ts, PAPER_TOOL.ty)
    cg = GAINS.classical
    dev = Deviation(lateral=y, angular=th, curvature=c, curvature_rate=dc)
    got = run(LawName.DESIRED_DEVIATION, dev, limits=WIDE).angle
    assert got == pytest.approx(ref_classical(y, th, c, dc, cg.kp, cg.kd, y_d=y_d), abs=1e-12)
    wrong = ref_classical(y - y_d, th, c, dc, cg.kp, cg.kd)  # "shift everything" variant
    assert got != pytest.approx(wrong, abs=1e-4)


# ----------------------------------------------------------------------------------------------
# Mirror symmetry


@pytest.mark.parametrize("law", ALL_LAWS)
@given(state=states, exact=st.none() | st.floats(-3.0, 3.0))
@settings(max_examples=100, deadline=None)
def test_mirror_symmetry(law: LawName, state: State, exact: float | None) -> None:
    y, th, c, dc, ts, ty, dm = state

    def command(sign: float) -> SteeringCommand:
        dev = Deviation(
            lateral=sign * y,
            angular=sign * th,
            curvature=sign * c,
            curvature_rate=sign * dc,
            tool_lateral=None if exact is None else sign * exact,
        )
        geometry = ControlGeometry(L, ImplementGeometry(ts=ts, ty=sign * ty))
        return run(law, dev, geometry, LIMITS, Measurement(speed=0.8, steering_angle=sign * dm))

    plain, mirrored = command(1.0), command(-1.0)
    assert plain.cannot_command == mirrored.cannot_command
    if plain.ok:
        assert plain.angle is not None
        assert plain.unsaturated is not None
        assert mirrored.angle == pytest.approx(-plain.angle, abs=1e-12)
        assert mirrored.unsaturated == pytest.approx(-plain.unsaturated, abs=1e-12)
        assert mirrored.saturated == plain.saturated


# ----------------------------------------------------------------------------------------------
# Singularities and robustness


@pytest.mark.parametrize("law", ALL_LAWS)
@pytest.mark.parametrize("speed", [0.0, -1.0, 0.049, -0.0, -math.inf])
def test_speed_too_low(law: LawName, speed: float) -> None:
    cmd = run(law, Deviation(0.1, 0.0, 0.0), meas=Measurement(speed=speed, steering_angle=0.0))
    assert cmd.angle is None
    assert cmd.unsaturated is None
    assert not cmd.ok
    expected = CannotCommand.NON_FINITE_INPUT if math.isinf(speed) else CannotCommand.SPEED_TOO_LOW
    assert cmd.cannot_command is expected


@pytest.mark.parametrize("law", ALL_LAWS)
@pytest.mark.parametrize("y", [10.0, 10.0 - 1e-3, 9.6, 12.0, 1e6])
def test_alpha_singular(law: LawName, y: float) -> None:
    # c = 0.1: alpha = 1 - 0.1 y <= 0.04 (< min_alpha 0.05), negative beyond the centre.
    cmd = run(law, Deviation(lateral=y, angular=0.0, curvature=0.1), geometry=CENTRE)
    assert cmd.cannot_command is CannotCommand.ALPHA_SINGULAR
    assert cmd.angle is None


@pytest.mark.parametrize("law", ALL_LAWS)
def test_alpha_just_above_threshold_commands(law: LawName) -> None:
    cmd = run(law, Deviation(lateral=9.4, angular=0.0, curvature=0.1), geometry=CENTRE)
    assert cmd.ok


@pytest.mark.parametrize("c", [1 / 2.5, -1 / 2.5, 0.5, -3.0])
def test_h5_only_for_laws_that_use_the_tool(c: float) -> None:
    # reach = hypot(2.5, 0.5) = 2.55 m >= 1/|c|.
    dev = Deviation(lateral=0.0, angular=0.0, curvature=c, tool_lateral=0.0)
    for law in (LawName.DESIRED_DEVIATION, LawName.BACKSTEPPING):
        cmd = run(law, dev)
        assert cmd.cannot_command is CannotCommand.H5_VIOLATED, law
    for law in (LawName.CLASSICAL, LawName.LINE_SHIFT):
        assert run(law, dev).ok, law


def test_h5_boundary_uses_reach_not_ts() -> None:
    # |c Ts| < 1 (so e_d exists) but sqrt(Ts^2 + Ty^2) >= 1/|c|: still refused.
    c = 1.0 / 2.52
    dev = Deviation(0.0, 0.0, c)
    assert abs(c * PAPER_TOOL.ts) < 1.0
    assert run(LawName.DESIRED_DEVIATION, dev).cannot_command is CannotCommand.H5_VIOLATED
    assert run(LawName.DESIRED_DEVIATION, Deviation(0.0, 0.0, 1.0 / 2.6)).ok


def test_turn_radius_singularity() -> None:
    # Straight, theta~ = 0: gamma = tan(delta_meas) / L, singular at gamma = 1 / Ty.
    singular = math.atan(L / PAPER_TOOL.ty)
    for dm, ok in ((singular, False), (singular + 0.003, False), (singular + 0.2, True)):
        cmd = run(
            LawName.BACKSTEPPING,
            Deviation(0.2, 0.0, 0.0),
            meas=Measurement(speed=1.0, steering_angle=dm),
        )
        assert cmd.ok is ok
        if not ok:
            assert cmd.cannot_command is CannotCommand.TURN_RADIUS_SINGULAR
            assert cmd.diagnostics.gamma == pytest.approx(math.tan(dm) / L)
    # The classical family does not use the measured angle at all.
    cmd = run(
        LawName.DESIRED_DEVIATION,
        Deviation(0.2, 0.0, 0.0),
        meas=Measurement(speed=1.0, steering_angle=singular),
    )
    assert cmd.ok


@pytest.mark.parametrize("law", ALL_LAWS)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(
    "field", ["lateral", "angular", "curvature", "curvature_rate", "tool_lateral", "speed", "delta"]
)
def test_non_finite_input(law: LawName, bad: float, field: str) -> None:
    values = {"lateral": 0.1, "angular": 0.0, "curvature": 0.0, "curvature_rate": 0.0}
    speed, delta, tool = 1.0, 0.0, None
    if field == "speed":
        speed = bad
    elif field == "delta":
        delta = bad
    elif field == "tool_lateral":
        tool = bad
    else:
        values[field] = bad
    dev = Deviation(tool_lateral=tool, **values)
    cmd = run(law, dev, meas=Measurement(speed=speed, steering_angle=delta))
    assert cmd.cannot_command is CannotCommand.NON_FINITE_INPUT
    assert cmd.angle is None


any_float = st.floats(allow_nan=True, allow_infinity=True)
wideish = st.one_of(any_float, st.floats(-20.0, 20.0), st.floats(-1.0, 1.0))


@pytest.mark.parametrize("law", ALL_LAWS)
@given(
    y=wideish,
    th=wideish,
    c=wideish,
    dc=wideish,
    tool=st.none() | wideish,
    v=wideish,
    dm=wideish,
    ts=st.floats(-50.0, 50.0),
    ty=st.floats(-50.0, 50.0),
)
@settings(max_examples=200, deadline=None)
def test_never_nan_never_wild(
    law: LawName,
    y: float,
    th: float,
    c: float,
    dc: float,
    tool: float | None,
    v: float,
    dm: float,
    ts: float,
    ty: float,
) -> None:
    geometry = ControlGeometry(L, ImplementGeometry(ts=ts, ty=ty))
    dev = Deviation(lateral=y, angular=th, curvature=c, curvature_rate=dc, tool_lateral=tool)
    cmd = run(law, dev, geometry, LIMITS, Measurement(speed=v, steering_angle=dm))
    if cmd.angle is None:
        assert cmd.cannot_command is not None
        assert cmd.unsaturated is None
    else:
        assert cmd.cannot_command is None
        assert math.isfinite(cmd.angle)
        assert abs(cmd.angle) <= LIMITS.max_angle
        assert cmd.unsaturated is not None
        assert math.isfinite(cmd.unsaturated)
    d = cmd.diagnostics
    for value in (d.tool_lateral, d.desired_lateral, d.tracking_error, d.theta_desired):
        assert value is None or math.isfinite(value)
    for value in (d.e_theta, d.alpha, d.gamma):
        assert value is None or math.isfinite(value)
    inputs = [y, th, c, dc, v, dm] + ([] if tool is None else [tool])
    if not all(math.isfinite(x) for x in inputs):
        assert cmd.cannot_command is CannotCommand.NON_FINITE_INPUT


# ----------------------------------------------------------------------------------------------
# Saturation, exact y_T


@pytest.mark.parametrize("law", ALL_LAWS)
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_saturation(law: LawName, sign: float) -> None:
    cmd = run(law, Deviation(lateral=sign * 8.0, angular=0.0, curvature=0.0))
    assert cmd.saturated
    assert cmd.angle == -sign * LIMITS.max_angle
    assert cmd.unsaturated is not None
    assert abs(cmd.unsaturated) > LIMITS.max_angle
    assert math.copysign(1.0, cmd.unsaturated) == -sign
    small = run(law, Deviation(lateral=sign * 0.1, angular=0.0, curvature=0.0), geometry=CENTRE)
    assert not small.saturated
    assert small.angle == small.unsaturated


def test_backstepping_uses_exact_tool_lateral_when_given() -> None:
    y, th, c, dm = 0.3, 0.1, 0.08, 0.05
    meas = Measurement(speed=1.0, steering_angle=dm)
    formula = run(LawName.BACKSTEPPING, Deviation(y, th, c), meas=meas)
    y_t_formula = ref_tool_lateral(y, th, c, PAPER_TOOL.ts, PAPER_TOOL.ty)
    assert formula.diagnostics.tool_lateral == pytest.approx(y_t_formula, abs=1e-12)
    exact = y_t_formula + 0.07
    given_ = run(LawName.BACKSTEPPING, Deviation(y, th, c, tool_lateral=exact), meas=meas)
    assert given_.diagnostics.tool_lateral == exact
    bg = GAINS.backstepping
    expected = ref_backstepping(y, th, c, exact, PAPER_TOOL.ty, dm, bg.k_y, bg.k_theta)
    assert given_.angle == pytest.approx(expected, abs=1e-12)
    assert given_.angle != pytest.approx(formula.angle, abs=1e-3)
    same = run(LawName.BACKSTEPPING, Deviation(y, th, c, tool_lateral=y_t_formula), meas=meas)
    assert same.angle == pytest.approx(formula.angle, abs=1e-12)


def test_classical_family_ignores_exact_tool_lateral() -> None:
    for law in CLASSICAL_FAMILY:
        a = run(law, Deviation(0.3, 0.1, 0.08))
        b = run(law, Deviation(0.3, 0.1, 0.08, tool_lateral=5.0))
        assert a.angle == b.angle


# ----------------------------------------------------------------------------------------------
# Parameters, dispatch


def test_parameter_validation() -> None:
    for make in (
        lambda: ClassicalGains(kp=0.0, kd=1.0),
        lambda: ClassicalGains(kp=1.0, kd=-1.0),
        lambda: ClassicalGains(kp=math.nan, kd=1.0),
        lambda: BacksteppingGains(k_y=0.0, k_theta=1.0),
        lambda: BacksteppingGains(k_y=0.2, k_theta=math.inf),
        lambda: ControlGeometry(wheelbase=0.0, implement=PAPER_TOOL),
        lambda: SteeringLimits(max_angle=0.0),
        lambda: SteeringLimits(max_angle=2.0),
        lambda: SteeringLimits(max_angle=0.5, min_speed=0.0),
        lambda: SteeringLimits(max_angle=0.5, min_alpha=1.0),
        lambda: SteeringLimits(max_angle=0.5, min_turn_factor=-1.0),
        lambda: ClassicalGains.from_settling_distance(0.0),
        lambda: ClassicalGains.from_settling_distance(10.0, band=1.5),
    ):
        with pytest.raises(ConfigError):
            make()


def test_paper_gains_and_matching() -> None:
    g = Gains.paper()
    assert (g.backstepping.k_y, g.backstepping.k_theta) == (0.21, 0.63)
    assert g.classical.kd == 0.63
    assert g.classical.kp == pytest.approx(0.21 * 0.63)
    m = ClassicalGains.matching(BacksteppingGains(k_y=0.3, k_theta=1.1))
    assert (m.kp, m.kd) == pytest.approx((0.33, 1.1))


def test_dispatcher_matches_direct_calls_and_rejects_unknown() -> None:
    dev = Deviation(0.4, -0.1, 0.05, 0.001)
    meas = Measurement(1.0, 0.1)
    direct: dict[LawName, SteeringCommand] = {
        LawName.CLASSICAL: classical(dev, GEOM, GAINS.classical, LIMITS, meas),
        LawName.DESIRED_DEVIATION: desired_deviation(dev, GEOM, GAINS.classical, LIMITS, meas),
        LawName.LINE_SHIFT: line_shift(dev, GEOM, GAINS.classical, LIMITS, meas),
        LawName.BACKSTEPPING: backstepping(dev, GEOM, GAINS.backstepping, LIMITS, meas),
    }
    for name, cmd in direct.items():
        assert compute_command(name, dev, GEOM, GAINS, LIMITS, meas) == cmd
        assert cmd.law is name
        assert compute_command(LawName(name.value), dev, GEOM, GAINS, LIMITS, meas) == cmd
    with pytest.raises(ImplementdError, match="law"):
        compute_command("pure-pursuit", dev, GEOM, GAINS, LIMITS, meas)  # type: ignore[arg-type]  # unknown law on purpose


# ----------------------------------------------------------------------------------------------
# Settling distance


def ode_settling(kp: float, kd: float, initial: float, band: float) -> float:
    """Last time |y| = band from a numerical integration (events on y = +-band)."""
    a = 0.5 * kd
    slowest = a - math.sqrt(a * a - kp) if a * a > kp else a  # slowest decay rate
    horizon = 2.0 * (math.log(abs(initial) / band) + 10.0) / slowest + 10.0

    def up(_s: float, z: np.ndarray) -> float:
        return float(z[0] - band)

    def down(_s: float, z: np.ndarray) -> float:
        return float(z[0] + band)

    def extremum(_s: float, z: np.ndarray) -> float:
        return float(z[1])

    sol = solve_ivp(
        lambda _s, z: [z[1], -kd * z[1] - kp * z[0]],
        (0.0, horizon),
        [initial, 0.0],
        events=[up, down, extremum],
        method="DOP853",
        rtol=1e-11,
        atol=1e-13,
        max_step=min(0.5, 1.0 / math.sqrt(kp)),
        dense_output=True,
    )
    crossings = [t for ev in sol.t_events[:2] for t in ev]
    assert abs(sol.y[0, -1]) < band  # the horizon really is past settling
    # A peak that barely exceeds the band is crossed twice within one solver step, which the
    # sign-change event detection cannot see: find the last extremum above the band and the
    # crossing after it from the dense output (hypothesis found kp 0.943, kd 0.05).
    above = [s for s in sol.t_events[2] if abs(sol.sol(s)[0]) >= band]
    last = max(crossings, default=0.0)
    if above and above[-1] > last:
        lo, hi = above[-1], above[-1] + math.pi / math.sqrt(max(kp - a * a, 1e-12))
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if abs(sol.sol(mid)[0]) >= band:
                lo = mid
            else:
                hi = mid
        last = lo
    return last


@pytest.mark.parametrize(
    ("kp", "kd", "label"),
    [
        (0.21 * 0.63, 0.63, "paper, under-damped zeta=0.866"),
        (1.0, 0.3, "lightly damped zeta=0.15"),
        (0.25, 1.0, "critically damped"),
        (0.1, 1.5, "over-damped zeta=2.37"),
        (0.04, 0.4000001, "barely over-damped"),
        (0.04, 0.3999999, "barely under-damped"),
    ],
)
@pytest.mark.parametrize(("initial", "band"), [(1.0, 0.05), (1.0, 0.01), (-2.0, 0.05)])
def test_settling_distance_matches_ode(
    kp: float, kd: float, label: str, initial: float, band: float
) -> None:
    expected = ode_settling(kp, kd, initial, band)
    got = theoretical_settling_distance(kp, kd, initial=initial, band=band)
    assert got == pytest.approx(expected, abs=1e-5, rel=1e-6), label


@given(
    kp=st.floats(0.01, 4.0),
    kd=st.floats(0.05, 4.0),
    band=st.floats(0.005, 0.5),
)
@example(kp=0.943359375, kd=0.05, band=0.05)  # a peak 0.3 % above the band
@settings(max_examples=15, deadline=None)
def test_settling_distance_matches_ode_random(kp: float, kd: float, band: float) -> None:
    expected = ode_settling(kp, kd, 1.0, band)
    got = theoretical_settling_distance(kp, kd, band=band)
    assert got == pytest.approx(expected, abs=1e-4, rel=1e-6)


def test_settling_distance_strongly_over_damped() -> None:
    # Settles only after ~200 m: regression for an exp overflow in the over-damped form.
    expected = ode_settling(0.03125, 3.0, 1.0, 0.125)
    assert expected > 150.0
    assert theoretical_settling_distance(0.03125, 3.0, band=0.125) == pytest.approx(
        expected, abs=1e-5, rel=1e-6
    )
    assert math.isfinite(theoretical_settling_distance(1e-4, 4.0, band=0.01))


def test_settling_distance_edge_cases() -> None:
    assert theoretical_settling_distance(1.0, 1.0, initial=0.01, band=0.05) == 0.0
    # Scale invariance in the initial offset.
    assert theoretical_settling_distance(0.3, 0.5, initial=2.0, band=0.1) == pytest.approx(
        theoretical_settling_distance(0.3, 0.5, initial=1.0, band=0.05), rel=1e-9
    )
    # Continuous through critical damping.
    crit = theoretical_settling_distance(0.25, 1.0)
    assert theoretical_settling_distance(0.25, 1.0 + 1e-9) == pytest.approx(crit, rel=1e-6)
    assert theoretical_settling_distance(0.25, 1.0 - 1e-9) == pytest.approx(crit, rel=1e-6)
    with pytest.raises(ConfigError):
        theoretical_settling_distance(0.0, 1.0)
    with pytest.raises(ConfigError):
        theoretical_settling_distance(1.0, 1.0, initial=math.nan)


def test_paper_gains_settling_numbers_in_docstring() -> None:
    kp, kd = 0.21 * 0.63, 0.63
    assert theoretical_settling_distance(kp, kd, band=0.05) == pytest.approx(10.41, abs=0.01)
    assert theoretical_settling_distance(kp, kd, band=0.01) == pytest.approx(12.82, abs=0.01)
    # The only overshoot is ~0.43 % at ~17.3 m, so bands straddling it jump past 15 m.
    assert theoretical_settling_distance(kp, kd, band=0.0044) < 14.0
    assert theoretical_settling_distance(kp, kd, band=0.0043) > 17.0
    assert math.log(20.0) / 0.21 == pytest.approx(14.27, abs=0.01)


@given(
    distance=st.floats(1.0, 100.0),
    damping=st.floats(0.2, 3.0),
    band=st.floats(0.01, 0.3),
)
@settings(max_examples=50, deadline=None)
def test_from_settling_distance_round_trips(distance: float, damping: float, band: float) -> None:
    g = ClassicalGains.from_settling_distance(distance, damping=damping, band=band)
    assert g.kd / (2.0 * math.sqrt(g.kp)) == pytest.approx(damping, rel=1e-9)
    got = theoretical_settling_distance(g.kp, g.kd, band=band)
    assert got == pytest.approx(distance, rel=1e-7)


def test_from_settling_distance_checked_by_ode() -> None:
    g = ClassicalGains.from_settling_distance(15.0)
    assert ode_settling(g.kp, g.kd, 1.0, 0.05) == pytest.approx(15.0, abs=1e-4)


# ----------------------------------------------------------------------------------------------
# Closed loop on the kinematic bicycle in the Frenet frame (no simulator)


def exact_tool_lateral(y: float, th: float, c: float, ts: float, ty: float) -> float:
    """T's signed distance to the circle of curvature c through O's projection (or the line)."""
    tx = ts * math.cos(th) - ty * math.sin(th)  # in the tangent frame at O's projection
    tl = y + ts * math.sin(th) + ty * math.cos(th)
    if c == 0.0:
        return tl
    return 1.0 / c - math.copysign(math.hypot(tx, tl - 1.0 / c), c)


def closed_loop(
    law: LawName,
    y0: float,
    curvature: float,
    distance: float,
    *,
    tool: ImplementGeometry = PAPER_TOOL,
    speed: float = 1.0,
    dt: float = 0.01,
) -> list[float]:
    """Euler-integrate eq. DotTheata on an arc of constant curvature; return exact y_T per step.

    The steering actuator is ideal with one tick of delay: the measured angle is the previous
    command, which is what the laws see on a real machine.
    """
    geometry = ControlGeometry(L, tool)
    limits = SteeringLimits(max_angle=0.6)
    y, th, s, delta = y0, 0.0, 0.0, 0.0
    history: list[float] = []
    while s < distance:
        dev = Deviation(lateral=y, angular=th, curvature=curvature)
        cmd = compute_command(law, dev, geometry, GAINS, limits, Measurement(speed, delta))
        assert cmd.angle is not None, cmd
        alpha = 1.0 - curvature * y
        s_dot = speed * math.cos(th) / alpha
        y_dot = speed * math.sin(th)
        th_dot = speed * (math.tan(delta) / L - curvature * math.cos(th) / alpha)
        s, y, th = s + s_dot * dt, y + y_dot * dt, th + th_dot * dt
        delta = cmd.angle
        history.append(exact_tool_lateral(y, th, curvature, tool.ts, tool.ty))
    return history


def test_closed_loop_straight_from_one_metre() -> None:
    y0 = 1.0 - PAPER_TOOL.ty  # y_T = 1 m at theta~ = 0
    assert exact_tool_lateral(y0, 0.0, 0.0, PAPER_TOOL.ts, PAPER_TOOL.ty) == pytest.approx(1.0)
    last_10_m = 1000  # steps at 1 m/s, dt = 0.01
    for law in (LawName.BACKSTEPPING, LawName.DESIRED_DEVIATION, LawName.LINE_SHIFT):
        y_t = closed_loop(law, y0, 0.0, 90.0)
        assert max(abs(v) for v in y_t[-last_10_m:]) < 0.01, law
        assert abs(y_t[-1]) < 0.01, law
    y_t = closed_loop(LawName.CLASSICAL, y0, 0.0, 90.0)
    assert abs(abs(y_t[-1]) - abs(PAPER_TOOL.ty)) < 0.01
    assert y_t[-1] == pytest.approx(PAPER_TOOL.ty, abs=0.01)


@pytest.mark.parametrize("c", [0.05, -0.05])
def test_closed_loop_on_circle(c: float) -> None:
    # From O on a 20 m-radius arc: both offset laws put T on the arc; controlling O leaves
    # |y_T| > |Ty| in the left curve and < |Ty| in the right one (the paper's lever-arm
    # observation); line-shift is exact only on straights.
    for law in (LawName.BACKSTEPPING, LawName.DESIRED_DEVIATION):
        assert abs(closed_loop(law, 0.0, c, 80.0)[-1]) < 0.01, law
    final_o = closed_loop(LawName.CLASSICAL, 0.0, c, 60.0)[-1]
    expected_o = exact_tool_lateral(0.0, 0.0, c, PAPER_TOOL.ts, PAPER_TOOL.ty)
    assert final_o == pytest.approx(expected_o, abs=0.005)
    if c > 0:
        assert abs(final_o) > abs(PAPER_TOOL.ty) + 0.1
    else:
        assert abs(final_o) < abs(PAPER_TOOL.ty) - 0.1
    final_shift = closed_loop(LawName.LINE_SHIFT, 0.0, c, 60.0)[-1]
    assert abs(final_shift) > 0.1


def settling_from(history: list[float], band: float, step: float) -> float:
    return max(i for i, v in enumerate(history) if abs(v) >= band) * step


def test_matching_gains_give_both_families_the_theoretical_distance() -> None:
    # Ts = Ty = 0: the linearised backstepping cascade is exactly y'' + k_theta y' +
    # k_theta k_y y = 0, and desired-deviation is y'' + Kd y' + Kp y = 0 with the matched
    # gains; small offset so the linearisation holds; 5 % band.
    centred = ImplementGeometry(ts=0.0, ty=0.0)
    cg = GAINS.classical
    expected = theoretical_settling_distance(cg.kp, cg.kd, band=0.05)
    assert expected == pytest.approx(10.41, abs=0.01)
    for law in (LawName.BACKSTEPPING, LawName.DESIRED_DEVIATION):
        history = closed_loop(law, 0.01, 0.0, 25.0, tool=centred)
        assert settling_from(history, 0.05 * 0.01, 0.01) == pytest.approx(expected, abs=0.15)


def test_backstepping_is_linearly_unstable_for_ts_below_minus_one_over_ky() -> None:
    # Keeping Cond01's alpha gamma Ts term, the damping is k_theta (1 + k_y Ts): with
    # k_y = 0.21 the cascade loses stability at Ts = -4.76 m (module docstring).
    y_t0 = 0.01
    stable = closed_loop(
        LawName.BACKSTEPPING, y_t0 + 0.5, 0.0, 100.0, tool=ImplementGeometry(-4.0, -0.5)
    )
    assert abs(stable[-1]) < 0.2 * y_t0
    unstable = closed_loop(
        LawName.BACKSTEPPING, y_t0 + 0.5, 0.0, 100.0, tool=ImplementGeometry(-5.5, -0.5)
    )
    assert max(abs(v) for v in unstable[-1000:]) > 10.0 * y_t0


# ----------------------------------------------------------------------------------------------
# The shared ends of every law (mpc, predictive and sliding_laws use them too)


def test_refuse_drops_every_non_finite_diagnostic_and_keeps_the_rest() -> None:
    names = [f.name for f in dataclasses.fields(LawDiagnostics)]
    for bad in (math.inf, -math.inf, math.nan):
        for name in names:
            given_ = dict.fromkeys(names, 0.25) | {name: bad}
            cmd = refuse(LawName.MPC, CannotCommand.NON_FINITE_RESULT, LawDiagnostics(**given_))
            assert cmd.angle is None
            assert cmd.unsaturated is None
            assert not cmd.saturated
            assert cmd.law is LawName.MPC
            assert cmd.cannot_command is CannotCommand.NON_FINITE_RESULT
            kept = {n: getattr(cmd.diagnostics, n) for n in names}
            assert kept == dict.fromkeys(names, 0.25) | {name: None}


def test_finish_saturates_or_refuses_a_non_finite_result() -> None:
    d = LawDiagnostics(alpha=1.0)
    cmd = finish(LawName.PREDICTIVE, 0.7, LIMITS, d)
    assert (cmd.angle, cmd.unsaturated, cmd.saturated) == (0.6, 0.7, True)
    cmd = finish(LawName.PREDICTIVE, -0.1, LIMITS, d)
    assert (cmd.angle, cmd.unsaturated, cmd.saturated) == (-0.1, -0.1, False)
    assert finish(LawName.PREDICTIVE, math.nan, LIMITS, d).cannot_command is (
        CannotCommand.NON_FINITE_RESULT
    )
    refused = finish(LawName.PREDICTIVE, 0.1, LIMITS, LawDiagnostics(gamma=math.inf))
    assert refused.cannot_command is CannotCommand.NON_FINITE_RESULT
    assert refused.diagnostics.gamma is None
