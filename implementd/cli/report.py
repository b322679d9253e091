"""``implementd report FILE... -o DIR``: the paper's figures from telemetry files.

The figures (PNG) are drawn by :mod:`implementd.formats.figures` from simulated or recorded
telemetry; each file written is printed. ``-o`` is checked (created, written to) before any
file is read; a file with nothing to draw is an error (exit 2), rows left out of the figures
(an infinite value, a last line cut short) a warning on stderr.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", help="telemetry CSV files")
    parser.add_argument("-o", "--output", required=True, help="directory for the PNG figures")


def run(args: argparse.Namespace) -> int:
    import sys

    from implementd.formats.figures import write_report
    from implementd.io.files import prepare_output_dir

    prepare_output_dir(args.output, what="figure directory")
    for written in write_report(
        args.files,
        args.output,
        warn=lambda message: print(f"implementd report: warning: {message}", file=sys.stderr),
    ):
        print(written)
    return 0
