"""The compiled backend of :class:`~lqmpc.learning.QLearning` (``backend="compiled"``).

One numba loop (:func:`lqmpc.kernels.fused.fused_q_learning`) takes a whole block of
learning steps: per-θ condensing (the kernel of :class:`lqmpc.mpc.CondensedBuilder`), the
Qθ and Vθ solves by a warm-started active-set solver verified with the KKT check of
:class:`lqmpc.LinearMPC`, ∇θQ (the kernel of :meth:`LinearMPC.grad_theta`), the TD error,
the rule (:func:`~lqmpc.learning.rules.newton` or :func:`~lqmpc.learning.rules.sgd`, bare or
chained with :func:`~lqmpc.learning.rules.skip_nonfinite` alone) the plant step of
:class:`lqmpc.envs.LinearSystemEnv` and the exploration of the next action. The plant noise is
drawn from the plant's own generator in blocks, one draw per step in the same order as the
Python path, so the same seed gives the same noise; the exploration
(:func:`~lqmpc.learning.exploration.epsilon_greedy` or
:func:`~lqmpc.learning.exploration.gaussian`) is drawn from the agent's exploration generator
by :func:`draw_exploration` exactly as its ``sample`` draws it (one uniform per step, a normal
vector when ε-greedy explores; a normal vector every step), so the same seed gives the same
moves, and the loop applies ``a = sat(πθ(s) + σe)`` with the same operations. The draws of
steps the loop does not take go back to the generators.

A step the loop cannot take exactly as the Python path would — a solve the active-set
solver cannot verify, an action outside the MPC's input bounds, a θ that would be rejected
(non-finite, too large, non-convex MPC), a Hessian that cannot be regularised — ends the
block *before* that step, and the Python path (:meth:`QLearning.step`) takes it, with its
own solver, fallbacks, counters and exceptions. The loop then continues compiled.

The agent's :class:`~lqmpc.learning.safeguards.Safeguards` are checked after each block on
every θ it produced (vectorised,
``BoundSafeguards.first_refused``: on the paper's example
38.7/45.0 µs per step with the default checks against 38.0/40.4 µs with
``Safeguards.none()``, two alternated runs of 8000 steps on the loaded 2-core machine);
the first step a safeguard would have changed or refused is taken again by the Python path
(the block is re-run up to it: the loop is deterministic given its inputs), so a run with
safeguards that never act is the run without them, bit for bit. ``Safeguards.none()`` skips
the checks.

The compiled loop of :class:`~lqmpc.learning.DPGActorCritic` is
:mod:`lqmpc.learning.compiled_dpg`; it shares this module's checks of the scheme and the
plant (:func:`check_scheme`, :func:`check_plant`) and θ's layout (:func:`theta_layout`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..envs import LinearSystemEnv
from ..exceptions import MissingDependencyError, ParameterError
from ..kernels import fused as _fk
from ..mpc import THETA_FIELDS, CondensedBuilder, LinearMPC, theta_shapes
from ..mpc.theta import SYMMETRIC_FIELDS
from . import exploration as _exploration
from . import rules as _rules
from .history import StepRecord
from .rules import NewtonState, ScaleState, SkipState

#: an agent of :class:`lqmpc.learning.QLearning` (not imported: it imports this module)
QLearning = Any

__all__ = ["BACKENDS", "PYTHON_ASKED", "check_backend", "check_compiled", "fallback_reason",
           "use_compiled", "run_compiled", "explore_spec", "draw_exploration", "FusedWarmStart",
           "check_numba", "check_scheme", "check_plant", "theta_layout"]

Array = NDArray[np.float64]

#: Values of ``QLearning(backend=...)``: ``"auto"`` takes the compiled loop whenever
#: :func:`check_compiled` accepts the agent, else the Python path (reason in
#: ``agent.backend_reason``).
BACKENDS = ("python", "compiled", "auto")
#: ``agent.backend_reason`` of an agent built with ``backend="python"``.
PYTHON_ASKED = "backend='python' was asked for"

_log = logging.getLogger(__name__)

#: Most steps per compiled block (bounds the pre-drawn noise and the block outputs).
_BLOCK = 4096


@dataclass
class FusedWarmStart:
    """Working sets of the last Vθ and Qθ solves of the compiled loop (checkpointed)."""

    fx_v: NDArray[np.int64]
    pos_v: NDArray[np.int64]
    fx_q: NDArray[np.int64]
    pos_q: NDArray[np.int64]

    @classmethod
    def cold(cls, n_u: int, n_sigma: int) -> FusedWarmStart:
        """Every input free, every row on its flat piece."""
        z = np.zeros(n_u, np.int64)
        p = np.full(n_sigma, 2, np.int64)
        return cls(z.copy(), p.copy(), z.copy(), p.copy())

    def copy(self) -> FusedWarmStart:
        """Independent copy."""
        return FusedWarmStart(self.fx_v.copy(), self.pos_v.copy(), self.fx_q.copy(),
                              self.pos_q.copy())


def _unsupported(argument: str, why: str) -> ParameterError:
    exc = ParameterError(f"backend='compiled' does not support {argument}: {why}; "
                         "use backend='python'")
    exc.reason = f"the compiled loop does not support {argument} ({why})"  # type: ignore[attr-defined]
    return exc


def check_backend(backend: Any) -> str:
    """Return ``backend`` if it is one of :data:`BACKENDS`, else raise ParameterError."""
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ParameterError(
            f"backend must be one of {', '.join(map(repr, BACKENDS))}; got {backend!r}")
    return backend


def use_compiled(agent: Any, check: Any = None) -> bool:
    """Whether ``agent.run`` takes the compiled loop now; records why not.

    ``backend="compiled"``: always (:func:`run_compiled` raises if it cannot).
    ``backend="auto"``: when :func:`fallback_reason` finds nothing against it (``check``:
    the agent's :func:`check_compiled`, default this module's, of Q-learning). Sets
    ``agent.backend_reason`` (None: compiled) and logs a change of reason at INFO level on
    the ``lqmpc.learning.compiled`` logger.
    """
    if agent.backend == "compiled":
        reason = None
    elif agent.backend == "python":
        reason = PYTHON_ASKED
    else:
        reason = fallback_reason(agent, check)
    if reason != agent.backend_reason and reason is not None and agent.backend == "auto":
        _log.info("%s(backend='auto') takes the Python path: %s", type(agent).__name__,
                  reason)
    agent.backend_reason = reason
    return reason is None


def fallback_reason(agent: QLearning, check: Any = None) -> str | None:
    """Why ``agent`` cannot take the compiled loop (None: it can).

    The reason ``check`` (default :func:`check_compiled`) would raise, as one sentence
    (``backend="auto"`` records it in ``agent.backend_reason`` and takes the Python path).
    """
    try:
        (check_compiled if check is None else check)(agent)
    except (ParameterError, MissingDependencyError) as exc:
        return getattr(exc, "reason", None) or str(exc)
    return None


def _rules_fn(fn: Any, name: str) -> bool:
    """Whether ``fn`` is the ``update``/``init`` closure made by ``rules.<name>``."""
    return getattr(fn, "__module__", None) == _rules.__name__ and \
        getattr(fn, "__qualname__", "") == f"{name}.<locals>.{getattr(fn, '__name__', '')}"


def _chain_members(rule: _rules.GradientTransformation) -> tuple[Any, ...] | None:
    """Return the rules composed by ``rules.chain(...)`` (its ``spec``), else None."""
    spec = getattr(rule, "spec", None)
    if not isinstance(spec, dict) or spec.get("name") != "chain" \
            or not _rules_fn(getattr(rule, "update", None), "chain"):
        return None
    members = spec.get("transforms")
    return members if isinstance(members, tuple) else None


def base_rule(rule: _rules.GradientTransformation) -> tuple[_rules.GradientTransformation, bool]:
    """``(rule, False)`` for a bare rule; ``(first, True)`` for ``chain(first, skip_nonfinite())``.

    ``chain(r, skip_nonfinite())`` takes the steps of ``r`` exactly: ``skip_nonfinite``
    changes only a step with a NaN/inf entry, and such a step makes the new θ non-finite
    (or beyond a finite ``max_abs_theta``), which the compiled loop never takes: it hands
    that step to :meth:`QLearning.step`, which runs the real chain (and counts the skip in
    its :class:`~lqmpc.learning.rules.SkipState`). Any other chain is returned unchanged
    (and then rejected by :func:`rule_spec`).
    """
    members = _chain_members(rule)
    if members is not None and len(members) == 2 and \
            isinstance(members[1], _rules.GradientTransformation) and \
            (members[1].spec or {}).get("name") == "skip_nonfinite" and \
            _rules_fn(members[1].update, "skip_nonfinite") \
            and _rules_fn(members[1].init, "skip_nonfinite") and \
            isinstance(members[0], _rules.GradientTransformation):
        return members[0], True
    return rule, False


def rule_spec(rule: _rules.GradientTransformation) -> tuple[int, float, float, float, float]:
    """``(kind, learning_rate, beta, averaging, growth)`` of a ``newton``/``sgd`` rule.

    ``kind`` is 1 for :func:`~lqmpc.learning.rules.newton`, 0 for
    :func:`~lqmpc.learning.rules.sgd`; the hyper-parameters are the rule's ``spec``. The
    rule may be bare or chained with :func:`~lqmpc.learning.rules.skip_nonfinite` alone
    (``rules.chain(rules.sgd(α), rules.skip_nonfinite())``, see :func:`base_rule`).
    """
    rule = base_rule(rule)[0]
    spec = getattr(rule, "spec", None)
    upd = getattr(rule, "update", None)
    name = spec.get("name") if isinstance(spec, dict) else None
    if name not in ("newton", "sgd") or not _rules_fn(upd, name):
        raise _unsupported("this rule", "only rules.newton(...) and rules.sgd(...), bare or "
                           "as rules.chain(<that rule>, rules.skip_nonfinite()); not other "
                           "chained or custom rules")
    lr = spec["learning_rate"]
    if callable(lr):
        raise _unsupported("a learning-rate schedule", "pass a constant learning_rate")
    if name == "newton":
        return (1, float(lr), float(spec["beta"]), float(spec["averaging"]),
                float(spec["growth"]))
    return 0, float(lr), 0.0, 0.0, 1.0


def check_compiled(agent: QLearning) -> None:
    """Raise if ``agent``'s configuration is outside what the compiled loop implements.

    Raises
    ------
    MissingDependencyError
        numba is not installed.
    ParameterError
        The argument named in the message is not supported (use ``backend="python"``).
    """
    check_numba()
    if not hasattr(agent, "on_policy"):  # not a QLearning agent
        raise _unsupported(type(agent).__name__, "only QLearning and lstd_q_learning agents")
    check_scheme(agent.mpc)
    if getattr(agent, "replay", None) is not None:
        raise _unsupported("replay", "no experience replay")
    if not agent.on_policy:
        _check_batch(agent)
    if explore_spec(agent.exploration) is None:
        raise _unsupported(f"exploration={agent.exploration.name!r}",
                           "only no_exploration(), epsilon_greedy(...) and gaussian(...) of "
                           "lqmpc.learning.exploration")
    if callable(agent.second_order):
        raise _unsupported("second_order=<callable>", "only second_order=True/False")
    kind = rule_spec(agent.rule)[0]
    if kind == 1 and not agent.second_order:
        raise _unsupported("rules.newton without second_order=True",
                           "the Newton rule needs the TD Hessian")
    check_plant(agent.env)


def check_numba() -> None:
    """Raise MissingDependencyError (with a ``reason``) when numba is not installed."""
    if not _fk.HAVE_NUMBA:
        exc = MissingDependencyError(
            "backend='compiled' needs numba (pip install numba); use backend='python'")
        exc.reason = "numba is not installed (pip install numba)"  # type: ignore[attr-defined]
        raise exc


def check_scheme(mpc: Any) -> None:
    """Raise ParameterError unless ``mpc`` is a scheme whose QP the compiled loops assemble."""
    if type(mpc) is not LinearMPC:
        raise _unsupported(f"mpc={type(mpc).__name__}", "only a LinearMPC (no tree schemes)")
    if getattr(mpc, "general", None) is not None:
        raise _unsupported(
            "the general terms of LinearMPC (stage rows, terminal sets, rates, per-stage or "
            "hard bounds, per-solve parameters p)",
            "the compiled loop implements the default QP only and would ignore them")
    if mpc.form != "condensed" or type(mpc.builder) is not CondensedBuilder:
        raise _unsupported(f"form={mpc.form!r}", "only form='condensed'")
    if mpc.prestabilize is not None:
        raise _unsupported("prestabilize", "only the plain condensed form")
    b = mpc.builder
    if b.has_w_quad:
        raise _unsupported("w2/w2_f > 0", "only ℓ1 slack penalties")
    if b.n_sigma == 0:
        raise _unsupported("a scheme without state bounds", "the solver assumes slack rows")


def check_plant(env: Any) -> None:
    """Raise ParameterError unless ``env`` is a plant the compiled loops step themselves."""
    cls = type(env)
    if not isinstance(env, LinearSystemEnv) or env.compiled_plant() is None:
        why = ("only an unwrapped LinearSystemEnv (e.g. PaperLinearSystem) with its own step "
               "and the quadratic (Q, R) stage cost")
        raise _unsupported(f"env={cls.__name__}", why)


def _check_batch(agent: QLearning) -> None:
    """Refuse a batch mode (``eq:Qlearning:OffPolicy``) the loop does not implement."""
    strategy = agent.update_strategy
    if strategy.hook != "step":
        raise _unsupported(f"update_strategy={strategy!r}",
                           "batch mode only every N steps (hook='step')")
    if agent.line_search is not None:
        raise _unsupported("line_search", "batch mode without a line search")
    bm = agent.behaviour_mpc
    same = type(bm) is LinearMPC and bm.form == agent.mpc.form \
        and type(bm.builder) is CondensedBuilder and bm.prestabilize is None
    if same:
        mine, theirs = _mpc_arrays(agent.mpc), _mpc_arrays(bm)
        same = len(mine) == len(theirs) and all(
            np.shape(x) == np.shape(y) and np.array_equal(x, y)
            for x, y in zip(mine, theirs, strict=True))
    if not same:
        raise _unsupported("this behaviour_mpc",
                           "batch mode needs a behaviour MPC of the same structure as mpc "
                           "(the default clone, or an equal scheme)")


def _mpc_arrays(mpc: LinearMPC) -> tuple[Any, ...]:
    """Return the arrays of ``mpc`` the loop reads besides θ (they define its QP structure)."""
    b = mpc.builder
    return (b.gpow, b.disc_f, mpc.x_lb, mpc.x_ub, b.rows_x, b.row_state, b.row_stage,
            b.w_lin, b.w_quad, b.lb_template, b.ub_template, b.consts_template, mpc.u_lb,
            mpc.u_ub, mpc.w, mpc.w2, mpc.horizon, mpc.tol, int(mpc.constrain_x0),
            b.n_u, b.n_sigma, b.has_w_quad)


def explore_spec(exploration: Any) -> tuple[int, float, Array] | None:
    """``(kind, ε, σ)`` of an exploration the loop runs, else None.

    ``kind``: 0 for :func:`~lqmpc.learning.exploration.no_exploration`, 1 for
    :func:`~lqmpc.learning.exploration.epsilon_greedy`, 2 for
    :func:`~lqmpc.learning.exploration.gaussian` (recognised by their ``sample`` function
    and its ``spec``; a custom strategy of the same name is not one of them).
    """
    fn = getattr(exploration, "sample", None)
    spec = getattr(fn, "spec", None)
    kinds = {"none": ("no_exploration", 0), "epsilon-greedy": ("epsilon_greedy", 1),
             "gaussian": ("gaussian", 2)}
    if not isinstance(spec, dict) or spec.get("name") not in kinds \
            or getattr(fn, "__module__", None) != _exploration.__name__:
        return None
    maker, kind = kinds[spec["name"]]
    if getattr(fn, "__qualname__", "") != f"{maker}.<locals>.sample":
        return None
    return kind, float(spec.get("epsilon", 1.0)), np.asarray(spec.get("scale", 0.0), float)


def draw_exploration(spec: tuple[int, float, Array], rng: np.random.Generator, k: int,
                     nu: int) -> tuple[NDArray[np.uint8], Array]:
    """Draw the exploration of ``k`` steps from ``rng`` as ``sample`` would draw them.

    Returns ``(flag, d)``: ``flag[i]`` whether the action planned at step ``i`` explores and
    ``d[i] = σ e_i`` its perturbation (``a = sat(u0⋆ + d[i])``). ε-greedy draws one uniform
    per step and ``e ~ N(0, I)`` when it explores; Gaussian draws ``e`` every step (one
    block draw: the same numbers as ``k`` draws of shape ``(nu,)``).
    """
    kind, eps, sc = spec
    flag = np.zeros(k, np.uint8)
    d = np.zeros((k, nu))
    if kind == 2:
        d[:] = sc * rng.standard_normal((k, nu))
        flag[:] = 1
    elif kind == 1:
        for i in range(k):
            if rng.random() < eps:
                d[i] = sc * rng.standard_normal(nu)
                flag[i] = 1
    return flag, d


class _Static(dict):
    """The arrays of the compiled loop that do not change during a run."""


def theta_layout(agent: Any) -> tuple[Array, NDArray[np.int64], NDArray[np.int64],
                                      NDArray[np.int64], NDArray[np.int64]]:
    """θ's arrays for the kernels: ``(full, src1, src2, offs, gidx)``.

    ``full``: every field of θ, flat (canonical order); its learnable entries are
    ``½(vec[src1] + vec[src2])`` (symmetrised, as ``unflatten`` does); ``offs``: the
    fields' offsets in ``full``; ``gidx``: the positions of ``vec``'s entries in ``full``.
    """
    mpc = agent.mpc
    th = agent.theta
    shapes = theta_shapes(mpc.nx, mpc.nu)
    sizes = [int(np.prod(sh)) if sh else 1 for sh in shapes.values()]
    offs = np.cumsum([0, *sizes]).astype(np.int64)
    full = np.concatenate([np.asarray(th.values[k], float).ravel() for k in THETA_FIELDS])
    src1 = np.full(full.size, -1, np.int64)
    src2 = np.full(full.size, -1, np.int64)
    gidx = []
    start = 0
    names = list(shapes)
    for k in th.learnable:  # θ's own flatten layout (canonical order, row-major)
        i = names.index(k)
        size = sizes[i]
        loc = np.arange(size).reshape(shapes[k] or (1,))
        src1[offs[i]:offs[i + 1]] = start + loc.ravel()
        sym = k in SYMMETRIC_FIELDS
        src2[offs[i]:offs[i + 1]] = start + (loc.T.ravel() if sym else loc.ravel())
        gidx.extend(range(offs[i], offs[i + 1]))
        start += size
    return full, src1, src2, offs, np.array(gidx, np.int64)


def _static(agent: QLearning) -> _Static:
    mpc = agent.mpc
    b = mpc.builder
    env = agent.env
    th = agent.theta
    nx, nu, N = mpc.nx, mpc.nu, mpc.horizon
    kind, lr, beta, averaging, growth = rule_spec(agent.rule)
    iconf = np.array([nx, nu, N, b.n_u, b.n_sigma, th.n_learnable, int(mpc.constrain_x0),
                      kind, int(agent.allow_subgradient)], np.int64)
    fconf = np.array([agent.gamma, mpc.tol, lr, beta, averaging, growth,
                      agent.max_abs_theta])
    return _Static(
        iconf=iconf, fconf=fconf,
        env=tuple(env.compiled_plant()),
        mpc=(b.gpow, b.disc_f, mpc.x_lb, mpc.x_ub, b.rows_x, b.row_state, b.row_stage,
             b.w_lin, b.w_quad, b.lb_template, b.ub_template, b.consts_template.copy(), mpc.u_lb,
             mpc.u_ub, mpc.w, mpc.w2),
        batch=(0, 0) if agent.on_policy else (int(agent.update_strategy.frequency),
                                              int(agent.update_strategy.skip_first)),
        theta=theta_layout(agent),
        key=(id(agent.rule), id(agent.env), id(mpc), th.learnable, id(agent.exploration)),
        chained=base_rule(agent.rule)[1],
        explore=explore_spec(agent.exploration),
    )


def _base_state(agent: QLearning) -> Any:
    """Return the sgd/newton rule's state inside ``agent._rule_state`` (see :func:`base_rule`)."""
    st = agent._rule_state
    if not base_rule(agent.rule)[1]:
        return st
    if not (isinstance(st, tuple) and len(st) == 2 and isinstance(st[1], SkipState)):
        raise ParameterError("the state of rules.chain(rule, rules.skip_nonfinite()) must be "
                             f"(rule state, SkipState); got {st!r}")
    return st[0]


def _rule_arrays(agent: QLearning, nl: int) -> tuple[NDArray[np.int64], Array, Array]:
    st = _base_state(agent)
    count = np.array([int(st.count)], np.int64)
    shift = np.array([float(getattr(st, "shift", 0.0))])
    hb = getattr(st, "hessian", None)
    Hbar = np.zeros((nl, nl)) if hb is None else np.array(hb, dtype=float)
    return count, shift, Hbar


def _plan_array(agent: QLearning) -> Array:
    plan = agent._plan
    if plan is not None and not isinstance(plan, np.ndarray):
        plan = plan.u
    if plan is None:
        return np.zeros(agent.mpc.horizon * agent.mpc.nu)
    return np.array(plan, dtype=float).ravel()


def fused_stats() -> dict[str, float]:
    """Zeroed counters of the compiled loop (``QLearning._fused_stats``; diagnostics only).

    ``compiled_steps``: steps taken by the loop; ``q_iterations``/``v_iterations``: active-set
    iterations of the Qθ/Vθ solves (including solves that were handed over); ``condensings``:
    per-θ QP assemblies; ``kernel_s``: wall time inside the loop (``perf_counter``).
    """
    return {"compiled_steps": 0, "q_iterations": 0, "v_iterations": 0, "condensings": 0,
            "kernel_s": 0.0}


def _block(agent: QLearning, st: _Static, k: int, nx: int, nu: int, nl: int) -> dict[str, Any]:
    """Run the compiled loop for at most ``k`` steps from the agent's state (not changed).

    Draws the block's noise from the plant's generator (the caller restores it).
    """
    noise = agent.env.draw_noise(k)
    xflag, xdelta = draw_exploration(st["explore"], agent._explore_state.rng, k, nu)
    aflag = np.array([agent._action_flags], np.int64)
    bconf = np.array([*st["batch"], agent._counts["steps"]], np.int64)
    bvec = np.array(agent._bvec, dtype=float)
    bprev = np.array(agent._bvec, dtype=float)
    s = np.array(agent._s, dtype=float)
    act = np.array(agent._action, dtype=float)
    vec = agent._vec.copy()
    plan = _plan_array(agent)
    count, shift, Hbar = _rule_arrays(agent, nl)
    w = agent._fused_warm.copy()
    counts = np.zeros(10, np.int64)
    rows = (np.empty((k, nx)), np.empty((k, nu)), np.empty(k), np.empty(k),
            np.empty(k, np.uint8), np.empty((k, nl)))
    t0 = time.perf_counter()
    n, _code = _fk.fused_q_learning(
        k, st["iconf"], st["fconf"], s, act, vec, plan, count, shift, Hbar, w.fx_v,
        w.pos_v, w.fx_q, w.pos_q, counts, *st["env"], noise, xflag, xdelta, aflag, bconf,
        bvec, bprev, *st["mpc"],
        *st["theta"], *rows)
    return {"n": int(n), "t": time.perf_counter() - t0, "theta": rows[5],
            "state": (s, act, vec, plan, count, shift, Hbar, w, counts, aflag, bvec, bprev),
            "rows": rows, "explored": xflag}


def run_compiled(agent: QLearning, steps: int, history: Any, callback: Any) -> None:
    """Take ``steps`` steps of ``agent`` with the compiled loop, recording into ``history``.

    ``callback(agent, record)`` is called once per step after each compiled block (with the
    agent at the block's end).
    """
    check_compiled(agent)
    st = getattr(agent, "_fused_static", None)
    key = (id(agent.rule), id(agent.env), id(agent.mpc), agent.theta.learnable,
           id(agent.exploration))
    if st is None or st["key"] != key:
        st = _static(agent)
        agent._fused_static = st
    b = agent.mpc.builder
    if agent._fused_warm is None:
        agent._fused_warm = FusedWarmStart.cold(b.n_u, b.n_sigma)
    env = agent.env
    nx, nu = agent.mpc.nx, agent.mpc.nu
    nl = agent.theta.n_learnable
    guard = agent._guard
    done = 0
    while done < steps:
        k = min(steps - done, _BLOCK)
        if env.max_episode_steps is not None:  # the truncating step is the Python path's
            k = min(k, env.max_episode_steps - env.elapsed_steps - 1)
        n = 0
        if k > 0:
            rng_state = env.np_random.bit_generator.state
            xrng = agent._explore_state.rng
            xrng_state = xrng.bit_generator.state
            out = _block(agent, st, k, nx, nu, nl)
            n, t_kernel = out["n"], out["t"]
            if n and guard.active:
                # a step a safeguard would change or refuse is the Python path's: take the
                # block again up to that step (the loop is deterministic given its inputs)
                i = guard.first_refused(agent._vec, out["theta"][:n])
                if i is not None:
                    env.np_random.bit_generator.state = rng_state
                    xrng.bit_generator.state = xrng_state
                    out = _block(agent, st, i, nx, nu, nl) if i else {"n": 0, "t": 0.0}
                    n, t_kernel = out["n"], t_kernel + out["t"]
                    k = i + 1  # n < k: the Python path takes step i
            if n < k:  # the draws of the untaken steps go back to the generators
                env.np_random.bit_generator.state = rng_state
                env.draw_noise(n)
                xrng.bit_generator.state = xrng_state
                draw_exploration(st["explore"], xrng, n, nu)
            if n:
                s, act, vec, plan, count, shift, Hbar, w, counts, aflag, bvec, bprev = \
                    out["state"]
                out_s, out_a, out_L, out_td, out_flags, out_theta = out["rows"]
                agent._s = s
                agent._action = act
                before = out_theta[n - 2] if n >= 2 else agent._vec
                agent._prev = (before, agent._theta.unflatten(before))  # to revert to
                agent._vec = vec
                agent._theta = agent._theta.unflatten(vec)
                agent._plan = plan.reshape(agent.mpc.horizon, nu)
                agent._plan_index = 1
                # the loop's actions come from verified solves (no fallback), explored or not
                agent._action_flags = int(aflag[0])
                xs = agent._explore_state
                agent._explore_state = xs._replace(moves=xs.moves + int(out["explored"][:n].sum()))
                rs = _base_state(agent)
                if isinstance(rs, NewtonState):
                    rs = NewtonState(int(count[0]), Hbar.copy() if st["fconf"][4] > 0 else None,
                                     float(shift[0]))
                elif isinstance(rs, ScaleState):
                    rs = ScaleState(int(count[0]))
                # chain(rule, skip_nonfinite()): the loop never skips, its counter stays
                agent._rule_state = (rs, agent._rule_state[1]) if st["chained"] else rs
                agent._fused_warm = w
                c = agent._counts
                c["updates"] += int(counts[0])
                c["skipped_updates"] += int(counts[1])
                c["subgradients"] += int(counts[2])
                c["steps"] += int(counts[3])
                c["explored"] += int(counts[7])
                if counts[9]:  # batch mode: θ_b ← θ̃ (the last replacement's θ_b before it)
                    c["replacements"] += int(counts[9])
                    agent._bprev = (bprev, agent._theta.unflatten(bprev))
                    agent._bvec = bvec
                    agent._btheta = agent._theta.unflatten(bvec)
                c["fallback_actions"] += int(counts[8])
                fs = agent._fused_stats
                fs["compiled_steps"] += n
                fs["q_iterations"] += int(counts[4])
                fs["v_iterations"] += int(counts[5])
                fs["condensings"] += int(counts[6])
                fs["kernel_s"] += t_kernel
                env.advance(s, n)
                extend = getattr(history, "extend", None)  # History, ChunkedHistory
                if callable(extend):  # one block copy
                    extend(out_s[:n], out_a[:n], out_L[:n], out_td[:n], out_flags[:n],
                           out_theta[:n])
                else:  # a recorder with only record() takes the steps one by one
                    for i in range(n):
                        history.record(StepRecord(out_s[i], out_a[i], float(out_L[i]),
                                                  float(out_td[i]), int(out_flags[i])),
                                       out_theta[i])
                if callback is not None:
                    for i in range(n):
                        callback(agent, StepRecord(out_s[i], out_a[i], float(out_L[i]),
                                                   float(out_td[i]), int(out_flags[i])))
            done += n
        if done < steps and (n < k or k <= 0):
            agent._fused_python_steps += 1
            rec = agent.step()  # the Python path takes this step (and raises if it must)
            history.record(rec, agent._vec)
            if callback is not None:
                callback(agent, rec)
            done += 1
