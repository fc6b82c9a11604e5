"""Helpers shared by the modules of :mod:`lqmpc.lqr`: input checks and small array utilities.

Private to the package: the names are public so that the sibling modules import them
without reaching into each other's internals.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.validation import as_matrix
from ..exceptions import DimensionError

__all__ = ["Array", "frozen", "sym", "as_system", "as_weights", "as_model"]

Array = NDArray[np.float64]


def frozen(x: ArrayLike) -> Array:
    """Return a read-only float copy of ``x`` (the arrays held by the result classes)."""
    arr = np.array(x, dtype=float, copy=True)
    arr.setflags(write=False)
    return arr


def sym(M: Array) -> Array:
    """Return the symmetric part ``(M + M^T) / 2``."""
    return 0.5 * (M + M.T)


def as_system(
    A: ArrayLike, B: ArrayLike, *, a_name: str = "A", b_name: str = "B"
) -> tuple[Array, Array]:
    """Validate a pair ``(A, B)``: ``A`` square, ``B`` with as many rows (a scalar if n = 1)."""
    A = as_matrix(A, a_name, square=True)
    n = A.shape[0]
    B_arr = np.asarray(B, dtype=float) if not isinstance(B, np.ndarray) else B
    if np.ndim(B_arr) < 2 and n == 1:
        B_arr = np.reshape(B_arr, (1, -1))
    B = as_matrix(B_arr, b_name, (n, None), context=f"to match {a_name} {A.shape}")
    return A, B


def as_weights(
    Q: ArrayLike,
    R: ArrayLike,
    N: ArrayLike | None,
    n: int,
    m: int,
    *,
    names: tuple[str, str, str] = ("Q", "R", "N"),
) -> tuple[Array, Array, Array]:
    """Validate the stage weights ``Q`` (n x n), ``R`` (m x m) and ``N`` (n x m, zero if None)."""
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


def as_model(
    A_hat: ArrayLike, B_hat: ArrayLike, n: int | None, m: int | None
) -> tuple[Array, Array]:
    """Validate a model pair, optionally against the true dimensions ``(n, m)``."""
    if n is not None:
        Ah = as_matrix(A_hat, "A_hat", (n, n), square=True, context=f"to match A ({n}, {n})")
    else:
        Ah = as_matrix(A_hat, "A_hat", square=True)
    Ah, Bh = as_system(Ah, B_hat, a_name="A_hat", b_name="B_hat")
    if m is not None and Bh.shape[1] != m:
        raise DimensionError(f"B_hat must have shape ({n}, {m}) to match B; got {Bh.shape}")
    return Ah, Bh
