"""The package's one numba switch.

Every compiled kernel of :mod:`lqmpc.kernels` is decorated with :func:`njit` and has a numpy
twin with the same semantics (tested against it). :data:`HAVE_NUMBA` says whether numba
imported; without it :func:`njit` returns ``None`` in place of the kernel, and each module
binds its public name to the numpy twin instead.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["HAVE_NUMBA", "njit", "numba"]

try:  # pragma: no cover - the branch depends on the installation
    import numba

    HAVE_NUMBA = True
except Exception:  # noqa: BLE001 - a missing or broken numba: the numpy twins are used
    numba = None
    HAVE_NUMBA = False


def njit(fn: Callable[..., Any]) -> Callable[..., Any] | None:
    """``numba.njit(cache=True, nogil=True)(fn)``, or None without numba."""
    if not HAVE_NUMBA:
        return None
    return numba.njit(cache=True, nogil=True)(fn)
