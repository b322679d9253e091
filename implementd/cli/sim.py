"""``implementd sim SCENARIO``: run a scenario in the offline simulator (or ``--live``).

Offline, every run of the scenario (or the one ``--law``/``--ts``/``--ty`` pick) is simulated
as fast as the machine goes and one table row per run is printed: |y_T| median, p95 and max
(the exact projection of the implement point onto the path; ``-`` and a line in words when
the implement projects onto the path on no tick, see :mod:`implementd.sim.judge`).
``--live`` instead drives the simulated vehicle in real time against a running daemon, over
a pseudo-terminal (NMEA) and python-can.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from implementd.core.laws import LawName

if TYPE_CHECKING:
    from implementd.sim.scenario import Run, Scenario

REPO_ROOT = Path(__file__).resolve().parents[2]
LAW_NAMES: tuple[str, ...] = tuple(law.value for law in LawName)


def default_scenario_dir() -> Path:
    for candidate in (REPO_ROOT / "config" / "scenarios", Path.cwd() / "config" / "scenarios"):
        if candidate.is_dir():
            return candidate
    return Path("config/scenarios")


def pick_run(scenario_file: str, law_name: str | None) -> tuple[Scenario, Run]:
    """The scenario and its first run, or its run of ``law_name`` (that law on the first one's
    implement when the scenario has none); refused as the daemon would refuse it."""
    from implementd.sim.scenario import Run, check_run, load_scenario

    scenario = load_scenario(scenario_file, check_runs=False)  # only the picked run matters
    run = scenario.runs[0]
    if law_name is not None:
        law = LawName(law_name)
        run = next((r for r in scenario.runs if r.law is law), Run(law, run.implement))
    check_run(scenario, run)
    return scenario, run


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario TOML file (see config/scenarios)")
    parser.add_argument(
        "--law",
        choices=[*LAW_NAMES, "optimal"],
        help="run only this law (optimal: the offline limit, not a law)",
    )
    parser.add_argument("--ts", type=float, help="implement Ts (m, > 0 ahead of the rear axle)")
    parser.add_argument("--ty", type=float, help="implement Ty (m, > 0 left of the rear axle)")
    parser.add_argument("--seed", type=int, help="override the sensors' random seed")
    parser.add_argument(
        "--slip-compensation",
        action="store_true",
        help="extended-model laws with the sliding observer (plain until it converges)",
    )
    parser.add_argument(
        "--band",
        type=float,
        help="FAIL when the true |y_T| leaves this band (m; default the scenario's judge.band, "
        "else its supervisor.max_tool_error)",
    )
    parser.add_argument(
        "--max-saturation",
        type=float,
        help="FAIL when the command stays saturated longer (s; default judge.max_saturation)",
    )
    parser.add_argument(
        "--out",
        help="telemetry CSV; with several runs one file per run, named after what varies "
        "(law, Ts, Ty, and speed, grip, seed, slip when a run sets them)",
    )
    parser.add_argument(
        "--force", action="store_true", help="overwrite telemetry files that already exist"
    )
    parser.add_argument(
        "--live", action="store_true", help="run in real time against a daemon (pty + CAN)"
    )
    parser.add_argument(
        "--serial-link", default="/tmp/implementd-gnss", help="--live: symlink to the GNSS pty"
    )
    parser.add_argument("--can-interface", default="socketcan", help="--live: python-can interface")
    parser.add_argument("--can-channel", default="vcan0", help="--live: CAN channel")
    parser.add_argument(
        "--speed",
        type=float,
        help="forward speed (m/s, 0.05..15) replacing every segment's; default the scenario's",
    )
    parser.add_argument("--duration", type=float, help="--live: stop after this many seconds")


SEED_RANGE = (0, 2**32 - 1)  # the scenario's sensors.seed
SPEED_RANGE = (0.05, 15.0)  # m/s, a segment's speed


def check_arguments(args: argparse.Namespace) -> None:
    """Refuse, before anything runs, values the scenario's own keys would refuse."""
    import math

    from implementd.errors import UsageError

    if args.seed is not None and not SEED_RANGE[0] <= args.seed <= SEED_RANGE[1]:
        raise UsageError(f"--seed must be in [0, {SEED_RANGE[1]}], got {args.seed}")
    if args.speed is not None and not (
        math.isfinite(args.speed) and SPEED_RANGE[0] <= args.speed <= SPEED_RANGE[1]
    ):
        raise UsageError(
            f"--speed must be in [{SPEED_RANGE[0]:g}, {SPEED_RANGE[1]:g}] m/s, got {args.speed}"
        )
    if args.duration is not None:
        if not args.live:
            raise UsageError(
                "--duration applies to --live only (offline, the path's end ends a run)"
            )
        if not (math.isfinite(args.duration) and args.duration > 0.0):
            raise UsageError(f"--duration must be > 0 s, got {args.duration}")
    if args.law == "optimal" and args.speed is not None:
        raise UsageError("--speed does not apply to --law optimal (the scenario's speeds)")
    for option, value in (("--ts", args.ts), ("--ty", args.ty)):
        if value is not None and not math.isfinite(value):
            raise UsageError(f"{option} must be a finite number, got {value}")


def run_file(out: Path, run: Run, *, several: bool) -> Path:
    """``--out`` for ``run``: as given for one run; for several, suffixed with every parameter
    a run can vary, so that no two runs (and no two invocations that differ) share a file."""
    if not several:
        return out
    parts = [run.law.value, f"ts{run.implement.ts:+.2f}", f"ty{run.implement.ty:+.2f}"]
    if run.speed is not None:
        parts.append(f"v{run.speed:g}")
    if run.grip is not None:
        parts.append(f"grip-{run.grip}")
    if run.seed is not None:
        parts.append(f"seed{run.seed}")
    if run.slip_compensation is not None:
        parts.append("slip" if run.slip_compensation else "plain")
    return out.with_name(f"{out.stem}-{'-'.join(parts)}{out.suffix or '.csv'}")


def prepare_outputs(out: str | None, runs: list[Run], *, force: bool) -> list[Path | None]:
    """The telemetry file of each run, each checked before any run starts (OutputError)."""
    from implementd.errors import OutputError
    from implementd.io.files import prepare_output_file

    if out is None:
        return [None] * len(runs)
    files = [run_file(Path(out), run, several=len(runs) > 1) for run in runs]
    if len(set(files)) < len(files):
        raise OutputError(f"--out {out}: two runs would write the same file")
    if len(files) > 1 and Path(out).is_dir():
        raise OutputError(f"{out}: is a directory, not a file (give a name, e.g. {out}/run.csv)")
    for file in files:
        prepare_output_file(file, force=force, what="telemetry file")
    return list(files)


def run(args: argparse.Namespace) -> int:
    check_arguments(args)
    if args.live and args.law == "optimal":
        import sys

        print(
            "implementd sim: --law optimal is the offline limit (whole path known, noise-free), "
            "not a law: it cannot run --live",
            file=sys.stderr,
        )
        return 2
    if args.live:
        return _run_live(args)
    return _run_offline(args)


def _run_optimal(args: argparse.Namespace, scenario: Scenario) -> int:
    """``sim --law optimal``: the offline limit (implementd.sim.optimal), not a law."""
    from implementd.core.geometry import ImplementGeometry
    from implementd.formats.telemetry import write_telemetry
    from implementd.sim.limits import quiet, requests_of, unjudged
    from implementd.sim.offline import error_stats, simulate, tool_errors
    from implementd.sim.optimal import optimal_run
    from implementd.sim.scenario import Run

    implement = scenario.runs[0].implement
    if args.ts is not None or args.ty is not None:
        implement = ImplementGeometry(
            args.ts if args.ts is not None else implement.ts,
            args.ty if args.ty is not None else implement.ty,
            "cli",
        )
    (out,) = prepare_outputs(args.out, [Run(LawName.PREDICTIVE, implement)], force=args.force)
    noise_free = quiet(scenario)
    print(f"scenario {scenario.name}: {scenario.description}")
    print("the limit: steering minimising the integral of y_T^2 over the path, noise-free,")
    print("within the simulator's actuator (dead time, lag, rate limit, saturation)")
    warm = simulate(unjudged(noise_free), Run(LawName.PREDICTIVE, implement))  # a seed only
    per = 1
    limit = optimal_run(
        noise_free, Run(LawName.PREDICTIVE, implement), guess=requests_of(warm, per)
    )
    stats = error_stats(tool_errors(limit.result))
    print(f"{'':<18} {'Ts':>6} {'Ty':>6} {'median':>8} {'p95':>8} {'max':>8}  iterations")
    print(
        f"{'optimal':<18} {implement.ts:>+6.2f} {implement.ty:>+6.2f} "
        f"{stats.median:>8.3f} {stats.p95:>8.3f} {stats.max:>8.3f}  {limit.iterations}"
    )
    if out is not None:
        write_telemetry(out, limit.result.rows, limit.result.meta)
        print(f"  telemetry: {out}")
    print("|y_T| in metres (exact projection of the implement point onto the path)")
    return 0


def _run_offline(args: argparse.Namespace) -> int:
    from implementd.cli.progress import progress
    from implementd.core.geometry import ImplementGeometry
    from implementd.core.selection import tightest
    from implementd.sim.offline import error_stats, simulate, tool_errors, write_result
    from implementd.sim.scenario import Run, check_run, load_scenario

    with progress(f"loading {args.scenario}"):
        scenario = load_scenario(args.scenario, check_runs=False)  # checked below, as run
    if args.seed is not None:
        scenario = replace(scenario, sensors=replace(scenario.sensors, seed=args.seed))
    scenario = with_judging(scenario, args.band, args.max_saturation)
    if args.law == "optimal":
        return _run_optimal(args, scenario)
    runs = list(scenario.runs)
    if args.law is not None:
        law = LawName(args.law)
        chosen = [run for run in runs if run.law is law]
        runs = chosen or [Run(law, runs[0].implement)]
    if args.ts is not None or args.ty is not None:
        runs = [
            replace(
                run,
                implement=ImplementGeometry(
                    args.ts if args.ts is not None else run.implement.ts,
                    args.ty if args.ty is not None else run.implement.ty,
                    "cli",
                ),
            )
            for run in runs
        ]
        runs = list(dict.fromkeys(runs))
    if args.slip_compensation:
        runs = [replace(run, slip_compensation=True) for run in runs]
    if args.speed is not None:
        runs = list(dict.fromkeys(replace(run, speed=args.speed) for run in runs))
    if args.seed is not None:  # on the runs, not only the scenario: the file names carry it
        runs = list(dict.fromkeys(replace(run, seed=args.seed) for run in runs))
    turn = tightest(scenario.path)
    for run in runs:  # as the daemon would: an unstable loop or a needed H5 failing is refused
        check_run(scenario, run, turn)
    files = prepare_outputs(args.out, runs, force=args.force)
    print(f"scenario {scenario.name}: {scenario.description}")
    print(
        f"{'law':<18} {'Ts':>6} {'Ty':>6} {'median':>8} {'p95':>8} {'max':>8}  "
        f"{'end':<10} hold-ticks"
    )
    failed = 0
    for run, out in zip(runs, files, strict=True):
        with progress(f"running {run.law.value} Ts {run.implement.ts:+.2f} m"):
            result = simulate(scenario, run)
        stats = error_stats(tool_errors(result))
        verdict = result.verdict
        word = "ok" if result.passed else "FAIL"
        failed += not result.passed
        figures = (stats.median, stats.p95, stats.max) if stats.count else ()
        columns = " ".join(f"{v:>8.3f}" for v in figures) or f"{'-':>8} {'-':>8} {'-':>8}"
        print(
            f"{run.law.value:<18} {run.implement.ts:>+6.2f} {run.implement.ty:>+6.2f} "
            f"{columns}  {word:<10} {result.cannot_command_ticks}"
        )
        if verdict is not None:
            print("\n".join(verdict.summary()))
        if not result.completed:
            print(f"  stopped: {result.stop_reason}")
        if args.slip_compensation and result.sliding:
            active = sum(1 for row in result.sliding if row.compensation.value == "active")
            print(f"  extended-model form on {100.0 * active / len(result.sliding):.0f} % of ticks")
        if out is not None:
            write_result(out, result)
            print(f"  telemetry: {out}")
    print("|y_T| in metres (exact projection of the implement point onto the path)")
    if failed:
        print(f"FAIL: {failed} of {len(runs)} runs (judged as the daemon would)")
        return 1
    return 0


def with_judging(scenario: Scenario, band: float | None, max_saturation: float | None) -> Scenario:
    """``scenario`` judged with the ``--band``/``--max-saturation`` overrides (None: its own)."""
    from implementd.errors import ScenarioError

    judging = scenario.judging
    if band is not None:
        if not (math.isfinite(band) and band > 0.0):
            raise ScenarioError("--band", f"must be a finite number of metres > 0, got {band!r}")
        judging = replace(judging, band=band)
    if max_saturation is not None:
        if not (math.isfinite(max_saturation) and max_saturation > 0.0):
            raise ScenarioError(
                "--max-saturation",
                f"must be a finite number of seconds > 0, got {max_saturation!r}",
            )
        judging = replace(judging, max_saturation=max_saturation)
    return replace(scenario, judging=judging)


def _run_live(args: argparse.Namespace) -> int:
    import asyncio

    from implementd.logs import configure_logging
    from implementd.sim.live import LiveSettings, LiveVehicle

    configure_logging(level="info")
    scenario, run = pick_run(args.scenario, args.law)
    (out,) = prepare_outputs(args.out, [run], force=args.force)
    vehicle = LiveVehicle(
        scenario,
        run,
        LiveSettings(
            serial_link=Path(args.serial_link),
            can_interface=args.can_interface,
            can_channel=args.can_channel,
            speed=args.speed,
        ),
    )
    report = asyncio.run(vehicle.run(duration=args.duration))
    stats = report.tool_error
    print(
        f"stop: {report.stop_reason}; {report.duration:.1f} s; |y_T| median {stats.median:.3f} "
        f"p95 {stats.p95:.3f} max {stats.max:.3f} m; set-points enabled "
        f"{report.setpoints_enabled}, disabled {report.setpoints_disabled}, "
        f"rejected {report.setpoints_rejected}"
    )
    if out is not None:
        from implementd.formats.telemetry import write_telemetry

        write_telemetry(out, report.rows, {"label": f"live {run.law.value}", "law": run.law.value})
        print(f"  telemetry: {out}")
    return 0
