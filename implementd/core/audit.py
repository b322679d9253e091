"""Audit one logged law evaluation: call the law again on its logged inputs, compare.

Theory of operation
-------------------
A telemetry row's law columns (:mod:`implementd.formats.audit`, docs/telemetry.md) hold what
one law evaluation saw -- the settings in force, the deviation (y, theta~, c, c', an exact y_T),
the measurement (v, delta_meas), the sliding angles it compensated and, for the predictive law,
the curvature preview with the previous request -- and what it returned. The laws are pure
functions of exactly these (:func:`implementd.core.controller.evaluate_law`, the function the
controller itself calls), and the floats are logged so that they read back to the same
doubles, so the recomputed command must equal the logged one bit for bit: any difference means
the file was changed, or the running code is not the code that wrote it.

What is compared, per row (:func:`audit_record`):

- the command: ``law_angle`` and ``law_unsaturated`` (rad); their largest absolute difference
  is the row's discrepancy;
- the refusal reason, the saturation flag, the y_T the law used (and whether it came from
  eq. RelationEcart, ``formula``, or from T's projection, ``exact``) and y_d: a mismatch of
  any of these, or a command logged where the law refuses (or the reverse), is an infinite
  discrepancy (it names the field).

The supervisor's columns (``mode``, ``fault``, ``command_kind``, whether ``delta_cmd`` is
filled; :func:`supervisor_mismatch`) are checked on every row against what
:meth:`~implementd.core.supervisor.Supervisor.step` guarantees of one decision, whatever the
inputs were (its module doc, "Modes" and "Command contract"): ENGAGED is the only mode that
commands (LAW or HOLD) and it commands on every tick (a fault in ENGAGED goes to FAULT in the
same step), ENGAGED and READY have no fault, STANDBY has one (without a fault it is READY in
the same step); a DISABLED tick sends nothing enabled, a HOLD tick its latched angle. FAULT
may show no fault (its minimum hold). Which fault is the first root, and when a mode changes,
depend on inputs the file does not hold: not checked. A contradiction is an infinite
discrepancy naming the columns.

Laws: classical, desired-deviation, line-shift, backstepping (plain or in their sliding form,
:mod:`implementd.core.sliding_laws`) and predictive (from the logged preview) are recomputed.
``mpc`` is not: its OSQP solve is warm-started from the previous tick's solution and stops
after a bounded number of iterations, so its command depends on solver state that is not a
law input (:mod:`implementd.core.mpc`); for mpc rows only the saturation is checked
(law_angle = clip(law_unsaturated, +-max_angle)).

Sans-IO: pure functions of the record.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import NamedTuple

from implementd.core.controller import ControlSettings, evaluate_law
from implementd.core.laws import CannotCommand, Deviation, LawName, Measurement
from implementd.core.predictive import CurvaturePreview
from implementd.core.sliding_laws import SlidingAngles
from implementd.core.supervisor import CommandKind, Fault, Mode

__all__ = [
    "DELTA_CMD_RESOLUTION",
    "NOT_RECOMPUTABLE",
    "AuditTally",
    "AuditVerdict",
    "LawRecord",
    "SidecarTimeline",
    "SupervisorColumns",
    "Worst",
    "audit_record",
    "row_settings",
    "sidecar_mismatch",
    "supervisor_mismatch",
    "tool_source",
]

NOT_RECOMPUTABLE: Mapping[LawName, str] = MappingProxyType(
    {
        LawName.MPC: (
            "its OSQP solve is warm-started from the previous tick's solution (solver state, "
            "not a law input), so only its saturation is checked"
        ),
    }
)


@dataclass(frozen=True, slots=True)
class LawRecord:
    """One logged law evaluation: its inputs and its outputs as the row gives them."""

    settings: ControlSettings
    deviation: Deviation
    measurement: Measurement
    sliding: SlidingAngles | None
    preview: CurvaturePreview | None
    # outputs
    tool_lateral: float | None
    tool_source: str  # "formula", "exact" or "" (the law used no y_T)
    desired_lateral: float | None
    unsaturated: float | None
    angle: float | None
    saturated: bool
    refusal: CannotCommand | None
    command_kind: str = ""


@dataclass(frozen=True, slots=True)
class AuditVerdict:
    """The comparison of one row: ``discrepancy`` in rad (inf for a mismatch ``detail`` names)."""

    discrepancy: float
    detail: str
    recomputed: bool  # False: the law is not recomputable (NOT_RECOMPUTABLE)
    angle: float | None = None  # the recomputed command


def _same(a: float | None, b: float | None) -> bool:
    if a is None or b is None:
        return a is b
    return a == b or (math.isnan(a) and math.isnan(b))


def _difference(a: float | None, b: float | None) -> float:
    if a is None and b is None:
        return 0.0
    if a is None or b is None:
        return math.inf
    difference = abs(a - b)
    return math.inf if math.isnan(difference) else difference


def _saturation_only(record: LawRecord) -> AuditVerdict:
    unsat, angle = record.unsaturated, record.angle
    if unsat is None or angle is None:
        if (unsat is None) != (angle is None) or (angle is None) == (record.refusal is None):
            return AuditVerdict(math.inf, "command and refusal disagree", False)
        return AuditVerdict(0.0, "", False)
    limit = record.settings.limits.max_angle
    clipped = min(max(unsat, -limit), limit)
    if record.saturated != (clipped != unsat):
        return AuditVerdict(math.inf, "law_saturated disagrees with the command", False)
    return AuditVerdict(_difference(clipped, angle), "law_angle vs clip(law_unsaturated)", False)


def audit_record(record: LawRecord) -> AuditVerdict:
    """Recompute ``record``'s command with the law itself and compare (module docstring)."""
    settings = record.settings
    if settings.law in NOT_RECOMPUTABLE:
        return _saturation_only(record)
    command = evaluate_law(
        settings,
        settings.geometry,
        record.deviation,
        record.measurement,
        record.preview,
        record.sliding,
    )
    diag = command.diagnostics
    recomputed_source = tool_source(record.deviation, diag.tool_lateral)
    checks: tuple[tuple[str, bool, str], ...] = (
        (
            "law_refusal",
            command.cannot_command == record.refusal,
            f"logged {_text(record.refusal)}, recomputed {_text(command.cannot_command)}",
        ),
        (
            "law_saturated",
            command.saturated == record.saturated,
            f"logged {record.saturated}, recomputed {command.saturated}",
        ),
        (
            "law_y_t",
            _same(diag.tool_lateral, record.tool_lateral),
            f"logged {record.tool_lateral!r}, recomputed {diag.tool_lateral!r}",
        ),
        (
            "law_y_t_source",
            recomputed_source == record.tool_source,
            f"logged {record.tool_source or '(none)'}, recomputed {recomputed_source or '(none)'}",
        ),
        (
            "law_y_d",
            _same(diag.desired_lateral, record.desired_lateral),
            f"logged {record.desired_lateral!r}, recomputed {diag.desired_lateral!r}",
        ),
    )
    for name, ok, detail in checks:
        if not ok:
            return AuditVerdict(math.inf, f"{name}: {detail}", True, command.angle)
    angle_diff = _difference(command.angle, record.angle)
    unsat_diff = _difference(command.unsaturated, record.unsaturated)
    if unsat_diff > angle_diff:
        detail = (
            f"law_unsaturated logged {record.unsaturated!r}, recomputed {command.unsaturated!r}"
        )
        return AuditVerdict(unsat_diff, detail, True, command.angle)
    detail = f"law_angle logged {record.angle!r}, recomputed {command.angle!r}"
    return AuditVerdict(angle_diff, detail, True, command.angle)


def tool_source(deviation: Deviation, used: float | None) -> str:
    """Where the y_T a law ``used`` came from: "exact" (T projected and given to the law),
    "formula" (eq. RelationEcart from y, theta~, c), "" (the law used none)."""
    if used is None:
        return ""
    return "formula" if deviation.tool_lateral is None else "exact"


class Worst(NamedTuple):
    """The largest discrepancy so far: where (file line, row t) and what."""

    discrepancy: float
    line: int
    t: float
    detail: str


# The sidecar's settings keys (formats.audit.settings_fields) that a row's columns also hold.
ROW_SETTINGS: tuple[str, ...] = (
    "law",
    "tool_error",
    "slip_compensation",
    "wheelbase",
    "ts",
    "ty",
    "k_y",
    "k_theta",
    "kp",
    "kd",
    "max_angle",
    "min_speed",
    "min_alpha",
    "min_turn_factor",
)


def row_settings(settings: ControlSettings) -> dict[str, object]:
    """The settings a row's columns hold, keyed as the sidecar records them."""
    gains, limits, implement = settings.gains, settings.limits, settings.implement
    return {
        "law": settings.law.value,
        "tool_error": settings.tool_error.value,
        "slip_compensation": settings.slip_compensation,
        "wheelbase": settings.wheelbase,
        "ts": implement.ts,
        "ty": implement.ty,
        **gains.flat(),
        "max_angle": limits.max_angle,
        "min_speed": limits.min_speed,
        "min_alpha": limits.min_alpha,
        "min_turn_factor": limits.min_turn_factor,
    }


def sidecar_mismatch(settings: ControlSettings, recorded: Mapping[str, object]) -> str:
    """ "" when the row's settings are those the sidecar records, else the first difference."""
    row = row_settings(settings)
    for key in ROW_SETTINGS:
        if key in recorded and recorded[key] != row[key]:
            return f"the row's {key} {row[key]!r} is not the sidecar's {recorded[key]!r}"
    return ""


class SidecarTimeline:
    """The settings in force at each t, from a sidecar's ``settings`` and ``changes``."""

    def __init__(self, start: Mapping[str, object], changes: Sequence[Mapping[str, object]]):
        self._current = dict(start)
        self._pending = list(changes)
        self._next = 0

    def at(self, t: float) -> Mapping[str, object]:
        """The settings at ``t`` (times non-decreasing across calls, as rows are)."""
        pending = self._pending
        while self._next < len(pending):
            change = pending[self._next]
            at = change.get("t")
            if not isinstance(at, int | float) or at > t + 1e-9:
                break
            self._current.update(change)
            self._next += 1
        return self._current


def _text(reason: CannotCommand | None) -> str:
    return "(none)" if reason is None else reason.value


class SupervisorColumns(NamedTuple):
    """One row's supervisor columns: ``mode``, ``fault`` and ``command_kind`` as written, and
    whether ``delta_cmd`` (the angle sent enabled) is filled."""

    mode: str
    fault: str
    command_kind: str
    sent: bool


_MODES = frozenset(mode.value for mode in Mode)
_FAULTS = frozenset(fault.value for fault in Fault)
_KINDS = frozenset(kind.value for kind in CommandKind)


def supervisor_mismatch(row: SupervisorColumns) -> str:
    """ "" when the row's supervisor columns are a decision the supervisor can make (module
    doc), else the first contradiction."""
    mode, fault, kind = row.mode, row.fault, row.command_kind
    if mode not in _MODES:
        return f"mode {mode!r} is not a supervisor mode"
    if fault and fault not in _FAULTS:
        return f"fault {fault!r} is not a supervisor fault"
    if kind not in _KINDS:
        return f"command_kind {kind!r} is not law, hold or disabled"
    engaged = mode == Mode.ENGAGED.value
    if engaged != (kind != CommandKind.DISABLED.value):
        return (
            f"command_kind {kind} in mode {mode}: engaged always commands (law or hold), "
            "no other mode does"
        )
    if fault and mode in (Mode.ENGAGED.value, Mode.READY.value):
        return f"fault {fault} in mode {mode}, which has none"
    if not fault and mode == Mode.STANDBY.value:
        return "mode standby without a fault (it would be ready)"
    if kind == CommandKind.DISABLED.value and row.sent:
        return "delta_cmd filled on a disabled tick"
    if kind == CommandKind.HOLD.value and not row.sent:
        return "delta_cmd empty on a hold tick (the held angle is sent)"
    return ""


# Half a unit of the delta_cmd column's last digit (6 decimals), plus rounding slack: how far
# the command sent may differ from the law's in the file without having been changed.
DELTA_CMD_RESOLUTION = 0.5e-6 + 1e-12


@dataclass(slots=True)
class AuditTally:
    """Counts and the largest discrepancy over the rows of one file (fed row by row)."""

    tolerance: float
    rows: int = 0
    without_law: int = 0
    recomputed: dict[str, int] = field(default_factory=dict)  # rows per law
    not_recomputed: dict[str, int] = field(default_factory=dict)
    sent_checked: int = 0  # rows whose delta_cmd was compared with law_angle
    supervisor_checked: int = 0  # rows whose supervisor columns were checked
    over_tolerance: int = 0
    worst: Worst = field(default_factory=lambda: Worst(0.0, 0, math.nan, ""))

    def add(
        self,
        record: LawRecord | None,
        sent: float | None,
        line: int,
        t: float,
        recorded: Mapping[str, object] | None = None,
        supervisor: SupervisorColumns | None = None,
    ) -> AuditVerdict | None:
        """One row: its law evaluation (None: none), the command it sent (``delta_cmd``), the
        settings the sidecar says were in force at ``t`` (None: no record) and its supervisor
        columns (None: a file without them)."""
        self.rows += 1
        contradiction = ""
        if supervisor is not None:
            self.supervisor_checked += 1
            contradiction = supervisor_mismatch(supervisor)
        if record is None:
            self.without_law += 1
            self._note(math.inf if contradiction else 0.0, contradiction, line, t)
            return None
        verdict = audit_record(record)
        if recorded is not None and verdict.discrepancy == 0.0:
            mismatch = sidecar_mismatch(record.settings, recorded)
            if mismatch:
                verdict = replace(verdict, discrepancy=math.inf, detail=mismatch)
        law = record.settings.law.value
        counts = self.recomputed if verdict.recomputed else self.not_recomputed
        counts[law] = counts.get(law, 0) + 1
        discrepancy, detail = verdict.discrepancy, verdict.detail
        if record.command_kind == "law" and sent is not None and record.angle is not None:
            # What was sent while the law commanded must be the law's angle.
            self.sent_checked += 1
            excess = max(0.0, abs(sent - record.angle) - DELTA_CMD_RESOLUTION)
            if excess > discrepancy:
                discrepancy = excess
                detail = f"delta_cmd {sent!r} is not law_angle {record.angle!r}"
        if contradiction and discrepancy != math.inf:
            discrepancy, detail = math.inf, contradiction
        self._note(discrepancy, detail, line, t)
        return verdict

    def _note(self, discrepancy: float, detail: str, line: int, t: float) -> None:
        if math.isnan(discrepancy):
            discrepancy = math.inf
        if not discrepancy <= self.tolerance:
            self.over_tolerance += 1
        if discrepancy > self.worst.discrepancy:
            self.worst = Worst(discrepancy, line, t, detail)
