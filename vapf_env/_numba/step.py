"""The core step of :mod:`vapf_env.step` as two fused numba kernels: :func:`advance` (the leader
law, integration, clock, obstacles, target) and :func:`finish` (measurements, metric update,
outcome, reward), and :class:`StepContext`, which calls them for one core."""

from __future__ import annotations

import math
import operator

import numpy as np

from ..laws import ObstacleField
from ..metrics import MetricArrays, planar_basis
from .. import laws as reference
from ..clusters import CLUSTER_WIDTH, LOOKAHEAD, SWITCH_MARGIN
from ..step import Advanced, BlockStepResult, StepResult, escape_time, leader_law
from . import (PARALLEL, PARALLEL_MIN_LANES, chunk, exact, jit, jit_inline, kernel_array, launch, pjit, plain, prange,
               span, threaded)
from .clusters import leader_cluster
from .direct import DirectCall, plain_f64
from .arrays import (Actions, Bodies, Finish, Goal, LeaderArrays, Motion, Previous, StepOut, Work, avoid, leader_gains,
                     bodies, observe)
from .flight import flight3
from .formation_fit import planar_error
from .geometry import collisions_min, inside_any, new_carry, no_carry
from .integration import integrate, integrate_rows
from .laws import leader_control
from .metrics import metrics_update
from .targets import target_state


@jit
def advance(k, gains, avoid_c, before, path, field, facc, lacc, after, work, cluster, lanes):
    """vapf_env.step.advance on the lanes ``lanes``: the state ``before`` (a Bodies) with follower
    accelerations ``facc`` ``(B, N, 3)`` into ``after``, under ``k`` (a Motion). Where
    ``k.leader_law`` the leader law (``gains``, a LeaderGains, and ``avoid_c``, an Avoid, on the
    envelopes ``field``, with ``work``, a LeaderArrays) gives the leader's acceleration, else
    ``lacc`` ``(B, 3)`` does. The target is evaluated on ``path`` (a TargetPath) at the new time.
    Where not ``k.move`` ``after.obstacle_center`` is not written (it is the carried centre array:
    center + velocity·dt == center bit for bit).

    ``after`` = (kin, lead, obstacle_center, time, step, leader_latch): the arrays of an Advanced,
    the others in two blocks (one argument each: at small B every argument costs more than the
    arithmetic), kin ``(3, B, N, 3)`` = (pos, vel, mu), lead ``(5, B, 3)`` = (leader_pos, leader_vel,
    target_pos, target_vel, leader_mu).

    ``cluster``: None, or the composite leader's cluster step (:func:`vapf_env._numba.clusters.leader_cluster`)
    run first, as (its scalars, the clusters ``(B, M)``, the spacing ``(B, M)``, the stall timer ``(B,)``,
    its work arrays, the block ``(2, B, 1, M)`` int8 of the new memory and the gated latch): the
    leader law then avoids the grown envelopes with the gated latch, pulled to the cluster step's aim
    (clusters.leader_aim) instead of the target."""
    k = Motion(*k)
    s = Bodies(*before)
    kin, lead, center_o, time_o, step_o, latch_o = after
    a = Advanced(kin[0], kin[1], lead[0], lead[1], lead[2], lead[3], center_o, time_o, step_o, latch_o, kin[2],
                 lead[4])
    lim = (k.dt, k.a_max, k.v_max, k.substeps)  # a Limits
    if k.leader_law:
        w = LeaderArrays(*work)
        if cluster is not None:
            cc, labels, spacing, stall, cwork, block = cluster
            clear = np.empty((s.leader_pos.shape[0], 1), dtype=np.bool_)  # (the leader clear of the grown regions)
            leader_cluster(cc, s.leader_pos[:, None], s.target_pos, s.target_vel, field, labels, spacing,
                           s.leader_latch[:, None], stall, cwork, block[1], block[0], clear, lanes)
            grown = (field[0], cwork[1], field[2], field[3], field[4])
            leader_control(s.leader_pos[:, None], s.leader_vel[:, None], cwork[6], s.target_vel, grown,
                           block[1], clear, gains, avoid_c, w, a.leader_latch[:, None], lanes)
        else:
            leader_control(s.leader_pos[:, None], s.leader_vel[:, None], s.target_pos, s.target_vel, field,
                           s.leader_latch[:, None], np.empty((s.leader_pos.shape[0], 0), dtype=np.bool_), gains,
                           avoid_c, w, a.leader_latch[:, None], lanes)
        integrate(s.leader_pos, s.leader_vel, w.mu[:, 0], lim, (a.leader_pos, a.leader_vel, a.leader_mu), lanes)
    else:
        integrate(s.leader_pos, s.leader_vel, lacc, lim, (a.leader_pos, a.leader_vel, a.leader_mu), lanes)
    integrate_rows(s.pos, s.vel, facc, lim, (a.pos, a.vel, a.mu), lanes)
    center, ovel, dt = s.obstacle_center, s.obstacle_vel, k.dt
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        a.time[bi] = s.time[bi] + dt
        a.step[bi] = s.step[bi] + 1
        if k.move:
            for j in range(center.shape[1]):
                for c in range(3):
                    a.obstacle_center[bi, j, c] = center[bi, j, c] + ovel[bi, j, c] * dt
    target_state(path, a.time, a.target_pos, a.target_vel, lanes)


@jit_inline
def _measure(k, now, field, act, out, work, known, lanes):
    """The measurements of the state ``now`` (a Bodies; envelopes ``field``) after applying
    ``act.mu``: collisions (the clearance as its lane minimum ``work.dmin``, bounded by the
    accumulator's running minimum ``known``: :func:`collisions_min`), the influence-region
    test, the followers' flight angles and aircraft mapping, every agent's speed, the leader's
    distance to the target, leader_far and moving; the formation error where ``k.planar``."""
    if k.planar:
        planar_error(now.pos, now.leader_pos, k.t2, k.ss, out.error, lanes)
    inside_any(now.pos, now.leader_pos, field, k.delta0, work.inside, work.free,
               (work.margin, work.anchor, work.carried, work.episode), lanes)  # (first: its flags)
    collisions_min(now.pos, field.center, now.obstacle_radius, now.obstacle_height, field.active, k.r_drone, k.floor,
                   known, work.dmin, work.pairs, out.hit,
                   (field.a, field.b, k.delta0, work.free, work.static, work.static_of, work.episode), lanes)
    flight3(now.vel, act.mu, (k.mass, k.gravity, k.drag_coeff),
            (out.alpha, out.beta, work.speed, out.bank, out.lift, out.thrust), lanes)
    nn = now.pos.shape[1]
    lvel, lpos, tpos = now.leader_vel, now.leader_pos, now.target_pos
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        for n in range(nn):
            s = work.speed[bi, n]
            work.speed_all[bi, n] = s
            work.moving[bi, n] = s >= k.stall_speed
        vx = lvel[bi, 0]
        vy = lvel[bi, 1]
        vz = lvel[bi, 2]
        work.speed_all[bi, nn] = math.sqrt(vx * vx + vy * vy + vz * vz)
        ex = lpos[bi, 0] - tpos[bi, 0]
        ey = lpos[bi, 1] - tpos[bi, 1]
        ez = lpos[bi, 2] - tpos[bi, 2]
        dg = math.sqrt(ex * ex + ey * ey + ez * ez)
        work.d_goal[bi] = dg
        work.leader_far[bi] = dg > k.goal_radius


@jit_inline
def _outcome(k, now, prev, goal, act, acc, out, work, lanes):
    """The success / termination logic, MetricsAccumulator.mark_success and step.shaped_reward of
    the step from ``prev`` (a Previous) to ``now``, into ``out`` and ``acc`` (a MetricArrays)."""
    nn = act.mu.shape[1]
    mwf = -k.w_formation
    mwe = -k.w_effort
    mu, a_max = act.mu, k.a_max
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        gx = now.leader_pos[bi, 0] - goal.pos[bi, 0]
        gy = now.leader_pos[bi, 1] - goal.pos[bi, 1]
        gz = now.leader_pos[bi, 2] - goal.pos[bi, 2]
        near_goal = math.sqrt(gx * gx + gy * gy + gz * gz) < k.goal_radius
        t = now.time[bi]
        h = out.hit[bi]
        clean = (not h) and acc.collisions[bi] == 0 and near_goal and (t >= goal.time[bi] - 1e-9)
        at_horizon = now.step[bi] >= k.horizon_steps
        fs = acc.formed_start[bi]
        formed_for = 0.0 if fs != fs else t - fs
        held = formed_for >= k.hold_time - 1e-9
        e = out.error[bi]
        ok = clean and (held or (at_horizon and (e <= k.formation_tol)))
        out.success[bi] = ok
        if ok and not acc.success[bi]:
            acc.time_to_goal[bi] = t
        acc.success[bi] = acc.success[bi] or ok
        term = h or ok
        out.terminated[bi] = term
        out.truncated[bi] = at_horizon and not term
        px = prev.leader_pos[bi, 0] - prev.target_pos[bi, 0]
        py = prev.leader_pos[bi, 1] - prev.target_pos[bi, 1]
        pz = prev.leader_pos[bi, 2] - prev.target_pos[bi, 2]
        progress = (math.sqrt(px * px + py * py + pz * pz) - work.d_goal[bi]) / k.v_dt
        coll = 1.0 if h else 0.0
        shared = mwf * e - k.w_collision * coll + k.w_progress * progress
        for n in range(nn):
            a0 = mu[bi, n, 0] / a_max
            a1 = mu[bi, n, 1] / a_max
            a2 = mu[bi, n, 2] / a_max
            own = mwe * (a0 * a0 + a1 * a1 + a2 * a2)
            out.reward[bi, n] = shared + own


@jit
def finish(k, now, prev, field, act, goal, acc, out, work, lanes):
    """vapf_env.step.finish on the lanes ``lanes``, in one call: :func:`_measure`, then
    :func:`metrics_update` of ``acc`` (a MetricArrays; the clearance is ``work.clearance``, the
    view of the lane minima), then :func:`_outcome`. ``k``: a Finish; ``now``: a Bodies; ``prev``:
    a Previous; ``field``: the envelopes of ``now``; ``act``: an Actions; ``goal``: a Goal; ``out``:
    (error ``(B,)``, flags ``(4, B)`` bool, per_drone ``(6, B, N)``), the arrays of a StepOut in
    blocks (as in :func:`advance`); ``work``: a Work. (The three parts are one kernel: at small B,
    entering a kernel costs more than they compute.)"""
    k = Finish(*k)
    field = ObstacleField(*field)
    now = Bodies(*now)
    prev = Previous(*prev)
    act = Actions(*act)
    goal = Goal(*goal)
    acc = MetricArrays(*acc)
    error, flags, per_drone = out
    out = StepOut(error, flags[0], flags[1], flags[2], flags[3], per_drone[0], per_drone[1], per_drone[2],
                  per_drone[3], per_drone[4], per_drone[5])
    work = Work(*work)
    _measure(k, now, field, act, out, work, acc.min_clear, lanes)
    metrics_update((k.dt, k.formation_tol, k.hold_time, k.stall_speed, k.stall_time, k.goal_radius),
                   (now.time, prev.pos, now.pos, prev.leader_pos, now.leader_pos, work.speed_all, work.leader_far,
                    out.error, work.inside, out.hit, work.clearance, work.pairs, out.alpha, out.beta, work.moving,
                    act.mu, out.bank), acc, lanes)
    _outcome(k, now, prev, goal, act, acc, out, work, lanes)


# ----------------------------------------------------------------------------- parallel forms
@pjit
def advance_par(k, gains, avoid_c, before, path, field, facc, lacc, after, work, nt):
    """:func:`advance` on ``nt`` chunks of lanes at once (without the fused cluster step: a parallel
    form takes no nested tuples, so the caller runs :func:`leader_cluster` first on threads)."""
    for i in prange(nt):
        advance(k, gains, avoid_c, before, path, field, facc, lacc, after, work, None, chunk(i, nt, facc.shape[0]))


PARALLEL[advance] = advance_par


@pjit
def finish_par(k, now, prev, field, act, goal, acc, out, work, nt):
    """:func:`finish` on ``nt`` chunks of lanes at once."""
    for i in prange(nt):
        finish(k, now, prev, field, act, goal, acc, out, work, chunk(i, nt, now[0].shape[0]))


PARALLEL[finish] = finish_par


# ----------------------------------------------------------------------------- the caller
class StepContext:
    """The numba backend's step context of one core: the config's scalars as the kernels take them
    (converted once, at construction) and the work arrays the kernels overwrite at every step.

    ``config``, ``template`` ``(N, 3)``, ``horizon_steps``: the core's; ``b``, ``n``, ``m``: its B,
    N and M."""

    def __init__(self, config, template, horizon_steps, b, n, m):
        self._args = (config, template, horizon_steps, b, n, m)
        c, g, w = config, config.gains, config.reward
        t2, planar = planar_basis(template)
        self.template = template
        self.planar = bool(planar)
        self.leader_law = leader_law(c)
        self.vortex = c.leader != "conventional"
        keep_vertical, self.escapes, unit_heading = reference.law_options(c.leader)
        self._config = c
        from ..backend import resolve

        self._backend = resolve("numba")  # its cluster kernel (vapf_env.clusters' twin)
        motion = (float(c.dt), float(c.a_max), float(c.v_max), int(c.substeps), self.leader_law)
        self._motion_move, self._motion_still = motion + (True,), motion + (False,)  # a Motion each
        self._composite = self.leader_law and c.leader == "composite"
        from .fused import step_observe  # (that module imports this one)

        self._direct = DirectCall(step_observe)  # the fused step, without the dispatcher's typing where it can
        # the Bodies of the State the last fused step made (its arrays and the ones it carried)
        self._expect: tuple = (None,) * len(Bodies._fields)
        # the plan the last fused step left for the next one from the State it made (step_observe)
        self._replay: tuple | None = None
        #: fused steps that replayed the last one's arguments (:meth:`_replay_step`)
        self.replayed = 0
        # the LeaderGains: with the feedback off, and (where the law has it) on but for the formation
        # error, which each step adds
        self._gains_off = leader_gains(g, c.leader, None, b)
        self._gains = leader_gains(g, c.leader, np.zeros(b), b)[:-1]
        self._feedback = self._gains[4] != 0.0
        self._avoid = avoid(g, vortex=self.vortex, floor=c.floor, r_drone=c.r_drone, floor_length=c.floor_length,
                            min_speed=c.stall_speed, keep_vertical=keep_vertical, unit_heading=unit_heading)
        self._finish = plain(Finish(
            dt=float(c.dt), r_drone=float(c.r_drone), floor=bool(c.floor), delta0=float(g.delta0), mass=float(c.mass),
            gravity=float(c.gravity), drag_coeff=float(c.drag_coeff), goal_radius=float(c.goal_radius),
            stall_speed=float(c.stall_speed), stall_time=float(c.stall_time), formation_tol=float(c.formation_tol),
            hold_time=float(c.hold_time), planar=self.planar,
            t2=np.zeros((n, 2)) if t2 is None else np.array(t2),  # (a writeable copy of the read-only cached
            # basis: one type for planar and other templates, one compilation of the kernels that take it)
            ss=float((template * template).sum()), horizon_steps=int(horizon_steps), v_dt=float(c.v_max * c.dt),
            a_max=float(c.a_max), w_formation=float(w.formation), w_collision=float(w.collision),
            w_progress=float(w.progress), w_effort=float(w.effort)))
        self._no_leader_accel = np.empty((0, 3))
        self._path_memo = (None, None)  # (a TargetPath, its plain tuple)
        self._acc_memo = (None, None)  # (a MetricArrays, its plain tuple)
        self._tail_memo = (None, None)  # (an ObstacleField, its plain tuple but the centres)
        self._observe_c = observe(c)  # the config's Observe
        # (the escape timer's arguments given, those the kernel takes; its output array is this
        # context's, overwritten at every step): step_observe's
        self._escape_memo = (None, (None,))
        self._field_memo = (None, None)  # (an ObstacleField, its plain tuple)
        # the composite leader's cluster step (clusters.leader_cluster): its scalars and work arrays
        self._cluster_c = (float(g.delta0), float(CLUSTER_WIDTH * g.r_a), float(LOOKAHEAD), float(c.dt),
                           float(escape_time(c)), float(SWITCH_MARGIN * g.r_a))
        self._cluster_work = (np.empty((b, 3)), np.empty((b, m)), np.empty((b, m)), np.empty((b, m)),
                              np.empty((b, 1), dtype=bool), np.empty((b, 1), dtype=bool), np.empty((b, 3)))
        self._no_trigger, self._no_stall = np.empty((b, 0), dtype=bool), np.empty(b)
        self._no_clear = np.empty((b, 0), dtype=bool)  # (leader_cluster on threads: the law tests its pairs itself)
        self._latch_work = np.empty((b, m), dtype=np.int8)  # the composite law's latch, before the cluster memory
        # the work arrays without a stall trigger (no stall timer given, or a law without escapes)
        self._cluster_work_no_trigger = self._cluster_work[:4] + (self._no_trigger,) + self._cluster_work[5:]
        self._cluster_memo = None
        self._consts: dict = {}  # (obstacles move, feedback on, trigger given) -> the fused kernel's consts
        # work arrays: every element is written by the kernels before it is read
        self._leader_work = plain(LeaderArrays(np.empty((b, 1, 3)), np.empty((b, 1, 3)), np.empty((b, 1, 3)),
                                               np.empty((b, 1, m), dtype=bool)))
        dmin = np.empty(b)
        none = no_carry(b)
        self._work = plain(Work(
            dmin=dmin, clearance=dmin.reshape(b, 1, 1) if m else np.empty((b, n, 0)),
            pairs=np.empty((b, n * (n - 1) // 2)), inside=np.empty(b, dtype=bool), speed=np.empty((b, n)),
            speed_all=np.empty((b, n + 1)), leader_far=np.empty(b, dtype=bool), moving=np.empty((b, n), dtype=bool),
            d_goal=np.empty(b), static=np.empty((b, 2)), static_of=np.full(b, -1, dtype=np.int64),  # (carried)
            margin=none[0], anchor=none[1], carried=none[2], episode=none[3],
            free=np.empty((b, 0), dtype=bool)))
        self._carry = new_carry(b, n)  # (inside_any's carried margins, from the states this context made)
        self._carry_key = None  # the obstacle arrays of the state they were last taken on (_obstacles)
        self._moved = np.full(b, -1, dtype=np.int64)  # (the episodes given where the obstacles changed: none carried)
        self._delta0 = float(g.delta0)

    def _advance_args(self, state, leader_field, follower_accel, leader_accel, obstacles_move, stall_timer,
                      error=None):
        """(the arguments of the :func:`advance` kernel but the lanes, the new state's leader latch)
        for :meth:`advance`; where the composite leader's cluster step runs on threads it runs here,
        first, and the cluster argument is None. ``error`` ``(B,)``: the formation error of
        ``state`` (the composite leader's formation feedback; None: none)."""
        b, n = state.pos.shape[:2]
        m = state.obstacle_center.shape[1]
        facc = kernel_array(exact(follower_accel, (b, n, 3)))  # (a user's array: one layout, one compilation)
        law = self.leader_law
        # (where the law drives the leader no acceleration is given; where not, the field is unread)
        lacc = self._no_leader_accel if law else kernel_array(exact(leader_accel, (b, 3)))
        source = leader_field if law else state.obstacle_field()
        if source is not self._field_memo[0]:  # its plain tuple (static obstacles: one ObstacleField an episode)
            self._field_memo = (source, tuple(source))
        field = self._field_memo[1]
        # the new arrays, as views of three blocks (fewer allocations: at small B they cost more
        # than the arithmetic)
        kin, lead = np.empty((3, b, n, 3)), np.empty((5, b, 3))
        center = np.empty((b, m, 3)) if obstacles_move else state.obstacle_center
        time, stp = np.empty(b), np.empty(b, dtype=np.int64)
        if self._composite:  # the law's latch is its work (the new state's is the cluster memory, below)
            latch = self._latch_work
        else:
            latch = np.empty((b, m), dtype=np.int8) if law and self.vortex else state.leader_latch
        k = self._motion_move if obstacles_move else self._motion_still  # a Motion
        before = bodies(state)
        cluster = None
        if self._composite:  # its grown envelopes and its cluster memory
            labels, spacing = self._clusters_of(field)
            block = np.empty((2, b, 1, m), dtype=np.int8)  # the new memory and the gated latch
            if not self.escapes or stall_timer is None:
                stall = None
            elif stall_timer is not self._escape_memo[1][-1]:  # (the fused step's own output array is exact)
                stall = exact(stall_timer, (b,))
            else:
                stall = stall_timer
            work = self._cluster_work if stall is not None else self._cluster_work_no_trigger
            stall = self._no_stall if stall is None else stall
            if b >= PARALLEL_MIN_LANES and threaded(b):
                # the cluster step on its own (parallel) kernel first, then the law on its result
                launch(leader_cluster, b, self._cluster_c, state.leader_pos[:, None], state.target_pos,
                       state.target_vel, field, labels, spacing, state.leader_latch[:, None], stall, work, block[1],
                       block[0], self._no_clear)
                cw = self._cluster_work
                field = (field[0], cw[1], field[2], field[3], field[4])  # the grown envelopes (this step only)
                # the Bodies' target_pos: the leader's aim (read only by the leader law), its
                # leader_latch: the gated one
                before = before[:4] + (cw[6],) + before[5:-1] + (block[1, :, 0],)
            else:  # fused into the step kernel (one call: at small B each call costs more than the arithmetic)
                cluster = (self._cluster_c, labels, spacing, stall, work, block)
            latch_new = block[0, :, 0]  # the new state's latch: the cluster memory
        else:
            latch_new = latch
        path = state.target
        if path is not self._path_memo[0]:  # the target path's plain tuple, once per path (an episode)
            self._path_memo = (path, tuple(path))
        gains = self._gains + (exact(error, (b,)),) if self._feedback and error is not None else self._gains_off
        return (k, gains, self._avoid, before, self._path_memo[1], field, facc, lacc,
                (kin, lead, center, time, stp, latch), self._leader_work, cluster), latch_new

    def __reduce__(self):
        # a copy or an unpickled context is built anew from the core's arguments: what else it holds
        # is caches keyed by identity, work arrays (some views of others, which a copy would part)
        # and the replay plan, whose compiled entry point is this process's code
        return StepContext, self._args

    def advance(self, state, leader_field, follower_accel, leader_accel, obstacles_move, stall_timer=None,
                error=None):
        """:meth:`vapf_env.backend.Backend.advance` (the composite leader's grown envelopes and cluster
        memory, with its stall escape, before the kernel: :meth:`NumbaBackend.leader_cluster_latch`)."""
        args, latch = self._advance_args(state, leader_field, follower_accel, leader_accel, obstacles_move, stall_timer,
                                         error)
        b = state.pos.shape[0]
        if args[-1] is None and b >= PARALLEL_MIN_LANES and threaded(b):  # its parallel form (no cluster argument)
            launch(advance, b, *args[:-1])
        else:
            advance(*args, (0, b))
        return _advanced(args[8], latch)

    def _fused_consts(self, move: bool, feedback: bool, trigger: bool) -> np.ndarray:
        """The ``consts`` of :func:`vapf_env._numba.fused.step_observe` (every scalar of the step, in
        its layout) where some obstacle moves, the leader law's formation feedback is on and the
        stall escape's trigger is given (each combination built once)."""
        key = (move, feedback, trigger)
        hit = self._consts.get(key)
        if hit is None:
            from . import fused

            gains = (self._gains if feedback else self._gains_off)[:7]
            fin = self._finish
            scalars = ((self._motion_move if move else self._motion_still) + gains + self._avoid + self._cluster_c
                       + (trigger,) + fin[:13] + fin[14:])
            assert len(scalars) == fused.CONSTS_T2
            hit = self._consts[key] = np.concatenate([np.array([float(x) for x in scalars]), fin[13].ravel()])
        return hit

    def _clusters_of(self, field: tuple):
        """(the clusters, the goal-free growth) of the leader's envelopes ``field`` (a plain
        ObstacleField tuple, the State's own arrays): the backend's, kept while the same arrays come
        again (static obstacles: once an episode)."""
        memo = self._cluster_memo
        if memo is not None:
            old = memo[0]
            if old is field or (old[0] is field[0] and old[1] is field[1] and old[2] is field[2] and old[3] is field[3]):
                return memo[1], memo[2]
        labels, spacing = self._backend.cluster_spacing(self._backend.kernel_field(ObstacleField(*field), field[1].shape[0]),
                                                        self._config.gains)
        self._cluster_memo = (field, labels, spacing)
        return labels, spacing

    def _outputs(self, b, n, error):
        """The new arrays :func:`finish` writes, (error ``(B,)``, flags ``(4, B)`` = hit, success,
        terminated, truncated, per_drone ``(6, B, N)`` = reward, alpha, beta, bank, lift, thrust),
        ``error`` given where the template is not planar."""
        return (np.empty(b) if error is None else error, np.empty((4, b), dtype=bool), np.empty((6, b, n)))

    def _acc(self, acc) -> tuple:
        """The plain tuple of the accumulator ``acc``'s arrays (they are updated in place: kept while
        ``acc.arrays`` is the same tuple)."""
        arrays = acc.arrays
        if arrays is not self._acc_memo[0]:
            self._acc_memo = (arrays, tuple(arrays))
        return self._acc_memo[1]

    def finish(self, prev, new, moved, acc, goal_pos, goal_time, error):
        """:meth:`vapf_env.backend.Backend.finish`; ``error``: the formation error ``(B,)`` where the
        template is not planar (computed by the caller), else None (computed here)."""
        b, n = new.pos.shape[:2]
        mu = moved.mu
        out = self._outputs(b, n, error)
        free = np.empty((b, n), dtype=bool)  # the new state's State.region_free (a new array: the state keeps it)
        # the influence test's carried margins (geometry.inside_any): for a lane's episode, while its
        # obstacles are the arrays they were taken on (a moving centre is a new array every step;
        # the episode ids tell a lane the core reset: lanes_reset)
        key = _obstacles(new)
        same = self._carry_key is not None and all(map(operator.is_, key, self._carry_key))
        carry = self._carry + (new.episode_id if same else self._moved,)
        self._carry_key = key
        args = (self._finish, bodies(new), (prev.pos, prev.leader_pos, prev.target_pos), tuple(new.obstacle_field()),
                (mu,), (goal_pos, goal_time), self._acc(acc), out, self._work[:-5] + carry + (free,))
        if b < PARALLEL_MIN_LANES:  # launch's one-thread case, without its call
            finish(*args, (0, b))
        else:
            launch(finish, b, *args)
        new.remember_region_free(self._delta0, free)
        return _result(out, mu, moved.leader_mu)

    def lanes_reset(self, before, after) -> None:
        """The core reset some lanes of ``before`` into ``after`` (a new episode id each; the other
        lanes' obstacles are ``before``'s): the margins :meth:`finish` carried for ``before``'s
        obstacles hold for ``after``'s other lanes."""
        if self._carry_key is not None and all(map(operator.is_, _obstacles(before), self._carry_key)):
            self._carry_key = _obstacles(after)

    def step_observe(self, state, leader_field, follower_accel, leader_accel, obstacles_move, escape, acc, goal_pos,
                     goal_time, error=None):
        """The fused step of :meth:`vapf_env.backend.Backend.fused_step` for this context: the escape timer of the
        accumulator ``acc``'s timers (where ``escape``, the core's arguments of
        :meth:`vapf_env.backend.Backend.escape_timer`, is not None; its output the stall timer),
        :meth:`advance`, then :meth:`finish` of the state it reaches (that State's arrays are the
        new ones and ``state``'s others, its envelopes ``state``'s with the new centres), then the
        followers' observations of that state, as one kernel call
        (:func:`vapf_env._numba.fused.step_observe`). Returns (the new State, from
        :meth:`vapf_env.state.State.stepped`, sharing ``state``'s envelope memo where no obstacle
        moves; the StepResult; the observations ``(B, N, dim)`` float32); None where it does not
        fuse them: a template that is not planar (its formation error comes between),
        :data:`PARALLEL_MIN_LANES` lanes or more, or escape arrays that are not ``acc``'s (the
        kernel reads the accumulator's own).

        A step from the State the previous call returned, with the same ``leader_field``,
        ``escape``, ``acc`` (and its blocks), ``goal_pos``, ``goal_time`` and (where the law takes
        it) the formation error that call wrote, no obstacle moving, and plain float64 accelerations
        of the same shapes, replays that call's arguments with new arrays (:meth:`_replay_step`:
        at B = 1 rebuilding them cost about a sixth of the env step). That call must have run
        through the compiled overload with its kept objects validated (:class:`DirectCall`), so
        the replay has its types. Any other step takes the full path."""
        r = self._replay
        if (r is not None and state is r[0] and leader_field is r[1] and escape is r[2] and acc is r[3]
                and acc.blocks is r[4] and goal_pos is r[5] and goal_time is r[6]
                and (error is r[7] if r[7] is not None else error is None or not self._feedback)
                and not obstacles_move and self._direct._kept is r[8] and plain_f64(follower_accel)
                and follower_accel.shape == r[10][-1]
                and (leader_accel is None if self.leader_law
                     else plain_f64(leader_accel) and leader_accel.shape == r[10][4].shape)):
            return self._replay_step(r, follower_accel, None if self.leader_law else leader_accel)
        b, n = state.pos.shape[:2]
        if not self.planar or b >= PARALLEL_MIN_LANES:
            return None
        escape_in = escape
        if escape is not None:  # converted once per tuple (the core's is kept), with its output array
            memo = self._escape_memo
            if escape is not memo[0]:
                args = self._backend._escape_args(*escape)
                a = acc.arrays
                if not (args[0] is a.stall_timer and args[1] is a.hold_time and args[2] is a.hold_escapes):
                    return None
                memo = self._escape_memo = (escape, args[3:])
            escape = memo[1]
        observe_c = self._observe_c if state.config is self._config else self._backend._observe_scalars(state.config)
        obs = np.empty((b, n, 12 + 6 * (n - 1) + 7 * observe_c[2]), dtype=np.float32)
        adv, latch = self._advance_args(state, leader_field, follower_accel, leader_accel, obstacles_move,
                                        None if escape is None else escape[1], error)
        out = self._outputs(b, n, None)
        field = state._obstacle_fields.get(0.0) or state.obstacle_field()  # (the memo's hit without a call)
        if field is not self._tail_memo[0]:  # the envelopes but the centres (static obstacles: once an episode)
            self._tail_memo = (field, tuple(field[1:]))
        tail, blocks, before, cluster = self._tail_memo[1], acc.blocks, adv[3], adv[10]
        # the call, without the dispatcher's typing where its arguments have the types of the last
        # validated call (DirectCall): the state is the one the last call made (its new arrays, and
        # the ones it carried), the per-step inputs are plain float64 arrays, the rest is new arrays
        # of fixed types, this context's own, or ``kept`` (the same objects for an episode)
        vouched = (not obstacles_move and all(map(operator.is_, before, self._expect)) and plain_f64(adv[6])
                   and plain_f64(adv[7]) and plain_f64(adv[1][7]))
        kept = (escape, adv[4], adv[5], tail, goal_pos, goal_time, blocks) + before[6:10]  # (+ the carried arrays)
        if cluster is not None:
            kept += cluster[1:4]  # the clusters, their spacing and the stall timer
        if latch is before[12]:  # a leader latch carried from step to step (a law without the vortex)
            kept += (latch,)
        # the cluster step's per-episode and per-step arrays (its scalars and work arrays are the kernel's)
        cluster_in = None if cluster is None else (cluster[1], cluster[2], cluster[3], cluster[5])
        consts = self._fused_consts(obstacles_move, adv[1] is not self._gains_off,
                                    cluster is not None and cluster[4] is self._cluster_work)
        goal = (goal_pos, goal_time)
        direct = self._direct
        direct((escape, consts, before, adv[4], adv[5], adv[6], adv[7], adv[1][7], adv[8], cluster_in,
                (latch, tail, goal, blocks, out), (observe_c, obs), (0, b)), kept, vouched)
        after = adv[8]
        new, res = self._stepped(state, before, after, latch, out, obstacles_move)
        self._replay = None
        if vouched and direct._kept is not None and observe_c is self._observe_c:
            # the next step from ``new`` with the same inputs: its arguments are this step's but
            # the new arrays (_replay_step); the kept objects stay the validated ones
            mode = 0 if self._composite else 1 if latch is not before[12] else 2
            fed = adv[1] is not self._gains_off  # the formation error given: the next step's is this one's
            self._replay = (new, leader_field, escape_in, acc, blocks, goal_pos, goal_time, out[0] if fed else None,
                            direct._kept, direct._entry,
                            (escape, consts, adv[4], adv[5], adv[7], adv[1][7], (tail, goal, blocks), mode,
                             None if cluster_in is None else cluster_in[:3], obs.shape, adv[6].shape))
        return new, res, obs

    def _stepped(self, state, before, after, latch, out, obstacles_move):
        """(the new State, the BlockStepResult) of the blocks a fused step wrote (``after``: advance's
        blocks; ``out``: finish's) from ``state`` (``before``: its Bodies), ``latch`` the new leader
        latch; remembers the new Bodies (:attr:`_expect`)."""
        kin, lead = after[0], after[1]  # (views by index: unpacking an array iterates it, 2x slower)
        pos, vel = kin[0], kin[1]
        lpos, lvel, tpos, tvel = lead[0], lead[1], lead[2], lead[3]
        self._expect = (pos, vel, lpos, lvel, tpos, tvel, after[2]) + before[7:10] + (after[3], after[4], latch)
        new = state.stepped(pos, vel, lpos, lvel, tpos, tvel, after[2], after[3], after[4], latch,
                            None if obstacles_move else state._obstacle_fields)
        return new, BlockStepResult(out[2], out[1], out[0], kin[2], lead[4])

    def _replay_step(self, r, facc, lacc):
        """The fused step from the State the last one made, with that step's inputs (the plan ``r``
        it left, :meth:`step_observe`) but the per-step ones: the follower accelerations ``facc``
        and (where no law drives the leader) ``lacc`` (plain float64 arrays of the step's shapes);
        the formation error, where the law takes it, is the one that step wrote. Its arguments are
        that step's but the new arrays, so they have the types of the validated call: the compiled
        overload runs directly."""
        escape, consts, path, field, lacc0, err, fin, mode, cluster, obs_shape, _ = r[10]
        before = self._expect
        b, n = facc.shape[0], facc.shape[1]
        kin, lead = np.empty((3, b, n, 3)), np.empty((5, b, 3))
        time, stp = np.empty(b), np.empty(b, dtype=np.int64)
        out = self._outputs(b, n, None)
        obs = np.empty(obs_shape, dtype=np.float32)
        if mode == 0:  # the composite law: its latch is its work, the new state's the cluster memory
            block = np.empty((2, b, 1, before[12].shape[1]), dtype=np.int8)
            after_latch, latch, cluster_in = self._latch_work, block[0, :, 0], cluster + (block,)
        else:
            after_latch = latch = np.empty(before[12].shape, dtype=np.int8) if mode == 1 else before[12]
            cluster_in = None
        after = (kin, lead, before[6], time, stp, after_latch)
        r[9](escape, consts, before, path, field, facc, lacc0 if lacc is None else lacc, err if r[7] is None else r[7],
             after, cluster_in, (latch,) + fin + (out,), (self._observe_c, obs), (0, b))
        new, res = self._stepped(r[0], before, after, latch, out, False)
        self.replayed += 1
        # the same plan from the new State (its output error the next step's input)
        self._replay = (new,) + r[1:7] + (out[0] if r[7] is not None else None,) + r[8:]
        return new, res, obs


def _obstacles(state) -> tuple:
    """The obstacle arrays of ``state`` that its envelopes come from (the carried margins' key)."""
    return state.obstacle_center, state.obstacle_radius, state.obstacle_height, state.obstacle_active


def _advanced(after: tuple, latch) -> Advanced:
    """The Advanced of the blocks :func:`advance` wrote (``after``) and the new leader latch ``latch``."""
    kin, lead, center, time, stp, _ = after  # (views by index: unpacking an array iterates it, 2x slower)
    return Advanced(kin[0], kin[1], lead[0], lead[1], lead[2], lead[3], center, time, stp, latch, kin[2], lead[4])


def _result(out: tuple, mu, leader_mu) -> StepResult:
    """The StepResult of the arrays :func:`finish` wrote (``out``) and the applied μ."""
    error, flags, d = out  # flags: hit, success, terminated, truncated; d: reward, alpha, beta, bank, lift, thrust
    air = {"alpha": d[1], "beta": d[2], "bank": d[3], "lift": d[4], "thrust": d[5]}
    return StepResult(d[0], flags[2], flags[3], flags[0], flags[1], error, air, mu, leader_mu, d, flags)
