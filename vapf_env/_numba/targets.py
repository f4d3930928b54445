"""The target trajectories (:func:`vapf_env.scenarios.target_state`) as a numba kernel."""

from __future__ import annotations

import math

from . import jit, nmin, span


@jit
def target_state(path, t, pos, vel, lanes):
    """scenarios.target_state of ``path`` (a TargetPath) at times ``t`` ``(B,)`` on the lanes
    ``lanes``, into pos, vel ``(B, 3)``."""
    kind, start, velocity, amplitude, omega, radius, phase, motion_time, points, arclen, speed = path
    nw = arclen.shape[1]
    lo, count = span(lanes)
    for lane in range(count):
        bi = lo + lane
        tt = t[bi]
        mt = motion_time[bi]
        moving = tt < mt
        te = nmin(tt, mt)
        k = kind[bi]
        if k == 0:
            for c in range(3):
                pos[bi, c] = start[bi, c]
                vel[bi, c] = 0.0
        elif k == 1:
            for c in range(3):
                pos[bi, c] = start[bi, c] + velocity[bi, c] * te
                vel[bi, c] = velocity[bi, c]
        elif k == 2:
            ang = omega[bi] * te
            sn = math.sin(ang)
            wc = omega[bi] * math.cos(ang)
            for c in range(3):
                pos[bi, c] = (start[bi, c] + velocity[bi, c] * te) + amplitude[bi, c] * sn
                vel[bi, c] = velocity[bi, c] + amplitude[bi, c] * wc
        elif k == 3:
            ang = omega[bi] * te
            ca = math.cos(ang + phase[bi])
            sa = math.sin(ang + phase[bi])
            r = radius[bi]
            rw = r * omega[bi]
            pos[bi, 0] = start[bi, 0] + r * ca
            pos[bi, 1] = start[bi, 1] + r * sa
            pos[bi, 2] = start[bi, 2] + r * 0.0
            vel[bi, 0] = rw * -sa
            vel[bi, 1] = rw * ca
            vel[bi, 2] = rw * 0.0
        else:
            s = nmin(speed[bi] * tt, arclen[bi, nw - 1])
            cnt = 0
            for w in range(1, nw):
                if arclen[bi, w] <= s:
                    cnt += 1
            seg = cnt
            if seg > nw - 2:
                seg = nw - 2
            if seg < 0:
                seg = 0
            seglen = arclen[bi, seg + 1] - arclen[bi, seg]
            if seglen > 0:
                frac = (s - arclen[bi, seg]) / seglen
                den = seglen
            else:
                frac = 0.0
                den = 1.0
            for c in range(3):
                p0 = points[bi, seg, c]
                p1 = points[bi, seg + 1, c]
                pos[bi, c] = p0 + (p1 - p0) * frac
                vel[bi, c] = (p1 - p0) / den * speed[bi]
        if not moving:
            for c in range(3):
                vel[bi, c] = 0.0
