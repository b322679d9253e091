"""Tests for implementd.formats.paths (path file formats, parsed from text) and the reading of
path files in implementd.io.files (kind and size checks before anything is read)."""

from __future__ import annotations

import math
import os
import socket
import time
from pathlib import Path as FsPath

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from implementd.core.geodesy import Datum, enu_to_geodetic, geodetic_to_enu
from implementd.errors import PathError
from implementd.formats.paths import PathBounds, PathFormat, parse_path, path_format
from implementd.io.files import load_path, read_bounded

DATA = FsPath(__file__).parent / "data" / "paths"


# ---- formats --------------------------------------------------------------------------------


def test_load_sample_csvs_agree() -> None:
    geo = load_path(DATA / "paper_track.csv")
    enu = load_path(DATA / "paper_track_enu.csv")
    assert geo.datum == enu.datum == Datum(46.34, 3.43, 250.0)
    assert geo.name == "paper_track"
    assert geo.length == pytest.approx(enu.length, abs=1e-3)
    assert np.abs(geo.x - enu.x).max() < 1e-3
    assert np.abs(geo.y - enu.y).max() < 1e-3
    # The track: C1 left (R = 10 m), C2 right (R = 15 m), straights in between.
    assert geo.curvature.max() == pytest.approx(0.1, abs=0.01)
    assert geo.curvature.min() == pytest.approx(-1 / 15, abs=0.01)
    assert geo.curvature_at(10.0) == pytest.approx(0.0, abs=1e-3)


def test_local_csv_without_datum() -> None:
    path = load_path(DATA / "local_nodatum.csv")
    assert path.datum is None
    assert path.length > 19.0
    frame = Datum(46.0, 3.0)
    attached = load_path(DATA / "local_nodatum.csv", datum=frame)
    assert attached.datum == frame
    assert np.array_equal(attached.x, path.x)


def test_enu_csv_is_reexpressed_in_a_callers_datum() -> None:
    other = Datum(46.3405, 3.4295, 240.0)
    moved = load_path(DATA / "paper_track_enu.csv", datum=other)
    geo = load_path(DATA / "paper_track.csv", datum=other)
    assert moved.datum == other
    assert np.abs(moved.x - geo.x).max() < 1e-3
    e0, n0, _ = geodetic_to_enu(46.34, 3.43, 250.0, other)
    assert moved.x[0] == pytest.approx(e0, abs=1e-3)
    assert moved.y[0] == pytest.approx(n0, abs=1e-3)


def test_load_geojson_feature_and_multilinestring() -> None:
    corner = load_path(DATA / "field_pass.geojson")
    assert corner.name == "field pass with a corner"
    assert corner.datum is not None
    assert corner.datum.latitude_deg == pytest.approx(46.34)
    assert corner.point_at(0.0) == pytest.approx((0.0, 0.0), abs=1e-3)
    assert corner.point_at(corner.length) == pytest.approx((30.0, 30.0), abs=5e-3)
    parts = load_path(DATA / "headland.geojson", datum=Datum(46.34, 3.43, 250.0))
    assert parts.name == "headland"
    assert parts.point_at(0.0) == pytest.approx((0.0, 10.0), abs=1e-3)
    assert parts.point_at(parts.length) == pytest.approx((25.0, 40.0), abs=1e-3)


def test_geojson_bare_geometry_and_gap_between_parts(tmp_path: FsPath) -> None:
    d = Datum(10.0, 20.0)

    def pos(x: float, y: float) -> list[float]:
        lat, lon, _ = enu_to_geodetic(x, y, 0.0, d)
        return [lon, lat]

    f = tmp_path / "bare.json"
    f.write_text(
        '{"type": "MultiLineString", "coordinates": ['
        f"[{pos(0, 0)}, {pos(10, 0)}], [{pos(12, 0)}, {pos(30, 0)}]]}}"
    )
    path = load_path(f, datum=d, smoothing_length=0.0)
    assert path.length == pytest.approx(30.0, abs=1e-6)  # the 2 m gap is bridged straight
    assert np.abs(path.y).max() < 1e-6


def test_load_ab_lines() -> None:
    geo = load_path(DATA / "ab_line.toml")
    enu = load_path(DATA / "ab_line_enu.toml")
    assert geo.name == "pass 1"
    assert geo.extend
    assert enu.extend
    assert geo.length == pytest.approx(100.0, abs=1e-3)
    assert enu.length == pytest.approx(100.0)
    assert geo.heading_at(0.0) == pytest.approx(math.atan2(60, 80), abs=1e-6)
    assert geo.point_at(-10.0) == pytest.approx((-8.0, -6.0), abs=1e-3)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("nohead.csv", "45.0,3.0\n45.1,3.0\n", r"line 1.*header row is missing"),
        ("badnum.csv", "lat,lon\n45.0,3.0\n45.1,abc\n", r"line 3: field 'lon' is not a number"),
        ("short.csv", "lat,lon\n45.0\n45.1,3.0\n", r"line 2: missing field 'lon'"),
        ("nan.csv", "x,y\n0,0\n1,nan\n2,0\n", r"line 3: field 'y' is not finite"),
        ("range.csv", "lat,lon\n95.0,3.0\n45.1,3.0\n", r"line 2: lat 95.0 is out of range"),
        ("datum.csv", "# datum: 45.0\nx,y\n0,0\n10,0\n", r"line 1: datum needs lat, lon"),
        ("datum2.csv", "# datum: 99, 3\nx,y\n0,0\n10,0\n", r"line 1:.*latitude"),
        ("empty.csv", "# nothing\n", r"no header row"),
        ("one.csv", "x,y\n0,0\n", r"at least 2 points"),
        ("cusp.csv", "x,y\n0,0\n10,0\n20,0\n10,0.1\n", r"cusp"),
        ("both.csv", "x,y,lat,lon\n0,0,1,1\n", r"both lat/lon and x/y"),
        ("syntax.geojson", '{"type": "LineString",\n "coordinates": [[3, 45], }', r"line 2"),
        ("point.geojson", '{"type": "Point", "coordinates": [3, 45]}', r"unsupported geometry"),
        (
            "swap.geojson",
            '{"type": "LineString", "coordinates": [[45.0, 3.0], [45.1, 93.0]]}',
            r"coordinates\[1\].*\[lon, lat\]",
        ),
        (
            "pos.geojson",
            '{"type": "LineString", "coordinates": [[3.0, 45.0], [3.1]]}',
            r"coordinates\[1\] must be a position",
        ),
        (
            "two.geojson",
            '{"type": "FeatureCollection", "features": ['
            '{"type": "Feature", "geometry": {"type": "LineString", "coordinates": []}},'
            '{"type": "Feature", "geometry": {"type": "LineString", "coordinates": []}}]}',
            r"holds 2 LineString",
        ),
        ("nodatum.toml", "[ab_line]\na_enu = [0, 0]\nb_enu = [10, 0]\n", r"need a datum"),
        ("typo.toml", "[ab_line]\na = [45, 3]\nbb = [45.1, 3]\n", r"unknown key"),
        ("mixed.toml", "[ab_line]\na = [45, 3]\nb_enu = [45.1, 3]\n", r"either a and b"),
        ("toml.toml", "[ab_line\na = 1\n", r"invalid TOML.*line 1"),
        ("same.toml", "[ab_line]\na = [45, 3]\nb = [45, 3]\n", r"2 distinct"),
        ("text.toml", '[ab_line]\na = ["45", 3]\nb = [45, 3]\n', r"a must hold numbers"),
        ("path.kml", "<kml/>", r"unknown path file type"),
    ],
)
def test_bad_files_name_the_file_and_the_place(
    tmp_path: FsPath, name: str, content: str, message: str
) -> None:
    f = tmp_path / name
    f.write_text(content)
    with pytest.raises(PathError, match=message) as info:
        load_path(f)
    assert name in str(info.value)


def test_missing_file() -> None:
    with pytest.raises(PathError, match="cannot read"):
        load_path(DATA / "does_not_exist.csv")


# ---- parsing from text (no file) --------------------------------------------------------------


def test_parse_from_text_and_bytes_agrees_with_the_file_loader() -> None:
    file = DATA / "paper_track.csv"
    text = file.read_text(encoding="utf-8")
    from_text = parse_path(text, PathFormat.CSV, name="t")
    from_bytes = parse_path(b"\xef\xbb\xbf" + text.encode(), PathFormat.CSV, name="t")
    loaded = load_path(file)
    assert from_text.name == "t"
    assert loaded.name == "paper_track"
    for path in (from_bytes, loaded):
        assert np.array_equal(path.x, from_text.x)
        assert path.datum == from_text.datum


@pytest.mark.parametrize(
    ("name", "fmt"),
    [
        ("a.csv", PathFormat.CSV),
        ("/x/y/B.CSV", PathFormat.CSV),
        ("f.geojson", PathFormat.GEOJSON),
        ("f.json", PathFormat.GEOJSON),
        ("ab.toml", PathFormat.AB_LINE),
    ],
)
def test_the_suffix_selects_the_format(name: str, fmt: PathFormat) -> None:
    assert path_format(name) is fmt


@pytest.mark.parametrize(
    ("name", "message"),
    [("f.kml", r"unknown path file type '\.kml'"), ("noext", "no file type suffix"), ("", "no")],
)
def test_other_suffixes_are_refused(name: str, message: str) -> None:
    with pytest.raises(PathError, match=message):
        path_format(name)


def test_utf16_and_semicolons_get_a_hint() -> None:
    with pytest.raises(PathError, match="UTF-16"):
        parse_path("x,y\n0,0\n10,0\n".encode("utf-16"), PathFormat.CSV, name="u")
    with pytest.raises(PathError, match="separated by ';'"):
        parse_path("x;y\n0;0\n10;0\n", PathFormat.CSV, name="s")


# ---- reading files: kind and size before anything is read ---------------------------------------


def test_a_directory_is_named_as_such(tmp_path: FsPath) -> None:
    folder = tmp_path / "field.csv"
    folder.mkdir()
    for target in (folder, tmp_path):
        with pytest.raises(PathError, match="is a directory, not a regular path file"):
            load_path(target)


def test_a_fifo_is_refused_at_once_even_with_no_writer(tmp_path: FsPath) -> None:
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    began = time.monotonic()
    with pytest.raises(PathError, match=r"pipe\.csv: is a FIFO"):
        load_path(fifo)
    with pytest.raises(PathError, match="is a FIFO"):
        read_bounded(fifo, max_bytes=100)
    assert time.monotonic() - began < 1.0  # never waited for a writer


def test_a_symlink_to_a_fifo_is_refused_and_one_to_a_file_followed(tmp_path: FsPath) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    (tmp_path / "via.csv").symlink_to(fifo)
    with pytest.raises(PathError, match="is a FIFO"):
        load_path(tmp_path / "via.csv")
    (tmp_path / "track.csv").symlink_to(DATA / "paper_track.csv")
    assert load_path(tmp_path / "track.csv").name == "track"


def test_devices_and_sockets_are_refused(tmp_path: FsPath) -> None:
    with pytest.raises(PathError, match="/dev/zero: is a character device"):
        read_bounded("/dev/zero", max_bytes=1 << 20)
    sock_file = tmp_path / "s.csv"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.bind(str(sock_file))
        with pytest.raises(PathError, match="is a socket"):
            load_path(sock_file)


def test_a_file_over_the_bound_is_refused_before_it_is_read(tmp_path: FsPath) -> None:
    big = tmp_path / "big.csv"
    big.write_bytes(b"x,y\n" + b"0,0\n" * 1000)
    with pytest.raises(PathError, match=r"big\.csv: 4004 bytes, larger than the path file bound"):
        load_path(big, max_bytes=4003)
    assert len(read_bounded(big, max_bytes=4004)) == 4004


def test_a_file_that_reports_no_size_is_still_bounded() -> None:
    # /proc files stat as 0 bytes and read as more: the bound holds on what is read.
    with pytest.raises(PathError, match="grew past the file bound of 16 bytes"):
        read_bounded("/proc/self/status", max_bytes=16)


def test_missing_and_unreadable_files_say_why(tmp_path: FsPath) -> None:
    with pytest.raises(PathError, match=r"nope\.csv: cannot read path file: No such file"):
        load_path(tmp_path / "nope.csv")
    locked = tmp_path / "locked.csv"
    locked.write_text("x,y\n0,0\n10,0\n")
    locked.chmod(0)
    try:
        if os.access(locked, os.R_OK):  # root reads anything
            pytest.skip("running as root")
        with pytest.raises(PathError, match="Permission denied"):
            load_path(locked)
    finally:
        locked.chmod(0o644)


# ---- bounds (path.max_points, path.max_length) ------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    steps=st.lists(st.floats(1.0, 50.0), min_size=2, max_size=12),
    max_length=st.floats(10.0, 400.0),
    max_points=st.integers(2, 14),
)
def test_bounds_refuse_exactly_the_paths_beyond_them(
    steps: list[float], max_length: float, max_points: int
) -> None:
    xs = np.concatenate(([0.0], np.cumsum(steps)))  # a straight line, as given: length = sum
    text = "x,y\n" + "".join(f"{float(x)!r},0\n" for x in xs)
    bounds = PathBounds(max_points=max_points, max_length=max_length)
    too_many, too_long = len(xs) > max_points, float(xs[-1]) > max_length
    if too_many or too_long:
        key = "path.max_points" if too_many else "path.max_length"  # points counted first
        with pytest.raises(PathError, match=rf"\({key}\)$"):
            parse_path(text, PathFormat.CSV, name="b", smoothing_length=0.0, bounds=bounds)
    else:
        path = parse_path(text, PathFormat.CSV, name="b", smoothing_length=0.0, bounds=bounds)
        assert path.length == pytest.approx(xs[-1], rel=1e-9)


def test_a_degree_of_latitude_is_111_2_km_for_the_length_bound() -> None:
    # the mean-sphere great circle: 6371008.8 m * pi / 180 = 111195 m
    text = "lat,lon\n48.0,7.0\n49.0,7.0\n"
    with pytest.raises(PathError, match=r"^111\.2 km long along its points, longer than the "):
        parse_path(text, PathFormat.CSV, name="d", bounds=PathBounds(max_length=111_000.0))
    path = parse_path(text, PathFormat.CSV, name="d", bounds=PathBounds(max_length=111_300.0))
    assert path.length == pytest.approx(111_195.0, rel=5e-3)  # the WGS84 local plane


# -- named segments (a CSV ``segment`` column) ------------------------------------------------


def _rows_csv(named: bool = True) -> str:
    """A 30 m straight east, then a 30 m straight north: segments A (0-30 m), B (30-60 m)."""
    rows = [f"{x:.1f},0.0,{'A' if named else ''}" for x in np.arange(0.0, 30.0, 0.5)]
    rows += [f"30.0,{y:.1f},{'B' if named else ''}" for y in np.arange(0.0, 30.01, 0.5)]
    return "# datum: 45.0, 3.0, 300.0\nx,y,segment\n" + "\n".join(rows) + "\n"


def test_a_segment_column_names_the_stretches_of_the_path() -> None:
    path = parse_path(_rows_csv(), PathFormat.CSV, name="rows", smoothing_length=0.0)
    assert [label for _, label in path.named_segments] == ["A", "B"]
    (a_start, _), (b_start, _) = path.named_segments
    assert a_start == 0.0
    assert b_start == pytest.approx(30.0, abs=0.05)  # the corner, on the built path
    assert path.segment_name_at(0.0) == "A"
    assert path.segment_name_at(29.0) == "A"
    assert path.segment_name_at(31.0) == "B"
    assert path.segment_name_at(path.length + 5.0) == "B"  # past the end: the last one
    assert path.segment_name_at(-1.0) is None
    # the names survive the path-load child process (pickled)
    import pickle

    again = pickle.loads(pickle.dumps(path))
    assert again.named_segments == path.named_segments


def test_without_names_there_are_no_segments() -> None:
    plain = parse_path(_rows_csv(named=False), PathFormat.CSV, name="p", smoothing_length=0.0)
    assert plain.segment_name_at(10.0) is None
    text = "# datum: 45.0, 3.0, 300.0\nx,y\n0,0\n10,0\n20,0\n"
    assert parse_path(text, PathFormat.CSV, name="p").named_segments == ()


def test_a_bad_segment_name_is_an_error_naming_the_line() -> None:
    text = "# datum: 45.0, 3.0, 300.0\nx,y,segment\n0,0,A\n10,0," + "x" * 65 + "\n20,0,B\n"
    with pytest.raises(PathError, match="line 4: segment name"):
        parse_path(text, PathFormat.CSV, name="p")
    with pytest.raises(PathError, match="'segment' more than once"):
        parse_path("x,y,segment,segment\n0,0,A,A\n10,0,A,A\n", PathFormat.CSV, name="p")
