"""The control socket: an asyncio Unix-domain server in front of :class:`ControlHandler`.

Theory of operation
-------------------
The protocol (newline-delimited JSON requests and replies, error codes) is documented in
:mod:`implementd.protocol.control`; this module only moves lines. It runs on the daemon's single
event loop next to the control loop, so it must never hold the loop for long nor let a client do so:

* **Start**: the socket's directory must exist (systemd ``RuntimeDirectory=``). A socket file
  already there is probed: if something accepts a connection another daemon is listening and
  the start is refused; if the connection is refused the file is stale (a crash) and is removed.
  A path that exists but is not a socket is never removed. After ``bind`` the file is chmod-ed
  to ``mode`` (0660: owner and group may steer; the directory's own permissions cover the
  instant between bind and chmod).
* **Per client**: lines are read with ``readuntil(b"\\n")`` under a ``limit`` of
  ``max_line_bytes`` (so a client can make the daemon buffer at most about twice that); a longer
  line gets a ``line_too_long`` reply and the connection is closed (after dropping, for at most
  a second, what the client is still sending: closing a Unix socket with unread input resets it
  and the client could lose the reply). Each wait for a line is
  bounded by ``idle_timeout`` (a client that connects and says nothing is told
  ``idle_timeout`` and closed); each reply is written and drained within ``write_timeout`` (a
  client that never reads is dropped instead of buffering replies forever). After every request
  the client yields to the loop (``sleep(0)``), so a flood of buffered lines is interleaved with
  the control ticks rather than processed in one burst. Blank lines are ignored; a final line
  without a newline before EOF is still answered.
* **Bounded clients, and room for an operator**: at most ``max_clients`` connections are
  served at once. A newcomer beyond that does not wait for a silent client's ``idle_timeout``:
  the client idle the longest (waiting for its next request line, a partial line included;
  never one whose request is being handled) is told ``idle_timeout`` ("closed to make room")
  and dropped, and the newcomer is served. Connecting is therefore enough to get a request
  through (``ctl disengage``), however many idle connections someone holds: an idle client
  cannot keep a slot against a newcomer, and the newcomer, the most recently active, is the
  last to be dropped. Only when every slot is in the middle of a request does a newcomer get
  ``too_many_clients`` and is closed at once. Evictions and refusals are logged as a
  summary (the first at once, then at most one line per ``_CROWD_LOG_INTERVAL`` with the
  counts since the last), never one line each.
* Each line goes to ``handler.handle_line(line, clock())``; the reply is one line, or a
  :class:`~implementd.protocol.control.Pending` effect (a path to load, the state file to
  write). The effect runs off the loop (:class:`~implementd.io.effects.EffectRunner`: a
  thread for state writes, a child process for path loads) while the loop goes on ticking;
  its outcome goes back to ``handler.complete`` on the loop, between two ticks, and that
  reply is sent. The client's next request waits for it (replies
  stay in order); other clients are served meanwhile.
* **Close**: stop listening, cancel the clients, remove the socket file (only if it is still
  the one this server bound).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import math
import os
import stat
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Protocol

import structlog
from structlog.typing import FilteringBoundLogger

from implementd.errors import ConfigError
from implementd.protocol.control import (
    MAX_LINE_BYTES,
    Effect,
    EffectFailed,
    ErrorCode,
    Outcome,
    Pending,
    error_line,
)

DEFAULT_SOCKET = Path("/run/implementd/control.sock")
_PROBE_TIMEOUT = 1.0
# Before closing on an error, unread input is read and dropped for a moment: closing a Unix
# socket with unread data resets the connection, and the client could lose the error reply.
_LINGER_TOTAL = 1.0
_LINGER_QUIET = 0.1
_LINGER_MAX_BYTES = 16 * 1024 * 1024
_CROWD_LOG_INTERVAL = 5.0  # s between summaries of evicted and refused clients


@dataclass(slots=True)
class _Client:
    """A served connection: busy while a request of it is handled, else idle since ``since``."""

    writer: asyncio.StreamWriter
    since: float
    busy: bool = False
    evicted: bool = False


class _CrowdLog:
    """Evicted and refused clients, logged as a rate-limited summary.

    The first event of a quiet spell is logged at once; later ones are counted and logged
    together ``_CROWD_LOG_INTERVAL`` after the last line (a timer on the loop, so a burst that
    then stops is still reported).
    """

    def __init__(self, log: FilteringBoundLogger, clock: Callable[[], float]) -> None:
        self._log = log
        self._clock = clock
        self._pending: Counter[str] = Counter()
        self._logged_at = -math.inf
        self._timer: asyncio.TimerHandle | None = None
        self._clients = 0

    def note(self, kind: str, clients: int) -> None:
        self._pending[kind] += 1
        self._clients = clients
        wait = self._logged_at + _CROWD_LOG_INTERVAL - self._clock()
        if wait <= 0.0:
            self.flush()
        elif self._timer is None:
            self._timer = asyncio.get_running_loop().call_later(wait, self.flush)

    def flush(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if not self._pending:
            return
        counts, self._pending = dict(self._pending), Counter()
        self._logged_at = self._clock()
        self._log.warning(
            "control_clients_crowded",
            evicted_idle=counts.get("evicted", 0),
            refused_busy=counts.get("refused", 0),
            clients=self._clients,
            interval_s=_CROWD_LOG_INTERVAL,
        )


class LineHandler(Protocol):
    def handle_line(self, line: bytes, now: float) -> bytes | Pending: ...

    def complete(self, pending: Pending, outcome: Outcome, now: float) -> bytes | Pending: ...


class EffectExecutor(Protocol):
    """Runs an effect off the loop (:class:`implementd.io.effects.EffectRunner`)."""

    async def run(self, effect: Effect) -> Outcome: ...


@dataclass(frozen=True, slots=True)
class ControlServerSettings:
    """Where and how to listen; times in seconds."""

    path: Path = DEFAULT_SOCKET
    mode: int = 0o660
    max_line_bytes: int = MAX_LINE_BYTES
    idle_timeout: float = 30.0
    write_timeout: float = 5.0
    max_clients: int = 8

    def __post_init__(self) -> None:
        if not 0 <= self.mode <= 0o777:
            raise ConfigError("control.mode", f"must be a permission mode, got {self.mode:o}")
        if self.max_line_bytes < 64:
            raise ConfigError("control.max_line_bytes", "must be at least 64")
        for key, value in (
            ("control.idle_timeout", self.idle_timeout),
            ("control.write_timeout", self.write_timeout),
        ):
            if not value > 0.0:
                raise ConfigError(key, f"must be > 0 s, got {value!r}")
        if self.max_clients < 1:
            raise ConfigError("control.max_clients", "must be at least 1")
        # AF_UNIX paths are limited to 107 bytes on Linux: fail at start, naming the key.
        if len(os.fsencode(self.path)) > 107:
            raise ConfigError("control.socket", f"path longer than 107 bytes: {self.path}")


class ControlServer:
    """Serves the control socket until :meth:`close`."""

    def __init__(
        self,
        handler: LineHandler,
        settings: ControlServerSettings,
        *,
        effects: EffectExecutor | None = None,
        clock: Callable[[], float] = time.monotonic,
        logger: FilteringBoundLogger | None = None,
    ) -> None:
        self.handler = handler
        self.effects = effects
        self.settings = settings
        self.clock = clock
        self.log: FilteringBoundLogger = logger or structlog.get_logger(__name__)
        self.stats: Counter[str] = Counter()
        self._server: asyncio.base_events.Server | None = None
        self._tasks: dict[asyncio.Task[object], _Client] = {}  # served, within max_clients
        self._refusing: set[asyncio.Task[object]] = set()  # told too_many_clients, lingering
        self._identity: tuple[int, int] | None = None
        self._crowd = _CrowdLog(self.log, clock)

    @property
    def path(self) -> Path:
        return self.settings.path

    @property
    def clients(self) -> int:
        return len(self._tasks)

    @property
    def serving(self) -> bool:
        return self._server is not None

    async def __aenter__(self) -> ControlServer:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    # -- lifecycle ----------------------------------------------------------------------------

    async def start(self) -> None:
        if self._server is not None:
            return
        path = self.path
        if not path.parent.is_dir():
            raise ConfigError("control.socket", f"directory {path.parent} does not exist")
        await self._clear_stale(path)
        try:
            server = await asyncio.start_unix_server(
                self._client, path=str(path), limit=self.settings.max_line_bytes
            )
        except OSError as err:
            raise ConfigError(
                "control.socket", f"cannot listen on {path}: {err.strerror or err}"
            ) from err
        try:
            os.chmod(path, self.settings.mode)
            info = os.stat(path)
        except OSError as err:
            server.close()
            raise ConfigError(
                "control.socket", f"cannot set mode of {path}: {err.strerror or err}"
            ) from err
        self._identity = (info.st_dev, info.st_ino)
        self._server = server
        self.log.info("control_socket_listening", path=str(path), mode=f"{self.settings.mode:o}")

    async def _clear_stale(self, path: Path) -> None:
        try:
            info = os.lstat(path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(info.st_mode):
            raise ConfigError(
                "control.socket", f"{path} exists and is not a socket; not removing it"
            )
        try:
            async with asyncio.timeout(_PROBE_TIMEOUT):
                _, writer = await asyncio.open_unix_connection(str(path))
        except (ConnectionRefusedError, FileNotFoundError):
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            self.log.info("control_socket_stale_removed", path=str(path))
            return
        except TimeoutError:
            raise ConfigError(
                "control.socket", f"{path} is busy (a listener that does not accept)"
            ) from None
        except OSError as err:
            if err.errno == errno.ECONNREFUSED:  # pragma: no cover - mapped above
                return
            raise ConfigError(
                "control.socket", f"cannot probe {path}: {err.strerror or err}"
            ) from err
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()
        raise ConfigError(
            "control.socket", f"another daemon is already listening on {path}; refusing to start"
        )

    async def close(self) -> None:
        server = self._server
        self._server = None
        if server is not None:
            server.close()
        tasks = [*self._tasks, *self._refusing]
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)
        self._crowd.flush()
        if server is not None:
            with contextlib.suppress(Exception):
                await server.wait_closed()
            self._remove_socket()
            self.log.info("control_socket_closed", path=str(self.path))

    def _remove_socket(self) -> None:
        identity, self._identity = self._identity, None
        try:
            info = os.lstat(self.path)
        except OSError:
            return
        if identity == (info.st_dev, info.st_ino):
            with contextlib.suppress(OSError):
                self.path.unlink()

    # -- clients ------------------------------------------------------------------------------

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is None:  # pragma: no cover - callbacks always run in a task
            writer.close()
            return
        client = _Client(writer, self.clock())
        self.stats["connections"] += 1
        try:
            if len(self._tasks) >= self.settings.max_clients and not self._evict_idlest():
                self.stats["refused_too_many"] += 1
                self._crowd.note("refused", len(self._tasks))
                self._refusing.add(task)
                await self._send(
                    writer,
                    error_line(
                        ErrorCode.TOO_MANY_CLIENTS,
                        f"all {self.settings.max_clients} control clients are in the middle "
                        "of a request; try again",
                    ),
                )
                await self._linger(reader)
                return
            self._tasks[task] = client
            await self._serve(reader, client)
        except (ConnectionError, TimeoutError):
            self.stats["dropped"] += 1
        except asyncio.CancelledError:
            # close(): the client ends here. Not re-raised: asyncio's stream callback would
            # report each cancelled client task as an error in the log at every stop.
            self.stats["closed_by_server"] += 1
        finally:
            self._tasks.pop(task, None)
            self._refusing.discard(task)
            writer.close()

    def _evict_idlest(self) -> bool:
        """Drop the client idle the longest to make room; False when every client is busy."""
        idle = [(client.since, task) for task, client in self._tasks.items() if not client.busy]
        if not idle:
            return False
        since, task = min(idle, key=lambda item: item[0])
        client = self._tasks.pop(task)
        self.stats["evicted_idle"] += 1
        self._crowd.note("evicted", len(self._tasks) + 1)
        client.evicted = True
        if not client.writer.is_closing():
            # The transport sends what is buffered, then closes; the client's task then sees
            # EOF and returns without handling whatever partial line it had (not a cancel:
            # asyncio's stream callback would report a cancelled client task as an error).
            client.writer.write(
                error_line(
                    ErrorCode.IDLE_TIMEOUT,
                    f"closed to make room for another client (idle {self.clock() - since:.1f} s,"
                    f" the longest of {self.settings.max_clients})",
                )
            )
            client.writer.close()
        return True

    async def _serve(self, reader: asyncio.StreamReader, client: _Client) -> None:
        settings = self.settings
        writer = client.writer
        while True:
            final = False
            client.busy, client.since = False, self.clock()
            try:
                async with asyncio.timeout(settings.idle_timeout):
                    line = await reader.readuntil(b"\n")
            except TimeoutError:
                self.stats["idle_timeouts"] += 1
                await self._send(
                    writer,
                    error_line(
                        ErrorCode.IDLE_TIMEOUT,
                        f"no request for {settings.idle_timeout:g} s; closing",
                    ),
                )
                return
            except asyncio.LimitOverrunError:
                self.stats["lines_too_long"] += 1
                self.log.info("control_line_too_long", limit=settings.max_line_bytes)
                await self._send(
                    writer,
                    error_line(
                        ErrorCode.LINE_TOO_LONG,
                        f"request line longer than {settings.max_line_bytes} bytes; closing",
                    ),
                )
                await self._linger(reader)
                return
            except asyncio.IncompleteReadError as eof:
                line, final = eof.partial, True
            if client.evicted:
                return
            if line.strip():
                client.busy = True
                self.stats["requests"] += 1
                await self._send(writer, await self._handle(line))
            if final:
                return
            await asyncio.sleep(0)  # let the control loop's timers run between requests

    async def _linger(self, reader: asyncio.StreamReader) -> None:
        """Drop what the client is still sending (bounded) so that the close is not a reset."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + _LINGER_TOTAL
        dropped = 0
        while dropped < _LINGER_MAX_BYTES:
            remaining = deadline - loop.time()
            if remaining <= 0.0:
                return
            try:
                async with asyncio.timeout(min(_LINGER_QUIET, remaining)):
                    chunk = await reader.read(65536)
            except TimeoutError:
                return
            if not chunk:
                return
            dropped += len(chunk)

    async def _handle(self, line: bytes) -> bytes:
        try:
            reply = self.handler.handle_line(line, self.clock())
            if isinstance(reply, Pending):
                reply = await self._complete(reply)
        except Exception as err:  # the handler promises not to raise; do not trust it blindly
            self.log.error("control_handler_failed", error=repr(err))
            return error_line(ErrorCode.INTERNAL_ERROR, f"{type(err).__name__}: {err}"[:500])
        return reply if reply.endswith(b"\n") else reply + b"\n"

    async def _complete(self, pending: Pending) -> bytes:
        """Run the request's effect off the loop, then let the handler reply (on the loop)."""
        self.stats["effects"] += 1
        began = self.clock()
        outcome: Outcome = (
            EffectFailed(f"this server runs no effects ({type(pending.effect).__name__})")
            if self.effects is None
            else await self.effects.run(pending.effect)
        )
        self.log.debug(
            "control_effect_done",
            effect=type(pending.effect).__name__,
            outcome=type(outcome).__name__,
            seconds=round(self.clock() - began, 3),
        )
        reply = self.handler.complete(pending, outcome, self.clock())
        # an installed path is then saved: one more effect before the reply
        return reply if isinstance(reply, bytes) else await self._complete(reply)

    async def _send(self, writer: asyncio.StreamWriter, data: bytes) -> None:
        if writer.is_closing():
            raise ConnectionResetError("client went away")
        writer.write(data)
        async with asyncio.timeout(self.settings.write_timeout):
            await writer.drain()
