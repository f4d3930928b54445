"""The force laws of SPEC.md §3-§4 as pure batched numpy functions.

This is the only place where the laws are written. The env's virtual leader
(:func:`leader_control`) and the experts in ``agents/`` are compositions of the
functions here.

Shapes: ``B`` lanes (environments), ``A`` agents evaluated together (followers,
or the leader as ``A = 1``), ``M`` obstacles. Vectors have a trailing axis of 3
(x, y, z; z up). All forces are accelerations in m/s² (unit mass).

Latch codes (:data:`LATCH_NONE` ...) record the plane and sense that a drone
chose when it entered an obstacle's influence region.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import kernels as _k
from .config import Gains

__all__ = [
    "LATCH_NONE", "LATCH_H_POS", "LATCH_H_NEG", "LATCH_V_POS", "LATCH_V_NEG",
    "ObstacleField", "norm", "clip_norm", "normalised", "leader_force", "follower_force",
    "envelope_axes", "obstacle_field", "clearance", "floor_clearance", "barrier",
    "travel_direction", "horizontal_tangent", "vertical_tangent", "choose_avoidance",
    "update_latch", "avoidance", "leader_control",
]

LATCH_NONE = 0
LATCH_H_POS = 1  # horizontal vortex, counter-clockwise seen from above
LATCH_H_NEG = 2  # horizontal vortex, clockwise
LATCH_V_POS = 3  # vertical vortex, over the top
LATCH_V_NEG = 4  # vertical vortex, under the bottom

CLEARANCE_FLOOR = 1e-3  # δ is clipped below at this value
_EPS = 1e-12


def norm(x: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis of length 3, written out so that it is
    bit-identical for any batch size. ``(..., 3) -> (...)``."""
    return np.sqrt(x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1] + x[..., 2] * x[..., 2])


def clip_norm(x: np.ndarray, limit: float) -> np.ndarray:
    """Scale vectors ``(..., 3)`` whose norm exceeds ``limit`` back onto the ball."""
    if (_k.ENABLED and type(x) is np.ndarray and x.dtype == np.float64 and x.ndim >= 1 and x.shape[-1] == 3
            and isinstance(limit, (float, int)) and not isinstance(limit, bool)):
        out = np.empty(x.shape)
        _k.clip_norm(x.reshape(-1, 3), float(limit), out.reshape(-1, 3))
        return out
    n = norm(x)
    scale = np.where(n > limit, limit / np.maximum(n, _EPS), 1.0)
    return x * scale[..., None]


def normalised(x: np.ndarray, limit: float) -> np.ndarray:
    """``clip_norm(x, limit) / limit``: accelerations ``(..., 3)`` [m/s²] as actions of norm ≤ 1,
    in one pass (a new array). ``limit`` must be a finite number > 0."""
    if isinstance(limit, bool) or not isinstance(limit, (float, int, np.floating, np.integer)) or not (
            0 < limit < np.inf):
        raise ValueError(f"normalised: limit must be a finite number > 0, got {limit!r}")
    if (_k.ENABLED and type(x) is np.ndarray and x.dtype == np.float64 and x.ndim >= 1 and x.shape[-1] == 3
            and isinstance(limit, (float, int)) and not isinstance(limit, bool)):
        out = np.empty(x.shape)
        rows = x.reshape(-1, 3)
        _k.batched(_k.clip_norm_over, rows.shape[0])(rows, float(limit), out.reshape(-1, 3))
        return out
    out = clip_norm(x, limit)
    out /= limit
    return out


# ----------------------------------------------------------------------------- formation
def leader_force(p_l, v_l, p_t, v_t, gains: Gains, *, with_lean: bool = False):
    """Leader law F_l = F_a + F_dam (SPEC §3, conic far branch).

    Args: p_l, v_l, p_t, v_t: ``(B, 3)`` leader / target position [m] and velocity [m/s].
        with_lean: also return the attraction F_a, the leader's undamped "lean" that picks the
            vortex sense (see :func:`avoidance`).
    Returns: ``(B, 3)`` acceleration [m/s²], or (F_l, F_a) with ``with_lean``.
    """
    e = p_l - p_t
    d_lt = norm(e)
    far = d_lt >= gains.d
    scale = np.where(far, gains.d / np.maximum(d_lt, _EPS), 1.0)
    f_a = -gains.k_t * e * scale[..., None]
    f_dam = -gains.k_m * (v_l - v_t)
    return (f_a + f_dam, f_a) if with_lean else f_a + f_dam


def follower_force(p, v, p_l, v_l, gains: Gains, *, with_lean: bool = False):
    """Follower desired force F_des = F_na + F_rn + F_vn (SPEC §3).

    Args:
        p, v: ``(B, N, 3)`` follower positions [m] and velocities [m/s].
        p_l, v_l: ``(B, 3)`` leader position and velocity.
        with_lean: also return the undamped part F_na + F_rn, the follower's "lean" that
            picks the vortex sense (see :func:`avoidance`).
    Returns: ``(B, N, 3)`` acceleration [m/s²], or (F_des, F_na + F_rn) with ``with_lean``.
    """
    if _k.ENABLED:
        p, v = np.asarray(p, dtype=float), np.asarray(v, dtype=float)
        p_l, v_l = np.asarray(p_l, dtype=float), np.asarray(v_l, dtype=float)
        if v.shape != p.shape or p.ndim != 3 or p.shape[2] != 3 or p_l.shape != (p.shape[0], 3) or v_l.shape != p_l.shape:
            return _follower_force_numpy(p, v, p_l, v_l, gains, with_lean)
        out = np.empty(p.shape)
        lean = np.empty(p.shape)
        kern = _k.batched(_k.follower_force, p.shape[0])
        kern(p, v, p_l, v_l, float(gains.k_s), float(gains.r_a**2), float(gains.attraction_max),
             float(gains.k_r), float(gains.k_v), out, lean)
        return (out, lean) if with_lean else out
    return _follower_force_numpy(p, v, p_l, v_l, gains, with_lean)


def _follower_force_numpy(p, v, p_l, v_l, gains: Gains, with_lean: bool = False):
    """numpy definition of :func:`follower_force` (the fallback; kernels.follower_force equals it)."""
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
    """Semi-axes (a, b) of the envelope of the inflated cylinder (SPEC §4).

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
    if _k.ENABLED and envelope in ("ellipsoid", "sphere"):
        center = np.asarray(center, dtype=float)
        radius = np.asarray(radius, dtype=float)
        height = np.asarray(height, dtype=float)
        if radius.ndim == 2 and radius.shape == height.shape and center.shape == radius.shape + (3,):
            a = np.empty(radius.shape)
            b = np.empty(radius.shape)
            under = np.empty(radius.shape, dtype=bool)
            _k.obstacle_field(center, radius, height, float(r_drone), bool(floor), envelope == "sphere",
                              float(inflate), a, b, under)
            return ObstacleField(center, a, b, np.asarray(active, dtype=bool), under)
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
    if _k.ENABLED and _fits_kernel(p, field):
        p = np.asarray(p, dtype=float)
        shape = (p.shape[0], p.shape[1], field.center.shape[1])
        out = [np.empty(shape) for _ in range(7)]
        _k.clearance(p, field.center, np.asarray(field.a, dtype=float), np.asarray(field.b, dtype=float), *out)
        return (out[0], out[1], out[2]), out[3], (out[4], out[5], out[6])
    return _clearance_numpy(p, field)


def _clearance_numpy(p, field: ObstacleField):
    """numpy definition of :func:`clearance`."""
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


def _fits_kernel(p, field: ObstacleField) -> bool:
    """Whether points ``p`` (an array or its shape) and ``field`` have the exact shapes the kernels
    index, ``(B, A, 3)`` and ``(B, M, 3)`` / ``(B, M)`` (else the numpy code, which broadcasts, runs)."""
    shape = p if isinstance(p, tuple) else np.shape(p)
    if len(shape) != 3 or shape[2] != 3:
        return False
    cs = np.shape(field.center)
    if len(cs) != 3 or cs[0] != shape[0] or cs[2] != 3:
        return False
    bm = cs[:2]
    return (np.shape(field.a) == bm and np.shape(field.b) == bm and np.shape(field.active) == bm
            and np.shape(field.under_allowed) == bm and np.asarray(field.active).dtype == bool
            and np.asarray(field.under_allowed).dtype == bool)


# ----------------------------------------------------------------------------- vortex fields
def travel_direction(v, f_des, min_speed: float = 0.05):
    """Horizontal unit heading u = (cos Φ, sin Φ, 0), Φ = atan2(ẏ, ẋ).

    Uses F_des for the direction where the speed is below ``min_speed``; +x where both
    have no horizontal component. ``(B, A, 3) -> (ux, uy)`` each ``(B, A)``.
    """
    slow = norm(v) < min_speed
    hx = np.where(slow, f_des[..., 0], v[..., 0])
    hy = np.where(slow, f_des[..., 1], v[..., 1])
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
    """Plane and sense choice (SPEC §4), as a latch code ``(B, A, M)`` int8.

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
    """Keep the latched code while inside; take ``choice`` on entry; clear on exit.
    All ``(B, A, M)``."""
    return np.where(inside, np.where(latch == LATCH_NONE, choice, latch), LATCH_NONE).astype(np.int8)


def _latched_tangent(latch, th, tv):
    horiz = (latch == LATCH_H_POS) | (latch == LATCH_H_NEG)
    sign = np.where((latch == LATCH_H_NEG) | (latch == LATCH_V_NEG), -1.0, 1.0)
    return tuple(sign * np.where(horiz, h, v) for h, v in zip(th, tv))


def avoidance(p, v, f_des, field: ObstacleField, latch, gains: Gains, *, floor: bool,
              r_drone: float, floor_length: float, vortex: bool = True, min_speed: float = 0.05,
              lean=None):
    """Obstacle (and floor) avoidance added to F_des.

    ``vortex=False`` is the conventional APF: μ = F_des + Σ_j F_rep,j (+ floor).
    Both add the approach damping −k_n·min(v·n̂, 0)·n̂ inside each influence region (see
    :class:`vapf_env.config.Gains`; k_n = 0 is the paper's law).
    ``vortex=True`` is the composite VAPF: μ = F_des + Σ_j (F_rep,j + F_rot,j), with the
    rotational term |F_des|·δ0²·(1/δ − 1/δ0)·t only for obstacles the drone approaches
    (d·F_des < 0) and t the latched tangent.

    The sense is picked on entry by t·lean > 0 (SPEC: "the way it already leans"). ``lean`` is
    the desired force without its damping term (:func:`follower_force` / :func:`leader_force`
    ``with_lean``); None uses F_des itself, the SPEC's literal rule. The damping term is left
    out because it points backwards whenever a drone moves faster than its pull would hold it:
    a leader cruising above k_t·d/k_m then picks the sense that leads back, and is held between
    two cylinders once it slows (measured: leader-follower, forest seed 30; see the README).

    Args:
        p, v, f_des: ``(B, A, 3)``; field: envelopes ``(B, M)``; latch: ``(B, A, M)`` int8
        (ignored and returned unchanged when ``vortex=False``); lean: ``(B, A, 3)`` or None.
    Returns: (μ ``(B, A, 3)`` [m/s²], new latch ``(B, A, M)``, inside ``(B, A, M)`` bool).
    """
    if lean is None:
        lean = f_des
    elif np.shape(lean) != np.shape(f_des):
        raise ValueError(f"avoidance: lean must have F_des's shape {np.shape(f_des)}, got {np.shape(lean)}")
    if _k.ENABLED and _fits_kernel(p, field) and np.shape(v) == np.shape(p) == np.shape(f_des) == np.shape(lean) and (
            not vortex or np.shape(latch) == np.shape(p)[:2] + (np.shape(field.center)[1],)):
        p, v, f_des, lean = (np.asarray(x, dtype=float) for x in (p, v, f_des, lean))
        b, a = p.shape[:2]
        m = field.center.shape[1]
        mu = np.empty((b, a, 3))
        inside = np.empty((b, a, m), dtype=bool)
        new_latch = np.empty((b, a, m), dtype=np.int8) if vortex else latch
        kern = _k.batched(_k.avoidance, b)
        kern(p, v, f_des, lean, field.center, np.asarray(field.a, dtype=float), np.asarray(field.b, dtype=float),
             field.active, field.under_allowed, np.asarray(latch, dtype=np.int8), float(gains.delta0),
             float(gains.k_o), float(gains.k_n), bool(vortex), bool(floor), float(r_drone),
             float(floor_length), float(min_speed), float(gains.delta0**2), mu,
             new_latch if vortex else inside.view(np.int8), inside)
        return mu, new_latch, inside
    return _avoidance_numpy(p, v, f_des, field, latch, gains, floor=floor, r_drone=r_drone,
                            floor_length=floor_length, vortex=vortex, min_speed=min_speed, lean=lean)


def _avoidance_numpy(p, v, f_des, field: ObstacleField, latch, gains: Gains, *, floor: bool,
                     r_drone: float, floor_length: float, vortex: bool = True, min_speed: float = 0.05,
                     lean=None):
    """numpy definition of :func:`avoidance` (the fallback; kernels.avoidance equals it)."""
    d, delta, nrm = _clearance_numpy(p, field)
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
        ux, uy = travel_direction(v, f_des, min_speed)
        th = horizontal_tangent(d)
        tv = vertical_tangent(d, ux, uy, field.a, field.b)
        choice = choose_avoidance(d, ux, uy, f_des if lean is None else lean, field, th, tv)
        latch = update_latch(latch, inside, choice)
        t = _latched_tangent(latch, th, tv)
        approach = inside & ((d[0] * f_des[:, :, None, 0] + d[1] * f_des[:, :, None, 1]
                              + d[2] * f_des[:, :, None, 2]) < 0)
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
                   floor: bool, r_drone: float, floor_length: float, min_speed: float = 0.05):
    """The virtual leader's controller for ``mode`` in ``composite``, ``conventional`` or
    ``rigid`` (composite on envelopes already inflated by r_a; pass such a ``field``).

    Args: p_l, v_l, p_t, v_t: ``(B, 3)``; latch: ``(B, M)``.
    Returns: (μ_l ``(B, 3)``, latch ``(B, M)``, inside ``(B, M)``).
    """
    if mode not in ("composite", "conventional", "rigid"):
        raise ValueError(f"leader_control: mode must be composite, conventional or rigid, got {mode!r}")
    if (_k.ENABLED and np.shape(p_l) == np.shape(v_l) == np.shape(p_t) == np.shape(v_t)
            and len(np.shape(p_l)) == 2 and np.shape(p_l)[1] == 3 and _fits_kernel(np.shape(p_l)[:1] + (1, 3), field)
            and np.shape(latch) == (np.shape(p_l)[0], np.shape(field.center)[1])):
        p_l, v_l = np.asarray(p_l, dtype=float), np.asarray(v_l, dtype=float)
        p_t, v_t = np.asarray(p_t, dtype=float), np.asarray(v_t, dtype=float)
        b = p_l.shape[0]
        m = field.center.shape[1]
        vortex = mode != "conventional"
        mu = np.empty((b, 1, 3))
        inside = np.empty((b, 1, m), dtype=bool)
        latch = np.asarray(latch, dtype=np.int8)
        new_latch = np.empty((b, 1, m), dtype=np.int8) if vortex else latch[:, None]
        kern = _k.batched(_k.leader_control, b)
        kern(p_l[:, None], v_l[:, None], p_t, v_t, float(gains.k_t), float(gains.k_m), float(gains.d),
             field.center, np.asarray(field.a, dtype=float), np.asarray(field.b, dtype=float),
             field.active, field.under_allowed, latch[:, None], float(gains.delta0), float(gains.k_o),
             float(gains.k_n), vortex, bool(floor), float(r_drone), float(floor_length), float(min_speed),
             float(gains.delta0**2), bool(gains.undamped_sense), np.empty((b, 1, 3)),
             np.empty((b, 1, 3)), mu,
             new_latch if vortex else inside.view(np.int8), inside)
        return mu[:, 0], (new_latch[:, 0] if vortex else latch), inside[:, 0]
    f_l, f_a = leader_force(p_l, v_l, p_t, v_t, gains, with_lean=True)
    mu, latch, inside = avoidance(p_l[:, None], v_l[:, None], f_l[:, None], field, latch[:, None], gains,
                                  floor=floor, r_drone=r_drone, floor_length=floor_length,
                                  vortex=mode != "conventional", min_speed=min_speed,
                                  lean=f_a[:, None] if gains.undamped_sense else None)
    return mu[:, 0], latch[:, 0], inside[:, 0]
