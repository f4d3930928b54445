"""The scenario data model: frozen, validated dataclasses (:class:`Scenario`, :class:`Obstacle`,
:class:`TargetSpec`), their JSON/YAML file schema and the safe file loader. The built-in registry
and the batched target paths are in :mod:`vapf_env.scenarios`, which re-exports these names.

File schema (JSON or YAML; lengths in m, times in s, speeds in m/s)::

    name: my_scenario              # optional, defaults to the file stem
    followers: [[x, y, z], ...]    # N >= 2 initial follower positions
    leader: [x, y, z]              # optional, defaults to the followers' centroid
    obstacles:                     # optional list of upright cylinders
      - center: [x0, y0, z0]       # centre at mid-height
        radius: 0.5
        height: 2.0
        velocity: [vx, vy, vz]     # optional constant velocity
    target:
      kind: static | line | sinusoid | circle | waypoints
      start: [x, y, z]             # static/line/sinusoid: initial position; circle: centre
      velocity: [vx, vy, vz]       # line/sinusoid: mean velocity
      amplitude: [ax, ay, az]      # sinusoid: offset amplitude vector
      period: 8.0                  # sinusoid / circle: period (circle: negative = clockwise)
      radius: 3.0                  # circle
      phase: 0.0                   # circle: initial angle [rad]
      points: [[x, y, z], ...]     # waypoints (visited at constant `speed`)
      speed: 1.0                   # waypoints
      duration: 16.0               # line/sinusoid/circle: the target stops after this time
    dt: 0.02
    horizon: 30.0
    floor: true
    r_drone: 0.1

A malformed file raises ``ValueError`` naming the file and the field. Every number has a physical
range, and the file and its lists are bounded (the ``MAX_*`` and ``*_RANGE`` constants below):
a file larger than :data:`MAX_FILE_BYTES`, anything but a regular file (a directory, a FIFO),
text that is not UTF-8, YAML anchors and aliases (``&a`` / ``*a``: a few hundred bytes could
expand to gigabytes) and more than :data:`MAX_FOLLOWERS` followers, :data:`MAX_OBSTACLES`
obstacles or :data:`MAX_WAYPOINTS` waypoints are refused, each with a ``ValueError``.
So does an infeasible start: a follower or the leader whose start lies inside an obstacle inflated
by r_drone (:func:`check_feasible_start`; the message names the drone and the obstacle).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .config import RANGES
from .geometry import cylinder_distance

__all__ = ["Obstacle", "TargetSpec", "Scenario", "TARGET_KINDS", "check_feasible_start"]

TARGET_KINDS = ("static", "line", "sinusoid", "circle", "waypoints")
MAX_WAYPOINTS = 8
#: the largest scenario file read [bytes]; a 256-obstacle layout takes about 30 kB
MAX_FILE_BYTES = 256 * 1024
MAX_FOLLOWERS = 64
MAX_OBSTACLES = int(RANGES["EnvConfig"]["max_obstacles"][1])
#: |coordinate| of any position, offset or amplitude [m]
MAX_COORD = 1e4
#: |component| of any velocity [m/s]
MAX_SPEED = 100.0
#: (lo, hi) of the scalar fields [SI units]; |period| and |phase| are ranged by magnitude
SIZE_RANGE = (1e-3, 1e3)        # obstacle radius and height [m]
DT_RANGE = RANGES["EnvConfig"]["dt"]            # [s], the same as EnvConfig.dt's
HORIZON_RANGE = RANGES["EnvConfig"]["horizon"]  # [s]
R_DRONE_RANGE = RANGES["EnvConfig"]["r_drone"]  # [m]
PERIOD_RANGE = (1e-2, 1e6)      # |period| [s]
PHASE_MAX = 1e6                 # |phase| [rad]
TARGET_SPEED_RANGE = (1e-3, MAX_SPEED)  # waypoint speed [m/s]
DURATION_RANGE = (0.0, 1e6)     # [s]


def _num(value: Any, where: str, *, positive: bool = False, nonneg: bool = False,
         lo: float | None = None, hi: float | None = None) -> float:
    """``value`` as a finite float (``ValueError`` naming ``where`` otherwise), within [lo, hi]."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{where}: expected a number, got {value!r}"[:300])
    try:
        x = float(value)
    except OverflowError:
        raise ValueError(f"{where}: number out of range, got an integer of {len(str(value))} digits") from None
    if not math.isfinite(x):
        raise ValueError(f"{where}: must be finite, got {value!r}")
    if positive and not x > 0:
        raise ValueError(f"{where}: must be > 0, got {value!r}")
    if nonneg and x < 0:
        raise ValueError(f"{where}: must be >= 0, got {value!r}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise ValueError(f"{where}: must be in [{lo}, {hi}], got {value!r}")
    return x


def _vec3(value: Any, where: str, bound: float = MAX_COORD) -> tuple[float, float, float]:
    """Three finite numbers with |x| <= ``bound``; ``ValueError`` naming ``where`` otherwise."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{where}: expected 3 numbers [x, y, z], got {value!r}"[:300])
    if len(value) != 3:
        raise ValueError(f"{where}: expected 3 numbers [x, y, z], got {len(value)} entries")
    return tuple(_num(x, f"{where}[{i}]", lo=-bound, hi=bound) for i, x in enumerate(value))


def _vec3_list(value: Any, where: str, limit: int) -> tuple[tuple[float, float, float], ...]:
    """A list of at most ``limit`` positions; ``ValueError`` naming ``where`` otherwise."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{where}: expected a list of [x, y, z], got {value!r}"[:300])
    if len(value) > limit:
        raise ValueError(f"{where}: at most {limit} entries, got {len(value)}")
    return tuple(_vec3(p, f"{where}[{i}]") for i, p in enumerate(value))


@dataclass(frozen=True)
class Obstacle:
    """Upright cylinder: ``center`` at mid-height [m], ``radius`` r, ``height`` h, constant
    ``velocity`` [m/s]."""

    center: tuple[float, float, float]
    radius: float
    height: float
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec3(self.center, "obstacle.center"))
        object.__setattr__(self, "velocity", _vec3(self.velocity, "obstacle.velocity", MAX_SPEED))
        object.__setattr__(self, "radius", _num(self.radius, "obstacle.radius", lo=SIZE_RANGE[0], hi=SIZE_RANGE[1]))
        object.__setattr__(self, "height", _num(self.height, "obstacle.height", lo=SIZE_RANGE[0], hi=SIZE_RANGE[1]))


@dataclass(frozen=True)
class TargetSpec:
    """Target trajectory; see the module docstring for the fields of each ``kind``."""

    kind: str = "static"
    start: tuple[float, float, float] = (0.0, 0.0, 1.0)
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    amplitude: tuple[float, float, float] = (0.0, 0.0, 0.0)
    period: float = 1.0
    radius: float = 0.0
    phase: float = 0.0
    points: tuple[tuple[float, float, float], ...] = ()
    speed: float = 1.0
    duration: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str) or self.kind not in TARGET_KINDS:
            raise ValueError(f"target.kind: must be one of {TARGET_KINDS}, got {self.kind!r}"[:300])
        for name in ("start", "amplitude"):
            object.__setattr__(self, name, _vec3(getattr(self, name), f"target.{name}"))
        object.__setattr__(self, "velocity", _vec3(self.velocity, "target.velocity", MAX_SPEED))
        object.__setattr__(self, "period", _num(self.period, "target.period", lo=-PERIOD_RANGE[1], hi=PERIOD_RANGE[1]))
        if abs(self.period) < PERIOD_RANGE[0]:
            raise ValueError(f"target.period: |period| must be in [{PERIOD_RANGE[0]}, {PERIOD_RANGE[1]}] s, "
                             f"got {self.period!r}")
        object.__setattr__(self, "radius", _num(self.radius, "target.radius", lo=0.0, hi=MAX_COORD))
        object.__setattr__(self, "phase", _num(self.phase, "target.phase", lo=-PHASE_MAX, hi=PHASE_MAX))
        object.__setattr__(self, "speed", _num(self.speed, "target.speed", lo=TARGET_SPEED_RANGE[0],
                                               hi=TARGET_SPEED_RANGE[1]))
        object.__setattr__(self, "duration", _num(self.duration, "target.duration", lo=DURATION_RANGE[0],
                                                  hi=DURATION_RANGE[1]))
        pts = _vec3_list(self.points, "target.points", MAX_WAYPOINTS)
        if self.kind == "waypoints" and not 1 <= len(pts) <= MAX_WAYPOINTS:
            raise ValueError(f"target.points: waypoints need 1..{MAX_WAYPOINTS} points, got {len(pts)}")
        object.__setattr__(self, "points", pts)

    def motion_time(self) -> float:
        """Time after which the target stands still [s]."""
        return target_motion_time(self)


def target_motion_time(target) -> float:
    """Time after which the target ``target`` stands still [s]: a :class:`TargetSpec` or any object
    with its fields (``kind``, ``start``, ``points``, ``speed``, ``duration``)."""
    if target.kind == "static":
        return 0.0
    if target.kind == "waypoints":
        pts = np.array((target.start,) + tuple(target.points))
        return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)) / target.speed)
    return target.duration


@dataclass(frozen=True)
class Scenario:
    """A fully specified episode layout (SPEC §5)."""

    followers: tuple[tuple[float, float, float], ...]
    target: TargetSpec
    obstacles: tuple[Obstacle, ...] = ()
    leader: tuple[float, float, float] | None = None
    dt: float = 0.02
    horizon: float = 30.0
    floor: bool = True
    r_drone: float = 0.1
    name: str = "custom"

    def __post_init__(self) -> None:
        fol = _vec3_list(self.followers, "followers", MAX_FOLLOWERS)
        if len(fol) < 2:
            raise ValueError(f"followers: need at least 2 followers (N >= 2), got {len(fol)}")
        object.__setattr__(self, "followers", fol)
        if self.leader is None:
            object.__setattr__(self, "leader", tuple(float(x) for x in np.mean(np.array(fol), axis=0)))
        else:
            object.__setattr__(self, "leader", _vec3(self.leader, "leader"))
        if not isinstance(self.target, TargetSpec):
            raise ValueError("target: must be a TargetSpec")
        if not isinstance(self.obstacles, (list, tuple)):
            raise ValueError(f"obstacles: expected a list, got {type(self.obstacles).__name__}")
        if len(self.obstacles) > MAX_OBSTACLES:
            raise ValueError(f"obstacles: at most {MAX_OBSTACLES} (MAX_OBSTACLES), got {len(self.obstacles)}")
        obs = tuple(self.obstacles)
        for i, o in enumerate(obs):
            if not isinstance(o, Obstacle):
                raise ValueError(f"obstacles[{i}]: must be an Obstacle")
        object.__setattr__(self, "obstacles", obs)
        object.__setattr__(self, "dt", _num(self.dt, "dt", lo=DT_RANGE[0], hi=DT_RANGE[1]))
        object.__setattr__(self, "horizon", _num(self.horizon, "horizon", lo=HORIZON_RANGE[0], hi=HORIZON_RANGE[1]))
        object.__setattr__(self, "r_drone", _num(self.r_drone, "r_drone", lo=R_DRONE_RANGE[0], hi=R_DRONE_RANGE[1]))
        if not isinstance(self.name, str) or len(self.name) > 200:
            raise ValueError(f"name: expected a string of at most 200 characters, got {self.name!r}"[:300])
        if not isinstance(self.floor, bool):
            raise ValueError(f"floor: expected true/false, got {self.floor!r}")
        if self.horizon < self.dt:
            raise ValueError(f"horizon: must be at least dt ({self.dt}), got {self.horizon}")
        check_feasible_start(self)

    @property
    def num_followers(self) -> int:
        return len(self.followers)

    def start_positions(self) -> tuple[tuple[str, tuple[float, float, float]], ...]:
        """The drones' start positions [m] with their names: ``followers[i]`` ..., then ``leader``."""
        return tuple((f"followers[{i}]", p) for i, p in enumerate(self.followers)) + (("leader", self.leader),)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["obstacles"] = [dataclasses.asdict(o) for o in self.obstacles]
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = "<dict>") -> "Scenario":
        def fail(msg: str):
            raise ValueError(f"{source}: {msg}")

        if not isinstance(data, Mapping):
            fail(f"expected a mapping at the top level, got {type(data).__name__}")
        allowed = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(str(k) for k in set(data) - allowed)
        if unknown:
            fail(f"unknown field(s) {unknown}; valid fields are {sorted(allowed)}")
        for req in ("followers", "target"):
            if req not in data:
                fail(f"missing required field '{req}'")
        kw = dict(data)
        try:
            tgt = kw["target"]
            if not isinstance(tgt, Mapping):
                fail("target: expected a mapping")
            t_allowed = {f.name for f in dataclasses.fields(TargetSpec)}
            t_unknown = sorted(str(k) for k in set(tgt) - t_allowed)
            if t_unknown:
                fail(f"target: unknown field(s) {t_unknown}; valid fields are {sorted(t_allowed)}")
            kw["target"] = TargetSpec(**tgt)
            obstacles = kw.get("obstacles") or []
            if not isinstance(obstacles, (list, tuple)):
                fail("obstacles: expected a list")
            if len(obstacles) > MAX_OBSTACLES:
                fail(f"obstacles: at most {MAX_OBSTACLES} (MAX_OBSTACLES), got {len(obstacles)}")
            built = []
            o_allowed = {f.name for f in dataclasses.fields(Obstacle)}
            for i, o in enumerate(obstacles):
                if not isinstance(o, Mapping):
                    fail(f"obstacles[{i}]: expected a mapping")
                o_unknown = sorted(str(k) for k in set(o) - o_allowed)
                if o_unknown:
                    fail(f"obstacles[{i}]: unknown field(s) {o_unknown}; valid fields are {sorted(o_allowed)}")
                missing = sorted({"center", "radius", "height"} - set(o))
                if missing:
                    fail(f"obstacles[{i}]: missing field(s) {missing}")
                try:
                    built.append(Obstacle(**o))
                except ValueError as exc:
                    fail(str(exc).replace("obstacle.", f"obstacles[{i}]."))
            kw["obstacles"] = tuple(built)
            if not isinstance(kw["followers"], (list, tuple)):
                fail("followers: expected a list of [x, y, z]")
            return cls(**kw)
        except ValueError as exc:
            msg = str(exc)
            if msg.startswith(source):
                raise
            raise ValueError(f"{source}: {msg}") from exc
        except TypeError as exc:
            raise ValueError(f"{source}: {exc}") from exc

    @classmethod
    def from_file(cls, path: str | Path) -> "Scenario":
        """Load a JSON or YAML (``.yaml``/``.yml``) scenario file; ``FileNotFoundError`` if it does
        not exist, ``ValueError`` naming the file (and the field) for anything else wrong."""
        path = Path(path)
        data = _parse(_read_text(path), path)
        if isinstance(data, Mapping) and "name" not in data:
            data = {**data, "name": path.stem[:200]}
        return cls.from_dict(data, source=str(path))


def _read_text(path: Path) -> str:
    """The UTF-8 text of a regular file of at most :data:`MAX_FILE_BYTES` (checked before reading:
    a FIFO or device is never opened)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"scenario file {path} does not exist") from None
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the scenario file: {exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ValueError(f"{path}: is a directory, not a scenario file")
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{path}: not a regular file (a FIFO, socket or device), refused")
    if st.st_size > MAX_FILE_BYTES:
        raise ValueError(f"{path}: {st.st_size} bytes, more than MAX_FILE_BYTES={MAX_FILE_BYTES}")
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the scenario file: {exc.strerror or exc}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ValueError(f"{path}: more than MAX_FILE_BYTES={MAX_FILE_BYTES} bytes")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {exc.start}: {raw[exc.start:exc.start + 1]!r})") from None


def _parse(text: str, path: Path):
    """JSON, or YAML (by the suffix) without anchors and aliases, as plain data."""
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
            for event in yaml.parse(text, Loader=loader):
                if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
                    raise ValueError("YAML anchors and aliases (&name / *name) are not allowed in scenario files")
            return yaml.load(text, Loader=loader)  # noqa: S506 - a safe loader
        return json.loads(text)
    except RecursionError:
        raise ValueError(f"{path}: cannot parse: nested too deeply") from None
    except Exception as exc:  # noqa: BLE001 - re-raised with the file name
        raise ValueError(f"{path}: cannot parse: {exc}"[:2000]) from None


def check_feasible_start(scenario: Scenario) -> None:
    """``ValueError`` where a drone (a follower or the leader) starts inside an obstacle's physical
    volume inflated by ``r_drone``: its centre closer than r_drone to the solid cylinder (the
    collision test of docs/metrics.md, so such a start would collide at its first step). The
    message names the drone and the obstacle (``followers[i]`` / ``leader``, ``obstacles[j]``)."""
    if not scenario.obstacles:
        return
    names, points = zip(*scenario.start_positions())
    p = np.array(points, dtype=float)[None]
    c = np.array([o.center for o in scenario.obstacles], dtype=float)[None]
    r = np.array([o.radius for o in scenario.obstacles], dtype=float)[None]
    h = np.array([o.height for o in scenario.obstacles], dtype=float)[None]
    dist = cylinder_distance(p, c, r, h)[0]  # (N + 1, M) [m], negative inside
    bad = np.argwhere(dist < scenario.r_drone)
    if len(bad):
        i, j = (int(x) for x in bad[0])
        o = scenario.obstacles[j]
        raise ValueError(
            f"{names[i]}: the start {tuple(round(x, 4) for x in points[i])} is inside obstacles[{j}] (centre "
            f"{o.center}, radius {o.radius}, height {o.height}) inflated by r_drone = {scenario.r_drone}: its "
            f"distance to the cylinder is {dist[i, j]:.3f} m < r_drone, so it would collide at the first step"
            + (f" ({len(bad) - 1} more such drone/obstacle pairs)" if len(bad) > 1 else ""))
