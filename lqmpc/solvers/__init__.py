"""QP solver backends behind one protocol, and the registry that knows them.

Each adapter is one module with a trailing underscore (``osqp_``, ``daqp_``, ``qpsolvers_``,
``riccati_``, ``activeset_``) so that it never shadows the real package. An adapter is
*persistent*: it is created once per problem kind (Vθ or Qθ) and keeps the solver's
workspace, so a new θ is a value update and a new state is a vector update, each
warm-started from the previous solution. :class:`~lqmpc.solvers.base.Backend` writes the
protocol down;
:data:`REGISTRY` is the single place a solver name is checked (:func:`resolve_solver`) and
that names the ``pip install`` of a missing one.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
from typing import Any

from ..exceptions import MissingDependencyError, OptionError
from .base import Backend, RawResult

__all__ = [
    "Backend",
    "RawResult",
    "BackendInfo",
    "REGISTRY",
    "BACKENDS",
    "available_backends",
    "resolve_solver",
    "make_backend",
    "check_options",
]


@dataclasses.dataclass(frozen=True)
class BackendInfo:
    """A registered backend: where its adapter lives and what it needs.

    Attributes
    ----------
    name : str
        The name ``LinearMPC(solver=...)`` takes.
    module, cls : str
        The adapter (``lqmpc.solvers.<module>.<cls>``).
    package : str
        The Python package the adapter imports.
    pip : str
        The command that installs it.
    forms : tuple of str
        QP forms the backend solves.
    default_for : tuple of str
        Forms for which ``solver="auto"`` picks it.
    """

    name: str
    module: str
    cls: str
    package: str
    pip: str
    forms: tuple[str, ...]
    default_for: tuple[str, ...] = ()


#: Every backend, by name. ``"qpsolvers:<name>"`` selects a solver of qpsolvers.
REGISTRY: dict[str, BackendInfo] = {
    "daqp": BackendInfo("daqp", "daqp_", "DaqpBackend", "daqp", "pip install daqp",
                        ("condensed",), ("condensed",)),
    "osqp": BackendInfo("osqp", "osqp_", "OsqpBackend", "osqp", "pip install osqp",
                        ("condensed", "sparse"), ("sparse",)),
    "qpsolvers": BackendInfo("qpsolvers", "qpsolvers_", "QpsolversBackend", "qpsolvers",
                             "pip install qpsolvers clarabel", ("condensed", "sparse")),
    "riccati": BackendInfo("riccati", "riccati_", "RiccatiBackend", "numpy", "pip install numpy",
                           ("sparse",)),
    "activeset": BackendInfo("activeset", "activeset_", "ActiveSetBackend", "numba",
                             "pip install numba", ("condensed",)),
}

#: Backend names accepted by :class:`lqmpc.LinearMPC` (``"qpsolvers:<name>"`` also works).
BACKENDS = tuple(REGISTRY)

_HINT = ("auto", *REGISTRY, "qpsolvers:<name>")


def available_backends() -> list[str]:
    """Names of the registered backends whose package is installed."""
    return [n for n, info in REGISTRY.items() if importlib.util.find_spec(info.package)]


def resolve_solver(solver: Any, form: str) -> str:
    """Check ``solver`` for a QP of ``form`` and return its resolved name.

    ``"auto"`` becomes the registered default for the form; ``"qpsolvers"`` means
    ``"qpsolvers:clarabel"``'s adapter with Clarabel.

    Raises
    ------
    OptionError
        An unknown name, a backend that cannot solve ``form``, or an unknown qpsolvers solver.
    MissingDependencyError
        The backend's package is not installed (the message names the ``pip install``).
    """
    if not isinstance(solver, str):
        raise OptionError(f"solver must be a string, one of {', '.join(_HINT)}; got {solver!r}")
    if solver == "auto":
        solver = next(n for n, info in REGISTRY.items() if form in info.default_for)
    base, _, sub = solver.partition(":")
    info = REGISTRY.get(base)
    if info is None or (sub and base != "qpsolvers") or (base == "qpsolvers" and ":" in solver
                                                         and not sub):
        raise OptionError(f"unknown solver {solver!r}; choose one of {', '.join(_HINT)}")
    if form not in info.forms:
        raise OptionError(
            f"solver {base!r} needs form={' or '.join(map(repr, info.forms))} "
            f"(it solves {'dense' if info.forms == ('condensed',) else 'these'} QPs); "
            f"got form={form!r}"
        )
    if importlib.util.find_spec(info.package) is None:
        raise MissingDependencyError(f"solver {base!r} is not installed: {info.pip}")
    if sub:
        import qpsolvers

        if sub not in qpsolvers.available_solvers:
            raise OptionError(
                f"unknown solver {solver!r}; installed qpsolvers solvers: "
                f"{', '.join(qpsolvers.available_solvers)}"
            )
    return solver


def make_backend(name: str, builder: Any, options: dict, is_q: bool) -> Backend:
    """Create the persistent adapter called ``name`` (see :func:`resolve_solver`)."""
    base, _, sub = name.partition(":")
    info = REGISTRY.get(base)
    if info is None:
        raise OptionError(f"unknown solver {name!r}; choose one of {', '.join(_HINT)}")
    cls = getattr(importlib.import_module(f"{__name__}.{info.module}"), info.cls)
    if base == "qpsolvers":
        return cls(builder, options, is_q, sub or "clarabel")
    return cls(builder, options, is_q)


def check_options(name: str, options: Any) -> dict:
    """Return ``options`` as a dict after checking them against backend ``name``'s settings.

    The daqp and osqp backends know their solver's settings and refuse any other key; the
    qpsolvers backend passes its options through to the chosen solver unchecked.

    Raises
    ------
    OptionError
        ``options`` is not a mapping with string keys, or names a setting the backend does
        not know (the message lists the known ones).
    """
    base = name.partition(":")[0]
    info = REGISTRY.get(base)
    if info is None:
        raise OptionError(f"unknown solver {name!r}; choose one of {', '.join(_HINT)}")
    return importlib.import_module(f"{__name__}.{info.module}").check_options(options)
