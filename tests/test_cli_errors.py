"""Bad input at the command line (issue 10, items 5 and 8), each through the real entry point.

Every error is one line on stderr and exit 2, never a traceback; a closed pipe ends a command
quietly (141); outputs are checked before a run starts and never overwritten without --force;
what was accepted without a word (empty reports, oversized paths, offline-ignored options) is
refused or warned about. In-process tests call ``implementd.cli.main(argv)`` with capsys;
the pipe tests run ``python -m implementd.cli`` with a pipe whose reader is already closed.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from test_cli import SCENARIO
from test_control import World, write_csv_path
from test_ctl import LiveDaemon

from implementd.cli import EXIT_BROKEN_PIPE, main
from implementd.cli.progress import progress
from implementd.formats.telemetry import TELEMETRY_HEADER, read_telemetry
from implementd.io.files import load_path

REPO = Path(__file__).resolve().parents[1]
DBC = REPO / "dbc" / "implementd.dbc"
RTK_LOG = REPO / "tests" / "data" / "captures" / "nmea" / "gpsd" / "nmea-rtk.log"
HEADER_LINE = ",".join(TELEMETRY_HEADER)


CONFIG = """\
[gnss]
port = "/dev/null"
[can]
interface = "virtual"
channel = "unused"
dbc = "{dbc}"
[control]
socket = ""
{extra}
"""


def run_main(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def one_error_line(err: str) -> str:
    """The single stderr line of a refused command (no traceback, no second line)."""
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def scenario_file(tmp_path: Path) -> Path:
    # the daemon set up for the classical run (T at |Ty| = 0.5 m by design): these tests are
    # about outputs, not verdicts, so every run passes (test_cli's own file FAILs classical)
    file = tmp_path / "short.toml"
    file.write_text(SCENARIO + "\n[supervisor]\nmax_tool_error = 1.0\n", encoding="utf-8")
    return file


def write_config(tmp_path: Path, extra: str = "") -> Path:
    file = tmp_path / "implementd.toml"
    file.write_text(CONFIG.format(dbc=DBC, extra=extra), encoding="utf-8")
    return file


def telemetry_text(rows: list[str]) -> str:
    return HEADER_LINE + "\n" + "".join(row + "\n" for row in rows)


def telemetry_row(t: float, tool_err: str = "0.10000") -> str:
    s = 4.0 + t
    return f"{t:.4f},{s:.4f},L1,{s:.4f},0.5,0,0.5,0,0,{tool_err},0.01,0.01,1.0"


# ---- sim: outputs -----------------------------------------------------------------------------


def test_sim_out_names_carry_ty_and_an_existing_file_is_not_overwritten(
    scenario_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "runs" / "tele.csv"
    for ty in ("0.5", "-0.5"):
        code, _, err = run_main(["sim", str(scenario_file), "--ty", ty, "--out", str(out)], capsys)
        assert (code, err) == (0, "")
    names = sorted(p.name for p in out.parent.glob("*.csv"))
    assert names == [
        "tele-backstepping-ts-2.50-ty+0.50.csv",
        "tele-backstepping-ts-2.50-ty-0.50.csv",
        "tele-classical-ts-2.50-ty+0.50.csv",
        "tele-classical-ts-2.50-ty-0.50.csv",
    ]
    kept = (out.parent / names[0]).read_bytes()
    # the same runs again: refused before anything runs, the files untouched
    code, stdout, err = run_main(
        ["sim", str(scenario_file), "--ty", "0.5", "--out", str(out)], capsys
    )
    assert code == 2
    assert stdout == ""
    assert one_error_line(err) == (
        f"implementd: error: {out.parent / names[0]}: exists (use --force to overwrite)"
    )
    assert (out.parent / names[0]).read_bytes() == kept
    code, _, _ = run_main(
        ["sim", str(scenario_file), "--ty", "0.5", "--out", str(out), "--force"], capsys
    )
    assert code == 0


def test_sim_out_names_carry_a_seed_given_on_the_command_line(
    scenario_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "tele.csv"
    for seed in ("1", "2"):
        code, _, err = run_main(
            ["sim", str(scenario_file), "--seed", seed, "--out", str(out)], capsys
        )
        assert (code, err) == (0, "")
    files = sorted(tmp_path.glob("tele-backstepping-*.csv"))
    assert [f.name for f in files] == [
        "tele-backstepping-ts-2.50-ty-0.50-seed1.csv",
        "tele-backstepping-ts-2.50-ty-0.50-seed2.csv",
    ]
    assert [read_telemetry(f).meta["seed"] for f in files] == [1, 2]


def test_sim_out_naming_a_directory_fails_before_the_run(
    scenario_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "results"
    folder.mkdir()
    for extra in ([], ["--law", "classical"]):
        code, stdout, err = run_main(
            ["sim", str(scenario_file), *extra, "--out", str(folder)], capsys
        )
        assert code == 2
        assert stdout == ""  # nothing ran
        assert "is a directory" in one_error_line(err)
    below_a_file = tmp_path / "plain"
    below_a_file.write_text("x", encoding="utf-8")
    code, stdout, err = run_main(
        ["sim", str(scenario_file), "--law", "classical", "--out", str(below_a_file / "t.csv")],
        capsys,
    )
    assert (code, stdout) == (2, "")
    assert one_error_line(err) == (
        f"implementd: error: {below_a_file}: cannot be the directory of the telemetry file: it "
        "is a file, not a directory"
    )


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--seed", "-1"], "--seed must be in [0, 4294967295], got -1"),
        (["--speed", "0"], "--speed must be in [0.05, 15] m/s, got 0.0"),
        (["--speed", "nan"], "--speed must be in [0.05, 15] m/s, got nan"),
        (["--duration", "-5"], "--duration applies to --live only"),
        (["--live", "--duration", "-5"], "--duration must be > 0 s, got -5.0"),
        (["--ts", "inf"], "--ts must be a finite number, got inf"),
        (["--law", "optimal", "--speed", "1"], "--speed does not apply to --law optimal"),
    ],
)
def test_sim_options_are_checked_not_ignored(
    scenario_file: Path, argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, stdout, err = run_main(["sim", str(scenario_file), *argv], capsys)
    assert (code, stdout) == (2, "")
    assert one_error_line(err).startswith(f"implementd: error: {message}")


def test_sim_speed_applies_offline(
    scenario_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "fast.csv"
    argv = ["sim", str(scenario_file), "--law", "backstepping", "--speed", "3", "--out", str(out)]
    code, _, _ = run_main(argv, capsys)
    assert code == 0
    speeds = read_telemetry(out).columns["v"]
    assert float(speeds[-1]) == pytest.approx(3.0, abs=0.1)  # the scenario says 2 m/s


def test_sim_reports_progress_on_a_run_that_takes_a_while(
    scenario_file: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("IMPLEMENTD_PROGRESS_AFTER", "0")  # "a while" is now
    code, _, err = run_main(["sim", str(scenario_file), "--law", "classical"], capsys)
    assert code == 0
    assert "  running classical Ts -2.50 m: " in err
    assert "  running classical Ts -2.50 m: done in " in err


def test_progress_prints_nothing_for_quick_work_and_lines_for_slow_work(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import io

    quick = io.StringIO()
    with progress("quick", stream=quick):
        pass
    assert quick.getvalue() == ""
    monkeypatch.setenv("IMPLEMENTD_PROGRESS_AFTER", "0.05")
    slow = io.StringIO()
    with progress("slow", stream=slow):
        time.sleep(0.3)
    lines = slow.getvalue().splitlines()
    assert lines[0].startswith("  slow: ")
    assert lines[0].endswith(" s ...")
    assert lines[-1].startswith("  slow: done in ")


# ---- report -----------------------------------------------------------------------------------


def test_report_output_that_is_a_file_or_below_one_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "t.csv"
    data.write_text(telemetry_text([telemetry_row(0.0), telemetry_row(0.1)]), encoding="utf-8")
    for target, problem in (
        (data, f"{data}: cannot be the figure directory: it is a file, not a directory"),
        (data / "sub", f"{data / 'sub'}: cannot be the figure directory: {data} is a file"),
        # sysfs makes no directory, not even for root: an unwritable place whoever runs this
        (Path("/sys/implementd-figures"), "/sys/implementd-figures: cannot write the figure "),
    ):
        code, stdout, err = run_main(["report", str(data), "-o", str(target)], capsys)
        assert (code, stdout) == (2, "")
        assert one_error_line(err).startswith(f"implementd: error: {problem}")


@pytest.mark.parametrize(
    ("rows", "problem"),
    [
        ([], "no data rows (only the header): nothing to draw"),
        (
            [telemetry_row(0.0, ""), telemetry_row(0.1, "nan")],
            "no row with a finite s and y_T (tool_err) among 2: nothing to draw",
        ),
    ],
    ids=["header-only", "all-nan"],
)
def test_report_with_nothing_to_draw_is_refused(
    rows: list[str], problem: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "empty.csv"
    data.write_text(telemetry_text(rows), encoding="utf-8")
    code, stdout, err = run_main(["report", str(data), "-o", str(tmp_path / "fig")], capsys)
    assert (code, stdout) == (2, "")
    assert one_error_line(err) == f"implementd: error: {data}: {problem}"
    assert not list((tmp_path / "fig").glob("*.png"))


def test_report_warns_about_the_rows_it_leaves_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rows = [telemetry_row(0.1 * i) for i in range(10)]
    rows[3] = telemetry_row(0.3, "inf")
    data = tmp_path / "some-inf.csv"
    data.write_text(telemetry_text(rows) + rows[0][:12], encoding="utf-8")  # cut-short last line
    code, stdout, err = run_main(["report", str(data), "-o", str(tmp_path / "fig")], capsys)
    assert code == 0
    assert "tool_error_vs_s.png" in stdout
    assert err.splitlines() == [
        f"implementd report: warning: {data}: 1 row(s) with an infinite value (first on line "
        "5) left out of the figures",
        f"implementd report: warning: {data}: the last line is cut short (no newline at its "
        "end): left out",
    ]


def test_rows_with_an_infinite_s_are_left_out_of_the_segment_shading_too(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The warning said "left out of the figures", but such a row still ended its segment's
    shaded span at s = inf (numpy's RuntimeWarnings from matplotlib's transforms on stderr)."""
    rows = [telemetry_row(0.1 * i) for i in range(10)]
    rows += [telemetry_row(0.1 * i).replace(",L1,", ",C1,") for i in range(10, 20)]
    rows[9] = rows[9].replace(f",{4.0 + 0.9:.4f},L1,", ",inf,L1,", 1)  # L1's last row
    data = tmp_path / "inf-s.csv"
    data.write_text(telemetry_text(rows), encoding="utf-8")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        code, stdout, err = run_main(["report", str(data), "-o", str(tmp_path / "fig")], capsys)
    assert code == 0
    assert "tool_error_vs_s.png" in stdout
    assert err.splitlines() == [
        f"implementd report: warning: {data}: 1 row(s) with an infinite value (first on line "
        "11) left out of the figures"
    ]


# ---- ctl --------------------------------------------------------------------------------------


@pytest.fixture
def serve() -> Iterator[Callable[[World], LiveDaemon]]:
    """``serve(world)``: the world's control handler on a real socket (short path under /tmp,
    Unix socket paths are short); every daemon stopped and its directory removed afterwards."""
    started: list[tuple[LiveDaemon, Path]] = []

    def start(world: World) -> LiveDaemon:
        folder = Path(tempfile.mkdtemp(prefix="icle", dir="/tmp"))
        started.append((LiveDaemon(world, folder / "c.sock"), folder))
        return started[-1][0]

    yield start
    for live, folder in started:
        live.stop()
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture
def standby_daemon(tmp_path: Path, serve: Callable[[World], LiveDaemon]) -> LiveDaemon:
    world = World(tmp_path)
    world.core.tick(0.0)  # nothing heard yet: standby, engage refused with many reasons
    return serve(world)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["geometry", "--ts", "nan", "--ty", "0"],
            "geometry: --ts must be a finite number, got nan",
        ),
        (
            ["geometry", "--ts", "inf", "--ty", "0"],
            "geometry: --ts must be a finite number, got inf",
        ),
        (["geometry", "--ts", "1", "--ty=-inf"], "geometry: --ty must be a finite number"),
        (["gains", "--k-y", "nan"], "gains: --k-y must be a finite number, got nan"),
        (["gains", "--kd", "inf"], "gains: --kd must be a finite number, got inf"),
        (["path", ""], "path: the file name is empty"),
    ],
)
def test_ctl_non_finite_numbers_are_usage_errors_before_anything_is_sent(
    standby_daemon: LiveDaemon, argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    before = standby_daemon.world.core.settings
    code, stdout, err = run_main(["ctl", "--socket", str(standby_daemon.path), *argv], capsys)
    assert (code, stdout) == (2, "")
    assert one_error_line(err).startswith(f"implementd ctl: {message}")
    assert standby_daemon.world.core.settings == before


def test_ctl_path_reports_progress_while_the_daemon_loads(
    tmp_path: Path,
    serve: Callable[[World], LiveDaemon],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    world = World(tmp_path, lateral=0.2).ready()
    world.loader = lambda name: load_path(name, smoothing_length=0.0)
    live = serve(world)
    xs = np.linspace(0.0, 60.0, 121)
    write_csv_path(tmp_path / "row.csv", xs, np.zeros_like(xs))
    monkeypatch.setenv("IMPLEMENTD_PROGRESS_AFTER", "0")  # the load "takes a while"
    code, stdout, err = run_main(
        ["ctl", "--socket", str(live.path), "path", str(tmp_path / "row.csv")], capsys
    )
    assert code == 0, err
    assert "path: row (60.0 m, max |c| 0.0000 1/m)" in stdout.splitlines()  # after the log lines
    assert f"  the daemon is loading {tmp_path / 'row.csv'}: " in err


def test_ctl_engage_refusal_lists_each_reason_once(
    standby_daemon: LiveDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    code, stdout, err = run_main(["ctl", "--socket", str(standby_daemon.path), "engage"], capsys)
    assert (code, stdout) == (1, "")
    lines = err.splitlines()
    assert lines[0] == "implementd ctl: refused: engage refused in mode standby"
    reasons = [line[4:] for line in lines[1:]]
    assert all(line.startswith("  - ") for line in lines[1:])
    assert "gnss_stale: GNSS position missing or older than its period plus the late margin" in (
        reasons
    )
    for reason in reasons:
        assert err.count(reason) == 1, reason


def test_ctl_json_rejection_goes_to_stdout_only(
    standby_daemon: LiveDaemon, capsys: pytest.CaptureFixture[str]
) -> None:
    code, stdout, err = run_main(
        ["ctl", "--socket", str(standby_daemon.path), "--json", "engage"], capsys
    )
    assert (code, err) == (1, "")
    reply = json.loads(stdout)
    assert reply["error"]["code"] == "refused"
    assert "gnss_stale" in reply["error"]["details"]["faults"]


def test_ctl_json_with_no_daemon_prints_one_json_error_on_stdout(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "none.sock"
    code, stdout, err = run_main(["ctl", "--socket", str(missing), "--json", "status"], capsys)
    assert (code, err) == (2, "")
    assert stdout.count("\n") == 1
    assert json.loads(stdout) == {
        "id": None,
        "ok": False,
        "cmd": "status",
        "error": {
            "code": "unreachable",
            "message": f"no daemon socket at {missing} (is implementd running?)",
        },
    }
    # a socket file nobody listens on (a daemon that died): refused, the same shape
    dead = tmp_path / "dead.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.bind(str(dead))
    code, stdout, err = run_main(["ctl", "--json", "--socket", str(dead), "engage"], capsys)
    assert (code, err) == (2, "")
    reply = json.loads(stdout)
    assert (reply["ok"], reply["cmd"], reply["error"]["code"]) == (False, "engage", "unreachable")
    assert reply["error"]["message"].startswith(f"connection refused on {dead}")
    # without --json: the one text line on stderr, as before
    code, stdout, err = run_main(["ctl", "--socket", str(missing), "status"], capsys)
    assert (code, stdout) == (2, "")
    assert one_error_line(err) == (
        f"implementd ctl: no daemon socket at {missing} (is implementd running?)"
    )


# ---- closed pipes -----------------------------------------------------------------------------


def run_into_closed_pipe(argv: list[str]) -> subprocess.CompletedProcess[bytes]:
    """``python -m implementd.cli ARGV`` with stdout a pipe whose reader has gone (``| head``
    after it read what it wanted)."""
    reader, writer = os.pipe()
    os.close(reader)
    try:
        return subprocess.run(
            [sys.executable, "-m", "implementd.cli", *argv],
            stdout=writer,
            stderr=subprocess.PIPE,
            timeout=120,
            check=False,
            cwd=REPO,
        )
    finally:
        os.close(writer)


def test_ctl_status_into_a_closed_pipe_exits_quietly(standby_daemon: LiveDaemon) -> None:
    done = run_into_closed_pipe(["ctl", "--socket", str(standby_daemon.path), "status"])
    assert done.stderr == b""
    assert done.returncode == EXIT_BROKEN_PIPE


def test_gnss_decode_into_a_closed_pipe_exits_quietly() -> None:
    done = run_into_closed_pipe(["gnss", "decode", str(RTK_LOG)])
    assert done.stderr == b""  # not "cannot read ...: Broken pipe"
    assert done.returncode == EXIT_BROKEN_PIPE


# ---- gnss decode: UTF-16 ----------------------------------------------------------------------


def test_gnss_decode_of_utf16_text_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = RTK_LOG.read_bytes().decode("ascii")
    file = tmp_path / "utf16.nmea"
    file.write_bytes(text.encode("utf-16"))
    code, stdout, err = run_main(["gnss", "decode", str(file)], capsys)
    assert code == 0
    summary = json.loads(stdout.splitlines()[-1])
    lines = text.count("$")
    assert summary["rejected"]["MALFORMED"] == lines
    assert summary["nul_after_dollar"] == lines
    assert one_error_line(err) == (
        f"implementd gnss decode: {file}: nothing decoded and {lines} line(s) rejected "
        "MALFORMED with a NUL after '$': it looks like UTF-16 text, but NMEA is ASCII; convert "
        "it, e.g. iconv -f UTF-16 -t ASCII"
    )
    # big-endian the same; an ASCII capture gets no hint
    file.write_bytes(text.encode("utf-16-be"))
    code, _, err = run_main(["gnss", "decode", str(file)], capsys)
    assert code == 0
    assert "looks like UTF-16" in one_error_line(err)
    code, _, err = run_main(["gnss", "decode", str(RTK_LOG)], capsys)
    assert (code, err) == (0, "")


@pytest.mark.parametrize("encoding", ["utf-32", "utf-32-le", "utf-32-be"])
def test_gnss_decode_of_utf32_text_names_utf32(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], encoding: str
) -> None:
    """The hint named UTF-16, whose iconv gives garbage for a UTF-32 file."""
    text = RTK_LOG.read_bytes().decode("ascii")
    file = tmp_path / "utf32.nmea"
    file.write_bytes(text.encode(encoding))
    code, _, err = run_main(["gnss", "decode", str(file)], capsys)
    assert code == 0
    assert one_error_line(err).endswith(
        "it looks like UTF-32 text, but NMEA is ASCII; convert it, e.g. iconv -f UTF-32 -t ASCII"
    )


# ---- paths and configuration ------------------------------------------------------------------


def check_config(
    tmp_path: Path, extra: str, capsys: pytest.CaptureFixture[str]
) -> tuple[int, dict[str, str], str]:
    """check-config on CONFIG + extra: (exit status, {check name: "STATUS message"}, stderr)."""
    code, stdout, err = run_main(["check-config", str(write_config(tmp_path, extra))], capsys)
    checks = {}
    for line in stdout.splitlines()[:-1]:
        name, _, message = line[6:].partition("  ")
        checks[name.strip()] = f"{line[:5].strip()} {message.strip()}"
    return code, checks, err


@pytest.mark.parametrize(
    ("table", "hint"),
    [
        ("path", "leave the key out to start without a path"),
        ("telemetry", "leave the key out to write no telemetry"),
    ],
)
@pytest.mark.parametrize("name", ['""', '"  "'])
def test_an_empty_file_key_is_a_config_error_not_a_directory(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], table: str, hint: str, name: str
) -> None:
    code, stdout, err = run_main(
        ["check-config", str(write_config(tmp_path, f"[{table}]\nfile = {name}"))], capsys
    )
    assert (code, stdout) == (2, "")
    assert one_error_line(err) == f"implementd: error: {table}.file: is empty: {hint}"


def start_daemon_expecting_a_refusal(config: Path) -> tuple[int | None, str]:
    """``implementd run --config`` in a child process: (exit status, its one stderr line), or
    (None, what it logged) when it started instead of refusing (stopped after 5 s)."""
    child = subprocess.Popen(
        [sys.executable, "-m", "implementd.cli", "run", "--config", str(config)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        cwd=REPO,
    )
    try:
        # a refusal comes after the imports (seconds on a loaded machine); a daemon that started
        # logs daemon_started, then runs until stopped
        _, err = child.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=30)
        return None, err.decode(errors="replace")
    text = err.decode(errors="replace")
    return child.returncode, one_error_line(text)


def test_an_empty_telemetry_file_key_is_a_config_error_not_the_config_directory(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``file = ""`` resolved to the configuration's own directory: check-config FAILed it as
    "is a directory", and ``implementd run`` rotated that directory away (renamed it
    ``<dir>.1``) to write its telemetry in its place."""
    config = write_config(tmp_path, '[telemetry]\nfile = ""')
    expected = (
        "implementd: error: telemetry.file: is empty: leave the key out to write no telemetry"
    )
    code, stdout, err = run_main(["check-config", str(config)], capsys)
    assert (code, stdout) == (2, "")
    assert one_error_line(err) == expected
    assert start_daemon_expecting_a_refusal(config) == (2, expected)
    assert config.exists()
    assert not tmp_path.with_name(tmp_path.name + ".1").exists()


@pytest.mark.parametrize(
    ("output", "other"),
    [
        ("telemetry", "path.file"),
        ("telemetry", "the configuration file"),
        ("telemetry", "state.file"),
        ("state", "path.file"),
        ("state", "can.dbc"),
    ],
)
def test_an_output_naming_a_file_the_daemon_reads_is_a_config_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], output: str, other: str
) -> None:
    """telemetry.file = path.file was OK for check-config, and the daemon's first start renamed
    the path file to path.csv.1 and wrote its telemetry in its place."""
    config = tmp_path / "implementd.toml"
    path = tmp_path / "path.csv"
    path.write_text("# datum: 48.0, 7.0, 0\nx,y\n0,0\n50,0\n", encoding="utf-8")
    named = {
        "path.file": path,
        "the configuration file": config,
        "state.file": tmp_path / "state.json",
        "can.dbc": DBC,
    }[other]
    extra = f'[path]\nfile = "{path}"\n[{output}]\nfile = "{named}"\n'
    if other == "state.file":
        extra += f'[state]\nfile = "{named}"\n'
    assert write_config(tmp_path, extra) == config
    before = path.read_bytes()
    code, stdout, err = run_main(["check-config", str(config)], capsys)
    assert (code, stdout) == (2, "")
    assert one_error_line(err) == (
        f"implementd: error: {output}.file: {named}: is also {other}: the daemon would replace "
        "it with its own"
    )
    assert path.read_bytes() == before


def test_run_refuses_a_telemetry_or_state_file_that_is_a_directory_before_opening_anything(
    tmp_path: Path,
) -> None:
    """The daemon's telemetry rotation renamed such a directory (``<dir>`` -> ``<dir>.1``)."""
    folder = tmp_path / "kept"
    folder.mkdir()
    (folder / "inside").write_text("x", encoding="utf-8")
    for table in ("telemetry", "state"):
        config = write_config(tmp_path, f'[{table}]\nfile = "{folder}"')
        assert start_daemon_expecting_a_refusal(config) == (
            2,
            f"implementd: error: {table}.file: {folder}: is a directory, not a file",
        )
        assert (folder / "inside").read_text(encoding="utf-8") == "x"
        assert not folder.with_name("kept.1").exists()


def test_an_empty_scenario_path_file_is_named_not_taken_for_its_directory(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    file = tmp_path / "empty-path.toml"
    file.write_text('name = "x"\n[path]\nfile = ""\n[[runs]]\nlaw = "classical"\n', "utf-8")
    code, stdout, err = run_main(["sim", str(file)], capsys)
    assert (code, stdout) == (2, "")
    assert one_error_line(err) == "implementd: error: path.file: is empty: name a path file"


def path_check(
    tmp_path: Path, name: str, text: str, keys: str, capsys: pytest.CaptureFixture[str]
) -> tuple[Path, str]:
    """check-config with ``text`` as its path file ``name`` (and more [path] ``keys``): the
    file and the path check's line, which must have failed (exit 1)."""
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    code, checks, _ = check_config(tmp_path, f'[path]\nfile = "{path}"\n{keys}', capsys)
    assert code == 1
    return path, checks["path"]


def test_a_semicolon_csv_gets_a_hint_on_its_data_rows(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = "# datum: 48.0, 7.0, 0\nx,y\n0;0\n10;0\n"
    path, check = path_check(tmp_path, "semi.csv", text, "", capsys)
    assert check == (
        f"FAIL {path}: line 3: field 'x' is not a number: '0;0' (fields are separated by ';': "
        "path CSV files use ',')"
    )


def test_a_tab_separated_path_gets_the_hint_on_its_header_and_its_data_rows(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A TSV file (a spreadsheet's other export) was refused with no word about its separator."""
    hint = "(fields are separated by tabs: path CSV files use ',')"
    path, check = path_check(tmp_path, "tabs.csv", "x\ty\n0\t0\n10\t0\n", "", capsys)
    assert check == f"FAIL {path}: line 1: header 'x\\ty' has neither lat,lon nor x,y {hint}"
    text = "# datum: 48.0, 7.0, 0\nx,y\n0\t0\n10\t0\n"
    path, check = path_check(tmp_path, "tabs.csv", text, "", capsys)
    assert check == f"FAIL {path}: line 3: field 'x' is not a number: '0\\t0' {hint}"


def test_path_bounds_refuse_a_path_too_long_or_with_too_many_points(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # 312 points 1 km apart: 311 km
    text = "# datum: 48.0, 7.0, 0\nx,y\n" + "".join(f"{1000.0 * i},0\n" for i in range(312))
    started = time.monotonic()
    path, check = path_check(tmp_path, "long.csv", text, "spacing = 1.0", capsys)
    assert check == (
        f"FAIL {path}: 311.0 km long along its points, longer than the bound of 100 km "
        "(path.max_length)"
    )
    assert time.monotonic() - started < 30.0  # refused before the smoothing
    _, check = path_check(tmp_path, "long.csv", text, "max_length = 1e6\nmax_points = 100", capsys)
    assert check == (f"FAIL {path}: line 103: more than 100 points, the bound (path.max_points)")


def test_an_ab_line_to_the_antipode_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = "[ab_line]\na = [48.0, 7.0]\nb = [-48.0, -173.0]\n"
    path, check = path_check(tmp_path, "far.toml", text, "", capsys)
    assert check.startswith(f"FAIL {path}: [ab_line] a to b: 20015.")
    assert check.endswith(
        " km long along its points, longer than the bound of 100 km (path.max_length)"
    )
    # within the length bound, a line that far is still not one on a local plane
    text = "[ab_line]\na = [48.0, 7.0]\nb = [0.0, 60.0]\n"
    _, check = path_check(tmp_path, "far.toml", text, "max_length = 1e7", capsys)
    assert "too far apart for a field line" in check


def test_check_config_fails_a_state_file_below_a_regular_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plain = tmp_path / "plain"
    plain.write_text("", encoding="utf-8")
    code, checks, _ = check_config(tmp_path, f'[state]\nfile = "{plain}/state.json"', capsys)
    assert code == 1
    about = {name: line for name, line in checks.items() if f"{plain}/state.json" in line}
    assert about == {
        "state.file": f"FAIL {plain}/state.json: {plain} is a file, not a directory"
    }  # and only there: no WARN "state ... [Errno 20] Not a directory" besides


def test_check_config_fails_a_state_file_that_is_a_directory_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "state-dir"
    folder.mkdir()
    code, checks, _ = check_config(tmp_path, f'[state]\nfile = "{folder}"', capsys)
    assert code == 1
    about = {name: line for name, line in checks.items() if str(folder) in line}
    assert about == {"state.file": f"FAIL {folder}: is a directory, not a file"}
    # and only there: no WARN "state ... cannot be read: [Errno 21] Is a directory" besides


# ---- record -----------------------------------------------------------------------------------


def test_record_into_a_directory_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = write_config(tmp_path)
    folder = tmp_path / "recordings"
    folder.mkdir()
    for force in ([], ["--force"]):
        argv = ["record", str(folder), "--config", str(config), "--port", "/dev/null"]
        code, stdout, err = run_main([*argv, "--duration", "0.2", *force], capsys)
        assert (code, stdout) == (2, "")
        assert one_error_line(err) == (
            f"implementd: error: {folder}: is a directory, not a file (give a file name, e.g. "
            f"{folder / 'out.csv'})"
        )


def test_record_on_a_missing_port_says_at_once_that_it_waits(tmp_path: Path) -> None:
    config = write_config(tmp_path)
    port = tmp_path / "ttyNOPE"
    child = subprocess.Popen(
        [
            *(sys.executable, "-m", "implementd.cli", "record", str(tmp_path / "r.csv")),
            *("--config", str(config), "--port", str(port)),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        assert child.stdout is not None
        first = child.stdout.readline()
        started = time.monotonic()
        second = child.stdout.readline()
        waited = time.monotonic() - started
    finally:
        child.send_signal(signal.SIGINT)
        child.communicate(timeout=30)
    assert first.startswith("recording the rear-axle midpoint O to ")
    assert second == (
        f"  {port} does not exist (yet): waiting for it to appear (receiver unplugged? another "
        "port with --port)\n"
    )
    assert waited < 2.0  # not the first progress line, 5 s later


# ---- paper and demo: outputs checked first ----------------------------------------------------


@pytest.mark.parametrize("command", ["paper", "demo"])
def test_paper_and_demo_check_their_output_before_running(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plain = tmp_path / "plain"
    plain.write_text("", encoding="utf-8")
    started = time.monotonic()
    code, stdout, err = run_main([command, "--out", str(plain / "out")], capsys)
    assert (code, stdout) == (2, "")
    assert f"{plain} is a file, not a directory" in one_error_line(err)
    assert time.monotonic() - started < 10.0


@pytest.mark.slow
def test_demo_writes_its_figure_and_says_where(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "demo"
    scenario = REPO / "config" / "scenarios" / "live-short.toml"
    code, stdout, _ = run_main(["demo", str(scenario), "--speed", "4", "--out", str(out)], capsys)
    figure = out / "figures" / "tool_error_vs_s.png"
    assert f"  figure (y_T against s, live and offline): {figure}" in stdout.splitlines()
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    live, offline = read_telemetry(out / "live.csv"), read_telemetry(out / "offline.csv")
    assert live.name.startswith("live backstepping")
    assert offline.name == "offline simulator"
    assert len(live) > 100
    assert len(offline) > 100
    assert code == 0, stdout


# ---- the demo's install -----------------------------------------------------------------------


FAKE_PYTHON = """#!/usr/bin/env bash
# pip that takes 3 s to install; everything else is the real interpreter
if [ "$1" = "-m" ] && [ "$2" = "pip" ]; then
  case " $* " in *" -e "*) sleep 3 ;; esac
  exit 0
fi
exec {python} "$@"
"""


def test_bootstrap_reports_progress_while_it_installs(tmp_path: Path) -> None:
    (tmp_path / "scripts").mkdir()
    shutil.copy(REPO / "scripts" / "bootstrap", tmp_path / "scripts" / "bootstrap")
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    fake = tmp_path / ".venv" / "bin" / "python"
    fake.parent.mkdir(parents=True)
    fake.write_text(FAKE_PYTHON.format(python=sys.executable), encoding="utf-8")
    fake.chmod(0o755)
    done = subprocess.run(
        ["bash", "scripts/bootstrap"],
        cwd=tmp_path,
        env={**os.environ, "BOOTSTRAP_PROGRESS_INTERVAL": "1"},
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("bootstrap: installing implementd into .venv")
    progress_lines = [line for line in lines if line.startswith("bootstrap: still installing (")]
    assert len(progress_lines) >= 1, done.stdout
    assert lines[-1].startswith("bootstrap: installed in ")
