"""The live vehicle simulator: the simulated plant behind the daemon's real protocols, in real time.

Theory of operation
-------------------
This is the I/O shell around :class:`~implementd.sim.plant.SimulatedPlant` (the plant, its
:class:`~implementd.sim.peer.VehicleSide` and the ground truth, all sans-IO): it paces the
ticks, writes the vehicle side's NMEA to a pseudo-terminal and its frames to a python-can bus,
and hands the daemon's frames back. What is sent, when, and what the ECU does with a set-point
is the vehicle side's (see :mod:`implementd.sim.peer`); units and signs are conventions.md's.

Time. One physics tick every 1 / ``physics_rate`` s, scheduled on absolute deadlines
``t0 + k / physics_rate`` of the event loop's clock (``loop.time()``), so the rate does not drift
whatever each tick costs; a late tick runs at once and is counted. After a stall of more than
0.25 s the missed ticks are integrated in one step, without sensor output, rather than replayed
as a burst of stale frames. Simulated time is ``t = k / physics_rate`` s since the start, which
is also real time since the start. The injectable ``clock`` (monotonic seconds) timestamps
received frames and times the set-point timeout; ``wall_clock`` (POSIX seconds) only sets the
UTC time of day printed in GGA.

GNSS. A pseudo-terminal (``os.openpty``) whose slave is put in raw mode (no line discipline:
no CR/LF translation, no echo) and pointed to by the symlink ``serial_link``, which is what the
daemon opens as its receiver's serial port. Each epoch goes to the master in one non-blocking
``os.write`` (each injected chunk in one of its own). If the daemon is not reading, bytes would
pile up in the tty (about 4 kB readable, 20 kB in all) and reach it late as if fresh, so when
more than ``serial_backlog`` bytes are already waiting, that backlog is discarded (``tcflush``)
and counted before the epoch is written; an epoch the tty refuses is dropped and counted.
Nothing ever blocks.

CAN. A python-can bus (``receive_own_messages=False``, kernel filters for the frames the ECU
receives). Received frames arrive through a ``can.Notifier`` bound to the running loop, so they
are handled on the loop's thread between ticks, by the vehicle side.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import functools
import math
import os
import struct
import termios
import time
import tty
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import MappingProxyType
from typing import Any, Concatenate, Final, ParamSpec

import can
import structlog

from implementd.core.geodesy import Datum, enu_to_geodetic
from implementd.errors import ConfigError
from implementd.formats.config import default_dbc
from implementd.formats.telemetry import TelemetryRow
from implementd.io.dbc_file import load_protocol
from implementd.protocol.can import (
    CanProtocol,
    ControllerStatus,
    MessageKind,
)
from implementd.sim.offline import ErrorStats
from implementd.sim.peer import (
    DEFAULT_DATUM,
    DEFAULT_DBC,
    EcuDecision,
    GnssOutput,
    ManualReason,
    PeerSettings,
    RateSchedule,
    SensorSettings,
    SimulatedEcu,
    VehicleSide,
    epoch_sentences,
)
from implementd.sim.plant import LiveTruth, SimulatedPlant
from implementd.sim.scenario import Run, Scenario
from implementd.sim.vehicle import GnssSample

__all__ = [
    "DEFAULT_DATUM",
    "DEFAULT_DBC",
    "EcuDecision",
    "GnssEpoch",
    "LiveReport",
    "LiveSettings",
    "LiveTruth",
    "LiveVehicle",
    "ManualReason",
    "RateSchedule",
    "SimulatedEcu",
    "epoch_sentences",
]

MAX_SPEED: Final = 30.0  # m/s, the DBC's SPEED range
_EPOCH_HISTORY: Final = 4096
_MAX_CATCH_UP: Final = 0.25  # s behind schedule before ticks are skipped rather than replayed
_SECONDS_PER_DAY: Final = 86400.0


# --------------------------------------------------------------------------------------------
# Settings


def _rate(key: str, value: float, high: float) -> None:
    if isinstance(value, bool) or not (isinstance(value, int | float) and 0.0 < value <= high):
        raise ConfigError(key, f"must be a rate in (0, {high:g}] Hz, got {value!r}")


@dataclass(frozen=True, slots=True)
class LiveSettings(SensorSettings):
    """How the live simulator is wired (interfaces) and paced (rates in Hz, times in s).

    ``datum`` places the scenario's ENU frame on Earth; None means the path's own datum when it
    has one, else :data:`DEFAULT_DATUM`. The daemon must convert GGA with the same datum.
    ``speed`` (m/s) replaces the scenario's. The vehicle side's sensor rates, set-point timeout
    and GGA fields are the (keyword-only) :class:`~implementd.sim.peer.SensorSettings`; each
    sensor rate is at most ``physics_rate``. ``serial_backlog`` (bytes) is how much unread NMEA
    may wait in the pty before it is discarded. ``max_rows`` bounds the telemetry kept in
    memory (oldest dropped; the |y_T| statistics still cover the whole run).
    """

    serial_link: Path
    can_interface: str = "virtual"
    can_channel: str = "implementd"
    can_bitrate: int = 500_000
    dbc: Path = field(default_factory=default_dbc)
    datum: Datum | None = None
    physics_rate: float = 100.0
    speed: float | None = None
    serial_backlog: int = 1024
    max_rows: int | None = None
    protocol: str = "dbc"  # the vehicle's CAN protocol: "dbc" (the ECU) or "isobus" (a tractor)

    def __post_init__(self) -> None:
        if self.protocol not in ("dbc", "isobus"):
            raise ConfigError("protocol", f"must be dbc or isobus, got {self.protocol!r}")
        if not isinstance(self.serial_link, Path):
            raise ConfigError("serial_link", f"must be a pathlib.Path, got {self.serial_link!r}")
        if not self.can_interface:
            raise ConfigError("can_interface", "must not be empty")
        if isinstance(self.can_bitrate, bool) or not (
            isinstance(self.can_bitrate, int) and 10_000 <= self.can_bitrate <= 1_000_000
        ):
            raise ConfigError(
                "can_bitrate", f"must be 10000..1000000 bit/s, got {self.can_bitrate!r}"
            )
        _rate("physics_rate", self.physics_rate, 1000.0)
        if self.physics_rate < 10.0:
            raise ConfigError("physics_rate", f"must be >= 10 Hz, got {self.physics_rate!r}")
        for key in ("encoder_rate", "speed_rate", "ecu_rate"):
            _rate(key, getattr(self, key), self.physics_rate)
        if self.speed is not None and not (
            isinstance(self.speed, int | float) and 0.0 < self.speed <= MAX_SPEED
        ):
            raise ConfigError("speed", f"must be in (0, {MAX_SPEED:g}] m/s, got {self.speed!r}")
        # The vehicle side's own checks (set-point timeout, GGA fields); a slots dataclass is a
        # new class, so zero-argument super() does not find it (3.11).
        SensorSettings.__post_init__(self)
        if isinstance(self.serial_backlog, bool) or not (
            isinstance(self.serial_backlog, int) and 0 <= self.serial_backlog <= 1 << 20
        ):
            raise ConfigError(
                "serial_backlog", f"must be 0..1048576 bytes, got {self.serial_backlog!r}"
            )
        if self.max_rows is not None and (
            isinstance(self.max_rows, bool)
            or not isinstance(self.max_rows, int)
            or self.max_rows < 1
        ):
            raise ConfigError("max_rows", f"must be a positive int or None, got {self.max_rows!r}")

    def peer_settings(self, scenario: Scenario) -> PeerSettings:
        """The vehicle side for these settings (their :class:`SensorSettings`), with the datum,
        antenna and GNSS rate of ``scenario``."""
        sensors = scenario.sensors
        return PeerSettings(
            datum=self.datum or scenario.path.datum or DEFAULT_DATUM,
            antenna=sensors.antenna,
            gnss_rate=sensors.gnss_rate,
            **{f.name: getattr(self, f.name) for f in fields(SensorSettings)},
        )


# --------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True, slots=True)
class GnssEpoch:
    """One epoch the simulator produced: ground truth, what was measured, what was printed."""

    t: float  # simulated s since the start
    utc_seconds: float  # as printed in the GGA (seconds of the UTC day)
    quality: int
    true_east: float  # antenna, ENU m
    true_north: float
    true_yaw: float  # rad
    measured: GnssSample
    latitude_deg: float | None  # None for a quality-0 epoch
    longitude_deg: float | None
    height_m: float | None
    written: bool  # False: dropped because the pty refused it


@dataclass(frozen=True, slots=True)
class LiveReport:
    """What happened during :meth:`LiveVehicle.run` (counts since the start)."""

    stop_reason: str  # "duration", "path end", "stopped", "cancelled" or "error"
    duration: float  # simulated (= real) s
    ticks: int
    late_ticks: int  # physics ticks started more than half a period late
    skipped_ticks: int  # ticks integrated without sensor output after a stall > 0.25 s
    max_lateness: float  # s
    epochs_written: int
    epochs_dropped: int  # the pty refused them
    epochs_paused: int  # not produced: pause_gnss(True)
    serial_bytes_written: int
    serial_bytes_flushed: int  # unread backlog discarded
    serial_bytes_received: int  # what the daemon wrote to the port (read and ignored)
    nmea_injected: int
    frames_sent: Mapping[str, int]  # per DBC message name, plus "injected"
    send_failures: int
    encode_errors: int
    setpoints_enabled: int
    setpoints_disabled: int
    setpoints_rejected: int
    status_frames: int  # CTRL_STATUS accepted
    rejections: Mapping[str, int]  # every rejected received frame, per canproto reason
    engaged_ticks: int
    manual_ticks: int
    disengagements: int  # engaged -> manual transitions
    off_path_ticks: int  # no row: O outside the tracker's capture distance
    rows: tuple[TelemetryRow, ...]
    tool_error: ErrorStats  # |y_T| over every row with a y_T


@dataclass(slots=True)
class _Counts:
    """The shell's own counts (timing and I/O); the rest are the plant's and vehicle side's."""

    ticks: int = 0
    late_ticks: int = 0
    skipped_ticks: int = 0
    max_lateness: float = 0.0
    epochs_written: int = 0
    epochs_dropped: int = 0
    serial_bytes_written: int = 0
    serial_bytes_flushed: int = 0
    serial_bytes_received: int = 0
    send_failures: int = 0
    frames_sent: dict[str, int] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# The live vehicle

_P = ParamSpec("_P")


def _hook(
    method: Callable[Concatenate[VehicleSide, _P], None],
) -> Callable[Concatenate[LiveVehicle, _P], None]:
    """``method`` of the live vehicle's :class:`VehicleSide`, as a method of the live vehicle
    (looked up on the side by name, so a side's subclass, e.g. the ISOBUS tractor's, is used)."""
    name = method.__name__

    @functools.wraps(method)
    def hook(self: LiveVehicle, /, *args: _P.args, **kwargs: _P.kwargs) -> None:
        getattr(self.side, name)(*args, **kwargs)

    return hook


def _vehicle_side(protocol: CanProtocol, settings: LiveSettings, scenario: Scenario) -> VehicleSide:
    if settings.protocol == "isobus":
        from implementd.protocol.isobus import GUIDANCE_TIMEOUT
        from implementd.sim.tractor import TractorSettings, TractorSide

        model = scenario.vehicle
        return TractorSide(
            protocol,
            settings.peer_settings(scenario),
            TractorSettings(
                wheelbase=model.wheelbase,
                max_steering_angle=model.max_steering_angle,
                # the simulated ECU's set-point timeout; ISO 11783-7's 150 ms at the least
                guidance_timeout=max(settings.setpoint_timeout, GUIDANCE_TIMEOUT),
            ),
        )
    return VehicleSide(protocol, settings.peer_settings(scenario))


class LiveVehicle:
    """The simulated vehicle on a pty (NMEA) and a CAN bus, in real time. See the module doc.

    ``run()`` opens the interfaces, runs until ``duration`` s, the path's end, :meth:`stop` or
    cancellation, closes everything (the symlink is removed) and returns the report; on
    cancellation it cleans up and re-raises (:meth:`report` still works). It runs once.
    The fault hooks are the vehicle side's (:attr:`side`); they may be called at any time,
    also before ``run()``.
    """

    def __init__(
        self,
        scenario: Scenario,
        run: Run,
        settings: LiveSettings,
        *,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        logger: Any = None,
    ) -> None:
        self.scenario = scenario
        self.run_spec = run
        self.settings = settings
        self._clock = clock
        self._wall_clock = wall_clock
        self._log: Any = logger if logger is not None else structlog.get_logger(__name__)
        self._protocol: CanProtocol = load_protocol(settings.dbc)
        self._speed = settings.speed if settings.speed is not None else scenario.speed
        if not 0.0 < self._speed <= MAX_SPEED:
            raise ConfigError("speed", f"must be in (0, {MAX_SPEED:g}] m/s, got {self._speed!r}")
        self.side = _vehicle_side(self._protocol, settings, scenario)
        self.plant = SimulatedPlant(
            scenario, run, self.side, speed=self._speed, now=clock(), max_rows=settings.max_rows
        )
        self._counts = _Counts()
        self._epochs: deque[GnssEpoch] = deque(maxlen=_EPOCH_HISTORY)
        self._stop_requested = False
        self._started = False
        self._stop_reason = "not started"
        self._t = 0.0
        self._ready = asyncio.Event()
        self._opened = False
        self._device: str | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._bus: can.BusABC | None = None
        self._reader_loop: asyncio.AbstractEventLoop | None = None

    # -- fault injection: the vehicle side's hooks, called on the running simulator ------

    pause_gnss = _hook(VehicleSide.pause_gnss)
    set_fix_quality = _hook(VehicleSide.set_fix_quality)
    set_override = _hook(VehicleSide.set_override)
    set_ecu_fault = _hook(VehicleSide.set_ecu_fault)
    set_autosteer_available = _hook(VehicleSide.set_autosteer_available)
    set_encoder_valid = _hook(VehicleSide.set_encoder_valid)
    set_speed_valid = _hook(VehicleSide.set_speed_valid)
    set_silent = _hook(VehicleSide.set_silent)
    inject_nmea = _hook(VehicleSide.inject_nmea)
    inject_can = _hook(VehicleSide.inject_can)

    def stop(self) -> None:
        """Ask :meth:`run` to finish after the current tick (stop_reason "stopped")."""
        self._stop_requested = True

    # -- observation -----------------------------------------------------------------------

    async def wait_ready(self) -> None:
        """Return once the pty, the symlink and the bus are open; raise RuntimeError if
        :meth:`run` ended before that (its own exception tells why)."""
        await self._ready.wait()
        if not self._opened:
            raise RuntimeError("the live vehicle did not start")

    @property
    def device(self) -> str | None:
        """The pty slave's name (what ``serial_link`` points to), None when not running."""
        return self._device

    @property
    def datum(self) -> Datum:
        return self.side.settings.datum

    @property
    def speed(self) -> float:
        return self._speed

    @property
    def truth(self) -> LiveTruth:
        """Ground truth at the latest tick."""
        return self.plant.truth

    @property
    def rows(self) -> tuple[TelemetryRow, ...]:
        return self.plant.rows

    @property
    def epochs(self) -> tuple[GnssEpoch, ...]:
        """The latest GNSS epochs produced (at most 4096), oldest first."""
        return tuple(self._epochs)

    @property
    def controller_status(self) -> ControllerStatus | None:
        """The daemon's latest accepted CTRL_STATUS frame."""
        return self.side.controller_status

    def report(self) -> LiveReport:
        plant = self.plant
        values: dict[str, Any] = {}
        for part in (self._counts, self.side.counts):
            values.update((f.name, getattr(part, f.name)) for f in fields(part))
        values.update(
            stop_reason=self._stop_reason,
            duration=self._t,
            frames_sent=MappingProxyType(values["frames_sent"].copy()),
            rejections=MappingProxyType(values["rejections"]),
            engaged_ticks=plant.engaged_ticks,
            manual_ticks=plant.manual_ticks,
            disengagements=plant.disengagements,
            off_path_ticks=plant.off_path_ticks,
            rows=plant.rows,
            tool_error=plant.tool_error_stats(),
        )
        return LiveReport(**{f.name: values[f.name] for f in fields(LiveReport)})

    # -- running ---------------------------------------------------------------------------

    async def run(self, duration: float | None = None) -> LiveReport:
        """Run in real time; see the class doc. ``duration`` in s (None: no limit)."""
        if duration is not None and not (math.isfinite(duration) and duration >= 0.0):
            raise ConfigError("duration", f"must be a finite number of s >= 0, got {duration!r}")
        if self._started:
            raise RuntimeError("LiveVehicle.run() can be called only once")
        self._started = True
        loop = asyncio.get_running_loop()
        notifier: can.Notifier | None = None
        self._stop_reason = "error"
        try:
            self._open_pty(loop)
            self._bus = self._open_bus()
            # A short receive timeout keeps Notifier.stop() (which joins its thread) quick.
            notifier = can.Notifier(self._bus, [self._on_frame], timeout=0.05, loop=loop)
            datum = self.datum
            self._log.info(
                "live.started",
                serial_link=str(self.settings.serial_link),
                device=self._device,
                can_interface=self.settings.can_interface,
                can_channel=self.settings.can_channel,
                scenario=self.scenario.name,
                speed=self._speed,
                datum=(datum.latitude_deg, datum.longitude_deg, datum.height_m),
            )
            self._opened = True
            self._ready.set()
            self._stop_reason = await self._loop(loop, duration)
        except asyncio.CancelledError:
            self._stop_reason = "cancelled"
            raise
        finally:
            self._ready.set()  # wake wait_ready() even when opening failed
            if notifier is not None:
                await asyncio.to_thread(notifier.stop, 1.0)
            self._close()
            report = self.report()
            self._log.info(
                "live.stopped",
                reason=self._stop_reason,
                duration=round(self._t, 3),
                epochs_written=report.epochs_written,
                epochs_dropped=report.epochs_dropped,
                setpoints_enabled=report.setpoints_enabled,
                setpoints_disabled=report.setpoints_disabled,
                setpoints_rejected=report.setpoints_rejected,
                late_ticks=report.late_ticks,
            )
        return report

    async def _loop(self, loop: asyncio.AbstractEventLoop, duration: float | None) -> str:
        period = 1.0 / self.settings.physics_rate
        start = loop.time()
        tick = 0
        counts = self._counts
        plant = self.plant
        while True:
            t = tick * period
            self._t = t
            end = self._tick(t)
            counts.ticks += 1
            if end is not None:
                return end
            if duration is not None and t + 0.5 * period >= duration:
                return "duration"
            if self._stop_requested:
                return "stopped"
            plant.advance(period)
            tick += 1
            deadline = start + tick * period
            delay = deadline - loop.time()
            # Always yield, even when late, so received frames get handled between ticks.
            await asyncio.sleep(max(0.0, delay))
            lateness = loop.time() - deadline
            if lateness > counts.max_lateness:
                counts.max_lateness = lateness
            if lateness > 0.5 * period:
                counts.late_ticks += 1
            if lateness > _MAX_CATCH_UP:
                # A stall (suspended process, swapping): the vehicle went on moving, but the
                # sensors were not sampling. Integrate the gap in one go instead of replaying
                # it as a burst of stale frames and epochs.
                skip = int(lateness / period)
                plant.advance(skip * period)
                tick += skip
                counts.skipped_ticks += skip
                self._log.warning("live.stalled", seconds=round(lateness, 3), skipped_ticks=skip)

    def _tick(self, t: float) -> str | None:
        encode_errors = self.side.encode_errors
        result = self.plant.tick(t, self._clock())
        out = result.output
        for frame in out.frames:
            if frame.kind is None:
                self._send(frame.message, frame.name)
        for raw in out.injected_nmea:
            self._serial_write(raw)
        if out.epoch is not None:
            self._write_epoch(out.epoch)
        if result.ecu_changed:
            decision = out.decision
            self._log.info(
                "live.ecu",
                t=round(t, 3),
                engaged=decision.engaged,
                reason=None if decision.reason is None else decision.reason.value,
                angle=decision.request,
            )
        if encode_errors == 0 and self.side.encode_errors > 0:
            # A reading the DBC cannot carry: a real sensor would flag its value invalid.
            self._log.warning("live.encode_failed", error=self.side.last_encode_error)
        for frame in out.frames:
            if frame.kind is not None:
                self._send(frame.message, frame.name)
        return result.end

    # -- GNSS ------------------------------------------------------------------------------

    def _write_epoch(self, epoch: GnssOutput) -> None:
        written = self._serial_write(epoch.data)
        if written:
            self._counts.epochs_written += 1
        else:
            self._counts.epochs_dropped += 1
        sample = epoch.measured
        up = self.side.settings.antenna.z
        geodetic = (
            None
            if epoch.quality == 0
            else enu_to_geodetic(sample.east, sample.north, up, self.datum)
        )
        truth = self.plant.truth
        self._epochs.append(
            GnssEpoch(
                t=epoch.t,
                utc_seconds=epoch.utc_seconds,
                quality=epoch.quality,
                true_east=truth.antenna[0],
                true_north=truth.antenna[1],
                true_yaw=truth.pose.yaw,
                measured=sample,
                latitude_deg=None if geodetic is None else geodetic[0],
                longitude_deg=None if geodetic is None else geodetic[1],
                height_m=None if geodetic is None else geodetic[2],
                written=written,
            )
        )

    def _serial_write(self, data: bytes) -> bool:
        master, slave = self._master, self._slave
        if master is None or slave is None:
            return False
        try:
            waiting = struct.unpack("i", fcntl.ioctl(slave, termios.TIOCINQ, b"\0\0\0\0"))[0]
            if waiting > self.settings.serial_backlog:
                termios.tcflush(slave, termios.TCIFLUSH)
                if self._counts.serial_bytes_flushed == 0:
                    self._log.warning("live.serial_backlog_flushed", bytes=waiting)
                self._counts.serial_bytes_flushed += waiting
            written = os.write(master, data)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as err:
            self._log.warning("live.serial_write_failed", error=str(err))
            return False
        self._counts.serial_bytes_written += written
        return written == len(data)

    def _drain_master(self) -> None:
        # The daemon may write to its port (receiver configuration); read it so it never blocks.
        master = self._master
        if master is None:
            return
        try:
            self._counts.serial_bytes_received += len(os.read(master, 4096))
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            pass

    def _open_pty(self, loop: asyncio.AbstractEventLoop) -> None:
        link = self.settings.serial_link
        if not link.parent.is_dir():
            raise ConfigError("serial_link", f"directory {link.parent} does not exist")
        if link.exists() and not link.is_symlink():
            raise ConfigError(
                "serial_link", f"{link} exists and is not a symlink; not replacing it"
            )
        self.side.utc0 = math.fmod(self._wall_clock(), _SECONDS_PER_DAY)
        master, slave = os.openpty()
        self._master, self._slave = master, slave
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._device = os.ttyname(slave)
        tmp = link.with_name(f".{link.name}.{os.getpid()}.tmp")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        try:
            os.symlink(self._device, tmp)
            os.replace(tmp, link)
        except OSError as err:
            raise ConfigError("serial_link", f"cannot create the symlink {link}: {err}") from err
        loop.add_reader(master, self._drain_master)
        self._reader_loop = loop

    # -- CAN -------------------------------------------------------------------------------

    def _open_bus(self) -> can.BusABC:
        s = self.settings
        try:
            bus: can.BusABC = can.Bus(
                interface=s.can_interface,
                channel=s.can_channel,
                bitrate=s.can_bitrate,
                receive_own_messages=False,
                can_filters=self.side.receive_filters(),
            )
        except (can.CanError, OSError, ValueError, ImportError) as err:
            raise ConfigError(
                "can_interface", f"cannot open {s.can_interface} channel {s.can_channel!r}: {err}"
            ) from err
        return bus

    def _send(self, msg: can.Message, name: str) -> None:
        bus = self._bus
        if bus is None:
            return
        try:
            bus.send(msg, timeout=0.0)
        except (can.CanError, OSError) as err:
            self._counts.send_failures += 1
            if self._counts.send_failures == 1:
                self._log.warning("live.send_failed", message=name, error=str(err))
            return
        sent = self._counts.frames_sent
        sent[name] = sent.get(name, 0) + 1

    def _on_frame(self, msg: can.Message) -> None:
        verdict = self.side.on_frame(msg, self._clock())
        if verdict.reason is not None and verdict.kind is MessageKind.STEER_CMD:
            self._log.debug("live.setpoint_rejected", reason=verdict.reason.value)

    # -- cleanup ---------------------------------------------------------------------------

    def _close(self) -> None:
        if self._bus is not None:
            with contextlib.suppress(Exception):
                self._bus.shutdown()
            self._bus = None
        link = self.settings.serial_link
        device = self._device
        if device is not None:
            with contextlib.suppress(OSError):
                if link.is_symlink() and os.readlink(link) == device:
                    link.unlink()
        master, slave = self._master, self._slave
        self._master = self._slave = None
        self._device = None
        if master is not None:
            if self._reader_loop is not None:
                with contextlib.suppress(Exception):
                    self._reader_loop.remove_reader(master)
            with contextlib.suppress(OSError):
                os.close(master)
        if slave is not None:
            with contextlib.suppress(OSError):
                os.close(slave)
