"""The sparse QP of the linear MPC scheme: states kept, banded, fixed sparsity pattern.

See :mod:`lqmpc.mpc.qp` for the canonical QP and the dual convention.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .qp import QPData, QPLayout, Structured

if TYPE_CHECKING:  # pragma: no cover
    from ..core.params import ParamSet as Theta
    from .spec import MPCSpec

__all__ = ["SparseBuilder"]

Array = NDArray[np.float64]


class SparseBuilder(QPLayout):
    """Sparse QP: states kept as variables, banded structure, size linear in ``N``.

    Variables ``z = [u_0..u_{N-1}, σ_c, x_1..x_N]``; general rows: the dynamics
    ``x_{k+1} − A x_k − B u_k = b`` (``x_1 − B u_0 = A s + b``) as equalities, then the
    state-bound rows. The sparsity pattern of ``P`` and ``C`` is fixed at construction
    (every entry of A, B and of the Hessians is structural), so θ changes are in-place
    value updates (OSQP's ``Px``/``Ax``). Requires ``H_l ⪰ 0`` and ``H_Vf ⪰ 0``.
    """

    form = "sparse"

    def __init__(self, spec: MPCSpec) -> None:
        super().__init__(spec)
        nx, N = self.nx, self.N
        self.n_bounded = self.n_u + self.n_sigma
        self.ix0 = self.n_bounded  # first state variable
        self.n = self.n_bounded + N * nx
        self.m = N * nx + 2 * self.n_sigma
        self._build_patterns()

    # ------------------------------------------------------------ structure
    def _xi(self, k: int) -> int:
        """Index of x_k (k >= 1) in z."""
        return self.ix0 + (k - 1) * self.nx

    def _build_patterns(self) -> None:
        nx, nu, N = self.nx, self.nu, self.N
        # P (upper triangle); entries tagged by (kind, k, i, j)
        pr, pc, tag = [], [], []

        def add_block(r0, c0, nr, nc, kind, k, upper_only):
            for i in range(nr):
                for j in range(nc):
                    r, c = r0 + i, c0 + j
                    if upper_only and r > c:
                        continue
                    pr.append(r)
                    pc.append(c)
                    tag.append((kind, k, i, j))

        for k in range(N):
            add_block(k * nu, k * nu, nu, nu, "uu", k, True)
        for k in range(1, N):
            add_block(k * nu, self._xi(k), nu, nx, "ux", k, False)
            add_block(self._xi(k), self._xi(k), nx, nx, "xx", k, True)
        add_block(self._xi(N), self._xi(N), nx, nx, "vf", N, True)
        for i in range(self.n_sigma):
            pr.append(self.n_u + i)
            pc.append(self.n_u + i)
            tag.append(("ss", 0, i, i))
        order = np.arange(len(pr), dtype=float) + 1.0
        Pm = sp.coo_matrix((order, (pr, pc)), shape=(self.n, self.n)).tocsc()
        perm = Pm.data.astype(int) - 1
        self._P_pattern = Pm
        self._P_tags = [tag[i] for i in perm]
        # C: dynamics then state rows
        cr, cc, ctag = [], [], []
        for k in range(N):
            r0 = k * nx
            for i in range(nx):
                cr.append(r0 + i)
                cc.append(self._xi(k + 1) + i)
                ctag.append(("I", 0, 0, 0))
                for j in range(nu):
                    cr.append(r0 + i)
                    cc.append(k * nu + j)
                    ctag.append(("B", k, i, j))
                if k >= 1:
                    for j in range(nx):
                        cr.append(r0 + i)
                        cc.append(self._xi(k) + j)
                        ctag.append(("A", k, i, j))
        base = N * nx
        for side, sgn in ((0, 1.0), (1, -1.0)):
            for c, k in enumerate(self.cstages):
                for ii, i in enumerate(self.bi):
                    r = base + side * self.n_sigma + c * self.nbs + ii
                    cr.append(r)
                    cc.append(self._xi(k) + i)
                    ctag.append(("I", 0, 0, 0))
                    cr.append(r)
                    cc.append(self.n_u + c * self.nbs + ii)
                    ctag.append(("S", 0, 0, int(sgn)))
        order = np.arange(len(cr), dtype=float) + 1.0
        Cm = sp.coo_matrix((order, (cr, cc)), shape=(self.m, self.n)).tocsc()
        perm = Cm.data.astype(int) - 1
        self._C_pattern = Cm
        self._C_tags = [ctag[i] for i in perm]
        # vectorised value maps: for each nnz, where its value comes from
        self._P_src = self._tag_index(self._P_tags, "P")
        self._C_src = self._tag_index(self._C_tags, "C")

    def _tag_index(self, tags, which):
        """Turn tags into (source-array id, flat index, scale-id) arrays for fast filling."""
        nx = self.nx
        src = np.empty(len(tags), dtype=int)
        idx = np.empty(len(tags), dtype=int)
        k_of = np.empty(len(tags), dtype=int)
        sign = np.ones(len(tags))
        nz = self.nx + self.nu
        for t, (kind, k, i, j) in enumerate(tags):
            k_of[t] = k
            if which == "P":
                if kind == "uu":
                    src[t], idx[t] = 0, (nx + i) * nz + (nx + j)
                elif kind == "ux":
                    src[t], idx[t] = 0, (nx + i) * nz + j
                elif kind == "xx":
                    src[t], idx[t] = 0, i * nz + j
                elif kind == "vf":
                    src[t], idx[t] = 1, i * nx + j
                else:  # slack quadratic
                    src[t], idx[t] = 2, i
            else:
                if kind == "I":
                    src[t], idx[t] = 3, 0
                elif kind == "B":
                    src[t], idx[t], sign[t] = 1, i * self.nu + j, -1.0
                elif kind == "A":
                    src[t], idx[t], sign[t] = 0, i * nx + j, -1.0
                else:  # slack in a state row
                    src[t], idx[t], sign[t] = 3, 0, float(j)
        return src, idx, k_of, sign

    # ------------------------------------------------------------ numbers
    def assemble(self, theta: Theta) -> QPData:
        """Build the per-θ values of the fixed sparsity pattern."""
        v = theta.values
        nx, nu, N = self.nx, self.nu, self.N
        H_l, h_l, f = v["H_l"], v["h_l"], v["f"]
        A, B, b = v["A"], v["B"], v["b"]
        src, idx, k_of, _ = self._P_src
        g = self.gpow
        vals = np.where(
            src == 0,
            H_l.ravel()[np.where(src == 0, idx, 0)] * g[k_of],
            np.where(
                src == 1,
                v["H_Vf"].ravel()[np.where(src == 1, idx, 0)] * g[N],
                self.w_quad[np.where(src == 2, idx, 0)] if self.n_sigma else 0.0,
            ),
        )
        P = self._P_pattern.copy()
        P.data = vals.astype(float)
        src, idx, _, sign = self._C_src
        cvals = np.where(
            src == 0,
            A.ravel()[np.where(src == 0, idx, 0)],
            np.where(src == 1, B.ravel()[np.where(src == 1, idx, 0)], 1.0),
        ) * sign
        C = self._C_pattern.copy()
        C.data = cvals.astype(float)
        # linear cost
        q0 = np.zeros(self.n)
        q0[: self.n_u] = (g[:N, None] * h_l[nx:] + self.disc_f[:, None] * f[nx:]).ravel()
        q0[self.n_u : self.n_bounded] = self.w_lin
        qx = np.empty((N, nx))
        qx[: N - 1] = g[1:N, None] * h_l[:nx] + self.disc_f[1:N, None] * f[:nx]
        qx[N - 1] = g[N] * v["h_Vf"]
        q0[self.ix0 :] = qx.ravel()
        Qs = np.zeros((self.n, nx))
        Qs[:nu] = H_l[nx:, :nx]  # stage-0 cross term
        # rows
        lo, hi = self.bounds_offsets(theta)
        dyn = np.tile(b, N)
        Ls = np.zeros((self.m, nx))
        Ls[:nx] = A
        inf = np.full(self.n_sigma, np.inf)
        l0 = np.concatenate([dyn, np.tile(lo[self.bi], self.ncs), -inf])
        u0 = np.concatenate([dyn, inf, np.tile(hi[self.bi], self.ncs)])
        lbu, ubu = self.input_bounds()
        lb = np.concatenate([lbu, np.zeros(self.n_sigma)])
        ub = np.concatenate([ubu, inf])
        c0, cs, Css = self.value_constant(theta)
        return QPData(P, C, q0, Qs, l0, u0, Ls, lb, ub, c0, cs, Css, {})

    def recover(self, data: QPData, theta: Theta, s: Array, z: Array, y: Array, is_q: bool):
        """Structured primal-dual solution; χ comes straight from the dynamics duals."""
        nx, nu, N = self.nx, self.nu, self.N
        x = np.vstack([s, z[self.ix0 :].reshape(N, nx)])
        u = z[: self.n_u].reshape(N, nu)
        yb, yg = y[: self.n_bounded], y[self.n_bounded :]
        nu_lb, nu_ub, zeta, mu_sigma, sigma = self.split_bounds(
            yb, z[self.n_u : self.n_bounded], is_q
        )
        chi = -yg[: N * nx].reshape(N, nx)
        mu_lb, mu_ub = self.split_state_rows(yg, N * nx)
        return Structured(x, u, sigma, chi, mu_lb, mu_ub, nu_lb, nu_ub, zeta, mu_sigma)
