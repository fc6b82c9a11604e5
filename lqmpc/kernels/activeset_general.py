r"""The active-set solver of :mod:`.activeset` on the general condensed QP (compiled).

The general condensed QP
------------------------
:class:`lqmpc.mpc.general_condensed.GeneralCondensedBuilder` has the variables
``z = [U, σ]`` (inputs with their per-stage bounds, slacks ``σ ≥ 0``) and one general row
``lo ≤ c_a z ≤ hi`` per hard logical row (stage rows ``C x_k + D u_k ≤ e``, hard state bounds,
terminal rows and the terminal equality ``lo = hi``, rate bounds) and one per finite side of
an ℓ1-soft one (``c U + σ_j ≥ lo``, ``c U − σ_j ≤ hi``, one slack per logical row, cost
``w_j σ_j``). With the states eliminated, ``c`` has no ``σ`` entries besides the slack's ``±1``.

The piecewise problem
---------------------
Every logical row is one *group* ``g`` of the piecewise-quadratic problem of
:mod:`.activeset` with ``t_g = G_g U``:

* a soft row: ``φ_g(t) = w_j max(0, lo − t, t − hi)`` (the slack eliminated, as in the box
  scheme), its kink multipliers in ``[−w_j, 0]``/``[0, w_j]``;
* a hard row: the indicator of ``[lo, hi]``: a row with infinite outer slopes, which can only
  be inside (slope 0) or held at a breakpoint, its kink multiplier one-signed (free for an
  equality). The solver's phases step through points where a hard row is violated (the
  projection that starts its primal phase), so the outer slopes are a finite exact penalty
  ``±M``, ``M = hard_weight · (1 + max(|q_U|, w))``: a solution of the penalised problem
  with every hard row satisfied is a KKT point of the QP (its multipliers are the kink
  multipliers, inside ``[−M, M]``); one that leaves a hard row violated is not accepted
  (:data:`AS_HARD`: the hard rows are infeasible, or a multiplier exceeds ``M``), and the
  caller's fallbacks take over. The dual tolerance ignores ``M``
  (``1e-9 (1 + max(|q_U|, w))``, as in the box scheme).

The solve itself is :func:`lqmpc.kernels.activeset.as_core`, on the groups' breakpoints.
The multipliers are mapped back to the QP's ``y`` (the dual convention of
:mod:`lqmpc.mpc.qp`: ``P z + q + y_b + Cᵀ y_g = 0``, ``≤ 0`` at an active lower side):
a hard row's ``y`` is its kink multiplier, a soft row's lower (upper) side gets the
negative (positive) part of its total slope ``s``, and the slack bound ``y_σ = s_± − w``.

:func:`gas_groups_numpy`, :func:`gas_setup_numpy` and :func:`gas_finish_numpy` are the numpy
twins of the compiled setup and mapping (:func:`gas_solve_nb` runs them around ``as_core``
in one compiled call; :func:`gas_solve_numpy` runs the twins around the compiled
``as_core``: the phases have no numpy twin, as in :mod:`.activeset`).
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit
from .activeset import AS_OPTIMAL, _row_breaks, as_core, fix_inputs
from .hot import ws_views, ws_views_nb

__all__ = ["AS_HARD", "HARD_WEIGHT", "gas_groups_numpy", "gas_default_pos", "gas_setup_numpy",
           "gas_finish_numpy", "gas_solve_numpy", "gas_solve_nb", "gas_solve_packed_nb",
           "gas_solve_packed_numpy", "gas_solve"]

#: Status: a hard row is violated at the penalised optimum (infeasible, or ``M`` too small).
AS_HARD = 3
#: Default ``hard_weight`` (the outer slopes of a hard row relative to the cost's scale).
HARD_WEIGHT = 1e6


def gas_groups_numpy(q_rows, q_side, sig_of) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the groups of the general rows: ``(ia, ib, sig)`` (int64 arrays).

    ``q_rows[t]``/``q_side[t]``: the logical row and side (0 hard, −1 lower, +1 upper) of
    general row ``t`` (:class:`~lqmpc.mpc.general.GeneralSparseBuilder`); ``sig_of[r]``:
    the slack of logical row ``r`` (−1 hard). ``ia[g]``/``ib[g]``: the general rows of
    group ``g`` holding its lower/upper bound (−1: none; a hard row's is both), ``sig[g]``
    its slack (−1 hard). Groups in the order of their first row.
    """
    q_rows = np.asarray(q_rows, dtype=np.int64)
    q_side = np.asarray(q_side, dtype=np.int64)
    order, first = np.unique(q_rows, return_index=True)
    order = order[np.argsort(first)]
    ia = np.full(order.size, -1, np.int64)
    ib = np.full(order.size, -1, np.int64)
    where = {int(r): g for g, r in enumerate(order)}
    for t, (r, side) in enumerate(zip(q_rows, q_side, strict=True)):
        g = where[int(r)]
        if side <= 0:
            ia[g] = t
        if side >= 0:
            ib[g] = t
    sig = np.asarray(sig_of, dtype=np.int64)[order]
    return ia, ib, sig


def _bounds(lo, hi, n, ia, ib):
    """Lower and upper bounds ``(rl, rh)`` of every group (numpy)."""
    rl = np.where(ia >= 0, lo[n + np.maximum(ia, 0)], -np.inf)
    rh = np.where(ib >= 0, hi[n + np.maximum(ib, 0)], np.inf)
    return rl, rh


def gas_default_pos(lo, hi, n, ia, ib) -> np.ndarray:
    """Cold working-set guess: a group on its flat piece, an equality at its kink."""
    rl, rh = _bounds(np.asarray(lo, float), np.asarray(hi, float), n, ia, ib)
    lf, hf = rl > -np.inf, rh < np.inf
    pos = np.where(lf & hf & (rl < rh), 2, np.where(lf & ~hf, 2, 0))
    pos[lf & hf & ~(rl < rh)] = 1
    return pos.astype(np.int64)


def gas_setup_numpy(q, lo, hi, Nu, ns, ia, ib, sig, fx, pos, bp, sl, nbp, hard_weight):
    """Breakpoints and slopes of the groups, the inputs' working set fixed (numpy twin).

    Returns ``(ok, dtol)``; ``ok`` is False when a hard row has ``lo > hi``.
    """
    n = Nu + ns
    qmax = float(np.max(np.abs(q[:Nu]))) if Nu else 0.0
    fx[(lo[:Nu] == hi[:Nu])] = -1
    free_lo = (lo[:Nu] != hi[:Nu]) & (fx < 0) & ~(lo[:Nu] > -np.inf)
    free_hi = (lo[:Nu] != hi[:Nu]) & (fx > 0) & ~(hi[:Nu] < np.inf)
    fx[free_lo | free_hi] = 0
    wmax = max(0.0, float(np.max(q[Nu:n]))) if ns else 0.0
    M = hard_weight * (1.0 + max(qmax, wmax))
    rl, rh = _bounds(lo, hi, n, ia, ib)
    hard = sig < 0
    if np.any(hard & (rl > rh)):
        return False, 0.0
    w = np.where(hard, M, np.append(q[Nu:n], 0.0)[np.where(hard, ns, sig)])
    lf, hf = rl > -np.inf, rh < np.inf
    two = lf & hf & (rl < rh)
    one = lf & hf & ~two
    nbp[:] = np.where(two, 2, np.where(lf | hf, 1, 0))
    bp[:, 0] = np.where(two, rl, np.where(one, 0.5 * (rl + rh), np.where(lf, rl, rh)))
    bp[:, 1] = np.where(two, rh, 0.0)
    sl[:, 0] = np.where(two | one | (lf & ~hf), -w, 0.0)
    sl[:, 1] = np.where(two, 0.0, np.where(one | (hf & ~lf), w, 0.0))
    sl[:, 2] = np.where(two, w, 0.0)
    bad = (pos > 2 * nbp) | (pos < 0)
    pos[bad] = np.where(nbp[bad] < 2, 2 * nbp[bad], 2)
    return True, 1e-9 * (1.0 + max(qmax, wmax))


def gas_finish_numpy(C, q, lo, hi, Nu, ns, ia, ib, sig, pos, sl, nbp, U, nu_x, lam, z, y):
    """Map the optimal working set's point to ``z``, ``y`` (numpy twin).

    Returns False (``z``, ``y`` untouched) if a hard row stays violated (:data:`AS_HARD`).
    """
    n = Nu + ns
    rl, rh = _bounds(lo, hi, n, ia, ib)
    t = C @ U
    hard = sig < 0
    viol = np.maximum(rl - t, t - rh)
    if np.any(hard & (nbp > 0) & (viol > 1e-9 * (1.0 + np.abs(t)))):
        return False
    z[:] = 0.0
    y[:] = 0.0
    z[:Nu] = U
    y[:Nu] = nu_x
    y[Nu:n] = -q[Nu:n]
    kink = pos % 2 == 1
    piece = np.where(nbp > 0, sl[np.arange(pos.size), np.minimum(pos // 2, 2)], 0.0)
    sg = np.where(kink, lam, piece)
    for g in range(pos.size):
        a, b, j = ia[g], ib[g], sig[g]
        if j < 0:
            if a >= 0:
                y[n + a] = sg[g]
            continue
        w = q[Nu + j]
        z[Nu + j] = max(0.0, rl[g] - t[g], t[g] - rh[g])
        if nbp[g] == 1 and a >= 0 and b >= 0:
            y[n + a], y[n + b], y[Nu + j] = 0.5 * (sg[g] - w), 0.5 * (w + sg[g]), 0.0
        elif sg[g] <= 0.0:
            if a >= 0:
                y[n + a] = sg[g]
            y[Nu + j] = -w - sg[g]
        else:
            y[n + b] = sg[g]
            y[Nu + j] = -w + sg[g]
    return True


def gas_solve_numpy(P, C, cend, q, lo, hi, Nu, ns, ia, ib, sig, fx, pos, max_iter, z, y,
                    n_repair, ws, hard_weight=HARD_WEIGHT):
    """:func:`gas_solve_nb` with the numpy setup and mapping (the phases compiled)."""
    ok, dtol = gas_setup_numpy(q, lo, hi, Nu, ns, ia, ib, sig, fx, pos, ws[0], ws[1], ws[2],
                               hard_weight)
    if not ok:
        return AS_HARD, 0
    st, it = as_core(P, C, cend, q, lo, hi, Nu, ia.size, fx, pos, max_iter, n_repair, dtol,
                     ws)
    if st != AS_OPTIMAL:
        return st, it
    if not gas_finish_numpy(C, q, lo, hi, Nu, ns, ia, ib, sig, pos, ws[1], ws[2], ws[4],
                            ws[6], ws[7], z, y):
        return AS_HARD, it
    return AS_OPTIMAL, it


@njit
def _gas_finish(C, cend, q, lo, hi, Nu, ns, ia, ib, sig, pos, sl, nbp, U, nu_x, lam, z,
                y):  # pragma: no cover - compiled
    """Compiled :func:`gas_finish_numpy`."""
    n = Nu + ns
    ng = ia.size
    for g in range(ng):
        if sig[g] >= 0 or nbp[g] == 0:
            continue
        t = 0.0
        for i in range(cend[g]):
            t += C[g, i] * U[i]
        rl = lo[n + ia[g]] if ia[g] >= 0 else -np.inf
        rh = hi[n + ib[g]] if ib[g] >= 0 else np.inf
        if max(rl - t, t - rh) > 1e-9 * (1.0 + abs(t)):
            return False
    for i in range(z.size):
        z[i] = 0.0
    for i in range(y.size):
        y[i] = 0.0
    for i in range(Nu):
        z[i] = U[i]
        y[i] = nu_x[i]
    for j in range(ns):
        y[Nu + j] = -q[Nu + j]
    for g in range(ng):
        a, b, j = ia[g], ib[g], sig[g]
        if pos[g] % 2 == 1:
            sg = lam[g]
        else:
            sg = sl[g, pos[g] // 2] if nbp[g] > 0 else 0.0
        if j < 0:
            if a >= 0:
                y[n + a] = sg
            continue
        t = 0.0
        for i in range(cend[g]):
            t += C[g, i] * U[i]
        rl = lo[n + a] if a >= 0 else -np.inf
        rh = hi[n + b] if b >= 0 else np.inf
        w = q[Nu + j]
        z[Nu + j] = max(0.0, rl - t, t - rh)
        if nbp[g] == 1 and a >= 0 and b >= 0:
            y[n + a] = 0.5 * (sg - w)
            y[n + b] = 0.5 * (w + sg)
            y[Nu + j] = 0.0
        elif sg <= 0.0:
            if a >= 0:
                y[n + a] = sg
            y[Nu + j] = -w - sg
        else:
            y[n + b] = sg
            y[Nu + j] = -w + sg
    return True


@njit
def gas_solve_nb(P, C, cend, q, lo, hi, Nu, ns, ia, ib, sig, fx, pos, max_iter, z, y,
                 n_repair, ws, hard_weight=HARD_WEIGHT):  # pragma: no cover - compiled
    """Warm-started active-set solve of the general condensed QP (module docstring).

    Parameters
    ----------
    P : ndarray (n, n)
        The condensed Hessian (only its ``U`` block is read).
    C : ndarray (ng, Nu)
        ``G_g``: the ``U`` coefficients of every group (logical row).
    cend : ndarray of int64 (ng,)
        :func:`lqmpc.kernels.activeset.row_ends` of ``C``.
    q, lo, hi : ndarray
        The QP's vectors (``lo``/``hi``: the ``n`` simple bounds, then the general rows).
    Nu, ns : int
        Numbers of inputs and of slacks (``n = Nu + ns``).
    ia, ib, sig : ndarray of int64 (ng,)
        :func:`gas_groups_numpy`.
    fx, pos : ndarray of int64
        Working-set guess of the inputs (Nu,) and groups (ng,), updated in place.
    max_iter, n_repair : int
        As for :func:`lqmpc.kernels.activeset.as_solve_ws`.
    z, y : ndarray
        Outputs (``n`` and ``n + m``): the primal point and the multipliers.
    ws : tuple
        :func:`lqmpc.kernels.activeset.as_workspace` ``(Nu, ng)``.
    hard_weight : float
        ``M / (1 + max(|q_U|, w))``, the hard rows' outer slopes.

    Returns
    -------
    status, iterations : int
        ``status``: :data:`~lqmpc.kernels.activeset.AS_OPTIMAL`, ``AS_MAX_ITER``,
        ``AS_SINGULAR`` or :data:`AS_HARD` (a hard row violated, or ``lo > hi`` on one).
    """
    bp, sl, nbp = ws[0], ws[1], ws[2]
    n = Nu + ns
    ng = ia.size
    qmax = fix_inputs(q, lo, hi, Nu, fx)
    wmax = 0.0
    for j in range(ns):
        wmax = max(wmax, q[Nu + j])
    M = hard_weight * (1.0 + max(qmax, wmax))
    for g in range(ng):
        rl = lo[n + ia[g]] if ia[g] >= 0 else -np.inf
        rh = hi[n + ib[g]] if ib[g] >= 0 else np.inf
        if sig[g] < 0:
            if rl > rh:
                return AS_HARD, 0
            w = M
        else:
            w = q[Nu + sig[g]]
        k = _row_breaks(rl, rh, w, bp[g], sl[g])
        nbp[g] = k
        if pos[g] > 2 * k or pos[g] < 0:
            pos[g] = 2 * k if k < 2 else 2
    dtol = 1e-9 * (1.0 + max(qmax, wmax))
    st, it = as_core(P, C, cend, q, lo, hi, Nu, ng, fx, pos, max_iter, n_repair, dtol, ws)
    if st != AS_OPTIMAL:
        return st, it
    if not _gas_finish(C, cend, q, lo, hi, Nu, ns, ia, ib, sig, pos, sl, nbp, ws[4], ws[6],
                       ws[7], z, y):
        return AS_HARD, it
    return AS_OPTIMAL, it


@njit
def gas_solve_packed_nb(P, C, cend, q, lo, hi, Nu, ns, ia, ib, sig, fx, pos, max_iter, z, y,
                        n_repair, wf, wo, wi, wio,
                        hard_weight=HARD_WEIGHT):  # pragma: no cover - compiled
    """:func:`gas_solve_nb` on a workspace packed in two buffers.

    :func:`lqmpc.kernels.hot.packed_workspace`: four arrays to pass, not nineteen.
    """
    ws = ws_views_nb(wf, wo, wi, wio, Nu, ia.size)
    return gas_solve_nb(P, C, cend, q, lo, hi, Nu, ns, ia, ib, sig, fx, pos, max_iter, z, y,
                        n_repair, ws, hard_weight)


def gas_solve_packed_numpy(P, C, cend, q, lo, hi, Nu, ns, ia, ib, sig, fx, pos, max_iter, z,
                           y, n_repair, wf, wo, wi, wio, hard_weight=HARD_WEIGHT):
    """:func:`gas_solve_numpy` on a packed workspace (the twin of :func:`gas_solve_packed_nb`)."""
    ws = ws_views(wf, wo, wi, wio, Nu, ia.size)
    return gas_solve_numpy(P, C, cend, q, lo, hi, Nu, ns, ia, ib, sig, fx, pos, max_iter, z,
                           y, n_repair, ws, hard_weight)


#: the kernel the backend uses (packed workspace)
gas_solve = gas_solve_packed_nb if HAVE_NUMBA else None
