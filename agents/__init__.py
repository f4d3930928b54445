"""Policies for vapf-env: the APF family of scripted experts (:mod:`agents.apf`) and, in
:mod:`agents.residual`, the helpers for SB3 residual policies on top of them."""

from .apf import APFExpert, CompositeVAPF, ConventionalAPF, LeaderFollower

__all__ = ["APFExpert", "CompositeVAPF", "ConventionalAPF", "LeaderFollower", "EXPERTS"]

#: ``vapf-eval --policy`` names of the experts
EXPERTS = {"composite": CompositeVAPF, "conventional": ConventionalAPF, "leader-follower": LeaderFollower}
