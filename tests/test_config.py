"""Tests for implementd.formats.config: the example file, defaults, every bad key named, paths, and
the supervisor thresholds."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from implementd.core.estimation import LeverArm
from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import (
    BacksteppingGains,
    ClassicalGains,
    Gains,
    LawName,
    SteeringLimits,
    ToolErrorSource,
)
from implementd.core.supervisor import SupervisorThresholds
from implementd.errors import ConfigError
from implementd.formats.config import (
    CanConfig,
    ControlConfig,
    DaemonConfig,
    GnssConfig,
    PathConfig,
    VehicleConfig,
    default_dbc,
    load_config,
)

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "config" / "implementd.toml"


def write(tmp_path: Path, text: str, name: str = "implementd.toml") -> Path:
    file = tmp_path / name
    file.parent.mkdir(parents=True, exist_ok=True)
    file.write_text(text, encoding="utf-8")
    return file


def load(tmp_path: Path, text: str) -> DaemonConfig:
    return load_config(write(tmp_path, text))


def error(tmp_path: Path, text: str) -> ConfigError:
    with pytest.raises(ConfigError) as excinfo:
        load(tmp_path, text)
    return excinfo.value


# ---- the example file and the defaults ----------------------------------------------------------


def test_example_file_loads_with_the_documented_values() -> None:
    config = load_config(EXAMPLE)
    assert config.source == EXAMPLE
    assert config.gnss == GnssConfig(
        port="/dev/ttyUSB0",
        baudrate=115200,
        rate=10.0,
        receiver_latency=0.02,
        pairing_window=0.05,
        max_line_length=200,
    )
    assert config.can.interface == "socketcan"
    assert config.can.channel == "can0"
    assert config.can.bitrate == 500_000
    assert config.can.dbc == default_dbc()  # commented out in the file: the installed one
    assert config.can.speed_from_can is True
    assert config.can.missing_frames_timeout == 0.2
    assert config.can.status_rate == 10.0
    assert config.vehicle.wheelbase == 1.2
    assert config.vehicle.max_steering_angle == pytest.approx(math.radians(30.0))
    assert config.vehicle.max_steering_rate == pytest.approx(math.radians(60.0))
    assert config.vehicle.antenna == LeverArm(0.6, 0.0, 1.5)
    assert config.control.rate == 50.0
    assert config.control.law is LawName.BACKSTEPPING
    assert config.control.gains.backstepping == BacksteppingGains(0.21, 0.63)
    assert config.control.gains.classical.kp == pytest.approx(0.21 * 0.63)
    assert config.control.gains.classical.kd == pytest.approx(0.63)
    assert config.control.tool_error is ToolErrorSource.FORMULA
    assert config.control.min_speed == 0.05
    assert (config.implement.ts, config.implement.ty) == (-2.5, -0.5)
    assert config.implement.name == "rear-weeder"
    assert "weeder" in config.implement.description
    assert config.path == PathConfig(file=None, spacing=0.1, smoothing_length=4.0)
    assert config.path.capture_distance == 5.0
    assert config.supervisor == SupervisorThresholds(
        gnss_period=0.1,
        gnss_late=0.15,
        fix_qualities=frozenset({4}),
        fix_debounce=2.0,
        heading_max_age=0.3,
        encoder_max_age=0.05,
        speed_max_age=0.2,
        ecu_max_age=0.25,
        can_send_failure_window=0.5,
        max_tool_lateral=0.5,
        capture_distance=1.0,
        fault_hold=1.0,
    )
    assert config.summary_interval == 1.0


def test_empty_file_gives_the_example_files_values(tmp_path: Path) -> None:
    # the example documents each key with its default: an empty file must mean the same thing
    example = load_config(EXAMPLE)
    empty = load(tmp_path, "")
    # the presets directory defaults to implements/ beside the file, None when there is none
    assert example.presets_dir == REPO / "config" / "implements"
    assert empty.presets_dir is None
    assert replace(empty, source=None) == replace(
        example,
        source=None,
        implement=replace(example.implement, description=""),
        presets_dir=None,
    )


def test_defaults_match_the_dataclasses(tmp_path: Path) -> None:
    config = load(tmp_path, "")
    assert config.gnss == GnssConfig()
    assert config.can == replace(CanConfig(), dbc=default_dbc())
    assert config.vehicle == VehicleConfig()
    assert config.control == ControlConfig()
    assert config.control.gains == Gains.paper()
    assert config.path == PathConfig()
    assert config.implement == ImplementGeometry(-2.5, -0.5, "rear-weeder")
    assert config.limits == SteeringLimits(max_angle=math.radians(30.0), min_speed=0.05)


def test_values_are_read_and_converted(tmp_path: Path) -> None:
    config = load(
        tmp_path,
        """
[gnss]
port = "/dev/ttyACM3"
baudrate = 38400
rate = 20.0
[can]
interface = "virtual"
channel = "vcan1"
speed_source = "gnss"
[vehicle]
max_steering_deg = 25.0
max_steering_rate_deg_s = 90.0
antenna = [1.0, -0.2, 2.0]
[control]
law = "desired-deviation"
k_y = 0.3
k_theta = 0.9
kp = 0.5
tool_error = "exact"
min_speed = 0.2
[implement]
ts = 1.5
ty = 0.25
name = "front-hoe"
[logging]
summary_interval = 5.0
""",
    )
    assert config.gnss.port == "/dev/ttyACM3"
    assert config.gnss.baudrate == 38400
    assert config.supervisor.gnss_period == pytest.approx(1.0 / 20.0)
    assert config.can.interface == "virtual"
    assert config.can.speed_from_can is False
    assert config.vehicle.max_steering_angle == pytest.approx(math.radians(25.0))
    assert config.vehicle.max_steering_rate == pytest.approx(math.radians(90.0))
    assert config.vehicle.antenna == LeverArm(1.0, -0.2, 2.0)
    assert config.control.law is LawName.DESIRED_DEVIATION
    assert config.control.gains == Gains(
        ClassicalGains(kp=0.5, kd=0.9), BacksteppingGains(k_y=0.3, k_theta=0.9)
    )
    assert config.control.tool_error is ToolErrorSource.EXACT
    assert config.limits == SteeringLimits(max_angle=math.radians(25.0), min_speed=0.2)
    assert config.implement == ImplementGeometry(1.5, 0.25, "front-hoe")
    assert config.summary_interval == 5.0


# ---- errors naming the key ----------------------------------------------------------------------

TABLES = [
    "gnss",
    "can",
    "vehicle",
    "control",
    "implement",
    "path",
    "supervisor",
    "logging",
    "state",
    "telemetry",
    "estimation",
]


@pytest.mark.parametrize("table", TABLES)
def test_unknown_key_in_each_table(tmp_path: Path, table: str) -> None:
    err = error(tmp_path, f"[{table}]\ncolour = 1\n")
    assert err.key == f"{table}.colour"
    assert "unknown key" in err.reason


def test_unknown_table(tmp_path: Path) -> None:
    err = error(tmp_path, "[gnss]\n[sensors]\nrate = 1\n")
    assert err.key == "sensors"


def test_table_of_wrong_type(tmp_path: Path) -> None:
    assert error(tmp_path, "gnss = 3\n").key == "gnss"


WRONG_TYPES = [
    ("gnss", "port", "5"),
    ("gnss", "baudrate", "115200.0"),
    ("gnss", "baudrate", '"115200"'),
    ("gnss", "rate", '"10"'),
    ("gnss", "receiver_latency", "true"),
    ("gnss", "pairing_window", "[0.05]"),
    ("gnss", "max_line_length", "200.5"),
    ("can", "interface", "1"),
    ("can", "channel", "0"),
    ("can", "bitrate", "5e5"),
    ("can", "dbc", "false"),
    ("can", "speed_source", '"wheel"'),
    ("can", "missing_frames_timeout", '"0.2"'),
    ("can", "status_rate", "[]"),
    ("vehicle", "wheelbase", '"1.2"'),
    ("vehicle", "max_steering_deg", "false"),
    ("vehicle", "max_steering_rate_deg_s", '"60"'),
    ("vehicle", "antenna", "[0.6, 0.0]"),
    ("vehicle", "antenna", '["a", "b", "c"]'),
    ("control", "rate", '"50"'),
    ("control", "law", '"pid"'),
    ("control", "law", "1"),
    ("control", "k_y", '"0.21"'),
    ("control", "k_theta", "true"),
    ("control", "kp", "[1]"),
    ("control", "kd", '"x"'),
    ("control", "tool_error", '"guess"'),
    ("control", "min_speed", "false"),
    ("control", "socket", "5"),
    ("control", "socket_idle_timeout", '"30"'),
    ("control", "socket_max_clients", "8.5"),
    ("implement", "presets_dir", "1"),
    ("implement", "preset", "3"),
    ("state", "file", "true"),
    ("telemetry", "file", "1"),
    ("telemetry", "max_bytes", "1.5e6"),
    ("telemetry", "backups", '"5"'),
    ("implement", "ts", '"-2.5"'),
    ("implement", "ty", "true"),
    ("implement", "name", "3"),
    ("implement", "description", "[]"),
    ("path", "file", "3"),
    ("path", "spacing", '"0.1"'),
    ("path", "smoothing_length", "true"),
    ("path", "capture_distance", '"5"'),
    ("supervisor", "gnss_late", '"0.15"'),
    ("supervisor", "fix_qualities", "4"),
    ("supervisor", "fix_qualities", '["4"]'),
    ("supervisor", "fix_debounce", "true"),
    ("supervisor", "heading_max_age", '"0.3"'),
    ("supervisor", "encoder_max_age", "[0.05]"),
    ("supervisor", "speed_max_age", '"x"'),
    ("supervisor", "ecu_max_age", "false"),
    ("supervisor", "can_send_failure_window", '"0.5"'),
    ("supervisor", "max_tool_error", '"0.5"'),
    ("supervisor", "capture_distance", "true"),
    ("supervisor", "fault_hold", '"1"'),
    ("logging", "summary_interval", '"1"'),
]


@pytest.mark.parametrize(("table", "key", "value"), WRONG_TYPES)
def test_wrong_type_names_the_key(tmp_path: Path, table: str, key: str, value: str) -> None:
    err = error(tmp_path, f"[{table}]\n{key} = {value}\n")
    assert err.key == f"{table}.{key}"
    assert err.reason.startswith("must")


OUT_OF_RANGE = [
    ("gnss", "rate", "0.5"),
    ("gnss", "rate", "101.0"),
    ("gnss", "receiver_latency", "-0.01"),
    ("gnss", "receiver_latency", "1.5"),
    ("gnss", "pairing_window", "0.0"),
    ("gnss", "max_line_length", "81"),
    ("gnss", "max_line_length", "5000"),
    ("gnss", "baudrate", "600"),
    ("gnss", "baudrate", "5000000"),
    ("can", "bitrate", "5000"),
    ("can", "bitrate", "2000000"),
    ("can", "missing_frames_timeout", "0.001"),
    ("can", "missing_frames_timeout", "11.0"),
    ("can", "status_rate", "0.5"),
    ("can", "status_rate", "51.0"),
    ("vehicle", "wheelbase", "0.1"),
    ("vehicle", "wheelbase", "25.0"),
    ("vehicle", "max_steering_deg", "0.5"),
    ("vehicle", "max_steering_deg", "61.0"),
    ("vehicle", "max_steering_rate_deg_s", "0.5"),
    ("vehicle", "max_steering_rate_deg_s", "1001.0"),
    ("control", "rate", "9.0"),
    ("control", "rate", "101.0"),
    ("control", "k_y", "0.0"),
    ("control", "k_y", "10.5"),
    ("control", "k_theta", "0.0"),
    ("control", "kp", "0.0"),
    ("control", "kp", "101.0"),
    ("control", "kd", "-1.0"),
    ("control", "min_speed", "0.0"),
    ("control", "min_speed", "5.5"),
    ("control", "socket_idle_timeout", "0.05"),
    ("control", "socket_idle_timeout", "4000.0"),
    ("control", "socket_max_clients", "0"),
    ("control", "socket_max_clients", "65"),
    ("telemetry", "max_bytes", "1000"),
    ("telemetry", "backups", "-1"),
    ("telemetry", "backups", "101"),
    ("implement", "ts", "-20.5"),
    ("implement", "ty", "21.0"),
    ("path", "spacing", "0.001"),
    ("path", "spacing", "1.5"),
    ("path", "smoothing_length", "-1.0"),
    ("path", "smoothing_length", "51.0"),
    ("path", "capture_distance", "0.05"),
    ("path", "capture_distance", "101.0"),
    ("supervisor", "gnss_late", "0.0"),
    ("supervisor", "gnss_late", "11.0"),
    ("supervisor", "fix_debounce", "601.0"),
    ("supervisor", "heading_max_age", "0.0"),
    ("supervisor", "encoder_max_age", "10.5"),
    ("supervisor", "speed_max_age", "-0.2"),
    ("supervisor", "ecu_max_age", "0.0"),
    ("supervisor", "can_send_failure_window", "61.0"),
    ("supervisor", "max_tool_error", "0.0"),
    ("supervisor", "max_tool_error", "51.0"),
    ("supervisor", "capture_distance", "51.0"),
    ("supervisor", "fault_hold", "0.0"),
    ("logging", "summary_interval", "0.05"),
    ("logging", "summary_interval", "4000.0"),
]


@pytest.mark.parametrize(("table", "key", "value"), OUT_OF_RANGE)
def test_out_of_range_names_the_key(tmp_path: Path, table: str, key: str, value: str) -> None:
    err = error(tmp_path, f"[{table}]\n{key} = {value}\n")
    assert err.key == f"{table}.{key}"
    assert "must be in" in err.reason


@pytest.mark.parametrize("value", ["inf", "nan", "-inf"])
def test_non_finite_values(tmp_path: Path, value: str) -> None:
    assert error(tmp_path, f"[control]\nk_y = {value}\n").key == "control.k_y"


def test_antenna_beyond_twenty_metres(tmp_path: Path) -> None:
    err = error(tmp_path, "[vehicle]\nantenna = [0.6, 0.0, 25.0]\n")
    assert err.key == "vehicle.antenna"
    assert "20 m" in err.reason


@pytest.mark.parametrize("baud", [4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600])
def test_standard_baud_rates_are_accepted(tmp_path: Path, baud: int) -> None:
    assert load(tmp_path, f"[gnss]\nbaudrate = {baud}\n").gnss.baudrate == baud


@pytest.mark.parametrize("baud", [1200, 2400, 14400, 100000, 115201, 250000, 1000000])
def test_non_standard_baud_rates_are_rejected(tmp_path: Path, baud: int) -> None:
    err = error(tmp_path, f"[gnss]\nbaudrate = {baud}\n")
    assert err.key == "gnss.baudrate"
    assert "standard" in err.reason
    assert "115200" in err.reason


def test_missing_and_broken_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as excinfo:
        load_config(tmp_path / "absent.toml")
    assert excinfo.value.key == str(tmp_path / "absent.toml")
    broken = write(tmp_path, "[gnss\n", "broken.toml")
    with pytest.raises(ConfigError) as excinfo:
        load_config(broken)
    assert excinfo.value.key == str(broken)


# ---- paths --------------------------------------------------------------------------------------


def test_relative_paths_resolve_against_the_config_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    file = write(
        tmp_path,
        '[can]\ndbc = "dbc/vehicle.dbc"\n[path]\nfile = "../fields/north.csv"\n',
        "etc/implementd/implementd.toml",
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    config = load_config(Path("..") / "etc" / "implementd" / "implementd.toml")
    base = file.resolve().parent
    assert config.can.dbc == base / "dbc" / "vehicle.dbc"
    assert config.path.file == base / ".." / "fields" / "north.csv"
    assert config.path.file is not None
    assert config.path.file.resolve() == (tmp_path / "etc" / "fields" / "north.csv").resolve()


def test_control_socket_state_and_telemetry_paths(tmp_path: Path) -> None:
    config = load(
        tmp_path,
        '[control]\nsocket = "run/ctl.sock"\n[state]\nfile = "state.json"\n'
        '[telemetry]\nfile = "/var/log/t.csv"\nmax_bytes = 200000\nbackups = 0\n',
    )
    base = tmp_path.resolve()
    assert config.control_socket.socket == base / "run" / "ctl.sock"
    assert config.state_file == base / "state.json"
    assert config.telemetry.file == Path("/var/log/t.csv")
    assert (config.telemetry.max_bytes, config.telemetry.backups) == (200_000, 0)
    defaults = load(tmp_path, "")
    assert defaults.control_socket.socket == Path("/run/implementd/control.sock")
    assert defaults.state_file is None
    assert defaults.telemetry.file is None
    assert str(load(tmp_path, '[control]\nsocket = ""\n').control_socket.socket) in ("", ".")


def test_implement_preset(tmp_path: Path) -> None:
    presets = REPO / "config" / "implements"
    config = load(tmp_path, f'[implement]\npresets_dir = "{presets}"\npreset = "front-hoe"\n')
    assert config.presets_dir == presets
    # the preset file, read here with tomllib
    with (presets / "front-hoe.toml").open("rb") as handle:
        raw = tomllib.load(handle)
    assert config.implement == ImplementGeometry(
        raw["ts"], raw["ty"], raw["name"], raw["description"]
    )
    err = error(tmp_path, f'[implement]\npresets_dir = "{presets}"\npreset = "plough"\n')
    assert err.key == "implement.preset"
    assert "front-hoe" in err.reason  # the known ones are listed
    err = error(
        tmp_path, f'[implement]\npresets_dir = "{presets}"\npreset = "front-hoe"\nts = 1.0\n'
    )
    assert err.key == "implement.ts"


def test_absolute_and_home_paths(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    config = load(tmp_path, '[can]\ndbc = "/opt/x.dbc"\n[path]\nfile = "~/field.geojson"\n')
    assert config.can.dbc == Path("/opt/x.dbc")
    assert config.path.file == tmp_path / "home" / "field.geojson"


# ---- supervisor thresholds ----------------------------------------------------------------------


def test_supervisor_keys_map_onto_the_thresholds(tmp_path: Path) -> None:
    config = load(
        tmp_path,
        """
[gnss]
rate = 5.0
[supervisor]
gnss_late = 0.3
fix_qualities = [4, 5]
fix_debounce = 3.0
heading_max_age = 0.4
encoder_max_age = 0.06
speed_max_age = 0.25
ecu_max_age = 0.35
can_send_failure_window = 0.7
max_tool_error = 0.8
capture_distance = 1.5
fault_hold = 2.5
""",
    )
    assert config.supervisor == SupervisorThresholds(
        gnss_period=0.2,
        gnss_late=0.3,
        fix_qualities=frozenset({4, 5}),
        fix_debounce=3.0,
        heading_max_age=0.4,
        encoder_max_age=0.06,
        speed_max_age=0.25,
        ecu_max_age=0.35,
        can_send_failure_window=0.7,
        max_tool_lateral=0.8,
        capture_distance=1.5,
        fault_hold=2.5,
    )
    assert config.supervisor.gnss_max_age == pytest.approx(0.5)


@settings(max_examples=25, deadline=None)
@given(rate=st.floats(1.0, 100.0))
def test_gnss_period_is_one_over_the_rate(
    tmp_path_factory: pytest.TempPathFactory, rate: float
) -> None:
    folder = tmp_path_factory.mktemp("rate")
    config = load(folder, f"[gnss]\nrate = {rate!r}\n")
    assert config.gnss.rate == rate
    assert config.supervisor.gnss_period == pytest.approx(1.0 / rate, rel=1e-12)


def test_supervisor_errors_name_the_key_once(tmp_path: Path) -> None:
    # Regression: a bad supervisor value was re-wrapped as "supervisor.supervisor.<key>".
    err = error(tmp_path, "[supervisor]\nheading_max_age = 20.0\n")
    assert str(err).startswith("supervisor.heading_max_age: must be in")


@pytest.mark.parametrize("qualities", ["[]", "[9]", "[4, 6]", "[0]"])
def test_bad_fix_qualities_name_the_key(tmp_path: Path, qualities: str) -> None:
    err = error(tmp_path, f"[supervisor]\nfix_qualities = {qualities}\n")
    assert err.key == "supervisor.fix_qualities"


def test_fractional_fix_quality_is_rejected(tmp_path: Path) -> None:
    # Regression: 4.5 was truncated to 4 and accepted.
    err = error(tmp_path, "[supervisor]\nfix_qualities = [4.5]\n")
    assert err.key == "supervisor.fix_qualities"
    assert load(tmp_path, "[supervisor]\nfix_qualities = [4.0, 5]\n").supervisor.fix_qualities == (
        frozenset({4, 5})
    )
