"""Pose estimation: antenna fix + heading -> rear-axle pose O, predicted to the control instant.

Theory of operation
-------------------
Frames (conventions.md): local ENU, x east, y north, yaw psi counter-clockwise from east. The
vehicle frame has its origin O at the middle of the rear axle, x forward, y left. The GNSS antenna
A sits at the lever arm (ax, ay, az) in that frame, so

    O = A - R(psi) (f, l),      R(psi) = [[cos, -sin], [sin, cos]],

where (f, l) is the horizontal part of the arm rotated by the vehicle's pitch theta and roll
phi (right-handed about x forward and y left: phi > 0 lowers the right side, theta > 0 the
nose; the yaw-pitch-roll order Rz(psi) Ry(theta) Rx(phi)):

    l = ay cos(phi) - az sin(phi),
    f = ax cos(theta) + (ay sin(phi) + az cos(phi)) sin(theta).                  (T1)

On flat ground (f, l) = (ax, ay). A heading source that also gives roll/pitch (PTNL,AVR,
PSSN,HRP, UBX RELPOSNED) passes them with the heading; without one they are taken as 0, an
error of az sin(phi) sideways (2.6 cm per degree for az = 1.5 m) and az sin(theta) along track.

Epochs: the receiver sends a GGA (position) and an HDT/THS (heading) for each epoch, in one burst.
A heading is paired with the most recent position when it arrives within ``pairing_window``
seconds of it and before the next position; otherwise both are dropped rather than mixed across
epochs. The epoch is valid at ``received_at - receiver_latency`` (monotonic time of receipt of
the last byte, minus the receiver's documented output latency) — never the GNSS clock.

Prediction (dead reckoning): between fixes, the pose is integrated from the epoch's validity time
to the requested instant with the kinematic bicycle model (H1-H3)

    x' = v cos psi,  y' = v sin psi,  psi' = v tan(delta) / L,

using the latest measured steering angle delta and speed v, handed in by their owner (both
change little over the at
most ``max_prediction`` seconds this covers). The integration is exact for constant inputs
(motion on a circular arc), so a prediction over 0.1 s adds no discretisation error. A daemon's
``max_prediction`` is never below the supervisor's GNSS staleness limit
(:func:`dead_reckoning_limit`): a pose that aged out first would be reported as off_path, not as
the gnss_stale that caused it.

Speed: from the CAN speed frame when the vehicle provides one; otherwise from successive fixes,
as the displacement of O along the heading over a baseline of at least ``speed_baseline``
seconds (a 1.5 cm RTK noise over 0.1 s would give 0.2 m/s of speed noise; over 0.5 s, 0.04 m/s).
The VTG course is never used for speed or heading at low speed.

Units: metres, radians, seconds, m/s. No clock reads: every time is an argument.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Final, NamedTuple

from implementd.core.angles import wrap_angle
from implementd.core.readonly import read_only
from implementd.errors import ConfigError


@dataclass(frozen=True, slots=True)
class Pose2D:
    """A planar pose in the local ENU frame: position (m) and yaw (rad, CCW from east)."""

    x: float
    y: float
    yaw: float


@dataclass(frozen=True, slots=True)
class LeverArm:
    """Antenna position in the vehicle frame (m): x forward, y left, z up from O."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


def level_lever_arm(arm: LeverArm, roll: float = 0.0, pitch: float = 0.0) -> tuple[float, float]:
    """The lever arm's horizontal part (forward, left) in the level frame of the heading.

    The arm is rotated by Ry(pitch) Rx(roll) (right-handed about x forward and y left: roll > 0
    lowers the right side, pitch > 0 lowers the nose), eq. (T1) in the module docstring.
    Exactly (ax, ay) on flat ground.
    """
    cos_r, sin_r = math.cos(roll), math.sin(roll)
    up = arm.y * sin_r + arm.z * cos_r
    return arm.x * math.cos(pitch) + up * math.sin(pitch), arm.y * cos_r - arm.z * sin_r


def rear_axle_from_antenna(
    antenna_x: float,
    antenna_y: float,
    yaw: float,
    arm: LeverArm,
    roll: float = 0.0,
    pitch: float = 0.0,
) -> Pose2D:
    """The pose of O from the antenna's ENU position, the vehicle yaw and its roll/pitch."""
    forward, left = level_lever_arm(arm, roll, pitch)
    cos_p = math.cos(yaw)
    sin_p = math.sin(yaw)
    return Pose2D(
        antenna_x - (forward * cos_p - left * sin_p),
        antenna_y - (forward * sin_p + left * cos_p),
        yaw,
    )


def antenna_from_rear_axle(
    pose: Pose2D, arm: LeverArm, roll: float = 0.0, pitch: float = 0.0
) -> tuple[float, float]:
    """The antenna's ENU position for a pose of O (inverse of :func:`rear_axle_from_antenna`)."""
    forward, left = level_lever_arm(arm, roll, pitch)
    cos_p = math.cos(pose.yaw)
    sin_p = math.sin(pose.yaw)
    return (
        pose.x + forward * cos_p - left * sin_p,
        pose.y + forward * sin_p + left * cos_p,
    )


def propagate(
    pose: Pose2D, speed: float, steering_angle: float, wheelbase: float, dt: float
) -> Pose2D:
    """Integrate the kinematic bicycle exactly over ``dt`` for constant speed and steering.

    The arc is written as its chord, d sinc(turn / 2), along the mean heading: exact, and free
    of the R (sin - sin) cancellation that a huge radius causes on nearly straight arcs.
    """
    distance = speed * dt
    turn = distance * math.tan(steering_angle) / wheelbase
    half = 0.5 * turn
    sinc = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
    chord = distance * sinc
    mid = pose.yaw + half
    return Pose2D(
        pose.x + chord * math.cos(mid),
        pose.y + chord * math.sin(mid),
        wrap_angle(pose.yaw + turn),
    )


DEFAULT_MAX_PREDICTION = 0.5  # s of dead reckoning when the GNSS limit is shorter


def dead_reckoning_limit(configured: float | None, gnss_max_age: float) -> float:
    """``max_prediction`` (s) for a daemon whose supervisor calls GNSS stale past
    ``gnss_max_age`` (s): ``configured`` (``[estimation] max_prediction``), or by default the
    longer of 0.5 s and ``gnss_max_age``, so that every GNSS gap the supervisor tolerates is
    dead-reckoned and a longer one is reported as gnss_stale, its cause. A configured value below
    ``gnss_max_age`` is refused: the pose would age out first, and the gap be reported as
    off_path (a symptom) with no root of its own."""
    if configured is None:
        return max(DEFAULT_MAX_PREDICTION, gnss_max_age)
    if configured < gnss_max_age:
        raise ConfigError(
            "estimation.max_prediction",
            f"{configured:g} s is below the GNSS staleness limit {gnss_max_age:g} s (the GNSS "
            "period + supervisor.gnss_late): a GNSS gap would end the pose before GNSS is called "
            "stale and be reported as off_path; raise it or leave it out (default: that limit)",
        )
    return configured


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """Parameters of :class:`PoseEstimator`; validated on construction."""

    wheelbase: float
    lever_arm: LeverArm = field(default_factory=LeverArm)
    receiver_latency: float = 0.0
    pairing_window: float = 0.05
    max_prediction: float = DEFAULT_MAX_PREDICTION
    speed_baseline: float = 0.5
    speed_from_can: bool = True

    def __post_init__(self) -> None:
        checks = (
            ("vehicle.wheelbase", self.wheelbase, 0.1, 20.0),
            ("gnss.receiver_latency", self.receiver_latency, 0.0, 1.0),
            ("gnss.pairing_window", self.pairing_window, 0.001, 1.0),
            ("estimation.max_prediction", self.max_prediction, 0.01, 5.0),
            ("estimation.speed_baseline", self.speed_baseline, 0.05, 10.0),
        )
        for key, value, low, high in checks:
            if not (math.isfinite(value) and low <= value <= high):
                raise ConfigError(key, f"must be within [{low}, {high}], got {value!r}")
        for axis in ("x", "y", "z"):
            value = getattr(self.lever_arm, axis)
            if not (math.isfinite(value) and abs(value) <= 20.0):
                raise ConfigError(f"vehicle.antenna.{axis}", f"must be within 20 m, got {value!r}")


@dataclass(frozen=True, slots=True)
class Epoch:
    """A position and a heading from the same receiver epoch, with O derived from them."""

    rear_axle: Pose2D
    quality: int
    valid_at: float
    received_at: float
    roll: float = 0.0  # rad, the tilt the lever arm was rotated by (T1)
    pitch: float = 0.0


class PoseEstimate(NamedTuple):
    """The pose of O predicted for ``at``, with what it was built from."""

    pose: Pose2D
    speed: float | None
    steering_angle: float | None
    at: float
    epoch: Epoch

    @property
    def age(self) -> float:
        """Seconds between the epoch's validity and the instant of the estimate."""
        return self.at - self.epoch.valid_at


class PoseEstimator:
    """Pairs positions with headings by epoch and predicts O's pose to each control instant."""

    def __init__(self, config: EstimatorConfig) -> None:
        self._config = config
        self._pending: tuple[float, float, int, float] | None = None  # x, y, quality, received_at
        self._epoch: Epoch | None = None
        self._fix_speed: float | None = None
        # GNSS input state (this estimator is its one owner); kept across invalidate().
        self._gnss_at: float | None = None  # receipt of the position of the last paired epoch
        self._heading_at: float | None = None  # receipt of the last heading, paired or not
        self._fix_quality: int | None = None  # of the last position used
        self._history: deque[Epoch] = deque(maxlen=64)
        self.epochs_paired = 0
        self.positions_unpaired = 0
        self.headings_unpaired = 0

    config: Final[EstimatorConfig] = read_only("_config")
    last_epoch: Final[Epoch | None] = read_only("_epoch")
    gnss_at: Final[float | None] = read_only(
        "_gnss_at",
        "Receipt time of the position of the last complete epoch (position + heading).\n\n"
        "GNSS is fresh only when a whole epoch is usable: a GGA with no HDT must not keep the "
        "supervisor happy while the pose is dead-reckoned from an older epoch.",
    )
    heading_at: Final[float | None] = read_only(
        "_heading_at", "Receipt time of the last heading, paired or not."
    )
    fix_quality: Final[int | None] = read_only(
        "_fix_quality", "GGA quality of the last position handed to :meth:`on_position`."
    )

    def on_position(self, east: float, north: float, quality: int, received_at: float) -> None:
        """An antenna position (ENU metres at the path's datum) from a GGA."""
        if self._pending is not None:
            self.positions_unpaired += 1
        self._pending = (east, north, quality, received_at)
        self._fix_quality = quality

    def on_heading(
        self,
        yaw: float,
        received_at: float,
        *,
        roll: float | None = None,
        pitch: float | None = None,
    ) -> Epoch | None:
        """A heading (yaw, rad); completes the epoch if it pairs with the pending position.

        ``roll``/``pitch`` (rad, when the heading source gives them) tilt the lever arm (T1).
        """
        self._heading_at = received_at
        pending = self._pending
        if pending is None or not (0.0 <= received_at - pending[3] <= self._config.pairing_window):
            self.headings_unpaired += 1
            if pending is not None and received_at - pending[3] > self._config.pairing_window:
                self.positions_unpaired += 1
                self._pending = None
            return None
        self._pending = None
        east, north, quality, position_at = pending
        epoch = Epoch(
            rear_axle=rear_axle_from_antenna(
                east, north, yaw, self._config.lever_arm, roll or 0.0, pitch or 0.0
            ),
            quality=quality,
            valid_at=position_at - self._config.receiver_latency,
            received_at=received_at,
            roll=roll or 0.0,
            pitch=pitch or 0.0,
        )
        self._update_fix_speed(epoch)
        self._epoch = epoch
        self._history.append(epoch)
        self._gnss_at = position_at
        self.epochs_paired += 1
        return epoch

    def invalidate(self) -> None:
        """Forget the current epoch (e.g. after a position jump or a quality drop)."""
        self._epoch = None
        self._pending = None
        self._history.clear()
        self._fix_speed = None

    def speed(self, can_speed: float | None) -> float | None:
        """The speed used for prediction: CAN when configured, otherwise from the fixes."""
        if self._config.speed_from_can:
            return can_speed
        return self._fix_speed

    def _update_fix_speed(self, epoch: Epoch) -> None:
        # Oldest epoch at least a baseline ago: a longer baseline divides the position noise.
        base: Epoch | None = None
        for past in reversed(self._history):
            if epoch.valid_at - past.valid_at >= self._config.speed_baseline:
                base = past
                break
        if base is None:
            return
        dt = epoch.valid_at - base.valid_at
        if dt > 4.0 * self._config.speed_baseline:
            self._fix_speed = None
            return
        dx = epoch.rear_axle.x - base.rear_axle.x
        dy = epoch.rear_axle.y - base.rear_axle.y
        mean_yaw = base.rear_axle.yaw + 0.5 * wrap_angle(epoch.rear_axle.yaw - base.rear_axle.yaw)
        self._fix_speed = (dx * math.cos(mean_yaw) + dy * math.sin(mean_yaw)) / dt

    def predict(
        self, now: float, *, steering_angle: float | None, can_speed: float | None
    ) -> PoseEstimate | None:
        """O's pose at ``now``; None without an epoch or beyond ``max_prediction``.

        ``steering_angle`` (rad) and ``can_speed`` (m/s) are the latest measurements (their
        owner is the caller); None when never received.
        """
        epoch = self._epoch
        if epoch is None:
            return None
        dt = now - epoch.valid_at
        config = self._config
        if dt < 0.0 or dt > config.max_prediction:
            return None
        speed = self.speed(can_speed)
        pose = epoch.rear_axle
        if speed is not None and steering_angle is not None and dt > 0.0:
            pose = propagate(pose, speed, steering_angle, config.wheelbase, dt)
        return PoseEstimate(pose, speed, steering_angle, now, epoch)
