"""The reset-time kernels: the forest cylinders' rejection sampler.

Two forms, both leaving every lane's layout and generator exactly where the scalar reference loop
(:func:`vapf_env.scenarios._forest_layout`) leaves them:

* :data:`sample_cylinders`: :func:`vapf_env.layouts._sample_cylinders` compiled as it is (with its
  saturation test :func:`vapf_env.layouts._box_saturated` compiled beside it), over blocks of
  uniforms the caller draws from each lane's generator (any bit generator).
* :func:`sample_cylinders_pcg64`: the same loop drawing its uniforms itself, for lanes whose bit
  generator is numpy's ``PCG64``: the 128-bit LCG step and XSL-RR output of numpy's ``pcg64.h``
  (one step per double, ``(next_uint64 >> 11) · 2⁻⁵³``), so no block is drawn, copied or rewound,
  and a saturated lane jumps over its remaining tries (the LCG's jump-ahead). NumPy's PCG64
  stream is stable across releases (NEP 19); ``tests/envs/test_resets.py`` holds these draws equal
  to ``Generator.random`` and the jump to ``PCG64.advance``.
"""

from __future__ import annotations

import types

import numpy as np
from llvmlite import ir
from numba import types as nbtypes
from numba.extending import intrinsic

from . import jit, jit_inline
from .. import layouts

__all__ = ["sample_cylinders", "box_saturated", "sample_cylinders_pcg64", "pcg64_doubles", "pcg64_advance"]

box_saturated = jit(layouts._box_saturated)
_candidate = jit_inline(layouts._candidate)
_accept = jit_inline(layouts._accept)


def _with_compiled_helpers(fn):
    """``fn`` with the helpers it calls bound to their compiled forms (a compiled kernel can call
    only compiled functions; the Python original keeps calling the Python ones)."""
    helpers = {"_box_saturated": box_saturated, "_candidate": _candidate, "_accept": _accept}
    return types.FunctionType(fn.__code__, {**fn.__globals__, **helpers}, fn.__name__, fn.__defaults__,
                              fn.__closure__)


sample_cylinders = jit(_with_compiled_helpers(layouts._sample_cylinders))


# ----------------------------------------------------------------------------- PCG64 (numpy's pcg64.h)
@intrinsic
def _mulhi(typingctx, a, b):
    """The high 64 bits of the 128-bit product of two uint64 (one widening multiply)."""
    sig = nbtypes.uint64(nbtypes.uint64, nbtypes.uint64)

    def codegen(context, builder, signature, args):
        wide = ir.IntType(128)
        prod = builder.mul(builder.zext(args[0], wide), builder.zext(args[1], wide))
        return builder.trunc(builder.lshr(prod, ir.Constant(wide, 64)), ir.IntType(64))

    return sig, codegen


_MUL_HI = np.uint64(2549297995355413924)  # PCG_DEFAULT_MULTIPLIER_128 = (hi << 64) + lo
_MUL_LO = np.uint64(4865540595714422341)
_ONE = np.uint64(1)
_TO_DOUBLE = 1.0 / 9007199254740992.0  # 2**-53


@jit_inline
def _mul128(ah, al, bh, bl):
    """(ah·2⁶⁴ + al)·(bh·2⁶⁴ + bl) mod 2¹²⁸ as (hi, lo)."""
    return _mulhi(al, bl) + al * bh + ah * bl, al * bl


@jit_inline
def _add128(ah, al, bh, bl):
    lo = al + bl
    return ah + bh + (_ONE if lo < al else np.uint64(0)), lo


@jit_inline
def _next_double(sh, sl, ih, il):
    """One PCG64 step of the state (sh, sl) with increment (ih, il), then its XSL-RR output as a
    double in [0, 1): (new sh, new sl, the double)."""
    hi, lo = _mul128(sh, sl, _MUL_HI, _MUL_LO)
    sh, sl = _add128(hi, lo, ih, il)
    x = sh ^ sl
    rot = sh >> np.uint64(58)
    out = (x >> rot) | (x << ((np.uint64(64) - rot) & np.uint64(63)))
    return sh, sl, np.float64(out >> np.uint64(11)) * _TO_DOUBLE


@jit_inline
def _advance(sh, sl, ih, il, delta):
    """The state (sh, sl) after ``delta`` >= 0 more steps (the LCG's jump-ahead, as
    ``PCG64.advance``)."""
    amh, aml = np.uint64(0), _ONE  # the accumulated multiplier and increment
    aph, apl = np.uint64(0), np.uint64(0)
    cmh, cml = _MUL_HI, _MUL_LO
    cph, cpl = ih, il
    d = np.uint64(delta)
    while d > np.uint64(0):
        if d & _ONE:
            amh, aml = _mul128(amh, aml, cmh, cml)
            ph, pl = _mul128(aph, apl, cmh, cml)
            aph, apl = _add128(ph, pl, cph, cpl)
        th, tl = _add128(cmh, cml, np.uint64(0), _ONE)
        cph, cpl = _mul128(th, tl, cph, cpl)
        cmh, cml = _mul128(cmh, cml, cmh, cml)
        d = d >> _ONE
    hi, lo = _mul128(amh, aml, sh, sl)
    return _add128(hi, lo, aph, apl)


@jit
def pcg64_doubles(state, out):
    """``out`` ``(n,)`` filled with the doubles a PCG64 of ``state`` ``(4,)`` uint64 = (state hi,
    state lo, inc hi, inc lo) draws (``Generator.random``), ``state`` advanced (tests)."""
    sh, sl, ih, il = state[0], state[1], state[2], state[3]
    for t in range(out.shape[0]):
        sh, sl, u = _next_double(sh, sl, ih, il)
        out[t] = u
    state[0] = sh
    state[1] = sl


@jit
def pcg64_advance(state, delta):
    """``state`` ``(4,)`` uint64 advanced by ``delta`` steps in place (tests)."""
    sh, sl = _advance(state[0], state[1], state[2], state[3], delta)
    state[0] = sh
    state[1] = sl


@jit
def sample_cylinders_pcg64(st, box, keep, count, sizes, min_gap, max_tries, margin, checks, acc, nacc, flags):
    """:func:`vapf_env.layouts._sample_cylinders` for every lane with ``flags[i] == 0`` in one call,
    each lane drawing its candidates (4 uniforms each: r, h, x, y) from its PCG64 state ``st[i]`` =
    (state hi, state lo, inc hi, inc lo) uint64, which is left where the reference loop leaves its
    generator. ``checks`` ``(C,)``: the try counts after which a lane that accepted a cylinder since
    its last test is tested for saturation (:func:`vapf_env.layouts._box_saturated`); a saturated
    lane jumps over its remaining tries. Flags as the block kernel's: 1 complete, 2 undecided
    within ``margin`` (the caller redraws the lane by the reference loop from its saved state),
    3 saturated."""
    r_lo, r_span, h_lo, h_span = sizes
    below, above = 1.0 - margin, 1.0 + margin
    r_min = r_lo + min(r_span, 0.0)
    npk = keep.shape[1]
    qx = np.empty(npk + acc.shape[1])
    qy = np.empty(npk + acc.shape[1])
    qr = np.empty(npk + acc.shape[1])
    cells = np.empty((4 * layouts.SATURATION_DEPTH + 4, 5))
    for i in range(st.shape[0]):
        if flags[i] != 0:
            continue
        sh, sl, ih, il = st[i, 0], st[i, 1], st[i, 2], st[i, 3]
        for p in range(npk):
            qx[p] = keep[i, p, 0]
            qy[p] = keep[i, p, 1]
            qr[p] = keep[i, p, 2]
        n_acc, n_try, want, flag, tested, c = 0, 0, count[i], 0, -1, 0
        nq = npk
        x_lo, x_span, y_lo, y_span = box[i, 0], box[i, 1], box[i, 2], box[i, 3]
        while n_acc < want and n_try < max_tries:
            n_try += 1
            sh, sl, u0 = _next_double(sh, sl, ih, il)
            sh, sl, u1 = _next_double(sh, sl, ih, il)
            sh, sl, u2 = _next_double(sh, sl, ih, il)
            sh, sl, u3 = _next_double(sh, sl, ih, il)
            r = r_lo + r_span * u0
            x = x_lo + x_span * u2
            y = y_lo + y_span * u3
            sure, near = _candidate(x, y, r, qx, qy, qr, nq, below, above)
            if sure == 0:
                if near:
                    flag = 2
                    break
                _accept(acc, i, n_acc, x, y, r, h_lo + h_span * u1, qx, qy, qr, nq, min_gap)
                nq += 1
                n_acc += 1
            if c < checks.shape[0] and n_try == checks[c]:
                c += 1
                if n_acc < want and n_acc > tested:
                    tested = n_acc
                    if box_saturated(x_lo, x_span, y_lo, y_span, qx, qy, qr, nq, r_min, below, cells):
                        sh, sl = _advance(sh, sl, ih, il, 4 * (max_tries - n_try))
                        flag = 3
                        break
        if flag == 0:
            flag = 1
        st[i, 0] = sh
        st[i, 1] = sl
        nacc[i] = n_acc
        flags[i] = flag

