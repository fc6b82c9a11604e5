r"""A warm-started active-set solver of the condensed linear MPC QP (compiled).

The active-set solver
---------------------
The condensed QP of :class:`lqmpc.mpc.condensed.CondensedBuilder` (no prestabilisation, no quadratic
slack weight) has the variables ``z = [U, σ]`` and, for every constrained state ``r``, the rows
``G_r U + σ_r ≥ l_r`` and ``G_r U − σ_r ≤ u_r`` with ``σ_r ≥ 0`` and the slack cost
``w_r σ_r``. At the optimum ``σ_r = max(0, l_r − t_r, t_r − u_r)`` with ``t_r = G_r U``, so the
QP is the strictly convex piecewise-quadratic problem

.. math::

    \min_{lb ≤ U ≤ ub}\ \tfrac12 U^\top P_{uu} U + q_u^\top U + \sum_r φ_r(G_r U),
    \qquad φ_r(t) = w_r \max(0, l_r − t, t − u_r),

whose Hessian ``P_uu ≻ 0`` is the same on every piece. A *working set* says, for every
input, whether it is free or fixed at a bound, and, for every row, on which linear piece of
``φ_r`` its ``t_r`` lies or at which breakpoint (kink) it is held. For a working set the
optimum is one small equality-constrained QP (range-space solve with the Cholesky factor of
the free block of ``P_uu``); a point that is primal feasible (free inputs inside their
bounds, every row on its piece) and dual feasible (bound multipliers of the right sign, kink
multipliers inside the subdifferential ``[slope_left, slope_right]``) is optimal. Otherwise
the worst violation is repaired (primal first: fix the input / hold the row at the crossed
breakpoint; then dual: free the input / move the row to the piece its multiplier points to)
and the solve repeated. The working set of the previous solve is the guess, so most solves
take one iteration. The multipliers are mapped back to the QP's ``y`` (the dual convention
of :mod:`lqmpc.mpc.qp`), and the point is verified with the same KKT check as
:class:`lqmpc.LinearMPC` (:func:`lqmpc.kernels.kkt.kkt_ranges`); a dependent working set or
too many repairs is a failure status, never a wrong answer.

:func:`as_core` (the two phases on given breakpoints and slopes) is shared with the solver
of the general condensed QP (:mod:`lqmpc.kernels.activeset_general`: hard and soft
polytopic rows, terminal equalities, rate bounds), whose rows are mapped onto the same
piecewise problem.
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit

__all__ = [
    "AS_OPTIMAL",
    "AS_MAX_ITER",
    "AS_SINGULAR",
    "as_workspace",
    "as_solve_ws",
    "as_core",
    "fix_inputs",
    "row_ends",
    "solve_condensed_qp",
    "default_pos",
]

#: Active-set solver statuses.
AS_OPTIMAL, AS_MAX_ITER, AS_SINGULAR = 0, 1, 2

@njit
def _chol(A, idx, n, L, tau=0.0):  # pragma: no cover - compiled
    """Lower Cholesky factor of ``A[idx][:, idx] + τI`` (first ``n`` of ``idx``) into ``L``.

    ``τ = 0`` adds an exact zero to the diagonal (the same factor, bit for bit).
    """
    for j in range(n):
        acc = A[idx[j], idx[j]] + tau
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not acc > 0.0:
            return False
        d = np.sqrt(acc)
        L[j, j] = d
        for i in range(j + 1, n):
            acc = A[idx[i], idx[j]]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / d
    return True

@njit
def _fwd(L, n, b):  # pragma: no cover - compiled
    """``b ← L⁻¹ b``."""
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * b[k]
        b[i] = acc / L[i, i]

@njit
def _bwd(L, n, b):  # pragma: no cover - compiled
    """``b ← L⁻ᵀ b``."""
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for k in range(i + 1, n):
            acc -= L[k, i] * b[k]
        b[i] = acc / L[i, i]

# ------------------------------------------------------------------ the QP solver

@njit
def _row_breaks(rl, rh, w, bp, sl):  # pragma: no cover - compiled
    """Breakpoints ``bp`` and slopes ``sl`` of ``φ(t) = w max(0, rl − t, t − rh)``."""
    lf = rl > -np.inf
    hf = rh < np.inf
    if lf and hf:
        if rl < rh:
            bp[0], bp[1] = rl, rh
            sl[0], sl[1], sl[2] = -w, 0.0, w
            return 2
        bp[0] = 0.5 * (rl + rh)  # crossed bounds: a V with its kink in the middle
        sl[0], sl[1] = -w, w
        return 1
    if lf:
        bp[0] = rl
        sl[0], sl[1] = -w, 0.0
        return 1
    if hf:
        bp[0] = rh
        sl[0], sl[1] = 0.0, w
        return 1
    sl[0] = 0.0
    return 0

@njit
def _piece_of(t, bp, nbp):  # pragma: no cover - compiled
    j = 0
    while j < nbp and t > bp[j]:
        j += 1
    return 2 * j

@njit
def _eqp(P, C, cend, q, lo, hi, Nu, ns, fx, pos, bp, sl, nbp, U, nu_x, lam, free, kin, g, L,
         Y, S, Ls, sidx, rhs, tmp, v, lfree):  # pragma: no cover - compiled
    """Minimiser ``U`` of the working set's equality-constrained QP, its multipliers.

    Fixed inputs sit at their bound, kink rows at their breakpoint, the other rows add
    their piece's slope to the linear term. ``nu_x``: multipliers of the fixed inputs;
    ``lam``: total slopes of the kink rows. False if the working set is dependent.

    ``cend[r]``: row ``r``'s inputs ``C[r, cend[r]:Nu]`` are zero (sums skip them: exact,
    adding ``±0`` changes no sum). ``lfree``: ``lfree[0]`` is the number of free inputs
    whose Cholesky factor ``L`` holds (``-1``: none), ``lfree[1:]`` their indices; the
    factor is reused when the free set is the same (same numbers, no refactorisation).
    """
    nf = 0
    for i in range(Nu):
        U[i] = 0.0
        if fx[i] == 0:
            free[nf] = i
            nf += 1
        else:
            U[i] = lo[i] if fx[i] < 0 else hi[i]
    nk = 0
    for i in range(Nu):
        g[i] = q[i]
    for r in range(ns):
        lam[r] = 0.0
        ce = cend[r]
        if pos[r] % 2 == 1:
            moved = False
            for a in range(nf):
                if C[r, free[a]] != 0.0:
                    moved = True
                    break
            if not moved:
                # no free input moves this row: its t is fixed, so is its piece
                t = 0.0
                for i in range(ce):
                    t += C[r, i] * U[i]
                pos[r] = _piece_of(t, bp[r], nbp[r])
        if pos[r] % 2 == 1:
            kin[nk] = r
            nk += 1
        else:
            s_r = sl[r, pos[r] // 2]
            if s_r != 0.0:
                for i in range(ce):
                    g[i] += s_r * C[r, i]
    if nk > nf:
        return False, nk
    same = lfree[0] == nf
    if same:
        for a in range(nf):
            if lfree[1 + a] != free[a]:
                same = False
                break
    if not same:
        lfree[0] = -1
        if not _chol(P, free, nf, L):
            return False, nk
        lfree[0] = nf
        for a in range(nf):
            lfree[1 + a] = free[a]
    # U0 = −P_FF⁻¹ (g_F + P_FX c_X)
    for a in range(nf):
        i = free[a]
        acc = g[i]
        for j in range(Nu):
            if fx[j] != 0:
                acc += P[i, j] * U[j]
        tmp[a] = -acc
    _fwd(L, nf, tmp)
    _bwd(L, nf, tmp)
    if nk:
        smax = 0.0
        for c in range(nk):
            r = kin[c]
            for a in range(nf):
                Y[a, c] = C[r, free[a]]
            col = Y[:, c]
            _fwd(L, nf, col)
            acc = 0.0
            for a in range(nf):
                acc += C[r, free[a]] * tmp[a]
            target = bp[r, (pos[r] - 1) // 2]
            for j in range(Nu):
                if fx[j] != 0:
                    target -= C[r, j] * U[j]
            rhs[c] = acc - target
        for c in range(nk):
            for d in range(c + 1):
                acc = 0.0
                for a in range(nf):
                    acc += Y[a, c] * Y[a, d]
                S[c, d] = acc
                S[d, c] = acc
            smax = max(smax, S[c, c])
        if not _chol(S, sidx, nk, Ls):
            return False, nk
        for c in range(nk):
            if not Ls[c, c] * Ls[c, c] > 1e-13 * smax:
                return False, nk
        _fwd(Ls, nk, rhs)
        _bwd(Ls, nk, rhs)
        for a in range(nf):
            acc = 0.0
            for c in range(nk):
                acc += Y[a, c] * rhs[c]
            v[a] = acc
        _bwd(L, nf, v)
        for a in range(nf):
            U[free[a]] = tmp[a] - v[a]
        for c in range(nk):
            lam[kin[c]] = rhs[c]
    else:
        for a in range(nf):
            U[free[a]] = tmp[a]
    for j in range(Nu):
        nu_x[j] = 0.0
        if fx[j] != 0:
            acc = g[j]
            for i in range(Nu):
                acc += P[j, i] * U[i]
            for c in range(nk):
                acc += C[kin[c], j] * rhs[c]
            nu_x[j] = -acc
    return True, nk

@njit
def _dual_worst(Nu, ns, fx, pos, sl, lo, hi, nu_x, lam, dtol):  # pragma: no cover
    """Worst wrong-signed multiplier: ``(violation, kind, index)``, kind 0 if none."""
    worst, kind, which = 0.0, 0, -1
    for j in range(Nu):
        if fx[j] == 0 or lo[j] == hi[j]:
            continue
        vd = nu_x[j] if fx[j] < 0 else -nu_x[j]
        if vd > dtol and vd > worst:
            worst, kind, which = vd, 5, j
    for r in range(ns):
        if pos[r] % 2 == 0:
            continue
        j = (pos[r] - 1) // 2
        v_lo = sl[r, j] - lam[r]
        v_hi = lam[r] - sl[r, j + 1]
        if v_lo > dtol and v_lo > worst:
            worst, kind, which = v_lo, 6, r
        if v_hi > dtol and v_hi > worst:
            worst, kind, which = v_hi, 7, r
    return worst, kind, which

@njit
def _primal_worst(C, cend, lo, hi, Nu, ns, fx, pos, bp, nbp, U):  # pragma: no cover
    """Worst primal violation of the working set's point: ``(violation, kind, index)``."""
    umax = 0.0
    for i in range(Nu):
        umax = max(umax, abs(U[i]))
    worst, kind, which = 0.0, 0, -1
    for i in range(Nu):
        if fx[i] != 0:
            continue
        v_lo = (lo[i] - U[i]) / (1.0 + umax)
        v_hi = (U[i] - hi[i]) / (1.0 + umax)
        if v_lo > 1e-9 and v_lo > worst:
            worst, kind, which = v_lo, 1, i
        if v_hi > 1e-9 and v_hi > worst:
            worst, kind, which = v_hi, 2, i
    for r in range(ns):
        if pos[r] % 2 == 1 or nbp[r] == 0:
            continue
        t = 0.0
        for i in range(cend[r]):
            t += C[r, i] * U[i]
        j = pos[r] // 2
        sc = 1.0 + abs(t)
        if j > 0:
            v_lo = (bp[r, j - 1] - t) / sc
            if v_lo > 1e-9 and v_lo > worst:
                worst, kind, which = v_lo, 3, r
        if j < nbp[r]:
            v_hi = (t - bp[r, j]) / sc
            if v_hi > 1e-9 and v_hi > worst:
                worst, kind, which = v_hi, 4, r
    return worst, kind, which

@njit
def fix_inputs(q, lo, hi, Nu, fx):  # pragma: no cover - compiled
    """Fix the inputs with ``lo == hi``, free a guess at an infinite bound; ``max |q_u|``."""
    qmax = 0.0
    for i in range(Nu):
        qmax = max(qmax, abs(q[i]))
        if lo[i] == hi[i]:
            fx[i] = -1
        elif fx[i] < 0 and not lo[i] > -np.inf:
            fx[i] = 0
        elif fx[i] > 0 and not hi[i] < np.inf:
            fx[i] = 0
    return qmax

@njit
def as_core(P, C, cend, q, lo, hi, Nu, ns, fx, pos, max_iter, n_repair, dtol,
            ws):  # pragma: no cover - compiled
    """Run the two phases of :func:`as_solve_ws` on the rows' pieces already in ``ws``.

    ``ws[0:3]`` (breakpoints, slopes, their numbers) describe every row's ``φ_r``; the
    inputs' bounds are ``lo[:Nu]``/``hi[:Nu]``; ``dtol``: the dual tolerance. On
    :data:`AS_OPTIMAL` the optimal ``U``, ``nu_x`` and ``lam`` are ``ws[4]``, ``ws[6]``,
    ``ws[7]``. Returns ``(status, iterations)``.
    """
    (bp, sl, nbp, g, U, Ucur, nu_x, lam, free, kin, L, Y, S, Ls, sidx, rhs, tmp, v,
     lfree) = ws
    # ---- phase 1: the guessed working set, repaired a few times (worst violation first)
    it = 0
    feasible = False
    ok = False
    while it < n_repair:
        it += 1
        ok, _ = _eqp(P, C, cend, q, lo, hi, Nu, ns, fx, pos, bp, sl, nbp, U, nu_x, lam, free,
                     kin, g, L, Y, S, Ls, sidx, rhs, tmp, v, lfree)
        if not ok:
            break
        worst, kind, which = _primal_worst(C, cend, lo, hi, Nu, ns, fx, pos, bp, nbp, U)
        if kind == 0:
            worst, kind, which = _dual_worst(Nu, ns, fx, pos, sl, lo, hi, nu_x, lam,
                                             dtol)
            if kind == 0:
                feasible = True
                break
        if kind == 1:
            fx[which] = -1
        elif kind == 2:
            fx[which] = 1
        elif kind == 3 or kind == 6:
            pos[which] -= 1
        elif kind == 4 or kind == 7:
            pos[which] += 1
        else:
            fx[which] = 0
    if not feasible:
        # ---- phase 2 start: project onto the box, rows on the pieces they lie on
        for i in range(Nu):
            ui = U[i] if ok else 0.0
            if not np.isfinite(ui):
                ui = 0.0
            if lo[i] == hi[i] or ui <= lo[i]:
                ui = lo[i]
                fx[i] = -1
            elif ui >= hi[i]:
                ui = hi[i]
                fx[i] = 1
            else:
                fx[i] = 0
            U[i] = ui
        for r in range(ns):
            t = 0.0
            for i in range(cend[r]):
                t += C[r, i] * U[i]
            pos[r] = _piece_of(t, bp[r], nbp[r])
        for i in range(Nu):
            Ucur[i] = U[i]
    else:
        for i in range(Nu):
            Ucur[i] = U[i]
    at_minimiser = feasible
    converged = feasible
    while not converged and it < max_iter:
        if at_minimiser:
            worst, kind, which = _dual_worst(Nu, ns, fx, pos, sl, lo, hi, nu_x, lam, dtol)
            if kind == 0:
                converged = True
                break
            if kind == 5:
                fx[which] = 0
            elif kind == 6:
                pos[which] -= 1  # to the piece left of the kink
            else:
                pos[which] += 1
        it += 1
        ok, _ = _eqp(P, C, cend, q, lo, hi, Nu, ns, fx, pos, bp, sl, nbp, U, nu_x, lam, free,
                     kin, g, L, Y, S, Ls, sidx, rhs, tmp, v, lfree)
        if not ok:
            return AS_SINGULAR, it
        # step from the feasible Ucur towards U; the first blocking constraint stops it
        alpha = 1.0
        bkind = 0
        bwhich = -1
        for i in range(Nu):
            if fx[i] != 0:
                continue
            p = U[i] - Ucur[i]
            if p < 0.0 and lo[i] > -np.inf:
                al = max(0.0, (lo[i] - Ucur[i]) / p)
                if al < alpha:
                    alpha, bkind, bwhich = al, 1, i
            elif p > 0.0 and hi[i] < np.inf:
                al = max(0.0, (hi[i] - Ucur[i]) / p)
                if al < alpha:
                    alpha, bkind, bwhich = al, 2, i
        for r in range(ns):
            if pos[r] % 2 == 1 or nbp[r] == 0:
                continue
            t = 0.0
            dt = 0.0
            gn = 0.0
            for i in range(cend[r]):
                t += C[r, i] * Ucur[i]
                dt += C[r, i] * (U[i] - Ucur[i])
                if fx[i] == 0:
                    gn += abs(C[r, i]) * abs(U[i] - Ucur[i])
            if abs(dt) <= 1e-12 * gn:  # numerically parallel to the step: not blocking
                continue
            j = pos[r] // 2
            if dt < 0.0 and j > 0:
                al = max(0.0, (bp[r, j - 1] - t) / dt)
                if al < alpha:
                    alpha, bkind, bwhich = al, 3, r
            elif dt > 0.0 and j < nbp[r]:
                al = max(0.0, (bp[r, j] - t) / dt)
                if al < alpha:
                    alpha, bkind, bwhich = al, 4, r
        if bkind == 0:
            for i in range(Nu):
                Ucur[i] = U[i]
            at_minimiser = True
            continue
        for i in range(Nu):
            Ucur[i] += alpha * (U[i] - Ucur[i])
        at_minimiser = False
        if bkind == 1:
            fx[bwhich] = -1
            Ucur[bwhich] = lo[bwhich]
        elif bkind == 2:
            fx[bwhich] = 1
            Ucur[bwhich] = hi[bwhich]
        elif bkind == 3:
            pos[bwhich] -= 1
        else:
            pos[bwhich] += 1
    if not converged:
        return AS_MAX_ITER, it
    return AS_OPTIMAL, it

@njit
def as_workspace(Nu, ns):  # pragma: no cover - compiled
    """Work arrays of :func:`as_solve_ws` (allocated once, reused by every solve)."""
    lfree = np.empty(Nu + 1, np.int64)
    lfree[0] = -1
    return (np.zeros((ns, 2)), np.zeros((ns, 3)), np.zeros(ns, np.int64), np.zeros(Nu),
            np.zeros(Nu), np.zeros(Nu), np.zeros(Nu), np.zeros(ns),
            np.zeros(Nu, np.int64), np.zeros(ns, np.int64), np.zeros((Nu, Nu)),
            np.zeros((Nu, ns)), np.zeros((ns, ns)), np.zeros((ns, ns)), np.arange(ns),
            np.zeros(ns), np.zeros(Nu), np.zeros(Nu), lfree)

@njit
def row_ends(C, Nu, ns, cend):  # pragma: no cover - compiled
    """``cend[r]``: one past the last nonzero input coefficient of row ``r`` of ``C``."""
    for r in range(ns):
        e = 0
        for i in range(Nu):
            if C[r, i] != 0.0:
                e = i + 1
        cend[r] = e

@njit
def _as_solve(P, C, q, lo, hi, Nu, ns, fx, pos, max_iter, z, y, n_repair=4):  # pragma: no cover
    """:func:`as_solve_ws` with its own work arrays (tests, diagnostics)."""
    cend = np.empty(ns, np.int64)
    row_ends(C, Nu, ns, cend)
    return as_solve_ws(P, C, cend, q, lo, hi, Nu, ns, fx, pos, max_iter, z, y, n_repair,
                        as_workspace(Nu, ns))

@njit
def as_solve_ws(P, C, cend, q, lo, hi, Nu, ns, fx, pos, max_iter, z, y, n_repair,
                 ws):  # pragma: no cover - compiled
    """Warm-started active-set solve of the condensed QP (see the module docstring).

    ``fx[i]`` (−1 lower, 0 free, +1 upper) and ``pos[r]`` (even ``2j``: on piece ``j``;
    odd ``2j+1``: held at breakpoint ``j``) are the working-set guess on entry and the
    optimal working set on exit. The guess is tried first (one small KKT solve); if its
    point is not optimal, a primal active-set method (feasible iterates, blocking
    constraints added, wrong-signed multipliers dropped) starts from its projection.
    Fills ``z`` and ``y``; returns ``(status, iterations)``.

    ``cend``: see :func:`row_ends`; ``ws``: :func:`as_workspace` (its cached Cholesky
    factor must be invalidated, ``ws[-1][0] = -1``, whenever ``P`` changes).
    """
    bp, sl, nbp = ws[0], ws[1], ws[2]
    U, nu_x, lam = ws[4], ws[6], ws[7]
    n = Nu + ns
    wmax = 0.0
    for r in range(ns):
        w = q[Nu + r]
        wmax = max(wmax, w)
        k = _row_breaks(lo[n + r], hi[n + ns + r], w, bp[r], sl[r])
        nbp[r] = k
        if pos[r] > 2 * k or pos[r] < 0:
            pos[r] = 2 * k if k < 2 else 2
    qmax = fix_inputs(q, lo, hi, Nu, fx)
    dtol = 1e-9 * (1.0 + max(qmax, wmax))
    st, it = as_core(P, C, cend, q, lo, hi, Nu, ns, fx, pos, max_iter, n_repair, dtol, ws)
    if st != AS_OPTIMAL:
        return st, it
    # ---- optimal: z = [U, σ], y in the QP's convention
    for i in range(Nu):
        z[i] = U[i]
        y[i] = nu_x[i]
    for r in range(ns):
        t = 0.0
        for i in range(cend[r]):
            t += C[r, i] * U[i]
        rl = lo[n + r]
        rh = hi[n + ns + r]
        z[Nu + r] = max(0.0, rl - t, t - rh)
        w = q[Nu + r]
        if pos[r] % 2 == 1:
            sg = lam[r]
        else:
            sg = sl[r, pos[r] // 2] if nbp[r] > 0 else 0.0
        if nbp[r] == 1 and rl > -np.inf and rh < np.inf:  # crossed bounds
            y[n + r] = 0.5 * (sg - w)
            y[n + ns + r] = 0.5 * (w + sg)
            y[Nu + r] = 0.0
        elif sg <= 0.0:
            y[n + r] = sg
            y[n + ns + r] = 0.0
            y[Nu + r] = -w - sg
        else:
            y[n + r] = 0.0
            y[n + ns + r] = sg
            y[Nu + r] = -w + sg
    return AS_OPTIMAL, it

def solve_condensed_qp(P, C, q, lo, hi, n_u, n_sigma, fx=None, pos=None, max_iter=None,
                       n_repair=4):
    """Solve one condensed QP with the active-set solver (tests, diagnostics).

    Parameters
    ----------
    P, C, q, lo, hi : ndarray
        The QP of :class:`lqmpc.mpc.condensed.CondensedBuilder` in the form of ``QPData``/
        ``QPVectors`` (``lo``/``hi``: simple bounds first, then the general rows).
    n_u, n_sigma : int
        Numbers of inputs ``N·nu`` and slacks.
    fx, pos : ndarray of int64, optional
        Working-set guess (updated in place to the final working set).
    max_iter : int, optional
        Most iterations (default ``3(n_u + n_sigma) + 10``).

    Returns
    -------
    status : int
        :data:`AS_OPTIMAL`, :data:`AS_MAX_ITER` or :data:`AS_SINGULAR`.
    iterations : int
    z, y : ndarray
        Primal point and multipliers (meaningful when optimal).
    """
    fx = np.zeros(n_u, np.int64) if fx is None else fx
    pos = default_pos(lo, hi, n_u, n_sigma) if pos is None else pos
    z = np.zeros(n_u + n_sigma)
    y = np.zeros(n_u + 3 * n_sigma)
    mi = 3 * (n_u + n_sigma) + 10 if max_iter is None else int(max_iter)
    st, it = _as_solve(np.ascontiguousarray(P), np.ascontiguousarray(C), q, lo, hi,
                       n_u, n_sigma, fx, pos, mi, z, y, n_repair)
    return int(st), int(it), z, y

def default_pos(lo, hi, n_u, n_sigma):
    """Cold working-set guess of the rows: every row on the piece where ``φ_r`` is flat."""
    n = n_u + n_sigma
    pos = np.zeros(n_sigma, np.int64)
    for r in range(n_sigma):
        lf = lo[n + r] > -np.inf
        hf = hi[n + n_sigma + r] < np.inf
        pos[r] = 2 if (lf and (hf and lo[n + r] < hi[n + n_sigma + r] or not hf)) else 0
    return pos


if not HAVE_NUMBA:  # pragma: no cover - exercised only without numba
    solve_condensed_qp = None  # type: ignore[assignment]  # noqa: F811
