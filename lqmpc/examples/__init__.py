"""Ready-made schemes: the paper's examples (:mod:`.paper`) and the learning suite (:mod:`.suite`).

* :mod:`.paper` — the paper's linear example (``eq:MPC:Example1``), mpcrl's formulation of it
  and its scenario tree; the real process is :class:`lqmpc.envs.PaperLinearSystem`.
* :mod:`.suite` — benchmark problems that are not the paper's (a double integrator with a
  wrong mass, a two-mass spring chain with a coupling constraint, a linearised cart-pole, an
  economic storage problem with an indefinite cost), each with a mismatched model, noise and
  an oracle θ (the true model) for the optimality gap.

Examples
--------
>>> from lqmpc.examples import SUITE, paper_linear_mpc
>>> mpc, theta = paper_linear_mpc()
>>> mpc.horizon, sorted(SUITE)[:2]
(10, ['cartpole', 'double_integrator'])
"""

from __future__ import annotations

from .paper import (
    MPCRL_X_UB0,
    PAPER_A0,
    PAPER_B0,
    PAPER_LEARNABLE,
    PAPER_TREE_NOISE,
    PAPER_W,
    _discounted_riccati,  # noqa: F401 - kept importable from lqmpc.examples
    mpcrl_linear_mpc,
    paper_linear_mpc,
    paper_tree_mpc,
)
from .suite import (
    SUITE,
    SUITE_LEARNABLE,
    SuiteProblem,
    cartpole,
    double_integrator,
    economic_storage,
    spring_chain,
)

__all__ = [  # lqmpc.examples.paper, then lqmpc.examples.suite
    "paper_linear_mpc", "mpcrl_linear_mpc", "paper_tree_mpc", "PAPER_TREE_NOISE", "PAPER_A0",
    "PAPER_B0", "PAPER_LEARNABLE", "PAPER_W", "MPCRL_X_UB0",
    "SuiteProblem", "SUITE", "SUITE_LEARNABLE", "double_integrator", "spring_chain", "cartpole",
    "economic_storage",
]
