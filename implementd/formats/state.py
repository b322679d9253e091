"""Persisted operator settings: the active law, gains, implement geometry and loaded path
survive a restart.

File format (JSON, UTF-8, one object)::

    {"format": "implementd-state", "version": 2,
     "law": "backstepping",
     "gains": {"k_y": 0.21, "k_theta": 0.63, "kp": 0.1323, "kd": 0.63},
     "implement": {"name": "rear-weeder", "description": "...", "ts": -2.5, "ty": -0.5},
     "path": {"file": "/var/lib/implementd/paths/row-3.csv", "sha256": "<64 hex digits>"}}

``path`` (version 2; null or absent: no path was loaded over the control socket) names the
path file last installed with ``ctl path`` and the SHA-256 of the bytes it was parsed from: at
start-up the daemon reloads that file and installs it only if its content still has that
hash. Version 1 files (no ``path``) are still read.

Units: gains in 1/m (k_y, k_theta, kd) and 1/m^2 (kp); Ts, Ty in metres in the vehicle frame
(conventions.md). Ranges are those of ``Gains.RANGES`` and ``ImplementGeometry.RANGES``, as in the
configuration.

This module is the format only (text in, text out, pure). The file itself, written atomically
(temp file, fsync, rename) off the daemon's event loop and read back at start-up, is
:class:`implementd.io.state_file.StateStore`.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any

from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import BacksteppingGains, ClassicalGains, Gains, LawName
from implementd.errors import ConfigError
from implementd.formats.tomlread import Table

FORMAT = "implementd-state"
VERSION = 2
READ_VERSIONS = (1, 2)
MAX_STATE_BYTES = 64 * 1024
LAW_NAMES = tuple(law.value for law in LawName)
MAX_PATH_FILE = 4096
_SHA256 = re.compile(r"[0-9a-f]{64}")


@dataclass(frozen=True, slots=True)
class PathRecord:
    """A path file (absolute name) and the SHA-256 (hex) of the content it was loaded from."""

    file: str
    sha256: str

    def __post_init__(self) -> None:
        if not self.file.startswith("/") or "\x00" in self.file or len(self.file) > MAX_PATH_FILE:
            raise ConfigError("path.file", f"must be an absolute file name, got {self.file!r}")
        if not _SHA256.fullmatch(self.sha256):
            raise ConfigError("path.sha256", "must be 64 lower-case hex digits")


@dataclass(frozen=True, slots=True)
class PersistedState:
    """What the operator last chose: restored at start-up, over the configuration file."""

    law: LawName
    gains: Gains
    implement: ImplementGeometry
    path: PathRecord | None = None


def state_to_json(state: PersistedState) -> str:
    """The file's text (stable key order, one trailing newline)."""
    implement = state.implement
    document = {
        "format": FORMAT,
        "version": VERSION,
        "law": state.law.value,
        "gains": state.gains.flat(),
        "implement": {
            "name": implement.name,
            "description": implement.description,
            "ts": implement.ts,
            "ty": implement.ty,
        },
        "path": None
        if state.path is None
        else {"file": state.path.file, "sha256": state.path.sha256},
    }
    return json.dumps(document, indent=2, allow_nan=False) + "\n"


def state_from_json(text: str) -> PersistedState:
    """Parse and validate the file's text; raises :class:`ConfigError` naming the bad key."""
    try:
        data: Any = json.loads(text)
    except (ValueError, RecursionError) as err:
        raise ConfigError("state", f"not valid JSON ({err})") from err
    if not isinstance(data, dict):
        raise ConfigError("state", "must be a JSON object")
    data = dict(data)
    path_raw = data.pop("path", None)  # null or absent: no path
    root = Table(data, "")
    if root.string("format", "") != FORMAT:
        raise root.fail("format", f"must be {FORMAT!r}")
    version = root.integer("version", low=-(2**31), high=2**31)
    if version not in READ_VERSIONS:
        raise root.fail(
            "version",
            f"unknown version {version} (this daemon reads {', '.join(map(str, READ_VERSIONS))})",
        )
    law = LawName(root.string("law", choices=LAW_NAMES))
    gt = root.table("gains", required=True)
    numbers = {key: gt.number(key, within=accepted) for key, accepted in Gains.RANGES.items()}
    gt.finish()
    it = root.table("implement", required=True)
    implement = ImplementGeometry(
        ts=it.number("ts", within=ImplementGeometry.RANGES["ts"]),
        ty=it.number("ty", within=ImplementGeometry.RANGES["ty"]),
        name=it.string("name"),
        description=it.string("description"),
    )
    it.finish()
    path: PathRecord | None = None
    if path_raw is not None:
        if version < 2:
            raise root.fail("path", "unknown key (version 1 has no path)")
        if not isinstance(path_raw, dict):
            raise root.fail("path", f"must be an object or null, got {type(path_raw).__name__}")
        pt = Table(path_raw, "path")
        path = PathRecord(file=pt.string("file"), sha256=pt.string("sha256"))
        pt.finish()
    root.finish()
    gains = Gains(
        classical=ClassicalGains(kp=numbers["kp"], kd=numbers["kd"]),
        backstepping=BacksteppingGains(k_y=numbers["k_y"], k_theta=numbers["k_theta"]),
    )
    return PersistedState(law=law, gains=gains, implement=implement, path=path)
