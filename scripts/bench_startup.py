#!/usr/bin/env python3
"""Start-up cost of the command line and the daemon, in CPU milliseconds.

What is measured (each in a fresh child process, as an operator or systemd starts it):

- a bare interpreter (``python -c pass``, same interpreter and site-packages): the unit;
- ``implementd --help``;
- ``implementd ctl status`` with no daemon (the socket does not exist: exit 2);
- ``implementd gnss decode`` of a two-sentence log;
- ``implementd run`` from exec to ``READY=1`` on a ``NOTIFY_SOCKET`` datagram socket this script
  binds (virtual CAN bus, no GNSS receiver, a 100 m path): wall time, and the child's CPU time
  at that instant read from /proc/PID/stat (10 ms resolution);
- ``load_path`` of a 10^5-point recorded CSV (a 7.5 km meander with 2 cm noise, one point every
  7.5 cm) resampled at 0.1 m and smoothed over 4 m, inside one process after its imports.

The CLI rows give the child's user + system CPU time (``os.wait4``), median and minimum over
``--repeats`` runs, and the ratio of the median to the bare interpreter's median (target for
``ctl status``: <= 10x). The machine is shared: look at the minimum column when it is loaded.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DBC = ROOT / "dbc" / "implementd.dbc"
ENTRY = "import sys; from implementd.cli import main; sys.exit(main())"  # the console script


def machine_context() -> str:
    load = os.getloadavg()
    return (
        f"python {platform.python_version()} ({sys.executable}), {os.cpu_count()} cores, "
        f"{platform.machine()}, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )


def child_cpu(argv: Sequence[str], *, stdin: bytes | None = None) -> float:
    """User + system CPU seconds of one child process run to completion."""
    process = subprocess.Popen(
        argv,
        stdin=subprocess.PIPE if stdin is not None else subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONDONTWRITEBYTECODE": "0"},
    )
    if stdin is not None and process.stdin is not None:
        process.stdin.write(stdin)
        process.stdin.close()
    _, _, usage = os.wait4(process.pid, 0)
    process.returncode = 0  # reaped by wait4
    return usage.ru_utime + usage.ru_stime


def nmea(body: str) -> str:
    checksum = 0
    for char in body.encode("ascii"):
        checksum ^= char
    return f"${body}*{checksum:02X}\r\n"


def cli(*args: str) -> list[str]:
    return [sys.executable, "-c", ENTRY, *args]


def row(label: str, samples: list[float], unit: float | None) -> float:
    median = statistics.median(samples)
    ratio = f"{median / unit:6.1f}x" if unit else "     1x"
    print(f"{label:<44} {median * 1e3:8.0f} {min(samples) * 1e3:8.0f}   {ratio}")
    return median


def bench_cli(repeats: int, workdir: Path) -> None:
    log = workdir / "gnss.nmea"
    log.write_text(
        nmea("GPGGA,120000.00,4545.5820,N,00306.6360,E,4,12,0.8,400.0,M,50.0,M,1.0,0000")
        + nmea("GPHDT,90.0,T")
    )
    cases = {
        "python -c pass (bare interpreter)": [sys.executable, "-c", "pass"],
        "implementd --help": cli("--help"),
        "implementd ctl status (no daemon)": cli(
            "ctl", "--socket", str(workdir / "absent.sock"), "status"
        ),
        "implementd gnss decode FILE": cli("gnss", "decode", str(log)),
    }
    for argv in cases.values():  # warm the page cache and the bytecode cache
        child_cpu(argv)
    print(f"{'child CPU time (user + system), ms':<44} {'median':>8} {'min':>8}   vs bare")
    unit: float | None = None
    for label, argv in cases.items():
        samples = [child_cpu(argv) for _ in range(repeats)]
        median = row(label, samples, unit)
        if unit is None:
            unit = median


def _proc_cpu(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def write_daemon_config(workdir: Path) -> Path:
    path_file = workdir / "path.csv"
    path_file.write_text("# datum: 45.7597, 3.1106, 0\nx,y\n0,0\n100,0\n")
    config = workdir / "implementd.toml"
    config.write_text(
        f"""
[gnss]
port = "{workdir / "no-receiver"}"
[can]
interface = "virtual"
channel = "bench-startup-{os.getpid()}"
dbc = "{DBC}"
[control]
socket = "{workdir / "control.sock"}"
[path]
file = "{path_file}"
"""
    )
    return config


def daemon_to_ready(config: Path, workdir: Path, timeout: float = 60.0) -> tuple[float, float]:
    """(wall seconds, child CPU seconds) from spawning ``implementd run`` to READY=1."""
    address = str(workdir / "notify")
    with contextlib.suppress(FileNotFoundError):
        os.unlink(address)
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(address)
    server.settimeout(timeout)
    env = {**os.environ, "NOTIFY_SOCKET": address}
    env.pop("WATCHDOG_USEC", None)
    env.pop("WATCHDOG_PID", None)
    start = time.perf_counter()
    process = subprocess.Popen(
        cli("run", "--config", str(config), "--log-level", "warning"),
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        while True:
            data = server.recv(4096)
            if b"READY=1" in data.split(b"\n"):
                wall = time.perf_counter() - start
                cpu = _proc_cpu(process.pid)
                break
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(10.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        server.close()
    return wall, cpu


def bench_daemon(repeats: int, workdir: Path) -> None:
    config = write_daemon_config(workdir)
    daemon_to_ready(config, workdir)  # warm-up
    walls, cpus = zip(*(daemon_to_ready(config, workdir) for _ in range(repeats)), strict=True)
    print(
        f"{'implementd run: exec to READY=1, wall':<44} {statistics.median(walls) * 1e3:8.0f} "
        f"{min(walls) * 1e3:8.0f}"
    )
    print(
        f"{'implementd run: exec to READY=1, CPU':<44} {statistics.median(cpus) * 1e3:8.0f} "
        f"{min(cpus) * 1e3:8.0f}"
    )


PATH_BENCH = """
import math, statistics, sys, time
import numpy as np
from {module} import load_path
file, repeats = sys.argv[1], int(sys.argv[2])
cpu, wall = [], []
for _ in range(repeats):
    w, c = time.perf_counter(), time.process_time()
    path = load_path(file, spacing=0.1, smoothing_length=4.0)
    cpu.append(time.process_time() - c)
    wall.append(time.perf_counter() - w)
print(statistics.median(cpu), min(cpu), statistics.median(wall), min(wall), len(path.s))
"""


def write_meander(file: Path, points: int) -> None:
    import numpy as np

    rng = np.random.default_rng(1)
    u = np.arange(points) * 0.075
    x = u
    y = 20.0 * np.sin(u / 40.0)
    x = x + rng.normal(0.0, 0.02, points)
    y = y + rng.normal(0.0, 0.02, points)
    with file.open("w") as out:
        out.write("# datum: 45.7597, 3.1106, 0\nx,y\n")
        out.writelines(f"{a:.4f},{b:.4f}\n" for a, b in zip(x, y, strict=True))


def path_module() -> str:
    for name in ("implementd.io.files", "implementd.formats.paths", "implementd.core.path"):
        with contextlib.suppress(ImportError):
            module = __import__(name, fromlist=["load_path"])
            if hasattr(module, "load_path"):
                return name
    raise SystemExit("bench_startup: no module provides load_path")


def bench_path(repeats: int, workdir: Path, points: int) -> None:
    file = workdir / "meander.csv"
    write_meander(file, points)
    code = PATH_BENCH.format(module=path_module())
    out = subprocess.run(
        [sys.executable, "-c", code, str(file), str(repeats)],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    cpu, cpu_min, wall, wall_min = (float(v) for v in out[:4])
    label = f"load_path, {points} points, smoothed: CPU"
    print(f"{label:<44} {cpu * 1e3:8.0f} {cpu_min * 1e3:8.0f}")
    label = f"load_path, {points} points, smoothed: wall"
    print(f"{label:<44} {wall * 1e3:8.0f} {wall_min * 1e3:8.0f}   ({out[4]} vertices)")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--repeats", type=int, default=7, help="runs per row (default 7)")
    parser.add_argument("--points", type=int, default=100_000, help="path points (default 1e5)")
    parser.add_argument(
        "--only", choices=("cli", "daemon", "path"), action="append", help="run only these parts"
    )
    args = parser.parse_args(argv)
    parts = args.only or ["cli", "daemon", "path"]
    print(machine_context())
    with tempfile.TemporaryDirectory(prefix="impd-bench-") as tmp:
        workdir = Path(tmp)
        if "cli" in parts:
            bench_cli(args.repeats, workdir)
        if "daemon" in parts:
            bench_daemon(args.repeats, workdir)
        if "path" in parts:
            bench_path(args.repeats, workdir, args.points)
    print(machine_context())
    return 0


if __name__ == "__main__":
    sys.exit(main())
