"""The live simulator against a stand-in daemon over real I/O: a pty read with pyserial and a
python-can virtual bus. No mocks: NMEA is decoded with NmeaReceiver, frames with canproto."""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import time
import uuid
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import pytest
import serial
from conftest import write_scenario_config
from hypothesis import given, settings
from hypothesis import strategies as st

from implementd.core.geodesy import geodetic_to_enu
from implementd.errors import ConfigError
from implementd.io.dbc_file import load_protocol
from implementd.protocol.can import (
    CanReceiver,
    ControllerMode,
    EcuStatus,
    FaultCode,
    LawCode,
    MessageKind,
    RollingCounter,
    SetpointCommand,
    SpeedReading,
    SteeringReading,
)
from implementd.protocol.nmea import GgaFix, HeadingReading, NmeaReceiver
from implementd.sim.live import (
    DEFAULT_DATUM,
    DEFAULT_DBC,
    LiveReport,
    LiveSettings,
    LiveVehicle,
    ManualReason,
    RateSchedule,
    SimulatedEcu,
    epoch_sentences,
)
from implementd.sim.scenario import Scenario, load_scenario

REPO = Path(__file__).resolve().parents[1]
COMPACT = REPO / "config" / "scenarios" / "compact-field.toml"
PROTOCOL = load_protocol(DEFAULT_DBC)
MAX_ANGLE = math.radians(30.0)  # compact-field's max_steering_deg


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(COMPACT)


def live_settings(tmp_path: Path, **overrides: Any) -> LiveSettings:
    values: dict[str, Any] = {
        "serial_link": tmp_path / "gnss",
        "can_channel": f"test-live-{uuid.uuid4().hex}",
        "speed": 2.0,
    }
    values.update(overrides)
    return LiveSettings(**values)


@dataclass
class Daemon:
    """Plays the daemon: reads the pty and the bus, sends STEER_CMD every 20 ms when told to."""

    link: Path
    channel: str
    command: tuple[float, bool] | None = None
    corrupt: bool = False
    repeat: bool = False
    nmea: NmeaReceiver = field(default_factory=NmeaReceiver)
    can_rx: CanReceiver = field(default_factory=lambda: CanReceiver(PROTOCOL))
    sentences: list[GgaFix | HeadingReading] = field(default_factory=list)
    readings: dict[MessageKind, list[Any]] = field(default_factory=dict)
    sent: int = 0
    counter: RollingCounter = field(default_factory=RollingCounter)
    read_serial: bool = True
    outbox: list[can.Message] = field(default_factory=list)

    async def pump(self, done: asyncio.Task[LiveReport]) -> None:
        port = serial.Serial(str(self.link), timeout=0)
        bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        try:
            while not done.done():
                now = time.monotonic()
                if self.read_serial:
                    data = port.read(4096)
                    if data:
                        for event in self.nmea.feed(data, now):
                            if isinstance(event, GgaFix | HeadingReading):
                                self.sentences.append(event)
                while self.outbox:
                    bus.send(self.outbox.pop(0))
                self._drain(bus)
                if self.command is not None:
                    angle, enable = self.command
                    frame = PROTOCOL.encode_setpoint(angle, enable, self.counter)
                    if not self.repeat:
                        self.counter = self.counter.next()
                    if self.corrupt:
                        frame.data[7] ^= 0x01
                    bus.send(frame)
                    self.sent += 1
                await asyncio.sleep(0.02)
            self._drain(bus)  # the frames of the last ticks are still queued
        finally:
            port.close()
            bus.shutdown()

    def _drain(self, bus: can.BusABC) -> None:
        while (msg := bus.recv(0.0)) is not None:
            verdict = self.can_rx.classify(msg, time.monotonic())
            if verdict.kind is not None and verdict.reading is not None:
                self.readings.setdefault(verdict.kind, []).append(verdict.reading)

    def of(self, kind: MessageKind) -> list[Any]:
        return self.readings.get(kind, [])


async def drive(
    vehicle: LiveVehicle,
    daemon: Daemon,
    script: Callable[[], Awaitable[None]] | None = None,
    duration: float | None = None,
) -> LiveReport:
    """Run the vehicle with the daemon's pump. Without a ``duration`` the script's end stops
    the vehicle (scripts wait on simulated time, so a loaded machine only makes them slower)."""
    task = asyncio.create_task(vehicle.run(duration if duration is not None else 10.0))
    await vehicle.wait_ready()
    pump = asyncio.create_task(daemon.pump(task))
    try:
        if script is not None:
            await script()
    finally:
        if duration is None:
            vehicle.stop()
    report = await task
    await pump
    return report


async def until(condition: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(0.005)


async def after(vehicle: LiveVehicle, seconds: float) -> None:
    """Wait for ``seconds`` of simulated time."""
    t0 = vehicle.truth.t
    await until(lambda: vehicle.truth.t >= t0 + seconds)


def start(
    scenario: Scenario, tmp_path: Path, **overrides: Any
) -> tuple[LiveVehicle, Daemon, LiveSettings]:
    # Tests that do not test the set-point timeout give it 0.3 s: frames sent every 20 ms
    # can be 100 ms apart on a loaded machine.
    cfg = live_settings(tmp_path, **overrides)
    vehicle = LiveVehicle(scenario, scenario.runs[2], cfg)
    return vehicle, Daemon(cfg.serial_link, cfg.can_channel), cfg


# --------------------------------------------------------------------------------------------
# NMEA on the pty


def test_nmea_epochs_carry_the_true_antenna_position(scenario: Scenario, tmp_path: Path) -> None:
    vehicle, daemon, cfg = start(scenario, tmp_path)
    seen_link: list[str] = []

    async def script() -> None:
        await after(vehicle, 0.3)
        seen_link.append(os.readlink(cfg.serial_link))
        assert vehicle.device is not None
        assert os.path.samefile(cfg.serial_link, vehicle.device)

    report = asyncio.run(drive(vehicle, daemon, script, duration=1.0))
    assert report.stop_reason == "duration"
    assert seen_link
    assert seen_link[0].startswith("/dev/pts/")
    assert not cfg.serial_link.exists()
    assert not cfg.serial_link.is_symlink()

    # 10 Hz over [0, 1] s: 11 epochs written, none dropped.
    assert report.epochs_written == 11
    assert report.epochs_dropped == 0
    kinds = [type(e).__name__ for e in daemon.sentences]
    assert len(kinds) >= 10
    # One GGA then one HDT per epoch, in that order (pyserial's open may flush the first).
    assert kinds == ["GgaFix", "HeadingReading"] * (len(kinds) // 2)
    assert daemon.nmea.stats["rejected.BAD_CHECKSUM"] == 0
    assert daemon.nmea.stats["bytes_discarded"] == 0

    epochs = vehicle.epochs
    noise = scenario.sensors.position_noise
    ggas = [e for e in daemon.sentences if isinstance(e, GgaFix)]
    hdts = [e for e in daemon.sentences if isinstance(e, HeadingReading)]
    for gga, hdt in zip(ggas, hdts, strict=True):
        assert gga.utc_seconds is not None
        match = [e for e in epochs if abs(e.utc_seconds - gga.utc_seconds) < 0.006]
        assert len(match) == 1
        epoch = match[0]
        assert gga.quality == 4
        assert gga.satellites == 14
        assert gga.correction_age_s == 1.0
        assert gga.height_m is not None
        east, north, up = geodetic_to_enu(
            gga.latitude_deg, gga.longitude_deg, gga.height_m, DEFAULT_DATUM
        )
        # Exactly the measured sample (to the NMEA resolution), near the truth (noise).
        assert math.hypot(east - epoch.measured.east, north - epoch.measured.north) < 2e-3
        assert math.hypot(east - epoch.true_east, north - epoch.true_north) < 6 * noise
        assert up == pytest.approx(scenario.sensors.antenna.z, abs=2e-3)
        yaw_error = math.remainder(hdt.yaw - epoch.true_yaw, 2 * math.pi)
        assert abs(yaw_error) < 6 * scenario.sensors.heading_noise + 1e-4
    # The vehicle moves 0.2 m per epoch at 2 m/s; epochs arrive at 10 Hz.
    gaps = [b.received_at - a.received_at for a, b in itertools.pairwise(ggas)]
    assert sum(gaps) / len(gaps) == pytest.approx(0.1, abs=0.02)
    moved = [b.true_east - a.true_east for a, b in itertools.pairwise(epochs)]
    assert all(m == pytest.approx(0.2, abs=0.01) for m in moved)


def test_gnss_fault_hooks(scenario: Scenario, tmp_path: Path) -> None:
    vehicle, daemon, _ = start(scenario, tmp_path)
    marks: dict[str, float] = {}

    async def script() -> None:
        await after(vehicle, 0.35)
        marks["pause"] = time.monotonic()
        vehicle.pause_gnss(True)
        await after(vehicle, 0.3)
        vehicle.pause_gnss(False)
        marks["resume"] = time.monotonic()
        vehicle.set_fix_quality(0)
        await after(vehicle, 0.25)
        vehicle.set_fix_quality(5)
        vehicle.inject_nmea(b"$GPGGA,garbage*00\r\n")
        await after(vehicle, 0.2)

    report = asyncio.run(drive(vehicle, daemon, script, duration=1.2))
    ggas = [e for e in daemon.sentences if isinstance(e, GgaFix)]
    # Nothing received while paused (allowing for the epoch in flight at the pause).
    paused = [g for g in ggas if marks["pause"] + 0.05 < g.received_at < marks["resume"]]
    assert paused == []
    assert 2 <= report.epochs_paused <= 4
    stats = daemon.nmea.stats
    assert stats["rejected.NO_FIX"] >= 2
    assert stats["rejected.EMPTY_HEADING"] >= 2
    assert stats["rejected.BAD_CHECKSUM"] == 1
    assert report.nmea_injected == 1
    qualities = [g.quality for g in ggas]
    assert qualities[0] == 4
    assert qualities[-1] == 5
    assert ggas[-1].correction_age_s == 1.0
    # Every epoch not paused was written and reached the reader (bar the first, flushed by
    # pyserial's open, and the last, written as the reader stops).
    assert report.epochs_written + report.epochs_paused == 13
    assert stats["accepted.GGA"] + stats["rejected.NO_FIX"] >= report.epochs_written - 2


def test_unread_backlog_is_discarded_not_delivered_late(scenario: Scenario, tmp_path: Path) -> None:
    vehicle, daemon, _ = start(scenario, tmp_path, serial_backlog=300)
    daemon.read_serial = False
    fresh: list[float] = []

    async def script() -> None:
        await after(vehicle, 0.75)  # about eight epochs (~800 bytes) pile up unread
        assert vehicle.report().serial_bytes_flushed > 0
        daemon.read_serial = True
        await after(vehicle, 0.15)
        first = next(e for e in daemon.sentences if isinstance(e, GgaFix))
        assert first.utc_seconds is not None
        fresh.append(vehicle.epochs[-1].utc_seconds - first.utc_seconds)

    report = asyncio.run(drive(vehicle, daemon, script, duration=1.0))
    assert report.epochs_dropped == 0
    assert report.epochs_written == 11
    # The first sentence read is at most ~3 epochs old (300 bytes), not 1 s old.
    assert fresh
    assert 0.0 <= fresh[0] <= 0.35


# --------------------------------------------------------------------------------------------
# CAN


def test_can_frames_at_their_rates_decode_cleanly(scenario: Scenario, tmp_path: Path) -> None:
    vehicle, daemon, _ = start(scenario, tmp_path, speed=1.5)

    async def script() -> None:
        await after(vehicle, 0.2)
        status = PROTOCOL.encode_status(
            mode=ControllerMode.ENGAGED,
            law=LawCode.BACKSTEPPING,
            fault=FaultCode.NONE,
            y_t=0.12,
            geometry=scenario.runs[2].implement,
            counter=3,
        )
        daemon.outbox.append(status)

    report = asyncio.run(drive(vehicle, daemon, script, duration=1.0))
    assert all(n == 0 for n in daemon.can_rx.rejections.values()), daemon.can_rx.rejections
    steering = daemon.of(MessageKind.STEER_ANGLE_SENSOR)
    speed = daemon.of(MessageKind.VEHICLE_SPEED)
    ecu = daemon.of(MessageKind.ECU_STATUS)
    # 100 / 50 / 20 Hz over [0, 1] s. The first frames go out before this bus exists (the
    # vehicle is ready, then ticks at once); from the first one received (its counter is its
    # index, below 16), every frame arrives, none lost, none rejected.
    assert report.frames_sent == {"STEER_ANGLE_SENSOR": 101, "VEHICLE_SPEED": 51, "ECU_STATUS": 21}
    for readings, sent in ((steering, 101), (speed, 51), (ecu, 21)):
        assert 0 <= readings[0].counter <= 3
        assert len(readings) == sent - readings[0].counter
    assert [r.counter for r in steering[:3]] == [steering[0].counter + i for i in range(3)]
    assert all(isinstance(r, SteeringReading) for r in steering)
    enc_noise = scenario.sensors.encoder_noise
    assert all(abs(r.angle) < 5 * enc_noise + 1e-4 for r in steering)  # wheel straight
    assert all(isinstance(r, SpeedReading) and abs(r.speed - 1.5) < 0.03 for r in speed)
    assert all(isinstance(r, EcuStatus) for r in ecu)
    assert all(r.autosteer_available and not r.override and not r.fault for r in ecu)
    assert report.setpoints_enabled == 0
    assert report.engaged_ticks == 0
    status_seen = vehicle.controller_status
    assert status_seen is not None
    assert status_seen.y_t == pytest.approx(0.12)
    assert report.status_frames == 1


@pytest.mark.parametrize(("angle", "expected"), [(0.15, 0.15), (0.6, MAX_ANGLE)])
def test_enabled_setpoint_steers_the_wheel(
    scenario: Scenario, tmp_path: Path, angle: float, expected: float
) -> None:
    vehicle, daemon, _ = start(scenario, tmp_path, setpoint_timeout=0.3)
    daemon.command = (angle, True)

    async def script() -> None:
        await until(lambda: vehicle.truth.engaged)
        # Dead time, rate limit (0.5 s to 30 deg) and lag: within 1 mrad after 0.9 s.
        await after(vehicle, 1.0)

    report = asyncio.run(drive(vehicle, daemon, script))
    truth = vehicle.truth
    assert truth.engaged
    assert truth.manual_reason is None
    assert truth.steering_angle == pytest.approx(expected, abs=1e-3)
    measured = daemon.of(MessageKind.STEER_ANGLE_SENSOR)[-5:]
    assert all(r.angle == pytest.approx(expected, abs=5e-3) for r in measured)
    assert report.setpoints_rejected == 0
    assert daemon.sent - 5 <= report.setpoints_enabled <= daemon.sent
    assert report.rows[-1].delta_cmd == pytest.approx(angle, abs=1e-4)  # DBC resolution
    # Steering left from a straight start: O ends left of the path.
    assert report.rows[-1].lat_err > 0.02


def test_disabled_setpoint_hands_back_and_holds_the_wheel(
    scenario: Scenario, tmp_path: Path
) -> None:
    vehicle, daemon, _ = start(scenario, tmp_path, setpoint_timeout=0.3)
    daemon.command = (0.15, True)
    latched: list[float] = []

    async def script() -> None:
        await until(lambda: vehicle.truth.engaged)
        await after(vehicle, 0.7)
        daemon.command = (-0.3, False)  # the angle of a disabled set-point means nothing
        await until(lambda: vehicle.truth.manual_reason is ManualReason.DISABLED)
        latched.append(vehicle.truth.steering_request)
        await after(vehicle, 0.3)

    report = asyncio.run(drive(vehicle, daemon, script))
    truth = vehicle.truth
    assert not truth.engaged
    assert truth.manual_reason is ManualReason.DISABLED
    # Held: latched where the wheel was at the hand-over, and the wheel settled there.
    assert latched[0] == pytest.approx(0.15, abs=2e-3)
    assert truth.steering_request == latched[0]
    assert truth.steering_angle == pytest.approx(latched[0], abs=1e-4)
    assert report.setpoints_disabled > 5
    assert report.setpoints_enabled > 10
    assert report.disengagements == 1
    assert report.rows[-1].delta_cmd is None


def test_setpoint_timeout_drops_to_manual(scenario: Scenario, tmp_path: Path) -> None:
    vehicle, daemon, _ = start(scenario, tmp_path)
    daemon.command = (-0.1, True)
    took: list[float] = []

    async def script() -> None:
        await until(lambda: vehicle.truth.engaged)
        await after(vehicle, 0.6)
        daemon.command = None
        silent_since = time.monotonic()
        await until(lambda: not vehicle.truth.engaged)
        took.append(time.monotonic() - silent_since)
        await after(vehicle, 0.2)

    report = asyncio.run(drive(vehicle, daemon, script))
    truth = vehicle.truth
    assert truth.manual_reason is ManualReason.TIMEOUT
    assert truth.steering_angle == pytest.approx(-0.1, abs=2e-3)
    assert report.disengagements == 1
    # The last frame left at most one 20 ms send period before the silence; the margin above
    # the 0.1 s timeout is for scheduling jitter on a loaded machine.
    assert 0.07 <= took[0] <= 0.4


def test_bad_checksum_and_repeated_counter_are_rejected(scenario: Scenario, tmp_path: Path) -> None:
    vehicle, daemon, _ = start(scenario, tmp_path)
    daemon.command = (0.2, True)
    daemon.corrupt = True
    corrupted: list[LiveReport] = []
    wheel: list[float] = []

    async def script() -> None:
        await until(lambda: vehicle.report().setpoints_rejected >= 15)
        corrupted.append(vehicle.report())
        wheel.append(vehicle.truth.steering_angle)
        daemon.corrupt = False
        daemon.repeat = True  # a frozen sender: the same frame (same counter) again and again
        await until(lambda: vehicle.report().disengagements == 1)
        await until(lambda: vehicle.report().rejections.get("repeated_counter", 0) >= 10)

    report = asyncio.run(drive(vehicle, daemon, script))
    # Bad checksums: every frame rejected, never applied, the wheel stays straight.
    first = corrupted[0]
    assert first.setpoints_rejected == first.rejections["bad_checksum"] >= 15
    assert first.setpoints_enabled == 0
    assert first.engaged_ticks == 0
    assert abs(wheel[0]) < 1e-9
    # A frozen sender: its first frame is accepted (a new counter), every repeat is rejected,
    # so the ECU drops to manual one timeout later instead of following it for ever.
    assert report.setpoints_enabled == 1
    assert report.setpoints_rejected >= daemon.sent - 6
    assert 3 <= report.engaged_ticks <= 25  # about the 0.1 s timeout at 100 Hz
    assert vehicle.truth.manual_reason is ManualReason.TIMEOUT


def test_override_disengages_and_needs_a_disable_to_rearm(
    scenario: Scenario, tmp_path: Path
) -> None:
    # A silence of setpoint_timeout also re-arms; a long timeout keeps scheduling jitter on a
    # loaded machine from doing it here.
    vehicle, daemon, _ = start(scenario, tmp_path, setpoint_timeout=0.5)
    daemon.command = (0.1, True)
    states: dict[str, tuple[bool, ManualReason | None, float]] = {}

    def snap(name: str) -> None:
        t = vehicle.truth
        states[name] = (t.engaged, t.manual_reason, t.steering_angle)

    async def script() -> None:
        await until(lambda: vehicle.truth.engaged)
        await after(vehicle, 0.5)
        snap("engaged")
        vehicle.set_override(True)
        await after(vehicle, 0.15)
        snap("override")
        vehicle.set_override(False)
        await after(vehicle, 0.15)
        snap("released")  # the daemon kept sending "enable" throughout
        daemon.command = (0.1, False)
        await until(lambda: vehicle.truth.manual_reason is ManualReason.DISABLED)
        daemon.command = (-0.05, True)
        await until(lambda: vehicle.truth.engaged)
        await after(vehicle, 0.6)
        snap("rearmed")

    asyncio.run(drive(vehicle, daemon, script))
    assert states["engaged"][:2] == (True, None)
    assert states["override"][:2] == (False, ManualReason.OVERRIDE)
    assert states["override"][2] == pytest.approx(0.1, abs=3e-3)  # held
    assert states["released"][:2] == (False, ManualReason.REARM)
    assert states["rearmed"][:2] == (True, None)
    assert states["rearmed"][2] == pytest.approx(-0.05, abs=2e-3)
    overrides = [r.override for r in daemon.of(MessageKind.ECU_STATUS)]
    assert any(overrides)
    assert not overrides[0]
    assert not overrides[-1]


# --------------------------------------------------------------------------------------------
# Path end, settings, errors


def test_a_stall_is_integrated_not_replayed(scenario: Scenario, tmp_path: Path) -> None:
    vehicle, daemon, _ = start(scenario, tmp_path)
    x: list[float] = []

    async def script() -> None:
        await after(vehicle, 0.3)
        x.append(vehicle.truth.pose.x)
        time.sleep(0.5)  # block the event loop on purpose: the simulator is stalled
        await after(vehicle, 0.01)
        x.append(vehicle.truth.pose.x)

    started = time.monotonic()
    report = asyncio.run(drive(vehicle, daemon, script, duration=1.0))
    wall = time.monotonic() - started
    assert report.stop_reason == "duration"
    assert 45 <= report.skipped_ticks <= 60
    # The vehicle kept moving through the stall (2 m/s: about 1 m in 0.5 s), in real time...
    assert x[1] - x[0] == pytest.approx(2.0 * 0.5, abs=0.15)
    assert wall < 1.6
    # ...but no burst of frames made up for the ticks that were skipped.
    assert report.frames_sent["STEER_ANGLE_SENSOR"] == report.ticks
    assert report.ticks + report.skipped_ticks == 101
    # The bus stayed clean across the stall: after the silence the counters just go on.
    assert all(n == 0 for n in daemon.can_rx.rejections.values())


def test_stops_at_the_path_end_with_exact_tool_error(tmp_path: Path) -> None:
    file = tmp_path / "short.toml"
    file.write_text(
        "\n".join(
            [
                'name = "short"',
                "[path]",
                "[[path.segments]]",
                'name = "L1"',
                'kind = "straight"',
                "length = 8.0",
                "[sensors]",
                "position_noise = 0.0",
                "[start]",
                "s = 3.0",
                "tool_offset = 0.2",
                "[[runs]]",
                'law = "backstepping"',
            ]
        )
    )
    short = load_scenario(file)
    cfg = live_settings(tmp_path, speed=5.0)
    vehicle = LiveVehicle(short, short.runs[0], cfg)
    report = asyncio.run(drive(vehicle, Daemon(cfg.serial_link, cfg.can_channel), duration=5.0))
    assert report.stop_reason == "path end"
    # From s = 3 to 7 (length 8 minus the 1 m end margin) at 5 m/s: 0.8 s.
    assert report.duration == pytest.approx(0.8, abs=0.02)
    assert len(report.rows) == report.ticks
    s = [r.s for r in report.rows]
    assert all(b > a for a, b in itertools.pairwise(s))
    # Wheel straight, so T stays 0.2 m left of the path and O at 0.2 - Ty = 0.7 m.
    assert all(r.tool_err == pytest.approx(0.2, abs=1e-3) for r in report.rows)
    assert all(r.lat_err == pytest.approx(0.7, abs=1e-3) for r in report.rows)
    assert report.tool_error.median == pytest.approx(0.2, abs=1e-3)
    assert not cfg.serial_link.is_symlink()


def test_refuses_to_replace_a_regular_file(scenario: Scenario, tmp_path: Path) -> None:
    cfg = live_settings(tmp_path)
    cfg.serial_link.write_text("not a link")
    vehicle = LiveVehicle(scenario, scenario.runs[0], cfg)

    async def main() -> None:
        task = asyncio.create_task(vehicle.run(1.0))
        with pytest.raises(RuntimeError, match="did not start"):
            await vehicle.wait_ready()
        with pytest.raises(ConfigError, match="not a symlink"):
            await task

    asyncio.run(main())
    assert cfg.serial_link.read_text() == "not a link"


def test_replaces_a_stale_symlink_and_stop_ends_the_run(scenario: Scenario, tmp_path: Path) -> None:
    cfg = live_settings(tmp_path)
    os.symlink("/dev/pts/does-not-exist", cfg.serial_link)
    vehicle = LiveVehicle(scenario, scenario.runs[0], cfg)

    async def main() -> LiveReport:
        task = asyncio.create_task(vehicle.run())
        await vehicle.wait_ready()
        assert os.readlink(cfg.serial_link) == vehicle.device
        await asyncio.sleep(0.2)
        vehicle.stop()
        return await task

    report = asyncio.run(main())
    assert report.stop_reason == "stopped"
    assert 0.1 < report.duration < 0.5
    assert not cfg.serial_link.is_symlink()


def test_cancellation_cleans_up(scenario: Scenario, tmp_path: Path) -> None:
    cfg = live_settings(tmp_path)
    vehicle = LiveVehicle(scenario, scenario.runs[0], cfg)

    async def main() -> None:
        task = asyncio.create_task(vehicle.run())
        await vehicle.wait_ready()
        await asyncio.sleep(0.1)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(main())
    assert vehicle.report().stop_reason == "cancelled"
    assert not cfg.serial_link.is_symlink()


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("physics_rate", 0.0),
        ("physics_rate", 5.0),
        ("encoder_rate", 200.0),  # above physics_rate
        ("speed_rate", math.nan),
        ("speed", 31.0),
        ("speed", -1.0),
        ("setpoint_timeout", 0.0),
        ("can_bitrate", 0),
        ("satellites", 100),
        ("talker", "gp"),
        ("serial_backlog", -1),
        ("max_rows", 0),
    ],
)
def test_settings_are_validated(tmp_path: Path, key: str, value: Any) -> None:
    with pytest.raises(ConfigError) as err:
        LiveSettings(serial_link=tmp_path / "gnss", **{key: value})
    assert err.value.key == key


def test_unknown_can_interface_is_a_config_error(scenario: Scenario, tmp_path: Path) -> None:
    cfg = live_settings(tmp_path, can_interface="no-such-interface")
    vehicle = LiveVehicle(scenario, scenario.runs[0], cfg)
    with pytest.raises(ConfigError, match="can_interface"):
        asyncio.run(vehicle.run(0.5))
    assert not cfg.serial_link.is_symlink()


# --------------------------------------------------------------------------------------------
# Sans-IO pieces


@given(
    east=st.floats(-5000.0, 5000.0),
    north=st.floats(-5000.0, 5000.0),
    up=st.floats(-10.0, 10.0),
    yaw=st.floats(-math.pi, math.pi),
    utc=st.floats(0.0, 86399.0),
    quality=st.sampled_from([1, 2, 4, 5]),
)
@settings(max_examples=150, deadline=None)
def test_epoch_sentences_round_trip(
    east: float, north: float, up: float, yaw: float, utc: float, quality: int
) -> None:
    data = epoch_sentences(
        east, north, up, yaw, datum=DEFAULT_DATUM, utc_seconds=utc, quality=quality
    )
    receiver = NmeaReceiver()
    events = receiver.feed(data, 1.0)
    assert len(events) == 2
    gga, hdt = events
    assert isinstance(gga, GgaFix)
    assert isinstance(hdt, HeadingReading)
    assert gga.quality == quality
    assert gga.height_m is not None
    assert gga.utc_seconds == pytest.approx(utc, abs=0.0051)
    assert (gga.correction_age_s is not None) == (quality in (2, 4, 5))
    e, n, u = geodetic_to_enu(gga.latitude_deg, gga.longitude_deg, gga.height_m, DEFAULT_DATUM)
    assert math.hypot(e - east, n - north) < 1e-3
    assert u == pytest.approx(up, abs=1e-3)
    assert abs(math.remainder(hdt.yaw - yaw, 2 * math.pi)) < math.radians(1e-3)


def test_no_fix_epoch_is_rejected_as_such() -> None:
    data = epoch_sentences(1.0, 2.0, 1.5, 0.3, datum=DEFAULT_DATUM, utc_seconds=3600.0, quality=0)
    receiver = NmeaReceiver()
    assert receiver.feed(data, 0.0) == []
    assert receiver.stats["rejected.NO_FIX"] == 1
    assert receiver.stats["rejected.EMPTY_HEADING"] == 1
    assert receiver.stats["rejected.BAD_CHECKSUM"] == 0


@given(rate=st.floats(0.5, 100.0), physics=st.sampled_from([50.0, 100.0, 200.0]))
def test_rate_schedule_counts_and_never_bunches(rate: float, physics: float) -> None:
    rate = min(rate, physics)
    schedule = RateSchedule(rate)
    ticks = 2000
    due = [k for k in range(ticks) if schedule.due(k / physics)]
    horizon = (ticks - 1) / physics
    assert abs(len(due) - (math.floor(horizon * rate + 1e-6) + 1)) <= 1
    # Event n lands on the first tick at or after n / rate.
    for n, k in enumerate(due[:50]):
        assert k == math.ceil(n * physics / rate - 1e-6 * physics / rate)


def test_rate_schedule_exact_when_it_divides() -> None:
    schedule = RateSchedule(10.0)
    assert [k for k in range(101) if schedule.due(k / 100.0)] == list(range(0, 101, 10))
    skipping = RateSchedule(10.0)
    assert skipping.due(0.0)
    assert not skipping.due(0.05)
    assert skipping.due(0.73)  # a late poll: one event, the missed ones are skipped
    assert not skipping.due(0.79)
    assert skipping.due(0.8)


def _cmd(angle: float, enable: bool, at: float) -> SetpointCommand:
    return SetpointCommand(angle, enable, 0, at)


def test_ecu_engages_times_out_and_latches_the_hold() -> None:
    ecu = SimulatedEcu(0.1)
    first = ecu.decide(0.0, 0.02)
    assert (first.engaged, first.reason, first.request) == (False, ManualReason.NO_SETPOINT, 0.02)
    ecu.on_setpoint(_cmd(0.3, True, 1.0))
    d = ecu.decide(1.05, 0.1)
    assert d.engaged
    assert d.request == 0.3
    assert d.setpoint == 0.3
    d = ecu.decide(1.11, 0.25)  # 0.11 s since the last set-point
    assert not d.engaged
    assert d.reason is ManualReason.TIMEOUT
    assert d.request == 0.25
    assert ecu.decide(1.3, 0.27).request == 0.25  # latched, not following the wheel
    ecu.on_setpoint(_cmd(-0.2, True, 1.4))
    assert ecu.decide(1.41, 0.25).request == -0.2


@given(
    events=st.lists(
        st.tuples(
            st.sampled_from(["enable", "disable", "override", "release", "fault", "clear"]),
            st.floats(0.0, 0.3),
        ),
        max_size=40,
    )
)
def test_ecu_engaged_only_when_every_condition_holds(events: list[tuple[str, float]]) -> None:
    ecu = SimulatedEcu(0.1)
    now = 0.0
    last: tuple[bool, float] | None = None
    wheel = 0.0
    hold: float | None = None
    for action, dt in events:
        now += dt
        if action in ("enable", "disable"):
            last = (action == "enable", now)
            ecu.on_setpoint(_cmd(0.1, action == "enable", now))
        elif action in ("override", "release"):
            ecu.override = action == "override"
        else:
            ecu.fault = action == "fault"
        wheel += 0.01
        d = ecu.decide(now, wheel)
        fresh_enable = last is not None and last[0] and now - last[1] <= 0.1
        if d.engaged:
            assert fresh_enable
            assert not ecu.override
            assert not ecu.fault
            assert d.request == 0.1
            assert d.reason is None
            hold = None
        else:
            assert d.reason is not None
            assert d.setpoint is None
            if hold is None:
                hold = wheel
            assert d.request == hold  # one latched angle per manual stretch
        if ecu.override:
            assert not d.engaged


def test_an_installed_dbc_is_the_simulators_default(
    scenario: Scenario, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A non-editable install has no source tree's dbc/: the live simulator and the demo's
    daemon configuration take ``<prefix>/share/implementd/implementd.dbc``, as the daemon does."""
    share = tmp_path / "prefix" / "share" / "implementd"
    share.mkdir(parents=True)
    installed = share / "implementd.dbc"
    installed.write_bytes(DEFAULT_DBC.read_bytes())
    monkeypatch.setattr("sys.prefix", str(tmp_path / "prefix"))
    assert live_settings(tmp_path).dbc == installed
    config_file = tmp_path / "implementd.toml"
    write_scenario_config(config_file, tmp_path / "path.csv", scenario, scenario.runs[0])
    assert f'dbc = "{installed}"' in config_file.read_text(encoding="utf-8")
