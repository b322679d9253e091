"""Durability of directory entries: the one fsync the state file and the telemetry writer share.

Kept apart from :mod:`implementd.io.files` (path loading, which imports numpy and scipy) so
that what only needs the fsync does not import them.
"""

from __future__ import annotations

import os

__all__ = ["fsync_directory"]


def fsync_directory(directory: str | os.PathLike[str]) -> None:
    """Make the entries of ``directory`` durable (a file created or renamed in it: without
    this, a power cut may bring back the old entry). Blocks on the disk; raises OSError."""
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
