"""Telemetry rows and their CSV form, shared by the simulator, the daemon and ``implementd report``.

One row per control tick with a fixed header (:data:`TELEMETRY_HEADER`, SI units, angles in
radians; an empty field is a value that was not known, never ``nan``), and a ``<file>.meta.json``
sidecar saying what produced the file. The columns, their signs and units, what a daemon's file
holds beside a simulator's, and the sidecar's keys are specified in docs/telemetry.md.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from implementd.core.supervisor import Fault, first_root
from implementd.errors import TelemetryError

TELEMETRY_HEADER: tuple[str, ...] = (
    "t",
    "s",
    "segment",
    "x",
    "y",
    "psi",
    "lat_err",
    "ang_err",
    "curvature",
    "tool_err",
    "delta_cmd",
    "delta_meas",
    "v",
)

# The supervisor's columns, in the daemon's and the simulator's files alike (docs/telemetry.md).
SUPERVISOR_HEADER: tuple[str, ...] = ("mode", "fault")
# The sliding observer's estimate and the law's form (core.sliding_laws.Compensation).
SLIDING_HEADER: tuple[str, ...] = ("beta_rear", "beta_front", "compensation")


def first_fault(faults: frozenset[Fault]) -> str:
    """The ``fault`` column: the first root fault in :class:`Fault` order (as CTRL_STATUS
    reports it, :func:`~implementd.core.supervisor.first_root`), or ""."""
    root = first_root(faults)
    return "" if root is None else root.value


@dataclass(frozen=True, slots=True)
class TelemetryRow:
    t: float
    s: float
    segment: str
    x: float
    y: float
    psi: float
    lat_err: float
    ang_err: float
    curvature: float
    tool_err: float | None
    delta_cmd: float | None
    delta_meas: float
    v: float

    def as_csv(self) -> list[str]:
        return [
            f"{self.t:.4f}",
            f"{self.s:.4f}",
            self.segment,
            f"{self.x:.4f}",
            f"{self.y:.4f}",
            f"{self.psi:.6f}",
            f"{self.lat_err:.5f}",
            f"{self.ang_err:.6f}",
            f"{self.curvature:.6f}",
            _optional(self.tool_err, 5),
            _optional(self.delta_cmd, 6),
            f"{self.delta_meas:.6f}",
            f"{self.v:.4f}",
        ]


def _optional(value: float | None, digits: int) -> str:
    return "" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def write_rows(
    handle: IO[str],
    rows: Iterable[TelemetryRow],
    *,
    header: bool = True,
    extra_header: Sequence[str] = (),
    extra: Sequence[str] = (),
) -> None:
    """The rows as CSV; ``extra`` (one per row, when given) is each row's trailing columns,
    already comma separated and needing no quoting (formats.audit's law columns)."""
    writer = csv.writer(handle, lineterminator="\n")
    if header:
        writer.writerow((*TELEMETRY_HEADER, *extra_header))
    if not extra:
        for row in rows:
            writer.writerow(row.as_csv())
        return
    trailing = csv.writer(handle, lineterminator=",")
    for row, tail in zip(rows, extra, strict=True):
        trailing.writerow(row.as_csv())
        handle.write(tail + "\n")


def write_telemetry(
    file: str | os.PathLike[str],
    rows: Iterable[TelemetryRow],
    meta: Mapping[str, Any],
    *,
    extra_header: Sequence[str] = (),
    extra: Sequence[str] = (),
) -> None:
    target = Path(file)
    target.parent.mkdir(parents=True, exist_ok=True)
    with target.open("w", encoding="utf-8", newline="") as handle:
        write_rows(handle, rows, extra_header=extra_header, extra=extra)
    meta_path(target).write_text(
        json.dumps(dict(meta), indent=2, sort_keys=True) + "\n", encoding="utf-8"
    )


def meta_path(file: Path) -> Path:
    return file.with_name(file.name + ".meta.json")


@dataclass(frozen=True, slots=True)
class Telemetry:
    """A telemetry file as columns; NaN where a row had no value."""

    name: str
    meta: Mapping[str, Any]
    columns: Mapping[str, NDArray[np.float64]]
    segments: tuple[str, ...]
    extra: Mapping[str, tuple[str, ...]]
    partial_line: bool = False
    """True when an unterminated last line (a write cut short by a crash) was dropped."""

    def __len__(self) -> int:
        return len(self.segments)


def read_telemetry(file: str | Path) -> Telemetry:
    """Read a telemetry CSV (the simulator's or the daemon's; extra trailing columns are kept).

    An unterminated last line is dropped (``Telemetry.partial_line``): a crash can cut the
    last write of a daemon's file short.
    """
    source = Path(file)
    try:
        text = source.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) else None
        raise TelemetryError(f"{source}: cannot be read: {reason or err}") from err
    # Every writer ends each line with a newline: text after the last one (or NUL padding, as a
    # power cut can leave on some file systems) is a line cut short by a crash, not a row.
    text = text.rstrip("\x00")
    complete = text[: text.rfind("\n") + 1]
    partial_line = bool(complete.strip()) and len(complete) < len(text)
    with io.StringIO(complete, newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None or tuple(header[: len(TELEMETRY_HEADER)]) != TELEMETRY_HEADER:
            raise TelemetryError(
                f"{source}: header is not the telemetry header {','.join(TELEMETRY_HEADER)}"
            )
        numeric = [name for name in TELEMETRY_HEADER if name != "segment"]
        data: dict[str, list[float]] = {name: [] for name in numeric}
        extra_names = header[len(TELEMETRY_HEADER) :]
        extra: dict[str, list[str]] = {name: [] for name in extra_names}
        segments: list[str] = []
        for line_number, row in enumerate(reader, start=2):
            if len(row) != len(header):
                raise TelemetryError(
                    f"{source}:{line_number}: expected {len(header)} fields, got {len(row)}"
                )
            record = dict(zip(header, row, strict=True))
            try:
                for name in numeric:
                    text = record[name]
                    data[name].append(float(text) if text else math.nan)
            except ValueError as err:
                raise TelemetryError(f"{source}:{line_number}: {err}") from err
            segments.append(record["segment"])
            for name in extra_names:
                extra[name].append(record[name])
    meta: Mapping[str, Any] = {}
    sidecar = meta_path(source)
    if sidecar.exists():
        try:
            meta = json.loads(sidecar.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise TelemetryError(f"{sidecar}: not valid JSON: {err}") from err
    return Telemetry(
        name=str(meta.get("label", source.stem)),
        meta=meta,
        columns={name: np.asarray(values, dtype=float) for name, values in data.items()},
        segments=tuple(segments),
        extra={name: tuple(values) for name, values in extra.items()},
        partial_line=partial_line,
    )
