"""The ``implementd`` command line: one entry point, one module per subcommand.

Each module in :data:`SUBCOMMANDS` (cantools' ``subparsers`` layout) has
``add_subparser(subparsers)``, which registers its arguments and sets ``handler``, and imports
what its job needs (numpy, scipy, matplotlib, the daemon) only inside its handler: building the
parser costs little, so ``implementd --help``, ``implementd ctl ...`` and ``implementd gnss
decode`` start at once (tests/test_cli_imports.py checks which modules they load).

Errors the user can fix (a bad file, a bad key) print one line naming the problem and exit 2;
nothing here prints a traceback for bad input.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from implementd.errors import ImplementdError

# In the order ``implementd --help`` lists them.
SUBCOMMANDS: tuple[str, ...] = (
    "run",
    "ctl",
    "check_config",
    "record",
    "gnss",
    "sim",
    "demo",
    "report",
    "audit",
    "paper",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="implementd", description="Steering daemon for agricultural robots, and its tools."
    )
    subparsers = parser.add_subparsers(dest="command", required=True)
    for name in SUBCOMMANDS:
        importlib.import_module(f"implementd.cli.{name}").add_subparser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result: int = args.handler(args)
    except ImplementdError as err:
        print(f"implementd: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return result


if __name__ == "__main__":
    sys.exit(main())
