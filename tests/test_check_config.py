"""``implementd check-config``: good and broken configurations, DBCs, paths and presets, and H5
of every geometry against the path's tightest turn."""

from __future__ import annotations

import argparse
import io
import json
import math
import re
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from implementd.cli.check_config import Status, add_arguments, check_config, format_report, run
from implementd.formats.config import load_config

REPO = Path(__file__).resolve().parents[1]
DBC = REPO / "dbc" / "implementd.dbc"
PRESETS = REPO / "config" / "implements"


TESLA_DBC = Path(__file__).resolve().parent / "data" / "captures" / "dbc" / "tesla_can.dbc"


def write_path(file: Path, radius: float, *, datum: bool = True) -> Path:
    """20 m east, a 90 degree left arc of ``radius``, 20 m north; local x,y every 0.1 m."""
    points = [(0.1 * k, 0.0) for k in range(200)]
    steps = max(8, math.ceil(radius * math.pi / 2 / 0.1))
    for k in range(steps + 1):
        a = -math.pi / 2 + (math.pi / 2) * k / steps
        points.append((20.0 + radius * math.cos(a), radius + radius * math.sin(a)))
    points += [(20.0 + radius, radius + 0.1 * k) for k in range(1, 201)]
    lines = ["# datum: 45.7597, 3.1106, 400.0"] if datum else []
    lines += ["x,y", *(f"{x:.6f},{y:.6f}" for x, y in points)]
    file.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return file


def write_config(
    folder: Path,
    *,
    dbc: Path = DBC,
    path_file: Path | None = None,
    implement: str = 'ts = -2.5\nty = -0.5\nname = "rear-weeder"',
    extra: str = "",
    presets: bool = True,
    control: str = "",
) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if presets and not (folder / "implements").exists():
        shutil.copytree(PRESETS, folder / "implements")
    path_line = f'file = "{path_file}"\nsmoothing_length = 0.0' if path_file else ""
    file = folder / "implementd.toml"
    file.write_text(
        f"""
[gnss]
port = "/dev/null"
[can]
interface = "virtual"
channel = "check"
dbc = "{dbc}"
[control]
socket = ""
{control}
[implement]
{implement}
[path]
{path_line}
{extra}
""",
        encoding="utf-8",
    )
    return file


def check(file: Path) -> tuple[int, str]:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = io.StringIO()
    status = run(parser.parse_args([str(file)]), out)
    return status, out.getvalue()


def line(report: str, name: str) -> str:
    """The report row of the check called ``name`` (after the 6-character status column)."""
    found = [row for row in report.splitlines() if row[6:].startswith(name + " ")]
    assert len(found) == 1, (name, report)
    return found[0]


def test_good_configuration_passes(tmp_path: Path) -> None:
    path_file = write_path(tmp_path / "field.csv", radius=8.0)
    status, report = check(write_config(tmp_path, path_file=path_file))
    assert status == 0, report
    for name in ("config", "dbc", "path", "presets", "h5 active implement"):
        assert line(report, name).startswith("OK"), report
    path_line = line(report, "path")
    numbers = re.search(r"length ([0-9.]+) m, smallest radius ([0-9.]+) m", path_line)
    assert numbers is not None, path_line
    assert float(numbers[1]) == pytest.approx(20.0 + 8.0 * math.pi / 2 + 20.0, abs=0.05)
    assert float(numbers[2]) == pytest.approx(8.0, rel=0.01)
    assert "5 in" in line(report, "presets")
    active = line(report, "h5 active implement")
    assert "2.550 m < smallest path radius 1/|c| = 7.9" in active
    for preset in ("front-hoe", "inter-row-hoe", "rear-axle", "rear-weeder", "side-mower"):
        assert line(report, f"h5 preset {preset}").startswith("OK")
    assert report.splitlines()[-1].endswith("0 failed, 0 warnings")


def load_error(file: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """check-config on a configuration that does not load: exit 2, no report, one line."""
    status, report = check(file)
    assert status == 2
    assert report == ""
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    return err


def test_a_typo_key_exits_2_with_one_line_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    file = write_config(tmp_path, extra="[control_typo]\nlaw = 'classical'\n")
    assert "control_typo" in load_error(file, capsys)
    file.write_text(file.read_text().replace("[control]\n", "[control]\nlaww = 'x'\n"))
    file.write_text(file.read_text().replace("[control_typo]\nlaw = 'classical'\n", ""))
    assert check(file)[0] == 2
    assert "control.laww" in capsys.readouterr().err


def test_a_dbc_cantools_refuses_fails_and_the_rest_is_still_checked(tmp_path: Path) -> None:
    path_file = write_path(tmp_path / "field.csv", radius=8.0)
    status, report = check(write_config(tmp_path, dbc=TESLA_DBC, path_file=path_file))
    assert status == 1
    dbc = line(report, "dbc")
    assert dbc.startswith("FAIL")
    assert "tesla_can.dbc" in dbc
    assert "cantools refuses" in dbc
    assert line(report, "path").startswith("OK")
    assert line(report, "h5 active implement").startswith("OK")
    assert "1 failed" in report.splitlines()[-1]


def test_a_missing_dbc_fails(tmp_path: Path) -> None:
    status, report = check(write_config(tmp_path, dbc=tmp_path / "nope.dbc"))
    assert status == 1
    assert "DBC file not found" in line(report, "dbc")


def test_a_path_too_tight_for_the_implement_fails_with_both_numbers(tmp_path: Path) -> None:
    path_file = write_path(tmp_path / "tight.csv", radius=2.0)
    status, report = check(write_config(tmp_path, path_file=path_file))
    assert status == 1, report
    active = line(report, "h5 active implement")
    assert active.startswith("FAIL")
    assert "sqrt(Ts^2 + Ty^2) = 2.550 m >= smallest path radius 1/|c| = 2.000 m" in active
    assert "smallest radius 2.000 m" in line(report, "path")
    # Presets: the weeder (2.55 m) violates H5 too -> a warning; the others fit in 2 m.
    assert line(report, "h5 preset rear-weeder").startswith("WARN")
    for preset in ("front-hoe", "inter-row-hoe", "rear-axle", "side-mower"):
        assert line(report, f"h5 preset {preset}").startswith("OK"), preset


def test_a_preset_violating_h5_is_only_a_warning(tmp_path: Path) -> None:
    path_file = write_path(tmp_path / "tight.csv", radius=2.0)
    file = write_config(tmp_path, path_file=path_file, implement='preset = "front-hoe"')
    status, report = check(file)
    assert status == 0, report
    assert line(report, "h5 active implement").startswith("OK")
    assert "'front-hoe'" in line(report, "h5 active implement")
    assert line(report, "h5 preset rear-weeder").startswith("WARN")
    assert "0 failed, 1 warning" in report.splitlines()[-1]


def test_path_problems_fail(tmp_path: Path) -> None:
    no_datum = write_path(tmp_path / "local.csv", radius=8.0, datum=False)
    status, report = check(write_config(tmp_path / "a", path_file=no_datum))
    assert status == 1
    assert "no datum" in line(report, "path")
    assert line(report, "h5 active implement").startswith("SKIP")
    status, report = check(write_config(tmp_path / "b", path_file=tmp_path / "missing.csv"))
    assert status == 1
    assert line(report, "path").startswith("FAIL")
    assert "missing.csv" in line(report, "path")


def test_a_broken_preset_file_fails(tmp_path: Path) -> None:
    file = write_config(tmp_path)
    (tmp_path / "implements" / "bad.toml").write_text('name = "bad"\ndescription = ""\nts = 1\n')
    status, report = check(file)
    assert status == 1
    presets = line(report, "presets")
    assert presets.startswith("FAIL")
    assert "bad.toml: ty" in presets
    # Selecting a preset loads the directory while loading the config: then it does not load.
    file.write_text(file.read_text().replace('name = "rear-weeder"', ""))
    file.write_text(file.read_text().replace("ts = -2.5\nty = -0.5", 'preset = "front-hoe"'))
    assert check(file)[0] == 2


def test_no_presets_directory_and_no_path_are_skipped(tmp_path: Path) -> None:
    status, report = check(write_config(tmp_path, presets=False))
    assert status == 0
    assert line(report, "presets").startswith("SKIP")
    assert line(report, "path").startswith("SKIP")


def saved_state(version: int) -> dict[str, object]:
    """A state file's document: law classical, the paper's rear weeder."""
    return {
        "format": "implementd-state",
        "version": version,
        "law": "classical",
        "gains": {"k_y": 0.21, "k_theta": 0.63, "kp": 0.1323, "kd": 0.63},
        "implement": {"name": "rear-weeder", "description": "", "ts": -2.5, "ty": -0.5},
    }


def test_saved_state_is_reported_with_its_h5(tmp_path: Path) -> None:
    path_file = write_path(tmp_path / "tight.csv", radius=2.0)
    state = tmp_path / "state.json"
    file = write_config(
        tmp_path,
        path_file=path_file,
        implement='preset = "rear-axle"',
        extra=f'[state]\nfile = "{state}"\n',
    )
    status, report = check(file)
    assert status == 0
    assert "none saved yet" in line(report, "state")
    document = {
        "format": "implementd-state",
        "version": 1,
        "law": "backstepping",
        "gains": {"k_y": 0.21, "k_theta": 0.63, "kp": 0.1323, "kd": 0.63},
        "implement": {"name": "rear-weeder", "description": "", "ts": -2.5, "ty": -0.5},
    }
    state.write_text(json.dumps(document))
    status, report = check(file)
    assert status == 0
    saved = line(report, "state")
    assert saved.startswith("WARN")
    assert "law backstepping" in saved
    assert "configured implement is kept" in saved
    assert "at s = " in saved
    # classical regulates the rear axle and does not need H5 (core.selection.h5_policy): the
    # saved implement is restored with it
    state.write_text(json.dumps({**document, "law": "classical"}))
    saved = line(check(file)[1], "state")
    assert saved.startswith("OK"), saved
    assert "law classical" in saved
    # saved gains the daemon would refuse for the saved law and implement: all ignored
    hoe = {"name": "inter-row-hoe", "description": "", "ts": -1.6, "ty": 0.0}  # H5 holds
    gains = {"k_y": 1.0, "k_theta": 0.63, "kp": 0.1323, "kd": 0.63}
    unstable = {**document, "gains": gains, "implement": hoe}
    state.write_text(json.dumps({**unstable, "implement": {**hoe, "ts": 0.5}}))
    assert line(check(file)[1], "state").startswith("OK")  # a front implement only adds damping
    state.write_text(json.dumps(unstable))
    saved = line(check(file)[1], "state")
    assert saved.startswith("WARN")
    assert "ignored at start" in saved
    assert "k_y 1 with Ts -1.6 m: unstable, backstepping needs k_y < 0.62 /m" in saved
    state.write_text("{broken")
    assert "ignored at start" in line(check(file)[1], "state")


def test_the_saved_path_is_checked_against_its_hash(tmp_path: Path) -> None:
    import hashlib

    saved_path = write_path(tmp_path / "row.csv", radius=50.0)
    state = tmp_path / "state.json"
    file = write_config(tmp_path, extra=f'[state]\nfile = "{state}"\n')
    document = saved_state(version=2)
    document["path"] = {
        "file": str(saved_path),
        "sha256": hashlib.sha256(saved_path.read_bytes()).hexdigest(),
    }
    state.write_text(json.dumps(document))
    status, report = check(file)
    assert status == 0
    assert line(report, "state.path").startswith("OK")
    assert "unchanged, reloaded at start" in line(report, "state.path")
    saved_path.write_text(saved_path.read_text() + "\n# edited\n")
    assert "changed since it was loaded" in line(check(file)[1], "state.path")
    saved_path.unlink()
    row = line(check(file)[1], "state.path")
    assert row.startswith("WARN")
    assert "will start without a path" in row


def test_environment_surprises_are_warnings(tmp_path: Path) -> None:
    file = write_config(
        tmp_path,
        extra=f'[telemetry]\nfile = "{tmp_path / "t" / "telemetry.csv"}"\n',
    )
    text = file.read_text().replace('port = "/dev/null"', f'port = "{tmp_path / "ttyX"}"')
    text = text.replace('socket = ""', f'socket = "{tmp_path / "run" / "c.sock"}"')
    file.write_text(text)
    status, report = check(file)
    assert status == 0
    assert line(report, "gnss.port").startswith("WARN")
    assert line(report, "control.socket").startswith("WARN")
    assert line(report, "telemetry.file").startswith("OK")
    long_socket = tmp_path / ("x" * 120) / "c.sock"
    file.write_text(text.replace(str(tmp_path / "run" / "c.sock"), str(long_socket)))
    status, report = check(file)
    assert status == 1
    assert line(report, "control.socket").startswith("FAIL")


@settings(
    max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    ts=st.floats(-6.0, 6.0),
    ty=st.floats(-4.0, 4.0),
    radius=st.floats(1.5, 12.0),
)
def test_h5_status_follows_reach_against_the_tightest_radius(
    tmp_path_factory: pytest.TempPathFactory, ts: float, ty: float, radius: float
) -> None:
    folder = tmp_path_factory.mktemp("h5")
    path_file = write_path(folder / "p.csv", radius=radius)
    # k_y 0.1 keeps backstepping well damped for every Ts drawn (-1/k_y = -10 m): only H5 varies
    file = write_config(
        folder,
        path_file=path_file,
        implement=f"ts = {ts!r}\nty = {ty!r}",
        presets=False,
        control="k_y = 0.1",
    )
    config = load_config(file)
    checks = {c.name: c for c in check_config(config)}
    reach = math.hypot(ts, ty)
    active = checks["h5 active implement"]
    if abs(reach - radius) > 0.02 * radius:  # the sampled arc's radius is radius to ~1 %
        assert (active.status is Status.OK) == (reach < radius), active.message
    assert f"{reach:.3f} m" in active.message
    report = format_report(list(checks.values()))
    assert ("FAIL" in report) == (active.status is Status.FAIL)


# -- issue 10: stability with Ts kept, and one H5 policy ----------------------------------------


def test_unstable_gains_fail_the_load_with_one_line_naming_the_key_and_the_limit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The issue's case: k_y 1.0 with the rear weeder (Ts -2.5 m) was silently accepted."""
    import subprocess
    import sys

    file = write_config(tmp_path, control="k_y = 1.0")
    error = load_error(file, capsys)
    assert error.startswith(
        "implementd: error: control.k_y: k_y 1 with Ts -2.5 m: unstable, backstepping needs "
        "k_y < 0.40 /m"
    )
    # the daemon refuses to start the same way, before opening anything (its own process: the
    # daemon's entry point configures logging for the process)
    done = subprocess.run(
        [sys.executable, "-m", "implementd.cli", "run", "--config", str(file)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2
    assert done.stderr == error


def test_the_damping_margin_is_configurable_and_named_in_the_refusal(tmp_path: Path) -> None:
    # k_y 0.3 with Ts -2.5 m: stable (1 + k_y Ts = 0.25 > 0) but zeta = 0.18 < 0.2
    status, _ = check(write_config(tmp_path / "a", control="k_y = 0.3"))
    assert status == 2
    with pytest.raises(ValueError, match=r"control\.k_y: .*damping 0\.18 below the margin 0\.20"):
        load_config(write_config(tmp_path / "a", control="k_y = 0.3"))
    status, report = check(write_config(tmp_path / "b", control="k_y = 0.3\nmin_damping = 0.15"))
    assert status == 0, report
    assert "damping 0.18 (margin 0.15)" in line(report, "stability active law")
    # the classical family's kd: y'' + kd y' + kp y = 0, zeta = kd / (2 sqrt(kp))
    with pytest.raises(
        ValueError, match=r"control\.kd: kd 0\.1 with kp 1 /m\^2: .* needs kd > 0\.4"
    ):
        load_config(write_config(tmp_path / "c", control='law = "classical"\nkp = 1.0\nkd = 0.1'))


def test_check_config_reports_the_ts_aware_settling_and_warns_of_other_laws(
    tmp_path: Path,
) -> None:
    # classical runs with these gains, backstepping would not: a warning naming the limit
    file = write_config(tmp_path, control='law = "classical"\nk_y = 1.0\nkp = 0.63\nkd = 1.2')
    status, report = check(file)
    assert status == 0, report
    assert line(report, "stability active law").startswith("OK")
    assert "classical with Ts -2.50 m" in line(report, "stability active law")
    warned = line(report, "stability law backstepping")
    assert warned.startswith("WARN")
    assert "k_y 1 with Ts -2.5 m: unstable, backstepping needs k_y < 0.40 /m" in warned
    # the paper's setting: zeta 0.41 and 20.6 m (laws.py docstring), not 0.87 and 10.4 m
    status, report = check(write_config(tmp_path / "paper"))
    assert "damping 0.41 (margin 0.20), 5 % settling 20.6 m" in line(report, "stability active law")


def test_a_preset_that_would_make_the_loop_unstable_is_a_warning(tmp_path: Path) -> None:
    file = write_config(tmp_path, control="k_y = 0.35")  # front-hoe active: more damping
    file.write_text(file.read_text().replace('ts = -2.5\nty = -0.5\nname = "rear-weeder"', ""))
    file.write_text(
        file.read_text().replace("[implement]\n", '[implement]\npreset = "front-hoe"\n')
    )
    status, report = check(file)
    assert status == 0, report
    weeder = line(report, "stability preset rear-weeder")
    assert weeder.startswith("WARN")
    assert "k_y 0.35 with Ts -2.5 m: unstable" not in weeder  # 1 + 0.35 (-2.5) > 0: stable
    assert "below the margin 0.20" in weeder
    assert "stability preset front-hoe" not in report


@pytest.mark.parametrize(
    ("law", "status"),
    [
        ("classical", Status.WARN),
        ("line-shift", Status.WARN),
        ("desired-deviation", Status.FAIL),
        ("backstepping", Status.FAIL),
    ],
)
def test_one_h5_policy_tight_path_fails_only_the_laws_that_need_h5(
    tmp_path: Path, law: str, status: Status
) -> None:
    """The issue's path: tightest radius 2.4 m, the rear weeder's reach 2.55 m."""
    path_file = write_path(tmp_path / "tight.csv", radius=2.4)
    file = write_config(tmp_path, path_file=path_file, control=f'law = "{law}"')
    code, report = check(file)
    assert code == (1 if status is Status.FAIL else 0), report
    active = line(report, "h5 active implement")
    assert active.startswith(status.value)
    numbers = re.search(
        r"sqrt\(Ts\^2 \+ Ty\^2\) = 2\.550 m >= smallest path radius 1/\|c\| = ([0-9.]+) m "
        r"at s = ([0-9.]+) m",
        active,
    )
    assert numbers is not None, active
    assert float(numbers[1]) == pytest.approx(2.4, rel=0.01)
    assert 20.0 <= float(numbers[2]) <= 20.0 + 2.4 * math.pi / 2  # on the arc
    assert "desired-deviation, backstepping, predictive, mpc cannot run on this path" in active
