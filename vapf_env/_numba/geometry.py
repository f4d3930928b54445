"""The geometry of :mod:`vapf_env.geometry` and the core's influence test as numba kernels:
collisions of sphere drones with cylinders, the floor and each other, and whether any agent is
inside an influence region."""

from __future__ import annotations

import math

import numpy as np

from . import jit, jit_inline, nmax, nmin, span
from .laws import _delta, _far_bounds, _surely_outside


#: the margin [m] :func:`_region_margin` takes off its bound (far above its roundings: every
#: coordinate, centre and semi-axis within 1e6 m, so each is below 1e-9 m)
CARRY_SLACK = 2e-7


@jit_inline
def _region_margin(px, py, pz, center, ax, bx, active, bi, delta0):
    """A lower bound [m] on how far the point (px, py, pz) can move (the obstacles still) and stay
    where :func:`_surely_outside` places it outside every active envelope of lane ``bi``: the least,
    over those envelopes, of max(√(dx² + dy²) − A, |dz| − B) with A = a·(1 + δ0)·(1 + 1e-6) + 1e-6
    and B the same of b (a point that far out has ρ² > (1 + δ0)²(1 + 2e-6), far above the test's
    threshold), less :data:`CARRY_SLACK`; inf where no envelope is active. −inf (nothing carried)
    unless δ0 is in [0, 1e6], the point within 1e6 m of the origin and every envelope's centre
    there with its semi-axes in [1e-6, 1e6] m (the inactive ones' too: their pairs' L then stay
    below the test's bound lmax). Each term is 1-Lipschitz in the point, so the bound less the
    distance moved from where it was taken bounds the terms there."""
    if not (delta0 >= 0.0 and delta0 <= 1e6 and abs(px) <= 1e6 and abs(py) <= 1e6 and abs(pz) <= 1e6):
        return -np.inf
    s = (1.0 + delta0) * (1.0 + 1e-6)
    g = np.inf
    for j in range(center.shape[1]):
        aa = ax[bi, j]
        bb = bx[bi, j]
        cx = center[bi, j, 0]
        cy = center[bi, j, 1]
        cz = center[bi, j, 2]
        if not (aa >= 1e-6 and aa <= 1e6 and bb >= 1e-6 and bb <= 1e6 and abs(cx) <= 1e6 and abs(cy) <= 1e6
                and abs(cz) <= 1e6):
            return -np.inf
        if active[bi, j]:
            dx = px - cx
            dy = py - cy
            h = math.sqrt(dx * dx + dy * dy) - (aa * s + 1e-6)
            v = abs(pz - cz) - (bb * s + 1e-6)
            g = min(g, max(h, v))
    return g - CARRY_SLACK


@jit
def inside_any(pos, lpos, field, delta0, out, free, carry, lanes):
    """Any follower ``pos`` ``(B, N, 3)`` or the leader ``lpos`` ``(B, 3)`` inside an influence region
    (δ < δ0) of ``field`` (an ObstacleField): ``out`` ``(B,)`` bool, on the lanes ``lanes``. A pair
    that :func:`_surely_outside` places outside skips the exact test (whose result, False, it knows).

    ``free`` ``(B, N)`` bool, or ``(B, 0)`` (not written): where a follower's every pair is one
    :func:`_surely_outside` places outside (an inactive obstacle's too: its L within range), what
    the avoidance and cluster kernels would each test again for that state (``State.region_free``):
    there the exact term of every pair is a zero. A lane stops at its first agent inside (then
    every follower's flag is False: "not known", which is always allowed).

    ``carry`` = (margin ``(B, N + 1)`` [m], anchor ``(B, N + 1, 3)`` [m], carried ``(B,)`` int64, episode
    ``(B,)`` int64): each agent's :func:`_region_margin` at the position ``anchor`` where it was
    taken, for the episode ``carried`` of its lane (read and written; the leader last), or a margin
    of shape ``(B, 0)``: none (with ``free`` only). Where a lane's ``episode`` is its ``carried`` one
    and not negative (the caller gives −1 where the obstacles moved since the margins were taken),
    an agent less than its margin from its anchor is outside every region with every pair one
    :func:`_surely_outside` places outside, so its pairs are not tested (the same flags, bit for
    bit). The other agents' entries are taken anew where they were found clear (−inf elsewhere),
    and ``carried`` is set to ``episode``. (An agent's position is read in place three times: an
    inlined helper returning it made this kernel ~20 % slower with the margins, measured.)"""
    center, ax, bx, active, _ = field  # an ObstacleField
    nn = pos.shape[1]
    nm = center.shape[1]
    flags = free.shape[1] == nn and nn > 0
    margin, anchor, carried, episode = carry
    keep = flags and margin.shape[1] == nn + 1
    cert = np.zeros(nn + 1, dtype=np.bool_)
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        hit = False
        lfree = True  # (the leader's every active pair placed outside)
        ncert = 0
        valid = keep and carried[bi] == episode[bi] and episode[bi] >= 0
        for ai in range(nn + 1):
            c = False
            if valid and margin[bi, ai] > 0.0:
                if ai < nn:
                    px = pos[bi, ai, 0]
                    py = pos[bi, ai, 1]
                    pz = pos[bi, ai, 2]
                else:
                    px = lpos[bi, 0]
                    py = lpos[bi, 1]
                    pz = lpos[bi, 2]
                ex = px - anchor[bi, ai, 0]
                ey = py - anchor[bi, ai, 1]
                ez = pz - anchor[bi, ai, 2]
                c = (math.sqrt(ex * ex + ey * ey + ez * ez) < margin[bi, ai] and abs(px) <= 1e6 and abs(py) <= 1e6
                     and abs(pz) <= 1e6)
            cert[ai] = c
            ncert += 1 if c else 0
        if flags:
            for ai in range(nn):
                free[bi, ai] = True
        for j in range(nm if ncert < nn + 1 else 0):
            act = active[bi, j]
            if not act and not flags:
                continue
            aa = ax[bi, j]
            bb = bx[bi, j]
            a2 = aa * aa
            b2 = bb * bb
            thr, lmax = _far_bounds(aa, bb, delta0)
            cx = center[bi, j, 0]
            cy = center[bi, j, 1]
            cz = center[bi, j, 2]
            for ai in range(nn + 1):
                if cert[ai]:  # (every pair of it placed outside: see carry)
                    continue
                if ai < nn:
                    px = pos[bi, ai, 0]
                    py = pos[bi, ai, 1]
                    pz = pos[bi, ai, 2]
                else:
                    if not act:
                        continue
                    px = lpos[bi, 0]
                    py = lpos[bi, 1]
                    pz = lpos[bi, 2]
                if _surely_outside(px - cx, py - cy, pz - cz, a2, b2, thr, lmax, act):
                    continue
                if flags and ai < nn:
                    free[bi, ai] = False
                if ai == nn:
                    lfree = False
                if act and _delta(px, py, pz, cx, cy, cz, aa, bb) < delta0:
                    hit = True
                    break
            if hit:
                break
        if hit and flags:  # (the pairs after the hit were not tested)
            for ai in range(nn):
                free[bi, ai] = False
        out[bi] = hit
        if keep:
            carried[bi] = episode[bi]
            if episode[bi] < 0:
                continue
            for ai in range(nn + 1):
                if cert[ai]:  # its margin and anchor hold
                    continue
                if hit or not (free[bi, ai] if ai < nn else lfree):
                    margin[bi, ai] = -np.inf  # (its anchor unread)
                    continue
                if ai < nn:
                    px = pos[bi, ai, 0]
                    py = pos[bi, ai, 1]
                    pz = pos[bi, ai, 2]
                else:
                    px = lpos[bi, 0]
                    py = lpos[bi, 1]
                    pz = lpos[bi, 2]
                margin[bi, ai] = _region_margin(px, py, pz, center, ax, bx, active, bi, delta0)
                anchor[bi, ai, 0] = px
                anchor[bi, ai, 1] = py
                anchor[bi, ai, 2] = pz


def no_carry(b: int) -> tuple:
    """:func:`inside_any`'s ``carry`` argument for none (with the types of a carry)."""
    return np.empty((b, 0)), np.empty((b, 0, 3)), np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)


def new_carry(b: int, n: int) -> tuple:
    """:func:`inside_any`'s carried margins, anchors and episodes for ``b`` lanes of ``n`` followers
    and a leader, holding nothing yet (the carried episodes −1), without the episodes."""
    return (np.full((b, n + 1), -np.inf), np.zeros((b, n + 1, 3)), np.full(b, -1, dtype=np.int64))


@jit_inline
def _cyl_clearance(dx, dy, dz, rad, hgt, r_drone):
    """One drone-cylinder term of :func:`collisions` (offset d from the centre): the distance of
    the drone's sphere to the solid cylinder (negative inside)."""
    radial = math.sqrt(dx * dx + dy * dy) - rad
    vertical = abs(dz) - 0.5 * hgt
    ins = nmin(nmax(radial, vertical), 0.0)
    ro = nmax(radial, 0.0)
    vo = nmax(vertical, 0.0)
    # sqrt(fl(x²)) == x for 0 <= x without underflow: skip the root when one part is 0
    if vo == 0.0 and (ro == 0.0 or ro > 1e-150) and ro < 1e150:
        d = ro + ins
    elif ro == 0.0 and vo > 1e-150 and vo < 1e150:
        d = vo + ins
    else:
        d = math.sqrt(ro * ro + vo * vo) + ins
    return d - r_drone


@jit_inline
def _pair_distances(p, bi, two_r, pairs):
    """Lane ``bi``'s follower pair distances into pairs[bi] (i < j order); True if any is below
    ``two_r``."""
    nn = p.shape[1]
    h = False
    k = 0
    for i in range(nn):
        for j in range(i + 1, nn):
            dx = p[bi, i, 0] - p[bi, j, 0]
            dy = p[bi, i, 1] - p[bi, j, 1]
            dz = p[bi, i, 2] - p[bi, j, 2]
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            pairs[bi, k] = d
            if d < two_r:
                h = True
            k += 1
    return h


@jit
def collisions(p, center, radius, height, active, r_drone, floor, dist, pairs, hit):
    """geometry.collisions into dist ``(B, N, M)``, pairs ``(B, P)``, hit ``(B,)``."""
    nb = p.shape[0]
    nn = p.shape[1]
    nm = center.shape[1]
    two_r = 2.0 * r_drone
    for bi in range(nb):
        h = False
        for ai in range(nn):
            for j in range(nm):
                dx = p[bi, ai, 0] - center[bi, j, 0]
                dy = p[bi, ai, 1] - center[bi, j, 1]
                dz = p[bi, ai, 2] - center[bi, j, 2]
                d = _cyl_clearance(dx, dy, dz, radius[bi, j], height[bi, j], r_drone)
                if not active[bi, j]:
                    d = np.inf
                dist[bi, ai, j] = d
                if d < 0:
                    h = True
            if floor and p[bi, ai, 2] < r_drone:
                h = True
        if _pair_distances(p, bi, two_r, pairs):
            h = True
        hit[bi] = h


@jit_inline
def _static_low(center, rax, rbx, active, bi):
    """The least semi-axis min(a, b) [m] of lane ``bi``'s active envelopes (inf where none is
    active), or NaN where one of them is out of what :func:`collisions_min`'s clearance bound takes
    (semi-axes in [1e-6, 1e6] m, the centre within 1e6 m): the part of that bound that stays while
    the obstacles do."""
    low = np.inf
    for j in range(center.shape[1]):
        if active[bi, j]:
            aa = rax[bi, j]
            bb = rbx[bi, j]
            if not (aa >= 1e-6 and aa <= 1e6 and bb >= 1e-6 and bb <= 1e6 and abs(center[bi, j, 0]) <= 1e6
                    and abs(center[bi, j, 1]) <= 1e6 and abs(center[bi, j, 2]) <= 1e6):
                return np.nan
            low = min(low, aa, bb)
    return low


@jit
def collisions_min(p, center, radius, height, active, r_drone, floor, known, dmin, pairs, hit, region, lanes):
    """:func:`collisions` on the lanes ``lanes``, the clearance reduced to its lane minimum as the
    metric accumulator keeps it: np.minimum(known, dmin) is np.minimum(known, the sequential
    np.minimum of dist over (N, M)) bit for bit (NaN first-wins, as metrics_update reduces it),
    where ``known`` ``(B,)`` is the accumulator's running minimum before this step (the episode's
    ``min_clear``: inf at its start); pairs and hit as in :func:`collisions`. Where ``known`` is
    finite, dmin is that minimum of the pairs whose clearance is not certainly above
    max(known, 0) and of max(known, 0) itself: a pair certainly above it changes neither the running
    minimum nor the hit (after the episode's closest pass every pair is skipped, without the
    seeding pass below). Where ``known`` is inf or NaN, dmin is the lane's exact minimum (inf where
    there is none).

    A pair is skipped only where its clearance is certainly strictly above the running minimum
    ``mn`` (so it can be neither the minimum nor a hit: a negative clearance above ``mn`` means
    ``mn`` < 0 is already a hit): at an inactive obstacle (clearance inf), or where the radial
    lower bound d >= √(dx² + dy²) − R − r_drone is above ``mn`` with a margin of
    1e-6·(|mn| + max_j |R_j| + |r_drone|), tested as dx² + dy² > q² with
    q = (mn + margin) + (R + r_drone) in [1e-150, 1e150] and dx² + dy² <= 1e300 (every rounding
    step of the clearance is monotone and off by ~1e-16 of those magnitudes, far below the
    margin). A NaN anywhere (q, dx² + dy², the vertical part) fails the test, so the exact
    clearance is computed. Likewise a pair is skipped where the vertical lower bound
    d >= v − r_drone, v = |dz| − H/2 the height above the top (or below the bottom), is above
    ``mn`` by the same margin: v − r_drone > mn + margin with 0 < v <= 1e150 (the clearance's
    root is >= v less a few ulps of v, which the relative margin covers whether v is near ``mn``
    or far above it); the drones above a cluster that the formation passes over skip most pairs
    this way.

    ``region`` = (the envelopes' semi-axes ``a``, ``b`` ``(B, M)`` of :func:`vapf_env.laws.obstacle_field`
    of these cylinders and ``r_drone``, δ0, ``free`` ``(B, N)`` bool, or ``(B, 0)``: none): a follower
    that :func:`inside_any` marked free (outside every region: ρ > 1 + δ0 on every active envelope)
    is at least δ0·min(a, b) from each envelope, which holds its inflated cylinder (the envelope's
    definition), so its clearance to each cylinder is at least δ0·min_j min(a_j, b_j) (one bound per
    lane); where the running minimum's ``mn`` + margin is below that bound less 1e-6 of it and
    1e-8 m (every offset, semi-axis and centre within 1e6 m and the semi-axes within
    [1e-6, 1e6] m: the roundings are below 1e-9 m), every pair of the follower is certainly above
    ``mn`` and is skipped (its floor test is not).

    ``region`` then holds that bound's static part, carried as :func:`inside_any` carries its
    margins: ``static`` ``(B, 2)`` = (|r_drone| and every |R_j| + |r_drone|, their maximum;
    :func:`_static_low`) per lane, taken for the episode ``static_of`` ``(B,)`` int64 of the lane,
    and ``episode`` ``(B,)`` int64 the state's episode ids (−1 where the obstacles changed). Where a
    lane's ``static_of`` is its ``episode`` and not negative they are read, else computed and
    written (``static_of`` then its episode, or −1). ``static`` of shape ``(B, 0)``: none (taken
    in every call). The same bits either way."""
    nn = p.shape[1]
    nm = center.shape[1]
    two_r = 2.0 * r_drone
    rax, rbx, delta0, free, static, static_of, episode = region
    flags = free.shape[1] == nn and nn > 0
    keep = static.shape[1] == 2 and static_of.shape[0] > 0
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        h = False
        mn = np.inf
        have_low = keep and static_of[bi] == episode[bi] and episode[bi] >= 0
        if have_low:
            rmax = static[bi, 0]
            low = static[bi, 1]
        else:
            rmax = abs(r_drone)
            for j in range(nm):
                rmax = nmax(rmax, abs(radius[bi, j]) + abs(r_drone))
            low = np.nan  # (taken where a follower needs it)
            if keep:
                low = _static_low(center, rax, rbx, active, bi)
                have_low = True
                static[bi, 0] = rmax
                static[bi, 1] = low
                static_of[bi] = episode[bi] if episode[bi] >= 0 else -1
        bound = -np.inf  # (flags) the free followers' clearance bound, less its margins
        have_bound = False  # (computed at the lane's first free follower)
        mnm = np.inf  # mn + its margin
        t0 = known[bi]
        if t0 < np.inf and t0 == t0:
            # bounded by the running minimum (or 0, for the hits, after a collision)
            mn = nmax(t0, 0.0)
            mnm = mn + 1e-6 * (abs(mn) + rmax)  # NaN (nothing skipped) where a radius is NaN
        else:
            # seed mn with the exact clearance of the pair most likely to be the minimum (least
            # dx² + dy² − (R + r_drone)²): the loop below then skips more pairs. mn stays a value the
            # loop itself computes (the same pair, bit for bit), so the minimum is unchanged
            best = np.inf
            ba = -1
            bj = -1
            for ai in range(nn):
                for j in range(nm):
                    if active[bi, j]:
                        dx = p[bi, ai, 0] - center[bi, j, 0]
                        dy = p[bi, ai, 1] - center[bi, j, 1]
                        rr = radius[bi, j] + r_drone
                        v = (dx * dx + dy * dy) - rr * rr
                        if v < best:
                            best = v
                            ba = ai
                            bj = j
            if ba >= 0:
                d = _cyl_clearance(p[bi, ba, 0] - center[bi, bj, 0], p[bi, ba, 1] - center[bi, bj, 1],
                                   p[bi, ba, 2] - center[bi, bj, 2], radius[bi, bj], height[bi, bj], r_drone)
                if d == d:  # a NaN seed is left to the loop (which meets it in its own order)
                    mn = d
                    mnm = mn + 1e-6 * (abs(mn) + rmax)
        for ai in range(nn):
            px = p[bi, ai, 0]
            py = p[bi, ai, 1]
            pz = p[bi, ai, 2]
            if flags and free[bi, ai] and not have_bound:
                have_bound = True
                if not have_low:
                    low = _static_low(center, rax, rbx, active, bi)
                    have_low = True
                # (a NaN low, or one the bound cannot pass: the lane has none; no active envelope: NaN)
                if delta0 > 0.0 and delta0 < 1e6 and mnm < 1e6 and delta0 * low > mnm:
                    bound = delta0 * low
                    bound = bound - 1e-6 * bound - 1e-8
            if (flags and free[bi, ai] and mnm < bound and abs(px) <= 1e6 and abs(py) <= 1e6
                    and abs(pz) <= 1e6):
                if floor and pz < r_drone:  # (its every pair certainly above mn: only the floor)
                    h = True
                continue
            for j in range(nm):
                if not active[bi, j]:
                    continue
                dx = px - center[bi, j, 0]
                dy = py - center[bi, j, 1]
                s = dx * dx + dy * dy
                q = mnm + (radius[bi, j] + r_drone)
                dz = pz - center[bi, j, 2]
                vertical = abs(dz) - 0.5 * height[bi, j]
                if q >= 1e-150 and q <= 1e150 and s > q * q and s <= 1e300:
                    if vertical == vertical:
                        continue
                if vertical > 0.0 and vertical <= 1e150 and vertical - r_drone > mnm:
                    continue  # above or below the cylinder by more than the running minimum
                d = _cyl_clearance(dx, dy, dz, radius[bi, j], height[bi, j], r_drone)
                if not d >= mn:  # a new minimum (or NaN): mn = np.minimum(mn, d) as metrics_update takes it
                    mn = nmin(mn, d)
                    mnm = mn + 1e-6 * (abs(mn) + rmax)
                if d < 0:
                    h = True
            if floor and pz < r_drone:
                h = True
        if nm:
            dmin[bi] = mn
        if _pair_distances(p, bi, two_r, pairs):
            h = True
        hit[bi] = h
