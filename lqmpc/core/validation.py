"""Shape and value checks used at every public boundary.

Messages always name the offending argument, the expected shape and the shape found,
e.g. ``B must have shape (2, 1) to match A (2, 2); got (1, 2)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import DimensionError, OptionError, ParameterError

__all__ = [
    "reject_complex",
    "is_finite_vector",
    "all_finite",
    "check_choice",
    "as_matrix",
    "as_vector",
    "as_scalar",
    "check_symmetric",
    "check_psd",
    "check_gamma",
]


def reject_complex(value: object, name: str) -> None:
    """Raise :class:`ParameterError` if ``value`` holds complex numbers.

    ``numpy.asarray(z, dtype=float)`` would silently drop the imaginary part.
    """
    if isinstance(value, complex) or (
        getattr(value, "dtype", None) is not None and np.iscomplexobj(value)
    ):
        raise ParameterError(f"{name} must be real; got complex values")
    if isinstance(value, (list, tuple)) and value and np.iscomplexobj(np.asarray(value)):
        raise ParameterError(f"{name} must be real; got complex values")


def _as_float_array(value: ArrayLike, name: str) -> NDArray[np.float64]:
    reject_complex(value, name)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{name} must be numeric; got {type(value).__name__}") from exc
    return arr


def _check_finite(arr: NDArray[np.float64], name: str) -> None:
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} must be finite; it contains NaN or inf")


def as_matrix(
    value: ArrayLike,
    name: str,
    shape: tuple[int | None, int | None] | None = None,
    *,
    square: bool = False,
    symmetric: bool = False,
    finite: bool = True,
    context: str = "",
    atleast_2d: bool = True,
) -> NDArray[np.float64]:
    """Return ``value`` as a finite float matrix, checking its shape.

    Parameters
    ----------
    value : array_like
        The matrix. Scalars and 1-D arrays are promoted only when ``atleast_2d``
        is true and the requested shape makes the promotion unambiguous (a scalar
        becomes ``(1, 1)``).
    name : str
        Argument name used in error messages.
    shape : tuple of (int or None), optional
        Expected shape; ``None`` entries are free.
    square, symmetric : bool
        Require a square / symmetric matrix (symmetry to a relative 1e-10).
    finite : bool
        Reject NaN and inf.
    context : str
        Appended to the shape message, e.g. ``"to match A (2, 2)"``.
    atleast_2d : bool
        Promote a scalar to a ``(1, 1)`` matrix.

    Returns
    -------
    ndarray
        A float64 copy-free view when possible.

    Raises
    ------
    DimensionError
        Wrong number of dimensions or wrong shape.
    ParameterError
        Non-numeric, non-finite or non-symmetric values.
    """
    arr = _as_float_array(value, name)
    if atleast_2d and arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim != 2:
        raise DimensionError(f"{name} must be a 2-D array; got {arr.ndim}-D with shape {arr.shape}")
    if shape is not None:
        ok = all(s is None or s == f for s, f in zip(shape, arr.shape, strict=True))
        if not ok:
            want = tuple("?" if s is None else s for s in shape)
            ctx = f" {context}" if context else ""
            raise DimensionError(
                f"{name} must have shape {want}{ctx}; got {arr.shape}".replace("'?'", "?")
            )
    if (square or symmetric) and arr.shape[0] != arr.shape[1]:
        raise DimensionError(f"{name} must be square; got shape {arr.shape}")
    if finite:
        _check_finite(arr, name)
    if symmetric:
        check_symmetric(arr, name)
    return arr


def as_vector(
    value: ArrayLike,
    name: str,
    size: int | None = None,
    *,
    finite: bool = True,
    context: str = "",
) -> NDArray[np.float64]:
    """Return ``value`` as a finite 1-D float vector of length ``size``.

    A scalar is accepted when ``size`` is 1 (or free); a ``(n, 1)`` or ``(1, n)`` array is
    flattened. Anything else of the wrong size raises :class:`DimensionError`.
    """
    arr = _as_float_array(value, name)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    elif arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    if arr.ndim != 1:
        raise DimensionError(f"{name} must be a vector; got an array of shape {arr.shape}")
    if size is not None and arr.shape[0] != size:
        ctx = f" {context}" if context else ""
        raise DimensionError(f"{name} must have length {size}{ctx}; got {arr.shape[0]}")
    if finite:
        _check_finite(arr, name)
    return arr


def is_finite_vector(value: object, n: int) -> bool:
    """Whether ``value`` is already what ``as_vector(value, name, n)`` returns (itself).

    A cheap test for hot paths that may then skip :func:`as_vector`: an exact
    ``numpy.ndarray`` of dtype float64, shape ``(n,)``, every entry finite.
    """
    return (type(value) is np.ndarray and value.dtype == np.float64  # type: ignore[union-attr]
            and value.shape == (n,) and all_finite(value))  # type: ignore[union-attr]


def all_finite(v: NDArray[np.float64]) -> bool:
    """Whether every entry of the float vector ``v`` is finite (no NaN, no ±inf).

    A short vector is tested entry by entry in Python (a few times faster than numpy's
    ``isfinite(v).all()`` for the states and inputs of a solve), a long one by numpy.
    """
    if v.size <= 32:
        return all(map(math.isfinite, v.tolist()))
    return bool(np.isfinite(v).all())


def as_scalar(value: ArrayLike, name: str, *, finite: bool = True) -> float:
    """Return ``value`` as a Python float, rejecting arrays with more than one entry."""
    arr = _as_float_array(value, name)
    if arr.size != 1:
        raise DimensionError(f"{name} must be a scalar; got an array of shape {arr.shape}")
    if finite:
        _check_finite(arr, name)
    return float(arr.reshape(()))


def check_symmetric(M: NDArray[np.float64], name: str, *, rtol: float = 1e-10) -> None:
    """Raise :class:`ParameterError` unless ``M`` is symmetric to relative ``rtol``."""
    scale = max(1.0, float(np.max(np.abs(M)))) if M.size else 1.0
    if M.shape[0] != M.shape[1] or np.max(np.abs(M - M.T), initial=0.0) > rtol * scale:
        raise ParameterError(f"{name} must be symmetric")


def check_psd(
    M: NDArray[np.float64], name: str, *, strict: bool = False, tol: float = 1e-10
) -> float:
    """Check that symmetric ``M`` is positive semi-definite (definite if ``strict``).

    Returns
    -------
    float
        The smallest eigenvalue.
    """
    lam_min = float(np.linalg.eigvalsh(M).min()) if M.size else 0.0
    scale = max(1.0, float(np.max(np.abs(M)))) if M.size else 1.0
    if strict and lam_min <= tol * scale:
        raise ParameterError(
            f"{name} must be positive definite; its smallest eigenvalue is {lam_min:.3g}"
        )
    if not strict and lam_min < -tol * scale:
        raise ParameterError(
            f"{name} must be positive semi-definite; its smallest eigenvalue is {lam_min:.3g}"
        )
    return lam_min


def check_gamma(gamma: float, name: str = "gamma") -> float:
    """Return ``gamma`` as float after checking ``0 < gamma <= 1``."""
    g = as_scalar(gamma, name)
    if not 0.0 < g <= 1.0:
        raise ParameterError(f"{name} must lie in (0, 1]; got {g}")
    return g


def check_choice(value: str, name: str, choices: Sequence[str]) -> str:
    """Raise :class:`~lqmpc.exceptions.OptionError` unless ``value`` is one of ``choices``."""
    if value not in choices:
        options = ", ".join(map(repr, choices))
        raise OptionError(f"unknown {name} {value!r}; choose one of {options}")
    return value
