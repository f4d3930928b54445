"""One env step and the followers' observations of its new state as one kernel call
(:meth:`vapf_env._numba.step.StepContext.step_observe`): at B = 1 entering a kernel costs about
as much as its arithmetic, and the three calls would pass the new state's arrays twice more."""

from __future__ import annotations

from ..metrics import MetricArrays
from . import jit
from .metrics import metric_arrays
from .observation import observe_followers
from .step import advance, finish
from .timers import escape_timer


@jit
def step_observe(escape, adv, fin, obs, lanes):
    """:func:`vapf_env._numba.timers.escape_timer` of the accumulator's timers where ``escape`` is
    not None (its output the stall timer in ``adv``), :func:`vapf_env._numba.step.advance` ``(*adv, lanes)``, then :func:`vapf_env._numba.step.finish`
    of the state it reached, then :func:`vapf_env._numba.observation.observe_followers` of that
    state, on the lanes ``lanes``.

    ``escape``: None or (the escape timer's scalars, its output ``(B,)``). ``adv``: advance's
    arguments but the lanes (``adv[3]`` the Bodies before, ``adv[8]`` the blocks it writes,
    ``after``). ``fin`` = (k, latch, field, goal, blocks, out, work): finish's arguments but the new
    state, the state before and the applied μ (all read from ``adv``), with ``latch`` the new
    state's leader latch, ``field`` its envelopes but the centres (a, b, active, under_allowed: the
    centres are the new ones) and ``blocks`` the accumulator's blocks
    (:attr:`vapf_env.metrics.MetricsAccumulator.blocks`: nine arrays, not its 34). ``obs`` = (an
    Observe, the observations ``(B, N, dim)`` float32 written)."""
    k, latch, tail, goal, blocks, out, work = fin
    acc = metric_arrays(blocks)
    if escape is not None:
        a = MetricArrays(*acc)
        escape_timer(a.stall_timer, a.hold_time, a.hold_escapes, escape[0], escape[1])
    before, after = adv[3], adv[8]
    advance(adv[0], adv[1], adv[2], before, adv[4], adv[5], adv[6], adv[7], after, adv[9], adv[10], lanes)
    kin, lead, center, time, stp, _ = after
    # the new state's Bodies (what the core's State.replace after advance holds) and envelopes
    now = (kin[0], kin[1], lead[0], lead[1], lead[2], lead[3], center, before[7], before[8], before[9], time, stp,
           latch)
    field = (center, tail[0], tail[1], tail[2], tail[3])
    finish(k, now, (before[0], before[2], before[4]), field, (kin[2],), goal, acc, out, work, lanes)
    observe_followers(now, field, obs[0], obs[1], lanes)
