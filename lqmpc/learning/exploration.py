r"""Exploration strategies: ``init(seed) -> state`` and ``sample(u0, state, lb, ub) -> (a, state)``.

Strategies: none (greedy), ε-greedy with a saturated Gaussian (the paper's evaporator),
Gaussian at every step, Ornstein–Uhlenbeck (temporally correlated noise) and step-wise
(a perturbation held for several steps, which excites the slow modes a white perturbation
averages out).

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

__all__ = [
    "Exploration",
    "ExplorationState",
    "NoiseState",
    "no_exploration",
    "epsilon_greedy",
    "gaussian",
    "ornstein_uhlenbeck",
    "stepwise",
]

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

    sample.spec = {"name": "none"}  # type: ignore[attr-defined]  # read by the compiled loop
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

    sample.spec = {"name": "epsilon-greedy", "epsilon": eps, "scale": sc}  # type: ignore[attr-defined]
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

    sample.spec = {"name": "gaussian", "scale": sc}  # type: ignore[attr-defined]
    return Exploration(_init, sample, "gaussian")


class NoiseState(NamedTuple):
    """State of the correlated strategies: stream, moves, the current perturbation, its age."""

    rng: np.random.Generator
    moves: int
    noise: Array | None
    age: int


def _init_noise(seed: int | np.random.SeedSequence | None) -> NoiseState:
    return NoiseState(np.random.default_rng(seed), 0, None, 0)


def ornstein_uhlenbeck(scale: ArrayLike = 0.1, *, theta: float = 0.15) -> Exploration:
    r"""Ornstein–Uhlenbeck perturbation: ``e₊ = (1 − θ) e + σ ξ``, ``a = sat(u0⋆ + e)``.

    ``ξ ~ N(0, I)``; the stationary standard deviation is ``σ/√(1 − (1 − θ)²)`` (≈ 1.9 σ for
    the default θ = 0.15) and the correlation time ``1/θ`` steps. ``e₀ = 0``.

    Parameters
    ----------
    scale : float or array_like
        ``σ`` per input.
    theta : float
        Mean reversion in ``(0, 1]`` (1: white Gaussian noise).

    Examples
    --------
    >>> import numpy as np
    >>> ex = ornstein_uhlenbeck(0.1)
    >>> state = ex.init(0)
    >>> a, state = ex.sample(np.array([0.0]), state, np.array([-1.0]), np.array([1.0]))
    >>> state.moves, state.noise.shape
    (1, (1,))
    """
    sc = _scale(scale)
    if not 0.0 < theta <= 1.0:
        raise ParameterError(f"theta must lie in (0, 1]; got {theta!r}")

    def sample(u0, state, lb, ub):
        e = np.zeros(u0.shape) if state.noise is None else state.noise
        e = (1.0 - theta) * e + sc * state.rng.standard_normal(u0.shape)
        return np.clip(u0 + e, lb, ub), NoiseState(state.rng, state.moves + 1, e, 0)

    sample.spec = {"name": "ornstein-uhlenbeck", "scale": sc, "theta": float(theta)}  # type: ignore[attr-defined]
    return Exploration(_init_noise, sample, "ornstein-uhlenbeck")


def stepwise(scale: ArrayLike = 0.1, *, hold: int = 10, probability: float = 1.0
             ) -> Exploration:
    """Step-wise perturbation ``a = sat(u0⋆ + e)`` with ``e`` redrawn every ``hold`` steps.

    Each draw is ``e ~ N(0, σ²I)`` with probability ``probability``, else ``e = 0``.

    Parameters
    ----------
    scale : float or array_like
        ``σ`` per input.
    hold : int
        Steps a perturbation is held.
    probability : float
        Chance that a draw perturbs at all.
    """
    sc = _scale(scale)
    if isinstance(hold, bool) or int(hold) != hold or hold < 1:
        raise ParameterError(f"hold must be an integer ≥ 1; got {hold!r}")
    if not 0.0 <= probability <= 1.0:
        raise ParameterError(f"probability must lie in [0, 1]; got {probability!r}")

    def sample(u0, state, lb, ub):
        e, age = state.noise, state.age
        if e is None or age >= hold:
            rng = state.rng
            e = (sc * rng.standard_normal(u0.shape) if rng.random() < probability
                 else np.zeros(u0.shape))
            age = 0
        moved = bool(np.any(e != 0))
        return (np.clip(u0 + e, lb, ub),
                NoiseState(state.rng, state.moves + int(moved), e, age + 1))

    return Exploration(_init_noise, sample, "stepwise")
