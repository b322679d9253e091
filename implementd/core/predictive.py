"""The ``predictive`` law: closed-form preview control of the implement point T.

Theory of operation
-------------------
Frames, signs and units as in :mod:`implementd.core.laws` (docs/conventions.md): O the rear-axle
midpoint, T = (Ts, Ty) in the vehicle frame, y > 0 left of the path, c > 0 left turn, delta > 0
left; metres, radians, 1/m. The strategy is that of Ngnepiepaye Wembe et al. (arXiv 2603.28439):
predict the implement's lateral error over a horizon from the path's upcoming curvature and the
steering actuator, and choose the steering that puts the prediction on a desired convergence
profile, in closed form. Their equations were not available to us (abstract and summaries
only); the derivation below is ours. ' is d/dsigma, sigma the distance T travels (T's abscissa
on the path when e is small); kappa = yaw rate / v is O's path curvature.

Rigid-body kinematics of T (extended kinematic model with rear/front sliding beta_R, beta_F;
beta = 0 is the plain model):

    (K)  kappa = cos(beta_R) (tan(delta + beta_F) - tan(beta_R)) / L
    (S)  v_T = v |(cos(beta_R) - kappa Ty, sin(beta_R) + kappa Ts)|         T's speed
    (M)  mu = atan2(sin(beta_R) + kappa Ts, cos(beta_R) - kappa Ty)        T's velocity vs heading
         kappa(mu) = (cos(beta_R) tan(mu) - sin(beta_R)) / (Ts + Ty tan(mu))
    (N)  dpsi/dsigma = kappa v / v_T = sin(mu - beta_R) / T_eff
         T_eff = Ts cos(beta_R) + Ty sin(beta_R)
    (E)  e' = sin(chi),  chi = theta_T + mu,  theta_T' = dpsi/dsigma - c_T

e = y_T, theta_T = psi - psi_p(s_T) the heading error against the tangent at T's projection
s_T, c_T = c(s_T). (N) follows from (M) by eliminating kappa.

Zero dynamics, exact in this model. e = 0 for all sigma needs chi = 0, i.e. theta_T = -mu, and
then (E) and (N) give

    (Z)  mu' = c_T(sigma) - sin(mu - beta_R) / T_eff.

For a rear implement (T_eff < 0) (Z) is unstable forward along the path: its only bounded
solution is the one integrated *backward* from the future, so the vehicle must start turning
before T reaches a curve (for Ts = -2.5 m the reference leads by a few |Ts|); a law that knows
only c at its own position can react only once the error has appeared, which is the peak the
reactive laws show at every curvature change. For a front implement (T_eff > 0) (Z) is stable
forward and the reference is a filter of the curvature behind T. This is the structural limit
of arXiv 2603.28439 made concrete: with a rigid lever arm exact tracking needs preview of at
least a few |Ts| (the truncation error decays as e^{-R/|Ts|} with the preview reach R), an
initial state already on the reference (theta_T = -mu*), and an actuator able to follow
kappa(mu*) (H5 keeps |T_eff c| < 1, the steady state of (Z); saturation and sliding that
changes ahead are not foreseeable). On an arc mu* = beta_R + asin(T_eff c) and kappa(mu*) is
the exact steady steering, so a constant arc is tracked with e = 0 exactly.

The reference: (R) theta_T* = -mu*(0), kappa* = kappa(mu*(0)), and the request
kappa*_r = kappa(mu*(d + lam)) -- the first-order lead that makes the delayed, lagged wheel
meet kappa* (d = v_T tau_d, lam = v_T tau: the actuator's dead time and lag in metres).

Feedback on the errors x~ = (e, theta_T - theta_T*, kappa - kappa*), linearised about a
straight (the model of the prediction; c and beta enter only through the reference):

    (L)  e' = theta~ + Ts kappa~,  theta~' = kappa~,  lam kappa~' = u~(sigma - d) - kappa~

with u~ = kappa_r - kappa*_r. Over the dead time the wheel follows requests already sent: the
law assumes the last one (``CurvaturePreview.last_request``, else the measured angle) and
predicts x~ at sigma = d in closed form (D). From there, with u~ held (a single move) and
E = e^{-sigma / lam}, the exact solutions of (L) are

    (F)  f(sigma) = e~ + theta~ sigma + kappa~ [lam (sigma - lam (1 - E)) + Ts lam (1 - E)]
    (G)  g(sigma) = sigma^2 / 2 - lam (sigma - lam (1 - E)) + Ts (sigma - lam (1 - E))

(free response and unit-step response of e; lam = 0 gives E = 0). For Ts < 0, g < 0 until
sigma ~ 2 |Ts|: the implement first swings away from the line, and the prediction sees it.
The desired profile is r(sigma) = e0 rho(d + sigma), rho(x) = e^{-x/D} (``exponential``) or
(1 + x/D) e^{-x/D} (``critical``, zero initial slope), D the convergence distance. Minimising
sum_j (f_j + g_j u~ - r_j)^2 over M coincidence points sigma_j = j H / M gives

    (LS) u~ = sum_j g_j (r_j - f_j) / sum_j g_j^2,    kappa_r = kappa*_r + u~

and delta = atan(L kappa_r / cos(beta_R) + tan(beta_R)) - beta_F (inverse of K), saturated.
No solver and no iteration: one pass along the preview for (Z) (Heun steps on the preview
grid) and one over the M points.

On a straight with Ts = 0 and an ideal actuator (lam = d = 0): f = e + theta~ sigma and
g = sigma^2/2, so (LS) is kappa_r = -Kp e - Kd theta~ with Kp = sum g_j (1 - rho_j) / sum g_j^2
and Kd = sum g_j sigma_j / sum g_j^2 (:func:`equivalent_pd`): the linearised classical law
(Lenain 2004) with these gains (tests/test_predictive.py checks it).

Stability (:func:`stability`): on a straight the law is linear in (e, theta~, kappa~, last
request), so the sampled closed loop -- the law at the tick rate, the dead time as
ceil(tau_d rate) ticks, the lag and Ts kept -- is one matrix whose spectral radius decides. It is
evaluated over speeds up to ``max_speed``; a mode that grows, or decays slower than
``min_decay`` per metre (the damping margin), is refused with the horizon that would do.

Neglected: sin(chi) ~ chi and the alpha = 1 - c y, (1 - kappa Ty) couplings in (L) (kept in the
reference); the actuator's rate limit (enforced by the plant; 60 deg/s is 80 deg/m at
0.75 m/s, far above what kappa*_r needs on the fields here); speed changes and varying sliding
within the horizon (held). The preview is sampled every ``preview_step`` m; T's projection on
it is found geometrically (integrating the previewed heading from O's projection).

Refusals, typed as in the other laws (never NaN): NON_FINITE_INPUT (also the preview, beta
and the last request), SPEED_TOO_LOW, H5_VIOLATED at O's or any previewed curvature (the law
uses T, and (Z) has no steady state beyond |T_eff c| < 1) or when T's projection is off the
preview, ALPHA_SINGULAR (RelationEcart needs alpha), TURN_RADIUS_SINGULAR (|1 - gamma Ty| as
backstepping, or kappa(mu) undefined), NON_FINITE_RESULT.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

from implementd.core.geometry import ImplementGeometry, check_h5, tool_lateral_local_circle
from implementd.core.laws import (
    CannotCommand,
    ControlGeometry,
    Deviation,
    LawDiagnostics,
    LawName,
    Measurement,
    SteeringCommand,
    SteeringLimits,
    finish,
    input_values,
    refuse,
)
from implementd.core.ranges import require_within
from implementd.errors import ConfigError

__all__ = [
    "CurvaturePreview",
    "PredictiveGains",
    "Profile",
    "Sliding",
    "Stability",
    "equivalent_pd",
    "predictive",
    "preview_window",
    "require_stable",
    "stability",
    "steady_curvature",
]


class Profile(StrEnum):
    EXPONENTIAL = "exponential"  # rho = e^{-x/D}
    CRITICAL = "critical"  # rho = (1 + x/D) e^{-x/D}


@dataclass(frozen=True, slots=True)
class PredictiveGains:
    """Settings of the predictive law (SI units; distances in metres of O's travel)."""

    horizon: float = 8.0  # H: prediction horizon of the coincidence points (m)
    preview: float = 12.0  # how far (Z) is integrated along the path from T (m)
    convergence: float = 2.0  # D: convergence distance of the desired profile (m)
    profile: Profile = Profile.CRITICAL
    points: int = 12  # M coincidence points over the horizon
    preview_step: float = 0.25  # m between preview samples
    lag: float = 0.1  # tau: actuator first-order time constant assumed by the model (s)
    dead_time: float = 0.04  # tau_d: actuator dead time assumed by the model (s)
    rate_limit: float = math.radians(60.0)  # actuator slew limit (rad/s; mpc's constraint)
    max_speed: float = 3.0  # the stability check covers speeds up to this (m/s)
    min_decay: float = 0.02  # damping margin: slowest mode must decay at least this per m

    def __post_init__(self) -> None:
        require_within("predictive.horizon", self.horizon, 0.5, 50.0)
        require_within("predictive.preview", self.preview, 0.0, 100.0)
        require_within("predictive.convergence", self.convergence, 0.2, 50.0)
        if not isinstance(self.points, int) or not 1 <= self.points <= 100:
            raise ConfigError(
                "predictive.points", f"must be an integer in [1, 100], got {self.points!r}"
            )
        require_within("predictive.preview_step", self.preview_step, 0.01, 2.0)
        require_within("predictive.lag", self.lag, 0.0, 5.0)
        require_within("predictive.dead_time", self.dead_time, 0.0, 2.0)
        require_within("predictive.rate_limit", self.rate_limit, 1e-3, 100.0)
        require_within("predictive.max_speed", self.max_speed, 0.1, 20.0)
        require_within("predictive.min_decay", self.min_decay, 0.0, 1.0)
        Profile(self.profile)


@dataclass(frozen=True, slots=True)
class Sliding:
    """Sliding angles of the extended kinematic model (rad); zero is the plain model."""

    beta_r: float = 0.0
    beta_f: float = 0.0


@dataclass(frozen=True, slots=True)
class CurvaturePreview:
    """Path curvature c(s + start + k step), k = 0..n-1, sampled by the controller each tick.

    ``start`` is relative to O's projection s (negative: behind O). ``last_request`` is the
    steering angle the controller requested at the previous tick (rad), if any: the law's guess
    of what the actuator is still executing through its dead time.
    """

    start: float
    step: float
    curvatures: tuple[float, ...]
    last_request: float | None = None

    def at(self, offset: float) -> float:
        """c at ``offset`` m from O's projection, linear between samples, held beyond the ends."""
        values = self.curvatures
        x = (offset - self.start) / self.step
        if x <= 0.0:
            return values[0]
        last = len(values) - 1
        if x >= last:
            return values[last]
        i = int(x)
        frac = x - i
        return values[i] + frac * (values[i + 1] - values[i])


def preview_window(
    gains: PredictiveGains, implement: ImplementGeometry, ahead: float = 0.0
) -> tuple[float, int]:
    """(start, count) of the preview the law needs, relative to O's projection.

    T's projection is within ``reach`` of s + Ts; (Z) looks ``preview`` m ahead of it (rear
    implement) or behind it (front), plus the actuator's lead at ``max_speed``; O's own
    stretch [0, Ts] is included; ``ahead`` asks for at least that much beyond T (the mpc
    horizon). One sample of margin each side.
    """
    lead = gains.max_speed * (gains.lag + gains.dead_time)
    reach = implement.reach
    ts = implement.ts
    behind = gains.preview if ts > 0.0 else 0.0
    ahead = max(ahead, gains.preview if ts <= 0.0 else 0.0)
    start = min(0.0, ts - reach - behind) - gains.preview_step
    stop = max(0.0, ts + reach + ahead) + lead + gains.preview_step
    count = math.ceil((stop - start) / gains.preview_step) + 1
    return start, count


def steady_curvature(curvature: float, implement: ImplementGeometry) -> float | None:
    """O's steady curvature with T on an arc of curvature c (|T - C| = 1/|c|), plain model.

    c / (c Ty + sqrt(1 - c^2 Ts^2)); equals kappa(mu*) of (M) at mu* = asin(Ts c). None beyond
    |c Ts| < 1.
    """
    ct = curvature * implement.ts
    root = 1.0 - ct * ct
    if not root > 0.0:
        return None
    denominator = curvature * implement.ty + math.sqrt(root)
    if not denominator > 0.0:
        return None
    return curvature / denominator


def _tool_on_preview(
    y: float, th: float, implement: ImplementGeometry, preview: CurvaturePreview
) -> tuple[float, float, float] | None:
    """T's lateral error, the path's heading change at T's projection and its abscissa.

    The previewed path is integrated from O's projection (tangent along x, normal along y, the
    heading by the trapezoid rule and the position by the midpoint rule, every preview step);
    T = (Ts cos th - Ty sin th, y + Ts sin th + Ty cos th) in that frame is projected onto it
    (the foot found by two Newton steps on the segment chord). Exact up to the sampling.
    """
    a_t = implement.ts * math.cos(th) - implement.ty * math.sin(th)
    b_t = y + implement.ts * math.sin(th) + implement.ty * math.cos(th)
    step = preview.step
    n = max(1, math.ceil(abs(a_t) / step) + 2)
    h = math.copysign(step, a_t) if a_t != 0.0 else step
    x, yy, psi = 0.0, 0.0, 0.0
    c_prev = preview.at(0.0)
    r = 0.0
    best: tuple[float, float, float] | None = None
    passed = False
    for _ in range(n + 1):
        c_next = preview.at(r + h)
        psi_next = psi + 0.5 * (c_prev + c_next) * h
        mid = 0.5 * (psi + psi_next)
        x_next = x + h * math.cos(mid)
        y_next = yy + h * math.sin(mid)
        # Foot of T on the chord [(x, yy), (x_next, y_next)].
        dx, dy = x_next - x, y_next - yy
        chord2 = dx * dx + dy * dy
        t = ((a_t - x) * dx + (b_t - yy) * dy) / chord2 if chord2 > 0.0 else 0.0
        if t < 0.0 and passed:  # outside a polyline corner: the foot is the vertex
            t = 0.0
        passed = t > 1.0
        if 0.0 <= t <= 1.0:
            heading = psi + t * (psi_next - psi)
            px, py = x + t * dx, yy + t * dy
            lateral = -(a_t - px) * math.sin(heading) + (b_t - py) * math.cos(heading)
            # The arc between the samples lies c h^2 t (1 - t) / 2 to the right of its chord.
            lateral += 0.5 * (psi_next - psi) / h * h * h * t * (1.0 - t)
            best = (lateral, heading, r + t * h)
            break
        x, yy, psi, c_prev = x_next, y_next, psi_next, c_next
        r += h
    return best


def _kappa_of_mu(mu: float, implement: ImplementGeometry, beta_r: float) -> float | None:
    """(M): O's curvature (yaw rate / v) that makes T's velocity point mu off the heading."""
    tan_mu = math.tan(mu)
    denominator = implement.ts + implement.ty * tan_mu
    if not abs(denominator) > 1e-6 or not abs(mu) < 0.5 * math.pi - 1e-3:
        return None
    return (math.cos(beta_r) * tan_mu - math.sin(beta_r)) / denominator


def _reference_mu(
    curv: Callable[[float], float],
    preview: CurvaturePreview | None,
    foot: float,
    implement: ImplementGeometry,
    beta_r: float,
    gains: PredictiveGains,
    at: tuple[float, ...],
) -> list[float] | None:
    """(Z) solved on the preview: mu* at T's abscissa ``foot`` + each of ``at`` (>= 0, small).

    mu' = c_T - sin(mu - beta_R) / T_eff, T_eff = Ts cos(beta_R) + Ty sin(beta_R). Rear
    (T_eff < 0): unstable forward, so integrated backward from the steady state of the curvature
    ``preview`` m ahead; front (T_eff > 0): forward from the steady state ``preview`` m behind.
    Heun steps on the preview's own grid (sub-stepped to at most |T_eff| / 2). |T_eff| < 1 cm,
    or no preview (c constant), is the steady state mu = beta_R + asin(T_eff c). None where
    |T_eff c| >= 1 (H5).
    """
    t_eff = implement.ts * math.cos(beta_r) + implement.ty * math.sin(beta_r)

    def steady(cv: float) -> float | None:
        q = t_eff * cv
        return beta_r + math.asin(q) if abs(q) < 1.0 else None

    if abs(t_eff) < 0.01 or preview is None:
        out = []
        for sigma in at:
            mu = steady(curv(foot + sigma))
            if mu is None:
                return None
            out.append(mu)
        return out
    values = preview.curvatures
    last = len(values) - 1
    step = preview.step
    sub = max(1, math.ceil(step / (0.5 * abs(t_eff))))
    h = step / sub
    inv_t = 1.0 / t_eff
    sin = math.sin
    top = max(at)
    x_foot = (foot - preview.start) / step  # grid coordinate of T's projection
    if t_eff < 0.0:
        j_hi = min(last, math.ceil(x_foot + (gains.preview + top) / step))
        j_lo = max(0, math.floor(x_foot))
        mu_start = steady(values[j_hi])
        if mu_start is None:
            return None
        mu = mu_start
        keep_above = x_foot + top / step + 1.0
        grid: dict[int, float] = {}
        if j_hi <= keep_above:
            grid[j_hi] = mu
        for j in range(j_hi, j_lo, -1):
            c_hi, c_lo = values[j], values[j - 1]
            for i in range(sub):
                # from fraction (sub - i) / sub to (sub - i - 1) / sub of [j - 1, j]
                c1 = c_lo + (c_hi - c_lo) * (sub - i) / sub
                c2 = c_lo + (c_hi - c_lo) * (sub - i - 1) / sub
                k1 = c1 - sin(mu - beta_r) * inv_t
                k2 = c2 - sin(mu - h * k1 - beta_r) * inv_t
                mu -= 0.5 * h * (k1 + k2)
            if j - 1 <= keep_above:
                grid[j - 1] = mu
        out = []
        for sigma in at:
            x = min(max(x_foot + sigma / step, j_lo), j_hi)
            i0 = min(int(x), j_hi - 1) if j_hi > j_lo else j_lo
            if i0 not in grid or i0 + 1 not in grid:
                out.append(grid.get(i0, mu))
                continue
            frac = x - i0
            out.append(grid[i0] + frac * (grid[i0 + 1] - grid[i0]))
        return out
    j_lo = max(0, math.floor(x_foot - gains.preview / step))
    j_hi = min(last, math.ceil(x_foot))
    mu_start = steady(values[j_lo])
    if mu_start is None:
        return None
    mu = mu_start
    mu_prev = mu
    for j in range(j_lo, j_hi):
        c_lo, c_hi = values[j], values[j + 1]
        mu_prev = mu
        for i in range(sub):
            c1 = c_lo + (c_hi - c_lo) * i / sub
            c2 = c_lo + (c_hi - c_lo) * (i + 1) / sub
            k1 = c1 - sin(mu - beta_r) * inv_t
            k2 = c2 - sin(mu + h * k1 - beta_r) * inv_t
            mu += 0.5 * h * (k1 + k2)
    # mu at T: between grid j_hi - 1 (mu_prev) and j_hi (mu); ahead by the slope there.
    frac = x_foot - (j_hi - 1) if j_hi > j_lo else 1.0
    mu_foot = mu_prev + min(max(frac, 0.0), 1.0) * (mu - mu_prev)
    rate = curv(foot) - sin(mu_foot - beta_r) * inv_t
    return [mu_foot + rate * sigma for sigma in at]


def _profile(profile: Profile, x: float, distance: float) -> float:
    q = x / distance
    if profile is Profile.EXPONENTIAL:
        return math.exp(-q)
    return (1.0 + q) * math.exp(-q)


def _lag_terms(sigma: float, lam: float) -> tuple[float, float]:
    """(int_0^sigma (1 - E), sigma-integral of that): lam (1 - E) and lam (sigma - lam (1 - E))."""
    if lam <= 0.0:
        return 0.0, 0.0
    one_minus = -math.expm1(-sigma / lam)
    first = lam * one_minus
    return first, lam * (sigma - first)


def _coefficients(
    gains: PredictiveGains, ts: float, speed: float
) -> tuple[float, float, float, float, float]:
    """LS coefficients: u~ = -(a_e e~ + a_p phi~ + a_k kappa~) + a_0 e0, and d (m).

    With r_j = e0 rho_j, (LS) is linear: u~ = sum g (e0 rho - f) / sum g^2 where f is linear in
    (e~, phi~, kappa~). Returns (a_0, a_e, a_p, a_k, d).
    """
    lam = speed * gains.lag
    d = speed * gains.dead_time
    m = gains.points
    sum_gg = 0.0
    sum_g_rho = 0.0
    sum_g_sigma = 0.0
    sum_g_kappa = 0.0
    sum_g = 0.0
    for j in range(1, m + 1):
        sigma = gains.horizon * j / m
        first, second = _lag_terms(sigma, lam)
        g = 0.5 * sigma * sigma - second + ts * (sigma - first)
        kappa_free = second + ts * first
        rho = _profile(gains.profile, d + sigma, gains.convergence)
        sum_gg += g * g
        sum_g += g
        sum_g_rho += g * rho
        sum_g_sigma += g * sigma
        sum_g_kappa += g * kappa_free
    if not sum_gg > 0.0:
        return 0.0, 0.0, 0.0, 0.0, d
    return (
        sum_g_rho / sum_gg,
        sum_g / sum_gg,
        sum_g_sigma / sum_gg,
        sum_g_kappa / sum_gg,
        d,
    )


def equivalent_pd(gains: PredictiveGains, speed: float = 1.0) -> tuple[float, float]:
    """(Kp, Kd) of the law on a straight with Ts = 0 and an ideal actuator (module docstring).

    Only meaningful with lag = dead_time = 0; then kappa_r = -Kp e - Kd phi.
    """
    a0, a_e, a_p, _a_k, _d = _coefficients(gains, 0.0, speed)
    return a_e - a0, a_p


def _refuse(reason: CannotCommand, diagnostics: LawDiagnostics) -> SteeringCommand:
    return refuse(LawName.PREDICTIVE, reason, diagnostics)


def _curvature_of(delta: float, wheelbase: float, beta_r: float, beta_f: float) -> float:
    """(K)."""
    return math.cos(beta_r) * (math.tan(delta + beta_f) - math.tan(beta_r)) / wheelbase


def _inputs_finite(
    dev: Deviation, meas: Measurement, slip: Sliding, preview: CurvaturePreview | None
) -> bool:
    """Every input finite, used or not (laws.py's rule: a non-finite value anywhere means the
    estimator upstream is broken); shared by predictive and mpc."""
    values = input_values(dev, meas)
    values.extend((slip.beta_r, slip.beta_f))
    if preview is not None:
        values.extend((preview.start, preview.step))
        values.extend(preview.curvatures)
        if preview.last_request is not None:
            values.append(preview.last_request)
    return math.isfinite(sum(values)) or all(math.isfinite(v) for v in values)


def predictive(
    dev: Deviation,
    geometry: ControlGeometry,
    gains: PredictiveGains,
    limits: SteeringLimits,
    meas: Measurement,
    preview: CurvaturePreview | None = None,
    sliding: Sliding | None = None,
) -> SteeringCommand:
    """The closed-form predictive law (module docstring, eqs. P1-P3, Z, R1-R3, F, G, LS).

    Without a preview the path is taken as the osculating circle at O (a preview of constant c):
    the law is then reactive in curvature, as the other laws.
    """
    slip = sliding if sliding is not None else Sliding()
    if not _inputs_finite(dev, meas, slip, preview):
        return _refuse(CannotCommand.NON_FINITE_INPUT, LawDiagnostics())
    if preview is not None and (not preview.curvatures or not preview.step > 0.0):
        return _refuse(CannotCommand.NON_FINITE_INPUT, LawDiagnostics())
    if not meas.speed >= limits.min_speed:
        return _refuse(CannotCommand.SPEED_TOO_LOW, LawDiagnostics())
    implement = geometry.implement
    wheelbase = geometry.wheelbase
    y, th, c = dev.lateral, dev.angular, dev.curvature
    alpha = 1.0 - c * y
    beta_r, beta_f = slip.beta_r, slip.beta_f
    if preview is None:
        # The osculating circle: the same computation on a preview of constant curvature.
        start, count = preview_window(gains, implement)
        preview = CurvaturePreview(start, gains.preview_step, (c,) * count)
    curv = preview.at
    if not check_h5(implement, abs(c)).ok:
        return _refuse(CannotCommand.H5_VIOLATED, LawDiagnostics(alpha=alpha))
    worst = max(max(preview.curvatures), -min(preview.curvatures))
    if not check_h5(implement, worst).ok:
        return _refuse(CannotCommand.H5_VIOLATED, LawDiagnostics(alpha=alpha))
    if dev.tool_lateral is not None:
        e0: float | None = dev.tool_lateral
    else:
        e0 = tool_lateral_local_circle(y, th, c, implement)
    if e0 is None:
        return _refuse(CannotCommand.H5_VIOLATED, LawDiagnostics(alpha=alpha))
    if not alpha >= limits.min_alpha:
        return _refuse(CannotCommand.ALPHA_SINGULAR, LawDiagnostics(tool_lateral=e0, alpha=alpha))
    kappa0 = _curvature_of(meas.steering_angle, wheelbase, beta_r, beta_f)
    gamma = math.tan(meas.steering_angle) / wheelbase - c * math.cos(th) / alpha
    if not abs(1.0 - gamma * implement.ty) >= limits.min_turn_factor:
        return _refuse(
            CannotCommand.TURN_RADIUS_SINGULAR,
            LawDiagnostics(tool_lateral=e0, alpha=alpha, gamma=gamma),
        )

    # Distances below are T's (its speed v_T, rigid body: (S)).
    v_t = meas.speed * math.hypot(
        math.cos(beta_r) - kappa0 * implement.ty, math.sin(beta_r) + kappa0 * implement.ts
    )
    lam = v_t * gains.lag
    d = v_t * gains.dead_time
    if not math.isfinite(d + lam):  # a huge (finite) speed overflows the look-ahead distances
        return _refuse(
            CannotCommand.NON_FINITE_RESULT, LawDiagnostics(tool_lateral=e0, alpha=alpha)
        )
    ts = implement.ts
    placed = _tool_on_preview(y, th, implement, preview)
    if placed is None:
        return _refuse(CannotCommand.H5_VIOLATED, LawDiagnostics(tool_lateral=e0, alpha=alpha))
    lateral_t, turn_t, foot = placed
    if dev.tool_lateral is None:
        e0 = lateral_t
    theta_t = th - turn_t  # heading error against the tangent at T's projection

    # (Z): mu* at sigma = 0, d, d + lam along T's abscissa.
    at = (0.0, d, d + lam)
    mus = _reference_mu(curv, preview, foot, implement, beta_r, gains, at)
    if mus is None:
        return _refuse(CannotCommand.H5_VIOLATED, LawDiagnostics(tool_lateral=e0, alpha=alpha))
    t_eff = ts * math.cos(beta_r) + implement.ty * math.sin(beta_r)
    if abs(t_eff) < 0.01:
        # Quasi-steady (T near the rear axle's line): eq. R2's kappa directly, since kappa(mu)
        # degenerates as T_eff -> 0.
        kappas = [steady_curvature(curv(foot + sigma), implement) for sigma in at]
    else:
        kappas = [_kappa_of_mu(mu, implement, beta_r) for mu in mus]
    if any(k is None for k in kappas):
        return _refuse(
            CannotCommand.TURN_RADIUS_SINGULAR,
            LawDiagnostics(tool_lateral=e0, alpha=alpha, gamma=gamma),
        )
    kappa_now, _, kappa_lead = (k if k is not None else 0.0 for k in kappas)
    # Errors against the reference (theta_T* = -mu*), then over the dead time with the
    # pending request held (F with u = the pending error input).
    e_err = e0
    th_err = theta_t + mus[0]
    k_err = kappa0 - kappa_now
    pending = preview.last_request
    kappa_p = _curvature_of(
        meas.steering_angle if pending is None else pending, wheelbase, beta_r, beta_f
    )
    u_p = kappa_p - kappa_now
    first, second = _lag_terms(d, lam)
    e_d = (
        e_err
        + th_err * d
        + 0.5 * u_p * d * d
        + (k_err - u_p) * second
        + ts * (u_p * d + (k_err - u_p) * first)
    )
    th_d = th_err + u_p * d + (k_err - u_p) * first
    k_d = u_p + (k_err - u_p) * (math.exp(-d / lam) if lam > 0.0 else 0.0)
    a0, a_e, a_p, a_k, _ = _coefficients(gains, ts, v_t)
    u_err = a0 * e0 - a_e * e_d - a_p * th_d - a_k * k_d  # (LS)
    kappa_r = kappa_lead + u_err
    unsaturated = math.atan(wheelbase * kappa_r / math.cos(beta_r) + math.tan(beta_r)) - beta_f
    diagnostics = LawDiagnostics(
        tool_lateral=e0,
        theta_desired=-mus[0],
        e_theta=th_err,
        alpha=alpha,
        gamma=gamma,
    )
    if not math.isfinite(kappa_r):  # atan() would fold an infinite kappa_r into +-pi/2
        return _refuse(CannotCommand.NON_FINITE_RESULT, diagnostics)
    return finish(LawName.PREDICTIVE, unsaturated, limits, diagnostics)


# --------------------------------------------------------------------------------------------
# Stability of the sampled closed loop on a straight


@dataclass(frozen=True, slots=True)
class Stability:
    ok: bool
    worst_speed: float  # m/s where the slowest mode is
    decay: float  # slowest per-metre decay rate found (1/m; <= 0 is unstable)
    message: str


def _loop_decay(gains: PredictiveGains, ts: float, speed: float, rate: float) -> float:
    """Per-metre decay rate of the slowest mode of the sampled loop (negative: growing)."""
    import numpy as np
    from scipy.linalg import expm

    dt = 1.0 / rate
    ds = speed * dt
    lam = speed * gains.lag
    n_delay = math.ceil(gains.dead_time * rate - 1e-9)
    # Continuous model in distance, x = (e, phi, kappa), input kappa_r.
    if lam > 0.0:
        a = np.array([[0.0, 1.0, ts], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / lam]])
        b = np.array([0.0, 0.0, 1.0 / lam])
    else:  # ideal actuator: kappa follows the request at once -> 2 states + kappa = input
        a = np.array([[0.0, 1.0, ts], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / max(ds, 1e-6) * 50.0]])
        b = np.array([0.0, 0.0, 50.0 / max(ds, 1e-6)])
    block = np.zeros((4, 4))
    block[:3, :3] = a
    block[:3, 3] = b
    phi_full = expm(block * ds)
    ad, bd = phi_full[:3, :3], phi_full[:3, 3]
    a0, a_e, a_p, a_k, d = _coefficients(gains, ts, speed)
    # The law's own dead-time prediction with the pending request u_prev held over d.
    first, second = _lag_terms(d, lam)
    ek = math.exp(-d / lam) if lam > 0.0 else 0.0
    # x(d) = P x + q u_prev for the model (c = 0).
    p = np.array(
        [
            [1.0, d, second + ts * first],
            [0.0, 1.0, first],
            [0.0, 0.0, ek],
        ]
    )
    q = np.array([0.5 * d * d - second + ts * (d - first), d - first, 1.0 - ek])
    # u = a0 e - K x(d), reference zero on a straight (phi* = 0, kappa* = 0).
    k = np.array([a_e, a_p, a_k])
    kx = a0 * np.array([1.0, 0.0, 0.0]) - k @ p
    ku = -(k @ q)
    # State z = (x, u_{k-1}, ..., u_{k-n}), n = max(1, n_delay); the plant sees u_{k-n_delay}.
    n = max(1, n_delay)
    size = 3 + n
    m = np.zeros((size, size))
    # u_k = kx x_k + ku u_{k-1}
    u_row = np.zeros(size)
    u_row[:3] = kx
    u_row[3] = ku
    m[:3, :3] = ad
    if n_delay == 0:
        m[:3, :] += np.outer(bd, u_row)
    else:
        m[:3, 3 + n_delay - 1] += bd
    m[3, :] = u_row
    for i in range(1, n):
        m[3 + i, 3 + i - 1] = 1.0
    radius = float(np.max(np.abs(np.linalg.eigvals(m))))
    if radius <= 0.0:
        return math.inf
    return -math.log(radius) / ds


def _speeds(gains: PredictiveGains) -> list[float]:
    grid = (0.1, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0)
    return [s for s in grid if s < gains.max_speed] + [gains.max_speed]


def _worst(gains: PredictiveGains, ts: float, rate: float) -> tuple[float, float]:
    """(slowest decay per metre, its speed) over the speed grid."""
    worst, worst_speed = math.inf, gains.max_speed
    for speed in _speeds(gains):
        decay = _loop_decay(gains, ts, speed, rate)
        if decay < worst:
            worst, worst_speed = decay, speed
    return worst, worst_speed


def _acceptable(decay: float, gains: PredictiveGains) -> bool:
    return decay > 0.0 and decay >= gains.min_decay


def stability(gains: PredictiveGains, implement: ImplementGeometry, rate: float) -> Stability:
    """Check the sampled closed loop over speeds up to ``gains.max_speed`` (module docstring)."""
    if not (math.isfinite(rate) and rate > 0.0):
        raise ConfigError("control.rate", f"must be finite and > 0, got {rate!r}")
    worst, worst_speed = _worst(gains, implement.ts, rate)
    if _acceptable(worst, gains):
        message = (
            f"predictive stable for Ts {implement.ts:+.2f} m up to {gains.max_speed:g} m/s "
            f"(slowest mode decays {worst:.3f} /m at {worst_speed:g} m/s)"
        )
        return Stability(ok=True, worst_speed=worst_speed, decay=worst, message=message)
    state = (
        "unstable" if worst <= 0.0 else f"damping margin {worst:.3f} /m < {gains.min_decay:g} /m"
    )
    need = _horizon_needed(gains, implement, rate)
    hint = (
        f"predictive needs horizon >= {need:g} m with convergence {gains.convergence:g} m"
        if need is not None
        else "no horizon up to 50 m is acceptable with this convergence distance"
    )
    message = (
        f"horizon {gains.horizon:g} m, convergence {gains.convergence:g} m with Ts "
        f"{implement.ts:+.2f} m: {state} at {worst_speed:g} m/s; {hint}"
    )
    return Stability(ok=False, worst_speed=worst_speed, decay=worst, message=message)


def _horizon_needed(
    gains: PredictiveGains, implement: ImplementGeometry, rate: float
) -> float | None:
    """The shortest horizon above the refused one (0.5 m steps) that the same verdict accepts."""
    from dataclasses import replace

    start = math.floor(gains.horizon * 2.0) + 1
    for k in range(start, 101):
        candidate = replace(gains, horizon=0.5 * k)
        if _acceptable(_worst(candidate, implement.ts, rate)[0], candidate):
            return 0.5 * k
    return None


def require_stable(gains: PredictiveGains, implement: ImplementGeometry, rate: float) -> None:
    """Raise :class:`ConfigError` naming the reason and the limit when the loop is not stable."""
    result = stability(gains, implement, rate)
    if not result.ok:
        raise ConfigError("predictive", result.message)
