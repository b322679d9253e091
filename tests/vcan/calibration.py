"""How slow this machine is now: one fixed CPU-bound loop, timed.

scripts/vcan-suite runs this file on the host before it boots the guest and hands the figure in
(``IMPLEMENTD_VCAN_HOST_CALIBRATION``); the guest's conftest times the same loop (the median
of its wall-clock times: its speed under whatever load there is) and scales the suite's time
limits by the ratio.

The host's figure is the loop's *CPU* time (the best of a few runs), not its wall-clock time:
it stands for the host's own speed, which load does not change. Timed by the wall clock on a
busy host (``scripts/test-under-load`` starts its two CPU hogs before the suite, and other jobs
may share the machine), the host's figure grew with the load as much as the guest's did: on
2026-12-24 118 ms on the host (its CPU time: 25-33 ms) against 2609 ms in the guest gave 22x,
limits x1.7, for a guest 80-100x slower than the host, and the rig's daemon had not logged a
line when its start-up limit ran out. Run as a script it prints that figure in seconds.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def loop_seconds(clock: Callable[[], float] = time.perf_counter) -> float:
    """Seconds of ``clock`` for one fixed pure-Python loop (about 20-40 ms on the development
    host)."""
    start = clock()
    total = 0
    for i in range(300_000):
        total += i * i % 7
    elapsed = clock() - start
    assert total > 0
    return elapsed


def best_cpu_of(runs: int = 5) -> float:
    """The host's speed: the loop's best CPU time (``time.process_time``) over ``runs``."""
    return min(loop_seconds(time.process_time) for _ in range(runs))


def median_of(runs: int = 5) -> float:
    """The speed here now: the loop's median wall-clock time over ``runs``."""
    return statistics.median(loop_seconds() for _ in range(runs))


if __name__ == "__main__":
    print(f"{best_cpu_of():.6f}")
