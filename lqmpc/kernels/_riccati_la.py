"""Small dense linear algebra of the Riccati kernels, without temporaries (numba-friendly).

Cholesky factorisation and solves, matrix-vector and matrix-matrix products written as
plain loops: :mod:`lqmpc.kernels.riccati` compiles them with numba (inlined into its
kernels, see ``HELPERS``) and runs them as they are in its numpy twins. ``_mvs``,
``_chol_stage`` and ``_chol_cols`` index a stage ``k`` of an (N, ·, ·) array in place
(no array views inside the stage loops).
"""

from __future__ import annotations

import numpy as np

__all__: list[str] = []


def _chol_solve_mat(M, X, L):
    """Cholesky ``M = L Lᵀ`` into ``L``; overwrite ``X`` with ``M⁻¹ X``. False if not ≻ 0."""
    n = M.shape[0]
    for j in range(n):
        acc = M[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not acc > 0.0 or not np.isfinite(acc):
            return False
        d = np.sqrt(acc)
        L[j, j] = d
        for i in range(j + 1, n):
            acc = M[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / d
    _chol_apply(L, X)
    return True


def _chol_apply(L, X):
    """Overwrite the columns of ``X`` with ``(L Lᵀ)⁻¹ X``."""
    n = L.shape[0]
    for c in range(X.shape[1]):
        for i in range(n):
            acc = X[i, c]
            for k in range(i):
                acc -= L[i, k] * X[k, c]
            X[i, c] = acc / L[i, i]
        for i in range(n - 1, -1, -1):
            acc = X[i, c]
            for k in range(i + 1, n):
                acc -= L[k, i] * X[k, c]
            X[i, c] = acc / L[i, i]


def _mv(M, v, out, alpha, trans):
    """``out ← out + α M v`` (``Mᵀ v`` with ``trans``), without temporaries."""
    if trans:
        for j in range(M.shape[1]):
            acc = 0.0
            for i in range(M.shape[0]):
                acc += M[i, j] * v[i]
            out[j] += alpha * acc
    else:
        for i in range(M.shape[0]):
            acc = 0.0
            for j in range(M.shape[1]):
                acc += M[i, j] * v[j]
            out[i] += alpha * acc


def _mm(M, X, out, alpha, beta, trans):
    """``out ← β·out + α M X`` (``Mᵀ X`` with ``trans``), without temporaries."""
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            acc = 0.0
            if trans:
                for k in range(M.shape[0]):
                    acc += M[k, i] * X[k, j]
            else:
                for k in range(M.shape[1]):
                    acc += M[i, k] * X[k, j]
            out[i, j] = beta * out[i, j] + alpha * acc


def _mvs(M, k, v, kv, out, ko, alpha, trans):
    """``out[ko] ← out[ko] + α M[k] v[kv]`` (``M[k]ᵀ`` with ``trans``), indexing in place.

    The stage-indexed form of ``_mv`` (the same arithmetic): no array views inside the
    stage loops, whose construction costs more than the 2×2 products of a small model.
    """
    if trans:
        for j in range(M.shape[2]):
            acc = 0.0
            for i in range(M.shape[1]):
                acc += M[k, i, j] * v[kv, i]
            out[ko, j] += alpha * acc
    else:
        for i in range(M.shape[1]):
            acc = 0.0
            for j in range(M.shape[2]):
                acc += M[k, i, j] * v[kv, j]
            out[ko, i] += alpha * acc


def _chol_stage(M, L, k):
    """Cholesky ``M = L[k] L[k]ᵀ`` (lower triangle of ``L[k]``). False if not ≻ 0."""
    n = M.shape[0]
    for j in range(n):
        acc = M[j, j]
        for q in range(j):
            acc -= L[k, j, q] * L[k, j, q]
        if not acc > 0.0 or not np.isfinite(acc):
            return False
        d = np.sqrt(acc)
        L[k, j, j] = d
        for i in range(j + 1, n):
            acc = M[i, j]
            for q in range(j):
                acc -= L[k, i, q] * L[k, j, q]
            L[k, i, j] = acc / d
    return True


def _chol_cols(L, k, X, kx):
    """Overwrite the columns of ``X[kx]`` with ``(L[k] L[k]ᵀ)⁻¹ X[kx]`` (``_chol_apply``)."""
    n = L.shape[1]
    for c in range(X.shape[2]):
        for i in range(n):
            acc = X[kx, i, c]
            for q in range(i):
                acc -= L[k, i, q] * X[kx, q, c]
            X[kx, i, c] = acc / L[k, i, i]
        for i in range(n - 1, -1, -1):
            acc = X[kx, i, c]
            for q in range(i + 1, n):
                acc -= L[k, q, i] * X[kx, q, c]
            X[kx, i, c] = acc / L[k, i, i]
