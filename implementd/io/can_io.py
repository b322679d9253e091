"""CAN bus link: python-can to open the bus, ``can.Notifier`` on the event loop to read it.

Theory of operation
-------------------
:class:`CanLink` only moves frames: every frame read goes, with its receive time, to
``on_frame`` (the daemon's :meth:`implementd.core.connection.Connection.on_can_frame`, which
owns validation, counters and bus health), and the outcome of every send to ``on_send_result``.
It lives on the daemon's single event loop next to a 50-100 Hz control loop, so nothing here
blocks that loop for long:

* **Open** (:meth:`CanLink.start`, :meth:`CanLink.reopen`): ``can.Bus(interface, channel,
  bitrate, receive_own_messages)`` with ``ignore_config=True`` (a stray ``~/.canrc`` or
  ``CAN_INTERFACE`` must not change what the daemon opens) runs in the loop's default executor,
  because some adapters (USB) take seconds to open. An open abandoned by cancellation shuts its
  bus down when the worker finishes.
* **Filters**: on SocketCAN, with ``kernel_filters``, the DBC's receive IDs
  (:meth:`CanProtocol.receive_filters` for the receiver's node) become ``CAN_RAW_FILTER`` kernel
  filters, so a flood of foreign IDs never wakes the process. Error frames are governed by the
  separate ``CAN_RAW_ERR_FILTER`` mask, which python-can sets to all classes unless
  ``ignore_rx_error_frames`` (passed explicitly False here), so they still reach
  :class:`BusHealth`. If the kernel refuses the filters, python-can would fall back to filtering
  in software, which drops error frames: the filters are then removed and a warning logged.
  Other interfaces get no filters (python-can would filter them in software, after the read,
  and drop their error frames); the receiver rejects foreign IDs itself.
* **Read**: ``can.Notifier(bus, [listener], loop=loop)``. A bus with a file descriptor
  (SocketCAN) is watched with ``loop.add_reader`` (one ``recv(0)`` per readiness callback, so
  a flood is interleaved with the control loop's timers); others are read by the Notifier's
  thread, which queues the frames and wakes the loop once per batch (one
  ``call_soon_threadsafe`` while a batch is pending, not one per frame). Either way the
  listener runs on the loop: each frame is stamped with ``clock()`` when the loop handles it
  (monotonic seconds; never the frame's own timestamp, which is wall-clock or absent) and
  handed to ``on_frame`` synchronously, in bus order, error frames included (the connection
  counts rejections; the daemon logs their summary). A ``deferred`` link (the daemon's) on a
  bus without a descriptor has no thread and no Notifier: the bus is read on the loop,
  non-blocking, when :meth:`CanLink.deliver_pending` is called (by every control tick and GNSS
  chunk, and the watchdog), at most 16 frames per loop pass; each frame keeps the time it was
  received, its own timestamp moved to the link's clock and bounded by the reads before and
  after it (:class:`_PolledReader`). The loop does not wake for each burst of vehicle frames
  only to store readings that nothing reads before the next tick; the driver holds them
  meanwhile (one control period, at most the watchdog's 0.1 s).
* **Receive failure**: python-can's thread calls ``listener.on_error(exc)`` and dies; for the
  descriptor path a subclass of the Notifier routes a ``recv`` exception (``OSError`` /
  ``CanOperationError`` when the interface goes down) to ``on_error`` the same way instead of
  leaving it to the loop's exception handler; a polled bus's ``recv`` exception goes the same
  way. ``on_error`` logs ``can_receive_failed``, stops
  the Notifier and marks the link failed; the bus stays allocated (sends are still tried)
  until the daemon calls :meth:`CanLink.reopen`.
* **Watchdog** (:meth:`CanLink.watchdog`): True when no frame at all (accepted, rejected or
  error frame) has been handled for ``missing_frames_timeout`` seconds since the last one (or
  since the open), or the link is closed or failed, or the Notifier stopped or recorded an
  exception. It does not trust the Notifier to report its own death: a silent reader shows up
  as silence. Transitions are logged once (``can_inputs_stale`` / ``can_inputs_resumed``).
* **Send** (:meth:`CanLink.send`): ``bus.send(msg, timeout=0)``, never blocking, never
  raising. Any exception (``CanOperationError`` carrying ENOBUFS when the transmit queue is
  full, ENETDOWN when the interface is down, a closed bus, or anything unexpected) is recorded
  through ``on_send_result(False, reason, at)``; success through ``on_send_result(True, None,
  at)`` (the connection's :class:`BusHealth` is the one place that counts them).
  A failure streak logs one warning at its start, at most one summary per
  ``LOG_SUMMARY_INTERVAL``, and one info line when sends succeed again.
* **Reopen** (:meth:`CanLink.reopen`): shut the Notifier and bus down, then recreate them; the
  first attempt is immediate, then exponential backoff from ``reopen_initial`` doubling to
  ``reopen_max``. :meth:`CanLink.close` (or cancellation) ends a reopen in progress. A link
  that *failed* less than ``reopen_max`` after it was opened backs off across calls too: the
  first attempt then waits ``reopen_initial``, doubling with each such quick failure up to
  ``reopen_max``, and the delay resets once a reopened link has held for ``reopen_max``. A
  SocketCAN socket bound to an interface that is down gets ENETDOWN at once, so without this
  a caller that reopens whenever the link fails would recreate a socket (and log it) on every
  pass for as long as the interface stays down.
* **Close**: the Notifier is stopped first (its thread is joined in a worker thread, bounded
  by the thread's ``_NOTIFIER_POLL`` receive timeout) and only then is the bus shut down, so
  the thread never reads a closed bus. Frames still queued for the loop are dropped; after
  ``close()`` returns, ``on_reading`` is not called again until the next open.

Logging goes through structlog (``structlog.get_logger(__name__)`` unless a logger is given);
this module never configures logging. Times are float seconds of the injected ``clock``
(``time.monotonic`` by default); backoff sleeps use the event loop's clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final, TypedDict

import can
import structlog
from can.typechecking import CanFilter
from structlog.typing import FilteringBoundLogger

from implementd.core.ranges import positive_seconds
from implementd.errors import ConfigError

__all__ = ["LOG_SUMMARY_INTERVAL", "CanLink", "CanLinkStats", "CanSettings"]

_KEY: Final = "can"
LOG_SUMMARY_INTERVAL: Final = 5.0  # s between rejected-frame / send-failure summaries
_NOTIFIER_POLL: Final = 0.05  # s, recv timeout of the Notifier's thread: bounds close()
_BATCH: Final = 16  # frames handed to the loop per callback from the Notifier's thread
_STOP_JOIN: Final = 2.0  # s, longest wait for the Notifier's thread on close
_MAX_BITRATE: Final = 1_000_000  # classic CAN


def _seconds(name: str, value: object) -> float:
    return positive_seconds(f"{_KEY}.{name}", value)


@dataclass(frozen=True, slots=True)
class CanSettings:
    """Which bus to open and how to watch it.

    ``interface`` is a python-can interface name (``socketcan``, ``virtual``, ``pcan``...),
    ``channel`` its channel (``can0``); ``bitrate`` in bit/s (ignored by SocketCAN, where
    ``ip link`` sets it). ``kernel_filters``: install the DBC's receive IDs as SocketCAN kernel
    filters. Seconds for ``missing_frames_timeout`` (watchdog) and the reopen backoff.
    """

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 500_000
    receive_own_messages: bool = False
    kernel_filters: bool = True
    missing_frames_timeout: float = 0.2
    reopen_initial: float = 0.1
    reopen_max: float = 2.0

    def __post_init__(self) -> None:
        # BACKENDS (not the frozen VALID_INTERFACES) also lists interfaces registered later.
        backends = can.interfaces.BACKENDS
        if not isinstance(self.interface, str) or self.interface not in backends:
            raise ConfigError(
                f"{_KEY}.interface",
                f"must be one of python-can's interfaces {sorted(backends)}, "
                f"got {self.interface!r}",
            )
        if not isinstance(self.channel, str) or not self.channel.strip():
            raise ConfigError(
                f"{_KEY}.channel", f"must be a non-empty string, got {self.channel!r}"
            )
        if isinstance(self.bitrate, bool) or not isinstance(self.bitrate, int):
            raise ConfigError(
                f"{_KEY}.bitrate", f"must be an integer (bit/s), got {self.bitrate!r}"
            )
        if not 1 <= self.bitrate <= _MAX_BITRATE:
            raise ConfigError(f"{_KEY}.bitrate", f"must be 1..{_MAX_BITRATE}, got {self.bitrate}")
        for name in ("receive_own_messages", "kernel_filters"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(
                    f"{_KEY}.{name}", f"must be true or false, got {getattr(self, name)!r}"
                )
        _seconds("missing_frames_timeout", self.missing_frames_timeout)
        initial = _seconds("reopen_initial", self.reopen_initial)
        if _seconds("reopen_max", self.reopen_max) < initial:
            raise ConfigError(
                f"{_KEY}.reopen_max",
                f"must be >= reopen_initial ({initial}), got {self.reopen_max}",
            )


class _LinkCounters(TypedDict):
    """What a :class:`CanLink` counts, in one dict it updates in place (copied into
    :attr:`CanLink.stats`). The frames received are an attribute of their own: they change
    with every frame, and a plain attribute is the cheaper update there."""

    notifier_errors: int  # receive failures reported through on_error
    callback_errors: int  # exceptions raised by on_frame / on_send_result
    opens: int  # successful opens (start or reopen)
    reopen_attempts: int
    last_error: str | None  # the latest open, receive or send failure, for humans


class CanLinkStats(_LinkCounters):
    """A snapshot of :attr:`CanLink.stats`. Counts since construction (across reopens)."""

    interface: str
    channel: str
    open: bool  # a bus is allocated
    failed: bool  # the receive side failed; waiting for reopen()
    kernel_filters: bool  # DBC kernel filters installed on the current bus
    frames_received: int  # every frame the listener handled (incl. error frames)


def _describe(exc: BaseException) -> str:
    """``Type[ERRNO]: message`` for the log and BusHealth."""
    code = getattr(exc, "error_code", None)
    if code is None and isinstance(exc, OSError):
        code = exc.errno
    name = errno.errorcode.get(code) if isinstance(code, int) else None
    tag = f"[{name}]" if name else ""
    text = str(exc) or "no message"
    return f"{type(exc).__name__}{tag}: {text}"


def _has_fileno(bus: can.BusABC) -> bool:
    # Mirrors can.Notifier.add_bus: with a loop, a bus with a descriptor uses add_reader.
    try:
        return bus.fileno() >= 0
    except NotImplementedError:
        return False


class _Notifier(can.Notifier):
    """A Notifier whose descriptor path reports ``recv`` errors to ``on_error``.

    can.Notifier's thread path catches a receive exception and calls the listeners'
    ``on_error``; its ``add_reader`` path lets the exception escape into the event loop's
    exception handler, where nobody sees the link die. This makes both paths alike.
    """

    def _on_message_available(self, bus: can.BusABC) -> None:
        try:
            msg = bus.recv(0)
        except Exception as exc:
            self.exception = exc
            self._on_error(exc)
            return
        if msg is not None:
            self._on_message_received(msg)


class _Listener(can.Listener):
    """Forwards to its CanLink while active; one per opened bus."""

    def __init__(self, link: CanLink) -> None:
        self.link = link
        self.active = True

    def on_message_received(self, msg: can.Message) -> None:
        if self.active:
            self.link._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        if self.active:
            self.link._on_receive_error(self, exc)

    def stop(self) -> None:
        self.active = False


class _BatchingListener(_Listener):
    """For a bus without a descriptor: runs in the Notifier's thread, queues each frame and
    wakes the loop once per batch (``call_soon_threadsafe`` of :meth:`drain`) instead of once
    per frame; :meth:`drain` hands the batch to the link on the loop, in order. A receive error
    is handed to the loop the same way and then re-raised, which ends the thread (as
    python-can's own loop hand-over does). (A ``deferred`` link has no thread: _PolledReader.)"""

    def __init__(self, link: CanLink, loop: asyncio.AbstractEventLoop) -> None:
        super().__init__(link)
        self.loop = loop
        self.queue: deque[can.Message] = deque()
        self.lock = threading.Lock()
        self.scheduled = False

    def on_message_received(self, msg: can.Message) -> None:
        if not self.active:
            return
        with self.lock:
            self.queue.append(msg)
            if self.scheduled:
                return
            self.scheduled = True
        with contextlib.suppress(RuntimeError):  # the loop is closed: nothing to deliver to
            self.loop.call_soon_threadsafe(self.drain)

    def drain(self) -> None:
        # At most _BATCH frames per callback: a flood still interleaves with the loop's timers.
        with self.lock:
            queue = self.queue
            batch = [queue.popleft() for _ in range(min(len(queue), _BATCH))]
            more = bool(queue)
            self.scheduled = more
        if more:
            self.loop.call_soon(self.drain)
        for msg in batch:
            if not self.active:  # closed meanwhile: the rest is dropped
                return
            self.link._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        if self.active:
            with contextlib.suppress(RuntimeError):
                self.loop.call_soon_threadsafe(self.link._on_receive_error, self, exc)
        raise exc


class _PolledReader(_Listener):
    """For a ``deferred`` link on a bus without a descriptor: no reader thread at all. The bus
    is read on the loop, non-blocking (``recv(0)``), whenever the link's frames are asked for
    (:meth:`CanLink.deliver_pending`: every tick, every GNSS chunk, the watchdog), so receiving
    costs no wake-up of its own, no thread and no hand-over between threads.

    Receive time: the frame's own ``timestamp`` (python-can's convention: wall-clock seconds
    since the epoch at reception, by the driver or the hardware), moved to the link's clock by
    its age (``time.time() - timestamp``) and trusted only within the window in which the
    frame must have arrived: after the previous ``recv`` that found the bus empty began
    (``since``), and no later than the ``recv`` that returned it. A timestamp outside that
    window (a wall-clock step, an interface that stamps on its own clock or not at all, NaN) is
    clamped to its nearer end, so a stamp is never off by more than the time between two reads
    (one control period at most) and never later than the read. A receive error is a failure
    of the link, as for the reader thread."""

    def __init__(
        self, link: CanLink, bus: can.BusABC, loop: asyncio.AbstractEventLoop, since: float
    ) -> None:
        super().__init__(link)
        self.bus = bus
        self.loop = loop
        self.since = since  # link clock when the bus was last found empty (or opened)
        self.continued = False  # a poll is scheduled for a backlog of more than _BATCH

    def poll(self) -> None:
        """Hand every frame the bus holds to the link, in order; a backlog of more than
        ``_BATCH`` continues on the next loop pass (a flood interleaves with the timers)."""
        link = self.link
        clock = link._clock
        recv = self.bus.recv
        wall = time.time
        for _ in range(_BATCH):
            if not self.active:
                return
            before = clock()
            try:
                msg = recv(0.0)
            except Exception as exc:  # CanOperationError, OSError: the link failed
                self.active = False
                link._on_receive_error(self, exc)
                return
            if msg is None:
                self.since = before
                return
            after = clock()
            stamp = after - (wall() - msg.timestamp)
            if not stamp >= self.since:  # also NaN
                stamp = self.since
            elif stamp > after:
                stamp = after
            link._on_frame(msg, stamp)
        if not self.continued and self.active:
            self.continued = True
            self.loop.call_soon(self._continue)

    def _continue(self) -> None:
        self.continued = False
        self.poll()


class _OpenAttempt:
    """Hand-over between the executor thread that opens the bus and the loop that awaits it."""

    __slots__ = ("bus",)

    def __init__(self) -> None:
        self.bus: can.BusABC | None = None


class CanLink:
    """One CAN bus for the daemon: readings in, set-points out. See the module doc."""

    def __init__(
        self,
        settings: CanSettings,
        on_frame: Callable[[can.Message, float], None],
        *,
        filters: Sequence[CanFilter] = (),
        on_send_result: Callable[[bool, str | None, float], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        logger: FilteringBoundLogger | None = None,
        deferred: bool = False,
    ) -> None:
        self._settings = settings
        self._deferred = deferred
        self._filters = tuple(filters)
        self._on_frame_cb = on_frame
        self._on_send_result = on_send_result
        self._clock = clock
        self._log: FilteringBoundLogger = (
            logger if logger is not None else structlog.get_logger(__name__)
        )
        self._lock = asyncio.Lock()
        self._epoch = 0  # bumped by close(): a reopen() in progress gives up
        self._quick_fail_delay = 0.0  # s before reopen()'s first attempt (see the module doc)
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._listener: _Listener | None = None
        self._threaded = False
        self._filtered = False
        self._failed = False
        self._opened_at: float | None = None
        self._last_frame_at: float | None = None
        self._stale_reported = True  # a new link is stale; no warning for that
        # counters
        self._frames_received = 0
        self._counters = _LinkCounters(
            notifier_errors=0, callback_errors=0, opens=0, reopen_attempts=0, last_error=None
        )
        # rate-limited logging
        self._send_streak = 0  # consecutive send failures
        self._send_summary_at = -math.inf
        self._send_summary_count = 0

    # -- state -------------------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        """A bus is allocated (it may have failed; see :attr:`failed`)."""
        return self._bus is not None

    @property
    def failed(self) -> bool:
        """The receive side failed (Notifier error); :meth:`reopen` brings it back."""
        return self._failed

    @property
    def last_error(self) -> str | None:
        return self._counters["last_error"]

    @property
    def stats(self) -> CanLinkStats:
        settings = self._settings
        return CanLinkStats(
            interface=settings.interface,
            channel=settings.channel,
            open=self.is_open,
            failed=self._failed,
            kernel_filters=self._filtered,
            frames_received=self._frames_received,
            **self._counters,
        )

    @property
    def pending(self) -> int:
        """Frames the Notifier's thread has queued for the loop and not handed over yet."""
        listener = self._listener
        return len(listener.queue) if isinstance(listener, _BatchingListener) else 0

    def deliver_pending(self) -> None:
        """Read what a ``deferred`` link's bus holds and hand it to ``on_frame`` now.

        On the loop. A no-op for a link that is not deferred or reads a descriptor (there the
        frames are handed over as they are read).
        """
        listener = self._listener
        if isinstance(listener, _PolledReader):
            listener.poll()

    def watchdog(self, now: float) -> bool:
        """True if the inputs must be treated as stale (see the module doc). Call every tick."""
        self.deliver_pending()
        stale = self._inputs_stale(now)
        if stale != self._stale_reported:
            self._stale_reported = stale
            if stale:
                self._log.warning(
                    "can_inputs_stale",
                    channel=self._settings.channel,
                    reason=self._stale_reason(now),
                    last_frame_at=self._last_frame_at,
                )
            elif self._last_frame_at is not None:  # not the silent grace after an open
                self._log.info("can_inputs_resumed", channel=self._settings.channel)
        return stale

    def _inputs_stale(self, now: float) -> bool:
        notifier = self._notifier
        if self._bus is None or self._failed:
            return True
        if notifier is None:
            if not isinstance(self._listener, _PolledReader):
                return True
        elif notifier.stopped or notifier.exception is not None:
            return True
        last = self._last_frame_at if self._last_frame_at is not None else self._opened_at
        if last is None:  # pragma: no cover - set together with the bus
            return True
        # Written so that a NaN ``now`` reads as stale.
        return not now - last <= self._settings.missing_frames_timeout

    def _stale_reason(self, now: float) -> str:
        notifier = self._notifier
        if self._bus is None or (
            notifier is None and not isinstance(self._listener, _PolledReader)
        ):
            return "closed"
        if self._failed or (notifier is not None and notifier.exception is not None):
            return "receive failed"
        if notifier is not None and notifier.stopped:
            return "notifier stopped"
        if self._last_frame_at is None:
            return "no frame since open"
        return f"no frame for {now - self._last_frame_at:.3f} s"

    # -- lifecycle ---------------------------------------------------------------------------

    async def start(self) -> None:
        """Open the bus, install filters, start the Notifier on the running loop.

        No-op if already open. Raises ``can.CanInitializationError`` (from the underlying
        error) if the bus cannot be opened; :meth:`reopen` retries with backoff.
        """
        async with self._lock:
            if self._bus is not None:
                return
            try:
                await self._open()
            except can.CanInitializationError as err:
                self._counters["last_error"] = f"open: {_describe(err)}"
                raise

    async def reopen(self, *, max_attempts: int | None = None) -> bool:
        """Shut the bus and Notifier down and recreate them, retrying with backoff.

        Returns True once open, False after ``max_attempts`` failed attempts (None: until it
        succeeds) or if :meth:`close` is called meanwhile. Cancellable.
        """
        if max_attempts is not None and max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1 or None, got {max_attempts}")
        settings = self._settings
        epoch = self._epoch
        opened_at = self._opened_at
        if (
            self._failed
            and opened_at is not None
            and self._clock() - opened_at < settings.reopen_max
        ):
            self._quick_fail_delay = min(
                max(2.0 * self._quick_fail_delay, settings.reopen_initial), settings.reopen_max
            )
            await asyncio.sleep(self._quick_fail_delay)
        else:
            self._quick_fail_delay = 0.0
        delay = settings.reopen_initial
        attempt = 0
        while True:
            async with self._lock:
                if self._epoch != epoch:
                    return False
                await self._teardown()
                attempt += 1
                self._counters["reopen_attempts"] += 1
                try:
                    await self._open()
                except can.CanInitializationError as err:
                    error = f"open: {_describe(err)}"
                    self._counters["last_error"] = error
                    log = self._log.warning if attempt == 1 else self._log.debug
                    log(
                        "can_reopen_failed",
                        channel=settings.channel,
                        error=error,
                        attempt=attempt,
                        retry_in=delay,
                    )
                else:
                    # A close() that arrived meanwhile tears this bus down as soon as it runs.
                    return self._epoch == epoch
            if max_attempts is not None and attempt >= max_attempts:
                return False
            await asyncio.sleep(delay)
            delay = min(2.0 * delay, settings.reopen_max)

    async def close(self) -> None:
        """Stop the Notifier, shut the bus down. Idempotent; :meth:`reopen` may follow."""
        self._epoch += 1
        async with self._lock:
            await self._teardown()

    async def _open(self) -> None:
        """Open a bus and start reading it. Raises ``can.CanInitializationError``."""
        loop = asyncio.get_running_loop()
        settings = self._settings
        since = self._clock()  # no frame of this bus can have been received before
        bus = await self._create_bus(loop)
        try:
            filtered = self._install_filters(bus)
            threaded = not _has_fileno(bus)
            notifier: can.Notifier | None
            if threaded and self._deferred:
                # No descriptor, and frames are only needed when asked for: read on the loop.
                listener: _Listener = _PolledReader(self, bus, loop, since)
                notifier, threaded = None, False
            elif threaded:
                # No descriptor: python-can's thread reads; frames reach the loop in batches.
                listener = _BatchingListener(self, loop)
                notifier = _Notifier(bus, [listener], timeout=_NOTIFIER_POLL)
            else:
                listener = _Listener(self)
                notifier = _Notifier(bus, [listener], timeout=_NOTIFIER_POLL, loop=loop)
        except Exception as err:
            self._shutdown_bus(bus)
            raise can.CanInitializationError(f"cannot start reading: {_describe(err)}") from err
        self._bus, self._notifier, self._listener = bus, notifier, listener
        self._threaded, self._filtered, self._failed = threaded, filtered, False
        self._opened_at = self._clock()
        self._last_frame_at = None
        self._counters["opens"] += 1
        self._log.info(
            "can_bus_opened",
            interface=settings.interface,
            channel=settings.channel,
            bitrate=settings.bitrate,
            kernel_filters=filtered,
            reader="thread" if threaded else "fd" if notifier is not None else "poll",
            opens=self._counters["opens"],
        )

    async def _create_bus(self, loop: asyncio.AbstractEventLoop) -> can.BusABC:
        attempt = _OpenAttempt()
        future = loop.run_in_executor(None, self._create_bus_blocking, attempt)
        try:
            return await asyncio.shield(future)
        except asyncio.CancelledError:
            # The worker cannot be interrupted: shut down whatever it opens.
            future.add_done_callback(lambda done: self._abandon(done, attempt))
            raise
        except can.CanInitializationError:
            raise
        except Exception as err:  # OSError (ENODEV), ValueError, NotImplementedError...
            raise can.CanInitializationError(
                f"cannot open {self._settings.interface} channel {self._settings.channel!r}: "
                f"{_describe(err)}"
            ) from err

    def _abandon(self, future: asyncio.Future[can.BusABC], attempt: _OpenAttempt) -> None:
        if not future.cancelled():
            future.exception()  # retrieved: asyncio need not report it
        if attempt.bus is not None:
            self._shutdown_bus(attempt.bus)
            attempt.bus = None

    def _create_bus_blocking(self, attempt: _OpenAttempt) -> can.BusABC:
        settings = self._settings
        extra: dict[str, Any] = {}
        if settings.interface == "socketcan":
            extra["ignore_rx_error_frames"] = False  # keep CAN_RAW_ERR_FILTER = all classes
        bus = can.Bus(
            interface=settings.interface,
            channel=settings.channel,
            bitrate=settings.bitrate,
            receive_own_messages=settings.receive_own_messages,
            ignore_config=True,
            **extra,
        )
        attempt.bus = bus
        return bus

    def _install_filters(self, bus: can.BusABC) -> bool:
        settings = self._settings
        if not settings.kernel_filters or settings.interface != "socketcan":
            return False
        bus.set_filters(list(self._filters))
        # python-can falls back to software filtering when the kernel refuses; software
        # filters would drop error frames, so receive everything instead.
        if getattr(bus, "_is_filtered", True) is False:
            bus.set_filters(None)
            self._log.warning(
                "can_kernel_filters_refused", channel=settings.channel, fallback="no filters"
            )
            return False
        return True

    async def _teardown(self) -> None:
        bus, notifier, listener = self._bus, self._notifier, self._listener
        self._bus = self._notifier = self._listener = None
        self._filtered = False
        if listener is not None:
            listener.active = False  # frames still queued for the loop are dropped
        if notifier is not None and not notifier.stopped:
            try:
                if self._threaded:
                    await asyncio.to_thread(notifier.stop, _STOP_JOIN)
                else:
                    notifier.stop(0.0)  # removes the loop reader; must run on the loop
            except Exception as err:  # pragma: no cover - python-can's stop does not raise
                self._log.debug("can_notifier_stop_failed", error=_describe(err))
        if bus is not None:
            self._shutdown_bus(bus)
            self._log.info("can_bus_closed", channel=self._settings.channel)

    def _shutdown_bus(self, bus: can.BusABC) -> None:
        try:
            bus.shutdown()
        except Exception as err:
            self._log.debug(
                "can_bus_shutdown_failed", channel=self._settings.channel, error=_describe(err)
            )

    # -- receive (on the loop) ---------------------------------------------------------------

    def _on_frame(self, msg: can.Message, stamp: float | None = None) -> None:
        now = self._clock() if stamp is None else stamp
        self._last_frame_at = now
        self._frames_received += 1
        try:
            self._on_frame_cb(msg, now)
        except Exception as err:
            self._callback_failed("can_frame_callback_failed", err)

    def _callback_failed(self, event: str, err: Exception) -> None:
        counters = self._counters
        counters["callback_errors"] += 1
        count = counters["callback_errors"]
        if count & (count - 1) == 0:  # 1, 2, 4, 8, ...: visible but bounded
            self._log.error(event, error=repr(err), count=count, exc_info=True)

    def _on_receive_error(self, listener: _Listener, exc: Exception) -> None:
        if listener is not self._listener:  # pragma: no cover - inactive listeners are muted
            return
        counters = self._counters
        counters["notifier_errors"] += 1
        self._failed = True
        counters["last_error"] = f"receive: {_describe(exc)}"
        self._log.error(
            "can_receive_failed",
            channel=self._settings.channel,
            error=counters["last_error"],
            notifier_errors=counters["notifier_errors"],
        )
        notifier = self._notifier
        if notifier is not None and not notifier.stopped:
            # The thread has already ended; for the descriptor path this removes the reader,
            # so a descriptor stuck in error cannot spin the loop.
            notifier.stop(0.0)

    # -- send --------------------------------------------------------------------------------

    def send(self, msg: can.Message) -> bool:
        """Transmit ``msg`` without blocking. Never raises; returns True if the bus took it.

        Call it from the event loop's thread (like everything else here).
        """
        bus = self._bus
        if bus is None:
            return self._send_failed("link closed", self._clock())
        try:
            bus.send(msg, timeout=0.0)
        except Exception as err:  # CanOperationError (ENOBUFS, ENETDOWN), OSError, closed bus
            return self._send_failed(_describe(err), self._clock())
        self._report_send(True, None)
        if self._send_streak:
            self._log.info(
                "can_send_recovered", channel=self._settings.channel, failures=self._send_streak
            )
            self._send_streak = 0
        return True

    def _report_send(self, ok: bool, reason: str | None, now: float | None = None) -> None:
        callback = self._on_send_result
        if callback is None:
            return
        try:
            callback(ok, reason, self._clock() if now is None else now)
        except Exception as err:
            self._callback_failed("can_send_callback_failed", err)

    def _send_failed(self, reason: str, now: float) -> bool:
        self._report_send(False, reason, now)
        self._counters["last_error"] = f"send: {reason}"
        self._send_streak += 1
        self._send_summary_count += 1
        if self._send_streak == 1 or now - self._send_summary_at >= LOG_SUMMARY_INTERVAL:
            self._log.warning(
                "can_send_failed",
                channel=self._settings.channel,
                error=reason,
                streak=self._send_streak,
                failures_since_last_log=self._send_summary_count,
            )
            self._send_summary_at = now
            self._send_summary_count = 0
        return False
