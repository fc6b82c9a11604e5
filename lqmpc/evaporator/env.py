r"""The "real" evaporation process as a Gymnasium environment: :class:`EvaporatorEnv`.

Plant
-----
:class:`EvaporatorEnv` draws the disturbances ``X1, F1, T1, T200`` around their nominal
values ``(5, 10, 40, 25)`` with the spreads the paper gives, ``(1, 2, 8, 5)``, read as
**standard deviations** of independent Gaussians (the paper writes "variance σ = ..." but
uses the symbol of a standard deviation; a variance of 8 °C² would be a spread of 2.8 °C).
A new draw is made at every sampling instant and held over the interval (i.i.d. per step).
Draws of the two non-negative quantities ``X1`` and ``F1`` are clipped at 0 (a 5σ event for
``X1``). The paper's sentence lists the feed flow as "F_2"; ``F2`` is the product flow,
computed by the model, so the random flow is the feed flow ``F1``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from numpy.typing import ArrayLike, NDArray

from ..core.validation import as_scalar, as_vector
from ..envs import PlantState
from ..exceptions import OptionError, ParameterError
from .model import DISTURBANCE_STD, U_LB, U_UB, X_LB, X_UB, Evaporator
from .steady import optimal_steady_state

__all__ = ["EvaporatorEnv"]

Array = NDArray[Any]


class EvaporatorEnv(PlantState, gym.Env[Array, Array]):
    r"""The "real" evaporation process as a Gymnasium environment.

    At every step the disturbance ``d = (X1, F1, T1, T200)`` is drawn from
    ``N(NOMINAL_DISTURBANCE, diag(noise_scale · DISTURBANCE_STD)²)`` (i.i.d. per step, held
    over the sampling interval; ``X1, F1`` clipped at 0), and the state moves by the RK4 map
    of the model with that ``d``. The stage cost is

    .. math:: L(s, a, d) = 10.09 (F_2 + F_3) + 600 F_{100} + 0.6 F_{200}
              + w^\top \max(0, x_l - s) + w^\top \max(0, s - x_u),

    evaluated at the state before the step, the applied (clipped) action and the step's
    disturbance, with ``(x_l, x_u) = ((25, 40), (100, 80))`` and ``w = 1``.

    Conventions follow :mod:`lqmpc.envs`: ``reward = -cost``; actions outside
    ``[100, 400]²`` are clipped (``info["action"]`` is the applied one); randomness only
    from ``self.np_random``, seeded by ``reset(seed=...)``.

    Parameters
    ----------
    model : Evaporator, optional
        Plant model (its ``disturbance`` is the nominal mean); default nominal.
    noise_scale : float
        Multiplies the standard deviations; ``0`` gives the deterministic plant that
        coincides with the control model (the paper's side experiment).
    disturbance_std : array_like, shape (4,), optional
        Standard deviations (default :data:`DISTURBANCE_STD`).
    constraint_weight : float or array_like
        ``w`` of the ℓ1 penalty, scalar or per state (default 1).
    x0 : array_like or callable, optional
        Initial state, or ``x0(rng)``. Default: the economic optimal steady state.
    max_episode_steps : int, optional
        Truncation horizon.

    Notes
    -----
    ``info`` holds ``"cost"`` (``L``), ``"economic_cost"`` (without penalty),
    ``"penalty"``, ``"violation"`` (``max(0, h(s))`` with lower-bound rows first, shape
    ``(4,)``), ``"disturbance"`` (the draw used), ``"action"`` and ``"clipped"``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}
    #: kept by :meth:`state_dict` besides the state (the cached optimal steady state)
    _STATE_ATTRS: ClassVar[tuple[str, ...]] = ("_x0_default",)

    def __init__(
        self,
        *,
        model: Evaporator | None = None,
        noise_scale: float = 1.0,
        disturbance_std: ArrayLike | None = None,
        constraint_weight: ArrayLike = 1.0,
        x0: ArrayLike | Any = None,
        max_episode_steps: int | None = None,
    ) -> None:
        super().__init__()
        self.model = Evaporator() if model is None else model
        self.noise_scale = as_scalar(noise_scale, "noise_scale")
        if self.noise_scale < 0:
            raise ParameterError(f"noise_scale must be ≥ 0; got {self.noise_scale}")
        std = DISTURBANCE_STD if disturbance_std is None else disturbance_std
        self.disturbance_std = as_vector(std, "disturbance_std", 4).copy()
        if np.any(self.disturbance_std < 0):
            raise ParameterError("disturbance_std must be non-negative")
        w = as_vector(constraint_weight, "constraint_weight")
        if w.size == 1:
            w = np.full(2, w[0])
        self.constraint_weight = as_vector(w, "constraint_weight", 2).copy()
        if np.any(self.constraint_weight < 0):
            raise ParameterError("constraint_weight must be non-negative")
        self.x_lb, self.x_ub = X_LB.copy(), X_UB.copy()
        self.action_space = spaces.Box(U_LB.copy(), U_UB.copy(), (2,), np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self._x0 = x0
        self._x0_default: Array | None = None
        if max_episode_steps is not None and (
            isinstance(max_episode_steps, bool) or int(max_episode_steps) != max_episode_steps
            or max_episode_steps < 1
        ):
            raise ParameterError(
                f"max_episode_steps must be a positive integer or None; got {max_episode_steps!r}"
            )
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self._x: Array | None = None
        self._steps = 0

    @property
    def state(self) -> Array:
        """Current state (copy)."""
        if self._x is None:
            raise ResetNeeded("call reset() before reading the state")
        return self._x.copy()

    def sample_disturbance(self) -> Array:
        """Draw one disturbance vector from ``self.np_random`` (always 4 normal draws)."""
        e = self.np_random.standard_normal(4)
        d = np.asarray(self.model.disturbance) + self.noise_scale * self.disturbance_std * e
        d[:2] = np.maximum(d[:2], 0.0)
        return d

    def constraint_violation(self, x: ArrayLike) -> Array:
        """``max(0, h(x))`` with ``h = (x_l − x, x − x_u)``, shape ``(4,)``."""
        x_ = as_vector(x, "x", 2)
        return np.maximum(0.0, np.concatenate([self.x_lb - x_, x_ - self.x_ub]))

    def stage_cost(self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None) -> float:
        """``L(x, u, d)`` (economic cost plus penalty); ``d`` defaults to nominal."""
        x_ = as_vector(x, "x", 2)
        u_ = as_vector(u, "u", 2)
        eco = float(self.model.economic_cost(x_, u_, d))
        w2 = np.concatenate([self.constraint_weight, self.constraint_weight])
        return eco + float(w2 @ self.constraint_violation(x_))

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Array, dict[str, Any]]:
        """Reset; ``options={"x0": array}`` sets the initial state of this episode."""
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        unknown = set(options) - {"x0"}
        if unknown:
            raise OptionError(f"unknown reset option(s) {sorted(unknown)}; only 'x0' is accepted")
        if "x0" in options:
            x0 = as_vector(options["x0"], 'options["x0"]', 2)
        elif callable(self._x0):
            x0 = as_vector(self._x0(self.np_random), "x0(rng)", 2)
        elif self._x0 is not None:
            x0 = as_vector(self._x0, "x0", 2)
        else:
            if self._x0_default is None:
                self._x0_default = optimal_steady_state(self.model).x
            x0 = self._x0_default
        self._x = np.array(x0, dtype=np.float64)
        self._steps = 0
        return self._x.copy(), {}

    def step(self, action: ArrayLike) -> tuple[Array, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` (clipped to ``[100, 400]²``) for one sampling time."""
        if self._x is None:
            raise ResetNeeded("call reset() before step()")
        a = as_vector(action, "action", 2)
        a_app = np.clip(a, U_LB, U_UB)
        x = self._x
        d = self.sample_disturbance()
        eco = float(self.model.economic_cost(x, a_app, d))
        viol = self.constraint_violation(x)
        w2 = np.concatenate([self.constraint_weight, self.constraint_weight])
        pen = float(w2 @ viol)
        x_next = np.asarray(self.model.step(x, a_app, d), dtype=np.float64)
        self._x = x_next
        self._steps += 1
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        cost = eco + pen
        info = {
            "cost": cost,
            "economic_cost": eco,
            "penalty": pen,
            "violation": viol,
            "disturbance": d,
            "action": a_app,
            "clipped": bool(np.any(a_app != a)),
        }
        return x_next.copy(), -cost, False, bool(truncated), info
