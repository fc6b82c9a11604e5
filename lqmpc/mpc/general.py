r"""The general linear MPC QP: stage rows, terminal sets, rates, references, previews.

Built only when :class:`lqmpc.LinearMPC` is given one of the general options (the default
scheme keeps the builders of :mod:`lqmpc.mpc.condensed` and :mod:`lqmpc.mpc.sparse`). The
scheme is ``eq:param_nmpc:valuefunction`` with

.. math::

    V_θ(s, p) = \min\; V_0 + λ_θ(s)
      + \sum_{k=0}^{N-1} \big[γ^k l_θ(z_k − r_k) + d_k f^\top z_k
      + γ^k (u_k − u_{k-1})^\top R_Δ (u_k − u_{k-1})\big]
      + γ^N V^f_θ(x_N − r^x_N) + \text{slack costs}

(``z_k = [x_k; u_k]``, ``r_k = [r^x_k; r^u_k]``), subject to
``x_{k+1} = A x_k + B u_k + b + δ_k``, ``x_0 = s``, the hard input bounds per stage, the state
bounds per stage (relaxed by slacks as in ``eq:Const:Relaxation``, or hard on ``x_1..x_N``),
the stage rows ``C x_k + D u_k ≤ e_k + θ.e`` (``k = 0..N-1``; rows that involve only
``x_0 = s`` are not imposed), the terminal rows ``C_f x_N ≤ e_f + θ.e_f``, the terminal
equality ``C_eq x_N = e_eq`` and the rate bounds ``du_lb ≤ u_k − u_{k−1} ≤ du_ub``. A row with
a slack weight is soft: ``… ≤ e + σ``, ``σ ≥ 0``, cost ``γ^k (w σ + ½ w2 σ²)``
(undiscounted with ``discount_slack=False``). The per-solve parameters
``p = (r^x, r^u, δ, u_{−1})`` (:func:`p_vector`) are not learned: they enter only the QP's
vectors, through ``ξ = [s; p]``: ``q = q0 + Q_ξ ξ``, bounds ``lo0 + L_ξ ξ``, constant
``c0 + c_ξᵀξ + ½ ξᵀ C_ξξ ξ``.

:class:`GeneralSparseBuilder` keeps every state (``x_0`` too, fixed by the row ``x_0 = s``)
with a fixed sparsity pattern; :class:`~lqmpc.mpc.general_condensed.GeneralCondensedBuilder`
eliminates them from it. Both recover the sparse primal-dual point, on which the gradient
(:func:`lqmpc.mpc.general_diff.grad_lagrangian`: ``∇θℒ`` through the exact θ-Jacobian of the
sparse QP's data, which are affine in θ) and the policy sensitivity (the KKT system of the
sparse QP, :func:`lqmpc.mpc.sensitivity.kkt_sensitivity`) are computed. Dual convention:
:mod:`lqmpc.mpc.qp`; ``χ`` multiplies ``A x_k + B u_k + b + δ_k − x_{k+1}``.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..core.validation import reject_complex
from ..exceptions import DimensionError, ParameterError
from .qp import QPData, QPVectors, Structured

__all__ = ["GeneralSparseBuilder", "p_vector", "p_sizes", "P_KEYS"]

Array = NDArray[np.float64]

#: The keys of a per-solve parameter mapping ``p`` (see :func:`p_vector`).
P_KEYS = ("x_ref", "u_ref", "d", "u_prev")


def p_sizes(nx: int, nu: int, N: int) -> dict[str, tuple[int, int]]:
    """Stage count and width of every block of the per-solve vector ``p``."""
    return {"x_ref": (N + 1, nx), "u_ref": (N, nu), "d": (N, nx), "u_prev": (1, nu)}


def p_vector(p: Any, nx: int, nu: int, N: int) -> Array:
    """Validate the per-solve parameters and return them as one vector.

    Parameters
    ----------
    p : mapping or None
        ``"x_ref"``: state reference, shape ``(nx,)`` (every stage) or ``(N+1, nx)``;
        ``"u_ref"``: input reference, ``(nu,)`` or ``(N, nu)``; ``"d"``: disturbance or
        offset preview added to the model, ``(nx,)`` or ``(N, nx)``; ``"u_prev"``: the input
        applied before, ``u_{−1}``, ``(nu,)``. Missing entries are zero.

    Raises
    ------
    ParameterError
        An unknown key, a non-finite entry.
    DimensionError
        An entry of the wrong shape (the message names the key).
    """
    layout, size = _p_layout(nx, nu, N)
    out = np.zeros(size)
    if p is None:
        return out
    if not hasattr(p, "items"):
        raise ParameterError(f"p must be a mapping with keys {list(P_KEYS)}; got "
                             f"{type(p).__name__}")
    if not _P_SET.issuperset(p):
        unknown = sorted(set(p) - _P_SET)
        raise ParameterError(f"p has unknown key(s) {unknown}; known: {list(P_KEYS)}")
    for key, rows, width, i, j in layout:
        val = p.get(key)
        if val is None:
            continue
        if not (type(val) is np.ndarray and val.dtype == np.float64):
            reject_complex(val, f"p[{key!r}]")
            try:
                val = np.asarray(val, dtype=float)
            except (TypeError, ValueError) as exc:
                raise ParameterError(f"p[{key!r}] must be numeric; got {val!r}") from exc
        shape = val.shape
        if shape == (rows, width) or (rows == 1 and shape == (width,)):
            out[i:j] = val.ravel()
        elif shape == (width,):
            out[i:j].reshape(rows, width)[:] = val
        else:
            raise DimensionError(
                f"p[{key!r}] must have shape ({width},) or ({rows}, {width}); got {shape}")
    # a finite ‖p‖² means every entry is finite (NaN and ±inf propagate); else look closer
    if not math.isfinite(out @ out) and not np.isfinite(out).all():
        bad = next(k for k, v in p.items() if v is not None
                   and not np.isfinite(np.asarray(v, dtype=float)).all())
        raise ParameterError(f"p[{bad!r}] must be finite")
    return out


@functools.lru_cache(maxsize=64)
def _p_layout(nx: int, nu: int, N: int) -> tuple[tuple[tuple[str, int, int, int, int], ...], int]:
    """``((key, rows, width, start, stop), …), size``: where each block of ``p`` lies."""
    out, i = [], 0
    for key, (rows, width) in p_sizes(nx, nu, N).items():
        out.append((key, rows, width, i, i + rows * width))
        i += rows * width
    return tuple(out), i


_P_SET = frozenset(P_KEYS)


class _Rows:
    """The logical constraint rows of a general scheme (one entry per row, as arrays)."""

    def __init__(self, spec: Any) -> None:
        g = spec.general
        nx, nu, N = spec.nx, spec.nu, spec.horizon
        gp = spec.gamma ** np.arange(N + 1)
        k_, cx, cu, cp, lo, hi, field, idx, w1, w2, kind = ([] for _ in range(11))

        def add(k, x, u, prev, lo_, hi_, fld, ix, wl, wq, kd):
            k_.append(k)
            cx.append(np.zeros(nx) if x is None else x)
            cu.append(np.zeros(nu) if u is None else u)
            cp.append(np.zeros(nu) if prev is None else prev)
            lo.append(lo_)
            hi.append(hi_)
            field.append(fld)
            idx.append(ix)
            disc = gp[k] if spec.discount_slack else 1.0
            w1.append(disc * wl)
            w2.append(disc * wq)
            kind.append(kd)

        stages = []
        if spec.constrain_x0:
            stages.append(0)
        if spec.constrain_stages:
            stages.extend(range(1, N))
        if spec.constrain_terminal:
            stages.append(N)
        eye_x, eye_u = np.eye(nx), np.eye(nu)
        for k in stages:
            wl = spec.w_f if k == N else spec.w
            wq = spec.w2_f if k == N else spec.w2
            for i in range(nx):
                lo_i, hi_i = g.x_lb[k, i], g.x_ub[k, i]
                if not (np.isfinite(lo_i) or np.isfinite(hi_i)):
                    continue
                if g.x_hard[i]:
                    if k == 0:
                        continue  # x_0 = s is given: a hard bound on it is not imposed
                    add(k, eye_x[i], None, None, lo_i, hi_i, "x", i, 0.0, 0.0, "x")
                else:
                    add(k, eye_x[i], None, None, lo_i, hi_i, "x", i, wl[i], wq[i], "x")
        for k in range(N):
            for r in range(g.nc):
                if k == 0 and not np.any(g.D[r]):
                    continue  # a row on x_0 = s alone constrains no decision
                add(k, g.C[r], g.D[r], None, -np.inf, g.e[k, r], "e", r, g.w_c[r],
                    g.w2_c[r], "c")
        for r in range(g.ncf):
            add(N, g.C_f[r], None, None, -np.inf, g.e_f[r], "e_f", r, g.w_cf[r], g.w2_cf[r],
                "f")
        for r in range(g.C_eq.shape[0]):
            add(N, g.C_eq[r], None, None, g.e_eq[r], g.e_eq[r], None, 0, 0.0, 0.0, "eq")
        for k in range(N):
            for i in range(nu):
                if np.isfinite(g.du_lb[i]) or np.isfinite(g.du_ub[i]):
                    add(k, None, eye_u[i], -eye_u[i], g.du_lb[i], g.du_ub[i], "du", i, 0.0,
                        0.0, "du")
        n = len(k_)
        self.n = n
        self.k = np.array(k_, dtype=int)
        self.cx = np.array(cx).reshape(n, nx)
        self.cu = np.array(cu).reshape(n, nu)
        self.cp = np.array(cp).reshape(n, nu)
        self.lo = np.array(lo, dtype=float)
        self.hi = np.array(hi, dtype=float)
        self.field = field
        self.idx = np.array(idx, dtype=int)
        self.w1 = np.array(w1, dtype=float)
        self.w2 = np.array(w2, dtype=float)
        self.kind = kind
        self.soft = (self.w1 > 0) | (self.w2 > 0)


class _Pattern:
    """A fixed sparsity pattern whose values are affine in a source vector.

    Entry ``t`` at ``(r[t], c[t])`` has the value ``const[t] + scale[t] · src[idx[t]]``
    (``idx = −1``: the constant alone); duplicates add up.
    """

    def __init__(self, shape, r, c, const, scale, idx) -> None:
        r = np.asarray(r, dtype=np.int64)
        c = np.asarray(c, dtype=np.int64)
        self.shape = shape
        lin = c * shape[0] + r
        uniq, slot = np.unique(lin, return_inverse=True)
        self.slot = slot
        self.nnz = uniq.size
        self.indices = (uniq % shape[0]).astype(np.int32)
        cols = uniq // shape[0]
        self.indptr = np.concatenate(([0], np.cumsum(np.bincount(cols, minlength=shape[1]))))
        self.indptr = self.indptr.astype(np.int32)
        self.const = np.asarray(const, dtype=float)
        self.scale = np.asarray(scale, dtype=float)
        self.idx = np.asarray(idx, dtype=np.int64)

    def matrix(self, src: Array) -> sp.csc_matrix:
        vals = self.const + self.scale * np.append(src, 0.0)[self.idx]
        data = np.bincount(self.slot, weights=vals, minlength=self.nnz)
        return sp.csc_matrix((data, self.indices.copy(), self.indptr.copy()), shape=self.shape)


class GeneralSparseBuilder:
    """Sparse QP of the general scheme (module docstring): ``z = [u, σ, x_0..x_N]``.

    Simple bounds on ``u`` (per stage) and ``σ ≥ 0``; general rows: the dynamics (``x_0 =
    s`` first, equalities), then one row per hard constraint row and one per finite side
    of a soft one. The patterns of ``P`` (upper triangle) and ``C`` are fixed at
    construction; θ only changes values. Requires ``H_l ⪰ 0`` and ``H_Vf ⪰ 0``.
    """

    form = "sparse"
    general = True

    def __init__(self, spec: Any) -> None:
        self.spec = spec
        nx, nu, N = spec.nx, spec.nu, spec.horizon
        self.nx, self.nu, self.N = nx, nu, N
        self.gpow = spec.gamma ** np.arange(N + 1)
        self.disc_f = self.gpow[:N] if spec.discount_f else np.ones(N)
        self.rows = R = _Rows(spec)
        self.n_u = N * nu
        self.soft_rows = np.flatnonzero(R.soft)
        self.n_sigma = int(self.soft_rows.size)
        self.w_lin = R.w1[self.soft_rows]
        self.w_quad = R.w2[self.soft_rows]
        self.n_bounded = self.n_u + self.n_sigma
        self.ix0 = self.n_bounded
        self.n = self.ix0 + (N + 1) * nx
        self.zero_gain = np.zeros((nu, nx))
        self.sizes = p_sizes(nx, nu, N)
        self.n_p = sum(r * c for r, c in self.sizes.values())
        self.n_xi = nx + self.n_p
        off = nx
        self.xi_off = {}
        for key, (r, c) in self.sizes.items():
            self.xi_off[key] = off
            off += r * c
        self._build()

    # -------------------------------------------------------------- indices
    def xi(self, k: int) -> int:
        """Index of ``x_k`` in ``z``."""
        return self.ix0 + k * self.nx

    def ui(self, k: int) -> int:
        """Index of ``u_k`` in ``z``."""
        return k * self.nu

    def _build(self) -> None:
        nx, nu, N, R = self.nx, self.nu, self.N, self.rows
        nz = nx + nu
        # θ source of the matrices: [H_l, H_Vf, A, B] raveled
        self.src_off = {"H_l": 0, "H_Vf": nz * nz, "A": nz * nz + nx * nx,
                        "B": nz * nz + 2 * nx * nx}
        pr, pc, pconst, pscale, pidx = [], [], [], [], []

        def pent(r, c, const, scale, idx):
            if r > c:
                r, c = c, r
            pr.append(r)
            pc.append(c)
            pconst.append(const)
            pscale.append(scale)
            pidx.append(idx)

        for k in range(N):
            gi = np.r_[self.xi(k) + np.arange(nx), self.ui(k) + np.arange(nu)]
            for a in range(nz):
                for b in range(nz):
                    if gi[a] <= gi[b]:
                        # the upper entry stores H[a, b] (H symmetric)
                        pent(gi[a], gi[b], 0.0, self.gpow[k], a * nz + b)
        xN = self.xi(N) + np.arange(nx)
        for a in range(nx):
            for b in range(a, nx):
                pent(xN[a], xN[b], 0.0, self.gpow[N], self.src_off["H_Vf"] + a * nx + b)
        Rdu = self.spec.general.R_du
        if np.any(Rdu):
            for k in range(N):
                uk = self.ui(k) + np.arange(nu)
                for a in range(nu):
                    for b in range(a, nu):
                        pent(uk[a], uk[b], 2 * self.gpow[k] * Rdu[a, b], 0.0, -1)
                if k >= 1:
                    up = self.ui(k - 1) + np.arange(nu)
                    for a in range(nu):
                        for b in range(a, nu):
                            pent(up[a], up[b], 2 * self.gpow[k] * Rdu[a, b], 0.0, -1)
                        for b in range(nu):
                            pent(up[a], uk[b], -2 * self.gpow[k] * Rdu[a, b], 0.0, -1)
        for j in range(self.n_sigma):
            pent(self.n_u + j, self.n_u + j, self.w_quad[j], 0.0, -1)
        self.P_pat = _Pattern((self.n, self.n), pr, pc, pconst, pscale, pidx)
        # C: dynamics ((N+1) nx rows), then the constraint rows
        cr, cc, cconst, cscale, cidx = [], [], [], [], []

        def cent(r, c, const, scale, idx):
            cr.append(r)
            cc.append(c)
            cconst.append(const)
            cscale.append(scale)
            cidx.append(idx)

        for i in range(nx):
            cent(i, self.xi(0) + i, 1.0, 0.0, -1)
        for k in range(N):
            r0 = (k + 1) * nx
            for i in range(nx):
                cent(r0 + i, self.xi(k + 1) + i, 1.0, 0.0, -1)
                for j in range(nx):
                    cent(r0 + i, self.xi(k) + j, 0.0, -1.0, self.src_off["A"] + i * nx + j)
                for j in range(nu):
                    cent(r0 + i, self.ui(k) + j, 0.0, -1.0, self.src_off["B"] + i * nu + j)
        self.n_dyn = (N + 1) * nx
        row = self.n_dyn
        # QP rows of the logical rows: (logical row, side) with side 0 both, -1 lower, +1 upper
        q_rows, q_side = [], []
        sig_of = -np.ones(R.n, dtype=int)
        sig_of[self.soft_rows] = np.arange(self.n_sigma)
        for r in range(R.n):
            sides = [0] if not R.soft[r] else [s for s, b in ((-1, R.lo[r]), (1, R.hi[r]))
                                               if np.isfinite(b)]
            for side in sides:
                k = R.k[r]
                for j in np.flatnonzero(R.cx[r]):
                    cent(row, self.xi(k) + j, R.cx[r, j], 0.0, -1)
                if k < N:
                    for j in np.flatnonzero(R.cu[r]):
                        cent(row, self.ui(k) + j, R.cu[r, j], 0.0, -1)
                if k >= 1:
                    for j in np.flatnonzero(R.cp[r]):
                        cent(row, self.ui(k - 1) + j, R.cp[r, j], 0.0, -1)
                if side:
                    cent(row, self.n_u + sig_of[r], -float(side), 0.0, -1)
                q_rows.append(r)
                q_side.append(side)
                row += 1
        self.offset_rows = {
            name: np.array([i for i, fl in enumerate(R.field) if fl == name], dtype=int)
            for name in ("x", "e", "e_f")}
        self.q_rows = np.array(q_rows, dtype=int)
        self.q_side = np.array(q_side, dtype=int)
        self.sig_of = sig_of
        self.m = row
        self.C_pat = _Pattern((self.m, self.n), cr, cc, cconst, cscale, cidx)
        # L_ξ: ξ → row bounds (θ-independent): x_0 = s, δ_k on the dynamics, u_{-1} at k = 0
        Lr, Lc, Lv = list(range(nx)), list(range(nx)), [1.0] * nx
        od = self.xi_off["d"]
        for k in range(N):
            for i in range(nx):
                Lr.append((k + 1) * nx + i)
                Lc.append(od + k * nx + i)
                Lv.append(1.0)
        ou = self.xi_off["u_prev"]
        for t, r in enumerate(self.q_rows):
            if R.k[r] == 0 and np.any(R.cp[r]):
                for j in np.flatnonzero(R.cp[r]):
                    Lr.append(self.n_dyn + t)
                    Lc.append(ou + j)
                    Lv.append(-R.cp[r, j])
        self.L_xi = sp.csr_matrix((Lv, (Lr, Lc)), shape=(self.m, self.n_xi))
        # static parts of the row bounds
        lo = np.zeros(self.m)
        hi = np.zeros(self.m)
        qlo = np.where(self.q_side == 1, -np.inf, R.lo[self.q_rows])
        qhi = np.where(self.q_side == -1, np.inf, R.hi[self.q_rows])
        lo[self.n_dyn:] = qlo
        hi[self.n_dyn:] = qhi
        self.lo_static, self.hi_static = lo, hi
        g = self.spec.general
        self.lb = np.concatenate([g.u_lb.ravel(), np.zeros(self.n_sigma)])
        self.ub = np.concatenate([g.u_ub.ravel(), np.full(self.n_sigma, np.inf)])
        nb = self.n_bounded
        LS = sp.vstack([sp.csr_matrix((nb, self.n_xi)), self.L_xi], format="csr")
        self.LS_all = LS
        self._lo0_static = np.concatenate([self.lb, lo])
        self._hi0_static = np.concatenate([self.ub, hi])

    # -------------------------------------------------------------- numbers
    def assemble(self, theta: Any) -> QPData:
        """Build the per-θ data (``Qs``/``Ls``/``cs``/``Css``: the maps in ``ξ = [s; p]``)."""
        return self.assemble_values(theta.values)

    def assemble_values(self, v: Any) -> QPData:
        """:meth:`assemble` from a mapping of θ's fields (``e``/``e_f`` may be absent)."""
        nx, nu, N, R = self.nx, self.nu, self.N, self.rows
        g = self.gpow
        H, h, f = v["H_l"], v["h_l"], v["f"]
        HV, hV = v["H_Vf"], v["h_Vf"]
        src = np.concatenate([H.ravel(), HV.ravel(), v["A"].ravel(), v["B"].ravel()])
        P = self.P_pat.matrix(src)
        C = self.C_pat.matrix(src)
        n = self.n
        q0 = np.zeros(n)
        df = self.disc_f
        q0[: self.n_u] = (g[:N, None] * h[nx:] + df[:, None] * f[nx:]).ravel()
        q0[self.n_u: self.n_bounded] = self.w_lin
        qx = np.empty((N + 1, nx))
        qx[:N] = g[:N, None] * h[:nx] + df[:, None] * f[:nx]
        qx[N] = g[N] * hV
        q0[self.ix0:] = qx.ravel()
        # Q_ξ: the references shift the linear terms by −γ^k H r_k
        Qx = np.zeros((n, self.n_xi))
        oxr, our = self.xi_off["x_ref"], self.xi_off["u_ref"]
        for k in range(N):
            rows = np.r_[self.xi(k) + np.arange(nx), self.ui(k) + np.arange(nu)]
            cols = np.r_[oxr + k * nx + np.arange(nx), our + k * nu + np.arange(nu)]
            Qx[np.ix_(rows, cols)] = -g[k] * H
        rN = self.xi(N) + np.arange(nx)
        cN = oxr + N * nx + np.arange(nx)
        Qx[np.ix_(rN, cN)] = -g[N] * HV
        Rdu = self.spec.general.R_du
        ou = self.xi_off["u_prev"]
        Qx[:nu, ou:ou + nu] = -2.0 * Rdu
        # bounds: θ offsets on the constraint rows (x_lb/x_ub on the state rows, e, e_f)
        lo_r, hi_r = R.lo.copy(), R.hi.copy()
        for name, sel in self.offset_rows.items():
            if name == "x":
                lo_r[sel] += v["x_lb"][R.idx[sel]]
                hi_r[sel] += v["x_ub"][R.idx[sel]]
            elif name in v:
                hi_r[sel] += v[name][R.idx[sel]]
        lo = self.lo_static.copy()
        hi = self.hi_static.copy()
        qr, qs = self.q_rows, self.q_side
        lo[self.n_dyn:] = np.where(qs == 1, -np.inf, lo_r[qr])
        hi[self.n_dyn:] = np.where(qs == -1, np.inf, hi_r[qr])
        lo[nx:self.n_dyn] = np.tile(v["b"], N)
        hi[nx:self.n_dyn] = lo[nx:self.n_dyn]
        # the constant: c0 + c_ξᵀξ + ½ ξᵀ C_ξξ ξ
        c0 = float(v["V0"] + v["c_lam"] + v["c_l"] * g[:N].sum() + g[N] * v["c_Vf"])
        cs = np.zeros(self.n_xi)
        Css = np.zeros((self.n_xi, self.n_xi))
        cs[:nx] = v["h_lam"]
        Css[:nx, :nx] = v["H_lam"]
        for k in range(N):
            cols = np.r_[oxr + k * nx + np.arange(nx), our + k * nu + np.arange(nu)]
            cs[cols] = -g[k] * h
            Css[np.ix_(cols, cols)] = g[k] * H
        cs[cN] = -g[N] * hV
        Css[np.ix_(cN, cN)] = g[N] * HV
        Css[ou:ou + nu, ou:ou + nu] = 2.0 * Rdu
        return QPData(P, C, q0, Qx, lo, hi, self.L_xi, self.lb, self.ub, c0, cs, Css,
                      {"lo0": np.concatenate([self.lb, lo]),
                       "hi0": np.concatenate([self.ub, hi]), "LS_all": self.LS_all,
                       "A": np.asarray(v["A"], dtype=float)})

    def vectors(self, data: QPData, s: Array, a: Array | None, p: Array | None = None
                ) -> QPVectors:
        """Per-solve vectors for ``ξ = [s; p]`` (and ``u_0 = a`` for Qθ)."""
        ex = data.extra
        xi = np.concatenate((s, self._zero_p() if p is None else p))
        eq = ex.get("eqV")
        if eq is None:
            eq = ex["eqV"] = ex["lo0"] == ex["hi0"]
            eqq = eq.copy()
            eqq[: self.nu] = True
            ex["eqQ"] = eqq
            LS = ex["LS_all"]
            if not sp.issparse(LS):  # the columns of ξ that move a bound (s, δ, u_{-1})
                cols = np.flatnonzero(np.any(LS != 0, axis=0))
                ex["LS_cols"] = (np.ascontiguousarray(LS[:, cols]), cols)
        hit = ex.get("LS_cols")
        sh = ex["LS_all"] @ xi if hit is None else hit[0] @ xi[hit[1]]
        lo = ex["lo0"] + sh
        hi = ex["hi0"] + sh
        if a is not None:
            lo[: self.nu] = a
            hi[: self.nu] = a
            eq = ex["eqQ"]
        q = data.q0 + data.Qs @ xi
        const = data.c0 + xi @ (data.cs + 0.5 * (data.Css @ xi))
        return QPVectors(q, lo, hi, eq, float(const), self.n_bounded)

    def p_blocks(self, p: Array | None) -> tuple[Array, Array, Array, Array]:
        """Return views ``(δ, r^x, r^u, u_{−1})`` of the per-solve vector ``p`` (None: zero)."""
        pv = self._zero_p() if p is None else p
        nx, nu, N = self.nx, self.nu, self.N
        o = {k: v - nx for k, v in self.xi_off.items()}
        return (pv[o["d"]:o["d"] + N * nx].reshape(N, nx),
                pv[o["x_ref"]:o["x_ref"] + (N + 1) * nx].reshape(N + 1, nx),
                pv[o["u_ref"]:o["u_ref"] + N * nu].reshape(N, nu),
                pv[o["u_prev"]:o["u_prev"] + nu])

    @property
    def check_stages(self) -> tuple:
        """The per-scheme data of :func:`lqmpc.kernels.general.general_check`."""
        st = self.__dict__.get("_check_stages")
        if st is None:
            c = np.ascontiguousarray
            g = self.spec.general
            st = self.__dict__["_check_stages"] = (
                c(self.gpow, dtype=float), c(self.disc_f, dtype=float), c(g.R_du, dtype=float),
                c(self.w_lin, dtype=float), c(self.w_quad, dtype=float),
                c(g.u_lb, dtype=float), c(g.u_ub, dtype=float))
        return st

    def _zero_p(self) -> Array:
        z = self.__dict__.get("_zp")
        if z is None:
            z = self.__dict__["_zp"] = np.zeros(self.n_p)
            z.setflags(write=False)
        return z

    def stage0(self, theta: Any, s: Array) -> tuple[Array, Array, Array, float, int]:
        """No closed-form stage 0 here (``x_0`` is a variable): zeros (read-only)."""
        out = self.__dict__.get("_stage0")
        if out is None:
            z = np.zeros(self.nx)
            z.setflags(write=False)
            out = self.__dict__["_stage0"] = (z, z, z, 0.0, 0)
        return out

    def verify_layout(self) -> tuple:  # pragma: no cover - the general test does not use it
        """Unused: :func:`general_accept` reads the primal itself."""
        return ()

    # -------------------------------------------------------------- recovery
    def sparse_point(self, data: QPData, s: Array, p: Array | None, z: Array, y: Array
                     ) -> tuple[Array, Array]:
        """Return the sparse primal-dual point (this form's own)."""
        return z, y

    def structured(self, zs: Array, ys: Array, is_q: bool) -> Structured:
        """Structured primal-dual solution from the sparse point ``zs, ys``.

        Besides the fields of :class:`~lqmpc.mpc.qp.Structured` (the state-bound rows in
        ``mu_lb``/``mu_ub``/``sigma``) it carries ``rows``, the multiplier of every logical
        row (the order of ``self.rows``: state bounds, stage rows, terminal rows and
        equality, rate bounds; ``> 0`` on an active upper side, ``< 0`` on a lower one), and
        ``zs``, ``ys``, the sparse primal-dual point the gradients are computed at.
        """
        nx, nu, N, R = self.nx, self.nu, self.N, self.rows
        x = zs[self.ix0:].reshape(N + 1, nx).copy()
        u = zs[: self.n_u].reshape(N, nu).copy()
        nb = self.n_bounded
        yb, yg = ys[:nb], ys[nb:]
        yu = yb[: self.n_u].reshape(N, nu).copy()
        zeta = yu[0].copy() if is_q else np.zeros(nu)
        if is_q:  # u_0 = a: its multiplier is ζ, not a bound's
            yu[0] = 0.0
        nu_lb, nu_ub = np.maximum(-yu, 0.0), np.maximum(yu, 0.0)
        chi = -yg[nx:self.n_dyn].reshape(N, nx)
        yr = yg[self.n_dyn:]
        mu_lb = np.zeros((N + 1, nx))
        mu_ub = np.zeros((N + 1, nx))
        sigma = np.zeros((N + 1, nx))
        mu_sigma = np.zeros((N + 1, nx))
        mu_rows = np.zeros(R.n)  # ≥ 0 on the upper side, ≤ 0 on the lower side
        np.add.at(mu_rows, self.q_rows, yr)
        sig = zs[self.n_u:nb]
        musig = -yb[self.n_u:]
        for r in range(R.n):
            if R.kind[r] != "x":
                continue
            k, i = R.k[r], R.idx[r]
            sel = self.q_rows == r
            yv = yr[sel]
            mu_lb[k, i] = float(np.maximum(-yv, 0.0).sum())
            mu_ub[k, i] = float(np.maximum(yv, 0.0).sum())
            j = self.sig_of[r]
            if j >= 0:
                sigma[k, i] = sig[j]
                mu_sigma[k, i] = musig[j]
        out = Structured(x, u, sigma, chi, mu_lb, mu_ub, nu_lb, nu_ub, zeta, mu_sigma)
        out.rows = mu_rows  # type: ignore[attr-defined]
        out.zs, out.ys = zs, ys  # type: ignore[attr-defined]
        return out

    def recover(self, data: QPData, theta: Any, s: Array, z: Array, y: Array, is_q: bool,
                p: Array | None = None):
        """Structured primal-dual solution from the QP's ``z`` and ``y``."""
        zs, ys = self.sparse_point(data, s, p, z, y)
        return self.structured(zs, ys, is_q)
