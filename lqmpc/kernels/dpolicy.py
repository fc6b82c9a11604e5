r"""∇θπθ of a condensed linear MPC solution from its reduced KKT system (``eq:dpolicy_dtheta``).

On the strongly active set of a verified solution of the condensed QP (variables
``z = [U, σ]``, rows ``l ≤ C z ≤ u``), the KKT system ``F(w, θ) = ∇_w ℒθ(w) = 0`` in
``w = (z_F, y_G)`` (free variables, active rows) has the symmetric Jacobian

.. math::

    K = \begin{bmatrix} P_{FF} & C_{GF}^\top \\ C_{GF} & 0 \end{bmatrix},

and the implicit function theorem gives ``∂u_{0,i}/∂θ = −v_iᵀ ∂F/∂θ`` with ``K v_i = e_i``
(one small solve per input, ``nu`` right-hand sides). ``∂F/∂θ = ∇_w ∇θℒ``, so
``v_iᵀ ∂F/∂θ`` is the directional derivative of ``∇θℒ`` (``eq:NMPCVgradient``: bilinear in
the primal-dual point, :meth:`lqmpc.LinearMPC.grad_theta`) along ``v_i`` mapped to the
structured variables: ``δx = Γ δU`` (``δx_0 = 0``), ``δμ`` from the row directions, and
``δχ = Mᵀ δg`` (the adjoint recursion with the constant terms dropped). The data
Jacobian ``∂(QP data)/∂θ`` is never formed entry by entry: its contraction with ``v_i`` is
this directional derivative, for every θ field at once (cost independent of the number of
learnable entries).

Dual convention (:mod:`lqmpc.mpc.qp`): ``y < 0`` at an active lower bound; the paper's
``μ_lb = −y`` of the lower state rows and ``μ_ub = y`` of the upper ones.

:func:`dpolicy_numpy` is the numpy twin of the compiled :func:`dpolicy_nb` (tested equal to
rounding); :data:`dpolicy` is the compiled kernel, or the twin without numba.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.linalg as sla

from ._numba import HAVE_NUMBA, njit

__all__ = ["dpolicy_numpy", "dpolicy_nb", "dpolicy", "dpolicy_point_nb", "active_nb",
           "active_point_nb", "directions_numpy", "point_numpy", "contract_numpy", "DP_OK",
           "DP_SINGULAR"]

#: Statuses of the kernels: the reduced KKT matrix was solved / is (numerically) singular.
DP_OK, DP_SINGULAR = 0, 1

#: A pivot below this fraction of the largest entry of ``K`` makes it singular.
_PIVOT_TOL = 1e-13


def dpolicy_numpy(s, z, yg, act_b, act_g, P, C, Phi, Gam, cvec, M, rstage, rstate, ns,
                  H_l, h_l, f, H_Vf, h_Vf, g, df, out):
    """∂u0/∂θ of every θ field (rows of ``out``, shape ``(nu, n_theta)``); numpy twin.

    ``z``, ``yg``: the condensed primal and the duals of the general rows; ``act_b``,
    ``act_g``: the strongly active simple bounds and rows (:func:`lqmpc.mpc.kkt.active_sets`);
    ``P, C, Phi, Gam, cvec, M``: the condensed QP and its condensing maps; ``rstage``,
    ``rstate``: stage and state of every lower state row (``ns`` of them, the upper rows
    follow). Returns :data:`DP_OK` or :data:`DP_SINGULAR` (``out`` then undefined).
    """
    nu = Gam.shape[1] // df.size
    maps = (Phi, Gam, cvec, M, rstage, rstate, ns, H_l, h_l, f, H_Vf, h_Vf, g, df)
    point = point_numpy(s, z, yg, *maps, True)
    out[:] = 0.0
    status, dirs = directions_numpy(act_b, act_g, P, C, nu, z.size, yg.size)
    for i, dz, dy in dirs:
        out[i] = contract_numpy(point, point_numpy(s, dz, dy, *maps, False), g, df)
    return status


def directions_numpy(act_b, act_g, P, C, nu, n, m):
    """``(status, [(i, δz, δy)])``: ``K v = e_i`` on the active set for every free ``u_{0,i}``.

    ``K = [[P_FF, C_GFᵀ], [C_GF, 0]]`` (free variables ``F``, active rows ``G``), solved by
    LU with partial pivoting and the compiled kernel's singularity test; ``δz``, ``δy`` are
    ``v`` scattered back to the ``n`` variables and ``m`` rows. An input at its bound is
    locally constant (no direction).
    """
    F = np.flatnonzero(~act_b)
    G = np.flatnonzero(act_g)
    nf = F.size
    K = np.zeros((nf + G.size, nf + G.size))
    K[:nf, :nf] = P[np.ix_(F, F)]
    CG = C[np.ix_(G, F)]
    K[nf:, :nf] = CG
    K[:nf, nf:] = CG.T
    rhs = np.zeros((nf + G.size, nu))
    cols = []
    for i in range(nu):
        if not act_b[i]:
            rhs[int(np.searchsorted(F, i)), i] = 1.0
            cols.append(i)
    if not cols:
        return DP_OK, []
    V = np.zeros((0, len(cols)))
    if K.size:  # partial pivoting, the compiled kernel's singularity test
        with warnings.catch_warnings():  # a singular K is a status here, not a warning
            warnings.simplefilter("ignore", sla.LinAlgWarning)
            lu, piv = sla.lu_factor(K, check_finite=False)
        if not np.all(np.abs(np.diag(lu)) > _PIVOT_TOL * np.abs(K).max()):
            return DP_SINGULAR, []
        V = sla.lu_solve((lu, piv), rhs[:, cols], check_finite=False)
    dirs = []
    for c, i in enumerate(cols):
        dz = np.zeros(n)
        dz[F] = V[:nf, c]
        dy = np.zeros(m)
        dy[G] = V[nf:, c]
        dirs.append((i, dz, dy))
    return DP_OK, dirs


def point_numpy(s, z, yg, Phi, Gam, cvec, M, rstage, rstate, ns, H_l, h_l, f, H_Vf, h_Vf,
                g, df, affine):
    """``(x, u, μ_lb, μ_ub, χ)`` of a condensed primal-dual point (``affine``) or direction.

    A direction (``affine=False``) drops the constant terms: ``δx_0 = 0``, ``δx = Γ δU``
    and the adjoint recursion without the cost's linear terms.
    """
    N = df.size
    nx = s.size
    Nu = Gam.shape[1]
    nu = Nu // N
    if affine:
        x = np.vstack([s, (Phi @ s + Gam @ z[:Nu] + cvec).reshape(N, nx)])
    else:
        x = np.vstack([np.zeros(nx), (Gam @ z[:Nu]).reshape(N, nx)])
    u = z[:Nu].reshape(N, nu)
    mu_lb = np.zeros((N + 1, nx))
    mu_ub = np.zeros((N + 1, nx))
    mu_lb[rstage, rstate] = -yg[:ns]
    mu_ub[rstage, rstate] = yg[ns:2 * ns]
    chi = _adjoint_numpy(x, u, mu_lb, mu_ub, M, H_l, h_l, f, H_Vf, h_Vf, g, df, affine)
    return x, u, mu_lb, mu_ub, chi


def contract_numpy(point, direction, g, df):
    """``−D(∇θℒ)[direction]`` at ``point`` (:func:`point_numpy`), every θ field, canonical order."""
    x, u, _, _, chi = point
    dx, du, dmu_lb, dmu_ub, dchi = direction
    N = df.size
    nx = x.shape[1]
    zs = np.hstack([x[:N], u])
    dzs = np.hstack([dx[:N], du])
    gz = g[:N, None] * zs
    gdz = g[:N, None] * dzs
    parts = [
        np.zeros(1), np.zeros(nx * nx), np.zeros(nx), np.zeros(1),
        (0.5 * (gdz.T @ zs + gz.T @ dzs)).ravel(), gdz.sum(axis=0), np.zeros(1),
        df @ dzs,
        (0.5 * g[N] * (np.outer(dx[N], x[N]) + np.outer(x[N], dx[N]))).ravel(),
        g[N] * dx[N], np.zeros(1),
        (dchi.T @ x[:N] + chi.T @ dx[:N]).ravel(), (dchi.T @ u + chi.T @ du).ravel(),
        dchi.sum(axis=0), dmu_lb.sum(axis=0), -dmu_ub.sum(axis=0),
    ]
    return -np.concatenate(parts)


def _adjoint_numpy(x, u, mu_lb, mu_ub, M, H_l, h_l, f, H_Vf, h_Vf, g, df, affine):
    """``χ = Mᵀ g`` of the adjoint recursion (``affine=False``: without constant terms)."""
    N, nx = u.shape[0], x.shape[1]
    zk = np.hstack([x[1:N], u[1:N]])
    gv = np.empty((N, nx))
    gv[: N - 1] = g[1:N, None] * (zk @ H_l[:nx].T)
    gv[N - 1] = g[N] * (H_Vf @ x[N])
    if affine:
        gv[: N - 1] += g[1:N, None] * h_l[:nx] + df[1:N, None] * f[:nx]
        gv[N - 1] += g[N] * h_Vf
    gv += mu_ub[1:] - mu_lb[1:]
    return (M.T @ gv.ravel()).reshape(N, nx)


@njit
def _lu(K, n, piv):  # pragma: no cover - compiled
    """In-place LU factorisation with partial pivoting of ``K[:n, :n]``; False if singular."""
    kmax = 0.0
    for i in range(n):
        for j in range(n):
            kmax = max(kmax, abs(K[i, j]))
    thr = _PIVOT_TOL * kmax
    for j in range(n):
        p = j
        best = abs(K[j, j])
        for i in range(j + 1, n):
            if abs(K[i, j]) > best:
                best = abs(K[i, j])
                p = i
        if not best > thr:
            return False
        piv[j] = p
        if p != j:
            for c in range(n):
                t = K[j, c]
                K[j, c] = K[p, c]
                K[p, c] = t
        d = K[j, j]
        for i in range(j + 1, n):
            li = K[i, j] / d
            K[i, j] = li
            if li != 0.0:
                for c in range(j + 1, n):
                    K[i, c] -= li * K[j, c]
    return True


@njit
def _lu_solve(K, n, piv, b):  # pragma: no cover - compiled
    """``b ← K⁻¹ b`` from the factors of :func:`_lu`."""
    for j in range(n):
        p = piv[j]
        if p != j:
            t = b[j]
            b[j] = b[p]
            b[p] = t
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= K[i, k] * b[k]
        b[i] = acc
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for k in range(i + 1, n):
            acc -= K[i, k] * b[k]
        b[i] = acc / K[i, i]


@njit
def _chi_nb(x, u, mu_lb, mu_ub, M, H_l, h_l, f, H_Vf, h_Vf, g, df, affine,
            chi):  # pragma: no cover - compiled
    """Compiled :func:`_adjoint_numpy` into ``chi`` (shape ``(N, nx)``)."""
    N = u.shape[0]
    nx = x.shape[1]
    nu = u.shape[1]
    Nx = N * nx
    gv = np.empty(Nx)
    for k in range(1, N + 1):
        for i in range(nx):
            acc = 0.0
            if k < N:
                for j in range(nx):
                    acc += H_l[i, j] * x[k, j]
                for j in range(nu):
                    acc += H_l[i, nx + j] * u[k, j]
                val = g[k] * acc
                if affine:
                    val += g[k] * h_l[i] + df[k] * f[i]
            else:
                for j in range(nx):
                    acc += H_Vf[i, j] * x[N, j]
                val = g[N] * acc
                if affine:
                    val += g[N] * h_Vf[i]
            gv[(k - 1) * nx + i] = val + mu_ub[k, i] - mu_lb[k, i]
    for c in range(Nx):
        acc = 0.0
        for t in range(c - c % nx, Nx):  # M is block lower triangular
            acc += M[t, c] * gv[t]
        chi[c // nx, c % nx] = acc


@njit
def _point_nb(s, z, yg, Phi, Gam, cvec, M, rstage, rstate, ns, H_l, h_l, f, H_Vf, h_Vf, g,
              df, affine, x, u, mu_lb, mu_ub, chi):  # pragma: no cover - compiled
    """Compiled :func:`point_numpy` into ``x, u, mu_lb, mu_ub, chi`` (rows ``rstage`` set)."""
    N = df.size
    nx = s.size
    nu = u.shape[1]
    for i in range(nx):
        x[0, i] = s[i] if affine else 0.0
    for t in range(N * nx):
        acc = 0.0
        if affine:
            acc = cvec[t]
            for j in range(nx):
                acc += Phi[t, j] * s[j]
        for j in range((t // nx + 1) * nu):  # Γ is block lower triangular
            acc += Gam[t, j] * z[j]
        x[t // nx + 1, t % nx] = acc
    for k in range(N):
        for j in range(nu):
            u[k, j] = z[k * nu + j]
    for r in range(ns):
        mu_lb[rstage[r], rstate[r]] = -yg[r]
        mu_ub[rstage[r], rstate[r]] = yg[ns + r]
    _chi_nb(x, u, mu_lb, mu_ub, M, H_l, h_l, f, H_Vf, h_Vf, g, df, affine, chi)


@njit
def _factor_nb(act_b, act_g, P, C):  # pragma: no cover - compiled
    """LU of the reduced KKT matrix ``[[P_FF, C_GFᵀ], [C_GF, 0]]`` of the active set.

    Returns ``(ok, K, piv, F, nf, G, ng)``: ``ok`` False when ``K`` is singular.
    """
    n = act_b.size
    F = np.empty(n, np.int64)
    nf = 0
    for i in range(n):
        if not act_b[i]:
            F[nf] = i
            nf += 1
    mrow = act_g.size
    G = np.empty(mrow, np.int64)
    ng = 0
    for r in range(mrow):
        if act_g[r]:
            G[ng] = r
            ng += 1
    nk = nf + ng
    K = np.zeros((nk, nk))
    for a in range(nf):
        for b2 in range(nf):
            K[a, b2] = P[F[a], F[b2]]
    for c in range(ng):
        for a in range(nf):
            v = C[G[c], F[a]]
            K[nf + c, a] = v
            K[a, nf + c] = v
    piv = np.empty(nk, np.int64)
    ok = _lu(K, nk, piv)
    return ok, K, piv, F, nf, G, ng


@njit
def _direction_nb(K, piv, F, nf, G, ng, i, rhs, dz, dy):  # pragma: no cover - compiled
    """``K v = e_i`` from the factors of :func:`_factor_nb`, scattered into ``dz``, ``dy``."""
    nk = nf + ng
    for a in range(nk):
        rhs[a] = 0.0
    for a in range(nf):
        if F[a] == i:
            rhs[a] = 1.0
    _lu_solve(K, nk, piv, rhs)
    for a in range(dz.size):
        dz[a] = 0.0
    for a in range(nf):
        dz[F[a]] = rhs[a]
    for r in range(dy.size):
        dy[r] = 0.0
    for c in range(ng):
        dy[G[c]] = rhs[nf + c]


@njit
def _contract_nb(x, u, chi, dx, du, dmu_lb, dmu_ub, dchi, g, df,
                 row):  # pragma: no cover - compiled
    """Compiled :func:`contract_numpy` into ``row`` (zero on entry)."""
    N = df.size
    nx = x.shape[1]
    nu = u.shape[1]
    nz = nx + nu
    zk = np.empty(nz)
    dzk = np.empty(nz)
    # offsets of the fields in canonical order
    oHl = 1 + nx * nx + nx + 1
    ohl = oHl + nz * nz
    of = ohl + nz + 1
    oHV = of + nz
    ohV = oHV + nx * nx
    oA = ohV + nx + 1
    oB = oA + nx * nx
    ob = oB + nx * nu
    olb = ob + nx
    oub = olb + nx
    for k in range(N):
        for a in range(nx):
            zk[a] = x[k, a]
            dzk[a] = dx[k, a]
        for a in range(nu):
            zk[nx + a] = u[k, a]
            dzk[nx + a] = du[k, a]
        for a in range(nz):
            for b2 in range(nz):
                row[oHl + a * nz + b2] -= 0.5 * g[k] * (dzk[a] * zk[b2] + zk[a] * dzk[b2])
            row[ohl + a] -= g[k] * dzk[a]
            row[of + a] -= df[k] * dzk[a]
    for a in range(nx):
        for b2 in range(nx):
            row[oHV + a * nx + b2] = -0.5 * g[N] * (dx[N, a] * x[N, b2]
                                                    + x[N, a] * dx[N, b2])
            acc = 0.0
            for k in range(N):
                acc += dchi[k, a] * x[k, b2] + chi[k, a] * dx[k, b2]
            row[oA + a * nx + b2] = -acc
        row[ohV + a] = -g[N] * dx[N, a]
        for b2 in range(nu):
            acc = 0.0
            for k in range(N):
                acc += dchi[k, a] * u[k, b2] + chi[k, a] * du[k, b2]
            row[oB + a * nu + b2] = -acc
        acc = 0.0
        for k in range(N):
            acc += dchi[k, a]
        row[ob + a] = -acc
        acc = 0.0
        acc2 = 0.0
        for k in range(N + 1):
            acc += dmu_lb[k, a]
            acc2 += dmu_ub[k, a]
        row[olb + a] = -acc
        row[oub + a] = acc2


@njit
def _workspace_nb(N, nx, nu, nk, n, m):  # pragma: no cover - compiled
    """Work arrays of one direction: ``rhs, δz, δy, δx, δu, δμ_lb, δμ_ub, δχ``."""
    return (np.empty(nk), np.zeros(n), np.zeros(m), np.zeros((N + 1, nx)), np.zeros((N, nu)),
            np.zeros((N + 1, nx)), np.zeros((N + 1, nx)), np.zeros((N, nx)))


@njit
def _clear_nb(out, act_b, nu):  # pragma: no cover - compiled
    """Zero ``out``; whether some ``u_{0,i}`` is free (not at a bound)."""
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            out[i, j] = 0.0
    for i in range(nu):
        if not act_b[i]:
            return True
    return False


@njit
def dpolicy_nb(s, z, yg, act_b, act_g, P, C, Phi, Gam, cvec, M, rstage, rstate, ns, H_l,
               h_l, f, H_Vf, h_Vf, g, df, out):  # pragma: no cover - compiled
    """Compiled :func:`dpolicy_numpy` (same arguments, same meaning)."""
    N = df.size
    nx = s.size
    nu = Gam.shape[1] // N
    x = np.zeros((N + 1, nx))
    u = np.zeros((N, nu))
    mu_lb = np.zeros((N + 1, nx))
    mu_ub = np.zeros((N + 1, nx))
    chi = np.zeros((N, nx))
    _point_nb(s, z, yg, Phi, Gam, cvec, M, rstage, rstate, ns, H_l, h_l, f, H_Vf, h_Vf, g,
              df, True, x, u, mu_lb, mu_ub, chi)
    if not _clear_nb(out, act_b, nu):
        return DP_OK
    ok, K, piv, F, nf, G, ng = _factor_nb(act_b, act_g, P, C)
    if not ok:
        return DP_SINGULAR
    rhs, dz, dy, dx, du, dmu_lb, dmu_ub, dchi = _workspace_nb(N, nx, nu, nf + ng, z.size,
                                                              act_g.size)
    for i in range(nu):
        if act_b[i]:
            continue  # u0_i at its bound: locally constant
        _direction_nb(K, piv, F, nf, G, ng, i, rhs, dz, dy)
        _point_nb(s, dz, dy, Phi, Gam, cvec, M, rstage, rstate, ns, H_l, h_l, f, H_Vf, h_Vf,
                  g, df, False, dx, du, dmu_lb, dmu_ub, dchi)
        _contract_nb(x, u, chi, dx, du, dmu_lb, dmu_ub, dchi, g, df, out[i])
    return DP_OK


@njit
def active_nb(z, y, C, lo, hi, eq, nb, tol, act_b, act_g):  # pragma: no cover - compiled
    """Strongly active simple bounds and rows; the number of weakly active ones.

    Compiled :func:`lqmpc.mpc.kkt.active_sets` (its numpy twin, tested equal): a row is at
    its bound within ``1e3·tol`` (relative to ``1 + |row value|``) and strongly active when
    its multiplier exceeds ``1e3·tol·(1 + max|y|)``; equality rows always are.
    """
    n = z.size
    m = C.shape[0]
    ymax = 0.0
    for i in range(y.size):
        ymax = max(ymax, abs(y[i]))
    ytol = 1e3 * tol * (1.0 + ymax)
    weak = 0
    for i in range(n + m):
        if i < nb:
            v = z[i]
        else:
            v = 0.0
            for j in range(n):
                v += C[i - nb, j] * z[j]
        pt = 1e3 * tol * (1.0 + abs(v))
        at = eq[i] or abs(v - lo[i]) <= pt or abs(v - hi[i]) <= pt
        act = eq[i] or (at and abs(y[i]) > ytol)
        if at and not act:
            weak += 1
        if i < nb:
            act_b[i] = act
        else:
            act_g[i - nb] = act
    return weak


@njit
def active_point_nb(s, z, y, C, LS_all, lo0, hi0, eq, tol, act_b,
                    act_g):  # pragma: no cover - compiled
    """:func:`active_nb` at state ``s``: the bounds ``lo0 + LS_all s``, ``hi0 + LS_all s``."""
    ntot = lo0.size
    lo = np.empty(ntot)
    hi = np.empty(ntot)
    for i in range(ntot):
        sh = 0.0
        for j in range(s.size):
            sh += LS_all[i, j] * s[j]
        lo[i] = lo0[i] + sh
        hi[i] = hi0[i] + sh
    return active_nb(z, y, C, lo, hi, eq, z.size, tol, act_b, act_g)


@njit
def dpolicy_point_nb(s, z, y, P, C, LS_all, lo0, hi0, eq, tol, Phi, Gam, cvec, M, rstage,
                     rstate, ns, H_l, h_l, f, H_Vf, h_Vf, g, df,
                     out):  # pragma: no cover - compiled
    """:func:`dpolicy_nb` of a Vθ(s) point: its bounds and active sets computed here.

    ``LS_all, lo0, hi0, eq``: the affine maps of the bounds in ``s`` (simple bounds first)
    and the equality flags, as :meth:`lqmpc.mpc.qp.QPLayout.vectors` uses them.
    """
    n = z.size
    act_b = np.zeros(n, np.bool_)
    act_g = np.zeros(lo0.size - n, np.bool_)
    active_point_nb(s, z, y, C, LS_all, lo0, hi0, eq, tol, act_b, act_g)
    return dpolicy_nb(s, z, y[n:], act_b, act_g, P, C, Phi, Gam, cvec, M, rstage, rstate,
                      ns, H_l, h_l, f, H_Vf, h_Vf, g, df, out)


dpolicy = dpolicy_nb if HAVE_NUMBA else dpolicy_numpy
