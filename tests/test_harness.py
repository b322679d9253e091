"""The timing helpers of conftest that the live and process tests judge by (closed-form cases)."""

from __future__ import annotations

import threading
import time

import pytest
from conftest import Pace, RunQueueClock, run_queue_wait

PERIOD = 0.02


def _clock(times: list[float], waits: list[float]) -> RunQueueClock:
    clock = RunQueueClock()
    clock.walls.extend(times)
    clock.waits.extend(waits)
    return clock


def _stalled_run() -> tuple[list[float], list[float]]:
    """50 Hz ticks with a 945 ms whole-process stall after t = 1.0 s (all of it waiting)."""
    times = [k * PERIOD for k in range(51)] + [1.945 + k * PERIOD for k in range(50)]
    waits = [0.0] * 51 + [0.94] * 50
    return times, waits


def test_a_whole_process_stall_is_discounted_from_the_pace() -> None:
    times, waits = _stalled_run()
    clock = _clock(times, waits)
    lost = clock.lost(times, 0.0, times[-1], PERIOD)
    assert lost == pytest.approx(0.945 - PERIOD, abs=1e-9)
    plain = Pace.of(times, 0.0, times[-1])
    net = Pace.of(times, 0.0, times[-1], waited=lost)
    assert plain.rate == pytest.approx(101 / 2.925, rel=1e-6)
    assert net.rate == pytest.approx(101 / (2.925 - lost), rel=1e-6)
    assert net.max_gap == pytest.approx(0.945)


def test_a_loop_that_stops_on_its_own_is_not_discounted() -> None:
    """The same 945 ms gap with no run-queue wait (the loop blocked, or held off by the GIL:
    not runnable): nothing is discounted, the pace shows the stop."""
    times, _ = _stalled_run()
    clock = _clock(times, [0.0] * len(times))
    assert clock.lost(times, 0.0, times[-1], PERIOD) == 0.0


def test_jitter_is_left_to_the_baseline() -> None:
    """Gaps under three periods are not discounted even when spent waiting for a CPU."""
    times = [k * 0.05 for k in range(41)]  # every gap 50 ms = 2.5 periods
    waits = [k * 0.04 for k in range(41)]
    assert _clock(times, waits).lost(times, 0.0, 2.0, PERIOD) == 0.0


def test_a_window_mostly_stalled_cannot_be_judged() -> None:
    with pytest.raises(AssertionError, match=r"off the CPU for 1\.50 s of 2\.00 s"):
        Pace.of([0.0, 2.0], 0.0, 2.0, waited=1.5)


def test_run_queue_wait_counts_waiting_for_a_cpu_not_sleeping() -> None:
    before = run_queue_wait()
    time.sleep(0.2)
    slept = run_queue_wait() - before
    assert 0.0 <= slept < 0.1  # asleep is not runnable
    # per thread: another thread's reading is its own
    seen: list[float] = []
    worker = threading.Thread(target=lambda: seen.append(run_queue_wait()))
    worker.start()
    worker.join()
    assert seen
    assert seen[0] >= 0.0
