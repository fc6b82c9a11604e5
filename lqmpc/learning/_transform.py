"""The base of the learning rules: :class:`GradientTransformation`, empty and count states."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ParameterError
from .schedules import Schedule

__all__ = ["GradientTransformation", "EmptyState", "ScaleState", "lr_at", "check_lr"]

Array = NDArray[np.float64]


class GradientTransformation(NamedTuple):
    """A learning rule: a pure ``init``/``update`` pair.

    Attributes
    ----------
    init : callable
        ``init(params) -> state``.
    update : callable
        ``update(updates, state, params=None, hessian=None) -> (updates, state)``. ``hessian``
        is the Hessian (or an approximation) of the loss whose gradient the chain received;
        rules that do not need it ignore it.
    spec : dict or None
        What the rule is, for backends that implement it natively (the compiled loop of
        ``QLearning(backend="compiled")``): ``{"name": "sgd", "learning_rate": α}`` from
        :func:`sgd`, ``{"name": "newton", "learning_rate", "beta", "averaging", "growth"}``
        from :func:`newton`, ``{"name": "chain", "transforms": (...)}`` from :func:`chain`,
        ``{"name": "skip_nonfinite"}`` from :func:`skip_nonfinite`; None for other rules. It
        describes ``update``: a rule whose ``update`` is replaced (``_replace(update=...)``)
        must drop it.
    """

    init: Callable[[Array], Any]
    update: Callable[..., tuple[Array, Any]]
    spec: dict[str, Any] | None = None


class EmptyState(NamedTuple):
    """State of a stateless rule."""

    __module__ = "lqmpc.learning.rules"  # its public home (pickles, checkpoints)


class ScaleState(NamedTuple):
    """Number of updates taken (drives schedules)."""

    __module__ = "lqmpc.learning.rules"  # its public home (pickles, checkpoints)

    count: int


def lr_at(learning_rate: float | Schedule, count: int) -> float:
    """Return the learning rate (a number or a schedule) at update ``count``."""
    return float(learning_rate(count) if callable(learning_rate) else learning_rate)


def check_lr(learning_rate: float | Schedule, name: str = "learning_rate") -> None:
    """Raise :class:`ParameterError` unless ``learning_rate`` is a schedule or a positive number."""
    if callable(learning_rate):
        return
    lr = float(learning_rate)
    if not np.isfinite(lr) or lr <= 0:
        raise ParameterError(f"{name} must be a positive finite number; got {learning_rate!r}")

