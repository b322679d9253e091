"""The simulated vehicle: kinematic bicycle, steering actuator and sensors.

Theory of operation
-------------------
Plant (H1-H3, conventions.md): the rear-axle midpoint O moves as a kinematic bicycle of
wheelbase L,

    x' = v cos(psi + beta),  y' = v sin(psi + beta),  psi' = v tan(delta) / L,

with an optional constant side-slip angle beta (a disturbance the laws do not model: H2 broken
on purpose). psi is the yaw, counter-clockwise from east; delta > 0 steers left.

Steering actuator: the request goes through a pure dead time, is saturated to +-max angle, and
the wheel follows it with a first-order lag (time constant tau) whose slew is rate-limited:

    delta' = clamp((sat(request(t - dead_time)) - delta) / tau, -rate_max, rate_max).

Integration: a fixed physics step (default 5 ms) with the exact arc solution for each step
(:func:`implementd.core.estimation.propagate`), the actuator by forward Euler inside that step.

Sensors (seeded, reproducible): the GNSS antenna at the lever arm (ax, ay) gives its ENU position
with Gaussian noise (RTK: 1-2 cm per axis) and a true heading with Gaussian noise, at the GNSS
rate; the steering encoder gives delta with noise and the speed sensor v with noise. Units SI.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from implementd.core.angles import wrap_angle
from implementd.core.estimation import LeverArm, Pose2D, antenna_from_rear_axle, propagate
from implementd.core.ranges import require_within


@dataclass(frozen=True, slots=True)
class VehicleModel:
    """Physical parameters of the simulated vehicle."""

    wheelbase: float = 1.2
    max_steering_angle: float = math.radians(30.0)
    max_steering_rate: float = math.radians(60.0)
    steering_time_constant: float = 0.1
    steering_dead_time: float = 0.04
    side_slip: float = 0.0

    def __post_init__(self) -> None:
        check_si("vehicle.wheelbase", self.wheelbase, 0.2, 20.0)
        check_si("vehicle.max_steering_deg", self.max_steering_angle, 1e-3, math.radians(80.0))
        check_si("vehicle.max_steering_rate_deg_s", self.max_steering_rate, 1e-3, 100.0)
        check_si("vehicle.steering_time_constant", self.steering_time_constant, 0.0, 5.0)
        check_si("vehicle.steering_dead_time", self.steering_dead_time, 0.0, 2.0)
        check_si("vehicle.side_slip_deg", self.side_slip, -math.radians(30.0), math.radians(30.0))


@dataclass(frozen=True, slots=True)
class SensorModel:
    """Sensor rates and noise; all noise is Gaussian, zero mean, with these standard deviations."""

    gnss_rate: float = 10.0
    position_noise: float = 0.015
    heading_noise: float = math.radians(0.1)
    encoder_noise: float = math.radians(0.05)
    speed_noise: float = 0.005
    antenna: LeverArm = field(default_factory=lambda: LeverArm(0.6, 0.0, 1.5))
    seed: int = 1

    def __post_init__(self) -> None:
        check_si("sensors.gnss_rate", self.gnss_rate, 0.5, 100.0)
        check_si("sensors.position_noise", self.position_noise, 0.0, 10.0)
        check_si("sensors.heading_noise_deg", self.heading_noise, 0.0, math.radians(45.0))
        check_si("sensors.encoder_noise_deg", self.encoder_noise, 0.0, math.radians(10.0))
        check_si("sensors.speed_noise", self.speed_noise, 0.0, 5.0)


def check_si(key: str, value: float, low: float, high: float) -> None:
    """A simulator setting, in SI units, within ``[low, high]``."""
    require_within(key, value, low, high, unit="SI")


@dataclass(frozen=True, slots=True)
class GnssSample:
    """One simulated receiver epoch: antenna ENU position and yaw (rad)."""

    east: float
    north: float
    yaw: float


@dataclass(slots=True)
class VehicleState:
    """True state of the plant."""

    pose: Pose2D
    steering_angle: float = 0.0
    speed: float = 0.0
    time: float = 0.0


@dataclass(slots=True)
class SimulatedVehicle:
    """The plant and its sensors; advance it with :meth:`step`, read it with the sensor methods."""

    model: VehicleModel
    sensors: SensorModel
    state: VehicleState
    physics_step: float = 0.005
    _requests: deque[tuple[float, float]] = field(default_factory=deque)
    _active_request: float = 0.0
    _rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.sensors.seed)
        self._active_request = self.state.steering_angle

    def command(self, steering_request: float, at: float) -> None:
        """Hand a steering request to the actuator; it takes effect after the dead time."""
        self._requests.append((at + self.model.steering_dead_time, steering_request))

    def step(self, duration: float, speed: float) -> None:
        """Advance the plant by ``duration`` seconds at the commanded forward ``speed``."""
        remaining = duration
        state = self.state
        state.speed = speed
        while remaining > 1e-12:
            h = min(self.physics_step, remaining)
            self._actuate(h)
            self._integrate(h, speed)
            state.time += h
            remaining -= h

    def _actuate(self, h: float) -> None:
        """The steering actuator over ``h`` s: dead time (the request queue), saturation,
        first-order lag and rate limit."""
        model = self.model
        state = self.state
        while self._requests and self._requests[0][0] <= state.time + 1e-12:
            self._active_request = self._requests.popleft()[1]
        target = max(-model.max_steering_angle, min(model.max_steering_angle, self._active_request))
        if model.steering_time_constant > 0.0:
            rate = (target - state.steering_angle) / model.steering_time_constant
        else:
            rate = (target - state.steering_angle) / h
        rate = max(-model.max_steering_rate, min(model.max_steering_rate, rate))
        state.steering_angle += rate * h

    def _integrate(self, h: float, speed: float) -> None:
        """The kinematic bicycle over ``h`` s, with the model's constant side slip."""
        state = self.state
        slip = self.model.side_slip
        moved = propagate(
            Pose2D(state.pose.x, state.pose.y, state.pose.yaw + slip),
            speed,
            state.steering_angle,
            self.model.wheelbase,
            h,
        )
        state.pose = Pose2D(moved.x, moved.y, wrap_angle(moved.yaw - slip))

    def measure_gnss(self) -> GnssSample:
        east, north = antenna_from_rear_axle(self.state.pose, self.sensors.antenna)
        noise = self.sensors.position_noise
        return GnssSample(
            east=east + float(self._rng.normal(0.0, noise)) if noise else east,
            north=north + float(self._rng.normal(0.0, noise)) if noise else north,
            yaw=wrap_angle(
                self.state.pose.yaw + float(self._rng.normal(0.0, self.sensors.heading_noise))
            ),
        )

    def measure_steering(self) -> float:
        return self.state.steering_angle + float(self._rng.normal(0.0, self.sensors.encoder_noise))

    def measure_speed(self) -> float:
        return self.state.speed + float(self._rng.normal(0.0, self.sensors.speed_noise))
