r"""Economic NMPC as the function approximator: :class:`NonlinearMPC`, the public scheme.

:class:`NonlinearMPC` is the ENMPC scheme of section "Evaporation Process"
(``eq:param_nmpc:valuefunction`` with a nonlinear model)

.. math::

    V_θ(s) = \min_{x,u,σ}\; λ_θ(x_0)
        + \sum_{k=0}^{N-1} γ^k \big(l_θ(x_k,u_k) + w^\top σ_k\big)
        + γ^N \big(V^f_θ(x_N) + w_f^\top σ_N\big)

subject to ``x_{k+1} = f(x_k, u_k) + c_f``, ``x_0 = s``, ``u_lb ≤ u_k ≤ u_ub`` (hard) and
``x_l − σ_k ≤ x_k ≤ x_u + σ_k``, ``σ_k ≥ 0`` (``eq:Const:Relaxation``), where
``λ_θ, V^f_θ, l_θ`` are full quadratics ``½ vᵀH v + hᵀv + c`` (``v = x`` or ``v = [x; u]``) and
θ is :class:`~lqmpc.nmpc.theta.NMPCTheta`. ``Qθ(s, a)`` adds ``u_0 = a``
(``eq:Input:Embedding``) and ``πθ(s) = u_0⋆`` (``eq:ENMPC:Policy``). It implements the
:class:`lqmpc.core.scheme.Scheme` protocol.

The scheme is assembled from one module per concept: the QP layout
(:mod:`~lqmpc.nmpc.layout`), the SQP subproblem (:mod:`~lqmpc.nmpc.qp`), the SQP iteration
(:mod:`~lqmpc.nmpc.sqp`) and the sensitivities (:mod:`~lqmpc.nmpc.sensitivity`); this module
holds the options, the warm starts and the public API.

Warm starts
-----------
Across time steps the previous primal-dual solution is shifted by one stage. The scheme
keeps one warm start per kind of solve (Vθ and Qθ, each with its own OSQP workspaces), so
that one scheme used for both kinds gives the same numbers, bit for bit, as one scheme per
kind. A warm-started solve that fails is retried once from a cold guess before the failure
is reported.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.scheme import SchemeMixin, check_theta_kind
from ..core.validation import as_matrix, as_scalar, as_vector, check_choice, check_gamma
from ..exceptions import MissingDependencyError, ParameterError
from .layout import SparseNLPQP
from .model import DiscreteModel
from .qp import HESSIANS, OSQP_DEFAULTS, QP_METHODS, QPSubproblemMixin
from .sensitivity import SensitivityMixin
from .solution import Guess, NMPCSolution, WarmStart
from .sqp import SQPMixin
from .theta import NMPCTheta

__all__ = ["NonlinearMPC"]

Array = NDArray[np.float64]

KINDS = ("V", "Q")


class NonlinearMPC(SchemeMixin, SensitivityMixin, SQPMixin, QPSubproblemMixin):
    """Parametric ENMPC scheme Vθ, Qθ, πθ for a nonlinear model, solved by SQP with OSQP.

    Parameters
    ----------
    model : DiscreteModel
        Nominal discrete-time model ``f`` (e.g. :class:`lqmpc.evaporator.Evaporator`).
    horizon : int
        Prediction horizon ``N ≥ 1``.
    gamma : float
        Discount in ``(0, 1]``.
    u_lb, u_ub : array_like
        Hard input bounds (finite).
    w : float or array_like
        ℓ1 slack weight of the stage state bounds (the paper's ``w = 1``).
    w_f : float or array_like, optional
        Terminal slack weight (default ``w``).
    hessian : {"exact", "gauss-newton"}
        Lagrangian Hessian of the QPs (see :mod:`lqmpc.nmpc.qp`).
    tol : float
        KKT tolerance of the SQP (scaled; see :attr:`NMPCSolution.kkt_residual`).
    max_iter : int
        SQP iteration limit.
    u_guess : array_like, optional
        Input of the cold-start guess (default: the midpoint of the input bounds); the
        states of the cold guess are simulated from ``s`` with it.
    osqp_options : dict, optional
        OSQP settings overriding the defaults (``eps_abs = eps_rel = 1e-9``, polishing) of the
        tight OSQP solve.
    qp_method : {"active-set", "osqp"}
        How each SQP subproblem is solved. ``"osqp"``: OSQP with ``osqp_options``, its
        solution refined on its active set. ``"active-set"`` (default, same results, several
        times faster): primal-dual active-set iterations on the equality-constrained QP,
        started from the active set of the current SQP iterate (the warm start of the
        previous time step); if they do not certify an optimum within
        ``active_set_iter`` solves, a loose OSQP solve (tolerance 1e-6) supplies the active
        set, and only if that fails too the tight OSQP solve of ``"osqp"`` is used. Every
        accepted QP solution is an exact KKT point of the QP on its active set, primal and
        dual feasible; the SQP's own convergence test is unchanged.
    active_set_iter : int
        Most equality-constrained solves per active-set attempt.

    Attributes
    ----------
    nx, nu : int
        State and input dimensions (the model's).
    gamma : float
        Discount.
    u_lb, u_ub : ndarray
        Hard input bounds.
    theta_type : type
        :class:`~lqmpc.nmpc.theta.NMPCTheta`.
    qp : SparseNLPQP
        The fixed layout of the SQP subproblems.
    qp_paths : dict of str to int
        How the SQP subproblems of this scheme were solved so far: ``"active_set"`` (from
        the SQP iterate's active set), ``"screen"`` (from the loose OSQP solve's active
        set), ``"osqp"`` (the tight OSQP solve, refined or not) and ``"failed"``. A
        diagnostic summed over both kinds; the counts are never reset by the scheme.

    Examples
    --------
    >>> from lqmpc.evaporator import Evaporator, initial_theta
    >>> tune = initial_theta(gamma=0.99)
    >>> mpc = NonlinearMPC(Evaporator(), 10, gamma=0.99, u_lb=[100, 100], u_ub=[400, 400])
    >>> sol = mpc.value([25.0, 49.7], tune.theta)
    >>> sol.success, sol.status
    (True, 'optimal')
    >>> sol.n_weakly_active, sol.licq  # s on the bound X2 = 25 of θ: Vθ has a kink there
    (1, False)
    >>> g = mpc.grad_theta(mpc.value([26.0, 49.7], tune.theta))  # ∇θVθ, an NMPCTheta
    >>> g.flatten().shape == (tune.theta.n_learnable,)
    True
    """

    theta_type: ClassVar[type] = NMPCTheta

    def __init__(
        self,
        model: DiscreteModel,
        horizon: int,
        *,
        gamma: float = 1.0,
        u_lb: ArrayLike,
        u_ub: ArrayLike,
        w: ArrayLike | float = 1.0,
        w_f: ArrayLike | float | None = None,
        hessian: str = "exact",
        tol: float = 1e-9,
        max_iter: int = 50,
        u_guess: ArrayLike | None = None,
        osqp_options: dict | None = None,
        qp_method: str = "active-set",
        active_set_iter: int = 8,
    ) -> None:
        self._osqp = _import_osqp()
        for name in ("nx", "nu"):
            if not hasattr(model, name):
                raise ParameterError(f"model must have an attribute {name!r} (DiscreteModel)")
        self.model = model
        self.nx, self.nu = int(model.nx), int(model.nu)
        if int(horizon) != horizon or horizon < 1:
            raise ParameterError(f"horizon must be a positive integer; got {horizon!r}")
        self.horizon = N = int(horizon)
        self.gamma = check_gamma(gamma)
        self.u_lb = as_vector(u_lb, "u_lb", self.nu, context=f"(nu={self.nu})")
        self.u_ub = as_vector(u_ub, "u_ub", self.nu, context=f"(nu={self.nu})")
        if np.any(self.u_lb > self.u_ub):
            raise ParameterError("u_lb must be ≤ u_ub elementwise")
        self.w = self._weight(w, "w")
        self.w_f = self.w.copy() if w_f is None else self._weight(w_f, "w_f")
        self.hessian = check_choice(hessian, "hessian", HESSIANS)
        self.tol = as_scalar(tol, "tol")
        if self.tol <= 0:
            raise ParameterError(f"tol must be positive; got {self.tol}")
        if int(max_iter) != max_iter or max_iter < 1:
            raise ParameterError(f"max_iter must be a positive integer; got {max_iter!r}")
        self.max_iter = int(max_iter)
        ug = 0.5 * (self.u_lb + self.u_ub) if u_guess is None else u_guess
        self.u_guess = np.clip(as_vector(ug, "u_guess", self.nu), self.u_lb, self.u_ub)
        self.osqp_settings = dict(OSQP_DEFAULTS)
        if osqp_options:
            self.osqp_settings.update(osqp_options)
        self.qp_method = check_choice(qp_method, "qp_method", QP_METHODS)
        if int(active_set_iter) != active_set_iter or active_set_iter < 1:
            raise ParameterError(
                f"active_set_iter must be a positive integer; got {active_set_iter!r}")
        self.active_set_iter = int(active_set_iter)
        self.qp = SparseNLPQP(self.nx, self.nu, N)
        self.gpow = self.gamma ** np.arange(N + 1)
        wk = np.tile(self.w, (N + 1, 1)) * self.gpow[:, None]
        wk[N] = self.gpow[N] * self.w_f
        self._wk = wk  # discounted slack weights per stage (N+1, nx)
        self._init_workspace()
        self._warm = {kind: WarmStart() for kind in KINDS}
        self.qp_paths = {"active_set": 0, "screen": 0, "osqp": 0, "failed": 0}

    def _weight(self, v: ArrayLike | float, name: str) -> Array:
        arr = np.asarray(v, dtype=float)
        if arr.ndim == 0:
            arr = np.full(self.nx, float(arr))
        arr = as_vector(arr, name, self.nx, context=f"(nx={self.nx})")
        if np.any(arr < 0):
            raise ParameterError(f"{name} must be ≥ 0")
        return arr

    # ------------------------------------------------------------------ copies
    def __getstate__(self) -> dict[str, Any]:
        """State without the OSQP module and workspaces (they cannot be copied).

        A copy (:meth:`clone`, ``copy.deepcopy``, pickling) has the same options and fresh
        warm starts, workspaces and ``qp_paths``.
        """
        state = dict(self.__dict__)
        state.pop("_osqp")
        state["_warm"] = {kind: WarmStart() for kind in KINDS}
        state["_theta_cache"] = None
        state["qp_paths"] = dict.fromkeys(self.qp_paths, 0)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._osqp = _import_osqp()

    # ------------------------------------------------------------------ θ helpers
    def default_theta(self, **fields: ArrayLike) -> NMPCTheta:
        """Return an :class:`NMPCTheta` for this scheme (zeros except the given fields)."""
        return NMPCTheta.create(self.nx, self.nu, **fields)

    def _check_theta(self, theta: NMPCTheta) -> NMPCTheta:
        check_theta_kind(theta, NMPCTheta, "an NMPCTheta", self.nx, self.nu)
        return theta

    # ------------------------------------------------------------------ evaluation
    def objective(
        self, s: ArrayLike, theta: NMPCTheta, x: ArrayLike, u: ArrayLike,
        sigma: ArrayLike | None = None,
    ) -> float:
        """Cost ``eq:param_nmpc:cost`` of a trajectory (``x[0]`` is replaced by ``s``).

        ``sigma`` (shape ``(N+1, nx)``) defaults to the smallest feasible slacks
        ``max(0, x_l − x, x − x_u)``; ``sigma[0]`` is always the closed-form stage-0 slack.
        """
        s_arr = as_vector(s, "s", self.nx)
        X = np.array(as_matrix(x, "x", (self.horizon + 1, self.nx)))
        X[0] = s_arr
        U = as_matrix(u, "u", (self.horizon, self.nu))
        if sigma is None:
            sig = self._min_slack(theta, X)
        else:
            sig = np.array(as_matrix(sigma, "sigma", (self.horizon + 1, self.nx)))
            sig[0] = self._min_slack(theta, X[:1])[0]
        return self._objective(s_arr, theta, X, U, sig)

    # ------------------------------------------------------------------ public API
    def value(
        self, s: ArrayLike, theta: NMPCTheta, *, warm: bool = True,
        guess: NMPCSolution | None = None,
    ) -> NMPCSolution:
        """Solve Vθ(s) (``eq:param_nmpc:valuefunction``).

        Parameters
        ----------
        s : array_like
            Current state.
        theta : NMPCTheta
            Parameters.
        warm : bool
            Start from the previous Vθ solve of this scheme, shifted by one stage when ``s``
            is closer to its predicted ``x_1`` than to its ``x_0`` (the next time step), and
            retry once from a cold guess if that fails. ``False`` always starts cold.
        guess : NMPCSolution, optional
            Start from this solution (unshifted) instead (also retried cold on failure).
        """
        return self._solve("V", s, None, theta, warm, guess)

    def action_value(
        self, s: ArrayLike, a: ArrayLike, theta: NMPCTheta, *, warm: bool = True,
        guess: NMPCSolution | None = None,
    ) -> NMPCSolution:
        """Solve Qθ(s, a) (``eq:param_nmpc`` with ``u_0 = a``); see :meth:`value`.

        The warm start is the previous Qθ solve of this scheme. An ``a`` outside the hard
        input bounds gives ``status="infeasible"``.
        """
        a_arr = as_vector(a, "a", self.nu, context=f"(nu={self.nu})")
        return self._solve("Q", s, a_arr, theta, warm, guess)

    def reset_warm_start(self) -> None:
        """Forget the stored warm starts of both kinds (the next solves start cold)."""
        for ws in self._warm.values():
            ws.last = None

    # ------------------------------------------------------------------ guesses
    def _cold_guess(self, s: Array, a: Array | None) -> Guess:
        N = self.horizon
        U = np.tile(self.u_guess, (N, 1))
        if a is not None:
            U[0] = a
        X = np.empty((N + 1, self.nx))
        X[0] = s
        for k in range(N):
            X[k + 1] = self.model.step(X[k], U[k])
        if not np.all(np.isfinite(X)):
            X[1:] = s
        return Guess(X, U, np.zeros(self.qp.m))

    def _shift(self, g: Guess) -> Guess:
        qp, N, nx, nu = self.qp, self.horizon, self.nx, self.nu
        X = np.vstack([g.x[1:], g.x[-1:]])
        U = np.vstack([g.u[1:], g.u[-1:]])
        xN = self.model.step(g.x[N], g.u[N - 1])
        if np.all(np.isfinite(xN)):
            X[N] = xN
        y = g.y.copy()
        gi = 1.0 / self.gamma

        def shift_block(start: int, width: int) -> None:
            blk = g.y[start : start + N * width].reshape(N, width)
            y[start : start + N * width] = (gi * np.vstack([blk[1:], blk[-1:]])).ravel()

        shift_block(0, nu)
        shift_block(qp.n_u, nx)
        for r0 in (qp.r_dyn, qp.r_lo, qp.r_up):
            shift_block(r0, nx)
        return Guess(X, U, y)

    def _initial(self, s: Array, a: Array | None, warm: bool, guess: NMPCSolution | None,
                 ws: WarmStart) -> tuple[Guess, str]:
        if guess is not None:
            if not isinstance(guess, NMPCSolution) or guess.x.shape != (self.horizon + 1, self.nx):
                raise ParameterError("guess must be an NMPCSolution of this scheme")
            y = np.zeros(self.qp.m) if guess._y is None else guess._y
            g, how = Guess(guess.x.copy(), guess.u.copy(), y.copy()), "guess"
        elif warm and ws.last is not None:
            last = ws.last
            d0 = np.linalg.norm(s - last.x[0])
            d1 = np.linalg.norm(s - last.x[1])
            if d1 < d0:
                g, how = self._shift(last), "shifted"
            else:
                g, how = Guess(last.x.copy(), last.u.copy(), last.y.copy()), "previous"
        else:
            return self._cold_guess(s, a), "cold"
        U = np.clip(g.u, self.u_lb, self.u_ub)
        if a is not None:
            U[0] = a
        X = g.x.copy()
        X[0] = s
        return Guess(X, U, g.y), how

    # ------------------------------------------------------------------ solve
    def _solve(self, kind: str, s: ArrayLike, a: Array | None, theta: NMPCTheta, warm: bool,
               guess: NMPCSolution | None) -> NMPCSolution:
        """Validate, solve from the kind's warm start (or ``guess``), retry cold on failure."""
        t0 = time.perf_counter()
        s_arr = as_vector(s, "s", self.nx, context=f"(nx={self.nx})")
        theta = self._check_theta(theta)
        if a is not None and (np.any(a < self.u_lb - 1e-12) or np.any(a > self.u_ub + 1e-12)):
            return self._failed(kind, s_arr, a, theta, "infeasible", t0,
                                "a lies outside the hard input bounds")
        ws = self._warm[kind]
        init, how = self._initial(s_arr, a, warm, guess, ws)
        sol = self._sqp(kind, s_arr, a, theta, init, t0, ws)
        if not sol.success and how != "cold":
            # a warm start can mislead the SQP; retry once from scratch before failing
            retry = self._sqp(kind, s_arr, a, theta, self._cold_guess(s_arr, a), t0, ws)
            if retry.success:
                sol = retry
        return sol

    def _failed(self, kind: str, s: Array, a: Array | None, theta: NMPCTheta, status: str,
                t0: float, message: str) -> NMPCSolution:
        N, nx, nu = self.horizon, self.nx, self.nu
        z = np.zeros
        return NMPCSolution(
            kind, s, a, theta, float("nan"), np.full(nu, np.nan), status, False, 0,
            time.perf_counter() - t0, float("inf"), 0, False, message,
            x=np.vstack([s, np.full((N, nx), np.nan)]), u=np.full((N, nu), np.nan),
            sigma=z((N + 1, nx)), chi=z((N, nx)), mu_lb=z((N + 1, nx)), mu_ub=z((N + 1, nx)),
            nu_lb=z((N, nu)), nu_ub=z((N, nu)), zeta=z(nu), mu_sigma=z((N + 1, nx)),
            qp_iterations=0,
        )


def _import_osqp() -> Any:
    try:
        import osqp
    except ImportError as exc:  # pragma: no cover
        raise MissingDependencyError("NonlinearMPC needs `pip install osqp`") from exc
    return osqp
