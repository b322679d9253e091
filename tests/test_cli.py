"""Tests for implementd.cli through main([...]) in-process, and the installed console script."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from functools import reduce
from pathlib import Path

import numpy as np
import pytest

from implementd.cli import main
from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import LawName
from implementd.formats.telemetry import TELEMETRY_HEADER, read_telemetry
from implementd.sim.offline import SIM_EXTRA_HEADER, error_stats, simulate, tool_errors
from implementd.sim.scenario import Run, load_scenario

HEADER_LINE = ",".join((*TELEMETRY_HEADER, *SIM_EXTRA_HEADER))  # sim --out: truth + law columns


REPO = Path(__file__).resolve().parents[1]
RTK_LOG = REPO / "tests" / "data" / "captures" / "nmea" / "gpsd" / "nmea-rtk.log"

SCENARIO = """
name = "cli-short"
description = "20 m straight at 2 m/s"

[path]
spacing = 0.05
smoothing_length = 0.0

[[path.segments]]
name = "L1"
kind = "straight"
length = 20.0

[sensors]
position_noise = 0.01
heading_noise_deg = 0.05
encoder_noise_deg = 0.02
speed_noise = 0.0
seed = 3

[control]
speed = 2.0

[start]
s = 3.0
tool_offset = 0.3

[[runs]]
law = "backstepping"

[[runs]]
law = "classical"
"""


@pytest.fixture
def scenario_file(tmp_path: Path) -> Path:
    file = tmp_path / "short.toml"
    file.write_text(SCENARIO, encoding="utf-8")
    return file


def run_main(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# ---- sim ----------------------------------------------------------------------------------------


def test_sim_prints_the_table_and_writes_one_csv_per_run(
    scenario_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "runs" / "tele.csv"
    code, stdout, stderr = run_main(["sim", str(scenario_file), "--out", str(out)], capsys)
    # classical regulates O onto the line, so y_T goes to Ty = -0.5 m: past the daemon's
    # max_tool_error (0.5 m) the supervisor disengages, and the run FAILs (exit 1)
    assert code == 1
    assert stderr == ""
    lines = stdout.splitlines()
    assert lines[0] == "scenario cli-short: 20 m straight at 2 m/s"
    assert lines[1].split() == ["law", "Ts", "Ty", "median", "p95", "max", "end", "hold-ticks"]
    assert lines[-2].startswith("|y_T| in metres")
    assert lines[-1] == "FAIL: 1 of 2 runs (judged as the daemon would)"

    scenario = load_scenario(scenario_file)
    for run in scenario.runs:
        result = simulate(scenario, run)  # deterministic: the same numbers as the CLI's
        stats = error_stats(tool_errors(result))
        row = next(line for line in lines if line.startswith(f"{run.law.value} "))
        fields = row.split()
        assert fields[:3] == [run.law.value, "-2.50", "-0.50"]
        assert [float(v) for v in fields[3:6]] == pytest.approx(
            [stats.median, stats.p95, stats.max], abs=5e-4
        )
        assert fields[6] == ("ok" if run.law is LawName.BACKSTEPPING else "FAIL")
        assert result.passed is (run.law is LawName.BACKSTEPPING)
        assert int(fields[7]) == result.cannot_command_ticks

        file = out.with_name(f"tele-{run.law.value}-ts-2.50-ty-0.50.csv")
        assert f"  telemetry: {file}" in lines
        text = file.read_text(encoding="utf-8").splitlines()
        assert text[0] == HEADER_LINE
        assert len(text) == 1 + len(result.rows)
        meta = json.loads(file.with_name(file.name + ".meta.json").read_text(encoding="utf-8"))
        assert meta == json.loads(json.dumps(result.meta))
        assert meta["law"] == run.law.value
        assert meta["scenario"] == "cli-short"
        assert meta["seed"] == 3
        telemetry = read_telemetry(file)
        assert telemetry.name == result.label
        assert np.allclose(
            telemetry.columns["tool_err"], tool_errors(result), atol=1e-5, equal_nan=True
        )
    assert sorted(p.name for p in out.parent.iterdir()) == sorted(
        [
            "tele-backstepping-ts-2.50-ty-0.50.csv",
            "tele-backstepping-ts-2.50-ty-0.50.csv.meta.json",
            "tele-classical-ts-2.50-ty-0.50.csv",
            "tele-classical-ts-2.50-ty-0.50.csv.meta.json",
        ]
    )


def test_sim_one_law_with_overrides_writes_the_named_file(
    scenario_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "one.csv"
    args = ["sim", str(scenario_file), "--law", "desired-deviation", "--ts", "1.0"]
    args += ["--ty", "0.25", "--seed", "11", "--out", str(out)]
    code, stdout, _ = run_main(args, capsys)
    assert code == 0
    rows = [line for line in stdout.splitlines() if line.startswith("desired-deviation ")]
    assert len(rows) == 1
    assert rows[0].split()[1:3] == ["+1.00", "+0.25"]
    assert out.read_text(encoding="utf-8").splitlines()[0] == HEADER_LINE
    meta = json.loads((tmp_path / "one.csv.meta.json").read_text(encoding="utf-8"))
    assert (meta["law"], meta["ts"], meta["ty"], meta["seed"]) == (
        "desired-deviation",
        1.0,
        0.25,
        11,
    )
    assert meta["implement"] == "cli"
    # the same run, simulated directly
    scenario = load_scenario(scenario_file)
    seeded = replace(scenario, sensors=replace(scenario.sensors, seed=11))
    result = simulate(seeded, Run(LawName.DESIRED_DEVIATION, ImplementGeometry(1.0, 0.25, "cli")))
    assert len(out.read_text(encoding="utf-8").splitlines()) == 1 + len(result.rows)


def test_sim_unknown_law_is_an_argparse_error(
    scenario_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as excinfo:
        main(["sim", str(scenario_file), "--law", "pid"])
    assert excinfo.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


TIGHT_ARC = (
    '\n[[path.segments]]\nname = "C1"\nkind = "arc"\nradius = 2.4\nangle_deg = 90.0\n'
    '\n[[path.segments]]\nname = "L2"\nkind = "straight"\nlength = 8.0\n'
)


def test_sim_refuses_an_unstable_setting_before_running(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The issue's case: k_y 1.0 with Ts -2.5 m ran and printed ok at a median |y_T| of 2.29 m."""
    file = tmp_path / "unstable.toml"
    file.write_text(SCENARIO.replace("speed = 2.0", "speed = 2.0\nk_y = 1.0"), encoding="utf-8")
    code, stdout, stderr = run_main(["sim", str(file)], capsys)
    assert code == 2
    assert stdout == ""
    assert stderr.count("\n") == 1
    assert stderr.startswith(
        "implementd: error: control.k_y: k_y 1 with Ts -2.5 m: unstable, backstepping needs "
        "k_y < 0.40 /m"
    )
    assert "(run backstepping with Ts -2.50 m, Ty -0.50 m)" in stderr


def test_sim_checks_overridden_runs_as_the_daemon_would(
    scenario_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, stdout, stderr = run_main(
        ["sim", str(scenario_file), "--law", "backstepping", "--ts", "-5"], capsys
    )
    assert code == 2
    assert stdout == ""
    assert "k_y 0.21 with Ts -5 m: unstable, backstepping needs k_y < 0.20 /m" in stderr
    # the classical family's loop does not contain Ts: the same implement runs (and is judged:
    # T starts behind the path's start and swings past the daemon's 0.5 m, exit 1)
    code, stdout, _ = run_main(
        ["sim", str(scenario_file), "--law", "classical", "--ts", "-5"], capsys
    )
    assert code == 1
    row = next(line for line in stdout.splitlines() if line.startswith("classical "))
    assert row.split()[6] == "FAIL"


def test_sim_uses_the_daemons_h5_policy(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The issue's tight path (radius 2.4 m < the rear weeder's reach 2.55 m): the daemon and the
    simulator disagreed and neither said which radius, where."""
    file = tmp_path / "tight.toml"
    file.write_text(SCENARIO.split("[[runs]]")[0] + TIGHT_ARC, encoding="utf-8")
    code, stdout, stderr = run_main(["sim", str(file), "--law", "desired-deviation"], capsys)
    assert code == 2
    assert stdout == ""
    assert stderr.count("\n") == 1
    found = re.search(
        r"path: law desired-deviation needs H5: H5 violated for implement 'rear-weeder': "
        r"sqrt\(Ts\^2 \+ Ty\^2\) = 2\.550 m >= smallest path radius 1/\|c\| = ([0-9.]+) m at "
        r"s = ([0-9.]+) m: desired-deviation, backstepping, predictive, mpc cannot run",
        stderr,
    )
    assert found is not None, stderr
    assert float(found[1]) == pytest.approx(2.4, rel=0.02)
    assert 20.0 <= float(found[2]) <= 20.0 + 2.4 * math.pi / 2
    # the scenario file itself is refused the same way (its default run is backstepping)
    code, _, stderr = run_main(["sim", str(file)], capsys)
    assert code == 2
    assert "law backstepping needs H5" in stderr
    for law in ("classical", "line-shift"):  # they regulate O: H5 is not theirs
        code, stdout, stderr = run_main(["sim", str(file), "--law", law], capsys)
        # run, not refused; judged as the daemon would, T swings out past 0.5 m in the turn
        assert code == 1, stderr
        row = next(line for line in stdout.splitlines() if line.startswith(f"{law} "))
        assert row.split()[6] == "FAIL"
        assert "tool_deviation" in stdout


def test_sim_refusal_names_every_reason_not_only_the_first(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Backstepping with Ts -12 m on the R 8 m S-curve is unstable (k_y 0.21 > 1/12) and
    violates H5 (reach 12.01 m > 8 m): the refusal said only the first."""
    scenario = REPO / "config" / "scenarios" / "s-curve-r8.toml"
    argv = ["sim", str(scenario), "--ts", "-12", "--law", "backstepping"]
    code, stdout, stderr = run_main(argv, capsys)
    assert (code, stdout) == (2, "")
    assert stderr.count("\n") == 1
    line = stderr.rstrip("\n")
    assert line.startswith(
        "implementd: error: control.k_y: k_y 0.21 with Ts -12 m: unstable, backstepping needs "
        "k_y < 0.08 /m"
    )
    assert "; path: law backstepping needs H5: H5 violated for implement 'cli': " in line
    assert "sqrt(Ts^2 + Ty^2) = 12.010 m >= smallest path radius 1/|c| = 8.009 m" in line
    assert line.endswith("(run backstepping with Ts -12.00 m, Ty -0.50 m)")
    # one reason, one named: desired-deviation's loop does not contain Ts (stable), H5 fails
    code, stdout, stderr = run_main(
        ["sim", str(scenario), "--ts", "-9", "--law", "desired-deviation"], capsys
    )
    assert (code, stdout) == (2, "")
    assert stderr.startswith("implementd: error: path: law desired-deviation needs H5")
    assert "control." not in stderr


# ---- bad input: one line, exit 2, no traceback --------------------------------------------------


@pytest.mark.parametrize(
    ("change", "key"),
    [
        (("speed = 2.0", 'speed = "fast"'), "control.speed"),
        (("speed = 2.0", "speed = 2.0\nsped = 1.0"), "control.sped"),
        (("length = 20.0", "length = -20.0"), "path.segments[0].length"),
        (('law = "classical"', 'law = "pid"'), "runs[1].law"),
        (("tool_offset = 0.3", "tool_offset = 0.3\nlateral_offset = 0.1"), "start.lateral_offset"),
    ],
)
def test_bad_scenario_exits_2_with_one_line_naming_the_key(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    change: tuple[str, str],
    key: str,
) -> None:
    file = tmp_path / "bad.toml"
    file.write_text(SCENARIO.replace(*change, 1), encoding="utf-8")
    code, stdout, stderr = run_main(["sim", str(file)], capsys)
    assert code == 2
    assert stdout == ""
    assert stderr.count("\n") == 1
    assert stderr.startswith(f"implementd: error: {key}: ")
    assert "Traceback" not in stderr


@pytest.mark.parametrize("content", [None, b"[path\n", b'name = "\xff"\n'])
def test_missing_or_unreadable_scenario_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes | None
) -> None:
    file = tmp_path / "scenario.toml"
    if content is not None:
        file.write_bytes(content)
    code, _, stderr = run_main(["sim", str(file)], capsys)
    assert code == 2
    assert stderr.count("\n") == 1
    assert stderr.startswith(f"implementd: error: {file}: ")


# ---- report -------------------------------------------------------------------------------------


def test_report_writes_the_figures(
    scenario_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "tele.csv"
    assert (
        main(["sim", str(scenario_file), "--out", str(out)]) == 1
    )  # classical FAILs (y_T -> Ty), the CSVs are written all the same
    front = tmp_path / "front.csv"
    assert (
        main(
            ["sim", str(scenario_file), "--law", "backstepping", "--ts", "1.0", "--out", str(front)]
        )
        == 0
    )
    capsys.readouterr()
    files = [str(p) for p in sorted(tmp_path.glob("tele-*.csv"))] + [str(front)]
    figures = tmp_path / "figures"
    code, stdout, _ = run_main(["report", *files, "-o", str(figures)], capsys)
    assert code == 0
    names = ["tool_error_vs_s.png", "tool_error_by_law.png", "tool_error_vs_ts.png"]
    assert stdout.splitlines() == [str(figures / name) for name in names]
    for name in names:
        assert (figures / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_on_a_bad_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n", encoding="utf-8")
    code, _, stderr = run_main(["report", str(bad), "-o", str(tmp_path / "f")], capsys)
    assert code == 2
    assert stderr.startswith("implementd: error: ")
    assert str(bad) in stderr
    assert stderr.count("\n") == 1


# ---- gnss decode --------------------------------------------------------------------------------


def _checksum_ok(sentence: str) -> bool:
    body, _, given = sentence.strip().lstrip("$").partition("*")
    return reduce(lambda acc, ch: acc ^ ord(ch), body, 0) == int(given, 16)


def test_gnss_decode_a_corpus_log(capsys: pytest.CaptureFixture[str]) -> None:
    code, stdout, stderr = run_main(["gnss", "decode", str(RTK_LOG)], capsys)
    assert code == 0
    assert stderr == ""
    records = [json.loads(line) for line in stdout.splitlines()]
    fixes = [r for r in records if r["type"] == "fix"]
    summary = records[-1]
    assert summary["type"] == "summary"
    assert summary["file"] == str(RTK_LOG)
    # independent count: GGA sentences in the log whose checksum is right
    lines = RTK_LOG.read_text(encoding="ascii", errors="replace").splitlines()
    gga = [line for line in lines if line.startswith("$") and line[3:6] == "GGA"]
    good = [line for line in gga if _checksum_ok(line)]
    assert len(fixes) == summary["accepted"]["GGA"] == len(good)
    assert summary["comments"] == sum(line.startswith("#") for line in lines)
    # the first fix, converted by hand from ddmm.mmmm
    fields = good[0].split(",")
    lat = int(fields[2][:2]) + float(fields[2][2:]) / 60.0
    lon = -(int(fields[4][:3]) + float(fields[4][3:]) / 60.0)
    assert fixes[0]["lat"] == pytest.approx(lat, abs=1e-12)
    assert fixes[0]["lon"] == pytest.approx(lon, abs=1e-12)
    assert fixes[0]["quality"] == int(fields[6])
    assert {fix["quality"] for fix in fixes} >= {4}  # the log holds RTK-fixed epochs


def test_gnss_decode_missing_file_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, stderr = run_main(["gnss", "decode", str(tmp_path / "none.log")], capsys)
    assert code == 2
    assert "none.log" in stderr


# ---- paper --------------------------------------------------------------------------------------


def test_paper_on_small_scenarios(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "scenarios"
    folder.mkdir()
    arcs = (
        '\n[[path.segments]]\nname = "C1"\nkind = "arc"\nradius = 8.0\nangle_deg = 90.0\n'
        '\n[[path.segments]]\nname = "L2"\nkind = "straight"\nlength = 8.0\n'
    )
    runs = "".join(f'\n[[runs]]\nlaw = "{law.value}"\n' for law in LawName)
    base = SCENARIO.split("[[runs]]")[0]
    field = base.replace('name = "cli-short"', 'name = "tiny-field"') + arcs + runs
    (folder / "paper-field.toml").write_text(field, encoding="utf-8")
    conv = base.replace("tool_offset = 0.3", "tool_offset = 1.0") + runs
    (folder / "convergence.toml").write_text(conv, encoding="utf-8")
    sweep = base + arcs + "\n[sweep]\nts = [-1.0, 0.0, 1.0]\n"
    (folder / "ts-sweep.toml").write_text(sweep, encoding="utf-8")

    out = tmp_path / "paper"
    code, stdout, stderr = run_main(
        ["paper", "--scenarios", str(folder), "--out", str(out), "--strict"], capsys
    )
    assert code == (1 if "[FAIL]" in stdout else 0)
    assert "The paper's claims, checked:" in stdout
    assert stdout.rstrip().endswith(f"telemetry and figures in {out}/")
    assert "running tiny-field: classical" in stderr
    for law in LawName:
        assert (out / "field" / f"{law.value}-ts-2.50.csv").is_file()
        assert (out / "convergence" / f"{law.value}-ts-2.50.csv").is_file()
    assert (out / "ts-sweep" / "backstepping-ts+1.00.csv").is_file()
    assert (out / "ts-sweep" / "figures" / "tool_error_vs_ts.png").is_file()
    assert (out / "field" / "figures" / "tool_error_by_law.png").is_file()


# ---- the installed console script ---------------------------------------------------------------


def _console_script() -> str:
    beside = Path(sys.executable).with_name("implementd")
    found = str(beside) if beside.is_file() else shutil.which("implementd")
    if found is None:
        pytest.skip("the implementd console script is not installed")
    return found


def test_console_script_sim(scenario_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "script.csv"
    done = subprocess.run(
        [_console_script(), "sim", str(scenario_file), "--law", "backstepping", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("scenario cli-short: ")
    assert out.read_text(encoding="utf-8").splitlines()[0] == HEADER_LINE
    assert json.loads((tmp_path / "script.csv.meta.json").read_text())["law"] == "backstepping"


def test_console_script_bad_scenario(tmp_path: Path) -> None:
    file = tmp_path / "bad.toml"
    file.write_text(SCENARIO.replace("speed = 2.0", "speed = 99.0"), encoding="utf-8")
    done = subprocess.run(
        [_console_script(), "sim", str(file)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 2
    assert done.stdout == ""
    assert done.stderr.splitlines() == [
        "implementd: error: control.speed: must be in [0.05, 15] (m/s), got 99"
    ]


# ---- the parser ---------------------------------------------------------------------------------


def test_every_subcommand_is_listed_in_order_and_runs_its_modules_handler(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from implementd.cli import SUBCOMMANDS, build_parser

    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    listing = "{" + ",".join(command.name for command in SUBCOMMANDS) + "}"
    assert listing == "{run,ctl,check-config,record,gnss,sim,demo,report,audit,paper}"
    usage = capsys.readouterr().out
    assert listing in usage
    words = " ".join(usage.split())  # argparse wraps the help lines to the terminal
    for command in SUBCOMMANDS:
        assert f" {command.name} {command.help} " in words
    parser = build_parser()
    gnss = parser.parse_args(["gnss", "decode", "x.log"])
    assert gnss.handler.__module__ == "implementd.cli.gnss"
    assert parser.parse_args(["check-config", "x.toml"]).handler.__module__ == (
        "implementd.cli.check_config"
    )
