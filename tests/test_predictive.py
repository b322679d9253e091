"""Tests for implementd.core.predictive: closed forms, the steady arc, properties, stability."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import (
    CannotCommand,
    ClassicalGains,
    ControlGeometry,
    Deviation,
    Gains,
    LawName,
    Measurement,
    SteeringLimits,
    classical,
    compute_command,
)
from implementd.core.predictive import (
    CurvaturePreview,
    PredictiveGains,
    Profile,
    Sliding,
    equivalent_pd,
    predictive,
    preview_window,
    require_stable,
    stability,
    steady_curvature,
)
from implementd.errors import ConfigError

L = 1.2
REAR = ImplementGeometry(ts=-2.5, ty=-0.5, name="rear-weeder")
FRONT = ImplementGeometry(ts=2.5, ty=-0.5, name="front")
LIMITS = SteeringLimits(max_angle=math.radians(30.0))
IDEAL = PredictiveGains(lag=0.0, dead_time=0.0)


def constant_preview(
    gains: PredictiveGains, implement: ImplementGeometry, c: float, last: float | None = None
) -> CurvaturePreview:
    start, count = preview_window(gains, implement)
    return CurvaturePreview(start, gains.preview_step, (c,) * count, last)


# ---- closed forms -------------------------------------------------------------------------


def test_straight_line_ts_zero_is_the_linear_classical_law() -> None:
    """Ts = Ty = 0, ideal actuator: kappa_r = -Kp y - Kd theta with equivalent_pd's gains."""
    point = ImplementGeometry(ts=0.0, ty=0.0)
    geometry = ControlGeometry(L, point)
    kp, kd = equivalent_pd(IDEAL)
    assert kp > 0.0
    assert kd > 0.0
    preview = constant_preview(IDEAL, point, 0.0)
    for y, th in ((1e-3, 0.0), (0.0, 1e-3), (-2e-3, 5e-4), (1e-4, -1e-3)):
        dev = Deviation(lateral=y, angular=th, curvature=0.0)
        command = predictive(dev, geometry, IDEAL, LIMITS, Measurement(1.0, 0.0), preview)
        assert command.angle is not None
        kappa = math.tan(command.angle) / L
        assert kappa == pytest.approx(-kp * y - kd * th, rel=1e-3, abs=1e-9)
        # ...which is the Lenain 2004 law with those gains, linearised.
        reference = classical(
            dev, geometry, ClassicalGains(kp=kp, kd=kd), LIMITS, Measurement(1.0, 0.0)
        )
        assert reference.angle is not None
        assert command.angle == pytest.approx(reference.angle, rel=2e-3, abs=1e-9)


def test_equivalent_pd_is_the_least_squares_fit_of_the_profile() -> None:
    # One coincidence point at H with the exponential profile: u = (r(H) - f(H)) / g(H),
    # f = e + theta H, g = H^2 / 2, so Kp = 2 (1 - e^{-H/D}) / H^2 and Kd = 2 / H.
    gains = replace(IDEAL, points=1, horizon=6.0, convergence=2.0, profile=Profile.EXPONENTIAL)
    kp, kd = equivalent_pd(gains)
    assert kp == pytest.approx(2.0 * (1.0 - math.exp(-3.0)) / 36.0, rel=1e-12)
    assert kd == pytest.approx(2.0 / 6.0, rel=1e-12)


@pytest.mark.parametrize("implement", [REAR, FRONT, ImplementGeometry(-1.0, 0.8)])
@pytest.mark.parametrize("radius", [8.0, -12.0, 30.0])
def test_constant_arc_steady_state_is_exact(implement: ImplementGeometry, radius: float) -> None:
    """On an arc, started in the steady state of eq. R2, the law asks for that steady angle."""
    c = 1.0 / radius
    kappa = steady_curvature(c, implement)
    assert kappa is not None
    # O turns on a circle concentric with the path; T on the path itself: |T - C| = |R|.
    r_o = 1.0 / kappa
    centre_to_tool = math.hypot(implement.ts, implement.ty - r_o)
    assert centre_to_tool == pytest.approx(abs(radius), rel=1e-12)
    lateral = radius - r_o  # O's signed offset from the path (heading error 0)
    delta = math.atan(L * kappa)
    gains = PredictiveGains()
    dev = Deviation(lateral=lateral, angular=0.0, curvature=c)
    preview = constant_preview(gains, implement, c, last=delta)
    command = predictive(
        dev, ControlGeometry(L, implement), gains, LIMITS, Measurement(0.75, delta), preview
    )
    assert command.angle is not None, command.cannot_command
    assert command.diagnostics.tool_lateral == pytest.approx(0.0, abs=2e-4)
    assert command.angle == pytest.approx(delta, abs=2e-4)


def test_without_preview_the_law_uses_the_osculating_circle() -> None:
    dev = Deviation(lateral=0.1, angular=0.02, curvature=0.05)
    geometry = ControlGeometry(L, REAR)
    gains = PredictiveGains()
    alone = predictive(dev, geometry, gains, LIMITS, Measurement(0.75, 0.0))
    circle = predictive(
        dev, geometry, gains, LIMITS, Measurement(0.75, 0.0), constant_preview(gains, REAR, 0.05)
    )
    assert alone.angle is not None
    assert circle.angle is not None
    assert alone.angle == pytest.approx(circle.angle, abs=2e-3)


def test_compute_command_dispatches_predictive() -> None:
    dev = Deviation(lateral=0.05, angular=0.0, curvature=0.0)
    geometry = ControlGeometry(L, REAR)
    command = compute_command(
        LawName.PREDICTIVE, dev, geometry, Gains.paper(), LIMITS, Measurement(0.75, 0.0)
    )
    assert command.law is LawName.PREDICTIVE
    assert command.angle is not None


def test_preview_ahead_of_a_curve_steers_before_the_implement_reaches_it() -> None:
    """Rear implement, straight now, a left curve 3 m ahead of T: turn left already (Z)."""
    gains = PredictiveGains()
    start, count = preview_window(gains, REAR)
    values = tuple(
        0.1 if start + k * gains.preview_step > REAR.ts + 3.0 else 0.0 for k in range(count)
    )
    preview = CurvaturePreview(start, gains.preview_step, values, 0.0)
    dev = Deviation(lateral=0.5, angular=0.0, curvature=0.0)  # T on the line (Ty = -0.5)
    command = predictive(
        dev, ControlGeometry(L, REAR), gains, LIMITS, Measurement(0.75, 0.0), preview
    )
    assert command.angle is not None
    assert command.angle > math.radians(0.5)
    # The reactive laws see nothing yet: c = 0 at O and y_T = 0.
    back = compute_command(
        LawName.BACKSTEPPING,
        dev,
        ControlGeometry(L, REAR),
        Gains.paper(),
        LIMITS,
        Measurement(0.75, 0.0),
    )
    assert back.angle == pytest.approx(0.0, abs=1e-12)


# ---- refusals ------------------------------------------------------------------------------


def test_refusals_are_typed() -> None:
    geometry = ControlGeometry(L, REAR)
    gains = PredictiveGains()
    ok_dev = Deviation(0.0, 0.0, 0.0)
    cases = [
        (
            Deviation(math.nan, 0.0, 0.0),
            Measurement(1.0, 0.0),
            None,
            CannotCommand.NON_FINITE_INPUT,
        ),
        (ok_dev, Measurement(0.0, 0.0), None, CannotCommand.SPEED_TOO_LOW),
        (Deviation(0.0, 0.0, 0.5), Measurement(1.0, 0.0), None, CannotCommand.H5_VIOLATED),
        (Deviation(25.0, 0.0, 0.04), Measurement(1.0, 0.0), None, CannotCommand.ALPHA_SINGULAR),
    ]
    for dev, meas, preview, reason in cases:
        command = predictive(dev, geometry, gains, LIMITS, meas, preview)
        assert command.angle is None
        assert command.cannot_command is reason
    bad = constant_preview(gains, REAR, 0.0)
    bad = replace(bad, curvatures=(*bad.curvatures[:-1], math.inf))
    command = predictive(ok_dev, geometry, gains, LIMITS, Measurement(1.0, 0.0), bad)
    assert command.cannot_command is CannotCommand.NON_FINITE_INPUT
    tight = replace(bad, curvatures=(*bad.curvatures[:-1], 0.6))  # 1/0.6 < reach 2.55 m ahead
    command = predictive(ok_dev, geometry, gains, LIMITS, Measurement(1.0, 0.0), tight)
    assert command.cannot_command is CannotCommand.H5_VIOLATED
    slip = Sliding(beta_r=math.nan)
    command = predictive(ok_dev, geometry, gains, LIMITS, Measurement(1.0, 0.0), None, slip)
    assert command.cannot_command is CannotCommand.NON_FINITE_INPUT


def test_a_huge_finite_speed_is_refused_not_raised() -> None:
    # Hypothesis found it: v = 1.1e308 overflows the look-ahead distances (d, lambda) to inf and
    # tan(mu) raised "math domain error"; an overflowing intermediate is NON_FINITE_RESULT.
    implement = ImplementGeometry(1.0, 0.0)
    gains = PredictiveGains()
    start, count = preview_window(gains, implement)
    values = tuple(0.0 if k > count // 2 else 0.5 for k in range(count))
    preview = CurvaturePreview(start, gains.preview_step, values, None)
    command = predictive(
        Deviation(0.0, 0.0, 0.5),
        ControlGeometry(L, implement),
        gains,
        LIMITS,
        Measurement(1.0972179652464244e308, 1.0),
        preview,
        Sliding(0.0, 0.0),
    )
    assert command.angle is None
    assert command.cannot_command is CannotCommand.NON_FINITE_RESULT


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("horizon", 0.1),
        ("convergence", -1.0),
        ("points", 0),
        ("preview_step", math.nan),
        ("lag", -0.1),
        ("max_speed", 100.0),
    ],
)
def test_settings_out_of_range_name_the_key(field: str, value: float) -> None:
    kwargs: dict[str, Any] = {field: value}  # one field at a time, by name
    with pytest.raises(ConfigError, match=f"predictive.{field}"):
        PredictiveGains(**kwargs)


# ---- properties ----------------------------------------------------------------------------

finite = st.floats(-1e6, 1e6, allow_nan=False)
any_float = st.floats(allow_nan=True, allow_infinity=True) | finite


@given(
    y=any_float,
    th=any_float,
    c=any_float,
    v=any_float,
    delta=any_float,
    ts=st.floats(-5.0, 5.0),
    ty=st.floats(-2.0, 2.0),
    ahead=st.floats(-0.5, 0.5),
    last=st.none() | any_float,
    beta=st.floats(-0.3, 0.3),
)
@settings(max_examples=300, deadline=None)
def test_finite_command_or_typed_refusal(
    y: float,
    th: float,
    c: float,
    v: float,
    delta: float,
    ts: float,
    ty: float,
    ahead: float,
    last: float | None,
    beta: float,
) -> None:
    implement = ImplementGeometry(ts, ty)
    gains = PredictiveGains()
    start, count = preview_window(gains, implement)
    values = tuple(
        ahead if k > count // 2 else (c if math.isfinite(c) else 0.0) for k in range(count)
    )
    preview = CurvaturePreview(start, gains.preview_step, values, last)
    command = predictive(
        Deviation(y, th, c),
        ControlGeometry(L, implement),
        gains,
        LIMITS,
        Measurement(v, delta),
        preview,
        Sliding(beta, 0.5 * beta),
    )
    if command.angle is None:
        assert isinstance(command.cannot_command, CannotCommand)
    else:
        assert math.isfinite(command.angle)
        assert abs(command.angle) <= LIMITS.max_angle
        assert command.unsaturated is not None
        assert math.isfinite(command.unsaturated)
    for value in (command.diagnostics.tool_lateral, command.diagnostics.e_theta):
        assert value is None or math.isfinite(value)


@given(
    y=st.floats(-1.0, 1.0),
    th=st.floats(-0.3, 0.3),
    c=st.floats(-0.1, 0.1),
    c_ahead=st.floats(-0.1, 0.1),
    delta=st.floats(-0.3, 0.3),
    rear=st.booleans(),
    ty=st.floats(-1.0, 1.0),
)
@settings(max_examples=150, deadline=None)
def test_mirror_symmetry_front_and_rear(
    y: float, th: float, c: float, c_ahead: float, delta: float, rear: bool, ty: float
) -> None:
    """Mirroring the world left-right (y, theta, c, Ty, delta -> their negatives) mirrors the
    command, for a front and for a rear implement."""
    implement = ImplementGeometry(-2.5 if rear else 2.5, ty)
    mirrored = ImplementGeometry(implement.ts, -ty)
    gains = PredictiveGains()
    start, count = preview_window(gains, implement)
    values = tuple(c if k < count // 2 else c_ahead for k in range(count))
    preview = CurvaturePreview(start, gains.preview_step, values, delta)
    flipped = CurvaturePreview(start, gains.preview_step, tuple(-v for v in values), -delta)
    one = predictive(
        Deviation(y, th, c),
        ControlGeometry(L, implement),
        gains,
        LIMITS,
        Measurement(1.0, delta),
        preview,
    )
    two = predictive(
        Deviation(-y, -th, -c),
        ControlGeometry(L, mirrored),
        gains,
        LIMITS,
        Measurement(1.0, -delta),
        flipped,
    )
    assert one.cannot_command == two.cannot_command
    if one.angle is not None and two.angle is not None:
        assert one.angle == pytest.approx(-two.angle, abs=1e-9)


# ---- stability -----------------------------------------------------------------------------


def test_default_settings_are_stable_front_and_rear() -> None:
    for ts in (-2.5, -1.0, 0.0, 1.0, 2.5, 3.0):
        result = stability(PredictiveGains(), ImplementGeometry(ts, -0.5), 50.0)
        assert result.ok, result.message
    # A longer rear lever arm needs a longer horizon (g < 0 until ~2 |Ts|): refused, limit named.
    result = stability(PredictiveGains(), ImplementGeometry(-3.0, -0.5), 50.0)
    assert not result.ok
    assert "unstable" in result.message
    assert "needs horizon >= 8.5 m" in result.message


def test_short_horizon_is_refused_with_the_limit_and_the_limit_is_accepted() -> None:
    gains = replace(PredictiveGains(), horizon=4.0)
    result = stability(gains, REAR, 50.0)
    assert not result.ok
    assert "predictive needs horizon >=" in result.message
    needed = float(result.message.split("horizon >= ")[1].split(" m")[0])
    assert stability(replace(gains, horizon=needed), REAR, 50.0).ok
    assert not stability(replace(gains, horizon=needed - 0.5), REAR, 50.0).ok
    with pytest.raises(ConfigError, match="unstable"):
        require_stable(gains, REAR, 50.0)


def test_stability_verdict_matches_a_closed_loop_run() -> None:
    """The matrix verdict agrees with the law itself driving the sampled linear loop."""
    from implementd.core.predictive import _loop_decay

    for horizon in (4.0, 8.0):
        gains = replace(PredictiveGains(), horizon=horizon)
        decay = _loop_decay(gains, REAR.ts, 1.0, 50.0)
        # Linear loop driven by the law on a straight: e, theta, kappa, with the law's command.
        e, th, kappa = 0.05, 0.0, 0.0
        dt, v = 0.02, 1.0
        pending = [0.0, 0.0]
        history = []
        geometry = ControlGeometry(L, ImplementGeometry(REAR.ts, 0.0))
        for _ in range(3000):
            dev = Deviation(lateral=e - REAR.ts * th, angular=th, curvature=0.0, tool_lateral=e)
            preview = constant_preview(gains, geometry.implement, 0.0, pending[-1])
            command = predictive(
                dev,
                geometry,
                gains,
                SteeringLimits(math.radians(80.0)),
                Measurement(v, math.atan(L * kappa)),
                preview,
            )
            u = math.tan(command.angle or 0.0) / L
            pending.append(u)
            applied = pending[-3]  # two ticks of dead time (0.04 s at 50 Hz)
            for _sub in range(10):
                h = v * dt / 10
                kappa += h * (applied - kappa) / (v * gains.lag)
                th += h * kappa
                e += h * (th + REAR.ts * kappa)
            history.append(abs(e))
        grows = history[-1] > history[0]
        assert grows == (decay <= 0.0), (horizon, decay, history[0], history[-1])
