"""Tests for the safety supervisor (implementd.core.supervisor)."""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Callable
from dataclasses import fields
from types import MappingProxyType
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from implementd.core.supervisor import (
    IMPLIED,
    REQUEST_EVENTS,
    STEP_EVENTS,
    SYMPTOMS,
    TRANSITIONS,
    BusState,
    CommandKind,
    Event,
    Fault,
    MatchStatus,
    Mode,
    Supervisor,
    SupervisorDecision,
    SupervisorInputs,
    SupervisorThresholds,
    Transition,
    describe_faults,
    first_root,
    fix_qualities_at_least,
    root_faults,
)
from implementd.errors import ConfigError

DT = 0.02  # 50 Hz control tick
TH = SupervisorThresholds()
S, R, E, F = Mode.STANDBY, Mode.READY, Mode.ENGAGED, Mode.FAULT


def healthy(now: float, **overrides: Any) -> SupervisorInputs:
    """A snapshot with every input fresh at ``now`` and healthy, then ``overrides``."""
    base = SupervisorInputs(
        gnss_at=now,
        fix_quality=4,
        heading_at=now,
        encoder_at=now,
        encoder_valid=True,
        speed_at=now,
        speed_from_can=True,
        ecu_at=now,
        autosteer_available=True,
        ecu_override=False,
        ecu_fault=False,
        can_state=BusState.ERROR_ACTIVE,
        can_send_failed_at=None,
        path_loaded=True,
        path_status=MatchStatus.ON_PATH,
        lateral=0.1,
        tool_lateral=-0.05,
        law_cannot_command=None,
        law_speed_too_low=False,
        h5_ok=True,
    )
    return base._replace(**overrides)


def ready_supervisor(
    thresholds: SupervisorThresholds = TH, t0: float = 0.0
) -> tuple[Supervisor, float]:
    """Step healthy inputs from t0 until READY; return the supervisor and the READY time."""
    sup = Supervisor(thresholds)
    for k in range(10_000):
        t = t0 + k * DT
        if sup.step(healthy(t), t).mode is R:
            return sup, t
    raise AssertionError("never became READY")


def engaged_supervisor(t0: float = 0.0) -> tuple[Supervisor, float]:
    sup, t = ready_supervisor(t0=t0)
    assert sup.request_engage(t + DT / 2).accepted
    t += DT
    d = sup.step(healthy(t), t)
    assert (d.mode, d.command) == (E, CommandKind.LAW)
    return sup, t


def fault_supervisor() -> tuple[Supervisor, float]:
    """In FAULT because of an override that is still present."""
    sup, t = engaged_supervisor()
    t += DT
    assert sup.step(healthy(t, ecu_override=True), t).mode is F
    return sup, t


# -- the transition table ------------------------------------------------------------------

EXPECTED_TABLE = {
    (S, Event.HEALTHY): R,
    (S, Event.UNHEALTHY): S,
    (S, Event.DISENGAGE): S,
    (R, Event.HEALTHY): R,
    (R, Event.UNHEALTHY): S,
    (R, Event.ENGAGE): E,
    (R, Event.DISENGAGE): R,
    (E, Event.HEALTHY): E,
    (E, Event.UNHEALTHY): F,
    (E, Event.ENGAGE): E,
    (E, Event.DISENGAGE): R,
    (F, Event.UNHEALTHY): F,
    (F, Event.FAULT_HOLD): F,
    (F, Event.HEALTHY): R,
    (F, Event.DISENGAGE): F,
}


def test_table_is_the_specified_one() -> None:
    assert dict(TRANSITIONS) == EXPECTED_TABLE


def test_table_is_immutable() -> None:
    assert isinstance(TRANSITIONS, MappingProxyType)
    with pytest.raises(TypeError):
        TRANSITIONS[(S, Event.ENGAGE)] = E  # type: ignore[index]  # read-only on purpose


def test_table_is_total_for_what_step_and_disengage_produce() -> None:
    for mode in Mode:
        assert (mode, Event.HEALTHY) in TRANSITIONS
        assert (mode, Event.UNHEALTHY) in TRANSITIONS
        assert (mode, Event.DISENGAGE) in TRANSITIONS
    assert (F, Event.FAULT_HOLD) in TRANSITIONS
    assert {e for _, e in TRANSITIONS} == STEP_EVENTS | REQUEST_EVENTS
    # ENGAGED is only ever the target of ENGAGE (and of its own healthy self-loop).
    into_engaged = {key for key, target in TRANSITIONS.items() if target is E}
    assert into_engaged == {(R, Event.ENGAGE), (E, Event.ENGAGE), (E, Event.HEALTHY)}


def _enter(mode: Mode) -> tuple[Supervisor, float]:
    if mode is S:
        # No path, but the fix has settled: loading one is the only thing missing.
        sup = Supervisor()
        for k in range(round(TH.fix_debounce / DT) + 5):
            t = k * DT
            assert sup.step(healthy(t, path_loaded=False), t).mode is S
        return sup, t
    if mode is R:
        return ready_supervisor()
    if mode is E:
        return engaged_supervisor()
    return fault_supervisor()


def _apply(sup: Supervisor, t: float, event: Event) -> tuple[Mode, Event | None]:
    """Cause ``event`` through the public API; return the new mode and the logged event."""
    if event is Event.ENGAGE:
        res = sup.request_engage(t + DT / 2)
        assert res.accepted, res.reasons
        return res.mode, res.transition.event if res.transition else None
    if event is Event.DISENGAGE:
        res = sup.request_disengage(t + DT / 2)
        assert res.accepted
        return res.mode, res.transition.event if res.transition else None
    if event is Event.UNHEALTHY:
        t += DT
        d = sup.step(healthy(t, ecu_fault=True), t)
    elif event is Event.FAULT_HOLD:
        t += DT  # condition gone, hold time not over
        d = sup.step(healthy(t), t)
    else:
        if sup.mode is F:
            t += TH.fault_hold + DT
        else:
            t += DT
        d = sup.step(healthy(t), t)
    return d.mode, d.transitions[-1].event if d.transitions else None


@pytest.mark.parametrize(("key", "target"), list(EXPECTED_TABLE.items()), ids=str)
def test_every_row_of_the_table(key: tuple[Mode, Event], target: Mode) -> None:
    mode, event = key
    sup, t = _enter(mode)
    assert sup.mode is mode
    new_mode, logged = _apply(sup, t, event)
    assert new_mode is target
    assert sup.mode is target
    if target is mode:
        assert logged is None  # self-loops are not logged as transitions
    else:
        assert logged is event


@pytest.mark.parametrize("mode", [S, F])
def test_engage_outside_the_table_is_rejected_with_reasons(mode: Mode) -> None:
    assert (mode, Event.ENGAGE) not in TRANSITIONS
    sup, t = _enter(mode)
    res = sup.request_engage(t + DT / 2)
    assert not res.accepted
    assert res.mode is mode
    assert sup.mode is mode
    assert res.transition is None
    assert res.reasons
    assert res.reasons[0].startswith(mode.value)
    d = sup.step(healthy(t + DT, path_loaded=False), t + DT)
    assert d.mode is not E
    assert d.transitions == () or all(tr.to_mode is not E for tr in d.transitions)


# -- faults, one at a time ------------------------------------------------------------------

Overrides = Callable[[float], dict[str, Any]]

FAULT_CASES: list[tuple[Fault, str, Overrides]] = [
    (Fault.GNSS_STALE, "old", lambda t: {"gnss_at": t - 0.26}),
    (Fault.GNSS_STALE, "never", lambda t: {"gnss_at": None}),
    (Fault.GNSS_STALE, "nan", lambda t: {"gnss_at": math.nan}),
    (Fault.GNSS_STALE, "future", lambda t: {"gnss_at": t + 0.2}),
    (Fault.FIX_QUALITY, "float", lambda t: {"fix_quality": 5}),
    (Fault.FIX_QUALITY, "none", lambda t: {"fix_quality": None}),
    (Fault.FIX_QUALITY, "dead-reckoning", lambda t: {"fix_quality": 6}),
    (Fault.HEADING_STALE, "old", lambda t: {"heading_at": t - 0.31}),
    (Fault.HEADING_STALE, "never", lambda t: {"heading_at": None}),
    (Fault.HEADING_UNCERTAIN, "motion", lambda t: {"heading_uncertain": True}),
    (Fault.POSITION_JUMP, "flag", lambda t: {"position_jump": True}),
    (Fault.ENCODER_STALE, "old", lambda t: {"encoder_at": t - 0.06}),
    (Fault.ENCODER_STALE, "never", lambda t: {"encoder_at": None}),
    (Fault.ENCODER_INVALID, "flag", lambda t: {"encoder_valid": False}),
    (Fault.SPEED_STALE, "old", lambda t: {"speed_at": t - 0.21}),
    (Fault.SPEED_STALE, "never", lambda t: {"speed_at": None}),
    (Fault.ECU_STALE, "old", lambda t: {"ecu_at": t - 0.26}),
    (Fault.ECU_STALE, "never", lambda t: {"ecu_at": None}),
    (Fault.ECU_OVERRIDE, "flag", lambda t: {"ecu_override": True}),
    (Fault.ECU_FAULT, "flag", lambda t: {"ecu_fault": True}),
    (Fault.AUTOSTEER_UNAVAILABLE, "flag", lambda t: {"autosteer_available": False}),
    (Fault.CAN_STATE_UNKNOWN, "none", lambda t: {"can_state": None}),
    (Fault.CAN_STATE_UNKNOWN, "garbage", lambda t: {"can_state": "stopped"}),
    (Fault.CAN_ERROR_PASSIVE, "enum", lambda t: {"can_state": BusState.ERROR_PASSIVE}),
    (Fault.CAN_ERROR_PASSIVE, "str", lambda t: {"can_state": "error-passive"}),
    (Fault.CAN_BUS_OFF, "enum", lambda t: {"can_state": BusState.BUS_OFF}),
    (Fault.CAN_SEND_FAILED, "recent", lambda t: {"can_send_failed_at": t - 0.1}),
    (Fault.NO_PATH, "flag", lambda t: {"path_loaded": False}),
    (Fault.PATH_BEFORE_START, "status", lambda t: {"path_status": MatchStatus.BEFORE_START}),
    (Fault.PATH_AFTER_END, "status", lambda t: {"path_status": "after-end"}),
    (Fault.OFF_PATH, "left", lambda t: {"lateral": 1.2}),
    (Fault.OFF_PATH, "right", lambda t: {"lateral": -1.01}),
    (Fault.OFF_PATH, "no-match", lambda t: {"lateral": None}),
    (Fault.OFF_PATH, "nan", lambda t: {"lateral": math.nan}),
    (Fault.OFF_PATH, "no-status", lambda t: {"path_status": None}),
    (Fault.TOOL_DEVIATION, "left", lambda t: {"tool_lateral": 0.6}),
    (Fault.TOOL_DEVIATION, "right", lambda t: {"tool_lateral": -0.51}),
    (Fault.TOOL_DEVIATION, "unknown", lambda t: {"tool_lateral": None}),
    (Fault.TOOL_DEVIATION, "inf", lambda t: {"tool_lateral": math.inf}),
    (Fault.H5_VIOLATED, "flag", lambda t: {"h5_ok": False}),
    (Fault.LAW_CANNOT_COMMAND, "reason", lambda t: {"law_cannot_command": "alpha-singular"}),
    (
        Fault.LAW_CANNOT_COMMAND,
        "reason-and-slow",
        lambda t: {"law_cannot_command": "alpha-singular", "law_speed_too_low": True},
    ),
]
# Losing fresh GNSS also restarts the fix debounce, so fix_unsettled comes with gnss_stale.
COMPANIONS = {Fault.GNSS_STALE: frozenset({Fault.FIX_UNSETTLED})}
# After these clear, the fix must hold for the debounce time again before READY.
RESTARTS_DEBOUNCE = {Fault.GNSS_STALE, Fault.FIX_QUALITY}
CASE_IDS = [f"{fault.value}-{label}" for fault, label, _ in FAULT_CASES]


def test_fault_cases_cover_every_fault() -> None:
    covered = {fault for fault, _, _ in FAULT_CASES}
    # These two need a history, not one snapshot; they have their own tests below.
    assert covered | {Fault.FIX_UNSETTLED, Fault.CLOCK} == set(Fault)


def _expected(fault: Fault) -> frozenset[Fault]:
    return frozenset({fault}) | COMPANIONS.get(fault, frozenset())


@pytest.mark.parametrize(("fault", "label", "overrides"), FAULT_CASES, ids=CASE_IDS)
def test_fault_from_engaged_goes_fault_then_clears_to_ready(
    fault: Fault, label: str, overrides: Overrides
) -> None:
    sup, t = engaged_supervisor()
    t += DT
    d = sup.step(healthy(t, **overrides(t)), t)
    assert d.mode is F
    assert d.command is CommandKind.DISABLED
    assert not d.enabled
    assert fault in d.faults
    assert d.faults <= _expected(fault)
    (tr,) = d.transitions
    assert (tr.from_mode, tr.to_mode, tr.event, tr.at) == (E, F, Event.UNHEALTHY, t)
    assert fault.value in tr.reason
    assert any(line.startswith(fault.value) for line in d.reasons)
    t_fault = t
    for _ in range(25):  # the condition persists for 0.5 s
        t += DT
        d = sup.step(healthy(t, **overrides(t)), t)
        assert (d.mode, d.command) == (F, CommandKind.DISABLED)
        assert not sup.request_engage(t).accepted
    t_clear = t + DT
    first_ready = None
    for k in range(1, 200):
        t = t_clear + (k - 1) * DT
        d = sup.step(healthy(t), t)
        assert d.mode is not E
        assert d.command is CommandKind.DISABLED
        if d.mode is R:
            first_ready = t
            break
    assert first_ready is not None
    assert first_ready - t_fault >= TH.fault_hold
    if fault in RESTARTS_DEBOUNCE:
        assert TH.fix_debounce <= first_ready - t_clear <= TH.fix_debounce + DT
    else:
        assert first_ready - t_fault <= TH.fault_hold + DT + 1e-9
    assert sup.fault_since is None
    # Ready is not engaged: the law only comes back after an explicit engage.
    t += DT
    assert sup.step(healthy(t), t).command is CommandKind.DISABLED


@pytest.mark.parametrize(("fault", "label", "overrides"), FAULT_CASES, ids=CASE_IDS)
def test_fault_while_ready_drops_to_standby_and_blocks_engage(
    fault: Fault, label: str, overrides: Overrides
) -> None:
    sup, t = ready_supervisor()
    t += DT
    d = sup.step(healthy(t, **overrides(t)), t)
    assert (d.mode, d.command) == (S, CommandKind.DISABLED)
    assert fault in d.faults
    assert d.faults <= _expected(fault)
    (tr,) = d.transitions
    assert (tr.from_mode, tr.to_mode) == (R, S)
    res = sup.request_engage(t + DT / 2)
    assert not res.accepted
    assert fault in res.faults
    assert any(line.startswith(fault.value) for line in res.reasons)
    # Clearing goes straight back to READY (no hold outside FAULT), never to ENGAGED.
    t += DT
    d = sup.step(healthy(t), t)
    if fault in RESTARTS_DEBOUNCE:
        assert d.mode is S
        assert d.faults == {Fault.FIX_UNSETTLED}
    else:
        assert d.mode is R
        assert d.faults == frozenset()


@pytest.mark.parametrize(("fault", "label", "overrides"), FAULT_CASES, ids=CASE_IDS)
def test_fault_from_start_never_becomes_ready(
    fault: Fault, label: str, overrides: Overrides
) -> None:
    sup = Supervisor()
    for k in range(200):  # 4 s, longer than the fix debounce
        t = k * DT
        d = sup.step(healthy(t, **overrides(t)), t)
        assert d.mode is S
        assert fault in d.faults
    assert not sup.request_engage(t).accepted


def test_no_path_hides_the_path_derived_faults() -> None:
    sup, t = ready_supervisor()
    t += DT
    d = sup.step(
        healthy(t, path_loaded=False, path_status=None, lateral=None, tool_lateral=None), t
    )
    assert d.faults == {Fault.NO_PATH}


EDGE_CASES: list[tuple[Overrides, Fault | None]] = [
    (lambda t: {"lateral": 1.0}, None),
    (lambda t: {"lateral": -1.0}, None),
    (lambda t: {"tool_lateral": 0.5}, None),
    (lambda t: {"tool_lateral": -0.5}, None),
    (lambda t: {"gnss_at": t + 0.04}, None),  # a little in the future: within the tolerance
    (lambda t: {"gnss_at": t + 0.06}, Fault.GNSS_STALE),
    (lambda t: {"encoder_at": t - 0.04}, None),
    (lambda t: {"can_send_failed_at": t - 0.49}, Fault.CAN_SEND_FAILED),
    (lambda t: {"can_send_failed_at": t - 0.51}, None),
    (lambda t: {"speed_at": None, "speed_from_can": False}, None),  # speed comes with GNSS
    (lambda t: {"can_state": BusState.ERROR_WARNING}, None),
    (lambda t: {"can_state": "error-active"}, None),
    (lambda t: {"law_speed_too_low": True}, None),
]


@pytest.mark.parametrize(("overrides", "fault"), EDGE_CASES)
def test_thresholds_at_their_edges(overrides: Overrides, fault: Fault | None) -> None:
    sup, t = ready_supervisor()
    t += DT
    d = sup.step(healthy(t, **overrides(t)), t)
    if fault is None:
        assert d.faults == frozenset()
        assert d.mode is R
    else:
        assert fault in d.faults


def test_custom_thresholds_are_used() -> None:
    th = SupervisorThresholds(capture_distance=2.0, max_tool_lateral=0.1, encoder_max_age=0.2)
    sup, t = ready_supervisor(th)
    t += DT
    assert sup.step(healthy(t, lateral=1.5, encoder_at=t - 0.15), t).faults == frozenset()
    t += DT
    assert sup.step(healthy(t, tool_lateral=0.2), t).faults == {Fault.TOOL_DEVIATION}


# -- bounded time to the safe state ----------------------------------------------------------


def test_brief_example_last_gnss_at_zero() -> None:
    # Settle and engage at negative (monotonic) times, then the last GNSS epoch is at t = 0.
    sup, t = engaged_supervisor(t0=-5.0)
    k0 = math.ceil((t + DT) / DT - 1e-9)
    seen: dict[float, SupervisorDecision] = {}
    for k in range(k0, 30):
        now = k * DT
        gnss_at = min(now, 0.0)
        seen[round(now, 3)] = sup.step(healthy(now, gnss_at=gnss_at), now)
    assert seen[0.24].command is CommandKind.LAW
    assert seen[0.24].mode is E
    assert seen[0.26].command is CommandKind.DISABLED
    assert seen[0.26].mode is F
    assert Fault.GNSS_STALE in seen[0.26].faults
    assert [tr.at for tr in seen[0.26].transitions] == [0.26]


@pytest.mark.parametrize(
    ("field", "max_age"),
    [
        ("gnss_at", 0.25),
        ("heading_at", 0.3),
        ("encoder_at", 0.05),
        ("speed_at", 0.2),
        ("ecu_at", 0.25),
    ],
)
@pytest.mark.parametrize("period", [0.01, 0.02, 0.1])
def test_first_tick_past_the_threshold_is_disabled(
    field: str, max_age: float, period: float
) -> None:
    sup, t = engaged_supervisor()
    t_cause = t  # the last message of ``field`` arrives with this tick
    first_disabled = None
    for k in range(1, 200):
        now = t_cause + k * period
        d = sup.step(healthy(now, **{field: t_cause}), now)
        if d.command is CommandKind.DISABLED:
            first_disabled = now
            assert d.mode is F
            break
        assert now - t_cause <= max_age + 1e-9
    assert first_disabled is not None
    # At most the threshold plus one control period from the last message.
    assert max_age < first_disabled - t_cause + 1e-9
    assert first_disabled - t_cause <= max_age + period + 1e-9


def test_custom_gnss_margin_moves_the_bound() -> None:
    th = SupervisorThresholds(gnss_late=0.05)
    sup, t = ready_supervisor(th)
    assert sup.request_engage(t).accepted
    t_cause = t
    d = sup.step(healthy(t_cause + 0.14, gnss_at=t_cause), t_cause + 0.14)
    assert d.command is CommandKind.LAW
    d = sup.step(healthy(t_cause + 0.16, gnss_at=t_cause), t_cause + 0.16)
    assert d.command is CommandKind.DISABLED


# -- fix quality: ranking and debounce -------------------------------------------------------


@pytest.mark.parametrize(
    ("minimum", "expected"),
    [(4, {4}), (5, {4, 5}), (2, {4, 5, 2}), (1, {4, 5, 2, 1})],
)
def test_fix_qualities_at_least(minimum: int, expected: set[int]) -> None:
    assert fix_qualities_at_least(minimum) == expected


@pytest.mark.parametrize("minimum", [0, 3, 6, 7, 8, 9, True, 4.0])
def test_fix_qualities_at_least_rejects(minimum: Any) -> None:
    with pytest.raises(ConfigError) as info:
        fix_qualities_at_least(minimum)
    assert info.value.key == "min_fix_quality"


@pytest.mark.parametrize(
    ("accepted", "quality", "ok"),
    [
        (fix_qualities_at_least(5), 5, True),
        (fix_qualities_at_least(5), 2, False),
        (fix_qualities_at_least(1), 1, True),
        (fix_qualities_at_least(1), 6, False),
        (fix_qualities_at_least(1), 7, False),
        (fix_qualities_at_least(1), 8, False),
        (fix_qualities_at_least(1), 0, False),
        (frozenset({2}), 4, False),  # a set is taken literally
    ],
)
def test_required_fix_quality_is_configurable(
    accepted: frozenset[int], quality: int, ok: bool
) -> None:
    sup = Supervisor(SupervisorThresholds(fix_qualities=accepted))
    for k in range(150):
        t = k * DT
        d = sup.step(healthy(t, fix_quality=quality), t)
    assert (d.mode is R) is ok
    assert (Fault.FIX_QUALITY in d.faults) is not ok


def _gnss_epoch(t: float) -> float:
    return math.floor(t / 0.1 + 1e-9) * 0.1


def test_flapping_fix_never_becomes_ready_then_steady_fix_does() -> None:
    sup = Supervisor()
    n_flap = round(10.0 / DT)
    for k in range(n_flap):  # 10 s of fixed/float alternating every epoch: 5 Hz flapping
        t = k * DT
        epoch = _gnss_epoch(t)
        quality = 4 if round(epoch / 0.1) % 2 == 0 else 5
        d = sup.step(healthy(t, gnss_at=epoch, fix_quality=quality), t)
        assert d.mode is S
        assert d.faults & {Fault.FIX_QUALITY, Fault.FIX_UNSETTLED}
        assert not (d.faults - {Fault.FIX_QUALITY, Fault.FIX_UNSETTLED})
    assert not sup.request_engage(t).accepted
    t_steady = n_flap * DT
    first_ready = None
    for k in range(n_flap, n_flap + 200):
        t = k * DT
        d = sup.step(healthy(t, gnss_at=_gnss_epoch(t), fix_quality=4), t)
        if d.mode is R:
            first_ready = t
            break
        assert d.faults == {Fault.FIX_UNSETTLED}
    assert first_ready is not None
    assert TH.fix_debounce - 1e-9 <= first_ready - t_steady <= TH.fix_debounce + DT + 1e-9


def test_flapping_while_engaged_faults_and_stays_out() -> None:
    sup, t = engaged_supervisor()
    t += DT
    d = sup.step(healthy(t, fix_quality=5), t)  # one float epoch along the tree line
    assert d.mode is F
    t_drop = t
    for _ in range(round(3.0 / DT)):  # fixed again, but only for 3 s total: 1 s hold < 2 s
        t += DT
        d = sup.step(healthy(t), t)
        if t - t_drop < TH.fix_debounce - 1e-9:
            assert d.mode is F
            assert d.faults == {Fault.FIX_UNSETTLED} or not d.faults
        assert d.mode is not E
    assert d.mode is R
    assert sup.fix_good_since is not None


def test_fix_unsettled_alone_keeps_fault_past_the_hold() -> None:
    sup, t = engaged_supervisor()
    t += DT
    sup.step(healthy(t, fix_quality=2), t)
    t_drop = t
    t += DT
    sup.step(healthy(t), t)  # fixed again right away
    t_good = t
    modes = []
    while t < t_good + TH.fix_debounce + 3 * DT:
        t += DT
        d = sup.step(healthy(t), t)
        modes.append((t, d.mode, d.faults))
    for now, mode, faults in modes:
        if now - t_good < TH.fix_debounce - 1e-9:
            assert mode is F
            assert faults == {Fault.FIX_UNSETTLED}
    assert modes[-1][1] is R
    assert modes[-1][0] - t_drop > TH.fault_hold


@settings(max_examples=60, deadline=None)
@given(runs=st.lists(st.tuples(st.integers(1, 99), st.integers(1, 10)), min_size=1, max_size=12))
def test_fixed_runs_shorter_than_the_debounce_never_ready(runs: list[tuple[int, int]]) -> None:
    """Runs of fixed (up to 1.98 s) separated by float never reach READY."""
    sup = Supervisor()
    k = 0
    for fixed_ticks, float_ticks in runs:
        for quality, n in ((4, fixed_ticks), (5, float_ticks)):
            for _ in range(n):
                t = k * DT
                assert sup.step(healthy(t, fix_quality=quality), t).mode is S
                k += 1


# -- standstill hold --------------------------------------------------------------------------


def test_standstill_while_engaged_holds() -> None:
    sup, t = engaged_supervisor()
    t += DT
    d = sup.step(healthy(t, law_speed_too_low=True), t)
    assert (d.mode, d.command, d.hold_since) == (E, CommandKind.HOLD, t)
    assert d.enabled
    assert d.faults == frozenset()
    assert d.transitions == ()
    t_hold = t
    for _ in range(round(30.0 / DT)):  # stopped in the row for 30 s
        t += DT
        d = sup.step(healthy(t, law_speed_too_low=True), t)
        assert (d.mode, d.command, d.hold_since) == (E, CommandKind.HOLD, t_hold)
    t += DT
    d = sup.step(healthy(t), t)
    assert (d.mode, d.command, d.hold_since) == (E, CommandKind.LAW, None)
    t += DT
    d = sup.step(healthy(t, law_speed_too_low=True), t)
    assert d.hold_since == t  # a new hold latches a new angle


def test_standstill_does_not_mask_other_faults() -> None:
    sup, t = engaged_supervisor()
    t += DT
    sup.step(healthy(t, law_speed_too_low=True), t)
    t += DT
    d = sup.step(healthy(t, law_speed_too_low=True, encoder_at=t - 0.1), t)
    assert (d.mode, d.command, d.hold_since) == (F, CommandKind.DISABLED, None)


def test_standstill_is_fine_when_ready_and_engage_starts_in_hold() -> None:
    sup = Supervisor()
    for k in range(150):
        t = k * DT
        d = sup.step(healthy(t, law_speed_too_low=True), t)
    assert (d.mode, d.command) == (R, CommandKind.DISABLED)
    assert sup.request_engage(t + 0.01).accepted
    t += DT
    d = sup.step(healthy(t, law_speed_too_low=True), t)
    assert (d.mode, d.command) == (E, CommandKind.HOLD)


# -- engage / disengage requests --------------------------------------------------------------


def test_engage_before_any_step_is_rejected() -> None:
    sup = Supervisor()
    res = sup.request_engage(0.0)
    assert not res.accepted
    assert "step()" in res.reasons[0]
    assert res.mode is S


def test_engage_rejection_lists_every_blocking_reason() -> None:
    sup = Supervisor()
    sup.step(healthy(1.0, gnss_at=0.5, law_cannot_command="no-projection", path_loaded=False), 1.0)
    res = sup.request_engage(1.01)
    assert not res.accepted
    assert res.faults == {
        Fault.GNSS_STALE,
        Fault.FIX_UNSETTLED,
        Fault.NO_PATH,
        Fault.LAW_CANNOT_COMMAND,
    }
    names = [line.split(":")[0] for line in res.reasons[1:]]
    assert names == ["gnss_stale", "fix_unsettled", "no_path", "law_cannot_command"]
    assert "no-projection" in res.reasons[-1]


def test_engage_rechecks_the_inputs_at_request_time() -> None:
    sup, t = ready_supervisor()
    res = sup.request_engage(t + 0.3)  # the snapshot from t is now stale
    assert not res.accepted
    assert {Fault.ENCODER_STALE, Fault.GNSS_STALE} <= res.faults
    assert res.mode is R
    assert res.reasons[0].startswith("ready")


def test_engage_in_standby_waits_for_the_tick_that_says_ready() -> None:
    sup = Supervisor()
    n = round(TH.fix_debounce / DT)
    for k in range(n):  # the last tick is one period short of the debounce
        t = k * DT
        assert sup.step(healthy(t), t).faults == {Fault.FIX_UNSETTLED}
    res = sup.request_engage(n * DT)  # settled by now, but the mode is still STANDBY
    assert not res.accepted
    assert res.faults == frozenset()
    assert "wait for READY" in res.reasons[0]
    assert sup.step(healthy(n * DT), n * DT).mode is R


def test_engage_with_a_bad_time_is_rejected() -> None:
    sup, _ = ready_supervisor()
    res = sup.request_engage(math.nan)
    assert not res.accepted
    assert res.faults == {Fault.CLOCK}
    assert math.isfinite(res.at)


def test_engage_when_engaged_is_idempotent() -> None:
    sup, t = engaged_supervisor()
    res = sup.request_engage(t + 0.001)
    assert res.accepted
    assert res.transition is None
    assert sup.engaged_since is not None
    assert sup.engaged_since < t


def test_disengage_stops_commanding_and_needs_a_new_engage() -> None:
    sup, t = engaged_supervisor()
    res = sup.request_disengage(t + 0.005)
    assert res.accepted
    assert res.transition is not None
    assert (res.transition.from_mode, res.transition.to_mode) == (E, R)
    assert sup.engaged_since is None
    t += DT
    d = sup.step(healthy(t), t)
    assert (d.mode, d.command) == (R, CommandKind.DISABLED)
    assert d.transitions == (res.transition,)  # logged once, with the next decision
    for _ in range(100):
        t += DT
        assert sup.step(healthy(t), t).command is CommandKind.DISABLED


def test_disengage_with_a_bad_time_is_still_accepted() -> None:
    sup, t = engaged_supervisor()
    res = sup.request_disengage(math.inf)
    assert res.accepted
    assert res.mode is R
    assert res.transition is not None
    assert res.transition.at == t


def test_transitions_are_logged_in_order() -> None:
    sup = Supervisor()
    log: list[Transition] = []
    t = 0.0
    for k in range(150):
        t = k * DT
        log.extend(sup.step(healthy(t), t).transitions)
    sup.request_engage(t + 0.001)
    t += DT
    log.extend(sup.step(healthy(t), t).transitions)
    t += DT
    log.extend(sup.step(healthy(t, ecu_override=True), t).transitions)
    for _ in range(60):
        t += DT
        log.extend(sup.step(healthy(t), t).transitions)
    summary = [(tr.from_mode, tr.to_mode, tr.event) for tr in log]
    assert summary == [
        (S, R, Event.HEALTHY),
        (R, E, Event.ENGAGE),
        (E, F, Event.UNHEALTHY),
        (F, R, Event.HEALTHY),
    ]
    assert log[0].at == pytest.approx(TH.fix_debounce)
    assert log[1].reason == "operator engage request"
    assert log[2].faults == {Fault.ECU_OVERRIDE}
    assert log[3].at - log[2].at == pytest.approx(TH.fault_hold, abs=DT + 1e-9)
    assert all(a.at <= b.at for a, b in itertools.pairwise(log))


# -- the clock --------------------------------------------------------------------------------


def test_time_going_backwards_is_a_clock_fault() -> None:
    sup, t = engaged_supervisor()
    d = sup.step(healthy(t - 0.1), t - 0.1)
    assert (d.mode, d.command) == (F, CommandKind.DISABLED)
    assert Fault.CLOCK in d.faults
    assert d.at == t  # evaluated at the last good time
    d = sup.step(healthy(t), t)  # back on track
    assert Fault.CLOCK not in d.faults


def test_non_finite_time_is_a_clock_fault() -> None:
    sup, t = engaged_supervisor()
    for bad in (math.nan, math.inf, -math.inf):
        d = sup.step(healthy(t), bad)
        assert Fault.CLOCK in d.faults
        assert d.command is CommandKind.DISABLED
        assert math.isfinite(d.at)
    sup2 = Supervisor()
    d = sup2.step(healthy(0.0), math.nan)
    assert Fault.CLOCK in d.faults
    assert d.at == 0.0


# -- thresholds, names, descriptions ----------------------------------------------------------

NUMERIC_FIELDS = [f.name for f in fields(SupervisorThresholds) if f.name != "fix_qualities"]


@pytest.mark.parametrize("name", NUMERIC_FIELDS)
@pytest.mark.parametrize(
    "bad", [0.0, -1.0, math.nan, math.inf, -math.inf, "0.1", True, None], ids=repr
)
def test_thresholds_validation_names_the_field(name: str, bad: Any) -> None:
    with pytest.raises(ConfigError) as info:
        SupervisorThresholds(**{name: bad})
    assert info.value.key == name
    assert str(info.value).startswith(f"{name}: ")
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    "bad",
    [frozenset(), {6}, {7}, {8}, {0}, {3}, {4, 6}, "4", 4, {True}, {4.0}, None],
    ids=repr,
)
def test_fix_qualities_validation(bad: Any) -> None:
    with pytest.raises(ConfigError) as info:
        SupervisorThresholds(fix_qualities=bad)
    assert info.value.key == "fix_qualities"


def test_thresholds_defaults_and_normalisation() -> None:
    assert TH.gnss_max_age == pytest.approx(0.25)
    assert TH.fix_qualities == {4}
    th = SupervisorThresholds(fix_qualities=[4, 5], fault_hold=2)  # type: ignore[arg-type]  # a list, normalised
    assert th.fix_qualities == frozenset({4, 5})
    assert isinstance(th.fault_hold, float)
    with pytest.raises(AttributeError):
        th.fault_hold = 3.0  # type: ignore[misc]  # frozen on purpose


STABLE_FAULT_NAMES = {
    "clock",
    "gnss_stale",
    "fix_quality",
    "fix_unsettled",
    "heading_stale",
    "heading_uncertain",
    "position_jump",
    "encoder_stale",
    "encoder_invalid",
    "speed_stale",
    "ecu_stale",
    "ecu_override",
    "ecu_fault",
    "autosteer_unavailable",
    "can_state_unknown",
    "can_error_passive",
    "can_bus_off",
    "can_send_failed",
    "no_path",
    "path_before_start",
    "path_after_end",
    "off_path",
    "tool_deviation",
    "h5_violated",
    "law_cannot_command",
}


def test_fault_names_are_stable_snake_case_with_descriptions() -> None:
    assert {f.value for f in Fault} == STABLE_FAULT_NAMES
    for fault in Fault:
        assert re.fullmatch(r"[a-z][a-z0-9]*(_[a-z0-9]+)*", fault.value)
        assert fault.value == fault.name.lower()
        assert fault.description
        assert "\n" not in fault.description
    assert len({f.description for f in Fault}) == len(Fault)


def test_describe_faults_orders_and_adds_the_law_reason() -> None:
    lines = describe_faults(frozenset({Fault.LAW_CANNOT_COMMAND, Fault.CLOCK}), "v-zero")
    assert lines == (
        f"clock: {Fault.CLOCK.description}",
        f"law_cannot_command: {Fault.LAW_CANNOT_COMMAND.description} (v-zero)",
    )
    assert describe_faults(frozenset()) == ()


# -- properties over random histories ---------------------------------------------------------

AGES = st.sampled_from([None, 0.0, 0.01, 0.04, 0.06, 0.15, 0.21, 0.26, 0.31, 1.0, -0.1, math.nan])
OPTIONAL_OVERRIDES: dict[str, st.SearchStrategy[Any]] = {
    "gnss_at": AGES,
    "heading_at": AGES,
    "encoder_at": AGES,
    "speed_at": AGES,
    "ecu_at": AGES,
    "can_send_failed_at": AGES,
    "fix_quality": st.sampled_from([None, 0, 1, 2, 4, 5, 6, 8]),
    "encoder_valid": st.booleans(),
    "speed_from_can": st.booleans(),
    "autosteer_available": st.booleans(),
    "ecu_override": st.booleans(),
    "ecu_fault": st.booleans(),
    "can_state": st.sampled_from([None, "stopped", *BusState]),
    "path_loaded": st.booleans(),
    "path_status": st.sampled_from([None, *MatchStatus]),
    "lateral": st.sampled_from([None, 0.0, 0.9, -1.1, math.nan]),
    "tool_lateral": st.sampled_from([None, 0.0, 0.45, -0.55, math.inf]),
    "law_cannot_command": st.sampled_from([None, "alpha-singular"]),
    "law_speed_too_low": st.booleans(),
    "h5_ok": st.booleans(),
}
TIME_FIELDS = {"gnss_at", "heading_at", "encoder_at", "speed_at", "ecu_at", "can_send_failed_at"}
STEP_DT = st.sampled_from(
    [0.02, 0.02, 0.02, 0.02, 0.0, 0.01, 0.05, 0.1, 0.3, 1.0, 1.2, 2.5, -0.05, math.nan]
)
ONE_OVERRIDE = st.sampled_from(sorted(OPTIONAL_OVERRIDES)).flatmap(
    lambda key: OPTIONAL_OVERRIDES[key].map(lambda value: {key: value})
)
# Mostly healthy ticks, so that histories do reach READY, ENGAGED and back.
STEP_INPUTS = st.one_of(
    st.just({}),
    st.just({}),
    st.just({}),
    ONE_OVERRIDE,
    st.lists(ONE_OVERRIDE, min_size=2, max_size=4).map(
        lambda parts: {k: v for part in parts for k, v in part.items()}
    ),
)
ACTIONS = st.lists(
    st.one_of(
        st.tuples(st.just("step"), STEP_DT, STEP_INPUTS),
        st.tuples(st.just("step"), STEP_DT, STEP_INPUTS),
        st.tuples(st.just("step"), STEP_DT, STEP_INPUTS),
        st.tuples(st.just("engage"), st.sampled_from([0.0, 0.005, 0.3]), st.just({})),
        st.tuples(st.just("disengage"), st.sampled_from([0.0, 0.005]), st.just({})),
    ),
    max_size=80,
)


def _inputs(now: float, overrides: dict[str, Any]) -> SupervisorInputs:
    resolved = {}
    for key, value in overrides.items():
        if key in TIME_FIELDS:
            resolved[key] = None if value is None else now - value
        else:
            resolved[key] = value
    return healthy(now, **resolved)


def _stale(at: float | None, now: float, max_age: float) -> bool:
    """Independent oracle: missing, unreadable, too old or too far ahead."""
    if at is None or math.isnan(at):
        return True
    return now - at > max_age or at - now > TH.future_tolerance


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(start_ready=st.booleans(), actions=ACTIONS)
def test_random_histories_keep_the_safety_invariants(
    start_ready: bool,
    actions: list[tuple[str, float, dict[str, Any]]],
) -> None:
    sup = Supervisor()
    clock = 0.0
    if start_ready:  # a settled fix first, so that more histories reach ENGAGED
        actions = [("step", 0.0, {}), ("step", TH.fix_debounce, {}), *actions]
    armed = False  # an accepted engage since the last fault/disengage
    mode = S  # as answered by the last request or step
    logged = S  # as seen through the transition log
    last_fault_entry: float | None = None
    for kind, dt, overrides in actions:
        now = clock + dt
        if math.isfinite(now):
            clock = now
        if kind == "engage":
            res = sup.request_engage(now)
            assert math.isfinite(res.at)
            if res.accepted:
                assert mode in (R, E)
                assert res.mode is E
                armed = True
            else:
                assert res.reasons
                assert res.mode is mode
            mode = res.mode
            continue
        if kind == "disengage":
            res = sup.request_disengage(now)
            assert res.accepted
            assert res.mode is not E
            armed = False
            mode = res.mode
            continue
        inputs = _inputs(now, overrides)
        d = sup.step(inputs, now)
        assert math.isfinite(d.at)
        assert d.mode is sup.mode
        # The log is a consistent chain that follows the table.
        for tr in d.transitions:
            assert tr.from_mode is logged
            assert TRANSITIONS[(tr.from_mode, tr.event)] is tr.to_mode
            assert tr.to_mode is not tr.from_mode
            if tr.to_mode is E:
                assert tr.event is Event.ENGAGE
            if tr.to_mode is F:
                armed = False
                last_fault_entry = tr.at
            if tr.from_mode is F:
                assert last_fault_entry is not None
                assert tr.at - last_fault_entry >= TH.fault_hold
            logged = tr.to_mode
        assert logged is d.mode
        mode = d.mode
        if d.mode is E:
            assert armed
        if d.command is not CommandKind.DISABLED:
            assert d.mode is E
            assert not d.faults
        assert (d.hold_since is not None) is (d.command is CommandKind.HOLD)
        if d.faults:
            assert d.command is CommandKind.DISABLED
            assert d.mode in (S, F)
        if d.mode is R:
            assert not d.faults
        # Stale inputs are always seen on the tick itself (bounded time to the safe state).
        if math.isfinite(now) and Fault.CLOCK not in d.faults:
            t = d.at
            for field, max_age, fault in (
                ("gnss_at", TH.gnss_max_age, Fault.GNSS_STALE),
                ("heading_at", TH.heading_max_age, Fault.HEADING_STALE),
                ("encoder_at", TH.encoder_max_age, Fault.ENCODER_STALE),
                ("ecu_at", TH.ecu_max_age, Fault.ECU_STALE),
            ):
                if _stale(getattr(inputs, field), t, max_age):
                    assert fault in d.faults, field
            if inputs.speed_from_can and _stale(inputs.speed_at, t, TH.speed_max_age):
                assert Fault.SPEED_STALE in d.faults


# -- root causes and symptoms (SYMPTOMS, root_faults) -----------------------------------------


def test_the_causal_table_places_every_fault() -> None:
    """Completeness: every fault has a row (a new one must be placed in the causal order), the
    rows name faults only, no fault brings itself about, and the order is acyclic."""
    assert isinstance(SYMPTOMS, MappingProxyType)
    assert set(SYMPTOMS) == set(Fault)
    for fault, symptoms in SYMPTOMS.items():
        assert isinstance(symptoms, frozenset)
        assert symptoms <= set(Fault)
        assert fault not in IMPLIED[fault], f"{fault.value} is in a cycle"
        assert symptoms <= IMPLIED[fault]
        for symptom in symptoms:
            assert IMPLIED[symptom] <= IMPLIED[fault]  # closure is transitive


def test_the_causal_table_is_the_one_in_the_docstring() -> None:
    """The module docstring's table lists exactly the non-empty rows."""
    import implementd.core.supervisor as module

    doc = module.__doc__ or ""
    listed: dict[str, set[str]] = {}
    for line in doc.splitlines():
        match = re.match(r"^\s{8}([a-z0-9_]+)\s+->\s+(.*)$", line)
        if match:
            names = re.sub(r"\(.*\)", "", match.group(2))
            listed[match.group(1)] = {n.strip() for n in names.split(",") if n.strip()}
    expected = {f.value: {s.value for s in v} for f, v in SYMPTOMS.items() if v}
    assert listed == expected


def test_missing_pose_causes_are_roots_and_their_symptoms_are_not() -> None:
    pose = frozenset({Fault.OFF_PATH, Fault.TOOL_DEVIATION})
    for cause in (Fault.POSITION_JUMP, Fault.ENCODER_STALE, Fault.ENCODER_INVALID):
        faults = pose | {cause}
        assert root_faults(faults) == {cause}
        assert first_root(faults) is cause
    # the first root, not the first fault in enumeration order: bus-off silences the encoder
    bus_off = frozenset({Fault.ENCODER_STALE, Fault.CAN_BUS_OFF, Fault.ECU_STALE}) | pose
    assert root_faults(bus_off) == {Fault.CAN_BUS_OFF}
    assert first_root(bus_off) is Fault.CAN_BUS_OFF
    # independent causes are all roots
    both = frozenset({Fault.GNSS_STALE, Fault.HEADING_STALE, Fault.FIX_UNSETTLED}) | pose
    assert root_faults(both) == {Fault.GNSS_STALE, Fault.HEADING_STALE}
    assert root_faults(pose) == {Fault.OFF_PATH}
    assert first_root(frozenset()) is None


@given(st.frozensets(st.sampled_from(list(Fault))))
def test_roots_and_symptoms_partition_the_faults(faults: frozenset[Fault]) -> None:
    roots = root_faults(faults)
    assert roots <= faults
    assert bool(roots) == bool(faults)  # acyclic: a non-empty set has a root
    for fault in faults - roots:  # each symptom is brought about by a root present
        assert any(fault in IMPLIED[root] for root in roots)
    for root in roots:
        assert not any(root in IMPLIED[other] for other in faults)
    first = first_root(faults)
    assert first is None if not faults else first in roots


def test_a_transition_reason_names_roots_apart_from_symptoms() -> None:
    sup, t = engaged_supervisor()
    t += DT
    d = sup.step(healthy(t, position_jump=True, lateral=None, tool_lateral=None), t)
    assert d.mode is F
    assert d.faults == {Fault.POSITION_JUMP, Fault.OFF_PATH, Fault.TOOL_DEVIATION}
    assert d.roots == {Fault.POSITION_JUMP}
    (tr,) = d.transitions
    assert tr.roots == {Fault.POSITION_JUMP}
    assert tr.reason == "fault condition: position_jump (symptoms: off_path, tool_deviation)"
