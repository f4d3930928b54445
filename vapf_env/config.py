"""Typed, frozen, validated configuration.

Every run records its configuration: each dataclass here serialises to a plain
``dict`` (``to_dict``) and back (``from_dict``), and :class:`EnvConfig` also to
and from JSON / YAML files. :class:`ResidualConfig` is the one recipe by which a residual
action is added to the expert's; :class:`SafetyConfig` configures the opt-in safety filter. Every numeric field has a physical range (:data:`RANGES`) and a
type (a count is an int): anything outside is refused with a ``ValueError`` naming the field,
instead of overflowing or turning the simulation into NaN later.

Defaults of the formation gains come from the paper's parameter table
(docs/design.md). The gains the paper does not give were tuned so that the experts avoid
every built-in scenario's obstacles without collisions or local minima:

==========  =======  ========================================================
symbol      default  meaning / how chosen
==========  =======  ========================================================
r_a         1        formation radius [m] (paper)
k_s         5        attraction to the leader's sphere [1/(m² s²)] (paper)
k_r         4        inter-drone Coulomb repulsion [m³/s²] (paper)
k_t         2        leader-target attraction [1/s²] (paper)
k_m         1.5      leader damping [1/s] (paper)
d           2        switching distance [m] (paper)
k_v         3        follower relative-velocity damping [1/s] (added, docs/design.md)
k_o         5        obstacle barrier gain [m/s²] (tuned, see below)
delta0      1.5      influence clearance δ0 (normalised, tuned)
k_p         9        leader-follower slot gain [1/s²] (tuned: ω = 3 rad/s)
k_pv        6        leader-follower velocity gain [1/s] (tuned: ζ = 1)
k_n         6        approach damping in influence regions [1/s] (added, tuned)
attraction_max 6     norm cap of the follower attraction F_na [m/s²] (added = a_max)
undamped_sense True  vortex sense from the undamped desired force (added, see laws.avoidance)
k_f         3        the composite leader's formation feedback [1/m] (added, swept)
e_f         0.1      formation error it ignores [m] (added: half of ε_f)
f_min       0.5      the least share of its attraction it keeps (added, swept)
==========  =======  ========================================================

Two terms are added to the paper's laws, because with the paper's gains under the
a_max = 6 m/s² actuator limit the literal laws collide (measured; docs/design.md):

* ``attraction_max``: the cubic attraction F_na = −k_s d (|d|² − r_a²) reaches 60-135 m/s²
  when a follower is cut off behind a cylinder; after the norm clip to a_max it wipes out
  the barrier's and the Coulomb term's share (drone-cylinder and drone-drone collisions).
  Capping F_na at a_max keeps the paper's law wherever |F_na| ≤ a_max (the whole normal
  formation-keeping range, |d| ≲ 1.4 r_a).
* ``k_n``: followers arrive at obstacles at up to v_max = 3 m/s, which a_max cannot stop
  inside an envelope-sized influence region; the damping −k_n·min(v·n̂, 0)·n̂ brakes the
  approach from the region's edge (k_n = 0 restores the paper).

k_o, δ0 and k_n were chosen by sweeps (k_o ∈ {3, 5, 10}, δ0 ∈ {1, 1.5, 2}, k_n ∈ {0, 2, 5, 6,
10}, with and without the cap) of composite, conventional and leader-follower rollouts on every
built-in scenario: k_o = 5, δ0 = 1.5, k_n = 6 with the cap gives 0 composite collisions and
local minima on paper, collinear, gap, moving, forest (50 seeds) and hexagon9, keeps the
conventional APF trapped on collinear and gap, and lets the composite leader through the gap
where the conventional leader is held (k_o ≥ 3 at the gap's 1 m half spacing). k_p, k_pv:
critically damped slot tracking at ω = 3 rad/s.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

__all__ = [
    "Gains",
    "RewardWeights",
    "EnvConfig",
    "ResidualConfig",
    "SafetyConfig",
    "check_gains",
    "LEADER_MODES",
    "ENVELOPES",
    "RANGES",
    "INT_FIELDS",
    "FADES",
]

LEADER_MODES = ("composite", "composite-paper", "conventional", "rigid", "agent")
ENVELOPES = ("ellipsoid", "sphere")
#: what the formation template is scaled to (vapf_env.metrics.formation_template)
FORMATION_RADII = ("equilibrium", "r_a")
#: whose clearance fades a residual (:class:`ResidualConfig`)
FADES = ("own", "formation")


#: the physical range [lo, hi] of every numeric field, by dataclass and field [SI units]; a value
#: outside it is refused (it would overflow, underflow or turn the simulation into NaN)
RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "EnvConfig": {"a_max": (1e-3, 1e3), "v_max": (1e-3, 1e3), "substeps": (1, 100), "floor_length": (1e-3, 1e3),
                  "mass": (1e-3, 1e4), "gravity": (0.0, 100.0), "drag_coeff": (0.0, 1e3),
                  "formation_tol": (1e-4, 1e3), "hold_time": (1e-3, 1e4), "stall_speed": (1e-4, 1e3),
                  "stall_time": (1e-3, 1e4), "goal_radius": (1e-3, 1e3), "num_obstacle_obs": (0, 64),
                  "pos_scale": (1e-2, 1e4), "max_obstacles": (0, 256), "dt": (1e-4, 1.0), "horizon": (1e-4, 1e5),
                  "r_drone": (1e-3, 10.0)},
    "Gains": {"r_a": (1e-3, 100.0), "k_s": (0.0, 1e4), "k_r": (0.0, 1e4), "k_t": (0.0, 1e4), "k_m": (0.0, 1e4),
              "d": (1e-3, 1e3), "k_v": (0.0, 1e4), "k_o": (0.0, 1e4), "delta0": (1e-6, 100.0), "k_p": (0.0, 1e4),
              "k_pv": (0.0, 1e4), "k_n": (0.0, 1e4), "attraction_max": (1e-3, 1e12), "k_f": (0.0, 1e4),
              "e_f": (0.0, 100.0), "f_min": (1e-3, 1.0)},
    "RewardWeights": {"formation": (0.0, 1e6), "collision": (0.0, 1e6), "progress": (0.0, 1e6), "effort": (0.0, 1e6),
                      "residual": (0.0, 1e6)},
    "ResidualConfig": {"scale": (1e-6, 1e3), "gate": (0.0, 100.0)},
    "SafetyConfig": {"margin": (0.0, 10.0), "brake": (1e-3, 1.0), "iterations": (1, 1000)},
}
#: fields that hold a count (an int; an integral float such as 8.0 is taken as 8, 8.7 is refused)
INT_FIELDS = ("substeps", "num_obstacle_obs", "max_obstacles", "iterations")


def _check_types(obj: Any) -> None:
    """Every ranged field of ``obj`` is a number (not a string or bool) and a count an int (an
    integral float becomes that int); ``ValueError`` naming the field otherwise. ``None`` passes
    (the optional overrides)."""
    cls = type(obj).__name__
    for name in RANGES.get(cls, {}):
        v = getattr(obj, name)
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{cls}.{name} must be a number, got {v!r} ({type(v).__name__})")
        if name in INT_FIELDS and isinstance(v, float):
            if not (math.isfinite(v) and v.is_integer()):
                raise ValueError(f"{cls}.{name} must be an integer, got {v!r}")
            object.__setattr__(obj, name, int(v))


def _check_ranges(obj: Any) -> None:
    """Every ranged field of ``obj`` lies in its :data:`RANGES` entry (after :func:`_check_types`
    and the sign checks, whose messages come first)."""
    cls = type(obj).__name__
    for name, (lo, hi) in RANGES.get(cls, {}).items():
        v = getattr(obj, name)
        if v is not None and not lo <= v <= hi:
            raise ValueError(f"{cls}.{name} must be in [{lo:g}, {hi:g}], got {v!r}")


def _check_finite(obj: Any) -> None:
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, bool):
            continue
        if isinstance(v, (int, float)) and not math.isfinite(v):
            raise ValueError(f"{type(obj).__name__}.{f.name} must be finite, got {v!r}")


def _check_nonneg(obj: Any, names: tuple[str, ...]) -> None:
    for n in names:
        v = getattr(obj, n)
        if v < 0:
            raise ValueError(f"{type(obj).__name__}.{n} must be >= 0, got {v!r}")


def _check_pos(obj: Any, names: tuple[str, ...]) -> None:
    for n in names:
        v = getattr(obj, n)
        if not v > 0:
            raise ValueError(f"{type(obj).__name__}.{n} must be > 0, got {v!r}")


class _Serialisable:
    """Mixin: ``to_dict`` / ``from_dict`` with unknown-key detection."""

    def to_dict(self) -> dict:
        out = {}
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, _Serialisable) else v
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]):
        if not isinstance(data, Mapping):
            raise ValueError(f"{cls.__name__}: expected a mapping, got {type(data).__name__}")
        known = {f.name: f for f in fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise KeyError(f"{cls.__name__}: unknown field(s) {unknown}; valid fields are {sorted(known)}")
        kwargs = {}
        for name, value in data.items():
            sub = _NESTED.get((cls.__name__, name))
            kwargs[name] = sub.from_dict(value) if sub is not None and isinstance(value, Mapping) else value
        return cls(**kwargs)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class Gains(_Serialisable):
    """Formation and avoidance gains [SI units] (docs/design.md).

    The env is the one source of truth: the core's virtual leader and every expert built without
    explicit gains act with ``EnvConfig.gains`` (:func:`check_gains`).

    Attributes:
        r_a: formation radius [m].
        k_s: attraction of a follower to the leader's sphere, F = -k_s d (|d|² - r_a²).
        k_r: inter-drone Coulomb repulsion gain (charges q = 1).
        k_t: leader-target attraction gain [1/s²].
        k_m: leader damping [1/s].
        d: switching distance of the leader's conic attraction [m].
        k_v: follower relative-velocity damping [1/s]; 0 reproduces the paper's undamped law.
        k_o: barrier gain of the obstacle/floor repulsion [m/s²].
        delta0: influence region on the normalised clearance δ (δ < δ0).
        k_p: slot-tracking gain of the leader-follower baseline [1/s²].
        k_pv: velocity gain of the leader-follower baseline [1/s].
        k_n: approach damping inside an influence region, −k_n·min(v·n̂, 0)·n̂ [1/s]; 0 is the
            paper's law (see the module docstring for why it is on by default).
        attraction_max: norm cap of the follower attraction F_na [m/s²]; a huge value is the
            paper's unbounded cubic law.
        undamped_sense: pick the vortex sense on entry from the desired force without its
            damping term (F_na + F_rn for a follower, F_a for the leader); False is the paper's
            literal t·F_des > 0 (see :func:`vapf_env.laws.avoidance` for why).
        k_f, e_f, f_min: the ``composite`` leader's formation feedback: its attraction F_a is
            scaled by g = max(f_min, 1 / (1 + k_f·max(E − e_f, 0))), E the formation error [m] of
            the current state, so that it slows while its formation is out of shape
            (:func:`vapf_env.laws.formation_feedback`); k_f [1/m] = 0 turns it off. No other
            leader mode or expert reads them.
    """

    r_a: float = 1.0
    k_s: float = 5.0
    k_r: float = 4.0
    k_t: float = 2.0
    k_m: float = 1.5
    d: float = 2.0
    k_v: float = 3.0
    k_o: float = 5.0
    delta0: float = 1.5
    k_p: float = 9.0
    k_pv: float = 6.0
    k_n: float = 6.0
    attraction_max: float = 6.0
    undamped_sense: bool = True
    k_f: float = 3.0
    e_f: float = 0.1
    f_min: float = 0.5

    def __post_init__(self) -> None:
        _check_types(self)
        _check_finite(self)
        _check_pos(self, ("r_a", "d", "delta0", "attraction_max", "f_min"))
        _check_nonneg(self, ("k_s", "k_r", "k_t", "k_m", "k_v", "k_o", "k_p", "k_pv", "k_n", "k_f", "e_f"))
        if not isinstance(self.undamped_sense, bool):
            raise ValueError(f"Gains.undamped_sense must be a bool, got {self.undamped_sense!r}")
        _check_ranges(self)


def check_gains(explicit: "Gains | None", env: "Gains", who: str) -> "Gains":
    """The gains an expert acts with in an env whose gains are ``env``: ``env`` when ``explicit`` is
    None (one source of truth), else ``explicit`` when it equals ``env``. Raises ``ValueError``
    naming the fields that differ (an expert and its env must not disagree silently)."""
    if explicit is None or explicit is env:
        return env
    if not isinstance(explicit, Gains):
        raise TypeError(f"{who}: gains must be a vapf_env.config.Gains or None, got {type(explicit).__name__}")
    if explicit == env:
        return env
    diff = [f"{f.name}={getattr(explicit, f.name)!r} (env {getattr(env, f.name)!r})" for f in fields(Gains)
            if getattr(explicit, f.name) != getattr(env, f.name)]
    raise ValueError(f"{who}: its explicit gains differ from the env's in {', '.join(diff)}; build the expert "
                     f"without gains to act with the env's, or set them on the env (e.g. parallel_env(..., k_o=...))")


#: reward weights removed from :class:`RewardWeights` (abandoned experiments; git tag v0.1-lab has
#: them). A saved config may still name one with the value 0, which is what they all defaulted to.
REMOVED_REWARD_WEIGHTS = ("radial", "residual_l1", "slot")


@dataclass(frozen=True)
class RewardWeights(_Serialisable):
    """Weights of the shaped reward (see docs/design.md).

    r_n = -formation·E - collision·[collided] + progress·Δ(leader distance to target)/(v_max·dt)
          - effort·|a_n|² [- residual·|applied_n − expert_n|² in residual mode]

    ``E`` is the formation error [m] (shared by the followers), ``a_n`` follower n's normalised
    action (applied μ / a_max) and the progress term the decrease of the leader-target distance
    during the step, divided by ``v_max·dt`` so that it lies in [-1, 1]. The residual term is
    subtracted by the residual adapters only, on the correction they applied
    (:func:`vapf_env.residual.residual_penalty`).

    At these defaults and γ = 0.99 a collision, which ends the episode, costs about as much as the
    expert's discounted formation error (docs/design.md, "Known limitations"): PPO from scratch
    learns to crash, and ``collision`` 100 (with or without ``formation`` 0.1) did not stop it at
    20M lane-steps (docs/residual-learning.md, "From scratch").
    """

    formation: float = 1.0
    collision: float = 10.0
    progress: float = 0.5
    effort: float = 0.01
    residual: float = 0.1

    def __post_init__(self) -> None:
        _check_types(self)
        _check_finite(self)
        _check_nonneg(self, ("formation", "collision", "progress", "effort", "residual"))
        _check_ranges(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "RewardWeights":
        """As :meth:`_Serialisable.from_dict`; the keys of :data:`REMOVED_REWARD_WEIGHTS` are
        accepted with the value 0 (and dropped), so that configs written before their removal
        load; any other value raises ``ValueError`` naming the key."""
        if isinstance(data, Mapping) and any(k in data for k in REMOVED_REWARD_WEIGHTS):
            data = dict(data)
            for key in REMOVED_REWARD_WEIGHTS:
                if key in data:
                    value = data.pop(key)
                    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != 0:
                        raise ValueError(
                            f"RewardWeights.{key}={value!r}: this reward term was removed; only 0 is accepted "
                            f"(reproduce runs that used it with git tag v0.1-lab)")
        return super().from_dict(data)


@dataclass(frozen=True)
class EnvConfig(_Serialisable):
    """Simulator configuration; scenario-specific values (dt, horizon, floor, r_drone) live
    in :class:`vapf_env.scenarios.Scenario` and may be overridden here when not ``None``.

    Attributes:
        a_max: norm limit of the virtual acceleration μ [m/s²]; actions are scaled by it.
        v_max: norm limit of every drone's speed [m/s].
        substeps: semi-implicit Euler substeps per env step.
        envelope: ``"ellipsoid"`` (minimum-volume, default) or ``"sphere"`` (circumscribed).
        leader: virtual leader controller: ``"composite"`` (the side shared per obstacle cluster,
            docs/design.md), ``"composite-paper"`` (the paper's per-cylinder latch as published),
            ``"conventional"``, ``"rigid"``
            (envelopes inflated by r_a) or ``"agent"`` (an RL agent named ``"leader"``).
        floor_length: ℓ_f of the floor clearance δ_f = (z - r_drone)/ℓ_f [m].
        mass: drone mass for the aircraft mapping [kg].
        gravity: g [m/s²].
        drag_coeff: c_D of the drag D = c_D V² [kg/m].
        formation_tol: ε_f of the reconfiguration and success tests [m].
        formation_radius: the radius of the template the formation error is scored against (and
            leader-follower's slots and the edge-on teacher's shape are built on):
            ``"equilibrium"`` (default: the follower law's own equilibrium radius for the env's N,
            :func:`vapf_env.metrics.equilibrium_radius`) or ``"r_a"`` (the gain r_a, as scored
            before 0.3: reproduces those figures).
        hold_time: how long E ≤ ε_f must hold for reconfiguration [s].
        stall_speed: speed under which an agent counts as stalled [m/s].
        stall_time: stall duration that counts as one local minimum [s].
        goal_radius: leader-target distance of success and stall exemption [m].
        num_obstacle_obs: K, nearest obstacles in each observation.
        pos_scale: length scale that normalises positions in observations [m].
        max_obstacles: pad every lane to this many obstacles (None: the scenario's maximum).
        dt, horizon, floor, r_drone: overrides of the scenario's values (None keeps them).
        gains: the formation gains of the env's virtual leader and of every expert acting in the
            env without explicit gains (one source of truth).
        reward: the reward weights.
    """

    a_max: float = 6.0
    v_max: float = 3.0
    substeps: int = 1
    envelope: str = "ellipsoid"
    leader: str = "composite"
    floor_length: float = 0.5
    mass: float = 1.0
    gravity: float = 9.81
    drag_coeff: float = 0.05
    formation_tol: float = 0.2
    formation_radius: str = "equilibrium"
    hold_time: float = 1.0
    stall_speed: float = 0.05
    stall_time: float = 2.0
    goal_radius: float = 0.5
    num_obstacle_obs: int = 4
    pos_scale: float = 5.0
    max_obstacles: int | None = None
    dt: float | None = None
    horizon: float | None = None
    floor: bool | None = None
    r_drone: float | None = None
    gains: Gains = field(default_factory=Gains)
    reward: RewardWeights = field(default_factory=RewardWeights)

    def __post_init__(self) -> None:
        if isinstance(self.gains, Mapping):
            object.__setattr__(self, "gains", Gains.from_dict(self.gains))
        if isinstance(self.reward, Mapping):
            object.__setattr__(self, "reward", RewardWeights.from_dict(self.reward))
        if not isinstance(self.gains, Gains):
            raise ValueError(f"EnvConfig.gains must be a Gains, got {type(self.gains).__name__}")
        if not isinstance(self.reward, RewardWeights):
            raise ValueError(f"EnvConfig.reward must be a RewardWeights, got {type(self.reward).__name__}")
        _check_types(self)
        _check_finite(self)
        _check_pos(self, ("a_max", "v_max", "substeps", "floor_length", "mass", "formation_tol",
                          "hold_time", "stall_speed", "stall_time", "goal_radius", "pos_scale"))
        _check_nonneg(self, ("gravity", "drag_coeff", "num_obstacle_obs"))
        if not isinstance(self.substeps, int) or isinstance(self.substeps, bool):
            raise ValueError(f"EnvConfig.substeps must be an int, got {self.substeps!r}")
        if self.envelope not in ENVELOPES:
            raise ValueError(f"EnvConfig.envelope must be one of {ENVELOPES}, got {self.envelope!r}")
        if self.leader not in LEADER_MODES:
            raise ValueError(f"EnvConfig.leader must be one of {LEADER_MODES}, got {self.leader!r}")
        if self.formation_radius not in FORMATION_RADII:
            raise ValueError(f"EnvConfig.formation_radius must be one of {FORMATION_RADII}, "
                             f"got {self.formation_radius!r}")
        for name in ("dt", "horizon", "r_drone"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"EnvConfig.{name} must be > 0, got {v!r}")
        if self.max_obstacles is not None and self.max_obstacles < 0:
            raise ValueError(f"EnvConfig.max_obstacles must be >= 0, got {self.max_obstacles!r}")
        for name in ("envelope", "leader", "formation_radius"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"EnvConfig.{name} must be a string, got {getattr(self, name)!r}")
        if self.floor is not None and not isinstance(self.floor, bool):
            raise ValueError(f"EnvConfig.floor must be true, false or None, got {self.floor!r}")
        _check_ranges(self)

    # ------------------------------------------------------------------ files
    def to_json(self, path: str | Path | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=2, sort_keys=True)
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def from_file(cls, path: str | Path) -> "EnvConfig":
        """Load from a ``.json`` or ``.yaml``/``.yml`` file."""
        path = Path(path)
        text = path.read_text()
        try:
            if path.suffix in (".yaml", ".yml"):
                import yaml

                data = yaml.safe_load(text)
            else:
                data = json.loads(text)
            return cls.from_dict(data)
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{path}: invalid EnvConfig: {exc}") from exc

    @classmethod
    def from_overrides(cls, base: "EnvConfig | None" = None, **overrides: Any) -> "EnvConfig":
        """Build a config from keyword overrides; gain names (``k_o=...``) and reward names
        (``reward_collision=...``) are routed to the nested dataclasses."""
        base = base or cls()
        top = {f.name for f in fields(cls)}
        gain_names = {f.name for f in fields(Gains)}
        reward_names = {f"reward_{f.name}" for f in fields(RewardWeights)}
        direct, gains, reward = {}, {}, {}
        for k, v in overrides.items():
            if k in top:
                direct[k] = v
            elif k in gain_names:
                gains[k] = v
            elif k in reward_names:
                reward[k[len("reward_"):]] = v
            else:
                raise KeyError(
                    f"unknown env option {k!r}; valid options are {sorted(top)}, the gains "
                    f"{sorted(gain_names)} and the reward weights {sorted(reward_names)}"
                )
        cfg = dataclasses.replace(base, **direct)
        if gains:
            cfg = dataclasses.replace(cfg, gains=dataclasses.replace(cfg.gains, **gains))
        if reward:
            cfg = dataclasses.replace(cfg, reward=dataclasses.replace(cfg.reward, **reward))
        return cfg


@dataclass(frozen=True)
class ResidualConfig(_Serialisable):
    """How a residual action is added to the expert's, shared by every residual adapter, the
    residual policies and the teacher (docs/residual-learning.md).

    With the expert's normalised action e ``(3,)`` and the residual a ``(3,)`` of a follower,

        applied = clip(e + scale · w · clip(a, -1, 1), -1, 1)  (per component),

    w = clip(δ / gate, 0, 1), δ the smallest normalised clearance to an active obstacle of the
    follower itself (``fade="own"``) or of any follower of its environment (``fade="formation"``:
    one weight for the formation); w = 1 where ``gate`` = 0. The residual fades out near cylinders
    and is 0 on an envelope; a zero residual is the expert bit for bit.

    Attributes:
        scale: residual scale, > 0 (normalised action per unit of residual).
        gate: normalised clearance δ below which the residual fades, >= 0 (0: no fade).
        fade: ``"own"`` or ``"formation"`` (see above).

    The defaults are the recipe of the shipped ``models/residual_ppo.zip``.
    """

    scale: float = 0.8
    gate: float = 1.5
    fade: str = "formation"

    def __post_init__(self) -> None:
        for name in ("scale", "gate"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"ResidualConfig.{name} must be a number, got {v!r}")
            object.__setattr__(self, name, float(v))
        _check_types(self)
        _check_finite(self)
        _check_pos(self, ("scale",))
        _check_nonneg(self, ("gate",))
        if self.fade not in FADES:
            raise ValueError(f"ResidualConfig.fade must be one of {FADES}, got {self.fade!r}")
        _check_ranges(self)


@dataclass(frozen=True)
class SafetyConfig(_Serialisable):
    """The braking-feasibility safety filter of :mod:`vapf_env.safety` (docs/design.md, "Safety
    filter"), used by the env-side safety wrappers of :mod:`vapf_env.wrappers`,
    :class:`vapf_env.vec_env.VecFormationEnv` (``safety=``) and ``vapf-eval --safety``. Nothing
    filters unless one of those is asked to: the envs are unfiltered by default.

    Attributes:
        margin: clearance [m] kept beyond the physical contact (the drone's sphere touching a
            cylinder, the floor or another drone), >= 0.
        brake: a_brake / a_max in (0, 1]: the deceleration the filter plans to stop with; the rest
            of a_max is the slack for curvature and for several constraints at once (0.7 < 1/√2: two
            constraints with orthogonal normals, a cylinder's side and the floor, fit in a_max together).
        pairs: also keep drone-drone braking feasibility (each drone of a pair takes half of it).
        iterations: Dykstra sweeps over the constraints of one drone (int >= 1).
        enabled: False makes the filter the identity (the wrappers still report their info keys):
            an A/B switch inside one wrapped env.
    """

    margin: float = 0.05
    brake: float = 0.7
    pairs: bool = True
    iterations: int = 50
    enabled: bool = True

    def __post_init__(self) -> None:
        for name in ("pairs", "enabled"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"SafetyConfig.{name} must be a bool, got {getattr(self, name)!r}")
        _check_types(self)
        _check_finite(self)
        _check_nonneg(self, ("margin",))
        _check_pos(self, ("brake", "iterations"))
        object.__setattr__(self, "margin", float(self.margin))
        object.__setattr__(self, "brake", float(self.brake))
        _check_ranges(self)


_NESTED = {("EnvConfig", "gains"): Gains, ("EnvConfig", "reward"): RewardWeights}
