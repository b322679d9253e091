"""CanLink on real python-can buses (no mocks of python-can or of CanLink).

Most tests use python-can's ``virtual`` interface: a peer ``can.Bus`` on the same (unique)
channel plays the vehicle ECU, sending frames built with canproto's vehicle-side encoders and
reading the set-points the link sends. The virtual bus has no file descriptor, so the link reads
it through can.Notifier's thread.

SocketCAN's path (a descriptor watched with ``loop.add_reader``) and an interface that goes
down cannot be produced with the virtual bus, and this machine has no SocketCAN (no vcan, no
AF_CAN). :class:`LoopbackBus` is a small but real python-can interface (a ``BusABC`` over UDP
sockets on 127.0.0.1, registered in python-can's interface table for the test) with a
descriptor and a switch that takes a channel "down": receive raises ``CanOperationError``
(ENETDOWN) as SocketCAN's does, send fails with ENETDOWN, and a new bus cannot be opened
(ENODEV, like an unplugged USB adapter) until the channel is "up" again.
:class:`ThreadedLoopbackBus` is the same without a descriptor, for the Notifier's thread path.
"""

from __future__ import annotations

import asyncio
import errno
import math
import select
import socket
import struct
import threading
import time
import uuid
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any, ClassVar

import can
import pytest
from conftest import RunQueueClock, cpu_share
from structlog.testing import capture_logs

from implementd.errors import ConfigError
from implementd.io.can_io import CanLink, CanSettings
from implementd.io.dbc_file import load_protocol
from implementd.protocol.can import (
    CAN_ERR_BUSOFF,
    BusHealth,
    BusState,
    CanProtocol,
    CanReceiver,
    DbcVehicle,
    EcuStatus,
    Node,
    Reading,
    RollingCounter,
    SetpointCommand,
    SpeedReading,
    SteeringReading,
)

DBC = Path(__file__).resolve().parents[1] / "dbc" / "implementd.dbc"
ANGLE_LSB = math.radians(0.005)  # DBC factor of the wheel angles
SPEED_LSB = 0.001


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def protocol() -> CanProtocol:
    return load_protocol(DBC)


def channel_name() -> str:
    return f"implementd-test-{uuid.uuid4().hex}"


class Sink:
    """The link's consumer as the daemon wires it: error frames to a BusHealth, every other
    frame to the real DBC vehicle protocol (what Connection.on_can_frame does), send outcomes to
    the BusHealth. Accepted readings go to ``on_reading``."""

    def __init__(
        self, protocol: CanProtocol, on_reading: Callable[[Reading], None] | None = None
    ) -> None:
        self.vehicle = DbcVehicle(protocol)
        self.health = BusHealth()
        self.on_reading = on_reading
        self.accepted = 0

    def on_frame(self, msg: can.Message, at: float) -> None:
        if msg.is_error_frame:
            self.health.on_error_frame(msg, at)
            return
        reading = self.vehicle.receive(msg, at).reading
        if reading is not None:
            self.accepted += 1
            if self.on_reading is not None:
                self.on_reading(reading)

    def on_send_result(self, ok: bool, reason: str | None, at: float) -> None:
        if ok:
            self.health.send_ok(at)
        else:
            self.health.send_failed(reason or "", at)

    @property
    def rejected(self) -> dict[str, int]:
        counts = {k: n for k, n in self.vehicle.rejections.items() if n}
        if self.health.error_frames:
            counts["error_frame"] = self.health.error_frames
        return counts


def wire(
    settings: CanSettings,
    protocol: CanProtocol,
    on_reading: Callable[[Reading], None] | None = None,
    *,
    clock: Callable[[], float] | None = None,
    deferred: bool = False,
) -> tuple[CanLink, Sink]:
    sink = Sink(protocol, on_reading)
    link = CanLink(
        settings,
        sink.on_frame,
        filters=sink.vehicle.receive_filters(),
        on_send_result=sink.on_send_result,
        clock=clock if clock is not None else time.monotonic,
        deferred=deferred,
    )
    return link, sink


class FakeClock:
    def __init__(self, now: float) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


async def wait_until(
    predicate: Callable[[], bool], timeout: float, what: str, poll: float = 0.0005
) -> float:
    """Poll ``predicate``; return the seconds it took, or fail after ``timeout``."""
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(poll)
    return time.monotonic() - start


def run(body: Callable[[], Awaitable[None]], timeout: float = 5.0) -> None:
    async def guarded() -> None:
        await asyncio.wait_for(body(), timeout)

    asyncio.run(guarded())


def virtual(channel: str, **kw: Any) -> CanSettings:
    return CanSettings(interface="virtual", channel=channel, **kw)


def peer_bus(channel: str, interface: str = "virtual", **kw: Any) -> can.BusABC:
    return can.Bus(interface=interface, channel=channel, ignore_config=True, **kw)


class Vehicle:
    """The ECU side: vehicle-side encoders with a proper rolling counter per message."""

    def __init__(self, protocol: CanProtocol, bus: can.BusABC) -> None:
        self.protocol = protocol
        self.bus = bus
        self.angle_counter = RollingCounter()
        self.speed_counter = RollingCounter()
        self.ecu_counter = RollingCounter()

    def angle_frame(self, angle: float, valid: bool = True) -> can.Message:
        msg = self.protocol.encode_steering_angle(angle, valid, self.angle_counter)
        self.angle_counter = self.angle_counter.next()
        return msg

    def send_angle(self, angle: float, valid: bool = True) -> None:
        self.bus.send(self.angle_frame(angle, valid))

    def send_speed(self, speed: float) -> None:
        self.bus.send(self.protocol.encode_speed(speed, True, self.speed_counter))
        self.speed_counter = self.speed_counter.next()

    def send_ecu(self, *, available: bool, override: bool, fault: bool) -> None:
        msg = self.protocol.encode_ecu_status(
            autosteer_available=available, override=override, fault=fault, counter=self.ecu_counter
        )
        self.bus.send(msg)
        self.ecu_counter = self.ecu_counter.next()


# ----------------------------------------------------------------------------------------------
# A real python-can interface with a descriptor and an up/down switch (see the module doc)
# ----------------------------------------------------------------------------------------------

_HEADER = struct.Struct("<IBB")  # arbitration id, flags, dlc
_EXT, _RTR, _ERR, _FD = 1, 2, 4, 8


class LoopbackBus(can.BusABC):
    members: ClassVar[dict[str, list[tuple[str, int]]]] = {}
    down: ClassVar[set[str]] = set()
    lock: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, channel: Any = None, **kwargs: Any) -> None:
        name = str(channel)
        if name in self.down:
            raise OSError(errno.ENODEV, "No such device", name)
        self.name = name
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = self.sock.getsockname()
        self.channel_info = f"loopback {name}"
        with self.lock:
            self.members.setdefault(name, []).append(self.addr)
        super().__init__(channel=channel, **kwargs)

    @classmethod
    def set_down(cls, name: str, down: bool) -> None:
        with cls.lock:
            if down:
                cls.down.add(name)
                peers = list(cls.members.get(name, []))
            else:
                cls.down.discard(name)
                peers = []
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for addr in peers:  # wake every reader, as the kernel reports sk_err
                s.sendto(b"", addr)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        ready, _, _ = select.select([self.sock], [], [], timeout)
        if self.name in self.down:
            raise can.CanOperationError("Network is down", errno.ENETDOWN)
        if not ready:
            return None, False
        packet = self.sock.recv(64)
        if len(packet) < _HEADER.size:
            return None, False
        arb, flags, dlc = _HEADER.unpack_from(packet)
        msg = can.Message(
            timestamp=time.time(),
            arbitration_id=arb,
            is_extended_id=bool(flags & _EXT),
            is_remote_frame=bool(flags & _RTR),
            is_error_frame=bool(flags & _ERR),
            is_fd=bool(flags & _FD),
            dlc=dlc,
            data=packet[_HEADER.size :],
            check=False,
        )
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.name in self.down:
            raise can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN)
        flags = (
            (_EXT if msg.is_extended_id else 0)
            | (_RTR if msg.is_remote_frame else 0)
            | (_ERR if msg.is_error_frame else 0)
            | (_FD if msg.is_fd else 0)
        )
        packet = _HEADER.pack(msg.arbitration_id, flags, msg.dlc) + bytes(msg.data)
        with self.lock:
            peers = [a for a in self.members.get(self.name, []) if a != self.addr]
        for addr in peers:
            self.sock.sendto(packet, addr)

    def fileno(self) -> int:
        return self.sock.fileno()

    def shutdown(self) -> None:
        with self.lock:
            peers = self.members.get(self.name, [])
            if self.addr in peers:
                peers.remove(self.addr)
        self.sock.close()
        super().shutdown()


class ThreadedLoopbackBus(LoopbackBus):
    def fileno(self) -> int:
        raise NotImplementedError


@pytest.fixture
def loopback(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setitem(can.interfaces.BACKENDS, "test_loopback", (__name__, "LoopbackBus"))
    monkeypatch.setitem(
        can.interfaces.BACKENDS, "test_loopback_thread", (__name__, "ThreadedLoopbackBus")
    )
    yield
    LoopbackBus.down.clear()


# ----------------------------------------------------------------------------------------------
# Settings
# ----------------------------------------------------------------------------------------------


def test_settings_defaults() -> None:
    s = CanSettings()
    assert (s.interface, s.channel, s.bitrate) == ("socketcan", "can0", 500_000)
    assert s.receive_own_messages is False
    assert s.kernel_filters is True
    assert s.missing_frames_timeout == 0.2


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"interface": "no-such-interface"}, "can.interface"),
        ({"channel": ""}, "can.channel"),
        ({"bitrate": 0}, "can.bitrate"),
        ({"bitrate": 2_000_000}, "can.bitrate"),
        ({"bitrate": 500e3}, "can.bitrate"),
        ({"bitrate": True}, "can.bitrate"),
        ({"kernel_filters": 1}, "can.kernel_filters"),
        ({"receive_own_messages": "no"}, "can.receive_own_messages"),
        ({"missing_frames_timeout": 0.0}, "can.missing_frames_timeout"),
        ({"missing_frames_timeout": math.nan}, "can.missing_frames_timeout"),
        ({"reopen_initial": -1.0}, "can.reopen_initial"),
        ({"reopen_initial": 3.0, "reopen_max": 2.0}, "can.reopen_max"),
    ],
)
def test_settings_reject_bad_values(kwargs: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError) as info:
        CanSettings(**kwargs)
    assert info.value.key == key


# ----------------------------------------------------------------------------------------------
# Receiving
# ----------------------------------------------------------------------------------------------


def test_frames_from_a_peer_become_readings_stamped_by_the_injected_clock(
    protocol: CanProtocol,
) -> None:
    channel = channel_name()
    clock = FakeClock(1000.0)
    readings: list[Reading] = []

    async def body() -> None:
        link, sink = wire(virtual(channel), protocol, readings.append, clock=clock)
        await link.start()
        vehicle = Vehicle(protocol, peer_bus(channel))
        try:
            clock.now = 1000.25
            vehicle.send_angle(0.1234)
            await wait_until(lambda: len(readings) == 1, 2.0, "the angle reading")
            clock.now = 1000.5
            vehicle.send_speed(-1.25)
            await wait_until(lambda: len(readings) == 2, 2.0, "the speed reading")
            clock.now = 1001.0
            vehicle.send_ecu(available=True, override=False, fault=True)
            vehicle.send_angle(-0.3)
            await wait_until(lambda: len(readings) == 4, 2.0, "the last readings")
        finally:
            vehicle.bus.shutdown()
            await link.close()
        assert link.stats["frames_received"] == sink.accepted == 4
        assert sink.rejected == {}

    run(body)
    angle, speed, ecu, angle2 = readings
    assert isinstance(angle, SteeringReading)
    assert angle.angle == pytest.approx(0.1234, abs=ANGLE_LSB / 2)
    assert (angle.counter, angle.received_at) == (0, 1000.25)
    assert isinstance(speed, SpeedReading)
    assert speed.speed == pytest.approx(-1.25, abs=SPEED_LSB / 2)
    assert (speed.counter, speed.received_at) == (0, 1000.5)
    assert ecu == EcuStatus(True, False, True, 0, 1001.0)
    assert isinstance(angle2, SteeringReading)
    assert angle2.angle == pytest.approx(-0.3, abs=ANGLE_LSB / 2)
    assert (angle2.counter, angle2.received_at) == (1, 1001.0)


def test_bad_frames_are_counted_by_reason_and_never_become_readings(
    protocol: CanProtocol,
) -> None:
    channel = channel_name()
    clock = FakeClock(50.0)
    readings: list[Reading] = []

    async def body() -> None:
        link, sink = wire(virtual(channel), protocol, readings.append, clock=clock)
        await link.start()
        vehicle = Vehicle(protocol, peer_bus(channel))
        good0 = vehicle.angle_frame(0.05)  # counter 0
        corrupt = vehicle.angle_frame(0.06)  # counter 1, payload altered below
        corrupt.data[0] ^= 0x01
        good1 = vehicle.angle_frame(0.07)  # counter 2
        repeat = protocol.encode_steering_angle(0.08, True, RollingCounter(2))
        short = can.Message(
            arbitration_id=good0.arbitration_id, is_extended_id=False, dlc=7, data=good0.data[:7]
        )
        dlc_lie = can.Message(
            arbitration_id=good0.arbitration_id,
            is_extended_id=False,
            dlc=8,
            data=good0.data[:4],
            check=False,
        )
        unknown = can.Message(arbitration_id=0x555, is_extended_id=False, data=bytes(8))
        extended = can.Message(
            arbitration_id=good0.arbitration_id, is_extended_id=True, data=good0.data
        )
        own = protocol.encode_setpoint(0.0, False, 0)  # STEER_CMD: implementd's own ID
        error = can.Message(
            is_error_frame=True,
            arbitration_id=CAN_ERR_BUSOFF,
            is_extended_id=False,
            dlc=8,
            data=bytes(8),
        )
        frames = [good0, corrupt, good1, repeat, short, dlc_lie, unknown, extended, own, error]
        with capture_logs() as logs:
            try:
                for frame in frames:
                    vehicle.bus.send(frame)
                await wait_until(
                    lambda: link.stats["frames_received"] == len(frames), 2.0, "all frames"
                )
            finally:
                vehicle.bus.shutdown()
                await link.close()
        assert link.stats["frames_received"] == len(frames)
        assert sink.accepted == 2
        assert sink.rejected == {
            "bad_checksum": 1,
            "repeated_counter": 1,
            "wrong_dlc": 1,
            "dlc_mismatch": 1,
            "unknown_id": 1,
            "extended_id": 1,
            "own_id": 1,
            "error_frame": 1,
        }
        assert sink.rejected["bad_checksum"] == 1
        health = sink.health.snapshot(clock.now)
        assert health.state is BusState.BUS_OFF
        assert health.counters.error_frames == 1
        assert health.counters.bus_off == 1
        assert health.last_error_frame_at == 50.0
        # The link only moves frames: it logs nothing per frame (the daemon logs a summary of
        # the connection's rejection counts, tests/test_reliability_process.py).
        assert [e for e in logs if e["log_level"] in ("warning", "debug")] == []

    run(body)
    assert [type(r) for r in readings] == [SteeringReading, SteeringReading]
    assert [r.counter for r in readings] == [0, 2]
    second = readings[1]
    assert isinstance(second, SteeringReading)
    assert second.angle == pytest.approx(0.07, abs=ANGLE_LSB / 2)


def test_kernel_filters_are_socketcan_only_so_foreign_ids_still_reach_the_receiver(
    protocol: CanProtocol,
) -> None:
    # python-can would filter a virtual bus in software and drop error frames with it.
    channel = channel_name()

    readings: list[Reading] = []

    async def body() -> None:
        link, sink = wire(virtual(channel, kernel_filters=True), protocol, readings.append)
        await link.start()
        peer = peer_bus(channel)
        try:
            assert link.stats["kernel_filters"] is False
            peer.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)))
            peer.send(
                can.Message(
                    is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF, dlc=8, data=bytes(8)
                )
            )
            await wait_until(lambda: link.stats["frames_received"] == 2, 2.0, "both frames")
        finally:
            peer.shutdown()
            await link.close()
        assert sink.rejected == {"unknown_id": 1, "error_frame": 1}
        assert readings == []
        assert sink.health.snapshot(0.0).state is BusState.BUS_OFF

    run(body)


def test_on_reading_exceptions_are_counted_and_do_not_stop_the_link(protocol: CanProtocol) -> None:
    channel = channel_name()
    seen: list[Reading] = []

    def fragile(reading: Reading) -> None:
        seen.append(reading)
        if len(seen) % 2:
            raise RuntimeError("consumer bug")

    async def body() -> None:
        link, sink = wire(virtual(channel), protocol, fragile)
        await link.start()
        vehicle = Vehicle(protocol, peer_bus(channel))
        with capture_logs() as logs:
            try:
                for k in range(5):
                    vehicle.send_angle(0.01 * k)
                await wait_until(lambda: len(seen) == 5, 2.0, "five readings")
            finally:
                vehicle.bus.shutdown()
                await link.close()
        assert link.stats["callback_errors"] == 3
        assert sink.accepted == 5
        assert not link.failed
        errors = [e for e in logs if e["event"] == "can_frame_callback_failed"]
        assert [e["count"] for e in errors] == [1, 2]  # then 4, 8, ...

    run(body)


# ----------------------------------------------------------------------------------------------
# Sending
# ----------------------------------------------------------------------------------------------


def test_send_puts_a_setpoint_on_the_bus_that_the_vehicle_decodes(protocol: CanProtocol) -> None:
    channel = channel_name()
    clock = FakeClock(7.0)

    async def body() -> None:
        link, sink = wire(virtual(channel), protocol, clock=clock)
        await link.start()
        peer = peer_bus(channel)
        vehicle_side = CanReceiver(protocol, node=Node.VEHICLE_ECU)
        try:
            counter = RollingCounter(14)
            got: list[SetpointCommand] = []
            for angle in (0.2, -0.35):
                assert link.send(protocol.encode_setpoint(angle, True, counter)) is True
                frame = await asyncio.to_thread(peer.recv, 1.0)
                assert frame is not None
                reading = vehicle_side.accept(frame, 3.0 + len(got))
                assert isinstance(reading, SetpointCommand), vehicle_side.rejections
                got.append(reading)
                counter = counter.next()
            assert [g.counter for g in got] == [14, 15]
            assert got[0].angle == pytest.approx(0.2, abs=ANGLE_LSB / 2)
            assert got[1].angle == pytest.approx(-0.35, abs=ANGLE_LSB / 2)
            assert all(g.enable for g in got)
            health = sink.health.snapshot(clock.now)
            assert health.counters.send_ok == 2
            assert health.counters.send_failed == 0
            assert health.last_send_ok_at == 7.0
            assert not health.recent_send_failure
        finally:
            peer.shutdown()
            await link.close()

        clock.now = 8.0
        with capture_logs() as logs:
            assert link.send(protocol.encode_setpoint(0.0, False, 0)) is False
            assert link.send(protocol.encode_setpoint(0.0, False, 1)) is False
        health = sink.health.snapshot(8.1)
        assert health.counters.send_failed == 2
        assert health.last_send_failure_at == 8.0
        assert health.last_send_failure_reason == "link closed"
        assert health.recent_send_failure
        assert sink.health.counters.send_ok == 2
        assert sink.health.counters.send_failed == 2
        # The first failure of a streak is logged; the next one within the interval is not.
        assert [e["event"] for e in logs] == ["can_send_failed"]

    run(body)


REFUSALS = 5


def test_send_that_the_bus_refuses_returns_false_and_records_the_reason(
    protocol: CanProtocol,
) -> None:
    # A peer whose receive queue holds one frame and is never read: the virtual bus then
    # refuses a send with CanOperationError, as SocketCAN does with ENOBUFS on a full queue.
    channel = channel_name()
    clock = FakeClock(3.0)

    async def body() -> None:
        link, sink = wire(virtual(channel), protocol, clock=clock)
        await link.start()
        stuck = peer_bus(channel, rx_queue_size=1)
        try:
            assert link.send(protocol.encode_setpoint(0.1, True, 0)) is True
            # did not wait for room in the queue: the quickest of a few refusals (a busy host
            # may preempt any one of them, not all) is far below any send timeout
            elapsed = []
            for _ in range(REFUSALS):
                start = time.perf_counter()
                ok = link.send(protocol.encode_setpoint(0.1, True, 1))
                elapsed.append(time.perf_counter() - start)
                assert ok is False
            assert min(elapsed) < 0.05, elapsed
            stuck.recv(0.5)  # room again
            with capture_logs() as logs:
                assert link.send(protocol.encode_setpoint(0.1, True, 2)) is True
            assert [e["event"] for e in logs] == ["can_send_recovered"]
        finally:
            stuck.shutdown()
            await link.close()
        health = sink.health.snapshot(3.0)
        assert health.counters.send_ok == 2
        assert health.counters.send_failed == REFUSALS
        reason = health.last_send_failure_reason
        assert reason is not None
        assert reason.startswith("CanOperationError")
        assert link.last_error == f"send: {reason}"

    run(body)


# ----------------------------------------------------------------------------------------------
# Watchdog
# ----------------------------------------------------------------------------------------------


def test_watchdog_fires_when_frames_stop_and_clears_when_they_resume(protocol: CanProtocol) -> None:
    channel = channel_name()
    clock = FakeClock(10.0)
    timeout = 0.2

    async def body() -> None:
        link, _ = wire(virtual(channel, missing_frames_timeout=timeout), protocol, clock=clock)
        assert link.watchdog(10.0) is True  # not open yet
        await link.start()
        vehicle = Vehicle(protocol, peer_bus(channel))
        with capture_logs() as logs:
            try:
                assert link.watchdog(10.0 + 0.5 * timeout) is False  # grace after the open
                assert link.watchdog(10.0 + 1.5 * timeout) is True  # nothing since the open
                clock.now = 20.0
                vehicle.send_angle(0.0)
                await wait_until(lambda: link.stats["frames_received"] == 1, 2.0, "a frame")
                assert link.watchdog(20.0) is False
                assert link.watchdog(20.0 + timeout) is False  # the bound itself is fresh
                assert link.watchdog(20.0 + timeout + 1e-6) is True
                assert link.watchdog(math.nan) is True
                # A rejected frame is still a frame: the bus is alive.
                clock.now = 30.0
                vehicle.bus.send(can.Message(arbitration_id=0x555, is_extended_id=False))
                await wait_until(lambda: link.stats["frames_received"] == 2, 2.0, "a frame")
                assert link.watchdog(30.1) is False
            finally:
                vehicle.bus.shutdown()
                await link.close()
            assert link.watchdog(30.1) is True  # closed
        transitions = [e["event"] for e in logs if e["event"].startswith("can_inputs")]
        assert transitions == [
            "can_inputs_stale",
            "can_inputs_resumed",
            "can_inputs_stale",
            "can_inputs_resumed",
            "can_inputs_stale",
        ]

    run(body)


def notifier_threads() -> set[threading.Thread]:
    return {t for t in threading.enumerate() if t.name.startswith("_Notifier")}


def test_a_deferred_link_reads_its_bus_when_asked_and_keeps_each_frames_receive_time(
    protocol: CanProtocol,
) -> None:
    """The daemon's link on a bus without a descriptor: no reader thread; the bus is read when
    deliver_pending() is called (each tick), and every frame keeps the time it was received
    (its own timestamp, moved to the link's clock), bounded by the reads around it."""
    channel = channel_name()
    clock = FakeClock(5.0)
    readings: list[Reading] = []

    def wire_deferred() -> CanLink:
        sink = Sink(protocol, readings.append)
        return CanLink(virtual(channel), sink.on_frame, clock=clock, deferred=True)

    async def body() -> None:
        threads = notifier_threads()
        link = wire_deferred()
        await link.start()  # opened at 5.0: no frame can be older
        assert notifier_threads() == threads  # no reader thread for this link
        vehicle = Vehicle(protocol, peer_bus(channel))
        past = peer_bus(channel, preserve_timestamps=True)  # sends frames' own timestamps
        try:
            sent_before = time.time()
            vehicle.send_angle(0.25)
            sent_after = time.time()
            await asyncio.sleep(0.2)  # the loop runs: nothing reads the bus
            assert readings == []
            clock.now = 6.0
            read_before = time.time()
            link.deliver_pending()
            read_after = time.time()
            assert len(readings) == 1
            assert isinstance(readings[0], SteeringReading)
            # Received about 0.2 s before the read at 6.0, on the link's clock.
            assert 6.0 - (read_after - sent_before) <= readings[0].received_at
            assert readings[0].received_at <= 6.0 - (read_before - sent_after)

            # A timestamp outside the window the frame arrived in is clamped to its end:
            # after the last read that found the bus empty (6.0), never later than this read.
            clock.now = 7.0
            ancient = vehicle.angle_frame(0.1)
            ancient.timestamp = 0.0
            future = vehicle.angle_frame(0.1)
            future.timestamp = time.time() + 3600.0
            past.send(ancient)
            past.send(future)
            link.deliver_pending()
            assert [r.received_at for r in readings[1:]] == [6.0, 7.0]

            # More than a batch: 16 now, the rest on the next pass of the loop.
            for _ in range(20):
                vehicle.send_angle(0.1)
            link.deliver_pending()
            assert len(readings) == 3 + 16
            await asyncio.sleep(0)
            assert len(readings) == 3 + 20

            # The watchdog reads the bus before judging the link.
            clock.now = 8.0
            vehicle.send_angle(0.2)
            assert link.watchdog(8.1) is False
            assert len(readings) == 24
            assert link.watchdog(8.5) is True  # 0.2 s without a frame
        finally:
            vehicle.bus.shutdown()
            past.shutdown()
            await link.close()
        assert link.pending == 0

    run(body)


# ----------------------------------------------------------------------------------------------
# Flood and timings
# ----------------------------------------------------------------------------------------------


def test_flood_of_unknown_ids_neither_starves_the_loop_nor_floods_the_log(
    protocol: CanProtocol,
) -> None:
    """10,000 unknown-ID frames in one second while a 100 Hz ticker runs.

    10,000 is for a core of its own: on a busy machine the flood is scaled by the share of a
    core this process gets (measured first). The ticker's lateness through the flood is compared
    with its lateness over one second just before, in the same run under the same load: a loop
    the flood starves falls behind for good (the ticker does not skip), a busy host delays
    single ticks in both windows alike. Observed on the development machine (2 cores shared
    with other test runs): flood p50 1-3 ms, p90 2-4 ms; no log line from the link.
    """
    channel = channel_name()
    period = 0.01
    share = cpu_share()
    n_frames = max(500, int(round(10_000 * share, -2)))
    ticks: list[tuple[float, float]] = []  # (due, lateness)
    windows: dict[str, float] = {}
    cpu_wait = RunQueueClock()  # the ticker thread's time waiting for a CPU

    def flood(bus: can.BusABC) -> None:
        frame = can.Message(arbitration_id=0x6A0, is_extended_id=False, data=bytes(8))
        start = time.monotonic()
        for batch in range(100):  # a hundredth every 10 ms
            for _ in range(n_frames // 100):
                bus.send(frame)
            pause = start + (batch + 1) * period - time.monotonic()
            if pause > 0:
                time.sleep(pause)

    async def ticker(stop: asyncio.Event) -> None:
        loop = asyncio.get_running_loop()
        due = loop.time()
        while not stop.is_set():
            due += period
            await asyncio.sleep(max(0.0, due - loop.time()))
            woke = loop.time()
            cpu_wait.sample(woke)
            ticks.append((due, woke - due))

    async def body() -> None:
        link, sink = wire(virtual(channel), protocol)
        await link.start()
        peer = peer_bus(channel)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        with capture_logs() as logs:
            tick = asyncio.create_task(ticker(stop))
            try:
                await asyncio.sleep(1.0)  # the baseline: the same ticker, no flood
                windows["from"] = loop.time()
                t0 = time.monotonic()
                await asyncio.to_thread(flood, peer)
                windows["to"] = loop.time()
                await wait_until(
                    lambda: link.stats["frames_received"] == n_frames, 3.0, "every frame"
                )
                elapsed = time.monotonic() - t0
            finally:
                stop.set()
                await tick
                peer.shutdown()
                await link.close()
        assert sink.rejected == {"unknown_id": n_frames}
        assert sink.accepted == 0
        # Each tick's lateness less the time the ticker's thread was kept waiting for a CPU
        # meanwhile (the machine's share, e.g. a whole-process stall: the catch-up ticks after
        # it are late by the stall), in both windows alike.
        net = [(due, max(0.0, late - cpu_wait.waited(due, due + late))) for due, late in ticks]
        baseline = sorted(late for due, late in net if due < windows["from"])
        flooded = sorted(late for due, late in net if windows["from"] <= due <= windows["to"])
        waited = cpu_wait.waited(windows["from"], windows["to"])
        assert len(baseline) >= 50
        assert len(flooded) >= 50  # the ticker really ran through the flood

        def pct(values: list[float], q: float) -> float:
            return values[min(len(values) - 1, int(q * len(values)))]

        # A starved loop falls behind for good: most of its ticks are late by more than the
        # worst of the undisturbed second's (load spikes hit both windows alike), plus a period.
        bound = pct(baseline, 0.99) + period
        print(
            f"flood: {n_frames} frames/s ({share:.0%} of a core) in {elapsed:.2f} s; ticker "
            f"lateness p50/p90/max {pct(flooded, 0.5) * 1e3:.1f}/{pct(flooded, 0.9) * 1e3:.1f}/"
            f"{flooded[-1] * 1e3:.1f} ms, undisturbed {pct(baseline, 0.5) * 1e3:.1f}/"
            f"{pct(baseline, 0.9) * 1e3:.1f}/{baseline[-1] * 1e3:.1f} ms (p90 bound "
            f"{bound * 1e3:.1f} ms), net of {waited * 1e3:.0f} ms waiting for a CPU"
        )
        assert pct(flooded, 0.9) <= bound
        warnings = [e for e in logs if e["log_level"] == "warning"]
        debugs = [e for e in logs if e["log_level"] == "debug"]
        # The link logs nothing per frame; the counts are the consumer's.
        assert warnings == []
        assert debugs == []

    run(body, timeout=10.0)


def test_receive_and_send_path_costs(protocol: CanProtocol) -> None:
    """Whole-path costs in CPU time, measured and bounded generously (they print with
    ``pytest -s``). CPU time (all of this process's threads: the loop's and python-can's), not
    wall time: a busy machine stretches the wall time, not the work.

    Receive: the test sends n frames from the loop's own thread, so the loop handles none of
    them until it yields; the time from then until all are handled, per frame, covers the
    hand-over to the loop, the clock, classify and on_reading (python-can's thread works
    partly during the sends, so this slightly underestimates its share). Send: ``send()`` of
    an encoded set-point to one virtual peer (python-can's virtual bus deep-copies each
    frame). Observed values are in the module's report; see the print.
    """
    channel = channel_name()
    n = 3000
    readings: list[Reading] = []
    costs: dict[str, float] = {}
    share = cpu_share(0.1)

    async def body() -> None:
        link, _ = wire(virtual(channel), protocol, readings.append)
        await link.start()
        peer = peer_bus(channel)
        vehicle = Vehicle(protocol, peer)
        try:
            for label, frames in (
                ("valid", [vehicle.angle_frame(0.1) for _ in range(n)]),
                (
                    "unknown",
                    [
                        can.Message(arbitration_id=0x6A1, is_extended_id=False, data=bytes(8))
                        for _ in range(n)
                    ],
                ),
            ):
                before = link.stats["frames_received"]
                t0 = time.process_time()
                for f in frames:
                    peer.send(f)
                t1 = time.process_time()

                def all_received(b: int = before) -> bool:
                    return link.stats["frames_received"] - b == n

                await wait_until(
                    all_received,
                    4.0 / share,
                    f"{label} frames",
                    poll=0.01,
                )
                costs[f"rx_{label}"] = (time.process_time() - t1) / n
                costs["peer_send"] = (t1 - t0) / n
            setpoints = [protocol.encode_setpoint(0.1, True, k % 16) for k in range(n)]
            t0 = time.process_time()
            for msg in setpoints:
                assert link.send(msg)
            costs["send"] = (time.process_time() - t0) / n
        finally:
            peer.shutdown()
            await link.close()

    run(body, timeout=10.0 / share)
    print({k: f"{v * 1e6:.1f} us" for k, v in costs.items()})
    assert len(readings) == n
    assert costs["rx_valid"] < 500e-6
    assert costs["rx_unknown"] < 500e-6
    assert costs["send"] < 500e-6


# ----------------------------------------------------------------------------------------------
# Reopen, interface down and up
# ----------------------------------------------------------------------------------------------


def test_reopen_after_close_works(protocol: CanProtocol) -> None:
    channel = channel_name()
    readings: list[Reading] = []

    async def body() -> None:
        link, _ = wire(virtual(channel), protocol, readings.append)
        await link.start()
        await link.start()  # no-op when open
        vehicle = Vehicle(protocol, peer_bus(channel))
        try:
            vehicle.send_angle(0.01)
            await wait_until(lambda: len(readings) == 1, 2.0, "first reading")
            await link.close()
            await link.close()  # idempotent
            assert not link.is_open
            assert link.watchdog(time.monotonic())
            vehicle.send_angle(0.02)  # nobody listens on the channel now
            await asyncio.sleep(0.05)
            assert len(readings) == 1
            assert await link.reopen() is True
            assert link.is_open
            assert not link.failed
            vehicle.send_angle(0.03)
            await wait_until(lambda: len(readings) == 2, 2.0, "reading after reopen")
            assert not link.watchdog(time.monotonic())
            assert link.send(protocol.encode_setpoint(0.0, False, 0))
            assert await link.reopen() is True  # reopen of an open link recreates it
            vehicle.send_angle(0.04)
            await wait_until(lambda: len(readings) == 3, 2.0, "reading after 2nd reopen")
        finally:
            vehicle.bus.shutdown()
            await link.close()
        stats = link.stats
        assert stats["opens"] == 3
        assert stats["reopen_attempts"] == 2
        assert not stats["open"]

    run(body)
    assert [r.counter for r in readings] == [0, 2, 3]


@pytest.mark.usefixtures("loopback")
# python-can's Notifier thread re-raises after calling on_error: its death is the point here.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
@pytest.mark.parametrize(
    ("interface", "deferred"),
    [("test_loopback", False), ("test_loopback_thread", False), ("test_loopback_thread", True)],
)
def test_interface_down_fails_the_link_and_reopen_succeeds_once_it_is_back(
    protocol: CanProtocol, interface: str, deferred: bool
) -> None:
    channel = channel_name()
    readings: list[Reading] = []
    settings = CanSettings(
        interface=interface, channel=channel, reopen_initial=0.01, reopen_max=0.02
    )

    async def body() -> None:
        link, sink = wire(settings, protocol, readings.append, deferred=deferred)
        await link.start()
        vehicle = Vehicle(protocol, peer_bus(channel, interface))

        def delivered(n: int) -> bool:
            link.deliver_pending()  # what the daemon's tick does (a no-op unless polled)
            return len(readings) == n

        def receive_failed() -> bool:
            link.deliver_pending()
            return link.failed

        with capture_logs() as logs:
            try:
                vehicle.send_angle(0.1)
                await wait_until(lambda: delivered(1), 2.0, "a reading")
                assert not link.watchdog(time.monotonic())

                LoopbackBus.set_down(channel, True)
                await wait_until(receive_failed, 2.0, "the receive failure")
                assert link.watchdog(time.monotonic()) is True
                assert link.stats["notifier_errors"] == 1
                assert "ENETDOWN" in (link.last_error or "")
                assert link.send(protocol.encode_setpoint(0.0, False, 0)) is False
                reason = sink.health.snapshot(time.monotonic()).last_send_failure_reason
                assert reason is not None
                assert "ENETDOWN" in reason

                assert await link.reopen(max_attempts=3) is False  # still gone (ENODEV)
                assert not link.is_open
                assert "ENODEV" in (link.last_error or "")

                LoopbackBus.set_down(channel, False)
                assert await link.reopen(max_attempts=3) is True
                assert not link.failed
                vehicle.send_angle(0.2)
                await wait_until(lambda: delivered(2), 2.0, "a reading after reopen")
                assert not link.watchdog(time.monotonic())
                assert link.send(protocol.encode_setpoint(0.0, False, 1)) is True
            finally:
                vehicle.bus.shutdown()
                await link.close()
        stats = link.stats
        assert stats["reopen_attempts"] == 4
        assert stats["opens"] == 2
        events = [e["event"] for e in logs]
        assert events.count("can_receive_failed") == 1
        # First failed attempt of each reopen() at warning, the rest at debug.
        failed = [e["log_level"] for e in logs if e["event"] == "can_reopen_failed"]
        assert failed == ["warning", "debug", "debug"]

    run(body)
    assert [r.counter for r in readings] == [0, 1]


@pytest.mark.usefixtures("loopback")
def test_close_ends_a_reopen_in_progress(protocol: CanProtocol) -> None:
    channel = channel_name()
    settings = CanSettings(
        interface="test_loopback", channel=channel, reopen_initial=0.05, reopen_max=0.05
    )

    async def body() -> None:
        link, _ = wire(settings, protocol)
        LoopbackBus.set_down(channel, True)
        with pytest.raises(can.CanInitializationError, match="ENODEV"):
            await link.start()
        task = asyncio.create_task(link.reopen())
        await asyncio.sleep(0.12)
        assert not task.done()
        await link.close()
        assert await asyncio.wait_for(task, 1.0) is False
        LoopbackBus.set_down(channel, False)
        assert not link.is_open

    run(body)


@pytest.mark.usefixtures("loopback")
def test_descriptor_path_delivers_readings_and_error_frames(protocol: CanProtocol) -> None:
    # SocketCAN's path: the Notifier watches the bus's descriptor with loop.add_reader.
    channel = channel_name()
    readings: list[Reading] = []

    async def body() -> None:
        settings = CanSettings(interface="test_loopback", channel=channel)
        link, sink = wire(settings, protocol, readings.append)
        await link.start()
        vehicle = Vehicle(protocol, peer_bus(channel, "test_loopback"))
        try:
            vehicle.send_speed(2.5)
            vehicle.bus.send(
                can.Message(
                    is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF, dlc=8, data=bytes(8)
                )
            )
            await wait_until(lambda: link.stats["frames_received"] == 2, 2.0, "two frames")
        finally:
            vehicle.bus.shutdown()
            await link.close()
        assert sink.health.snapshot(0.0).state is BusState.BUS_OFF

    run(body)
    assert len(readings) == 1
    assert isinstance(readings[0], SpeedReading)
    assert readings[0].speed == pytest.approx(2.5, abs=SPEED_LSB / 2)
