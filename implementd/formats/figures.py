"""The paper's figures from telemetry files (simulated or recorded), for ``implementd report``.

Figures (PNG, matplotlib's Agg backend, no display needed):

- ``tool_error_vs_s.png``: y_T against s for every file on one plot, the path's segments shaded
  (like the paper's Fig. 4, left);
- ``tool_error_by_law.png``: box plots of |y_T| per file (Fig. 4, right);
- ``tool_error_vs_ts.png``: box plots of |y_T| against Ts when the files differ in Ts (Fig. 5).

Files are labelled from their ``.meta.json`` sidecar (law and geometry), or by file name. A
file with nothing to draw (only the header, or no row with a finite s and y_T) is refused with
a :class:`~implementd.errors.TelemetryError` naming it; rows left out of the figures (an
infinite value, a last line cut short) are reported through ``warn``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from numpy.typing import NDArray

from implementd.errors import TelemetryError
from implementd.formats.telemetry import Telemetry, meta_path, read_telemetry


def _drawn(run: Telemetry) -> NDArray[np.bool_]:
    """The rows the figures draw: those without an infinite value (the ones ``_check_drawable``
    warns are left out). NaN stays: it is a row without that value, a gap in the line."""
    infinite = np.zeros(len(run), dtype=bool)
    for values in run.columns.values():
        infinite |= np.isinf(values)
    return ~infinite


def _segment_spans(telemetry: Telemetry, source: Path) -> list[tuple[str, float, float]]:
    declared = telemetry.meta.get("segments")
    if isinstance(declared, list) and declared:
        try:
            return [(str(name), float(start), float(end)) for name, start, end in declared]
        except (TypeError, ValueError) as err:
            raise TelemetryError(
                f"{meta_path(source)}: 'segments' must be a list of [name, start, end]"
            ) from err
    spans: list[tuple[str, float, float]] = []
    s = telemetry.columns["s"]
    drawn = _drawn(telemetry)
    for index, name in enumerate(telemetry.segments):
        if not drawn[index] or math.isnan(s[index]):
            continue  # a row left out (an infinite value) or without s ends no span
        if not spans or spans[-1][0] != name:
            spans.append((name, float(s[index]), float(s[index])))
        else:
            spans[-1] = (name, spans[-1][1], float(s[index]))
    return spans


def _shade_segments(axes: Axes, spans: list[tuple[str, float, float]]) -> None:
    for index, (name, start, end) in enumerate(spans):
        if index % 2 == 1:
            axes.axvspan(start, end, color="0.9", zorder=0)
        axes.text(
            (start + end) / 2.0,
            1.0,
            name,
            transform=axes.get_xaxis_transform(),
            ha="center",
            va="bottom",
        )


def _check_drawable(run: Telemetry, source: Path, warn: Callable[[str], None]) -> None:
    """Refuse a file with nothing to draw; say which rows the figures leave out."""
    if len(run) == 0:
        raise TelemetryError(f"{source}: no data rows (only the header): nothing to draw")
    drawn = np.isfinite(run.columns["s"]) & np.isfinite(run.columns["tool_err"])
    if not drawn.any():
        raise TelemetryError(
            f"{source}: no row with a finite s and y_T (tool_err) among {len(run)}: nothing to draw"
        )
    infinite = ~_drawn(run)
    if infinite.any():
        first = int(np.flatnonzero(infinite)[0]) + 2  # line numbers: the header is line 1
        warn(
            f"{source}: {int(infinite.sum())} row(s) with an infinite value (first on line "
            f"{first}) left out of the figures"
        )
    if run.partial_line:
        warn(f"{source}: the last line is cut short (no newline at its end): left out")


def write_report(
    files: Sequence[str | Path],
    out_dir: str | Path,
    *,
    warn: Callable[[str], None] = lambda message: None,
) -> list[Path]:
    """Draw the figures for ``files`` into ``out_dir``; returns the paths written."""
    if not files:
        raise TelemetryError("no telemetry file to report on")
    runs = [read_telemetry(file) for file in files]
    for run, file in zip(runs, files, strict=True):
        _check_drawable(run, Path(file), warn)
    spans = _segment_spans(runs[0], Path(files[0]))
    target = Path(out_dir)
    target.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    fig, axes = plt.subplots(figsize=(11, 4.5))
    _shade_segments(axes, spans)
    for run in runs:
        drawn = _drawn(run)
        axes.plot(
            run.columns["s"][drawn], run.columns["tool_err"][drawn], label=run.name, linewidth=1.0
        )
    axes.axhline(0.0, color="k", linewidth=0.5)
    axes.set_xlabel("s (m), curvilinear abscissa of O")
    axes.set_ylabel("implement lateral error y_T (m)")
    axes.legend(loc="best", fontsize="small")
    axes.grid(True, alpha=0.3)
    fig.tight_layout()
    written.append(_save(fig, target / "tool_error_vs_s.png"))

    fig, axes = plt.subplots(figsize=(max(5.0, 1.4 * len(runs)), 4.5))
    data = [np.abs(_finite(run.columns["tool_err"][_drawn(run)])) for run in runs]
    axes.boxplot(
        data, tick_labels=[run.name.replace(" ", "\n", 1) for run in runs], showfliers=False
    )
    axes.set_ylabel("|y_T| (m)")
    axes.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    written.append(_save(fig, target / "tool_error_by_law.png"))

    by_ts: dict[float, list[np.ndarray]] = {}
    for run in runs:
        ts = run.meta.get("ts")
        if isinstance(ts, int | float) and math.isfinite(ts):
            tool_err = run.columns["tool_err"][_drawn(run)]
            by_ts.setdefault(float(ts), []).append(np.abs(_finite(tool_err)))
    if len(by_ts) >= 2:
        keys = sorted(by_ts)
        fig, axes = plt.subplots(figsize=(8, 4.5))
        axes.boxplot(
            [np.concatenate(by_ts[key]) for key in keys],
            tick_labels=[f"{key:+.1f}" for key in keys],
            showfliers=False,
        )
        axes.set_xlabel("Ts (m), implement longitudinal offset (> 0 ahead of O)")
        axes.set_ylabel("|y_T| (m)")
        axes.grid(True, axis="y", alpha=0.3)
        fig.tight_layout()
        written.append(_save(fig, target / "tool_error_vs_ts.png"))
    return written


def _finite(values: np.ndarray) -> np.ndarray:
    finite: np.ndarray = values[np.isfinite(values)]
    return finite


def _save(fig: Figure, file: Path) -> Path:
    fig.savefig(file, dpi=120)
    plt.close(fig)
    return file
