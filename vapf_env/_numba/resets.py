"""The reset-time kernels: the forest cylinders' rejection sampler
(:func:`vapf_env.layouts._sample_cylinders`, compiled as it is, with its saturation test
:func:`vapf_env.layouts._box_saturated` compiled beside it)."""

from __future__ import annotations

import types

from . import jit
from .. import layouts

__all__ = ["sample_cylinders", "box_saturated"]

box_saturated = jit(layouts._box_saturated)


def _with_compiled_helpers(fn):
    """``fn`` with the helpers it calls bound to their compiled forms (a compiled kernel can call
    only compiled functions; the Python original keeps calling the Python ones)."""
    return types.FunctionType(fn.__code__, {**fn.__globals__, "_box_saturated": box_saturated}, fn.__name__,
                              fn.__defaults__, fn.__closure__)


sample_cylinders = jit(_with_compiled_helpers(layouts._sample_cylinders))
