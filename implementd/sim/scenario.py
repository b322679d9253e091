"""Simulation scenarios: TOML files that describe a field, a vehicle, its sensors and the runs.

Theory of operation
-------------------
A scenario's path is a chain of named segments built in the local ENU frame from (0, 0), heading
east: ``straight`` (``length`` m) and ``arc`` (``radius`` m, ``angle_deg`` > 0 for a left,
counter-clockwise turn, < 0 for a right one, so c = +-1/radius as in conventions.md). Segment
names (L1, C1, ...) label the telemetry. A scenario may instead name a path file
(``path.file``, any format :func:`implementd.io.files.load_path` reads), relative to the scenario.

The start pose is given by the implement's lateral offset from the path at s = start.s on a
straight part (``start.tool_offset``, m, > 0 left) and a heading offset h; O is placed so that T is
exactly there: y_O = tool_offset - Ts sin(h) - Ty cos(h) (y_O = tool_offset - Ty for h = 0).
``start.lateral_offset`` places O instead.

``[[runs]]`` lists the runs (law and implement geometry each); ``[sweep]`` multiplies them over a
list of Ts values. Every key is checked: an unknown, mistyped or out-of-range key fails the load
with the key named, and so does a run the daemon would refuse (:func:`check_run`: the law's
closed loop with Ts kept below ``control.min_damping``, or H5 failing on the path for a law that
needs it; :mod:`implementd.core.selection`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum
from pathlib import Path as FilePath
from types import MappingProxyType

import numpy as np

from implementd.core.estimation import dead_reckoning_limit
from implementd.core.geometry import ImplementGeometry
from implementd.core.laws import Gains, LawName
from implementd.core.path import Path
from implementd.core.selection import Tightest, refusals, tightest
from implementd.core.sliding import SlidingObserverConfig
from implementd.core.stability import DEFAULT_MIN_DAMPING
from implementd.core.supervisor import SupervisorThresholds, fix_qualities_at_least
from implementd.errors import ConfigError, ScenarioError
from implementd.formats.config import (
    ControlConfig,
    parse_sliding,
    read_antenna,
    read_gains,
    read_max_prediction,
    read_steering,
)
from implementd.formats.paths import MAX_SEGMENT_NAME
from implementd.formats.tomlread import Table, load_toml
from implementd.io.files import load_path
from implementd.sim.dynamic import BUILTIN_GRIPS, DynamicParameters, Grip
from implementd.sim.vehicle import SensorModel, VehicleModel

LAW_NAMES = tuple(law.value for law in LawName)


@dataclass(frozen=True, slots=True)
class Segment:
    """A named stretch of the path, from ``start`` to ``end`` in curvilinear abscissa (m).

    ``curvature`` is the curvature at the start (constant for straights and arcs); ``speed``
    (m/s, None: the scenario's ``control.speed``), ``grip`` (a grip name) and ``slope`` (rad,
    > 0: ground rising to the left of the direction of travel) describe the field there.
    """

    name: str
    start: float
    end: float
    curvature: float
    kind: str = "straight"
    curvature_end: float | None = None
    speed: float | None = None
    grip: str | None = None
    slope: float = 0.0


@dataclass(frozen=True, slots=True)
class SegmentSpec:
    """A segment as written in the file, before the path is built.

    ``kind``: straight (``length``), arc (``length`` = |angle| radius, ``curvature``),
    clothoid (curvature linear in s from ``curvature`` to ``curvature_end`` over ``length``),
    profile (curvature interpolated linearly in ``profile`` = ((s, c), ...), s from 0).
    """

    name: str
    kind: str
    length: float
    curvature: float = 0.0
    curvature_end: float = 0.0
    profile: tuple[tuple[float, float], ...] = ()
    speed: float | None = None
    grip: str | None = None
    slope: float = 0.0

    def curvature_at(self, u: float) -> float:
        """Curvature at ``u`` m into the segment."""
        if self.kind == "clothoid":
            return self.curvature + (self.curvature_end - self.curvature) * (u / self.length)
        if self.kind == "profile":
            s_values = [p[0] for p in self.profile]
            c_values = [p[1] for p in self.profile]
            return float(np.interp(u, s_values, c_values))
        return self.curvature


@dataclass(frozen=True, slots=True)
class Run:
    """One closed-loop run: which law drives which implement point, and what it overrides.

    ``speed`` replaces every segment's speed, ``grip`` every segment's grip, ``seed`` the
    sensors' seed and ``slip_compensation`` the scenario's; None keeps the scenario's value.
    """

    law: LawName
    implement: ImplementGeometry
    speed: float | None = None
    grip: str | None = None
    seed: int | None = None
    slip_compensation: bool | None = None


@dataclass(frozen=True, slots=True)
class StartPose:
    s: float = 0.0
    tool_offset: float | None = 0.0
    lateral_offset: float | None = None
    heading_offset: float = 0.0
    run_in: float = 0.0  # m driven up to the start, steering held, before the law engages


class EventKind(StrEnum):
    GNSS_OUTAGE = "gnss-outage"  # no GNSS epoch at all
    RTK_FLOAT = "rtk-float"  # quality 5 (float), position noise ``noise``
    POSITION_JUMP = "position-jump"  # every position offset by ``offset`` (east, north)


@dataclass(frozen=True, slots=True)
class Event:
    """A GNSS event from ``at_s`` (m of O's abscissa) or ``at_t`` (s), for ``duration`` s."""

    kind: EventKind
    duration: float
    at_s: float | None = None
    at_t: float | None = None
    noise: float = 0.1
    offset: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True, slots=True)
class VehicleDynamics:
    """``[vehicle] model`` and, for ``dynamic``, its parameters and the default grip."""

    model: str = "kinematic"
    params: DynamicParameters = field(default_factory=DynamicParameters)
    grip: str = "dry"


@dataclass(frozen=True, slots=True)
class DaemonLimits:
    """The daemon settings the offline loop's supervisor runs with (``[supervisor]``).

    ``gnss_late`` (s past the expected epoch), ``min_fix_quality``, ``fix_debounce`` (s),
    ``heading_max_age`` (s), ``max_tool_error`` (m, |y_T|) and ``capture_distance`` (m, |y|)
    as the daemon's ``[supervisor]`` keys of the same names (defaults the daemon's);
    ``max_prediction`` (s) as the estimator's dead-reckoning limit (``[estimation]``; None: the
    daemon's default, :func:`~implementd.core.estimation.dead_reckoning_limit`).
    """

    gnss_late: float = 0.150
    min_fix_quality: int = 4
    max_prediction: float | None = None
    fix_debounce: float = 2.0
    heading_max_age: float = 0.3
    max_tool_error: float = 0.5
    capture_distance: float = 1.0

    def prediction_limit(self, gnss_rate: float) -> float:
        """The estimator's ``max_prediction`` as the daemon would run it (s)."""
        return dead_reckoning_limit(self.max_prediction, self.thresholds(gnss_rate).gnss_max_age)

    def thresholds(self, gnss_rate: float) -> SupervisorThresholds:
        """The supervisor's thresholds for a receiver at ``gnss_rate`` Hz (others: defaults)."""
        return SupervisorThresholds(
            gnss_period=1.0 / gnss_rate,
            gnss_late=self.gnss_late,
            fix_qualities=fix_qualities_at_least(self.min_fix_quality),
            fix_debounce=self.fix_debounce,
            heading_max_age=self.heading_max_age,
            max_tool_lateral=self.max_tool_error,
            capture_distance=self.capture_distance,
        )


@dataclass(frozen=True, slots=True)
class Judging:
    """How a run is judged beyond the supervisor (``[judge]``, ``sim --band/--max-saturation``).

    ``band`` (m): |y_T| (the truth) must stay within it while engaged; None = the supervisor's
    ``max_tool_error``. ``max_saturation`` (s): the longest the command may stay saturated.
    """

    band: float | None = None
    max_saturation: float = 2.0


@dataclass(frozen=True, slots=True)
class Scenario:
    """A parsed, validated scenario."""

    name: str
    description: str
    path: Path
    segments: tuple[Segment, ...]
    vehicle: VehicleModel
    sensors: SensorModel
    speed: float
    control_rate: float
    gains: Gains
    tool_error: str
    runs: tuple[Run, ...]
    start: StartPose
    duration_limit: float
    end_margin: float
    dynamics: VehicleDynamics = field(default_factory=VehicleDynamics)
    grips: Mapping[str, Grip] = field(default_factory=lambda: dict(BUILTIN_GRIPS))
    acceleration: float = 0.5
    gnss_latency: float = 0.0
    receiver_latency: float = 0.0
    roll_source: bool = False
    roll_noise: float = math.radians(0.1)
    events: tuple[Event, ...] = ()
    daemon: DaemonLimits = field(default_factory=DaemonLimits)
    judging: Judging = field(default_factory=Judging)
    slip_compensation: bool = False
    sliding: SlidingObserverConfig | None = None
    min_damping: float = DEFAULT_MIN_DAMPING  # control.min_damping, as the daemon's

    def segment_at(self, s: float) -> str:
        return self.segment_object_at(s).name if self.segments else ""

    def segment_object_at(self, s: float) -> Segment:
        for segment in self.segments:
            if segment.start <= s < segment.end:
                return segment
        if self.segments and s >= self.segments[-1].end:
            return self.segments[-1]
        return self.segments[0]

    def segment_speed(self, segment: Segment, run: Run) -> float:
        if run.speed is not None:
            return run.speed
        return self.speed if segment.speed is None else segment.speed

    def target_speed(self, s: float, run: Run) -> float:
        """Speed set-point at O's abscissa ``s``: the segment's, lowered ahead of a slower one
        so that it is reached at that segment's start under ``acceleration`` (v^2 = v_j^2 + 2 a d).
        """
        current = self.segment_object_at(s) if self.segments else None
        target = self.speed if current is None else self.segment_speed(current, run)
        for segment in self.segments:
            if segment.start > s:
                v = self.segment_speed(segment, run)
                if v < target:
                    target = min(
                        target, math.sqrt(v * v + 2.0 * self.acceleration * (segment.start - s))
                    )
        return target

    def grip_at(self, segment: Segment, run: Run) -> Grip:
        name = run.grip or segment.grip or self.dynamics.grip
        return self.grips[name]


def build_segments(
    specs: Sequence[tuple[str, str, float, float] | SegmentSpec], spacing: float
) -> tuple[np.ndarray, tuple[Segment, ...]]:
    """Points every ``spacing`` m along the segments, and their labels.

    A 4-tuple (name, kind, length-or-radius, angle) is a straight or an arc as before. Each
    step of a clothoid or profile is an arc of the curvature at the step's middle (heading
    error O(spacing^3 c'')); straights and arcs are exact.
    """
    x, y, yaw = 0.0, 0.0, 0.0
    points = [(x, y)]
    segments: list[Segment] = []
    s = 0.0
    for item in specs:
        if isinstance(item, SegmentSpec):
            spec = item
        else:
            name, kind, size, angle = item
            if kind == "straight":
                spec = SegmentSpec(name, kind, size)
            else:
                spec = SegmentSpec(name, kind, abs(angle) * size, math.copysign(1.0 / size, angle))
        length = spec.length
        varying = spec.kind in ("clothoid", "profile")
        count = max(1, math.ceil(length / spacing))
        step = length / count
        for index in range(count):
            curvature = spec.curvature_at((index + 0.5) * step) if varying else spec.curvature
            if curvature == 0.0:
                x += step * math.cos(yaw)
                y += step * math.sin(yaw)
            else:
                turn = step * curvature
                radius = 1.0 / curvature
                x += radius * (math.sin(yaw + turn) - math.sin(yaw))
                y -= radius * (math.cos(yaw + turn) - math.cos(yaw))
                yaw += turn
            points.append((x, y))
        end_curvature = spec.curvature_at(length) if varying else None
        segments.append(
            Segment(
                spec.name,
                s,
                s + length,
                spec.curvature_at(0.0) if varying else spec.curvature,
                kind=spec.kind,
                curvature_end=end_curvature,
                speed=spec.speed,
                grip=spec.grip,
                slope=spec.slope,
            )
        )
        s += length
    return np.asarray(points, dtype=float), tuple(segments)


def _segment_breaks(points: np.ndarray, segments: tuple[Segment, ...]) -> list[tuple[int, str]]:
    """(index of the input point where each segment begins, its name), for the path's names."""
    along = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))))
    total = segments[-1].end if segments else 0.0
    if total <= 0.0:
        return []
    scale = float(along[-1]) / total  # chords of arcs are a little shorter than their arcs
    return [
        (min(int(np.searchsorted(along, seg.start * scale - 1e-9)), len(points) - 1), seg.name)
        for seg in segments
    ]


def load_scenario(file: str | FilePath, *, check_runs: bool = True) -> Scenario:
    """Read and validate a scenario TOML file; ``check_runs`` False leaves :func:`check_run` to
    the caller (``implementd sim`` checks the runs its options make instead)."""
    root = load_toml(file, error=ScenarioError)
    origin = FilePath(file)
    name = root.string("name", origin.stem)
    description = root.string("description", "")

    grips = _read_grips(root)
    path_table = root.table("path", required=True)
    spacing = path_table.number("spacing", 0.05, low=0.005, high=1.0, unit="m")
    smoothing = path_table.number("smoothing_length", 2.0, low=0.0, high=50.0, unit="m")
    segment_tables = path_table.tables("segments")
    if "file" in path_table:
        if segment_tables:
            raise path_table.fail("file", "give either path.file or [[path.segments]], not both")
        if not path_table.string("file").strip():
            raise path_table.fail("file", "is empty: name a path file")
        path_file = origin.parent / path_table.string("file")
        path = load_path(path_file, spacing=spacing, smoothing_length=smoothing)
        segments: tuple[Segment, ...] = (Segment("path", 0.0, path.length, 0.0),)
    else:
        if not segment_tables:
            raise path_table.fail(
                "segments", "missing: a scenario needs [[path.segments]] or path.file"
            )
        specs: list[SegmentSpec] = []
        previous = 0.0  # curvature at the end of the previous segment
        for table in segment_tables:
            spec = _read_segment(table, previous, origin, grips)
            previous = spec.curvature_at(spec.length)
            specs.append(spec)
            table.finish()
        points, segments = build_segments(specs, spacing)
        path = Path.from_enu(
            points,
            spacing=spacing,
            smoothing_length=smoothing,
            name=name,
            segment_breaks=_segment_breaks(points, segments),
        )
    path_table.finish()

    vt = root.table("vehicle")
    vehicle = VehicleModel(
        **read_steering(vt, max_angle_deg=80.0),
        steering_time_constant=vt.number(
            "steering_time_constant", 0.1, low=0.0, high=5.0, unit="s"
        ),
        steering_dead_time=vt.number("steering_dead_time", 0.04, low=0.0, high=2.0, unit="s"),
        side_slip=math.radians(vt.number("side_slip_deg", 0.0, low=-30.0, high=30.0, unit="deg")),
    )
    antenna = read_antenna(vt)
    dynamics = _read_dynamics(vt, vehicle, grips)
    vt.finish()

    st = root.table("sensors")
    sensors = SensorModel(
        gnss_rate=st.number("gnss_rate", 10.0, low=0.5, high=100.0, unit="Hz"),
        position_noise=st.number("position_noise", 0.015, low=0.0, high=10.0, unit="m"),
        heading_noise=math.radians(
            st.number("heading_noise_deg", 0.1, low=0.0, high=45.0, unit="deg")
        ),
        encoder_noise=math.radians(
            st.number("encoder_noise_deg", 0.05, low=0.0, high=10.0, unit="deg")
        ),
        speed_noise=st.number("speed_noise", 0.005, low=0.0, high=5.0, unit="m/s"),
        antenna=antenna,
        seed=st.integer("seed", 1, low=0, high=2**32 - 1),
    )
    gnss_latency = st.number("gnss_latency", 0.0, low=0.0, high=1.0, unit="s")
    receiver_latency = st.number("receiver_latency", gnss_latency, low=0.0, high=1.0, unit="s")
    roll_source = st.boolean("roll_source", False)
    roll_noise = math.radians(st.number("roll_noise_deg", 0.1, low=0.0, high=10.0, unit="deg"))
    st.finish()

    ct = root.table("control")
    speed = ct.number("speed", 0.75, low=0.05, high=15.0, unit="m/s")
    control_rate = ct.number("rate", 50.0, within=ControlConfig.RANGES["rate"])
    gains = read_gains(ct)
    tool_error = ct.string("tool_error", "formula", choices=("formula", "exact"))
    duration_limit = ct.number("duration_limit", 3600.0, low=1.0, high=86400.0, unit="s")
    end_margin = ct.number("end_margin", 1.0, low=0.0, high=100.0, unit="m")
    acceleration = ct.number("acceleration", 0.5, low=0.0, low_open=True, high=10.0, unit="m/s^2")
    slip_compensation = ct.boolean("slip_compensation", False)
    min_damping = ct.number(
        "min_damping", DEFAULT_MIN_DAMPING, within=ControlConfig.RANGES["min_damping"]
    )
    ct.finish()

    start_table = root.table("start")
    start = _read_start(start_table)
    start_table.finish()

    sliding = _read_sliding(root.table("sliding"), vehicle.wheelbase)
    daemon = _read_daemon(root)
    try:
        daemon.prediction_limit(sensors.gnss_rate)
    except ConfigError as err:  # refused as the daemon's configuration would refuse it
        raise ScenarioError(err.key, err.reason) from err
    judging = _read_judging(root)
    events = _read_events(root)

    default_implement = _read_implement(
        root.table("implement"), ImplementGeometry(-2.5, -0.5, "rear-weeder")
    )
    runs = _read_runs(root, default_implement, grips)
    root.finish()
    if not runs:
        raise ScenarioError("runs", "the scenario defines no run")
    scenario = Scenario(
        name=name,
        description=description,
        path=path,
        segments=segments,
        vehicle=vehicle,
        sensors=sensors,
        speed=speed,
        control_rate=control_rate,
        gains=gains,
        tool_error=tool_error,
        runs=tuple(runs),
        start=start,
        duration_limit=duration_limit,
        end_margin=end_margin,
        dynamics=dynamics,
        grips=MappingProxyType(grips),
        acceleration=acceleration,
        gnss_latency=gnss_latency,
        receiver_latency=receiver_latency,
        roll_source=roll_source,
        roll_noise=roll_noise,
        events=events,
        daemon=daemon,
        judging=judging,
        slip_compensation=slip_compensation,
        sliding=sliding,
        min_damping=min_damping,
    )
    if check_runs:
        turn = tightest(path)
        for run in scenario.runs:
            check_run(scenario, run, turn)
    return scenario


def check_run(scenario: Scenario, run: Run, turn: Tightest | None = None) -> None:
    """Refuse a run the daemon would refuse, before anything runs, naming every reason
    (core.selection.refusals): its law's closed loop with the scenario's gains and the run's
    Ts (the key named), and H5 on the path for a law that needs it, joined with "; " in one
    line. ``turn``: the path's tightest turn, when known."""
    found = refusals(
        run.law,
        scenario.gains,
        run.implement,
        scenario.control_rate,
        turn if turn is not None else tightest(scenario.path),
        min_damping=scenario.min_damping,
        realtime=False,  # simulated time: mpc's solve budget is the daemon machine's
    )
    if found:
        label = (
            f"run {run.law.value} with Ts {run.implement.ts:+.2f} m, Ty {run.implement.ty:+.2f} m"
        )
        first, *rest = found
        reason = "; ".join([first.reason, *(other.describe() for other in rest)])
        raise ScenarioError(first.key, f"{reason} ({label})")


SEGMENT_KINDS = ("straight", "arc", "clothoid", "profile")


def _read_segment(
    table: Table, previous: float, origin: FilePath, grips: Mapping[str, Grip]
) -> SegmentSpec:
    seg_name = table.string("name")
    if "," in seg_name or not seg_name.isprintable() or len(seg_name) > MAX_SEGMENT_NAME:
        # the name goes into the telemetry's and the live daemon's path CSV ``segment`` column
        raise table.fail(
            "name", f"printable, no ',', at most {MAX_SEGMENT_NAME} characters: {seg_name!r}"
        )
    kind = table.string("kind", choices=SEGMENT_KINDS)
    speed = table.number("speed", low=0.05, high=15.0, unit="m/s") if "speed" in table else None
    grip = table.string("grip", choices=tuple(grips)) if "grip" in table else None
    slope = math.radians(table.number("slope_deg", 0.0, low=-45.0, high=45.0, unit="deg"))
    spec = _segment_geometry(table, seg_name, kind, previous, origin)
    return replace(spec, speed=speed, grip=grip, slope=slope)


def _segment_geometry(
    table: Table, seg_name: str, kind: str, previous: float, origin: FilePath
) -> SegmentSpec:
    if kind == "straight":
        return SegmentSpec(seg_name, kind, table.number("length", low=0.1, high=1e5, unit="m"))
    if kind == "arc":
        radius = table.number("radius", low=0.5, high=1e5, unit="m")
        angle = math.radians(table.number("angle_deg", low=-720.0, high=720.0, unit="deg"))
        if angle == 0.0:
            raise table.fail("angle_deg", "must not be 0 (use a straight)")
        return SegmentSpec(seg_name, kind, abs(angle) * radius, math.copysign(1.0 / radius, angle))
    if kind == "clothoid":
        length = table.number("length", low=0.1, high=1e5, unit="m")
        end = table.number("curvature_end", low=-2.0, high=2.0, unit="1/m")
        return SegmentSpec(seg_name, kind, length, previous, end)
    profile_file = origin.parent / table.string("file")
    profile = _read_profile(profile_file, table.key("file"))
    return SegmentSpec(seg_name, kind, profile[-1][0], profile[0][1], profile[-1][1], profile)


def _read_profile(file: FilePath, key: str) -> tuple[tuple[float, float], ...]:
    """A curvature profile CSV: header ``s,curvature``, s from 0, increasing (m, 1/m)."""
    try:
        text = file.read_text(encoding="utf-8")
    except OSError as err:
        raise ScenarioError(key, f"{file}: cannot be read ({err.strerror or err})") from err
    rows = [line.strip() for line in text.splitlines()]
    rows = [row for row in rows if row and not row.startswith("#")]
    if not rows or [c.strip().lower() for c in rows[0].split(",")][:2] != ["s", "curvature"]:
        raise ScenarioError(key, f"{file}: the first row must be the header 's,curvature'")
    points: list[tuple[float, float]] = []
    for number, row in enumerate(rows[1:], start=2):
        cells = row.split(",")
        try:
            s_value, c_value = float(cells[0]), float(cells[1])
        except (ValueError, IndexError) as err:
            raise ScenarioError(key, f"{file}: row {number} is not 's,curvature' numbers") from err
        if not (math.isfinite(s_value) and math.isfinite(c_value) and abs(c_value) <= 2.0):
            raise ScenarioError(key, f"{file}: row {number}: values must be finite, |c| <= 2 1/m")
        if points and s_value <= points[-1][0]:
            raise ScenarioError(key, f"{file}: row {number}: s must increase")
        if not points and s_value != 0.0:
            raise ScenarioError(key, f"{file}: row {number}: s must start at 0")
        points.append((s_value, c_value))
    if len(points) < 2 or points[-1][0] < 0.1:
        raise ScenarioError(key, f"{file}: needs at least two rows and 0.1 m")
    return tuple(points)


def _read_grips(root: Table) -> dict[str, Grip]:
    grips: dict[str, Grip] = dict(BUILTIN_GRIPS)
    table = root.table("grip")
    for grip_name in table.names():
        sub = table.table(grip_name, required=True)
        grips[grip_name] = Grip(
            grip_name,
            friction=sub.number("friction", low=0.02, high=2.0),
            front_stiffness=sub.number("front_stiffness", low=100.0, high=1e6, unit="N/rad"),
            rear_stiffness=sub.number("rear_stiffness", low=100.0, high=1e6, unit="N/rad"),
        )
        sub.finish()
    table.finish()
    return grips


def _read_dynamics(vt: Table, vehicle: VehicleModel, grips: Mapping[str, Grip]) -> VehicleDynamics:
    model = vt.string("model", "kinematic", choices=("kinematic", "dynamic"))
    defaults = DynamicParameters()
    params = DynamicParameters(
        mass=vt.number("mass", defaults.mass, low=10.0, high=1e5, unit="kg"),
        cg_to_rear=vt.number(
            "cg_to_rear", 0.5 * vehicle.wheelbase, low=0.0, high=vehicle.wheelbase, unit="m"
        ),
        yaw_inertia=vt.number(
            "yaw_inertia", defaults.yaw_inertia, low=1.0, high=1e7, unit="kg m^2"
        ),
        implement_side_force=vt.number("implement_side_force", 0.0, low=-1e5, high=1e5, unit="N"),
        implement_side_drag=vt.number("implement_side_drag", 0.0, low=0.0, high=1e6, unit="N s/m"),
        implement_draft=vt.number("implement_draft", 0.0, low=-1e5, high=1e5, unit="N"),
    )
    grip = vt.string("grip", "dry", choices=tuple(grips))
    if model == "kinematic" and vehicle.side_slip != 0.0:
        pass  # the kinematic model's constant side slip stays as it was
    return VehicleDynamics(model=model, params=params, grip=grip)


def _read_sliding(table: Table, wheelbase: float) -> SlidingObserverConfig:
    return parse_sliding(table, wheelbase)


def _read_daemon(root: Table) -> DaemonLimits:
    sup = root.table("supervisor")
    est = root.table("estimation")
    limits = DaemonLimits(
        gnss_late=sup.number("gnss_late", 0.150, low=0.0, low_open=True, high=10.0, unit="s"),
        min_fix_quality=sup.integer("min_fix_quality", 4, low=1, high=5),
        fix_debounce=sup.number("fix_debounce", 2.0, low=0.0, low_open=True, high=60.0, unit="s"),
        max_prediction=read_max_prediction(est),
        heading_max_age=sup.number("heading_max_age", 0.3, low=0.001, high=10.0, unit="s"),
        max_tool_error=sup.number("max_tool_error", 0.5, low=0.001, high=50.0, unit="m"),
        capture_distance=sup.number("capture_distance", 1.0, low=0.001, high=50.0, unit="m"),
    )
    if limits.min_fix_quality not in (1, 2, 4, 5):
        raise sup.fail("min_fix_quality", "must be 4 (RTK fixed), 5 (float), 2 (DGPS) or 1 (GPS)")
    sup.finish()
    est.finish()
    return limits


def _read_judging(root: Table) -> Judging:
    table = root.table("judge")
    judging = Judging(
        band=table.number("band", low=0.001, high=50.0, unit="m") if "band" in table else None,
        max_saturation=table.number(
            "max_saturation", 2.0, low=0.0, low_open=True, high=1e5, unit="s"
        ),
    )
    table.finish()
    return judging


def _read_events(root: Table) -> tuple[Event, ...]:
    events: list[Event] = []
    for table in root.tables("events"):
        kind = EventKind(table.string("kind", choices=tuple(k.value for k in EventKind)))
        if ("at_s" in table) == ("at_t" in table):
            raise table.fail("at_s", "give exactly one of at_s (m) or at_t (s)")
        at_s = table.number("at_s", low=0.0, high=1e6, unit="m") if "at_s" in table else None
        at_t = table.number("at_t", low=0.0, high=1e6, unit="s") if "at_t" in table else None
        duration = table.number("duration", low=0.0, low_open=True, high=1e5, unit="s")
        noise = 0.1
        offset = (0.0, 0.0)
        if kind is EventKind.RTK_FLOAT:
            noise = table.number("noise", 0.1, low=0.0, high=10.0, unit="m")
        if kind is EventKind.POSITION_JUMP:
            values = table.numbers("offset", length=2, unit="m")
            if not all(abs(v) <= 1000.0 for v in values):
                raise table.fail("offset", "entries must be within 1000 m")
            offset = (values[0], values[1])
        table.finish()
        events.append(Event(kind, duration, at_s, at_t, noise, offset))
    return tuple(events)


def _read_start(table: Table) -> StartPose:
    s = table.number("s", 0.0, low=0.0, unit="m")
    heading = math.radians(
        table.number("heading_offset_deg", 0.0, low=-90.0, high=90.0, unit="deg")
    )
    if "lateral_offset" in table and "tool_offset" in table:
        raise table.fail("lateral_offset", "give either start.lateral_offset or start.tool_offset")
    run_in = table.number("run_in", 0.0, low=0.0, high=1000.0, unit="m")
    if "lateral_offset" in table:
        return StartPose(
            s,
            None,
            table.number("lateral_offset", low=-50.0, high=50.0, unit="m"),
            heading,
            run_in,
        )
    return StartPose(
        s, table.number("tool_offset", 0.0, low=-50.0, high=50.0, unit="m"), None, heading, run_in
    )


def _read_implement(table: Table, default: ImplementGeometry) -> ImplementGeometry:
    implement = ImplementGeometry(
        ts=table.number("ts", default.ts, within=ImplementGeometry.RANGES["ts"]),
        ty=table.number("ty", default.ty, within=ImplementGeometry.RANGES["ty"]),
        name=table.string("name", default.name),
        description=table.string("description", default.description),
    )
    table.finish()
    return implement


def _read_runs(
    root: Table, default_implement: ImplementGeometry, grips: Mapping[str, Grip]
) -> list[Run]:
    runs: list[Run] = []
    grip_names = tuple(grips)
    for table in root.tables("runs"):
        law = LawName(table.string("law", choices=LAW_NAMES))
        implement = ImplementGeometry(
            ts=table.number("ts", default_implement.ts, within=ImplementGeometry.RANGES["ts"]),
            ty=table.number("ty", default_implement.ty, within=ImplementGeometry.RANGES["ty"]),
            name=default_implement.name,
        )
        run = Run(
            law,
            implement,
            speed=table.number("speed", low=0.05, high=15.0, unit="m/s")
            if "speed" in table
            else None,
            grip=table.string("grip", choices=grip_names) if "grip" in table else None,
            seed=table.integer("seed", low=0, high=2**32 - 1) if "seed" in table else None,
            slip_compensation=(
                table.boolean("slip_compensation") if "slip_compensation" in table else None
            ),
        )
        table.finish()
        runs.append(run)
    sweep = root.table("sweep")
    if any(key in sweep for key in ("ts", "ty", "speed", "grip", "seed", "slip_compensation")):
        runs.extend(_sweep_runs(sweep, default_implement, grip_names))
    elif "laws" in sweep:
        raise sweep.fail("laws", "a sweep needs at least one of ts, ty, speed, grip, seed")
    sweep.finish()
    if not runs:
        runs = [Run(LawName.BACKSTEPPING, default_implement)]
    return runs


def _sweep_runs(
    sweep: Table, default_implement: ImplementGeometry, grip_names: tuple[str, ...]
) -> list[Run]:
    """The Cartesian product laws x ts x ty x speed x grip x seed x slip_compensation."""

    def values(key: str, low: float, high: float, unit: str) -> list[float] | None:
        if key not in sweep:
            return None
        raw = sweep.numbers(key, unit=unit) if sweep.is_array(key) else None
        if raw is None:
            return [sweep.number(key, low=low, high=high, unit=unit)]
        for value in raw:
            if not low <= value <= high:  # the bounds of the matching single keys
                raise sweep.fail(
                    key, f"entries must be in [{low:g}, {high:g}] ({unit}), got {value:g}"
                )
        if not raw:
            raise sweep.fail(key, "must not be empty")
        return raw

    laws = sweep.strings("laws", choices=LAW_NAMES) if "laws" in sweep else ["backstepping"]
    ts_range, ty_range = ImplementGeometry.RANGES["ts"], ImplementGeometry.RANGES["ty"]
    ts_values = values("ts", ts_range.low, ts_range.high, "m")
    ty_values = values("ty", ty_range.low, ty_range.high, "m") or [default_implement.ty]
    speed_values = values("speed", 0.05, 15.0, "m/s")
    speeds: list[float | None] = [None] if speed_values is None else list(speed_values)
    grips: list[str | None] = (
        list(sweep.strings("grip", choices=grip_names)) if "grip" in sweep else [None]
    )
    seeds: list[int | None] = [None]
    if "seed" in sweep:
        seed_values = values("seed", 0.0, 2.0**32 - 1, "")
        assert seed_values is not None
        if not all(v == int(v) for v in seed_values):
            raise sweep.fail("seed", "entries must be integers")
        seeds = [int(v) for v in seed_values]
    compensation: list[bool | None] = [None]
    if "slip_compensation" in sweep:
        flags = _booleans(sweep, "slip_compensation")
        compensation = list(flags)
    runs: list[Run] = []
    for law_name in laws:
        for ts in ts_values if ts_values is not None else [default_implement.ts]:
            for ty in ty_values:
                label = f"ts{ts:+.2f}" if ts_values is not None else default_implement.name
                implement = ImplementGeometry(ts, ty, label)
                for speed in speeds:
                    for grip in grips:
                        for seed in seeds:
                            for comp in compensation:
                                runs.append(
                                    Run(LawName(law_name), implement, speed, grip, seed, comp)
                                )
    return runs


def _booleans(table: Table, key: str) -> list[bool]:
    if not table.is_array(key):
        return [table.boolean(key)]
    return table.booleans(key)
