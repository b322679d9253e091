"""``implementd demo [SCENARIO]``: the daemon and the live simulator in one process.

The daemon runs as under systemd (its real serial, CAN and control-socket code) and the
simulated vehicle talks to it over a pseudo-terminal (NMEA) and python-can; the implement error
is then compared with the offline simulator's on the same scenario, and both runs' telemetry and
their figure (y_T against s, live and offline on one plot) are written under ``--out`` (checked
before the run starts), the figure's file printed. Exit 0 when the run ends at the path's end
with a live error close to the offline one, 1 otherwise.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from implementd.cli.sim import LAW_NAMES, default_scenario_dir, pick_run

if TYPE_CHECKING:
    from implementd.sim.demo import DemoResult
    from implementd.sim.scenario import Run


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "scenario",
        nargs="?",
        default=str(default_scenario_dir() / "paper-field.toml"),
        help="scenario TOML",
    )
    parser.add_argument("--law", choices=LAW_NAMES, default="backstepping")
    parser.add_argument(
        "--speed", type=float, default=2.0, help="forward speed (m/s); the paper drove 0.75"
    )
    parser.add_argument(
        "--slip-compensation",
        action="store_true",
        help="the daemon runs the sliding observer and the extended-model law",
    )
    parser.add_argument(
        "--protocol",
        choices=("dbc", "isobus"),
        default="dbc",
        help="the vehicle's CAN protocol: the DBC's ECU, or an ISOBUS tractor (ISO 11783-7)",
    )
    parser.add_argument(
        "--out",
        default="out/demo",
        help="directory for the run's telemetry and its figure (default out/demo)",
    )


def write_outputs(result: DemoResult, out: Path, run: Run) -> Path:
    """The live and offline telemetry and their figure (y_T against s, both runs) in ``out``;
    returns the figure."""
    from implementd.formats.figures import write_report
    from implementd.formats.telemetry import write_telemetry
    from implementd.sim.offline import write_result

    live_file, offline_file = out / "live.csv", out / "offline.csv"
    write_telemetry(
        live_file,
        result.live.rows,
        {
            "label": f"live {run.law.value} (daemon + simulator)",
            "law": run.law.value,
            "ts": run.implement.ts,
            "ty": run.implement.ty,
        },
    )
    offline = replace(result.offline, meta={**result.offline.meta, "label": "offline simulator"})
    write_result(offline_file, offline)  # with its law columns: implementd audit reads it
    figures = write_report([live_file, offline_file], out / "figures")
    return figures[0]


def run(args: argparse.Namespace) -> int:
    import asyncio
    import tempfile

    from implementd.io.daemon import new_event_loop
    from implementd.io.files import prepare_output_dir
    from implementd.sim.demo import run_demo, structlog_quiet

    structlog_quiet()
    out = prepare_output_dir(args.out, what="demo's output directory")
    scenario, run = pick_run(args.scenario, args.law)
    if args.slip_compensation:
        run = replace(run, slip_compensation=True)
    print(
        f"live demo: {scenario.name}, {run.law.value}, Ts={run.implement.ts:+.2f} m "
        f"Ty={run.implement.ty:+.2f} m at {args.speed} m/s: "
        f"the daemon at {scenario.control_rate:g} Hz, "
        f"GNSS at {scenario.sensors.gnss_rate:g} Hz over a pseudo-terminal, "
        f"CAN over python-can ({'ISOBUS guidance' if args.protocol == 'isobus' else 'DBC'})"
    )
    with (
        tempfile.TemporaryDirectory(prefix="implementd-demo-") as workdir,
        asyncio.Runner(loop_factory=new_event_loop) as runner,
    ):
        result = runner.run(
            run_demo(
                scenario,
                run,
                Path(workdir),
                speed=args.speed,
                progress=lambda text: print(f"  {text}"),
                protocol=args.protocol,
            )
        )
    live, offline = result.live_stats, result.offline_stats
    print(f"  stop: {result.live.stop_reason} after {result.live.duration:.1f} s")
    print(f"  {'|y_T| (m)':<34}{'median':>8}{'p95':>8}{'max':>8}")
    for label, stats in (
        ("live: daemon + simulator, real I/O", live),
        ("offline simulator, same scenario", offline),
    ):
        print(f"  {label:<34}{stats.median:>8.3f}{stats.p95:>8.3f}{stats.max:>8.3f}")
    d = result.daemon_stats
    print(
        f"  control loop: {d['ticks']} ticks, {d['overruns']} overruns, lateness p50 "
        f"{d['lateness_p50_ms']} ms, p99 {d['lateness_p99_ms']} ms, max {d['lateness_max_ms']} ms"
    )
    print(
        f"  set-points seen by the ECU: {result.live.setpoints_enabled} enabled, "
        f"{result.live.setpoints_disabled} disabled, {result.live.setpoints_rejected} rejected"
    )
    print(f"  faults while engaged: {', '.join(result.faults_seen) or 'none'}")
    figure = write_outputs(result, out, run)
    print(f"  figure (y_T against s, live and offline): {figure}")
    print(f"  telemetry: {out / 'live.csv'}, {out / 'offline.csv'}")
    ok = (
        result.engaged_after is not None
        and result.live.stop_reason == "path end"
        and live.max <= offline.max * 1.5 + 0.05
    )
    print(
        "  outcome: "
        + ("OK, the implement followed the path as in the offline simulation" if ok else "FAILED")
    )
    return 0 if ok else 1
