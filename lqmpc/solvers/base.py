"""The backend protocol and its result type.

Every adapter returns a :class:`RawResult` whose duals follow the convention of
:mod:`lqmpc.mpc.qp`: ``P z + q + [I 0]ᵀ y_b + Cᵀ y_g = 0``, negative at an active lower
bound, positive at an active upper bound.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ..exceptions import OptionError

__all__ = ["RawResult", "Backend", "check_known"]


@dataclasses.dataclass
class RawResult:
    """What a backend returns: primal ``z``, duals ``y = (y_b, y_g)`` and a status."""

    z: NDArray[np.float64]
    y: NDArray[np.float64]
    status: str  # "optimal" | "infeasible" | "max_iter" | "failed"
    iterations: int
    solve_time: float
    message: str = ""
    #: the point solves the KKT system of its active set exactly (active-set solve or a
    #: successful polish); otherwise lqmpc refines it
    exact: bool = False


class Backend(Protocol):
    """A persistent QP adapter for one problem kind (Vθ or Qθ) of one builder.

    Created by :func:`lqmpc.solvers.make_backend` with ``(builder, options, is_q)``; keeps
    the solver's workspace between calls.
    """

    def solve(self, data: Any, vec: Any, warm: bool = True) -> RawResult:
        """Solve the QP of ``data``/``vec`` (warm-started from the previous solve if ``warm``)."""
        ...


def check_known(backend: str, options: Any, known: tuple[str, ...] | None) -> dict:
    """Return ``options`` as a dict, refusing keys outside ``known`` (None: any key).

    Raises
    ------
    OptionError
        ``options`` is not a mapping with string keys, or names an unknown setting (the
        message lists the known ones).
    """
    if options is None:
        return {}
    if not isinstance(options, dict) or not all(isinstance(k, str) for k in options):
        raise OptionError(f"solver_options must be a dict of setting names; got {options!r}")
    if known is not None:
        unknown = sorted(set(options) - set(known))
        if unknown:
            raise OptionError(
                f"solver_options: unknown {backend} setting(s) {unknown}; known: "
                f"{', '.join(known)}"
            )
    return dict(options)
