"""The benchmark scripts still run against this tree.

Their figures are not judged here (docs/performance.md keeps them with their commands); what is
checked is that each section asked for runs to its end and prints its rows, and that the
experiment knobs refuse nonsense with one line. bench_startup's path row stopped with "no
module provides load_path" after ``load_path`` moved to ``implementd.io.files``, and no test
noticed.
"""

from __future__ import annotations

import subprocess
import sys

import pytest
from conftest import REPO

SCRIPTS = REPO / "scripts"


def run_script(name: str, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(SCRIPTS / name), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
        check=False,
    )


def test_bench_startup_times_a_path_load_of_this_tree() -> None:
    done = run_script("bench_startup.py", "--only", "path", "--repeats", "1", "--points", "2000")
    assert done.returncode == 0, done.stderr
    rows = [line for line in done.stdout.splitlines() if line.startswith("load_path, 2000 points")]
    assert len(rows) == 2, done.stdout  # CPU and wall
    cpu_ms = float(rows[0].split()[-2])
    assert cpu_ms > 0.0


def test_bench_latency_refuses_a_hold_of_zero_ticks_in_one_line() -> None:
    done = run_script("bench_latency.py", "--hold-ticks", "0")
    assert done.returncode == 2
    assert "--hold-ticks: expected a whole number >= 1, got '0'" in done.stderr
    assert "Traceback" not in done.stderr


def test_bench_latency_refuses_an_unknown_selector_in_one_line() -> None:
    done = run_script("bench_latency.py", "--variants", "kqueue/fifo")
    assert done.returncode == 2
    assert "expected SELECTOR/SCHED[/freeze], got 'kqueue/fifo'" in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.slow
def test_bench_core_runs_every_section_to_its_end() -> None:
    # Small batches: the rows' figures mean nothing here, only that each section still runs
    # (the sliding rows stopped at mpc once mpc was a law; small --number ran the parts after
    # a busy wait off the end of their poses).
    done = run_script(
        "bench_core.py", "--number", "20", "--repeats", "2", "--paced", "20", timeout=300.0
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "Connection.tick / sum of its parts" in done.stdout
    assert "compute_command_sliding backstepping" in done.stdout
    assert "mpc (one solve, warm)" in done.stdout


@pytest.mark.slow
def test_bench_latency_measures_the_daemon_and_its_floor() -> None:
    done = run_script(
        "bench_latency.py",
        *("--rates", "100", "--variants", "select/other", "--load", "none"),
        *("--duration", "1", "--warmup", "0.5", "--baseline", "--hold-ticks", "10"),
        timeout=300.0,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "bare loop" in done.stdout
    assert "== control 100 Hz" in done.stdout
    assert "experiment (--hold-ticks 10): no verdict" in done.stdout
    assert "target < 10" not in done.stdout  # no verdict over a run with held ticks


@pytest.mark.slow
def test_bench_path_load_runs_the_shipped_effect_variant() -> None:
    done = run_script(
        "bench_path_load.py",
        "--points",
        "20000",
        "--variants",
        "effect",
        "--baseline",
        "1",
        timeout=300.0,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    # That set-points keep going during a load is tests/test_path_load_live.py's to prove; here,
    # only that the benchmark still runs and prints its rows.
    assert "variant effect:" in done.stdout
    assert "load     set-points" in done.stdout
