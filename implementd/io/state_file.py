"""The state file on disk: an atomic write (temp file, fsync, rename) and a read that never raises.

Crash safety: :meth:`StateStore.save` writes a temporary file in the same directory
(``<name>.tmp``), fsyncs it, renames it over the target (atomic on POSIX) and fsyncs the
directory, so the target is always either the previous complete file or the new complete file.
A temporary file left behind by a crash is never read. :meth:`StateStore.load` treats anything
it cannot fully validate (truncated, corrupt, unknown format or version, a value out of range,
not a regular file) as absent: it reports why (``problem`` and one warning log line) and returns
None, so the daemon starts from its configuration instead of crashing.

Both block on the disk (fsync takes milliseconds to seconds): the daemon saves from a worker
thread (:mod:`implementd.io.effects`), never on its event loop; it loads once, before the loop
runs. The format is :mod:`implementd.formats.state`.
"""

from __future__ import annotations

import contextlib
import os
import stat
from pathlib import Path

import structlog
from structlog.typing import FilteringBoundLogger

from implementd.formats.state import MAX_STATE_BYTES, PersistedState, state_from_json, state_to_json
from implementd.io.durable import fsync_directory

__all__ = ["StateStore"]


class StateStore:
    """One state file; :meth:`load` never raises for bad content, :meth:`save` is atomic."""

    def __init__(self, path: str | Path, *, logger: FilteringBoundLogger | None = None) -> None:
        self.path = Path(path)
        self.temp_path = self.path.with_name(self.path.name + ".tmp")
        self.problem: str | None = None
        self._log: FilteringBoundLogger = logger or structlog.get_logger(__name__)

    def load(self) -> PersistedState | None:
        """The saved state, or None when there is none or it cannot be trusted (see ``problem``)."""
        self.problem = None
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
        except FileNotFoundError:
            return None  # first start: nothing to report
        except OSError as err:
            return self._ignore(f"cannot be read: {err.strerror or err}")
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):  # a FIFO or device would block or never end
                return self._ignore("not a regular file")
            raw = b""
            while len(raw) <= MAX_STATE_BYTES:
                chunk = os.read(fd, MAX_STATE_BYTES + 1 - len(raw))
                if not chunk:
                    break
                raw += chunk
        except OSError as err:
            return self._ignore(f"cannot be read: {err.strerror or err}")
        finally:
            os.close(fd)
        if len(raw) > MAX_STATE_BYTES:
            return self._ignore(f"larger than {MAX_STATE_BYTES} bytes")
        try:
            return state_from_json(raw.decode("utf-8"))
        except UnicodeDecodeError:
            return self._ignore("not UTF-8 text")
        except ValueError as err:  # ConfigError/GeometryError, and LawName(...) on a bad name
            return self._ignore(str(err))

    def _ignore(self, reason: str) -> PersistedState | None:
        self.problem = f"{self.path}: {reason}"
        self._log.warning("state_ignored", file=str(self.path), reason=reason)
        return None

    def save(self, state: PersistedState) -> None:
        """Write atomically (temp file, fsync, rename, fsync dir); raises OSError on failure."""
        data = state_to_json(state).encode("utf-8")
        fd = os.open(self.temp_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
        try:
            view = memoryview(data)
            while view:
                written = os.write(fd, view)
                view = view[written:]
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            _unlink_quietly(self.temp_path)
            raise
        os.close(fd)
        try:
            os.replace(self.temp_path, self.path)
        except BaseException:
            _unlink_quietly(self.temp_path)
            raise
        fsync_directory(self.path.parent)  # the rename itself


def _unlink_quietly(path: Path) -> None:
    with contextlib.suppress(OSError):
        path.unlink()
