"""The force laws (docs/design.md) as pure batched numpy functions: the reference.

This is where the laws are defined. The env's virtual leader (:func:`leader_control`) and
the experts in ``agents/`` are compositions of the functions here, called through the
backend the process or the core chose (:mod:`vapf_env.backend`): the numpy backend calls
these functions, the numba backend their compiled twins in :mod:`vapf_env._numba`, which
equal them (bit for bit or to 1e-10, see ``tests/envs/test_kernels.py``).

Shapes: ``B`` lanes (environments), ``A`` agents evaluated together (followers,
or the leader as ``A = 1``), ``M`` obstacles. Vectors have a trailing axis of 3
(x, y, z; z up). All forces are accelerations in m/s² (unit mass).

Latch codes (:data:`LATCH_NONE` ...) record the plane and sense that a drone
chose when it entered an obstacle's influence region; the flag :data:`LATCH_ESCAPED` marks a code
that a stall escape set (:func:`escape_latch`), and ``latch & LATCH_CODE`` is the code itself.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .config import Gains

__all__ = [
    "LATCH_NONE", "LATCH_H_POS", "LATCH_H_NEG", "LATCH_V_POS", "LATCH_V_NEG",
    "ObstacleField", "norm", "clip_norm", "normalised", "leader_force", "follower_force",
    "envelope_axes", "obstacle_field", "clearance", "floor_clearance", "barrier",
    "travel_direction", "horizontal_tangent", "vertical_tangent", "choose_avoidance",
    "update_latch", "avoidance", "leader_control", "formation_feedback", "any_inside", "LAW_MODES", "LATCH_ESCAPED", "LATCH_CODE",
    "law_options", "escape_trigger", "stall_step", "escape_latch", "LATCH_PASS", "STRAGGLER_RADIUS",
]

#: the leader modes :func:`leader_control` runs (an agent leader has no law)
LAW_MODES = ("composite", "composite-paper", "conventional", "rigid")

LATCH_NONE = 0
LATCH_H_POS = 1  # horizontal vortex, counter-clockwise seen from above
LATCH_H_NEG = 2  # horizontal vortex, clockwise
LATCH_V_POS = 3  # vertical vortex, over the top
LATCH_V_NEG = 4  # vertical vortex, under the bottom
LATCH_PASS = 5  # latched, rotation off: a cluster whose way to the goal is clear (vapf_env.clusters)
LATCH_CODE = 7  # mask of the code in a latch entry
LATCH_ESCAPED = 8  # flag: a stall escape set this code


def law_options(mode: str) -> tuple[bool, bool, bool]:
    """(keep_vertical, escapes, unit_heading) of the leader mode or expert law ``mode``: ``composite``
    (which also shares its side per obstacle cluster, :mod:`vapf_env.clusters`) keeps its vertical
    senses (:func:`avoidance`), escapes stalls (:func:`escape_latch`) and takes its heading as h/|h|
    (:func:`travel_direction`); the paper's law (``composite-paper``), the rigid leader and the
    conventional APF do none of these."""
    return (True, True, True) if mode == "composite" else (False, False, False)

CLEARANCE_FLOOR = 1e-3  # δ is clipped below at this value
_EPS = 1e-12


def norm(x: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis of length 3, written out so that it is
    bit-identical for any batch size. ``(..., 3) -> (...)``."""
    return np.sqrt(x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1] + x[..., 2] * x[..., 2])


def clip_norm(x: np.ndarray, limit: float) -> np.ndarray:
    """Scale vectors ``(..., 3)`` whose norm exceeds ``limit`` back onto the ball."""
    n = norm(x)
    scale = np.where(n > limit, limit / np.maximum(n, _EPS), 1.0)
    return x * scale[..., None]


def check_limit(limit) -> None:
    """``ValueError`` unless ``limit`` (of :func:`normalised`) is a finite number > 0."""
    if isinstance(limit, bool) or not isinstance(limit, (float, int, np.floating, np.integer)) or not (
            0 < limit < np.inf):
        raise ValueError(f"normalised: limit must be a finite number > 0, got {limit!r}")


def normalised(x: np.ndarray, limit: float) -> np.ndarray:
    """``clip_norm(x, limit) / limit``: accelerations ``(..., 3)`` [m/s²] as actions of norm ≤ 1,
    (a new array). ``limit`` must be a finite number > 0."""
    check_limit(limit)
    out = clip_norm(x, limit)
    out /= limit
    return out


# ----------------------------------------------------------------------------- formation
def leader_force(p_l, v_l, p_t, v_t, gains: Gains, *, with_lean: bool = False, feedback=None):
    """Leader law F_l = F_a + F_dam (conic far branch, docs/design.md).

    Args: p_l, v_l, p_t, v_t: ``(B, 3)`` leader / target position [m] and velocity [m/s].
        with_lean: also return the attraction F_a, the leader's undamped "lean" that picks the
            vortex sense (see :func:`avoidance`).
        feedback: None, or ``(B,)`` factors g that scale F_a (:func:`formation_feedback`).
    Returns: ``(B, 3)`` acceleration [m/s²], or (F_l, F_a) with ``with_lean``.
    """
    e = p_l - p_t
    d_lt = norm(e)
    far = d_lt >= gains.d
    scale = np.where(far, gains.d / np.maximum(d_lt, _EPS), 1.0)
    f_a = -gains.k_t * e * scale[..., None]
    if feedback is not None:
        f_a = f_a * feedback[..., None]
    f_dam = -gains.k_m * (v_l - v_t)
    return (f_a + f_dam, f_a) if with_lean else f_a + f_dam


def formation_feedback(error, gains: Gains):
    """The ``composite`` leader's formation feedback: the factor g = max(f_min, 1 / (1 + k_f ·
    max(E − e_f, 0))) on its attraction F_a, ``(B,)`` from the formation error E ``(B,)`` [m] of
    the current state, so that the virtual leader slows while its formation is out of shape (and
    not below f_min of its pull: a formation held apart by obstacles must not hold the leader
    still). None where ``gains.k_f`` is 0 (off) or ``error`` is None."""
    if error is None or gains.k_f == 0.0:
        return None
    error = np.asarray(error, dtype=np.float64)
    return np.maximum(gains.f_min, 1.0 / (1.0 + gains.k_f * np.maximum(error - gains.e_f, 0.0)))


def follower_force(p, v, p_l, v_l, gains: Gains, *, with_lean: bool = False):
    """Follower desired force F_des = F_na + F_rn + F_vn (docs/design.md).

    Args:
        p, v: ``(B, N, 3)`` follower positions [m] and velocities [m/s].
        p_l, v_l: ``(B, 3)`` leader position and velocity.
        with_lean: also return the undamped part F_na + F_rn, the follower's "lean" that
            picks the vortex sense (see :func:`avoidance`).
    Returns: ``(B, N, 3)`` acceleration [m/s²], or (F_des, F_na + F_rn) with ``with_lean``.
    """
    rel = p - p_l[:, None, :]
    sq = rel[..., 0] ** 2 + rel[..., 1] ** 2 + rel[..., 2] ** 2
    # the paper's cubic attraction, norm-capped at attraction_max (see Gains)
    f_na = clip_norm(-gains.k_s * rel * (sq - gains.r_a**2)[..., None], gains.attraction_max)
    # Coulomb repulsion: sum over i != n of (p_n - p_i)/|p_n - p_i|^3, diagonal masked.
    diff = p[:, :, None, :] - p[:, None, :, :]  # (B, N, N, 3)
    r2 = diff[..., 0] ** 2 + diff[..., 1] ** 2 + diff[..., 2] ** 2
    n = p.shape[1]
    eye = np.eye(n, dtype=bool)
    rc = np.maximum(r2, _EPS)
    inv3 = np.where(eye, 0.0, 1.0 / (rc * np.sqrt(rc)))
    w = diff * inv3[..., None]
    lean = f_na + gains.k_r * _sum_axis2(w)
    f_vn = -gains.k_v * (v - v_l[:, None, :])
    return (lean + f_vn, lean) if with_lean else lean + f_vn


def _sum_axis2(x: np.ndarray) -> np.ndarray:
    """Sum over axis 2 by explicit sequential adds (batch-size independent rounding)."""
    out = x[:, :, 0].copy()
    for k in range(1, x.shape[2]):
        out += x[:, :, k]
    return out


# ----------------------------------------------------------------------------- geometry
class ObstacleField(NamedTuple):
    """Obstacle envelopes as the laws see them.

    center: ``(B, M, 3)`` [m]; a, b: ``(B, M)`` horizontal / vertical semi-axes [m];
    active: ``(B, M)`` bool; under_allowed: ``(B, M)`` bool (vertical vortex may pass below).
    """

    center: np.ndarray
    a: np.ndarray
    b: np.ndarray
    active: np.ndarray
    under_allowed: np.ndarray


def envelope_axes(radius, height, r_drone: float, envelope: str = "ellipsoid", inflate: float = 0.0):
    """Semi-axes (a, b) of the envelope of the inflated cylinder (docs/design.md).

    ``ellipsoid``: a = √(3/2)(r + r_drone), b = √3 (h/2 + r_drone), the minimum-volume
    enclosing ellipsoid. ``sphere``: a = b = √((r + r_drone)² + (h/2 + r_drone)²).
    ``inflate`` is added to both semi-axes (the rigid leader uses r_a).
    """
    ri = np.asarray(radius, dtype=float) + r_drone
    hi = np.asarray(height, dtype=float) / 2.0 + r_drone
    if envelope == "ellipsoid":
        a = np.sqrt(1.5) * ri
        b = np.sqrt(3.0) * hi
    elif envelope == "sphere":
        a = np.sqrt(ri * ri + hi * hi)
        b = a.copy()
    else:
        raise ValueError(f"envelope must be 'ellipsoid' or 'sphere', got {envelope!r}")
    return a + inflate, b + inflate


def obstacle_field(center, radius, height, active, *, r_drone: float, floor: bool,
                   envelope: str = "ellipsoid", inflate: float = 0.0) -> ObstacleField:
    """Build the :class:`ObstacleField` of physical cylinders ``(B, M)``.

    Going under is allowed only when the envelope's bottom is more than 2·r_drone above
    the floor (always when there is no floor).
    """
    a, b = envelope_axes(radius, height, r_drone, envelope, inflate)
    if floor:
        under = (center[..., 2] - b) > 2.0 * r_drone
    else:
        under = np.ones(a.shape, dtype=bool)
    return ObstacleField(center, a, b, np.asarray(active, dtype=bool), under)


def clearance(p, field: ObstacleField):
    """Normalised clearance to every envelope.

    Args: p: ``(B, A, 3)`` positions [m].
    Returns: (d, delta, normal) with d = p - c as a tuple of three ``(B, A, M)`` arrays,
    delta ``(B, A, M)`` = ρ - 1 clipped below at 1e-3, and the outward normal n̂ = ∇ρ/|∇ρ|
    as a tuple of three ``(B, A, M)`` arrays.
    """
    c = field.center
    dx = p[:, :, None, 0] - c[:, None, :, 0]
    dy = p[:, :, None, 1] - c[:, None, :, 1]
    dz = p[:, :, None, 2] - c[:, None, :, 2]
    a2 = (field.a * field.a)[:, None, :]
    b2 = (field.b * field.b)[:, None, :]
    rho = np.sqrt((dx * dx + dy * dy) / a2 + dz * dz / b2)
    delta = np.maximum(rho - 1.0, CLEARANCE_FLOOR)
    gx, gy, gz = dx / a2, dy / a2, dz / b2
    gn = np.sqrt(gx * gx + gy * gy + gz * gz)
    gn = np.where(gn > _EPS, gn, 1.0)
    # at the exact centre the normal is undefined: use +z (deterministic)
    gz = np.where((gx == 0) & (gy == 0) & (gz == 0), 1.0, gz)
    return (dx, dy, dz), delta, (gx / gn, gy / gn, gz / gn)


def floor_clearance(z, r_drone: float, floor_length: float):
    """Floor clearance δ_f = (z - r_drone)/ℓ_f, clipped below at 1e-3. ``(...) -> (...)``."""
    return np.maximum((z - r_drone) / floor_length, CLEARANCE_FLOOR)


def barrier(delta, delta0: float, k_o: float):
    """Khatib barrier magnitude k_o (1/δ - 1/δ0)/δ² inside δ < δ0, else 0 [m/s²]."""
    return np.where(delta < delta0, k_o * (1.0 / delta - 1.0 / delta0) / (delta * delta), 0.0)


# ----------------------------------------------------------------------------- vortex fields
#: the range of |h| in which :func:`travel_direction`'s ``unit`` heading is h/|h| (beyond it, and
#: where |h| is 0 or not a number, (cos Φ, sin Φ))
UNIT_HEADING_RANGE = (1e-150, 1e150)


def travel_direction(v, f_des, min_speed: float = 0.05, unit: bool = False):
    """Horizontal unit heading u = (cos Φ, sin Φ, 0), Φ = atan2(ẏ, ẋ).

    Uses F_des for the direction where the speed is below ``min_speed``; +x where both
    have no horizontal component. ``(B, A, 3) -> (ux, uy)`` each ``(B, A)``.

    ``unit`` (the composite's, :func:`law_options`): the same vector as h/|h|, |h| = √(hx² + hy²),
    where |h| is in :data:`UNIT_HEADING_RANGE` (two correctly rounded divisions and a root in place
    of atan2, cos and sin: within an ulp or two of each other, and 10–20 % off the followers'
    avoidance law over a cluster at B = 4096); (cos Φ, sin Φ) elsewhere (no horizontal component,
    an infinite or subnormal |h|).
    """
    slow = norm(v) < min_speed
    hx = np.where(slow, f_des[..., 0], v[..., 0])
    hy = np.where(slow, f_des[..., 1], v[..., 1])
    if unit:
        n = np.sqrt(hx * hx + hy * hy)
        lo, hi = UNIT_HEADING_RANGE
        ok = (n > lo) & (n < hi)
        if ok.all():  # (the trig form only where some |h| is out of range)
            return hx / n, hy / n
        safe = np.where(ok, n, 1.0)
        phi = np.arctan2(hy, hx)
        return np.where(ok, hx / safe, np.cos(phi)), np.where(ok, hy / safe, np.sin(phi))
    phi = np.arctan2(hy, hx)  # atan2(0, 0) = 0 -> +x
    return np.cos(phi), np.sin(phi)


def horizontal_tangent(d):
    """Counter-clockwise unit tangent (−(y−y0), x−x0, 0)/‖·‖ around the cylinder axis.

    ``d``: tuple of three ``(B, A, M)`` arrays. Returns a tuple of three arrays.
    """
    dx, dy, _ = d
    n = np.sqrt(dx * dx + dy * dy)
    on_axis = n <= _EPS
    n = np.where(on_axis, 1.0, n)
    tx = np.where(on_axis, 0.0, -dy / n)
    ty = np.where(on_axis, 1.0, dx / n)
    return tx, ty, np.zeros_like(tx)


def vertical_tangent(d, ux, uy, a, b):
    """Over-the-top unit tangent ((a/b)·w·u − (b/a)·ς·ẑ)/‖·‖ in the vertical plane of travel.

    ς = d·u, w = z − z0. It is tangent to the ellipse ς²/a² + w²/b² = const.
    ``d``: three ``(B, A, M)``; ``ux, uy``: ``(B, A)``; ``a, b``: ``(B, M)``.
    """
    dx, dy, dz = d
    ux = ux[:, :, None]
    uy = uy[:, :, None]
    ab = (a / b)[:, None, :]
    ba = (b / a)[:, None, :]
    sigma = dx * ux + dy * uy
    h = ab * dz
    vz = -ba * sigma
    n = np.sqrt(h * h + vz * vz)
    degenerate = n <= _EPS
    n = np.where(degenerate, 1.0, n)
    tx = np.where(degenerate, 0.0, h * ux / n)
    ty = np.where(degenerate, 0.0, h * uy / n)
    tz = np.where(degenerate, 1.0, vz / n)
    return tx, ty, tz


def choose_avoidance(d, ux, uy, f_des, field: ObstacleField, th, tv):
    """Plane and sense choice (docs/design.md), as a latch code ``(B, A, M)`` int8.

    Plane: c_h = a − lateral offset of the centre from the line of travel, c_v = b − |w|
    (b − w, i.e. the way over the top, where going under is not allowed); horizontal when
    c_h ≤ c_v. Sense: the one with t·F_des > 0; exact ties go counter-clockwise seen from
    above, or over the top. Under is replaced by over where it is not allowed.
    """
    dx, dy, dz = d
    fx = f_des[:, :, None, 0]
    fy = f_des[:, :, None, 1]
    fz = f_des[:, :, None, 2]
    offset = np.abs(dx * uy[:, :, None] - dy * ux[:, :, None])
    a = field.a[:, None, :]
    b = field.b[:, None, :]
    under = field.under_allowed[:, None, :]
    c_h = a - offset
    c_v = np.where(under, b - np.abs(dz), b - dz)
    horizontal = c_h <= c_v
    dot_h = th[0] * fx + th[1] * fy + th[2] * fz
    dot_v = tv[0] * fx + tv[1] * fy + tv[2] * fz
    code_h = np.where(dot_h < 0, LATCH_H_NEG, LATCH_H_POS)
    code_v = np.where((dot_v < 0) & under, LATCH_V_NEG, LATCH_V_POS)
    return np.where(horizontal, code_h, code_v).astype(np.int8)


def update_latch(latch, inside, choice):
    """Keep the latched entry (code and flags) while inside; take ``choice`` on entry; clear on
    exit. All ``(B, A, M)``."""
    return np.where(inside, np.where(latch == LATCH_NONE, choice, latch), LATCH_NONE).astype(np.int8)


def _latched_tangent(latch, th, tv, kept=None):
    """The tangent of the latch codes ``latch & LATCH_CODE``; ``kept`` (:func:`_kept_vertical_sign`)
    replaces the vertical sign where given."""
    code = latch & LATCH_CODE
    horiz = (code == LATCH_H_POS) | (code == LATCH_H_NEG)
    sign = np.where((code == LATCH_H_NEG) | (code == LATCH_V_NEG), -1.0, 1.0)
    if kept is not None:
        sign = np.where(horiz, sign, kept)
    return tuple(sign * np.where(horiz, h, v) for h, v in zip(th, tv))


def _kept_vertical_sign(latch, d, ux, uy, f_des, under):
    """The sign that keeps a latched vertical sense what it was chosen to be (docs/design.md,
    "Vertical senses"): "over" (and "under" where going under is not allowed) is +t_v, "under" −t_v,
    and the sign is flipped where the drone lies beyond the axis along its heading (ς = d·u > 0)
    while the obstacle is still ahead of it along F_des (d_xy·F_des,xy < 0): there the heading has
    turned back (t_v(−u) = −t_v(u)) and the literal tangent would point the other way vertically.
    ``(B, A, M)``."""
    code = latch & LATCH_CODE
    dx, dy, _ = d
    sigma = dx * ux[:, :, None] + dy * uy[:, :, None]
    ahead = (dx * f_des[:, :, None, 0] + dy * f_des[:, :, None, 1]) < 0
    down = (code == LATCH_V_NEG) & under[:, None, :]
    sign = np.where(down, -1.0, 1.0)
    return np.where((sigma > 0) & ahead, -sign, sign)


#: a follower further than this many formation radii r_a from the leader is a straggler: its stall
#: timer runs (and its stall escape fires) even where the leader is at the target
#: (:func:`stall_step`); a formation in keeping range has |d| ≲ 1.4 r_a
STRAGGLER_RADIUS = 3.0


def escape_trigger(timer, dt: float, escape_time: float):
    """Where a stall timer ``(...)`` [s] (the local-minima metric's: time slower than the stall
    speed while the leader is far from the target) has just reached a whole multiple of
    ``escape_time`` [s], i.e. k·escape_time ∈ (timer − dt, timer] for some k ≥ 1. ``(...)`` bool."""
    timer = np.asarray(timer, dtype=float)
    now = np.floor(timer / escape_time + 1e-9)
    before = np.floor((timer - dt) / escape_time + 1e-9)
    return (now >= 1) & (now > before)


def straggler_args(pos, straggle: float, shape: tuple):
    """``pos`` as a float array of the followers' ``shape`` ``(B, N, 3)`` (None stays None), checked
    with the straggler radius ``straggle`` [m] (a number >= 0, inf for none) for :func:`stall_step`:
    a ValueError names what is wrong."""
    if isinstance(straggle, bool) or not isinstance(straggle, (int, float, np.integer, np.floating)) \
            or not straggle >= 0:
        raise ValueError(f"stall_step: straggle must be a radius >= 0 [m] (inf: none), got {straggle!r}")
    if pos is None:
        return None
    pos = np.asarray(pos, dtype=float)
    if pos.shape != tuple(shape):
        raise ValueError(f"stall_step: pos must have the velocities' shape {tuple(shape)}, got {pos.shape}")
    return pos


def stall_step(timer, last, fresh, step, vel, leader_pos, target_pos, *, dt: float, stall_speed: float,
               goal_radius: float, escape_time: float, pos=None, straggle: float = math.inf):
    """The followers' stall timers and stall-escape triggers at a state (the local-minima metric's
    definition: slower than ``stall_speed`` [m/s] while the leader is further than ``goal_radius``
    [m] from the target; the start state, step 0, is no sample). ``timer`` ``(B, N)`` [s] the timers
    last computed at env step ``last`` ``(B,)``; ``fresh`` ``(B,)`` bool the lanes whose episode
    changed (their timers restart); ``step`` ``(B,)`` the state's env step, ``vel`` ``(B, N, 3)``,
    ``leader_pos``, ``target_pos`` ``(B, 3)``. Given the followers' ``pos`` ``(B, N, 3)``, a
    follower further than ``straggle`` [m] from the leader also counts as far (a straggler: left
    behind an obstacle cluster after the leader has reached the target, which the metric's
    definition no longer samples). A timer advances by ``dt`` once per env step (idempotent: called
    again at the same step it returns the same). Returns (timers ``(B, N)``, triggers ``(B, N)``
    bool: :func:`escape_trigger` where the step is new)."""
    pos = straggler_args(pos, straggle, np.shape(vel))
    fresh = np.asarray(fresh, dtype=bool)
    stall = np.where(fresh[:, None], 0.0, timer)
    new_step = np.asarray(step) != np.where(fresh, -1, last)
    far = (norm(leader_pos - target_pos) > goal_radius)[:, None]
    if pos is not None:
        far = far | (norm(pos - np.asarray(leader_pos)[:, None, :]) > straggle)
    slow = (norm(vel) < stall_speed) & far & (np.asarray(step) > 0)[:, None]
    t = np.where(slow, stall + dt, 0.0)
    trigger = escape_trigger(t, dt, escape_time) & new_step[:, None]
    return np.where(new_step[:, None], t, stall), trigger


def escape_latch(latch, trigger):
    """The stall escape (docs/design.md, "Stall escape"): every latched entry ``(B, A, M)`` of an
    agent whose ``trigger`` ``(B, A)`` fired is switched, deterministically: a horizontal sense not
    yet escaped flips (± → ∓); an escaped horizontal one goes over (vertical, over the top); a
    vertical one goes horizontal counter-clockwise if it is "over", over if it is "under"; the
    switched entries carry :data:`LATCH_ESCAPED`. Returns (latch ``(B, A, M)`` int8, escaped
    ``(B, A)`` bool: the agents whose latch was switched)."""
    code = latch & LATCH_CODE
    flagged = (latch & LATCH_ESCAPED) != 0
    act = trigger[:, :, None] & (code != LATCH_NONE)
    horiz = (code == LATCH_H_POS) | (code == LATCH_H_NEG)
    flipped = np.where(code == LATCH_H_POS, LATCH_H_NEG, LATCH_H_POS)
    new = np.where(horiz, np.where(flagged, LATCH_V_POS, flipped),
                   np.where(code == LATCH_V_POS, LATCH_H_POS, LATCH_V_POS))
    out = np.where(act, new | LATCH_ESCAPED, latch).astype(np.int8)
    return out, act.any(axis=2)


def avoidance(p, v, f_des, field: ObstacleField, latch, gains: Gains, *, floor: bool,
              r_drone: float, floor_length: float, vortex: bool = True, min_speed: float = 0.05,
              lean=None, keep_vertical: bool = False, unit_heading: bool = False):
    """Obstacle (and floor) avoidance added to F_des.

    ``vortex=False`` is the conventional APF: μ = F_des + Σ_j F_rep,j (+ floor).
    Both add the approach damping −k_n·min(v·n̂, 0)·n̂ inside each influence region (see
    :class:`vapf_env.config.Gains`; k_n = 0 is the paper's law).
    ``vortex=True`` is the composite VAPF: μ = F_des + Σ_j (F_rep,j + F_rot,j), with the
    rotational term |F_des|·δ0²·(1/δ − 1/δ0)·t only for obstacles the drone approaches
    (d·F_des < 0) and t the latched tangent.

    The sense is picked on entry by t·lean > 0 ("the way it already leans"). ``lean`` is
    the desired force without its damping term (:func:`follower_force` / :func:`leader_force`
    ``with_lean``); None uses F_des itself, the literal rule. The damping term is left
    out because it points backwards whenever a drone moves faster than its pull would hold it:
    a leader cruising above k_t·d/k_m then picks the sense that leads back, and is held between
    two cylinders once it slows (measured: leader-follower, forest seed 30; see docs/design.md).

    ``keep_vertical`` keeps a latched vertical sense what it was chosen to be: an "over" never
    points down while the obstacle is still ahead, "under" only where going under is allowed
    (:func:`_kept_vertical_sign`); False is the paper's tangent, recomputed from the heading.
    Latch entries may carry :data:`LATCH_ESCAPED` (kept while inside, cleared on exit).
    ``unit_heading``: the heading of the vertical tangent and the entry choice as h/|h|
    (:func:`travel_direction`'s ``unit``); False is (cos Φ, sin Φ), the paper's.

    Args:
        p, v, f_des: ``(B, A, 3)``; field: envelopes ``(B, M)``; latch: ``(B, A, M)`` int8
        (ignored and returned unchanged when ``vortex=False``); lean: ``(B, A, 3)`` or None.
    Returns: (μ ``(B, A, 3)`` [m/s²], new latch ``(B, A, M)``, inside ``(B, A, M)`` bool).
    """
    if lean is None:
        lean = f_des
    elif np.shape(lean) != np.shape(f_des):
        raise ValueError(f"avoidance: lean must have F_des's shape {np.shape(f_des)}, got {np.shape(lean)}")
    d, delta, nrm = clearance(p, field)
    inside = field.active[:, None, :] & (delta < gains.delta0)
    rep = np.where(inside, barrier(delta, gains.delta0, gains.k_o), 0.0)
    if gains.k_n > 0:
        # approach damping: brake the velocity component towards the envelope, −k_n (v·n̂) n̂
        v_n = v[:, :, None, 0] * nrm[0] + v[:, :, None, 1] * nrm[1] + v[:, :, None, 2] * nrm[2]
        rep = rep - gains.k_n * np.where(inside & (v_n < 0), v_n, 0.0)
    fx = rep * nrm[0]
    fy = rep * nrm[1]
    fz = rep * nrm[2]
    if vortex:
        ux, uy = travel_direction(v, f_des, min_speed, unit=unit_heading)
        th = horizontal_tangent(d)
        tv = vertical_tangent(d, ux, uy, field.a, field.b)
        choice = choose_avoidance(d, ux, uy, lean, field, th, tv)
        latch = update_latch(latch, inside, choice)
        kept = _kept_vertical_sign(latch, d, ux, uy, f_des, field.under_allowed) if keep_vertical else None
        t = _latched_tangent(latch, th, tv, kept)
        approach = inside & ((d[0] * f_des[:, :, None, 0] + d[1] * f_des[:, :, None, 1]
                              + d[2] * f_des[:, :, None, 2]) < 0) & ((latch & LATCH_CODE) != LATCH_PASS)
        mag = np.where(approach, norm(f_des)[:, :, None] * gains.delta0**2
                       * (1.0 / delta - 1.0 / gains.delta0), 0.0)
        fx = fx + mag * t[0]
        fy = fy + mag * t[1]
        fz = fz + mag * t[2]
    out = f_des.copy()
    for k, comp in enumerate((fx, fy, fz)):
        acc = np.zeros(comp.shape[:2])
        for j in range(comp.shape[2]):
            acc = acc + comp[:, :, j]
        out[..., k] += acc
    if floor:
        df = floor_clearance(p[..., 2], r_drone, floor_length)
        out[..., 2] += barrier(df, gains.delta0, gains.k_o)
    return out, latch, inside


def leader_control(mode: str, p_l, v_l, p_t, v_t, field: ObstacleField, latch, gains: Gains, *,
                   floor: bool, r_drone: float, floor_length: float, min_speed: float = 0.05, escape=None,
                   error=None):
    """The virtual leader's controller for ``mode`` in :data:`LAW_MODES`: ``composite``,
    ``composite-paper`` (the paper's law as published), ``conventional`` or ``rigid`` (the paper's
    composite law on envelopes already inflated by r_a; pass such a ``field``).

    ``composite`` avoids the clusters' grown envelopes (:func:`vapf_env.clusters.leader_field`),
    takes its latch from its cluster memory (:func:`vapf_env.clusters.leader_cluster_latch`, where
    ``escape`` ``(B,)`` bool, the leader's :func:`escape_trigger`, switches the side of the clusters
    it is in), keeps its vertical senses, and returns its memory as the latch.

    ``composite`` also slows while its formation is out of shape (:func:`formation_feedback` of
    ``error``, the formation error ``(B,)`` [m] of the current state; None: no feedback).

    Args: p_l, v_l, p_t, v_t: ``(B, 3)``; latch: ``(B, M)``; escape: ``(B,)`` bool or None;
        error: ``(B,)`` [m] or None.
    Returns: (μ_l ``(B, 3)``, latch ``(B, M)``, inside ``(B, M)``).
    """
    if mode not in LAW_MODES:
        raise ValueError(f"leader_control: mode must be one of {LAW_MODES}, got {mode!r}")
    if error is not None and np.shape(error) != (np.shape(p_l)[0],):
        raise ValueError(f"leader_control: error must have shape ({np.shape(p_l)[0]},), got {np.shape(error)}")
    keep_vertical, escapes, unit_heading = law_options(mode)
    memory = None
    if mode == "composite":  # the side per cluster, kept in the latch as the leader's memory
        from . import clusters

        field, grow, labels = clusters.leader_field(field, gains, clusters.leader_goal(p_t, v_t))
        latch, memory = clusters.leader_cluster_latch(p_l, p_t, v_t, field, latch, gains,
                                                      trigger=escape if escapes else None, grow=grow, labels=labels)
    aim = p_t
    if mode == "composite":  # pulled towards the edge of the cluster it goes round
        aim, latch = clusters.leader_aim(p_l, p_t, v_t, field, labels, latch,
                                         0.5 * (clusters.CLUSTER_WIDTH * gains.r_a) - grow)
    f_l, f_a = leader_force(p_l, v_l, aim, v_t, gains, with_lean=True,
                            feedback=formation_feedback(error, gains) if mode == "composite" else None)
    mu, latch, inside = avoidance(p_l[:, None], v_l[:, None], f_l[:, None], field, latch[:, None], gains,
                                  floor=floor, r_drone=r_drone, floor_length=floor_length,
                                  vortex=mode != "conventional", min_speed=min_speed,
                                  lean=f_a[:, None] if gains.undamped_sense else None,
                                  keep_vertical=keep_vertical, unit_heading=unit_heading)
    return mu[:, 0], latch[:, 0] if memory is None else memory, inside[:, 0]


def any_inside(points, field: ObstacleField, delta0: float):
    """Whether any of ``points`` ``(B, A, 3)`` [m] lies inside an active obstacle's influence
    region (δ < δ0). Returns ``(B,)`` bool."""
    _, delta, _ = clearance(points, field)
    return (field.active[:, None, :] & (delta < delta0)).any(axis=(1, 2))
