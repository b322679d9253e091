"""The single-instance lock of ``implementd run`` (implementd.io.instance_lock), with real flock
between real processes; the daemon-level case is tests/test_reliability_signals.py."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from implementd.errors import ConfigError, ImplementdError, InstanceLockedError
from implementd.formats.config import DaemonConfig, SocketConfig
from implementd.io.instance_lock import InstanceLock, lock_file_for

HOLDER = """
import sys
from pathlib import Path
from implementd.io.instance_lock import InstanceLock
lock = InstanceLock.acquire(Path(sys.argv[1]))
print("held", flush=True)
sys.stdin.readline()
"""


def test_a_second_holder_is_refused_naming_the_first(tmp_path: Path) -> None:
    file = tmp_path / "control.sock.lock"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(file)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(InstanceLockedError) as caught:
            InstanceLock.acquire(file)
        message = str(caught.value)
        assert f"pid {holder.pid}" in message
        assert str(file) in message
        assert "\n" not in message
        assert isinstance(caught.value, ImplementdError)
        assert isinstance(caught.value, OSError)
    finally:
        assert holder.stdin is not None
        holder.stdin.close()  # the holder exits; the kernel drops its lock
        holder.wait(10)
    with InstanceLock.acquire(file) as lock:  # the stale file is no obstacle
        assert file.read_text().strip().isdigit()
        assert lock.path == file


def test_release_lets_the_next_one_in_and_is_idempotent(tmp_path: Path) -> None:
    file = tmp_path / "x.lock"
    first = InstanceLock.acquire(file)
    with pytest.raises(InstanceLockedError):
        InstanceLock.acquire(file)  # flock conflicts between descriptions in one process too
    first.release()
    first.release()
    InstanceLock.acquire(file).release()


def test_the_configuration_file_is_locked_without_being_written(tmp_path: Path) -> None:
    config = tmp_path / "implementd.toml"
    config.write_text("# the configuration\n")
    with InstanceLock.acquire(config, own=False):
        with pytest.raises(InstanceLockedError) as caught:
            InstanceLock.acquire(config, own=False)
        assert "pid" not in str(caught.value)  # nothing written to say who
    assert config.read_text() == "# the configuration\n"


def test_a_missing_directory_names_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as caught:
        InstanceLock.acquire(tmp_path / "no-such-dir" / "control.sock.lock")
    assert caught.value.key == "control.socket"
    assert "does not exist" in str(caught.value)


def test_which_file_is_locked(make_daemon_config: Callable[..., DaemonConfig]) -> None:
    no_socket = make_daemon_config()  # DAEMON_CONFIG: socket = ""
    assert no_socket.source is not None
    assert lock_file_for(no_socket) == (no_socket.source, False)
    socketed = SocketConfig(socket=Path("/run/implementd/control.sock"))
    config = dataclasses.replace(no_socket, control_socket=socketed)
    assert lock_file_for(config) == (Path("/run/implementd/control.sock.lock"), True)
    assert lock_file_for(dataclasses.replace(no_socket, source=None)) is None
