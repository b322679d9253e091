"""The limit: the best steering a scenario allows, computed offline with the whole path known.

Theory of operation
-------------------
Not a law (the daemon refuses it): an offline reference that says how close any law could get.
Given a scenario and an implement, noise-free, it finds the steering-request sequence
r_0 .. r_{N-1}, one every ``dt`` seconds, that minimises

    (J)  J(r) = sum_k y_T(t_k)^2 v dt  +  smooth sum_k (r_k - r_{k-1})^2

i.e. the integral of the implement's squared lateral error over the distance driven (plus a
tiny smoothness term that only removes the freedom left where the error is already zero),
subject to the simulator's own actuator: the request reaches the wheel after the dead time
tau_d (``dt`` is chosen so that tau_d = n_d dt), the wheel follows it with the first-order lag
tau, |r| <= max angle (hence |delta| too) and the wheel's slew |delta'| <= rate_max. With
E = e^{-dt / tau} the wheel angle at the knots is exactly

    (A)  delta_{k+1} = E delta_k + (1 - E) r_{k - n_d}

as long as the rate clamp is inactive, which the constraint
|delta_{k+1} - delta_k| <= rate_max tau (1 - E) guarantees (the slew is largest at the start
of each interval). Units SI, signs per docs/conventions.md.

Solver: Gauss-Newton SQP. The *true* plant (:class:`~implementd.sim.vehicle.SimulatedVehicle`,
the 5 ms physics step the laws are judged with) is simulated with the current requests; the
kinematics are linearised about that trajectory (midpoint rule per knot for the sensitivities,
X = (x, y, psi) of O), y_T about the foot of T on the path (first-order exact: the distance's
derivative along the path vanishes at the foot); the resulting sparse QP in (X, delta, r) with
(A), the bounds and a trust-region penalty is solved by OSQP; the step is accepted when the true
plant's J decreases (halved otherwise). Stopped after ``iterations`` or when J stops improving
by 1 %. The reported figures come from the true plant driven by the final requests, sampled at
every control tick exactly as :func:`implementd.sim.offline.simulate` samples the laws.

Checked (tests/test_optimal.py) against a case with a known answer: on a constant arc, started
on the steady state of (R2) in :mod:`implementd.core.predictive`, the optimum is the constant
steady angle with y_T = 0; and on a field it is never worse than a law driving the same plant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from implementd.core.path import PathTracker
from implementd.errors import ScenarioError
from implementd.formats.telemetry import TelemetryRow
from implementd.sim.offline import (
    TRUTH_CAPTURE,
    RunResult,
    TruthTrackers,
    start_state,
    true_tool_error,
    truth_row,
)
from implementd.sim.scenario import Run, Scenario
from implementd.sim.vehicle import SensorModel, SimulatedVehicle, VehicleState

__all__ = ["OptimalResult", "optimal_run"]


@dataclass(frozen=True, slots=True)
class OptimalResult:
    """The limit's requests and its run (rows as a law's run: truth, noise-free)."""

    result: RunResult
    requests: tuple[float, ...]
    dt: float
    cost: float  # J of the final requests (m^3 plus the smoothness term)
    costs: tuple[float, ...]  # J after each accepted iteration (first: the initial guess)
    iterations: int


def _quiet(sensors: SensorModel) -> SensorModel:
    return replace(
        sensors, position_noise=0.0, heading_noise=0.0, encoder_noise=0.0, speed_noise=0.0
    )


@dataclass(slots=True)
class _Trajectory:
    poses: np.ndarray  # (N + 1, 3) x, y, psi of O at the knots
    wheel: np.ndarray  # (N + 1,) wheel angle at the knots
    tool_error: np.ndarray  # (N + 1,) y_T at the knots (nan off the path)
    foot: np.ndarray  # (N + 1, 2) T's foot on the path
    normal: np.ndarray  # (N + 1, 2) the path's left normal at the foot
    rows: list[TelemetryRow]
    completed: bool


def _simulate(
    scenario: Scenario,
    run: Run,
    requests: np.ndarray,
    dt: float,
    initial: VehicleState | None,
    record_every: int,
) -> _Trajectory:
    """Drive the true plant with ``requests`` (one per knot), truth at the knots and ticks."""
    path = scenario.path
    state = start_state(scenario, run) if initial is None else initial
    vehicle = SimulatedVehicle(
        model=scenario.vehicle,
        sensors=_quiet(scenario.sensors),
        state=VehicleState(pose=state.pose, steering_angle=state.steering_angle, speed=state.speed),
    )
    truth = TruthTrackers(scenario, run)
    n = len(requests)
    poses = np.full((n + 1, 3), np.nan)
    wheel = np.full(n + 1, np.nan)
    tool_error = np.full(n + 1, np.nan)
    foot = np.zeros((n + 1, 2))
    normal = np.zeros((n + 1, 2))
    rows: list[TelemetryRow] = []
    tick = dt / record_every
    completed = False
    for k in range(n + 1):
        for sub in range(record_every):
            t = k * dt + sub * tick
            pose = vehicle.state.pose
            match_o, _tool, match_t = truth.project(pose)
            if match_o is None:
                raise ScenarioError("optimal", "the optimiser drove the vehicle off the path")
            tool_err = true_tool_error(match_t)
            if sub == 0:
                poses[k] = (pose.x, pose.y, pose.yaw)
                wheel[k] = vehicle.state.steering_angle
                if match_t is not None:
                    fx, fy = path.point_at(min(max(match_t.s, 0.0), path.length))
                    heading = path.heading_at(min(max(match_t.s, 0.0), path.length))
                    foot[k] = (fx, fy)
                    normal[k] = (-math.sin(heading), math.cos(heading))
                    if tool_err is not None:
                        tool_error[k] = tool_err
            rows.append(
                truth_row(
                    t,
                    match_o,
                    pose,
                    scenario.segment_at(match_o.s),
                    tool_err,
                    (float(requests[min(k, n - 1)]), vehicle.state.steering_angle, scenario.speed),
                )
            )
            if not completed and truth.at_end(match_o, match_t):
                completed = True
            if k == n:
                break
            if sub == 0:
                vehicle.command(float(requests[k]), t)
            vehicle.step(tick, scenario.speed)
        if k == n:
            break
    return _Trajectory(poses, wheel, tool_error, foot, normal, rows, completed)


def _cost(traj: _Trajectory, requests: np.ndarray, step: float, smooth: float) -> float:
    errors = np.nan_to_num(traj.tool_error, nan=0.0)  # T beyond the path's ends: not counted
    return float(np.sum(errors * errors) * step + smooth * np.sum(np.diff(requests) ** 2))


def _qp_step(
    traj: _Trajectory,
    requests: np.ndarray,
    scenario: Scenario,
    run: Run,
    dt: float,
    n_delay: int,
    smooth: float,
    trust: float,
) -> np.ndarray | None:
    import osqp
    from scipy import sparse

    model = scenario.vehicle
    v = scenario.speed
    wheelbase = model.wheelbase
    ts, ty = run.implement.ts, run.implement.ty
    n = len(requests)
    tau = model.steering_time_constant
    if tau > 1e-9:
        decay = math.exp(-dt / tau)
        slew = model.max_steering_rate * tau * (1.0 - decay)
    else:
        decay = 0.0
        slew = model.max_steering_rate * dt
    # Variable layout: X_k (3 each, k = 1..n), delta_k (k = 1..n), r_k (k = 0..n-1).
    nx = 3 * n
    i_delta = nx
    i_r = nx + n
    nvar = nx + 2 * n

    def xi(k: int, j: int) -> int:  # X_k component j, k >= 1
        return 3 * (k - 1) + j

    def di(k: int) -> int:  # delta_k, k >= 1
        return i_delta + k - 1

    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []
    lower: list[float] = []
    upper: list[float] = []
    con = 0

    def add(row: int, col: int, value: float) -> None:
        rows.append(row)
        cols.append(col)
        vals.append(value)

    poses = traj.poses
    wheel = traj.wheel
    delta0 = float(wheel[0])
    # Kinematics, linearised (midpoint rule): X_{k+1} = F(X_k, delta_k, delta_{k+1}).
    for k in range(n):
        x, y, psi = poses[k]
        dm = 0.5 * (wheel[k] + wheel[k + 1])
        sec2 = 1.0 + math.tan(dm) ** 2
        dpsi = v * dt * math.tan(dm) / wheelbase
        d_dpsi = v * dt * sec2 / wheelbase * 0.5  # d dpsi / d delta_k (and delta_{k+1})
        mid = psi + 0.5 * dpsi
        f = np.array([x + v * dt * math.cos(mid), y + v * dt * math.sin(mid), psi + dpsi])
        # Jacobians.
        a = np.array(
            [
                [1.0, 0.0, -v * dt * math.sin(mid)],
                [0.0, 1.0, v * dt * math.cos(mid)],
                [0.0, 0.0, 1.0],
            ]
        )
        b = np.array(
            [
                -v * dt * math.sin(mid) * 0.5 * d_dpsi,
                v * dt * math.cos(mid) * 0.5 * d_dpsi,
                d_dpsi,
            ]
        )
        # The true next state is poses[k+1]; F's own error is carried as a constant offset.
        offset = poses[k + 1] - f
        # X_{k+1} - A X_k - b delta_k - b delta_{k+1} = F0 - A X0 - b d_k0 - b d_k1 + offset
        x0 = poses[k]
        rhs = f - a @ x0 - b * wheel[k] - b * wheel[k + 1] + offset
        for j in range(3):
            add(con + j, xi(k + 1, j), 1.0)
            if k >= 1:
                for m in range(3):
                    if a[j, m] != 0.0:
                        add(con + j, xi(k, m), -a[j, m])
            else:
                rhs[j] += float(a[j] @ x0)
            if k >= 1:
                add(con + j, di(k), -b[j])
            else:
                rhs[j] += b[j] * delta0
            add(con + j, di(k + 1), -b[j])
            lower.append(float(rhs[j]))
            upper.append(float(rhs[j]))
        con += 3
    # Actuator (A): delta_{k+1} = E delta_k + (1 - E) r_{k - n_delay} (pending before: delta0).
    for k in range(n):
        add(con, di(k + 1), 1.0)
        rhs = 0.0
        if k >= 1:
            add(con, di(k), -decay)
        else:
            rhs += decay * delta0
        if k - n_delay >= 0:
            add(con, i_r + k - n_delay, -(1.0 - decay))
        else:
            rhs += (1.0 - decay) * delta0
        lower.append(rhs)
        upper.append(rhs)
        con += 1
    # Slew: |delta_{k+1} - delta_k| <= slew.
    for k in range(n):
        add(con, di(k + 1), 1.0)
        if k >= 1:
            add(con, di(k), -1.0)
            lower.append(-slew)
            upper.append(slew)
        else:
            lower.append(delta0 - slew)
            upper.append(delta0 + slew)
        con += 1
    # Request saturation.
    for k in range(n):
        add(con, i_r + k, 1.0)
        lower.append(-model.max_steering_angle)
        upper.append(model.max_steering_angle)
        con += 1
    constraints = sparse.csc_matrix((vals, (rows, cols)), shape=(con, nvar))

    # Objective: sum (y_T lin)^2 v dt + smooth sum (dr)^2 + trust sum (r - r_nom)^2.
    p_rows: list[int] = []
    p_cols: list[int] = []
    p_vals: list[float] = []
    q = np.zeros(nvar)
    weight = v * dt
    for k in range(1, n + 1):
        x, y, psi = poses[k]
        err = traj.tool_error[k]
        if not math.isfinite(err):
            continue
        nrm = traj.normal[k]
        # y_T = n . (T(X) - foot); dT/dX.
        gx = nrm[0]
        gy = nrm[1]
        gpsi = nrm[0] * (-ts * math.sin(psi) - ty * math.cos(psi)) + nrm[1] * (
            ts * math.cos(psi) - ty * math.sin(psi)
        )
        grad = (gx, gy, gpsi)
        const = err - (gx * x + gy * y + gpsi * psi)  # y_T = const + grad . X
        for j1 in range(3):
            q[xi(k, j1)] += 2.0 * weight * const * grad[j1]
            for j2 in range(3):
                p_rows.append(xi(k, j1))
                p_cols.append(xi(k, j2))
                p_vals.append(2.0 * weight * grad[j1] * grad[j2])
    for k in range(n):
        p_rows.append(i_r + k)
        p_cols.append(i_r + k)
        p_vals.append(2.0 * trust)
        q[i_r + k] += -2.0 * trust * requests[k]
        if k >= 1:
            for a_i, b_i, sign in (
                (k, k, 1.0),
                (k - 1, k - 1, 1.0),
                (k, k - 1, -1.0),
                (k - 1, k, -1.0),
            ):
                p_rows.append(i_r + a_i)
                p_cols.append(i_r + b_i)
                p_vals.append(2.0 * smooth * sign)
    for idx in range(nx):  # a whisper of regularisation on the states keeps the KKT definite
        p_rows.append(idx)
        p_cols.append(idx)
        p_vals.append(1e-9)
    hessian = sparse.triu(
        sparse.csc_matrix((p_vals, (p_rows, p_cols)), shape=(nvar, nvar)), format="csc"
    )
    solver = osqp.OSQP()
    solver.setup(
        P=hessian,
        q=q,
        A=constraints,
        l=np.asarray(lower),
        u=np.asarray(upper),
        verbose=False,
        eps_abs=1e-7,
        eps_rel=1e-7,
        max_iter=20000,
        polish=True,
    )
    out = solver.solve(raise_error=False)
    if out.x is None or not np.all(np.isfinite(out.x)):
        return None
    solution: np.ndarray = np.clip(
        np.asarray(out.x[i_r : i_r + n], dtype=float),
        -model.max_steering_angle,
        model.max_steering_angle,
    )
    return solution


def _knot_period(scenario: Scenario) -> tuple[float, int, int]:
    """(dt, n_delay, ticks per knot): dt divides the dead time and is a multiple of the tick."""
    tick = 1.0 / scenario.control_rate
    dead = scenario.vehicle.steering_dead_time
    per = 1  # a knot per control tick: any law's request sequence is a feasible point
    if dead > 0.0:
        n_delay = max(1, round(dead / (per * tick)))
        if abs(n_delay * per * tick - dead) > 1e-9:
            per = 1
            n_delay = max(1, round(dead / tick))
    else:
        n_delay = 0
    return per * tick, n_delay, per


def optimal_run(
    scenario: Scenario,
    run: Run,
    *,
    initial: VehicleState | None = None,
    guess: tuple[float, ...] | None = None,
    iterations: int = 12,
    smooth: float = 1e-6,
    trust: float = 1e-4,
) -> OptimalResult:
    """The limit for ``run`` on ``scenario`` (module docstring); ``guess``: initial requests.

    Without a guess the steering starts from the path's steady curvature at each knot (the
    feed-forward of the plain kinematic model), which the iterations then correct.
    """
    dt, n_delay, per = _knot_period(scenario)
    # Knots until O or T reaches the end margin (where the laws' runs stop), at constant speed.
    state0 = start_state(scenario, run) if initial is None else initial
    tracker = PathTracker(scenario.path, capture_distance=TRUTH_CAPTURE)
    match0 = tracker.project(state0.pose.x, state0.pose.y, state0.pose.yaw)
    s0 = match0.s if match0 is not None else 0.0
    remaining = scenario.path.length - scenario.end_margin - s0 - max(0.0, run.implement.ts)
    duration = min(scenario.duration_limit, max(remaining, 1.0) / scenario.speed)
    n = max(2, math.ceil(duration / dt))
    if guess is not None:
        given = np.asarray(guess, dtype=float)[:n]
        pad = given[-1] if given.size else 0.0
        requests = np.concatenate([given, np.full(n - given.size, pad)])
    else:
        wheelbase = scenario.vehicle.wheelbase
        limit = scenario.vehicle.max_steering_angle
        requests = np.asarray(
            [
                max(
                    -limit,
                    min(
                        limit,
                        math.atan(
                            wheelbase
                            * scenario.path.curvature_at(
                                min(scenario.path.length, s0 + scenario.speed * (k + n_delay) * dt)
                            )
                        ),
                    ),
                )
                for k in range(n)
            ]
        )
    step = scenario.speed * dt
    traj = _simulate(scenario, run, requests, dt, initial, 1)
    cost = _cost(traj, requests, step, smooth)
    costs = [cost]
    done = 0
    for _ in range(iterations):
        proposal = _qp_step(traj, requests, scenario, run, dt, n_delay, smooth, trust)
        if proposal is None:
            break
        accepted = False
        alpha = 1.0
        for _try in range(6):
            candidate = requests + alpha * (proposal - requests)
            try:
                trial = _simulate(scenario, run, candidate, dt, initial, 1)
            except ScenarioError:  # the step drove the vehicle off the path: too long a step
                alpha *= 0.5
                continue
            trial_cost = _cost(trial, candidate, step, smooth)
            if trial_cost < cost:
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            break
        improvement = (cost - trial_cost) / max(cost, 1e-300)
        requests, traj, cost = candidate, trial, trial_cost
        costs.append(cost)
        done += 1
        if improvement < 0.005:
            break
    final = _simulate(scenario, run, requests, dt, initial, per)
    rows = final.rows
    # Keep the rows up to where the laws' runs stop (O or T at the path's end margin).
    end_s = scenario.path.length - scenario.end_margin
    kept: list[TelemetryRow] = []
    for row in rows:
        kept.append(row)
        if row.s >= end_s:
            break
    result = RunResult(
        run=run,
        rows=tuple(kept),
        completed=final.completed,
        stop_reason="path end" if final.completed else "duration limit",
        cannot_command_ticks=0,
        saturated_ticks=int(
            sum(1 for r in requests if abs(r) >= scenario.vehicle.max_steering_angle - 1e-12)
        ),
        meta={
            "label": f"optimal Ts={run.implement.ts:+.2f} Ty={run.implement.ty:+.2f}",
            "law": "optimal",
            "ts": run.implement.ts,
            "ty": run.implement.ty,
            "implement": run.implement.name,
            "scenario": scenario.name,
            "cost": cost,
            "iterations": done,
        },
    )
    return OptimalResult(
        result=result,
        requests=tuple(float(r) for r in requests),
        dt=dt,
        cost=cost,
        costs=tuple(costs),
        iterations=done,
    )
