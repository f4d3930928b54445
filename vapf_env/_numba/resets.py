"""The reset-time kernels: the forest cylinders' rejection sampler
(:func:`vapf_env.layouts._sample_cylinders`, compiled as it is)."""

from __future__ import annotations

from . import jit
from ..layouts import _sample_cylinders

__all__ = ["sample_cylinders"]

sample_cylinders = jit(_sample_cylinders)
