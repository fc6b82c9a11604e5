r"""∇θπθ of a condensed scenario-tree solution from its reduced KKT system (``eq:dpolicy_dtheta``).

The tree's condensed QP (:class:`lqmpc.tree.TreeCondensedBuilder`, variables ``z = [u_shared,
u_tails, σ]``) is ``Σ_i W_i`` times the nominal condensed QP of scenario ``i`` in its
variables ``z_i = S_i z``, with the state-bound rows of every scenario stacked. Its
Lagrangian is therefore ``ℒ = Σ_i W_i ℒ_i(z_i, ŷ_i; θ_i)`` with the scenario duals
``ŷ_i = y_i / W_i`` and the scenario parameters ``θ_i`` (``A_i = A + dA_i``, …; the cost
fields and bounds shared). As in :mod:`lqmpc.kernels.dpolicy`, the implicit function theorem
on the strongly active set gives ``∂u_{0,k}/∂θ = −D(∇θℒ)[v_k]`` with ``K v_k = e_k``
(``K`` the reduced KKT matrix of the *tree's* QP, one small LU), and the directional
derivative of ``∇θℒ`` splits over the scenarios by the chain rule:

* the shared nominal fields collect ``Σ_i W_i D(∇_{θ_i}ℒ_i)[δz_i, δy_i / W_i]`` (each term
  the nominal contraction :func:`lqmpc.kernels.dpolicy.contract_numpy` with the scenario's
  condensing maps ``Φ_i, Γ_i, c_i, M_i``);
* the offsets ``dA_i, dB_i, db_i`` the model part of scenario ``i``'s term alone;
* the logits, ``∂ℒ/∂logit_j = W_j (J_j − Σ_i W_i J_i)`` (``J_i`` the scenario cost, the
  nominal QP objective of ``z_i``), the direction ``W_j (δJ_j − Σ_i W_i δJ_i)`` with
  ``δJ_i = (P_i z_i + q_i)ᵀ δz_i``.

Nothing is formed per θ entry: every θ field of the tree comes out of one contraction per
scenario and input. Dual convention as in :mod:`lqmpc.mpc.qp` (``y < 0`` at an active lower
bound).

:func:`dpolicy_tree_numpy` is the numpy twin of the compiled :func:`dpolicy_tree_nb` (tested
equal to rounding); :func:`dpolicy_tree_point_nb` also finds the active sets.
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit
from .dpolicy import (
    DP_OK,
    DP_SINGULAR,
    _clear_nb,
    _contract_nb,
    _direction_nb,
    _factor_nb,
    _point_nb,
    _workspace_nb,
    active_point_nb,
    contract_numpy,
    directions_numpy,
    point_numpy,
)

__all__ = ["dpolicy_tree_numpy", "dpolicy_tree_nb", "dpolicy_tree_point_nb", "dpolicy_tree",
           "tree_theta_size"]


def tree_theta_size(nx: int, nu: int, n_scenarios: int) -> tuple[int, int]:
    """``(nominal, total)`` sizes of the flat vector of every θ field of the tree."""
    nz = nx + nu
    nominal = 1 + nx * nx + nx + 1 + nz * nz + nz + 1 + nz + nx * nx + nx + 1 \
        + nx * nx + nx * nu + nx + nx + nx
    return nominal, nominal + n_scenarios * (1 + nx * nx + nx * nu + nx)


def _model_offset(nx: int, nu: int) -> int:
    """Offset of ``A`` in the nominal flat vector (``B``, ``b`` follow)."""
    nz = nx + nu
    return 1 + nx * nx + nx + 1 + nz * nz + nz + 1 + nz + nx * nx + nx + 1


def dpolicy_tree_numpy(s, z, yg, act_b, act_g, P, C, vmap, rmap, W, Phi, Gam, cvec, M, Ps,
                       q0s, Qss, rstage, rstate, n1, H_l, h_l, f, H_Vf, h_Vf, g, df, out):
    """∂u0/∂θ of every tree θ field (rows of ``out``, shape ``(nu, n_theta)``); numpy twin.

    ``z``, ``yg``: the tree's condensed primal and the duals of its general rows; ``act_b``,
    ``act_g``: its strongly active simple bounds and rows; ``P, C``: the tree's condensed QP;
    ``vmap[i]``, ``rmap[i]``: scenario ``i``'s variables and rows in the tree's; ``W``: the
    probabilities; ``Phi, Gam, cvec, M, Ps, q0s, Qss``: every scenario's condensing maps and
    nominal condensed Hessian and linear term ``q_i = q0_i + Qs_i s``, stacked on a leading
    axis; ``rstage, rstate, n1``: the nominal lower state rows. The columns of ``out`` are
    the nominal θ fields, then ``logits``, ``dA``, ``dB``, ``db`` (canonical order). Returns
    :data:`DP_OK` or :data:`DP_SINGULAR` (``out`` then undefined).
    """
    ns = W.size
    nx = s.size
    nu = Gam.shape[2] // df.size
    T, _ = tree_theta_size(nx, nu, ns)
    oA = _model_offset(nx, nu)
    nA, nB = nx * nx, nx * nu
    cost = (H_l, h_l, f, H_Vf, h_Vf, g, df)
    maps = [(Phi[j], Gam[j], cvec[j], M[j], rstage, rstate, n1, *cost) for j in range(ns)]
    points = [point_numpy(s, z[vmap[j]], yg[rmap[j]] / W[j], *maps[j], True)
              for j in range(ns)]
    gJ = [Ps[j] @ z[vmap[j]] + q0s[j] + Qss[j] @ s for j in range(ns)]
    out[:] = 0.0
    status, dirs = directions_numpy(act_b, act_g, P, C, nu, z.size, yg.size)
    for i, dz, dy in dirs:
        row = out[i]
        dJ = np.empty(ns)
        for j in range(ns):
            dzj = dz[vmap[j]]
            r = contract_numpy(points[j], point_numpy(s, dzj, dy[rmap[j]] / W[j], *maps[j],
                                                      False), g, df)
            row[:T] += W[j] * r
            oj = T + ns
            row[oj + j * nA: oj + (j + 1) * nA] = W[j] * r[oA: oA + nA]
            oj += ns * nA
            row[oj + j * nB: oj + (j + 1) * nB] = W[j] * r[oA + nA: oA + nA + nB]
            oj += ns * nB
            row[oj + j * nx: oj + (j + 1) * nx] = W[j] * r[oA + nA + nB: oA + nA + nB + nx]
            dJ[j] = gJ[j] @ dzj
        row[T: T + ns] = -W * (dJ - W @ dJ)
    return status


@njit
def dpolicy_tree_nb(s, z, yg, act_b, act_g, P, C, vmap, rmap, W, Phi, Gam, cvec, M, Ps, q0s,
                    Qss, rstage, rstate, n1, H_l, h_l, f, H_Vf, h_Vf, g, df,
                    out):  # pragma: no cover - compiled
    """Compiled :func:`dpolicy_tree_numpy` (same arguments, same meaning)."""
    ns = W.size
    N = df.size
    nx = s.size
    nu = Gam.shape[2] // N
    nz = nx + nu
    nv = vmap.shape[1]
    nr = rmap.shape[1]
    T = 1 + nx * nx + nx + 1 + nz * nz + nz + 1 + nz + nx * nx + nx + 1 \
        + nx * nx + nx * nu + nx + nx + nx
    oA = 1 + nx * nx + nx + 1 + nz * nz + nz + 1 + nz + nx * nx + nx + 1
    nA = nx * nx
    nB = nx * nu
    if not _clear_nb(out, act_b, nu):
        return DP_OK
    # every scenario's primal-dual point and cost gradient
    x = np.zeros((ns, N + 1, nx))
    u = np.zeros((ns, N, nu))
    mu_lb = np.zeros((ns, N + 1, nx))
    mu_ub = np.zeros((ns, N + 1, nx))
    chi = np.zeros((ns, N, nx))
    gJ = np.zeros((ns, nv))
    zj = np.empty(nv)
    yj = np.empty(nr)
    for j in range(ns):
        for a in range(nv):
            zj[a] = z[vmap[j, a]]
        for a in range(nr):
            yj[a] = yg[rmap[j, a]] / W[j]
        _point_nb(s, zj, yj, Phi[j], Gam[j], cvec[j], M[j], rstage, rstate, n1, H_l, h_l, f,
                  H_Vf, h_Vf, g, df, True, x[j], u[j], mu_lb[j], mu_ub[j], chi[j])
        for a in range(nv):
            acc = q0s[j, a]
            for b2 in range(nx):
                acc += Qss[j, a, b2] * s[b2]
            for b2 in range(nv):
                acc += Ps[j, a, b2] * zj[b2]
            gJ[j, a] = acc
    ok, K, piv, F, nf, G, ng = _factor_nb(act_b, act_g, P, C)
    if not ok:
        return DP_SINGULAR
    rhs, dz, dy, dx, du, dmu_lb, dmu_ub, dchi = _workspace_nb(N, nx, nu, nf + ng, z.size,
                                                              act_g.size)
    r = np.empty(T)
    dJ = np.empty(ns)
    for i in range(nu):
        if act_b[i]:
            continue  # u0_i at its bound: locally constant
        _direction_nb(K, piv, F, nf, G, ng, i, rhs, dz, dy)
        row = out[i]
        for j in range(ns):
            for a in range(nv):
                zj[a] = dz[vmap[j, a]]
            for a in range(nr):
                yj[a] = dy[rmap[j, a]] / W[j]
            _point_nb(s, zj, yj, Phi[j], Gam[j], cvec[j], M[j], rstage, rstate, n1, H_l, h_l,
                      f, H_Vf, h_Vf, g, df, False, dx, du, dmu_lb, dmu_ub, dchi)
            for a in range(T):
                r[a] = 0.0
            _contract_nb(x[j], u[j], chi[j], dx, du, dmu_lb, dmu_ub, dchi, g, df, r)
            w = W[j]
            for a in range(T):
                row[a] += w * r[a]
            o = T + ns
            for a in range(nA):
                row[o + j * nA + a] = w * r[oA + a]
            o += ns * nA
            for a in range(nB):
                row[o + j * nB + a] = w * r[oA + nA + a]
            o += ns * nB
            for a in range(nx):
                row[o + j * nx + a] = w * r[oA + nA + nB + a]
            acc = 0.0
            for a in range(nv):
                acc += gJ[j, a] * zj[a]
            dJ[j] = acc
        mean = 0.0
        for j in range(ns):
            mean += W[j] * dJ[j]
        for j in range(ns):
            row[T + j] = -W[j] * (dJ[j] - mean)
    return DP_OK


@njit
def dpolicy_tree_point_nb(s, z, y, P, C, LS_all, lo0, hi0, eq, tol, vmap, rmap, W, Phi, Gam,
                          cvec, M, Ps, q0s, Qss, rstage, rstate, n1, H_l, h_l, f, H_Vf, h_Vf,
                          g, df, out):  # pragma: no cover - compiled
    """:func:`dpolicy_tree_nb` of a Vθ(s) point: its bounds and active sets computed here.

    ``LS_all, lo0, hi0, eq``: as for :func:`lqmpc.kernels.dpolicy.dpolicy_point_nb`.
    """
    n = z.size
    act_b = np.zeros(n, np.bool_)
    act_g = np.zeros(lo0.size - n, np.bool_)
    active_point_nb(s, z, y, C, LS_all, lo0, hi0, eq, tol, act_b, act_g)
    return dpolicy_tree_nb(s, z, y[n:], act_b, act_g, P, C, vmap, rmap, W, Phi, Gam, cvec, M,
                           Ps, q0s, Qss, rstage, rstate, n1, H_l, h_l, f, H_Vf, h_Vf, g, df,
                           out)


dpolicy_tree = dpolicy_tree_nb if HAVE_NUMBA else dpolicy_tree_numpy
