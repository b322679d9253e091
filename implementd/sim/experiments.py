"""The paper's experiments, reproduced in the offline simulator.

Three scenario files (``config/scenarios``): ``paper-field`` (each law on L1 C1 L2 C2 L3 at the
paper's settings), ``convergence`` (1 m initial implement offset on a straight) and ``ts-sweep``
(backstepping, Ty = -0.5 m, Ts from -2 to 2 m). :func:`reproduce` runs them and checks the
paper's claims against the numbers; the checks are reported, never tuned for.

Theoretical convergence distance, two ways:

- as the paper (and conventions.md) linearise: the classical family regulates
  y'' + Kd y' + Kp y = 0 and backstepping y_T'' + k_theta y_T' + k_theta k_y y_T = 0, so with
  Kd = k_theta and Kp = k_theta k_y both have the same response from 1 m (zero slope); the
  distance is the last s at which it is outside 5 cm
  (:func:`implementd.core.laws.theoretical_settling_distance`);
- keeping the implement in the linearisation (:func:`linear_tool_settling`), on a straight with
  small angles: y_T = e + Ts theta~ for the classical family (e = y - y_d regulated as above) and,
  for backstepping, y_T' = theta~ + Ts theta~' with theta~' = -k_theta (theta~ + k_y y_T), i.e.
  y_T'' + k_theta (1 + k_y Ts) y_T' + k_theta k_y y_T = 0: the alpha gamma Ts term the paper
  neglects scales the damping by (1 + k_y Ts), 0.475 for the paper's Ts = -2.5 m.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.linalg import expm

from implementd.core.laws import Gains, LawName, theoretical_settling_distance
from implementd.sim.offline import (
    ErrorStats,
    RunResult,
    error_stats,
    recovery_distance,
    settling_distance,
    simulate,
    stats_by_segment,
    tool_errors,
)
from implementd.sim.scenario import Scenario, load_scenario


def linear_tool_settling(
    law: LawName, gains: Gains, ts: float, *, initial: float = 1.0, band: float = 0.05
) -> float | None:
    """Distance until the linearised implement error stays within ``band`` (None: never).

    States (x1, theta~) on a straight from x1 = ``initial``, theta~ = 0, integrated exactly
    (matrix exponential) on a 1 cm grid; see the module docstring for the two systems. None
    also when the error still leaves the band within 200 m of the 1000 m horizon (a cascade
    at or just above its stability limit Ts = -1/k_y), never a distance cut at the horizon.
    """
    if law is LawName.CLASSICAL:
        return None  # O is regulated to the line, so y_T tends to Ty, not to 0
    if law is LawName.BACKSTEPPING:
        k_y, k_t = gains.backstepping.k_y, gains.backstepping.k_theta
        if 1.0 + k_y * ts <= 0.0:  # the damping k_theta (1 + k_y Ts) is not positive
            return None
        system = np.array([[-ts * k_t * k_y, 1.0 - ts * k_t], [-k_t * k_y, -k_t]])
        output = np.array([1.0, 0.0])
    else:
        kp, kd = gains.classical.kp, gains.classical.kd
        system = np.array([[0.0, 1.0], [-kp, -kd]])
        output = np.array([1.0, ts])
    if np.max(np.linalg.eigvals(system).real) >= 0.0:
        return None
    step = 0.01
    transition = expm(system * step)
    state = np.array([initial, 0.0])
    last_outside = 0.0
    for index in range(1, 100_000):
        state = transition @ state
        if abs(float(output @ state)) >= band:
            last_outside = index * step
        elif index * step > last_outside + 200.0:
            return last_outside
    return None


@dataclass(frozen=True, slots=True)
class Check:
    claim: str
    passed: bool
    evidence: str


@dataclass(frozen=True, slots=True)
class Reproduction:
    field: Scenario
    field_runs: tuple[RunResult, ...]
    convergence_runs: tuple[RunResult, ...]
    theoretical_distance: float
    sweep_runs: tuple[RunResult, ...]
    checks: tuple[Check, ...]


def run_scenario(
    scenario: Scenario, progress: Callable[[str], None] | None = None
) -> tuple[RunResult, ...]:
    results = []
    for run in scenario.runs:
        if progress is not None:
            progress(
                f"{scenario.name}: {run.law.value} "
                f"Ts={run.implement.ts:+.2f} Ty={run.implement.ty:+.2f}"
            )
        results.append(simulate(scenario, run))
    return tuple(results)


def reproduce(scenario_dir: Path, progress: Callable[[str], None] | None = None) -> Reproduction:
    field = load_scenario(scenario_dir / "paper-field.toml")
    convergence = load_scenario(scenario_dir / "convergence.toml")
    sweep = load_scenario(scenario_dir / "ts-sweep.toml")
    field_runs = run_scenario(field, progress)
    convergence_runs = run_scenario(convergence, progress)
    sweep_runs = run_scenario(sweep, progress)
    gains = convergence.gains.classical
    theory = theoretical_settling_distance(gains.kp, gains.kd, initial=1.0, band=0.05)
    checks = _checks(field, field_runs, convergence_runs, sweep_runs)
    return Reproduction(field, field_runs, convergence_runs, theory, sweep_runs, checks)


def _by_law(runs: tuple[RunResult, ...]) -> dict[LawName, RunResult]:
    return {result.run.law: result for result in runs}


def _checks(
    field: Scenario,
    field_runs: tuple[RunResult, ...],
    convergence_runs: tuple[RunResult, ...],
    sweep_runs: tuple[RunResult, ...],
) -> tuple[Check, ...]:
    checks: list[Check] = []
    names = tuple(segment.name for segment in field.segments)
    by_law = _by_law(field_runs)
    classical = by_law.get(LawName.CLASSICAL)
    if classical is not None:
        stats = stats_by_segment(classical, names)
        ty = abs(classical.run.implement.ty)
        median = stats["all"].median
        checks.append(
            Check(
                "classical: median |y_T| equals |Ty| within 2 cm",
                abs(median - ty) <= 0.02,
                f"median {median:.3f} m vs |Ty| {ty:.3f} m",
            )
        )
        if "C1" in stats and "C2" in stats:
            c1, c2 = stats["C1"].median, stats["C2"].median
            checks.append(
                Check(
                    "classical: larger in the left curve C1 than in the right curve C2",
                    c1 > c2,
                    f"median C1 {c1:.3f} m, C2 {c2:.3f} m",
                )
            )
    for law in (LawName.DESIRED_DEVIATION, LawName.BACKSTEPPING):
        result = by_law.get(law)
        if result is not None:
            median = error_stats(tool_errors(result)).median
            checks.append(
                Check(
                    f"{law.value}: median |y_T| below 3 cm", median < 0.03, f"median {median:.3f} m"
                )
            )
    if sweep_runs:
        by_ts = sorted(
            ((result.run.implement.ts, error_stats(tool_errors(result))) for result in sweep_runs),
            key=lambda item: item[0],
        )
        p95 = {ts: stats.p95 for ts, stats in by_ts}
        growing = all(
            p95[ts] > p95[ts_in]
            for ts, ts_in in ((-2.0, -1.0), (-1.0, -0.0), (2.0, 1.0), (1.0, 0.0))
            if ts in p95 and ts_in in p95
        )
        order = ", ".join(f"Ts {ts:+.1f}: {stats.p95:.3f}" for ts, stats in by_ts)
        checks.append(Check("the error (p95 |y_T|) grows with |Ts| on each side", growing, order))
        rear = [stats.p95 for ts, stats in by_ts if ts < 0]
        front = [stats.p95 for ts, stats in by_ts if ts > 0]
        if rear and front:
            checks.append(
                Check(
                    "larger behind the vehicle than ahead of it (paper, field)",
                    float(np.mean(rear)) > float(np.mean(front)),
                    f"mean p95 rear {np.mean(rear):.3f} m, front {np.mean(front):.3f} m",
                )
            )
    conv = _by_law(convergence_runs)
    dd, bs = conv.get(LawName.DESIRED_DEVIATION), conv.get(LawName.BACKSTEPPING)
    if dd is not None and bs is not None:
        d_dd, d_bs = settling_distance(dd), settling_distance(bs)
        checks.append(
            Check(
                "both offset laws bring the implement onto the line from 1 m",
                d_dd is not None and d_bs is not None,
                f"desired-deviation {_fmt_distance(d_dd)}, backstepping {_fmt_distance(d_bs)}",
            )
        )
    return tuple(checks)


def _fmt_distance(value: float | None) -> str:
    return "never" if value is None else f"{value:.1f} m"


def _fmt(stats: ErrorStats) -> str:
    return f"{stats.median * 100:5.1f} / {stats.p95 * 100:5.1f} / {stats.max * 100:5.1f}"


def format_tables(reproduction: Reproduction) -> str:
    """The results as Markdown tables (printed, and kept in the README)."""
    names = tuple(segment.name for segment in reproduction.field.segments)
    lines = [
        "Implement lateral error |y_T| on the paper's field, median / p95 / max in cm "
        "(Ts = -2.5 m, Ty = -0.5 m, v = 0.75 m/s, k_y = 0.21, k_theta = 0.63):",
        "",
        "| law | all | " + " | ".join(names) + " | judged as the daemon would |",
        "|---|---|" + "---|" * len(names) + "---|",
    ]
    for result in reproduction.field_runs:
        stats = stats_by_segment(result, names)
        lines.append(
            f"| {result.run.law.value} | {_fmt(stats['all'])} | "
            + " | ".join(_fmt(stats[name]) for name in names)
            + f" | {result.outcome} |"
        )
    lines += [
        "",
        "Distance driven until |y_T| stays within 5 cm, "
        "from a 1 m initial implement offset on a straight:",
        "",
        "| law | simulated | linearised as the paper (Ts neglected) | linearised with Ts "
        "| judged as the daemon would |",
        "|---|---|---|---|---|",
    ]
    gains = reproduction.field.gains
    for result in reproduction.convergence_runs:
        law = result.run.law
        paper = (
            "never (y_T -> Ty)"
            if law is LawName.CLASSICAL
            else f"{reproduction.theoretical_distance:.1f} m"
        )
        with_ts = _fmt_distance(linear_tool_settling(law, gains, result.run.implement.ts))
        lines.append(
            f"| {law.value} | {_fmt_distance(settling_distance(result))} | {paper} | {with_ts} "
            f"| {result.outcome} |"
        )
    after = [
        (seg_index, seg)
        for seg_index, seg in enumerate(names)
        if seg_index > 0 and names[seg_index - 1].startswith("C")
    ]
    if after:
        lines += [
            "",
            "Recovery after each curve: "
            "distance into the next straight until |y_T| stays within 5 cm:",
            "",
            "| law | " + " | ".join(f"{names[i - 1]} -> {seg}" for i, seg in after) + " |",
            "|---|" + "---|" * len(after),
        ]
        for result in reproduction.field_runs:
            lines.append(
                f"| {result.run.law.value} | "
                + " | ".join(_fmt_distance(recovery_distance(result, seg)) for _, seg in after)
                + " |"
            )
    if reproduction.sweep_runs:
        lines += [
            "",
            "Backstepping, Ty = -0.5 m, |y_T| against Ts (cm, median / p95 / max):",
            "",
            "| Ts (m) | median / p95 / max | judged as the daemon would |",
            "|---|---|---|",
        ]
        for result in sorted(reproduction.sweep_runs, key=lambda r: r.run.implement.ts):
            lines.append(
                f"| {result.run.implement.ts:+.1f} | {_fmt(error_stats(tool_errors(result)))} "
                f"| {result.outcome} |"
            )
    stopped = [
        result
        for result in (
            *reproduction.field_runs,
            *reproduction.convergence_runs,
            *reproduction.sweep_runs,
        )
        if not result.passed
    ]
    if stopped:
        lines += ["", f"{len(stopped)} run(s) FAIL as the daemon would judge them:", ""]
        lines += [f"- {result.label}: {result.outcome}" for result in stopped]
    lines += ["", "The paper's claims, checked:", ""]
    for check in reproduction.checks:
        lines.append(f"- [{'PASS' if check.passed else 'FAIL'}] {check.claim}: {check.evidence}")
    return "\n".join(lines)
