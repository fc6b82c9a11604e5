r"""Discounted linear-quadratic theory of Gros & Zanon (IEEE TAC 2020), section "The LQR Case".

This module is the analytical companion of the MPC scheme: it computes, for a linear
system and a quadratic stage cost, the objects the paper uses to illustrate Theorem 1
(learning with a wrong model) and Theorem 2 (policy-preserving cost modification).

Conventions used throughout
---------------------------
* True dynamics ``s+ = A s + B a (+ e)`` (eq:lqr_dynamics), model ``s+ = A_hat s + B_hat a``
  (eq:LQRModel).
* Stage cost ``L(s, a) = [s; a]^T W [s; a]`` with ``W = [[Q, N], [N^T, R]]``. The paper
  calls the state weight ``T``; the functions here call it ``Q`` (the control-library
  habit), and :class:`QuadraticCost` exposes it as ``T``.
* **Policies are** ``a = -K s``. With this sign the Riccati gain is
  ``K = (R + gamma B^T S B)^{-1} (N^T + gamma B^T S A)`` (eq:lqr_optimal_feedback).
* Value functions ``V(s) = s^T S s + V0`` and ``Q(s, a) = [s; a]^T H [s; a] + V0``.
* A discount ``gamma`` in ``(0, 1]``. The discounted problem on ``(A, B)`` is the
  undiscounted problem on ``(sqrt(gamma) A, sqrt(gamma) B)``; every Riccati solver here
  works on that scaled pair. A solution is called *stabilizing* when the spectral radius
  of ``sqrt(gamma) (A - B K)`` is below one (the discounted closed loop, which is what
  makes ``sum_k gamma^k V(s_k)`` finite, cf. eq:StabilityAssumption). The reported
  ``closed_loop_eigvals`` are those of the *undiscounted* ``A - B K``; for ``gamma < 1``
  a stabilizing gain may leave some of them outside the unit circle.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike, NDArray

from .core.validation import as_matrix, as_scalar, check_gamma, check_psd
from .exceptions import (
    DimensionError,
    InfeasibleError,
    MissingDependencyError,
    OptionError,
    ParameterError,
    RiccatiError,
    SolverError,
)

__all__ = [
    "LQRSolution",
    "DARESolution",
    "QuadraticQ",
    "QuadraticCost",
    "RiccatiRecursion",
    "RotationResult",
    "DissipativityResult",
    "dlqr",
    "dare_solutions",
    "dare_residual",
    "riccati_recursion",
    "q_function",
    "modified_stage_cost",
    "cost_rotation",
    "rotation_lmi",
    "is_strictly_dissipative",
]

Array = NDArray[np.float64]

#: Eigenvalues of the symplectic pencil closer than this (relative) to the unit circle
#: are treated as lying on it; a stabilizing solution then does not exist.
_UNIT_CIRCLE_TOL = 1e-7
#: Largest relative DARE residual accepted for a returned solution.
_RESIDUAL_TOL = 1e-8
#: Largest state dimension :func:`dare_solutions` enumerates (C(2n, n) subspaces).
_MAX_ENUM_STATES = 8


def _frozen(x: ArrayLike) -> Array:
    arr = np.array(x, dtype=float, copy=True)
    arr.setflags(write=False)
    return arr


# --------------------------------------------------------------------------- results


@dataclass(frozen=True, eq=False)
class LQRSolution:
    """Stabilizing solution of the discounted LQR problem (eq:starSstarK).

    Attributes
    ----------
    K : ndarray, shape (m, n)
        Optimal gain, policy ``a = -K s``.
    S : ndarray, shape (n, n)
        Value matrix, ``V(s) = s^T S s`` (plus a constant under noise).
    closed_loop_eigvals : ndarray, shape (n,)
        Eigenvalues of the undiscounted closed loop ``A - B K``.
    stabilizing : bool
        Spectral radius of ``sqrt(gamma) (A - B K)`` is below one. Always true for a
        solution returned by :func:`dlqr`, which raises otherwise.
    residual : float
        Relative residual of the DARE, see :func:`dare_residual`.
    """

    K: Array
    S: Array
    closed_loop_eigvals: NDArray[np.complex128]
    stabilizing: bool
    residual: float = 0.0


@dataclass(frozen=True, eq=False)
class DARESolution:
    """One real symmetric solution of the discounted DARE (eq:starSstarK / eq:hatShatK).

    Attributes
    ----------
    S : ndarray, shape (n, n)
        The solution.
    K : ndarray, shape (m, n)
        Its gain ``(R + gamma B^T S B)^{-1}(N^T + gamma B^T S A)``; policy ``a = -K s``.
    closed_loop_eigvals : ndarray, shape (n,)
        Eigenvalues of ``A - B K`` (undiscounted).
    stabilizing : bool
        Spectral radius of ``sqrt(gamma) (A - B K)`` below one.
    residual : float
        Relative DARE residual.
    """

    S: Array
    K: Array
    closed_loop_eigvals: NDArray[np.complex128]
    stabilizing: bool
    residual: float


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


class RiccatiRecursion(NamedTuple):
    """Result of :func:`riccati_recursion`.

    Attributes
    ----------
    P : ndarray, shape (horizon + 1, n, n)
        Cost-to-go matrices; ``P[k]`` is the cost-to-go with ``horizon - k`` stages left,
        ``P[horizon]`` the terminal weight and ``P[0]`` the value of the full horizon.
    K : ndarray, shape (horizon, m, n)
        Gains, ``a_k = -K[k] s_k``; ``K[0]`` is the policy an MPC scheme applies.
    """

    P: Array
    K: Array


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


def _system(
    A: ArrayLike, B: ArrayLike, *, a_name: str = "A", b_name: str = "B"
) -> tuple[Array, Array]:
    A = as_matrix(A, a_name, square=True)
    n = A.shape[0]
    B_arr = np.asarray(B, dtype=float) if not isinstance(B, np.ndarray) else B
    if np.ndim(B_arr) < 2 and n == 1:
        B_arr = np.reshape(B_arr, (1, -1))
    B = as_matrix(B_arr, b_name, (n, None), context=f"to match {a_name} {A.shape}")
    return A, B


def _weights(
    Q: ArrayLike,
    R: ArrayLike,
    N: ArrayLike | None,
    n: int,
    m: int,
    *,
    names: tuple[str, str, str] = ("Q", "R", "N"),
) -> tuple[Array, Array, Array]:
    qn, rn, nn = names
    Q = as_matrix(Q, qn, (n, n), symmetric=True, context=f"to match A ({n}, {n})")
    R = as_matrix(R, rn, (m, m), symmetric=True, context=f"to match B ({n}, {m})")
    if N is None:
        N = np.zeros((n, m))
    else:
        N_arr = np.asarray(N, dtype=float)
        if N_arr.ndim == 0 and n * m == 1:
            N_arr = N_arr.reshape(1, 1)
        N = as_matrix(N_arr, nn, (n, m), context=f"to match A ({n}, {n}) and B ({n}, {m})")
    return Q, R, N


def _sym(M: Array) -> Array:
    return 0.5 * (M + M.T)


def _gain(A: Array, B: Array, R: Array, N: Array, S: Array, gamma: float) -> Array:
    G = R + gamma * B.T @ S @ B
    return np.linalg.solve(G, N.T + gamma * B.T @ S @ A)


def dare_residual(
    A: ArrayLike,
    B: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    N: ArrayLike | None,
    S: ArrayLike,
    *,
    gamma: float = 1.0,
) -> float:
    r"""Relative residual of the discounted DARE (eq:starSstarK) at ``S``.

    The residual matrix is
    ``Q + gamma A^T S A - S - (N + gamma A^T S B)(R + gamma B^T S B)^{-1}(N^T + gamma B^T S A)``;
    its Frobenius norm is divided by
    ``max(1, ||S||, ||Q||, ||gamma A^T S A||)`` (Frobenius norms).

    Examples
    --------
    >>> from lqmpc.lqr import dare_residual
    >>> dare_residual(1.0, 1.0, 1.0, 2.0, None, 2.0)
    0.0
    """
    A, B = _system(A, B)
    n, m = B.shape
    g = check_gamma(gamma)
    Q, R, N = _weights(Q, R, N, n, m)
    S = as_matrix(S, "S", (n, n), symmetric=True, context=f"to match A {A.shape}")
    return _residual(A, B, Q, R, N, S, g)


def _residual(A: Array, B: Array, Q: Array, R: Array, N: Array, S: Array, gamma: float) -> float:
    G = R + gamma * B.T @ S @ B
    F = N + gamma * A.T @ S @ B
    AtSA = gamma * A.T @ S @ A
    try:
        res = Q + AtSA - S - F @ np.linalg.solve(G, F.T)
    except np.linalg.LinAlgError:
        return float("inf")
    scale = max(1.0, np.linalg.norm(S), np.linalg.norm(Q), np.linalg.norm(AtSA))
    return float(np.linalg.norm(res) / scale)


def _newton_refine(
    A: Array, B: Array, Q: Array, R: Array, N: Array, S: Array, gamma: float, steps: int = 2
) -> Array:
    """Polish ``S`` with Newton (Kleinman-Hewer) steps; keep a step only if it helps.

    One step solves the Stein equation
    ``X - g Acl^T X Acl = Q - N K - K^T N^T + K^T R K`` with ``Acl = A - B K`` at the
    current gain, i.e. evaluates the cost of the current policy exactly.
    """
    best, best_res = S, _residual(A, B, Q, R, N, S, gamma)
    for _ in range(steps):
        if best_res == 0.0:
            break
        try:
            K = _gain(A, B, R, N, best, gamma)
            Acl = np.sqrt(gamma) * (A - B @ K)
            rhs = Q - N @ K - K.T @ N.T + K.T @ R @ K
            X = _sym(sla.solve_discrete_lyapunov(Acl.T, rhs, method="direct"))
        except (np.linalg.LinAlgError, ValueError):
            break
        res = _residual(A, B, Q, R, N, X, gamma)
        if not np.isfinite(res) or res >= best_res:
            break
        best, best_res = X, res
    return best


def _reduced_pencil(As: Array, Bs: Array, Q: Array, R: Array, N: Array) -> tuple[Array, Array]:
    r"""Return the ``2n x 2n`` symplectic pencil ``(M, L)`` of the DARE on ``(As, Bs)``.

    The optimality conditions of the LQ problem for a mode ``v_{k+1} = lambda v_k``,
    ``v = [x; p; u]`` with costate ``p = S x``, read ``H v = lambda J v`` with

    ``H = [[A, 0, B], [-Q, I, -N], [N^T, 0, R]]``,
    ``J = [[I, 0, 0], [0, A^T, 0], [0, -B^T, 0]]``

    (state update, costate recursion, stationarity in ``u``). The ``m`` input columns are
    eliminated with an orthogonal complement of ``[B; -N; R]`` (Van Dooren's compression).
    """
    n, m = Bs.shape
    H = np.zeros((2 * n + m, 2 * n + m))
    J = np.zeros_like(H)
    H[:n, :n] = As
    H[:n, 2 * n :] = Bs
    H[n : 2 * n, :n] = -Q
    H[n : 2 * n, n : 2 * n] = np.eye(n)
    H[n : 2 * n, 2 * n :] = -N
    H[2 * n :, :n] = N.T
    H[2 * n :, 2 * n :] = R
    J[:n, :n] = np.eye(n)
    J[n : 2 * n, n : 2 * n] = As.T
    J[2 * n :, n : 2 * n] = -Bs.T
    cols = H[:, 2 * n :]
    Qf, Rf = np.linalg.qr(cols, mode="complete")
    diag = np.abs(np.diag(Rf)) if m else np.zeros(0)
    if m and diag.min() <= 1e-13 * max(1.0, np.linalg.norm(cols)):
        raise RiccatiError(
            "the stacked input columns [B; -N; R] are rank deficient: some input has "
            "neither an effect on the state nor a cost"
        )
    Q2 = Qf[:, m:]
    return Q2.T @ H[:, : 2 * n], Q2.T @ J[:, : 2 * n]


def _check_stabilizable(As: Array, Bs: Array) -> None:
    n = As.shape[0]
    for lam in np.linalg.eigvals(As):
        if abs(lam) < 1.0 - _UNIT_CIRCLE_TOL:
            continue
        pbh = np.hstack([As - lam * np.eye(n), Bs.astype(complex)])
        sv = np.linalg.svd(pbh, compute_uv=False)
        if sv[-1] <= 1e-10 * max(1.0, sv[0]):
            raise RiccatiError(
                "(sqrt(gamma) A, sqrt(gamma) B) is not stabilizable: the mode "
                f"{lam:.6g} (|.| = {abs(lam):.6g}) is uncontrollable, so no stabilizing "
                "solution exists"
            )


def _solution_from_subspace(
    U: NDArray[Any],
    A: Array,
    B: Array,
    Q: Array,
    R: Array,
    N: Array,
    gamma: float,
) -> tuple[Array, Array, float] | str:
    """Return ``(S, K, residual)`` from a basis ``[U1; U2]`` or a string saying why not."""
    n = A.shape[0]
    U1, U2 = U[:n], U[n:]
    if np.linalg.cond(U1) > 1e12:
        return "the first block of the invariant subspace is singular"
    X = np.linalg.solve(U1.T, U2.T).T  # U2 U1^{-1}
    scale = max(1.0, np.abs(X).max())
    if np.iscomplexobj(X):
        if np.abs(X.imag).max() > 1e-8 * scale:
            return "the subspace gives a complex solution"
        X = X.real
    if np.abs(X - X.T).max() > 1e-7 * scale:
        return "the subspace gives a non-symmetric solution"
    X = _sym(X)
    G = R + gamma * B.T @ X @ B
    if np.linalg.cond(G) > 1e12:
        return "R + gamma B^T S B is singular at this solution"
    X = _newton_refine(A, B, Q, R, N, X, gamma)
    res = _residual(A, B, Q, R, N, X, gamma)
    K = _gain(A, B, R, N, X, gamma)
    return X, K, res


# --------------------------------------------------------------------------- Riccati


def dlqr(
    A: ArrayLike,
    B: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    N: ArrayLike | None = None,
    *,
    gamma: float = 1.0,
) -> LQRSolution:
    r"""Solve the discounted infinite-horizon LQR problem (eq:starSstarK).

    Minimises ``sum_k gamma^k [s_k; a_k]^T [[Q, N], [N^T, R]] [s_k; a_k]`` subject to
    ``s_{k+1} = A s_k + B a_k`` over policies ``a = -K s``. ``S`` and ``K`` satisfy

    ``Q + gamma A^T S A = S + (N + gamma A^T S B) K`` and
    ``(R + gamma B^T S B) K = N^T + gamma B^T S A``.

    ``Q`` may be indefinite and ``N`` nonzero (as for the modified cost ``L_hat`` of
    eq:hatL:Detail). The solution is read off the stable deflating subspace of the
    symplectic pencil of ``(sqrt(gamma) A, sqrt(gamma) B)`` (ordered QZ, independent
    of ``scipy.linalg.solve_discrete_are``), then polished by Newton steps and verified.

    Parameters
    ----------
    A : array_like, shape (n, n)
        State matrix.
    B : array_like, shape (n, m)
        Input matrix.
    Q : array_like, shape (n, n)
        Symmetric state weight (``T`` in the paper); may be indefinite.
    R : array_like, shape (m, m)
        Symmetric input weight.
    N : array_like, shape (n, m), optional
        Cross weight; zero when omitted.
    gamma : float, keyword-only
        Discount factor in ``(0, 1]``.

    Returns
    -------
    LQRSolution
        ``K``, ``S``, ``closed_loop_eigvals`` (of ``A - B K``) and ``stabilizing``
        (spectral radius of ``sqrt(gamma)(A - B K)`` below one; always true here).

    Raises
    ------
    DimensionError, ParameterError
        Bad shapes, non-finite or non-symmetric weights, ``gamma`` outside ``(0, 1]``.
    RiccatiError
        No stabilizing solution: the scaled pair is not stabilizable, the pencil has
        eigenvalues on the unit circle, ``R + gamma B^T S B`` is not positive definite
        (the stationary point is not a minimum), or verification failed.

    Examples
    --------
    The scalar example of section "The LQR Case":

    >>> from lqmpc.lqr import dlqr
    >>> sol = dlqr(1.0, 1.0, 1.0, 2.0)
    >>> round(float(sol.S[0, 0]), 12), round(float(sol.K[0, 0]), 12)
    (2.0, 0.5)

    The wrong model ``A_hat = 2`` with ``T_hat = -5, N_hat = -2, R_hat = 2``:

    >>> round(float(dlqr(2.0, 1.0, -5.0, 2.0, -2.0).S[0, 0]), 10)
    7.0
    """
    A, B = _system(A, B)
    n, m = B.shape
    g = check_gamma(gamma)
    Q, R, N = _weights(Q, R, N, n, m)
    return _dlqr(A, B, Q, R, N, g)


def _dlqr(A: Array, B: Array, Q: Array, R: Array, N: Array, g: float) -> LQRSolution:
    n = A.shape[0]
    rg = np.sqrt(g)
    As, Bs = rg * A, rg * B
    _check_stabilizable(As, Bs)
    M, L = _reduced_pencil(As, Bs, Q, R, N)

    def inside(alpha: NDArray[Any], beta: NDArray[Any]) -> NDArray[np.bool_]:
        return np.abs(alpha) < np.abs(beta)

    try:
        _, _, alpha, beta, _, Z = sla.ordqz(M, L, sort=inside, output="real")
    except ValueError as exc:  # pragma: no cover - LAPACK reordering failure
        raise RiccatiError(f"ordered QZ of the symplectic pencil failed: {exc}") from exc
    mod_a, mod_b = np.abs(alpha), np.abs(beta)
    on_circle = np.abs(mod_a - mod_b) <= _UNIT_CIRCLE_TOL * np.maximum(mod_a, mod_b)
    if np.any(on_circle):
        lam = alpha[on_circle] / beta[on_circle]
        raise RiccatiError(
            "the symplectic pencil has eigenvalues on the unit circle "
            f"({np.array2string(lam, precision=6)}), so no stabilizing solution exists"
        )
    n_stable = int(np.count_nonzero(mod_a < mod_b))
    if n_stable != n:
        raise RiccatiError(
            f"the symplectic pencil has {n_stable} stable eigenvalues instead of {n}; "
            "no stabilizing solution exists"
        )
    out = _solution_from_subspace(Z[:, :n], A, B, Q, R, N, g)
    if isinstance(out, str):
        raise RiccatiError(f"no stabilizing solution: {out}")
    S, K, res = out
    G = R + g * B.T @ S @ B
    g_min = float(np.linalg.eigvalsh(_sym(G)).min())
    if g_min <= 0:
        raise RiccatiError(
            "R + gamma B^T S B is not positive definite at the stabilizing solution "
            f"(smallest eigenvalue {g_min:.3g}): the stationary policy is not a minimiser"
        )
    if res > _RESIDUAL_TOL:
        raise RiccatiError(f"DARE residual {res:.3g} too large; the problem is ill-conditioned")
    rho = float(np.abs(np.linalg.eigvals(rg * (A - B @ K))).max())
    if rho >= 1.0:
        raise RiccatiError(f"the computed solution is not stabilizing (spectral radius {rho:.6g})")
    eig = np.linalg.eigvals(A - B @ K)
    return LQRSolution(
        K=_frozen(K), S=_frozen(S), closed_loop_eigvals=eig, stabilizing=True, residual=res
    )


def _clusters(lam: NDArray[np.complex128], finite: NDArray[np.bool_]) -> list[list[int]]:
    """Group positions of numerically equal eigenvalues (all infinite ones together)."""
    groups: list[list[int]] = []
    reps: list[complex | None] = []
    for i, (val, fin) in enumerate(zip(lam, finite, strict=True)):
        placed = False
        for grp, rep in zip(groups, reps, strict=True):
            if rep is None and not fin:
                grp.append(i)
                placed = True
                break
            if rep is not None and fin and abs(val - rep) <= 1e-6 * max(1.0, abs(rep)):
                grp.append(i)
                placed = True
                break
        if not placed:
            groups.append([i])
            reps.append(complex(val) if fin else None)
    return groups


def dare_solutions(
    A: ArrayLike,
    B: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    N: ArrayLike | None = None,
    *,
    gamma: float = 1.0,
) -> list[DARESolution]:
    r"""Enumerate the real symmetric solutions of the discounted DARE (eq:hatShatK).

    Every solution ``S`` of the DARE spans, with ``[I; S]``, an ``n``-dimensional
    deflating subspace of the symplectic pencil of ``(sqrt(gamma) A, sqrt(gamma) B)``.
    This function reorders the complex generalized Schur form for each choice of ``n``
    eigenvalues (with multiplicities, closed under complex conjugation), and keeps the
    subspaces ``[U1; U2]`` with invertible ``U1`` giving a real symmetric
    ``S = U2 U1^{-1}`` with invertible ``R + gamma B^T S B`` and a verified residual.
    Duplicates are removed.

    When an eigenvalue is repeated without being defective, infinitely many invariant
    subspaces exist; only those spanned by Schur vectors are listed then.

    Parameters
    ----------
    A, B, Q, R, N, gamma
        As in :func:`dlqr`.

    Returns
    -------
    list of DARESolution
        Stabilizing solutions first, then by increasing spectral radius of the
        discounted closed loop.

    Raises
    ------
    ParameterError
        ``n > 8`` (the enumeration visits ``C(2n, n)`` subspaces).

    Examples
    --------
    The model DARE of the paper's scalar example has two solutions:

    >>> from lqmpc.lqr import dare_solutions
    >>> sols = dare_solutions(2.0, 1.0, -5.0, 2.0, -2.0)
    >>> [(round(float(s.S[0, 0]), 8), s.stabilizing) for s in sols]
    [(7.0, True), (2.0, False)]
    """
    A, B = _system(A, B)
    n, m = B.shape
    g = check_gamma(gamma)
    Q, R, N = _weights(Q, R, N, n, m)
    if n > _MAX_ENUM_STATES:
        raise ParameterError(
            f"A must have at most {_MAX_ENUM_STATES} states to enumerate DARE solutions; "
            f"got n = {n} (C(2n, n) = {math.comb(2 * n, n)} subspaces)"
        )
    rg = np.sqrt(g)
    M, L = _reduced_pencil(rg * A, rg * B, Q, R, N)
    AA, BB, Qz, Zz = sla.qz(M, L, output="complex")
    alpha, beta = np.diag(AA), np.diag(BB)
    finite = np.abs(beta) > 1e-12 * np.maximum(np.abs(alpha), 1.0)
    lam = np.where(finite, alpha / np.where(finite, beta, 1.0), np.inf)
    groups = _clusters(lam, finite)
    conj_of: list[int | None] = []
    for grp in groups:
        val = lam[grp[0]]
        if not finite[grp[0]]:
            conj_of.append(groups.index(grp))
            continue
        match = None
        for j, other in enumerate(groups):
            if finite[other[0]] and abs(lam[other[0]] - np.conj(val)) <= 1e-6 * max(1.0, abs(val)):
                match = j
                break
        conj_of.append(match)
    tgsen = sla.get_lapack_funcs("tgsen", (AA, BB))
    candidates: list[DARESolution] = []
    ranges = [range(len(grp) + 1) for grp in groups]
    for counts in itertools.product(*ranges):
        if sum(counts) != n:
            continue
        if any(c is None or counts[i] != counts[c] for i, c in enumerate(conj_of) if counts[i]):
            continue
        select = np.zeros(2 * n, dtype=np.int32)
        for grp, c in zip(groups, counts, strict=True):
            select[grp[:c]] = 1
        out_t = tgsen(select, AA, BB, Qz, Zz, ijob=0, lwork=1, liwork=1)
        if out_t[-1] != 0:
            continue
        Z_new = out_t[5]
        out = _solution_from_subspace(Z_new[:, :n], A, B, Q, R, N, g)
        if isinstance(out, str):
            continue
        S, K, res = out
        if res > _RESIDUAL_TOL:
            continue
        scale = max(1.0, np.abs(S).max())
        if any(np.abs(S - c.S).max() <= 1e-7 * scale for c in candidates):
            continue
        eig = np.linalg.eigvals(A - B @ K)
        rho = float(np.abs(rg * eig).max()) if n else 0.0
        candidates.append(
            DARESolution(
                S=_frozen(S),
                K=_frozen(K),
                closed_loop_eigvals=eig,
                stabilizing=bool(rho < 1.0),
                residual=res,
            )
        )
    candidates.sort(
        key=lambda c: (not c.stabilizing, float(np.abs(rg * c.closed_loop_eigvals).max()))
    )
    return candidates


def riccati_recursion(
    A: ArrayLike,
    B: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    N: ArrayLike | None,
    P_terminal: ArrayLike,
    horizon: int,
    *,
    gamma: float = 1.0,
) -> RiccatiRecursion:
    r"""Finite-horizon discounted Riccati recursion (dynamic programming of eq:VhatN:Definition).

    With ``P[horizon] = P_terminal`` and for ``k = horizon - 1, ..., 0``:

    ``K[k] = (R + gamma B^T P[k+1] B)^{-1} (N^T + gamma B^T P[k+1] A)``,
    ``P[k] = Q + gamma A^T P[k+1] A - (N + gamma A^T P[k+1] B) K[k]``.

    ``P[0]`` is the value matrix of the ``horizon``-stage problem with terminal cost
    ``s^T P_terminal s`` weighted by ``gamma^horizon``, and ``a = -K[0] s`` its first
    action, i.e. the policy of a linear MPC scheme without constraints.

    Parameters
    ----------
    A, B, Q, R, N
        As in :func:`dlqr` (``N`` may be ``None``).
    P_terminal : array_like, shape (n, n)
        Symmetric terminal weight (may be indefinite).
    horizon : int
        Number of stages, ``>= 0``.
    gamma : float, keyword-only
        Discount factor in ``(0, 1]``.

    Returns
    -------
    RiccatiRecursion
        ``P`` of shape ``(horizon + 1, n, n)`` and ``K`` of shape ``(horizon, m, n)``.

    Raises
    ------
    RiccatiError
        ``R + gamma B^T P B`` is not positive definite at some stage: the stage
        minimisation over ``a`` is unbounded.

    Examples
    --------
    >>> from lqmpc.lqr import riccati_recursion
    >>> rec = riccati_recursion(1.0, 1.0, 1.0, 2.0, None, 2.0, 3)
    >>> [round(float(k), 12) for k in rec.K[:, 0, 0]]
    [0.5, 0.5, 0.5]
    """
    A, B = _system(A, B)
    n, m = B.shape
    g = check_gamma(gamma)
    Q, R, N = _weights(Q, R, N, n, m)
    P_T = as_matrix(
        P_terminal, "P_terminal", (n, n), symmetric=True, context=f"to match A {A.shape}"
    )
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
        raise ParameterError(f"horizon must be a non-negative integer; got {horizon!r}")
    horizon = int(horizon)
    P = np.empty((horizon + 1, n, n))
    K = np.empty((horizon, m, n))
    P[horizon] = P_T
    for k in range(horizon - 1, -1, -1):
        Pn = P[k + 1]
        G = _sym(R + g * B.T @ Pn @ B)
        lam_min = float(np.linalg.eigvalsh(G).min()) if m else 1.0
        if lam_min <= 0:
            raise RiccatiError(
                f"R + gamma B^T P B is not positive definite at stage {k} (smallest "
                f"eigenvalue {lam_min:.3g}); the stage cost is unbounded below in a"
            )
        K[k] = np.linalg.solve(G, N.T + g * B.T @ Pn @ A)
        P[k] = _sym(Q + g * A.T @ Pn @ A - (N + g * A.T @ Pn @ B) @ K[k])
    return RiccatiRecursion(P=P, K=K)


# --------------------------------------------------------------------------- Q and L_hat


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
    A, B = _system(A, B)
    n, m = B.shape
    g = check_gamma(gamma)
    Q, R, N = _weights(Q, R, N, n, m)
    S = as_matrix(S, "S", (n, n), symmetric=True, context=f"to match A {A.shape}")
    Sig = _noise(Sigma, n, g)
    V0 = 0.0 if Sig is None or g == 1.0 else g / (1.0 - g) * float(np.trace(S @ Sig))
    H = np.block(
        [
            [Q + g * A.T @ S @ A, N + g * A.T @ S @ B],
            [N.T + g * B.T @ S @ A, R + g * B.T @ S @ B],
        ]
    )
    return QuadraticQ(H=_frozen(_sym(H)), V0=V0, n=n)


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
    A, B = _system(A, B)
    n, m = B.shape
    g = check_gamma(gamma)
    Q, R, N = _weights(Q, R, N, n, m)
    A_hat, B_hat = _model(A_hat, B_hat, n, m)
    Sig = _noise(Sigma, n, g)
    S = _dlqr(A, B, Q, R, N, g).S
    T_hat = _sym(Q + g * A.T @ S @ A - g * A_hat.T @ S @ A_hat)
    N_hat = N + g * A.T @ S @ B - g * A_hat.T @ S @ B_hat
    R_hat = _sym(R + g * B.T @ S @ B - g * B_hat.T @ S @ B_hat)
    const = 0.0 if Sig is None else g * float(np.trace(S @ Sig))
    return QuadraticCost(T=_frozen(T_hat), N=_frozen(N_hat), R=_frozen(R_hat), constant=const)


def _model(A_hat: ArrayLike, B_hat: ArrayLike, n: int | None, m: int | None) -> tuple[Array, Array]:
    """Validate a model pair, optionally against the true dimensions ``(n, m)``."""
    if n is not None:
        Ah = as_matrix(A_hat, "A_hat", (n, n), square=True, context=f"to match A ({n}, {n})")
    else:
        Ah = as_matrix(A_hat, "A_hat", square=True)
    Ah, Bh = _system(Ah, B_hat, a_name="A_hat", b_name="B_hat")
    if m is not None and Bh.shape[1] != m:
        raise DimensionError(f"B_hat must have shape ({n}, {m}) to match B; got {Bh.shape}")
    return Ah, Bh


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
    A_hat, B_hat = _model(A_hat, B_hat, None, None)
    n, m = B_hat.shape
    g = check_gamma(gamma)
    K = as_matrix(K, "K", (m, n), context=f"to match B_hat {B_hat.shape}")
    dS = as_matrix(dS, "dS", (n, n), symmetric=True, context=f"to match A_hat {A_hat.shape}")
    dR = as_matrix(dR, "dR", (m, m), symmetric=True, context=f"to match B_hat {B_hat.shape}")
    check_psd(dR, "dR", tol=1e-9)
    return _sym(np.block(_rotation_blocks(K, dS, dR, A_hat, B_hat, g)))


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
    A_hat, B_hat = _model(A_hat, B_hat, None, None)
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
        dS_v = _sym(np.asarray(dS.value))
        w, V = np.linalg.eigh(_sym(np.asarray(dR.value)))
        dR_v = _sym((V * np.clip(w, 0.0, None)) @ V.T)  # project solver noise onto dR >= 0
    rotated = _sym(W + np.block(_rotation_blocks(K, dS_v, dR_v, A_hat, B_hat, g)))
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
        dS=_frozen(dS_v),
        dR=_frozen(dR_v),
        rotated=_frozen(rotated),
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
    A_hat, B_hat = _model(A_hat, B_hat, None, None)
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
    P_v = np.zeros((n, n)) if P.value is None else _sym(np.asarray(P.value))
    rotated = _sym(W + np.block(_rotation_blocks(np.zeros((m, n)), P_v, zero, A_hat, B_hat, g)))
    min_eig = float(np.linalg.eigvalsh(rotated).min())
    ok = min_eig > margin
    return DissipativityResult(
        dissipative=ok, storage=_frozen(P_v) if ok else None, min_eig=min_eig, status=status
    )
