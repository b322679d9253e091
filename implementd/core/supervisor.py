"""Safety supervisor: decides, once per control tick, whether the daemon may command the steering.

Theory of operation
-------------------
A sans-IO state machine. The daemon calls :meth:`Supervisor.step` once per control tick
(50 Hz by default, 10-100 Hz) with a :class:`SupervisorInputs` snapshot and ``now``, a float in
seconds of a *monotonic* clock; every ``*_at`` field of the snapshot is a receive time on that
same clock (``None`` = never received). The supervisor never reads a clock, does no I/O and
holds no module-level mutable state; all state lives in the :class:`Supervisor` instance.

Modes (:class:`Mode`)
    STANDBY  not commanding; at least one fault condition is present (listed in ``faults``),
             or no tick has run yet.
    READY    not commanding; every input is healthy, the operator may engage.
    ENGAGED  commanding (LAW, or HOLD at standstill, see below).
    FAULT    not commanding; entered only from ENGAGED when a fault condition appears.

Events (:class:`Event`): each ``step`` produces exactly one of HEALTHY (no fault condition),
UNHEALTHY (at least one) or FAULT_HOLD (in FAULT: conditions clear but the minimum hold time
``fault_hold`` has not elapsed since FAULT was entered). The operator produces ENGAGE
(:meth:`Supervisor.request_engage`) and DISENGAGE (:meth:`Supervisor.request_disengage`).
The next mode is looked up in :data:`TRANSITIONS`, an immutable table::

    STANDBY --HEALTHY--> READY          READY   --UNHEALTHY--> STANDBY
    STANDBY --UNHEALTHY/DISENGAGE--> STANDBY
    READY   --HEALTHY/DISENGAGE--> READY
    READY   --ENGAGE--> ENGAGED         ENGAGED --HEALTHY/ENGAGE--> ENGAGED
    ENGAGED --UNHEALTHY--> FAULT        ENGAGED --DISENGAGE--> READY
    FAULT   --UNHEALTHY/FAULT_HOLD/DISENGAGE--> FAULT
    FAULT   --HEALTHY--> READY          (clear *and* held >= fault_hold; never to ENGAGED)

A (mode, event) pair absent from the table is rejected explicitly: ENGAGE in STANDBY or FAULT
returns a rejected :class:`RequestResult` listing the reasons. So ENGAGED is reachable only
through an accepted ENGAGE from READY, and after any FAULT or DISENGAGE only a new explicit
ENGAGE re-engages. READY followed by a fault condition just drops to STANDBY (nothing was being
commanded, so there is nothing to latch); the reasons stay visible in ``faults``.

Requests are answered at once, against the last snapshot re-evaluated at the request's time
(so an input that went stale since the last tick blocks the engage); the resulting mode change
is reported by the request *and* in the ``transitions`` of the next decision, which is the one
place the daemon should log from. A request never produces a command by itself: the command of
the next ``step`` (at most one control period later) is what the daemon sends.

Command contract (:class:`CommandKind`), what the daemon sends after each ``step``
    DISABLED  a set-point with the enable bit cleared whose angle is the *measured* steering
              angle (so the ECU sees no jump if it ignores the enable bit); in STANDBY, READY,
              FAULT and on any tick with a fault condition.
    LAW       an enabled set-point with the control law's angle: only in ENGAGED with no fault.
    HOLD      an enabled set-point with the steering angle *measured on the first HOLD tick*
              (``SupervisorDecision.hold_since`` is that tick's time; latch the angle then).
              Only in ENGAGED with no fault while the law reports that it cannot command
              solely because the speed is too low (``law_speed_too_low``).

Standstill choice: a robot that stops in the row (obstacle, refill, operator on foot) must not
drop out of auto-steer and need re-engaging, and the law's 1/v terms must not run at v ~ 0. So
"speed too low" is not a fault: ENGAGED stays ENGAGED and the command becomes HOLD, which keeps
the wheels where they are; the law resumes (LAW) as soon as it can command again. Every other
check keeps running during the hold (a stale input still faults). In STANDBY/READY standstill
is fine too: a stopped robot can become READY and be engaged (it starts in HOLD).

Fault conditions (:class:`Fault`; thresholds in :class:`SupervisorThresholds`)
    An input stamped at ``at`` is *fresh* when ``-future_tolerance <= now - at <= max_age``;
    missing (None), NaN-stamped, too old or stamped in the future beyond the tolerance counts as
    stale. A fault condition is evaluated from the tick's own ``now``, so the first ``step``
    whose ``now`` is past a threshold returns DISABLED: from the cause to the first disabled
    frame takes at most threshold + one control period (+ one more if the daemon stamps inputs
    at tick granularity), e.g. last GNSS at t = 0 with 20 ms ticks: t = 0.24 still commands,
    t = 0.26 (> 0.1 + 0.150) is DISABLED/FAULT.

    - clock: ``now`` is not finite or went backwards (the tick is evaluated at the last good
      time and the fault is raised for that tick).
    - gnss_stale: age > gnss_period + gnss_late (0.1 + 0.150 s: 150 ms past the expected epoch).
    - fix_quality: the GGA quality is not in ``fix_qualities`` (default {4}, RTK fixed only).
      Ranking 4 fixed > 5 float > 2 DGPS > 1 GPS; 0, 3, 6 (dead reckoning), 7 (manual),
      8 (simulation) and anything else never count. :func:`fix_qualities_at_least` builds the
      set from a minimum.
    - fix_unsettled: the required quality has not yet held continuously (fresh GNSS, accepted
      quality on every tick) for ``fix_debounce`` (2 s) since it was last lost, or since start.
      A receiver flapping fixed/float along a tree line therefore never becomes READY.
    - position_jump: a GNSS position landed too far from dead reckoning and was not used; the
      pose estimate is gone until the next epoch (``position_jump``, set by the connection).
    - heading_uncertain: with ``[heading] source = "motion"``, a heading from motion that is
      not yet usable (less than ``heading.min_distance`` driven since it was acquired, or its
      sigma above ``heading.max_sigma_deg``; :mod:`implementd.core.motion_heading`).
    - heading_stale (0.3 s), encoder_stale (0.05 s), encoder_invalid, ecu_stale (0.25 s),
      speed_stale (0.2 s; only checked when ``speed_from_can``, otherwise speed comes with GNSS).
    - ecu_override (operator grabbed the wheel), ecu_fault, autosteer_unavailable: the ECU's
      last reported flags (also reported when the ECU status is stale).
    - can_error_passive, can_bus_off, can_state_unknown (None or an unknown string),
      can_send_failed: a send failure at most ``can_send_failure_window`` (0.5 s) ago.
    - no_path. Only when a path is loaded: path_before_start, path_after_end, off_path
      (|y| > capture_distance = 1.0 m, or no projection: status/y None or not finite),
      tool_deviation (|y_T| > max_tool_lateral = 0.5 m, or y_T unknown), h5_violated
      (H5, sqrt(Ts^2 + Ty^2) < 1/|c|, eq. cond_TsTy, fails for the loaded path and the law in
      force needs it: ``h5_ok``, :func:`implementd.core.selection.h5_policy`).
    - law_cannot_command: the law reports a reason (kept in ``law_reason``), except the
      low-speed refusal, which the daemon signals with ``law_speed_too_low`` (see above).

Root causes and symptoms (:data:`SYMPTOMS`)
    Some conditions follow from others by construction: without a pose (no epoch after a
    position jump, no measured angle once the encoder is stale) there is no projection, so
    off_path and tool_deviation appear with the cause. :data:`SYMPTOMS` maps every fault to the
    faults it brings about directly (an immutable table; every fault has a row, tested);
    :func:`root_faults` keeps the faults of a set that no other fault of the set brings about
    (through the table's transitive closure, :data:`IMPLIED`). The table::

        gnss_stale         -> fix_unsettled, off_path, tool_deviation
        position_jump      -> off_path, tool_deviation
        heading_stale      -> off_path, tool_deviation
        heading_uncertain  -> off_path, tool_deviation
        encoder_stale      -> off_path, tool_deviation
        encoder_invalid    -> off_path, tool_deviation
        ecu_stale          -> autosteer_unavailable (flags never heard read "not available")
        can_bus_off        -> encoder_stale, speed_stale, ecu_stale, can_send_failed
        off_path           -> tool_deviation
        h5_violated        -> law_cannot_command
        (every other fault brings nothing about)

    A silent receiver loses positions and headings: gnss_stale and heading_stale are both
    roots. Every decision, transition and status carries ``roots`` (what CTRL_STATUS reports,
    the first in :class:`Fault` order) apart from the symptoms; the set of faults, and so what
    is commanded, is unchanged: a symptom is still a fault.

Units: seconds (monotonic), metres. y and y_T are the signed lateral deviations of O and T
(conventions.md, "Deviations"); only their magnitudes matter here.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from enum import StrEnum, unique
from types import MappingProxyType
from typing import Final, NamedTuple

from implementd.core.readonly import read_only
from implementd.core.states import BusState, MatchStatus
from implementd.errors import ConfigError

__all__ = [
    "FIX_QUALITY_RANK",
    "IMPLIED",
    "REQUEST_EVENTS",
    "STEP_EVENTS",
    "SYMPTOMS",
    "TRANSITIONS",
    "BusState",
    "CommandKind",
    "Event",
    "Fault",
    "MatchStatus",
    "Mode",
    "RequestResult",
    "Supervisor",
    "SupervisorDecision",
    "SupervisorInputs",
    "SupervisorThresholds",
    "Transition",
    "describe_faults",
    "first_root",
    "fix_qualities_at_least",
    "root_faults",
]


@unique
class Mode(StrEnum):
    """Supervisor mode; only ENGAGED ever commands the steering."""

    STANDBY = "standby"
    READY = "ready"
    ENGAGED = "engaged"
    FAULT = "fault"


@unique
class Event(StrEnum):
    """What drives a transition: a tick's verdict or an operator request."""

    HEALTHY = "healthy"
    UNHEALTHY = "unhealthy"
    FAULT_HOLD = "fault_hold"
    ENGAGE = "engage"
    DISENGAGE = "disengage"


STEP_EVENTS: Final = frozenset({Event.HEALTHY, Event.UNHEALTHY, Event.FAULT_HOLD})
REQUEST_EVENTS: Final = frozenset({Event.ENGAGE, Event.DISENGAGE})


@unique
class CommandKind(StrEnum):
    """What the daemon sends this tick (see the module docstring for the contract)."""

    DISABLED = "disabled"
    LAW = "law"
    HOLD = "hold"


@unique
class Fault(StrEnum):
    """A fault condition; the value is a stable snake-case name for logs and the CLI."""

    CLOCK = "clock"
    GNSS_STALE = "gnss_stale"
    FIX_QUALITY = "fix_quality"
    FIX_UNSETTLED = "fix_unsettled"
    POSITION_JUMP = "position_jump"
    HEADING_STALE = "heading_stale"
    HEADING_UNCERTAIN = "heading_uncertain"
    ENCODER_STALE = "encoder_stale"
    ENCODER_INVALID = "encoder_invalid"
    SPEED_STALE = "speed_stale"
    ECU_STALE = "ecu_stale"
    ECU_OVERRIDE = "ecu_override"
    ECU_FAULT = "ecu_fault"
    AUTOSTEER_UNAVAILABLE = "autosteer_unavailable"
    CAN_STATE_UNKNOWN = "can_state_unknown"
    CAN_ERROR_PASSIVE = "can_error_passive"
    CAN_BUS_OFF = "can_bus_off"
    CAN_SEND_FAILED = "can_send_failed"
    NO_PATH = "no_path"
    PATH_BEFORE_START = "path_before_start"
    PATH_AFTER_END = "path_after_end"
    OFF_PATH = "off_path"
    TOOL_DEVIATION = "tool_deviation"
    H5_VIOLATED = "h5_violated"
    LAW_CANNOT_COMMAND = "law_cannot_command"

    @property
    def description(self) -> str:
        """One line saying what the condition means."""
        return _FAULT_DESCRIPTIONS[self]


_FAULT_DESCRIPTIONS: Final[Mapping[Fault, str]] = MappingProxyType(
    {
        Fault.CLOCK: "control-loop time is not finite or went backwards",
        Fault.GNSS_STALE: "GNSS position missing or older than its period plus the late margin",
        Fault.FIX_QUALITY: "GNSS fix quality is below the required one",
        Fault.FIX_UNSETTLED: "required fix quality has not yet held for the debounce time",
        Fault.POSITION_JUMP: (
            "a GNSS position jumped too far from dead reckoning and was not used: "
            "no pose until the next epoch"
        ),
        Fault.HEADING_STALE: "heading missing or stale",
        Fault.HEADING_UNCERTAIN: (
            "heading from motion not usable yet: too little driven since it was acquired, "
            "or its standard deviation above heading.max_sigma_deg"
        ),
        Fault.ENCODER_STALE: "steering angle encoder missing or stale",
        Fault.ENCODER_INVALID: "steering angle encoder reports its value invalid",
        Fault.SPEED_STALE: "CAN wheel speed missing or stale",
        Fault.ECU_STALE: "steering ECU status missing or stale",
        Fault.ECU_OVERRIDE: "steering ECU reports an operator override (hands on the wheel)",
        Fault.ECU_FAULT: "steering ECU reports a fault",
        Fault.AUTOSTEER_UNAVAILABLE: "steering ECU reports auto-steer not available",
        Fault.CAN_STATE_UNKNOWN: "CAN controller state unknown",
        Fault.CAN_ERROR_PASSIVE: "CAN controller is error-passive",
        Fault.CAN_BUS_OFF: "CAN controller is bus-off",
        Fault.CAN_SEND_FAILED: "a CAN set-point send failed recently",
        Fault.NO_PATH: "no path loaded",
        Fault.PATH_BEFORE_START: "vehicle is before the start of the path",
        Fault.PATH_AFTER_END: "vehicle is past the end of the path",
        Fault.OFF_PATH: "rear axle beyond the capture distance of the path, or no projection",
        Fault.TOOL_DEVIATION: "implement lateral deviation above the maximum, or unknown",
        Fault.H5_VIOLATED: "H5 (implement reach < smallest path radius) violated for this path",
        Fault.LAW_CANNOT_COMMAND: "the control law cannot command",
    }
)

_POSE: Final = frozenset({Fault.OFF_PATH, Fault.TOOL_DEVIATION})

# Which faults each fault brings about directly (module docstring, "Root causes and symptoms").
# Every fault has a row (tested), so a new one must be placed in the causal order.
SYMPTOMS: Final[Mapping[Fault, frozenset[Fault]]] = MappingProxyType(
    {
        Fault.CLOCK: frozenset(),
        # no paired epoch: the debounce restarts, the pose ages out (max_prediction)
        Fault.GNSS_STALE: frozenset({Fault.FIX_UNSETTLED}) | _POSE,
        Fault.FIX_QUALITY: frozenset(),
        Fault.FIX_UNSETTLED: frozenset(),
        Fault.POSITION_JUMP: _POSE,  # the estimator forgot its epoch: no pose, no projection
        Fault.HEADING_STALE: _POSE,  # no heading, no epoch
        Fault.HEADING_UNCERTAIN: _POSE,  # a heading from motion not usable yet, no epoch
        Fault.ENCODER_STALE: _POSE,  # no measured angle: the controller does not run
        Fault.ENCODER_INVALID: _POSE,  # an invalid angle is not used: as above
        Fault.SPEED_STALE: frozenset(),
        Fault.ECU_STALE: frozenset({Fault.AUTOSTEER_UNAVAILABLE}),  # never heard: not available
        Fault.ECU_OVERRIDE: frozenset(),
        Fault.ECU_FAULT: frozenset(),
        Fault.AUTOSTEER_UNAVAILABLE: frozenset(),
        Fault.CAN_STATE_UNKNOWN: frozenset(),
        Fault.CAN_ERROR_PASSIVE: frozenset(),
        # a bus-off controller neither receives nor sends
        Fault.CAN_BUS_OFF: frozenset(
            {Fault.ENCODER_STALE, Fault.SPEED_STALE, Fault.ECU_STALE, Fault.CAN_SEND_FAILED}
        ),
        Fault.CAN_SEND_FAILED: frozenset(),
        Fault.NO_PATH: frozenset(),
        Fault.PATH_BEFORE_START: frozenset(),
        Fault.PATH_AFTER_END: frozenset(),
        Fault.OFF_PATH: frozenset({Fault.TOOL_DEVIATION}),  # no projection of O: none of T
        Fault.TOOL_DEVIATION: frozenset(),
        # the laws that need H5 refuse (h5-violated; the singularities H5 excludes)
        Fault.H5_VIOLATED: frozenset({Fault.LAW_CANNOT_COMMAND}),
        Fault.LAW_CANNOT_COMMAND: frozenset(),
    }
)


def _closure(table: Mapping[Fault, frozenset[Fault]]) -> Mapping[Fault, frozenset[Fault]]:
    out: dict[Fault, frozenset[Fault]] = {}
    for fault in table:
        seen: set[Fault] = set()
        todo = list(table[fault])
        while todo:
            found = todo.pop()
            if found not in seen:
                seen.add(found)
                todo.extend(table.get(found, ()))
        out[fault] = frozenset(seen)
    return MappingProxyType(out)


IMPLIED: Final[Mapping[Fault, frozenset[Fault]]] = _closure(SYMPTOMS)
"""Every fault a fault brings about, directly or through others (closure of SYMPTOMS)."""


def root_faults(faults: frozenset[Fault]) -> frozenset[Fault]:
    """The faults of ``faults`` that no other fault of the set brings about (:data:`IMPLIED`)."""
    if len(faults) < 2:
        return faults
    implied: set[Fault] = set()
    for fault in faults:
        implied |= IMPLIED[fault]
    return faults - implied if implied & faults else faults


def first_root(faults: frozenset[Fault]) -> Fault | None:
    """The first root fault in :class:`Fault` order (what CTRL_STATUS reports), or None."""
    if not faults:
        return None
    roots = root_faults(faults)
    for fault in Fault:
        if fault in roots:
            return fault
    return None  # pragma: no cover - a non-empty set always has a root (the table is acyclic)


# GGA fix quality ranking (higher is better); qualities absent here never count.
FIX_QUALITY_RANK: Final[Mapping[int, int]] = MappingProxyType({4: 4, 5: 3, 2: 2, 1: 1})

_RTK_FIXED_ONLY: Final = frozenset({4})


def fix_qualities_at_least(minimum: int) -> frozenset[int]:
    """The GGA qualities ranked at least as good as ``minimum`` (4 fixed > 5 float > 2 > 1)."""
    if isinstance(minimum, bool) or not isinstance(minimum, int) or minimum not in FIX_QUALITY_RANK:
        raise ConfigError(
            "min_fix_quality",
            f"must be one of 4 (RTK fixed), 5 (RTK float), 2 (DGPS), 1 (GPS); got {minimum!r}",
        )
    floor = FIX_QUALITY_RANK[minimum]
    return frozenset(q for q, rank in FIX_QUALITY_RANK.items() if rank >= floor)


@dataclass(frozen=True, slots=True)
class SupervisorThresholds:
    """Fault thresholds, all in seconds or metres; every number must be finite and > 0.

    Defaults: ``gnss_period`` 0.1 s (10 Hz receiver) and ``gnss_late`` 0.150 s, so GNSS is
    stale past 0.25 s; ``fix_qualities`` {4} (RTK fixed); ``fix_debounce`` 2 s;
    ``heading_max_age`` 0.3 s; ``encoder_max_age`` 0.05 s; ``speed_max_age`` 0.2 s (CAN speed
    only); ``ecu_max_age`` 0.25 s; ``can_send_failure_window`` 0.5 s; ``max_tool_lateral``
    0.5 m (|y_T|); ``capture_distance`` 1.0 m (|y|); ``fault_hold`` 1 s (minimum time in FAULT);
    ``future_tolerance`` 0.05 s (how far an input stamp may be ahead of ``now``).
    A bad value raises :class:`ConfigError` whose key is the field name.
    """

    gnss_period: float = 0.1
    gnss_late: float = 0.150
    fix_qualities: frozenset[int] = _RTK_FIXED_ONLY
    fix_debounce: float = 2.0
    heading_max_age: float = 0.3
    encoder_max_age: float = 0.05
    speed_max_age: float = 0.2
    ecu_max_age: float = 0.25
    can_send_failure_window: float = 0.5
    max_tool_lateral: float = 0.5
    capture_distance: float = 1.0
    fault_hold: float = 1.0
    future_tolerance: float = 0.05

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "fix_qualities":
                continue
            value: object = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f.name, f"must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(f.name, f"must be finite, got {value!r}")
            if value <= 0.0:
                raise ConfigError(f.name, f"must be > 0, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        object.__setattr__(self, "fix_qualities", _check_fix_qualities(self.fix_qualities))

    @property
    def gnss_max_age(self) -> float:
        """Age past which GNSS is stale: one expected period plus the late margin."""
        return self.gnss_period + self.gnss_late


def _check_fix_qualities(value: object) -> frozenset[int]:
    key = "fix_qualities"
    if isinstance(value, str | bytes) or not isinstance(value, Iterable):
        raise ConfigError(key, f"must be a set of GGA fix qualities, got {value!r}")
    qualities = tuple(value)
    if not qualities:
        raise ConfigError(key, "must not be empty")
    for q in qualities:
        if isinstance(q, bool) or not isinstance(q, int) or q not in FIX_QUALITY_RANK:
            raise ConfigError(
                key,
                f"{q!r} is not an acceptable fix quality (use 4 RTK fixed, 5 RTK float, 2 DGPS, "
                "1 GPS; 6 dead reckoning, 7 manual, 8 simulation never count)",
            )
    return frozenset(qualities)


class SupervisorInputs(NamedTuple):
    """One tick's view of the inputs. Times: monotonic seconds of receipt, None = never.

    A named tuple (immutable, typed), built once per tick: pass its fields by name.

    Flags are read fail-safe where a missing value is possible: ``encoder_valid``,
    ``autosteer_available``, ``path_loaded`` and ``h5_ok`` must be true to be healthy;
    ``can_state``/``path_status`` outside their enums count as unknown (a fault).

    The law's refusal maps onto two fields: ``law_speed_too_low`` is True when the law refuses
    *only* because the speed is too low (laws' ``CannotCommand.SPEED_TOO_LOW``: HOLD, no fault),
    and ``law_cannot_command`` carries any other refusal reason (a fault), None otherwise.
    """

    gnss_at: float | None
    fix_quality: int | None
    heading_at: float | None
    encoder_at: float | None
    encoder_valid: bool
    speed_at: float | None
    speed_from_can: bool
    ecu_at: float | None
    autosteer_available: bool
    ecu_override: bool
    ecu_fault: bool
    can_state: BusState | None
    can_send_failed_at: float | None
    path_loaded: bool
    path_status: MatchStatus | None
    lateral: float | None
    tool_lateral: float | None
    law_cannot_command: str | None
    law_speed_too_low: bool
    h5_ok: bool
    # [heading] source = "motion": the filter has a heading but it is not usable (ACQUIRING,
    # UNCERTAIN); a STALE one gives no heading at all, which is heading_stale
    heading_uncertain: bool = False
    # the last GNSS position jumped from dead reckoning and no epoch has been paired since
    position_jump: bool = False


@dataclass(frozen=True, slots=True)
class Transition:
    """A mode change, for the daemon's log."""

    from_mode: Mode
    to_mode: Mode
    event: Event
    reason: str
    at: float
    faults: frozenset[Fault]

    @property
    def roots(self) -> frozenset[Fault]:
        """The root causes among ``faults`` (the others are their symptoms)."""
        return root_faults(self.faults)


@dataclass(frozen=True, slots=True)
class SupervisorDecision:
    """The outcome of one tick.

    ``transitions`` holds every mode change since the previous decision, in order, including
    those made by requests in between. ``hold_since`` is the time of the first HOLD tick of the
    current hold (None unless ``command`` is HOLD).
    """

    at: float
    mode: Mode
    faults: frozenset[Fault]
    command: CommandKind
    transitions: tuple[Transition, ...]
    law_reason: str | None = None
    hold_since: float | None = None

    @property
    def enabled(self) -> bool:
        """True when the daemon sends an enabled set-point (LAW or HOLD)."""
        return self.command is not CommandKind.DISABLED

    @property
    def roots(self) -> frozenset[Fault]:
        """The root causes among ``faults`` (the others are their symptoms)."""
        return root_faults(self.faults)

    @property
    def reasons(self) -> tuple[str, ...]:
        """Human-readable fault lines, in :class:`Fault` order (built on demand)."""
        return describe_faults(self.faults, self.law_reason)


@dataclass(frozen=True, slots=True)
class RequestResult:
    """Answer to an operator request. ``reasons`` says why it was rejected (empty if accepted);
    ``faults`` are the blocking fault conditions (may be empty when the mode alone blocks)."""

    accepted: bool
    event: Event
    mode: Mode
    at: float
    reasons: tuple[str, ...]
    faults: frozenset[Fault]
    transition: Transition | None


def describe_faults(faults: frozenset[Fault], law_reason: str | None = None) -> tuple[str, ...]:
    """One ``"name: description"`` line per fault, in :class:`Fault` order."""
    lines = []
    for fault in Fault:
        if fault in faults:
            line = f"{fault.value}: {fault.description}"
            if fault is Fault.LAW_CANNOT_COMMAND:
                line += f" ({law_reason or 'no reason given'})"
            lines.append(line)
    return tuple(lines)


_S, _R, _E, _F = Mode.STANDBY, Mode.READY, Mode.ENGAGED, Mode.FAULT

TRANSITIONS: Final[Mapping[tuple[Mode, Event], Mode]] = MappingProxyType(
    {
        (_S, Event.HEALTHY): _R,
        (_S, Event.UNHEALTHY): _S,
        (_S, Event.DISENGAGE): _S,
        (_R, Event.HEALTHY): _R,
        (_R, Event.UNHEALTHY): _S,
        (_R, Event.ENGAGE): _E,
        (_R, Event.DISENGAGE): _R,
        (_E, Event.HEALTHY): _E,
        (_E, Event.UNHEALTHY): _F,
        (_E, Event.ENGAGE): _E,
        (_E, Event.DISENGAGE): _R,
        (_F, Event.UNHEALTHY): _F,
        (_F, Event.FAULT_HOLD): _F,
        (_F, Event.HEALTHY): _R,
        (_F, Event.DISENGAGE): _F,
    }
)

_NO_FAULTS: Final[frozenset[Fault]] = frozenset()
_CLOCK_ONLY: Final = frozenset({Fault.CLOCK})
_CAN_OK: Final = frozenset({BusState.ERROR_ACTIVE, BusState.ERROR_WARNING})
# The fault of a CAN state outside _CAN_OK, and of a match status other than ON_PATH; any
# other value (None, an unknown string) is CAN_STATE_UNKNOWN / OFF_PATH. Looked up by hash and
# ==, so a plain "bus_off" string is BUS_OFF, as the comparisons these replace had it.
_CAN_FAULTS: Final[Mapping[BusState | None, Fault]] = MappingProxyType(
    {BusState.ERROR_PASSIVE: Fault.CAN_ERROR_PASSIVE, BusState.BUS_OFF: Fault.CAN_BUS_OFF}
)
_PATH_FAULTS: Final[Mapping[MatchStatus | None, Fault]] = MappingProxyType(
    {MatchStatus.BEFORE_START: Fault.PATH_BEFORE_START, MatchStatus.AFTER_END: Fault.PATH_AFTER_END}
)


def _fresh(at: float | None, now: float, max_age: float, tolerance: float) -> bool:
    if at is None:
        return False
    age = now - at
    return -tolerance <= age <= max_age  # False for NaN


def _names(faults: frozenset[Fault]) -> str:
    return ", ".join(f.value for f in Fault if f in faults)


class Supervisor:
    """The supervisor state machine; see the module docstring. One instance per daemon."""

    __slots__ = (
        "_engaged_since",
        "_fault_since",
        "_faults",
        "_fix_good_since",
        "_hold_since",
        "_inputs",
        "_last_decision",
        "_last_now",
        "_law_reason",
        "_mode",
        "_pending",
        "_th",
    )

    def __init__(self, thresholds: SupervisorThresholds | None = None) -> None:
        self._th = thresholds if thresholds is not None else SupervisorThresholds()
        self._mode = Mode.STANDBY
        self._faults: frozenset[Fault] = _NO_FAULTS
        self._law_reason: str | None = None
        self._inputs: SupervisorInputs | None = None
        self._last_now: float | None = None
        self._fix_good_since: float | None = None
        self._fault_since: float | None = None
        self._engaged_since: float | None = None
        self._hold_since: float | None = None
        self._pending: list[Transition] = []
        self._last_decision: SupervisorDecision | None = None

    # -- state ------------------------------------------------------------------------------

    thresholds: Final[SupervisorThresholds] = read_only("_th")
    mode: Final[Mode] = read_only("_mode")
    faults: Final[frozenset[Fault]] = read_only(
        "_faults", "Fault conditions found by the last ``step`` (empty before the first)."
    )
    last_inputs: Final[SupervisorInputs | None] = read_only(
        "_inputs", "The inputs of the last :meth:`step` (what requests are re-evaluated against)."
    )
    last_decision: Final[SupervisorDecision | None] = read_only("_last_decision")
    engaged_since: Final[float | None] = read_only(
        "_engaged_since", "Time of the accepted engage of the current ENGAGED period, else None."
    )
    fault_since: Final[float | None] = read_only(
        "_fault_since", "Time FAULT was entered, while in FAULT, else None."
    )
    fix_good_since: Final[float | None] = read_only(
        "_fix_good_since",
        "Start of the current run of accepted fix quality (the debounce timer), else None.",
    )

    # -- the tick ---------------------------------------------------------------------------

    def step(self, inputs: SupervisorInputs, now: float) -> SupervisorDecision:
        """Evaluate ``inputs`` at ``now`` and return what the daemon sends this tick."""
        th = self._th
        last = self._last_now
        clock_ok = math.isfinite(now) and (last is None or now >= last)
        if clock_ok:
            t = now
            self._last_now = now
        else:
            t = last if last is not None else 0.0

        # Debounce timer for the fix quality: restarts whenever the accepted quality is lost.
        if inputs.fix_quality in th.fix_qualities and _fresh(
            inputs.gnss_at, t, th.gnss_max_age, th.future_tolerance
        ):
            if self._fix_good_since is None:
                self._fix_good_since = t
        else:
            self._fix_good_since = None

        faults = self._evaluate(inputs, t)
        if not clock_ok:
            faults = faults | _CLOCK_ONLY
        self._inputs = inputs
        self._faults = faults
        law_reason = inputs.law_cannot_command
        self._law_reason = law_reason

        mode = self._mode
        if faults:
            event = Event.UNHEALTHY
        elif mode is Mode.FAULT and not (
            self._fault_since is not None and t - self._fault_since >= th.fault_hold
        ):
            event = Event.FAULT_HOLD
        else:
            event = Event.HEALTHY
        # Total for step events (tested); the fallback is the safe side, never ENGAGED.
        target = TRANSITIONS.get((mode, event), Mode.FAULT if mode is Mode.ENGAGED else _S)
        if target is not mode:
            self._change(target, event, t, faults, self._step_reason(event, mode, faults))

        if target is Mode.ENGAGED and not faults:
            if inputs.law_speed_too_low:
                if self._hold_since is None:
                    self._hold_since = t
                command = CommandKind.HOLD
            else:
                self._hold_since = None
                command = CommandKind.LAW
        else:
            self._hold_since = None
            command = CommandKind.DISABLED

        if self._pending:
            transitions = tuple(self._pending)
            self._pending.clear()
        else:
            transitions = ()
        decision = SupervisorDecision(
            at=t,
            mode=target,
            faults=faults,
            command=command,
            transitions=transitions,
            law_reason=law_reason,
            hold_since=self._hold_since,
        )
        self._last_decision = decision
        return decision

    def _evaluate(self, x: SupervisorInputs, t: float) -> frozenset[Fault]:
        th = self._th
        tol = th.future_tolerance
        found: list[Fault] = []
        add = found.append
        if not _fresh(x.gnss_at, t, th.gnss_max_age, tol):
            add(Fault.GNSS_STALE)
        if x.fix_quality not in th.fix_qualities:
            add(Fault.FIX_QUALITY)
        elif self._fix_good_since is None or t - self._fix_good_since < th.fix_debounce:
            add(Fault.FIX_UNSETTLED)
        if x.position_jump:
            add(Fault.POSITION_JUMP)
        if not _fresh(x.heading_at, t, th.heading_max_age, tol):
            add(Fault.HEADING_STALE)
        if x.heading_uncertain:
            add(Fault.HEADING_UNCERTAIN)
        if not _fresh(x.encoder_at, t, th.encoder_max_age, tol):
            add(Fault.ENCODER_STALE)
        if not x.encoder_valid:
            add(Fault.ENCODER_INVALID)
        if x.speed_from_can and not _fresh(x.speed_at, t, th.speed_max_age, tol):
            add(Fault.SPEED_STALE)
        if not _fresh(x.ecu_at, t, th.ecu_max_age, tol):
            add(Fault.ECU_STALE)
        if x.ecu_override:
            add(Fault.ECU_OVERRIDE)
        if x.ecu_fault:
            add(Fault.ECU_FAULT)
        if not x.autosteer_available:
            add(Fault.AUTOSTEER_UNAVAILABLE)
        can = x.can_state
        if can not in _CAN_OK:
            add(_CAN_FAULTS.get(can, Fault.CAN_STATE_UNKNOWN))
        failed = x.can_send_failed_at
        if failed is not None and not t - failed > th.can_send_failure_window:
            add(Fault.CAN_SEND_FAILED)
        if not x.path_loaded:
            # The path-derived checks below mean nothing without a path: one clear reason.
            add(Fault.NO_PATH)
        else:
            status = x.path_status
            if status != MatchStatus.ON_PATH:
                add(_PATH_FAULTS.get(status, Fault.OFF_PATH))
            y = x.lateral
            if y is None or not abs(y) <= th.capture_distance:
                add(Fault.OFF_PATH)
            y_t = x.tool_lateral
            if y_t is None or not abs(y_t) <= th.max_tool_lateral:
                add(Fault.TOOL_DEVIATION)
            if not x.h5_ok:
                add(Fault.H5_VIOLATED)
        if x.law_cannot_command is not None:
            add(Fault.LAW_CANNOT_COMMAND)
        return frozenset(found) if found else _NO_FAULTS

    def _step_reason(self, event: Event, mode: Mode, faults: frozenset[Fault]) -> str:
        if event is Event.UNHEALTHY:
            roots = root_faults(faults)
            text = f"fault condition: {_names(roots)}"
            if roots != faults:
                text += f" (symptoms: {_names(faults - roots)})"
            if Fault.LAW_CANNOT_COMMAND in faults:
                text += f" (law: {self._law_reason or 'no reason given'})"
            return text
        if mode is Mode.FAULT:
            return f"fault cleared and held for at least {self._th.fault_hold:g} s"
        return "all inputs healthy"

    def _change(
        self, target: Mode, event: Event, t: float, faults: frozenset[Fault], reason: str
    ) -> Transition:
        transition = Transition(self._mode, target, event, reason, t, faults)
        self._pending.append(transition)
        self._mode = target
        self._fault_since = t if target is Mode.FAULT else None
        if target is not Mode.ENGAGED:
            self._engaged_since = None
        return transition

    # -- operator requests ------------------------------------------------------------------

    def request_engage(self, now: float) -> RequestResult:
        """Engage if READY and the last inputs, re-checked at ``now``, are still healthy."""
        event = Event.ENGAGE
        mode = self._mode
        if not math.isfinite(now):
            at = self._last_now if self._last_now is not None else 0.0
            return self._reject(event, at, ("clock: request time is not finite",), _CLOCK_ONLY)
        t = now if self._last_now is None else max(now, self._last_now)
        inputs = self._inputs
        if inputs is None:
            return self._reject(
                event, t, ("no input snapshot yet: step() has not run",), _NO_FAULTS
            )
        faults = self._evaluate(inputs, t)
        target = TRANSITIONS.get((mode, event))
        if target is None:
            if mode is Mode.FAULT:
                why = (
                    "fault: engage is refused in FAULT; wait until it clears (it is held at "
                    f"least {self._th.fault_hold:g} s) and the supervisor is READY"
                )
            elif faults:
                why = "standby: not ready, these fault conditions must clear first"
            else:
                why = "standby: inputs became healthy since the last tick; wait for READY"
            return self._reject(
                event, t, (why, *describe_faults(faults, inputs.law_cannot_command)), faults
            )
        if faults:
            why = f"{mode.value}: fault conditions at the time of the request"
            return self._reject(
                event, t, (why, *describe_faults(faults, inputs.law_cannot_command)), faults
            )
        transition = None
        if target is not mode:
            transition = self._change(target, event, t, faults, "operator engage request")
            self._engaged_since = t
        return RequestResult(True, event, self._mode, t, (), _NO_FAULTS, transition)

    def request_disengage(self, now: float) -> RequestResult:
        """Stop commanding: always accepted; ENGAGED goes to READY (re-checked next tick)."""
        event = Event.DISENGAGE
        if math.isfinite(now):
            t = now if self._last_now is None else max(now, self._last_now)
        else:
            t = self._last_now if self._last_now is not None else 0.0
        target = TRANSITIONS[(self._mode, event)]  # every mode accepts DISENGAGE (tested)
        transition = None
        if target is not self._mode:
            transition = self._change(target, event, t, self._faults, "operator disengage request")
        return RequestResult(True, event, self._mode, t, (), _NO_FAULTS, transition)

    def _reject(
        self, event: Event, at: float, reasons: tuple[str, ...], faults: frozenset[Fault]
    ) -> RequestResult:
        return RequestResult(False, event, self._mode, at, reasons, faults, None)
