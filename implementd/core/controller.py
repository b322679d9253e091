"""The per-tick control computation shared by the offline simulator and the daemon.

Theory of operation
-------------------
One tick turns an estimated pose of O (ENU, yaw CCW from east), the measured speed and the
measured front-wheel angle into a steering command:

1. project O onto the path with a :class:`~implementd.core.path.PathTracker` (local search from the
   previous match): s, y, theta~ = wrap(psi - psi_p(s)), c(s), dc/ds;
2. project the implement point T too (its own tracker, so its continuity along the path is kept
   separately); when ``tool_error = "exact"``, hand its lateral distance to the law as y_T;
   with ``"formula"`` the law uses the paper's local-circle relation (eq. RelationEcart),
   whose error grows on curves (95th percentile 0.17 m from the truth in the closed loop of
   tests/test_io_telemetry_writer.py, against 0.06 m for the projection),
   so the y_T the daemon *reports and supervises* (:attr:`TickResult.tool_lateral`) is T's
   projection whenever it falls on the path;
3. call the selected law (classical, desired-deviation, backstepping or line-shift) with the
   settings in force; with ``slip_compensation`` and a converged sliding-observer estimate,
   in its extended-model form (:mod:`implementd.core.sliding_laws`), otherwise plain, and
   ``TickResult.compensation`` says which and why.

Settings (law, gains, implement geometry, limits) are one frozen :class:`ControlSettings` value:
the daemon replaces it between ticks, so a tick never sees half of a change.

Sans-IO: no clock, no I/O; the caller owns time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Final, NamedTuple

from implementd.core.estimation import Pose2D
from implementd.core.geometry import ImplementGeometry, tool_point
from implementd.core.laws import (
    ControlGeometry,
    Deviation,
    Gains,
    LawName,
    Measurement,
    SteeringCommand,
    SteeringLimits,
    ToolErrorSource,
)
from implementd.core.mpc import MpcGains, MpcLaw
from implementd.core.path import Path, PathMatch, PathTracker
from implementd.core.predictive import (
    CurvaturePreview,
    PredictiveGains,
    Sliding,
    predictive,
    preview_window,
)
from implementd.core.readonly import read_only
from implementd.core.selection import H5Policy, h5_policy, tightest
from implementd.core.sliding import SlidingEstimate
from implementd.core.sliding_laws import (
    Compensation,
    SlidingAngles,
    compute_command_sliding,
    select_sliding,
)
from implementd.core.states import MatchStatus

# Enum members read every tick, bound once: an enum class attribute costs ~0.17 us a read on
# CPython 3.11 (EnumType lookup), a module global ~0.01 us (timeit on this machine).
_ON_PATH: Final = MatchStatus.ON_PATH
_PREDICTIVE: Final = LawName.PREDICTIVE
_PLAIN: Final[tuple[None, Compensation]] = (None, Compensation.OFF)


@dataclass(frozen=True, slots=True)
class ControlSettings:
    """Everything a tick needs besides the measurements; swapped atomically."""

    law: LawName
    gains: Gains
    wheelbase: float
    implement: ImplementGeometry
    limits: SteeringLimits
    tool_error: ToolErrorSource = ToolErrorSource.FORMULA
    predictive: PredictiveGains = field(default_factory=PredictiveGains)
    mpc: MpcGains = field(default_factory=MpcGains)
    slip_compensation: bool = False  # extended-model laws when the sliding observer converged

    @property
    def geometry(self) -> ControlGeometry:
        return ControlGeometry(wheelbase=self.wheelbase, implement=self.implement)

    def with_implement(self, implement: ImplementGeometry) -> ControlSettings:
        return replace(self, implement=implement)


class TickResult(NamedTuple):
    """What one tick computed; ``command`` is None when O could not be placed on the path.

    A named tuple (immutable, typed): built every tick, it must cost next to nothing.
    """

    match: PathMatch | None
    tool_match: PathMatch | None
    deviation: Deviation | None
    command: SteeringCommand | None
    sliding: SlidingAngles | None = None  # the sliding angles the law compensated (None: plain)
    compensation: Compensation = Compensation.OFF
    # What the law was called with besides ``deviation`` (for the telemetry's audit columns).
    measurement: Measurement | None = None
    preview: CurvaturePreview | None = None

    @property
    def tool_lateral(self) -> float | None:
        """y_T, the one definition (supervisor, CTRL_STATUS, status replies, telemetry).

        The projection of the estimated T when it falls on the path; otherwise the law's y_T
        (eq. RelationEcart with ``tool_error = "formula"``); otherwise T's projection beyond an
        end. With ``"exact"`` the law's y_T *is* T's projection, so the two agree.
        """
        tool_match = self.tool_match
        if tool_match is not None and tool_match.status is _ON_PATH:
            return tool_match.lateral
        law = self.law_tool_lateral
        if law is not None:
            return law
        return None if tool_match is None else tool_match.lateral

    @property
    def tool_lateral_source(self) -> str | None:
        """Where :attr:`tool_lateral` comes from: "projection" (T on the path), "law" (its y_T,
        eq. RelationEcart or exact), "beyond an end" (T's projection past an end), None."""
        tool_match = self.tool_match
        if tool_match is not None and tool_match.status is MatchStatus.ON_PATH:
            return "projection"
        if self.law_tool_lateral is not None:
            return "law"
        return None if tool_match is None else "beyond an end"

    @property
    def law_tool_lateral(self) -> float | None:
        """The y_T the law used (exact or eq. RelationEcart); None when it computed none."""
        command = self.command
        return None if command is None else command.diagnostics.tool_lateral


class Controller:
    """Path projection plus law evaluation, one call per control tick."""

    def __init__(self, path: Path, settings: ControlSettings, *, capture_distance: float = 5.0):
        self._path = path
        self._settings = settings
        self._capture_distance = capture_distance
        self._tracker = PathTracker(path, capture_distance=capture_distance)
        self._tool_tracker = PathTracker(
            path, capture_distance=capture_distance + settings.implement.reach
        )
        self._tightest = tightest(path)
        self._h5 = h5_policy(settings.law, settings.implement, self._tightest)
        self._geometry = settings.geometry
        self._plan = _plan(settings)
        self._last_request: float | None = None
        self._mpc: MpcLaw | None = None

    path: Final[Path] = read_only("_path")
    settings: Final[ControlSettings] = read_only("_settings")

    def h5(
        self, implement: ImplementGeometry | None = None, law: LawName | None = None
    ) -> H5Policy:
        """The H5 policy (core.selection) on this path for ``implement`` and ``law`` (default:
        those in force; computed once per change)."""
        if implement is None and law is None:
            return self._h5
        return h5_policy(
            law if law is not None else self._settings.law,
            implement if implement is not None else self._settings.implement,
            self._tightest,
        )

    def h5_ok(self, implement: ImplementGeometry | None = None) -> bool:
        """False when the law in force needs H5 and ``implement`` (default: the one in force)
        violates it on this path."""
        return self.h5(implement).ok

    def apply(self, settings: ControlSettings) -> None:
        """Install new settings; they take effect at the next :meth:`tick`."""
        if settings.implement != self._settings.implement:
            self._tool_tracker = PathTracker(
                self._path, capture_distance=self._capture_distance + settings.implement.reach
            )
        if (settings.implement, settings.law) != (self._h5.implement, self._h5.law):
            self._h5 = h5_policy(settings.law, settings.implement, self._tightest)
        self._settings = settings
        self._geometry = settings.geometry
        self._plan = _plan(settings)

    def reset(self) -> None:
        """Forget the previous matches (after a re-localisation or a path change)."""
        self._tracker.reset()
        self._tool_tracker.reset()
        self._last_request = None

    def preview(self, s: float) -> CurvaturePreview:
        """The path's curvature around O's projection ``s``, as the predictive law needs it.

        Sampled once per tick (only for the laws that use it): ``preview_window`` samples every
        ``predictive.preview_step`` m, behind and ahead of s (clamped at the path's ends).
        """
        settings = self._settings
        gains = settings.predictive
        ahead = settings.mpc.horizon + 1.0 if settings.law is LawName.MPC else 0.0
        start, count = preview_window(gains, settings.implement, ahead)
        step = gains.preview_step
        curvature_at = self._path.curvature_at
        values = tuple(curvature_at(s + start + k * step) for k in range(count))
        return CurvaturePreview(start, step, values, self._last_request)

    def tick(
        self,
        pose: Pose2D,
        speed: float,
        steering_angle: float,
        sliding: SlidingEstimate | None = None,
    ) -> TickResult:
        """One tick; ``sliding`` is the observer's estimate (used only with slip_compensation)."""
        settings = self._settings
        slip_requested, exact_tool_error, uses_preview, mpc = self._plan
        # select_sliding(False, ...) is always (None, OFF): only asked when compensating.
        angles, compensation = select_sliding(True, sliding) if slip_requested else _PLAIN
        x, y, yaw = pose.x, pose.y, pose.yaw
        match = self._tracker.project(x, y, yaw)
        tool_x, tool_y = tool_point(x, y, yaw, settings.implement)
        tool_match = self._tool_tracker.project(tool_x, tool_y, yaw)
        if match is None or match.angular is None:
            return TickResult(match, tool_match, None, None)
        exact_tool = None
        if exact_tool_error:
            if tool_match is None or tool_match.status is not _ON_PATH:
                return TickResult(match, tool_match, None, None)
            exact_tool = tool_match.lateral
        # By position (a named tuple's keywords cost about a microsecond a tick): lateral,
        # angular, curvature, curvature_rate, tool_lateral; speed, steering_angle.
        deviation = Deviation(
            match.lateral, match.angular, match.curvature, match.curvature_rate, exact_tool
        )
        measurement = Measurement(speed, steering_angle)
        preview = self.preview(match.s) if uses_preview else None
        if mpc and preview is not None:
            # The MPC baseline has no sliding model: it runs plain whatever was asked.
            if self._mpc is None or self._mpc.gains != settings.mpc:
                self._mpc = MpcLaw(settings.mpc)
            command = self._mpc.command(
                deviation,
                self._geometry,
                settings.predictive,
                settings.limits,
                measurement,
                preview,
            )
        else:
            command = evaluate_law(
                settings, self._geometry, deviation, measurement, preview, angles
            )
        self._last_request = command.angle
        if mpc:
            return TickResult(
                match, tool_match, deviation, command, measurement=measurement, preview=preview
            )
        return TickResult(
            match, tool_match, deviation, command, angles, compensation, measurement, preview
        )


class _Plan(NamedTuple):
    """What :meth:`Controller.tick` branches on, from the settings (once per change)."""

    slip_requested: bool  # slip_compensation: select the sliding angles each tick
    exact_tool_error: bool  # tool_error = "exact": the law gets T's projection as y_T
    uses_preview: bool  # predictive and mpc sample the path's curvature ahead
    mpc: bool


def _plan(settings: ControlSettings) -> _Plan:
    law = settings.law
    return _Plan(
        settings.slip_compensation,
        settings.tool_error is ToolErrorSource.EXACT,
        law in (LawName.PREDICTIVE, LawName.MPC),
        law is LawName.MPC,
    )


def evaluate_law(
    settings: ControlSettings,
    geometry: ControlGeometry,
    deviation: Deviation,
    measurement: Measurement,
    preview: CurvaturePreview | None,
    sliding: SlidingAngles | None,
) -> SteeringCommand:
    """One stateless law evaluation, as :meth:`Controller.tick` makes it (``mpc`` excepted).

    Pure: the same inputs give the same command bit for bit, which is what ``implementd
    audit`` relies on to recompute every logged command (:mod:`implementd.core.audit`).
    ``geometry`` is ``settings.geometry`` (passed in so a tick does not build it again);
    ``sliding`` the angles the law compensates (None: plain form).
    """
    if settings.law is _PREDICTIVE:
        # The predictive law carries the extended model itself (beta_R, beta_F inputs).
        slip = None if sliding is None else Sliding(beta_r=sliding.rear, beta_f=sliding.front)
        return predictive(
            deviation,
            geometry,
            settings.predictive,
            settings.limits,
            measurement,
            preview,
            sliding=slip,
        )
    return compute_command_sliding(
        settings.law,
        deviation,
        geometry,
        settings.gains,
        settings.limits,
        measurement,
        sliding,
    )


def finite_or_none(value: float | None) -> float | None:
    """Drop non-finite values at the edges (telemetry, status): never print NaN as a number."""
    if value is None or not math.isfinite(value):
        return None
    return value
