r"""Exploration strategies: ``init(seed) -> state`` and ``sample(u0, state, lb, ub) -> (a, state)``.

The state is a NamedTuple holding a :class:`numpy.random.Generator` (advanced in place, as
Gymnasium does with ``np_random``) and a counter of exploratory moves; it pickles exactly, so a
checkpointed run resumes with the same random stream.

``epsilon_greedy`` is the strategy of the paper's evaporation example (section "Evaporation
Process"): with probability ``1 − ε`` the greedy action ``u0⋆ = πθ(s)`` (``eq:ENMPC:Policy``),
otherwise ``a = sat(u0⋆ + e, u_l, u_u)`` with ``e ~ N(0, σ² I)``.

Examples
--------
>>> import numpy as np
>>> from lqmpc.learning.exploration import epsilon_greedy
>>> ex = epsilon_greedy(epsilon=1.0, scale=0.1)
>>> state = ex.init(0)
>>> a, state = ex.sample(np.array([0.95]), state, np.array([-1.0]), np.array([1.0]))
>>> bool(-1.0 <= a[0] <= 1.0), state.moves
(True, 1)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import ParameterError

__all__ = ["Exploration", "ExplorationState", "no_exploration", "epsilon_greedy", "gaussian"]

Array = NDArray[np.float64]


class ExplorationState(NamedTuple):
    """Random stream and number of exploratory moves so far."""

    rng: np.random.Generator
    moves: int


class Exploration(NamedTuple):
    """An exploration strategy (pure ``init``/``sample`` pair)."""

    init: Callable[[Any], ExplorationState]
    sample: Callable[[Array, ExplorationState, Array, Array], tuple[Array, ExplorationState]]
    name: str = "none"


def _init(seed: int | np.random.SeedSequence | None) -> ExplorationState:
    return ExplorationState(np.random.default_rng(seed), 0)


def no_exploration() -> Exploration:
    """Greedy policy ``a = πθ(s)`` (the paper's linear example)."""

    def sample(u0, state, lb, ub):
        return np.clip(u0, lb, ub), state

    return Exploration(_init, sample, "none")


def _scale(scale: ArrayLike) -> Array:
    sc = np.asarray(scale, dtype=float)
    if np.any(~np.isfinite(sc)) or np.any(sc < 0):
        raise ParameterError(f"scale must be finite and ≥ 0; got {scale!r}")
    return sc


def epsilon_greedy(epsilon: float = 0.1, scale: ArrayLike = 1.0) -> Exploration:
    """ε-greedy with a saturated Gaussian perturbation (the evaporation example).

    Parameters
    ----------
    epsilon : float
        Probability of an exploratory move (paper: 0.1).
    scale : float or array_like
        Standard deviation of ``e`` per input (paper: 1).
    """
    eps = float(epsilon)
    if not 0.0 <= eps <= 1.0:
        raise ParameterError(f"epsilon must lie in [0, 1]; got {epsilon!r}")
    sc = _scale(scale)

    def sample(u0, state, lb, ub):
        rng = state.rng
        if rng.random() < eps:
            a = np.clip(u0 + sc * rng.standard_normal(u0.shape), lb, ub)
            return a, ExplorationState(rng, state.moves + 1)
        return np.clip(u0, lb, ub), state

    return Exploration(_init, sample, "epsilon-greedy")


def gaussian(scale: ArrayLike = 0.1) -> Exploration:
    """Saturated Gaussian perturbation at every step, ``a = sat(u0⋆ + e)``, ``e ~ N(0, σ²I)``.

    The deterministic policy gradient (``eq:PiGrad``) needs ``a ≠ πθ(s)`` to fit its
    compatible critic; this is the usual choice there.
    """
    sc = _scale(scale)

    def sample(u0, state, lb, ub):
        a = np.clip(u0 + sc * state.rng.standard_normal(u0.shape), lb, ub)
        return a, ExplorationState(state.rng, state.moves + 1)

    return Exploration(_init, sample, "gaussian")
