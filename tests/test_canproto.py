"""Tests for implementd.protocol.can: the DBC, strict encoding, receive validation, bus health.

Oracles independent of the code under test: a bit-by-bit CRC-8 SAE J1850 written here (checked
against the catalogue check value 0x4B), raw frames built with cantools directly from the DBC,
hand decoding of little-endian fields, and the text of python-can's ASC captures.
"""

from __future__ import annotations

import math
import os
import re
import timeit
from collections import Counter
from collections.abc import Callable, Mapping
from enum import Enum
from pathlib import Path
from typing import Any

import can
import cantools
import crc
import pytest
from cantools.database.errors import UnsupportedDatabaseFormatError
from hypothesis import given, settings
from hypothesis import strategies as st

from implementd.core import states, supervisor
from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import LawName
from implementd.core.supervisor import Fault, Mode
from implementd.errors import CanEncodeError, DbcError, ImplementdError
from implementd.io.dbc_file import load_protocol
from implementd.protocol.can import (
    CAN_ERR_ACK,
    CAN_ERR_BUSERROR,
    CAN_ERR_BUSOFF,
    CAN_ERR_CNT,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_OVERFLOW,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_CRTL_RX_WARNING,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_CRTL_TX_WARNING,
    CAN_ERR_PROT,
    CAN_ERR_RESTARTED,
    FAULT_CODE,
    FAULT_FROM_CODE,
    LAW_CODE,
    LAW_FROM_CODE,
    MODE_CODE,
    MODE_FROM_CODE,
    BusHealth,
    BusState,
    CanProtocol,
    CanReceiver,
    ControllerMode,
    ControllerStatus,
    EcuStatus,
    FaultCode,
    Freshness,
    LawCode,
    MessageKind,
    Node,
    RejectReason,
    RollingCounter,
    SetpointCommand,
    SpeedReading,
    SteeringReading,
    _decode_raw,
)

TESTS = Path(__file__).resolve().parent
DBC = TESTS.parent / "dbc" / "implementd.dbc"
FIXTURES = TESTS / "data" / "dbc"
RX = (MessageKind.STEER_ANGLE_SENSOR, MessageKind.VEHICLE_SPEED, MessageKind.ECU_STATUS)
DEG = math.pi / 180.0


CAPTURES = TESTS / "data" / "captures"  # real captures, licences beside them (README there)


@pytest.fixture(scope="module")
def corpora() -> Path:
    assert (CAPTURES / "can").is_dir(), CAPTURES
    assert (CAPTURES / "dbc").is_dir(), CAPTURES
    return CAPTURES


@pytest.fixture(scope="module")
def proto() -> CanProtocol:
    return load_protocol(DBC)


@pytest.fixture(scope="module")
def db() -> cantools.database.Database:
    loaded = cantools.database.load_file(DBC, strict=True)
    assert isinstance(loaded, cantools.database.Database)
    return loaded


# -- independent oracles ----------------------------------------------------------------------


def ref_crc8_j1850(data: bytes) -> int:
    """CRC-8 SAE J1850 bit by bit: poly 0x1D, init 0xFF, xor-out 0xFF, no reflection."""
    reg = 0xFF
    for byte in data:
        reg ^= byte
        for _ in range(8):
            reg = ((reg << 1) ^ 0x1D) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
    return reg ^ 0xFF


def ref_checksum(frame_id: int, data: bytes) -> int:
    """The DBC's definition: ID as 2 bytes little-endian, then payload bytes 0..6."""
    return ref_crc8_j1850(frame_id.to_bytes(2, "little") + data[:7])


def raw_frame(
    db: cantools.database.Database, name: str, raw: dict[str, int], *, good_crc: bool = True
) -> can.Message:
    """A frame built by cantools from raw values, bypassing the protocol's range checks."""
    msg = db.get_message_by_name(name)
    values = {s.name: 0 for s in msg.signals} | raw
    data = bytearray(msg.encode(values, scaling=False, strict=False))
    if good_crc and "CHECKSUM" in values:
        data[7] = ref_checksum(msg.frame_id, bytes(data))
    return can.Message(arbitration_id=msg.frame_id, is_extended_id=False, data=data, dlc=8)


def error_frame(classes: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(is_error_frame=True, arbitration_id=classes, data=data, dlc=len(data))


def half_lsb(db: cantools.database.Database, message: str, signal: str, si: float) -> float:
    sig = db.get_message_by_name(message).get_signal_by_name(signal)
    return float(sig.scale) * si / 2.0 * (1 + 1e-9) + 1e-12


# -- the DBC itself ---------------------------------------------------------------------------


def test_crc_oracle_matches_catalogue_and_crc_package() -> None:
    assert ref_crc8_j1850(b"123456789") == 0x4B  # CRC-8/SAE-J1850 check value
    assert crc.Calculator(crc.Crc8.SAEJ1850.value).checksum(b"123456789") == 0x4B


def test_dbc_is_documented_classic_can_little_endian(db: cantools.database.Database) -> None:
    assert {n.name for n in db.nodes} == {"IMPLEMENTD", "VEHICLE_ECU"}
    assert all(n.comment for n in db.nodes)
    assert db.buses[0].baudrate == 500_000
    for msg in db.messages:
        assert msg.comment, msg.name
        assert msg.length == 8, msg.name
        assert not msg.is_extended_frame, msg.name
        assert not msg.is_fd, msg.name
        assert msg.frame_id <= 0x7FF, msg.name
        assert msg.cycle_time, msg.name
        for sig in msg.signals:
            assert sig.comment, f"{msg.name}.{sig.name} has no CM_"
            assert sig.byte_order == "little_endian", sig.name
            assert sig.minimum is not None, sig.name
            assert sig.maximum is not None, sig.name
            if sig.length > 1 and sig.name not in ("COUNTER", "CHECKSUM") and not sig.choices:
                assert sig.unit, f"{msg.name}.{sig.name} has no unit"


def test_protocol_exposes_dbc_ids_cycle_times_and_directions(
    proto: CanProtocol, db: cantools.database.Database
) -> None:
    for kind in MessageKind:
        msg = db.get_message_by_name(kind.value)
        assert proto.frame_id(kind) == msg.frame_id
        assert msg.cycle_time is not None
        assert proto.cycle_time(kind) == pytest.approx(msg.cycle_time / 1000.0)
        assert (kind in proto.sent_by(Node.IMPLEMENTD)) == (msg.senders == ["IMPLEMENTD"])
    assert set(proto.received_by(Node.IMPLEMENTD)) == set(RX)
    assert proto.bitrate == 500_000


@pytest.mark.parametrize(
    ("table", "inverse", "domain", "wire", "unmapped"),
    [
        (MODE_CODE, MODE_FROM_CODE, Mode, ControllerMode, set()),
        (LAW_CODE, LAW_FROM_CODE, LawName, LawCode, set()),
        (FAULT_CODE, FAULT_FROM_CODE, Fault, FaultCode, {FaultCode.NONE, FaultCode.INTERNAL}),
    ],
)
def test_wire_code_tables_are_complete_and_one_to_one(
    table: Mapping[Any, Any],
    inverse: Mapping[Any, Any],
    domain: type[Enum],
    wire: type[Enum],
    unmapped: set[Any],
) -> None:
    """Every domain member has exactly one wire code, and every wire code but the reserved ones
    one domain member: adding a Fault without a FAULT_CODE entry fails here, not on the bus."""
    assert set(table) == set(domain)
    assert len(set(table.values())) == len(table)
    assert set(table.values()) | unmapped == set(wire)
    assert {code: member for member, code in table.items()} == dict(inverse)


def test_bus_state_is_the_domain_enum() -> None:
    """One definition: the CAN side and the supervisor use the same BusState."""
    assert BusState is states.BusState
    assert supervisor.BusState is states.BusState


# -- loading failures -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fixture", "needles", "n_problems"),
    [
        ("missing_signal.dbc", ["STEER_CMD.STEER_ENABLE", "missing"], 1),
        ("missing_message.dbc", ["STEER_ANGLE_SENSOR", "missing"], 1),
        ("coarse_angle.dbc", ["WHEEL_ANGLE", "coarser"], 1),
        ("big_endian.dbc", ["VEHICLE_SPEED.SPEED", "little-endian"], 1),
        ("enum_mismatch.dbc", ["CTRL_MODE", "FAILSAFE", "ControllerMode"], 1),
        ("extended_id.dbc", ["STEER_CMD", "11-bit"], 1),
        ("two_problems.dbc", ["STEER_CMD.COUNTER", "3 bits", "IMPL_TS", "14-bit"], 2),
        ("overlapping.dbc", ["cantools refuses", "overlapping", "SPEED_VALID"], None),
        ("not_a_dbc.dbc", ["cantools refuses"], None),
    ],
)
def test_broken_fixture_is_refused_naming_file_and_problem(
    fixture: str, needles: list[str], n_problems: int | None
) -> None:
    path = FIXTURES / fixture
    with pytest.raises(DbcError) as info:
        load_protocol(path)
    text = str(info.value)
    assert str(path) in text
    for needle in needles:
        assert needle in text
    if n_problems is not None:  # the fixture breaks exactly this, nothing else
        assert len(text.split("unusable DBC: ", 1)[1].split("; ")) == n_problems
    else:
        assert isinstance(info.value.__cause__, UnsupportedDatabaseFormatError)


def test_missing_file_and_directory_are_dbc_errors(tmp_path: Path) -> None:
    for path in (tmp_path / "absent.dbc", tmp_path):
        with pytest.raises(DbcError, match=re.escape(str(path))) as info:
            load_protocol(path)
        assert isinstance(info.value, ImplementdError)
        assert isinstance(info.value, ValueError)
        assert isinstance(info.value.__cause__, OSError)


def test_tesla_dbc_is_refused_by_cantools(corpora: Path) -> None:
    path = corpora / "dbc" / "tesla_can.dbc"
    for strict in (True, False):  # cantools refuses it outright, strict or not
        with pytest.raises(UnsupportedDatabaseFormatError):
            cantools.database.load_file(path, strict=strict)
    with pytest.raises(DbcError, match=r"tesla_can\.dbc.*cantools refuses.*VAL_") as info:
        load_protocol(path)
    assert isinstance(info.value.__cause__, UnsupportedDatabaseFormatError)


def test_toyota_dbc_loads_only_without_strict_so_it_is_refused(corpora: Path) -> None:
    path = corpora / "dbc" / "_toyota_2017.dbc"
    loaded = cantools.database.load_file(path, strict=False)
    assert isinstance(loaded, cantools.database.Database)
    assert loaded.get_message_by_name("STEER_ANGLE_SENSOR")
    with pytest.raises(DbcError, match=r"_toyota_2017\.dbc.*overlapping"):
        load_protocol(path)


def test_nissan_dbc_loads_strictly_but_lacks_our_messages(corpora: Path) -> None:
    path = corpora / "dbc" / "_nissan_common.dbc"
    cantools.database.load_file(path, strict=True)  # a valid DBC...
    with pytest.raises(DbcError) as info:  # ...but not ours
        load_protocol(path)
    text = str(info.value)
    assert "_nissan_common.dbc" in text
    for name in ("STEER_CMD", "VEHICLE_SPEED", "ECU_STATUS", "CTRL_STATUS"):
        assert f"message {name} is missing" in text
    # its STEER_ANGLE_SENSOR has the same name as ours but not the layout
    assert "STEER_ANGLE_SENSOR is 5 bytes long" in text


# -- encoding ---------------------------------------------------------------------------------


def test_setpoint_bytes_decoded_by_hand(proto: CanProtocol, db: cantools.database.Database) -> None:
    scale = db.get_message_by_name("STEER_CMD").get_signal_by_name("STEER_ANGLE_REQ").scale
    for deg, enable, counter in ((12.345, True, 3), (-0.5, False, 15), (0.0, True, 0)):
        msg = proto.encode_setpoint(math.radians(deg), enable, counter)
        data = bytes(msg.data)
        assert msg.arbitration_id == proto.frame_id(MessageKind.STEER_CMD) == 0x100
        assert not msg.is_extended_id
        assert not msg.is_fd
        assert msg.dlc == len(data) == 8
        assert int.from_bytes(data[0:2], "little", signed=True) == round(deg / scale)
        assert data[2] == int(enable)
        assert data[3:6] == bytes(3)
        assert data[6] == counter
        assert data[7] == ref_checksum(0x100, data)


def test_rolling_counter_wraps_and_validates() -> None:
    counter = RollingCounter(14)
    seen = []
    for _ in range(4):
        seen.append(counter.value)
        counter = counter.next()
    assert seen == [14, 15, 0, 1]
    for bad in (16, -1, True, 1.0):
        with pytest.raises(CanEncodeError):
            RollingCounter(bad)  # type: ignore[arg-type]  # bad types on purpose


def test_counter_argument_validated(proto: CanProtocol) -> None:
    assert proto.encode_setpoint(0.0, True, RollingCounter(9)).data[6] == 9
    for bad in (16, -1, True, 2.0, None):
        with pytest.raises(CanEncodeError):
            proto.encode_setpoint(0.0, True, bad)  # type: ignore[arg-type]  # bad types on purpose


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_never_encode(proto: CanProtocol, bad: float) -> None:
    geo = ImplementGeometry(-2.5, -0.5)
    calls: list[Callable[[], object]] = [
        lambda: proto.encode_setpoint(bad, True, 0),
        lambda: proto.encode_steering_angle(bad, True, 0),
        lambda: proto.encode_speed(bad, True, 0),
        lambda: proto.encode_status(
            mode=ControllerMode.ENGAGED,
            law=LawCode.BACKSTEPPING,
            fault=FaultCode.NONE,
            y_t=bad,
            geometry=geo,
            counter=0,
        ),
    ]
    for call in calls:
        with pytest.raises(CanEncodeError):
            call()


def _limits(db: cantools.database.Database, message: str, signal: str) -> tuple[float, float]:
    sig = db.get_message_by_name(message).get_signal_by_name(signal)
    assert sig.minimum is not None
    assert sig.maximum is not None
    return float(sig.minimum), float(sig.maximum)


@given(st.floats(0.0, 200.0), st.booleans(), st.booleans())
def test_out_of_range_is_refused_never_clipped(
    proto: CanProtocol, db: cantools.database.Database, excess: float, negative: bool, speed: bool
) -> None:
    if speed:
        lo, hi = _limits(db, "VEHICLE_SPEED", "SPEED")
        value = (lo - 1e-3 - excess) if negative else (hi + 1e-3 + excess)
        with pytest.raises(CanEncodeError, match="SPEED"):
            proto.encode_speed(value, True, 0)
    else:
        lo, hi = _limits(db, "STEER_CMD", "STEER_ANGLE_REQ")
        deg = (lo - 1e-3 - excess) if negative else (hi + 1e-3 + excess)
        with pytest.raises(CanEncodeError, match="STEER_ANGLE_REQ"):
            proto.encode_setpoint(math.radians(deg), True, 0)


def test_status_out_of_range_and_bad_enum(
    proto: CanProtocol, db: cantools.database.Database
) -> None:
    _lo, hi = _limits(db, "CTRL_STATUS", "Y_T")
    kwargs: dict[str, Any] = {
        "mode": ControllerMode.ENGAGED,
        "law": LawCode.CLASSICAL,
        "fault": FaultCode.NONE,
        "geometry": ImplementGeometry(1.0, 0.0),
        "counter": 0,
    }
    proto.encode_status(y_t=hi / 1000.0, **kwargs)
    with pytest.raises(CanEncodeError, match="Y_T"):
        proto.encode_status(y_t=hi / 1000.0 + 0.01, **kwargs)
    bare_int: Any = 7  # not a ControllerMode: what the test is about, so typed as Any
    with pytest.raises(CanEncodeError):
        proto.encode_status(y_t=0.0, **(kwargs | {"mode": bare_int}))


def _rx_one(proto: CanProtocol, node: Node, msg: can.Message) -> object:
    verdict = CanReceiver(proto, node=node).classify(msg, 1.0)
    assert verdict.reason is None, verdict
    return verdict.reading


angles_deg = st.floats(-40.0, 40.0)
counters = st.integers(0, 15)


@given(angles_deg, st.booleans(), counters)
def test_setpoint_round_trip(
    proto: CanProtocol, db: cantools.database.Database, deg: float, enable: bool, counter: int
) -> None:
    got = _rx_one(proto, Node.VEHICLE_ECU, proto.encode_setpoint(deg * DEG, enable, counter))
    assert isinstance(got, SetpointCommand)
    assert abs(got.angle - deg * DEG) <= half_lsb(db, "STEER_CMD", "STEER_ANGLE_REQ", DEG)
    assert (got.enable, got.counter, got.received_at) == (enable, counter, 1.0)


@given(angles_deg, counters)
def test_steering_angle_round_trip(
    proto: CanProtocol, db: cantools.database.Database, deg: float, counter: int
) -> None:
    got = _rx_one(proto, Node.IMPLEMENTD, proto.encode_steering_angle(deg * DEG, True, counter))
    assert isinstance(got, SteeringReading)
    assert abs(got.angle - deg * DEG) <= half_lsb(db, "STEER_ANGLE_SENSOR", "WHEEL_ANGLE", DEG)
    assert got.counter == counter


@given(st.floats(-30.0, 30.0), counters)
def test_speed_round_trip(
    proto: CanProtocol, db: cantools.database.Database, speed: float, counter: int
) -> None:
    got = _rx_one(proto, Node.IMPLEMENTD, proto.encode_speed(speed, True, counter))
    assert isinstance(got, SpeedReading)
    assert abs(got.speed - speed) <= half_lsb(db, "VEHICLE_SPEED", "SPEED", 1.0)
    assert got.counter == counter


@given(st.booleans(), st.booleans(), st.booleans(), counters)
def test_ecu_status_round_trip(
    proto: CanProtocol, avail: bool, override: bool, fault: bool, counter: int
) -> None:
    msg = proto.encode_ecu_status(
        autosteer_available=avail, override=override, fault=fault, counter=counter
    )
    got = _rx_one(proto, Node.IMPLEMENTD, msg)
    assert got == EcuStatus(avail, override, fault, counter, 1.0)


@given(
    st.sampled_from(ControllerMode),
    st.sampled_from(LawCode),
    st.sampled_from(FaultCode),
    st.none() | st.floats(-32.0, 32.0),
    st.floats(-50.0, 50.0),
    st.floats(-50.0, 50.0),
    counters,
)
def test_controller_status_round_trip(
    proto: CanProtocol,
    db: cantools.database.Database,
    mode: ControllerMode,
    law: LawCode,
    fault: FaultCode,
    y_t: float | None,
    ts: float,
    ty: float,
    counter: int,
) -> None:
    msg = proto.encode_status(
        mode=mode,
        law=law,
        fault=fault,
        y_t=y_t,
        geometry=ImplementGeometry(ts, ty),
        counter=counter,
    )
    got = _rx_one(proto, Node.VEHICLE_ECU, msg)
    assert isinstance(got, ControllerStatus)
    assert (got.mode, got.law, got.fault, got.counter) == (mode, law, fault, counter)
    if y_t is None:
        assert got.y_t is None
    else:
        assert got.y_t is not None
        assert abs(got.y_t - y_t) <= half_lsb(db, "CTRL_STATUS", "Y_T", 1e-3)
    assert abs(got.ts - ts) <= half_lsb(db, "CTRL_STATUS", "IMPL_TS", 1e-2)
    assert abs(got.ty - ty) <= half_lsb(db, "CTRL_STATUS", "IMPL_TY", 1e-2)


def test_range_boundaries_encode_exactly(
    proto: CanProtocol, db: cantools.database.Database
) -> None:
    lo, hi = _limits(db, "STEER_CMD", "STEER_ANGLE_REQ")
    for deg in (lo, hi):
        got = _rx_one(proto, Node.VEHICLE_ECU, proto.encode_setpoint(math.radians(deg), True, 0))
        assert isinstance(got, SetpointCommand)
        assert got.angle == pytest.approx(math.radians(deg), abs=1e-12)


def test_encode_setpoint_is_cheap(proto: CanProtocol) -> None:
    counter = RollingCounter(0)
    number = 2000
    seconds = timeit.timeit(lambda: proto.encode_setpoint(0.1, True, counter), number=number)
    per_call_us = seconds / number * 1e6
    print(f"\nencode_setpoint: {per_call_us:.1f} us/call")
    assert per_call_us < 500.0  # one 50 Hz tick is 20000 us; typical is ~15 us


# -- checksum ---------------------------------------------------------------------------------


@given(st.binary(min_size=8, max_size=8), st.sampled_from([*RX, MessageKind.STEER_CMD]))
def test_checksum_matches_reference_and_crc_package(
    proto: CanProtocol, data: bytes, kind: MessageKind
) -> None:
    fid = proto.frame_id(kind)
    assert proto.checksum(kind, data) == ref_checksum(fid, data)
    payload = fid.to_bytes(2, "little") + data[:7]
    assert proto.checksum(kind, data) == crc.Calculator(crc.Crc8.SAEJ1850.value).checksum(payload)


def test_ctrl_status_has_no_checksum(proto: CanProtocol) -> None:
    with pytest.raises(CanEncodeError, match="no CHECKSUM"):
        proto.checksum(MessageKind.CTRL_STATUS, bytes(8))


@given(angles_deg, counters, st.integers(0, 63))
def test_single_bit_flip_is_detected(
    proto: CanProtocol, deg: float, counter: int, bit: int
) -> None:
    msg = proto.encode_steering_angle(deg * DEG, True, counter)
    data = bytearray(msg.data)
    data[bit // 8] ^= 1 << (bit % 8)
    bad = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=data, dlc=8)
    receiver = CanReceiver(proto)
    verdict = receiver.classify(bad, 0.0)
    assert verdict.reading is None
    assert verdict.reason is RejectReason.BAD_CHECKSUM
    assert receiver.classify(msg, 0.0).reading is not None  # the unflipped frame is fine


@given(st.permutations(list(RX)), counters)
def test_frame_under_another_id_fails_the_checksum(
    proto: CanProtocol, kinds: list[MessageKind], counter: int
) -> None:
    frames = {
        MessageKind.STEER_ANGLE_SENSOR: proto.encode_steering_angle(0.1, True, counter),
        MessageKind.VEHICLE_SPEED: proto.encode_speed(1.0, True, counter),
        MessageKind.ECU_STATUS: proto.encode_ecu_status(
            autosteer_available=True, override=False, fault=False, counter=counter
        ),
    }
    src, dst = kinds[0], kinds[1]
    moved = can.Message(
        arbitration_id=proto.frame_id(dst), is_extended_id=False, data=frames[src].data, dlc=8
    )
    assert CanReceiver(proto).classify(moved, 0.0).reason is RejectReason.BAD_CHECKSUM


# -- receiver: each rejection reason ----------------------------------------------------------


def steer(proto: CanProtocol, counter: int, *, valid: bool = True, deg: float = 5.0) -> can.Message:
    return proto.encode_steering_angle(deg * DEG, valid, counter)


def test_each_structural_rejection_reason(proto: CanProtocol) -> None:
    fid = proto.frame_id(MessageKind.STEER_ANGLE_SENSOR)
    good = steer(proto, 0)
    ext = steer(proto, 0)
    ext.is_extended_id = True
    fd = can.Message(arbitration_id=fid, is_extended_id=False, is_fd=True, data=good.data, dlc=8)
    cases = [
        (good, math.nan, RejectReason.BAD_TIMESTAMP),
        (good, math.inf, RejectReason.BAD_TIMESTAMP),
        (error_frame(CAN_ERR_PROT), 0.0, RejectReason.ERROR_FRAME),
        (
            can.Message(arbitration_id=fid, is_remote_frame=True, dlc=8),
            0.0,
            RejectReason.REMOTE_FRAME,
        ),
        (fd, 0.0, RejectReason.FD_FRAME),
        (
            can.Message(
                arbitration_id=fid, data=good.data, dlc=12, is_extended_id=False, check=False
            ),
            0.0,
            RejectReason.DLC_MISMATCH,
        ),
        (ext, 0.0, RejectReason.EXTENDED_ID),
        (
            can.Message(arbitration_id=0x123, data=good.data, is_extended_id=False),
            0.0,
            RejectReason.UNKNOWN_ID,
        ),
        (proto.encode_setpoint(0.0, True, 0), 0.0, RejectReason.OWN_ID),
        (
            can.Message(arbitration_id=fid, data=good.data[:7], is_extended_id=False),
            0.0,
            RejectReason.WRONG_DLC,
        ),
    ]
    receiver = CanReceiver(proto)
    for msg, t, reason in cases:
        verdict = receiver.classify(msg, t)
        assert (verdict.reading, verdict.reason) == (None, reason), msg
        assert receiver.accept(msg, t) is None
    expected = dict.fromkeys(RejectReason, 0)
    for *_, reason in cases:
        expected[reason] += 2  # classify, then accept
    assert dict(receiver.rejections) == expected
    # none of those touched the steering source's counter or freshness
    status = receiver.source_status(MessageKind.STEER_ANGLE_SENSOR)
    assert status.last_fresh_at is None
    assert status.accepted == 0
    assert status.rejected == {RejectReason.WRONG_DLC: 2}
    got = receiver.accept(good, 0.0)
    assert isinstance(got, SteeringReading)
    assert got.counter == 0


def test_error_frames_reach_the_shared_bus_health(proto: CanProtocol) -> None:
    health = BusHealth()
    receiver = CanReceiver(proto, bus_health=health)
    assert receiver.accept(error_frame(CAN_ERR_BUSOFF), 3.0) is None
    assert health.state is BusState.BUS_OFF
    assert health.counters.error_frames == 1
    assert health.snapshot(3.0).state_since == 3.0


def test_counter_sequence_wraps_and_rejects_repeats(proto: CanProtocol) -> None:
    receiver = CanReceiver(proto)
    t = 0.0
    for c in (13, 14, 15, 0, 1):
        assert receiver.accept(steer(proto, c), t) is not None, c
        t += 0.01
    assert receiver.classify(steer(proto, 1), t).reason is RejectReason.REPEATED_COUNTER
    status = receiver.source_status(MessageKind.STEER_ANGLE_SENSOR)
    assert (status.accepted, status.gaps, status.frames_lost) == (5, 0, 0)


@pytest.mark.parametrize("step", range(2, 16))
def test_counter_jump_is_a_gap_up_to_max_jump_then_stale(proto: CanProtocol, step: int) -> None:
    receiver = CanReceiver(proto)
    assert receiver.accept(steer(proto, 5), 0.0) is not None
    verdict = receiver.classify(steer(proto, (5 + step) % 16), 0.01)
    status = receiver.source_status(MessageKind.STEER_ANGLE_SENSOR)
    if step <= receiver.max_counter_jump:
        assert verdict.reason is None
        assert (status.gaps, status.frames_lost) == (1, step - 1)
    else:
        assert verdict.reason is RejectReason.STALE_COUNTER
        assert (status.gaps, status.frames_lost) == (0, 0)
        # an in-sequence frame after the stale one is accepted
        assert receiver.accept(steer(proto, 6), 0.02) is not None


def test_silence_resynchronises_but_a_frozen_sender_never_does(proto: CanProtocol) -> None:
    period = proto.cycle_time(MessageKind.STEER_ANGLE_SENSOR)
    receiver = CanReceiver(proto)
    resync = receiver.max_counter_jump * period
    assert receiver.accept(steer(proto, 5), 0.0) is not None
    # the same counter again after a silence longer than the resync timeout: accepted
    assert receiver.accept(steer(proto, 5), resync * 1.5) is not None
    assert receiver.source_status(MessageKind.STEER_ANGLE_SENSOR).resyncs == 1
    # a frozen sender repeating one frame every period for 1 s is never silent
    t0 = resync * 1.5
    frozen = steer(proto, 5, deg=7.0)
    for i in range(1, 101):
        assert receiver.accept(frozen, t0 + i * period) is None
    status = receiver.source_status(MessageKind.STEER_ANGLE_SENSOR)
    assert status.rejected[RejectReason.REPEATED_COUNTER] == 100
    assert status.resyncs == 1
    assert status.freshness(t0 + 100 * period, timeout=0.1) is Freshness.STALE


def test_resync_timeout_can_be_set_per_message(proto: CanProtocol) -> None:
    receiver = CanReceiver(proto, resync_after={MessageKind.STEER_ANGLE_SENSOR: 5.0})
    assert receiver.accept(steer(proto, 5), 0.0) is not None
    assert receiver.classify(steer(proto, 5), 4.0).reason is RejectReason.REPEATED_COUNTER
    assert receiver.accept(steer(proto, 5), 9.5) is not None  # 5.5 s after the last frame
    with pytest.raises(ValueError, match="resync_after"):
        CanReceiver(proto, resync_after={MessageKind.VEHICLE_SPEED: 0.0})
    with pytest.raises(ValueError, match="max_counter_jump"):
        CanReceiver(proto, max_counter_jump=16)


def test_invalid_flag_is_distinct_from_stale(proto: CanProtocol) -> None:
    receiver = CanReceiver(proto)
    kind = MessageKind.STEER_ANGLE_SENSOR
    assert receiver.source_status(kind).freshness(0.0, 0.1) is Freshness.NO_DATA
    assert receiver.accept(steer(proto, 0), 0.00) is not None
    assert receiver.source_status(kind).freshness(0.05, 0.1) is Freshness.OK
    verdict = receiver.classify(steer(proto, 1, valid=False), 0.01)
    assert (verdict.reading, verdict.reason) == (None, RejectReason.INVALID_FLAG)
    status = receiver.source_status(kind)
    assert status.reports_invalid
    assert not status.latest_value_ok
    assert status.last_invalid_at == 0.01
    assert status.last_accepted_at == 0.0
    assert status.freshness(0.05, 0.1) is Freshness.REPORTS_INVALID
    assert status.freshness(0.2, 0.1) is Freshness.STALE
    # a valid frame again clears it; invalid frames still advance the counter
    assert receiver.classify(steer(proto, 1), 0.02).reason is RejectReason.REPEATED_COUNTER
    assert receiver.accept(steer(proto, 2), 0.03) is not None
    assert receiver.source_status(kind).freshness(0.05, 0.1) is Freshness.OK
    assert receiver.source_status(kind).latest_value_ok
    speed = proto.encode_speed(3.0, False, 0)
    assert receiver.classify(speed, 0.0).reason is RejectReason.INVALID_FLAG


raw_angle_outside = st.integers(-32768, -8001) | st.integers(8001, 32767)


@given(raw_angle_outside, counters)
def test_decoded_value_beyond_dbc_range_is_rejected(
    proto: CanProtocol, db: cantools.database.Database, raw: int, counter: int
) -> None:
    lo, hi = _limits(db, "STEER_ANGLE_SENSOR", "WHEEL_ANGLE")
    assert not lo <= raw * 0.005 <= hi  # premise: the raw value lies outside [min|max]
    msg = raw_frame(
        db, "STEER_ANGLE_SENSOR", {"WHEEL_ANGLE": raw, "WHEEL_ANGLE_VALID": 1, "COUNTER": counter}
    )
    receiver = CanReceiver(proto)
    verdict = receiver.classify(msg, 0.0)
    assert (verdict.reading, verdict.reason) == (None, RejectReason.OUT_OF_RANGE)
    status = receiver.source_status(MessageKind.STEER_ANGLE_SENSOR)
    assert status.freshness(0.0, 0.1) is Freshness.VALUE_REJECTED


def test_raw_frame_helper_agrees_with_the_encoder(
    proto: CanProtocol, db: cantools.database.Database
) -> None:
    ours = proto.encode_steering_angle(math.radians(8000 * 0.005), True, 4)
    theirs = raw_frame(
        db, "STEER_ANGLE_SENSOR", {"WHEEL_ANGLE": 8000, "WHEEL_ANGLE_VALID": 1, "COUNTER": 4}
    )
    assert ours.data == theirs.data


def test_enum_outside_value_table_is_rejected(
    proto: CanProtocol, db: cantools.database.Database
) -> None:
    receiver = CanReceiver(proto, node=Node.VEHICLE_ECU)
    base = {"CTRL_MODE": 2, "CTRL_LAW": 1, "FAULT_CODE": 0, "COUNTER": 0}
    assert receiver.accept(raw_frame(db, "CTRL_STATUS", base), 0.0) is not None
    unused_fault = min(set(range(256)) - {int(f) for f in FaultCode})
    for i, bad in enumerate(({"CTRL_MODE": 5}, {"CTRL_LAW": 7}, {"FAULT_CODE": unused_fault})):
        frame = raw_frame(db, "CTRL_STATUS", base | bad | {"COUNTER": i + 1})
        assert receiver.classify(frame, 0.01 * (i + 1)).reason is RejectReason.OUT_OF_RANGE


@settings(max_examples=300)
@given(
    st.integers(0, 0x1FFFFFFF),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.binary(max_size=8),
    st.integers(0, 15),
    st.floats(allow_nan=True, allow_infinity=True),
)
def test_arbitrary_frames_never_raise(
    proto: CanProtocol,
    arb: int,
    ext: bool,
    remote: bool,
    err: bool,
    data: bytes,
    dlc: int,
    t: float,
) -> None:
    msg = can.Message(
        arbitration_id=arb if ext else arb & 0x7FF,
        is_extended_id=ext,
        is_remote_frame=remote,
        is_error_frame=err,
        data=data,
        dlc=dlc,
        check=False,
    )
    receiver = CanReceiver(proto)
    verdict = receiver.classify(msg, t)
    assert (verdict.reading is None) != (verdict.reason is None)
    assert sum(receiver.rejections.values()) == (verdict.reason is not None)
    if verdict.reading is not None:  # only a fully valid frame of ours gets through
        assert msg.arbitration_id in {proto.frame_id(k) for k in RX}
        assert not ext
        assert bytes(msg.data)[7] == ref_checksum(msg.arbitration_id, bytes(msg.data))


# -- real captures (python-can test data) -----------------------------------------------------


def _replay(receiver: CanReceiver, path: Path) -> list[can.Message]:
    msgs = list(can.LogReader(path))
    for i, msg in enumerate(msgs):
        # received_at is our monotonic clock, never the log's timestamps
        assert receiver.accept(msg, 100.0 + 0.001 * i) is None
    return msgs


def _asc_counts(path: Path) -> Counter[str]:
    counts: Counter[str] = Counter()
    for line in path.read_text(errors="replace").splitlines():
        tokens = line.split()
        if "ErrorFrame" in tokens:
            counts["error"] += 1
        elif len(tokens) > 4 and tokens[3] in ("Rx", "Tx") and tokens[4] in ("d", "r"):
            counts["remote" if tokens[4] == "r" else "data"] += 1
            counts["extended"] += tokens[4] == "d" and tokens[2].endswith("x")
    return counts


@pytest.mark.parametrize("name", ["logfile_errorframes.asc", "test_CanErrorFrames.asc"])
def test_logged_error_frames_reach_bus_health_never_readings(corpora: Path, name: str) -> None:
    path = corpora / "can" / name
    proto = load_protocol(DBC)
    health = BusHealth()
    receiver = CanReceiver(proto, bus_health=health)
    msgs = _replay(receiver, path)
    expected = _asc_counts(path)
    assert expected["error"] > 0
    assert health.counters.error_frames == expected["error"]
    assert receiver.rejections[RejectReason.ERROR_FRAME] == expected["error"]
    assert receiver.rejections[RejectReason.REMOTE_FRAME] == expected["remote"]
    assert receiver.rejections[RejectReason.EXTENDED_ID] == expected["extended"]
    assert sum(receiver.rejections.values()) == len(msgs)
    # Vector ErrorFrame lines carry no SocketCAN error class, and python-can's ASCReader drops
    # the "chip status error passive" lines, so the controller state is not known from them.
    assert health.counters.unspecified == expected["error"]
    assert health.state is BusState.ERROR_ACTIVE


def test_issue_1299_dlc_disagreeing_with_data_is_rejected(corpora: Path) -> None:
    proto = load_protocol(DBC)
    msgs = list(can.LogReader(corpora / "can" / "issue_1299.asc"))
    ours = {proto.frame_id(k) for k in MessageKind}
    assert not ours & {m.arbitration_id for m in msgs}  # premise: none of its IDs is ours
    receiver = CanReceiver(proto)
    odd = [m for m in msgs if m.dlc != len(m.data)]
    assert len(odd) == 1
    assert odd[0].arbitration_id == 0x3FF
    for i, msg in enumerate(msgs):
        expected = RejectReason.DLC_MISMATCH if msg in odd else RejectReason.UNKNOWN_ID
        assert receiver.classify(msg, float(i)).reason is expected
    # the same malformed frame under our steering ID is still not decoded
    readdressed = can.Message(
        arbitration_id=proto.frame_id(MessageKind.STEER_ANGLE_SENSOR),
        is_extended_id=False,
        data=odd[0].data,
        dlc=odd[0].dlc,
        check=False,
    )
    assert receiver.classify(readdressed, 10.0).reason is RejectReason.DLC_MISMATCH


# -- bus health -------------------------------------------------------------------------------


def crtl(status: int) -> can.Message:
    return error_frame(CAN_ERR_CRTL, bytes([0, status, 0, 0, 0, 0, 0, 0]))


def test_bus_health_state_transitions() -> None:
    health = BusHealth()
    assert health.state is BusState.ERROR_ACTIVE
    steps = [
        (crtl(CAN_ERR_CRTL_RX_WARNING), BusState.ERROR_WARNING),
        (crtl(CAN_ERR_CRTL_TX_WARNING), BusState.ERROR_WARNING),
        (crtl(CAN_ERR_CRTL_TX_PASSIVE), BusState.ERROR_PASSIVE),
        (crtl(CAN_ERR_CRTL_ACTIVE), BusState.ERROR_ACTIVE),
        (crtl(CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_RX_WARNING), BusState.ERROR_PASSIVE),
        (crtl(CAN_ERR_CRTL_RX_OVERFLOW), BusState.ERROR_PASSIVE),  # overflow: no state news
        (error_frame(CAN_ERR_BUSOFF), BusState.BUS_OFF),
        (error_frame(CAN_ERR_PROT | CAN_ERR_BUSERROR), BusState.BUS_OFF),
        (error_frame(CAN_ERR_RESTARTED), BusState.ERROR_ACTIVE),
    ]
    for i, (msg, state) in enumerate(steps):
        health.on_error_frame(msg, float(i))
        assert health.state is state, i
    counters = health.counters
    assert counters.error_frames == len(steps)
    assert (counters.controller, counters.bus_off, counters.restarted) == (6, 1, 1)
    assert (counters.protocol, counters.bus_error, counters.rx_overflow) == (1, 1, 1)
    assert health.snapshot(9.0).state_since == 8.0


def test_bus_health_error_counters_and_malformed_frames() -> None:
    health = BusHealth()
    health.on_error_frame(error_frame(CAN_ERR_CNT | CAN_ERR_ACK, bytes([0] * 6 + [100, 7])), 1.0)
    snap = health.snapshot(1.0)
    assert (snap.tx_error_count, snap.rx_error_count) == (100, 7)
    assert snap.counters.no_ack == 1
    health.on_error_frame(error_frame(CAN_ERR_CRTL, b""), 2.0)  # CRTL without data[1]
    health.on_error_frame(error_frame(CAN_ERR_CNT, b"\x00"), 2.0)
    assert health.counters.malformed == 2
    assert health.state is BusState.ERROR_ACTIVE
    assert health.snapshot(2.0).last_error_frame_at == 2.0


def test_send_failure_window() -> None:
    health = BusHealth(send_failure_window=1.0)
    assert not health.snapshot(0.0).recent_send_failure
    health.send_ok(9.0)
    health.send_failed("ENOBUFS", 10.0)
    snap = health.snapshot(10.5)
    assert snap.recent_send_failure
    assert snap.last_send_failure_reason == "ENOBUFS"
    assert (snap.counters.send_ok, snap.counters.send_failed) == (1, 1)
    assert not health.send_failed_within(11.5)
    assert health.send_failed_within(11.5, window=2.0)
    health.send_ok(12.0)
    assert health.snapshot(12.0).last_send_ok_at == 12.0
    with pytest.raises(ValueError, match="send_failure_window"):
        BusHealth(send_failure_window=0.0)


@given(st.lists(st.tuples(st.integers(0, 0x3FF), st.binary(max_size=8)), max_size=30))
def test_bus_health_never_raises(frames: list[tuple[int, bytes]]) -> None:
    health = BusHealth()
    for i, (classes, data) in enumerate(frames):
        health.on_error_frame(error_frame(classes, data), float(i))
    assert health.counters.error_frames == len(frames)
    assert health.state in BusState
    if frames and frames[-1][0] & CAN_ERR_BUSOFF:
        assert health.state is BusState.BUS_OFF


# -- kernel filters ---------------------------------------------------------------------------


def test_receive_filters_pass_only_incoming_ids(proto: CanProtocol) -> None:
    filters = proto.receive_filters()
    assert {f["can_id"] for f in filters} == {proto.frame_id(k) for k in RX}
    assert all(f["can_mask"] == 0x7FF and f["extended"] is False for f in filters)
    vehicle = {f["can_id"] for f in proto.receive_filters(Node.VEHICLE_ECU)}
    assert vehicle == {proto.frame_id(k) for k in proto.sent_by(Node.IMPLEMENTD)}
    # python-can accepts them and filters with them (virtual bus: software filtering)
    channel = f"canproto-test-{os.getpid()}"
    with (
        can.Bus(interface="virtual", channel=channel) as tx,
        can.Bus(interface="virtual", channel=channel, can_filters=filters) as rx,
    ):
        tx.send(proto.encode_setpoint(0.0, True, 0))
        tx.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8)))
        tx.send(steer(proto, 3))
        got = rx.recv(timeout=1.0)
        assert got is not None
        assert got.arbitration_id == proto.frame_id(RX[0])
        assert rx.recv(timeout=0.05) is None


# -- the table-free codec against cantools ------------------------------------------------------


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(list(MessageKind)), st.data())
def test_fast_codec_agrees_with_cantools_strict_encode_and_decode(
    proto: CanProtocol, db: cantools.database.Database, kind: MessageKind, data: st.DataObject
) -> None:
    """Frame for frame: the same bytes as cantools' strict encode (plus our CRC) for values in,
    at and just outside each signal's range (its 1e-6 LSB tolerance included), the same
    refusals, and the same raw fields on decode."""
    message = db.get_message_by_name(kind.value)
    physical: dict[str, float | int] = {}
    for sig in message.signals:
        if sig.name == "CHECKSUM":
            physical[sig.name] = 0
            continue
        lo = float(sig.minimum if sig.minimum is not None else 0)
        hi = float(sig.maximum if sig.maximum is not None else (1 << sig.length) - 1)
        tol = abs(float(sig.scale)) * 1e-6
        edges = [lo, hi, lo - tol / 2, hi + tol / 2, lo - 2 * tol, hi + 2 * tol]
        if sig.scale == 1 and sig.offset == 0:
            value: st.SearchStrategy[float | int] = st.integers(int(lo) - 1, int(hi) + 1)
        else:
            span = (hi - lo) or 1.0
            value = st.floats(lo - 0.01 * span, hi + 0.01 * span)
        physical[sig.name] = data.draw(st.one_of(value, st.sampled_from(edges)))
    try:
        expected: bytes | None = bytes(message.encode(physical, scaling=True, strict=True))
    except (cantools.database.EncodeError, ValueError, KeyError, TypeError, OverflowError):
        expected = None
    try:
        got: bytes | None = bytes(proto._encode(kind, dict(physical)).data)
    except CanEncodeError:
        got = None
    k = proto._codecs[kind].checksum_byte
    if expected is not None and k is not None:
        payload = bytearray(expected)
        payload[k] = proto.checksum(kind, payload)
        expected = bytes(payload)
    assert got == expected, physical
    if expected is not None:
        raw = message.decode(expected, decode_choices=False, scaling=False)
        assert _decode_raw(proto._codecs[kind].fields, expected) == raw


# -- the receive path's compiled plans against cantools ------------------------------------------

_SI_PER_UNIT = {"deg": DEG, "m/s": 1.0, "mm": 1e-3, "cm": 1e-2, "": 1.0}
_RX_NODE = {
    MessageKind.STEER_ANGLE_SENSOR: Node.IMPLEMENTD,
    MessageKind.VEHICLE_SPEED: Node.IMPLEMENTD,
    MessageKind.ECU_STATUS: Node.IMPLEMENTD,
    MessageKind.STEER_CMD: Node.VEHICLE_ECU,
    MessageKind.CTRL_STATUS: Node.VEHICLE_ECU,
}


def expected_verdict(
    db: cantools.database.Database, kind: MessageKind, payload: bytes, t: float
) -> tuple[RejectReason | None, object]:
    """What a first frame of ``payload`` must give, from cantools' decode and the DBC alone."""
    message = db.get_message_by_name(kind.value)
    raw: Any = message.decode(payload, decode_choices=False, scaling=False)  # name -> int
    phys: Any = message.decode(payload, decode_choices=False, scaling=True)  # name -> number
    flag = {
        MessageKind.STEER_ANGLE_SENSOR: "WHEEL_ANGLE_VALID",
        MessageKind.VEHICLE_SPEED: "SPEED_VALID",
    }.get(kind)
    if flag is not None and raw[flag] == 0:
        return RejectReason.INVALID_FLAG, None
    for sig in message.signals:
        tol = abs(float(sig.scale)) * 1e-6
        if sig.choices and raw[sig.name] not in sig.choices:
            return RejectReason.OUT_OF_RANGE, None
        lo, hi = float(sig.minimum or 0.0), float(sig.maximum or 0.0)  # every signal has both
        if not lo - tol <= phys[sig.name] <= hi + tol:
            return RejectReason.OUT_OF_RANGE, None

    def si(name: str) -> Any:
        unit = message.get_signal_by_name(name).unit or ""
        return pytest.approx(phys[name] * _SI_PER_UNIT[unit], rel=1e-12, abs=1e-15)

    counter = raw["COUNTER"]
    if kind is MessageKind.STEER_ANGLE_SENSOR:
        return None, SteeringReading(si("WHEEL_ANGLE"), counter, t)
    if kind is MessageKind.VEHICLE_SPEED:
        return None, SpeedReading(si("SPEED"), counter, t)
    if kind is MessageKind.ECU_STATUS:
        available, override = bool(raw["AUTOSTEER_AVAILABLE"]), bool(raw["OPERATOR_OVERRIDE"])
        return None, EcuStatus(available, override, bool(raw["ECU_FAULT"]), counter, t)
    if kind is MessageKind.STEER_CMD:
        return None, SetpointCommand(si("STEER_ANGLE_REQ"), bool(raw["STEER_ENABLE"]), counter, t)
    return None, ControllerStatus(
        ControllerMode(raw["CTRL_MODE"]),
        LawCode(raw["CTRL_LAW"]),
        FaultCode(raw["FAULT_CODE"]),
        si("Y_T") if raw["Y_T_VALID"] else None,
        si("IMPL_TS"),
        si("IMPL_TY"),
        counter,
        t,
    )


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(list(MessageKind)), st.binary(min_size=8, max_size=8), st.booleans())
def test_receiver_agrees_with_cantools_decode(
    proto: CanProtocol,
    db: cantools.database.Database,
    kind: MessageKind,
    payload: bytes,
    small: bool,
) -> None:
    """Any payload (with its CRC) of every message: the reason, the reading's type and values
    are what cantools' decode of the DBC says, and the counters say the same."""
    data = bytearray(payload)
    if small:  # a value well inside the range and the validity flag set, so most are accepted
        data[0], data[1], data[2] = data[0], data[1] & 0x07, data[2] | 0x01
    if proto._codecs[kind].checksum_byte is not None:
        data[7] = proto.checksum(kind, data)
    msg = can.Message(arbitration_id=proto.frame_id(kind), is_extended_id=False, data=data, dlc=8)
    receiver = CanReceiver(proto, node=_RX_NODE[kind])
    verdict = receiver.classify(msg, 2.5)
    reason, reading = expected_verdict(db, kind, bytes(data), 2.5)
    assert (verdict.reason, verdict.kind, verdict.extra) == (reason, kind, ())
    assert verdict.reading == reading
    assert type(verdict.reading) is type(reading)
    status = receiver.source_status(kind)
    assert status.accepted == (reason is None)
    assert status.last_fresh_at == 2.5
    assert status.last_outcome is reason
    assert dict(status.rejected) == ({} if reason is None else {reason: 1})


@given(st.binary(max_size=4), st.binary(min_size=1, max_size=12), st.integers(0, 11))
def test_crc_resumed_after_a_prefix_equals_the_crc_of_the_joined_bytes(
    proto: CanProtocol, prefix: bytes, data: bytes, skip: int
) -> None:
    crc8 = proto._crc
    skip %= len(data)
    joined = prefix + data[:skip] + data[skip + 1 :]
    assert crc8.resume_skipping(crc8.register(prefix), data, skip) == crc8(joined)
    assert crc8(joined) == ref_crc8_j1850(joined)
