"""Operator requests on the control socket (sans-IO): one JSON line in, one JSON line out.

Theory of operation
-------------------
:class:`ControlHandler` turns one request line into one reply against a live
:class:`~implementd.core.connection.Connection`. It never raises, whatever the bytes, and it never
blocks: it runs on the daemon's event loop *between* control ticks, so a change it makes is seen
whole by the next tick. Law, gains and implement geometry are validated first (types, ranges,
the closed loop's stability with Ts kept and H5 on the loaded path's tightest turn for the
law in force, both by :mod:`implementd.core.selection`), then one new frozen
:class:`~implementd.core.controller.ControlSettings` is built and installed with a single
``core.apply_settings`` call. A rejected change leaves the settings exactly as they were, and the
reply says why.

Effects. What would block the loop is not done here but returned, h11-style, as an effect for
the I/O side to carry out off the loop: :meth:`ControlHandler.handle_line` returns either
the reply line (bytes) or a :class:`Pending` holding a :class:`LoadPath` or :class:`PersistState`
effect. The server runs the effect off the loop and hands its outcome (:class:`PathLoaded`,
:class:`StateSaved` or :class:`EffectFailed`) to :meth:`ControlHandler.complete`, back on the
loop, which returns the reply line: the reply goes out after the effect, never before.

* ``law``/``gains``/``geometry``: the settings are installed at once (the next tick uses them);
  the effect is :class:`PersistState` with a snapshot of what was installed, so that it survives
  a restart. State writes run one at a time in request order, so the file ends with the last
  change installed. A failed write is not an error: ``"persisted": false`` and a ``warning``.
* ``path``: the request is checked (absolute file name, not engaged, no other load under way),
  then the effect is :class:`LoadPath`: read (a regular file, size-bounded, never blocking on a
  FIFO), parse, smooth and index, which takes seconds for 10^6 points; meanwhile the control
  ticks go on with the old path. :meth:`~ControlHandler.complete` checks the new path against
  the state *then* (datum, H5 for the current geometry, not engaged: the operator may have
  engaged on the old path meanwhile) and swaps it in with one ``core.load_path`` call.

The wire protocol (transport, request and reply shapes, every command and error code) is
specified in docs/control-protocol.md.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Any, Final, TypeGuard, TypeVar

from implementd.core.connection import Connection
from implementd.core.controller import ControlSettings
from implementd.core.geometry import ImplementGeometry, tool_lateral_local_circle
from implementd.core.laws import BacksteppingGains, ClassicalGains, Gains, LawName
from implementd.core.path import Path
from implementd.core.ranges import is_real
from implementd.core.selection import H5Policy, check_law, h5_policy, tightest
from implementd.core.stability import settling_distance
from implementd.core.supervisor import IMPLIED, Fault, Mode, root_faults
from implementd.errors import ConfigError, ImplementdError, UnstableSettingsError
from implementd.formats.presets import MAX_DESCRIPTION, valid_preset_name
from implementd.formats.state import PathRecord, PersistedState

__all__ = [
    "MAX_LINE_BYTES",
    "ControlHandler",
    "Effect",
    "EffectFailed",
    "ErrorCode",
    "LoadPath",
    "Outcome",
    "PathLoaded",
    "Pending",
    "PersistState",
    "RestoreOutcome",
    "StateSaved",
    "error_line",
]

MAX_LINE_BYTES: Final = 64 * 1024
MAX_ID_LENGTH: Final = 128
MAX_FILE_LENGTH: Final = 4096
_MAX_SAFE_INT: Final = 2**53
_AUDITED: Final = frozenset({"engage", "disengage", "law", "slip", "gains", "geometry", "path"})


class ErrorCode(StrEnum):
    """Stable error codes of the wire protocol."""

    BAD_JSON = "bad_json"
    BAD_REQUEST = "bad_request"
    UNKNOWN_COMMAND = "unknown_command"
    OUT_OF_RANGE = "out_of_range"
    UNKNOWN_LAW = "unknown_law"
    UNKNOWN_PRESET = "unknown_preset"
    H5_VIOLATED = "h5_violated"
    UNSTABLE = "unstable"
    WOULD_FAULT = "would_fault"
    REFUSED = "refused"
    NOT_WHILE_ENGAGED = "not_while_engaged"
    BUSY = "busy"
    PATH_INVALID = "path_invalid"
    INTERNAL_ERROR = "internal_error"
    LINE_TOO_LONG = "line_too_long"
    IDLE_TIMEOUT = "idle_timeout"
    TOO_MANY_CLIENTS = "too_many_clients"


class _RejectedError(ImplementdError):
    """A request that cannot be carried out; becomes an error reply, never escapes."""

    def __init__(
        self, code: ErrorCode, message: str, details: Mapping[str, object] | None = None
    ) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.details = details


# --------------------------------------------------------------------------------------------
# Effects: what a request needs done off the loop, and what came of it


@dataclass(frozen=True, slots=True)
class LoadPath:
    """Read, parse, smooth and index the path file ``file`` (absolute); blocks for seconds."""

    file: str


@dataclass(frozen=True, slots=True)
class PersistState:
    """Write ``state`` to the state file atomically (temp file, fsync, rename); blocks."""

    state: PersistedState


Effect = LoadPath | PersistState


@dataclass(frozen=True, slots=True)
class PathLoaded:
    """A :class:`LoadPath` succeeded; ``sha256`` is that of the bytes parsed (None: the
    loader did not say, and the path is then not recorded in the state file)."""

    path: Path
    sha256: str | None = None


@dataclass(frozen=True, slots=True)
class StateSaved:
    """A :class:`PersistState` succeeded."""


@dataclass(frozen=True, slots=True)
class EffectFailed:
    """An effect failed; ``message`` is one line for people, naming the file."""

    message: str


Outcome = PathLoaded | StateSaved | EffectFailed


@dataclass(frozen=True, slots=True)
class Pending:
    """A request waiting for its effect: run ``effect`` off the loop, then hand the outcome to
    :meth:`ControlHandler.complete` (from the loop), which returns the reply line."""

    effect: Effect
    request_id: object
    cmd: str
    result: Mapping[str, object]
    """The reply's fields known before the effect (law/gains/geometry)."""


@dataclass(frozen=True, slots=True)
class _Deferred:
    """What a command method returns when its reply waits for an effect."""

    effect: Effect
    result: Mapping[str, object]


@dataclass(frozen=True, slots=True)
class RestoreOutcome:
    """What :meth:`ControlHandler.restore` did at start-up, for the daemon's log.

    ``reload``: the state file names a path; the daemon runs this effect off the loop and hands
    the outcome to :meth:`ControlHandler.restore_path`."""

    applied: bool
    message: str
    reload: LoadPath | None = None


# --------------------------------------------------------------------------------------------
# Encoding


def _clean(value: object) -> object:
    """JSON-safe copy: non-finite floats become null (NaN never goes on the wire)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


_INTERNAL_LINE: Final = (
    b'{"id":null,"ok":false,"cmd":null,"error":{"code":"internal_error",'
    b'"message":"reply could not be encoded"}}\n'
)


def _encode(body: Mapping[str, object]) -> bytes:
    try:
        text = json.dumps(_clean(dict(body)), allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError, RecursionError):
        return _INTERNAL_LINE
    return text.encode("ascii") + b"\n"


def error_line(
    code: ErrorCode,
    message: str,
    *,
    request_id: object = None,
    cmd: str | None = None,
    details: Mapping[str, object] | None = None,
) -> bytes:
    """One error reply line (also used by the server for its own errors)."""
    error: dict[str, object] = {"code": code.value, "message": message}
    if details:
        error["details"] = dict(details)
    return _encode({"id": request_id, "ok": False, "cmd": cmd, "error": error})


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not valid JSON")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    result: dict[str, Any] = {}
    for key, value in pairs:
        if key in result:
            raise ValueError(f"duplicate key {key!r}")
        result[key] = value
    return result


# --------------------------------------------------------------------------------------------
# Request fields

_T = TypeVar("_T")


class _Fields:
    """The fields of one request object, read strictly (type, range, no unknown keys)."""

    def __init__(self, data: Mapping[str, object]) -> None:
        self._data = data
        self._seen: set[str] = {"id", "cmd"}

    def has(self, name: str) -> bool:
        return name in self._data

    def _get(self, name: str) -> object:
        self._seen.add(name)
        return self._data[name]

    def _typed(self, name: str, accept: Callable[[object], TypeGuard[_T]], expected: str) -> _T:
        """The field ``name`` if present and ``expected`` (``accept``), else BAD_REQUEST."""
        if name not in self._data:
            raise _RejectedError(ErrorCode.BAD_REQUEST, f"{name}: missing")
        value = self._get(name)
        if not accept(value):
            raise _RejectedError(
                ErrorCode.BAD_REQUEST, f"{name}: must be {expected}, got {_type_name(value)}"
            )
        return value

    def number(
        self, name: str, *, low: float, high: float, low_open: bool = False, unit: str = ""
    ) -> float:
        value = self._typed(name, is_real, "a number")
        try:
            number = float(value)
        except OverflowError:
            raise _RejectedError(ErrorCode.OUT_OF_RANGE, f"{name}: too large") from None
        suffix = f" {unit}" if unit else ""
        if not math.isfinite(number):
            raise _RejectedError(ErrorCode.OUT_OF_RANGE, f"{name}: must be finite")
        too_low = number <= low if low_open else number < low
        if too_low or number > high:
            bracket = "(" if low_open else "["
            raise _RejectedError(
                ErrorCode.OUT_OF_RANGE,
                f"{name}: must be in {bracket}{low:g}, {high:g}]{suffix}, got {number:.6g}",
            )
        return number

    def string(self, name: str, *, max_length: int) -> str:
        value = self._typed(name, _is_str, "a string")
        if len(value) > max_length:
            raise _RejectedError(
                ErrorCode.BAD_REQUEST, f"{name}: longer than {max_length} characters"
            )
        return value

    def boolean(self, name: str) -> bool:
        return self._typed(name, _is_bool, "true or false")

    def finish(self) -> None:
        unknown = sorted(set(self._data) - self._seen)
        if unknown:
            shown = ", ".join(repr(k[:40]) for k in unknown[:5])
            raise _RejectedError(ErrorCode.BAD_REQUEST, f"unknown field(s): {shown}")


def _is_str(value: object) -> TypeGuard[str]:
    return isinstance(value, str)


def _is_bool(value: object) -> TypeGuard[bool]:
    return isinstance(value, bool)


def _type_name(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "object"
    return type(value).__name__  # pragma: no cover - json yields only the above


# --------------------------------------------------------------------------------------------
# Views of the core's state


def _deg(value: float | None) -> float | None:
    return None if value is None else math.degrees(value)


def _geometry_view(geometry: ImplementGeometry) -> dict[str, object]:
    return {
        "name": geometry.name,
        "description": geometry.description,
        "ts": geometry.ts,
        "ty": geometry.ty,
        "reach": geometry.reach,
    }


def _regulates(law: LawName) -> str:
    return "O" if law is LawName.CLASSICAL else "T"


def _law_effect(law: LawName, implement: ImplementGeometry) -> str:
    if law is LawName.CLASSICAL:
        return (
            "regulates the rear axle O onto the path: the implement stays offset "
            f"(y_T about Ty = {implement.ty:+.3f} m on straights, more in curves)"
        )
    if law is LawName.LINE_SHIFT:
        return (
            f"shifts the line by -Ty = {-implement.ty:+.3f} m: the implement is on the path on "
            "straights, Ts is ignored (lever-arm error in curves)"
        )
    return "regulates the implement point T onto the path (straights and curves)"


def _settling(law: LawName, gains: Gains, implement: ImplementGeometry) -> float | None:
    """5 % settling distance (m) from a 1 m error for the active law, Ts kept (eq. CharBS,
    core.stability); None for the laws it does not model (predictive, mpc) or unstable."""
    try:
        distance = settling_distance(law, gains, implement)
    except (ImplementdError, ArithmeticError, ValueError):
        return None
    return distance if distance is not None and math.isfinite(distance) else None


def _h5_view(h5: H5Policy) -> dict[str, object]:
    radius = h5.tightest.radius
    return {
        "ok": h5.ok,
        "holds": h5.holds,
        "needed": h5.needed,
        "reach": h5.implement.reach,
        "min_radius": radius if math.isfinite(radius) else None,
        "at_s": h5.tightest.s if math.isfinite(radius) else None,
        "message": h5.message,
    }


def _h5_rejection(h5: H5Policy, hint: str = "") -> _RejectedError:
    return _RejectedError(
        ErrorCode.H5_VIOLATED, f"law {h5.law.value} needs H5: {h5.message}{hint}", _h5_view(h5)
    )


def _faults_view(faults: frozenset[Fault]) -> dict[str, object]:
    """``faults`` in Fault order, each root or the symptom of which roots, and the roots."""
    roots = root_faults(faults)
    ordered = [fault for fault in Fault if fault in faults]
    return {
        "faults": [
            {
                "name": fault.value,
                "description": fault.description,
                "root": fault in roots,
                "symptom_of": [r.value for r in ordered if r in roots and fault in IMPLIED[r]],
            }
            for fault in ordered
        ],
        "root_faults": [fault.value for fault in ordered if fault in roots],
    }


def _path_view(core: Connection) -> dict[str, object] | None:
    controller = core.controller
    if controller is None:
        return None
    path = controller.path
    snap = core.snapshot
    h5 = controller.h5()
    radius = h5.tightest.radius
    return {
        "name": path.name,
        "length": path.length,
        "s": snap.s if snap is not None else None,
        "max_abs_curvature": path.max_abs_curvature,
        "min_radius": radius if math.isfinite(radius) else None,
        "h5_ok": h5.ok,
        "h5": _h5_view(h5),
    }


# --------------------------------------------------------------------------------------------
# The handler


class ControlHandler:
    """Answers control requests against a live core; see the module docstring for the protocol.

    ``presets`` maps names to geometries (:func:`implementd.formats.presets.load_presets`);
    ``state_file`` (optional) names the state file: each accepted law/gains/geometry change then
    returns a :class:`PersistState` effect (None: nothing is saved, ``"persisted": false``).
    ``audit`` (optional) is called after every request that changes or tries to change
    something (engage, disengage, law, gains, geometry, path), accepted or not, with the command
    and the reply's fields, so the daemon can log who changed what (a raising callback is
    ignored: it must not turn a done change into an error reply).
    """

    def __init__(
        self,
        core: Connection,
        presets: Mapping[str, ImplementGeometry],
        *,
        state_file: str | None,
        audit: Callable[[str, Mapping[str, object]], None] | None = None,
        control_rate: float = 50.0,
    ) -> None:
        self.core = core
        self.audit = audit
        self.control_rate = control_rate  # Hz: what law_refusal checks mpc's budget and
        # predictive's sampled loop against
        self.presets = presets
        self.state_file = state_file
        self.counters: Counter[str] = Counter()
        self._state_problem: str | None = None
        self._loading: str | None = None
        self._path_record: PathRecord | None = None  # the installed path, as saved
        self._restoring: PathRecord | None = None  # the saved path being reloaded at start
        self._commands: dict[str, Callable[[_Fields, float], dict[str, object] | _Deferred]] = {
            "status": self._status,
            "engage": self._engage,
            "disengage": self._disengage,
            "law": self._law,
            "slip": self._slip,
            "gains": self._gains,
            "geometry": self._geometry,
            "presets": self._presets,
            "path": self._path,
        }

    @property
    def commands(self) -> tuple[str, ...]:
        return tuple(self._commands)

    # -- entry points -------------------------------------------------------------------------

    @property
    def loading(self) -> str | None:
        """The path file being loaded (a :class:`LoadPath` not yet completed), if any."""
        return self._loading

    def handle_line(self, line: bytes, now: float) -> bytes | Pending:
        """One request line in; one reply line (ending in b"\\n") out, or a :class:`Pending`
        whose effect must run before :meth:`complete` gives the reply. Never raises."""
        request_id: object = None
        cmd: str | None = None
        try:
            self.counters["requests"] += 1
            request = self._parse(line)
            request_id = self._request_id(request)
            raw_cmd = request.get("cmd")
            if not isinstance(raw_cmd, str):
                raise _RejectedError(
                    ErrorCode.BAD_REQUEST,
                    "cmd: missing" if raw_cmd is None else "cmd: must be a string",
                )
            handler = self._commands.get(raw_cmd)
            if handler is None:
                raise _RejectedError(
                    ErrorCode.UNKNOWN_COMMAND,
                    f"unknown command {raw_cmd[:40]!r} (one of {', '.join(self._commands)})",
                )
            cmd = raw_cmd
            self.counters[f"cmd.{cmd}"] += 1
            result = handler(_Fields(request), now)
            if isinstance(result, _Deferred):
                self.counters["effects"] += 1
                return Pending(result.effect, request_id, cmd, result.result)
            return self._success(request_id, cmd, result)
        except _RejectedError as rejected:
            return self._rejection(request_id, cmd, rejected)
        except Exception as err:  # the socket must survive any bug behind it
            return self._internal(request_id, cmd, err)

    def complete(self, pending: Pending, outcome: Outcome, now: float) -> bytes | Pending:
        """The reply to a :class:`Pending` request once its effect has run (call it on the
        loop, between ticks: a loaded path is installed here), or one more :class:`Pending`
        (an installed path is then saved to the state file: a :class:`PersistState`). Never
        raises."""
        request_id, cmd = pending.request_id, pending.cmd
        try:
            effect = pending.effect
            if isinstance(effect, LoadPath):
                if self._loading == effect.file:
                    self._loading = None
                loaded = self._path_loaded(outcome, effect.file)
                if isinstance(loaded, _Deferred):
                    self.counters["effects"] += 1
                    return Pending(loaded.effect, request_id, cmd, loaded.result)
                result = loaded
            else:
                result = {**pending.result, **self._persisted(outcome)}
            return self._success(request_id, cmd, result)
        except _RejectedError as rejected:
            return self._rejection(request_id, cmd, rejected)
        except Exception as err:  # the socket must survive any bug behind it
            return self._internal(request_id, cmd, err)

    def _success(self, request_id: object, cmd: str, result: Mapping[str, object]) -> bytes:
        self._audit(cmd, {"ok": True, **result})
        return _encode({"id": request_id, "ok": True, "cmd": cmd, **result})

    def _rejection(self, request_id: object, cmd: str | None, rejected: _RejectedError) -> bytes:
        self.counters[f"error.{rejected.code.value}"] += 1
        if cmd is not None:
            self._audit(
                cmd, {"ok": False, "code": rejected.code.value, "message": rejected.message}
            )
        return error_line(
            rejected.code,
            rejected.message,
            request_id=request_id,
            cmd=cmd,
            details=rejected.details,
        )

    def _internal(self, request_id: object, cmd: str | None, err: Exception) -> bytes:
        self.counters["error.internal_error"] += 1
        return error_line(
            ErrorCode.INTERNAL_ERROR,
            f"{type(err).__name__}: {err}"[:500],
            request_id=request_id,
            cmd=cmd,
        )

    def _audit(self, cmd: str, fields: Mapping[str, object]) -> None:
        if self.audit is None or cmd not in _AUDITED:
            return
        try:
            self.audit(cmd, fields)
        except Exception:
            self.counters["audit_failed"] += 1

    def restore(self, state: PersistedState | None, problem: str | None = None) -> RestoreOutcome:
        """Install the saved law, gains and geometry over the configured ones (at start-up).

        ``state`` is what the state file held (None: nothing, or nothing usable, ``problem``
        saying why); the daemon reads the file before its loop runs. When the saved geometry
        violates H5 on the loaded path, the configured geometry is kept (and said so); the saved
        law and gains are still restored.
        """
        if self.state_file is None:
            return RestoreOutcome(False, "no state file configured")
        if state is None:
            self._state_problem = problem
            return RestoreOutcome(False, problem or f"no saved state in {self.state_file}")
        reload: LoadPath | None = None
        path_note = ""
        if state.path is not None:
            # The operator's last path, or none: never the configured one in its place.
            if self.core.controller is not None:
                self.core.unload_path()
                path_note = "; the configured path is not used"
            self._restoring = state.path
            self._loading = state.path.file
            reload = LoadPath(state.path.file)
            path_note = f"; reloading path {state.path.file}{path_note}"
        current = self.core.settings
        candidate = replace(current, law=state.law, gains=state.gains, implement=state.implement)
        message = (
            f"restored law {state.law.value}, implement {state.implement.name} "
            f"(Ts {state.implement.ts:+.3f} m, Ty {state.implement.ty:+.3f} m) "
            f"from {self.state_file}"
        )
        controller = self.core.controller
        if controller is not None:
            h5 = controller.h5(state.implement, state.law)
            if not h5.ok:
                candidate = replace(candidate, implement=current.implement)
                message = (
                    f"restored law {state.law.value} and gains from {self.state_file}; kept the "
                    f"configured implement {current.implement.name}: {h5.message}"
                )
        refusal = self._refusal(candidate)
        if refusal is not None:
            # Saved by an older version or with other limits: never install an unstable loop.
            return RestoreOutcome(
                False,
                f"kept the configured law, gains and implement; the saved ones in "
                f"{self.state_file} are refused: {refusal.message}",
            )
        self.core.apply_settings(candidate)
        return RestoreOutcome(True, message + path_note, reload)

    def restore_path(self, outcome: Outcome) -> RestoreOutcome:
        """Install the path the state file names, once reloaded (:attr:`RestoreOutcome.reload`),
        if its content still has the recorded SHA-256 and it passes the checks of ``path``;
        otherwise no path is installed and the message says why (call it on the loop)."""
        record = self._restoring
        if record is None:
            return RestoreOutcome(False, "no saved path is being restored")
        self._restoring = None
        if self._loading == record.file:
            self._loading = None
        not_restored = f"path {record.file} not restored, no path loaded (ctl path to load one)"
        if isinstance(outcome, PathLoaded) and outcome.sha256 != record.sha256:
            now = "unknown" if outcome.sha256 is None else outcome.sha256[:12]
            return RestoreOutcome(
                False,
                f"{not_restored}: its content changed since it was loaded (sha256 "
                f"{now}..., saved {record.sha256[:12]}...)",
            )
        try:
            view = self._install(outcome)
        except _RejectedError as rejected:
            return RestoreOutcome(False, f"{not_restored}: {rejected.message}")
        self._path_record = record
        return RestoreOutcome(
            True,
            f"restored path {view['name']} ({view['length']:.1f} m) from {record.file} "
            f"(sha256 {record.sha256[:12]}... as saved)",
        )

    # -- parsing ------------------------------------------------------------------------------

    def _parse(self, line: bytes) -> dict[str, object]:
        if len(line) > MAX_LINE_BYTES:
            raise _RejectedError(
                ErrorCode.LINE_TOO_LONG, f"request longer than {MAX_LINE_BYTES} bytes"
            )
        try:
            text = line.decode("utf-8")
        except UnicodeDecodeError:
            raise _RejectedError(ErrorCode.BAD_JSON, "request is not UTF-8 text") from None
        text = text.strip()
        if not text:
            raise _RejectedError(ErrorCode.BAD_JSON, "empty request")
        try:
            data = json.loads(
                text, parse_constant=_reject_constant, object_pairs_hook=_no_duplicates
            )
        except RecursionError:
            raise _RejectedError(ErrorCode.BAD_JSON, "request nested too deeply") from None
        except ValueError as err:
            raise _RejectedError(ErrorCode.BAD_JSON, f"not valid JSON: {err}"[:300]) from None
        if not isinstance(data, dict):
            raise _RejectedError(
                ErrorCode.BAD_REQUEST, f"request must be a JSON object, got {_type_name(data)}"
            )
        return data

    @staticmethod
    def _request_id(request: Mapping[str, object]) -> object:
        value = request.get("id")
        if value is None:
            return None
        if isinstance(value, int) and not isinstance(value, bool):
            if abs(value) < _MAX_SAFE_INT:
                return value
            raise _RejectedError(ErrorCode.BAD_REQUEST, "id: integers must be below 2^53 in size")
        if isinstance(value, str) and len(value) <= MAX_ID_LENGTH:
            return value
        raise _RejectedError(
            ErrorCode.BAD_REQUEST,
            f"id: must be an integer, a string of at most {MAX_ID_LENGTH} characters or null",
        )

    # -- commands -----------------------------------------------------------------------------

    def _status(self, fields: _Fields, now: float) -> dict[str, object]:
        fields.finish()
        core = self.core
        settings = core.settings
        snap = core.snapshot
        flat: dict[str, Any] = {} if snap is None else snap.as_dict()
        tick_age = None if snap is None else now - snap.at
        deviation = {
            "y": flat.get("lateral"),
            "theta_deg": _deg(flat.get("angular")),
            "y_t": flat.get("tool_lateral"),
            "s": flat.get("s"),
            "c": flat.get("curvature"),
            "path_status": flat.get("path_status"),
        }
        command_view = {
            "angle_deg": _deg(flat.get("angle")),
            "enabled": flat.get("enabled", False),
            "kind": flat.get("command_kind"),
            "law_angle_deg": _deg(flat.get("law_angle")),
            "measured_angle_deg": _deg(flat.get("measured_angle")),
            "saturated": flat.get("saturated"),
            "cannot_command": flat.get("cannot_command"),
        }
        counters = core.counters()
        return {
            "mode": core.mode.value,
            **_faults_view(snap.faults if snap is not None else frozenset()),
            "law_reason": flat.get("law_reason"),
            "fix_quality": flat.get("fix_quality"),
            "deviation": deviation,
            "command": command_view,
            "law": settings.law.value,
            "gains": settings.gains.flat(),
            "geometry": _geometry_view(settings.implement),
            "tool_error_source": settings.tool_error.value,
            "slip_compensation": settings.slip_compensation,
            "path": _path_view(core),
            "counters": dict(sorted({**counters.gnss, **counters.core}.items())),
            "can": _can_view(core),
            "requests": {str(k): int(v) for k, v in sorted(self.counters.items())},
            "tick_age": tick_age,
            "state": {
                "file": self.state_file,
                "problem": self._state_problem,
                "path_file": None if self._path_record is None else self._path_record.file,
            },
        }

    def _engage(self, fields: _Fields, now: float) -> dict[str, object]:
        fields.finish()
        result = self.core.request_engage(now)
        if not result.accepted:
            reasons = list(result.reasons)
            raise _RejectedError(
                ErrorCode.REFUSED,
                f"engage refused in mode {result.mode.value}"
                + (f": {'; '.join(reasons)}" if reasons else ""),
                {
                    "mode": result.mode.value,
                    "faults": sorted(f.value for f in result.faults),
                    "reasons": reasons,
                },
            )
        return {"mode": result.mode.value}

    def _disengage(self, fields: _Fields, now: float) -> dict[str, object]:
        fields.finish()
        result = self.core.request_disengage(now)
        if not result.accepted:  # pragma: no cover - the supervisor accepts it in every mode
            raise _RejectedError(
                ErrorCode.REFUSED,
                f"disengage refused in mode {result.mode.value}",
                {"mode": result.mode.value, "reasons": list(result.reasons)},
            )
        return {"mode": result.mode.value}

    def _law(self, fields: _Fields, now: float) -> dict[str, object] | _Deferred:
        name = fields.string("law", max_length=64)
        fields.finish()
        if name == "optimal":
            raise _RejectedError(
                ErrorCode.UNKNOWN_LAW,
                "'optimal' is the offline limit (implementd sim --law optimal), not a law",
            )
        try:
            law = LawName(name)
        except ValueError:
            raise _RejectedError(
                ErrorCode.UNKNOWN_LAW,
                f"unknown law {name!r} (one of {', '.join(law.value for law in LawName)})",
            ) from None
        old = self.core.settings
        new = replace(old, law=law)
        self._check_loop(new, f"law {law.value}")
        controller = self.core.controller
        if controller is not None and not (h5 := controller.h5(law=law)).ok:
            raise _h5_rejection(h5)
        self.core.apply_settings(new)
        return self._persist(
            new,
            {
                "law": {"old": old.law.value, "new": law.value},
                "regulates": _regulates(law),
                "effect": _law_effect(law, new.implement),
            },
        )

    def _slip(self, fields: _Fields, now: float) -> dict[str, object]:
        on = fields.boolean("compensation")
        fields.finish()
        old = self.core.settings
        self.core.apply_settings(replace(old, slip_compensation=on))
        return {"slip": {"old": old.slip_compensation, "new": on}}

    def _gains(self, fields: _Fields, now: float) -> dict[str, object] | _Deferred:
        old = self.core.settings
        given = {
            key: fields.number(key, low=r.low, high=r.high, low_open=r.low_open)
            for key, r in Gains.RANGES.items()
            if fields.has(key)
        }
        match_classical = (
            fields.boolean("match_classical") if fields.has("match_classical") else False
        )
        fields.finish()
        if not given and not match_classical:
            raise _RejectedError(
                ErrorCode.BAD_REQUEST,
                "gains: give at least one of k_y, k_theta, kp, kd (or match_classical)",
            )
        if match_classical and ("kp" in given or "kd" in given):
            raise _RejectedError(ErrorCode.BAD_REQUEST, "gains: match_classical excludes kp and kd")
        current = old.gains.flat()
        values = {**current, **given}
        try:
            backstepping = BacksteppingGains(k_y=values["k_y"], k_theta=values["k_theta"])
            classical = (
                ClassicalGains.matching(backstepping)
                if match_classical
                else ClassicalGains(kp=values["kp"], kd=values["kd"])
            )
        except ImplementdError as err:
            raise _RejectedError(ErrorCode.OUT_OF_RANGE, str(err)) from None
        gains = Gains(classical=classical, backstepping=backstepping)
        new = replace(old, gains=gains)
        self._check_loop(new, "gains")
        self.core.apply_settings(new)
        return self._persist(
            new,
            {
                "gains": {"old": current, "new": gains.flat()},
                "settling_distance": {
                    "law": old.law.value,
                    "old": _settling(old.law, old.gains, old.implement),
                    "new": _settling(old.law, gains, old.implement),
                },
            },
        )

    def _geometry(self, fields: _Fields, now: float) -> dict[str, object] | _Deferred:
        geometry = self._requested_geometry(fields)
        old = self.core.settings
        controller = self.core.controller
        h5_view: dict[str, object] | None = None
        if controller is not None:
            h5 = controller.h5(geometry)
            h5_view = _h5_view(h5)
            if not h5.ok:
                raise _h5_rejection(h5)
        self._check_loop(replace(old, implement=geometry), "geometry")
        preview = self._tool_preview(old, geometry)
        limit = self.core.config.supervisor.max_tool_lateral
        if (
            self.core.mode is Mode.ENGAGED
            and preview is not None
            and isinstance(new_yt := preview.get("y_t_new"), float)
            and abs(new_yt) > limit
        ):
            raise _RejectedError(
                ErrorCode.WOULD_FAULT,
                f"while engaged, the new geometry puts y_T at {new_yt:+.3f} m, beyond the "
                f"{limit:.3f} m tool-deviation limit: the supervisor would fault and drop "
                "steering at the next tick; disengage, change, re-engage",
                {"tool_error": preview},
            )
        new = replace(old, implement=geometry)
        self.core.apply_settings(new)
        return self._persist(
            new,
            {
                "geometry": {
                    "old": _geometry_view(old.implement),
                    "new": _geometry_view(geometry),
                },
                "h5": h5_view,
                "tool_error": preview,
            },
        )

    def _requested_geometry(self, fields: _Fields) -> ImplementGeometry:
        if fields.has("preset"):
            name = fields.string("preset", max_length=64)
            if any(fields.has(key) for key in ("ts", "ty", "name", "description")):
                raise _RejectedError(
                    ErrorCode.BAD_REQUEST, "geometry: give either preset or ts/ty, not both"
                )
            fields.finish()
            preset = self.presets.get(name)
            if preset is None:
                known = ", ".join(sorted(self.presets)) or "none loaded"
                raise _RejectedError(
                    ErrorCode.UNKNOWN_PRESET, f"unknown preset {name!r} (known: {known})"
                )
            return preset
        if not (fields.has("ts") and fields.has("ty")):
            raise _RejectedError(
                ErrorCode.BAD_REQUEST, "geometry: give ts and ty (metres), or preset"
            )
        ts_range, ty_range = ImplementGeometry.RANGES["ts"], ImplementGeometry.RANGES["ty"]
        ts = fields.number("ts", low=ts_range.low, high=ts_range.high, unit=ts_range.unit)
        ty = fields.number("ty", low=ty_range.low, high=ty_range.high, unit=ty_range.unit)
        name = fields.string("name", max_length=64) if fields.has("name") else "custom"
        if not valid_preset_name(name):
            raise _RejectedError(
                ErrorCode.BAD_REQUEST,
                "name: lower-case letters, digits, '.', '_', '-'; at most 64 characters",
            )
        description = (
            fields.string("description", max_length=MAX_DESCRIPTION)
            if fields.has("description")
            else ""
        )
        fields.finish()
        try:
            return ImplementGeometry(ts=ts, ty=ty, name=name, description=description)
        except ImplementdError as err:  # pragma: no cover - the ranges above are tighter
            raise _RejectedError(ErrorCode.OUT_OF_RANGE, str(err)) from None

    def _tool_preview(
        self, old: ControlSettings, geometry: ImplementGeometry
    ) -> dict[str, object] | None:
        """y_T now (eq. RelationEcart) with the old and the new geometry, from the last tick."""
        snap = self.core.snapshot
        if snap is None or snap.lateral is None or snap.angular is None or snap.curvature is None:
            return None
        y, theta, c = snap.lateral, snap.angular, snap.curvature
        y_t_old = tool_lateral_local_circle(y, theta, c, old.implement)
        y_t_new = tool_lateral_local_circle(y, theta, c, geometry)
        change = y_t_new - y_t_old if y_t_old is not None and y_t_new is not None else None
        engaged = self.core.mode is Mode.ENGAGED
        return {
            "y": y,
            "theta_deg": math.degrees(theta),
            "c": c,
            "y_t_old": y_t_old,
            "y_t_new": y_t_new,
            "change": change,
            "limit": self.core.config.supervisor.max_tool_lateral,
            "effect": _geometry_effect(old.law, engaged, y_t_old, y_t_new, geometry),
        }

    def _presets(self, fields: _Fields, now: float) -> dict[str, object]:
        fields.finish()
        controller = self.core.controller
        settings = self.core.settings
        return {
            "presets": [
                {
                    "name": preset.name,
                    "description": preset.description,
                    "ts": preset.ts,
                    "ty": preset.ty,
                    "h5_ok": controller.h5_ok(preset) if controller is not None else None,
                    # the law and gains in force with this implement (core.selection)
                    "stable": self._refusal(replace(settings, implement=preset)) is None,
                }
                for _, preset in sorted(self.presets.items())
            ],
            "active": self.core.settings.implement.name,
        }

    def _path(self, fields: _Fields, now: float) -> _Deferred:
        file = fields.string("file", max_length=MAX_FILE_LENGTH)
        fields.finish()
        if "\x00" in file or not file.startswith("/"):
            raise _RejectedError(
                ErrorCode.BAD_REQUEST,
                "file: must be an absolute path (the daemon's working directory is not yours)",
            )
        if self.core.mode is Mode.ENGAGED:
            raise _RejectedError(
                ErrorCode.NOT_WHILE_ENGAGED, "cannot change the path while engaged; disengage"
            )
        if self._loading is not None:
            raise _RejectedError(
                ErrorCode.BUSY,
                f"another path is loading ({self._loading}); wait for its reply, then retry",
            )
        self._loading = file
        return _Deferred(LoadPath(file), {})

    def _path_loaded(self, outcome: Outcome, file: str) -> dict[str, object] | _Deferred:
        """Install the loaded path (:meth:`_install`), then save it with the settings."""
        view = self._install(outcome)
        assert isinstance(outcome, PathLoaded)  # _install refuses anything else
        digest = outcome.sha256
        self._path_record = PathRecord(file, digest) if digest is not None else None
        return self._persist(self.core.settings, {"path": view})

    def _install(self, outcome: Outcome) -> dict[str, Any]:
        """Check the loaded path against the state now (between ticks), then install it."""
        if isinstance(outcome, EffectFailed):
            raise _RejectedError(ErrorCode.PATH_INVALID, outcome.message[:500])
        if not isinstance(outcome, PathLoaded):
            raise _RejectedError(
                ErrorCode.INTERNAL_ERROR, f"path load ended with {type(outcome).__name__}"
            )
        path = outcome.path
        if path.datum is None:
            raise _RejectedError(
                ErrorCode.PATH_INVALID,
                f"path '{path.name}' has no datum: GNSS positions cannot be placed on it",
            )
        if self.core.mode is Mode.ENGAGED:
            raise _RejectedError(
                ErrorCode.NOT_WHILE_ENGAGED,
                "engaged while the path was loading: the old path stays; disengage, then load",
            )
        settings = self.core.settings
        h5 = h5_policy(settings.law, settings.implement, tightest(path))
        if not h5.ok:
            raise _h5_rejection(h5, "; select another implement or law first")
        try:
            self.core.load_path(path)
        except ImplementdError as err:  # pragma: no cover - the datum was checked above
            raise _RejectedError(ErrorCode.PATH_INVALID, str(err)) from None
        view = _path_view(self.core)
        assert view is not None  # a path was just installed
        return view

    # -- validation ---------------------------------------------------------------------------

    def _refusal(self, settings: ControlSettings) -> _RejectedError | None:
        """Why ``settings`` may not be installed (core.selection.check_law), or None."""
        try:
            check_law(
                settings.law,
                settings.gains,
                settings.implement,
                self.control_rate,
                predictive=settings.predictive,
                min_damping=self.core.config.control.min_damping,
            )
        except UnstableSettingsError as err:
            details = {"key": err.key.rpartition(".")[2], "limit": err.limit}
            return _RejectedError(ErrorCode.UNSTABLE, err.reason, details)
        except ConfigError as err:
            return _RejectedError(ErrorCode.REFUSED, err.reason)
        return None

    def _check_loop(self, settings: ControlSettings, what: str) -> None:
        refusal = self._refusal(settings)
        if refusal is not None:
            raise _RejectedError(refusal.code, f"{what}: {refusal.message}", refusal.details)

    # -- persistence --------------------------------------------------------------------------

    def _persist(
        self, settings: ControlSettings, result: dict[str, object]
    ) -> dict[str, object] | _Deferred:
        """The reply to an installed change: after a PersistState effect when there is a file."""
        if self.state_file is None:
            return {**result, "persisted": False}
        state = PersistedState(
            law=settings.law,
            gains=settings.gains,
            implement=settings.implement,
            path=self._path_record,
        )
        return _Deferred(PersistState(state), result)

    def _persisted(self, outcome: Outcome) -> dict[str, object]:
        if isinstance(outcome, StateSaved):
            self._state_problem = None
            return {"persisted": True}
        self.counters["state_save_failed"] += 1
        reason = outcome.message if isinstance(outcome, EffectFailed) else repr(outcome)
        self._state_problem = reason
        return {
            "persisted": False,
            "warning": f"applied, but not saved ({reason}): it will not survive a restart",
        }


def _geometry_effect(
    law: LawName,
    engaged: bool,
    y_t_old: float | None,
    y_t_new: float | None,
    geometry: ImplementGeometry,
) -> str:
    if y_t_new is None:
        return "y_T is undefined by the local-circle formula at this pose (|c| too large)"
    old_text = f"{y_t_old:+.3f} m" if y_t_old is not None else "undefined"
    jump = f"y_T goes from {old_text} to {y_t_new:+.3f} m at the next tick"
    if not engaged:
        return f"not engaged: {jump}; nothing is commanded until engage"
    if law is LawName.CLASSICAL:
        return (
            f"{jump}; the classical law regulates the rear axle, so the implement stays offset "
            f"(about Ty = {geometry.ty:+.3f} m on straights)"
        )
    if law is LawName.LINE_SHIFT:
        return f"{jump}; the line shifts by -Ty = {-geometry.ty:+.3f} m and the law converges to it"
    return f"{jump}; the law steers the implement back onto the path"


def _can_view(core: Connection) -> dict[str, object]:
    """CAN health for operators: bus state and what was rejected, per reason."""
    counters = core.counters()
    return {
        "bus_state": core.bus_health.state.value,
        "error_frames": int(counters.bus["error_frames"]),
        "send_failed": int(counters.bus["send_failed"]),
        "rejected": dict(counters.can_rejected),
    }
