"""The training paths RL users already run, end to end with short runs: SB3 PPO on
``make_vec_env("vapf_env/Formation-v0")`` (SB3's ``Monitor``), PettingZoo → SuperSuit → SB3 PPO
(with and without ``VecMonitor``, seeded with ``set_random_seed``), Gymnasium's
``RecordEpisodeStatistics`` and the native ``VecFormationEnv``.

``info["episode"]`` belongs to the recorders (``{r, l, t}``); the episode metrics of
docs/metrics.md are under ``info["metrics"]`` in every adapter, so neither overwrites the other.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import vapf_env
from vapf_env.metrics import METRIC_NAMES

sb3 = pytest.importorskip("stable_baselines3")
th = pytest.importorskip("torch")

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.utils import set_random_seed  # noqa: E402

PPO_KW = dict(n_steps=16, batch_size=48, n_epochs=1, device="cpu")


class InfoRecorder(BaseCallback):
    """Keeps every info dict of an episode's last step that SB3 saw during ``learn``."""

    def __init__(self):
        super().__init__()
        self.ended: list[dict] = []

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done:
                self.ended.append(info)
        return True


@pytest.fixture(autouse=True)
def _one_torch_thread():
    old = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(old)


def _check_ended(ended: list[dict], *, monitored: bool) -> None:
    assert ended, "no episode ended during the run"
    for info in ended:
        assert set(METRIC_NAMES) <= set(info["metrics"])
        if monitored:
            assert set(info["episode"]) == {"r", "l", "t"}
        else:
            assert "episode" not in info


def _params(model) -> np.ndarray:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()]).numpy()


def test_sb3_ppo_on_make_vec_env_keeps_monitor_stats_and_metrics():
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env("vapf_env:vapf_env/Formation-v0", n_envs=2, seed=0, env_kwargs=dict(scenario="paper", horizon=0.3))
    rec = InfoRecorder()
    model = PPO("MlpPolicy", venv, seed=0, **dict(PPO_KW, batch_size=32))
    model.learn(96, callback=rec)
    _check_ended(rec.ended, monitored=True)
    assert model.ep_info_buffer and {"r", "l", "t"} <= set(model.ep_info_buffer[0])
    assert model.ep_info_buffer[0]["l"] == 15


def _supersuit_venv(seed: int, num_copies: int = 2):
    ss = pytest.importorskip("supersuit")
    venv = ss.pettingzoo_env_to_vec_env_v1(vapf_env.parallel_env("random", horizon=0.3))
    venv = ss.concat_vec_envs_v1(venv, num_copies, num_cpus=0, base_class="stable_baselines3")
    venv.venv.reset(seed=seed)  # the ConcatVecEnv: copy i gets seed + i (it has no seed(), see the README)
    return venv


@pytest.mark.parametrize("monitor", [False, True], ids=["plain", "VecMonitor"])
def test_supersuit_to_sb3_ppo_runs_and_logs(monitor):
    from stable_baselines3.common.vec_env import VecMonitor

    set_random_seed(0)
    venv = _supersuit_venv(0)
    if monitor:
        venv = VecMonitor(venv)
    rec = InfoRecorder()
    model = PPO("MlpPolicy", venv, **PPO_KW)
    model.learn(192, callback=rec)  # the first log dump reads info["episode"] (KeyError 'r' before)
    _check_ended(rec.ended, monitored=monitor)
    if monitor:
        assert model.ep_info_buffer and model.ep_info_buffer[0]["l"] == 15
    else:
        assert not model.ep_info_buffer


def test_supersuit_to_sb3_ppo_is_reproducible_with_set_random_seed():
    def run(seed):
        set_random_seed(seed)
        model = PPO("MlpPolicy", _supersuit_venv(seed), **PPO_KW)
        model.learn(96)
        return _params(model)

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def _vector_rollout(step, reset, shape, steps=60):
    rng = np.random.default_rng(0)
    obs = [np.array(reset(), copy=True)]
    for _ in range(steps):
        obs.append(np.array(step(rng.uniform(-1, 1, shape).astype(np.float32)), copy=True))
    return np.array(obs)


@pytest.mark.slow
def test_subprocess_vector_envs_equal_their_in_process_twins():
    """SB3's SubprocVecEnv and Gymnasium's async vector env (each env built and stepped in its own
    process) give the trajectories of DummyVecEnv and the sync vector env, which agree. The id is
    ``"vapf_env:vapf_env/Formation-v0"``: Gymnasium imports the module (which registers the env) in
    a child that has not imported it (here pytest's ``__main__`` does not)."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    runs = []
    for cls in (DummyVecEnv, SubprocVecEnv):
        v = make_vec_env("vapf_env:vapf_env/Formation-v0", n_envs=2, seed=3, vec_env_cls=cls, env_kwargs={"scenario": "random"})
        try:
            runs.append(_vector_rollout(lambda a: v.step(a)[0], v.reset, (2,) + v.action_space.shape))
        finally:
            v.close()
    for mode in ("sync", "async"):
        e = gym.make_vec("vapf_env:vapf_env/Formation-v0", num_envs=2, vectorization_mode=mode, scenario="random")
        try:
            runs.append(_vector_rollout(lambda a: e.step(a)[0], lambda: e.reset(seed=3)[0],
                                        (2,) + e.single_action_space.shape))
        finally:
            e.close()
    for other in runs[1:]:
        np.testing.assert_array_equal(other, runs[0])


def test_record_episode_statistics_on_the_gymnasium_env():
    env = gym.wrappers.RecordEpisodeStatistics(gym.make("vapf_env/Formation-v0", scenario="paper", horizon=0.2))
    env.reset(seed=0)
    total, done = 0.0, False
    while not done:
        _, r, term, trunc, info = env.step(np.zeros(9, np.float32))
        total += r
        done = term or trunc
    assert info["episode"]["l"] == 10 and info["episode"]["r"] == pytest.approx(total)
    assert set(METRIC_NAMES) <= set(info["metrics"])
    assert set(METRIC_NAMES) <= set(info["followers"]["follower_0"]["metrics"])


def test_sb3_ppo_on_the_native_vec_env_logs_episodes_and_metrics():
    venv = vapf_env.VecFormationEnv(num_envs=2, scenario="paper", seed=0, horizon=0.3)
    rec = InfoRecorder()
    model = PPO("MlpPolicy", venv, seed=0, **PPO_KW)
    model.learn(96, callback=rec)
    _check_ended(rec.ended, monitored=True)
    assert model.ep_info_buffer and model.ep_info_buffer[0]["l"] == 15


def test_torchrl_pettingzoo_wrapper_checks_and_rolls_out():
    pytest.importorskip("torchrl")
    from torchrl.envs import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = PettingZooWrapper(vapf_env.parallel_env("paper", horizon=0.2), use_mask=False)
    assert env.group_map == {"follower": ["follower_0", "follower_1", "follower_2"]}
    check_env_specs(env)
    td = env.rollout(50, break_when_any_done=True)
    assert td.batch_size[0] == 10 and bool(td["next", "truncated"][-1])
    assert td["next", "follower", "observation"].shape == (10, 3, 52)


@pytest.mark.parametrize("threads, env, warned", [(2, {}, 1), (1, {}, 0), (2, {"OMP_NUM_THREADS": "2"}, 0)])
def test_torch_threads_warn_once_where_they_hurt(threads, env, warned):
    """Several torch threads made SB3 PPO 9-18x slower on a busy 2-core machine
    (docs/performance.md#torch-threads): warned once per process, unless the user chose a count."""
    import os
    import subprocess
    import sys

    code = (f"import warnings, torch, vapf_env\ntorch.set_num_threads({threads})\n"
            "from vapf_env.extras import PerformanceWarning\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    vapf_env.parallel_env('paper'); vapf_env.VecFormationEnv(num_envs=1)\n"
            "    vapf_env.parallel_env('paper')\n"
            "hits = [x for x in w if issubclass(x.category, PerformanceWarning)]\n"
            "print(len(hits), hits[0].message if hits else '')\n")
    clean = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                                              "TORCH_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**clean, **env}).stdout
    assert out.split()[0] == str(warned), out
    if warned:
        assert "torch.set_num_threads(1)" in out and "FormationParallelEnv" in out
