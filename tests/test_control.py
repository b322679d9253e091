"""Control-socket requests against a real Connection fed with real NMEA bytes and CAN frames."""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path as FilePath
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from implementd.core.connection import Connection
from implementd.core.estimation import Pose2D
from implementd.core.geodesy import Datum
from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import LawName
from implementd.core.path import Path
from implementd.core.stability import settling_distance
from implementd.core.supervisor import Mode
from implementd.errors import PathError
from implementd.formats.config import DaemonConfig, load_config
from implementd.formats.presets import load_presets
from implementd.io.dbc_file import load_protocol
from implementd.io.effects import EffectRunner
from implementd.io.files import load_path, load_path_and_digest
from implementd.io.state_file import StateStore
from implementd.protocol.can import (
    CanProtocol,
    DbcVehicle,
    MessageKind,
)
from implementd.protocol.control import (
    MAX_LINE_BYTES,
    ControlHandler,
    EffectFailed,
    ErrorCode,
    LoadPath,
    PathLoaded,
    Pending,
    PersistState,
    RestoreOutcome,
    StateSaved,
)
from implementd.sim.peer import PeerSettings, VehicleSide

REPO = FilePath(__file__).resolve().parents[1]
DATUM = Datum(45.7597, 3.1106, 400.0)
PERIOD = 0.02
SPEED = 0.75
PRESETS = load_presets(REPO / "config" / "implements")
CODES = {code.value for code in ErrorCode}


def make_config(tmp_path: FilePath) -> DaemonConfig:
    file = tmp_path / "implementd.toml"
    file.write_text(
        f"""
[gnss]
port = "/dev/null"
[can]
interface = "virtual"
channel = "unused"
dbc = "{REPO / "dbc" / "implementd.dbc"}"
[vehicle]
wheelbase = 1.2
antenna = [0.6, 0.0, 1.5]
[control]
law = "backstepping"
[supervisor]
fix_debounce = 0.2
"""
    )
    return load_config(file)


def straight_path(name: str = "straight") -> Path:
    xs = np.linspace(0.0, 200.0, 401)
    return Path.from_enu(
        np.column_stack([xs, np.zeros_like(xs)]), datum=DATUM, smoothing_length=0.0, name=name
    )


def curved_path(radius: float) -> Path:
    """60 m east, then a left quarter circle of ``radius``, then 30 m north."""
    straight = np.column_stack([np.linspace(0.0, 60.0, 121), np.zeros(121)])
    angles = np.linspace(0.0, math.pi / 2, 200)[1:]
    arc = np.column_stack([60.0 + radius * np.sin(angles), radius * (1.0 - np.cos(angles))])
    top = np.column_stack([np.full(60, 60.0 + radius), radius + np.linspace(0.5, 30.0, 60)])
    return Path.from_enu(
        np.vstack([straight, arc, top]), datum=DATUM, smoothing_length=0.0, name="curve"
    )


def answer(handler: ControlHandler, line: bytes, now: float, runner: EffectRunner) -> bytes:
    """The reply to one line, carrying out its effects (if any) inline with the real runner."""
    reply = handler.handle_line(line, now)
    while isinstance(reply, Pending):
        reply = handler.complete(reply, runner.execute(reply.effect), now)
    return reply


def replied(reply: bytes | Pending) -> bytes:
    """A reply that needs no further effect (no state file: nothing more to save)."""
    assert isinstance(reply, bytes), reply
    return reply


class World:
    """A vehicle near an east-bound straight, speaking real NMEA and CAN to a Connection."""

    def __init__(
        self,
        tmp_path: FilePath,
        *,
        lateral: float = 0.0,
        yaw: float = 0.0,
        path: Path | None = None,
        state_store: StateStore | None = None,
        paths: dict[str, Path] | None = None,
    ) -> None:
        self.config = make_config(tmp_path)
        self.protocol: CanProtocol = load_protocol(self.config.can.dbc)
        self.core = Connection(self.config, DbcVehicle(self.protocol), path or straight_path())
        self.pose = Pose2D(10.0, lateral, yaw)
        self.side = VehicleSide(
            self.protocol,
            PeerSettings(
                datum=DATUM,
                antenna=self.config.vehicle.antenna,
                gnss_rate=10.0,
                encoder_rate=50.0,
                speed_rate=50.0,
                ecu_rate=50.0,
            ),
        )
        self.paths = paths if paths is not None else {}
        self.store = state_store
        self.handler = ControlHandler(
            self.core, PRESETS, state_file=str(state_store.path) if state_store else None
        )
        self.loader: Callable[[str], Path | tuple[Path, str]] = self.from_paths
        self.runner = EffectRunner(
            load_path=lambda file: self.loader(file), state_store=state_store
        )
        self.now = 0.0
        self.next_id = 0

    def from_paths(self, file: str) -> Path:
        if file in self.paths:
            return self.paths[file]
        raise PathError(f"{file}: no such test path")

    def frame(self, msg: can.Message, now: float) -> None:
        self.core.on_can_frame(msg, now)

    def run(self, duration: float) -> None:
        """Ticks for ``duration`` s, the vehicle driving straight at SPEED along its yaw; its
        bytes and frames come from the shared vehicle side (implementd.sim.peer)."""
        for _ in range(round(duration / PERIOD)):
            now = self.now
            out = self.side.step(now, self.pose, steering_angle=0.0, speed=SPEED)
            self.core.on_gnss_bytes(out.nmea, now)
            for msg in out.messages:
                self.core.on_can_frame(msg, now)
            for msg in self.core.tick(now).frames:
                self.side.on_frame(msg, now)
            self.now += PERIOD
            yaw = self.pose.yaw
            self.pose = Pose2D(
                self.pose.x + SPEED * PERIOD * math.cos(yaw),
                self.pose.y + SPEED * PERIOD * math.sin(yaw),
                yaw,
            )

    def ask(self, **request: Any) -> dict[str, Any]:
        self.next_id += 1
        line = json.dumps({"id": self.next_id, **request}).encode() + b"\n"
        reply = self.send(line)
        assert reply["id"] == self.next_id
        return reply

    def send(self, line: bytes) -> dict[str, Any]:
        raw = answer(self.handler, line, self.now, self.runner)
        assert raw.endswith(b"\n")
        assert raw.count(b"\n") == 1
        reply: dict[str, Any] = json.loads(raw)
        return reply

    def restore(self) -> RestoreOutcome:
        """What the daemon does at start: read the state file, then restore from it."""
        store = self.store
        saved = store.load() if store is not None else None
        return self.handler.restore(saved, store.problem if store is not None else None)

    def ready(self) -> World:
        self.run(1.0)
        assert self.core.mode is Mode.READY, self.core.snapshot
        return self

    def engaged(self) -> World:
        self.ready()
        assert self.ask(cmd="engage")["ok"]
        self.run(0.2)
        assert self.core.mode is Mode.ENGAGED
        return self


def error_code(reply: dict[str, Any]) -> str:
    assert reply["ok"] is False, reply
    assert set(reply["error"]) >= {"code", "message"}
    assert reply["error"]["message"]
    code: str = reply["error"]["code"]
    return code


# --------------------------------------------------------------------------------------------
# status


def test_status_before_any_tick_has_nulls_not_nan(tmp_path: FilePath) -> None:
    world = World(tmp_path)
    reply = world.ask(cmd="status")
    assert reply["ok"]
    assert reply["cmd"] == "status"
    assert reply["mode"] == "standby"
    assert reply["faults"] == []
    assert reply["fix_quality"] is None
    assert reply["deviation"]["y"] is None
    assert reply["deviation"]["y_t"] is None
    assert reply["command"] == {
        "angle_deg": None,
        "enabled": False,
        "kind": None,
        "law_angle_deg": None,
        "measured_angle_deg": None,
        "saturated": None,
        "cannot_command": None,
    }
    assert reply["tick_age"] is None
    assert reply["path"]["name"] == "straight"
    assert reply["path"]["length"] == pytest.approx(200.0, abs=0.01)
    assert reply["path"]["min_radius"] is None  # a straight: 1/|c| is infinite
    assert reply["path"]["h5_ok"] is True


def test_status_ready_reports_deviations_command_and_settings(tmp_path: FilePath) -> None:
    th = math.radians(2.0)
    world = World(tmp_path, lateral=0.3, yaw=th).ready()
    last = world.pose  # the pose one period after the last tick (within 1 mm of it)
    world.now += 0.01
    reply = world.ask(cmd="status")
    assert reply["mode"] == "ready"
    assert reply["faults"] == []
    assert reply["fix_quality"] == 4
    dev = reply["deviation"]
    assert dev["y"] == pytest.approx(last.y, abs=2e-3)
    assert dev["theta_deg"] == pytest.approx(2.0, abs=0.05)
    # Rear weeder (Ts -2.5, Ty -0.5) on a straight: y_T = y + Ts sin(th) + Ty cos(th).
    assert dev["y_t"] == pytest.approx(last.y - 2.5 * math.sin(th) - 0.5 * math.cos(th), abs=3e-3)
    assert dev["s"] == pytest.approx(last.x, abs=0.03)
    assert dev["path_status"] == "on-path"
    assert reply["command"]["enabled"] is False
    assert reply["command"]["kind"] == "disabled"
    assert reply["command"]["measured_angle_deg"] == pytest.approx(0.0, abs=0.01)
    assert reply["law"] == "backstepping"
    assert reply["gains"] == pytest.approx(
        {"k_y": 0.21, "k_theta": 0.63, "kp": 0.63 * 0.21, "kd": 0.63}
    )
    assert reply["geometry"]["name"] == "rear-weeder"
    assert reply["geometry"]["ts"] == -2.5
    assert reply["geometry"]["ty"] == -0.5
    assert reply["path"]["s"] == dev["s"]
    assert reply["tick_age"] == pytest.approx(0.01 + PERIOD, abs=1e-9)
    assert reply["counters"]["epochs"] > 0
    assert reply["requests"]["cmd.status"] == 1


def test_status_lists_faults_with_descriptions(tmp_path: FilePath) -> None:
    world = World(tmp_path)
    world.core.tick(0.0)  # nothing received yet: GNSS, encoder, ECU... all stale
    reply = world.ask(cmd="status")
    names = [fault["name"] for fault in reply["faults"]]
    assert "gnss_stale" in names
    assert "encoder_stale" in names
    assert all(fault["description"] for fault in reply["faults"])
    assert reply["command"]["angle_deg"] == 0.0
    assert reply["command"]["kind"] == "disabled"


# --------------------------------------------------------------------------------------------
# engage / disengage


def test_engage_refused_in_standby_with_reasons(tmp_path: FilePath) -> None:
    world = World(tmp_path)
    world.core.tick(0.0)
    reply = world.ask(cmd="engage")
    assert error_code(reply) == "refused"
    details = reply["error"]["details"]
    assert details["mode"] == "standby"
    assert "gnss_stale" in details["faults"]
    assert any(line.startswith("gnss_stale") for line in details["reasons"])
    assert world.core.mode is Mode.STANDBY


def test_engage_then_disengage(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    reply = world.ask(cmd="engage")
    assert reply["ok"]
    assert reply["mode"] == "engaged"
    world.run(0.1)
    assert world.core.snapshot is not None
    assert world.core.snapshot.enabled
    reply = world.ask(cmd="disengage")
    assert reply["ok"]
    assert reply["mode"] == "ready"
    world.run(0.1)
    assert not world.core.snapshot.enabled


def test_engage_takes_no_fields(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    assert error_code(world.ask(cmd="engage", force=True)) == "bad_request"
    assert world.core.mode is Mode.READY


# --------------------------------------------------------------------------------------------
# law


def test_law_change_applies_and_says_what_it_regulates(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    reply = world.ask(cmd="law", law="classical")
    assert reply["ok"]
    assert reply["law"] == {"old": "backstepping", "new": "classical"}
    assert reply["regulates"] == "O"
    assert "-0.500 m" in reply["effect"]  # the implement stays at Ty on straights
    assert world.core.settings.law is LawName.CLASSICAL
    world.run(0.1)
    assert world.core.controller is not None
    assert world.core.controller.settings.law is LawName.CLASSICAL
    assert world.ask(cmd="law", law="backstepping")["regulates"] == "T"


def test_unknown_law_changes_nothing(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    before = world.core.settings
    reply = world.ask(cmd="law", law="pid")
    assert error_code(reply) == "unknown_law"
    assert "backstepping" in reply["error"]["message"]
    assert world.core.settings is before
    assert error_code(world.ask(cmd="law", law=3)) == "bad_request"
    assert error_code(world.ask(cmd="law")) == "bad_request"
    assert world.core.settings is before


# --------------------------------------------------------------------------------------------
# gains


def test_partial_gains_keep_the_others(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    reply = world.ask(cmd="gains", k_y=0.25)
    assert reply["ok"]
    assert reply["gains"]["old"]["k_y"] == 0.21
    assert reply["gains"]["new"] == pytest.approx(
        {"k_y": 0.25, "k_theta": 0.63, "kp": 0.63 * 0.21, "kd": 0.63}
    )
    gains = world.core.settings.gains
    assert gains.backstepping.k_y == 0.25
    assert gains.classical.kp == pytest.approx(0.1323)
    # Backstepping with Ts kept (eq. CharBS): y'' + k_theta (1 + k_y Ts) y' + k_theta k_y y = 0;
    # with the rear weeder's Ts = -2.5 m the damping is 0.41, the 5 % distance 20.6 m (laws.py
    # docstring), not the 10.4 m of the paper's Ts-free model.
    settling = reply["settling_distance"]
    assert settling["law"] == "backstepping"
    assert settling["old"] == pytest.approx(20.6, abs=0.05)
    implement = world.core.settings.implement
    assert settling["new"] == pytest.approx(
        settling_distance(LawName.BACKSTEPPING, gains, implement), abs=1e-9
    )


def test_match_classical_sets_kp_kd_from_backstepping(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    # (k_y 0.4 with Ts -2.5 m is the stability limit itself, 1 + k_y Ts = 0: refused)
    reply = world.ask(cmd="gains", k_y=0.25, k_theta=1.2, match_classical=True)
    assert reply["ok"]
    assert reply["gains"]["new"] == pytest.approx(
        {"k_y": 0.25, "k_theta": 1.2, "kp": 0.3, "kd": 1.2}
    )


@pytest.mark.parametrize(
    ("fields", "code"),
    [
        ({"k_y": 0.0}, "out_of_range"),
        ({"k_y": -0.1}, "out_of_range"),
        ({"k_theta": 10.5}, "out_of_range"),
        ({"kp": 101}, "out_of_range"),
        ({"kd": 1e400}, "out_of_range"),  # json.dumps writes Infinity... see below
        ({"k_y": 10**400}, "out_of_range"),
        ({"k_y": True}, "bad_request"),
        ({"k_y": "0.3"}, "bad_request"),
        ({"k_y": None}, "bad_request"),
        ({}, "bad_request"),
        ({"match_classical": "yes"}, "bad_request"),
        ({"kp": 0.2, "match_classical": True}, "bad_request"),
        ({"k_y": 0.3, "gain": 1.0}, "bad_request"),
        ({"k_y": 0.3, "kd": 0.0}, "out_of_range"),  # one bad value: none applied
    ],
)
def test_bad_gains_change_nothing(tmp_path: FilePath, fields: dict[str, Any], code: str) -> None:
    world = World(tmp_path).ready()
    before = world.core.settings
    body = {"id": 7, "cmd": "gains", **fields}
    if any(isinstance(v, float) and math.isinf(v) for v in fields.values()):
        line = json.dumps(body).replace("Infinity", "1e400").encode()  # valid JSON, parses to inf
    else:
        line = json.dumps(body).encode()
    reply = world.send(line)
    assert error_code(reply) == code
    assert reply["id"] == 7
    assert reply["cmd"] == "gains"
    assert world.core.settings is before


# --------------------------------------------------------------------------------------------
# geometry


def tool_lateral_straight(y: float, theta: float, ts: float, ty: float) -> float:
    """T's lateral offset from an east-bound straight: the y of O + R(theta) (Ts, Ty)."""
    return y + ts * math.sin(theta) + ty * math.cos(theta)


def test_geometry_preview_gives_old_and_new_tool_error(tmp_path: FilePath) -> None:
    yaw = math.radians(3.0)
    world = World(tmp_path, lateral=0.3, yaw=yaw).ready()
    reply = world.ask(cmd="geometry", preset="front-hoe")
    assert reply["ok"], reply
    assert reply["geometry"]["old"]["name"] == "rear-weeder"
    assert reply["geometry"]["new"] == {
        "name": "front-hoe",
        "description": PRESETS["front-hoe"].description,
        "ts": 1.8,
        "ty": 0.0,
        "reach": 1.8,
    }
    tool = reply["tool_error"]
    y = world.pose.y  # within 1 mm of the last tick's
    assert tool["y"] == pytest.approx(y, abs=2e-3)
    assert tool["theta_deg"] == pytest.approx(3.0, abs=0.05)
    assert tool["c"] == pytest.approx(0.0, abs=1e-9)
    assert tool["y_t_old"] == pytest.approx(tool_lateral_straight(y, yaw, -2.5, -0.5), abs=3e-3)
    assert tool["y_t_new"] == pytest.approx(tool_lateral_straight(y, yaw, 1.8, 0.0), abs=3e-3)
    assert tool["change"] == pytest.approx(tool["y_t_new"] - tool["y_t_old"], abs=1e-12)
    assert tool["limit"] == 0.5
    assert tool["effect"].startswith("not engaged")
    assert reply["h5"]["ok"] is True
    assert world.core.settings.implement == PRESETS["front-hoe"]
    # The next tick's y_T is the previewed one (O moved 15 mm meanwhile).
    world.run(PERIOD)
    result = world.core.snapshot
    assert result is not None
    moved = SPEED * PERIOD * math.sin(yaw)
    assert result.tool_lateral == pytest.approx(tool["y_t_new"] + moved, abs=1e-3)


def test_explicit_geometry_with_name_and_description(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    reply = world.ask(cmd="geometry", ts=-1.0, ty=0.75, name="my-hoe", description="trial")
    assert reply["ok"]
    assert world.core.settings.implement == ImplementGeometry(-1.0, 0.75, "my-hoe", "trial")
    reply = world.ask(cmd="geometry", ts=0, ty=0)  # integers are numbers too
    assert reply["ok"]
    assert reply["geometry"]["new"]["name"] == "custom"


@pytest.mark.parametrize(
    ("fields", "code"),
    [
        ({"ts": 25.0, "ty": 0.0}, "out_of_range"),
        ({"ts": -1.0, "ty": -20.5}, "out_of_range"),
        ({"ts": -1.0}, "bad_request"),
        ({"ty": -1.0}, "bad_request"),
        ({}, "bad_request"),
        ({"ts": "1", "ty": 0.0}, "bad_request"),
        ({"ts": [1.0], "ty": 0.0}, "bad_request"),
        ({"ts": 1.0, "ty": 0.0, "name": "Bad Name"}, "bad_request"),
        ({"ts": 1.0, "ty": 0.0, "description": "x" * 201}, "bad_request"),
        ({"ts": 1.0, "ty": 0.0, "tz": 0.0}, "bad_request"),
        ({"preset": "rear-weeder", "ts": 1.0}, "bad_request"),
        ({"preset": "plough"}, "unknown_preset"),
        ({"preset": 5}, "bad_request"),
    ],
)
def test_bad_geometry_changes_nothing(
    tmp_path: FilePath, fields: dict[str, Any], code: str
) -> None:
    world = World(tmp_path).ready()
    before = world.core.settings
    reply = world.ask(cmd="geometry", **fields)
    assert error_code(reply) == code
    assert world.core.settings is before
    if code == "unknown_preset":
        assert "rear-weeder" in reply["error"]["message"]  # lists the known ones


def test_h5_violation_is_rejected_and_changes_nothing(tmp_path: FilePath) -> None:
    world = World(tmp_path, path=curved_path(4.0))
    assert world.core.controller is not None
    max_c = world.core.controller.path.max_abs_curvature
    assert max_c == pytest.approx(0.25, rel=0.05)
    before = world.core.settings
    reply = world.ask(cmd="geometry", ts=-4.5, ty=0.0)
    assert error_code(reply) == "h5_violated"
    assert reply["error"]["details"]["reach"] == pytest.approx(4.5)
    assert reply["error"]["details"]["min_radius"] == pytest.approx(1.0 / max_c)
    assert "H5 violated" in reply["error"]["message"]
    assert world.core.settings is before
    assert world.core.controller is not None
    assert world.core.controller.settings is before
    assert "at s = " in reply["error"]["message"]  # where the path turns tightest
    # Just inside the smallest radius is fine (sideways: Ts = -3.95 m would make backstepping
    # with k_y 0.21 unstable, 1 + k_y Ts = 0.17, which is refused on its own).
    reply = world.ask(cmd="geometry", ts=0.0, ty=-(1.0 / max_c) + 0.05)
    assert reply["ok"]
    assert reply["h5"]["ok"] is True


def test_geometry_without_a_path_skips_h5(tmp_path: FilePath) -> None:
    config = make_config(tmp_path)
    core = Connection(config, DbcVehicle(load_protocol(config.can.dbc)), None)
    handler = ControlHandler(core, PRESETS, state_file=None)
    # (a front implement: Ts = -15 m would make backstepping unstable, refused on its own)
    raw = handler.handle_line(b'{"cmd":"geometry","ts":15,"ty":3}', 0.0)
    assert isinstance(raw, bytes)  # no state file: nothing to persist, no effect
    reply = json.loads(raw)
    assert reply["ok"]
    assert reply["h5"] is None
    assert reply["tool_error"] is None
    assert reply["persisted"] is False
    raw = handler.handle_line(b'{"cmd":"status"}', 0.0)
    assert isinstance(raw, bytes)
    status = json.loads(raw)
    assert status["path"] is None


def test_change_while_engaged_is_allowed_and_explained(tmp_path: FilePath) -> None:
    world = World(tmp_path, lateral=0.4).engaged()
    reply = world.ask(cmd="geometry", preset="inter-row-hoe")
    assert reply["ok"], reply
    tool = reply["tool_error"]
    assert tool["y_t_old"] == pytest.approx(0.4 - 0.5, abs=3e-3)
    assert tool["y_t_new"] == pytest.approx(0.4, abs=3e-3)
    assert "steers the implement back onto the path" in tool["effect"]
    world.run(PERIOD)
    assert world.core.mode is Mode.ENGAGED
    result = world.core.snapshot
    assert result is not None
    assert result.tool_lateral == pytest.approx(0.4, abs=3e-3)


def test_change_that_would_trip_the_tool_fault_is_refused_while_engaged(
    tmp_path: FilePath,
) -> None:
    world = World(tmp_path, lateral=0.4).engaged()
    before = world.core.settings
    reply = world.ask(cmd="geometry", preset="side-mower")  # Ty -1.6: y_T = 0.4 - 1.6
    assert error_code(reply) == "would_fault"
    preview = reply["error"]["details"]["tool_error"]
    assert preview["y_t_new"] == pytest.approx(0.4 + 0.4 * 0.0 - 1.6, abs=3e-3)
    assert world.core.settings is before
    world.run(0.1)
    assert world.core.mode is Mode.ENGAGED
    # Not engaged, the same change is accepted (nothing is commanded).
    assert world.ask(cmd="disengage")["ok"]
    assert world.ask(cmd="geometry", preset="side-mower")["ok"]


def test_presets_command_lists_h5_per_path(tmp_path: FilePath) -> None:
    world = World(tmp_path, path=curved_path(2.0))
    reply = world.ask(cmd="presets")
    by_name = {p["name"]: p for p in reply["presets"]}
    assert set(by_name) == set(PRESETS)
    assert reply["active"] == "rear-weeder"
    # Smallest radius ~2 m: the 2.55 m weeder violates H5, the 1.6 m hoe does not.
    assert by_name["rear-weeder"]["h5_ok"] is False
    assert by_name["inter-row-hoe"]["h5_ok"] is True
    assert by_name["rear-weeder"]["ts"] == -2.5


# --------------------------------------------------------------------------------------------
# path


def write_csv_path(file: FilePath, xs: np.ndarray[Any, Any], ys: np.ndarray[Any, Any]) -> None:
    rows = "\n".join(f"{x:.4f},{y:.4f}" for x, y in zip(xs, ys, strict=True))
    file.write_text(
        f"# datum: {DATUM.latitude_deg}, {DATUM.longitude_deg}, {DATUM.height_m}\nx,y\n{rows}\n"
    )


def test_path_load_from_a_real_file(tmp_path: FilePath) -> None:
    file = tmp_path / "row.csv"
    xs = np.linspace(0.0, 80.0, 161)
    write_csv_path(file, xs, np.full_like(xs, 2.0))
    world = World(tmp_path)
    world.loader = lambda name: load_path(name, smoothing_length=0.0)
    old_controller = world.core.controller
    reply = world.ask(cmd="path", file=str(file))
    assert reply["ok"], reply
    assert reply["path"]["length"] == pytest.approx(80.0, abs=0.01)
    assert reply["path"]["h5_ok"] is True
    assert world.core.controller is not old_controller
    assert world.core.controller is not None
    assert world.core.controller.path.length == pytest.approx(80.0, abs=0.01)
    # The missing file and the relative name are refused, and the new path stays.
    current = world.core.controller
    assert error_code(world.ask(cmd="path", file=str(tmp_path / "none.csv"))) == "path_invalid"
    assert error_code(world.ask(cmd="path", file="row.csv")) == "bad_request"
    assert world.core.controller is current


def test_path_refused_while_engaged(tmp_path: FilePath) -> None:
    world = World(tmp_path, paths={"/p/other": straight_path("other")}).engaged()
    controller = world.core.controller
    reply = world.ask(cmd="path", file="/p/other")
    assert error_code(reply) == "not_while_engaged"
    assert world.core.controller is controller
    assert world.ask(cmd="disengage")["ok"]
    reply = world.ask(cmd="path", file="/p/other")
    assert reply["ok"]
    assert reply["path"]["name"] == "other"


def test_path_without_datum_or_violating_h5_is_refused(tmp_path: FilePath) -> None:
    local = Path.from_enu(np.array([[0.0, 0.0], [50.0, 0.0]]), smoothing_length=0.0)
    world = World(tmp_path, paths={"/p/local": local, "/p/tight": curved_path(2.0)})
    controller = world.core.controller
    assert error_code(world.ask(cmd="path", file="/p/local")) == "path_invalid"
    reply = world.ask(cmd="path", file="/p/tight")
    assert error_code(reply) == "h5_violated"  # the 2.55 m weeder on a ~2 m radius
    assert world.core.controller is controller
    assert error_code(world.ask(cmd="path", file=7)) == "bad_request"


def line(**request: Any) -> bytes:
    return json.dumps(request).encode() + b"\n"


def test_a_path_request_is_an_effect_and_the_swap_waits_for_complete(tmp_path: FilePath) -> None:
    other = straight_path("other")
    world = World(tmp_path).ready()
    before = world.core.controller
    pending = world.handler.handle_line(line(id=7, cmd="path", file="/p/other"), world.now)
    assert isinstance(pending, Pending)
    assert pending.effect == LoadPath("/p/other")
    assert world.handler.loading == "/p/other"
    # The loop keeps ticking on the old path while the effect runs elsewhere.
    world.run(0.2)
    assert world.core.controller is before
    assert world.core.mode is Mode.READY
    reply = json.loads(replied(world.handler.complete(pending, PathLoaded(other), world.now)))
    assert reply["ok"]
    assert reply["id"] == 7
    assert reply["cmd"] == "path"
    assert reply["path"]["name"] == "other"
    assert world.core.controller is not before
    assert world.core.controller is not None
    assert world.core.controller.path is other
    assert world.handler.loading is None


def test_a_second_path_load_while_one_runs_is_busy(tmp_path: FilePath) -> None:
    world = World(tmp_path, paths={"/p/b": straight_path("b")})
    first = world.handler.handle_line(line(cmd="path", file="/p/a"), world.now)
    assert isinstance(first, Pending)
    second = world.ask(cmd="path", file="/p/b")
    assert error_code(second) == "busy"
    assert "/p/a" in second["error"]["message"]
    failed = json.loads(
        replied(world.handler.complete(first, EffectFailed("/p/a: no such file"), 0.0))
    )
    assert error_code(failed) == "path_invalid"
    assert failed["error"]["message"] == "/p/a: no such file"
    assert world.ask(cmd="path", file="/p/b")["ok"]  # free again after the first completed


def test_engaging_during_a_load_keeps_the_old_path(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    before = world.core.controller
    pending = world.handler.handle_line(line(cmd="path", file="/p/other"), world.now)
    assert isinstance(pending, Pending)
    assert world.ask(cmd="engage")["ok"]
    world.run(0.2)
    reply = json.loads(
        replied(world.handler.complete(pending, PathLoaded(straight_path()), world.now))
    )
    assert error_code(reply) == "not_while_engaged"
    assert "old path stays" in reply["error"]["message"]
    assert world.core.controller is before
    assert world.core.mode is Mode.ENGAGED
    assert world.handler.loading is None


def test_h5_is_checked_against_the_geometry_at_completion(tmp_path: FilePath) -> None:
    world = World(tmp_path)
    before = world.core.controller
    pending = world.handler.handle_line(line(cmd="path", file="/p/curve"), world.now)
    assert isinstance(pending, Pending)
    # fine on the straight loaded now (sideways: Ts = -6 m would make backstepping unstable)
    assert world.ask(cmd="geometry", ts=0.0, ty=-6.0)["ok"]
    reply = json.loads(replied(world.handler.complete(pending, PathLoaded(curved_path(4.0)), 0.0)))
    assert error_code(reply) == "h5_violated"
    assert world.core.controller is before


def test_a_change_is_installed_at_once_and_persisted_by_its_effect(tmp_path: FilePath) -> None:
    store = StateStore(tmp_path / "state.json")
    world = World(tmp_path, state_store=store)
    pending = world.handler.handle_line(line(id=3, cmd="gains", k_y=0.25), world.now)
    assert isinstance(pending, Pending)
    assert isinstance(pending.effect, PersistState)
    installed = world.core.settings
    assert installed.gains.backstepping.k_y == 0.25  # the next tick uses it already
    assert pending.effect.state.gains == installed.gains
    assert pending.effect.state.implement == installed.implement
    assert not store.path.exists()  # nothing written on the loop
    reply = json.loads(replied(world.handler.complete(pending, StateSaved(), 0.0)))
    assert reply["ok"]
    assert reply["id"] == 3
    assert reply["persisted"] is True
    assert reply["gains"]["new"]["k_y"] == 0.25
    failed = world.handler.handle_line(line(cmd="law", law="classical"), world.now)
    assert isinstance(failed, Pending)
    reply = json.loads(replied(world.handler.complete(failed, EffectFailed("disk full"), 0.0)))
    assert reply["ok"]
    assert reply["persisted"] is False
    assert "disk full" in reply["warning"]
    assert world.ask(cmd="status")["state"]["problem"] == "disk full"
    assert world.core.settings.law is LawName.CLASSICAL


# --------------------------------------------------------------------------------------------
# persistence


def test_accepted_changes_are_saved_and_restored(tmp_path: FilePath) -> None:
    store = StateStore(tmp_path / "state.json")
    world = World(tmp_path, state_store=store)
    assert world.ask(cmd="geometry", preset="front-hoe")["persisted"] is True
    assert world.ask(cmd="law", law="desired-deviation")["persisted"] is True
    assert world.ask(cmd="gains", kp=0.2, kd=0.9)["persisted"] is True
    saved = StateStore(tmp_path / "state.json").load()
    assert saved is not None
    assert saved.implement == PRESETS["front-hoe"]
    assert saved.law is LawName.DESIRED_DEVIATION
    assert saved.gains == world.core.settings.gains
    # A restart: a fresh core from the same configuration, then restore().
    fresh = World(tmp_path, state_store=StateStore(tmp_path / "state.json"))
    assert fresh.core.settings.implement.name == "rear-weeder"
    outcome = fresh.restore()
    assert outcome.applied, outcome.message
    assert fresh.core.settings == world.core.settings


def test_restore_keeps_configured_geometry_when_saved_one_violates_h5(tmp_path: FilePath) -> None:
    store = StateStore(tmp_path / "state.json")
    world = World(tmp_path, state_store=store)
    # fine on a straight (sideways: Ts = -6 m would make backstepping unstable)
    assert world.ask(cmd="geometry", ts=0.0, ty=-6.0)["ok"]
    assert world.ask(cmd="gains", k_y=0.25)["ok"]
    fresh = World(tmp_path, state_store=StateStore(tmp_path / "state.json"), path=curved_path(4.0))
    outcome = fresh.restore()
    assert outcome.applied
    assert "H5 violated" in outcome.message
    assert fresh.core.settings.law is LawName.BACKSTEPPING
    assert fresh.core.settings.gains.backstepping.k_y == 0.25
    assert fresh.core.settings.implement.name == "rear-weeder"
    # classical does not need H5 (core.selection.h5_policy): its saved implement is restored
    assert world.ask(cmd="law", law="classical")["ok"]
    fresh = World(tmp_path, state_store=StateStore(tmp_path / "state.json"), path=curved_path(4.0))
    outcome = fresh.restore()
    assert outcome.applied
    assert "H5" not in outcome.message
    assert fresh.core.settings.law is LawName.CLASSICAL
    assert fresh.core.settings.implement.ty == -6.0


def test_restore_without_or_with_a_corrupt_state(tmp_path: FilePath) -> None:
    assert not World(tmp_path).restore().applied
    file = tmp_path / "state.json"
    world = World(tmp_path, state_store=StateStore(file))
    before = world.core.settings
    outcome = world.restore()
    assert not outcome.applied
    assert "no saved state" in outcome.message
    file.write_text('{"format": "implementd-state", "version": 1, "law": ')
    outcome = world.restore()
    assert not outcome.applied
    assert "JSON" in outcome.message
    assert world.core.settings is before
    assert world.ask(cmd="status")["state"]["problem"] == outcome.message


def test_failed_save_still_applies_and_warns(tmp_path: FilePath) -> None:
    store = StateStore(tmp_path / "missing-dir" / "state.json")
    world = World(tmp_path, state_store=store)
    reply = world.ask(cmd="geometry", preset="front-hoe")
    assert reply["ok"]
    assert reply["persisted"] is False
    assert "not survive a restart" in reply["warning"]
    assert world.core.settings.implement == PRESETS["front-hoe"]
    assert world.ask(cmd="status")["state"]["problem"].endswith("No such file or directory")


# --------------------------------------------------------------------------------------------
# framing and malformed input


@pytest.mark.parametrize(
    ("line", "code"),
    [
        (b"", "bad_json"),
        (b"   \r\n", "bad_json"),
        (b"hello\n", "bad_json"),
        (b"\xff\xfe{}\n", "bad_json"),
        (b'{"cmd": "status"\n', "bad_json"),
        (b'{"cmd": "gains", "k_y": NaN}\n', "bad_json"),
        (b'{"cmd": "gains", "k_y": Infinity}\n', "bad_json"),
        (b'{"cmd": "status", "cmd": "engage"}\n', "bad_json"),
        (b"[" * 60_000 + b"\n", "bad_json"),
        (b"[]\n", "bad_request"),
        (b'"status"\n', "bad_request"),
        (b"{}\n", "bad_request"),
        (b'{"cmd": 1}\n', "bad_request"),
        (b'{"cmd": "status", "verbose": true}\n', "bad_request"),
        (b'{"id": true, "cmd": "status"}\n', "bad_request"),
        (b'{"id": 1.5, "cmd": "status"}\n', "bad_request"),
        (b'{"id": 99999999999999999999, "cmd": "status"}\n', "bad_request"),
        (b'{"id": "' + b"x" * 200 + b'", "cmd": "status"}\n', "bad_request"),
        (b'{"id": 1, "cmd": "reboot"}\n', "unknown_command"),
        (b'{"cmd": "status", "x": ' + b"9" * 5000 + b"}\n", "bad_json"),
        (b" " * (MAX_LINE_BYTES + 1), "line_too_long"),
        (b'{"cmd": "status", "pad": "' + b"x" * (1 << 20) + b'"}\n', "line_too_long"),
    ],
)
def test_malformed_requests_get_an_error_code(tmp_path: FilePath, line: bytes, code: str) -> None:
    world = World(tmp_path)
    before = world.core.settings
    reply = world.send(line)
    assert error_code(reply) == code
    assert world.core.settings is before


def test_ids_are_echoed(tmp_path: FilePath) -> None:
    world = World(tmp_path)
    assert world.send(b'{"id": "abc", "cmd": "status"}')["id"] == "abc"
    assert world.send(b'{"id": null, "cmd": "status"}')["id"] is None
    assert world.send(b'{"cmd": "status"}\r\n')["id"] is None
    assert world.send(b'{"id": -3, "cmd": "nope"}')["id"] == -3


json_scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20)
)
json_values = st.recursive(
    json_scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
FIELD_NAMES = ["law", "k_y", "k_theta", "kp", "kd", "match_classical", "ts", "ty", "name"]
FIELD_NAMES += ["description", "preset", "file", "id", "extra"]
requests = st.fixed_dictionaries(
    {"cmd": st.sampled_from(["status", "law", "gains", "geometry", "presets", "path", "x"])},
    optional={
        name: json_values | st.sampled_from([0.3, -2.5, -4.5, "classical", "front-hoe", "/p/curve"])
        for name in FIELD_NAMES
    },
)


def check_reply(raw: bytes) -> dict[str, Any]:
    assert raw.endswith(b"\n")
    assert raw.count(b"\n") == 1
    reply: dict[str, Any] = json.loads(raw, parse_constant=lambda c: pytest.fail(c))
    assert isinstance(reply["ok"], bool)
    if not reply["ok"]:
        assert reply["error"]["code"] in CODES
        assert isinstance(reply["error"]["message"], str)
    return reply


def test_fuzz_arbitrary_bytes_never_raise(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()

    @settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.binary(max_size=300))
    def check(line: bytes) -> None:
        before = world.core.settings
        reply = check_reply(answer(world.handler, line, world.now, world.runner))
        if not reply["ok"]:
            assert world.core.settings is before

    check()


def test_fuzz_structured_requests_are_atomic(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    world.paths["/p/curve"] = curved_path(4.0)

    @settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(requests)
    def check(request: dict[str, Any]) -> None:
        before = world.core.settings
        reply = check_reply(
            answer(world.handler, json.dumps(request).encode(), world.now, world.runner)
        )
        if not reply["ok"]:
            assert world.core.settings is before
        settings_now = world.core.settings
        # Whatever was accepted is in range and, with a path, satisfies H5.
        assert abs(settings_now.implement.ts) <= 20.0
        assert abs(settings_now.implement.ty) <= 20.0
        assert world.core.controller is not None
        assert world.core.controller.h5_ok()

    check()


def test_a_raising_core_gives_internal_error(tmp_path: FilePath) -> None:
    world = World(tmp_path)

    class Broken(Connection):
        @property
        def mode(self) -> Mode:
            raise RuntimeError("boom")

    world.core.__class__ = Broken
    reply = world.send(b'{"id": 4, "cmd": "status"}')
    assert error_code(reply) == "internal_error"
    assert "boom" in reply["error"]["message"]
    assert reply["id"] == 4


def test_replacing_settings_outside_keeps_handler_consistent(tmp_path: FilePath) -> None:
    # The daemon may restore settings at start: the handler always reads the core's.
    world = World(tmp_path)
    world.core.apply_settings(replace(world.core.settings, law=LawName.LINE_SHIFT))
    assert world.ask(cmd="status")["law"] == "line-shift"


def test_audit_sees_every_change_accepted_or_not(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    events: list[tuple[str, dict[str, Any]]] = []
    world.handler.audit = lambda cmd, fields: events.append((cmd, dict(fields)))
    world.ask(cmd="status")
    world.ask(cmd="presets")
    world.ask(cmd="geometry", preset="front-hoe")
    world.ask(cmd="geometry", ts=99.0, ty=0.0)
    world.ask(cmd="engage")
    world.ask(cmd="nope")
    assert [(cmd, fields["ok"]) for cmd, fields in events] == [
        ("geometry", True),
        ("geometry", False),
        ("engage", True),
    ]
    assert events[0][1]["geometry"]["new"]["name"] == "front-hoe"
    assert events[1][1]["code"] == "out_of_range"

    def broken(cmd: str, fields: Any) -> None:
        raise RuntimeError("log sink down")

    world.handler.audit = broken
    reply = world.ask(cmd="law", law="classical")
    assert reply["ok"]  # the change was made: a failing audit sink does not undo or hide it
    assert world.handler.counters["audit_failed"] == 1


def test_status_reports_can_rejections_by_reason_and_bus_state(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    reply = world.ask(cmd="status")
    assert reply["can"]["bus_state"] == "error-active"
    assert reply["can"]["rejected"] == {}
    # an unknown ID and a frame of the encoder's ID with the wrong length, as a flood would
    encoder_id = world.protocol.frame_id(MessageKind.STEER_ANGLE_SENSOR)
    world.frame(can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False), world.now)
    world.frame(
        can.Message(arbitration_id=encoder_id, data=bytes(3), is_extended_id=False), world.now
    )
    world.frame(can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8)), world.now)
    reply = world.ask(cmd="status")
    assert reply["can"]["rejected"] == {"unknown_id": 1, "wrong_dlc": 1, "error_frame": 1}
    assert reply["can"]["error_frames"] == 1
    assert reply["can"]["bus_state"] == "bus-off"


# --------------------------------------------------------------------------------------------
# issue 10: stability with Ts kept (core.selection.check_law) and one H5 policy (h5_policy)


def test_unstable_gains_are_refused_while_engaged_with_the_limit(tmp_path: FilePath) -> None:
    """The issue's case: k_y 1.0 with the rear weeder (Ts -2.5 m) was accepted while engaged,
    the reply promising a shorter settling distance."""
    world = World(tmp_path).engaged()
    before = world.core.settings
    reply = world.ask(cmd="gains", k_y=1.0)
    assert error_code(reply) == "unstable"
    message = reply["error"]["message"]
    assert message.startswith(
        "gains: k_y 1 with Ts -2.5 m: unstable, backstepping needs k_y < 0.40 /m"
    )
    details = reply["error"]["details"]
    assert details["key"] == "k_y"
    assert details["limit"] == pytest.approx(0.291, abs=1e-3)  # at the 0.2 damping margin
    assert world.core.settings is before
    world.run(0.2)
    assert world.core.mode is Mode.ENGAGED
    # below the margin (stable, zeta 0.18) is refused too, just inside it is installed
    assert error_code(world.ask(cmd="gains", k_y=0.3)) == "unstable"
    assert world.ask(cmd="gains", k_y=0.29)["ok"]


def test_a_geometry_or_law_that_makes_the_loop_unstable_is_refused(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    before = world.core.settings
    reply = world.ask(cmd="geometry", ts=-5.0, ty=0.0)
    assert error_code(reply) == "unstable"
    assert (
        "geometry: k_y 0.21 with Ts -5 m: unstable, backstepping needs k_y < 0.20"
        in (reply["error"]["message"])
    )
    assert world.core.settings is before
    # the classical family regulates O: Ts is not in its loop, so the same geometry is fine
    assert world.ask(cmd="law", law="classical")["ok"]
    assert world.ask(cmd="geometry", ts=-5.0, ty=0.0)["ok"]
    classical = world.core.settings
    reply = world.ask(cmd="law", law="backstepping")
    assert error_code(reply) == "unstable"
    assert reply["error"]["message"].startswith("law backstepping: k_y 0.21 with Ts -5 m")
    assert world.core.settings is classical
    # and the classical family's own limit: kd at kp
    reply = world.ask(cmd="gains", kp=1.0, kd=0.1)
    assert error_code(reply) == "unstable"
    assert "classical needs kd > 0.4" in reply["error"]["message"]


def test_presets_say_which_would_make_the_loop_unstable(tmp_path: FilePath) -> None:
    world = World(tmp_path).ready()
    assert world.ask(cmd="geometry", preset="front-hoe")["ok"]
    assert world.ask(cmd="gains", k_y=1.0)["ok"]  # Ts +1.8 m only adds damping
    stable = {p["name"]: p["stable"] for p in world.ask(cmd="presets")["presets"]}
    assert stable == {
        "front-hoe": True,
        "inter-row-hoe": False,  # 1 + 1.0 (-1.6) < 0
        "rear-axle": True,
        "rear-weeder": False,
        "side-mower": True,
    }
    reply = world.ask(cmd="geometry", preset="rear-weeder")
    assert error_code(reply) == "unstable"


def test_one_h5_policy_a_tight_path_blocks_only_the_laws_that_need_h5(tmp_path: FilePath) -> None:
    """The issue's case: tightest radius 2.4 m below the rear weeder's reach 2.55 m. The daemon
    refused to engage for every law; classical and line-shift do not use T and need no H5."""
    # O 0.25 m left, so the implement (Ty -0.5 m) is within the tool-deviation limit while
    # classical regulates O
    world = World(tmp_path, path=curved_path(2.4), lateral=0.25)
    world.run(1.0)
    assert world.core.mode.value == "standby"
    reply = world.ask(cmd="engage")
    assert error_code(reply) == "refused"
    reasons = [r for r in reply["error"]["details"]["reasons"] if r.startswith("h5_violated")]
    assert len(reasons) == 1, reply
    found = re.search(
        r"h5_violated: law backstepping needs H5; H5 violated for implement 'rear-weeder': "
        r"sqrt\(Ts\^2 \+ Ty\^2\) = 2\.550 m >= smallest path radius 1/\|c\| = ([0-9.]+) m at "
        r"s = ([0-9.]+) m: desired-deviation, backstepping, predictive, mpc cannot run on this "
        r"path \(classical, line-shift can",
        reasons[0],
    )
    assert found is not None, reasons[0]
    assert float(found[1]) == pytest.approx(2.4, rel=0.01)
    assert 60.0 <= float(found[2]) <= 60.0 + 2.4 * math.pi / 2  # on the arc
    for law in ("classical", "line-shift"):
        assert world.ask(cmd="law", law=law)["ok"]
        world.run(0.5)
        assert world.core.mode is Mode.READY, world.core.snapshot
        assert world.ask(cmd="status")["path"]["h5"]["holds"] is False
    assert world.ask(cmd="engage")["ok"]
    world.run(0.2)
    assert world.core.mode is Mode.ENGAGED
    for law in ("backstepping", "desired-deviation", "predictive"):
        reply = world.ask(cmd="law", law=law)
        assert error_code(reply) == "h5_violated"
        assert reply["error"]["message"].startswith(f"law {law} needs H5: H5 violated")
        assert "at s = " in reply["error"]["message"]
    assert world.core.settings.law is LawName.LINE_SHIFT
    # a geometry change for a law without H5 is installed; its reply says H5 fails
    reply = world.ask(cmd="geometry", ts=-2.5, ty=-0.45)
    assert reply["ok"], reply
    assert reply["h5"]["ok"] is True
    assert reply["h5"]["holds"] is False
    assert reply["h5"]["needed"] is False


def test_a_tight_path_loads_for_a_law_without_h5(tmp_path: FilePath) -> None:
    world = World(tmp_path, paths={"/p/tight": curved_path(2.4)})
    assert world.ask(cmd="path", file="/p/tight")["error"]["code"] == "h5_violated"
    assert world.ask(cmd="law", law="classical")["ok"]
    reply = world.ask(cmd="path", file="/p/tight")
    assert reply["ok"], reply
    assert reply["path"]["h5"]["holds"] is False
    assert reply["path"]["h5_ok"] is True


# -- the loaded path survives a restart (issue 10 item 9) -----------------------------------


def _saved_path_world(tmp_path: FilePath) -> tuple[World, FilePath, StateStore]:
    """A world that loaded a real path file over the socket with a state file."""
    file = tmp_path / "row.csv"
    xs = np.linspace(0.0, 80.0, 161)
    write_csv_path(file, xs, np.full_like(xs, 2.0))
    store = StateStore(tmp_path / "state.json")
    world = World(tmp_path, state_store=store)
    world.loader = lambda name: load_path_and_digest(name, smoothing_length=0.0)
    reply = world.ask(cmd="path", file=str(file))
    assert reply["ok"], reply
    assert reply["persisted"] is True
    return world, file, store


def _restarted(tmp_path: FilePath) -> tuple[World, RestoreOutcome]:
    """A restart: a fresh core from the configuration (its own path), then restore(); the
    daemon then runs the reload effect off the loop and hands its outcome back."""
    fresh = World(tmp_path, state_store=StateStore(tmp_path / "state.json"))
    fresh.loader = lambda name: load_path_and_digest(name, smoothing_length=0.0)
    assert fresh.core.controller is not None  # the configured path, before restore()
    outcome = fresh.restore()
    assert outcome.applied, outcome.message
    assert outcome.reload is not None
    assert fresh.core.controller is None  # never the configured path in the saved one's place
    assert fresh.ask(cmd="path", file="/p/x")["error"]["code"] == "busy"
    return fresh, fresh.handler.restore_path(fresh.runner.execute(outcome.reload))


def test_the_loaded_path_is_saved_with_its_hash_and_restored(tmp_path: FilePath) -> None:
    world, file, store = _saved_path_world(tmp_path)
    saved = store.load()
    assert saved is not None
    assert saved.path is not None
    assert saved.path.file == str(file)
    assert saved.path.sha256 == hashlib.sha256(file.read_bytes()).hexdigest()
    assert world.ask(cmd="status")["state"]["path_file"] == str(file)
    # a later change keeps the path in the state file
    assert world.ask(cmd="law", law="classical")["persisted"] is True
    saved = store.load()
    assert saved is not None
    assert saved.path is not None
    assert saved.path.file == str(file)
    fresh, result = _restarted(tmp_path)
    assert result.applied, result.message
    assert "restored path row" in result.message
    assert fresh.core.controller is not None
    assert fresh.core.controller.path.name == "row"
    assert fresh.core.controller.path.length == pytest.approx(80.0, abs=1e-6)
    assert fresh.handler.loading is None
    fresh.run(1.0)
    assert "no_path" not in fresh.ask(cmd="status")["root_faults"]


def test_a_changed_path_file_is_not_restored_and_no_path_stays(tmp_path: FilePath) -> None:
    _, file, _ = _saved_path_world(tmp_path)
    xs = np.linspace(0.0, 80.0, 161)
    write_csv_path(file, xs, np.full_like(xs, 2.5))  # same name, the row moved by 0.5 m
    fresh, result = _restarted(tmp_path)
    assert not result.applied
    assert "changed since it was loaded" in result.message
    assert str(file) in result.message
    assert "\n" not in result.message
    assert fresh.core.controller is None
    fresh.run(0.5)
    status = fresh.ask(cmd="status")
    assert "no_path" in status["root_faults"]
    assert not fresh.ask(cmd="engage")["ok"]
    assert fresh.handler.loading is None


def test_a_vanished_path_file_is_not_restored_and_no_path_stays(tmp_path: FilePath) -> None:
    _, file, _ = _saved_path_world(tmp_path)
    file.unlink()
    fresh, result = _restarted(tmp_path)
    assert not result.applied
    assert f"path {file} not restored" in result.message
    assert "No such file" in result.message
    assert fresh.core.controller is None
