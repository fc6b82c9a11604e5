"""The condensing of the linear MPC (``CondensedBuilder``), written once.

:func:`condense_into` eliminates the predicted states of the linear model and assembles the
whole per-θ condensed QP into preallocated work arrays (:func:`cond_workspace`). The
learning loop of :mod:`lqmpc.kernels.fused` calls it in place; :func:`assemble_condensed` and
:func:`condense` (the scheme's per-θ assembly) allocate a workspace and call the same kernel,
so the per-θ QP is the same everywhere, bit for bit. Sums skip the terms that the
block-triangular structure makes exactly zero (adding ``±0`` to a finite sum changes
nothing). :func:`condense_numpy` and :func:`stage0_numpy` are the numpy twins (used without
numba, and tested against the kernels).
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit

__all__ = [
    "condense_numpy",
    "stage0_numpy",
    "stage0",
    "stage0_nb",
    "chol_cond_nb",
    "cond_workspace",
    "condense_into",
    "condense",
    "assemble_condensed",
]


def condense_numpy(A, B, b, H_l, h_l, f, H_Vf, h_Vf, g, df):
    """Condensing of the linear MPC: eliminate ``x_1..x_N`` (reference implementation).

    With ``x_{1..N} = Phi s + Gam U + cvec`` and the discounted stage costs
    ``g_k (½zᵀH_l z + h_lᵀz) + df_k fᵀz`` (terminal ``g_N(½xᵀH_Vf x + h_Vfᵀx)``), returns
    ``(M, Gam, Phi, cvec, Puu, Qs_u, q_u, c0x, csx, Cssx)``: the block-Toeplitz powers of A,
    the condensing maps, the reduced Hessian, ``∂q/∂s`` and ``q`` of the inputs, and the
    parts of the value constant contributed by the eliminated states.
    """
    N = df.size
    nx, nu = B.shape
    Apow = np.empty((N + 1, nx, nx))
    Apow[0] = np.eye(nx)
    for k in range(1, N + 1):
        Apow[k] = A @ Apow[k - 1]
    M = np.zeros((N * nx, N * nx))
    Gam = np.zeros((N * nx, N * nu))
    AkB = Apow[:N] @ B
    for k in range(N):
        for j in range(k + 1):
            M[k * nx:(k + 1) * nx, j * nx:(j + 1) * nx] = Apow[k - j]
            Gam[k * nx:(k + 1) * nx, j * nu:(j + 1) * nu] = AkB[k - j]
    Phi = Apow[1:].reshape(N * nx, nx)
    cvec = M @ np.tile(b, N)
    Hxx, Hxu, Huu = H_l[:nx, :nx], H_l[:nx, nx:], H_l[nx:, nx:]
    Qx = np.zeros((N * nx, N * nx))
    Sxu = np.zeros((N * nx, N * nu))
    Ru = np.zeros((N * nu, N * nu))
    qx = np.zeros(N * nx)
    qu = np.zeros(N * nu)
    for k in range(N):
        Ru[k * nu:(k + 1) * nu, k * nu:(k + 1) * nu] = g[k] * Huu
        qu[k * nu:(k + 1) * nu] = g[k] * h_l[nx:] + df[k] * f[nx:]
        if k >= 1:
            Qx[(k - 1) * nx:k * nx, (k - 1) * nx:k * nx] = g[k] * Hxx
            Sxu[(k - 1) * nx:k * nx, k * nu:(k + 1) * nu] = g[k] * Hxu
            qx[(k - 1) * nx:k * nx] = g[k] * h_l[:nx] + df[k] * f[:nx]
    Qx[(N - 1) * nx:, (N - 1) * nx:] = g[N] * H_Vf
    qx[(N - 1) * nx:] = g[N] * h_Vf
    QG = Qx @ Gam
    Puu = Gam.T @ QG + Gam.T @ Sxu + Sxu.T @ Gam + Ru
    Puu = 0.5 * (Puu + Puu.T)
    Qs_u = (QG + Sxu).T @ Phi
    Qs_u[:nu] += Hxu.T
    Qc = Qx @ cvec
    q_u = Gam.T @ (Qc + qx) + Sxu.T @ cvec + qu
    c0x = 0.5 * cvec @ Qc + qx @ cvec
    csx = Phi.T @ (Qc + qx)
    Cssx = Phi.T @ Qx @ Phi
    return M, Gam, Phi, cvec, Puu, Qs_u, q_u, float(c0x), csx, Cssx


def stage0_numpy(lo, hi, w, w2, s):
    """Closed-form stage-0 slack ``σ0 = max(0, lo − s, s − hi)``, multipliers, cost, weak count.

    The stage-0 bounds involve no decision variable: ``σ0`` minimises ``wσ + ½w2σ²`` over
    ``σ ≥ max(0, lo − s, s − hi)``; the multiplier of the violated side is ``w + w2 σ0``.
    A state exactly on a bound is weakly active (the subgradient spans ``[0, w]``).
    """
    viol_lo = lo - s
    viol_hi = s - hi
    sigma0 = np.maximum(0.0, np.maximum(viol_lo, viol_hi))
    mu = w + w2 * sigma0
    mu_lb0 = np.where(viol_lo > 0, mu, 0.0)
    mu_ub0 = np.where(viol_hi > 0, mu, 0.0)
    cost = float(w @ sigma0 + 0.5 * (w2 @ sigma0**2))
    tol = 1e-12 * (1.0 + np.abs(s))
    weak = int(np.count_nonzero((np.abs(viol_lo) <= tol) | (np.abs(viol_hi) <= tol)))
    return sigma0, mu_lb0, mu_ub0, cost, weak




@njit
def stage0_nb(lo, hi, w, w2, s):  # pragma: no cover - compiled
    """Compiled :func:`stage0_numpy` (arrays and the cost/weak count as numbers)."""
    n = s.size
    sigma0 = np.zeros(n)
    mu_lb0 = np.zeros(n)
    mu_ub0 = np.zeros(n)
    cost = 0.0
    weak = 0
    for i in range(n):
        vl = lo[i] - s[i]
        vh = s[i] - hi[i]
        sg = max(0.0, vl, vh)
        sigma0[i] = sg
        if vl > 0.0:
            mu_lb0[i] = w[i] + w2[i] * sg
        if vh > 0.0:
            mu_ub0[i] = w[i] + w2[i] * sg
        cost += w[i] * sg + 0.5 * w2[i] * sg * sg
        t = 1e-12 * (1.0 + abs(s[i]))
        if abs(vl) <= t or abs(vh) <= t:
            weak += 1
    return sigma0, mu_lb0, mu_ub0, cost, weak



@njit
def chol_cond_nb(Puu, Nu, Lc):  # pragma: no cover - compiled
    """Lower Cholesky factor of ``Puu[:Nu, :Nu]`` into ``Lc`` and the condition number.

    ``(dmax/dmin)²`` from the factor's diagonal; ``inf`` (factor left partial) if ``Puu``
    is not positive definite.
    """
    dmin = np.inf
    dmax = 0.0
    for j in range(Nu):
        acc = Puu[j, j]
        for k in range(j):
            acc -= Lc[j, k] * Lc[j, k]
        if not acc > 0.0:
            return np.inf
        d = np.sqrt(acc)
        Lc[j, j] = d
        dmin = min(dmin, d)
        dmax = max(dmax, d)
        for i in range(j + 1, Nu):
            acc = Puu[i, j]
            for k in range(j):
                acc -= Lc[i, k] * Lc[j, k]
            Lc[i, j] = acc / d
    return (dmax / dmin) ** 2



@njit
def cond_workspace(nx, nu, N, ns):  # pragma: no cover - compiled
    """Work arrays of :func:`condense_into` (zero where the structure keeps them zero)."""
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

@njit
def condense_into(A, B, b, H_l, h_l, f, H_Vf, h_Vf, g, df, x_lb, dx_lb, x_ub, dx_ub,
                   rows_x, row_state, w_lin, w_quad, lb_t, ub_t, h_lam, H_lam, consts, ws,
                   Lc):  # pragma: no cover - compiled
    """Condense the linear model and assemble the per-θ condensed QP into ``ws``.

    The numbers of :func:`condense_numpy` and of ``CondensedBuilder``'s numpy assembly, with
    the terms the block-triangular structure makes exactly zero left out of every sum.
    ``Lc`` receives the Cholesky factor of ``Puu`` (the condition check). Returns
    ``(c0, cond)``: the value constant (``consts`` plus the eliminated states' part) and the
    condition number of ``Puu`` (``inf`` when it is not positive definite). The arrays are
    in ``ws`` (see :func:`cond_workspace`); ``cend`` (``ws[21]``) gives the rows' nonzero
    input ranges (see :func:`lqmpc.kernels.activeset.row_ends`).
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
    # ---- the condensed QP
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
    cond = chol_cond_nb(Puu, Nu, Lc)
    return c0, cond



_ZERO_CONSTS = np.zeros(7)


def _workspace_views(ws, n, nx):
    """Return the QP's arrays in a :func:`cond_workspace`."""
    (_, _, M, Gam, Phi, cvec, _, _, _, Puu, _, _, _, q_u, Qs_u, csx, Cssx, P, Qs, q0, C,
     _, LS_all, lo0, hi0, eqV, eqQ, cs, Css_half) = ws
    return M, Gam, Phi, cvec, Puu, q_u, Qs_u, csx, Cssx, P, Qs, q0, C, LS_all, lo0, hi0, \
        eqV, eqQ, cs, Css_half


def assemble_condensed(A, B, b, H_l, h_l, f, H_Vf, h_Vf, g, df, x_lb, dx_lb, x_ub, dx_ub,
                       rows_x, row_state, w_lin, w_quad, lb_t, ub_t, h_lam, H_lam, consts):
    """Assemble the per-θ condensed QP (``CondensedBuilder.assemble``) by :func:`condense_into`.

    Returns ``(M, Gam, Phi, cvec, Puu, P, C, q0, Qs, l0, u0, Ls, lb, ub, c0, cs, Css,
    LS_all, lo0, hi0, eqV, eqQ, Css_half, cond)``; ``cond`` is the condition number of
    ``Puu`` from its Cholesky factor (``inf`` if it is not positive definite).
    """
    nx, nu = B.shape
    N = df.size
    ns = rows_x.size
    ws = cond_workspace(nx, nu, N, ns)
    Lc = np.zeros((N * nu, N * nu))
    c0, cond = condense_into(A, B, b, H_l, h_l, f, H_Vf, h_Vf, g, df, x_lb, dx_lb, x_ub,
                             dx_ub, rows_x, row_state, w_lin, w_quad, lb_t, ub_t, h_lam,
                             H_lam, consts, ws, Lc)
    n = N * nu + ns
    (M, Gam, Phi, cvec, Puu, _, _, _, Cssx, P, Qs, q0, C, LS_all, lo0, hi0, eqV, eqQ, cs,
     Css_half) = _workspace_views(ws, n, nx)
    Css = (H_lam + H_l[:nx, :nx]) + Cssx
    return (M, Gam, Phi, cvec, Puu, P, C, q0, Qs, lo0[n:], hi0[n:], LS_all[n:], lo0[:n],
            hi0[:n], c0, cs, Css, LS_all, lo0, hi0, eqV, eqQ, Css_half, cond)


def _condense_compiled(A, B, b, H_l, h_l, f, H_Vf, h_Vf, g, df):
    """Compiled :func:`condense_numpy` (:func:`condense_into` without constraint rows)."""
    c = np.ascontiguousarray
    nx, nu = B.shape
    N = df.size
    Nu = N * nu
    ws = cond_workspace(nx, nu, N, 0)
    zx = np.zeros(nx)
    zi = np.zeros(0, np.int64)
    z0 = np.zeros(0)
    bnd = np.zeros(Nu)
    c0x, _ = condense_into(c(A), c(B), c(b), c(H_l), c(h_l), c(f), c(H_Vf), c(h_Vf), g, df,
                           zx, zx, zx, zx, zi, zi, z0, z0, bnd, bnd, zx, np.zeros((nx, nx)),
                           _ZERO_CONSTS, ws, np.zeros((Nu, Nu)))
    M, Gam, Phi, cvec, Puu, q_u, Qs_u, csx, Cssx = _workspace_views(ws, Nu, nx)[:9]
    return M, Gam, Phi, cvec, Puu, Qs_u, q_u, float(c0x), csx, Cssx


def _stage0_compiled(lo, hi, w, w2, s):
    """Compiled :func:`stage0_numpy`."""
    a, b, c, cost, weak = stage0_nb(lo, hi, w, w2, s)
    return a, b, c, float(cost), int(weak)


if HAVE_NUMBA:  # pragma: no branch - numba is a runtime dependency
    condense = _condense_compiled
    stage0 = _stage0_compiled
else:  # pragma: no cover - exercised only without numba
    condense = condense_numpy
    stage0 = stage0_numpy
    assemble_condensed = None  # type: ignore[assignment]  # noqa: F811
