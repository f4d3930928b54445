"""One env step and the followers' observations of its new state as one kernel call
(:meth:`vapf_env._numba.step.StepContext.step_observe`): at B = 1 entering a kernel costs about
as much as its arithmetic, and the three calls would pass the new state's arrays twice more."""

from __future__ import annotations

import numpy as np

from ..metrics import MetricArrays
from . import jit
from .metrics import metric_arrays
from .observation import observe_followers
from .step import advance, finish
from .timers import escape_timer


#: the layout of :func:`step_observe`'s ``consts`` (one float64 array: at B = 1 each scalar
#: argument costs about as much to unbox as its share of the arithmetic): the slices of a Motion,
#: the LeaderGains' scalars, an Avoid, the cluster step's scalars, a flag (the stall escape's
#: trigger is given), a Finish's scalars, then the Finish's ``t2`` ``(N, 2)`` row by row
CONSTS_MOTION, CONSTS_GAINS, CONSTS_AVOID, CONSTS_CLUSTER, CONSTS_TRIGGER, CONSTS_FINISH = 0, 6, 13, 24, 30, 31
CONSTS_T2 = CONSTS_FINISH + 21


@jit
def step_observe(escape, consts, before, path, field, facc, lacc, error, after, cluster, fin, obs, lanes):
    """:func:`vapf_env._numba.timers.escape_timer` of the accumulator's timers where ``escape`` is
    not None (its output the stall timer), :func:`vapf_env._numba.step.advance` of the state
    ``before`` (a Bodies), then :func:`vapf_env._numba.step.finish` of the state it reached, then
    :func:`vapf_env._numba.observation.observe_followers` of that state, on the lanes ``lanes``.

    ``escape``: None or (the escape timer's scalars, its output ``(B,)``). ``consts``: every scalar
    of advance and finish as float64 (:data:`CONSTS_MOTION` ...: the flags as 1.0 / 0.0, the
    integers exactly). ``path``, ``field``, ``facc``, ``lacc``, ``after``: advance's; ``error``
    ``(B,)``: the leader law's formation error (LeaderGains.error). ``cluster``: None, or the
    composite leader's cluster step's arrays (the clusters, their spacing, the stall timer, the
    block ``(2, B, 1, M)`` int8 of the new memory and the gated latch). ``fin`` = (latch, field,
    goal, blocks, out): finish's arguments but the new state, the state before and the applied μ
    (all read from advance's), with ``latch`` the new state's leader latch, ``field`` its
    envelopes but the centres (a, b, active, under_allowed: the centres are the new ones) and
    ``blocks`` the accumulator's blocks (:attr:`vapf_env.metrics.MetricsAccumulator.blocks`).
    ``obs`` = (an Observe, the observations ``(B, N, dim)`` float32 written). The work arrays
    (LeaderArrays, the cluster step's, a Work) are allocated here: at B = 1 that costs less than
    passing them."""
    c = consts
    b, n = facc.shape[0], facc.shape[1]
    m = before[8].shape[1]
    latch, tail, goal, blocks, out = fin
    acc = metric_arrays(blocks)
    if escape is not None:
        a = MetricArrays(*acc)
        escape_timer(a.stall_timer, a.hold_time, a.hold_escapes, escape[0], escape[1])
    o = CONSTS_MOTION
    k = (c[o], c[o + 1], c[o + 2], int(c[o + 3]), c[o + 4] != 0.0, c[o + 5] != 0.0)
    o = CONSTS_GAINS
    gains = (c[o], c[o + 1], c[o + 2], c[o + 3] != 0.0, c[o + 4], c[o + 5], c[o + 6], error)
    o = CONSTS_AVOID
    avoid_c = (c[o], c[o + 1], c[o + 2], c[o + 3] != 0.0, c[o + 4] != 0.0, c[o + 5], c[o + 6], c[o + 7], c[o + 8],
               c[o + 9] != 0.0, c[o + 10] != 0.0)
    lwork = (np.empty((b, 1, 3)), np.empty((b, 1, 3)), np.empty((b, 1, 3)), np.empty((b, 1, m), dtype=np.bool_))
    if cluster is None:
        advance(k, gains, avoid_c, before, path, field, facc, lacc, after, lwork, None, lanes)
    else:
        o = CONSTS_CLUSTER
        cc = (c[o], c[o + 1], c[o + 2], c[o + 3], c[o + 4], c[o + 5])
        trig = 1 if c[CONSTS_TRIGGER] != 0.0 else 0
        cwork = (np.empty((b, 3)), np.empty((b, m)), np.empty((b, m)), np.empty((b, m)), np.empty((b, trig), dtype=np.bool_),
                 np.empty((b, 1), dtype=np.bool_), np.empty((b, 3)))
        advance(k, gains, avoid_c, before, path, field, facc, lacc, after, lwork,
                (cc, cluster[0], cluster[1], cluster[2], cwork, cluster[3]), lanes)
    kin, lead, center, time, stp, _ = after
    # the new state's Bodies (what the core's State.replace after advance holds) and envelopes
    now = (kin[0], kin[1], lead[0], lead[1], lead[2], lead[3], center, before[7], before[8], before[9], time, stp,
           latch)
    field_now = (center, tail[0], tail[1], tail[2], tail[3])
    o = CONSTS_FINISH
    fk = (c[o], c[o + 1], c[o + 2] != 0.0, c[o + 3], c[o + 4], c[o + 5], c[o + 6], c[o + 7], c[o + 8], c[o + 9],
          c[o + 10], c[o + 11], c[o + 12] != 0.0, c[CONSTS_T2:CONSTS_T2 + 2 * n].reshape((n, 2)), c[o + 13],
          int(c[o + 14]), c[o + 15], c[o + 16], c[o + 17], c[o + 18], c[o + 19], c[o + 20])
    dmin = np.empty(b)
    work = (dmin, dmin.reshape((b, 1, 1)) if m else np.empty((b, n, 0)), np.empty((b, n * (n - 1) // 2)),
            np.empty(b, dtype=np.bool_), np.empty((b, n)), np.empty((b, n + 1)), np.empty(b, dtype=np.bool_),
            np.empty((b, n), dtype=np.bool_), np.empty(b), np.empty((b, 0)), np.empty(0, dtype=np.int64),
            np.empty((b, 0)), np.empty((b, 0, 3)), np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64),
            np.empty((b, 0), dtype=np.bool_))  # (nothing carried, no State.region_free)
    finish(fk, now, (before[0], before[2], before[4]), field_now, (kin[2],), goal, acc, out, work, lanes)
    observe_followers(now, field_now, obs[0], obs[1], lanes)
