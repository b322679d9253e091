"""``implementd record OUT.csv``: record the path a person drives, for teach and repeat.

The recording itself is :func:`implementd.io.record.record` (the GNSS receiver read as the
daemon reads it, each kept point appended and flushed at once). Exit status: 0 when OUT holds a
path that loads, 1 when nothing usable was recorded, 2 for a bad configuration or OUT already
existing.
"""

from __future__ import annotations

import argparse
import math
import sys

from implementd.errors import ConfigError, ImplementdError

DEFAULT_CONFIG = "/etc/implementd/implementd.toml"
EXIT_OK, EXIT_NOTHING, EXIT_USAGE = 0, 1, 2
# The values of implementd.core.recorder.RecordPoint, which imports numpy (through geodesy):
# spelled out so that registering this subcommand stays cheap (tests/test_cli_imports.py checks
# that the two agree).
POINT_CHOICES: tuple[str, ...] = ("rear-axle", "tool")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", help="path CSV to write (lat,lon,height, WGS84)")
    parser.add_argument(
        "--config", default=DEFAULT_CONFIG, help=f"daemon configuration (default {DEFAULT_CONFIG})"
    )
    parser.add_argument(
        "--point",
        choices=POINT_CHOICES,
        default=POINT_CHOICES[0],
        help="record the rear-axle midpoint O (default) or the configured implement point T",
    )
    parser.add_argument(
        "--spacing", type=float, default=0.1, help="keep a point every SPACING m (default 0.1)"
    )
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--port", help="serial port instead of the configuration's [gnss] port")
    parser.add_argument("--force", action="store_true", help="overwrite OUT if it exists")


def run(args: argparse.Namespace) -> int:
    """The ``implementd record`` command; exit status as in the module docstring."""
    import asyncio
    from pathlib import Path

    from implementd.core.recorder import RecordPoint
    from implementd.formats.config import load_config
    from implementd.io.record import record

    try:
        config = load_config(args.config)
        point = RecordPoint(args.point)
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0.0):
            raise ConfigError("--duration", f"must be > 0 s, got {args.duration}")
        summary = asyncio.run(
            record(
                config,
                Path(args.out),
                point=point,
                spacing=args.spacing,
                duration=args.duration,
                port=args.port,
                force=args.force,
            )
        )
    except FileExistsError:  # created between the check and the open
        print(f"implementd: error: {args.out}: exists (use --force to overwrite)", file=sys.stderr)
        return EXIT_USAGE
    except (ImplementdError, OSError) as err:
        print(f"implementd: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_OK if summary.loaded else EXIT_NOTHING
