"""Tests for implementd.core.path: analytic exactness, smoothing accuracy on noisy tracks, tracker
continuity on self-parallel and self-crossing paths, ends and validation (file formats:
test_formats_paths.py)."""

from __future__ import annotations

import math
from pathlib import Path as FsPath

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from implementd.core.angles import wrap_angle
from implementd.core.path import MatchStatus, Path, PathMatch, PathTracker
from implementd.errors import PathError
from implementd.io.files import load_path

DATA = FsPath(__file__).parent / "data" / "paths"
FloatArray = np.ndarray


# ---- helpers --------------------------------------------------------------------------------


def rotate(points: FloatArray, angle: float, shift: tuple[float, float]) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    out: FloatArray = points @ rot.T + np.asarray(shift)
    return out


def left_offset(path: Path, s: float, d: float) -> tuple[float, float]:
    """The point d metres left of the path at abscissa s."""
    x, y = path.point_at(s)
    psi = path.heading_at(s)
    return x - d * math.sin(psi), y + d * math.cos(psi)


def boustrophedon(n_passes: int = 4, length: float = 30.0, gap: float = 3.0) -> FloatArray:
    """Back-and-forth passes gap metres apart joined by semicircular U-turns (0.05 m steps)."""
    pts: list[tuple[float, float]] = []
    r = gap / 2.0
    for k in range(n_passes):
        y0 = k * gap
        xs = np.arange(0.0, length, 0.05)
        row = xs if k % 2 == 0 else length - xs
        pts.extend((float(x), y0) for x in row)
        if k < n_passes - 1:
            # U-turn: left (CCW) after an eastward pass, right (CW) after a westward one.
            cx = length if k % 2 == 0 else 0.0
            a = np.arange(0.0, math.pi, 0.05 / r)
            if k % 2 == 0:
                pts.extend((cx + r * math.sin(t), y0 + r - r * math.cos(t)) for t in a)
            else:
                pts.extend((cx - r * math.sin(t), y0 + r - r * math.cos(t)) for t in a)
    return np.array(pts)


def figure_eight(a: float = 20.0) -> FloatArray:
    """Lemniscate of Gerono x = a sin t, y = a sin t cos t; crosses itself at the origin
    (t = 0 heading 45 degrees, t = pi heading 135 degrees)."""
    t = np.linspace(-math.pi / 2 + 0.3, 3 * math.pi / 2 - 0.3, 4000)
    return np.column_stack((a * np.sin(t), a * np.sin(t) * np.cos(t)))


def drive(
    path: Path, offset: float, step: float, noise: float, seed: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Points offset metres left of the path every step metres, with Gaussian noise."""
    rng = np.random.default_rng(seed)
    s_true = np.arange(0.5, path.length - 0.5, step)
    pts = np.array([left_offset(path, s, offset) for s in s_true])
    pts += rng.normal(0.0, noise, pts.shape)
    headings = np.array([path.heading_at(s) for s in s_true])
    return s_true, pts, headings


# ---- analytic paths: exactness --------------------------------------------------------------

radii = st.floats(3.0, 50.0)
angles = st.floats(-math.pi, math.pi)
centres = st.floats(-1000.0, 1000.0)


@settings(max_examples=40, deadline=None)
@given(
    radius=radii,
    centre_x=centres,
    centre_y=centres,
    start=angles,
    span=st.floats(0.8, 5.5),
    ccw=st.booleans(),
    frac=st.floats(0.05, 0.95),
    offset_frac=st.floats(-0.45, 0.45),
    heading_error=angles,
)
def test_circle_projection_is_exact(
    radius: float,
    centre_x: float,
    centre_y: float,
    start: float,
    span: float,
    ccw: bool,
    frac: float,
    offset_frac: float,
    heading_error: float,
) -> None:
    sense = 1.0 if ccw else -1.0
    n_in = max(12, int(span * radius / 0.7))  # input spacing unrelated to the path spacing
    theta = start + sense * np.linspace(0.0, span, n_in)
    pts = np.column_stack((centre_x + radius * np.cos(theta), centre_y + radius * np.sin(theta)))
    path = Path.from_enu(pts, smoothing_length=0.0)
    assert path.length == pytest.approx(radius * span, rel=1e-12)
    assert np.allclose(path.curvature, sense / radius, atol=1e-9)
    s = frac * radius * span
    offset = offset_frac * min(radius, 9.0)  # left of travel; within max_distance
    a = start + sense * s / radius
    # Left of travel is toward the centre on a CCW circle, away from it on a CW one.
    rr = radius - sense * offset
    q = (centre_x + rr * math.cos(a), centre_y + rr * math.sin(a))
    psi_p = wrap_angle(a + sense * math.pi / 2)
    heading = wrap_angle(psi_p + heading_error)
    # Globally, a heading error beyond 90 degrees would (by design) prefer another candidate,
    # such as an end of the arc within max_distance: give the heading only when it agrees.
    agrees = abs(heading_error) < 1.4
    match = path.nearest(q[0], q[1], heading if agrees else None, max_distance=5.0)
    assert match is not None
    assert match.lateral == pytest.approx(offset, abs=1e-9)
    assert match.s == pytest.approx(s, abs=1e-8)
    assert wrap_angle(match.heading - psi_p) == pytest.approx(0.0, abs=1e-9)
    if agrees:
        assert match.angular is not None
        assert wrap_angle(match.angular - heading_error) == pytest.approx(0.0, abs=1e-9)
    assert match.curvature == pytest.approx(sense / radius, abs=1e-9)
    assert match.status is MatchStatus.ON_PATH
    # The tracker's scalar kernel agrees with the vectorised global search, and locally the
    # heading never moves the foot point, whatever theta~.
    tracker = PathTracker(path)
    first = tracker.project(*q)
    second = tracker.project(*q, heading)
    assert first is not None
    assert second is not None
    assert first.relocalised
    assert not second.relocalised
    assert second.s == pytest.approx(match.s, abs=1e-9)
    assert second.lateral == pytest.approx(match.lateral, abs=1e-12)
    assert second.angular is not None
    assert wrap_angle(second.angular - heading_error) == pytest.approx(0.0, abs=1e-9)
    x, y = path.point_at(s)
    assert math.hypot(x - centre_x, y - centre_y) == pytest.approx(radius, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    angle=angles,
    x0=centres,
    y0=centres,
    length=st.floats(2.0, 300.0),
    frac=st.floats(0.0, 1.0),
    offset=st.floats(-4.9, 4.9),
    heading_error=angles,
)
def test_straight_projection_is_exact(
    angle: float,
    x0: float,
    y0: float,
    length: float,
    frac: float,
    offset: float,
    heading_error: float,
) -> None:
    ux, uy = math.cos(angle), math.sin(angle)
    pts = np.array([(x0, y0), (x0 + length * ux / 3, y0 + length * uy / 3)])
    pts = np.vstack((pts, [(x0 + length * ux, y0 + length * uy)]))
    path = Path.from_enu(pts, smoothing_length=0.0)
    s = frac * length
    q = (x0 + s * ux - offset * uy, y0 + s * uy + offset * ux)
    match = path.nearest(q[0], q[1], wrap_angle(angle + heading_error), max_distance=5.0)
    assert match is not None
    assert match.lateral == pytest.approx(offset, abs=1e-9)
    assert match.s == pytest.approx(s, abs=1e-9)
    assert match.angular is not None
    assert wrap_angle(match.angular - heading_error) == pytest.approx(0.0, abs=1e-9)
    assert abs(match.curvature) < 1e-12
    assert abs(match.curvature_rate) < 1e-12


def test_clothoid_curvature_and_rate_without_smoothing() -> None:
    # Clothoid c(s) = s / A^2, sampled analytically every 0.05 m (Fresnel by quadrature).
    a2 = 400.0
    s = np.linspace(0.0, 30.0, 601)
    psi = s**2 / (2 * a2)
    ds = s[1] - s[0]
    x = np.concatenate(([0.0], np.cumsum(ds * np.cos(0.5 * (psi[1:] + psi[:-1])))))
    y = np.concatenate(([0.0], np.cumsum(ds * np.sin(0.5 * (psi[1:] + psi[:-1])))))
    path = Path.from_enu(np.column_stack((x, y)), smoothing_length=0.0)
    inner = (path.s > 1.0) & (path.s < path.length - 1.0)
    assert np.abs(path.curvature[inner] - path.s[inner] / a2).max() < 2e-4
    assert np.abs(path.curvature_rate[inner] - 1.0 / a2).max() < 1e-4
    # curvature_ahead for a controller preview is just the Path method at s + d.
    m = path.nearest(*left_offset(path, 10.0, 0.3), max_distance=2.0)
    assert m is not None
    assert path.curvature_at(m.s + 2.0) == pytest.approx((m.s + 2.0) / a2, abs=2e-4)


# ---- invariance -----------------------------------------------------------------------------

_NOISY = np.random.default_rng(11)
_BASE_T = np.linspace(0.0, 40.0, 400)
_BASE = np.column_stack((_BASE_T, 3.0 * np.sin(_BASE_T / 6.0))) + _NOISY.normal(0, 0.02, (400, 2))
_BASE_PATH = Path.from_enu(_BASE)


@settings(max_examples=25, deadline=None)
@given(
    angle=angles,
    dx=centres,
    dy=centres,
    s=st.floats(2.0, 38.0),
    offset=st.floats(-2.0, 2.0),
    heading_error=st.floats(-1.0, 1.0),
)
def test_lateral_and_angular_invariant_under_rigid_motion(
    angle: float, dx: float, dy: float, s: float, offset: float, heading_error: float
) -> None:
    q = left_offset(_BASE_PATH, s, offset)
    heading = _BASE_PATH.heading_at(s) + heading_error
    ref = _BASE_PATH.nearest(q[0], q[1], heading, max_distance=5.0)
    moved = Path.from_enu(rotate(_BASE, angle, (dx, dy)))
    (qm,) = rotate(np.array([q]), angle, (dx, dy))
    got = moved.nearest(float(qm[0]), float(qm[1]), heading + angle, max_distance=5.0)
    assert ref is not None
    assert got is not None
    assert ref.lateral == pytest.approx(offset, abs=1e-6)
    assert got.lateral == pytest.approx(ref.lateral, abs=1e-6)
    assert got.s == pytest.approx(ref.s, abs=1e-6)
    assert got.angular is not None
    assert ref.angular is not None
    assert got.angular == pytest.approx(ref.angular, abs=1e-6)
    assert got.curvature == pytest.approx(ref.curvature, abs=1e-6)


# ---- smoothing accuracy on noisy GNSS-like tracks --------------------------------------------


def _noisy(points: FloatArray, seed: int) -> FloatArray:
    noisy: FloatArray = points + np.random.default_rng(seed).normal(0.0, 0.02, points.shape)
    return noisy


def _raw_fd_curvature(points: FloatArray, spacing: float = 0.1) -> FloatArray:
    """What a naive implementation would do: resample, then finite differences."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    u = np.linspace(0.0, s[-1], round(s[-1] / spacing) + 1)
    x = np.interp(u, s, points[:, 0])
    y = np.interp(u, s, points[:, 1])
    x1, y1 = np.gradient(x, u), np.gradient(y, u)
    x2, y2 = np.gradient(x1, u), np.gradient(y1, u)
    out: FloatArray = (x1 * y2 - y1 * x2) / (x1**2 + y1**2) ** 1.5
    return out


def test_noisy_circle_curvature() -> None:
    # 10 m radius, a fix every 7.5 cm (10 Hz at 0.75 m/s), 2 cm Gaussian noise.
    radius = 10.0
    theta = np.arange(0.0, 1.8 * math.pi, 0.075 / radius)
    truth = np.column_stack((radius * np.cos(theta), radius * np.sin(theta)))
    noisy = _noisy(truth, 3)
    path = Path.from_enu(noisy)
    err = path.curvature - 1.0 / radius
    rms = float(np.sqrt(np.mean(err**2)))
    worst = float(np.abs(err).max())
    # Measured: RMS 0.0058 1/m (6 % of c), max 0.018 1/m (at the ends).
    assert rms < 0.009
    assert worst < 0.03
    raw = _raw_fd_curvature(noisy) - 1.0 / radius
    raw_rms = float(np.sqrt(np.mean(raw**2)))
    # Measured: a raw finite difference is off by 1.3 1/m RMS, 13 times the curvature itself.
    assert raw_rms > 50 * rms
    # Geometry: the stored path stays on the circle and s is its arc length, although noise
    # makes the raw polyline about 7 % longer.
    assert np.abs(np.hypot(path.x, path.y) - radius).max() < 0.03
    raw_length = float(np.hypot(*np.diff(noisy, axis=0).T).sum())
    assert raw_length > 1.05 * radius * theta[-1]
    assert path.length == pytest.approx(radius * theta[-1], rel=0.005)
    assert np.abs(np.diff(path.s) - path.spacing).max() < 1e-6
    assert np.abs(path.curvature_rate).max() < 0.01


def test_noisy_sine_curvature_and_rate() -> None:
    amp, k = 2.0, 2 * math.pi / 30.0
    x = np.arange(0.0, 90.0, 0.0675)  # ~7.5 cm along the curve
    truth = np.column_stack((x, amp * np.sin(k * x)))
    path = Path.from_enu(_noisy(truth, 5))

    # Reference curvature and dc/ds of the exact sine as a function of x.
    xf = np.linspace(-1.0, 91.0, 100001)
    slope = amp * k * np.cos(k * xf)
    c_ref = -amp * k * k * np.sin(k * xf) / (1 + slope**2) ** 1.5
    s_ref = np.concatenate(([0.0], np.cumsum(np.hypot(np.diff(xf), np.diff(amp * np.sin(k * xf))))))
    r_ref = np.gradient(c_ref, s_ref)
    err_c = path.curvature - np.interp(path.x, xf, c_ref)
    err_r = path.curvature_rate - np.interp(path.x, xf, r_ref)
    # Measured (max |c| 0.088 1/m, max |dc/ds| 0.014 1/m^2): curvature RMS 0.0077, max 0.033;
    # dc/ds RMS 0.0029, max 0.011.
    assert np.sqrt(np.mean(err_c**2)) < 0.012
    assert np.abs(err_c).max() < 0.05
    assert np.sqrt(np.mean(err_r**2)) < 0.005
    assert np.abs(err_r).max() < 0.02
    raw = _raw_fd_curvature(_noisy(truth, 5))
    raw_err = raw - np.interp(np.linspace(0, 90, len(raw)), xf, c_ref)
    assert np.sqrt(np.mean(raw_err**2)) > 0.5


def test_smoothing_preserves_straight_lines_and_rounds_corners() -> None:
    line = Path.from_enu([(0.0, 0.0), (17.0, 0.0), (50.0, 0.0)])
    assert np.abs(line.y).max() < 1e-9
    assert np.abs(line.curvature).max() < 1e-9
    corner = Path.from_enu([(0.0, 0.0), (30.0, 0.0), (30.0, 30.0)])
    # A 90 degree corner becomes a left turn confined to about one smoothing length around it.
    assert corner.max_abs_curvature > 0.3
    far = np.hypot(corner.x - 30.0, corner.y) > 4.0
    assert np.abs(corner.curvature[far]).max() < 1e-6
    assert corner.curvature.min() > -0.2  # no wrong-way wiggle worth mentioning


# ---- tracker: continuity on paths that run parallel to or cross themselves ------------------


def _assert_continuous(s_true: FloatArray, s_est: FloatArray, step: float) -> None:
    ds = np.diff(s_est)
    assert ds.min() > 0.0, "s went backwards"
    assert ds.max() < 2.5 * step, "s jumped"
    assert np.abs(s_est - s_true).max() < 0.15


def test_tracker_never_jumps_between_parallel_passes() -> None:
    path = Path.from_enu(boustrophedon(), smoothing_length=1.0)
    s_true, pts, headings = drive(path, offset=0.5, step=0.2, noise=0.02, seed=1)
    tracker = PathTracker(path)
    matches = [
        tracker.project(float(x), float(y), float(h))
        for (x, y), h in zip(pts, headings, strict=True)
    ]
    assert all(m is not None for m in matches)
    s_est = np.array([m.s for m in matches if m is not None])
    lat = np.array([m.lateral for m in matches if m is not None])
    _assert_continuous(s_true, s_est, 0.2)
    assert np.abs(lat - 0.5).max() < 0.1
    assert sum(m.relocalised for m in matches if m is not None) == 1


def test_tracker_holds_its_pass_where_a_global_search_would_not() -> None:
    # 1.4 m left of each pass is 1.6 m from the neighbouring pass (driven the other way): with
    # noise the plain nearest point sometimes belongs to the wrong pass; the tracker never does.
    path = Path.from_enu(boustrophedon(), smoothing_length=1.0)
    s_true, pts, headings = drive(path, offset=1.4, step=0.2, noise=0.1, seed=2)
    tracker = PathTracker(path)
    s_est = []
    wrong_global = 0
    wrong_with_heading = 0
    wrong_way = 0
    for (x, y), h, s in zip(pts, headings, s_true, strict=True):
        m = tracker.project(float(x), float(y), float(h))
        assert m is not None
        s_est.append(m.s)
        g = path.nearest(float(x), float(y), max_distance=5.0)
        assert g is not None
        wrong_global += abs(g.s - s) > 2.0
        gh = path.nearest(float(x), float(y), float(h), max_distance=5.0)
        assert gh is not None
        # 1.4 m inside a 1.5 m radius U-turn is next to its centre, where the point being
        # driven is not even a local minimum of the distance: count the passes only.
        if 2.0 < path.point_at(s)[0] < 28.0:
            wrong_way += math.cos(gh.heading - h) < 0.0
            wrong_with_heading += abs(gh.s - s) > 2.0
    assert wrong_global > 10  # the hazard is real
    assert wrong_with_heading == 0  # heading preference: the pass driven the other way loses
    assert wrong_way == 0
    err = np.abs(np.array(s_est) - s_true)
    posed = np.array([2.0 < path.point_at(s)[0] < 28.0 for s in s_true])
    assert err[posed].max() < 0.6
    # Near a U-turn's centre the foot swings round the turn, but never onto another pass
    # (which would be 30 m or more away in s).
    assert err.max() < 5.0


def test_tracker_follows_figure_eight_through_the_crossing() -> None:
    path = Path.from_enu(figure_eight())
    s_true, pts, headings = drive(path, offset=0.5, step=0.2, noise=0.02, seed=3)
    tracker = PathTracker(path)
    s_est = []
    for (x, y), h in zip(pts, headings, strict=True):
        m = tracker.project(float(x), float(y), float(h))
        assert m is not None
        s_est.append(m.s)
    _assert_continuous(s_true, np.array(s_est), 0.2)
    # At the crossing itself the heading picks the branch being driven.
    grid = np.arange(0.0, path.length, 0.01)
    dist = np.array([math.hypot(*path.point_at(s)) for s in grid])
    near = grid[dist < 0.05]
    clusters = np.split(near, np.flatnonzero(np.diff(near) > 1.0) + 1)
    assert len(clusters) == 2
    for cluster in clusters:
        s_c = float(cluster[np.argmin([math.hypot(*path.point_at(s)) for s in cluster])])
        match = path.nearest(0.0, 0.0, path.heading_at(s_c), max_distance=5.0)
        assert match is not None
        assert match.s == pytest.approx(s_c, abs=0.2)


def test_heading_never_moves_the_foot_of_a_well_posed_projection() -> None:
    # A vehicle standing on a curve facing the wrong way keeps its perpendicular projection.
    theta = np.linspace(0.0, 4.0, 200)
    path = Path.from_enu(
        np.column_stack((10 * np.cos(theta), 10 * np.sin(theta))), smoothing_length=0
    )
    q = left_offset(path, 20.0, 0.5)
    reverse = wrap_angle(path.heading_at(20.0) + math.pi)
    tracker = PathTracker(path)
    for _ in range(50):
        m = tracker.project(*q, reverse)
        assert m is not None
        assert m.s == pytest.approx(20.0, abs=1e-9)
        assert m.lateral == pytest.approx(0.5, abs=1e-9)
        assert m.angular is not None
        assert abs(m.angular) == pytest.approx(math.pi, abs=1e-9)


def test_tracker_loses_and_relocalises() -> None:
    path = Path.from_enu([(0.0, 0.0), (50.0, 0.0)])
    tracker = PathTracker(path, capture_distance=2.0)
    first = tracker.project(10.0, 0.5)
    assert first is not None
    assert first.relocalised
    nxt = tracker.project(10.1, 0.5)
    assert nxt is not None
    assert not nxt.relocalised
    assert tracker.project(10.2, 3.0) is None
    assert tracker.last is None
    again = tracker.project(10.3, 1.0)
    assert again is not None
    assert again.relocalised
    assert again.s == pytest.approx(10.3)
    # A jump along the path (GNSS outage) widens the window by the distance moved.
    jumped = tracker.project(40.0, 0.2)
    assert jumped is not None
    assert not jumped.relocalised
    assert jumped.s == pytest.approx(40.0)
    tracker.reset()
    assert tracker.last is None


def test_tracker_cost_does_not_depend_on_path_length(monkeypatch: pytest.MonkeyPatch) -> None:
    # The same number of segment evaluations per step on a 50 m and a 5 km path (amortised O(1)),
    # up to a rounding-level difference: the two paths are resampled to slightly different vertex
    # positions, so a step can land on the other side of a vertex (seen: 3065 vs 3066 calls).
    original = Path._foot
    count = [0]

    def counting(self: Path, i: int, qx: float, qy: float) -> tuple[int, float, float]:
        count[0] += 1
        return original(self, i, qx, qy)

    monkeypatch.setattr(Path, "_foot", counting)
    xs = np.arange(5.0, 45.0, 0.015)
    calls = {}
    for length in (50.0, 5000.0):
        tracker = PathTracker(Path.from_enu([(0.0, 0.0), (length, 0.0)]))
        tracker.project(float(xs[0]), 0.3)
        count[0] = 0
        for x in xs[1:]:
            tracker.project(float(x), 0.3)
        calls[length] = count[0]
    assert abs(calls[5000.0] - calls[50.0]) <= 0.001 * calls[50.0]
    assert calls[50.0] < 3 * len(xs)


# ---- ends -----------------------------------------------------------------------------------


def test_open_path_ends_are_reported_not_extrapolated() -> None:
    path = Path.from_enu([(0.0, 0.0), (20.0, 0.0)], smoothing_length=0.0)
    before = path.nearest(-1.5, 0.7, 0.1, max_distance=5.0)
    assert before is not None
    assert before.status is MatchStatus.BEFORE_START
    assert before.s == 0.0
    assert before.lateral == pytest.approx(0.7)
    after = path.nearest(22.0, -0.4, None, max_distance=5.0)
    assert after is not None
    assert after.status is MatchStatus.AFTER_END
    assert after.s == pytest.approx(20.0)
    assert after.lateral == pytest.approx(-0.4)
    # Distance to the end point, not to the tangent line, decides capture.
    assert path.nearest(-4.5, 0.0, max_distance=4.0) is None
    tracker = PathTracker(path)
    states = [tracker.project(x, 0.2) for x in (18.0, 19.9, 20.3, 21.0)]
    assert [m.status for m in states if m is not None] == [
        MatchStatus.ON_PATH,
        MatchStatus.ON_PATH,
        MatchStatus.AFTER_END,
        MatchStatus.AFTER_END,
    ]
    assert path.point_at(25.0) == pytest.approx((20.0, 0.0))
    assert path.point_at(-3.0) == pytest.approx((0.0, 0.0))


def test_ab_line_extends_past_both_ends() -> None:
    path = Path.ab_line((0.0, 0.0), (30.0, 40.0))
    assert path.extend
    assert path.length == pytest.approx(50.0)
    ux, uy = 0.6, 0.8
    for s, d in ((-12.0, 1.0), (25.0, -2.0), (71.0, 0.5)):
        q = (s * ux - d * uy, s * uy + d * ux)
        m = path.nearest(*q, math.atan2(uy, ux), max_distance=3.0)
        assert m is not None
        assert m.status is MatchStatus.ON_PATH
        assert m.s == pytest.approx(s, abs=1e-9)
        assert m.lateral == pytest.approx(d, abs=1e-9)
        assert m.angular == pytest.approx(0.0, abs=1e-12)
    assert path.point_at(-10.0) == pytest.approx((-6.0, -8.0))
    assert path.point_at(60.0) == pytest.approx((36.0, 48.0))
    # The tracker follows the extension far past the end and back.
    tracker = PathTracker(path)
    for s in np.arange(40.0, 90.0, 0.5):
        m = tracker.project(s * ux, s * uy)
        assert m is not None
        assert m.s == pytest.approx(s, abs=1e-9)
    m = tracker.project(10 * ux, 10 * uy)
    assert m is not None
    assert m.s == pytest.approx(10.0, abs=1e-9)


def test_curved_extended_path_has_zero_curvature_beyond_ends() -> None:
    theta = np.linspace(0.0, 1.0, 40)
    pts = np.column_stack((10 * np.cos(theta), 10 * np.sin(theta)))
    path = Path.from_enu(pts, smoothing_length=0.0, extend=True)
    assert path.curvature_at(path.length / 2) == pytest.approx(0.1, abs=1e-9)
    assert path.curvature_at(-1.0) == 0.0
    assert path.curvature_at(path.length + 1.0) == 0.0
    assert path.curvature_rate_at(path.length + 1.0) == 0.0
    assert path.heading_at(path.length + 5.0) == pytest.approx(1.0 + math.pi / 2)
    closed = Path.from_enu(pts, smoothing_length=0.0)
    assert closed.curvature_at(-1.0) == pytest.approx(0.1, abs=1e-9)
    assert closed.curvature_at(1e6) == pytest.approx(0.1, abs=1e-9)


def test_nothing_within_max_distance() -> None:
    path = Path.from_enu([(0.0, 0.0), (20.0, 0.0)])
    assert path.nearest(10.0, 3.0, max_distance=2.9) is None
    m = path.nearest(10.0, 3.0, max_distance=3.1)
    assert isinstance(m, PathMatch)
    assert PathTracker(path, capture_distance=1.0).project(10.0, 3.0) is None


# ---- validation -----------------------------------------------------------------------------


def test_rejects_bad_points() -> None:
    with pytest.raises(PathError, match="not finite"):
        Path.from_enu([(0.0, 0.0), (math.nan, 1.0), (5.0, 0.0)])
    with pytest.raises(PathError, match="not finite"):
        Path.from_enu([(0.0, 0.0), (math.inf, 1.0)])
    with pytest.raises(PathError, match="2 distinct"):
        Path.from_enu([(1.0, 1.0)] * 5)
    with pytest.raises(PathError, match="shape"):
        Path.from_enu([(1.0, 1.0, 3.0), (2.0, 1.0, 3.0)])
    with pytest.raises(PathError, match="numbers"):
        Path.from_enu([("a", 1.0), (2.0, 1.0)])  # type: ignore[arg-type]  # a str on purpose
    with pytest.raises(PathError, match="long"):
        Path.from_enu([(0.0, 0.0), (0.2, 0.0)])
    with pytest.raises(PathError, match="spacing"):
        Path.from_enu([(0.0, 0.0), (20.0, 0.0)], spacing=0.0)
    with pytest.raises(PathError, match="smoothing_length"):
        Path.from_enu([(0.0, 0.0), (20.0, 0.0)], smoothing_length=-1.0)
    path = Path.from_enu([(0.0, 0.0), (20.0, 0.0)])
    with pytest.raises(PathError, match="finite"):
        path.nearest(math.nan, 0.0, max_distance=1.0)
    with pytest.raises(PathError, match="max_distance"):
        path.nearest(0.0, 0.0, max_distance=math.inf)
    with pytest.raises(PathError, match="heading"):
        PathTracker(path).project(1.0, 0.0, math.nan)


def test_duplicates_are_dropped() -> None:
    pts = [(0.0, 0.0), (0.0, 0.0), (5.0, 0.0), (5.0, 0.0), (5.0, 0.0), (10.0, 0.0)]
    path = Path.from_enu(pts, smoothing_length=0.0)
    assert path.length == pytest.approx(10.0)


@pytest.mark.parametrize("smoothing", [0.0, 4.0])
def test_rejects_cusp_and_says_where(smoothing: float) -> None:
    pts = [(0.0, 0.0), (10.0, 0.0), (20.0, 0.0), (12.0, 0.05)]
    with pytest.raises(PathError, match=r"cusp.*s = 20\.00 m.*input point 2"):
        Path.from_enu(pts, smoothing_length=smoothing)


def test_cusp_on_a_dense_track_is_found_at_the_smoothing_scale() -> None:
    x = np.concatenate((np.arange(0.0, 20.0, 0.075), np.arange(20.0, 10.0, -0.075)))
    pts = _noisy(np.column_stack((x, np.zeros_like(x))), 7)
    with pytest.raises(PathError, match=r"cusp\) near s = 2\d\.\d\d m"):
        Path.from_enu(pts)


def test_noisy_dense_track_and_tight_u_turn_are_not_cusps() -> None:
    # 2 cm noise on 7.5 cm steps makes some raw segments point backwards: not a cusp.
    x = np.arange(0.0, 60.0, 0.075)
    noisy = _noisy(np.column_stack((x, np.zeros_like(x))), 8)
    seg = np.diff(noisy, axis=0)
    assert (seg[:, 0] < 0).any()
    Path.from_enu(noisy)
    Path.from_enu(boustrophedon(gap=3.0))  # 1.5 m radius U-turns at 4 m smoothing


def test_path_is_immutable() -> None:
    path = Path.from_enu([(0.0, 0.0), (20.0, 0.0)])
    for arr in (path.s, path.x, path.y, path.heading, path.curvature, path.curvature_rate):
        assert not arr.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 1.0
    with pytest.raises(AttributeError):
        path.name = "x"  # type: ignore[misc]  # read-only on purpose
    with pytest.raises(AttributeError):
        path._length = 3.0
    with pytest.raises(AttributeError):
        del path.length


def test_evaluation_at_s() -> None:
    path = Path.from_enu([(0.0, 0.0), (20.0, 0.0)], smoothing_length=0.0)
    assert path.point_at(7.25) == pytest.approx((7.25, 0.0))
    assert path.heading_at(7.25) == 0.0
    with pytest.raises(PathError, match="finite"):
        path.point_at(math.nan)
    assert len(path.s) == len(path.x) == 201
    assert path.spacing == pytest.approx(0.1)


def test_path_pickles_and_copies() -> None:
    import copy
    import pickle

    path = load_path(DATA / "paper_track.csv")
    for clone in (pickle.loads(pickle.dumps(path)), copy.deepcopy(path)):
        assert clone.datum == path.datum
        assert clone.name == path.name
        assert np.array_equal(clone.s, path.s)
        assert clone.nearest(30.0, 5.0, max_distance=10.0) == path.nearest(
            30.0, 5.0, max_distance=10.0
        )
