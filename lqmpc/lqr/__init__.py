r"""Discounted linear-quadratic theory of Gros & Zanon (IEEE TAC 2020), section "The LQR Case".

This package is the analytical companion of the MPC scheme: it computes, for a linear
system and a quadratic stage cost, the objects the paper uses to illustrate Theorem 1
(learning with a wrong model) and Theorem 2 (policy-preserving cost modification).

Conventions used throughout
---------------------------
* True dynamics ``s+ = A s + B a (+ e)`` (eq:lqr_dynamics), model ``s+ = A_hat s + B_hat a``
  (eq:LQRModel).
* Stage cost ``L(s, a) = [s; a]^T W [s; a]`` with ``W = [[Q, N], [N^T, R]]``. The paper
  calls the state weight ``T``; the functions here call it ``Q`` (the control-library
  habit), and :class:`QuadraticCost` exposes it as ``T``.
* **Policies are** ``a = -K s``. With this sign the Riccati gain is
  ``K = (R + gamma B^T S B)^{-1} (N^T + gamma B^T S A)`` (eq:lqr_optimal_feedback).
* Value functions ``V(s) = s^T S s + V0`` and ``Q(s, a) = [s; a]^T H [s; a] + V0``.
* A discount ``gamma`` in ``(0, 1]``. The discounted problem on ``(A, B)`` is the
  undiscounted problem on ``(sqrt(gamma) A, sqrt(gamma) B)``; every Riccati solver here
  works on that scaled pair. A solution is called *stabilizing* when the spectral radius
  of ``sqrt(gamma) (A - B K)`` is below one (the discounted closed loop, which is what
  makes ``sum_k gamma^k V(s_k)`` finite, cf. eq:StabilityAssumption). The reported
  ``closed_loop_eigvals`` are those of the *undiscounted* ``A - B K``; for ``gamma < 1``
  a stabilizing gain may leave some of them outside the unit circle.

Modules
-------
* :mod:`lqmpc.lqr.riccati`: :func:`dlqr`, :func:`dare_solutions`, :func:`dare_residual`,
  :func:`riccati_recursion` (eq:starSstarK, eq:hatShatK, eq:VhatN:Definition).
* :mod:`lqmpc.lqr.qfunction`: :func:`q_function`, :func:`modified_stage_cost`
  (``L_hat`` of Theorem 1, eq:hatL:Detail).
* :mod:`lqmpc.lqr.dissipativity`: :func:`cost_rotation`, :func:`rotation_lmi`,
  :func:`is_strictly_dissipative` (Theorem 2, eq:PiPreservation, eq:strict_diss).
* :mod:`lqmpc.lqr.case_study`: the paper's scalar example and a 2-state wrong-model
  example, paper values next to ours (:func:`lqr_case_study`, ``lqmpc lqr-report``).

Every public name of these modules is importable from :mod:`lqmpc.lqr`.
"""

from __future__ import annotations

from .case_study import (
    LMI_BOUND,
    WrongModelExample,
    format_table,
    lqr_case_study,
    scalar_example,
    two_state_example,
)
from .dissipativity import (
    DissipativityResult,
    RotationResult,
    cost_rotation,
    is_strictly_dissipative,
    rotation_lmi,
)
from .qfunction import QuadraticCost, QuadraticQ, modified_stage_cost, q_function
from .riccati import (
    DARESolution,
    LQRSolution,
    RiccatiRecursion,
    dare_residual,
    dare_solutions,
    dlqr,
    riccati_recursion,
)

__all__ = [
    "LQRSolution",
    "DARESolution",
    "QuadraticQ",
    "QuadraticCost",
    "RiccatiRecursion",
    "RotationResult",
    "DissipativityResult",
    "dlqr",
    "dare_solutions",
    "dare_residual",
    "riccati_recursion",
    "q_function",
    "modified_stage_cost",
    "cost_rotation",
    "rotation_lmi",
    "is_strictly_dissipative",
    "LMI_BOUND",
    "WrongModelExample",
    "scalar_example",
    "two_state_example",
    "lqr_case_study",
    "format_table",
]
