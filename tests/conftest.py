"""Shared fixtures: the DBC protocol, the vehicle side, paths, a daemon configuration.

A test harness is then: the vehicle side makes the bytes and frames of time t, the core takes
them with their receive time, the core's frames go back to the vehicle side::

    out = vehicle_side.step(t, pose, steering_angle=delta, speed=v)
    core.on_gnss_bytes(out.nmea, t)
    for msg in out.messages:
        core.on_can_frame(msg, t)
    snapshot = core.tick(t)
    for msg in snapshot.frames:
        vehicle_side.on_frame(msg, t)   # STEER_CMD validated as the ECU would; see .setpoint

The vehicle side is the one the live simulator and the benchmarks use
(:mod:`implementd.sim.peer`); nothing here stands in for the daemon.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path as FilePath
from typing import Any

import numpy as np
import pytest
import structlog

from implementd.core.estimation import LeverArm
from implementd.core.geodesy import Datum
from implementd.core.path import Path
from implementd.formats.config import DaemonConfig, load_config
from implementd.io.dbc_file import load_protocol
from implementd.io.files import load_path
from implementd.protocol.can import CanProtocol
from implementd.sim.demo import write_daemon_config
from implementd.sim.peer import DEFAULT_DATUM, PeerSettings, VehicleSide
from implementd.sim.scenario import Run, Scenario, load_scenario

REPO = FilePath(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"
DBC = REPO / "dbc" / "implementd.dbc"
DATUM: Datum = DEFAULT_DATUM
ANTENNA = LeverArm(0.6, 0.0, 1.5)  # as in DAEMON_CONFIG

# The daemon configuration the core's tests share: the paper's vehicle (wheelbase 1.2 m,
# antenna 0.6 m ahead of O and 1.5 m up), backstepping, no control socket, no path smoothing,
# a short fix debounce. ``{rate}``, ``{law}`` and ``{extra}`` (more TOML) are filled in.
DAEMON_CONFIG = """\
[gnss]
port = "/dev/null"
[can]
interface = "virtual"
channel = "unused"
dbc = "{dbc}"
[vehicle]
wheelbase = 1.2
antenna = [0.6, 0.0, 1.5]
[control]
rate = {rate}
law = "{law}"
socket = ""
[path]
smoothing_length = 0.0
[supervisor]
fix_debounce = 0.2
{extra}
"""


@pytest.fixture(autouse=True)
def _structlog_config_restored() -> Iterable[None]:
    """A test that runs an entry point in-process (``main([...])``) configures structlog for the
    whole process, as the entry point must; put the configuration back so that a later test's
    ``structlog.testing.capture_logs`` sees every level again (order-independent suite)."""
    saved = structlog.get_config()
    yield
    if structlog.get_config() != saved:
        structlog.configure(**saved)


@pytest.fixture(scope="session")
def protocol() -> CanProtocol:
    """The shipped DBC, checked (immutable: shared by the whole session)."""
    return load_protocol(DBC)


@pytest.fixture
def make_daemon_config(tmp_path: FilePath) -> Callable[..., DaemonConfig]:
    """``make_daemon_config(rate=50.0, law="backstepping", extra="")``: DAEMON_CONFIG written to
    ``tmp_path`` and loaded through the daemon's own loader (``extra`` is appended TOML)."""

    def make(rate: float = 50.0, law: str = "backstepping", extra: str = "") -> DaemonConfig:
        file = tmp_path / "implementd.toml"
        file.write_text(
            DAEMON_CONFIG.format(dbc=DBC, rate=rate, law=law, extra=extra), encoding="utf-8"
        )
        return load_config(file)

    return make


@pytest.fixture
def daemon_config(make_daemon_config: Callable[..., DaemonConfig]) -> DaemonConfig:
    """DAEMON_CONFIG as it stands: 50 Hz, backstepping."""
    return make_daemon_config()


def write_scenario_config(
    file: FilePath, path_file: FilePath, scenario: Scenario, run: Run, protocol: str = "dbc"
) -> None:
    """The demo's daemon configuration for ``scenario``'s ``run`` at the scenario's control
    rate (:func:`implementd.sim.demo.write_daemon_config`), for a test that feeds the core
    in-process: it opens no serial port or CAN bus, so their names are placeholders."""
    write_daemon_config(
        file,
        serial_link=file.parent / "tty",
        can_interface="virtual",
        can_channel="unused",
        path_file=path_file,
        scenario=scenario,
        run=run,
        control_rate=scenario.control_rate,
        protocol=protocol,
    )


@pytest.fixture
def make_vehicle_side(protocol: CanProtocol) -> Callable[..., VehicleSide]:
    """``make_vehicle_side(**PeerSettings fields, utc0=43200.0)``: a fresh vehicle side.

    Defaults match DAEMON_CONFIG and a 50 Hz harness: DATUM, the config's antenna, GNSS at
    10 Hz, every sensor frame at 50 Hz (one per tick), noon UTC at t = 0.
    """

    def make(*, utc0: float = 43200.0, **settings: Any) -> VehicleSide:
        values: dict[str, Any] = {
            "datum": DATUM,
            "antenna": ANTENNA,
            "gnss_rate": 10.0,
            "encoder_rate": 50.0,
            "speed_rate": 50.0,
            "ecu_rate": 50.0,
        }
        values.update(settings)
        return VehicleSide(protocol, PeerSettings(**values), utc0=utc0)

    return make


@pytest.fixture
def vehicle_side(make_vehicle_side: Callable[..., VehicleSide]) -> VehicleSide:
    return make_vehicle_side()


def straight(length: float = 200.0, yaw: float = 0.0, name: str = "straight") -> Path:
    """A straight from (0, 0) along ``yaw`` (rad), 0.5 m spacing, at DATUM, unsmoothed."""
    s = np.linspace(0.0, length, int(length / 0.5) + 1)
    return Path.from_enu(
        np.column_stack([s * math.cos(yaw), s * math.sin(yaw)]),
        datum=DATUM,
        smoothing_length=0.0,
        name=name,
    )


@pytest.fixture(scope="session")
def straight_path() -> Path:
    """200 m east-bound from the datum's origin (the core's tests drive along it)."""
    return straight()


@pytest.fixture(scope="session")
def paper_path() -> Path:
    """The paper-like track of tests/data/paths/paper_track.csv (L1, C1 left R 10 m, L2,
    C2 right R 15 m, L3; WGS84), loaded with the daemon's defaults."""
    return load_path(DATA / "paths" / "paper_track.csv")


@pytest.fixture(scope="session")
def compact_scenario() -> Scenario:
    """config/scenarios/compact-field.toml (the live simulator's tests use it)."""
    return load_scenario(REPO / "config" / "scenarios" / "compact-field.toml")


# ----------------------------------------------------------------------------------------------
# Timing against a baseline measured in the same run (issue 10 item 10)
# ----------------------------------------------------------------------------------------------
# A busy machine slows a loop with or without the disturbance a test applies; so a test that
# asserts a rate compares the disturbed window with undisturbed windows of the same run (same
# process, same load, minutes apart at most), never with the nominal rate. Bounds stay tight
# enough that a loop which stops, or falls behind for good, still fails them.


@dataclass(frozen=True, slots=True)
class Pace:
    """How a periodic loop kept time over ``[start, end]``, from the times of its ticks.

    ``waited``: the seconds of the window lost to whole-process stalls, stretches without a
    tick that the loop's thread spent runnable but waiting for a CPU
    (:meth:`RunQueueClock.lost`); the rate is over the rest.
    """

    start: float
    end: float
    ticks: int
    max_gap: float  # the longest stretch without a tick (window edges included), s
    waited: float = 0.0

    @property
    def rate(self) -> float:
        return self.ticks / max(self.end - self.start - self.waited, 1e-9)

    @classmethod
    def of(cls, times: Iterable[float], start: float, end: float, *, waited: float = 0.0) -> Pace:
        if not end > start:
            raise ValueError(f"empty window [{start}, {end}]")
        if not 0.0 <= waited < 0.5 * (end - start):
            # most of the window without a CPU: nothing in it says how the loop keeps time
            raise AssertionError(
                f"the machine kept the loop off the CPU for {waited:.2f} s of {end - start:.2f} s"
            )
        inside = sorted(t for t in times if start <= t <= end)
        edges = [start, *inside, end]
        gap = max(b - a for a, b in itertools.pairwise(edges))
        return cls(start, end, len(inside), gap, waited)

    def __str__(self) -> str:
        wait = f", {self.waited:.2f} s of it stalled by the machine" if self.waited > 0.0 else ""
        return (
            f"{self.ticks} ticks in {self.end - self.start:.2f} s{wait} ({self.rate:.1f} /s, "
            f"longest gap {self.max_gap * 1e3:.0f} ms)"
        )


def run_queue_wait() -> float:
    """Seconds the calling thread has spent runnable but waiting for a CPU since it started:
    the kernel's schedstat run delay (/proc/thread-self/schedstat); 0.0 where there is none.

    This is the machine's share of a loop's lateness: a whole-process stall (the hogs of
    scripts/test-under-load, a throttled cgroup) shows here, while a loop starved by the code
    under test does not (it runs, or sleeps on the GIL or in a system call: not runnable).
    """
    try:
        with open("/proc/thread-self/schedstat", encoding="ascii") as handle:
            return int(handle.read().split()[1]) * 1e-9
    except (OSError, IndexError, ValueError):
        return 0.0


class RunQueueClock:
    """Samples (wall time, :func:`run_queue_wait`) on one thread, e.g. at every tick of a loop,
    and says how much of a stretch of wall time that thread spent waiting for a CPU."""

    def __init__(self) -> None:
        self.walls: list[float] = []
        self.waits: list[float] = []

    def sample(self, wall: float) -> None:
        """Call on the thread being watched."""
        self.walls.append(wall)
        self.waits.append(run_queue_wait())

    def waited(self, start: float, end: float) -> float:
        """Run-queue wait over [start, end] (interpolated between samples), s."""
        if len(self.walls) < 2 or not end > start:
            return 0.0
        at = np.interp([start, end], self.walls, self.waits)
        return float(max(0.0, at[1] - at[0]))

    def lost(self, times: Sequence[float], start: float, end: float, period: float) -> float:
        """The time a periodic loop ticking at ``times`` lost to whole-process stalls in
        [start, end]: the gaps between ticks of 3 periods or more during most of which its
        thread was runnable but got no CPU, less one period each. Shorter delays are left as
        they are: the loop catches up with them, and the undisturbed windows see them alike."""
        inside = sorted(t for t in times if start <= t <= end)
        return sum(
            (b - a) - period
            for a, b in itertools.pairwise([start, *inside, end])
            if b - a >= 3.0 * period and self.waited(a, b) >= 0.5 * (b - a)
        )


# A disturbance that costs the loop little leaves its rate within noise of the undisturbed
# windows' (load changes from second to second on a shared machine); one that starves the loop
# takes most of it, one that stops it all of it.
KEPT_PACE = 0.75


def assert_kept_pace(disturbed: Pace, *baselines: Pace, fraction: float = KEPT_PACE) -> None:
    """``disturbed`` ticked at ``fraction`` or more of the slowest undisturbed window's rate."""
    reference = min(b.rate for b in baselines)
    message = (
        f"disturbed: {disturbed}; undisturbed: {'; '.join(str(b) for b in baselines)}; "
        f"needed {fraction:.0%} of {reference:.1f} /s"
    )
    print(f"pace: {message}")
    assert disturbed.rate >= fraction * reference, message


def ticks_after(times: Sequence[float], threshold: float, event: float) -> int:
    """How many ticks (times, sorted) came after ``threshold`` and before ``event`` (the tick
    that reacted): a bound in ticks holds however long a loaded machine makes each tick."""
    return sum(1 for t in times if threshold < t < event)


def cpu_share(seconds: float = 0.3) -> float:
    """The fraction of one core this thread gets now (0, 1]: a CPU-bound spin's CPU time over
    its wall time. On an idle machine about 1; with two CPU-bound processes on two cores and
    the test's own threads, well below. Call it before the loop under test starts (it spins)."""
    wall0, cpu0 = time.perf_counter(), time.thread_time()
    while time.perf_counter() - wall0 < seconds:
        pass
    share = (time.thread_time() - cpu0) / (time.perf_counter() - wall0)
    return min(1.0, max(share, 1e-3))


# The daemon's input thresholds, as [supervisor] keys (encoder 50 ms, GNSS 250 ms by default).
INPUT_THRESHOLDS = (
    "gnss_late",
    "heading_max_age",
    "encoder_max_age",
    "speed_max_age",
    "ecu_max_age",
)
STALL = 1.0  # s: the tolerance of the inputs a live test does not break


def tolerant(*under_test: str) -> str:
    """[supervisor] lines for a live test (daemon and simulator on one loop): every input
    threshold ``STALL`` except ``under_test``, which keep theirs. A loaded machine stalls the
    shared loop for hundreds of milliseconds, which trips a 50 ms threshold before the thing
    the test breaks; the threshold the test is about stays as the robot has it."""
    return "\n".join(f"{key} = {STALL}" for key in INPUT_THRESHOLDS if key not in under_test)
