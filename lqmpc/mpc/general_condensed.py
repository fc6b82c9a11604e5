r"""The general linear MPC, condensed: the states of :mod:`lqmpc.mpc.general` eliminated.

:class:`GeneralCondensedBuilder` condenses the sparse QP of
:class:`~lqmpc.mpc.general.GeneralSparseBuilder` (dense elimination of the states through the
model's forward recursion); the per-solve maps stay affine in ``ξ = [s; p]``, and the solution
is mapped back to the sparse primal-dual point on which the gradients are computed.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from .general import GeneralSparseBuilder
from .qp import QPData, QPVectors, Structured, cholesky_condition

__all__ = ["GeneralCondensedBuilder"]

Array = NDArray[np.float64]


class GeneralCondensedBuilder:
    """Condensed QP of the general scheme: the states eliminated from the sparse one.

    ``z = [u, σ]`` (all simply bounded); general rows: the sparse form's constraint rows
    with ``x = T z + t(ξ)`` substituted. The per-solve maps stay affine in ``ξ = [s; p]``.
    """

    form = "condensed"
    general = True

    def __init__(self, spec: Any, sparse: GeneralSparseBuilder | None = None) -> None:
        self.spec = spec
        self.sb = sb = GeneralSparseBuilder(spec) if sparse is None else sparse
        for name in ("nx", "nu", "N", "gpow", "disc_f", "rows", "n_u", "n_sigma", "w_lin",
                     "w_quad", "n_bounded", "zero_gain", "n_xi", "n_p", "xi_off", "sizes",
                     "ix0"):
            setattr(self, name, getattr(sb, name))
        self.n = sb.n_bounded
        self.m = sb.m - sb.n_dyn
        nx = self.nx
        cL = np.r_[np.arange(nx), sb.xi_off["d"] + np.arange(self.N * nx)]
        cQ = np.setdiff1d(np.arange(self.n_xi), cL)
        self._cols = (cL, cQ)
        self.stage0 = sb.stage0
        self._zero_p = sb._zero_p

    def assemble(self, theta: Any) -> QPData:
        """Condense the sparse data of θ (dense elimination of the states)."""
        return self.condense(self.sb.assemble(theta))

    def condense(self, sd: QPData) -> QPData:
        """Return the condensed data of the sparse data ``sd``."""
        sb = self.sb
        nb, nd = sb.n_bounded, sb.n_dyn
        Pu = sd.P.toarray()
        Pf = Pu + np.triu(Pu, 1).T
        C = sd.C.toarray()
        E_w = C[:nd, :nb]
        G_w, G_x = C[nd:, :nb], C[nd:, nb:]
        A = sd.extra["A"]
        T = -_forward(A, E_w)
        t0 = _forward(A, sd.l0[:nd, None])[:, 0]
        # only s and the preview δ move the dynamics; only the references and u_{-1} the cost
        cL, cQ = self._cols
        Tx = np.zeros((nd, self.n_xi))
        Tx[:, cL] = _forward(A, sd.Ls[:nd][:, cL].toarray())
        Pww, Pwx, Pxx = Pf[:nb, :nb], Pf[:nb, nb:], Pf[nb:, nb:]
        PxT = Pwx.T + Pxx @ T
        Pr = Pww + Pwx @ T + T.T @ PxT
        Pr = 0.5 * (Pr + Pr.T)
        q0w, q0x = sd.q0[:nb], sd.q0[nb:]
        Qw, Qx = sd.Qs[:nb], sd.Qs[nb:]
        q0 = q0w + T.T @ q0x + PxT.T @ t0
        Qs = Qw + T.T @ Qx
        Qs[:, cL] += PxT.T @ Tx[:, cL]
        Pt0 = Pxx @ t0
        c0 = sd.c0 + q0x @ t0 + 0.5 * t0 @ Pt0
        cs = sd.cs + Tx.T @ (q0x + Pt0) + Qx.T @ t0
        Css = sd.Css.copy()
        QT = Qx[:, cQ].T @ Tx[:, cL]
        Css[np.ix_(cQ, cL)] += QT
        Css[np.ix_(cL, cQ)] += QT.T
        TL = Tx[:, cL]
        Css[np.ix_(cL, cL)] += TL.T @ Pxx @ TL
        Gr = G_w + G_x @ T
        shift = G_x @ t0
        l0 = sd.l0[nd:] - shift
        u0 = sd.u0[nd:] - shift
        Ls = sd.Ls[nd:].toarray() - G_x @ Tx
        LS_all = np.vstack([np.zeros((nb, self.n_xi)), Ls])
        Puu = Pr[: self.n_u, : self.n_u]
        cond = cholesky_condition(Puu)
        extra = {"T": T, "t0": t0, "Tx": Tx, "Pxw": PxT - Pxx @ T, "Pxx": Pxx,
                 "q0x": q0x, "Qx": Qx, "G_x": G_x, "A": A, "sparse": sd, "Puu": Puu,
                 "cond": cond, "LS_all": LS_all, "lo0": np.concatenate([sd.lb, l0]),
                 "hi0": np.concatenate([sd.ub, u0])}
        return QPData(Pr, Gr, q0, Qs, l0, u0, Ls, sd.lb, sd.ub, float(c0), cs, Css, extra)

    def vectors(self, data: QPData, s: Array, a: Array | None, p: Array | None = None
                ) -> QPVectors:
        """Per-solve vectors (as :meth:`GeneralSparseBuilder.vectors`)."""
        return GeneralSparseBuilder.vectors(self, data, s, a, p)  # type: ignore[arg-type]

    def sparse_point(self, data: QPData, s: Array, p: Array | None, z: Array, y: Array
                     ) -> tuple[Array, Array]:
        """Return the sparse primal-dual point: states from the model, ``χ`` from stationarity."""
        ex = data.extra
        xi = np.concatenate((s, self._zero_p() if p is None else p))
        x = ex["T"] @ z + ex["t0"] + ex["Tx"] @ xi
        nb = self.n_bounded
        yG = y[nb:]
        qx = ex["q0x"] + ex["Qx"] @ xi
        r = ex["Pxw"] @ z + ex["Pxx"] @ x + qx + ex["G_x"].T @ yG
        yE = -_backward(ex["A"], r)
        return np.concatenate((z, x)), np.concatenate((y[:nb], yE, yG))

    def structured(self, zs: Array, ys: Array, is_q: bool) -> Structured:
        """As :meth:`GeneralSparseBuilder.structured`."""
        return self.sb.structured(zs, ys, is_q)

    def recover(self, data: QPData, theta: Any, s: Array, z: Array, y: Array, is_q: bool,
                p: Array | None = None):
        """Structured primal-dual solution (through the sparse point)."""
        zs, ys = self.sparse_point(data, s, p, z, y)
        return self.sb.structured(zs, ys, is_q)

    def verify_layout(self) -> tuple:  # pragma: no cover - the general test does not use it
        """Unused: :func:`general_accept` reads the primal itself."""
        return ()


def _forward(A: Array, R: Array) -> Array:
    """Solve ``E X = R`` for the dynamics rows ``E`` (``x_0 = ·``, ``x_{k+1} − A x_k = ·``)."""
    nx = A.shape[0]
    X = np.array(R, dtype=float, copy=True)
    for k in range(1, X.shape[0] // nx):
        X[k * nx:(k + 1) * nx] += A @ X[(k - 1) * nx:k * nx]
    return X


def _backward(A: Array, r: Array) -> Array:
    """Solve ``Eᵀ y = r`` (the transpose of :func:`_forward`'s system)."""
    nx = A.shape[0]
    y = np.array(r, dtype=float, copy=True)
    for k in range(y.shape[0] // nx - 2, -1, -1):
        y[k * nx:(k + 1) * nx] += A.T @ y[(k + 1) * nx:(k + 2) * nx]
    return y
