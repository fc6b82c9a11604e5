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
from .kkt import kkt_dense_numpy, kkt_ranges, kkt_relative_numpy, kkt_relative_ranges
from .verify import check_point_nb, check_point_numpy

__all__ = ["HAVE_NUMBA", "hot_as_nb", "hot_pre_nb", "hot_pre_numpy", "hot_post_nb",
           "hot_post_numpy", "hot_pre", "hot_post", "pack", "unpack_theta", "unpack_scheme",
           "unpack_ranges",
           "ws_views", "hot_pre_packed_nb", "hot_pre_packed_numpy", "hot_post_packed_nb",
           "hot_post_packed_numpy", "hot_as_packed_nb", "packed_workspace"]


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
                   h_lam, consts, g, df, wl, wq, u_lb, u_ub, shared, a, ranges=None):
    """Every number of the verification of a point ``(z, y)`` of the dense QP.

    Returns ``(z_finite, residual, n_weak, quad, stationarity, gap, J, scale, dyn, inp,
    soft)``: whether ``z`` is finite, :func:`lqmpc.kernels.kkt.kkt_dense_numpy`,
    :func:`lqmpc.kernels.kkt.kkt_relative_numpy` and
    :func:`lqmpc.kernels.verify.check_point_numpy` (whose arguments are the unpacked tuples
    ``layout``, ``model``, ``cost`` and ``stages`` of :func:`lqmpc.mpc.verify.accept`).
    ``ranges``: unused here (the compiled twin's column ranges of the nonzero entries).
    """
    del ranges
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
                g, df, wl, wq, u_lb, u_ub, shared, a, ranges):  # pragma: no cover - compiled
    """Compiled :func:`hot_post_numpy` (the same kernels as the step-by-step path).

    ``ranges``: :func:`lqmpc.kernels.hot_general.structure_ranges` of ``P`` and ``C`` — the
    KKT checks read only the entries that are not zero, which changes no number (a sum that
    starts at ``+0`` is unchanged by a ``±0`` term) at a finite point; at a point that is not
    finite the caller recomputes the checks the step-by-step way.
    """
    n = z.size
    m = C.shape[0]
    work = np.empty(2 * n + m)
    zfin = True
    for i in range(n):
        if not np.isfinite(z[i]):
            zfin = False
    p_lo, p_hi, c_lo1, c_hi1, c_lo2, c_hi2 = ranges
    res, nweak, quad = kkt_ranges(P, C, q, lo, hi, eq, z, y, nb, tol, p_lo, p_hi, c_lo1,
                                  c_hi1, c_lo2, c_hi2, work)
    stat, gap = kkt_relative_ranges(P, C, q, lo, hi, z, y, nb, p_lo, p_hi, c_lo1, c_hi1,
                                    c_lo2, c_hi2)
    J, scale, dyn, inp, soft = check_point_nb(
        s, z, (vmap, n_u, sig_k, sig_j, x_off), K, sigma0, (A, B, b, W, mlo, mhi),
        (H_l, h_l, f, H_Vf, h_Vf, H_lam, h_lam, consts), (g, df, wl, wq, u_lb, u_ub), shared, a)
    return zfin, res, nweak, quad, stat, gap, J, scale, dyn, inp, soft


@njit
def hot_as_nb(s, a, is_q, q0, Qs, LS, lo0, hi0, c0, cs, Css_half, blo, bhi, w, w2, cx0, q, lo,
              hi, st, P, C, cend, fx, pos, max_iter, n_repair, ws, z, y, eq, tol, vmap, n_u,
              sig_k, sig_j, x_off, K, A, B, b, W, mlo, mhi, H_l, h_l, f, H_Vf, h_Vf, H_lam,
              h_lam, consts, g, df, wl, wq, u_lb, u_ub, shared,
              ranges):  # pragma: no cover - compiled
    """:func:`hot_pre_nb`, the active-set solve and :func:`hot_post_nb` in one call.

    The solve is :func:`lqmpc.kernels.activeset.as_solve_ws` of the condensed QP (``P``,
    ``C``, ``cend``; working set ``fx``, ``pos`` and workspace ``ws``, updated in place),
    filling ``z`` and ``y``. Returns ``(const, cost0, weak0, status, iterations)`` followed by
    :func:`hot_post_nb`'s numbers (``z_finite`` False, residual ``inf`` when the solve did
    not reach :data:`~lqmpc.kernels.activeset.AS_OPTIMAL`). ``ranges``: as in
    :func:`hot_post_nb`. The numpy path is the step-by-step one (:func:`hot_pre_numpy`, the
    solver, :func:`hot_post_numpy`).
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
        u_lb, u_ub, shared, a, ranges)
    return (const, cost0, weak0, code, it, zfin, res, nweak, quad, stat, gap, J, scale, dyn,
            inp, soft)


# ---------------------------------------------------------------------- packed arguments
# A compiled call costs a type check per argument: the per-θ and per-scheme arrays of the
# kernels above travel packed in a few flat buffers (copies of the same numbers) and are
# unpacked into views inside the call, so that the hot path passes ~20 arguments, not ~60.
# ``d`` holds the dimensions ``[n, nx, nu, mt, m, N, n_u, x_off, cx0, ns]``.

def pack(arrays, dtype=float) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(buffer, offsets)``: the arrays' entries one after the other (C order)."""
    parts = [np.ascontiguousarray(x, dtype=dtype).ravel() for x in arrays]
    offs = np.cumsum([0] + [x.size for x in parts]).astype(np.int64)
    return np.concatenate(parts).astype(dtype), offs


def unpack_theta(ft, ot, d):
    """Return views of the per-θ buffer: the ``pre`` arguments, ``P, C``, model and cost.

    The packed order is ``q0, Qs, LS, lo0, hi0, [c0], cs, Css_half, blo, bhi`` (the θ part of
    :func:`hot_pre_nb`'s arguments), ``P, C``, ``A, B, b, W, lo, hi`` (one scenario) and
    ``H_l, h_l, f, H_Vf, h_Vf, H_lam, h_lam, consts``.
    """
    n, nx, nu, mt, m = d[0], d[1], d[2], d[3], d[4]
    nz = nx + nu
    pre = (ft[ot[0]:ot[1]], ft[ot[1]:ot[2]].reshape((n, nx)),
           ft[ot[2]:ot[3]].reshape((mt, nx)), ft[ot[3]:ot[4]], ft[ot[4]:ot[5]], ft[ot[5]],
           ft[ot[6]:ot[7]], ft[ot[7]:ot[8]].reshape((nx, nx)), ft[ot[8]:ot[9]],
           ft[ot[9]:ot[10]])
    PC = (ft[ot[10]:ot[11]].reshape((n, n)), ft[ot[11]:ot[12]].reshape((m, n)))
    model = (ft[ot[12]:ot[13]].reshape((1, nx, nx)), ft[ot[13]:ot[14]].reshape((1, nx, nu)),
             ft[ot[14]:ot[15]].reshape((1, nx)), ft[ot[15]:ot[16]], ft[ot[16]:ot[17]],
             ft[ot[17]:ot[18]])
    cost = (ft[ot[18]:ot[19]].reshape((nz, nz)), ft[ot[19]:ot[20]], ft[ot[20]:ot[21]],
            ft[ot[21]:ot[22]].reshape((nx, nx)), ft[ot[22]:ot[23]],
            ft[ot[23]:ot[24]].reshape((nx, nx)), ft[ot[24]:ot[25]], ft[ot[25]:ot[26]])
    return pre, PC, model, cost


def unpack_scheme(fs, os_, si, d):
    """Return views of the per-scheme buffers: ``(w, w2)``, the layout and ``K``, stages.

    Packed floats: ``w, w2, K, g, df, wl, wq, u_lb, u_ub``; integers: ``vmap`` (one row of
    ``n``), ``sig_k``, ``sig_j``.
    """
    n, nx, nu, N, n_u, x_off, ns = d[0], d[1], d[2], d[5], d[6], d[7], d[9]
    ww = (fs[os_[0]:os_[1]], fs[os_[1]:os_[2]])
    layout = (si[0:n].reshape((1, n)), n_u, si[n:n + ns], si[n + ns:n + 2 * ns], x_off,
              fs[os_[2]:os_[3]].reshape((nu, nx)))
    stages = (fs[os_[3]:os_[4]], fs[os_[4]:os_[5]], fs[os_[5]:os_[6]].reshape((N + 1, nx)),
              fs[os_[6]:os_[7]].reshape((N + 1, nx)), fs[os_[7]:os_[8]], fs[os_[8]:os_[9]])
    return ww, layout, stages


def unpack_ranges(ti, d):
    """Return the views ``(p_lo, p_hi, c_lo1, c_hi1, c_lo2, c_hi2)`` of the per-θ integers.

    ``ti``: :func:`lqmpc.kernels.hot_general.structure_ranges` of the QP's ``P`` and ``C``.
    """
    n, m = d[0], d[4]
    r = 2 * n
    return (ti[0:n], ti[n:r], ti[r:r + m], ti[r + m:r + 2 * m], ti[r + 2 * m:r + 3 * m],
            ti[r + 3 * m:r + 4 * m])


unpack_theta_nb = njit(unpack_theta)
unpack_scheme_nb = njit(unpack_scheme)
unpack_ranges_nb = njit(unpack_ranges)


def hot_pre_packed_numpy(s, a, is_q, ft, ot, fs, os_, si, d, q, lo, hi, st):
    """:func:`hot_pre_numpy` on the packed buffers (see :func:`unpack_theta`)."""
    pre = unpack_theta(ft, ot, d)[0]
    ww = unpack_scheme(fs, os_, si, d)[0]
    return hot_pre_numpy(s, a, is_q, *pre, *ww, d[8] != 0, q, lo, hi, st)


@njit
def hot_pre_packed_nb(s, a, is_q, ft, ot, fs, os_, si, d, q, lo, hi,
                      st):  # pragma: no cover - compiled
    """Compiled :func:`hot_pre_packed_numpy`."""
    pre = unpack_theta_nb(ft, ot, d)[0]
    ww = unpack_scheme_nb(fs, os_, si, d)[0]
    return hot_pre_nb(s, a, is_q, *pre, *ww, d[8] != 0, q, lo, hi, st)


def hot_post_packed_numpy(ft, ot, ti, fs, os_, si, d, q, lo, hi, eq, z, y, tol, s, sigma0,
                          a):
    """:func:`hot_post_numpy` on the packed buffers (``nb = n``, one scenario, no sharing).

    ``ti``: the per-θ column ranges (:func:`unpack_ranges`; the compiled twin reads them).
    """
    del ti
    _, PC, model, cost = unpack_theta(ft, ot, d)
    _, layout, stages = unpack_scheme(fs, os_, si, d)
    return hot_post_numpy(*PC, q, lo, hi, eq, z, y, d[0], tol, s, *layout, sigma0, *model,
                          *cost, *stages, False, a)


@njit
def hot_post_packed_nb(ft, ot, ti, fs, os_, si, d, q, lo, hi, eq, z, y, tol, s, sigma0,
                       a):  # pragma: no cover - compiled
    """Compiled :func:`hot_post_packed_numpy`."""
    _, PC, model, cost = unpack_theta_nb(ft, ot, d)
    _, layout, stages = unpack_scheme_nb(fs, os_, si, d)
    return hot_post_nb(*PC, q, lo, hi, eq, z, y, d[0], tol, s, *layout, sigma0, *model,
                       *cost, *stages, False, a, unpack_ranges_nb(ti, d))


def ws_views(wf, wo, wi, wio, Nu, ns):
    """Return the workspace tuple of :func:`lqmpc.kernels.activeset.as_solve_ws` as views.

    Floats ``bp, sl, g, U, Ucur, nu_x, lam, L, Y, S, Ls, rhs, tmp, v`` in ``wf`` (offsets
    ``wo``), integers ``nbp, free, kin, sidx, lfree`` in ``wi`` (offsets ``wio``), in the
    order of :func:`~lqmpc.kernels.activeset.as_workspace`'s tuple.
    """
    return (wf[wo[0]:wo[1]].reshape((ns, 2)), wf[wo[1]:wo[2]].reshape((ns, 3)),
            wi[wio[0]:wio[1]], wf[wo[2]:wo[3]], wf[wo[3]:wo[4]], wf[wo[4]:wo[5]],
            wf[wo[5]:wo[6]], wf[wo[6]:wo[7]], wi[wio[1]:wio[2]], wi[wio[2]:wio[3]],
            wf[wo[7]:wo[8]].reshape((Nu, Nu)), wf[wo[8]:wo[9]].reshape((Nu, ns)),
            wf[wo[9]:wo[10]].reshape((ns, ns)), wf[wo[10]:wo[11]].reshape((ns, ns)),
            wi[wio[3]:wio[4]], wf[wo[11]:wo[12]], wf[wo[12]:wo[13]], wf[wo[13]:wo[14]],
            wi[wio[4]:wio[5]])


ws_views_nb = njit(ws_views)


def packed_workspace(Nu: int, ns: int) -> tuple:
    """``(wf, wo, wi, wio, ws)``: an :func:`~lqmpc.kernels.activeset.as_workspace` in two buffers.

    ``ws`` is the tuple of views (:func:`ws_views`), initialised as ``as_workspace`` does.
    """
    fl = [(ns, 2), (ns, 3), (Nu,), (Nu,), (Nu,), (Nu,), (ns,), (Nu, Nu), (Nu, ns), (ns, ns),
          (ns, ns), (ns,), (Nu,), (Nu,)]
    it = [(ns,), (Nu,), (ns,), (ns,), (Nu + 1,)]
    wf, wo = pack([np.zeros(sh) for sh in fl])
    wi, wio = pack([np.zeros(sh, np.int64) for sh in it], dtype=np.int64)
    ws = ws_views(wf, wo, wi, wio, Nu, ns)
    ws[14][:] = np.arange(ns)
    ws[18][0] = -1
    return wf, wo, wi, wio, ws


@njit
def hot_as_packed_nb(s, a, is_q, ft, ot, ti, fs, os_, si, d, eq, q, lo, hi, st, z, y, tol,
                     cend, fx, pos, max_iter, n_repair, wf, wo, wi,
                     wio):  # pragma: no cover - compiled
    """:func:`hot_as_nb` on the packed buffers (the workspace by :func:`ws_views`)."""
    pre, PC, model, cost = unpack_theta_nb(ft, ot, d)
    ww, layout, stages = unpack_scheme_nb(fs, os_, si, d)
    ws = ws_views_nb(wf, wo, wi, wio, d[6], d[9])
    return hot_as_nb(s, a, is_q, *pre, *ww, d[8] != 0, q, lo, hi, st, *PC, cend, fx, pos,
                     max_iter, n_repair, ws, z, y, eq, tol, *layout, *model, *cost, *stages,
                     False, unpack_ranges_nb(ti, d))


#: The implementations the package uses (compiled when numba is installed).
hot_pre = hot_pre_packed_nb if HAVE_NUMBA else hot_pre_packed_numpy
hot_post = hot_post_packed_nb if HAVE_NUMBA else hot_post_packed_numpy
