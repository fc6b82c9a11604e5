r"""Policy-preserving cost rotation and strict dissipativity (section "Economic LQR").

:func:`cost_rotation` is the stage-cost modifier ``dW_L`` of Theorem 2
(thm:policy_preserving_cost_modification), :func:`rotation_lmi` the LMI that looks for a
rotation making the stage cost positive definite, and :func:`is_strictly_dissipative` the
test of eq:strict_diss with a quadratic storage. The LMIs are solved with cvxpy.
Conventions are those of :mod:`lqmpc.lqr`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from ..core.validation import as_matrix, as_scalar, check_gamma, check_psd
from ..exceptions import (
    InfeasibleError,
    MissingDependencyError,
    OptionError,
    ParameterError,
    SolverError,
)
from ._common import Array, as_model, frozen, sym

__all__ = [
    "RotationResult",
    "DissipativityResult",
    "cost_rotation",
    "rotation_lmi",
    "is_strictly_dissipative",
]


class RotationResult(NamedTuple):
    """Result of :func:`rotation_lmi`.

    Attributes
    ----------
    dS : ndarray, shape (n, n)
        Symmetric storage matrix of the rotation (``lambda(s) = s^T dS s``).
    dR : ndarray, shape (m, m)
        Positive semi-definite input weight of ``Lambda^0(s, a) = (a + K s)^T dR (a + K s)``.
    rotated : ndarray, shape (n + m, n + m)
        ``W + dW_L``, the rotated stage cost.
    min_eig : float
        Smallest eigenvalue of ``rotated`` (computed with numpy, not the solver's bound).
    feasible : bool
        ``min_eig > margin``.
    status : str
        The solver status.
    message : str
        Human-readable summary, says why when infeasible.
    """

    dS: Array
    dR: Array
    rotated: Array
    min_eig: float
    feasible: bool
    status: str
    message: str


class DissipativityResult(NamedTuple):
    """Result of :func:`is_strictly_dissipative`.

    Attributes
    ----------
    dissipative : bool
        A storage with ``min_eig > margin`` was found.
    storage : ndarray or None
        ``P`` of the storage ``lambda(s) = s^T P s``; ``None`` when not dissipative.
    min_eig : float
        Smallest eigenvalue of ``W - D(P)`` at the best ``P`` found.
    status : str
        The solver status.
    """

    dissipative: bool
    storage: Array | None
    min_eig: float
    status: str


# --------------------------------------------------------------------------- rotation


def _rotation_blocks(
    K: Any, dS: Any, dR: Any, Ah: Array, Bh: Array, g: float, xp: Any = np
) -> list[list[Any]]:
    """Blocks of ``dW_L = dW_L^0 + dW_L^1`` (works for numpy arrays and cvxpy expressions)."""
    top_left = K.T @ dR @ K - (g * Ah.T @ dS @ Ah - dS)
    top_right = K.T @ dR - g * Ah.T @ dS @ Bh
    bottom_right = dR - g * Bh.T @ dS @ Bh
    return [[top_left, top_right], [top_right.T, bottom_right]]


def cost_rotation(
    K: ArrayLike,
    dS: ArrayLike,
    dR: ArrayLike,
    A_hat: ArrayLike,
    B_hat: ArrayLike,
    *,
    gamma: float = 1.0,
) -> Array:
    r"""Policy-preserving stage-cost modifier ``dW_L`` of section "Economic LQR".

    The modification eq:PiPreservation with the quadratic
    ``Lambda(s, a) = [s; a]^T [[dT, dN], [dN^T, dR]] [s; a]`` and ``dR >= 0``. For the policy
    ``a = -K s``, condition eq:PiPreservation:Condition:L2 holds iff
    ``Lambda(s, a) = (a + K s)^T dR (a + K s) + s^T dS s``, i.e. ``dN = K^T dR`` (plus sign
    because the policy is ``-K s``) and ``dT = dS + K^T dR K``; then
    ``Lambda(s, -K s) = s^T dS s``. Substituting in eq:PiPreservation:Condition:L1 with
    the deterministic model ``s+ = A_hat s + B_hat a`` gives
    ``L_bar = L_hat + [s; a]^T dW_L [s; a]`` with

    ``dW_L^0 = [[K^T dR K, K^T dR], [dR K, dR]]``  (so that ``[s;a]^T dW_L^0 [s;a] =
    (a + K s)^T dR (a + K s)``),

    ``dW_L^1 = -[[gamma A_hat^T dS A_hat - dS, gamma A_hat^T dS B_hat],
    [gamma B_hat^T dS A_hat, gamma B_hat^T dS B_hat]]``,

    and the rotated terminal cost is ``s^T (S + dS) s`` (eq:PiPreservation:Condition:Vf).
    By Theorem 2 (thm:policy_preserving_cost_modification) the policy is unchanged,
    ``Q`` shifts by ``Lambda(s, a)`` and ``V`` by ``s^T dS s``.

    Parameters
    ----------
    K : array_like, shape (m, n)
        Gain of the policy to preserve (``K_star``), ``a = -K s``.
    dS : array_like, shape (n, n)
        Symmetric storage matrix, ``lambda(s) = s^T dS s``.
    dR : array_like, shape (m, m)
        Symmetric positive semi-definite input weight.
    A_hat, B_hat : array_like
        Model matrices.
    gamma : float, keyword-only
        Discount in ``(0, 1]``.

    Returns
    -------
    ndarray, shape (n + m, n + m)
        ``dW_L = dW_L^0 + dW_L^1`` (symmetric).

    Raises
    ------
    ParameterError
        ``dR`` not positive semi-definite (the policy would not be preserved).

    Examples
    --------
    >>> from lqmpc.lqr import cost_rotation
    >>> cost_rotation(0.5, 0.0, 1.0, 2.0, 1.0).tolist()
    [[0.25, 0.5], [0.5, 1.0]]
    """
    A_hat, B_hat = as_model(A_hat, B_hat, None, None)
    n, m = B_hat.shape
    g = check_gamma(gamma)
    K = as_matrix(K, "K", (m, n), context=f"to match B_hat {B_hat.shape}")
    dS = as_matrix(dS, "dS", (n, n), symmetric=True, context=f"to match A_hat {A_hat.shape}")
    dR = as_matrix(dR, "dR", (m, m), symmetric=True, context=f"to match B_hat {B_hat.shape}")
    check_psd(dR, "dR", tol=1e-9)
    return sym(np.block(_rotation_blocks(K, dS, dR, A_hat, B_hat, g)))


def _cvxpy() -> Any:
    try:
        import cvxpy as cp
    except ImportError as exc:  # pragma: no cover - cvxpy is a dependency
        raise MissingDependencyError("cvxpy is needed for the LMIs: pip install cvxpy") from exc
    return cp


def _solve_sdp(problem: Any, solver: str | None) -> str:
    cp = _cvxpy()
    name = "CLARABEL" if solver is None else str(solver).upper()
    if name not in cp.installed_solvers():
        choices = ", ".join(map(repr, cp.installed_solvers()))
        raise OptionError(f"unknown solver {solver!r}; choose one of {choices}")
    try:
        problem.solve(solver=name)
    except cp.error.SolverError as exc:
        raise SolverError(f"{name} failed on the LMI: {exc}") from exc
    return str(problem.status)


def _check_lmi_options(margin: float, bound: float) -> tuple[float, float]:
    margin = as_scalar(margin, "margin")
    bound = as_scalar(bound, "bound")
    if margin < 0:
        raise ParameterError(f"margin must be non-negative; got {margin}")
    if bound <= 0:
        raise ParameterError(f"bound must be positive; got {bound}")
    return margin, bound


def _full_weight(W: ArrayLike, n: int, m: int) -> Array:
    return as_matrix(
        W,
        "W",
        (n + m, n + m),
        symmetric=True,
        context=f"to match A_hat ({n}, {n}), B_hat ({n}, {m})",
    )


def rotation_lmi(
    W: ArrayLike,
    K: ArrayLike,
    A_hat: ArrayLike,
    B_hat: ArrayLike,
    *,
    gamma: float = 1.0,
    margin: float = 1e-6,
    bound: float = 1e3,
    solver: str | None = None,
    raise_on_infeasible: bool = False,
) -> RotationResult:
    r"""Find a policy-preserving rotation making the stage cost positive definite (LMI).

    Solves the semidefinite program

    ``max t  s.t.  W + dW_L(dS, dR) >= t I,  dR >= 0,  ||dS||_F <= bound,
    ||dR||_F <= bound``

    with ``dW_L`` of :func:`cost_rotation` (linear in ``dS``, ``dR``), as proposed at the
    end of section "Economic LQR and Cost Modification". The norm bound keeps the
    problem bounded (``t`` can otherwise grow without limit); raise it if a problem is
    reported infeasible with ``t`` still growing.

    In the direction ``a = -K s`` the rotated cost equals
    ``s^T (X - gamma Acl^T X Acl) s`` with ``X = S + dS`` and ``Acl = A_hat - B_hat K``
    when ``W`` is the ``L_hat`` of eq:hatL:Detail, so (for unbounded norms) the LMI is
    feasible iff ``sqrt(gamma) Acl`` has no eigenvalue on the unit circle.

    Parameters
    ----------
    W : array_like, shape (n + m, n + m)
        Symmetric stage-cost weight, e.g. ``modified_stage_cost(...).W``.
    K : array_like, shape (m, n)
        Gain of the policy to preserve, ``a = -K s``.
    A_hat, B_hat : array_like
        Model matrices.
    gamma : float, keyword-only
        Discount in ``(0, 1]``.
    margin : float, keyword-only
        The rotated cost counts as positive definite when its smallest eigenvalue exceeds it.
    bound : float, keyword-only
        Frobenius-norm bound on ``dS`` and on ``dR``.
    solver : str, keyword-only
        cvxpy solver name; Clarabel by default.
    raise_on_infeasible : bool, keyword-only
        Raise :class:`~lqmpc.exceptions.InfeasibleError` instead of returning
        ``feasible=False``.

    Returns
    -------
    RotationResult

    Examples
    --------
    The paper's scalar wrong-model cost ``L_hat`` is indefinite, yet it can be rotated:

    >>> import numpy as np
    >>> from lqmpc.lqr import rotation_lmi
    >>> res = rotation_lmi([[-5.0, -2.0], [-2.0, 2.0]], 0.5, 2.0, 1.0, bound=10.0)
    >>> res.feasible, bool(np.linalg.eigvalsh(res.rotated).min() > 0)
    (True, True)
    """
    A_hat, B_hat = as_model(A_hat, B_hat, None, None)
    n, m = B_hat.shape
    g = check_gamma(gamma)
    W = _full_weight(W, n, m)
    K = as_matrix(K, "K", (m, n), context=f"to match B_hat {B_hat.shape}")
    margin, bound = _check_lmi_options(margin, bound)
    cp = _cvxpy()
    dS = cp.Variable((n, n), symmetric=True)
    dR = cp.Variable((m, m), PSD=True)
    t = cp.Variable()
    rot = W + cp.bmat(_rotation_blocks(K, dS, dR, A_hat, B_hat, g))
    rot = 0.5 * (rot + rot.T)
    cons = [
        rot - t * np.eye(n + m) >> 0,
        cp.norm(dS, "fro") <= bound,
        cp.norm(dR, "fro") <= bound,
    ]
    status = _solve_sdp(cp.Problem(cp.Maximize(t), cons), solver)
    if dS.value is None or dR.value is None:
        dS_v, dR_v = np.zeros((n, n)), np.zeros((m, m))
    else:
        dS_v = sym(np.asarray(dS.value))
        w, V = np.linalg.eigh(sym(np.asarray(dR.value)))
        dR_v = sym((V * np.clip(w, 0.0, None)) @ V.T)  # project solver noise onto dR >= 0
    rotated = sym(W + np.block(_rotation_blocks(K, dS_v, dR_v, A_hat, B_hat, g)))
    min_eig = float(np.linalg.eigvalsh(rotated).min())
    feasible = min_eig > margin
    if feasible:
        message = f"rotated stage cost is positive definite (smallest eigenvalue {min_eig:.3g})"
    else:
        message = (
            f"LMI infeasible: the best rotation with ||dS||, ||dR|| <= {bound:g} leaves the "
            f"smallest eigenvalue of W + dW_L at {min_eig:.3g} <= margin {margin:g} "
            f"(solver status {status})"
        )
        if raise_on_infeasible:
            raise InfeasibleError(message)
    return RotationResult(
        dS=frozen(dS_v),
        dR=frozen(dR_v),
        rotated=frozen(rotated),
        min_eig=min_eig,
        feasible=feasible,
        status=status,
        message=message,
    )


def is_strictly_dissipative(
    A_hat: ArrayLike,
    B_hat: ArrayLike,
    W: ArrayLike,
    *,
    gamma: float = 1.0,
    margin: float = 1e-8,
    bound: float = 1e3,
    solver: str | None = None,
) -> DissipativityResult:
    r"""Test strict dissipativity (eq:strict_diss) of a linear-quadratic problem.

    With a quadratic storage ``lambda(s) = s^T P s`` (``P`` symmetric, any sign), the
    equilibrium at the origin and ``s+ = A_hat s + B_hat a``, eq:strict_diss
    ``lambda(s+) - lambda(s) <= -rho + L(s, a)`` reads
    ``L(s, a) + lambda(s) - gamma lambda(s+) >= rho`` (``gamma = 1`` in the paper; the
    discounted form matches the rotation eq:PiPreservation:Condition:L1 with
    ``Lambda = lambda``), i.e.

    ``W - D(P) > 0``,  ``D(P) = [[gamma A_hat^T P A_hat - P, gamma A_hat^T P B_hat],
    [gamma B_hat^T P A_hat, gamma B_hat^T P B_hat]]``,

    which is ``W + dW_L^1(P) > 0`` of :func:`cost_rotation` with ``dR = 0``. Strictness is
    required in ``(s, a)`` jointly (``rho(s, a) = margin ||(s, a)||^2``), the
    state-and-input form used for LQ problems. The SDP maximises the smallest
    eigenvalue of ``W - D(P)`` subject to ``||P||_F <= bound``.

    Parameters
    ----------
    A_hat : array_like, shape (n, n)
        State matrix of the (model) dynamics.
    B_hat : array_like, shape (n, m)
        Input matrix.
    W : array_like, shape (n + m, n + m)
        Symmetric stage-cost weight.
    gamma : float, keyword-only
        Discount in ``(0, 1]``.
    margin : float, keyword-only
        Required smallest eigenvalue of ``W - D(P)``.
    bound : float, keyword-only
        Frobenius-norm bound on ``P``.
    solver : str, keyword-only
        cvxpy solver, Clarabel by default.

    Returns
    -------
    DissipativityResult

    Examples
    --------
    >>> from lqmpc.lqr import is_strictly_dissipative
    >>> is_strictly_dissipative(2.0, 1.0, [[-5.0, -2.0], [-2.0, 2.0]]).dissipative
    True
    """
    A_hat, B_hat = as_model(A_hat, B_hat, None, None)
    n, m = B_hat.shape
    g = check_gamma(gamma)
    W = _full_weight(W, n, m)
    margin, bound = _check_lmi_options(margin, bound)
    cp = _cvxpy()
    P = cp.Variable((n, n), symmetric=True)
    t = cp.Variable()
    zero = np.zeros((m, m))
    rot = W + cp.bmat(_rotation_blocks(np.zeros((m, n)), P, zero, A_hat, B_hat, g))
    rot = 0.5 * (rot + rot.T)
    cons = [rot - t * np.eye(n + m) >> 0, cp.norm(P, "fro") <= bound]
    status = _solve_sdp(cp.Problem(cp.Maximize(t), cons), solver)
    P_v = np.zeros((n, n)) if P.value is None else sym(np.asarray(P.value))
    rotated = sym(W + np.block(_rotation_blocks(np.zeros((m, n)), P_v, zero, A_hat, B_hat, g)))
    min_eig = float(np.linalg.eigvalsh(rotated).min())
    ok = min_eig > margin
    return DissipativityResult(
        dissipative=ok, storage=frozen(P_v) if ok else None, min_eig=min_eig, status=status
    )
