r"""The compiled backend of :class:`~lqmpc.learning.DPGActorCritic` (``backend="compiled"``).

The steps between two actor steps run in one numba call
(:func:`lqmpc.kernels.fused_dpg.fused_dpg`): θ is fixed there, so its condensed QP is
assembled once, and each step is the plant step of :class:`lqmpc.envs.LinearSystemEnv`, the
solve of ``πθ(s_{k+1})`` by the warm-started active-set solver with the KKT verification of
:class:`lqmpc.LinearMPC`, ``J = ∇θπθ(s_{k+1})`` (``eq:dpolicy_dtheta``) from the condensed
KKT system on its active set, and the exploration of the next action. The plant noise is drawn
from the plant's generator in blocks (as :mod:`lqmpc.learning.compiled` does), the
Ornstein–Uhlenbeck or Gaussian ``ξ`` from the agent's exploration generator, one
``standard_normal(nu)`` per planned action as ``sample`` draws it, so the same seed gives the
same noise; the draws of steps the loop does not take go back to the generators.

The :class:`~lqmpc.learning.LSTDCritic`'s samples ``(φ(s), φ(s'), ψ, L, J, φ₁(s), a − πθ(s))``
are built from the block's outputs with the operations of its ``observe`` and appended to its
batch; at a step where the actor is due the loop stops after the plant step and the agent's
own code takes the rest of that step (``DPGActorCritic._actor_update``: the critic's fit,
the natural or gradient step, the rule, the safeguards); the next block starts by planning
the action with the new θ. Any rule, safeguard and actor step is therefore the Python path's.

A plan the loop cannot make exactly as the Python path would — a solve the active-set solver
cannot verify, a singular KKT matrix, a θ whose QP cannot be condensed — is made by the
Python path (``DPGActorCritic._plan_next``, with its solver, fallbacks, counters and
reverts), and a step that starts without a plan of the agent's own, or that ends an
episode, is taken by :meth:`DPGActorCritic.step`. The loop then continues compiled.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ParameterError
from ..kernels import fused_dpg as _fd
from . import compiled as _compiled
from . import exploration as _exploration
from .exploration import ExplorationState, NoiseState
from .history import StepRecord

__all__ = ["check_compiled", "run_compiled", "exploration_spec"]

#: an agent of :class:`lqmpc.learning.DPGActorCritic` (not imported: it imports this module)
DPGAgent = Any

Array = NDArray[np.float64]

#: Most steps per compiled block.
_BLOCK = 4096

_DPG_MODULE = "lqmpc.learning.dpg"


def _unsupported(argument: str, why: str) -> ParameterError:
    return _compiled._unsupported(argument, why)


def _dpg_fn(fn: Any, name: str) -> bool:
    """Whether ``fn`` is the function ``name`` of :mod:`lqmpc.learning.dpg`."""
    return getattr(fn, "__module__", None) == _DPG_MODULE and \
        getattr(fn, "__qualname__", None) == name


def exploration_spec(exploration: Any) -> tuple[int, Array, float] | None:
    """``(kind, σ, κ)`` of an exploration the loop runs, else None.

    ``kind`` 0: :func:`~lqmpc.learning.exploration.no_exploration`; 1:
    :func:`~lqmpc.learning.exploration.ornstein_uhlenbeck` (``κ = 1 − θ``) or
    :func:`~lqmpc.learning.exploration.gaussian` (``κ = 0``: ``e = 0·e + σξ = σξ`` exactly).
    """
    fn = getattr(exploration, "sample", None)
    spec = getattr(fn, "spec", None)
    makers = {"none": "no_exploration", "gaussian": "gaussian",
              "ornstein-uhlenbeck": "ornstein_uhlenbeck"}
    if not isinstance(spec, dict) or spec.get("name") not in makers \
            or getattr(fn, "__module__", None) != _exploration.__name__ \
            or getattr(fn, "__qualname__", "") != f"{makers[spec['name']]}.<locals>.sample":
        return None
    if spec["name"] == "none":
        return 0, np.zeros(1), 0.0
    keep = 1.0 - spec["theta"] if spec["name"] == "ornstein-uhlenbeck" else 0.0
    return 1, np.asarray(spec["scale"], float), float(keep)


def check_compiled(agent: DPGAgent) -> None:
    """Raise if ``agent``'s configuration is outside what the compiled DPG loop implements.

    Raises
    ------
    MissingDependencyError
        numba is not installed.
    ParameterError
        The argument named in the message is not supported (use ``backend="python"``).
    """
    _compiled.check_numba()
    critic = getattr(agent, "critic", None)
    if critic is None:
        raise _unsupported(type(agent).__name__, "only DPGActorCritic agents")
    _compiled.check_scheme(agent.mpc)
    if type(critic).__module__ != _DPG_MODULE or type(critic).__name__ != "LSTDCritic":
        raise _unsupported(f"critic={type(critic).__name__}",
                           "only the LSTDCritic (the compatible critic updates every step)")
    if not _dpg_fn(critic.features, "quadratic_features") or \
            not _dpg_fn(critic.advantage_features, "affine_features"):
        raise _unsupported("custom critic features",
                           "only quadratic_features and affine_features of lqmpc.learning.dpg")
    if agent.update_strategy.hook != "step":
        raise _unsupported(f"update_strategy={agent.update_strategy!r}",
                           "actor steps only every N steps (hook='step')")
    if agent.line_search is not None:
        raise _unsupported("line_search", "the line search evaluates θ on copies of the plant")
    if not agent.allow_subgradient:
        raise _unsupported("allow_subgradient=False", "the loop differentiates weak points")
    if exploration_spec(agent.exploration) is None:
        raise _unsupported(f"exploration={agent.exploration.name!r}",
                           "only no_exploration(), gaussian(...) and ornstein_uhlenbeck(...) "
                           "of lqmpc.learning.exploration")
    _compiled.check_plant(agent.env)


def _static(agent: DPGAgent) -> dict[str, Any]:
    mpc = agent.mpc
    b = mpc.builder
    kind, scale, keep = exploration_spec(agent.exploration)
    full, src1, src2, offs, _ = _compiled.theta_layout(agent)
    return {
        "env": tuple(agent.env.compiled_plant()),
        "mpc": (b.gpow, b.disc_f, mpc.x_lb, mpc.x_ub, b.rows_x, b.row_state, b.row_stage,
                b.w_lin, b.w_quad, b.lb_template, b.ub_template, b.consts_template.copy(),
                mpc.u_lb, mpc.u_ub),
        "theta": (full, src1, src2, offs,
                  np.asarray(agent.theta.flat_index(), np.int64)),
        "explore": (kind, np.ascontiguousarray(np.broadcast_to(scale, (mpc.nu,)), float),
                    keep),
        "key": _key(agent),
    }


def _key(agent: DPGAgent) -> tuple:
    return (id(agent.env), id(agent.mpc), agent.theta.learnable, id(agent.exploration),
            agent.update_strategy)


def _rows(critic: Any, out: dict[str, Any], n: int, s_end: Array, gamma: float) -> Array:
    """Append the block's first ``n`` samples to the critic's batch; return their TD errors.

    The operations of :meth:`LSTDCritic.observe` (``φ``, ``φ₁``, ``ψ = (a − π) ⊗ φ₁``),
    row by row the same numbers; the TD error of the last fit row by row (its dot products
    summed in numpy's order, not BLAS's: equal to rounding, whatever the block's length).
    """
    S = out["s"][:n]
    Sn = np.vstack([out["s"][1:n], s_end[None]])
    nx = S.shape[1]
    iu, ju = np.triu_indices(nx)

    def phi(X: Array) -> Array:
        F = np.empty((X.shape[0], 1 + nx + iu.size))
        F[:, 0] = 1.0
        F[:, 1:1 + nx] = X
        np.multiply(X[:, iu], X[:, ju], out=F[:, 1 + nx:])
        return F

    Ph, PhN = phi(S), phi(Sn)
    Ph1 = np.hstack([np.ones((n, 1)), S])
    E = out["a"][:n] - out["pi"][:n]
    Psi = (E[:, :, None] * Ph1[:, None, :]).reshape(n, -1)
    L = out["L"][:n]
    critic._gamma = gamma
    if critic.v is None:
        tau = np.full(n, np.nan)
    else:
        v, w = critic.v, critic.w
        tau = L + (PhN * (gamma * v)).sum(axis=1) - (Ph * v).sum(axis=1) - (Psi * w).sum(axis=1)
    J = out["J"]
    critic._rows.extend(zip(Ph, PhN, Psi, L.tolist(), J[:n], Ph1, E, strict=True))
    return tau


def _until_due(agent: DPGAgent) -> int:
    """Return the steps from the agent's count to the next one at which the actor is due (≥ 1)."""
    strategy = agent.update_strategy
    c, f, sk = agent._counts["steps"], strategy.frequency, strategy.skip_first
    m = max(1, -(-(c + 1 - sk) // f))  # the due steps are sk + f·m, m ≥ 1
    return sk + f * m - c


def _block(agent: DPGAgent, st: dict[str, Any], k: int, plan_first: bool) -> dict[str, Any]:
    """Run the loop for at most ``k`` steps from the agent's state (the agent not changed)."""
    mpc = agent.mpc
    nx, nu, nl = mpc.nx, mpc.nu, agent.theta.n_learnable
    b = mpc.builder
    kind, scale, keep = st["explore"]
    noise = agent.env.draw_noise(k)
    xs = agent._explore_state
    xi = xs.rng.standard_normal((k + 1, nu)) if kind else np.zeros((k + 1, nu))
    e = getattr(xs, "noise", None)
    e = np.zeros(nu) if e is None else np.array(e, dtype=float)
    iconf = np.array([nx, nu, b.n_u, b.n_sigma, agent._counts["steps"],
                      agent.update_strategy.frequency, agent.update_strategy.skip_first, kind,
                      agent._action_flags], np.int64)
    fconf = np.array([mpc.tol, keep])
    s = np.array(agent._s, dtype=float)
    act = np.array(agent._action, dtype=float)
    pi = np.zeros(nu) if agent._pi is None else np.array(agent._pi, dtype=float)
    J = np.zeros((nl, nu)) if agent._J is None else np.array(agent._J, dtype=float)
    plan = _compiled._plan_array(agent)
    w = agent._fused_warm.copy()
    counts = np.zeros(8, np.int64)
    out = {"s": np.empty((k, nx)), "a": np.empty((k, nu)), "L": np.empty(k),
           "pi": np.empty((k, nu)), "J": np.empty((k, nl, nu)), "flags": np.empty(k, np.uint8)}
    t0 = time.perf_counter()
    n, code = _fd.fused_dpg(
        k, int(plan_first), iconf, fconf, s, act, e, pi, J, agent._vec, plan, w.fx_v, w.pos_v,
        counts, *st["env"], noise, xi, scale, *st["mpc"], *st["theta"], out["s"], out["a"],
        out["L"], out["pi"], out["J"], out["flags"])
    out.update(n=int(n), code=int(code), t=time.perf_counter() - t0, s_end=s, act=act, e=e,
               pi_end=pi, J_end=J, plan=plan, warm=w, counts=counts, applied=int(iconf[8]),
               explore_kind=kind)
    return out


def _restore_draws(agent: DPGAgent, st: dict[str, Any], states: tuple, n: int,
                   plans: int, k: int) -> None:
    """Give the draws of the steps and plans the block did not take back to the generators."""
    env = agent.env
    rng = agent._explore_state.rng
    if n < k:
        env.np_random.bit_generator.state = states[0]
        env.draw_noise(n)
    if st["explore"][0] and plans < k + 1:
        rng.bit_generator.state = states[1]
        if plans:
            rng.standard_normal((plans, agent.mpc.nu))


def _adopt_block(agent: DPGAgent, out: dict[str, Any], n: int, due: bool) -> None:
    """Write the block's state into the agent (its last step still open when ``due``)."""
    c = agent._counts
    cnt = out["counts"]
    c["steps"] += int(cnt[0]) - int(due)  # the actor's step counts the due step
    c["explored"] += int(cnt[1])
    c["fallback_actions"] += int(cnt[4])
    plans = int(cnt[2])
    if plans or out["code"] == _fd.DPG_DONE:
        agent._pi = out["pi_end"]
        agent._J = out["J_end"]
        agent._action = out["act"]
        agent._plan = out["plan"].reshape(agent.mpc.horizon, agent.mpc.nu)
        agent._plan_index = 1
        agent._action_flags = out["applied"]
        xs = agent._explore_state
        if isinstance(xs, NoiseState) and plans:
            agent._explore_state = NoiseState(xs.rng, xs.moves + plans, out["e"].copy(), 0)
        elif plans and out["explore_kind"]:
            agent._explore_state = ExplorationState(xs.rng, xs.moves + plans)
    agent._fused_warm = out["warm"]
    fs = agent._fused_stats
    fs["compiled_steps"] += n
    fs["v_iterations"] += int(cnt[3])
    fs["condensings"] += int(cnt[6])
    fs["kernel_s"] += out["t"]
    if n:
        agent._s = out["s_end"]
        agent.env.advance(out["s_end"], n)


def run_compiled(agent: DPGAgent, steps: int, history: Any, callback: Any) -> None:
    """Take ``steps`` steps of ``agent`` with the compiled loop, recording into ``history``.

    ``callback(agent, record)`` is called once per step after each compiled block.
    """
    check_compiled(agent)
    st = getattr(agent, "_fused_static", None)
    if st is None or st["key"] != _key(agent):
        st = _static(agent)
        agent._fused_static = st
    b = agent.mpc.builder
    if agent._fused_warm is None:
        agent._fused_warm = _compiled.FusedWarmStart.cold(b.n_u, b.n_sigma)
    env = agent.env
    done = 0
    pending: list[Any] | None = None  # [s, a, L, tau, flags] of a step whose plan is open

    def emit(recs: list[StepRecord], thetas: Array | None) -> None:
        for i, rec in enumerate(recs):
            history.record(rec, agent._vec if thetas is None else thetas[i])
            if callback is not None:
                callback(agent, rec)

    while done < steps or pending is not None:
        # the block ends at the next actor step: no draws, no outputs past it
        k = min(steps - done, _BLOCK, _until_due(agent))
        if env.max_episode_steps is not None:  # the truncating step is the Python path's
            k = min(k, env.max_episode_steps - env.elapsed_steps - 1)
        k = max(k, 0)
        if pending is None and (k == 0 or agent._pi is None or agent._J is None):
            agent._fused_python_steps += 1
            emit([agent.step()], None)
            done += 1
            continue
        states = (env.np_random.bit_generator.state,
                  agent._explore_state.rng.bit_generator.state)
        out = _block(agent, st, k, pending is not None)
        n, code = out["n"], out["code"]
        _restore_draws(agent, st, states, n, int(out["counts"][2]), k)
        if code == _fd.DPG_STEP_PYTHON:  # θ's QP: the Python path takes the step
            agent._fused_python_steps += 1
            emit([agent.step()], None)
            done += 1
            continue
        due = code == _fd.DPG_DUE
        taus = _rows(agent.critic, out, n, out["s_end"], agent.gamma) if n else np.zeros(0)
        _adopt_block(agent, out, n, due)
        if pending is not None:
            if n == 0 and code == _fd.DPG_PLAN_PYTHON:
                agent._fused_python_steps += 1
                pending[4] = agent._plan_next(agent._s, pending[4], False)
            emit([StepRecord(*pending)], None)
            pending = None
        flags = out["flags"]
        open_last = n and code != _fd.DPG_DONE
        m = n - int(bool(open_last))
        if m:
            vec = np.broadcast_to(agent._vec, (m, agent._vec.size))
            extend = getattr(history, "extend", None)
            if callable(extend):
                extend(out["s"][:m], out["a"][:m], out["L"][:m], taus[:m], flags[:m], vec)
                recs = None
            else:
                recs = [StepRecord(out["s"][i], out["a"][i], float(out["L"][i]),
                                   float(taus[i]), int(flags[i])) for i in range(m)]
                emit(recs, vec)
            if callback is not None and recs is None:
                for i in range(m):
                    callback(agent, StepRecord(out["s"][i], out["a"][i], float(out["L"][i]),
                                               float(taus[i]), int(flags[i])))
        done += n
        if open_last:
            i = n - 1
            pending = [out["s"][i].copy(), out["a"][i].copy(), float(out["L"][i]),
                       float(taus[i]), int(flags[i])]
            if due:
                pending[4] = agent._actor_update(pending[4], False)
            else:  # the plan after this step is the Python path's
                agent._fused_python_steps += 1
                pending[4] = agent._plan_next(agent._s, pending[4], False)
                emit([StepRecord(*pending)], None)
                pending = None
