"""Riccati adapter: a structure-exploiting interior-point solve of the sparse MPC QP.

The canonical sparse QP of :class:`lqmpc.mpc.sparse.SparseBuilder` (Ruiz-equilibrated or
not) is read back into its stages once per θ (:func:`stage_data`: the Hessian blocks, the
dynamics ``x_{k+1} = A x_k + B u_k + c_k`` and the relaxed state rows) and solved by the
primal-dual interior-point method of :mod:`lqmpc.kernels.riccati`, whose Newton steps are
Riccati recursions: ``O(N)`` per iteration, with no sparse factorisation. Indefinite stage
costs are accepted when every Riccati pivot is positive definite (the reduced Hessian is);
otherwise the status is ``"nonconvex"``.

The interior point is accurate to ``tol`` (relative) but not exact. The backend then
solves the QP exactly on the active set the interior point identifies, again by Riccati
recursions (:func:`lqmpc.kernels.riccati_as.active_set`: ``O(N)`` per working set, with a
primal-dual repair of the working set), and returns that point as exact (``exact=True``)
when it is primal and dual feasible; the next solve first tries the last optimal working
set (a warm start that skips the interior point when the active set has not changed, as
along a closed loop). Where the active-set phase does not reach an exact point —
typically the nearly flat discounted tail of a long horizon, where rows ride their bounds
with multipliers of ≈ 1e-10 whose signs decide the active set — the interior point is
returned with ``exact=False``. Where its KKT residual is at rounding (at most
``final_below`` = 1e-11, the bound the pipeline holds exact points to) the pipeline takes
it as it is and verifies it; else :class:`lqmpc.LinearMPC` re-solves the KKT system on the
active set it identifies (:func:`lqmpc.mpc.kkt.refine`) and verifies the point. Where
that refinement fails the tolerance and is worse than the interior point, the interior
point is kept (``keep_if_better``) and verified by the same acceptance test; its
multipliers are then accurate to ``tol``, not to rounding.
Duals follow :mod:`lqmpc.mpc.qp`: ``P z + q + [I 0]ᵀ y_b + Cᵀ y_g = 0``.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..exceptions import OptionError
from ..kernels.riccati import (
    RIC_MAX_ITER,
    RIC_NONCONVEX,
    RIC_OPTIMAL,
    reduced_pd,
    riccati_ipm,
)
from ..kernels.riccati_as import active_set, licq_rows
from .base import RawResult, check_known

__all__ = ["RiccatiBackend", "DEFAULTS", "check_options", "known_options", "stage_data"]

#: Settings: the interior point's iteration limit and relative tolerance; the working-set
#: changes of the exact active-set phase after the interior point (``max_repairs``; 0: no
#: active-set phase, the pipeline refines the interior point) and from the last optimal
#: working set before it (``warm_repairs``; 0: no warm start).
DEFAULTS = {"max_iter": 100, "tol": 1e-11, "max_repairs": 10, "warm_repairs": 10}

_STATUS = {RIC_OPTIMAL: "optimal", RIC_MAX_ITER: "max_iter", RIC_NONCONVEX: "nonconvex"}


def known_options() -> tuple[str, ...]:
    """Return the settings the Riccati backend knows, sorted."""
    return tuple(sorted(DEFAULTS))


def check_options(options: object) -> dict:
    """Return ``options`` as a dict: the Riccati backend's settings (see :data:`DEFAULTS`)."""
    return check_known("riccati", options, known_options())


def _kinds(b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kind (0 input, 1 slack, 2 state), stage and component of every variable of ``z``."""
    nx, nu, N = b.nx, b.nu, b.N
    kind = np.empty(b.n, np.int64)
    stage = np.empty(b.n, np.int64)
    comp = np.empty(b.n, np.int64)
    kind[: b.n_u] = 0
    stage[: b.n_u] = np.repeat(np.arange(N), nu)
    comp[: b.n_u] = np.tile(np.arange(nu), N)
    kind[b.n_u : b.n_bounded] = 1
    stage[b.n_u : b.n_bounded] = np.repeat(b.cstages, b.nbs)
    comp[b.n_u : b.n_bounded] = np.tile(b.bi, b.ncs)
    kind[b.ix0 :] = 2
    stage[b.ix0 :] = np.repeat(np.arange(1, N + 1), nx)
    comp[b.ix0 :] = np.tile(np.arange(nx), N)
    return kind, stage, comp


def stage_data(b, data) -> dict:
    """Read the stages of the canonical sparse QP ``data`` of builder ``b`` (once per θ).

    Raises
    ------
    ValueError
        ``data`` does not have the structure of :class:`~lqmpc.mpc.sparse.SparseBuilder`'s QP
        (an entry outside the stage blocks).
    """
    nx, nu, N = b.nx, b.nu, b.N
    kind, stage, comp = _kinds(b)
    P = sp.coo_matrix(data.P)
    r, c, v = P.row, P.col, P.data
    kr, kc, sr, sc = kind[r], kind[c], stage[r], stage[c]
    Q = np.zeros((N + 1, nx, nx))
    S = np.zeros((N, nu, nx))
    R = np.zeros((N, nu, nu))
    sw2 = np.zeros((N + 1, nx))
    ok = np.zeros(r.size, bool)
    off = r != c
    for a_, b_, tgt in ((0, 0, R), (2, 2, Q)):
        sel = (kr == a_) & (kc == b_) & (sr == sc)
        np.add.at(tgt, (sr[sel], comp[r[sel]], comp[c[sel]]), v[sel])
        sel2 = sel & off
        np.add.at(tgt, (sr[sel2], comp[c[sel2]], comp[r[sel2]]), v[sel2])
        ok |= sel
    for a_, b_, iu, ix in ((0, 2, r, c), (2, 0, c, r)):
        sel = (kr == a_) & (kc == b_) & (sr == sc)
        np.add.at(S, (sr[sel], comp[iu[sel]], comp[ix[sel]]), v[sel])
        ok |= sel
    sel = (kr == 1) & (r == c)
    sw2[stage[r[sel]], comp[r[sel]]] = v[sel]
    ok |= sel
    if not ok.all():
        raise ValueError("the QP's Hessian is not stage-wise (not the sparse MPC structure)")
    C = sp.coo_matrix(data.C)
    r, c, v = C.row, C.col, C.data
    ndyn = N * nx
    dyn = r < ndyn
    E = np.zeros((N, nx, nx))
    F = np.zeros((N, nx, nx))
    G = np.zeros((N, nx, nu))
    rk, ri = r[dyn] // nx, r[dyn] % nx
    cd, vd = c[dyn], v[dyn]
    kd, sd = kind[cd], stage[cd]
    on_e = (kd == 2) & (sd == rk + 1)
    on_f = (kd == 2) & (sd == rk)
    on_g = (kd == 0) & (sd == rk)
    if not (on_e | on_f | on_g).all():
        raise ValueError("the QP's dynamics rows are not stage-wise")
    np.add.at(E, (rk[on_e], ri[on_e], comp[cd[on_e]]), vd[on_e])
    np.add.at(F, (rk[on_f], ri[on_f], comp[cd[on_f]]), vd[on_f])
    np.add.at(G, (rk[on_g], ri[on_g], comp[cd[on_g]]), vd[on_g])
    Einv = np.linalg.inv(E)
    A = -np.einsum("kij,kjl->kil", Einv, F)
    B = -np.einsum("kij,kjl->kil", Einv, G)
    # state rows: one state and one slack entry each; the first n_sigma are x + σ ≥ l
    ax = np.zeros((2, N + 1, nx))
    asg = np.zeros((2, N + 1, nx))
    rowk = np.full((2, N + 1, nx), -1, np.int64)
    st = ~dyn
    rr, cc, vv = r[st] - ndyn, c[st], v[st]
    side = rr // max(b.n_sigma, 1)
    ks, ksg = kind[cc], stage[cc]
    if not np.isin(ks, (1, 2)).all():
        raise ValueError("the QP's state rows are not stage-wise")
    xs = ks == 2
    ax[side[xs], ksg[xs], comp[cc[xs]]] = vv[xs]
    ss = ks == 1
    asg[side[ss], ksg[ss], comp[cc[ss]]] = vv[ss]
    rowk[side[ss], ksg[ss], comp[cc[ss]]] = ndyn + rr[ss]
    sig = np.zeros((N + 1, nx), bool)
    sig[stage[b.n_u : b.n_bounded], comp[b.n_u : b.n_bounded]] = True
    c_ = np.ascontiguousarray
    eye = bool(np.array_equal(E, np.broadcast_to(np.eye(nx), E.shape)))
    has = (rowk[0] >= 0, rowk[1] >= 0)
    return {"Q": Q, "S": S, "R": R, "sw2": sw2, "A": c_(A), "B": c_(B), "Einv": Einv,
            "eye": eye, "has": has, "rows_at": (rowk[0][has[0]], rowk[1][has[1]]),
            "axl": c_(ax[0]), "asl": c_(asg[0]), "axu": c_(ax[1]), "asu": c_(asg[1]),
            "rows": rowk, "sig": sig, "kind": kind, "stage": stage, "comp": comp}


class RiccatiBackend:
    """Riccati solver of the sparse form for one problem kind (Vθ or Qθ).

    ``options``: ``max_iter`` (default 100) and ``tol`` (the interior point's relative
    tolerance, default ``1e-11``), ``max_repairs`` (10) and ``warm_repairs`` (10) of the
    exact active-set phase (see :data:`DEFAULTS`); an unknown key raises
    :class:`~lqmpc.exceptions.OptionError` naming the known ones. The workspace is the last
    optimal working set (a warm start; ``warm=False`` ignores it).
    """

    name = "riccati"
    #: the workspace (the last working set) carries over: the pipeline retries cold
    stateless = False
    #: the pipeline keeps this point when its active-set refinement fails the tolerance and
    #: is worse (a wrong active set read from degenerate, weakly active rows)
    keep_if_better = True
    #: the pipeline takes its interior point as final, without the active-set refinement,
    #: when the point's KKT residual (:func:`lqmpc.mpc.kkt.kkt_check`) is at most this: as
    #: small as an exact point's (the refinement of such a point, in the degenerate tail of
    #: a long horizon, reads a wrong active set or a worse point, at a sparse LU per repair)
    final_below = 1e-11
    #: where its stage-wise LICQ test (:meth:`licq`) does not decide, the pipeline's test of
    #: its (long, banded) QPs uses the sparse LU at every size
    licq_dense_max = 0

    def __init__(self, builder, options: dict, is_q: bool) -> None:
        if builder.form != "sparse":
            raise OptionError("the riccati backend needs form='sparse' (the stage-wise QP)")
        self.builder = builder
        self.settings = dict(DEFAULTS)
        self.settings.update(check_options(options))
        self.is_q = is_q
        b = builder
        N, nx, nu = b.N, b.nx, b.nu
        self._out = self._outputs(N, nx, nu)
        self._out_as = self._outputs(N, nx, nu)
        self._ws = None  # the last optimal working set (wu, wx)
        self._ws_try = (np.zeros((N, nu), np.int64), np.zeros((N + 1, nx, 3), np.int64))

    @staticmethod
    def _outputs(N: int, nx: int, nu: int) -> tuple:
        return (np.zeros((N + 1, nx)), np.zeros((N, nu)), np.zeros((N + 1, nx)),
                np.zeros((N, nx)), np.zeros((N + 1, nx, 3)), np.zeros((N, nu, 2)))

    def _stages(self, data) -> dict:
        st = data.extra.get("riccati")
        if st is None:
            st = data.extra["riccati"] = stage_data(self.builder, data)
            b = self.builder
            st["ks"] = st["stage"][b.n_u : b.n_bounded]
            st["cs"] = st["comp"][b.n_u : b.n_bounded]
        return st

    def _problem(self, st: dict, vec) -> tuple:
        """Return the stage-wise vectors of ``vec`` (ValueError off the structure)."""
        b = self.builder
        N, nx, nu = b.N, b.nx, b.nu
        q, lo_all, hi_all = vec.q, vec.lo_all, vec.hi_all
        nb, ndyn = b.n_bounded, N * nx
        qu = np.ascontiguousarray(q[: b.n_u].reshape(N, nu))
        qx = np.zeros((N + 1, nx))
        qx[1:] = q[b.ix0 :].reshape(N, nx)
        sw = np.zeros((N + 1, nx))
        slo = np.full((N + 1, nx), -np.inf)
        ks, cs = st["ks"], st["cs"]
        sw[ks, cs] = q[b.n_u : nb]
        slo[ks, cs] = lo_all[b.n_u : nb]
        if np.any(hi_all[b.n_u : nb] < np.inf):
            raise ValueError("the riccati backend needs slacks without upper bounds")
        rhs = lo_all[nb : nb + ndyn].reshape(N, nx)
        if not np.array_equal(rhs, hi_all[nb : nb + ndyn].reshape(N, nx)):
            raise ValueError("the riccati backend needs the dynamics rows as equalities")
        cvec = (np.ascontiguousarray(rhs) if st["eye"]
                else np.einsum("kij,kj->ki", st["Einv"], rhs))
        ulo = np.ascontiguousarray(lo_all[: b.n_u].reshape(N, nu))
        uhi = np.ascontiguousarray(hi_all[: b.n_u].reshape(N, nu))
        ufix = ulo == uhi
        has, at = st["has"], st["rows_at"]
        lo = np.full((N + 1, nx), -np.inf)
        hi = np.full((N + 1, nx), np.inf)
        lo[has[0]] = lo_all[nb + at[0]]
        hi[has[1]] = hi_all[nb + at[1]]
        if np.any(hi_all[nb + at[0]] < np.inf) or np.any(lo_all[nb + at[1]] > -np.inf):
            raise ValueError("the riccati backend needs one-sided state rows")
        return (st["Q"], st["S"], st["R"], qx, qu, st["A"], st["B"], cvec, ulo, uhi, ufix,
                st["sig"], sw, st["sw2"], slo, st["axl"], st["asl"], lo, st["axu"],
                st["asu"], hi)

    def _relative_ok(self, data, vec, st, z, y) -> bool:
        """Whether ``(z, y)`` is stationary to ``1e-7`` row by row, relative to the row's terms.

        The recursion's rounding is absolute in the scale of the first stages; in a deeply
        discounted tail the terms of a row can be far smaller (the acceptance test of
        :mod:`lqmpc.mpc.verify` is relative: ``100·tol``, ``1e-6`` at the default
        ``tol``). A point that fails this is not returned as exact (the interior point goes
        to the pipeline's refinement instead).
        """
        mats = st.get("abs")
        if mats is None:
            P = sp.csr_matrix(data.P + sp.triu(data.P, 1).T)
            CT = sp.csr_matrix(data.C.T)
            mats = st["abs"] = (P, abs(P), CT, abs(CT))
        P, aP, CT, aCT = mats
        nb = self.builder.n_bounded
        stat = P @ z + vec.q + CT @ y[nb:]
        stat[:nb] += y[:nb]
        den = aP @ np.abs(z) + np.abs(vec.q) + aCT @ np.abs(y[nb:])
        den[:nb] += np.abs(y[:nb])
        r = np.abs(stat)
        return bool(np.all(r <= 1e-7 * den))

    def _exact_active_set(self, data, vec, st, status, it, t0, msg) -> RawResult | None:
        """Return the active-set phase's point as an exact result, or None if not stationary.

        An accepted point's working set (in ``self._ws_try``) becomes the next warm start.
        """
        res = self._result(data, vec, st, self._out_as, status, it, t0, msg, True)
        if not self._relative_ok(data, vec, st, res.z, res.y):
            return None
        wu, wx = self._ws_try
        self._ws = (wu.copy(), wx.copy())
        return res

    def _result(self, data, vec, st, out, status, it, t0, msg, exact) -> RawResult:
        """Map the stage-wise point ``out`` to ``(z, y)`` of :mod:`lqmpc.mpc.qp`."""
        b = self.builder
        N, nx = b.N, b.nx
        nb, ndyn = b.n_bounded, N * nx
        ks, cs, has, at = st["ks"], st["cs"], st["has"], st["rows_at"]
        x, u, s, nuv, lamx, lamu = out
        z = np.empty(b.n)
        z[: b.n_u] = u.ravel()
        z[b.n_u : nb] = s[ks, cs]
        z[b.ix0 :] = x[1:].ravel()
        y = np.zeros(nb + b.m)
        yu = lamu[:, :, 1] - lamu[:, :, 0]
        y[: b.n_u] = yu.ravel()
        y[b.n_u : nb] = -lamx[ks, cs, 2]
        y[nb : nb + ndyn] = (nuv.ravel() if st["eye"] else
                             np.einsum("kji,kj->ki", st["Einv"], nuv).ravel())
        y[nb + at[0]] = -lamx[:, :, 0][has[0]]
        y[nb + at[1]] = lamx[:, :, 1][has[1]]
        fixed = vec.lo_all[: b.n_u] == vec.hi_all[: b.n_u]
        if not exact and fixed.any():  # multipliers of fixed inputs (u0 = a), stationarity
            Pf = data.extra.get("P_csr")
            if Pf is None:
                Pf = sp.csr_matrix(data.P + sp.triu(data.P, 1).T)
            g = Pf @ z + vec.q + data.C.T @ y[nb:]
            fix = np.flatnonzero(fixed)
            y[fix] = -g[fix]
        name = _STATUS.get(status, "failed")
        return RawResult(z, y, name, int(it), time.perf_counter() - t0, msg, exact=exact)

    def solve(self, data, vec, warm: bool = True) -> RawResult:
        """Solve the QP ``data``/``vec``: the last working set, else the interior point."""
        b = self.builder
        t0 = time.perf_counter()
        st = self._stages(data)
        args = self._problem(st, vec)
        ufix = args[10]
        key = ("pd", bool(ufix.any()))
        pd = st.get(key)
        if pd is None:  # once per θ: Theorem 1's condition, the reduced Hessian ≻ 0
            pd = st[key] = bool(reduced_pd(st["Q"], st["S"], st["R"], st["A"], st["B"], ufix))
        if not pd:
            return RawResult(np.full(b.n, np.nan), np.full(b.n_bounded + b.m, np.nan),
                             "nonconvex", 0, time.perf_counter() - t0,
                             "the reduced Hessian is not positive definite (a Riccati pivot "
                             "failed): the MPC problem is not convex for this θ")
        cfg = self.settings
        wu, wx = self._ws_try
        if warm and self._ws is not None and int(cfg["warm_repairs"]) > 0:
            wu[...], wx[...] = self._ws
            status, rep = active_set(*args, wu, wx, False, int(cfg["warm_repairs"]),
                                     *self._out_as)
            if status == RIC_OPTIMAL:
                res = self._exact_active_set(
                    data, vec, st, status, rep, t0,
                    f"Riccati active set: optimal from the last working set after {rep} changes")
                if res is not None:
                    return res
        out = self._out
        status, it = riccati_ipm(*args, int(cfg["max_iter"]), float(cfg["tol"]), *out)
        name = _STATUS.get(status, "failed")
        # a pivot that fails in the last iterations (the reduced Hessian is positive
        # definite: checked above) is the barrier's ill-conditioning: the iterate is usable
        usable = status in (RIC_OPTIMAL, RIC_MAX_ITER) or (status == RIC_NONCONVEX and it > 1)
        if usable and int(cfg["max_repairs"]) > 0:
            for a, o in zip(self._out_as, out, strict=True):
                a[...] = o  # the interior point, from which the working set is read
            st_as, rep = active_set(*args, wu, wx, True, int(cfg["max_repairs"]),
                                    *self._out_as)
            if st_as == RIC_OPTIMAL:
                res = self._exact_active_set(
                    data, vec, st, st_as, it, t0,
                    f"Riccati interior point ({name} after {it} iterations), then the active "
                    f"set after {rep} changes")
                if res is not None:
                    return res
            # not exact (RIC_INACCURATE: feasible to refine's tolerances only, e.g. rows of a
            # nearly flat discounted tail whose multipliers of ≈ 1e-10 have the wrong sign):
            # the interior point, for the pipeline to refine as before
        self._ws = None
        return self._result(data, vec, st, out, status, it, t0,
                            f"Riccati interior point: {name} after {it} iterations", False)

    def licq(self, data, vec, builder, z, tol) -> bool | None:
        """Whether the rows at their bounds at ``z`` are independent; None: not decided.

        The rows at their bounds as :func:`lqmpc.mpc.kkt.licq` reads them (within
        ``1e3·tol``, relative), tested on the stages (:data:`lqmpc.kernels.riccati_as.licq_rows`,
        ``O(N)``); None where that sufficient test does not decide (the pipeline then runs
        the sparse rank test).
        """
        b = self.builder
        if builder is not b:
            return None
        st = self._stages(data)
        N, nx, nu = b.N, b.nx, b.nu
        nb = b.n_bounded
        Cz = data.C @ z
        zz = np.concatenate((z[:nb], Cz))
        ptol = 1e3 * tol * (1.0 + np.abs(zz))
        at = ((np.abs(zz - vec.lo_all) <= ptol) | (np.abs(vec.hi_all - zz) <= ptol)
              | vec.eq_all)
        atu = np.ascontiguousarray(at[: b.n_u].reshape(N, nu))
        atx = np.zeros((N + 1, nx, 3), bool)
        atx[st["ks"], st["cs"], 2] = at[b.n_u : nb]
        has, rows_at = st["has"], st["rows_at"]
        for side in (0, 1):
            view = atx[:, :, side]
            view[has[side]] = at[nb + rows_at[side]]
        out = int(licq_rows(st["A"], st["B"], atu, atx, st["sig"], st["axl"], st["asl"],
                            st["axu"], st["asu"]))
        return None if out < 0 else bool(out)
