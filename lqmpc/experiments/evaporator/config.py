"""Settings of the evaporator's learning runs, the scales of θ and the critic's features."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...evaporator import X_LB, X_UB
from ...exceptions import ParameterError
from ...nmpc import NMPCTheta

__all__ = [
    "EvaporatorConfig",
    "INITS",
    "RULES",
    "ALGORITHMS",
    "FULL_RUN",
    "DPG_DEFAULTS",
    "FEATURE_SCALE",
    "theta_scales",
    "naive_theta",
    "step_factor",
    "critic_features",
    "advantage_features",
]

Array = NDArray[np.float64]

INITS = ("economic", "naive")
RULES = ("normalised", "sgd")
ALGORITHMS = ("batch-q", "dpg")

#: The paper's run: 1e5 samples, θ replaced every 2000 (naive guess: 20000).
FULL_RUN = {"steps": 100_000, "policy_update_every": 2000, "naive_policy_update_every": 20_000}


@dataclasses.dataclass(frozen=True)
class EvaporatorConfig:
    """Settings of one learning run (defaults: the *reduced* run, see :data:`FULL_RUN`).

    Attributes
    ----------
    steps : int
        Learning steps (paper 1e5; default 4000, reduced).
    policy_update_every : int
        ``N_upd`` (paper 2000; default 1000, reduced).
    learning_rate : float
        ``α`` (paper 1e-4).
    rule : {"normalised", "sgd"}
        See the module notes; ``"sgd"`` is the literal ``θ̃ ← θ̃ + α τ ∇Q``.
    td_scale : float
        ``τ_s`` of the normalised rule.
    step_decay : float
        ``κ`` of the Robbins–Monro step size ``α_k = α / (1 + k/κ)`` (``k`` the learning
        step; default 10⁴, see the module notes); 0 keeps the paper's constant ``α_k = α``.
    epsilon, explore_scale : float
        ε-greedy: probability and standard deviation (physical units) of ``e``.
    horizon, gamma : int, float
        ENMPC horizon and discount (the paper gives neither; N = 20, γ = 0.99).
    w : float
        ℓ1 weight of the state bounds, plant and ENMPC (default 1000; the paper's 1 makes
        violating ``X2 ≥ 25`` cheaper than meeting it, see the module notes).
    init : {"economic", "naive"}
        Initial θ: economic tuning (Zanon et al. 2016) or the naive guess.
    algorithm : {"batch-q", "dpg"}
        The paper's batch Q-learning (default) or the batch deterministic policy gradient
        (an experiment, :mod:`lqmpc.experiments.evaporator.agents`; there ``learning_rate``
        is the step length in normalised coordinates per batch).
    noise_scale : float
        Plant disturbance scale (0: plant = model, deterministic).
    seed : int
        Seed of the learning plant and of the exploration.
    eval_steps, eval_episodes : int
        Length and number of the held-out closed-loop comparisons.
    min_eigenvalue : float
        ``H_l, H_Vf ≻ 0`` means smallest eigenvalue ≥ this.
    """

    steps: int = 4000
    policy_update_every: int = 1000
    learning_rate: float = 1e-4
    rule: str = "normalised"
    td_scale: float = 1000.0
    step_decay: float = 10_000.0
    epsilon: float = 0.1
    explore_scale: float = 1.0
    horizon: int = 20
    gamma: float = 0.99
    w: float = 1000.0
    init: str = "economic"
    algorithm: str = "batch-q"
    noise_scale: float = 1.0
    seed: int = 0
    eval_steps: int = 500
    eval_episodes: int = 2
    min_eigenvalue: float = 1e-8

    def __post_init__(self) -> None:
        """Validate the settings."""
        if self.init not in INITS:
            raise ParameterError(f"init must be one of {INITS}; got {self.init!r}")
        if self.algorithm not in ALGORITHMS:
            raise ParameterError(
                f"algorithm must be one of {ALGORITHMS}; got {self.algorithm!r}")
        if self.rule not in RULES:
            raise ParameterError(f"rule must be one of {RULES}; got {self.rule!r}")
        for name in ("steps", "policy_update_every", "horizon", "eval_episodes"):
            if int(getattr(self, name)) < 1:
                raise ParameterError(f"{name} must be ≥ 1")
        if self.eval_steps < 0 or self.learning_rate <= 0 or self.td_scale <= 0:
            raise ParameterError("eval_steps ≥ 0, learning_rate > 0 and td_scale > 0 needed")
        if not (np.isfinite(self.step_decay) and self.step_decay >= 0):
            raise ParameterError(
                f"step_decay must be finite and ≥ 0 (0: constant α); got {self.step_decay!r}")
        if not (np.isfinite(self.explore_scale) and self.explore_scale >= 0):
            raise ParameterError(
                f"explore_scale must be finite and ≥ 0; got {self.explore_scale!r}")
        if not 0 <= self.epsilon <= 1:
            raise ParameterError(f"epsilon must be in [0, 1]; got {self.epsilon!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain dictionary (JSON-ready)."""
        return dataclasses.asdict(self)


def theta_scales(theta: NMPCTheta) -> Array:
    """Per-entry magnitude ``s_i`` of the flat θ (see the module notes)."""
    out = []
    for k in theta.learnable:
        arr = np.asarray(theta[k], dtype=float)
        if arr.ndim == 2:
            d = np.maximum(np.abs(np.diag(arr)), 1e-12)
            sc = np.sqrt(np.outer(d, d))
        else:
            with np.errstate(invalid="ignore"):
                sc = np.where(np.isfinite(arr), np.maximum(np.abs(arr), 1.0), 1.0)
        out.append(np.asarray(sc, dtype=float).ravel())
    return np.concatenate(out)


def naive_theta(w_lb: Array = X_LB, w_ub: Array = X_UB) -> NMPCTheta:
    """Return the paper's naive guess: ``H_l = I``, nominal bounds, all else 0."""
    return NMPCTheta.create(2, 2, H_l=np.eye(4), x_l=w_lb, x_u=w_ub)


def step_factor(config: EvaporatorConfig, k: int) -> float:
    """Robbins–Monro factor ``α_k / α = 1 / (1 + k/κ)`` (1 when ``config.step_decay = 0``).

    Parameters
    ----------
    config : EvaporatorConfig
        Supplies ``κ = config.step_decay``.
    k : int
        Learning step (0-based).

    Returns
    -------
    float
        The factor applied to the rule's step at step ``k``.

    Examples
    --------
    >>> step_factor(EvaporatorConfig(step_decay=1000.0), 3000)
    0.25
    """
    kappa = float(config.step_decay)
    return 1.0 if kappa == 0.0 else 1.0 / (1.0 + k / kappa)


#: What ``--algorithm dpg`` changes when the options are left unset (see :mod:`.agents`).
DPG_DEFAULTS = {"epsilon": 1.0, "explore_scale": 5.0, "learning_rate": 4e-3, "step_decay": 0.0}

#: Scale of the state deviations in the critic's features (X2 in %, P2 in kPa).
FEATURE_SCALE = np.array([2.0, 5.0])


def critic_features(s: Array, centre: Array) -> Array:
    """``φ(s) = (1, d₁, d₂, d₁², d₁d₂, d₂²)`` with ``d = (s − centre)/(2, 5)``; ``φ₁ = φ[:3]``.

    Examples
    --------
    >>> critic_features(np.array([27.0, 55.0]), np.array([25.0, 50.0])).tolist()
    [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    """
    d = (np.asarray(s, dtype=float) - centre) / FEATURE_SCALE
    return np.array([1.0, d[0], d[1], d[0] * d[0], d[0] * d[1], d[1] * d[1]])


def advantage_features(s: Array, centre: Array) -> Array:
    """``φ₁(s) = (1, d₁, d₂)``: the first three of :func:`critic_features`."""
    return critic_features(s, centre)[:3]
