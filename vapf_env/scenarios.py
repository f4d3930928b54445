"""Scenarios: the built-in registry (:data:`REGISTRY`, :func:`get_scenario`) and the batched
target paths the core evaluates. The data model and the file schema (:class:`Scenario`,
:class:`Obstacle`, :class:`TargetSpec`, :func:`load_scenario`'s format and limits) are in
:mod:`vapf_env.scenario_schema` and re-exported here; docs/design.md describes every built-in.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np

from . import layouts
from .scenario_schema import (  # noqa: F401 - re-exported: the data model and its limits
    Obstacle, TargetSpec, Scenario, check_feasible_start, target_motion_time, TARGET_KINDS, MAX_WAYPOINTS, MAX_FILE_BYTES, MAX_FOLLOWERS, MAX_OBSTACLES, MAX_COORD, MAX_SPEED, SIZE_RANGE, DT_RANGE, HORIZON_RANGE, R_DRONE_RANGE, PERIOD_RANGE, PHASE_MAX, TARGET_SPEED_RANGE, DURATION_RANGE)

__all__ = [
    "Obstacle", "TargetSpec", "TargetFields", "Scenario", "ScenarioSource", "TargetPath", "REGISTRY",
    "TARGET_KINDS", "get_scenario", "scenario_names", "load_scenario", "check_feasible_start",
]


# ----------------------------------------------------------------------------- batched target
class TargetPath(NamedTuple):
    """Target trajectories of B lanes as arrays (see :func:`target_path_arrays`)."""

    kind: np.ndarray       # (B,) int
    start: np.ndarray      # (B, 3)
    velocity: np.ndarray   # (B, 3)
    amplitude: np.ndarray  # (B, 3)
    omega: np.ndarray      # (B,) rad/s
    radius: np.ndarray     # (B,)
    phase: np.ndarray      # (B,)
    motion_time: np.ndarray  # (B,) s
    points: np.ndarray     # (B, W, 3), W = MAX_WAYPOINTS + 1, start first, padded with the last
    arclen: np.ndarray     # (B, W) cumulative arc length
    speed: np.ndarray      # (B,)


class TargetFields(NamedTuple):
    """A :class:`TargetSpec`'s fields as plain floats, already valid: what the built-in lane
    builders draw (``TargetSpec(**fields._asdict())`` is the spec; :func:`target_path_arrays`
    packs either without the spec's validation, which costs more than drawing them)."""

    kind: str = "static"
    start: tuple = (0.0, 0.0, 1.0)
    velocity: tuple = (0.0, 0.0, 0.0)
    amplitude: tuple = (0.0, 0.0, 0.0)
    period: float = 1.0
    radius: float = 0.0
    phase: float = 0.0
    points: tuple = ()
    speed: float = 1.0
    duration: float = 0.0

    def spec(self) -> TargetSpec:
        return TargetSpec(**self._asdict())


def target_path_arrays(specs: "Sequence[TargetSpec | TargetFields]") -> TargetPath:
    """Pack target specs (or :class:`TargetFields`) into a :class:`TargetPath` of ``len(specs)`` lanes."""
    b = len(specs)
    w = MAX_WAYPOINTS + 1
    bad = [s.kind for s in specs if s.kind not in TARGET_KINDS]
    if bad:
        raise ValueError(f"target_path_arrays: target kind must be one of {TARGET_KINDS}, got {bad[0]!r}")
    start = np.array([s.start for s in specs], dtype=float).reshape(b, 3)
    pts = np.repeat(start[:, None, :], w, axis=1)  # the start, and the waypoints where there are some
    for i, s in enumerate(specs):
        if s.kind == "waypoints" and s.points:
            arr = np.array(s.points, dtype=float)
            pts[i, 1:1 + len(arr)] = arr
            pts[i, 1 + len(arr):] = arr[-1]
    seg = np.linalg.norm(np.diff(pts, axis=1), axis=2)
    arclen = np.concatenate([np.zeros((b, 1)), np.cumsum(seg, axis=1)], axis=1)
    return TargetPath(
        kind=np.array([TARGET_KINDS.index(s.kind) for s in specs], dtype=np.int64),
        start=start,
        velocity=np.array([s.velocity for s in specs], dtype=float).reshape(b, 3),
        amplitude=np.array([s.amplitude for s in specs], dtype=float).reshape(b, 3),
        omega=np.array([2 * np.pi / s.period for s in specs], dtype=float),
        radius=np.array([s.radius for s in specs], dtype=float),
        phase=np.array([s.phase for s in specs], dtype=float),
        motion_time=np.array([target_motion_time(s) for s in specs], dtype=float),
        points=pts,
        arclen=arclen,
        speed=np.array([s.speed for s in specs], dtype=float),
    )


def target_state(path: TargetPath, t: np.ndarray):
    """Target position [m] and velocity [m/s] at times ``t`` ``(B,)`` [s] (the numpy reference).
    Returns two ``(B, 3)`` arrays."""
    moving = (t < path.motion_time)[:, None]
    te = np.minimum(t, path.motion_time)
    col = te[:, None]
    kind = path.kind[:, None]
    # line and sinusoid share the drift term
    drift_p = path.start + path.velocity * col
    ang = path.omega * te
    sin_p = drift_p + path.amplitude * np.sin(ang)[:, None]
    sin_v = path.velocity + path.amplitude * (path.omega * np.cos(ang))[:, None]
    ca = np.cos(ang + path.phase)
    sa = np.sin(ang + path.phase)
    zeros = np.zeros_like(ca)
    circ_p = path.start + path.radius[:, None] * np.stack([ca, sa, zeros], axis=1)
    circ_v = (path.radius * path.omega)[:, None] * np.stack([-sa, ca, zeros], axis=1)
    # waypoints: piecewise linear at constant speed
    s = np.minimum(path.speed * t, path.arclen[:, -1])
    seg = np.clip((path.arclen[:, 1:] <= s[:, None]).sum(axis=1), 0, path.arclen.shape[1] - 2)
    rows = np.arange(len(t))
    p0 = path.points[rows, seg]
    p1 = path.points[rows, seg + 1]
    seglen = path.arclen[rows, seg + 1] - path.arclen[rows, seg]
    frac = np.where(seglen > 0, (s - path.arclen[rows, seg]) / np.where(seglen > 0, seglen, 1.0), 0.0)
    way_p = p0 + (p1 - p0) * frac[:, None]
    direction = (p1 - p0) / np.where(seglen > 0, seglen, 1.0)[:, None]
    way_v = direction * path.speed[:, None]
    pos = np.select([kind == 0, kind == 1, kind == 2, kind == 3], [path.start, drift_p, sin_p, circ_p], way_p)
    vel = np.select([kind == 0, kind == 1, kind == 2, kind == 3],
                    [np.zeros_like(path.start), path.velocity, sin_v, circ_v], way_v)
    return pos, np.where(moving, vel, 0.0)


# ----------------------------------------------------------------------------- registry
@dataclass(frozen=True)
class ScenarioSource:
    """A named scenario family: ``build(rng)`` draws one :class:`Scenario`.

    ``max_obstacles`` pads every lane, ``num_followers`` is N; ``randomised`` says whether
    ``build`` uses the rng (fixed scenarios ignore it). ``lanes(rngs)``, where given, draws the
    :class:`vapf_env.layouts.Layouts` of ``len(rngs)`` lanes at once, each exactly as ``build`` on
    its generator (the core's resets use it); ``fixed`` is the scenario of a fixed source.
    """

    name: str
    build: Callable[[np.random.Generator], Scenario]
    num_followers: int
    max_obstacles: int
    randomised: bool = False
    description: str = ""
    lanes: Callable[[Sequence[np.random.Generator]], "layouts.Layouts"] | None = None
    fixed: Scenario | None = None


def _same(s: Scenario, rng: np.random.Generator) -> Scenario:
    """A fixed source's ``build``: ``s`` whatever the generator."""
    return s


def _fixed(s: Scenario, description: str) -> ScenarioSource:
    # a partial of a module-level function, not a lambda: an env holding the source pickles
    return ScenarioSource(s.name, functools.partial(_same, s), s.num_followers, len(s.obstacles), False, description,
                          fixed=s)


PAPER_FOLLOWERS = ((1.0, 1.0, 1.2), (2.0, 1.0, 1.5), (1.5, 1.87, 1.35))


def _paper() -> Scenario:
    # The target leaves from in front of the formation and weaves along +x for 16 m.
    target = TargetSpec(kind="sinusoid", start=(3.0, 1.29, 1.35), velocity=(1.0, 0.0, 0.0),
                        amplitude=(0.0, 1.0, 0.0), period=8.0, duration=16.0)
    obstacles = (
        Obstacle(center=(6.5, 2.2, 0.8), radius=0.5, height=2.0),
        Obstacle(center=(11.0, 1.2, 0.8), radius=0.5, height=2.0),
        Obstacle(center=(15.5, 0.4, 0.8), radius=0.5, height=2.0),
    )
    return Scenario(followers=PAPER_FOLLOWERS, target=target, obstacles=obstacles, horizon=30.0, name="paper")


def _triangle(center, radius=1.0, z_offsets=(0.0, 0.0, 0.0)):
    cx, cy, cz = center
    return tuple((cx + radius * math.cos(a), cy + radius * math.sin(a), cz + dz)
                 for a, dz in zip((math.pi, math.pi / 3, -math.pi / 3), z_offsets))


def _collinear() -> Scenario:
    start = (0.0, 0.0, 1.5)
    return Scenario(followers=_triangle(start), leader=start,
                    target=TargetSpec(kind="static", start=(12.0, 0.0, 1.5)),
                    obstacles=(Obstacle(center=(6.0, 0.0, 1.5), radius=0.6, height=3.0),),
                    horizon=25.0, name="collinear")


GAP_HALF_SPACING = 1.0


GAP_START_OFFSET = 0.3  # lateral offset of the start from the gap's centre line [m]


def _gap() -> Scenario:
    # The start is 0.3 m off the centre line: on the exact mirror line the two front followers
    # lean into the gap together and meet head-on (a measure-zero symmetric case).
    start = (0.0, GAP_START_OFFSET, 1.5)
    return Scenario(followers=_triangle(start), leader=start,
                    target=TargetSpec(kind="static", start=(12.0, 0.0, 1.5)),
                    # surfaces 1.0 m apart: narrower than the formation (equilibrium diameter ~2.3 m)
                    obstacles=(Obstacle(center=(6.0, GAP_HALF_SPACING, 1.5), radius=0.5, height=3.0),
                               Obstacle(center=(6.0, -GAP_HALF_SPACING, 1.5), radius=0.5, height=3.0)),
                    horizon=25.0, name="gap")


def _moving() -> Scenario:
    start = (0.0, 0.0, 1.5)
    return Scenario(followers=_triangle(start), leader=start,
                    target=TargetSpec(kind="line", start=(2.0, 0.0, 1.5), velocity=(0.8, 0.0, 0.0),
                                      duration=14.0),
                    obstacles=(Obstacle(center=(5.0, -4.0, 1.5), radius=0.5, height=3.0, velocity=(0.0, 0.5, 0.0)),
                               Obstacle(center=(9.0, 5.0, 1.5), radius=0.5, height=3.0, velocity=(0.0, -0.5, 0.0)),
                               Obstacle(center=(13.0, -3.0, 1.5), radius=0.4, height=3.0, velocity=(0.0, 0.25, 0.0))),
                    horizon=30.0, name="moving")


def _forest_layout(rng: np.random.Generator, count: int, x_range, y_half: float, keep_out, min_gap=0.6):
    """Draw ``count`` ground-standing cylinders in a box, keeping ``min_gap`` between cylinder
    surfaces and away from the points in ``keep_out`` (x, y, radius), as ``(cx, cy, cz, r, h)``
    (the reference rejection loop; :func:`vapf_env.layouts.sample_cylinders` runs it batched)."""
    obstacles: list[tuple] = []
    tries = 0
    while len(obstacles) < count and tries < FOREST_TRIES:
        tries += 1
        r = float(rng.uniform(*FOREST_RADIUS))
        h = float(rng.uniform(*FOREST_HEIGHT))
        x = float(rng.uniform(*x_range))
        y = float(rng.uniform(-y_half, y_half))
        if any(math.hypot(x - kx, y - ky) < r + kr for kx, ky, kr in keep_out):
            continue
        if any(math.hypot(x - ox, y - oy) < r + o_r + min_gap for ox, oy, _, o_r, _ in obstacles):
            continue
        obstacles.append((x, y, h / 2, r, h))
    return obstacles


def _forest_obstacles(rng: np.random.Generator, count: int, x_range, y_half: float, keep_out, min_gap=0.6):
    """:func:`_forest_layout` as :class:`Obstacle` s."""
    return tuple(Obstacle(center=(x, y, cz), radius=r, height=h)
                 for x, y, cz, r, h in _forest_layout(rng, count, x_range, y_half, keep_out, min_gap))


FOREST_TRIES = 2000  # candidates the rejection loop draws at most
#: the candidates a batched forest lane draws in its first round (vapf_env.layouts.sample_cylinders;
#: only the cost depends on it): a forest lane never fits its 8 cylinders, and 72 % of lanes end
#: saturated, half of those by their 94th try; the others use all 2000 tries
FOREST_FIRST_BLOCK = 128
FOREST_RADIUS = (0.3, 0.55)  # [m]
FOREST_HEIGHT = (2.5, 4.0)  # [m]
FOREST_COUNT = 8
# metres between cylinder surfaces: the rigid (leader-follower) formation, whose leader avoids
# envelopes inflated by r_a, is trapped between cylinders closer than this
FOREST_MIN_GAP = 5.0
FOREST_LENGTH = 22.0  # start to target [m]
FOREST_HALF_WIDTH = 4.0  # cylinders are drawn with |y| <= this [m]


FOREST_START = (0.0, 0.0, 1.5)
FOREST_GOAL = (FOREST_LENGTH, 0.0, 1.5)
FOREST_X_RANGE = (3.5, FOREST_LENGTH - 3.0)
FOREST_KEEP_OUT = ((0, 0, 2.5), (FOREST_GOAL[0], FOREST_GOAL[1], 2.5))


def _forest_cylinders(rng: np.random.Generator, count=FOREST_COUNT):
    return _forest_layout(rng, count, FOREST_X_RANGE, FOREST_HALF_WIDTH, keep_out=FOREST_KEEP_OUT,
                          min_gap=FOREST_MIN_GAP)


def _forest(rng: np.random.Generator, name="forest", followers=None, count=FOREST_COUNT) -> Scenario:
    fol = followers if followers is not None else _triangle(FOREST_START)
    obstacles = tuple(Obstacle(center=(x, y, cz), radius=r, height=h) for x, y, cz, r, h in _forest_cylinders(rng, count))
    return Scenario(followers=fol, leader=FOREST_START, target=TargetSpec(kind="static", start=FOREST_GOAL),
                    obstacles=obstacles, horizon=35.0, name=name)


def _forest_lanes(rngs, followers=None, count=FOREST_COUNT) -> layouts.Layouts:
    """:func:`_forest` for k lanes at once (:func:`vapf_env.layouts.sample_cylinders`)."""
    k = len(rngs)
    fol = np.array(followers if followers is not None else _triangle(FOREST_START), dtype=float)
    acc, nacc = layouts.sample_cylinders(
        rngs, np.full(k, count), np.full(k, FOREST_X_RANGE[0]), np.full(k, FOREST_X_RANGE[1]), FOREST_HALF_WIDTH,
        np.broadcast_to(np.array(FOREST_KEEP_OUT, dtype=float), (k, 2, 3)), FOREST_MIN_GAP,
        reference=lambda rng, _i: _forest_cylinders(rng, count), r_range=FOREST_RADIUS, h_range=FOREST_HEIGHT,
        max_tries=FOREST_TRIES, first_block=FOREST_FIRST_BLOCK)
    return layouts.Layouts(np.broadcast_to(fol, (k,) + fol.shape).copy(), np.tile(FOREST_START, (k, 1)),
                           *layouts.accepted_arrays(acc, nacc, FOREST_COUNT),
                           layouts.static_paths(np.tile(FOREST_GOAL, (k, 1))))


def _hexagon9_followers():
    start = (0.0, 0.0, 1.8)
    ring = [(start[0] + 1.2 * math.cos(k * math.pi / 3), start[1] + 1.2 * math.sin(k * math.pi / 3), start[2])
            for k in range(6)]
    inner = [(start[0] + 0.6 * math.cos(k * 2 * math.pi / 3 + 0.5), start[1] + 0.6 * math.sin(k * 2 * math.pi / 3 + 0.5),
              start[2] + (0.5 if k % 2 else -0.5)) for k in range(3)]
    return tuple(ring + inner)


def _hexagon9(rng: np.random.Generator) -> Scenario:
    return _forest(rng, name="hexagon9", followers=_hexagon9_followers())


def _hexagon9_lanes(rngs) -> layouts.Layouts:
    return _forest_lanes(rngs, followers=_hexagon9_followers())


def _forest6_followers():
    """Six followers on the octahedron (the N = 6 Thomson configuration) of radius 1.2 r_a round the
    leader's start."""
    from .metrics import thomson_template

    start = np.array([0.0, 0.0, 1.8])
    return tuple(tuple(float(x) for x in start + q) for q in thomson_template(6, 1.2))


def _forest6(rng: np.random.Generator) -> Scenario:
    return _forest(rng, name="forest6", followers=_forest6_followers())


def _forest6_lanes(rngs) -> layouts.Layouts:
    return _forest_lanes(rngs, followers=_forest6_followers())


# ----------------------------------------------------------------------------- trap scenarios
# Seeded layouts where per-obstacle avoidance is known to fail (docs/design.md, "Trap scenarios").
# Each starts the formation (a unit triangle around the leader at TRAP_START) at rest on a route
# along +x towards a static target; every layout is drawn from the env's per-lane generator.
TRAP_START = (0.0, 0.0, 1.5)
TRAP_GAP = (0.05, 0.15)  # physical gap between neighbouring columns of a closed row [m] (< 2 r_drone)
TRAP_COLUMN_RADIUS = (0.3, 0.45)  # column radius range [m]
TRAP_COLUMN_HEIGHT = (3.0, 4.0)  # column height range [m]: the tops are well above the flight height


def _row(p0, p1, radius: float, spacing: float, *, include_end: bool = True):
    """Column centres (x, y) from ``p0`` to ``p1`` at most ``spacing`` apart, evenly spaced."""
    (x0, y0), (x1, y1) = (float(v) for v in p0), (float(v) for v in p1)
    dx, dy = x1 - x0, y1 - y0
    length = math.sqrt(dx * dx + dy * dy)
    k = max(1, int(math.ceil(length / spacing - 1e-9)))
    return [(x0 + t * dx, y0 + t * dy) for t in (i / k for i in range(k + 1 if include_end else k))]


def _columns(points, radius: float, height: float):
    """Columns at ``points`` (x, y) as ``(cx, cy, cz, r, h)``."""
    return [(float(x), float(y), height / 2, radius, height) for x, y in points]


def _trap(name: str, layout, horizon: float) -> Scenario:
    """The trap scenario of ``layout`` = (columns as ``(cx, cy, cz, r, h)``, goal x, goal y)."""
    cols, goal_x, goal_y = layout
    return Scenario(followers=_triangle(TRAP_START), leader=TRAP_START,
                    target=TargetSpec(kind="static", start=(goal_x, goal_y, TRAP_START[2])),
                    obstacles=tuple(Obstacle(center=(x, y, cz), radius=r, height=h) for x, y, cz, r, h in cols),
                    horizon=horizon, name=name)


def _trap_lanes(layout_fn, m: int):
    """The lane builder of a trap scenario whose ``layout_fn(rng)`` draws (columns, goal x, goal y)."""
    def lanes(rngs) -> layouts.Layouts:
        k = len(rngs)
        drawn = [layout_fn(rng) for rng in rngs]
        goals = np.array([(gx, gy, TRAP_START[2]) for _, gx, gy in drawn], dtype=float).reshape(k, 3)
        fol = np.array(_triangle(TRAP_START), dtype=float)
        return layouts.Layouts(np.broadcast_to(fol, (k,) + fol.shape).copy(), np.tile(TRAP_START, (k, 1)),
                               *layouts.obstacle_arrays([cols for cols, _, _ in drawn], m), layouts.static_paths(goals))
    return lanes


def _closed_row_spacing(rng: np.random.Generator, *more):
    """A closed row's column radius, height and axis spacing, then the uniforms on the ranges
    ``more`` (drawn next: one draw for all)."""
    r, h, gap, *rest = _uniforms(rng, TRAP_COLUMN_RADIUS, TRAP_COLUMN_HEIGHT, TRAP_GAP, *more)
    return (r, h, 2.0 * r + gap, *rest)


POCKET_OPENING = (2.5, 4.5)  # axis-to-axis width of the U [m]
POCKET_DEPTH = (1.5, 3.5)  # arm length, from the bottom row towards the start [m]
POCKET_MAX_OBSTACLES = 20


def _pocket_layout(rng: np.random.Generator):
    """A U of tall columns (no drone fits between two of them) opening towards the formation, its
    bottom across the straight route, the target 3–5 m behind the bottom: the concave trap."""
    # y_c: the straight line from the start enters the pocket; behind: the target behind the bottom
    r, h, s, width, depth, x_b, y_c, behind = _closed_row_spacing(rng, POCKET_OPENING, POCKET_DEPTH, (8.0, 10.0),
                                                                  (-0.4, 0.4), (3.0, 5.0))
    lo, hi = y_c - width / 2, y_c + width / 2
    pts = _row((x_b, lo), (x_b, hi), r, s)
    for y in (lo, hi):
        pts += _row((x_b, y), (x_b - depth, y), r, s)[1:]
    obstacles = _columns(pts, r, h)
    assert len(obstacles) <= POCKET_MAX_OBSTACLES, len(obstacles)
    return obstacles, x_b + behind, 0.0


WALL_GAP = (3.0, 4.0)  # surface-to-surface width of a gap [m], wider than the formation
WALL_GAP_OFFSET = (1.5, 3.0)  # |y| of a gap's near edge [m]: the straight line meets the wall
WALL_END = (1.5, 3.0)  # wall beyond the outermost gap edge [m]
WALL_MAX_OBSTACLES = 28


def _wall_layout(rng: np.random.Generator):
    """A closed row of columns (no drone fits between two of them) across the route with one or
    two gaps wider than the formation, none on the straight line (each gap's near edge 1.5–3 m off
    it), the wall reaching 1.5–3 m beyond the outermost gap; the target 4–6 m behind the wall."""
    r, h, s, x_w = _closed_row_spacing(rng, (6.0, 9.0))
    sides = [(-1.0, 1.0)[int(rng.integers(0, 2))]]  # what rng.choice([-1.0, 1.0]) draws
    if rng.uniform() < 0.5:
        sides.append(-sides[0])
    # the gaps' offsets and widths, the wall's end and the goal's distance behind it: one draw
    *u, end, behind = _uniforms(rng, *[(WALL_GAP_OFFSET), (WALL_GAP)] * len(sides), WALL_END, (4.0, 6.0))
    gaps = [(side, u[2 * i], u[2 * i + 1]) for i, side in enumerate(sides)]
    half = max(near + width for _, near, width in gaps) + end
    # the wall's pieces between the gaps, as y intervals of the columns' surfaces
    edges = sorted([-half, half] + [y for side, near, width in gaps for y in (side * near, side * (near + width))])
    pts = []
    for y0, y1 in zip(edges[::2], edges[1::2]):
        pts += _row((x_w, y0 + r), (x_w, y1 - r), r, s)
    obstacles = _columns(pts, r, h)
    assert len(obstacles) <= WALL_MAX_OBSTACLES, len(obstacles)
    return obstacles, x_w + behind, 0.0


CORRIDOR_HALF_WIDTH = (2.0, 2.8)  # axis of the route to the axis of a row [m]
CORRIDOR_LENGTH = (6.0, 9.0)  # [m]
CORRIDOR_MAX_OBSTACLES = 26  # 2 rows of at most ceil(9 / 0.8) + 1 columns (24 crashed 1 episode in ~20,000)


def _corridor_layout(rng: np.random.Generator):
    """Two rows of columns along the route (envelopes overlapping along each row) forming a
    corridor wider than the formation, its centre line 0–0.5 m off the straight route; the target
    3–4 m beyond its end."""
    # (and the goal's distance beyond the corridor: one draw)
    r, h, gap, half, length, x0, y_c, beyond = _uniforms(rng, (0.35, 0.5), TRAP_COLUMN_HEIGHT, (0.1, 0.4),
                                                         CORRIDOR_HALF_WIDTH, CORRIDOR_LENGTH, (4.0, 6.0),
                                                         (-0.5, 0.5), (3.0, 4.0))
    s = 2.0 * r + gap
    pts = []
    for side in (-1.0, 1.0):
        pts += _row((x0, y_c + side * half), (x0 + length, y_c + side * half), r, s)
    obstacles = _columns(pts, r, h)
    assert len(obstacles) <= CORRIDOR_MAX_OBSTACLES, len(obstacles)
    return obstacles, x0 + length + beyond, y_c


SQUAT_RADIUS = (1.0, 2.5)  # [m]
SQUAT_TOP_MARGIN = 0.3  # a squat cylinder's top is at most this far above the flight height [m]
SQUAT_MAX_OBSTACLES = 3
SQUAT_LENGTH = 22.0


def _squat_layout(rng: np.random.Generator):
    """One to three wide, low cylinders standing on the floor across the route, each with its top
    between 0.6 m and the flight height + 0.3 m: going over is short, going under impossible (the
    vertical-sense trap: an "over" that turns into a dive)."""
    z_f = TRAP_START[2]
    count = int(rng.integers(1, SQUAT_MAX_OBSTACLES + 1))
    obstacles = []
    x = 3.0
    for _ in range(count):
        r = float(rng.uniform(*SQUAT_RADIUS))
        h = float(rng.uniform(0.6, z_f + SQUAT_TOP_MARGIN))
        x = x + r + float(rng.uniform(1.5, 3.0))
        if x + r > SQUAT_LENGTH - 3.0:
            break
        y = float(rng.uniform(-1.0, 1.0))
        obstacles.append((x, y, h / 2, r, h))
        x = x + r
    return obstacles, SQUAT_LENGTH, 0.0


def _pocket(rng: np.random.Generator) -> Scenario:
    return _trap("pocket", _pocket_layout(rng), 40.0)


def _wall(rng: np.random.Generator) -> Scenario:
    return _trap("wall", _wall_layout(rng), 40.0)


def _corridor(rng: np.random.Generator) -> Scenario:
    return _trap("corridor", _corridor_layout(rng), 35.0)


def _squat(rng: np.random.Generator) -> Scenario:
    return _trap("squat", _squat_layout(rng), 35.0)


STOP_SPEED = (0.6, 1.0)  # the target's speed before it stops [m/s]
STOP_MAX_OBSTACLES = max(POCKET_MAX_OBSTACLES, WALL_MAX_OBSTACLES)


def _stop_layout(rng: np.random.Generator):
    """A mover that stops behind obstacles: a pocket or a wall (each half the draws, drawn as in
    those families) and a target that starts 2 m ahead of the leader, moves along the route at
    0.6–1.0 m/s and stops where that family's static target stands (behind the cluster), so that
    the leader's look-ahead goal runs into the cluster and then stays behind it. Returns (columns,
    the target's TargetFields)."""
    cols, goal_x, goal_y = (_pocket_layout if rng.uniform() < 0.5 else _wall_layout)(rng)
    speed = float(rng.uniform(*STOP_SPEED))
    x0 = TRAP_START[0] + 2.0
    target = TargetFields(kind="line", start=(x0, goal_y, float(TRAP_START[2])), velocity=(speed, 0.0, 0.0),
                          duration=(goal_x - x0) / speed)
    return cols, target


def _stop(rng: np.random.Generator) -> Scenario:
    cols, target = _stop_layout(rng)
    return Scenario(followers=_triangle(TRAP_START), leader=TRAP_START, target=target.spec(),
                    obstacles=tuple(Obstacle(center=(x, y, cz), radius=r, height=h) for x, y, cz, r, h in cols),
                    horizon=45.0, name="stop")


def _stop_lanes(rngs) -> layouts.Layouts:
    """:func:`_stop` for k lanes at once (no Scenario objects)."""
    k = len(rngs)
    drawn = [_stop_layout(rng) for rng in rngs]
    fol = np.array(_triangle(TRAP_START), dtype=float)
    return layouts.Layouts(np.broadcast_to(fol, (k,) + fol.shape).copy(), np.tile(TRAP_START, (k, 1)),
                           *layouts.obstacle_arrays([cols for cols, _ in drawn], STOP_MAX_OBSTACLES),
                           target_path_arrays([t for _, t in drawn]))


RANDOM_MAX_OBSTACLES = 8


def _random_route(rng: np.random.Generator):
    """The first draws of :func:`_random`: the start, the heading's unit vectors (3-tuples), the
    route length, the target (:class:`TargetFields`) and the obstacle count. (Plain floats: the
    same arithmetic as on numpy 3-vectors, at a fraction of the cost.)"""
    z, heading, length = _uniforms(rng, (1.2, 2.0), (-math.pi, math.pi), (10.0, 16.0))
    c, s = math.cos(heading), math.sin(heading)
    start = (0.0, 0.0, z)
    fwd = (c, s, 0.0)
    lateral = (-s, c, 0.0)
    goal = (0.0 + length * c, 0.0 + length * s, z + length * 0.0)
    kind = TARGET_KINDS[int(rng.integers(0, len(TARGET_KINDS)))]
    speed = float(rng.uniform(0.5, 1.0))
    ahead = (0.0 + 2 * c, 0.0 + 2 * s, z + 2 * 0.0)  # the start + 2 fwd
    if kind == "static":
        target = TargetFields(kind="static", start=goal)
    elif kind == "line":
        target = TargetFields(kind="line", start=ahead, velocity=(speed * c, speed * s, speed * 0.0),
                              duration=(length - 2) / speed)
    elif kind == "sinusoid":
        amp, period = _uniforms(rng, (0.3, 1.2), (6, 12))
        target = TargetFields(kind="sinusoid", start=ahead, velocity=(speed * c, speed * s, speed * 0.0),
                              amplitude=(amp * -s, amp * c, amp * 0.0), period=period, duration=(length - 2) / speed)
    elif kind == "circle":
        radius = length / 2
        center = (0.0 + radius * c, 0.0 + radius * s, z + radius * 0.0)
        sign = (-1.0, 1.0)[int(rng.integers(0, 2))]  # what rng.choice([-1.0, 1.0]) draws
        target = TargetFields(kind="circle", start=center, radius=radius, phase=heading + math.pi,
                              period=sign * 2 * math.pi * radius / speed, duration=math.pi * radius / speed)
    else:
        half, off = 0.5 * length, float(rng.uniform(-3, 3))
        mid = ((0.0 + half * c) + off * -s, (0.0 + half * s) + off * c, (z + half * 0.0) + off * 0.0)
        target = TargetFields(kind="waypoints", start=ahead, points=(mid, goal), speed=speed)
    count = int(rng.integers(0, RANDOM_MAX_OBSTACLES + 1))
    return start, fwd, lateral, length, target, count


def _uniforms(rng: np.random.Generator, *ranges) -> list:
    """``[float(rng.uniform(lo, hi)) for lo, hi in ranges]``, bit for bit, in one draw."""
    u = rng.random(len(ranges)).tolist()
    return [lo + (hi - lo) * x for (lo, hi), x in zip(ranges, u)]


RANDOM_HALF_WIDTH = 3.0  # |y| of the cylinders in the route's frame [m]
RANDOM_MIN_GAP = 0.8  # [m]


def _random_keep_out(length: float):
    return [(0, 0, 2.5), (length, 0, 2.5)]


def _random_cylinders(rng: np.random.Generator, count: int, length: float):
    """The obstacles in the route's frame (:func:`_forest_layout`)."""
    return _forest_layout(rng, count, (3.0, length - 3.0), RANDOM_HALF_WIDTH, keep_out=_random_keep_out(length),
                          min_gap=RANDOM_MIN_GAP)


def _random_followers(rng: np.random.Generator, start):
    """The start formation: a triangle at a random orientation and radius, each drone jittered by
    up to 0.3 m (the paper's own start is such an irregular triangle)."""
    # one draw for spin, radius and the 3 x 3 jitters (as uniform(-pi, pi), uniform(0.8, 1.3) and
    # three uniform(-0.3, 0.3, size=3) draw them)
    spin, radius, *jitter = _uniforms(rng, (-math.pi, math.pi), (0.8, 1.3), *[(-0.3, 0.3)] * 9)
    x0, y0, z0 = (float(v) for v in start)
    fol = []
    for k in range(3):
        ang = spin + 2 * math.pi * k / 3
        j0, j1, j2 = jitter[3 * k:3 * k + 3]
        fol.append((x0 + radius * math.cos(ang) + j0, y0 + radius * math.sin(ang) + j1, z0 + 0.5 * j2))
    return tuple(fol)


def _random(rng: np.random.Generator) -> Scenario:
    """Domain randomisation: obstacle count, sizes and layout, and target path type."""
    start, fwd, lateral, length, target, count = _random_route(rng)
    start, fwd, lateral = np.array(start), np.array(fwd), np.array(lateral)
    # obstacles in the route's frame, then rotated onto the heading
    obstacles = []
    for x, y, cz, r, h in _random_cylinders(rng, count, length):
        c = start[:2] + x * fwd[:2] + y * lateral[:2]
        obstacles.append(Obstacle(center=(float(c[0]), float(c[1]), cz), radius=r, height=h))
    fol = _random_followers(rng, start)
    return Scenario(followers=fol, leader=tuple(start), target=target.spec(), obstacles=tuple(obstacles),
                    horizon=40.0, name="random")


def _random_lanes(rngs) -> layouts.Layouts:
    """:func:`_random` for k lanes at once: the route per lane, the cylinders of all lanes by
    :func:`vapf_env.layouts.sample_cylinders`, the start formation per lane."""
    k = len(rngs)
    routes = [_random_route(rng) for rng in rngs]
    start = np.array([r[0] for r in routes], dtype=float).reshape(k, 3)
    fwd = np.array([r[1] for r in routes], dtype=float).reshape(k, 3)
    lateral = np.array([r[2] for r in routes], dtype=float).reshape(k, 3)
    length = np.array([r[3] for r in routes], dtype=float)
    keep = np.zeros((k, 2, 3))
    keep[:, :, 2] = 2.5
    keep[:, 1, 0] = length
    acc, nacc = layouts.sample_cylinders(
        rngs, [r[5] for r in routes], np.full(k, 3.0), length - 3.0, RANDOM_HALF_WIDTH, keep, RANDOM_MIN_GAP,
        reference=lambda rng, i: _random_cylinders(rng, routes[i][5], routes[i][3]), r_range=FOREST_RADIUS,
        h_range=FOREST_HEIGHT, max_tries=FOREST_TRIES)
    # rotated onto the heading, elementwise as in _random
    acc[..., :2] = (start[:, None, :2] + acc[..., 0:1] * fwd[:, None, :2]) + acc[..., 1:2] * lateral[:, None, :2]
    followers = np.array([_random_followers(rng, s) for rng, s in zip(rngs, start)], dtype=float).reshape(k, 3, 3)
    return layouts.Layouts(followers, start, *layouts.accepted_arrays(acc, nacc, RANDOM_MAX_OBSTACLES),
                           target_path_arrays([r[4] for r in routes]))


REGISTRY: dict[str, ScenarioSource] = {
    "paper": _fixed(_paper(), "The paper's §4 setup: sinusoidal target, three paper-sized cylinders on the route."),
    "collinear": _fixed(_collinear(), "Start, obstacle centre and target on one line: the classic APF trap."),
    "gap": _fixed(_gap(), "Two cylinders with a gap narrower than the formation, in front of the target."),
    "forest": ScenarioSource("forest", _forest, 3, FOREST_COUNT, True,
                             f"{FOREST_COUNT} seeded random cylinders between start and target.", _forest_lanes),
    "moving": _fixed(_moving(), "Cylinders crossing the route at constant velocity."),
    "hexagon9": ScenarioSource("hexagon9", _hexagon9, 9, FOREST_COUNT, True,
                               "9 followers (the paper's scalability test) in a forest.", _hexagon9_lanes),
    "forest6": ScenarioSource("forest6", _forest6, 6, FOREST_COUNT, True,
                              "6 followers (an octahedron round the leader) in a forest.", _forest6_lanes),
    "random": ScenarioSource("random", _random, 3, RANDOM_MAX_OBSTACLES, True,
                             "Procedural: obstacle count/sizes/layout and target path type drawn per episode.", _random_lanes),
    "pocket": ScenarioSource("pocket", _pocket, 3, POCKET_MAX_OBSTACLES, True,
                             "A U of columns opening towards the formation, the target behind its bottom (seeded).",
                             _trap_lanes(_pocket_layout, POCKET_MAX_OBSTACLES)),
    "wall": ScenarioSource("wall", _wall, 3, WALL_MAX_OBSTACLES, True,
                           "A row of columns across the route with one or two gaps off the straight line (seeded).",
                           _trap_lanes(_wall_layout, WALL_MAX_OBSTACLES)),
    "corridor": ScenarioSource("corridor", _corridor, 3, CORRIDOR_MAX_OBSTACLES, True,
                               "Two rows of columns along the route forming a corridor (seeded).",
                               _trap_lanes(_corridor_layout, CORRIDOR_MAX_OBSTACLES)),
    "stop": ScenarioSource("stop", _stop, 3, STOP_MAX_OBSTACLES, True,
                           "A target moving along the route that stops behind a pocket or a wall (seeded).", _stop_lanes),
    "squat": ScenarioSource("squat", _squat, 3, SQUAT_MAX_OBSTACLES, True,
                            "Wide cylinders lower than the flight height + 0.3 m on the route (seeded).",
                            _trap_lanes(_squat_layout, SQUAT_MAX_OBSTACLES)),
}


def scenario_names() -> list[str]:
    return list(REGISTRY)


def load_scenario(path: str | Path) -> Scenario:
    """:meth:`Scenario.from_file`."""
    return Scenario.from_file(path)


def get_scenario(spec: "str | Path | Scenario | ScenarioSource") -> ScenarioSource:
    """Resolve a registry name, a JSON/YAML file path or a :class:`Scenario` to a source."""
    if isinstance(spec, ScenarioSource):
        return spec
    if isinstance(spec, Scenario):
        return _fixed(spec, "user scenario")
    if isinstance(spec, (str, Path)):
        key = str(spec)
        if key in REGISTRY:
            return REGISTRY[key]
        p = Path(key)
        if p.suffix.lower() in (".json", ".yaml", ".yml") or p.exists():
            return _fixed(Scenario.from_file(p), f"from {p}")
        raise KeyError(f"unknown scenario {key!r}; built-in scenarios are {scenario_names()}, "
                       "or pass a .json/.yaml file")
    raise TypeError(f"scenario must be a name, a file path or a Scenario, got {type(spec).__name__}")
