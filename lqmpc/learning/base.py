r"""What every learning agent shares: a scheme, a plant, θ bookkeeping, safeguards, checkpoints.

An agent is written against the :class:`~lqmpc.core.scheme.Scheme` protocol only, so the
same class learns a :class:`lqmpc.LinearMPC`, a :class:`lqmpc.TreeMPC` or a
:class:`lqmpc.nmpc.NonlinearMPC`, on any Gymnasium environment with a ``Box`` action space:
the stage cost ``L(s, a)`` is ``info["cost"]`` when the plant reports it (as the plants of
:mod:`lqmpc.envs` and :mod:`lqmpc.evaporator` do) and ``−reward`` otherwise; the applied
action is ``info["action"]`` when reported (a plant that clips), else the planned one.

Safeguards: a failed solve or a non-differentiable solution (unless ``allow_subgradient``)
skips the update and is counted; a failed behaviour solve applies the previous plan's next
input; non-finite TD data skip the update. Every update then passes the agent's
:class:`~lqmpc.learning.safeguards.Safeguards` (trust region, bounds, the learned model's
stabilizability and conditioning; a refused step is backtracked or skipped and recorded in
:attr:`Agent.safeguard_events`); a θ that is non-finite or exceeds ``max_abs_theta`` raises
:class:`~lqmpc.exceptions.DivergenceError` with the agent left at its last good state, and a θ
the scheme rejects is reverted to the θ before the update (or raises, with the diagnosed
cause, when there is nothing to revert to). Projections, clipping and schedules are also
available as rules (:mod:`.rules`).

Per-solve parameters ``p`` (references, a disturbance preview, ``u_{−1}`` of a general
:class:`lqmpc.LinearMPC`): the convention is that the plant reports the ``p`` that goes with
the observation it returns as ``info["p"]`` (of ``reset`` and of ``step``), or, failing that,
from a method ``env.mpc_p()`` called right after ``reset``/``step``. The agent then solves every
problem at that observation with that ``p`` (and the sensitivities with it). Experience
replay does not store ``p``: an agent with replay refuses a plant that reports one.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from ..core.params import ParamSet
from ..core.scheme import Scheme, is_usable
from ..exceptions import (
    DifferentiationError,
    DimensionError,
    DivergenceError,
    ParameterError,
)
from .exploration import Exploration, ExplorationState
from .history import (
    FLAG_EXPLORED,
    FLAG_FALLBACK,
    FLAG_SAFEGUARD,
    FLAG_SKIPPED,
    FLAG_SUBGRADIENT,
    Counters,
    History,
    StepRecord,
)
from .rules import apply_updates
from .safeguards import SafeguardError, SafeguardEvent, Safeguards, diagnose

#: Safeguard events an agent keeps (the oldest are dropped; the counters count them all).
MAX_EVENTS = 200

__all__ = ["Agent", "stage_cost"]

Array = NDArray[np.float64]


def stage_cost(reward: float, info: dict[str, Any]) -> float:
    """``L(s, a)`` of a plant step: ``info["cost"]`` if the plant reports it, else ``−reward``."""
    if "cost" in info:
        return float(info["cost"])
    return -float(reward)


def _check_env(env: Any, nu: int) -> None:
    if not isinstance(env, gym.Env) and not (hasattr(env, "step") and hasattr(env, "reset")):
        raise ParameterError(f"env must be a gymnasium.Env; got {type(env).__name__}")
    space = getattr(env, "action_space", None)
    if space is not None and not isinstance(space, gym.spaces.Box):
        raise ParameterError(
            f"env's action space is {type(space).__name__}; an MPC scheme plans continuous "
            "inputs and needs a gymnasium.spaces.Box action space (wrap a discrete plant, "
            "e.g. with a Box-to-Discrete mapping of your own)"
        )
    if space is not None:
        n = int(np.prod(space.shape))
        if n != nu:
            raise DimensionError(f"env has {n} action(s); the MPC has nu={nu}")


class Agent:
    """Base of the learning agents (see the module docstring).

    Parameters
    ----------
    env : gymnasium.Env
        The plant (``Box`` actions of length ``mpc.nu``).
    mpc : Scheme
        The scheme (``LinearMPC``, ``TreeMPC``, ``NonlinearMPC`` or any
        :class:`~lqmpc.core.scheme.Scheme`).
    theta : ParamSet
        Initial θ of the scheme's kind; its learnable entries are learned.
    gamma : float or None
        Discount of the TD error (default the scheme's).
    exploration : Exploration
        How actions are perturbed.
    allow_subgradient : bool
        Update from solutions with weakly active constraints.
    max_abs_theta : float
        Divergence threshold on ``|θ|``.
    safeguards : Safeguards, optional
        What each update is checked against (default ``Safeguards()``: the learned model's
        stabilizability and conditioning, no trust region, no bounds; see
        :mod:`lqmpc.learning.safeguards`).
    """

    def __init__(
        self,
        env: gym.Env,
        mpc: Scheme,
        theta: ParamSet,
        *,
        gamma: float | None,
        exploration: Exploration,
        allow_subgradient: bool,
        max_abs_theta: float,
        safeguards: Safeguards | None = None,
    ) -> None:
        if not isinstance(mpc, Scheme):
            raise ParameterError(
                f"mpc must implement the lqmpc Scheme protocol (value, action_value, policy, "
                f"grad_theta, policy_sensitivity, ...); got {type(mpc).__name__}"
            )
        ttype = getattr(mpc, "theta_type", ParamSet)
        if not isinstance(theta, ttype):
            raise ParameterError(
                f"theta must be a {ttype.__name__} for this scheme; got {type(theta).__name__}")
        if theta.n_learnable == 0:
            raise ParameterError("theta has no learnable field; pass learnable=... to Theta")
        _check_env(env, mpc.nu)
        if not isinstance(exploration, Exploration):
            raise ParameterError(
                f"exploration must be an lqmpc.learning.Exploration; got "
                f"{type(exploration).__name__}")
        self.env = env
        self.mpc = mpc
        self.gamma = float(mpc.gamma if gamma is None else gamma)
        if not 0.0 < self.gamma <= 1.0:
            raise ParameterError(f"gamma must lie in (0, 1]; got {self.gamma}")
        self.exploration = exploration
        self.allow_subgradient = bool(allow_subgradient)
        self.max_abs_theta = float(max_abs_theta)
        if not self.max_abs_theta > 0:
            raise ParameterError(f"max_abs_theta must be > 0; got {max_abs_theta!r}")
        self._theta = theta
        self._vec = theta.flatten()
        self._theta0 = theta
        if safeguards is None:
            safeguards = Safeguards()
        if not isinstance(safeguards, Safeguards):
            raise ParameterError(
                f"safeguards must be an lqmpc.learning.Safeguards; got "
                f"{type(safeguards).__name__}")
        self.safeguards = safeguards
        self._guard = safeguards.bind(theta, mpc)
        start = self._guard.check(theta)
        if not start.ok:
            raise ParameterError(
                f"the initial θ fails its own safeguard: {start.message}; loosen "
                f"Safeguards({start.check}=...) or use prestabilize=True / form='sparse'")
        #: the last safeguard events (:class:`~lqmpc.learning.safeguards.SafeguardEvent`)
        self.safeguard_events: deque[SafeguardEvent] = deque(maxlen=MAX_EVENTS)
        self._prev: tuple[Array, ParamSet] | None = None
        self.counters = Counters()
        self._explore_state: ExplorationState | None = None
        self._action: Array | None = None
        self._plan: Any = None
        self._plan_index = 0
        self._action_flags = 0
        self._s: Array | None = None
        self.behaviour_mpc = mpc
        self._last_solves: dict[tuple[str, str], tuple] = {}
        self._u_lb = np.asarray(mpc.u_lb, dtype=float)
        self._u_ub = np.asarray(mpc.u_ub, dtype=float)
        lo = np.where(np.isfinite(self._u_lb), self._u_lb, 0.0)
        hi = np.where(np.isfinite(self._u_ub), self._u_ub, 0.0)
        both = np.isfinite(self._u_lb) & np.isfinite(self._u_ub)
        #: the input applied when no plan exists yet (the middle of finite input bounds)
        self._u_default = np.clip(np.where(both, 0.5 * (lo + hi), 0.0), self._u_lb, self._u_ub)

    # -------------------------------------------------------------- properties
    @property
    def theta(self) -> ParamSet:
        """The learned θ."""
        return self._theta

    @property
    def theta_vector(self) -> Array:
        """The learned θ, flattened (a copy)."""
        return self._vec.copy()

    def set_theta(self, theta: ParamSet | Array) -> None:
        """Make ``theta`` (a θ of this layout or its flat vector) the learned θ, e.g. a rollback.

        Batch agents take it as their behaviour θ too. The rule's state is kept.
        """
        vec = theta.flatten() if isinstance(theta, ParamSet) else np.asarray(theta, float)
        if vec.shape != self._vec.shape:
            raise DimensionError(f"theta has {vec.size} entries; this agent learns "
                                 f"{self._vec.size}")
        self._theta = self._check_new_theta(vec.copy())
        self._vec = vec.copy()
        self._prev = None

    @property
    def state(self) -> Array | None:
        """The plant's current observation (None before :meth:`reset`)."""
        return None if self._s is None else self._s.copy()

    # -------------------------------------------------------------- plant
    def _env_step(self, action: Array) -> tuple[Array, Array, float, bool, bool]:
        """One plant step: ``(s_next, applied action, L, terminated, truncated)``."""
        s_next, reward, terminated, truncated, info = self.env.step(action)
        s_next = np.asarray(s_next, dtype=float)
        self._remember_p(s_next, info)
        a = np.asarray(info.get("action", action), dtype=float)
        return s_next, a, stage_cost(reward, info), bool(terminated), bool(truncated)

    def _env_reset(self, seed: int | None = None, options: dict | None = None) -> Array:
        s, info = self.env.reset(seed=seed, options=options)
        s = np.asarray(s, dtype=float).ravel()
        if s.shape != (self.mpc.nx,):
            raise DimensionError(
                f"env's observation has {s.size} entries; the MPC has nx={self.mpc.nx} "
                "(the scheme needs the full state: wrap the env to return it)")
        self._remember_p(s, info)
        return s

    def _remember_p(self, s: Array, info: Any) -> None:
        """Keep the plant's per-solve parameters for observation ``s`` (module docstring)."""
        p = info.get("p") if isinstance(info, dict) else None
        if p is None:
            getter = getattr(self.env, "mpc_p", None)
            p = getter() if callable(getter) else None
        store = self.__dict__.setdefault("_p_states", {})
        if p is None:
            return
        if getattr(self, "replay", None) is not None:
            raise ParameterError(
                "the plant reports per-solve parameters p, which experience replay does not "
                "store (a replayed transition would be solved with the wrong p); use "
                "replay=None")
        if len(store) >= 4:
            store.pop(next(iter(store)))
        store[id(s)] = (s, p)

    def _p_kw(self, s: Array) -> dict[str, Any]:
        """``{"p": p}`` for an observation the plant gave a ``p`` with, else ``{}``."""
        hit = self.__dict__.get("_p_states", {}).get(id(s))
        return {"p": hit[1]} if hit is not None and hit[0] is s else {}

    # -------------------------------------------------------------- helpers
    def _plan_action(self, sol: Any) -> tuple[Array, int]:
        """Greedy action from a V solution (or the previous plan) plus exploration.

        Returns the action and its flags (:data:`FLAG_FALLBACK`, :data:`FLAG_EXPLORED`),
        which are kept for the step that applies it (see :meth:`_applied_flags`).
        """
        flags = 0
        if sol is not None and is_usable(sol):
            u0 = sol.u0
            self._plan = sol  # its input sequence is read only if a later solve fails
            self._plan_index = 1
        else:
            flags |= FLAG_FALLBACK
            if self._plan is not None and not isinstance(self._plan, np.ndarray):
                self._plan = np.array(getattr(self._plan, "u", np.zeros((0, self.mpc.nu))))
            if self._plan is not None and self._plan_index < self._plan.shape[0]:
                u0 = self._plan[self._plan_index]
                self._plan_index += 1
            else:
                u0 = self._u_default
        moves = self._explore_state.moves
        a, self._explore_state = self.exploration.sample(
            np.asarray(u0, dtype=float), self._explore_state, self._u_lb, self._u_ub
        )
        if self._explore_state.moves != moves:
            flags |= FLAG_EXPLORED
        self._action_flags = flags
        return np.clip(a, self._u_lb, self._u_ub), flags

    def _applied_flags(self) -> int:
        """Return the flags of the action this step applies (and count fallback, exploration)."""
        flags = self._action_flags
        if flags & FLAG_FALLBACK:
            self._count(fallback_actions=1)
        if flags & FLAG_EXPLORED:
            self._count(explored=1)
        return flags

    def _check_new_theta(self, vec: Array) -> ParamSet:
        """Validate a candidate θ; raise DivergenceError (agent unchanged) if unusable."""
        if not np.isfinite(vec).all():
            bad = np.flatnonzero(~np.isfinite(vec))
            labels = self._theta.labels()
            raise SafeguardError(
                f"step {self.counters.steps}: the update made θ non-finite (entry "
                f"{labels[bad[0]]}); it was rejected and the agent keeps its last good θ",
                step=self.counters.steps, check="finite", label=labels[bad[0]],
                value=float(vec[bad[0]]), limit=float("inf"))
        big = float(np.abs(vec).max(initial=0.0))
        if big > self.max_abs_theta:
            i = int(np.argmax(np.abs(vec)))
            label = self._theta.labels()[i]
            raise SafeguardError(
                f"step {self.counters.steps}: |θ| reached {big:.3g} > max_abs_theta="
                f"{self.max_abs_theta:.3g} (entry {label}); the run diverged "
                "(try a smaller learning rate, a trust region or parameter bounds)",
                step=self.counters.steps, check="max_abs_theta", label=label, value=big,
                limit=self.max_abs_theta)
        try:
            return self._theta.unflatten(vec)
        except ParameterError as exc:  # pragma: no cover - finiteness checked above
            raise DivergenceError(f"step {self.counters.steps}: invalid θ: {exc}") from exc

    def _event(self, check: str, label: str, value: float, limit: float, action: str,
               message: str) -> None:
        self.safeguard_events.append(SafeguardEvent(
            self._counts["steps"], check, label, float(value), float(limit), action, message))

    def _accept_step(self, step: Array) -> tuple[Array, ParamSet, int] | None:
        """Pass an update through the safeguards: ``(θ vector, θ, flags)`` or None (skipped).

        The trust region and the bounds change the step (counted in ``clipped_updates``);
        finiteness and ``max_abs_theta`` raise; a model check that fails backtracks the step
        (``on_reject="shrink"``) or skips it (counted in ``rejected_updates``), or raises
        :class:`~lqmpc.learning.safeguards.SafeguardError` (``"raise"``). The agent is
        unchanged until it adopts the result.
        """
        guard = self._guard
        old = self._vec
        flags = 0
        if guard.shapes_step:
            step, acted = guard.shape(old, step)
            for check, i, value, limit in acted:
                self._event(check, guard.labels[i], value, limit, "clipped",
                            f"{check} changed the step of {guard.labels[i]} ({value:.4g} "
                            f"→ limit {limit:.4g})")
            if acted:
                self._count(clipped_updates=1)
                flags |= FLAG_SAFEGUARD
        vec = apply_updates(old, step)
        theta = self._check_new_theta(vec)
        res = guard.check(theta)
        if res.ok:
            return vec, theta, flags
        spec = guard.spec
        where = f"step {self._counts['steps']}: {res.message}"
        label = "(A, B)" if res.check == "stabilizable" else "A"
        if spec.on_reject == "raise":
            self._event(res.check, label, res.value, res.limit, "raised", res.message)
            raise SafeguardError(
                f"{where}; the update was refused and the agent keeps its last good θ "
                f"({diagnose(theta, self._theta0, self.mpc)})",
                step=self._counts["steps"], check=res.check, label=label, value=res.value,
                limit=res.limit)
        self._count(rejected_updates=1)
        if spec.on_reject == "shrink":
            t = 1.0
            for _ in range(spec.backtracks):
                t *= 0.5
                vec = apply_updates(old, t * step)
                theta = self._check_new_theta(vec)
                if guard.check(theta).ok:
                    self._event(res.check, label, res.value, res.limit, f"shrunk x{t:g}",
                                f"{res.message}; the step was shrunk to {t:g} of its size")
                    return vec, theta, flags | FLAG_SAFEGUARD
        self._event(res.check, label, res.value, res.limit, "skipped",
                    f"{res.message}; the update was skipped")
        return None

    def _adopt(self, vec: Array, theta: ParamSet) -> None:
        """Make ``theta`` the learned θ, keeping the previous one to revert to."""
        self._prev = (self._vec, self._theta)
        self._vec, self._theta = vec, theta

    def _scheme_rejected(self, role: str, s: Array, a: Array | None, theta: ParamSet,
                         exc: ParameterError) -> Any:
        """Handle a θ the scheme refused: revert to the θ before the last update, solve again."""
        why = diagnose(theta, self._theta0, self.mpc)
        step = self._counts["steps"]
        prev = self._revert_target(role, theta)
        if prev is None or self._guard.spec.on_reject == "raise":
            raise SafeguardError(
                f"step {step}: the MPC rejected θ ({exc}); the run diverged. Diagnosis: {why}",
                step=step, check="scheme", label="", value=float("nan"),
                limit=float("nan")) from exc
        self._count(rejected_updates=1)
        self._event("scheme", "", float("nan"), float("nan"), "reverted",
                    f"the MPC rejected θ ({exc}); reverted to the θ before the update. "
                    f"Diagnosis: {why}")
        return self._solve(role, s, a, prev)

    def _revert_target(self, role: str, theta: ParamSet) -> ParamSet | None:
        """Undo the update that produced ``theta`` (the learned θ); return the θ to solve."""
        del role
        if self._prev is None or theta is not self._theta:
            return None
        self._vec, self._theta = self._prev
        self._prev = None
        return self._theta

    def _solve(self, role: str, s: Array, a: Array | None, theta: ParamSet) -> Any:
        """Solve Vθ(s) (``a`` None) or Qθ(s, a) on the ``role`` scheme, recording the call.

        The last call per scheme and kind is kept so that a restored checkpoint can replay it
        and rebuild the solvers' warm starts exactly (see :meth:`load_state_dict`).
        """
        mpc = self.behaviour_mpc if role == "behaviour" else self.mpc
        key = (role, "V" if a is None else "Q")
        self._last_solves.pop(key, None)
        self._last_solves[key] = (s, a, theta)
        kw = self._p_kw(s)
        try:
            if a is None:
                return mpc.value(s, theta, **kw)
            return mpc.action_value(s, a, theta, **kw)
        except ParameterError as exc:
            return self._scheme_rejected(role, s, a, theta, exc)

    def _replay_solves(self) -> None:
        for (role, _), (s, a, theta) in list(self._last_solves.items()):
            self._solve(role, s, a, theta)

    def _grad(self, sol: Any) -> tuple[Array | None, int]:
        try:  # grad_theta(...).flatten(), without building the θ where the scheme can
            g = self.mpc.grad_vector(sol, allow_subgradient=self.allow_subgradient)
        except DifferentiationError:
            return None, FLAG_SKIPPED
        flags = FLAG_SUBGRADIENT if (sol.n_weakly_active or not sol.licq) else 0
        return g, flags

    @staticmethod
    def _finite(x: float) -> bool:
        return math.isfinite(x)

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
    def _reset_run(self, seed: int | None, options: dict | None) -> Array:
        """Reset the plant (seeded), the exploration stream, the rule and the counters.

        The exploration stream is a child of the seed sequence of ``seed``, so one integer
        fixes the whole run. Returns the first observation.
        """
        s = self._env_reset(seed, options)
        self._s = s
        ss = np.random.SeedSequence(seed)
        self._explore_state = self.exploration.init(ss.spawn(1)[0])
        self._rule_state = self.rule.init(self._vec)  # type: ignore[attr-defined]
        self.counters = Counters()
        self._episodes = 0
        self._plan = None
        self._action_flags = 0
        self._last_solves = {}
        self._prev = None
        self.safeguard_events.clear()
        return s

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Array:
        """Reset the plant (seeded), the rule and exploration states; plan ``a_0``."""
        raise NotImplementedError  # pragma: no cover - abstract

    def step(self) -> StepRecord:  # pragma: no cover - abstract
        """Take one plant step and one learning update."""
        raise NotImplementedError

    @property
    def backend_in_use(self) -> str:
        """``"compiled"`` or ``"python"``: how :meth:`run` takes its steps now.

        ``"compiled"`` exactly when ``backend_reason`` is None (an agent with a ``backend``
        argument sets it at construction and at every :meth:`run`; the reason says why the
        Python path was taken).
        """
        return "python" if getattr(self, "backend_reason", "") is not None else "compiled"

    def _run_block(self, steps: int, history: Any, callback: Any) -> bool:
        """Take the steps another way (e.g. compiled); False: take them with :meth:`step`."""
        del steps, history, callback
        return False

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
            chunks and keeps memory constant. A compiled backend records whole blocks
            through ``extend(states, actions, costs, td_errors, flags, theta_after)`` when
            the recorder has it.
        callback : callable, optional
            ``callback(agent, record)`` after every step (e.g. a progress bar). With a
            compiled backend it is called for every step after each compiled block, with the
            agent at the end of the block.

        Raises
        ------
        DivergenceError
            θ became unusable. The agent keeps its last good state and ``history`` holds
            every step taken before (pass your own ``history`` to keep it; it is also on
            the exception as ``history``).
        """
        if self._action is None:
            raise ParameterError("call reset(seed=...) before run()")
        if isinstance(steps, bool) or int(steps) != steps or steps < 0:
            raise ParameterError(f"steps must be a non-negative integer; got {steps!r}")
        steps = int(steps)
        if history is None:
            history = History.allocate(steps, self.mpc.nx, self.mpc.nu, self._theta)
            history.theta[0] = self._vec
        else:
            history.reserve(steps)
        try:
            if self._run_block(steps, history, callback):
                return history
            for _ in range(steps):
                rec = self.step()
                history.record(rec, self._vec)
                if callback is not None:
                    callback(self, rec)
        except DivergenceError as exc:
            exc.history = history  # type: ignore[attr-defined]
            raise
        return history

    # -------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue the run exactly (plant included).

        The plant's state is its own ``state_dict()`` (plain data: the plants of
        :mod:`lqmpc.envs` and :mod:`lqmpc.evaporator` have one), stored under ``"env"``;
        a plant without one is copied whole under ``"env_object"`` — enough to restore the
        agent in memory, but a checkpoint file refuses it (it stores data only).
        """
        plan = self._plan
        env_state = getattr(self.env, "state_dict", None)
        if callable(env_state):
            env_entry: dict[str, Any] = {"env": env_state()}
        else:
            try:
                env_entry = {"env_object": copy.deepcopy(self.env)}
            except Exception as exc:  # noqa: BLE001 - any copy failure, reported by name
                raise ParameterError(
                    f"state_dict() must copy the plant {type(self.env).__name__}: it has no "
                    "state_dict()/load_state_dict() of its own, so the whole env object is "
                    "deep-copied (pickled) to continue the run exactly, and that failed "
                    f"({type(exc).__name__}: {exc}). Make the env picklable (no open files, "
                    "locks, generators of foreign libraries or lambdas among its attributes) "
                    "or give it state_dict()/load_state_dict() methods returning plain data"
                ) from exc
        return {
            "class": type(self).__name__,
            "vec": self._vec.copy(),
            "counters": self.counters,
            # a copy: the state holds the exploration's live generator, which the running
            # agent would otherwise consume (an in-memory checkpoint would not restore)
            "explore_state": copy.deepcopy(self._explore_state),
            "action": None if self._action is None else self._action.copy(),
            "plan": None if plan is None else np.array(
                plan if isinstance(plan, np.ndarray) else plan.u),
            "plan_index": self._plan_index,
            "action_flags": self._action_flags,
            "obs": None if self._s is None else self._s.copy(),
            **env_entry,
            "last_solves": list(self._last_solves.items()),
            "safeguard_events": [tuple(e) for e in self.safeguard_events],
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
        self._explore_state = copy.deepcopy(state["explore_state"])  # (restorable again)
        self._action = None if state["action"] is None else np.array(state["action"])
        self._plan = None if state["plan"] is None else np.array(state["plan"])
        self._plan_index = int(state["plan_index"])
        self._action_flags = int(state.get("action_flags", 0))
        self._s = None if state["obs"] is None else np.array(state["obs"])
        if "env_object" in state:
            self.env = copy.deepcopy(state["env_object"])
        else:
            self.env.load_state_dict(state["env"])
        self._load_extra_state(state["extra"])
        self.safeguard_events.clear()  # a checkpoint before they were stored has none
        self.safeguard_events.extend(
            SafeguardEvent(*e) for e in state.get("safeguard_events", ()))
        self._last_solves = dict(state["last_solves"])
        self._replay_solves()

    def _extra_state(self) -> dict[str, Any]:
        return {}

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        del extra
