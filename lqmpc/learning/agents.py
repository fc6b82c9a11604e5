r"""Learning agents: an MPC scheme, a plant and a learning rule, stepped together.

* :class:`QLearning` — Q-learning on the MPC, on-policy with instantaneous updates
  (``eq:Qlearning:OnPolicy``, TD error ``eq:TDError:OnPolicy``) or with batch policy updates
  (``eq:Qlearning:OffPolicy``: the plant runs the fixed behaviour θ while θ̃ is learned and
  replaces θ every ``policy_update_every`` steps, or on demand with
  :meth:`QLearning.replace_policy`). With ``second_order=True`` and a :func:`~.rules.newton`
  rule it is the LSTD-type second-order Q-learning suggested in the paper's conclusions
  (mpcrl's ``LstdQLearningAgent``): :func:`lstd_q_learning` builds it.
* :class:`DPGActorCritic` — the deterministic policy gradient actor–critic that follows
  ``eq:PiGrad``, with the compatible critic
  ``Q_w(s, a) = (a − πθ(s))ᵀ ∇θπθ(s)ᵀ w + vᵀφ(s)`` built from
  :meth:`lqmpc.LinearMPC.policy_sensitivity` (``eq:dpolicy_dtheta``).

Solves are reused, never repeated: in a step the agent solves ``Qθ(s_k, a_k)`` and
``Vθ(s_{k+1})``; the latter gives both the TD target and, on-policy, the next action
``a_{k+1} = πθ(s_{k+1})`` (the mpcrl order: the action is planned with the θ in force before the
update). θ is flattened once and unflattened once per update.

Safeguards: a failed solve or a non-differentiable solution (unless ``allow_subgradient``)
skips the update and is counted; a failed behaviour solve applies the previous plan's next
input; non-finite TD data skip the update; a θ that is non-finite, exceeds ``max_abs_theta``
or makes the MPC non-convex is rejected, and :class:`~lqmpc.exceptions.DivergenceError` is
raised with the agent left at its last good state (see :mod:`lqmpc.experiments` for the
checkpoint written then). Projections and step clipping are rules (:mod:`.rules`).
"""

from __future__ import annotations

import math
import pickle
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from ..exceptions import (
    DifferentiationError,
    DimensionError,
    DivergenceError,
    ParameterError,
)
from ..mpc import LinearMPC, MPCSolution, Theta
from . import _fused
from . import rules as _rules
from .exploration import Exploration, ExplorationState, gaussian, no_exploration

__all__ = [
    "Counters",
    "StepRecord",
    "History",
    "QLearning",
    "DPGActorCritic",
    "lstd_q_learning",
    "quadratic_features",
    "fd_q_hessian",
    "FLAG_UPDATED",
    "FLAG_FAILED_SOLVE",
    "FLAG_SUBGRADIENT",
    "FLAG_SKIPPED",
    "FLAG_FALLBACK",
    "FLAG_EXPLORED",
    "FLAG_REPLACED",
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
        Times the behaviour θ was replaced by the learned θ̃ (batch Q-learning).
    """

    steps: int = 0
    updates: int = 0
    failed_solves: int = 0
    skipped_updates: int = 0
    subgradients: int = 0
    fallback_actions: int = 0
    replacements: int = 0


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
    def allocate(cls, steps: int, nx: int, nu: int, theta: Theta) -> History:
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


def _solution_ok(sol: MPCSolution) -> bool:
    return bool(sol.success) and math.isfinite(sol.value)


class _Agent:
    """Shared machinery: plant, θ bookkeeping, safeguards, history, checkpoints."""

    def __init__(
        self,
        env: gym.Env,
        mpc: LinearMPC,
        theta: Theta,
        *,
        gamma: float | None,
        exploration: Exploration,
        allow_subgradient: bool,
        max_abs_theta: float,
    ) -> None:
        if not isinstance(mpc, LinearMPC):
            raise ParameterError(f"mpc must be a LinearMPC; got {type(mpc).__name__}")
        if not isinstance(theta, Theta):
            raise ParameterError(f"theta must be a Theta; got {type(theta).__name__}")
        if theta.n_learnable == 0:
            raise ParameterError("theta has no learnable field; pass learnable=... to Theta")
        nu = int(np.prod(env.action_space.shape))
        if nu != mpc.nu:
            raise DimensionError(f"env has {nu} action(s); the MPC has nu={mpc.nu}")
        self.env = env
        self.mpc = mpc
        self.gamma = float(mpc.gamma if gamma is None else gamma)
        if not 0.0 < self.gamma <= 1.0:
            raise ParameterError(f"gamma must lie in (0, 1]; got {self.gamma}")
        self.exploration = exploration
        self.allow_subgradient = bool(allow_subgradient)
        self.max_abs_theta = float(max_abs_theta)
        self._theta = theta
        self._vec = theta.flatten()
        self.counters = Counters()
        self._explore_state: ExplorationState | None = None
        self._action: Array | None = None
        self._plan: Array | MPCSolution | None = None
        self._plan_index = 0
        self._s: Array | None = None
        self.behaviour_mpc = mpc
        self._last_solves: dict[tuple[str, str], tuple] = {}
        self._u_lb = mpc.u_lb
        self._u_ub = mpc.u_ub

    # -------------------------------------------------------------- properties
    @property
    def theta(self) -> Theta:
        """The learned θ."""
        return self._theta

    @property
    def theta_vector(self) -> Array:
        """The learned θ, flattened (a copy)."""
        return self._vec.copy()

    # -------------------------------------------------------------- helpers
    def _plan_action(self, sol: MPCSolution | None) -> tuple[Array, int]:
        """Greedy action from a V solution (or the previous plan) plus exploration."""
        flags = 0
        if sol is not None and _solution_ok(sol):
            u0 = sol.u0
            self._plan = sol  # its input sequence is read only if a later solve fails
            self._plan_index = 1
        else:
            flags |= FLAG_FALLBACK
            self._count(fallback_actions=1)
            if isinstance(self._plan, MPCSolution):
                self._plan = np.array(self._plan.u)
            if self._plan is not None and self._plan_index < self._plan.shape[0]:
                u0 = self._plan[self._plan_index]
                self._plan_index += 1
            else:
                u0 = np.zeros(self.mpc.nu)
        moves = self._explore_state.moves
        a, self._explore_state = self.exploration.sample(
            np.asarray(u0, dtype=float), self._explore_state, self._u_lb, self._u_ub
        )
        if self._explore_state.moves != moves:
            flags |= FLAG_EXPLORED
        return np.clip(a, self._u_lb, self._u_ub), flags

    def _check_new_theta(self, vec: Array) -> Theta:
        """Validate a candidate θ; raise DivergenceError (agent unchanged) if unusable."""
        if not np.isfinite(vec).all():
            raise DivergenceError(
                f"step {self.counters.steps}: the update made θ non-finite; it was rejected "
                "and the agent keeps its last good θ"
            )
        big = float(np.abs(vec).max(initial=0.0))
        if big > self.max_abs_theta:
            raise DivergenceError(
                f"step {self.counters.steps}: |θ| reached {big:.3g} > max_abs_theta="
                f"{self.max_abs_theta:.3g}; the run diverged (try a smaller learning rate, "
                "step clipping or parameter bounds)"
            )
        try:
            return self._theta.unflatten(vec)
        except ParameterError as exc:  # pragma: no cover - finiteness checked above
            raise DivergenceError(f"step {self.counters.steps}: invalid θ: {exc}") from exc

    def _solve(
        self, role: str, s: Array, a: Array | None, theta: Theta
    ) -> MPCSolution:
        """Solve Vθ(s) (``a`` None) or Qθ(s, a) on the ``role`` scheme, recording the call.

        The last call per scheme and kind is kept so that a restored checkpoint can replay it
        and rebuild the solvers' warm starts exactly (see :meth:`load_state_dict`).
        """
        mpc = self.behaviour_mpc if role == "behaviour" else self.mpc
        key = (role, "V" if a is None else "Q")
        self._last_solves.pop(key, None)
        self._last_solves[key] = (s, a, theta)
        if a is None:
            return self._solve_or_diverge(mpc.value, s, theta)
        return self._solve_or_diverge(mpc.action_value, s, a, theta)

    def _replay_solves(self) -> None:
        for (role, _), (s, a, theta) in list(self._last_solves.items()):
            self._solve(role, s, a, theta)

    def _solve_or_diverge(self, fn, *args) -> MPCSolution:
        try:
            return fn(*args)
        except ParameterError as exc:
            raise DivergenceError(
                f"step {self.counters.steps}: the MPC rejected θ ({exc}); the run diverged"
            ) from exc

    def _grad(self, sol: MPCSolution) -> tuple[Array | None, int]:
        try:  # grad_theta(...).flatten(), without building the Theta
            g = self.mpc.grad_vector(sol, allow_subgradient=self.allow_subgradient)
        except DifferentiationError:
            return None, FLAG_SKIPPED
        flags = FLAG_SUBGRADIENT if (sol.n_weakly_active or not sol.licq) else 0
        return g, flags

    @property
    def counters(self) -> Counters:
        """Event counts of the run so far."""
        return Counters(**self._counts)

    @counters.setter
    def counters(self, value: Counters) -> None:
        self._counts = dict(value._asdict())

    def _count(self, **inc: int) -> None:
        c = self._counts
        for k, v in inc.items():
            c[k] += v


    # -------------------------------------------------------------- running
    def step(self) -> StepRecord:  # pragma: no cover - abstract
        """Take one plant step and one learning update."""
        raise NotImplementedError

    def run(
        self, steps: int, *, history: History | None = None, callback=None
    ) -> History:
        """Take ``steps`` steps, recording them in ``history`` (allocated if None).

        Parameters
        ----------
        steps : int
            Number of steps.
        history : History, optional
            Continue recording into this one (it grows if needed). Any recorder with
            ``n``, ``reserve(steps)`` and ``record(record, theta_after)`` works, e.g.
            :class:`lqmpc.experiments.ChunkedHistory`, which writes the steps to disk in
            chunks and keeps memory constant. The compiled backend records whole blocks
            through ``extend(states, actions, costs, td_errors, flags, theta_after)`` when
            the recorder has it.
        callback : callable, optional
            ``callback(agent, record)`` after every step (e.g. a progress bar). With
            ``backend="compiled"`` it is called for every step after each compiled block,
            with the agent at the end of the block.
        """
        if self._action is None:
            raise ParameterError("call reset(seed=...) before run()")
        if history is None:
            history = History.allocate(steps, self.mpc.nx, self.mpc.nu, self._theta)
            history.theta[0] = self._vec
        else:
            history.reserve(steps)
        if getattr(self, "backend", "python") == "compiled":
            _fused.run_compiled(self, steps, history, callback)
            return history
        for _ in range(steps):
            rec = self.step()
            history.record(rec, self._vec)
            if callback is not None:
                callback(self, rec)
        return history

    # -------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue the run exactly (plant included), picklable."""
        return {
            "class": type(self).__name__,
            "vec": self._vec.copy(),
            "counters": self.counters,
            "explore_state": self._explore_state,
            "action": None if self._action is None else self._action.copy(),
            "plan": None if self._plan is None else np.array(
                self._plan.u if isinstance(self._plan, MPCSolution) else self._plan
            ),
            "plan_index": self._plan_index,
            "obs": None if self._s is None else self._s.copy(),
            "env": pickle.dumps(self.env),
            "last_solves": list(self._last_solves.items()),
            "extra": self._extra_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`.

        The solvers' warm starts are rebuilt by replaying the last solve of each scheme and
        kind (cold, then warm from there on), so that the continued run matches an
        uninterrupted one bit for bit.
        """
        if state.get("class") != type(self).__name__:
            raise ParameterError(
                f"checkpoint is for {state.get('class')!r}, not {type(self).__name__!r}"
            )
        vec = np.asarray(state["vec"], dtype=float)
        if vec.shape != self._vec.shape:
            raise DimensionError(
                f"checkpoint θ has {vec.size} entries; this agent learns {self._vec.size}"
            )
        self._vec = vec.copy()
        self._theta = self._theta.unflatten(vec)
        self.counters = Counters(*state["counters"])
        self._explore_state = state["explore_state"]
        self._action = None if state["action"] is None else np.array(state["action"])
        self._plan = None if state["plan"] is None else np.array(state["plan"])
        self._plan_index = int(state["plan_index"])
        self._s = None if state["obs"] is None else np.array(state["obs"])
        self.env = pickle.loads(state["env"])
        self._load_extra_state(state["extra"])
        self._last_solves = dict(state["last_solves"])
        self._replay_solves()

    def _extra_state(self) -> dict[str, Any]:
        return {}

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        del extra


class QLearning(_Agent):
    r"""Q-learning on the MPC scheme (``eq:Qlearning:OnPolicy`` / ``eq:Qlearning:OffPolicy``).

    Each step, with the learned θ̃ (equal to the behaviour θ on-policy):

    .. math::

        τ_k = L(s_k, a_k) + γ V_{θ̃}(s_{k+1}) − Q_{θ̃}(s_k, a_k),\qquad
        θ̃ ← θ̃ + \text{rule}(−τ_k ∇_{θ̃} Q_{θ̃}(s_k, a_k))

    with ``L`` the plant's ``info["cost"]`` and ``a_k`` the applied action (the plant's
    ``info["action"]``). ``rule = sgd(α)`` gives ``θ̃ ← θ̃ + α τ ∇Q``
    (``eq:Qlearning:OnPolicy:Update``).

    Parameters
    ----------
    env : gymnasium.Env
        The plant; ``info["cost"]`` must hold the stage cost ``L(s, a)`` (as in
        :class:`lqmpc.envs.LinearSystemEnv`).
    mpc : LinearMPC
        The scheme Qθ, Vθ, πθ.
    theta : Theta
        Initial θ; its ``learnable`` fields are learned.
    rule : GradientTransformation
        Learning rule on the flat θ (e.g. ``rules.sgd(1e-6)``), fed the TD loss gradient.
    gamma : float, optional
        Discount of the TD error (default ``mpc.gamma``).
    exploration : Exploration, optional
        Default: none (greedy).
    policy_update_every : int or None
        1 (default): on-policy, θ is updated after every step. ``N > 1``: batch policy
        updates, the plant runs the behaviour θ, replaced by θ̃ every ``N`` steps. None:
        replace only on demand (:meth:`replace_policy`).
    behaviour_mpc : LinearMPC, optional
        A second, identical scheme for the behaviour policy in batch mode, so that each
        keeps its own assembled QP (otherwise ``mpc`` re-assembles its QP twice a step).
    second_order : bool or callable
        Pass the TD-loss Hessian ``∇Q∇Qᵀ − τ∇²Q`` to the rule (needed by
        :func:`~.rules.newton`). ``True`` uses ``∇²Q ≈ ∂²ℒ/∂θ² = 0`` (ℒ is affine in θ at fixed
        primal-dual variables; the sensitivity term is dropped), i.e. ``H = ∇Q∇Qᵀ``, as in
        mpcrl's example (``hessian_type="approx"``). A callable ``hess_q(mpc, solution)``
        supplies ``∇²Q`` instead (e.g. :func:`fd_q_hessian`, the exact Hessian).
    allow_subgradient : bool
        Update from solutions with weakly active constraints (default True; counted in
        ``counters.subgradients``). False skips those updates.
    max_abs_theta : float
        Divergence threshold on ``|θ|``.
    backend : {"python", "compiled"}
        How :meth:`run` takes its steps. ``"python"`` (default): :meth:`step` by step, any
        configuration. ``"compiled"``: whole blocks of steps in one numba loop
        (:mod:`lqmpc.learning._fused`; 14–18× faster on mpcrl's example) for
        on-policy Q-learning without exploration on a condensed :class:`LinearMPC` (no
        prestabilisation, ℓ1 slacks only) with the rule ``rules.newton(α)`` (with
        ``second_order=True``, as :func:`lstd_q_learning` builds it) or ``rules.sgd(α)``
        (constant α; bare or as ``rules.chain(rule, rules.skip_nonfinite())``, nothing else
        chained), on an unwrapped :class:`lqmpc.envs.LinearSystemEnv` with a
        quadratic stage cost (e.g. :class:`lqmpc.envs.PaperLinearSystem`). Its QPs are solved
        by its own warm-started active-set solver and verified with the same KKT check; a
        step it cannot take exactly as the Python path would (an unverified solve, a θ the
        Python path rejects, ...) is taken by :meth:`step`, which counts, falls back and
        raises as usual. The results agree with the Python path to rounding (the runs are
        chaotic, so long runs drift apart like runs on two machines); the same seed gives
        the same numbers, and checkpoints resume exactly. :meth:`step` itself is always
        the Python step. Unsupported configurations raise
        :class:`~lqmpc.exceptions.ParameterError` naming the argument; without numba,
        :class:`~lqmpc.exceptions.MissingDependencyError`.

    Examples
    --------
    >>> from lqmpc.envs import PaperLinearSystem
    >>> from lqmpc.examples import paper_linear_mpc
    >>> from lqmpc.learning import QLearning, rules
    >>> mpc, theta = paper_linear_mpc()
    >>> agent = QLearning(PaperLinearSystem(), mpc, theta, rules.sgd(1e-6))
    >>> s0 = agent.reset(seed=0)
    >>> hist = agent.run(5)
    >>> hist.n, agent.counters.updates
    (5, 5)
    """

    def __init__(
        self,
        env: gym.Env,
        mpc: LinearMPC,
        theta: Theta,
        rule: _rules.GradientTransformation,
        *,
        gamma: float | None = None,
        exploration: Exploration | None = None,
        policy_update_every: int | None = 1,
        behaviour_mpc: LinearMPC | None = None,
        second_order: bool = False,
        allow_subgradient: bool = True,
        max_abs_theta: float = 1e6,
        backend: str = "python",
    ) -> None:
        super().__init__(
            env, mpc, theta, gamma=gamma,
            exploration=no_exploration() if exploration is None else exploration,
            allow_subgradient=allow_subgradient, max_abs_theta=max_abs_theta,
        )
        if backend not in _fused.BACKENDS:
            raise ParameterError(
                f"backend must be one of {', '.join(map(repr, _fused.BACKENDS))}; "
                f"got {backend!r}"
            )
        self.backend = backend
        self._fused_warm: _fused.FusedWarmStart | None = None
        # diagnostics of the compiled loop, zeroed with the counters by reset()
        self._fused_stats = _fused.fused_stats()
        self._fused_python_steps = 0
        if policy_update_every is not None and (
            int(policy_update_every) != policy_update_every or policy_update_every < 1
        ):
            raise ParameterError(
                f"policy_update_every must be a positive integer or None; "
                f"got {policy_update_every!r}"
            )
        self.rule = rule
        self.policy_update_every = policy_update_every
        self.on_policy = policy_update_every == 1
        self.behaviour_mpc = mpc if behaviour_mpc is None else behaviour_mpc
        self.second_order = second_order if callable(second_order) else bool(second_order)
        self._rule_state: Any = None
        self._bvec = self._vec.copy()
        self._btheta = self._theta
        if backend == "compiled":
            _fused.check_compiled(self)

    @property
    def behaviour_theta(self) -> Theta:
        """The θ the plant runs (the learned θ itself on-policy)."""
        return self._theta if self.on_policy else self._btheta

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Array:
        """Reset the plant (seeded), the rule and exploration states; plan ``a_0``.

        The exploration stream is seeded from ``seed`` too (a child of the same seed
        sequence), so one integer fixes the whole run.
        """
        s, _ = self.env.reset(seed=seed, options=options)
        s = np.asarray(s, dtype=float)
        self._s = s
        ss = np.random.SeedSequence(seed)
        self._explore_state = self.exploration.init(ss.spawn(1)[0])
        self._rule_state = self.rule.init(self._vec)
        self.counters = Counters()
        self._plan = None
        self._last_solves = {}
        self._fused_warm = None
        self._fused_stats = _fused.fused_stats()
        self._fused_python_steps = 0
        sol = self._solve("behaviour", s, None, self.behaviour_theta)
        if not _solution_ok(sol):
            self._count(failed_solves=1)
        self._action, _ = self._plan_action(sol)
        return s

    def replace_policy(self) -> None:
        """θ ← θ̃ now (batch mode; ``eq:Qlearning:OffPolicy``)."""
        self._bvec = self._vec.copy()
        self._btheta = self._theta
        self._count(replacements=1)

    def step(self) -> StepRecord:
        """One plant step, the Q and V solves and one TD update (see the class docstring)."""
        if self._action is None:
            raise ParameterError("call reset(seed=...) before step()")
        mpc = self.mpc
        s = self._s
        a_plan = self._action
        s_next, _, terminated, truncated, info = self.env.step(a_plan)
        s_next = np.asarray(s_next, dtype=float)
        self._s = s_next
        a = np.asarray(info.get("action", a_plan), dtype=float)
        L = float(info["cost"])
        theta = self._theta
        q = self._solve("mpc", s, a, theta)
        v = self._solve("mpc", s_next, None, theta)
        flags = 0
        q_ok = _solution_ok(q)
        v_ok = _solution_ok(v)
        failed = (not q_ok) + (not v_ok)
        # behaviour policy for the next action
        if self.on_policy:
            vb = v
        else:
            vb = self._solve("behaviour", s_next, None, self._btheta)
            failed += not _solution_ok(vb)
        tau = float("nan")
        counts = self._counts
        if failed:
            counts["failed_solves"] += failed
            flags |= FLAG_FAILED_SOLVE
        if q_ok and v_ok:
            tau = L + (0.0 if terminated else self.gamma * v.value) - q.value
            g, gflags = self._grad(q)
            flags |= gflags
            if g is not None and math.isfinite(tau) and np.isfinite(g).all():
                hess = None
                if callable(self.second_order):
                    hess = _rules.td_hessian(tau, g, self.second_order(mpc, q))
                elif self.second_order:
                    hess = _rules.td_hessian(tau, g)
                step, rule_state = self.rule.update(
                    _rules.td_gradient(tau, g), self._rule_state, self._vec, hess
                )
                new_vec = _rules.apply_updates(self._vec, step)
                new_theta = self._check_new_theta(new_vec)
                self._vec, self._theta, self._rule_state = new_vec, new_theta, rule_state
                flags |= FLAG_UPDATED
                counts["updates"] += 1
                if gflags & FLAG_SUBGRADIENT:
                    counts["subgradients"] += 1
            else:
                flags |= FLAG_SKIPPED
        if not flags & FLAG_UPDATED:
            flags |= FLAG_SKIPPED
            counts["skipped_updates"] += 1
        counts["steps"] += 1
        if (
            not self.on_policy
            and self.policy_update_every is not None
            and counts["steps"] % self.policy_update_every == 0
        ):
            self.replace_policy()
            flags |= FLAG_REPLACED
            vb = None  # plan a_{k+1} with the new policy
        if vb is None:
            vb = self._solve("behaviour", s_next, None, self._btheta)
        self._action, aflags = self._plan_action(vb)
        flags |= aflags
        if terminated or truncated:
            self._episode_end(s_next)
        return StepRecord(s, a, L, tau, flags)

    def _episode_end(self, s_next: Array) -> None:
        """Restart the plant (unseeded: its stream continues) and plan the first action."""
        s, _ = self.env.reset()
        self._s = np.asarray(s, dtype=float)
        sol = self._solve("behaviour", self._s, None, self.behaviour_theta)
        self._action, _ = self._plan_action(sol)
        del s_next

    def _extra_state(self) -> dict[str, Any]:
        warm = self._fused_warm
        return {"rule_state": self._rule_state, "bvec": self._bvec.copy(),
                "fused_warm": None if warm is None else warm.copy()}

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        self._rule_state = extra["rule_state"]
        self._bvec = np.asarray(extra["bvec"], dtype=float).copy()
        self._btheta = self._theta.unflatten(self._bvec)
        warm = extra.get("fused_warm")
        self._fused_warm = None if warm is None else warm.copy()


def lstd_q_learning(
    env: gym.Env,
    mpc: LinearMPC,
    theta: Theta,
    *,
    learning_rate: float = 5e-2,
    beta: float = 1e-3,
    averaging: float = 0.0,
    extra_rules: tuple[_rules.GradientTransformation, ...] = (),
    **kwargs: Any,
) -> QLearning:
    """LSTD-type second-order Q-learning: :class:`QLearning` with a regularised Newton step.

    ``θ ← θ − α (H + τI)⁻¹ g`` with ``g = −τ_TD ∇Q`` and ``H = ∇Q∇Qᵀ`` (averaged over samples
    with ``averaging``), the defaults being those of mpcrl's linear example (``α = 5·10⁻²``,
    one sample per update).

    Pass ``backend="compiled"`` (see :class:`QLearning`) to take whole blocks of steps in
    one numba loop: on mpcrl's linear example about fifteen times faster than the default
    Python path and more than a hundred times faster than mpcrl (``benchmarks/README.md``),
    with the same results up to rounding (the run is chaotic, so long runs differ in detail,
    not in quality). Chained ``extra_rules`` and a learning-rate schedule need the Python
    path.

    Parameters
    ----------
    env, mpc, theta
        As for :class:`QLearning`.
    learning_rate, beta, averaging : float
        See :func:`lqmpc.learning.rules.newton`.
    extra_rules : tuple of GradientTransformation
        Rules chained after the Newton step (clipping, projections).
    **kwargs
        Passed to :class:`QLearning`.
    """
    kwargs.setdefault("second_order", True)
    rule = _rules.newton(learning_rate, beta=beta, averaging=averaging)
    if extra_rules:
        rule = _rules.chain(rule, *extra_rules)
    return QLearning(env, mpc, theta, rule, **kwargs)


def fd_q_hessian(mpc: LinearMPC, solution: MPCSolution, *, step: float = 1e-5) -> Array:
    """Exact ``∇²θ Qθ(s, a)`` (or ``∇²θ Vθ(s)``) by central differences of ``∇θ``.

    Costs ``2·n_learnable`` extra solves; meant for tests and small problems (the sign test
    of the second-order TD rule). The result is symmetrised.
    """
    th = solution.theta
    vec = th.flatten()
    n = vec.size
    H = np.empty((n, n))
    for i in range(n):
        cols = []
        for sgn in (1.0, -1.0):
            e = vec.copy()
            e[i] += sgn * step
            thi = th.unflatten(e)
            if solution.kind == "Q":
                sol = mpc.action_value(solution.s, solution.a, thi, warm=False)
            else:
                sol = mpc.value(solution.s, thi, warm=False)
            cols.append(mpc.grad_theta(sol, allow_subgradient=True).flatten())
        H[:, i] = (cols[0] - cols[1]) / (2 * step)
    return 0.5 * (H + H.T)


# ---------------------------------------------------------------------- DPG


def quadratic_features(s: Array) -> Array:
    """``φ(s) = [1, s, s_i s_j (i ≤ j)]``: features of the critic's baseline ``V_v(s) = vᵀφ(s)``."""
    s = np.asarray(s, dtype=float)
    iu = np.triu_indices(s.size)
    return np.concatenate([[1.0], s, np.outer(s, s)[iu]])


class DPGActorCritic(_Agent):
    r"""Deterministic policy gradient actor–critic (``eq:PiGrad`` and the TD actor–critic after it).

    With ``J = ∇θπθ(s_k)`` (shape ``(n_θ, nu)``, :meth:`LinearMPC.policy_sensitivity`),
    the compatible features ``ψ = J (a_k − πθ(s_k))`` and the critic
    ``Q_w(s, a) = ψᵀw + vᵀφ(s)``:

    .. math::

        τ_k &= L(s_k, a_k) + γ\, vᵀφ(s_{k+1}) − Q_w(s_k, a_k)
              \quad (Q_w(s_{k+1}, πθ(s_{k+1})) = vᵀφ(s_{k+1})),\\
        w &← w + α_w τ_k ψ,\qquad v ← v + α_v τ_k φ(s_k),\\
        θ &← θ + \text{rule}(J J^\top w),

    where ``J Jᵀ w = ∇θπθ ∇a Q_w`` estimates ``∇θ J(πθ)`` (``eq:PiGrad``). ``L`` is a *cost*, so
    the rule descends it (``sgd``: ``θ ← θ − α_θ ∇θπθ ∇aQ_w``; the paper's "+" is the reward
    convention of Silver et al.). The compatible critic needs ``a ≠ πθ(s)``, hence the Gaussian
    exploration by default. The actor waits ``actor_delay`` steps for the critic.

    Parameters
    ----------
    env, mpc, theta
        As for :class:`QLearning`.
    rule : GradientTransformation
        Actor rule, fed ``∇θπθ ∇aQ_w``.
    critic_learning_rate : float
        ``α_w``.
    baseline_learning_rate : float, optional
        ``α_v`` (default ``α_w``).
    features : callable
        ``φ(s)``; default :func:`quadratic_features`.
    exploration : Exploration, optional
        Default :func:`~.exploration.gaussian` with σ = 0.1.
    actor_delay : int
        Steps before the first actor update.
    """

    def __init__(
        self,
        env: gym.Env,
        mpc: LinearMPC,
        theta: Theta,
        rule: _rules.GradientTransformation,
        *,
        critic_learning_rate: float = 1e-2,
        baseline_learning_rate: float | None = None,
        features=quadratic_features,
        gamma: float | None = None,
        exploration: Exploration | None = None,
        actor_delay: int = 0,
        allow_subgradient: bool = True,
        max_abs_theta: float = 1e6,
    ) -> None:
        super().__init__(
            env, mpc, theta, gamma=gamma,
            exploration=gaussian(0.1) if exploration is None else exploration,
            allow_subgradient=allow_subgradient, max_abs_theta=max_abs_theta,
        )
        for name, lr in (("critic_learning_rate", critic_learning_rate),
                         ("baseline_learning_rate", baseline_learning_rate)):
            if lr is not None and not (np.isfinite(lr) and lr > 0):
                raise ParameterError(f"{name} must be positive; got {lr!r}")
        self.rule = rule
        self.alpha_w = float(critic_learning_rate)
        self.alpha_v = float(critic_learning_rate if baseline_learning_rate is None
                             else baseline_learning_rate)
        self.features = features
        self.actor_delay = int(actor_delay)
        self._rule_state: Any = None
        self.w = np.zeros(theta.n_learnable)
        self.v = np.zeros(np.asarray(features(np.zeros(mpc.nx))).size)
        self._pi: Array | None = None
        self._J: Array | None = None

    def _policy(self, s: Array) -> tuple[MPCSolution, Array | None]:
        sol = self._solve("mpc", s, None, self._theta)
        if not _solution_ok(sol):
            self._count(failed_solves=1)
            return sol, None
        try:
            J = self.mpc.policy_sensitivity(
                s, self._theta, solution=sol, allow_subgradient=self.allow_subgradient
            )
        except DifferentiationError:
            return sol, None
        return sol, J

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Array:
        """Reset plant, critic, rule and exploration; plan ``a_0``."""
        s, _ = self.env.reset(seed=seed, options=options)
        s = np.asarray(s, dtype=float)
        self._s = s
        ss = np.random.SeedSequence(seed)
        self._explore_state = self.exploration.init(ss.spawn(1)[0])
        self._rule_state = self.rule.init(self._vec)
        self.counters = Counters()
        self.w = np.zeros_like(self.w)
        self.v = np.zeros_like(self.v)
        self._plan = None
        sol, J = self._policy(s)
        self._pi = sol.u0.copy() if _solution_ok(sol) else None
        self._J = J
        self._action, _ = self._plan_action(sol)
        return s

    def step(self) -> StepRecord:
        """One plant step, one V solve with its sensitivity, critic and actor updates."""
        if self._action is None:
            raise ParameterError("call reset(seed=...) before step()")
        s = self._s
        s_next, _, terminated, truncated, info = self.env.step(self._action)
        s_next = np.asarray(s_next, dtype=float)
        self._s = s_next
        a = np.asarray(info.get("action", self._action), dtype=float)
        L = float(info["cost"])
        sol, J_next = self._policy(s_next)
        flags = 0 if _solution_ok(sol) else FLAG_FAILED_SOLVE
        tau = float("nan")
        if self._J is not None and self._pi is not None:
            J = self._J
            psi = J @ (a - self._pi)
            phi = np.asarray(self.features(s), dtype=float)
            phi_next = np.asarray(self.features(s_next), dtype=float)
            target = 0.0 if terminated else self.gamma * (self.v @ phi_next)
            tau = L + target - (psi @ self.w + self.v @ phi)
            if np.isfinite(tau):
                self.w = self.w + self.alpha_w * tau * psi
                self.v = self.v + self.alpha_v * tau * phi
                if self.counters.steps >= self.actor_delay:
                    grad = J @ (J.T @ self.w)
                    step, rule_state = self.rule.update(grad, self._rule_state, self._vec)
                    new_vec = _rules.apply_updates(self._vec, step)
                    new_theta = self._check_new_theta(new_vec)
                    self._vec, self._theta, self._rule_state = new_vec, new_theta, rule_state
                    flags |= FLAG_UPDATED
                    self._count(updates=1)
            if not (np.all(np.isfinite(self.w)) and np.all(np.isfinite(self.v))):
                raise DivergenceError(f"step {self.counters.steps}: the critic diverged")
        if not flags & FLAG_UPDATED:
            flags |= FLAG_SKIPPED
            self._count(skipped_updates=1)
        self._count(steps=1)
        self._pi = sol.u0.copy() if _solution_ok(sol) else None
        self._J = J_next
        self._action, aflags = self._plan_action(sol)
        flags |= aflags
        if terminated or truncated:
            s0, _ = self.env.reset()
            self._s = np.asarray(s0, dtype=float)
            sol, self._J = self._policy(self._s)
            self._pi = sol.u0.copy() if _solution_ok(sol) else None
            self._action, _ = self._plan_action(sol)
        return StepRecord(s, a, L, tau, flags)

    def _extra_state(self) -> dict[str, Any]:
        return {
            "rule_state": self._rule_state, "w": self.w.copy(), "v": self.v.copy(),
            "pi": None if self._pi is None else self._pi.copy(),
            "J": None if self._J is None else self._J.copy(),
        }

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        self._rule_state = extra["rule_state"]
        self.w = np.array(extra["w"])
        self.v = np.array(extra["v"])
        self._pi = None if extra["pi"] is None else np.array(extra["pi"])
        self._J = None if extra["J"] is None else np.array(extra["J"])
