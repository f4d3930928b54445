"""The metric accumulator's update (:meth:`vapf_env.metrics.MetricsAccumulator.update`) as a
numba kernel."""

from __future__ import annotations

import math

import numpy as np

from ..metrics import MetricArrays, StepMeasures
from . import jit_inline, nmax, nmin, span


@jit_inline
def metric_arrays(blocks):
    """The plain MetricArrays tuple of a MetricsAccumulator's ``blocks`` (its ``blocks``: the rows
    of :data:`vapf_env.metrics.ACC_FIELDS`, block by block in :data:`vapf_env.metrics.ACC_BLOCKS`'
    order)."""
    f, fn, fn1, fp, f3, i, bn1, bn, b = blocks
    return (fn[0], f[0], f[1], f[2], f[3], i[0], f[4], f[5], f[6], f[7], f[8], fn1[0], bn1[0], i[1], i[2], i[3],
            f3[0], f[9], i[4], f[10], f[11], fp[0], fp[1], fp[2], f[12], f[13], f[14], fn[1], fn[2], bn[0], f[15],
            f[16], b[0], f[17])


@jit_inline
def metrics_update(c, m, acc, lanes):
    """MetricsAccumulator.update on the lanes ``lanes``, in place on the accumulator's arrays ``acc``
    (a MetricArrays): ``c`` an :class:`~vapf_env._numba.arrays.Accumulate`, ``m`` the step's
    :class:`~vapf_env.metrics.StepMeasures`."""
    dt, tol, hold, stall_speed, stall_time, goal_radius = c  # an Accumulate
    m = StepMeasures(*m)
    time, pos_prev, pos, leader_prev, leader = m.time, m.pos_prev, m.pos, m.leader_prev, m.leader
    speed_all, leader_far, error, inside_any, collided = m.speed_all, m.leader_far, m.error, m.inside_any, m.collided
    clearance, pairs, alpha, beta, moving, mu, bank = m.clearance, m.pairs, m.alpha, m.beta, m.moving, m.mu, m.bank
    a = MetricArrays(*acc)
    path, leader_path, err_sum, err_max, err_last = a.path, a.leader_path, a.err_sum, a.err_max, a.err_last
    steps, time_acc, t_exit, run_start, formed_start = a.steps, a.time, a.t_exit, a.run_start, a.formed_start
    reconf, stall_timer, stall_counted, stalls, escapes = a.reconf, a.stall_timer, a.stall_counted, a.stalls, a.escapes
    half = 0.5 * stall_time
    collisions, min_clear, min_sep, pair_sum = a.collisions, a.min_clear, a.min_sep, a.pair_sum
    pair_min, pair_max, heading_sq, pitch_sq = a.pair_min, a.pair_max, a.heading_sq, a.pitch_sq
    rate_count, prev_alpha, prev_beta, prev_moving = a.rate_count, a.prev_alpha, a.prev_beta, a.prev_moving
    effort, max_bank = a.effort, a.max_bank
    hold_anchor, hold_time = a.hold_anchor, a.hold_time
    r2 = goal_radius * goal_radius
    nn = pos.shape[1]
    na = speed_all.shape[1]
    nm = clearance.shape[2]
    nc = clearance.shape[1]  # N, or 1 for the lane minima of geometry.collisions_min
    npairs = pairs.shape[1]
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        for n in range(nn):
            dx = pos[bi, n, 0] - pos_prev[bi, n, 0]
            dy = pos[bi, n, 1] - pos_prev[bi, n, 1]
            dz = pos[bi, n, 2] - pos_prev[bi, n, 2]
            path[bi, n] += math.sqrt(dx * dx + dy * dy + dz * dz)
        dx = leader[bi, 0] - leader_prev[bi, 0]
        dy = leader[bi, 1] - leader_prev[bi, 1]
        dz = leader[bi, 2] - leader_prev[bi, 2]
        leader_path[bi] += math.sqrt(dx * dx + dy * dy + dz * dz)
        e = error[bi]
        t = time[bi]
        err_sum[bi] += e
        err_max[bi] = nmax(err_max[bi], e)
        err_last[bi] = e
        steps[bi] += 1
        time_acc[bi] = t
        # reconfiguration time
        ins = inside_any[bi]
        if ins:
            t_exit[bi] = t
            reconf[bi] = np.nan
        ok = (not ins) and (e <= tol)
        if ok:
            if run_start[bi] != run_start[bi]:
                run_start[bi] = t
        else:
            run_start[bi] = np.nan
        rs = run_start[bi]
        if ok and t_exit[bi] == t_exit[bi] and reconf[bi] != reconf[bi] and (t - rs >= hold - 1e-9):
            reconf[bi] = rs - t_exit[bi]
        if e <= tol:
            if formed_start[bi] != formed_start[bi]:
                formed_start[bi] = t
        else:
            formed_start[bi] = np.nan
        # stalls
        far = leader_far[bi]
        cnt = 0
        esc = 0
        for k in range(na):
            slow = (speed_all[bi, k] < stall_speed) and far
            if slow:
                stall_timer[bi, k] = stall_timer[bi, k] + dt
            else:
                stall_timer[bi, k] = 0.0
            counted = stall_counted[bi, k] and slow
            new = slow and (stall_timer[bi, k] >= stall_time - 1e-9) and not counted
            if new:
                cnt += 1
            stall_counted[bi, k] = counted or new
            # the stall-escape trigger (laws.escape_trigger)
            st = stall_timer[bi, k]
            if st != 0.0:  # (at 0, floor(0 / half + 1e-9) < 1 for every half, NaN too: no trigger)
                now = math.floor(st / half + 1e-9)
                if now >= 1 and now > math.floor((st - dt) / half + 1e-9):
                    esc += 1
        stalls[bi] += cnt
        escapes[bi] += esc
        # the leader's hold timer (MetricsAccumulator.update)
        if hold_anchor[bi, 0] != hold_anchor[bi, 0]:
            for j in range(3):
                hold_anchor[bi, j] = leader_prev[bi, j]
        dx = leader[bi, 0] - hold_anchor[bi, 0]
        dy = leader[bi, 1] - hold_anchor[bi, 1]
        dz = leader[bi, 2] - hold_anchor[bi, 2]
        if dx * dx + dy * dy + dz * dz > r2 or not far:
            for j in range(3):
                hold_anchor[bi, j] = leader[bi, j]
            hold_time[bi] = 0.0
        else:
            hold_time[bi] = hold_time[bi] + dt
        # safety
        if collided[bi]:
            collisions[bi] += 1
        if nm:
            mn = clearance[bi, 0, 0]
            for n in range(nc):
                for j in range(nm):
                    mn = nmin(mn, clearance[bi, n, j])
            min_clear[bi] = nmin(min_clear[bi], mn)
        if npairs:
            mn = pairs[bi, 0]
            for k in range(npairs):
                q = pairs[bi, k]
                mn = nmin(mn, q)
                pair_sum[bi, k] += q
                pair_min[bi, k] = nmin(pair_min[bi, k], q)
                pair_max[bi, k] = nmax(pair_max[bi, k], q)
            min_sep[bi] = nmin(min_sep[bi], mn)
        # smoothness
        hs = 0.0
        ps = 0.0
        rc = 0
        ef = 0.0
        bk = 0.0
        for n in range(nn):
            both = moving[bi, n] and prev_moving[bi, n]
            if both:
                x = beta[bi, n] - prev_beta[bi, n]
                if not (x > -math.pi and x <= math.pi):  # wrapped to (-pi, pi] (NaN stays NaN)
                    x = math.atan2(math.sin(x), math.cos(x))
                db = x / dt
                da = (alpha[bi, n] - prev_alpha[bi, n]) / dt
                hs_n = db * db
                ps_n = da * da
                rc += 1
            else:
                hs_n = 0.0
                ps_n = 0.0
            if n == 0:
                hs = hs_n
                ps = ps_n
            else:
                hs = hs + hs_n
                ps = ps + ps_n
            prev_alpha[bi, n] = alpha[bi, n]
            prev_beta[bi, n] = beta[bi, n]
            prev_moving[bi, n] = moving[bi, n]
            m2 = mu[bi, n, 0] * mu[bi, n, 0] + mu[bi, n, 1] * mu[bi, n, 1] + mu[bi, n, 2] * mu[bi, n, 2]
            ab = abs(bank[bi, n])
            if n == 0:
                ef = m2
                bk = ab
            else:
                ef = ef + m2
                bk = nmax(bk, ab)
        heading_sq[bi] += hs
        pitch_sq[bi] += ps
        rate_count[bi] += rc
        effort[bi] += ef / nn * dt
        max_bank[bi] = nmax(max_bank[bi], bk)
