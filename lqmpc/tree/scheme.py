"""The scenario-tree scheme :class:`TreeMPC` (section "Robust NMPC Using Scenario Trees")."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.scheme import check_differentiable
from ..core.validation import check_choice
from ..exceptions import DifferentiationError, DimensionError, OptionError, ParameterError
from ..kernels.dpolicy import DP_OK
from ..kernels.dpolicy_tree import dpolicy_tree as _dpolicy_tree
from ..kernels.dpolicy_tree import dpolicy_tree_point_nb as _dpolicy_tree_point
from ..kernels.dpolicy_tree import tree_theta_size
from ..mpc.kkt import active_sets
from ..mpc.linear import LinearMPC
from ..mpc.pipeline import Attempt
from ..mpc.qp import Structured
from ..mpc.sensitivity import flat_qp_data, kkt_sensitivity, to_sparse_pd
from ..mpc.solution import MPCSolution
from ..mpc.spec import positive_int
from ..mpc.theta import SYMMETRIC_FIELDS, Theta, theta_shapes
from ..solvers import resolve_solver
from .qp import (
    SLACK_MODES,
    TreeCondensedBuilder,
    TreeSparseBuilder,
    TreeSpec,
    TreeStructured,
)
from .theta import _ALL_FIELDS, TreeTheta, tree_shapes

__all__ = ["TreeMPC"]

Array = NDArray[np.float64]


class TreeMPC(LinearMPC):
    """Scenario-tree linear MPC (``sec:Tree``), a drop-in :class:`~lqmpc.LinearMPC`.

    Solves ``min Σ_i W_i J_i`` over ``N_s`` scenario models with non-anticipative inputs (see
    the module docstring). ``value``, ``action_value``, ``policy``, ``grad_theta`` and
    ``policy_sensitivity`` behave as :class:`~lqmpc.LinearMPC`'s and return
    :class:`~lqmpc.MPCSolution` objects whose ``primal_dual`` is a :class:`TreeStructured`
    (``sol.x``/``sol.u`` are the expected trajectory and plan); θ must be a
    :class:`TreeTheta` with ``n_scenarios`` scenarios. With one scenario the QP is the
    nominal one, number for number.

    Parameters
    ----------
    nx, nu, horizon : int
        As for :class:`~lqmpc.LinearMPC`.
    n_scenarios : int
        Number of scenarios ``N_s ≥ 1`` (fixes the QP's structure).
    robust_horizon : int
        ``N_r`` in ``[1, horizon]``: the inputs ``u_0..u_{N_r−1}`` are shared by all scenarios
        (non-anticipativity); later inputs are per scenario. Default 1.
    slacks : {"per_scenario", "shared"}
        Per-scenario slacks (expected ℓ1 penalty) or one slack per stage for all scenarios
        (worst-case penalty).
    **options
        Every keyword option of :class:`~lqmpc.LinearMPC` except ``prestabilize``.
        ``form="auto"`` picks condensed when the tree has ``≤ 250`` input variables and
        ``≤ 400`` predicted states (from the timings of ``benchmarks/bench_tree.py``).
    """

    _theta_fields = tuple(_ALL_FIELDS)
    theta_type = TreeTheta

    def __init__(
        self,
        nx: int,
        nu: int,
        horizon: int,
        *,
        n_scenarios: int,
        robust_horizon: int = 1,
        slacks: str = "per_scenario",
        **options: Any,
    ) -> None:
        if options.get("prestabilize") not in (None, False):
            raise OptionError("TreeMPC does not support prestabilize (one gain per scenario "
                              "would break the shared inputs); use form='sparse' instead")
        n_scenarios = positive_int(n_scenarios, "n_scenarios")
        horizon = positive_int(horizon, "horizon")
        given = robust_horizon
        try:
            robust_horizon = positive_int(robust_horizon, "robust_horizon")
        except ParameterError:
            robust_horizon = 0
        if not 1 <= robust_horizon <= horizon:
            raise ParameterError(
                f"robust_horizon must be an integer in [1, horizon={horizon}]; got {given!r}"
            )
        if not isinstance(slacks, str):
            raise OptionError(f"slacks must be one of {SLACK_MODES}; got {slacks!r}")
        check_choice(slacks, "slacks", SLACK_MODES)
        self.n_scenarios = int(n_scenarios)
        self.robust_horizon = int(robust_horizon)
        self.slacks = slacks
        form = options.pop("form", "auto")
        if form == "auto":
            n_u = (self.robust_horizon + self.n_scenarios * (horizon - self.robust_horizon)) * nu
            # measured (benchmarks/bench_tree.py, N = 10): condensed/DAQP is 4-7x faster
            # than sparse/OSQP up to N_s = 8 (233 variables); the nominal rule (60) is too low
            small = n_u <= 250 and self.n_scenarios * horizon * nx <= 400
            form = "condensed" if small else "sparse"
        super().__init__(nx, nu, horizon, form=form, **options)
        if self.general is not None:
            raise OptionError(
                "TreeMPC does not support the general options of LinearMPC (stage rows, "
                "terminal sets, rates, per-stage or hard bounds, per-solve parameters); "
                "use LinearMPC")
        base = self.spec
        self.spec = TreeSpec(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)},
                             n_scenarios=self.n_scenarios,
                             robust_horizon=self.robust_horizon, slacks=self.slacks)
        self.nominal_builder = self.builder
        self.builder = (TreeCondensedBuilder(self.spec) if self.form == "condensed"
                        else TreeSparseBuilder(self.spec))
        self._sparse_tree: TreeSparseBuilder | None = None

    @classmethod
    def from_mpc(
        cls, mpc: LinearMPC, *, n_scenarios: int, robust_horizon: int = 1,
        slacks: str = "per_scenario", **overrides: Any,
    ) -> TreeMPC:
        """Build the tree version of a nominal scheme (same bounds, weights, flags, tolerances).

        ``form`` and ``solver`` default to ``"auto"`` (re-chosen for the tree's size);
        ``overrides`` replace any option.

        Raises
        ------
        ParameterError
            ``mpc`` is not a :class:`~lqmpc.LinearMPC`, or an option is invalid (e.g.
            ``tol ≤ 0``).
        OptionError
            ``mpc`` is prestabilised, or its ``solver_options`` do not fit the tree's solver.
        """
        if not isinstance(mpc, LinearMPC):
            raise ParameterError(f"mpc must be a LinearMPC; got {type(mpc).__name__}")
        if mpc.prestabilize is not None:
            raise OptionError("the nominal scheme is prestabilised; TreeMPC does not support it")
        opts: dict[str, Any] = dict(
            gamma=mpc.gamma, u_lb=mpc.u_lb, u_ub=mpc.u_ub, x_lb=mpc.x_lb, x_ub=mpc.x_ub,
            w=mpc.w, w_f=mpc.w_f, w2=mpc.w2, w2_f=mpc.w2_f, constrain_x0=mpc.constrain_x0,
            constrain_stages=mpc.constrain_stages, constrain_terminal=mpc.constrain_terminal,
            discount_f=mpc.discount_f, discount_slack=mpc.discount_slack, form="auto",
            solver="auto", solver_options=mpc.solver_options, tol=mpc.tol, refine=mpc.refine,
        )
        opts.update(overrides)
        try:
            return cls(mpc.nx, mpc.nu, mpc.horizon, n_scenarios=n_scenarios,
                       robust_horizon=robust_horizon, slacks=slacks, **opts)
        except OptionError as exc:
            if "solver_options" in overrides or not mpc.solver_options:
                raise
            raise OptionError(
                f"the nominal scheme's solver_options {mpc.solver_options} are settings of "
                f"{mpc.solver!r}, which the tree cannot use ({exc}); pass solver= or "
                "solver_options= to from_mpc"
            ) from exc

    # ------------------------------------------------------------------ θ helpers
    def default_theta(  # type: ignore[override]
        self, *, learnable: tuple[str, ...] = (), **fields: ArrayLike
    ) -> TreeTheta:
        """Return a :class:`TreeTheta` for this scheme (zeros, uniform W, unless given)."""
        return TreeTheta.create(self.nx, self.nu, n_scenarios=self.n_scenarios,
                                learnable=learnable, **fields)

    def _check_theta(self, theta: Theta) -> TreeTheta:
        if not isinstance(theta, TreeTheta):
            raise ParameterError(
                f"theta must be a lqmpc.tree.TreeTheta; got {type(theta).__name__} "
                "(extend a nominal θ with TreeTheta.from_theta(theta, W=...))"
            )
        super()._check_theta(theta)
        if theta.n_scenarios != self.n_scenarios:
            raise DimensionError(
                f"theta has {theta.n_scenarios} scenario(s); this scheme has "
                f"n_scenarios={self.n_scenarios}"
            )
        return theta

    # ------------------------------------------------------------------ pipeline hooks
    def _layout(self):
        """Return the nominal layout of one scenario (discounts, stages, bounds)."""
        return self.builder.nominal

    def _models(self, theta: TreeTheta, data) -> tuple[Array, Array, Array, Array]:
        """``(A_i, B_i, b_i)`` of every scenario, stacked, and the weights ``W``."""
        models = [theta.scenario_model(i) for i in range(self.n_scenarios)]
        return (np.stack([m[0] for m in models]), np.stack([m[1] for m in models]),
                np.stack([m[2] for m in models]), data.extra["W"])

    def _shared_slacks(self) -> bool:
        return self.slacks == "shared"

    def _qp_value(self, data, vec, quad: float, cost0: float) -> float:
        """Return the QP objective and constant, plus every scenario's stage-0 slack cost."""
        return float(quad + vec.const + float(data.extra["W"].sum()) * cost0)

    def _fallback_labels(self, ill: bool) -> tuple[str, ...]:
        """Return the forms tried after the tree's own QP (no prestabilisation for trees)."""
        if self.form == "sparse":  # the condensed form is invariant to the states' scaling
            nominal = self.nominal_builder
            small = (self.builder.n_u + self.n_scenarios * nominal.n_sigma) <= 2000
            own = ("sparse",) if self.solver != resolve_solver("auto", "sparse") else ()
            return ("ruiz", *own, "condensed") if small else ("ruiz", *own)
        own = ("condensed",) if self.solver != resolve_solver("auto", "condensed") else ()
        labels = (*own, "sparse", "sparse+ruiz")
        if ill:  # the same ill-conditioned QP with another backend would not help
            return tuple(lb for lb in labels if lb != "condensed")
        return ("ruiz", *labels)

    def _fallback_builder(self, base: str):
        """Return the builder of fallback form ``base`` (sparse or condensed tree)."""
        if base == "sparse":
            return self._sparse_tree_builder()
        if base == "condensed":
            b = self._alt_builders.get(base)
            if b is None:
                b = self._alt_builders[base] = TreeCondensedBuilder(
                    self.spec.replace(form="condensed"))
            return b
        return None

    def _make_solution(self, kind: str, a: Array | None, att: Attempt) -> MPCSolution:
        """Build the :class:`MPCSolution` of an accepted or failed attempt (tree multipliers)."""
        s_arr, theta = att.s, att.theta
        if att.z is None:
            return self._failed(kind, s_arr, a, theta, att.status, att.reason, att.raw)
        data, z, y, builder = att.data, att.z, att.y, att.builder
        sigma0, mu_lb0, mu_ub0, _, _ = att.stage0
        W = data.extra["W"]
        is_q = kind == "Q"

        def recover(z=z, y=y):
            pd = builder.recover(data, theta, s_arr, z, y, is_q)
            for i, sc in enumerate(pd.scenarios):
                sc.sigma[0] = sigma0
                sc.mu_lb[0] = W[i] * mu_lb0
                sc.mu_ub[0] = W[i] * mu_ub0
            return pd

        value = att.value
        if att.success:
            u0 = z[: self.nu].copy()
        else:
            u0 = np.full(self.nu, np.nan)
            value = float("nan")
        message = att.raw.message
        if att.reason:
            message = f"{message}; {att.reason}" if message else att.reason
        elif att.label:
            message = f"{message}; solved in the {att.label} form" if message else \
                f"solved in the {att.label} form"
        return MPCSolution(
            kind=kind, s=s_arr, a=a, theta=theta, value=float(value), u0=u0,
            status=att.status, success=bool(att.success),
            iterations=att.raw.iterations, solve_time=att.raw.solve_time,
            kkt_residual=float(att.res), n_weakly_active=att.n_weak, licq=bool(att.licq),
            message=message, origin=self._origin(), _pd=recover, backend=self._backend_name(),
            form=builder.form, _z=z, _y=y,
        )

    def _failed(self, kind, s, a, theta, status, message, raw=None):
        N, nx, nu = self.horizon, self.nx, self.nu

        def nan(shape):
            return np.full(shape, np.nan)

        scen = tuple(
            Structured(nan((N + 1, nx)), nan((N, nu)), nan((N + 1, nx)), nan((N, nx)),
                       nan((N + 1, nx)), nan((N + 1, nx)), nan((N, nu)), nan((N, nu)),
                       nan(nu), nan((N + 1, nx)))
            for _ in range(self.n_scenarios)
        )
        pd = TreeStructured(scen, theta.W, self.robust_horizon)
        return MPCSolution(
            kind=kind, s=s, a=a, theta=theta, value=float("nan"), u0=np.full(nu, np.nan),
            status=status, success=False, iterations=raw.iterations if raw else 0,
            solve_time=raw.solve_time if raw else 0.0, kkt_residual=float("inf"),
            n_weakly_active=0, licq=False, message=message, origin=self._origin(), _pd=pd,
            backend=self.solver, form=self.form,
        )

    # ------------------------------------------------------------------ gradients
    def scenario_costs(self, solution: MPCSolution) -> Array:
        """Cost ``J_i`` of every scenario at the solution: ``∂Vθ/∂W_i`` (``W`` unconstrained).

        ``Σ_i W_i J_i`` is the optimal value. ``J_i`` holds ``V0``, ``λθ(s)``, the stage,
        terminal and slack costs along scenario ``i`` (a shared slack counts in every
        scenario).
        """
        if not solution.success:
            raise DifferentiationError(
                f"cannot evaluate a failed solve (status {solution.status!r})"
            )
        check_differentiable(solution, True, expected=MPCSolution, origin=self._origin())
        th = solution.theta
        v = th.values
        pd = solution.primal_dual
        N, nx = self.horizon, self.nx
        g = self.builder.gpow
        df = self.builder.disc_f
        s = solution.s
        b = self.builder
        cost0 = b.stage0(th, s)[3]
        const = float(v["V0"] + 0.5 * s @ v["H_lam"] @ s + v["h_lam"] @ s + v["c_lam"])
        out = np.empty(self.n_scenarios)
        for i, sc in enumerate(pd.scenarios):
            z = np.hstack([sc.x[:N], sc.u])
            stage = 0.5 * np.einsum("ki,ij,kj->k", z, v["H_l"], z) + z @ v["h_l"] + v["c_l"]
            xN = sc.x[N]
            term = 0.5 * xN @ v["H_Vf"] @ xN + v["h_Vf"] @ xN + v["c_Vf"]
            sig = sc.sigma[b.ix_c].ravel()
            slack = b.nominal.w_lin @ sig + 0.5 * (b.nominal.w_quad * sig) @ sig
            out[i] = (const + g[:N] @ stage + df @ (z @ v["f"]) + g[N] * term + slack
                      + cost0)
        del nx
        return out

    def grad_theta(self, solution: MPCSolution, *, allow_subgradient: bool = False
                   ) -> TreeTheta:
        """∇θ Vθ(s) or ∇θ Qθ(s, a) = ∇θ ℒθ(s, y⋆) (``eq:NMPCVgradient``/``eq:NMPCQgradient``).

        The cost fields collect ``Σ_i W_i`` times the nominal terms along each scenario, the
        model fields ``Σ_i`` of the scenario's own multipliers (``∇_A = Σ_i Σ_k χ^i_{k+1}
        x^{iᵀ}_k``, ``∇_{dA_i} = Σ_k χ^i_{k+1} x^{iᵀ}_k``), the bound offsets ``Σ_i Σ_k μ^i_k``,
        and the logits ``W_j (J_j − Σ_i W_i J_i)`` with ``J`` from :meth:`scenario_costs`.

        Returns
        -------
        TreeTheta
            Same ``learnable`` as the solution's θ; ``.flatten()`` gives the learning vector.

        Raises
        ------
        DifferentiationError
            As :meth:`lqmpc.LinearMPC.grad_theta`.
        """
        check_differentiable(solution, allow_subgradient, expected=MPCSolution,
                             origin=self._origin())
        th = solution.theta
        pd = solution.primal_dual
        N, nx, nu, ns = self.horizon, self.nx, self.nu, self.n_scenarios
        g = self.builder.gpow
        df = self.builder.disc_f
        s = solution.s
        W = pd.W
        Wsum = float(W.sum())
        shapes = theta_shapes(nx, nu)
        grads: dict[str, Array] = {k: np.zeros(sh) for k, sh in shapes.items()}
        grads.update({
            "V0": np.asarray(Wsum), "H_lam": Wsum * 0.5 * np.outer(s, s),
            "h_lam": Wsum * s, "c_lam": np.asarray(Wsum),
            "c_l": np.asarray(Wsum * g[:N].sum()), "c_Vf": np.asarray(Wsum * g[N]),
        })
        tshapes = tree_shapes(nx, nu, ns)
        for k in ("dA", "dB", "db"):
            grads[k] = np.zeros(tshapes[k])
        for i, sc in enumerate(pd.scenarios):
            x, u, chi = sc.x, sc.u, sc.chi
            z = np.hstack([x[:N], u])
            gz = g[:N, None] * z
            grads["H_l"] += W[i] * 0.5 * (gz.T @ z)
            grads["h_l"] += W[i] * gz.sum(axis=0)
            grads["f"] += W[i] * (df @ z)
            grads["H_Vf"] += W[i] * 0.5 * g[N] * np.outer(x[N], x[N])
            grads["h_Vf"] += W[i] * g[N] * x[N]
            gA, gB, gb = chi.T @ x[:N], chi.T @ u, chi.sum(axis=0)
            grads["A"] += gA
            grads["B"] += gB
            grads["b"] += gb
            grads["dA"][i], grads["dB"][i], grads["db"][i] = gA, gB, gb
            grads["x_lb"] += sc.mu_lb.sum(axis=0)
            grads["x_ub"] -= sc.mu_ub.sum(axis=0)
        J = self.scenario_costs(solution)
        grads["logits"] = W * (J - W @ J)
        return TreeTheta._trusted(th.nx, th.nu, grads, th.learnable, th.masks, check=False)

    def _condensed_sensitivity(self, sol: MPCSolution) -> bool:
        """Whether ``sol`` is differentiated in the tree's condensed form (a condensed solve)."""
        return (self.form == "condensed" and sol.form == "condensed" and sol._z is not None
                and np.size(sol._z) == self.builder.n)

    def _sensitivity_condensed(self, sol: MPCSolution) -> Array:
        """∂u0/∂θ_learnable of a condensed tree solution (:mod:`lqmpc.kernels.dpolicy_tree`).

        One small LU of the tree's reduced KKT matrix on the active set, contracted with
        the chain rule through every scenario's condensing (every θ field at once); the
        per-scenario maps are stacked once per θ, with θ's QP data.
        """
        th: TreeTheta = sol.theta
        data = self._data(th)
        b = self.builder
        ex = data.extra
        if "LS_all" not in ex:
            b.vectors(data, sol.s, None)  # fills the affine maps of the bounds
        stacked = ex.get("dpolicy_tree")
        if stacked is None:
            stacked = ex["dpolicy_tree"] = self._dpolicy_tree_maps(data)
        nom = b.nominal
        v = th.values
        c = np.ascontiguousarray
        out = np.empty((self.nu, tree_theta_size(self.nx, self.nu, self.n_scenarios)[1]))
        args = (*stacked, nom.row_stage, nom.row_state, nom.n_sigma, c(v["H_l"]), c(v["h_l"]),
                c(v["f"]), c(v["H_Vf"]), c(v["h_Vf"]), nom.gpow, nom.disc_f, out)
        z, y = np.asarray(sol._z), np.asarray(sol._y)
        if _dpolicy_tree_point is not None:  # one compiled call
            status = _dpolicy_tree_point(sol.s, z, y, data.P, data.C, ex["LS_all"], ex["lo0"],
                                         ex["hi0"], ex["eqV"], self.tol, *args)
        else:  # the numpy twins
            vec = b.vectors(data, sol.s, None)
            act_b, act_g, _ = active_sets(vec, data, b, z, y, self.tol)
            status = _dpolicy_tree(sol.s, z, y[b.n_bounded:], act_b, act_g, data.P, data.C,
                                   *args)
        if status != DP_OK:
            raise DifferentiationError(
                "the KKT matrix on the active set is singular (LICQ or second-order "
                "sufficient conditions fail); ∇θπθ is not defined here"
            )
        idx = ex.get("dpolicy_tree_index")
        if idx is None or idx[0] is not th:  # the learnable entries of this θ object
            idx = ex["dpolicy_tree_index"] = (th, th.flat_index())
        return out[:, idx[1]].T

    def _dpolicy_tree_maps(self, data) -> tuple[Array, ...]:
        """Every scenario's kernel maps, stacked: ``vmap, rmap, W, Φ, Γ, c, M, P, q0, Qs``."""
        b = self.builder
        scen = data.extra["scenarios"]
        c = np.ascontiguousarray

        def stack(get):
            return c(np.stack([get(d) for d in scen]))

        return (c(np.stack(b.vmap).astype(np.int64)), c(np.stack(b.rmap).astype(np.int64)),
                c(data.extra["W"], dtype=float), stack(lambda d: d.extra["Phi"]),
                stack(lambda d: d.extra["Gam"]), stack(lambda d: d.extra["cvec"]),
                stack(lambda d: d.extra["M"]), stack(lambda d: d.P), stack(lambda d: d.q0),
                stack(lambda d: d.Qs))

    def _sparse_tree_builder(self) -> TreeSparseBuilder:
        if self.form == "sparse":
            return self.builder  # type: ignore[return-value]
        if self._sparse_tree is None:
            self._sparse_tree = TreeSparseBuilder(self.spec)
        return self._sparse_tree

    def _sensitivity(self, sol: MPCSolution) -> Array:
        """d(z_sparse)/dθ_learnable, shape (n_learnable, n_sparse), on the sparse tree QP.

        The reference of :meth:`lqmpc.LinearMPC.policy_sensitivity` (``eq:dpolicy_dtheta``;
        ``_policy_sensitivity_reference``) and its path for solutions that are not of the
        tree's condensed QP (:meth:`_sensitivity_condensed` otherwise). The tree's
        data are affine along every θ coordinate and along ``W`` (not jointly: costs are
        ``W_i`` times cost fields), so the data Jacobian at θ is exact from unit steps; the
        logits enter through ``∂W_i/∂logit_j = W_i (δ_ij − W_j)``.
        """
        sb = self._sparse_tree_builder()
        th: TreeTheta = sol.theta
        data, Dl, offs = self._data_jacobian(sb, th)
        vec = sb.vectors(data, sol.s, sol.a)
        is_q = sol.kind == "Q"
        if self.form == "sparse" and sol.form == "sparse":
            z, y = np.asarray(sol._z), np.asarray(sol._y)
        else:
            z, y = self._to_sparse_tree_pd(sb, sol.primal_dual, is_q)
        return kkt_sensitivity(sb, data, vec, z, y, sol.s, Dl, offs, self.tol)

    def _data_jacobian(self, sb: TreeSparseBuilder, th: TreeTheta) -> tuple[Any, Array, Array]:
        """Return the sparse tree data of θ, its Jacobian along the learnable θ and the offsets.

        Cached with θ's QP data (it depends on θ and on which entries are learnable, not on
        the state), so that the states of one θ assemble it once.
        """
        key = (tuple(th.learnable),
               tuple(sorted((k, np.asarray(m).tobytes()) for k, m in th.masks.items())))
        own = self._data(th)
        hit = own.extra.get("tree_jacobian")
        if hit is not None and hit[0] == key:
            return hit[1]
        data = own if self.form == "sparse" else sb.assemble(th)
        # data Jacobian along the learnable coordinates (exact: affine along each)
        base = flat_qp_data(data)
        cols = []
        for name in th.learnable:
            if name == "logits":
                W = data.extra["W"]
                dW = []
                for i in range(self.n_scenarios):
                    Wp = W.copy()
                    Wp[i] += 1.0
                    dW.append(flat_qp_data(sb.assemble(th, W=Wp)) - base)
                jac = np.diag(W) - np.outer(W, W)  # ∂W_i/∂logit_j
                cols.append(np.column_stack(dW) @ jac)
                continue
            arr = th.values[name]
            mask = th.masks.get(name)
            for idx in np.ndindex(arr.shape):
                if mask is not None and not mask[idx]:
                    continue
                e = np.zeros(arr.shape)
                e[idx] = 1.0
                if name in SYMMETRIC_FIELDS:
                    e = 0.5 * (e + e.T)
                vals = dict(th.values)
                vals[name] = arr + e
                th_e = TreeTheta._trusted(th.nx, th.nu, vals, (), {}, check=False)
                cols.append((flat_qp_data(sb.assemble(th_e)) - base)[:, None])
        Dl = np.hstack(cols) if cols else np.zeros((base.size, 0))
        nP, nC, n, m, nx = data.P.nnz, data.C.nnz, sb.n, sb.m, self.nx
        offs = np.cumsum([0, nP, nC, n, n * nx, m, m, m * nx])
        out = (data, Dl, offs)
        own.extra["tree_jacobian"] = (key, out)
        return out

    @staticmethod
    def _to_sparse_tree_pd(sb: TreeSparseBuilder, pd: TreeStructured, is_q: bool
                           ) -> tuple[Array, Array]:
        """Primal-dual vectors of the sparse tree QP from a structured tree solution."""
        nb1 = sb.nominal.n_bounded
        z = np.zeros(sb.n)
        y = np.zeros(sb.n_bounded + sb.m)
        for i, sc in enumerate(pd.scenarios):
            zi, yi = to_sparse_pd(sb.nominal, sc, is_q)
            vm = sb.vmap[i]
            z[vm] = zi
            y[vm[:nb1]] = yi[:nb1]
            y[sb.n_bounded + sb.rmap[i]] = yi[nb1:]
        return z, y
