"""WGS84 geodetic <-> local ENU conversion.

Theory of operation
-------------------
The world frame is a local East-North-Up tangent plane (conventions.md, "World frame") whose
origin, the :class:`Datum`, is stored with the path: x east, y north, z up, metres. Latitude and
longitude are WGS84 degrees (the only place degrees appear), heights are ellipsoidal metres.

All geodesy is delegated to pymap3d (WGS84 ellipsoid); nothing here re-derives a formula. The
conversion goes through ECEF: point -> ECEF (``pymap3d.geodetic2ecef``), minus the datum's ECEF
position, rotated into the datum's ENU axes (``pymap3d.uvw2enu``). This is what
``pymap3d.geodetic2enu`` does internally; the only difference is that the datum's ECEF position
is computed once, when the :class:`Datum` is built, because the daemon converts every GNSS fix
(about half the cost of a scalar call saved).

Errors: an invalid datum or coordinate raises :class:`~implementd.errors.PathError` (the datum is
the origin of the path frame); callers that read a datum from configuration re-raise it as a
``ConfigError`` naming their key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

from implementd.errors import PathError

__all__ = [
    "Datum",
    "enu_to_geodetic",
    "enu_to_geodetic_array",
    "geodetic_to_enu",
    "geodetic_to_enu_array",
]

# Sanity bound on heights (m): deeper than any mine, higher than any airfield.
_MAX_ABS_HEIGHT = 1.0e5


def _check_point(lat: float, lon: float, height: float, what: str) -> None:
    # Written as positive range tests so that NaN fails them too.
    if not -90.0 <= lat <= 90.0:
        raise PathError(f"{what} latitude must be within [-90, 90] degrees, got {lat!r}")
    if not -180.0 <= lon <= 180.0:
        raise PathError(f"{what} longitude must be within [-180, 180] degrees, got {lon!r}")
    if not -_MAX_ABS_HEIGHT <= height <= _MAX_ABS_HEIGHT:
        raise PathError(f"{what} height must be finite (|h| <= 1e5 m), got {height!r}")


def _as_float(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise PathError(f"datum {name} must be a number, got {value!r}")
    return float(value)


@dataclass(frozen=True, slots=True)
class Datum:
    """Origin of the local ENU frame: WGS84 latitude/longitude (degrees), ellipsoidal height (m)."""

    latitude_deg: float
    longitude_deg: float
    height_m: float = 0.0
    # ECEF position of the origin, cached at construction (not part of equality or repr).
    _ecef: tuple[float, float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        lat = _as_float(self.latitude_deg, "latitude_deg")
        lon = _as_float(self.longitude_deg, "longitude_deg")
        height = _as_float(self.height_m, "height_m")
        _check_point(lat, lon, height, "datum")
        object.__setattr__(self, "latitude_deg", lat)
        object.__setattr__(self, "longitude_deg", lon)
        object.__setattr__(self, "height_m", height)
        x0, y0, z0 = pymap3d.geodetic2ecef(lat, lon, height)
        object.__setattr__(self, "_ecef", (float(x0), float(y0), float(z0)))


def geodetic_to_enu(
    lat_deg: float, lon_deg: float, height_m: float, datum: Datum
) -> tuple[float, float, float]:
    """One WGS84 point to (east, north, up) metres in the datum's ENU frame."""
    _check_point(lat_deg, lon_deg, height_m, "point")
    x, y, z = pymap3d.geodetic2ecef(lat_deg, lon_deg, height_m)
    x0, y0, z0 = datum._ecef
    east, north, up = pymap3d.uvw2enu(
        x - x0, y - y0, z - z0, datum.latitude_deg, datum.longitude_deg
    )
    return float(east), float(north), float(up)


_Arrays = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]


def _float_arrays(what: str, a: ArrayLike, b: ArrayLike, c: ArrayLike) -> _Arrays:
    """Three coordinate arrays as float64 arrays of one (broadcast) shape; ``what`` names
    them in the error. Used for the inputs and the outputs of the vectorised transforms."""
    try:
        x, y, z = np.broadcast_arrays(
            np.asarray(a, dtype=np.float64),
            np.asarray(b, dtype=np.float64),
            np.asarray(c, dtype=np.float64),
        )
    except (TypeError, ValueError) as err:
        raise PathError(f"{what} arrays must be numeric and broadcastable: {err}") from err
    return x, y, z


def geodetic_to_enu_array(
    lat: ArrayLike, lon: ArrayLike, height: ArrayLike, datum: Datum
) -> _Arrays:
    """Vectorised :func:`geodetic_to_enu`; inputs broadcast together, outputs are float arrays."""
    lat_a, lon_a, h_a = _float_arrays("geodetic", lat, lon, height)
    bad = ~((np.abs(lat_a) <= 90.0) & (np.abs(lon_a) <= 180.0) & (np.abs(h_a) <= _MAX_ABS_HEIGHT))
    if bad.any():
        i = int(np.flatnonzero(bad.ravel())[0])
        _check_point(
            float(lat_a.ravel()[i]), float(lon_a.ravel()[i]), float(h_a.ravel()[i]), f"point {i}"
        )
    x, y, z = pymap3d.geodetic2ecef(lat_a, lon_a, h_a)
    x0, y0, z0 = datum._ecef
    east, north, up = pymap3d.uvw2enu(
        np.asarray(x) - x0,
        np.asarray(y) - y0,
        np.asarray(z) - z0,
        datum.latitude_deg,
        datum.longitude_deg,
    )
    return _float_arrays("ENU", east, north, up)


def enu_to_geodetic_array(
    east: ArrayLike, north: ArrayLike, up: ArrayLike, datum: Datum
) -> _Arrays:
    """Vectorised :func:`enu_to_geodetic`: (lat_deg, lon_deg, height_m) arrays."""
    e, n, u = _float_arrays("ENU", east, north, up)
    if not (np.isfinite(e).all() and np.isfinite(n).all() and np.isfinite(u).all()):
        raise PathError("ENU coordinates must be finite")
    lat, lon, height = pymap3d.enu2geodetic(
        e, n, u, datum.latitude_deg, datum.longitude_deg, datum.height_m
    )
    return _float_arrays("geodetic", lat, lon, height)


def enu_to_geodetic(
    east: float, north: float, up: float, datum: Datum
) -> tuple[float, float, float]:
    """ENU metres in the datum's frame back to WGS84 (lat_deg, lon_deg, height_m)."""
    for name, value in (("east", east), ("north", north), ("up", up)):
        if not math.isfinite(value):
            raise PathError(f"ENU {name} must be finite, got {value!r}")
    lat, lon, height = pymap3d.enu2geodetic(
        east, north, up, datum.latitude_deg, datum.longitude_deg, datum.height_m
    )
    return float(lat), float(lon), float(height)
