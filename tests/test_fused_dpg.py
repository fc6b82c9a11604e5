"""The compiled DPG loop (``DPGActorCritic(backend="compiled"/"auto")``, kernels/fused_dpg).

References: the Python path (``backend="python"``, DAQP and the agent's own step) over a
window of steps on the paper's example and on mpcrl's ``dpg.py`` example, for the
configuration of mpcrl's script (sgd 10⁻⁶, LSTD critic, batches of 100, OU exploration) and
lqmpc's defaults (natural step); the numpy twins of the loop's new kernels. The learning
runs are chaotic (a 10⁻¹³ change of one action grows to 10⁻¹ within a few hundred steps on
the Python path itself), so the windows end before the solvers' rounding has grown.
"""

from __future__ import annotations

import numpy as np
import pytest

from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import mpcrl_linear_mpc, paper_linear_mpc
from lqmpc.exceptions import ParameterError
from lqmpc.experiments.serialize import from_data, to_data
from lqmpc.kernels import fused_dpg as fd
from lqmpc.learning import (
    CompatibleCritic,
    DPGActorCritic,
    LineSearch,
    LSTDCritic,
    UpdateStrategy,
    compiled_dpg,
    exploration,
    rules,
)

pytestmark = pytest.mark.skipif(not fd.HAVE_NUMBA, reason="the compiled loop needs numba")

SEED = 3


def _agent(config: str, backend: str, preset: str = "mpcrl", **kw) -> DPGActorCritic:
    if preset == "mpcrl":
        mpc, theta = mpcrl_linear_mpc()
        env = PaperLinearSystem(cost="mpcrl")
        kw.setdefault("exploration", exploration.ornstein_uhlenbeck(0.05, theta=0.15))
    else:
        mpc, theta = paper_linear_mpc()
        env = PaperLinearSystem()
    if config == "mpcrl":  # mpcrl's dpg.py: sgd 1e-6, LSTD critic, batches of 100
        return DPGActorCritic(env, mpc, theta, rules.sgd(1e-6), critic=LSTDCritic(),
                              update_strategy=UpdateStrategy(kw.pop("every", 100)),
                              backend=backend, **kw)
    if config == "natural":  # the default agent with a shorter batch
        return DPGActorCritic(env, mpc, theta, critic=LSTDCritic(), actor_step="natural",
                              update_strategy=UpdateStrategy(kw.pop("every", 50)),
                              backend=backend, **kw)
    return DPGActorCritic(env, mpc, theta, backend=backend, **kw)  # lqmpc's defaults


def _pair(config: str, steps: int, preset: str = "mpcrl", **kw):
    out = []
    for backend in ("python", "compiled"):
        a = _agent(config, backend, preset, **kw)
        a.reset(seed=SEED)
        out.append((a, a.run(steps)))
    return out


def _agree(py, comp, rtol: float = 1e-6) -> None:
    """The two runs agree: θ to 1e-9, the rest to the rounding the chaotic run has grown."""
    (ap, hp), (ac, hc) = py, comp
    assert ac.backend_in_use == "compiled" and ap.backend_in_use == "python"
    np.testing.assert_allclose(hc.theta, hp.theta, rtol=0, atol=1e-9)
    for name in ("costs", "states", "actions", "td_errors"):
        np.testing.assert_allclose(getattr(hc, name), getattr(hp, name), rtol=rtol,
                                   atol=1e-9, err_msg=name)
    assert np.array_equal(hc.flags, hp.flags)
    assert ac.counters == ap.counters
    for name in ("v", "w"):  # the critic's last fit
        if getattr(ap.critic, name) is None:
            assert getattr(ac.critic, name) is None
        else:
            np.testing.assert_allclose(getattr(ac.critic, name), getattr(ap.critic, name),
                                       rtol=rtol, atol=1e-9 * np.abs(ap.critic.v).max())
    assert len(ac.critic._rows) == len(ap.critic._rows)
    for rc, rp in zip(ac.critic._rows, ap.critic._rows, strict=True):  # the pending batch
        for x, y in zip(rc, rp, strict=True):
            np.testing.assert_allclose(x, y, rtol=rtol, atol=1e-9)
    np.testing.assert_allclose(ac._J, ap._J, rtol=rtol, atol=1e-9)
    np.testing.assert_allclose(ac._pi, ap._pi, rtol=rtol, atol=1e-9)
    xc, xp = ac._explore_state, ap._explore_state
    assert xc.moves == xp.moves
    if getattr(xp, "noise", None) is not None:  # the OU perturbation: the same draws
        np.testing.assert_allclose(xc.noise, xp.noise, rtol=0, atol=1e-15)
    assert xc.rng.bit_generator.state == xp.rng.bit_generator.state
    assert ac.env.np_random.bit_generator.state == ap.env.np_random.bit_generator.state
    assert ac._fused_stats["compiled_steps"] > 0.9 * len(hc.costs)


@pytest.mark.parametrize(("config", "preset", "steps", "kw"), [
    ("mpcrl", "mpcrl", 140, {}),
    ("mpcrl", "mpcrl", 100, {"every": 20}),
    ("natural", "mpcrl", 150, {}),
    ("default", "mpcrl", 140, {}),
    ("mpcrl", "paper", 100, {"every": 25}),
    ("natural", "paper", 150, {}),
    ("default", "paper", 100, {}),
])
def test_compiled_matches_python_path(config, preset, steps, kw):
    """Over a window; the default agent's first actor step (step 250) is past its window."""
    py, comp = _pair(config, steps, preset, **kw)
    _agree(py, comp)
    assert comp[0].counters.updates >= (config != "default")


def test_gaussian_and_no_exploration_match_python_path():
    for ex in (exploration.gaussian(0.05), exploration.no_exploration()):
        py, comp = _pair("mpcrl", 30, "mpcrl", every=10, exploration=ex)
        _agree(py, comp)


def test_same_seed_same_numbers_and_chunking():
    a = _agent("mpcrl", "compiled", every=30)
    a.reset(seed=SEED)
    h1 = a.run(130)
    b = _agent("mpcrl", "compiled", every=30)
    b.reset(seed=SEED)
    parts = [b.run(n) for n in (30, 1, 44, 55)]  # ends at, after and between actor steps
    for name in ("states", "actions", "costs", "td_errors", "flags", "theta"):
        got = np.concatenate([getattr(h, name)[1:] if name == "theta" else getattr(h, name)
                              for h in parts])
        want = getattr(h1, name)[1:] if name == "theta" else getattr(h1, name)
        assert np.array_equal(got, want, equal_nan=True), name
    assert np.array_equal(a.critic.w, b.critic.w)


def test_checkpoint_resume_exact():
    a = _agent("mpcrl", "compiled", every=30)
    a.reset(seed=SEED)
    a.run(45)
    state = from_data(*to_data(a.state_dict()))  # as a checkpoint stores it
    cont = a.run(50)
    b = _agent("mpcrl", "compiled", every=30)
    b.reset(seed=SEED)
    b.load_state_dict(state)
    resumed = b.run(50)
    assert np.array_equal(cont.theta, resumed.theta)
    assert np.array_equal(cont.costs, resumed.costs)
    assert np.array_equal(cont.td_errors, resumed.td_errors, equal_nan=True)
    assert a.counters == b.counters


def test_python_path_takes_the_plans_the_loop_cannot(monkeypatch):
    """An unverified plan (here: a zero tolerance in some calls) is the Python path's."""
    real = fd.fused_dpg
    calls = [0]

    def flaky(K, plan_first, iconf, fconf, *args):
        calls[0] += 1
        if calls[0] in (2, 3, 6):
            fconf = fconf.copy()
            fconf[0] = 0.0  # no solve verifies: the first plan of the call fails
        return real(K, plan_first, iconf, fconf, *args)

    monkeypatch.setattr(compiled_dpg._fd, "fused_dpg", flaky)
    py, comp = _pair("mpcrl", 120, "mpcrl", every=20)
    _agree(py, comp)
    assert comp[0]._fused_python_steps >= 3
    assert calls[0] > 6


def test_truncation_is_the_python_paths_step():
    mpc, theta = mpcrl_linear_mpc()
    hist = []
    for backend in ("python", "compiled"):
        env = PaperLinearSystem(cost="mpcrl", max_episode_steps=40)
        a = DPGActorCritic(env, mpc, theta, rules.sgd(1e-6), critic=LSTDCritic(),
                           update_strategy=UpdateStrategy(25),
                           exploration=exploration.ornstein_uhlenbeck(0.05), backend=backend)
        a.reset(seed=SEED)
        hist.append((a, a.run(90)))
    _agree(*hist)


def test_unsupported_configurations_fall_back_with_a_reason():
    mpc, theta = mpcrl_linear_mpc()
    env = PaperLinearSystem(cost="mpcrl")
    cases = [
        ({"rule": rules.sgd(1e-3)}, "critic=CompatibleCritic"),  # a rule: the compatible critic
        ({"critic": CompatibleCritic(1e-2), "rule": rules.sgd(1e-3)}, "critic=CompatibleCritic"),
        ({"critic": LSTDCritic(features=lambda s: np.r_[1.0, s]),
          "update_strategy": 100}, "custom critic features"),
        ({"exploration": exploration.epsilon_greedy(0.1, 0.1)}, "exploration='epsilon-greedy'"),
        ({"exploration": exploration.stepwise(0.1)}, "exploration="),
        ({"line_search": LineSearch()}, "line_search"),
        ({"allow_subgradient": False}, "allow_subgradient=False"),
        ({"critic": LSTDCritic(), "update_strategy": UpdateStrategy(2, hook="episode")},
         "update_strategy="),
    ]
    for kw, what in cases:
        kw = dict(kw)
        rule = kw.pop("rule", None)
        agent = DPGActorCritic(env, mpc, theta, rule, backend="auto", **kw)
        assert agent.backend_in_use == "python", what
        assert what in agent.backend_reason, (what, agent.backend_reason)
        with pytest.raises(ParameterError, match="backend='compiled' does not support"):
            DPGActorCritic(env, mpc, theta, rule, backend="compiled", **kw)
    mpc_s, theta_s = mpcrl_linear_mpc(form="sparse")
    agent = DPGActorCritic(env, mpc_s, theta_s, backend="auto")
    assert agent.backend_in_use == "python" and "form=" in agent.backend_reason


def test_auto_is_compiled_and_python_is_the_reference():
    mpc, theta = paper_linear_mpc()
    assert DPGActorCritic(PaperLinearSystem(), mpc, theta, backend="auto").backend_in_use \
        == "compiled"
    py = DPGActorCritic(PaperLinearSystem(), mpc, theta)
    assert py.backend_in_use == "python"


def test_kernels_match_their_numpy_twins():
    rng = np.random.default_rng(0)
    for kind in (0, 1):
        for _ in range(20):
            nu = int(rng.integers(1, 4))
            u0, e, xi, sc = (rng.standard_normal(nu) for _ in range(4))
            lb, ub = -np.abs(rng.standard_normal(nu)), np.abs(rng.standard_normal(nu))
            keep = float(rng.uniform())
            e1, e2 = e.copy(), e.copy()
            a1, a2 = np.empty(nu), np.empty(nu)
            fd.explore_nb(u0, e1, xi, np.abs(sc), keep, kind, lb, ub, a1)
            fd.explore_numpy(u0, e2, xi, np.abs(sc), keep, kind, lb, ub, a2)
            assert np.array_equal(a1, a2) and np.array_equal(e1, e2)
    for _ in range(20):
        nx, nu = int(rng.integers(1, 5)), int(rng.integers(1, 3))
        A, B = rng.standard_normal((nx, nx)), rng.standard_normal((nx, nu))
        Q, R = np.diag(rng.uniform(size=nx)), np.diag(rng.uniform(size=nu))
        lb, ub = -rng.uniform(size=nx), rng.uniform(size=nx)
        w = rng.uniform(size=2 * nx)
        act, noise, s = rng.standard_normal(nu), rng.standard_normal(nx), rng.standard_normal(nx)
        ulb, uub = -np.ones(nu), np.ones(nu)
        outs = []
        for fn in (fd.plant_nb, fd.plant_numpy):
            a, sn = np.empty(nu), np.empty(nx)
            L = fn(A, B, Q, R, lb, ub, w, ulb, uub, act, noise, s, a, sn)
            outs.append((L, a, sn))
        np.testing.assert_allclose(outs[0][0], outs[1][0], rtol=1e-14)
        assert np.array_equal(outs[0][1], outs[1][1])
        np.testing.assert_allclose(outs[0][2], outs[1][2], rtol=1e-14, atol=1e-15)


def test_plant_kernel_is_the_envs_step_bitwise():
    env = PaperLinearSystem(cost="mpcrl")
    s, _ = env.reset(seed=1)
    data = env.compiled_plant()
    rng = env.np_random
    for _ in range(50):
        act = np.array([rng.uniform(-1.5, 1.5)])
        state = rng.bit_generator.state
        noise = env.draw_noise(1)[0]
        rng.bit_generator.state = state
        a, sn = np.empty(1), np.empty(2)
        L = fd.plant_nb(*data, act, noise, np.array(s), a, sn)
        s2, _, _, _, info = env.step(act)
        assert np.array_equal(a, info["action"])  # the sums in another order: to rounding
        np.testing.assert_allclose(L, info["cost"], rtol=1e-15)
        np.testing.assert_allclose(sn, s2, rtol=1e-15, atol=1e-17)
        s = s2


def test_callback_and_a_recorder_without_extend():
    """Every step reaches the callback and a record()-only recorder, with its θ after it."""
    a = _agent("mpcrl", "compiled", every=30)
    a.reset(seed=SEED)
    seen = []
    h = a.run(70, callback=lambda agent, rec: seen.append(rec.cost))
    assert np.array_equal(np.array(seen), h.costs)

    class Recorder:
        n = 0

        def __init__(self):
            self.rows = []

        def reserve(self, k):
            del k

        def record(self, rec, theta):
            self.rows.append((rec.cost, np.array(theta)))

    b = _agent("mpcrl", "compiled", every=30)
    b.reset(seed=SEED)
    r = Recorder()
    b.run(70, history=r)
    assert np.array_equal(np.array([c for c, _ in r.rows]), h.costs)
    assert np.array_equal(np.array([t for _, t in r.rows]), h.theta[1:])
