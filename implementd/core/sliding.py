"""Sliding-angle observer: rear and front sideslip angles (beta_R, beta_F) from GNSS and encoders.

Theory of operation
-------------------
Model: the extended kinematic model of Lenain et al. (ICRA 2006, "Sideslip angles observer for
vehicle guidance in sliding conditions"), written with the wheel-speed sensor's v_x (the speed
of O along the body axis; the speed of O itself is v_x / cos(beta_R)). Frames and signs as in
conventions.md; beta_R is the angle from the body axis to O's velocity (> 0: O moves to the
left of where it points), beta_F the angle from the front wheel plane to the front axle's
velocity:

    x'  = v_x (cos(psi) - tan(beta_R) sin(psi))        y' = v_x (sin(psi) + tan(beta_R) cos(psi))
    psi' = v_x kappa / L,   kappa = tan(delta + beta_F) - tan(beta_R)                     (S1)

(kappa = cos(beta_R) tan(delta + beta_F) - sin(beta_R) per unit of O's speed, Lenain's form).
beta_R and beta_F are treated as slowly varying.

Which observer, and why. Lenain's observer treats the sliding angles as the *inputs* of a copy of
the model and inverts it so that the copy's (y, theta~) follow the measured ones with a chosen
first-order dynamics. We keep that structure -- the sliding angles are what makes the model's
motion match the measured motion -- but give each angle its own state with integral action, i.e.
a second-order observer per channel rather than a model inversion: the inversion differentiates
1-2 cm of RTK noise every 0.1 s, the integral form averages it. An EKF on the same model would do
the same job with covariances to tune and 5x5 matrix work per epoch; here the error dynamics
decouple exactly (below), so two pole pairs give the convergence distance in closed form, the
cost is a few microseconds, and the bounds are explicit. The observer works on the vehicle's
pose, not on the path deviations, so it does not care which path or law is running.

Per control tick the observer propagates its pose with (S1) and the measured v_x, delta
(:meth:`SlidingObserver.predict`). At each GNSS epoch (pose of O from position + heading, valid
at ``valid_at``) it compares the measurement with its own pose at that instant (kept in a short
history, so receiver latency is handled) and corrects, over the distance ds driven since the
previous epoch (' = d/ds, s driven at v_x):

    e_lat = lateral position innovation (body frame),  e_psi = wrap(psi_meas - psi_pred)
    position += l1 ds e_lat (across the body),         beta_R += (l2 / g_R) ds e_lat       (S2)
    psi      += m1 ds e_psi,                           beta_F += (L m2 / g_F) ds e_psi
                                                                 + (g_R / g_F) d(beta_R)  (S3)

with g_F = sec^2(delta + beta_F) and g_R = sec^2(beta_R) (the partial derivatives of kappa).
The last term of (S3) keeps kappa unchanged when beta_R moves: the heading only sees kappa, so
the heading channel is then autonomous. Linearised, with eps = true - predicted:

    eps_psi' = q - m1 eps_psi,          q' = -m2 eps_psi          (q: the kappa error / L)
    eps_lat' = g_R b_R + eps_psi - l1 eps_lat,    b_R' = -l2 eps_lat  (b_R = beta_R error)

so the characteristic polynomials are s^2 + m1 s + m2 (heading, beta_F) and s^2 + l1 s + l2
(lateral, beta_R), driven by the heading channel: block triangular, poles set by
l1 = 2 zeta w_l, l2 = w_l^2, m1 = 2 zeta w_h, m2 = w_h^2 (w in 1/m). The longitudinal innovation
only corrects the position (gain ``longitudinal_gain`` per epoch): wheel slip is not estimated.

Convergence: the observer is declared converged after ``convergence_distance`` metres of valid
epochs since its last reset, by default the 5 % settling distance of the slower pair
(:func:`implementd.core.laws.theoretical_settling_distance`). Noise: an epoch's position noise
sigma_p and heading noise sigma_psi reach beta_R about as sigma_p sqrt(ds w_l^3) and beta_F
as L sigma_psi sqrt(ds w_h^3) (a type-2 loop); the tests measure both against the dynamic model.

Validity and faults (the estimate is never a command by itself):
- speed below ``min_speed``: prediction continues, the sliding angles are held (no update);
- an epoch gap longer than ``max_gap`` or a position / heading innovation beyond
  ``max_position_innovation`` / ``max_heading_innovation`` (a jump): reset, not converged;
- |beta| reaching ``max_beta``: the estimate is clamped there (bounded) and the observer
  reports :attr:`SlidingFault.IMPLAUSIBLE` until :meth:`SlidingObserver.reset` (an operator's
  re-engage) -- a fault for the supervisor; three innovation resets without a convergence
  between them (a vehicle sliding away faster than any plausible angle) are
  :attr:`SlidingFault.DIVERGED`.

Sans-IO: no clock, no I/O; times are arguments. Units: m, rad, s, m/s.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import StrEnum
from typing import NamedTuple

from implementd.core.angles import wrap_angle
from implementd.core.estimation import Pose2D
from implementd.core.laws import theoretical_settling_distance
from implementd.core.ranges import require_within

__all__ = [
    "ObserverState",
    "SlidingEstimate",
    "SlidingFault",
    "SlidingObserver",
    "SlidingObserverConfig",
]


@dataclass(frozen=True, slots=True)
class SlidingObserverConfig:
    """Observer settings; bandwidths in 1/m (distance domain), angles in rad."""

    wheelbase: float
    lateral_bandwidth: float = 0.8  # w_l (1/m): beta_R channel
    heading_bandwidth: float = 1.5  # w_h (1/m): beta_F channel
    damping: float = 0.9  # zeta of both pairs
    longitudinal_gain: float = 0.5  # fraction of the along-track innovation applied per epoch
    max_beta: float = math.radians(10.0)
    max_position_innovation: float = 0.5  # m
    max_heading_innovation: float = math.radians(10.0)
    min_speed: float = 0.2  # m/s
    max_gap: float = 0.5  # s between epochs
    convergence_distance: float | None = None  # m; None: 5 % settling of the slower pair

    def __post_init__(self) -> None:
        require_within("vehicle.wheelbase", self.wheelbase, 0.1, 20.0)
        require_within("sliding.lateral_bandwidth", self.lateral_bandwidth, 0.05, 5.0)
        require_within("sliding.heading_bandwidth", self.heading_bandwidth, 0.05, 10.0)
        require_within("sliding.damping", self.damping, 0.3, 2.0)
        require_within("sliding.longitudinal_gain", self.longitudinal_gain, 0.0, 1.0)
        require_within("sliding.max_beta_deg", self.max_beta, math.radians(0.5), math.radians(30.0))
        require_within("sliding.max_position_innovation", self.max_position_innovation, 0.01, 10.0)
        require_within(
            "sliding.max_heading_innovation_deg",
            self.max_heading_innovation,
            math.radians(0.1),
            math.radians(90.0),
        )
        require_within("sliding.min_speed", self.min_speed, 0.01, 5.0)
        require_within("sliding.max_gap", self.max_gap, 0.01, 10.0)
        if self.convergence_distance is not None:
            require_within("sliding.convergence_distance", self.convergence_distance, 0.0, 1000.0)

    @property
    def gains(self) -> tuple[float, float, float, float]:
        """(l1, l2, m1, m2), eqs. S2-S3."""
        z = self.damping
        wl, wh = self.lateral_bandwidth, self.heading_bandwidth
        return 2.0 * z * wl, wl * wl, 2.0 * z * wh, wh * wh

    @property
    def settling_distance(self) -> float:
        """Distance (m) after which the slower pair has settled within 5 %."""
        if self.convergence_distance is not None:
            return self.convergence_distance
        l1, l2, m1, m2 = self.gains
        return max(
            theoretical_settling_distance(l2, l1, band=0.05),
            theoretical_settling_distance(m2, m1, band=0.05),
        )


# Innovation resets in a row (no convergence between them) that make the observer give up.
_MAX_JUMPS = 3


class ObserverState(StrEnum):
    IDLE = "idle"  # no epoch yet (or just reset)
    CONVERGING = "converging"
    CONVERGED = "converged"
    FAULT = "fault"


class SlidingFault(StrEnum):
    IMPLAUSIBLE = "sliding-implausible"  # |beta| reached max_beta
    DIVERGED = "sliding-diverged"  # repeated innovation resets without converging in between


class SlidingEstimate(NamedTuple):
    """The observer's output; ``usable`` is what a law may rely on."""

    beta_rear: float
    beta_front: float
    state: ObserverState
    distance: float  # m of valid epochs since the last reset
    fault: SlidingFault | None = None
    resets: int = 0

    @property
    def converged(self) -> bool:
        return self.state is ObserverState.CONVERGED

    @property
    def usable(self) -> bool:
        return self.state is ObserverState.CONVERGED and self.fault is None


@dataclass(slots=True)
class _Sample:
    at: float
    x: float
    y: float
    yaw: float


class SlidingObserver:
    """Estimates (beta_R, beta_F) on the extended kinematic model (module docstring)."""

    def __init__(self, config: SlidingObserverConfig) -> None:
        self._config = config
        self._gains = config.gains
        self._settle = config.settling_distance
        self._pose: Pose2D | None = None
        self._at = 0.0
        self._beta_r = 0.0
        self._beta_f = 0.0
        self._distance = 0.0  # valid distance since reset
        self._driven = 0.0  # distance since the last epoch
        self._last_epoch: float | None = None
        self._fault: SlidingFault | None = None
        self._history: deque[_Sample] = deque(maxlen=128)
        self._steering = 0.0
        self._speed = 0.0
        self._jumps = 0  # innovation resets since the last convergence
        self.resets = 0

    @property
    def config(self) -> SlidingObserverConfig:
        return self._config

    def reset(self) -> None:
        """Forget everything, faults included (an operator's re-engage)."""
        self._restart()
        self._fault = None
        self._jumps = 0

    def _restart(self) -> None:
        """Start over from the next epoch (after a jump or a gap); a fault stays."""
        self._pose = None
        self._beta_r = 0.0
        self._beta_f = 0.0
        self._distance = 0.0
        self._driven = 0.0
        self._last_epoch = None
        self._history.clear()
        self.resets += 1

    def estimate(self) -> SlidingEstimate:
        if self._fault is not None:
            state = ObserverState.FAULT
        elif self._pose is None:
            state = ObserverState.IDLE
        elif self._distance >= self._settle:
            state = ObserverState.CONVERGED
        else:
            state = ObserverState.CONVERGING
        return SlidingEstimate(
            self._beta_r, self._beta_f, state, self._distance, self._fault, self.resets
        )

    def predict(self, speed: float, steering: float, now: float) -> None:
        """Propagate the observer's pose to ``now`` with (S1) and the measured v_x, delta."""
        if not (math.isfinite(speed) and math.isfinite(steering) and math.isfinite(now)):
            return
        self._speed = speed
        self._steering = steering
        pose = self._pose
        if pose is None:
            return
        dt = now - self._at
        if dt <= 0.0:
            return
        self._pose = self._propagate(pose, speed, steering, dt)
        self._at = now
        self._driven += abs(speed) * dt
        self._history.append(_Sample(now, self._pose.x, self._pose.y, self._pose.yaw))

    def _propagate(self, pose: Pose2D, vx: float, delta: float, dt: float) -> Pose2D:
        tan_r = math.tan(self._beta_r)
        kappa = math.tan(delta + self._beta_f) - tan_r
        turn = vx * dt * kappa / self._config.wheelbase
        mid = pose.yaw + 0.5 * turn
        c, s = math.cos(mid), math.sin(mid)
        d = vx * dt
        return Pose2D(
            pose.x + d * (c - tan_r * s), pose.y + d * (s + tan_r * c), wrap_angle(pose.yaw + turn)
        )

    def _predicted_at(self, at: float) -> Pose2D | None:
        """The observer's pose at ``at`` from its history (linear interpolation)."""
        history = self._history
        if not history or at > history[-1].at + 1e-9 or at < history[0].at - 1e-9:
            return None
        later = history[-1]
        for sample in reversed(history):
            if sample.at <= at:
                if later.at - sample.at <= 1e-12:
                    return Pose2D(sample.x, sample.y, sample.yaw)
                w = (at - sample.at) / (later.at - sample.at)
                return Pose2D(
                    sample.x + w * (later.x - sample.x),
                    sample.y + w * (later.y - sample.y),
                    wrap_angle(sample.yaw + w * wrap_angle(later.yaw - sample.yaw)),
                )
            later = sample
        return None

    def _start(self, measured: Pose2D, valid_at: float, now: float) -> None:
        pose = measured
        if now > valid_at and self._speed > 0.0:
            pose = self._propagate(measured, self._speed, self._steering, now - valid_at)
        self._pose = pose
        self._at = max(now, valid_at)
        self._driven = 0.0
        self._last_epoch = valid_at
        self._history.clear()
        self._history.append(_Sample(valid_at, measured.x, measured.y, measured.yaw))
        if self._at > valid_at:
            self._history.append(_Sample(self._at, pose.x, pose.y, pose.yaw))

    def on_epoch(self, measured: Pose2D, valid_at: float, now: float) -> SlidingEstimate:
        """Correct with a measured pose of O valid at ``valid_at`` (<= ``now``), eqs. S2-S3."""
        cfg = self._config
        values = (measured.x, measured.y, measured.yaw, valid_at, now)
        if not all(math.isfinite(v) for v in values):
            return self.estimate()
        if (
            self._pose is None
            or self._last_epoch is None
            or valid_at - self._last_epoch > cfg.max_gap
        ):
            if self._pose is not None:
                self._restart()
            self._start(measured, valid_at, now)
            return self.estimate()
        if valid_at <= self._last_epoch:
            return self.estimate()
        predicted = self._predicted_at(valid_at)
        if predicted is None:
            predicted = self._pose
        dx = measured.x - predicted.x
        dy = measured.y - predicted.y
        c, s = math.cos(predicted.yaw), math.sin(predicted.yaw)
        e_lon = dx * c + dy * s
        e_lat = -dx * s + dy * c
        e_psi = wrap_angle(measured.yaw - predicted.yaw)
        if (
            math.hypot(e_lon, e_lat) > cfg.max_position_innovation
            or abs(e_psi) > cfg.max_heading_innovation
        ):
            self._restart()
            self._jumps += 1
            if self._jumps >= _MAX_JUMPS:
                self._fault = SlidingFault.DIVERGED
            self._start(measured, valid_at, now)
            return self.estimate()
        ds = self._driven
        self._driven = 0.0
        self._last_epoch = valid_at
        l1, l2, m1, m2 = self._gains
        k_lon = cfg.longitudinal_gain
        corr_lat = min(l1 * ds, 1.0) * e_lat
        corr_lon = k_lon * e_lon
        corr_psi = min(m1 * ds, 1.0) * e_psi
        if self._speed >= cfg.min_speed and ds > 0.0:
            g_r = 1.0 / math.cos(self._beta_r) ** 2
            g_f = 1.0 / math.cos(self._steering + self._beta_f) ** 2
            d_beta_r = l2 / g_r * ds * e_lat
            d_beta_f = cfg.wheelbase * m2 / g_f * ds * e_psi + g_r / g_f * d_beta_r
            self._set_betas(self._beta_r + d_beta_r, self._beta_f + d_beta_f)
            self._distance += ds
            if self._distance >= self._settle:
                self._jumps = 0
        # Shift the current pose and its history by the correction made at valid_at.
        shift_x = corr_lon * c - corr_lat * s
        shift_y = corr_lon * s + corr_lat * c
        pose = self._pose
        assert pose is not None
        self._pose = Pose2D(pose.x + shift_x, pose.y + shift_y, wrap_angle(pose.yaw + corr_psi))
        for sample in self._history:
            sample.x += shift_x
            sample.y += shift_y
            sample.yaw = wrap_angle(sample.yaw + corr_psi)
        while len(self._history) > 1 and self._history[0].at < valid_at:
            self._history.popleft()
        return self.estimate()

    def _set_betas(self, beta_r: float, beta_f: float) -> None:
        limit = self._config.max_beta
        if abs(beta_r) >= limit or abs(beta_f) >= limit:
            self._fault = SlidingFault.IMPLAUSIBLE
        self._beta_r = max(-limit, min(limit, beta_r))
        self._beta_f = max(-limit, min(limit, beta_f))
