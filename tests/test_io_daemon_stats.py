"""The daemon's control-loop statistics (LoopStats): bounded memory, summary over the window."""

from __future__ import annotations

import numpy as np

from implementd.io.daemon import _LATENESS_WINDOW, LoopStats


def test_loop_stats_keep_a_bounded_history_and_summarise_the_last_window() -> None:
    stats = LoopStats()
    n = 3 * _LATENESS_WINDOW + 5
    for k in range(n):
        stats.record(k * 1e-6, 2.0 * k * 1e-6)
        assert (
            _LATENESS_WINDOW <= len(stats.lateness) < 2 * _LATENESS_WINDOW or k < _LATENESS_WINDOW
        )
        assert len(stats.work) == len(stats.lateness)
        assert stats.lateness[-1] == k * 1e-6
    last = np.arange(n - _LATENESS_WINDOW, n) * 1e-6
    summary = stats.summary()
    assert summary["ticks"] == n
    assert summary["lateness_p50_ms"] == round(float(np.percentile(last, 50)) * 1e3, 3)
    assert summary["lateness_p99_ms"] == round(float(np.percentile(last, 99)) * 1e3, 3)
    assert summary["work_p99_ms"] == round(float(np.percentile(2.0 * last, 99)) * 1e3, 3)
    assert summary["lateness_max_ms"] == round((n - 1) * 1e-6 * 1e3, 3)


def test_loop_stats_summary_before_any_tick() -> None:
    summary = LoopStats().summary()
    assert summary["ticks"] == 0
    assert summary["lateness_p99_ms"] == 0.0
