"""``vapf-bench --soak``: random actions over ``random`` scenarios, counting every fault (non-finite
state, reward, error, aircraft quantities or observations; speed over v_max or |μ| over a_max;
exceptions). The expected count is zero."""

from __future__ import annotations

import time

import numpy as np

__all__ = ["run_soak"]

def run_soak(agent_steps: float = 1e7, num_envs: int = 4096, seed: int = 0, action_scale: float = 1.5,
             log=print) -> dict:
    """Random actions (uniform in ±``action_scale`` per component, in units of a_max, so the
    a_max clip is exercised) over ``random`` scenarios for at least ``agent_steps`` agent-steps,
    resetting lanes whose episode ended. Counts faults: non-finite state, reward, formation error,
    aircraft quantities or observations; speed above v_max or applied |μ| above a_max (followers
    and leader); exceptions. Returns a JSON-ready dict; ``faults`` is the total (expected 0)."""
    from vapf_env import laws
    from vapf_env.core import FormationCore
    from vapf_env.observation import observe_followers

    core = FormationCore("random", num_envs=num_envs)
    core.reset(seed=seed)
    c = core.config
    n = core.num_followers
    rng = np.random.default_rng(seed + 1)
    counts = {"nonfinite_state": 0, "nonfinite_reward": 0, "nonfinite_error": 0, "nonfinite_aircraft": 0,
              "nonfinite_obs": 0, "speed_over_vmax": 0, "accel_over_amax": 0, "leader_speed_over_vmax": 0,
              "leader_accel_over_amax": 0, "exceptions": 0}
    examples: list[str] = []
    tol = 1e-9
    steps = 0
    episodes = 0
    done_agent_steps = 0
    t0 = time.perf_counter()
    last_log = t0
    while done_agent_steps < agent_steps:
        a = rng.uniform(-action_scale, action_scale, (num_envs, n, 3)) * c.a_max
        try:
            res = core.step(a)
            s = core.state
            state_ok = np.ones(num_envs, dtype=bool)
            for name in ("pos", "vel", "leader_pos", "leader_vel", "target_pos", "target_vel", "obstacle_center"):
                arr = getattr(s, name)
                state_ok &= np.isfinite(arr.reshape(num_envs, -1)).all(axis=1)
            bad = {
                "nonfinite_state": ~state_ok,
                "nonfinite_reward": ~np.isfinite(res.reward).all(axis=1),
                "nonfinite_error": ~np.isfinite(res.formation_error),
                "nonfinite_aircraft": ~np.all([np.isfinite(v).all(axis=1) for v in res.aircraft.values()], axis=0),
                "nonfinite_obs": ~np.isfinite(observe_followers(s).reshape(num_envs, -1)).all(axis=1),
                "speed_over_vmax": (laws.norm(s.vel) > c.v_max * (1 + tol)).any(axis=1),
                "accel_over_amax": (laws.norm(res.mu) > c.a_max * (1 + tol)).any(axis=1),
                "leader_speed_over_vmax": laws.norm(s.leader_vel) > c.v_max * (1 + tol),
                "leader_accel_over_amax": laws.norm(res.leader_mu) > c.a_max * (1 + tol),
            }
            for k, m in bad.items():
                cnt = int(np.count_nonzero(m))
                counts[k] += cnt
                if cnt and len(examples) < 10:
                    examples.append(f"step {steps}: {k} in lanes {np.nonzero(m)[0][:5].tolist()}")
            done = res.terminated | res.truncated
            if done.any():
                episodes += int(done.sum())
                core.reset(mask=done)
        except Exception as exc:  # noqa: BLE001 - counted, then the batch restarts
            counts["exceptions"] += 1
            if len(examples) < 10:
                examples.append(f"step {steps}: {type(exc).__name__}: {exc}")
            core.reset(seed=seed + 1000 + steps)
        steps += 1
        done_agent_steps += num_envs * n
        now = time.perf_counter()
        if now - last_log > 10:
            log(f"  soak: {done_agent_steps:,} / {int(agent_steps):,} agent-steps, {sum(counts.values())} faults")
            last_log = now
    wall = time.perf_counter() - t0
    return {"agent_steps": done_agent_steps, "env_steps": steps * num_envs, "batch_steps": steps,
            "num_envs": num_envs, "num_followers": n, "episodes_ended": episodes, "action_scale": action_scale,
            "wall_s": wall, "counts": counts, "faults": int(sum(counts.values())), "examples": examples}
