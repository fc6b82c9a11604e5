r"""Batched evaluation of :class:`lqmpc.LinearMPC`: Vθ, Qθ, πθ, ∇θ and ∇θπθ over many states.

``mpc.value_batch(S, θ)`` solves Vθ(s) (``eq:param_nmpc:valuefunction``) for every row of
``S`` (shape ``(B, nx)``), ``mpc.action_value_batch(S, A, θ)`` Qθ(s, a) (``eq:param_nmpc``)
for every row pair, and ``mpc.policy_batch(S, θ)`` is ``value_batch``'s πθ(s)
(``eq:ENMPC:Policy``); ``grad=True`` adds ∇θVθ/∇θQθ (``eq:NMPCVgradient``,
``eq:NMPCQgradient``) and ``sensitivity=True`` ∇θπθ (``eq:dpolicy_dtheta``). They return a
:class:`BatchSolution`: arrays with one row per sample and a **per-sample status** — one
failed sample never raises and never spoils the others. ``theta`` is one θ for the whole
batch or a sequence of ``B`` θ (many θ: one condensed QP per distinct θ object).

How a batch is solved
---------------------
With the scheme's default structure (condensed form, no prestabilisation, no quadratic
slack weight, a well-conditioned QP) and numba, the samples are split into contiguous
ranges, large first and small last, which ``threads`` threads (default
``min(2, os.cpu_count())``) take in turn, each range solved by one compiled call that
releases the GIL (:mod:`lqmpc.kernels.batch`; one θ for the whole batch is solved in place,
the samples of one θ among many are gathered first): per sample the QP
vectors, a cold solve of the compiled active-set solver (the one of the compiled learning
loop), the KKT verification and the acceptance test of :mod:`lqmpc.mpc.verify` — the same
tests and thresholds as ``value``. Every sample starts from the same working-set guess and
refactorises, so its numbers are a function of that sample only: **the results are the same,
bit for bit, for any number of threads and any chunking** (tested).

A sample that the compiled path does not accept (or every sample, outside the default
structure or without numba) is solved by the scheme's own pipeline from a cold start
(``value(s, θ, warm=False)``: DAQP, refinement, the fallback forms), after the compiled
chunks and in the sample order, so those results too are independent of the threads.
``path[i]`` says which solved sample ``i``. The compiled solver and DAQP reach the same KKT
point to rounding (tested against the loop over ``value`` to 1e-9); the numbers are not
bitwise those of ``value``, whose DAQP solution is warm-started from the previous call.

Per-sample status and derivatives
---------------------------------
``success[i]`` is ``value``'s verdict; ``status[i]`` its status (``"optimal"``,
``"infeasible"`` — e.g. an action outside the hard input bounds —, ``"inaccurate"``, …).
Derivative rows (``grad[i]``, ``sensitivity[i]``) are NaN where the sample is not
differentiable: a failed solve, a weakly active constraint or an LICQ failure unless
``allow_subgradient``, or (∇θπθ) a singular KKT matrix on the active set;
``differentiable[i]`` says which rows are usable.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import DifferentiationError, DimensionError, OptionError
from ..kernels import batch as KB
from ..kernels.activeset import row_ends
from ..kernels.dpolicy import DP_OK
from .condensed import CondensedBuilder
from .kkt import licq as licq_holds
from .pipeline import COND_SWITCH
from .verify import ACCEPT_FACTOR, SOFT_FACTOR, stage_data, theta_data

__all__ = ["BatchSolution", "solve_batch", "default_threads"]

Array = NDArray[np.float64]


def default_threads() -> int:
    """Threads a batch uses by default: ``min(2, os.cpu_count())``."""
    return max(1, min(2, os.cpu_count() or 1))


@dataclasses.dataclass(frozen=True, eq=False)
class BatchSolution:
    """Vθ or Qθ over a batch of ``B`` samples (see :mod:`lqmpc.mpc.batch`).

    Attributes
    ----------
    kind : {"V", "Q"}
        Which problem was solved.
    S : ndarray, shape (B, nx)
        States.
    A : ndarray, shape (B, nu), or None
        Actions (Qθ only).
    value : ndarray, shape (B,)
        Optimal values (NaN where not ``success``).
    u0 : ndarray, shape (B, nu)
        First inputs, πθ(s) for ``kind="V"`` (NaN where not ``success``).
    success : ndarray of bool, shape (B,)
        The sample's solve was verified (``value``'s meaning).
    status : tuple of str
        Each sample's status.
    n_weakly_active : ndarray of int, shape (B,)
        Weakly active constraints per sample.
    licq : ndarray of bool, shape (B,)
        Whether LICQ holds at each sample's solution.
    iterations : ndarray of int, shape (B,)
        Solver iterations per sample.
    path : tuple of str
        ``"compiled"`` or ``"pipeline"``: what solved each sample.
    grad : ndarray, shape (B, n_learnable), or None
        ∇θVθ/∇θQθ in the learnable entries (``grad=True``), NaN rows where not
        ``differentiable``.
    sensitivity : ndarray, shape (B, n_learnable, nu), or None
        ∇θπθ (``sensitivity=True``, Vθ only), NaN rows where not differentiable.
    differentiable : ndarray of bool, shape (B,)
        Rows of ``grad``/``sensitivity`` that hold a derivative.
    threads : int
        Threads used.
    """

    kind: str
    S: Array
    A: Array | None
    value: Array
    u0: Array
    success: NDArray[np.bool_]
    status: tuple[str, ...]
    n_weakly_active: NDArray[np.int64]
    licq: NDArray[np.bool_]
    iterations: NDArray[np.int64]
    path: tuple[str, ...]
    grad: Array | None
    sensitivity: Array | None
    differentiable: NDArray[np.bool_]
    threads: int

    def __len__(self) -> int:
        return int(self.value.size)


def _as_batch(X: ArrayLike, name: str, width: int) -> Array:
    """``X`` as a C-contiguous float ``(B, width)`` array of finite numbers (checked)."""
    arr = np.asarray(X, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise DimensionError(f"{name} must have shape (B, {width}); got {arr.shape}")
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise DimensionError(f"{name} must be finite; row {bad} is {arr[bad]}")
    return np.array(arr, order="C")  # a copy: the result keeps it


def _thetas(mpc: Any, theta: Any, B: int) -> tuple[list, bool]:
    """One checked θ per sample (a single θ repeated, or a sequence of ``B``).

    Also whether every sample has the same θ object (one group, no grouping pass).
    """
    if isinstance(theta, mpc.theta_type):
        return [mpc._check_theta(theta)] * B, True
    if isinstance(theta, Sequence) and not isinstance(theta, (str, bytes)):
        if len(theta) != B:
            raise DimensionError(
                f"theta must be one {mpc.theta_type.__name__} or a sequence of B = {B}; got "
                f"{len(theta)}")
        ths = [mpc._check_theta(t) for t in theta]
        return ths, all(th is ths[0] for th in ths)
    return [mpc._check_theta(theta)] * B, True


def _threads(threads: int | None) -> int:
    if threads is None:
        return default_threads()
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise OptionError(f"threads must be a positive integer; got {threads!r}")
    return int(threads)


def _compiled_applies(mpc: Any, data: Any) -> bool:
    """Whether the compiled batch solves this scheme's QP (see the module docstring)."""
    b = mpc.builder
    ex = data.extra
    return (KB.HAVE_NUMBA and type(b) is CondensedBuilder and b.prestab is None
            and not b.has_w_quad and "LS_all" in ex and ex.get("cond", np.inf) <= COND_SWITCH)


def solve_batch(mpc: Any, kind: str, S: ArrayLike, A: ArrayLike | None, theta: Any, *,
                grad: bool = False, sensitivity: bool = False,
                allow_subgradient: bool = False, threads: int | None = None
                ) -> BatchSolution:
    """Solve Vθ (``kind="V"``) or Qθ over a batch (the engine of ``LinearMPC.*_batch``)."""
    nx, nu = mpc.nx, mpc.nu
    S = _as_batch(S, "S", nx)
    B = S.shape[0]
    Aq = None
    if kind == "Q":
        Aq = _as_batch(A, "A", nu)
        if Aq.shape[0] != B:
            raise DimensionError(f"A must have as many rows as S ({B}); got {Aq.shape[0]}")
    if sensitivity and kind != "V":
        raise OptionError("sensitivity=True needs Vθ(s) (value_batch/policy_batch)")
    nthreads = _threads(threads)
    thetas, shared = _thetas(mpc, theta, B)
    b = mpc.builder
    n, ntot = b.n, b.n_bounded + b.m
    nfull = int(mpc._field_offsets[1][-1])
    Z = np.zeros((B, n))
    Y = np.zeros((B, ntot))
    val = np.full(B, np.nan)
    code = np.full(B, KB.B_SOLVER, np.int64)
    weak = np.zeros(B, np.int64)
    its = np.zeros(B, np.int64)
    mu0 = np.zeros((B, 2, nx))
    G = np.full((B, nfull), np.nan) if grad else np.zeros((0, nfull))
    SE = np.full((B, nu, nfull), np.nan) if sensitivity else np.zeros((0, nu, nfull))
    sstat = np.full(B, DP_OK, np.int64)
    compiled = np.zeros(B, bool)
    groups: dict[int, Any] = {}
    if shared:
        groups = {id(thetas[0]): range(B)} if B else {}
    else:
        for i, th in enumerate(thetas):
            groups.setdefault(id(th), []).append(i)
    stages = None
    pool = _pool(nthreads - 1) if nthreads > 1 else None
    for members in groups.values():
        th = thetas[members[0]]
        data = mpc._data(th)
        if not _compiled_applies(mpc, data):
            continue
        if stages is None:  # the scheme's, cached as the pipeline caches it
            stages = mpc.__dict__.get("_stage_data")
            if stages is None:
                stages = mpc.__dict__["_stage_data"] = stage_data(mpc._layout())
        idx = (np.arange(B, dtype=np.int64) if isinstance(members, range)
               else np.asarray(members, np.int64))
        if kind == "Q":  # an action outside the hard bounds: infeasible, as value says
            inside = ((Aq[idx] >= mpc.u_lb) & (Aq[idx] <= mpc.u_ub)).all(axis=1)
            idx = idx[inside]
        tasks = _group_tasks(mpc, kind, th, data, S, Aq, idx, stages, Z, Y, val, code,
                             weak, its, mu0, grad, sensitivity, G, SE, sstat)
        _run(pool, tasks, idx, nthreads)
        compiled[idx] = True
    nl = 0 if not (grad or sensitivity) else (
        thetas[0].n_learnable if B else getattr(theta, "n_learnable", 0))
    return _assemble(mpc, kind, S, Aq, thetas, shared, nl, Z, Y, val, code, weak, its, G, SE, sstat,
                     compiled, grad, sensitivity, allow_subgradient, nthreads)


def _group_tasks(mpc, kind, th, data, S, Aq, idx, stages, Z, Y, val, code, weak, its, mu0,
                 grad, sensitivity, G, SE, sstat):
    """Return the compiled work of one θ over ``idx``: ``task(lo, hi)`` and ``scatter()``."""
    b = mpc.builder
    ex = data.extra
    spec = mpc.spec
    lo_x0, hi_x0 = b.bounds_offsets(th)
    per_theta = data.extra.get("verify")
    if per_theta is None:
        per_theta = data.extra["verify"] = theta_data(mpc._layout(), th,
                                                      mpc._models(th, data))
    layout = b.__dict__.get("_verify_layout")
    if layout is None:
        layout = b.__dict__["_verify_layout"] = b.verify_layout()
    is_q = kind == "Q"
    v = th.values
    c = np.ascontiguousarray
    if "cend" not in ex:  # the rows' nonzero input ranges, once per θ
        ex["cend"] = np.empty(b.n_sigma, np.int64)
        row_ends(data.C, b.n_u, b.n_sigma, ex["cend"])
    k = idx.size
    if k == S.shape[0]:  # every sample (idx = 0..B-1): the kernels write the results in place
        Sg, Ag = S, Aq if is_q else np.zeros((k, mpc.nu))
        oz, oy, ov, oc, ow, oi, om, og, ose, oss = Z, Y, val, code, weak, its, mu0, G, SE, sstat
    else:  # the samples of this θ, gathered (the kernels index them 0..k-1), as initialised
        Sg = c(S[idx])
        Ag = c(Aq[idx]) if is_q else np.zeros((k, mpc.nu))
        oz, oy, ov = np.zeros((k, b.n)), np.zeros((k, Y.shape[1])), np.full(k, np.nan)
        oc, ow = np.full(k, KB.B_SOLVER, np.int64), np.zeros(k, np.int64)
        oi, om = np.zeros(k, np.int64), np.zeros((k, 2, mpc.nx))
        og = np.full((k, G.shape[1]), np.nan) if grad else G
        ose = np.full((k, mpc.nu, SE.shape[2]), np.nan) if sensitivity else SE
        oss = np.full(k, DP_OK, np.int64)
    dargs = (ex["Phi"], ex["Gam"], ex["cvec"], ex["M"], b.row_stage, b.row_state, b.n_sigma,
             c(v["H_l"]), c(v["h_l"]), c(v["f"]), c(v["H_Vf"]), c(v["h_Vf"]), b.gpow,
             b.disc_f, mpc._no_gain)

    # the kernels' arguments, read once per batch (a call per range then costs only numba's
    # dispatch, held under the GIL)
    sargs = (Sg, Ag, is_q, data.P, data.C, ex["cend"], data.q0, data.Qs, ex["LS_all"],
             ex["lo0"], ex["hi0"], ex["eqQ"] if is_q else ex["eqV"], data.c0, data.cs,
             ex["Css_half"], b.n_u, b.n_sigma, mpc.nu, mpc.tol, spec.constrain_x0, c(lo_x0),
             c(hi_x0), c(spec.w), c(spec.w2), layout, b.zero_gain, per_theta[0], per_theta[1],
             stages, ACCEPT_FACTOR, SOFT_FACTOR, oz, oy, ov, oc, ow, oi, om)
    dhead = (oz, oy, om, data.P, data.C, ex["LS_all"], ex["lo0"], ex["hi0"], ex["eqV"],
             mpc.tol, *dargs, grad, sensitivity, og, ose, oss)

    def task(lo: int, hi: int) -> None:
        KB.solve_chunk(lo, hi, *sargs)
        if grad or sensitivity:
            KB.derivs_chunk(lo, hi, Sg, oc == KB.B_ACCEPTED, *dhead)

    def scatter() -> None:
        if oz is Z:  # written in place
            return
        Z[idx], Y[idx], val[idx], code[idx], weak[idx], its[idx], mu0[idx] = (
            oz, oy, ov, oc, ow, oi, om)
        sstat[idx] = oss
        if grad:
            G[idx] = og
        if sensitivity:
            SE[idx] = ose

    return task, scatter


_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def _pool(workers: int) -> ThreadPoolExecutor:
    """Return the persistent pool of ``workers`` threads (created once per size)."""
    with _POOLS_LOCK:
        pool = _POOLS.get(workers)
        if pool is None:
            pool = _POOLS[workers] = ThreadPoolExecutor(workers,
                                                        thread_name_prefix="lqmpc-batch")
        return pool


def _run(pool, tasks, idx, nthreads) -> None:
    """Run ``task`` over contiguous sub-ranges of ``0..len(idx)`` on threads, then scatter.

    The ranges (:func:`_ranges`: large first, small last) are taken in turn by the calling
    thread and the pool's threads, whichever is free (a thread the machine does not
    schedule holds up at most one range, and the threads finish within a small range of
    each other); every sample's numbers are the same whichever thread solves it.
    """
    task, scatter = tasks
    k = idx.size
    if pool is None or nthreads <= 1 or k < 2 * _MIN_CHUNK:
        if k:
            task(0, k)
        scatter()
        return
    ranges = _ranges(k, nthreads)
    counter = itertools.count()

    def worker() -> None:
        for j in iter(counter.__next__, None):  # next() of a count is atomic (GIL)
            if j >= len(ranges):
                return
            task(*ranges[j])

    futs = [pool.submit(worker) for _ in range(min(nthreads - 1, len(ranges) - 1))]
    worker()
    for fut in futs:
        fut.result()
    scatter()


def _ranges(k: int, nthreads: int) -> list[tuple[int, int]]:
    """Contiguous ranges covering ``0..k-1``, guided: each ``1/threads`` of what is left.

    At least :data:`_MIN_CHUNK` samples each (one compiled call costs ≈ 6–9 µs, held under
    the GIL while numba reads its arguments), so that few calls are made (6 for 256 samples
    on 2 threads) and the last ones, which decide when the threads finish, are short.
    """
    out, lo = [], 0
    while lo < k:
        size = max(_MIN_CHUNK, -(-(k - lo) // nthreads))
        out.append((lo, min(lo + size, k)))
        lo += size
    return out


#: The fewest samples in a range of :func:`_ranges`.
_MIN_CHUNK = 8


def _assemble(mpc, kind, S, Aq, thetas, shared, nl, Z, Y, val, code, weak, its, G, SE, sstat,
              compiled, grad, sensitivity, allow_subgradient, nthreads) -> BatchSolution:
    """Per-sample results: the compiled ones, then the pipeline for every other sample."""
    B = S.shape[0]
    nu = mpc.nu
    b = mpc.builder
    success = compiled & (code == KB.B_ACCEPTED)
    rest = np.flatnonzero(~success)
    status, path = ["optimal"] * B, ["compiled"] * B
    for i in rest:
        path[i] = "pipeline"
    licq = np.ones(B, bool)
    if rest.size:
        u0 = np.full((B, nu), np.nan)
        u0[success] = Z[success, :nu]
    else:
        u0 = Z[:, :nu].copy()
    grads = np.full((B, nl), np.nan) if grad else None
    sens = np.full((B, nl, nu), np.nan) if sensitivity else None
    for i in np.flatnonzero(success & (weak > 0)):  # LICQ where a constraint is weakly active
        data = mpc._data(thetas[i])
        vec = b.vectors(data, S[i], None if Aq is None else Aq[i])
        licq[i] = licq_holds(data, vec, b, Z[i], mpc.tol)
    diff = success & (allow_subgradient | ((weak == 0) & licq))
    if sensitivity:
        diff &= sstat == DP_OK
    if grad or sensitivity:  # each θ's learnable entries, one gather per θ
        groups: dict[int, list[int]] = {}
        rows = np.flatnonzero(diff)
        if shared:
            groups = {id(thetas[0]): rows} if rows.size else {}
        else:
            for i in rows.tolist():
                groups.setdefault(id(thetas[i]), []).append(i)
        for members in groups.values():
            rows_th = np.asarray(members, np.int64)
            fi = thetas[int(rows_th[0])].flat_index()
            if grad:
                grads[rows_th] = G[rows_th][:, fi]
            if sensitivity:
                sens[rows_th] = SE[rows_th][:, :, fi].transpose(0, 2, 1)
    for i in rest:  # the scheme's own pipeline, cold, in sample order
        th = thetas[i]
        sol = (mpc.value(S[i], th, warm=False) if kind == "V"
               else mpc.action_value(S[i], Aq[i], th, warm=False))
        val[i] = sol.value
        u0[i] = sol.u0
        success[i] = sol.success
        status[i] = sol.status
        weak[i] = sol.n_weakly_active
        licq[i] = sol.licq
        its[i] = sol.iterations
        ok = sol.success and (allow_subgradient or (sol.n_weakly_active == 0 and sol.licq))
        if ok and grad:
            grads[i] = mpc.grad_vector(sol, allow_subgradient=True)
        if ok and sensitivity:
            try:
                sens[i] = mpc.policy_sensitivity(S[i], th, solution=sol, allow_subgradient=True)
            except DifferentiationError:  # a singular KKT matrix: not differentiable
                ok = False
        diff[i] = ok
    if rest.size:
        val[~success] = np.nan
    return BatchSolution(kind, S, Aq, val, u0, success, tuple(status), weak, licq, its,
                         tuple(path), grads, sens, diff, nthreads)
