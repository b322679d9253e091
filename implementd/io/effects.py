"""Carrying out the control handler's effects off the event loop.

Theory of operation
-------------------
:class:`~implementd.protocol.control.ControlHandler` never blocks: a request that must load a
path or write the state file returns an effect (:class:`~implementd.protocol.control.LoadPath`,
:class:`~implementd.protocol.control.PersistState`). :class:`EffectRunner` runs it off the
loop and returns its outcome; the caller (the control server, on the loop) then hands the
outcome back to the handler, which installs a loaded path between two ticks.

Each kind of effect has its own *lane*: one worker thread with a FIFO queue.

* State writes run one at a time in the order they were submitted, so the file always ends
  with the last change installed (a later write never races an earlier one), and a slow fsync
  never delays a path load nor the other way round.
* Path loads have a lane of their own (the handler allows one load at a time anyway). With
  ``isolate=True`` (the daemon) the load runs in a child process (``python -m
  implementd.io.effects``, nice 10): the loader and the file name go in pickled on its stdin,
  the outcome comes back pickled on its stdout and the path's tables and KD tree are rebuilt
  on the lane's thread (about a fifth of the CPU of the whole load, mostly in numpy and scipy
  code that releases the GIL). Reading, parsing and smoothing run Python code for every line:
  on a thread of the daemon they would hold the GIL against the loop thread (each wake-up of
  the loop waiting up to ``sys.getswitchinterval()``, 5 ms), and a garbage-collector pass
  over a large parse would hold it for a second at a time. In the child they share neither
  the GIL nor the daemon's memory, and its low priority leaves the CPUs to the daemon first.
  The child gets no systemd variables (it must not notify on the daemon's behalf). Without
  ``isolate`` (tests with loaders that cannot be pickled) the load runs on
  the lane's thread.

The workers are daemon threads and :meth:`EffectRunner.close` kills a path-load child still
running: at exit a load under way (seconds for 10^6 points) must not hold the process after
the let-go frames; it waits (bounded) for the state lane only, so that a change already
installed is on disk before the daemon ends. The lateness a load causes is measured, not
assumed: docs/performance.md, "Path loads".

Outcomes are values, never exceptions: a failure becomes
:class:`~implementd.protocol.control.EffectFailed` with one line naming the file.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import os
import pickle
import queue
import subprocess
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from implementd.core.path import Path
from implementd.errors import ImplementdError
from implementd.io.state_file import StateStore
from implementd.protocol.control import (
    Effect,
    EffectFailed,
    LoadPath,
    Outcome,
    PathLoaded,
    PersistState,
    StateSaved,
)

__all__ = ["EffectRunner", "Lane"]

_MAX_MESSAGE: Final = 500
_CHILD_NICE: Final = 10
# A child must not talk to systemd on the daemon's behalf.
_SYSTEMD_VARIABLES: Final = frozenset({"NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"})


@dataclass(frozen=True, slots=True)
class _Job:
    run: Callable[[], object]
    future: concurrent.futures.Future[object]


class Lane:
    """One daemon worker thread running jobs in submission order (a tiny executor)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._jobs: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()  # None: stop
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._closed = False

    def submit(self, job: Callable[[], object]) -> concurrent.futures.Future[object]:
        future: concurrent.futures.Future[object] = concurrent.futures.Future()
        with self._lock:
            if self._closed:
                raise RuntimeError(f"lane {self.name} is closed")
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._work, name=f"implementd-{self.name}", daemon=True
                )
                self._thread.start()
            self._jobs.put(_Job(job, future))
        return future

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            future = job.future
            if not future.set_running_or_notify_cancel():
                continue
            try:
                result = job.run()
            except BaseException as err:  # handed to the waiter, never lost in the thread
                future.set_exception(err)
            else:
                future.set_result(result)

    def close(self) -> threading.Thread | None:
        """No new jobs; the worker ends after the queued ones. Returns it (to join), if any."""
        with self._lock:
            self._closed = True
            thread = self._thread
            self._jobs.put(None)
        return thread


class EffectRunner:
    """Runs effects on their lanes: ``load_path`` reads a file into a path, or a path and its
    content hash (the daemon binds spacing, smoothing and the size bound), ``state_store``
    writes the state file (None: a :class:`PersistState` fails, saying there is no state
    file)."""

    def __init__(
        self,
        *,
        load_path: Callable[[str], Path | tuple[Path, str]],
        state_store: StateStore | None,
        isolate: bool = False,
    ) -> None:
        self._load_path = load_path
        self._store = state_store
        self._isolate = isolate
        self._child: subprocess.Popen[bytes] | None = None
        self._lanes = {LoadPath: Lane("path-load"), PersistState: Lane("state-write")}
        self.stats: dict[str, int] = {"effects": 0, "failed": 0}

    def execute(self, effect: Effect) -> Outcome:
        """Carry out one effect here and now (blocking; on a worker thread). Never raises."""
        self.stats["effects"] += 1
        outcome = self._execute(effect)
        if isinstance(outcome, EffectFailed):
            self.stats["failed"] += 1
        return outcome

    def _execute(self, effect: Effect) -> Outcome:
        if isinstance(effect, LoadPath):
            if self._isolate:
                return self._load_in_child(effect.file)
            return load_outcome(self._load_path, effect.file)
        store = self._store
        if store is None:
            return EffectFailed("no state file configured")
        try:
            store.save(effect.state)
        except OSError as err:
            return EffectFailed(_one_line(f"{store.path}: save failed: {err.strerror or err}"))
        except Exception as err:  # pragma: no cover - save raises OSError only
            return EffectFailed(_one_line(f"{store.path}: save failed: {err!r}"))
        return StateSaved()

    async def run(self, effect: Effect) -> Outcome:
        """Carry out ``effect`` on its lane; the loop keeps running meanwhile."""
        lane = self._lanes[type(effect)]
        future = lane.submit(lambda: self.execute(effect))
        # Shielded: a waiter cancelled at shutdown must not cancel a queued state write (the
        # change is installed already; close() lets the write finish).
        result = await asyncio.shield(asyncio.wrap_future(future))
        assert isinstance(result, PathLoaded | StateSaved | EffectFailed)
        return result

    def _load_in_child(self, file: str) -> Outcome:
        """Load in a child process (``python -m implementd.io.effects``): the parse and the
        smoothing share neither the GIL nor the memory of the daemon; the result comes back
        pickled on the child's stdout and is rebuilt here, on the lane's thread."""
        env = {k: v for k, v in os.environ.items() if k not in _SYSTEMD_VARIABLES}
        try:
            child = subprocess.Popen(
                [sys.executable, "-m", "implementd.io.effects"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                env=env,
                close_fds=True,
            )
        except OSError as err:
            return EffectFailed(f"{file}: cannot start the path-load process: {err}")
        self._child = child
        try:
            out, errors = child.communicate(pickle.dumps((self._load_path, file)))
        finally:
            self._child = None
        if child.returncode != 0 or not out:
            last = errors.decode("utf-8", "replace").strip().splitlines()[-1:] or ["no message"]
            return EffectFailed(
                _one_line(
                    f"{file}: the path-load process failed (exit {child.returncode}): {last[0]}"
                )
            )
        try:
            outcome = pickle.loads(out)  # our own child's bytes
        except Exception as error:  # pragma: no cover - a truncated or foreign stream
            return EffectFailed(
                _one_line(f"{file}: bad result from the path-load process: {error}")
            )
        if not isinstance(outcome, PathLoaded | EffectFailed):  # pragma: no cover
            return EffectFailed(f"{file}: unexpected result {type(outcome).__name__}")
        return outcome

    async def close(self, timeout: float = 5.0) -> None:
        """Stop taking effects; wait up to ``timeout`` s for the state writes already queued
        (a path load under way is abandoned: its child process is killed)."""
        child = self._child
        if child is not None:
            with contextlib.suppress(OSError):
                child.kill()
        for kind, lane in self._lanes.items():
            thread = lane.close()
            if kind is PersistState and thread is not None:
                deadline = asyncio.get_running_loop().time() + timeout
                while thread.is_alive() and asyncio.get_running_loop().time() < deadline:
                    await asyncio.sleep(0.01)


def _one_line(text: str) -> str:
    return " ".join(text.split())[:_MAX_MESSAGE]


def load_outcome(
    load: Callable[[str], Path | tuple[Path, str]], file: str
) -> PathLoaded | EffectFailed:
    """Run a path loader (a path, or a path and the SHA-256 of the bytes it was parsed from:
    :func:`implementd.io.files.load_path_and_digest`); every failure becomes one line (a loader
    bug included)."""
    try:
        loaded = load(file)
        if isinstance(loaded, tuple):
            return PathLoaded(*loaded)
        return PathLoaded(loaded)
    except (ImplementdError, OSError, ValueError) as err:
        return EffectFailed(_one_line(str(err)))
    except MemoryError:
        return EffectFailed(f"{file}: out of memory while loading the path")
    except Exception as err:  # a bug in a loader must not kill the worker
        return EffectFailed(_one_line(f"{file}: {type(err).__name__}: {err}"))


def _child_main() -> int:
    """The path-load process: (loader, file) pickled on stdin, the outcome pickled on stdout."""
    # The daemon's loop and its inputs come first. Under systemd the unit resets real-time
    # scheduling on fork (CPUSchedulingResetOnFork=) and its system call filter refuses both
    # calls (EPERM): the child then runs at normal priority, below the SCHED_FIFO daemon.
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(_CHILD_NICE)
    load, file = pickle.loads(sys.stdin.buffer.read())
    outcome = load_outcome(load, file)
    sys.stdout.buffer.write(pickle.dumps(outcome, protocol=pickle.HIGHEST_PROTOCOL))
    sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(_child_main())
