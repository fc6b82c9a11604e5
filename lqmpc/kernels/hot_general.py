r"""The hot path of the general condensed scheme: before and after the solver, one call each.

A Vθ/Qθ solve of the general condensed QP (:mod:`lqmpc.mpc.hot_general`) takes

* :func:`gen_pre_nb` before the backend: the per-solve QP vectors of
  :meth:`lqmpc.mpc.general.GeneralSparseBuilder.vectors` for ``ξ = [s; p]`` — ``q = q0 +
  Q_ξ ξ``, the row bounds ``lo0 + L_ξ ξ`` and ``hi0 + L_ξ ξ`` (``L_ξ`` on the columns of ξ
  that move a bound, ``extra["LS_cols"]``), ``u_0 = a`` for Qθ, the value constant ``c0 +
  ξᵀ(c_ξ + ½ C_ξξ ξ)``;
* :func:`gen_post_nb` after it: the KKT check of :func:`lqmpc.mpc.kkt.kkt_check`
  (:func:`lqmpc.kernels.kkt.kkt_ranges`), the relative stationarity and duality gap of
  :func:`lqmpc.kernels.kkt.kkt_relative_nb` (:func:`lqmpc.kernels.kkt.kkt_relative_ranges`),
  both on the column ranges of the nonzero entries of ``P`` and ``C``
  (:func:`structure_ranges`: the same sums as over whole rows), and the trajectory's cost
  recomputed from θ and ``p`` by :func:`lqmpc.kernels.general.general_check_flat_nb` —
  every number of :func:`lqmpc.mpc.general_diff.general_accept`, which the caller judges
  with the same thresholds (:func:`lqmpc.mpc.general_diff.general_judge`).

Both compute the same operations in the same order as the step-by-step path (the products by
``np.dot``, numpy's BLAS routines; the same compiled kernels), so their numbers are the same
bit for bit; they only save the Python calls between them. The per-θ and per-scheme arrays
travel packed in flat buffers (:func:`lqmpc.kernels.hot.pack`; one type check per buffer, not
per array), unpacked into views by :func:`unpack_general`. :func:`gen_pre_numpy`,
:func:`gen_post_numpy` and their packed forms are the numpy twins.
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit
from .activeset import AS_OPTIMAL
from .activeset_general import gas_solve_packed_nb, gas_solve_packed_numpy
from .general import general_check_flat_nb, general_check_numpy
from .kkt import kkt_dense_numpy, kkt_ranges, kkt_relative_numpy, kkt_relative_ranges

__all__ = ["HAVE_NUMBA", "gen_pre_numpy", "gen_pre_nb", "gen_post_numpy", "gen_post_nb",
           "unpack_general", "gen_pre_packed_numpy", "gen_pre_packed_nb",
           "gen_post_packed_numpy", "gen_post_packed_nb", "gen_pre", "gen_post",
           "structure_ranges", "gen_as_packed_numpy", "gen_as_packed_nb"]


def gen_pre_numpy(s, pv, a, is_q, q0, Qs, LSc, cols, lo0, hi0, c0, cs, Css, q, lo, hi):
    """Fill ``q``, ``lo``, ``hi`` for ``ξ = [s; p]``; return the value constant.

    Parameters
    ----------
    s, pv : ndarray
        State ``(nx,)`` and per-solve vector ``p`` (:func:`lqmpc.mpc.general.p_vector`).
    a : ndarray, shape (nu,)
        The imposed ``u_0`` of Qθ (read only when ``is_q``).
    is_q : bool
        Qθ: the first ``nu`` rows get ``lo = hi = a``.
    q0, Qs, LSc, cols, lo0, hi0, c0, cs, Css : ndarray or float
        The per-θ maps of the general condensed QP (``LSc = L_ξ[:, cols]``, ``cols`` the
        columns of ξ that move a bound; ``lo0``/``hi0`` the bounds at ``ξ = 0``).
    q, lo, hi : ndarray
        Outputs, shapes ``(n,)`` and ``(n_b + m,)`` twice.
    """
    xi = np.concatenate((s, pv))
    sh = LSc @ xi[cols]
    lo[:] = lo0 + sh
    hi[:] = hi0 + sh
    if is_q:
        lo[:a.size] = a
        hi[:a.size] = a
    q[:] = q0 + Qs @ xi
    return float(c0 + xi @ (cs + 0.5 * (Css @ xi)))


@njit
def gen_pre_nb(s, pv, a, is_q, q0, Qs, LSc, cols, lo0, hi0, c0, cs, Css, q, lo,
               hi):  # pragma: no cover - compiled
    """Compiled :func:`gen_pre_numpy` (the products by ``np.dot``, numpy's BLAS routines)."""
    nx = s.size
    nxi = nx + pv.size
    xi = np.empty(nxi)
    for i in range(nx):
        xi[i] = s[i]
    for i in range(pv.size):
        xi[nx + i] = pv[i]
    if cols.size:
        xg = np.empty(cols.size)
        for i in range(cols.size):
            xg[i] = xi[cols[i]]
        sh = np.dot(LSc, xg)
    else:
        sh = np.zeros(lo.size)
    for i in range(lo.size):
        lo[i] = lo0[i] + sh[i]
        hi[i] = hi0[i] + sh[i]
    if is_q:
        for i in range(a.size):
            lo[i] = a[i]
            hi[i] = a[i]
    qs = np.dot(Qs, xi)
    for i in range(q.size):
        q[i] = q0[i] + qs[i]
    cx = np.dot(Css, xi)
    t = np.empty(nxi)
    for i in range(nxi):
        t[i] = cs[i] + 0.5 * cx[i]
    return c0 + np.dot(xi, t)


def _p_views(pv, N, nx, nu, offs):
    """``(δ, r^x, r^u, u_{−1})``: views of ``p`` (``offs``: their offsets in ``p``)."""
    D = pv[offs[0]:offs[0] + N * nx].reshape((N, nx))
    XR = pv[offs[1]:offs[1] + (N + 1) * nx].reshape((N + 1, nx))
    UR = pv[offs[2]:offs[2] + N * nu].reshape((N, nu))
    UP = pv[offs[3]:offs[3] + nu]
    return D, XR, UR, UP


_p_views_nb = njit(_p_views)


def gen_post_numpy(P, C, q, lo, hi, eq, z, y, nb, tol, s, pv, a, offs, A, B, b, H, h, f, HV,
                   hV, Hlam, hlam, consts, g, df, R, wl, wq, u_lb, u_ub, ranges=None):
    """Every number of the verification of a point ``(z, y)`` of the general condensed QP.

    Returns ``(z_finite, residual, n_weak, quad, stationarity, gap, J, scale, dyn, inp)``:
    whether ``z`` is finite, :func:`lqmpc.kernels.kkt.kkt_dense_numpy`,
    :func:`lqmpc.kernels.kkt.kkt_relative_numpy` and
    :func:`lqmpc.kernels.general.general_check_numpy` (the states simulated from ``s``;
    ``offs``: the offsets of ``δ, r^x, r^u, u_{−1}`` in ``pv``; ``ranges``: unused here, the
    compiled twin's column ranges of the nonzero entries).
    """
    del ranges
    zfin = bool(np.isfinite(z).all())
    res, nweak, quad = kkt_dense_numpy(P, C, q, lo, hi, eq, z, y, nb, tol)
    stat, gap = kkt_relative_numpy(P, C, q, lo, hi, z, y, nb)
    N, nu = u_lb.shape
    D, XR, UR, UP = _p_views(pv, N, s.size, nu, offs)
    J, scale, dyn, inp = general_check_numpy(
        s, z, N * nu, 0, True, (A, B, b, D), (XR, UR, UP),
        (H, h, f, HV, hV, Hlam, hlam, consts), (g, df, R, wl, wq, u_lb, u_ub), a)
    return zfin, res, nweak, quad, stat, gap, J, scale, dyn, inp


@njit
def gen_post_nb(P, C, q, lo, hi, eq, z, y, nb, tol, s, pv, a, offs, A, B, b, H, h, f, HV, hV,
                Hlam, hlam, consts, g, df, R, wl, wq, u_lb, u_ub,
                ranges):  # pragma: no cover - compiled
    """Compiled :func:`gen_post_numpy` (the same kernels as the step-by-step path).

    ``ranges``: :func:`structure_ranges` of ``P`` and ``C`` — the KKT checks read only the
    entries that are not zero, which changes no sum (adding ``±0`` to a sum that starts at
    ``+0`` changes nothing) at a finite point; at a point that is not finite both give the
    residual ``inf``, which the step-by-step path then recomputes.
    """
    p_lo, p_hi, c_lo1, c_hi1, c_lo2, c_hi2 = ranges
    zfin = np.isfinite(z).all()
    work = np.empty(2 * z.size + C.shape[0])
    res, nweak, quad = kkt_ranges(P, C, q, lo, hi, eq, z, y, nb, tol, p_lo, p_hi, c_lo1,
                                  c_hi1, c_lo2, c_hi2, work)
    stat, gap = kkt_relative_ranges(P, C, q, lo, hi, z, y, nb, p_lo, p_hi, c_lo1, c_hi1, c_lo2,
                                    c_hi2)
    N, nu = u_lb.shape
    D, XR, UR, UP = _p_views_nb(pv, N, s.size, nu, offs)
    J, scale, dyn, inp = general_check_flat_nb(s, z, N * nu, 0, True, A, B, b, D, XR, UR, UP,
                                               H, h, f, HV, hV, Hlam, hlam, consts, g, df, R,
                                               wl, wq, u_lb, u_ub, a)
    return zfin, res, nweak, quad, stat, gap, J, scale, dyn, inp


def structure_ranges(P, C, n_u: int) -> np.ndarray:
    """Return the column ranges of the nonzero entries of ``P`` and ``C`` (for ``kkt_ranges``).

    Row ``i`` of ``P`` on ``p_lo[i]:p_hi[i]``, row ``r`` of ``C`` on ``c_lo1[r]:c_hi1[r]``
    (the inputs, columns ``< n_u``) then ``c_lo2[r]:c_hi2[r]`` (the slacks); an empty range
    where a row has no nonzero entry there. Returns ``[p_lo, p_hi, c_lo1, c_hi1, c_lo2,
    c_hi2]`` concatenated (``int64``). A NaN counts as nonzero.
    """
    def span(M, start):
        if M.shape[1] == 0:
            return np.zeros(M.shape[0], np.int64), np.zeros(M.shape[0], np.int64)
        nz = M != 0
        has = nz.any(axis=1)
        first = np.where(has, nz.argmax(axis=1), 0) + start
        last = np.where(has, M.shape[1] - nz[:, ::-1].argmax(axis=1), 0) + start
        return np.where(has, first, 0), np.where(has, last, 0)

    P = np.asarray(P)
    C = np.asarray(C)
    p_lo, p_hi = span(P, 0)
    c_lo1, c_hi1 = span(C[:, :n_u], 0)
    c_lo2, c_hi2 = span(C[:, n_u:], n_u)
    return np.concatenate([p_lo, p_hi, c_lo1, c_hi1, c_lo2, c_hi2]).astype(np.int64)


# ---------------------------------------------------------------------- packed arguments
# ``ft``/``ot``: the per-θ floats ``q0, Qs, LSc, lo0, hi0, [c0], cs, Css, P, C, A, B, b, H_l,
# h_l, f, H_Vf, h_Vf, H_lam, h_lam, consts``; ``fs``/``os_``:
# the per-scheme floats ``γ^k, d_k, R_Δ, w_lin, w_quad, u_lb, u_ub``; ``ti``: the per-θ
# integers ``[cols, structure_ranges(P, C)]``; ``d``: the dimensions
# ``[n, nx, nu, m, N, n_xi]`` and the offsets of ``δ, r^x, r^u, u_{−1}`` in ``p``.

def unpack_general(ft, ot, ti, fs, os_, d):
    """Return views of the packed buffers: ``(pre, PC, model, cost, stages, offs, ranges)``.

    ``pre``: the θ part of :func:`gen_pre_numpy`'s arguments (``q0 … Css``); ``PC = (P,
    C)``; ``model = (A, B, b)``; ``cost``: ``(H_l, h_l, f, H_Vf, h_Vf, H_lam, h_lam,
    consts)``; ``stages``: ``(γ^k, d_k, R_Δ, w_lin, w_quad, u_lb, u_ub)``; ``offs``: the
    offsets in ``p``; ``ranges``: :func:`structure_ranges` (``ti = [cols, ranges…]``).
    """
    n, nx, nu, m, N, nxi = d[0], d[1], d[2], d[3], d[4], d[5]
    nz = nx + nu
    mt = n + m
    nc = ti.size - 2 * n - 4 * m
    r = nc + 2 * n
    ranges = (ti[nc:nc + n], ti[nc + n:r], ti[r:r + m], ti[r + m:r + 2 * m],
              ti[r + 2 * m:r + 3 * m], ti[r + 3 * m:r + 4 * m])
    pre = (ft[ot[0]:ot[1]], ft[ot[1]:ot[2]].reshape((n, nxi)),
           ft[ot[2]:ot[3]].reshape((mt, nc)), ti[:nc], ft[ot[3]:ot[4]], ft[ot[4]:ot[5]],
           ft[ot[5]], ft[ot[6]:ot[7]], ft[ot[7]:ot[8]].reshape((nxi, nxi)))
    PC = (ft[ot[8]:ot[9]].reshape((n, n)), ft[ot[9]:ot[10]].reshape((m, n)))
    model = (ft[ot[10]:ot[11]].reshape((nx, nx)), ft[ot[11]:ot[12]].reshape((nx, nu)),
             ft[ot[12]:ot[13]])
    cost = (ft[ot[13]:ot[14]].reshape((nz, nz)), ft[ot[14]:ot[15]], ft[ot[15]:ot[16]],
            ft[ot[16]:ot[17]].reshape((nx, nx)), ft[ot[17]:ot[18]],
            ft[ot[18]:ot[19]].reshape((nx, nx)), ft[ot[19]:ot[20]], ft[ot[20]:ot[21]])
    stages = (fs[os_[0]:os_[1]], fs[os_[1]:os_[2]], fs[os_[2]:os_[3]].reshape((nu, nu)),
              fs[os_[3]:os_[4]], fs[os_[4]:os_[5]], fs[os_[5]:os_[6]].reshape((N, nu)),
              fs[os_[6]:os_[7]].reshape((N, nu)))
    return pre, PC, model, cost, stages, d[6:10], ranges


unpack_general_nb = njit(unpack_general)


def gen_pre_packed_numpy(s, pv, a, is_q, ft, ot, ti, fs, os_, d, q, lo, hi):
    """:func:`gen_pre_numpy` on the packed buffers (see :func:`unpack_general`)."""
    pre = unpack_general(ft, ot, ti, fs, os_, d)[0]
    return gen_pre_numpy(s, pv, a, is_q, *pre, q, lo, hi)


@njit
def gen_pre_packed_nb(s, pv, a, is_q, ft, ot, ti, fs, os_, d, q, lo,
                      hi):  # pragma: no cover - compiled
    """Compiled :func:`gen_pre_packed_numpy`."""
    pre = unpack_general_nb(ft, ot, ti, fs, os_, d)[0]
    return gen_pre_nb(s, pv, a, is_q, *pre, q, lo, hi)


def gen_post_packed_numpy(ft, ot, ti, fs, os_, d, q, lo, hi, eq, z, y, tol, s, pv, a):
    """:func:`gen_post_numpy` on the packed buffers (``nb = n``: every variable bounded)."""
    _, PC, model, cost, stages, offs, ranges = unpack_general(ft, ot, ti, fs, os_, d)
    return gen_post_numpy(*PC, q, lo, hi, eq, z, y, d[0], tol, s, pv, a, offs, *model, *cost,
                          *stages, ranges)


@njit
def gen_post_packed_nb(ft, ot, ti, fs, os_, d, q, lo, hi, eq, z, y, tol, s, pv,
                       a):  # pragma: no cover - compiled
    """Compiled :func:`gen_post_packed_numpy`."""
    _, PC, model, cost, stages, offs, ranges = unpack_general_nb(ft, ot, ti, fs, os_, d)
    return gen_post_nb(*PC, q, lo, hi, eq, z, y, d[0], tol, s, pv, a, offs, *model, *cost,
                       *stages, ranges)


def gen_as_packed_numpy(s, pv, a, is_q, ft, ot, ti, fs, os_, d, q, lo, hi, eq, z, y, tol, P,
                        C, cend, Nu, ns, ia, ib, sig, fx, pos, max_iter, n_repair, wf, wo, wi,
                        wio, hard_weight):
    """:func:`gen_pre_packed_numpy`, the active-set solve and :func:`gen_post_packed_numpy`.

    The solve is :func:`lqmpc.kernels.activeset_general.gas_solve_packed_numpy` of the general
    condensed QP (the backend's ``P``, ``C``, ``cend``, groups ``ia, ib, sig``, working set
    ``fx, pos`` and packed workspace, updated in place), filling ``z`` and ``y``. Returns
    ``(const, status, iterations)`` followed by :func:`gen_post_packed_numpy`'s numbers
    (``z_finite`` False, residual ``inf`` when the solve did not reach
    :data:`~lqmpc.kernels.activeset.AS_OPTIMAL`).
    """
    const = gen_pre_packed_numpy(s, pv, a, is_q, ft, ot, ti, fs, os_, d, q, lo, hi)
    code, it = gas_solve_packed_numpy(P, C, cend, q, lo, hi, Nu, ns, ia, ib, sig, fx, pos,
                                      max_iter, z, y, n_repair, wf, wo, wi, wio, hard_weight)
    if code != AS_OPTIMAL:
        return (const, code, it, False, np.inf, 0, np.nan, np.inf, np.inf, np.nan, np.nan,
                np.inf, np.inf)
    return (const, code, it, *gen_post_packed_numpy(ft, ot, ti, fs, os_, d, q, lo, hi, eq, z,
                                                    y, tol, s, pv, a))


@njit
def gen_as_packed_nb(s, pv, a, is_q, ft, ot, ti, fs, os_, d, q, lo, hi, eq, z, y, tol, P, C,
                     cend, Nu, ns, ia, ib, sig, fx, pos, max_iter, n_repair, wf, wo, wi, wio,
                     hard_weight):  # pragma: no cover - compiled
    """Compiled :func:`gen_as_packed_numpy`: the vectors, the solve and the checks in one call."""
    const = gen_pre_packed_nb(s, pv, a, is_q, ft, ot, ti, fs, os_, d, q, lo, hi)
    code, it = gas_solve_packed_nb(P, C, cend, q, lo, hi, Nu, ns, ia, ib, sig, fx, pos,
                                   max_iter, z, y, n_repair, wf, wo, wi, wio, hard_weight)
    if code != AS_OPTIMAL:
        return (const, code, it, False, np.inf, 0, np.nan, np.inf, np.inf, np.nan, np.nan,
                np.inf, np.inf)
    zfin, res, nweak, quad, stat, gap, J, scale, dyn, inp = gen_post_packed_nb(
        ft, ot, ti, fs, os_, d, q, lo, hi, eq, z, y, tol, s, pv, a)
    return const, code, it, zfin, res, nweak, quad, stat, gap, J, scale, dyn, inp


#: The implementations the package uses (compiled when numba is installed).
gen_pre = gen_pre_packed_nb if HAVE_NUMBA else gen_pre_packed_numpy
gen_post = gen_post_packed_nb if HAVE_NUMBA else gen_post_packed_numpy
