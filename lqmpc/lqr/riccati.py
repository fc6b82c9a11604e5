r"""Riccati equations of the discounted LQR problem (section "The LQR Case" of Gros & Zanon).

The stabilizing solution :func:`dlqr` (eq:starSstarK), every real solution of the DARE
:func:`dare_solutions` (eq:hatShatK), its residual :func:`dare_residual` and the
finite-horizon recursion :func:`riccati_recursion` (eq:VhatN:Definition). Conventions
(policy ``a = -K s``, discount on the scaled pair) are those of :mod:`lqmpc.lqr`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike, NDArray

from ..core.validation import as_matrix, check_gamma
from ..exceptions import ParameterError, RiccatiError
from ._common import Array, as_system, as_weights, frozen, sym

__all__ = [
    "LQRSolution",
    "DARESolution",
    "RiccatiRecursion",
    "dlqr",
    "dare_solutions",
    "dare_residual",
    "riccati_recursion",
]

#: Eigenvalues of the symplectic pencil closer than this (relative) to the unit circle
#: are treated as lying on it; a stabilizing solution then does not exist.
_UNIT_CIRCLE_TOL = 1e-7
#: Largest relative DARE residual accepted for a returned solution.
_RESIDUAL_TOL = 1e-8
#: Largest state dimension :func:`dare_solutions` enumerates (C(2n, n) subspaces).
_MAX_ENUM_STATES = 8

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


# --------------------------------------------------------------------------- helpers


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
    A, B = as_system(A, B)
    n, m = B.shape
    g = check_gamma(gamma)
    Q, R, N = as_weights(Q, R, N, n, m)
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
            X = sym(sla.solve_discrete_lyapunov(Acl.T, rhs, method="direct"))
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
    X = sym(X)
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
    A, B = as_system(A, B)
    n, m = B.shape
    g = check_gamma(gamma)
    Q, R, N = as_weights(Q, R, N, n, m)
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
    g_min = float(np.linalg.eigvalsh(sym(G)).min())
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
        K=frozen(K), S=frozen(S), closed_loop_eigvals=eig, stabilizing=True, residual=res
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
    A, B = as_system(A, B)
    n, m = B.shape
    g = check_gamma(gamma)
    Q, R, N = as_weights(Q, R, N, n, m)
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
                S=frozen(S),
                K=frozen(K),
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
    A, B = as_system(A, B)
    n, m = B.shape
    g = check_gamma(gamma)
    Q, R, N = as_weights(Q, R, N, n, m)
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
        G = sym(R + g * B.T @ Pn @ B)
        lam_min = float(np.linalg.eigvalsh(G).min()) if m else 1.0
        if lam_min <= 0:
            raise RiccatiError(
                f"R + gamma B^T P B is not positive definite at stage {k} (smallest "
                f"eigenvalue {lam_min:.3g}); the stage cost is unbounded below in a"
            )
        K[k] = np.linalg.solve(G, N.T + g * B.T @ Pn @ A)
        P[k] = sym(Q + g * A.T @ Pn @ A - (N + g * A.T @ Pn @ B) @ K[k])
    return RiccatiRecursion(P=P, K=K)
