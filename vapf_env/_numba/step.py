"""The core step of :mod:`vapf_env.step` fused into two numba kernels: ``advance`` (integration,
clock, obstacles, target) and ``step_finish`` (measurements, metric update, outcome, reward)."""

from __future__ import annotations

import math

import numpy as np

from ..metrics import planar_basis
from ..step import Advanced, StepResult, leader_law
from . import PARALLEL, batched, exact, jit, nmax, pjit, prange
from .flight import flight3
from .formation_fit import planar_error
from .geometry import collisions_min, inside_any
from .integration import _integrate_rows, integrate
from .laws import leader_control
from .metrics import metrics_update
from .targets import target_state


@jit
def step_measure(pos, vel, mu, lpos, lvel, tpos, center, radius, height, ax, bx, active, r_drone, floor, delta0,
                 mass, gravity, drag_coeff, goal_radius, stall_speed, planar, t2, ss, error, dmin, pairs, hit, inside,
                 alpha, beta, speed, bank, lift, thrust, speed_all, leader_far, moving, d_goal):
    """FormationCore.step's measurements after the transition, in one call: collisions (the
    clearance as its lane minimum ``dmin`` ``(B,)``, collisions_min), the influence-region test,
    flight angles and aircraft mapping of the followers, the speeds of all agents, the leader's
    distance to the target, leader_far and moving; with ``planar`` also the formation error
    (planar_error)."""
    if planar:
        planar_error(pos, lpos, t2, ss, error)
    collisions_min(pos, center, radius, height, active, r_drone, floor, dmin, pairs, hit)
    inside_any(pos, lpos, center, ax, bx, active, delta0, inside)
    nb = pos.shape[0]
    nn = pos.shape[1]
    flight3(vel, mu, mass, gravity, drag_coeff, alpha, beta, speed, bank, lift, thrust)
    for bi in range(nb):
        for n in range(nn):
            s = speed[bi, n]
            speed_all[bi, n] = s
            moving[bi, n] = s >= stall_speed
        vx = lvel[bi, 0]
        vy = lvel[bi, 1]
        vz = lvel[bi, 2]
        speed_all[bi, nn] = math.sqrt(vx * vx + vy * vy + vz * vz)
        ex = lpos[bi, 0] - tpos[bi, 0]
        ey = lpos[bi, 1] - tpos[bi, 1]
        ez = lpos[bi, 2] - tpos[bi, 2]
        dg = math.sqrt(ex * ex + ey * ey + ez * ez)
        d_goal[bi] = dg
        leader_far[bi] = dg > goal_radius


@jit
def step_tail(lpos, goal_pos, prev_lpos, prev_tpos, d_goal, time, goal_time, step, horizon_steps, hit, n_collisions,
              formed_start, hold_time, tol, error, goal_radius, v_dt, w_formation, w_collision, w_progress, w_effort,
              w_residual, mu, a_max, residual, has_residual, acc_success, time_to_goal, success, terminated,
              truncated, reward):
    """FormationCore.step's success / termination logic, MetricsAccumulator.mark_success and
    core.shaped_reward, in one call."""
    nb = mu.shape[0]
    nn = mu.shape[1]
    mwf = -w_formation
    mwe = -w_effort
    for bi in range(nb):
        gx = lpos[bi, 0] - goal_pos[bi, 0]
        gy = lpos[bi, 1] - goal_pos[bi, 1]
        gz = lpos[bi, 2] - goal_pos[bi, 2]
        near_goal = math.sqrt(gx * gx + gy * gy + gz * gz) < goal_radius
        t = time[bi]
        h = hit[bi]
        clean = (not h) and n_collisions[bi] == 0 and near_goal and (t >= goal_time[bi] - 1e-9)
        at_horizon = step[bi] >= horizon_steps
        fs = formed_start[bi]
        formed_for = 0.0 if fs != fs else t - fs
        held = formed_for >= hold_time - 1e-9
        e = error[bi]
        ok = clean and (held or (at_horizon and (e <= tol)))
        success[bi] = ok
        if ok and not acc_success[bi]:
            time_to_goal[bi] = t
        acc_success[bi] = acc_success[bi] or ok
        term = h or ok
        terminated[bi] = term
        truncated[bi] = at_horizon and not term
        px = prev_lpos[bi, 0] - prev_tpos[bi, 0]
        py = prev_lpos[bi, 1] - prev_tpos[bi, 1]
        pz = prev_lpos[bi, 2] - prev_tpos[bi, 2]
        progress = (math.sqrt(px * px + py * py + pz * pz) - d_goal[bi]) / v_dt
        coll = 1.0 if h else 0.0
        shared = mwf * e - w_collision * coll + w_progress * progress
        for n in range(nn):
            a0 = mu[bi, n, 0] / a_max
            a1 = mu[bi, n, 1] / a_max
            a2 = mu[bi, n, 2] / a_max
            own = mwe * (a0 * a0 + a1 * a1 + a2 * a2)
            if has_residual:
                r0 = residual[bi, n, 0]
                r1 = residual[bi, n, 1]
                r2 = residual[bi, n, 2]
                own = own - w_residual * (r0 * r0 + r1 * r1 + r2 * r2)
            reward[bi, n] = shared + own


@jit
def step_finish(pos, vel, mu, lpos, lvel, tpos, center, radius, height, ax, bx, active, r_drone, floor, delta0,
                mass, gravity, drag_coeff, goal_radius, stall_speed, planar, t2, ss, error, dmin, pairs, hit, inside,
                alpha, beta, speed, bank, lift, thrust, speed_all, leader_far, moving, d_goal,
                dt, time, pos_prev, lpos_prev, clearance, m_tol, m_hold, m_stall_speed, stall_time, path, leader_path, err_sum,
                err_max, err_last, steps, time_acc, t_exit, run_start, formed_start, reconf, stall_timer,
                stall_counted, stalls, collisions, min_clear, min_sep, pair_sum, pair_min, pair_max, heading_sq,
                pitch_sq, rate_count, prev_alpha, prev_beta, prev_moving, effort, max_bank,
                goal_pos, tpos_prev, goal_time, step, horizon_steps, hold_time, tol, t_goal_radius, v_dt,
                w_formation,
                w_collision, w_progress, w_effort, w_residual, a_max, residual, has_residual, acc_success,
                time_to_goal, success, terminated, truncated, reward):
    """FormationCore.step after the transition in one call: :func:`step_measure`, then
    :func:`metrics_update` (the accumulator's arrays; ``clearance`` is the view of ``dmin`` that
    step_measure's caller gives it), then :func:`step_tail`, on the same arrays in the same order
    as the three separate calls (which cost more to enter at small B than they compute)."""
    step_measure(pos, vel, mu, lpos, lvel, tpos, center, radius, height, ax, bx, active, r_drone, floor, delta0,
                 mass, gravity, drag_coeff, goal_radius, stall_speed, planar, t2, ss, error, dmin, pairs, hit,
                 inside, alpha, beta, speed, bank, lift, thrust, speed_all, leader_far, moving, d_goal)
    metrics_update(dt, time, pos_prev, pos, lpos_prev, lpos, speed_all, leader_far, error, inside, hit, clearance,
                   pairs, alpha, beta, moving, mu, bank, m_tol, m_hold, m_stall_speed, stall_time, path, leader_path,
                   err_sum, err_max, err_last, steps, time_acc, t_exit, run_start, formed_start, reconf,
                   stall_timer, stall_counted, stalls, collisions, min_clear, min_sep, pair_sum, pair_min, pair_max,
                   heading_sq, pitch_sq, rate_count, prev_alpha, prev_beta, prev_moving, effort, max_bank)
    step_tail(lpos, goal_pos, lpos_prev, tpos_prev, d_goal, time, goal_time, step, horizon_steps, hit, collisions,
              formed_start, hold_time, tol, error, t_goal_radius, v_dt, w_formation, w_collision, w_progress,
              w_effort, w_residual, mu, a_max, residual, has_residual, acc_success, time_to_goal, success,
              terminated, truncated, reward)


@jit
def advance(pos, vel, facc, lpos, lvel, lacc, dt, a_max, v_max, substeps, time, step, center, ovel, kind, start,
            velocity, amplitude, omega, radius, phase, motion_time, points, arclen, speed, pos_o, vel_o, mu_o,
            lpos_o, lvel_o, lmu_o, time_o, step_o, center_o, tpos, tvel, move):
    """core.transition after the leader's controller, in one call: integrate followers and leader,
    advance time, step and obstacles, and evaluate the target at the new time. With ``move``
    False ``center_o`` is not written (the caller knows center + ovel·dt == center bit for bit:
    every ovel is ±0, dt finite, no centre is −0.0 or NaN)."""
    _integrate_rows(pos, vel, facc, dt, a_max, v_max, substeps, pos_o, vel_o, mu_o)
    integrate(lpos, lvel, lacc, dt, a_max, v_max, substeps, lpos_o, lvel_o, lmu_o)
    for bi in range(time.shape[0]):
        time_o[bi] = time[bi] + dt
        step_o[bi] = step[bi] + 1
        if move:
            for j in range(center.shape[1]):
                for c in range(3):
                    center_o[bi, j, c] = center[bi, j, c] + ovel[bi, j, c] * dt
    target_state(kind, start, velocity, amplitude, omega, radius, phase, motion_time, points, arclen, speed, time_o,
                 tpos, tvel)


# ----------------------------------------------------------------------------- parallel forms
@pjit
def advance_par(pos, vel, facc, lpos, lvel, lacc, dt, a_max, v_max, substeps, time, step, center, ovel, kind,
                start, velocity, amplitude, omega, radius, phase, motion_time, points, arclen, speed, pos_o, vel_o,
                mu_o, lpos_o, lvel_o, lmu_o, time_o, step_o, center_o, tpos, tvel, move, nt):
    """:func:`advance` on ``nt`` chunks of lanes at once (the same call on each chunk's views)."""
    nb = pos.shape[0]
    for c in prange(nt):
        lo = c * nb // nt
        hi = (c + 1) * nb // nt
        advance(pos[lo:hi], vel[lo:hi], facc[lo:hi], lpos[lo:hi], lvel[lo:hi], lacc[lo:hi], dt, a_max, v_max,
                substeps, time[lo:hi], step[lo:hi], center[lo:hi], ovel[lo:hi], kind[lo:hi], start[lo:hi],
                velocity[lo:hi], amplitude[lo:hi], omega[lo:hi], radius[lo:hi], phase[lo:hi], motion_time[lo:hi],
                points[lo:hi], arclen[lo:hi], speed[lo:hi], pos_o[lo:hi], vel_o[lo:hi], mu_o[lo:hi], lpos_o[lo:hi],
                lvel_o[lo:hi], lmu_o[lo:hi], time_o[lo:hi], step_o[lo:hi], center_o[lo:hi], tpos[lo:hi],
                tvel[lo:hi], move)


PARALLEL[advance] = advance_par


@pjit
def step_finish_par(pos, vel, mu, lpos, lvel, tpos, center, radius, height, ax, bx, active, r_drone, floor, delta0,
                    mass, gravity, drag_coeff, goal_radius, stall_speed, planar, t2, ss, error, dmin, pairs, hit,
                    inside, alpha, beta, speed, bank, lift, thrust, speed_all, leader_far, moving, d_goal, dt,
                    time, pos_prev, lpos_prev, clearance, m_tol, m_hold, m_stall_speed, stall_time, path,
                    leader_path, err_sum, err_max, err_last, steps, time_acc, t_exit, run_start, formed_start,
                    reconf, stall_timer, stall_counted, stalls, collisions, min_clear, min_sep, pair_sum, pair_min,
                    pair_max, heading_sq, pitch_sq, rate_count, prev_alpha, prev_beta, prev_moving, effort,
                    max_bank, goal_pos, tpos_prev, goal_time, step, horizon_steps, hold_time, tol, t_goal_radius,
                    v_dt, w_formation, w_collision, w_progress, w_effort, w_residual, a_max, residual,
                    has_residual, acc_success, time_to_goal, success, terminated, truncated, reward, nt):
    """:func:`step_finish` on ``nt`` chunks of lanes at once (the same call on each chunk's views)."""
    nb = pos.shape[0]
    for c in prange(nt):
        lo = c * nb // nt
        hi = (c + 1) * nb // nt
        step_finish(pos[lo:hi], vel[lo:hi], mu[lo:hi], lpos[lo:hi], lvel[lo:hi], tpos[lo:hi], center[lo:hi],
                    radius[lo:hi], height[lo:hi], ax[lo:hi], bx[lo:hi], active[lo:hi], r_drone, floor, delta0,
                    mass, gravity, drag_coeff, goal_radius, stall_speed, planar, t2, ss, error[lo:hi], dmin[lo:hi],
                    pairs[lo:hi], hit[lo:hi], inside[lo:hi], alpha[lo:hi], beta[lo:hi], speed[lo:hi], bank[lo:hi],
                    lift[lo:hi], thrust[lo:hi], speed_all[lo:hi], leader_far[lo:hi], moving[lo:hi], d_goal[lo:hi],
                    dt, time[lo:hi], pos_prev[lo:hi], lpos_prev[lo:hi], clearance[lo:hi], m_tol, m_hold,
                    m_stall_speed, stall_time, path[lo:hi], leader_path[lo:hi], err_sum[lo:hi], err_max[lo:hi],
                    err_last[lo:hi], steps[lo:hi], time_acc[lo:hi], t_exit[lo:hi], run_start[lo:hi],
                    formed_start[lo:hi], reconf[lo:hi], stall_timer[lo:hi], stall_counted[lo:hi], stalls[lo:hi],
                    collisions[lo:hi], min_clear[lo:hi], min_sep[lo:hi], pair_sum[lo:hi], pair_min[lo:hi],
                    pair_max[lo:hi], heading_sq[lo:hi], pitch_sq[lo:hi], rate_count[lo:hi], prev_alpha[lo:hi],
                    prev_beta[lo:hi], prev_moving[lo:hi], effort[lo:hi], max_bank[lo:hi], goal_pos[lo:hi],
                    tpos_prev[lo:hi], goal_time[lo:hi], step[lo:hi], horizon_steps, hold_time, tol, t_goal_radius,
                    v_dt, w_formation, w_collision, w_progress, w_effort, w_residual, a_max, residual[lo:hi],
                    has_residual, acc_success[lo:hi], time_to_goal[lo:hi],
                    success[lo:hi], terminated[lo:hi], truncated[lo:hi], reward[lo:hi])


PARALLEL[step_finish] = step_finish_par


# ----------------------------------------------------------------------------- the caller
class StepContext:
    """The numba backend's step context of one core: the config's scalars as the kernels take them
    (converted once) and the work arrays the kernels overwrite at every step."""

    def __init__(self, c, template, horizon_steps, b, n, m):
        g, w = c.gains, c.reward
        self.template = template
        t2, planar = planar_basis(template)
        self.planar = bool(planar)
        self.t2 = np.zeros((n, 2)) if t2 is None else np.ascontiguousarray(t2)
        self.ss = float((template * template).sum())
        self.horizon_steps = int(horizon_steps)
        self.motion = (float(c.dt), float(c.a_max), float(c.v_max), int(c.substeps))
        self.leader_law = leader_law(c)
        self.vortex = c.leader != "conventional"
        self.leader_gains = (float(g.k_t), float(g.k_m), float(g.d))
        self.leader_tail = (float(g.delta0), float(g.k_o), float(g.k_n), self.vortex, bool(c.floor), float(c.r_drone),
                            float(c.floor_length), float(c.stall_speed), float(g.delta0**2), bool(g.undamped_sense))
        self.measure = (float(c.r_drone), bool(c.floor), float(g.delta0), float(c.mass), float(c.gravity),
                        float(c.drag_coeff), float(c.goal_radius), float(c.stall_speed))
        self.accumulate = (float(c.formation_tol), float(c.hold_time), float(c.stall_speed), float(c.stall_time))
        self.tail = (float(c.hold_time), float(c.formation_tol), float(c.goal_radius), float(c.v_max * c.dt),
                     float(w.formation), float(w.collision), float(w.progress), float(w.effort), float(w.residual))
        self.dt, self.a_max = float(c.dt), float(c.a_max)
        # work arrays: every element is written by the kernels before it is read
        self.leader_work = (np.empty((b, 1, 3)), np.empty((b, 1, 3)), np.empty((b, 1, 3)),
                            np.empty((b, 1, m), dtype=bool))
        dmin = np.empty(b)
        # the clearance reduced to its lane minimum (all the accumulator reads of it), as (B, 1, 1)
        self.measure_work = (dmin, dmin.reshape(b, 1, 1) if m else np.empty((b, n, 0)),
                             np.empty((b, n * (n - 1) // 2)), np.empty(b, dtype=bool), np.empty((b, n)),
                             np.empty((b, n + 1)), np.empty(b, dtype=bool), np.empty((b, n), dtype=bool), np.empty(b))

    def advance(self, state, leader_field, follower_accel, leader_accel, obstacles_move):
        b, n = state.pos.shape[:2]
        m = state.obstacle_center.shape[1]
        facc = exact(follower_accel, (b, n, 3))
        if self.leader_law:
            w1, w2, lmu_cmd, inside = self.leader_work
            latch = state.leader_latch
            new_latch = np.empty((b, 1, m), dtype=np.int8) if self.vortex else latch[:, None]
            f = leader_field
            batched(leader_control, b)(
                state.leader_pos[:, None], state.leader_vel[:, None], state.target_pos, state.target_vel,
                *self.leader_gains, f.center, f.a, f.b, f.active, f.under_allowed, latch[:, None], *self.leader_tail,
                w1, w2, lmu_cmd, new_latch if self.vortex else inside.view(np.int8), inside)
            lacc = lmu_cmd[:, 0]
            latch = new_latch[:, 0] if self.vortex else latch
        else:
            lacc = exact(leader_accel, (b, 3))
            latch = state.leader_latch
        pos, vel, mu = np.empty((b, n, 3)), np.empty((b, n, 3)), np.empty((b, n, 3))
        lpos, lvel, lmu = np.empty((b, 3)), np.empty((b, 3)), np.empty((b, 3))
        time, stp = np.empty(b), np.empty(b, dtype=np.int64)
        center = np.empty((b, m, 3)) if obstacles_move else state.obstacle_center
        tpos, tvel = np.empty((b, 3)), np.empty((b, 3))
        batched(advance, b)(
            state.pos, state.vel, facc, state.leader_pos, state.leader_vel, lacc, *self.motion, state.time,
            state.step, state.obstacle_center, state.obstacle_vel, *state.target, pos, vel, mu, lpos, lvel, lmu, time,
            stp, center, tpos, tvel, bool(obstacles_move))
        return Advanced(pos, vel, lpos, lvel, tpos, tvel, center, time, stp, latch, mu, lmu)

    def finish(self, prev, new, moved, acc, goal_pos, goal_time, residual, error):
        b, n = new.pos.shape[:2]
        mu = moved.mu
        if error is None:
            error = np.empty(b)
        field = new.obstacle_field()
        dmin, dist, pairs, inside_any, speed, speed_all, leader_far, moving, d_goal = self.measure_work
        hit, success, terminated, truncated = (np.empty(b, dtype=bool) for _ in range(4))
        alpha, beta, bank, lift, thrust = (np.empty((b, n)) for _ in range(5))
        reward = np.empty((b, n))
        has_residual = residual is not None
        residual = exact(residual, (b, n, 3)) if has_residual else mu
        a = acc.arrays
        batched(step_finish, b)(
            new.pos, new.vel, mu, new.leader_pos, new.leader_vel, new.target_pos, field.center, new.obstacle_radius,
            new.obstacle_height, field.a, field.b, field.active, *self.measure, self.planar, self.t2, self.ss, error,
            dmin, pairs, hit, inside_any, alpha, beta, speed, bank, lift, thrust, speed_all, leader_far, moving, d_goal,
            self.dt, new.time, prev.pos, prev.leader_pos, dist, *self.accumulate, a.path, a.leader_path, a.err_sum,
            a.err_max, a.err_last, a.steps, a.time, a.t_exit, a.run_start, a.formed_start, a.reconf, a.stall_timer,
            a.stall_counted, a.stalls, a.collisions, a.min_clear, a.min_sep, a.pair_sum, a.pair_min, a.pair_max,
            a.heading_sq, a.pitch_sq, a.rate_count, a.prev_alpha, a.prev_beta, a.prev_moving, a.effort, a.max_bank,
            goal_pos, prev.target_pos, goal_time, new.step, self.horizon_steps, *self.tail, self.a_max, residual,
            has_residual, a.success, a.time_to_goal, success, terminated, truncated, reward)
        air = {"alpha": alpha, "beta": beta, "bank": bank, "lift": lift, "thrust": thrust}
        return StepResult(reward, terminated, truncated, hit, success, error, air, mu, moved.leader_mu)
