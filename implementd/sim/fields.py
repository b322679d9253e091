"""Fields as they are: each law, plain and slip-compensated, under sliding, slopes and outages.

The matrix behind the README's "Sliding, slopes and curved rows" tables: law x condition x form
(plain / extended-model) on two fields, the paper's (``paper-field.toml``) and curved rows with
clothoid transitions (``curved-rows.toml``). A condition is a set of overrides on the field's
scenario (all in the scenario format, so each one can be written as a file):

- ``dry kinematic``: the kinematic model (no sliding), as in the paper tables;
- ``dry dynamic``: the dynamic single-track model on dry soil;
- ``wet grass``: dynamic, wet grass, flat;
- ``slope 8 deg 0.75 m/s`` / ``slope 8 deg 2 m/s``: dynamic, wet grass, the ground rising 8 deg
  to the left of every segment, the receiver reporting roll (the levelled lever arm of issue 13);
- ``GNSS outage 1 s``: dynamic, dry, no epoch for 1 s from s = 55 m (in the first curve), the
  daemon set to dead-reckon through it (``supervisor.gnss_late`` 1.2 s,
  ``supervisor.heading_max_age`` 1.3 s, ``estimation.max_prediction`` 1.5 s; with the
  defaults it stops: the table's footnote).

Every run starts with a 10 m run-in (``start.run_in``): the robot drives onto the row already on
the slope, steering held, and the law engages at the start; the observer gets those metres to
converge, as it would on the headland. Runs are judged as the daemon would
(:mod:`implementd.sim.judge`): one it would stop is reported as stopped, one outside the band
or saturated too long as FAIL, with the reason.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

from implementd.core.laws import LawName
from implementd.sim.offline import ErrorStats, RunResult, error_stats, simulate, tool_errors
from implementd.sim.scenario import (
    Event,
    EventKind,
    Run,
    Scenario,
    VehicleDynamics,
    load_scenario,
)

FIELDS = ("paper-field", "curved-rows")
LAWS = (LawName.CLASSICAL, LawName.DESIRED_DEVIATION, LawName.BACKSTEPPING, LawName.LINE_SHIFT)
RUN_IN = 10.0
OUTAGE_AT = 55.0  # m: inside the first curve of both fields (C1 from 50 m, 52 m)


@dataclass(frozen=True, slots=True)
class Condition:
    name: str
    model: str = "dynamic"
    grip: str = "dry"
    slope_deg: float = 0.0
    speed: float | None = None
    outage: bool = False
    ride_through: bool = True


CONDITIONS = (
    Condition("dry kinematic", model="kinematic"),
    Condition("dry dynamic"),
    Condition("wet grass", grip="wet-grass"),
    Condition("slope 8 deg 0.75 m/s", grip="wet-grass", slope_deg=8.0, speed=0.75),
    Condition("slope 8 deg 2 m/s", grip="wet-grass", slope_deg=8.0, speed=2.0),
    Condition("GNSS outage 1 s", outage=True),
)


def apply_condition(scenario: Scenario, condition: Condition) -> Scenario:
    """``scenario`` under ``condition`` (see the module docstring)."""
    slope = math.radians(condition.slope_deg)
    segments = tuple(replace(s, grip=condition.grip, slope=slope) for s in scenario.segments)
    changed = replace(
        scenario,
        segments=segments,
        dynamics=VehicleDynamics(model=condition.model, grip=condition.grip),
        roll_source=slope != 0.0,
        speed=condition.speed if condition.speed is not None else scenario.speed,
        start=replace(scenario.start, run_in=RUN_IN),
    )
    if condition.outage:
        changed = replace(
            changed,
            events=(Event(EventKind.GNSS_OUTAGE, duration=1.0, at_s=OUTAGE_AT),),
            daemon=(
                # the heading (HDT) goes with the epoch: its age limit must ride through too
                replace(scenario.daemon, gnss_late=1.2, max_prediction=1.5, heading_max_age=1.3)
                if condition.ride_through
                else scenario.daemon
            ),
        )
    return changed


@dataclass(frozen=True, slots=True)
class Cell:
    field: str
    condition: str
    law: LawName
    compensated: bool
    stats: ErrorStats
    completed: bool
    stop_reason: str
    active_share: float  # share of ticks in the extended form
    passed: bool = True  # judged as the daemon would (RunResult.passed)
    outcome: str = "ok"  # RunResult.outcome


def _run_one(job: tuple[str, str, Condition, LawName, bool]) -> Cell:
    scenario_dir, field, condition, law, compensated = job
    scenario = apply_condition(load_scenario(Path(scenario_dir) / f"{field}.toml"), condition)
    run = Run(law, scenario.runs[0].implement, slip_compensation=compensated)
    result: RunResult = simulate(scenario, run)
    active = sum(1 for sample in result.sliding if sample.compensation.value == "active")
    return Cell(
        field,
        condition.name,
        law,
        compensated,
        error_stats(tool_errors(result)),
        result.completed,
        result.stop_reason,
        active / max(1, len(result.sliding)),
        result.passed,
        result.outcome,
    )


def jobs(
    scenario_dir: Path, conditions: Iterable[Condition] = CONDITIONS
) -> list[tuple[str, str, Condition, LawName, bool]]:
    return [
        (str(scenario_dir), field, condition, law, compensated)
        for field in FIELDS
        for condition in conditions
        for law in LAWS
        for compensated in (False, True)
    ]


def run_fields(
    scenario_dir: Path,
    *,
    workers: int = 1,
    progress: Callable[[str], None] | None = None,
    conditions: Iterable[Condition] = CONDITIONS,
) -> list[Cell]:
    """Every cell of the matrix; ``workers`` > 1 runs them in processes (each is independent)."""
    todo = jobs(scenario_dir, conditions)
    if workers <= 1:
        cells = []
        for job in todo:
            if progress is not None:
                progress(
                    f"{job[1]} / {job[2].name} / {job[3].value} / {'comp' if job[4] else 'plain'}"
                )
            cells.append(_run_one(job))
        return cells
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_run_one, todo))


def stopped_with_defaults(scenario_dir: Path) -> Cell:
    """The outage condition with the daemon's default GNSS thresholds (it stops)."""
    condition = Condition("GNSS outage 1 s, default thresholds", outage=True, ride_through=False)
    return _run_one((str(scenario_dir), "paper-field", condition, LawName.BACKSTEPPING, True))


def _cm(cell: Cell) -> str:
    s = cell.stats
    text = f"{s.median * 100:.1f} / {s.p95 * 100:.1f} / {s.max * 100:.1f}"
    if not cell.completed:
        return f"stopped ({cell.stop_reason})"
    return text if cell.passed else f"{text} {cell.outcome}"


def format_fields_tables(cells: list[Cell], footnote: Cell | None = None) -> str:
    """Markdown: per field, law x condition, plain and compensated |y_T| in cm."""
    lines: list[str] = []
    names = list(dict.fromkeys(cell.condition for cell in cells))
    for field in dict.fromkeys(cell.field for cell in cells):
        lines += [
            f"|y_T| on `{field}`, median / p95 / max in cm (Ts = -2.5 m, Ty = -0.5 m, "
            "k_y 0.21, k_theta 0.63; plain law | extended-model law with the sliding observer):",
            "",
            "| condition | "
            + " | ".join(f"{law.value} plain | {law.value} comp." for law in LAWS)
            + " |",
            "|---|" + "---|---|" * len(LAWS),
        ]
        for name in names:
            row = [name]
            for law in LAWS:
                for compensated in (False, True):
                    match = [
                        c
                        for c in cells
                        if c.field == field
                        and c.condition == name
                        and c.law is law
                        and c.compensated is compensated
                    ]
                    row.append(_cm(match[0]) if match else "-")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    checks = target_checks(cells)
    if checks:
        lines += ["Targets (paper field, 8 deg wet-grass slope at 0.75 m/s):", ""]
        lines += [f"- [{'PASS' if ok else 'FAIL'}] {text}" for ok, text in checks]
        lines.append("")
    if footnote is not None:
        lines.append(
            f"With the daemon's default GNSS thresholds the 1 s outage is a fault: backstepping "
            f"on the paper field is {_cm(footnote)}."
        )
    return "\n".join(lines)


def target_checks(cells: list[Cell]) -> list[tuple[bool, str]]:
    """Issue 11's targets, checked on the numbers (never tuned for)."""

    def find(condition: str, law: LawName, compensated: bool) -> Cell | None:
        for cell in cells:
            if (
                cell.field == "paper-field"
                and cell.condition == condition
                and cell.law is law
                and cell.compensated is compensated
            ):
                return cell
        return None

    out: list[tuple[bool, str]] = []
    for law in (LawName.BACKSTEPPING, LawName.DESIRED_DEVIATION):
        slope = find("slope 8 deg 0.75 m/s", law, True)
        dry = find("dry dynamic", law, False)
        if slope is None or dry is None:
            continue
        median = slope.stats.median
        ratio = slope.stats.p95 / dry.stats.p95
        out.append(
            (
                slope.passed and median < 0.03,
                f"{law.value} compensated: median {median * 100:.1f} cm < 3 cm",
            )
        )
        out.append(
            (
                slope.passed and ratio <= 1.5,
                f"{law.value} compensated: p95 {slope.stats.p95 * 100:.1f} cm = {ratio:.2f}x the "
                f"dry (dynamic, plain) {dry.stats.p95 * 100:.1f} cm (<= 1.5x)",
            )
        )
    return out
