r"""Scenario-tree linear MPC: the scheme of section "Robust NMPC Using Scenario Trees".

The paper (``sec:Tree``) reads a scenario tree as a stochastic model with a discrete
distribution, ``P[ŝ₊ | s, a] = Σ_i W_i δ(ŝ₊ − f_i(s, a))``, ``W_i ≥ 0``, ``Σ W_i = 1``, and
makes the probabilities ``W_i`` learnable parameters next to the rest of θ. Here the
``N_s`` models are linear, ``f_i(x, u) = A_i x + B_i u + b_i``, each kept for the whole
horizon (one branching at stage 0), and the scheme is the expectation of the scenario costs

.. math::

    V_θ(s) = \min \sum_{i=1}^{N_s} W_i\, J_i(x^i, u^i, σ^i)
    \quad\text{s.t.}\quad x^i_{k+1} = A_i x^i_k + B_i u^i_k + b_i,\; x^i_0 = s,
    \quad u^i_k = u_k \;(k < N_r),

with ``J_i`` the cost of ``eq:param_nmpc:valuefunction`` (``V0``, ``λθ``, the stage, terminal
and slack costs) along scenario ``i``, the relaxed state bounds ``eq:Const:Relaxation`` and the
input bounds imposed in every scenario. Non-anticipativity shares the inputs
``u_0 … u_{N_r−1}`` (``robust_horizon = N_r``; at least ``u_0``, the applied input ``πθ(s)``).
Slacks are per scenario (the expected ℓ1 penalty, ``slacks="per_scenario"``) or shared by all
scenarios (``slacks="shared"``: one ``σ_k`` bounds the violation of every scenario, i.e. the
worst-case penalty). ``Qθ(s, a)`` adds ``u_0 = a`` (``eq:Input:Embedding``).

Parametrisation of the probabilities: **softmax of logits**, ``W = softmax(θ.logits)``. Any
update of the logits keeps ``W`` in the open simplex (``W_i > 0``, ``Σ W_i = 1``), so plain
gradient or Newton steps need no projection; ``W_i = 0`` is not representable (drop the
scenario instead). The softmax is invariant to a common shift of the logits, so the gradient
``∂/∂logits_j = W_j (J_j − Σ_i W_i J_i)`` sums to zero.

Scenario models are offsets of the shared model of θ: ``A_i = A + dA_i``, ``B_i = B + dB_i``,
``b_i = b + db_i`` (:data:`TREE_FIELDS`). Learning ``A, B, b`` moves all scenarios together
(as in the paper's θ); the spread ``dA, dB, db`` may be learned as well.

The QP keeps the structure of :mod:`lqmpc.mpc.qp`: both builders assemble the tree from the
nominal builder's per-scenario data (so one scenario gives the nominal QP number for number),
with variables ``[u_0..u_{N_r−1} (shared), u^1_{N_r..N−1}, …, u^{N_s}_{N_r..N−1}, σ, (x^1, …,
x^{N_s} in the sparse form)]``. The sparse form has a fixed sparsity pattern (OSQP value
updates, warm starts), the condensed form eliminates each scenario's states (DAQP).

Multipliers (``eq:NMPCQgradient``): every scenario keeps the sign conventions of
:class:`lqmpc.mpc.qp.Structured`; ``χ^i``, ``μ^i`` are the multipliers of scenario ``i``'s own
dynamics and bounds in the Lagrangian ``Σ_i W_i J_i + Σ_i χ^{iᵀ}(f_i − x^i_+) + …`` (they are
*not* divided by ``W_i``). The bound on a shared input or a shared slack is one constraint;
its multiplier is repeated in every scenario's record. The stage-0 bound multipliers (closed
form, ``x_0 = s``) are split as ``W_i μ_0``.

Learning the tree (measured)
----------------------------
``python benchmarks/bench_tree.py --learning --steps 20000 --seeds 1,2,3,4,5 --alphas 1e-5``
runs on-policy Q-learning (``eq:Qlearning:OnPolicy``, SGD) of the nominal scheme, of the tree
of :func:`lqmpc.examples.paper_tree_mpc` (uniform ``W`` on ``e ∈ {−0.1, −0.05, 0}``) and of the
same tree with ``W = (0.02, 0.08, 0.9)`` (underestimates the noise), then runs the start and
learned θ greedily on the same evaluation noise (1000 steps; cost = mean stage cost, viol =
steps with ``x₁ < 0``). Means over the 5 seeds:

=========================  ==============  ==================  =====================
scheme                     start           learned, no         learned, ε-greedy
                                           exploration         (``--epsilon 0.2``)
=========================  ==============  ==================  =====================
nominal                    1.732 (517)     0.0365 (1.4)        0.0369 (9.6)
tree, uniform W            0.0367 (0)      0.0388 (0)          **0.0310 (0)**
tree, misweighted W        0.0862 (57)     0.0329 (10.8)       0.0317 (0.2)
=========================  ==============  ==================  =====================

* **Exploration is what makes Q-learning improve the tree.** Without it ``a = πθ(s)`` at
  every step, so ``Qθ(s, a) = Vθ(s)`` and the TD error carries no information on how ``Q``
  depends on the action; Q-learning then fits ``Vθ`` along the closed loop, mostly through a
  more pessimistic ``b`` (first entry → −0.004), and the well-weighted tree drifts *up*:
  0.0367 → 0.0388 (+6 %, all 5 seeds); +1.5 % with the paper's α = 1e-6 over 5·10⁴ steps,
  +6 % with ``H_l, H_Vf`` learnable too, +43 % with the LSTD rule (α = 5e-3, 5000 steps),
  worse with DPG as well; learning only ``V0, x̲, x̄, f, W`` leaves it unchanged (1–3 seeds
  each). With ε-greedy exploration (``a = sat(πθ(s) + e)`` in 20 % of the
  steps, ``e ~ N(0, 0.3²)``; ``--epsilon 0.2 --explore-scale 0.3``) the learned tree is
  better than its start on 5 of 5 seeds (0.0367 → 0.0310, −15 %; per seed 0.0307, 0.0312,
  0.0315, 0.0314, 0.0301), better than the nominal scheme learned the same way on 5 of 5
  (0.0323 … 0.0428), and without violations (the nominal scheme: 0, 17, 1, 18, 12). It
  learns to be less conservative: the first entry of ``b`` rises by ≈ 0.016 and ``x̲₁`` falls
  by ≈ 0.007 (the misweighted tree moves the other way, ≈ −0.016 and +0.016). For scale: the
  tree with the *real* ``A, B`` reaches 0.029.
* **Re-measured on 10 fresh seeds (6–15)**, which chose no setting (same command with
  ``--seeds 6,...,15 --epsilon 0.2 --schemes nominal,tree``): the "5 of 5" above does not
  carry over to the final cost. The learned tree costs 0.0311 ± 0.0007 (no violation on any
  seed) against 0.0322 ± 0.0014 (2.1 ± 2.4 violations per 1000 steps) for the nominal scheme,
  lower on 7 of 10 seeds; while learning it violates ``x₁ ≥ 0`` on 79 ± 10 of the 2·10⁴ steps
  against 235 ± 53 (fewer on 10 of 10). What the tree buys is safety while learning (and a
  safe start), more than final cost.
* The scenario probabilities barely move at these step sizes (``W`` changes by < 1e-4:
  ``∂Q/∂logits`` is small, the scenarios differ by ``b`` only); the misweighted tree
  improves through ``b``, ``B``, ``f`` and the bounds, not by re-learning ``W``.

Examples
--------
>>> from lqmpc.examples import paper_tree_mpc
>>> mpc, theta = paper_tree_mpc()
>>> theta.W
array([0.33333333, 0.33333333, 0.33333333])
>>> sol = mpc.value([0.1, 0.15], theta)
>>> sol.success, mpc.grad_theta(sol).flatten().shape == (theta.n_learnable,)
(True, True)
>>> bool(abs(theta.W @ mpc.scenario_costs(sol) - sol.value) < 1e-12)  # V = Σ W_i J_i
True
"""

from .qp import SLACK_MODES, TreeCondensedBuilder, TreeSparseBuilder, TreeSpec, TreeStructured
from .scheme import TreeMPC
from .theta import TREE_FIELDS, TreeTheta, softmax, tree_shapes

__all__ = [
    "TREE_FIELDS",
    "SLACK_MODES",
    "softmax",
    "tree_shapes",
    "TreeTheta",
    "TreeSpec",
    "TreeStructured",
    "TreeMPC",
    "TreeSparseBuilder",
    "TreeCondensedBuilder",
]
