r"""Batch Q-learning of the evaporator's ENMPC (paper, section "Evaporation Process").

The pipeline of ``lqmpc reproduce evaporator`` (:mod:`lqmpc.cli.reproduce_evaporator`):

1. **Learning** (:func:`run_learning`, on the agents of :mod:`lqmpc.learning`). Batch
   Q-learning ``eq:Qlearning:OffPolicy``: the plant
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

The agents
----------
Both learners are configurations of the agents of :mod:`lqmpc.learning`, on the ENMPC
(:class:`lqmpc.nmpc.NonlinearMPC`, a :class:`~lqmpc.core.scheme.Scheme`) and the plant
(:class:`lqmpc.evaporator.EvaporatorEnv`, a Gymnasium environment); :func:`build_agent` builds
them:

* batch Q-learning is :class:`~lqmpc.learning.QLearning` with
  ``update_strategy=N_upd`` (the behaviour θ replaced every ``N_upd`` steps), ε-greedy
  exploration, ``second_order=True`` and the rule
  ``chain(rms_normalised(α, s, τ_s), scale_by_schedule(inverse_time(κ)), project_spd(...))``
  (see "The learning rate" and "A decreasing step size" below);
* batch DPG is :class:`~lqmpc.learning.DPGActorCritic` with an
  :class:`~lqmpc.learning.LSTDCritic` (features :func:`critic_features`), one actor step per
  batch of ``N_upd`` steps, and the rule ``chain(normalised_step(α, s), project_spd(...))``
  (see :mod:`lqmpc.experiments.evaporator.agents`).

The experiment loop is :func:`lqmpc.experiments.run_agent` (checkpoints, resume, chunked
history, progress), the held-out closed loops :func:`lqmpc.experiments.greedy_rollout`.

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
---------------------------------------------------------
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
direction is 40–170× flatter), against a TD error of mean magnitude ``|τ| ≈ 1500`` from the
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

The policy gradient of :mod:`lqmpc.experiments.evaporator.agents` (``--algorithm dpg``, the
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

from .agents import MAX_ABS_THETA, PD_FIELDS, build, build_agent, initial_vector, learning_rule
from .config import (
    ALGORITHMS,
    DPG_DEFAULTS,
    FEATURE_SCALE,
    FULL_RUN,
    INITS,
    RULES,
    EvaporatorConfig,
    advantage_features,
    critic_features,
    naive_theta,
    step_factor,
    theta_scales,
)
from .figures import plot_closed_loop, plot_learning
from .run import closed_loop, evaluate, reproduce_evaporator, run_learning, run_seed

__all__ = [
    "EvaporatorConfig",
    "naive_theta",
    "closed_loop",
    "INITS",
    "RULES",
    "ALGORITHMS",
    "DPG_DEFAULTS",
    "FEATURE_SCALE",
    "MAX_ABS_THETA",
    "PD_FIELDS",
    "step_factor",
    "theta_scales",
    "critic_features",
    "advantage_features",
    "build",
    "build_agent",
    "initial_vector",
    "learning_rule",
    "run_learning",
    "evaluate",
    "run_seed",
    "reproduce_evaporator",
    "plot_learning",
    "plot_closed_loop",
    "FULL_RUN",
]
