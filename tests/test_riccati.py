"""The Riccati interior-point backend of the sparse form (issue 16, long horizons).

References: the scheme's definition solved by cvxpy + Clarabel (tests/reference_qp.py), the
condensed form with DAQP (an exact active-set solve) and the sparse form with OSQP.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from reference_qp import problem_of, reference

from lqmpc import LinearMPC, Theta
from lqmpc.examples import paper_linear_mpc
from lqmpc.exceptions import OptionError
from lqmpc.kernels import riccati as K
from lqmpc.mpc.scaling import ruiz, scale_data, scale_vectors, unscale
from lqmpc.solvers import make_backend
from lqmpc.solvers.riccati_ import stage_data


def _random(seed, nx=3, nu=2, N=8, gamma=0.95, H=None):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((nx, nx))
    A *= 1.05 / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((nx, nu))
    Q, R = np.eye(nx), 0.5 * np.eye(nu)
    S = sla.solve_discrete_are(np.sqrt(gamma) * A, np.sqrt(gamma) * B, Q, R)
    kw = dict(gamma=gamma, u_lb=-np.ones(nu), u_ub=np.ones(nu), x_lb=-0.6 * np.ones(nx),
              x_ub=0.6 * np.ones(nx), w=10.0)
    H = sla.block_diag(Q, R) if H is None else H
    th = Theta.create(nx, nu, A=A, B=B, H_l=H, H_Vf=S, h_l=0.1 * rng.standard_normal(nx + nu),
                      f=0.05 * rng.standard_normal(nx + nu), b=0.05 * rng.standard_normal(nx))
    states = rng.uniform(-1.2, 1.2, (4, nx))
    return kw, th, states


@pytest.mark.parametrize("seed", range(4))
def test_riccati_matches_clarabel_and_daqp_on_random_problems(seed):
    kw, th, states = _random(seed)
    ric = LinearMPC(3, 2, 8, form="sparse", solver="riccati", **kw)
    cond = LinearMPC(3, 2, 8, form="condensed", **kw)
    P = problem_of(ric, th)
    rng = np.random.default_rng(seed)
    for s in states:
        a = rng.uniform(-1, 1, 2)
        for r, c, ref in ((ric.value(s, th), cond.value(s, th), reference(P, s)),
                          (ric.action_value(s, a, th), cond.action_value(s, a, th),
                           reference(P, s, a))):
            assert r.success and c.success and r.backend == "riccati"
            assert r.value == pytest.approx(c.value, rel=1e-9, abs=1e-10)
            assert r.value == pytest.approx(ref[1], rel=1e-6, abs=1e-7)
            np.testing.assert_allclose(r.u0, c.u0, atol=1e-7)
            # exact multipliers: the gradients of the two forms agree
            np.testing.assert_allclose(ric.grad_theta(r, allow_subgradient=True).flatten(),
                                       cond.grad_theta(c, allow_subgradient=True).flatten(),
                                       rtol=1e-6, atol=1e-7)


def test_policy_sensitivity_with_the_riccati_backend():
    mpc, th = paper_linear_mpc(form="sparse", solver="riccati")
    ref, _ = paper_linear_mpc()
    for s in ([0.3, 0.1], [0.9, -0.5], [0.1, 0.5]):
        np.testing.assert_allclose(mpc.policy_sensitivity(s, th), ref.policy_sensitivity(s, th),
                                   rtol=1e-6, atol=1e-8)


def _indefinite(reduced_pd: bool):
    """A stage cost with a negative state eigenvalue; the terminal cost decides convexity."""
    nx, nu, N = 2, 1, 6
    A = np.array([[0.9, 0.2], [0.0, 0.8]])
    B = np.array([[0.1], [1.0]])
    H = np.diag([-0.05, 0.2, 1.0])  # indefinite stage cost (the L̂ of Theorem 1 is)
    Vf = np.eye(2) * (2.0 if reduced_pd else -30.0)
    th = Theta.create(nx, nu, A=A, B=B, H_l=H, H_Vf=Vf)
    kw = dict(gamma=0.9, u_lb=[-1.0], u_ub=[1.0], x_lb=[-0.5, -0.5], x_ub=[0.5, 0.5], w=10.0)
    return nx, nu, N, th, kw


def test_indefinite_stage_cost_with_positive_definite_reduced_hessian():
    nx, nu, N, th, kw = _indefinite(True)
    cond = LinearMPC(nx, nu, N, form="condensed", **kw)
    ric = LinearMPC(nx, nu, N, form="sparse", solver="riccati", **kw)
    assert np.linalg.eigvalsh(cond._data(th).extra["Puu"]).min() > 0
    for s in ([0.4, -0.3], [-0.45, 0.45], [0.1, 0.2]):
        a, b = cond.value(s, th), ric.value(s, th)
        assert a.success and b.success
        assert b.value == pytest.approx(a.value, rel=1e-9, abs=1e-10)
        np.testing.assert_allclose(b.u0, a.u0, atol=1e-7)
    # OSQP's sparse form refuses the same θ (it needs convex stage costs)
    with pytest.raises(Exception, match="indefinite"):
        LinearMPC(nx, nu, N, form="sparse", **kw).value([0.1, 0.2], th)


def test_not_positive_definite_reduced_hessian_is_reported():
    nx, nu, N, th, kw = _indefinite(False)
    ric = LinearMPC(nx, nu, N, form="sparse", solver="riccati", **kw)
    sol = ric.value([0.1, 0.2], th)
    assert not sol.success and sol.status == "nonconvex"
    assert "not positive definite" in sol.message
    st = stage_data(ric.builder, ric._data(th))
    fix = np.zeros((N, nu), bool)
    assert not K.reduced_pd_numpy(st["Q"], st["S"], st["R"], st["A"], st["B"], fix)


def _kernel_inputs(seed):
    kw, th, states = _random(seed, nx=3, nu=2, N=6)
    mpc = LinearMPC(3, 2, 6, form="sparse", solver="riccati", **kw)
    be = mpc._backend("V")
    data = mpc._data(th)
    return mpc, be, data, mpc.builder.vectors(data, states[0], None)


@pytest.mark.skipif(K.riccati_ipm_nb is None, reason="numba is not installed")
@pytest.mark.parametrize("seed", range(3))
def test_numba_kernel_agrees_with_numpy_twin(seed, monkeypatch):
    import lqmpc.solvers.riccati_ as adapter

    mpc, be, data, vec = _kernel_inputs(seed)
    out = {}
    for name in ("riccati_ipm_numpy", "riccati_ipm_nb"):
        monkeypatch.setattr(adapter, "riccati_ipm", getattr(K, name))
        raw = be.solve(data, vec, warm=False)  # the interior point (no last working set)
        out[name] = raw
        assert raw.status == "optimal"
    a, b = out["riccati_ipm_numpy"], out["riccati_ipm_nb"]
    assert a.iterations == b.iterations
    np.testing.assert_allclose(a.z, b.z, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(a.y, b.y, rtol=1e-9, atol=1e-12)
    st = stage_data(mpc.builder, data)
    fix = np.zeros((6, 2), bool)
    args = (st["Q"], st["S"], st["R"], st["A"], st["B"], fix)
    assert K.reduced_pd_numpy(*args) is bool(K.reduced_pd_nb(*args)) is True


def test_equilibrated_qp_gives_the_same_point():
    """The adapter reads any diagonally scaled version of the QP (the pipeline's Ruiz form)."""
    mpc, be, data, vec = _kernel_inputs(0)
    S, sdata = ruiz(data, mpc.builder.n_bounded), None
    sdata = scale_data(data, S)
    raw = be.solve(data, vec)
    sraw = be.solve(sdata, scale_vectors(vec, S))
    assert raw.status == sraw.status == "optimal"
    z, y = unscale(sraw.z, sraw.y, S, vec.nb)
    np.testing.assert_allclose(z, raw.z, atol=1e-7)
    np.testing.assert_allclose(y, raw.y, rtol=1e-5, atol=1e-6)


def test_options_are_checked():
    with pytest.raises(OptionError, match="max_iter"):
        LinearMPC(2, 1, 5, form="sparse", solver="riccati", solver_options={"eps": 1.0})
    with pytest.raises(OptionError, match="sparse"):
        LinearMPC(2, 1, 5, form="condensed", solver="riccati")
    mpc = LinearMPC(2, 1, 5, form="sparse", solver="riccati", solver_options={"max_iter": 3})
    th = Theta.create(2, 1, A=np.eye(2), B=[[0.0], [1.0]], H_l=np.eye(3), H_Vf=np.eye(2))
    assert make_backend("riccati", mpc.builder, {"max_iter": 3}, False).settings["max_iter"] == 3
    assert mpc.value([0.1, 0.2], th).u0.shape == (1,)


# ---------------------------------------------------------------------- long horizons
def test_auto_keeps_the_paper_example_and_picks_riccati_for_long_horizons():
    mpc10, _ = paper_linear_mpc(horizon=10)
    assert (mpc10.form, mpc10.solver) == ("condensed", "daqp")
    for N in (80, 160):
        mpc, _ = paper_linear_mpc(horizon=N)
        assert (mpc.form, mpc.solver) == ("sparse", "riccati")
    explicit, _ = paper_linear_mpc(horizon=80, form="sparse")
    assert explicit.solver == "osqp"  # an explicit form keeps the registry's default


def test_long_horizon_with_the_defaults_succeeds_and_matches_clarabel():
    """Reduced acceptance of issue 16: N = 80 on 10 states (the benchmark runs N ≤ 160 on 40)."""
    mpc, th = paper_linear_mpc(horizon=80)
    P = problem_of(mpc, th)
    rng = np.random.default_rng(0)
    states = np.column_stack([rng.uniform(-0.2, 1.2, 10), rng.uniform(-1, 1, 10)])
    states[0] = [0.03242225, -0.06808291]  # failed with the old defaults at N = 40 and 160
    for s in states:
        sol = mpc.value(s, th)
        assert sol.success, sol.message
        status, value, u0, _ = reference(P, s)
        assert status == "optimal"
        assert sol.value == pytest.approx(value, abs=1e-6)
        np.testing.assert_allclose(sol.u0, u0, atol=1e-5)  # Clarabel's own accuracy
        g = mpc.grad_theta(sol, allow_subgradient=True).flatten()
        assert np.isfinite(g).all()


@pytest.mark.parametrize("seed", range(6))
def test_riccati_matches_daqp_over_the_scheme_options(seed):
    """Infinite bounds, quadratic slack weights, terminal/x0 constraints, discounting."""
    rng = np.random.default_rng(100 + seed)
    nx, nu, N = int(rng.integers(1, 5)), int(rng.integers(1, 3)), int(rng.integers(2, 12))
    A = rng.standard_normal((nx, nx))
    A *= rng.uniform(0.5, 1.2) / max(abs(np.linalg.eigvals(A)))
    M = rng.standard_normal((nx + nu, nx + nu))
    kw = dict(gamma=float(rng.uniform(0.8, 1)),
              u_lb=np.where(rng.random(nu) < 0.3, -np.inf, -rng.uniform(0.3, 1, nu)),
              u_ub=np.where(rng.random(nu) < 0.3, np.inf, rng.uniform(0.3, 1, nu)),
              x_lb=np.where(rng.random(nx) < 0.3, -np.inf, -rng.uniform(0.2, 1, nx)),
              x_ub=np.where(rng.random(nx) < 0.3, np.inf, rng.uniform(0.2, 1, nx)),
              w=float(rng.uniform(1, 50)), w2=float(rng.choice([0.0, 0.0, 1.0])),
              constrain_x0=bool(rng.random() < 0.7), constrain_terminal=bool(rng.random() < 0.5),
              discount_f=bool(rng.random() < 0.5), discount_slack=bool(rng.random() < 0.7))
    th = Theta.create(nx, nu, A=A, B=rng.standard_normal((nx, nu)),
                      H_l=M @ M.T / (nx + nu) + 0.1 * np.eye(nx + nu), H_Vf=np.eye(nx),
                      h_l=0.3 * rng.standard_normal(nx + nu), f=0.1 * rng.standard_normal(nx + nu),
                      b=0.1 * rng.standard_normal(nx), x_lb=0.05 * rng.standard_normal(nx),
                      x_ub=0.05 * rng.standard_normal(nx))
    ric = LinearMPC(nx, nu, N, form="sparse", solver="riccati", **kw)
    cond = LinearMPC(nx, nu, N, form="condensed", **kw)
    for _ in range(3):
        s = rng.uniform(-1.5, 1.5, nx)
        a = np.clip(rng.uniform(-1, 1, nu), kw["u_lb"], kw["u_ub"])
        for r, c in ((ric.value(s, th), cond.value(s, th)),
                     (ric.action_value(s, a, th), cond.action_value(s, a, th))):
            assert r.success and c.success
            assert "solved in" not in r.message  # no fallback form was needed
            assert r.value == pytest.approx(c.value, rel=1e-8, abs=1e-8)
            np.testing.assert_allclose(r.u0, c.u0, atol=1e-6)


@pytest.mark.parametrize("s", [[0.01283804, 0.02034173], [0.01223826, 0.02052693]])
def test_long_horizon_small_cost_state_is_optimal(s):
    """N = 160 near the origin: the interior point stops on a gap small against the cost.

    These states of a closed loop of the plant were 'inaccurate' when the interior point
    stopped on the mean complementarity alone (gap 2.3e-9, 1.2e-6 of the cost: above the
    acceptance test's 1e-6); every fallback form failed too.
    """
    mpc, th = paper_linear_mpc(horizon=160)
    assert (mpc.form, mpc.solver) == ("sparse", "riccati")
    sol = mpc.value(np.array(s), th)
    assert sol.success, sol.message
    status, value, u0, _ = reference(problem_of(mpc, th), np.array(s))  # cvxpy + Clarabel
    assert status == "optimal"
    assert sol.value == pytest.approx(value, rel=1e-6, abs=1e-8)
    np.testing.assert_allclose(sol.u0, u0, atol=1e-5)
