"""What SIGHUP may change in a running daemon, and what it may not.

Theory of operation
-------------------
``systemctl reload implementd`` (``ExecReload=`` sends SIGHUP) re-reads the configuration file
and the implement presets off the event loop, then compares the new configuration with the one
running, field by field of :class:`~implementd.formats.config.DaemonConfig`:

* **Applied**: the preset catalogue (``[implement] presets_dir`` and its files: what ``ctl
  geometry list`` / ``use`` offer; the geometry in use is not changed by a reload) and
  ``[logging]`` (``summary_interval``, and ``level``, which the entry point applies through its
  :meth:`~implementd.io.daemon.Daemon.on_reload` callback unless ``--log-level`` was given).
  Neither touches the control loop's settings, so a
  reload is safe while engaged.
* **Refused, named**: everything else (devices, rate, law, gains, geometry, thresholds,
  socket, state, telemetry): swapping a device or a loop setting under a running controller is
  a restart's job (``systemctl restart``, which lets go first). The refusal is one warning
  naming the sections that differ; the running values stay.
* A configuration that no longer loads (a bad key, a missing preset) changes nothing and is
  logged as one line naming the problem; the daemon keeps running on what it has.

Pure: :func:`plan_reload` takes both configurations; reading them is the caller's (off the
loop, in a thread).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from implementd.core.geometry import ImplementGeometry
from implementd.formats.config import DaemonConfig, load_config
from implementd.formats.presets import load_presets

__all__ = ["RELOADABLE", "Reload", "plan_reload", "read_for_reload"]

# DaemonConfig fields a reload applies; ``source`` is the file itself.
RELOADABLE = frozenset({"summary_interval", "log_level", "presets_dir", "source"})


@dataclass(frozen=True, slots=True)
class Reload:
    """The outcome of reading the configuration again: what to apply, what needs a restart."""

    config: DaemonConfig  # the running configuration with the reloadable fields replaced
    presets: Mapping[str, ImplementGeometry]
    needs_restart: tuple[str, ...]  # DaemonConfig fields that differ and were not applied
    applied: tuple[str, ...]  # reloadable fields whose value changed


def read_for_reload(source: Path) -> tuple[DaemonConfig, Mapping[str, ImplementGeometry]]:
    """Load the configuration and its presets again (blocking: call it in a thread).

    Raises what :func:`load_config` and :func:`load_presets` raise (ImplementdError, OSError).
    """
    config = load_config(source)
    presets = load_presets(config.presets_dir) if config.presets_dir is not None else {}
    return config, presets


def plan_reload(
    running: DaemonConfig, new: DaemonConfig, presets: Mapping[str, ImplementGeometry]
) -> Reload:
    """Which fields of ``new`` apply to ``running`` and which differ but need a restart."""
    needs_restart: list[str] = []
    applied: list[str] = []
    for item in dataclasses.fields(DaemonConfig):
        before, after = getattr(running, item.name), getattr(new, item.name)
        if before == after:
            continue
        (applied if item.name in RELOADABLE else needs_restart).append(item.name)
    config = dataclasses.replace(
        running,
        summary_interval=new.summary_interval,
        log_level=new.log_level,
        presets_dir=new.presets_dir,
    )
    return Reload(config, dict(presets), tuple(needs_restart), tuple(applied))
