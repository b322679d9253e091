"""The operator's commands start at once: what ``implementd --help``, ``ctl`` and ``gnss decode``
import, checked in a fresh interpreter each.

Each command runs as the console script runs it (``implementd.cli.main``) in a child process,
which then writes the names in ``sys.modules`` to a file. None of these commands needs numpy,
scipy, matplotlib or the CAN stack, which cost seconds of CPU on a small ECU (they came in
through io.record -> config -> controller -> path -> scipy.signal before the parser was even
built). ``ctl`` is run against no daemon and against a real ``implementd run`` (virtual CAN bus,
no GNSS receiver) started for this module. The exit codes and outputs are checked too, so a
command that "imports nothing" because it failed early does not pass.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from implementd.cli.record import POINT_CHOICES
from implementd.core.recorder import RecordPoint

REPO = Path(__file__).resolve().parents[1]
DBC = REPO / "dbc" / "implementd.dbc"
RTK_LOG = REPO / "tests" / "data" / "captures" / "nmea" / "gpsd" / "nmea-rtk.log"
HEAVY = ("numpy", "scipy", "matplotlib", "cantools", "can")

RUNNER = """
import json, sys
from implementd.cli import main
try:
    code = main(sys.argv[2:])
except SystemExit as exc:
    code = exc.code
finally:
    with open(sys.argv[1], "w", encoding="utf-8") as out:
        json.dump(sorted(sys.modules), out)
sys.exit(code)
"""


def run_cli(*args: str, workdir: Path) -> tuple[subprocess.CompletedProcess[str], set[str]]:
    modules_file = workdir / "modules.json"
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    result = subprocess.run(
        [sys.executable, "-c", RUNNER, str(modules_file), *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        check=False,
    )
    modules = set(json.loads(modules_file.read_text(encoding="utf-8")))
    modules_file.unlink()
    return result, modules


def heavy(modules: set[str]) -> list[str]:
    return sorted(name for name in modules if name.split(".")[0] in HEAVY)


@pytest.fixture(scope="module")
def workdir() -> Iterator[Path]:
    # AF_UNIX paths are limited to 107 bytes: pytest's tmp_path may be longer.
    with tempfile.TemporaryDirectory(prefix="impd-imp-") as tmp:
        yield Path(tmp)


@pytest.fixture(scope="module")
def daemon(workdir: Path) -> Iterator[Path]:
    """A real ``implementd run``; yields its control socket once it has sent READY=1."""
    path_file = workdir / "path.csv"
    path_file.write_text("# datum: 45.7597, 3.1106, 0\nx,y\n0,0\n100,0\n")
    control = workdir / "control.sock"
    config = workdir / "implementd.toml"
    config.write_text(
        f"""
[gnss]
port = "{workdir / "no-receiver"}"
[can]
interface = "virtual"
channel = "cli-imports-{os.getpid()}"
dbc = "{DBC}"
[control]
socket = "{control}"
[path]
file = "{path_file}"
"""
    )
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(workdir / "notify"))
    notify.settimeout(60.0)
    log = (workdir / "daemon.log").open("wb")
    process = subprocess.Popen(
        [sys.executable, "-m", "implementd.cli", "run", "--config", str(config)],
        env={**os.environ, "NOTIFY_SOCKET": str(workdir / "notify")},
        stdin=subprocess.DEVNULL,
        stdout=log,
        stderr=log,
    )
    try:
        while b"READY=1" not in notify.recv(4096).split(b"\n"):
            pass
        yield control
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(10.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        log.close()
        notify.close()
        with contextlib.suppress(OSError):
            os.unlink(workdir / "notify")
    assert process.returncode == 0, (workdir / "daemon.log").read_text()


def test_help_lists_every_subcommand_and_imports_nothing_heavy(workdir: Path) -> None:
    result, modules = run_cli("--help", workdir=workdir)
    assert result.returncode == 0, result.stderr
    for name in ("run", "ctl", "check-config", "record", "gnss", "sim", "demo", "report", "paper"):
        assert name in result.stdout
    assert heavy(modules) == []
    assert "implementd.io.daemon" not in modules


@pytest.mark.parametrize("args", [["ctl", "--help"], ["ctl", "status", "--help"]])
def test_ctl_help_imports_nothing_heavy(args: list[str], workdir: Path) -> None:
    result, modules = run_cli(*args, workdir=workdir)
    assert result.returncode == 0, result.stderr
    assert "--socket" in result.stdout
    assert heavy(modules) == []


def test_ctl_status_without_a_daemon(workdir: Path) -> None:
    absent = workdir / "absent.sock"
    result, modules = run_cli("ctl", "--socket", str(absent), "status", workdir=workdir)
    assert result.returncode == 2
    assert result.stderr == (
        f"implementd ctl: no daemon socket at {absent} (is implementd running?)\n"
    )
    assert heavy(modules) == []


@pytest.mark.parametrize(
    ("args", "code", "expected"),
    [
        (["status"], 0, "mode       standby"),
        (["--json", "status"], 0, '"mode": "standby"'),
        (["law", "classical"], 0, "law: backstepping -> classical"),
        (["gains", "--k-y", "0.25"], 0, "k_y 0.25"),  # 0.3: below the damping margin at Ts -2.5
        (["geometry", "--ts", "-2.0", "--ty", "-0.4"], 0, "Ts -2.00 m, Ty -0.40 m"),
        (["geometry", "list"], 0, "active: custom"),
        (["engage"], 1, "implementd ctl: refused"),
    ],
)
def test_ctl_against_a_running_daemon(
    daemon: Path, workdir: Path, args: list[str], code: int, expected: str
) -> None:
    result, modules = run_cli("ctl", "--socket", str(daemon), *args, workdir=workdir)
    assert result.returncode == code, result.stderr
    assert expected in (result.stdout if code == 0 else result.stderr)
    assert heavy(modules) == []


def test_gnss_decode_imports_nothing_heavy(workdir: Path) -> None:
    result, modules = run_cli("gnss", "decode", str(RTK_LOG), workdir=workdir)
    assert result.returncode == 0, result.stderr
    records = [json.loads(line) for line in result.stdout.splitlines()]
    assert records[-1]["type"] == "summary"
    assert sum(record["type"] == "fix" for record in records) > 100
    assert heavy(modules) == []


def test_record_choices_are_the_record_points() -> None:
    # cli/record.py spells them out so that registering it does not import numpy.
    assert tuple(point.value for point in RecordPoint) == POINT_CHOICES
    assert POINT_CHOICES[0] == RecordPoint.REAR_AXLE.value
