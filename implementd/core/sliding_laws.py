"""The steering laws in their extended-model (sliding) form: each law compensates beta_R, beta_F.

Theory of operation
-------------------
Frames, signs and units as in :mod:`implementd.core.laws` and conventions.md. With sliding, the
extended kinematic model of Lenain et al. (2004 ICRA "A new nonlinear control for vehicle in
sliding conditions"; 2006 ICRA sideslip observer) replaces eq. DotTheata. v is the speed of O,
beta_R the angle from the body axis to O's velocity, beta_F the angle from the front wheel
plane to the front axle's velocity (:mod:`implementd.core.sliding`), alpha = 1 - c y:

    s-dot      = v cos(theta~ + beta_R) / alpha                                       (E1)
    y-dot      = v sin(theta~ + beta_R)                                               (E2)
    theta~-dot = v (kappa / L - c cos(theta~ + beta_R) / alpha),
    kappa      = cos(beta_R) tan(delta + beta_F) - sin(beta_R)                        (E3)

Derivation. Call theta_v = theta~ + beta_R the angle of O's *velocity* to the path. With beta_R
treated as constant (the laws' usual assumption for slowly varying sliding, Lenain 2004),
theta_v-dot = theta~-dot, and (E1)-(E3) are eq. DotTheata with theta~ -> theta_v and
tan(delta) -> kappa. In distance (' = d/ds):

    y'       = alpha tan(theta_v)                                                     (E4)
    theta_v' = alpha kappa / (L cos(theta_v)) - c                                     (E5)

For the implement, write T in the velocity frame at O (rotated by beta_R from the body):

    Ts_v = Ts cos(beta_R) + Ty sin(beta_R),   Ty_v = -Ts sin(beta_R) + Ty cos(beta_R) (E6)

T's lateral and along-track offsets from O in the path frame are the same in either frame
(Ts sin(theta~) + Ty cos(theta~) = Ts_v sin(theta_v) + Ty_v cos(theta_v), and likewise for the
along-track part), so eq. RelationEcart gives the same y_T, and differentiating it as the paper
does (y_T-dot = y-dot + theta~-dot (Ts cos(theta~) - Ty sin(theta~)), over s-dot of E1):

    y_T' = alpha [tan(theta_v) (1 - gamma_v Ty_v) + gamma_v Ts_v],
    gamma_v = kappa / L - c cos(theta_v) / alpha                                      (E7)

which is the corrected eq. DerivYT with theta~, Ts, Ty, tan(delta) replaced by theta_v, Ts_v,
Ty_v, kappa. Hence every law keeps its proof in the extended model when it is evaluated in O's
velocity frame -- (y, theta_v, c, c', y_T) with the implement (Ts_v, Ty_v) and the measured
steering seen as kappa_meas = cos(beta_R) tan(delta_meas + beta_F) - sin(beta_R) -- and its
output, a virtual tan(delta_v) = kappa, is mapped back to the wheel angle by inverting (E3):

    delta = atan((tan(delta_v) + sin(beta_R)) / cos(beta_R)) - beta_F                 (E8)

This gives, law by law (the plain law's equations with the substitutions above):

- classical: the chained-form law on (y, theta_v): y'' + Kd y' + Kp y = 0 in distance with
  sliding -- Lenain's 2004 sliding-compensated law.
- desired-deviation: y_d = -Ty_v - e_d(Ts_v): the O offset that puts T on the path when O's
  velocity (not its body) is tangent to it; on a slope the body crabs by -beta_R and a rear
  implement swings by Ts sin(beta_R) across the row, which this y_d takes out.
- backstepping: Step01 with (theta_v, gamma_v, Ty_v): y_T' = -k_y y_T + alpha gamma_v Ts_v (E7),
  then ControlLawB on theta_v' (E5), mapped by (E8).
- line-shift: y_d = -Ty (by definition it ignores Ts) regulated with theta_v; the crab angle's
  lever arm Ts sin(beta_R) is therefore *not* compensated: that is what line-shift is.

Assumptions: beta_R, beta_F constant over the convergence (dbeta/ds neglected), the same
singularities as the plain laws (alpha, 1 - gamma_v Ty_v, H5 -- reach is frame-invariant) plus
|beta| < pi/2 (the observer bounds them far below). With beta_R = beta_F = 0 every expression
reduces to the plain law exactly (tested). The plain law does the work; this module only
changes frames, so a refusal keeps the plain law's reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum
from functools import lru_cache

from implementd.core.angles import wrap_angle
from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import (
    CannotCommand,
    ControlGeometry,
    Deviation,
    Gains,
    LawName,
    Measurement,
    SteeringCommand,
    SteeringLimits,
    compute_command,
    finish,
)
from implementd.core.sliding import SlidingEstimate

__all__ = [
    "Compensation",
    "SlidingAngles",
    "compute_command_sliding",
    "select_sliding",
    "steering_from_virtual",
    "velocity_frame",
]


@dataclass(frozen=True, slots=True)
class SlidingAngles:
    """The sliding angles a law compensates (rad): beta_R at O, beta_F at the front axle."""

    rear: float
    front: float


def velocity_frame(
    dev: Deviation, geometry: ControlGeometry, meas: Measurement, sliding: SlidingAngles
) -> tuple[Deviation, ControlGeometry, Measurement]:
    """The law's inputs seen in O's velocity frame (eqs. E4-E7)."""
    beta_r, beta_f = sliding.rear, sliding.front
    cos_r, sin_r = math.cos(beta_r), math.sin(beta_r)
    implement = geometry.implement
    rotated = ImplementGeometry(
        ts=implement.ts * cos_r + implement.ty * sin_r,
        ty=-implement.ts * sin_r + implement.ty * cos_r,
        name=implement.name,
        description=implement.description,
    )
    kappa = cos_r * math.tan(meas.steering_angle + beta_f) - sin_r
    return (
        Deviation(
            dev.lateral,
            wrap_angle(dev.angular + beta_r),
            dev.curvature,
            dev.curvature_rate,
            dev.tool_lateral,
        ),
        ControlGeometry(wheelbase=geometry.wheelbase, implement=rotated),
        Measurement(meas.speed, math.atan(kappa)),
    )


@lru_cache(maxsize=8)
def _unclipped(limits: SteeringLimits) -> SteeringLimits:
    return replace(limits, max_angle=0.5 * math.pi)


def steering_from_virtual(virtual: float, sliding: SlidingAngles) -> float:
    """Eq. E8: the wheel angle whose kappa (E3) equals tan(``virtual``)."""
    beta_r = sliding.rear
    return math.atan((math.tan(virtual) + math.sin(beta_r)) / math.cos(beta_r)) - sliding.front


def compute_command_sliding(
    law: LawName,
    dev: Deviation,
    geometry: ControlGeometry,
    gains: Gains,
    limits: SteeringLimits,
    meas: Measurement,
    sliding: SlidingAngles | None,
) -> SteeringCommand:
    """``law`` in its extended-model form; ``sliding`` None is the plain law."""
    if sliding is None:
        return compute_command(law, dev, geometry, gains, limits, meas)
    if not (
        math.isfinite(sliding.rear)
        and math.isfinite(sliding.front)
        and abs(sliding.rear) < 0.5 * math.pi - 1e-3
        and abs(sliding.front) < 0.5 * math.pi - 1e-3
    ):
        plain = compute_command(law, dev, geometry, gains, limits, meas)
        return replace(
            plain,
            angle=None,
            unsaturated=None,
            saturated=False,
            cannot_command=CannotCommand.NON_FINITE_INPUT,
        )
    if not all(math.isfinite(v) for v in (dev.angular, meas.steering_angle, geometry.implement.ts)):
        return compute_command(law, dev, geometry, gains, limits, meas)
    v_dev, v_geometry, v_meas = velocity_frame(dev, geometry, meas, sliding)
    if law is LawName.LINE_SHIFT:
        v_geometry = geometry  # y_d = -Ty by definition: the body-frame offset, Ts ignored
    # The virtual angle must not be clipped: only the wheel angle is saturated.
    wide = _unclipped(limits)
    virtual = compute_command(law, v_dev, v_geometry, gains, wide, v_meas)
    if virtual.unsaturated is None:
        return virtual
    unsaturated = steering_from_virtual(virtual.unsaturated, sliding)
    return finish(virtual.law, unsaturated, limits, virtual.diagnostics)


class Compensation(StrEnum):
    """Whether a tick used the extended-model form, and if not, why not."""

    OFF = "off"  # not requested: plain laws
    ACTIVE = "active"  # requested, observer converged: extended form
    NO_OBSERVER = "plain-no-observer"  # requested, no estimate: plain form
    NOT_CONVERGED = "plain-not-converged"  # requested, observer still converging: plain form
    FAULT = "plain-observer-fault"  # requested, observer reports a fault: plain form


def select_sliding(
    requested: bool, estimate: SlidingEstimate | None
) -> tuple[SlidingAngles | None, Compensation]:
    """The sliding angles a tick may use: only a converged, fault-free estimate, when asked."""
    if not requested:
        return None, Compensation.OFF
    if estimate is None:
        return None, Compensation.NO_OBSERVER
    if estimate.fault is not None:
        return None, Compensation.FAULT
    if not estimate.usable:
        return None, Compensation.NOT_CONVERGED
    return SlidingAngles(estimate.beta_rear, estimate.beta_front), Compensation.ACTIVE
