"""Steering laws: keep the rear axle O, or the implement point T, on the path.

Theory of operation
-------------------
Each law is a pure function ``(deviation, geometry, gains, limits, measurement) -> command``
(Romea style): no state, no clock, no I/O. Frames, signs and units follow conventions.md:
vehicle frame at O (rear-axle midpoint), x forward, y left; delta > 0 steers left; path
curvature c > 0 for a left turn; y > 0 when O is left of the path; theta~ = wrap(psi - psi_p);
T = (Ts, Ty) in the vehicle frame. Metres, radians, 1/m, 1/m^2, m/s.

Kinematics (Lenain 2004, eq. DotTheata), alpha = 1 - c y:

    s-dot      = v cos(theta~) / alpha
    theta~-dot = v (tan(delta) / L - c cos(theta~) / alpha)
    y-dot      = v sin(theta~)

so in distance (' = d/ds): y' = alpha tan(theta~) and
theta~' = alpha tan(delta) / (L cos(theta~)) - c.

1. ``classical`` -- exact linearisation of the chained form (Lenain 2004; regulates O).
   Chained coordinates a1 = s, a2 = y, a3 = alpha tan(theta~) give a2' = a3 and a3' = m3 with

       m3 = -c' y tan(th) - c alpha tan^2(th)
            + alpha^2 tan(delta) / (L cos^3(th)) - c alpha / cos^2(th)

   (th = theta~, c' = dc/ds). Choosing m3 = -Kd a3 - Kp (a2 - y_d) and solving for delta:

       delta = atan(L [cos^3(th)/alpha^2 (c' y tan(th) - Kd alpha tan(th) - Kp (y - y_d)
                       + c alpha tan^2(th)) + c cos(th)/alpha])

   which makes (y - y_d)'' + Kd (y - y_d)' + Kp (y - y_d) = 0 exactly in distance while y_d is
   constant. ``classical`` uses y_d = 0.

2. ``desired_deviation`` -- section IV.A, eqs. DefYD/DefEAlphaD: y_d = -Ty - e_d with
   e_d = -(1/c)(1 - cos(asin(Ts c))), the O-offset that puts T on the locally circular path at
   theta~ = 0 (:func:`implementd.core.geometry.desired_lateral`). Derivation of how it enters the
   law: the chained form above is a change of coordinates of the *true* state, so alpha and
   the c' y tan(th) term (which comes from differentiating alpha = 1 - c y along s) must keep
   the true y; only the regulated output changes, from a2 to a2 - y_d. With y_d treated as
   piecewise constant (it depends on c(s) only, so y_d' = y_d'' = 0 on straights and on arcs of
   constant curvature), (a2 - y_d)'' = a3' = m3, and m3 = -Kd a3 - Kp (a2 - y_d) gives
   e'' + Kd e' + Kp e = 0 for the tracking error e = y - y_d. Hence only the Kp term sees y_d.
   In curve transitions y_d jumps and the law re-converges at the classical rate.

3. ``line_shift`` -- what popular open-source autosteer does (AgOpenGPS-style "tool offset"):
   the guidance line is shifted sideways by the implement's lateral offset and Ts is ignored:
   y_d = -Ty into the same classical law. Exact on straights, leaves the lever-arm error
   e(Ts) in curves. It is the baseline users compare against.

4. ``backstepping`` -- section IV.B. gamma = omega_bar / v with omega_bar = theta~-dot from
   eq. DotTheata evaluated with the *measured* steering angle:
   gamma = tan(delta_meas) / L - c cos(th) / alpha. y_T is the exact value if the caller
   projected T itself (``Deviation.tool_lateral``), else eq. RelationEcart. Then

       theta~_d = atan((-k_y y_T / alpha) / (1 - gamma Ty))          (eq. Step01)
       e_theta  = th - theta~_d
       delta    = atan(L (-k_theta e_theta + c) cos(th) / alpha)    (eq. ControlLawB)

   Step01 makes y_T' = -k_y y_T + alpha gamma Ts (eq. Cond01) using the corrected eq. DerivYT
   y_T' = alpha [tan(th) (1 - gamma Ty) + gamma Ts] (conventions.md); ControlLawB makes
   theta~' = -k_theta e_theta exactly.

Singularities -- no NaN, inf or wild angle ever leaves this module; instead ``angle`` is None
and ``cannot_command`` says why (checked in this order):

- NON_FINITE_INPUT: any field of the Deviation or Measurement is NaN/inf, whether or not the
  law uses it (a non-finite value anywhere means the estimator upstream is broken).
- SPEED_TOO_LOW: v < min_speed, which includes reversing and standstill (everything is a rate
  per metre travelled forward; gamma divides by v). Applies to every law.
- H5_VIOLATED (desired-deviation, backstepping only -- the laws that use T): reach =
  sqrt(Ts^2 + Ty^2) >= 1/|c| (eq. cond_TsTy). Classical and line-shift ignore Ts and do not
  need H5. The same rule over a whole path (its tightest turn), which every entry point uses
  to select, engage or simulate a law, is :func:`implementd.core.selection.h5_policy`
  (docs/h5.md; predictive and mpc need H5 too).
- ALPHA_SINGULAR: alpha < min_alpha. alpha = 0 is O at the centre of the osculating circle
  (eq. DotTheata); alpha < 0 puts O beyond that centre, where the Frenet projection is no
  longer the nearest point and the curvature feed-forward c cos(th) / alpha flips sign, so it
  is refused too (a superset of |alpha| < min_alpha; a consistent projection has alpha > 0).
- TURN_RADIUS_SINGULAR (backstepping): |1 - gamma Ty| < min_turn_factor, T as far sideways as
  the relative turning radius v / omega_bar: no orientation satisfies Cond01.
- NON_FINITE_RESULT: huge-but-finite inputs overflowed an intermediate (alpha, gamma, y_T,
  the command) to inf/NaN. Diagnostics never carry inf/NaN either (replaced by None).

The output is saturated to +-max_angle (``saturated`` True, ``unsaturated`` kept). The
formulas are 2 pi-periodic in theta~ and the convergence claims hold for |theta~| < pi/2.

Linearised convergence, and what "about 15 m" means
---------------------------------------------------
Near the path on a straight (alpha ~ 1, small angles) the classical family gives
e'' + Kd e' + Kp e = 0 exactly (e = y - y_d). For backstepping, theta~' = -k_theta (th + k_y y_T)
and y_T' = th + Ts th' (the alpha gamma Ts term of Cond01), which gives

    y_T'' + k_theta (1 + k_y Ts) y_T' + k_theta k_y y_T = 0.

The paper neglects alpha gamma Ts ("converges to zero as gamma does"); with that, or exactly for
Ts = 0, this is y_T'' + k_theta y_T' + k_theta k_y y_T = 0, so the matching gains
Kd = k_theta, Kp = k_theta k_y (:meth:`ClassicalGains.matching`) give both families the same
poles and the same theoretical convergence distance. With the term kept the stiffness is the
same but the damping scales by (1 + k_y Ts): for the paper's Ts = -2.5 m, k_y = 0.21 it drops
from zeta = 0.866 to 0.411 (5 % settling 20.6 m instead of 10.4 m for the same initial
condition), and the cascade loses stability at Ts = -1/k_y (-4.76 m with the paper's gains;
the closed-loop tests check Ts = -4 m converges and -5.5 m diverges). For the classical
family T is not a state: on a straight y_T = e + Ts e' (same poles, an extra zero).

The paper's gains k_y = 0.21, k_theta = 0.63 give Kp = 0.1323 /m^2, Kd = 0.63 /m, i.e.
omega_n = 0.364 /m and zeta = sqrt(k_theta / (4 k_y)) = 0.866 (k_theta = 3 k_y). From
:func:`theoretical_settling_distance` (y(0) = 1 m, y'(0) = 0): the response stays within
10 cm after 8.94 m, 5 cm after 10.41 m, 2 cm after 11.95 m, 1 cm after 12.82 m, 0.5 cm after
13.44 m. No band gives 15 m: the only overshoot that matters is 0.43 % (e^{-zeta pi /
sqrt(1 - zeta^2)}, peak at 17.3 m), so every band above 0.43 % settles on the first approach
(<= 13.5 m) and every band below it after 17.3 m. So "about 15 m" is not the settling distance
of the second-order cascade; it matches the outer loop alone, y_T' = -k_y y_T, whose 95 %
distance is ln(20) / k_y = 14.3 m (3 / k_y), i.e. the backstepping design intent k_theta >> k_y.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from enum import StrEnum
from types import MappingProxyType
from typing import TYPE_CHECKING, ClassVar, NamedTuple

from implementd.core.geometry import (
    ImplementGeometry,
    check_h5,
    desired_lateral,
    tool_lateral_local_circle,
)
from implementd.core.ranges import Range
from implementd.errors import ConfigError

if TYPE_CHECKING:
    from implementd.core.predictive import CurvaturePreview, PredictiveGains

__all__ = [
    "BacksteppingGains",
    "CannotCommand",
    "ClassicalGains",
    "ControlGeometry",
    "Deviation",
    "Gains",
    "LawDiagnostics",
    "LawName",
    "Measurement",
    "SteeringCommand",
    "SteeringLimits",
    "ToolErrorSource",
    "backstepping",
    "classical",
    "compute_command",
    "desired_deviation",
    "finish",
    "input_values",
    "line_shift",
    "refuse",
    "theoretical_settling_distance",
]


class ToolErrorSource(StrEnum):
    """Where the laws take y_T from."""

    FORMULA = "formula"  # eq. RelationEcart from (y, theta~, c) at O: the paper's choice
    EXACT = "exact"  # T projected onto the stored path


class LawName(StrEnum):
    CLASSICAL = "classical"
    DESIRED_DEVIATION = "desired-deviation"
    BACKSTEPPING = "backstepping"
    LINE_SHIFT = "line-shift"
    PREDICTIVE = "predictive"  # implementd.core.predictive (needs the curvature preview)
    MPC = "mpc"  # implementd.core.mpc (needs its solver workspace: run through the Controller)


def _require_positive(key: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ConfigError(key, f"must be finite and > 0, got {value!r}")


def _require_positive_gains(section: str, gains: BacksteppingGains | ClassicalGains) -> None:
    """Construction only requires every gain (each key of ``RANGES``) finite and > 0."""
    for key in gains.RANGES:
        _require_positive(f"{section}.{key}", getattr(gains, key))


class Deviation(NamedTuple):
    """Frenet deviations of O, produced each tick by the path projection."""

    lateral: float  # y (m), > 0 when O is left of the path
    angular: float  # theta~ (rad)
    curvature: float  # c(s) at O's projection (1/m), > 0 left turn
    curvature_rate: float = 0.0  # dc/ds (1/m^2)
    tool_lateral: float | None = None  # exact y_T if the caller projected T; None -> RelationEcart


@dataclass(frozen=True, slots=True)
class ControlGeometry:
    wheelbase: float  # L (m)
    implement: ImplementGeometry

    # Accepted in settings (config, scenarios); construction only requires L > 0.
    RANGES: ClassVar[Mapping[str, Range]] = MappingProxyType({"wheelbase": Range(0.2, 20.0, "m")})

    def __post_init__(self) -> None:
        _require_positive("wheelbase", self.wheelbase)


@dataclass(frozen=True, slots=True)
class BacksteppingGains:
    """k_y sets the implement's convergence distance (1/m), k_theta the heading's (1/m)."""

    k_y: float
    k_theta: float

    # Accepted in settings (config, state, control socket, scenarios); construction only
    # requires > 0.
    RANGES: ClassVar[Mapping[str, Range]] = MappingProxyType(
        {
            "k_y": Range(0.0, 10.0, "1/m", low_open=True),
            "k_theta": Range(0.0, 10.0, "1/m", low_open=True),
        }
    )

    def __post_init__(self) -> None:
        _require_positive_gains("backstepping", self)


@dataclass(frozen=True, slots=True)
class ClassicalGains:
    """Gains of y'' + kd y' + kp y = 0 in distance: kp (1/m^2), kd (1/m)."""

    kp: float
    kd: float

    # Accepted in settings, as for BacksteppingGains.
    RANGES: ClassVar[Mapping[str, Range]] = MappingProxyType(
        {
            "kp": Range(0.0, 100.0, "1/m^2", low_open=True),
            "kd": Range(0.0, 100.0, "1/m", low_open=True),
        }
    )

    def __post_init__(self) -> None:
        _require_positive_gains("classical", self)

    @classmethod
    def from_settling_distance(
        cls, distance: float, *, damping: float = 1.0, band: float = 0.05
    ) -> ClassicalGains:
        """Gains whose response from y(0)=1, y'(0)=0 stays within ``band`` after ``distance`` m.

        kp = omega_n^2, kd = 2 damping omega_n. The response is y1(omega_n s) where y1 is the
        omega_n = 1 response, so its settling distance is D1 / omega_n.
        """
        _require_positive("settling distance", distance)
        _require_positive("damping", damping)
        if not 0.0 < band < 1.0:
            raise ConfigError("band", f"must be in (0, 1) (relative to y(0) = 1), got {band!r}")
        unit = theoretical_settling_distance(1.0, 2.0 * damping, band=band)
        omega_n = unit / distance
        return cls(kp=omega_n * omega_n, kd=2.0 * damping * omega_n)

    @classmethod
    def matching(cls, gains: BacksteppingGains) -> ClassicalGains:
        """Kd = k_theta, Kp = k_theta k_y: the same linearised poles as the backstepping law."""
        return cls(kp=gains.k_theta * gains.k_y, kd=gains.k_theta)


@dataclass(frozen=True, slots=True)
class Gains:
    """Every gain a law may need; swapped atomically between ticks."""

    classical: ClassicalGains
    backstepping: BacksteppingGains

    # The flat keys every settings format uses: k_y, k_theta, kp, kd.
    RANGES: ClassVar[Mapping[str, Range]] = MappingProxyType(
        {**BacksteppingGains.RANGES, **ClassicalGains.RANGES}
    )

    def flat(self) -> dict[str, float]:
        """The gains under the flat keys of :attr:`RANGES`, in that order: k_y, k_theta, kp, kd."""
        backstepping, classical = self.backstepping, self.classical
        return {
            "k_y": backstepping.k_y,
            "k_theta": backstepping.k_theta,
            "kp": classical.kp,
            "kd": classical.kd,
        }

    @classmethod
    def paper(cls) -> Gains:
        """The field-test gains: k_y = 0.21, k_theta = 0.63, classical matched to them."""
        bs = BacksteppingGains(k_y=0.21, k_theta=0.63)
        return cls(classical=ClassicalGains.matching(bs), backstepping=bs)


@dataclass(frozen=True, slots=True)
class SteeringLimits:
    max_angle: float  # |delta| saturation (rad)
    min_speed: float = 0.05  # below this v (m/s) the laws cannot command
    min_alpha: float = 0.05  # alpha = 1 - c y below this: singular
    min_turn_factor: float = 0.05  # |1 - gamma Ty| below this: singular (backstepping)

    def __post_init__(self) -> None:
        _require_positive("max_angle", self.max_angle)
        if self.max_angle > math.pi / 2.0:
            raise ConfigError("max_angle", f"must be <= pi/2 rad, got {self.max_angle!r}")
        # All three thresholds guard a division, so zero is not allowed.
        _require_positive("min_speed", self.min_speed)
        _require_positive("min_alpha", self.min_alpha)
        _require_positive("min_turn_factor", self.min_turn_factor)
        if self.min_alpha >= 1.0:
            raise ConfigError(
                "min_alpha", f"must be < 1 (alpha = 1 on the path), got {self.min_alpha!r}"
            )


class Measurement(NamedTuple):
    speed: float  # v (m/s), forward > 0
    steering_angle: float  # measured front-wheel angle (rad), > 0 left


class CannotCommand(StrEnum):
    SPEED_TOO_LOW = "speed-too-low"
    ALPHA_SINGULAR = "alpha-singular"
    TURN_RADIUS_SINGULAR = "turn-radius-singular"
    H5_VIOLATED = "h5-violated"
    NON_FINITE_INPUT = "non-finite-input"
    NON_FINITE_RESULT = "non-finite-result"
    SOLVER_FAILED = "solver-failed"  # mpc: the QP did not converge within its iteration bound


@dataclass(frozen=True, slots=True)
class LawDiagnostics:
    """Intermediate values; None where a law does not use them (or did not get that far)."""

    tool_lateral: float | None = None  # y_T used (exact if given, else RelationEcart)
    desired_lateral: float | None = None  # y_d (desired-deviation, line-shift)
    tracking_error: float | None = None  # y - y_d (classical family)
    theta_desired: float | None = None  # theta~_d (backstepping, eq. Step01)
    e_theta: float | None = None  # theta~ - theta~_d
    alpha: float | None = None  # 1 - c y
    gamma: float | None = None  # omega_bar / v (1/m)


@dataclass(frozen=True, slots=True)
class SteeringCommand:
    law: LawName
    angle: float | None  # saturated command (rad); None when the law cannot command
    unsaturated: float | None
    saturated: bool
    cannot_command: CannotCommand | None
    diagnostics: LawDiagnostics

    @property
    def ok(self) -> bool:
        return self.angle is not None


# --------------------------------------------------------------------------------------------
# Shared pieces


def _finite_or_none(value: float | None) -> float | None:
    return value if value is None or math.isfinite(value) else None


def _diagnostics_finite(d: LawDiagnostics) -> bool:
    values = (
        d.tool_lateral,
        d.desired_lateral,
        d.tracking_error,
        d.theta_desired,
        d.e_theta,
        d.alpha,
        d.gamma,
    )
    return all(v is None or math.isfinite(v) for v in values)


def refuse(law: LawName, reason: CannotCommand, diagnostics: LawDiagnostics) -> SteeringCommand:
    """The command of a law that cannot command: no angle, ``reason``, finite diagnostics."""
    if not _diagnostics_finite(diagnostics):
        # Huge-but-finite inputs can overflow an intermediate; never hand inf/NaN out.
        diagnostics = LawDiagnostics(
            **{
                f.name: _finite_or_none(getattr(diagnostics, f.name))
                for f in fields(LawDiagnostics)
            }
        )
    return SteeringCommand(
        law=law,
        angle=None,
        unsaturated=None,
        saturated=False,
        cannot_command=reason,
        diagnostics=diagnostics,
    )


def finish(
    law: LawName, unsaturated: float, limits: SteeringLimits, diagnostics: LawDiagnostics
) -> SteeringCommand:
    """The command of a law that computed ``unsaturated``: saturated to ``limits.max_angle``,
    or refused (NON_FINITE_RESULT) when it or a diagnostic is not finite."""
    if not (math.isfinite(unsaturated) and _diagnostics_finite(diagnostics)):
        return refuse(law, CannotCommand.NON_FINITE_RESULT, diagnostics)
    limit = limits.max_angle
    angle = min(max(unsaturated, -limit), limit)
    return SteeringCommand(
        law=law,
        angle=angle,
        unsaturated=unsaturated,
        saturated=angle != unsaturated,
        cannot_command=None,
        diagnostics=diagnostics,
    )


def input_values(dev: Deviation, meas: Measurement) -> list[float]:
    """Every number a law is handed in ``dev`` and ``meas`` (y_T when given): each law refuses
    (NON_FINITE_INPUT) unless all are finite, used or not."""
    values = [
        dev.lateral,
        dev.angular,
        dev.curvature,
        dev.curvature_rate,
        meas.speed,
        meas.steering_angle,
    ]
    if dev.tool_lateral is not None:
        values.append(dev.tool_lateral)
    return values


def _input_fault(dev: Deviation, meas: Measurement, limits: SteeringLimits) -> CannotCommand | None:
    """The checks every law shares: finiteness of all inputs, then forward speed."""
    if not all(math.isfinite(v) for v in input_values(dev, meas)):
        return CannotCommand.NON_FINITE_INPUT
    if not meas.speed >= limits.min_speed:
        return CannotCommand.SPEED_TOO_LOW
    return None


def _h5_violated(dev: Deviation, geometry: ControlGeometry) -> bool:
    return not check_h5(geometry.implement, abs(dev.curvature)).ok


def _classical_family(
    law: LawName,
    dev: Deviation,
    geometry: ControlGeometry,
    gains: ClassicalGains,
    limits: SteeringLimits,
    meas: Measurement,
    desired: Callable[[], float | None] | None,
) -> SteeringCommand:
    """The Lenain 2004 law regulating e = y - y_d; ``desired`` computes y_d (None: y_d = 0)."""
    fault = _input_fault(dev, meas, limits)
    if fault is not None:
        return refuse(law, fault, LawDiagnostics())
    y = dev.lateral
    th = dev.angular
    c = dev.curvature
    alpha = 1.0 - c * y
    y_d: float | None = None
    if desired is not None:
        y_d = desired()
        if y_d is None:
            return refuse(law, CannotCommand.H5_VIOLATED, LawDiagnostics(alpha=alpha))
    error = y if y_d is None else y - y_d
    diagnostics = LawDiagnostics(desired_lateral=y_d, tracking_error=error, alpha=alpha)
    if not alpha >= limits.min_alpha:
        return refuse(law, CannotCommand.ALPHA_SINGULAR, diagnostics)
    cos_t = math.cos(th)
    tan_t = math.tan(th)
    m3_terms = (
        dev.curvature_rate * y * tan_t
        - gains.kd * alpha * tan_t
        - gains.kp * error
        + c * alpha * tan_t * tan_t
    )
    tan_delta = geometry.wheelbase * (cos_t**3 / (alpha * alpha) * m3_terms + c * cos_t / alpha)
    return finish(law, math.atan(tan_delta), limits, diagnostics)


# --------------------------------------------------------------------------------------------
# The laws


def classical(
    dev: Deviation,
    geometry: ControlGeometry,
    gains: ClassicalGains,
    limits: SteeringLimits,
    meas: Measurement,
) -> SteeringCommand:
    """Lenain 2004 exact linearisation regulating O onto the path (y_d = 0); ignores T."""
    return _classical_family(LawName.CLASSICAL, dev, geometry, gains, limits, meas, None)


def desired_deviation(
    dev: Deviation,
    geometry: ControlGeometry,
    gains: ClassicalGains,
    limits: SteeringLimits,
    meas: Measurement,
) -> SteeringCommand:
    """Section IV.A: the classical law regulating y to y_d = -Ty - e_d (eq. DefYD).

    Only the Kp term sees y_d; alpha and the dc/ds term keep the true y (module docstring).
    Requires H5.
    """

    def y_d() -> float | None:
        if _h5_violated(dev, geometry):
            return None
        return desired_lateral(dev.curvature, geometry.implement)

    return _classical_family(LawName.DESIRED_DEVIATION, dev, geometry, gains, limits, meas, y_d)


def line_shift(
    dev: Deviation,
    geometry: ControlGeometry,
    gains: ClassicalGains,
    limits: SteeringLimits,
    meas: Measurement,
) -> SteeringCommand:
    """AgOpenGPS-style tool offset: the classical law regulating y to y_d = -Ty; Ts ignored."""
    shift = -geometry.implement.ty
    return _classical_family(LawName.LINE_SHIFT, dev, geometry, gains, limits, meas, lambda: shift)


def backstepping(
    dev: Deviation,
    geometry: ControlGeometry,
    gains: BacksteppingGains,
    limits: SteeringLimits,
    meas: Measurement,
) -> SteeringCommand:
    """Section IV.B: eqs. Step01 and ControlLawB, gamma from the measured steering angle."""
    law = LawName.BACKSTEPPING
    fault = _input_fault(dev, meas, limits)
    if fault is not None:
        return refuse(law, fault, LawDiagnostics())
    y = dev.lateral
    th = dev.angular
    c = dev.curvature
    implement = geometry.implement
    wheelbase = geometry.wheelbase
    alpha = 1.0 - c * y
    if _h5_violated(dev, geometry):
        return refuse(law, CannotCommand.H5_VIOLATED, LawDiagnostics(alpha=alpha))
    if dev.tool_lateral is not None:
        y_t: float | None = dev.tool_lateral
    else:
        y_t = tool_lateral_local_circle(y, th, c, implement)
    if y_t is None:  # only reachable by rounding at the H5 boundary
        return refuse(law, CannotCommand.H5_VIOLATED, LawDiagnostics(alpha=alpha))
    if not alpha >= limits.min_alpha:
        return refuse(
            law, CannotCommand.ALPHA_SINGULAR, LawDiagnostics(tool_lateral=y_t, alpha=alpha)
        )
    cos_t = math.cos(th)
    # omega_bar / v from eq. DotTheata with the measured steering angle.
    gamma = math.tan(meas.steering_angle) / wheelbase - c * cos_t / alpha
    turn_factor = 1.0 - gamma * implement.ty
    diagnostics = LawDiagnostics(tool_lateral=y_t, alpha=alpha, gamma=gamma)
    if not abs(turn_factor) >= limits.min_turn_factor:
        return refuse(law, CannotCommand.TURN_RADIUS_SINGULAR, diagnostics)
    theta_d = math.atan((-gains.k_y * y_t / alpha) / turn_factor)
    e_theta = th - theta_d
    diagnostics = LawDiagnostics(
        tool_lateral=y_t, theta_desired=theta_d, e_theta=e_theta, alpha=alpha, gamma=gamma
    )
    tan_delta = wheelbase * (-gains.k_theta * e_theta + c) * cos_t / alpha
    return finish(law, math.atan(tan_delta), limits, diagnostics)


def compute_command(
    law: LawName,
    dev: Deviation,
    geometry: ControlGeometry,
    gains: Gains,
    limits: SteeringLimits,
    meas: Measurement,
    *,
    preview: CurvaturePreview | None = None,
    predictive_gains: PredictiveGains | None = None,
) -> SteeringCommand:
    """Dispatch to ``law`` with its share of ``gains``.

    ``predictive`` takes the controller's curvature preview (None: the osculating circle) and
    its own settings (None: the defaults). ``mpc`` keeps a solver workspace, so it is run by
    :class:`implementd.core.controller.Controller`, not here.
    """
    if law == LawName.BACKSTEPPING:
        return backstepping(dev, geometry, gains.backstepping, limits, meas)
    if law == LawName.CLASSICAL:
        return classical(dev, geometry, gains.classical, limits, meas)
    if law == LawName.DESIRED_DEVIATION:
        return desired_deviation(dev, geometry, gains.classical, limits, meas)
    if law == LawName.LINE_SHIFT:
        return line_shift(dev, geometry, gains.classical, limits, meas)
    if law == LawName.PREDICTIVE:
        from implementd.core.predictive import PredictiveGains as _PredictiveGains
        from implementd.core.predictive import predictive

        settings = predictive_gains if predictive_gains is not None else _PredictiveGains()
        return predictive(dev, geometry, settings, limits, meas, preview)
    if law == LawName.MPC:
        raise ConfigError(
            "law", "mpc keeps a solver workspace: it runs through implementd.core.controller"
        )
    known = ", ".join(name.value for name in LawName)
    raise ConfigError("law", f"unknown control law {law!r} (known: {known})")


# --------------------------------------------------------------------------------------------
# Convergence distance of y'' + kd y' + kp y = 0


def _response(kp: float, kd: float, initial: float) -> Callable[[float], float]:
    """Closed-form y(s) with y(0) = initial, y'(0) = 0, written to stay accurate near zeta = 1.

    y = initial e^{-a s} (C(s) + a S(s)), a = kd / 2, where with b^2 = |kp - a^2|:
    under-damped C = cos(b s), S = sin(b s) / b; critical C = 1, S = s; over-damped
    C = cosh(b s), S = sinh(b s) / b, expanded in exponentials so nothing overflows.
    """
    a = 0.5 * kd
    disc = kp - a * a
    scale = max(kp, a * a)
    if abs(disc) <= 1e-12 * scale:

        def critical(s: float) -> float:
            return initial * math.exp(-a * s) * (1.0 + a * s)

        return critical
    b = math.sqrt(abs(disc))
    if disc > 0.0:

        def under(s: float) -> float:
            return initial * math.exp(-a * s) * (math.cos(b * s) + a * math.sin(b * s) / b)

        return under

    def over(s: float) -> float:
        slow = math.exp((b - a) * s)  # e^{-a s} e^{b s}, b < a
        fast = math.exp(-(a + b) * s)
        # e^{-a s} sinh(b s) / b = (slow - fast) / (2 b); for small b s that difference
        # cancels, so use fast * expm1(2 b s) there (expm1 alone would overflow for large s).
        two_bs = 2.0 * b * s
        odd = fast * math.expm1(two_bs) if two_bs < 1.0 else slow - fast
        return initial * (0.5 * (slow + fast) + a * odd / (2.0 * b))

    return over


def _bisect_last(f: Callable[[float], float], lo: float, hi: float) -> float:
    """Root of f in [lo, hi] with f(lo) >= 0 > f(hi); returns the last point with f >= 0."""
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        if f(mid) >= 0.0:
            lo = mid
        else:
            hi = mid
    return lo


def theoretical_settling_distance(
    kp: float, kd: float, *, initial: float = 1.0, band: float = 0.05
) -> float:
    """Last distance (m) at which |y| >= band for y'' + kd y' + kp y = 0, y(0)=initial, y'(0)=0.

    Closed form (see :func:`_response`). Over- and critically damped responses are monotone
    (y' = -initial kp e^{-a s} S(s) keeps one sign), so the single crossing is bracketed by
    doubling and refined by bisection. Under-damped, the extrema sit at s_k = k pi / b with
    |y(s_k)| = |initial| e^{-a s_k} (the exact envelope at the extrema), so the last extremum
    with |y| >= band is k* = floor(ln(|initial| / band) / (a pi / b)), and the last crossing
    is the unique root of |y| = band in [s_k*, s_k*+1], where y is monotone. Returns 0.0 when
    |initial| < band.
    """
    _require_positive("kp", kp)
    _require_positive("kd", kd)
    _require_positive("band", band)
    if not math.isfinite(initial):
        raise ConfigError("initial", f"must be finite, got {initial!r}")
    magnitude = abs(initial)
    if magnitude < band:
        return 0.0
    y = _response(kp, kd, magnitude)
    a = 0.5 * kd
    disc = kp - a * a
    if disc > 1e-12 * max(kp, a * a):
        b = math.sqrt(disc)
        period = math.pi / b  # spacing of successive extrema
        k = math.floor(math.log(magnitude / band) / (a * period))
        # Guard the floor against rounding: the extremum k must still reach the band.
        while k > 0 and magnitude * math.exp(-a * k * period) < band:
            k -= 1
        while magnitude * math.exp(-a * (k + 1) * period) >= band:
            k += 1
        lo = k * period
        hi = (k + 1) * period
        sign = 1.0 if k % 2 == 0 else -1.0
        return _bisect_last(lambda s: sign * y(s) - band, lo, hi)
    hi = 1.0 / a
    while y(hi) >= band:
        hi *= 2.0
    return _bisect_last(lambda s: y(s) - band, 0.0, hi)
