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


def configure_logging(*, json: bool | None = None, level: str = "info") -> None:
    """Configure structlog for this process; ``json=None`` picks JSON unless stdout is a tty."""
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
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.StackInfoRenderer(),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(
            logging.getLevelNamesMapping()[level.upper()]
        ),
        logger_factory=structlog.PrintLoggerFactory(file=sys.stdout),
        cache_logger_on_first_use=True,
    )
