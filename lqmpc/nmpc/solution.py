"""The result of one ENMPC solve, :class:`NMPCSolution`, and the SQP's warm-start record."""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..core.scheme import SolutionBase

__all__ = ["NMPCSolution", "Guess", "WarmStart"]

Array = NDArray[np.float64]


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class NMPCSolution(SolutionBase):
    r"""Solution of Vθ(s) or Qθ(s, a) by SQP (:class:`lqmpc.nmpc.NonlinearMPC`).

    The fields shared by every scheme come from :class:`~lqmpc.core.scheme.SolutionBase`
    (positional, in its order); the ENMPC's own fields below are keyword-only.

    Attributes
    ----------
    kind, s, a : str, ndarray, ndarray or None
        As in :class:`~lqmpc.core.scheme.SolutionBase`.
    theta : NMPCTheta
        The parameters of the solve.
    value : float
        Optimal value; NaN unless ``success``.
    u0 : ndarray
        First input, πθ(s) for ``kind="V"`` (``eq:ENMPC:Policy``); NaN unless ``success``.
    status : str
        ``"optimal"``, ``"infeasible"`` (Qθ with ``a`` outside the input bounds),
        ``"max_iter"``, ``"line_search_failed"``, ``"qp_failed"`` or ``"nonfinite"``.
    success : bool
        True only when the KKT residual is below the tolerance.
    iterations : int
        SQP iterations.
    solve_time : float
        Wall-clock seconds of the whole solve.
    kkt_residual : float
        Scaled KKT residual of the NLP at the returned point
        (:func:`lqmpc.kernels.nmpc.kkt_residual`).
    n_weakly_active : int
        Inequalities at their bound with a numerically zero multiplier (and state
        components with ``s`` exactly on a bound of θ).
    licq : bool
        Whether the linear independence constraint qualification holds at the returned
        point: the Jacobian of the dynamics, the embedding ``u₀ = a`` and every inequality
        at its bound (relative ``1e-7``, strongly or weakly active, the closed-form
        stage-0 slack rows included) has full row rank
        (:func:`lqmpc.nmpc.sensitivity.licq_holds`). Decided at every converged solve;
        False for a failed one.
    message : str
        Details on failure.
    x, u, sigma : ndarray
        Predicted states ``(N+1, nx)`` (``x[0] = s``), inputs ``(N, nu)`` and slacks
        ``(N+1, nx)`` of the last iterate (``sigma[0]`` is the closed-form stage-0 slack).
    chi : ndarray, shape (N, nx)
        ``chi[k]`` multiplies ``f(x_k, u_k) + c_f − x_{k+1}`` (the paper's χ_{k+1}).
    mu_lb, mu_ub : ndarray, shape (N+1, nx)
        ``≥ 0``; multiply ``x_l − σ_k − x_k ≤ 0`` and ``x_k − σ_k − x_u ≤ 0``.
    nu_lb, nu_ub : ndarray, shape (N, nu)
        ``≥ 0``; multiply ``u_lb − u_k ≤ 0`` and ``u_k − u_ub ≤ 0`` (zero at ``k = 0`` for Qθ).
    zeta : ndarray, shape (nu,)
        Multiplier of ``u_0 − a = 0`` (zero for Vθ).
    mu_sigma : ndarray, shape (N+1, nx)
        ``≥ 0``; multiplies ``−σ_k ≤ 0``.
    qp_iterations : int
        QP iterations summed over the SQP iterations: OSQP iterations plus
        equality-constrained (active-set) solves.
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
    qp_iterations: int = 0
    _y: Array | None = dataclasses.field(default=None, repr=False)  # QP-layout duals


class Guess(NamedTuple):
    """A primal-dual starting point of the SQP in the QP layout."""

    x: Array  # (N+1, nx), x[0] ignored
    u: Array  # (N, nu)
    y: Array  # QP-layout duals (may be zeros)


@dataclasses.dataclass(eq=False)
class WarmStart:
    """What one kind of solve (Vθ or Qθ) carries to the next.

    Its last converged point and its two OSQP workspaces (the loose screening solver and
    the tight one).

    :class:`~lqmpc.nmpc.scheme.NonlinearMPC` keeps one per kind, so that Vθ and Qθ solves
    on one scheme do not warm-start each other.
    """

    last: Guess | None = None
    solver: Any = None
    solver_screen: Any = None
