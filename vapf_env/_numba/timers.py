"""The composite leader's escape timer (:func:`vapf_env.core.escape_timer`) as one kernel: at
B = 1 its six numpy calls cost more than a kernel call."""

from __future__ import annotations

import math

import numpy as np

from . import jit, nmax, nmin


@jit
def escape_timer(stall_timer, hold_time, hold_escapes, c, out):
    """:func:`vapf_env.core.escape_timer` of the accumulator's ``stall_timer`` ``(B, N + 1)`` and
    ``hold_time`` ``(B,)`` [s] into ``out`` ``(B,)``, counting the hold timer's triggers in
    ``hold_escapes`` ``(B,)`` int64 (in place); ``c`` = (hold, grace, dt, escape_time): ``hold``
    False skips the hold timer (the leaders without one)."""
    hold, grace, dt, esc = c
    nn = stall_timer.shape[1] - 1
    for bi in range(stall_timer.shape[0]):
        slow = math.inf
        for n in range(nn):
            slow = nmin(slow, stall_timer[bi, n])
        t = nmax(stall_timer[bi, nn], slow)
        if hold:
            h = hold_time[bi] - grace
            if h > t:
                t = h
                now = np.floor(t / esc + 1e-9)
                before = np.floor((t - dt) / esc + 1e-9)
                if now >= 1 and now > before:
                    hold_escapes[bi] += 1
        out[bi] = t
