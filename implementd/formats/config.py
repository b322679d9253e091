"""The daemon's configuration: one TOML file, every key checked at start-up.

Units follow conventions.md: SI in the file (m, s, m/s, Hz) except where a key's name says
otherwise (``*_deg``, ``*_deg_s``). Relative paths (DBC, path file, presets) are relative to the
configuration file. An unknown key, a wrong type or an out-of-range value fails the load with a
:class:`~implementd.errors.ConfigError` that names the dotted key.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import ClassVar, TypedDict

from implementd.core.estimation import LeverArm, dead_reckoning_limit
from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import (
    BacksteppingGains,
    ClassicalGains,
    ControlGeometry,
    Gains,
    LawName,
    SteeringLimits,
    ToolErrorSource,
)
from implementd.core.motion_heading import MotionHeadingConfig
from implementd.core.ranges import Range
from implementd.core.sliding import SlidingObserverConfig
from implementd.core.stability import DEFAULT_MIN_DAMPING
from implementd.core.supervisor import SupervisorThresholds
from implementd.errors import ConfigError
from implementd.formats.presets import load_presets, resolve_preset
from implementd.formats.tomlread import Table, load_toml
from implementd.protocol.isobus import GUIDANCE_PERIOD, IsobusSettings, Name

VEHICLE_PROTOCOLS = ("dbc", "isobus")
STANDARD_BAUDRATES = (4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
LAW_NAMES = tuple(law.value for law in LawName)
LOG_LEVELS = ("debug", "info", "warning", "error")  # [logging] level


@dataclass(frozen=True, slots=True)
class GnssConfig:
    port: str = "/dev/ttyUSB0"
    baudrate: int = 115200
    rate: float = 10.0
    receiver_latency: float = 0.02
    pairing_window: float = 0.05
    max_line_length: int = 200
    protocol: str = "auto"  # "auto" | "nmea" | "ubx" (implementd.protocol.gnss)
    baseline_azimuth: float = 0.0  # rad: UBX RELPOSNED base->rover vector in the vehicle frame


HEADING_SOURCES = ("receiver", "motion")


@dataclass(frozen=True, slots=True)
class CanConfig:
    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 500_000
    dbc: Path = Path("dbc/implementd.dbc")
    speed_from_can: bool = True
    missing_frames_timeout: float = 0.2
    status_rate: float = 10.0
    # "dbc": our DBC contract (dbc/implementd.dbc); "isobus": ISO 11783-7 guidance ([isobus])
    protocol: str = "dbc"


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    wheelbase: float = 1.2
    max_steering_angle: float = math.radians(30.0)
    max_steering_rate: float = math.radians(60.0)
    antenna: LeverArm = field(default_factory=lambda: LeverArm(0.6, 0.0, 1.5))


@dataclass(frozen=True, slots=True)
class ControlConfig:
    rate: float = 50.0  # Hz, the control tick
    law: LawName = LawName.BACKSTEPPING
    gains: Gains = field(default_factory=Gains.paper)
    tool_error: ToolErrorSource = ToolErrorSource.FORMULA
    min_speed: float = 0.05
    slip_compensation: bool = False  # extended-model laws once the sliding observer converged
    # Smallest closed-loop damping ratio accepted (core.stability; 0: only stability itself).
    min_damping: float = DEFAULT_MIN_DAMPING

    # The control rate the daemon and the simulator accept (gains: Gains.RANGES).
    RANGES: ClassVar[Mapping[str, Range]] = MappingProxyType(
        {"rate": Range(10.0, 100.0, "Hz"), "min_damping": Range(0.0, 0.9, "")}
    )


@dataclass(frozen=True, slots=True)
class PathConfig:
    file: Path | None = None
    spacing: float = 0.1
    smoothing_length: float = 4.0
    capture_distance: float = 5.0
    max_file_bytes: int = 64 * 1024 * 1024
    max_points: int = 2_000_000
    max_length: float = 100_000.0  # m


@dataclass(frozen=True, slots=True)
class SocketConfig:
    socket: Path = Path("/run/implementd/control.sock")
    idle_timeout: float = 30.0
    max_clients: int = 8


@dataclass(frozen=True, slots=True)
class TelemetryConfig:
    file: Path | None = None
    max_bytes: int = 50_000_000
    backups: int = 5


@dataclass(frozen=True, slots=True)
class DaemonConfig:
    source: Path | None
    gnss: GnssConfig
    can: CanConfig
    vehicle: VehicleConfig
    control: ControlConfig
    implement: ImplementGeometry
    path: PathConfig
    supervisor: SupervisorThresholds
    summary_interval: float = 1.0
    log_level: str | None = None  # [logging] level; None: the command line's (info)
    control_socket: SocketConfig = field(default_factory=SocketConfig)
    presets_dir: Path | None = None
    state_file: Path | None = None
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    # [heading]: "receiver" (dual antenna: HDT/THS/AVR/HRP/RELPOSNED) or "motion" (single
    # antenna, implementd.core.motion_heading); the filter's settings, validated either way.
    heading_source: str = "receiver"
    motion_heading: MotionHeadingConfig | None = None
    sliding: SlidingObserverConfig | None = None  # [sliding]; None: the defaults
    isobus: IsobusSettings = field(default_factory=IsobusSettings)
    # [estimation] max_prediction (s); None: core.estimation.dead_reckoning_limit's default
    max_prediction: float | None = None

    @property
    def sliding_observer(self) -> SlidingObserverConfig:
        """The sliding observer's settings for this vehicle (``[sliding]`` or the defaults)."""
        if self.sliding is not None:
            return self.sliding
        return SlidingObserverConfig(wheelbase=self.vehicle.wheelbase)

    @property
    def limits(self) -> SteeringLimits:
        return SteeringLimits(
            max_angle=self.vehicle.max_steering_angle, min_speed=self.control.min_speed
        )


def default_dbc() -> Path:
    """The installed DBC (``<prefix>/share/implementd``), else the source tree's ``dbc/``."""
    installed = Path(sys.prefix) / "share" / "implementd" / "implementd.dbc"
    if installed.is_file():
        return installed
    return Path(__file__).resolve().parents[2] / "dbc" / "implementd.dbc"


def load_config(file: str | Path) -> DaemonConfig:
    """Read and validate the daemon configuration."""
    root = load_toml(file)
    base = Path(file).resolve().parent
    config = parse_config(root, base)
    root.finish()
    _refuse_outputs_over_inputs(config, Path(file))
    return config


def _refuse_outputs_over_inputs(config: DaemonConfig, file: Path) -> None:
    """The telemetry rotation renames its file away (``file`` -> ``file.1``) before writing a
    new one, and a state write replaces its file (temp file, rename): either naming a file the
    daemon reads, or the other output, would destroy that file at the first start."""
    inputs = {
        "the configuration file": file,
        "path.file": config.path.file,
        "can.dbc": config.can.dbc,
        "state.file": config.state_file,
    }
    for key, output in (
        ("telemetry.file", config.telemetry.file),
        ("state.file", config.state_file),
    ):
        if output is None:
            continue
        for name, other in inputs.items():
            if name != key and other is not None and other.resolve() == output.resolve():
                raise ConfigError(
                    key, f"{output}: is also {name}: the daemon would replace it with its own"
                )


def _resolve(base: Path, text: str) -> Path:
    candidate = Path(text).expanduser()
    return candidate if candidate.is_absolute() else base / candidate


def _resolve_optional(base: Path, text: str) -> Path:
    return Path("") if text == "" else _resolve(base, text)


def _optional_file(table: Table, base: Path, if_empty: str) -> Path | None:
    """``table``'s ``file`` resolved against ``base``, None without the key. A blank name is
    refused, ``if_empty`` saying what to do instead: "" would resolve to the configuration's own
    directory (which the telemetry rotation would rename away)."""
    if "file" not in table:
        return None
    name = table.string("file")
    if not name.strip():
        raise table.fail("file", f"is empty: {if_empty}")
    return _resolve(base, name)


def parse_config(root: Table, base: Path) -> DaemonConfig:
    gt = root.table("gnss")
    gnss = GnssConfig(
        port=gt.string("port", "/dev/ttyUSB0"),
        baudrate=gt.integer("baudrate", 115200, low=1200, high=4_000_000),
        rate=gt.number("rate", 10.0, low=1.0, high=100.0, unit="Hz"),
        receiver_latency=gt.number("receiver_latency", 0.02, low=0.0, high=1.0, unit="s"),
        pairing_window=gt.number("pairing_window", 0.05, low=0.001, high=1.0, unit="s"),
        max_line_length=gt.integer("max_line_length", 200, low=82, high=4096),
        protocol=gt.string("protocol", "auto", choices=("auto", "nmea", "ubx")),
        baseline_azimuth=math.radians(
            gt.number("baseline_azimuth_deg", 0.0, low=-180.0, high=180.0, unit="deg")
        ),
    )
    if gnss.baudrate not in STANDARD_BAUDRATES:
        raise gt.fail(
            "baudrate", f"must be a standard rate ({', '.join(map(str, STANDARD_BAUDRATES))})"
        )
    gt.finish()

    ct = root.table("can")
    protocol = ct.string("protocol", "dbc", choices=VEHICLE_PROTOCOLS)
    can = CanConfig(
        interface=ct.string("interface", "socketcan"),
        channel=ct.string("channel", "can0"),
        bitrate=ct.integer("bitrate", 500_000, low=10_000, high=1_000_000),
        dbc=_resolve(
            base,
            ct.string("dbc", str(default_dbc())),
        ),
        speed_from_can=ct.string("speed_source", "can", choices=("can", "gnss")) == "can",
        missing_frames_timeout=ct.number(
            "missing_frames_timeout",
            # ISOBUS: the bus is quiet for 0.5 s while the addresses are claimed
            0.6 if protocol == "isobus" else 0.2,
            low=0.01,
            high=10.0,
            unit="s",
        ),
        status_rate=ct.number("status_rate", 10.0, low=1.0, high=50.0, unit="Hz"),
        protocol=protocol,
    )
    ct.finish()
    isobus = _parse_isobus(root.table("isobus"))

    vt = root.table("vehicle")
    # the DBC's STEER_ANGLE_REQ range is +-40 deg: a larger limit could not be sent
    vehicle = VehicleConfig(**read_steering(vt, max_angle_deg=40.0), antenna=read_antenna(vt))
    if any(
        abs(value) > 20.0 for value in (vehicle.antenna.x, vehicle.antenna.y, vehicle.antenna.z)
    ):
        raise vt.fail("antenna", "each coordinate must be within 20 m of the rear axle")
    vt.finish()

    control_table = root.table("control")
    control = _parse_control(control_table)
    control_socket = SocketConfig(
        # "" disables the control socket (embedded use, tests)
        socket=_resolve_optional(
            base, control_table.string("socket", "/run/implementd/control.sock")
        ),
        idle_timeout=control_table.number(
            "socket_idle_timeout", 30.0, low=0.1, high=3600.0, unit="s"
        ),
        max_clients=control_table.integer("socket_max_clients", 8, low=1, high=64),
    )
    control_table.finish()
    implement_table = root.table("implement")
    presets_dir = _resolve(base, implement_table.string("presets_dir", "implements"))
    implement = _parse_implement(implement_table, presets_dir)
    _check_law_selectable(control, implement)

    st = root.table("state")
    if "file" in st:
        state_file: Path | None = _resolve_optional(base, st.string("file"))
        if state_file == Path(""):
            state_file = None
    else:
        # Under systemd, StateDirectory= gives the daemon its own persistent directory.
        state_dir = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
        state_file = Path(state_dir) / "state.json" if state_dir else None
    st.finish()

    tt = root.table("telemetry")
    telemetry = TelemetryConfig(
        file=_optional_file(tt, base, "leave the key out to write no telemetry"),
        max_bytes=tt.integer("max_bytes", 50_000_000, low=100_000, high=10_000_000_000),
        backups=tt.integer("backups", 5, low=0, high=100),
    )
    tt.finish()

    pt = root.table("path")
    path = PathConfig(
        file=_optional_file(pt, base, "leave the key out to start without a path"),
        spacing=pt.number("spacing", 0.1, low=0.01, high=1.0, unit="m"),
        smoothing_length=pt.number("smoothing_length", 4.0, low=0.0, high=50.0, unit="m"),
        capture_distance=pt.number("capture_distance", 5.0, low=0.1, high=100.0, unit="m"),
        max_file_bytes=pt.integer("max_file_bytes", 64 * 1024 * 1024, low=1024, high=2**40),
        max_points=pt.integer("max_points", 2_000_000, low=2, high=10**9),
        max_length=pt.number("max_length", 100_000.0, low=1.0, high=1e7, unit="m"),
    )
    pt.finish()

    heading_source, motion_heading = _parse_heading(root.table("heading"), vehicle)
    supervisor = _parse_supervisor(
        root.table("supervisor"),
        gnss.rate,
        # ISOBUS reports the steering angle (Guidance Machine Status) every 100 ms, not at the
        # encoder's rate: its staleness is the status timeout unless configured
        status_timeout=isobus.status_timeout if can.protocol == "isobus" else None,
    )
    sliding = parse_sliding(root.table("sliding"), vehicle.wheelbase) if "sliding" in root else None
    et = root.table("estimation")
    max_prediction = read_max_prediction(et)
    dead_reckoning_limit(max_prediction, supervisor.gnss_max_age)  # refuses one below GNSS's
    et.finish()
    lt = root.table("logging")
    summary = lt.number("summary_interval", 1.0, low=0.1, high=3600.0, unit="s")
    log_level = lt.string("level", choices=LOG_LEVELS) if "level" in lt else None
    lt.finish()
    return DaemonConfig(
        max_prediction=max_prediction,
        sliding=sliding,
        source=root.origin,
        gnss=gnss,
        can=can,
        vehicle=vehicle,
        control=control,
        implement=implement,
        path=path,
        supervisor=supervisor,
        summary_interval=summary,
        log_level=log_level,
        control_socket=control_socket,
        presets_dir=presets_dir if presets_dir.is_dir() else None,
        state_file=state_file,
        telemetry=telemetry,
        heading_source=heading_source,
        motion_heading=motion_heading,
        isobus=isobus,
    )


def _law(table: Table) -> LawName:
    name = table.string("law", "backstepping", choices=(*LAW_NAMES, "optimal"))
    if name == "optimal":
        raise table.fail(
            "law",
            "'optimal' is the offline limit (implementd sim --law optimal: the whole path known, "
            "noise-free), not a law the daemon can run",
        )
    return LawName(name)


class SteeringKeys(TypedDict):
    """What :func:`read_steering` reads, named as the vehicle models' fields."""

    wheelbase: float  # m
    max_steering_angle: float  # rad
    max_steering_rate: float  # rad/s


def read_steering(vt: Table, *, max_angle_deg: float) -> SteeringKeys:
    """``[vehicle]`` keys the daemon's configuration and scenarios share: wheelbase (m),
    max_steering_deg (at most ``max_angle_deg``) and max_steering_rate_deg_s, as the keyword
    arguments of :class:`VehicleConfig` and ``sim.vehicle.VehicleModel`` (angles in rad)."""
    return SteeringKeys(
        wheelbase=vt.number("wheelbase", 1.2, within=ControlGeometry.RANGES["wheelbase"]),
        max_steering_angle=math.radians(
            vt.number("max_steering_deg", 30.0, low=1.0, high=max_angle_deg, unit="deg")
        ),
        max_steering_rate=math.radians(
            vt.number("max_steering_rate_deg_s", 60.0, low=1.0, high=1000.0, unit="deg/s")
        ),
    )


def read_antenna(vt: Table) -> LeverArm:
    """``[vehicle] antenna``, [x, y, z] in m from O; both the daemon and scenarios default to
    0.6 m ahead and 1.5 m up."""
    return LeverArm(
        *(vt.numbers("antenna", length=3, unit="m") if "antenna" in vt else (0.6, 0.0, 1.5))
    )


def _check_law_selectable(control: ControlConfig, implement: ImplementGeometry) -> None:
    """The configured law's closed loop with Ts kept (core.selection.check_law): a refusal
    names ``control.k_y``, ``control.kd`` or ``control.law`` and the limit."""
    from implementd.core.selection import check_law

    check_law(control.law, control.gains, implement, control.rate, min_damping=control.min_damping)


def _parse_isobus(table: Table) -> IsobusSettings:
    """``[isobus]``: NAME fields (ISO 11783-5), preferred address, steering controller."""
    defaults = IsobusSettings()
    ints = {
        "identity_number": (0, (1 << 21) - 1),
        "manufacturer_code": (0, 2047),
        "ecu_instance": (0, 7),
        "function_instance": (0, 31),
        "function": (0, 255),
        "device_class": (0, 127),
        "device_class_instance": (0, 15),
        "industry_group": (0, 7),
    }
    fields = {
        key: table.integer(key, getattr(defaults.name, key), low=low, high=high)
        for key, (low, high) in ints.items()
    }
    name = Name(
        **fields,
        self_configurable=table.boolean("self_configurable", defaults.name.self_configurable),
    )
    settings = IsobusSettings(
        name=name,
        preferred_address=table.integer(
            "preferred_address", defaults.preferred_address, low=0, high=253
        ),
        steering_function=table.integer(
            "steering_function", defaults.steering_function, low=0, high=255
        ),
        status_timeout=table.number(
            "status_timeout",
            defaults.status_timeout,
            low=GUIDANCE_PERIOD,
            low_open=True,
            high=2.0,
            unit="s",
        ),
    )
    table.finish()
    return settings


def read_max_prediction(table: Table) -> float | None:
    """``[estimation] max_prediction`` (s), which the daemon's configuration and scenarios
    share; None without the key (the default of
    :func:`~implementd.core.estimation.dead_reckoning_limit`)."""
    if "max_prediction" not in table:
        return None
    return table.number("max_prediction", low=0.01, high=5.0, unit="s")


def read_gains(table: Table) -> Gains:
    """``[control]`` gains the daemon's configuration and scenarios share: k_y and k_theta
    (backstepping), then kp and kd (classical), which default to the classical gains matching
    the backstepping ones."""
    k_y = table.number("k_y", 0.21, within=Gains.RANGES["k_y"])
    k_theta = table.number("k_theta", 0.63, within=Gains.RANGES["k_theta"])
    backstepping = BacksteppingGains(k_y=k_y, k_theta=k_theta)
    matched = ClassicalGains.matching(backstepping)
    classical = ClassicalGains(
        kp=table.number("kp", matched.kp, within=Gains.RANGES["kp"]),
        kd=table.number("kd", matched.kd, within=Gains.RANGES["kd"]),
    )
    return Gains(classical=classical, backstepping=backstepping)


def _parse_control(table: Table) -> ControlConfig:
    gains = read_gains(table)
    return ControlConfig(
        rate=table.number("rate", 50.0, within=ControlConfig.RANGES["rate"]),
        law=_law(table),
        gains=gains,
        tool_error=ToolErrorSource(
            table.string("tool_error", "formula", choices=("formula", "exact"))
        ),
        min_speed=table.number("min_speed", 0.05, low=0.0, low_open=True, high=5.0, unit="m/s"),
        slip_compensation=table.boolean("slip_compensation", False),
        min_damping=table.number(
            "min_damping", DEFAULT_MIN_DAMPING, within=ControlConfig.RANGES["min_damping"]
        ),
    )


def parse_sliding(table: Table, wheelbase: float) -> SlidingObserverConfig:
    """``[sliding]``: the sliding observer's tunables (daemon config and scenarios alike)."""
    defaults = SlidingObserverConfig(wheelbase=wheelbase)
    config = SlidingObserverConfig(
        wheelbase=wheelbase,
        lateral_bandwidth=table.number(
            "lateral_bandwidth", defaults.lateral_bandwidth, low=0.05, high=5.0, unit="1/m"
        ),
        heading_bandwidth=table.number(
            "heading_bandwidth", defaults.heading_bandwidth, low=0.05, high=10.0, unit="1/m"
        ),
        damping=table.number("damping", defaults.damping, low=0.3, high=2.0),
        max_beta=math.radians(
            table.number(
                "max_beta_deg", math.degrees(defaults.max_beta), low=0.5, high=30.0, unit="deg"
            )
        ),
        convergence_distance=(
            table.number("convergence_distance", low=0.0, high=1000.0, unit="m")
            if "convergence_distance" in table
            else None
        ),
    )
    table.finish()
    return config


def _parse_implement(table: Table, presets_dir: Path) -> ImplementGeometry:
    if "preset" in table:
        for other in ("ts", "ty", "name", "description"):
            if other in table:
                raise table.fail(other, "give either implement.preset or the geometry, not both")
        name = table.string("preset")
        table.finish()
        return resolve_preset(load_presets(presets_dir), name)
    implement = ImplementGeometry(
        ts=table.number("ts", -2.5, within=ImplementGeometry.RANGES["ts"]),
        ty=table.number("ty", -0.5, within=ImplementGeometry.RANGES["ty"]),
        name=table.string("name", "rear-weeder"),
        description=table.string("description", ""),
    )
    table.finish()
    return implement


def _parse_heading(table: Table, vehicle: VehicleConfig) -> tuple[str, MotionHeadingConfig]:
    """``[heading]``: types here, ranges in MotionHeadingConfig (one place), keys named."""
    source = table.string("source", "receiver", choices=HEADING_SOURCES)
    d = MotionHeadingConfig(wheelbase=vehicle.wheelbase, lever_arm=vehicle.antenna)
    deg = math.degrees
    motion = MotionHeadingConfig(
        wheelbase=vehicle.wheelbase,
        lever_arm=vehicle.antenna,
        min_speed=table.number("min_speed", d.min_speed, unit="m/s"),
        min_distance=table.number("min_distance", d.min_distance, unit="m"),
        max_sigma=math.radians(table.number("max_sigma_deg", deg(d.max_sigma), unit="deg")),
        max_age=table.number("max_age", d.max_age, unit="s"),
        hold_timeout=table.number("hold_timeout", d.hold_timeout, unit="s"),
        standstill_speed=table.number("standstill_speed", d.standstill_speed, unit="m/s"),
        cog_speed_sigma=table.number("cog_speed_sigma", d.cog_speed_sigma, unit="m/s"),
        position_sigma=table.number("position_sigma", d.position_sigma, unit="m"),
        fix_baseline=table.number("fix_baseline", d.fix_baseline, unit="m"),
        steering_sigma=math.radians(
            table.number("steering_sigma_deg", deg(d.steering_sigma), unit="deg")
        ),
        slip_sigma=math.radians(table.number("slip_sigma_deg", deg(d.slip_sigma), unit="deg")),
        gate=math.radians(table.number("gate_deg", deg(d.gate), unit="deg")),
        max_rejections=table.integer("max_rejections", d.max_rejections, low=1, high=1000),
    )
    table.finish()
    return source, motion


def _parse_supervisor(
    table: Table, gnss_rate: float, *, status_timeout: float | None = None
) -> SupervisorThresholds:
    defaults = SupervisorThresholds()
    encoder_default, ecu_default = defaults.encoder_max_age, defaults.ecu_max_age
    if status_timeout is not None:  # ISOBUS: steering angle and readiness come every 100 ms
        encoder_default = status_timeout
        ecu_default = max(ecu_default, status_timeout)
        for key in ("encoder_max_age", "ecu_max_age"):
            configured = table.number(key, 1.0, low=0.001, high=10.0, unit="s")
            if configured <= GUIDANCE_PERIOD:
                raise table.fail(
                    key,
                    f'must be above {GUIDANCE_PERIOD:g} s with can.protocol = "isobus" '
                    "(Guidance Machine Status comes every 100 ms)",
                )
    qualities = defaults.fix_qualities
    if "fix_qualities" in table:
        codes = table.numbers("fix_qualities")
        if not all(code.is_integer() for code in codes):  # int() would truncate 4.5 to 4
            raise table.fail("fix_qualities", f"must be GGA quality codes (integers), got {codes}")
        qualities = frozenset(int(code) for code in codes)
    try:
        thresholds = SupervisorThresholds(
            gnss_period=1.0 / gnss_rate,
            gnss_late=table.number("gnss_late", defaults.gnss_late, low=0.001, high=10.0, unit="s"),
            fix_qualities=qualities,
            fix_debounce=table.number(
                "fix_debounce", defaults.fix_debounce, low=0.001, high=600.0, unit="s"
            ),
            heading_max_age=table.number(
                "heading_max_age", defaults.heading_max_age, low=0.001, high=10.0, unit="s"
            ),
            encoder_max_age=table.number(
                "encoder_max_age", encoder_default, low=0.001, high=10.0, unit="s"
            ),
            speed_max_age=table.number(
                "speed_max_age", defaults.speed_max_age, low=0.001, high=10.0, unit="s"
            ),
            ecu_max_age=table.number("ecu_max_age", ecu_default, low=0.001, high=10.0, unit="s"),
            can_send_failure_window=table.number(
                "can_send_failure_window",
                defaults.can_send_failure_window,
                low=0.001,
                high=60.0,
                unit="s",
            ),
            max_tool_lateral=table.number(
                "max_tool_error", defaults.max_tool_lateral, low=0.001, high=50.0, unit="m"
            ),
            capture_distance=table.number(
                "capture_distance", defaults.capture_distance, low=0.001, high=50.0, unit="m"
            ),
            fault_hold=table.number(
                "fault_hold", defaults.fault_hold, low=0.001, high=600.0, unit="s"
            ),
        )
    except ConfigError as err:
        if err.key.startswith(table.key("")):
            raise  # from one of the table reads above: it names the dotted key already
        raise table.fail(err.key, err.reason) from err
    table.finish()
    return thresholds
