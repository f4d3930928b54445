"""A kernel called through the compiled overload the dispatcher chose, while its arguments keep
their types (:class:`DirectCall`).

numba's dispatcher types every argument of every call to pick the overload it runs. For the fused
B = 1 step (:meth:`vapf_env._numba.step.StepContext.step_observe`: 84 arrays and 59 scalars in
nested tuples) that typing is about 4 µs of a ~60 µs env step (measured 2026-12-17: the same call
19.5 µs through the dispatcher, 15.0 µs through the overload's entry point). Within an episode
the step's arguments keep their types: most are the same objects at every step, the state's
arrays are the arrays the previous step wrote, and the rest are new arrays of fixed types. The
caller vouches for what changes from step to step; :class:`DirectCall` checks what is kept
(validated once for the objects it keeps: a step the caller cannot vouch for, such as the first
after a reset, goes through the dispatcher and leaves them validated).

The entry point unboxes each argument as the type it was compiled for, without checking it: an
array of another dtype, dimension or layout would be read wrongly. So the direct call is taken
only where every argument is of the types of the call it was resolved on (the caller's checks,
and the kept objects identical to those of the last validated call), and anything else goes
through the dispatcher.
"""

from __future__ import annotations

import operator

import numpy as np

__all__ = ["DirectCall", "type_keys", "plain_f64"]

_NDARRAY = np.ndarray
_F64 = np.dtype(np.float64)


def type_keys(x, out: list | None = None) -> list:
    """What numba's typeof reads of every leaf of ``x`` (nested plain tuples of arrays and
    scalars), in order: an array's class, dtype, ndim, C and F contiguity and writeability
    (numba.core.typing.typeof._typeof_ndarray: dtype, ndim, layout, readonly), a tuple's length,
    any other object's class."""
    out = [] if out is None else out
    if type(x) is tuple:
        out.append(len(x))
        for y in x:
            type_keys(y, out)
    elif isinstance(x, np.ndarray):
        f = x.flags
        out.append((type(x), x.dtype, x.ndim, f.c_contiguous, f.f_contiguous, f.writeable))
    else:
        out.append(type(x))
    return out


def plain_f64(a) -> bool:
    """Whether ``a`` is a plain ndarray that numba types as a writeable C-contiguous float64 array
    (its ndim is the caller's to know)."""
    if a.__class__ is not _NDARRAY or a.dtype is not _F64:
        return False
    f = a.flags
    return f.c_contiguous and f.writeable


class DirectCall:
    """``kernel(*args)``, through the entry point of the overload it ran on a validated call where
    that is safe.

    Call as ``direct(args, kept, vouched)``. ``kept``: a tuple of the objects among (or inside)
    ``args`` that are usually the same from call to call (compared by identity). ``vouched``: the
    caller's word that every other argument is of the type it had on every earlier call with
    ``vouched`` True (new arrays of fixed dtypes and shapes, or arrays checked by
    :func:`plain_f64`). The entry point runs where ``vouched`` holds and ``kept`` are the objects
    of the last validated call; else the dispatcher runs, and a ``vouched`` call with other
    ``kept`` then validates them: their :func:`type_keys` against those of the call the entry
    point was resolved on
    (resolved, once, from the dispatcher's own typing of ``args``: ``Dispatcher.typeof_pyval`` and
    ``Dispatcher.overloads``)."""

    def __init__(self, kernel):
        self.kernel = kernel
        self._entry = None  # the overload's entry point
        self._keys = None  # type_keys of ``kept`` on the call it was resolved on
        self._kept: tuple | None = None  # the validated objects
        self._unavailable = False  # the overload could not be found: the dispatcher always
        #: calls that went through the dispatcher (the others took the entry point)
        self.dispatched = 0

    @property
    def active(self) -> bool:
        """Whether a ``vouched`` call with the validated ``kept`` objects takes the entry point."""
        return self._kept is not None

    def __call__(self, args: tuple, kept: tuple, vouched: bool):
        old = self._kept
        if vouched and old is not None and len(kept) == len(old) and all(map(operator.is_, kept, old)):
            return self._entry(*args)
        result = self.kernel(*args)
        self.dispatched += 1
        if vouched and not self._unavailable and not (old is not None and len(kept) == len(old)
                                                      and all(map(operator.is_, kept, old))):
            self._validate(args, kept)
        return result

    def _validate(self, args: tuple, kept: tuple) -> None:
        keys = type_keys(kept)
        if self._entry is None or keys != self._keys:
            try:  # the overload the dispatcher ran for these types
                sig = tuple(self.kernel.typeof_pyval(a) for a in args)
                entry = self.kernel.overloads[sig].entry_point
            except Exception:  # noqa: BLE001 - another numba, a converted signature: the dispatcher, always
                self._unavailable, self._entry, self._kept = True, None, None
                return
            self._entry, self._keys = entry, keys
        self._kept = kept
