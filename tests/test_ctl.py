"""``implementd ctl`` against a live control server (real Unix socket, server loop in a thread)."""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import shutil
import socket
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_control import World, write_csv_path

from implementd.cli.ctl import CLEAR_SCREEN, add_arguments, build_request, run
from implementd.core.laws import LawName
from implementd.core.supervisor import Mode
from implementd.io.control_server import ControlServer, ControlServerSettings
from implementd.io.files import load_path


class LiveDaemon:
    """A ControlServer on its own event loop thread; only that thread touches the core."""

    def __init__(self, world: World, path: Path) -> None:
        self.world = world
        self.path = path
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.server = ControlServer(
            world.handler,
            ControlServerSettings(path=path),
            effects=world.runner,
            clock=lambda: world.now,
        )
        asyncio.run_coroutine_threadsafe(self.server.start(), self.loop).result(5.0)

    def stop(self) -> None:
        if self.loop.is_closed():
            return
        asyncio.run_coroutine_threadsafe(self.server.close(), self.loop).result(5.0)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5.0)
        self.loop.close()


@pytest.fixture
def sock_dir() -> Iterator[Path]:
    folder = Path(tempfile.mkdtemp(prefix="ictl", dir="/tmp"))
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture
def daemon(tmp_path: Path, sock_dir: Path) -> Iterator[LiveDaemon]:
    world = World(tmp_path, lateral=0.2).ready()
    world.loader = lambda name: load_path(name, smoothing_length=0.0)
    live = LiveDaemon(world, sock_dir / "control.sock")
    yield live
    live.stop()


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="implementd ctl")
    add_arguments(parser)
    return parser.parse_args(argv)


class TtyIO(io.StringIO):
    def isatty(self) -> bool:
        return True


def ctl(
    *argv: str, socket_path: Path | None = None, out: io.StringIO | None = None
) -> tuple[int, str, str]:
    args = ["--socket", str(socket_path)] if socket_path is not None else []
    stdout = out if out is not None else io.StringIO()
    stderr = io.StringIO()
    code = run(parse([*args, *argv]), out=stdout, err=stderr)
    return code, stdout.getvalue(), stderr.getvalue()


def test_status_human_and_json(daemon: LiveDaemon) -> None:
    code, out, err = ctl("status", socket_path=daemon.path)
    assert (code, err) == (0, "")
    assert "mode       ready" in out
    assert "fix        4 (RTK fixed)" in out
    assert "faults     none" in out
    assert "implement  rear-weeder (Ts -2.50 m, Ty -0.50 m)" in out
    assert "law        backstepping (k_y 0.21 k_theta 0.63 kp 0.1323 kd 0.63)" in out
    y_line = next(line for line in out.splitlines() if line.startswith("y_T"))
    assert y_line.split()[1] == "-0.300"  # O 0.2 m left, implement 0.5 m right of O
    # --json before or after the subcommand; the reply is the daemon's, parsed.
    for argv in (["--json", "status"], ["status", "--json"]):
        code, out, _ = ctl(*argv, socket_path=daemon.path)
        reply = json.loads(out)
        assert code == 0
        assert reply["ok"] is True
        assert reply["mode"] == "ready"
        assert reply["deviation"]["y_t"] == pytest.approx(-0.3, abs=3e-3)


def test_socket_option_after_the_subcommand(daemon: LiveDaemon) -> None:
    code, out, _ = ctl("status", "--socket", str(daemon.path))
    assert code == 0
    assert "mode       ready" in out


def test_engage_and_disengage(daemon: LiveDaemon) -> None:
    code, out, _ = ctl("engage", socket_path=daemon.path)
    assert (code, out.strip()) == (0, "mode: engaged")
    assert daemon.world.core.mode is Mode.ENGAGED
    code, out, _ = ctl("disengage", socket_path=daemon.path)
    assert (code, out.strip()) == (0, "mode: ready")


def test_engage_refused_exits_1_with_reasons(tmp_path: Path, sock_dir: Path) -> None:
    world = World(tmp_path)
    world.core.tick(0.0)  # nothing heard yet: standby
    live = LiveDaemon(world, sock_dir / "c.sock")
    try:
        code, out, err = ctl("engage", socket_path=live.path)
        assert code == 1
        assert out == ""
        assert err.startswith("implementd ctl: refused: engage refused in mode standby")
        assert "  - gnss_stale: " in err
        code, out, err = ctl("--json", "engage", socket_path=live.path)
        assert code == 1
        assert json.loads(out)["error"]["code"] == "refused"
    finally:
        live.stop()


def test_law_and_gains(daemon: LiveDaemon) -> None:
    code, out, _ = ctl("law", "classical", socket_path=daemon.path)
    assert code == 0
    assert out.startswith("law: backstepping -> classical (regulates O)")
    assert daemon.world.core.settings.law is LawName.CLASSICAL
    code, out, _ = ctl("gains", "--kp", "0.2", "--kd", "0.8", socket_path=daemon.path)
    assert code == 0
    assert "-> k_y 0.21 k_theta 0.63 kp 0.2 kd 0.8" in out
    assert "5 % settling distance (classical)" in out
    code, _, err = ctl("gains", "--k-y", "50", socket_path=daemon.path)
    assert code == 1
    assert "out_of_range" in err
    code, out, _ = ctl(
        "gains", "--k-y", "0.3", "--k-theta", "0.9", "--match-classical", socket_path=daemon.path
    )
    assert code == 0
    gains = daemon.world.core.settings.gains
    assert gains.classical.kp == pytest.approx(0.27)
    assert gains.classical.kd == pytest.approx(0.9)


def test_geometry_explicit_preset_and_list(daemon: LiveDaemon) -> None:
    code, out, _ = ctl(
        "geometry", "--ts", "1.8", "--ty", "0", "--name", "hoe", socket_path=daemon.path
    )
    assert code == 0, out
    assert "implement: rear-weeder (Ts -2.50 m, Ty -0.50 m) -> hoe (Ts +1.80 m, Ty +0.00 m)" in out
    assert "y_T -0.300 m -> +0.200 m (change +0.500 m)" in out  # y = 0.2, theta~ = 0
    assert "not saved" in out  # this handler has no state file
    code, out, _ = ctl("geometry", "use", "side-mower", socket_path=daemon.path)
    assert code == 0
    assert daemon.world.core.settings.implement.name == "side-mower"
    code, out, _ = ctl("geometry", "list", socket_path=daemon.path)
    assert code == 0
    assert out.splitlines()[0] == "active: side-mower"
    assert any(
        line.split()[0] == "rear-weeder" and "H5 ok" in line for line in out.splitlines()[1:]
    )
    code, _, err = ctl("geometry", "use", "plough", socket_path=daemon.path)
    assert code == 1
    assert "unknown_preset" in err


def test_geometry_usage_errors_exit_2(daemon: LiveDaemon) -> None:
    before = daemon.world.core.settings
    for argv in (["geometry", "--ts", "1.0"], ["geometry"], ["geometry", "--ts", "1", "use", "x"]):
        code, _, err = ctl(*argv, socket_path=daemon.path)
        assert code == 2, argv
        assert err.startswith("implementd ctl: geometry")
    assert daemon.world.core.settings is before
    code, _, err = ctl("gains", socket_path=daemon.path)
    assert code == 2
    assert "at least one" in err
    with pytest.raises(SystemExit) as info:  # argparse: bad usage is exit 2 too
        parse(["law", "pid"])
    assert info.value.code == 2


def test_path_is_sent_absolute(
    daemon: LiveDaemon, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    xs = np.linspace(0.0, 60.0, 121)
    write_csv_path(tmp_path / "row.csv", xs, np.zeros_like(xs))
    monkeypatch.chdir(tmp_path)
    assert build_request(parse(["path", "row.csv"])) == {
        "cmd": "path",
        "file": str(tmp_path.resolve() / "row.csv"),
    }
    code, out, err = ctl("path", "row.csv", socket_path=daemon.path)
    assert code == 0, err
    assert out.startswith("path: ")
    assert "(60.0 m" in out
    code, _, err = ctl("path", "missing.csv", socket_path=daemon.path)
    assert code == 1
    assert "path_invalid" in err


def test_watch_refreshes_count_times(daemon: LiveDaemon) -> None:
    code, out, _ = ctl(
        "status", "--watch", "--count", "3", "--interval", "0.05", socket_path=daemon.path
    )
    assert code == 0
    assert out.count("mode       ready") == 3
    assert CLEAR_SCREEN not in out  # not a terminal
    assert "implement" not in out  # the compact view
    tty = TtyIO()
    code, out, _ = ctl(
        "status", "--watch", "--count", "2", "--interval", "0.05", socket_path=daemon.path, out=tty
    )
    assert code == 0
    assert out.count(CLEAR_SCREEN) == 2
    code, out, _ = ctl(
        "--json", "status", "--watch", "--count", "2", "--interval", "0.01", socket_path=daemon.path
    )
    assert [json.loads(line)["mode"] for line in out.splitlines()] == ["ready", "ready"]
    code, _, _err = ctl("status", "--watch", "--count", "0", socket_path=daemon.path)
    assert code == 2


def test_watch_ends_with_2_when_the_daemon_goes_away(daemon: LiveDaemon) -> None:
    result: dict[str, Any] = {}

    def watch() -> None:
        result["out"] = ctl("status", "--watch", "--interval", "0.05", socket_path=daemon.path)

    thread = threading.Thread(target=watch)
    thread.start()
    threading.Event().wait(0.3)
    daemon.stop()
    thread.join(10.0)
    assert not thread.is_alive()
    code, out, err = result["out"]
    assert code == 2
    assert "mode       ready" in out
    assert "implementd ctl: " in err


def test_cannot_connect_exits_2(sock_dir: Path) -> None:
    code, out, err = ctl("status", socket_path=sock_dir / "none.sock")
    assert (code, out) == (2, "")
    assert "no daemon socket" in err
    regular = sock_dir / "file.sock"
    regular.write_text("")
    code, _, err = ctl("status", socket_path=regular)
    assert code == 2
    assert "implementd ctl: " in err
    # A bound socket nobody listens on (a crashed daemon).
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(sock_dir / "stale.sock"))
    try:
        code, _, err = ctl("status", socket_path=sock_dir / "stale.sock")
    finally:
        stale.close()
    assert code == 2
    assert "connection refused" in err


@pytest.mark.parametrize(
    ("reply", "message"),
    [
        (b"hello\n", "not JSON"),
        (b"[1]\n", "not understood"),
        (b"", "without replying"),
        (b'{"id": 99, "ok": true}\n', "expected 1"),
    ],
)
def test_a_bad_reply_exits_2(sock_dir: Path, reply: bytes, message: str) -> None:
    path = sock_dir / "bad.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen(1)

    def serve() -> None:
        conn, _ = listener.accept()
        conn.recv(4096)
        conn.sendall(reply)
        conn.close()

    thread = threading.Thread(target=serve)
    thread.start()
    try:
        code, _, err = ctl("status", socket_path=path)
    finally:
        thread.join(5.0)
        listener.close()
    assert code == 2
    assert message in err


def test_no_reply_times_out_with_2(sock_dir: Path) -> None:
    path = sock_dir / "slow.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen(1)
    try:
        code, _, err = ctl("--timeout", "0.2", "status", socket_path=path)
    finally:
        listener.close()
    assert code == 2
    assert "no reply" in err


def test_status_text_says_which_faults_are_symptoms_of_which_root() -> None:
    from implementd.cli.ctl import format_status

    reply = {
        "mode": "fault",
        "faults": [
            {"name": "encoder_stale", "description": "d1", "root": True, "symptom_of": []},
            {
                "name": "off_path",
                "description": "d2",
                "root": False,
                "symptom_of": ["encoder_stale"],
            },
        ],
        "root_faults": ["encoder_stale"],
    }
    lines = format_status(reply, compact=True).splitlines()
    assert "  - encoder_stale: d1" in lines
    assert "  - off_path: d2 (symptom of encoder_stale)" in lines


def test_presets_list_keeps_the_description_apart_from_the_verdict() -> None:
    """'H5 ok, unstable' overflowed its column: "H5 ok, unstable far behind" read as one phrase."""
    from implementd.cli.ctl import format_reply

    reply = {
        "active": "rear-weeder",
        "presets": [
            {
                "name": "far",
                "ts": -6.0,
                "ty": 0.0,
                "h5_ok": True,
                "stable": False,
                "description": "far behind",
            },
            {
                "name": "wide",
                "ts": -9.0,
                "ty": 0.0,
                "h5_ok": False,
                "stable": False,
                "description": "wider",
            },
            {
                "name": "rear-weeder",
                "ts": -2.5,
                "ty": -0.5,
                "h5_ok": True,
                "stable": True,
                "description": "the paper's",
            },
        ],
    }
    lines = format_reply("presets", reply).splitlines()[1:]
    verdicts = [line.split(" m  ")[-1] for line in lines]
    assert verdicts == [
        "H5 ok, unstable        far behind",
        "H5 violated, unstable  wider",
        "H5 ok                  the paper's",
    ]
