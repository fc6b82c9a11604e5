r"""The evaporator's learners as configurations of the agents (batch Q-learning, batch DPG).

Batch deterministic policy gradient (``eq:PiGrad``)
---------------------------------------------------

The paper closes its evaporator section by suggesting policy-gradient methods where
Q-learning, a proxy for the policy, falls short (:mod:`lqmpc.experiments.evaporator`
measures that: the Q-learning fixed point keeps the learned bound ``x_l[X2]`` at ≈ 25, where
a back-off is worth several per cent). This module runs the deterministic policy gradient

.. math::

    ∇_θ J(π_θ) = \mathbb{E}\big[∇_θ π_θ(s)\, ∇_a Q_{π_θ}(s, a)|_{a = π_θ(s)}\big]

in batches, like the paper's batch Q-learning (θ replaced every ``N_upd`` steps):

1. The plant runs ``a = sat(π_θ(s) + e)``, ``e ~ N(0, σ² I)`` in a fraction ``ε`` of the steps
   (``config.epsilon``, ``config.explore_scale``; the gradient needs ``e ≠ 0``, so use
   ``ε = 1``). Every step solves ``V_θ(s)`` once and takes ``∇_θ π_θ(s)`` from its KKT system
   (:meth:`lqmpc.nmpc.NonlinearMPC.policy_sensitivity`); no ``Q_θ`` or ``V_θ(s_{k+1})`` solve
   is needed.
2. After each batch, a critic ``Q_w(s, a) = vᵀφ(s) + (a − π_θ(s))ᵀ W φ₁(s)`` is fitted by
   LSTD(0) with ``Q_w(s_{k+1}, π_θ(s_{k+1})) = vᵀφ(s_{k+1})``. ``φ`` holds the quadratic
   monomials of ``d = (s − x_s)/(2, 5)`` (``x_s`` the economic steady state), and
   ``φ₁ = (1, d)``. So ``∇_a Q_w(s) = W φ₁(s)`` is affine in the state. The paper leaves the
   parametrisation of ``Q_w`` open; this is an advantage that is linear in the action.
3. ``g = mean_k ∇_θ π_θ(s_k) W φ₁(s_k)`` estimates ``∇_θ J``. In the normalised coordinates
   ``η = (θ − θ₀)/s`` of :func:`lqmpc.experiments.evaporator.theta_scales`, θ takes a step of
   fixed length ``α_k`` (``α`` times the Robbins–Monro factor of ``config.step_decay``) down
   the estimated gradient, ``Δη = −α_k g_η/‖g_η‖``. ``H_l, H_Vf ≻ 0`` is enforced by the same
   projection as in Q-learning.

In :func:`build_agent` this is :class:`~lqmpc.learning.DPGActorCritic` with an
:class:`~lqmpc.learning.LSTDCritic` (``φ``, ``φ₁``: :func:`critic_features`), the update
strategy ``UpdateStrategy(N_upd)`` and the rule ``chain(normalised_step(α, s),
project_spd(...))``. This is an experiment next to the paper's method, not a replacement:
``lqmpc reproduce evaporator --algorithm dpg`` runs it with :data:`DPG_DEFAULTS`
(``--epsilon 1 --explore-scale 5 --learning-rate 4e-3 --step-decay 0``) and the same
held-out evaluation as the Q-learning runs.

Measured (w = 1000, 10⁵ steps, ``N_upd = 2000``)
-------------------------------------------------
``lqmpc reproduce evaporator --algorithm dpg --steps 100000 --n-upd 2000 --seeds 1..5
--eval-episodes 4 --jobs 2``, against the nominal (economic) tuning on the same held-out
noise (4 × 500 steps per seed):

========  ==============  ==============  ============  ====================
seed      ``L`` lower by  economic part   ``X2``        learned ``x_l[X2]``
========  ==============  ==============  ============  ====================
1         6.69 %          +1.98 %         +2.22         27.22
2         5.97 %          +2.02 %         +2.03         27.02
3         6.03 %          +2.09 %         +2.16         27.15
4         6.46 %          +1.94 %         +2.18         27.17
5         5.68 %          +2.10 %         +1.87         26.86
mean      6.16 ± 0.41 %   +2.03 ± 0.07 %  +2.09 ± 0.15
========  ==============  ==============  ============  ====================

On fresh seeds 6–10, run with the final code and ``--algorithm dpg`` alone
(:data:`DPG_DEFAULTS`): ``L`` 6.23, 5.98, 6.14, 6.31, 6.19 % lower (6.17 ± 0.12 %),
economic part +1.95 ± 0.29 %, ``X2`` +2.05 ± 0.20, ``x_l[X2]`` 26.7–27.3. The mean
violation of ``X2 ≥ 25`` falls from 0.66 to 0.11 (seeds 1–5) and 0.12 (seeds 6–10).

This is the size of the paper's "about 7 %", and of what a hand-made back-off of the bound
is worth (``x_l = 27``: 6.3 %, see :mod:`lqmpc.experiments.evaporator`). The policy
gradient finds it because it differentiates the closed-loop cost itself; Q-learning's fixed
point keeps ``x_l[X2]`` at ≈ 25 (1.2–1.4 % with the decreasing step, worse than nominal
with the paper's constant α). Almost all of the
change is in ``x_l[X2]``: the normalised gradient points along it (the next entries, cross
terms of ``H_l``, move 5–10× less), and ``c_f`` stays at ≈ −0.003. At 10⁵ steps ``x_l[X2]`` is
still rising, more slowly: +0.6 from 5·10⁴ to 8·10⁴ steps, +0.3 from 8·10⁴ to 10⁵
(seed means). Seed 1 continued to 2·10⁵ steps (resumed from its checkpoint) levels off:
``x_l[X2]`` 27.22, 27.61, 27.73, 27.75, 27.65, 27.84 at 10⁵, 1.2·10⁵, …, 2·10⁵, and ``L``
is then 6.88 % lower than nominal (``X2`` +2.84, mean violation 0.05).

Wall time: one ``V_θ`` solve and one ``∇θπθ`` per step, against three solves per Q-learning
step. Seeds 6–10 took 457–472 s each (4.7 ms per step), 24 min for the five with
``--jobs 2``; seeds 1–5, run in a process pool that did not cap the BLAS threads, took
630–700 s each. No failed solve or sensitivity in 10 × 10⁵ steps.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from ...evaporator import U_LB, U_UB, Evaporator, EvaporatorEnv, initial_theta
from ...learning import DPGActorCritic, LSTDCritic, QLearning, UpdateStrategy, rules
from ...learning.exploration import epsilon_greedy
from ...nmpc import NMPCTheta, NonlinearMPC
from .config import (
    EvaporatorConfig,
    advantage_features,
    critic_features,
    naive_theta,
    theta_scales,
)

__all__ = ["build", "build_agent", "learning_rule", "initial_vector", "MAX_ABS_THETA",
           "PD_FIELDS"]

#: ``|θ|`` beyond which a run has diverged (the raw θ of the paper holds entries ≈ 10⁴).
MAX_ABS_THETA = 1e12
#: The fields kept positive definite (the paper checks ``H_l, H_Vf ≻ 0`` every step).
PD_FIELDS = ("H_l", "H_Vf")


def build(config: EvaporatorConfig) -> dict[str, Any]:
    """Model, plant, learning scheme, behaviour scheme and initial θ for ``config``.

    One :class:`~lqmpc.nmpc.NonlinearMPC` solves ``Qθ̃`` and ``Vθ̃`` (it keeps a warm start
    per kind), a second one the behaviour policy.
    """
    model = Evaporator()
    tune = initial_theta(model, gamma=config.gamma)
    theta0 = tune.theta if config.init == "economic" else naive_theta()
    kw = dict(gamma=config.gamma, u_lb=U_LB, u_ub=U_UB, w=config.w, u_guess=tune.u_s)
    return {
        "model": model,
        "tune": tune,
        "theta0": theta0,
        "mpc": NonlinearMPC(model, config.horizon, **kw),
        "behaviour": NonlinearMPC(model, config.horizon, **kw),
        "env": EvaporatorEnv(model=model, noise_scale=config.noise_scale,
                             constraint_weight=config.w),
    }


def initial_vector(config: EvaporatorConfig, theta0: NMPCTheta) -> np.ndarray:
    """θ₀ flattened, projected to ``H_l, H_Vf ≻ 0`` first (the naive guess has ``H_Vf = 0``)."""
    vec0 = theta0.flatten()
    if min(theta0.min_eigenvalues().values()) < config.min_eigenvalue:
        proj = rules.project_spd(theta0, PD_FIELDS, min_eigenvalue=config.min_eigenvalue)
        vec0 = vec0 + proj.update(np.zeros_like(vec0), proj.init(vec0), vec0)[0]
    return vec0


def learning_rule(config: EvaporatorConfig, theta0: NMPCTheta) -> rules.GradientTransformation:
    """Return the rule of ``config``: its step, its schedule, the ``H_l, H_Vf ≻ 0`` projection.

    * batch Q-learning, ``rule="normalised"``: :func:`~lqmpc.learning.rules.rms_normalised`
      (``α``, the scales of :func:`theta_scales`, ``τ_s``); ``rule="sgd"``: the literal
      ``θ̃ ← θ̃ + α τ ∇Q``;
    * batch DPG: :func:`~lqmpc.learning.rules.normalised_step` (a step of length ``α`` in the
      normalised coordinates);
    * then ``α/(1 + k/κ)`` (:func:`~lqmpc.learning.rules.inverse_time`) when ``step_decay =
      κ > 0``, and :func:`~lqmpc.learning.rules.project_spd` on ``H_l, H_Vf``.
    """
    scales = theta_scales(theta0)
    if config.algorithm == "dpg":
        parts = [rules.normalised_step(config.learning_rate, scales)]
    elif config.rule == "normalised":
        parts = [rules.rms_normalised(config.learning_rate, scales, config.td_scale)]
    else:
        parts = [rules.sgd(config.learning_rate)]
    if config.step_decay > 0:
        parts.append(rules.scale_by_schedule(rules.inverse_time(config.step_decay)))
    parts.append(rules.project_spd(theta0, PD_FIELDS, min_eigenvalue=config.min_eigenvalue))
    return rules.chain(*parts)


def build_agent(config: EvaporatorConfig, parts: dict[str, Any] | None = None, *,
                reset: bool = True) -> QLearning | DPGActorCritic:
    """Build the agent of ``config`` on the ENMPC and the plant (reset with ``config.seed``).

    Parameters
    ----------
    config : EvaporatorConfig
        The run.
    parts : dict, optional
        The output of :func:`build` (built if omitted).
    reset : bool
        Reset the agent (plant seed ``config.seed``; exploration from the same seed).
    """
    parts = build(config) if parts is None else parts
    theta0: NMPCTheta = parts["theta0"]
    theta = theta0.unflatten(initial_vector(config, theta0))
    explore = epsilon_greedy(config.epsilon, config.explore_scale)
    rule = learning_rule(config, theta0)
    strategy = UpdateStrategy(config.policy_update_every)
    if config.algorithm == "dpg":
        centre = np.asarray(parts["tune"].x_s, dtype=float)
        critic = LSTDCritic(functools.partial(critic_features, centre=centre),
                            functools.partial(advantage_features, centre=centre))
        agent: QLearning | DPGActorCritic = DPGActorCritic(
            parts["env"], parts["behaviour"], theta, rule, critic=critic,
            update_strategy=strategy, gamma=config.gamma, exploration=explore,
            allow_subgradient=True, max_abs_theta=MAX_ABS_THETA,
        )
    else:
        agent = QLearning(
            parts["env"], parts["mpc"], theta, rule, gamma=config.gamma, exploration=explore,
            update_strategy=strategy, behaviour_mpc=parts["behaviour"], second_order=True,
            allow_subgradient=True, max_abs_theta=MAX_ABS_THETA,
        )
    if reset:
        agent.reset(seed=config.seed)
    return agent
