"""The ``mpc`` law: a linear time-varying MPC baseline on the predictive law's model.

Theory of operation
-------------------
Frames, signs, units and the model are those of :mod:`implementd.core.predictive` (eqs. K, S,
M, N, E there): T's lateral error e, its heading error theta_T against the tangent at T's
projection, O's curvature kappa and the requested curvature u, in T's distance sigma. Over a
horizon of N steps of Delta = H / N metres the model is linearised about the steady state of
each previewed curvature, kappa_bar_k = kappa_ss(c_T(sigma_k)) (eq. R2 there), which makes it
time-varying:

    (X1) e_{k+1}     = e_k + Delta (theta_k + mu_bar_k + mu_kappa,k (kappa_k - kappa_bar_k))
    (X2) theta_{k+1} = theta_k + Delta (nu_bar_k + nu_kappa,k (kappa_k - kappa_bar_k) - c_T,k)
    (X3) kappa_{k+1} = E kappa_k + (1 - E) u_k,      E = e^{-Delta / lam}

with mu(kappa) and nu(kappa) = sin(mu - beta_R) / T_eff from eqs. M and N and their
derivatives at kappa_bar_k (sin(chi) ~ chi in X1). The dead time is handled as in the
predictive law: the state is first predicted over d = v_T tau_d with the last request held.
The QP, in the N requests u_k (condensed: e = F x0 + G u + w):

    (Q)  min  sum_k q e_k^2 + r (u_k - u_{k-1})^2 + q_N e_N^2 + q_chi chi_N^2
         s.t. |u_k| <= kappa_max = tan(max_angle) / L        (steering angle)
              |u_k - u_{k-1}| <= rate_max dt / L             (steering rate, dt = Delta / v_T)

with u_{-1} the last request. Solved by OSQP (warm-started from the previous solution, at most
``max_iter`` ADMM iterations: the solve time is bounded by the iteration count, never by a
clock read here). The first request is applied (receding horizon) and converted to delta by
the inverse of eq. K. A solve that does not converge within ``max_iter`` refuses
(SOLVER_FAILED): the supervisor holds, as for any refusal.

The solver workspace is state (factorisation, warm start), so the law is an object
(:class:`MpcLaw`) the controller owns, fed like the other laws. Its per-tick cost is measured in
scripts/bench_core.py; :func:`budget_refusal` says whether a measured p99 fits the tick budget
(``budget_share`` of the period), and the daemon refuses ``mpc`` when it does not.

Refusals: as the predictive law (it shares the model's validity domain), plus SOLVER_FAILED.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from implementd.core.geometry import check_h5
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
    refuse,
)
from implementd.core.predictive import (
    CurvaturePreview,
    PredictiveGains,
    Sliding,
    _curvature_of,
    _inputs_finite,
    _lag_terms,
    _tool_on_preview,
    steady_curvature,
)
from implementd.errors import ConfigError

__all__ = ["BUDGET_SHARE", "MPC_SOLVE_P99_S", "MpcGains", "MpcLaw", "budget_refusal"]

# The share of the control period the MPC solve may take (p99), leaving the rest of the tick
# (projection, supervisor, CAN encode: p99 ~1.5 ms, docs/performance.md) its room.
BUDGET_SHARE = 0.5
# The measured p99 of one warm solve (``mpc (one solve, warm)`` of scripts/bench_core.py
# --parts predictive, this project's 2-core machine, load average ~9; see the README). The
# daemon refuses ``mpc`` when this does not fit the tick budget at its rate.
MPC_SOLVE_P99_S = 0.0299


@dataclass(frozen=True, slots=True)
class MpcGains:
    horizon: float = 12.0  # m of T's travel
    steps: int = 30  # N
    q: float = 1.0  # weight on e^2 (1/m^2)
    r: float = 2.0  # weight on (du)^2 (m^2), per step
    q_terminal: float = 10.0  # on e_N^2 (1/m^2)
    q_slope: float = 100.0  # on the terminal slope chi_N^2 (1/rad^2)
    max_iter: int = 400

    def __post_init__(self) -> None:
        for key, value, low, high in (
            ("mpc.horizon", self.horizon, 1.0, 50.0),
            ("mpc.q", self.q, 1e-6, 1e6),
            ("mpc.r", self.r, 0.0, 1e9),
            ("mpc.q_terminal", self.q_terminal, 0.0, 1e9),
            ("mpc.q_slope", self.q_slope, 0.0, 1e9),
        ):
            if not (math.isfinite(value) and low <= value <= high):
                raise ConfigError(key, f"must be within [{low:g}, {high:g}], got {value!r}")
        if not 2 <= self.steps <= 200:
            raise ConfigError("mpc.steps", f"must be an integer in [2, 200], got {self.steps!r}")
        if not 10 <= self.max_iter <= 100_000:
            raise ConfigError("mpc.max_iter", f"must be in [10, 100000], got {self.max_iter!r}")


def budget_refusal(p99_seconds: float, rate: float, share: float = BUDGET_SHARE) -> str | None:
    """Why ``mpc`` cannot be selected at ``rate`` Hz given its measured solve p99, or None."""
    if not (math.isfinite(rate) and rate > 0.0):
        return f"control rate {rate!r} Hz is not a rate"
    allowed = share / rate
    if not (math.isfinite(p99_seconds) and p99_seconds <= allowed):
        return (
            f"mpc's measured solve time p99 {p99_seconds * 1e3:.2f} ms does not fit the tick "
            f"budget at {rate:g} Hz ({share:.0%} of {1e3 / rate:.1f} ms = {allowed * 1e3:.2f} ms)"
        )
    return None


def _mu_nu(kappa: float, ts: float, ty: float, beta_r: float) -> tuple[float, float, float, float]:
    """mu, nu and their derivatives in kappa (eqs. M and N of the predictive module)."""
    a = math.sin(beta_r) + kappa * ts
    b = math.cos(beta_r) - kappa * ty
    mu = math.atan2(a, b)
    den = a * a + b * b
    mu_k = (ts * b + ty * a) / den
    t_eff = ts * math.cos(beta_r) + ty * math.sin(beta_r)
    if abs(t_eff) > 1e-9:
        nu = math.sin(mu - beta_r) / t_eff
        nu_k = math.cos(mu - beta_r) * mu_k / t_eff
    else:  # T on the rear axle's line through O: nu = kappa / (1 - kappa Ty) (no slip)
        nu = kappa / b if b != 0.0 else math.inf
        nu_k = 1.0 / (b * b) if b != 0.0 else math.inf
    return mu, mu_k, nu, nu_k


class MpcLaw:
    """The MPC law with its OSQP workspace; one instance per controller."""

    def __init__(self, gains: MpcGains | None = None) -> None:
        self._gains = gains if gains is not None else MpcGains()
        self._solver: Any = None
        self._shape: tuple[int, float] | None = None
        self._last_solution: np.ndarray | None = None
        self.last_iterations = 0

    @property
    def gains(self) -> MpcGains:
        return self._gains

    def command(
        self,
        dev: Deviation,
        geometry: ControlGeometry,
        model: PredictiveGains,
        limits: SteeringLimits,
        meas: Measurement,
        preview: CurvaturePreview,
        sliding: Sliding | None = None,
    ) -> SteeringCommand:
        """One receding-horizon step (module docstring); ``model`` gives lag and dead time."""
        slip = sliding if sliding is not None else Sliding()
        if not _inputs_finite(dev, meas, slip, preview):
            return _refuse(CannotCommand.NON_FINITE_INPUT, LawDiagnostics())
        if not meas.speed >= limits.min_speed:
            return _refuse(CannotCommand.SPEED_TOO_LOW, LawDiagnostics())
        implement = geometry.implement
        wheelbase = geometry.wheelbase
        ts, ty = implement.ts, implement.ty
        y, th, c = dev.lateral, dev.angular, dev.curvature
        alpha = 1.0 - c * y
        worst = max(max(preview.curvatures), -min(preview.curvatures), abs(c))
        if not check_h5(implement, worst).ok:
            return _refuse(CannotCommand.H5_VIOLATED, LawDiagnostics(alpha=alpha))
        if not alpha >= limits.min_alpha:
            return _refuse(CannotCommand.ALPHA_SINGULAR, LawDiagnostics(alpha=alpha))
        placed = _tool_on_preview(y, th, implement, preview)
        if placed is None:
            return _refuse(CannotCommand.H5_VIOLATED, LawDiagnostics(alpha=alpha))
        e0, turn_t, foot = placed
        if dev.tool_lateral is not None:
            e0 = dev.tool_lateral
        beta_r, beta_f = slip.beta_r, slip.beta_f
        theta0 = th - turn_t
        kappa0 = _curvature_of(meas.steering_angle, wheelbase, beta_r, beta_f)
        v_t = meas.speed * math.hypot(
            math.cos(beta_r) - kappa0 * ty, math.sin(beta_r) + kappa0 * ts
        )
        lam = v_t * model.lag
        d = v_t * model.dead_time
        pending = preview.last_request
        kappa_p = _curvature_of(
            meas.steering_angle if pending is None else pending, wheelbase, beta_r, beta_f
        )
        # Over the dead time (nonlinear terms at the current point, as X1-X3).
        mu0, mu_k0, _nu0, _ = _mu_nu(kappa0, ts, ty, beta_r)
        first, _ = _lag_terms(d, lam)
        int_kappa = kappa_p * d + (kappa0 - kappa_p) * first
        c_t = preview.at(foot)
        e_d = e0 + (theta0 + mu0) * d + mu_k0 * (int_kappa - kappa0 * d)
        theta_d = theta0 + int_kappa - c_t * d  # nu ~ kappa over this short stretch
        kappa_d = kappa_p + (kappa0 - kappa_p) * (math.exp(-d / lam) if lam > 0.0 else 0.0)

        gains = self._gains
        n = gains.steps
        delta_s = gains.horizon / n
        decay = math.exp(-delta_s / lam) if lam > 0.0 else 0.0
        # Condensed prediction: state x_k = (e, theta, kappa); x_{k+1} = A_k x_k + b u_k + w_k.
        big_f = np.zeros((n + 1, 3))  # e_k = big_f[k] . x0 + big_g[k] . u + big_w[k]
        big_g = np.zeros((n + 1, n))
        big_w = np.zeros(n + 1)
        state_f = np.eye(3)
        state_g = np.zeros((3, n))
        state_w = np.zeros(3)
        big_f[0] = state_f[0]
        last_bar = 0.0
        mu_b = mu_kb = 0.0
        for k in range(n):
            sigma = d + k * delta_s
            c_k = preview.at(foot + sigma)
            kappa_bar = steady_curvature(c_k, implement)
            if kappa_bar is None:
                return _refuse(CannotCommand.H5_VIOLATED, LawDiagnostics(alpha=alpha))
            last_bar = kappa_bar
            mu_b, mu_kb, nu_b, nu_kb = _mu_nu(kappa_bar, ts, ty, beta_r)
            a = np.array(
                [
                    [1.0, delta_s, delta_s * mu_kb],
                    [0.0, 1.0, delta_s * nu_kb],
                    [0.0, 0.0, decay],
                ]
            )
            w = np.array(
                [
                    delta_s * (mu_b - mu_kb * kappa_bar),
                    delta_s * (nu_b - nu_kb * kappa_bar - c_k),
                    0.0,
                ]
            )
            state_f = a @ state_f
            state_g = a @ state_g
            state_g[2, k] += 1.0 - decay
            state_w = a @ state_w + w
            big_f[k + 1] = state_f[0]
            big_g[k + 1] = state_g[0]
            big_w[k + 1] = state_w[0]
        x0 = np.array([e_d, theta_d, kappa_d])
        free = big_f @ x0 + big_w  # e with u = 0
        # Terminal slope of e (chi_N = theta_N + mu(kappa_N), linearised at the last step):
        # penalised so that the plan does not end on a trajectory leaving the line.
        slope_row = np.array([0.0, 1.0, mu_kb])
        slope_g = slope_row @ state_g
        slope_free = float(slope_row @ (state_f @ x0 + state_w)) + mu_b - mu_kb * last_bar
        weights = np.full(n + 1, gains.q * delta_s)
        weights[0] = 0.0
        weights[n] += gains.q_terminal
        # Difference operator D u with u_{-1} = kappa_p.
        diff = np.eye(n) - np.eye(n, k=-1)
        q_slope = gains.q_slope
        hessian = 2.0 * (
            big_g.T @ (weights[:, None] * big_g)
            + gains.r * diff.T @ diff
            + q_slope * np.outer(slope_g, slope_g)
        )
        linear = 2.0 * (big_g.T @ (weights * free) + q_slope * slope_free * slope_g)
        linear[0] += -2.0 * gains.r * kappa_p
        kappa_max = math.tan(limits.max_angle) / wheelbase
        dt = delta_s / v_t
        rate = model.rate_limit * dt / wheelbase
        lower = np.concatenate([np.full(n, -kappa_max), np.full(n, -rate)])
        upper = np.concatenate([np.full(n, kappa_max), np.full(n, rate)])
        lower[n] += kappa_p
        upper[n] += kappa_p
        solution = self._solve(hessian, linear, diff, lower, upper)
        if solution is None:
            return _refuse(CannotCommand.SOLVER_FAILED, LawDiagnostics(tool_lateral=e0))
        kappa_r = float(solution[0])
        unsaturated = math.atan(wheelbase * kappa_r / math.cos(beta_r) + math.tan(beta_r)) - beta_f
        diagnostics = LawDiagnostics(tool_lateral=e0, alpha=alpha)
        return finish(LawName.MPC, unsaturated, limits, diagnostics)

    def _solve(
        self,
        hessian: np.ndarray,
        linear: np.ndarray,
        diff: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
    ) -> np.ndarray | None:
        import osqp
        from scipy import sparse

        n = hessian.shape[0]
        # A fixed sparsity pattern (the full upper triangle, column-major, zeros kept) so that
        # update(Px=...) always lines up with the factorised structure.
        rows, cols = np.triu_indices(n)  # rows[k] <= cols[k]; column-major order below
        order = np.lexsort((rows, cols))
        rows, cols = rows[order], cols[order]
        # + 1e-12 everywhere (a PSD rank-one term, 1e-12 11^T): no entry is ever exactly 0,
        # so OSQP keeps the whole pattern.
        px = hessian[rows, cols] + np.where(rows == cols, 1e-9, 0.0) + 1e-12
        if self._solver is None or self._shape != (n, 0.0):
            indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=n))])
            p_upper = sparse.csc_matrix((px, rows, indptr), shape=(n, n))
            constraints = sparse.csc_matrix(np.vstack([np.eye(n), diff]))
            solver = osqp.OSQP()
            solver.setup(
                P=p_upper,
                q=linear,
                A=constraints,
                l=lower,
                u=upper,
                verbose=False,
                eps_abs=1e-6,
                eps_rel=1e-6,
                max_iter=self._gains.max_iter,
                polish=False,
                warm_starting=True,
            )
            self._solver = solver
            self._shape = (n, 0.0)
        else:
            self._solver.update(Px=px, q=linear, l=lower, u=upper)
            if self._last_solution is not None:
                shifted = np.concatenate([self._last_solution[1:], self._last_solution[-1:]])
                self._solver.warm_start(x=shifted)
        out = self._solver.solve(raise_error=False)
        self.last_iterations = int(out.info.iter)
        status = str(out.info.status)
        if out.x is None or not status.startswith("solved") or not np.all(np.isfinite(out.x)):
            self._last_solution = None
            return None
        solution: np.ndarray = np.asarray(out.x, dtype=float)
        self._last_solution = solution
        return solution


def _refuse(reason: CannotCommand, diagnostics: LawDiagnostics) -> SteeringCommand:
    return refuse(LawName.MPC, reason, diagnostics)
