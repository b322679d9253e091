"""Logging set-up, called once by the entry point (never by library modules).

Under systemd (stdout not a terminal, or ``JOURNAL_STREAM`` set) every event is one JSON line
on stdout, which journald keeps; on a terminal it is rendered for people. Library modules only
``structlog.get_logger(__name__)``. Transitions and faults are logged at their level, a
periodic summary at info; nothing is logged per tick at info.
"""

from __future__ import annotations

import logging
import os
import sys

import structlog

from implementd.formats.config import LOG_LEVELS


class LogLevel:
    """The level below which events are dropped, a processor of the chain; :meth:`set` switches
    it at run time (a SIGHUP reload of ``[logging] level``) without configuring structlog again:
    the daemon's loggers are cached on first use and would not see a new configuration."""

    def __init__(self, name: str) -> None:
        self._threshold = 0
        self.name = ""
        self.set(name)

    def set(self, name: str) -> None:
        if name not in LOG_LEVELS:
            raise ValueError(f"log level must be one of {', '.join(LOG_LEVELS)}, got {name!r}")
        self.name = name
        self._threshold = logging.getLevelNamesMapping()[name.upper()]

    def __call__(
        self, logger: object, method_name: str, event_dict: structlog.typing.EventDict
    ) -> structlog.typing.EventDict:
        # after add_log_level: "warn" is "warning", "exception" is "error"
        level = logging.getLevelNamesMapping().get(str(event_dict.get("level", "")).upper(), 0)
        if level < self._threshold:
            raise structlog.DropEvent
        return event_dict


def configure_logging(*, json: bool | None = None, level: str = "info") -> LogLevel:
    """Configure structlog for this process; ``json=None`` picks JSON unless stdout is a tty.

    Returns the level switch (the entry point may change the level later, e.g. on SIGHUP)."""
    switch = LogLevel(level)
    if json is None:
        json = bool(os.environ.get("JOURNAL_STREAM")) or not sys.stdout.isatty()
    renderer: structlog.typing.Processor = (
        structlog.processors.JSONRenderer()
        if json
        else structlog.dev.ConsoleRenderer(colors=sys.stdout.isatty())
    )
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            switch,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.StackInfoRenderer(),
            structlog.processors.format_exc_info,
            renderer,
        ],
        # debug and up reach the chain; the switch above drops what is below its level
        wrapper_class=structlog.make_filtering_bound_logger(logging.DEBUG),
        logger_factory=structlog.PrintLoggerFactory(file=sys.stdout),
        cache_logger_on_first_use=True,
    )
    return switch
