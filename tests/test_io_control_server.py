"""The control server over a real Unix socket: framing, limits, timeouts, lifecycle."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import os
import random
import shutil
import socket
import stat
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from structlog.testing import capture_logs
from test_control import World, straight_path

from implementd.core.path import Path as TrackPath
from implementd.errors import ConfigError
from implementd.io.control_server import ControlServer, ControlServerSettings
from implementd.io.state_file import StateStore
from implementd.protocol.control import Outcome, Pending


@pytest.fixture
def sock_dir() -> Iterator[Path]:
    # pytest's tmp_path can exceed the 107-byte AF_UNIX limit; keep this one short.
    folder = Path(tempfile.mkdtemp(prefix="ictl", dir="/tmp"))
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


def run(coro: Awaitable[None]) -> None:
    asyncio.run(asyncio.wait_for(coro, 30.0))


async def read_reply(reader: asyncio.StreamReader, timeout: float = 5.0) -> dict[str, Any]:
    line = await asyncio.wait_for(reader.readline(), timeout)
    assert line.endswith(b"\n"), line[:100]
    reply: dict[str, Any] = json.loads(line)
    return reply


async def expect_eof(reader: asyncio.StreamReader, timeout: float = 5.0) -> None:
    assert await asyncio.wait_for(reader.read(), timeout) == b""


def server_for(world: World, path: Path, **overrides: Any) -> ControlServer:
    settings = ControlServerSettings(path=path, **overrides)
    return ControlServer(world.handler, settings, effects=world.runner, clock=lambda: world.now)


def test_serves_requests_in_order_with_mode_0660(tmp_path: Path, sock_dir: Path) -> None:
    world = World(tmp_path).ready()
    path = sock_dir / "control.sock"

    async def main() -> None:
        async with server_for(world, path) as server:
            info = os.stat(path)
            assert stat.S_ISSOCK(info.st_mode)
            assert stat.S_IMODE(info.st_mode) == 0o660
            reader, writer = await asyncio.open_unix_connection(str(path))
            # Pipelined: three requests in one write, three replies in order.
            writer.write(
                b'{"id": 1, "cmd": "status"}\n'
                b'{"id": 2, "cmd": "law", "law": "classical"}\n'
                b"\n"
                b'{"id": 3, "cmd": "nope"}\r\n'
            )
            await writer.drain()
            first, second, third = [await read_reply(reader) for _ in range(3)]
            assert (first["id"], first["ok"], first["mode"]) == (1, True, "ready")
            assert (second["id"], second["ok"]) == (2, True)
            assert (third["id"], third["error"]["code"]) == (3, "unknown_command")
            assert world.core.settings.law.value == "classical"
            assert server.clients == 1
            writer.close()
        assert not path.exists()  # closing removes the socket file

    run(main())


def test_close_disconnects_clients(tmp_path: Path, sock_dir: Path) -> None:
    world = World(tmp_path)
    path = sock_dir / "c.sock"

    async def main() -> None:
        server = server_for(world, path)
        await server.start()
        reader, writer = await asyncio.open_unix_connection(str(path))
        writer.write(b'{"cmd": "status"}\n')
        assert (await read_reply(reader))["ok"]
        await server.close()
        await expect_eof(reader)
        assert server.clients == 0
        assert not path.exists()
        with pytest.raises((ConnectionRefusedError, FileNotFoundError)):
            await asyncio.open_unix_connection(str(path))
        writer.close()

    run(main())


def test_stale_socket_file_is_replaced(tmp_path: Path, sock_dir: Path) -> None:
    path = sock_dir / "s.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))  # a crashed daemon: bound, never listening, file left behind
    stale.close()
    assert path.exists()
    world = World(tmp_path)

    async def main() -> None:
        async with server_for(world, path):
            reader, writer = await asyncio.open_unix_connection(str(path))
            writer.write(b'{"cmd": "status"}\n')
            assert (await read_reply(reader))["ok"]
            writer.close()

    run(main())


def test_refuses_to_start_when_another_daemon_listens(tmp_path: Path, sock_dir: Path) -> None:
    path = sock_dir / "busy.sock"
    world = World(tmp_path)

    async def main() -> None:
        async with server_for(world, path):
            second = server_for(World(tmp_path), path)
            with pytest.raises(ConfigError, match="already listening") as info:
                await second.start()
            assert info.value.key == "control.socket"
            # The first one is untouched and still serves.
            reader, writer = await asyncio.open_unix_connection(str(path))
            writer.write(b'{"cmd": "status"}\n')
            assert (await read_reply(reader))["ok"]
            writer.close()
            await second.close()  # never started: nothing to remove
            assert path.exists()

    run(main())


def test_refuses_a_non_socket_path_and_a_missing_directory(tmp_path: Path, sock_dir: Path) -> None:
    regular = sock_dir / "file.sock"
    regular.write_text("important")
    world = World(tmp_path)

    async def main() -> None:
        with pytest.raises(ConfigError, match="not a socket"):
            await server_for(world, regular).start()
        with pytest.raises(ConfigError, match="does not exist"):
            await server_for(world, sock_dir / "nope" / "c.sock").start()

    run(main())
    assert regular.read_text() == "important"


def test_settings_are_validated(sock_dir: Path) -> None:
    with pytest.raises(ConfigError, match="107 bytes"):
        ControlServerSettings(path=sock_dir / ("x" * 120))
    with pytest.raises(ConfigError, match="idle_timeout"):
        ControlServerSettings(idle_timeout=0.0)
    with pytest.raises(ConfigError, match="max_clients"):
        ControlServerSettings(max_clients=0)


class Turns:
    """Counts event-loop turns (a task that only yields) and which turn each request ran in."""

    def __init__(self, handler: Any) -> None:
        self.handler = handler
        self.turn = 0
        self.seen: list[int] = []

    def handle_line(self, line: bytes, now: float) -> bytes:
        self.seen.append(self.turn)
        reply: bytes = self.handler.handle_line(line, now)
        return reply

    def complete(self, pending: Pending, outcome: Outcome, now: float) -> bytes:
        reply: bytes = self.handler.complete(pending, outcome, now)
        return reply

    async def spin(self, stop: asyncio.Event) -> None:
        while not stop.is_set():
            self.turn += 1
            await asyncio.sleep(0)


def test_garbage_flood_gets_error_replies_and_does_not_stall_the_loop(
    tmp_path: Path, sock_dir: Path
) -> None:
    world = World(tmp_path)
    path = sock_dir / "g.sock"
    rng = random.Random(7)
    # Many short lines: the most requests per byte the server buffers (64 KiB limit).
    lines = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40))) for _ in range(5000)]
    lines = [line.replace(b"\n", b"") + b"\n" for line in lines]
    lines = [line for line in lines if line.strip()]
    turns = Turns(world.handler)

    async def main() -> None:
        stop = asyncio.Event()
        async with ControlServer(turns, ControlServerSettings(path=path)):
            spinner = asyncio.create_task(turns.spin(stop))
            reader, writer = await asyncio.open_unix_connection(str(path), limit=1 << 20)

            async def flood() -> None:
                writer.write(b"".join(lines) + b'{"id": "last", "cmd": "status"}\n')
                await writer.drain()

            flooding = asyncio.create_task(flood())
            replies = [await read_reply(reader) for _ in range(len(lines) + 1)]
            await flooding
            stop.set()
            await spinner
            writer.close()
        assert all(reply["ok"] is False for reply in replies[:-1])
        assert {reply["error"]["code"] for reply in replies[:-1]} <= {"bad_json", "bad_request"}
        assert replies[-1]["id"] == "last"
        assert replies[-1]["ok"]
        # Every request ran in a loop turn of its own: the server yields after each one, so the
        # control loop's timers run between any two requests however fast they arrive. (Without
        # the yield, a buffer full of short lines is handled in one turn: thousands of requests.)
        assert len(turns.seen) == len(replies)
        longest = max(len(list(group)) for _, group in itertools.groupby(turns.seen))
        assert longest == 1, longest

    run(main())


def test_silent_client_is_timed_out_without_disturbing_others(
    tmp_path: Path, sock_dir: Path
) -> None:
    world = World(tmp_path)
    path = sock_dir / "t.sock"

    async def main() -> None:
        async with server_for(world, path, idle_timeout=0.3) as server:
            silent_reader, silent_writer = await asyncio.open_unix_connection(str(path))
            talker_reader, talker_writer = await asyncio.open_unix_connection(str(path))
            start = time.monotonic()
            for _ in range(4):  # a client that talks every 0.1 s is never timed out
                talker_writer.write(b'{"cmd": "status"}\n')
                assert (await read_reply(talker_reader))["ok"]
                await asyncio.sleep(0.1)
            reply = await read_reply(silent_reader)
            waited = time.monotonic() - start
            assert reply["error"]["code"] == "idle_timeout"
            assert 0.25 <= waited < 2.0
            await expect_eof(silent_reader)
            talker_writer.write(b'{"cmd": "status"}\n')
            assert (await read_reply(talker_reader))["ok"]
            assert server.stats["idle_timeouts"] == 1
            silent_writer.close()
            talker_writer.close()

    run(main())


@pytest.mark.parametrize("newline", [True, False])
def test_a_1_mb_line_is_refused_and_closed(tmp_path: Path, sock_dir: Path, newline: bool) -> None:
    world = World(tmp_path)
    path = sock_dir / "l.sock"

    async def main() -> None:
        async with server_for(world, path) as server:
            reader, writer = await asyncio.open_unix_connection(str(path))
            big = b'{"cmd": "status", "pad": "' + b"x" * (1 << 20) + b'"}'
            writer.write(big + (b"\n" if newline else b""))
            with contextlib.suppress(ConnectionError):
                await writer.drain()
            reply = await read_reply(reader)
            assert reply["error"]["code"] == "line_too_long"
            await expect_eof(reader)
            writer.close()
            assert server.stats["lines_too_long"] == 1
            # The server still serves others.
            reader, writer = await asyncio.open_unix_connection(str(path))
            writer.write(b'{"cmd": "status"}\n')
            assert (await read_reply(reader))["ok"]
            writer.close()

    run(main())


def test_a_line_just_under_the_limit_is_answered(tmp_path: Path, sock_dir: Path) -> None:
    world = World(tmp_path)
    path = sock_dir / "u.sock"

    async def main() -> None:
        async with server_for(world, path, max_line_bytes=4096):
            reader, writer = await asyncio.open_unix_connection(str(path))
            head = b'{"id": 1, "cmd": "status", "pad": "'
            line = head + b"x" * (4000 - len(head)) + b'"}\n'
            writer.write(line)
            reply = await read_reply(reader)
            assert reply["error"]["code"] == "bad_request"  # unknown field, but answered
            assert "pad" in reply["error"]["message"]
            writer.close()

    run(main())


def test_a_newcomer_evicts_the_client_idle_the_longest(tmp_path: Path, sock_dir: Path) -> None:
    """max_clients idle connections never lock a newcomer out (issue 10 item 7): the one idle
    the longest is told idle_timeout and closed, the newcomer is served at once."""
    world = World(tmp_path)
    path = sock_dir / "m.sock"
    server = ControlServer(
        world.handler, ControlServerSettings(path=path, max_clients=3), clock=time.monotonic
    )

    async def main() -> None:
        async with server:
            clients = [await asyncio.open_unix_connection(str(path)) for _ in range(3)]
            for reader, writer in clients:  # served, one after the other: idle since then
                writer.write(b'{"cmd": "status"}\n')
                assert (await read_reply(reader))["ok"]
                await asyncio.sleep(0.01)
            # the first becomes the most recently active: the second is now idle the longest
            clients[0][1].write(b'{"cmd": "status"}\n')
            assert (await read_reply(clients[0][0]))["ok"]
            with capture_logs() as logs:
                reader, writer = await asyncio.open_unix_connection(str(path))
                writer.write(b'{"cmd": "disengage"}\n')
                assert (await read_reply(reader))["ok"]
                evicted = await read_reply(clients[1][0])
                assert evicted["error"]["code"] == "idle_timeout"
                assert "make room" in evicted["error"]["message"]
                await expect_eof(clients[1][0])
                for index in (0, 2):  # the others are still served
                    clients[index][1].write(b'{"cmd": "status"}\n')
                    assert (await read_reply(clients[index][0]))["ok"]
            assert server.stats["evicted_idle"] == 1
            assert server.clients == 3
            crowded = [e for e in logs if e["event"] == "control_clients_crowded"]
            assert [(e["evicted_idle"], e["refused_busy"]) for e in crowded] == [(1, 0)]
            for _, w in [*clients, (reader, writer)]:
                w.close()

    run(main())


def test_only_busy_clients_make_a_newcomer_wait_and_refusals_are_summarised(
    tmp_path: Path, sock_dir: Path
) -> None:
    """A client in the middle of a request (a path load) keeps its slot: newcomers get
    too_many_clients, and 200 of them are logged as a summary, not as 200 warnings."""
    world = World(tmp_path).ready()
    started, release = threading.Event(), threading.Event()

    def slow(file: str) -> TrackPath:
        started.set()
        assert release.wait(20.0)
        return straight_path("slow")

    world.loader = slow
    path = sock_dir / "b.sock"
    server = ControlServer(
        world.handler,
        ControlServerSettings(path=path, max_clients=1),
        effects=world.runner,
        clock=time.monotonic,
    )

    async def main() -> None:
        async with server:
            r1, w1 = await asyncio.open_unix_connection(str(path))
            w1.write(b'{"id": 1, "cmd": "path", "file": "/fields/slow.csv"}\n')
            await w1.drain()
            while not started.is_set():
                await asyncio.sleep(0.01)
            for _ in range(200):
                reader, writer = await asyncio.open_unix_connection(str(path))
                reply = await read_reply(reader)
                assert reply["error"]["code"] == "too_many_clients"
                writer.close()
            release.set()
            assert (await read_reply(r1, timeout=20.0))["ok"]
            w1.close()

    try:
        with capture_logs() as logs:
            run(main())
    finally:
        release.set()
    assert server.stats["refused_too_many"] == 200
    crowded = [e for e in logs if e["event"] == "control_clients_crowded"]
    # the first at once, the rest together (every 5 s, and what is left at the close)
    assert 2 <= len(crowded) <= 4, crowded
    assert crowded[0]["refused_busy"] == 1
    assert sum(e["refused_busy"] for e in crowded) == 200


def test_final_line_without_newline_is_answered(tmp_path: Path, sock_dir: Path) -> None:
    world = World(tmp_path)
    path = sock_dir / "f.sock"

    async def main() -> None:
        async with server_for(world, path):
            reader, writer = await asyncio.open_unix_connection(str(path))
            writer.write(b'{"id": 9, "cmd": "status"}')
            writer.write_eof()
            reply = await read_reply(reader)
            assert (reply["id"], reply["ok"]) == (9, True)
            await expect_eof(reader)
            writer.close()

    run(main())


def test_a_client_that_never_reads_is_dropped(tmp_path: Path, sock_dir: Path) -> None:
    world = World(tmp_path).ready()
    path = sock_dir / "r.sock"

    async def main() -> None:
        async with server_for(world, path, write_timeout=0.2) as server:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.connect(str(path))
            sock.setblocking(False)
            request = b'{"cmd": "status"}\n' * 50
            deadline = time.monotonic() + 10.0
            while server.stats["dropped"] == 0 and time.monotonic() < deadline:
                with contextlib.suppress(BlockingIOError, ConnectionError):
                    sock.send(request)
                await asyncio.sleep(0.01)
            assert server.stats["dropped"] == 1
            sock.close()
            for _ in range(100):
                if server.clients == 0:
                    break
                await asyncio.sleep(0.01)
            assert server.clients == 0

    run(main())


class Raising:
    def handle_line(self, line: bytes, now: float) -> bytes:
        raise RuntimeError("handler bug")


class NoNewline:
    def handle_line(self, line: bytes, now: float) -> bytes:
        return b'{"ok": true}'


@pytest.mark.parametrize(
    ("handler", "check"),
    [
        (Raising(), lambda reply: reply["error"]["code"] == "internal_error"),
        (NoNewline(), lambda reply: reply == {"ok": True}),
    ],
)
def test_handler_faults_are_contained(
    sock_dir: Path, handler: Any, check: Callable[[dict[str, Any]], bool]
) -> None:
    path = sock_dir / "h.sock"

    async def main() -> None:
        async with ControlServer(handler, ControlServerSettings(path=path)):
            reader, writer = await asyncio.open_unix_connection(str(path))
            for _ in range(2):
                writer.write(b'{"cmd": "status"}\n')
                assert check(await read_reply(reader))
            writer.close()

    run(main())


def test_a_path_load_runs_off_the_loop_while_others_are_served(
    tmp_path: Path, sock_dir: Path
) -> None:
    """The loader blocks until released: had it run on the loop, nothing else would be answered
    (and this test would time out)."""
    world = World(tmp_path).ready()
    started = threading.Event()
    release = threading.Event()
    loaded = straight_path("slow")

    def slow(file: str) -> TrackPath:
        started.set()
        assert release.wait(20.0)
        return loaded

    world.loader = slow
    path = sock_dir / "e.sock"
    before = world.core.controller

    async def main() -> None:
        async with server_for(world, path):
            r1, w1 = await asyncio.open_unix_connection(str(path))
            w1.write(b'{"id": 1, "cmd": "path", "file": "/fields/slow.csv"}\n')
            await w1.drain()
            while not started.is_set():
                await asyncio.sleep(0.01)
            r2, w2 = await asyncio.open_unix_connection(str(path))
            w2.write(b'{"id": 2, "cmd": "status"}\n{"id": 3, "cmd": "path", "file": "/x.csv"}\n')
            await w2.drain()
            status = await read_reply(r2)
            assert status["ok"]
            assert status["path"]["name"] == "straight"  # the old path, still in use
            busy = await read_reply(r2)
            assert busy["error"]["code"] == "busy"
            assert world.core.controller is before
            release.set()
            reply = await read_reply(r1, timeout=20.0)
            assert reply["id"] == 1
            assert reply["ok"], reply
            assert reply["path"]["name"] == "slow"
            assert world.core.controller is not None
            assert world.core.controller.path is loaded
            for writer in (w1, w2):
                writer.close()

    try:
        run(main())
    finally:
        release.set()


def test_the_reply_to_a_change_comes_after_its_state_write(tmp_path: Path, sock_dir: Path) -> None:
    store = StateStore(tmp_path / "state.json")
    world = World(tmp_path, state_store=store)
    path = sock_dir / "w.sock"

    async def main() -> None:
        async with server_for(world, path):
            reader, writer = await asyncio.open_unix_connection(str(path))
            values = (0.25, 0.26, 0.27, 0.28)
            for k, k_y in enumerate(values):
                writer.write(json.dumps({"id": k, "cmd": "gains", "k_y": k_y}).encode() + b"\n")
            await writer.drain()
            for k in range(len(values)):
                reply = await read_reply(reader)
                assert reply["id"] == k
                assert reply["persisted"] is True
                saved = store.load()  # on disk before the reply went out
                assert saved is not None
                # This change, or a later pipelined one the server has saved since (on a busy
                # machine the client reads the file after the next write): never an earlier one.
                assert saved.gains.backstepping.k_y in values[k:]
            writer.close()

    run(main())
