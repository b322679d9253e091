"""The loaded path survives a restart: the real daemon, its control socket and its state file.

A first daemon loads a path file with ``path`` over its control socket (the load runs in the
effect runner's child process, the state file is written on its own lane); a second daemon,
started from the same configuration and state file, reloads that file through the same
off-loop effect and installs it only when its content still has the SHA-256 the state file
recorded. A changed or vanished file leaves the daemon without a path (one log line saying so),
never on the configured path nor on the changed one. Daemon and live simulator share one loop
(``LiveSession``: NMEA over a real pty, CAN over python-can's virtual bus).
"""

from __future__ import annotations

import asyncio
import json
import shutil
from pathlib import Path as FilePath
from typing import Any

import pytest
import structlog
from conftest import tolerant

from implementd.core.supervisor import Fault, Mode
from implementd.sim.demo import LiveSession
from implementd.sim.scenario import load_scenario

pytestmark = pytest.mark.integration

REPO = FilePath(__file__).resolve().parents[1]
SCENARIO = REPO / "config" / "scenarios" / "live-short.toml"


async def _ask(socket_path: FilePath, request: dict[str, Any]) -> dict[str, Any]:
    reader, writer = await asyncio.open_unix_connection(str(socket_path))
    try:
        writer.write(json.dumps(request).encode() + b"\n")
        await writer.drain()
        line = await asyncio.wait_for(reader.readline(), 30.0)
    finally:
        writer.close()
    reply: dict[str, Any] = json.loads(line)
    return reply


async def _until(condition: Any, timeout: float) -> bool:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while loop.time() < deadline:
        if condition():
            return True
        await asyncio.sleep(0.02)
    return bool(condition())


def _session(workdir: FilePath, state: FilePath) -> LiveSession:
    scenario = load_scenario(SCENARIO)
    extra = f'{tolerant()}\n\n[state]\nfile = "{state}"\n'
    return LiveSession.create(scenario, scenario.runs[0], workdir, speed=1.0, config_extra=extra)


def _run(session: LiveSession, body: Any) -> None:
    async def main() -> None:
        vehicle = asyncio.create_task(session.vehicle.run(duration=60.0))
        await session.vehicle.wait_ready()
        daemon = asyncio.create_task(session.daemon.run())
        try:
            await body(session)
        finally:
            session.vehicle.stop()
            await vehicle
            session.daemon.stop()
            await daemon

    asyncio.run(main())


def _first_run_loads(tmp_path: FilePath) -> tuple[FilePath, FilePath]:
    """Daemon 1 loads ``row.csv`` (the scenario's path under another name) over its socket."""
    state = tmp_path / "state.json"
    session = _session(tmp_path / "run1", state)
    row = tmp_path / "row.csv"
    shutil.copyfile(session.config.path.file or "", row)

    async def body(session: LiveSession) -> None:
        assert await session.wait_for_mode(Mode.READY, 10.0), session.daemon.core.snapshot
        socket_path = session.config.control_socket.socket
        reply = await _ask(socket_path, {"cmd": "path", "file": str(row)})
        assert reply["ok"], reply
        assert reply["persisted"] is True
        assert reply["path"]["name"] == "row"

    _run(session, body)
    assert json.loads(state.read_text())["path"]["file"] == str(row)
    return state, row


def test_a_restart_reloads_the_saved_path_off_the_loop(tmp_path: FilePath) -> None:
    state, row = _first_run_loads(tmp_path)
    session = _session(tmp_path / "run2", state)

    async def body(session: LiveSession) -> None:
        core = session.daemon.core
        assert core.controller is None  # the configured path is not used in its place
        assert await _until(
            lambda: core.controller is not None and core.controller.path.name == "row", 20.0
        )
        assert await session.wait_for_mode(Mode.READY, 10.0), core.snapshot
        assert session.daemon.engage()["accepted"]

    with structlog.testing.capture_logs() as logs:
        _run(session, body)
    restored = [e for e in logs if e["event"] == "path_restored"]
    assert len(restored) == 1, logs
    assert str(row) in restored[0]["message"]
    assert not [e for e in logs if e["event"] == "path_not_restored"]


def test_a_changed_path_file_leaves_the_restarted_daemon_without_a_path(
    tmp_path: FilePath,
) -> None:
    state, row = _first_run_loads(tmp_path)
    row.write_text(row.read_text() + "# edited after it was loaded\n")
    session = _session(tmp_path / "run2", state)

    async def body(session: LiveSession) -> None:
        core = session.daemon.core
        assert await _until(lambda: session.daemon.control.loading is None, 20.0)
        await asyncio.sleep(0.5)
        assert core.controller is None
        snap = core.snapshot
        assert snap is not None
        assert Fault.NO_PATH in snap.root_faults
        assert core.mode is Mode.STANDBY
        assert not session.daemon.engage()["accepted"]

    with structlog.testing.capture_logs() as logs:
        _run(session, body)
    lines = [e for e in logs if e["event"] == "path_not_restored"]
    assert len(lines) == 1, logs
    assert "changed since it was loaded" in lines[0]["message"]
    assert str(row) in lines[0]["message"]
    assert not [e for e in logs if e["event"] == "path_restored"]
