r"""QP builders for the linear MPC scheme: condensed (states eliminated) and sparse (banded).

Both builders turn the scheme of ``eq:param_nmpc:valuefunction`` (and, with ``u0 = a``
imposed, ``eq:param_nmpc``) for a linear model into the canonical QP

.. math::

    \min_z \tfrac12 z^\top P z + q^\top z
    \quad\text{s.t.}\quad lb \le z_{[:n_b]} \le ub,\quad l \le C z \le u,

whose *structure* (dimensions, sparsity pattern) depends only on the scheme and whose
*numbers* are filled from θ (the builders' ``assemble``, e.g.
:meth:`lqmpc.mpc.condensed.CondensedBuilder.assemble`, once per θ) and from the state ``s``
(:meth:`vectors`, once per solve). Simple bounds act on the first ``n_bounded``
variables (inputs and slacks), the general rows hold the state-bound rows (and, in the
sparse form, the dynamics as equalities).

Dual convention (shared by every backend, the one of OSQP and DAQP): the multipliers
``y = (y_b, y_g)`` satisfy ``P z + q + [I 0]ᵀ y_b + Cᵀ y_g = 0`` with ``y_i < 0`` when the
lower bound of row ``i`` is active and ``y_i > 0`` when the upper bound is.
:meth:`lqmpc.mpc.condensed.CondensedBuilder.recover` (and
:meth:`lqmpc.mpc.sparse.SparseBuilder.recover`) maps them to the paper's multipliers
(section "Sensitivities of the ENMPC scheme"):
``χ_{k+1}`` for the dynamics (Lagrangian term ``χᵀ(f(x,u) − x₊)``), ``μ ≥ 0`` for the state
bounds ``h ≤ 0``, ``ν ≥ 0`` for the input bounds and ``ζ`` for ``u0 = a``.

Stage-0 state bounds involve no decision variable (``x0 = s``): their slack
``σ0 = max(0, x̲0 − s, s − x̄0)`` and multipliers are computed in closed form.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..kernels.condense import stage0 as _stage0

if TYPE_CHECKING:  # pragma: no cover
    from ..core.params import ParamSet as Theta
    from .spec import MPCSpec

__all__ = ["QPData", "QPVectors", "Structured", "QPLayout", "cholesky_condition"]

Array = NDArray[np.float64]


def cholesky_condition(P: Array) -> float:
    """Condition number of ``P`` estimated from its Cholesky factor ``L``.

    ``(max diag L / min diag L)²``, the estimate the condensed Hessian's check uses; ``inf``
    if the factorisation fails (``P`` not positive definite).
    """
    try:
        d = np.abs(np.diag(np.linalg.cholesky(P)))
    except np.linalg.LinAlgError:
        return float("inf")
    return float((d.max() / d.min()) ** 2)


@dataclasses.dataclass
class QPData:
    """Per-θ numbers of the QP (matrices and the affine maps of the vectors in ``s``).

    ``q = q0 + Qs @ s``; ``l = l0 + Ls @ s``; ``u = u0 + Ls @ s`` (general rows);
    the value constant is ``c0 + cs @ s + ½ sᵀ Css s``.
    """

    P: Array | sp.csc_matrix
    C: Array | sp.csc_matrix
    q0: Array
    Qs: Array
    l0: Array
    u0: Array
    Ls: Array
    lb: Array
    ub: Array
    c0: float
    cs: Array
    Css: Array
    extra: dict


@dataclasses.dataclass
class QPVectors:
    """Per-solve vectors of the QP: ``lo_all ≤ [z_b; C z] ≤ hi_all`` (bounds first)."""

    q: Array
    lo_all: Array
    hi_all: Array
    eq_all: NDArray[np.bool_]
    const: float
    nb: int

    @property
    def lb(self) -> Array:
        """Lower simple bounds."""
        return self.lo_all[: self.nb]

    @property
    def ub(self) -> Array:
        """Upper simple bounds."""
        return self.hi_all[: self.nb]

    @property
    def l(self) -> Array:  # noqa: E743
        """Lower bounds of the general rows."""
        return self.lo_all[self.nb :]

    @property
    def u(self) -> Array:
        """Upper bounds of the general rows."""
        return self.hi_all[self.nb :]


@dataclasses.dataclass
class Structured:
    """Primal-dual solution in the paper's structure.

    Attributes
    ----------
    x : ndarray, shape (N+1, nx)
        Predicted states, ``x[0] = s``.
    u : ndarray, shape (N, nu)
        Predicted inputs.
    sigma : ndarray, shape (N+1, nx)
        Slacks (zero rows for unconstrained stages).
    chi : ndarray, shape (N, nx)
        ``chi[k]`` multiplies ``A x_k + B u_k + b − x_{k+1}`` (the paper's χ_{k+1}).
    mu_lb, mu_ub : ndarray, shape (N+1, nx)
        ``≥ 0``; multiply ``x̲ + x_lb − σ − x ≤ 0`` and ``x − σ − x̄ − x_ub ≤ 0``.
    nu_lb, nu_ub : ndarray, shape (N, nu)
        ``≥ 0``; multiply ``u_lb − u ≤ 0`` and ``u − u_ub ≤ 0``.
    zeta : ndarray, shape (nu,)
        Multiplier of ``u0 − a = 0`` (zero for Vθ).
    mu_sigma : ndarray, shape (N+1, nx)
        ``≥ 0``; multiplies ``−σ ≤ 0``.
    """

    x: Array
    u: Array
    sigma: Array
    chi: Array
    mu_lb: Array
    mu_ub: Array
    nu_lb: Array
    nu_ub: Array
    zeta: Array
    mu_sigma: Array


class QPLayout:
    """Index bookkeeping shared by every builder (nominal and tree, condensed and sparse).

    Built from a validated :class:`~lqmpc.mpc.spec.MPCSpec` (``self.spec``); the builders
    never hold the scheme object.
    """

    def __init__(self, spec: MPCSpec) -> None:
        self.spec = spec
        mpc = spec
        nx, nu, N = mpc.nx, mpc.nu, mpc.horizon
        self.nx, self.nu, self.N = nx, nu, N
        # stages whose state bounds become QP rows (stage 0 is closed form)
        stages = list(range(1, N)) if mpc.constrain_stages else []
        if mpc.constrain_terminal:
            stages.append(N)
        self.cstages = np.array(stages, dtype=int)
        self.ncs = len(stages)
        self.n_u = N * nu
        #: states with a finite bound (only they get slacks and bound rows)
        self.bi = np.asarray(mpc.bounded_states, dtype=int)
        self.nbs = self.bi.size
        self.n_sigma = self.ncs * self.nbs
        self.ix_c = np.ix_(self.cstages, self.bi)
        g = mpc.gamma
        self.gpow = g ** np.arange(N + 1)
        self.disc_f = self.gpow[:N] if mpc.discount_f else np.ones(N)
        # slack weights per constrained stage (linear and quadratic)
        wl = []
        wq = []
        for k in stages:
            w = mpc.w_f if k == N else mpc.w
            w2 = mpc.w2_f if k == N else mpc.w2
            d = self.gpow[k] if mpc.discount_slack else 1.0
            wl.append(d * w[self.bi])
            wq.append(d * w2[self.bi])
        self._zeros_nx = np.zeros(nx)
        self._zeros_nx.setflags(write=False)
        self.zero_gain = np.zeros((nu, nx))
        self.zero_gain.setflags(write=False)
        self._false_nx = np.zeros(nx, dtype=bool)
        self.w_lin = np.concatenate(wl) if wl else np.zeros(0)
        self.w_quad = np.concatenate(wq) if wq else np.zeros(0)

    # --------------------------------------------------------------- helpers
    def bounds_offsets(self, theta: Theta) -> tuple[Array, Array]:
        """Effective state bounds ``x̲ + x_lb`` and ``x̄ + x_ub``."""
        return self.spec.x_lb + theta.values["x_lb"], self.spec.x_ub + theta.values["x_ub"]

    def powers(self, A: Array) -> tuple[Array, Array]:
        """Return ``Apow[k] = A^k`` (k = 0..N) and the block matrix ``M[k, j] = A^(k-j)``."""
        N, nx = self.N, self.nx
        Apow = np.empty((N + 1, nx, nx))
        Apow[0] = np.eye(nx)
        for k in range(1, N + 1):
            Apow[k] = A @ Apow[k - 1]
        # M: x_{k+1} = sum_{j<=k} A^{k-j} (B u_j + b) + A^{k+1} s ; block (k, j), k,j = 0..N-1
        idx = np.arange(N)
        diff = idx[:, None] - idx[None, :]
        blocks = np.where(
            (diff >= 0)[:, :, None, None], Apow[np.clip(diff, 0, N)], 0.0
        )  # (N, N, nx, nx)
        M = blocks.transpose(0, 2, 1, 3).reshape(N * nx, N * nx)
        return Apow, M

    def stage0(self, theta: Theta, s: Array) -> tuple[Array, Array, Array, float, int]:
        """Closed-form stage-0 slack and multipliers: ``(σ0, μlb0, μub0, cost, n_weak)``."""
        if not self.spec.constrain_x0:
            z = self._zeros_nx
            return z, z, z, 0.0, 0
        lo, hi = self.bounds_offsets(theta)
        return _stage0(lo, hi, self.spec.w, self.spec.w2, s)

    def vectors(self, data: QPData, s: Array, a: Array | None) -> QPVectors:
        """Per-solve vectors for state ``s`` (and ``u0 = a`` for Qθ); a few products."""
        ex = data.extra
        LS = ex.get("LS_all")
        if LS is None:
            nb = self.n_bounded
            LS = np.zeros((nb + data.Ls.shape[0], self.nx))
            LS[nb:] = data.Ls
            LBs = ex.get("LBs")
            if LBs is not None:
                LS[:nb] = LBs
            ex["LS_all"] = LS
            ex["lo0"] = np.concatenate((data.lb, data.l0))
            ex["hi0"] = np.concatenate((data.ub, data.u0))
            eq = ex["lo0"] == ex["hi0"]
            ex["eqV"] = eq
            eqq = eq.copy()
            eqq[: self.nu] = True
            ex["eqQ"] = eqq
            ex["Css_half"] = 0.5 * data.Css
        sh = LS @ s
        lo = ex["lo0"] + sh
        hi = ex["hi0"] + sh
        if a is None:
            eq = ex["eqV"]
        else:
            nu = self.nu
            a0 = a + sh[:nu]
            lo[:nu] = a0
            hi[:nu] = a0
            eq = ex["eqQ"]
        q = data.q0 + data.Qs @ s
        const = data.c0 + s @ (data.cs + ex["Css_half"] @ s)
        return QPVectors(q, lo, hi, eq, float(const), self.n_bounded)

    def value_constant(
        self, theta: Theta, H_l: Array | None = None, h_l: Array | None = None,
        f: Array | None = None,
    ) -> tuple[float, Array, Array]:
        """Terms of the cost that depend on ``s`` only: ``c0 + csᵀs + ½sᵀCss s``.

        ``H_l, h_l, f`` override θ's (the prestabilised condensed form passes its
        transformed stage cost).
        """
        v = theta.values
        nx, N = self.nx, self.N
        H_l = v["H_l"] if H_l is None else H_l
        h_l = v["h_l"] if h_l is None else h_l
        f = v["f"] if f is None else f
        c0 = float(
            v["V0"]
            + v["c_lam"]
            + v["c_l"] * self.gpow[:N].sum()
            + self.gpow[N] * v["c_Vf"]
        )
        cs = v["h_lam"] + h_l[:nx] + self.disc_f[0] * f[:nx]
        Css = v["H_lam"] + H_l[:nx, :nx]
        return c0, cs, Css

    def verify_layout(self) -> tuple:
        """Where the primal lies in the QP's ``z``, for :func:`lqmpc.kernels.verify.check_point`.

        ``(vmap, n_u, sig_k, sig_j, x_off)``: the variables (one scenario: all of ``z``), the
        number of inputs that open them, the stage and state of every slack variable, and
        the first state variable (``-1`` in the condensed form, whose states are eliminated).
        """
        return (np.arange(self.n, dtype=np.int64)[None], int(self.n_u),
                np.repeat(self.cstages, self.nbs).astype(np.int64),
                np.tile(self.bi, self.ncs).astype(np.int64),
                int(self.ix0) if getattr(self, "form", "") == "sparse" else -1)

    def input_bounds(self) -> tuple[Array, Array]:
        """Return the simple bounds of the inputs, stacked over the horizon."""
        return np.tile(self.spec.u_lb, self.N), np.tile(self.spec.u_ub, self.N)

    def split_state_rows(
        self, yg: Array, offset: int
    ) -> tuple[Array, Array]:
        """Map the duals of the state-bound rows to ``μ_lb, μ_ub`` of shape (N+1, nx)."""
        nx, ncs = self.nx, self.ncs
        n = self.n_sigma
        mu_lb = np.zeros((self.N + 1, nx))
        mu_ub = np.zeros((self.N + 1, nx))
        if n:
            mu_lb[self.ix_c] = (-yg[offset : offset + n]).reshape(ncs, self.nbs)
            mu_ub[self.ix_c] = yg[offset + n : offset + 2 * n].reshape(ncs, self.nbs)
        return mu_lb, mu_ub

    def split_bounds(self, yb: Array, sigma_flat: Array, is_q: bool) -> tuple:
        """Map duals of the simple bounds to ``ν_lb, ν_ub, ζ, μ_σ``."""
        nu, N, nx = self.nu, self.N, self.nx
        yu = yb[: self.n_u].reshape(N, nu)
        nu_lb = np.maximum(-yu, 0.0)
        nu_ub = np.maximum(yu, 0.0)
        zeta = np.zeros(nu)
        if is_q:
            zeta = yu[0].copy()
            nu_lb[0] = 0.0
            nu_ub[0] = 0.0
        mu_sigma = np.zeros((N + 1, nx))
        if self.ncs:
            mu_sigma[self.ix_c] = (-yb[self.n_u : self.n_u + self.n_sigma]).reshape(
                self.ncs, self.nbs
            )
        sigma = np.zeros((N + 1, nx))
        if self.ncs:
            sigma[self.ix_c] = sigma_flat.reshape(self.ncs, self.nbs)
        return nu_lb, nu_ub, zeta, mu_sigma, sigma

    def adjoint(self, theta: Theta, x: Array, u: Array, mu_lb: Array, mu_ub: Array, M: Array):
        """Dynamics multipliers from stationarity w.r.t. the states (backward recursion).

        ``χ_{k} = g_k + Aᵀ χ_{k+1}`` with ``g_k = ∂cost/∂x_k + μ_ub,k − μ_lb,k``, solved in one
        product with the block-Toeplitz matrix ``M`` of powers of A.
        """
        v = theta.values
        nx, N = self.nx, self.N
        H_l, h_l, f = v["H_l"], v["h_l"], v["f"]
        z = np.hstack([x[1:N], u[1:N]])  # stages 1..N-1
        g = np.empty((N, nx))
        g[: N - 1] = self.gpow[1:N, None] * (z @ H_l[:nx].T + h_l[:nx]) + self.disc_f[
            1:N, None
        ] * f[:nx]
        g[N - 1] = self.gpow[N] * (v["H_Vf"] @ x[N] + v["h_Vf"])
        g += mu_ub[1:] - mu_lb[1:]
        chi = (M.T @ g.ravel()).reshape(N, nx)
        return chi
