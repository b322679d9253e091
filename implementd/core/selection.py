"""Which laws the daemon may select, given the implement, the gains, the path and the rate.

Theory of operation
-------------------
Every entry point of a setting (configuration load, ``implementd check-config``, the control
socket's ``law``/``gains``/``geometry``/``path``, a restored state file, presets, the offline
simulator's runs) asks this module, so they cannot disagree.

Stability (:func:`check_law`). The classical family and backstepping are judged by the
closed-loop characteristic with the implement's Ts kept (:mod:`implementd.core.stability`,
eqs. CharClassical and CharBS: backstepping's damping scales by 1 + k_y Ts); unstable or
below the damping margin is refused naming the gain and its limit. ``predictive`` needs its
sampled closed loop stable with Ts kept (:func:`implementd.core.predictive.stability`);
``mpc`` needs its solve time to fit the tick budget. The solve time is the bench figure
(:data:`implementd.core.mpc.MPC_SOLVE_P99_S`, measured by ``scripts/bench_core.py --parts
predictive`` on the project's machine): the daemon refuses with that figure rather than timing
a solver at start-up. ``optimal`` is not a law at all (the offline limit of ``implementd sim``)
and never reaches this module: the configuration and the control socket reject the name.

H5 (:func:`h5_policy`, docs/h5.md). H5 is reach = sqrt(Ts^2 + Ty^2) < 1/|c| (eq. cond_TsTy).
It is a condition of the laws that *use the implement point T*: eq. RelationEcart (y_T from
O's deviations) and eq. DefYD (y_d) exist only inside it. So the laws that need H5 on the whole
path are :data:`H5_LAWS` -- desired-deviation, backstepping, predictive, mpc (each refuses
H5_VIOLATED per tick); classical and line-shift regulate O (y_d = 0 or -Ty) and run on any
path. The path is judged by its tightest radius, 1/max|c| and the s where it occurs; a
violation names that radius, its s, the reach and the laws concerned.

Every reason (:func:`refusals`). A run or a setting can fail both: :func:`refusals` collects
the loop's refusal and H5's, in that order, so that a refusal names every reason that applies
(backstepping with Ts -12 m on an R 8 m path: unstable *and* H5), not the first found.

Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

from implementd.core.geometry import ImplementGeometry, check_h5
from implementd.core.laws import Gains, LawName
from implementd.core.mpc import MPC_SOLVE_P99_S, budget_refusal
from implementd.core.predictive import PredictiveGains, stability
from implementd.core.stability import DEFAULT_MIN_DAMPING, check_settings
from implementd.errors import ConfigError

if TYPE_CHECKING:
    from implementd.core.path import Path

__all__ = [
    "H5_LAWS",
    "H5Policy",
    "Refusal",
    "Tightest",
    "check_law",
    "h5_policy",
    "law_refusal",
    "refusals",
    "tightest",
]

# The laws whose closed-loop characteristic core.stability models (the others: predictive's
# sampled loop, mpc's budget).
_MODELLED: Final = frozenset(
    {LawName.CLASSICAL, LawName.DESIRED_DEVIATION, LawName.LINE_SHIFT, LawName.BACKSTEPPING}
)
# The laws that use the implement point T, hence need H5 on the whole path (module docstring).
H5_LAWS: Final = frozenset(
    {LawName.DESIRED_DEVIATION, LawName.BACKSTEPPING, LawName.PREDICTIVE, LawName.MPC}
)


def law_refusal(
    law: LawName,
    implement: ImplementGeometry,
    rate: float,
    *,
    predictive: PredictiveGains | None = None,
    mpc_solve_p99: float = MPC_SOLVE_P99_S,
) -> str | None:
    """Why ``law`` cannot be selected for a reason other than its gains, or None."""
    if law is LawName.PREDICTIVE:
        result = stability(predictive or PredictiveGains(), implement, rate)
        return None if result.ok else result.message
    if law is LawName.MPC:
        reason = budget_refusal(mpc_solve_p99, rate)
        if reason is not None:
            return f"{reason} (scripts/bench_core.py --parts predictive on this project's machine)"
    return None


def check_law(
    law: LawName,
    gains: Gains,
    implement: ImplementGeometry,
    rate: float,  # Hz: the control tick (predictive's sampled loop, mpc's budget)
    *,
    predictive: PredictiveGains | None = None,
    min_damping: float = DEFAULT_MIN_DAMPING,
    realtime: bool = True,  # False offline: no tick budget in simulated time
) -> None:
    """Refuse ``law`` with these settings: :class:`~implementd.errors.UnstableSettingsError`
    naming ``control.k_y``/``control.kd`` and the limit, or :class:`ConfigError` on
    ``control.law``.

    ``realtime`` False (the offline simulator, in simulated time) leaves out mpc's tick budget,
    a property of the daemon's machine rather than of the loop."""
    if law in _MODELLED:
        check_settings(law, gains, implement, min_damping=min_damping)
    if law is LawName.MPC and not realtime:
        return
    reason = law_refusal(law, implement, rate, predictive=predictive)
    if reason is not None:
        raise ConfigError("control.law", reason)


@dataclass(frozen=True, slots=True)
class Tightest:
    """Where a path turns tightest: its largest |c| (1/m) and the s (m) of that vertex."""

    curvature: float
    s: float

    @property
    def radius(self) -> float:
        return 1.0 / self.curvature if self.curvature > 1e-9 else math.inf


def tightest(path: Path) -> Tightest:
    """The path's tightest turn (one pass over its vertices; call it once per path)."""
    import numpy as np

    magnitude = np.abs(path.curvature)
    index = int(np.argmax(magnitude))
    return Tightest(float(magnitude[index]), float(path.s[index]))


@dataclass(frozen=True, slots=True)
class H5Policy:
    """H5 for one law, implement and path: ``ok`` unless the law needs H5 and it fails."""

    law: LawName
    implement: ImplementGeometry
    tightest: Tightest
    holds: bool  # H5 itself, whatever the law: reach < tightest radius
    needed: bool  # the law uses T (H5_LAWS)

    @property
    def ok(self) -> bool:
        return self.holds or not self.needed

    @property
    def message(self) -> str:
        """One line: the reach, the tightest radius and its s, and which laws it concerns."""
        text = check_h5(self.implement, self.tightest.curvature).message
        if math.isfinite(self.tightest.radius):
            text += f" at s = {self.tightest.s:.2f} m"
        if self.holds:
            return text
        needing = ", ".join(law.value for law in LawName if law in H5_LAWS)
        free = ", ".join(law.value for law in LawName if law not in H5_LAWS)
        return (
            f"{text}: {needing} cannot run on this path ({free} can: they regulate the rear "
            "axle and do not need H5)"
        )


def h5_policy(law: LawName, implement: ImplementGeometry, turn: Tightest) -> H5Policy:
    """The H5 verdict every entry point uses (module docstring; docs/h5.md)."""
    holds = check_h5(implement, turn.curvature).ok
    return H5Policy(law, implement, turn, holds, law in H5_LAWS)


@dataclass(frozen=True, slots=True)
class Refusal:
    """One reason a law cannot run with its settings: the key it concerns and why."""

    key: str  # control.k_y, control.kd, control.law, path
    reason: str

    def describe(self) -> str:
        return f"{self.key}: {self.reason}"


def refusals(
    law: LawName,
    gains: Gains,
    implement: ImplementGeometry,
    rate: float,
    turn: Tightest | None,
    *,
    predictive: PredictiveGains | None = None,
    min_damping: float = DEFAULT_MIN_DAMPING,
    realtime: bool = True,
) -> tuple[Refusal, ...]:
    """Every reason ``law`` is refused (module doc): the closed loop (:func:`check_law`), then
    H5 on the path whose tightest turn is ``turn`` (:func:`h5_policy`; None: no path). Empty
    when it may run."""
    found: list[Refusal] = []
    try:
        check_law(
            law,
            gains,
            implement,
            rate,
            predictive=predictive,
            min_damping=min_damping,
            realtime=realtime,
        )
    except ConfigError as err:
        found.append(Refusal(err.key, err.reason))
    if turn is not None and not (h5 := h5_policy(law, implement, turn)).ok:
        found.append(Refusal("path", f"law {law.value} needs H5: {h5.message}"))
    return tuple(found)
