"""GNSS receiver on a serial port: pyserial to open it, asyncio ``add_reader`` to read it.

Theory of operation
-------------------
:class:`GnssSerialSource` only moves bytes: each chunk read goes, with its receive time, to
``on_bytes`` (the daemon's :meth:`implementd.core.connection.Connection.on_gnss_bytes`, which
owns the framer); a lost port is reported to ``on_lost``. It lives on the daemon's single event
loop, next to a 50-100 Hz control loop that must never be delayed, so nothing here blocks that loop:

* **Open** (``serial.Serial(port, baudrate, timeout=0, exclusive=True)``) runs in the loop's
  default executor. Opening a USB serial adapter issues USB control transfers (DTR/RTS,
  termios) that a wedged device can stall for seconds; on a pseudo-terminal the same calls
  are instant, so a pty and ``/dev/ttyUSB0`` take the same path. An open abandoned by
  cancellation closes its port when the worker finishes, so no descriptor (or lock) leaks.
* **Exclusive access**: pyserial takes ``flock(LOCK_EX | LOCK_NB)`` on the descriptor, so a
  second daemon (or a second source) pointed at the same receiver fails to open it -- counted
  as an open failure with ``last_error`` naming the lock -- instead of both reading half of
  the byte stream each. ``flock`` is advisory: ``cat /dev/ttyUSB0`` is not stopped by it.
* **Read**: the descriptor is non-blocking (pyserial opens it ``O_NONBLOCK``) and watched with
  ``loop.add_reader``; no thread, no ``select`` with a timeout. Each readiness callback does
  one ``os.read`` of up to ``read_chunk`` bytes -- all that is waiting at GNSS rates (115200
  baud is 11.5 kB/s, 115 bytes per 10 ms tick); a larger backlog is read on the next loop
  iterations, so a flood cannot starve the control loop. Each chunk is stamped with
  ``clock()`` (monotonic seconds, read right after ``os.read`` returns): the daemon times
  everything by receipt, never by the GNSS clock. The chunk goes to ``on_bytes``
  synchronously, in order. An exception from ``on_bytes`` is
  counted and logged (``gnss_bytes_callback_failed``, with traceback on the 1st, 2nd, 4th, 8th
  ... occurrence) and never stops the reader.
* **Loss**: ``os.read`` returning EOF (a hung-up tty: USB unplug, a pty whose master closed)
  or raising (EIO, ENXIO ...), or the port path vanishing or naming another device (checked
  every ``path_check_interval`` s by ``stat``; udev removes ``/dev/serial/by-id/...`` links on
  unplug) ends the connection: the reader is removed, the port closed (nothing is ever written
  to it, so close has no output to drain), ``on_lost(at, True)`` called (the framer's pending
  line that already ends in a valid ``*hh`` is still used, anything else is dropped so it cannot
  join bytes of the next connection; on :meth:`close` or cancellation ``on_lost(at, False)``:
  dropped) and ``gnss_serial_lost`` logged once at warning.
* **Reconnect**: forever, with exponential backoff on ``asyncio.sleep`` semantics: the first
  retry after ``reconnect_initial``, then doubling up to ``reconnect_max``. The delay resets
  to ``reconnect_initial`` only after a connection that held for ``reconnect_max`` seconds, so
  a device that opens and hangs up at once is retried at most every ``reconnect_max`` seconds.
  A re-appeared device is therefore picked up within ``reconnect_max`` (plus the open time).
  The first open failure of a streak is logged (warning at start-up, info after a loss that
  was already warned about), the rest at debug; all are counted. Each successful open logs
  ``gnss_serial_connected`` at info.

Logging goes through structlog (``structlog.get_logger(__name__)`` unless a logger is given);
this module never configures logging. Times are float seconds; the backoff runs on the event
loop's own clock, the receipt stamps on the injected ``clock``.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypedDict

import serial
import structlog
from structlog.typing import FilteringBoundLogger

from implementd.core.ranges import positive_seconds
from implementd.errors import ConfigError

__all__ = ["GnssSerialSource", "GnssSerialStats", "SerialSettings"]

_KEY = "gnss.serial"
_MAX_CHUNK = 1 << 20


def _positive_seconds(name: str, value: object) -> float:
    return positive_seconds(f"{_KEY}.{name}", value)


@dataclass(frozen=True, slots=True)
class SerialSettings:
    """Where the GNSS receiver is and how hard to try to get it back.

    ``port`` is a device path (``/dev/ttyUSB0``, ``/dev/serial/by-id/...``, a pty or a symlink
    to one). Seconds for the delays; ``read_chunk`` bytes per ``os.read``.
    """

    port: str
    baudrate: int = 115200
    reconnect_initial: float = 0.2
    reconnect_max: float = 5.0
    read_chunk: int = 4096
    path_check_interval: float = 1.0  # how often a connected port's path is re-checked

    def __post_init__(self) -> None:
        if not isinstance(self.port, str) or not self.port or "\x00" in self.port:
            raise ConfigError(f"{_KEY}.port", f"must be a non-empty device path, got {self.port!r}")
        if "://" in self.port:
            raise ConfigError(f"{_KEY}.port", "must be a device path, not a pyserial URL")
        for name in ("baudrate", "read_chunk"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{_KEY}.{name}", f"must be an integer, got {value!r}")
        if not 50 <= self.baudrate <= 10_000_000:
            raise ConfigError(f"{_KEY}.baudrate", f"must be 50..10000000, got {self.baudrate}")
        if not 1 <= self.read_chunk <= _MAX_CHUNK:
            raise ConfigError(
                f"{_KEY}.read_chunk", f"must be 1..{_MAX_CHUNK}, got {self.read_chunk}"
            )
        initial = _positive_seconds("reconnect_initial", self.reconnect_initial)
        maximum = _positive_seconds("reconnect_max", self.reconnect_max)
        _positive_seconds("path_check_interval", self.path_check_interval)
        if maximum < initial:
            raise ConfigError(
                f"{_KEY}.reconnect_max",
                f"must be >= reconnect_initial ({initial}), got {maximum}",
            )


class _SerialCounters(TypedDict):
    """What a :class:`GnssSerialSource` counts, in one dict it updates in place (copied into
    :attr:`GnssSerialSource.stats`). The bytes and chunks read are attributes of their own:
    they change with every chunk, and a plain attribute is the cheaper update there."""

    connects: int  # successful opens
    reconnects: int  # successful opens after a loss
    disconnects: int  # connections lost (not counting close())
    open_failures: int
    callback_errors: int  # exceptions raised by on_bytes / on_lost
    last_error: str | None  # the latest open failure or loss, for humans


class GnssSerialStats(_SerialCounters):
    """A snapshot of :attr:`GnssSerialSource.stats`."""

    port: str
    connected: bool
    bytes_read: int
    chunks_read: int


class _OpenAttempt:
    """Hand-over between the executor thread that opens the port and the loop that awaits it."""

    __slots__ = ("abandoned", "lock", "port")

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.abandoned = False
        self.port: serial.Serial | None = None


class GnssSerialSource:
    """Reads a serial port into ``on_bytes`` until cancelled. See the module doc."""

    def __init__(
        self,
        settings: SerialSettings,
        on_bytes: Callable[[bytes, float], None],
        on_lost: Callable[[float, bool], None],
        *,
        clock: Callable[[], float] = time.monotonic,
        logger: FilteringBoundLogger | None = None,
    ) -> None:
        self._settings = settings
        self._on_bytes = on_bytes
        self._on_lost = on_lost
        self._clock = clock
        self._log: FilteringBoundLogger = (
            logger if logger is not None else structlog.get_logger(__name__)
        )
        self._port: serial.Serial | None = None
        self._fd: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lost: asyncio.Future[str | None] | None = None
        self._stop = asyncio.Event()
        self._closed = False
        self._running = False
        self._bytes_read = 0
        self._chunks_read = 0
        self._counters = _SerialCounters(
            connects=0,
            reconnects=0,
            disconnects=0,
            open_failures=0,
            callback_errors=0,
            last_error=None,
        )

    @property
    def settings(self) -> SerialSettings:
        return self._settings

    @property
    def connected(self) -> bool:
        """True while the port is open and being read."""
        return self._port is not None

    @property
    def stats(self) -> GnssSerialStats:
        return GnssSerialStats(
            port=self._settings.port,
            connected=self.connected,
            bytes_read=self._bytes_read,
            chunks_read=self._chunks_read,
            **self._counters,
        )

    # ----------------------------------------------------------------------------------------

    async def run(self) -> None:
        """Open, read, and on loss reconnect with backoff, until cancelled or :meth:`close`."""
        if self._running:
            raise RuntimeError("GnssSerialSource.run() is already running")
        self._running = True
        loop = asyncio.get_running_loop()
        settings = self._settings
        delay = settings.reconnect_initial
        failures = 0  # open failures since the last connection
        after_loss = False
        try:
            while not self._closed:
                port, error = await self._open(loop)
                if self._closed:
                    if port is not None:
                        port.close()
                    break
                if port is None:
                    self._counters["open_failures"] += 1
                    self._counters["last_error"] = error
                    failures += 1
                    if failures == 1:
                        log = self._log.info if after_loss else self._log.warning
                        log("gnss_serial_open_failed", port=settings.port, error=error)
                    else:
                        self._log.debug(
                            "gnss_serial_open_failed",
                            port=settings.port,
                            error=error,
                            failures=failures,
                            retry_in=delay,
                        )
                    await self._pause(delay)
                    delay = min(2.0 * delay, settings.reconnect_max)
                    continue
                failures = 0
                connected_at = loop.time()
                reason = await self._serve(loop, port, reconnect=after_loss)
                if reason is None:  # close()
                    break
                self._counters["disconnects"] += 1
                self._counters["last_error"] = reason
                after_loss = True
                self._log.warning("gnss_serial_lost", port=settings.port, error=reason)
                if loop.time() - connected_at >= settings.reconnect_max:
                    delay = settings.reconnect_initial
                await self._pause(delay)
                delay = min(2.0 * delay, settings.reconnect_max)
        finally:
            self._detach(flush=False)
            self._running = False

    def close(self) -> None:
        """Close the port and make :meth:`run` return. Idempotent; the source stays closed."""
        self._closed = True
        self._stop.set()
        if self._lost is not None and not self._lost.done():
            self._lost.set_result(None)
        self._detach(flush=False)

    # ----------------------------------------------------------------------------------------

    async def _open(self, loop: asyncio.AbstractEventLoop) -> tuple[serial.Serial | None, str]:
        attempt = _OpenAttempt()
        try:
            port = await loop.run_in_executor(None, self._open_blocking, attempt)
        except asyncio.CancelledError:
            # The worker cannot be interrupted: let it close what it opens (or close it here).
            with attempt.lock:
                attempt.abandoned = True
                opened = attempt.port
            if opened is not None:
                opened.close()
            raise
        except (OSError, ValueError) as err:  # serial.SerialException is an OSError
            return None, str(err) or type(err).__name__
        return port, ""

    def _open_blocking(self, attempt: _OpenAttempt) -> serial.Serial:
        settings = self._settings
        port = serial.Serial(
            port=settings.port, baudrate=settings.baudrate, timeout=0, exclusive=True
        )
        with attempt.lock:
            if attempt.abandoned:
                port.close()
                raise OSError("open abandoned")
            attempt.port = port
        return port

    async def _serve(
        self, loop: asyncio.AbstractEventLoop, port: serial.Serial, *, reconnect: bool
    ) -> str | None:
        """Read ``port`` until it is lost (returns why) or closed (returns None)."""
        settings = self._settings
        try:
            fd: int = port.fileno()
            device = os.fstat(fd).st_rdev
        except (OSError, ValueError) as err:
            port.close()
            return f"cannot use the opened port: {err}"
        lost: asyncio.Future[str | None] = loop.create_future()
        self._port, self._fd, self._loop, self._lost = port, fd, loop, lost
        loop.add_reader(fd, self._on_readable)
        counters = self._counters
        counters["connects"] += 1
        if reconnect:
            counters["reconnects"] += 1
        self._log.info(
            "gnss_serial_connected",
            port=settings.port,
            device=os.path.realpath(settings.port),
            baudrate=settings.baudrate,
            reconnects=counters["reconnects"],
        )
        try:
            while not lost.done():
                await asyncio.wait((lost,), timeout=settings.path_check_interval)
                if not lost.done():
                    problem = self._path_problem(device)
                    if problem is not None:
                        return problem
            return lost.result()
        except BaseException:  # cancelled: no more deliveries, just let go of the port
            self._detach(flush=False)
            raise
        finally:
            self._detach(flush=not self._closed)  # a no-op after the except

    def _path_problem(self, device: int) -> str | None:
        try:
            now = os.stat(self._settings.port).st_rdev
        except (FileNotFoundError, NotADirectoryError):
            return "port path vanished"
        except OSError:
            return None  # cannot tell; a hang-up still shows on the descriptor
        return None if now == device else "port path now names another device"

    def _on_readable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            data = os.read(fd, self._settings.read_chunk)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as err:
            self._mark_lost(f"read failed: {err}")
            return
        if not data:
            self._mark_lost("end of file (device hung up)")
            return
        received_at = self._clock()
        self._bytes_read += len(data)
        self._chunks_read += 1
        self._deliver(data, received_at)

    def _mark_lost(self, reason: str) -> None:
        # A hung-up descriptor stays readable: stop watching it now, not when run() wakes.
        if self._fd is not None and self._loop is not None:
            self._loop.remove_reader(self._fd)
        if self._lost is not None and not self._lost.done():
            self._lost.set_result(reason)

    def _deliver(self, data: bytes, received_at: float) -> None:
        try:
            self._on_bytes(data, received_at)
        except Exception as err:
            self._callback_failed(err)

    def _lost_callback(self, at: float, keep_pending: bool) -> None:
        try:
            self._on_lost(at, keep_pending)
        except Exception as err:
            self._callback_failed(err)

    def _callback_failed(self, err: Exception) -> None:
        counters = self._counters
        counters["callback_errors"] += 1
        count = counters["callback_errors"]
        if count & (count - 1) == 0:  # 1, 2, 4, 8, ...: visible but bounded
            self._log.error(
                "gnss_bytes_callback_failed",
                port=self._settings.port,
                error=repr(err),
                count=count,
                exc_info=True,
            )

    def _detach(self, *, flush: bool) -> None:
        port, fd, loop = self._port, self._fd, self._loop
        self._port = self._fd = self._loop = None
        self._lost = None
        if fd is not None and loop is not None and not loop.is_closed():
            loop.remove_reader(fd)
        if port is not None:
            try:
                port.close()
            except (OSError, ValueError) as err:
                self._log.debug(
                    "gnss_serial_close_failed", port=self._settings.port, error=str(err)
                )
        if flush:
            self._lost_callback(self._clock(), True)
        elif port is not None:
            self._lost_callback(self._clock(), False)

    async def _pause(self, seconds: float) -> None:
        """``asyncio.sleep(seconds)`` that :meth:`close` cuts short."""
        if self._stop.is_set():
            return
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._stop.wait(), seconds)
