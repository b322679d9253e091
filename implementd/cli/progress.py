"""Progress lines for command-line work that may take more than a few seconds.

``with progress("loading field.csv"):`` runs the block and, only if it is still running after
``IMPLEMENTD_PROGRESS_AFTER`` seconds (default 3), prints ``  loading field.csv: 3 s ...`` to
stderr, then every 10 s until it ends, and one closing line saying how long it took. Quick work
prints nothing, so scripted use and the tests see clean output. The lines come from a helper
thread that only sleeps and prints; the work itself runs in the caller's thread (numpy and the
simulator release the GIL often enough for a line to get through).

Not a subcommand: :data:`implementd.cli.SUBCOMMANDS` lists those.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from collections.abc import Iterator
from typing import TextIO

__all__ = ["DEFAULT_AFTER", "EVERY", "progress"]

DEFAULT_AFTER = 3.0
EVERY = 10.0


def _after() -> float:
    try:
        return max(0.0, float(os.environ.get("IMPLEMENTD_PROGRESS_AFTER", DEFAULT_AFTER)))
    except ValueError:
        return DEFAULT_AFTER


@contextlib.contextmanager
def progress(what: str, *, stream: TextIO | None = None) -> Iterator[None]:
    """Report ``what`` on stderr while the block runs longer than a few seconds."""
    out = sys.stderr if stream is None else stream
    done = threading.Event()
    start = time.monotonic()
    shown = threading.Event()

    def report() -> None:
        wait = _after()
        while not done.wait(wait):
            with contextlib.suppress(OSError, ValueError):
                print(f"  {what}: {time.monotonic() - start:.0f} s ...", file=out, flush=True)
            shown.set()
            wait = EVERY

    thread = threading.Thread(target=report, name="progress", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
        if shown.is_set():
            with contextlib.suppress(OSError, ValueError):
                print(f"  {what}: done in {time.monotonic() - start:.1f} s", file=out, flush=True)
