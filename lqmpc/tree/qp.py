"""The scenario tree's QP: both builders and its structured primal-dual solution.

Both builders assemble the tree from the nominal builder's per-scenario data (so one scenario
gives the nominal QP number for number), with variables ``[u_0..u_{N_r−1} (shared),
u^1_{N_r..N−1}, …, u^{N_s}_{N_r..N−1}, σ, (x^1, …, x^{N_s} in the sparse form)]``.
:class:`TreeSpec` is the validated structure they read.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..mpc.condensed import CondensedBuilder
from ..mpc.qp import QPData, QPLayout, Structured
from ..mpc.sparse import SparseBuilder
from ..mpc.spec import MPCSpec
from .theta import TreeTheta

__all__ = ["SLACK_MODES", "TreeSpec", "TreeStructured", "TreeSparseBuilder",
           "TreeCondensedBuilder"]

Array = NDArray[np.float64]

#: Slack modes of :class:`lqmpc.TreeMPC`.
SLACK_MODES = ("per_scenario", "shared")


@dataclasses.dataclass(frozen=True, eq=False)
class TreeSpec(MPCSpec):
    """:class:`~lqmpc.mpc.spec.MPCSpec` plus the tree's structure.

    Attributes
    ----------
    n_scenarios : int
        ``N_s``.
    robust_horizon : int
        ``N_r``: the shared (non-anticipative) inputs.
    slacks : {"per_scenario", "shared"}
        One slack per scenario or one for all.
    """

    n_scenarios: int = 1
    robust_horizon: int = 1
    slacks: str = "per_scenario"


@dataclasses.dataclass
class TreeStructured:
    """Primal-dual solution of the tree: one :class:`lqmpc.mpc.qp.Structured` per scenario.

    Attributes
    ----------
    scenarios : tuple of Structured
        Scenario ``i``'s states, inputs (shared stages repeated), slacks and multipliers,
        in the conventions of :class:`~lqmpc.mpc.qp.Structured` (multipliers of the weighted
        tree Lagrangian, see the module docstring).
    W : ndarray, shape (N_s,)
        The probabilities the problem was solved with.
    robust_horizon : int
        Number of shared inputs ``N_r``.
    """

    scenarios: tuple[Structured, ...]
    W: Array
    robust_horizon: int

    def stack(self, name: str) -> Array:
        """Return field ``name`` of every scenario stacked on a leading axis (``(N_s, ...)``)."""
        return np.stack([getattr(sc, name) for sc in self.scenarios])

    def _mean(self, name: str) -> Array:
        return np.tensordot(self.W, self.stack(name), axes=1)

    @property
    def x(self) -> Array:
        """Expected predicted states ``Σ_i W_i x^i``, shape (N+1, nx)."""
        return self._mean("x")

    @property
    def u(self) -> Array:
        """Expected input plan ``Σ_i W_i u^i``, shape (N, nu) (the shared part is exact)."""
        return self._mean("u")

    @property
    def sigma(self) -> Array:
        """Expected slacks ``Σ_i W_i σ^i``, shape (N+1, nx)."""
        return self._mean("sigma")

    @property
    def zeta(self) -> Array:
        """Multiplier of ``u_0 = a`` (zero for Vθ)."""
        return self.scenarios[0].zeta


class _TreeBuilder(QPLayout):
    """Bookkeeping shared by both tree builders.

    ``vmap[i]`` maps the variables of the nominal QP of scenario ``i`` to the tree's,
    ``rmap[i]`` its general rows. ``n_sigma_1`` is one scenario's number of slacks. The
    inherited ``vectors``/``stage0``/``bounds_offsets`` of :class:`lqmpc.mpc.qp.QPLayout` apply
    unchanged (the first ``nu`` variables are the shared ``u_0``).
    """

    nominal: Any

    def _layout(self, mpc: TreeSpec, nominal) -> None:
        self.nominal = nominal
        nu, N = self.nu, self.N
        ns, Nr = mpc.n_scenarios, mpc.robust_horizon
        self.ns, self.Nr = ns, Nr
        self.shared_slacks = mpc.slacks == "shared"
        n1 = nominal.n_sigma
        self.n_sigma_1 = n1
        self.n_u = Nr * nu + ns * (N - Nr) * nu
        self.n_sigma = n1 if self.shared_slacks else ns * n1
        self.n_bounded = self.n_u + self.n_sigma
        groups = 1 if self.shared_slacks else ns
        self.w_lin = np.tile(nominal.w_lin, groups)
        self.w_quad = np.tile(nominal.w_quad, groups)
        tail = (N - Nr) * nu
        self.umap = []
        self.smap = []
        for i in range(ns):
            um = np.empty(N * nu, dtype=int)
            um[: Nr * nu] = np.arange(Nr * nu)
            um[Nr * nu :] = Nr * nu + i * tail + np.arange(tail)
            self.umap.append(um)
            off = 0 if self.shared_slacks else i * n1
            self.smap.append(self.n_u + off + np.arange(n1))

    def input_bounds(self) -> tuple[Array, Array]:
        """Return the bounds of the tree's input variables (shared, then the tails)."""
        k = self.n_u // self.nu
        return np.tile(self.spec.u_lb, k), np.tile(self.spec.u_ub, k)

    def _bounds(self) -> tuple[Array, Array]:
        lbu, ubu = self.input_bounds()
        lb = np.concatenate([lbu, np.zeros(self.n_sigma)])
        ub = np.concatenate([ubu, np.full(self.n_sigma, np.inf)])
        return lb, ub

    def scenario_data(self, theta: TreeTheta) -> list[QPData]:
        """Return the nominal QP data of every scenario (``θ`` with the scenario's model)."""
        return [self.nominal.assemble(theta.scenario_theta(i)) for i in range(self.ns)]

    def verify_layout(self) -> tuple:
        """Return where every scenario's variables lie in ``z`` (``QPLayout.verify_layout``)."""
        _, n_u, sig_k, sig_j, x_off = self.nominal.verify_layout()
        vmap = np.ascontiguousarray(np.stack(self.vmap), dtype=np.int64)
        return vmap, n_u, sig_k, sig_j, x_off

    def recover(self, data: QPData, theta: TreeTheta, s: Array, z: Array, y: Array,
                is_q: bool) -> TreeStructured:
        """Per-scenario primal-dual solutions from the tree QP's ``z`` and ``y``.

        Each scenario is recovered by the nominal builder from its slice of ``(z, y)``;
        the duals are divided by ``W_i`` first and the multipliers multiplied back, so that the
        condensed form's adjoint recursion (which uses the unweighted cost) gives the
        multipliers of the weighted Lagrangian.
        """
        W = data.extra["W"]
        nb = self.n_bounded
        yb, yg = y[:nb], y[nb:]
        scen_data = data.extra["scenarios"]
        out = []
        for i in range(self.ns):
            vm = self.vmap[i]
            zi = z[vm]
            nb1 = self.nominal.n_bounded
            yi = np.concatenate([yb[vm[:nb1]], yg[self.rmap[i]]]) / W[i]
            pd = self.nominal.recover(scen_data[i], theta.scenario_theta(i), s, zi, yi, is_q)
            for name in ("chi", "mu_lb", "mu_ub", "nu_lb", "nu_ub", "zeta", "mu_sigma"):
                setattr(pd, name, W[i] * getattr(pd, name))
            out.append(pd)
        return TreeStructured(tuple(out), W.copy(), self.Nr)


class TreeSparseBuilder(_TreeBuilder):
    """Sparse tree QP: every scenario's states kept, block structure, fixed sparsity pattern.

    Variables ``[u_shared, u^1_tail, …, u^{N_s}_tail, σ, x^1_{1..N}, …, x^{N_s}_{1..N}]``;
    general rows: the dynamics of every scenario (equalities), then the lower state-bound
    rows of every scenario, then the upper ones. ``P`` (upper triangle) and ``C`` are
    summed/stacked from the nominal :class:`lqmpc.mpc.sparse.SparseBuilder` data of each scenario
    into a pattern fixed at construction (scenarios sharing ``u_k`` add into one block).
    """

    form = "sparse"

    def __init__(self, spec: TreeSpec) -> None:
        super().__init__(spec)
        nominal = SparseBuilder(spec)
        self._layout(spec, nominal)
        nx, N, ns, n1 = self.nx, self.N, self.ns, self.n_sigma_1
        self.ix0 = self.n_bounded
        self.n = self.n_bounded + ns * N * nx
        self.m = ns * N * nx + 2 * ns * n1
        self.vmap, self.rmap = [], []
        for i in range(ns):
            xm = self.ix0 + i * N * nx + np.arange(N * nx)
            self.vmap.append(np.concatenate([self.umap[i], self.smap[i], xm]))
            self.rmap.append(np.concatenate([
                i * N * nx + np.arange(N * nx),
                ns * N * nx + i * n1 + np.arange(n1),
                ns * N * nx + ns * n1 + i * n1 + np.arange(n1),
            ]))
        self._P_pat, self._P_slots = self._pattern(nominal._P_pattern, self.n, self.n,
                                                   upper=True)
        self._C_pat, self._C_slots = self._pattern(nominal._C_pattern, self.m, self.n,
                                                   upper=False)

    def _pattern(self, nom: sp.csc_matrix, nrows: int, ncols: int, upper: bool):
        """Tree CSC pattern of the lifted nominal patterns, and each scenario's slots."""
        r0 = nom.indices
        c0 = np.repeat(np.arange(nom.shape[1]), np.diff(nom.indptr))
        keys = []
        for i in range(self.ns):
            c = self.vmap[i][c0]
            r = self.vmap[i][r0] if upper else self.rmap[i][r0]
            if upper:
                r, c = np.minimum(r, c), np.maximum(r, c)
            keys.append(c.astype(np.int64) * nrows + r)
        uniq = np.unique(np.concatenate(keys))
        rows = (uniq % nrows).astype(np.int32)
        cols = uniq // nrows
        indptr = np.zeros(ncols + 1, dtype=np.int32)
        np.add.at(indptr, cols + 1, 1)
        indptr = np.cumsum(indptr).astype(np.int32)
        pat = sp.csc_matrix((np.zeros(uniq.size), rows, indptr), shape=(nrows, ncols))
        slots = [np.searchsorted(uniq, k) for k in keys]
        return pat, slots

    def assemble(self, theta: TreeTheta, W: Array | None = None) -> QPData:
        """Per-θ values (``W`` overrides ``theta.W``: the data are affine in ``W``)."""
        W = theta.W if W is None else np.asarray(W, dtype=float)
        scen = self.scenario_data(theta)
        nx, n, m = self.nx, self.n, self.m
        nnzP = self._P_pat.nnz
        Pdata = np.zeros(nnzP)
        Cdata = np.empty(self._C_pat.nnz)
        q0 = np.zeros(n)
        Qs = np.zeros((n, nx))
        l0 = np.empty(m)
        u0 = np.empty(m)
        Ls = np.empty((m, nx))
        c0 = 0.0
        cs = np.zeros(nx)
        Css = np.zeros((nx, nx))
        for i, d in enumerate(scen):
            Pdata += np.bincount(self._P_slots[i], weights=W[i] * d.P.data, minlength=nnzP)
            Cdata[self._C_slots[i]] = d.C.data
            vm, rm = self.vmap[i], self.rmap[i]
            np.add.at(q0, vm, W[i] * d.q0)
            np.add.at(Qs, vm, W[i] * d.Qs)
            l0[rm], u0[rm], Ls[rm] = d.l0, d.u0, d.Ls
            c0 += W[i] * d.c0
            cs += W[i] * d.cs
            Css += W[i] * d.Css
        P = sp.csc_matrix((Pdata, self._P_pat.indices, self._P_pat.indptr), shape=(n, n))
        C = sp.csc_matrix((Cdata, self._C_pat.indices, self._C_pat.indptr), shape=(m, n))
        lb, ub = self._bounds()
        return QPData(P, C, q0, Qs, l0, u0, Ls, lb, ub, float(c0), cs, Css,
                      {"W": W, "scenarios": scen})


class TreeCondensedBuilder(_TreeBuilder):
    """Condensed tree QP: each scenario's states eliminated, variables ``[u_shared, u_tails, σ]``.

    ``P = Σ_i W_i S_iᵀ P_i S_i`` with ``P_i`` the nominal condensed Hessian of scenario ``i``
    (:class:`lqmpc.mpc.condensed.CondensedBuilder`) and ``S_i`` the selection of its inputs and
    slacks;
    the state-bound rows of the scenarios are stacked (lower rows of all scenarios, then
    upper). The reduced Hessian must be positive definite (checked by :class:`TreeMPC`).
    """

    form = "condensed"

    def __init__(self, spec: TreeSpec) -> None:
        super().__init__(spec)
        nominal = CondensedBuilder(spec)
        self._layout(spec, nominal)
        ns, n1 = self.ns, self.n_sigma_1
        self.n = self.n_bounded
        self.m = 2 * ns * n1
        self.vmap = [np.concatenate([self.umap[i], self.smap[i]]) for i in range(ns)]
        self.rmap = [np.concatenate([i * n1 + np.arange(n1), ns * n1 + i * n1 + np.arange(n1)])
                     for i in range(ns)]

    def assemble(self, theta: TreeTheta, W: Array | None = None) -> QPData:
        """Per-θ matrices (``W`` overrides ``theta.W``)."""
        W = theta.W if W is None else np.asarray(W, dtype=float)
        scen = self.scenario_data(theta)
        nx, n, m = self.nx, self.n, self.m
        P = np.zeros((n, n))
        C = np.zeros((m, n))
        q0 = np.zeros(n)
        Qs = np.zeros((n, nx))
        l0 = np.empty(m)
        u0 = np.empty(m)
        Ls = np.empty((m, nx))
        c0 = 0.0
        cs = np.zeros(nx)
        Css = np.zeros((nx, nx))
        for i, d in enumerate(scen):
            vm, rm = self.vmap[i], self.rmap[i]
            P[np.ix_(vm, vm)] += W[i] * d.P
            C[np.ix_(rm, vm)] = d.C
            q0[vm] += W[i] * d.q0
            Qs[vm] += W[i] * d.Qs
            l0[rm], u0[rm], Ls[rm] = d.l0, d.u0, d.Ls
            c0 += W[i] * d.c0
            cs += W[i] * d.cs
            Css += W[i] * d.Css
        lb, ub = self._bounds()
        Puu = P[: self.n_u, : self.n_u]
        return QPData(P, C, q0, Qs, l0, u0, Ls, lb, ub, float(c0), cs, Css,
                      {"W": W, "scenarios": scen, "Puu": Puu})
