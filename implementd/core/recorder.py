"""Teach and repeat: record the path a person drives, as a path CSV the daemon can follow.

Theory of operation
-------------------
Input: the decoded NMEA events of :mod:`implementd.protocol.nmea` (``GgaFix``, ``HeadingReading``),
each stamped with its monotonic time of receipt (s). Nothing here does I/O or reads a clock.

Frames and signs (conventions.md). The local ENU frame (x east, y north, metres) has its origin,
the datum, at the first accepted fix. A GGA gives the antenna A; the heading (HDT, or THS in
mode A) gives the yaw psi (CCW from east). As in the daemon, :class:`~implementd.core.estimation.
PoseEstimator` pairs each position with the heading of the same epoch (within
``pairing_window`` s) and places the rear-axle midpoint O = A - R(psi) (ax, ay). The recorded
point is O (``rear-axle``) or the implement point T = O + R(psi) (Ts, Ty)
(``tool``, :func:`~implementd.core.geometry.tool_point`): the track that point actually drew.

Which epochs count. Only fixes whose GGA quality is in ``fix_qualities`` (RTK fixed by
default: a teach path is only as good as its worst point); other fixes are counted and skipped,
and the position pending pairing is dropped so that their heading cannot pair with an older
position. A THS heading in a mode other than A (estimated, manual, simulator) is skipped the
same way. Quality-0 sentences never get here (the NMEA receiver rejects them).

Which points are kept. The first accepted epoch, then every epoch whose point is at least
``spacing`` m from the last kept one, provided O moved forwards (its displacement from O at the
last kept point has a positive component along psi). Epochs while reversing are not kept, so
backing up and driving on does not fold the track onto itself (a path file cannot have cusps):
recording resumes once the point is again ``spacing`` ahead of the last kept one.

Gaps. When accepted epochs stop (skipped fixes, unpaired sentences, or no epoch for
``gap_time`` s) and the first epoch after that lands more than 2 ``spacing`` from the last
accepted one, a :class:`Gap` is attached to the next kept point: the path loader will join the
two sides with a straight segment, which the operator should know about.

Heights. A point's height is the antenna's ellipsoidal height minus the lever arm's az (flat
ground, H1); when the GGA lacks the geoid separation the altitude is used, and when it has
no altitude at all, the datum's. Output points are WGS84 latitude/longitude (degrees) and
height (m) through :mod:`implementd.core.geodesy`, formatted for the ``lat,lon,height`` CSV that
:func:`implementd.io.files.load_path` reads (9 decimals of a degree: 0.1 mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Final

from implementd.core.estimation import EstimatorConfig, LeverArm, PoseEstimator
from implementd.core.geodesy import Datum, enu_to_geodetic, geodetic_to_enu
from implementd.core.geometry import ImplementGeometry, tool_point
from implementd.errors import ConfigError
from implementd.protocol.nmea import FixQuality, GgaFix, HeadingReading, NmeaEvent

__all__ = [
    "CSV_HEADER",
    "Gap",
    "PathRecorder",
    "RecordPoint",
    "RecordedPoint",
    "RecorderStats",
    "format_point",
]

CSV_HEADER = "lat,lon,height"

# The estimator only pairs epochs here (no prediction), so its wheelbase is never used.
_UNUSED_WHEELBASE = 1.0


class RecordPoint(StrEnum):
    """Which point of the vehicle is recorded."""

    REAR_AXLE = "rear-axle"
    TOOL = "tool"


@dataclass(frozen=True, slots=True)
class Gap:
    """Accepted epochs stopped before this point: the loader will draw a straight line here."""

    distance: float  # m between the last accepted epoch's point and this epoch's
    duration: float  # s between the two epochs
    epochs_lost: int  # fixes received in between that gave no accepted epoch


@dataclass(frozen=True, slots=True)
class RecordedPoint:
    """One kept point: ENU in the recorder's datum (m), WGS84, and where it lies on the track."""

    index: int
    east: float
    north: float
    up: float
    latitude_deg: float
    longitude_deg: float
    height_m: float
    yaw: float  # rad, the vehicle's (CCW from east)
    at: float  # s, monotonic validity time of the epoch
    distance: float  # m along the recorded track from the first point
    gap: Gap | None


@dataclass(slots=True)
class RecorderStats:
    """The recorder's counts. It keeps one and counts in it; :attr:`PathRecorder.stats` hands
    out a copy."""

    fixes: int = 0  # GGA fixes received
    fixes_skipped: int = 0  # quality not accepted
    headings: int = 0
    headings_skipped: int = 0  # THS mode other than A
    epochs: int = 0  # accepted (paired, good quality)
    epochs_unpaired: int = 0  # a position or heading without its partner (the estimator's)
    reversing: int = 0  # accepted epochs not kept because O moved backwards
    points: int = 0
    length: float = 0.0  # m
    gaps: int = 0


def format_point(point: RecordedPoint) -> str:
    """The CSV line (without newline) for :data:`CSV_HEADER`."""
    return f"{point.latitude_deg:.9f},{point.longitude_deg:.9f},{point.height_m:.4f}"


def _fix_height(fix: GgaFix) -> float | None:
    if fix.height_m is not None:
        return fix.height_m
    return fix.altitude_m


class PathRecorder:
    """Turns a stream of GNSS events into the kept points of the driven track. See the module."""

    def __init__(
        self,
        lever_arm: LeverArm,
        implement: ImplementGeometry,
        point: RecordPoint,
        spacing: float,
        *,
        fix_qualities: frozenset[int] = frozenset({int(FixQuality.RTK_FIXED)}),
        pairing_window: float = 0.05,
        receiver_latency: float = 0.0,
        gap_time: float = 0.5,
    ) -> None:
        if not (math.isfinite(spacing) and 0.01 <= spacing <= 100.0):
            raise ConfigError("record.spacing", f"must be within [0.01, 100] m, got {spacing!r}")
        if not (math.isfinite(gap_time) and gap_time > 0.0):
            raise ConfigError("record.gap_time", f"must be > 0 s, got {gap_time!r}")
        if not fix_qualities:
            raise ConfigError("record.fix_qualities", "must accept at least one GGA quality")
        self._implement = implement
        self.point: Final = RecordPoint(point)
        self.spacing: Final = float(spacing)
        self._qualities = frozenset(int(q) for q in fix_qualities)
        self._gap_time = float(gap_time)
        self._lever_arm = lever_arm
        self._estimator = PoseEstimator(
            EstimatorConfig(
                wheelbase=_UNUSED_WHEELBASE,
                lever_arm=lever_arm,
                receiver_latency=receiver_latency,
                pairing_window=pairing_window,
            )
        )
        self._datum: Datum | None = None
        self._pending_up = 0.0  # up of the antenna for the position awaiting its heading
        # The last kept point (recorded point, O) and the last accepted epoch.
        self._kept: tuple[float, float] | None = None
        self._kept_o: tuple[float, float] | None = None
        self._last_epoch: tuple[float, float, float] | None = None  # x, y, valid_at
        self._fixes_since_epoch = 0
        self._pending_gap: Gap | None = None
        self._stats = RecorderStats()

    # -- properties -----------------------------------------------------------------------------

    @property
    def datum(self) -> Datum | None:
        """The ENU origin: the first accepted fix (None before it)."""
        return self._datum

    @property
    def stats(self) -> RecorderStats:
        """A copy of the counts so far."""
        estimator = self._estimator
        unpaired = estimator.positions_unpaired + estimator.headings_unpaired
        return replace(self._stats, epochs_unpaired=unpaired)

    # -- inputs ---------------------------------------------------------------------------------

    def on_event(self, event: NmeaEvent) -> RecordedPoint | None:
        """Feed any decoded NMEA event; returns the point kept by it, if any (VTG is ignored)."""
        if isinstance(event, GgaFix):
            self.on_fix(event)
            return None
        if isinstance(event, HeadingReading):
            return self.on_heading(event)
        return None

    def on_fix(self, fix: GgaFix) -> None:
        self._stats.fixes += 1
        self._fixes_since_epoch += 1
        if int(fix.quality) not in self._qualities:
            self._stats.fixes_skipped += 1
            self._estimator.invalidate()  # its heading must not pair with an older position
            return
        height = _fix_height(fix)
        datum = self._datum
        if datum is None:
            datum = Datum(fix.latitude_deg, fix.longitude_deg, height or 0.0)
            self._datum = datum
        east, north, up = geodetic_to_enu(
            fix.latitude_deg, fix.longitude_deg, datum.height_m if height is None else height, datum
        )
        self._pending_up = up
        self._estimator.on_position(east, north, int(fix.quality), fix.received_at)

    def on_heading(self, heading: HeadingReading) -> RecordedPoint | None:
        self._stats.headings += 1
        if heading.mode not in (None, "A"):
            self._stats.headings_skipped += 1
            self._estimator.invalidate()
            return None
        epoch = self._estimator.on_heading(heading.yaw, heading.received_at)
        if epoch is None:
            return None
        self._stats.epochs += 1
        pose = epoch.rear_axle
        if self.point is RecordPoint.TOOL:
            x, y = tool_point(pose.x, pose.y, pose.yaw, self._implement)
        else:
            x, y = pose.x, pose.y
        self._note_gap(x, y, epoch.valid_at)
        self._last_epoch = (x, y, epoch.valid_at)
        self._fixes_since_epoch = 0
        kept, kept_o = self._kept, self._kept_o
        step = 0.0
        if kept is not None and kept_o is not None:
            step = math.hypot(x - kept[0], y - kept[1])
            if step < self.spacing:
                return None
            forward = (pose.x - kept_o[0]) * math.cos(pose.yaw) + (pose.y - kept_o[1]) * math.sin(
                pose.yaw
            )
            if forward <= 0.0:
                self._stats.reversing += 1
                return None
        return self._keep(x, y, pose.x, pose.y, pose.yaw, epoch.valid_at, step)

    # -- internals ------------------------------------------------------------------------------

    def _note_gap(self, x: float, y: float, at: float) -> None:
        last = self._last_epoch
        if last is None:
            return
        lost = max(0, self._fixes_since_epoch - 1)
        duration = at - last[2]
        if lost == 0 and duration <= self._gap_time:
            return
        distance = math.hypot(x - last[0], y - last[1])
        if distance > 2.0 * self.spacing:
            self._pending_gap = Gap(distance=distance, duration=duration, epochs_lost=lost)

    def _keep(
        self, x: float, y: float, ox: float, oy: float, yaw: float, at: float, step: float
    ) -> RecordedPoint:
        datum = self._datum
        assert datum is not None  # an epoch needs an accepted fix, which set the datum
        up = self._pending_up - self._lever_arm.z
        lat, lon, height = enu_to_geodetic(x, y, up, datum)
        gap, self._pending_gap = self._pending_gap, None
        if gap is not None:
            self._stats.gaps += 1
        self._stats.length += step
        point = RecordedPoint(
            index=self._stats.points,
            east=x,
            north=y,
            up=up,
            latitude_deg=lat,
            longitude_deg=lon,
            height_m=height,
            yaw=yaw,
            at=at,
            distance=self._stats.length,
            gap=gap,
        )
        self._stats.points += 1
        self._kept = (x, y)
        self._kept_o = (ox, oy)
        return point
