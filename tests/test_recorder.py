"""Teach and repeat (sans-IO): real NMEA bytes of a known drive in, path CSV points out."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from pathlib import Path as FilePath
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from implementd.core.estimation import LeverArm, Pose2D, antenna_from_rear_axle
from implementd.core.geodesy import Datum, geodetic_to_enu
from implementd.core.geometry import ImplementGeometry, tool_point
from implementd.core.recorder import (
    CSV_HEADER,
    PathRecorder,
    RecordedPoint,
    RecordPoint,
    format_point,
)
from implementd.errors import ConfigError
from implementd.io.files import load_path
from implementd.protocol.nmea import NmeaReceiver, format_gga, format_ths
from implementd.sim.live import epoch_sentences
from implementd.sim.vehicle import SensorModel, SimulatedVehicle, VehicleModel, VehicleState

DATUM = Datum(45.7597, 3.1106, 400.0)
ARM = LeverArm(0.6, 0.1, 1.5)
WEEDER = ImplementGeometry(-2.5, -0.5, "rear-weeder")


class Feed:
    """Plays a GNSS receiver: one GGA + HDT burst per epoch through a real NmeaReceiver."""

    def __init__(self, recorder: PathRecorder, arm: LeverArm = ARM) -> None:
        self.recorder = recorder
        self.arm = arm
        self.nmea = NmeaReceiver()
        self.points: list[RecordedPoint] = []

    def bytes_in(self, data: bytes, t: float) -> None:
        for event in self.nmea.feed(data, t):
            point = self.recorder.on_event(event)
            if point is not None:
                self.points.append(point)

    def epoch(self, pose: Pose2D, t: float, *, quality: int = 4) -> None:
        east, north = antenna_from_rear_axle(pose, self.arm)
        data = epoch_sentences(
            east, north, self.arm.z, pose.yaw, datum=DATUM, utc_seconds=t, quality=quality
        )
        self.bytes_in(data, t)


def enu(point: RecordedPoint) -> tuple[float, float, float]:
    """A recorded point back in the simulation's frame (DATUM)."""
    return geodetic_to_enu(point.latitude_deg, point.longitude_deg, point.height_m, DATUM)


def straight_poses(
    x0: float, y0: float, yaw: float, speed: float, seconds: float, rate: float = 10.0
) -> Iterable[tuple[float, Pose2D]]:
    for k in range(round(seconds * rate)):
        t = k / rate
        d = speed * t
        yield t, Pose2D(x0 + d * math.cos(yaw), y0 + d * math.sin(yaw), yaw)


def recorder(point: RecordPoint = RecordPoint.REAR_AXLE, spacing: float = 0.5) -> PathRecorder:
    return PathRecorder(ARM, WEEDER, point, spacing)


def write_csv(points: list[RecordedPoint], file: FilePath) -> FilePath:
    file.write_text("\n".join([CSV_HEADER, *map(format_point, points)]) + "\n")
    return file


# ---- closed forms --------------------------------------------------------------------------------


def test_straight_drive_keeps_a_point_every_spacing() -> None:
    rec = recorder(spacing=0.5)
    feed = Feed(rec)
    for t, pose in straight_poses(10.0, 5.0, 0.0, 1.0, 20.0):
        feed.epoch(pose, t)
    points = feed.points
    # 0.1 m per epoch: a point every 5th epoch (6th when GGA rounding makes 5 steps 0.4999 m).
    assert 19.0 / 0.6 <= len(points) <= 19.0 / 0.5 + 1
    steps = np.hypot(np.diff([p.east for p in points]), np.diff([p.north for p in points]))
    assert (steps >= 0.5).all()
    assert (steps <= 0.6 + 1e-3).all()
    for k, point in enumerate(points):
        x, y, up = enu(point)
        # O, not the antenna (0.6 m ahead, 0.1 m left of O), at ground height (antenna - az).
        assert x == pytest.approx(10.0 + point.at, abs=1e-3)
        assert y == pytest.approx(5.0, abs=1e-3)
        assert up == pytest.approx(0.0, abs=5e-3)
        assert point.index == k
        assert point.distance == pytest.approx(point.at - points[0].at, abs=2e-3)
        assert point.gap is None
    # The datum is the first fix: the antenna, at its height.
    assert rec.datum is not None
    ax, ay, az = geodetic_to_enu(
        rec.datum.latitude_deg, rec.datum.longitude_deg, rec.datum.height_m, DATUM
    )
    assert (ax, ay, az) == pytest.approx((10.6, 5.1, 1.5), abs=1e-3)
    stats = rec.stats
    assert stats.points == len(points)
    assert stats.epochs == stats.fixes == stats.headings == 200
    assert stats.length == pytest.approx(points[-1].distance)
    assert stats.length > 19.0 - 0.6
    assert stats.fixes_skipped == stats.epochs_unpaired == stats.gaps == 0


def test_tool_point_is_recorded_at_the_implement() -> None:
    rec = recorder(RecordPoint.TOOL, spacing=0.2)
    feed = Feed(rec)
    north = math.pi / 2
    for t, pose in straight_poses(0.0, 0.0, north, 1.0, 10.0):
        feed.epoch(pose, t)
    assert len(feed.points) >= 9.9 / 0.3
    for point in feed.points:
        x, _y, _ = enu(point)
        # Driving north, T (2.5 m behind, 0.5 m right) is 0.5 m east of O's line, 2.5 m south.
        assert x == pytest.approx(0.5, abs=1e-3)
    first = enu(feed.points[0])
    assert first[1] == pytest.approx(-2.5, abs=1e-3)


@settings(max_examples=30, deadline=None)
@given(
    heading=st.floats(-math.pi, math.pi),
    speed=st.floats(0.3, 3.0),
    spacing=st.floats(0.05, 2.0),
    ts=st.floats(-5.0, 5.0),
    ty=st.floats(-3.0, 3.0),
    point=st.sampled_from(list(RecordPoint)),
)
def test_points_on_a_straight_are_spacing_apart_on_the_points_line(
    heading: float, speed: float, spacing: float, ts: float, ty: float, point: RecordPoint
) -> None:
    implement = ImplementGeometry(ts, ty)
    rec = PathRecorder(ARM, implement, point, spacing)
    feed = Feed(rec)
    poses = list(straight_poses(3.0, -4.0, heading, speed, 8.0))
    for t, pose in poses:
        feed.epoch(pose, t)
    points = feed.points
    assert len(points) >= math.floor(speed * 7.9 / (spacing + speed * 0.1))
    xy = np.asarray([enu(p)[:2] for p in points])
    steps = np.hypot(*np.diff(xy, axis=0).T)
    assert (steps >= spacing - 1e-3).all()
    assert (steps <= spacing + speed * 0.1 + 1e-3).all()
    # Every point on the straight line drawn by the chosen point of the vehicle.
    start = poses[0][1]
    if point is RecordPoint.TOOL:
        ox, oy = tool_point(start.x, start.y, start.yaw, implement)
    else:
        ox, oy = start.x, start.y
    normal = np.asarray([-math.sin(heading), math.cos(heading)])
    assert np.abs((xy - [ox, oy]) @ normal).max() < 1e-3


def test_standing_still_keeps_one_point() -> None:
    rec = recorder(spacing=0.1)
    feed = Feed(rec)
    rng = np.random.default_rng(3)
    for k in range(100):
        jitter = rng.normal(0.0, 0.01, 2)
        feed.epoch(Pose2D(1.0 + jitter[0], 2.0 + jitter[1], 0.3), 0.1 * k)
    assert len(feed.points) == 1
    assert rec.stats.epochs == 100


# ---- what counts --------------------------------------------------------------------------------


def test_only_rtk_fixed_epochs_count_and_a_gap_is_noted() -> None:
    rec = recorder(spacing=0.2)
    feed = Feed(rec)
    for t, pose in straight_poses(0.0, 0.0, 0.0, 1.0, 15.0):
        # Float at the start (must not become the datum) and for 3 s in the middle.
        quality = 5 if t < 1.0 or 6.0 <= t < 9.0 else 4
        feed.epoch(pose, t, quality=quality)
    stats = rec.stats
    assert stats.fixes == 150
    assert stats.fixes_skipped == 10 + 30
    assert stats.epochs == 110
    assert rec.datum is not None
    assert geodetic_to_enu(rec.datum.latitude_deg, rec.datum.longitude_deg, 0.0, DATUM)[
        0
    ] == pytest.approx(1.0 + 0.6, abs=1e-3)
    for point in feed.points:
        x = enu(point)[0]
        assert not 6.05 < x < 8.95  # nothing recorded from float epochs
    gaps = [p for p in feed.points if p.gap is not None]
    assert len(gaps) == stats.gaps == 1
    gap = gaps[0].gap
    assert gap is not None
    assert gap.epochs_lost == 30
    assert gap.distance == pytest.approx(3.1, abs=1e-3)
    assert gap.duration == pytest.approx(3.1, abs=1e-6)
    assert enu(gaps[0])[0] == pytest.approx(9.0, abs=1e-3)


def test_a_short_dropout_at_walking_pace_is_no_gap() -> None:
    rec = recorder(spacing=0.5)
    feed = Feed(rec)
    for t, pose in straight_poses(0.0, 0.0, 0.0, 0.5, 10.0):
        feed.epoch(pose, t, quality=5 if 4.0 <= t < 4.3 else 4)  # 0.2 m without RTK
    assert rec.stats.fixes_skipped == 3
    assert rec.stats.gaps == 0


def test_sentences_of_different_epochs_do_not_pair() -> None:
    rec = recorder()
    feed = Feed(rec)
    lat, lon = 45.76, 3.11
    for k in range(10):
        t = 0.1 * k
        gga = format_gga(latitude_deg=lat, longitude_deg=lon, utc_seconds=t).encode()
        feed.bytes_in(gga, t)
        feed.bytes_in(b"$GPHDT,90.000,T*0C\r\n", t + 0.08)  # 80 ms late: another epoch
    assert rec.stats.epochs == 0
    assert rec.stats.epochs_unpaired >= 10
    assert feed.points == []


def test_estimated_ths_headings_are_skipped() -> None:
    rec = recorder()
    feed = Feed(rec)
    gga = format_gga(latitude_deg=45.76, longitude_deg=3.11, utc_seconds=1.0).encode()
    feed.bytes_in(gga + format_ths(90.0, mode="E").encode(), 1.0)
    assert rec.stats.headings_skipped == 1
    before = rec.stats
    assert before.epochs == 0
    feed.bytes_in(gga + format_ths(90.0, mode="A").encode(), 1.1)
    assert rec.stats.epochs == 1
    assert before.epochs == 0  # stats is a copy, not the recorder's running counts
    assert len(feed.points) == 1


def test_reversing_is_not_recorded_and_the_track_loads(tmp_path: FilePath) -> None:
    rec = recorder(spacing=0.2)
    feed = Feed(rec)
    t = 0.0
    x = 0.0
    for velocity, seconds in ((1.0, 5.0), (-1.0, 2.0), (1.0, 6.0)):
        for _ in range(round(seconds * 10)):
            feed.epoch(Pose2D(x, 0.0, 0.0), t)
            x += velocity * 0.1
            t += 0.1
    xs = [enu(p)[0] for p in feed.points]
    assert all(b - a >= 0.2 - 1e-3 for a, b in itertools.pairwise(xs))
    assert rec.stats.reversing > 0
    assert xs[-1] == pytest.approx(8.9, abs=0.15)
    path = load_path(write_csv(feed.points, tmp_path / "taught.csv"), smoothing_length=1.0)
    assert path.length == pytest.approx(xs[-1] - xs[0], abs=0.05)


def test_bad_parameters_name_the_key() -> None:
    for kwargs, key in (
        ({"spacing": 0.0}, "record.spacing"),
        ({"spacing": math.nan}, "record.spacing"),
        ({"gap_time": 0.0}, "record.gap_time"),
        ({"fix_qualities": frozenset()}, "record.fix_qualities"),
    ):
        options: dict[str, Any] = {"spacing": 0.5, **kwargs}
        spacing = options.pop("spacing")
        with pytest.raises(ConfigError) as info:
            PathRecorder(ARM, WEEDER, RecordPoint.TOOL, spacing, **options)
        assert info.value.key == key


# ---- round trip through the simulated vehicle and the path loader ------------------------------


def drive(point: RecordPoint, spacing: float) -> tuple[list[RecordedPoint], np.ndarray, np.ndarray]:
    """A person drives the simulated vehicle (noisy RTK at 10 Hz): straight, left, straight, right.
    Returns the recorded points and the true tracks of O and T (dense)."""
    sensors = SensorModel(antenna=ARM, seed=11, position_noise=0.015)
    vehicle = SimulatedVehicle(
        model=VehicleModel(), sensors=sensors, state=VehicleState(pose=Pose2D(0.0, 0.0, 0.3))
    )
    rec = PathRecorder(ARM, WEEDER, point, spacing)
    feed = Feed(rec)
    true_o: list[tuple[float, float]] = []
    true_t: list[tuple[float, float]] = []
    t = 0.0
    # Steering (rad) per phase: radii 1.2 / tan(0.08) = 15 m and 1.2 / tan(0.1) = 12 m.
    for steer, seconds in ((0.0, 10.0), (0.08, 12.0), (0.0, 6.0), (-0.1, 10.0), (0.0, 8.0)):
        vehicle.command(steer, t)
        for _ in range(round(seconds * 10)):
            sample = vehicle.measure_gnss()
            data = epoch_sentences(
                sample.east, sample.north, ARM.z, sample.yaw, datum=DATUM, utc_seconds=t
            )
            feed.bytes_in(data, t)
            for _ in range(20):  # 5 ms physics steps
                pose = vehicle.state.pose
                true_o.append((pose.x, pose.y))
                true_t.append(tool_point(pose.x, pose.y, pose.yaw, WEEDER))
                vehicle.step(0.005, 1.5)
            t += 0.1
    return feed.points, np.asarray(true_o), np.asarray(true_t)


@pytest.mark.parametrize("point", list(RecordPoint))
def test_recorded_track_lies_on_the_driven_track(tmp_path: FilePath, point: RecordPoint) -> None:
    points, true_o, true_t = drive(point, spacing=0.1)
    truth, other = (true_t, true_o) if point is RecordPoint.TOOL else (true_o, true_t)
    recorded = np.asarray([enu(p)[:2] for p in points])
    assert len(recorded) > 400  # 69 m at 0.15 m per epoch
    distance, _ = cKDTree(truth).query(recorded)
    # Within the GNSS noise (1.5 cm per axis; 5 mm of truth sampling).
    assert float(np.sqrt(np.mean(distance**2))) < 0.03
    assert float(distance.max()) < 0.08
    # ... and not on the other point's track: the implement is 0.5 m right of O.
    assert float(np.median(cKDTree(other).query(recorded)[0])) > 0.4

    # The path loader reads the CSV back: the followed path is the driven one.
    path = load_path(write_csv(points, tmp_path / f"{point.value}.csv"), datum=DATUM)
    vertices = np.column_stack([path.x, path.y])
    on_track, _ = cKDTree(truth).query(vertices)
    assert float(np.percentile(on_track, 95)) < 0.03
    assert float(on_track.max()) < 0.06
    driven = float(np.sum(np.hypot(*np.diff(truth, axis=0).T)))
    assert path.length == pytest.approx(driven, rel=0.01, abs=0.3)
    # Curvature in the middle of the taught turns: O drove radii R = L / tan(delta) (15 m left,
    # 12 m right); T, at (Ts, Ty), circles the same centre at sqrt(Ts^2 + (R -+ Ty)^2).
    for when, steer in ((16.0, 0.08), (33.0, -0.1)):
        radius = 1.2 / math.tan(abs(steer))
        side = math.copysign(1.0, steer)
        if point is RecordPoint.TOOL:
            radius = math.hypot(WEEDER.ts, radius - side * WEEDER.ty)
        _, vertex = cKDTree(vertices).query(truth[round(when * 200)])
        assert path.curvature_at(float(path.s[vertex])) == pytest.approx(side / radius, rel=0.1)
