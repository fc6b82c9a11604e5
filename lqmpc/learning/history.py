"""What a learning run records: per-step records, event counters and the preallocated history."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..core.params import ParamSet
from ..exceptions import ParameterError

__all__ = [
    "Counters",
    "StepRecord",
    "History",
    "FLAG_UPDATED",
    "FLAG_FAILED_SOLVE",
    "FLAG_SUBGRADIENT",
    "FLAG_SKIPPED",
    "FLAG_FALLBACK",
    "FLAG_EXPLORED",
    "FLAG_REPLACED",
    "FLAG_SAFEGUARD",
]

Array = NDArray[np.float64]

#: Bits of :attr:`History.flags`.
FLAG_UPDATED = 1
FLAG_FAILED_SOLVE = 2
FLAG_SUBGRADIENT = 4
FLAG_SKIPPED = 8
FLAG_FALLBACK = 16
FLAG_EXPLORED = 32
FLAG_REPLACED = 64
#: A safeguard changed, shrank or refused this step's update (see ``agent.safeguard_events``).
FLAG_SAFEGUARD = 128


class Counters(NamedTuple):
    """Event counts of a run.

    Attributes
    ----------
    steps : int
        Plant steps taken.
    updates : int
        Parameter updates applied.
    failed_solves : int
        MPC solves that failed (status not optimal).
    skipped_updates : int
        Steps whose update was skipped (failed solve, non-differentiable, non-finite data).
    subgradients : int
        Updates that used a subgradient (weakly active constraints).
    fallback_actions : int
        Steps whose action came from the previous plan because the policy solve failed.
    replacements : int
        Times the behaviour θ was replaced by the learned θ̃ (batch Q-learning), or batches
        the actor learned from (batch DPG).
    explored : int
        Steps whose applied action was perturbed by the exploration.
    sensitivity_failures : int
        Policy sensitivities ``∇θπθ`` that could not be computed (DPG).
    clipped_updates : int
        Updates whose step the trust region or the bounds changed.
    rejected_updates : int
        Updates a model check or the scheme refused (then shrunk, skipped or reverted).
    replayed : int
        TD updates taken on replayed transitions (``QLearning(replay=...)``).
    """

    steps: int = 0
    updates: int = 0
    failed_solves: int = 0
    skipped_updates: int = 0
    subgradients: int = 0
    fallback_actions: int = 0
    replacements: int = 0
    explored: int = 0
    sensitivity_failures: int = 0
    clipped_updates: int = 0
    rejected_updates: int = 0
    replayed: int = 0


class StepRecord(NamedTuple):
    """What one step did: ``s_k``, the applied ``a_k``, ``L(s_k, a_k)``, ``τ_k`` and flags."""

    state: Array
    action: Array
    cost: float
    td_error: float
    flags: int


@dataclass
class History:
    """Preallocated per-step records of a run (no per-step Python lists).

    Row ``k`` of ``states``/``actions``/``costs``/``td_errors``/``flags`` is step ``k``;
    ``theta[k]`` is the learned flat θ *before* step ``k`` (``theta[n]`` the current one).
    ``td_errors`` is NaN where no TD error was available.
    """

    states: Array
    actions: Array
    costs: Array
    td_errors: Array
    flags: NDArray[np.uint8]
    theta: Array
    labels: tuple[str, ...]
    n: int = 0

    @classmethod
    def allocate(cls, steps: int, nx: int, nu: int, theta: ParamSet) -> History:
        """Room for ``steps`` steps."""
        if steps < 0:
            raise ParameterError(f"steps must be ≥ 0; got {steps}")
        return cls(
            states=np.full((steps, nx), np.nan),
            actions=np.full((steps, nu), np.nan),
            costs=np.full(steps, np.nan),
            td_errors=np.full(steps, np.nan),
            flags=np.zeros(steps, dtype=np.uint8),
            theta=np.full((steps + 1, theta.n_learnable), np.nan),
            labels=tuple(theta.labels()),
        )

    @property
    def capacity(self) -> int:
        """Number of steps that fit."""
        return self.costs.shape[0]

    def grow(self, extra: int) -> None:
        """Make room for ``extra`` more steps (one reallocation)."""
        def pad(a, rows, fill):
            out = np.full((a.shape[0] + rows, *a.shape[1:]), fill, dtype=a.dtype)
            out[: a.shape[0]] = a
            return out

        self.states = pad(self.states, extra, np.nan)
        self.actions = pad(self.actions, extra, np.nan)
        self.costs = pad(self.costs, extra, np.nan)
        self.td_errors = pad(self.td_errors, extra, np.nan)
        self.flags = pad(self.flags, extra, 0)
        self.theta = pad(self.theta, extra, np.nan)

    def reserve(self, steps: int) -> None:
        """Make sure ``steps`` more steps fit (grows once if needed)."""
        if self.n + steps > self.capacity:
            self.grow(self.n + steps - self.capacity)

    def record(self, rec: StepRecord, theta_after: Array) -> None:
        """Store one step and the θ after it."""
        k = self.n
        if k >= self.capacity:
            self.grow(max(1024, self.capacity))
        self.states[k] = rec.state
        self.actions[k] = rec.action
        self.costs[k] = rec.cost
        self.td_errors[k] = rec.td_error
        self.flags[k] = rec.flags
        self.theta[k + 1] = theta_after
        self.n = k + 1

    def extend(self, states: Array, actions: Array, costs: Array, td_errors: Array,
               flags: NDArray[np.uint8], theta_after: Array) -> None:
        """Store a block of steps at once (row ``i`` of each array is one step).

        Same result as :meth:`record` called for every row; used by the compiled backend.
        """
        m = costs.shape[0]
        self.reserve(m)
        k = self.n
        self.states[k:k + m] = states
        self.actions[k:k + m] = actions
        self.costs[k:k + m] = costs
        self.td_errors[k:k + m] = td_errors
        self.flags[k:k + m] = flags
        self.theta[k + 1:k + m + 1] = theta_after
        self.n = k + m

    def trimmed(self) -> History:
        """Return a copy holding only the recorded steps."""
        n = self.n
        return History(
            self.states[:n].copy(), self.actions[:n].copy(), self.costs[:n].copy(),
            self.td_errors[:n].copy(), self.flags[:n].copy(), self.theta[: n + 1].copy(),
            self.labels, n,
        )

    def to_arrays(self) -> dict[str, Array]:
        """Return the recorded part as a dict of arrays (e.g. for ``np.savez``)."""
        t = self.trimmed()
        return {
            "states": t.states, "actions": t.actions, "costs": t.costs,
            "td_errors": t.td_errors, "flags": t.flags, "theta": t.theta,
            "labels": np.array(t.labels),
        }
