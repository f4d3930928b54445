"""Policies for vapf-env, imported as ``vapf_env.agents``: the APF family of scripted experts
(:mod:`vapf_env.agents.apf`), the hand-written residual teacher (:mod:`vapf_env.agents.teacher`)
and, in :mod:`vapf_env.agents.residual`, the helpers for SB3 residual policies on top of them
(needs the ``train`` extra). In a checkout the old name ``agents`` is the same package
(:mod:`vapf_env._layout`)."""

import sys as _sys

if __name__ == "agents":  # a checkout's old top-level name, imported before vapf_env: alias it
    import vapf_env.agents as _canonical

    _sys.modules[__name__] = _canonical
else:
    from .apf import APFExpert, CompositePaperVAPF, CompositeVAPF, ConventionalAPF, LeaderFollower

    __all__ = ["APFExpert", "CompositeVAPF", "CompositePaperVAPF", "ConventionalAPF", "LeaderFollower", "EXPERTS",
               "make_expert"]

    #: ``vapf-eval --policy`` names of the experts
    EXPERTS = {"composite": CompositeVAPF, "composite-paper": CompositePaperVAPF, "conventional": ConventionalAPF,
               "leader-follower": LeaderFollower}

    def make_expert(name: str):
        """An expert by its ``vapf-eval`` name (a key of :data:`EXPERTS`), with
        no explicit gains: it acts with the gains of the env it acts in."""
        if name not in EXPERTS:
            raise ValueError(f"unknown expert {name!r}; valid experts are {sorted(EXPERTS)}")
        return EXPERTS[name]()
