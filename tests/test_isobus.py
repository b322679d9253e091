"""Tests for implementd.protocol.isobus: identifiers, NAME, address claim, guidance codecs.

Oracles independent of the code under test: identifiers and payloads taken from AgIsoStack++'s
own tests (test/guidance_tests.cpp, test/can_name_tests.cpp, test/address_claim_tests.cpp at
commit 509a920cadff634612e8972158e1c293c9f372c7), fields packed by hand here from the ISO
11783-5/-7 layouts, and python-can's virtual interface carrying real ``can.Message`` frames
between independent state machines.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from implementd.errors import CanEncodeError, ConfigError
from implementd.protocol.isobus import (
    CURVATURE_OFFSET,
    GLOBAL_ADDRESS,
    MAX_CURVATURE,
    MIN_CURVATURE,
    NULL_ADDRESS,
    PGN_ADDRESS_CLAIMED,
    PGN_GUIDANCE_MACHINE_STATUS,
    PGN_GUIDANCE_SYSTEM_COMMAND,
    PGN_REQUEST,
    PGN_WHEEL_BASED_SPEED,
    RAW_MAX_VALID_16,
    AddressClaimer,
    ClaimState,
    CommandStatus,
    GuidanceClient,
    Identifier,
    IsobusReject,
    IsobusSettings,
    LimitStatus,
    Lockout,
    MachineStatus,
    Name,
    ReceivedSpeed,
    ReceivedStatus,
    ResetRequest,
    SlotState,
    address_claimed_frame,
    angle_from_curvature,
    arbitration_range,
    curvature_from_angle,
    decode_gms,
    decode_gsc,
    decode_id,
    decode_wbsd,
    encode_gms,
    encode_gsc,
    encode_id,
    encode_wbsd,
    is_due,
    make_frame,
    next_deadline,
    request_frame,
)

# -- helpers -----------------------------------------------------------------------------------


def frame(arbitration_id: int, data: bytes, *, extended: bool = True) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, is_extended_id=extended, data=data)


def claim_from(name: Name, address: int) -> can.Message:
    return address_claimed_frame(name, address)


def pgn_of(msg: can.Message) -> int:
    ident = decode_id(msg.arbitration_id)
    assert ident is not None
    return ident.pgn


def source_of(msg: can.Message) -> int:
    return msg.arbitration_id & 0xFF


class Router:
    """An in-memory bus for many state machines: every frame reaches every other node."""

    def __init__(self, nodes: Sequence[AddressClaimer]) -> None:
        self.nodes = list(nodes)
        self.log: list[tuple[float, int, can.Message]] = []

    def step(self, now: float) -> None:
        for index, node in enumerate(self.nodes):
            if node.state is ClaimState.IDLE:
                continue
            for msg in node.poll(now):
                self.log.append((now, index, msg))
                for other_index, other in enumerate(self.nodes):
                    if other_index != index and other.state is not ClaimState.IDLE:
                        other.on_frame(msg, now)


NAME_A = Name(identity_number=1, manufacturer_code=100, function=23)
NAME_B = Name(identity_number=2, manufacturer_code=100, function=23)
TRACTOR = Name(identity_number=7, manufacturer_code=200, function=16)

# -- identifiers -------------------------------------------------------------------------------


def test_identifier_vectors_from_agisostack() -> None:
    # GMS broadcast from 0x44 (guidance_tests.cpp: "0x0CACFF44"), priority 3.
    assert encode_id(3, PGN_GUIDANCE_MACHINE_STATUS, 0x44) == 0x0CACFF44
    assert decode_id(0x0CACFF44) == Identifier(3, 0xAC00, 0x44, 0xFF)
    # GSC from 0x46 (guidance_tests.cpp: "0xCADFF46").
    assert decode_id(0x0CADFF46) == Identifier(3, 0xAD00, 0x46, 0xFF)
    # Address claimed from 0x1C (address_claim_tests.cpp: "0x18EEFF00 | i").
    assert encode_id(6, PGN_ADDRESS_CLAIMED, 0x1C) == 0x18EEFF1C
    # PDU2: PS is part of the PGN (WBSD 0xFE48), destination global.
    assert decode_id(0x0CFE4880) == Identifier(3, 0xFE48, 0x80, 0xFF)
    # PDU1 to a destination: a request to 0x1C from 0x80.
    assert decode_id(0x18EA1C80) == Identifier(6, 0xEA00, 0x80, 0x1C)


def test_identifier_refusals() -> None:
    assert decode_id(1 << 25 | 0x18EEFF00) is None  # extended data page: not ISOBUS
    assert decode_id(1 << 29) is None
    with pytest.raises(CanEncodeError, match="PDU2"):
        encode_id(3, PGN_WHEEL_BASED_SPEED, 0x80, 0x1C)
    with pytest.raises(CanEncodeError, match="zero PS"):
        encode_id(3, 0xAD01, 0x80)
    with pytest.raises(CanEncodeError, match="priority"):
        encode_id(8, PGN_REQUEST, 0x80)
    with pytest.raises(CanEncodeError, match="source"):
        encode_id(6, PGN_REQUEST, 256)


@given(
    priority=st.integers(0, 7),
    dp=st.integers(0, 1),
    pf=st.integers(0, 255),
    ps=st.integers(0, 255),
    source=st.integers(0, 255),
)
def test_identifier_round_trip(priority: int, dp: int, pf: int, ps: int, source: int) -> None:
    raw = priority << 26 | dp << 24 | pf << 16 | ps << 8 | source
    ident = decode_id(raw)
    assert ident is not None
    assert ident.source == source
    assert ident.priority == priority
    if pf < 240:
        assert ident.pgn == dp << 16 | pf << 8
        assert ident.destination == ps
    else:
        assert ident.pgn == dp << 16 | pf << 8 | ps
        assert ident.destination == GLOBAL_ADDRESS
    assert encode_id(ident.priority, ident.pgn, ident.source, ident.destination) == raw


# -- NAME --------------------------------------------------------------------------------------


def test_name_vector_from_agisostack() -> None:
    name = Name(
        identity_number=4,
        manufacturer_code=8,
        ecu_instance=5,
        function_instance=6,
        function=3,
        device_class=2,
        device_class_instance=7,
        industry_group=1,
        self_configurable=True,
    )
    assert name.value == 10881826125818888196  # can_name_tests.cpp, NAMEProperties
    assert Name.from_value(name.value) == name
    assert Name.from_bytes(name.to_bytes()) == name
    assert name.to_bytes() == name.value.to_bytes(8, "little")


def test_name_fields_by_hand() -> None:
    name = Name(
        identity_number=0x1FFFFF, manufacturer_code=0, industry_group=0, self_configurable=False
    )
    assert name.value == 0x1FFFFF
    assert (
        Name(manufacturer_code=0x7FF, industry_group=0, self_configurable=False).value
        == 0x7FF << 21
    )
    assert Name(industry_group=7, self_configurable=False).value == 7 << 60
    assert Name(industry_group=0, self_configurable=True).value == 1 << 63
    assert Name(device_class=0x7F, industry_group=0, self_configurable=False).value == 0x7F << 49
    # bit 48 is reserved: decoding ignores it
    assert Name.from_value(1 << 48) == Name(industry_group=0, self_configurable=False)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("identity_number", 1 << 21),
        ("manufacturer_code", 2048),
        ("ecu_instance", 8),
        ("function_instance", 32),
        ("function", 256),
        ("device_class", 128),
        ("device_class_instance", 16),
        ("industry_group", 8),
        ("identity_number", -1),
        ("function", True),
    ],
)
def test_name_field_out_of_range_names_the_key(key: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=rf"^isobus\.{key}: "):
        Name(**{key: value})


@given(st.integers(0, (1 << 64) - 1))
def test_name_value_round_trip(value: int) -> None:
    assert Name.from_value(value).value == value & ~(1 << 48)


def test_arbitration_ranges() -> None:
    assert arbitration_range(2) == range(128, 236)
    assert arbitration_range(0) == range(128, 248)
    assert arbitration_range(1) == range(128, 159)


# -- address claim -----------------------------------------------------------------------------


def state_of(node: AddressClaimer) -> ClaimState:
    """``node.state`` read afresh: an assert on it must not narrow the reads after a poll."""
    return node.state


def test_single_node_claims_after_listening_and_waits_250_ms() -> None:
    node = AddressClaimer(NAME_A, 0x80)
    node.start(0.0)
    first = node.poll(0.0)
    assert len(first) == 1
    assert first[0].arbitration_id == 0x18EAFFFE  # request from the null address to global
    assert bytes(first[0].data) == bytes((0x00, 0xEE, 0x00))
    assert node.poll(0.2) == []
    assert node.address is None
    claim = node.poll(0.25)
    assert [m.arbitration_id for m in claim] == [0x18EEFF80]
    assert bytes(claim[0].data) == NAME_A.to_bytes()
    assert node.state is ClaimState.CLAIMING
    assert node.address is None
    assert node.poll(0.49) == []
    assert node.address is None
    node.poll(0.50)
    assert state_of(node) is ClaimState.CLAIMED
    assert node.address == 0x80


def test_preferred_address_taken_by_a_better_name_moves_to_a_dynamic_address() -> None:
    node = AddressClaimer(NAME_B, 0x80)
    node.start(0.0)
    node.poll(0.0)
    node.on_frame(claim_from(NAME_A, 0x80), 0.01)  # answer to our request: A holds 0x80
    out = node.poll(0.25)
    assert [source_of(m) for m in out] == [0x81]  # first free dynamic address
    node.poll(0.5)
    assert node.address == 0x81


def test_preferred_address_held_by_a_worse_name_is_contended() -> None:
    node = AddressClaimer(NAME_A, 0x80)
    node.start(0.0)
    node.poll(0.0)
    node.on_frame(claim_from(NAME_B, 0x80), 0.01)
    out = node.poll(0.25)
    assert [source_of(m) for m in out] == [0x80]


def test_not_self_configurable_sends_cannot_claim() -> None:
    name = Name(identity_number=9, function=23, self_configurable=False)
    # bit 63 (self-configurable) makes a NAME worse: the holder must lack it to win
    holder = Name(identity_number=1, function=23, self_configurable=False)
    node = AddressClaimer(name, 0x80)
    node.start(0.0)
    node.poll(0.0)
    node.on_frame(claim_from(holder, 0x80), 0.01)
    out = node.poll(0.25)
    assert [m.arbitration_id for m in out] == [0x18EEFFFE]  # Cannot Claim, from 254
    assert bytes(out[0].data) == name.to_bytes()
    assert node.state is ClaimState.CANNOT_CLAIM
    assert node.address is None
    # A request is answered with Cannot Claim after the pseudo-random 0..153 ms delay.
    node.on_frame(request_frame(PGN_ADDRESS_CLAIMED, 0x30), 1.0)
    answers: list[tuple[float, can.Message]] = []
    for k in range(200):
        t = 1.0 + k * 0.001
        answers += [(t, m) for m in node.poll(t)]
    assert len(answers) == 1
    at, msg = answers[0]
    assert 1.0 <= at <= 1.154
    assert msg.arbitration_id == 0x18EEFFFE


def test_every_dynamic_address_taken_means_cannot_claim() -> None:
    node = AddressClaimer(
        Name(identity_number=0x1FFFFF, manufacturer_code=0x7FF, function=23), 0x80
    )
    node.start(0.0)
    node.poll(0.0)
    for i, address in enumerate(itertools.chain([0x80], arbitration_range(2))):
        node.on_frame(claim_from(Name(identity_number=i, function=1), address), 0.01)
    out = node.poll(0.25)
    assert [source_of(m) for m in out] == [NULL_ADDRESS]
    assert node.state is ClaimState.CANNOT_CLAIM


def claimed(name: Name, address: int = 0x80) -> AddressClaimer:
    node = AddressClaimer(name, address)
    node.start(0.0)
    for t in (0.0, 0.25, 0.5):
        node.poll(t)
    assert node.address == address
    return node


def test_late_contention_lost_moves_and_stops_using_the_address() -> None:
    node = claimed(NAME_B)
    node.on_frame(claim_from(NAME_A, 0x80), 1.0)
    assert node.address is None  # at once: no guidance from a contested address
    out = node.poll(1.0)
    assert [source_of(m) for m in out] == [0x81]
    node.poll(1.25)
    assert node.address == 0x81
    assert node.counters["contentions_lost"] == 1


def test_late_contention_won_reasserts_and_keeps_the_address() -> None:
    node = claimed(NAME_A)
    node.on_frame(claim_from(NAME_B, 0x80), 1.0)
    out = node.poll(1.0)
    assert [(source_of(m), bytes(m.data)) for m in out] == [(0x80, NAME_A.to_bytes())]
    assert node.address == 0x80
    assert node.counters["contentions_won"] == 1


def test_requests_are_answered_when_addressed_to_global_or_to_us() -> None:
    node = claimed(NAME_A)
    node.on_frame(request_frame(PGN_ADDRESS_CLAIMED, 0x30), 1.0)
    assert [m.arbitration_id for m in node.poll(1.0)] == [0x18EEFF80]
    node.on_frame(request_frame(PGN_ADDRESS_CLAIMED, 0x30, destination=0x80), 1.1)
    assert [m.arbitration_id for m in node.poll(1.1)] == [0x18EEFF80]
    node.on_frame(request_frame(PGN_ADDRESS_CLAIMED, 0x30, destination=0x81), 1.2)
    node.on_frame(request_frame(PGN_GUIDANCE_MACHINE_STATUS, 0x30), 1.2)  # not about claims
    assert node.poll(1.2) == []


def test_address_violation_reasserts_without_moving() -> None:
    node = claimed(NAME_A)
    msg = make_frame(3, PGN_GUIDANCE_MACHINE_STATUS, 0x80, GLOBAL_ADDRESS, bytes(8))
    assert node.on_frame(msg, 1.0) is IsobusReject.ADDRESS_VIOLATION
    assert [m.arbitration_id for m in node.poll(1.0)] == [0x18EEFF80]
    assert node.address == 0x80


def test_a_name_that_moves_frees_its_old_address() -> None:
    node = claimed(NAME_A)
    node.on_frame(claim_from(TRACTOR, 0x1C), 1.0)
    assert node.table == {0x1C: TRACTOR.value}
    node.on_frame(claim_from(TRACTOR, 0x1D), 1.1)
    assert node.table == {0x1D: TRACTOR.value}
    node.on_frame(claim_from(TRACTOR, NULL_ADDRESS), 1.2)  # gives up
    assert node.table == {}


@pytest.mark.parametrize(
    ("msg", "reason"),
    [
        (frame(0x18EEFF1C, bytes(7)), IsobusReject.WRONG_DLC),
        (frame(0x18EAFF1C, bytes(2)), IsobusReject.WRONG_DLC),
        (frame(0x18EEFFFF, bytes(8)), IsobusReject.BAD_SOURCE),
        (frame(0x18EE801C, bytes(8)), IsobusReject.NOT_FOR_US),
        (frame(0x0EE, bytes(8), extended=False), IsobusReject.STANDARD_ID),
        (frame(0x1AEEFF1C, bytes(8)), IsobusReject.EXTENDED_DATA_PAGE),
        (frame(0x18FED81C, bytes(8)), IsobusReject.COMMANDED_ADDRESS),
        (frame(0x18EEFF80, NAME_A.to_bytes()), IsobusReject.DUPLICATE_NAME),
        (
            can.Message(arbitration_id=0x18EEFF1C, is_extended_id=True, data=bytes(8), dlc=5),
            IsobusReject.DLC_MISMATCH,
        ),
        (
            can.Message(arbitration_id=0x18EEFF1C, is_extended_id=True, is_error_frame=True),
            IsobusReject.NOT_DATA_FRAME,
        ),
    ],
)
def test_malformed_address_frames_are_refused(msg: can.Message, reason: IsobusReject) -> None:
    node = claimed(NAME_A)
    before = dict(node.table)
    assert node.on_frame(msg, 1.0) is reason
    assert node.table == before
    assert node.address == 0x80
    assert node.poll(1.0) == []


def test_non_finite_time_is_refused() -> None:
    node = claimed(NAME_A)
    assert node.on_frame(claim_from(NAME_B, 0x80), math.nan) is IsobusReject.BAD_TIMESTAMP
    assert node.address == 0x80


def test_preferred_address_is_validated() -> None:
    with pytest.raises(ConfigError, match=r"^isobus\.preferred_address: "):
        AddressClaimer(NAME_A, 254)
    with pytest.raises(ConfigError, match=r"^isobus\.preferred_address: "):
        IsobusSettings(preferred_address=255)


@settings(max_examples=60, deadline=None)
@given(
    identities=st.lists(st.integers(0, (1 << 21) - 1), min_size=2, max_size=5, unique=True),
    starts=st.lists(st.integers(0, 400), min_size=5, max_size=5),
    configurable=st.lists(st.booleans(), min_size=5, max_size=5),
)
def test_property_contention_gives_the_preferred_address_to_the_lowest_name(
    identities: list[int], starts: list[int], configurable: list[bool]
) -> None:
    names = [
        Name(identity_number=i, function=23, self_configurable=c)
        for i, c in zip(identities, configurable, strict=False)
    ]
    nodes = [AddressClaimer(name, 0x80) for name in names]
    router = Router(nodes)
    for tick in range(1500):  # 1 ms steps, 1.5 s
        now = tick * 0.001
        for node, start in zip(nodes, starts, strict=False):
            if node.state is ClaimState.IDLE and tick == start:
                node.start(now)
        router.step(now)
    holders = [n for n in nodes if n.address is not None]
    addresses = [n.address for n in holders]
    assert len(addresses) == len(set(addresses)), "two CFs on one address"
    best = min(nodes, key=lambda n: n.name.value)
    assert best.address == 0x80
    for node in nodes:
        if node is best:
            continue
        if node.name.self_configurable:
            assert node.address is not None
            assert node.address in arbitration_range(2)
        else:
            assert node.state is ClaimState.CANNOT_CLAIM
            assert node.address is None


def test_two_claimers_over_python_can_virtual_bus() -> None:
    """Real can.Message frames through python-can's virtual interface, two state machines."""
    channel = "isobus-claim-test"
    with (
        can.Bus(interface="virtual", channel=channel) as bus_a,
        can.Bus(interface="virtual", channel=channel) as bus_b,
    ):
        a = AddressClaimer(NAME_B, 0x80)  # the worse NAME starts first and gets 0x80 ...
        b = AddressClaimer(NAME_A, 0x80)  # ... until the better one arrives
        a.start(0.0)
        pairs = ((a, bus_a), (b, bus_b))
        for tick in range(200):
            now = tick * 0.01
            if tick == 80:
                b.start(now)
            for node, bus in pairs:
                if node.state is not ClaimState.IDLE:
                    for msg in node.poll(now):
                        bus.send(msg)
            for node, bus in pairs:
                while (received := bus.recv(timeout=0)) is not None:
                    if node.state is not ClaimState.IDLE:
                        node.on_frame(received, now)
            if tick == 79:
                assert a.address == 0x80
        assert b.address == 0x80
        assert a.address == 0x81
        assert a.counters["contentions_lost"] == 1


# -- guidance codecs ---------------------------------------------------------------------------


def test_gsc_vectors_from_agisostack() -> None:
    # guidance_tests.cpp: curvature -43.4 km^-1 (ISO sign) is sent as -43.5 (nearest bit).
    data = encode_gsc(0.0434, CommandStatus.INTENDED_TO_STEER)  # our sign: left = +
    raw = data[0] | data[1] << 8
    assert raw * 0.25 - 8032.0 == -43.5
    assert data[2] == 0xFD
    assert data[3:] == b"\xff" * 5
    # 10 km^-1 to the right -> raw (10 + 8032) / 0.25 = 32168.
    data = encode_gsc(-0.010, CommandStatus.NOT_INTENDED_TO_STEER)
    assert data[:3] == bytes((32168 & 0xFF, 32168 >> 8, 0xFC))
    # Their received command: raw for 94.25 km^-1 with 0xFD = intended to steer.
    raw = round((94.25 + 8032) / 0.25)
    decoded = decode_gsc(bytes((raw & 0xFF, raw >> 8, 0xFD, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF)))
    assert decoded is not None
    assert decoded.status is CommandStatus.INTENDED_TO_STEER
    assert decoded.curvature == pytest.approx(-0.09425)


def test_gms_vector_from_agisostack() -> None:
    raw = round((-47.75 + 8032) / 0.25)
    data = bytes((raw & 0xFF, raw >> 8, 0x55, 0x07 << 5, 0x24 | 1 << 6, 0xFF, 0xFF, 0xFF))
    status = decode_gms(data)
    assert status is not None
    assert status.curvature == pytest.approx(0.04775)  # 47.75 km^-1 to the left
    assert status.lockout is Lockout.ACTIVE
    assert status.readiness is SlotState.ON
    assert status.input_position is SlotState.ON
    assert status.reset_request is ResetRequest.REQUIRED
    assert status.limit is LimitStatus.NOT_AVAILABLE
    assert status.exit_reason == 36
    assert status.remote_engage is SlotState.ON
    # Their second frame: everything 0, limit 4 (reserved).
    raw = round((-44.75 + 8032) / 0.25)
    status = decode_gms(bytes((raw & 0xFF, raw >> 8, 0x00, 0x04 << 5, 0x24, 0xFF, 0xFF, 0xFF)))
    assert status is not None
    assert status.lockout is Lockout.NOT_ACTIVE
    assert status.limit is LimitStatus.RESERVED_4


def test_gms_encoding_by_hand() -> None:
    status = MachineStatus(
        curvature=0.0,
        lockout=Lockout.NOT_AVAILABLE,
        readiness=SlotState.ON,
        input_position=SlotState.OFF,
        reset_request=ResetRequest.REQUIRED,
        limit=LimitStatus.NON_RECOVERABLE_FAULT,
        exit_reason=9,
        remote_engage=SlotState.NOT_AVAILABLE,
    )
    assert encode_gms(status) == bytes(
        (0x80, 0x7D, 0b01_00_01_11, 0b110_11111, 0b11_001001, 0xFF, 0xFF, 0xFF)
    )  # 32128 = 0x7D80 is zero curvature


def test_curvature_boundaries() -> None:
    def raw_of(data: bytes) -> int:
        return data[0] | data[1] << 8

    status = CommandStatus.INTENDED_TO_STEER
    assert raw_of(encode_gsc(0.0, status)) == 32128
    assert raw_of(encode_gsc(-CURVATURE_OFFSET / 1000.0, status)) == 0  # 8.032 1/m left
    assert raw_of(encode_gsc(MAX_CURVATURE, status)) == 0
    assert raw_of(encode_gsc(MIN_CURVATURE, status)) == RAW_MAX_VALID_16  # 8.03175 right
    assert pytest.approx(8.032) == MAX_CURVATURE
    assert pytest.approx(-8.03175) == MIN_CURVATURE
    for bad in (8.0322, -8.0320, math.nan, math.inf, -math.inf):
        with pytest.raises(CanEncodeError):
            encode_gsc(bad, status)
    with pytest.raises(CanEncodeError):
        encode_gsc(True, status)
    for raw in (0xFB00, 0xFDFF, 0xFE00, 0xFEFF, 0xFF00, 0xFFFF):
        data = bytes((raw & 0xFF, raw >> 8, 0xFD, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF))
        gsc = decode_gsc(data)
        gms = decode_gms(data)
        assert gsc is not None
        assert gsc.curvature is None
        assert gms is not None
        assert gms.curvature is None
    edge = decode_gms(bytes((0xFF, 0xFA, 0, 0, 0, 0, 0, 0)))
    assert edge is not None
    assert edge.curvature == pytest.approx(-8.03175)


@given(st.integers(0, RAW_MAX_VALID_16))
def test_every_raw_curvature_round_trips(raw: int) -> None:
    data = bytes((raw & 0xFF, raw >> 8, 0xFC, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF))
    decoded = decode_gsc(data)
    assert decoded is not None
    assert decoded.curvature is not None
    assert encode_gsc(decoded.curvature, CommandStatus.NOT_INTENDED_TO_STEER) == data


@given(st.floats(MIN_CURVATURE, MAX_CURVATURE, allow_nan=False))
def test_curvature_round_trip_within_half_a_bit(curvature: float) -> None:
    decoded = decode_gsc(encode_gsc(curvature, CommandStatus.INTENDED_TO_STEER))
    assert decoded is not None
    assert decoded.curvature is not None
    assert abs(decoded.curvature - curvature) <= 0.000125 + 1e-12
    assert decoded.status is CommandStatus.INTENDED_TO_STEER


@given(
    curvature=st.one_of(st.none(), st.floats(MIN_CURVATURE, MAX_CURVATURE, allow_nan=False)),
    lockout=st.sampled_from(Lockout),
    readiness=st.sampled_from(SlotState),
    position=st.sampled_from(SlotState),
    reset=st.sampled_from(ResetRequest),
    limit=st.sampled_from(LimitStatus),
    exit_reason=st.integers(0, 63),
    engage=st.sampled_from(SlotState),
)
def test_gms_round_trip(
    curvature: float | None,
    lockout: Lockout,
    readiness: SlotState,
    position: SlotState,
    reset: ResetRequest,
    limit: LimitStatus,
    exit_reason: int,
    engage: SlotState,
) -> None:
    status = MachineStatus(
        curvature, lockout, readiness, position, reset, limit, exit_reason, engage
    )
    decoded = decode_gms(encode_gms(status))
    assert decoded is not None
    if curvature is None:
        assert decoded.curvature is None
    else:
        assert decoded.curvature is not None
        assert abs(decoded.curvature - curvature) <= 0.000125 + 1e-12
    rest = (lockout, readiness, position, reset, limit, exit_reason, engage)
    got = (
        decoded.lockout,
        decoded.readiness,
        decoded.input_position,
        decoded.reset_request,
        decoded.limit,
        decoded.exit_reason,
        decoded.remote_engage,
    )
    assert got == rest


@given(st.binary(min_size=0, max_size=12))
def test_decoders_never_raise(data: bytes) -> None:
    for decode in (decode_gsc, decode_gms, decode_wbsd):
        result = decode(data)
        assert (result is None) == (len(data) != 8)


def test_machine_status_summaries() -> None:
    assert MachineStatus(0.0).ready
    assert MachineStatus(0.0, lockout=Lockout.NOT_AVAILABLE).ready  # no lockout switch
    assert not MachineStatus(0.0, lockout=Lockout.ACTIVE).ready
    assert not MachineStatus(0.0, readiness=SlotState.NOT_AVAILABLE).ready
    assert MachineStatus(0.0, reset_request=ResetRequest.REQUIRED).override
    assert MachineStatus(0.0, limit=LimitStatus.OPERATOR_LIMITED).override
    assert MachineStatus(0.0, exit_reason=3).override
    assert not MachineStatus(0.0).override
    assert not MachineStatus(0.0).fault
    assert MachineStatus(0.0, limit=LimitStatus.NON_RECOVERABLE_FAULT).fault
    assert MachineStatus(0.0, readiness=SlotState.ERROR).fault
    assert MachineStatus(0.0, lockout=Lockout.ERROR).fault


def wbsd_speed(data: bytes) -> float | None:
    """The speed of an 8-byte WBSD payload (which always decodes)."""
    decoded = decode_wbsd(data)
    assert decoded is not None
    return decoded.speed


def test_wheel_speed() -> None:
    assert encode_wbsd(2.0) == bytes((0xD0, 0x07, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFD))
    assert decode_wbsd(encode_wbsd(2.0)) is not None
    assert wbsd_speed(encode_wbsd(-1.5)) == pytest.approx(-1.5)
    unknown = bytes((0xD0, 0x07, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF))  # direction N/A
    assert wbsd_speed(unknown) is None
    assert wbsd_speed(bytes((0, 0, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF))) == 0.0
    assert wbsd_speed(bytes((0xFF, 0xFE, 0, 0, 0, 0, 0, 0xFD))) is None
    with pytest.raises(CanEncodeError):
        encode_wbsd(70.0)
    with pytest.raises(CanEncodeError):
        encode_wbsd(math.nan)


def test_angle_curvature_conversion_signs() -> None:
    # delta > 0 steers left; kappa = tan(delta) / L > 0 left; ISO puts right turns positive.
    kappa = curvature_from_angle(math.radians(10.0), 1.2)
    assert kappa == pytest.approx(math.tan(math.radians(10.0)) / 1.2)
    assert angle_from_curvature(kappa, 1.2) == pytest.approx(math.radians(10.0))
    data = encode_gsc(kappa, CommandStatus.INTENDED_TO_STEER)
    assert data[0] | data[1] << 8 < 32128  # a left turn is a negative ISO curvature


# -- the guidance client -------------------------------------------------------------------------


def gms(source: int, status: MachineStatus, destination: int = GLOBAL_ADDRESS) -> can.Message:
    return make_frame(3, PGN_GUIDANCE_MACHINE_STATUS, source, destination, encode_gms(status))


def ready_client(*, partners: Iterable[tuple[Name, int]] = ((TRACTOR, 0x1C),)) -> GuidanceClient:
    client = GuidanceClient(IsobusSettings(name=NAME_A), wheelbase=1.2)
    client.frames(0.0, 0.0, False)
    for name, address in partners:
        assert client.on_frame(claim_from(name, address), 0.01) is None
    for t in (0.25, 0.5):
        client.frames(t, 0.0, False)
    assert client.address == 0x80
    return client


def test_client_sends_nothing_but_claims_until_claimed() -> None:
    client = GuidanceClient(IsobusSettings(name=NAME_A), wheelbase=1.2)
    sent: list[can.Message] = []
    for k in range(25):  # 20 ms ticks, 0.48 s
        sent += client.frames(k * 0.02, 0.1, True)
    assert {pgn_of(m) for m in sent} == {PGN_REQUEST, PGN_ADDRESS_CLAIMED}
    # claim sent on the 0.26 s tick, held from 0.51 s: the 0.52 s tick sends a command
    out = client.frames(0.52, 0.1, True)  # no steering controller known
    assert [m.arbitration_id for m in out] == [0x0CADFF80]
    assert out[0].data[2] & 0x03 == CommandStatus.NOT_INTENDED_TO_STEER


def test_client_gsc_every_100_ms_and_at_once_when_withdrawn() -> None:
    client = ready_client()  # its ticks so far were disabled: armed
    assert client.partner == 0x1C
    gscs: list[tuple[float, can.Message]] = []
    for k in range(50):  # 1 s of 20 ms ticks from t = 0.52
        now = 0.52 + k * 0.02
        enabled = k < 37
        gscs += [(now, m) for m in client.frames(now, math.radians(5.0), enabled)]
    assert all(pgn_of(m) == PGN_GUIDANCE_SYSTEM_COMMAND for _, m in gscs)
    assert all(m.arbitration_id == 0x0CAD1C80 for _, m in gscs)  # to the controller, prio 3
    statuses = [m.data[2] & 0x03 for _, m in gscs]
    times = [round(t, 2) for t, _ in gscs]
    # periodic on the 100 ms grid that started with the claim at 0.5 s, plus the withdrawal
    # tick (k = 37 -> t = 1.26), from which the grid restarts
    assert times[:7] == [0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2]
    assert set(statuses[:7]) == {CommandStatus.INTENDED_TO_STEER}
    assert times[7] == 1.26
    assert statuses[7] == CommandStatus.NOT_INTENDED_TO_STEER
    assert times[8:] == [1.36, 1.46]
    assert set(statuses[8:]) == {CommandStatus.NOT_INTENDED_TO_STEER}
    decoded = decode_gsc(bytes(gscs[0][1].data))
    assert decoded is not None
    assert decoded.curvature is not None
    assert angle_from_curvature(decoded.curvature, 1.2) == pytest.approx(
        math.radians(5.0), abs=3e-4
    )


def test_client_without_a_controller_never_intends_to_steer() -> None:
    client = ready_client(partners=())
    out = client.frames(0.6, 0.1, True)
    assert len(out) == 1
    assert out[0].arbitration_id == 0x0CADFF80
    assert out[0].data[2] & 0x03 == CommandStatus.NOT_INTENDED_TO_STEER
    # Two steering controllers: ambiguous, none is trusted.
    twin = Name(identity_number=8, manufacturer_code=200, function=16)
    client = ready_client(partners=((TRACTOR, 0x1C), (twin, 0x1D)))
    assert client.partner is None
    assert client.frames(0.6, 0.1, True)[0].data[2] & 0x03 == 0


def test_client_refuses_a_non_finite_angle_by_withdrawing() -> None:
    client = ready_client()
    assert client.frames(0.58, math.nan, True) == []  # not due: nothing encoded
    out = client.frames(0.6, math.nan, True)
    assert len(out) == 1
    assert out[0].data[2] & 0x03 == CommandStatus.NOT_INTENDED_TO_STEER
    assert out[0].data[:2] == bytes((0x80, 0x7D))
    assert client.sent["encode_errors"] == 1


def test_client_accepts_status_only_from_its_controller() -> None:
    client = ready_client(partners=((TRACTOR, 0x1C), (NAME_B, 0x30)))
    angle = math.radians(-7.0)
    good = MachineStatus(curvature_from_angle(angle, 1.2))
    reading = client.on_frame(gms(0x1C, good), 1.0)
    assert isinstance(reading, ReceivedStatus)
    assert reading.received_at == 1.0
    assert client.measured_angle(1.0) == pytest.approx(angle, abs=3e-4)
    assert client.measured_angle(1.15) is not None
    assert client.measured_angle(1.16) is None  # 150 ms staleness
    cases = [
        (gms(0x30, good), IsobusReject.NOT_PARTNER),
        (gms(0x31, good), IsobusReject.NOT_CLAIMED),
        (gms(0x1C, good, destination=0x55), IsobusReject.NOT_FOR_US),
        (
            make_frame(3, PGN_GUIDANCE_MACHINE_STATUS, 0x1C, 0xFF, encode_gms(good)[:7]),
            IsobusReject.WRONG_DLC,
        ),
        (make_frame(3, 0xAB00, 0x1C, 0xFF, bytes(8)), IsobusReject.UNKNOWN_PGN),
        (frame(0xAC, bytes(8), extended=False), IsobusReject.STANDARD_ID),
    ]
    for msg, reason in cases:
        before = client.rejected[reason]
        assert client.on_frame(msg, 1.01) is None
        assert client.rejected[reason] == before + 1, reason
    # Addressed to us is fine.
    assert client.on_frame(gms(0x1C, good, destination=0x80), 1.02) is not None
    # No value: the status counts (fresh readiness) but there is no angle.
    blank = client.on_frame(gms(0x1C, MachineStatus(None)), 1.03)
    assert isinstance(blank, ReceivedStatus)
    assert client.measured_angle(1.03) is None
    assert client.rejected[IsobusReject.NO_VALUE] == 1


def test_client_speed_from_one_claimed_source() -> None:
    client = ready_client(partners=((TRACTOR, 0x1C), (NAME_B, 0x30)))
    wbsd = make_frame(3, PGN_WHEEL_BASED_SPEED, 0x30, GLOBAL_ADDRESS, encode_wbsd(1.25))
    reading = client.on_frame(wbsd, 1.0)
    assert isinstance(reading, ReceivedSpeed)
    assert reading.speed == pytest.approx(1.25)
    other = make_frame(3, PGN_WHEEL_BASED_SPEED, 0x1C, GLOBAL_ADDRESS, encode_wbsd(9.0))
    assert client.on_frame(other, 1.05) is None  # a second source while the first talks
    assert client.rejected[IsobusReject.NOT_PARTNER] == 1
    assert client.on_frame(other, 1.3) is not None  # the first went silent
    stranger = make_frame(3, PGN_WHEEL_BASED_SPEED, 0x44, GLOBAL_ADDRESS, encode_wbsd(1.0))
    assert client.on_frame(stranger, 2.0) is None
    assert client.rejected[IsobusReject.NOT_CLAIMED] == 1


def test_client_answers_requests_through_frames() -> None:
    client = ready_client()
    client.on_frame(request_frame(PGN_ADDRESS_CLAIMED, 0x1C), 1.0)
    out = client.frames(1.0, 0.0, False)
    assert 0x18EEFF80 in [m.arbitration_id for m in out]


def test_receive_filters_match_what_the_client_reads() -> None:
    filters = GuidanceClient.receive_filters()

    def passes(arbitration_id: int) -> bool:
        return any(arbitration_id & f["can_mask"] == f["can_id"] & f["can_mask"] for f in filters)

    for wanted in (0x18EEFF1C, 0x18EAFFFE, 0x18EA801C, 0x0CACFF1C, 0x0CAC801C, 0x0CFE481C):
        assert passes(wanted), hex(wanted)
    for unwanted in (0x0CADFF1C, 0x18FEF11C, 0x0CFE491C):
        assert not passes(unwanted), hex(unwanted)


_frames = st.builds(
    lambda ident, data, extended, dlc_delta, error: can.Message(
        arbitration_id=ident if extended else ident & 0x7FF,
        is_extended_id=extended,
        data=data,
        dlc=max(0, min(8, len(data) + dlc_delta)),
        is_error_frame=error,
    ),
    ident=st.one_of(
        st.integers(0, 0x1FFFFFFF),
        st.sampled_from([0x18EEFF00, 0x18EAFF00, 0x0CACFF00, 0x0CFE4800, 0x18FED800]).flatmap(
            lambda base: st.integers(0, 255).map(lambda sa: base | sa)
        ),
    ),
    data=st.binary(min_size=0, max_size=8),
    extended=st.booleans(),
    dlc_delta=st.sampled_from([0, 0, 0, -1, 1]),
    error=st.booleans(),
)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.tuples(_frames, st.floats(0.0, 3.0) | st.just(math.nan)), min_size=1, max_size=60)
)
def test_fuzz_client_never_raises_and_stays_bounded(
    events: list[tuple[can.Message, float]],
) -> None:
    client = GuidanceClient(IsobusSettings(name=NAME_A), wheelbase=1.2)
    now = 0.0
    for msg, at in sorted(events, key=lambda e: 0.0 if math.isnan(e[1]) else e[1]):
        reading = client.on_frame(msg, at)
        assert reading is None or isinstance(reading, ReceivedStatus | ReceivedSpeed)
        if math.isfinite(at):
            now = max(now, at)
        out = client.frames(now, 0.05, True)
        assert len(out) <= 17
        for sent in out:
            assert sent.is_extended_id
            assert len(sent.data) in (3, 8)
        angle = client.measured_angle(now)
        assert angle is None or abs(angle) < math.pi / 2
    assert len(client.claimer.table) <= 254
    # Whatever the bus said, an address we hold is one nobody else holds in our table.
    if client.address is not None:
        assert client.address not in client.claimer.table


def test_client_intends_to_steer_only_after_a_not_intended_command() -> None:
    client = GuidanceClient(IsobusSettings(name=NAME_A), wheelbase=1.2)
    client.frames(0.0, 0.1, True)
    client.on_frame(claim_from(TRACTOR, 0x1C), 0.01)
    statuses = []
    for k in range(1, 60):  # enabled from the very start: never armed
        statuses += [m.data[2] & 3 for m in client.frames(k * 0.02, 0.1, True)]
    assert statuses
    assert set(statuses) == {CommandStatus.NOT_INTENDED_TO_STEER}
    client.frames(1.2, 0.1, False)  # one disabled tick arms
    out = client.frames(1.3, 0.1, True)
    assert [m.data[2] & 3 for m in out] == [CommandStatus.INTENDED_TO_STEER]


def test_client_rearms_after_losing_its_address_or_its_controller() -> None:
    client = ready_client()
    assert client.frames(0.6, 0.1, True)[0].data[2] & 3 == CommandStatus.INTENDED_TO_STEER
    client.on_frame(
        claim_from(
            Name(identity_number=0, function=1, industry_group=0, self_configurable=False), 0x80
        ),
        0.61,
    )
    sent: list[can.Message] = []
    for k in range(40):  # lost 0x80, claims 0x81: the supervisor still says enabled
        sent += client.frames(0.62 + k * 0.02, 0.1, True)
    gsc = [m for m in sent if pgn_of(m) == PGN_GUIDANCE_SYSTEM_COMMAND]
    assert gsc
    assert {source_of(m) for m in gsc} == {0x81}
    assert {m.data[2] & 3 for m in gsc} == {CommandStatus.NOT_INTENDED_TO_STEER}
    client.frames(1.5, 0.1, False)
    assert client.frames(1.6, 0.1, True)[0].data[2] & 3 == CommandStatus.INTENDED_TO_STEER
    # the steering controller moves to another address: re-arm again
    client.on_frame(claim_from(TRACTOR, 0x1D), 1.65)
    out = client.frames(1.7, 0.1, True)
    assert [m.data[2] & 3 for m in out] == [CommandStatus.NOT_INTENDED_TO_STEER]
    assert out[0].arbitration_id & 0xFFFF == 0x1D81  # to the controller's new address


# ----------------------------------------------------------------------------------------------
# Periodic messages


def test_next_deadline_keeps_the_cadence_and_skips_missed_slots() -> None:
    assert next_deadline(None, 1.0, 0.1) == pytest.approx(1.1)
    assert next_deadline(1.1, 1.1, 0.1) == pytest.approx(1.2)  # sent on time
    assert next_deadline(1.1, 1.1005, 0.1) == pytest.approx(1.2)  # 0.5 ms late: same slot
    assert next_deadline(1.1, 1.35, 0.1) == pytest.approx(1.4)  # two slots missed, not bunched


def test_is_due_within_a_millisecond_of_the_deadline() -> None:
    assert is_due(None, 0.0)
    assert is_due(1.0, 0.9995)
    assert not is_due(1.0, 0.998)


@given(
    start=st.floats(0.0, 100.0),
    period=st.floats(0.01, 1.0),
    late=st.floats(0.0, 5.0),
)
def test_next_deadline_is_ahead_of_now_by_at_most_a_period(
    start: float, period: float, late: float
) -> None:
    now = start + late
    deadline = next_deadline(start, now, period)
    assert now < deadline <= now + period + 1e-3 + 1e-9
    assert not is_due(deadline, now)
