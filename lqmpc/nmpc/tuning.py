r"""Economic-based initial tuning of the ENMPC (Zanon et al. 2016): :func:`economic_tuning`."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import lqr
from ..core.validation import as_matrix, as_vector, check_gamma
from ..exceptions import (
    InfeasibleError,
    MissingDependencyError,
    OptionError,
    ParameterError,
    SolverError,
)
from .model import DiscreteModel
from .theta import NMPCTheta

__all__ = ["TuningResult", "economic_tuning"]

Array = NDArray[np.float64]


class TuningResult(NamedTuple):
    """Result of :func:`economic_tuning`.

    Attributes
    ----------
    theta : NMPCTheta
        The initial parameters (``c_f = 0``, nominal bounds).
    x_s, u_s : ndarray
        The steady state the tuning is built around.
    W : ndarray, shape (nz, nz)
        ``½ ∇²(L + νᵀf)`` at the steady state (the economic Lagrangian Hessian, cost form
        ``dzᵀ W dz``).
    q : ndarray, shape (nz,)
        Gradient of the rotated economic cost at the steady state, ``= μ_lb − μ_ub``.
    H : ndarray, shape (nz, nz)
        Positive definite tracking Hessian (``H_l``), ``2 (W + dW(dS) + Σ ρ_i e_i e_iᵀ)``.
    P : ndarray, shape (nx, nx)
        Terminal Hessian ``H_Vf``, twice the DARE solution of the tracking cost.
    K : ndarray, shape (nu, nx)
        The LQR gain of the tracking cost (``du = −K dx``).
    dS : ndarray, shape (nx, nx)
        Quadratic storage of the rotation, ``Λ(x) = pᵀdx + dxᵀ dS dx``.
    p : ndarray, shape (nx,)
        Linear storage ``−ν/γ``.
    rho : ndarray
        Weights on the strongly active bounds (one per active bound, in ``active`` order).
    active : tuple of str
        The active bounds, e.g. ``("lb:x[0]",)``.
    min_eig : float
        Smallest eigenvalue of ``H / 2``.
    status : str
        SDP status.
    """

    theta: NMPCTheta
    x_s: Array
    u_s: Array
    W: Array
    q: Array
    H: Array
    P: Array
    K: Array
    dS: Array
    p: Array
    rho: Array
    active: tuple[str, ...]
    min_eig: float
    status: str


def economic_tuning(
    model: DiscreteModel,
    steady: Any,
    *,
    cost_gradient: ArrayLike,
    cost_hessian: ArrayLike,
    gamma: float,
    x_l: ArrayLike,
    x_u: ArrayLike,
    margin: float = 1e-6,
    bound: float = 1e3,
    solver: str | None = None,
) -> TuningResult:
    r"""Positive definite tracking θ locally equivalent to the economic NMPC (Zanon et al. 2016).

    The economic-based tuning the paper initialises its ENMPC with. Around the (discounted)
    economic optimal steady state ``w_s = (x_s, u_s)`` with multipliers ``ν`` (dynamics) and
    ``μ`` (bounds), rotate the economic cost with the storage
    ``Λ(x) = pᵀ(x − x_s) + (x − x_s)ᵀ dS (x − x_s)``, ``p = −ν/γ``:
    ``L̄ = L + Λ(x) − γ Λ(f(x, u))`` (``eq:PiPreservation`` with ``Λ(s, a) = λ(s)``, as in
    section "Economic Reward and NMPC Parametrization"). Its second-order expansion is

    ``L̄ ≈ L(w_s) + qᵀdw + dwᵀ (W + dW(dS)) dw``,  ``q = ∇L + [f_xᵀ − I/γ; f_uᵀ] ν = μ_lb − μ_ub``,

    ``W = ½∇²(L + νᵀf)`` and ``dW(dS) = −[[γAᵀdSA − dS, γAᵀdSB], [γBᵀdSA, γBᵀdSB]]``
    (:func:`lqmpc.lqr.cost_rotation` with ``dR = 0``). On its own ``W + dW`` cannot be made
    positive definite when the economic optimum sits on a bound (here ``X2 = 25``): the
    curvature there comes from the active constraint. A weight ``ρ_i e_i e_iᵀ`` on every
    strongly active bound direction leaves the locally optimal solution unchanged while the
    bound stays active, so the SDP (cvxpy, Clarabel)

    ``max t  s.t.  W + dW(dS) + Σ ρ_i e_i e_iᵀ ⪰ t I,  ρ ≥ 0,  ‖dS‖_F ≤ bound,  ρ_i ≤ bound``

    gives the tracking Hessian ``H = 2(W + dW + Σρ_i e_i e_iᵀ)``. The a-dependent part ``dR`` of
    :func:`lqmpc.lqr.rotation_lmi` is not used: it would shift Qθ by a term in ``a`` that
    ``λθ(s)`` cannot undo, and it needs an LQR gain that the indefinite economic LQ problem
    does not have. The terminal Hessian is twice the DARE solution of the tracking cost
    (:func:`lqmpc.lqr.dlqr`). The initial θ is then (``dz = z − z_s``, ``dx = x − x_s``)

    * ``lθ = ½ dzᵀ H dz + qᵀ dz + L(w_s)``,
    * ``Vfθ = ½ dxᵀ P dx + q_xᵀ dx + L(w_s)/(1 − γ)`` (constant 0 for ``γ = 1``),
    * ``λθ = −Λ(x) − Σ_{state bounds} ρ_i (x_i − x_{s,i})²`` (so that Vθ approximates the
      *economic* value, ``V̄ = V̂ + Λ``; the ρ-term of ``lθ`` at stage 0 is a constant of
      the problem since ``x_0 = s``),
    * ``c_f = 0`` and the nominal bounds ``x_l, x_u``.

    Parameters
    ----------
    model : DiscreteModel
        The nominal model.
    steady : SteadyState-like
        Needs ``x, u, cost, nu, mu_lb, mu_ub, active_lb, active_ub`` (see
        :func:`lqmpc.evaporator.optimal_steady_state`, which must use the same ``gamma``).
    cost_gradient, cost_hessian : array_like
        ``∇L`` and ``∇²L`` at the steady state.
    gamma : float
        Discount of the ENMPC.
    x_l, x_u : array_like
        Nominal state bounds (θ's initial ``x_l, x_u``).
    margin : float
        Required smallest eigenvalue of ``H/2``.
    bound : float
        Norm bound of the SDP variables.
    solver : str, optional
        cvxpy solver (default Clarabel).

    Returns
    -------
    TuningResult

    Raises
    ------
    InfeasibleError
        The SDP finds no positive definite tracking cost (smallest eigenvalue ≤ margin).
    """
    try:
        import cvxpy as cp
    except ImportError as exc:  # pragma: no cover
        raise MissingDependencyError("economic_tuning needs `pip install cvxpy`") from exc
    g = check_gamma(gamma)
    nx, nu = int(model.nx), int(model.nu)
    nz = nx + nu
    xs = as_vector(steady.x, "steady.x", nx)
    us = as_vector(steady.u, "steady.u", nu)
    nu_s = as_vector(steady.nu, "steady.nu", nx)
    mu_lb = as_vector(steady.mu_lb, "steady.mu_lb", nz)
    mu_ub = as_vector(steady.mu_ub, "steady.mu_ub", nz)
    gL = as_vector(cost_gradient, "cost_gradient", nz)
    HL = as_matrix(cost_hessian, "cost_hessian", (nz, nz), symmetric=True)
    _, A, B = model.linearize(xs[None, :], us[None, :])
    A, B = np.asarray(A[0], dtype=float), np.asarray(B[0], dtype=float)
    Hf = np.asarray(model.hessian_vector(xs[None, :], us[None, :], nu_s[None, :])[0])
    W = 0.5 * (HL + Hf)
    W = 0.5 * (W + W.T)
    q = gL + np.concatenate([A.T @ nu_s - nu_s / g, B.T @ nu_s])
    mismatch = float(np.abs(q - (mu_lb - mu_ub)).max())
    if mismatch > 1e-6 * (1.0 + float(np.abs(gL).max())):
        raise ParameterError(
            "steady.nu, steady.mu_lb/mu_ub do not satisfy the stationarity condition of the "
            f"steady state for gamma={g} (mismatch {mismatch:.3g}); compute the steady state "
            "with the same gamma"
        )
    active = []
    E = []
    for side, flags in (("lb", steady.active_lb), ("ub", steady.active_ub)):
        for i in np.flatnonzero(np.asarray(flags, dtype=bool)):
            name = f"x[{i}]" if i < nx else f"u[{i - nx}]"
            active.append(f"{side}:{name}")
            e = np.zeros((nz, nz))
            e[i, i] = 1.0
            E.append(e)
    dS = cp.Variable((nx, nx), symmetric=True)
    t = cp.Variable()
    rho = cp.Variable(len(E), nonneg=True) if E else None
    rot = cp.bmat([
        [dS - g * A.T @ dS @ A, -g * A.T @ dS @ B],
        [-g * B.T @ dS @ A, -g * B.T @ dS @ B],
    ])
    Mexpr = W + rot
    if E:
        Mexpr = Mexpr + sum(rho[i] * E[i] for i in range(len(E)))
    Mexpr = 0.5 * (Mexpr + Mexpr.T)
    cons = [Mexpr - t * np.eye(nz) >> 0, cp.norm(dS, "fro") <= bound]
    if E:
        cons.append(rho <= bound)
    prob = cp.Problem(cp.Maximize(t), cons)
    name = "CLARABEL" if solver is None else str(solver).upper()
    if name not in cp.installed_solvers():
        raise OptionError(f"unknown solver {solver!r}; choose one of {cp.installed_solvers()}")
    try:
        prob.solve(solver=name)
    except cp.error.SolverError as exc:
        raise SolverError(f"{name} failed on the tuning SDP: {exc}") from exc
    if dS.value is None:
        raise InfeasibleError(f"the tuning SDP returned no solution (status {prob.status})")
    dS_v = 0.5 * (dS.value + dS.value.T)
    rho_v = np.maximum(np.asarray(rho.value), 0.0) if E else np.zeros(0)
    Mv = W + lqr.cost_rotation(np.zeros((nu, nx)), dS_v, np.zeros((nu, nu)), A, B, gamma=g)
    for i, e in enumerate(E):
        Mv = Mv + rho_v[i] * e
    Mv = 0.5 * (Mv + Mv.T)
    min_eig = float(np.linalg.eigvalsh(Mv).min())
    if min_eig <= margin:
        raise InfeasibleError(
            f"no positive definite tracking cost found: smallest eigenvalue {min_eig:.3g} ≤ "
            f"margin {margin:g} (SDP status {prob.status})"
        )
    H = 2.0 * Mv
    lq = lqr.dlqr(A, B, Mv[:nx, :nx], Mv[nx:, nx:], Mv[:nx, nx:], gamma=g)
    P = 2.0 * lq.S
    zs = np.concatenate([xs, us])
    Ls = float(steady.cost)
    Vs = Ls / (1.0 - g) if g < 1.0 else 0.0
    p = -nu_s / g
    qx = q[:nx]
    # λθ = −Λ(x) − Σ ρ_i dx_i² over the active *state* bounds: the ρ-term of lθ at stage 0
    # (x0 = s fixed) is a constant of the problem; removing it keeps Vθ ≈ V̂ to second order
    Dl = dS_v.copy()
    for i, e in enumerate(E):
        Dl = Dl + rho_v[i] * e[:nx, :nx]
    theta = NMPCTheta.create(
        nx, nu,
        H_lam=-2.0 * Dl,
        h_lam=-p + 2.0 * Dl @ xs,
        c_lam=p @ xs - xs @ Dl @ xs,
        H_Vf=P,
        h_Vf=qx - P @ xs,
        c_Vf=0.5 * xs @ P @ xs - qx @ xs + Vs,
        H_l=H,
        h_l=q - H @ zs,
        c_l=0.5 * zs @ H @ zs - q @ zs + Ls,
        c_f=np.zeros(nx),
        x_l=as_vector(x_l, "x_l", nx, finite=False),
        x_u=as_vector(x_u, "x_u", nx, finite=False),
    )
    return TuningResult(theta, xs, us, W, q, H, P, lq.K, dS_v, p, rho_v, tuple(active),
                        min_eig, str(prob.status))
