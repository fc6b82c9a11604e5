r"""The exact active-set phase of the Riccati backend and its LICQ test (stage-wise QP).

The stage-wise QP, its rows and multipliers are those of :mod:`lqmpc.kernels.riccati`.
:func:`active_set_numpy` solves the QP exactly on a working set (read from the interior
point, or the last optimal one) with the same recursion (``_lq_factor``, ``_lq_solve`` of
:mod:`lqmpc.kernels.riccati`, both built on one stage pivot, ``_stage_pivot``): an active
input bound fixes its input, a slack with one active row is eliminated into the stage
cost, and a slack with two active rows fixes its state entry — a state equality, imposed on
the inputs of the stage before it by a constrained Riccati stage (``_lq_eq``) or, where
those inputs cannot absorb it, by its Schur complement. A primal-dual repair of the
working set follows; the point is exact when it is primal and dual feasible to rounding.
:func:`licq_numpy` tests the independence of the rows at their bounds on the same stages.

``*_numpy`` are the references (plain Python and numpy), ``*_nb`` the same code compiled by
numba (tested equal), :data:`active_set` and :data:`licq_rows` the ones the package uses.
"""

from __future__ import annotations

import types

import numpy as np

from ._numba import HAVE_NUMBA, njit, numba
from .riccati import (
    HELPERS,
    RIC_FAILED,
    RIC_INACCURATE,
    RIC_MAX_ITER,
    RIC_OPTIMAL,
    _chol_apply,
    _chol_solve_mat,
    _lq_factor,
    _lq_solve,
    _mm,
    _mv,
    _row_masks,
    _stage_pivot,
)

__all__ = ["active_set_numpy", "active_set_nb", "active_set", "licq_numpy", "licq_nb",
           "licq_rows"]


def _lq_eq(Qt, R, S, A, B, fix, bx, bu, eqm, eqv, Pm, pv, dx, du, dnu, eta):
    """Solve the LQ (Newton) system with state equalities, each absorbed by the inputs before.

    As ``_lq_solve`` with ``req = 0``, and the equalities ``dx_{k,i} = eqv[k, i]`` where
    ``eqm[k, i]``: the equalities on ``x_{k+1}`` are imposed on the stage-``k`` inputs,
    ``G u = e − E A x`` with ``G = E B_k`` (free columns), by the multiplier
    ``η = W⁻¹((E A − G Kg) x − G kr − e)``, ``W = G Re⁻¹ Gᵀ``, which gives the gain
    ``Kc = Kg + Re⁻¹Gᵀ Hη`` and feedforward ``kfc = −(kr + Re⁻¹Gᵀ hη)`` of the
    constrained stage and its cost-to-go ``P_k = Qt + AᵀPA + KcᵀRe Kc − KcᵀSe − SeᵀKc``,
    ``p_k = −b_x + Aᵀp + Seᵀkfc − Kcᵀ(Re kfc + re)``. The multipliers: ``eta[k, i]`` of the
    equalities (Lagrangian term ``+η (x − e)``) and ``dnu_k = −(P dx + p)_{k+1} − Eᵀη``.
    False when an equality cannot be absorbed (``W`` is not positive definite: more
    equalities than free inputs, or a state the inputs do not move), or a pivot is not
    positive definite.
    """
    N = R.shape[0]
    nx = Qt.shape[1]
    nu = R.shape[1]
    PB = np.zeros((nx, nu))
    PA = np.zeros((nx, nx))
    Re = np.zeros((nu, nu))
    Se = np.zeros((nu, nx))
    Lf = np.zeros((nu, nu))
    X = np.zeros((nu, 2 * nx + 1))
    re0 = np.zeros(nu)
    G = np.zeros((nx, nu))
    W = np.zeros((nx, nx))
    LW = np.zeros((nx, nx))
    T = np.zeros((nx, nx + 1))
    Kc = np.zeros((N, nu, nx))
    kfc = np.zeros((N, nu))
    He = np.zeros((N, nx, nx))
    he = np.zeros((N, nx))
    idx = np.zeros(nx, np.int64)
    v = np.zeros(nu)
    Pm[N] = Qt[N]
    for i in range(nx):
        pv[N, i] = -bx[N, i]
    for k in range(N - 1, -1, -1):
        _stage_pivot(Pm, R, S, A, B, fix, k, PB, Re, Se)
        m = 0
        for i in range(nx):
            if eqm[k + 1, i]:
                idx[m] = i
                m += 1
        # X = [Se | re | Gᵀ], re = −b_u + Bᵀp; then X ← Re⁻¹ X = [Kg | kr | Y]
        for a in range(nu):
            for j in range(nx):
                X[a, j] = Se[a, j]
            acc = -bu[k, a]
            for j in range(nx):
                acc += B[k, j, a] * pv[k + 1, j]
            re0[a] = 0.0 if fix[k, a] else acc
            X[a, nx] = re0[a]
            for l_ in range(m):
                G[l_, a] = 0.0 if fix[k, a] else B[k, idx[l_], a]
                X[a, nx + 1 + l_] = G[l_, a]
        if not _chol_solve_mat(Re, X[:, : nx + 1 + m], Lf):
            return False
        for a in range(nu):
            for j in range(nx):
                Kc[k, a, j] = X[a, j]
            kfc[k, a] = -X[a, nx]
        if m > 0:
            for l_ in range(m):
                for l2 in range(m):
                    acc = 0.0
                    for a in range(nu):
                        acc += G[l_, a] * X[a, nx + 1 + l2]
                    W[l_, l2] = acc
                for j in range(nx):
                    acc = A[k, idx[l_], j]
                    for a in range(nu):
                        acc -= G[l_, a] * X[a, j]
                    T[l_, j] = acc
                acc = eqv[k + 1, idx[l_]]
                for a in range(nu):
                    acc += G[l_, a] * X[a, nx]
                T[l_, nx] = -acc
            for l_ in range(m):
                for l2 in range(l_):
                    a_ = 0.5 * (W[l_, l2] + W[l2, l_])
                    W[l_, l2] = a_
                    W[l2, l_] = a_
            if not _chol_solve_mat(W[:m, :m], T[:m], LW[:m, :m]):
                return False
            for l_ in range(m):
                for j in range(nx):
                    He[k, l_, j] = T[l_, j]
                he[k, l_] = T[l_, nx]
                for a in range(nu):
                    y_ = X[a, nx + 1 + l_]
                    for j in range(nx):
                        Kc[k, a, j] += y_ * T[l_, j]
                    kfc[k, a] -= y_ * T[l_, nx]
        if k >= 1:
            # P_k = Qt + AᵀPA + KcᵀRe Kc − KcᵀSe − SeᵀKc (the closed loop of the stage)
            _mm(Pm[k + 1], A[k], PA, 1.0, 0.0, False)
            Pk = Pm[k]
            Pk[:, :] = Qt[k]
            _mm(A[k], PA, Pk, 1.0, 1.0, True)
            for i in range(nx):
                for j in range(nx):
                    acc = 0.0
                    for a in range(nu):
                        ra = 0.0
                        for b_ in range(nu):
                            ra += Re[a, b_] * Kc[k, b_, j]
                        acc += Kc[k, a, i] * (ra - Se[a, j]) - Se[a, i] * Kc[k, a, j]
                    Pk[i, j] += acc
            for i in range(nx):
                for j in range(i):
                    a_ = 0.5 * (Pk[i, j] + Pk[j, i])
                    Pk[i, j] = a_
                    Pk[j, i] = a_
            # p_k = −b_x + Aᵀp + Seᵀkfc − Kcᵀ(Re kfc + re)
            for a in range(nu):
                acc = re0[a]
                for b_ in range(nu):
                    acc += Re[a, b_] * kfc[k, b_]
                v[a] = acc
            for i in range(nx):
                acc = -bx[k, i]
                for j in range(nx):
                    acc += A[k, j, i] * pv[k + 1, j]
                for a in range(nu):
                    acc += Se[a, i] * kfc[k, a] - Kc[k, a, i] * v[a]
                pv[k, i] = acc
    # forward
    for i in range(nx):
        dx[0, i] = 0.0
    for k in range(N):
        for a in range(nu):
            du[k, a] = kfc[k, a]
        _mv(Kc[k], dx[k], du[k], -1.0, False)
        for i in range(nx):
            dx[k + 1, i] = 0.0
            eta[k + 1, i] = 0.0
        _mv(A[k], dx[k], dx[k + 1], 1.0, False)
        _mv(B[k], du[k], dx[k + 1], 1.0, False)
        m = 0
        for i in range(nx):
            if eqm[k + 1, i]:
                acc = he[k, m]
                for j in range(nx):
                    acc += He[k, m, j] * dx[k, j]
                eta[k + 1, i] = acc
                m += 1
        for i in range(nx):
            acc = pv[k + 1, i] + eta[k + 1, i]
            for j in range(nx):
                acc += Pm[k + 1, i, j] * dx[k + 1, j]
            dnu[k, i] = -acc
    return True


def _row(k, i, r, axl, asl, lo, axu, asu, hi, slo):
    """Row ``r`` (0: L, 1: U, 2: σ) of state entry ``(k, i)`` as ``gx·x + gσ·σ ≤ h``."""
    if r == 0:
        return -axl[k, i], -asl[k, i], -lo[k, i]
    if r == 1:
        return axu[k, i], asu[k, i], hi[k, i]
    return 0.0, -1.0, -slo[k, i]


def _active_set(Q, S, R, qx, qu, A, B, c, ulo, uhi, ufix, sig, sw, sw2, slo, axl, asl, lo,
                axu, asu, hi, wu, wx, identify, max_repairs, x, u, s, nu_, lamx, lamu):
    """Exact solve of the stage-wise QP on a working set (see :func:`active_set_numpy`)."""
    N = R.shape[0]
    nx = qx.shape[1]
    nu = qu.shape[1]
    mL, mU, mS, ml, mh, mrx = _row_masks(sig, lo, hi, slo, ulo, uhi, ufix)
    if identify:
        # the working set of an interior point: a row is active when its multiplier,
        # relative to the stage's scale of multipliers (the slack weight; the input
        # Hessian), exceeds its slack. The relative test separates the rows of a
        # discounted tail, whose multipliers are as small as the slacks of inactive rows.
        for k in range(N):
            for i in range(nu):
                wu[k, i] = 0
                lsc = abs(R[k, i, i]) * (1.0 + abs(u[k, i])) + abs(qu[k, i]) + 1e-300
                if ml[k, i] and lamu[k, i, 0] / lsc > u[k, i] - ulo[k, i]:
                    wu[k, i] = -1
                elif mh[k, i] and lamu[k, i, 1] / lsc > uhi[k, i] - u[k, i]:
                    wu[k, i] = 1
        for k in range(N + 1):
            for i in range(nx):
                xki = x[k, i] if k >= 1 else 0.0
                wsc = abs(sw[k, i]) + abs(sw2[k, i]) * (1.0 + abs(s[k, i])) + 1e-300
                for r in range(3):
                    wx[k, i, r] = 0
                    ex = mrx[k, i, r]
                    if ex:
                        gx, gs, h = _row(k, i, r, axl, asl, lo, axu, asu, hi, slo)
                        lsc = wsc / max(abs(gs), 1e-300)
                        if lamx[k, i, r] / lsc > h - gx * xki - gs * s[k, i]:
                            wx[k, i, r] = 1
    # ------------------------------------------------------------ work arrays
    Qt = np.zeros((N + 1, nx, nx))
    qxt = np.zeros((N + 1, nx))
    fixm = np.zeros((N, nu), np.bool_)
    ub = np.zeros((N, nu))
    xb = np.zeros((N + 1, nx))
    bx = np.zeros((N + 1, nx))
    bu = np.zeros((N, nu))
    ez = np.zeros((N + 1, nx))
    bz = np.zeros((N, nu))
    req = np.zeros((N, nx))
    Pm = np.zeros((N + 1, nx, nx))
    Kg = np.zeros((N, nu, nx))
    Lf = np.zeros((N, nu, nu))
    pv = np.zeros((N + 1, nx))
    kf = np.zeros((N, nu))
    dx = np.zeros((N + 1, nx))
    du = np.zeros((N, nu))
    dnu = np.zeros((N, nx))
    g = np.zeros(nx)
    nneg = np.zeros(nx)
    re = np.zeros((nu, 1))
    ro = np.zeros(nu)
    PB = np.zeros((nx, nu))
    PA = np.zeros((nx, nx))
    Re = np.zeros((nu, nu))
    Se = np.zeros((nu, nx))
    mode = np.zeros((N + 1, nx), np.int64)
    ca = np.zeros((N + 1, nx))
    cb = np.zeros((N + 1, nx))
    eqj = np.zeros((N + 1, nx), np.int64)
    eqk = np.zeros((N + 1) * nx, np.int64)
    eqi = np.zeros((N + 1) * nx, np.int64)
    eta = np.zeros(((N + 1) * nx, 1))
    eqm = np.zeros((N + 1, nx), np.bool_)
    eqv = np.zeros((N + 1, nx))
    eqeta = np.zeros((N + 1, nx))
    status = RIC_MAX_ITER
    rep = 0
    for rep in range(max_repairs + 1):  # noqa: B007 - returned
        # -------------------------------------------------------- the working set's LQ problem
        ok = True
        neq = 0
        for k in range(N + 1):
            Qt[k] = Q[k]
            for i in range(nx):
                qxt[k, i] = qx[k, i]
        for k in range(N + 1):
            for i in range(nx):
                mode[k, i] = -1
                if not sig[k, i]:
                    continue
                na = 0
                r1 = -1
                r2 = -1
                for r in range(3):
                    ex = mrx[k, i, r]
                    if ex and wx[k, i, r] != 0:
                        if na == 0:
                            r1 = r
                        else:
                            r2 = r
                        na += 1
                w1 = sw[k, i]
                w2 = sw2[k, i]
                if na == 0:  # a free slack: its own minimiser
                    if not w2 > 0.0:
                        ok = False
                        break
                    mode[k, i] = 0
                    cb[k, i] = -w1 / w2
                elif na == 1:  # σ = cb + ca·x from the active row, substituted into the cost
                    gx, gs, h = _row(k, i, r1, axl, asl, lo, axu, asu, hi, slo)
                    if gs == 0.0:
                        ok = False
                        break
                    mode[k, i] = 1
                    ca[k, i] = -gx / gs
                    cb[k, i] = h / gs
                    if k >= 1:
                        Qt[k, i, i] += w2 * ca[k, i] ** 2
                        qxt[k, i] += (w1 + w2 * cb[k, i]) * ca[k, i]
                elif na == 2 and k >= 1:  # x and σ fixed: a state equality x = ca
                    gx1, gs1, h1 = _row(k, i, r1, axl, asl, lo, axu, asu, hi, slo)
                    gx2, gs2, h2 = _row(k, i, r2, axl, asl, lo, axu, asu, hi, slo)
                    det = gx1 * gs2 - gs1 * gx2
                    if not abs(det) > 1e-12 * (abs(gx1 * gs2) + abs(gs1 * gx2)):
                        ok = False
                        break
                    mode[k, i] = 2
                    ca[k, i] = (h1 * gs2 - gs1 * h2) / det
                    cb[k, i] = (gx1 * h2 - h1 * gx2) / det
                    eqj[k, i] = neq
                    eqk[neq] = k
                    eqi[neq] = i
                    neq += 1
                else:  # dependent active rows (LICQ fails): not a working set
                    ok = False
                    break
            if not ok:
                break
        for k in range(N):
            for i in range(nu):
                fixm[k, i] = ufix[k, i] or wu[k, i] != 0
                ub[k, i] = 0.0
                if ufix[k, i] or wu[k, i] < 0:
                    ub[k, i] = ulo[k, i]
                elif wu[k, i] > 0:
                    ub[k, i] = uhi[k, i]
                if not np.isfinite(ub[k, i]):
                    ok = False
        if not ok:
            status = RIC_FAILED
            break
        # the base point: the fixed inputs, zero elsewhere, the states it reaches
        for i in range(nx):
            xb[0, i] = 0.0
        for k in range(N):
            for i in range(nx):
                xb[k + 1, i] = c[k, i]
            if k >= 1:
                _mv(A[k], xb[k], xb[k + 1], 1.0, False)
            _mv(B[k], ub[k], xb[k + 1], 1.0, False)
        # the negative gradient at the base point
        for i in range(nx):
            bx[0, i] = 0.0
        for k in range(1, N + 1):
            for i in range(nx):
                bx[k, i] = -qxt[k, i]
            _mv(Qt[k], xb[k], bx[k], -1.0, False)
            if k < N:
                _mv(S[k], ub[k], bx[k], -1.0, True)
        for k in range(N):
            for i in range(nu):
                bu[k, i] = -qu[k, i]
            _mv(R[k], ub[k], bu[k], -1.0, False)
            if k >= 1:
                _mv(S[k], xb[k], bu[k], -1.0, False)
            for i in range(nu):
                if fixm[k, i]:
                    bu[k, i] = 0.0
        absorbed = False
        if neq > 0:  # the state equalities absorbed by the inputs before them, if they can be
            for k in range(N + 1):
                for i in range(nx):
                    eqm[k, i] = mode[k, i] == 2
                    eqv[k, i] = ca[k, i] - xb[k, i] if eqm[k, i] else 0.0
            absorbed = _lq_eq(Qt, R, S, A, B, fixm, bx, bu, eqm, eqv, Pm, pv, dx, du, dnu,
                              eqeta)
            for j in range(neq):
                eta[j, 0] = eqeta[eqk[j], eqi[j]]
        if not absorbed and not _lq_factor(Qt, R, S, A, B, fixm, Pm, Kg, Lf, PB, PA, Re, Se):
            status = RIC_FAILED
            break
        if neq > 0 and not absorbed:
            # else by their Schur complement E M Eᵀ (M: the inverse of Φ on the dynamics)
            Mn = np.zeros((neq, neq))
            LM = np.zeros((neq, neq))
            dsc = np.zeros(neq)
            dv = np.zeros((neq, 1))
            for j in range(neq):
                ez[eqk[j], eqi[j]] = -1.0
                _lq_solve(Pm, Kg, Lf, A, B, ez, bz, req, fixm, pv, kf, g, nneg, re, ro, dx,
                          du, dnu)
                ez[eqk[j], eqi[j]] = 0.0
                for m_ in range(neq):
                    Mn[m_, j] = -dx[eqk[m_], eqi[m_]]
            for m_ in range(neq):  # symmetric, equilibrated by its diagonal
                dsc[m_] = 1.0 / np.sqrt(Mn[m_, m_]) if Mn[m_, m_] > 0.0 else 0.0
            for m_ in range(neq):
                for j in range(m_ + 1):
                    a_ = 0.5 * (Mn[m_, j] + Mn[j, m_]) * dsc[m_] * dsc[j]
                    Mn[m_, j] = a_
                    Mn[j, m_] = a_
            if not _chol_solve_mat(Mn, dv, LM):
                status = RIC_FAILED
                break
            for m_ in range(neq):
                eta[m_, 0] = 0.0
            # η from the equalities' residual, refined twice (the Schur complement of a
            # discounted tail is ill-conditioned): E x(η) = d
            for _ in range(3):
                _lq_solve(Pm, Kg, Lf, A, B, bx, bu, req, fixm, pv, kf, g, nneg, re, ro, dx,
                          du, dnu)
                for m_ in range(neq):
                    k_, i_ = eqk[m_], eqi[m_]
                    dv[m_, 0] = (dx[k_, i_] + xb[k_, i_] - ca[k_, i_]) * dsc[m_]
                _chol_apply(LM, dv)
                for j in range(neq):
                    dv[j, 0] *= dsc[j]
                    eta[j, 0] += dv[j, 0]
                    bx[eqk[j], eqi[j]] -= dv[j, 0]
        if not absorbed:
            _lq_solve(Pm, Kg, Lf, A, B, bx, bu, req, fixm, pv, kf, g, nneg, re, ro, dx, du,
                      dnu)
        # -------------------------------------------------------- the point and its multipliers
        zmax = 0.0
        for k in range(N):
            for i in range(nu):
                u[k, i] = ub[k, i] + du[k, i]
                zmax = max(zmax, abs(u[k, i]))
            for i in range(nx):
                nu_[k, i] = dnu[k, i]
        for i in range(nx):
            x[0, i] = 0.0
        for k in range(1, N + 1):
            for i in range(nx):
                x[k, i] = xb[k, i] + dx[k, i]
                zmax = max(zmax, abs(x[k, i]))
        lmax = 0.0
        for k in range(N + 1):
            for i in range(nx):
                s[k, i] = 0.0
                for r in range(3):
                    lamx[k, i, r] = 0.0
                if mode[k, i] < 0:
                    continue
                xki = x[k, i] if k >= 1 else 0.0
                if mode[k, i] == 0:
                    s[k, i] = cb[k, i]
                elif mode[k, i] == 1:
                    s[k, i] = cb[k, i] + ca[k, i] * xki
                else:
                    s[k, i] = cb[k, i]
                wv = sw[k, i] + sw2[k, i] * s[k, i]
                zmax = max(zmax, abs(s[k, i]))
                r1 = -1
                r2 = -1
                for r in range(3):
                    ex = mrx[k, i, r]
                    if ex and wx[k, i, r] != 0:
                        if r1 < 0:
                            r1 = r
                        else:
                            r2 = r
                if mode[k, i] == 1:  # σ-stationarity: w + w₂σ + λ gσ = 0
                    gx, gs, h = _row(k, i, r1, axl, asl, lo, axu, asu, hi, slo)
                    lamx[k, i, r1] = -wv / gs
                elif mode[k, i] == 2:  # λ₁gx₁ + λ₂gx₂ = η, λ₁gσ₁ + λ₂gσ₂ = −(w + w₂σ)
                    gx1, gs1, h1 = _row(k, i, r1, axl, asl, lo, axu, asu, hi, slo)
                    gx2, gs2, h2 = _row(k, i, r2, axl, asl, lo, axu, asu, hi, slo)
                    det = gx1 * gs2 - gs1 * gx2
                    et = eta[eqj[k, i], 0]
                    lamx[k, i, r1] = (et * gs2 + gx2 * wv) / det
                    lamx[k, i, r2] = -(gx1 * wv + gs1 * et) / det
                for r in range(3):
                    lmax = max(lmax, abs(lamx[k, i, r]))
        for k in range(N):
            for i in range(nu):
                ro[i] = qu[k, i]
            _mv(R[k], u[k], ro, 1.0, False)
            if k >= 1:
                _mv(S[k], x[k], ro, 1.0, False)
            for i in range(nx):
                nneg[i] = -nu_[k, i]
            _mv(B[k], nneg, ro, 1.0, True)
            for i in range(nu):  # u-stationarity: ρ − λ_l + λ_h = 0
                lamu[k, i, 0] = 0.0
                lamu[k, i, 1] = 0.0
                if ufix[k, i] or wu[k, i] < 0:
                    lamu[k, i, 0] = ro[i]
                elif wu[k, i] > 0:
                    lamu[k, i, 1] = -ro[i]
                lmax = max(lmax, abs(ro[i]) if fixm[k, i] else 0.0)
        # -------------------------------------------------------- primal, then dual feasibility
        # repairs at the tolerances of lqmpc.mpc.kkt.refine (1e-9, relative): every violated
        # row joins (every wrong-signed one leaves) during the first half of the repairs, the
        # worst one only afterwards
        bulk = rep < max_repairs // 2
        ptol = 1e-9 * (1.0 + zmax)
        dtol = 1e-9 * (1.0 + lmax)
        worst = ptol
        pmax = 0.0
        nchg = 0
        wk, wi, wr, wkind = -1, -1, -1, -1
        for k in range(N):
            for i in range(nu):
                if wu[k, i] == 0 and not ufix[k, i]:
                    for side in (-1, 1):
                        if side < 0:
                            v = ulo[k, i] - u[k, i] if ml[k, i] else -np.inf
                        else:
                            v = u[k, i] - uhi[k, i] if mh[k, i] else -np.inf
                        pmax = max(pmax, v)
                        if bulk and v > ptol:
                            wu[k, i] = side
                            nchg += 1
                        elif v > worst:
                            worst = v
                            wk, wi, wr, wkind = k, i, side, 0
        for k in range(N + 1):
            for i in range(nx):
                if not sig[k, i]:
                    continue
                xki = x[k, i] if k >= 1 else 0.0
                for r in range(3):
                    ex = mrx[k, i, r]
                    if ex and wx[k, i, r] == 0:
                        gx, gs, h = _row(k, i, r, axl, asl, lo, axu, asu, hi, slo)
                        v = gx * xki + gs * s[k, i] - h
                        pmax = max(pmax, v)
                        if bulk and v > ptol:
                            wx[k, i, r] = 2  # joins after the scan of this entry
                            nchg += 1
                        elif v > worst:
                            worst = v
                            wk, wi, wr, wkind = k, i, r, 1
                for r in range(3):
                    if wx[k, i, r] == 2:
                        wx[k, i, r] = 1
        if nchg > 0:
            continue
        if wkind == 0:
            wu[wk, wi] = wr
            continue
        if wkind == 1:
            wx[wk, wi, wr] = 1
            continue
        worst = dtol
        dmax = 0.0
        for k in range(N):
            for i in range(nu):
                if wu[k, i] != 0 and not ufix[k, i]:
                    v = -lamu[k, i, 0] if wu[k, i] < 0 else -lamu[k, i, 1]
                    dmax = max(dmax, v)
                    if bulk and v > dtol:
                        wu[k, i] = 0
                        nchg += 1
                    elif v > worst:
                        worst = v
                        wk, wi, wkind = k, i, 0
        for k in range(N + 1):
            for i in range(nx):
                for r in range(3):
                    if wx[k, i, r] != 0:
                        v = -lamx[k, i, r]
                        dmax = max(dmax, v)
                        if bulk and v > dtol:
                            wx[k, i, r] = 0
                            nchg += 1
                        elif v > worst:
                            worst = v
                            wk, wi, wr, wkind = k, i, r, 1
        if nchg > 0:
            continue
        if wkind == 0:
            wu[wk, wi] = 0
            continue
        if wkind == 1:
            wx[wk, wi, wr] = 0
            continue
        # feasible at refine's tolerances; exact when feasible to rounding: a row violated by
        # less than 1e-11 (relative), a multiplier of the wrong sign below 1e-13 (relative;
        # set to zero: a weakly active row)
        zt = 1e-13 * (1.0 + lmax)
        if pmax > 1e-11 * (1.0 + zmax) or dmax > zt:
            status = RIC_INACCURATE
            break
        for k in range(N):
            for i in range(nu):
                for r in range(2):
                    if -zt <= lamu[k, i, r] < 0.0 and not ufix[k, i]:
                        lamu[k, i, r] = 0.0
        for k in range(N + 1):
            for i in range(nx):
                for r in range(3):
                    if -zt <= lamx[k, i, r] < 0.0:
                        lamx[k, i, r] = 0.0
        status = RIC_OPTIMAL
        break
    return status, rep


def active_set_numpy(Q, S, R, qx, qu, A, B, c, ulo, uhi, ufix, sig, sw, sw2, slo, axl, asl,
                     lo, axu, asu, hi, wu, wx, identify, max_repairs, x, u, s, nu_, lamx, lamu):
    """Exact solve of the stage-wise QP on a working set, repaired (reference, numpy).

    The equality-constrained QP of the working set is solved by one Riccati factorisation
    (``_lq_factor``) and sweeps (``_lq_solve``): an active input bound fixes its
    input; a slack with one active row is eliminated (``σ = cb + ca·x``, substituted into
    the stage cost), a slack with two active rows fixes its state entry, and those state
    equalities are imposed through their Schur complement ``E M Eᵀ`` (one sweep per
    equality). The multipliers follow from the stationarity of each slack and input. If the
    point violates a row outside the working set by more than ``1e-9`` (relative) the
    violated rows join it, else if multipliers have the wrong sign they leave it (the
    primal-dual repair of :func:`lqmpc.mpc.kkt.refine`, at its tolerances; every change at
    once during the first half of the repairs, the worst one only afterwards), up to
    ``max_repairs`` times. A point with every row feasible to ``1e-11`` and every multiplier
    of the right sign (to ``1e-13``, relative; those set to zero) is the exact optimum of
    the convex QP.

    Parameters
    ----------
    Q, S, R, qx, qu, A, B, c, ulo, uhi, ufix, sig, sw, sw2, slo, axl, asl, lo, axu, asu, hi
        The stage-wise QP, as for :func:`riccati_ipm_numpy`.
    wu : ndarray of int64, shape (N, nu)
        Working set of the input bounds (−1 lower, +1 upper, 0 none; ``ufix`` inputs are
        always fixed); updated in place to the final working set.
    wx : ndarray of int64, shape (N+1, nx, 3)
        Working set of the L, U and σ rows of the state entries (1 active); in place.
    identify : bool
        Read the starting working set from the interior point given in the outputs ``x``,
        ``u``, ``s``, ``lamx``, ``lamu`` (a row is active when its multiplier exceeds its
        slack) instead of ``wu``, ``wx``.
    max_repairs : int
        Working-set changes allowed.
    x, u, s, nu_, lamx, lamu : ndarray
        Outputs, as for :func:`riccati_ipm_numpy`; the multiplier of a fixed input
        (``ufix``) is returned in ``lamu[..., 0]`` (its sign is free).

    Returns
    -------
    status : int
        :data:`RIC_OPTIMAL` (primal and dual feasible to rounding: exact),
        :data:`RIC_INACCURATE` (feasible to ``1e-9``, relative, only), :data:`RIC_MAX_ITER`
        (repairs exhausted) or :data:`RIC_FAILED` (a working set with dependent rows, an
        infinite bound or a pivot that is not positive definite).
    repairs : int
    """
    return _active_set(Q, S, R, qx, qu, A, B, c, ulo, uhi, ufix, sig, sw, sw2, slo, axl, asl,
                       lo, axu, asu, hi, wu, wx, identify, max_repairs, x, u, s, nu_, lamx,
                       lamu)


def _licq(A, B, atu, atx, sig, axl, asl, axu, asu):
    """Whether the rows at their bounds are independent (see :func:`licq_numpy`)."""
    N = B.shape[0]
    nx = B.shape[1]
    nu = B.shape[2]
    eqm = np.zeros((N + 1, nx), np.bool_)
    for k in range(N + 1):
        for i in range(nx):
            if not sig[k, i]:
                continue
            c = 0
            g1 = 0.0
            s1 = 0.0
            det = 0.0
            for r in range(3):
                if atx[k, i, r]:
                    if r == 0:
                        gx, gs = -axl[k, i], -asl[k, i]
                    elif r == 1:
                        gx, gs = axu[k, i], asu[k, i]
                    else:
                        gx, gs = 0.0, -1.0
                    if c == 0:
                        g1, s1 = gx, gs
                    else:
                        det = abs(g1 * gs - s1 * gx)
                        if not det > 1e-12 * (abs(g1 * gs) + abs(s1 * gx)):
                            return 0  # two rows on (x, σ) that are parallel
                    c += 1
            if c >= 3 or (c == 2 and k == 0):
                return 0  # three rows on (x, σ), or two on σ alone (x_0 is no variable)
            if c == 1 and s1 == 0.0:
                if k == 0:
                    return 0
                eqm[k, i] = True
            if c == 2:
                eqm[k, i] = True  # x fixed: a state equality
    # each stage's equalities on x_{k+1} of full row rank in the free inputs of stage k
    G = np.zeros((nx, nu))
    W = np.zeros((nx, nx))
    L = np.zeros((nx, nx))
    for k in range(N):
        m = 0
        gmax = 0.0
        for i in range(nx):
            if eqm[k + 1, i]:
                for a in range(nu):
                    G[m, a] = 0.0 if atu[k, a] else B[k, i, a]
                    gmax = max(gmax, abs(G[m, a]))
                m += 1
        if m == 0:
            continue
        if m > nu or gmax == 0.0:
            return -1  # carried to the stage before: not decided here
        for i in range(m):
            for j in range(m):
                acc = 0.0
                for a in range(nu):
                    acc += G[i, a] * G[j, a]
                W[i, j] = acc
        # Cholesky with a relative pivot threshold (rank test of G Gᵀ)
        for j in range(m):
            acc = W[j, j]
            for q in range(j):
                acc -= L[j, q] * L[j, q]
            if not acc > 1e-20 * gmax * gmax:
                return -1
            d = np.sqrt(acc)
            L[j, j] = d
            for i in range(j + 1, m):
                acc = W[i, j]
                for q in range(j):
                    acc -= L[i, q] * L[j, q]
                L[i, j] = acc / d
    return 1


def licq_numpy(A, B, atu, atx, sig, axl, asl, axu, asu):
    """Whether the rows of the stage-wise QP at their bounds are linearly independent.

    The dynamics rows are independent (each has its own ``x_{k+1}``); an input at a bound
    or fixed (``atu``, shape (N, nu)) fixes its input; of the L, U and σ rows of a state
    entry at their bounds (``atx``, shape (N+1, nx, 3)), one fixes the slack, two fix the
    slack and the state entry (a state equality) and three are dependent. The state
    equalities on ``x_{k+1}`` are independent of the rest when they have full row rank in
    the free inputs of stage ``k`` (the Jacobian is then block triangular with full-row-rank
    diagonal blocks). Reference implementation; :data:`licq_rows` is the one the package
    uses.

    Returns
    -------
    int
        1 (independent), 0 (dependent) or −1 (not decided by this sufficient test: an
        equality the inputs before it do not move).
    """
    return int(_licq(A, B, atu, atx, sig, axl, asl, axu, asu))


def _compiled():
    """Compile the kernels with numba, on the compiled helpers of :mod:`.riccati`."""
    helpers = dict(HELPERS)
    helpers["_row"] = numba.njit(cache=True, nogil=True, inline="always")(_row)
    helpers["_lq_eq"] = njit(types.FunctionType(_lq_eq.__code__, {**globals(), **helpers},
                                                "_lq_eq"))
    return [njit(types.FunctionType(fn.__code__, {**globals(), **helpers}, fn.__name__))
            for fn in (_active_set, _licq)]


#: :func:`active_set_numpy` and :func:`licq_numpy` compiled (None without numba)
active_set_nb, licq_nb = _compiled() if HAVE_NUMBA else (None, None)
#: the kernels the package uses
active_set = active_set_nb if HAVE_NUMBA else active_set_numpy
licq_rows = licq_nb if HAVE_NUMBA else licq_numpy
