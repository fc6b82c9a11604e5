r"""QP builders for the linear MPC scheme: condensed (states eliminated) and sparse (banded).

Both builders turn the scheme of ``eq:param_nmpc:valuefunction`` (and, with ``u0 = a``
imposed, ``eq:param_nmpc``) for a linear model into the canonical QP

.. math::

    \min_z \tfrac12 z^\top P z + q^\top z
    \quad\text{s.t.}\quad lb \le z_{[:n_b]} \le ub,\quad l \le C z \le u,

whose *structure* (dimensions, sparsity pattern) depends only on the scheme and whose
*numbers* are filled from θ (:meth:`assemble`, once per θ) and from the state ``s``
(:meth:`vectors`, once per solve). Simple bounds act on the first ``n_bounded``
variables (inputs and slacks), the general rows hold the state-bound rows (and, in the
sparse form, the dynamics as equalities).

Dual convention (shared by every backend, the one of OSQP and DAQP): the multipliers
``y = (y_b, y_g)`` satisfy ``P z + q + [I 0]ᵀ y_b + Cᵀ y_g = 0`` with ``y_i < 0`` when the
lower bound of row ``i`` is active and ``y_i > 0`` when the upper bound is. :meth:`recover`
maps them to the paper's multipliers (section "Sensitivities of the ENMPC scheme"):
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

from ._kernels import assemble_condensed as _assemble_condensed
from ._kernels import condense as _condense
from ._kernels import stage0 as _stage0

if TYPE_CHECKING:  # pragma: no cover
    from .mpc import LinearMPC
    from .theta import Theta

__all__ = ["QPData", "QPVectors", "Structured", "CondensedBuilder", "SparseBuilder"]

Array = NDArray[np.float64]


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


class _Common:
    """Shared index bookkeeping of both builders."""

    def __init__(self, mpc: LinearMPC) -> None:
        self.mpc = mpc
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
        self._ix_c = np.ix_(self.cstages, self.bi)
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
        self._false_nx = np.zeros(nx, dtype=bool)
        self.w_lin = np.concatenate(wl) if wl else np.zeros(0)
        self.w_quad = np.concatenate(wq) if wq else np.zeros(0)

    # --------------------------------------------------------------- helpers
    def bounds_offsets(self, theta: Theta) -> tuple[Array, Array]:
        """Effective state bounds ``x̲ + x_lb`` and ``x̄ + x_ub``."""
        return self.mpc.x_lb + theta.values["x_lb"], self.mpc.x_ub + theta.values["x_ub"]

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
        if not self.mpc.constrain_x0:
            z = self._zeros_nx
            return z, z, z, 0.0, 0
        lo, hi = self.bounds_offsets(theta)
        return _stage0(lo, hi, self.mpc.w, self.mpc.w2, s)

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

    def input_bounds(self) -> tuple[Array, Array]:
        """Return the simple bounds of the inputs, stacked over the horizon."""
        return np.tile(self.mpc.u_lb, self.N), np.tile(self.mpc.u_ub, self.N)

    def split_state_rows(
        self, yg: Array, offset: int
    ) -> tuple[Array, Array]:
        """Map the duals of the state-bound rows to ``μ_lb, μ_ub`` of shape (N+1, nx)."""
        nx, ncs = self.nx, self.ncs
        n = self.n_sigma
        mu_lb = np.zeros((self.N + 1, nx))
        mu_ub = np.zeros((self.N + 1, nx))
        if n:
            mu_lb[self._ix_c] = (-yg[offset : offset + n]).reshape(ncs, self.nbs)
            mu_ub[self._ix_c] = yg[offset + n : offset + 2 * n].reshape(ncs, self.nbs)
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
            mu_sigma[self._ix_c] = (-yb[self.n_u : self.n_u + self.n_sigma]).reshape(
                self.ncs, self.nbs
            )
        sigma = np.zeros((N + 1, nx))
        if self.ncs:
            sigma[self._ix_c] = sigma_flat.reshape(self.ncs, self.nbs)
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


class CondensedBuilder(_Common):
    """Condensed QP: inputs and slacks are the variables, states are eliminated.

    Variables ``z = [u_0..u_{N-1}, σ_c]`` (all simply bounded); general rows
    ``x_k + σ_k ≥ x̲_k`` then ``x_k − σ_k ≤ x̄_k`` for the constrained stages, with
    ``x = Φ s + Γ u + c``. The stage cost may be indefinite as long as the reduced
    Hessian ``P_uu`` is positive definite (checked in :meth:`assemble`).
    """

    form = "condensed"

    def __init__(self, mpc: LinearMPC) -> None:
        super().__init__(mpc)
        self.n = self.n_u + self.n_sigma
        self.n_bounded = self.n
        self.prestab = mpc.prestabilize
        self.n_in = (self.N - 1) * self.nu if self.prestab is not None else 0
        self.m = 2 * self.n_sigma + self.n_in
        self._precompute()

    def _precompute(self) -> None:
        """Templates of the per-θ matrices (constraint rows, simple bounds)."""
        nx = self.nx

        self._has_w_quad = bool(self.n_sigma and np.any(self.w_quad))
        self._rows_x = ((self.cstages[:, None] - 1) * nx + self.bi[None, :]).ravel()
        # (stage, state) of every lower state-bound row, for the compiled gradient
        self._row_stage = np.repeat(self.cstages, self.nbs).astype(np.int64)
        self._row_state = np.tile(self.bi, self.ncs).astype(np.int64)
        ns = self.n_sigma
        C = np.zeros((2 * ns, self.n))
        C[:ns, self.n_u :] = np.eye(ns)
        C[ns:, self.n_u :] = -np.eye(ns)
        self._C_template = C
        self._inf_s = np.full(ns, np.inf)
        self._minf_s = np.full(ns, -np.inf)
        lbu, ubu = self.input_bounds()
        self._lb_template = np.concatenate([lbu, np.zeros(ns)])
        self._ub_template = np.concatenate([ubu, np.full(ns, np.inf)])
        # scalars of the compiled assembly: V0, c_lam, c_l, c_Vf (per θ), then the quadratic
        # slack flag, Σ_{k<N} γ^k (numpy's sum, as in value_constant) and γ^N
        self._consts = np.array([0.0, 0.0, 0.0, 0.0, float(self._has_w_quad),
                                 self.gpow[: self.N].sum(), self.gpow[self.N]])

    def gain(self, A: Array, B: Array) -> Array:
        """Prestabilising gain ``K`` (``u = −K x + v``): the user's, or the LQR gain of (A, B).

        The LQR gain uses unit weights (undiscounted); it only conditions the condensed
        Hessian and does not change the optimum.
        """
        if isinstance(self.prestab, np.ndarray):
            return self.prestab
        import scipy.linalg as sla

        from .exceptions import ParameterError

        try:
            X = sla.solve_discrete_are(A, B, np.eye(self.nx), np.eye(self.nu))
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ParameterError(
                "prestabilize=True needs a stabilizable model (A, B); pass a gain instead"
            ) from exc
        return np.linalg.solve(np.eye(self.nu) + B.T @ X @ B, B.T @ X @ A)

    def assemble(self, theta: Theta) -> QPData:
        """Build the per-θ matrices (and the affine maps in ``s``).

        With prestabilisation the variables are ``v_k = u_k + K x_k``: the model becomes
        ``(A − BK, B)``, the stage cost is transformed by ``[x; u] = [[I, 0], [−K, I]][x; v]``,
        the bounds of ``u_0`` become ``s``-dependent simple bounds of ``v_0`` and those of
        ``u_1..u_{N−1}`` general rows.
        """
        v = theta.values
        if self.prestab is None and _assemble_condensed is not None:
            return self._assemble_compiled(v)
        nx, nu, N = self.nx, self.nu, self.N
        A, B, b = v["A"], v["B"], v["b"]
        H_l, h_l, f = v["H_l"], v["h_l"], v["f"]
        K = None
        M_orig = None
        if self.prestab is not None:
            K = self.gain(A, B)
            T = np.block([[np.eye(nx), np.zeros((nx, nu))], [-K, np.eye(nu)]])
            H_l, h_l, f = T.T @ H_l @ T, T.T @ h_l, T.T @ f
            M_orig = self.powers(A)[1]
            A = A - B @ K
        M, Gam, Phi, cvec, Puu, Qs_u, q_u, c0x, csx, Cssx = _condense(
            A, B, b, H_l, h_l, f, v["H_Vf"], v["h_Vf"], self.gpow, self.disc_f
        )
        n = self.n
        P = np.zeros((n, n))
        P[: self.n_u, : self.n_u] = Puu
        if self._has_w_quad:
            P[self.n_u :, self.n_u :] = np.diag(self.w_quad)
        # q(s) = q0 + Qs s
        Qs = np.zeros((n, nx))
        Qs[: self.n_u] = Qs_u
        q0 = np.concatenate((q_u, self.w_lin))
        # general rows: x_k + σ_k ≥ lo, then x_k − σ_k ≤ hi, for the constrained stages
        lo, hi = self.bounds_offsets(theta)
        rows_x = self._rows_x
        C = self._C_template.copy()
        Gc = Gam[rows_x]
        ns = self.n_sigma
        C[:ns, : self.n_u] = Gc
        C[ns : 2 * ns, : self.n_u] = Gc
        c_half = cvec[rows_x]
        l0 = np.concatenate((np.tile(lo[self.bi], self.ncs) - c_half, self._minf_s))
        u0 = np.concatenate((self._inf_s, np.tile(hi[self.bi], self.ncs) - c_half))
        Ls_half = -Phi[rows_x]
        Ls = np.concatenate((Ls_half, Ls_half))
        lb = self._lb_template.copy()
        ub = self._ub_template.copy()
        LBs = None
        if K is not None:
            # u_k = −K x_k + v_k, k = 1..N−1, as rows; v_0 ∈ [u_lb + K s, u_ub + K s]
            rows_u = ((np.arange(1, N)[:, None] - 1) * nx + np.arange(nx)[None, :])
            Ck = np.zeros((self.n_in, n))
            Lk = np.zeros((self.n_in, nx))
            ck = np.zeros(self.n_in)
            for j, k in enumerate(range(1, N)):
                r = slice(j * nu, (j + 1) * nu)
                Ck[r, : self.n_u] = -K @ Gam[rows_u[j]]
                Ck[r, k * nu : (k + 1) * nu] += np.eye(nu)
                Lk[r] = K @ Phi[rows_u[j]]
                ck[r] = K @ cvec[rows_u[j]]
            C = np.vstack([C, Ck])
            l0 = np.concatenate([l0, np.tile(self.mpc.u_lb, N - 1) + ck])
            u0 = np.concatenate([u0, np.tile(self.mpc.u_ub, N - 1) + ck])
            Ls = np.vstack([Ls, Lk])
            lb[nu : self.n_u] = -np.inf
            ub[nu : self.n_u] = np.inf
            LBs = np.zeros((self.n_bounded, nx))
            LBs[:nu] = K
        c0, cs, Css = self.value_constant(theta, H_l, h_l, f)
        # constant from the eliminated states: ½ X0ᵀQx X0 + qxᵀX0, X0 = Phi s + cvec
        c0 += c0x
        cs = cs + csx
        Css = Css + Cssx
        return QPData(
            P, C, q0, Qs, l0, u0, Ls, lb, ub, c0, cs, Css,
            {"M": M if M_orig is None else M_orig, "Gam": Gam, "Phi": Phi, "cvec": cvec,
             "Puu": Puu, "K": K, "LBs": LBs},
        )

    def _assemble_compiled(self, v) -> QPData:
        """:meth:`assemble` without prestabilisation in one compiled kernel (same numbers).

        Also fills the per-solve maps of :meth:`vectors` and ``extra["cond"]``, the
        condition number of ``Puu`` (``inf`` when it is not positive definite).
        """
        c = np.ascontiguousarray
        mpc = self.mpc
        consts = self._consts
        consts[0] = v["V0"]
        consts[1] = v["c_lam"]
        consts[2] = v["c_l"]
        consts[3] = v["c_Vf"]
        (M, Gam, Phi, cvec, Puu, P, C, q0, Qs, l0, u0, Ls, lb, ub, c0, cs, Css, LS_all, lo0,
         hi0, eqV, eqQ, Css_half, cond) = _assemble_condensed(
            c(v["A"]), c(v["B"]), c(v["b"]), c(v["H_l"]), c(v["h_l"]), c(v["f"]),
            c(v["H_Vf"]), c(v["h_Vf"]), self.gpow, self.disc_f, mpc.x_lb, c(v["x_lb"]),
            mpc.x_ub, c(v["x_ub"]), self._rows_x, self._row_state, self.w_lin, self.w_quad,
            self._lb_template, self._ub_template, c(v["h_lam"]), c(v["H_lam"]), consts,
        )
        extra = {"M": M, "Gam": Gam, "Phi": Phi, "cvec": cvec, "Puu": Puu, "K": None,
                 "LBs": None, "LS_all": LS_all, "lo0": lo0, "hi0": hi0, "eqV": eqV,
                 "eqQ": eqQ, "Css_half": Css_half, "cond": float(cond)}
        return QPData(P, C, q0, Qs, l0, u0, Ls, lb, ub, float(c0), cs, Css, extra)

    def recover(self, data: QPData, theta: Theta, s: Array, z: Array, y: Array, is_q: bool):
        """Structured primal-dual solution from the QP's ``z`` and ``y``."""
        nx, nu, N = self.nx, self.nu, self.N
        U = z[: self.n_u]
        X = data.extra["Phi"] @ s + data.extra["Gam"] @ U + data.extra["cvec"]
        x = np.vstack([s, X.reshape(N, nx)])
        u = U.reshape(N, nu)
        K = data.extra.get("K")
        if K is not None:
            u = u - x[:N] @ K.T
        yb, yg = y[: self.n_bounded], y[self.n_bounded :]
        nu_lb, nu_ub, zeta, mu_sigma, sigma = self.split_bounds(yb, z[self.n_u :], is_q)
        if K is not None and N > 1:
            yin = yg[2 * self.n_sigma :].reshape(N - 1, nu)
            nu_lb[1:] = np.maximum(-yin, 0.0)
            nu_ub[1:] = np.maximum(yin, 0.0)
        mu_lb, mu_ub = self.split_state_rows(yg, 0)
        chi = self.adjoint(theta, x, u, mu_lb, mu_ub, data.extra["M"])
        return Structured(x, u, sigma, chi, mu_lb, mu_ub, nu_lb, nu_ub, zeta, mu_sigma)


class SparseBuilder(_Common):
    """Sparse QP: states kept as variables, banded structure, size linear in ``N``.

    Variables ``z = [u_0..u_{N-1}, σ_c, x_1..x_N]``; general rows: the dynamics
    ``x_{k+1} − A x_k − B u_k = b`` (``x_1 − B u_0 = A s + b``) as equalities, then the
    state-bound rows. The sparsity pattern of ``P`` and ``C`` is fixed at construction
    (every entry of A, B and of the Hessians is structural), so θ changes are in-place
    value updates (OSQP's ``Px``/``Ax``). Requires ``H_l ⪰ 0`` and ``H_Vf ⪰ 0``.
    """

    form = "sparse"

    def __init__(self, mpc: LinearMPC) -> None:
        super().__init__(mpc)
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
