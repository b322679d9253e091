"""systemd service notification (sd_notify(3)): readiness, status, watchdog, stopping.

Theory of operation
-------------------
Under ``Type=notify`` the service manager passes ``NOTIFY_SOCKET`` in the environment: an
``AF_UNIX`` datagram socket, named either by an absolute path (``/run/systemd/notify``) or, when
it starts with ``@``, by a name in the Linux abstract namespace (the ``@`` stands for a leading
NUL byte). A notification is **one datagram** whose payload is newline-separated ``KEY=VALUE``
assignments; the manager attributes it to the unit by the sender's credentials (the kernel
attaches them because the manager's socket has ``SO_PASSCRED``), so it must come from the main
PID (``NotifyAccess=main``, the default for ``Type=notify``). Threads of this process share its
PID. Assignments used here:

* ``READY=1``: start-up finished; until then ``systemctl start`` waits (``TimeoutStartSec=``).
* ``STATUS=<one line>``: shown by ``systemctl status``.
* ``WATCHDOG=1``: keep-alive. The watchdog is on for *this* process when ``WATCHDOG_USEC`` is a
  positive integer (microseconds) and ``WATCHDOG_PID`` is unset or equals our PID (the rule of
  sd_watchdog_enabled(3): a child that inherited the variables must not ping for its parent).
  The manager recommends a keep-alive every half of ``WATCHDOG_USEC``; that half is
  :func:`watchdog_interval`. :meth:`SdNotifier.watchdog_tick` paces the pings to it, so the
  control loop can call it every tick and a hung loop stops them: after ``WatchdogSec=`` the
  manager kills the service (``WatchdogSignal=``, SIGABRT) and ``Restart=`` restarts it.
* ``STOPPING=1``: shutdown has begun (SIGTERM handled, disabled set-points going out).
* ``RELOADING=1`` with ``MONOTONIC_USEC=``: a reload (SIGHUP) has begun; the ``READY=1`` that
  follows ends it (sd_notify(3); systemd >= 253 wants the CLOCK_MONOTONIC stamp with it).

Behaviour: a no-op (every call returns False, nothing is logged per call) when
``NOTIFY_SOCKET`` is unset; likewise, after one warning, when it names something unsupported:
a relative path, a path longer than ``sun_path`` allows, or systemd 254's ``vsock:`` addresses
(those are for a guest notifying its host, never what a unit on this machine is given). The
socket is non-blocking and created once; each message goes out with ``sendto`` to the address,
resolved anew every time, so a manager that re-created its socket (``daemon-reexec``) is reached
again without reconnecting. Nothing raises into the caller: a failed send (``ENOENT`` or
``ECONNREFUSED``: the manager's socket went away; ``EAGAIN``: its queue is full, the message is
dropped rather than blocking the control loop) is counted and logged at warning on the 1st, 2nd,
4th, 8th... failure of a streak, with one info line when sends work again. Values are sanitised:
a newline in a ``STATUS`` text would start a new assignment (``READY=1`` smuggled in a mode
name), so CR/LF become spaces and NUL is dropped.

No clock is read here: :meth:`SdNotifier.watchdog_tick` takes ``now`` (monotonic seconds) from
the caller. Not thread-safe: call it from the event loop's thread only.

Why not a library: ``sdnotify`` (PyPI) had its last release in 2017 and swallows every error
without a count; ``systemd-python`` and ``cysystemd`` wrap libsystemd and need its headers and a
C toolchain to build (neither is among the project's dependencies); the small pure-Python
packages (``sd-notify``, ``systemd-watchdog``) are single-maintainer projects whose pacing and
error handling would still need wrapping to fit a control loop. Any of them would be a new
dependency for what sd_notify(3) documents as one ``sendto`` per message, so it is implemented
here.
"""

from __future__ import annotations

import errno
import os
import re
import socket
from collections.abc import Mapping
from dataclasses import dataclass, replace

import structlog
from structlog.typing import FilteringBoundLogger

__all__ = [
    "NotifyStats",
    "SdNotifier",
    "parse_notify_socket",
    "watchdog_interval",
    "watchdog_timeout",
]

# sockaddr_un.sun_path is 108 bytes on Linux: a path needs its terminating NUL, an abstract name
# its leading one.
_SUN_PATH_MAX = 108
_KEY = re.compile(r"[A-Z_][A-Z0-9_]*\Z")
# After a failed keep-alive, retry this fraction of the interval later rather than a whole
# interval: one lost datagram must not leave the next attempt right at the manager's deadline.
_RETRY_FRACTION = 0.25


@dataclass(frozen=True, slots=True)
class NotifyStats:
    """Counters since construction; ``last_error`` describes the most recent failure.

    Immutable: the notifier replaces its value on each change (a datagram sent or failed, an
    assignment rejected, a keep-alive), so :attr:`SdNotifier.stats` hands out the current one.
    """

    sent: int = 0
    failed: int = 0
    rejected: int = 0
    watchdog_pings: int = 0
    last_error: str | None = None


class _UnsupportedAddressError(ValueError):
    pass


def _parse_address(value: str) -> bytes:
    if value.startswith("@"):
        name = os.fsencode(value[1:])
        if not name:
            raise _UnsupportedAddressError("an empty abstract socket name")
        address = b"\0" + name
        if len(address) > _SUN_PATH_MAX:
            raise _UnsupportedAddressError(
                f"an abstract name longer than {_SUN_PATH_MAX - 1} bytes"
            )
        return address
    if value.startswith("/"):
        path = os.fsencode(value)
        if len(path) >= _SUN_PATH_MAX:
            raise _UnsupportedAddressError(f"a socket path longer than {_SUN_PATH_MAX - 1} bytes")
        if b"\0" in path:
            raise _UnsupportedAddressError("a socket path containing NUL")
        return path
    if value.startswith("vsock"):
        raise _UnsupportedAddressError("an AF_VSOCK address (not supported)")
    raise _UnsupportedAddressError("neither an absolute path nor an @abstract name")


def parse_notify_socket(value: str | None) -> bytes | None:
    """``sendto`` address for a ``NOTIFY_SOCKET`` value; None when unset, empty or unsupported.

    An absolute path is returned as its bytes; ``@name`` as ``b"\\0name"`` (abstract namespace).
    """
    if not value:
        return None
    try:
        return _parse_address(value)
    except _UnsupportedAddressError:
        return None


def _watchdog_usec(environ: Mapping[str, str], pid: int) -> int | None:
    raw = environ.get("WATCHDOG_USEC")
    if raw is None:
        return None
    owner = environ.get("WATCHDOG_PID")
    if owner is not None:
        try:
            owner_pid = int(owner.strip(), 10)
        except ValueError:
            return None
        if owner_pid != pid:
            return None
    try:
        usec = int(raw.strip(), 10)
    except ValueError:
        return None
    # systemd never passes 0 or "infinity" (UINT64_MAX); both mean "no watchdog".
    if usec <= 0 or usec >= 2**64 - 1:
        return None
    return usec


def watchdog_timeout(
    environ: Mapping[str, str] | None = None, *, pid: int | None = None
) -> float | None:
    """``WATCHDOG_USEC`` in seconds if the watchdog is on for ``pid`` (default: this process)."""
    usec = _watchdog_usec(
        os.environ if environ is None else environ, os.getpid() if pid is None else pid
    )
    return None if usec is None else usec / 1e6


def watchdog_interval(
    environ: Mapping[str, str] | None = None, *, pid: int | None = None
) -> float | None:
    """Keep-alive period in seconds (half of ``WATCHDOG_USEC``), or None if the watchdog is off.

    Off when ``WATCHDOG_USEC`` is unset or not a positive integer, or when ``WATCHDOG_PID`` is
    set to anything but ``pid`` (default: this process).
    """
    timeout = watchdog_timeout(environ, pid=pid)
    return None if timeout is None else timeout / 2.0


def _clean_value(text: str) -> str:
    return text.replace("\r\n", " ").replace("\n", " ").replace("\r", " ").replace("\0", "")


def _describe(err: BaseException) -> str:
    if isinstance(err, OSError) and err.errno is not None:
        name = errno.errorcode.get(err.errno, str(err.errno))
        return f"{name}: {err.strerror}"
    return f"{type(err).__name__}: {err}"


class SdNotifier:
    """Sends sd_notify(3) messages; every method is a no-op returning False when disabled.

    Build it with :meth:`from_environment` (the daemon) or directly with an address from
    :func:`parse_notify_socket` (tests). ``watchdog_usec`` None disables the keep-alive.
    """

    def __init__(
        self,
        address: bytes | None,
        *,
        watchdog_usec: int | None = None,
        logger: FilteringBoundLogger | None = None,
    ) -> None:
        self._address = address
        self._log: FilteringBoundLogger = logger or structlog.get_logger(__name__)
        self._interval = (
            watchdog_usec / 2e6 if address is not None and watchdog_usec is not None else None
        )
        self._timeout = watchdog_usec / 1e6 if watchdog_usec is not None else None
        self._sock: socket.socket | None = None
        self._closed = False
        self._next_ping: float | None = None
        self._last_status: str | None = None
        self._stats = NotifyStats()
        self._streak = 0  # consecutive failed sends

    @classmethod
    def from_environment(
        cls,
        environ: Mapping[str, str] | None = None,
        *,
        pid: int | None = None,
        logger: FilteringBoundLogger | None = None,
    ) -> SdNotifier:
        """Read ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` (default: os.environ).

        The environment is only read, never changed.
        """
        env = os.environ if environ is None else environ
        log: FilteringBoundLogger = logger or structlog.get_logger(__name__)
        value = env.get("NOTIFY_SOCKET")
        address: bytes | None = None
        if value:
            try:
                address = _parse_address(value)
            except _UnsupportedAddressError as err:
                log.warning("sd_notify_socket_unsupported", notify_socket=value, reason=str(err))
        usec = _watchdog_usec(env, os.getpid() if pid is None else pid)
        if "WATCHDOG_USEC" in env and usec is None:
            log.info(
                "sd_notify_watchdog_off",
                watchdog_usec=env.get("WATCHDOG_USEC"),
                watchdog_pid=env.get("WATCHDOG_PID"),
            )
        notifier = cls(address, watchdog_usec=usec, logger=log)
        if address is not None:
            log.debug(
                "sd_notify_enabled",
                notify_socket=value,
                watchdog_interval_s=notifier.watchdog_interval(),
            )
        return notifier

    # -- state ---------------------------------------------------------------------------------

    @property
    def enabled(self) -> bool:
        """True when there is a socket to notify and :meth:`close` has not been called."""
        return self._address is not None and not self._closed

    def watchdog_interval(self) -> float | None:
        """Keep-alive period in seconds (half of ``WATCHDOG_USEC``); None when off."""
        return self._interval if self.enabled else None

    def watchdog_timeout(self) -> float | None:
        """``WATCHDOG_USEC`` in seconds; None when off."""
        return self._timeout if self.watchdog_interval() is not None else None

    @property
    def stats(self) -> NotifyStats:
        return self._stats

    # -- messages ------------------------------------------------------------------------------

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` assignments as one datagram; True if the datagram went out.

        Keys must be upper-case identifiers; line breaks in values become spaces. A malformed
        assignment sends nothing (counted as ``rejected``, logged).
        """
        if not self.enabled:
            return False
        lines: list[str] = []
        for assignment in assignments:
            key, sep, value = assignment.partition("=")
            if not sep or not _KEY.match(key):
                self._stats = replace(self._stats, rejected=self._stats.rejected + 1)
                self._log.warning("sd_notify_assignment_rejected", assignment=assignment)
                return False
            lines.append(f"{key}={_clean_value(value)}")
        if not lines:
            return False
        return self._send("\n".join(lines) + "\n")

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (with ``STATUS=`` in the same datagram when given)."""
        return self._state("READY=1", status)

    def status(self, text: str) -> bool:
        """``STATUS=text``; a text equal to the last one sent is not sent again (False)."""
        if not self.enabled:
            return False
        clean = _clean_value(text)
        if clean == self._last_status:
            return False
        sent = self.notify(f"STATUS={clean}")
        if sent:
            self._last_status = clean
        return sent

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1`` (with ``STATUS=`` when given)."""
        return self._state("STOPPING=1", status)

    def _state(self, assignment: str, status: str | None) -> bool:
        """A state change, with ``STATUS=`` in the same datagram when given (remembered as the
        last status once sent)."""
        if status is None:
            return self.notify(assignment)
        sent = self.notify(assignment, f"STATUS={status}")
        if sent:
            self._last_status = _clean_value(status)
        return sent

    def reloading(self, monotonic_usec: int) -> bool:
        """``RELOADING=1`` and ``MONOTONIC_USEC=`` (CLOCK_MONOTONIC in microseconds, the
        caller's reading); a ``READY=1`` must follow when the reload is done."""
        return self.notify("RELOADING=1", f"MONOTONIC_USEC={monotonic_usec}")

    def watchdog(self) -> bool:
        """One ``WATCHDOG=1`` now, unpaced; False when the watchdog is off."""
        if self.watchdog_interval() is None:
            return False
        sent = self.notify("WATCHDOG=1")
        if sent:
            self._stats = replace(self._stats, watchdog_pings=self._stats.watchdog_pings + 1)
        return sent

    def watchdog_tick(self, now: float) -> bool:
        """Keep-alive paced to :meth:`watchdog_interval`: call it every control-loop tick.

        Sends ``WATCHDOG=1`` on the first call and then once ``now`` (monotonic seconds) has
        reached the previous ping plus the interval; a failed ping is retried a quarter of the
        interval later. Returns True when a ping went out on this call.
        """
        interval = self.watchdog_interval()
        if interval is None:
            return False
        if self._next_ping is not None and now < self._next_ping:
            return False
        sent = self.watchdog()
        self._next_ping = now + (interval if sent else interval * _RETRY_FRACTION)
        return sent

    def close(self) -> None:
        """Close the socket; later calls are no-ops. Idempotent."""
        self._closed = True
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> SdNotifier:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- internals -----------------------------------------------------------------------------

    def _send(self, payload: str) -> bool:
        if self._address is None:
            return False
        try:
            if self._sock is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                sock.setblocking(False)
                self._sock = sock
            self._sock.sendto(payload.encode("utf-8", "surrogateescape"), self._address)
        except Exception as err:  # OSError above all; never into the control loop
            stats = replace(self._stats, failed=self._stats.failed + 1, last_error=_describe(err))
            self._stats = stats
            self._streak += 1
            if self._streak & (self._streak - 1) == 0:
                self._log.warning(
                    "sd_notify_send_failed",
                    error=stats.last_error,
                    message=payload.split("\n", 1)[0],
                    streak=self._streak,
                    failed=stats.failed,
                )
            return False
        self._stats = replace(self._stats, sent=self._stats.sent + 1)
        if self._streak:
            self._log.info("sd_notify_send_recovered", after_failures=self._streak)
            self._streak = 0
        return True
