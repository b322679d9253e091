"""``implementd check-config FILE``: validate a daemon configuration without starting anything.

Loads what the daemon would load at start -- the configuration, the DBC, the path file, the
implement presets -- and checks each implement geometry against the path's tightest turn (H5:
sqrt(Ts^2 + Ty^2) < 1/|c| for the path's largest |c|, for the laws that need it; the policy is
:func:`implementd.core.selection.h5_policy`, docs/h5.md) and the closed loop of each law with
the configured gains and each geometry (:func:`implementd.core.selection.check_law`: the
configured law's refusal already stops the load, exit 2; another law's or a preset's is a
warning, since the daemon refuses to select it but runs). Nothing is opened: no
serial port, no CAN bus, no socket; the environment (serial device, CAN interface, control
socket, telemetry and state directories) is only looked at, and a surprise there is a warning,
since the robot's devices need not exist where the check runs.

Each check prints one line, ``OK``, ``WARN``, ``FAIL`` or ``SKIP`` (not applicable), then a
summary. What fails is what would stop the daemon or keep it from ever engaging: a DBC it
cannot use, a path file that does not load or has no datum, a broken preset file, the active
implement violating H5 on the path when the configured law needs it, a state or telemetry file
below a regular file (no directory can ever be made there). A preset that violates H5 is a
warning (the daemon refuses to select it on this path, but runs).

Exit status: 0 when nothing failed (warnings allowed), 1 when a check failed, 2 when the
configuration itself does not load (one line naming the key).
"""

from __future__ import annotations

import argparse
import os
import stat
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path as FilePath
from typing import TYPE_CHECKING, TextIO

from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import Gains, LawName
from implementd.errors import ConfigError, ImplementdError, UnstableSettingsError
from implementd.formats.presets import load_presets

if TYPE_CHECKING:
    from implementd.core.path import Path
    from implementd.core.selection import Tightest
    from implementd.formats.config import DaemonConfig

__all__ = ["Check", "Status", "add_arguments", "check_config", "format_report", "run"]

EXIT_OK, EXIT_FAILED, EXIT_CONFIG = 0, 1, 2
_UNIX_PATH_MAX = 107  # bytes in sockaddr_un.sun_path, without the terminating NUL


class Status(StrEnum):
    OK = "OK"
    WARN = "WARN"
    FAIL = "FAIL"
    SKIP = "SKIP"


@dataclass(frozen=True, slots=True)
class Check:
    name: str
    status: Status
    message: str


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="daemon configuration TOML to check")


def _geometry(implement: ImplementGeometry) -> str:
    return f"'{implement.name}' (Ts {implement.ts:+.3f} m, Ty {implement.ty:+.3f} m)"


def _radius(curvature: float) -> str:
    return "inf" if curvature <= 0.0 else f"{1.0 / curvature:.3f} m"


def check_config(config: DaemonConfig) -> list[Check]:
    """Every check on a loaded configuration, in the order the daemon would meet them."""
    from implementd.core.selection import h5_policy, tightest
    from implementd.io.dbc_file import load_protocol

    checks = [
        Check(
            "config",
            Status.OK,
            f"{config.source}: law {config.control.law.value} at {config.control.rate:g} Hz, "
            f"implement {_geometry(config.implement)}",
        )
    ]
    if config.can.protocol == "isobus":
        isobus = config.isobus
        checks.append(Check("dbc", Status.SKIP, "can.protocol is isobus"))
        checks.append(
            Check(
                "isobus",
                Status.OK,
                f"NAME 0x{isobus.name.value:016X}, preferred address {isobus.preferred_address}, "
                f"steering controller function {isobus.steering_function}",
            )
        )
    else:
        try:
            load_protocol(config.can.dbc)
        except ImplementdError as err:
            checks.append(Check("dbc", Status.FAIL, str(err)))
        else:
            checks.append(Check("dbc", Status.OK, str(config.can.dbc)))

    path = _check_path(config, checks)
    presets = _check_presets(config, checks)
    turn = tightest(path) if path is not None else None
    law = config.control.law
    if turn is None:
        checks.append(Check("h5 active implement", Status.SKIP, "no path to check it against"))
    else:
        h5 = h5_policy(law, config.implement, turn)
        status = Status.OK if h5.holds else Status.WARN if h5.ok else Status.FAIL
        note = "" if h5.holds or not h5.ok else f" (law {law.value} does not need it)"
        checks.append(Check("h5 active implement", status, h5.message + note))
        for name, preset in presets.items():
            h5 = h5_policy(law, preset, turn)
            note = "" if h5.holds or not h5.ok else f" (law {law.value} does not need it)"
            status = Status.OK if h5.ok else Status.WARN
            checks.append(Check(f"h5 preset {name}", status, h5.message + note))
    _check_stability(config, presets, checks)
    _check_state(config, checks, turn)
    _check_environment(config, checks)
    return checks


def _loop_refusal(
    config: DaemonConfig, law: LawName, implement: ImplementGeometry, gains: Gains | None = None
) -> ConfigError | None:
    """Why the daemon would refuse ``law`` with ``implement`` and ``gains`` (the configured)."""
    from implementd.core.selection import check_law

    control = config.control
    try:
        check_law(
            law,
            gains if gains is not None else control.gains,
            implement,
            control.rate,
            min_damping=control.min_damping,
        )
    except ConfigError as err:
        return err
    return None


def _check_stability(
    config: DaemonConfig, presets: Mapping[str, ImplementGeometry], checks: list[Check]
) -> None:
    """The configured law loaded, so its loop is acceptable: say how well damped; warn about
    the laws and presets the daemon would refuse to select with these gains."""
    from implementd.core.stability import analyse, settling_distance

    control, implement = config.control, config.implement
    if control.law in (LawName.PREDICTIVE, LawName.MPC):
        text = f"{control.law.value} with Ts {implement.ts:+.2f} m: accepted"
    else:
        verdict = analyse(control.law, control.gains, implement)
        settle = settling_distance(control.law, control.gains, implement)
        text = (
            f"{control.law.value} with Ts {implement.ts:+.2f} m: damping {verdict.damping:.2f} "
            f"(margin {control.min_damping:.2f}), 5 % settling "
            + (f"{settle:.1f} m" if settle is not None else "unknown")
        )
    checks.append(Check("stability active law", Status.OK, text))
    for other in LawName:
        # only the gains' verdicts: mpc's tick budget is not about this configuration's gains
        why = _loop_refusal(config, other, implement) if other is not control.law else None
        if isinstance(why, UnstableSettingsError):
            checks.append(Check(f"stability law {other.value}", Status.WARN, str(why)))
    for name, preset in presets.items():
        if why := _loop_refusal(config, control.law, preset):
            checks.append(Check(f"stability preset {name}", Status.WARN, str(why)))


def _check_state(config: DaemonConfig, checks: list[Check], turn: Tightest | None) -> None:
    """What the daemon will restore over the configuration at start (law, gains, implement)."""
    from implementd.formats.state import MAX_STATE_BYTES, state_from_json

    file = config.state_file
    if file is None:
        return
    try:
        raw = file.read_bytes()
    except FileNotFoundError:
        checks.append(Check("state", Status.OK, f"{file}: none saved yet"))
        return
    except (NotADirectoryError, IsADirectoryError):
        return  # an ancestor is a file, or it is a directory: the state.file check FAILs it, once
    except OSError as err:
        checks.append(Check("state", Status.WARN, f"{file}: cannot be read: {err}"))
        return
    try:
        if len(raw) > MAX_STATE_BYTES:
            raise ValueError(f"larger than {MAX_STATE_BYTES} bytes")
        state = state_from_json(raw.decode("utf-8"))
    except ValueError as err:  # ConfigError, UnicodeDecodeError
        checks.append(
            Check("state", Status.WARN, f"{file}: ignored at start (configuration used): {err}")
        )
        return
    from implementd.core.selection import h5_policy

    restored = f"restored at start: law {state.law.value}, implement {_geometry(state.implement)}"
    if state.path is not None:
        checks.append(
            _saved_path_check(state.path.file, state.path.sha256, config.path.max_file_bytes)
        )
    implement, kept = state.implement, ""
    if turn is not None and not (h5 := h5_policy(state.law, state.implement, turn)).ok:
        # as ControlHandler.restore: the configured implement is kept, the law and gains not
        implement, kept = config.implement, f", but the configured implement is kept: {h5.message}"
    why = _loop_refusal(config, state.law, implement, state.gains)
    if why is not None:
        message = f"{file}: ignored at start (configuration used): the saved settings: {why}"
        checks.append(Check("state", Status.WARN, message))
    else:
        checks.append(
            Check("state", Status.WARN if kept else Status.OK, f"{file}: {restored}{kept}")
        )


def _saved_path_check(file: str, sha256: str, max_bytes: int) -> Check:
    """The path the state file names: the daemon reloads it at start only if unchanged."""
    import hashlib

    from implementd.io.files import read_bounded

    try:
        digest = hashlib.sha256(read_bounded(file, max_bytes=max_bytes, what="path file"))
    except ValueError as err:  # PathError: missing, not a regular file, too large
        return Check(
            "state.path",
            Status.WARN,
            f"{err}: the daemon will start without a path (configured path.file not used)",
        )
    if digest.hexdigest() != sha256:
        return Check(
            "state.path",
            Status.WARN,
            f"{file}: changed since it was loaded: the daemon will start without a path "
            "(configured path.file not used)",
        )
    return Check("state.path", Status.OK, f"{file}: unchanged, reloaded at start (over path.file)")


def _check_path(config: DaemonConfig, checks: list[Check]) -> Path | None:
    from implementd.cli.progress import progress
    from implementd.io.files import load_configured_path

    file = config.path.file
    if file is None:
        checks.append(
            Check(
                "path",
                Status.SKIP,
                "no [path] file: the daemon starts without a path (load one with implementd ctl)",
            )
        )
        return None
    try:
        with progress(f"loading path {file}"):
            path = load_configured_path(file, config.path)
    except ImplementdError as err:
        checks.append(Check("path", Status.FAIL, str(err)))
        return None
    if path.datum is None:
        checks.append(
            Check(
                "path",
                Status.FAIL,
                f"{file}: no datum (a local x,y file needs a '# datum: lat, lon' line): GNSS "
                "positions cannot be placed on it",
            )
        )
        return None
    datum = path.datum
    checks.append(
        Check(
            "path",
            Status.OK,
            f"{file}: length {path.length:.2f} m, smallest radius "
            f"{_radius(path.max_abs_curvature)} (max |c| {path.max_abs_curvature:.4f} 1/m), "
            f"datum {datum.latitude_deg:.7f}, {datum.longitude_deg:.7f}, {datum.height_m:.2f} m",
        )
    )
    return path


def _check_presets(config: DaemonConfig, checks: list[Check]) -> Mapping[str, ImplementGeometry]:
    folder = config.presets_dir
    if folder is None:
        checks.append(Check("presets", Status.SKIP, "no implement presets directory"))
        return {}
    try:
        presets = load_presets(folder)
    except ImplementdError as err:
        checks.append(Check("presets", Status.FAIL, str(err)))
        return {}
    names = ", ".join(presets) or "none"
    checks.append(Check("presets", Status.OK, f"{len(presets)} in {folder}: {names}"))
    return presets


def _output_problem(path: FilePath) -> tuple[Status, str] | None:
    """Why the daemon could not write ``path``, or None: an ancestor that is a file (FAIL: no
    directory can be created there), or the nearest existing directory not writable (WARN)."""
    if path.is_dir():
        return Status.FAIL, f"{path}: is a directory, not a file"
    for parent in path.parents:
        if parent.exists() and not parent.is_dir():
            return Status.FAIL, f"{path}: {parent} is a file, not a directory"
        if parent.is_dir():
            if os.access(parent, os.W_OK | os.X_OK):
                return None
            return Status.WARN, f"{path}: its directory is not writable by this user"
    return None


def _check_environment(config: DaemonConfig, checks: list[Check]) -> None:
    port = FilePath(config.gnss.port)
    try:
        mode = port.stat().st_mode
    except OSError:
        checks.append(
            Check(
                "gnss.port",
                Status.WARN,
                f"{port} does not exist here (receiver unplugged? the daemon waits for it)",
            )
        )
    else:
        kind = "character device" if stat.S_ISCHR(mode) else "not a character device"
        status = Status.OK if stat.S_ISCHR(mode) else Status.WARN
        checks.append(Check("gnss.port", status, f"{port} ({kind})"))

    if config.can.interface == "socketcan":
        net = FilePath("/sys/class/net") / config.can.channel
        checks.append(
            Check("can.channel", Status.OK, f"{config.can.channel} exists")
            if net.exists()
            else Check(
                "can.channel",
                Status.WARN,
                f"no network interface {config.can.channel} here (the daemon retries)",
            )
        )

    socket_path = config.control_socket.socket
    if str(socket_path) not in ("", "."):
        length = len(os.fsencode(socket_path))
        if length > _UNIX_PATH_MAX:
            checks.append(
                Check(
                    "control.socket",
                    Status.FAIL,
                    f"{socket_path} is {length} bytes, longer than a Unix socket path may be "
                    f"({_UNIX_PATH_MAX})",
                )
            )
        elif not socket_path.parent.is_dir():
            checks.append(
                Check(
                    "control.socket",
                    Status.WARN,
                    f"directory {socket_path.parent} does not exist now (the daemon needs it at "
                    "start; systemd's RuntimeDirectory= creates /run/implementd)",
                )
            )
        else:
            checks.append(Check("control.socket", Status.OK, str(socket_path)))

    for name, file in (
        ("telemetry.file", config.telemetry.file),
        ("state.file", config.state_file),
    ):
        if file is None:
            continue
        problem = _output_problem(file)
        if problem is not None:
            checks.append(Check(name, *problem))
        else:
            checks.append(Check(name, Status.OK, str(file)))


def format_report(checks: list[Check]) -> str:
    width = max(len(check.name) for check in checks)
    lines = [f"{check.status.value:<5} {check.name:<{width}}  {check.message}" for check in checks]
    failed = sum(check.status is Status.FAIL for check in checks)
    warned = sum(check.status is Status.WARN for check in checks)
    lines.append(
        f"{len(checks)} checks: {failed} failed, {warned} warning{'s' if warned != 1 else ''}"
    )
    return "\n".join(lines)


def run(args: argparse.Namespace, out: TextIO | None = None) -> int:
    """The ``implementd check-config`` command; exit status as in the module docstring."""
    from implementd.formats.config import load_config

    stream = out if out is not None else sys.stdout
    try:
        config = load_config(args.file)
    except ImplementdError as err:
        print(f"implementd: error: {err}", file=sys.stderr)
        return EXIT_CONFIG
    checks = check_config(config)
    print(format_report(checks), file=stream)
    return EXIT_FAILED if any(check.status is Status.FAIL for check in checks) else EXIT_OK
