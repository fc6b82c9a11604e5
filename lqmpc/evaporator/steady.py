r"""The economic optimal steady state of the evaporator and the initial θ of its ENMPC.

:func:`optimal_steady_state` solves ``min L(x, u) s.t. F(x, u) = x`` with the hard bounds
and returns the multipliers (:class:`SteadyState`); :func:`initial_theta` builds the
economic-based initial tuning around it (:func:`lqmpc.nmpc.economic_tuning`).

The penalty weight w = 1
------------------------
The paper fixes ``w = 1`` for the ℓ1 relaxation of the state bounds, in the plant cost and in
the ENMPC. At the optimal steady state the multiplier of ``X2 ≥ 25`` is ``μ ≈ 60.3``
(:attr:`SteadyState.mu_lb`), so with ``w = 1`` the relaxation is far from exact: the optimal
steady state of the *relaxed* economic problem is ``X2 ≈ 13.4`` at ``u = (100, 100)`` with
``L ≈ 4998`` (versus 6210 with the bound enforced). A scheme or a plant cost with ``w = 1``
therefore trades product quality for cost; keep this in mind when reading closed-loop results.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.validation import as_vector, check_gamma
from ..exceptions import SolverError
from ..nmpc import TuningResult, economic_tuning
from .model import U_LB, U_UB, X_LB, X_UB, Evaporator

__all__ = ["SteadyState", "optimal_steady_state", "initial_theta"]

Array = NDArray[Any]


class SteadyState(NamedTuple):
    """Economic optimal steady state of the discrete model and its multipliers.

    The point solves ``min L(x, u)`` subject to ``F(x, u) = x`` and the hard bounds (for
    ``gamma = 1``; for ``gamma < 1`` it is the stationary point of the discounted problem,
    see :func:`optimal_steady_state`). With ``w = (x, u)`` the multipliers satisfy

    ``∇L + [F_xᵀ − I/γ; F_uᵀ] ν − μ_lb + μ_ub = 0``,  ``μ_lb, μ_ub ≥ 0``,

    where ``μ_lb``/``μ_ub`` (length ``nx + nu``) belong to the lower/upper bounds of ``w``.

    Attributes
    ----------
    x, u : ndarray
        Steady state and input.
    cost : float
        ``L(x, u)``.
    nu : ndarray, shape (nx,)
        Multiplier of ``F(x, u) − x = 0`` (the paper's χ at a stationary trajectory).
    mu_lb, mu_ub : ndarray, shape (nx + nu,)
        Bound multipliers.
    active_lb, active_ub : ndarray of bool
        Bounds treated as active.
    gamma : float
        Discount the stationarity condition was written for.
    kkt_residual : float
        Max-norm of the stationarity and feasibility residuals.
    """

    x: Array
    u: Array
    cost: float
    nu: Array
    mu_lb: Array
    mu_ub: Array
    active_lb: Array
    active_ub: Array
    gamma: float
    kkt_residual: float


def optimal_steady_state(
    model: Evaporator | None = None,
    *,
    gamma: float = 1.0,
    x_lb: ArrayLike = X_LB,
    x_ub: ArrayLike = X_UB,
    u_lb: ArrayLike = U_LB,
    u_ub: ArrayLike = U_UB,
    d: ArrayLike | None = None,
    guess: ArrayLike | None = None,
    active_tol: float = 1e-6,
) -> SteadyState:
    r"""Economic optimal steady state: ``min L(x, u)`` subject to ``F(x, u) = x``, hard bounds.

    Solved in two stages: SLSQP (scipy) with exact gradients identifies the point and the
    active bounds; Newton's method (``scipy.optimize.root``) on the KKT equations restricted
    to that active set then yields the point and the multipliers to rounding accuracy.

    For ``gamma < 1`` the stationarity condition is the one of a stationary trajectory of
    the discounted infinite-horizon problem ``min Σ γᵏ L(x_k, u_k)``,
    ``∇L + [F_xᵀ − I/γ; F_uᵀ] ν + ∇hᵀμ = 0`` (λ_{k+1} = γᵏ ν), which is the KKT condition of
    the steady-state problem for ``gamma = 1``; the active set of the ``gamma = 1`` problem
    is kept. This is the point around which the discounted economic MPC is locally
    equivalent to a tracking MPC (:func:`lqmpc.nmpc.economic_tuning`).

    Parameters
    ----------
    model : Evaporator, optional
        The control model (default: nominal).
    gamma : float
        Discount in ``(0, 1]``.
    x_lb, x_ub, u_lb, u_ub : array_like
        Hard bounds (default: the paper's).
    d : array_like, optional
        Disturbance (default: the model's nominal one).
    guess : array_like, shape (4,), optional
        Initial ``(X2, P2, P100, F200)`` for SLSQP.
    active_tol : float
        A bound is active when SLSQP's solution is within this (relative) distance of it.

    Returns
    -------
    SteadyState

    Raises
    ------
    SolverError
        SLSQP or the Newton refinement fails, or a multiplier has the wrong sign.

    Examples
    --------
    >>> ss = optimal_steady_state()
    >>> [round(float(v), 3) for v in (*ss.x, *ss.u)]
    [25.0, 49.743, 191.713, 215.888]
    """
    from scipy.optimize import minimize, root

    m = Evaporator() if model is None else model
    g = check_gamma(gamma)
    lo = np.concatenate([as_vector(x_lb, "x_lb", 2), as_vector(u_lb, "u_lb", 2)])
    hi = np.concatenate([as_vector(x_ub, "x_ub", 2), as_vector(u_ub, "u_ub", 2)])
    dd = None if d is None else as_vector(d, "d", 4)
    w0 = np.array([30.0, 50.0, 200.0, 200.0]) if guess is None else as_vector(guess, "guess", 4)

    def grad(w):
        return m.economic_gradient(w[:2], w[2:], dd)

    c_scale = 1.0 / max(1.0, abs(float(m.economic_cost(w0[:2], w0[2:], dd))))

    def cost_scaled(w):
        return c_scale * float(m.economic_cost(w[:2], w[2:], dd))

    def grad_scaled(w):
        return c_scale * grad(w)

    def cons(w):
        return m.step(w[:2], w[2:], dd) - w[:2]

    def cons_jac(w):
        _, A, B = m.linearize(w[:2], w[2:], dd)
        return np.hstack([A - np.eye(2), B])

    res = minimize(
        cost_scaled, w0, jac=grad_scaled, method="SLSQP", bounds=list(zip(lo, hi, strict=True)),
        constraints=[{"type": "eq", "fun": cons, "jac": cons_jac}],
        options={"ftol": 1e-12, "maxiter": 500},
    )
    if not res.success:
        raise SolverError(f"SLSQP failed on the steady-state problem: {res.message}")
    w = np.clip(res.x, lo, hi)
    scale = 1.0 + np.abs(w)
    act_lo = np.abs(w - lo) <= active_tol * scale
    act_hi = np.abs(w - hi) <= active_tol * scale
    ia = np.flatnonzero(act_lo | act_hi)
    bound_val = np.where(act_lo, lo, hi)[ia]
    sign = np.where(act_lo, -1.0, 1.0)[ia]  # ∇h of w_i ≥ lo is −e_i, of w_i ≤ hi is +e_i
    na = ia.size

    def kkt(v):
        ww, nu, mu = v[:4], v[4:6], v[6:]
        _, A, B = m.linearize(ww[:2], ww[2:], dd)
        G = np.hstack([A - np.eye(2) / g, B])
        stat = grad(ww) + G.T @ nu
        stat[ia] += sign * mu
        feas = m.step(ww[:2], ww[2:], dd) - ww[:2]
        return np.concatenate([stat, feas, ww[ia] - bound_val])

    # initial multipliers: least squares on the stationarity condition at SLSQP's point
    _, A, B = m.linearize(w[:2], w[2:], dd)
    G = np.hstack([A - np.eye(2) / g, B])
    Mx = np.hstack([G.T, np.zeros((4, na))])
    for c, i in enumerate(ia):
        Mx[i, 2 + c] = sign[c]
    mult0 = np.linalg.lstsq(Mx, -grad(w), rcond=None)[0]
    sol = root(kkt, np.concatenate([w, mult0]), method="hybr", options={"xtol": 1e-14})
    v = sol.x
    resid = float(np.max(np.abs(kkt(v))))
    if not np.isfinite(resid) or resid > 1e-7 * (1.0 + np.max(np.abs(grad(v[:4])))):
        raise SolverError(f"Newton refinement of the steady state failed: residual {resid:.3g}")
    ww, nu, mu = v[:4], v[4:6], v[6:]
    if np.any(mu < -1e-9 * (1.0 + np.abs(mu).max(initial=0.0))):
        raise SolverError(
            "a bound multiplier of the steady state is negative "
            f"({mu}); the active set of the gamma = 1 problem does not carry over"
        )
    mu_lb = np.zeros(4)
    mu_ub = np.zeros(4)
    mu_lb[ia[sign < 0]] = mu[sign < 0]
    mu_ub[ia[sign > 0]] = mu[sign > 0]
    x, u = ww[:2].copy(), ww[2:].copy()
    return SteadyState(
        x=x, u=u, cost=float(m.economic_cost(x, u, dd)), nu=nu.copy(), mu_lb=mu_lb,
        mu_ub=mu_ub, active_lb=act_lo, active_ub=act_hi, gamma=g, kkt_residual=resid,
    )


def initial_theta(
    model: Evaporator | None = None,
    *,
    gamma: float = 1.0,
    x_l: ArrayLike = X_LB,
    x_u: ArrayLike = X_UB,
    **options: Any,
) -> TuningResult:
    """Economic-based initial tuning of the evaporator's ENMPC (paper, after Zanon et al. 2016).

    Computes the (discounted) economic optimal steady state (:func:`optimal_steady_state`,
    same ``gamma``) and calls :func:`lqmpc.nmpc.economic_tuning` with the exact gradient
    and Hessian of the economic cost there; ``c_f = 0`` and the nominal bounds.

    Parameters
    ----------
    model : Evaporator, optional
        Control model (default nominal).
    gamma : float
        Discount of the ENMPC.
    x_l, x_u : array_like
        Initial state bounds (default the paper's).
    **options
        Passed to :func:`lqmpc.nmpc.economic_tuning` (``margin``, ``bound``, ``solver``).

    Returns
    -------
    lqmpc.nmpc.TuningResult
        ``.theta`` is the initial θ.
    """
    m = Evaporator() if model is None else model
    ss = optimal_steady_state(m, gamma=gamma)
    return economic_tuning(
        m, ss, cost_gradient=m.economic_gradient(ss.x, ss.u),
        cost_hessian=m.economic_hessian(ss.x, ss.u), gamma=gamma, x_l=x_l, x_u=x_u, **options,
    )
