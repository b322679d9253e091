"""The telemetry's law columns: what each law evaluation saw and returned, exactly, per row.

These columns follow the simulator's or the daemon's own (docs/telemetry.md, "Law columns"):
the settings in force (law, y_T source, geometry, gains, limits, the predictive law's
settings), the law's inputs as it received them (y, theta~, c, c', an exact y_T, speed,
measured angle, the sliding angles it compensated, the curvature preview) and its outputs
(the y_T it used and where it came from, y_d, the unsaturated and saturated command, the
refusal reason), and what the tick did with it (``command_kind``). Floats are written with
``repr`` (the shortest text that reads back to the same double), so ``implementd audit`` can
call the law again on exactly the same numbers and expect the same command bit for bit. A
field the law did not get or return is empty; a non-finite input is written as the law got
it (``nan``, ``inf``), since that is why it refused.

Cost per row: the settings part is formatted once per settings value (the daemon swaps a
frozen value, so an identity check finds a change); the rest is ~15 ``float.__repr__`` and
one join; the preview is written for the predictive and mpc laws only (run-length encoded:
paths are mostly stretches of constant curvature).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict
from typing import TYPE_CHECKING

from implementd.core.audit import (
    ROW_SETTINGS,
    AuditTally,
    LawRecord,
    SidecarTimeline,
    SupervisorColumns,
    row_settings,
    tool_source,
)
from implementd.core.controller import ControlSettings
from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import (
    BacksteppingGains,
    CannotCommand,
    ClassicalGains,
    Deviation,
    Gains,
    LawName,
    Measurement,
    SteeringLimits,
    ToolErrorSource,
)
from implementd.core.predictive import CurvaturePreview, PredictiveGains, Profile
from implementd.core.sliding_laws import SlidingAngles
from implementd.errors import ImplementdError, TelemetryError
from implementd.formats.telemetry import (
    SLIDING_HEADER,
    SUPERVISOR_HEADER,
    Telemetry,
    read_telemetry,
)

if TYPE_CHECKING:
    from pathlib import Path as Path_

    from implementd.core.controller import TickResult
    from implementd.core.path import Path

__all__ = [
    "LAW_HEADER",
    "TICK_HEADER",
    "LawColumns",
    "LawRecordReader",
    "audit_file",
    "format_preview",
    "parse_law_record",
    "parse_preview",
    "path_fields",
    "settings_fields",
]

# The settings columns: those the sidecar also records (core.audit.ROW_SETTINGS), then the
# predictive law's settings.
SETTINGS_HEADER: tuple[str, ...] = (*ROW_SETTINGS, "predictive")
INPUT_HEADER: tuple[str, ...] = (
    "law_y",
    "law_theta",
    "law_c",
    "law_dc",
    "law_y_t_exact",
    "law_v",
    "law_delta_meas",
    "law_beta_rear",
    "law_beta_front",
    "law_preview",
)
OUTPUT_HEADER: tuple[str, ...] = (
    "law_y_t",
    "law_y_t_source",
    "law_y_d",
    "law_unsaturated",
    "law_angle",
    "law_saturated",
    "law_refusal",
    "command_kind",
)
LAW_HEADER: tuple[str, ...] = (*SETTINGS_HEADER, *INPUT_HEADER, *OUTPUT_HEADER)
# What the daemon and the simulator both write after the base columns, in this order: the
# supervisor's mode and first root fault, the sliding observer's estimate and the law's form,
# the law columns (docs/telemetry.md). The simulator adds its truth columns after these.
TICK_HEADER: tuple[str, ...] = (*SUPERVISOR_HEADER, *SLIDING_HEADER, *LAW_HEADER)

# PredictiveGains fields in the ``predictive`` column, in this order.
_PREDICTIVE_FIELDS: tuple[str, ...] = (
    "horizon",
    "preview",
    "convergence",
    "profile",
    "points",
    "preview_step",
    "lag",
    "dead_time",
    "rate_limit",
    "max_speed",
    "min_decay",
)
_PREVIEW_LAWS = ("predictive", "mpc")
_NO_LAW = "," * (len(INPUT_HEADER) + len(OUTPUT_HEADER) - 2)  # inputs/outputs empty, kind last
_float_repr = float.__repr__


def _f(value: float | None) -> str:
    if value is None:
        return ""
    return _float_repr(value) if type(value) is float else _float_repr(float(value))


def _predictive_text(gains: PredictiveGains) -> str:
    return ";".join(f"{name}={getattr(gains, name)!s}" for name in _PREDICTIVE_FIELDS)


def settings_text(settings: ControlSettings) -> str:
    """The settings part of a row (comma separated, no newline)."""
    gains = settings.gains
    limits = settings.limits
    implement = settings.implement
    law = settings.law.value
    return ",".join(
        (
            law,
            settings.tool_error.value,
            "1" if settings.slip_compensation else "0",
            _f(settings.wheelbase),
            _f(implement.ts),
            _f(implement.ty),
            _f(gains.backstepping.k_y),
            _f(gains.backstepping.k_theta),
            _f(gains.classical.kp),
            _f(gains.classical.kd),
            _f(limits.max_angle),
            _f(limits.min_speed),
            _f(limits.min_alpha),
            _f(limits.min_turn_factor),
            _predictive_text(settings.predictive) if law in _PREVIEW_LAWS else "",
        )
    )


def format_preview(preview: CurvaturePreview) -> str:
    """``start;step;last_request;c0;c1*n;...``: repeated curvatures as ``value*count``."""
    parts = [_f(preview.start), _f(preview.step), _f(preview.last_request)]
    values = preview.curvatures
    i, n = 0, len(values)
    while i < n:
        value = values[i]
        j = i + 1
        while j < n and values[j] == value:
            j += 1
        text = _f(value)
        parts.append(text if j - i == 1 else f"{text}*{j - i}")
        i = j
    return ";".join(parts)


def settings_fields(settings: ControlSettings) -> dict[str, object]:
    """The settings as the sidecar records them (flat, JSON-able; ``changes`` diff these)."""
    fields = row_settings(settings)
    fields["implement"] = settings.implement.name
    fields["predictive"] = {
        k: str(v) if isinstance(v, str) else v for k, v in asdict(settings.predictive).items()
    }
    fields["mpc"] = asdict(settings.mpc)
    return fields


def path_fields(path: Path | None) -> dict[str, object]:
    """The path as the sidecar records it: its name and length (m), None without one."""
    if path is None:
        return {"path": None, "path_length": None}
    return {"path": path.name, "path_length": round(path.length, 3)}


class LawColumns:
    """Formats the law columns of successive rows; caches the settings part by identity."""

    __slots__ = ("_settings", "_text")

    def __init__(self) -> None:
        self._settings: ControlSettings | None = None
        self._text = ""

    def __call__(
        self, settings: ControlSettings, result: TickResult | None, command_kind: str
    ) -> str:
        """The law columns of one row (comma separated, no newline; no field needs quoting)."""
        if settings is not self._settings:
            self._settings = settings
            self._text = settings_text(settings)
        head = self._text
        if result is None:
            return f"{head},{_NO_LAW},{command_kind}"
        dev, command, meas = result.deviation, result.command, result.measurement
        if dev is None or command is None or meas is None:
            return f"{head},{_NO_LAW},{command_kind}"
        sliding = result.sliding
        preview = result.preview
        diag = command.diagnostics
        y_t = diag.tool_lateral
        source = tool_source(dev, y_t)
        reason = command.cannot_command
        return ",".join(
            (
                head,
                _f(dev.lateral),
                _f(dev.angular),
                _f(dev.curvature),
                _f(dev.curvature_rate),
                _f(dev.tool_lateral),
                _f(meas.speed),
                _f(meas.steering_angle),
                "" if sliding is None else _f(sliding.rear),
                "" if sliding is None else _f(sliding.front),
                "" if preview is None else format_preview(preview),
                _f(y_t),
                source,
                _f(diag.desired_lateral),
                _f(command.unsaturated),
                _f(command.angle),
                "1" if command.saturated else "0",
                "" if reason is None else reason.value,
                command_kind,
            )
        )


# --------------------------------------------------------------------------------------------
# Reading


def _number(text: str, name: str, where: str) -> float | None:
    if text == "":
        return None
    try:
        return float(text)
    except ValueError as err:
        raise TelemetryError(f"{where}: {name} is not a number: {text!r}") from err


def _required(text: str, name: str, where: str) -> float:
    value = _number(text, name, where)
    if value is None:
        raise TelemetryError(f"{where}: {name} is empty")
    return value


def _parse_settings(record: Mapping[str, str], where: str) -> ControlSettings:
    def num(name: str) -> float:
        return _required(record[name], name, where)

    try:
        law = LawName(record["law"])
        tool_error = ToolErrorSource(record["tool_error"])
    except ValueError as err:
        raise TelemetryError(f"{where}: {err}") from err
    if record["slip_compensation"] not in ("0", "1"):
        raise TelemetryError(f"{where}: slip_compensation must be 0 or 1")
    predictive = PredictiveGains()
    text = record["predictive"]
    try:
        if text:
            values: dict[str, object] = {}
            for item in text.split(";"):
                name, _, value = item.partition("=")
                if name not in _PREDICTIVE_FIELDS or name in values:
                    raise TelemetryError(f"{where}: predictive: unexpected {item!r}")
                if name == "profile":
                    values[name] = Profile(value)
                elif name == "points":
                    values[name] = int(value)
                else:
                    values[name] = float(value)
            predictive = PredictiveGains(**values)  # type: ignore[arg-type]
        settings = ControlSettings(
            law=law,
            gains=Gains(
                classical=ClassicalGains(kp=num("kp"), kd=num("kd")),
                backstepping=BacksteppingGains(k_y=num("k_y"), k_theta=num("k_theta")),
            ),
            wheelbase=num("wheelbase"),
            implement=ImplementGeometry(ts=num("ts"), ty=num("ty")),
            limits=SteeringLimits(
                max_angle=num("max_angle"),
                min_speed=num("min_speed"),
                min_alpha=num("min_alpha"),
                min_turn_factor=num("min_turn_factor"),
            ),
            tool_error=tool_error,
            predictive=predictive,
            slip_compensation=record["slip_compensation"] == "1",
        )
        settings.geometry  # noqa: B018 - validates the wheelbase (ControlGeometry checks it)
        return settings
    except TelemetryError:
        raise
    except (ImplementdError, ValueError, TypeError) as err:
        raise TelemetryError(f"{where}: settings do not read: {err}") from err


def parse_preview(text: str, where: str) -> CurvaturePreview | None:
    if not text:
        return None
    parts = text.split(";")
    if len(parts) < 4:
        raise TelemetryError(f"{where}: law_preview needs start;step;last_request;values")
    values: list[float] = []
    for part in parts[3:]:
        value, star, count = part.partition("*")
        number = _required(value, "law_preview", where)
        repeat = 1
        if star:
            try:
                repeat = int(count)
            except ValueError as err:
                raise TelemetryError(f"{where}: law_preview: bad count {count!r}") from err
            if not 1 <= repeat <= 1_000_000:
                raise TelemetryError(f"{where}: law_preview: bad count {count!r}")
        values.extend([number] * repeat)
    step = _required(parts[1], "law_preview step", where)
    if not (math.isfinite(step) and step > 0.0):
        raise TelemetryError(f"{where}: law_preview step must be > 0")
    return CurvaturePreview(
        start=_required(parts[0], "law_preview start", where),
        step=step,
        curvatures=tuple(values),
        last_request=_number(parts[2], "law_preview last_request", where),
    )


class LawRecordReader:
    """Parses the law columns of successive rows; the settings part is parsed once per text."""

    def __init__(self) -> None:
        self._settings_key: tuple[str, ...] | None = None
        self._settings: ControlSettings | None = None

    def __call__(self, record: Mapping[str, str], where: str) -> LawRecord | None:
        """The row's law evaluation, or None when the tick evaluated no law."""
        return parse_law_record(record, where, self)

    def settings(self, record: Mapping[str, str], where: str) -> ControlSettings:
        key = tuple(record[name] for name in SETTINGS_HEADER)
        if key != self._settings_key or self._settings is None:
            self._settings = _parse_settings(record, where)
            self._settings_key = key
        return self._settings


def parse_law_record(
    record: Mapping[str, str], where: str, reader: LawRecordReader | None = None
) -> LawRecord | None:
    """One row's law columns as a :class:`~implementd.core.audit.LawRecord` (None: no law).

    ``where`` ("file:line") prefixes every error; raises :class:`TelemetryError`.
    """
    missing = [name for name in LAW_HEADER if name not in record]
    if missing:
        raise TelemetryError(f"{where}: no law columns ({', '.join(missing[:3])}, ...)")
    if record["law_y"] == "":
        return None
    settings = (reader or LawRecordReader()).settings(record, where)

    def num(name: str) -> float | None:
        return _number(record[name], name, where)

    def req(name: str) -> float:
        return _required(record[name], name, where)

    beta_rear, beta_front = num("law_beta_rear"), num("law_beta_front")
    if (beta_rear is None) != (beta_front is None):
        raise TelemetryError(f"{where}: law_beta_rear and law_beta_front must be given together")
    sliding = (
        None if beta_rear is None or beta_front is None else SlidingAngles(beta_rear, beta_front)
    )
    refusal_text = record["law_refusal"]
    try:
        refusal = CannotCommand(refusal_text) if refusal_text else None
    except ValueError as err:
        raise TelemetryError(f"{where}: law_refusal: {err}") from err
    saturated = record["law_saturated"]
    if saturated not in ("0", "1"):
        raise TelemetryError(f"{where}: law_saturated must be 0 or 1, got {saturated!r}")
    source = record["law_y_t_source"]
    if source not in ("", "formula", "exact"):
        raise TelemetryError(f"{where}: law_y_t_source must be formula, exact or empty")
    return LawRecord(
        settings=settings,
        deviation=Deviation(
            lateral=req("law_y"),
            angular=req("law_theta"),
            curvature=req("law_c"),
            curvature_rate=req("law_dc"),
            tool_lateral=num("law_y_t_exact"),
        ),
        measurement=Measurement(speed=req("law_v"), steering_angle=req("law_delta_meas")),
        sliding=sliding,
        preview=parse_preview(record["law_preview"], where),
        tool_lateral=num("law_y_t"),
        tool_source=source,
        desired_lateral=num("law_y_d"),
        unsaturated=num("law_unsaturated"),
        angle=num("law_angle"),
        saturated=saturated == "1",
        refusal=refusal,
        command_kind=record["command_kind"],
    )


def audit_file(file: str | Path_, tolerance: float) -> tuple[AuditTally, Telemetry]:
    """Audit every row of a telemetry file (simulator's or daemon's) with its law columns.

    Raises :class:`TelemetryError` for a file that does not read or has no law columns.
    """
    telemetry = read_telemetry(file)
    extra = telemetry.extra
    missing = [name for name in LAW_HEADER if name not in extra]
    if missing:
        raise TelemetryError(
            f"{file}: no law columns ({', '.join(missing[:3])}, ...): written before "
            "telemetry recorded the law's inputs, it cannot be audited"
        )
    tally = AuditTally(tolerance)
    reader = LawRecordReader()
    columns = [(name, extra[name]) for name in LAW_HEADER]
    times = telemetry.columns["t"]
    sent = telemetry.columns["delta_cmd"]
    timeline = _timeline(telemetry.meta, file)
    # A file written before the simulator logged them has no mode/fault: not checked.
    modes, faults = (extra.get(name) for name in SUPERVISOR_HEADER)
    kinds = extra["command_kind"]
    for index in range(len(telemetry)):
        line = index + 2
        record = reader({name: values[index] for name, values in columns}, f"{file}:{line}")
        command = float(sent[index])
        t = float(times[index])
        recorded = None if timeline is None else timeline.at(t)
        supervisor = (
            None
            if modes is None or faults is None
            else SupervisorColumns(
                modes[index], faults[index], kinds[index], not math.isnan(command)
            )
        )
        tally.add(
            record, command if math.isfinite(command) else None, line, t, recorded, supervisor
        )
    return tally, telemetry


def _timeline(meta: Mapping[str, object], file: object) -> SidecarTimeline | None:
    """The sidecar's record of the settings over time; None for a sidecar without one."""
    start = meta.get("settings")
    if start is None:
        return None
    changes = meta.get("changes", [])
    if not isinstance(start, dict) or not isinstance(changes, list):
        raise TelemetryError(f"{file}: sidecar: settings/changes are not an object/a list")
    if not all(isinstance(c, dict) and isinstance(c.get("t"), int | float) for c in changes):
        raise TelemetryError(f"{file}: sidecar: every change needs a numeric t")
    return SidecarTimeline(start, changes)
