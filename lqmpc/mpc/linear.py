r"""The parametric linear MPC scheme Vθ, Qθ, πθ and its exact sensitivities.

:class:`LinearMPC` is the scheme of ``eq:param_nmpc:valuefunction`` (Vθ) and
``eq:param_nmpc`` (Qθ, with ``u0 = a``, ``eq:Input:Embedding``) for a linear model

.. math::

    V_θ(s) = \min_{x,u,σ}\; V_0 + λ_θ(x_0)
        + \sum_{k=0}^{N-1} \big[γ^k (l_θ(x_k,u_k) + w^\top σ_k) + d_k f^\top [x_k; u_k]\big]
        + γ^N (V^f_θ(x_N) + w_f^\top σ_N)

subject to ``x_{k+1} = A x_k + B u_k + b``, ``x_0 = s``, ``u_lb ≤ u_k ≤ u_ub`` and the
relaxed state bounds ``x̲ + θ.x_lb − σ_k ≤ x_k ≤ x̄ + θ.x_ub + σ_k``, ``σ_k ≥ 0``
(``eq:Const:Relaxation``), where ``l_θ(x,u) = ½zᵀH_l z + h_lᵀz + c_l`` (``z = [x; u]``),
``λ_θ`` and ``V^f_θ`` are quadratics of the same form and ``d_k = 1`` (``discount_f=False``,
as written in ``eq:MPC:Example1``) or ``γ^k``. Optionally a quadratic slack weight
``½ w2 σ²`` is added (same discounting as ``w``).

Gradients (``eq:NMPCQgradient``, ``eq:NMPCVgradient``) are ``∇θ ℒ`` at the primal-dual
solution; the policy sensitivity (``eq:dpolicy_dtheta``) comes from the KKT system on the
strongly active set. Multiplier sign conventions are those of :class:`lqmpc.mpc.qp.Structured`.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.scheme import SchemeKey, SchemeMixin, check_differentiable, check_point
from ..core.validation import as_scalar, as_vector, is_finite_vector
from ..exceptions import DifferentiationError, OptionError, ParameterError
from ..kernels.dpolicy import DP_OK
from ..kernels.dpolicy import dpolicy as _dpolicy
from ..kernels.dpolicy import dpolicy_point_nb as _dpolicy_point
from ..kernels.grad import grad_condensed as _grad_condensed
from ..solvers import check_options, make_backend, resolve_solver
from .batch import BatchSolution, solve_batch
from .condensed import CondensedBuilder
from .general_diff import (
    general_fallbacks,
    grad_all_general,
    grad_theta_general,
    sensitivity_general,
)
from .hot import grad_args, hot_path
from .hot_general import general_hot_path
from .kkt import active_sets
from .linear_parts import LinearParts
from .pipeline import Attempt, SolvePipeline
from .qp import Structured, cholesky_condition
from .sensitivity import kkt_sensitivity, sensitivity_map, to_sparse_pd
from .solution import MPCSolution
from .sparse import SparseBuilder
from .spec import GENERAL_OPTIONS, MPCSpec, make_spec
from .theta import THETA_FIELDS, Theta, theta_shapes

__all__ = ["LinearMPC"]

#: A sparse scheme falls back to the condensed forms while they have at most this many
#: variables (dense QPs for DAQP).
_CONDENSED_MAX = 2000

Array = NDArray[np.float64]


@dataclasses.dataclass
class _Cache:
    theta: Theta | None = None
    data: Any = None


class LinearMPC(LinearParts, SolvePipeline, SchemeMixin):
    """Parametric linear MPC scheme, solved as a QP built once and updated in place.

    Parameters
    ----------
    nx, nu : int
        State and input dimensions.
    horizon : int
        Prediction horizon ``N ≥ 1``.
    gamma : float
        Discount factor in (0, 1].
    u_lb, u_ub : array_like
        Fixed (hard) input bounds; ``±inf`` allowed.
    x_lb, x_ub : array_like
        Nominal state bounds, relaxed with slacks; θ's ``x_lb``/``x_ub`` are offsets added
        to them. ``±inf`` entries are unconstrained.
    w : array_like
        ℓ1 slack weight of the stage constraints (``eq:param_nmpc:cost``).
    w_f : array_like, optional
        ℓ1 slack weight of the terminal constraint (default ``w``).
    w2, w2_f : array_like, optional
        Quadratic slack weights (default 0).
    constrain_x0 : bool
        Include the bound on ``x0 = s`` (its slack is a constant of the solve; it matters for
        the value and the gradient w.r.t. the bound offsets). Default True.
    constrain_stages : bool
        Bounds on ``x_1..x_{N-1}``. Default True.
    constrain_terminal : bool
        Bounds on ``x_N`` (the terminal set ``h^f``). Default True.
    discount_f : bool
        Discount the linear stage term ``f`` by ``γ^k``. Default False (as written in
        ``eq:MPC:Example1``, where ``f`` stands outside the discounted sum).
    discount_slack : bool
        Discount slack penalties by ``γ^k`` (as in ``eq:param_nmpc:cost``). Default True.
    form : {"auto", "condensed", "sparse"}
        QP form. ``"auto"`` picks condensed when ``N·nx ≤ 200``, ``N·nu ≤ 100`` (320 and
        160 where the sparse form is not solved by Riccati) and
        ``γ^N ≥ 0.03`` (small dense problems, fastest with an active-set solver; the
        crossover measured by ``benchmarks/bench_scaling.py`` and
        ``benchmarks/bench_long_horizon.py``, :func:`lqmpc.mpc.spec.auto_form`) and sparse
        otherwise.
    solver : str
        ``"auto"``: DAQP for condensed (the paper's example, every box-only scheme), but the
        compiled active-set solver (:mod:`lqmpc.solvers.activeset_`) for a general condensed
        scheme whose rows it takes (ℓ1-soft, hard, equality; no ℓ2 slack weight, no
        ``solver_options``), with DAQP as its fallback; for sparse, the Riccati interior point
        when the form is ``"auto"`` too, else OSQP. Or ``"daqp"``, ``"osqp"``, ``"riccati"``
        (sparse form only: :mod:`lqmpc.solvers.riccati_`), ``"qpsolvers"`` (Clarabel) or
        ``"qpsolvers:<name>"`` or ``"activeset"`` (box or general condensed QP, ℓ1 slacks).
    solver_options : dict, optional
        Settings of the backend: DAQP's or OSQP's (checked: an unknown name raises
        :class:`~lqmpc.exceptions.OptionError` listing the known ones), or passed through
        to the qpsolvers solver unchecked.
    tol : float
        Tolerance of the verification: a solve is accepted (``success=True``) when its KKT
        residual and every relative test of :mod:`lqmpc.mpc.verify` (row-wise stationarity,
        the duality gap, the model and input bounds along the returned trajectory, the
        reported value against the trajectory's cost recomputed from θ) are below
        ``100·tol``, and the violations of the relaxed state bounds are worth less than
        ``5e4·tol`` of the cost. A point that fails is re-solved in better conditioned forms
        (:mod:`lqmpc.mpc.pipeline`) or reported failed.
    refine : bool
        Re-solve the KKT system on the active set identified by the backend, repairing it
        if needed, so that primal and dual values are exact (default True).
    prestabilize : bool or array_like
        Condensed form only: condense in ``v = u + K x`` with a stabilising ``K`` (the
        given ``(nu, nx)`` gain, or with ``True`` the LQR gain of θ's model), which keeps
        the condensed Hessian well conditioned for unstable models and long horizons.
        The optimum is unchanged.
    C, D, e, w_c, w2_c, C_f, e_f, w_cf, w2_cf, C_eq, e_eq, R_du, du_lb, du_ub, x_hard : optional
        The general terms (:mod:`lqmpc.mpc.general`); per-stage bounds are ``(N, nu)`` /
        ``(N+1, nx)`` arrays.
    per_solve : bool
        Accept per-solve parameters ``p=`` without any other general term.

    Notes
    -----
    The sparse form with OSQP or Clarabel needs ``H_l ⪰ 0`` and ``H_Vf ⪰ 0``; the condensed
    form and the sparse form with ``solver="riccati"`` accept indefinite stage costs as
    long as the reduced Hessian is positive definite (the L̂ of Theorem 1 is indefinite);
    the Riccati backend reports ``status="nonconvex"`` when it is not.
    """

    #: θ fields that define the QP's numbers (the per-θ cache compares them)
    _theta_fields: tuple[str, ...] = tuple(THETA_FIELDS)
    #: the parameter set the scheme takes
    theta_type: type = Theta

    def __init__(
        self,
        nx: int,
        nu: int,
        horizon: int,
        *,
        gamma: float = 1.0,
        u_lb: ArrayLike | None = None,
        u_ub: ArrayLike | None = None,
        x_lb: ArrayLike | None = None,
        x_ub: ArrayLike | None = None,
        w: ArrayLike | float = 1e2,
        w_f: ArrayLike | float | None = None,
        w2: ArrayLike | float = 0.0,
        w2_f: ArrayLike | float | None = None,
        constrain_x0: bool = True,
        constrain_stages: bool = True,
        constrain_terminal: bool = True,
        discount_f: bool = False,
        discount_slack: bool = True,
        form: str = "auto",
        solver: str = "auto",
        solver_options: dict | None = None,
        tol: float = 1e-8,
        refine: bool = True,
        prestabilize: bool | ArrayLike = False,
        C: ArrayLike | None = None, D: ArrayLike | None = None, e: ArrayLike | None = None,
        w_c: ArrayLike | None = None, w2_c: ArrayLike | None = None,
        C_f: ArrayLike | None = None, e_f: ArrayLike | None = None,
        w_cf: ArrayLike | None = None, w2_cf: ArrayLike | None = None,
        C_eq: ArrayLike | None = None, e_eq: ArrayLike | None = None,
        R_du: ArrayLike | None = None, du_lb: ArrayLike | None = None,
        du_ub: ArrayLike | None = None, x_hard: bool | ArrayLike | None = None,
        per_solve: bool = False,
    ) -> None:
        given = locals()
        general = {k: given[k] for k in GENERAL_OPTIONS if given[k] is not None}
        spec = make_spec(
            nx, nu, horizon, gamma=gamma, u_lb=u_lb, u_ub=u_ub, x_lb=x_lb, x_ub=x_ub, w=w,
            w_f=w_f, w2=w2, w2_f=w2_f, constrain_x0=constrain_x0,
            constrain_stages=constrain_stages, constrain_terminal=constrain_terminal,
            discount_f=discount_f, discount_slack=discount_slack, form=form,
            prestabilize=prestabilize, riccati=solver == "auto", **general,
        )
        self._set_spec(spec)
        self.tol = as_scalar(tol, "tol")
        if not self.tol > 0:
            raise ParameterError(f"tol must be > 0; got {self.tol!r}")
        self.refine = bool(refine)
        if solver == "auto" and form == "auto" and spec.form == "sparse" \
                and spec.general is None:
            solver = "riccati"  # the structure-exploiting solve of long horizons
        if spec.general is not None and str(solver).startswith("riccati"):
            raise OptionError("solver='riccati' solves the default QP only, not the general "
                              "terms; use 'osqp' or 'qpsolvers'")
        auto, solver = solver == "auto", resolve_solver(solver, spec.form)
        self.solver, self.solver_options = solver, check_options(solver, solver_options)
        self._make_builder(spec)
        self._general_default(auto, solver_options)
        self._jac: dict = {}
        self._sparse_ref: SparseBuilder | None = None
        self._backends: dict[Any, Any] = {}
        self._cache = _Cache()
        self._alt_cache: dict[str, Any] = {}
        self._alt_builders: dict[str, Any] = {}
        self._sens_map: dict | None = None
        self._warned_cond = False
        self._key: SchemeKey | None = None
        self._no_gain = np.zeros((0, self.nx))
        if self.solver == "activeset":
            self._backend("V")  # refuses a structure the solver does not take, now

    def _set_spec(self, spec: MPCSpec) -> None:
        """Keep the validated structure and mirror its fields as attributes."""
        self.spec = spec
        for f in dataclasses.fields(spec):
            setattr(self, f.name, getattr(spec, f.name))

    # ------------------------------------------------------------------ copies
    def __getstate__(self) -> dict:
        """Pickle the scheme without its solver workspaces and caches (rebuilt on use)."""
        state = dict(self.__dict__)
        state["_backends"] = {}
        state["_cache"] = _Cache()
        state["_alt_cache"] = {}
        state["_sens_map"] = None
        state["_jac"] = {}
        state.pop("_hot", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.__dict__.setdefault("general", None)  # pickled before the general terms existed
        self.__dict__.setdefault("_jac", {})
        self._no_gain = np.zeros((0, self.nx))

    # ------------------------------------------------------------------ θ helpers
    def _data(self, theta: Theta):
        c = self._cache
        if c.theta is theta:
            return c.data
        if c.theta is not None and all(
            a is b or np.array_equal(a, b)
            for a, b in ((c.theta.values[k], theta.values[k]) for k in self._theta_fields)
        ):
            c.theta = theta
            return c.data
        if self.form == "sparse" and self.solver != "riccati":  # Riccati: reduced Hessian ≻ 0
            for name in ("H_l", "H_Vf"):
                lam = float(np.linalg.eigvalsh(theta.values[name]).min())
                scale = max(1.0, float(np.abs(theta.values[name]).max()))
                if lam < -1e-10 * scale:
                    raise ParameterError(
                        f"θ field {name} is indefinite (smallest eigenvalue {lam:.3g}); the "
                        "sparse form needs convex stage and terminal costs — use "
                        "form='condensed', which only needs the reduced Hessian ≻ 0"
                    )
        data = self.builder.assemble(theta)
        if self.form == "condensed":
            self._check_condition(data)
        c.theta, c.data = theta, data
        return data

    def _check_condition(self, data) -> None:
        """Store the condensed Hessian's condition number in ``data.extra["cond"]``.

        ``inf`` when the Cholesky factorisation fails on a matrix that is positive definite
        to rounding (an unstable model over a long horizon: the pipeline then solves better
        conditioned forms).

        Raises
        ------
        ParameterError
            The reduced Hessian is indefinite (the problem is not convex for this θ).
        """
        Puu = data.extra["Puu"]
        cond = data.extra.get("cond")  # computed by the compiled assembly
        if cond is None:
            cond = cholesky_condition(Puu)
        if not cond < 1e15:  # beyond 1/ε: positive definite in floating point or not at all?
            lam = float(np.linalg.eigvalsh(Puu).min()) if Puu.size else 0.0
            if not (np.isfinite(Puu).all() and lam >= -1e-10 * max(1.0, float(np.abs(Puu).max()))):
                raise ParameterError(
                    "the reduced (condensed) Hessian is not positive definite "
                    f"(smallest eigenvalue {lam:.3g}); the MPC problem is not convex for this θ"
                )
            # positive semidefinite to rounding: the other forms may still solve it (else
            # the pipeline raises this error after them)
            data.extra["not_pd"] = (
                "the reduced (condensed) Hessian is not positive definite in floating point "
                f"(condition number ≥ 1e15, smallest eigenvalue {lam:.3g}) and no other form "
                "solved the problem; θ's model is too unstable for this horizon"
            )
            cond = float("inf")
        data.extra["cond"] = float(cond)
        if cond > 1e12 and not self._warned_cond:
            warnings.warn(
                f"the condensed Hessian is ill-conditioned (≈{cond:.1e}), typically an "
                "unstable model over a long horizon; use prestabilize=True or form='sparse' "
                "(each solve now tries those forms first)",
                RuntimeWarning,
                stacklevel=5,
            )
            self._warned_cond = True

    def _hot_path(self):
        """Return the hot path (:func:`lqmpc.mpc.hot.hot_path`, :mod:`lqmpc.mpc.hot_general`)."""
        return (hot_path if self.general is None else general_hot_path)(self, LinearMPC)

    def _backend(self, kind: str):
        b = self._backends.get(kind)
        if b is None:
            b = make_backend(self.solver, self.builder, self.solver_options, kind == "Q")
            self._backends[kind] = b
        return b

    # ------------------------------------------------------------------ public API
    def value(self, s: ArrayLike, theta: Theta, *, warm: bool = True,
              p: Any = None) -> MPCSolution:
        """Solve Vθ(s) (``eq:param_nmpc:valuefunction``).

        ``p``: the per-solve parameters of a general scheme (:func:`lqmpc.mpc.general.p_vector`:
        ``x_ref``, ``u_ref``, ``d``, ``u_prev``); they only change the QP's vectors. A scheme
        without general terms raises :class:`~lqmpc.exceptions.OptionError` for a ``p``.
        """
        return self._solve("V", s, None, theta, warm, self._p(p))

    def action_value(
        self, s: ArrayLike, a: ArrayLike, theta: Theta, *, warm: bool = True, p: Any = None
    ) -> MPCSolution:
        """Solve Qθ(s, a) (``eq:param_nmpc`` with ``u0 = a``, ``eq:Input:Embedding``).

        An ``a`` outside the hard input bounds makes the problem infeasible: the solution
        then has ``status="infeasible"`` and ``success=False``. ``p``: as in :meth:`value`.
        """
        if not is_finite_vector(a, self.nu):  # else: already what as_vector returns (itself)
            a = as_vector(a, "a", self.nu, context=f"(nu={self.nu})")
        return self._solve("Q", s, a, theta, warm, self._p(p))

    # ------------------------------------------------------------------ batches
    def value_batch(
        self, S: ArrayLike, theta: Theta | Sequence[Theta], *, grad: bool = False,
        sensitivity: bool = False, allow_subgradient: bool = False, threads: int | None = None,
    ) -> BatchSolution:
        """Vθ(s) for every row of ``S`` (shape ``(B, nx)``), multithreaded.

        Parameters
        ----------
        S : array_like, shape (B, nx)
            States.
        theta : Theta or sequence of Theta
            One θ for the batch, or one per sample (``B`` of them).
        grad : bool
            Also ∇θVθ (``eq:NMPCVgradient``) in the learnable entries.
        sensitivity : bool
            Also ∇θπθ (``eq:dpolicy_dtheta``), shape ``(B, n_learnable, nu)``.
        allow_subgradient : bool
            Give derivative rows at weakly active points too (one-sided).
        threads : int, optional
            Threads (default ``min(2, os.cpu_count())``); the results do not depend on it.

        Returns
        -------
        BatchSolution
            Arrays with one row per sample and the per-sample status (see
            :mod:`lqmpc.mpc.batch`: how the batch is solved, what is bitwise).

        Raises
        ------
        DimensionError
            ``S`` is not a finite ``(B, nx)`` array, or ``theta`` a sequence of another length.

        Examples
        --------
        >>> import numpy as np
        >>> from lqmpc.examples import paper_linear_mpc
        >>> mpc, theta = paper_linear_mpc()
        >>> S = np.array([[0.2, 0.1], [0.5, -0.3], [0.9, 0.4]])
        >>> out = mpc.value_batch(S, theta, grad=True, threads=2)
        >>> out.success.tolist(), out.u0.shape, out.grad.shape
        ([True, True, True], (3, 1), (3, 16))
        >>> A = np.array([[0.1], [2.0], [-0.5]])  # 2.0 is outside the input bounds [-1, 1]
        >>> q = mpc.action_value_batch(S, A, theta)
        >>> q.success.tolist(), q.status[1], bool(np.isnan(q.value[1]))
        ([True, False, True], 'infeasible', True)
        """
        return solve_batch(self, "V", S, None, theta, grad=grad, sensitivity=sensitivity,
                           allow_subgradient=allow_subgradient, threads=threads)

    def action_value_batch(
        self, S: ArrayLike, A: ArrayLike, theta: Theta | Sequence[Theta], *,
        grad: bool = False, allow_subgradient: bool = False, threads: int | None = None,
    ) -> BatchSolution:
        """Qθ(s, a) for every row pair of ``S`` (``(B, nx)``) and ``A`` (``(B, nu)``).

        An action outside the hard input bounds makes its sample infeasible
        (``status[i] = "infeasible"``, ``success[i] = False``), as :meth:`action_value`
        says. Otherwise as :meth:`value_batch` (``grad``: ∇θQθ, ``eq:NMPCQgradient``).
        """
        return solve_batch(self, "Q", S, A, theta, grad=grad,
                           allow_subgradient=allow_subgradient, threads=threads)

    def policy_batch(
        self, S: ArrayLike, theta: Theta | Sequence[Theta], *, threads: int | None = None,
    ) -> BatchSolution:
        """πθ(s) for every row of ``S``: :meth:`value_batch`, whose ``u0`` is the policy.

        A failed sample has ``u0[i] = NaN`` and ``success[i] = False`` (where
        :meth:`policy` would raise).
        """
        return solve_batch(self, "V", S, None, theta, threads=threads)

    def grad_theta_batch(
        self, S: ArrayLike, theta: Theta | Sequence[Theta], *, A: ArrayLike | None = None,
        allow_subgradient: bool = False, threads: int | None = None,
    ) -> BatchSolution:
        """∇θVθ(s) (or ∇θQθ(s, a) with ``A``) for every sample: ``.grad``, ``(B, n_learnable)``."""
        kind = "V" if A is None else "Q"
        return solve_batch(self, kind, S, A, theta, grad=True,
                           allow_subgradient=allow_subgradient, threads=threads)

    def policy_sensitivity_batch(
        self, S: ArrayLike, theta: Theta | Sequence[Theta], *, allow_subgradient: bool = False,
        threads: int | None = None,
    ) -> BatchSolution:
        """∇θπθ(s) for every row of ``S``: ``.sensitivity``, shape ``(B, n_learnable, nu)``."""
        return solve_batch(self, "V", S, None, theta, sensitivity=True,
                           allow_subgradient=allow_subgradient, threads=threads)

    # ------------------------------------------------------------------ pipeline hooks
    def _layout(self):
        """Return the nominal layout the acceptance test reads (discounts, stages, bounds)."""
        return self.builder

    def _models(self, theta: Theta, data) -> tuple[Array, Array, Array, Array]:
        """Return ``(A, B, b, W)`` of the scenarios, stacked (one scenario, ``W = [1]``)."""
        del data
        v = theta.values
        return v["A"][None], v["B"][None], v["b"][None], np.ones(1)

    def _shared_slacks(self) -> bool:
        return False

    def _qp_value(self, data, vec, quad: float, cost0: float) -> float:
        """Return the reported value: the QP objective, its constant, the stage-0 slack cost."""
        del data
        return quad + vec.const + cost0

    def _fallback_labels(self, ill: bool) -> tuple[str, ...]:
        """Return the forms tried after the scheme's own QP (see :mod:`lqmpc.mpc.pipeline`)."""
        if self.general is not None:  # the general QP in its other form
            return general_fallbacks(self, ill, _CONDENSED_MAX)
        if self.form == "sparse":  # the condensed forms are invariant to the states' scaling
            small = self.horizon * self.nu + self.builder.n_sigma <= _CONDENSED_MAX
            own = ("sparse",) if self.solver != resolve_solver("auto", "sparse") else ()
            return ("ruiz", *own, "condensed", "prestabilized") if small else ("ruiz", *own)
        labels = ("prestabilized", "sparse", "sparse+ruiz")
        if self.prestabilize is not None:
            labels = ("condensed", "sparse", "sparse+ruiz")
        elif self.solver != resolve_solver("auto", "condensed"):
            labels = ("condensed", *labels)  # the same QP with DAQP
        if ill:  # the same ill-conditioned QP with another backend would not help
            return tuple(lb for lb in labels if lb != "condensed")
        return ("ruiz", *labels)

    def _make_solution(self, kind: str, a: Array | None, att: Attempt) -> MPCSolution:
        """Build the :class:`MPCSolution` of an accepted or failed attempt."""
        s_arr, theta = att.s, att.theta
        if att.z is None:
            return self._failed(kind, s_arr, a, theta, att.status, att.reason, att.raw)
        data, z, y, builder = att.data, att.z, att.y, att.builder
        sigma0, mu_lb0, mu_ub0, _, _ = att.stage0
        is_q = kind == "Q"

        p = att.p

        def recover(z=z, y=y):
            if getattr(builder, "general", False):
                return builder.recover(data, theta, s_arr, z, y, is_q, p)
            pd = builder.recover(data, theta, s_arr, z, y, is_q)
            pd.sigma[0] = sigma0
            pd.mu_lb[0] = mu_lb0
            pd.mu_ub[0] = mu_ub0
            return pd

        value = att.value
        if att.success:
            u0 = z[: self.nu].copy()
            K = data.extra.get("K")
            if K is not None:
                u0 -= K @ s_arr
        else:
            u0 = np.full(self.nu, np.nan)
            value = float("nan")
        primary = builder is self.builder and not att.label
        message = att.raw.message
        if att.reason:
            message = f"{message}; {att.reason}" if message else att.reason
        elif not primary:
            message = f"{message}; solved in the {att.label} form" if message else \
                f"solved in the {att.label} form"
        return MPCSolution._trusted(
            kind=kind, s=s_arr, a=a, theta=theta, value=value, u0=u0,
            status=att.status, success=bool(att.success),
            iterations=att.raw.iterations, solve_time=att.raw.solve_time,
            kkt_residual=float(att.res), n_weakly_active=att.n_weak, licq=bool(att.licq),
            message=message, origin=self._origin(), _pd=recover, backend=self._backend_name(),
            form=builder.form, _z=z, _y=y,
            _aux=(data, mu_lb0, mu_ub0) if primary else None, p=p,
        )

    def _failed(self, kind, s, a, theta, status, message, raw=None):
        N, nx, nu = self.horizon, self.nx, self.nu
        nan = np.full
        pd = Structured(
            nan((N + 1, nx), np.nan), nan((N, nu), np.nan), nan((N + 1, nx), np.nan),
            nan((N, nx), np.nan), nan((N + 1, nx), np.nan), nan((N + 1, nx), np.nan),
            nan((N, nu), np.nan), nan((N, nu), np.nan), nan(nu, np.nan),
            nan((N + 1, nx), np.nan),
        )
        return MPCSolution(
            kind=kind, s=s, a=a, theta=theta, value=float("nan"), u0=np.full(nu, np.nan),
            status=status, success=False, iterations=raw.iterations if raw else 0,
            solve_time=raw.solve_time if raw else 0.0, kkt_residual=float("inf"),
            n_weakly_active=0, licq=False, message=message, origin=self._origin(), _pd=pd,
            backend=self.solver, form=self.form,
        )

    def _backend_name(self) -> str:
        return self.solver if self.solver != "qpsolvers" else "qpsolvers:clarabel"

    # ------------------------------------------------------------------ gradients
    def grad_theta(self, solution: MPCSolution, *, allow_subgradient: bool = False) -> Theta:
        """∇θ Vθ(s) or ∇θ Qθ(s, a) as the solution says (``eq:NMPCVgradient``/``eq:NMPCQgradient``).

        The gradient is ``∇θ ℒθ(s, y⋆)`` at the primal-dual solution: for every θ field the
        partial derivative of the Lagrangian, e.g. ``∇_A = Σ_k χ_{k+1} x_kᵀ``,
        ``∇_{x_lb} = Σ_k μ_lb,k``, ``∇_{H_l} = ½ Σ_k γ^k z_k z_kᵀ``. For a general scheme
        (:mod:`lqmpc.mpc.general`) it is evaluated at the sparse primal-dual point through
        the exact θ-Jacobian of the QP's data (``∇_{H_l} = ½ Σ_k γ^k (z_k − r_k)(z_k −
        r_k)ᵀ`` with the references, ``∇_e = −Σ_k μ_c,k``).

        Returns
        -------
        Theta
            Same ``learnable`` as the solution's θ; ``.flatten()`` gives the learning vector.

        Raises
        ------
        DifferentiationError
            The solution was produced by another scheme (another structure), the solve
            failed or was not verified, or (unless ``allow_subgradient``) a constraint is
            weakly active or LICQ fails, so that Vθ/Qθ is not differentiable.
        """
        check_differentiable(solution, allow_subgradient, expected=MPCSolution,
                             origin=self._origin())
        th = solution.theta
        if self.general is not None:
            return grad_theta_general(self, solution)
        if (_grad_condensed is not None and type(self.builder) is CondensedBuilder
                and solution._aux is not None):
            return self._grad_compiled(solution)
        pd = solution.primal_dual
        N = self.horizon
        g = self.builder.gpow
        x, u, chi = pd.x, pd.u, pd.chi
        z = np.hstack([x[:N], u])  # stages 0..N-1
        gz = g[:N, None] * z
        df = self.builder.disc_f
        s = solution.s
        grads = {
            "V0": np.ones(()),
            "H_lam": 0.5 * np.outer(s, s),
            "h_lam": s.copy(),
            "c_lam": np.ones(()),
            "H_l": 0.5 * (gz.T @ z),
            "h_l": gz.sum(axis=0),
            "c_l": np.asarray(g[:N].sum()),
            "f": df @ z,
            "H_Vf": 0.5 * g[N] * np.outer(x[N], x[N]),
            "h_Vf": g[N] * x[N],
            "c_Vf": np.asarray(g[N]),
            "A": chi.T @ x[:N],
            "B": chi.T @ u,
            "b": chi.sum(axis=0),
            "x_lb": pd.mu_lb.sum(axis=0),
            "x_ub": -pd.mu_ub.sum(axis=0),
        }
        return Theta._trusted(th.nx, th.nu, grads, th.learnable, th.masks, check=False)

    @functools.cached_property
    def _field_offsets(self) -> tuple[dict, Array]:
        """θ field shapes and their offsets in the flat vector of every field."""
        shapes = theta_shapes(self.nx, self.nu)
        sizes = [int(np.prod(sh)) if sh else 1 for sh in shapes.values()]
        return shapes, np.cumsum([0, *sizes])

    @functools.cached_property
    def _field_views(self) -> tuple[tuple[str, slice, tuple | None], ...]:
        """``(name, slice, shape)`` of every θ field in the flat vector (shape None: 1-D)."""
        shapes, offs = self._field_offsets
        return tuple((name, slice(int(offs[i]), int(offs[i + 1])),
                      None if len(shape) == 1 else shape)
                     for i, (name, shape) in enumerate(shapes.items()))

    def _grad_all(self, solution: MPCSolution) -> Array:
        """∇θℒ of every θ field, flattened in canonical order (compiled, condensed form)."""
        data, mu_lb0, mu_ub0 = solution._aux
        args = data.extra.get("grad_args") or grad_args(self, data, solution.theta)
        a1, a2, a3, n_u, nb, size = args
        out = np.empty(size)
        _grad_condensed(solution.s, solution._z[:n_u], *a1, solution._y[nb:], *a2, mu_lb0,
                        mu_ub0, *a3, out)
        return out

    def _grad_compiled(self, solution: MPCSolution) -> Theta:
        """:meth:`grad_theta` for the condensed form in one compiled kernel (same values)."""
        out = self._grad_all(solution)
        out.setflags(write=False)
        th = solution.theta  # the fields: views of out, made when first read
        return Theta._trusted_flat(th.nx, th.nu, out, self._field_views, th.learnable, th.masks)

    def grad_vector(self, solution: MPCSolution, *, allow_subgradient: bool = False) -> Array:
        """``grad_theta(solution, ...).flatten()`` without building the :class:`Theta`.

        The fast path of the learning agents: the same numbers (and the same refusal to
        differentiate an unverified or non-differentiable solve). Schemes that override
        :meth:`grad_theta` (e.g. the tree) go through it.
        """
        if self.general is not None:
            check_differentiable(solution, allow_subgradient, expected=MPCSolution,
                                 origin=self._origin())
            return grad_all_general(self, solution)
        if (_grad_condensed is None or type(self).grad_theta is not LinearMPC.grad_theta
                or type(self.builder) is not CondensedBuilder
                or getattr(solution, "_aux", None) is None):
            return self.grad_theta(solution, allow_subgradient=allow_subgradient).flatten()
        check_differentiable(solution, allow_subgradient, expected=MPCSolution,
                             origin=self._origin())
        return self._grad_all(solution)[solution.theta.flat_index()]

    def policy_sensitivity(
        self, s: ArrayLike, theta: Theta, *, solution: MPCSolution | None = None,
        allow_subgradient: bool = False, p: Any = None,
    ) -> Array:
        """∇θ πθ(s), shape ``(theta.n_learnable, nu)`` (``eq:dpolicy_dtheta``).

        Differentiates the KKT system of Vθ(s) on the strongly active set of the verified
        solution and returns the rows of ``∂u0/∂θ`` for the learnable entries of θ. A
        solution of the scheme's own condensed QP (no prestabilisation) is differentiated
        in the condensed form by one small solve of its reduced KKT matrix
        (:mod:`lqmpc.kernels.dpolicy`, every θ field at once); other solutions (the sparse
        form, a fallback form) by the KKT system of the sparse form, whose data are affine
        in θ (:func:`lqmpc.mpc.sensitivity.kkt_sensitivity`). The two agree to rounding.

        Parameters
        ----------
        s : array_like
            State.
        theta : Theta
            Parameters.
        solution : MPCSolution, optional
            A Vθ(s) solution of this scheme to reuse, solved at this ``s`` and ``theta``.
        allow_subgradient : bool
            Accept weakly active constraints (the result is then one-sided).
        p : mapping, optional
            Per-solve parameters (as in :meth:`value`); must be those of ``solution``.

        Raises
        ------
        DifferentiationError
            ``solution`` is not a Vθ solution of this scheme at ``s`` and ``theta`` (the
            message names the mismatch), is not differentiable (see :meth:`grad_theta`), or
            the KKT matrix on its active set is singular.
        """
        sol = self._sensitivity_solution(s, theta, solution, allow_subgradient, p)
        if self._condensed_sensitivity(sol):
            return self._sensitivity_condensed(sol)
        return self._sensitivity(sol)[:, : self.nu]

    def _policy_sensitivity_reference(
        self, s: ArrayLike, theta: Theta, *, solution: MPCSolution | None = None,
        allow_subgradient: bool = False,
    ) -> Array:
        """:meth:`policy_sensitivity` by the sparse form's KKT system (the reference).

        The implementation before the condensed one: the sparse QP's data Jacobian (built
        once) along the learnable entries and a sparse LU of the active set's KKT matrix.
        Kept for the tests and as the fallback of solutions of other forms.
        """
        sol = self._sensitivity_solution(s, theta, solution, allow_subgradient)
        return self._sensitivity(sol)[:, : self.nu]

    def _sensitivity_solution(self, s, theta, solution, allow_subgradient,
                              p=None) -> MPCSolution:
        """Return the Vθ(s) solution to differentiate (solved if not given), checked."""
        if solution is None:
            solution = self.value(s, theta, p=p)
        else:
            check_differentiable(solution, True, expected=MPCSolution, origin=self._origin())
            s_arr = as_vector(s, "s", self.nx, context=f"(nx={self.nx})")
            check_point(solution, s_arr, self._check_theta(theta))
            pv = self._p(p)
            if self.general is not None and not np.array_equal(
                    self.builder._zero_p() if pv is None else pv,
                    self.builder._zero_p() if solution.p is None else solution.p):
                raise DifferentiationError("the solution was solved with other per-solve "
                                           "parameters p than the given ones")
        if solution.kind != "V":
            raise DifferentiationError("policy_sensitivity needs a Vθ(s) solution (kind 'V')")
        check_differentiable(solution, allow_subgradient, expected=MPCSolution,
                             origin=self._origin())
        return solution

    def _condensed_sensitivity(self, sol: MPCSolution) -> bool:
        """Whether ``sol`` is differentiated in the condensed form (its own QP, no gain)."""
        return (type(self.builder) is CondensedBuilder and self.builder.prestab is None
                and sol._aux is not None)

    def _sensitivity_condensed(self, sol: MPCSolution) -> Array:
        """∂u0/∂θ_learnable of a condensed solution (:mod:`lqmpc.kernels.dpolicy`)."""
        data = sol._aux[0]
        b = self.builder
        v = sol.theta.values
        ex = data.extra
        out = np.empty((self.nu, self._field_offsets[1][-1]))
        c = np.ascontiguousarray
        args = (ex["Phi"], ex["Gam"], ex["cvec"], ex["M"], b.row_stage, b.row_state,
                b.n_sigma, c(v["H_l"]), c(v["h_l"]), c(v["f"]), c(v["H_Vf"]), c(v["h_Vf"]),
                b.gpow, b.disc_f, out)
        if _dpolicy_point is not None and "LS_all" in ex:  # one compiled call
            status = _dpolicy_point(sol.s, sol._z, sol._y, data.P, data.C, ex["LS_all"],
                                    ex["lo0"], ex["hi0"], ex["eqV"], self.tol, *args)
        else:  # the numpy twins
            vec = b.vectors(data, sol.s, None)
            act_b, act_g, _ = active_sets(vec, data, b, sol._z, sol._y, self.tol)
            status = _dpolicy(sol.s, sol._z, sol._y[b.n_bounded:], act_b, act_g, data.P,
                              data.C, *args)
        if status != DP_OK:
            raise DifferentiationError(
                "the KKT matrix on the active set is singular (LICQ or second-order "
                "sufficient conditions fail); ∇θπθ is not defined here"
            )
        return out[:, sol.theta.flat_index()].T

    def _sparse_reference(self) -> Any:
        if self.form == "sparse":
            return self.builder  # type: ignore[return-value]
        if self._sparse_ref is None:
            self._sparse_ref = (SparseBuilder(self.spec) if self.general is None
                                else self.builder.sb)
        return self._sparse_ref

    def _sensitivity_map(self) -> dict:
        """Linear map from θ (all fields) to the sparse QP's data (it is affine in θ)."""
        if self._sens_map is None:
            self._sens_map = sensitivity_map(self._sparse_reference(),
                                             Theta.create(self.nx, self.nu))
        return self._sens_map

    def _sensitivity(self, sol: MPCSolution) -> Array:
        """d(z_sparse)/dθ_learnable for the solution, shape (n_learnable, n_sparse)."""
        sb = self._sparse_reference()
        th = sol.theta
        if self.general is not None:
            return sensitivity_general(self, sol)
        data = sb.assemble(th) if self.form != "sparse" else self._data(th)
        vec = sb.vectors(data, sol.s, sol.a)
        z, y = to_sparse_pd(sb, sol.primal_dual, sol.kind == "Q")
        mp = self._sensitivity_map()
        D, offs = mp["D"], mp["offs"]
        col_idx = th.flat_index()
        return kkt_sensitivity(sb, data, vec, z, y, sol.s, D[:, col_idx], offs, self.tol,
                                P_rc=mp["P_rc"], C_rc=mp["C_rc"])
