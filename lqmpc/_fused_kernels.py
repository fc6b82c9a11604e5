r"""Compiled kernels of the fused learning loop: an active-set QP solver and the loop itself.

Only with numba (``HAVE_NUMBA``); without it this module imports but defines no kernel, and
:mod:`lqmpc.learning._fused` refuses ``backend="compiled"`` with a clear message.

The active-set solver
---------------------
The condensed QP of :class:`lqmpc.qp.CondensedBuilder` (no prestabilisation, no quadratic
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
of :mod:`lqmpc.qp`), and the point is verified with the same KKT check as
:class:`lqmpc.LinearMPC` (``_kkt_dense_nb``); a dependent working set or too many repairs is
a failure status, never a wrong answer.

Work arrays
-----------
The loop allocates its arrays once per block: the condensing writes into
:func:`_cond_workspace` (:func:`_condense_into`, bitwise the QP of
``_kernels._assemble_condensed_nb``: the same sums in the same order, less the terms the
block-triangular structure makes exactly zero), each of the Qθ and Vθ solves has its own
:func:`_as_workspace`, whose Cholesky factor of the free block of ``P_uu`` is reused while
the free set stays the same (the Vθ one starts from the factor of the condition check), and
:func:`_kkt_fused` is ``_kkt_dense_nb`` for this QP's sparsity (again the same numbers).
"""


from __future__ import annotations

import numpy as np

from ._kernels import HAVE_NUMBA

__all__ = [
    "HAVE_NUMBA",
    "AS_OPTIMAL",
    "AS_MAX_ITER",
    "AS_SINGULAR",
    "RUN_DONE",
    "RUN_PYTHON_STEP",
    "solve_condensed_qp",
    "fused_q_learning",
]

#: Active-set solver statuses.
AS_OPTIMAL, AS_MAX_ITER, AS_SINGULAR = 0, 1, 2
#: Fused-loop exit codes: all steps taken / the next step must be taken by the Python path.
RUN_DONE, RUN_PYTHON_STEP = 0, 1

solve_condensed_qp = None
fused_q_learning = None

if HAVE_NUMBA:  # pragma: no branch - numba is a runtime dependency
    import numba

    from ._kernels import (
        _chol_cond_nb,
        _kkt_dense_nb,  # noqa: F401 - the reference check of the solver tests
        _kkt_score_nb,
        _stage0_nb,
        grad_condensed,
    )

    _nj = numba.njit(cache=True, nogil=True)

    # ------------------------------------------------------------------ linear algebra

    @_nj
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

    @_nj
    def _fwd(L, n, b):  # pragma: no cover - compiled
        """``b ← L⁻¹ b``."""
        for i in range(n):
            acc = b[i]
            for k in range(i):
                acc -= L[i, k] * b[k]
            b[i] = acc / L[i, i]

    @_nj
    def _bwd(L, n, b):  # pragma: no cover - compiled
        """``b ← L⁻ᵀ b``."""
        for i in range(n - 1, -1, -1):
            acc = b[i]
            for k in range(i + 1, n):
                acc -= L[k, i] * b[k]
            b[i] = acc / L[i, i]

    # ------------------------------------------------------------------ the QP solver

    @_nj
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

    @_nj
    def _piece_of(t, bp, nbp):  # pragma: no cover - compiled
        j = 0
        while j < nbp and t > bp[j]:
            j += 1
        return 2 * j

    @_nj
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

    @_nj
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

    @_nj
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

    @_nj
    def _as_workspace(Nu, ns):  # pragma: no cover - compiled
        """Work arrays of :func:`_as_solve_ws` (allocated once, reused by every solve)."""
        lfree = np.empty(Nu + 1, np.int64)
        lfree[0] = -1
        return (np.zeros((ns, 2)), np.zeros((ns, 3)), np.zeros(ns, np.int64), np.zeros(Nu),
                np.zeros(Nu), np.zeros(Nu), np.zeros(Nu), np.zeros(ns),
                np.zeros(Nu, np.int64), np.zeros(ns, np.int64), np.zeros((Nu, Nu)),
                np.zeros((Nu, ns)), np.zeros((ns, ns)), np.zeros((ns, ns)), np.arange(ns),
                np.zeros(ns), np.zeros(Nu), np.zeros(Nu), lfree)

    @_nj
    def _row_ends(C, Nu, ns, cend):  # pragma: no cover - compiled
        """``cend[r]``: one past the last nonzero input coefficient of row ``r`` of ``C``."""
        for r in range(ns):
            e = 0
            for i in range(Nu):
                if C[r, i] != 0.0:
                    e = i + 1
            cend[r] = e

    @_nj
    def _as_solve(P, C, q, lo, hi, Nu, ns, fx, pos, max_iter, z, y, n_repair=4):  # pragma: no cover
        """:func:`_as_solve_ws` with its own work arrays (tests, diagnostics)."""
        cend = np.empty(ns, np.int64)
        _row_ends(C, Nu, ns, cend)
        return _as_solve_ws(P, C, cend, q, lo, hi, Nu, ns, fx, pos, max_iter, z, y, n_repair,
                            _as_workspace(Nu, ns))

    @_nj
    def _as_solve_ws(P, C, cend, q, lo, hi, Nu, ns, fx, pos, max_iter, z, y, n_repair,
                     ws):  # pragma: no cover - compiled
        """Warm-started active-set solve of the condensed QP (see the module docstring).

        ``fx[i]`` (−1 lower, 0 free, +1 upper) and ``pos[r]`` (even ``2j``: on piece ``j``;
        odd ``2j+1``: held at breakpoint ``j``) are the working-set guess on entry and the
        optimal working set on exit. The guess is tried first (one small KKT solve); if its
        point is not optimal, a primal active-set method (feasible iterates, blocking
        constraints added, wrong-signed multipliers dropped) starts from its projection.
        Fills ``z`` and ``y``; returns ``(status, iterations)``.

        ``cend``: see :func:`_row_ends`; ``ws``: :func:`_as_workspace` (its cached Cholesky
        factor must be invalidated, ``ws[-1][0] = -1``, whenever ``P`` changes).
        """
        (bp, sl, nbp, g, U, Ucur, nu_x, lam, free, kin, L, Y, S, Ls, sidx, rhs, tmp, v,
         lfree) = ws
        n = Nu + ns
        wmax = 0.0
        for r in range(ns):
            w = q[Nu + r]
            wmax = max(wmax, w)
            k = _row_breaks(lo[n + r], hi[n + ns + r], w, bp[r], sl[r])
            nbp[r] = k
            if pos[r] > 2 * k or pos[r] < 0:
                pos[r] = 2 * k if k < 2 else 2
        qmax = 0.0
        for i in range(Nu):
            qmax = max(qmax, abs(q[i]))
            if lo[i] == hi[i]:
                fx[i] = -1
            elif fx[i] < 0 and not lo[i] > -np.inf:
                fx[i] = 0
            elif fx[i] > 0 and not hi[i] < np.inf:
                fx[i] = 0
        dtol = 1e-9 * (1.0 + max(qmax, wmax))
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
            The QP of :class:`lqmpc.qp.CondensedBuilder` in the form of ``QPData``/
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

    # ------------------------------------------------------------------ per-θ work, in place

    @_nj
    def _cond_workspace(nx, nu, N, ns):  # pragma: no cover - compiled
        """Work arrays of :func:`_condense_into` (zero where the structure keeps them zero)."""
        Nx, Nu = N * nx, N * nu
        n = Nu + ns
        m = 2 * ns
        return (np.zeros((N + 1, nx, nx)), np.zeros((N, nx, nu)), np.zeros((Nx, Nx)),
                np.zeros((Nx, Nu)), np.zeros((Nx, nx)), np.zeros(Nx), np.zeros((N, nx, nx)),
                np.zeros(Nx), np.zeros((Nx, Nu)), np.zeros((Nu, Nu)), np.zeros((Nu, Nu)),
                np.zeros(Nx), np.zeros(Nx), np.zeros(Nu), np.zeros((Nu, nx)), np.zeros(nx),
                np.zeros((nx, nx)), np.zeros((n, n)), np.zeros((n, nx)), np.zeros(n),
                np.zeros((m, n)), np.zeros(ns, np.int64), np.zeros((n + m, nx)),
                np.zeros(n + m), np.zeros(n + m), np.zeros(n + m, np.bool_),
                np.zeros(n + m, np.bool_), np.zeros(nx), np.zeros((nx, nx)))

    @_nj
    def _condense_into(A, B, b, H_l, h_l, f, H_Vf, h_Vf, g, df, x_lb, dx_lb, x_ub, dx_ub,
                       rows_x, row_state, w_lin, w_quad, lb_t, ub_t, h_lam, H_lam, consts, ws,
                       Lc):  # pragma: no cover - compiled
        """``_kernels._assemble_condensed_nb`` into the work arrays ``ws``: same numbers.

        Every sum is the one of ``_condense_nb``/``_assemble_condensed_nb`` in the same order,
        with the terms the block-triangular structure makes exactly zero left out (adding
        ``±0`` to a finite sum changes nothing), so the QP is bitwise the same. ``Lc``
        receives the Cholesky factor of ``Puu`` (that kernel's condition check). Returns
        ``(c0, cond)``; the arrays are in ``ws`` (see :func:`_cond_workspace`) and ``cend``
        (``ws[21]``) gives the rows' nonzero input ranges (:func:`_row_ends`).
        """
        (Apow, AkB, M, Gam, Phi, cvec, Qb, qx, QG, Puu, GS, Qc, wv, q_u, Qs_u, csx, Cssx, P,
         Qs, q0, C, cend, LS_all, lo0, hi0, eqV, eqQ, cs, Css_half) = ws
        N = df.size
        nx = B.shape[0]
        nu = B.shape[1]
        Nx = N * nx
        Nu = N * nu
        for i in range(nx):
            for j in range(nx):
                Apow[0, i, j] = 1.0 if i == j else 0.0
        for k in range(1, N + 1):
            for i in range(nx):
                for j in range(nx):
                    acc = 0.0
                    for mm in range(nx):
                        acc += A[i, mm] * Apow[k - 1, mm, j]
                    Apow[k, i, j] = acc
        for k in range(N):
            for i in range(nx):
                for j in range(nu):
                    acc = 0.0
                    for mm in range(nx):
                        acc += Apow[k, i, mm] * B[mm, j]
                    AkB[k, i, j] = acc
        # block Toeplitz, lower triangular (the blocks above the diagonal stay zero): the
        # first block column from the powers, every other one is the one before shifted
        for k in range(N):
            for i in range(nx):
                for j in range(nx):
                    M[k * nx + i, j] = Apow[k, i, j]
                for j in range(nu):
                    Gam[k * nx + i, j] = AkB[k, i, j]
        for t in range(nx, Nx):
            e = (t // nx + 1)
            for c in range(nx, e * nx):
                M[t, c] = M[t - nx, c - nx]
            for c in range(nu, e * nu):
                Gam[t, c] = Gam[t - nx, c - nu]
        for k in range(N):
            for i in range(nx):
                for j in range(nx):
                    Phi[k * nx + i, j] = Apow[k + 1, i, j]
        for i in range(nx):
            cvec[i] = b[i]
        for k in range(1, N):
            for i in range(nx):
                acc = b[i]
                for mm in range(nx):
                    acc += A[i, mm] * cvec[(k - 1) * nx + mm]
                cvec[k * nx + i] = acc
        for k in range(N - 1):
            for i in range(nx):
                for j in range(nx):
                    Qb[k, i, j] = g[k + 1] * H_l[i, j]
                qx[k * nx + i] = g[k + 1] * h_l[i] + df[k + 1] * f[i]
        for i in range(nx):
            for j in range(nx):
                Qb[N - 1, i, j] = g[N] * H_Vf[i, j]
            qx[(N - 1) * nx + i] = g[N] * h_Vf[i]
        # QG_k = Qb_k Gam_k: zero right of the inputs u_0..u_k
        for k in range(N):
            for i in range(nx):
                for c in range((k + 1) * nu):
                    acc = 0.0
                    for mm in range(nx):
                        acc += Qb[k, i, mm] * Gam[k * nx + mm, c]
                    QG[k * nx + i, c] = acc
        # Puu = Gamᵀ QG: the rows t of stages before u_c's contribute zero
        for r in range(Nu):
            for c in range(r, Nu):
                acc = 0.0
                for t in range((c // nu) * nx, Nx):
                    acc += Gam[t, r] * QG[t, c]
                Puu[r, c] = acc
        for k in range(1, N):
            for r in range(k * nu):  # Gam_{k-1}'s columns of u_k.. are zero
                for j in range(nu):
                    acc = 0.0
                    for mm in range(nx):
                        acc += Gam[(k - 1) * nx + mm, r] * H_l[mm, nx + j]
                    GS[r, k * nu + j] = g[k] * acc
        for r in range(Nu):
            for c in range(r, Nu):
                val = Puu[r, c] + GS[r, c] + GS[c, r]
                Puu[r, c] = val
                Puu[c, r] = val
        for k in range(N):
            for i in range(nu):
                for j in range(nu):
                    Puu[k * nu + i, k * nu + j] += g[k] * H_l[nx + i, nx + j]
        for k in range(N):
            for i in range(nx):
                acc = 0.0
                for mm in range(nx):
                    acc += Qb[k, i, mm] * cvec[k * nx + mm]
                Qc[k * nx + i] = acc
        for t in range(Nx):
            wv[t] = Qc[t] + qx[t]
        for c in range(Nu):
            acc = 0.0
            for t in range((c // nu) * nx, Nx):
                acc += Gam[t, c] * wv[t]
            q_u[c] = acc
        for k in range(N):
            for j in range(nu):
                q_u[k * nu + j] += g[k] * h_l[nx + j] + df[k] * f[nx + j]
        for k in range(1, N):
            for j in range(nu):
                acc = 0.0
                for mm in range(nx):
                    acc += H_l[mm, nx + j] * cvec[(k - 1) * nx + mm]
                q_u[k * nu + j] += g[k] * acc
        for c in range(Nu):
            for j in range(nx):
                acc = 0.0
                for t in range((c // nu) * nx, Nx):
                    acc += QG[t, c] * Phi[t, j]
                Qs_u[c, j] = acc
        for k in range(1, N):
            for jj in range(nu):
                for j in range(nx):
                    acc = 0.0
                    for mm in range(nx):
                        acc += H_l[mm, nx + jj] * Phi[(k - 1) * nx + mm, j]
                    Qs_u[k * nu + jj, j] += g[k] * acc
        for jj in range(nu):
            for j in range(nx):
                Qs_u[jj, j] += H_l[j, nx + jj]
        c0x = 0.0
        for t in range(Nx):
            c0x += 0.5 * cvec[t] * Qc[t] + qx[t] * cvec[t]
        for j in range(nx):
            acc = 0.0
            for t in range(Nx):
                acc += Phi[t, j] * wv[t]
            csx[j] = acc
        for i in range(nx):
            for j in range(nx):
                Cssx[i, j] = 0.0
        for k in range(N):
            for i in range(nx):
                for j in range(nx):
                    acc = 0.0
                    for mm in range(nx):
                        for l2 in range(nx):
                            acc += Phi[k * nx + mm, i] * Qb[k, mm, l2] * Phi[k * nx + l2, j]
                    Cssx[i, j] += acc
        # ---- the condensed QP (as _assemble_condensed_nb)
        ns = rows_x.size
        n = Nu + ns
        m = 2 * ns
        for i in range(Nu):
            for j in range(Nu):
                P[i, j] = Puu[i, j]
        if consts[4] != 0.0:
            for i in range(ns):
                P[Nu + i, Nu + i] = w_quad[i]
        for i in range(Nu):
            for j in range(nx):
                Qs[i, j] = Qs_u[i, j]
        for i in range(Nu):
            q0[i] = q_u[i]
        for i in range(ns):
            q0[Nu + i] = w_lin[i]
        for r in range(ns):
            t = rows_x[r]
            C[r, Nu + r] = 1.0
            C[ns + r, Nu + r] = -1.0
            e = 0
            for j in range(Nu):
                v = Gam[t, j]
                C[r, j] = v
                C[ns + r, j] = v
                if v != 0.0:
                    e = j + 1
            cend[r] = e
            st = row_state[r]
            lo0[n + r] = (x_lb[st] + dx_lb[st]) - cvec[t]
            lo0[n + ns + r] = -np.inf
            hi0[n + r] = np.inf
            hi0[n + ns + r] = (x_ub[st] + dx_ub[st]) - cvec[t]
            for j in range(nx):
                LS_all[n + r, j] = -Phi[t, j]
                LS_all[n + ns + r, j] = -Phi[t, j]
        for i in range(n):
            lo0[i] = lb_t[i]
            hi0[i] = ub_t[i]
        for i in range(n + m):
            eqV[i] = lo0[i] == hi0[i]
            eqQ[i] = eqV[i]
        for i in range(nu):
            eqQ[i] = True
        c0 = consts[0] + consts[1] + consts[2] * consts[5] + consts[6] * consts[3]
        c0 += c0x
        for i in range(nx):
            cs[i] = (h_lam[i] + h_l[i] + df[0] * f[i]) + csx[i]
            for j in range(nx):
                Css_half[i, j] = 0.5 * ((H_lam[i, j] + H_l[i, j]) + Cssx[i, j])
        cond = _chol_cond_nb(Puu, Nu, Lc)
        return c0, cond

    @_nj
    def _kkt_fused(P, C, cend, q, lo, hi, eq, z, y, Nu, ns, tol, work):  # pragma: no cover
        """``_kernels._kkt_dense_nb`` for the condensed QP's structure: the same numbers.

        ``P`` is zero outside its input block and its slack diagonal, row ``r`` of ``C`` is
        zero outside its inputs ``:cend[r mod ns]`` and its slack column; the exact zeros
        are left out of the sums (which change no sum), the order of the others is kept.
        The test itself is the shared ``_kernels._kkt_score_nb``. ``work``: a vector of
        length ``2 (Nu + ns) + 2 ns`` (stationarity, then the row values).
        """
        n = Nu + ns
        m = 2 * ns
        nb = n
        stat = work[:n]
        rowv = work[n:n + nb + m]
        quad = 0.0
        for i in range(n):
            acc = 0.0
            if i < Nu:
                for j in range(Nu):
                    acc += P[i, j] * z[j]
            else:
                acc += P[i, i] * z[i]
            quad += z[i] * (0.5 * acc + q[i])
            stat[i] = acc + q[i]
        for i in range(nb):
            stat[i] += y[i]
            rowv[i] = z[i]
        for r in range(m):
            rr = r % ns
            ce = cend[rr]
            sc = Nu + rr
            v = 0.0
            for j in range(ce):
                v += C[r, j] * z[j]
            v += C[r, sc] * z[sc]
            rowv[nb + r] = v
            yr = y[nb + r]
            if yr != 0.0:
                for j in range(ce):
                    stat[j] += C[r, j] * yr
                stat[sc] += C[r, sc] * yr
        res, nweak = _kkt_score_nb(z, y, q, lo, hi, eq, rowv, stat, nb, tol)
        return res, nweak, quad

    @_nj
    def _fields_into(full, offs, nx, nu, H_lam, h_lam, H_l, h_l, f, H_Vf, h_Vf, A, B, b, x_lb,
                     x_ub):  # pragma: no cover - compiled
        """Copy the θ fields of the canonical full flat vector into the given arrays."""
        nz = nx + nu
        for i in range(nx):
            h_lam[i] = full[offs[2] + i]
            h_Vf[i] = full[offs[9] + i]
            b[i] = full[offs[13] + i]
            x_lb[i] = full[offs[14] + i]
            x_ub[i] = full[offs[15] + i]
            for j in range(nx):
                H_lam[i, j] = full[offs[1] + i * nx + j]
                H_Vf[i, j] = full[offs[8] + i * nx + j]
                A[i, j] = full[offs[11] + i * nx + j]
            for j in range(nu):
                B[i, j] = full[offs[12] + i * nu + j]
        for i in range(nz):
            h_l[i] = full[offs[5] + i]
            f[i] = full[offs[7] + i]
            for j in range(nz):
                H_l[i, j] = full[offs[4] + i * nz + j]

    # ------------------------------------------------------------------ the fused loop

    @_nj
    def _solve_mpc(P, C, cend, q0, Qs, LS_all, lo0, hi0, eq, c0, cs, Css_half, s, a, is_q, Nu, ns,
                   nu, fx, pos, tol, z, y, q, lo, hi, stat, ws):  # pragma: no cover - compiled
        """Vθ(s) or Qθ(s, a) of the assembled QP: ``(ok, quad + const, n_weak, iterations)``.

        ``q``, ``lo``, ``hi``, ``stat``: work vectors (``stat`` of length ``2n + 2 ns``, see
        :func:`_kkt_fused`); ``ws``: :func:`_as_workspace`.
        """
        n = Nu + ns
        ntot = n + 2 * ns
        nx = s.size
        for i in range(n):
            acc = q0[i]
            for j in range(nx):
                acc += Qs[i, j] * s[j]
            q[i] = acc
        for i in range(ntot):
            sh = 0.0
            for j in range(nx):
                sh += LS_all[i, j] * s[j]
            lo[i] = lo0[i] + sh
            hi[i] = hi0[i] + sh
        if is_q:
            for i in range(nu):
                lo[i] = a[i]
                hi[i] = a[i]
        const = c0
        for i in range(nx):
            acc = cs[i]
            for j in range(nx):
                acc += Css_half[i, j] * s[j]
            const += s[i] * acc
        st, it = _as_solve_ws(P, C, cend, q, lo, hi, Nu, ns, fx, pos, 3 * n + 10, z, y, 4, ws)
        if st != AS_OPTIMAL:
            return False, np.nan, 0, it
        res, nweak, quad = _kkt_fused(P, C, cend, q, lo, hi, eq, z, y, Nu, ns, tol, stat)
        if not res <= 100.0 * tol:
            return False, np.nan, 0, it
        return True, quad + const, nweak, it

    @_nj
    def _reg_chol(H, beta, growth, L):  # pragma: no cover - compiled
        """:func:`lqmpc.learning.rules.regularised_cholesky` (same shift sequence).

        Only the lower triangle of ``L`` is written (and read by :func:`_fwd`/:func:`_bwd`).
        """
        n = H.shape[0]
        idx = np.arange(n)
        dmin = np.inf
        for i in range(n):
            dmin = min(dmin, H[i, i])
        tau = 0.0 if dmin > 0 else -dmin + beta
        for _ in range(1000):
            if _chol(H, idx, n, L, tau):
                return True, tau
            tau = max(growth * tau, beta)
        return False, tau

    @_nj
    def _fused(K, iconf, fconf, s, act, vec, plan, rule_count, rule_shift, Hbar, fxV, posV,
               fxQ, posQ, counts, envA, envB, envQ, envR, envlb, envub, envw, envulb, envuub,
               noise, gpow, disc_f, x_lb_nom, x_ub_nom, rows_x, row_state, row_stage, w_lin,
               w_quad, lb_t, ub_t, consts_t, u_lb, u_ub, w_x0, w2_x0, fixed_full, src1,
               src2, offs, gidx, out_s, out_a, out_L, out_td, out_flags,
               out_theta):  # pragma: no cover - compiled
        nx, nu, Nu, ns, nl = iconf[0], iconf[1], iconf[3], iconf[4], iconf[5]
        constrain_x0, rule_kind, allow_sub = iconf[6], iconf[7], iconf[8]
        gamma, tol, lr, beta, averaging, growth, max_abs = (
            fconf[0], fconf[1], fconf[2], fconf[3], fconf[4], fconf[5], fconf[6])
        n = Nu + ns
        ntot = n + 2 * ns
        full = fixed_full.copy()
        consts = consts_t.copy()
        N = gpow.size - 1
        nz = nx + nu
        # work arrays, allocated once per block
        cws = _cond_workspace(nx, nu, N, ns)
        (_, _, M, Gam, Phi, cvec, _, _, _, _, _, _, _, _, _, _, _, P, Qs, q0, C, cend, LS_all,
         lo0, hi0, eqV, eqQ, cs, Css_half) = cws
        wsQ = _as_workspace(Nu, ns)
        wsV = _as_workspace(Nu, ns)
        LV = wsV[10]
        lfV = wsV[18]
        lfQ = wsQ[18]
        qw = np.empty(n)
        low = np.empty(ntot)
        hiw = np.empty(ntot)
        statw = np.empty(n + ntot)  # _kkt_fused's work vector
        H_lam = np.empty((nx, nx))
        h_lam = np.empty(nx)
        H_l = np.empty((nz, nz))
        h_l = np.empty(nz)
        f = np.empty(nz)
        H_Vf = np.empty((nx, nx))
        h_Vf = np.empty(nx)
        A = np.empty((nx, nx))
        B = np.empty((nx, nu))
        b = np.empty(nx)
        x_lb = np.empty(nx)
        x_ub = np.empty(nx)
        lo_x0 = np.empty(nx)
        hi_x0 = np.empty(nx)
        upd = np.empty(nl)
        H = np.empty((nl, nl))
        new_vec = np.empty(nl)
        c0 = 0.0
        zq = np.zeros(n)
        yq = np.zeros(ntot)
        zv = np.zeros(n)
        yv = np.zeros(ntot)
        gfull = np.empty(offs[16])
        g = np.empty(nl)
        a = np.empty(nu)
        s_next = np.empty(nx)
        Lr = np.zeros((nl, nl))
        Hb_new = np.zeros((nl, nl))
        shift = 0.0
        no_gain = np.zeros((0, nx))
        zeros_nx = np.zeros(nx)
        fq = fxQ.copy()
        pq = posQ.copy()
        fv = fxV.copy()
        pv = posV.copy()
        dirty = True
        for k in range(K):
            # ---- θ_k: fields and the condensed QP (once per θ)
            if dirty:
                for i in range(full.size):
                    if src1[i] >= 0:
                        full[i] = 0.5 * (vec[src1[i]] + vec[src2[i]])
                _fields_into(full, offs, nx, nu, H_lam, h_lam, H_l, h_l, f, H_Vf, h_Vf, A, B,
                             b, x_lb, x_ub)
                consts[0] = full[offs[0]]
                consts[1] = full[offs[3]]
                consts[2] = full[offs[6]]
                consts[3] = full[offs[10]]
                # Puu's Cholesky factor (the condition check) is the V solve's factor while
                # all inputs are free: the same numbers as _chol would compute
                lfV[0] = -1
                lfQ[0] = -1
                c0, cond = _condense_into(
                    A, B, b, H_l, h_l, f, H_Vf, h_Vf, gpow, disc_f, x_lb_nom, x_lb,
                    x_ub_nom, x_ub, rows_x, row_state, w_lin, w_quad, lb_t, ub_t, h_lam,
                    H_lam, consts, cws, LV)
                counts[6] += 1
                if not cond < 1e15:
                    return k, RUN_PYTHON_STEP  # Python raises DivergenceError
                lfV[0] = Nu
                for i in range(Nu):
                    lfV[1 + i] = i
                for i in range(nx):
                    lo_x0[i] = x_lb_nom[i] + x_lb[i]
                    hi_x0[i] = x_ub_nom[i] + x_ub[i]
                dirty = False
            # ---- plant step (LinearSystemEnv.step with a quadratic stage cost)
            for i in range(nu):
                a[i] = min(max(act[i], envulb[i]), envuub[i])
                if a[i] < u_lb[i] or a[i] > u_ub[i]:
                    return k, RUN_PYTHON_STEP  # Qθ infeasible: the Python path reports it
            L = 0.0
            for j in range(nx):
                acc = 0.0
                for i in range(nx):
                    acc += s[i] * envQ[i, j]
                L += acc * s[j]
            for j in range(nu):
                acc = 0.0
                for i in range(nu):
                    acc += a[i] * envR[i, j]
                L += acc * a[j]
            pen = 0.0
            for i in range(nx):
                pen += envw[i] * max(0.0, envlb[i] - s[i])
            for i in range(nx):
                pen += envw[nx + i] * max(0.0, s[i] - envub[i])
            L += pen
            for i in range(nx):
                acc = 0.0
                for j in range(nx):
                    acc += envA[i, j] * s[j]
                acc2 = 0.0
                for j in range(nu):
                    acc2 += envB[i, j] * a[j]
                s_next[i] = (acc + acc2) + noise[k, i]
            # ---- Qθ(s_k, a_k) warm-started from the last Vθ's working set, then Vθ(s_{k+1})
            for i in range(Nu):
                fq[i] = fv[i]
            for r in range(ns):
                pq[r] = pv[r]
            ok_q, quad_q, weak_q, it_q = _solve_mpc(
                P, C, cend, q0, Qs, LS_all, lo0, hi0, eqQ, c0, cs, Css_half, s, a, True, Nu,
                ns, nu, fq, pq, tol, zq, yq, qw, low, hiw, statw, wsQ)
            counts[4] += it_q
            if not ok_q:
                return k, RUN_PYTHON_STEP
            ok_v, quad_v, weak_v, it_v = _solve_mpc(
                P, C, cend, q0, Qs, LS_all, lo0, hi0, eqV, c0, cs, Css_half, s_next, a, False,
                Nu, ns, nu, fv, pv, tol, zv, yv, qw, low, hiw, statw, wsV)
            counts[5] += it_v
            if not ok_v:
                return k, RUN_PYTHON_STEP
            if constrain_x0:
                _, mlq, muq, cost0q, w0q = _stage0_nb(lo_x0, hi_x0, w_x0, w2_x0, s)
                _, _, _, cost0v, _ = _stage0_nb(lo_x0, hi_x0, w_x0, w2_x0, s_next)
            else:
                mlq, muq, cost0q, w0q, cost0v = zeros_nx, zeros_nx, 0.0, 0, 0.0
            Qval = quad_q + cost0q
            Vval = quad_v + cost0v
            weak_q += w0q
            if not (np.isfinite(Qval) and np.isfinite(Vval)):
                return k, RUN_PYTHON_STEP
            # ---- TD error, ∇θQ and the rule
            flags = 0
            tau = L + gamma * Vval - Qval
            updated = False
            have_g = True
            if weak_q > 0 and not allow_sub:
                have_g = False
                flags |= 8  # FLAG_SKIPPED
            elif weak_q > 0:
                flags |= 4  # FLAG_SUBGRADIENT
            if have_g:
                grad_condensed(s, zq[:Nu], Phi, Gam, cvec, M, no_gain, yq[n:], row_stage,
                               row_state, ns, mlq, muq, H_l, h_l, f, H_Vf, h_Vf, gpow,
                               disc_f, gfull)
                finite = np.isfinite(tau)
                for i in range(nl):
                    g[i] = gfull[gidx[i]]
                    if not np.isfinite(g[i]):
                        finite = False
                if finite:
                    for i in range(nl):
                        upd[i] = -tau * g[i]
                    gg = 0.0
                    if rule_kind == 1 and averaging == 0.0 and beta > 0.0 and nl >= 2:
                        for i in range(nl):
                            gg += g[i] * g[i]
                    if rule_kind == 1 and gg > 0.0 and gg <= 1e8 * beta:
                        # H = ggᵀ, rank one with n ≥ 2: regularised_cholesky tries τ = 0 only
                        # if every g_i ≠ 0, and H is then singular, so its shift is β; H + βI
                        # is well conditioned here (‖g‖²/β ≤ 1e8: its Cholesky cannot fail),
                        # and the step is (ggᵀ + βI)⁻¹u = u / (‖g‖² + β) for u ∥ g
                        # (Sherman–Morrison; the formula of rules.newton's docstring)
                        shift = beta
                        den = gg + beta
                        for i in range(nl):
                            upd[i] = upd[i] / den
                    elif rule_kind == 1:  # newton, general Hessian
                        for i in range(nl):
                            for j in range(nl):
                                H[i, j] = g[i] * g[j]
                        if averaging > 0.0:
                            cnt = rule_count[0]
                            for i in range(nl):
                                for j in range(nl):
                                    hb = averaging * (Hbar[i, j] if cnt > 0 else 0.0) + (
                                        1.0 - averaging) * H[i, j]
                                    Hb_new[i, j] = hb
                                    H[i, j] = hb / (1.0 - averaging ** (cnt + 1))
                        for i in range(nl):
                            for j in range(nl):
                                if not np.isfinite(H[i, j]):
                                    return k, RUN_PYTHON_STEP
                        okc, shift = _reg_chol(H, beta, growth, Lr)
                        if not okc:
                            return k, RUN_PYTHON_STEP
                        _fwd(Lr, nl, upd)
                        _bwd(Lr, nl, upd)
                    big = 0.0
                    for i in range(nl):
                        new_vec[i] = vec[i] + (-lr * upd[i])
                        if not np.isfinite(new_vec[i]):
                            return k, RUN_PYTHON_STEP  # the Python path raises
                        big = max(big, abs(new_vec[i]))
                    if big > max_abs:
                        return k, RUN_PYTHON_STEP
                    # nothing can fail from here on: commit the rule state
                    rule_count[0] += 1
                    if rule_kind == 1:
                        rule_shift[0] = shift
                        if averaging > 0.0:
                            for i in range(nl):
                                for j in range(nl):
                                    Hbar[i, j] = Hb_new[i, j]
                    updated = True
                    flags |= 1  # FLAG_UPDATED
                    counts[0] += 1
                    if flags & 4:
                        counts[2] += 1
                else:
                    flags |= 8
            if not updated:
                flags |= 8
                counts[1] += 1
            counts[3] += 1
            # ---- record, next action a_{k+1} = πθ(s_{k+1}) (greedy, clipped)
            for i in range(nx):
                out_s[k, i] = s[i]
                s[i] = s_next[i]
            for i in range(nu):
                out_a[k, i] = a[i]
                act[i] = min(max(zv[i], u_lb[i]), u_ub[i])
            for i in range(Nu):
                plan[i] = zv[i]
            out_L[k] = L
            out_td[k] = tau
            out_flags[k] = flags
            if updated:
                for i in range(nl):
                    vec[i] = new_vec[i]
                dirty = True
            for i in range(nl):
                out_theta[k, i] = vec[i]
            for i in range(Nu):
                fxQ[i] = fq[i]
                fxV[i] = fv[i]
            for r in range(ns):
                posQ[r] = pq[r]
                posV[r] = pv[r]
        return K, RUN_DONE

    fused_q_learning = _fused
else:  # pragma: no cover - exercised only without numba
    def default_pos(lo, hi, n_u, n_sigma):
        """Cold working-set guess (see the compiled version)."""
        raise NotImplementedError
