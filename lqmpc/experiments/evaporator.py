r"""Batch Q-learning of the evaporator's ENMPC (paper, section "Evaporation Process").

The pipeline of :mod:`lqmpc.reproduce_evaporator`:

1. **Learning** (:func:`run_learning`). Batch Q-learning ``eq:Qlearning:OffPolicy``: the plant
   (:class:`lqmpc.evaporator.EvaporatorEnv`) runs the behaviour policy ``πθ`` while ``θ̃`` is
   learned from ``τ_k = L(s_k, a_k) + γ V_θ̃(s_{k+1}) − Q_θ̃(s_k, a_k)``; ``θ ← θ̃`` every
   ``N_upd`` steps. Exploration is the paper's ε-greedy, ``a = sat(u0⋆ + e)`` in 10 % of the
   steps with ``e ~ N(0, σ² I)``, ``σ = explore_scale = 1`` **in physical units** (kPa of
   steam pressure, kg/min of cooling water), as the paper writes it. On inputs that range over
   ``[100, 400]`` this is a small perturbation (≈ 0.3 % of the range). ``H_l, H_Vf ≻ 0`` is
   checked after every update; a candidate that fails is projected back (eigenvalues raised to
   ``min_eigenvalue``) and the event counted (``counters["pd_projections"]``). The step size
   starts at the paper's ``α = 1e-4`` and decreases as ``α/(1 + k/10⁴)`` by default (see "A
   decreasing step size" below; ``step_decay = 0`` is the paper's constant α).
2. **Evaluation** (:func:`evaluate`). The nominal (initial) and the learned θ run greedily on
   the *same* held-out noise realisations (plant seeds disjoint from the learning seeds; the
   plant draws its disturbance independently of the action, so both schemes see the same
   disturbance sequence); the closed-loop differences in ``X2`` and in economic cost are the
   paper's Figure ``fig:nmpc_cl``.

Why not :class:`lqmpc.learning.QLearning`
------------------------------------------
The agents of :mod:`lqmpc.learning.agents` are typed to :class:`lqmpc.LinearMPC` and
:class:`lqmpc.Theta` (``isinstance`` checks in the constructor, ``MPCSolution`` in the action
fallback, ``grad_theta``/``licq`` in the gradient). An adapter would have to subclass
``LinearMPC``, which is not thin. The loop below is short; it reuses the learning rules
(:mod:`lqmpc.learning.rules`: ``sgd``, ``chain``, ``project_spd``) and the exploration
strategy (:func:`lqmpc.learning.exploration.epsilon_greedy`) unchanged.

The learning rate (α = 1e-4)
----------------------------
With the raw θ of the paper the plain step ``α τ ∇θQ`` cannot be used with ``α = 1e-4``: at
the economic tuning ``|τ| ≈ 800`` and ``‖∇θQ‖∞ ≈ 3·10⁵`` (the ``H_l`` entries collect
``½ Σ γᵏ z zᵀ`` with ``z ≈ (25, 50, 190, 215)``), so the first step moves θ by ``≈ 2·10⁴``
(``rule="sgd"`` keeps that literal rule; it diverges at once, see the tests). The paper does
not give its scaling. The default ``rule="normalised"`` applies ``α`` in normalised
coordinates, ``Δθ_i = α · (τ / τ_s) · (g_i / rms_i) · s_i``, where ``g = ∇θQ``, ``rms_i`` is the
running root-mean-square of ``g_i`` over the samples so far, ``τ_s = td_scale`` a fixed cost
scale (default 1000 ≈ the TD errors of the initial tuning, fixed so that a zero TD error
gives a zero step: the deterministic side experiment must leave θ unchanged) and ``s_i`` the
magnitude of the initial entry (``√|H_ii H_jj|`` for a Hessian entry ``H_ij``, ``max(|θ_i|,
1)`` otherwise). Each step then moves an entry by at most ``≈ α |τ|/τ_s`` of its own size.

The constraint weight w (default 1000, not the paper's 1)
--------------------------------------------------------
The paper fixes ``w = 1`` for the ℓ1 relaxation of the state bounds, in the plant cost and in
the ENMPC. At the optimal steady state the multiplier of ``X2 ≥ 25`` is ``μ ≈ 60.3``, and the
plant's disturbances make ``X2`` fluctuate with a standard deviation of ≈ 1.7 around what
the scheme aims at. Whether backing off from the bound pays is then a one-line argument:
raising the mean of ``X2`` by δ costs ``≈ μ δ`` economically and saves
``≈ w P(X2 < 25) δ`` of penalty, so the cost-optimal operation has ``P(X2 < 25) ≈ μ / w``.

* ``w = 1`` (the paper's number): ``μ / w > 1``, violating is *cheaper* than meeting the
  bound. The initial ENMPC already drives ``X2`` to ≈ 22, and the cost-optimal operation is
  lower still (the relaxed steady-state optimum is ``X2 ≈ 13.4``, see
  :mod:`lqmpc.evaporator`); a higher ``X2`` can only cost more. Measured in reduced runs
  (600 steps, 5 seeds): RL ended with ``X2`` 0.74 higher and 0.88 ± 0.52 % *more* expensive.
* ``w = 100``: ``P ≈ 0.6``, the optimum sits slightly *below* the bound; measured, RL lowers
  ``X2`` by ≈ 0.25 and gains ≈ 0.2 %.
* ``w = 1000``: ``P ≈ 0.06``, i.e. a back-off of ≈ 1.5 standard deviations. Measured with the
  nominal tuning and a shifted bound ``x_l = (25 + δ, 40)`` on the same two held-out noise
  realisations (400 steps): δ = 0, 0.5, 1, 2 give ``L`` = 6857, 6677, 6555, 6422 (the
  economic part alone 6211, 6240, 6269, 6323). That is the paper's qualitative statement (RL
  keeps ``X2`` higher to reduce the violation of the quality constraint) and its size
  (about 7 %).

So the reproduction uses ``w = 1000`` by default (``--w`` sets it; ``--w 1`` is the literal
reading) for the plant penalty and the ENMPC slacks alike. Note the consequence for the
comparison: at the economic optimum the bound is active, so keeping ``X2`` higher *must*
raise the economic part of the cost; the improvement the paper reports is in the stage cost
``L`` including the penalty, which :func:`evaluate` reports as ``cost``, next to the
economic part alone (``economic_cost``).

What batch Q-learning achieves (measured, w = 1000)
----------------------------------------------------
``lqmpc reproduce evaporator --steps S --n-upd 2000 --seeds 1..5 --eval-episodes 4``
(α = 1e-4, 500 held-out steps per episode):

* after 2·10⁴ steps RL is better on every seed: ``L`` 0.90 ± 0.43 % lower (0.33 … 1.37),
  ``X2`` 0.17 ± 0.08 higher, mean violation of ``X2 ≥ 25`` 0.66 → 0.58, and the economic
  part 0.22 ± 0.08 % *higher* (the price of the back-off, ≈ μ δ);
* the improvement does not last: over the first 10⁴ steps ``x_l[X2]`` rises to ≈ 25.3 and
  the training ``X2`` to ≈ 25.4, then both drift back while the mean TD error stays ≈ 0 (the
  Q-learning fixed point is not the best policy; ``c_f`` meanwhile learns the mean effect of
  the disturbances on ``X2``). After the paper's 10⁵ steps: ``L`` +0.05, −0.89, −1.22, −1.54,
  −0.64 % (seeds 1–5, negative = RL worse; −0.85 ± 0.61 %), ``X2`` +0.03, −0.12, −0.17,
  −0.23, −0.08, mean violation 0.66 → 0.72. A 10⁵-step seed took 18–25 min here (2–4
  processes on 2 cores).

So the ≈ 6 % available from backing off is reached neither by the paper's α nor by 10× more
(α = 1e-3, seed 1: after 10⁴ steps ``X2`` is 1.6 lower and ``L`` 14 % worse).

Why it drifts back: the model bias learns the true mean disturbance effect
--------------------------------------------------------------------------
In all five 10⁵-step runs ``c_f[X2]`` moves steadily, not randomly, from ≈ −0.025 (10⁴
steps) through ≈ +0.01 (4·10⁴) to +0.079, +0.078, +0.082, +0.115, +0.102 (10⁵, seeds 1–5),
while ``x_l[X2]`` falls from 25.3–25.5 to 24.9–25.1. The mean one-step effect of the plant's
disturbances on ``X2`` at the optimal steady state is ``E[F(x, u, d)] − F(x, u, d̄) =
(+0.077, +0.0007)`` (2·10⁵ draws): Q-learning is making the model *correct*. The nominal
model under-predicts ``X2`` by that much, which gives the nominal scheme a small free
back-off (its held-out mean ``X2`` is ≈ 25.1, not 25); correcting the model removes it.
Measured on seed 1's held-out episodes, the nominal θ with only ``c_f = (0.077, 0.0007)``
is 0.48 % *worse* (``X2`` −0.08). The policy's gain lives almost entirely in ``x_l[X2]``
(nominal θ with only ``x_l = (25.28, 40)``: +1.55 %, ``X2`` +0.28), which the TD fixed point
keeps at ≈ 25. Averaging the iterates does not rescue the constant-α run either: the
Polyak average of θ over steps 5·10⁴–10⁵ gives ``L`` −0.10, +0.16, −0.11, −0.52, −0.28 %
(seeds 1–5, 4 episodes), and ``c_f`` is still rising at 10⁵, so a longer run is not
expected to improve.

Exploration scale (``explore_scale``, ``--explore-scale``)
----------------------------------------------------------
The paper's ``e ~ N(0, 1)``, read in physical units, is ≈ 0.3 % of the input range. Reading
it in scaled units does not help. Near the steady state (``s = (25.5, 49.74)``, nominal θ),
``Q_θ(s, u0⋆ + σ e_1) − V_θ(s)`` is 2.7, 30 and 100 for σ = 1, 10, 30 (the ``F200``
direction is 40–170× flatter), against a TD error of mean magnitude |τ| ≈ 1500 from the
plant noise, so the action direction is barely seen. Measured on seed 3 (2 held-out
episodes): the ``L`` improvement of θ_k at k = 10⁴, 2·10⁴, 3·10⁴ is +2.42, +0.61, +0.70 %
(σ = 1), +2.39, +0.72, +0.78 % (σ = 10), +2.39, +0.58, +0.58 % (σ = 30); at 5·10⁴ steps
−0.84 % with σ = 10 (4 episodes, ``X2`` −0.12) and −0.93 % with σ = 1 (2 episodes). On
this seed the learning path does not depend on σ ≤ 30, so σ was not pursued at full
length; the paper's σ = 1 stays the default.

A decreasing step size (``step_decay``, ``--step-decay``)
---------------------------------------------------------
``α_k = α / (1 + k/κ)`` (Robbins–Monro, the default). With κ = 10⁴ (the length of the
initial transient; the step is α/11 at 10⁵) and everything else as above,
``lqmpc reproduce evaporator --steps 100000 --n-upd 2000 --seeds 1..5 --eval-episodes 4
--step-decay 10000``:

* RL is better on 5 of 5 seeds: ``L`` +1.67, +1.31, +1.27, +1.16, +1.40 % (seeds 1–5;
  +1.36 ± 0.19 %), ``X2`` +0.32, +0.26, +0.25, +0.22, +0.27 (+0.26 ± 0.03), economic part
  −0.36, −0.30, −0.30, −0.26, −0.31 % (i.e. higher, the price of the back-off), mean
  violation of ``X2 ≥ 25`` 0.66 → 0.55. 15–23 min per seed (≈ 9–13 ms per step, one
  process on a shared 2-core machine), 90 min for the five.
* Confirmed on fresh seeds 6–10 (not used for any choice; same command with ``--seeds
  6..10``): ``L`` +1.37, +1.18, +1.15, +1.20, +1.12 % (+1.20 ± 0.10 %), ``X2`` +0.23 ±
  0.02, economic part −0.27 ± 0.02 %, mean violation 0.66 → 0.56; 60 min for the five
  with ``--jobs 2``. Over all ten seeds RL is better on every one.
* A first-order preview from the constant-α increments, ``θ_0 + Σ_k Δθ_k/(1 + k/κ)``
  (evaluated before the run), predicted +1.44, +1.35, +1.34, +1.34, +1.49 %: the decreasing
  step is, to first order, a reweighting of the constant-α path towards its early part.

Read this honestly: the decreasing step does not reach a better fixed point; it stops the
drift of ``c_f`` towards the true model bias and keeps the ``x_l[X2]`` of the early
transient (at 10⁵ steps ``c_f[X2]`` = −0.035, −0.030, −0.029, −0.031, −0.032 and
``x_l[X2]`` = 25.28, 25.23, 25.22, 25.19, 25.23; constant α: +0.08 … +0.12 and 24.9 …
25.1). Since ``Σ α_k`` diverges (slowly, as ``κ ln k``), a much longer Robbins–Monro run
should drift back as well; measured, it barely does: seed 1 continued from its 10⁵-step
checkpoint to 3·10⁵ steps is still 1.36 % better than nominal (1.67 % at 10⁵; ``X2``
+0.25, ``x_l[X2]`` 25.25, ``c_f[X2]`` −0.034).
It is not the paper's rule (the paper gives a constant α, ``--step-decay 0``), but it is the
**default** (``EvaporatorConfig.step_decay = 10⁴``): it is the setting under which the
RL-tuned scheme beats the nominal tuning at the paper's length, with ``X2`` higher, as the
paper reports; with the constant α the same run ends worse than the nominal tuning. The gain
is about a fifth of the paper's 7 % and a quarter of what a plain back-off of the bound
(δ = 2) is worth, and the economic part alone is higher.

The policy gradient of :mod:`lqmpc.experiments.evaporator_dpg` (``--algorithm dpg``, the
remedy the paper itself suggests) differentiates the closed-loop cost directly and gets the
paper's size: ``L`` 6.16 ± 0.41 % lower on 5 of 5 seeds after 10⁵ steps (fresh seeds 6–10:
6.17 ± 0.12 %), ``X2`` +2.1, the learned ``x_l[X2]`` ≈ 27.

The naive initial guess (``--experiment naive``): not improved
--------------------------------------------------------------
``H_l = I``, nominal bounds, everything else 0, ``N_upd = 20000``. Its stage cost
``½‖(x, u)‖²`` makes inputs so expensive that the scheme sits at ``u = u_lb = (100, 100)``,
where ``X2 ≈ 13.5``. Held-out closed loop (500 steps, plant seed 1001):

========  ======================  =====================
w         naive guess ``L``       economic tuning ``L``
========  ======================  =====================
1         4965                    5993
1000      16270                   6793
========  ======================  =====================

With the paper's ``w = 1`` the naive guess is therefore already *cheaper* than the economic
tuning (it sits at the relaxed optimum, ``X2 ≈ 13.4``, see :mod:`lqmpc.evaporator`), so it
can only be "improved" by a lower ``X2``. With ``w = 1000`` (10⁵ steps, constant α, seed 1,
2093 s) θ moves a lot (``x_l[X2]`` 25 → 50.8, entries of ``H_l`` by up to 110 %, 2090 PD
projections of the naive ``H_Vf = 0``) but the closed loop does not change (``L`` 16463
before and after, −0.0006 %; ``X2`` 13.5): the inputs stay at their lower bounds. The
reason is the sign of the TD error. The naive scheme has no terminal cost and under-predicts
the cost to go (mean ``τ`` = +1010 over the first 10⁴ steps), and every cost entry whose
gradient has a fixed sign (``c_l``; ``h_l[u]``, since ``u > 0``; the diagonal of ``H_l``)
moves up to raise the predicted level: ``h_l`` ends at (0.77, 1.07, 1.03, 1.03), ``c_l`` at
1.03. Inputs become *more* expensive, the opposite of what would lift ``X2``. A policy
gradient cannot help here either: with both inputs on their (strongly active) lower bounds
``∇θπθ = 0`` exactly (measured after 30 closed-loop steps of the naive scheme), so
``eq:PiGrad`` is zero. The paper's claim that the naive guess improves is not reproduced.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..evaporator import U_LB, U_UB, X_LB, X_UB, Evaporator, EvaporatorEnv, initial_theta
from ..exceptions import DifferentiationError, DivergenceError, ParameterError
from ..learning import rules as _rules
from ..learning.exploration import epsilon_greedy
from ..nmpc import NMPCTheta, NonlinearMPC

__all__ = [
    "EvaporatorConfig",
    "naive_theta",
    "closed_loop",
    "INITS",
    "RULES",
    "ALGORITHMS",
    "normalised_sgd",
    "step_factor",
    "theta_scales",
    "build",
    "run_learning",
    "evaluate",
    "run_seed",
    "reproduce_evaporator",
    "FULL_RUN",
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
        of :mod:`lqmpc.experiments.evaporator_dpg` (an experiment; there ``learning_rate``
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


# ---------------------------------------------------------------------- θ and the rule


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


def normalised_sgd(learning_rate: float, scales: Array, td_scale: float):
    """``Δθ_i = α (τ/τ_s) (g_i/rms_i) s_i`` as a rule on ``td_gradient(τ, g) = −τ g``.

    The update receives ``−τ g``; ``g`` itself is passed as ``hessian`` (a vector, used only
    for the running root-mean-square ``rms_i``). The state is ``(count, Σ g_i²)``.
    """
    scales = np.asarray(scales, dtype=float)

    def init(params):
        del params
        return (0, np.zeros_like(scales))

    def update(updates, state, params=None, hessian=None):
        del params
        count, sq = state
        g = np.asarray(hessian, dtype=float)
        sq = sq + g * g
        count += 1
        rms = np.sqrt(sq / count)
        with np.errstate(invalid="ignore", divide="ignore"):
            direction = np.where(rms > 0, -np.asarray(updates) / rms, 0.0)
        # −τ g / rms → step = −α (−τ g/rms)/τ_s · s = α τ (g/rms) s / τ_s
        return learning_rate * direction * scales / td_scale, (count, sq)

    return _rules.GradientTransformation(init, update)


def naive_theta(w_lb: Array = X_LB, w_ub: Array = X_UB) -> NMPCTheta:
    """Return the paper's naive guess: ``H_l = I``, nominal bounds, all else 0."""
    return NMPCTheta.create(2, 2, H_l=np.eye(4), x_l=w_lb, x_u=w_ub)


def build(config: EvaporatorConfig) -> dict[str, Any]:
    """Model, plant, learning scheme, behaviour scheme and initial θ for ``config``."""
    model = Evaporator()
    tune = initial_theta(model, gamma=config.gamma)
    theta0 = tune.theta if config.init == "economic" else naive_theta()
    kw = dict(gamma=config.gamma, u_lb=U_LB, u_ub=U_UB, w=config.w, u_guess=tune.u_s)
    return {
        "model": model,
        "tune": tune,
        "theta0": theta0,
        "mpc": NonlinearMPC(model, config.horizon, **kw),  # Qθ̃ and Vθ̃ of the TD error
        "mpc_q": NonlinearMPC(model, config.horizon, **kw),
        "behaviour": NonlinearMPC(model, config.horizon, **kw),
        "env": EvaporatorEnv(model=model, noise_scale=config.noise_scale,
                             constraint_weight=config.w),
    }


def _rule(config: EvaporatorConfig, theta0: NMPCTheta):
    base = (normalised_sgd(config.learning_rate, theta_scales(theta0), config.td_scale)
            if config.rule == "normalised" else _rules.sgd(config.learning_rate))
    return base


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


def _pd_ok(theta: NMPCTheta, floor: float) -> bool:
    return min(theta.min_eigenvalues().values()) >= floor


# ---------------------------------------------------------------------- learning


def _retry(fn, args, guess):
    """Solve warm; on failure retry from ``guess`` (e.g. Vθ(s) for Qθ(s, a)), then cold."""
    sol = fn(*args)
    if sol.success:
        return sol
    if guess is not None:
        sol = fn(*args, guess=guess)
        if sol.success:
            return sol
    return fn(*args, warm=False)


def _fresh_state(config: EvaporatorConfig, parts: dict[str, Any]) -> dict[str, Any]:
    theta0 = parts["theta0"]
    vec0 = theta0.flatten()
    if not _pd_ok(theta0, config.min_eigenvalue):  # the naive guess has H_Vf = 0
        proj = _rules.project_spd(theta0, ("H_l", "H_Vf"), min_eigenvalue=config.min_eigenvalue)
        vec0 = vec0 + proj.update(np.zeros_like(vec0), proj.init(vec0), vec0)[0]
    env = parts["env"]
    s, _ = env.reset(seed=config.seed)
    ss = np.random.SeedSequence(config.seed)
    explore = epsilon_greedy(config.epsilon, config.explore_scale)
    return {
        "k": 0, "vec0": vec0, "vec": vec0.copy(), "bvec": vec0.copy(), "s": np.asarray(s),
        "rule_state": _rule(config, theta0).init(vec0),
        "explore_state": explore.init(ss.spawn(1)[0]), "env": pickle.dumps(env),
        "prev_u": None, "vb": None,
        "hist": {"theta": vec0[None].copy()},  # sized by _history_arrays
        "counters": {"updates": 0, "skipped": 0, "failed_solves": 0, "subgradients": 0,
                     "fallback_actions": 0, "replacements": 0, "pd_projections": 0,
                     "explored": 0},
        "wall_s": 0.0,
    }


def _history_arrays(hist: dict[str, Any], k: int, steps: int, nx: int, nu: int,
                    ) -> dict[str, Array]:
    """Return the first ``k`` steps of ``hist`` in arrays with room for ``steps`` steps.

    A checkpoint then pickles the used rows of a few arrays (38 MB, ≈ 0.2 s at 10⁵ steps)
    rather than per-step lists (47 MB, 1.5 s each, written every ``checkpoint_every``
    steps). Older checkpoints that hold lists, and a run extended to more steps, are
    converted here.
    """
    n = np.asarray(hist["theta"][0]).size
    shapes = {"theta": (steps + 1, n), "td": (steps,), "cost": (steps,), "x": (steps, nx),
              "u": (steps, nu), "flags": (steps,)}
    out = {}
    for key, shape in shapes.items():
        arr = np.full(shape, np.nan)
        used = k + 1 if key == "theta" else k
        if used:
            arr[:used] = np.asarray(hist[key], dtype=float)[:used]
        out[key] = arr
    return out


def _used_rows(state: dict[str, Any]) -> dict[str, Array]:
    """Return views of the history rows of the steps taken (the arrays have room for more)."""
    k = state["k"]
    return {key: v[: k + (key == "theta")] for key, v in state["hist"].items()}


def _save(path: Path, state: dict[str, Any], config: EvaporatorConfig) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps({"config": config.to_dict(),
                                  "state": {**state, "hist": _used_rows(state)}}))
    os.replace(tmp, path)


def _load_state(config: EvaporatorConfig, checkpoint: Path | None, resume: bool,
                ) -> dict[str, Any] | None:
    """Return the state saved in ``checkpoint`` when resuming (same config), else None."""
    if resume and checkpoint is not None and Path(checkpoint).exists():
        saved = pickle.loads(Path(checkpoint).read_bytes())
        if saved["config"] != config.to_dict():
            raise ParameterError(f"checkpoint {checkpoint} was written for another config")
        return saved["state"]
    return None


def _open_history(state: dict[str, Any], config: EvaporatorConfig, env: EvaporatorEnv,
                  ) -> dict[str, Array]:
    state["hist"] = _history_arrays(state["hist"], state["k"], max(config.steps, state["k"]),
                                    *env.observation_space.shape, *U_LB.shape)
    return state["hist"]


def _record_step(state: dict[str, Any], tau: float, L: float, s: Array, a: Array,
                 flag: int) -> None:
    """Store step ``k`` (and the θ after it) in the history; ``k ← k + 1``."""
    h, k = state["hist"], state["k"]
    h["td"][k] = tau
    h["cost"][k] = L
    h["x"][k] = s
    h["u"][k] = a
    h["flags"][k] = flag
    h["theta"][k + 1] = state["vec"]
    state["k"] = k + 1


def _behave(state: dict[str, Any], beh: NonlinearMPC, explore, s: Array, theta: NMPCTheta,
            ) -> tuple[Array, Array, Any]:
    """Return the behaviour action ``(a, u0, solution)``, ``a = sat(u0 + e)``, ``u0 = πθ(s)``.

    When the solve fails, ``u0`` is the last good input (counted as a fallback).
    """
    c = state["counters"]
    vb = _retry(beh.value, (s, theta), None)
    if vb.success:
        u0 = vb.u0.copy()
        state["prev_u"] = u0
    else:
        c["failed_solves"] += 1
        c["fallback_actions"] += 1
        u0 = state["prev_u"] if state["prev_u"] is not None else 0.5 * (U_LB + U_UB)
    moves = state["explore_state"].moves
    a, state["explore_state"] = explore.sample(u0, state["explore_state"], U_LB, U_UB)
    c["explored"] += int(state["explore_state"].moves != moves)
    return a, u0, vb


def _after_step(state: dict[str, Any], env: EvaporatorEnv, config: EvaporatorConfig,
                checkpoint: Path | None, checkpoint_every: int,
                progress: Callable[[int, int], None] | None, t0: float) -> float:
    """Report progress and write the checkpoint when due; returns the new timer start."""
    if progress is not None:
        progress(state["k"], config.steps)
    if checkpoint is not None and checkpoint_every and state["k"] % checkpoint_every == 0:
        state["env"] = pickle.dumps(env)
        state["wall_s"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        _save(Path(checkpoint), state, config)
    return t0


def _finish(state: dict[str, Any], env: EvaporatorEnv, config: EvaporatorConfig,
            checkpoint: Path | None, theta0: NMPCTheta, t0: float) -> dict[str, Any]:
    """Write the final checkpoint and return the run's result (see :func:`run_learning`)."""
    state["env"] = pickle.dumps(env)
    state["wall_s"] += time.perf_counter() - t0
    if checkpoint is not None:
        _save(Path(checkpoint), state, config)
    return {
        "theta0": theta0.unflatten(state["vec0"]),
        "theta": theta0.unflatten(state["vec"]),
        "hist": {key: v.copy() for key, v in _used_rows(state).items()},
        "counters": dict(state["counters"]),
        "labels": theta0.labels(),
        "wall_s": state["wall_s"],
    }


def run_learning(
    config: EvaporatorConfig,
    *,
    checkpoint: Path | None = None,
    checkpoint_every: int = 500,
    resume: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Batch Q-learning for ``config.steps`` steps; returns the run state (histories, θ).

    Parameters
    ----------
    config : EvaporatorConfig
        The run.
    checkpoint : Path, optional
        Pickle file written atomically every ``checkpoint_every`` steps and at the end.
    checkpoint_every : int
        Steps between checkpoints (0: only at the end).
    resume : bool
        Continue from ``checkpoint`` if it exists (same config required). The solvers' warm
        starts are not stored: a resumed run agrees with an uninterrupted one to the SQP
        tolerance, not bit for bit.
    progress : callable, optional
        ``progress(k, steps)`` after every step.

    Returns
    -------
    dict
        ``theta0``/``theta`` (:class:`NMPCTheta`), ``hist`` (arrays ``theta (k+1, n)``,
        ``td``, ``cost``, ``x``, ``u``, ``flags``), ``counters``, ``labels``, ``wall_s``.
    """
    parts = build(config)
    theta0: NMPCTheta = parts["theta0"]
    state = _load_state(config, checkpoint, resume) or _fresh_state(config, parts)
    env: EvaporatorEnv = pickle.loads(state["env"])
    rule = _rule(config, theta0)
    explore = epsilon_greedy(config.epsilon, config.explore_scale)
    proj = _rules.project_spd(theta0, ("H_l", "H_Vf"), min_eigenvalue=config.min_eigenvalue)
    mpc, mpc_q, beh = parts["mpc"], parts["mpc_q"], parts["behaviour"]
    gamma = config.gamma
    _open_history(state, config, env)
    c = state["counters"]
    theta = theta0.unflatten(state["vec"])
    btheta = theta0.unflatten(state["bvec"])
    s = np.asarray(state["s"], dtype=float)
    t0 = time.perf_counter()

    def act(s_now, bth):
        a, _, vb = _behave(state, beh, explore, s_now, bth)
        state["vb"] = vb if vb.success else None
        return a

    a = act(s, btheta)
    while state["k"] < config.steps:
        s_next, _, _, _, info = env.step(a)
        a_app = np.asarray(info["action"], dtype=float)
        L = float(info["cost"])
        q = _retry(mpc_q.action_value, (s, a_app, theta), state.get("vb"))
        v = _retry(mpc.value, (s_next, theta), None)
        tau = float("nan")
        flag = 0
        if q.success and v.success:
            tau = L + gamma * v.value - q.value
            try:
                g = mpc_q.grad_theta(q, allow_subgradient=True).flatten()
            except DifferentiationError:
                g = None
            if g is not None and np.isfinite(tau) and np.all(np.isfinite(g)):
                c["subgradients"] += int(q.n_weakly_active > 0)
                step, rs = rule.update(_rules.td_gradient(tau, g), state["rule_state"],
                                       state["vec"], g)
                step = step * step_factor(config, state["k"])
                new = state["vec"] + step
                if not np.all(np.isfinite(new)) or np.abs(new).max() > 1e12:
                    raise DivergenceError(
                        f"step {state['k']}: θ became non-finite or > 1e12 (rule "
                        f"{config.rule!r}, α = {config.learning_rate:g}); the run diverged")
                cand = theta0.unflatten(new)
                if not _pd_ok(cand, config.min_eigenvalue):
                    new = new + proj.update(np.zeros_like(new), proj.init(new), new)[0]
                    cand = theta0.unflatten(new)
                    c["pd_projections"] += 1
                state["vec"], state["rule_state"], theta = new, rs, cand
                c["updates"] += 1
                flag = 1
            else:
                c["skipped"] += 1
        else:
            c["failed_solves"] += int(not q.success) + int(not v.success)
            c["skipped"] += 1
        _record_step(state, tau, L, s, a_app, flag)
        s = np.asarray(s_next, dtype=float)
        state["s"] = s
        if state["k"] % config.policy_update_every == 0:
            state["bvec"] = state["vec"].copy()
            btheta = theta
            c["replacements"] += 1
        a = act(s, btheta)
        t0 = _after_step(state, env, config, checkpoint, checkpoint_every, progress, t0)
    return _finish(state, env, config, checkpoint, theta0, t0)


# ---------------------------------------------------------------------- evaluation


def closed_loop(config: EvaporatorConfig, theta: NMPCTheta, env_seed: int) -> dict[str, Array]:
    """Greedy closed loop of ``θ`` on the plant seeded with ``env_seed``."""
    parts = build(config)
    mpc, env = parts["behaviour"], parts["env"]
    s, _ = env.reset(seed=env_seed)
    X, U, eco, cost = [], [], [], []
    u_prev = parts["tune"].u_s
    fails = 0
    for _ in range(config.eval_steps):
        sol = mpc.value(s, theta)
        if sol.success:
            u_prev = sol.u0.copy()
        else:
            fails += 1
        X.append(np.asarray(s, dtype=float))
        s, _, _, _, info = env.step(u_prev)
        U.append(info["action"])
        eco.append(info["economic_cost"])
        cost.append(info["cost"])
    return {"x": np.array(X), "u": np.array(U), "economic_cost": np.array(eco),
            "cost": np.array(cost), "failed_solves": np.array(fails)}


def evaluate(config: EvaporatorConfig, theta0: NMPCTheta, theta: NMPCTheta) -> dict[str, Any]:
    """Nominal vs learned θ on ``config.eval_episodes`` held-out noise realisations.

    Plant seeds ``10_000 + 100·seed + e`` never occur in learning (which uses ``seed``).
    """
    per = []
    for e in range(config.eval_episodes):
        es = 10_000 + 100 * config.seed + e
        nom = closed_loop(config, theta0, es)
        rl = closed_loop(config, theta, es)
        per.append({"env_seed": es, "nominal": nom, "rl": rl})
    def agg(key, which):
        return float(np.mean([p[which][key].mean() for p in per]))
    def agg_x2(which):
        return float(np.mean([p[which]["x"][:, 0].mean() for p in per]))
    def viol(which):
        return float(np.mean([np.maximum(0.0, X_LB[0] - p[which]["x"][:, 0]).mean()
                              for p in per]))
    out = {
        "episodes": per,
        "nominal": {"economic_cost": agg("economic_cost", "nominal"),
                    "cost": agg("cost", "nominal"), "X2": agg_x2("nominal"),
                    "X2_violation": viol("nominal")},
        "rl": {"economic_cost": agg("economic_cost", "rl"), "cost": agg("cost", "rl"),
               "X2": agg_x2("rl"), "X2_violation": viol("rl")},
    }
    n, r = out["nominal"], out["rl"]
    out["improvement_pct"] = {
        "economic_cost": 100.0 * (n["economic_cost"] - r["economic_cost"]) / n["economic_cost"],
        "cost": 100.0 * (n["cost"] - r["cost"]) / n["cost"],
    }
    out["X2_difference"] = r["X2"] - n["X2"]
    return out


# ---------------------------------------------------------------------- one seed, figures


def _json_ready(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _json_ready(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_ready(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return o


def running_mean(x: Array, window: int) -> Array:
    """Trailing mean over ``window`` samples (NaN ignored)."""
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x)
    cs = np.concatenate([[0.0], np.cumsum(np.where(ok, x, 0.0))])
    cn = np.concatenate([[0], np.cumsum(ok)])
    idx = np.arange(1, x.size + 1)
    lo = np.maximum(0, idx - window)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (cs[idx] - cs[lo]) / (cn[idx] - cn[lo])


def plot_learning(result: dict[str, Any], out: Path, scales: Array) -> Path:
    """Figure ``fig:nmpc_learn``: increments θ − θ₀ (relative to s_i) and τ averaged (1000)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    th = result["hist"]["theta"]
    inc = (th - th[0]) / scales
    steps = np.arange(th.shape[0])
    labels = list(result.get("labels", []))
    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    # the entries that carry the policy change (see the module notes) in colour, with
    # their physical increments; the cost entries in grey
    named = {"x_l[0]": "x_l[X2]", "c_f[0]": "c_f[X2]", "c_f[1]": "c_f[P2]"}
    keep = [i for i, lab in enumerate(labels) if lab not in named]
    ax[0].plot(steps, inc[:, keep] if labels else inc, lw=0.6, color="0.7")
    for lab, name in named.items():
        if lab in labels:
            i = labels.index(lab)
            ax[0].plot(steps, inc[:, i], lw=1.2,
                       label=f"{name}: {th[0, i]:+.3g} → {th[-1, i]:+.3g}")
    if any(lab in labels for lab in named):
        ax[0].plot([], [], lw=0.6, color="0.7", label="cost entries (λθ, Vfθ, lθ), x_u")
        ax[0].legend(loc="best", fontsize=8)
    ax[0].set_ylabel("(θ − θ₀) / s")
    ax[0].set_title("parameter increments (relative to each entry's scale)")
    td = result["hist"]["td"]
    k = np.arange(1, td.size + 1)
    ax[1].plot(k, running_mean(td, 1000), label="mean τ")
    ax[1].plot(k, running_mean(np.abs(td), 1000), label="mean |τ|", alpha=0.7)
    ax[1].axhline(0, color="k", lw=0.5)
    ax[1].set_ylabel("TD error (preceding 1000)")
    ax[1].set_xlabel("step")
    ax[1].legend(loc="upper right")
    fig.tight_layout()
    path = out / "learning.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_closed_loop(ev: dict[str, Any], out: Path) -> Path:
    """Figure ``fig:nmpc_cl``: RL − nominal in X2, in ``L`` and in its economic part.

    First held-out episode, with the running mean of the cost differences (dashed).
    """
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    ep = ev["episodes"][0]
    fig, ax = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    ax[0].plot(ep["rl"]["x"][:, 0] - ep["nominal"]["x"][:, 0])
    ax[0].set_ylabel("ΔX2 (RL − nominal)")
    for a, key, label in ((ax[1], "cost", "Δ L (with penalty)"),
                          (ax[2], "economic_cost", "Δ economic cost")):
        d = ep["rl"][key] - ep["nominal"][key]
        a.plot(d, lw=0.8)
        a.plot(np.cumsum(d) / np.arange(1, d.size + 1), "k--", lw=1.0, label="running mean")
        a.set_ylabel(label)
        a.legend(loc="upper right")
    for a in ax:
        a.axhline(0, color="k", lw=0.5)
    ax[2].set_xlabel("step")
    fig.tight_layout()
    path = out / "closed_loop.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run_seed(
    config: EvaporatorConfig,
    out: Path,
    *,
    checkpoint_every: int = 500,
    resume: bool = False,
    figures: bool = True,
    progress: bool = False,
) -> dict[str, Any]:
    """Learn, evaluate and write ``metrics.json`` (+ figures, θ) for one seed to ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bar = None
    cb = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.steps, desc=f"seed {config.seed}", leave=False)

        def cb(k, n):
            bar.n = k
            bar.refresh() if k % 50 == 0 or k == n else None

    if config.algorithm == "dpg":
        from .evaporator_dpg import run_dpg as learn
    else:
        learn = run_learning
    try:
        res = learn(config, checkpoint=out / "checkpoint.pkl",
                    checkpoint_every=checkpoint_every, resume=resume, progress=cb)
    except DivergenceError as exc:
        m = {"config": config.to_dict(), "diverged": str(exc)}
        (out / "metrics.json").write_text(json.dumps(_json_ready(m), indent=2))
        return m
    finally:
        if bar is not None:
            bar.close()
    t1 = time.perf_counter()
    ev = evaluate(config, res["theta0"], res["theta"]) if config.eval_steps else None
    eval_wall = time.perf_counter() - t1
    th = res["hist"]["theta"]
    scales = theta_scales(res["theta0"])
    rel = np.abs(th[-1] - th[0]) / scales
    td = res["hist"]["td"]
    td = td[np.isfinite(td)]  # DPG has no TD error in its first batch; skipped steps neither
    n_tail = max(1, min(1000, td.size // 4))
    first, last = td[:n_tail], td[-n_tail:]
    m: dict[str, Any] = {
        "config": config.to_dict(),
        "counters": res["counters"],
        "learning_wall_s": res["wall_s"],
        "eval_wall_s": eval_wall,
        "s_per_step": res["wall_s"] / max(1, config.steps),
        "theta_rel_change_max": float(rel.max()),
        "theta_rel_change": dict(zip(res["labels"], rel.tolist(), strict=True)),
        "td_mean_first": float(first.mean()) if td.size else float("nan"),
        "td_mean_last": float(last.mean()) if td.size else float("nan"),
        "td_abs_mean_first": float(np.abs(first).mean()) if td.size else float("nan"),
        "td_abs_mean_last": float(np.abs(last).mean()) if td.size else float("nan"),
        "min_eigenvalues_final": res["theta"].min_eigenvalues(),
        "train_X2_mean": float(res["hist"]["x"][:, 0].mean()),
    }
    if ev is not None:
        m["evaluation"] = {k: v for k, v in ev.items() if k != "episodes"}
    (out / "metrics.json").write_text(json.dumps(_json_ready(m), indent=2))
    (out / "theta.json").write_text(json.dumps(
        {"initial": res["theta0"].to_dict(), "learned": res["theta"].to_dict()}, default=float))
    np.savez_compressed(out / "history.npz", **res["hist"])
    if figures:
        plot_learning(res, out, scales)
        if ev is not None:
            plot_closed_loop(ev, out)
    return m


def _run_one(args):
    config, out, kw = args
    return run_seed(config, out, **kw)


def _stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=float)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0,
            "min": float(a.min()), "max": float(a.max()), "n": int(a.size)}


def reproduce_evaporator(
    config: EvaporatorConfig,
    seeds: list[int],
    out: Path,
    *,
    jobs: int = 1,
    checkpoint_every: int = 500,
    resume: bool = False,
    figures: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Run ``seeds`` (in ``jobs`` processes), write ``out/seed-K/`` and ``out/metrics.json``.

    Returns the summary: per-seed improvement (economic cost and total cost, %), X2
    difference, and their mean/std/min/max across seeds.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = [(dataclasses.replace(config, seed=s), out / f"seed-{s}",
              {"checkpoint_every": checkpoint_every, "resume": resume, "figures": figures,
               "progress": progress and jobs == 1}) for s in seeds]
    t0 = time.perf_counter()
    if jobs > 1:  # joblib's processes (loky) also cap each worker's BLAS threads (to
        # cores // jobs), so parallel seeds do not oversubscribe the cores: two DPG seeds
        # on two cores ran at 4.5 ms per step, against 11 in a ProcessPoolExecutor
        from joblib import Parallel, delayed

        per = Parallel(n_jobs=jobs)(delayed(_run_one)(t) for t in tasks)
    else:
        per = [_run_one(t) for t in tasks]
    wall = time.perf_counter() - t0
    ok = [m for m in per if "evaluation" in m]
    summary: dict[str, Any] = {
        "config": {k: v for k, v in config.to_dict().items() if k != "seed"},
        "seeds": list(seeds),
        "wall_s": wall,
        "diverged": {s: m["diverged"] for s, m in zip(seeds, per, strict=True)
                     if "diverged" in m},
    }
    if ok:
        ev = [m["evaluation"] for m in ok]
        sps = float(np.mean([m["s_per_step"] for m in ok]))
        summary.update({
            "improvement_economic_cost_pct": _stats(
                [e["improvement_pct"]["economic_cost"] for e in ev]),
            "improvement_cost_pct": _stats([e["improvement_pct"]["cost"] for e in ev]),
            "X2_difference": _stats([e["X2_difference"] for e in ev]),
            "X2_violation_nominal": _stats([e["nominal"]["X2_violation"] for e in ev]),
            "X2_violation_rl": _stats([e["rl"]["X2_violation"] for e in ev]),
            "theta_rel_change_max": _stats([m["theta_rel_change_max"] for m in ok]),
            "s_per_learning_step": sps,
            "full_run_estimate_s": sps * FULL_RUN["steps"],
            "per_seed": {int(m["config"]["seed"]): {
                "improvement_pct": m["evaluation"]["improvement_pct"],
                "X2_difference": m["evaluation"]["X2_difference"],
                "counters": m["counters"]} for m in ok},
        })
    (out / "metrics.json").write_text(json.dumps(_json_ready(summary), indent=2))
    return summary
