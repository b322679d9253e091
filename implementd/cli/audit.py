"""``implementd audit FILE.csv``: recompute every logged command from its logged inputs.

Reads a telemetry file (the simulator's or the daemon's) with its law columns
(docs/telemetry.md), calls the law again on each row's logged inputs
(:mod:`implementd.core.audit`) and prints what was recomputed, then the largest discrepancy
last: 0 for a file nobody changed. Exit 1 when it exceeds ``--tolerance``, 2 (one line) for a
file that does not read.
"""

from __future__ import annotations

import argparse
import math

DEFAULT_TOLERANCE = 1e-9  # rad


def _tolerance(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"must be finite and >= 0, got {text}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="telemetry CSV file (simulator or daemon)")
    parser.add_argument(
        "--tolerance",
        type=_tolerance,
        default=DEFAULT_TOLERANCE,
        help=f"largest discrepancy accepted, rad (default {DEFAULT_TOLERANCE:g}); exit 1 above",
    )


def _counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{law} {n}" for law, n in sorted(counts.items()))


def run(args: argparse.Namespace) -> int:
    from implementd.core.audit import NOT_RECOMPUTABLE
    from implementd.core.laws import LawName
    from implementd.formats.audit import audit_file

    tally, telemetry = audit_file(args.file, args.tolerance)
    recomputed = sum(tally.recomputed.values())
    print(
        f"{args.file}: {tally.rows} rows: {recomputed} law evaluations recomputed"
        + (f" ({_counts(tally.recomputed)})" if recomputed else "")
        + f", {tally.without_law} rows without one"
    )
    for law, count in sorted(tally.not_recomputed.items()):
        print(f"{law}: {count} rows not recomputed: {NOT_RECOMPUTABLE[LawName(law)]}")
    if tally.sent_checked:
        print(f"delta_cmd compared with law_angle on {tally.sent_checked} rows")
    if tally.supervisor_checked:
        print(
            f"mode, fault, command_kind and delta_cmd checked against the supervisor's "
            f"contract on {tally.supervisor_checked} rows"
        )
    elif tally.rows:
        print("no mode/fault columns (a file written before they were logged): not checked")
    changes = telemetry.meta.get("changes", [])
    if "settings" in telemetry.meta:
        print(
            f"sidecar: the settings at the start and {len(changes)} run-time changes, "
            "compared with every row's"
        )
    if telemetry.partial_line:
        print("an unterminated last line was not audited (a write cut short)")
    worst = tally.worst
    if tally.over_tolerance:
        print(f"{tally.over_tolerance} rows over the tolerance {args.tolerance:g} rad")
    if worst.discrepancy == 0.0:
        print("largest discrepancy: 0 rad")
        return 0
    print(
        f"largest discrepancy: {worst.discrepancy:.3g} rad at line {worst.line} "
        f"(t {worst.t:.4f} s): {worst.detail}"
    )
    return 1 if worst.discrepancy > args.tolerance else 0
