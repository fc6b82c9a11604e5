r"""Experience replay for the off-policy and batch agents: uniform or prioritized by ``|τ|``.

A :class:`ReplayBuffer` keeps the last ``capacity`` transitions ``(s, a, L, s₊, terminal)``.
:class:`~lqmpc.learning.QLearning` given ``replay=ReplayBuffer(...)`` stores every step and,
after the step's own update, takes ``replay_samples`` more TD updates of the learned θ̃ on
transitions drawn from it — each one re-solves ``Q_θ̃(s, a)`` and ``V_θ̃(s₊)`` with the θ̃ in
force, so the TD error ``τ = L + γV_θ̃(s₊) − Q_θ̃(s, a)`` (``eq:TDError:OnPolicy``) is always
that of the current θ̃ (Q-learning is off-policy: the transition may come from any behaviour).

Prioritized replay (Schaul et al. 2016) draws transition ``i`` with probability
``P(i) ∝ (|τ_i| + ε)^α`` (``τ_i`` its latest TD error) and weights its update by the
importance weight ``(n P(i))^{−β} / max_j (n P(j))^{−β}``. The buffer owns its random stream
(``seed``) and pickles exactly, so a checkpointed run resumes with the same draws.

Examples
--------
>>> import numpy as np
>>> buf = ReplayBuffer(3, seed=0)
>>> for k in range(5):
...     buf.add(np.array([k]), np.array([0.0]), float(k), np.array([k + 1]), False, 1.0)
>>> len(buf), sorted(buf.costs.tolist())
(3, [2.0, 3.0, 4.0])
>>> idx, w = buf.sample(2)
>>> idx.shape, w.tolist()
((2,), [1.0, 1.0])
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ParameterError

__all__ = ["ReplayBuffer"]

Array = NDArray[np.float64]


class ReplayBuffer:
    """Ring buffer of transitions with uniform or ``|τ|``-prioritized sampling.

    Parameters
    ----------
    capacity : int
        Most transitions kept (the oldest are overwritten).
    prioritized : bool
        Sample by priority ``(|τ| + eps)^alpha`` instead of uniformly.
    alpha, beta : float
        Priority exponent and importance-weight exponent (Schaul et al.: 0.6, 0.4).
    eps : float
        Added to ``|τ|`` so that no transition has zero probability.
    seed : int, optional
        Seed of the sampling stream.
    """

    def __init__(self, capacity: int = 10_000, *, prioritized: bool = False, alpha: float = 0.6,
                 beta: float = 0.4, eps: float = 1e-6, seed: int | None = None) -> None:
        if isinstance(capacity, bool) or int(capacity) != capacity or capacity < 1:
            raise ParameterError(f"capacity must be an integer ≥ 1; got {capacity!r}")
        for name, v in (("alpha", alpha), ("beta", beta)):
            if not (np.isfinite(v) and v >= 0):
                raise ParameterError(f"{name} must be finite and ≥ 0; got {v!r}")
        if not (np.isfinite(eps) and eps > 0):
            raise ParameterError(f"eps must be > 0; got {eps!r}")
        self.capacity = int(capacity)
        self.prioritized = bool(prioritized)
        self.alpha, self.beta, self.eps = float(alpha), float(beta), float(eps)
        self.rng = np.random.default_rng(seed)
        self._rows: list[tuple[Array, Array, Array]] = []
        self.costs = np.zeros(0)
        self.terminal = np.zeros(0, dtype=bool)
        self.priority = np.zeros(0)
        self._next = 0

    def __len__(self) -> int:
        return len(self._rows)

    def add(self, s: Array, a: Array, cost: float, s_next: Array, terminal: bool,
            td_error: float = float("nan")) -> None:
        """Store a transition; its priority is ``|td_error|`` (the largest so far if NaN)."""
        p = abs(td_error) if np.isfinite(td_error) else (
            float(self.priority.max()) if self.priority.size else 1.0)
        row = (np.array(s, dtype=float), np.array(a, dtype=float), np.array(s_next, dtype=float))
        if len(self._rows) < self.capacity:
            self._rows.append(row)
            self.costs = np.append(self.costs, float(cost))
            self.terminal = np.append(self.terminal, bool(terminal))
            self.priority = np.append(self.priority, p)
        else:
            i = self._next
            self._rows[i] = row
            self.costs[i], self.terminal[i], self.priority[i] = float(cost), bool(terminal), p
        self._next = (self._next + 1) % self.capacity

    def transition(self, i: int) -> tuple[Array, Array, float, Array, bool]:
        """Return transition ``i``: ``(s, a, L, s₊, terminal)``."""
        s, a, s_next = self._rows[i]
        return s, a, float(self.costs[i]), s_next, bool(self.terminal[i])

    def sample(self, k: int) -> tuple[NDArray[np.intp], Array]:
        """Draw ``k`` indices (with replacement) and their importance weights (1: uniform)."""
        n = len(self._rows)
        if n == 0:
            raise ParameterError("the replay buffer is empty")
        if not self.prioritized:
            return self.rng.integers(0, n, size=k), np.ones(k)
        p = (self.priority + self.eps) ** self.alpha
        p = p / p.sum()
        idx = self.rng.choice(n, size=k, p=p)
        w = (n * p[idx]) ** (-self.beta)
        return idx, w / float(((n * p) ** (-self.beta)).max())

    def update_priorities(self, idx: NDArray[np.intp], td_errors: Array) -> None:
        """Set the priorities of ``idx`` to ``|td_errors|`` (non-finite ones are left)."""
        td = np.abs(np.asarray(td_errors, dtype=float))
        ok = np.isfinite(td)
        self.priority[np.asarray(idx)[ok]] = td[ok]

    def state(self) -> dict[str, Any]:
        """Return everything needed to continue exactly (for checkpoints)."""
        return {"rows": list(self._rows), "costs": self.costs.copy(),
                "terminal": self.terminal.copy(), "priority": self.priority.copy(),
                "next": self._next, "rng": self.rng.bit_generator.state}

    def load(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state`."""
        self._rows = list(state["rows"])
        self.costs = np.array(state["costs"])
        self.terminal = np.array(state["terminal"])
        self.priority = np.array(state["priority"])
        self._next = int(state["next"])
        self.rng.bit_generator.state = state["rng"]
