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
strongly active set. Multiplier sign conventions are those of :class:`lqmpc.qp.Structured`.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike, NDArray

from ._kernels import grad_condensed as _grad_condensed
from ._kernels import kkt_dense, kkt_dense_numpy
from .core.validation import as_scalar, as_vector, check_choice, check_gamma, is_finite_vector
from .exceptions import (
    DifferentiationError,
    DimensionError,
    InfeasibleError,
    OptionError,
    ParameterError,
    SolverError,
)
from .qp import CondensedBuilder, SparseBuilder, Structured
from .solvers import make_backend
from .theta import THETA_FIELDS, Theta, theta_shapes

__all__ = ["LinearMPC", "MPCSolution"]

Array = NDArray[np.float64]

_FORMS = ("auto", "condensed", "sparse")
_SOLVERS_HINT = ("auto", "daqp", "osqp", "qpsolvers", "qpsolvers:<name>")


@dataclasses.dataclass(frozen=True, eq=False)
class MPCSolution:
    """The solution of Vθ(s) or Qθ(s, a).

    Attributes
    ----------
    kind : {"V", "Q"}
        Which problem was solved.
    s, a : ndarray
        State (and, for Qθ, the imposed first input).
    value : float
        Optimal value (NaN unless ``success``).
    u0 : ndarray
        First input of the optimal sequence, πθ(s) for ``kind="V"``.
    primal_dual : Structured
        States, inputs, slacks and every multiplier (see :class:`lqmpc.qp.Structured`
        for the sign conventions).
    status : str
        ``"optimal"``, ``"infeasible"``, ``"inaccurate"``, ``"max_iter"``, ``"failed"``.
    success : bool
        True only for a verified optimal solution (KKT residuals below tolerance).
    iterations : int
        Iterations of the backend.
    solve_time : float
        Seconds spent in the backend.
    kkt_residual : float
        Max of primal infeasibility, stationarity and dual-sign violation.
    n_weakly_active : int
        Constraints at their bound with a (numerically) zero multiplier; the gradient is
        then only a subgradient.
    licq : bool
        Whether the constraints at their bounds are linearly independent.
    backend, form : str
        Solver and QP form used.
    """

    kind: str
    s: Array
    a: Array | None
    theta: Theta
    value: float
    u0: Array
    _pd: Any = dataclasses.field(repr=False)
    status: str
    success: bool
    iterations: int
    solve_time: float
    kkt_residual: float
    n_weakly_active: int
    licq: bool
    backend: str
    form: str
    message: str = ""
    _z: Array | None = dataclasses.field(default=None, repr=False)
    _y: Array | None = dataclasses.field(default=None, repr=False)
    _aux: Any = dataclasses.field(default=None, repr=False)

    @functools.cached_property
    def primal_dual(self) -> Structured:
        """States, inputs, slacks and multipliers (recovered from the QP on first access)."""
        pd = self._pd
        return pd() if callable(pd) else pd

    @property
    def x(self) -> Array:
        """Predicted states, shape (N+1, nx)."""
        return self.primal_dual.x

    @property
    def u(self) -> Array:
        """Predicted inputs, shape (N, nu)."""
        return self.primal_dual.u

    @property
    def sigma(self) -> Array:
        """Slacks, shape (N+1, nx)."""
        return self.primal_dual.sigma

    def is_optimal(self) -> bool:
        """Whether the solve succeeded and was verified."""
        return self.success


class _Core(NamedTuple):
    """A verified solve before it becomes an :class:`MPCSolution` (see ``_solve_core``)."""

    s: Array
    theta: Theta
    data: Any
    vec: Any
    raw: Any
    z: Array
    y: Array
    res: float
    n_weak: int
    quad: float
    licq: bool
    success: bool
    stage0: tuple


@dataclasses.dataclass
class _Cache:
    theta: Theta | None = None
    data: Any = None


class LinearMPC:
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
        QP form. ``"auto"`` picks condensed when ``N·nx ≤ 320`` and ``N·nu ≤ 160`` (small
        dense problems, fastest with an active-set solver; the crossover measured by
        ``benchmarks/bench_scaling.py``) and sparse otherwise.
    solver : str
        ``"auto"`` (DAQP for condensed, OSQP for sparse), ``"daqp"``, ``"osqp"``,
        ``"qpsolvers"`` (Clarabel) or ``"qpsolvers:<name>"``.
    solver_options : dict, optional
        Passed to the backend.
    tol : float
        Tolerance of the KKT verification (scaled by the data magnitude).
    refine : bool
        Re-solve the KKT system on the active set identified by the backend, repairing it
        if needed, so that primal and dual values are exact (default True).
    prestabilize : bool or array_like
        Condensed form only: condense in ``v = u + K x`` with a stabilising ``K`` (the
        given ``(nu, nx)`` gain, or with ``True`` the LQR gain of θ's model), which keeps
        the condensed Hessian well conditioned for unstable models and long horizons.
        The optimum is unchanged.

    Notes
    -----
    The sparse form needs ``H_l ⪰ 0`` and ``H_Vf ⪰ 0``; the condensed form accepts
    indefinite stage costs as long as the reduced Hessian is positive definite (the L̂ of
    Theorem 1 is indefinite).
    """

    #: θ fields that define the QP's numbers (the per-θ cache compares them)
    _theta_fields: tuple[str, ...] = tuple(THETA_FIELDS)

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
    ) -> None:
        for name, val in (("nx", nx), ("nu", nu), ("horizon", horizon)):
            if int(val) != val or val < 1:
                raise ParameterError(f"{name} must be a positive integer; got {val!r}")
        self.nx, self.nu, self.horizon = int(nx), int(nu), int(horizon)
        self.gamma = check_gamma(gamma)

        def vec(v, name, n, default):
            if v is None:
                return np.full(n, default)
            arr = np.asarray(v, dtype=float)
            if arr.ndim == 0:
                arr = np.full(n, float(arr))
            arr = as_vector(arr, name, n, finite=False, context=f"(nx={nx}, nu={nu})")
            if np.any(np.isnan(arr)):
                raise ParameterError(f"{name} must not contain NaN")
            return arr

        self.u_lb = vec(u_lb, "u_lb", nu, -np.inf)
        self.u_ub = vec(u_ub, "u_ub", nu, np.inf)
        self.x_lb = vec(x_lb, "x_lb", nx, -np.inf)
        self.x_ub = vec(x_ub, "x_ub", nx, np.inf)
        if np.any(self.u_lb > self.u_ub):
            raise ParameterError("u_lb must be ≤ u_ub elementwise")
        if np.any(self.x_lb > self.x_ub):
            raise ParameterError("x_lb must be ≤ x_ub elementwise")
        self.w = vec(w, "w", nx, 0.0)
        self.w_f = self.w.copy() if w_f is None else vec(w_f, "w_f", nx, 0.0)
        self.w2 = vec(w2, "w2", nx, 0.0)
        self.w2_f = self.w2.copy() if w2_f is None else vec(w2_f, "w2_f", nx, 0.0)
        for name in ("w", "w_f", "w2", "w2_f"):
            arr = getattr(self, name)
            if np.any(~np.isfinite(arr)) or np.any(arr < 0):
                raise ParameterError(f"{name} must be finite and ≥ 0")
        #: states with a finite bound: only these get slacks and bound rows
        self.bounded_states = np.flatnonzero(np.isfinite(self.x_lb) | np.isfinite(self.x_ub))
        for name in ("w", "w_f"):
            if np.any(getattr(self, name)[self.bounded_states] + getattr(
                    self, name.replace("w", "w2"))[self.bounded_states] <= 0):
                raise ParameterError(
                    f"{name} must be > 0 for every state with a finite bound (a slack "
                    "without cost leaves the bound meaningless); make the bound infinite instead"
                )
        self.constrain_x0 = bool(constrain_x0)
        self.constrain_stages = bool(constrain_stages)
        self.constrain_terminal = bool(constrain_terminal)
        self.discount_f = bool(discount_f)
        self.discount_slack = bool(discount_slack)
        self.tol = as_scalar(tol, "tol")
        self.refine = bool(refine)
        check_choice(form, "form", _FORMS)
        if form == "auto":
            # measured crossover (benchmarks/bench_scaling.py): the dense condensed QP with
            # DAQP is faster up to N·nx ≈ 320 (nx = 2: N ≤ 160; N = 20: nx ≤ 16)
            small = self.horizon * self.nx <= 320 and self.horizon * self.nu <= 160
            form = "condensed" if small else "sparse"
        self.form = form
        if prestabilize is False or prestabilize is None:
            self.prestabilize = None
        elif prestabilize is True:
            if form != "condensed":
                raise OptionError("prestabilize needs form='condensed'")
            self.prestabilize = "lqr"
        else:
            if form != "condensed":
                raise OptionError("prestabilize needs form='condensed'")
            from .core.validation import as_matrix

            self.prestabilize = as_matrix(prestabilize, "prestabilize", (self.nu, self.nx))
        if solver == "auto":
            solver = "daqp" if form == "condensed" else "osqp"
        if not (solver in ("daqp", "osqp", "qpsolvers") or solver.startswith("qpsolvers:")):
            raise OptionError(
                f"unknown solver {solver!r}; choose one of {', '.join(_SOLVERS_HINT)}"
            )
        if solver == "daqp" and form != "condensed":
            raise OptionError("solver 'daqp' needs form='condensed' (it solves dense QPs)")
        if solver.startswith("qpsolvers:"):
            import qpsolvers

            name = solver.split(":", 1)[1]
            if name not in qpsolvers.available_solvers:
                raise OptionError(
                    f"unknown solver {solver!r}; installed qpsolvers solvers: "
                    f"{', '.join(qpsolvers.available_solvers)}"
                )
        self.solver = solver
        self.solver_options = dict(solver_options or {})
        self.builder = CondensedBuilder(self) if form == "condensed" else SparseBuilder(self)
        self._sparse_ref: SparseBuilder | None = None
        self._backends: dict[str, Any] = {}
        self._cache = _Cache()
        self._sens_map: dict | None = None
        self._warned_cond = False
        self._grad_layout: tuple | None = None
        self._no_gain = np.zeros((0, self.nx))

    # ------------------------------------------------------------------ copies
    def __getstate__(self) -> dict:
        """Pickle the scheme without its solver workspaces and caches (rebuilt on use)."""
        state = dict(self.__dict__)
        state["_backends"] = {}
        state["_cache"] = _Cache()
        state["_sens_map"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._grad_layout = None  # a cache (its layout changed between versions)
        self._no_gain = np.zeros((0, self.nx))
        self.builder.mpc = self
        if self._sparse_ref is not None:
            self._sparse_ref.mpc = self

    def clone(self) -> LinearMPC:
        """Return an independent scheme with the same options and fresh solver workspaces.

        Useful when two θ are solved in alternation (e.g. batch Q-learning's behaviour θ and
        learned θ̃), so that each keeps its own warm start and assembled QP.
        """
        import copy

        return copy.deepcopy(self)

    # ------------------------------------------------------------------ θ helpers
    def default_theta(self, *, learnable: tuple[str, ...] = (), **fields: ArrayLike) -> Theta:
        """Return a θ for this scheme (zeros except the given fields)."""
        return Theta.create(self.nx, self.nu, learnable=learnable, **fields)

    def _check_theta(self, theta: Theta) -> Theta:
        if not isinstance(theta, Theta):
            raise ParameterError(f"theta must be a lqmpc.Theta; got {type(theta).__name__}")
        if theta.nx != self.nx or theta.nu != self.nu:
            raise DimensionError(
                f"theta has nx={theta.nx}, nu={theta.nu}; this scheme has nx={self.nx}, "
                f"nu={self.nu}"
            )
        return theta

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
        if self.form == "sparse":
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
            Puu = data.extra["Puu"]
            try:
                cond = data.extra.get("cond")  # computed by the compiled assembly
                if cond is None:
                    Lc = np.linalg.cholesky(Puu)
                    d = np.abs(np.diag(Lc))
                    cond = float((d.max() / d.min()) ** 2)
                if not cond < 1e15:  # beyond 1/ε: not positive definite in floating point
                    raise np.linalg.LinAlgError
                if cond > 1e12 and not self._warned_cond:
                    warnings.warn(
                        f"the condensed Hessian is ill-conditioned (≈{cond:.1e}), typically an "
                        "unstable model over a long horizon; use prestabilize=True or "
                        "form='sparse'",
                        RuntimeWarning,
                        stacklevel=4,
                    )
                    self._warned_cond = True
            except np.linalg.LinAlgError:
                lam = float(np.linalg.eigvalsh(Puu).min())
                raise ParameterError(
                    "the reduced (condensed) Hessian is not positive definite "
                    f"(smallest eigenvalue {lam:.3g}); the MPC problem is not convex for this θ"
                ) from None
        c.theta, c.data = theta, data
        return data

    def _backend(self, kind: str):
        b = self._backends.get(kind)
        if b is None:
            b = make_backend(self.solver, self.builder, self.solver_options, kind == "Q")
            self._backends[kind] = b
        return b

    # ------------------------------------------------------------------ public API
    def value(self, s: ArrayLike, theta: Theta, *, warm: bool = True) -> MPCSolution:
        """Solve Vθ(s) (``eq:param_nmpc:valuefunction``)."""
        return self._solve("V", s, None, theta, warm)

    def action_value(
        self, s: ArrayLike, a: ArrayLike, theta: Theta, *, warm: bool = True
    ) -> MPCSolution:
        """Solve Qθ(s, a) (``eq:param_nmpc`` with ``u0 = a``, ``eq:Input:Embedding``).

        An ``a`` outside the hard input bounds makes the problem infeasible: the solution
        then has ``status="infeasible"`` and ``success=False``.
        """
        if not is_finite_vector(a, self.nu):  # else: already what as_vector returns (itself)
            a = as_vector(a, "a", self.nu, context=f"(nu={self.nu})")
        return self._solve("Q", s, a, theta, warm)

    def policy(self, s: ArrayLike, theta: Theta) -> Array:
        """πθ(s) = u0⋆ (``eq:ENMPC:Policy``).

        Raises
        ------
        InfeasibleError
            The problem is infeasible (a :class:`SolverError`).
        SolverError
            The solve failed or could not be verified.
        """
        sol = self.value(s, theta)
        if not sol.success:
            cls = InfeasibleError if sol.status == "infeasible" else SolverError
            raise cls(f"Vθ(s) solve failed with status {sol.status!r}: {sol.message}")
        return sol.u0.copy()

    def _solve(self, kind: str, s: ArrayLike, a: Array | None, theta: Theta, warm: bool):
        sol = self._solve_once(kind, s, a, theta, warm)
        if warm and not sol.success and sol.status not in ("infeasible",):
            # a warm start can mislead a solver; retry once from scratch before failing
            retry = self._solve_once(kind, s, a, theta, False)
            if retry.success or retry.status == "infeasible":
                return retry
        return sol

    def _solve_core(self, kind: str, s: ArrayLike, a: Array | None, theta: Theta, warm: bool):
        """Validate, solve and verify; a failed :class:`MPCSolution` or a :class:`_Core`.

        Shared by every scheme (nominal, tree): only the value and the structured recovery
        differ between them.
        """
        if (isinstance(s, np.ndarray) and s.dtype == np.float64 and s.shape == (self.nx,)
                and np.isfinite(s).all()):
            s_arr = s.copy()  # fast path: already a finite float vector
        else:
            s_arr = as_vector(s, "s", self.nx, context=f"(nx={self.nx})")
        theta = self._check_theta(theta)
        data = self._data(theta)
        builder = self.builder
        if a is not None and ((a < self.u_lb).any() or (a > self.u_ub).any()):
            return self._failed(kind, s_arr, a, theta, "infeasible",
                                "a lies outside the hard input bounds [u_lb, u_ub]")
        vec = builder.vectors(data, s_arr, a)
        backend = self._backend(kind)
        raw = backend.solve(data, vec, warm)
        if raw.status not in ("optimal", "inaccurate", "max_iter"):
            return self._failed(kind, s_arr, a, theta, raw.status, raw.message, raw)
        raw, z, y, (res, n_weak, quad) = self._verified_point(data, vec, backend, raw, warm)
        licq = True
        if n_weak:
            licq = _licq(data, vec, builder, z, self.tol)
        st0 = builder.stage0(theta, s_arr)
        return _Core(s_arr, theta, data, vec, raw, z, y, res, n_weak + st0[4], quad, licq,
                     res <= self.tol * 100, st0)

    def _solve_once(self, kind: str, s: ArrayLike, a: Array | None, theta: Theta, warm: bool):
        core = self._solve_core(kind, s, a, theta, warm)
        if isinstance(core, MPCSolution):
            return core
        s_arr, theta, data, vec, raw, z, y = (core.s, core.theta, core.data, core.vec,
                                              core.raw, core.z, core.y)
        res, n_weak, quad, licq, success = core.res, core.n_weak, core.quad, core.licq, \
            core.success
        sigma0, mu_lb0, mu_ub0, cost0, _ = core.stage0
        builder = self.builder
        value = quad + vec.const + cost0
        is_q = kind == "Q"

        def recover(z=z, y=y):
            pd = builder.recover(data, theta, s_arr, z, y, is_q)
            pd.sigma[0] = sigma0
            pd.mu_lb[0] = mu_lb0
            pd.mu_ub[0] = mu_ub0
            return pd

        if success:
            u0 = z[: self.nu].copy()
            K = data.extra.get("K")
            if K is not None:
                u0 -= K @ s_arr
        else:
            u0 = np.full(self.nu, np.nan)
            value = float("nan")
        return MPCSolution(
            kind, s_arr, a, theta, value, u0, recover, "optimal" if success else "inaccurate",
            bool(success), raw.iterations, raw.solve_time, float(res), n_weak, bool(licq),
            self.solver if self.solver != "qpsolvers" else "qpsolvers:clarabel",
            self.form, raw.message, z, y, (data, mu_lb0, mu_ub0),
        )

    def _verified_point(self, data, vec, backend, raw, warm: bool):
        """Make the backend's point an exact KKT point: ``(raw, z, y, (residual, n_weak, quad))``.

        Exact active-set points are checked; others (or a failed check) are re-solved on
        their repaired active set; OSQP then falls back to a tight re-solve and finally to
        an exact active-set solve of the same QP. Shared by every scheme (nominal, tree).
        """
        builder = self.builder
        z, y = raw.z, raw.y
        chk = _kkt_check(data, vec, builder, z, y, self.tol)
        # an active-set backend's point is exact unless its check says otherwise; other
        # backends' iterates are only close to the active-set point, so always refine
        exact = raw.exact
        if exact and chk[0] > 1e-11 and warm:
            # an active-set solve that is not exact was misled by its warm start (DAQP's
            # proximal iterations after a θ update): a cold solve is cheaper than a repair
            cold = backend.solve(data, vec, False)
            if cold.status == "optimal":
                chk_cold = _kkt_check(data, vec, builder, cold.z, cold.y, self.tol)
                if chk_cold[0] < chk[0]:
                    raw, z, y, chk = cold, cold.z, cold.y, chk_cold
        if self.refine and (chk[0] > 1e-11 or not exact):
            # not exact: re-solve the KKT system on the identified (repaired) active set
            refined = _refine(data, vec, builder, z, y, self.tol)
            if refined is not None:
                z, y = refined
                chk = _kkt_check(data, vec, builder, z, y, self.tol)
            if chk[0] > self.tol and hasattr(backend, "solve_tight"):
                # the active set was not identified: solve to tight tolerances, refine again
                raw = backend.solve_tight(data, vec)
                z, y = raw.z, raw.y
                refined = _refine(data, vec, builder, z, y, self.tol)
                if refined is not None:
                    z, y = refined
                chk = _kkt_check(data, vec, builder, z, y, self.tol)
                if chk[0] > self.tol and builder.n <= 2000:
                    # last resort: an exact active-set solve of the same QP
                    raw = backend.solve_exact(data, vec)
                    if raw.status == "optimal":
                        z, y = raw.z, raw.y
                        refined = _refine(data, vec, builder, z, y, self.tol)
                        if refined is not None:
                            z, y = refined
                        chk = _kkt_check(data, vec, builder, z, y, self.tol)
        return raw, z, y, chk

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
            kind, s, a, theta, float("nan"), np.full(nu, np.nan), pd, status, False,
            raw.iterations if raw else 0, raw.solve_time if raw else 0.0, float("inf"), 0,
            False, self.solver, self.form, message,
        )

    # ------------------------------------------------------------------ gradients
    def grad_theta(self, solution: MPCSolution, *, allow_subgradient: bool = False) -> Theta:
        """∇θ Vθ(s) or ∇θ Qθ(s, a) as the solution says (``eq:NMPCVgradient``/``eq:NMPCQgradient``).

        The gradient is ``∇θ ℒθ(s, y⋆)`` at the primal-dual solution: for every θ field the
        partial derivative of the Lagrangian, e.g. ``∇_A = Σ_k χ_{k+1} x_kᵀ``,
        ``∇_{x_lb} = Σ_k μ_lb,k``, ``∇_{H_l} = ½ Σ_k γ^k z_k z_kᵀ``.

        Returns
        -------
        Theta
            Same ``learnable`` as the solution's θ; ``.flatten()`` gives the learning vector.

        Raises
        ------
        DifferentiationError
            The solve failed or was not verified, or (unless ``allow_subgradient``) a
            constraint is weakly active or LICQ fails, so that Vθ/Qθ is not differentiable.
        """
        _check_differentiable(solution, allow_subgradient)
        th = solution.theta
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
        return Theta(th.nx, th.nu, grads, th.learnable)

    def _layout(self) -> tuple[dict, Array, dict]:
        """θ field shapes, their offsets in the gradient vector, and an index-array cache.

        The third item maps a ``learnable`` tuple to its indices (filled by
        :meth:`_grad_vector`).
        """
        if self._grad_layout is None:
            shapes = theta_shapes(self.nx, self.nu)
            sizes = [int(np.prod(sh)) if sh else 1 for sh in shapes.values()]
            self._grad_layout = (shapes, np.cumsum([0, *sizes]), {})
        return self._grad_layout

    def _grad_all(self, solution: MPCSolution) -> Array:
        """∇θℒ of every θ field, flattened in canonical order (compiled, condensed form)."""
        data, mu_lb0, mu_ub0 = solution._aux
        b = self.builder
        v = solution.theta.values
        ex = data.extra
        K = ex.get("K")
        offs = self._layout()[1]
        out = np.empty(offs[-1])
        nb = b.n_bounded
        _grad_condensed(
            solution.s, solution._z[: b.n_u], ex["Phi"], ex["Gam"], ex["cvec"], ex["M"],
            self._no_gain if K is None else K, solution._y[nb:], b._row_stage,
            b._row_state, b.n_sigma, mu_lb0, mu_ub0, v["H_l"], v["h_l"], v["f"], v["H_Vf"],
            v["h_Vf"], b.gpow, b.disc_f, out,
        )
        return out

    def _grad_compiled(self, solution: MPCSolution) -> Theta:
        """:meth:`grad_theta` for the condensed form in one compiled kernel (same values)."""
        out = self._grad_all(solution)
        out.setflags(write=False)
        shapes, offs, _ = self._layout()
        grads = {
            name: out[offs[i] : offs[i + 1]].reshape(shape)
            for i, (name, shape) in enumerate(shapes.items())
        }
        th = solution.theta
        return Theta(th.nx, th.nu, grads, th.learnable)

    def _grad_vector(self, solution: MPCSolution, *, allow_subgradient: bool = False) -> Array:
        """``grad_theta(solution, ...).flatten()`` without building the :class:`Theta`.

        Internal fast path of the learning agents: the same numbers (and the same refusal to
        differentiate an unverified or non-differentiable solve). Schemes that override
        :meth:`grad_theta` (e.g. the tree) go through it.
        """
        if (_grad_condensed is None or type(self).grad_theta is not LinearMPC.grad_theta
                or type(self.builder) is not CondensedBuilder or solution._aux is None):
            return self.grad_theta(solution, allow_subgradient=allow_subgradient).flatten()
        _check_differentiable(solution, allow_subgradient)
        learnable = solution.theta.learnable
        index = self._layout()[2].get(learnable)
        if index is None:
            shapes, offs, cache = self._layout()
            names = list(shapes)
            index = np.concatenate(
                [np.arange(offs[i], offs[i + 1]) for i, k in enumerate(names) if k in learnable]
                or [np.zeros(0, dtype=np.intp)]
            ).astype(np.intp)
            cache[learnable] = index
        return self._grad_all(solution)[index]

    def policy_sensitivity(
        self, s: ArrayLike, theta: Theta, *, solution: MPCSolution | None = None,
        allow_subgradient: bool = False,
    ) -> Array:
        """∇θ πθ(s), shape ``(theta.n_learnable, nu)`` (``eq:dpolicy_dtheta``).

        Solves the KKT system of Vθ(s) on the strongly active set (in the sparse form, whose
        data are affine in θ) for the derivative of the primal-dual solution, and returns the
        rows of ``∂u0/∂θ`` for the learnable entries of θ.

        Parameters
        ----------
        s : array_like
            State.
        theta : Theta
            Parameters.
        solution : MPCSolution, optional
            A Vθ(s) solution to reuse (must be for the same ``s`` and ``theta``).
        allow_subgradient : bool
            Accept weakly active constraints (the result is then one-sided).
        """
        if solution is None:
            solution = self.value(s, theta)
        if solution.kind != "V":
            raise DifferentiationError("policy_sensitivity needs a Vθ(s) solution (kind 'V')")
        _check_differentiable(solution, allow_subgradient)
        return self._sensitivity(solution)[:, : self.nu]

    def _sparse_reference(self) -> SparseBuilder:
        if self.form == "sparse":
            return self.builder  # type: ignore[return-value]
        if self._sparse_ref is None:
            self._sparse_ref = SparseBuilder(self)
        return self._sparse_ref

    def _sensitivity_map(self) -> dict:
        """Linear map from θ (all fields) to the sparse QP's data (it is affine in θ)."""
        if self._sens_map is not None:
            return self._sens_map
        sb = self._sparse_reference()
        shapes = theta_shapes(self.nx, self.nu)
        zero = Theta.create(self.nx, self.nu)

        def flat(th):
            d = sb.assemble(th)
            parts = [d.P.data, d.C.data, d.q0, d.Qs.ravel(),
                     np.where(np.isfinite(d.l0), d.l0, 0.0),
                     np.where(np.isfinite(d.u0), d.u0, 0.0), d.Ls.ravel()]
            return np.concatenate(parts), d

        base, d0 = flat(zero)
        cols = []
        for name, shape in shapes.items():
            n = int(np.prod(shape)) if shape else 1
            for i in range(n):
                e = np.zeros(n)
                e[i] = 1.0
                arr = e.reshape(shape) if shape else e.reshape(())
                if name in ("H_lam", "H_l", "H_Vf"):
                    arr = 0.5 * (arr + arr.T)  # symmetric direction, counted per entry
                    th = _theta_raw(zero, name, arr)
                else:
                    th = _theta_raw(zero, name, arr)
                cols.append(flat(th)[0] - base)
        D = np.column_stack(cols)
        sizes = [d0.P.data.size, d0.C.data.size, d0.q0.size, d0.Qs.size, d0.l0.size,
                 d0.u0.size, d0.Ls.size]
        offs = np.cumsum([0, *sizes])
        # entries of P.data/C.data in CSC order -> (row, col) via the pattern
        P_rows, P_cols = _csc_rowcol(d0.P)
        C_rows, C_cols = _csc_rowcol(d0.C)
        self._sens_map = {
            "D": D, "offs": offs, "P_rc": (P_rows, P_cols), "C_rc": (C_rows, C_cols),
            "shapes": shapes,
        }
        return self._sens_map

    def _sensitivity(self, sol: MPCSolution) -> Array:
        """d(z_sparse)/dθ_learnable for the solution, shape (n_learnable, n_sparse)."""
        sb = self._sparse_reference()
        th = sol.theta
        data = sb.assemble(th) if self.form != "sparse" else self._data(th)
        vec = sb.vectors(data, sol.s, sol.a)
        z, y = _to_sparse_pd(sb, sol.primal_dual, sol.kind == "Q")
        mp = self._sensitivity_map()
        D, offs = mp["D"], mp["offs"]
        # learnable columns
        col_idx = []
        start = 0
        for name, shape in mp["shapes"].items():
            n = int(np.prod(shape)) if shape else 1
            if name in th.learnable:
                col_idx.extend(range(start, start + n))
            start += n
        return _kkt_sensitivity(sb, data, vec, z, y, sol.s, D[:, col_idx], offs, self.tol,
                                P_rc=mp["P_rc"], C_rc=mp["C_rc"])


def _kkt_sensitivity(sb, data, vec, z, y, s, Dl, offs, tol, *, P_rc=None, C_rc=None) -> Array:
    """``dz/dθ`` of a sparse-form QP solution by the KKT system on its active set.

    ``Dl`` is the data Jacobian along the learnable coordinates, its rows the numbers of
    ``P.data, C.data, q0, Qs, l0, u0, Ls`` (split at ``offs``); ``P_rc``, ``C_rc`` the (row,
    column) of the stored entries of ``P`` (upper triangle) and ``C`` (computed if omitted).
    Returns shape ``(n_learnable, n)``; ``u0`` occupies the first ``nu`` columns.
    """
    dP, dC = Dl[offs[0]:offs[1]], Dl[offs[1]:offs[2]]
    dq0, dQs = Dl[offs[2]:offs[3]], Dl[offs[3]:offs[4]]
    dl0, du0, dLs = Dl[offs[4]:offs[5]], Dl[offs[5]:offs[6]], Dl[offs[6]:offs[7]]
    n, nb, m, nx = sb.n, sb.n_bounded, sb.m, s.size
    nth = Dl.shape[1]
    Pr, Pc = _csc_rowcol(data.P) if P_rc is None else P_rc
    Cr, Cc = _csc_rowcol(data.C) if C_rc is None else C_rc
    yg = y[nb:]
    # d(stationarity)/dθ = dP z (P stores the upper triangle) + dq + dCᵀ y_g
    J = np.zeros((n, nth))
    np.add.at(J, Pr, z[Pc, None] * dP)
    off = Pr != Pc
    np.add.at(J, Pc[off], z[Pr[off], None] * dP[off])
    J += dq0 + np.einsum("inj,n->ij", dQs.reshape(n, nx, nth), s)
    np.add.at(J, Cc, yg[Cr, None] * dC)
    act_b, act_g, _ = _active_sets(vec, data, sb, z, y, tol)
    # d(primal residual)/dθ of the active rows: dC z − d(bound)
    Jg = np.zeros((m, nth))
    np.add.at(Jg, Cr, z[Cc, None] * dC)
    dLs_s = np.einsum("inj,n->ij", dLs.reshape(m, nx, nth), s)
    lower = (yg < 0) & (vec.l != vec.u)
    Jg -= np.where(lower[:, None], dl0 + dLs_s, du0 + dLs_s)
    # KKT on the active set
    Pfull = data.P + sp.triu(data.P, 1).T
    Ib = sp.eye(nb, n, format="csr")
    rows_b = np.flatnonzero(act_b)
    rows_g = np.flatnonzero(act_g)
    Ca = sp.vstack([Ib[rows_b], sp.csr_matrix(data.C)[rows_g]], format="csc")
    K = sp.bmat([[Pfull, Ca.T], [Ca, None]], format="csc")
    rhs = np.vstack([J, np.zeros((rows_b.size, nth)), Jg[rows_g]])
    try:
        sol_kkt = spla.splu(K).solve(-rhs)
    except RuntimeError as exc:
        raise DifferentiationError(
            "the KKT matrix on the active set is singular (LICQ or second-order "
            "sufficient conditions fail); ∇θπθ is not defined here"
        ) from exc
    return sol_kkt[:n].T


def _theta_raw(base: Theta, name: str, arr: Array) -> Theta:
    vals = dict(base.values)
    vals[name] = np.asarray(arr, dtype=float)
    return Theta(base.nx, base.nu, vals, ())


def _csc_rowcol(M: sp.csc_matrix) -> tuple[Array, Array]:
    cols = np.repeat(np.arange(M.shape[1]), np.diff(M.indptr))
    return M.indices.copy(), cols


def _sym_matvec(P: sp.csc_matrix, z: Array) -> Array:
    """``P_full @ z`` for ``P`` storing the upper triangle."""
    return P @ z + sp.triu(P, 1).T @ z


def _check_differentiable(solution: MPCSolution, allow_subgradient: bool) -> None:
    if not isinstance(solution, MPCSolution):
        raise DifferentiationError("expected an MPCSolution")
    if not solution.success:
        raise DifferentiationError(
            f"cannot differentiate a failed solve (status {solution.status!r}); "
            "its numbers are not an optimum"
        )
    if not allow_subgradient and (solution.n_weakly_active or not solution.licq):
        raise DifferentiationError(
            f"{solution.n_weakly_active} weakly active constraint(s) / LICQ "
            f"{'holds' if solution.licq else 'fails'}: the value function is not "
            "differentiable here; pass allow_subgradient=True to accept a subgradient"
        )


def _to_sparse_pd(sb: SparseBuilder, pd: Structured, is_q: bool) -> tuple[Array, Array]:
    """Primal-dual vectors of the sparse form from a structured solution."""
    ix = sb._ix_c
    z = np.concatenate([pd.u.ravel(), pd.sigma[ix].ravel(), pd.x[1:].ravel()])
    yu = pd.nu_ub - pd.nu_lb
    if is_q:
        yu = yu.copy()
        yu[0] = pd.zeta
    yb = np.concatenate([yu.ravel(), -pd.mu_sigma[ix].ravel()])
    yg = np.concatenate([-pd.chi.ravel(), -pd.mu_lb[ix].ravel(), pd.mu_ub[ix].ravel()])
    return z, np.concatenate([yb, yg])


def _active_sets(vec, data, builder, z, y, tol):
    """Strongly active simple bounds / general rows and the number of weakly active ones."""
    nb = builder.n_bounded
    yb, yg = y[:nb], y[nb:]
    Cz = data.C @ z
    zb = z[:nb]
    scale_b = 1.0 + np.abs(zb)
    scale_g = 1.0 + np.abs(Cz)
    ytol = 1e3 * tol * (1.0 + np.max(np.abs(y), initial=0.0))
    ptol_b = 1e3 * tol * scale_b
    ptol_g = 1e3 * tol * scale_g
    eq_b = vec.lb == vec.ub
    eq_g = vec.l == vec.u
    at_b = eq_b | (np.abs(zb - vec.lb) <= ptol_b) | (np.abs(zb - vec.ub) <= ptol_b)
    at_g = eq_g | (np.abs(Cz - vec.l) <= ptol_g) | (np.abs(Cz - vec.u) <= ptol_g)
    act_b = eq_b | (at_b & (np.abs(yb) > ytol))
    act_g = eq_g | (at_g & (np.abs(yg) > ytol))
    n_weak = int(np.count_nonzero(at_b & ~act_b) + np.count_nonzero(at_g & ~act_g))
    return act_b, act_g, n_weak


def _refine(data, vec, builder, z, y, tol, max_repairs: int = 8):
    """Exact primal-dual solution on an active set identified from ``(z, y)``; None on failure.

    The starting working set is read from the duals' signs (and the primal at its bound).
    The equality-constrained QP on it is solved exactly (KKT system); if the result is
    primal infeasible the most violated constraint joins the working set, if a multiplier
    has the wrong sign the worst one leaves it (a primal-dual active-set repair), until the
    point is primal and dual feasible or ``max_repairs`` is reached.
    """
    nb, n = builder.n_bounded, builder.n
    yb, yg = y[:nb], y[nb:]
    Cz = data.C @ z
    zb = z[:nb]
    ytol = 1e-7 * (1.0 + np.max(np.abs(y), initial=0.0))
    ptol = 1e-6
    eq_b = vec.lb == vec.ub
    eq_g = vec.l == vec.u
    # working set: +1 upper, -1 lower, 0 inactive (equalities are -1 with l = u)
    wb = np.zeros(nb, dtype=int)
    wg = np.zeros(yg.size, dtype=int)
    wb[(yb < -ytol) | ((np.abs(zb - vec.lb) < ptol) & (yb < 0))] = -1
    wb[(yb > ytol) | ((np.abs(zb - vec.ub) < ptol) & (yb > 0))] = 1
    wg[(yg < -ytol) | ((np.abs(Cz - vec.l) < ptol) & (yg < 0))] = -1
    wg[(yg > ytol) | ((np.abs(Cz - vec.u) < ptol) & (yg > 0))] = 1
    wb[eq_b] = -1
    wg[eq_g] = -1
    sparse = sp.issparse(data.P)
    if sparse:
        Pf = data.P + sp.triu(data.P, 1).T
        Ib = sp.eye(nb, n, format="csr")
        Cr = sp.csr_matrix(data.C)
    else:
        Ib = np.eye(nb, n)
    scale = 1.0 + np.max(np.abs(y), initial=0.0)
    for _ in range(max_repairs):
        rb = np.flatnonzero(wb)
        rg = np.flatnonzero(wg)
        bb = np.where(wb[rb] < 0, vec.lb[rb], vec.ub[rb])
        bg = np.where(wg[rg] < 0, vec.l[rg], vec.u[rg])
        if not (np.all(np.isfinite(bb)) and np.all(np.isfinite(bg))):
            return None
        rhs = np.concatenate([-vec.q, bb, bg])
        try:
            if sparse:
                Ca = sp.vstack([Ib[rb], Cr[rg]], format="csc")
                K = sp.bmat([[Pf, Ca.T], [Ca, None]], format="csc")
                sol = spla.splu(K).solve(rhs)
            else:
                Ca = np.vstack([Ib[rb], data.C[rg]])
                na = Ca.shape[0]
                K = np.block([[data.P, Ca.T], [Ca, np.zeros((na, na))]])
                # numpy, not scipy.linalg.solve: the latter leaks ~700 B on every
                # LinAlgError (scipy 1.17.1), and singular working sets are routine here
                sol = np.linalg.solve(K, rhs)
        except (RuntimeError, np.linalg.LinAlgError, sla.LinAlgError, ValueError):
            return None
        if not np.all(np.isfinite(sol)):
            return None
        z_new = sol[:n]
        lam = sol[n:]
        y_new = np.zeros_like(y)
        y_new[rb] = lam[: rb.size]
        y_new[nb + rg] = lam[rb.size :]
        # primal violations of rows outside the working set
        zbn = z_new[:nb]
        Czn = data.C @ z_new
        pscale = 1e-9 * (1.0 + np.max(np.abs(z_new), initial=0.0))
        viol = np.concatenate([
            np.where(wb == 0, np.maximum(vec.lb - zbn, zbn - vec.ub), 0.0),
            np.where(wg == 0, np.maximum(vec.l - Czn, Czn - vec.u), 0.0),
        ])
        # wrong-signed multipliers in the working set (equalities are free)
        sgn = np.concatenate([np.where(eq_b, 0, wb), np.where(eq_g, 0, wg)])
        wrong = np.where(sgn != 0, -sgn * y_new, 0.0)
        worst_v = int(np.argmax(viol)) if viol.size else 0
        worst_d = int(np.argmax(wrong)) if wrong.size else 0
        if viol.size and viol[worst_v] > pscale:
            zz = np.concatenate([zbn, Czn])
            lo = np.concatenate([vec.lb, vec.l])
            side = -1 if zz[worst_v] < lo[worst_v] else 1
            if worst_v < nb:
                wb[worst_v] = side
            else:
                wg[worst_v - nb] = side
            continue
        if wrong.size and wrong[worst_d] > 1e-9 * scale:
            if worst_d < nb:
                wb[worst_d] = 0
            else:
                wg[worst_d - nb] = 0
            continue
        return z_new, y_new
    return None


def _kkt_check(data, vec, builder, z, y, tol):
    """Return ``(residual, n_weakly_active, ½zᵀPz + qᵀz)``.

    The residual is the max of stationarity ``‖Pz + q + [I 0]ᵀy_b + Cᵀy_g‖∞``, primal
    infeasibility and complementarity/dual-sign violation (``y < 0`` only at an active lower
    bound, ``y > 0`` only at an active upper bound), each scaled by the data magnitude.
    A constraint is weakly active when it is at its bound (within ``1e3·tol``) with a
    multiplier below ``1e3·tol`` (relative); equality rows never are.
    """
    if not sp.issparse(data.P):
        return kkt_dense(data.P, data.C, vec.q, vec.lo_all, vec.hi_all, vec.eq_all, z, y,
                         builder.n_bounded, tol)
    ex = data.extra
    if "P_csr" not in ex:  # full symmetric P and C in CSR, built once per θ
        ex["P_csr"] = sp.csr_matrix(data.P + sp.triu(data.P, 1).T)
        ex["C_csr"] = sp.csr_matrix(data.C)
        ex["CT_csr"] = sp.csr_matrix(data.C.T)
    return kkt_dense_numpy(ex["P_csr"], _CT(ex), vec.q, vec.lo_all, vec.hi_all, vec.eq_all,
                           z, y, builder.n_bounded, tol)


class _CT:
    """``C`` with a cached transpose, for the sparse KKT check (``C @ z`` and ``C.T @ y``)."""

    __slots__ = ("C", "T")

    def __init__(self, ex: dict) -> None:
        self.C = ex["C_csr"]
        self.T = ex["CT_csr"]

    def __matmul__(self, z):
        return self.C @ z

    @property
    def shape(self):
        return self.C.shape


#: above this many variables the LICQ test uses a sparse LU instead of a dense SVD
_LICQ_DENSE_MAX = 300


def _licq(data, vec, builder, z, tol) -> bool:
    """Whether the constraints at their bounds are linearly independent (rank test)."""
    nb, n = builder.n_bounded, builder.n
    Cz = data.C @ z
    zz = np.concatenate((z[:nb], Cz))
    ptol = 1e3 * tol * (1.0 + np.abs(zz))
    at = (np.abs(zz - vec.lo_all) <= ptol) | (np.abs(vec.hi_all - zz) <= ptol) | vec.eq_all
    if not at.any():
        return True
    if n <= _LICQ_DENSE_MAX:  # small: a dense rank test
        Cd = data.C.toarray() if sp.issparse(data.C) else np.asarray(data.C)
        J = np.vstack([np.eye(nb, n), Cd])[at]
        return bool(np.linalg.matrix_rank(J) == J.shape[0])
    # large: full row rank of the sparse J ⇔ J Jᵀ nonsingular (sparse LU detects it)
    J = sp.vstack([sp.eye(nb, n, format="csr"), sp.csr_matrix(data.C)], format="csr")[at]
    try:
        lu = spla.splu(sp.csc_matrix(J @ J.T))
    except RuntimeError:  # "matrix is exactly singular"
        return False
    d = np.abs(lu.U.diagonal())
    return bool(d.min() > 1e-12 * max(1.0, d.max()))
