r"""Quadratic action-value functions and the modified stage cost of Theorem 1 (thm:ZeTheorem).

:func:`q_function` is the ``Q_star`` of section "The LQR Case" for a value matrix ``S``;
:func:`modified_stage_cost` is the stage cost ``L_hat`` (eq:hatL:Detail) with which an MPC
scheme on a wrong model delivers the true optimal policy. Conventions are those of
:mod:`lqmpc.lqr`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ..core.validation import as_matrix, check_gamma, check_psd
from ..exceptions import DimensionError, ParameterError, RiccatiError
from ._common import Array, as_model, as_system, as_weights, frozen, sym
from .riccati import dlqr

__all__ = ["QuadraticQ", "QuadraticCost", "q_function", "modified_stage_cost"]


@dataclass(frozen=True, eq=False)
class QuadraticQ:
    r"""Quadratic action-value function ``Q(s, a) = [s; a]^T H [s; a] + V0``.

    Attributes
    ----------
    H : ndarray, shape (n + m, n + m)
        ``[[T + gamma A^T S A, N + gamma A^T S B], [*, R + gamma B^T S B]]``
        (the matrix of :math:`Q_\star` in section "The LQR Case").
    V0 : float
        Constant ``gamma (1 - gamma)^{-1} Tr(S Sigma)``.
    n : int
        State dimension (``H[:n, :n]`` is the state block).
    """

    H: Array
    V0: float
    n: int

    @property
    def m(self) -> int:
        """Input dimension."""
        return self.H.shape[0] - self.n

    def greedy_gain(self) -> Array:
        """Return ``K`` with ``argmin_a Q(s, a) = -K s``, i.e. ``H_aa^{-1} H_as``.

        Raises
        ------
        RiccatiError
            If ``H_aa`` is not positive definite (no minimiser).
        """
        n = self.n
        Haa = self.H[n:, n:]
        if np.linalg.eigvalsh(Haa).min() <= 0:
            raise RiccatiError("the input block of H is not positive definite; Q has no minimiser")
        return np.linalg.solve(Haa, self.H[n:, :n])

    def evaluate(self, s: ArrayLike, a: ArrayLike) -> float | Array:
        """Evaluate ``Q(s, a)``; ``s`` of shape ``(n,)`` or ``(k, n)``, ``a`` likewise.

        Examples
        --------
        >>> import numpy as np
        >>> from lqmpc.lqr import q_function
        >>> q = q_function(1.0, 1.0, 1.0, 2.0, 0.0, 2.0)
        >>> float(q.evaluate(1.0, -0.5))  # = V(1) = S = 2
        2.0
        """
        return _quad_form(self.H, s, a, self.n) + self.V0

    __call__ = evaluate


@dataclass(frozen=True, eq=False)
class QuadraticCost:
    """Quadratic stage cost ``[s; a]^T [[T, N], [N^T, R]] [s; a] + constant``.

    Attributes
    ----------
    T, N, R : ndarray
        State, cross and input weights.
    constant : float
        Additive constant, ``(1 - gamma) V0`` for the modified cost of eq:hatL:Detail.
    """

    T: Array
    N: Array
    R: Array
    constant: float = 0.0

    @property
    def W(self) -> Array:
        """Full weight ``[[T, N], [N^T, R]]`` of shape ``(n + m, n + m)``."""
        return np.block([[self.T, self.N], [self.N.T, self.R]])

    def evaluate(self, s: ArrayLike, a: ArrayLike) -> float | Array:
        """Evaluate the cost at ``(s, a)`` (vectors or row-stacked batches)."""
        return _quad_form(self.W, s, a, self.T.shape[0]) + self.constant

    __call__ = evaluate


# --------------------------------------------------------------------------- helpers


def _as_rows(x: ArrayLike, width: int, name: str, what: str) -> Array:
    arr = np.asarray(x, dtype=float)
    if arr.ndim < 2:
        if arr.size != width:
            raise DimensionError(
                f"{name} must have {width} entries per {what}; got shape {arr.shape}"
            )
        arr = arr.reshape(1, width)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise DimensionError(f"{name} must have {width} entries per {what}; got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} must be finite; it contains NaN or inf")
    return arr


def _quad_form(W: Array, s: ArrayLike, a: ArrayLike, n: int) -> float | Array:
    m = W.shape[0] - n
    batched = np.ndim(s) == 2 or np.ndim(a) == 2
    s2 = _as_rows(s, n, "s", "state")
    a2 = _as_rows(a, m, "a", "input")
    if s2.shape[0] != a2.shape[0]:
        raise DimensionError(f"s and a must hold as many rows; got {s2.shape} and {a2.shape}")
    z = np.hstack([s2, a2])
    vals = np.einsum("ki,ij,kj->k", z, W, z)
    return vals if batched else float(vals[0])


def _noise(Sigma: ArrayLike | None, n: int, g: float) -> Array | None:
    if Sigma is None:
        return None
    Sig = as_matrix(Sigma, "Sigma", (n, n), symmetric=True, context=f"to match A ({n}, {n})")
    check_psd(Sig, "Sigma")
    if g == 1.0 and np.any(Sig != 0):
        raise ParameterError(
            "Sigma must be zero when gamma = 1: V0 = gamma (1 - gamma)^{-1} Tr(S Sigma) is infinite"
        )
    return Sig


def q_function(
    A: ArrayLike,
    B: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    N: ArrayLike | None,
    S: ArrayLike,
    *,
    gamma: float = 1.0,
    Sigma: ArrayLike | None = None,
) -> QuadraticQ:
    r"""Action-value function ``Q_star`` of section "The LQR Case" for a given ``S``.

    ``Q(s, a) = [s; a]^T [[Q + gamma A^T S A, N + gamma A^T S B],
    [*, R + gamma B^T S B]] [s; a] + V0`` with ``V0 = gamma (1 - gamma)^{-1} Tr(S Sigma)``,
    the Bellman backup (eq:Bellman1) of ``V(s) = s^T S s + V0`` under
    ``s+ = A s + B a + e``, ``e ~ N(0, Sigma)`` (eq:lqr_dynamics).

    Parameters
    ----------
    A, B, Q, R, N
        Dynamics and stage weights as in :func:`dlqr`.
    S : array_like, shape (n, n)
        Symmetric value matrix (normally ``dlqr(...).S``).
    gamma : float, keyword-only
        Discount in ``(0, 1]``.
    Sigma : array_like, shape (n, n), optional
        Noise covariance; ``None`` means zero. Nonzero ``Sigma`` needs ``gamma < 1``.

    Returns
    -------
    QuadraticQ

    Examples
    --------
    >>> from lqmpc.lqr import q_function
    >>> q = q_function(1.0, 1.0, 1.0, 2.0, None, 2.0)
    >>> q.H.tolist(), q.V0
    ([[3.0, 2.0], [2.0, 4.0]], 0.0)
    >>> q.greedy_gain().tolist()
    [[0.5]]
    """
    A, B = as_system(A, B)
    n, m = B.shape
    g = check_gamma(gamma)
    Q, R, N = as_weights(Q, R, N, n, m)
    S = as_matrix(S, "S", (n, n), symmetric=True, context=f"to match A {A.shape}")
    Sig = _noise(Sigma, n, g)
    V0 = 0.0 if Sig is None or g == 1.0 else g / (1.0 - g) * float(np.trace(S @ Sig))
    H = np.block(
        [
            [Q + g * A.T @ S @ A, N + g * A.T @ S @ B],
            [N.T + g * B.T @ S @ A, R + g * B.T @ S @ B],
        ]
    )
    return QuadraticQ(H=frozen(sym(H)), V0=V0, n=n)


def modified_stage_cost(
    A: ArrayLike,
    B: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    N: ArrayLike | None,
    A_hat: ArrayLike,
    B_hat: ArrayLike,
    *,
    gamma: float = 1.0,
    Sigma: ArrayLike | None = None,
) -> QuadraticCost:
    r"""Stage cost ``L_hat = Q_star - gamma V_star(s_hat+)`` for a wrong model (eq:hatL:Detail).

    With ``S`` the stabilizing solution of the true problem (:func:`dlqr` on ``(A, B)``):

    ``T_hat = T + gamma A^T S A - gamma A_hat^T S A_hat``,
    ``N_hat = N + gamma A^T S B - gamma A_hat^T S B_hat``,
    ``R_hat = R + gamma B^T S B - gamma B_hat^T S B_hat``,

    and the constant ``(1 - gamma) V0 = gamma Tr(S Sigma)``. An MPC scheme using the
    model ``(A_hat, B_hat)``, this stage cost and the terminal cost ``V_star`` delivers the
    true optimal policy ``K_star`` for every horizon (Theorem 1, thm:ZeTheorem).

    Parameters
    ----------
    A, B, Q, R, N
        True dynamics and stage cost.
    A_hat : array_like, shape (n, n)
        Model state matrix.
    B_hat : array_like, shape (n, m)
        Model input matrix.
    gamma : float, keyword-only
        Discount in ``(0, 1]``.
    Sigma : array_like, optional
        Noise covariance of the true system; ``None`` means zero.

    Returns
    -------
    QuadraticCost
        ``T``, ``N``, ``R`` (the hatted weights), ``constant`` and the property ``W``.

    Raises
    ------
    RiccatiError
        The true problem has no stabilizing solution.

    Examples
    --------
    >>> from lqmpc.lqr import modified_stage_cost
    >>> c = modified_stage_cost(1.0, 1.0, 1.0, 2.0, None, 2.0, 1.0)
    >>> c.W.tolist()
    [[-5.0, -2.0], [-2.0, 2.0]]
    """
    A, B = as_system(A, B)
    n, m = B.shape
    g = check_gamma(gamma)
    Q, R, N = as_weights(Q, R, N, n, m)
    A_hat, B_hat = as_model(A_hat, B_hat, n, m)
    Sig = _noise(Sigma, n, g)
    S = dlqr(A, B, Q, R, N, gamma=g).S
    T_hat = sym(Q + g * A.T @ S @ A - g * A_hat.T @ S @ A_hat)
    N_hat = N + g * A.T @ S @ B - g * A_hat.T @ S @ B_hat
    R_hat = sym(R + g * B.T @ S @ B - g * B_hat.T @ S @ B_hat)
    const = 0.0 if Sig is None else g * float(np.trace(S @ Sig))
    return QuadraticCost(T=frozen(T_hat), N=frozen(N_hat), R=frozen(R_hat), constant=const)
