"""vapf-env: batched 3-D drone-formation obstacle avoidance with the composite vector APF.

Public entry points (docs/design.md): :func:`parallel_env` (PettingZoo), the Gymnasium id
``vapf_env/Formation-v0`` (``gymnasium.make``; ``gymnasium.make_vec`` gives the batched
:class:`FormationVectorEnv`), :class:`VecFormationEnv` (SB3, needs the ``train`` extra), the residual
wrappers of :mod:`vapf_env.wrappers` and their :class:`ResidualConfig`, and the opt-in safety
filter (:mod:`vapf_env.safety`, :class:`SafetyConfig`).
"""

from __future__ import annotations

import gymnasium

from . import _layout

_layout.install()  # a checkout: vapf_env.agents / vapf_env.train from the folders beside this one

from . import laws, metrics, scenarios  # noqa: E402
from .config import EnvConfig, Gains, ResidualConfig, RewardWeights, SafetyConfig
from .core import FormationCore, State
from .parallel import FormationParallelEnv, parallel_env
from .scenarios import REGISTRY, Scenario, get_scenario

__version__ = "0.6.14"
__all__ = ["EnvConfig", "Gains", "RewardWeights", "ResidualConfig", "SafetyConfig", "FormationCore", "State",
           "FormationParallelEnv", "parallel_env", "Scenario", "REGISTRY", "get_scenario", "VecFormationEnv",
           "FormationVectorEnv", "laws", "metrics", "scenarios", "wrappers"]

if "vapf_env/Formation-v0" not in gymnasium.registry:
    gymnasium.register(id="vapf_env/Formation-v0", entry_point="vapf_env.gym_env:FormationEnv",
                       vector_entry_point="vapf_env.vector_env:FormationVectorEnv")


def __getattr__(name: str):
    # lazy: the SB3 VecEnv imports stable-baselines3 only when it is used
    if name == "VecFormationEnv":
        from .vec_env import VecFormationEnv

        return VecFormationEnv
    if name == "FormationVectorEnv":
        from .vector_env import FormationVectorEnv

        return FormationVectorEnv
    if name == "wrappers":
        import importlib

        return importlib.import_module(".wrappers", __name__)
    raise AttributeError(f"module 'vapf_env' has no attribute {name!r}")
