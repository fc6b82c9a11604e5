"""The KKT acceptance test of a QP solution, written once (compiled, with its numpy twin).

For ``min ½zᵀPz + qᵀz`` s.t. ``lo ≤ [z_b; C z] ≤ hi`` (the canonical QP of
:mod:`lqmpc.mpc.qp`, simple bounds on the first ``nb`` variables) and a primal-dual pair
``(z, y)``, the test returns the scaled KKT residual (stationarity, primal infeasibility,
complementarity and dual sign), the number of weakly active rows and the objective.
:func:`kkt_ranges` skips the entries outside given per-row column ranges (the zeros of the
condensed QP's structure; the sums are the same, since adding ``±0`` changes nothing);
:func:`kkt_dense` is the same test over whole rows. :func:`kkt_relative` is the scale-invariant
half of the acceptance test (:mod:`lqmpc.mpc.verify`): row-by-row relative stationarity and
the duality gap.
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit

__all__ = ["kkt_dense_numpy", "kkt_score_nb", "kkt_ranges", "kkt_dense", "full_ranges",
           "kkt_relative_numpy", "kkt_relative_nb", "kkt_relative", "kkt_relative_ranges"]


def kkt_dense_numpy(P, C, q, lo, hi, eq, z, y, nb, tol):
    """Scaled KKT residual, number of weakly active rows and ``½zᵀPz + qᵀz`` (dense data).

    See :func:`lqmpc.mpc.kkt.kkt_check` for the definitions. A non-finite stationarity,
    row value or multiplier gives the residual ``inf`` (a failed verification).
    """
    Pz = P @ z
    stat = Pz + q
    stat[:nb] += y[:nb]
    stat += C.T @ y[nb:]
    zz = np.concatenate((z[:nb], C @ z))
    if not (np.isfinite(stat).all() and np.isfinite(zz).all() and np.isfinite(y).all()):
        return float("inf"), 0, float("nan")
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



@njit
def kkt_score_nb(z, y, q, lo, hi, eq, rowv, stat, nb, tol):  # pragma: no cover - compiled
    """Score a point as :func:`kkt_dense_numpy` does: ``(residual, n_weakly_active)``."""
    # The acceptance test of kkt_dense_numpy from the row values rowv (z for the nb
    # bounded variables, then C z) and the full stationarity stat = P z + q + yb + Cᵀyg:
    # (residual, number of weakly active rows). Shared by _kkt_dense_nb and the
    # structure-aware check of the compiled learning loop (lqmpc.kernels.fused).
    n = z.size
    mt = rowv.size
    for i in range(mt):  # NaN/inf anywhere: not a verified point
        if not (np.isfinite(rowv[i]) and np.isfinite(y[i])):
            return np.inf, 0
    for i in range(n):
        if not np.isfinite(stat[i]):
            return np.inf, 0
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


@njit
def kkt_ranges(P, C, q, lo, hi, eq, z, y, nb, tol, p_lo, p_hi, c_lo1, c_hi1, c_lo2, c_hi2,
               work):  # pragma: no cover - compiled
    """:func:`kkt_dense_numpy` with row ``i`` of ``P`` read on ``p_lo[i]:p_hi[i]`` only.

    Row ``r`` of ``C`` is read on ``c_lo1[r]:c_hi1[r]`` then ``c_lo2[r]:c_hi2[r]`` (ascending,
    disjoint). Entries outside the ranges must be zero. ``work``: length ``2n + m``
    (stationarity, then the row values). Returns ``(residual, n_weak, ½zᵀPz + qᵀz)``.
    """
    n = z.size
    m = C.shape[0]
    stat = work[:n]
    rowv = work[n:n + nb + m]
    quad = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(p_lo[i], p_hi[i]):
            acc += P[i, j] * z[j]
        quad += z[i] * (0.5 * acc + q[i])
        stat[i] = acc + q[i]
    for i in range(nb):
        stat[i] += y[i]
        rowv[i] = z[i]
    for r in range(m):
        v = 0.0
        for j in range(c_lo1[r], c_hi1[r]):
            v += C[r, j] * z[j]
        for j in range(c_lo2[r], c_hi2[r]):
            v += C[r, j] * z[j]
        rowv[nb + r] = v
        yr = y[nb + r]
        if yr != 0.0:
            for j in range(c_lo1[r], c_hi1[r]):
                stat[j] += C[r, j] * yr
            for j in range(c_lo2[r], c_hi2[r]):
                stat[j] += C[r, j] * yr
    res, nweak = kkt_score_nb(z, y, q, lo, hi, eq, rowv, stat, nb, tol)
    return res, nweak, quad


_FULL: dict[tuple[int, int], tuple] = {}


def full_ranges(n: int, m: int) -> tuple:
    """Column ranges covering every entry of an ``n × n`` ``P`` and an ``m × n`` ``C``."""
    key = (n, m)
    hit = _FULL.get(key)
    if hit is None:
        zn = np.zeros(n, np.int64)
        zm = np.zeros(m, np.int64)
        hit = (zn, np.full(n, n, np.int64), zm, np.full(m, n, np.int64), zm, zm,
               np.empty(2 * n + m))
        _FULL[key] = hit
    return hit


def _kkt_dense_compiled(P, C, q, lo, hi, eq, z, y, nb, tol, ranges=None):
    """Compiled :func:`kkt_dense_numpy` (``ranges``: :func:`full_ranges` by default)."""
    n = z.size
    m = C.shape[0]
    if ranges is None:
        ranges = full_ranges(n, m)
    p_lo, p_hi, c_lo1, c_hi1, c_lo2, c_hi2, work = ranges
    if work.size < 2 * n + m:  # pragma: no cover - a ranges tuple of another shape
        work = np.empty(2 * n + m)
    r, k, quad = kkt_ranges(P, C, q, lo, hi, eq, z, y, nb, tol, p_lo, p_hi, c_lo1, c_hi1,
                            c_lo2, c_hi2, work)
    return float(r), int(k), float(quad)


def _kkt_dense_numpy_ranges(P, C, q, lo, hi, eq, z, y, nb, tol, ranges=None):
    del ranges
    return kkt_dense_numpy(P, C, q, lo, hi, eq, z, y, nb, tol)


kkt_dense = _kkt_dense_compiled if HAVE_NUMBA else _kkt_dense_numpy_ranges



#: The least denominator of a row of the relative stationarity test, as a fraction of the
#: largest row's (:func:`kkt_relative_numpy`).
DEN_FLOOR = 1e-7


def kkt_relative_numpy(P, C, q, lo, hi, z, y, nb):
    """Scale-invariant optimality of a dense QP point: ``(stationarity, gap)``.

    The multipliers are first made dual feasible: a multiplier of a bound that is infinite
    (``y_i > 0`` with ``hi_i = inf``, ``y_i < 0`` with ``lo_i = −inf``) is dropped. Then

    * ``stationarity`` is the largest row of ``|Pz + q + [I 0]ᵀy_b + Cᵀy_g|`` divided by the
      sum of the absolute values of that row's terms, but never by less than
      ``DEN_FLOOR`` times the largest row's sum (``0/0 = 0``; a nonzero residual of
      all-zero terms is ``inf``). A row whose every term is below 10⁻⁷ of the largest row's
      (the discounted, decayed tail of a long horizon: 2·10⁻¹⁵ of it at N = 160 in
      ``bench_scaling``'s random nx = 2 problem) would need the point resolved to 10⁻¹³ of
      the problem's scale to meet 10⁻⁶ on its own — beyond what an iterative solve reaches
      in double precision — and the Riccati interior point (KKT residual 6·10⁻¹⁵) was judged
      "inaccurate" there at a residual of 7·10⁻¹⁷;
    * ``gap`` is the duality gap ``Σ max(0, y_i⁺ (hi_i − v_i)) + max(0, y_i⁻ (v_i − lo_i))``
      of the rows ``v = [z_b; Cz]``: the most the point's value can exceed the optimum, in
      the units of the cost (a multiplier on a bound that is not active).

    ``inf, inf`` when ``z`` or ``y`` is not finite.
    """
    if not (np.isfinite(z).all() and np.isfinite(y).all()):
        return float("inf"), float("inf")
    yp = np.where(((y > 0) & ~(hi < np.inf)) | ((y < 0) & ~(lo > -np.inf)), 0.0, y)
    stat = P @ z + q
    den = np.abs(P) @ np.abs(z) + np.abs(q)
    stat[:nb] += yp[:nb]
    den[:nb] += np.abs(yp[:nb])
    stat += C.T @ yp[nb:]
    den += np.abs(C).T @ np.abs(yp[nb:])
    r = np.abs(stat)
    den = np.maximum(den, DEN_FLOOR * np.max(den, initial=0.0))
    rel = np.where(den > 1e-300, r / np.maximum(den, 1e-300), np.where(r > 0, np.inf, 0.0))
    if np.isnan(rel).any():
        return float("inf"), float("inf")
    v = np.concatenate((z[:nb], C @ z))
    with np.errstate(invalid="ignore"):
        up = np.where(yp > 0, yp * (hi - v), 0.0)
        dn = np.where(yp < 0, -yp * (v - lo), 0.0)
    gap = float(np.maximum(up, 0.0).sum() + np.maximum(dn, 0.0).sum())
    return float(rel.max(initial=0.0)), gap


@njit
def kkt_relative_nb(P, C, q, lo, hi, z, y, nb):  # pragma: no cover - compiled
    """Compiled :func:`kkt_relative_numpy` (:func:`kkt_relative_ranges` over whole rows)."""
    n = z.size
    m = C.shape[0]
    zn = np.zeros(n, np.int64)
    zm = np.zeros(m, np.int64)
    return kkt_relative_ranges(P, C, q, lo, hi, z, y, nb, zn, np.full(n, n, np.int64), zm,
                               np.full(m, n, np.int64), zm, zm)


@njit
def kkt_relative_ranges(P, C, q, lo, hi, z, y, nb, p_lo, p_hi, c_lo1, c_hi1, c_lo2,
                        c_hi2):  # pragma: no cover - compiled
    """:func:`kkt_relative_numpy` with the rows of ``P`` and ``C`` read on column ranges.

    The ranges of :func:`kkt_ranges` (entries outside them must be zero: at a finite point
    the sums and the result are then those of whole rows, up to the sign of a zero that the
    result does not see).
    """
    n = z.size
    m = C.shape[0]
    for i in range(n):
        if not np.isfinite(z[i]):
            return np.inf, np.inf
    for i in range(y.size):
        if not np.isfinite(y[i]):
            return np.inf, np.inf
    yp = y.copy()
    for i in range(y.size):
        if (y[i] > 0.0 and not hi[i] < np.inf) or (y[i] < 0.0 and not lo[i] > -np.inf):
            yp[i] = 0.0
    stat = np.empty(n)
    den = np.empty(n)
    for i in range(n):
        acc = q[i]
        acca = abs(q[i])
        for j in range(p_lo[i], p_hi[i]):
            acc += P[i, j] * z[j]
            acca += abs(P[i, j]) * abs(z[j])
        if i < nb:
            acc += yp[i]
            acca += abs(yp[i])
        stat[i] = acc
        den[i] = acca
    gap = 0.0
    for i in range(nb):
        if yp[i] > 0.0:
            gap += max(0.0, yp[i] * (hi[i] - z[i]))
        elif yp[i] < 0.0:
            gap += max(0.0, -yp[i] * (z[i] - lo[i]))
    for r in range(m):
        yr = yp[nb + r]
        if yr != 0.0:
            v = 0.0
            for j in range(c_lo1[r], c_hi1[r]):
                stat[j] += C[r, j] * yr
                den[j] += abs(C[r, j]) * abs(yr)
                v += C[r, j] * z[j]
            for j in range(c_lo2[r], c_hi2[r]):
                stat[j] += C[r, j] * yr
                den[j] += abs(C[r, j]) * abs(yr)
                v += C[r, j] * z[j]
            if yr > 0.0:
                gap += max(0.0, yr * (hi[nb + r] - v))
            else:
                gap += max(0.0, -yr * (v - lo[nb + r]))
    out = 0.0
    floor = 0.0
    for i in range(n):
        if den[i] > floor:
            floor = den[i]
    floor *= DEN_FLOOR
    for i in range(n):
        a = abs(stat[i])
        d = den[i]
        if d < floor:  # (a NaN stays NaN, as in the numpy twin)
            d = floor
        if d > 1e-300:
            rel = a / d
        elif a > 0.0:
            rel = np.inf
        else:
            rel = 0.0
        if rel != rel:  # NaN
            return np.inf, np.inf
        if rel > out:
            out = rel
    return out, gap


def _relative_compiled(P, C, q, lo, hi, z, y, nb):
    c = np.ascontiguousarray
    r, g = kkt_relative_nb(c(P), c(C), c(q), c(lo), c(hi), c(z), c(y), int(nb))
    return float(r), float(g)


#: The implementation the package uses (compiled when numba is installed).
kkt_relative = _relative_compiled if HAVE_NUMBA else kkt_relative_numpy
