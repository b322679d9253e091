#!/usr/bin/env python3
"""End-to-end latency, loop timing, CPU and memory of the running daemon.

The physical floor is the serial wire time of a GGA + HDT pair (about 8 ms at 115200 baud) and
of a CAN frame (about 0.25 ms at 500 kbit/s); this measures what the daemon adds to it.

Set-up (one run per control rate and variant, see ``--variants``):

- **this process** runs the real :class:`implementd.io.daemon.Daemon` (its asyncio loop, GNSS
  reader, CAN Notifier, control loop, control socket, JSON logging to a file) from an ordinary
  configuration, on a 300 m straight path, engaged, backstepping law, the paper's implement;
- its CAN is python-can's ``virtual`` bus (in-process only: this machine has no SocketCAN),
  fed by the simulator's vehicle side (``implementd.sim.peer.VehicleSide``) in its **own
  thread** (STEER_ANGLE_SENSOR 100 Hz, VEHICLE_SPEED 50 Hz, ECU_STATUS 20 Hz, absolute
  deadlines; it also drains the daemon's frames and checks them as the ECU would); its CPU
  time is measured per thread and subtracted;
- a **writer process** (this script, ``--role writer``; SCHED_FIFO priority 30, above the
  daemon, standing in for the receiver's own hardware) owns the pseudo-terminal's master side
  and writes GGA then HDT (the vehicle side's ``implementd.sim.peer.epoch_sentences``, one
  ``os.write`` each) at 20 Hz for a vehicle driving the path at 1 m/s; it stamps
  ``time.monotonic()`` (CLOCK_MONOTONIC is system-wide) just before and just after each
  ``os.write``; the stamps go back over its stdout pipe at the end, never inside the
  sentences. Latencies count from the stamp before the write (the last byte leaves during it;
  the daemon may wake and read before the writer takes its second stamp), so they include the
  write system call;
- a **load process** keeps one core busy: ``implementd sim config/scenarios/paper-field.toml``
  (the offline simulator, CPU-bound, about 4 s a run) in a shell loop, pinned to the last CPU
  with ``sched_setaffinity`` (``--load none`` to run without it).

Measured, over ``--duration`` s after ``--warmup`` s (READY and engaged by then):

- decode latency per sentence: writer's stamp -> ``received_at`` (the daemon's ``os.read``)
  -> ``Connection.on_gnss_event`` entered -> returned (the fix is in the estimator, available
  to the next tick); the daemon side wraps the connection's ``on_gnss_event`` (which its
  ``on_gnss_bytes`` calls for each decoded sentence) from outside; sentences are matched by the
  GGA's UTC time field and, for HDT, by order;
- tick lateness (tick start - deadline) and tick work (deadline -> STEER_CMD handed to the
  bus, and CTRL_STATUS when due), exactly what ``daemon.stats`` records, read in
  ``daemon.on_tick`` for every tick (``LoopStats`` keeps only the last 4096);
- CPU: the process's user+system time minus the generator thread's, per cent of one core over
  the window; also the main (event loop) thread and python-can's Notifier thread alone;
- peak RSS: ``getrusage(RUSAGE_SELF).ru_maxrss`` (whole process, generator included).

``--variants`` lists the daemon set-ups to compare, run in turn for each rate so that they meet
the machine's load alike: the event loop's selector, ``epoll`` (asyncio's default on Linux,
whose timeout has 1 ms resolution, rounded up), ``select`` (``selectors.SelectSelector``:
microsecond timeouts) or ``uvloop`` (libuv's loop, if installed: ``pip install uvloop``; its
timers have 1 ms resolution); the scheduling policy, ``other`` or ``fifo`` (SCHED_FIFO,
priority 20, set on this process before the daemon's threads start); ``/freeze``:
``gc.collect(); gc.freeze()`` once the daemon is built. ``--baseline`` adds, before each, a run
without the daemon: the same deadline loop doing nothing and a bare reader of the same pty,
i.e. what the platform alone gives. ``--hold-ticks N`` is an experiment, not a measurement of
the daemon: once it is engaged, the connection's tick runs every Nth period only and the others
hand back its last engaged snapshot without transitions (whose set-point goes out again;
CTRL_STATUS only with the real ticks), which shows what the rest of each wake-up costs with a
nearly free tick. Prints one table per run and the machine context (load
average at start and end of each run, how busy all CPUs were over the window, hypervisor steal).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import importlib
import json
import math
import os
import platform
import resource
import selectors
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import Any

import numpy as np

ROOT = FsPath(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

DATUM_LLH = (45.7597, 3.1106, 400.0)
SPEED = 1.0  # m/s along the path (east)
START_X = 10.0  # m, O's abscissa at the writer's t = 0
LATERAL = 0.5  # m, O left of the path: the implement (Ty = -0.5 m) is on it
ANTENNA = (0.6, 0.0, 1.5)
FIFO_PRIORITY = 20  # as the commented CPUSchedulingPriority= in systemd/implementd.service
WRITER_PRIORITY = 30  # the NMEA writer, standing in for the receiver's own hardware clock


def load_average() -> str:
    a, b, c = os.getloadavg()
    return f"{a:.2f} {b:.2f} {c:.2f}"


def machine_context() -> str:
    return (
        f"python {platform.python_version()}, {os.cpu_count()} cores "
        f"({platform.machine()}), load average {load_average()}"
    )


def percentiles(values: list[float] | np.ndarray, scale: float = 1e3) -> dict[str, float]:
    a = np.asarray(values, dtype=float) * scale
    if a.size == 0:
        return {"n": 0, "p50": math.nan, "p99": math.nan, "p999": math.nan, "max": math.nan}
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "p999": float(np.percentile(a, 99.9)),
        "max": float(a.max()),
    }


# -- writer process ------------------------------------------------------------------------------


def writer_main(args: argparse.Namespace) -> int:
    """Write GGA + HDT to the pty master ``args.fd`` at ``args.gnss_rate`` Hz; stamps on stdout."""
    from implementd.core.estimation import LeverArm, antenna_from_rear_axle
    from implementd.core.geodesy import Datum
    from implementd.sim.peer import epoch_sentences

    # The receiver is another device with its own clock: real-time above the daemon, so that
    # nothing on this machine delays its writes or comes between a write and its stamps.
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(WRITER_PRIORITY))
    except PermissionError:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    datum = Datum(*DATUM_LLH)
    arm = LeverArm(*ANTENNA)
    fd = args.fd
    period = 1.0 / args.gnss_rate
    t0 = args.t0
    end = t0 + args.duration
    utc0 = math.fmod(time.time(), 86400.0)
    # (kind, utc or index, monotonic just before and just after the write)
    stamps: list[tuple[str, float, float, float]] = []
    k = 0
    while True:
        deadline = t0 + k * period
        if deadline >= end:
            break
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        t = deadline - t0
        east, north = antenna_from_rear_axle(pose_at(t), arm)
        utc = round(math.fmod(utc0 + t, 86400.0), 2)
        # The vehicle side's epoch (sim.peer), written line by line to stamp each sentence.
        epoch = epoch_sentences(east, north, arm.z, 0.0, datum=datum, utc_seconds=utc)
        gga, hdt = epoch.splitlines(keepends=True)
        before = time.monotonic()
        os.write(fd, gga)
        stamps.append(("GGA", utc, before, time.monotonic()))
        before = time.monotonic()
        os.write(fd, hdt)
        stamps.append(("HDT", float(k), before, time.monotonic()))
        k += 1
    json.dump(stamps, sys.stdout)
    sys.stdout.flush()
    return 0


def pose_at(t: float) -> Any:
    """O's pose (Pose2D) at the writer's time ``t``: east-bound along the path at SPEED."""
    from implementd.core.estimation import Pose2D

    return Pose2D(START_X + SPEED * t, LATERAL, 0.0)


# -- CAN vehicle-frame generator (a thread of the daemon's process) -------------------------------


class FrameGenerator(threading.Thread):
    """The vehicle side's frames (sim.peer: encoder 100 Hz, speed 50 Hz, ECU status 20 Hz) on a
    virtual bus, absolute deadlines; the daemon's frames go back to it (its ECU checks them)."""

    def __init__(self, channel: str, dbc: FsPath) -> None:
        super().__init__(name="bench-frame-generator", daemon=True)
        import can

        from implementd.core.estimation import LeverArm
        from implementd.core.geodesy import Datum
        from implementd.io.dbc_file import load_protocol
        from implementd.sim.peer import PeerSettings, VehicleSide

        settings = PeerSettings(datum=Datum(*DATUM_LLH), antenna=LeverArm(*ANTENNA))
        self.side = VehicleSide(load_protocol(dbc), settings)
        self.side.pause_gnss(True)  # the writer process is the receiver
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.stop_event = threading.Event()
        self.sent = 0
        self.drained = 0
        self.late_max = 0.0
        self.recording = False  # late_max only counts while set (the measured window)

    def run(self) -> None:
        period = 0.01
        start = time.monotonic()
        k = 0
        side = self.side
        while not self.stop_event.is_set():
            t = k * period
            for frame in side.step(t, pose_at(t), steering_angle=0.0, speed=SPEED).messages:
                self.bus.send(frame, timeout=0.0)
                self.sent += 1
            while (msg := self.bus.recv(0.0)) is not None:  # the daemon's STEER_CMD / CTRL_STATUS
                side.on_frame(msg, time.monotonic())
                self.drained += 1
            k += 1
            deadline = start + k * period
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif self.recording:
                self.late_max = max(self.late_max, -delay)

    def close(self) -> None:
        self.stop_event.set()
        self.join(2.0)
        self.bus.shutdown()


def thread_cpu(thread: threading.Thread | None) -> float:
    if thread is None or thread.ident is None or not thread.is_alive():
        return math.nan
    try:
        return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))
    except OSError:
        return math.nan


def proc_stat() -> tuple[float, float, float]:
    """(busy, steal, total) clock ticks of all CPUs since boot, from /proc/stat."""
    with open("/proc/stat", encoding="ascii") as f:
        fields = [float(v) for v in f.readline().split()[1:9]]
    idle, iowait, steal = fields[3], fields[4], fields[7]
    total = sum(fields)
    return total - idle - iowait - steal, steal, total


def process_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


# -- one run ------------------------------------------------------------------------------------


@dataclass
class RunResult:
    rate: float
    selector: str
    load: str
    load_start: str
    load_end: str
    lateness: list[float] = field(default_factory=list)
    work: list[float] = field(default_factory=list)
    modes: dict[str, int] = field(default_factory=dict)
    overruns: int = 0
    decode: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    unmatched: dict[str, int] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)
    rss_peak_mb: float = math.nan
    rss_start_mb: float = math.nan
    faults: set[str] = field(default_factory=set)
    generator_late_max: float = 0.0
    setpoints_rejected: int = 0  # STEER_CMD frames the vehicle side's ECU refused
    nmea_rejected: dict[str, int] = field(default_factory=dict)
    window: float = 0.0
    sched: str = "other"
    freeze: bool = False
    core_tick: list[float] = field(default_factory=list)  # Connection.tick alone, s
    can_send: list[float] = field(default_factory=list)  # CanLink.send of STEER_CMD alone, s
    gc_pauses: list[tuple[int, float]] = field(default_factory=list)  # (generation, s)
    writer_preempted: dict[str, int] = field(default_factory=dict)  # read before 2nd stamp


def write_config(workdir: FsPath, rate: float, gnss_rate: float, channel: str) -> FsPath:
    from implementd.core.geodesy import Datum
    from implementd.core.path import Path
    from implementd.sim.demo import write_path_csv

    xs = np.arange(0.0, 300.0 + 1e-9, 0.1)
    datum = Datum(*DATUM_LLH)
    path = Path.from_enu(np.column_stack([xs, np.zeros_like(xs)]), smoothing_length=0.0)
    path_file = workdir / "path.csv"
    write_path_csv(path, path_file, datum)
    sock_dir = FsPath(tempfile.mkdtemp(prefix="impd-bench-"))
    file = workdir / "implementd.toml"
    file.write_text(
        f"""# bench_latency: the robot's defaults except the rates, the ports and the path
[gnss]
port = "{workdir / "gnss-tty"}"
rate = {gnss_rate}
receiver_latency = 0.0
[can]
interface = "virtual"
channel = "{channel}"
dbc = "{ROOT / "dbc" / "implementd.dbc"}"
[vehicle]
antenna = [{ANTENNA[0]}, {ANTENNA[1]}, {ANTENNA[2]}]
[control]
rate = {rate}
law = "backstepping"
socket = "{sock_dir / "control.sock"}"
[implement]
ts = -2.5
ty = -0.5
name = "rear-weeder"
[path]
file = "{path_file}"
spacing = 0.1
smoothing_length = 0.0
""",
        encoding="utf-8",
    )
    return file


def start_load(kind: str) -> subprocess.Popen[bytes] | None:
    if kind == "none":
        return None
    implementd = FsPath(sys.executable).with_name("implementd")
    scenario = ROOT / "config" / "scenarios" / "paper-field.toml"
    proc = subprocess.Popen(
        ["sh", "-c", f'while :; do "{implementd}" sim "{scenario}" >/dev/null; done'],
        start_new_session=True,
        stdin=subprocess.DEVNULL,
    )
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) > 1:
        # Children of the shell inherit its affinity: the load stays on the last core.
        os.sched_setaffinity(proc.pid, {cpus[-1]})
    return proc


def stop_load(proc: subprocess.Popen[bytes] | None) -> None:
    if proc is None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)  # its own session: only what it started
    proc.wait(5.0)


def configure_logging(file: FsPath) -> Any:
    """The daemon's JSON logging at info (as under systemd), to a file instead of journald."""
    import logging

    import structlog

    handle = open(file, "w", encoding="utf-8")  # noqa: SIM115 - closed by the caller
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.StackInfoRenderer(),
            structlog.processors.format_exc_info,
            structlog.processors.JSONRenderer(),
        ],
        wrapper_class=structlog.make_filtering_bound_logger(logging.INFO),
        logger_factory=structlog.PrintLoggerFactory(file=handle),
        cache_logger_on_first_use=False,
    )
    return handle


async def run_daemon(
    args: argparse.Namespace,
    rate: float,
    selector: str,
    sched: str,
    freeze: bool,
    workdir: FsPath,
) -> RunResult:
    from implementd.core.supervisor import Mode
    from implementd.formats.config import load_config
    from implementd.io.daemon import Daemon
    from implementd.protocol.can import MessageKind
    from implementd.protocol.nmea import GgaFix, HeadingReading

    channel = f"bench-{os.getpid()}-{rate:g}-{selector}-{sched}-{int(time.monotonic())}"
    config = load_config(write_config(workdir, rate, args.gnss_rate, channel))
    result = RunResult(rate, selector, args.load, load_average(), "", sched=sched, freeze=freeze)

    # The pty: this process keeps the slave open (as a receiver's driver would exist whether or
    # not the daemon reads it); the writer process gets the master.
    master, slave = os.openpty()
    tty.setraw(slave)
    link = FsPath(config.gnss.port)
    with contextlib.suppress(FileNotFoundError):
        link.unlink()
    os.symlink(os.ttyname(slave), link)

    daemon = Daemon(config)
    if freeze:
        # What a daemon could do once its configuration, DBC and path are loaded: move every
        # object alive now out of the collector's reach, so no full collection walks them.
        gc.collect()
        gc.freeze()
    arrivals: dict[str, list[tuple[float, float, float, float | None]]] = {"GGA": [], "HDT": []}
    inner = daemon.core.on_gnss_event  # each event the framer decoded from a chunk

    def on_event(event: Any) -> None:
        entered = time.monotonic()
        inner(event)
        done = time.monotonic()
        if isinstance(event, GgaFix):
            arrivals["GGA"].append((event.received_at, entered, done, event.utc_seconds))
        elif isinstance(event, HeadingReading):
            arrivals["HDT"].append((event.received_at, entered, done, None))

    daemon.core.on_gnss_event = on_event  # type: ignore[method-assign]

    # The two pieces of a tick's work, timed from outside by shadowing the bound methods on
    # the instances (the control loop looks them up on each call).
    perf = time.perf_counter
    core_tick = daemon.core.tick
    can_send = daemon.can.send
    protocol = daemon.protocol
    if protocol is None:  # write_config() sets up a DBC vehicle
        raise RuntimeError("bench_latency: the daemon has no DBC protocol")
    setpoint_id = protocol.frame_id(MessageKind.STEER_CMD)

    hold = args.hold_ticks
    held: list[Any] = []  # the last engaged snapshot, with --hold-ticks
    calls = 0

    def timed_tick(now: float) -> Any:
        nonlocal calls
        began = perf()
        calls += 1
        if held and calls % hold:
            output = held[0]
        else:
            output = core_tick(now)
            if hold > 1 and output.mode is Mode.ENGAGED and not output.transitions:
                # Held: its set-point only (a CTRL_STATUS goes out with the real ticks).
                setpoints = tuple(f for f in output.frames if f.arbitration_id == setpoint_id)
                held[:] = [output._replace(frames=setpoints)]
        if recording:
            result.core_tick.append(perf() - began)
        return output

    def timed_send(msg: Any) -> bool:
        began = perf()
        ok = can_send(msg)
        if recording and msg.arbitration_id == setpoint_id:
            result.can_send.append(perf() - began)
        return ok

    daemon.core.tick = timed_tick  # type: ignore[method-assign]
    daemon.can.send = timed_send  # type: ignore[method-assign]

    gc_started: list[float] = []

    def on_gc(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            gc_started[:] = [perf()]
        elif gc_started and recording:
            result.gc_pauses.append((info["generation"], perf() - gc_started[0]))

    gc.callbacks.append(on_gc)

    recording = False
    window: dict[str, float] = {}
    main_thread = threading.main_thread()

    def on_tick(output: Any) -> None:
        if not recording:
            return
        stats = daemon.stats
        result.lateness.append(stats.lateness[-1])
        result.work.append(stats.work[-1])
        mode = output.mode.value
        result.modes[mode] = result.modes.get(mode, 0) + 1
        result.faults.update(f.value for f in output.faults)

    daemon.on_tick(on_tick)

    loop = asyncio.get_running_loop()
    t_daemon = asyncio.create_task(daemon.run())
    for _ in range(200):
        await asyncio.sleep(0.01)
        if daemon.gnss.connected and daemon.can.is_open:
            break
    else:
        raise RuntimeError("the daemon did not open its GNSS port and CAN bus")
    generator = FrameGenerator(channel, config.can.dbc)
    generator.start()
    t0 = time.monotonic() + 0.2
    total = args.warmup + args.duration + 1.0
    writer = spawn_writer(master, t0, total, args.gnss_rate)
    os.close(master)
    try:
        engaged = False
        deadline = loop.time() + args.warmup + 10.0
        while loop.time() < deadline:
            await asyncio.sleep(0.05)
            if daemon.core.mode is Mode.READY and not engaged:
                engaged = bool(daemon.engage()["accepted"])
            if engaged and time.monotonic() >= t0 + args.warmup:
                break
        if not engaged:
            raise RuntimeError(f"the daemon never engaged: {daemon.core.snapshot}")
        result.rss_start_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        notifier_thread = next(
            (t for t in threading.enumerate() if t.name.startswith("_Notifier")), None
        )
        overruns0 = daemon.stats.overruns
        window["wall0"] = time.monotonic()
        window["proc0"] = process_cpu()
        window["gen0"] = thread_cpu(generator)
        window["main0"] = thread_cpu(main_thread)
        window["notifier0"] = thread_cpu(notifier_thread)
        window["busy0"], window["steal0"], window["total0"] = proc_stat()
        recording = generator.recording = True
        await asyncio.sleep(args.duration)
        recording = generator.recording = False
        window["wall1"] = time.monotonic()
        window["proc1"] = process_cpu()
        window["gen1"] = thread_cpu(generator)
        window["main1"] = thread_cpu(main_thread)
        window["notifier1"] = thread_cpu(notifier_thread)
        window["busy1"], window["steal1"], window["total1"] = proc_stat()
        result.overruns = daemon.stats.overruns - overruns0
        result.rss_peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        result.nmea_rejected = {
            k: v for k, v in daemon.core.gnss.stats.items() if k.startswith("rejected.") and v
        }
    finally:
        daemon.stop()
        with contextlib.suppress(Exception):
            await t_daemon
        generator.close()
        out, _ = await loop.run_in_executor(None, writer.communicate)
        gc.callbacks.remove(on_gc)
        if freeze:
            gc.unfreeze()
        os.close(slave)
        with contextlib.suppress(FileNotFoundError):
            link.unlink()
    result.generator_late_max = generator.late_max
    result.setpoints_rejected = generator.side.counts.setpoints_rejected
    result.load_end = load_average()
    wall = window["wall1"] - window["wall0"]
    result.window = wall
    gen = window["gen1"] - window["gen0"]
    proc = window["proc1"] - window["proc0"]
    result.cpu = {
        "process": 100.0 * proc / wall,
        "generator": 100.0 * gen / wall,
        "daemon": 100.0 * (proc - gen) / wall,
        "main": 100.0 * (window["main1"] - window["main0"]) / wall,
        "notifier": 100.0 * (window["notifier1"] - window["notifier0"]) / wall,
    }
    # The whole machine over the window, in % of all its CPUs: how loaded it was.
    ticks = window["total1"] - window["total0"]
    result.cpu["machine_busy"] = 100.0 * (window["busy1"] - window["busy0"]) / ticks
    result.cpu["machine_steal"] = 100.0 * (window["steal1"] - window["steal0"]) / ticks
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        (args.keep / f"daemon-{rate:g}hz-{selector}-{sched}.log").write_bytes(
            (workdir / "daemon.log").read_bytes()
        )

    # Match the writer's stamps with the daemon's arrivals.
    stamps = json.loads(out)
    w0, w1 = window["wall0"], window["wall1"]
    # A sentence's last byte is written during its os.write: between the two stamps. The
    # writer can be preempted by the daemon waking on its data before it takes the second
    # stamp (always so when the daemon is real-time), so latencies are counted from the first
    # stamp: an upper bound that includes the write system call itself.
    gga_written = {utc: (t, after) for kind, utc, t, after in stamps if kind == "GGA"}
    hdt_written = [(t, after) for kind, _, t, after in stamps if kind == "HDT"]
    decode: dict[str, dict[str, list[float]]] = {
        kind: {"read": [], "entered": [], "available": [], "daemon": []} for kind in ("GGA", "HDT")
    }
    matched: dict[str, list[tuple[tuple[float, float, float], tuple[float, float]]]] = {
        "GGA": [],
        "HDT": [],
    }
    unmatched = {"GGA": 0, "HDT": 0}
    for received, entered, done, utc in arrivals["GGA"]:
        written = gga_written.get(round(utc, 2)) if utc is not None else None
        if written is None:
            unmatched["GGA"] += 1
        else:
            matched["GGA"].append(((received, entered, done), written))
    # HDT carry no time: matched by order (the daemon had the port open before the first).
    for (received, entered, done, _), written in zip(arrivals["HDT"], hdt_written, strict=False):
        matched["HDT"].append(((received, entered, done), written))
    preempted = {"GGA": 0, "HDT": 0}
    for kind, pairs in matched.items():
        for (received, entered, done), (before, after) in pairs:
            if not w0 <= before <= w1:
                continue
            decode[kind]["read"].append(received - before)
            decode[kind]["entered"].append(entered - before)
            decode[kind]["available"].append(done - before)
            decode[kind]["daemon"].append(done - received)
            if received < after:
                preempted[kind] += 1
    in_window = {
        "GGA": sum(1 for t, _ in gga_written.values() if w0 <= t <= w1),
        "HDT": sum(1 for t, _ in hdt_written if w0 <= t <= w1),
    }
    for kind in ("GGA", "HDT"):
        unmatched[kind] += in_window[kind] - len(decode[kind]["read"])
    result.writer_preempted = preempted
    result.decode = decode
    result.unmatched = unmatched
    return result


def spawn_writer(master: int, t0: float, duration: float, rate: float) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [
            sys.executable,
            str(FsPath(__file__).resolve()),
            "--role",
            "writer",
            "--fd",
            str(master),
            "--t0",
            repr(t0),
            "--duration",
            repr(duration),
            "--gnss-rate",
            repr(rate),
        ],
        pass_fds=(master,),
        stdout=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
    )


async def run_baseline(
    args: argparse.Namespace, rate: float, selector: str, sched: str
) -> RunResult:
    """No daemon: the daemon's wake-ups and I/O without its work.

    A deadline loop at the same rate (timer callbacks, as the daemon's ticks) that reads the
    vehicle side's CAN frames from the same generator with ``recv(0)`` and sends one frame a
    tick, and a bare reader of the same pty. What the platform (kernel, event loop, Python,
    python-can's virtual bus) gives under the same load, scheduling and selector: the floor
    under the daemon's own figures, CPU included (the generator thread's CPU is subtracted as
    in the daemon's run; the GNSS writer is a child process).
    """
    import can

    result = RunResult(rate, selector, args.load, load_average(), "", sched=sched)
    loop = asyncio.get_running_loop()
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(slave, False)
    reads: list[tuple[float, int]] = []  # (monotonic after os.read, sentences completed)

    def on_readable() -> None:
        try:
            data = os.read(slave, 4096)
        except BlockingIOError:
            return
        reads.append((time.monotonic(), data.count(b"\n")))

    loop.add_reader(slave, on_readable)
    channel = f"bench-baseline-{os.getpid()}-{int(time.monotonic())}"
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    generator = FrameGenerator(channel, ROOT / "dbc" / "implementd.dbc")
    generator.start()
    frame = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
    t0 = time.monotonic() + 0.2
    writer = spawn_writer(master, t0, args.warmup + args.duration + 1.0, args.gnss_rate)
    os.close(master)
    recording = False
    period = 1.0 / rate
    start = loop.time()
    index = 0
    timer: asyncio.TimerHandle | None = None

    def tick() -> None:
        nonlocal index, timer
        deadline = start + index * period
        lateness = loop.time() - deadline
        if lateness > period:
            skipped = math.floor(lateness / period)
            result.overruns += skipped if recording else 0
            index += skipped
        if recording:
            result.lateness.append(max(0.0, lateness))
        while bus.recv(0.0) is not None:
            pass
        bus.send(frame)
        index += 1
        timer = loop.call_at(start + index * period, tick)

    index = 1
    timer = loop.call_at(start + period, tick)
    main_thread = threading.current_thread()
    try:
        await asyncio.sleep(max(0.0, t0 + args.warmup - time.monotonic()))
        w0 = time.monotonic()
        busy0 = proc_stat()
        proc0, gen0, main0 = process_cpu(), thread_cpu(generator), thread_cpu(main_thread)
        recording = True
        await asyncio.sleep(args.duration)
        recording = False
        w1 = time.monotonic()
        busy1 = proc_stat()
        proc1, gen1, main1 = process_cpu(), thread_cpu(generator), thread_cpu(main_thread)
    finally:
        if timer is not None:
            timer.cancel()
        generator.close()
        bus.shutdown()
        out, _ = await loop.run_in_executor(None, writer.communicate)
        loop.remove_reader(slave)
        os.close(slave)
    result.window = w1 - w0
    result.load_end = load_average()
    ticks_total = busy1[2] - busy0[2]
    result.cpu = {
        "machine_busy": 100.0 * (busy1[0] - busy0[0]) / ticks_total,
        "machine_steal": 100.0 * (busy1[1] - busy0[1]) / ticks_total,
        "process": 100.0 * ((proc1 - proc0) - (gen1 - gen0)) / (w1 - w0),
        "loop_thread": 100.0 * (main1 - main0) / (w1 - w0),
    }
    # The k-th completed line read is the k-th sentence written (GGA, HDT, GGA, ...).
    arrivals = [t for t, n in reads for _ in range(n)]
    stamps = json.loads(out)
    decode: dict[str, dict[str, list[float]]] = {"GGA": {"read": []}, "HDT": {"read": []}}
    for (kind, _, before, _), received in zip(stamps, arrivals, strict=False):
        if w0 <= before <= w1:
            decode[kind]["read"].append(received - before)
    result.decode = decode
    return result


def print_baseline(r: RunResult, args: argparse.Namespace) -> None:
    print()
    print(
        f"== baseline, no daemon: a bare deadline loop at {r.rate:g} Hz (the generator's CAN "
        f"frames read, one frame sent a tick) and a bare reader of the pty, selector "
        f"{r.selector}, scheduling {r.sched}, load {r.load}: {r.window:.1f} s; "
        f"load average {r.load_start} -> {r.load_end}"
    )
    print(f"   {'measure (ms)':<44} {'n':>6} {'p50':>7} {'p99':>7} {'p99.9':>7} {'max':>7}")
    rows = [("bare loop lateness: start - deadline", percentiles(r.lateness))]
    rows += [
        (f"bare {kind}: write -> os.read returned", percentiles(r.decode[kind]["read"]))
        for kind in ("GGA", "HDT")
    ]
    for name, p in rows:
        print(
            f"   {name:<44} {p['n']:>6} {p['p50']:>7.3f} {p['p99']:>7.3f} {p['p999']:>7.3f}"
            f" {p['max']:>7.3f}"
        )
    print(
        f"   CPU (% of one core): bare loop {r.cpu['process']:.2f} (event-loop thread "
        f"{r.cpu['loop_thread']:.2f}): the daemon's wake-ups and I/O without its work, the floor "
        "under its figure"
    )
    print(
        f"   machine over the window: {r.cpu['machine_busy']:.0f}% of all {os.cpu_count()} CPUs "
        f"busy, {r.cpu['machine_steal']:.1f}% stolen by the hypervisor"
    )


def set_scheduling(sched: str) -> None:
    """This thread's policy; threads started afterwards (Notifier, generator) inherit it."""
    if sched == "fifo":
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
    else:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def loop_factory(selector: str) -> Any:
    if selector == "select":
        return lambda: asyncio.SelectorEventLoop(selectors.SelectSelector())
    if selector == "uvloop":
        try:  # not a dependency: imported by name so that mypy passes with or without it
            uvloop = importlib.import_module("uvloop")
        except ImportError as err:
            raise SystemExit(
                "bench_latency: the uvloop variant needs uvloop: pip install uvloop"
            ) from err
        return uvloop.new_event_loop
    return asyncio.new_event_loop


def run_once(
    args: argparse.Namespace,
    rate: float,
    selector: str,
    sched: str,
    freeze: bool,
    baseline: bool = False,
) -> RunResult:
    set_scheduling(sched)
    with tempfile.TemporaryDirectory(prefix="bench-latency-") as tmp:
        workdir = FsPath(tmp)
        handle = configure_logging(workdir / "daemon.log")
        try:
            with asyncio.Runner(loop_factory=loop_factory(selector)) as runner:
                if baseline:
                    return runner.run(run_baseline(args, rate, selector, sched))
                return runner.run(run_daemon(args, rate, selector, sched, freeze, workdir))
        finally:
            handle.close()
            set_scheduling("other")


# -- report -------------------------------------------------------------------------------------


def verdict(ok: bool) -> str:
    return "ok" if ok else "MISSED"


def print_result(r: RunResult, args: argparse.Namespace) -> None:
    ticks = len(r.lateness)
    engaged = r.modes.get("engaged", 0)
    print()
    print(
        f"== control {r.rate:g} Hz, GNSS {args.gnss_rate:g} Hz, selector {r.selector}, "
        f"scheduling {r.sched}{', gc frozen' if r.freeze else ''}, load {r.load}: "
        f"{r.window:.1f} s, {ticks} ticks ({engaged} engaged), {r.overruns} overruns; "
        f"load average {r.load_start} -> {r.load_end}"
    )
    print(f"   {'measure (ms)':<44} {'n':>6} {'p50':>7} {'p99':>7} {'p99.9':>7} {'max':>7}  target")
    late = percentiles(r.lateness)
    work = percentiles(r.work)
    compute = percentiles(np.asarray(r.work) - np.asarray(r.lateness))
    rows: list[tuple[str, dict[str, float], str]] = [
        (
            "tick lateness: start - deadline",
            late,
            f"p99 < 1, max < 5: {verdict(late['p99'] < 1.0 and late['max'] < 5.0)}",
        ),
        ("tick work: deadline -> frame to the bus", work, f"p99 < 1: {verdict(work['p99'] < 1.0)}"),
        ("  tick start -> frame(s) handed over", compute, ""),
        ("  Connection.tick alone", percentiles(r.core_tick), ""),
        ("  CanLink.send(STEER_CMD) alone (virtual bus)", percentiles(r.can_send), ""),
    ]
    for kind in ("GGA", "HDT"):
        d = r.decode.get(kind, {})
        avail = percentiles(d.get("available", []))
        rows += [
            (f"{kind} decode: write -> os.read returned", percentiles(d.get("read", [])), ""),
            (f"{kind} decode: -> on_gnss entered", percentiles(d.get("entered", [])), ""),
            (
                f"{kind} decode: -> in the estimator (available)",
                avail,
                f"p99 < 1: {verdict(avail['p99'] < 1.0)}",
            ),
            (f"  {kind} daemon's share: os.read -> available", percentiles(d["daemon"]), ""),
        ]
    for name, p, target in rows:
        print(
            f"   {name:<44} {p['n']:>6} {p['p50']:>7.3f} {p['p99']:>7.3f} {p['p999']:>7.3f}"
            f" {p['max']:>7.3f}  {target}"
        )
    cpu = r.cpu
    print(
        f"   CPU (% of one core): daemon {cpu['daemon']:.2f} "
        f"(process {cpu['process']:.2f} - generator thread {cpu['generator']:.2f}; "
        f"event-loop thread {cpu['main']:.2f}, CAN Notifier thread {cpu['notifier']:.2f})"
        + (
            f"  experiment (--hold-ticks {args.hold_ticks}): no verdict"
            if args.hold_ticks > 1
            else f"  target < 10: {verdict(cpu['daemon'] < 10.0)}"
        )
    )
    print(
        f"   machine over the window: {cpu['machine_busy']:.0f}% of all {os.cpu_count()} CPUs "
        f"busy (this benchmark, its load process and anything else), "
        f"{cpu['machine_steal']:.1f}% stolen by the hypervisor"
    )
    print(
        f"   peak RSS {r.rss_peak_mb:.1f} MB (when engaged {r.rss_start_mb:.1f} MB)"
        f"  target < 150: {verdict(r.rss_peak_mb < 150.0)}"
    )
    if r.gc_pauses:
        by_gen: dict[int, list[float]] = {}
        for gen, pause in r.gc_pauses:
            by_gen.setdefault(gen, []).append(pause)
        print(
            "   GC pauses: "
            + ", ".join(
                f"gen {g}: {len(v)} x, max {1e3 * max(v):.3f} ms" for g, v in sorted(by_gen.items())
            )
        )
    notes = []
    if any(r.unmatched.values()):
        notes.append(f"unmatched sentences {r.unmatched}")
    if any(r.writer_preempted.values()):
        notes.append(f"read before the writer's second stamp {r.writer_preempted}")
    if r.nmea_rejected:
        notes.append(f"NMEA rejected {r.nmea_rejected}")
    if r.faults:
        notes.append(f"faults seen {sorted(r.faults)}")
    if r.generator_late_max > 0.005:
        notes.append(f"generator up to {1e3 * r.generator_late_max:.1f} ms late")
    if r.setpoints_rejected:
        notes.append(f"the ECU rejected {r.setpoints_rejected} STEER_CMD frames")
    if notes:
        print("   notes: " + "; ".join(notes))


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


def parse_variant(text: str) -> tuple[str, str, bool]:
    parts = text.split("/")
    if (
        len(parts) not in (2, 3)
        or parts[0] not in ("epoll", "select", "uvloop")
        or parts[1] not in ("other", "fifo")
        or (len(parts) == 3 and parts[2] != "freeze")
    ):
        raise argparse.ArgumentTypeError(f"expected SELECTOR/SCHED[/freeze], got {text!r}")
    return parts[0], parts[1], len(parts) == 3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--role", choices=("bench", "writer"), default="bench")
    parser.add_argument("--rates", type=float, nargs="+", default=[50.0, 100.0])
    parser.add_argument(
        "--variants",
        nargs="+",
        type=parse_variant,
        default=[parse_variant("epoll/other"), parse_variant("select/fifo/freeze")],
        metavar="SELECTOR/SCHED[/freeze]",
        help="daemon set-ups, run in turn for each rate: selector epoll|select|uvloop, scheduling "
        f"other|fifo (SCHED_FIFO priority {FIFO_PRIORITY}), /freeze: gc.collect(); gc.freeze() "
        "once the daemon is built (default: epoll/other, as shipped, then select/fifo/freeze)",
    )
    parser.add_argument("--duration", type=float, default=60.0, help="s measured per run")
    parser.add_argument("--warmup", type=float, default=4.0, help="s before measuring")
    parser.add_argument("--gnss-rate", type=float, default=20.0)
    parser.add_argument("--load", choices=("sim", "none"), default="sim")
    parser.add_argument("--json", type=FsPath, help="also write the raw results here")
    parser.add_argument(
        "--baseline",
        action="store_true",
        help="also run, per configuration, a bare deadline loop and pty reader without daemon",
    )
    parser.add_argument(
        "--switch-interval",
        type=float,
        help="sys.setswitchinterval() for this process (s; Python's default is 0.005)",
    )
    parser.add_argument("--keep", type=FsPath, help="copy each run's daemon log to this directory")
    parser.add_argument(
        "--hold-ticks",
        type=positive_int,
        default=1,
        metavar="N",
        help="experiment: once engaged, run the connection's tick every Nth period only and hand "
        "back its last snapshot in between (default 1: every tick real)",
    )
    # writer role
    parser.add_argument("--fd", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--t0", type=float, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "writer":
        return writer_main(args)

    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
    print("bench_latency:", machine_context())
    print(
        f"daemon in this process (pid {os.getpid()}), GNSS writer in a child process, "
        f"load: {'implementd sim paper-field in a loop, pinned to the last CPU' if args.load == 'sim' else 'none'}"  # noqa: E501
        f"; GIL switch interval {1e3 * sys.getswitchinterval():g} ms"
    )
    results = []
    load = start_load(args.load)
    try:
        time.sleep(1.0 if load is not None else 0.0)
        # Variants interleaved within each rate, so that they meet the machine's load alike.
        for rate in args.rates:
            for selector, sched, freeze in args.variants:
                if args.baseline:
                    print_baseline(run_once(args, rate, selector, sched, False, True), args)
                r = run_once(args, rate, selector, sched, freeze)
                print_result(r, args)
                results.append(r)
    finally:
        stop_load(load)
    print()
    print("end:", machine_context())
    if args.json is not None:
        raw = [
            {
                "rate": r.rate,
                "selector": r.selector,
                "sched": r.sched,
                "gc_freeze": r.freeze,
                "load": r.load,
                "load_average": [r.load_start, r.load_end],
                "lateness_ms": percentiles(r.lateness),
                "work_ms": percentiles(r.work),
                "core_tick_ms": percentiles(r.core_tick),
                "can_send_ms": percentiles(r.can_send),
                "gc_pauses": r.gc_pauses,
                "decode_ms": {
                    k: {s: percentiles(v) for s, v in d.items()} for k, d in r.decode.items()
                },
                "cpu_percent": r.cpu,
                "rss_peak_mb": r.rss_peak_mb,
                "overruns": r.overruns,
                "modes": r.modes,
            }
            for r in results
        ]
        args.json.write_text(json.dumps(raw, indent=2), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
