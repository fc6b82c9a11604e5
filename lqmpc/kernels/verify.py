r"""The cost of a returned trajectory, recomputed from θ: the acceptance test's independent half.

A QP backend reports ``½zᵀPz + qᵀz`` plus a constant; that number is only as good as the
condensed or sparse QP data it was computed from (for an unstable model over a long horizon
the condensing loses digits that no KKT residual of the condensed QP can see).
:func:`trajectory_check_numpy` (and its numba twin) recomputes, from the scheme's definition
(``eq:param_nmpc:valuefunction``, the module docstring of :mod:`lqmpc.mpc.linear`) and the
returned primal only — states ``x``, inputs ``u`` and slacks ``σ`` of every scenario — the
quantities the acceptance test of :mod:`lqmpc.mpc.verify` compares:

* ``value``: the cost ``Σ_i W_i J_i(x^i, u^i, σ^i)`` (with shared slacks, the slack cost
  once), and ``scale``, the sum of the absolute values of its terms (the scale a rounding
  error of the cost is relative to);
* ``dyn``: the largest relative residual of the dynamics ``x_{k+1} = A_i x_k + B_i u_k +
  b_i``, each entry relative to the magnitudes of its own terms (invariant to a scaling of
  the states); for the condensed form, whose only variables are the inputs, the states are
  simulated from ``s`` with the model instead (``u_k = v_k − K x_k`` when prestabilised), so
  that the cost is recomputed without the condensing maps;
* ``inp``: the largest relative violation of the input bounds (and of ``u_0 = a`` for Qθ);
* ``soft``: what the violations of the relaxed state bounds ``x̲ − σ ≤ x ≤ x̄ + σ`` are worth
  in the cost, ``Σ (w + w2 σ) · violation`` (the value they hide; it is compared with
  ``scale``, so the test is invariant to a scaling of the states and of the cost).

The primal is read from the QP's point ``z`` by a *layout* (:func:`gather_numpy`): per scenario
the positions of its variables in ``z``, where its inputs, slacks and (sparse form) states
start. :func:`check_point_nb` gathers and checks in one compiled call,
:func:`check_point_numpy` is its numpy twin (tested equal to rounding), and
:data:`check_point` is the one the package uses.
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit

__all__ = ["trajectory_check_numpy", "trajectory_check_nb", "gather_numpy", "check_point_nb",
           "check_point_numpy", "check_point"]

#: Smallest denominator of a relative residual (a residual of exactly zero terms).
_TINY = 1e-300


def _rel(r, den):
    """``|r| / den`` with ``0/0 = 0`` and ``x/0 = inf``."""
    r = np.abs(r)
    return np.where(den > _TINY, r / np.maximum(den, _TINY), np.where(r > 0, np.inf, 0.0))


def trajectory_check_numpy(s, X, U, SIG, K, simulate, model, cost, stages, shared, a):
    """Cost of the trajectories and their relative residuals (reference implementation).

    Parameters
    ----------
    s : ndarray, shape (nx,)
        Initial state.
    X : ndarray, shape (ns, N+1, nx)
        Returned states of every scenario (``X[i, 0] = s``); with ``simulate``, a work
        array that receives the states simulated from ``s`` and the inputs.
    U : ndarray, shape (ns, N, nu)
        Returned inputs of every scenario; with ``simulate`` and a nonzero ``K``, the
        prestabilised inputs ``v`` (overwritten by ``u_k = v_k − K x_k``).
    K : ndarray, shape (nu, nx)
        Prestabilising gain (zeros without prestabilisation).
    simulate : bool
        The QP eliminated the states (condensed form): simulate them with the model from
        ``s`` and the inputs instead of reading them (the dynamics residual is then zero).
    SIG : ndarray, shape (ns, N+1, nx)
        Returned slacks of every scenario (zero where a stage or state has no bound).
    model : tuple
        ``(A, B, b, W, lo, hi)``: scenario models of shapes ``(ns, nx, nx)``,
        ``(ns, nx, nu)``, ``(ns, nx)``, their weights ``W`` (``[1.0]`` for the nominal
        scheme) and the effective state bounds ``x̲ + θ.x_lb``, ``x̄ + θ.x_ub`` (``±inf``
        where unbounded).
    cost : tuple
        ``(H_l, h_l, f, H_Vf, h_Vf, H_lam, h_lam, consts)``: θ's cost fields, with
        ``consts = [c_l, c_Vf, V0 + c_lam, |V0| + |c_lam|]``.
    stages : tuple
        ``(g, df, wl, wq, u_lb, u_ub)``: ``γ^k`` (k = 0..N), the weights of ``f`` per
        stage, the ℓ1 and quadratic slack weights per stage of shape ``(N+1, nx)`` (discount
        included; zero rows for the stages without state bounds) and the hard input bounds.
    shared : bool
        One slack per stage for all scenarios: its cost counts once (from scenario 0).
    a : ndarray, shape (nu,)
        The imposed ``u_0`` of Qθ, or NaN for Vθ.

    Returns
    -------
    value, scale, dyn, inp, soft : float
        See the module docstring (NaN, NaN, inf, inf, inf when something is not finite).
    """
    A, B, b, W, lo, hi = model
    H_l, h_l, f, H_Vf, h_Vf, H_lam, h_lam, consts = cost
    g, df, wl, wq, u_lb, u_ub = stages
    c_l, c_Vf = consts[0], consts[1]
    ns, N1, nx = X.shape
    N = N1 - 1
    if simulate:
        for i in range(ns):
            X[i, 0] = s
            for k in range(N):
                U[i, k] = U[i, k] - K @ X[i, k]
                X[i, k + 1] = A[i] @ X[i, k] + B[i] @ U[i, k] + b[i]
    if not (np.isfinite(X).all() and np.isfinite(U).all() and np.isfinite(SIG).all()):
        return np.nan, np.nan, np.inf, np.inf, np.inf
    abs_s = np.abs(s)
    value = consts[2] + 0.5 * s @ H_lam @ s + h_lam @ s
    scale = consts[3] + 0.5 * abs_s @ np.abs(H_lam) @ abs_s + np.abs(h_lam) @ abs_s
    dyn = 0.0
    inp = 0.0
    soft = 0.0
    slack = 0.0
    aH, ah, af = np.abs(H_l), np.abs(h_l), np.abs(f)
    has = (wl > 0) | (wq > 0)
    for i in range(ns):
        x, u, sig = X[i], U[i], SIG[i]
        z = np.hstack((x[:N], u))
        az = np.abs(z)
        quad = 0.5 * np.einsum("ki,ij,kj->k", z, H_l, z) + z @ h_l + c_l
        quad_abs = 0.5 * np.einsum("ki,ij,kj->k", az, aH, az) + az @ ah + abs(c_l)
        xN = x[N]
        term = 0.5 * xN @ H_Vf @ xN + h_Vf @ xN + c_Vf
        term_abs = 0.5 * np.abs(xN) @ np.abs(H_Vf) @ np.abs(xN) + np.abs(h_Vf) @ np.abs(xN) \
            + abs(c_Vf)
        Ji = g[:N] @ quad + df @ (z @ f) + g[N] * term
        Si = g[:N] @ quad_abs + df @ (az @ af) + g[N] * term_abs
        value += W[i] * Ji
        scale += W[i] * Si
        sl = float(np.sum(wl * sig + 0.5 * wq * sig * sig))
        if not shared:
            slack += W[i] * sl
        elif i == 0:
            slack = sl
        viol = np.where(has, np.maximum(0.0, np.maximum(lo - sig - x, x - sig - hi)), 0.0)
        soft_i = float(np.sum((wl + wq * sig) * viol))
        soft = max(soft, soft_i) if shared else soft + W[i] * soft_i
        if not simulate:
            pred = x[:N] @ A[i].T + u @ B[i].T + b[i]
            den = np.abs(x[:N]) @ np.abs(A[i]).T + np.abs(u) @ np.abs(B[i]).T \
                + np.abs(b[i]) + np.abs(x[1:])
            dyn = max(dyn, float(_rel(x[1:] - pred, den).max(initial=0.0)))
        mag = np.abs(u) + np.where(np.isfinite(u_lb), np.abs(u_lb), 0.0) \
            + np.where(np.isfinite(u_ub), np.abs(u_ub), 0.0)
        uv = np.maximum(0.0, np.maximum(u_lb - u, u - u_ub))
        if not np.isnan(a[0]):  # Qθ: u_0 = a
            uv[0] = np.maximum(uv[0], np.abs(u[0] - a))
            mag[0] = np.maximum(mag[0], np.abs(a) + np.abs(u[0]))
        inp = max(inp, float(_rel(uv, mag).max(initial=0.0)))
    value += slack
    scale += slack
    return float(value), float(scale), dyn, inp, soft


@njit
def trajectory_check_nb(s, X, U, SIG, K, simulate, model, cost, stages, shared,
                        a):  # pragma: no cover - compiled
    """Compiled :func:`trajectory_check_numpy` (same definitions, loops instead of arrays)."""
    A, B, b, W, lo, hi = model
    H_l, h_l, f, H_Vf, h_Vf, H_lam, h_lam, consts = cost
    g, df, wl, wq, u_lb, u_ub = stages
    c_l, c_Vf = consts[0], consts[1]
    ns, N1, nx = X.shape
    N = N1 - 1
    nu = U.shape[2]
    nz = nx + nu
    if simulate:
        for i in range(ns):
            for j in range(nx):
                X[i, 0, j] = s[j]
            for k in range(N):
                for j in range(nu):
                    acc = U[i, k, j]
                    for c in range(nx):
                        acc -= K[j, c] * X[i, k, c]
                    U[i, k, j] = acc
                for j in range(nx):
                    acc = b[i, j]
                    for c in range(nx):
                        acc += A[i, j, c] * X[i, k, c]
                    for c in range(nu):
                        acc += B[i, j, c] * U[i, k, c]
                    X[i, k + 1, j] = acc
    for i in range(ns):
        for k in range(N1):
            for j in range(nx):
                if not (np.isfinite(X[i, k, j]) and np.isfinite(SIG[i, k, j])):
                    return np.nan, np.nan, np.inf, np.inf, np.inf
        for k in range(N):
            for j in range(nu):
                if not np.isfinite(U[i, k, j]):
                    return np.nan, np.nan, np.inf, np.inf, np.inf
    value = consts[2]
    scale = consts[3]
    for r in range(nx):
        acc = 0.0
        acca = 0.0
        for c in range(nx):
            acc += H_lam[r, c] * s[c]
            acca += abs(H_lam[r, c]) * abs(s[c])
        value += 0.5 * s[r] * acc + h_lam[r] * s[r]
        scale += 0.5 * abs(s[r]) * acca + abs(h_lam[r]) * abs(s[r])
    dyn = 0.0
    inp = 0.0
    soft = 0.0
    slack = 0.0
    z = np.empty(nz)
    for i in range(ns):
        Ji = 0.0
        Si = 0.0
        for k in range(N):
            for j in range(nx):
                z[j] = X[i, k, j]
            for j in range(nu):
                z[nx + j] = U[i, k, j]
            q = 0.0
            qa = 0.0
            lin = 0.0
            lina = 0.0
            for r in range(nz):
                acc = 0.0
                acca = 0.0
                for c in range(nz):
                    acc += H_l[r, c] * z[c]
                    acca += abs(H_l[r, c]) * abs(z[c])
                q += 0.5 * z[r] * acc + h_l[r] * z[r]
                qa += 0.5 * abs(z[r]) * acca + abs(h_l[r]) * abs(z[r])
                lin += f[r] * z[r]
                lina += abs(f[r]) * abs(z[r])
            Ji += g[k] * (q + c_l) + df[k] * lin
            Si += g[k] * (qa + abs(c_l)) + df[k] * lina
        t = 0.0
        ta = 0.0
        for r in range(nx):
            acc = 0.0
            acca = 0.0
            for c in range(nx):
                acc += H_Vf[r, c] * X[i, N, c]
                acca += abs(H_Vf[r, c]) * abs(X[i, N, c])
            t += 0.5 * X[i, N, r] * acc + h_Vf[r] * X[i, N, r]
            ta += 0.5 * abs(X[i, N, r]) * acca + abs(h_Vf[r]) * abs(X[i, N, r])
        Ji += g[N] * (t + c_Vf)
        Si += g[N] * (ta + abs(c_Vf))
        value += W[i] * Ji
        scale += W[i] * Si
        sl = 0.0
        sv = 0.0
        for k in range(N1):
            for j in range(nx):
                sg = SIG[i, k, j]
                sl += wl[k, j] * sg + 0.5 * wq[k, j] * sg * sg
                if wl[k, j] > 0.0 or wq[k, j] > 0.0:
                    v = X[i, k, j]
                    e = max(0.0, lo[j] - sg - v, v - sg - hi[j])
                    sv += (wl[k, j] + wq[k, j] * sg) * e
        if not shared:
            slack += W[i] * sl
            soft += W[i] * sv
        else:
            if i == 0:
                slack = sl
            soft = max(soft, sv)
        for k in range(N):
            for j in range(nx):
                if simulate:
                    break
                p = b[i, j]
                den = abs(b[i, j]) + abs(X[i, k + 1, j])
                for c in range(nx):
                    p += A[i, j, c] * X[i, k, c]
                    den += abs(A[i, j, c]) * abs(X[i, k, c])
                for c in range(nu):
                    p += B[i, j, c] * U[i, k, c]
                    den += abs(B[i, j, c]) * abs(U[i, k, c])
                r = abs(X[i, k + 1, j] - p)
                if den > _TINY:
                    rel = r / den
                elif r > 0.0:
                    rel = np.inf
                else:
                    rel = 0.0
                if rel > dyn:
                    dyn = rel
            for j in range(nu):
                v = U[i, k, j]
                mag = abs(v)
                if np.isfinite(u_lb[j]):
                    mag += abs(u_lb[j])
                if np.isfinite(u_ub[j]):
                    mag += abs(u_ub[j])
                viol = max(0.0, u_lb[j] - v, v - u_ub[j])
                if k == 0 and not np.isnan(a[0]):
                    viol = max(viol, abs(v - a[j]))
                    mag = max(mag, abs(a[j]) + abs(v))
                if viol > 0.0:
                    rel = viol / mag if mag > _TINY else np.inf
                    if rel > inp:
                        inp = rel
    value += slack
    scale += slack
    return value, scale, dyn, inp, soft


def gather_numpy(s, z, layout, sigma0, N, nx, nu):
    """``(X, U, SIG, simulate)`` of every scenario from the QP point ``z``.

    ``layout = (vmap, n_u, sig_k, sig_j, x_off)``: row ``i`` of ``vmap`` holds the positions
    in ``z`` of scenario ``i``'s variables (its nominal QP's), whose first ``n_u`` are the
    inputs, the next ``sig_k.size`` the slacks of stage ``sig_k[t]``, state ``sig_j[t]``, and,
    from ``x_off`` on, the states ``x_1..x_N`` (``x_off < 0``: a condensed QP, the states are
    simulated). ``sigma0`` is the closed-form stage-0 slack.
    """
    vmap, n_u, sig_k, sig_j, x_off = layout
    ns = vmap.shape[0]
    X = np.empty((ns, N + 1, nx))
    U = np.empty((ns, N, nu))
    SIG = np.zeros((ns, N + 1, nx))
    for i in range(ns):
        zi = z[vmap[i]]
        U[i] = zi[:n_u].reshape(N, nu)
        SIG[i, sig_k, sig_j] = zi[n_u:n_u + sig_k.size]
        SIG[i, 0] = sigma0
        X[i, 0] = s
        if x_off >= 0:
            X[i, 1:] = zi[x_off:x_off + N * nx].reshape(N, nx)
    return X, U, SIG, x_off < 0


def check_point_numpy(s, z, layout, K, sigma0, model, cost, stages, shared, a):
    """:func:`gather_numpy` then :func:`trajectory_check_numpy` (see those)."""
    A, B = model[0], model[1]
    N = stages[1].size
    X, U, SIG, simulate = gather_numpy(s, z, layout, sigma0, N, A.shape[1], B.shape[2])
    return trajectory_check_numpy(s, X, U, SIG, K, simulate, model, cost, stages, shared, a)


@njit
def check_point_nb(s, z, layout, K, sigma0, model, cost, stages, shared,
                   a):  # pragma: no cover - compiled
    """Compiled :func:`check_point_numpy`."""
    vmap, n_u, sig_k, sig_j, x_off = layout
    A, B = model[0], model[1]
    N = stages[1].size
    nx = A.shape[1]
    nu = B.shape[2]
    ns = vmap.shape[0]
    X = np.empty((ns, N + 1, nx))
    U = np.empty((ns, N, nu))
    SIG = np.zeros((ns, N + 1, nx))
    for i in range(ns):
        for t in range(n_u):
            U[i, t // nu, t % nu] = z[vmap[i, t]]
        for t in range(sig_k.size):
            SIG[i, sig_k[t], sig_j[t]] = z[vmap[i, n_u + t]]
        for j in range(nx):
            SIG[i, 0, j] = sigma0[j]
            X[i, 0, j] = s[j]
        if x_off >= 0:
            for t in range(N * nx):
                X[i, 1 + t // nx, t % nx] = z[vmap[i, x_off + t]]
    return trajectory_check_nb(s, X, U, SIG, K, x_off < 0, model, cost, stages, shared, a)


#: The implementation the package uses (compiled when numba is installed). The arrays must be
#: C-contiguous float64 (as :mod:`lqmpc.mpc.verify` prepares them).
check_point = check_point_nb if HAVE_NUMBA else check_point_numpy
