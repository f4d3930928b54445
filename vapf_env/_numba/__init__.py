"""The numba backend's kernels, by topic (the numpy reference of each is named in its module).

=====================  =======================================================================
module                 kernels (numpy reference)
=====================  =======================================================================
``laws``               ``avoidance``, ``leader_control``, ``follower_force``, ``obstacle_field``,
                       ``clearance``, ``clip_norm``, ``clip_norm_over`` (:mod:`vapf_env.laws`)
``geometry``           ``collisions``, ``collisions_min``, ``inside_any`` (:mod:`vapf_env.geometry`,
                       :func:`vapf_env.laws.any_inside`)
``integration``        ``integrate`` (:func:`vapf_env.dynamics.integrate`)
``flight``             ``flight3`` (:func:`vapf_env.dynamics.flight_and_aircraft`; its atan2 as
                       vectorised block passes of Cephes' atan)
``targets``            ``target_state`` (:func:`vapf_env.scenarios.target_state`)
``formation_fit``      ``planar_best``, ``planar_error``, ``icp_best`` (:func:`vapf_env.metrics.best_fit`;
                       the ICP with an exact Hungarian assignment and a Jacobi 3×3 SVD: equal to
                       rounding, not bit for bit)
``clusters``           ``cluster_labels``, ``cluster_latch`` (:mod:`vapf_env.clusters`: the cluster
                       sense's labels, strips, decision, memory, escape, shared side and gate)
``metrics``            ``metrics_update`` (:meth:`vapf_env.metrics.MetricsAccumulator.update`)
``observation``        ``observe_followers``, ``observe_leader`` (:mod:`vapf_env.observation`)
``step``               ``advance``, ``step_finish`` (:mod:`vapf_env.step`)
``timers``             ``escape_timer`` (:func:`vapf_env.step.escape_timer`)
``fused``              ``step_observe``: escape timer, ``advance``, ``finish`` and ``observe_followers``
                       as one call (:meth:`vapf_env.core.FormationCore.step_observe`)
``direct``             ``DirectCall`` (no kernel): the fused step through its compiled overload,
                       without the dispatcher's typing, where the argument types are known
=====================  =======================================================================

:class:`vapf_env.backend.NumbaBackend` is the only caller. The kernels use the same formulas in
the same order, the same branch conditions and tie-breaks, and the same clipping as the numpy
code; every lane is computed by its own loop iteration (no reductions across lanes), so a batch
equals its lanes run one at a time, bit for bit. ``tests/envs/test_kernels.py`` holds each kernel
equal to its numpy definition (to 1e-10; the kernels call libm for sqrt/pow/sin/cos/atan2, and a
polynomial atan for the reported flight angles, where numpy may use its SIMD loops, so the two
can differ in the last bits, never in a branch taken on the test states). The kernels compile
with ``error_model="numpy"``: a float division by zero gives inf/NaN, as in the numpy code, and
does not raise (so loops can vectorise).

Arguments: a kernel takes arrays, scalars, and groups of them as the tuples of
:mod:`vapf_env._numba.arrays`; a batched kernel's last argument is the lane range ``(lo, hi)`` it
computes (``lanes``).

Threads (opt-in: :func:`set_num_threads` or ``VAPF_NUM_THREADS``). Each top-level batched kernel
``K`` that pays for it has a ``K_par(..., nt)`` (``parallel=True``) that calls ``K`` itself on
``nt`` chunks of lanes at once (:func:`chunk`; the physics stays in ``K``). Callers pick with
:func:`launch`, which runs ``K`` on all lanes below :data:`PARALLEL_MIN_LANES` lanes or with one
thread. No lane reads another's data, so every thread count gives the same bits (tested).

Some kernels skip work whose result is known exactly, so they stay bit for bit equal to their
unskipped form: a pair that ``laws._surely_outside`` places outside an influence region (a
division-free bound with a 1e-9 margin) skips the exact ρ in ``avoidance`` and ``inside_any``;
``integration._integrate_one`` skips the root of a norm certainly under its clip limit (the scale
is then exactly 1); ``follower_force`` evaluates the pair weight once per unordered pair (r² is
the same bit for bit both ways); ``collisions_min`` skips a pair whose clearance is certainly above
the running minimum (a radial lower bound with a 1e-6 margin), which starts at the episode's
minimum so far (the metric's ``min_clear``, or 0 after a collision), and ``advance`` leaves the obstacle
centres as they are where none moves (:func:`vapf_env.core.static_centres`). ``inside_any`` records
which followers have every pair placed outside (``State.region_free``, since 0.6.8): the expert's
``cluster_latch`` and ``avoidance`` skip those followers' pairs, and ``collisions_min`` their pairs
where the running minimum is below δ0·min(a, b) (their clearance bound). ``cluster_latch`` skips
the strip's aggregates where no cluster's decision, switch or crossing test can read them (the
agent remembers every obstacle, no shared side is horizontal, the leader has no single-obstacle
cluster: 0.6.10), and the observation kernels take each follower's K nearest obstacles from the
VecEnv's cache of the last step where an exact test says they are still the first K (0.6.10).
``inside_any`` keeps, per agent and episode, a bound on how far it can move from where it was and
stay outside every region by ``_surely_outside``'s test (the step context's, while no obstacle
moves): an agent within it skips its pair tests (0.6.11); ``collisions_min`` keeps, per lane and
episode, its clearance bound's static part (the radii's maximum, the least active semi-axis:
0.6.13).
``tests/envs/test_kernels.py`` places points within ulps of each boundary. Per-lane helpers take
scalars: an array view per lane, or an out-of-line call taking arrays, cost more than the lane's
arithmetic here. A helper called once per lane or per agent that LLVM leaves out of line (one
with a loop, or returning tuples) is ``jit_inline``: ``_integrate_one``, ``_pair_distances`` and
``_planar_best_lane`` were calls until 0.6.7, which cost their kernels up to 2x. Numba wraps a
signed index it cannot prove non-negative (a compare and a select per access, on every array
access by a computed index or a loaded one): the observation kernel's hot accesses index with
``np.uint64``, which it does not wrap (about a quarter off that kernel, 0.6.12). See
docs/performance.md.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path

import numba
import numpy as np

__all__ = ["jit", "jit_inline", "pjit", "prange", "nmax", "nmin", "exact", "kernel_array", "plain", "chunk", "span",
           "set_num_threads", "get_num_threads", "thread_count", "threads_for", "threaded", "launch",
           "PARALLEL_MIN_LANES"]


#: the file beside the cached kernels that holds :func:`sources_digest` of the sources they came from
STAMP = "vapf_sources.sha256"


def sources_digest(source_dir: Path) -> str:
    """The SHA-256 of the kernel sources in ``source_dir`` (every ``*.py``, names and contents)."""
    digest = hashlib.sha256()
    for path in sorted(Path(source_dir).glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def drop_stale_cache(source_dir: Path, cache_dir: Path) -> bool:
    """Remove numba's cached kernels in ``cache_dir`` when any kernel source in ``source_dir``
    changed since they were written (a stamp of the sources' hash is kept beside them). numba
    invalidates a cached function only when its *own* file changes, but a kernel compiles the
    kernels it calls from other modules into itself: after an edit of ``clusters.py`` the cached
    ``step.advance`` would still run the old cluster code (measured on 2026-12-16). Returns whether
    the cache was dropped; an unwritable cache directory is left alone (numba then keeps its cache
    elsewhere)."""
    stamp = Path(cache_dir) / STAMP
    want = sources_digest(source_dir)
    try:
        if stamp.is_file() and stamp.read_text() == want:
            return False
        dropped = False
        if Path(cache_dir).is_dir():
            for cached in list(Path(cache_dir).glob("*.nbi")) + list(Path(cache_dir).glob("*.nbc")):
                cached.unlink()
                dropped = True
        Path(cache_dir).mkdir(exist_ok=True)
        stamp.write_text(want)
        return dropped
    except OSError:
        return False


def cache_is_warm(source_dir: Path, cache_dir: Path) -> bool:
    """Whether ``cache_dir`` holds kernels compiled from ``source_dir``'s current sources: the stamp
    :func:`drop_stale_cache` writes matches them and a cached kernel is there. False: the kernels
    compile when first called (the first run after an install or an update)."""
    stamp = Path(cache_dir) / STAMP
    try:
        return stamp.is_file() and stamp.read_text() == sources_digest(source_dir) and any(Path(cache_dir).glob("*.nbi"))
    except OSError:
        return False


#: whether numba's cache held this installation's compiled kernels when this module was imported
#: (None: unknown, ``NUMBA_CACHE_DIR`` chooses the cache); False: they compile on first use
CACHE_WARM: "bool | None" = None
if not os.environ.get("NUMBA_CACHE_DIR"):
    CACHE_WARM = cache_is_warm(Path(__file__).parent, Path(__file__).parent / "__pycache__")
    if not CACHE_WARM:  # (a warm cache's stamp matches: nothing to drop)
        drop_stale_cache(Path(__file__).parent, Path(__file__).parent / "__pycache__")


def jit(fn):
    """A serial kernel: ``numba.njit`` cached, without the GIL, with numpy's float error model."""
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)


def jit_inline(fn):
    """A serial kernel that numba inlines into its callers (so that the tuples it takes are not
    passed, with a reference count per array, at every call)."""
    return numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")(fn)


def pjit(fn):
    """A parallel kernel (``prange`` over chunks of lanes)."""
    return numba.njit(cache=True, nogil=True, parallel=True, error_model="numpy")(fn)


prange = numba.prange


def kernel_array(x, dtype=np.float64) -> np.ndarray:
    """``x`` as a writeable, aligned, C-contiguous ndarray of ``dtype``: ``x`` itself where it is
    one, else a copy. numba compiles a kernel anew for each layout, writeability and alignment of
    an argument (a Fortran-ordered, strided or read-only array is a type of its own: tens of
    seconds for the step kernels), so what a user gives the core (its accelerations; its states:
    :meth:`vapf_env.state.State.contiguous`) reaches the kernels as one."""
    x = np.asarray(x, dtype=dtype)
    return x if x.flags.carray else np.array(x, order="C")


def exact(x, shape: tuple, dtype=np.float64) -> np.ndarray:
    """``x`` as an array of ``shape`` and ``dtype`` for a kernel, which indexes exactly that shape:
    ``x`` itself where it is one, else converted (broadcast where its shape differs)."""
    x = np.asarray(x, dtype=dtype)
    if x.shape != shape:  # (a copy: ascontiguousarray would keep a read-only broadcast view whose
        # dimensions are all of size 1, a type of its own for numba)
        x = np.array(np.broadcast_to(x, shape))
    return x


CLEARANCE_FLOOR = 1e-3  # vapf_env.laws.CLEARANCE_FLOOR: δ is clipped below at this value
EPS = 1e-12  # vapf_env.laws's guard of divisions by norms


@jit
def nmax(x, y):
    """np.maximum for scalars (NaN propagates)."""
    if x != x:
        return x
    if y != y:
        return y
    return x if x >= y else y


@jit
def nmin(x, y):
    """np.minimum for scalars (NaN propagates)."""
    if x != x:
        return x
    if y != y:
        return y
    return x if x <= y else y


# ----------------------------------------------------------------------------- threads
#: Batches of fewer lanes than this run on one thread (a parallel launch costs more than it saves).
PARALLEL_MIN_LANES = 256
#: GNU OpenMP spin count set for numba's threads where the user has set none (see _usable_layer).
GOMP_SPINCOUNT = 10_000
# serial kernel -> its ``*_par`` form (the kernel on chunks of lanes)
PARALLEL: dict = {}
_threads = {"n": None, "forked": False, "explicit": False}


def _env_threads() -> int | None:
    raw = os.environ.get("VAPF_NUM_THREADS", "").strip()
    if not raw:
        return None
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"VAPF_NUM_THREADS must be a positive integer, got {raw!r}") from None
    if n < 1:
        raise ValueError(f"VAPF_NUM_THREADS must be a positive integer, got {raw!r}")
    return n


def _usable_layer() -> bool:
    """Launch numba's threading layer once (on two lanes) and report whether it is one that is
    cheap to enter and safe to call from several Python threads (omp or tbb; numba's fallback
    ``workqueue`` layer is neither: ~150 µs a launch here, and concurrent calls abort)."""
    out = np.empty(2, dtype=np.int64)
    # GNU OpenMP reads its settings when numba's first parallel call loads it. A waiting thread spins
    # 300,000 times by default: where another process holds a core, a spinning thread keeps its
    # partner off the core it needs (2 threads were 15x slower than 1 here). 10,000 spins were as fast
    # as the default on idle cores and bounded the loss on busy ones (0.6x of one thread, measured);
    # set only for that load, and only where the user has not chosen (GOMP_SPINCOUNT, OMP_WAIT_POLICY)
    chosen = "GOMP_SPINCOUNT" in os.environ or "OMP_WAIT_POLICY" in os.environ
    if not chosen:
        os.environ["GOMP_SPINCOUNT"] = str(GOMP_SPINCOUNT)
    try:
        _probe_par(out, 2)
    finally:
        if not chosen:
            os.environ.pop("GOMP_SPINCOUNT", None)
    layer = numba.threading_layer()
    if layer in ("omp", "tbb"):
        return True
    import warnings

    warnings.warn(f"vapf_env._numba: numba's threading layer is {layer!r} (not thread-safe, slow to launch); "
                  "the kernels run on one thread. Install tbb or a GNU/Intel OpenMP runtime for threads.",
                  RuntimeWarning, stacklevel=3)
    return False


def set_num_threads(n: int | None) -> None:
    """Threads the batched kernels use for a batch of at least :data:`PARALLEL_MIN_LANES` lanes.

    ``None`` restores the default: ``VAPF_NUM_THREADS`` if set, else 1. The result is bit for bit
    the same for every count (each lane is computed by one thread, from its own data only); only
    the speed changes. Threads are opt-in because they pay only where the cores are free. Measured
    at B = 4096 on this 2-core machine, 2 threads against 1: 1.65-1.8x on idle cores; 0.6x with one
    other busy process (0.06x with GNU OpenMP's default spin count, hence :data:`GOMP_SPINCOUNT`;
    ``OMP_WAIT_POLICY=PASSIVE`` gives 0.9x busy and 1.1-1.2x idle)."""
    if n is not None and (isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1):
        raise ValueError(f"set_num_threads: n must be a positive integer or None, got {n!r}")
    if n is not None and n > 1 and not _layer_ok():
        n = 1
    _threads["n"] = None if n is None else int(n)
    _threads["explicit"] = n is not None
    _threads["forked"] = False


def _layer_ok() -> bool:
    """Whether numba's threading layer is usable (:func:`_usable_layer`, checked once)."""
    ok = _threads.get("layer_ok")
    if ok is None:
        ok = _threads["layer_ok"] = _usable_layer()
    return ok


def get_num_threads() -> int:
    """The thread count :func:`threads_for` gives a large batch (1 in a forked child that has not
    called :func:`set_num_threads`)."""
    if _threads["forked"] and not _threads["explicit"]:
        return 1
    n = _threads["n"]
    if n is None:
        env = _env_threads()
        n = env if env is not None and (env == 1 or _layer_ok()) else 1
        _threads["n"] = n
    return n


def threads_for(num_lanes: int) -> int:
    """Threads for a kernel call over ``num_lanes`` lanes: 1 below :data:`PARALLEL_MIN_LANES`."""
    if num_lanes < PARALLEL_MIN_LANES:
        return 1
    return get_num_threads()


def threaded(num_lanes: int) -> bool:
    """Whether :func:`launch` runs a kernel that has a parallel form on more than one thread for
    ``num_lanes`` lanes."""
    return threads_for(num_lanes) > 1


def launch(kernel, num_lanes: int, *args):
    """``kernel(*args, lanes)`` over the lanes ``0 .. num_lanes`` (a batched kernel's last argument is
    the lane range ``(lo, hi)`` it computes): its parallel form on :func:`threads_for` ``(num_lanes)``
    threads where it has one and that is more than 1, else the kernel itself on all the lanes."""
    if num_lanes >= PARALLEL_MIN_LANES:
        nt = threads_for(num_lanes)
        par = PARALLEL.get(kernel) if nt > 1 else None
        if par is not None:
            return par(*args, nt)
    return kernel(*args, (0, num_lanes))


@jit
def chunk(c, nt, nb):
    """The lane range ``(lo, hi)`` of chunk ``c`` of ``nt`` over ``nb`` lanes (a parallel form's c-th call)."""
    return (c * nb // nt, (c + 1) * nb // nt)


@jit
def span(lanes):
    """(lo, count) of the lane range ``lanes`` = (lo, hi), lo clamped at 0. Kernels loop
    ``for lane in range(count): bi = lo + lane``: LLVM then knows bi >= 0 and drops numba's
    negative-index wraparound from every array access (``for bi in range(lo, hi)`` was 10 % slower
    in metrics_update at B = 4096, measured)."""
    lo = max(lanes[0], 0)
    return lo, lanes[1] - lo


def plain(named: tuple) -> tuple:
    """A named tuple as the plain tuple a kernel takes (:mod:`vapf_env._numba.arrays` says why)."""
    return tuple(named)


@pjit
def _probe_par(out, nt):
    for c in prange(nt):
        out[c] = c


@contextlib.contextmanager
def thread_count(n: int | None):
    """``with thread_count(n):`` runs the block as :func:`set_num_threads` ``(n)`` and then
    restores the setting before it (explicit, from ``VAPF_NUM_THREADS`` or default); yields
    :func:`get_num_threads` inside."""
    saved = {k: _threads[k] for k in ("n", "forked", "explicit")}
    set_num_threads(n)
    try:
        yield get_num_threads()
    finally:
        _threads.update(saved)


def _after_fork_in_child() -> None:
    # numba's GNU OpenMP layer aborts in a forked child of a process that launched it: a child
    # runs the kernels on one thread unless it calls set_num_threads itself
    _threads["forked"] = True
    _threads["explicit"] = False


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)

