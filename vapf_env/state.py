"""The batched simulation state: one frozen dataclass of arrays.

A :class:`State` and its arrays are never modified in place: a step makes a new State (most
arrays new, the rest carried). That is what lets a state memoise its obstacle envelopes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import laws
from .config import EnvConfig
from .scenarios import TargetPath
from .validation import all_finite

__all__ = ["State"]


#: each array field of a :class:`State`: (its dtype, its axes: "B", "N", "M" or a length)
ARRAY_FIELDS = {
    "pos": (np.dtype(np.float64), ("B", "N", 3)), "vel": (np.dtype(np.float64), ("B", "N", 3)),
    "leader_pos": (np.dtype(np.float64), ("B", 3)), "leader_vel": (np.dtype(np.float64), ("B", 3)),
    "target_pos": (np.dtype(np.float64), ("B", 3)), "target_vel": (np.dtype(np.float64), ("B", 3)),
    "obstacle_center": (np.dtype(np.float64), ("B", "M", 3)), "obstacle_vel": (np.dtype(np.float64), ("B", "M", 3)),
    "obstacle_radius": (np.dtype(np.float64), ("B", "M")), "obstacle_height": (np.dtype(np.float64), ("B", "M")),
    "obstacle_active": (np.dtype(bool), ("B", "M")), "time": (np.dtype(np.float64), ("B",)),
    "step": (np.dtype(np.int64), ("B",)), "episode_id": (np.dtype(np.int64), ("B",)),
    "leader_latch": (np.dtype(np.int8), ("B", "M")),
}
#: the dtype of each array field
ARRAY_DTYPES = {name: dtype for name, (dtype, _) in ARRAY_FIELDS.items()}


@dataclass(frozen=True)
class State:
    """Batched simulation state of B lanes, N followers, M (padded) obstacles.

    Attributes:
        pos, vel: ``(B, N, 3)`` follower position [m] and velocity [m/s].
        leader_pos, leader_vel: ``(B, 3)`` virtual leader.
        target_pos, target_vel: ``(B, 3)`` target, from its trajectory at ``time``.
        obstacle_center, obstacle_vel: ``(B, M, 3)`` [m], [m/s]; obstacle_radius, obstacle_height:
        ``(B, M)`` [m]; obstacle_active: ``(B, M)`` bool (padding is inactive).
        time: ``(B,)`` [s]; step: ``(B,)`` int64; episode_id: ``(B,)`` int64, bumped at every lane
        reset (experts use it to clear their latches).
        leader_latch: ``(B, M)`` int8, the env leader's plane/sense latch (codes of :mod:`vapf_env.laws`).
        target: the target trajectories; config: the resolved :class:`EnvConfig`.
    """

    pos: np.ndarray
    vel: np.ndarray
    leader_pos: np.ndarray
    leader_vel: np.ndarray
    target_pos: np.ndarray
    target_vel: np.ndarray
    obstacle_center: np.ndarray
    obstacle_vel: np.ndarray
    obstacle_radius: np.ndarray
    obstacle_height: np.ndarray
    obstacle_active: np.ndarray
    time: np.ndarray
    step: np.ndarray
    episode_id: np.ndarray
    leader_latch: np.ndarray
    target: TargetPath
    config: EnvConfig
    #: the memo of :meth:`obstacle_field`, by ``inflate``: not part of the state (not an argument,
    #: not compared or shown; every new State from ``replace`` starts with an empty one; the
    #: States of steps whose obstacles did not move share one, :meth:`stepped`)
    _obstacle_fields: dict = dataclasses.field(default_factory=dict, init=False, repr=False, compare=False)
    #: the memo of :meth:`region_free`, by δ0: this State's own (every new State starts with an empty one)
    _region_free: dict = dataclasses.field(default_factory=dict, init=False, repr=False, compare=False)

    def contiguous(self) -> "State":
        """This state with every array a writeable, aligned, C-contiguous ndarray of its field's
        dtype (:data:`ARRAY_DTYPES`): ``self`` where they all are (every state the core makes),
        else a new State with copies of the others. The core takes a state assigned to it this
        way: the numba kernels are compiled for such arrays, and a Fortran-ordered, strided,
        read-only or float32 one would make numba compile every kernel that reads it anew."""
        changes = {}
        for name, dtype in ARRAY_DTYPES.items():
            x = getattr(self, name)
            if not (x.__class__ is np.ndarray and x.dtype == dtype and x.flags.carray):
                changes[name] = np.array(x, dtype=dtype, order="C")
        return self.replace(**changes) if changes else self

    def check_fits(self, b: int, n: int, m: int, who: str = "state") -> None:
        """Raise ValueError naming the field where an array has not the shape of B = ``b`` lanes,
        N = ``n`` followers and M = ``m`` obstacles (:data:`ARRAY_FIELDS`) or a float array holds
        NaN or inf."""
        sizes = {"B": b, "N": n, "M": m}
        for name, (dtype, axes) in ARRAY_FIELDS.items():
            x = np.asarray(getattr(self, name))
            shape = tuple(sizes.get(a, a) for a in axes)
            if x.shape != shape:
                raise ValueError(f"{who}: {name} must have shape {shape} (B, N, M = {b}, {n}, {m}), got {x.shape}")
            if x.dtype.kind == "f" and not all_finite(x):
                raise ValueError(f"{who}: {name} contains NaN or inf")

    @property
    def num_envs(self) -> int:
        return self.pos.shape[0]

    @property
    def num_followers(self) -> int:
        return self.pos.shape[1]

    @property
    def num_obstacles(self) -> int:
        return self.obstacle_radius.shape[1]

    def obstacle_field(self, inflate: float = 0.0) -> laws.ObstacleField:
        """Envelopes of the obstacles under the env's envelope shape, semi-axes + ``inflate`` [m]
        (:func:`vapf_env.laws.obstacle_field`).

        Memoised per state and ``inflate`` in :attr:`_obstacle_fields`. The core, which builds
        every state it steps to, records there the fields it computed with its backend
        (:meth:`remember_obstacle_field`); any other ``inflate`` is computed here by the numpy
        reference, with the same result."""
        memo = self._obstacle_fields
        hit = memo.get(inflate)
        if hit is None:
            c = self.config
            key = float(inflate)
            hit = memo[key] = laws.obstacle_field(
                self.obstacle_center, self.obstacle_radius, self.obstacle_height, self.obstacle_active,
                r_drone=c.r_drone, floor=c.floor, envelope=c.envelope, inflate=key)
        return hit

    def remember_obstacle_field(self, inflate: float, field: laws.ObstacleField) -> None:
        """Record ``field`` as this state's ``obstacle_field(inflate)``. For the code that builds
        the state and has computed its envelopes already (the core, with its backend): ``field``
        must be what :meth:`obstacle_field` would compute (bit for bit; it is not checked)."""
        self._obstacle_fields[float(inflate)] = field

    def region_free(self, delta0: float) -> np.ndarray | None:
        """``(B, N)`` bool, or None where not known: True where a follower is clear of every
        influence region δ < ``delta0`` of :meth:`obstacle_field` (``inflate`` 0) by the kernels' own
        division-free test (``vapf_env._numba.laws._surely_outside``: each obstacle's term of the
        avoidance law is an exact zero there, and the follower is outside every cluster's region).
        The numba backend's step records it for the states it makes (it is a by-product of the
        influence test of the metrics), and the composite expert's kernels then skip those pairs;
        nothing else needs it, and None only means "test the pairs"."""
        return self._region_free.get(float(delta0))

    def remember_region_free(self, delta0: float, free: np.ndarray) -> None:
        """Record ``free`` as this state's :meth:`region_free` for ``delta0``: for the code that
        built the state and has tested its pairs already (the core's step); it must be what that
        test gives (its values are not checked; its shape and dtype are)."""
        if not (isinstance(free, np.ndarray) and free.dtype == np.bool_ and free.shape == self.pos.shape[:2]):
            raise ValueError(f"region_free must be a bool array of shape {self.pos.shape[:2]}, got "
                             f"{getattr(free, 'dtype', type(free).__name__)} {np.shape(free)}")
        self._region_free[float(delta0)] = free

    def replace(self, **changes: Any) -> "State":
        """``dataclasses.replace(self, **changes)``: a new State with the named fields changed (the
        rest carried), without ``dataclasses.replace``'s per-call field introspection."""
        if not changes.keys() <= _FIELD_SET:
            return dataclasses.replace(self, **changes)  # raises the usual TypeError
        new = object.__new__(State)
        d = new.__dict__  # what the generated __init__ stores, field by field
        d.update(self.__dict__)
        d.update(changes)
        d["_obstacle_fields"] = {}
        d["_region_free"] = {}
        return new

    def stepped(self, pos, vel, leader_pos, leader_vel, target_pos, target_vel, obstacle_center, time, step,
                leader_latch, fields: dict | None = None) -> "State":
        """:meth:`replace` of the ten arrays a step makes (positional: the step's fast path).
        ``fields``: the envelopes' memo the new State shares, where its obstacles are this State's
        (the same arrays: the obstacles did not move), else None (a new, empty one)."""
        new = object.__new__(State)
        d = new.__dict__
        d.update(self.__dict__)
        d["pos"], d["vel"], d["leader_pos"], d["leader_vel"] = pos, vel, leader_pos, leader_vel
        d["target_pos"], d["target_vel"], d["obstacle_center"], d["time"] = target_pos, target_vel, obstacle_center, time
        d["step"], d["leader_latch"] = step, leader_latch
        d["_obstacle_fields"] = {} if fields is None else fields
        d["_region_free"] = {}
        return new


_FIELD_SET = frozenset(f.name for f in dataclasses.fields(State) if f.init)
