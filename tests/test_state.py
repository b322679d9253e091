"""State file (formats.state, io.state_file): JSON round trip, strict validation, atomic save,
corrupt files ignored."""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path
from typing import cast

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from structlog.typing import FilteringBoundLogger

from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import BacksteppingGains, ClassicalGains, Gains, LawName
from implementd.errors import ConfigError
from implementd.formats.state import PathRecord, PersistedState, state_from_json, state_to_json
from implementd.io.state_file import StateStore

STATE = PersistedState(
    law=LawName.DESIRED_DEVIATION,
    gains=Gains(
        classical=ClassicalGains(kp=0.2, kd=0.9),
        backstepping=BacksteppingGains(k_y=0.3, k_theta=0.8),
    ),
    implement=ImplementGeometry(-2.5, -0.5, "rear-weeder", "the paper's weeder"),
)


class Recorder:
    """Stands in for the structlog logger: records warning calls."""

    def __init__(self) -> None:
        self.warnings: list[dict[str, object]] = []

    def warning(self, event: str, **kw: object) -> None:
        self.warnings.append({"event": event, **kw})


def store_at(path: Path) -> tuple[StateStore, Recorder]:
    log = Recorder()
    # The recorder is not a full structlog logger: StateStore calls only warning() on it.
    return StateStore(path, logger=cast(FilteringBoundLogger, log)), log


def test_round_trip(tmp_path: Path) -> None:
    store, log = store_at(tmp_path / "state.json")
    store.save(STATE)
    assert store.load() == STATE
    assert store.problem is None
    assert log.warnings == []
    assert not store.temp_path.exists()
    document = json.loads((tmp_path / "state.json").read_text())
    assert document["format"] == "implementd-state"
    assert document["version"] == 2
    assert document["path"] is None
    assert document["gains"] == {"k_y": 0.3, "k_theta": 0.8, "kp": 0.2, "kd": 0.9}
    assert document["implement"]["ts"] == -2.5


def test_missing_file_is_no_state_and_no_warning(tmp_path: Path) -> None:
    store, log = store_at(tmp_path / "state.json")
    assert store.load() is None
    assert store.problem is None
    assert log.warnings == []


def test_save_overwrites_and_replaces_a_stale_temp_file(tmp_path: Path) -> None:
    store, _ = store_at(tmp_path / "state.json")
    store.save(STATE)
    store.temp_path.write_bytes(b'{"format": "implementd-st')  # a crash mid-write, earlier
    other = PersistedState(LawName.CLASSICAL, STATE.gains, ImplementGeometry(1.8, 0.0, "hoe"))
    store.save(other)
    assert store.load() == other
    assert not store.temp_path.exists()


def test_a_half_written_temp_file_is_never_read(tmp_path: Path) -> None:
    store, log = store_at(tmp_path / "state.json")
    store.save(STATE)
    # A crash between "write temp" and "rename": garbage under the temp name only.
    store.temp_path.write_bytes(state_to_json(STATE).encode()[:40])
    assert store.load() == STATE
    assert log.warnings == []
    # Only a temp file, no target (crash during the very first save): no state, no crash.
    (tmp_path / "state.json").unlink()
    assert store.load() is None


def full_text() -> str:
    return state_to_json(STATE)


WITH_PATH = replace(STATE, path=PathRecord("/srv/paths/row-3.csv", "a" + "0" * 63))


def path_text() -> str:
    return state_to_json(WITH_PATH)


def test_the_loaded_path_round_trips_with_its_hash(tmp_path: Path) -> None:
    store, log = store_at(tmp_path / "state.json")
    store.save(WITH_PATH)
    assert store.load() == WITH_PATH
    document = json.loads((tmp_path / "state.json").read_text())
    assert document["path"] == {"file": "/srv/paths/row-3.csv", "sha256": "a" + "0" * 63}
    assert log.warnings == []


def test_a_version_1_file_is_still_read_without_a_path(tmp_path: Path) -> None:
    document = json.loads(full_text())
    document["version"] = 1
    del document["path"]
    assert state_from_json(json.dumps(document)) == STATE


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"", "not valid JSON"),
        (full_text().encode()[:-30], "not valid JSON"),  # truncated
        (b"\x00" * 64, "not valid JSON"),
        (b"\xff\xfe\x00garbage", "not UTF-8"),
        (b"[1, 2]", "must be a JSON object"),
        (full_text().replace('"version": 2', '"version": 3').encode(), "unknown version 3"),
        (full_text().replace('"version": 2', '"version": "2"').encode(), "version"),
        (path_text().replace('"version": 2', '"version": 1').encode(), "path: unknown key"),
        (path_text().replace("/srv/paths", "srv/paths").encode(), "path.file"),
        (path_text().replace('"sha256": "a', '"sha256": "A').encode(), "path.sha256"),
        (path_text().replace('"sha256":', '"size": 1, "sha256":').encode(), "path.size"),
        (full_text().replace('"path": null', '"path": 3').encode(), "path: must be an object"),
        (full_text().replace("implementd-state", "other").encode(), "format"),
        (full_text().replace('"desired-deviation"', '"pid"').encode(), "law"),
        (full_text().replace('"k_y": 0.3', '"k_y": 0.0').encode(), "gains.k_y"),
        (full_text().replace('"k_y": 0.3', '"k_y": NaN').encode(), "gains.k_y"),
        (full_text().replace('"kp": 0.2', '"kp": 1e400').encode(), "gains.kp"),
        (full_text().replace('"ts": -2.5', '"ts": -25.0').encode(), "implement.ts"),
        (full_text().replace('"ts": -2.5', '"ts": "x"').encode(), "implement.ts"),
        (full_text().replace('"ty": -0.5', '"ty": -0.5, "tz": 1').encode(), "implement.tz"),
        (full_text().replace('"law":', '"extra": 1, "law":').encode(), "extra"),
        (full_text().replace('"gains": {', '"gains": 5, "x": {').encode(), "gains"),
        (b" " * (64 * 1024 + 1), "larger than"),
    ],
)
def test_corrupt_files_are_reported_and_ignored(
    tmp_path: Path, content: bytes, reason: str
) -> None:
    file = tmp_path / "state.json"
    file.write_bytes(content)
    store, log = store_at(file)
    assert store.load() is None
    assert store.problem is not None
    assert reason in store.problem, store.problem
    assert store.problem.startswith(str(file))
    assert len(log.warnings) == 1
    assert log.warnings[0]["event"] == "state_ignored"
    assert log.warnings[0]["file"] == str(file)
    assert reason in str(log.warnings[0]["reason"])


def test_every_truncation_of_a_good_file_is_ignored(tmp_path: Path) -> None:
    file = tmp_path / "state.json"
    data = full_text().encode()
    store, _ = store_at(file)
    for cut in range(len(data.rstrip())):
        file.write_bytes(data[:cut])
        assert store.load() is None, cut
    file.write_bytes(data)
    assert store.load() == STATE


def test_unreadable_file_is_reported(tmp_path: Path) -> None:
    file = tmp_path / "state.json"
    file.mkdir()  # a directory opens, and is refused before it is read
    store, log = store_at(file)
    assert store.load() is None
    assert store.problem is not None
    assert "not a regular file" in store.problem
    assert len(log.warnings) == 1


def test_save_into_a_missing_directory_raises_oserror_and_leaves_nothing(tmp_path: Path) -> None:
    store, _ = store_at(tmp_path / "none" / "state.json")
    with pytest.raises(FileNotFoundError):
        store.save(STATE)
    assert not (tmp_path / "none").exists()


def test_a_failed_save_leaves_the_previous_file_whole(tmp_path: Path) -> None:
    file = tmp_path / "state.json"
    store, _ = store_at(file)
    store.save(STATE)
    store.temp_path.mkdir()  # the temp file cannot be written
    other = PersistedState(LawName.CLASSICAL, STATE.gains, ImplementGeometry(1.8, 0.0, "hoe"))
    with pytest.raises(IsADirectoryError):
        store.save(other)
    assert store.load() == STATE


def test_a_failed_rename_removes_the_temp_file(tmp_path: Path) -> None:
    file = tmp_path / "state.json"
    file.mkdir()  # a non-empty directory in the way of the rename
    (file / "keep").write_text("x")
    store, _ = store_at(file)
    with pytest.raises(IsADirectoryError):
        store.save(STATE)
    assert not store.temp_path.exists()
    assert (file / "keep").read_text() == "x"


def test_saved_file_is_complete_json_with_a_newline(tmp_path: Path) -> None:
    store, _ = store_at(tmp_path / "state.json")
    store.save(STATE)
    raw = (tmp_path / "state.json").read_bytes()
    assert raw.endswith(b"}\n")
    assert state_from_json(raw.decode()) == STATE
    assert oct(os.stat(tmp_path / "state.json").st_mode & 0o777) == oct(0o644 & ~_umask())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_state_from_json_raises_config_error() -> None:
    with pytest.raises(ConfigError, match="gains"):
        state_from_json(full_text().replace('"gains"', '"gain"'))


positive = st.floats(min_value=1e-6, max_value=10.0, allow_nan=False)
offset = st.floats(min_value=-20.0, max_value=20.0, allow_nan=False)


@settings(max_examples=200)
@given(
    st.sampled_from(list(LawName)),
    positive,
    positive,
    positive,
    positive,
    offset,
    offset,
    st.text(max_size=30),
    st.text(max_size=30),
)
def test_round_trip_property(
    law: LawName,
    k_y: float,
    k_theta: float,
    kp: float,
    kd: float,
    ts: float,
    ty: float,
    name: str,
    description: str,
) -> None:
    state = PersistedState(
        law,
        Gains(ClassicalGains(kp, kd), BacksteppingGains(k_y, k_theta)),
        ImplementGeometry(ts, ty, name, description),
    )
    assert state_from_json(state_to_json(state)) == state


@settings(max_examples=200)
@given(st.binary(max_size=400))
def test_arbitrary_bytes_never_crash_load(
    tmp_path_factory: pytest.TempPathFactory, data: bytes
) -> None:
    file = tmp_path_factory.mktemp("s") / "state.json"
    file.write_bytes(data)
    store, _ = store_at(file)
    result = store.load()
    assert result is None or isinstance(result, PersistedState)
    assert (result is None) == (store.problem is not None)


def test_a_fifo_as_state_file_is_ignored_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "state.json"
    os.mkfifo(fifo)
    store, log = store_at(fifo)
    assert store.load() is None  # returns at once: opened non-blocking, then refused
    assert store.problem == f"{fifo}: not a regular file"
    assert len(log.warnings) == 1
