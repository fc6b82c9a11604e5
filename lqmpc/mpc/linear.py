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
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.scheme import SchemeMixin, check_differentiable
from ..core.validation import as_scalar, as_vector, is_finite_vector
from ..exceptions import DifferentiationError, DimensionError, OptionError, ParameterError
from ..kernels.grad import grad_condensed as _grad_condensed
from ..solvers import make_backend, resolve_solver
from .condensed import CondensedBuilder
from .kkt import kkt_check, refine
from .kkt import licq as licq_holds
from .qp import Structured
from .sensitivity import kkt_sensitivity, sensitivity_map, to_sparse_pd
from .solution import MPCSolution
from .sparse import SparseBuilder
from .spec import MPCSpec, make_spec
from .theta import THETA_FIELDS, Theta, theta_shapes

__all__ = ["LinearMPC"]

Array = NDArray[np.float64]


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


class LinearMPC(SchemeMixin):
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
    ) -> None:
        spec = make_spec(
            nx, nu, horizon, gamma=gamma, u_lb=u_lb, u_ub=u_ub, x_lb=x_lb, x_ub=x_ub, w=w,
            w_f=w_f, w2=w2, w2_f=w2_f, constrain_x0=constrain_x0,
            constrain_stages=constrain_stages, constrain_terminal=constrain_terminal,
            discount_f=discount_f, discount_slack=discount_slack, form=form,
            prestabilize=prestabilize,
        )
        self._set_spec(spec)
        self.tol = as_scalar(tol, "tol")
        if not self.tol > 0:
            raise ParameterError(f"tol must be > 0; got {self.tol!r}")
        self.refine = bool(refine)
        solver = resolve_solver(solver, spec.form)
        self.solver = solver
        if solver_options is not None and not isinstance(solver_options, dict):
            raise OptionError(
                f"solver_options must be a dict; got {type(solver_options).__name__}")
        self.solver_options = dict(solver_options or {})
        self.builder = (CondensedBuilder(spec) if spec.form == "condensed"
                        else SparseBuilder(spec))
        self._sparse_ref: SparseBuilder | None = None
        self._backends: dict[str, Any] = {}
        self._cache = _Cache()
        self._sens_map: dict | None = None
        self._warned_cond = False
        self._no_gain = np.zeros((0, self.nx))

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
        state["_sens_map"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._no_gain = np.zeros((0, self.nx))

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
            licq = licq_holds(data, vec, builder, z, self.tol)
        st0 = builder.stage0(theta, s_arr)
        return _Core(s_arr, theta, data, vec, raw, z, y, res, n_weak + st0[4], quad, licq,
                     res <= self.tol * 100, st0)

    def _solve_once(self, kind: str, s: ArrayLike, a: Array | None, theta: Theta, warm: bool):
        core = self._solve_core(kind, s, a, theta, warm)
        if isinstance(core, MPCSolution):
            return core
        value, recover, u0, aux = self._solution_parts(kind, core)
        if not core.success:
            u0 = np.full(self.nu, np.nan)
            value = float("nan")
        raw = core.raw
        return MPCSolution(
            kind=kind, s=core.s, a=a, theta=core.theta, value=value, u0=u0,
            status="optimal" if core.success else "inaccurate", success=bool(core.success),
            iterations=raw.iterations, solve_time=raw.solve_time,
            kkt_residual=float(core.res), n_weakly_active=core.n_weak, licq=bool(core.licq),
            message=raw.message, _pd=recover, backend=self._backend_name(), form=self.form,
            _z=core.z, _y=core.y, _aux=aux,
        )

    def _solution_parts(self, kind: str, core: _Core) -> tuple[float, Any, Array, Any]:
        """``(value, recover, u0, aux)`` of a verified solve (the tree overrides it).

        ``recover()`` builds the structured primal-dual solution on first access; ``aux`` is
        what the compiled gradient needs (None: use the structured solution).
        """
        s_arr, theta, data, z, y = core.s, core.theta, core.data, core.z, core.y
        sigma0, mu_lb0, mu_ub0, cost0, _ = core.stage0
        builder = self.builder
        is_q = kind == "Q"

        def recover(z=z, y=y):
            pd = builder.recover(data, theta, s_arr, z, y, is_q)
            pd.sigma[0] = sigma0
            pd.mu_lb[0] = mu_lb0
            pd.mu_ub[0] = mu_ub0
            return pd

        u0 = z[: self.nu].copy()
        K = data.extra.get("K")
        if K is not None:
            u0 -= K @ s_arr
        return core.quad + core.vec.const + cost0, recover, u0, (data, mu_lb0, mu_ub0)

    def _verified_point(self, data, vec, backend, raw, warm: bool):
        """Make the backend's point an exact KKT point: ``(raw, z, y, (residual, n_weak, quad))``.

        Exact active-set points are checked; others (or a failed check) are re-solved on
        their repaired active set; OSQP then falls back to a tight re-solve and finally to
        an exact active-set solve of the same QP. Shared by every scheme (nominal, tree).
        """
        builder = self.builder
        z, y = raw.z, raw.y
        chk = kkt_check(data, vec, builder, z, y, self.tol)
        # an active-set backend's point is exact unless its check says otherwise; other
        # backends' iterates are only close to the active-set point, so always refine
        exact = raw.exact
        if exact and chk[0] > 1e-11 and warm:
            # an active-set solve that is not exact was misled by its warm start (DAQP's
            # proximal iterations after a θ update): a cold solve is cheaper than a repair
            cold = backend.solve(data, vec, False)
            if cold.status == "optimal":
                chk_cold = kkt_check(data, vec, builder, cold.z, cold.y, self.tol)
                if chk_cold[0] < chk[0]:
                    raw, z, y, chk = cold, cold.z, cold.y, chk_cold
        if self.refine and (chk[0] > 1e-11 or not exact):
            # not exact: re-solve the KKT system on the identified (repaired) active set
            refined = refine(data, vec, builder, z, y, self.tol)
            if refined is not None:
                z, y = refined
                chk = kkt_check(data, vec, builder, z, y, self.tol)
            if chk[0] > self.tol and hasattr(backend, "solve_tight"):
                # the active set was not identified: solve to tight tolerances, refine again
                raw = backend.solve_tight(data, vec)
                z, y = raw.z, raw.y
                refined = refine(data, vec, builder, z, y, self.tol)
                if refined is not None:
                    z, y = refined
                chk = kkt_check(data, vec, builder, z, y, self.tol)
                if chk[0] > self.tol and builder.n <= 2000:
                    # last resort: an exact active-set solve of the same QP
                    raw = backend.solve_exact(data, vec)
                    if raw.status == "optimal":
                        z, y = raw.z, raw.y
                        refined = refine(data, vec, builder, z, y, self.tol)
                        if refined is not None:
                            z, y = refined
                        chk = kkt_check(data, vec, builder, z, y, self.tol)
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
            kind=kind, s=s, a=a, theta=theta, value=float("nan"), u0=np.full(nu, np.nan),
            status=status, success=False, iterations=raw.iterations if raw else 0,
            solve_time=raw.solve_time if raw else 0.0, kkt_residual=float("inf"),
            n_weakly_active=0, licq=False, message=message, _pd=pd, backend=self.solver,
            form=self.form,
        )

    def _backend_name(self) -> str:
        return self.solver if self.solver != "qpsolvers" else "qpsolvers:clarabel"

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
        check_differentiable(solution, allow_subgradient, expected=MPCSolution)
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
        return Theta._trusted(th.nx, th.nu, grads, th.learnable, th.masks, check=False)

    @functools.cached_property
    def _field_offsets(self) -> tuple[dict, Array]:
        """θ field shapes and their offsets in the flat vector of every field."""
        shapes = theta_shapes(self.nx, self.nu)
        sizes = [int(np.prod(sh)) if sh else 1 for sh in shapes.values()]
        return shapes, np.cumsum([0, *sizes])

    def _grad_all(self, solution: MPCSolution) -> Array:
        """∇θℒ of every θ field, flattened in canonical order (compiled, condensed form)."""
        data, mu_lb0, mu_ub0 = solution._aux
        b = self.builder
        v = solution.theta.values
        ex = data.extra
        K = ex.get("K")
        offs = self._field_offsets[1]
        out = np.empty(offs[-1])
        nb = b.n_bounded
        _grad_condensed(
            solution.s, solution._z[: b.n_u], ex["Phi"], ex["Gam"], ex["cvec"], ex["M"],
            self._no_gain if K is None else K, solution._y[nb:], b.row_stage,
            b.row_state, b.n_sigma, mu_lb0, mu_ub0, v["H_l"], v["h_l"], v["f"], v["H_Vf"],
            v["h_Vf"], b.gpow, b.disc_f, out,
        )
        return out

    def _grad_compiled(self, solution: MPCSolution) -> Theta:
        """:meth:`grad_theta` for the condensed form in one compiled kernel (same values)."""
        out = self._grad_all(solution)
        out.setflags(write=False)
        shapes, offs = self._field_offsets
        grads = {
            name: out[offs[i] : offs[i + 1]].reshape(shape)
            for i, (name, shape) in enumerate(shapes.items())
        }
        th = solution.theta
        return Theta._trusted(th.nx, th.nu, grads, th.learnable, th.masks, check=False)

    def grad_vector(self, solution: MPCSolution, *, allow_subgradient: bool = False) -> Array:
        """``grad_theta(solution, ...).flatten()`` without building the :class:`Theta`.

        The fast path of the learning agents: the same numbers (and the same refusal to
        differentiate an unverified or non-differentiable solve). Schemes that override
        :meth:`grad_theta` (e.g. the tree) go through it.
        """
        if (_grad_condensed is None or type(self).grad_theta is not LinearMPC.grad_theta
                or type(self.builder) is not CondensedBuilder or solution._aux is None):
            return self.grad_theta(solution, allow_subgradient=allow_subgradient).flatten()
        check_differentiable(solution, allow_subgradient, expected=MPCSolution)
        return self._grad_all(solution)[solution.theta.flat_index()]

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
        check_differentiable(solution, allow_subgradient, expected=MPCSolution)
        return self._sensitivity(solution)[:, : self.nu]

    def _sparse_reference(self) -> SparseBuilder:
        if self.form == "sparse":
            return self.builder  # type: ignore[return-value]
        if self._sparse_ref is None:
            self._sparse_ref = SparseBuilder(self.spec)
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
        data = sb.assemble(th) if self.form != "sparse" else self._data(th)
        vec = sb.vectors(data, sol.s, sol.a)
        z, y = to_sparse_pd(sb, sol.primal_dual, sol.kind == "Q")
        mp = self._sensitivity_map()
        D, offs = mp["D"], mp["offs"]
        col_idx = th.flat_index()
        return kkt_sensitivity(sb, data, vec, z, y, sol.s, D[:, col_idx], offs, self.tol,
                                P_rc=mp["P_rc"], C_rc=mp["C_rc"])
