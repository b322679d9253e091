"""The daemon's refusals of predictive / mpc / optimal, of settings whose closed loop with Ts
kept is unstable or under-damped, and the H5 policy: configuration, scenarios, control socket."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path as FilePath
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from implementd.core.connection import Connection
from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import BacksteppingGains, ClassicalGains, Gains, LawName
from implementd.core.mpc import MPC_SOLVE_P99_S
from implementd.core.selection import (
    H5_LAWS,
    Tightest,
    check_law,
    h5_policy,
    law_refusal,
    refusals,
)
from implementd.core.stability import analyse, settling_distance
from implementd.errors import ConfigError, UnstableSettingsError
from implementd.formats.config import DaemonConfig, parse_config
from implementd.formats.tomlread import Table
from implementd.io.dbc_file import load_protocol
from implementd.protocol.can import DbcVehicle
from implementd.protocol.control import ControlHandler


def test_config_refuses_optimal_naming_the_key(
    make_daemon_config: Callable[..., DaemonConfig],
) -> None:
    with pytest.raises(ConfigError, match=r"control\.law.*offline limit"):
        make_daemon_config(law="optimal")


def test_config_accepts_predictive_for_the_paper_implement(
    make_daemon_config: Callable[..., DaemonConfig],
) -> None:
    assert make_daemon_config(law="predictive").control.law is LawName.PREDICTIVE


def test_mpc_refused_when_the_bench_figure_misses_the_budget(
    make_daemon_config: Callable[..., DaemonConfig],
) -> None:
    fits_at = 0.5 / MPC_SOLVE_P99_S  # the highest rate whose budget holds the measured p99
    if fits_at < 10.0:  # below the config's lowest rate: refused at every rate
        with pytest.raises(ConfigError, match=r"control\.law.*tick budget"):
            make_daemon_config(law="mpc", rate=10.0)
    with pytest.raises(ConfigError, match=r"control\.law.*tick budget at 100 Hz"):
        make_daemon_config(law="mpc", rate=100.0)
    assert (
        law_refusal(LawName.MPC, ImplementGeometry(-2.5, -0.5), 100.0, mpc_solve_p99=1e-3) is None
    )


def test_predictive_unstable_geometry_refused_with_the_limit() -> None:
    reason = law_refusal(LawName.PREDICTIVE, ImplementGeometry(-3.0, -0.5), 50.0)
    assert reason is not None
    assert "needs horizon >= 8.5 m" in reason


def immediate_reply(handler: ControlHandler, line: bytes) -> dict[str, Any]:
    """The reply to a request that needs no effect (a law switch is answered at once)."""
    raw = handler.handle_line(line, 0.0)
    assert isinstance(raw, bytes)
    reply: dict[str, Any] = json.loads(raw)
    return reply


def test_control_socket_refuses_optimal_and_mpc(daemon_config: DaemonConfig) -> None:
    core = Connection(daemon_config, DbcVehicle(load_protocol(daemon_config.can.dbc)), None)
    handler = ControlHandler(core, {}, state_file=None, control_rate=100.0)
    reply = immediate_reply(handler, b'{"cmd":"law","law":"optimal"}')
    assert not reply["ok"]
    assert "offline limit" in reply["error"]["message"]
    reply = immediate_reply(handler, b'{"cmd":"law","law":"mpc"}')
    assert not reply["ok"]
    assert "tick budget" in reply["error"]["message"]
    reply = immediate_reply(handler, b'{"cmd":"law","law":"predictive"}')
    assert reply["ok"], reply
    assert core.settings.law is LawName.PREDICTIVE


# -- issue 10: every entry point decides by the same Ts-aware verdict (core.selection) ----------

MODELLED = (LawName.CLASSICAL, LawName.DESIRED_DEVIATION, LawName.LINE_SHIFT, LawName.BACKSTEPPING)
SETTINGS = {
    "law": st.sampled_from(MODELLED),
    "ts": st.floats(-8.0, 8.0),
    "k_y": st.floats(0.01, 2.0),
    "k_theta": st.floats(0.05, 5.0),
    "kp": st.floats(0.01, 5.0),
    "kd": st.floats(0.01, 5.0),
    "min_damping": st.sampled_from([0.0, 0.2, 0.5]),
}


def _gains(k_y: float, k_theta: float, kp: float, kd: float) -> Gains:
    return Gains(ClassicalGains(kp=kp, kd=kd), BacksteppingGains(k_y=k_y, k_theta=k_theta))


def _config_accepts(tables: dict[str, dict[str, Any]]) -> bool:
    root = Table(tables, "")
    try:
        parse_config(root, FilePath("/nonexistent"))
    except UnstableSettingsError:
        return False
    root.finish()
    return True


@settings(max_examples=300, deadline=None)
@given(**SETTINGS)
def test_config_and_scenario_accept_exactly_what_the_characteristic_accepts(
    law: LawName, ts: float, k_y: float, k_theta: float, kp: float, kd: float, min_damping: float
) -> None:
    gains = _gains(k_y, k_theta, kp, kd)
    implement = ImplementGeometry(ts, 0.0)
    verdict = analyse(law, gains, implement).acceptable(min_damping)
    control: dict[str, Any] = {"law": law.value, "k_y": k_y, "k_theta": k_theta, "kp": kp}
    control.update(kd=kd, min_damping=min_damping)
    tables = {"control": control, "implement": {"ts": ts, "ty": 0.0}}
    assert _config_accepts(tables) is verdict
    if verdict:
        check_law(law, gains, implement, 50.0, min_damping=min_damping)
    else:
        with pytest.raises(UnstableSettingsError) as caught:
            check_law(law, gains, implement, 50.0, min_damping=min_damping)
        refusal = caught.value
        assert refusal.key in ("control.k_y", "control.kd")
        if law is LawName.BACKSTEPPING:
            assert f"with Ts {ts:g} m" in refusal.reason
        if refusal.limit is not None:  # the limit it names is itself accepted (same verdict)
            at_limit = (
                _gains(refusal.limit, k_theta, kp, kd)
                if law is LawName.BACKSTEPPING
                else _gains(k_y, k_theta, kp, refusal.limit)
            )
            check_law(law, at_limit, implement, 50.0, min_damping=min_damping)
    # the backstepping boundary in closed form at the kinematic limit: k_y < -1/Ts
    if law is LawName.BACKSTEPPING and ts < 0.0 and abs(k_y * ts + 1.0) > 1e-6:
        assert analyse(law, gains, implement).stable is (k_y * -ts < 1.0)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(**SETTINGS)
def test_the_control_socket_installs_exactly_what_the_characteristic_accepts(
    daemon_config: DaemonConfig,
    law: LawName,
    ts: float,
    k_y: float,
    k_theta: float,
    kp: float,
    kd: float,
    min_damping: float,
) -> None:
    config = replace(daemon_config, control=replace(daemon_config.control, min_damping=min_damping))
    core = Connection(config, DbcVehicle(load_protocol(config.can.dbc)), None)
    handler = ControlHandler(core, {}, state_file=None)
    implement = ImplementGeometry(ts, 0.0)
    core.apply_settings(replace(core.settings, law=law, implement=implement))
    before = core.settings
    request = {"cmd": "gains", "k_y": k_y, "k_theta": k_theta, "kp": kp, "kd": kd}
    reply = immediate_reply(handler, json.dumps(request).encode())
    gains = _gains(k_y, k_theta, kp, kd)
    verdict = analyse(law, gains, implement).acceptable(min_damping)
    assert reply["ok"] is verdict, reply
    if verdict:
        assert core.settings.gains == gains
        expected = settling_distance(law, gains, implement)  # the Ts-aware prediction
        assert reply["settling_distance"]["new"] == pytest.approx(expected, abs=1e-9)
    else:
        assert reply["error"]["code"] == "unstable"
        assert core.settings is before


@settings(max_examples=300, deadline=None)
@given(
    law=st.sampled_from(list(LawName)),
    ts=st.floats(-10.0, 10.0),
    ty=st.floats(-5.0, 5.0),
    radius=st.floats(0.5, 50.0),
    s=st.floats(0.0, 1000.0),
)
def test_h5_policy_refuses_only_the_laws_that_use_t(
    law: LawName, ts: float, ty: float, radius: float, s: float
) -> None:
    implement = ImplementGeometry(ts, ty, "x")
    curvature = 1.0 / radius
    policy = h5_policy(law, implement, Tightest(curvature, s))
    reach = math.hypot(ts, ty)
    radius = 1.0 / curvature  # what the path's largest |c| gives, rounding included
    assert policy.holds is (reach < radius)
    assert policy.needed is (law in H5_LAWS)
    assert policy.ok is (reach < radius or law in (LawName.CLASSICAL, LawName.LINE_SHIFT))
    assert f"{reach:.3f} m" in policy.message
    assert f"at s = {s:.2f} m" in policy.message
    if not policy.holds:
        assert "desired-deviation, backstepping, predictive, mpc cannot run" in policy.message


@settings(max_examples=300, deadline=None)
@given(**SETTINGS, radius=st.floats(0.5, 50.0))
def test_refusals_name_every_reason_the_loop_and_h5_give(
    law: LawName,
    ts: float,
    k_y: float,
    k_theta: float,
    kp: float,
    kd: float,
    min_damping: float,
    radius: float,
) -> None:
    """Not the first reason only: the loop's refusal (check_law) and H5's (h5_policy), in that
    order, each exactly when its own verdict refuses; no path, no H5 reason."""
    gains = _gains(k_y, k_theta, kp, kd)
    implement = ImplementGeometry(ts, -0.5, "x")
    turn = Tightest(1.0 / radius, 12.0)
    found = refusals(law, gains, implement, 50.0, turn, min_damping=min_damping)
    loop_ok = analyse(law, gains, implement).acceptable(min_damping)
    h5 = h5_policy(law, implement, turn)
    expected = (["control"] if not loop_ok else []) + (["path"] if not h5.ok else [])
    assert [r.key.partition(".")[0] for r in found] == expected
    if not h5.ok:
        assert found[-1].describe() == f"path: law {law.value} needs H5: {h5.message}"
    no_path = refusals(law, gains, implement, 50.0, None, min_damping=min_damping)
    assert [r.key.partition(".")[0] for r in no_path] == expected[: 1 - loop_ok]


def test_refusals_of_backstepping_far_behind_on_an_r8_curve_are_two() -> None:
    """The review's case in closed form: Ts -12 m, k_y 0.21 > -1/Ts = 0.083 /m (unstable) and
    the reach sqrt(144 + 0.25) = 12.01 m >= 8 m (H5)."""
    gains = _gains(0.21, 0.63, 0.5, 1.0)
    found = refusals(
        LawName.BACKSTEPPING, gains, ImplementGeometry(-12.0, -0.5, "x"), 50.0, Tightest(1 / 8, 5)
    )
    assert [r.key for r in found] == ["control.k_y", "path"]
    assert "unstable, backstepping needs k_y < 0.08 /m" in found[0].reason
    assert "sqrt(Ts^2 + Ty^2) = 12.010 m >= smallest path radius 1/|c| = 8.000 m" in found[1].reason
