"""Stored paths: the model (arc splines), smoothing, projection and tracking (sans-IO).

Theory of operation
-------------------
Frame and signs (conventions.md): local ENU, x east, y north, metres. A path is a curve with
curvilinear abscissa s (m from its start), heading psi_p(s) (yaw, rad, counter-clockwise from
east), curvature c(s) (1/m, > 0 for a left turn) and dc/ds (1/m^2). Projecting a point gives
s, the signed lateral distance y (> 0 left of the direction of travel) and, given a heading psi,
theta~ = wrap(psi - psi_p(s)).

Representation. Vertices are spaced uniformly in arc length (``spacing``, default 0.1 m). Each
segment between two vertices is a circular arc through both of them whose total turn is the
heading difference of its end vertices (an arc spline). Straight lines and circles are
therefore represented exactly, and projections onto them are exact to rounding, not to a chord
error of spacing^2 c / 8. Heading, curvature and dc/ds are interpolated linearly in s inside a
segment (exact for a circle, whose heading is linear in s).

Named segments. A path file (a CSV ``segment`` column) or a scenario may name stretches of the
path (rows, headlands). ``from_enu`` takes ``segment_breaks``, (input point index, name) pairs
where a name begins; each break's s is the input polyline's arc length to that point, scaled to
the built path's length (smoothing shortens a noisy polyline a little; the break moves with
it). :meth:`Path.segment_name_at` gives the name at s (None where there is none).

Construction (``Path.from_enu``):

1. Validate (finite, at least two distinct points, long enough), drop consecutive duplicates,
   reject cusps (see below).
2. ``smoothing_length > 0`` (recorded or drawn paths): resample the input polyline linearly to
   the spacing, then fit local polynomials (Savitzky-Golay, ``core.smoothing.savgol_filter``,
   window = smoothing_length) to x(u) and y(u): x', y' from cubic fits, x'', y'' from
   quadratic fits (same in the interior, less noisy at the ends), positions from integrating
   x', y' (so that chords and headings agree; anchored on the cubic position fit). Then
   psi = atan2(y', x'), c = (x' y'' - y' x'') / (x'^2 + y'^2)^1.5 (independent of how u is
   parametrised), dc/ds = (dc/du) / |r'(u)| with dc/du from a local linear fit of c over the
   same window. Measured on a 10 m circle recorded every 7.5 cm with 2 cm of noise: curvature
   RMS error 0.006 1/m (max 0.018, at the ends); a raw finite difference of the same data is
   off by 1.3 1/m RMS, because it amplifies the noise by 1/spacing^2 (tests/test_path.py).
   Noise makes a raw polyline longer than the curve it samples (about +7 % for 2 cm of noise
   every 7.5 cm), so the smoothed curve is re-parametrised by its own arc length and
   resampled uniformly again: s is arc length of the path that is actually stored.
   Turns much tighter than the smoothing length get cut: choose smoothing_length below about
   twice the tightest turn radius. A sharp corner between two straights (a hand-drawn
   polyline) becomes a turn confined to about one smoothing length, but a tight one: a 90
   degree corner at 4 m reaches |c| = 1.3 1/m. Check ``max_abs_curvature`` against the
   vehicle, or draw the turn.
   ``smoothing_length = 0`` (analytic paths): the points are taken as exact samples of a
   smooth curve; the tangent at each input point is that of the circle through it and its two
   neighbours, the curve between points is the corresponding arc, and dc/ds is the gradient of
   the (piecewise linear) curvature. Exact for lines and circles; a polyline with sharp corners
   would bulge, so use smoothing for those.

Cusps. A heading reversal (about 180 degrees) cannot be followed by any steering law and is
rejected with a :class:`~implementd.errors.PathError` saying where. The test compares the
chords over ``max(2 spacing, smoothing_length / 2)`` before and after each point (so GNSS noise
on 7.5 cm steps does not trigger it) and, between input segments longer than two spacings (or
all of them when smoothing is off), the turn between consecutive segments; a turn of more than
160 degrees on either scale is a cusp.

Ends. A path built with ``extend=True`` (AB lines) continues along its end tangents: beyond the
ends projections report ``ON_PATH`` with s < 0 or s > length and curvature 0. Otherwise a point
whose foot falls before the start or after the end is reported ``BEFORE_START``/``AFTER_END``
with s clamped to 0/length and the signed distance to the end tangent line as the lateral.

Projection. ``Path.nearest`` is a stateless global search: a KD tree (``scipy.spatial.cKDTree``,
built once) gives the vertices within ``max_distance``; the local distance minima on their
segments are candidates, and the winner minimises ``d + max_distance (1 - cos theta~)`` when
a heading is given (plain d otherwise). Disagreeing by 90 degrees costs as much as the whole
search radius and driving the wrong way twice that, so next to a parallel pass driven the other
way, or at a figure-eight crossing, the branch being driven wins whenever its theta~ is below
90 degrees.

``PathTracker`` follows a moving point: from the previous match it walks segment by segment
down the distance to the nearest local minimum, never beyond s_prev +/- (search_margin +
distance moved since the previous query), which is amortised O(1) per step (about 5 us on a
10^6-point path, scripts/bench_projection.py) and cannot jump to another pass. If the walk
would leave that window, or ends with c y > 0.5 (the point more than halfway to the centre of
curvature, as when an offset point crosses the middle of a tight U-turn: there the nearest
point swings round the turn with every centimetre of noise), the window's segments are
searched with the same heading-weighted cost as ``nearest`` instead, so s never moves by more
than the window and follows the direction being driven. Elsewhere the heading never moves
the foot point: a vehicle facing the wrong way still gets its perpendicular projection. The
tracker falls back to ``nearest`` (with ``relocalised=True``) only when there is no previous
match or the local result is farther than ``capture_distance``; it returns None, and forgets
the previous match, when nothing is within ``capture_distance``.

Errors: bad input (points, parameters) raises :class:`~implementd.errors.PathError`.

File formats (CSV, GeoJSON, AB-line TOML) are parsed by :mod:`implementd.formats.paths` and
specified in docs/paths.md; files are read by :mod:`implementd.io.files`. This module opens no
file. The smoothing filter is numpy (:mod:`implementd.core.smoothing`, equal to scipy's to rounding:
importing scipy.signal and scipy.integrate cost the daemon's start about a second of CPU); scipy's
KD tree is imported where it is used, so that importing the model costs numpy only.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from implementd.core.angles import wrap_angle
from implementd.core.geodesy import Datum, geodetic_to_enu_array
from implementd.core.smoothing import cumulative_trapezoid, savgol_filter
from implementd.core.states import MatchStatus
from implementd.errors import PathError

__all__ = [
    "MatchStatus",
    "Path",
    "PathMatch",
    "PathTracker",
]

FloatArray = NDArray[np.float64]

# Consecutive input points closer than this (m) are duplicates.
_DUPLICATE_DISTANCE: Final = 1e-6
# A turn sharper than this between consecutive chords is a cusp.
_CUSP_ANGLE: Final = math.radians(160.0)
# A path must be at least this many spacings long.
_MIN_SPACINGS: Final = 3
# Below this arc curvature (1/m) a segment is a straight chord (sagitta < 1e-14 m at 0.1 m).
_STRAIGHT: Final = 1e-12
# Savitzky-Golay polynomial orders: cubic for position and slope, quadratic for the second
# derivative and for dc/du (identical to cubic in the interior, less noisy at the ends).
_ORDER_POS: Final = 3
_ORDER_ACC: Final = 2
# dc/du: local linear fit of c (same as quadratic in the interior, less noisy at the ends).
_ORDER_RATE: Final = 1
_MIN_WINDOW: Final = 5
# Beyond this c y (the point more than halfway to the centre of curvature) the nearest point
# swings round the turn with every centimetre of noise: the tracker then uses the heading.
_ILL_POSED: Final = 0.5
# Heading-disagreement weight in nearest(), in units of max_distance.
_HEADING_WEIGHT: Final = 1.0

# Columns of the per-segment table (one row per segment i, from vertex i to vertex i + 1).
_MX, _MY, _CX, _CY, _HALF, _K, _COSH, _LAM = range(8)
_S0, _PSI0, _DPSI, _C0, _DC, _R0, _DR = range(8, 15)
_NCOL: Final = 15

# Candidate kinds (internal).
_INTERIOR, _VERTEX, _START, _END = range(4)


@dataclass(frozen=True, slots=True)
class PathMatch:
    """A point projected onto a path (SI units; signs as in conventions.md)."""

    s: float
    """Curvilinear abscissa of the foot point (m); clamped to [0, length] unless extended."""
    lateral: float
    """Signed lateral distance y (m), > 0 when the point is left of the path's direction."""
    angular: float | None
    """theta~ = wrap(heading - psi_p(s)) (rad), None when no heading was given."""
    heading: float
    """Path heading psi_p(s) (rad, CCW from east, in (-pi, pi])."""
    curvature: float
    """c(s) (1/m, > 0 for a left turn)."""
    curvature_rate: float
    """dc/ds at s (1/m^2)."""
    status: MatchStatus
    index: int
    """Segment index of the match (from vertex ``index`` to ``index + 1``)."""
    relocalised: bool
    """True when this match came from a global search rather than from the previous match."""


def _positive(value: float, name: str, *, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as err:
        raise PathError(f"{name} must be a number, got {value!r}") from err
    ok = v >= 0.0 if allow_zero else v > 0.0
    if not (ok and math.isfinite(v)):
        bound = ">= 0" if allow_zero else "> 0"
        raise PathError(f"{name} must be finite and {bound}, got {value!r}")
    return v


def _sinc(x: FloatArray) -> FloatArray:
    """sin(x)/x, 1 at 0."""
    return np.sinc(x / np.pi)


def _sinc1(x: float) -> float:
    if abs(x) < 1e-4:
        return 1.0 - x * x / 6.0
    return math.sin(x) / x


def _wrap_array(a: FloatArray) -> FloatArray:
    """Wrap to (-pi, pi]."""
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    w[w <= -np.pi] += 2.0 * np.pi
    return w


# --------------------------------------------------------------------------------------------
# Arc splines (vectorised, used at construction)


@dataclass(frozen=True, slots=True)
class _Arcs:
    """Circular arcs between consecutive vertices (n vertices -> n - 1 arcs)."""

    mx: FloatArray
    my: FloatArray
    cx: FloatArray
    cy: FloatArray
    half: FloatArray
    k: FloatArray
    cosh: FloatArray
    lam: FloatArray


def _arcs(x: FloatArray, y: FloatArray, psi: FloatArray) -> _Arcs:
    """Arcs through consecutive vertices turning by the vertices' heading difference."""
    dx = np.diff(x)
    dy = np.diff(y)
    chord = np.hypot(dx, dy)
    half_turn = 0.5 * np.diff(psi)
    k = 2.0 * np.sin(half_turn) / chord
    k[np.abs(k) < _STRAIGHT] = 0.0
    return _Arcs(
        mx=x[:-1] + 0.5 * dx,
        my=y[:-1] + 0.5 * dy,
        cx=dx / chord,
        cy=dy / chord,
        half=0.5 * chord,
        k=k,
        cosh=np.cos(half_turn),
        lam=chord / _sinc(half_turn),
    )


def _arc_points(arcs: _Arcs, idx: NDArray[np.intp], t: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Points at arc length t from the start of arcs[idx] (stable as k -> 0)."""
    k = arcs.k[idx]
    lam = arcs.lam[idx]
    tau = t - 0.5 * lam
    u = tau * _sinc(k * tau)
    v = 0.5 * k * t * (t - lam) * _sinc(0.5 * k * (t - lam)) * _sinc(0.5 * k * t)
    cx = arcs.cx[idx]
    cy = arcs.cy[idx]
    return arcs.mx[idx] + u * cx - v * cy, arcs.my[idx] + u * cy + v * cx


def _uniform_grid(length: float, spacing: float) -> FloatArray:
    n = max(round(length / spacing), 1)
    grid: FloatArray = np.linspace(0.0, length, n + 1)
    return grid


def _resample_arcs(
    x: FloatArray, y: FloatArray, psi: FloatArray, values: Sequence[FloatArray], spacing: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, list[FloatArray]]:
    """Resample an arc spline to uniform arc length; values are interpolated linearly in s."""
    arcs = _arcs(x, y, psi)
    s_in = np.concatenate(([0.0], np.cumsum(arcs.lam)))
    s_out = _uniform_grid(float(s_in[-1]), spacing)
    idx = np.clip(np.searchsorted(s_in, s_out, side="right") - 1, 0, len(arcs.lam) - 1)
    xo, yo = _arc_points(arcs, idx, s_out - s_in[idx])
    xo[-1], yo[-1] = x[-1], y[-1]
    psi_o = np.interp(s_out, s_in, psi)
    return s_out, xo, yo, psi_o, [np.interp(s_out, s_in, v) for v in values]


def _circle_tangents(x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Unwrapped heading and curvature at each point from the circle through it and its
    neighbours (end points: the circle through the first/last three)."""
    dx = np.diff(x)
    dy = np.diff(y)
    chord = np.hypot(dx, dy)
    phi = np.arctan2(dy, dx)
    n = len(x)
    if n == 2:
        return np.full(2, phi[0]), np.zeros(2)
    la = chord[:-1]
    lb = chord[1:]
    alpha = _wrap_array(phi[1:] - phi[:-1])
    # Half-turn over the chord before each interior point (tangent-chord angle).
    theta_a = np.arctan2(la * np.sin(alpha), lb + la * np.cos(alpha))
    theta_b = alpha - theta_a
    psi_mid = phi[:-1] + theta_a
    k_mid = 2.0 * np.sin(theta_a) / la
    psi = np.empty(n)
    psi[1:-1] = psi_mid
    psi[0] = phi[0] - theta_a[0]
    psi[-1] = phi[-1] + theta_b[-1]
    curv = np.empty(n)
    curv[1:-1] = k_mid
    curv[0] = k_mid[0]
    curv[-1] = k_mid[-1]
    turn = _wrap_array(np.diff(psi))
    return psi[0] + np.concatenate(([0.0], np.cumsum(turn))), curv


# --------------------------------------------------------------------------------------------
# Input validation


def _as_points(points: ArrayLike) -> FloatArray:
    try:
        pts = np.array(points, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise PathError(f"path points must be numbers: {err}") from err
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise PathError(f"path points must have shape (n, 2), got {pts.shape}")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise PathError(f"path point {i} is not finite: {tuple(pts[i])}")
    return pts


def _drop_duplicates(pts: FloatArray) -> tuple[FloatArray, NDArray[np.intp]]:
    step = np.hypot(*np.diff(pts, axis=0).T)
    keep = np.concatenate(([True], step > _DUPLICATE_DISTANCE))
    kept = np.flatnonzero(keep)
    if len(kept) < 2:
        raise PathError(f"path needs at least 2 distinct points, got {len(kept)}")
    return pts[kept], kept


def _where(s: float, index: int, pts: FloatArray) -> str:
    return f"s = {s:.2f} m (input point {index} at ({pts[index, 0]:.3f}, {pts[index, 1]:.3f}))"


def _check_cusps(
    pts: FloatArray, orig_index: NDArray[np.intp], spacing: float, smoothing_length: float
) -> None:
    seg = np.diff(pts, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    s_in = np.concatenate(([0.0], np.cumsum(length)))
    cos_cusp = math.cos(_CUSP_ANGLE)
    # Scale 1: consecutive input segments (long ones only when smoothing noisy input).
    if len(seg) >= 2:
        dot = np.einsum("ij,ij->i", seg[:-1], seg[1:]) / (length[:-1] * length[1:])
        mask = dot < cos_cusp
        if smoothing_length > 0.0:
            mask &= (length[:-1] >= 2.0 * spacing) & (length[1:] >= 2.0 * spacing)
        if mask.any():
            j = int(np.flatnonzero(mask)[0]) + 1
            turn = math.degrees(math.acos(max(-1.0, float(dot[j - 1]))))
            where = _where(float(s_in[j]), int(orig_index[j]), pts)
            raise PathError(
                f"path reverses direction (cusp) at {where}:"
                f" it turns by {turn:.0f} degrees between consecutive segments; no steering law"
                " can follow that (split the path at the cusp)"
            )
    # Scale 2: chords of length w before and after each point of the resampled polyline.
    scale = max(2.0 * spacing, 0.5 * smoothing_length)
    grid = _uniform_grid(float(s_in[-1]), spacing)
    h = float(grid[1] - grid[0])
    m = max(round(scale / h), 1)
    if len(grid) < 2 * m + 1:
        return
    gx = np.interp(grid, s_in, pts[:, 0])
    gy = np.interp(grid, s_in, pts[:, 1])
    bx = gx[m:-m] - gx[: -2 * m]
    by = gy[m:-m] - gy[: -2 * m]
    fx = gx[2 * m :] - gx[m:-m]
    fy = gy[2 * m :] - gy[m:-m]
    nb = np.hypot(bx, by)
    nf = np.hypot(fx, fy)
    valid = (nb > 1e-9) & (nf > 1e-9)
    with np.errstate(invalid="ignore", divide="ignore"):
        dot2 = np.where(valid, (bx * fx + by * fy) / (nb * nf), 1.0)
    bad = np.flatnonzero(dot2 < cos_cusp)
    if bad.size:
        j = int(bad[np.argmin(dot2[bad])])
        s_c = float(grid[j + m])
        near = int(np.clip(np.searchsorted(s_in, s_c), 0, len(pts) - 1))
        turn = math.degrees(math.acos(max(-1.0, float(dot2[j]))))
        raise PathError(
            f"path reverses direction (cusp) near {_where(s_c, int(orig_index[near]), pts)}:"
            f" the heading turns by {turn:.0f} degrees within {scale:.2f} m (a cusp, or a turn"
            f" tighter than about {scale / 2.8:.2f} m radius, which smoothing_length ="
            f" {smoothing_length:g} m cannot represent); no steering law can follow it"
        )


# --------------------------------------------------------------------------------------------
# Smoothing


def _smooth(
    pts: FloatArray, spacing: float, smoothing_length: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Linear resample, local polynomial fit, re-parametrise by arc length, resample."""
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s_raw = np.concatenate(([0.0], np.cumsum(seg)))
    u = _uniform_grid(float(s_raw[-1]), spacing)
    h = float(u[1] - u[0])
    xs = np.interp(u, s_raw, pts[:, 0])
    ys = np.interp(u, s_raw, pts[:, 1])
    window = round(smoothing_length / h)
    window += 1 - window % 2
    window = max(window, _MIN_WINDOW)
    if window > len(u):
        window = len(u) - (1 - len(u) % 2)

    def fit(a: FloatArray, order: int, deriv: int) -> FloatArray:
        out: FloatArray = savgol_filter(a, window, order, deriv=deriv, delta=h)
        return out

    x1 = fit(xs, _ORDER_POS, 1)
    y1 = fit(ys, _ORDER_POS, 1)
    # Positions: the integral of the fitted slope, anchored (least squares) on the fitted
    # positions. In the interior the cumulative sum of a derivative filter is exactly a
    # (tapered) smoothing filter plus a constant, so this does not drift, and unlike the
    # fitted positions themselves (whose rectangular window leaves ~0.01 rad of sample-to-sample
    # chord jitter) its chords agree with the fitted heading to ~1e-5 rad.
    x0 = cumulative_trapezoid(x1, dx=h)
    y0 = cumulative_trapezoid(y1, dx=h)
    x0 += np.mean(fit(xs, _ORDER_POS, 0) - x0)
    y0 += np.mean(fit(ys, _ORDER_POS, 0) - y0)
    x2 = fit(xs, _ORDER_ACC, 2)
    y2 = fit(ys, _ORDER_ACC, 2)
    speed = np.hypot(x1, y1)
    slow = np.flatnonzero(speed < 0.2)
    if slow.size:
        j = int(slow[0])
        raise PathError(
            f"the smoothed path stalls near s = {u[j]:.2f} m of the input (it doubles back on"
            f" itself within smoothing_length = {smoothing_length:g} m); no steering law can"
            " follow it"
        )
    psi = np.unwrap(np.arctan2(y1, x1))
    curv = (x1 * y2 - y1 * x2) / speed**3
    rate = fit(curv, _ORDER_RATE, 1) / speed
    s_out, xo, yo, psi_o, (c_o, r_o) = _resample_arcs(x0, y0, psi, (curv, rate), spacing)
    del s_out
    return xo, yo, psi_o, c_o, r_o


# --------------------------------------------------------------------------------------------
# Path


class Path:
    """An immutable stored path (see the module docstring). Build it with the classmethods."""

    # The public attributes are read-only: ``__setattr__`` refuses every write once the
    # path is built, and ``Final`` tells the type checker so (the vertex arrays are also
    # flagged non-writeable).
    __slots__ = (
        "_inv_h",
        "_named_s",
        "_nseg",
        "_psi",
        "_reach",
        "_tab",
        "_tree",
        "_vert",
        "curvature",
        "curvature_rate",
        "datum",
        "extend",
        "heading",
        "length",
        "max_abs_curvature",
        "name",
        "named_segments",
        "s",
        "spacing",
        "x",
        "y",
    )

    _inv_h: float
    _named_s: tuple[float, ...]
    _nseg: int
    _psi: FloatArray
    _reach: float
    _tab: FloatArray
    _tree: Any
    _vert: FloatArray
    length: Final[float]
    """Arc length (m)."""
    datum: Final[Datum | None]
    """Origin of the local ENU frame, None for a local path without one."""
    spacing: Final[float]
    """Actual vertex spacing (m): the requested one adjusted to fit the length."""
    extend: Final[bool]
    """Whether projections continue along the end tangents (AB lines)."""
    name: Final[str]
    named_segments: Final[tuple[tuple[float, str], ...]]
    """(start s, name) of each named segment, in increasing s; empty when none."""
    max_abs_curvature: Final[float]
    """max |c| over the vertices (1/m), for H5 checks."""
    s: Final[FloatArray]
    """Curvilinear abscissa of each vertex (m); read-only."""
    x: Final[FloatArray]
    """East coordinate of each vertex (m); read-only."""
    y: Final[FloatArray]
    """North coordinate of each vertex (m); read-only."""
    heading: FloatArray
    """Path heading psi_p at each vertex (rad, in (-pi, pi]); read-only."""
    curvature: FloatArray
    """Curvature at each vertex (1/m); read-only."""
    curvature_rate: FloatArray
    """dc/ds at each vertex (1/m^2); read-only."""

    def __init__(
        self,
        x: ArrayLike,
        y: ArrayLike,
        heading: ArrayLike,
        curvature: ArrayLike,
        curvature_rate: ArrayLike,
        *,
        datum: Datum | None = None,
        extend: bool = False,
        name: str = "",
        named_segments: Sequence[tuple[float, str]] = (),
    ) -> None:
        """Low level: vertices already uniform in arc length, heading unwrapped or not.

        ``named_segments``: (start s, name) pairs in increasing s (an empty name: unnamed).

        Prefer :meth:`from_enu`, :meth:`from_geodetic`, :meth:`ab_line` or
        :func:`implementd.io.files.load_path`.
        """
        arrays = []
        for label, a in (
            ("x", x),
            ("y", y),
            ("heading", heading),
            ("curvature", curvature),
            ("curvature_rate", curvature_rate),
        ):
            arr = np.array(a, dtype=np.float64).ravel()
            if not np.isfinite(arr).all():
                raise PathError(f"path {label} has non-finite values")
            arrays.append(arr)
        xa, ya, psi_in, ca, ra = arrays
        n = len(xa)
        if n < 2 or any(len(a) != n for a in arrays):
            raise PathError("path arrays must all have the same length >= 2")
        # Heading differences between neighbouring vertices are small: unwrap them.
        psi = psi_in[0] + np.concatenate(([0.0], np.cumsum(_wrap_array(np.diff(psi_in)))))
        chord = np.hypot(np.diff(xa), np.diff(ya))
        if (chord <= _DUPLICATE_DISTANCE).any():
            raise PathError("path vertices must be distinct")
        if (np.abs(np.diff(psi)) >= 0.5 * math.pi).any():
            raise PathError("path heading jumps by 90 degrees or more between vertices")
        arcs = _arcs(xa, ya, psi)
        s = np.concatenate(([0.0], np.cumsum(arcs.lam)))
        tab = np.empty((n - 1, _NCOL))
        tab[:, _MX] = arcs.mx
        tab[:, _MY] = arcs.my
        tab[:, _CX] = arcs.cx
        tab[:, _CY] = arcs.cy
        tab[:, _HALF] = arcs.half
        tab[:, _K] = arcs.k
        tab[:, _COSH] = arcs.cosh
        tab[:, _LAM] = arcs.lam
        tab[:, _S0] = s[:-1]
        tab[:, _PSI0] = psi[:-1]
        tab[:, _DPSI] = np.diff(psi)
        tab[:, _C0] = ca[:-1]
        tab[:, _DC] = np.diff(ca)
        tab[:, _R0] = ra[:-1]
        tab[:, _DR] = np.diff(ra)
        vert = np.column_stack((xa, ya, psi, ca, ra, s))

        def frozen(a: FloatArray) -> FloatArray:
            a = np.ascontiguousarray(a)
            a.setflags(write=False)
            return a

        self.x = frozen(xa)
        self.y = frozen(ya)
        self._psi = frozen(psi)
        self.s = frozen(s)
        self._tab = frozen(tab)
        self._vert = frozen(vert)
        self.heading = frozen(_wrap_array(psi.copy()))
        self.curvature = frozen(ca)
        self.curvature_rate = frozen(ra)
        self._nseg = n - 1
        self.length = float(s[-1])
        self.spacing = self.length / (n - 1)
        self._inv_h = 1.0 / self.spacing
        self.datum = datum
        self.extend = bool(extend)
        self.name = str(name)
        named = tuple((float(start), str(label)) for start, label in named_segments)
        starts = tuple(start for start, _ in named)
        if any(not math.isfinite(a) for a in starts) or list(starts) != sorted(starts):
            raise PathError("named segments must start at finite, increasing s")
        self.named_segments = named
        self._named_s = starts
        self.max_abs_curvature = float(np.abs(ca).max())
        sagitta = np.abs(arcs.k) * arcs.half**2
        self._reach = float((arcs.half + sagitta).max()) + 1e-9
        from scipy.spatial import cKDTree

        self._tree = cKDTree(np.column_stack((xa, ya)))

    # ---- constructors ------------------------------------------------------------------------

    @classmethod
    def from_enu(
        cls,
        points: ArrayLike,
        *,
        datum: Datum | None = None,
        spacing: float = 0.1,
        smoothing_length: float = 4.0,
        extend: bool = False,
        name: str = "",
        segment_breaks: Sequence[tuple[int, str]] = (),
    ) -> Path:
        """A path through points (n, 2) in local ENU metres (see the module docstring).

        ``segment_breaks``: (index of the input point, name) where each named segment begins.
        """
        spacing = _positive(spacing, "spacing")
        smoothing_length = _positive(smoothing_length, "smoothing_length", allow_zero=True)
        raw = _as_points(points)
        pts, kept = _drop_duplicates(raw)
        length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
        if length < _MIN_SPACINGS * spacing:
            raise PathError(
                f"path is only {length:.3f} m long; it needs at least {_MIN_SPACINGS} spacings"
                f" ({_MIN_SPACINGS * spacing:g} m)"
            )
        _check_cusps(pts, kept, spacing, smoothing_length)
        if smoothing_length > 0.0 and round(length / spacing) + 1 >= _MIN_WINDOW:
            x, y, psi, c, r = _smooth(pts, spacing, smoothing_length)
        else:
            psi_in, c_in = _circle_tangents(pts[:, 0], pts[:, 1])
            s, x, y, psi, (c,) = _resample_arcs(pts[:, 0], pts[:, 1], psi_in, (c_in,), spacing)
            r = np.gradient(c, s)
        named: list[tuple[float, str]] = []
        if segment_breaks:
            along = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(raw, axis=0).T))))
            built = float(np.hypot(np.diff(x), np.diff(y)).sum())
            scale = built / float(along[-1])
            for index, label in segment_breaks:
                if not 0 <= index < len(raw):
                    raise PathError(f"segment {label!r} starts at point {index}, not on the path")
                named.append((float(along[index]) * scale, label))
        return cls(x, y, psi, c, r, datum=datum, extend=extend, name=name, named_segments=named)

    @classmethod
    def from_geodetic(
        cls,
        lat_deg: ArrayLike,
        lon_deg: ArrayLike,
        height_m: ArrayLike | None = None,
        *,
        datum: Datum | None = None,
        spacing: float = 0.1,
        smoothing_length: float = 4.0,
        extend: bool = False,
        name: str = "",
        segment_breaks: Sequence[tuple[int, str]] = (),
    ) -> Path:
        """A path through WGS84 points (degrees, optional ellipsoidal heights in m).

        The local frame's datum defaults to the first point.
        """
        try:
            lat = np.array(lat_deg, dtype=np.float64).ravel()
            lon = np.array(lon_deg, dtype=np.float64).ravel()
            h = (
                np.zeros_like(lat)
                if height_m is None
                else np.array(height_m, dtype=np.float64).ravel()
            )
        except (TypeError, ValueError) as err:
            raise PathError(f"geodetic path coordinates must be numbers: {err}") from err
        if not (len(lat) == len(lon) == len(h)) or len(lat) == 0:
            raise PathError("lat, lon and height must have the same non-zero length")
        if datum is None:
            datum = Datum(float(lat[0]), float(lon[0]), float(h[0]))
        if height_m is None:
            h = np.full_like(lat, datum.height_m)
        east, north, _ = geodetic_to_enu_array(lat, lon, h, datum)
        return cls.from_enu(
            np.column_stack((east, north)),
            datum=datum,
            spacing=spacing,
            smoothing_length=smoothing_length,
            extend=extend,
            name=name,
            segment_breaks=segment_breaks,
        )

    @classmethod
    def ab_line(
        cls,
        a_xy: ArrayLike,
        b_xy: ArrayLike,
        *,
        datum: Datum | None = None,
        spacing: float = 0.1,
        name: str = "",
    ) -> Path:
        """A straight line from A to B (ENU metres), extended past both ends."""
        try:
            pts = np.array([np.asarray(a_xy, dtype=np.float64), np.asarray(b_xy, dtype=np.float64)])
        except (TypeError, ValueError) as err:
            raise PathError(f"AB line points must be two (x, y) pairs: {err}") from err
        return cls.from_enu(
            pts, datum=datum, spacing=spacing, smoothing_length=0.0, extend=True, name=name
        )

    # ---- representation, pickling, immutability, names ---------------------------------------

    def __repr__(self) -> str:
        return (
            f"Path(name={self.name!r}, length={self.length:.2f} m, vertices={self._nseg + 1},"
            f" extend={self.extend})"
        )

    def __reduce__(self) -> tuple[Any, ...]:
        # Rebuilt from its vertices (the KD tree and tables are derived data).
        return (
            _rebuild,
            (
                self.x,
                self.y,
                self._psi,
                self.curvature,
                self.curvature_rate,
                self.datum,
                self.extend,
                self.name,
                self.named_segments,
            ),
        )

    def __setattr__(self, name: str, value: object) -> None:
        if hasattr(self, "_tree"):
            raise AttributeError(f"Path is immutable (cannot set {name!r})")
        object.__setattr__(self, name, value)

    def __delattr__(self, name: str) -> None:
        raise AttributeError(f"Path is immutable (cannot delete {name!r})")

    def segment_name_at(self, s: float) -> str | None:
        """The name of the segment at ``s`` (the last one past the end); None when the path
        names none there (before the first named segment, or an unnamed stretch)."""
        starts = self._named_s
        if not starts:
            return None
        i = bisect.bisect_right(starts, s) - 1
        return (self.named_segments[i][1] or None) if i >= 0 else None

    # ---- evaluation at s ---------------------------------------------------------------------

    def _segment_of(self, s: float) -> int:
        i = min(max(int(s * self._inv_h), 0), self._nseg - 1)
        sv = self.s
        while i > 0 and s < sv[i]:
            i -= 1
        while i < self._nseg - 1 and s >= sv[i + 1]:
            i += 1
        return i

    def _check_s(self, s: float) -> float:
        s = float(s)
        if not math.isfinite(s):
            raise PathError(f"s must be finite, got {s!r}")
        return s

    def point_at(self, s: float) -> tuple[float, float]:
        """Point (x, y) at abscissa s; clamped to the ends, or along the end tangent if extended."""
        s = self._check_s(s)
        if s <= 0.0 or s >= self.length:
            end = 0 if s <= 0.0 else self._nseg
            beyond = s - float(self.s[end]) if self.extend else 0.0
            psi = float(self._psi[end])
            return (
                float(self.x[end]) + beyond * math.cos(psi),
                float(self.y[end]) + beyond * math.sin(psi),
            )
        i = self._segment_of(s)
        mx, my, cx, cy, _half, k, _cosh, lam, s0 = self._tab[i, :9].tolist()
        t = s - s0
        tau = t - 0.5 * lam
        u = tau * _sinc1(k * tau)
        v = 0.5 * k * t * (t - lam) * _sinc1(0.5 * k * (t - lam)) * _sinc1(0.5 * k * t)
        return mx + u * cx - v * cy, my + u * cy + v * cx

    def _interp(self, s: float, value: int, rate: int, end_col: int) -> float:
        if s <= 0.0 or s >= self.length:
            if self.extend and end_col != 2 and (s < 0.0 or s > self.length):
                return 0.0
            return float(self._vert[0 if s <= 0.0 else self._nseg, end_col])
        i = self._segment_of(s)
        row = self._tab[i]
        return float(row[value] + (s - row[_S0]) / row[_LAM] * row[rate])

    def heading_at(self, s: float) -> float:
        """Path heading psi_p(s) (rad, in (-pi, pi]); clamped to the end headings."""
        return wrap_angle(self._interp(self._check_s(s), _PSI0, _DPSI, 2))

    def curvature_at(self, s: float) -> float:
        """c(s) (1/m); clamped at the ends, 0 beyond the ends of an extended path."""
        return self._interp(self._check_s(s), _C0, _DC, 3)

    def curvature_rate_at(self, s: float) -> float:
        """dc/ds at s (1/m^2); clamped at the ends, 0 beyond the ends of an extended path."""
        return self._interp(self._check_s(s), _R0, _DR, 4)

    # ---- projection: scalar kernels ----------------------------------------------------------

    def _foot(self, i: int, qx: float, qy: float) -> tuple[int, float, float]:
        """Foot of (qx, qy) on arc i: (-1 before its start | 0 on it | 1 after its end,
        arc length t from its start, signed lateral distance to the arc's circle)."""
        mx, my, cx, cy, half, k, cosh, lam = self._tab[i, :8].tolist()
        dx = qx - mx
        dy = qy - my
        u = dx * cx + dy * cy
        v = dy * cx - dx * cy
        den = cosh - k * v
        lateral = (k * (half * half - u * u - v * v) + 2.0 * v * cosh) / (
            1.0 + math.hypot(k * u, den)
        )
        t = (math.atan2(k * u, den) / k if k != 0.0 else u) + 0.5 * lam
        flag = -1 if t < 0.0 else (1 if t > lam else 0)
        return flag, t, lateral

    def _descend(
        self, i: int, qx: float, qy: float, s_lo: float, s_hi: float
    ) -> tuple[int, int, float, float] | None:
        """Walk from segment i down the distance to a local minimum inside [s_lo, s_hi].

        Returns (kind, segment, t, lateral) or None if the walk would leave the window.
        """
        flag, t, lat = self._foot(i, qx, qy)
        if flag == 0:
            return _INTERIOR, i, t, lat
        step = flag
        sv = self.s
        while True:
            j = i + step
            if j < 0:
                return _START, 0, 0.0, 0.0
            if j >= self._nseg:
                return _END, self._nseg - 1, 0.0, 0.0
            if (step > 0 and sv[j] > s_hi) or (step < 0 and sv[j + 1] < s_lo):
                return None
            flag, t, lat = self._foot(j, qx, qy)
            if flag == 0:
                return _INTERIOR, j, t, lat
            if flag == -step:
                return _VERTEX, max(i, j), 0.0, 0.0
            i = j

    def _window(
        self,
        qx: float,
        qy: float,
        s_lo: float,
        s_hi: float,
        heading: float | None,
        weight: float,
    ) -> tuple[int, int, float, float]:
        """Best point of the segments overlapping [s_lo, s_hi] (vectorised): closest, or with
        a heading the lowest d + weight (1 - cos theta~). Used when the walk would leave its
        window or ends more than halfway to the centre of curvature, where the nearest point
        is ill-defined."""
        lo = int(np.searchsorted(self.s, s_lo, side="right")) - 1
        hi = int(np.searchsorted(self.s, s_hi, side="left"))
        lo = min(max(lo, 0), self._nseg - 1)
        hi = min(max(hi, lo + 1), self._nseg)
        rows = self._tab[lo:hi]
        flag, t, lat = _foot_vec(rows, qx, qy)
        ex = rows[:, _MX] - rows[:, _HALF] * rows[:, _CX]
        ey = rows[:, _MY] - rows[:, _HALF] * rows[:, _CY]
        d_start = np.hypot(qx - ex, qy - ey)
        d_end = np.hypot(qx - (2.0 * rows[:, _MX] - ex), qy - (2.0 * rows[:, _MY] - ey))
        dist = np.where(flag == 0, np.abs(lat), np.where(flag < 0, d_start, d_end))
        if heading is not None:
            frac = np.clip(t / rows[:, _LAM], 0.0, 1.0)
            psi = rows[:, _PSI0] + frac * rows[:, _DPSI]
            dist = dist + weight * (1.0 - np.cos(heading - psi))
        j = int(np.argmin(dist))
        seg = lo + j
        if flag[j] == 0:
            return _INTERIOR, seg, float(t[j]), float(lat[j])
        vertex = seg if flag[j] < 0 else seg + 1
        if vertex == 0:
            return _START, 0, 0.0, 0.0
        if vertex == self._nseg:
            return _END, self._nseg - 1, 0.0, 0.0
        return _VERTEX, vertex, 0.0, 0.0

    def _resolve(
        self, kind: int, seg: int, t: float, lat: float, qx: float, qy: float
    ) -> tuple[float, float, float, MatchStatus, float, float, float, int]:
        """(distance, s, lateral, status, unwrapped heading, curvature, rate, segment)."""
        if kind == _INTERIOR:
            row = self._tab[seg].tolist()
            frac = t / row[_LAM]
            return (
                abs(lat),
                row[_S0] + t,
                lat,
                MatchStatus.ON_PATH,
                row[_PSI0] + frac * row[_DPSI],
                row[_C0] + frac * row[_DC],
                row[_R0] + frac * row[_DR],
                seg,
            )
        v = seg if kind == _VERTEX else (0 if kind == _START else self._nseg)
        vx, vy, psi, c, r, sv = self._vert[v].tolist()
        tx = math.cos(psi)
        ty = math.sin(psi)
        dx = qx - vx
        dy = qy - vy
        along = tx * dx + ty * dy
        cross = tx * dy - ty * dx
        dist = math.hypot(dx, dy)
        seg_out = min(v, self._nseg - 1)
        if (kind == _START and along < 0.0) or (kind == _END and along > 0.0):
            if self.extend:
                return abs(cross), sv + along, cross, MatchStatus.ON_PATH, psi, 0.0, 0.0, seg_out
            status = MatchStatus.BEFORE_START if kind == _START else MatchStatus.AFTER_END
            return dist, sv, cross, status, psi, c, r, seg_out
        return dist, sv, math.copysign(dist, cross), MatchStatus.ON_PATH, psi, c, r, seg_out

    @staticmethod
    def _match(
        resolved: tuple[float, float, float, MatchStatus, float, float, float, int],
        heading: float | None,
        relocalised: bool,
    ) -> PathMatch:
        _dist, s, lat, status, psi, c, r, seg = resolved
        return PathMatch(
            s=s,
            lateral=lat,
            angular=None if heading is None else wrap_angle(heading - psi),
            heading=wrap_angle(psi),
            curvature=c,
            curvature_rate=r,
            status=status,
            index=seg,
            relocalised=relocalised,
        )

    # ---- projection: global search ----------------------------------------------------------

    def nearest(
        self, x: float, y: float, heading: float | None = None, *, max_distance: float
    ) -> PathMatch | None:
        """Stateless global projection (see the module docstring); None if nothing is within
        max_distance. With a heading, prefer the branch whose direction agrees with it."""
        qx, qy, hd = _check_query(x, y, heading)
        max_distance = _positive(max_distance, "max_distance")
        best = self._nearest(qx, qy, hd, max_distance)
        if best is None:
            return None
        return self._match(best, hd, True)

    def _nearest(
        self, qx: float, qy: float, heading: float | None, max_distance: float
    ) -> tuple[float, float, float, MatchStatus, float, float, float, int] | None:
        cands: list[tuple[float, float, float, MatchStatus, float, float, float, int]] = []
        weight = _HEADING_WEIGHT * max_distance
        if self.extend:
            for kind in (_START, _END):
                res = self._resolve(kind, 0, 0.0, 0.0, qx, qy)
                if res[3] is MatchStatus.ON_PATH and res[0] <= max_distance:
                    cands.append(res)
        idx = self._tree.query_ball_point((qx, qy), max_distance + self._reach)
        if len(idx):
            vid = np.asarray(idx, dtype=np.intp)
            segs = np.unique(np.concatenate((vid - 1, vid)))
            segs = segs[(segs >= 0) & (segs < self._nseg)]
            rows = self._tab[segs]
            flag, t, lat = _foot_vec(rows, qx, qy)
            inside = (flag == 0) & (np.abs(lat) <= max_distance)
            if inside.any():
                r_in = rows[inside]
                t_in = t[inside]
                d_in = np.abs(lat[inside])
                if heading is None:
                    cost = d_in
                else:
                    psi = r_in[:, _PSI0] + t_in / r_in[:, _LAM] * r_in[:, _DPSI]
                    cost = d_in + weight * (1.0 - np.cos(heading - psi))
                j = int(np.argmin(cost))
                seg_j = int(segs[inside][j])
                cands.append(
                    self._resolve(_INTERIOR, seg_j, float(t_in[j]), float(lat[inside][j]), qx, qy)
                )
            # Vertex minima: a segment says "before my start" while its predecessor says
            # "after my end" (outer side of a corner); path ends.
            before = np.flatnonzero(flag == -1)
            pos = np.searchsorted(segs, segs[before] - 1)
            pos_ok = np.minimum(pos, len(segs) - 1)
            wedge = (segs[pos_ok] == segs[before] - 1) & (flag[pos_ok] == 1)
            for seg_b in segs[before[wedge | (segs[before] == 0)]].tolist():
                kind = _START if seg_b == 0 else _VERTEX
                cands.append(self._resolve(kind, seg_b, 0.0, 0.0, qx, qy))
            if segs[-1] == self._nseg - 1 and flag[-1] == 1:
                cands.append(self._resolve(_END, self._nseg - 1, 0.0, 0.0, qx, qy))
        best = None
        best_cost = math.inf
        for cand in cands:
            if cand[0] > max_distance:
                continue
            cost = cand[0]
            if heading is not None:
                cost += weight * (1.0 - math.cos(heading - cand[4]))
            if cost < best_cost:
                best, best_cost = cand, cost
        return best


def _rebuild(
    x: FloatArray,
    y: FloatArray,
    psi: FloatArray,
    curvature: FloatArray,
    rate: FloatArray,
    datum: Datum | None,
    extend: bool,
    name: str,
    named_segments: tuple[tuple[float, str], ...] = (),
) -> Path:
    return Path(
        x,
        y,
        psi,
        curvature,
        rate,
        datum=datum,
        extend=extend,
        name=name,
        named_segments=named_segments,
    )


def _foot_vec(
    rows: FloatArray, qx: float, qy: float
) -> tuple[NDArray[np.int8], FloatArray, FloatArray]:
    """Vectorised :meth:`Path._foot` over table rows (identical arithmetic)."""
    dx = qx - rows[:, _MX]
    dy = qy - rows[:, _MY]
    cx = rows[:, _CX]
    cy = rows[:, _CY]
    half = rows[:, _HALF]
    k = rows[:, _K]
    cosh = rows[:, _COSH]
    lam = rows[:, _LAM]
    u = dx * cx + dy * cy
    v = dy * cx - dx * cy
    den = cosh - k * v
    lateral = (k * (half * half - u * u - v * v) + 2.0 * v * cosh) / (1.0 + np.hypot(k * u, den))
    straight = k == 0.0
    k_safe = np.where(straight, 1.0, k)
    t = np.where(straight, u, np.arctan2(k * u, den) / k_safe) + 0.5 * lam
    flag = np.zeros(len(rows), dtype=np.int8)
    flag[t < 0.0] = -1
    flag[t > lam] = 1
    return flag, t, lateral


def _check_query(x: float, y: float, heading: float | None) -> tuple[float, float, float | None]:
    qx = float(x)
    qy = float(y)
    if not (math.isfinite(qx) and math.isfinite(qy)):
        raise PathError(f"query point must be finite, got ({x!r}, {y!r})")
    if heading is None:
        return qx, qy, None
    hd = float(heading)
    if not math.isfinite(hd):
        raise PathError(f"query heading must be finite, got {heading!r}")
    return qx, qy, hd


# --------------------------------------------------------------------------------------------
# Tracker


class PathTracker:
    """Follows a moving point along a path with an amortised O(1) local search (sans-IO)."""

    __slots__ = ("_capture", "_last", "_margin", "_qx", "_qy", "path")

    def __init__(
        self, path: Path, *, capture_distance: float = 5.0, search_margin: float = 1.0
    ) -> None:
        self.path: Final = path
        self._capture = _positive(capture_distance, "capture_distance")
        self._margin = _positive(search_margin, "search_margin", allow_zero=True)
        self._last: PathMatch | None = None
        self._qx = 0.0
        self._qy = 0.0

    @property
    def last(self) -> PathMatch | None:
        """The previous successful match, None before the first or after a loss."""
        return self._last

    def reset(self) -> None:
        """Forget the previous match: the next projection is a global search."""
        self._last = None

    def project(self, x: float, y: float, heading: float | None = None) -> PathMatch | None:
        """Project (x, y) (ENU m) with an optional heading (yaw, rad); None when nothing is
        within capture_distance (the tracker then relocalises on the next call)."""
        qx, qy, hd = _check_query(x, y, heading)
        path = self.path
        last = self._last
        match: PathMatch | None = None
        if last is not None:
            reach = self._margin + math.hypot(qx - self._qx, qy - self._qy)
            s_lo = last.s - reach
            s_hi = last.s + reach
            found = path._descend(last.index, qx, qy, s_lo, s_hi)
            res = None if found is None else path._resolve(*found, qx, qy)
            if res is None or res[5] * res[2] > _ILL_POSED:
                found = path._window(qx, qy, s_lo, s_hi, hd, self._capture)
                res = path._resolve(*found, qx, qy)
            if res[0] <= self._capture:
                match = path._match(res, hd, False)
        if match is None:
            best = path._nearest(qx, qy, hd, self._capture)
            match = None if best is None else path._match(best, hd, True)
        self._last = match
        self._qx = qx
        self._qy = qy
        return match
