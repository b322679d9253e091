"""Fixtures for tests on a real SocketCAN interface (a vcan device), run by scripts/vcan-suite.

How these tests run
-------------------
``scripts/vcan-suite [PYTEST-ARGS...]`` runs ``pytest tests/vcan`` with ``IMPLEMENTD_VCAN=vcan0``
and ``vcan0`` up: on the host if its kernel has vcan, otherwise inside a QEMU guest booted with
a Debian kernel (see scripts/vcan-guest). Everything in tests/vcan/ gets the ``vcan`` marker.

Opt-in by environment: ``IMPLEMENTD_VCAN`` names the interface.

* unset: every test that uses one of the fixtures below is *skipped*, with a reason saying how to
  run it, so a plain ``pytest`` stays green on machines without vcan;
* set: the interface must exist, be a CAN device and accept an AF_CAN raw socket; if not, the
  tests *fail* (someone asked for vcan and did not get it: skipping would let a broken set-up
  pass as green).

Fixtures (function scope)
-------------------------
``vcan0`` -> str
    The interface name, for ``can.Bus(interface="socketcan", channel=vcan0)``.
``vcan_link`` -> :class:`VcanLink`
    The interface with ``set_down()``, ``set_up()``, ``is_up()``, ``delete()``, ``create()``,
    ``exists()`` (via ``ip link``; needs root). It is brought up before each test and after it
    (re-created if a test deleted it), so a test that fails half-way does not break the next.
``vcan_bus`` -> factory ``(**kwargs) -> can.BusABC``
    Opens python-can socketcan buses on the interface (kwargs go to ``can.Bus``, e.g.
    ``can_filters``, ``receive_own_messages``); all are shut down after the test.
``candump`` -> factory ``(*args) -> Candump``
    Starts ``candump -L [args] IFNAME`` (can-utils) and returns once candump is seen receiving
    (it echoes a sync frame, see :data:`SYNC_ID`); ``frames()`` / ``wait_for(pred)`` give the
    parsed lines captured since then (:class:`CandumpFrame`, sync frames left out; ``.line`` is
    the raw text, ``.to_message()`` a can.Message). ``args`` are candump options (e.g. ``-e``),
    not a filter: the sync frame must get through. Stopped after the test.

Types and the generous timeout :data:`WAIT` can be imported for annotations and waits:
``from .conftest import WAIT, Candump, CandumpFrame, VcanLink``. Subprocesses (a daemon, the
simulator) inherit ``IMPLEMENTD_VCAN``; in the emulated guest each new Python process that
imports implementd takes 5-40 s to start (file reads over 9p), so wait for readiness, not time.

What the kernel does to open sockets (6.1, recorded by test_vcan_smoke): while the link is down,
send raises ``can.CanOperationError`` with ``error_code == errno.ENETDOWN`` (from an OSError);
taking the link down also leaves one pending ENETDOWN on *every* socket bound to it, reported
once by whichever comes first, a recv or a send, even after the link is up again. A deleted and
re-added interface is a new device: old sockets fail for good (send ENXIO, recv ENODEV once);
only a new socket works.

Frames on the wire are delivered in order to every socket bound to the interface, and a socket
does not receive its own frames unless asked (python-can's ``receive_own_messages=False``).
The sync frames use the extended ID :data:`SYNC_ID`: anything that opens a socket while a
``candump`` starts may see a few of them (canproto's receive filters pass standard IDs only).
"""

from __future__ import annotations

import os
import queue
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import pytest

from .calibration import median_of

ENV_VAR = "IMPLEMENTD_VCAN"
_HERE = Path(__file__).resolve().parent
_ARPHRD_CAN = 280  # linux/if_arp.h
_IFF_UP = 0x1  # linux/if.h
CAN_EFF_FLAG = 0x80000000
SYNC_ID = 0x1FFFFFFF  # extended ID of candump's sync frames
_SYNC_TAG = b"\xc4\xd5"  # first two data bytes of a sync frame

# The time limits below and in the suite's modules were set for a guest about TUNED_SLOWNESS
# times slower than the host (emulated, on an otherwise idle machine). SCALE stretches them by
# how much slower the guest is now: the median wall-clock time of a fixed CPU-bound loop here
# against the host's best CPU time for it (its speed whatever the load: see calibration.py),
# which scripts/vcan-suite measures before booting the guest and hands in
# (IMPLEMENTD_VCAN_HOST_CALIBRATION). Never below 1; 1 without a host figure (on the host).
TUNED_SLOWNESS = 13.0
HOST_CALIBRATION_VAR = "IMPLEMENTD_VCAN_HOST_CALIBRATION"


def _measure_scale() -> tuple[float, str]:
    host = os.environ.get(HOST_CALIBRATION_VAR, "").strip()
    try:
        host_s = float(host)
    except ValueError:
        return 1.0, f"no host figure ({HOST_CALIBRATION_VAR}): time limits as written"
    if not host_s > 0.0:
        return 1.0, f"{HOST_CALIBRATION_VAR}={host!r} unusable: time limits as written"
    here = median_of(5)
    slowness = here / host_s
    scale = max(1.0, slowness / TUNED_SLOWNESS)
    return scale, (
        f"calibration loop {here * 1e3:.0f} ms here, {host_s * 1e3:.0f} ms of CPU on the host: "
        f"{slowness:.1f}x slower (limits set for {TUNED_SLOWNESS:g}x), time limits x{scale:.2f}"
    )


SCALE, SCALE_NOTE = _measure_scale()

# Under emulation, on a loaded machine, the guest can be 50x slower than the host (starting a
# process that reads many files over 9p is the slowest): waits for something that must happen
# are long, and only run out when a test is failing anyway.
WAIT = 30.0 * SCALE


def pytest_report_header(config: pytest.Config) -> str:
    return f"vcan: {SCALE_NOTE}"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "vcan: needs a real SocketCAN vcan interface (run with scripts/vcan-suite)"
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if _HERE in Path(item.path).resolve().parents:
            item.add_marker(pytest.mark.vcan)


# -- the interface -------------------------------------------------------------------------------


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)} failed: {done.stderr.strip()}")


@dataclass(frozen=True, slots=True)
class VcanLink:
    """A SocketCAN network interface, switched with ``ip link`` (root)."""

    name: str

    def is_up(self) -> bool:
        flags = Path(f"/sys/class/net/{self.name}/flags").read_text()
        return bool(int(flags, 16) & _IFF_UP)

    def set_up(self) -> None:
        _ip("link", "set", "dev", self.name, "up")

    def set_down(self) -> None:
        _ip("link", "set", "dev", self.name, "down")

    def exists(self) -> bool:
        return Path(f"/sys/class/net/{self.name}").is_dir()

    def delete(self) -> None:
        _ip("link", "del", "dev", self.name)

    def create(self) -> None:
        """Add the interface (type vcan) and bring it up."""
        _ip("link", "add", "dev", self.name, "type", "vcan")
        self.set_up()


def _problem(name: str) -> str | None:
    """Why ``name`` is not a usable SocketCAN interface here, or None if it is."""
    if not sys.platform.startswith("linux") or not hasattr(socket, "AF_CAN"):
        return f"SocketCAN needs Linux (platform {sys.platform})"
    sys_dir = Path("/sys/class/net") / name
    if not sys_dir.is_dir():
        return f"no network interface {name!r} (ip link add dev {name} type vcan)"
    if (sys_dir / "type").read_text().strip() != str(_ARPHRD_CAN):
        return f"{name!r} is not a CAN interface"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((name,))
    except OSError as err:
        return f"cannot open an AF_CAN raw socket on {name!r}: {err}"
    return None


@pytest.fixture
def vcan_link() -> Iterator[VcanLink]:
    name = os.environ.get(ENV_VAR, "").strip()
    if not name:
        pytest.skip(
            f"needs a SocketCAN interface: run scripts/vcan-suite "
            f"(or, as root with vcan0 up, set {ENV_VAR}=vcan0)"
        )
    problem = _problem(name)
    if problem is not None:
        pytest.fail(f"{ENV_VAR}={name} but {problem}", pytrace=False)
    link = VcanLink(name)
    if not link.is_up():
        link.set_up()
    yield link
    if not link.exists():
        link.create()
    elif not link.is_up():
        link.set_up()


@pytest.fixture
def vcan0(vcan_link: VcanLink) -> str:
    return vcan_link.name


@pytest.fixture
def vcan_bus(vcan0: str) -> Iterator[Callable[..., can.BusABC]]:
    buses: list[can.BusABC] = []

    def open_bus(**kwargs: Any) -> can.BusABC:
        bus = can.Bus(interface="socketcan", channel=vcan0, **kwargs)
        buses.append(bus)
        return bus

    yield open_bus
    for bus in buses:
        bus.shutdown()


# -- candump -------------------------------------------------------------------------------------

# candump -L: "(1700000000.123456) vcan0 123#DEADBEEF", "... 12345678#", "... 123#R" (remote;
# may carry a DLC digit), "... 123##1DEAD" (CAN FD: flags nibble, then data)
_LINE = re.compile(
    r"^\((?P<ts>\d+\.\d+)\) (?P<ifname>\S+) (?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})"
    r"#(?P<rest>.*)$"
)


@dataclass(frozen=True, slots=True)
class CandumpFrame:
    """One ``candump -L`` line, parsed (no python-can involved)."""

    line: str
    timestamp: float
    ifname: str
    arbitration_id: int
    is_extended_id: bool
    is_remote_frame: bool
    is_fd: bool
    data: bytes

    @classmethod
    def parse(cls, line: str) -> CandumpFrame:
        m = _LINE.match(line.strip())
        if m is None:
            raise ValueError(f"not a candump -L line: {line!r}")
        ident, rest = m["id"], m["rest"]
        remote = rest.upper().startswith("R")
        fd = rest.startswith("#")
        payload = "" if remote else rest[2:] if fd else rest
        return cls(
            line=line.strip(),
            timestamp=float(m["ts"]),
            ifname=m["ifname"],
            arbitration_id=int(ident, 16),
            is_extended_id=len(ident) == 8,
            is_remote_frame=remote,
            is_fd=fd,
            data=bytes.fromhex(payload),
        )

    def to_message(self) -> can.Message:
        return can.Message(
            timestamp=self.timestamp,
            arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame,
            is_fd=self.is_fd,
            dlc=len(self.data),
            data=self.data,
            channel=self.ifname,
            check=False,
        )

    @property
    def is_sync(self) -> bool:
        return (
            self.is_extended_id
            and self.arbitration_id == SYNC_ID
            and self.data.startswith(_SYNC_TAG)
        )


def _raw_send(ifname: str, arbitration_id: int, data: bytes) -> None:
    """Send one classic frame with a plain AF_CAN socket (struct can_frame)."""
    frame = struct.pack("=IB3x8s", arbitration_id, len(data), data.ljust(8, b"\0"))
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
        s.bind((ifname,))
        s.send(frame)


class Candump:
    """``candump -L [args] IFNAME`` as a subprocess, its lines read by a thread."""

    def __init__(self, ifname: str, args: tuple[str, ...]) -> None:
        self.ifname = ifname
        # stdbuf: candump's stdout is a pipe here, and stdio would hold whole blocks back
        self.argv = ["stdbuf", "-oL", "candump", "-L", *args, ifname]
        self._proc = subprocess.Popen(
            self.argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._frames: list[CandumpFrame] = []
        self._eof = False
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def _pump(self, timeout: float) -> bool:
        """Move one line (waiting up to ``timeout``) into frames; False if none came."""
        if self._eof:
            return False
        try:
            line = self._lines.get(timeout=timeout)
        except queue.Empty:
            return False
        if line is None:
            self._eof = True
            return False
        self._frames.append(CandumpFrame.parse(line))
        return True

    def sync(self, timeout: float = WAIT) -> None:
        """Return once candump has printed a sync frame sent after it started."""
        deadline = time.monotonic() + timeout
        n = 0
        while time.monotonic() < deadline:
            n += 1
            tag = _SYNC_TAG + n.to_bytes(4, "little")
            _raw_send(self.ifname, SYNC_ID | CAN_EFF_FLAG, tag)
            until = time.monotonic() + 0.1
            while time.monotonic() < until:
                if not self._pump(0.02):
                    if self._eof:
                        raise RuntimeError(f"{' '.join(self.argv)} exited: {self._stderr()}")
                    continue
                if self._frames[-1].is_sync:
                    self._frames.clear()  # everything before belongs to no test
                    return
        raise TimeoutError(f"{' '.join(self.argv)} printed no sync frame in {timeout} s")

    def frames(self) -> list[CandumpFrame]:
        """Frames captured so far (after the sync), without sync frames."""
        while self._pump(0.0):
            pass
        return [f for f in self._frames if not f.is_sync]

    def wait_for(
        self, predicate: Callable[[CandumpFrame], bool], timeout: float = WAIT
    ) -> CandumpFrame:
        """The first captured frame (not a sync frame) satisfying ``predicate``."""
        deadline = time.monotonic() + timeout
        seen = 0
        while True:
            for f in self._frames[seen:]:
                if not f.is_sync and predicate(f):
                    return f
            seen = len(self._frames)
            left = deadline - time.monotonic()
            if left <= 0 or (not self._pump(left) and self._eof):
                got = [f.line for f in self.frames()]
                raise TimeoutError(f"candump saw no matching frame in {timeout} s; got {got}")

    def _stderr(self) -> str:
        if self._proc.poll() is None or self._proc.stderr is None:
            return ""
        return self._proc.stderr.read().strip()

    def stop(self) -> None:
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=WAIT)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._reader.join(timeout=WAIT)
        for f in (self._proc.stdout, self._proc.stderr):
            if f is not None:
                f.close()


@pytest.fixture
def candump(vcan0: str) -> Iterator[Callable[..., Candump]]:
    dumps: list[Candump] = []

    def start(*args: str) -> Candump:
        dump = Candump(vcan0, args)
        dumps.append(dump)
        dump.sync()
        return dump

    yield start
    for dump in dumps:
        dump.stop()
