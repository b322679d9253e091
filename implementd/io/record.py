"""Record the path a person drives, for teach and repeat (``implementd record OUT.csv``).

Theory of operation
-------------------
The asyncio shell around the sans-IO :class:`implementd.core.recorder.PathRecorder`. The GNSS
receiver is read exactly as the daemon reads it (:class:`~implementd.io.serial_gnss.
GnssSerialSource` on the configuration's ``[gnss]`` port and baud rate, exclusive access, so
it cannot run while the daemon holds the port); each decoded event goes to the recorder, and
each point it keeps is appended to OUT at once: the file starts with a few ``#`` comment lines
and the header ``lat,lon,height`` (the WGS84 path CSV of :mod:`implementd.core.path`), every point
line is flushed when written and the file is ``fsync``'ed at most once a second, so Ctrl-C, a
crash or a power cut keeps what was driven. A gap (RTK lost while moving) is written as a
comment line before the point that ends it.

Recording stops on SIGINT or SIGTERM or after ``--duration`` s; then a summary is printed
(points, length, epochs skipped and why, gaps) and OUT is loaded back with the daemon's path
settings to say whether it can be followed (length, smallest radius, H5 for the configured
implement). OUT is never overwritten unless ``--force`` is given, and is checked before the port
is opened (a directory, a missing or unwritable place: one line, exit 2); a port that does not
exist yet is said to be waited for at once; a recording that kept no point leaves no file.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import structlog

from implementd.core.recorder import (
    CSV_HEADER,
    PathRecorder,
    RecordedPoint,
    RecordPoint,
    format_point,
)
from implementd.core.selection import h5_policy, tightest
from implementd.errors import ImplementdError
from implementd.formats.config import DaemonConfig
from implementd.io.files import load_configured_path, prepare_output_file
from implementd.io.serial_gnss import GnssSerialSource, SerialSettings
from implementd.protocol.gnss import GnssReceiver, make_receiver
from implementd.protocol.nmea import NmeaEvent, NmeaReceiver

__all__ = ["RecordSummary", "record"]

_SYNC_INTERVAL = 1.0  # s between fsyncs of OUT
_PROGRESS_INTERVAL = 5.0  # s between progress lines


@dataclass(frozen=True, slots=True)
class RecordSummary:
    """What a recording produced; ``loaded`` says whether OUT reads back as a path."""

    file: Path
    points: int
    length: float
    epochs: int
    skipped_quality: int  # fixes received with a quality other than RTK fixed
    skipped_no_fix: int  # GGA without a fix (rejected by the NMEA receiver)
    unpaired: int
    headings_skipped: int
    reversing: int
    gaps: int
    loaded: bool
    message: str

    @property
    def skipped(self) -> int:
        return self.skipped_quality + self.skipped_no_fix + self.unpaired + self.headings_skipped


class _CsvSink:
    """OUT, written point by point: flushed at once, fsync'ed at most every second."""

    def __init__(self, handle: TextIO, clock: Callable[[], float]) -> None:
        self._handle = handle
        self._clock = clock
        self._synced_at = -math.inf

    def line(self, text: str) -> None:
        self._handle.write(text + "\n")
        self._handle.flush()
        now = self._clock()
        if now - self._synced_at >= _SYNC_INTERVAL:
            self.sync()
            self._synced_at = now

    def sync(self) -> None:
        self._handle.flush()
        os.fsync(self._handle.fileno())


async def record(
    config: DaemonConfig,
    out_file: Path,
    *,
    point: RecordPoint,
    spacing: float,
    duration: float | None = None,
    port: str | None = None,
    force: bool = False,
    stop: asyncio.Event | None = None,
    install_signal_handlers: bool = True,
    clock: Callable[[], float] = time.monotonic,
    out: TextIO = sys.stdout,
) -> RecordSummary:
    """Record until ``stop`` is set, a signal, or ``duration``; see the module docstring."""
    recorder = PathRecorder(
        config.vehicle.antenna,
        config.implement,
        point,
        spacing,
        pairing_window=config.gnss.pairing_window,
        receiver_latency=config.gnss.receiver_latency,
    )
    settings = SerialSettings(port=port or config.gnss.port, baudrate=config.gnss.baudrate)
    nmea = make_receiver(
        config.gnss.protocol,
        max_line_length=config.gnss.max_line_length,
        baseline_azimuth=config.gnss.baseline_azimuth,
    )
    prepare_output_file(out_file, force=force, what="recording")
    handle = out_file.open("w" if force else "x", encoding="utf-8", newline="\n")
    sink = _CsvSink(handle, clock)
    stop = stop if stop is not None else asyncio.Event()
    loop = asyncio.get_running_loop()
    signals = (signal.SIGINT, signal.SIGTERM) if install_signal_handlers else ()
    for signum in signals:
        loop.add_signal_handler(signum, stop.set)

    write_error: list[OSError] = []

    def on_event(event: NmeaEvent) -> None:
        kept = recorder.on_event(event)
        if kept is not None and not write_error:
            try:
                _write_point(sink, kept, out, first=recorder.stats.points == 1)
            except OSError as err:  # disk full, USB stick pulled: stop, keep what is there
                write_error.append(err)
                stop.set()

    def on_bytes(data: bytes, at: float) -> None:
        for event in nmea.feed(data, at):
            on_event(event)

    def on_lost(at: float, keep_pending: bool) -> None:
        events = nmea.flush(at)
        if keep_pending:
            for event in events:
                on_event(event)

    source = GnssSerialSource(settings, on_bytes, on_lost, clock=clock, logger=_quiet_logger())
    what = (
        f"implement '{config.implement.name}' point T (Ts={config.implement.ts:+.3f} m, "
        f"Ty={config.implement.ty:+.3f} m)"
        if point is RecordPoint.TOOL
        else "rear-axle midpoint O"
    )
    try:
        sink.line(
            f"# implementd record: the {what}, a point every {spacing:g} m, RTK-fixed epochs "
            f"only; antenna lever arm ({config.vehicle.antenna.x:g}, "
            f"{config.vehicle.antenna.y:g}, {config.vehicle.antenna.z:g}) m"
        )
        started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        sink.line(f"# started {started} from {settings.port}")
        sink.line(CSV_HEADER)
        print(
            f"recording the {what} to {out_file} from {settings.port} at {settings.baudrate} "
            "baud; Ctrl-C to stop",
            file=out,
        )
        if "://" not in settings.port and not os.path.exists(settings.port):
            print(
                f"  {settings.port} does not exist (yet): waiting for it to appear "
                "(receiver unplugged? another port with --port)",
                file=out,
                flush=True,
            )
        task = asyncio.create_task(source.run(), name="gnss")
        waiter = asyncio.create_task(stop.wait())
        began = loop.time()
        try:
            while not stop.is_set():
                timeout = _PROGRESS_INTERVAL
                if duration is not None:
                    timeout = min(timeout, began + duration - loop.time())
                    if timeout <= 0.0:
                        break
                await asyncio.wait(
                    [waiter, task], timeout=timeout, return_when=asyncio.FIRST_COMPLETED
                )
                if task.done():
                    task.result()  # run() only returns by close(): re-raise what ended it
                if not stop.is_set():
                    _progress(recorder, source, nmea, out)
        finally:
            waiter.cancel()
            source.close()
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            if not write_error:
                sink.sync()
    finally:
        with contextlib.suppress(OSError):
            handle.close()
        for signum in signals:
            loop.remove_signal_handler(signum)
    if write_error:
        print(f"recording stopped: cannot write {out_file}: {write_error[0]}", file=out)
    return _summarise(recorder, nmea, config, out_file, out)


def _quiet_logger() -> structlog.typing.FilteringBoundLogger:
    # The serial source's open/loss events are shown by the progress lines; errors only here.
    logger: structlog.typing.FilteringBoundLogger = structlog.wrap_logger(
        structlog.PrintLogger(sys.stderr),
        wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR),
        processors=[structlog.processors.add_log_level, structlog.dev.ConsoleRenderer()],
    )
    return logger


def _write_point(sink: _CsvSink, point: RecordedPoint, out: TextIO, *, first: bool) -> None:
    if point.gap is not None:
        gap = point.gap
        note = (
            f"gap: {gap.distance:.2f} m over {gap.duration:.1f} s without an RTK-fixed epoch "
            f"({gap.epochs_lost} fixes skipped); the path joins it with a straight line"
        )
        sink.line(f"# {note}")
        print(f"  {note}", file=out)
    sink.line(format_point(point))
    if first:
        print(
            f"  first RTK-fixed epoch: {point.latitude_deg:.8f}, {point.longitude_deg:.8f}",
            file=out,
        )


def _no_fix(receiver: NmeaReceiver | GnssReceiver) -> int:
    stats = receiver.stats
    return stats.get("rejected.NO_FIX", 0) + stats.get("ubx.rejected.NO_FIX", 0)


def _progress(
    recorder: PathRecorder, source: GnssSerialSource, nmea: NmeaReceiver | GnssReceiver, out: TextIO
) -> None:
    stats = recorder.stats
    serial = source.stats
    if not serial["connected"]:
        state = f"waiting for the receiver ({serial['last_error'] or 'opening'})"
    elif stats.epochs == 0:
        state = "connected, no RTK-fixed epoch yet"
    else:
        state = "recording"
    skipped = stats.fixes_skipped + _no_fix(nmea)
    print(
        f"  {state}: {stats.points} points, {stats.length:.1f} m, {skipped} fixes skipped",
        file=out,
    )


def _summarise(
    recorder: PathRecorder,
    nmea: NmeaReceiver | GnssReceiver,
    config: DaemonConfig,
    file: Path,
    out: TextIO,
) -> RecordSummary:
    stats = recorder.stats
    no_fix = _no_fix(nmea)
    print(
        f"stopped: {stats.points} points, {stats.length:.1f} m; {stats.epochs} RTK-fixed epochs; "
        f"skipped: {stats.fixes_skipped} fixes not RTK-fixed, {no_fix} without a fix, "
        f"{stats.epochs_unpaired} unpaired sentences, {stats.headings_skipped} invalid "
        f"headings; {stats.reversing} epochs reversing; {stats.gaps} gaps",
        file=out,
    )
    loaded = False
    if stats.points == 0:
        with contextlib.suppress(FileNotFoundError):
            file.unlink()
        message = f"nothing recorded (no RTK-fixed epoch): {file} removed"
    else:
        try:
            path = load_configured_path(file, config.path)
        except ImplementdError as err:
            message = f"{file} does not load as a path: {err}"
        else:
            loaded = True
            curvature = path.max_abs_curvature
            radius = "inf" if curvature <= 0.0 else f"{1.0 / curvature:.2f}"
            message = (
                f"{file}: a path of {path.length:.1f} m, smallest radius {radius} m; "
                f"{h5_policy(config.control.law, config.implement, tightest(path)).message}"
            )
    print(message, file=out)
    return RecordSummary(
        file=file,
        points=stats.points,
        length=stats.length,
        epochs=stats.epochs,
        skipped_quality=stats.fixes_skipped,
        skipped_no_fix=no_fix,
        unpaired=stats.epochs_unpaired,
        headings_skipped=stats.headings_skipped,
        reversing=stats.reversing,
        gaps=stats.gaps,
        loaded=loaded,
        message=message,
    )
