"""Failure behaviour of the daemon's decision core, case by case, with explicit times.

Each case drives a :class:`~implementd.core.connection.Connection` the way the daemon does --
NMEA as bytes into its real :class:`~implementd.protocol.nmea.NmeaReceiver`, CAN as real frames
into its :class:`~implementd.protocol.can.CanReceiver` -- engages it, injects the bad input, and
asserts:

(a) nothing raises; (b) what the following ticks command: either the law goes on (the input is
rejected and counted, nothing else changes) or the set-point goes out disabled at the measured
angle; (c) the fault (or rejection reason) named; (d) the first disabled frame comes no later
than the fault's threshold plus two control periods after its cause; (e) once the input is
healthy again the supervisor returns to READY, never to ENGAGED by itself.

The case ids (``test_case[<id>]``) are the ones ``docs/reliability.md`` cites.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path as FilePath
from typing import Any

import can
import numpy as np
import pytest
from conftest import DAEMON_CONFIG

from implementd.core.connection import Connection, Snapshot
from implementd.core.estimation import Pose2D
from implementd.core.geodesy import Datum
from implementd.core.geometry import ImplementGeometry
from implementd.core.path import Path
from implementd.core.supervisor import Fault, Mode, SupervisorThresholds
from implementd.errors import ConfigError, ImplementdError, PathError
from implementd.formats.config import DaemonConfig, load_config
from implementd.io.daemon import Daemon
from implementd.io.dbc_file import load_protocol
from implementd.io.effects import EffectRunner
from implementd.io.files import load_path
from implementd.protocol.can import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_RX_WARNING,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_RESTARTED,
    CanProtocol,
    DbcVehicle,
    MessageKind,
    RejectReason,
    RollingCounter,
    SetpointCommand,
)
from implementd.protocol.control import ControlHandler, Pending
from implementd.protocol.nmea import with_checksum
from implementd.sim.peer import PeerSettings, VehicleSide

REPO = FilePath(__file__).resolve().parents[1]
DBC = REPO / "dbc" / "implementd.dbc"
DATUM = Datum(45.7597, 3.1106, 400.0)
RATE = 50.0
PERIOD = 1.0 / RATE
SPEED = 0.75
STEERING = math.radians(2.0)  # the measured wheel angle: disabled frames must carry it
ANGLE_LSB = math.radians(0.005)  # STEER_CMD resolution
EPOCH_TICKS = 5  # GNSS at 10 Hz, control at 50 Hz
FAULT_AT = 2.0  # the bad input starts here (an epoch tick)
WINDOW = 1.0  # how long it lasts


def make_config(tmp_path: FilePath, extra: str = "") -> DaemonConfig:
    file = tmp_path / "implementd.toml"
    file.write_text(DAEMON_CONFIG.format(dbc=DBC, rate=RATE, law="backstepping", extra=extra))
    return load_config(file)


def straight_path(yaw: float = 0.0, length: float = 200.0) -> Path:
    s = np.linspace(0.0, length, int(length / 0.5) + 1)
    return Path.from_enu(
        np.column_stack([s * math.cos(yaw), s * math.sin(yaw)]),
        datum=DATUM,
        smoothing_length=0.0,
        name="straight",
    )


def curved_path(radius: float = 4.0) -> Path:
    """40 m east, a left quarter circle of ``radius``, 30 m north: H5 binds at Ts^2+Ty^2 = R^2."""
    straight = np.column_stack([np.linspace(0.0, 40.0, 81), np.zeros(81)])
    angles = np.linspace(0.0, math.pi / 2, 60)[1:]
    arc = np.column_stack([40.0 + radius * np.sin(angles), radius * (1.0 - np.cos(angles))])
    top = np.column_stack([np.full(60, 40.0 + radius), radius + np.linspace(0.5, 30.0, 60)])
    return Path.from_enu(
        np.vstack([straight, arc, top]), datum=DATUM, smoothing_length=0.0, name="curve"
    )


Tick = tuple[float, Snapshot]
NmeaHook = Callable[["World", float, int], bytes | None]
CanHook = Callable[["World", float, dict[str, can.Message]], list[can.Message]]


class World:
    """A vehicle driving along a straight path, speaking real NMEA and CAN frames.

    O starts 0.4 m left of the path (T, 0.5 m right of O, is then 0.1 m right of the path) and
    moves at SPEED along the path; the encoder reports STEERING. Inputs go in the order the
    daemon's loop sees them: the GNSS epoch (every fifth tick), the vehicle's frames, the tick.
    """

    def __init__(
        self,
        tmp_path: FilePath,
        *,
        yaw: float = 0.0,
        path: Path | None = None,
        extra: str = "",
        lateral: float = 0.4,
    ) -> None:
        self.config = make_config(tmp_path, extra)
        self.protocol: CanProtocol = load_protocol(self.config.can.dbc)
        self.yaw = yaw
        self.core = Connection(self.config, DbcVehicle(self.protocol), path or straight_path(yaw))
        # The vehicle's end of the wires (implementd.sim.peer): formats the epochs, encodes the
        # sensor frames with their counters and CRC, and validates STEER_CMD as the ECU does.
        self.side = VehicleSide(
            self.protocol,
            PeerSettings(
                datum=DATUM,
                antenna=self.config.vehicle.antenna,
                gnss_rate=RATE / EPOCH_TICKS,
                encoder_rate=RATE,
                speed_rate=RATE,
                ecu_rate=RATE,
            ),
            utc0=43200.0,
        )
        self.start = Pose2D(
            10.0 * math.cos(yaw) - lateral * math.sin(yaw),
            10.0 * math.sin(yaw) + lateral * math.cos(yaw),
            yaw,
        )
        self.steering = STEERING
        self.tick_index = 0
        self.later: dict[int, list[bytes]] = {}
        self.last_good: dict[str, float] = {}
        self.ticks: list[Tick] = []

    # -- what the vehicle sends -------------------------------------------------------------

    def pose(self, now: float) -> Pose2D:
        d = SPEED * now
        return Pose2D(
            self.start.x + d * math.cos(self.yaw), self.start.y + d * math.sin(self.yaw), self.yaw
        )

    def gga(self, now: float, *, quality: int = 4, north_offset: float = 0.0) -> str:
        sample = self.side.exact(self.pose(now)).measure_gnss()
        sample = replace(sample, north=sample.north + north_offset)
        return self.side.epoch_lines(now, sample, quality=quality)[0]

    def hdt(self) -> str:
        return self.side.epoch_lines(0.0, self.side.exact(self.pose(0.0)).measure_gnss())[1]

    def frames(self, now: float) -> dict[str, can.Message]:
        side = self.side
        made = {
            "steer": side.steering_frame(self.steering, valid=True),
            "speed": side.speed_frame(SPEED, valid=True),
            "ecu": side.ecu_status_frame(autosteer_available=True, override=False, fault=False),
        }
        good = {name: msg for name, msg in made.items() if msg is not None}
        assert len(good) == len(made)
        return good

    # -- feeding the core -------------------------------------------------------------------

    def feed_nmea(self, data: bytes, now: float) -> None:
        self.core.on_gnss_bytes(data, now)

    def feed_frame(self, msg: can.Message, now: float) -> None:
        self.core.on_can_frame(msg, now)

    def step(self, now: float, nmea: NmeaHook | None = None, frames: CanHook | None = None) -> Tick:
        k = self.tick_index
        self.tick_index += 1
        for data in self.later.pop(k, []):
            self.feed_nmea(data, now)
        if k % EPOCH_TICKS == 0:
            hooked = nmea(self, now, k // EPOCH_TICKS) if nmea is not None else None
            if hooked is None:
                self.feed_nmea((self.gga(now) + self.hdt()).encode(), now)
                self.last_good["gnss"] = self.last_good["heading"] = now
            else:
                self.feed_nmea(hooked, now)
        good = self.frames(now)
        if frames is None:
            for msg in good.values():
                self.feed_frame(msg, now)
            self.last_good.update(encoder=now, speed=now, ecu=now)
        else:
            for msg in frames(self, now, good):
                self.feed_frame(msg, now)
        output = self.core.tick(now)
        tick = (now, output)
        self.ticks.append(tick)
        return tick

    def run(
        self, start: float, end: float, nmea: NmeaHook | None = None, frames: CanHook | None = None
    ) -> list[Tick]:
        return [
            self.step(start + k * PERIOD, nmea, frames)
            for k in range(round((end - start) / PERIOD))
        ]

    def engage(self) -> None:
        """Healthy inputs until READY, engage at 1 s, one healthy engaged second."""
        self.run(0.0, 1.0)
        assert self.core.mode is Mode.READY, self.core.snapshot
        assert self.core.request_engage(1.0).accepted
        ticks = self.run(1.0, FAULT_AT)
        assert all(out.enabled for _, out in ticks)

    def decoded(self, output: Snapshot) -> SetpointCommand:
        """The set-point as the ECU decodes it (its own checks: CRC, counter, range)."""
        reading = self.side.on_frame(output.frames[0], output.at).reading
        assert isinstance(reading, SetpointCommand)
        return reading


# --------------------------------------------------------------------------------------------
# Building bad input


def corrupt_checksum(line: str) -> str:
    body, digits = line.rstrip("\r\n").rsplit("*", 1)
    wrong = (int(digits, 16) ^ 0x5A) & 0xFF
    return f"{body}*{wrong:02X}\r\n"


def strip_checksum(line: str) -> str:
    return line.rstrip("\r\n").rsplit("*", 1)[0] + "\r\n"


def gga_fields(world: World, now: float, **changes: str) -> str:
    """A GGA with some fields replaced and a *valid* checksum (the fields, not the frame, bad)."""
    fields = world.gga(now).rstrip("\r\n")[1:].split("*")[0].split(",")
    index = {"time": 1, "lat": 2, "lat_dir": 3, "lon": 4, "lon_dir": 5, "quality": 6, "sats": 7}
    for name, value in changes.items():
        fields[index[name]] = value
    return with_checksum(",".join(fields))


def raw_hdt(heading: str) -> str:
    return with_checksum(f"GPHDT,{heading},T")


def epoch(world: World, now: float, *, gga: str | None = None, hdt: str | None = None) -> bytes:
    return (
        (gga if gga is not None else world.gga(now)) + (hdt if hdt is not None else world.hdt())
    ).encode()


def _nmea_flapping(world: World, now: float, n: int) -> bytes:
    return epoch(world, now, gga=world.gga(now, quality=5 if n % 2 == 0 else 4))


def _nmea_jump(world: World, now: float, n: int) -> bytes | None:
    if now != FAULT_AT:  # one epoch only
        return None
    return epoch(world, now, gga=world.gga(now, north_offset=5.0))


def _nmea_hdt_late(world: World, now: float, n: int) -> bytes:
    # The heading of each epoch arrives 60 ms after its position (> the 50 ms pairing window),
    # i.e. just before the next position: every pair mixes two epochs.
    world.later.setdefault(world.tick_index + 2, []).append(world.hdt().encode())
    return world.gga(now).encode()


def _frames_replace(name: str, make: Callable[[World, can.Message], can.Message | None]) -> CanHook:
    def hook(world: World, now: float, good: dict[str, can.Message]) -> list[can.Message]:
        out = [msg for key, msg in good.items() if key != name]
        bad = make(world, good[name])
        if bad is not None:
            out.append(bad)
        return out

    return hook


def _frames_extra(make: Callable[[World, float], Iterable[can.Message]]) -> CanHook:
    def hook(world: World, now: float, good: dict[str, can.Message]) -> list[can.Message]:
        return [*make(world, now), *good.values()]

    return hook


def _short(msg: can.Message) -> can.Message:
    return can.Message(
        arbitration_id=msg.arbitration_id, data=bytes(msg.data[:6]), is_extended_id=False
    )


def _bad_crc(msg: can.Message) -> can.Message:
    data = bytearray(msg.data)
    data[7] ^= 0x01
    return can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False)


class _Frozen:
    """A sender stuck on one frame (repeated counter)."""

    def __init__(self) -> None:
        self.frame: can.Message | None = None

    def __call__(self, world: World, msg: can.Message) -> can.Message:
        if self.frame is None:
            self.frame = msg
        return self.frame


def _last(world: World, kind: MessageKind) -> RollingCounter:
    counter = world.side.last_counter(kind)
    assert counter is not None
    return counter


def _stale_counter(world: World, msg: can.Message) -> can.Message:
    # A frame older than the last one accepted: counter 4 steps behind (d = 12 > max jump 7).
    counter = RollingCounter((_last(world, MessageKind.STEER_ANGLE_SENSOR).value - 4) % 16)
    frame = world.side.steering_frame(world.steering, valid=True, counter=counter)
    assert frame is not None
    return frame


def _steer_with(valid: bool) -> Callable[[World, can.Message], can.Message]:
    def make(world: World, msg: can.Message) -> can.Message:
        counter = _last(world, MessageKind.STEER_ANGLE_SENSOR)
        frame = world.side.steering_frame(world.steering, valid=valid, counter=counter)
        assert frame is not None
        return frame

    return make


def _ecu_with(**flags: bool) -> Callable[[World, can.Message], can.Message]:
    def make(world: World, msg: can.Message) -> can.Message:
        counter = _last(world, MessageKind.ECU_STATUS)
        values = {"autosteer_available": True, "override": False, "fault": False, **flags}
        frame = world.side.ecu_status_frame(counter=counter, **values)
        assert frame is not None
        return frame

    return make


def _error_frame(classes: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(arbitration_id=classes, is_error_frame=True, data=data, is_extended_id=True)


def _unknown_flood(world: World, now: float) -> Iterable[can.Message]:
    # 200 frames per 20 ms tick: 10,000 frames/s of IDs nobody sends in the DBC.
    for i in range(200):
        yield can.Message(arbitration_id=0x400 + i, data=bytes(8), is_extended_id=False)


def _forged_angle(world: World, now: float) -> Iterable[can.Message]:
    # An encoder frame claiming 10 deg with a broken CRC, and one on an extended ID, a remote
    # frame and an FD frame with the encoder's ID: none of them may move the measured angle.
    counter = _last(world, MessageKind.STEER_ANGLE_SENSOR).next()
    forged = world.protocol.encode_steering_angle(math.radians(10.0), True, counter)
    yield _bad_crc(forged)
    yield can.Message(arbitration_id=0x110, data=forged.data, is_extended_id=True)
    yield can.Message(arbitration_id=0x110, is_remote_frame=True, dlc=8, is_extended_id=False)
    yield can.Message(
        arbitration_id=0x110, data=bytes(forged.data), is_fd=True, is_extended_id=False
    )


# --------------------------------------------------------------------------------------------
# The case table


def _th(name: str) -> Callable[[SupervisorThresholds], float]:
    return lambda th: float(getattr(th, name))


def _zero(th: SupervisorThresholds) -> float:
    return 0.0


@dataclass(frozen=True)
class Case:
    """One bad input. ``expect`` "law": rejected and ignored, the law goes on; "disabled": the
    set-point goes out disabled within threshold + 2 periods of ``ref`` (the last good input of
    that kind, or "inject" = the first bad one), naming one of ``faults``."""

    id: str
    expect: str
    nmea: NmeaHook | None = None
    frames: CanHook | None = None
    before: Callable[[World, float], None] | None = None
    faults: frozenset[Fault] = frozenset()
    ref: str = "inject"
    threshold: Callable[[SupervisorThresholds], float] = _zero
    counted: tuple[str, ...] = ()  # NMEA stats keys / CAN reject reasons that must grow
    world: dict[str, Any] = field(default_factory=dict)
    recover: Callable[[World, float], None] | None = None


GNSS_STALE = frozenset({Fault.GNSS_STALE})
HEADING_STALE = frozenset({Fault.HEADING_STALE})
ENCODER_STALE = frozenset({Fault.ENCODER_STALE})
GNSS_MAX_AGE = _th("gnss_max_age")


def _replace_epoch(make: Callable[[World, float], bytes]) -> NmeaHook:
    return lambda world, now, n: make(world, now)


def _epoch_with_quality(quality: int) -> Callable[[World, float], bytes]:
    return lambda world, now: epoch(world, now, gga=world.gga(now, quality=quality))


def _noise_epoch(make: Callable[[World, float], bytes]) -> NmeaHook:
    return lambda world, now, n: make(world, now) + epoch(world, now)


def _send_failure_once(world: World, now: float) -> None:
    if now == FAULT_AT:
        world.core.on_send_result(False, "CanOperationError[ENOBUFS]: queue full", now)


def _error_once(frame: can.Message) -> Callable[[World, float], None]:
    def before(world: World, now: float) -> None:
        if now == FAULT_AT:
            world.feed_frame(frame, now)

    return before


def _restart_bus(world: World, now: float) -> None:
    world.feed_frame(_error_frame(CAN_ERR_RESTARTED), now)


def _crtl_active(world: World, now: float) -> None:
    world.feed_frame(_error_frame(CAN_ERR_CRTL, bytes([0, 0x40, 0, 0, 0, 0, 0, 0])), now)


GLUED_PREFIX = "$GPGGA,120000.00,4545.58"  # a sentence cut off by the next '$'
BINARY = b"\x00" * 64 + b"\x1b[2J\x1b[31m\x07" + bytes(range(256)) + b"\xb5\x62\x01\x07\x5c\x00"

CASES: tuple[Case, ...] = (
    # ---- NMEA framing
    Case(
        "nmea-bad-checksum",
        "disabled",
        nmea=_replace_epoch(
            lambda w, now: (corrupt_checksum(w.gga(now)) + corrupt_checksum(w.hdt())).encode()
        ),
        faults=GNSS_STALE,
        ref="gnss",
        threshold=GNSS_MAX_AGE,
        counted=("rejected.BAD_CHECKSUM",),
    ),
    Case(
        "nmea-bad-checksum-among-good",
        "law",
        # A bad-checksum GGA 3 m away from the truth: used, it would be a position jump.
        nmea=_noise_epoch(lambda w, now: corrupt_checksum(w.gga(now, north_offset=3.0)).encode()),
        counted=("rejected.BAD_CHECKSUM",),
    ),
    Case(
        "nmea-no-checksum",
        "disabled",
        nmea=_replace_epoch(
            lambda w, now: (strip_checksum(w.gga(now)) + strip_checksum(w.hdt())).encode()
        ),
        faults=GNSS_STALE,
        ref="gnss",
        threshold=GNSS_MAX_AGE,
        counted=("rejected.NO_CHECKSUM",),
    ),
    Case(
        "nmea-truncated-line",
        "disabled",
        # Cut mid-sentence by a receiver reset: no terminator, no *hh, then the next line.
        nmea=_replace_epoch(lambda w, now: (w.gga(now)[:40] + w.hdt()[:9]).encode()),
        faults=GNSS_STALE,
        ref="gnss",
        threshold=GNSS_MAX_AGE,
        counted=("rejected.MALFORMED",),
    ),
    Case(
        "nmea-glued-sentences",
        "law",
        nmea=_replace_epoch(lambda w, now: (GLUED_PREFIX + w.gga(now) + w.hdt()).encode()),
        counted=("rejected.MALFORMED", "accepted.GGA"),
    ),
    Case(
        "nmea-nul-binary-escapes",
        "law",
        nmea=_replace_epoch(
            lambda w, now: BINARY + w.gga(now).encode() + b"\x1b[0m\x00\x00" + w.hdt().encode()
        ),
        counted=("bytes_discarded", "accepted.GGA", "accepted.HDT"),
    ),
    Case(
        "nmea-100kB-line-no-newline",
        "law",
        nmea=_noise_epoch(lambda w, now: b"$GPGGA," + b"7" * 100_000),
        counted=("rejected.TOO_LONG", "accepted.GGA"),
    ),
    Case(
        "nmea-100kB-without-dollar",
        "law",
        nmea=_noise_epoch(lambda w, now: bytes(range(0x25, 0x7F)) * 1100),
        counted=("bytes_discarded", "accepted.GGA"),
    ),
    # ---- NMEA: checksum valid, fields corrupt
    Case(
        "nmea-letters-in-latitude",
        "disabled",
        nmea=_replace_epoch(lambda w, now: epoch(w, now, gga=gga_fields(w, now, lat="45O5.5820"))),
        faults=GNSS_STALE,
        ref="gnss",
        threshold=GNSS_MAX_AGE,
        counted=("rejected.BAD_FIELD",),
    ),
    Case(
        "nmea-minutes-75",
        "disabled",
        nmea=_replace_epoch(lambda w, now: epoch(w, now, gga=gga_fields(w, now, lat="4575.5820"))),
        faults=GNSS_STALE,
        ref="gnss",
        threshold=GNSS_MAX_AGE,
        counted=("rejected.BAD_FIELD",),
    ),
    Case(
        "nmea-leap-second-235960",
        "law",
        nmea=_replace_epoch(lambda w, now: epoch(w, now, gga=gga_fields(w, now, time="235960.00"))),
        counted=("accepted.GGA",),
    ),
    Case(
        "nmea-zero-filled-no-fix",
        "disabled",
        nmea=_replace_epoch(
            lambda w, now: epoch(
                w,
                now,
                gga=gga_fields(w, now, lat="0000.0000", lon="00000.0000", quality="0", sats="00"),
            )
        ),
        faults=GNSS_STALE,
        ref="gnss",
        threshold=GNSS_MAX_AGE,
        counted=("rejected.NO_FIX",),
    ),
    Case(
        "nmea-zero-position-claiming-rtk",
        "disabled",
        nmea=_replace_epoch(
            lambda w, now: epoch(w, now, gga=gga_fields(w, now, lat="0000.0000", lon="00000.0000"))
        ),
        faults=GNSS_STALE,
        ref="gnss",
        threshold=GNSS_MAX_AGE,
        counted=("rejected.ZERO_POSITION",),
    ),
    Case(
        "nmea-quality-0",
        "disabled",
        nmea=_replace_epoch(lambda w, now: epoch(w, now, gga=w.gga(now, quality=0))),
        faults=GNSS_STALE,
        ref="gnss",
        threshold=GNSS_MAX_AGE,
        counted=("rejected.NO_FIX",),
    ),
    *(
        Case(
            f"nmea-quality-{q}",
            "disabled",
            nmea=_replace_epoch(_epoch_with_quality(q)),
            faults=frozenset({Fault.FIX_QUALITY}),
            counted=("accepted.GGA",),
        )
        for q in (5, 6, 8, 9)
    ),
    Case(
        "nmea-rtk-fixed-float-flapping",
        "disabled",
        nmea=_nmea_flapping,
        faults=frozenset({Fault.FIX_QUALITY}),
        counted=("accepted.GGA",),
    ),
    Case(
        "nmea-empty-hdt",
        "disabled",
        nmea=_replace_epoch(lambda w, now: epoch(w, now, hdt=raw_hdt(""))),
        # No heading: no epoch pairs, so GNSS goes stale first (0.25 s), before heading (0.3 s).
        faults=HEADING_STALE | GNSS_STALE,
        ref="heading",
        threshold=GNSS_MAX_AGE,
        counted=("rejected.EMPTY_HEADING",),
    ),
    Case(
        "nmea-heading-minus-5",
        "disabled",
        nmea=_replace_epoch(lambda w, now: epoch(w, now, hdt=raw_hdt("-5.0"))),
        # No heading: no epoch pairs, so GNSS goes stale first (0.25 s), before heading (0.3 s).
        faults=HEADING_STALE | GNSS_STALE,
        ref="heading",
        threshold=GNSS_MAX_AGE,
        counted=("rejected.OUT_OF_RANGE",),
    ),
    Case(
        "nmea-heading-abc",
        "disabled",
        nmea=_replace_epoch(lambda w, now: epoch(w, now, hdt=raw_hdt("abc"))),
        # No heading: no epoch pairs, so GNSS goes stale first (0.25 s), before heading (0.3 s).
        faults=HEADING_STALE | GNSS_STALE,
        ref="heading",
        threshold=GNSS_MAX_AGE,
        counted=("rejected.BAD_FIELD",),
    ),
    Case(
        "nmea-heading-360-is-north",
        "law",
        # Driving due north: a receiver printing 360.0 means north, not an error.
        nmea=_replace_epoch(lambda w, now: epoch(w, now, hdt=raw_hdt("360.0"))),
        counted=("accepted.HDT",),
        world={"yaw": math.pi / 2},
    ),
    Case(
        "nmea-rmc-invalid-while-gga-rtk-fixed",
        "law",
        nmea=_noise_epoch(
            lambda w, now: with_checksum(
                "GPRMC,120000.00,V,4545.5820,N,00306.6360,E,0.0,0.0,010125,,,N,V"
            ).encode()
        ),
        counted=("rejected.NO_FIX", "accepted.GGA"),
    ),
    Case(
        "nmea-position-jump-5m",
        "disabled",
        nmea=_nmea_jump,
        # No pose for the tick: position_jump, the root; no projection, so the path-derived
        # checks fail at once too (its symptoms).
        faults=frozenset({Fault.POSITION_JUMP, Fault.OFF_PATH, Fault.TOOL_DEVIATION}),
    ),
    Case(
        "nmea-receiver-silent",
        "disabled",
        nmea=_replace_epoch(lambda w, now: b""),
        faults=GNSS_STALE,
        ref="gnss",
        threshold=GNSS_MAX_AGE,
    ),
    # ---- CAN
    Case(
        "can-wrong-dlc",
        "disabled",
        frames=_frames_replace("steer", lambda w, msg: _short(msg)),
        faults=ENCODER_STALE,
        ref="encoder",
        threshold=_th("encoder_max_age"),
        counted=(RejectReason.WRONG_DLC.value,),
    ),
    Case(
        "can-wrong-dlc-among-good",
        "law",
        frames=_frames_extra(lambda w, now: [_short(w.frames(now)["speed"])]),
        counted=(RejectReason.WRONG_DLC.value,),
    ),
    Case(
        "can-repeated-counter",
        "disabled",
        frames=_frames_replace("steer", _Frozen()),
        faults=ENCODER_STALE,
        ref="encoder",
        threshold=_th("encoder_max_age"),
        counted=(RejectReason.REPEATED_COUNTER.value,),
    ),
    Case(
        "can-stale-counter",
        "disabled",
        frames=_frames_replace("steer", _stale_counter),
        faults=ENCODER_STALE,
        ref="encoder",
        threshold=_th("encoder_max_age"),
        counted=(RejectReason.STALE_COUNTER.value,),
    ),
    Case(
        "can-bad-checksum-encoder",
        "disabled",
        frames=_frames_replace("steer", lambda w, msg: _bad_crc(msg)),
        faults=ENCODER_STALE,
        ref="encoder",
        threshold=_th("encoder_max_age"),
        counted=(RejectReason.BAD_CHECKSUM.value,),
    ),
    Case(
        "can-bad-checksum-ecu-status",
        "disabled",
        frames=_frames_replace("ecu", lambda w, msg: _bad_crc(msg)),
        faults=frozenset({Fault.ECU_STALE}),
        ref="ecu",
        threshold=_th("ecu_max_age"),
        counted=(RejectReason.BAD_CHECKSUM.value,),
    ),
    Case(
        "can-bad-checksum-speed",
        "disabled",
        frames=_frames_replace("speed", lambda w, msg: _bad_crc(msg)),
        faults=frozenset({Fault.SPEED_STALE}),
        ref="speed",
        threshold=_th("speed_max_age"),
        counted=(RejectReason.BAD_CHECKSUM.value,),
    ),
    Case(
        "can-forged-encoder-frames-among-good",
        "law",
        frames=_frames_extra(_forged_angle),
        counted=(
            RejectReason.BAD_CHECKSUM.value,
            RejectReason.EXTENDED_ID.value,
            RejectReason.REMOTE_FRAME.value,
            RejectReason.FD_FRAME.value,
        ),
    ),
    Case(
        "can-error-frame-bus-off",
        "disabled",
        before=_error_once(_error_frame(CAN_ERR_BUSOFF)),
        faults=frozenset({Fault.CAN_BUS_OFF}),
        counted=(RejectReason.ERROR_FRAME.value,),
        recover=_restart_bus,
    ),
    Case(
        "can-error-frame-error-passive",
        "disabled",
        before=_error_once(
            _error_frame(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 0, 0]))
        ),
        faults=frozenset({Fault.CAN_ERROR_PASSIVE}),
        counted=(RejectReason.ERROR_FRAME.value,),
        recover=_crtl_active,
    ),
    Case(
        "can-error-frame-warning",
        "law",
        before=_error_once(
            _error_frame(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_RX_WARNING, 0, 0, 0, 0, 0, 0]))
        ),
        counted=(RejectReason.ERROR_FRAME.value,),
    ),
    Case(
        "can-error-frames-unspecified",
        "law",
        frames=_frames_extra(lambda w, now: [_error_frame(0, b"")] * 5),
        counted=(RejectReason.ERROR_FRAME.value,),
    ),
    Case(
        "can-unknown-ids-10k-per-s",
        "law",
        frames=_frames_extra(_unknown_flood),
        counted=(RejectReason.UNKNOWN_ID.value,),
    ),
    Case(
        "can-send-failure",
        "disabled",
        before=_send_failure_once,
        faults=frozenset({Fault.CAN_SEND_FAILED}),
    ),
    Case(
        "can-encoder-silent",
        "disabled",
        frames=_frames_replace("steer", lambda w, msg: None),
        faults=ENCODER_STALE,
        ref="encoder",
        threshold=_th("encoder_max_age"),
    ),
    Case(
        "can-encoder-reports-invalid",
        "disabled",
        frames=_frames_replace("steer", _steer_with(valid=False)),
        faults=frozenset({Fault.ENCODER_INVALID}),
        counted=(RejectReason.INVALID_FLAG.value,),
    ),
    Case(
        "can-ecu-override",
        "disabled",
        frames=_frames_replace("ecu", _ecu_with(override=True)),
        faults=frozenset({Fault.ECU_OVERRIDE}),
    ),
    Case(
        "can-ecu-fault",
        "disabled",
        frames=_frames_replace("ecu", _ecu_with(fault=True)),
        faults=frozenset({Fault.ECU_FAULT}),
    ),
    Case(
        "can-autosteer-unavailable",
        "disabled",
        frames=_frames_replace("ecu", _ecu_with(autosteer_available=False)),
        faults=frozenset({Fault.AUTOSTEER_UNAVAILABLE}),
    ),
    Case(
        "can-ecu-silent",
        "disabled",
        frames=_frames_replace("ecu", lambda w, msg: None),
        faults=frozenset({Fault.ECU_STALE}),
        ref="ecu",
        threshold=_th("ecu_max_age"),
    ),
    Case(
        "can-speed-silent",
        "disabled",
        frames=_frames_replace("speed", lambda w, msg: None),
        faults=frozenset({Fault.SPEED_STALE}),
        ref="speed",
        threshold=_th("speed_max_age"),
    ),
)


def _counts(world: World) -> dict[str, int]:
    counters = world.core.counters()
    counts = dict(counters.gnss)
    counts.update(counters.can_rejected)
    return counts


def _run_case(world: World, case: Case) -> list[Tick]:
    ticks = []
    for k in range(round(WINDOW / PERIOD)):
        now = FAULT_AT + k * PERIOD
        if case.before is not None:
            case.before(world, now)
        ticks.append(world.step(now, case.nmea, case.frames))
    return ticks


def bound_of(case: Case, world: World, ref_time: float) -> float:
    return ref_time + case.threshold(world.config.supervisor) + 2 * PERIOD


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_case(tmp_path: FilePath, case: Case) -> None:
    world = World(tmp_path, **case.world)
    world.engage()
    before = _counts(world)
    ref_time = FAULT_AT if case.ref == "inject" else world.last_good[case.ref]
    ticks = _run_case(world, case)  # (a): nothing raised
    after = _counts(world)
    for key in case.counted:  # (c) for rejected input: counted under its reason
        assert after.get(key, 0) > before.get(key, 0), key
    limit = world.config.vehicle.max_steering_angle

    if case.expect == "law":
        # (b) the law goes on, unchanged by the bad input
        for _, out in ticks:
            assert out.enabled, out.reasons
            assert out.mode is Mode.ENGAGED
            assert math.isfinite(out.angle)
            assert abs(out.angle) <= limit + 1e-9
            assert out.measured_angle == pytest.approx(STEERING, abs=ANGLE_LSB)
        assert world.core.counters().gnss["position_jumps"] == 0
        return

    # (b) disabled from the first disabled tick on, at the measured angle, never re-enabled
    first = next((i for i, (_, out) in enumerate(ticks) if not out.enabled), None)
    assert first is not None, "the bad input never disabled the set-point"
    first_at, out = ticks[first]
    # (d) no later than threshold + two control periods after the cause, not before the cause
    bound = bound_of(case, world, ref_time)
    assert ref_time + case.threshold(world.config.supervisor) - 1e-9 <= first_at <= bound + 1e-9
    assert all(out.enabled for _, out in ticks[:first])
    assert not any(o.enabled for _, o in ticks[first:])
    # (c) the fault named
    assert out.mode is Mode.FAULT
    assert out.faults & case.faults, sorted(out.faults)
    assert (
        not out.faults
        - case.faults
        - {Fault.HEADING_STALE, Fault.OFF_PATH, Fault.TOOL_DEVIATION, Fault.FIX_UNSETTLED}
    ), sorted(out.faults)
    for _, o in ticks[first:]:
        measured = o.measured_angle
        # the measured angle; once the encoder is stale, the last one it reported
        assert o.angle == pytest.approx(
            measured if measured is not None else STEERING, abs=ANGLE_LSB
        )
        command = world.decoded(o)
        assert not command.enable
        assert command.angle == pytest.approx(o.angle, abs=ANGLE_LSB)
    if case.ref not in ("encoder",) and case.id != "can-encoder-reports-invalid":
        assert out.angle == pytest.approx(STEERING, abs=ANGLE_LSB)

    # (e) healthy inputs again: READY after the hold, never ENGAGED by itself
    end = FAULT_AT + WINDOW
    if case.recover is not None:
        case.recover(world, end)
    th = world.config.supervisor
    recovery = world.run(end, end + th.fault_hold + th.fix_debounce + 1.0)
    assert not any(o.enabled for _, o in recovery)
    assert all(o.mode is not Mode.ENGAGED for _, o in recovery)
    assert world.core.mode is Mode.READY, world.core.snapshot


# --------------------------------------------------------------------------------------------
# Cases that need more than the table


def test_flapping_fix_never_becomes_ready_while_it_flaps(tmp_path: FilePath) -> None:
    world = World(tmp_path)
    world.engage()
    ticks = world.run(FAULT_AT, FAULT_AT + 4.0, nmea=_nmea_flapping)
    assert not any(out.enabled for _, out in ticks[EPOCH_TICKS:])
    assert all(out.mode in (Mode.FAULT, Mode.STANDBY) for _, out in ticks[1:])
    assert world.core.request_engage(FAULT_AT + 4.0).accepted is False


def test_heading_and_position_from_different_epochs_never_pair(tmp_path: FilePath) -> None:
    world = World(tmp_path)
    world.engage()
    paired = world.core.counters().gnss["epochs"]
    ticks = world.run(FAULT_AT, FAULT_AT + WINDOW, nmea=_nmea_hdt_late)
    assert world.core.counters().gnss["epochs"] == paired  # no GGA/HDT pair across epochs
    assert world.core.estimator.headings_unpaired > 0
    assert not ticks[-1][1].enabled


def test_unpaired_epochs_disable_within_the_gnss_bound(tmp_path: FilePath) -> None:
    world = World(tmp_path)
    world.engage()
    last_paired = world.last_good["gnss"]
    ticks = world.run(FAULT_AT, FAULT_AT + WINDOW, nmea=_nmea_hdt_late)
    first = next(t for t, out in ticks if not out.enabled)
    assert first <= last_paired + world.config.supervisor.gnss_max_age + 2 * PERIOD
    out = next(o for _, o in ticks if not o.enabled)
    assert out.faults & {Fault.GNSS_STALE, Fault.HEADING_STALE}


def test_disabled_angle_after_encoder_loss_is_the_last_measured_angle(tmp_path: FilePath) -> None:
    world = World(tmp_path)
    world.engage()
    case = next(c for c in CASES if c.id == "can-encoder-silent")
    ticks = _run_case(world, case)
    disabled = [out for _, out in ticks if not out.enabled]
    assert disabled
    assert disabled[0].angle == pytest.approx(STEERING, abs=ANGLE_LSB)


def test_position_jump_is_counted_and_the_next_epoch_restarts_the_estimator(
    tmp_path: FilePath,
) -> None:
    world = World(tmp_path)
    world.engage()
    world.run(FAULT_AT, FAULT_AT + 0.2, nmea=_nmea_jump)
    assert world.core.counters().gnss["position_jumps"] == 1
    output = world.core.snapshot
    assert output is not None
    assert output.lateral is not None  # the next epoch, back at the truth, was used
    assert output.lateral == pytest.approx(0.4, abs=0.05)


def test_flood_of_unknown_ids_costs_little_per_frame(tmp_path: FilePath) -> None:
    """10,000 unknown-ID frames through the receiver take well under a second of CPU."""
    world = World(tmp_path)
    frames = [
        can.Message(arbitration_id=0x400 + i % 200, data=bytes(8), is_extended_id=False)
        for i in range(10_000)
    ]
    began = time.process_time()
    for i, msg in enumerate(frames):
        world.feed_frame(msg, i * 1e-4)
    spent = time.process_time() - began
    assert world.core.counters().can_rejected[RejectReason.UNKNOWN_ID] == 10_000
    assert spent < 0.25, f"{spent:.3f} s of CPU for 10,000 frames"


# --------------------------------------------------------------------------------------------
# Geometry and path at run time


def _handler(world: World, tmp_path: FilePath) -> ControlHandler:
    return ControlHandler(world.core, {}, state_file=None)


# The daemon's effect runner, carried out inline here (the core tests have no event loop).
_RUNNER = EffectRunner(
    load_path=lambda file: load_path(file, smoothing_length=0.0), state_store=None
)


def _request(handler: ControlHandler, now: float, **fields: object) -> dict[str, Any]:
    import json

    raw = handler.handle_line(json.dumps(fields).encode() + b"\n", now)
    while isinstance(raw, Pending):
        raw = handler.complete(raw, _RUNNER.execute(raw.effect), now)
    reply = json.loads(raw)
    assert isinstance(reply, dict)
    return reply


def test_h5_violating_geometry_change_is_rejected_and_changes_nothing(tmp_path: FilePath) -> None:
    world = World(tmp_path, path=curved_path(4.0))
    world.engage()
    handler = _handler(world, tmp_path)
    settings = world.core.settings
    reply = _request(handler, FAULT_AT, cmd="geometry", ts=-4.0, ty=-0.5)
    assert reply["ok"] is False
    assert reply["error"]["code"] == "h5_violated"
    assert world.core.settings is settings
    ticks = world.run(FAULT_AT, FAULT_AT + 0.5)
    assert all(out.enabled for _, out in ticks)
    assert world.core.mode is Mode.ENGAGED


def test_h5_violated_behind_the_handlers_back_disables_at_the_next_tick(tmp_path: FilePath) -> None:
    """The supervisor is the backstop: settings installed without the H5 check never command."""
    world = World(tmp_path, path=curved_path(4.0))
    world.engage()
    bad = replace(world.core.settings, implement=ImplementGeometry(ts=-4.0, ty=-0.5, name="big"))
    world.core.apply_settings(bad)
    _, out = world.step(FAULT_AT)
    assert not out.enabled
    assert Fault.H5_VIOLATED in out.faults
    assert out.angle == pytest.approx(STEERING, abs=ANGLE_LSB)


BAD_PATHS = {
    "cusp": "x,y\n0,0\n10,0\n20,0\n10,0.1\n",
    "single-point": "x,y\n0,0\n",
    "nan": "x,y\n0,0\n10,nan\n20,0\n",
    "does-not-parse": "x,y\n0,0\n10;0\n20,0\n",
    "not-a-path-file": "\x00\x01\x02garbage",
}


@pytest.mark.parametrize("name", sorted(BAD_PATHS))
def test_bad_path_file_at_run_time_is_rejected_and_changes_nothing(
    tmp_path: FilePath, name: str
) -> None:
    world = World(tmp_path)
    world.run(0.0, 1.0)
    assert world.core.mode is Mode.READY
    handler = _handler(world, tmp_path)
    controller = world.core.controller
    file = tmp_path / f"{name}.csv"
    file.write_text(f"# datum: {DATUM.latitude_deg}, {DATUM.longitude_deg}, 0\n" + BAD_PATHS[name])
    reply = _request(handler, 1.0, cmd="path", file=str(file))
    assert reply["ok"] is False
    assert reply["error"]["code"] == "path_invalid"
    assert world.core.controller is controller
    world.run(1.0, 1.5)
    assert world.core.mode is Mode.READY


def test_path_with_duplicate_points_loads_with_the_duplicates_dropped(tmp_path: FilePath) -> None:
    world = World(tmp_path)
    world.run(0.0, 1.0)
    handler = _handler(world, tmp_path)
    file = tmp_path / "dups.csv"
    rows = "\n".join(f"{x},0.4\n{x},0.4" for x in range(0, 201, 20))
    file.write_text(f"# datum: {DATUM.latitude_deg}, {DATUM.longitude_deg}, 0\nx,y\n{rows}\n")
    reply = _request(handler, 1.0, cmd="path", file=str(file))
    assert reply["ok"] is True, reply
    assert reply["path"]["length"] == pytest.approx(200.0)


def test_path_change_while_engaged_is_refused_and_steering_goes_on(tmp_path: FilePath) -> None:
    world = World(tmp_path)
    world.engage()
    handler = _handler(world, tmp_path)
    file = tmp_path / "other.csv"
    file.write_text(f"# datum: {DATUM.latitude_deg}, {DATUM.longitude_deg}, 0\nx,y\n0,0\n50,0\n")
    reply = _request(handler, FAULT_AT, cmd="path", file=str(file))
    assert reply["error"]["code"] == "not_while_engaged"
    assert all(out.enabled for _, out in world.run(FAULT_AT, FAULT_AT + 0.3))


@pytest.mark.parametrize("name", sorted(BAD_PATHS))
def test_bad_path_file_at_start_up_stops_the_daemon_naming_the_file(
    tmp_path: FilePath, name: str
) -> None:
    file = tmp_path / f"{name}.csv"
    file.write_text(f"# datum: {DATUM.latitude_deg}, {DATUM.longitude_deg}, 0\n" + BAD_PATHS[name])
    config = make_config(tmp_path, "")
    config = replace(config, path=replace(config.path, file=file))
    with pytest.raises(PathError) as info:
        Daemon(config)
    assert file.name in str(info.value)


# --------------------------------------------------------------------------------------------
# Configuration: every section's missing, wrong-typed and out-of-range keys

# (section, key, wrong-typed value, out-of-range value); the missing key takes its default.
CONFIG_KEYS = [
    ("gnss", "baudrate", '"fast"', "300"),
    ("gnss", "rate", '"10"', "500.0"),
    ("can", "bitrate", "true", "5"),
    ("can", "status_rate", "[1]", "0.0"),
    ("vehicle", "max_steering_rate_deg_s", '"60"', "0.5"),
    ("vehicle", "max_steering_deg", "{a = 1}", "90.0"),
    ("control", "min_speed", '"0.05"', "10.0"),
    ("control", "k_y", "false", "0.0"),
    ("implement", "ts", '"-2.5"', "-25.0"),
    ("path", "capture_distance", '"5"', "0.0"),
    ("supervisor", "gnss_late", '"0.15"', "-0.1"),
    ("supervisor", "max_tool_error", "[0.5]", "100.0"),
    ("logging", "summary_interval", '"1"', "0.0"),
    ("telemetry", "backups", "1.5", "1000"),
]


def _config_with(tmp_path: FilePath, section: str, line: str) -> FilePath:
    file = tmp_path / "case.toml"
    text = DAEMON_CONFIG.format(dbc=DBC, rate=RATE, law="backstepping", extra="")
    marker = f"[{section}]\n"
    text = (
        text.replace(marker, f"{marker}{line}\n") if marker in text else f"{text}\n{marker}{line}\n"
    )
    file.write_text(text)
    return file


@pytest.mark.parametrize(("section", "key", "wrong", "out_of_range"), CONFIG_KEYS)
def test_config_key_missing_wrong_typed_out_of_range(
    tmp_path: FilePath, section: str, key: str, wrong: str, out_of_range: str
) -> None:
    # missing: the documented default, and the daemon builds on it
    default = load_config(_config_with(tmp_path, section, ""))
    Daemon(default)
    for value, reason in ((wrong, "type"), (out_of_range, "range")):
        with pytest.raises(ConfigError) as info:
            load_config(_config_with(tmp_path, section, f"{key} = {value}"))
        assert info.value.key == f"{section}.{key}", (reason, info.value)


def test_config_errors_never_escape_as_other_exceptions(tmp_path: FilePath) -> None:
    """Truncated and binary configuration files are ConfigErrors, never tracebacks."""
    text = DAEMON_CONFIG.format(dbc=DBC, rate=RATE, law="backstepping", extra="").encode()
    for cut in range(0, len(text), 7):
        file = tmp_path / "cut.toml"
        file.write_bytes(text[:cut] + b"\xff\x00[")
        with pytest.raises(ImplementdError):
            load_config(file)
