r"""Q-learning on an MPC scheme: :class:`QLearning`, its LSTD-type second-order form.

* :class:`QLearning` — Q-learning on the MPC, on-policy with instantaneous updates
  (``eq:Qlearning:OnPolicy``, TD error ``eq:TDError:OnPolicy``) or with batch policy updates
  (``eq:Qlearning:OffPolicy``: the plant runs the fixed behaviour θ while θ̃ is learned and
  replaces θ as the :class:`~lqmpc.learning.update.UpdateStrategy` says, or on demand with
  :meth:`QLearning.replace_policy`). With ``second_order=True`` and a
  :func:`~lqmpc.learning.rules.newton` rule it is the LSTD-type second-order Q-learning
  suggested in the paper's conclusions (mpcrl's ``LstdQLearningAgent``):
  :func:`lstd_q_learning` builds it.

Solves are reused, never repeated: in a step the agent solves ``Qθ(s_k, a_k)`` and
``Vθ(s_{k+1})``; the latter gives both the TD target and, on-policy, the next action
``a_{k+1} = πθ(s_{k+1})`` (the mpcrl order: the action is planned with the θ in force before
the update). θ is flattened once and unflattened once per update.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from ..core.params import ParamSet
from ..core.scheme import Scheme, is_usable
from ..exceptions import ParameterError
from . import compiled
from . import rules as _rules
from .base import Agent
from .defaults import default_rule
from .evaluate import LineSearch
from .exploration import Exploration, no_exploration
from .history import (
    FLAG_FAILED_SOLVE,
    FLAG_REPLACED,
    FLAG_SAFEGUARD,
    FLAG_SKIPPED,
    FLAG_SUBGRADIENT,
    FLAG_UPDATED,
    StepRecord,
)
from .replay import ReplayBuffer
from .safeguards import Safeguards
from .update import UpdateStrategy, as_strategy

__all__ = ["QLearning", "lstd_q_learning", "fd_q_hessian"]

Array = NDArray[np.float64]

_UNSET: Any = object()


class QLearning(Agent):
    r"""Q-learning on the MPC scheme (``eq:Qlearning:OnPolicy`` / ``eq:Qlearning:OffPolicy``).

    Each step, with the learned θ̃ (equal to the behaviour θ on-policy):

    .. math::

        τ_k = L(s_k, a_k) + γ V_{θ̃}(s_{k+1}) − Q_{θ̃}(s_k, a_k),\qquad
        θ̃ ← θ̃ + \text{rule}(−τ_k ∇_{θ̃} Q_{θ̃}(s_k, a_k))

    with ``L`` the plant's ``info["cost"]`` (``−reward`` for a plant that reports none) and
    ``a_k`` the applied action (the plant's ``info["action"]`` if it reports one).
    ``rule = sgd(α)`` gives ``θ̃ ← θ̃ + α τ ∇Q`` (``eq:Qlearning:OnPolicy:Update``). Any
    :class:`~lqmpc.core.scheme.Scheme` works: :class:`lqmpc.LinearMPC`,
    :class:`lqmpc.TreeMPC`, :class:`lqmpc.nmpc.NonlinearMPC`.

    Parameters
    ----------
    env : gymnasium.Env
        The plant (a ``Box`` action space); the stage cost is ``info["cost"]`` when reported
        (as in :class:`lqmpc.envs.LinearSystemEnv`), else ``−reward``.
    mpc : Scheme
        The scheme Qθ, Vθ, πθ.
    theta : ParamSet
        Initial θ of the scheme's kind; its learnable entries are learned.
    rule : GradientTransformation, optional
        Learning rule on the flat θ (e.g. ``rules.sgd(1e-6)``, the paper's), fed the TD loss
        gradient. Default :func:`~lqmpc.learning.defaults.default_rule`: scale-free Adam steps
        with a decaying step size and a trust region.
    gamma : float, optional
        Discount of the TD error (default ``mpc.gamma``).
    exploration : Exploration, optional
        Default: none (greedy).
    update_strategy : UpdateStrategy, int or None
        When the plant's (behaviour) θ becomes the learned θ̃. ``UpdateStrategy(1)`` or 1
        (default): on-policy, θ is updated after every step. ``N > 1`` (or
        ``UpdateStrategy(N)``): batch policy updates (``eq:Qlearning:OffPolicy``), the plant
        runs the behaviour θ, replaced by θ̃ every ``N`` steps (``hook="episode"``: every
        ``N`` episodes). None: replace only on demand (:meth:`replace_policy`).
    policy_update_every : int or None
        The same as ``update_strategy`` (the integer form; give one of the two).
    behaviour_mpc : Scheme, optional
        A second, identical scheme for the behaviour policy in batch mode, so that each
        keeps its own assembled QP and warm start (default ``mpc.clone()`` in batch mode).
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
    safeguards : Safeguards, optional
        The checks on every update (default ``Safeguards()``, see
        :mod:`lqmpc.learning.safeguards`).
    replay : ReplayBuffer, optional
        Experience replay (:mod:`lqmpc.learning.replay`): every transition is stored and each
        step takes ``replay_samples`` more TD updates of θ̃ on replayed transitions (uniform
        or prioritized by ``|τ|``), once ``replay_start`` transitions are stored. Meant for
        batch mode (θ̃ is learned off-policy); each replayed update costs two solves.
    replay_samples, replay_start : int
        Replayed updates per step; transitions stored before replay starts.
    line_search : LineSearch, optional
        Backtracking line search on each replacement of the behaviour θ (batch mode; off by
        default, see :class:`~lqmpc.learning.evaluate.LineSearch`).
    backend : {"python", "compiled", "auto"}
        How :meth:`run` takes its steps. ``"python"`` (default): :meth:`step` by step, any
        configuration. ``"auto"``: the compiled loop whenever it applies (checked at every
        :meth:`run`), else the Python path, with the reason in ``backend_reason`` (None
        while compiled; also logged at INFO level on ``lqmpc.learning.compiled``) and
        ``backend_in_use`` saying which. ``"compiled"``: whole blocks of steps in one numba
        loop (:mod:`lqmpc.learning.compiled`; 14–18× faster on mpcrl's example) for on-policy
        Q-learning or batch mode (``policy_update_every=N`` or an ``UpdateStrategy`` on
        steps, the default behaviour MPC or one of the same structure, no line search; no
        replay in either mode), greedy or with :func:`~.exploration.epsilon_greedy` or
        :func:`~.exploration.gaussian` exploration (the same random stream), on a condensed
        :class:`LinearMPC` (no prestabilisation, ℓ1 slacks only) with the rule
        ``rules.newton(α)`` (with ``second_order=True``, as :func:`lstd_q_learning` builds
        it) or ``rules.sgd(α)`` (constant α; bare or as
        ``rules.chain(rule, rules.skip_nonfinite())``, nothing else chained), on an unwrapped
        :class:`lqmpc.envs.LinearSystemEnv` with a quadratic stage cost (e.g.
        :class:`lqmpc.envs.PaperLinearSystem`). Its QPs are solved by its own warm-started
        active-set solver and verified with the same KKT check; a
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
        mpc: Scheme,
        theta: ParamSet,
        rule: _rules.GradientTransformation | None = None,
        *,
        gamma: float | None = None,
        exploration: Exploration | None = None,
        update_strategy: UpdateStrategy | int | None = _UNSET,
        policy_update_every: int | None = _UNSET,
        behaviour_mpc: Scheme | None = None,
        second_order: bool = False,
        allow_subgradient: bool = True,
        max_abs_theta: float = 1e6,
        backend: str = "python",
        safeguards: Safeguards | None = None,
        replay: ReplayBuffer | None = None,
        replay_samples: int = 4,
        replay_start: int = 100,
        line_search: LineSearch | None = None,
    ) -> None:
        super().__init__(
            env, mpc, theta, gamma=gamma,
            exploration=no_exploration() if exploration is None else exploration,
            allow_subgradient=allow_subgradient, max_abs_theta=max_abs_theta,
            safeguards=safeguards,
        )
        #: the backend asked for (see the class docstring)
        self.backend = compiled.check_backend(backend)
        #: why :meth:`run` takes the Python path (None: the compiled loop)
        self.backend_reason: str | None = compiled.PYTHON_ASKED
        self._fused_warm: compiled.FusedWarmStart | None = None
        # diagnostics of the compiled loop, zeroed with the counters by reset()
        self._fused_stats = compiled.fused_stats()
        self._fused_python_steps = 0
        if update_strategy is not _UNSET and policy_update_every is not _UNSET:
            raise ParameterError("give update_strategy or policy_update_every, not both")
        if policy_update_every is not _UNSET:
            strategy = as_strategy(policy_update_every, "policy_update_every")
        elif update_strategy is not _UNSET:
            strategy = as_strategy(update_strategy, "update_strategy")
        else:
            strategy = UpdateStrategy(1)
        if rule is None:
            rule = default_rule(theta)
        if not isinstance(rule, _rules.GradientTransformation):
            raise ParameterError(
                f"rule must be an lqmpc.learning.rules.GradientTransformation; got "
                f"{type(rule).__name__}")
        self.rule = rule
        if replay is not None and not isinstance(replay, ReplayBuffer):
            raise ParameterError(
                f"replay must be an lqmpc.learning.ReplayBuffer; got {type(replay).__name__}")
        for name, val in (("replay_samples", replay_samples), ("replay_start", replay_start)):
            if isinstance(val, bool) or int(val) != val or val < 0:
                raise ParameterError(f"{name} must be an integer ≥ 0; got {val!r}")
        self.replay = replay
        self.line_search = line_search
        #: plant steps spent by the line search's evaluations (copies of the plant)
        self.line_search_steps = 0
        self.replay_samples, self.replay_start = int(replay_samples), max(1, int(replay_start))
        self.update_strategy = strategy
        self.on_policy = strategy.every_step
        #: the integer form of the strategy (None: on demand, or an episode cadence)
        self.policy_update_every = (strategy.frequency if strategy.hook == "step"
                                    and strategy.skip_first == 0 else None)
        if behaviour_mpc is None and not self.on_policy:
            behaviour_mpc = mpc.clone()
        self.behaviour_mpc = mpc if behaviour_mpc is None else behaviour_mpc
        self._episodes = 0
        self.second_order = second_order if callable(second_order) else bool(second_order)
        self._rule_state: Any = None
        self._bvec = self._vec.copy()
        self._btheta = self._theta
        if backend == "compiled":
            compiled.check_compiled(self)
        compiled.use_compiled(self)

    @property
    def behaviour_theta(self) -> ParamSet:
        """The θ the plant runs (the learned θ itself on-policy)."""
        return self._theta if self.on_policy else self._btheta

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Array:
        """Reset the plant (seeded), the rule and exploration states; plan ``a_0``.

        The exploration stream is seeded from ``seed`` too (a child of the same seed
        sequence), so one integer fixes the whole run.
        """
        s = self._reset_run(seed, options)
        self._fused_warm = None
        self._fused_stats = compiled.fused_stats()
        self._fused_python_steps = 0
        sol = self._solve("behaviour", s, None, self.behaviour_theta)
        if not is_usable(sol):
            self._count(failed_solves=1)
        self._action, _ = self._plan_action(sol)
        return s

    def replace_policy(self) -> bool:
        """θ ← θ̃ now (batch mode; ``eq:Qlearning:OffPolicy``); False if the line search refused.

        With a :class:`~lqmpc.learning.evaluate.LineSearch` the behaviour θ moves to the first
        candidate ``θ + t(θ̃ − θ)`` that does not worsen its objective (θ̃ is pulled back to it).
        """
        ls = self.line_search
        if ls is not None and not self.on_policy:
            vec, t, used = ls.search(self, self._bvec, self._vec)
            self.line_search_steps += used
            if vec is None:
                self._count(rejected_updates=1)
                self._event("line_search", "", float("nan"), float("nan"), "skipped",
                            "the line search found no candidate θ + t(θ̃ − θ) that does not "
                            "worsen the objective; the behaviour θ is kept")
                return False
            if t != 1.0:
                self._event("line_search", "", t, 1.0, f"shrunk x{t:g}",
                            f"the line search took {t:g} of the step to θ̃")
                self._vec, self._theta = vec, self._theta.unflatten(vec)
        self._bprev = (self._bvec, self._btheta)
        self._bvec = self._vec.copy()
        self._btheta = self._theta
        self._count(replacements=1)
        return True

    def set_theta(self, theta: ParamSet | Array) -> None:
        """Make ``theta`` the learned and (batch mode) the behaviour θ (:meth:`Agent.set_theta`)."""
        super().set_theta(theta)
        self._bvec = self._vec.copy()
        self._btheta = self._theta
        self._bprev = None

    def _revert_target(self, role: str, theta: ParamSet) -> ParamSet | None:
        """Undo the update (or, for the behaviour θ, the replacement) that produced ``theta``."""
        if role == "behaviour" and not self.on_policy:
            prev = getattr(self, "_bprev", None)
            if prev is None or theta is not self._btheta:
                return None
            self._bvec, self._btheta = prev
            self._bprev = None
            if theta is self._theta:  # θ̃ is the rejected θ too: undo its last update
                super()._revert_target("mpc", theta)
            return self._btheta
        return super()._revert_target(role, theta)

    def _td_update(self, q: Any, v: Any, L: float, terminated: bool,
                   weight: float = 1.0) -> tuple[float, int]:
        """One TD update of θ̃ from the solves ``q``, ``v`` of a transition: ``(τ, flags)``."""
        counts = self._counts
        flags = 0
        tau = L + (0.0 if terminated else self.gamma * v.value) - q.value
        g, gflags = self._grad(q)
        flags |= gflags
        if g is None or not math.isfinite(tau) or not np.isfinite(g).all():
            return tau, flags | FLAG_SKIPPED
        hess = None
        if callable(self.second_order):
            hess = _rules.td_hessian(tau, g, self.second_order(self.mpc, q))
        elif self.second_order:
            hess = _rules.td_hessian(tau, g)
        grad = _rules.td_gradient(tau, g)
        if weight != 1.0:  # an importance weight of prioritized replay
            grad = weight * grad
            hess = None if hess is None else weight * hess
        step, self._rule_state = self.rule.update(grad, self._rule_state, self._vec, hess)
        accepted = self._accept_step(step)
        if accepted is None:
            return tau, flags | FLAG_SAFEGUARD
        self._adopt(accepted[0], accepted[1])
        counts["updates"] += 1
        if gflags & FLAG_SUBGRADIENT:
            counts["subgradients"] += 1
        return tau, flags | FLAG_UPDATED | accepted[2]

    def _replay(self, s: Array, a: Array, L: float, s_next: Array, terminated: bool,
                tau: float) -> None:
        """Store the transition, then take ``replay_samples`` TD updates on replayed ones."""
        buf = self.replay
        buf.add(s, a, L, s_next, terminated, tau)
        if len(buf) < self.replay_start:
            return
        idx, weights = buf.sample(self.replay_samples)
        taus = np.full(idx.size, np.nan)
        for j, (i, w) in enumerate(zip(idx, weights, strict=True)):
            rs, ra, rL, rs1, rterm = buf.transition(int(i))
            q = self._solve("mpc", rs, ra, self._theta)
            v = self._solve("mpc", rs1, None, self._theta)
            if is_usable(q) and is_usable(v):
                taus[j] = self._td_update(q, v, rL, rterm, float(w))[0]
                self._count(replayed=1)
        buf.update_priorities(idx, taus)

    def step(self) -> StepRecord:
        """One plant step, the Q and V solves and one TD update (see the class docstring).

        In batch mode the behaviour θ is replaced (when the strategy says so) after the
        update, and the next action is planned with the behaviour θ then in force.
        """
        if self._action is None:
            raise ParameterError("call reset(seed=...) before step()")
        s = self._s
        flags = self._applied_flags()
        s_next, a, L, terminated, truncated = self._env_step(self._action)
        self._s = s_next
        q = self._solve("mpc", s, a, self._theta)
        v = self._solve("mpc", s_next, None, self._theta)
        q_ok = is_usable(q)
        v_ok = is_usable(v)
        counts = self._counts
        failed = (not q_ok) + (not v_ok)
        tau = float("nan")
        if q_ok and v_ok:
            tau, uflags = self._td_update(q, v, L, terminated)
            flags |= uflags
        if self.replay is not None:
            self._replay(s, a, L, s_next, terminated, tau)
        if not flags & FLAG_UPDATED:
            flags |= FLAG_SKIPPED
            counts["skipped_updates"] += 1
        counts["steps"] += 1
        ended = terminated or truncated
        self._episodes += int(ended)
        if self.on_policy:
            vb = v
        else:
            if self.update_strategy.due(steps=counts["steps"], episode_ended=ended,
                                        episodes=self._episodes):
                if self.replace_policy():
                    flags |= FLAG_REPLACED
                else:
                    flags |= FLAG_SAFEGUARD
            vb = self._solve("behaviour", s_next, None, self._btheta)
            failed += not is_usable(vb)
        if failed:
            counts["failed_solves"] += failed
            flags |= FLAG_FAILED_SOLVE
        self._action, _ = self._plan_action(vb)
        if ended:
            self._episode_end(s_next)
        return StepRecord(s, a, L, tau, flags)

    def _episode_end(self, s_next: Array) -> None:
        """Restart the plant (unseeded: its stream continues) and plan the first action."""
        self._s = self._env_reset()
        sol = self._solve("behaviour", self._s, None, self.behaviour_theta)
        self._action, _ = self._plan_action(sol)
        del s_next

    def _extra_state(self) -> dict[str, Any]:
        warm = self._fused_warm
        return {"rule_state": self._rule_state, "bvec": self._bvec.copy(),
                "fused_warm": None if warm is None else warm.copy(),
                "episodes": self._episodes,
                "replay": None if self.replay is None else self.replay.state()}

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        self._rule_state = extra["rule_state"]
        self._bvec = np.asarray(extra["bvec"], dtype=float).copy()
        self._btheta = self._theta.unflatten(self._bvec)
        warm = extra.get("fused_warm")
        self._fused_warm = None if warm is None else warm.copy()
        self._episodes = int(extra.get("episodes", 0))
        if self.replay is not None and extra.get("replay") is not None:
            self.replay.load(extra["replay"])

    def _run_block(self, steps: int, history: Any, callback: Any) -> bool:
        if not compiled.use_compiled(self):
            return False
        compiled.run_compiled(self, steps, history, callback)
        return True


def lstd_q_learning(
    env: gym.Env,
    mpc: Scheme,
    theta: ParamSet,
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


def fd_q_hessian(mpc: Scheme, solution: Any, *, step: float = 1e-5) -> Array:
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
