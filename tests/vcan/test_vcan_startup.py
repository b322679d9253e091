"""Start-up without the CAN interface, on real SocketCAN: the interface appears after the start.

Issue 10 item 6. Before: ``implementd run`` with ``can0`` absent died at start with chained
tracebacks (exit 1, and systemd restart-looped it), although check-config says "the daemon
retries". Now the daemon comes up without it (control socket answering, STANDBY, set-points
disabled), retries with backoff, and opens the interface once it exists: disabled STEER_CMD
frames then appear on it. The host-side twin (slcan port and SocketCAN interface both missing,
no vcan needed) is tests/test_reliability_signals.py.
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import pytest

from implementd.io.dbc_file import load_protocol
from implementd.protocol.can import CanReceiver, MessageKind, Node, SetpointCommand

from .conftest import SCALE, WAIT, CandumpFrame, VcanLink
from .test_vcan_daemon import DBC, STARTUP, Child, StartCandump, control

pytestmark = pytest.mark.timeout(600 * SCALE)


def test_interface_that_appears_after_start_is_opened(
    vcan_link: VcanLink, candump: StartCandump
) -> None:
    # imported here, not at collection: the host-side suite's helpers pull in the simulator,
    # which takes long to import in the guest
    from test_reliability_signals import socketcan_config

    channel = vcan_link.name
    vcan_link.delete()
    workdir = Path(tempfile.mkdtemp(prefix="impd-vs-"))
    socket_path = workdir / "ctl.sock"
    config = socketcan_config(workdir, socket_path, channel, rate=10.0)
    daemon = Child.spawn(
        "daemon",
        [sys.executable, "-m", "implementd.cli", "run", "--config", str(config), "--json-logs"],
        workdir / "daemon.log",
    )
    try:
        deadline = time.monotonic() + STARTUP
        status = None
        while status is None and time.monotonic() < deadline:
            assert daemon.alive(), f"daemon exited {daemon.proc.returncode}:\n{daemon.log.tail()}"
            with contextlib.suppress(OSError, ValueError):
                status = control(socket_path, {"cmd": "status"})
            time.sleep(0.1)
        assert status is not None, daemon.log.tail()
        assert status["mode"] == "standby", status
        # The control socket opens before the CAN link is tried (the single-instance order), so
        # the warning may follow the first status reply: wait for it, within the start-up bound.
        while "can_link_unavailable" not in [e["event"] for e in daemon.log.events()]:
            assert time.monotonic() < deadline, daemon.log.tail()
            assert daemon.alive(), daemon.log.tail()
            time.sleep(0.1)
        mark = daemon.log.mark()

        vcan_link.create()  # the adapter arrives
        deadline = time.monotonic() + WAIT
        while not daemon.log.since(mark, "can_bus_opened"):
            assert time.monotonic() < deadline, daemon.log.tail()
            assert daemon.alive(), daemon.log.tail()
            time.sleep(0.1)
        dump = candump()
        protocol = load_protocol(DBC)
        steer_id = protocol.frame_id(MessageKind.STEER_CMD)
        ecu = CanReceiver(protocol, node=Node.VEHICLE_ECU)
        frames: list[CandumpFrame] = []
        while len(frames) < 5:
            frame = dump.wait_for(
                lambda f: not f.is_extended_id and f.arbitration_id == steer_id and f not in frames
            )
            frames.append(frame)
        for frame in frames:  # what the ECU decodes from them: disabled set-points
            verdict = ecu.classify(frame.to_message(), frame.timestamp)
            assert verdict.reason is None, (verdict.reason, frame.line)
            assert isinstance(verdict.reading, SetpointCommand)
            assert not verdict.reading.enable
        assert "Traceback" not in daemon.log.path.read_text(errors="replace")
        daemon.proc.send_signal(signal.SIGTERM)
        assert daemon.proc.wait(timeout=WAIT) == 0, daemon.log.tail()
    finally:
        daemon.stop()
        shutil.rmtree(workdir, ignore_errors=True)
