"""vapf-env: batched 3-D drone-formation obstacle avoidance with the composite vector APF.

Public entry points (SPEC.md §7): :func:`parallel_env` (PettingZoo), the Gymnasium id
``vapf_env/Formation-v0``, :class:`VecFormationEnv` (SB3, needs the ``train`` extra) and
:mod:`vapf_env.wrappers`.
"""

from __future__ import annotations

import gymnasium

from . import laws, metrics, scenarios
from .config import EnvConfig, Gains, RewardWeights
from .core import FormationCore, State
from .parallel import FormationParallelEnv, parallel_env
from .scenarios import REGISTRY, Scenario, get_scenario

__version__ = "0.1.0"
__all__ = ["EnvConfig", "Gains", "RewardWeights", "FormationCore", "State", "FormationParallelEnv",
           "parallel_env", "Scenario", "REGISTRY", "get_scenario", "VecFormationEnv", "laws", "metrics",
           "scenarios", "wrappers"]

if "vapf_env/Formation-v0" not in gymnasium.registry:
    gymnasium.register(id="vapf_env/Formation-v0", entry_point="vapf_env.gym_env:FormationEnv")


def __getattr__(name: str):
    # lazy: the SB3 VecEnv and the wrappers import stable-baselines3 only when used
    if name == "VecFormationEnv":
        from .vec_env import VecFormationEnv

        return VecFormationEnv
    if name == "wrappers":
        import importlib

        return importlib.import_module(".wrappers", __name__)
    raise AttributeError(f"module 'vapf_env' has no attribute {name!r}")
