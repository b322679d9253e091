"""The steering daemon: thin asyncio wiring around :class:`implementd.core.connection.Connection`.

Theory of operation
-------------------
One event loop runs everything: the GNSS serial reader (``add_reader``, no thread), the CAN
bus (a descriptor's Notifier, or polled), and the fixed-rate control loop. The control loop uses
deadline scheduling on the loop's monotonic clock: tick k is due at t0 + k T and runs as a
timer callback at its deadline (``loop.call_at``); a tick that starts more than one period late
skips the deadlines it missed (counted as overruns) instead of running a burst to catch up, so
lateness never accumulates into drift. Each tick is ``core.tick(now)`` (estimator -> controller ->
supervisor -> frames) and one non-blocking ``send`` per frame of the snapshot (STEER_CMD, and
CTRL_STATUS at ``can.status_rate``); nothing on that path blocks. The daemon only moves bytes
and frames: serial chunks go into the connection as they arrive, CAN frames as they are read
(a bus with a descriptor) or, on a bus without one, read without blocking at the start of the
next tick or GNSS chunk with the time each was received (``CanLink`` with ``deferred``: no
reader thread); send outcomes are reported back to it.

Mode transitions are logged with their reasons as they happen; a summary (rates, lateness,
rejections, deviations) at ``logging.summary_interval``; rejected CAN frames, per reason, at
most once per ``LOG_SUMMARY_INTERVAL``.

Stopping (SIGTERM, SIGINT, SIGQUIT, :meth:`Daemon.stop`) sends STOPPING=1 and disabled
set-points at the measured angle before the CAN bus is closed, so the ECU sees the controller
let go rather than fall silent; the control socket file is removed. SIGHUP never stops the
daemon: it reloads what can be reloaded safely (presets, ``[logging]``;
:mod:`implementd.io.reload`) off the loop and names what would need a restart. The other
signals whose default action would kill the process on the spot (:data:`IGNORED_SIGNALS`:
SIGUSR1/2, the timers, SIGIO, SIGPWR, the real-time signals) are logged and ignored: dying of
one would leave the last set-point enabled on the bus with no let-go.

Start-up order: the control socket first (the single-instance lock is taken before that, by the
entry point), then CAN. A CAN link that cannot be opened at start (no slcan port yet, no
SocketCAN interface yet) is a fault the daemon waits out like an unplugged GNSS receiver: it
logs one warning, sends READY=1 all the same (systemd must not restart-loop on a missing
adapter) and holds STANDBY, set-points disabled, while the recovery task retries with backoff.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import gc
import math
import selectors
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np
import structlog
from structlog.typing import FilteringBoundLogger

from implementd.core.connection import Connection, Snapshot
from implementd.core.inputs import VehicleProtocol
from implementd.core.path import Path
from implementd.core.supervisor import Mode
from implementd.formats.config import DaemonConfig
from implementd.formats.presets import load_presets
from implementd.io.can_io import LOG_SUMMARY_INTERVAL, CanLink, CanSettings
from implementd.io.control_server import ControlServer, ControlServerSettings
from implementd.io.dbc_file import load_protocol
from implementd.io.effects import EffectRunner
from implementd.io.files import load_configured_path, load_configured_path_and_digest
from implementd.io.reload import plan_reload, read_for_reload
from implementd.io.sd_notify import SdNotifier
from implementd.io.serial_gnss import GnssSerialSource, SerialSettings
from implementd.io.signals import IGNORED_SIGNALS, signal_name
from implementd.io.state_file import StateStore
from implementd.io.telemetry_writer import TelemetryTap, TelemetryWriter
from implementd.protocol.can import CanProtocol, DbcVehicle
from implementd.protocol.control import ControlHandler, LoadPath

_LATENESS_WINDOW = 4096

_IGNORED_SIGNAL_LOG_INTERVAL = 5.0  # s: a flood of one signal logs once per interval
_CAN_CHECK_INTERVAL = 0.1  # s between CAN watchdog checks (from the control loop)


@dataclass(slots=True)
class LoopStats:
    """Control-loop timing, in seconds; lateness = tick start - deadline.

    ``lateness`` and ``work`` hold the latest ticks, at least ``_LATENESS_WINDOW`` once that
    many ran (at most twice that); :meth:`summary` uses the last ``_LATENESS_WINDOW``.
    """

    ticks: int = 0
    overruns: int = 0
    lateness: list[float] = field(default_factory=list)
    work: list[float] = field(default_factory=list)
    max_lateness: float = 0.0

    def record(self, lateness: float, work: float) -> None:
        self.ticks += 1
        self.max_lateness = max(self.max_lateness, lateness)
        self.lateness.append(lateness)
        self.work.append(work)
        if len(self.lateness) >= 2 * _LATENESS_WINDOW:
            # Trimmed by whole windows: dropping the oldest value each tick would move both
            # lists' 32 KB every tick (memory the tick then no longer has in its caches).
            del self.lateness[:_LATENESS_WINDOW]
            del self.work[:_LATENESS_WINDOW]

    def summary(self) -> dict[str, float | int]:
        lateness, work_times = self.lateness[-_LATENESS_WINDOW:], self.work[-_LATENESS_WINDOW:]
        late = np.asarray(lateness) if lateness else np.zeros(1)
        work = np.asarray(work_times) if work_times else np.zeros(1)
        return {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "lateness_p50_ms": round(float(np.percentile(late, 50)) * 1e3, 3),
            "lateness_p99_ms": round(float(np.percentile(late, 99)) * 1e3, 3),
            "lateness_max_ms": round(self.max_lateness * 1e3, 3),
            "work_p99_ms": round(float(np.percentile(work, 99)) * 1e3, 3),
        }


def new_event_loop() -> asyncio.AbstractEventLoop:
    """The daemon's event loop: a ``select`` selector, not the default epoll.

    CPython's epoll selector rounds every timeout up to the next millisecond, so each tick would
    wake 0-1 ms late even on an idle machine; select takes microseconds. The daemon watches a
    dozen descriptors, far below select's 1024 limit.
    """
    return asyncio.SelectorEventLoop(selectors.SelectSelector())


def isobus_vehicle(config: DaemonConfig) -> VehicleProtocol:
    """ISO 11783-7 guidance (``can.protocol = "isobus"``): claims its address, steers the
    tractor's steering controller (implementd.protocol.isobus_vehicle)."""
    from implementd.protocol.isobus_vehicle import IsobusVehicle

    return IsobusVehicle(config.isobus, config.vehicle.wheelbase)


class Daemon:
    """Opens the inputs, runs the control loop, and lets go cleanly."""

    def __init__(
        self,
        config: DaemonConfig,
        *,
        path: Path | None = None,
        clock: Callable[[], float] = time.monotonic,
        logger: FilteringBoundLogger | None = None,
        notifier: SdNotifier | None = None,
    ) -> None:
        self.config = config
        # Disabled unless given: tests never notify a real systemd.
        self.notifier = notifier if notifier is not None else SdNotifier(None)
        self.failed_task: str | None = None
        self.log: FilteringBoundLogger = logger or structlog.get_logger("implementd.io.daemon")
        self.clock = clock
        # The DBC only for the DBC contract: an ISOBUS configuration need not name one.
        protocol = load_protocol(config.can.dbc) if config.can.protocol == "dbc" else None
        if path is None and config.path.file is not None:
            path = load_configured_path(config.path.file, config.path)
        # the checked DBC (vehicle-side encoders for tools and tests); None with ISOBUS
        self.protocol: CanProtocol | None = protocol
        self.vehicle: VehicleProtocol = (
            DbcVehicle(protocol, status_rate=config.can.status_rate)
            if protocol is not None
            else isobus_vehicle(config)
        )
        self.core = Connection(config, self.vehicle, path)
        self.presets = load_presets(config.presets_dir) if config.presets_dir is not None else {}
        store = StateStore(config.state_file, logger=self.log) if config.state_file else None
        self.control = ControlHandler(
            self.core,
            self.presets,
            state_file=str(store.path) if store is not None else None,
            audit=lambda cmd, fields: self.log.info("control_request", cmd=cmd, **fields),
            control_rate=config.control.rate,
        )
        # Path loads (in a child process) and state writes requested over the socket run off
        # the loop.
        self.effects = EffectRunner(
            load_path=functools.partial(load_configured_path_and_digest, settings=config.path),
            state_store=store,
            isolate=True,
        )
        saved = store.load() if store is not None else None  # before the loop: blocking is fine
        outcome = self.control.restore(saved, store.problem if store is not None else None)
        self.log.info(
            "state_restored" if outcome.applied else "state_not_restored", message=outcome.message
        )
        # The saved path is reloaded off the loop once it runs (run(): _restore_path).
        self._path_reload = outcome.reload
        self._restore_task: asyncio.Task[None] | None = None
        socket_path = config.control_socket.socket
        self.control_server: ControlServer | None = (
            ControlServer(
                self.control,
                ControlServerSettings(
                    path=socket_path,
                    idle_timeout=config.control_socket.idle_timeout,
                    max_clients=config.control_socket.max_clients,
                ),
                effects=self.effects,
                clock=clock,
                logger=self.log,
            )
            if str(socket_path) not in ("", ".")
            else None
        )
        self.gnss = GnssSerialSource(
            SerialSettings(port=config.gnss.port, baudrate=config.gnss.baudrate),
            self._on_gnss_bytes,
            self.core.on_gnss_lost,
            clock=clock,
        )
        self.can = CanLink(
            CanSettings(
                interface=config.can.interface,
                channel=config.can.channel,
                bitrate=config.can.bitrate,
                missing_frames_timeout=config.can.missing_frames_timeout,
            ),
            self.core.on_can_frame,
            filters=self.vehicle.receive_filters(),
            on_send_result=self.core.on_send_result,
            clock=clock,
            # A bus without a descriptor is read at the next tick (or GNSS chunk), each frame
            # with its receive time: no reader thread, no loop wake-up per burst of vehicle
            # frames (docs/performance.md).
            deferred=True,
        )
        self.stats = LoopStats()
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._ready_callbacks: list[Callable[[], None]] = []
        self._tick_callbacks: list[Callable[[Snapshot], None]] = []
        self._rejected_logged: dict[str, int] = {}
        self._next_rejection_report = math.inf  # loop time; set when the control loop starts
        self._can_attention = asyncio.Event()  # set by _check_can: the link needs reopening
        self._reload_task: asyncio.Task[None] | None = None
        # per ignored signal: (times received, loop time of its last log line)
        self._ignored_signals: dict[int, tuple[int, float]] = {}
        self._reload_callbacks: list[Callable[[DaemonConfig], None]] = []
        # Telemetry at the control rate (the daemon's estimates), flushed off the loop.
        self.telemetry: TelemetryWriter | None = None
        if config.telemetry.file is not None:
            implement = self.core.settings.implement  # after restore(): what runs at start
            self.telemetry = TelemetryWriter(
                config.telemetry.file,
                max_bytes=config.telemetry.max_bytes,
                backups=config.telemetry.backups,
                clock=clock,
                logger=self.log,
                meta={
                    "label": f"daemon {self.core.settings.law.value}",
                    "law": self.core.settings.law.value,
                    "implement": implement.name,
                    "ts": implement.ts,
                    "ty": implement.ty,
                },
            )
            self.on_tick(TelemetryTap(self.telemetry))

    # -- public -------------------------------------------------------------------------------

    def on_ready(self, callback: Callable[[], None]) -> None:
        self._ready_callbacks.append(callback)

    def on_reload(self, callback: Callable[[DaemonConfig], None]) -> None:
        """Called on the loop with the configuration after a SIGHUP reload was applied (the
        entry point switches the log level)."""
        self._reload_callbacks.append(callback)

    def on_tick(self, callback: Callable[[Snapshot], None]) -> None:
        """Called after each tick's frame was handed to the bus (telemetry, watchdog, tests)."""
        self._tick_callbacks.append(callback)

    def stop(self) -> None:
        self._stop.set()

    def ignore_signal(self, signum: int) -> None:
        """One of :data:`IGNORED_SIGNALS`: logged (at most once per 5 s per signal, with the
        count), never acted on."""
        now = asyncio.get_running_loop().time()
        count, logged_at = self._ignored_signals.get(signum, (0, -math.inf))
        count += 1
        if now - logged_at >= _IGNORED_SIGNAL_LOG_INTERVAL:
            self.log.warning(
                "signal_ignored",
                signal=signal_name(signum),
                received=count,
                hint="the daemon stops on SIGTERM, SIGINT or SIGQUIT and reloads on SIGHUP",
            )
            logged_at = now
        self._ignored_signals[signum] = (count, logged_at)

    def request_reload(self) -> None:
        """SIGHUP: reload presets and ``[logging]`` off the loop (:mod:`implementd.io.reload`).

        Refused with a log line, never fatal, while stopping, while a reload runs, or when the
        configuration was not read from a file.
        """
        reason = (
            "stopping"
            if self._stop.is_set()
            else "a reload is already running"
            if self._reload_task is not None and not self._reload_task.done()
            else "the configuration was not read from a file"
            if self.config.source is None
            else None
        )
        if reason is not None:
            self.log.warning("reload_refused", reason=reason)
            return
        self._reload_task = asyncio.get_running_loop().create_task(self._reload(), name="reload")

    async def _reload(self) -> None:
        source = self.config.source
        assert source is not None  # checked by request_reload
        self.notifier.reloading(time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000)
        try:
            new, presets = await asyncio.to_thread(read_for_reload, source)
        except Exception as err:  # ImplementdError, OSError: one line, keep what runs
            self.log.error("reload_failed", file=str(source), error=str(err), kept="running")
            self.notifier.ready(status=self._status_text())
            return
        plan = plan_reload(self.config, new, presets)
        # Between two ticks (we are on the loop): the catalogue and the summary interval swap.
        self.config = plan.config
        self.presets = plan.presets
        self.control.presets = plan.presets
        for callback in self._reload_callbacks:
            callback(plan.config)
        if plan.needs_restart:
            self.log.warning(
                "reload_needs_restart",
                sections=list(plan.needs_restart),
                kept="running values; systemctl restart applies them",
            )
        self.log.info(
            "reloaded",
            file=str(source),
            presets=len(plan.presets),
            changed=list(plan.applied),
            summary_interval=plan.config.summary_interval,
            log_level=plan.config.log_level,
        )
        self.notifier.ready(status=self._status_text())

    def engage(self) -> dict[str, object]:
        result = self.core.request_engage(self.clock())
        self.log.info(
            "engage_requested",
            accepted=result.accepted,
            mode=result.mode.value,
            reasons=list(result.reasons),
        )
        return {
            "accepted": result.accepted,
            "mode": result.mode.value,
            "reasons": list(result.reasons),
        }

    def disengage(self) -> dict[str, object]:
        result = self.core.request_disengage(self.clock())
        self.log.info("disengage_requested", mode=result.mode.value)
        return {
            "accepted": result.accepted,
            "mode": result.mode.value,
            "reasons": list(result.reasons),
        }

    async def run(self, *, install_signal_handlers: bool = False) -> None:
        # Everything allocated so far (modules, path, DBC) lives as long as the process: freeze
        # it out of the collector, so that a full collection costs microseconds, not the
        # 50-70 ms stall of ~85,000 tracked objects (docs/performance.md).
        gc.collect()
        gc.freeze()
        loop = asyncio.get_running_loop()
        if install_signal_handlers:
            for signum in (signal.SIGTERM, signal.SIGINT, signal.SIGQUIT):
                loop.add_signal_handler(signum, self.stop)
            loop.add_signal_handler(signal.SIGHUP, self.request_reload)
            for ignored in IGNORED_SIGNALS:
                loop.add_signal_handler(ignored, self.ignore_signal, ignored)
        if self.control_server is not None:
            await self.control_server.start()
        try:
            await self.can.start()
        except can.CanInitializationError:
            # Waited out like a missing serial port: _can_recovery_loop reopens with backoff.
            self.log.warning(
                "can_link_unavailable",
                interface=self.config.can.interface,
                channel=self.config.can.channel,
                error=self.can.last_error,
                action="holding STANDBY, retrying with backoff",
            )
        self._tasks = [
            asyncio.create_task(self.gnss.run(), name="gnss"),
            asyncio.create_task(self._control_loop(), name="control"),
            asyncio.create_task(self._summary_loop(), name="summary"),
            asyncio.create_task(self._can_recovery_loop(), name="can-recovery"),
        ]
        if self._path_reload is not None:
            self._restore_task = asyncio.create_task(
                self._restore_path(self._path_reload), name="path-restore"
            )
        if self.telemetry is not None:
            # Cancelled by _shutdown() after the let-go frames: it then writes what is queued.
            self._tasks.append(asyncio.create_task(self.telemetry.run(), name="telemetry"))
        self.log.info(
            "daemon_started",
            rate_hz=self.config.control.rate,
            law=self.core.settings.law.value,
            implement=self.core.settings.implement.name,
            serial=self.config.gnss.port,
            can=f"{self.config.can.interface}:{self.config.can.channel}",
        )
        for callback in self._ready_callbacks:
            callback()
        self.notifier.ready(status=self._status_text())
        try:
            stop_waiter = asyncio.create_task(self._stop.wait())
            done, _ = await asyncio.wait(
                [stop_waiter, *self._tasks], return_when=asyncio.FIRST_COMPLETED
            )
            for task in done:
                if task is not stop_waiter:
                    # A task ending on its own is a failure (they run until cancelled): exit
                    # non-zero so that systemd's Restart=on-failure restarts the daemon.
                    self.failed_task = task.get_name()
                    error = task.exception() if not task.cancelled() else None
                    self.log.error("task_failed", task=task.get_name(), error=repr(error))
            stop_waiter.cancel()
        finally:
            await self._shutdown()

    # -- internals ------------------------------------------------------------------------------

    def _on_gnss_bytes(self, data: bytes, at: float) -> None:
        # The CAN frames received before these bytes go in first: the fix is predicted with
        # the steering angle and speed they carry.
        self.can.deliver_pending()
        self.core.on_gnss_bytes(data, at)

    def _status_text(self) -> str:
        return (
            f"mode={self.core.mode.value} law={self.core.settings.law.value} "
            f"implement={self.core.settings.implement.name} "
            f"gnss={'connected' if self.gnss.connected else 'waiting'} "
            f"can={'open' if self.can.is_open and not self.can.failed else 'waiting'}"
        )

    async def _shutdown(self) -> None:
        self.notifier.stopping(status=f"stopping: letting go (mode={self.core.mode.value})")
        if self.control_server is not None:
            await self.control_server.close()
        for task in self._tasks:
            if task.get_name() == "control":
                task.cancel()
        # Let go before closing: a few disabled frames at the measured angle.
        for _ in range(3):
            for frame in self.core.let_go(self.clock()):
                self.can.send(frame)
            await asyncio.sleep(1.0 / self.config.control.rate)
        tasks = [
            *self._tasks,
            *(task for task in (self._reload_task, self._restore_task) if task is not None),
        ]
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        # After the let-go frames: a state write already queued finishes (bounded wait).
        await self.effects.close()
        self.gnss.close()
        await self.can.close()
        self.log.info("daemon_stopped", **self.stats.summary())

    async def _restore_path(self, effect: LoadPath) -> None:
        """Reload the state file's path off the loop; install it only if unchanged (one line)."""
        outcome = await self.effects.run(effect)
        result = self.control.restore_path(outcome)
        log = self.log.info if result.applied else self.log.warning
        log("path_restored" if result.applied else "path_not_restored", message=result.message)

    async def _control_loop(self) -> None:
        """Ticks on the deadlines t0 + k T until cancelled; ends with the error a tick raised.

        Each tick is a timer callback (``loop.call_at``) rather than an ``await
        asyncio.sleep``: same deadlines, but one pass of the event loop per tick and no Future
        or Task step (docs/performance.md, "daemon CPU").
        """
        loop = asyncio.get_running_loop()
        failed: asyncio.Future[None] = loop.create_future()
        period = 1.0 / self.config.control.rate
        tick = self.core.tick
        send = self.can.send
        clock = self.clock
        stats = self.stats
        callbacks = self._tick_callbacks
        deliver = self.can.deliver_pending
        check_can = self._check_can
        start = loop.time()
        index = 1
        handle: asyncio.TimerHandle | None = None
        next_can_check = -math.inf  # paced on the loop's clock, as a timer would be
        self._next_rejection_report = start + LOG_SUMMARY_INTERVAL

        def step() -> None:
            nonlocal index, handle, next_can_check
            deadline = start + index * period
            began = loop.time()
            lateness = began - deadline
            if lateness > period:
                skipped = math.floor(lateness / period)
                stats.overruns += skipped
                index += skipped
            try:
                deliver()  # the frames received since the last tick (a polled bus)
                now = clock()
                snapshot = tick(now)
                for frame in snapshot.frames:
                    send(frame)
                stats.record(max(0.0, lateness), loop.time() - deadline)
                if snapshot.transitions:
                    self._log_transitions(snapshot)
                # After the tick and its send: a ping means a whole tick ran.
                self.notifier.watchdog_tick(began)
                for callback in callbacks:
                    callback(snapshot)
                if began >= next_can_check:  # here rather than a timer: no wake-up of its own
                    next_can_check = began + _CAN_CHECK_INTERVAL
                    check_can(now, began)
            except Exception as err:
                if not failed.done():
                    failed.set_exception(err)
                return
            index += 1
            handle = loop.call_at(start + index * period, step)

        handle = loop.call_at(start + period, step)
        try:
            await failed
        finally:
            handle.cancel()

    def _log_transitions(self, snapshot: Snapshot) -> None:
        for transition in snapshot.transitions:
            log = self.log.warning if transition.to_mode is Mode.FAULT else self.log.info
            log(
                "mode_transition",
                from_mode=transition.from_mode.value,
                to_mode=transition.to_mode.value,
                trigger=transition.event.value,
                reason=transition.reason,
                faults=sorted(fault.value for fault in transition.faults),
                root_faults=sorted(fault.value for fault in transition.roots),
            )
        self.notifier.status(self._status_text())

    async def _can_recovery_loop(self) -> None:
        """Reopen a failed CAN link (interface down, dead receive thread) with backoff.

        The control loop keeps running meanwhile: with no frames, the encoder goes stale and the
        supervisor holds FAULT/STANDBY; once frames flow again it returns to READY, never to
        ENGAGED by itself.
        """
        attention = self._can_attention
        while True:
            # Woken by the control loop's CAN check (_check_can, every _CAN_CHECK_INTERVAL):
            # no wake-ups of its own while the link is fine.
            await attention.wait()
            attention.clear()
            if self.can.failed or not self.can.is_open:
                self.log.warning("can_link_reopening", error=self.can.last_error)
                if await self.can.reopen():
                    self.log.info("can_link_reopened")
                    self.notifier.status(self._status_text())

    def _check_can(self, now: float, loop_now: float) -> None:
        """The CAN link's watchdog, from the control loop every ``_CAN_CHECK_INTERVAL``.

        The missing-frames watchdog is independent of the reader: a receive thread that died
        silently, or a polled bus that stopped delivering, shows as no frames at all (logged by
        the link on each change); the inputs then go stale and the supervisor lets go. A failed
        or closed link wakes the recovery task; the frames rejected since the last report are
        logged, per reason, every ``LOG_SUMMARY_INTERVAL``. ``now`` is the link's clock,
        ``loop_now`` the loop's (which paces the report).
        """
        can_link = self.can
        can_link.watchdog(now)
        if loop_now >= self._next_rejection_report:
            self._next_rejection_report = loop_now + LOG_SUMMARY_INTERVAL
            self._log_rejections()
        if can_link.failed or not can_link.is_open:
            self._can_attention.set()

    def _log_rejections(self) -> None:
        rejected = self.core.counters().can_rejected
        before = self._rejected_logged
        delta = {k: n - before.get(k, 0) for k, n in rejected.items() if n != before.get(k, 0)}
        if delta:
            self.log.warning(
                "can_frames_rejected",
                channel=self.config.can.channel,
                total=sum(delta.values()),
                by_reason=delta,
            )
            self._rejected_logged = dict(rejected)

    async def _summary_loop(self) -> None:
        while True:
            await asyncio.sleep(self.config.summary_interval)
            self.notifier.status(self._status_text())
            snap = self.core.snapshot
            flat: dict[str, Any] = {} if snap is None else snap.as_dict()
            counters = self.core.counters()
            self.log.info(
                "summary",
                mode=self.core.mode.value,
                faults=flat.get("faults", []),
                lateral_m=_rounded(flat.get("lateral"), 4),
                tool_lateral_m=_rounded(flat.get("tool_lateral"), 4),
                command_rad=_rounded(flat.get("angle"), 5),
                enabled=flat.get("enabled", False),
                gnss_connected=self.gnss.connected,
                can_rejected=dict(counters.can_rejected),
                sends_failed=counters.bus["send_failed"],
                nmea_rejected={
                    k: v for k, v in counters.gnss.items() if k.startswith("rejected.") and v
                },
                **self.stats.summary(),
            )


def _rounded(value: float | None, digits: int) -> float | None:
    return None if value is None else round(value, digits)
