"""Reading input files safely: a regular file, bounded in size, opened so that it cannot block.

An operator (or a configuration) names the file, so it is untrusted in kind as well as in
content. :func:`read_bounded` checks it with ``os.stat`` before opening and refuses, with one
line naming the file and the problem, a directory, a FIFO, a device, a socket or a file larger
than the bound; it then opens with ``O_NONBLOCK`` (a FIFO swapped in between the check and the
open cannot block the reader), checks the open descriptor again with ``fstat`` and reads at
most ``max_bytes + 1`` bytes (a file that grew past the bound is refused, never read whole).

The reads block on the disk: the daemon calls these from an executor thread, never on its event
loop (``implementd.io.effects``). :func:`load_path` is the convenient entry point for the CLI, the
simulator and the daemon: read, then parse with :mod:`implementd.formats.paths`.

Output locations (telemetry, figures, a recording) are checked the same way before a long run
starts, by doing what the writer will do: :func:`prepare_output_dir` creates the directory and
writes a temporary file in it; :func:`prepare_output_file` also refuses a directory in the
file's place and, without ``force``, a file that exists. Both raise
:class:`~implementd.errors.OutputError` naming the location and the problem.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import stat
import tempfile
from typing import TYPE_CHECKING, Final, TypedDict, Unpack

from implementd.core.geodesy import Datum
from implementd.core.path import Path
from implementd.errors import OutputError, PathError
from implementd.formats.paths import PathBounds, parse_path, path_format

if TYPE_CHECKING:
    from implementd.formats.config import PathConfig

__all__ = [
    "DEFAULT_MAX_PATH_BYTES",
    "PathLoadOptions",
    "load_configured_path",
    "load_configured_path_and_digest",
    "load_path",
    "load_path_and_digest",
    "prepare_output_dir",
    "prepare_output_file",
    "read_bounded",
]

DEFAULT_MAX_PATH_BYTES: Final = 64 * 1024 * 1024
"""Default bound on a path file's size (``path.max_file_bytes``): about 1.5 10^6 points."""

_CHUNK: Final = 1 << 20


def _kind(mode: int) -> str | None:
    """What a non-regular file is, for the error message; None for a regular file."""
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"  # pragma: no cover - doors, whiteouts: not on Linux


def _check(file: str, info: os.stat_result, max_bytes: int, what: str) -> None:
    kind = _kind(info.st_mode)
    if kind is not None:
        raise PathError(f"{file}: is {kind}, not a regular {what}")
    if info.st_size > max_bytes:
        raise PathError(
            f"{file}: {info.st_size} bytes, larger than the {what} bound of {max_bytes} bytes"
        )


def read_bounded(file: str | os.PathLike[str], *, max_bytes: int, what: str = "file") -> bytes:
    """The content of a regular file of at most ``max_bytes`` bytes (see the module docstring).

    Raises :class:`~implementd.errors.PathError` (also a ValueError) naming the file.
    """
    name = os.fspath(file)
    if max_bytes < 0:
        raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
    try:
        _check(name, os.stat(name), max_bytes, what)
        fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as err:
        raise PathError(f"{name}: cannot read {what}: {err.strerror or err}") from err
    try:
        _check(name, os.fstat(fd), max_bytes, what)  # the file opened is the file checked
        chunks: list[bytes] = []
        left = max_bytes + 1
        while left > 0:
            chunk = os.read(fd, min(_CHUNK, left))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
    except OSError as err:
        raise PathError(f"{name}: cannot read {what}: {err.strerror or err}") from err
    finally:
        os.close(fd)
    if left <= 0:
        raise PathError(f"{name}: grew past the {what} bound of {max_bytes} bytes while read")
    return b"".join(chunks)


class PathLoadOptions(TypedDict, total=False):
    """How :func:`load_path` builds the path: ``spacing`` (m, default 0.1),
    ``smoothing_length`` (m, default 4.0), ``datum`` (the frame wanted, docs/paths.md "Datum"),
    ``max_bytes`` (the size bound, default :data:`DEFAULT_MAX_PATH_BYTES`) and ``bounds``
    (points, length; default :class:`~implementd.formats.paths.PathBounds`)."""

    spacing: float
    smoothing_length: float
    datum: Datum | None
    max_bytes: int
    bounds: PathBounds | None


def load_path(file: str | os.PathLike[str], **options: Unpack[PathLoadOptions]) -> Path:
    """Read and parse a path file (CSV, GeoJSON or AB-line TOML, docs/paths.md).

    Blocks on the disk and on the smoothing (seconds for 10^6 points): not for an event loop.
    Every error is a :class:`~implementd.errors.PathError` whose message starts with the file.
    The ``bounds`` are checked while the file is parsed, before the smoothing that costs time
    and memory.
    """
    return load_path_and_digest(file, **options)[0]


def load_path_and_digest(
    file: str | os.PathLike[str], **options: Unpack[PathLoadOptions]
) -> tuple[Path, str]:
    """:func:`load_path`, and the SHA-256 (hex) of the very bytes the path was parsed from
    (what the state file records, so that a restart reloads the same path or none)."""
    name = os.fspath(file)
    max_bytes = options.get("max_bytes", DEFAULT_MAX_PATH_BYTES)
    try:
        # The kind first: a directory is "a directory", not "an unknown file type".
        _check(name, os.stat(name), max_bytes, "path file")
    except OSError as err:
        raise PathError(f"{name}: cannot read path file: {err.strerror or err}") from err
    try:
        fmt = path_format(name)
    except PathError as err:
        raise PathError(f"{name}: {err}") from err
    data = read_bounded(name, max_bytes=max_bytes, what="path file")
    stem = pathlib.PurePath(name).stem
    try:
        path = parse_path(
            data,
            fmt,
            name=stem,
            spacing=options.get("spacing", 0.1),
            smoothing_length=options.get("smoothing_length", 4.0),
            datum=options.get("datum"),
            bounds=options.get("bounds"),
        )
    except PathError as err:
        raise PathError(f"{name}: {err}") from err
    return path, hashlib.sha256(data).hexdigest()


def _configured(settings: PathConfig) -> PathLoadOptions:
    return PathLoadOptions(
        spacing=settings.spacing,
        smoothing_length=settings.smoothing_length,
        max_bytes=settings.max_file_bytes,
        bounds=PathBounds(max_points=settings.max_points, max_length=settings.max_length),
    )


def load_configured_path(file: str | os.PathLike[str], settings: PathConfig) -> Path:
    """:func:`load_path` with the ``[path]`` settings (spacing, smoothing, every bound)."""
    return load_path(file, **_configured(settings))


def load_configured_path_and_digest(
    file: str | os.PathLike[str], settings: PathConfig
) -> tuple[Path, str]:
    """:func:`load_configured_path` and the content hash (:func:`load_path_and_digest`)."""
    return load_path_and_digest(file, **_configured(settings))


def _not_a_directory(directory: pathlib.Path) -> pathlib.Path | None:
    """The nearest existing ancestor-or-self of ``directory`` that is not a directory."""
    for candidate in (directory, *directory.parents):
        if candidate.exists():
            return None if candidate.is_dir() else candidate
    return None


def prepare_output_dir(
    directory: str | os.PathLike[str], *, what: str = "output directory"
) -> pathlib.Path:
    """Create ``directory`` (and its parents) and check that a file can be written in it.

    Raises :class:`~implementd.errors.OutputError` naming the directory and the problem.
    """
    target = pathlib.Path(directory)
    blocker = _not_a_directory(target)
    if blocker is not None:
        where = "it" if blocker == target else str(blocker)
        raise OutputError(f"{target}: cannot be the {what}: {where} is a file, not a directory")
    try:
        target.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=target, prefix=".implementd-probe-"):
            pass
    except OSError as err:
        raise OutputError(f"{target}: cannot write the {what}: {err.strerror or err}") from err
    return target


def prepare_output_file(
    file: str | os.PathLike[str], *, force: bool = False, what: str = "output file"
) -> pathlib.Path:
    """Check that ``file`` can be written (see the module docstring); its directory is created.

    Raises :class:`~implementd.errors.OutputError`: ``file`` is a directory, exists (without
    ``force``), or its directory cannot be written.
    """
    target = pathlib.Path(file)
    if target.is_dir():
        raise OutputError(
            f"{target}: is a directory, not a file (give a file name, e.g. {target / 'out.csv'})"
        )
    if not force and (target.exists() or target.is_symlink()):
        raise OutputError(f"{target}: exists (use --force to overwrite)")
    prepare_output_dir(target.parent, what=f"directory of the {what}")
    return target
