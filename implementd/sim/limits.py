"""Each law against the limit: law x field x condition, as ratios to the best achievable.

The fields (``config/scenarios``): ``paper-field``, ``uturn-r6`` (headland U-turn, R 6 m),
``s-curve-r8`` (S-curve, R 8 m, 120 deg each way) and ``curved-rows-arcs``, all with the paper's
rear weeder (Ts = -2.5 m, Ty = -0.5 m) at 0.75 m/s. Conditions: ``kinematic`` (the scenario as
written: RTK noise, the steering actuator's lag, dead time and rate limit) and ``slip 2 deg``
(the same plant with a constant 2 deg side-slip that no law is told about; sliding estimation
comes with issue 11). The limit (:mod:`implementd.sim.optimal`) is computed noise-free on the
same plant, warm-started from the predictive law's noise-free requests; the laws also run
noise-free (``predictive*``, ``backstepping*``) so that the ratio can be read both ways.

Every law's run is judged as the daemon would (:mod:`implementd.sim.judge`): a cell the daemon
would not have driven through is marked FAIL (its numbers stop where the daemon stopped) and
listed under the table, and a target resting on it is not met.

Targets of issue 12, checked and reported, never tuned for: on the paper field predictive p95
and max at most 0.4x backstepping's and median no worse; on every field predictive max within
1.5x of the limit's.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from implementd.core.laws import LawName
from implementd.sim.offline import ErrorStats, RunResult, error_stats, simulate, tool_errors
from implementd.sim.optimal import optimal_run
from implementd.sim.scenario import Run, Scenario, load_scenario

FIELDS = ("paper-field", "uturn-r6", "s-curve-r8", "curved-rows-arcs")
LAWS = (
    LawName.DESIRED_DEVIATION,
    LawName.BACKSTEPPING,
    LawName.LINE_SHIFT,
    LawName.MPC,
    LawName.PREDICTIVE,
)
SLIP_DEG = 2.0


@dataclass(frozen=True, slots=True)
class Entry:
    field: str
    condition: str
    label: str  # law name, "law*" for noise-free, "limit"
    stats: ErrorStats
    result: RunResult


@dataclass(frozen=True, slots=True)
class Study:
    entries: tuple[Entry, ...]
    conditions: tuple[str, ...]

    def get(self, field: str, condition: str, label: str) -> Entry | None:
        for entry in self.entries:
            if (entry.field, entry.condition, entry.label) == (field, condition, label):
                return entry
        return None


def quiet(scenario: Scenario) -> Scenario:
    """The scenario with every sensor noise set to zero."""
    sensors = replace(
        scenario.sensors,
        position_noise=0.0,
        heading_noise=0.0,
        encoder_noise=0.0,
        speed_noise=0.0,
    )
    return replace(scenario, sensors=sensors)


def _conditions(scenario: Scenario, slip: bool) -> list[tuple[str, Scenario]]:
    out = [("kinematic", scenario)]
    if slip:
        out.append(
            (
                f"slip {SLIP_DEG:g} deg",
                replace(
                    scenario,
                    vehicle=replace(scenario.vehicle, side_slip=math.radians(SLIP_DEG)),
                ),
            )
        )
    return out


def unjudged(scenario: Scenario) -> Scenario:
    """``scenario`` with a supervisor that never stops a run on the deviations (a seed's run)."""
    daemon = replace(scenario.daemon, max_tool_error=50.0, capture_distance=50.0)
    return replace(scenario, daemon=daemon)


def _failed(entry: Entry) -> bool:
    return entry.result.verdict is not None and not entry.result.passed


def requests_of(result: RunResult, per: int) -> tuple[float, ...]:
    """A run's steering requests every ``per`` ticks (the limit's warm start)."""
    commands = [row.delta_cmd if row.delta_cmd is not None else 0.0 for row in result.rows]
    return tuple(commands[::per])


def run_study(
    scenario_dir: Path,
    *,
    fields: tuple[str, ...] = FIELDS,
    slip: bool = False,
    progress: Callable[[str], None] | None = None,
) -> Study:
    entries: list[Entry] = []
    conditions: list[str] = []
    for field in fields:
        base = load_scenario(scenario_dir / f"{field}.toml")
        implement = base.runs[0].implement
        for condition, scenario in _conditions(base, slip):
            if condition not in conditions:
                conditions.append(condition)
            for law in LAWS:
                if progress is not None:
                    progress(f"{field} / {condition}: {law.value}")
                result = simulate(scenario, Run(law, implement))
                entries.append(
                    Entry(field, condition, law.value, error_stats(tool_errors(result)), result)
                )
            noise_free = quiet(scenario)
            warm: RunResult | None = None
            for law in (LawName.BACKSTEPPING, LawName.PREDICTIVE):
                if progress is not None:
                    progress(f"{field} / {condition}: {law.value}, noise-free")
                run = Run(law, implement)
                result = simulate(noise_free, run)
                entries.append(
                    Entry(
                        field,
                        condition,
                        f"{law.value}*",
                        error_stats(tool_errors(result)),
                        result,
                    )
                )
                if law is LawName.PREDICTIVE:
                    # the optimiser's seed only (not a judged entry): the whole drive, even
                    # where the daemon would have stopped the reported run
                    warm = result if result.completed else simulate(unjudged(noise_free), run)
            if progress is not None:
                progress(f"{field} / {condition}: the limit (optimal)")
            per = 1
            guess = requests_of(warm, per) if warm is not None else None
            limit = optimal_run(noise_free, Run(LawName.PREDICTIVE, implement), guess=guess)
            entries.append(
                Entry(
                    field,
                    condition,
                    "limit",
                    error_stats(tool_errors(limit.result)),
                    limit.result,
                )
            )
    return Study(tuple(entries), tuple(conditions))


def _cm(value: float) -> str:
    return f"{value * 100:.1f}" if math.isfinite(value) else "-"


def _ratio(value: float, limit: float) -> str:
    if not (math.isfinite(value) and math.isfinite(limit)) or limit <= 0.0:
        return "-"
    return f"{value / limit:.1f}"


def format_study(study: Study) -> str:
    labels = [law.value for law in LAWS] + [f"{LawName.BACKSTEPPING.value}*"]
    labels += [f"{LawName.PREDICTIVE.value}*", "limit"]
    lines: list[str] = []
    for condition in study.conditions:
        lines += [
            f"|y_T| by law and field, {condition}: median / p95 / max in cm, and max / limit's "
            "max (* = noise-free run; limit = the offline optimum, noise-free):",
            "",
            "| law | " + " | ".join(FIELDS) + " |",
            "|---|" + "---|" * len(FIELDS),
        ]
        for label in labels:
            cells = []
            for field in FIELDS:
                entry = study.get(field, condition, label)
                limit = study.get(field, condition, "limit")
                if entry is None:
                    cells.append("-")
                    continue
                st = entry.stats
                ratio = (
                    ""
                    if label == "limit" or limit is None
                    else (f" (x{_ratio(st.max, limit.stats.max)})")
                )
                mark = " FAIL" if _failed(entry) else ""
                cells.append(f"{_cm(st.median)} / {_cm(st.p95)} / {_cm(st.max)}{ratio}{mark}")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
        failed = [e for e in study.entries if e.condition == condition and _failed(e)]
        if failed:
            lines += ["FAIL: runs the daemon would not have driven through (numbers up to there):"]
            lines += ["", *(f"- {e.field} / {e.label}: {e.result.outcome}" for e in failed), ""]
    lines += ["Targets (issue 12), checked:", ""]
    lines += [f"- {line}" for line in check_targets(study)]
    return "\n".join(lines)


def check_targets(study: Study) -> list[str]:
    out: list[str] = []
    for condition in study.conditions:
        pred = study.get("paper-field", condition, LawName.PREDICTIVE.value)
        back = study.get("paper-field", condition, LawName.BACKSTEPPING.value)
        if pred is not None and back is not None:
            p, b = pred.stats, back.stats
            ok = p.p95 <= 0.4 * b.p95 and p.max <= 0.4 * b.max and p.median <= b.median
            ok = ok and not _failed(pred) and not _failed(back)
            out.append(
                f"[{'PASS' if ok else 'FAIL'}] {condition}, paper field: predictive p95 "
                f"{_cm(p.p95)} cm = {p.p95 / b.p95:.2f}x backstepping's, max {_cm(p.max)} cm "
                f"= {p.max / b.max:.2f}x (target <= 0.4x), median {_cm(p.median)} vs "
                f"{_cm(b.median)} cm (target: no worse)"
            )
        for field in FIELDS:
            pred = study.get(field, condition, LawName.PREDICTIVE.value)
            limit = study.get(field, condition, "limit")
            if pred is None or limit is None:
                continue
            ratio = pred.stats.max / limit.stats.max if limit.stats.max > 0 else math.inf
            ok = ratio <= 1.5 and not _failed(pred)
            out.append(
                f"[{'PASS' if ok else 'FAIL'}] {condition}, {field}: predictive max "
                f"{_cm(pred.stats.max)} cm = {ratio:.1f}x the limit's {_cm(limit.stats.max)} cm "
                "(target <= 1.5x)"
            )
    return out


def write_figures(study: Study, out: Path) -> list[Path]:
    """y_T against s (predictive, backstepping, the limit) and the steering traces, per field."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for condition in study.conditions:
        for field in FIELDS:
            series = [
                (study.get(field, condition, label), label, style)
                for label, style in (
                    (LawName.BACKSTEPPING.value, "tab:red"),
                    (LawName.PREDICTIVE.value, "tab:blue"),
                    ("limit", "k"),
                )
            ]
            if any(entry is None for entry, _, _ in series):
                continue
            fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
            for entry, label, color in series:
                assert entry is not None
                rows = entry.result.rows
                s = np.asarray([r.s for r in rows])
                yt = np.asarray([math.nan if r.tool_err is None else r.tool_err for r in rows])
                delta = np.asarray([r.delta_meas for r in rows])
                width = 1.6 if label == "limit" else 1.0
                top.plot(s, yt * 100.0, color=color, lw=width, label=label)
                bottom.plot(s, np.degrees(delta), color=color, lw=width, label=label)
            top.set_ylabel("y_T (cm)")
            top.grid(True, alpha=0.3)
            top.legend(loc="best", fontsize=8)
            top.set_title(f"{field}, {condition}: implement error and steering")
            bottom.set_ylabel("wheel angle (deg)")
            bottom.set_xlabel("s of O along the path (m)")
            bottom.grid(True, alpha=0.3)
            fig.tight_layout()
            name = f"{field}-{condition.replace(' ', '-')}.png"
            path = out / name
            fig.savefig(path, dpi=90)
            plt.close(fig)
            written.append(path)
    return written
