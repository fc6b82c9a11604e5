"""Gymnasium environments: linear plants with an ℓ1-penalised stage cost.

:class:`LinearSystemEnv` is a general noisy linear plant ``x+ = A x + B u + noise``.
:class:`PaperLinearSystem` is the "real" process of the linear MPC example of Gros & Zanon
(section "Linear MPC", eq:MPC:Example1 of ``../shared/paper/``).

Conventions
-----------
* Gymnasium *maximises* reward, so ``reward = -L(s, a)``. The stage cost itself is in
  ``info["cost"]`` and can be computed without stepping with :meth:`LinearSystemEnv.stage_cost`.
* The stage cost is ``L(s, a) = l(s, a) + wᵀ max(0, h(s))`` with
  ``h(s) = (lb - s, s - ub)`` (lower-bound rows first, then upper-bound rows). ``L`` is evaluated
  at the state *before* the transition and at the action actually applied.
* Actions outside the action bounds are **clipped**, not rejected. The clipped action is the one
  applied and the one costed. ``info["clipped"]`` says whether clipping happened, and
  ``info["action"]`` holds the applied action. A learning rule should use ``info["action"]`` as
  the ``a`` of ``Q(s, a)``.
* Randomness (process noise, random initial states) comes only from ``self.np_random``. It is
  seeded through ``reset(seed=...)``, so the same seed gives the same trajectory.

Examples
--------
>>> import numpy as np
>>> from lqmpc.envs import PaperLinearSystem
>>> env = PaperLinearSystem()
>>> obs, info = env.reset(seed=0)
>>> obs
array([0.  , 0.15])
>>> obs, reward, terminated, truncated, info = env.step(np.array([0.0]))
>>> bool(reward == -info["cost"])
True
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from numpy.typing import ArrayLike, NDArray

from .core.validation import (
    as_matrix,
    as_scalar,
    as_vector,
    check_choice,
    check_psd,
    is_finite_vector,
)
from .exceptions import DimensionError, OptionError, ParameterError

__all__ = [
    "CostWeights",
    "COST_PRESETS",
    "LinearSystemEnv",
    "LinearPlantData",
    "PlantState",
    "PaperLinearSystem",
    "paper_noise",
    "GaussianNoise",
    "UniformState",
    "QuadraticCost",
]

FloatArray = NDArray[np.float64]
NoiseFn = Callable[[np.random.Generator], ArrayLike]
StageCostFn = Callable[[FloatArray, FloatArray], float]
X0Sampler = Callable[[np.random.Generator], ArrayLike]


def _as_bound(value: ArrayLike | None, name: str, n: int, fill: float) -> FloatArray:
    """Return a length-``n`` bound vector. Infinite entries are allowed; NaN is not."""
    if value is None:
        return np.full(n, fill)
    arr = as_vector(value, name, finite=False)
    if arr.shape[0] == 1 and n != 1:
        arr = np.full(n, arr[0])
    if arr.shape[0] != n:
        raise DimensionError(f"{name} must have length {n} (or be a scalar); got {arr.shape[0]}")
    if np.any(np.isnan(arr)):
        raise ParameterError(f"{name} must not contain NaN")
    return arr.copy()


class PlantState:
    """``state_dict``/``load_state_dict`` of a plant: its state, step count and generator.

    Plain data (arrays, ints and the generator's state as a dict), so that a checkpoint
    stores the plant without pickling it and a resumed run continues with the same noise.
    A subclass lists further attributes to keep in ``_STATE_ATTRS``.
    """

    _STATE_ATTRS: ClassVar[tuple[str, ...]] = ()

    def state_dict(self) -> dict[str, Any]:
        """Return the plant's state: ``x``, ``steps``, the generator's state, extras."""
        x = getattr(self, "_x", None)
        rng = getattr(self, "_np_random", None)
        out: dict[str, Any] = {
            "x": None if x is None else np.array(x, dtype=np.float64),
            "steps": int(getattr(self, "_steps", 0)),
            "rng": None if rng is None else rng.bit_generator.state,
        }
        for name in self._STATE_ATTRS:
            v = getattr(self, name)
            out[name] = None if v is None else np.array(v)
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (the generator gets the stored state)."""
        self._x = None if state["x"] is None else np.array(state["x"], dtype=np.float64)
        self._steps = int(state["steps"])
        if state["rng"] is not None:
            bg_name = state["rng"].get("bit_generator", "PCG64")
            bg = getattr(np.random, bg_name, None)
            if bg is None or not isinstance(bg, type) or \
                    not issubclass(bg, np.random.BitGenerator):
                raise ParameterError(f"unknown bit generator {bg_name!r} in the plant state")
            gen = np.random.Generator(bg())
            gen.bit_generator.state = state["rng"]
            self._np_random = gen
        for name in self._STATE_ATTRS:
            v = state.get(name)
            setattr(self, name, None if v is None else np.array(v))


class LinearPlantData(NamedTuple):
    """A :class:`LinearSystemEnv` as arrays (see :meth:`LinearSystemEnv.compiled_plant`)."""

    A: FloatArray
    B: FloatArray
    Q: FloatArray
    R: FloatArray
    lb: FloatArray
    ub: FloatArray
    w: FloatArray
    u_lb: FloatArray
    u_ub: FloatArray


class LinearSystemEnv(PlantState, gym.Env[FloatArray, FloatArray]):
    r"""Noisy linear plant ``x+ = A x + B u + noise`` as a Gymnasium environment.

    The stage cost is

    .. math:: L(x, u) = l(x, u) + w^\top \max(0, h(x)), \qquad
              h(x) = \begin{bmatrix} lb - x \\ x - ub \end{bmatrix},

    where ``l`` is either the quadratic ``xᵀ Q x + uᵀ R u`` (no implicit ½; put your own factors
    in ``Q`` and ``R``) or a user callable. The penalty is the exact ℓ1 relaxation of the state
    bounds used by the paper (eq:MPC:Example1:Constraints).

    Parameters
    ----------
    A : array_like, shape (nx, nx)
        State matrix.
    B : array_like, shape (nx, nu)
        Input matrix. A 1-D array of length ``nx`` is read as a single input column.
    noise : callable or None, optional
        ``noise(rng) -> ndarray (nx,)``, drawn once per step from ``self.np_random``. ``None``
        gives a deterministic plant.
    stage_cost : callable or tuple (Q, R) or None, optional
        ``l(x, u) -> float``, or the weights ``(Q, R)`` of ``l = xᵀQx + uᵀRu`` (both symmetric
        positive semi-definite). ``None`` means ``Q = I``, ``R = I``. The constraint penalty is
        always added on top of ``l``.
    lb, ub : array_like or None, optional
        State bounds of length ``nx`` (or a scalar). Infinite entries mean "no bound".
        ``None`` means no bound on that side.
    constraint_weight : float or array_like, optional
        The penalty weight ``w``: a scalar, a per-state vector (``nx``) that weighs the lower and
        the upper bound alike, or a vector of length ``2 nx`` ordered like ``h``. It must be
        non-negative. The default ``0`` reports violations in ``info`` but does not cost them.
    u_lb, u_ub : array_like or None, optional
        Action bounds, length ``nu`` or scalar. They define ``action_space`` (a ``Box``).
        Actions are clipped to them.
    x0 : array_like or callable or None, optional
        Initial state: a fixed vector (``nx``), a sampler ``x0(rng) -> ndarray (nx,)``, or
        ``None`` for the origin. ``reset(options={"x0": ...})`` overrides it for one episode.
    max_episode_steps : int or None, optional
        If given, ``truncated`` becomes true after this many steps. The plant never terminates.

    Attributes
    ----------
    nx, nu : int
        State and input dimensions.
    observation_space : gymnasium.spaces.Box
        ``Box(-inf, inf, (nx,), float64)``. Observations are the full state.
    action_space : gymnasium.spaces.Box
        ``Box(u_lb, u_ub, (nu,), float64)``.

    Notes
    -----
    ``step`` returns this info dict:

    ``"cost"``
        ``L(s, a)`` as a float (``reward == -cost``).
    ``"violation"``
        ``max(0, h(s))``, shape ``(2 nx,)``, for the state ``s`` before the step.
    ``"clipped"``
        Whether the action was clipped to the action bounds.
    ``"action"``
        The applied, clipped action, shape ``(nu,)``.
    ``"noise"``
        The noise realisation added in this step, shape ``(nx,)``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        A: ArrayLike,
        B: ArrayLike,
        *,
        noise: NoiseFn | None = None,
        stage_cost: StageCostFn | tuple[ArrayLike, ArrayLike] | None = None,
        lb: ArrayLike | None = None,
        ub: ArrayLike | None = None,
        constraint_weight: ArrayLike = 0.0,
        u_lb: ArrayLike | None = None,
        u_ub: ArrayLike | None = None,
        x0: ArrayLike | X0Sampler | None = None,
        max_episode_steps: int | None = None,
    ) -> None:
        super().__init__()
        A_ = as_matrix(A, "A", square=True)
        nx = A_.shape[0]
        if np.ndim(B) == 1 and np.shape(B)[0] == nx:  # a single input column given flat
            B = np.reshape(B, (nx, 1))
        B_ = as_matrix(B, "B", (nx, None), context=f"to match A {A_.shape}")
        nu = B_.shape[1]
        self._A = A_.copy()
        self._B = B_.copy()
        self._A.setflags(write=False)
        self._B.setflags(write=False)
        self.nx, self.nu = nx, nu

        if noise is not None and not callable(noise):
            raise ParameterError(
                f"noise must be a callable (rng) -> ndarray ({nx},) or None; "
                f"got {type(noise).__name__}"
            )
        self._noise = noise

        self._Q: FloatArray | None = None
        self._R: FloatArray | None = None
        self._l: StageCostFn | None = None
        if stage_cost is None:
            self._Q, self._R = np.eye(nx), np.eye(nu)
        elif callable(stage_cost):
            self._l = stage_cost
        elif isinstance(stage_cost, tuple | list) and len(stage_cost) == 2:
            Q = as_matrix(
                stage_cost[0],
                "Q (stage_cost[0])",
                (nx, nx),
                symmetric=True,
                context=f"to match A {A_.shape}",
            )
            R = as_matrix(
                stage_cost[1],
                "R (stage_cost[1])",
                (nu, nu),
                symmetric=True,
                context=f"to match B {B_.shape}",
            )
            check_psd(Q, "Q (stage_cost[0])")
            check_psd(R, "R (stage_cost[1])")
            self._Q, self._R = Q.copy(), R.copy()
        else:
            raise ParameterError(
                "stage_cost must be a callable (x, u) -> float, a pair (Q, R) or None; "
                f"got {type(stage_cost).__name__}"
            )

        self._lb = _as_bound(lb, "lb", nx, -np.inf)
        self._ub = _as_bound(ub, "ub", nx, np.inf)
        if np.any(self._lb > self._ub):
            bad = int(np.argmax(self._lb > self._ub))
            raise ParameterError(
                f"lb must not exceed ub; lb[{bad}] = {self._lb[bad]} > ub[{bad}] = {self._ub[bad]}"
            )
        w = as_vector(constraint_weight, "constraint_weight")
        if w.shape[0] == 1:
            w = np.full(2 * nx, w[0])
        elif w.shape[0] == nx:
            w = np.concatenate([w, w])
        elif w.shape[0] != 2 * nx:
            raise DimensionError(
                f"constraint_weight must be a scalar or have length {nx} or {2 * nx}; "
                f"got {w.shape[0]}"
            )
        if np.any(w < 0):
            raise ParameterError("constraint_weight must be non-negative")
        self._w = w.copy()

        self._u_lb = _as_bound(u_lb, "u_lb", nu, -np.inf)
        self._u_ub = _as_bound(u_ub, "u_ub", nu, np.inf)
        if np.any(self._u_lb > self._u_ub):
            bad = int(np.argmax(self._u_lb > self._u_ub))
            raise ParameterError(
                f"u_lb must not exceed u_ub; u_lb[{bad}] = {self._u_lb[bad]} > "
                f"u_ub[{bad}] = {self._u_ub[bad]}"
            )
        self.action_space = spaces.Box(self._u_lb, self._u_ub, (nu,), np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (nx,), np.float64)

        self._x0_sampler: X0Sampler | None = None
        self._x0_fixed: FloatArray | None = None
        if x0 is None:
            self._x0_fixed = np.zeros(nx)
        elif callable(x0):
            self._x0_sampler = x0
        else:
            self._x0_fixed = as_vector(x0, "x0", nx).copy()

        if max_episode_steps is not None:
            if (
                isinstance(max_episode_steps, bool)
                or not isinstance(max_episode_steps, int | np.integer)
                or max_episode_steps < 1
            ):
                raise ParameterError(
                    "max_episode_steps must be a positive integer or None; "
                    f"got {max_episode_steps!r}"
                )
            max_episode_steps = int(max_episode_steps)
        self.max_episode_steps = max_episode_steps

        self._x: FloatArray | None = None
        self._steps = 0

    # ------------------------------------------------------------------ read-only data
    @property
    def A(self) -> FloatArray:
        """State matrix (read-only)."""
        return self._A

    @property
    def B(self) -> FloatArray:
        """Input matrix (read-only)."""
        return self._B

    @property
    def lb(self) -> FloatArray:
        """State lower bound (copy; ``-inf`` where unbounded)."""
        return self._lb.copy()

    @property
    def ub(self) -> FloatArray:
        """State upper bound (copy; ``+inf`` where unbounded)."""
        return self._ub.copy()

    @property
    def constraint_weight(self) -> FloatArray:
        """Penalty weight ``w`` of length ``2 nx``, ordered like ``h`` (copy)."""
        return self._w.copy()

    @property
    def state(self) -> FloatArray:
        """Current state (copy). Raises ``ResetNeeded`` before the first ``reset``."""
        if self._x is None:
            raise ResetNeeded("call reset() before reading the state")
        return self._x.copy()

    @property
    def elapsed_steps(self) -> int:
        """Number of steps taken since the last ``reset``."""
        return self._steps

    # ------------------------------------------------------------------ compiled plants
    def compiled_plant(self) -> LinearPlantData | None:
        """Return the plant as arrays for a compiled learning loop (None if it cannot be one).

        A compiled loop (``QLearning(backend="compiled")``) steps the plant itself; it can
        only do so for an unwrapped :class:`LinearSystemEnv` whose ``step`` and costs are this
        class's own, with the quadratic ``(Q, R)`` stage cost. Its noise is drawn from the
        plant's generator by :meth:`draw_noise`, the same stream as :meth:`step`'s.
        """
        cls = type(self)
        if any(getattr(cls, m) is not getattr(LinearSystemEnv, m)
               for m in ("step", "stage_cost", "constraint_violation", "_l_value",
                         "_violation")):
            return None
        if self._l is not None:
            return None
        c = np.ascontiguousarray
        return LinearPlantData(c(self._A), c(self._B), c(self._Q), c(self._R), c(self._lb),
                               c(self._ub), c(self._w), c(self._u_lb), c(self._u_ub))

    def draw_noise(self, k: int) -> FloatArray:
        """Draw the next ``k`` noise vectors from the plant's generator, as ``step`` does."""
        if self._noise is None:
            return np.zeros((k, self.nx))
        rng = self.np_random
        if self._noise is paper_noise:  # one uniform(-0.1, 0) per step: one block draw
            out = np.zeros((k, 2))
            out[:, 0] = rng.uniform(-0.1, 0.0, size=k)
            return out
        out = np.empty((k, self.nx))
        for i in range(k):
            out[i] = self._noise(rng)
        if not np.isfinite(out).all():
            raise ParameterError("noise(rng) returned a non-finite value")
        return out

    def advance(self, x: ArrayLike, steps: int) -> None:
        """Set the state to ``x`` after ``steps`` steps taken elsewhere (a compiled loop)."""
        self._x = np.array(as_vector(x, "x", self.nx), dtype=np.float64)
        self._steps += int(steps)

    # ------------------------------------------------------------------ cost
    def constraint_violation(self, x: ArrayLike) -> FloatArray:
        """Return ``max(0, h(x))`` with ``h(x) = (lb - x, x - ub)``, shape ``(2 nx,)``."""
        x_ = as_vector(x, "x", self.nx)
        with np.errstate(invalid="ignore"):
            return self._violation(x_)

    def _violation(self, x: FloatArray) -> FloatArray:
        """``max(0, h(x))`` for a validated ``x`` (no ``errstate``: callers choose)."""
        return np.maximum(0.0, np.concatenate([self._lb - x, x - self._ub]))

    def stage_cost(self, x: ArrayLike, u: ArrayLike) -> float:
        """Return the stage cost ``L(x, u) = l(x, u) + wᵀ max(0, h(x))``.

        ``u`` is costed as given; it is not clipped. ``step`` costs the clipped action.

        Parameters
        ----------
        x : array_like, shape (nx,)
            State.
        u : array_like, shape (nu,)
            Action.

        Returns
        -------
        float
            The stage cost (finite).
        """
        x_ = as_vector(x, "x", self.nx)
        u_ = as_vector(u, "u", self.nu)
        return self._l_value(x_, u_) + float(self._w @ self.constraint_violation(x_))

    def _l_value(self, x: FloatArray, u: FloatArray) -> float:
        """``l(x, u)`` for validated ``x`` and ``u`` (the user's function gets copies)."""
        if self._l is not None:
            return as_scalar(self._l(x.copy(), u.copy()), "stage_cost(x, u)")
        assert self._Q is not None and self._R is not None
        return float(x @ self._Q @ x + u @ self._R @ u)

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        """Reset the plant and return ``(x0, {})``.

        Parameters
        ----------
        seed : int, optional
            Seeds ``self.np_random`` (noise and initial-state sampling).
        options : dict, optional
            ``{"x0": array}`` starts this episode from the given state.
        """
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        unknown = set(options) - {"x0"}
        if unknown:
            raise OptionError(f"unknown reset option(s) {sorted(unknown)}; only 'x0' is accepted")
        if "x0" in options:
            x0 = as_vector(options["x0"], 'options["x0"]', self.nx)
        elif self._x0_sampler is not None:
            x0 = as_vector(self._x0_sampler(self.np_random), "x0(rng)", self.nx)
        else:
            assert self._x0_fixed is not None
            x0 = self._x0_fixed
        self._x = np.array(x0, dtype=np.float64)
        self._steps = 0
        return self._x.copy(), {}

    def step(self, action: ArrayLike) -> tuple[FloatArray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` (clipped to the action bounds) for one step.

        Returns
        -------
        observation : ndarray, shape (nx,)
            The next state.
        reward : float
            ``-L(s, a)`` at the state before the step and the applied action.
        terminated : bool
            Always ``False``: the plant has no terminal state.
        truncated : bool
            ``True`` once ``max_episode_steps`` steps have been taken.
        info : dict
            Keys ``"cost"``, ``"violation"``, ``"clipped"``, ``"action"``, ``"noise"``; see the
            class notes.
        """
        if self._x is None:
            raise ResetNeeded("call reset() before step()")
        a = action if is_finite_vector(action, self.nu) else as_vector(action, "action", self.nu)
        a_applied = np.clip(a, self._u_lb, self._u_ub)
        clipped = bool((a_applied != a).any())
        x = self._x
        cls = type(self)
        if (cls.stage_cost is LinearSystemEnv.stage_cost
                and cls.constraint_violation is LinearSystemEnv.constraint_violation
                and np.isfinite(x).all()):
            # the public methods' numbers without re-validating the plant's own arrays
            violation = self._violation(x)
            cost = self._l_value(x, a_applied) + float(self._w @ violation)
        else:
            cost = self.stage_cost(x, a_applied)
            violation = self.constraint_violation(x)
        if self._noise is None:
            e = np.zeros(self.nx)
        else:
            e = self._noise(self.np_random)
            if not is_finite_vector(e, self.nx):
                e = as_vector(e, "noise(rng)", self.nx)
        x_next = self._A @ x + self._B @ a_applied + e
        self._x = x_next
        self._steps += 1
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        info = {
            "cost": cost,
            "violation": violation,
            "clipped": clipped,
            "action": a_applied,
            "noise": np.array(e, dtype=np.float64),
        }
        return x_next.copy(), -cost, False, bool(truncated), info


# ---------------------------------------------------------------------- the paper's plant


@dataclass(frozen=True)
class CostWeights:
    r"""Factors of the stage cost of :class:`PaperLinearSystem`.

    .. math:: L(s, a) = \text{state}\,\|s\|^2 + \text{input}\,\|a\|^2
              + \text{penalty}\; w^\top \max(0, h(s)),\qquad w = [100, 100]

    Parameters
    ----------
    state, input, penalty : float
        Non-negative factors.
    """

    state: float
    input: float
    penalty: float

    def __post_init__(self) -> None:
        for name in ("state", "input", "penalty"):
            value = as_scalar(getattr(self, name), f"CostWeights.{name}")
            if value < 0:
                raise ParameterError(f"CostWeights.{name} must be non-negative; got {value}")
            object.__setattr__(self, name, value)


COST_PRESETS: dict[str, CostWeights] = {
    # The brief's reading of the paper: l = ½(‖s‖² + ½‖a‖²) from eq:MPC:Example1:Cost, plus the
    # full ℓ1 penalty wᵀ max(0, h(s)).
    "paper": CostWeights(state=0.5, input=0.25, penalty=1.0),
    # mpcrl examples/gradient-based-onpolicy/q_learning.py (LtiSystem.get_stage_cost):
    # L = ½(‖s‖² + ½ a² + wᵀ max(0, lb - s) + wᵀ max(0, s - ub)), so the penalty is halved too.
    "mpcrl": CostWeights(state=0.5, input=0.25, penalty=0.5),
}
"""Named stage-cost presets of :class:`PaperLinearSystem`.

``"paper"``
    ``½(‖s‖² + ½‖a‖²) + wᵀ max(0, h(s))``.
``"mpcrl"``
    ``½(‖s‖² + ½‖a‖² + wᵀ max(0, h(s)))``, the cost of mpcrl's Q-learning example. It is also the
    reading under which the RL cost equals the MPC's own stage cost eq:MPC:Example1:Cost, where the
    slack term sits inside the ½ (the paper's cost figure cites that equation).
"""


def paper_noise(rng: np.random.Generator) -> FloatArray:
    """Process noise of the paper's real plant: ``[e, 0]`` with ``e ~ U[-0.1, 0]``.

    Each call draws exactly one ``rng.uniform(-0.1, 0.0)``, so a seeded generator gives the same
    stream as other implementations that draw once per step (mpcrl's example does).
    """
    return np.array([rng.uniform(-0.1, 0.0), 0.0])


class PaperLinearSystem(LinearSystemEnv):
    r"""The "real" process of the paper's linear MPC example (section "Linear MPC").

    .. math:: x_+ = \begin{bmatrix} 0.9 & 0.35 \\ 0 & 1.1 \end{bmatrix} x
              + \begin{bmatrix} 0.0813 \\ 0.2 \end{bmatrix} u
              + \begin{bmatrix} e \\ 0 \end{bmatrix}, \qquad e \sim \mathcal U[-0.1, 0]

    The action is bounded to ``[-1, 1]``. The state bounds are ``0 ≤ x₁ ≤ 1`` and
    ``-1 ≤ x₂ ≤ 1``, penalised with ``w = [100, 100]``. The stage cost is
    ``L = c_s‖x‖² + c_u‖u‖² + c_w wᵀ max(0, h(x))`` with the factors picked by ``cost``.

    Parameters
    ----------
    cost : {"paper", "mpcrl"} or CostWeights, optional
        Stage-cost factors; see :data:`COST_PRESETS`. The default ``"paper"`` is
        ``½(‖x‖² + ½‖u‖²) + wᵀ max(0, h)``. ``"mpcrl"`` halves the penalty as well.
    x0 : array_like or callable, optional
        Initial state, or a sampler ``x0(rng)``. The paper gives none; the default ``[0, 0.15]``
        is the initial state of mpcrl's example.
    max_episode_steps : int or None, optional
        Truncation horizon (mpcrl's example runs one episode of 5000 steps).
    noise : callable or None, optional
        Overrides the process noise. The default is :func:`paper_noise`; ``None`` gives the
        nominal, noise-free plant.
    """

    A_TRUE: ClassVar[FloatArray] = np.array([[0.9, 0.35], [0.0, 1.1]])
    B_TRUE: ClassVar[FloatArray] = np.array([[0.0813], [0.2]])
    X_LB: ClassVar[FloatArray] = np.array([0.0, -1.0])
    X_UB: ClassVar[FloatArray] = np.array([1.0, 1.0])
    W: ClassVar[FloatArray] = np.array([100.0, 100.0])
    X0: ClassVar[FloatArray] = np.array([0.0, 0.15])

    _DEFAULT_NOISE: ClassVar[object] = object()

    def __init__(
        self,
        *,
        cost: str | CostWeights = "paper",
        x0: ArrayLike | X0Sampler | None = None,
        max_episode_steps: int | None = None,
        noise: NoiseFn | None | object = _DEFAULT_NOISE,
    ) -> None:
        if isinstance(cost, str):
            weights = COST_PRESETS[check_choice(cost, "cost preset", tuple(COST_PRESETS))]
        elif isinstance(cost, CostWeights):
            weights = cost
        else:
            raise ParameterError(
                f"cost must be one of {sorted(COST_PRESETS)} or a CostWeights; "
                f"got {type(cost).__name__}"
            )
        self.cost_weights = weights
        noise_fn = paper_noise if noise is PaperLinearSystem._DEFAULT_NOISE else noise
        super().__init__(
            self.A_TRUE,
            self.B_TRUE,
            noise=noise_fn,  # type: ignore[arg-type]
            stage_cost=(weights.state * np.eye(2), weights.input * np.eye(1)),
            lb=self.X_LB,
            ub=self.X_UB,
            constraint_weight=weights.penalty * self.W,
            u_lb=-1.0,
            u_ub=1.0,
            x0=self.X0 if x0 is None else x0,
            max_episode_steps=max_episode_steps,
        )


# ---------------------------------------------------------------------- picklable pieces


class GaussianNoise:
    """Process noise ``e ~ N(mean, diag(std²))``, one ``standard_normal(nx)`` draw per step.

    A class rather than a closure so that a plant using it pickles (checkpoints) and
    deep-copies (held-out evaluations).

    Parameters
    ----------
    std : array_like
        Standard deviation per state (non-negative).
    mean : array_like, optional
        Mean per state (default zero), e.g. a constant disturbance.

    Examples
    --------
    >>> import numpy as np
    >>> noise = GaussianNoise([0.1, 0.0])
    >>> noise(np.random.default_rng(0)).shape
    (2,)
    """

    def __init__(self, std: ArrayLike, mean: ArrayLike | None = None) -> None:
        self.std = as_vector(std, "std").copy()
        if np.any(self.std < 0):
            raise ParameterError("std must be non-negative")
        self.mean = (np.zeros_like(self.std) if mean is None
                     else as_vector(mean, "mean", self.std.size).copy())

    def __call__(self, rng: np.random.Generator) -> FloatArray:
        """Draw one noise vector."""
        return self.mean + self.std * rng.standard_normal(self.std.size)


class UniformState:
    """Initial-state sampler ``x0 ~ U[low, high]`` (picklable; for ``LinearSystemEnv(x0=...)``).

    Parameters
    ----------
    low, high : array_like
        Bounds of the box, ``low ≤ high``.
    """

    def __init__(self, low: ArrayLike, high: ArrayLike) -> None:
        self.low = as_vector(low, "low").copy()
        self.high = as_vector(high, "high", self.low.size).copy()
        if np.any(self.low > self.high):
            raise ParameterError("low must not exceed high")

    def __call__(self, rng: np.random.Generator) -> FloatArray:
        """Draw one initial state."""
        return rng.uniform(self.low, self.high)


class QuadraticCost:
    r"""Stage cost ``l(x, u) = ½ zᵀ H z + hᵀ z + c`` with ``z = [x; u]`` (``H`` may be indefinite).

    The form of the MPC's own stage cost ``lθ`` (:class:`lqmpc.Theta` fields ``H_l``,
    ``h_l``, ``c_l``), so a plant and a scheme can share one cost exactly. A linear term and an
    indefinite ``H`` model economic costs (a revenue ``price · production`` is a bilinear term).
    Pass it as ``LinearSystemEnv(stage_cost=QuadraticCost(...))``.

    Parameters
    ----------
    H : array_like, shape (nz, nz)
        Symmetric Hessian.
    h : array_like, shape (nz,), optional
        Linear term (default zero).
    c : float
        Constant.
    """

    def __init__(self, H: ArrayLike, h: ArrayLike | None = None, c: float = 0.0) -> None:
        self.H = as_matrix(H, "H", square=True, symmetric=True).copy()
        nz = self.H.shape[0]
        self.h = np.zeros(nz) if h is None else as_vector(h, "h", nz).copy()
        self.c = as_scalar(c, "c")

    def __call__(self, x: FloatArray, u: FloatArray) -> float:
        """Return ``l(x, u)``."""
        z = np.concatenate([x, u])
        return float(0.5 * z @ self.H @ z + self.h @ z + self.c)
