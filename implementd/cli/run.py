"""``implementd run --config FILE``: the steering daemon, as systemd starts it.

Logging is configured once, here at the entry point (structlog; JSON lines off a terminal).
The configuration is loaded before anything is opened: a bad key fails the start with one line
naming it (exit 2). Then the single-instance lock (:mod:`implementd.io.instance_lock`) is taken,
before any device is opened: a second daemon on the same control socket (or, without one, the
same configuration file) exits 2 with one line naming the other's PID and the lock. SIGHUP is
ignored until the daemon's loop handles it (a reload; it never stops the daemon), so one that
arrives during start-up cannot kill it; so are the other signals that would kill it by default
(SIGUSR1/2, SIGALRM, ...; the daemon logs and ignores them). A telemetry or state file that
names a directory fails the start as a configuration error (exit 2), before the lock. Exit
status 1 when a daemon task failed, 0 after a clean stop (SIGTERM, SIGINT, SIGQUIT).
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from implementd.formats.config import DaemonConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="daemon configuration TOML")
    parser.add_argument(
        "--log-level",
        choices=("debug", "info", "warning", "error"),
        help="overrides [logging] level, also across reloads (default: the file's, else info)",
    )
    logs = parser.add_mutually_exclusive_group()
    logs.add_argument(
        "--json-logs", action="store_true", default=None, help="JSON log lines (default off a tty)"
    )
    logs.add_argument(
        "--console-logs", action="store_false", dest="json_logs", help="human-readable logs"
    )


def run(args: argparse.Namespace) -> int:
    import asyncio
    import contextlib
    import signal

    # Not the default action (terminate) while starting: the loop's handlers reload (SIGHUP) or
    # log (the others); a signal that arrives before them must not kill a starting daemon.
    from implementd.io.signals import IGNORED_SIGNALS

    for signum in (signal.SIGHUP, *IGNORED_SIGNALS):
        signal.signal(signum, signal.SIG_IGN)

    from implementd.formats.config import load_config
    from implementd.io.daemon import Daemon, new_event_loop
    from implementd.io.instance_lock import InstanceLock, lock_file_for
    from implementd.io.sd_notify import SdNotifier
    from implementd.logs import configure_logging

    level = configure_logging(json=args.json_logs, level=args.log_level or "info")
    config = load_config(args.config)

    def apply_level(config: DaemonConfig) -> None:
        if args.log_level is None:
            level.set(config.log_level or "info")

    apply_level(config)
    _refuse_directories_as_files(config)
    lock = lock_file_for(config)
    with (
        InstanceLock.acquire(*lock) if lock is not None else contextlib.nullcontext(),
        SdNotifier.from_environment() as notifier,
        asyncio.Runner(loop_factory=new_event_loop) as runner,
    ):
        daemon = Daemon(config, notifier=notifier)
        daemon.on_reload(apply_level)
        runner.run(daemon.run(install_signal_handlers=True))
    return 1 if daemon.failed_task is not None else 0


def _refuse_directories_as_files(config: DaemonConfig) -> None:
    """A telemetry or state file that names a directory fails the start (exit 2), as check-config
    FAILs it: the telemetry rotation would rename the directory away (``dir`` -> ``dir.1``) and
    write its rows in its place, and no state write could ever land there."""
    from implementd.errors import ConfigError

    for key, file in (("telemetry.file", config.telemetry.file), ("state.file", config.state_file)):
        if file is not None and file.is_dir():
            raise ConfigError(key, f"{file}: is a directory, not a file")
