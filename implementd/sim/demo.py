"""The live demo: the daemon and the live vehicle simulator in one process, over real I/O.

The daemon opens the simulator's pseudo-terminal as its GNSS serial port and both share a
python-can bus (``virtual``: in-process, the default here; ``socketcan`` on a vcan or real
interface, where they can also run as separate processes). The scenario's path is written as a
path CSV with its datum, and the daemon loads it through its ordinary configuration, exactly
as on the robot. The demo waits for READY, engages, drives to the end of the path and reports
the true implement error beside the offline simulator's for the same scenario.
"""

from __future__ import annotations

import asyncio
import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path as FilePath

import structlog

from implementd.core.connection import Snapshot
from implementd.core.geodesy import Datum
from implementd.core.path import Path
from implementd.core.supervisor import Mode
from implementd.formats.config import DaemonConfig, default_dbc, load_config
from implementd.io.daemon import Daemon
from implementd.sim.live import LiveReport, LiveSettings, LiveVehicle
from implementd.sim.offline import ErrorStats, RunResult, error_stats, simulate, tool_errors
from implementd.sim.peer import DEFAULT_DATUM as DEFAULT_DATUM  # the daemon's must be the same
from implementd.sim.scenario import DaemonLimits, Run, Scenario

# The demo daemon's [supervisor] deviations and debounce; its offline twin is judged with them.
DEMO_SUPERVISOR = DaemonLimits(fix_debounce=0.5, capture_distance=2.0, max_tool_error=1.0)


def write_path_csv(path: Path, file: FilePath, datum: Datum) -> None:
    """The path's resampled points as a local-ENU path CSV (``x,y`` with a datum line, and a
    ``segment`` column when the path names its segments, as a scenario's does)."""
    lines = [
        f"# datum: {datum.latitude_deg:.9f}, {datum.longitude_deg:.9f}, {datum.height_m:.3f}",
        f"# {path.name or 'path'}: written by implementd for the live simulator",
    ]
    if path.named_segments:
        lines.append("x,y,segment")
        lines += [
            f"{x:.7f},{y:.7f},{path.segment_name_at(float(s)) or ''}"
            for x, y, s in zip(path.x, path.y, path.s, strict=True)
        ]
    else:
        lines.append("x,y")
        lines += [f"{x:.7f},{y:.7f}" for x, y in zip(path.x, path.y, strict=True)]
    file.write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_daemon_config(
    file: FilePath,
    *,
    serial_link: FilePath,
    can_interface: str,
    can_channel: str,
    path_file: FilePath,
    scenario: Scenario,
    run: Run,
    control_rate: float,
    control_socket: FilePath | None = None,
    extra: str = "",
    protocol: str = "dbc",
) -> None:
    """A daemon configuration matching the scenario's vehicle and the run's law and implement.

    ``protocol`` "isobus" has the daemon steer through ISO 11783-7 guidance (the simulated
    tractor). Its status and commands come every 100 ms, so a stall of this shared process adds
    to a whole period: the status staleness gets 200 ms of headroom over the robot's default
    (0.35 s for 0.15 s; the DBC encoder's gets 100 ms over 50 ms), and the tractor's command
    timeout is 0.4 s (:func:`LiveSession.create`), since a timed-out tractor asks for a reset
    and the daemon then lets go, as it must.
    """
    isobus = protocol == "isobus"
    vehicle = scenario.vehicle
    antenna = scenario.sensors.antenna
    gains = scenario.gains
    # CAN staleness headroom (below) unless ``extra`` (more [supervisor] keys) sets its own
    given = {line.partition("=")[0].strip() for line in extra.splitlines()}
    headroom = "\n".join(
        f"{key} = {value}"
        for key, value in (("encoder_max_age", 0.35 if isobus else 0.15), ("speed_max_age", 0.3))
        if key not in given
    )
    file.write_text(
        f"""# written by implementd's live demo
[gnss]
port = "{serial_link}"
rate = {scenario.sensors.gnss_rate}
receiver_latency = 0.0

[can]
interface = "{can_interface}"
channel = "{can_channel}"
dbc = "{default_dbc()}"
protocol = "{protocol}"

[isobus]
status_timeout = {0.35 if isobus else 0.15}

[vehicle]
wheelbase = {vehicle.wheelbase}
max_steering_deg = {math.degrees(vehicle.max_steering_angle)}
max_steering_rate_deg_s = {math.degrees(vehicle.max_steering_rate)}
antenna = [{antenna.x}, {antenna.y}, {antenna.z}]

[control]
rate = {control_rate}
law = "{run.law.value}"
k_y = {gains.backstepping.k_y}
k_theta = {gains.backstepping.k_theta}
kp = {gains.classical.kp}
kd = {gains.classical.kd}
tool_error = "{scenario.tool_error}"
slip_compensation = {str(_compensated(scenario, run)).lower()}
socket = "{control_socket or ""}"

[implement]
ts = {run.implement.ts}
ty = {run.implement.ty}
name = "{run.implement.name}"

[path]
file = "{path_file}"
spacing = {scenario.path.spacing}
smoothing_length = 0.0
capture_distance = 5.0

[supervisor]
fix_debounce = {DEMO_SUPERVISOR.fix_debounce}
capture_distance = {DEMO_SUPERVISOR.capture_distance}
max_tool_error = {DEMO_SUPERVISOR.max_tool_error}
# The simulator shares this process and its event loop: a stall of the process stops both the
# vehicle's frames and the daemon, so CAN staleness gets headroom over the robot's defaults.
{headroom}
{extra}
""",
        encoding="utf-8",
    )


def offline_twin(scenario: Scenario, speed: float) -> Scenario:
    """The offline run to compare a live one with: its speed, judged by a supervisor with the
    settings the demo's daemon runs with (:data:`DEMO_SUPERVISOR`)."""
    daemon = replace(
        scenario.daemon,
        fix_debounce=DEMO_SUPERVISOR.fix_debounce,
        capture_distance=DEMO_SUPERVISOR.capture_distance,
        max_tool_error=DEMO_SUPERVISOR.max_tool_error,
    )
    return replace(scenario, speed=speed, daemon=daemon)


def _compensated(scenario: Scenario, run: Run) -> bool:
    if run.slip_compensation is not None:
        return run.slip_compensation
    return scenario.slip_compensation


@dataclass(frozen=True, slots=True)
class DemoResult:
    live: LiveReport
    offline: RunResult
    live_stats: ErrorStats
    offline_stats: ErrorStats
    engaged_after: float | None
    daemon_stats: dict[str, float | int]
    faults_seen: tuple[str, ...]


@dataclass(slots=True)
class LiveSession:
    """A daemon and a live vehicle wired together in ``workdir``; used by the demo and tests."""

    scenario: Scenario
    run: Run
    config: DaemonConfig
    daemon: Daemon
    vehicle: LiveVehicle

    @classmethod
    def create(
        cls,
        scenario: Scenario,
        run: Run,
        workdir: FilePath,
        *,
        speed: float | None = None,
        can_interface: str = "virtual",
        can_channel: str | None = None,
        control_rate: float | None = None,
        config_extra: str = "",
        protocol: str = "dbc",
    ) -> LiveSession:
        workdir.mkdir(parents=True, exist_ok=True)
        channel = can_channel or f"implementd-demo-{id(workdir):x}"
        datum = scenario.path.datum or DEFAULT_DATUM
        path_file = workdir / "path.csv"
        write_path_csv(scenario.path, path_file, datum)
        serial_link = workdir / "gnss-tty"
        config_file = workdir / "implementd.toml"
        # AF_UNIX paths are limited to 107 bytes: pytest's tmp_path may be longer.
        socket_dir = (
            workdir if len(str(workdir)) < 80 else FilePath(tempfile.mkdtemp(prefix="impd-"))
        )
        control_socket = socket_dir / "control.sock"
        write_daemon_config(
            config_file,
            serial_link=serial_link,
            can_interface=can_interface,
            can_channel=channel,
            path_file=path_file,
            scenario=scenario,
            run=run,
            control_rate=control_rate or scenario.control_rate,
            control_socket=control_socket,
            extra=config_extra,
            protocol=protocol,
        )
        config = load_config(config_file)
        daemon = Daemon(config)
        vehicle = LiveVehicle(
            scenario,
            run,
            LiveSettings(
                serial_link=serial_link,
                can_interface=can_interface,
                can_channel=channel,
                datum=datum,
                speed=speed,
                protocol=protocol,
                # the tractor's command timeout, with the same headroom as the daemon's
                setpoint_timeout=0.4 if protocol == "isobus" else 0.1,
            ),
        )
        return cls(scenario, run, config, daemon, vehicle)

    async def wait_for_mode(self, mode: Mode, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.daemon.core.mode is mode:
                return True
            await asyncio.sleep(0.02)
        return False


async def run_demo(
    scenario: Scenario,
    run: Run,
    workdir: FilePath,
    *,
    speed: float,
    progress: Callable[[str], None] | None = None,
    timeout: float = 600.0,
    protocol: str = "dbc",
) -> DemoResult:
    """Drive ``run`` through ``scenario`` live and compare with the offline simulation."""
    session = LiveSession.create(scenario, run, workdir, speed=speed, protocol=protocol)
    faults: set[str] = set()
    dropped_out: list[float] = []

    def watch(output: Snapshot) -> None:
        faults.update(f.value for f in output.faults)
        if engaged_after is not None and output.mode is not Mode.ENGAGED and not dropped_out:
            # A fault let go of the wheel: the demo has failed; stop instead of driving on.
            dropped_out.append(time.monotonic())
            session.vehicle.stop()

    session.daemon.on_tick(watch)
    duration = min(timeout, 1.5 * scenario.path.length / speed + 20.0)
    vehicle_task = asyncio.create_task(session.vehicle.run(duration=duration))
    await session.vehicle.wait_ready()
    daemon_task = asyncio.create_task(session.daemon.run())
    started = time.monotonic()
    engaged_after: float | None = None
    try:
        if await session.wait_for_mode(Mode.READY, 15.0):
            reply = session.daemon.engage()
            if reply["accepted"]:
                engaged_after = time.monotonic() - started
                faults.clear()
                if progress is not None:
                    progress(f"engaged {engaged_after:.1f} s after start; driving")
        elif progress is not None:
            progress(f"daemon never became READY: {session.daemon.core.snapshot}")
        live = await vehicle_task
    finally:
        session.daemon.stop()
        await daemon_task
    offline = simulate(offline_twin(scenario, speed), run)
    live_errors = [row.tool_err for row in live.rows if row.tool_err is not None]
    import numpy as np

    return DemoResult(
        live=live,
        offline=offline,
        live_stats=error_stats(np.asarray(live_errors)),
        offline_stats=error_stats(tool_errors(offline)),
        engaged_after=engaged_after,
        daemon_stats=session.daemon.stats.summary(),
        faults_seen=tuple(sorted(faults)),
    )


def structlog_quiet() -> None:
    """Keep the demo's own output readable: daemon logs at warning and above only."""
    import logging

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
