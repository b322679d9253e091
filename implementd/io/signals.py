"""The signals the daemon neither stops nor reloads on, kept apart from :mod:`implementd.io.daemon`
so that the entry point can ignore them before it imports anything heavy."""

from __future__ import annotations

import signal

__all__ = ["IGNORED_SIGNALS", "signal_name"]

# Signals whose default action terminates the process and which nothing sends a daemon on
# purpose (logrotate-style "reopen" signals, stray timers, a mistyped kill): logged, never fatal.
# Stop signals (SIGTERM, SIGINT, SIGQUIT) and SIGHUP (reload) have their own handlers.
IGNORED_SIGNALS: tuple[signal.Signals | int, ...] = (
    signal.SIGUSR1,
    signal.SIGUSR2,
    signal.SIGALRM,
    signal.SIGVTALRM,
    signal.SIGPROF,
    signal.SIGIO,
    signal.SIGPWR,
    *range(signal.SIGRTMIN, signal.SIGRTMAX + 1),
)


def signal_name(signum: int) -> str:
    """``SIGUSR1``; ``SIGRTMIN+3`` for a real-time signal (they have no names of their own)."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"SIGRTMIN+{signum - signal.SIGRTMIN}"
