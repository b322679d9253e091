"""A dynamic single-track vehicle with sliding: tyre forces, side slope, implement forces.

Theory of operation
-------------------
Frames and signs follow conventions.md: ENU world frame, yaw psi CCW from east; vehicle frame at
O (rear-axle midpoint), x forward, y left; delta > 0 steers left. The centre of gravity G sits on
the x axis, ``a`` behind the front axle and ``b`` ahead of the rear axle (a + b = L). States:
the pose of O (x, y, psi), the lateral velocity v_y of G and the yaw rate r, both in the vehicle
frame. The longitudinal speed v_x is imposed (an ideal speed controller; the offline loop ramps
it under an acceleration limit).

Slip angles and the sliding angles of the extended kinematic model (Lenain et al. 2006):

    alpha_F = delta - atan((v_y + a r) / v_x),  alpha_R = -atan((v_y - b r) / v_x)     (D1)
    beta_R  = atan((v_y - b r) / v_x) = -alpha_R     (direction of O's velocity, body frame)
    beta_F  = atan((v_y + a r) / v_x) - delta = -alpha_F  (front velocity vs. wheel plane)

Tyre forces, linear-saturating (a linear cornering stiffness C up to the friction limit):

    F_yF = sat(C_F alpha_F, mu F_zF),  F_yR = sat(C_R alpha_R, mu F_zR),
    F_zF = m g cos(sigma) b / L,       F_zR = m g cos(sigma) a / L                       (D2)

Side slope: the ground rises by sigma (rad) in the horizontal direction psi_up (for a field,
90 deg left of the path: "slope_deg > 0 = ground rising to the left"). Gravity's component in
the ground plane, downhill, has the body-frame lateral part

    F_gy = -m g sin(sigma) sin(psi_up - psi)                                              (D3)

and the body rolls by phi = asin(sin(sigma) sin(psi_up - psi)) (> 0: left side up). The GNSS
antenna at (ax, ay, az) therefore sits at ay cos(phi) - az sin(phi) across the body, in plan
view: az sin(phi) downhill of where a flat-ground lever arm puts it (the "h sin(roll)" shift).

Implement forces at T = (Ts, Ty): a side force F_s (+ left) = side_force - side_drag * v_Ty
(v_Ty = v_y + r (Ts + b), T's lateral velocity) and a draft D (N, pulling backwards). About G:

    m (v_y' + v_x r) = F_yF cos(delta) + F_yR + F_gy + F_s                                 (D4)
    I_z r'           = a F_yF cos(delta) - b F_yR + (Ts + b) F_s + Ty D                    (D5)

O moves with (v_x, v_y - b r) in the vehicle frame; psi' = r.

Steady state (linear tyres, small angles, no slope): r = v_x / R and

    delta = L / R + K_us a_y,  K_us = (m / L) (b / C_F - a / C_R)   (understeer gradient) (D6)
    beta_R = -m a a_y / (L C_R)                                                          (D7)

with a_y = v_x^2 / R. On a slope sigma driving along the contour (psi_up - psi = 90 deg) with r = 0:
F_yF = m g sin(sigma) b / L, F_yR = m g sin(sigma) a / L, so

    beta_R = -atan(m g sin(sigma) a / (L C_R)),  delta = F_yF / C_F - F_yR / C_R.          (D8)

Integration: linearly implicit (Rosenbrock-)Euler on (v_y, r) per physics step h: the 2x2
Jacobian J of (D4, D5) through the unsaturated tyres, (I - h J) dx = h f(x). The lateral modes
are stiff at field speeds (time constant m v_x / (C_F + C_R), about 15 ms at 0.75 m/s), which
explicit Euler at h = 5 ms would barely keep stable; the implicit step is stable for any h and
exact in the steady state. Below ``min_dynamic_speed`` the slip angles are meaningless and the
vehicle moves kinematically (v_y = b r, r = v_x tan(delta) / L). The actuator (dead time, lag,
rate limit, saturation) is the kinematic simulator's.

Default parameters: a robot of the paper's class (600-900 kg, 1.2 m wheelbase). Mass 750 kg, the
middle of that range; G halfway along the wheelbase (a = b = 0.6 m), assumed (no published
weight distribution); yaw inertia I_z = m a b = 270 kg m^2, the single-track convention of a
dynamic index k^2 / (a b) = 1 (Milliken & Milliken, Race Car Vehicle Dynamics). The grip tables
(:data:`BUILTIN_GRIPS`, below) give friction and cornering stiffness per axle, with their
sources and assumptions. Units SI throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Final

from implementd.core.angles import wrap_angle
from implementd.core.estimation import Pose2D, antenna_from_rear_axle
from implementd.errors import ConfigError
from implementd.sim.vehicle import GnssSample, SimulatedVehicle, check_si

GRAVITY: Final = 9.81


@dataclass(frozen=True, slots=True)
class Grip:
    """Tyre-ground contact: friction coefficient and cornering stiffness per axle (N/rad)."""

    name: str
    friction: float
    front_stiffness: float
    rear_stiffness: float

    def __post_init__(self) -> None:
        check_si(f"grip.{self.name}.friction", self.friction, 0.02, 2.0)
        check_si(f"grip.{self.name}.front_stiffness", self.front_stiffness, 100.0, 1e6)
        check_si(f"grip.{self.name}.rear_stiffness", self.rear_stiffness, 100.0, 1e6)


# Built-in grips for the default 750 kg robot (F_z = 3679 N per axle on flat ground).
# friction: the sliding-friction averages of Noon (1994, Engineering Analysis of Vehicular
#   Accidents, table of tyre-surface coefficients): loose moist dirt 0.60-0.65, gravel and dirt
#   0.35, wet grassy field 0.20 -- car tyres; a lugged field tyre grips grass somewhat better, so
#   grass 0.45 and wet grass 0.25 are our assumptions between those figures; mud 0.20.
# stiffness: C = k F_z with a normalised cornering stiffness k (1/rad). Car tyres on asphalt
#   have k of 15-25 /rad; soft, lugged tyres on soil far less. We assume k = 6 (rear) on dry
#   firm soil falling to 1.5 in mud, so that the force saturates at slip angles mu / k of
#   6-8 deg, the order observed for off-road tyres; the front tyres (narrower) at 0.85 of the
#   rear, which makes the robot understeer slightly (eq. D6). These are assumptions, not
#   measurements: a scenario can give its own [grip.NAME] table.
BUILTIN_GRIPS: Final = MappingProxyType(
    {
        "dry": Grip("dry", friction=0.60, front_stiffness=18_800.0, rear_stiffness=22_100.0),
        "grass": Grip("grass", friction=0.45, front_stiffness=12_500.0, rear_stiffness=14_700.0),
        "wet-grass": Grip(
            "wet-grass", friction=0.25, front_stiffness=7_800.0, rear_stiffness=9_200.0
        ),
        "mud": Grip("mud", friction=0.20, front_stiffness=4_700.0, rear_stiffness=5_500.0),
    }
)


@dataclass(frozen=True, slots=True)
class DynamicParameters:
    """Mass properties and implement forces of the dynamic model (SI)."""

    mass: float = 750.0
    cg_to_rear: float = 0.6  # b: G ahead of the rear axle (m)
    yaw_inertia: float = 270.0  # I_z (kg m^2)
    implement_side_force: float = 0.0  # constant lateral force at T (N, + left)
    implement_side_drag: float = 0.0  # lateral damping at T (N per m/s of T's lateral speed)
    implement_draft: float = 0.0  # backward pull at T (N)
    min_dynamic_speed: float = 0.1  # below this v_x (m/s) the vehicle moves kinematically

    def __post_init__(self) -> None:
        check_si("vehicle.mass", self.mass, 10.0, 1e5)
        check_si("vehicle.cg_to_rear", self.cg_to_rear, 0.0, 20.0)
        check_si("vehicle.yaw_inertia", self.yaw_inertia, 1.0, 1e7)
        check_si("vehicle.implement_side_force", self.implement_side_force, -1e5, 1e5)
        check_si("vehicle.implement_side_drag", self.implement_side_drag, 0.0, 1e6)
        check_si("vehicle.implement_draft", self.implement_draft, -1e5, 1e5)
        check_si("vehicle.min_dynamic_speed", self.min_dynamic_speed, 0.01, 2.0)


@dataclass(frozen=True, slots=True)
class Ground:
    """The ground under the vehicle: grip, side slope (rad) and the uphill direction (yaw)."""

    grip: Grip
    slope: float = 0.0
    uphill_yaw: float = 0.0


@dataclass(frozen=True, slots=True)
class TyreForces:
    """Lateral tyre forces (N, + left, tyre frame) and whether each axle is at its limit."""

    front: float
    rear: float
    front_saturated: bool
    rear_saturated: bool


def _tyre(stiffness: float, slip: float, limit: float) -> tuple[float, bool]:
    force = stiffness * slip
    if force > limit:
        return limit, True
    if force < -limit:
        return -limit, True
    return force, False


@dataclass(slots=True)
class DynamicVehicle(SimulatedVehicle):
    """:class:`SimulatedVehicle` with the dynamic single-track plant instead of the kinematic one.

    ``implement`` (Ts, Ty) is where the implement forces act; ``ground`` is set by the caller
    (:meth:`set_ground`) whenever the vehicle moves onto another stretch of field.
    """

    params: DynamicParameters = field(default_factory=DynamicParameters)
    ground: Ground = field(default_factory=lambda: Ground(BUILTIN_GRIPS["dry"]))
    implement_ts: float = 0.0
    implement_ty: float = 0.0
    tilt_compensated: bool = False  # the receiver outputs a levelled antenna position
    lateral_velocity: float = 0.0  # v_y of G (m/s, vehicle frame)
    yaw_rate: float = 0.0  # r (rad/s)

    def __post_init__(self) -> None:
        SimulatedVehicle.__post_init__(self)
        if self.params.cg_to_rear > self.model.wheelbase:
            raise ConfigError("vehicle.cg_to_rear", "must not exceed the wheelbase")

    def set_ground(self, ground: Ground) -> None:
        self.ground = ground

    # -- quantities derived from the state -------------------------------------------------

    @property
    def cg_to_front(self) -> float:
        return self.model.wheelbase - self.params.cg_to_rear

    def sliding_angles(self) -> tuple[float, float]:
        """True (beta_R, beta_F) (rad), eq. D1; (0, 0) below the dynamic speed."""
        vx = self.state.speed
        if vx < self.params.min_dynamic_speed:
            return 0.0, 0.0
        b = self.params.cg_to_rear
        beta_r = math.atan((self.lateral_velocity - b * self.yaw_rate) / vx)
        beta_f = (
            math.atan((self.lateral_velocity + self.cg_to_front * self.yaw_rate) / vx)
            - self.state.steering_angle
        )
        return beta_r, beta_f

    def roll(self) -> float:
        """Body roll phi (rad, > 0 left side up) on the current slope."""
        ground = self.ground
        return math.asin(math.sin(ground.slope) * math.sin(ground.uphill_yaw - self.state.pose.yaw))

    def tyre_forces(self) -> TyreForces:
        """Eq. D1-D2 for the current state (zero below the dynamic speed)."""
        vx = self.state.speed
        if vx < self.params.min_dynamic_speed:
            return TyreForces(0.0, 0.0, False, False)
        return self._forces(vx, self.state.steering_angle, self.lateral_velocity, self.yaw_rate)[0]

    def _forces(
        self, vx: float, delta: float, vy: float, r: float
    ) -> tuple[TyreForces, float, float]:
        """Tyre forces and their slopes dF/d(slip) (0 when saturated)."""
        p = self.params
        b = p.cg_to_rear
        a = self.model.wheelbase - b
        ground = self.ground
        grip = ground.grip
        weight = p.mass * GRAVITY * math.cos(ground.slope)
        length = self.model.wheelbase
        zf = (vy + a * r) / vx
        zr = (vy - b * r) / vx
        front, fsat = _tyre(
            grip.front_stiffness, delta - math.atan(zf), grip.friction * weight * b / length
        )
        rear, rsat = _tyre(grip.rear_stiffness, -math.atan(zr), grip.friction * weight * a / length)
        # d(atan z)/dz = 1 / (1 + z^2): the tyre slopes for the Jacobian.
        kf = 0.0 if fsat else grip.front_stiffness / (1.0 + zf * zf)
        kr = 0.0 if rsat else grip.rear_stiffness / (1.0 + zr * zr)
        return TyreForces(front, rear, fsat, rsat), kf, kr

    def lateral_energy(self) -> float:
        """0.5 m v_y^2 + 0.5 I_z r^2 (J): dissipated by the tyres when nothing drives it."""
        p = self.params
        return 0.5 * p.mass * self.lateral_velocity**2 + 0.5 * p.yaw_inertia * self.yaw_rate**2

    # -- plant -----------------------------------------------------------------------------

    # step() and the actuator are SimulatedVehicle's; only the integration differs.

    def _integrate(self, h: float, vx: float) -> None:
        """Eqs. D1-D5 over ``h`` s at longitudinal speed ``vx``."""
        p = self.params
        state = self.state
        b = p.cg_to_rear
        length = self.model.wheelbase
        a = length - b
        delta = state.steering_angle
        if vx < p.min_dynamic_speed:
            self.yaw_rate = vx * math.tan(delta) / length
            self.lateral_velocity = b * self.yaw_rate
        else:
            vy, r = self.lateral_velocity, self.yaw_rate
            forces, kf, kr = self._forces(vx, delta, vy, r)
            ground = self.ground
            lever = self.implement_ts + b  # T ahead of G
            side = p.implement_side_force - p.implement_side_drag * (vy + r * lever)
            gravity = (
                -p.mass
                * GRAVITY
                * math.sin(ground.slope)
                * math.sin(ground.uphill_yaw - state.pose.yaw)
            )
            cos_d = math.cos(delta)
            f1 = (forces.front * cos_d + forces.rear + gravity + side) / p.mass - vx * r
            f2 = (
                a * forces.front * cos_d
                - b * forces.rear
                + lever * side
                + self.implement_ty * p.implement_draft
            ) / p.yaw_inertia
            # Jacobian of (f1, f2) in (v_y, r) through the unsaturated tyres and the drag.
            dff_dvy, dff_dr = -kf / vx, -kf * a / vx
            dfr_dvy, dfr_dr = -kr / vx, kr * b / vx
            dfs_dvy, dfs_dr = -p.implement_side_drag, -p.implement_side_drag * lever
            j11 = (cos_d * dff_dvy + dfr_dvy + dfs_dvy) / p.mass
            j12 = (cos_d * dff_dr + dfr_dr + dfs_dr) / p.mass - vx
            j21 = (a * cos_d * dff_dvy - b * dfr_dvy + lever * dfs_dvy) / p.yaw_inertia
            j22 = (a * cos_d * dff_dr - b * dfr_dr + lever * dfs_dr) / p.yaw_inertia
            m11, m12, m21, m22 = 1.0 - h * j11, -h * j12, -h * j21, 1.0 - h * j22
            det = m11 * m22 - m12 * m21
            dvy = h * (m22 * f1 - m12 * f2) / det
            dr = h * (m11 * f2 - m21 * f1) / det
            self.lateral_velocity = vy + dvy
            self.yaw_rate = r + dr
        r = self.yaw_rate
        lateral_o = self.lateral_velocity - b * r  # O's lateral velocity, vehicle frame
        pose = state.pose
        mid = pose.yaw + 0.5 * r * h
        cos_m, sin_m = math.cos(mid), math.sin(mid)
        state.pose = Pose2D(
            pose.x + h * (vx * cos_m - lateral_o * sin_m),
            pose.y + h * (vx * sin_m + lateral_o * cos_m),
            wrap_angle(pose.yaw + r * h),
        )

    # -- sensors ---------------------------------------------------------------------------

    def antenna_position(self) -> tuple[float, float]:
        """True ENU position of the antenna, with the roll shift on a slope."""
        arm = self.sensors.antenna
        phi = self.roll()
        across = arm.y * math.cos(phi) - arm.z * math.sin(phi)
        pose = self.state.pose
        cos_p, sin_p = math.cos(pose.yaw), math.sin(pose.yaw)
        return pose.x + arm.x * cos_p - across * sin_p, pose.y + arm.x * sin_p + across * cos_p

    def measure_gnss(self) -> GnssSample:
        """The antenna fix: with the roll shift, unless the receiver levels it itself."""
        if self.tilt_compensated:
            east, north = antenna_from_rear_axle(self.state.pose, self.sensors.antenna)
        else:
            east, north = self.antenna_position()
        noise = self.sensors.position_noise
        rng = self._rng
        return GnssSample(
            east=east + float(rng.normal(0.0, noise)) if noise else east,
            north=north + float(rng.normal(0.0, noise)) if noise else north,
            yaw=wrap_angle(
                self.state.pose.yaw + float(rng.normal(0.0, self.sensors.heading_noise))
            ),
        )


def understeer_gradient(params: DynamicParameters, grip: Grip, wheelbase: float) -> float:
    """K_us (rad per m/s^2), eq. D6."""
    b = params.cg_to_rear
    a = wheelbase - b
    return params.mass / wheelbase * (b / grip.front_stiffness - a / grip.rear_stiffness)


def steady_state_cornering(
    params: DynamicParameters, grip: Grip, wheelbase: float, radius: float, speed: float
) -> tuple[float, float]:
    """(delta, beta_R) of steady cornering at ``speed`` on ``radius`` (linear tyres), D6-D7."""
    a_y = speed * speed / radius
    a = wheelbase - params.cg_to_rear
    delta = wheelbase / radius + understeer_gradient(params, grip, wheelbase) * a_y
    beta_r = -params.mass * a * a_y / (wheelbase * grip.rear_stiffness)
    return delta, beta_r


def slope_equilibrium(
    params: DynamicParameters, grip: Grip, wheelbase: float, slope: float
) -> tuple[float, float]:
    """(delta, beta_R) holding a straight line along the contour of ``slope`` (rad), eq. D8."""
    b = params.cg_to_rear
    a = wheelbase - b
    pull = params.mass * GRAVITY * math.sin(slope)
    front = pull * b / wheelbase
    rear = pull * a / wheelbase
    alpha_r = rear / grip.rear_stiffness
    # Front slip alpha_F = delta - atan(v_y / v_x) with v_y / v_x = -tan(alpha_R) (r = 0).
    delta_plus = front / grip.front_stiffness  # = delta + alpha_R exactly only for small angles
    delta = delta_plus - alpha_r
    return delta, -alpha_r
