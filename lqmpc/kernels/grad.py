"""∇θℒ of a condensed linear MPC solution in one compiled kernel (``eq:NMPCQgradient``).

The numpy twin is :meth:`lqmpc.LinearMPC.grad_theta` from the structured solution (tested
equal); without numba :data:`grad_condensed` is None and the scheme uses that path.
"""

from __future__ import annotations

import numpy as np

from ._numba import njit

__all__ = ["grad_condensed"]


@njit
def grad_condensed(s, U, Phi, Gam, cvec, M, K, yg, rstage, rstate, ns, mu_lb0, mu_ub0,
                   H_l, h_l, f, H_Vf, h_Vf, g, df, out):  # pragma: no cover - compiled
    """∇θℒ of the condensed solution, all θ fields flattened in canonical order.

    Same quantities as :meth:`lqmpc.LinearMPC.grad_theta` computed from the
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
