import warnings

import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env

from lqmpc import DimensionError, LqmpcError, OptionError, ParameterError
from lqmpc.envs import COST_PRESETS, CostWeights, LinearSystemEnv, PaperLinearSystem, paper_noise

# check_env's advice about unbounded or non-normalised Box spaces is expected: the brief asks
# for an unbounded observation space, and a user plant may have unbounded inputs.
_ADVISORY = ("infinity", "symmetric and normalized", "render modes")


def _check_env_strict(env):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    unexpected = [str(w.message) for w in caught if not any(a in str(w.message) for a in _ADVISORY)]
    assert unexpected == []


def _rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    xs, rs, infos = [obs], [], []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        xs.append(obs)
        rs.append(r)
        infos.append(info)
    return np.array(xs), np.array(rs), infos


def _user_plant(**kw):
    A = [[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 0.95]]
    B = [[0.0, 0.0], [0.1, 0.0], [0.0, 0.2]]
    defaults = dict(
        noise=lambda rng: rng.normal(scale=0.01, size=3),
        x0=lambda rng: rng.uniform(-1.0, 1.0, size=3),
        u_lb=[-1.0, -2.0],
        u_ub=[1.0, 2.0],
        lb=[-5.0, -np.inf, -1.0],
        ub=5.0,
        constraint_weight=10.0,
        max_episode_steps=20,
    )
    defaults.update(kw)
    return LinearSystemEnv(A, B, **defaults)


# ---------------------------------------------------------------------------- contract


@pytest.mark.parametrize(
    "make",
    [
        PaperLinearSystem,
        lambda: PaperLinearSystem(cost="mpcrl", max_episode_steps=50),
        _user_plant,
        lambda: LinearSystemEnv(np.eye(2), [1.0, 0.5]),
    ],
    ids=["paper", "paper-mpcrl", "user", "unbounded"],
)
def test_check_env_passes(make):
    _check_env_strict(make())


def test_step_before_reset_raises():
    with pytest.raises(ResetNeeded):
        PaperLinearSystem().step(np.zeros(1))


def test_spaces_and_shapes():
    env = PaperLinearSystem()
    assert env.action_space.shape == (1,)
    np.testing.assert_array_equal(env.action_space.low, [-1.0])
    np.testing.assert_array_equal(env.action_space.high, [1.0])
    assert env.observation_space.shape == (2,)
    assert np.all(np.isinf(env.observation_space.low))
    obs, info = env.reset(seed=1)
    assert obs.shape == (2,) and obs.dtype == np.float64 and info == {}
    np.testing.assert_array_equal(obs, [0.0, 0.15])
    obs, r, term, trunc, info = env.step(np.array([0.3]))
    assert obs.shape == (2,) and not term and not trunc
    assert set(info) == {"cost", "violation", "clipped", "action", "noise"}
    assert info["violation"].shape == (4,)


# ---------------------------------------------------------------------------- seeding


def test_same_seed_same_trajectory_and_different_seed_differs():
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1.5, 1.5, size=(60, 1))
    x1, r1, _ = _rollout(PaperLinearSystem(), 123, actions)
    x2, r2, _ = _rollout(PaperLinearSystem(), 123, actions)
    np.testing.assert_array_equal(x1, x2)
    np.testing.assert_array_equal(r1, r2)
    x3, _, _ = _rollout(PaperLinearSystem(), 124, actions)
    assert not np.array_equal(x1, x3)


def test_reseeding_same_instance_reproduces():
    env = _user_plant(max_episode_steps=None)
    actions = np.zeros((15, 2))
    xa, ra, _ = _rollout(env, 7, actions)
    xb, rb, _ = _rollout(env, 7, actions)
    np.testing.assert_array_equal(xa, xb)
    np.testing.assert_array_equal(ra, rb)


def test_noise_stream_is_one_uniform_draw_per_step():
    # Each step draws exactly one rng.uniform(-0.1, 0); a generator seeded like the env's
    # (gymnasium seeds np_random as default_rng(seed)) replays the same e_k.
    seed = 228341314
    env = PaperLinearSystem()
    env.reset(seed=seed)
    ref = np.random.default_rng(seed)
    for _ in range(10):
        _, _, _, _, info = env.step(np.zeros(1))
        assert info["noise"][0] == ref.uniform(-0.1, 0.0)
        assert info["noise"][1] == 0.0


# ---------------------------------------------------------------------------- noise and dynamics


def test_noise_distribution_range():
    env = PaperLinearSystem(max_episode_steps=50)  # x2 grows as 1.1^k open loop: restart often
    env.reset(seed=0)
    e = []
    for _ in range(4000):
        _, _, _, truncated, info = env.step(np.zeros(1))
        e.append(info["noise"])
        if truncated:
            env.reset()
    e = np.array(e)
    assert np.all(e[:, 0] >= -0.1) and np.all(e[:, 0] <= 0.0)
    np.testing.assert_array_equal(e[:, 1], 0.0)
    # U[-0.1, 0]: mean -0.05, std 0.1/sqrt(12) = 0.0289; 4000 samples give a standard error
    # of the mean of 4.6e-4, so 3e-3 is a >6-sigma band.
    assert abs(e[:, 0].mean() + 0.05) < 3e-3
    assert abs(e[:, 0].std() - 0.1 / np.sqrt(12)) < 3e-3
    assert e[:, 0].min() < -0.099 and e[:, 0].max() > -0.001  # fills the interval


def test_paper_noise_function():
    rng = np.random.default_rng(5)
    e = np.array([paper_noise(rng) for _ in range(500)])
    assert e.shape == (500, 2)
    assert np.all((e[:, 0] >= -0.1) & (e[:, 0] <= 0.0)) and np.all(e[:, 1] == 0.0)


def test_paper_dynamics_match_hand_computation():
    env = PaperLinearSystem(noise=None)
    env.reset(seed=0, options={"x0": [0.2, -0.3]})
    obs, *_ = env.step(np.array([0.5]))
    # 0.9*0.2 + 0.35*(-0.3) + 0.0813*0.5 = 0.18 - 0.105 + 0.04065;  1.1*(-0.3) + 0.2*0.5 = -0.23
    np.testing.assert_allclose(obs, [0.11565, -0.23], rtol=0, atol=1e-15)
    env2 = PaperLinearSystem()
    env2.reset(seed=9)
    obs2, _, _, _, info = env2.step(np.array([0.0]))
    np.testing.assert_allclose(obs2, env2.A @ [0.0, 0.15] + info["noise"], atol=1e-15)


# ---------------------------------------------------------------------------- cost


def test_paper_stage_cost_hand_checked():
    env = PaperLinearSystem()  # "paper": ½(‖x‖² + ½u²) + wᵀmax(0, h)
    # Inside the bounds: ½(0.5² + 0.2² + ½·0.4²) = ½(0.25 + 0.04 + 0.08) = 0.185
    assert env.stage_cost([0.5, 0.2], [0.4]) == pytest.approx(0.185, abs=1e-14)
    # x1 = -0.05 violates 0 ≤ x1 by 0.05: ½(0.0025 + 0.01 + 0) + 100·0.05 = 5.00625
    assert env.stage_cost([-0.05, 0.1], [0.0]) == pytest.approx(5.00625, abs=1e-12)
    # Upper violations on both states: x = (1.2, -1.5) → violations 0.2 (ub of x1), 0.5 (lb of x2)
    # ½(1.44 + 2.25 + ½·1) + 100·(0.2 + 0.5) = 2.095 + 70 = 72.095
    assert env.stage_cost([1.2, -1.5], [1.0]) == pytest.approx(72.095, abs=1e-12)
    np.testing.assert_allclose(env.constraint_violation([1.2, -1.5]), [0.0, 0.5, 0.2, 0.0])


def test_mpcrl_preset_halves_the_penalty():
    env = PaperLinearSystem(cost="mpcrl")  # ½(‖x‖² + ½u² + wᵀmax(0, h))
    assert env.stage_cost([-0.05, 0.1], [0.0]) == pytest.approx(0.00625 + 2.5, abs=1e-12)
    # mpcrl's first recorded transition: s = (0, 0.15), a = -0.23608 → L = 0.025183
    assert env.stage_cost([0.0, 0.15], [-0.23608]) == pytest.approx(0.025183, abs=1e-6)
    assert COST_PRESETS["mpcrl"] == CostWeights(0.5, 0.25, 0.5)
    assert COST_PRESETS["paper"] == CostWeights(0.5, 0.25, 1.0)


def test_custom_cost_weights():
    env = PaperLinearSystem(cost=CostWeights(state=1.0, input=0.0, penalty=2.0))
    assert env.stage_cost([-0.1, 0.0], [0.7]) == pytest.approx(0.01 + 2 * 100 * 0.1, abs=1e-12)


def test_reward_is_minus_cost_at_pre_step_state():
    env = PaperLinearSystem()
    s, _ = env.reset(seed=4)
    for _ in range(30):
        a = np.array([-0.8])
        s_next, r, _, _, info = env.step(a)
        assert r == -info["cost"]
        assert info["cost"] == pytest.approx(env.stage_cost(s, a), abs=0)
        np.testing.assert_array_equal(info["violation"], env.constraint_violation(s))
        s = s_next


def test_action_clipping_is_recorded_and_costed():
    env = PaperLinearSystem(noise=None)
    env.reset(seed=0)
    _, r, _, _, info = env.step(np.array([3.0]))
    assert info["clipped"] is True
    np.testing.assert_array_equal(info["action"], [1.0])
    assert -r == pytest.approx(env.stage_cost([0.0, 0.15], [1.0]))
    np.testing.assert_allclose(env.state, env.A @ [0.0, 0.15] + env.B @ [1.0])
    _, _, _, _, info = env.step(np.array([-0.5]))
    assert info["clipped"] is False


def test_truncation():
    env = PaperLinearSystem(max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(np.zeros(1))[3] for _ in range(3)]
    assert flags == [False, False, True]
    env.reset(seed=0)
    assert env.elapsed_steps == 0


# ---------------------------------------------------------------------------- user-defined plant


def test_user_plant_with_callable_cost_and_sampler():
    calls = []

    def cost(x, u):
        calls.append((x.shape, u.shape))
        return float(np.sum(np.abs(x)) + 0.1 * u @ u)

    env = _user_plant(stage_cost=cost)
    _check_env_strict(env)
    obs, _ = env.reset(seed=11)
    assert np.all(np.abs(obs) <= 1.0)
    _, r, _, _, info = env.step(np.array([0.5, -0.5]))
    assert calls[-1] == ((3,), (2,))
    viol = env.constraint_violation(obs)
    assert -r == pytest.approx(np.sum(np.abs(obs)) + 0.05 + 10.0 * viol.sum())


def test_user_plant_quadratic_spec_and_penalty_ordering():
    env = LinearSystemEnv(
        np.eye(2),
        np.eye(2),
        stage_cost=(np.diag([1.0, 2.0]), 0.5 * np.eye(2)),
        lb=[0.0, 0.0],
        ub=[1.0, 1.0],
        constraint_weight=[1.0, 2.0, 3.0, 4.0],
    )
    # x = (-1, 2): lower violation of x1 = 1 (w=1), upper violation of x2 = 1 (w=4)
    # l = 1·1 + 2·4 + 0.5·(1 + 1) = 10; penalty = 1 + 4 = 5
    assert env.stage_cost([-1.0, 2.0], [1.0, 1.0]) == pytest.approx(15.0)
    np.testing.assert_array_equal(env.constraint_weight, [1.0, 2.0, 3.0, 4.0])


def test_default_weights_and_deterministic_plant():
    env = LinearSystemEnv([[0.5]], [[1.0]], x0=[2.0])
    obs, _ = env.reset(seed=0)
    obs, r, _, _, info = env.step(np.array([1.0]))
    np.testing.assert_allclose(obs, [2.0])  # 0.5·2 + 1
    assert r == pytest.approx(-(4.0 + 1.0))  # Q = I, R = I, no penalty by default
    np.testing.assert_array_equal(info["noise"], [0.0])


def test_reset_options_x0():
    env = _user_plant()
    obs, _ = env.reset(seed=0, options={"x0": [0.1, 0.2, 0.3]})
    np.testing.assert_array_equal(obs, [0.1, 0.2, 0.3])
    with pytest.raises(OptionError, match="unknown reset option"):
        env.reset(options={"x_0": [0, 0, 0]})
    with pytest.raises(DimensionError, match=r'options\["x0"\] must have length 3'):
        env.reset(options={"x0": [0.0, 0.0]})


# ---------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("kwargs", "err", "pattern"),
    [
        (dict(A=np.ones((2, 3))), DimensionError, "A must be square"),
        (dict(A=[[1.0, np.nan], [0.0, 1.0]]), ParameterError, "A must be finite"),
        (dict(B=np.ones((3, 1))), DimensionError, r"B must have shape \(2, \?\) to match A"),
        (dict(B=[[np.inf], [0.0]]), ParameterError, "B must be finite"),
        (dict(noise=3.0), ParameterError, "noise must be a callable"),
        (dict(stage_cost="quadratic"), ParameterError, "stage_cost must be a callable"),
        (dict(stage_cost=(np.eye(3), np.eye(1))), DimensionError, r"Q \(stage_cost\[0\]\)"),
        (dict(stage_cost=(np.eye(2), -np.eye(1))), ParameterError, r"R \(stage_cost\[1\]\)"),
        (dict(stage_cost=([[1.0, 2.0], [0.0, 1.0]], np.eye(1))), ParameterError, "symmetric"),
        (dict(lb=[0.0, 0.0, 0.0]), DimensionError, "lb must have length 2"),
        (dict(ub=[np.nan, 1.0]), ParameterError, "ub must not contain NaN"),
        (dict(lb=[1.0, 0.0], ub=[0.0, 1.0]), ParameterError, "lb must not exceed ub"),
        (dict(constraint_weight=[1.0, 2.0, 3.0]), DimensionError, "constraint_weight"),
        (dict(constraint_weight=-1.0), ParameterError, "constraint_weight must be non-negative"),
        (dict(constraint_weight=np.nan), ParameterError, "constraint_weight must be finite"),
        (dict(u_lb=1.0, u_ub=-1.0), ParameterError, "u_lb must not exceed u_ub"),
        (dict(u_ub=[1.0, 2.0]), DimensionError, "u_ub must have length 1"),
        (dict(x0=[0.0]), DimensionError, "x0 must have length 2"),
        (dict(x0=[0.0, np.nan]), ParameterError, "x0 must be finite"),
        (dict(max_episode_steps=0), ParameterError, "max_episode_steps"),
        (dict(max_episode_steps=2.5), ParameterError, "max_episode_steps"),
    ],
)
def test_bad_constructor_input_names_argument(kwargs, err, pattern):
    args = dict(A=np.eye(2), B=[[0.0], [1.0]])
    args.update(kwargs)
    A, B = args.pop("A"), args.pop("B")
    with pytest.raises(err, match=pattern):
        LinearSystemEnv(A, B, **args)


def test_bad_runtime_input_names_argument():
    env = LinearSystemEnv(
        np.eye(2),
        [[0.0], [1.0]],
        noise=lambda rng: np.zeros(3),
        x0=lambda rng: [0.0, np.inf],
    )
    with pytest.raises(ParameterError, match=r"x0\(rng\) must be finite"):
        env.reset(seed=0)
    env.reset(seed=0, options={"x0": [0.0, 0.0]})
    with pytest.raises(DimensionError, match=r"noise\(rng\) must have length 2"):
        env.step(np.zeros(1))
    with pytest.raises(ParameterError, match="action must be finite"):
        env.step(np.array([np.nan]))
    with pytest.raises(DimensionError, match="action must have length 1"):
        env.step(np.zeros(2))
    bad_cost = LinearSystemEnv(np.eye(1), np.eye(1), stage_cost=lambda x, u: float("nan"))
    with pytest.raises(ParameterError, match=r"stage_cost\(x, u\) must be finite"):
        bad_cost.stage_cost([0.0], [0.0])
    with pytest.raises(DimensionError, match="u must have length 1"):
        bad_cost.stage_cost([0.0], [0.0, 1.0])


def test_paper_bad_options():
    with pytest.raises(OptionError, match="unknown cost preset 'halved'"):
        PaperLinearSystem(cost="halved")
    with pytest.raises(ParameterError, match="cost must be one of"):
        PaperLinearSystem(cost=0.5)
    with pytest.raises(ParameterError, match="CostWeights.penalty must be non-negative"):
        CostWeights(0.5, 0.25, -1.0)
    with pytest.raises(LqmpcError):
        PaperLinearSystem(x0=[0.0, 0.1, 0.2])


def test_paper_matrices_are_read_only():
    env = PaperLinearSystem()
    with pytest.raises(ValueError):
        env.A[0, 0] = 2.0
    np.testing.assert_array_equal(PaperLinearSystem.A_TRUE, [[0.9, 0.35], [0.0, 1.1]])


def test_step_fast_path_gives_the_validated_numbers():
    """A finite float action takes the unvalidated path; other forms are validated: same step."""
    runs = []
    for form in (np.array([0.3]), [0.3], np.array([[0.3]]), 0.3):
        env = PaperLinearSystem(cost="mpcrl")
        env.reset(seed=5)
        out = []
        for _ in range(3):
            s, r, _, _, info = env.step(form)
            out.append((s, r, info["cost"], info["violation"], info["noise"]))
        runs.append(out)
    for other in runs[1:]:
        for (s, r, c, v, e), (s2, r2, c2, v2, e2) in zip(runs[0], other, strict=True):
            np.testing.assert_array_equal(s, s2)
            assert (r, c) == (r2, c2)
            np.testing.assert_array_equal(v, v2)
            np.testing.assert_array_equal(e, e2)
    env = PaperLinearSystem()
    env.reset(seed=0)
    x = env.state
    _, r, _, _, info = env.step(np.array([0.5]))
    assert -r == env.stage_cost(x, [0.5])  # step costs exactly what stage_cost says
    np.testing.assert_array_equal(info["violation"], env.constraint_violation(x))


def test_step_uses_overridden_cost_methods():
    class Doubled(PaperLinearSystem):
        def stage_cost(self, x, u):
            return 2.0 * super().stage_cost(x, u)

    env, ref = Doubled(), PaperLinearSystem()
    env.reset(seed=1)
    ref.reset(seed=1)
    assert env.step(np.array([0.2]))[1] == 2.0 * ref.step(np.array([0.2]))[1]
