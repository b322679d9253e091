"""Judging an offline run as the daemon would: its supervisor in the loop, a band, saturation.

Theory of operation
-------------------
The offline loop (:func:`implementd.sim.offline.simulate`) hands the daemon's supervisor (the
same :class:`~implementd.core.supervisor.Supervisor`, with the daemon's thresholds from the
scenario's ``[supervisor]``, in simulated time) one
:class:`~implementd.core.supervisor.SupervisorInputs` per control tick, built from the same
pieces as :meth:`implementd.core.connection.Connection.tick` builds it: the GNSS receipt times
and fix quality from the estimator, the projection and y_T from the controller's tick
(``TickResult.tool_lateral``: estimated T projected, else the law's), the law's refusal through
:func:`~implementd.core.connection.law_refusal`, H5 from ``Controller.h5_ok``. The simulated
CAN side is ideal (:func:`offline_inputs`): encoder, speed and ECU status fresh every tick, the
bus error-active, no send failing (those faults are the live simulator's and the vcan suite's).

Engaging. Before the run's first tick the vehicle stood at its start with an RTK fix settled
for ``fix_debounce`` (:meth:`RunJudge.prime`: one step at -fix_debounce with a fresh accepted
fix and no path); during ``start.run_in`` the supervisor sees the GNSS only (events there still
reset the debounce). From t0 (the first tick after the run-in) the operator engages at the
first tick the supervisor is READY; once accepted, that tick is decided again at the same
instant (as after a request arriving just before it), so a run engaged at t0 commands from its
first tick as before. Until engaged the command is DISABLED and the sim holds the measured
angle (the ECU in manual); HOLD latches the angle measured on its first tick, as the daemon.

Verdict (:class:`Verdict`): a run FAILs, each failure with its reason, the time t (s) and O's
true abscissa s (m) of its first occurrence, when

- ``disengaged``: the supervisor left ENGAGED (a fault): the daemon stops commanding there, and
  so does the run;
- ``not engaged``: the supervisor was never READY from t0 on (reported at t0 with its faults
  then; the run drives on uncommanded);
- ``band``: engaged, the true |y_T| (exact projection of T) above ``band`` m (default the
  supervisor's ``max_tool_error``);
- ``saturation``: engaged, the command saturated without a break for more than
  ``max_saturation`` s.

The last two do not stop the run (the daemon would carry on). The summary also lists every
mode change, each fault condition seen from t0 (first time) and the time spent in HOLD.

Implement not projectable. The truth is judged where the true T projects onto the path (within
its ends and the capture distance). The summary says on how many of the run's ticks it did not
("implement not projectable on N of M ticks"; "no tick with a projectable implement" when on
none: no |y_T| figures at all), never a NaN. The daemon itself judges y_T from its own
projection of T, else the law's (eq. RelationEcart), else T's projection beyond an end, else
none (its supervisor's tool_deviation, "y_T unknown"): when it stops or never engages on
tool_deviation while its own T does not project, the failure says which of these it rested on
("the implement not projectable onto the path: ..."), as the daemon would have.
"""

from __future__ import annotations

from dataclasses import dataclass

from implementd.core.connection import CanInputs, GnssStamps, supervisor_inputs
from implementd.core.controller import TickResult
from implementd.core.states import BusState
from implementd.core.supervisor import (
    FIX_QUALITY_RANK,
    CommandKind,
    Fault,
    Mode,
    Supervisor,
    SupervisorDecision,
    SupervisorInputs,
    SupervisorThresholds,
    Transition,
)
from implementd.sim.scenario import Judging

__all__ = ["Failure", "RunJudge", "Verdict", "offline_inputs"]

_ORDER = tuple(Fault)


@dataclass(frozen=True, slots=True)
class Failure:
    """Why a run FAILs: ``kind`` (disengaged, not engaged, band, saturation), where and when."""

    kind: str
    reason: str
    t: float
    s: float | None

    def describe(self) -> str:
        where = "" if self.s is None else f", s {self.s:.2f} m"
        return f"{self.kind}: {self.reason} (t {self.t:.2f} s{where})"


@dataclass(frozen=True, slots=True)
class Verdict:
    """The judgement of one run (see the module doc)."""

    failures: tuple[Failure, ...]
    transitions: tuple[Transition, ...]
    faults: tuple[tuple[Fault, float], ...]  # each fault condition seen from t0, first time
    engaged_at: float | None
    hold_time: float  # s in HOLD while engaged
    longest_saturation: float  # s, the longest unbroken saturated stretch while engaged
    band: float
    max_saturation: float
    ticks: int = 0  # the run's ticks after the run-in
    unprojectable: int = 0  # of those, ticks where the true T does not project onto the path

    @property
    def passed(self) -> bool:
        return not self.failures

    def summary(self) -> tuple[str, ...]:
        """The lines ``implementd sim`` prints under a run's row."""
        modes = ", ".join(
            f"{tr.from_mode.value}->{tr.to_mode.value} {tr.at:.2f} s" for tr in self.transitions
        )
        faults = ", ".join(f"{fault.value} {at:.2f} s" for fault, at in self.faults) or "none"
        lines = [
            f"  modes: {modes or 'none'}; faults: {faults}; hold {self.hold_time:.2f} s; "
            f"longest saturation {self.longest_saturation:.2f} s",
        ]
        projection = self.projection()
        if projection is not None:
            lines.append(f"  {projection}")
        lines += [f"  FAIL {failure.describe()}" for failure in self.failures]
        return tuple(lines)

    def projection(self) -> str | None:
        """Where the true |y_T| could not be judged, in words (None: on every tick)."""
        if self.ticks and self.unprojectable == self.ticks:
            return (
                f"no tick with a projectable implement ({self.ticks} ticks): T never on the "
                "path (within its ends and the capture distance), |y_T| unknown"
            )
        if self.unprojectable:
            return (
                f"implement not projectable on {self.unprojectable} of {self.ticks} ticks "
                "(T off the path's ends or beyond the capture distance; |y_T| over the others)"
            )
        return None


@dataclass(frozen=True, slots=True)
class _Settled:
    """An accepted fix and heading received at one instant (the prime step's GNSS)."""

    gnss_at: float
    fix_quality: int
    heading_at: float


def offline_inputs(
    t: float,
    gnss: GnssStamps,
    result: TickResult | None,
    *,
    sliding_fault: str | None = None,
    h5_ok: bool = True,
    heading_uncertain: bool = False,
) -> SupervisorInputs:
    """One tick's inputs in the offline loop, built as the Connection builds them
    (:func:`~implementd.core.connection.supervisor_inputs`), the CAN side ideal at ``t``:
    encoder, speed and ECU status fresh and healthy, the bus error-active, no send failed."""
    ideal = CanInputs(t, True, t, True, t, True, False, False, BusState.ERROR_ACTIVE, None)
    return supervisor_inputs(
        gnss,
        result,
        ideal,
        sliding_fault=sliding_fault,
        h5_ok=h5_ok,
        heading_uncertain=heading_uncertain,
    )


class RunJudge:
    """The supervisor of one offline run and the verdict kept along it (see the module doc)."""

    def __init__(self, thresholds: SupervisorThresholds, judging: Judging, period: float) -> None:
        self.supervisor = Supervisor(thresholds)
        self.band = thresholds.max_tool_lateral if judging.band is None else judging.band
        self.max_saturation = judging.max_saturation
        self._period = period
        self._t0: tuple[float, float, frozenset[Fault], str | None, str] | None = None
        self._engaged_at: float | None = None
        self._failures: dict[str, Failure] = {}
        self._transitions: list[Transition] = []
        self._faults: dict[Fault, float] = {}
        self._hold_ticks = 0
        self._saturated_since: float | None = None
        self._longest = 0.0
        self._hold_angle: float | None = None
        self._ticks = 0
        self._unprojectable = 0

    @property
    def stopped(self) -> Failure | None:
        """The disengagement that ends the run, if it happened."""
        return self._failures.get("disengaged")

    def prime(self, start: float = 0.0) -> None:
        """The fix settled before ``start``: one step at start - fix_debounce, no path yet."""
        thresholds = self.supervisor.thresholds
        at = start - thresholds.fix_debounce
        best = max(thresholds.fix_qualities, key=FIX_QUALITY_RANK.__getitem__)
        self._record(self.supervisor.step(offline_inputs(at, _Settled(at, best, at), None), at))

    def decide(
        self,
        inputs: SupervisorInputs,
        t: float,
        s: float,
        *,
        started: bool,
        tool_source: str | None = "projection",
    ) -> SupervisorDecision:
        """This tick's decision; ``started``: past the run-in, the operator may engage;
        ``tool_source``: where the daemon's y_T comes from (``TickResult.tool_lateral_source``:
        "projection" when its own estimated T projects onto the path)."""
        supervisor = self.supervisor
        decision = self._record(supervisor.step(inputs, t))
        if not started:
            return decision
        if self._t0 is None:
            note = _projection_note(decision.faults, tool_source)
            self._t0 = (t, s, decision.faults, decision.law_reason, note)
        if decision.faults:
            self._note_faults(decision.faults, t)
        ready = self._engaged_at is None and decision.mode is Mode.READY
        if ready and supervisor.request_engage(t).accepted:
            self._engaged_at = t
            decision = self._record(supervisor.step(inputs, t))
        for transition in decision.transitions:
            if transition.from_mode is Mode.ENGAGED and transition.to_mode is not Mode.ENGAGED:
                reason = _fault_reason(transition, inputs, supervisor)
                reason += _projection_note(transition.faults, tool_source)
                self._fail("disengaged", reason, t, s)
        if decision.command is CommandKind.HOLD:
            self._hold_ticks += 1
        return decision

    def angle(self, decision: SupervisorDecision, law: float | None, measured: float) -> float:
        """The angle sent for ``decision``: the law's, the latched HOLD one, else the measured."""
        if decision.command is not CommandKind.HOLD:
            self._hold_angle = None
            if decision.command is CommandKind.LAW and law is not None:
                return law
            return measured
        if self._hold_angle is None:
            self._hold_angle = measured
        return self._hold_angle

    def observe(
        self,
        decision: SupervisorDecision,
        t: float,
        s: float,
        tool_err: float | None,
        saturated: bool,
    ) -> None:
        """The truth of this tick, judged while engaged: the band and the saturation time;
        ``tool_err`` None: the true T does not project onto the path (counted, every tick)."""
        self._ticks += 1
        self._unprojectable += tool_err is None
        if decision.mode is not Mode.ENGAGED:
            self._saturated_since = None
            return
        if tool_err is not None and not abs(tool_err) <= self.band:
            self._fail("band", f"|y_T| {abs(tool_err):.3f} m > band {self.band:.3f} m", t, s)
        if not (saturated and decision.command is CommandKind.LAW):
            self._saturated_since = None
            return
        if self._saturated_since is None:
            self._saturated_since = t
        length = t - self._saturated_since + self._period
        self._longest = max(self._longest, length)
        if length > self.max_saturation:
            self._fail(
                "saturation",
                f"command saturated {length:.2f} s > {self.max_saturation:.2f} s",
                t,
                s,
            )

    def verdict(self) -> Verdict:
        failures = dict(self._failures)
        if self._engaged_at is None and self._t0 is not None:
            t, s, faults, law_reason, note = self._t0
            why = ", ".join(f.value for f in _ORDER if f in faults) or "not ready"
            if Fault.LAW_CANNOT_COMMAND in faults and law_reason:
                why += f" (law: {law_reason})"
            why += note
            failures["not engaged"] = Failure("not engaged", f"the daemon refuses: {why}", t, s)
        ordered = sorted(failures.values(), key=lambda f: f.t)
        return Verdict(
            failures=tuple(ordered),
            transitions=tuple(self._transitions),
            faults=tuple(sorted(self._faults.items(), key=lambda item: item[1])),
            engaged_at=self._engaged_at,
            hold_time=self._hold_ticks * self._period,
            longest_saturation=self._longest,
            band=self.band,
            max_saturation=self.max_saturation,
            ticks=self._ticks,
            unprojectable=self._unprojectable,
        )

    def _record(self, decision: SupervisorDecision) -> SupervisorDecision:
        self._transitions.extend(decision.transitions)
        return decision

    def _note_faults(self, faults: frozenset[Fault], t: float) -> None:
        for fault in faults:
            self._faults.setdefault(fault, t)

    def _fail(self, kind: str, reason: str, t: float, s: float) -> None:
        if kind not in self._failures:
            self._failures[kind] = Failure(kind, reason, t, s)


def _fault_reason(transition: Transition, inputs: SupervisorInputs, supervisor: Supervisor) -> str:
    """The transition's reason, with the value behind a deviation fault."""
    reason = transition.reason
    th = supervisor.thresholds
    faults = transition.faults
    if Fault.TOOL_DEVIATION in faults and inputs.tool_lateral is not None:
        reason += f"; estimated |y_T| {abs(inputs.tool_lateral):.3f} m > {th.max_tool_lateral:g} m"
    if Fault.OFF_PATH in faults and inputs.lateral is not None:
        reason += f"; estimated |y| {abs(inputs.lateral):.3f} m > {th.capture_distance:g} m"
    return reason


_SOURCES = {
    None: "y_T unknown",
    "law": "y_T the law's (eq. RelationEcart)",
    "beyond an end": "y_T from T's projection beyond the path's end",
}


def _projection_note(faults: frozenset[Fault], source: str | None) -> str:
    """What the daemon's tool_deviation rests on when its own T does not project (module doc)."""
    if Fault.TOOL_DEVIATION not in faults or source == "projection":
        return ""
    return f"; the implement not projectable onto the path: {_SOURCES.get(source, source)}"
