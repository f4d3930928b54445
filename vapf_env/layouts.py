"""Batched episode layouts: the arrays a reset writes into k lanes at once.

A :class:`Layouts` holds the start state of k lanes (followers, leader, obstacles padded to M,
target paths). :func:`from_scenarios` packs any :class:`vapf_env.scenarios.Scenario` list (the
generic path, and the one fixed scenarios are tiled from); the built-in randomised scenarios draw
theirs with :data:`vapf_env.scenarios.ScenarioSource.lanes`, which consumes every lane's
generator in the order its scalar ``build(rng)`` does, so that a lane gets the same layout bit for
bit, and leaves the generator in the same state, whatever the batch (tests/envs/test_resets.py).

The rejection sampler of the forest cylinders (:func:`sample_cylinders`) is the costly part: it
draws each lane's candidates as one block of uniforms and tests them in a kernel
(:mod:`vapf_env._numba.resets`, or the same code in Python without numba). Its distance tests are
made on squared distances and are decided only where they are certain (:data:`MARGIN`); a lane
with a test closer to its threshold than that is redrawn by the scalar reference loop. A lane
whose candidates' box its discs cover (every later candidate is surely rejected: a forest lane,
which never fits its 8 cylinders, after a few hundred of its 2000 tries in 72 % of lanes) stops
drawing there, and its generator is skipped over the remaining tries (``PCG64.advance``), where the
loop would have drawn them. Where every lane's bit generator is numpy's ``PCG64`` and numba is
installed, one kernel call samples all lanes, each drawing its uniforms from its own PCG64 state
in the kernel (:func:`vapf_env._numba.resets.sample_cylinders_pcg64`): nothing is drawn to spare,
copied or rewound.
"""

from __future__ import annotations

import os
from typing import Callable, NamedTuple, Sequence

import numpy as np

__all__ = ["Layouts", "PAD_CENTER", "from_scenarios", "tile", "obstacle_arrays", "accepted_arrays", "static_paths", "sample_cylinders",
           "MARGIN"]

PAD_CENTER = (0.0, 0.0, -1.0e3)  # the centre of an inactive (padding) obstacle slot [m]
PAD_SIZE = 0.1  # radius and height of a padding slot [m]

#: relative margin on squared distances within which the sampler does not decide a test itself
#: (Python's ``math.hypot``, which the reference uses, is within 1 ulp of the exact distance)
MARGIN = 1e-12


class Layouts(NamedTuple):
    """The start layout of k lanes (M obstacle slots, active ones first, the rest padding)."""

    followers: np.ndarray  # (k, N, 3) [m]
    leader: np.ndarray     # (k, 3) [m]
    center: np.ndarray     # (k, M, 3) [m], PAD_CENTER where inactive
    velocity: np.ndarray   # (k, M, 3) [m/s]
    radius: np.ndarray     # (k, M) [m]
    height: np.ndarray     # (k, M) [m]
    active: np.ndarray     # (k, M) bool
    target: tuple          # a vapf_env.scenarios.TargetPath of k lanes


def obstacle_arrays(per_lane: Sequence[Sequence[tuple]], m: int):
    """Padded obstacle arrays ``(k, m, ...)`` from per-lane lists of ``(cx, cy, cz, r, h)`` (static
    cylinders, in slot order). Returns (center, velocity, radius, height, active)."""
    k = len(per_lane)
    center = np.empty((k, m, 3))
    center[:] = PAD_CENTER
    radius = np.full((k, m), PAD_SIZE)
    height = np.full((k, m), PAD_SIZE)
    active = np.zeros((k, m), dtype=bool)
    counts = np.fromiter((len(lane) for lane in per_lane), dtype=np.int64, count=k)
    if counts.size and counts.max() > m:
        raise ValueError(f"a layout has {int(counts.max())} obstacles, more than its {m} slots")
    total = int(counts.sum())
    if total:
        flat = np.array([o for lane in per_lane for o in lane], dtype=float).reshape(total, 5)
        lane = np.repeat(np.arange(k), counts)
        slot = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        center[lane, slot] = flat[:, :3]
        radius[lane, slot] = flat[:, 3]
        height[lane, slot] = flat[:, 4]
        active[lane, slot] = True
    return center, np.zeros((k, m, 3)), radius, height, active


def accepted_arrays(acc: np.ndarray, nacc: np.ndarray, m: int):
    """Padded obstacle arrays ``(k, m, ...)`` of the sampler's accepted cylinders ``acc`` ``(k, C, 5)``
    (``(cx, cy, cz, r, h)``, the first ``nacc[i]`` of lane i; C <= m). Returns (center, velocity,
    radius, height, active)."""
    k, c = acc.shape[:2]
    if c > m:
        raise ValueError(f"{c} accepted cylinders per lane, more than {m} slots")
    active = np.zeros((k, m), dtype=bool)
    active[:, :c] = np.arange(c) < nacc[:, None]
    center = np.empty((k, m, 3))
    center[:] = PAD_CENTER
    radius = np.full((k, m), PAD_SIZE)
    height = np.full((k, m), PAD_SIZE)
    on = active[:, :c]
    center[:, :c][on] = acc[..., :3][on]
    radius[:, :c][on] = acc[..., 3][on]
    height[:, :c][on] = acc[..., 4][on]
    return center, np.zeros((k, m, 3)), radius, height, active


def static_paths(goals: np.ndarray):
    """The :class:`vapf_env.scenarios.TargetPath` of k static targets at ``goals`` ``(k, 3)`` [m]:
    what :func:`vapf_env.scenarios.target_path_arrays` gives for ``TargetSpec("static", goal)``."""
    from .scenarios import MAX_WAYPOINTS, TargetPath

    goals = np.asarray(goals, dtype=float)
    k = len(goals)
    w = MAX_WAYPOINTS + 1
    return TargetPath(kind=np.zeros(k, dtype=np.int64), start=goals.copy(), velocity=np.zeros((k, 3)),
                      amplitude=np.zeros((k, 3)), omega=np.full(k, 2 * np.pi / 1.0), radius=np.zeros(k),
                      phase=np.zeros(k), motion_time=np.zeros(k),
                      points=np.repeat(goals[:, None, :], w, axis=1), arclen=np.zeros((k, w)), speed=np.ones(k))


def from_scenarios(scenarios: Sequence, num_followers: int, m: int) -> Layouts:
    """Pack ``scenarios`` (one :class:`vapf_env.scenarios.Scenario` per lane) with ``m`` obstacle
    slots; ``ValueError`` where one has another follower count or more than ``m`` obstacles."""
    from .scenarios import target_path_arrays

    k = len(scenarios)
    for scn in scenarios:
        if scn.num_followers != num_followers:
            raise ValueError(f"scenario {scn.name!r} has {scn.num_followers} followers, the env has {num_followers}")
        if len(scn.obstacles) > m:
            raise ValueError(f"scenario {scn.name!r} has {len(scn.obstacles)} obstacles, more than max_obstacles={m}")
    center, velocity, radius, height, active = obstacle_arrays(
        [[o.center + (o.radius, o.height) for o in scn.obstacles] for scn in scenarios], m)
    for i, scn in enumerate(scenarios):
        for j, o in enumerate(scn.obstacles):
            velocity[i, j] = o.velocity
    followers = np.array([scn.followers for scn in scenarios], dtype=float).reshape(k, num_followers, 3)
    leader = np.array([scn.leader for scn in scenarios], dtype=float).reshape(k, 3)
    return Layouts(followers, leader, center, velocity, radius, height, active,
                   target_path_arrays([scn.target for scn in scenarios]))


def tile(one: Layouts, k: int) -> Layouts:
    """``k`` copies of the one-lane layout ``one``."""
    # (one copy: what repeat(1) gives; the method, not np.repeat's wrapper: ~2 µs a call at B = 1)
    rep = (lambda x: x.copy()) if k == 1 else (lambda x: x.repeat(k, axis=0))  # noqa: E731
    return Layouts(*[rep(x) for x in one[:7]], type(one.target)(*[rep(x) for x in one.target]))


# ----------------------------------------------------------------------------- the cylinder sampler

#: the saturation test's relative shrink of each disc's squared radius (far above the roundings of
#: the sampler's tests, ~1e-16), its quadtree depth and its budget of cells
SATURATION_SLACK = 1e-9
SATURATION_DEPTH = 12
SATURATION_CELLS = 512


def _candidate(x, y, r, qx, qy, qr, nq, below, above):
    """The tests of a candidate cylinder at (x, y) of radius r against the discs (qx, qy) of radius
    qr ``[:nq]``: (how many reject it surely, how many reject it or lie within the margin). The
    reference rejects where any distance is below r + qr; each test is decided branch-free, on
    squares, as surely below (d² < t²·below), surely not (d² > t²·above) or undecided; numba-compatible."""
    sure = 0
    near = 0
    for q in range(nq):
        dx = x - qx[q]
        dy = y - qy[q]
        thr = r + qr[q]
        d2 = dx * dx + dy * dy
        t2 = thr * thr
        sure += d2 < t2 * below
        near += d2 <= t2 * above
    return sure, near


def _accept(acc, i, n_acc, x, y, r, h, qx, qy, qr, nq, min_gap):
    """Lane ``i``'s cylinder number ``n_acc`` at (x, y), radius r, height h into ``acc`` as
    (x, y, h/2, r, h), and its disc (radius r + min_gap) as the ``nq``-th the next candidates are
    tested against; numba-compatible."""
    acc[i, n_acc, 0] = x
    acc[i, n_acc, 1] = y
    acc[i, n_acc, 2] = h / 2
    acc[i, n_acc, 3] = r
    acc[i, n_acc, 4] = h
    qx[nq] = x
    qy[nq] = y
    qr[nq] = r + min_gap


def _box_saturated(x_lo, x_span, y_lo, y_span, qx, qy, qr, nq, r_min, below, cells):
    """True only where every point of the box [x_lo, x_lo + x_span] × [y_lo, y_lo + y_span] lies
    inside one of the discs (qx, qy) of radius (r_min + qr)·√below shrunk by SATURATION_SLACK: a
    candidate of radius >= ``r_min`` there is surely rejected by the sampler's test
    (d² < (r + qr)²·below). Conservative: False where the quadtree cannot decide within
    SATURATION_DEPTH levels or SATURATION_CELLS cells; numba-compatible (``cells``: its stack)."""
    pad = 1e-9 * (abs(x_lo) + abs(x_span) + abs(y_lo) + abs(y_span) + 1.0)
    x0 = min(x_lo, x_lo + x_span) - pad
    x1 = max(x_lo, x_lo + x_span) + pad
    y0 = min(y_lo, y_lo + y_span) - pad
    y1 = max(y_lo, y_lo + y_span) + pad
    if not (x0 <= x1 and y0 <= y1) or nq == 0:  # (NaN bounds)
        return False
    shrink = below * (1.0 - SATURATION_SLACK)
    cells[0, 0], cells[0, 1], cells[0, 2], cells[0, 3], cells[0, 4] = x0, x1, y0, y1, 0.0
    top = 1
    visited = 0
    while top > 0:
        top -= 1
        cx0, cx1, cy0, cy1, depth = cells[top, 0], cells[top, 1], cells[top, 2], cells[top, 3], cells[top, 4]
        visited += 1
        if visited > SATURATION_CELLS:
            return False
        mx = 0.5 * (cx0 + cx1)
        my = 0.5 * (cy0 + cy1)
        centre_in = False
        whole = False
        for q in range(nq):
            rad = r_min + qr[q]
            if not rad > 0.0:
                continue
            r2 = rad * rad * shrink
            fx = max(abs(cx0 - qx[q]), abs(cx1 - qx[q]))  # the farthest corner
            fy = max(abs(cy0 - qy[q]), abs(cy1 - qy[q]))
            if fx * fx + fy * fy < r2:
                whole = True
                break
            ex = mx - qx[q]
            ey = my - qy[q]
            if ex * ex + ey * ey < r2:
                centre_in = True
        if whole:
            continue
        if not centre_in or depth >= SATURATION_DEPTH:
            return False
        d = depth + 1.0
        for sx in range(2):
            for sy in range(2):
                cells[top, 0] = cx0 if sx == 0 else mx
                cells[top, 1] = mx if sx == 0 else cx1
                cells[top, 2] = cy0 if sy == 0 else my
                cells[top, 3] = my if sy == 0 else cy1
                cells[top, 4] = d
                top += 1
    return True

def _sample_cylinders(u, lanes, drawn, box, keep, count, sizes, min_gap, max_tries, margin, acc, nacc, tries, flags,
                      checked):
    """Advance the rejection sampler of lanes ``i = lanes[row]`` with ``flags[i] == 0`` over their
    block of candidates ``u[row, :drawn[row]]`` (4 uniforms each: r, h, x, y); numba-compatible.

    ``box`` ``(k, 4)``: x_lo, x_span, y_lo, y_span of the candidates' box; ``keep`` ``(k, P, 3)``
    keep-out discs (x, y, radius); ``sizes`` = (r_lo, r_span, h_lo, h_span); ``acc`` ``(k, C, 5)``
    the accepted (x, y, h/2, r, h), ``nacc``/``tries`` ``(k,)`` the counts so far. Sets ``flags[i]``
    to 1 when the lane is complete (``count[i]`` accepted or ``max_tries`` tries), 2 when a test
    fell within ``margin`` of its threshold (undecided: the caller redraws the lane by the
    reference loop), 3 when the lane is saturated: every point of the candidates' box lies surely
    inside a disc, so each later candidate is surely rejected and the lane's layout is complete
    (the caller skips its generator over the remaining tries). ``checked`` ``(k,)``: the accepted
    count at the lane's last saturation test (−1: none), which is made again only after an
    acceptance.

    The saturation test is conservative (a quadtree over the box: a cell is covered where one disc,
    shrunk by a relative :data:`SATURATION_SLACK` and taken at the smallest candidate radius,
    contains its four corners; a cell whose centre no disc covers proves the box uncovered; past
    :data:`SATURATION_DEPTH` levels or :data:`SATURATION_CELLS` cells the box counts as uncovered), so
    it never marks a lane whose next candidate could be accepted.
    """
    r_lo, r_span, h_lo, h_span = sizes
    below, above = 1.0 - margin, 1.0 + margin
    npk = keep.shape[1]
    # the discs a candidate is tested against: the keep-out ones, then the accepted cylinders
    # (their radius plus min_gap)
    qx = np.empty(npk + acc.shape[1])
    qy = np.empty(npk + acc.shape[1])
    qr = np.empty(npk + acc.shape[1])
    cells = np.empty((4 * SATURATION_DEPTH + 4, 5))  # the quadtree's stack: x0, x1, y0, y1, depth
    for row in range(u.shape[0]):
        i = lanes[row]
        if flags[i] != 0:
            continue
        n_acc, n_try, want, flag = nacc[i], tries[i], count[i], 0
        for p in range(npk):
            qx[p] = keep[i, p, 0]
            qy[p] = keep[i, p, 1]
            qr[p] = keep[i, p, 2]
        for j in range(n_acc):
            qx[npk + j] = acc[i, j, 0]
            qy[npk + j] = acc[i, j, 1]
            qr[npk + j] = acc[i, j, 3] + min_gap
        nq = npk + n_acc
        x_lo, x_span, y_lo, y_span = box[i, 0], box[i, 1], box[i, 2], box[i, 3]
        for t in range(drawn[row]):
            if n_acc >= want or n_try >= max_tries:
                break
            n_try += 1
            r = r_lo + r_span * u[row, t, 0]
            x = x_lo + x_span * u[row, t, 2]
            y = y_lo + y_span * u[row, t, 3]
            sure, near = _candidate(x, y, r, qx, qy, qr, nq, below, above)
            if sure:
                continue
            if near:
                flag = 2
                break
            _accept(acc, i, n_acc, x, y, r, h_lo + h_span * u[row, t, 1], qx, qy, qr, nq, min_gap)
            nq += 1
            n_acc += 1
        if flag == 0 and (n_acc >= want or n_try >= max_tries):
            flag = 1
        if flag == 0 and n_acc > checked[i]:
            checked[i] = n_acc
            if _box_saturated(x_lo, x_span, y_lo, y_span, qx, qy, qr, nq, r_lo + min(r_span, 0.0), below, cells):
                flag = 3
        nacc[i], tries[i], flags[i] = n_acc, n_try, flag


def _kernels(use_numba: bool) -> tuple[Callable, Callable | None]:
    """(the block kernel, the PCG64 kernel or None): compiled where numba is installed and allowed,
    else the Python block kernel alone."""
    if use_numba and os.environ.get("VAPF_NO_NUMBA", "").strip().lower() not in ("1", "true", "yes"):
        try:
            from ._numba.resets import sample_cylinders as kernel, sample_cylinders_pcg64
            return kernel, sample_cylinders_pcg64
        except ImportError:
            pass
    return _sample_cylinders, None


#: lanes sampled together (their candidates, LANE_BLOCK x 8000 doubles for the forest, stay in cache)
LANE_BLOCK = 16

#: the candidate blocks a lane draws while it is not complete: FIRST_BLOCK tries, then BLOCK_GROWTH
#: times as many at each round (what a lane draws beyond the tries it uses is rewound: a random
#: lane needs 5 tries at the median, 68 at the 99th percentile, a forest lane all 2000)
FIRST_BLOCK = 16
BLOCK_GROWTH = 8


def sample_cylinders(rngs: Sequence[np.random.Generator], count, x_lo, x_hi, y_half: float, keep, min_gap: float,
                     *, reference: Callable, r_range=(0.3, 0.55), h_range=(2.5, 4.0), max_tries: int = 2000,
                     first_block: int | None = None, use_numba: bool = True):
    """The forest cylinders of k lanes, as the reference rejection loop
    (:func:`vapf_env.scenarios._forest_layout`) draws them from each lane's generator, leaving
    each generator where the loop leaves it.

    Args:
        rngs: k generators. count ``(k,)`` int: cylinders wanted; x_lo, x_hi ``(k,)`` [m]: the x
            range; y_half [m]: |y| bound; keep ``(k, P, 3)``: keep-out discs (x, y, radius) [m];
            min_gap [m] between surfaces; r_range, h_range [m]: radius and height ranges.
        reference: ``reference(rng, lane) -> list[(cx, cy, cz, r, h)]``, the scalar loop for one
            lane (used for a lane whose test is undecided within :data:`MARGIN`).
        first_block: tries in a lane's first round (None: :data:`FIRST_BLOCK`), then
            :data:`BLOCK_GROWTH` times as many each round: the block sampler draws a round's
            candidates at once, and both samplers test saturation at the rounds' ends (the result
            is the same for any, only the cost differs).
    Returns: ``acc`` ``(k, C, 5)``: per lane the accepted ``(cx, cy, cz, r, h)`` in acceptance
    order (C = max count), and ``nacc`` ``(k,)`` how many.
    """
    k = len(rngs)
    first_block = FIRST_BLOCK if first_block is None else int(first_block)
    count = np.asarray(count, dtype=np.int64).reshape(k)
    x_lo = np.asarray(x_lo, dtype=float).reshape(k)
    x_hi = np.asarray(x_hi, dtype=float).reshape(k)
    # (writeable: a broadcast keep-out of one lane is a contiguous read-only view, which numba
    # would compile the sampler anew for)
    keep = np.require(keep, dtype=float, requirements="CAW").reshape(k, -1, 3)
    # Generator.uniform(lo, hi) is lo + (hi - lo) * next_double
    box = np.stack([x_lo, x_hi - x_lo, np.full(k, -y_half), np.full(k, y_half - (-y_half))], axis=1)
    sizes = (float(r_range[0]), float(r_range[1]) - float(r_range[0]), float(h_range[0]),
             float(h_range[1]) - float(h_range[0]))
    kernel, pcg64_kernel = _kernels(use_numba)
    c = max(int(count.max()) if k else 0, 1)
    acc = np.zeros((k, c, 5))
    nacc = np.zeros(k, dtype=np.int64)
    flags = np.where(count <= 0, 1, 0).astype(np.int64)
    saved = [rng.bit_generator.state if f == 0 else None for rng, f in zip(rngs, flags)]
    first = first_block if count.max(initial=0) < max_tries else max_tries
    args = (box, keep, count, sizes, float(min_gap), max_tries)
    if pcg64_kernel is not None and k and all(type(rng.bit_generator) is np.random.PCG64 for rng in rngs):
        _sample_in_kernel(pcg64_kernel, rngs, saved, first, args, acc, nacc, flags)
    else:
        _sample_blocks(kernel, rngs, saved, first, args, acc, nacc, flags)
    for i, (rng, flag) in enumerate(zip(rngs, flags.tolist())):
        if flag == 2:  # undecided within the margin: the reference loop, from the saved state
            rng.bit_generator.state = saved[i]
            found = reference(rng, i)
            nacc[i] = len(found)
            if found:
                acc[i, :len(found)] = found
    return acc, nacc


def _sample_in_kernel(kernel, rngs, saved, first, args, acc, nacc, flags):
    """:func:`sample_cylinders` by one call of the PCG64 kernel: each lane draws from its own
    generator's state in the kernel (nothing drawn to spare), which is written back to it (but
    for lanes flagged undecided, which the caller redraws)."""
    max_tries = args[-1]
    checks, total, block = [], 0, first  # the rounds' ends (where the block sampler tests saturation)
    while total + block < max_tries:
        total += block
        checks.append(total)
        block *= BLOCK_GROWTH
    st = np.array([_pcg64_words(s) if s is not None else (0, 0, 0, 1) for s in saved], dtype=np.uint64)
    kernel(st, *args, MARGIN, np.array(checks, dtype=np.int64), acc, nacc, flags)
    for rng, state, flag, (hi, lo, _, _) in zip(rngs, saved, flags.tolist(), st.tolist()):
        if state is not None and flag != 2:
            state["state"]["state"] = (hi << 64) | lo  # (the saved dict, a copy, keeps its half-word)
            rng.bit_generator.state = state


def _sample_blocks(kernel, rngs, saved, first, args, acc, nacc, flags):
    """:func:`sample_cylinders` by rounds of candidate blocks drawn from the generators (any bit
    generator): each lane's generator is left after the tries it used (rewound where a block drew
    more, skipped ahead where the lane saturated), but for lanes flagged undecided."""
    box, keep, count, sizes, min_gap, max_tries = args
    k = len(rngs)
    tries = np.zeros(k, dtype=np.int64)
    checked = np.full(k, -1, dtype=np.int64)  # the accepted count at each lane's last saturation test
    used = [0] * k  # uniforms drawn from each generator so far
    buf = np.empty((min(k, LANE_BLOCK), max_tries, 4))
    rows = buf.reshape(buf.shape[0], -1)  # each lane's candidates as one row of uniforms
    for lo in range(0, k, LANE_BLOCK):  # blocks of lanes: their candidates stay in cache
        block = first
        while True:
            todo = lo + np.nonzero(flags[lo:lo + LANE_BLOCK] == 0)[0]
            if not len(todo):
                break
            want = np.minimum(block, max_tries - tries[todo])
            u = buf[:len(todo), :int(want.max())]
            for row, (i, w) in enumerate(zip(todo.tolist(), want.tolist())):
                rngs[i].random(out=rows[row, :4 * w])
                used[i] += 4 * w
            kernel(u, todo, want, box, keep, count, sizes, min_gap, max_tries, MARGIN, acc, nacc, tries, flags,
                   checked)
            block = min(block * BLOCK_GROWTH, max_tries)
    for i, (rng, flag, n_try) in enumerate(zip(rngs, flags.tolist(), tries.tolist())):
        if flag == 3:  # saturated: the loop's remaining tries are all rejected; skip them
            _skip_doubles(rng, 4 * max_tries - used[i], saved[i])
        elif flag != 2 and used[i] > 4 * n_try:  # drew candidates the loop does not use: rewind
            rng.bit_generator.state = saved[i]
            rng.random(4 * n_try)


def _pcg64_words(state: dict) -> tuple[int, int, int, int]:
    """A PCG64 state dict's 128-bit state and increment as (state hi, state lo, inc hi, inc lo)."""
    s, inc = state["state"]["state"], state["state"]["inc"]
    return s >> 64, s & 0xFFFFFFFFFFFFFFFF, inc >> 64, inc & 0xFFFFFFFFFFFFFFFF


#: bit generators whose ``advance(n)`` is n 64-bit draws (one per double), as drawing them leaves it
_ADVANCE_BY_DRAWS = (np.random.PCG64, np.random.PCG64DXSM)


def _skip_doubles(rng: np.random.Generator, n: int, saved: dict):
    """Leave ``rng`` where drawing ``n`` more doubles would (``saved``: a state of it from before
    this sampler drew, for its buffered 32-bit half-word, which drawing doubles keeps and
    ``advance`` clears). PCG64 jumps (``advance``); any other bit generator draws them."""
    if n <= 0:
        return
    bg = rng.bit_generator
    if type(bg) not in _ADVANCE_BY_DRAWS:
        rng.random(n)
        return
    bg.advance(n)
    if saved.get("has_uint32"):
        state = bg.state
        state["has_uint32"], state["uinteger"] = saved["has_uint32"], saved["uinteger"]
        bg.state = state
