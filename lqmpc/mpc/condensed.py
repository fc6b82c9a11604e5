"""The condensed QP of the linear MPC scheme: inputs and slacks as variables, states eliminated.

See :mod:`lqmpc.mpc.qp` for the canonical QP and the dual convention. The per-θ condensing
is the one kernel :func:`lqmpc.kernels.condense.condense_into` (also the compiled learning
loop's); its numpy twin is used for the prestabilised form and without numba.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from ..exceptions import ParameterError
from ..kernels.condense import assemble_condensed as _assemble_condensed
from ..kernels.condense import condense as _condense
from .qp import QPData, QPLayout, Structured

if TYPE_CHECKING:  # pragma: no cover
    from ..core.params import ParamSet as Theta
    from .spec import MPCSpec

__all__ = ["CondensedBuilder"]

Array = NDArray[np.float64]


class CondensedBuilder(QPLayout):
    """Condensed QP: inputs and slacks are the variables, states are eliminated.

    Variables ``z = [u_0..u_{N-1}, σ_c]`` (all simply bounded); general rows
    ``x_k + σ_k ≥ x̲_k`` then ``x_k − σ_k ≤ x̄_k`` for the constrained stages, with
    ``x = Φ s + Γ u + c``. The stage cost may be indefinite as long as the reduced
    Hessian ``P_uu`` is positive definite (checked in :meth:`assemble`).
    """

    form = "condensed"

    def __init__(self, spec: MPCSpec) -> None:
        super().__init__(spec)
        self.n = self.n_u + self.n_sigma
        self.n_bounded = self.n
        self.prestab = spec.prestabilize
        self.n_in = (self.N - 1) * self.nu if self.prestab is not None else 0
        self.m = 2 * self.n_sigma + self.n_in
        self._precompute()

    def _precompute(self) -> None:
        """Templates of the per-θ matrices (constraint rows, simple bounds)."""
        nx = self.nx

        self.has_w_quad = bool(self.n_sigma and np.any(self.w_quad))
        self.rows_x = ((self.cstages[:, None] - 1) * nx + self.bi[None, :]).ravel()
        # (stage, state) of every lower state-bound row, for the compiled gradient
        self.row_stage = np.repeat(self.cstages, self.nbs).astype(np.int64)
        self.row_state = np.tile(self.bi, self.ncs).astype(np.int64)
        ns = self.n_sigma
        C = np.zeros((2 * ns, self.n))
        C[:ns, self.n_u :] = np.eye(ns)
        C[ns:, self.n_u :] = -np.eye(ns)
        self.C_template = C
        self._inf_s = np.full(ns, np.inf)
        self._minf_s = np.full(ns, -np.inf)
        lbu, ubu = self.input_bounds()
        self.lb_template = np.concatenate([lbu, np.zeros(ns)])
        self.ub_template = np.concatenate([ubu, np.full(ns, np.inf)])
        # scalars of the compiled assembly: V0, c_lam, c_l, c_Vf (per θ), then the quadratic
        # slack flag, Σ_{k<N} γ^k (numpy's sum, as in value_constant) and γ^N
        self.consts_template = np.array([0.0, 0.0, 0.0, 0.0, float(self.has_w_quad),
                                 self.gpow[: self.N].sum(), self.gpow[self.N]])

    def gain(self, A: Array, B: Array) -> Array:
        """Prestabilising gain ``K`` (``u = −K x + v``): the user's, or the LQR gain of (A, B).

        The LQR gain uses unit weights (undiscounted); it only conditions the condensed
        Hessian and does not change the optimum.
        """
        if isinstance(self.prestab, np.ndarray):
            return self.prestab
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
        if self.has_w_quad:
            P[self.n_u :, self.n_u :] = np.diag(self.w_quad)
        # q(s) = q0 + Qs s
        Qs = np.zeros((n, nx))
        Qs[: self.n_u] = Qs_u
        q0 = np.concatenate((q_u, self.w_lin))
        # general rows: x_k + σ_k ≥ lo, then x_k − σ_k ≤ hi, for the constrained stages
        lo, hi = self.bounds_offsets(theta)
        rows_x = self.rows_x
        C = self.C_template.copy()
        Gc = Gam[rows_x]
        ns = self.n_sigma
        C[:ns, : self.n_u] = Gc
        C[ns : 2 * ns, : self.n_u] = Gc
        c_half = cvec[rows_x]
        l0 = np.concatenate((np.tile(lo[self.bi], self.ncs) - c_half, self._minf_s))
        u0 = np.concatenate((self._inf_s, np.tile(hi[self.bi], self.ncs) - c_half))
        Ls_half = -Phi[rows_x]
        Ls = np.concatenate((Ls_half, Ls_half))
        lb = self.lb_template.copy()
        ub = self.ub_template.copy()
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
            l0 = np.concatenate([l0, np.tile(self.spec.u_lb, N - 1) + ck])
            u0 = np.concatenate([u0, np.tile(self.spec.u_ub, N - 1) + ck])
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
        mpc = self.spec
        consts = self.consts_template.copy()  # per call: the builder stays thread-safe
        consts[0] = v["V0"]
        consts[1] = v["c_lam"]
        consts[2] = v["c_l"]
        consts[3] = v["c_Vf"]
        (M, Gam, Phi, cvec, Puu, P, C, q0, Qs, l0, u0, Ls, lb, ub, c0, cs, Css, LS_all, lo0,
         hi0, eqV, eqQ, Css_half, cond) = _assemble_condensed(
            c(v["A"]), c(v["B"]), c(v["b"]), c(v["H_l"]), c(v["h_l"]), c(v["f"]),
            c(v["H_Vf"]), c(v["h_Vf"]), self.gpow, self.disc_f, mpc.x_lb, c(v["x_lb"]),
            mpc.x_ub, c(v["x_ub"]), self.rows_x, self.row_state, self.w_lin, self.w_quad,
            self.lb_template, self.ub_template, c(v["h_lam"]), c(v["H_lam"]), consts,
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
