"""Failure behaviour that needs real I/O: the daemon against the live simulator, in real time.

The daemon and :class:`~implementd.sim.live.LiveVehicle` share one event loop (``LiveSession``):
NMEA over a real pseudo-terminal, CAN over python-can's virtual bus. Each test engages, breaks
one thing for real (the serial link, the bus, the encoder, the ECU), and checks what the daemon
commanded tick by tick (its ``on_tick`` record, i.e. the frames it handed to the bus), the time
to the first disabled set-point against its bound, and that it never re-engages by itself.
Bounds are counted in the loop's own ticks (the first disabled set-point within two ticks of the
threshold), not in wall seconds: both ends share one loop on a machine that may be busy, which
stretches ticks, not their order (the core tests, test_reliability_core, keep exact times). For
the same reason every input threshold but the one a test breaks gets a second's tolerance
(conftest's ``tolerant``): a loaded machine stalls the shared loop for hundreds of
milliseconds, which would trip the 50 ms encoder threshold and hide what the test is about.
"""

from __future__ import annotations

import asyncio
import errno
import math
import os
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path as FilePath

import can
import pytest
import structlog
from can.interfaces.virtual import VirtualBus
from conftest import Pace, RunQueueClock, assert_kept_pace, cpu_share, ticks_after, tolerant

from implementd.core.connection import Snapshot
from implementd.core.inputs import InputKind
from implementd.core.supervisor import Fault, Mode
from implementd.io.daemon import Daemon
from implementd.protocol.can import MessageKind, RejectReason
from implementd.sim.demo import LiveSession
from implementd.sim.scenario import load_scenario

pytestmark = pytest.mark.integration

REPO = FilePath(__file__).resolve().parents[1]
SCENARIO = REPO / "config" / "scenarios" / "live-short.toml"
RELAXED = tolerant()
BASELINE = 2.0  # s of undisturbed ticks before and after a disturbance, to compare with


@dataclass(frozen=True, slots=True)
class Row:
    t: float
    enabled: bool
    mode: Mode
    faults: frozenset[Fault]
    angle: float
    measured: float | None


class Recorder:
    def __init__(self, daemon: Daemon) -> None:
        self.rows: list[Row] = []
        self.clock = daemon.clock
        self.cpu_wait = RunQueueClock()  # the loop thread's time waiting for a CPU
        daemon.on_tick(self.record)

    def pace(self, start: float, end: float, period: float = 0.02) -> Pace:
        """The loop's pace over [start, end] (50 Hz ticks), net of the time the machine kept
        its thread off the CPU for longer than a period (a whole-process stall)."""
        times = [r.t for r in self.rows]
        lost = self.cpu_wait.lost(times, start, end, period)
        return Pace.of(times, start, end, waited=lost)

    def record(self, out: Snapshot) -> None:
        self.cpu_wait.sample(self.clock())
        self.rows.append(
            Row(
                self.clock(),
                out.enabled,
                out.mode,
                out.faults,
                out.angle,
                out.measured_angle,
            )
        )

    def since(self, t: float) -> list[Row]:
        return [row for row in self.rows if row.t >= t]


Body = Callable[[LiveSession, Recorder], Awaitable[None]]


def run_live(tmp_path: FilePath, body: Body, *, speed: float = 1.0, extra: str = RELAXED) -> None:
    scenario = load_scenario(SCENARIO)

    async def main() -> None:
        session = LiveSession.create(
            scenario, scenario.runs[0], tmp_path, speed=speed, config_extra=extra
        )
        recorder = Recorder(session.daemon)
        vehicle = asyncio.create_task(session.vehicle.run(duration=60.0))
        await session.vehicle.wait_ready()
        daemon = asyncio.create_task(session.daemon.run())
        try:
            assert await session.wait_for_mode(Mode.READY, 10.0), session.daemon.core.snapshot
            assert session.daemon.engage()["accepted"]
            await asyncio.sleep(0.5)
            await body(session, recorder)
        finally:
            session.vehicle.stop()
            await vehicle
            session.daemon.stop()
            await daemon

    asyncio.run(main())


def first_disabled(rows: list[Row]) -> Row:
    row = next((r for r in rows if not r.enabled), None)
    assert row is not None, "never disabled"
    return row


def assert_never_reengaged(rows: list[Row], after: float) -> None:
    assert not any(r.enabled for r in rows if r.t > after)
    assert not any(r.mode is Mode.ENGAGED for r in rows if r.t > after)


async def wait_until(condition: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        await asyncio.sleep(0.01)
    return condition()


def test_serial_link_removed_and_recreated(tmp_path: FilePath) -> None:
    """udev removes the receiver's link (unplug) and creates it again (replug)."""

    async def body(session: LiveSession, recorder: Recorder) -> None:
        link = session.vehicle.settings.serial_link
        device = session.vehicle.device
        assert device is not None
        gnss = session.daemon.gnss
        settings = gnss.settings
        removed = session.daemon.clock()
        link.unlink()
        assert await wait_until(lambda: not gnss.connected, settings.path_check_interval + 0.5)
        lost = session.daemon.clock()
        assert await wait_until(lambda: session.daemon.core.mode is Mode.FAULT, 1.0)
        last_fix = session.daemon.core.estimator.gnss_at
        assert last_fix is not None
        row = first_disabled(recorder.since(removed))
        period = 1.0 / session.config.control.rate
        threshold = last_fix + session.config.supervisor.gnss_max_age
        times = [r.t for r in recorder.rows]
        late = ticks_after(times, threshold, row.t)
        print(
            f"observed: serial link removed, disabled {row.t - removed:.3f} s later, "
            f"{row.t - last_fix:.3f} s after the last fix, {late} enabled tick(s) past the "
            f"threshold"
        )
        assert late <= 1  # disabled by the second tick past the threshold at the latest
        # the port was given up on its path check, not later: within the check interval (and
        # the 0.3 s of fixes still buffered), give or take the loop's longest gap meanwhile
        stretch = Pace.of(times, removed, row.t).max_gap
        assert row.t <= removed + settings.path_check_interval + 0.3 + 2 * period + stretch
        assert Fault.GNSS_STALE in row.faults
        assert row.angle == row.measured
        # replug: the same device under the same name
        await asyncio.sleep(0.3)
        os.symlink(device, link)
        assert await wait_until(lambda: gnss.connected, settings.reconnect_max + 1.0)
        assert await wait_until(lambda: session.daemon.core.mode is Mode.READY, 5.0)
        assert gnss.stats["reconnects"] >= 1
        assert lost > removed
        assert_never_reengaged(recorder.rows, row.t)
        assert session.daemon.core.mode is Mode.READY

    run_live(tmp_path, body, extra=tolerant("gnss_late", "heading_max_age"))


def test_flood_of_10k_unknown_frames_per_second_does_not_starve_the_loop(
    tmp_path: FilePath,
) -> None:
    """10,000 frames/s of unknown IDs reach the daemon's bus for 3 s while engaged.

    The frames are put straight into the receive queue of the daemon's virtual bus, as a bus
    adapter's driver would deliver them: a python-can sender in this process would spend more
    CPU (a deep copy per receiver per frame) than the daemon does handling them, and test the
    harness instead of the daemon. They take the daemon's real path from there: the Notifier
    thread, the event loop, the receiver's checks.

    10,000 frames/s is the rate for a core of its own: on a busy machine the flood is scaled by
    the share of a core this process gets (measured before the session starts), so that it
    costs the daemon the same fraction of what it can have. The loop's pace through the flood
    is compared with its pace just before and just after (once every frame is counted), on the
    same machine under the same load; the figure on an idle machine is the test's print.
    """
    duration = 3.0
    share = cpu_share()
    per_second = round(10_000 * share, -2)

    async def body(session: LiveSession, recorder: Recorder) -> None:
        stop = threading.Event()
        sent = [0]
        bus = session.daemon.can._bus
        assert isinstance(bus, VirtualBus)  # the session's default interface
        rx_queue = bus.queue

        def flood() -> None:
            frames = [
                can.Message(arbitration_id=0x500 + i, data=bytes(8), is_extended_id=False)
                for i in range(int(per_second) // 100)
            ]
            start = time.monotonic()
            k = 0
            while not stop.is_set() and time.monotonic() - start < duration:
                for msg in frames:
                    rx_queue.put(msg)
                sent[0] += len(frames)
                k += 1
                delay = start + k * 0.01 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)

        # the loop's pace undisturbed, on the same machine under the same load: before and after
        before_from, cpu0 = session.daemon.clock(), time.process_time()
        await asyncio.sleep(BASELINE)
        began, cpu1 = session.daemon.clock(), time.process_time()
        thread = threading.Thread(target=flood, daemon=True)
        thread.start()
        try:
            while thread.is_alive():
                await asyncio.sleep(0.05)
        finally:
            stop.set()
            thread.join(2.0)
        ended = session.daemon.clock()

        def unknown() -> int:
            return session.daemon.core.counters().can_rejected.get(RejectReason.UNKNOWN_ID, 0)

        # a daemon that kept up has counted them all by now; one that fell behind is still at it
        assert await wait_until(lambda: unknown() >= sent[0], 1.0), (unknown(), sent[0])
        drained, cpu2 = session.daemon.clock(), time.process_time()
        await asyncio.sleep(BASELINE)
        after_to, cpu3 = session.daemon.clock(), time.process_time()
        # net of the time the loop's thread waited for a CPU (a whole-process stall of the
        # machine's making), in the three windows alike
        flooded = recorder.pace(began, ended)
        before = recorder.pace(before_from, began)
        after = recorder.pace(drained, after_to)
        rows = [r for r in recorder.rows if began <= r.t <= ended]
        assert sent[0] >= 0.9 * per_second * duration, sent[0]
        # the loop kept its pace (against its own, undisturbed) and kept steering
        print(
            f"observed: flood of {per_second:.0f} frames/s ({share:.0%} of a core): {sent[0]} "
            f"frames, all counted {drained - ended:.3f} s after its end; {flooded}"
        )
        # What the flood costs, in CPU time (a busy machine stretches wall time, not work):
        # this process's CPU over the flood, less its undisturbed rate, per frame; at 10,000
        # frames/s it must leave a core more than half free for the loop. The undisturbed rate
        # (the simulator and the daemon at 50 Hz) varies from second to second on a loaded
        # machine by more than a scaled-down flood costs: it is the busier of the windows before
        # and after the flood, both measured in this run.
        idle_rates = (
            (cpu1 - cpu0) / (began - before_from),
            (cpu3 - cpu2) / (after_to - drained),
        )
        per_frame = (cpu2 - cpu1 - max(idle_rates) * (drained - began)) / sent[0]
        print(
            f"observed: {per_frame * 1e6:.1f} us of CPU per frame (bound 50 us; undisturbed "
            f"{idle_rates[0]:.0%} and {idle_rates[1]:.0%} of a core)"
        )
        assert per_frame * 10_000 <= 0.5
        # In wall time, against its own pace undisturbed: the flood adds thread hand-offs per
        # frame, which an overloaded machine stretches; half the pace still fails a loop that
        # stops for half the flood or is starved by it (the tolerant thresholds, 1 s, fault a
        # loop that stops for longer: then not all engaged).
        assert_kept_pace(flooded, before, after, fraction=0.5)
        assert all(r.enabled and r.mode is Mode.ENGAGED for r in rows)

    run_live(tmp_path, body)


def test_send_failures_disable_then_ready_never_engaged(tmp_path: FilePath) -> None:
    """The TX queue is full (ENOBUFS) for 0.3 s: the next tick is disabled, then READY."""

    async def body(session: LiveSession, recorder: Recorder) -> None:
        bus = session.daemon.can._bus
        assert bus is not None
        original = bus.send

        def full(msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("Transmit buffer full", error_code=errno.ENOBUFS)

        failed_from = session.daemon.clock()
        bus.send = full  # type: ignore[method-assign]  # fault injection on the live bus
        await asyncio.sleep(0.3)
        bus.send = original  # type: ignore[method-assign]  # and its repair
        recovered = session.daemon.clock()
        period = 1.0 / session.config.control.rate
        rows = recorder.since(failed_from)
        row = first_disabled(rows)
        # Counted in ticks, not seconds (a loaded machine stretches ticks, not their order):
        # the tick under way sends and fails, the next one is disabled.
        print(
            f"observed: ENOBUFS, disabled {row.t - failed_from:.3f} s later, tick {rows.index(row)}"
        )
        assert rows.index(row) <= 2
        assert Fault.CAN_SEND_FAILED in row.faults
        assert session.daemon.core.counters().bus["send_failed"] >= 5
        th = session.config.supervisor
        deadline = th.can_send_failure_window + th.fault_hold + 2.0
        assert await wait_until(lambda: session.daemon.core.mode is Mode.READY, deadline)
        assert_never_reengaged(recorder.rows, row.t)
        # what the ECU saw after the queue drained: disabled set-points only
        after = [r for r in recorder.rows if r.t > recovered + period]
        assert after
        assert not any(r.enabled for r in after)

    run_live(tmp_path, body)


# python-can's Notifier thread re-raises the receive error after reporting it to the loop
# (notifier.py, _rx_thread: "Raise anyway"): the daemon handles it (link failed, reopened), the
# thread's own traceback is python-can's.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_bus_closed_under_the_daemon_reopens_and_stays_disabled(tmp_path: FilePath) -> None:
    """The interface goes away (bus shut down): sends fail, the link is reopened, READY."""

    async def body(session: LiveSession, recorder: Recorder) -> None:
        bus = session.daemon.can._bus
        assert bus is not None
        closed = session.daemon.clock()
        bus.shutdown()
        assert await wait_until(lambda: session.daemon.core.mode is Mode.FAULT, 1.0)
        row = first_disabled(recorder.since(closed))
        print(f"observed: bus closed, disabled {row.t - closed:.3f} s later, {sorted(row.faults)}")
        # in ticks: the tick under way (or the first after the close) fails its send, the next
        # is disabled; the encoder's threshold (tolerant here) cannot be what disabled it
        assert ticks_after([r.t for r in recorder.rows], closed, row.t) <= 1
        assert Fault.CAN_SEND_FAILED in row.faults
        assert await wait_until(lambda: session.daemon.can.stats["opens"] >= 2, 3.0)
        assert await wait_until(lambda: session.daemon.core.mode is Mode.READY, 5.0)
        assert_never_reengaged(recorder.rows, row.t)

    run_live(tmp_path, body)


def test_encoder_silent_disables_within_the_bound(tmp_path: FilePath) -> None:
    async def body(session: LiveSession, recorder: Recorder) -> None:
        vehicle = session.vehicle
        cut = session.daemon.clock()
        vehicle.set_silent(MessageKind.STEER_ANGLE_SENSOR, True)  # the encoder's wire is cut
        assert await wait_until(lambda: session.daemon.core.mode is Mode.FAULT, 1.0)
        status = session.daemon.core.vehicle.input_status(InputKind.STEERING)
        last = status.fresh_at
        assert last is not None
        row = first_disabled(recorder.since(cut))
        # frames already on their way when the wire was cut are stamped when the loop gets to
        # them: by the loop's longest gap after the cut at the latest
        assert last <= cut + 0.05 + Pace.of([r.t for r in recorder.rows], cut, row.t).max_gap
        threshold = last + session.config.supervisor.encoder_max_age
        late = ticks_after([r.t for r in recorder.rows], threshold, row.t)
        print(
            f"observed: encoder cut, disabled {row.t - last:.3f} s after its last frame, "
            f"{late} enabled tick(s) past the threshold"
        )
        assert late <= 1
        assert Fault.ENCODER_STALE in row.faults
        # the one log line of the transition names the root apart from its symptoms
        to_fault = [e for e in logs if e["event"] == "mode_transition" and e["to_mode"] == "fault"]
        assert to_fault, logs
        assert to_fault[0]["root_faults"] == ["encoder_stale"]
        assert to_fault[0]["reason"].startswith("fault condition: encoder_stale")
        await asyncio.sleep(0.3)
        vehicle.set_silent(MessageKind.STEER_ANGLE_SENSOR, False)
        assert await wait_until(lambda: session.daemon.core.mode is Mode.READY, 4.0)
        assert_never_reengaged(recorder.rows, row.t)

    with structlog.testing.capture_logs() as logs:
        run_live(tmp_path, body, extra=tolerant("encoder_max_age"))


def test_operator_override_disables_and_never_reengages(tmp_path: FilePath) -> None:
    async def body(session: LiveSession, recorder: Recorder) -> None:
        grabbed = session.daemon.clock()
        session.vehicle.set_override(True)
        assert await wait_until(lambda: session.daemon.core.mode is Mode.FAULT, 1.0)
        period = 1.0 / session.config.control.rate
        protocol = session.daemon.protocol
        assert protocol is not None  # the DBC protocol of the default session
        ecu_period = protocol.cycle_time(MessageKind.ECU_STATUS)
        row = first_disabled(recorder.since(grabbed))
        # the next ECU_STATUS (<= one ECU period, 20 Hz here) carries the flag
        print(f"observed: override, disabled {row.t - grabbed:.3f} s later")
        # the vehicle shares the loop: its next ECU_STATUS is at most an ECU period of ticks
        # away, then two ticks
        late = ticks_after([r.t for r in recorder.rows], grabbed, row.t)
        assert late <= math.ceil(ecu_period / period) + 2, late
        assert Fault.ECU_OVERRIDE in row.faults
        assert row.angle == row.measured
        await asyncio.sleep(0.5)
        session.vehicle.set_override(False)
        assert await wait_until(lambda: session.daemon.core.mode is Mode.READY, 4.0)
        assert_never_reengaged(recorder.rows, row.t)

    run_live(tmp_path, body)
