"""Policies for vapf-env: the APF family of scripted experts (:mod:`agents.apf`), the hand-written
residual teacher (:mod:`agents.teacher`) and, in :mod:`agents.residual`, the helpers for SB3
residual policies on top of them (needs the ``train`` extra)."""

from .apf import APFExpert, CompositePaperVAPF, CompositeVAPF, ConventionalAPF, LeaderFollower

__all__ = ["APFExpert", "CompositeVAPF", "CompositePaperVAPF", "ConventionalAPF", "LeaderFollower", "EXPERTS", "make_expert"]

#: ``vapf-eval --policy`` names of the experts
EXPERTS = {"composite": CompositeVAPF, "composite-paper": CompositePaperVAPF, "conventional": ConventionalAPF,
           "leader-follower": LeaderFollower}


def make_expert(name: str):
    """An expert by its ``vapf-eval`` name (a key of :data:`EXPERTS`), with
    no explicit gains: it acts with the gains of the env it acts in."""
    if name not in EXPERTS:
        raise ValueError(f"unknown expert {name!r}; valid experts are {sorted(EXPERTS)}")
    return EXPERTS[name]()
