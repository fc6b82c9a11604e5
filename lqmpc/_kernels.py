"""Small compiled kernels for the per-solve hot path (numba), with numpy fallbacks.

numba is the well-kept tool for compiling such loops: on the paper example one numpy call
costs about a microsecond, so a KKT check written as ~40 array operations costs ~30 µs
while the same loop compiled costs ~1 µs. If numba is missing or fails to import, the
numpy implementation (identical semantics, tested against the kernel) is used.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "HAVE_NUMBA",
    "assemble_condensed",
    "condense",
    "condense_numpy",
    "grad_condensed",
    "kkt_dense",
    "kkt_dense_numpy",
    "stage0",
    "stage0_numpy",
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


def kkt_dense_numpy(P, C, q, lo, hi, eq, z, y, nb, tol):
    """Scaled KKT residual, number of weakly active rows and ``½zᵀPz + qᵀz`` (dense data).

    See :func:`lqmpc.mpc._kkt_check` for the definitions.
    """
    Pz = P @ z
    stat = Pz + q
    stat[:nb] += y[:nb]
    stat += C.T @ y[nb:]
    zz = np.concatenate((z[:nb], C @ z))
    absy = np.abs(y)
    ymax = absy.max() if absy.size else 0.0
    scale = 1.0 + max(np.abs(q).max(), ymax)
    d_lo = np.minimum(zz - lo, 1e6)
    d_hi = np.minimum(hi - zz, 1e6)
    zscale = 1.0 + np.abs(z).max()
    r = max(
        np.abs(stat).max() / scale,
        -min(d_lo.min(), d_hi.min(), 0.0) / zscale,
        np.maximum(-y * d_lo, y * d_hi).max() / scale if y.size else 0.0,
    )
    ptol = 1e3 * tol * (1.0 + np.abs(zz))
    weak = (np.minimum(d_lo, d_hi) <= ptol) & (absy <= 1e3 * tol * (1.0 + ymax)) & ~eq
    return float(r), int(np.count_nonzero(weak)), float(0.5 * z @ Pz + q @ z)


try:  # pragma: no cover - exercised when numba is installed (a runtime dependency)
    import numba

    @numba.njit(cache=True, nogil=True)
    def _kkt_score_nb(z, y, q, lo, hi, eq, rowv, stat, nb, tol):  # noqa: D103
        # The acceptance test of kkt_dense_numpy from the row values rowv (z for the nb
        # bounded variables, then C z) and the full stationarity stat = P z + q + yb + Cᵀyg:
        # (residual, number of weakly active rows). Shared by _kkt_dense_nb and the
        # structure-aware check of the compiled learning loop (lqmpc._fused_kernels).
        n = z.size
        mt = rowv.size
        ymax = 0.0
        for i in range(mt):
            a = abs(y[i])
            if a > ymax:
                ymax = a
        qmax = 0.0
        zmax = 0.0
        for i in range(n):
            if abs(q[i]) > qmax:
                qmax = abs(q[i])
            if abs(z[i]) > zmax:
                zmax = abs(z[i])
        scale = 1.0 + max(qmax, ymax)
        thr_y = 1e3 * tol * (1.0 + ymax)
        rprim = 0.0
        comp = 0.0
        nweak = 0
        for i in range(mt):
            v = rowv[i]
            dl = min(v - lo[i], 1e6)
            dh = min(hi[i] - v, 1e6)
            if -dl > rprim:
                rprim = -dl
            if -dh > rprim:
                rprim = -dh
            yi = y[i]
            if yi < 0.0:
                c = -yi * dl
            else:
                c = yi * dh
            if c > comp:
                comp = c
            if (not eq[i]) and abs(yi) <= thr_y and min(dl, dh) <= 1e3 * tol * (1.0 + abs(v)):
                nweak += 1
        smax = 0.0
        for i in range(n):
            if abs(stat[i]) > smax:
                smax = abs(stat[i])
        return max(smax / scale, rprim / (1.0 + zmax), comp / scale), nweak

    @numba.njit(cache=True, nogil=True)
    def _kkt_dense_nb(P, C, q, lo, hi, eq, z, y, nb, tol):  # noqa: D103
        n = z.size
        m = C.shape[0]
        stat = np.empty(n)
        rowv = np.empty(nb + m)
        quad = 0.0
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += P[i, j] * z[j]
            quad += z[i] * (0.5 * acc + q[i])
            stat[i] = acc + q[i]
        for i in range(nb):
            stat[i] += y[i]
            rowv[i] = z[i]
        for r in range(m):
            v = 0.0
            for j in range(n):
                v += C[r, j] * z[j]
            rowv[nb + r] = v
            yr = y[nb + r]
            if yr != 0.0:
                for j in range(n):
                    stat[j] += C[r, j] * yr
        res, nweak = _kkt_score_nb(z, y, q, lo, hi, eq, rowv, stat, nb, tol)
        return res, nweak, quad

    def kkt_dense(P, C, q, lo, hi, eq, z, y, nb, tol):
        """Compiled :func:`kkt_dense_numpy`."""
        r, k, quad = _kkt_dense_nb(P, C, q, lo, hi, eq, z, y, nb, tol)
        return float(r), int(k), float(quad)

    @numba.njit(cache=True, nogil=True)
    def _stage0_nb(lo, hi, w, w2, s):  # noqa: D103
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

    def stage0(lo, hi, w, w2, s):
        """Compiled :func:`stage0_numpy`."""
        a, b, c, cost, weak = _stage0_nb(lo, hi, w, w2, s)
        return a, b, c, float(cost), int(weak)

    @numba.njit(cache=True, nogil=True)
    def _condense_nb(A, B, b, H_l, h_l, f, H_Vf, h_Vf, g, df):  # noqa: D103
        N = df.size
        nx = B.shape[0]
        nu = B.shape[1]
        Apow = np.zeros((N + 1, nx, nx))
        for i in range(nx):
            Apow[0, i, i] = 1.0
        for k in range(1, N + 1):
            for i in range(nx):
                for j in range(nx):
                    acc = 0.0
                    for m in range(nx):
                        acc += A[i, m] * Apow[k - 1, m, j]
                    Apow[k, i, j] = acc
        AkB = np.zeros((N, nx, nu))
        for k in range(N):
            for i in range(nx):
                for j in range(nu):
                    acc = 0.0
                    for m in range(nx):
                        acc += Apow[k, i, m] * B[m, j]
                    AkB[k, i, j] = acc
        Nx = N * nx
        Nu = N * nu
        M = np.zeros((Nx, Nx))
        Gam = np.zeros((Nx, Nu))
        for k in range(N):
            for jb in range(k + 1):
                for i in range(nx):
                    for j in range(nx):
                        M[k * nx + i, jb * nx + j] = Apow[k - jb, i, j]
                    for j in range(nu):
                        Gam[k * nx + i, jb * nu + j] = AkB[k - jb, i, j]
        Phi = np.zeros((Nx, nx))
        for k in range(N):
            for i in range(nx):
                for j in range(nx):
                    Phi[k * nx + i, j] = Apow[k + 1, i, j]
        # cvec_k = A cvec_{k-1} + b
        cvec = np.zeros(Nx)
        for i in range(nx):
            cvec[i] = b[i]
        for k in range(1, N):
            for i in range(nx):
                acc = b[i]
                for m in range(nx):
                    acc += A[i, m] * cvec[(k - 1) * nx + m]
                cvec[k * nx + i] = acc
        # per-stage weights of x_{k+1} (block k): Qb_k
        Qb = np.zeros((N, nx, nx))
        qx = np.zeros(Nx)
        for k in range(N - 1):
            for i in range(nx):
                for j in range(nx):
                    Qb[k, i, j] = g[k + 1] * H_l[i, j]
                qx[k * nx + i] = g[k + 1] * h_l[i] + df[k + 1] * f[i]
        for i in range(nx):
            for j in range(nx):
                Qb[N - 1, i, j] = g[N] * H_Vf[i, j]
            qx[(N - 1) * nx + i] = g[N] * h_Vf[i]
        # QG_k = Qb_k Gam_k  (Gam_k: rows of x_{k+1})
        QG = np.zeros((Nx, Nu))
        for k in range(N):
            for i in range(nx):
                for c in range(Nu):
                    acc = 0.0
                    for m in range(nx):
                        acc += Qb[k, i, m] * Gam[k * nx + m, c]
                    QG[k * nx + i, c] = acc
        Puu = np.zeros((Nu, Nu))
        for r in range(Nu):
            for c in range(r, Nu):
                acc = 0.0
                for t in range(Nx):
                    acc += Gam[t, r] * QG[t, c]
                Puu[r, c] = acc
        # cross terms Sxu: block (x_k, u_k) = g_k Hxu, k = 1..N-1 -> GS[:, u_k] = Gam_{k-1}ᵀ g_k Hxu
        GS = np.zeros((Nu, Nu))
        for k in range(1, N):
            for r in range(Nu):
                for j in range(nu):
                    acc = 0.0
                    for m in range(nx):
                        acc += Gam[(k - 1) * nx + m, r] * H_l[m, nx + j]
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
        # Qc = Qx cvec, q_u, Qs_u, value-constant parts
        Qc = np.zeros(Nx)
        for k in range(N):
            for i in range(nx):
                acc = 0.0
                for m in range(nx):
                    acc += Qb[k, i, m] * cvec[k * nx + m]
                Qc[k * nx + i] = acc
        w = Qc + qx
        q_u = np.zeros(Nu)
        for c in range(Nu):
            acc = 0.0
            for t in range(Nx):
                acc += Gam[t, c] * w[t]
            q_u[c] = acc
        for k in range(N):
            for j in range(nu):
                q_u[k * nu + j] += g[k] * h_l[nx + j] + df[k] * f[nx + j]
        for k in range(1, N):
            for j in range(nu):
                acc = 0.0
                for m in range(nx):
                    acc += H_l[m, nx + j] * cvec[(k - 1) * nx + m]
                q_u[k * nu + j] += g[k] * acc
        Qs_u = np.zeros((Nu, nx))
        for c in range(Nu):
            for j in range(nx):
                acc = 0.0
                for t in range(Nx):
                    acc += QG[t, c] * Phi[t, j]
                Qs_u[c, j] = acc
        for k in range(1, N):
            for jj in range(nu):
                for j in range(nx):
                    acc = 0.0
                    for m in range(nx):
                        acc += H_l[m, nx + jj] * Phi[(k - 1) * nx + m, j]
                    Qs_u[k * nu + jj, j] += g[k] * acc
        for jj in range(nu):
            for j in range(nx):
                Qs_u[jj, j] += H_l[j, nx + jj]
        c0x = 0.0
        for t in range(Nx):
            c0x += 0.5 * cvec[t] * Qc[t] + qx[t] * cvec[t]
        csx = np.zeros(nx)
        for j in range(nx):
            acc = 0.0
            for t in range(Nx):
                acc += Phi[t, j] * w[t]
            csx[j] = acc
        Cssx = np.zeros((nx, nx))
        for k in range(N):
            for i in range(nx):
                for j in range(nx):
                    acc = 0.0
                    for m in range(nx):
                        for l2 in range(nx):
                            acc += Phi[k * nx + m, i] * Qb[k, m, l2] * Phi[k * nx + l2, j]
                    Cssx[i, j] += acc
        return M, Gam, Phi, cvec, Puu, Qs_u, q_u, c0x, csx, Cssx

    @numba.njit(cache=True, nogil=True)
    def grad_condensed(s, U, Phi, Gam, cvec, M, K, yg, rstage, rstate, ns, mu_lb0, mu_ub0,
                       H_l, h_l, f, H_Vf, h_Vf, g, df, out):  # noqa: D103
        """∇θℒ of the condensed solution, all θ fields flattened in canonical order.

        Same quantities as :meth:`lqmpc.mpc.LinearMPC.grad_theta` computed from the
        structured solution (tested equal): states from the condensing maps, μ from the
        state-row duals, χ from the adjoint recursion ``χ = Mᵀ g``.
        """
        N = df.size
        nx = s.size
        nu = U.size // N
        nz = nx + nu
        Nx = N * nx
        x = np.zeros((N + 1, nx))
        for i in range(nx):
            x[0, i] = s[i]
        for t in range(Nx):
            acc = cvec[t]
            for j in range(nx):
                acc += Phi[t, j] * s[j]
            for j in range(N * nu):
                acc += Gam[t, j] * U[j]
            x[t // nx + 1, t % nx] = acc
        u = np.zeros((N, nu))
        for k in range(N):
            for j in range(nu):
                acc = U[k * nu + j]
                if K.shape[0] > 0:
                    for m in range(nx):
                        acc -= K[j, m] * x[k, m]
                u[k, j] = acc
        mu_lb = np.zeros((N + 1, nx))
        mu_ub = np.zeros((N + 1, nx))
        for i in range(nx):
            mu_lb[0, i] = mu_lb0[i]
            mu_ub[0, i] = mu_ub0[i]
        for r in range(ns):
            mu_lb[rstage[r], rstate[r]] = -yg[r]
            mu_ub[rstage[r], rstate[r]] = yg[ns + r]
        # g_k, k = 1..N (index k-1)
        gv = np.zeros(Nx)
        for k in range(1, N):
            for i in range(nx):
                acc = h_l[i]
                for j in range(nx):
                    acc += H_l[i, j] * x[k, j]
                for j in range(nu):
                    acc += H_l[i, nx + j] * u[k, j]
                gv[(k - 1) * nx + i] = g[k] * acc + df[k] * f[i] + mu_ub[k, i] - mu_lb[k, i]
        for i in range(nx):
            acc = h_Vf[i]
            for j in range(nx):
                acc += H_Vf[i, j] * x[N, j]
            gv[(N - 1) * nx + i] = g[N] * acc + mu_ub[N, i] - mu_lb[N, i]
        chi = np.zeros((N, nx))
        for c in range(Nx):
            acc = 0.0
            for t in range(Nx):
                acc += M[t, c] * gv[t]
            chi[c // nx, c % nx] = acc
        # fields in THETA_FIELDS order
        o = 0
        out[o] = 1.0  # V0
        o += 1
        for i in range(nx):  # H_lam
            for j in range(nx):
                out[o] = 0.5 * s[i] * s[j]
                o += 1
        for i in range(nx):  # h_lam
            out[o] = s[i]
            o += 1
        out[o] = 1.0  # c_lam
        o += 1
        z = np.zeros(nz)
        oH = o
        oh = o + nz * nz
        oc = oh + nz
        of = oc + 1
        for q in range(oH, of + nz):
            out[q] = 0.0
        for k in range(N):
            for i in range(nx):
                z[i] = x[k, i]
            for j in range(nu):
                z[nx + j] = u[k, j]
            for i in range(nz):
                for j in range(nz):
                    out[oH + i * nz + j] += 0.5 * g[k] * z[i] * z[j]
                out[oh + i] += g[k] * z[i]
                out[of + i] += df[k] * z[i]
            out[oc] += g[k]
        o = of + nz
        for i in range(nx):  # H_Vf
            for j in range(nx):
                out[o] = 0.5 * g[N] * x[N, i] * x[N, j]
                o += 1
        for i in range(nx):  # h_Vf
            out[o] = g[N] * x[N, i]
            o += 1
        out[o] = g[N]  # c_Vf
        o += 1
        for i in range(nx):  # A
            for j in range(nx):
                acc = 0.0
                for k in range(N):
                    acc += chi[k, i] * x[k, j]
                out[o] = acc
                o += 1
        for i in range(nx):  # B
            for j in range(nu):
                acc = 0.0
                for k in range(N):
                    acc += chi[k, i] * u[k, j]
                out[o] = acc
                o += 1
        for i in range(nx):  # b
            acc = 0.0
            for k in range(N):
                acc += chi[k, i]
            out[o] = acc
            o += 1
        for i in range(nx):  # x_lb
            acc = 0.0
            for k in range(N + 1):
                acc += mu_lb[k, i]
            out[o] = acc
            o += 1
        for i in range(nx):  # x_ub
            acc = 0.0
            for k in range(N + 1):
                acc -= mu_ub[k, i]
            out[o] = acc
            o += 1
        return out

    @numba.njit(cache=True, nogil=True)
    def _chol_cond_nb(Puu, Nu, Lc):  # noqa: D103
        # Lower Cholesky factor of Puu[:Nu, :Nu] into Lc and the condition number
        # (dmax/dmin)² from its diagonal; inf (factor left partial) if Puu is not PD.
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

    @numba.njit(cache=True, nogil=True)
    def _assemble_condensed_nb(A, B, b, H_l, h_l, f, H_Vf, h_Vf, g, df, x_lb, dx_lb, x_ub,
                               dx_ub, rows_x, row_state, w_lin, w_quad, lb_t, ub_t, h_lam,
                               H_lam, consts):  # noqa: D103
        M, Gam, Phi, cvec, Puu, Qs_u, q_u, c0x, csx, Cssx = _condense_nb(
            A, B, b, H_l, h_l, f, H_Vf, h_Vf, g, df
        )
        nx = B.shape[0]
        nu = B.shape[1]
        Nu = Puu.shape[0]
        ns = rows_x.size
        n = Nu + ns
        m = 2 * ns
        P = np.zeros((n, n))
        for i in range(Nu):
            for j in range(Nu):
                P[i, j] = Puu[i, j]
        if consts[4] != 0.0:
            for i in range(ns):
                P[Nu + i, Nu + i] = w_quad[i]
        Qs = np.zeros((n, nx))
        for i in range(Nu):
            for j in range(nx):
                Qs[i, j] = Qs_u[i, j]
        q0 = np.empty(n)
        for i in range(Nu):
            q0[i] = q_u[i]
        for i in range(ns):
            q0[Nu + i] = w_lin[i]
        lo = np.empty(nx)
        hi = np.empty(nx)
        for i in range(nx):
            lo[i] = x_lb[i] + dx_lb[i]
            hi[i] = x_ub[i] + dx_ub[i]
        C = np.zeros((m, n))
        l0 = np.empty(m)
        u0 = np.empty(m)
        Ls = np.empty((m, nx))
        for r in range(ns):
            t = rows_x[r]
            C[r, Nu + r] = 1.0
            C[ns + r, Nu + r] = -1.0
            for j in range(Nu):
                C[r, j] = Gam[t, j]
                C[ns + r, j] = Gam[t, j]
            l0[r] = lo[row_state[r]] - cvec[t]
            l0[ns + r] = -np.inf
            u0[r] = np.inf
            u0[ns + r] = hi[row_state[r]] - cvec[t]
            for j in range(nx):
                Ls[r, j] = -Phi[t, j]
                Ls[ns + r, j] = -Phi[t, j]
        lb = lb_t.copy()
        ub = ub_t.copy()
        # the per-solve maps of QPVectors (see _Common.vectors): bounds first, then rows
        LS_all = np.zeros((n + m, nx))
        lo0 = np.empty(n + m)
        hi0 = np.empty(n + m)
        for i in range(n):
            lo0[i] = lb[i]
            hi0[i] = ub[i]
        for r in range(m):
            lo0[n + r] = l0[r]
            hi0[n + r] = u0[r]
            for j in range(nx):
                LS_all[n + r, j] = Ls[r, j]
        eqV = np.empty(n + m, dtype=np.bool_)
        for i in range(n + m):
            eqV[i] = lo0[i] == hi0[i]
        eqQ = eqV.copy()
        for i in range(nu):
            eqQ[i] = True
        # value constant c0 + csᵀs + ½sᵀCss s (same operations as value_constant)
        c0 = consts[0] + consts[1] + consts[2] * consts[5] + consts[6] * consts[3]
        c0 += c0x
        cs = np.empty(nx)
        Css = np.empty((nx, nx))
        Css_half = np.empty((nx, nx))
        for i in range(nx):
            cs[i] = (h_lam[i] + h_l[i] + df[0] * f[i]) + csx[i]
            for j in range(nx):
                Css[i, j] = (H_lam[i, j] + H_l[i, j]) + Cssx[i, j]
                Css_half[i, j] = 0.5 * Css[i, j]
        # condition of the reduced Hessian from its Cholesky factor (inf: not PD)
        Lc = np.zeros((Nu, Nu))
        cond = _chol_cond_nb(Puu, Nu, Lc)
        return (M, Gam, Phi, cvec, Puu, P, C, q0, Qs, l0, u0, Ls, lb, ub, c0, cs, Css,
                LS_all, lo0, hi0, eqV, eqQ, Css_half, cond)

    def assemble_condensed(*args):
        """Condensing plus the whole per-θ condensed QP in one kernel (see ``CondensedBuilder``).

        Returns ``(M, Gam, Phi, cvec, Puu, P, C, q0, Qs, l0, u0, Ls, lb, ub, c0, cs, Css,
        LS_all, lo0, hi0, eqV, eqQ, Css_half, cond)``; ``cond`` is the condition number of
        ``Puu`` from its Cholesky factor (``inf`` if it is not positive definite).
        """
        return _assemble_condensed_nb(*args)

    def condense(A, B, b, H_l, h_l, f, H_Vf, h_Vf, g, df):
        """Compiled :func:`condense_numpy`."""
        out = _condense_nb(
            np.ascontiguousarray(A), np.ascontiguousarray(B), np.ascontiguousarray(b),
            np.ascontiguousarray(H_l), np.ascontiguousarray(h_l), np.ascontiguousarray(f),
            np.ascontiguousarray(H_Vf), np.ascontiguousarray(h_Vf), g, df,
        )
        return (*out[:7], float(out[7]), out[8], out[9])

    HAVE_NUMBA = True
except Exception:  # noqa: BLE001 - any import/compile problem falls back to numpy
    kkt_dense = kkt_dense_numpy
    stage0 = stage0_numpy
    condense = condense_numpy
    grad_condensed = None
    assemble_condensed = None
    HAVE_NUMBA = False
