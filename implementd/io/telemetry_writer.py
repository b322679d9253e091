"""The daemon's telemetry file: one row per control tick, rotated by size, flushed off the loop.

Theory of operation
-------------------
Rows. :func:`row_from_snapshot` turns one tick (:class:`~implementd.core.connection.Snapshot`)
into the simulator's telemetry row (:mod:`implementd.formats.telemetry`: SI units, angles in
radians) plus ``mode`` (the supervisor's mode), ``fault`` (the first root fault, in the order
of :class:`~implementd.core.supervisor.Fault`, or empty) and the sliding observer's
``beta_rear``, ``beta_front`` (rad, empty before its first epoch) and ``compensation`` (the
law's form: off, active, plain-not-converged, ...; :mod:`implementd.core.sliding_laws`). Unlike the
simulator's, a daemon's file holds what the daemon *believed*, not ground truth: ``x``, ``y``,
``psi`` and ``v`` are the estimated pose and speed of O at the tick, ``s``, ``lat_err``,
``ang_err`` and ``curvature`` its projection onto the path, and ``tool_err`` the implement's
lateral error y_T as the supervisor and CTRL_STATUS see it (:attr:`Snapshot.tool_lateral`: the
law's y_T, or the projection of the *estimated* T when the law computed none). ``delta_cmd`` is
the commanded angle while the command is enabled and empty otherwise; ``delta_meas`` the
encoder's. A value the daemon did not have (no pose yet, no match) is an empty field, never
``nan``. ``implementd report`` reads these files like the simulator's (extra columns are kept
in ``Telemetry.extra``).

Never block the control loop. :meth:`TelemetryWriter.write` only formats the line and appends
it to a bounded in-memory queue (the oldest lines are dropped, and counted, if the disk stalls
for longer than the queue holds). :meth:`TelemetryWriter.run`, a task on the same loop, hands
the queued lines every ``flush_interval`` seconds to one dedicated worker thread, which writes
them, flushes and ``os.fsync``\\ s the file: a crash or power cut loses at most the last
``flush_interval`` (plus one flush's duration) of rows. One worker thread keeps batches in
order; it is the only code that touches the file.

Rotation, like logrotate's: before a line would take the file past ``max_bytes``, the file is
closed and renamed ``file`` -> ``file.1`` -> ... -> ``file.<backups>`` (the oldest falls off; with
``backups = 0`` the file is just replaced), and a new ``file`` is started with the header, so
every file is readable on its own. Each daemon start also begins a new file (an existing
non-empty ``file`` is rotated first): the ``t`` column restarts at 0 with every run. An optional
``meta`` mapping is written as the ``<file>.meta.json`` sidecar of every file and rotated with it.
Only a regular file is ever renamed: a ``file`` that is a device (``/dev/null``) or a FIFO (a
log collector reading it) is written without rotation, and a directory there is a write error
(counted, logged), never moved.

Errors. A write that fails (disk full, read-only remount, directory gone) is counted and logged
and never raised into the loop; the file is truncated back to its last fsync'ed size (so no
half-written line is left in it), reopened on the next flush, and the lines of the failed
batch are counted as lost. A crash can still leave a partial last line; :func:`read_telemetry`
drops an unterminated last line.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import errno
import io
import json
import math
import operator
import os
import stat
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields as dataclass_fields
from pathlib import Path
from typing import Any, TypedDict

import structlog
from structlog.typing import FilteringBoundLogger

from implementd.core.connection import Snapshot
from implementd.core.controller import ControlSettings
from implementd.core.path import Path as TrackPath
from implementd.errors import ConfigError
from implementd.formats.audit import (
    LAW_HEADER,
    TICK_HEADER,
    LawColumns,
    path_fields,
    settings_fields,
)
from implementd.formats.telemetry import TELEMETRY_HEADER, TelemetryRow, first_fault, meta_path
from implementd.io.durable import fsync_directory

__all__ = [
    "DAEMON_TELEMETRY_HEADER",
    "TelemetryTap",
    "TelemetryWriter",
    "TelemetryWriterStats",
    "first_fault",
    "format_line",
    "row_from_snapshot",
]

DAEMON_TELEMETRY_HEADER: tuple[str, ...] = (*TELEMETRY_HEADER, *TICK_HEADER)

ESTIMATES_NOTE = (
    "daemon telemetry: x, y, psi, v, s, lat_err, ang_err, curvature and tool_err are the "
    "daemon's estimates (GNSS + dead reckoning), not ground truth"
)

_MIN_MAX_BYTES = 4096  # the header (~600 bytes) and a long row (a predictive preview) fit
_NAN = math.nan
_NO_LAW_COLUMNS = "," * (len(LAW_HEADER) - 1)
# A row's values in column order, read as they are: ``dataclasses.astuple`` deep-copies each
# field (45 of format_line's 80 us a row, i.e. of each tick, on this machine).
_ROW_VALUES = operator.attrgetter(*(f.name for f in dataclass_fields(TelemetryRow)))


# --------------------------------------------------------------------------------------------
# Rows (pure)


def _number(value: float | None) -> float:
    return _NAN if value is None or not math.isfinite(value) else value


def _optional(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else value


def row_from_snapshot(
    snap: Snapshot, t0: float, *, segment: str = ""
) -> tuple[TelemetryRow, str, str]:
    """One tick's snapshot as a telemetry row (the daemon's estimates), its mode and first fault.

    ``t = snap.at - t0`` (monotonic seconds). Unknown numbers are NaN in the row (written as
    empty fields by :func:`format_line`); optional ones (``tool_err``, ``delta_cmd``) are None.
    ``tool_err`` is the snapshot's y_T (the one the supervisor and CTRL_STATUS use);
    ``segment`` the path's segment name at s (``snap.segment``) unless one is given.
    """
    row = TelemetryRow(
        t=snap.at - t0,
        s=_number(snap.s),
        segment=segment or snap.segment or "",
        x=_number(snap.x),
        y=_number(snap.y),
        psi=_number(snap.yaw),
        lat_err=_number(snap.lateral),
        ang_err=_number(snap.angular),
        curvature=_number(snap.curvature),
        tool_err=_optional(snap.tool_lateral),
        delta_cmd=_optional(snap.angle) if snap.enabled else None,
        delta_meas=_number(snap.measured_angle),
        v=_number(snap.speed),
    )
    fault = snap.first_fault
    return row, snap.mode.value, "" if fault is None else fault.value


def sliding_columns(snap: Snapshot) -> tuple[str, str, str]:
    """The sliding observer's beta_R, beta_F (rad, empty before an estimate) and the law's form."""

    def angle(value: float | None) -> str:
        return "" if value is None or not math.isfinite(value) else f"{value:.6f}"

    return angle(snap.beta_rear), angle(snap.beta_front), snap.compensation


def format_line(
    row: TelemetryRow,
    mode: str,
    fault: str,
    sliding: tuple[str, str, str] = ("", "", ""),
    law: str = _NO_LAW_COLUMNS,
) -> str:
    """The CSV line (with its newline) for :data:`DAEMON_TELEMETRY_HEADER`; NaN -> empty.

    ``law`` is the row's law columns as :class:`~implementd.formats.audit.LawColumns` formats
    them (no field there needs quoting); by default all empty.
    """
    fields = [
        "" if isinstance(value, float) and not math.isfinite(value) else text
        for value, text in zip(_ROW_VALUES(row), row.as_csv(), strict=True)
    ]
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator=",").writerow([*fields, mode, fault, *sliding])
    return f"{buffer.getvalue()}{law}\n"


def _header_bytes() -> bytes:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerow(DAEMON_TELEMETRY_HEADER)
    return buffer.getvalue().encode("utf-8")


# --------------------------------------------------------------------------------------------
# The writer


class _WriterCounters(TypedDict):
    """What a :class:`TelemetryWriter`'s worker thread counts, in one dict it updates in place
    (copied into :attr:`TelemetryWriter.stats`). The rows queued and dropped are attributes of
    their own: :meth:`TelemetryWriter.write` updates them on the loop with every row, and a
    plain attribute is the cheaper update there."""

    rows_written: int  # written and fsync'ed
    rows_lost: int  # in a batch whose write failed
    write_errors: int
    rotations: int
    flushes: int
    max_flush_seconds: float
    last_error: str | None


class TelemetryWriterStats(_WriterCounters):
    """A snapshot of :attr:`TelemetryWriter.stats` (counts of rows unless said otherwise)."""

    file: str
    rows_queued: int  # accepted by write()
    rows_dropped: int  # pushed out of a full queue, or written after close()
    pending: int  # queued, not yet handed to the worker


def _rotated(file: Path, index: int) -> Path:
    return file if index == 0 else file.with_name(f"{file.name}.{index}")


class TelemetryWriter:
    """Buffers telemetry lines on the loop and writes them from one worker thread. See module."""

    def __init__(
        self,
        file: str | os.PathLike[str],
        *,
        max_bytes: int,
        backups: int,
        flush_interval: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        max_pending: int = 65_536,
        meta: Mapping[str, Any] | None = None,
        logger: FilteringBoundLogger | None = None,
    ) -> None:
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, int):
            raise ConfigError("telemetry.max_bytes", f"must be an integer, got {max_bytes!r}")
        if max_bytes < _MIN_MAX_BYTES:
            raise ConfigError(
                "telemetry.max_bytes", f"must be >= {_MIN_MAX_BYTES} bytes, got {max_bytes}"
            )
        if isinstance(backups, bool) or not isinstance(backups, int) or backups < 0:
            raise ConfigError("telemetry.backups", f"must be an integer >= 0, got {backups!r}")
        if not (math.isfinite(flush_interval) and 0.0 < flush_interval <= 60.0):
            raise ConfigError(
                "telemetry.flush_interval", f"must be in (0, 60] s, got {flush_interval!r}"
            )
        if isinstance(max_pending, bool) or not isinstance(max_pending, int) or max_pending < 1:
            raise ConfigError("telemetry.max_pending", f"must be >= 1, got {max_pending!r}")
        self._file = Path(file)
        self._max_bytes = max_bytes
        self._backups = backups
        self._flush_interval = float(flush_interval)
        self._clock = clock
        # Replaced, never mutated, on the loop (record_change); the worker writes the sidecar
        # whenever the value it last wrote is not the current one.
        self._meta: dict[str, Any] | None = dict(meta) if meta is not None else None
        self._meta_written: dict[str, Any] | None = None
        self._log: FilteringBoundLogger = (
            logger if logger is not None else structlog.get_logger(__name__)
        )
        self._header = _header_bytes()
        self._pending: deque[str] = deque(maxlen=max_pending)
        self._wake = asyncio.Event()
        self._next_flush_at = -math.inf
        self._accepting = True
        self._executor: ThreadPoolExecutor | None = None
        # Worker-side state: touched only by the worker thread, under _io_lock.
        self._io_lock = threading.Lock()
        self._handle: io.BufferedWriter | None = None
        self._size = 0
        self._durable_size = 0
        self._rotatable = True  # the open file is a regular file (others are never renamed)
        self._started = False
        self._closed_file = False
        # Counters (ints: written by one thread, read by the other).
        self._rows_queued = 0
        self._rows_dropped = 0
        self._counters = _WriterCounters(
            rows_written=0,
            rows_lost=0,
            write_errors=0,
            rotations=0,
            flushes=0,
            max_flush_seconds=0.0,
            last_error=None,
        )

    # -- loop side --------------------------------------------------------------------------

    @property
    def stats(self) -> TelemetryWriterStats:
        return TelemetryWriterStats(
            file=str(self._file),
            rows_queued=self._rows_queued,
            rows_dropped=self._rows_dropped,
            pending=len(self._pending),
            **self._counters,
        )

    def write(
        self,
        row: TelemetryRow,
        mode: str,
        fault: str,
        now: float,
        sliding: tuple[str, str, str] = ("", "", ""),
        law: str = _NO_LAW_COLUMNS,
    ) -> None:
        """Queue one row; never blocks, never raises for a full queue (the oldest row goes)."""
        if not self._accepting:
            self._rows_dropped += 1
            return
        if len(self._pending) == self._pending.maxlen:
            self._rows_dropped += 1
        self._pending.append(format_line(row, mode, fault, sliding, law))
        self._rows_queued += 1
        if now >= self._next_flush_at:
            self._wake.set()

    def record_change(self, t: float, values: Mapping[str, Any]) -> None:
        """Add a run-time change (``t`` as in the rows' ``t`` column) to the sidecar's
        ``changes``; written with the next flush. A writer without a sidecar ignores it."""
        meta = self._meta
        if meta is None or not values:
            return
        entry = {"t": round(t, 4), **values}
        self._meta = {**meta, "changes": [*meta.get("changes", ()), entry]}
        self._wake.set()

    def set_meta(self, key: str, value: Any) -> None:
        """Set one sidecar key (written with the next flush); no sidecar: ignored."""
        meta = self._meta
        if meta is not None:
            self._meta = {**meta, key: value}
            self._wake.set()

    async def run(self) -> None:
        """Flush every ``flush_interval`` until cancelled; then flush what is left and close.

        (A task cancelled before it ever ran cannot do that: await :meth:`close` then.)
        """
        try:
            while True:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._wake.wait(), self._flush_interval)
                self._wake.clear()
                await self.flush()
        except asyncio.CancelledError:
            await self.close()
            raise

    async def flush(self) -> None:
        """Hand the queued lines to the worker now and wait until they are written or failed."""
        loop = asyncio.get_running_loop()
        lines = list(self._pending)
        self._pending.clear()
        self._next_flush_at = self._clock() + self._flush_interval
        if not lines and self._started and self._meta is self._meta_written:
            return
        errors = self._counters["write_errors"]
        # Shielded: cancelling this await (run() being cancelled) must not cancel a batch still
        # queued behind another in the worker, or its lines would be neither written nor lost.
        await asyncio.shield(loop.run_in_executor(self._worker(), self._write_batch, lines))
        self._log_errors(errors)

    async def close(self) -> None:
        """Stop accepting rows, write what is queued, close the file and the worker thread."""
        if self._closed_file:
            return
        self._accepting = False
        loop = asyncio.get_running_loop()
        lines = list(self._pending)
        self._pending.clear()
        errors = self._counters["write_errors"]
        await asyncio.shield(loop.run_in_executor(self._worker(), self._finish, lines))
        self._log_errors(errors)
        executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=False)

    def _worker(self) -> ThreadPoolExecutor:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="telemetry")
        return self._executor

    def _log_errors(self, before: int) -> None:
        counters = self._counters
        if counters["write_errors"] == before:
            return
        # 1st, 2nd, 4th, 8th... error: a full disk is visible without flooding the journal.
        for count in range(before + 1, counters["write_errors"] + 1):
            if count & (count - 1) == 0:
                self._log.error(
                    "telemetry_write_failed",
                    file=str(self._file),
                    error=counters["last_error"],
                    errors=counters["write_errors"],
                    rows_lost=counters["rows_lost"],
                )
                break

    # -- worker side ------------------------------------------------------------------------

    def _finish(self, lines: list[str]) -> None:
        self._write_batch(lines)
        with self._io_lock:
            self._close_handle()
            self._closed_file = True

    def _write_batch(self, lines: list[str]) -> None:
        began = self._clock()
        with self._io_lock:
            if self._closed_file:
                self._rows_dropped += len(lines)
                return
            if not lines and self._started and self._meta is self._meta_written:
                return
            done = 0  # lines of this batch that are on disk (fsync'ed)
            unsynced = 0
            try:
                handle = self._open()
                for line in lines:
                    data = line.encode("utf-8")
                    if (
                        self._size + len(data) > self._max_bytes
                        and self._size > len(self._header)
                        and self._rotatable
                    ):
                        self._sync(handle)
                        done += unsynced
                        unsynced = 0
                        self._rotate()
                        handle = self._open()
                    handle.write(data)
                    self._size += len(data)
                    unsynced += 1
                self._sync(handle)
                done += unsynced
                if self._meta is not self._meta_written:
                    self._write_meta()
            except OSError as err:
                self._counters["write_errors"] += 1
                self._counters["last_error"] = f"{type(err).__name__}: {err}"
                self._recover()
            finally:
                counters = self._counters
                counters["rows_written"] += done
                counters["rows_lost"] += len(lines) - done
                counters["flushes"] += 1
                took = self._clock() - began
                counters["max_flush_seconds"] = max(counters["max_flush_seconds"], took)

    def _open(self) -> io.BufferedWriter:
        if self._handle is not None:
            return self._handle
        file = self._file
        file.parent.mkdir(parents=True, exist_ok=True)
        if not self._started:
            # Each start begins a new file; the previous run's becomes file.1. Only a regular
            # file is moved: a directory there fails the open below (a write error).
            with contextlib.suppress(FileNotFoundError):
                status = os.stat(file)
                if stat.S_ISREG(status.st_mode) and status.st_size > 0:
                    self._rotate()
            self._started = True
        handle = open(file, "ab")  # noqa: SIM115 - kept open across batches
        self._handle = handle
        self._rotatable = stat.S_ISREG(os.fstat(handle.fileno()).st_mode)
        # a FIFO cannot seek; it (like a device) starts empty for each reader
        self._size = self._durable_size = handle.seek(0, io.SEEK_END) if self._rotatable else 0
        if self._size == 0:
            handle.write(self._header)
            self._size = len(self._header)
            self._sync(handle)
            if self._meta is not None:
                self._write_meta()
            self._sync_directory()
        return handle

    def _sync(self, handle: io.BufferedWriter) -> None:
        handle.flush()
        try:
            os.fsync(handle.fileno())
        except OSError as err:
            if err.errno != errno.EINVAL:  # EINVAL: a file that cannot be synced (/dev/null)
                raise
        self._durable_size = self._size

    def _write_meta(self) -> None:
        # Written beside the file and renamed over the old sidecar: a reader (or a crash)
        # sees the previous sidecar or the new one, never half of one.
        meta = self._meta
        text = json.dumps({**(meta or {}), "note": ESTIMATES_NOTE}, indent=2, sort_keys=True)
        target = meta_path(self._file)
        temporary = target.with_name(target.name + ".tmp")
        with open(temporary, "w", encoding="utf-8") as handle:
            handle.write(text + "\n")
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, target)
        self._meta_written = meta

    def _sync_directory(self) -> None:
        # Makes a new or renamed file's directory entry durable (power loss after rotation).
        with contextlib.suppress(OSError):
            fsync_directory(self._file.parent)

    def _rotate(self) -> None:
        self._close_handle()
        file = self._file
        if self._backups == 0:
            for victim in (file, meta_path(file)):
                with contextlib.suppress(FileNotFoundError):
                    victim.unlink()
        else:
            for index in range(self._backups - 1, -1, -1):
                source, target = _rotated(file, index), _rotated(file, index + 1)
                for a, b in ((source, target), (meta_path(source), meta_path(target))):
                    with contextlib.suppress(FileNotFoundError):
                        os.replace(a, b)
        self._sync_directory()
        self._counters["rotations"] += 1

    def _close_handle(self) -> None:
        handle, self._handle = self._handle, None
        if handle is not None:
            with contextlib.suppress(OSError):
                handle.close()

    def _recover(self) -> None:
        # Whatever reached the file after the last fsync may end in half a line: cut it off.
        self._close_handle()
        if self._started:
            with contextlib.suppress(OSError):
                os.truncate(self._file, self._durable_size)
        self._size = self._durable_size


class TelemetryTap:
    """The daemon's ``on_tick`` callback: each tick's snapshot as a :class:`TelemetryWriter` row.

    ``t0`` defaults to the first tick's time. Besides the row (with its law columns), it keeps
    the sidecar's record of the run: ``settings`` and ``path`` as the first tick found them,
    then one ``changes`` entry per run-time change (law, gains, geometry, limits, y_T source,
    slip compensation, path), stamped with the ``t`` of the first row computed with it. A
    change is found by identity (the connection swaps frozen values), so a tick without one
    costs two comparisons.
    """

    def __init__(self, writer: TelemetryWriter, *, t0: float | None = None, segment: str = ""):
        self._writer = writer
        self._t0 = t0
        self._segment = segment
        self._law = LawColumns()
        self._settings: ControlSettings | None = None
        self._path: TrackPath | None = None
        self._started = False

    def __call__(self, snap: Snapshot) -> None:
        now = snap.at
        if self._t0 is None:
            self._t0 = now
        settings = snap.settings
        if settings is not self._settings or snap.path is not self._path:
            self._record_change(snap, now - self._t0)
        row, mode, fault = row_from_snapshot(snap, self._t0, segment=self._segment)
        law = (
            _NO_LAW_COLUMNS
            if settings is None
            else self._law(settings, snap.law_tick, snap.command_kind.value)
        )
        self._writer.write(row, mode, fault, now, sliding_columns(snap), law)

    def _record_change(self, snap: Snapshot, t: float) -> None:
        writer = self._writer
        settings, path = snap.settings, snap.path
        new: dict[str, Any] = {}
        if settings is not None:
            new.update(settings_fields(settings))
        new.update(path_fields(path))
        if not self._started:
            self._started = True
            writer.set_meta("settings", {"t": round(t, 4), **new})
        else:
            old: dict[str, Any] = {}
            if self._settings is not None:
                old.update(settings_fields(self._settings))
            old.update(path_fields(self._path))
            writer.record_change(t, {k: v for k, v in new.items() if old.get(k) != v})
        self._settings, self._path = settings, path
