"""The public hot path of the condensed scheme: before and after the solver, one call each.

A Vθ/Qθ solve of the condensed QP (:mod:`lqmpc.mpc.hot`) takes

* :func:`hot_pre_nb` before the backend: the per-solve QP vectors of
  :meth:`lqmpc.mpc.qp.QPLayout.vectors` (``q = q0 + Qs s``, the row bounds ``lo0 + LS s``,
  ``hi0 + LS s`` with ``u_0 = a`` for Qθ, the value constant ``c0 + sᵀ(cs + ½Css s)``) and
  the closed-form stage-0 slack of :func:`lqmpc.kernels.condense.stage0_nb`;
* :func:`hot_post_nb` after it: the KKT check of :func:`lqmpc.kernels.kkt.kkt_ranges` over
  whole rows, the relative stationarity and duality gap of
  :func:`lqmpc.kernels.kkt.kkt_relative_nb` and the trajectory check of
  :func:`lqmpc.kernels.verify.check_point_nb` — every number of the acceptance test of
  :mod:`lqmpc.mpc.verify`, which the caller judges with the same thresholds.

Both call the same kernels (and the products the same BLAS routines, ``np.dot``) as the
step-by-step path, so their numbers are the same bit for bit; they only save the Python
calls between them. :func:`hot_pre_numpy` and :func:`hot_post_numpy` are the numpy twins.
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit
from .activeset import AS_OPTIMAL, as_solve_ws
from .condense import stage0_nb, stage0_numpy
from .kkt import kkt_dense_numpy, kkt_ranges, kkt_relative_nb, kkt_relative_numpy
from .verify import check_point_nb, check_point_numpy

__all__ = ["HAVE_NUMBA", "hot_as_nb", "hot_pre_nb", "hot_pre_numpy", "hot_post_nb",
           "hot_post_numpy", "hot_pre", "hot_post"]


def hot_pre_numpy(s, a, is_q, q0, Qs, LS, lo0, hi0, c0, cs, Css_half, blo, bhi, w, w2, cx0,
                  q, lo, hi, st):
    """Fill ``q``, ``lo``, ``hi`` and ``st = [σ0; μlb0; μub0]``; return ``(const, cost0, weak0)``.

    Parameters
    ----------
    s : ndarray, shape (nx,)
        State.
    a : ndarray, shape (nu,)
        The imposed ``u_0`` of Qθ (read only when ``is_q``).
    is_q : bool
        Qθ (``u_0 = a``: the first ``nu`` rows get ``lo = hi = a + (LS s)[:nu]``).
    q0, Qs, LS, lo0, hi0, c0, cs, Css_half : ndarray or float
        The per-θ maps of :meth:`lqmpc.mpc.qp.QPLayout.vectors` (``LS``: ``extra["LS_all"]``,
        ``lo0``/``hi0``: the bounds at ``s = 0``, ``Css_half = ½ Css``).
    blo, bhi : ndarray, shape (nx,)
        Effective state bounds ``x̲ + θ.x_lb``, ``x̄ + θ.x_ub`` (stage 0).
    w, w2 : ndarray, shape (nx,)
        Slack weights of stage 0.
    cx0 : bool
        The stage-0 bounds are imposed (else ``σ0 = μ0 = 0``, cost 0, no weak row).
    q, lo, hi, st : ndarray
        Outputs, shapes ``(n,)``, ``(n_b + m,)`` twice and ``(3, nx)``.
    """
    q[:] = q0 + Qs @ s
    sh = LS @ s
    lo[:] = lo0 + sh
    hi[:] = hi0 + sh
    if is_q:
        nu = a.size
        a0 = a + sh[:nu]
        lo[:nu] = a0
        hi[:nu] = a0
    const = c0 + s @ (cs + Css_half @ s)
    if not cx0:
        st[:] = 0.0
        return float(const), 0.0, 0
    sigma0, mu_lb0, mu_ub0, cost, weak = stage0_numpy(blo, bhi, w, w2, s)
    st[0] = sigma0
    st[1] = mu_lb0
    st[2] = mu_ub0
    return float(const), float(cost), int(weak)


@njit
def hot_pre_nb(s, a, is_q, q0, Qs, LS, lo0, hi0, c0, cs, Css_half, blo, bhi, w, w2, cx0, q,
               lo, hi, st):  # pragma: no cover - compiled
    """Compiled :func:`hot_pre_numpy` (the products by ``np.dot``, numpy's BLAS routines)."""
    qs = np.dot(Qs, s)
    for i in range(q.size):
        q[i] = q0[i] + qs[i]
    sh = np.dot(LS, s)
    for i in range(lo.size):
        lo[i] = lo0[i] + sh[i]
        hi[i] = hi0[i] + sh[i]
    if is_q:
        for i in range(a.size):
            a0 = a[i] + sh[i]
            lo[i] = a0
            hi[i] = a0
    const = c0 + np.dot(s, cs + np.dot(Css_half, s))
    if not cx0:
        st[:] = 0.0
        return const, 0.0, 0
    sigma0, mu_lb0, mu_ub0, cost, weak = stage0_nb(blo, bhi, w, w2, s)
    for i in range(s.size):
        st[0, i] = sigma0[i]
        st[1, i] = mu_lb0[i]
        st[2, i] = mu_ub0[i]
    return const, cost, weak


def hot_post_numpy(P, C, q, lo, hi, eq, z, y, nb, tol, s, vmap, n_u, sig_k, sig_j,
                   x_off, K, sigma0, A, B, b, W, mlo, mhi, H_l, h_l, f, H_Vf, h_Vf, H_lam,
                   h_lam, consts, g, df, wl, wq, u_lb, u_ub, shared, a):
    """Every number of the verification of a point ``(z, y)`` of the dense QP.

    Returns ``(z_finite, residual, n_weak, quad, stationarity, gap, J, scale, dyn, inp,
    soft)``: whether ``z`` is finite, :func:`lqmpc.kernels.kkt.kkt_dense_numpy`,
    :func:`lqmpc.kernels.kkt.kkt_relative_numpy` and
    :func:`lqmpc.kernels.verify.check_point_numpy` (whose arguments are the unpacked tuples
    ``layout``, ``model``, ``cost`` and ``stages`` of :func:`lqmpc.mpc.verify.accept`).
    """
    zfin = bool(np.isfinite(z).all())
    res, nweak, quad = kkt_dense_numpy(P, C, q, lo, hi, eq, z, y, nb, tol)
    stat, gap = kkt_relative_numpy(P, C, q, lo, hi, z, y, nb)
    J, scale, dyn, inp, soft = check_point_numpy(
        s, z, (vmap, n_u, sig_k, sig_j, x_off), K, sigma0, (A, B, b, W, mlo, mhi),
        (H_l, h_l, f, H_Vf, h_Vf, H_lam, h_lam, consts), (g, df, wl, wq, u_lb, u_ub), shared, a)
    return zfin, res, nweak, quad, stat, gap, J, scale, dyn, inp, soft


@njit
def hot_post_nb(P, C, q, lo, hi, eq, z, y, nb, tol, s, vmap, n_u, sig_k, sig_j, x_off,
                K, sigma0, A, B, b, W, mlo, mhi, H_l, h_l, f, H_Vf, h_Vf, H_lam, h_lam, consts,
                g, df, wl, wq, u_lb, u_ub, shared, a):  # pragma: no cover - compiled
    """Compiled :func:`hot_post_numpy` (the same kernels as the step-by-step path)."""
    n = z.size
    m = C.shape[0]
    work = np.empty(2 * n + m)
    zfin = True
    for i in range(n):
        if not np.isfinite(z[i]):
            zfin = False
    p_lo = np.zeros(n, np.int64)
    p_hi = np.full(n, n, np.int64)
    c_lo = np.zeros(m, np.int64)
    c_hi = np.full(m, n, np.int64)
    res, nweak, quad = kkt_ranges(P, C, q, lo, hi, eq, z, y, nb, tol, p_lo, p_hi, c_lo, c_hi,
                                  c_lo, c_lo, work)
    stat, gap = kkt_relative_nb(P, C, q, lo, hi, z, y, nb)
    J, scale, dyn, inp, soft = check_point_nb(
        s, z, (vmap, n_u, sig_k, sig_j, x_off), K, sigma0, (A, B, b, W, mlo, mhi),
        (H_l, h_l, f, H_Vf, h_Vf, H_lam, h_lam, consts), (g, df, wl, wq, u_lb, u_ub), shared, a)
    return zfin, res, nweak, quad, stat, gap, J, scale, dyn, inp, soft


@njit
def hot_as_nb(s, a, is_q, q0, Qs, LS, lo0, hi0, c0, cs, Css_half, blo, bhi, w, w2, cx0, q, lo,
              hi, st, P, C, cend, fx, pos, max_iter, n_repair, ws, z, y, eq, tol, vmap, n_u,
              sig_k, sig_j, x_off, K, A, B, b, W, mlo, mhi, H_l, h_l, f, H_Vf, h_Vf, H_lam,
              h_lam, consts, g, df, wl, wq, u_lb, u_ub, shared):  # pragma: no cover - compiled
    """:func:`hot_pre_nb`, the active-set solve and :func:`hot_post_nb` in one call.

    The solve is :func:`lqmpc.kernels.activeset.as_solve_ws` of the condensed QP (``P``,
    ``C``, ``cend``; working set ``fx``, ``pos`` and workspace ``ws``, updated in place),
    filling ``z`` and ``y``. Returns ``(const, cost0, weak0, status, iterations)`` followed by
    :func:`hot_post_nb`'s numbers (``z_finite`` False, residual ``inf`` when the solve did
    not reach :data:`~lqmpc.kernels.activeset.AS_OPTIMAL`). The numpy path is the
    step-by-step one (:func:`hot_pre_numpy`, the solver, :func:`hot_post_numpy`).
    """
    const, cost0, weak0 = hot_pre_nb(s, a, is_q, q0, Qs, LS, lo0, hi0, c0, cs, Css_half, blo,
                                     bhi, w, w2, cx0, q, lo, hi, st)
    Nu = n_u
    ns = sig_k.size
    code, it = as_solve_ws(P, C, cend, q, lo, hi, Nu, ns, fx, pos, max_iter, z, y, n_repair,
                           ws)
    if code != AS_OPTIMAL:
        return (const, cost0, weak0, code, it, False, np.inf, 0, np.nan, np.inf, np.inf,
                np.nan, np.nan, np.inf, np.inf, np.inf)
    zfin, res, nweak, quad, stat, gap, J, scale, dyn, inp, soft = hot_post_nb(
        P, C, q, lo, hi, eq, z, y, z.size, tol, s, vmap, n_u, sig_k, sig_j, x_off, K, st[0],
        A, B, b, W, mlo, mhi, H_l, h_l, f, H_Vf, h_Vf, H_lam, h_lam, consts, g, df, wl, wq,
        u_lb, u_ub, shared, a)
    return (const, cost0, weak0, code, it, zfin, res, nweak, quad, stat, gap, J, scale, dyn,
            inp, soft)


#: The implementations the package uses (compiled when numba is installed).
hot_pre = hot_pre_nb if HAVE_NUMBA else hot_pre_numpy
hot_post = hot_post_nb if HAVE_NUMBA else hot_post_numpy
