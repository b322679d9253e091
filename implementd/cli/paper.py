"""``implementd paper``: reproduce the paper's experiments in the offline simulator.

Runs the field, convergence and Ts-sweep scenarios, writes their telemetry and figures under
``--out`` and prints the tables and the paper's claims, checked. ``--strict`` exits 1 when a
claim is not reproduced. Then issue 12's study (:mod:`implementd.sim.limits`: each law against
the offline limit on four fields; ``--no-limits`` skips it, ``--slip`` adds a side-slip
condition), its tables and figures under ``--out``/limits.
"""

from __future__ import annotations

import argparse

from implementd.cli.sim import default_scenario_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenarios", default=str(default_scenario_dir()), help="scenario directory"
    )
    parser.add_argument("--out", default="out/paper", help="directory for telemetry and figures")
    parser.add_argument(
        "--fields",
        action="store_true",
        help="also the sliding/slope/outage tables (law x condition, plain and compensated)",
    )
    parser.add_argument("--workers", type=int, default=1, help="--fields: processes to use")
    parser.add_argument(
        "--strict", action="store_true", help="exit 1 when a claim of the paper is not reproduced"
    )
    parser.add_argument(
        "--no-limits",
        dest="limits",
        action="store_false",
        help="skip issue 12's study (each law against the offline limit on four fields)",
    )
    parser.add_argument(
        "--slip",
        action="store_true",
        help="add the study's second condition: a 2 deg side-slip no law is told about",
    )


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from implementd.formats.figures import write_report
    from implementd.io.files import prepare_output_dir
    from implementd.sim.experiments import format_tables, reproduce
    from implementd.sim.offline import write_result

    out = prepare_output_dir(args.out, what="paper's output directory")  # before minutes of runs
    reproduction = reproduce(
        Path(args.scenarios), progress=lambda text: print(f"  running {text}", file=sys.stderr)
    )
    groups = {
        "field": reproduction.field_runs,
        "convergence": reproduction.convergence_runs,
        "ts-sweep": reproduction.sweep_runs,
    }
    for group, results in groups.items():
        files = []
        for result in results:
            file = out / group / f"{result.run.law.value}-ts{result.run.implement.ts:+.2f}.csv"
            write_result(file, result)
            files.append(file)
        if files:
            write_report(files, out / group / "figures")
    print(format_tables(reproduction))
    from implementd.sim.limits import FIELDS

    missing = [f for f in FIELDS if not (Path(args.scenarios) / f"{f}.toml").is_file()]
    if args.limits and missing:
        print(
            f"issue 12's study skipped: {', '.join(missing)} not in {args.scenarios}",
            file=sys.stderr,
        )
    if args.limits and not missing:
        from implementd.sim.limits import format_study, run_study, write_figures

        study = run_study(
            Path(args.scenarios),
            slip=args.slip,
            progress=lambda text: print(f"  running {text}", file=sys.stderr),
        )
        write_figures(study, out / "limits")
        print()
        print(format_study(study))
    if args.fields:
        from implementd.sim.fields import format_fields_tables, run_fields, stopped_with_defaults

        scenario_dir = Path(args.scenarios)
        cells = run_fields(
            scenario_dir,
            workers=args.workers,
            progress=lambda text: print(f"  running {text}", file=sys.stderr),
        )
        print("\n" + format_fields_tables(cells, stopped_with_defaults(scenario_dir)))
    print(f"\ntelemetry and figures in {out}/")
    return 0 if all(check.passed for check in reproduction.checks) or not args.strict else 1
