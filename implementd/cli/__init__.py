"""The ``implementd`` command line: one entry point, one module per subcommand.

Each module in :data:`SUBCOMMANDS` (cantools' ``subparsers`` layout) has
``add_subparser(subparsers)``, which registers its arguments and sets ``handler``, and imports
what its job needs (numpy, scipy, matplotlib, the daemon) only inside its handler: building the
parser costs little, so ``implementd --help``, ``implementd ctl ...`` and ``implementd gnss
decode`` start at once (tests/test_cli_imports.py checks which modules they load).

Errors the user can fix (a bad file, a bad key, an output that cannot be written) print one
line naming the problem and exit 2; nothing here prints a traceback for bad input. A closed
pipe on stdout (``implementd ctl status | head -1``) ends the command quietly with 141, the
status a shell reports for a process ended by SIGPIPE (Python's recipe: flush inside the
``try``, then point stdout at /dev/null so the interpreter's last flush does not fail again).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
from collections.abc import Sequence

from implementd.errors import ImplementdError

EXIT_USAGE = 2
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE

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
        sys.stdout.flush()
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except ImplementdError as err:
        print(f"implementd: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as err:  # a file or device the user named; the cause is in the message
        where = f"{err.filename}: " if err.filename is not None else ""
        print(f"implementd: error: {where}{err.strerror or err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    return result


def _silence_stdout() -> None:
    """stdout to /dev/null: the reader has gone, and the interpreter flushes stdout at exit."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


if __name__ == "__main__":
    sys.exit(main())
