"""``implementd ctl``: talk to a running daemon over its control socket.

One request per invocation (``status --watch`` repeats ``status`` on one connection). The wire
protocol is documented in :mod:`implementd.protocol.control`. Human-readable output by default;
``--json`` prints the daemon's reply line as is (one line per refresh with ``--watch``).

Exit codes: 0 the request was carried out; 1 the daemon rejected it (the reply's error code and
message go to stderr; with ``--json`` the reply on stdout is all that is printed); 2 the daemon
cannot be reached, the reply is not understood, or bad usage (a NaN or infinite number
included), one line on stderr; with ``--json``, when the daemon cannot be reached or its reply
is not understood, one JSON object on stdout instead, shaped as the daemon's refusals
(``{"id": null, "ok": false, "cmd": ..., "error": {"code": "unreachable", "message": ...}}``,
:func:`client_error`), nothing on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import socket
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, TextIO

from implementd.core.laws import LawName
from implementd.errors import CtlError, UsageError

DEFAULT_SOCKET = "/run/implementd/control.sock"
DEFAULT_TIMEOUT = 5.0
# A path load (read, smooth, index) takes seconds for 10^6 points; the reply comes after it.
PATH_TIMEOUT = 300.0
EXIT_OK = 0
EXIT_REJECTED = 1
EXIT_UNAVAILABLE = 2
MAX_REPLY_BYTES = 4 * 1024 * 1024
# ``ctl --json``'s own error codes, when there is no daemon reply (docs/control-protocol.md)
UNREACHABLE = "unreachable"
CONNECTION_LOST = "connection_lost"
CLEAR_SCREEN = "\x1b[H\x1b[2J"

FIX_NAMES = {
    0: "no fix",
    1: "GPS",
    2: "DGPS",
    3: "PPS",
    4: "RTK fixed",
    5: "RTK float",
    6: "dead reckoning",
    7: "manual",
    8: "simulation",
}


# --------------------------------------------------------------------------------------------
# Arguments


def _common(parser: argparse.ArgumentParser, *, suppress: bool) -> None:
    """--socket/--json/--timeout, accepted before or after the subcommand."""
    default: Any = argparse.SUPPRESS
    parser.add_argument(
        "--socket",
        default=default if suppress else DEFAULT_SOCKET,
        metavar="PATH",
        help=f"control socket of the daemon (default {DEFAULT_SOCKET})",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        default=default if suppress else False,
        help="print the daemon's JSON reply instead of text (for scripts)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=default if suppress else None,
        metavar="S",
        help=f"seconds to wait for the daemon (default 5; {PATH_TIMEOUT:g} for path: the reply"
        " comes once the file is loaded)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``implementd ctl``; the request is built by :func:`run`."""
    _common(parser, suppress=False)
    sub = parser.add_subparsers(dest="ctl_command", required=True, metavar="COMMAND")

    status = sub.add_parser("status", help="mode, faults, deviations, command, settings")
    _common(status, suppress=True)
    status.add_argument("--watch", action="store_true", help="refresh until interrupted")
    status.add_argument(
        "--interval", type=float, default=0.5, metavar="S", help="refresh period (default 0.5 s)"
    )
    status.add_argument("--count", type=int, metavar="N", help="stop after N refreshes")

    for name, text in (("engage", "start steering"), ("disengage", "stop steering")):
        _common(sub.add_parser(name, help=text), suppress=True)

    law = sub.add_parser("law", help="select the control law")
    _common(law, suppress=True)
    law.add_argument("name", choices=[law.value for law in LawName], help="law")

    slip = sub.add_parser("slip", help="sliding compensation of the laws on or off")
    _common(slip, suppress=True)
    slip.add_argument("state", choices=("on", "off"), help="extended-model laws (on) or plain")

    gains = sub.add_parser("gains", help="set control gains (absent ones are kept)")
    _common(gains, suppress=True)
    gains.add_argument("--k-y", type=float, dest="k_y", metavar="1/m", help="backstepping k_y")
    gains.add_argument(
        "--k-theta", type=float, dest="k_theta", metavar="1/m", help="backstepping k_theta"
    )
    gains.add_argument("--kp", type=float, metavar="1/m^2", help="classical family Kp")
    gains.add_argument("--kd", type=float, metavar="1/m", help="classical family Kd")
    gains.add_argument(
        "--match-classical",
        action="store_true",
        help="set Kp = k_theta k_y and Kd = k_theta (same linearised poles as backstepping)",
    )

    path = sub.add_parser("path", help="load a path file (CSV, GeoJSON, AB-line TOML)")
    _common(path, suppress=True)
    path.add_argument("file", help="path file (sent to the daemon as an absolute path)")

    geometry = sub.add_parser(
        "geometry",
        help="set the implement point: --ts M --ty M, 'use PRESET', or 'list'",
        description="Set the implement point T (Ts > 0 ahead of the rear axle, Ty > 0 left).",
    )
    _common(geometry, suppress=True)
    geometry.add_argument("--ts", type=float, metavar="M", help="Ts (m, > 0 ahead of rear axle)")
    geometry.add_argument("--ty", type=float, metavar="M", help="Ty (m, > 0 left of rear axle)")
    geometry.add_argument("--name", help="a name for this geometry (default 'custom')")
    geometry.add_argument("--description", help="a one-line description")
    gsub = geometry.add_subparsers(dest="geometry_action", metavar="{use,list}")
    use = gsub.add_parser("use", help="select a named preset")
    _common(use, suppress=True)
    use.add_argument("preset", help="preset name (config/implements/<name>.toml)")
    _common(gsub.add_parser("list", help="list the daemon's presets"), suppress=True)


_NUMBER_OPTIONS: tuple[tuple[str, str], ...] = (
    ("k_y", "--k-y"),
    ("k_theta", "--k-theta"),
    ("kp", "--kp"),
    ("kd", "--kd"),
    ("ts", "--ts"),
    ("ty", "--ty"),
)


def _check_finite(args: argparse.Namespace) -> None:
    """A NaN or an infinity is a usage error here, before anything is sent (the daemon refuses
    it too: its JSON reader rejects NaN/Infinity and every number is range-checked)."""
    for key, option in _NUMBER_OPTIONS:
        value = getattr(args, key, None)
        if value is not None and not math.isfinite(value):
            raise UsageError(f"{args.ctl_command}: {option} must be a finite number, got {value}")


def build_request(args: argparse.Namespace) -> dict[str, object]:
    """The request object for the parsed arguments (without id); raises UsageError."""
    command: str = args.ctl_command
    _check_finite(args)
    if command in ("status", "engage", "disengage"):
        return {"cmd": command}
    if command == "law":
        return {"cmd": "law", "law": args.name}
    if command == "slip":
        return {"cmd": "slip", "compensation": args.state == "on"}
    if command == "gains":
        request: dict[str, object] = {"cmd": "gains"}
        for key in ("k_y", "k_theta", "kp", "kd"):
            value = getattr(args, key)
            if value is not None:
                request[key] = value
        if args.match_classical:
            request["match_classical"] = True
        if len(request) == 1:
            raise UsageError("gains: give at least one of --k-y, --k-theta, --kp, --kd")
        return request
    if command == "path":
        if not args.file.strip():
            raise UsageError("path: the file name is empty")
        return {"cmd": "path", "file": str(Path(args.file).expanduser().resolve())}
    if command == "geometry":
        return _geometry_request(args)
    raise UsageError(f"unknown command {command!r}")  # pragma: no cover - argparse checks


def _geometry_request(args: argparse.Namespace) -> dict[str, object]:
    action = args.geometry_action
    explicit = [args.ts, args.ty, args.name, args.description]
    if action in ("use", "list"):
        if any(value is not None for value in explicit):
            raise UsageError(f"geometry {action}: --ts/--ty/--name/--description do not apply")
        if action == "list":
            return {"cmd": "presets"}
        return {"cmd": "geometry", "preset": args.preset}
    if args.ts is None or args.ty is None:
        raise UsageError("geometry: give both --ts and --ty (metres), or 'use PRESET'")
    request: dict[str, object] = {"cmd": "geometry", "ts": args.ts, "ty": args.ty}
    if args.name is not None:
        request["name"] = args.name
    if args.description is not None:
        request["description"] = args.description
    return request


# --------------------------------------------------------------------------------------------
# Client


def _connect_failure(path: str, err: OSError) -> str:
    """The one-line reason a connect to the control socket at *path* failed, with a hint."""
    if isinstance(err, FileNotFoundError):
        return f"no daemon socket at {path} (is implementd running?)"
    if isinstance(err, ConnectionRefusedError):
        return f"connection refused on {path} (daemon not running?)"
    if isinstance(err, PermissionError):
        return f"permission denied on {path} (are you in the daemon's group?)"
    return f"cannot connect to {path}: {err.strerror or err}"


class ControlClient:
    """A blocking client: one connection, requests answered in order."""

    def __init__(self, path: str | Path, *, timeout: float = 5.0) -> None:
        self.path = str(path)
        self._next_id = 1
        self._buffer = b""
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(timeout)
        try:
            sock.connect(self.path)
        except OSError as err:
            sock.close()
            raise CtlError(_connect_failure(self.path, err), UNREACHABLE) from err
        self._sock = sock

    def __enter__(self) -> ControlClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._sock.close()

    def request(self, body: Mapping[str, object]) -> dict[str, Any]:
        """Send one request (an id is added) and return the parsed reply."""
        request_id = self._next_id
        self._next_id += 1
        line = json.dumps({"id": request_id, **body}, allow_nan=False) + "\n"
        try:
            self._sock.sendall(line.encode("utf-8"))
            raw = self._read_line()
        except CtlError:
            raise  # from _read_line; an OSError itself
        except TimeoutError as err:
            raise CtlError(
                f"no reply from the daemon within {self._sock.gettimeout()} s", "no_reply"
            ) from err
        except OSError as err:
            raise CtlError(
                f"connection to the daemon lost: {err.strerror or err}", CONNECTION_LOST
            ) from err
        try:
            reply = json.loads(raw)
        except ValueError as err:
            raise CtlError(f"the daemon's reply is not JSON: {raw[:200]!r}") from err
        if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
            raise CtlError(f"the daemon's reply is not understood: {raw[:200]!r}")
        if reply.get("id") not in (request_id, None):
            raise CtlError(f"reply for request {reply.get('id')!r}, expected {request_id}")
        return reply

    def _read_line(self) -> bytes:
        while b"\n" not in self._buffer:
            if len(self._buffer) > MAX_REPLY_BYTES:
                raise CtlError("the daemon's reply is too long")
            chunk = self._sock.recv(65536)
            if not chunk:
                raise CtlError("the daemon closed the connection without replying", CONNECTION_LOST)
            self._buffer += chunk
        line, _, self._buffer = self._buffer.partition(b"\n")
        return line


# --------------------------------------------------------------------------------------------
# Output


def _num(value: object, fmt: str = "+.3f", unit: str = "") -> str:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return "-"
    text = format(value, fmt)
    return f"{text} {unit}" if unit else text


def _dict(value: object) -> Mapping[str, Any]:
    return value if isinstance(value, dict) else {}


def _fix_text(quality: object) -> str:
    if isinstance(quality, bool) or not isinstance(quality, int):
        return "none"
    return f"{quality} ({FIX_NAMES.get(quality, 'unknown')})"


def _command_text(command: Mapping[str, Any]) -> str:
    if not command or command.get("angle_deg") is None:
        return "-"
    state = "enabled" if command.get("enabled") else "disabled"
    kind = command.get("kind")
    text = f"{_num(command.get('angle_deg'), '+.2f', 'deg')} {state}"
    if kind and kind != "disabled":
        text += f" ({kind})"
    if command.get("cannot_command"):
        text += f", law cannot command: {command['cannot_command']}"
    return text


def _geometry_text(geometry: Mapping[str, Any]) -> str:
    return (
        f"{geometry.get('name', '?')} (Ts {_num(geometry.get('ts'), '+.2f')} m, "
        f"Ty {_num(geometry.get('ty'), '+.2f')} m)"
    )


def _gains_text(gains: Mapping[str, Any]) -> str:
    return " ".join(
        f"{key} {_num(gains.get(key), '.4g')}" for key in ("k_y", "k_theta", "kp", "kd")
    )


def _change(change: object, text: Callable[[Any], str] = str) -> str:
    """A reply's ``{"old": ..., "new": ...}`` as ``old -> new``, each side shown by *text*."""
    sides = _dict(change)
    return f"{text(sides.get('old'))} -> {text(sides.get('new'))}"


def _faults_lines(faults: object) -> list[str]:
    items = faults if isinstance(faults, list) else []
    if not items:
        return ["faults     none"]
    lines = ["faults"]
    for fault in items:
        fault = _dict(fault)
        causes = fault.get("symptom_of") or []
        cause = f" (symptom of {', '.join(map(str, causes))})" if causes else ""
        lines.append(f"  - {fault.get('name', '?')}: {fault.get('description', '')}{cause}")
    return lines


def format_status(reply: Mapping[str, Any], *, compact: bool = False) -> str:
    """The status reply as text; ``compact`` keeps what ``--watch`` shows."""
    deviation = _dict(reply.get("deviation"))
    lines = [
        f"mode       {reply.get('mode', '?')}",
        f"fix        {_fix_text(reply.get('fix_quality'))}",
        f"y          {_num(deviation.get('y'), unit='m')}",
        f"theta~     {_num(deviation.get('theta_deg'), '+.2f', 'deg')}",
        f"y_T        {_num(deviation.get('y_t'), unit='m')}",
        f"command    {_command_text(_dict(reply.get('command')))}",
    ]
    lines += _faults_lines(reply.get("faults"))
    if reply.get("law_reason"):
        lines.append(f"law reason {reply['law_reason']}")
    if compact:
        return "\n".join(lines)
    path = reply.get("path")
    if isinstance(path, dict):
        h5_detail = _dict(path.get("h5"))
        h5 = "H5 ok" if path.get("h5_ok") else "H5 VIOLATED"
        if path.get("h5_ok") and h5_detail.get("holds") is False:
            h5 = f"H5 violated (not needed by {reply.get('law')})"
        path_text = (
            f"{path.get('name', '?')} ({_num(path.get('length'), '.1f', 'm')}), "
            f"s {_num(path.get('s'), '.2f', 'm')}, {h5}"
        )
    else:
        path_text = "none loaded"
    lines += [
        f"law        {reply.get('law', '?')} ({_gains_text(_dict(reply.get('gains')))})",
        f"implement  {_geometry_text(_dict(reply.get('geometry')))}",
        f"path       {path_text}",
        f"tick age   {_num(reply.get('tick_age'), '.3f', 's')}",
    ]
    can_view = _dict(reply.get("can"))
    if can_view:
        rejected = _dict(can_view.get("rejected"))
        counts = ", ".join(f"{name} {count}" for name, count in sorted(rejected.items()))
        lines.append(f"can        {can_view.get('bus_state', '?')}; rejected: {counts or 'none'}")
    state = _dict(reply.get("state"))
    if state.get("problem"):
        lines.append(f"state      {state['problem']}")
    return "\n".join(lines)


def format_reply(command: str, reply: Mapping[str, Any]) -> str:
    """A successful reply as text."""
    if command == "status":
        return format_status(reply)
    lines: list[str] = []
    if command in ("engage", "disengage"):
        lines.append(f"mode: {reply.get('mode', '?')}")
    elif command == "law":
        lines.append(f"law: {_change(reply.get('law'))} (regulates {reply.get('regulates')})")
        lines.append(f"  {reply.get('effect', '')}")
    elif command == "slip":

        def word(value: object) -> str:
            return "on" if value is True else "off" if value is False else "?"

        lines.append(
            f"slip compensation: {_change(reply.get('slip'), word)} "
            "(plain laws until the sliding observer converges)"
        )
    elif command == "gains":
        gains = _dict(reply.get("gains"))
        lines.append(f"gains: {_gains_text(_dict(gains.get('old')))}")
        lines.append(f"    -> {_gains_text(_dict(gains.get('new')))}")
        settling = _dict(reply.get("settling_distance"))
        metres = _change(settling, lambda value: _num(value, ".1f", "m"))
        lines.append(f"  5 % settling distance ({settling.get('law')}): {metres}")
    elif command == "geometry":
        implement = _change(reply.get("geometry"), lambda side: _geometry_text(_dict(side)))
        lines.append(f"implement: {implement}")
        h5 = reply.get("h5")
        lines.append(f"  {_dict(h5).get('message')}" if h5 else "  H5: no path loaded")
        tool = reply.get("tool_error")
        if isinstance(tool, dict):
            lines.append(
                f"  y_T {_num(tool.get('y_t_old'), unit='m')} -> "
                f"{_num(tool.get('y_t_new'), unit='m')} (change {_num(tool.get('change'))} m)"
            )
            lines.append(f"  {tool.get('effect', '')}")
        else:
            lines.append("  y_T: no current deviation to preview")
    elif command == "presets":
        lines.append(f"active: {reply.get('active')}")
        presets = [_dict(preset) for preset in reply.get("presets") or []]
        # the longest, "H5 violated, unstable", sets the column: a description never runs on
        verdict = len("H5 violated, unstable")
        for preset in presets:
            h5 = {True: "H5 ok", False: "H5 violated", None: ""}.get(preset.get("h5_ok"), "")
            if preset.get("stable") is False:
                h5 = f"{h5}, unstable" if h5 else "unstable"
            lines.append(
                f"  {preset.get('name', '?'):<16} Ts {_num(preset.get('ts'), '+6.2f')} m  "
                f"Ty {_num(preset.get('ty'), '+6.2f')} m  {h5:<{verdict}}  "
                f"{preset.get('description', '')}"
            )
    elif command == "path":
        path = _dict(reply.get("path"))
        lines.append(
            f"path: {path.get('name')} ({_num(path.get('length'), '.1f', 'm')}, max |c| "
            f"{_num(path.get('max_abs_curvature'), '.4f', '1/m')})"
        )
    if reply.get("warning"):
        lines.append(f"warning: {reply['warning']}")
    elif "persisted" in reply and command in ("law", "gains", "geometry"):
        lines.append("  saved" if reply["persisted"] else "  not saved (no state file)")
    return "\n".join(lines)


def format_error(reply: Mapping[str, Any]) -> str:
    """A rejection as text: the message, then each reason once, on its own line.

    The daemon's message also carries the reasons (``...: r1; r2``) for clients that read only
    the message; they are listed once, below it, not repeated in the first line.
    """
    error = _dict(reply.get("error"))
    message = str(error.get("message", ""))
    reasons = [str(reason) for reason in _dict(error.get("details")).get("reasons") or []]
    joined = "; ".join(reasons)
    if reasons and message.endswith(": " + joined):
        message = message[: -len(joined) - 2]
    lines = [f"implementd ctl: {error.get('code', 'error')}: {message}"]
    lines += [f"  - {reason}" for reason in reasons]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Entry point


def run(args: argparse.Namespace, *, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Carry out one ``ctl`` command; returns the exit code (0, 1 or 2)."""
    stdout = out if out is not None else sys.stdout
    stderr = err if err is not None else sys.stderr
    try:
        request = build_request(args)
        if getattr(args, "watch", False) and (
            not args.interval > 0 or (args.count is not None and args.count < 1)
        ):
            raise UsageError("status --watch: --interval must be > 0 and --count >= 1")
        if args.timeout is not None and not args.timeout > 0:
            raise UsageError("--timeout must be > 0")
    except UsageError as error:
        print(f"implementd ctl: {error}", file=stderr)
        return EXIT_UNAVAILABLE
    command = str(request["cmd"])
    try:
        timeout = args.timeout
        if timeout is None:
            timeout = PATH_TIMEOUT if command == "path" else DEFAULT_TIMEOUT
        with ControlClient(args.socket, timeout=timeout) as client:
            if getattr(args, "watch", False):
                return _watch(client, args, stdout, stderr)
            if command == "path":  # the reply comes once the daemon has loaded the file
                from implementd.cli.progress import progress

                with progress(f"the daemon is loading {request['file']}", stream=stderr):
                    reply = client.request(request)
            else:
                reply = client.request(request)
    except CtlError as error:
        if args.json:  # a script gets one JSON object, shaped as the daemon's refusals
            print(json.dumps(client_error(command, error)), file=stdout)
        else:
            print(f"implementd ctl: {error}", file=stderr)
        return EXIT_UNAVAILABLE
    if args.json:  # the reply, rejections included, on stdout and nowhere else
        print(json.dumps(reply, allow_nan=False), file=stdout)
        return EXIT_OK if reply["ok"] else EXIT_REJECTED
    if not reply["ok"]:
        print(format_error(reply), file=stderr)
        return EXIT_REJECTED
    if not args.json:
        print(format_reply(command, reply), file=stdout)
    return EXIT_OK


def client_error(command: str, error: CtlError) -> dict[str, object]:
    """The reply ``ctl --json`` prints when there is none from the daemon: a refusal's shape
    (``"id": null``), the code one of CtlError's."""
    message = str(error)
    return {
        "id": None,
        "ok": False,
        "cmd": command,
        "error": {"code": error.code, "message": message},
    }


def _watch(client: ControlClient, args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    clear = not args.json and out.isatty()
    refreshes = 0
    try:
        while args.count is None or refreshes < args.count:
            if refreshes:
                time.sleep(args.interval)
            reply = client.request({"cmd": "status"})
            refreshes += 1
            if args.json:
                print(json.dumps(reply, allow_nan=False), file=out, flush=True)
                continue
            if not reply["ok"]:
                print(format_error(reply), file=err)
                return EXIT_REJECTED
            text = format_status(reply, compact=True)
            if clear:
                out.write(CLEAR_SCREEN + text + "\n")
            else:
                out.write(text + "\n\n")
            out.flush()
    except KeyboardInterrupt:
        return EXIT_OK
    return EXIT_OK
