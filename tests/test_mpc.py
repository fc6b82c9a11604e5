"""LinearMPC: agreement of forms and backends, exact sensitivities, Theorems 1 and 2, bad input.

Tolerances: value/u0/multipliers agree to 1e-6 across backends (every solution is refined
to the exact KKT point of its active set, so the observed spread is ~1e-12); finite
differences use h = 1e-6 (central), whose truncation error is zero for the piecewise
quadratic value function away from active-set changes and whose rounding error is
~1e-10/h = 1e-4 absolute at worst for values ~1, so 1e-5 relative to max(1, |g|) is an
honest bound only because values here are O(1-10) and solves are exact to ~1e-13.
"""

import numpy as np
import pytest

from lqmpc import (
    DifferentiationError,
    DimensionError,
    LinearMPC,
    OptionError,
    ParameterError,
    Theta,
)
from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import paper_linear_mpc
from lqmpc.lqr import cost_rotation, dlqr, modified_stage_cost, rotation_lmi
from lqmpc.mpc import THETA_FIELDS

CONFIGS = [
    ("condensed", "daqp"),
    ("condensed", "osqp"),
    ("sparse", "osqp"),
    ("sparse", "qpsolvers:clarabel"),
]


def closed_loop_states(n, seed=3):
    """States of the paper example's closed loop (the real plant), including violations."""
    mpc, th = paper_linear_mpc()
    env = PaperLinearSystem()
    s, _ = env.reset(seed=seed)
    out = []
    for _ in range(n):
        out.append(s.copy())
        s, *_ = env.step(mpc.policy(s, th))
    return np.array(out)


@pytest.fixture(scope="module")
def states():
    return closed_loop_states(300)


def test_closed_loop_visits_violations(states):
    assert np.sum(states[:, 0] < 0) > 10  # the test covers violating states


def _multipliers(sol):
    pd = sol.primal_dual
    return np.concatenate([pd.chi.ravel(), pd.mu_lb.ravel(), pd.mu_ub.ravel(), pd.sigma.ravel()])


def test_forms_and_backends_agree_on_closed_loop(states):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(len(states), 1))
    ref_mpc, th = paper_linear_mpc(form="condensed", solver="daqp")
    others = [paper_linear_mpc(form=f, solver=s)[0] for f, s in CONFIGS[1:]]
    worst = 0.0
    for s, a in zip(states, actions, strict=True):
        rv, rq = ref_mpc.value(s, th), ref_mpc.action_value(s, a, th)
        assert rv.success and rq.success
        for mpc in others:
            v, q = mpc.value(s, th), mpc.action_value(s, a, th)
            assert v.success and q.success, (mpc.form, mpc.solver, v.status, q.status)
            for x, y in ((rv, v), (rq, q)):
                err = max(
                    abs(x.value - y.value),
                    np.max(np.abs(x.u0 - y.u0)),
                    np.max(np.abs(_multipliers(x) - _multipliers(y))),
                )
                worst = max(worst, err)
    assert worst <= 1e-6, worst


def _random_point(rng, th0):
    v = th0.flatten() + 0.02 * rng.standard_normal(th0.n_learnable)
    s = rng.uniform([-0.2, -0.6], [1.2, 0.6])
    a = rng.uniform(-1, 1, 1)
    return th0.unflatten(v), s, a


def _fd_value(f, th, h=1e-6):
    v = th.flatten()
    out = np.empty_like(v)
    for i in range(v.size):
        e = np.zeros_like(v)
        e[i] = h
        out[i] = (f(th.unflatten(v + e)).value - f(th.unflatten(v - e)).value) / (2 * h)
    return out


@pytest.mark.parametrize(("form", "solver", "npoints"), [("condensed", "daqp", 100),
                                                         ("sparse", "osqp", 25)])
def test_grad_theta_matches_finite_differences(form, solver, npoints):
    mpc, th0 = paper_linear_mpc(form=form, solver=solver)
    th0 = th0.replace(learnable=tuple(THETA_FIELDS))  # every entry of θ
    rng = np.random.default_rng(1)
    checked = 0
    while checked < npoints:
        th, s, a = _random_point(rng, th0)
        for kind in "VQ":
            f = (lambda t, s=s: mpc.value(s, t)) if kind == "V" else (
                lambda t, s=s, a=a: mpc.action_value(s, a, t))
            sol = f(th)
            assert sol.success
            if sol.n_weakly_active:
                continue
            g = mpc.grad_theta(sol).flatten()
            fd = _fd_value(f, th)
            fd2 = _fd_value(f, th, h=5e-7)
            if np.max(np.abs(fd - fd2)) > 1e-6 * max(1, np.max(np.abs(fd))):
                continue  # an active-set change within h: not a differentiable point
            err = np.max(np.abs(g - fd)) / max(1.0, np.max(np.abs(fd)))
            assert err <= 1e-5, (kind, th.labels()[int(np.argmax(np.abs(g - fd)))], err)
        checked += 1


@pytest.mark.parametrize(("form", "solver"), [("condensed", "daqp"), ("sparse", "osqp")])
def test_policy_sensitivity_matches_finite_differences(form, solver):
    mpc, th0 = paper_linear_mpc(form=form, solver=solver)
    th0 = th0.replace(learnable=tuple(THETA_FIELDS))
    rng = np.random.default_rng(2)
    checked = 0
    h = 1e-6
    while checked < 25:
        th, s, _ = _random_point(rng, th0)
        sol = mpc.value(s, th)
        if sol.n_weakly_active:
            continue
        J = mpc.policy_sensitivity(s, th, solution=sol)
        assert J.shape == (th.n_learnable, 1)
        v = th.flatten()
        fd = np.empty_like(J)
        fd2 = np.empty_like(J)
        for i in range(v.size):
            e = np.zeros_like(v)
            e[i] = h
            fd[i] = (mpc.policy(s, th.unflatten(v + e)) - mpc.policy(s, th.unflatten(v - e))) / (
                2 * h)
            fd2[i] = (mpc.policy(s, th.unflatten(v + e / 2))
                      - mpc.policy(s, th.unflatten(v - e / 2))) / h
        if np.max(np.abs(fd - fd2)) > 1e-6 * max(1, np.max(np.abs(fd))):
            continue
        err = np.max(np.abs(J - fd)) / max(1.0, np.max(np.abs(fd)))
        assert err <= 1e-5, err
        checked += 1


def test_policy_sensitivity_agrees_with_osqp_adjoint():
    """OSQP's own adjoint derivative (d u0 / d QP data), chained through θ → QP data."""
    mpc, th0 = paper_linear_mpc(form="sparse", solver="osqp")
    th0 = th0.replace(learnable=("b", "x_lb", "x_ub", "f"))  # θ entering q, l, u only
    rng = np.random.default_rng(5)
    done = 0
    while done < 5:
        th, s, _ = _random_point(rng, th0)
        sol = mpc.value(s, th)
        if sol.n_weakly_active:
            continue
        ours = mpc.policy_sensitivity(s, th, solution=sol)[:, 0]
        backend = mpc._backend("V")
        dx = np.zeros(mpc.builder.n)
        dx[0] = 1.0
        backend.solver.adjoint_derivative_compute(dx=dx)
        dq, dl, du = backend.solver.adjoint_derivative_get_vec()
        # chain rule through the affine map θ -> (q, l, u), by differences of the builder
        data = mpc.builder.assemble(th)
        vec = mpc.builder.vectors(data, s, None)
        v = th.flatten()
        chained = np.empty_like(v)
        for i in range(v.size):
            e = np.zeros_like(v)
            e[i] = 1.0
            d1 = mpc.builder.assemble(th.unflatten(v + e))
            v1 = mpc.builder.vectors(d1, s, None)
            with np.errstate(invalid="ignore"):  # inf - inf on unbounded rows
                lo = np.concatenate([v1.lb - vec.lb, v1.l - vec.l])
                hi = np.concatenate([v1.ub - vec.ub, v1.u - vec.u])
            lo[~np.isfinite(lo)] = 0.0
            hi[~np.isfinite(hi)] = 0.0
            chained[i] = dq @ (v1.q - vec.q) + dl @ lo + du @ hi
        assert np.max(np.abs(chained - ours)) <= 1e-5 * max(1.0, np.max(np.abs(ours)))
        done += 1


def test_value_is_min_over_actions_of_q():
    mpc, th = paper_linear_mpc()
    s = np.array([0.3, -0.2])
    v = mpc.value(s, th)
    q_star = mpc.action_value(s, v.u0, th)
    assert q_star.value == pytest.approx(v.value, abs=1e-10)
    for a in np.linspace(-1, 1, 11):
        assert mpc.action_value(s, [a], th).value >= v.value - 1e-10


# ---------------------------------------------------------------- Theorem 1 and 2


def _theorem1_mpc(A, B, Ah, Bh, T, R, N, gamma, horizon, form="condensed", **opts):
    """MPC on the wrong model with L̂ of eq:hatL:Detail and terminal cost S (no constraints)."""
    lq = dlqr(A, B, T, R, N, gamma=gamma)
    Lh = modified_stage_cost(A, B, T, R, N, Ah, Bh, gamma=gamma)
    nx, nu = B.shape
    mpc = LinearMPC(nx, nu, horizon, gamma=gamma, form=form, solver="daqp" if form ==
                    "condensed" else "osqp", w=0.0, **opts)
    # the scheme's costs carry a ½: ½zᵀ(2W)z = zᵀWz
    th = Theta.create(nx, nu, A=Ah, B=Bh, H_l=2 * Lh.W, H_Vf=2 * lq.S)
    return mpc, th, lq, Lh


def test_theorem1_scalar_example_through_mpc():
    """u0 = −K⋆ s for N = 1..30 although the model's closed loop Â − B̂K⋆ = 1.5 is unstable.

    The optimal prediction grows like 1.5^k, so the stage costs of L̂ (T̂ = −5) reach
    5·2.25^N and cancel to V = 2: no formulation can beat a relative accuracy of
    ε·2.25^N in double precision; the tolerance is that bound (3.7e-5 at N = 30,
    1e-9 up to N ≈ 8). Prestabilised condensing keeps the QP itself well conditioned.
    """
    A = B = np.eye(1)
    Ah, Bh = 2 * np.eye(1), np.eye(1)
    for horizon in range(1, 31):
        mpc, th, lq, _ = _theorem1_mpc(A, B, Ah, Bh, np.eye(1), 2 * np.eye(1), np.zeros((1, 1)),
                                       1.0, horizon, prestabilize=True)
        tol = max(1e-9, 1e-15 * 2.25**horizon)
        for s in (-1.0, 0.5, 2.0):
            u0 = mpc.policy([s], th)
            assert u0 == pytest.approx(-lq.K @ [s], abs=tol * abs(s))
    assert lq.K[0, 0] == pytest.approx(0.5)


def test_condensed_warns_when_ill_conditioned():
    A = B = np.eye(1)
    mpc, th, _, _ = _theorem1_mpc(A, B, 2 * np.eye(1), np.eye(1), np.eye(1), 2 * np.eye(1),
                                  np.zeros((1, 1)), 1.0, 18)
    with pytest.warns(RuntimeWarning, match="prestabilize=True"):
        mpc.value([1.0], th)


@pytest.mark.parametrize("seed", range(6))
def test_theorem1_random_systems_through_mpc(seed):
    rng = np.random.default_rng(seed)
    nx = 2 + seed % 3
    nu = 1 + seed % 2
    A = rng.standard_normal((nx, nx)) * 0.6
    B = rng.standard_normal((nx, nu))
    Ah = A + 0.1 * rng.standard_normal((nx, nx))
    Bh = B + 0.1 * rng.standard_normal((nx, nu))
    M = rng.standard_normal((nx, nx))
    T = M @ M.T + np.eye(nx)
    R = np.eye(nu)
    N = 0.1 * rng.standard_normal((nx, nu))
    gamma = 0.95
    for horizon in (1, 2, 5, 13, 30):
        mpc, th, lq, _ = _theorem1_mpc(A, B, Ah, Bh, T, R, N, gamma, horizon)
        for _ in range(3):
            s = rng.standard_normal(nx)
            assert mpc.policy(s, th) == pytest.approx(-lq.K @ s, abs=1e-8)


def test_sparse_form_rejects_indefinite_lhat_and_points_to_condensed():
    A = B = np.eye(1)
    mpc, th, _, Lh = _theorem1_mpc(A, B, 2 * np.eye(1), np.eye(1), np.eye(1), 2 * np.eye(1),
                                   np.zeros((1, 1)), 1.0, 5, form="sparse")
    assert np.linalg.eigvalsh(Lh.W).min() < 0
    with pytest.raises(ParameterError, match="condensed"):
        mpc.value([1.0], th)


def test_condensed_rejects_nonconvex_reduced_hessian():
    mpc = LinearMPC(1, 1, 3, solver="daqp", form="condensed")
    th = Theta.create(1, 1, A=[[1.0]], B=[[1.0]], H_l=[[1.0, 0.0], [0.0, -1.0]])
    with pytest.raises(ParameterError, match="reduced"):
        mpc.value([0.0], th)


def test_theorem2_rotation_preserves_policy_and_sparse_accepts_it():
    """Rotated PD cost + λθ(x0) = −sᵀδS s: same policy and value; the sparse form accepts it."""
    A = np.array([[1.0, 0.3], [0.0, 0.9]])
    B = np.array([[0.0], [1.0]])
    Ah = np.array([[1.1, 0.2], [0.0, 1.0]])
    Bh = np.array([[0.1], [0.8]])
    T, R, N = np.eye(2), np.eye(1), np.zeros((2, 1))
    gamma = 0.9
    lq = dlqr(A, B, T, R, N, gamma=gamma)
    Lh = modified_stage_cost(A, B, T, R, N, Ah, Bh, gamma=gamma)
    rot = rotation_lmi(Lh.W, lq.K, Ah, Bh, gamma=gamma)
    assert rot.feasible and np.linalg.eigvalsh(rot.rotated).min() > 0
    assert np.allclose(rot.rotated, Lh.W + cost_rotation(lq.K, rot.dS, rot.dR, Ah, Bh,
                                                          gamma=gamma))
    for horizon in (1, 4, 10):
        base = LinearMPC(2, 1, horizon, gamma=gamma, form="condensed", w=0.0)
        th = Theta.create(2, 1, A=Ah, B=Bh, H_l=2 * Lh.W, H_Vf=2 * lq.S)
        rotated = Theta.create(2, 1, A=Ah, B=Bh, H_l=2 * rot.rotated, H_Vf=2 * (lq.S + rot.dS),
                               H_lam=-2 * rot.dS)
        sparse = LinearMPC(2, 1, horizon, gamma=gamma, form="sparse", w=0.0)
        for s in ([1.0, -0.5], [0.2, 0.7]):
            v0 = base.value(s, th)
            v1 = sparse.value(s, rotated)
            assert v1.success
            assert v1.u0 == pytest.approx(v0.u0, abs=1e-7)
            assert v1.u0 == pytest.approx(-lq.K @ s, abs=1e-7)
            assert v1.value == pytest.approx(v0.value, abs=1e-7)


# ---------------------------------------------------------------- failures and bad input


def test_infeasible_action_is_a_status_and_grad_refuses():
    mpc, th = paper_linear_mpc()
    sol = mpc.action_value([0.1, 0.1], [1.5], th)
    assert sol.status == "infeasible" and not sol.success and np.isnan(sol.value)
    with pytest.raises(DifferentiationError, match="failed solve"):
        mpc.grad_theta(sol)
    with pytest.raises(DifferentiationError, match="failed solve"):
        mpc.grad_vector(sol)  # the agents' fast path refuses too
    with pytest.raises(ParameterError, match="a must be finite"):
        mpc.action_value([0.1, 0.1], np.array([np.nan]), th)


@pytest.mark.parametrize("prestabilize", [False, True])
def test_flat_gradient_is_grad_theta_flattened(prestabilize):
    mpc, th0 = paper_linear_mpc(prestabilize=prestabilize)
    rng = np.random.default_rng(3)
    for learnable in (("V0", "A", "b"), tuple(THETA_FIELDS), ("x_ub", "H_l")):
        th = th0.replace(learnable=learnable)
        th = th.unflatten(th.flatten() + 0.01 * rng.standard_normal(th.n_learnable))
        s = rng.uniform([-0.3, -0.8], [1.2, 0.8])
        for sol in (mpc.value(s, th), mpc.action_value(s, rng.uniform(-1, 1, 1), th)):
            ref = mpc.grad_theta(sol, allow_subgradient=True).flatten()
            np.testing.assert_array_equal(mpc.grad_vector(sol, allow_subgradient=True), ref)


def test_bad_state_and_theta_shapes():
    mpc, th = paper_linear_mpc()
    with pytest.raises(DimensionError, match="s must have length 2"):
        mpc.value([0.0, 0.0, 0.0], th)
    with pytest.raises(DimensionError, match="a must have length 1"):
        mpc.action_value([0.0, 0.0], [0.0, 1.0], th)
    with pytest.raises(ParameterError, match="s must be finite"):
        mpc.value([np.nan, 0.0], th)
    with pytest.raises(ParameterError, match="a must be finite"):
        mpc.action_value([0.0, 0.0], [np.inf], th)
    other = Theta.create(3, 1)
    with pytest.raises(DimensionError, match="nx=3"):
        mpc.value([0.0, 0.0], other)
    with pytest.raises(ParameterError, match="lqmpc.Theta"):
        mpc.value([0.0, 0.0], {"A": 1})


def test_unknown_solver_and_form():
    with pytest.raises(OptionError, match="unknown solver 'gurobi-ish'"):
        LinearMPC(2, 1, 5, solver="gurobi-ish")
    with pytest.raises(OptionError, match="unknown form"):
        LinearMPC(2, 1, 5, form="dense")
    with pytest.raises(OptionError, match="qpsolvers"):
        LinearMPC(2, 1, 5, solver="qpsolvers:not-a-solver")
    with pytest.raises(OptionError, match="condensed"):
        LinearMPC(2, 1, 5, form="sparse", solver="daqp")


def test_bad_scheme_options():
    with pytest.raises(ParameterError, match="horizon"):
        LinearMPC(2, 1, 0)
    with pytest.raises(ParameterError, match="gamma"):
        LinearMPC(2, 1, 5, gamma=1.2)
    with pytest.raises(DimensionError, match="u_lb must have length 1"):
        LinearMPC(2, 1, 5, u_lb=[0, 0])
    with pytest.raises(ParameterError, match="w must be finite and ≥ 0"):
        LinearMPC(2, 1, 5, w=-1.0)
    with pytest.raises(ParameterError, match="w must be > 0 for every state with a finite bound"):
        LinearMPC(2, 1, 5, x_lb=[0, -np.inf], w=[0.0, 1.0])
    LinearMPC(2, 1, 5, x_lb=[0, -np.inf], w=[1.0, 0.0])  # unbounded state: no slack, fine
    with pytest.raises(ParameterError, match="x_lb must be ≤ x_ub"):
        LinearMPC(2, 1, 5, x_lb=[1, 1], x_ub=[0, 0])


def test_theta_validation():
    with pytest.raises(DimensionError, match="θ field A must have shape"):
        Theta.create(2, 1, A=np.eye(3))
    with pytest.raises(ParameterError, match="θ field b must be finite"):
        Theta.create(2, 1, b=[0.0, np.nan])
    with pytest.raises(ParameterError, match="θ field H_l must be symmetric"):
        Theta.create(2, 1, H_l=np.arange(9.0).reshape(3, 3))
    with pytest.raises(ParameterError, match="unknown θ field"):
        Theta.create(2, 1, Q=np.eye(2))
    with pytest.raises(ParameterError, match="learnable"):
        Theta.create(2, 1, learnable=("nope",))


def test_theta_flatten_roundtrip_and_frozen():
    _, th = paper_linear_mpc()
    v = th.flatten()
    assert v.size == th.n_learnable == 1 + 2 + 2 + 2 + 3 + 4 + 2
    assert len(th.labels()) == v.size
    th2 = th.unflatten(v + 1.0)
    assert np.allclose(th2.flatten(), v + 1.0)
    assert th2.unflatten(v).allclose(th)
    with pytest.raises(ValueError):
        th.A[0, 0] = 3.0  # read-only arrays
    with pytest.raises(Exception):  # noqa: B017 - frozen dataclass
        th.nx = 3
    assert Theta.from_dict(th.to_dict()).allclose(th)
    with pytest.raises(DimensionError, match="vector must have length"):
        th.unflatten(v[:-1])


def test_warm_and_cold_give_same_solution(states):
    mpc, th = paper_linear_mpc(form="sparse", solver="osqp")
    for s in states[:30]:
        w = mpc.value(s, th, warm=True)
        c = mpc.value(s, th, warm=False)
        assert abs(w.value - c.value) <= 1e-9 and np.allclose(w.u0, c.u0, atol=1e-9)


def test_daqp_theta_update_without_state_rows():
    """Regression: DAQP cannot update an empty constraint matrix (no bounded state)."""
    mpc = LinearMPC(2, 1, 1, gamma=0.9, w=0.0)
    th = Theta.create(2, 1, A=np.eye(2), B=[[0], [1]], H_l=np.eye(3), H_Vf=np.eye(2))
    assert mpc.action_value([1, 0], [0.1], th).success
    th2 = th.replace(A=1.1 * np.eye(2))
    ref = LinearMPC(2, 1, 1, gamma=0.9, w=0.0).action_value([1, 0], [0.1], th2)
    assert mpc.action_value([1, 0], [0.1], th2).value == pytest.approx(ref.value, abs=1e-12)


def test_clone_and_pickle_after_solving():
    import pickle

    mpc, th = paper_linear_mpc()
    s = np.array([0.2, -0.1])
    v = mpc.value(s, th)
    for other in (mpc.clone(), pickle.loads(pickle.dumps(mpc))):
        w = other.value(s, th)
        assert w.success and w.value == pytest.approx(v.value, abs=1e-12)
        assert other._backends is not mpc._backends


def test_no_constraints_and_long_horizon_sparse_default():
    mpc = LinearMPC(2, 1, 200)
    assert mpc.form == "sparse" and mpc.solver == "riccati"  # issue 16: form and solver "auto"
    th = Theta.create(2, 1, A=[[1, 0.1], [0, 1]], B=[[0], [0.1]], H_l=np.eye(3), H_Vf=np.eye(2))
    sol = mpc.value([1.0, 0.0], th)
    assert sol.success
    small = LinearMPC(2, 1, 10)
    assert small.form == "condensed" and small.solver == "daqp"


@pytest.mark.parametrize("dependent", [False, True])
def test_licq_sparse_and_dense_tests_agree(dependent, monkeypatch):
    """The sparse LICQ test (large problems) agrees with the dense rank test."""
    import lqmpc.mpc.kkt as mpc_module
    from lqmpc.mpc.kkt import licq as _licq

    mpc, th = paper_linear_mpc(form="sparse", solver="osqp")
    s = np.array([0.5, 0.0])
    sol = mpc.value(s, th)
    data = mpc._data(th)
    vec = mpc.builder.vectors(data, s, None)
    z = sol._z.copy()
    b = mpc.builder
    if dependent:
        # x_1[0] at both its lower and upper bound rows (x + σ ≥ v, x − σ ≤ v) with σ_1[0] = 0
        # at its bound: three constraints on two variables, linearly dependent
        z[b.n_u] = 0.0
        v = z[b.ix0]
        lo_row = b.n_bounded + b.N * b.nx
        hi_row = lo_row + b.n_sigma
        vec.lo_all[lo_row] = v
        vec.hi_all[hi_row] = v
    dense = _licq(data, vec, b, z, 1e-8)
    assert dense is (not dependent)
    monkeypatch.setattr(mpc_module, "_LICQ_DENSE_MAX", 0)
    assert _licq(data, vec, b, z, 1e-8) == dense


def test_unflatten_fast_construction_keeps_the_invariants():
    th = Theta.create(2, 1, learnable=("H_l", "A", "x_ub"))
    vec = np.arange(th.n_learnable, dtype=float)
    new = th.unflatten(vec)
    assert type(new) is Theta and new.learnable == th.learnable
    np.testing.assert_array_equal(new.H_l, new.H_l.T)  # symmetrised
    np.testing.assert_array_equal(new.A, vec[9:13].reshape(2, 2))
    for k in THETA_FIELDS:
        assert not new[k].flags.writeable
    vec[0] = 99.0  # the caller's vector is copied
    assert new.H_l[0, 0] == 0.0
    np.testing.assert_array_equal(new.unflatten(new.flatten()).flatten(), new.flatten())
    with pytest.raises(DimensionError, match="vector must have length 15"):
        th.unflatten(np.zeros(3))
    with pytest.raises(ParameterError, match="vector must be finite"):
        th.unflatten(np.full(15, np.nan))
