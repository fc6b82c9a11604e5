r"""Learning-rate schedules as objects: ``count -> factor`` callables (immutable NamedTuples).

A schedule is any callable of the number of updates taken before (0-based) that returns a
positive float; these are picklable and compare by value, so a rule holding one checkpoints
exactly. Pass one as the ``learning_rate`` of a rule (``rules.sgd(InverseTime(1e3, 1e-3))``)
or chain :func:`lqmpc.learning.rules.scale_by_schedule` after a rule.

Examples
--------
>>> from lqmpc.learning.schedules import ExponentialDecay, WarmupCosine
>>> ExponentialDecay(1.0, 0.5, 100)(200)
0.25
>>> round(WarmupCosine(1.0, warmup=10, steps=110)(60), 3)
0.5
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from ..exceptions import ParameterError

__all__ = [
    "Schedule",
    "Constant",
    "InverseTime",
    "inverse_time",
    "ExponentialDecay",
    "WarmupCosine",
]

#: A learning-rate schedule: updates taken before -> factor.
Schedule = Callable[[int], float]


def _positive(value: float, name: str) -> float:
    v = float(value)
    if not (np.isfinite(v) and v > 0):
        raise ParameterError(f"{name} must be finite and > 0; got {value!r}")
    return v


class Constant(NamedTuple):
    """``count -> value``."""

    value: float

    def __call__(self, count: int) -> float:
        """Return the factor at update ``count``."""
        del count
        return self.value


class InverseTime(NamedTuple):
    """The Robbins–Monro schedule ``count -> scale / (1 + count/κ)`` (a callable).

    ``Σ_k 1/(1 + k/κ)`` diverges and ``Σ_k 1/(1 + k/κ)²`` converges, the conditions of a
    stochastic-approximation step size; κ is the length of the initial phase at full step.
    """

    kappa: float
    scale: float = 1.0

    def __call__(self, count: int) -> float:
        """Return the factor at update ``count`` (0-based)."""
        return self.scale / (1.0 + count / self.kappa)


def inverse_time(kappa: float, scale: float = 1.0) -> InverseTime:
    """Return the schedule ``count -> scale / (1 + count/κ)`` (see :class:`InverseTime`).

    Examples
    --------
    >>> inverse_time(1000.0)(3000)
    0.25
    """
    return InverseTime(_positive(kappa, "kappa"), _positive(scale, "scale"))


class ExponentialDecay(NamedTuple):
    """``count -> init · rate^(count / steps)`` (``rate`` in (0, 1]), floored at ``floor``."""

    init: float
    rate: float
    steps: float
    floor: float = 0.0

    def __call__(self, count: int) -> float:
        """Return the factor at update ``count``."""
        return max(self.init * self.rate ** (count / self.steps), self.floor)


class WarmupCosine(NamedTuple):
    """Linear warm-up over ``warmup`` updates, then a cosine decay to ``floor`` at ``steps``.

    ``count < warmup``: ``peak · (count + 1)/warmup``; then
    ``floor + ½(peak − floor)(1 + cos(π t))`` with ``t = (count − warmup)/(steps − warmup)``
    clipped to ``[0, 1]``.
    """

    peak: float
    warmup: int
    steps: int
    floor: float = 0.0

    def __call__(self, count: int) -> float:
        """Return the factor at update ``count``."""
        if count < self.warmup:
            return self.peak * (count + 1) / self.warmup
        span = max(self.steps - self.warmup, 1)
        t = min(max((count - self.warmup) / span, 0.0), 1.0)
        return self.floor + 0.5 * (self.peak - self.floor) * (1.0 + math.cos(math.pi * t))
