"""Small compiled kernels for the per-solve hot path (numba), with numpy fallbacks.

numba is the well-kept tool for compiling such loops: on the paper example one numpy call
costs about a microsecond, so a KKT check written as ~40 array operations costs ~30 µs
while the same loop compiled costs ~1 µs. If numba is missing or fails to import, the
numpy implementation (identical semantics, tested against the kernel) is used.
"""

from __future__ import annotations

import numpy as np

__all__ = ["HAVE_NUMBA", "kkt_dense", "kkt_dense_numpy", "stage0", "stage0_numpy"]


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
    def _kkt_dense_nb(P, C, q, lo, hi, eq, z, y, nb, tol):  # noqa: D103
        n = z.size
        m = C.shape[0]
        stat = np.empty(n)
        quad = 0.0
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += P[i, j] * z[j]
            quad += z[i] * (0.5 * acc + q[i])
            stat[i] = acc + q[i]
        for i in range(nb):
            stat[i] += y[i]
        ymax = 0.0
        for i in range(nb + m):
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
        for i in range(nb + m):
            if i < nb:
                v = z[i]
            else:
                r = i - nb
                v = 0.0
                for j in range(n):
                    v += C[r, j] * z[j]
                yr = y[i]
                if yr != 0.0:
                    for j in range(n):
                        stat[j] += C[r, j] * yr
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
        res = max(smax / scale, rprim / (1.0 + zmax), comp / scale)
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

    HAVE_NUMBA = True
except Exception:  # noqa: BLE001 - any import/compile problem falls back to numpy
    kkt_dense = kkt_dense_numpy
    stage0 = stage0_numpy
    HAVE_NUMBA = False
