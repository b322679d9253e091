"""The ``implementd`` command line: one entry point, one module per subcommand.

Each subcommand in :data:`SUBCOMMANDS` has its module (``check-config``: ``check_config.py``)
with ``add_arguments(parser)`` and the handler ``run(args) -> int``; :func:`build_parser`
registers them all the same way (cantools' modules each repeat that registration in their own
``add_subparser``). A module imports what its job needs (numpy, scipy, matplotlib, the daemon)
only inside ``run``: building the parser costs little, so ``implementd --help``, ``implementd
ctl ...`` and ``implementd gnss decode`` start at once (tests/test_cli_imports.py checks which
modules they load).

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
from typing import NamedTuple

from implementd.errors import ImplementdError

EXIT_USAGE = 2
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE


class Subcommand(NamedTuple):
    name: str  # as typed after ``implementd``; its module is the name with "_" for "-"
    help: str  # its line in ``implementd --help``


# In the order ``implementd --help`` lists them.
SUBCOMMANDS: tuple[Subcommand, ...] = (
    Subcommand("run", "run the steering daemon"),
    Subcommand("ctl", "control a running daemon over its socket"),
    Subcommand("check-config", "validate a daemon configuration without starting it"),
    Subcommand("record", "record the driven path as a path CSV (teach and repeat)"),
    Subcommand("gnss", "GNSS tools"),
    Subcommand("sim", "run a scenario in the offline simulator"),
    Subcommand("demo", "the live demo: daemon + simulator over a pty and CAN, one process"),
    Subcommand("report", "draw the paper's figures from telemetry CSV files"),
    Subcommand("audit", "recompute every command in a telemetry file from its logged inputs"),
    Subcommand("paper", "reproduce the paper's experiments in the simulator"),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="implementd", description="Steering daemon for agricultural robots, and its tools."
    )
    subparsers = parser.add_subparsers(dest="command", required=True)
    for command in SUBCOMMANDS:
        module = importlib.import_module(f"implementd.cli.{command.name.replace('-', '_')}")
        subparser = subparsers.add_parser(command.name, help=command.help)
        module.add_arguments(subparser)
        subparser.set_defaults(handler=module.run)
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
