"""The compiled backend of QLearning: its active-set QP solver and the fused loop.

References: DAQP through :class:`lqmpc.LinearMPC` (verified KKT points) for the solver, the
Python path (``backend="python"``) for the loop. The learning run is chaotic (a one-ulp
change of θ grows about tenfold every ten steps), so the loop is compared with the Python
path over the first steps only, at a tolerance that the Python path perturbed by one ulp
meets too.
"""

from __future__ import annotations

import numpy as np
import pytest

from lqmpc.envs import PaperLinearSystem, paper_noise
from lqmpc.examples import mpcrl_linear_mpc, paper_linear_mpc
from lqmpc.exceptions import MissingDependencyError, ParameterError
from lqmpc.experiments.serialize import from_data, to_data
from lqmpc.kernels import activeset as fas
from lqmpc.kernels import condense as fcd
from lqmpc.kernels import fused as fk
from lqmpc.kernels import kkt as fkkt
from lqmpc.learning import (
    QLearning,
    UpdateStrategy,
    compiled,
    exploration,
    lstd_q_learning,
    rules,
)

pytestmark = pytest.mark.skipif(not fk.HAVE_NUMBA, reason="the compiled backend needs numba")

SEED = 228341314


def _as_data(state):
    """The state as a checkpoint stores it: plain data and arrays, rebuilt (no pickle)."""
    return from_data(*to_data(state))


def _agent(backend: str, preset: str = "mpcrl", **kw) -> QLearning:
    if preset == "mpcrl":
        mpc, theta = mpcrl_linear_mpc()
        agent = lstd_q_learning(PaperLinearSystem(cost="mpcrl"), mpc, theta,
                                learning_rate=5e-2, backend=backend, **kw)
    else:
        mpc, theta = paper_linear_mpc()
        agent = QLearning(PaperLinearSystem(), mpc, theta, rules.sgd(1e-4), backend=backend,
                          **kw)
    agent.reset(seed=SEED)
    return agent


# ---------------------------------------------------------------------- the QP solver


@pytest.mark.parametrize("preset", [mpcrl_linear_mpc, paper_linear_mpc])
def test_solver_matches_daqp(preset):
    """Value, inputs and every multiplier equal DAQP's verified solution (cold and warm)."""
    mpc, theta = preset()
    b = mpc.builder
    rng = np.random.default_rng(1)
    fx = pos = None
    for trial in range(120):
        th = theta.unflatten(theta.flatten() + 0.05 * rng.standard_normal(theta.n_learnable))
        s = rng.uniform([-0.3, -1.2], [1.3, 1.2])
        a = np.array([rng.uniform(-1, 1)]) if trial % 2 else None
        ref = mpc.value(s, th) if a is None else mpc.action_value(s, a, th)
        assert ref.success
        data = mpc._data(th)
        vec = b.vectors(data, s, a)
        warm = trial % 3 == 0 and fx is not None
        st, it, z, y = fas.solve_condensed_qp(
            data.P, data.C, vec.q, vec.lo_all, vec.hi_all, b.n_u, b.n_sigma,
            fx if warm else None, pos if warm else None)
        assert st == fas.AS_OPTIMAL and it >= 1
        np.testing.assert_allclose(z, ref._z, atol=1e-10)  # the QP has a unique solution
        np.testing.assert_allclose(y, ref._y, atol=1e-9)  # unique unless degenerate
        res, _, quad = fkkt.kkt_dense(data.P, data.C, vec.q, vec.lo_all, vec.hi_all,
                                        vec.eq_all, z, y, b.n, mpc.tol)
        assert res < 1e-12
        st0 = b.stage0(th, s)
        assert quad + vec.const + st0[3] == pytest.approx(ref.value, rel=1e-12, abs=1e-12)
        fx = np.zeros(b.n_u, np.int64)
        pos = fas.default_pos(vec.lo_all, vec.hi_all, b.n_u, b.n_sigma)


def test_solver_degenerate_and_crossed_bounds():
    """A state exactly on a bound (weakly active) and crossed bounds (x̲ > x̄) still verify."""
    mpc, theta = mpcrl_linear_mpc()
    b = mpc.builder
    cases = [
        (theta, np.array([0.0, 0.0]), None),  # x1 on its lower bound, zero input
        (theta.replace(x_lb=[0.6, 0.0], x_ub=[-0.7, 0.0]), np.array([0.3, 0.1]), None),
        (theta, np.array([0.2, 0.1]), np.array([1.0])),  # u0 = a on the input bound
    ]
    for th, s, a in cases:
        ref = mpc.value(s, th) if a is None else mpc.action_value(s, a, th)
        data = mpc._data(th)
        vec = b.vectors(data, s, a)
        st, _, z, y = fas.solve_condensed_qp(data.P, data.C, vec.q, vec.lo_all, vec.hi_all,
                                            b.n_u, b.n_sigma)
        assert st == fas.AS_OPTIMAL
        res, _, quad = fkkt.kkt_dense(data.P, data.C, vec.q, vec.lo_all, vec.hi_all,
                                        vec.eq_all, z, y, b.n, mpc.tol)
        assert res < 1e-12
        np.testing.assert_allclose(z, ref._z, atol=1e-10)
        assert quad + vec.const + b.stage0(th, s)[3] == pytest.approx(ref.value, abs=1e-12)


def test_solver_failure_status():
    """Too few iterations or a dependent working set is a status, never a wrong point."""
    mpc, theta = mpcrl_linear_mpc()
    b = mpc.builder
    # x̲ = x̄ for x1 (every x1 row a kink at the same point): the primal active-set phase
    # meets a numerically dependent working set; reported, the loop hands the step over
    th = theta.replace(x_lb=[0.5, 0.0], x_ub=[-0.5, 0.0])
    data = mpc._data(th)
    vec = b.vectors(data, np.array([0.5, 0.0]), None)
    st, _, z, y = fas.solve_condensed_qp(data.P, data.C, vec.q, vec.lo_all, vec.hi_all,
                                        b.n_u, b.n_sigma)
    if st == fas.AS_OPTIMAL:  # pragma: no cover - would be an improvement of the solver
        res = fkkt.kkt_dense(data.P, data.C, vec.q, vec.lo_all, vec.hi_all, vec.eq_all,
                               z, y, b.n, mpc.tol)[0]
        assert res < 1e-12
    else:
        assert st == fas.AS_SINGULAR
    data = mpc._data(theta)
    vec = b.vectors(data, np.array([-0.5, 1.1]), None)  # far from the cold guess
    st, it, _, _ = fas.solve_condensed_qp(data.P, data.C, vec.q, vec.lo_all, vec.hi_all,
                                         b.n_u, b.n_sigma, max_iter=1, n_repair=1)
    assert st == fas.AS_MAX_ITER and it == 1


def _loop_qp(preset, theta_vec):
    """The fused loop's per-θ inputs, and its condensed QP in work arrays."""
    mpc, theta = preset()
    env = PaperLinearSystem(cost="mpcrl") if preset is mpcrl_linear_mpc else PaperLinearSystem()
    agent = QLearning(env, mpc, theta, rules.sgd(1e-4), backend="compiled")
    st = compiled._static(agent)
    full, src1, src2, offs, _ = st["theta"]
    (gpow, disc_f, x_lb_nom, x_ub_nom, rows_x, row_state, _, w_lin, w_quad, lb_t, ub_t,
     consts, *_) = st["mpc"]
    full = full.copy()
    sel = src1 >= 0
    full[sel] = 0.5 * (theta_vec[src1[sel]] + theta_vec[src2[sel]])
    nx, nu = mpc.nx, mpc.nu
    nz = nx + nu
    flds = [np.empty(sh) for sh in ((nx, nx), nx, (nz, nz), nz, nz, (nx, nx), nx, (nx, nx),
                                    (nx, nu), nx, nx, nx)]
    fk._fields_into(full, offs, nx, nu, *flds)
    H_lam, h_lam, H_l, h_l, f, H_Vf, h_Vf, A, B, b, x_lb, x_ub = flds
    consts = consts.copy()
    consts[:4] = full[offs[0]], full[offs[3]], full[offs[6]], full[offs[10]]
    args = (A, B, b, H_l, h_l, f, H_Vf, h_Vf, gpow, disc_f, x_lb_nom, x_lb, x_ub_nom, x_ub,
            rows_x, row_state, w_lin, w_quad, lb_t, ub_t, h_lam, H_lam, consts)
    return mpc, theta, args


@pytest.mark.parametrize("preset", [mpcrl_linear_mpc, paper_linear_mpc])
def test_workspace_condensing_is_the_kernel_bitwise(preset):
    """One workspace reused for every θ gives the QP of a fresh workspace exactly (nothing
    leaks from the last θ), and the assembly the scheme uses is that kernel's."""

    mpc, theta = preset()
    rng = np.random.default_rng(3)
    b = mpc.builder
    cws = None
    for _ in range(20):
        vec = theta.flatten() + 0.05 * rng.standard_normal(theta.n_learnable)
        mpc, theta, args = _loop_qp(preset, vec)
        ref = fcd.assemble_condensed(*args)
        if cws is None:  # one workspace for every θ: nothing may leak from the last one
            cws = fcd.cond_workspace(mpc.nx, mpc.nu, mpc.horizon, b.n_sigma)
        Lc = np.zeros((b.n_u, b.n_u))
        c0, cond = fcd.condense_into(*args, cws, Lc)
        (_, _, M, Gam, Phi, cvec, *_r, P, Qs, q0, C, cend, LS_all, lo0, hi0, eqV, eqQ, cs,
         Css_half) = cws
        (rM, rGam, rPhi, rcvec, rPuu, rP, rC, rq0, rQs, *_r2, rc0, rcs, _Css, rLS, rlo0, rhi0,
         reqV, reqQ, rCh, rcond) = ref
        for got, want in ((M, rM), (Gam, rGam), (Phi, rPhi), (cvec, rcvec), (P, rP), (C, rC),
                          (q0, rq0), (Qs, rQs), (LS_all, rLS), (lo0, rlo0), (hi0, rhi0),
                          (eqV, reqV), (eqQ, reqQ), (cs, rcs), (Css_half, rCh)):
            assert np.array_equal(got, want)
        assert c0 == rc0 and cond == rcond
        np.testing.assert_allclose(np.tril(Lc) @ np.tril(Lc).T, rPuu, rtol=1e-12, atol=1e-12)
        ends = np.empty(b.n_sigma, np.int64)
        fas.row_ends(C, b.n_u, b.n_sigma, ends)
        np.testing.assert_array_equal(cend, ends)


def test_structured_kkt_and_workspace_solves_are_bitwise():
    """The fused KKT check equals the dense one; one reused solver workspace (its Cholesky
    factors invalidated per θ) gives the same points as a fresh workspace per solve."""
    mpc, theta = mpcrl_linear_mpc()
    b = mpc.builder
    rng = np.random.default_rng(4)
    ws = fas.as_workspace(b.n_u, b.n_sigma)
    fx = np.zeros(b.n_u, np.int64)
    pos = None
    for trial in range(40):
        th = theta.unflatten(theta.flatten() + 0.05 * rng.standard_normal(theta.n_learnable))
        data = mpc._data(th)
        ws[18][0] = -1
        for _ in range(2):
            s = rng.uniform([-0.3, -1.2], [1.3, 1.2])
            a = np.array([rng.uniform(-1, 1)]) if trial % 2 else None
            vec = b.vectors(data, s, a)
            pos = fas.default_pos(vec.lo_all, vec.hi_all, b.n_u, b.n_sigma) if pos is None \
                else pos
            P, C = np.ascontiguousarray(data.P), np.ascontiguousarray(data.C)
            cend = np.empty(b.n_sigma, np.int64)
            fas.row_ends(C, b.n_u, b.n_sigma, cend)
            f1, p1 = fx.copy(), pos.copy()
            st1, it1, z1, y1 = fas.solve_condensed_qp(P, C, vec.q, vec.lo_all, vec.hi_all,
                                                     b.n_u, b.n_sigma, f1, p1)
            z2, y2 = np.zeros_like(z1), np.zeros_like(y1)
            f2, p2 = fx.copy(), pos.copy()
            st2, it2 = fas.as_solve_ws(P, C, cend, vec.q, vec.lo_all, vec.hi_all, b.n_u,
                                       b.n_sigma, f2, p2, 3 * b.n + 10, z2, y2, 4, ws)
            assert (st1, it1) == (st2, it2) and st1 == fas.AS_OPTIMAL
            assert np.array_equal(z1, z2) and np.array_equal(y1, y2)
            assert np.array_equal(f1, f2) and np.array_equal(p1, p2)
            ref = fkkt.kkt_dense(P, C, vec.q, vec.lo_all, vec.hi_all, vec.eq_all, z1, y1,
                                   b.n, mpc.tol)
            rg = fk.structure_ranges(b.n_u, b.n_sigma)
            for r in range(2 * b.n_sigma):
                rg[3][r] = cend[r % b.n_sigma]
            got = fkkt.kkt_ranges(P, C, vec.q, vec.lo_all, vec.hi_all, vec.eq_all, z1, y1,
                                  b.n, mpc.tol, *rg, np.empty(2 * b.n + 2 * b.n_sigma))
            assert got == ref
            fx, pos = f1, p1


# ---------------------------------------------------------------------- the fused loop


def test_block_noise_equals_scalar_draws():
    """One block draw of the paper noise is the same stream as one draw per step."""
    env_a, env_b = PaperLinearSystem(), PaperLinearSystem()
    env_a.reset(seed=7)
    env_b.reset(seed=7)
    block = env_a.draw_noise(50)
    scalar = np.array([paper_noise(env_b.np_random) for _ in range(50)])
    assert np.array_equal(block, scalar)
    assert env_a.np_random.bit_generator.state == env_b.np_random.bit_generator.state


@pytest.mark.parametrize("preset", ["mpcrl", "paper"])
def test_compiled_matches_python_path(preset):
    """θ and TD errors agree to 1e-8 over the first steps (then the chaos takes over)."""
    steps = 50
    hp = _agent("python", preset).run(steps)
    ac = _agent("compiled", preset)
    hc = ac.run(steps)
    assert getattr(ac, "_fused_python_steps", 0) == 0
    np.testing.assert_allclose(hc.theta, hp.theta, rtol=0, atol=1e-8)
    np.testing.assert_allclose(hc.td_errors, hp.td_errors, rtol=0, atol=1e-6)
    np.testing.assert_allclose(hc.states, hp.states, rtol=0, atol=1e-7)
    assert np.array_equal(hc.flags & ~np.uint8(4), hp.flags & ~np.uint8(4))  # bar weak counts
    assert ac.counters.updates == steps and ac.counters.steps == steps


def test_same_seed_same_numbers_and_chunking():
    """Same seed → identical runs; blocks of any size give the same run."""
    h1 = _agent("compiled").run(300)
    a2 = _agent("compiled")
    h2 = a2.run(100)
    a2.run(137, history=h2)
    a2.run(63, history=h2)
    for name in ("states", "actions", "costs", "td_errors", "flags", "theta"):
        assert np.array_equal(getattr(h1, name)[:300], getattr(h2, name)[:300]), name


def test_checkpoint_resume_exact():
    """state_dict after a compiled block, restored in a fresh agent, continues bit for bit."""
    a1 = _agent("compiled")
    a1.run(120)
    state = _as_data(a1.state_dict())
    cont = a1.run(80)
    a2 = _agent("compiled")
    a2.load_state_dict(state)
    resumed = a2.run(80)
    assert np.array_equal(cont.theta, resumed.theta)
    assert np.array_equal(cont.td_errors, resumed.td_errors)
    assert a1.counters == a2.counters


def test_python_step_takes_what_the_loop_cannot(monkeypatch):
    """A step the loop hands over (here: forced) is taken by the Python path, counted as usual."""
    calls = []
    real = fk.fused_q_learning

    def stop_at_5(k, *args):
        n, code = real(min(k, 5), *args)
        return n, (fk.RUN_PYTHON_STEP if n < k else code)

    monkeypatch.setattr(fk, "fused_q_learning", stop_at_5)
    agent = _agent("compiled")
    orig_step = agent.step

    def step():
        calls.append(agent.counters.steps)
        return orig_step()

    agent.step = step
    hist = agent.run(12)
    assert calls == [5, 11]
    assert hist.n == 12 and agent.counters.steps == 12 and agent.counters.updates == 12
    assert np.isfinite(hist.theta[:13]).all()


def test_divergence_raises_like_python_path():
    """A θ beyond max_abs_theta raises DivergenceError from the Python step, θ kept finite."""
    from lqmpc.exceptions import DivergenceError

    agent = _agent("compiled", max_abs_theta=1.0)
    with pytest.raises(DivergenceError):
        agent.run(500)
    assert np.isfinite(agent.theta_vector).all()
    assert np.abs(agent.theta_vector).max() <= 1.0


def _chained(backend: str, preset: str) -> QLearning:
    """:func:`_agent` with its rule chained with ``rules.skip_nonfinite()``."""
    if preset == "mpcrl":
        return _agent(backend, preset, extra_rules=(rules.skip_nonfinite(),))
    mpc, theta = paper_linear_mpc()
    agent = QLearning(PaperLinearSystem(), mpc, theta,
                      rules.chain(rules.sgd(1e-4), rules.skip_nonfinite()), backend=backend)
    agent.reset(seed=SEED)
    return agent


@pytest.mark.parametrize("preset", ["mpcrl", "paper"])
def test_chain_with_skip_nonfinite_is_the_bare_rule(preset):
    """chain(rule, skip_nonfinite()) runs compiled, bit for bit the bare rule; states synced."""
    steps = 300
    bare = _agent("compiled", preset)
    chained = _chained("compiled", preset)
    hb = bare.run(steps)
    hc = chained.run(steps)
    for name in ("states", "actions", "costs", "td_errors", "flags", "theta"):
        assert np.array_equal(getattr(hb, name), getattr(hc, name)), name
    assert chained.counters == bare.counters and chained.counters.steps == steps
    assert getattr(chained, "_fused_python_steps", 0) == getattr(bare, "_fused_python_steps", 0)
    base, skip = chained._rule_state
    assert skip == rules.SkipState(0)
    assert type(base) is type(bare._rule_state) and base.count == bare._rule_state.count
    assert base.count == chained.counters.updates
    if preset == "mpcrl":
        assert base.shift == bare._rule_state.shift and base.hessian is None
    # the Python path with the same chained rule: same state layout and counts
    py, short = (_chained(b, preset) for b in ("python", "compiled"))
    py.run(50)
    short.run(50)
    assert short._rule_state[1] == py._rule_state[1] == rules.SkipState(0)
    assert short._rule_state[0].count == py._rule_state[0].count == 50
    np.testing.assert_allclose(short.theta_vector, py.theta_vector, rtol=0, atol=1e-8)
    # a checkpoint of the chained state resumes exactly
    state = _as_data(chained.state_dict())
    cont = chained.run(60)
    again = _chained("compiled", preset)
    again.load_state_dict(state)
    assert np.array_equal(again.run(60).theta, cont.theta)
    assert again._rule_state[0].count == chained._rule_state[0].count


def _huge_step_agent(backend: str) -> QLearning:
    """First step's update overflows: α = 1.5e308 and a large TD error from x0 = (−5, 0)."""
    mpc, theta = paper_linear_mpc()
    agent = QLearning(PaperLinearSystem(), mpc, theta,
                      rules.chain(rules.sgd(1.5e308), rules.skip_nonfinite()),
                      backend=backend)
    agent.reset(seed=1, options={"x0": [-5.0, 0.0]})
    return agent


def test_nonfinite_step_is_skipped_by_the_python_step():
    """An overflowing step is handed to the Python step, skipped and counted as it counts it."""
    hist = {}
    agents = {}
    for backend in ("python", "compiled"):
        agent = agents[backend] = _huge_step_agent(backend)
        theta0 = agent.theta_vector
        with np.errstate(over="ignore"):
            hist[backend] = agent.run(1)
        assert np.array_equal(agent.theta_vector, theta0)  # skipped: θ unchanged
        assert agent._rule_state == (rules.ScaleState(1), rules.SkipState(1))
    ac, ap = agents["compiled"], agents["python"]
    assert ac._fused_python_steps == 1 and ac._fused_stats["compiled_steps"] == 0
    assert ac.counters == ap.counters
    assert np.array_equal(hist["compiled"].flags, hist["python"].flags)
    # with a sane rule of the same layout the loop continues compiled, the skip count kept
    for agent in (ac, ap):
        agent.rule = rules.chain(rules.sgd(1e-10), rules.skip_nonfinite())
        agent.run(40)
        assert agent._rule_state == (rules.ScaleState(41), rules.SkipState(1))
    assert ac._fused_python_steps == 1 and ac._fused_stats["compiled_steps"] == 40
    assert ac.counters == ap.counters
    # far from the bounds the run is more chaotic than from the usual start (its TD errors are
    # ~100): 40 steps from x0 = (−5, 0) already move two entries apart by ~1e-8
    np.testing.assert_allclose(ac.theta_vector, ap.theta_vector, rtol=0, atol=1e-7)
    ac.reset(seed=1)  # the loop's diagnostics are zeroed with the counters
    assert ac._fused_python_steps == 0 and ac._fused_stats["compiled_steps"] == 0


def test_unsupported_configurations_name_the_argument():
    mpc, theta = mpcrl_linear_mpc()
    env = PaperLinearSystem(cost="mpcrl")
    with pytest.raises(ParameterError, match="exploration"):
        QLearning(env, mpc, theta, rules.sgd(1e-3), backend="compiled",
                  exploration=exploration.ornstein_uhlenbeck(0.1))
    with pytest.raises(ParameterError, match="update_strategy"):  # batch mode by episodes
        QLearning(env, mpc, theta, rules.sgd(1e-3), backend="compiled",
                  update_strategy=UpdateStrategy(2, "episode"))
    with pytest.raises(ParameterError, match="rule"):
        QLearning(env, mpc, theta, rules.chain(rules.sgd(1e-3), rules.clip(1.0)),
                  backend="compiled")
    for chained in (rules.chain(rules.sgd(1e-3), rules.clip_by_norm(1.0), rules.skip_nonfinite()),
                    rules.chain(rules.skip_nonfinite(), rules.sgd(1e-3)),
                    rules.chain(rules.sgd(1e-3), rules.skip_nonfinite(), rules.skip_nonfinite()),
                    rules.chain(rules.sgd(1e-3))):
        with pytest.raises(ParameterError, match="rule"):
            QLearning(env, mpc, theta, chained, backend="compiled")
    with pytest.raises(ParameterError, match="schedule"):
        QLearning(env, mpc, theta, rules.sgd(lambda k: 1e-3), backend="compiled")
    with pytest.raises(ParameterError, match="form"):
        m2, t2 = mpcrl_linear_mpc(form="sparse", solver="osqp")
        QLearning(env, m2, t2, rules.sgd(1e-3), backend="compiled")
    with pytest.raises(ParameterError, match="backend"):
        QLearning(env, mpc, theta, rules.sgd(1e-3), backend="fast")


def test_missing_numba_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(fk, "HAVE_NUMBA", False)
    mpc, theta = mpcrl_linear_mpc()
    with pytest.raises(MissingDependencyError, match="numba"):
        QLearning(PaperLinearSystem(), mpc, theta, rules.sgd(1e-3), backend="compiled")


# ---------------------------------------------------------------------- exploration

_EXPLORATIONS = {
    "epsilon-greedy": lambda: exploration.epsilon_greedy(0.3, 0.2),
    "gaussian": lambda: exploration.gaussian(0.1),
    "gaussian-per-input": lambda: exploration.gaussian([0.05]),
}


def _explore_state(agent):
    xs = agent._explore_state
    return xs.moves, xs.rng.bit_generator.state


@pytest.mark.parametrize("name", sorted(_EXPLORATIONS))
@pytest.mark.parametrize("preset, steps", [("paper", 50), ("mpcrl", 20)])
def test_compiled_exploration_matches_python_path(name, preset, steps):
    """ε-greedy and Gaussian exploration: the same random stream as the Python path (the
    same moves, flags, counters and generator state) and θ, TD errors, actions to rounding."""
    hp_agent = _agent("python", preset, exploration=_EXPLORATIONS[name]())
    hp = hp_agent.run(steps)
    ac = _agent("compiled", preset, exploration=_EXPLORATIONS[name]())
    hc = ac.run(steps)
    assert ac._fused_stats["compiled_steps"] == steps and ac._fused_python_steps == 0
    np.testing.assert_allclose(hc.theta, hp.theta, rtol=0, atol=1e-8)
    np.testing.assert_allclose(hc.td_errors, hp.td_errors, rtol=0, atol=1e-6)
    np.testing.assert_allclose(hc.actions, hp.actions, rtol=0, atol=1e-7)
    assert np.array_equal(hc.flags & ~np.uint8(4), hp.flags & ~np.uint8(4))
    assert ac.counters.explored == hp_agent.counters.explored > 0
    assert ac.counters._replace(subgradients=0) == hp_agent.counters._replace(subgradients=0)
    assert _explore_state(ac) == _explore_state(hp_agent)
    assert ac._action_flags == hp_agent._action_flags


def test_compiled_exploration_blocks_handover_and_resume_are_exact(monkeypatch):
    """Blocks of any size, steps handed to the Python path and a resume keep the stream."""
    ex = exploration.epsilon_greedy(0.3, 0.2)
    h1 = _agent("compiled", exploration=ex).run(300)
    a2 = _agent("compiled", exploration=ex)
    h2 = a2.run(100)
    state = _as_data(a2.state_dict())
    a2.run(137, history=h2)
    a2.run(63, history=h2)
    for name in ("states", "actions", "costs", "td_errors", "flags", "theta"):
        assert np.array_equal(getattr(h1, name)[:300], getattr(h2, name)[:300]), name
    a3 = _agent("compiled", exploration=ex)
    a3.load_state_dict(state)
    h3 = a3.run(200)
    assert np.array_equal(h3.theta, h2.theta[100:301])
    assert _explore_state(a3) == _explore_state(a2) and a3.counters == a2.counters
    # a step the loop hands over (forced every 5 steps) draws its exploration in step()
    real = fk.fused_q_learning

    def stop_at_5(k, *args):
        n, code = real(min(k, 5), *args)
        return n, (fk.RUN_PYTHON_STEP if n < k else code)

    monkeypatch.setattr(fk, "fused_q_learning", stop_at_5)
    a4 = _agent("compiled", exploration=ex)
    h4 = a4.run(40)
    assert a4._fused_python_steps == 6
    py = _agent("python", exploration=ex)
    hp = py.run(40)
    assert _explore_state(a4) == _explore_state(py)
    assert np.array_equal(h4.flags & ~np.uint8(4), hp.flags & ~np.uint8(4))
    np.testing.assert_allclose(h4.theta, hp.theta, rtol=0, atol=1e-8)


def test_custom_exploration_is_refused_by_name():
    """A strategy the loop does not know (same name, other sample) takes the Python path."""
    mpc, theta = mpcrl_linear_mpc()
    env = PaperLinearSystem(cost="mpcrl")
    fake = exploration.Exploration(exploration.gaussian(0.1).init,
                                   lambda u0, st, lb, ub: (u0, st), "gaussian")
    with pytest.raises(ParameterError, match="exploration='gaussian'"):
        QLearning(env, mpc, theta, rules.sgd(1e-3), backend="compiled", exploration=fake)
    for ex in (exploration.ornstein_uhlenbeck(0.1), exploration.stepwise(0.1)):
        agent = QLearning(env, mpc, theta, rules.sgd(1e-3), backend="auto", exploration=ex)
        assert agent.backend_in_use == "python" and "exploration" in agent.backend_reason


# ---------------------------------------------------------------------- batch Q-learning


@pytest.mark.parametrize("preset, every, explore", [("mpcrl", 10, False), ("paper", 7, True)])
def test_compiled_batch_q_learning_matches_python_path(preset, every, explore):
    """Batch mode (eq:Qlearning:OffPolicy): θ̃ learned every step, the behaviour θ replaced
    every N steps and the action planned from it; the same replacements, flags and θ_b as
    the Python path, θ to rounding."""
    kw = {"policy_update_every": every}
    if explore:
        kw["exploration"] = exploration.gaussian(0.1)
    if preset == "paper":  # a smaller step: batch mode with sgd(1e-4) diverges at step ~57
        mpc, theta = paper_linear_mpc()

        def make(backend):
            a = QLearning(PaperLinearSystem(), mpc.clone(), theta, rules.sgd(1e-5),
                          backend=backend, **kw)
            a.reset(seed=SEED)
            return a
    else:
        def make(backend):
            return _agent(backend, preset, **kw)
    py, comp = make("python"), make("compiled")
    assert comp.backend_in_use == "compiled" and not comp.on_policy
    hp, hc = py.run(60), comp.run(60)
    assert comp._fused_stats["compiled_steps"] == 60 and comp._fused_python_steps == 0
    np.testing.assert_allclose(hc.theta, hp.theta, rtol=0, atol=1e-7)
    np.testing.assert_allclose(hc.actions, hp.actions, rtol=0, atol=1e-5)
    assert np.array_equal(hc.flags & ~np.uint8(4), hp.flags & ~np.uint8(4))
    assert comp.counters.replacements == py.counters.replacements == 60 // every
    np.testing.assert_allclose(comp._bvec, py._bvec, rtol=0, atol=1e-7)
    np.testing.assert_allclose(comp._bprev[0], py._bprev[0], rtol=0, atol=1e-7)
    # a step handed to the Python path and a resume keep the cadence
    state = _as_data(comp.state_dict())
    cont = comp.run(25)
    again = make("compiled")
    again.load_state_dict(state)
    assert np.array_equal(again.run(25).theta, cont.theta)
    assert again.counters == comp.counters


def test_batch_mode_fallbacks_name_the_argument():
    mpc, theta = mpcrl_linear_mpc()
    env = PaperLinearSystem(cost="mpcrl")
    other, _ = mpcrl_linear_mpc(horizon=8)
    from lqmpc.learning import ReplayBuffer, UpdateStrategy

    for kw, word in (({"update_strategy": UpdateStrategy(1, "episode")}, "update_strategy"),
                     ({"policy_update_every": 5, "behaviour_mpc": other}, "behaviour_mpc"),
                     ({"replay": ReplayBuffer(100)}, "replay")):
        with pytest.raises(ParameterError, match=word):
            QLearning(env, mpc, theta, rules.sgd(1e-3), backend="compiled", **kw)
        agent = QLearning(env, mpc, theta, rules.sgd(1e-3), backend="auto", **kw)
        assert agent.backend_in_use == "python" and word in agent.backend_reason
