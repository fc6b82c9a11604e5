"""Dense linear algebra of the learning rules: the regularised Cholesky factor of a Hessian."""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ParameterError

__all__ = ["regularised_cholesky", "potrs"]

Array = NDArray[np.float64]


def regularised_cholesky(
    H: Array, *, beta: float = 1e-3, growth: float = 1.05, max_tries: int = 1000
) -> tuple[Array, float]:
    """Cholesky factor of ``H + τI`` with the smallest ``τ`` found by Nocedal & Wright Alg. 3.3.

    ``τ = 0`` is tried first when ``min(diag H) > 0``, otherwise ``τ = −min(diag H) + β``; on
    failure ``τ ← max(growth·τ, β)``.

    Returns
    -------
    L : ndarray
        Lower-triangular factor, ``L Lᵀ = H + τ I`` (Fortran-ordered, upper part zero).
    tau : float
        The shift used.

    Raises
    ------
    ParameterError
        ``H`` is not finite or no shift worked within ``max_tries``.
    """
    H = np.asarray(H, dtype=float)
    if not np.isfinite(H).all():
        raise ParameterError("the Hessian contains NaN or inf")
    dmin = float(H.diagonal().min()) if H.size else 1.0
    tau = 0.0 if dmin > 0 else -dmin + beta
    potrf = _lapack().dpotrf
    step = H.shape[0] + 1
    for _ in range(max_tries):
        M = np.array(H, order="F")
        if tau != 0.0:  # adding 0 changes no entry (the diagonal is then > 0)
            M.T.flat[::step] += tau
        c, info = potrf(M, lower=1, clean=1, overwrite_a=1)
        if info == 0:
            return c, tau
        tau = max(growth * tau, beta)
    raise ParameterError(f"could not make the Hessian positive definite in {max_tries} shifts")


@functools.cache
def _lapack():
    from scipy.linalg import lapack

    return lapack


def potrs(L: Array, b: Array) -> Array:
    """Solve ``L Lᵀ x = b`` with the factor of :func:`regularised_cholesky` (LAPACK dpotrs)."""
    x, info = _lapack().dpotrs(L, b, lower=1)
    if info != 0:  # pragma: no cover - only for invalid arguments
        raise ParameterError(f"LAPACK dpotrs failed (info={info})")
    return x


