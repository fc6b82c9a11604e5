"""When an agent updates: the :class:`UpdateStrategy` cadence object.

An agent takes a *sample* every plant step; the strategy says at which steps its policy
changes: every step (on-policy Q-learning, online DPG), every ``frequency`` steps (batch
Q-learning replacing the behaviour θ by the learned θ̃, ``eq:Qlearning:OffPolicy``; batch DPG
fitting its critic and taking one actor step), at the end of every ``frequency``-th episode,
or only on demand. ``skip_first`` steps pass before the first update (e.g. a critic's warm-up).
"""

from __future__ import annotations

from typing import Any, NamedTuple

from ..exceptions import ParameterError

__all__ = ["UpdateStrategy", "HOOKS", "as_strategy"]

#: Events an update can follow.
HOOKS = ("step", "episode", "never")


class UpdateStrategy(NamedTuple):
    """The cadence of an agent's policy updates (after mpcrl's ``UpdateStrategy``).

    Parameters
    ----------
    frequency : int
        Update every ``frequency`` steps (``hook="step"``) or episodes (``"episode"``).
    hook : {"step", "episode", "never"}
        What the count follows; ``"never"``: only on demand (e.g.
        :meth:`lqmpc.learning.QLearning.replace_policy`).
    skip_first : int
        Steps before the first update can happen.

    Examples
    --------
    >>> s = UpdateStrategy(3, skip_first=2)
    >>> [k for k in range(1, 12) if s.due(steps=k)]
    [5, 8, 11]
    >>> UpdateStrategy(1).due(steps=5)
    True
    """

    frequency: int = 1
    hook: str = "step"
    skip_first: int = 0

    def check(self) -> UpdateStrategy:
        """Return the strategy after validating it (ParameterError naming the field)."""
        f, sk = self.frequency, self.skip_first
        if isinstance(f, bool) or not isinstance(f, int) or f < 1:
            raise ParameterError(f"UpdateStrategy.frequency must be an integer ≥ 1; got {f!r}")
        if self.hook not in HOOKS:
            raise ParameterError(f"UpdateStrategy.hook must be one of {HOOKS}; got {self.hook!r}")
        if isinstance(sk, bool) or not isinstance(sk, int) or sk < 0:
            raise ParameterError(f"UpdateStrategy.skip_first must be an integer ≥ 0; got {sk!r}")
        return self

    @property
    def every_step(self) -> bool:
        """Whether the policy changes after every step (on-policy)."""
        return self.hook == "step" and self.frequency == 1 and self.skip_first == 0

    def due(self, *, steps: int, episode_ended: bool = False, episodes: int = 0) -> bool:
        """Whether an update follows the step that brought the count to ``steps``.

        Parameters
        ----------
        steps : int
            Steps taken so far, this one included.
        episode_ended : bool
            Whether this step ended an episode.
        episodes : int
            Episodes ended so far, this one included.
        """
        if steps <= self.skip_first or self.hook == "never":
            return False
        if self.hook == "step":
            return (steps - self.skip_first) % self.frequency == 0
        return episode_ended and episodes % self.frequency == 0


def as_strategy(value: Any, name: str) -> UpdateStrategy:
    """Return ``value`` as an :class:`UpdateStrategy` (an int ``N``: every ``N`` steps).

    None means on demand only.
    """
    if isinstance(value, UpdateStrategy):
        return value.check()
    if value is None:
        return UpdateStrategy(1, "never")
    if isinstance(value, bool) or not isinstance(value, (int,)) or value < 1:
        try:
            ok = float(value) == int(value) and int(value) >= 1
        except (TypeError, ValueError, OverflowError):
            ok = False
        if not ok or isinstance(value, bool):
            raise ParameterError(
                f"{name} must be a positive integer, an UpdateStrategy or None; got {value!r}")
    return UpdateStrategy(int(value)).check()
