r"""A primal-dual interior-point method for the sparse MPC QP, with a Riccati recursion per step.

The stage-wise QP
-----------------
The sparse QP of :class:`lqmpc.mpc.sparse.SparseBuilder` (``eq:param_nmpc:valuefunction``
for a linear model; Ruiz-equilibrated or not) is, stage by stage,

.. math::

    \min \sum_{k=0}^{N-1} \big[\tfrac12 [x_k; u_k]^\top \begin{bmatrix} Q_k & S_k^\top \\ S_k & R_k
    \end{bmatrix} [x_k; u_k] + q_k^\top x_k + r_k^\top u_k\big] + \tfrac12 x_N^\top Q_N x_N
    + q_N^\top x_N + \sum_{k,i} \big(w_{ki} σ_{ki} + \tfrac12 w^{(2)}_{ki} σ_{ki}^2\big)

subject to ``x_{k+1} = A_k x_k + B_k u_k + c_k`` (``x_0 = 0``: the state ``s`` is already in
``c_0`` and ``r_0``), the box ``u_lo ≤ u_k ≤ u_hi`` (components with ``u_lo = u_hi`` are
fixed: ``u_0 = a`` of Qθ), and for every bounded state ``(k, i)`` with a slack the relaxed
rows ``a^l x_{ki} + b^l σ_{ki} ≥ l_{ki}``, ``a^u x_{ki} + b^u σ_{ki} ≤ h_{ki}``,
``σ_{ki} ≥ σ^{lo}_{ki}`` (unscaled: ``x + σ ≥ l``, ``x − σ ≤ h``, ``σ ≥ 0``;
``eq:Const:Relaxation``).

The method
----------
Mehrotra's predictor-corrector on the inequality rows ``G z ≤ h`` with slacks ``t`` and
multipliers ``λ ≥ 0``. Each Newton system reduces, after eliminating ``t`` and ``λ``, to the
equality-constrained QP with the Hessian ``Φ = P + Gᵀ diag(λ/t) G``; the slack ``σ_{ki}``
couples to one state entry only and is eliminated in closed form (a scalar Schur
complement), which leaves an LQ problem solved by the Riccati recursion

.. math::

    R^e_k = R_k + B_k^\top P_{k+1} B_k,\quad S^e_k = S_k + B_k^\top P_{k+1} A_k,\quad
    P_k = Q_k + A_k^\top P_{k+1} A_k - S^{e\top}_k (R^e_k)^{-1} S^e_k,

in ``O(N (nx + nu)^3)`` per iteration; the factorisation serves both the predictor and the
corrector. The recursion is a block LDLᵀ factorisation of the reduced Hessian, so it needs
``R^e_k ≻ 0`` at every stage — which holds exactly when the reduced Hessian of the barrier
problem is positive definite, e.g. for indefinite stage costs whose reduced Hessian is (the
``L̂`` of Theorem 1) — and reports :data:`RIC_NONCONVEX` when a Cholesky pivot fails.

Multipliers: ``ν_k`` multiplies ``x_{k+1} − A_k x_k − B_k u_k − c_k = 0`` in the Lagrangian
``f + Σ νᵀ(·) + Σ λ (g − h)``, so ``ν_k = −∂V_{k+1}/∂x_{k+1}``; ``λ ≥ 0`` per row. The
adapter :mod:`lqmpc.solvers.riccati_` maps them to the dual convention of
:mod:`lqmpc.mpc.qp`.

The exact active-set phase (:mod:`lqmpc.kernels.riccati_as`) and the adapter build on the
same LQ factorisation and sweeps (``_lq_factor``, ``_lq_solve``, one stage pivot
``_stage_pivot``), compiled once here (:data:`HELPERS`).

:func:`riccati_ipm_numpy` is the reference (plain Python and numpy); :func:`riccati_ipm_nb`
is the same algorithm compiled by numba (tested equal to rounding); :data:`riccati_ipm` is
the one the package uses; likewise ``reduced_pd_*``.
"""

from __future__ import annotations

import types

import numpy as np

from ._numba import HAVE_NUMBA, njit, numba
from ._riccati_la import _chol_apply, _chol_cols, _chol_solve_mat, _chol_stage, _mm, _mv, _mvs

__all__ = ["RIC_OPTIMAL", "RIC_MAX_ITER", "RIC_NONCONVEX", "RIC_FAILED", "RIC_INACCURATE",
           "GAP_REL", "HELPERS", "riccati_ipm_numpy", "riccati_ipm_nb", "riccati_ipm",
           "reduced_pd_numpy", "reduced_pd_nb", "reduced_pd"]

#: Statuses of :func:`riccati_ipm`.
RIC_OPTIMAL, RIC_MAX_ITER, RIC_NONCONVEX, RIC_FAILED = 0, 1, 2, 3
#: Status of :func:`lqmpc.kernels.riccati_as.active_set`: primal and dual feasible to
#: ``1e-9`` (relative), not to rounding (the point of :func:`lqmpc.mpc.kkt.refine`'s
#: tolerances).
RIC_INACCURATE = 4

#: Fraction of the step to the boundary of the positive orthant.
_TAU = 0.995
#: The interior point also stops only when its duality gap is below ``GAP_REL · tol`` of the
#: cost's absolute terms (``1e-7`` at the default ``tol``): the mean complementarity test,
#: relative to the largest linear cost term, leaves a gap the acceptance test
#: (:mod:`lqmpc.mpc.verify`, relative to the cost) refuses when the cost is small (the
#: paper's example near the origin at N = 160).
GAP_REL = 1e4


def _stage_pivot(Pm, R, S, A, B, fix, k, PB, Re, Se):
    """Stage ``k``'s pivot ``Re = R_k + Bᵀ P B`` and ``Se = S_k + Bᵀ P A`` (``P = Pm[k+1]``).

    ``S_k`` is ignored at the first stage (``x_0 = 0``); inputs marked in ``fix[k]`` are
    held fixed (their rows and columns of ``Re`` are the identity's, their rows of ``Se``
    zero). ``PB`` is a work array. The stage blocks are indexed in place (no views).
    """
    nx = B.shape[1]
    nu = B.shape[2]
    for i in range(nx):
        for j in range(nu):
            acc = 0.0
            for q in range(nx):
                acc += Pm[k + 1, i, q] * B[k, q, j]
            PB[i, j] = acc
    for a in range(nu):
        for b in range(nu):
            acc = 0.0
            for q in range(nx):
                acc += B[k, q, a] * PB[q, b]
            Re[a, b] = R[k, a, b] + acc
        for j in range(nx):
            acc = 0.0
            for q in range(nx):
                acc += PB[q, a] * A[k, q, j]
            Se[a, j] = acc if k == 0 else S[k, a, j] + acc
    for a in range(nu):
        if fix[k, a]:
            for b in range(nu):
                Re[a, b] = 0.0
                Re[b, a] = 0.0
            Re[a, a] = 1.0
            for j in range(nx):
                Se[a, j] = 0.0


def _cost_abs(Q, S, R, qx, qu, sig, sw, sw2, x, u, s):  # pragma: no cover - compiled
    """Return the sum of the absolute values of the cost's terms at ``(x, u, σ)``."""
    N, nu = u.shape
    nx = x.shape[1]
    tot = 0.0
    for k in range(N + 1):
        for i in range(nx):
            if k > 0:
                tot += abs(qx[k, i] * x[k, i])
                for j in range(nx):
                    tot += 0.5 * abs(x[k, i] * Q[k, i, j] * x[k, j])
            if sig[k, i]:
                tot += abs(sw[k, i] * s[k, i]) + 0.5 * sw2[k, i] * s[k, i] * s[k, i]
    for k in range(N):
        for i in range(nu):
            tot += abs(qu[k, i] * u[k, i])
            for j in range(nu):
                tot += 0.5 * abs(u[k, i] * R[k, i, j] * u[k, j])
            if k > 0:
                for j in range(nx):
                    tot += abs(u[k, i] * S[k, i, j] * x[k, j])
    return tot


def _row_masks(sig, lo, hi, slo, ulo, uhi, ufix):
    """Return the rows that exist: ``mL``, ``mU``, ``mS``, ``ml``, ``mh`` and ``mrx``.

    The L, U and σ rows (N+1, nx) of the state entries with a slack and a finite bound, the
    lower and upper bounds (N, nu) of the inputs that are not fixed, and ``mrx``
    (N+1, nx, 3) stacking the three state rows.
    """
    mL = sig & (lo > -np.inf)
    mU = sig & (hi < np.inf)
    mS = sig & (slo > -np.inf)
    ml = (ulo > -np.inf) & ~ufix
    mh = (uhi < np.inf) & ~ufix
    mrx = np.zeros((sig.shape[0], sig.shape[1], 3), np.bool_)
    for k in range(sig.shape[0]):
        for i in range(sig.shape[1]):
            mrx[k, i, 0] = mL[k, i]
            mrx[k, i, 1] = mU[k, i]
            mrx[k, i, 2] = mS[k, i]
    return mL, mU, mS, ml, mh, mrx


def _lq_factor(Qt, Rt, S, A, B, fix, Pm, Kg, Lf, PB, PA, Re, Se):
    """Riccati factorisation of the LQ problem with stage Hessians ``Qt``, ``Rt``, ``S``.

    The backward recursion of the module docstring, stage by stage: ``Re = Rt_k + Bᵀ P B``
    (Cholesky factor into ``Lf[k]``), ``Se = S_k + Bᵀ P A``, ``Kg[k] = Re⁻¹ Se`` and
    ``Pm[k] = Qt_k + Aᵀ P A − Seᵀ Kg[k]`` (symmetrised), with ``P = Pm[k+1]``; inputs marked
    in ``fix`` (N, nu) are held fixed (their rows and columns of ``Re`` are the identity's).
    ``PB``, ``PA``, ``Re``, ``Se`` are work arrays. False when a pivot ``Re`` is not
    positive definite (the reduced Hessian is not).
    """
    N = Rt.shape[0]
    nx = Qt.shape[1]
    nu = Rt.shape[1]
    for i in range(nx):
        for j in range(nx):
            Pm[N, i, j] = Qt[N, i, j]
    for k in range(N - 1, -1, -1):
        _stage_pivot(Pm, Rt, S, A, B, fix, k, PB, Re, Se)
        for a in range(nu):
            for j in range(nx):
                Kg[k, a, j] = Se[a, j]
        if not _chol_stage(Re, Lf, k):
            return False
        _chol_cols(Lf, k, Kg, k)
        if k >= 1:
            # P_k = Qt_k + Aᵀ (P A) − Seᵀ Kg (the arithmetic of ``_mm``)
            for i in range(nx):
                for j in range(nx):
                    acc = 0.0
                    for q in range(nx):
                        acc += Pm[k + 1, i, q] * A[k, q, j]
                    PA[i, j] = acc
            for i in range(nx):
                for j in range(nx):
                    acc = 0.0
                    for q in range(nx):
                        acc += A[k, q, i] * PA[q, j]
                    a_ = Qt[k, i, j] + acc
                    acc = 0.0
                    for q in range(nu):
                        acc += Se[q, i] * Kg[k, q, j]
                    Pm[k, i, j] = a_ - acc
            for i in range(nx):
                for j in range(i):
                    a_ = 0.5 * (Pm[k, i, j] + Pm[k, j, i])
                    Pm[k, i, j] = a_
                    Pm[k, j, i] = a_
    return True


def _lq_solve(Pm, Kg, Lf, A, B, bx, bu, req, fix, pv, kf, g, nneg, re, ro, dx, du, dnu):
    """Solve one LQ (Newton) system on the factorisation of ``_lq_factor``.

    Minimises ``½ dzᵀ Φ dz − bᵀ dz`` subject to ``dx_{k+1} = A_k dx_k + B_k du_k − req_k``,
    ``dx_0 = 0`` and ``du = 0`` where ``fix``: the backward sweep (cost-to-go gradient
    ``pv``, feedforward ``kf``) and the forward sweep (``dx``, ``du`` and the dynamics
    multipliers ``dnu``). ``g``, ``nneg``, ``re`` (nu, 1) and ``ro`` are work arrays.
    """
    N = B.shape[0]
    nx = B.shape[1]
    nu = B.shape[2]
    g2 = g.reshape(1, nx)  # one view each per call, none per stage
    n2 = nneg.reshape(1, nx)
    ro2 = ro.reshape(1, nu)
    re3 = re.reshape(1, nu, 1)
    r2 = re.reshape(1, nu)
    # backward: p_k (cost-to-go gradient), feedforward k_k
    for i in range(nx):
        pv[N, i] = -bx[N, i]
    for k in range(N - 1, -1, -1):
        for i in range(nx):
            g[i] = pv[k + 1, i]
            nneg[i] = -req[k, i]
        _mvs(Pm, k + 1, n2, 0, g2, 0, 1.0, False)
        for i in range(nu):
            re[i, 0] = -bu[k, i]
        _mvs(B, k, g2, 0, r2, 0, 1.0, True)
        for i in range(nu):
            if fix[k, i]:
                re[i, 0] = 0.0
        # kf = −Re⁻¹ re (Lf holds Re's Cholesky factor); Kg = Re⁻¹ Se
        for i in range(nu):
            ro[i] = re[i, 0]
        _chol_cols(Lf, k, re3, 0)
        for i in range(nu):
            kf[k, i] = -re[i, 0]
        if k >= 1:
            # p_k = −b_x + Aᵀg − Seᵀ Re⁻¹ re
            for i in range(nx):
                pv[k, i] = -bx[k, i]
            _mvs(A, k, g2, 0, pv, k, 1.0, True)
            for i in range(nu):
                ro[i] = -ro[i]
            _mvs(Kg, k, ro2, 0, pv, k, 1.0, True)
    # forward
    for i in range(nx):
        dx[0, i] = 0.0
    for k in range(N):
        for i in range(nu):
            du[k, i] = kf[k, i]
        _mvs(Kg, k, dx, k, du, k, -1.0, False)
        for i in range(nx):
            dx[k + 1, i] = -req[k, i]
        _mvs(A, k, dx, k, dx, k + 1, 1.0, False)
        _mvs(B, k, du, k, dx, k + 1, 1.0, False)
        for i in range(nx):
            dnu[k, i] = -pv[k + 1, i]
        for i in range(nx):
            acc = 0.0
            for j in range(nx):
                acc += Pm[k + 1, i, j] * dx[k + 1, j]
            dnu[k, i] -= acc


def _riccati_ipm(Q, S, R, qx, qu, A, B, c, ulo, uhi, ufix, sig, sw, sw2, slo, axl, asl, lo,
                 axu, asu, hi, max_iter, tol, x, u, s, nu_, lamx, lamu):
    """Solve the stage-wise QP of the module docstring (see :func:`riccati_ipm_numpy`)."""
    N = R.shape[0]
    nx = qx.shape[1]
    nu = qu.shape[1]
    # ------------------------------------------------------------ rows and masks
    # per state entry (k, i): rows L (lower), U (upper), G (σ ≥ σlo); per input: l, h
    mL, mU, mS, ml, mh, mrx = _row_masks(sig, lo, hi, slo, ulo, uhi, ufix)
    n_rows = 0
    for k in range(N + 1):
        for i in range(nx):
            n_rows += int(mL[k, i]) + int(mU[k, i]) + int(mS[k, i])
    for k in range(N):
        for i in range(nu):
            n_rows += int(ml[k, i]) + int(mh[k, i])
    # slacks t and multipliers λ of every row, stored (N+1, nx, 3) / (N, nu, 2)
    tx = np.ones((N + 1, nx, 3))
    lx = np.zeros((N + 1, nx, 3))
    tu = np.ones((N, nu, 2))
    lu = np.zeros((N, nu, 2))
    # ------------------------------------------------------------ starting point
    scale = 1.0
    for k in range(N + 1):
        for i in range(nx):
            scale = max(scale, abs(qx[k, i]))
            if sig[k, i]:
                scale = max(scale, abs(sw[k, i]))
    for k in range(N):
        for i in range(nu):
            scale = max(scale, abs(qu[k, i]))
    x[:] = 0.0
    u[:] = 0.0
    s[:] = 0.0
    nu_[:] = 0.0
    for k in range(N):
        for i in range(nu):
            if ufix[k, i]:
                u[k, i] = ulo[k, i]
            elif ml[k, i] and mh[k, i]:
                u[k, i] = 0.5 * (ulo[k, i] + uhi[k, i])
            elif ml[k, i]:
                u[k, i] = ulo[k, i] + 1.0
            elif mh[k, i]:
                u[k, i] = uhi[k, i] - 1.0
    for k in range(N):
        for i in range(nx):
            x[k + 1, i] = c[k, i]
        _mvs(A, k, x, k, x, k + 1, 1.0, False)
        _mvs(B, k, u, k, x, k + 1, 1.0, False)
    for k in range(N + 1):
        for i in range(nx):
            if sig[k, i]:
                need = 0.0
                if mL[k, i] and asl[k, i] != 0.0:
                    need = max(need, (lo[k, i] - axl[k, i] * x[k, i]) / asl[k, i])
                if mU[k, i] and asu[k, i] != 0.0:
                    need = max(need, (axu[k, i] * x[k, i] - hi[k, i]) / (-asu[k, i]))
                base = slo[k, i] if mS[k, i] else 0.0
                s[k, i] = max(need, base) + 1.0
                wk = max(abs(sw[k, i]), 1e-300)
                for r in range(3):
                    lx[k, i, r] = 0.5 * wk
    for k in range(N):
        for i in range(nu):
            d = max(abs(R[k, i, i]), 1e-300)
            lu[k, i, 0] = d
            lu[k, i, 1] = d
    # row values → slacks t = h − g z (≥ 1 at the start)
    for k in range(N + 1):
        for i in range(nx):
            if mL[k, i]:
                tx[k, i, 0] = max(axl[k, i] * x[k, i] + asl[k, i] * s[k, i] - lo[k, i], 1.0)
            if mU[k, i]:
                tx[k, i, 1] = max(hi[k, i] - axu[k, i] * x[k, i] - asu[k, i] * s[k, i], 1.0)
            if mS[k, i]:
                tx[k, i, 2] = max(s[k, i] - slo[k, i], 1.0)
    for k in range(N):
        for i in range(nu):
            if ml[k, i]:
                tu[k, i, 0] = max(u[k, i] - ulo[k, i], 1.0)
            if mh[k, i]:
                tu[k, i, 1] = max(uhi[k, i] - u[k, i], 1.0)
    # ------------------------------------------------------------ work arrays
    rdx = np.zeros((N + 1, nx))
    rdu = np.zeros((N, nu))
    rds = np.zeros((N + 1, nx))
    req = np.zeros((N, nx))
    rpx = np.zeros((N + 1, nx, 3))
    rpu = np.zeros((N, nu, 2))
    rcx = np.zeros((N + 1, nx, 3))
    rcu = np.zeros((N, nu, 2))
    Qt = np.zeros((N + 1, nx, nx))
    Rt = np.zeros((N, nu, nu))
    bx = np.zeros((N + 1, nx))
    bu = np.zeros((N, nu))
    bs = np.zeros((N + 1, nx))
    css = np.ones((N + 1, nx))
    cxs = np.zeros((N + 1, nx))
    Pm = np.zeros((N + 1, nx, nx))
    pv = np.zeros((N + 1, nx))
    Kg = np.zeros((N, nu, nx))
    Lf = np.zeros((N, nu, nu))
    kf = np.zeros((N, nu))
    dx = np.zeros((N + 1, nx))
    du = np.zeros((N, nu))
    ds = np.zeros((N + 1, nx))
    dnu = np.zeros((N, nx))
    dtx = np.zeros((N + 1, nx, 3))
    dlx = np.zeros((N + 1, nx, 3))
    dtu = np.zeros((N, nu, 2))
    dlu = np.zeros((N, nu, 2))
    dtx_a = np.zeros((N + 1, nx, 3))
    dlx_a = np.zeros((N + 1, nx, 3))
    dtu_a = np.zeros((N, nu, 2))
    dlu_a = np.zeros((N, nu, 2))
    Re = np.zeros((nu, nu))
    Se = np.zeros((nu, nx))
    re = np.zeros((nu, 1))
    ro = np.zeros(nu)
    g = np.zeros(nx)
    nneg = np.zeros(nx)
    n2 = nneg.reshape(1, nx)
    PA = np.zeros((nx, nx))
    PB = np.zeros((nx, nu))
    status = RIC_MAX_ITER
    it = 0
    m = max(n_rows, 1)
    for it in range(1, max_iter + 1):
        # -------------------------------------------------------- residuals
        # dual: Φ-free stationarity P z + q + Gᵀλ + (dynamics)ᵀν
        for k in range(N + 1):
            if k >= 1:
                for i in range(nx):
                    rdx[k, i] = qx[k, i] + nu_[k - 1, i]
                _mvs(Q, k, x, k, rdx, k, 1.0, False)
                if k < N:
                    _mvs(S, k, u, k, rdx, k, 1.0, True)
                    for i in range(nx):
                        nneg[i] = -nu_[k, i]
                    _mvs(A, k, n2, 0, rdx, k, 1.0, True)
            else:
                for i in range(nx):
                    rdx[k, i] = 0.0
            for i in range(nx):
                rds[k, i] = 0.0
                if sig[k, i]:
                    lL = lx[k, i, 0] if mL[k, i] else 0.0
                    lU = lx[k, i, 1] if mU[k, i] else 0.0
                    lS = lx[k, i, 2] if mS[k, i] else 0.0
                    if k >= 1:
                        rdx[k, i] += -axl[k, i] * lL + axu[k, i] * lU
                    rds[k, i] = sw2[k, i] * s[k, i] + sw[k, i] - asl[k, i] * lL \
                        + asu[k, i] * lU - lS
        for k in range(N):
            for i in range(nx):
                nneg[i] = -nu_[k, i]
            for i in range(nu):
                rdu[k, i] = qu[k, i]
            _mvs(R, k, u, k, rdu, k, 1.0, False)
            _mvs(B, k, n2, 0, rdu, k, 1.0, True)
            if k >= 1:
                _mvs(S, k, x, k, rdu, k, 1.0, False)
            for i in range(nu):
                if ufix[k, i]:
                    rdu[k, i] = 0.0
                else:
                    if ml[k, i]:
                        rdu[k, i] -= lu[k, i, 0]
                    if mh[k, i]:
                        rdu[k, i] += lu[k, i, 1]
            for i in range(nx):
                req[k, i] = c[k, i]
            _mvs(A, k, x, k, req, k, 1.0, False)
            _mvs(B, k, u, k, req, k, 1.0, False)
            for i in range(nx):
                req[k, i] = x[k + 1, i] - req[k, i]
        # primal rows: g z + t − h, complementarity t λ
        gap = 0.0
        rp_max = 0.0
        for k in range(N + 1):
            for i in range(nx):
                if mL[k, i]:
                    rpx[k, i, 0] = -axl[k, i] * x[k, i] - asl[k, i] * s[k, i] + tx[k, i, 0] \
                        + lo[k, i]
                    gap += tx[k, i, 0] * lx[k, i, 0]
                    rp_max = max(rp_max, abs(rpx[k, i, 0]) / (1.0 + abs(lo[k, i])))
                if mU[k, i]:
                    rpx[k, i, 1] = axu[k, i] * x[k, i] + asu[k, i] * s[k, i] + tx[k, i, 1] \
                        - hi[k, i]
                    gap += tx[k, i, 1] * lx[k, i, 1]
                    rp_max = max(rp_max, abs(rpx[k, i, 1]) / (1.0 + abs(hi[k, i])))
                if mS[k, i]:
                    rpx[k, i, 2] = -s[k, i] + tx[k, i, 2] + slo[k, i]
                    gap += tx[k, i, 2] * lx[k, i, 2]
                    rp_max = max(rp_max, abs(rpx[k, i, 2]) / (1.0 + abs(slo[k, i])))
        for k in range(N):
            for i in range(nu):
                if ml[k, i]:
                    rpu[k, i, 0] = -u[k, i] + tu[k, i, 0] + ulo[k, i]
                    gap += tu[k, i, 0] * lu[k, i, 0]
                    rp_max = max(rp_max, abs(rpu[k, i, 0]) / (1.0 + abs(ulo[k, i])))
                if mh[k, i]:
                    rpu[k, i, 1] = u[k, i] + tu[k, i, 1] - uhi[k, i]
                    gap += tu[k, i, 1] * lu[k, i, 1]
                    rp_max = max(rp_max, abs(rpu[k, i, 1]) / (1.0 + abs(uhi[k, i])))
        rd_max = 0.0
        for k in range(N + 1):
            for i in range(nx):
                rd_max = max(rd_max, abs(rdx[k, i]), abs(rds[k, i]))
        for k in range(N):
            for i in range(nu):
                rd_max = max(rd_max, abs(rdu[k, i]))
            for i in range(nx):
                rp_max = max(rp_max, abs(req[k, i]) / (1.0 + abs(c[k, i])))
        mu = gap / m
        if not (np.isfinite(rd_max) and np.isfinite(rp_max) and np.isfinite(mu)):
            status = RIC_FAILED
            break
        if rd_max <= tol * scale and rp_max <= tol and mu <= 1e-2 * tol * scale and (
                gap <= GAP_REL * tol * _cost_abs(Q, S, R, qx, qu, sig, sw, sw2, x, u, s)
                or mu <= 1e-2 * tol * tol * scale):
            status = RIC_OPTIMAL
            break
        if it == max_iter:
            break
        # -------------------------------------------------------- factorisation
        for k in range(N + 1):
            for i in range(nx):
                for j in range(nx):
                    Qt[k, i, j] = Q[k, i, j]
            for i in range(nx):
                css[k, i] = 1.0
                cxs[k, i] = 0.0
                if sig[k, i]:
                    DL = lx[k, i, 0] / tx[k, i, 0] if mL[k, i] else 0.0
                    DU = lx[k, i, 1] / tx[k, i, 1] if mU[k, i] else 0.0
                    DS = lx[k, i, 2] / tx[k, i, 2] if mS[k, i] else 0.0
                    cxx = DL * axl[k, i] ** 2 + DU * axu[k, i] ** 2
                    cxs[k, i] = DL * axl[k, i] * asl[k, i] + DU * axu[k, i] * asu[k, i]
                    css[k, i] = sw2[k, i] + DL * asl[k, i] ** 2 + DU * asu[k, i] ** 2 + DS
                    Qt[k, i, i] += cxx - cxs[k, i] ** 2 / css[k, i]
        for k in range(N):
            for i in range(nu):
                for j in range(nu):
                    Rt[k, i, j] = R[k, i, j]
            for i in range(nu):
                if ml[k, i]:
                    Rt[k, i, i] += lu[k, i, 0] / tu[k, i, 0]
                if mh[k, i]:
                    Rt[k, i, i] += lu[k, i, 1] / tu[k, i, 1]
        if not _lq_factor(Qt, Rt, S, A, B, ufix, Pm, Kg, Lf, PB, PA, Re, Se):
            status = RIC_NONCONVEX
            break
        # -------------------------------------------------------- predictor, corrector
        alpha = 1.0
        sigma_c = 0.0
        for phase in range(2):
            for k in range(N + 1):
                for i in range(nx):
                    for r in range(3):
                        if phase == 0:
                            rcx[k, i, r] = tx[k, i, r] * lx[k, i, r]
                        else:
                            rcx[k, i, r] = tx[k, i, r] * lx[k, i, r] \
                                + dtx_a[k, i, r] * dlx_a[k, i, r] - sigma_c * mu
            for k in range(N):
                for i in range(nu):
                    for r in range(2):
                        if phase == 0:
                            rcu[k, i, r] = tu[k, i, r] * lu[k, i, r]
                        else:
                            rcu[k, i, r] = tu[k, i, r] * lu[k, i, r] \
                                + dtu_a[k, i, r] * dlu_a[k, i, r] - sigma_c * mu
            # reduced right-hand sides: −r_d − Gᵀ(D r_p − r_c/t), σ eliminated
            for k in range(N + 1):
                for i in range(nx):
                    bx[k, i] = -rdx[k, i]
                    bs[k, i] = -rds[k, i]
                    if sig[k, i]:
                        if mL[k, i]:
                            psi = (lx[k, i, 0] * rpx[k, i, 0] - rcx[k, i, 0]) / tx[k, i, 0]
                            bx[k, i] += axl[k, i] * psi
                            bs[k, i] += asl[k, i] * psi
                        if mU[k, i]:
                            psi = (lx[k, i, 1] * rpx[k, i, 1] - rcx[k, i, 1]) / tx[k, i, 1]
                            bx[k, i] -= axu[k, i] * psi
                            bs[k, i] -= asu[k, i] * psi
                        if mS[k, i]:
                            psi = (lx[k, i, 2] * rpx[k, i, 2] - rcx[k, i, 2]) / tx[k, i, 2]
                            bs[k, i] += psi
                        bx[k, i] -= cxs[k, i] * bs[k, i] / css[k, i]
            for k in range(N):
                for i in range(nu):
                    bu[k, i] = -rdu[k, i]
                    if ml[k, i]:
                        bu[k, i] += (lu[k, i, 0] * rpu[k, i, 0] - rcu[k, i, 0]) / tu[k, i, 0]
                    if mh[k, i]:
                        bu[k, i] -= (lu[k, i, 1] * rpu[k, i, 1] - rcu[k, i, 1]) / tu[k, i, 1]
                    if ufix[k, i]:
                        bu[k, i] = 0.0
            _lq_solve(Pm, Kg, Lf, A, B, bx, bu, req, ufix, pv, kf, g, nneg, re, ro, dx, du,
                      dnu)
            # slacks, rows
            for k in range(N + 1):
                for i in range(nx):
                    if sig[k, i]:
                        dxi = dx[k, i] if k >= 1 else 0.0
                        ds[k, i] = (bs[k, i] - cxs[k, i] * dxi) / css[k, i]
                        if mL[k, i]:
                            gdz = -axl[k, i] * dxi - asl[k, i] * ds[k, i]
                            dlx[k, i, 0] = (lx[k, i, 0] * (gdz + rpx[k, i, 0])
                                            - rcx[k, i, 0]) / tx[k, i, 0]
                            dtx[k, i, 0] = -(rcx[k, i, 0] + tx[k, i, 0] * dlx[k, i, 0]) \
                                / lx[k, i, 0]
                        if mU[k, i]:
                            gdz = axu[k, i] * dxi + asu[k, i] * ds[k, i]
                            dlx[k, i, 1] = (lx[k, i, 1] * (gdz + rpx[k, i, 1])
                                            - rcx[k, i, 1]) / tx[k, i, 1]
                            dtx[k, i, 1] = -(rcx[k, i, 1] + tx[k, i, 1] * dlx[k, i, 1]) \
                                / lx[k, i, 1]
                        if mS[k, i]:
                            gdz = -ds[k, i]
                            dlx[k, i, 2] = (lx[k, i, 2] * (gdz + rpx[k, i, 2])
                                            - rcx[k, i, 2]) / tx[k, i, 2]
                            dtx[k, i, 2] = -(rcx[k, i, 2] + tx[k, i, 2] * dlx[k, i, 2]) \
                                / lx[k, i, 2]
            for k in range(N):
                for i in range(nu):
                    if ml[k, i]:
                        gdz = -du[k, i]
                        dlu[k, i, 0] = (lu[k, i, 0] * (gdz + rpu[k, i, 0]) - rcu[k, i, 0]) \
                            / tu[k, i, 0]
                        dtu[k, i, 0] = -(rcu[k, i, 0] + tu[k, i, 0] * dlu[k, i, 0]) / lu[k, i, 0]
                    if mh[k, i]:
                        gdz = du[k, i]
                        dlu[k, i, 1] = (lu[k, i, 1] * (gdz + rpu[k, i, 1]) - rcu[k, i, 1]) \
                            / tu[k, i, 1]
                        dtu[k, i, 1] = -(rcu[k, i, 1] + tu[k, i, 1] * dlu[k, i, 1]) / lu[k, i, 1]
            # step to the boundary
            alpha = 1.0
            for k in range(N + 1):
                for i in range(nx):
                    for r in range(3):
                        on = mrx[k, i, r]
                        if on:
                            if dtx[k, i, r] < 0.0:
                                alpha = min(alpha, -tx[k, i, r] / dtx[k, i, r])
                            if dlx[k, i, r] < 0.0:
                                alpha = min(alpha, -lx[k, i, r] / dlx[k, i, r])
            for k in range(N):
                for i in range(nu):
                    for r in range(2):
                        on = ml[k, i] if r == 0 else mh[k, i]
                        if on:
                            if dtu[k, i, r] < 0.0:
                                alpha = min(alpha, -tu[k, i, r] / dtu[k, i, r])
                            if dlu[k, i, r] < 0.0:
                                alpha = min(alpha, -lu[k, i, r] / dlu[k, i, r])
            if phase == 0:
                mu_aff = 0.0
                for k in range(N + 1):
                    for i in range(nx):
                        for r in range(3):
                            on = mrx[k, i, r]
                            if on:
                                mu_aff += (tx[k, i, r] + alpha * dtx[k, i, r]) \
                                    * (lx[k, i, r] + alpha * dlx[k, i, r])
                for k in range(N):
                    for i in range(nu):
                        for r in range(2):
                            on = ml[k, i] if r == 0 else mh[k, i]
                            if on:
                                mu_aff += (tu[k, i, r] + alpha * dtu[k, i, r]) \
                                    * (lu[k, i, r] + alpha * dlu[k, i, r])
                mu_aff /= m
                sigma_c = (mu_aff / mu) ** 3 if mu > 0.0 else 0.0
                sigma_c = min(max(sigma_c, 0.0), 1.0)
                dtx_a[:] = dtx
                dlx_a[:] = dlx
                dtu_a[:] = dtu
                dlu_a[:] = dlu
        alpha = min(1.0, _TAU * alpha)
        # -------------------------------------------------------- update
        for k in range(N):
            for i in range(nu):
                u[k, i] += alpha * du[k, i]
            for i in range(nx):
                x[k + 1, i] += alpha * dx[k + 1, i]
                nu_[k, i] += alpha * dnu[k, i]
        for k in range(N + 1):
            for i in range(nx):
                if sig[k, i]:
                    s[k, i] += alpha * ds[k, i]
                    for r in range(3):
                        tx[k, i, r] += alpha * dtx[k, i, r]
                        lx[k, i, r] += alpha * dlx[k, i, r]
        for k in range(N):
            for i in range(nu):
                for r in range(2):
                    tu[k, i, r] += alpha * dtu[k, i, r]
                    lu[k, i, r] += alpha * dlu[k, i, r]
    # multipliers of the rows (zero where a row does not exist)
    for k in range(N + 1):
        for i in range(nx):
            lamx[k, i, 0] = lx[k, i, 0] if mL[k, i] else 0.0
            lamx[k, i, 1] = lx[k, i, 1] if mU[k, i] else 0.0
            lamx[k, i, 2] = lx[k, i, 2] if mS[k, i] else 0.0
    for k in range(N):
        for i in range(nu):
            lamu[k, i, 0] = lu[k, i, 0] if ml[k, i] else 0.0
            lamu[k, i, 1] = lu[k, i, 1] if mh[k, i] else 0.0
    return status, it


def _reduced_pd(Q, S, R, A, B, ufix):
    """Whether every Riccati pivot of the cost (no inequality rows) is positive definite."""
    N = R.shape[0]
    nx = Q.shape[1]
    nu = R.shape[1]
    return _lq_factor(Q, R, S, A, B, ufix, np.zeros((N + 1, nx, nx)), np.zeros((N, nu, nx)),
                      np.zeros((N, nu, nu)), np.zeros((nx, nu)), np.zeros((nx, nx)),
                      np.zeros((nu, nu)), np.zeros((nu, nx)))


def reduced_pd_numpy(Q, S, R, A, B, ufix):
    """Whether the reduced Hessian of the stage-wise QP's cost is positive definite.

    The Riccati recursion of the module docstring without inequality rows: its pivots
    ``R^e_k`` are all positive definite exactly when the Hessian of the cost restricted to
    the dynamics (the condensed Hessian; Theorem 1's ``L̂`` may be indefinite stage by stage)
    is positive definite. ``ufix`` marks inputs fixed by the problem (``u_0 = a``).
    Reference implementation; :data:`reduced_pd` is the one the package uses.
    """
    return bool(_reduced_pd(Q, S, R, A, B, ufix))


def riccati_ipm_numpy(Q, S, R, qx, qu, A, B, c, ulo, uhi, ufix, sig, sw, sw2, slo, axl, asl,
                      lo, axu, asu, hi, max_iter, tol, x, u, s, nu_, lamx, lamu):
    """Interior-point solve of the stage-wise QP (reference implementation, numpy).

    Parameters
    ----------
    Q : ndarray, shape (N+1, nx, nx)
        State Hessians (``Q[0]`` unused: ``x_0`` is not a variable).
    S : ndarray, shape (N, nu, nx)
        Cross terms ``u_kᵀ S_k x_k`` (``S[0]`` unused).
    R : ndarray, shape (N, nu, nu)
        Input Hessians.
    qx, qu : ndarray, shapes (N+1, nx), (N, nu)
        Linear terms.
    A, B, c : ndarray, shapes (N, nx, nx), (N, nx, nu), (N, nx)
        Dynamics ``x_{k+1} = A_k x_k + B_k u_k + c_k`` (``A[0]`` unused).
    ulo, uhi : ndarray, shape (N, nu)
        Input bounds (``±inf`` allowed); ``ufix`` marks the fixed components (``u = ulo``).
    sig : ndarray of bool, shape (N+1, nx)
        State entries with a slack and relaxed rows.
    sw, sw2, slo : ndarray, shape (N+1, nx)
        Linear and quadratic slack weights, lower bound of the slack.
    axl, asl, lo, axu, asu, hi : ndarray, shape (N+1, nx)
        Rows ``axl·x + asl·σ ≥ lo`` and ``axu·x + asu·σ ≤ hi`` (``±inf``: no row).
    max_iter : int
        Iteration limit.
    tol : float
        Stop when the stationarity residual is below ``tol`` times the largest linear cost
        term, the relative primal residual below ``tol`` and the mean complementarity below
        ``tol/100`` times that scale, and the duality gap below :data:`GAP_REL` ``· tol``
        times the cost's absolute terms (or the complementarity below ``tol²/100`` of the
        scale, for a cost ≈ 0).
    x, u, s, nu_, lamx, lamu : ndarray
        Outputs: states (N+1, nx) with ``x[0] = 0``, inputs (N, nu), slacks (N+1, nx),
        dynamics multipliers (N, nx) and the row multipliers (all ``≥ 0``, zero where a row
        does not exist): ``lamx`` (N+1, nx, 3) of the L, U and σ rows of the state entries,
        ``lamu`` (N, nu, 2) of the lower and upper input bounds.

    Returns
    -------
    status : int
        :data:`RIC_OPTIMAL`, :data:`RIC_MAX_ITER`, :data:`RIC_NONCONVEX` (a Riccati pivot is
        not positive definite: the reduced Hessian is not) or :data:`RIC_FAILED`.
    iterations : int
    """
    return _riccati_ipm(Q, S, R, qx, qu, A, B, c, ulo, uhi, ufix, sig, sw, sw2, slo, axl, asl,
                        lo, axu, asu, hi, max_iter, tol, x, u, s, nu_, lamx, lamu)


def _helpers():
    """Compile the helpers with numba, bound into each other (shared with riccati_as)."""
    def inline(fn):  # small helpers inlined: their array views' reference counts elided
        return numba.njit(cache=True, nogil=True, inline="always")(fn)

    helpers = {fn.__name__: inline(fn) for fn in (_chol_apply, _mv, _mm, _mvs, _chol_stage,
                                                   _chol_cols)}
    helpers["_stage_pivot"] = inline(types.FunctionType(
        _stage_pivot.__code__, {**globals(), **helpers}, "_stage_pivot"))
    for fn in (_chol_solve_mat, _lq_factor, _lq_solve, _row_masks, _cost_abs):
        helpers[fn.__name__] = njit(types.FunctionType(fn.__code__, {**globals(), **helpers},
                                                       fn.__name__))
    return helpers


#: the compiled helpers (None without numba)
HELPERS = _helpers() if HAVE_NUMBA else None


def _compiled():
    """Compile the kernels with numba: the same code objects, the compiled helpers bound."""
    return [njit(types.FunctionType(fn.__code__, {**globals(), **HELPERS}, fn.__name__))
            for fn in (_riccati_ipm, _reduced_pd)]


#: :func:`riccati_ipm_numpy` and :func:`reduced_pd_numpy` compiled (None without numba)
riccati_ipm_nb, reduced_pd_nb = _compiled() if HAVE_NUMBA else (None, None)
#: the kernels the package uses
riccati_ipm = riccati_ipm_nb if HAVE_NUMBA else riccati_ipm_numpy
reduced_pd = reduced_pd_nb if HAVE_NUMBA else reduced_pd_numpy
