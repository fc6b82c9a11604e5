r"""The cost of a general scheme's trajectory recomputed from θ and ``p`` (acceptance test).

The general scheme of :mod:`lqmpc.mpc.general` (stage rows, terminal sets, rates, references,
a disturbance preview): :func:`general_check_numpy` reads the inputs ``u`` and the slacks
``σ`` from the QP's point ``z`` (``z = [u, σ, …]``), takes the states from ``z`` (sparse form,
``x_0..x_N`` from ``ix0``) or simulates them from ``s`` with θ's model and the preview
(condensed form), and returns

* ``J``: ``V_0 + λ_θ(s) + Σ_k [γ^k (l_θ(z_k − r_k) + (u_k − u_{k−1})ᵀR_Δ(u_k − u_{k−1}))
  + d_k fᵀz_k] + γ^N V^f_θ(x_N − r^x_N) + Σ (w σ + ½ w2 σ²)``, and ``scale``, the sum of
  the absolute values of its terms;
* ``dyn``: the largest relative residual of ``x_{k+1} = A x_k + B u_k + b + δ_k`` and of
  ``x_0 = s`` (zero when simulated);
* ``inp``: the largest violation of the per-stage input bounds and of ``u_0 = a``, relative
  to ``max(1, |u|)``.

:func:`general_check_nb` is its compiled twin (tested equal); :data:`general_check` the one
the package uses.
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit

__all__ = ["general_check_numpy", "general_check_nb", "general_check", "general_check_flat_nb"]


def general_check_numpy(s, z, n_u, ix0, simulate, model, refs, cost, stages, a):
    """Compute the check in numpy (the reference implementation; see the module docstring).

    Parameters
    ----------
    s : ndarray (nx,)
        State.
    z : ndarray
        The QP's primal point ``[u (N·nu), σ, x_0..x_N (sparse form only)]``.
    n_u, ix0 : int
        Number of inputs ``N·nu``; first state variable (sparse form).
    simulate : bool
        Condensed form: simulate the states instead of reading them.
    model : tuple
        ``(A, B, b, D)``: θ's model and the preview ``δ`` (N, nx).
    refs : tuple
        ``(XR, UR, UP)``: references (N+1, nx), (N, nu) and ``u_{−1}``.
    cost : tuple
        ``(H, h, f, HV, hV, Hlam, hlam, consts)``, ``consts = [V0 + c_lam, |V0| + |c_lam|,
        c_l, c_Vf]``.
    stages : tuple
        ``(g, df, R, wl, wq, u_lb, u_ub)``: ``γ^k``, weights of ``f``, the rate weight, the
        slack weights (discount included) and the per-stage input bounds (N, nu).
    a : ndarray (nu,)
        ``u_0`` imposed (Qθ), NaN for Vθ.

    Returns
    -------
    J, scale, dyn, inp : float
    """
    A, B, b, D = model
    XR, UR, UP = refs
    H, h, f, HV, hV, Hlam, hlam, consts = cost
    g, df, R, wl, wq, u_lb, u_ub = stages
    N, nu = u_lb.shape
    nx = s.size
    u = z[:n_u].reshape(N, nu)
    sig = z[n_u:n_u + wl.size]
    if simulate:
        x = np.empty((N + 1, nx))
        x[0] = s
        for k in range(N):
            x[k + 1] = A @ x[k] + B @ u[k] + b + D[k]
        dyn = 0.0
    else:
        x = z[ix0:ix0 + (N + 1) * nx].reshape(N + 1, nx)
        res = x[1:] - x[:N] @ A.T - u @ B.T - b - D
        den = np.abs(x[1:]) + np.abs(x[:N]) @ np.abs(A).T + np.abs(u) @ np.abs(B).T \
            + np.abs(b) + np.abs(D)
        rel = np.where(den > 1e-300, np.abs(res) / np.maximum(den, 1e-300),
                       np.where(res != 0, np.inf, 0.0))
        r0 = np.abs(x[0] - s)
        rel0 = np.where(r0 > 0, r0 / np.maximum(np.abs(s), 1e-300), 0.0)
        dyn = float(max(rel.max(initial=0.0), rel0.max(initial=0.0)))
    if not (np.isfinite(x).all() and np.isfinite(u).all() and np.isfinite(sig).all()):
        return np.nan, np.nan, np.inf, np.inf
    Z = np.hstack((x[:N], u))
    DZ = Z - np.hstack((XR[:N], UR))
    aD = np.abs(DZ)
    stage = 0.5 * ((DZ @ H) * DZ).sum(axis=1) + DZ @ h + consts[2]
    stage_abs = 0.5 * ((aD @ np.abs(H)) * aD).sum(axis=1) + aD @ np.abs(h) + abs(consts[2])
    dN = x[N] - XR[N]
    adN = np.abs(dN)
    term = 0.5 * dN @ HV @ dN + hV @ dN + consts[3]
    term_abs = 0.5 * adN @ np.abs(HV) @ adN + np.abs(hV) @ adN + abs(consts[3])
    a_s = np.abs(s)
    DU = u - np.vstack((UP[None, :], u[:N - 1]))
    aU = np.abs(DU)
    rate = ((DU @ R) * DU).sum(axis=1)
    rate_abs = ((aU @ np.abs(R)) * aU).sum(axis=1)
    J = (consts[0] + 0.5 * s @ Hlam @ s + hlam @ s + g[:N] @ (stage + rate) + df @ (Z @ f)
         + g[N] * term + wl @ sig + 0.5 * wq @ (sig * sig))
    scale = (consts[1] + 0.5 * a_s @ np.abs(Hlam) @ a_s + np.abs(hlam) @ a_s
             + g[:N] @ (stage_abs + rate_abs) + df @ (np.abs(Z) @ np.abs(f)) + g[N] * term_abs
             + wl @ np.abs(sig) + 0.5 * wq @ (sig * sig))
    viol = np.maximum(np.maximum(u_lb - u, u - u_ub), 0.0) / np.maximum(np.abs(u), 1.0)
    inp = float(viol.max(initial=0.0))
    if not np.isnan(a).any():
        inp = max(inp, float((np.abs(u[0] - a) / np.maximum(np.abs(a), 1.0)).max()))
    return float(J), float(scale), dyn, inp


def _general_check(s, z, n_u, ix0, simulate, A, B, b, D, XR, UR, UP, H, h, f, HV, hV, Hlam,
                   hlam, consts, g, df, R, wl, wq, u_lb, u_ub, a):  # pragma: no cover - numba
    N, nu = u_lb.shape
    nx = s.size
    nz = nx + nu
    x = np.empty((N + 1, nx))
    dyn = 0.0
    for i in range(nx):
        x[0, i] = s[i] if simulate else z[ix0 + i]
        if not simulate:
            r0 = abs(x[0, i] - s[i])
            if r0 > 0:
                dyn = max(dyn, r0 / max(abs(s[i]), 1e-300))
    for k in range(N):
        for i in range(nx):
            acc = b[i] + D[k, i]
            den = abs(b[i]) + abs(D[k, i])
            for j in range(nx):
                acc += A[i, j] * x[k, j]
                den += abs(A[i, j] * x[k, j])
            for j in range(nu):
                acc += B[i, j] * z[k * nu + j]
                den += abs(B[i, j] * z[k * nu + j])
            if simulate:
                x[k + 1, i] = acc
            else:
                xn = z[ix0 + (k + 1) * nx + i]
                x[k + 1, i] = xn
                r = abs(xn - acc)
                den += abs(xn)
                if den > 1e-300:
                    dyn = max(dyn, r / den)
                elif r != 0:
                    dyn = np.inf
    ns = wl.size
    for i in range(ns):
        if not np.isfinite(z[n_u + i]):
            return np.nan, np.nan, np.inf, np.inf
    for k in range(N + 1):
        for i in range(nx):
            if not np.isfinite(x[k, i]):
                return np.nan, np.nan, np.inf, np.inf
    for i in range(n_u):
        if not np.isfinite(z[i]):
            return np.nan, np.nan, np.inf, np.inf
    J = consts[0]
    scale = consts[1]
    for i in range(nx):
        J += hlam[i] * s[i]
        scale += abs(hlam[i] * s[i])
        for j in range(nx):
            J += 0.5 * s[i] * Hlam[i, j] * s[j]
            scale += 0.5 * abs(s[i] * Hlam[i, j] * s[j])
    dz = np.empty(nz)
    zz = np.empty(nz)
    du = np.empty(nu)
    for k in range(N):
        for i in range(nx):
            zz[i] = x[k, i]
            dz[i] = x[k, i] - XR[k, i]
        for j in range(nu):
            zz[nx + j] = z[k * nu + j]
            dz[nx + j] = z[k * nu + j] - UR[k, j]
            prev = UP[j] if k == 0 else z[(k - 1) * nu + j]
            du[j] = z[k * nu + j] - prev
        st = consts[2]
        sa = abs(consts[2])
        lin = 0.0
        lin_abs = 0.0
        for i in range(nz):
            st += h[i] * dz[i]
            sa += abs(h[i] * dz[i])
            lin += f[i] * zz[i]
            lin_abs += abs(f[i] * zz[i])
            for j in range(nz):
                st += 0.5 * dz[i] * H[i, j] * dz[j]
                sa += 0.5 * abs(dz[i] * H[i, j] * dz[j])
        for i in range(nu):
            for j in range(nu):
                st += du[i] * R[i, j] * du[j]
                sa += abs(du[i] * R[i, j] * du[j])
        J += g[k] * st + df[k] * lin
        scale += g[k] * sa + df[k] * lin_abs
    tm = consts[3]
    ta = abs(consts[3])
    for i in range(nx):
        di = x[N, i] - XR[N, i]
        tm += hV[i] * di
        ta += abs(hV[i] * di)
        for j in range(nx):
            dj = x[N, j] - XR[N, j]
            tm += 0.5 * di * HV[i, j] * dj
            ta += 0.5 * abs(di * HV[i, j] * dj)
    J += g[N] * tm
    scale += g[N] * ta
    for i in range(ns):
        sg = z[n_u + i]
        J += wl[i] * sg + 0.5 * wq[i] * sg * sg
        scale += wl[i] * abs(sg) + 0.5 * wq[i] * sg * sg
    inp = 0.0
    for k in range(N):
        for j in range(nu):
            uk = z[k * nu + j]
            v = max(u_lb[k, j] - uk, uk - u_ub[k, j], 0.0)
            inp = max(inp, v / max(abs(uk), 1.0))
    for j in range(nu):
        if not np.isnan(a[j]):
            inp = max(inp, abs(z[j] - a[j]) / max(abs(a[j]), 1.0))
    return J, scale, dyn, inp


_general_check_nb = njit(_general_check)
#: The compiled check on its arguments one by one (``model``, ``refs``, ``cost`` and
#: ``stages`` unpacked), for the kernels that call it from compiled code
#: (:mod:`lqmpc.kernels.hot_general`).
general_check_flat_nb = _general_check_nb


def general_check_nb(s, z, n_u, ix0, simulate, model, refs, cost, stages, a):
    """:func:`general_check_numpy` in one compiled call (the same numbers to rounding)."""
    A, B, b, D = model
    XR, UR, UP = refs
    H, h, f, HV, hV, Hlam, hlam, consts = cost
    g, df, R, wl, wq, u_lb, u_ub = stages
    return _general_check_nb(s, z, n_u, ix0, simulate, A, B, b, D, XR, UR, UP, H, h, f, HV,
                             hV, Hlam, hlam, consts, g, df, R, wl, wq, u_lb, u_ub, a)


general_check = general_check_nb if HAVE_NUMBA else general_check_numpy
