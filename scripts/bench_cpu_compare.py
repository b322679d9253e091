#!/usr/bin/env python3
"""The daemon's CPU at 100 Hz, before and after, in one sitting (issue 9: "at most half").

Runs ``scripts/bench_latency.py --rates 100 --variants select/fifo/freeze --load none`` (with
``--baseline`` unless ``--no-baseline``) alternately from a ``git archive`` of ``--before``
(default e268601, main before issue 9's work; each tree runs its own bench_latency.py, with
this interpreter and its installed dependencies) and from this working tree, ``--pairs`` times
(A B A B ...), so that both meet the machine's load alike. Prints each run's daemon CPU (the
process's user+system time minus the benchmark's frame-generator thread, per cent of one core;
the event-loop and CAN Notifier threads alone in brackets), then the medians and their ratio
against the target (after / before <= 0.5). ``--hold-ticks N`` passes the experiment of that
name to the after runs only (bench_latency: the connection's tick runs every Nth period once
engaged): the ratio then says what a nearly free tick would give, and no verdict is printed.

Usage (from the repository, with .venv active; about 2.5 min a run with the baseline)::

    python scripts/bench_cpu_compare.py                 # 3 pairs against e268601
    python scripts/bench_cpu_compare.py --pairs 1 --duration 20 --no-baseline   # a quick look
    python scripts/bench_cpu_compare.py --no-baseline --hold-ticks 100   # a nearly free tick
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
COMMAND = ["--rates", "100", "--variants", "select/fifo/freeze", "--load", "none"]


def unpack(rev: str, into: Path) -> Path:
    """A clean tree of ``rev`` (git archive), independent of this worktree's state."""
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", rev],
        check=True,
        capture_output=True,
    ).stdout
    tar = into / "tree.tar"
    tar.write_bytes(archive)
    tree = into / f"tree-{rev}"
    with tarfile.open(tar) as t:
        t.extractall(tree, filter="data")
    return tree


def one_run(tree: Path, args: argparse.Namespace, out: Path, extra: list[str]) -> dict[str, float]:
    cmd = [sys.executable, str(tree / "scripts" / "bench_latency.py"), *COMMAND, *extra]
    cmd += ["--duration", str(args.duration), "--json", str(out)]
    if args.baseline:
        cmd.append("--baseline")
    subprocess.run(cmd, check=True, cwd=tree, stdout=subprocess.DEVNULL)
    runs = [r for r in json.loads(out.read_text(encoding="utf-8")) if "cpu_percent" in r]
    cpu = runs[-1]["cpu_percent"]
    cpu["load_start"] = float(runs[-1]["load_average"][0].split()[0])
    return {k: float(v) for k, v in cpu.items()}


def describe(cpu: dict[str, float]) -> str:
    return (
        f"{cpu['daemon']:6.2f} % (loop {cpu['main']:5.2f}, notifier {cpu['notifier']:4.2f}; "
        f"load {cpu['load_start']:.1f}, CPUs {cpu['machine_busy']:.0f} % busy)"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", default="e268601", help="git revision measured as before")
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--duration", type=float, default=60.0, help="s measured per run")
    parser.add_argument("--no-baseline", dest="baseline", action="store_false")
    parser.add_argument(
        "--hold-ticks",
        type=int,
        default=1,
        metavar="N",
        help="experiment for the after runs: the tick runs every Nth period once engaged",
    )
    args = parser.parse_args()
    if args.hold_ticks < 1:
        parser.error(f"--hold-ticks: expected a whole number >= 1, got {args.hold_ticks}")
    held = ["--hold-ticks", str(args.hold_ticks)] if args.hold_ticks > 1 else []
    head = subprocess.run(
        ["git", "-C", str(ROOT), "describe", "--always", "--dirty"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    print(
        f"bench_cpu_compare: before = {args.before} (git archive), after = {ROOT} ({head}); "
        f"{os.cpu_count()} cores, load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}"
    )
    print("  bench_latency.py " + " ".join(COMMAND) + (" --baseline" if args.baseline else ""))
    if held:
        print("  after runs: " + " ".join(held) + " (an experiment: the ratio is not the target's)")
    before: list[float] = []
    after: list[float] = []
    with tempfile.TemporaryDirectory(prefix="bench-cpu-") as tmp:
        work = Path(tmp)
        old = unpack(args.before, work)
        for k in range(1, args.pairs + 1):
            runs: tuple[tuple[str, Path, list[float], list[str]], ...] = (
                ("before", old, before, []),
                ("after ", ROOT, after, held),
            )
            for label, tree, sink, extra in runs:
                cpu = one_run(tree, args, work / f"{label.strip()}-{k}.json", extra)
                sink.append(cpu["daemon"])
                print(f"  {time.strftime('%H:%M:%S')} pair {k} {label} {describe(cpu)}")
                sys.stdout.flush()
    b, a = statistics.median(before), statistics.median(after)
    ratio = a / b
    verdict = "ok" if ratio <= 0.5 else "MISSED"
    if held:
        verdict = f"not judged (after runs with --hold-ticks {args.hold_ticks})"
    print(
        f"daemon CPU at 100 Hz, median of {args.pairs}: before {b:.2f} %, after {a:.2f} % "
        f"of a core: after / before = {ratio:.2f} ({(ratio - 1) * 100:+.0f} %)  "
        f"target <= 0.50: {verdict}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
