"""The daemon's telemetry file: rows from real ticks, non-blocking writes, fsync'ed flushes,
size rotation, write errors, and ``implementd report`` on the result."""

from __future__ import annotations

import asyncio
import contextlib
import csv
import io
import math
import os
import stat
import statistics
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import replace
from pathlib import Path as FilePath
from typing import Any

import numpy as np
import pytest
from conftest import write_scenario_config
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from structlog.testing import capture_logs

from implementd.core.connection import Connection, Snapshot
from implementd.core.estimation import Pose2D
from implementd.core.geodesy import Datum
from implementd.core.geometry import tool_point
from implementd.core.laws import LawName
from implementd.core.path import MatchStatus, Path, PathTracker
from implementd.core.supervisor import Fault, Mode, root_faults
from implementd.errors import ConfigError
from implementd.formats.audit import LAW_HEADER, audit_file
from implementd.formats.config import DaemonConfig, load_config
from implementd.formats.figures import write_report
from implementd.formats.telemetry import TELEMETRY_HEADER, TelemetryRow, meta_path, read_telemetry
from implementd.io.dbc_file import load_protocol
from implementd.io.files import load_path
from implementd.io.telemetry_writer import (
    DAEMON_TELEMETRY_HEADER,
    ESTIMATES_NOTE,
    TelemetryTap,
    TelemetryWriter,
    first_fault,
    format_line,
    row_from_snapshot,
)
from implementd.protocol.can import CanProtocol, DbcVehicle, RollingCounter
from implementd.sim.demo import write_path_csv
from implementd.sim.live import epoch_sentences
from implementd.sim.offline import TruthTrackers, start_state, true_tool_error
from implementd.sim.peer import PeerSettings, VehicleSide
from implementd.sim.scenario import load_scenario
from implementd.sim.vehicle import SimulatedVehicle

pytestmark = pytest.mark.timeout(60)

REPO = FilePath(__file__).resolve().parents[1]
SCENARIO = REPO / "config" / "scenarios" / "live-short.toml"
DATUM = Datum(45.7597, 3.1106, 400.0)
HEADER_LINE = ",".join(DAEMON_TELEMETRY_HEADER)


def run(body: Callable[[], Awaitable[Any]], timeout: float = 30.0) -> Any:
    async def guarded() -> Any:
        return await asyncio.wait_for(body(), timeout)

    return asyncio.run(guarded())


def numbered_row(k: int) -> TelemetryRow:
    """A row whose t is its sequence number (to check order and loss across files)."""
    return TelemetryRow(
        t=float(k),
        s=0.1 * k,
        segment="",
        x=1.0,
        y=2.0,
        psi=0.1,
        lat_err=0.01,
        ang_err=-0.02,
        curvature=0.0,
        tool_err=0.03,
        delta_cmd=None if k % 3 == 0 else 0.05,
        delta_meas=0.04,
        v=0.75,
    )


def writer(file: FilePath, **kwargs: Any) -> TelemetryWriter:
    options: dict[str, Any] = {"max_bytes": 100_000, "backups": 2, "flush_interval": 0.05}
    options.update(kwargs)
    return TelemetryWriter(file, **options)


def written(file: FilePath, count: int, **kwargs: Any) -> TelemetryWriter:
    """A writer on ``file`` (``writer``'s settings and ``kwargs``) that wrote rows 0 ..
    ``count - 1`` at one instant and was closed."""

    async def body() -> TelemetryWriter:
        w = writer(file, **kwargs)
        for k in range(count):
            w.write(numbered_row(k), "engaged", "", now=0.0)
        await w.close()
        return w

    result: TelemetryWriter = run(body)
    return result


def chain(file: FilePath, backups: int) -> list[FilePath]:
    """file.<backups> ... file.1, file: oldest first, only those that exist."""
    names = [file.with_name(f"{file.name}.{k}") for k in range(backups, 0, -1)] + [file]
    return [name for name in names if name.exists()]


# ---- rows from ticks -----------------------------------------------------------------------------


def test_first_fault_follows_the_fault_enumeration_order() -> None:
    assert first_fault(frozenset()) == ""
    assert first_fault(frozenset({Fault.OFF_PATH, Fault.GNSS_STALE})) == "gnss_stale"
    assert first_fault(frozenset({Fault.LAW_CANNOT_COMMAND, Fault.H5_VIOLATED})) == "h5_violated"


@given(st.sets(st.sampled_from(list(Fault)), min_size=1))
def test_first_fault_is_the_lowest_ranked_root_fault(faults: set[Fault]) -> None:
    order = list(Fault)
    roots = root_faults(frozenset(faults))
    assert first_fault(frozenset(faults)) == min(roots, key=order.index).value


def test_first_fault_is_a_root_not_a_symptom_that_ranks_first() -> None:
    # bus-off silences the encoder: encoder_stale ranks first but is the symptom
    faults = frozenset({Fault.ENCODER_STALE, Fault.CAN_BUS_OFF})
    assert first_fault(faults) == "can_bus_off"


def test_format_line_leaves_unknown_numbers_empty_and_quotes_text() -> None:
    row = TelemetryRow(
        t=1.5,
        s=math.nan,
        segment="field 3, pass 1",
        x=math.nan,
        y=math.inf,
        psi=0.25,
        lat_err=math.nan,
        ang_err=math.nan,
        curvature=math.nan,
        tool_err=None,
        delta_cmd=None,
        delta_meas=math.nan,
        v=-math.inf,
    )
    line = format_line(row, "fault", "gnss_stale")
    assert line.endswith("\n")
    assert "nan" not in line
    assert "inf" not in line
    fields = next(csv.reader(io.StringIO(line)))
    assert len(fields) == len(DAEMON_TELEMETRY_HEADER)
    record = dict(zip(DAEMON_TELEMETRY_HEADER, fields, strict=True))
    assert record["t"] == "1.5000"
    assert record["psi"] == "0.250000"
    assert record["segment"] == "field 3, pass 1"
    assert record["mode"] == "fault"
    assert record["fault"] == "gnss_stale"
    for name in ("s", "x", "y", "lat_err", "tool_err", "delta_cmd", "delta_meas", "v"):
        assert record[name] == "", name


def make_config(tmp_path: FilePath, law: str = "backstepping") -> DaemonConfig:
    file = tmp_path / "implementd.toml"
    file.write_text(
        f"""
[gnss]
port = "/dev/null"
[can]
interface = "virtual"
channel = "unused"
dbc = "{REPO / "dbc" / "implementd.dbc"}"
[vehicle]
wheelbase = 1.2
antenna = [0.6, 0.0, 1.5]
[control]
law = "{law}"
socket = ""
tool_error = "formula"
[supervisor]
fix_debounce = 0.2
""",
        encoding="utf-8",
    )
    return load_config(file)


class Bench:
    """A Connection on a path, fed real NMEA bytes and real CAN frames for a fixed pose by the
    shared vehicle side (implementd.sim.peer): GNSS at 10 Hz, sensor frames at 50 Hz."""

    def __init__(self, tmp_path: FilePath, path: Path, pose: Pose2D) -> None:
        self.config = make_config(tmp_path)
        self.protocol: CanProtocol = load_protocol(self.config.can.dbc)
        self.core = Connection(self.config, DbcVehicle(self.protocol), path)
        self.pose = pose
        self.side = VehicleSide(
            self.protocol,
            PeerSettings(
                datum=DATUM,
                antenna=self.config.vehicle.antenna,
                gnss_rate=10.0,
                encoder_rate=50.0,
                speed_rate=50.0,
                ecu_rate=50.0,
            ),
        )

    def feed(self, now: float, *, gnss: bool) -> Snapshot:
        self.side.pause_gnss(not gnss)
        out = self.side.step(now, self.pose, steering_angle=0.01, speed=0.75)
        self.core.on_gnss_bytes(out.nmea, now)
        for msg in out.messages:
            self.core.on_can_frame(msg, now)
        snap = self.core.tick(now)
        for msg in snap.frames:
            self.side.on_frame(msg, now)
        return snap

    def drive(self, start: float, seconds: float) -> Snapshot:
        output = None
        for k in range(round(seconds / 0.02)):
            output = self.feed(start + 0.02 * k, gnss=True)
        assert output is not None
        return output


def straight(length: float = 100.0) -> Path:
    xs = np.linspace(0.0, length, 201)
    return Path.from_enu(np.column_stack([xs, np.zeros_like(xs)]), datum=DATUM, smoothing_length=0)


def circle(radius: float) -> Path:
    angles = np.linspace(-math.pi / 2, math.pi, 400)  # counter-clockwise: c = +1/radius
    return Path.from_enu(
        np.column_stack([radius * np.cos(angles), radius * np.sin(angles)]),
        datum=DATUM,
        smoothing_length=0,
    )


def test_row_of_an_engaged_tick_holds_the_daemons_estimates(tmp_path: FilePath) -> None:
    pose = Pose2D(10.0, 0.3, 0.05)
    bench = Bench(tmp_path, straight(), pose)
    bench.drive(0.0, 1.0)
    assert bench.core.request_engage(1.0).accepted
    output = bench.drive(1.0, 0.2)
    assert output.enabled
    assert output.mode is Mode.ENGAGED
    now = output.at
    estimate = bench.core.estimate(now)
    assert estimate is not None
    row, mode, fault = row_from_snapshot(output, 0.5, segment="L1")
    assert (mode, fault) == ("engaged", "")
    assert row.t == pytest.approx(now - 0.5)
    assert row.segment == "L1"
    # The estimate the tick used: the last fix at `pose`, dead-reckoned at the CAN speed.
    assert (row.x, row.y, row.psi) == (estimate.pose.x, estimate.pose.y, estimate.pose.yaw)
    assert math.hypot(row.x - pose.x, row.y - pose.y) < 0.75 * 0.1 + 1e-3
    assert row.v == pytest.approx(0.75, abs=0.01)  # the CAN speed the estimator used
    # On a straight east-bound path: s = x, y = lateral, theta~ = yaw, c = 0.
    assert row.s == pytest.approx(row.x, abs=1e-6)
    assert row.lat_err == pytest.approx(row.y, abs=1e-6)
    assert row.ang_err == pytest.approx(row.psi, abs=1e-6)
    assert row.curvature == pytest.approx(0.0, abs=1e-9)
    # T projected: y_T = y + Ts sin(theta~) + Ty cos(theta~) exactly on a straight.
    ts, ty = -2.5, -0.5
    assert row.tool_err == pytest.approx(
        row.lat_err + ts * math.sin(row.ang_err) + ty * math.cos(row.ang_err), abs=1e-6
    )
    assert row.delta_cmd == output.angle
    assert row.delta_meas == pytest.approx(0.01, abs=1e-3)


def test_tool_error_is_the_projection_of_t_not_the_formula(tmp_path: FilePath) -> None:
    # On a tight circle the local-circle formula and T's projection differ; the row holds the
    # projection, the snapshot's one y_T: what the supervisor bounds and CTRL_STATUS reports
    # for the same tick (they used the formula while telemetry showed the projection).
    path = circle(6.0)
    s0 = 8.0
    px, py = path.point_at(s0)
    heading = path.heading_at(s0)
    pose = Pose2D(px - 0.4 * math.sin(heading), py + 0.4 * math.cos(heading), heading + 0.2)
    bench = Bench(tmp_path, path, pose)
    output = bench.drive(0.0, 0.6)
    assert output.x is not None
    assert output.y is not None
    assert output.yaw is not None
    tx, ty = tool_point(output.x, output.y, output.yaw, bench.core.settings.implement)
    projected = PathTracker(path, capture_distance=20.0).project(tx, ty, output.yaw)
    assert projected is not None
    assert projected.status is MatchStatus.ON_PATH
    row, _, _ = row_from_snapshot(output, 0.0)
    assert row.tool_err == output.tool_lateral == pytest.approx(projected.lateral, abs=1e-9)
    formula = output.law_tool_lateral
    assert formula is not None
    assert row.tool_err is not None
    assert abs(formula - row.tool_err) > 1e-3


def test_row_without_gnss_is_mode_and_fault_only(tmp_path: FilePath) -> None:
    bench = Bench(tmp_path, straight(), Pose2D(10.0, 0.0, 0.0))
    output = bench.feed(0.0, gnss=False)
    row, mode, fault = row_from_snapshot(output, 0.0)
    assert output.lateral is None
    assert mode == output.mode.value
    assert fault == first_fault(output.faults) != ""
    assert row.delta_cmd is None
    assert row.tool_err is None
    for value in (row.s, row.x, row.y, row.psi, row.lat_err, row.curvature, row.v):
        assert math.isnan(value)
    assert row.delta_meas == pytest.approx(0.01, abs=1e-3)


# ---- the writer ----------------------------------------------------------------------------------


def test_bad_parameters_name_the_key(tmp_path: FilePath) -> None:
    for kwargs, key in (
        ({"max_bytes": 10}, "telemetry.max_bytes"),
        ({"max_bytes": True}, "telemetry.max_bytes"),
        ({"backups": -1}, "telemetry.backups"),
        ({"flush_interval": 0.0}, "telemetry.flush_interval"),
        ({"flush_interval": math.nan}, "telemetry.flush_interval"),
        ({"max_pending": 0}, "telemetry.max_pending"),
    ):
        with pytest.raises(ConfigError) as info:
            writer(tmp_path / "t.csv", **kwargs)
        assert info.value.key == key


def test_write_does_no_io_and_run_flushes_within_the_interval(tmp_path: FilePath) -> None:
    file = tmp_path / "sub" / "telemetry.csv"
    interval = 0.1
    duration = 0.8

    async def body() -> tuple[list[float], TelemetryWriter]:
        w = writer(file, flush_interval=interval)
        for k in range(50):
            w.write(numbered_row(k), "ready", "", now=time.monotonic())
        assert not file.exists()  # write() only queues
        written_at: dict[int, float] = {}
        seen_at: dict[int, float] = {}
        done = asyncio.Event()

        async def watch() -> None:  # when each row shows up on disk (test only: reads a file)
            while not done.is_set() or not written_at.keys() <= seen_at.keys():
                if file.exists():
                    now = time.monotonic()
                    for line in file.read_text().splitlines()[1:]:
                        seen_at.setdefault(round(float(line.split(",")[0])), now)
                await asyncio.sleep(0.005)

        task = asyncio.create_task(w.run())
        watcher = asyncio.create_task(watch())
        k = 50
        started = time.monotonic()
        while time.monotonic() - started < duration:
            w.write(numbered_row(k), "engaged", "", now=time.monotonic())
            written_at[k] = time.monotonic()
            k += 1
            await asyncio.sleep(0.01)
        done.set()
        await asyncio.wait_for(watcher, 2.0)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        return [seen_at[k] - written_at[k] for k in written_at], w

    lags, w = run(body)
    # Every row reached the disk within about one flush interval (half of one typically; the
    # slack is for this shared 2-core machine's scheduling) ...
    assert statistics.median(lags) <= interval, lags
    assert max(lags) <= 2 * interval + 0.1, lags
    stats = w.stats
    # ... with one flush per interval, not one per row.
    assert stats["flushes"] <= duration / interval + 3
    assert stats["rows_written"] == stats["rows_queued"] >= 50 + 0.5 * duration / 0.01
    assert stats["rows_lost"] == stats["rows_dropped"] == stats["write_errors"] == 0
    telemetry = read_telemetry(file)
    assert list(telemetry.columns["t"]) == [float(k) for k in range(stats["rows_queued"])]
    assert telemetry.extra["mode"][:51] == ("ready",) * 50 + ("engaged",)
    assert set(telemetry.extra["fault"]) == {""}
    assert file.read_text().splitlines()[0] == HEADER_LINE


def test_cancelling_run_writes_the_queue_and_closes(tmp_path: FilePath) -> None:
    file = tmp_path / "telemetry.csv"

    async def body() -> TelemetryWriter:
        w = writer(file, flush_interval=30.0)
        task = asyncio.create_task(w.run())
        await asyncio.sleep(0.05)
        for k in range(20):
            w.write(numbered_row(k), "engaged", "", now=0.0)  # now < next flush: no wake-up
        await asyncio.sleep(0.05)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        w.write(numbered_row(99), "engaged", "", now=1e9)  # after close: dropped, not raised
        return w

    w = run(body)
    assert len(read_telemetry(file)) == 20
    assert w.stats["rows_dropped"] == 1


def test_cancelling_run_during_a_slow_flush_loses_nothing(tmp_path: FilePath) -> None:
    file = tmp_path / "telemetry.csv"

    async def body() -> TelemetryWriter:
        w = writer(file, flush_interval=30.0)
        stalled = threading.Event()
        w._worker().submit(stalled.wait)  # a slow disk: the worker is busy for a while
        task = asyncio.create_task(w.run())
        for k in range(10):
            w.write(numbered_row(k), "engaged", "", now=0.0)  # wakes run(): a batch is queued
        await asyncio.sleep(0.05)
        assert file.exists() is False
        task.cancel()  # while run() awaits that queued batch
        asyncio.get_running_loop().call_later(0.05, stalled.set)
        with contextlib.suppress(asyncio.CancelledError):
            await task
        return w

    w = run(body)
    assert list(read_telemetry(file).columns["t"]) == [float(k) for k in range(10)]
    assert w.stats["rows_written"] == 10


def test_full_queue_drops_the_oldest_rows(tmp_path: FilePath) -> None:
    file = tmp_path / "telemetry.csv"
    w = written(file, 25, max_pending=10)
    assert w.stats["rows_dropped"] == 15
    assert list(read_telemetry(file).columns["t"]) == [float(k) for k in range(15, 25)]


def test_rotation_keeps_backups_each_readable_alone(tmp_path: FilePath) -> None:
    file = tmp_path / "telemetry.csv"
    count = 200
    meta = {"label": "daemon backstepping", "law": "backstepping"}

    async def body() -> TelemetryWriter:
        w = writer(file, max_bytes=4096, backups=2, meta=meta)
        for k in range(count):
            w.write(numbered_row(k), "engaged", "", now=float(k))
            if k % 7 == 0:
                await w.flush()
        await w.close()
        return w

    w = run(body)
    files = chain(file, 2)
    assert files == [file.with_name("telemetry.csv.2"), file.with_name("telemetry.csv.1"), file]
    assert not file.with_name("telemetry.csv.3").exists()
    times: list[float] = []
    for part in files:
        assert part.stat().st_size <= 4096
        assert part.read_text().splitlines()[0] == HEADER_LINE
        telemetry = read_telemetry(part)
        assert len(telemetry) > 0
        assert telemetry.name == "daemon backstepping"  # each file has its sidecar
        assert telemetry.meta["note"] == ESTIMATES_NOTE
        times += list(telemetry.columns["t"])
    # The three files hold the newest rows, in order, without a gap; older ones fell off.
    assert times == [float(k) for k in range(count - len(times), count)]
    assert times[-1] == count - 1
    assert times[0] > 0
    assert w.stats["rows_written"] == count
    assert w.stats["rotations"] >= 3


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    max_bytes=st.integers(4096, 12000),
    backups=st.integers(0, 3),
    batches=st.lists(st.integers(0, 40), min_size=1, max_size=8),
)
def test_rotation_invariants(max_bytes: int, backups: int, batches: list[int]) -> None:
    with tempfile.TemporaryDirectory() as folder:
        file = FilePath(folder) / "t.csv"

        async def body() -> int:
            w = writer(file, max_bytes=max_bytes, backups=backups)
            k = 0
            for size in batches:
                for _ in range(size):
                    w.write(numbered_row(k), "ready", "", now=0.0)
                    k += 1
                await w.flush()
            await w.close()
            return k

        total = run(body)
        files = chain(file, backups)
        assert len(files) <= backups + 1
        times: list[float] = []
        for part in files:
            assert part.stat().st_size <= max_bytes
            assert part.read_text().splitlines()[0] == HEADER_LINE
            times += list(read_telemetry(part).columns["t"])
        # What is kept is the newest rows, contiguous and in order.
        assert times == [float(k) for k in range(total - len(times), total)]
        if backups > 0 and total > 0:
            assert times  # the current file, at least, holds rows


def test_each_start_begins_a_new_file(tmp_path: FilePath) -> None:
    file = tmp_path / "telemetry.csv"

    async def session(first: int, count: int) -> None:
        w = writer(file, backups=3)
        for k in range(first, first + count):
            w.write(numbered_row(k), "engaged", "", now=0.0)
        await w.close()

    run(lambda: session(0, 5))
    run(lambda: session(100, 3))
    assert list(read_telemetry(file).columns["t"]) == [100.0, 101.0, 102.0]
    previous = file.with_name("telemetry.csv.1")
    assert list(read_telemetry(previous).columns["t"]) == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_a_directory_at_the_file_is_a_write_error_never_renamed(tmp_path: FilePath) -> None:
    """Before: the start's rotation renamed whatever was at ``file`` (a non-empty directory
    included: ``DIR`` became ``DIR.1``, its contents with it) and wrote the CSV in its place."""
    file = tmp_path / "telemetry.csv"
    file.mkdir()
    (file / "keep.txt").write_text("an operator's file")
    w = written(file, 5, backups=3)
    assert (file / "keep.txt").read_text() == "an operator's file"
    assert not file.with_name("telemetry.csv.1").exists()
    assert w.stats["write_errors"] >= 1
    assert w.stats["rows_written"] == 0
    assert w.stats["rotations"] == 0


def test_a_device_at_the_file_is_written_and_never_rotated(tmp_path: FilePath) -> None:
    """A FIFO (a collector reading the rows) or a device (``/dev/null``) as ``file``: rotation by
    size would rename the node itself (before: ``/dev/null`` -> ``/dev/null.1`` past
    ``max_bytes``, and a FIFO failed every write, not seekable). Not a regular file: written,
    never rotated. (A FIFO, not /dev/null: a regression must not move a device of the machine.)"""
    fifo = tmp_path / "telemetry.fifo"
    os.mkfifo(fifo)
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # a FIFO opens for writing once read
    try:

        async def body() -> TelemetryWriter:
            w = writer(fifo, max_bytes=4096, backups=2)
            for k in range(200):
                w.write(numbered_row(k), "engaged", "", now=float(k))
                if k % 7 == 0:
                    await w.flush()
                    with contextlib.suppress(BlockingIOError):
                        while os.read(reader, 65536):
                            pass
            await w.close()
            return w

        w = run(body)
    finally:
        os.close(reader)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert not fifo.with_name("telemetry.fifo.1").exists()
    assert w.stats["rotations"] == 0
    assert w.stats["rows_written"] == 200


def test_write_errors_are_counted_logged_and_survived(tmp_path: FilePath) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the telemetry directory should be")
    file = blocker / "telemetry.csv"

    async def body() -> TelemetryWriter:
        w = writer(file, flush_interval=0.02)
        task = asyncio.create_task(w.run())
        for k in range(30):
            w.write(numbered_row(k), "engaged", "", now=time.monotonic())
            await asyncio.sleep(0.01)
        assert not task.done()  # the errors never reached the loop
        blocker.unlink()  # the operator fixes it: rows flow again
        for k in range(30, 40):
            w.write(numbered_row(k), "engaged", "", now=time.monotonic())
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.1)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        return w

    with capture_logs() as logs:
        w = run(body)
    stats = w.stats
    assert stats["write_errors"] >= 2
    assert stats["last_error"] is not None
    assert "not-a-dir" in stats["last_error"]
    assert stats["rows_lost"] + stats["rows_written"] == 40
    assert stats["rows_written"] >= 10
    failures = [e for e in logs if e["event"] == "telemetry_write_failed"]
    assert failures
    assert all(e["log_level"] == "error" for e in failures)
    assert len(failures) <= math.floor(math.log2(stats["write_errors"])) + 1  # 1, 2, 4, 8...
    times = list(read_telemetry(file).columns["t"])
    assert times == sorted(times)
    assert times[-1] == 39.0


def test_disk_full_leaves_no_half_line(tmp_path: FilePath) -> None:
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    file = tmp_path / "telemetry.csv"
    file.symlink_to("/dev/full")

    async def body() -> TelemetryWriter:
        w = writer(file)
        for k in range(10):
            w.write(numbered_row(k), "engaged", "", now=0.0)
            await w.flush()
        await w.close()
        return w

    with capture_logs():
        w = run(body)
    assert w.stats["write_errors"] == 10
    assert w.stats["rows_lost"] == 10
    assert w.stats["rows_written"] == 0
    assert "No space left" in (w.stats["last_error"] or "")


def test_a_line_cut_by_a_crash_is_dropped_on_reading(tmp_path: FilePath) -> None:
    file = tmp_path / "telemetry.csv"

    async def body() -> None:
        w = writer(file)
        for k in range(5):
            w.write(numbered_row(k), "engaged", "", now=0.0)
        await w.close()

    run(body)
    whole = file.read_text()
    assert not read_telemetry(file).partial_line
    last = whole.splitlines()[-1]
    for tail in (last[:7], last[:-3], "\x00" * 512, last[:20] + "\x00" * 100):
        file.write_text(whole + tail)
        telemetry = read_telemetry(file)
        assert len(telemetry) == 5
        assert telemetry.partial_line == (tail.strip("\x00") != "")
    # A broken row in the middle is still an error naming the line.
    lines = whole.splitlines()
    file.write_text("\n".join([*lines[:2], lines[2][:10], *lines[3:]]) + "\n")
    with pytest.raises(ValueError, match=r"telemetry\.csv:3"):
        read_telemetry(file)


# ---- the daemon's core in closed loop, and the report -------------------------------------------


def closed_loop(
    tmp_path: FilePath,
    *,
    during: Callable[[Connection, float], None] | None = None,
    law: str | None = None,
) -> tuple[FilePath, list[TelemetryRow]]:
    """A Connection steering the simulated vehicle through real NMEA bytes and CAN frames (no
    clock, no sockets), its ticks taped into a TelemetryWriter; returns the daemon's file and
    the ground-truth rows of the same ticks (as the simulator computes them).

    ``during(core, t)`` is called between ticks (operator changes); ``law`` replaces the
    scenario's first run's law."""
    scenario = load_scenario(SCENARIO)
    run_spec = scenario.runs[0]
    if law is not None:
        run_spec = replace(run_spec, law=LawName(law))
    path_file = tmp_path / "path.csv"
    write_path_csv(scenario.path, path_file, DATUM)
    config_file = tmp_path / "implementd.toml"
    write_scenario_config(config_file, path_file, scenario, run_spec)
    config = load_config(config_file)
    protocol = load_protocol(config.can.dbc)
    path = load_path(path_file, spacing=config.path.spacing, smoothing_length=0.0)
    core = Connection(config, DbcVehicle(protocol), path)
    vehicle = SimulatedVehicle(
        model=scenario.vehicle, sensors=scenario.sensors, state=start_state(scenario, run_spec)
    )
    trackers = TruthTrackers(scenario, run_spec)
    file = tmp_path / "daemon" / "telemetry.csv"
    truth: list[TelemetryRow] = []
    period = 1.0 / scenario.control_rate
    gnss_every = round(scenario.control_rate / scenario.sensors.gnss_rate)
    counter = RollingCounter(0)

    async def body() -> None:
        w = writer(
            file,
            max_bytes=10_000_000,
            flush_interval=0.05,
            meta={"label": "daemon", "law": run_spec.law.value},
        )
        tap = TelemetryTap(w, t0=0.0)
        task = asyncio.create_task(w.run())
        nonlocal counter
        for tick in range(int(40.0 / period)):
            t = tick * period
            if during is not None:
                during(core, t)
            if tick % gnss_every == 0:
                sample = vehicle.measure_gnss()
                data = epoch_sentences(
                    sample.east,
                    sample.north,
                    scenario.sensors.antenna.z,
                    sample.yaw,
                    datum=DATUM,
                    utc_seconds=t,
                )
                core.on_gnss_bytes(data, t)
            measured = vehicle.measure_steering()
            for msg in (
                protocol.encode_steering_angle(measured, True, counter),
                protocol.encode_speed(vehicle.measure_speed(), True, counter),
                protocol.encode_ecu_status(
                    autosteer_available=True, override=False, fault=False, counter=counter
                ),
            ):
                core.on_can_frame(msg, t)
            counter = counter.next()
            output = core.tick(t)
            tap(output)
            if output.mode is Mode.READY:
                core.request_engage(t)
            vehicle.command(output.angle if output.enabled else measured, t)
            pose = vehicle.state.pose
            match_o, _tool, match_t = trackers.project(pose)
            assert match_o is not None
            truth.append(
                TelemetryRow(
                    t=t,
                    s=match_o.s,
                    segment=scenario.segment_at(match_o.s),
                    x=pose.x,
                    y=pose.y,
                    psi=pose.yaw,
                    lat_err=match_o.lateral,
                    ang_err=match_o.angular or 0.0,
                    curvature=match_o.curvature,
                    tool_err=true_tool_error(match_t),
                    delta_cmd=output.angle if output.enabled else None,
                    delta_meas=measured,
                    v=vehicle.state.speed,
                )
            )
            if match_o.s >= scenario.path.length - scenario.end_margin:
                break
            vehicle.step(period, scenario.speed)
            if tick % 10 == 0:
                await asyncio.sleep(0)  # let the flush task run, as the daemon's loop does
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task

    run(body)
    return file, truth


def test_daemon_telemetry_tracks_the_truth_and_reports_like_a_simulation(
    tmp_path: FilePath,
) -> None:
    file, truth = closed_loop(tmp_path)
    daemon = read_telemetry(file)
    assert len(daemon) == len(truth) > 500
    assert daemon.extra["mode"][0] != "engaged"
    assert daemon.extra["mode"][-1] == "engaged"
    engaged = np.asarray([mode == "engaged" for mode in daemon.extra["mode"]])
    assert engaged.mean() > 0.9
    for fault, mode in zip(daemon.extra["fault"], daemon.extra["mode"], strict=True):
        assert fault == "" or mode != "engaged"
    # What the daemon believed agrees with ground truth to the GNSS noise (1.5 cm here).
    true_tool = np.asarray([np.nan if r.tool_err is None else r.tool_err for r in truth])
    diff = np.abs(daemon.columns["tool_err"] - true_tool)[engaged]
    assert np.nanmedian(diff) < 0.03
    assert np.nanpercentile(diff, 95) < 0.06
    true_x = np.asarray([r.x for r in truth])
    assert np.nanmax(np.abs(daemon.columns["x"][engaged] - true_x[engaged])) < 0.1
    delta = daemon.columns["delta_cmd"]
    assert np.isnan(delta[~engaged]).all()
    assert np.isfinite(delta[engaged]).all()

    # The report draws the same figures from it as from the simulator's file.
    from implementd.formats.telemetry import write_telemetry

    simulated = tmp_path / "sim" / "run.csv"
    write_telemetry(simulated, truth, {"label": "ground truth"})
    sim_figures = write_report([simulated], tmp_path / "fig-sim")
    daemon_figures = write_report([file], tmp_path / "fig-daemon")
    assert [p.name for p in daemon_figures] == [p.name for p in sim_figures]
    for figure in daemon_figures:
        assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert figure.stat().st_size > 10_000
    both = write_report([simulated, file], tmp_path / "fig-both")
    assert [p.name for p in both] == [p.name for p in sim_figures]


def test_daemon_file_header_extends_the_simulators(tmp_path: FilePath) -> None:
    assert DAEMON_TELEMETRY_HEADER[: len(TELEMETRY_HEADER)] == TELEMETRY_HEADER
    assert DAEMON_TELEMETRY_HEADER[len(TELEMETRY_HEADER) :] == (
        "mode",
        "fault",
        "beta_rear",
        "beta_front",
        "compensation",
        *LAW_HEADER,
    )
    file = tmp_path / "t.csv"

    async def body() -> None:
        w = writer(file, meta={"label": "x"})
        await w.close()

    run(body)
    assert file.read_text() == HEADER_LINE + "\n"
    assert meta_path(file).exists()


# ---- the live daemon (real pty, python-can virtual bus) ------------------------------------------


@pytest.mark.integration
@pytest.mark.slow
def test_live_daemon_writes_its_telemetry_file(tmp_path: FilePath) -> None:
    from implementd.sim.demo import LiveSession

    scenario = load_scenario(SCENARIO)
    file = tmp_path / "telemetry" / "daemon.csv"
    extra = f'ecu_max_age = 0.5\n\n[telemetry]\nfile = "{file}"\n'

    async def main() -> tuple[Any, int, float]:
        session = LiveSession.create(
            scenario, scenario.runs[0], tmp_path, speed=2.0, config_extra=extra
        )
        daemon = session.daemon
        task: asyncio.Task[None] | None = None
        wired: TelemetryWriter | None = getattr(daemon, "telemetry", None)
        if wired is None:  # daemon.py not wired yet: the same lines, from outside
            assert session.config.telemetry.file is not None
            wired = TelemetryWriter(
                session.config.telemetry.file,
                max_bytes=session.config.telemetry.max_bytes,
                backups=session.config.telemetry.backups,
                clock=daemon.clock,
            )
            daemon.on_tick(TelemetryTap(wired))
            task = asyncio.create_task(wired.run())
        vehicle = asyncio.create_task(session.vehicle.run(duration=6.0))
        await session.vehicle.wait_ready()
        daemon_task = asyncio.create_task(daemon.run())
        assert await session.wait_for_mode(Mode.READY, 10.0)
        assert daemon.engage()["accepted"]
        await asyncio.sleep(2.0)
        on_disk = len(point_rows(file))  # flushed while running: at most ~1 s behind
        ticks_so_far = daemon.stats.ticks
        report = await vehicle
        daemon.stop()
        await daemon_task
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        truth = [r.tool_err for r in report.rows if r.tool_err is not None]
        return ticks_so_far - on_disk, daemon.stats.ticks, float(np.median(np.abs(truth)))

    behind, ticks, truth_median = run(main, timeout=60.0)
    rate = 50.0
    assert behind <= 1.5 * rate  # rows not yet on disk 2 s after engaging: about a second's
    telemetry = read_telemetry(file)
    assert abs(len(telemetry) - ticks) <= 2
    engaged = np.asarray([m == "engaged" for m in telemetry.extra["mode"]])
    assert engaged.sum() > 2.0 * rate
    believed = np.nanmedian(np.abs(telemetry.columns["tool_err"][engaged]))
    assert abs(believed - truth_median) < 0.05
    assert len(write_report([file], tmp_path / "figures")) == 2
    # Every command the live daemon computed is recomputed from its logged inputs, exactly.
    tally, _ = audit_file(file, 1e-9)
    assert sum(tally.recomputed.values()) > 2.0 * rate
    assert tally.sent_checked > 2.0 * rate
    assert tally.worst.discrepancy == 0.0, tally.worst


def point_rows(file: FilePath) -> list[str]:
    return file.read_text().splitlines()[1:] if file.exists() else []


def test_daemon_telemetry_names_the_segment_from_the_paths_segment_names(
    tmp_path: FilePath,
) -> None:
    """The scenario's named segments reach the daemon through its path CSV's ``segment``
    column; each row's ``segment`` is the name at the daemon's own s (ground truth's differs
    only where the estimated and the true s straddle a boundary)."""
    file, truth = closed_loop(tmp_path)
    assert "segment" in (tmp_path / "path.csv").read_text().splitlines()[2]
    daemon = read_telemetry(file)
    names = {seg.name for seg in load_scenario(SCENARIO).segments}
    known = np.isfinite(daemon.columns["s"])
    assert known.sum() > 500
    on_path = [seg for seg, k in zip(daemon.segments, known, strict=True) if k]
    assert set(on_path) <= names
    assert "" not in on_path
    assert {"L1", "C1"} <= set(on_path)  # it drove from the first straight into the curve
    agree = [d == t.segment for d, t, k in zip(daemon.segments, truth, known, strict=True) if k]
    assert np.mean(agree) > 0.98
    # no s, no segment
    assert all(seg == "" for seg, k in zip(daemon.segments, known, strict=True) if not k)
