"""Path file formats: CSV (lat/lon or x,y with a ``# datum:`` comment), GeoJSON, AB-line TOML.

The formats are specified in docs/paths.md. Everything here works on text already read (bytes
or str) and returns a :class:`~implementd.core.path.Path`; reading a file, with its checks
(regular file, size bound, no blocking on a FIFO), is :mod:`implementd.io.files`, whose
:func:`~implementd.io.files.load_path` is the convenient entry point. Errors are
:class:`~implementd.errors.PathError` naming the line or field; the reader adds the file name.
"""

from __future__ import annotations

import io
import json
import math
import re
import tomllib
from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from implementd.core.geodesy import (
    Datum,
    enu_to_geodetic_array,
    geodetic_to_enu,
    geodetic_to_enu_array,
)
from implementd.core.path import Path
from implementd.errors import PathError

__all__ = [
    "DEFAULT_MAX_LENGTH",
    "DEFAULT_MAX_POINTS",
    "PathBounds",
    "PathFormat",
    "decode_path_text",
    "parse_path",
    "path_format",
]

FloatArray = NDArray[np.float64]

_LAT_NAMES = {"lat", "latitude"}
_LON_NAMES = {"lon", "lng", "long", "longitude"}
_H_NAMES = {"height", "h", "alt", "altitude", "height_m"}
_X_NAMES = {"x", "east", "e", "x_m", "east_m"}
_Y_NAMES = {"y", "north", "n", "y_m", "north_m"}
_DATUM_RE = re.compile(r"^#\s*datum\s*:(.*)$", re.IGNORECASE)
_SEGMENT_COLUMN = "segment"
MAX_SEGMENT_NAME = 64


DEFAULT_MAX_POINTS: Final = 2_000_000
"""Default bound on the points a path file may hold (``path.max_points``)."""
DEFAULT_MAX_LENGTH: Final = 100_000.0
"""Default bound on a path's length in metres (``path.max_length``)."""
_EARTH_RADIUS: Final = 6_371_008.8  # m, mean radius: great-circle lengths for the bound
_TANGENT_PLANE_TOLERANCE: Final = 0.01  # an AB line whose plane length is 1 % off is not local


@dataclass(frozen=True, slots=True)
class PathBounds:
    """How large a path file may be, checked while it is parsed (before smoothing): at most
    ``max_points`` points, at most ``max_length`` metres along the points as given."""

    max_points: int = DEFAULT_MAX_POINTS
    max_length: float = DEFAULT_MAX_LENGTH

    def check_points(self, count: int, where: str) -> None:
        if count > self.max_points:
            raise PathError(
                f"{where}: more than {self.max_points} points, the bound (path.max_points)"
            )

    def check_length(self, length: float) -> None:
        if not length <= self.max_length:
            raise PathError(
                f"{length / 1000.0:.1f} km long along its points, longer than the bound of "
                f"{self.max_length / 1000.0:g} km (path.max_length)"
            )


def _great_circle_length(lat_deg: FloatArray, lon_deg: FloatArray) -> float:
    """Metres along consecutive points on the mean sphere (haversine; 0.5 % is enough here)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    half = np.sin(np.diff(lat) / 2.0) ** 2 + np.cos(lat[:-1]) * np.cos(lat[1:]) * (
        np.sin(np.diff(lon) / 2.0) ** 2
    )
    return float((2.0 * _EARTH_RADIUS * np.arcsin(np.sqrt(np.clip(half, 0.0, 1.0)))).sum())


def _plane_length(points: FloatArray) -> float:
    return float(np.hypot(*np.diff(points, axis=0).T).sum())


class PathFormat(StrEnum):
    """A path file's format, chosen by its suffix."""

    CSV = "csv"
    GEOJSON = "geojson"
    AB_LINE = "ab-line"


_SUFFIXES: Final = {
    ".csv": PathFormat.CSV,
    ".geojson": PathFormat.GEOJSON,
    ".json": PathFormat.GEOJSON,
    ".toml": PathFormat.AB_LINE,
}


def path_format(file_name: str) -> PathFormat:
    """The format a file name's suffix selects; PathError for any other suffix."""
    base = file_name.replace("\\", "/").rsplit("/", 1)[-1]
    dot = base.rfind(".")
    suffix = base[dot:].lower() if dot > 0 else ""
    fmt = _SUFFIXES.get(suffix)
    if fmt is None:
        what = f"unknown path file type {suffix!r}" if suffix else "no file type suffix"
        raise PathError(f"{what} (expected .csv, .geojson, .json or .toml)")
    return fmt


def decode_path_text(data: bytes) -> str:
    """UTF-8 text (a byte-order mark is dropped); PathError naming the first bad byte."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        hint = ""
        if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
            hint = " (it looks like UTF-16: save it as UTF-8)"
        raise PathError(
            f"not UTF-8 text: byte {err.start} is {data[err.start]:#04x}{hint}"
        ) from err


def parse_path(
    data: bytes | str,
    fmt: PathFormat,
    *,
    name: str,
    spacing: float = 0.1,
    smoothing_length: float = 4.0,
    datum: Datum | None = None,
    bounds: PathBounds | None = None,
) -> Path:
    """Parse a path file's content (docs/paths.md) and build the path (smoothed and indexed).

    ``name`` is the path's name unless the file gives one (GeoJSON ``properties.name``, AB-line
    ``name``); ``datum`` is the frame the caller wants the path in (docs/paths.md, "Datum");
    ``bounds`` (default :class:`PathBounds`) are checked before any smoothing.
    """
    text = decode_path_text(data) if isinstance(data, bytes) else data
    parsers = {
        PathFormat.CSV: _load_csv,
        PathFormat.GEOJSON: _load_geojson,
        PathFormat.AB_LINE: _load_ab_toml,
    }
    bounds = bounds if bounds is not None else PathBounds()
    return parsers[fmt](text, _Build(name, spacing, smoothing_length, datum, bounds))


@dataclass(frozen=True, slots=True)
class _Build:
    """What :func:`parse_path`'s caller asks of the path; each format's loader takes it."""

    name: str  # unless the file names the path
    spacing: float
    smoothing_length: float
    datum: Datum | None  # the frame the caller wants (None: the file's)
    bounds: PathBounds


def _parse_datum_values(values: Sequence[object], where: str) -> Datum:
    if not 2 <= len(values) <= 3:
        raise PathError(f"{where}: datum needs lat, lon[, height], got {len(values)} values")
    nums = []
    for v in values:
        if isinstance(v, bool):
            raise PathError(f"{where}: datum values must be numbers, got {v!r}")
        try:
            nums.append(float(v))  # type: ignore[arg-type]
        except (TypeError, ValueError) as err:
            raise PathError(f"{where}: datum values must be numbers, got {v!r}") from err
    try:
        return Datum(*nums)
    except PathError as err:
        raise PathError(f"{where}: {err}") from err


def _reframe_enu(points: FloatArray, src: Datum, dst: Datum) -> FloatArray:
    """Re-express points of src's tangent plane (up = 0) in dst's ENU frame."""
    if src == dst:
        return points
    lat, lon, h = enu_to_geodetic_array(points[:, 0], points[:, 1], 0.0, src)
    east, north, _ = geodetic_to_enu_array(lat, lon, h, dst)
    return np.column_stack((east, north))


def _local_points(
    points: FloatArray, file_datum: Datum | None, datum: Datum | None
) -> tuple[FloatArray, Datum | None]:
    """A file's local (x, y) points in the frame the caller asked for (docs/paths.md,
    "Datum"): the caller's datum when given (re-expressed from the file's own datum if it has
    one), else the file's."""
    if datum is None:
        return points, file_datum
    if file_datum is not None:
        points = _reframe_enu(points, file_datum, datum)
    return points, datum


def _separator_hint(field: str) -> str:
    """A hint when one comma-separated field holds several: a ';' (a spreadsheet's export in a
    locale with decimal commas) or a tab (a TSV file), or "" when neither."""
    for separator, name in ((";", "';'"), ("\t", "tabs")):
        if separator in field:
            return f" (fields are separated by {name}: path CSV files use ',')"
    return ""


def _csv_columns(header: list[str], lineno: int) -> tuple[bool, list[tuple[str, int]]]:
    """(geodetic, [(column name, index)]) from the header row."""

    def column(names: set[str]) -> int | None:
        found = [i for i, h in enumerate(header) if h in names]
        if len(found) > 1:
            raise PathError(f"line {lineno}: header names {sorted(names)} more than once")
        return found[0] if found else None

    i_lat, i_lon, i_h = column(_LAT_NAMES), column(_LON_NAMES), column(_H_NAMES)
    i_x, i_y = column(_X_NAMES), column(_Y_NAMES)
    geodetic = i_lat is not None and i_lon is not None
    local = i_x is not None and i_y is not None
    if geodetic == local:
        what = "both lat/lon and x/y" if geodetic else "neither lat,lon nor x,y"
        try:
            float(header[0])
            hint = " (the first line is numbers: the header row is missing)"
        except ValueError:
            hint = ""
        if len(header) == 1 and (separator := _separator_hint(header[0])):
            hint = separator
        raise PathError(f"line {lineno}: header {','.join(header)!r} has {what}{hint}")
    named = (
        [("lat", i_lat), ("lon", i_lon), ("height", i_h)] if geodetic else [("x", i_x), ("y", i_y)]
    )
    return geodetic, [(cname, ci) for cname, ci in named if ci is not None]


def _load_csv(text: str, build: _Build) -> Path:
    # One pass, values straight into a float array: no per-row containers are kept, so a
    # 10^6-line file neither costs a list of 10^6 lists nor triggers full garbage collections
    # (each of which would hold the GIL for a second, stalling the daemon's loop thread).
    file_datum: Datum | None = None
    cols: list[tuple[str, int]] | None = None
    geodetic = False
    values = array("d")
    rows = 0
    lineno = 0
    i_segment: int | None = None
    breaks: list[tuple[int, str]] = []  # (row, name) where a segment name begins
    segment = ""
    for lineno, raw in enumerate(io.StringIO(text, newline=None), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            m = _DATUM_RE.match(line)
            if m:
                if cols is not None:
                    raise PathError(f"line {lineno}: the datum comment must come before the header")
                if file_datum is not None:
                    raise PathError(f"line {lineno}: second datum comment")
                parts = [p.strip() for p in m.group(1).split(",") if p.strip()]
                file_datum = _parse_datum_values(parts, f"line {lineno}")
            continue
        fields = line.split(",")
        if cols is None:
            header = [f.strip().lower() for f in fields]
            geodetic, cols = _csv_columns(header, lineno)
            if header.count(_SEGMENT_COLUMN) > 1:
                raise PathError(f"line {lineno}: header names 'segment' more than once")
            i_segment = header.index(_SEGMENT_COLUMN) if _SEGMENT_COLUMN in header else None
            continue
        if rows == build.bounds.max_points:
            build.bounds.check_points(rows + 1, f"line {lineno}")
        if i_segment is not None:
            label = fields[i_segment].strip() if i_segment < len(fields) else ""
            if label != segment or not breaks:
                if len(label) > MAX_SEGMENT_NAME or not label.isprintable():
                    raise PathError(
                        f"line {lineno}: segment name must be printable, at most "
                        f"{MAX_SEGMENT_NAME} characters: {label[:80]!r}"
                    )
                breaks.append((rows, label))
                segment = label
        for cname, ci in cols:
            field = fields[ci].strip() if ci < len(fields) else ""
            if not field:
                raise PathError(f"line {lineno}: missing field {cname!r}")
            try:
                val = float(field)
            except ValueError as err:
                hint = _separator_hint(field)
                raise PathError(
                    f"line {lineno}: field {cname!r} is not a number: {field!r}{hint}"
                ) from err
            if not math.isfinite(val):
                raise PathError(f"line {lineno}: field {cname!r} is not finite: {field!r}")
            if (cname == "lat" and abs(val) > 90.0) or (cname == "lon" and abs(val) > 180.0):
                raise PathError(f"line {lineno}: {cname} {val} is out of range")
            values.append(val)
        rows += 1
    if cols is None:
        raise PathError("no header row (expected lat,lon[,height] or x,y)")
    if rows < 2:
        raise PathError(f"needs at least 2 points, got {rows}")
    table = np.frombuffer(values, dtype=np.float64).reshape(rows, len(cols))
    build.bounds.check_length(
        _great_circle_length(table[:, 0], table[:, 1]) if geodetic else _plane_length(table)
    )
    if geodetic:
        return Path.from_geodetic(
            table[:, 0],
            table[:, 1],
            table[:, 2] if len(cols) == 3 else None,
            datum=build.datum if build.datum is not None else file_datum,
            spacing=build.spacing,
            smoothing_length=build.smoothing_length,
            name=build.name,
            segment_breaks=breaks,
        )
    points, frame = _local_points(table, file_datum, build.datum)
    return Path.from_enu(
        points,
        datum=frame,
        spacing=build.spacing,
        smoothing_length=build.smoothing_length,
        name=build.name,
        segment_breaks=breaks,
    )


def _positions(coords: object, where: str) -> list[tuple[float, float, float | None]]:
    if not isinstance(coords, list):
        raise PathError(f"{where} must be an array of positions")
    out: list[tuple[float, float, float | None]] = []
    for i, pos in enumerate(coords):
        field_name = f"{where}[{i}]"
        if not isinstance(pos, list) or len(pos) < 2:
            raise PathError(f"{field_name} must be a position [lon, lat] or [lon, lat, height]")
        nums = pos[:3]
        if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in nums):
            raise PathError(f"{field_name} must hold numbers, got {pos!r}")
        lon, lat = float(nums[0]), float(nums[1])
        height = float(nums[2]) if len(nums) == 3 else None
        if not all(math.isfinite(v) for v in nums):
            raise PathError(f"{field_name} is not finite: {pos!r}")
        if abs(lat) > 90.0 or abs(lon) > 180.0:
            raise PathError(
                f"{field_name} = {pos!r} is out of range (GeoJSON positions are [lon, lat])"
            )
        out.append((lon, lat, height))
    return out


def _load_geojson(text: str, build: _Build) -> Path:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise PathError(f"line {err.lineno}, column {err.colno}: invalid JSON: {err.msg}") from err
    line_types = ("LineString", "MultiLineString")
    if not isinstance(doc, dict):
        raise PathError("top level must be a GeoJSON object")
    kind = doc.get("type")
    where = "geometry"
    name = build.name
    if kind == "FeatureCollection":
        features = doc.get("features")
        if not isinstance(features, list):
            raise PathError("FeatureCollection has no 'features' array")
        lines = [
            (i, f)
            for i, f in enumerate(features)
            if isinstance(f, dict)
            and isinstance(f.get("geometry"), dict)
            and f["geometry"].get("type") in line_types
        ]
        if len(lines) != 1:
            raise PathError(
                f"FeatureCollection holds {len(lines)} LineString/MultiLineString features; a"
                " path file must hold exactly one (use a MultiLineString to join parts)"
            )
        i, doc = lines[0]
        kind = "Feature"
        where = f"features[{i}].geometry"
    if kind == "Feature":
        props = doc.get("properties")
        if isinstance(props, dict) and isinstance(props.get("name"), str):
            name = props["name"]
        geometry = doc.get("geometry")
        if not isinstance(geometry, dict):
            raise PathError("Feature has no geometry object")
        doc = geometry
    gtype = doc.get("type")
    if gtype == "LineString":
        pos = _positions(doc.get("coordinates"), f"{where}.coordinates")
    elif gtype == "MultiLineString":
        parts = doc.get("coordinates")
        if not isinstance(parts, list) or not parts:
            raise PathError(f"{where}.coordinates must be a non-empty array of LineStrings")
        pos = []
        for p, part in enumerate(parts):
            pos.extend(_positions(part, f"{where}.coordinates[{p}]"))
    else:
        raise PathError(
            f"{where}: unsupported geometry type {gtype!r} (need LineString or MultiLineString)"
        )
    if len(pos) < 2:
        raise PathError(f"{where}: needs at least 2 positions, got {len(pos)}")
    build.bounds.check_points(len(pos), where)
    lon = np.array([p[0] for p in pos])
    lat = np.array([p[1] for p in pos])
    build.bounds.check_length(_great_circle_length(lat, lon))
    heights = [p[2] for p in pos]
    h = None if any(v is None for v in heights) else np.array(heights, dtype=np.float64)
    return Path.from_geodetic(
        lat,
        lon,
        h,
        datum=build.datum,
        spacing=build.spacing,
        smoothing_length=build.smoothing_length,
        name=name,
    )


def _pair(table: dict[str, Any], key: str) -> tuple[float, ...]:
    value = table[key]
    if not isinstance(value, list) or not 2 <= len(value) <= 3:
        raise PathError(f"[ab_line] {key} must be an array of 2 or 3 numbers, got {value!r}")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        raise PathError(f"[ab_line] {key} must hold numbers, got {value!r}")
    nums = tuple(float(v) for v in value)
    if not all(math.isfinite(v) for v in nums):
        raise PathError(f"[ab_line] {key} is not finite: {value!r}")
    return nums


def _load_ab_toml(text: str, build: _Build) -> Path:
    # A straight line needs no smoothing (build.smoothing_length); two points are within any
    # max_points.
    bounds = build.bounds
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise PathError(f"invalid TOML: {err}") from err
    table = doc.get("ab_line")
    if not isinstance(table, dict):
        raise PathError("no [ab_line] table")
    allowed = {"a", "b", "a_enu", "b_enu", "datum", "name"}
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise PathError(f"[ab_line] unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    name = table.get("name", build.name)
    if not isinstance(name, str):
        raise PathError("[ab_line] name must be a string")
    file_datum = None
    if "datum" in table:
        d = table["datum"]
        if not isinstance(d, list):
            raise PathError(f"[ab_line] datum must be [lat, lon] or [lat, lon, height], got {d!r}")
        file_datum = _parse_datum_values(d, "[ab_line] datum")
    geo = "a" in table or "b" in table
    enu = "a_enu" in table or "b_enu" in table
    if geo == enu:
        raise PathError("[ab_line] needs either a and b (lat, lon) or a_enu and b_enu (metres)")
    keys = ("a", "b") if geo else ("a_enu", "b_enu")
    for key in keys:
        if key not in table:
            raise PathError(f"[ab_line] missing {key}")
    a = _pair(table, keys[0])
    b = _pair(table, keys[1])
    if geo:
        geo_frame = build.datum or file_datum or _parse_datum_values(list(a), "[ab_line] a")
        h0 = geo_frame.height_m
        try:
            ax, ay, _ = geodetic_to_enu(a[0], a[1], a[2] if len(a) == 3 else h0, geo_frame)
            bx, by, _ = geodetic_to_enu(b[0], b[1], b[2] if len(b) == 3 else h0, geo_frame)
        except PathError as err:
            raise PathError(f"[ab_line]: {err}") from err
        apart = _great_circle_length(np.array([a[0], b[0]]), np.array([a[1], b[1]]))
        try:
            bounds.check_length(apart)
        except PathError as err:
            raise PathError(f"[ab_line] a to b: {err}") from err
        plane = math.hypot(bx - ax, by - ay)
        if abs(plane - apart) > _TANGENT_PLANE_TOLERANCE * apart:
            raise PathError(
                f"[ab_line] a and b are {apart / 1000.0:.1f} km apart on the Earth but "
                f"{plane / 1000.0:.1f} km on the local plane: too far apart for a field line"
            )
        return Path.ab_line((ax, ay), (bx, by), datum=geo_frame, spacing=build.spacing, name=name)
    if len(a) != 2 or len(b) != 2:
        raise PathError("[ab_line] a_enu and b_enu must be [x, y]")
    if file_datum is None and build.datum is None:
        raise PathError("[ab_line] a_enu/b_enu need a datum (datum = [lat, lon, height])")
    pts = np.array([a, b])
    try:
        bounds.check_length(_plane_length(pts))
    except PathError as err:
        raise PathError(f"[ab_line] a_enu to b_enu: {err}") from err
    pts, frame = _local_points(pts, file_datum, build.datum)
    return Path.ab_line(pts[0], pts[1], datum=frame, spacing=build.spacing, name=name)
