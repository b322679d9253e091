"""The daemon's sans-IO connection: real NMEA bytes and real CAN frames in, STEER_CMD out.

The vehicle side is :mod:`implementd.sim.peer` (the conftest fixtures): it prints the GGA/HDT
bytes of a pose and sends the encoder, speed and ECU frames with their counters and CRC; the
connection's frames go back to it and are validated as the steering ECU would.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import replace

import can
import numpy as np
import pytest

from implementd.core.connection import CanInputs, Connection, Snapshot, supervisor_inputs
from implementd.core.estimation import Pose2D
from implementd.core.inputs import InputKind
from implementd.core.path import Path
from implementd.core.supervisor import CommandKind, Fault, Mode, SupervisorInputs
from implementd.errors import ConfigError
from implementd.formats.config import DaemonConfig
from implementd.protocol.can import (
    CAN_ERR_BUSOFF,
    FAULT_FROM_CODE,
    MODE_FROM_CODE,
    BusState,
    CanProtocol,
    DbcVehicle,
    EcuStatus,
    MessageKind,
    SteeringReading,
    Verdict,
)
from implementd.protocol.nmea import GgaFix
from implementd.sim.peer import VehicleSide

PERIOD = 0.02  # 50 Hz


class World:
    """A vehicle on the straight east-bound path, and the connection it talks to."""

    def __init__(
        self, config: DaemonConfig, side: VehicleSide, path: Path, lateral: float = 0.0
    ) -> None:
        self.config = config
        self.side = side
        self.core = Connection(config, DbcVehicle(side.protocol), path)
        self.pose = Pose2D(10.0, lateral, 0.0)
        self.steering = 0.0

    def step(self, now: float) -> Snapshot:
        out = self.side.step(now, self.pose, steering_angle=self.steering, speed=0.75)
        self.core.on_gnss_bytes(out.nmea, now)
        for msg in out.messages:
            self.core.on_can_frame(msg, now)
        snap = self.core.tick(now)
        for msg in snap.frames:
            self.side.on_frame(msg, now)
        return snap

    def run(self, start: float, end: float, *, gnss: bool = True) -> list[Snapshot]:
        self.side.pause_gnss(not gnss)
        return [self.step(start + k * PERIOD) for k in range(round((end - start) / PERIOD))]

    def engaged(self) -> World:
        self.run(0.0, 1.0)
        assert self.core.mode is Mode.READY, snapshot(self).reasons
        assert self.core.request_engage(1.0).accepted
        self.run(1.0, 1.2)
        return self


@pytest.fixture
def world(
    daemon_config: DaemonConfig, vehicle_side: VehicleSide, straight_path: Path
) -> Callable[..., World]:
    def make(lateral: float = 0.0) -> World:
        return World(daemon_config, vehicle_side, straight_path, lateral)

    return make


def snapshot(world: World) -> Snapshot:
    snap = world.core.snapshot
    assert snap is not None
    return snap


def test_ready_then_engage_commands_the_law(world: Callable[..., World]) -> None:
    w = world(lateral=0.3)
    w.run(0.0, 1.0)
    assert w.core.mode is Mode.READY, snapshot(w).reasons
    assert w.core.request_engage(1.0).accepted
    ticks = w.run(1.0, 1.2)
    assert all(t.enabled for t in ticks)
    # O is 0.3 m left and the implement 0.5 m right of it: y_T = -0.2 m (T right of the path).
    # Backstepping asks for a heading to the left (theta~_d > 0) and steers left, although the
    # implement 2.5 m behind first swings right (eq. Cond01's alpha gamma Ts term).
    assert ticks[-1].angle > 0.0
    assert snapshot(w).tool_lateral == pytest.approx(0.3 - 0.5, abs=1e-3)
    assert snapshot(w).law_tool_lateral == pytest.approx(0.3 - 0.5, abs=1e-3)
    setpoint = w.side.setpoint  # as the ECU decoded it: CRC, counter, range
    assert setpoint is not None
    assert setpoint.enable
    assert setpoint.angle == pytest.approx(ticks[-1].angle, abs=math.radians(0.01))


def test_standby_frames_are_disabled_at_the_measured_angle(world: Callable[..., World]) -> None:
    w = world()
    w.steering = math.radians(3.0)
    ticks = w.run(0.0, 0.5)
    assert not any(t.enabled for t in ticks)
    assert ticks[-1].angle == pytest.approx(math.radians(3.0), abs=1e-4)
    setpoint = w.side.setpoint
    assert setpoint is not None
    assert not setpoint.enable
    assert setpoint.angle == pytest.approx(math.radians(3.0), abs=1e-4)


def test_gnss_cut_disables_within_two_periods_of_the_threshold(
    world: Callable[..., World],
) -> None:
    w = world().engaged()
    w.run(1.2, 2.0)
    last_fix = w.core.estimator.gnss_at
    assert last_fix is not None
    ticks = w.run(2.0, 3.0, gnss=False)
    first_disabled = next(t.at for t in ticks if not t.enabled)
    bound = last_fix + w.config.supervisor.gnss_max_age
    assert bound < first_disabled <= bound + 2 * PERIOD
    assert snapshot(w).mode is Mode.FAULT
    assert Fault.GNSS_STALE in snapshot(w).faults
    # GNSS back: the fault clears to READY, never to ENGAGED by itself.
    ticks = w.run(3.0, 6.0)
    assert all(not t.enabled for t in ticks)
    assert snapshot(w).mode is Mode.READY


def test_operator_override_drops_out(world: Callable[..., World]) -> None:
    w = world().engaged()
    w.side.set_override(True)
    ticks = w.run(1.2, 1.3)
    assert not ticks[-1].enabled
    assert Fault.ECU_OVERRIDE in snapshot(w).faults


def test_float_fix_blocks_ready(world: Callable[..., World]) -> None:
    w = world()
    w.side.set_fix_quality(5)
    w.run(0.0, 1.0)
    assert w.core.mode is Mode.STANDBY
    assert not w.core.request_engage(1.0).accepted


def test_position_jump_is_not_used(world: Callable[..., World]) -> None:
    w = world()
    w.run(0.0, 1.0)
    w.pose = replace(w.pose, y=w.pose.y + 5.0)
    w.run(1.0, 1.1)
    assert w.core.counters().gnss["position_jumps"] == 1


def test_path_without_datum_is_refused(daemon_config: DaemonConfig, protocol: CanProtocol) -> None:
    path = Path.from_enu(np.array([[0.0, 0.0], [50.0, 0.0]]), smoothing_length=0.0)
    with pytest.raises(ConfigError, match="datum"):
        Connection(daemon_config, DbcVehicle(protocol), path)


def test_implausible_encoder_angle_is_invalid(world: Callable[..., World]) -> None:
    """An angle within the DBC's +-40 deg but past the wheels' 30 deg + 5 deg is not used."""
    w = world().engaged()
    w.steering = math.radians(38.0)
    ticks = w.run(1.2, 1.4)
    assert not ticks[-1].enabled
    assert Fault.ENCODER_INVALID in snapshot(w).faults
    assert w.core.counters().core["encoder_implausible"] > 0
    # disabled at the last plausible measured angle, never at the implausible one
    assert ticks[-1].angle == pytest.approx(0.0, abs=1e-4)


# -- what the connection owns ---------------------------------------------------------------


def test_a_failed_send_reported_back_faults_the_next_tick(world: Callable[..., World]) -> None:
    w = world().engaged()
    now = 1.2
    w.core.on_send_result(False, "CanOperationError[ENOBUFS]", now)
    snap = w.step(now + PERIOD)
    assert not snap.enabled
    assert Fault.CAN_SEND_FAILED in snap.faults
    assert snap.sends_failed == 1
    assert w.core.counters().bus["send_failed"] == 1
    w.core.on_send_result(True, None, now + PERIOD)
    assert w.core.counters().bus["send_ok"] == 1


def test_error_frames_go_to_bus_health_and_are_counted_once(world: Callable[..., World]) -> None:
    w = world().engaged()
    error = can.Message(is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF, dlc=8, data=bytes(8))
    w.core.on_can_frame(error, 1.2)
    w.core.on_can_frame(can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False), 1.2)
    snap = w.step(1.2 + PERIOD)
    assert snap.can_state is BusState.BUS_OFF
    assert Fault.CAN_BUS_OFF in snap.faults
    counters = w.core.counters()
    assert counters.can_rejected == {"error_frame": 1, "unknown_id": 1}
    assert counters.bus["error_frames"] == 1
    assert snap.can_rejected == 2
    # One rejected frame alone between two ticks shows in the next one.
    assert w.core.tick(1.2 + 2 * PERIOD).can_rejected == 2
    w.core.on_can_frame(can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False), 1.3)
    assert w.core.tick(1.2 + 3 * PERIOD).can_rejected == 3


def test_ctrl_status_goes_out_at_the_status_rate_and_carries_the_snapshot(
    world: Callable[..., World],
) -> None:
    w = world().engaged()
    status_id = w.side.protocol.frame_id(MessageKind.CTRL_STATUS)
    ticks = w.run(1.2, 2.2)  # 1 s at 50 Hz; status_rate 10 Hz
    with_status = [t for t in ticks if any(f.arbitration_id == status_id for f in t.frames)]
    assert len(with_status) == pytest.approx(10, abs=1)
    for t in ticks:  # STEER_CMD first, every tick
        assert t.frames[0].arbitration_id == w.side.protocol.frame_id(MessageKind.STEER_CMD)
    status = w.side.controller_status
    assert status is not None
    assert MODE_FROM_CODE[status.mode] is Mode.ENGAGED
    assert status.fault.value == 0
    assert status.y_t == pytest.approx(snapshot(w).tool_lateral, abs=0.01)
    # A fault: the first in Fault order goes on the wire, through the explicit table.
    w.side.set_override(True)
    w.run(2.2, 2.6)
    status = w.side.controller_status
    assert status is not None
    assert FAULT_FROM_CODE[status.fault] is snapshot(w).first_fault is Fault.ECU_OVERRIDE


def test_the_snapshot_is_flat_and_as_dict_is_json_ready(world: Callable[..., World]) -> None:
    w = world(lateral=0.2).engaged()
    snap = snapshot(w)
    assert snap.command_kind is CommandKind.LAW
    flat = snap.as_dict()
    assert "frames" not in flat
    assert "transitions" not in flat
    json.dumps(flat)  # every value is a JSON scalar or list
    assert flat["mode"] == "engaged"
    assert flat["path_status"] == "on-path"
    assert flat["lateral"] == pytest.approx(0.2, abs=0.02)
    assert flat["x"] == snap.x
    assert flat["faults"] == []


def test_each_snapshot_field_holds_its_own_value(world: Callable[..., World]) -> None:
    # The tick builds the snapshot (and the supervisor's inputs) by position, for speed: every
    # field must come from its own source, neighbours of one type included.
    w = world(lateral=0.2).engaged()
    w.steering = math.radians(1.5)
    w.step(1.2)
    snap = snapshot(w)
    result = snap.law_tick
    assert result is not None
    match, command = result.match, result.command
    assert match is not None
    assert command is not None
    estimate = w.core.estimate(1.2)
    assert estimate is not None
    decision = w.core.supervisor.last_decision
    assert decision is not None
    expected = {
        "at": decision.at,
        "mode": decision.mode,
        "faults": decision.faults,
        "law_reason": decision.law_reason,
        "command_kind": decision.command,
        "transitions": decision.transitions,
        "hold_since": decision.hold_since,
        "x": estimate.pose.x,
        "y": estimate.pose.y,
        "yaw": estimate.pose.yaw,
        "speed": estimate.speed,
        "estimate_age": estimate.age,
        "measured_angle": pytest.approx(math.radians(1.5), abs=1e-4),
        "s": match.s,
        "lateral": match.lateral,
        "angular": match.angular,
        "curvature": match.curvature,
        "curvature_rate": match.curvature_rate,
        "path_status": match.status,
        "tool_lateral": result.tool_lateral,
        "law_tool_lateral": result.law_tool_lateral,
        "law": w.core.settings.law,
        "law_angle": command.angle,
        "law_unsaturated": command.unsaturated,
        "saturated": command.saturated,
        "cannot_command": command.cannot_command,
        "angle": command.angle,
        "enabled": True,
        "path_loaded": True,
        "h5_ok": True,
        "can_state": w.core.bus_health.state,
        "ticks": w.core.counters().ticks,
        "epochs": w.core.counters().gnss["epochs"],
        "settings": w.core.settings,
        "path": w.core.controller.path if w.core.controller is not None else None,
    }
    assert {name: getattr(snap, name) for name in expected} == expected
    assert snap.s != snap.lateral != snap.angular  # distinct values, so a swap would show
    assert snap.law_angle != snap.law_unsaturated or not snap.saturated
    inputs = w.core.supervisor.last_inputs
    assert inputs is not None
    assert (inputs.lateral, inputs.tool_lateral, inputs.path_status) == (
        match.lateral,
        result.tool_lateral,
        match.status,
    )
    assert inputs.encoder_at == inputs.speed_at == inputs.ecu_at == 1.2
    assert (inputs.fix_quality, inputs.gnss_at) == (4, w.core.estimator.gnss_at)


def _inputs_from_pieces(w: World, snap: Snapshot) -> SupervisorInputs:
    """What supervisor_inputs() (the simulator's mapping) makes of this tick's pieces."""
    core = w.core
    status = core.vehicle.input_status
    encoder = status(InputKind.STEERING)
    can_side = CanInputs(
        encoder.fresh_at,
        encoder.value_ok,  # the peer's encoder is plausible
        status(InputKind.SPEED).accepted_at,
        core.config.can.speed_from_can,
        status(InputKind.READINESS).accepted_at,
        True,  # the peer's ECU: available, no override, no fault
        False,
        False,
        core.bus_health.state,
        core.bus_health.last_send_failure_at,
    )
    return supervisor_inputs(
        core.estimator,
        snap.law_tick,
        can_side,
        path_loaded=core.controller is not None,
        h5_ok=core.controller is not None and core.controller.h5_ok(),
    )


def test_the_tick_gives_the_supervisor_what_supervisor_inputs_maps(
    world: Callable[..., World],
) -> None:
    # The tick and the simulator map a controller result with supervisor_inputs(): the
    # tick hands it the right pieces, with a law command and without a controller result.
    w = world(lateral=0.2).engaged()
    snap = w.step(1.2)
    assert snap.law_tick is not None
    assert snap.law_tick.command is not None
    assert w.core.supervisor.last_inputs == _inputs_from_pieces(w, snap)
    w.side.set_silent(MessageKind.STEER_ANGLE_SENSOR, True)
    ticks = w.run(1.22, 1.4)
    snap = ticks[-1]
    assert snap.law_tick is None
    assert snap.measured_angle is None
    inputs = w.core.supervisor.last_inputs
    assert inputs is not None
    assert inputs.lateral is None
    assert inputs == _inputs_from_pieces(w, snap)


def test_can_inputs_are_supervisor_inputs_fields_in_order() -> None:
    # supervisor_inputs unpacks a CanInputs into SupervisorInputs by position.
    first = SupervisorInputs._fields.index(CanInputs._fields[0])
    assert SupervisorInputs._fields[first : first + len(CanInputs._fields)] == CanInputs._fields


def test_encoder_freshness_has_one_owner(world: Callable[..., World]) -> None:
    """The supervisor's encoder age is the vehicle protocol's receive state; the estimator
    keeps no copy (it is handed the angle), so a silent encoder shows at once everywhere."""
    w = world().engaged()
    w.side.set_silent(MessageKind.STEER_ANGLE_SENSOR, True)
    ticks = w.run(1.2, 1.5)
    fresh_at = w.core.vehicle.input_status(InputKind.STEERING).fresh_at
    assert fresh_at is not None
    first = next(t for t in ticks if not t.enabled)
    assert Fault.ENCODER_STALE in first.faults
    assert first.measured_angle is None
    assert first.at - fresh_at > w.config.supervisor.encoder_max_age
    assert first.at - fresh_at <= w.config.supervisor.encoder_max_age + 2 * PERIOD


def test_a_lost_port_flushes_the_framer(world: Callable[..., World]) -> None:
    w = world()
    w.run(0.0, 0.2)
    gga, _ = w.side.epoch_lines(0.2, w.side.exact(w.pose).measure_gnss())
    half = gga.encode()[:30]
    w.core.on_gnss_bytes(half, 0.2)
    w.core.on_gnss_lost(0.2)
    before = w.core.counters().gnss
    # the rest of that line after a reconnect must not complete it
    w.core.on_gnss_bytes(gga.encode()[30:], 0.3)
    after = w.core.counters().gnss
    assert after.get("accepted.GGA", 0) == before.get("accepted.GGA", 0)


def test_events_a_framer_may_add_are_counted_and_ignored(world: Callable[..., World]) -> None:
    w = world()

    class Course:  # e.g. a future RMC course-over-ground event
        received_at = 0.0

    w.core.on_gnss_event(Course())
    assert w.core.counters().gnss["ignored.Course"] == 1
    fixes = [e for e in w.core.gnss.feed(b"", 0.0) if isinstance(e, GgaFix)]
    assert fixes == []


def test_let_go_disengages_and_sends_a_disabled_frame_at_the_measured_angle(
    world: Callable[..., World],
) -> None:
    w = world(lateral=0.3)
    w.steering = math.radians(2.0)
    w.engaged()
    frames = w.core.let_go(1.25)
    assert w.core.mode is Mode.READY
    for msg in frames:
        w.side.on_frame(msg, 1.25)
    setpoint = w.side.setpoint
    assert setpoint is not None
    assert not setpoint.enable
    assert setpoint.angle == pytest.approx(math.radians(2.0), abs=1e-4)


def test_a_frame_may_carry_several_readings(
    daemon_config: DaemonConfig, protocol: CanProtocol, straight_path: Path
) -> None:
    """A vehicle protocol whose one message reports the angle and the readiness (as ISOBUS
    Guidance Machine Status does) hands both over through ``Verdict.extra``."""

    class AngleWithReadiness(DbcVehicle):
        def receive(self, msg: can.Message, at: float) -> Verdict:
            verdict = super().receive(msg, at)
            if isinstance(verdict.reading, SteeringReading):
                ready = EcuStatus(True, True, False, verdict.reading.counter, at)
                return replace(verdict, extra=(ready,))
            return verdict

    core = Connection(daemon_config, AngleWithReadiness(protocol), straight_path)
    core.on_can_frame(protocol.encode_steering_angle(0.1, True, 0), 0.0)
    core.tick(0.0)
    snap = core.snapshot
    assert snap is not None
    assert snap.measured_angle == pytest.approx(0.1, abs=1e-4)
    assert Fault.ECU_OVERRIDE in snap.faults  # the readiness came with the angle


# -- root causes apart from their symptoms (issue 10 item 9) --------------------------------


def _status_reply(w: World, now: float) -> dict[str, object]:
    from implementd.protocol.control import ControlHandler

    reply = ControlHandler(w.core, {}, state_file=None).handle_line(b'{"cmd": "status"}', now)
    assert isinstance(reply, bytes)
    body = json.loads(reply)
    assert body["ok"], body
    return dict(body)


def test_a_position_jump_is_the_root_of_the_missing_pose_and_its_symptoms(
    world: Callable[..., World],
) -> None:
    """A GNSS position 5 m from dead reckoning every other epoch: the pose is dropped, so there
    is no projection (off_path, tool_deviation); the root is position_jump, in the snapshot, the
    transition reason, CTRL_STATUS and the status reply."""
    w = world().engaged()
    true_pose = w.pose
    jumped = replace(true_pose, y=true_pose.y + 5.0)
    seen: list[Snapshot] = []
    status_codes: list[tuple[Fault | None, Fault | None]] = []
    status_id = w.side.protocol.frame_id(MessageKind.CTRL_STATUS)
    for k in range(60):  # GNSS at 10 Hz, ticks at 50 Hz: the pose alternates every epoch
        w.pose = jumped if (k // 5) % 2 == 0 else true_pose
        snap = w.step(1.2 + k * PERIOD)
        if any(msg.arbitration_id == status_id for msg in snap.frames):
            status = w.side.controller_status
            assert status is not None
            status_codes.append((FAULT_FROM_CODE.get(status.fault), snap.first_fault))
        seen.append(snap)
    assert w.core.counters().gnss["position_jumps"] >= 3
    jumps = [s for s in seen if Fault.POSITION_JUMP in s.faults]
    assert jumps
    for snap in jumps:
        assert snap.faults == {Fault.POSITION_JUMP, Fault.OFF_PATH, Fault.TOOL_DEVIATION}
        assert snap.root_faults == {Fault.POSITION_JUMP}
        assert snap.first_fault is Fault.POSITION_JUMP
        assert not snap.enabled
    # CTRL_STATUS carries the root, never the symptom
    assert (Fault.POSITION_JUMP, Fault.POSITION_JUMP) in status_codes
    assert all(code is first for code, first in status_codes)
    assert Fault.OFF_PATH not in {code for code, _ in status_codes}
    fault_entry = next(s for s in seen if s.mode is Mode.FAULT and s.transitions)
    (transition,) = fault_entry.transitions
    assert transition.roots == {Fault.POSITION_JUMP}
    assert transition.reason.startswith("fault condition: position_jump (symptoms: off_path")


def test_a_gnss_gap_the_supervisor_tolerates_is_dead_reckoned_and_a_longer_one_is_gnss_stale(
    make_daemon_config: Callable[..., DaemonConfig],
    vehicle_side: VehicleSide,
    straight_path: Path,
) -> None:
    """Before: with ``supervisor.gnss_late`` 1.0 s (a slow machine's test rig, a receiver with
    gaps) the pose still aged out 0.5 s after the last epoch (``max_prediction`` had no daemon
    key): the daemon let go on off_path with no root of its own, GNSS not yet called stale. Now
    the dead-reckoning limit follows the GNSS limit (1.1 s here) unless configured."""
    config = make_daemon_config(extra="gnss_late = 1.0\nheading_max_age = 1.1\n")
    w = World(config, vehicle_side, straight_path).engaged()
    assert w.core.estimator.config.max_prediction == pytest.approx(1.1)
    gap = w.run(1.2, 2.0, gnss=False)
    assert all(s.enabled for s in gap), [s.reasons for s in gap if not s.enabled][:1]
    assert not any(Fault.OFF_PATH in s.faults for s in gap)
    longer = w.run(2.0, 2.6, gnss=False)
    last = longer[-1]
    assert not last.enabled
    assert Fault.GNSS_STALE in last.root_faults
    assert Fault.OFF_PATH not in last.root_faults


def test_a_dead_reckoning_limit_below_the_gnss_limit_is_refused(
    make_daemon_config: Callable[..., DaemonConfig],
) -> None:
    with pytest.raises(ConfigError) as refused:
        make_daemon_config(extra="gnss_late = 1.0\n[estimation]\nmax_prediction = 0.5\n")
    assert refused.value.key == "estimation.max_prediction"
    assert "below the GNSS staleness limit 1.1 s" in str(refused.value)
    kept = make_daemon_config(extra="gnss_late = 0.2\n[estimation]\nmax_prediction = 0.4\n")
    assert kept.max_prediction == 0.4
    assert make_daemon_config().max_prediction is None  # the default: max(0.5 s, GNSS limit)


def test_encoder_loss_is_the_root_and_the_lost_projection_its_symptom(
    world: Callable[..., World],
) -> None:
    w = world().engaged()
    w.side.set_silent(MessageKind.STEER_ANGLE_SENSOR, True)
    ticks = w.run(1.2, 1.6)
    last = ticks[-1]
    assert {Fault.ENCODER_STALE, Fault.OFF_PATH, Fault.TOOL_DEVIATION} <= last.faults
    assert last.root_faults == {Fault.ENCODER_STALE}
    assert last.first_fault is Fault.ENCODER_STALE
    reply = _status_reply(w, 1.6)
    assert reply["root_faults"] == ["encoder_stale"]
    faults = reply["faults"]
    assert isinstance(faults, list)
    entries = {str(f["name"]): f for f in faults}
    assert entries["encoder_stale"]["root"] is True
    assert entries["encoder_stale"]["symptom_of"] == []
    assert entries["off_path"]["root"] is False
    assert entries["off_path"]["symptom_of"] == ["encoder_stale"]
    assert entries["tool_deviation"]["symptom_of"] == ["encoder_stale"]
    reasons = [tr.reason for t in ticks for tr in t.transitions if tr.to_mode is Mode.FAULT]
    assert reasons
    assert "(symptoms: " in reasons[0]
    assert reasons[0].startswith("fault condition: encoder_stale")


def test_bus_off_is_the_root_of_the_silent_can_inputs(world: Callable[..., World]) -> None:
    w = world().engaged()
    error = can.Message(is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF, dlc=8, data=bytes(8))
    w.core.on_can_frame(error, 1.2)
    for kind in (
        MessageKind.STEER_ANGLE_SENSOR,
        MessageKind.VEHICLE_SPEED,
        MessageKind.ECU_STATUS,
    ):
        w.side.set_silent(kind, True)
    last = w.run(1.2, 1.8)[-1]
    assert {Fault.CAN_BUS_OFF, Fault.ENCODER_STALE, Fault.ECU_STALE} <= last.faults
    assert last.root_faults == {Fault.CAN_BUS_OFF}
    assert last.first_fault is Fault.CAN_BUS_OFF  # not encoder_stale, first in Fault order
