"""The single-instance lock of ``implementd run``: taken before any device is opened.

Two daemons on one configuration must not both open the CAN adapter: an slcan port opened
twice splits its byte stream between the two readers (the first daemon's CAN receive breaks),
and a second SocketCAN socket doubles every set-point. The control socket's own probe comes
too late for that (the daemon used to open CAN first), and probe-then-bind is a race between
two starts. So the entry point takes an exclusive, non-blocking ``flock`` on a lock file first
and holds it for the life of the process; the kernel drops it when the process ends however it
ends (kill -9 included), so a stale lock file is never a problem and is never removed (removing
a lock file that someone may be about to lock is itself a race).

Which file: ``<control socket>.lock`` next to the control socket (``/run/implementd/``, the
``RuntimeDirectory=`` that systemd creates; the only place shared by every instance on one
socket), or, with the control socket disabled, the configuration file itself (locked through a
read-only descriptor, never written). The holder writes its PID into a lock file of its own, so
the refusal names the other instance. The descriptor is ``O_CLOEXEC``: the daemon's path-load
child processes (``python -m``) do not inherit it.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path

from implementd.errors import ConfigError, InstanceLockedError
from implementd.formats.config import DaemonConfig

__all__ = ["InstanceLock", "lock_file_for"]


def lock_file_for(config: DaemonConfig) -> tuple[Path, bool] | None:
    """The lock file for ``config`` and whether it is the daemon's own (written) one, or None
    when there is nothing to lock on (no control socket and a configuration not read from a
    file: embedded use)."""
    socket = config.control_socket.socket
    if str(socket) not in ("", "."):
        return socket.with_name(socket.name + ".lock"), True
    if config.source is not None:
        return config.source, False
    return None


class InstanceLock:
    """An exclusive ``flock`` held until :meth:`release` (or the end of the process)."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self._fd: int | None = fd

    @classmethod
    def acquire(cls, path: Path, own: bool = True) -> InstanceLock:
        """Lock ``path``; raises :class:`InstanceLockedError` naming the holder if it is taken,
        :class:`ConfigError` (``control.socket``) if the file cannot be opened."""
        if not path.parent.is_dir():
            raise ConfigError("control.socket", f"directory {path.parent} does not exist")
        flags = os.O_CLOEXEC | os.O_NOFOLLOW | (os.O_RDWR | os.O_CREAT if own else os.O_RDONLY)
        try:
            fd = os.open(path, flags, 0o640)
        except OSError as err:
            raise ConfigError(
                "control.socket", f"cannot open the single-instance lock {path}: {err.strerror}"
            ) from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            holder = _holder(fd) if own else None
            os.close(fd)
            who = f"another implementd (pid {holder})" if holder else "another implementd"
            raise InstanceLockedError(
                f"{who} holds the single-instance lock {path}; refusing to start "
                "(no device was opened)"
            ) from err
        except OSError as err:
            os.close(fd)
            raise ConfigError("control.socket", f"cannot lock {path}: {err.strerror}") from err
        if own:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return cls(path, fd)

    def release(self) -> None:
        """Unlock and close. Idempotent; the file stays (see the module doc)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)  # closing the only descriptor drops the flock

    def __enter__(self) -> InstanceLock:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.release()


def _holder(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None
