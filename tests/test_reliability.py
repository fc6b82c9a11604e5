"""Issue 14, numerical core: no false success, no silent coercion, no foreign solution.

One test (or one parametrised family) per defect of the issue, each forcing its case:

1. non-finite numbers are never optimal and never poison the next solve;
2. a badly scaled or long unstable problem is solved exactly or reported as failed, and the
   acceptance test cannot be fooled by a 0.2 % error (scale-invariant);
3. complex input, an unvalidated raw θ, ``tol ≤ 0`` and unknown solver options are refused;
4. a solution is tied to its scheme and its point;
8. (API part) every bad input of the public constructors raises an ``LqmpcError`` that names
   the argument.
"""

from __future__ import annotations

import pickle
import warnings

import numpy as np
import pytest
from reference_qp import problem_of, reference

from lqmpc import LinearMPC, Theta, TreeMPC
from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import mpcrl_linear_mpc, paper_linear_mpc, paper_tree_mpc
from lqmpc.exceptions import (
    DifferentiationError,
    DimensionError,
    LqmpcError,
    OptionError,
    ParameterError,
)
from lqmpc.kernels import kkt as kkt_kernels
from lqmpc.kernels import verify as verify_kernels
from lqmpc.learning import QLearning, lstd_q_learning, rules
from lqmpc.mpc import kkt as mpc_kkt
from lqmpc.mpc import pipeline
from lqmpc.mpc.solution import MPCSolution
from lqmpc.solvers.base import RawResult
from lqmpc.solvers.daqp_ import DaqpBackend
from lqmpc.solvers.osqp_ import OsqpBackend
from lqmpc.tree import TreeTheta

S = np.array([0.3, 0.1])
UNSTABLE = [[1.3, 0.25], [0.0, 1.25]]


def _scaled_paper(d, **options):
    """The paper's example in the states ``x' = diag(d) x`` (the same problem)."""
    mpc0, th0 = paper_linear_mpc()
    D, Di = np.diag(d), np.diag(1.0 / np.asarray(d))
    v = th0.values
    T = np.block([[Di, np.zeros((2, 1))], [np.zeros((1, 2)), np.eye(1)]])
    sym = lambda M: 0.5 * (M + M.T)  # noqa: E731
    th = Theta.create(2, 1, A=D @ v["A"] @ Di, B=D @ v["B"], H_l=sym(T.T @ v["H_l"] @ T),
                      H_Vf=sym(Di @ v["H_Vf"] @ Di))
    mpc = LinearMPC(2, 1, 10, gamma=0.9, u_lb=[-1.0], u_ub=[1.0], x_lb=D @ [0.0, -1.0],
                    x_ub=D @ [1.0, 1.0], w=0.5 * np.array([100.0, 100.0]) / np.asarray(d),
                    constrain_terminal=False, **options)
    return mpc0, th0, mpc, th


# ---------------------------------------------------------------------- 1. non-finite numbers
def test_nonfinite_theta_fails_and_does_not_poison_the_next_warm_solve():
    mpc, th = paper_linear_mpc()
    bad = mpc.value(S, th.replace(H_l=np.diag([1e300] * 3)))
    assert not bad.success and np.isnan(bad.value) and np.isnan(bad.u0).all()
    good = mpc.value(S, th)  # warm, right after the failure
    ref = paper_linear_mpc()[0].value(S, th, warm=False)
    assert good.success
    assert good.value == pytest.approx(ref.value, rel=1e-12)
    assert good.u0 == pytest.approx(ref.u0, abs=1e-12)
    assert np.isfinite(mpc.policy(S, th)).all()


def _nan_result(self, data, vec, warm=True):
    n, m = self.builder.n, self.builder.n_bounded + self.builder.m
    return RawResult(np.full(n, np.nan), np.full(m, np.nan), "optimal", 1, 0.0, exact=True)


def test_nonfinite_backend_point_is_never_optimal_and_drops_the_warm_start(monkeypatch):
    mpc, th = paper_linear_mpc()
    ref = mpc.value(S, th)
    assert "V" in mpc._backends
    monkeypatch.setattr(DaqpBackend, "solve", _nan_result)
    sol = mpc.value(S, th)  # DAQP returns NaN: another form (sparse/OSQP) answers
    assert sol.success and sol.form == "sparse"
    assert sol.value == pytest.approx(ref.value, rel=1e-9)
    assert "V" not in mpc._backends  # the failed workspace is gone
    monkeypatch.setattr(OsqpBackend, "solve", _nan_result)
    sol = mpc.value(S, th)  # every backend returns NaN: a failure, nothing is NaN-"optimal"
    assert not sol.success and np.isnan(sol.value) and np.isnan(sol.u0).all()
    assert not [k for k in mpc._backends if k == "V" or k[1:] == ("V",)]
    monkeypatch.undo()
    again = mpc.value(S, th)
    assert again.success and again.value == pytest.approx(ref.value, rel=1e-12)


@pytest.mark.parametrize("where", ["z", "y"])
def test_acceptance_kernels_refuse_nonfinite_points(where):
    mpc, th = paper_linear_mpc()
    att = mpc._solve_core("V", S, None, th, True)
    z, y = att.z.copy(), att.y.copy()
    (z if where == "z" else y)[1] = np.nan
    d, v = att.data, att.vec
    assert mpc_kkt.kkt_check(d, v, mpc.builder, z, y, mpc.tol)[0] == np.inf
    args = (np.asarray(d.P), np.asarray(d.C), v.q, v.lo_all, v.hi_all, z, y, v.nb)
    assert kkt_kernels.kkt_relative_numpy(*args) == (np.inf, np.inf)
    assert kkt_kernels.kkt_relative(*args) == (np.inf, np.inf)
    verdict = mpc._accept(mpc.builder, d, v, z, y, att.value, th, S, None, att.stage0[0])
    assert not verdict.ok and "finite" in verdict.reason


@pytest.mark.parametrize(("options", "name"), [
    ({"u_lb": [np.inf], "u_ub": [np.inf]}, "u_lb"),
    ({"u_ub": [-np.inf]}, "u_ub"),
    ({"x_lb": [np.inf, -1.0]}, "x_lb"),
    ({"x_ub": [1.0, -np.inf]}, "x_ub"),
])
def test_bounds_no_value_satisfies_are_refused_by_name(options, name):
    with pytest.raises(ParameterError, match=name):
        LinearMPC(2, 1, 5, **options)


# ---------------------------------------------------------------------- 2. no wrong success
@pytest.mark.parametrize("options", [{}, {"form": "sparse"}, {"solver": "qpsolvers"},
                                     {"form": "condensed", "prestabilize": True}])
def test_long_unstable_horizon_is_solved_exactly(options):
    """N = 60, eigenvalues 1.3 and 1.25: was 2.75494 (condensed/DAQP) with success=True."""
    mpc, th = paper_linear_mpc(horizon=60, **options)
    th = th.replace(A=UNSTABLE)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        sol = mpc.value(S, th)
    status, value, u0, _ = reference(problem_of(mpc, th), S)
    assert status == "optimal" and value == pytest.approx(2.74893003, rel=1e-8)
    assert sol.success
    assert sol.value == pytest.approx(value, rel=1e-8)
    assert sol.u0 == pytest.approx(u0, abs=1e-7)


def test_ill_conditioned_condensed_hessian_switches_form_and_warns():
    mpc, th = paper_linear_mpc(horizon=60, form="condensed")
    with pytest.warns(RuntimeWarning, match="prestabilize=True"):
        sol = mpc.value(S, th.replace(A=UNSTABLE))
    assert sol.success and "prestabilized" in sol.message
    assert mpc._data(th.replace(A=UNSTABLE)).extra["cond"] > pipeline.COND_SWITCH


@pytest.mark.parametrize("d", [(1e-4, 1e4), (1e4, 1e-4), (1e-6, 1e6)])
@pytest.mark.parametrize("form", ["condensed", "sparse"])
def test_badly_scaled_states_give_the_unscaled_solution(d, form):
    """The paper's example in rescaled states: the same value and input, or a failure."""
    mpc0, th0, mpc, th = _scaled_paper(np.array(d), form=form)
    successes = 0
    for s in ([0.3, 0.1], [0.9, -0.5], [0.1, 0.5], [0.5, 0.5], [-0.2, 0.3]):
        s = np.array(s)
        ref = mpc0.value(s, th0)
        sol = mpc.value(np.asarray(d) * s, th)
        if sol.success:
            successes += 1
            assert sol.value == pytest.approx(ref.value, rel=1e-6, abs=1e-12)
            assert sol.u0 == pytest.approx(ref.u0, abs=1e-6)
    assert successes == 5  # the sparse form used to fail on (1e4, 1e-4): equilibrated now


def test_reported_value_must_be_the_cost_of_the_returned_primal(monkeypatch):
    mpc, th = paper_linear_mpc()
    orig = LinearMPC._qp_value
    monkeypatch.setattr(LinearMPC, "_qp_value",
                        lambda self, *a: 1.002 * orig(self, *a))  # a 0.2 % error
    sol = mpc.value(S, th)
    assert not sol.success and np.isnan(sol.value)
    assert "differs from the cost" in sol.message


@pytest.mark.parametrize("cost_scale", [1.0, 1e-9, 1e9])
def test_a_point_off_by_0_2_percent_is_refused_at_any_cost_scale(cost_scale):
    """Scale-invariance: with the cost scaled down, the old absolute KKT test passes it."""
    mpc0, th0 = paper_linear_mpc()
    v = th0.values
    th = th0.replace(H_l=cost_scale * v["H_l"], H_Vf=cost_scale * v["H_Vf"])
    mpc = LinearMPC(2, 1, 10, gamma=0.9, u_lb=[-1.0], u_ub=[1.0], x_lb=[0.0, -1.0],
                    x_ub=[1.0, 1.0], w=cost_scale * 50.0, constrain_terminal=False)
    s = np.array([0.1, 0.2])  # an interior solution: u0 is free
    att = mpc._solve_core("V", s, None, th, True)
    assert att.success
    z = att.z.copy()
    z[: mpc.horizon] *= 1.002
    d, vec = att.data, att.vec
    res_old = mpc_kkt.kkt_check(d, vec, mpc.builder, z, att.y, mpc.tol)[0]
    quad = mpc_kkt.kkt_check(d, vec, mpc.builder, z, att.y, mpc.tol)[2]
    verdict = mpc._accept(mpc.builder, d, vec, z, att.y, mpc._qp_value(d, vec, quad,
                          att.stage0[3]), th, s, None, att.stage0[0])
    assert not verdict.ok
    if cost_scale == 1e-9:
        assert res_old < 100 * mpc.tol  # what the KKT residual alone would have accepted


def test_soft_bound_violation_is_refused_when_it_hides_value():
    """A point whose slack is short of the bound's violation hides ``w × violation``."""
    mpc, th = paper_linear_mpc()
    s = np.array([-0.5, -0.9])  # violates x̲ = 0: positive slacks at the optimum
    att = mpc._solve_core("V", s, None, th, True)
    assert att.success
    sig = att.z[mpc.builder.n_u:]
    assert sig.max() > 1e-3
    z = att.z.copy()
    z[mpc.builder.n_u:] *= 0.998  # slacks 0.2 % short: the value drops by w·0.2 %·σ
    quad = mpc_kkt.kkt_check(att.data, att.vec, mpc.builder, z, att.y, mpc.tol)[2]
    value = mpc._qp_value(att.data, att.vec, quad, att.stage0[3])
    verdict = mpc._accept(mpc.builder, att.data, att.vec, z, att.y, value, th, s, None,
                          att.stage0[0])
    assert not verdict.ok


def test_a_multiplier_on_the_wrong_side_is_refused_at_any_scale():
    """The duality gap catches what ``1 + max|y|`` normalisation hid (a 36 % error)."""
    for cost_scale in (1.0, 1e6):
        mpc, th = paper_linear_mpc()
        v = th.values
        th = th.replace(H_l=cost_scale * v["H_l"], H_Vf=cost_scale * v["H_Vf"])
        s = np.array([0.1, 0.5])  # u0 = −0.84: inside the bounds
        att = mpc._solve_core("V", s, None, th, True)
        assert att.success
        y = att.y.copy()
        y[0] = 1e-3 * cost_scale  # "upper bound of u0 active" while u0 is not at a bound
        d, vec = att.data, att.vec
        verdict = mpc._accept(mpc.builder, d, vec, att.z, y, att.value, th, s, None,
                              att.stage0[0])
        assert not verdict.ok
        assert verdict.gap > 0


def test_kkt_relative_kernel_matches_its_numpy_twin():
    mpc, th = paper_linear_mpc()
    rng = np.random.default_rng(1)
    att = mpc._solve_core("V", np.array([-0.5, -0.9]), None, th, True)
    d, v = att.data, att.vec
    for _ in range(5):
        z = att.z + 1e-3 * rng.normal(size=att.z.size)
        y = att.y + 1e-3 * rng.normal(size=att.y.size)
        args = (np.asarray(d.P), np.asarray(d.C), v.q, v.lo_all, v.hi_all, z, y, v.nb)
        assert kkt_kernels.kkt_relative(*args) == pytest.approx(
            kkt_kernels.kkt_relative_numpy(*args), rel=1e-10)


def test_the_papers_runs_never_leave_the_scheme_own_qp(monkeypatch):
    """The acceptance test only adds work where the default QP fails (bitwise results)."""
    def refuse(*args, **kwargs):
        raise AssertionError("a fallback form was used on the paper's example")

    monkeypatch.setattr(pipeline.SolvePipeline, "_fallback", refuse)
    mpc, th = paper_linear_mpc()
    ag = QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-6), backend="python")
    ag.reset(seed=1)
    ag.run(300)
    mpc, th = mpcrl_linear_mpc()
    ag = lstd_q_learning(PaperLinearSystem(cost="mpcrl"), mpc, th, backend="python")
    ag.reset(seed=3)
    ag.run(300)


def test_trajectory_check_kernel_matches_its_numpy_twin():
    rng = np.random.default_rng(4)
    for shared in (False, True):
        tmpc, tth = paper_tree_mpc(slacks="shared" if shared else "per_scenario",
                                   form="sparse")
        s = np.array([-0.2, 0.4])
        att = tmpc._solve_core("V", s, None, tth, True)
        assert att.success
        layout = att.builder.verify_layout()
        per_theta = att.data.extra["verify"]
        stages = tmpc._stage_data
        z = att.z + 1e-3 * rng.normal(size=att.z.size)
        a = np.full(1, np.nan)
        args = (s, z, layout, att.builder.zero_gain, att.stage0[0], *per_theta, stages, shared,
                a)
        got = verify_kernels.check_point(*args)
        want = verify_kernels.check_point_numpy(*args)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-300)


# ---------------------------------------------------------------------- 3. silent coercions
_MPC, _TH = paper_linear_mpc()
_TMPC, _TTH = paper_tree_mpc()

COMPLEX_INPUTS = {
    "s": lambda: _MPC.value([0.3 + 1j, 0.1], _TH),
    "a": lambda: _MPC.action_value(S, [0.1j], _TH),
    "tree s": lambda: _TMPC.value(np.array([0.3, 0.1j]), _TTH),
    "policy_sensitivity s": lambda: _MPC.policy_sensitivity([0.3j, 0.1], _TH),
    "θ field (create)": lambda: Theta.create(2, 1, A=np.eye(2) * (1 + 1j)),
    "θ field (replace)": lambda: _TH.replace(b=[1j, 0.0]),
    "θ field (raw)": lambda: Theta(2, 1, {**_TH.values, "V0": 1j}, ()),
    "θ vector (unflatten)": lambda: _TH.unflatten(_TH.flatten() + 1j),
    "θ vector list": lambda: _TH.unflatten(list(_TH.flatten() + 1j)),
    "bounds": lambda: LinearMPC(2, 1, 5, u_lb=[-1j], u_ub=[1.0]),
    "state bounds": lambda: LinearMPC(2, 1, 5, x_lb=[0.0, -1j]),
    "weights": lambda: LinearMPC(2, 1, 5, w=[1j, 1.0]),
    "tol": lambda: LinearMPC(2, 1, 5, tol=1e-8 + 0j),
    "gamma": lambda: LinearMPC(2, 1, 5, gamma=0.9 + 0.1j),
    "prestabilize": lambda: LinearMPC(2, 1, 5, form="condensed", prestabilize=[[1j, 0.0]]),
    "tree W": lambda: TreeTheta.create(2, 1, W=[0.5 + 0.1j, 0.5 - 0.1j]),
    "tree W (replace)": lambda: _TTH.replace(W=np.array([0.2, 0.3, 0.5]) + 1e-9j),
    "tree logits": lambda: TreeTheta.create(2, 1, logits=[1j, 0.0]),
    "tree dA": lambda: TreeTheta.create(2, 1, dA=np.zeros((2, 2, 2)) + 1j),
    "tree θ field (raw)": lambda: TreeTheta(2, 1, {**_TTH.values, "db": _TTH.db + 1j}, ()),
    "paper gamma": lambda: paper_linear_mpc(gamma=0.9 + 1j),
    "tree noise": lambda: paper_tree_mpc(noise=[-0.1j, 0.0]),
    "tree preset W": lambda: paper_tree_mpc(W=[0.2 + 1e-9j, 0.3, 0.5]),
}


@pytest.mark.parametrize("case", sorted(COMPLEX_INPUTS))
def test_complex_input_is_refused(case):
    with pytest.raises(ParameterError, match="must be real"):
        COMPLEX_INPUTS[case]()


def test_raw_theta_constructors_validate():
    with pytest.raises(DimensionError, match="A"):
        Theta(2, 1, {**_TH.values, "A": np.eye(1)}, ())
    with pytest.raises(ParameterError, match="finite"):
        Theta(2, 1, {**_TH.values, "b": [np.nan, 0.0]}, ())
    with pytest.raises(ParameterError, match="symmetric"):
        Theta(2, 1, {**_TH.values, "H_Vf": [[1.0, 2.0], [0.0, 1.0]]}, ())
    with pytest.raises(DimensionError, match="dA"):
        TreeTheta(2, 1, {**_TTH.values, "dA": np.zeros((2, 2, 2))}, ())
    with pytest.raises(ParameterError, match="finite"):
        TreeTheta(2, 1, {**_TTH.values, "logits": [0.0, np.inf, 0.0]}, ())


@pytest.mark.parametrize("make", [
    lambda: LinearMPC(2, 1, 5, tol=0.0),
    lambda: LinearMPC(2, 1, 5, tol=-1e-8),
    lambda: LinearMPC(2, 1, 5, tol=np.nan),
    lambda: TreeMPC(2, 1, 5, n_scenarios=2, tol=0.0),
    lambda: TreeMPC.from_mpc(_MPC, n_scenarios=2, tol=-1e-3),
    lambda: paper_tree_mpc(tol=0.0),
])
def test_tol_must_be_positive(make):
    with pytest.raises(ParameterError, match="tol"):
        make()


@pytest.mark.parametrize(("options", "known"), [
    ({"solver": "daqp", "solver_options": {"primal_tolerance": 1e-9}}, "primal_tol"),
    ({"form": "sparse", "solver_options": {"eps": 1e-9}}, "eps_abs"),
    ({"form": "condensed", "solver": "osqp", "solver_options": {"polish_it": 3}},
     "polish_refine_iter"),
])
def test_unknown_solver_options_are_refused_with_the_known_ones(options, known):
    with pytest.raises(OptionError, match=known):
        LinearMPC(2, 1, 5, x_lb=[0.0, -1.0], **options)


def test_known_solver_options_and_qpsolvers_pass_through():
    mpc = LinearMPC(2, 1, 5, x_lb=[0.0, -1.0], solver="daqp",
                    solver_options={"primal_tol": 1e-9, "iter_limit": 500})
    assert mpc._backend("V").settings["primal_tol"] == 1e-9
    mpc = LinearMPC(2, 1, 5, form="sparse", solver_options={"eps_abs": 1e-6})
    assert mpc._backend("V").settings["eps_abs"] == 1e-6
    # qpsolvers: documented pass-through (the chosen solver decides)
    mpc = LinearMPC(2, 1, 5, solver="qpsolvers", solver_options={"max_iter": 50})
    assert mpc.solver_options == {"max_iter": 50}


def test_from_mpc_refuses_nominal_options_its_solver_cannot_take():
    nominal = LinearMPC(2, 1, 100, form="sparse", x_lb=[0.0, -1.0],
                        solver_options={"eps_abs": 1e-6})
    with pytest.raises(OptionError, match="solver_options"):
        TreeMPC.from_mpc(nominal, n_scenarios=2, form="condensed")
    tree = TreeMPC.from_mpc(nominal, n_scenarios=2, form="sparse")
    assert tree.solver_options == {"eps_abs": 1e-6}


# ---------------------------------------------------------------------- 4. foreign solutions
def test_gradients_refuse_a_solution_of_another_scheme():
    mpc1, th = paper_linear_mpc(horizon=1)
    mpc10, _ = paper_linear_mpc(horizon=10)
    sol = mpc1.value(S, th)
    assert sol.success
    for grad in (mpc10.grad_theta, mpc10.grad_vector):
        with pytest.raises(DifferentiationError, match="horizon=1"):
            grad(sol)
    with pytest.raises(DifferentiationError, match="horizon"):
        mpc10.policy_sensitivity(S, th, solution=sol)
    sparse, _ = paper_linear_mpc(horizon=1, form="sparse")
    with pytest.raises(DifferentiationError, match="form"):
        sparse.grad_theta(sol)
    tree1 = TreeMPC.from_mpc(mpc1, n_scenarios=1)
    with pytest.raises(DifferentiationError, match="TreeMPC"):
        mpc1.grad_theta(tree1.value(S, TreeTheta.from_theta(th, n_scenarios=1)))


def test_gradients_accept_clones_and_copies_of_the_scheme():
    mpc, th = paper_linear_mpc()
    sol = mpc.value(S, th)
    g = mpc.grad_vector(sol, allow_subgradient=True)
    assert np.array_equal(mpc.clone().grad_vector(sol, allow_subgradient=True), g)
    copy = pickle.loads(pickle.dumps(mpc))
    assert np.array_equal(copy.grad_theta(sol, allow_subgradient=True).flatten(), g)
    twin, _ = paper_linear_mpc()  # the same structure: the same problem and layout
    assert np.array_equal(twin.grad_vector(sol, allow_subgradient=True), g)


def test_a_solution_without_identity_is_refused():
    mpc, th = paper_linear_mpc()
    sol = mpc.value(S, th)
    import dataclasses

    bare = dataclasses.replace(sol, origin=None)
    with pytest.raises(DifferentiationError, match="identity"):
        mpc.grad_theta(bare)
    assert isinstance(bare, MPCSolution)


def test_policy_sensitivity_refuses_a_solution_of_another_point():
    mpc, th = paper_linear_mpc()
    sol = mpc.value(np.array([0.5, 0.0]), th)
    with pytest.raises(DifferentiationError, match="s="):
        mpc.policy_sensitivity(S, th, solution=sol)
    sol = mpc.value(S, th)
    with pytest.raises(DifferentiationError, match="field A"):
        mpc.policy_sensitivity(S, th.replace(A=[[1.0, 0.3], [0.0, 1.0]]), solution=sol)
    with pytest.raises(DifferentiationError, match="learnable"):
        mpc.policy_sensitivity(S, th.replace(learnable=("b",)), solution=sol)
    q = mpc.action_value(S, [0.1], th)
    with pytest.raises(DifferentiationError, match="kind 'V'"):
        mpc.policy_sensitivity(S, th, solution=q)
    same = mpc.policy_sensitivity(S, th, solution=sol, allow_subgradient=True)
    assert np.array_equal(same, mpc.policy_sensitivity(S, th, allow_subgradient=True))


def test_tree_refuses_foreign_solutions_and_points():
    tmpc, tth = paper_tree_mpc()
    other, oth = paper_tree_mpc(noise=(-0.1, 0.0))
    sol = other.value(S, oth)
    with pytest.raises(DifferentiationError, match="n_scenarios=2"):
        tmpc.grad_theta(sol)
    with pytest.raises(DifferentiationError, match="n_scenarios"):
        tmpc.scenario_costs(sol)
    sol = tmpc.value(np.array([0.5, 0.0]), tth)
    with pytest.raises(DifferentiationError, match="s="):
        tmpc.policy_sensitivity(S, tth, solution=sol)
    sol = tmpc.value(S, tth)
    with pytest.raises(DifferentiationError, match="field logits"):
        tmpc.policy_sensitivity(S, tth.replace(W=[0.2, 0.3, 0.5]), solution=sol)


# ---------------------------------------------------------------------- 8. API inputs
BAD_INPUTS = [
    ("nx", lambda: LinearMPC(None, 1, 5)),
    ("nx", lambda: LinearMPC("2", 1, 5)),
    ("nx", lambda: LinearMPC(2.5, 1, 5)),
    ("nu", lambda: LinearMPC(2, 0, 5)),
    ("horizon", lambda: LinearMPC(2, 1, np.inf)),
    ("horizon", lambda: LinearMPC(2, 1, np.nan)),
    ("gamma", lambda: LinearMPC(2, 1, 5, gamma=np.nan)),
    ("gamma", lambda: LinearMPC(2, 1, 5, gamma=1.5)),
    ("u_lb", lambda: LinearMPC(2, 1, 5, u_lb="x")),
    ("u_lb", lambda: LinearMPC(2, 1, 5, u_lb=[np.nan])),
    ("u_lb", lambda: LinearMPC(2, 1, 5, u_lb=[1.0], u_ub=[0.0])),
    ("x_lb", lambda: LinearMPC(2, 1, 5, x_lb=[2.0, 0.0], x_ub=[1.0, 1.0])),
    ("w", lambda: LinearMPC(2, 1, 5, w=-1.0)),
    ("w", lambda: LinearMPC(2, 1, 5, w=[1.0, 2.0, 3.0])),
    ("w", lambda: LinearMPC(2, 1, 5, x_lb=[0.0, 0.0], w=0.0)),
    ("form", lambda: LinearMPC(2, 1, 5, form=None)),
    ("solver", lambda: LinearMPC(2, 1, 5, solver=None)),
    ("solver", lambda: LinearMPC(2, 1, 5, solver="gurobi")),
    ("solver_options", lambda: LinearMPC(2, 1, 5, solver_options=[1])),
    ("tol", lambda: LinearMPC(2, 1, 5, tol="a")),
    ("prestabilize", lambda: LinearMPC(2, 1, 5, form="sparse", prestabilize=True)),
    ("prestabilize", lambda: LinearMPC(2, 1, 5, form="condensed", prestabilize=np.ones((2, 2)))),
    ("s", lambda: _MPC.value([1.0, 2.0, 3.0], _TH)),
    ("s", lambda: _MPC.value(None, _TH)),
    ("theta", lambda: _MPC.value(S, None)),
    ("a", lambda: _MPC.action_value(S, None, _TH)),
    ("solution", lambda: _MPC.grad_vector("x")),
    ("n_scenarios", lambda: TreeMPC(2, 1, 5, n_scenarios=None)),
    ("n_scenarios", lambda: TreeMPC(2, 1, 5, n_scenarios="a")),
    ("horizon", lambda: TreeMPC(2, 1, np.inf, n_scenarios=2)),
    ("robust_horizon", lambda: TreeMPC(2, 1, 5, n_scenarios=2, robust_horizon=None)),
    ("robust_horizon", lambda: TreeMPC(2, 1, 5, n_scenarios=2, robust_horizon=9)),
    ("slacks", lambda: TreeMPC(2, 1, 5, n_scenarios=2, slacks=None)),
    ("mpc", lambda: TreeMPC.from_mpc(None, n_scenarios=2)),
    ("W", lambda: TreeTheta.create(2, 1, W="ab")),
    ("W", lambda: TreeTheta.create(2, 1, W=[0.5, 0.6])),
    ("n_scenarios", lambda: TreeTheta.create(2, 1, n_scenarios=2.5)),
    ("theta", lambda: _TMPC.value(S, _TH)),
    ("gamma", lambda: paper_linear_mpc(gamma=np.nan)),
    ("gamma", lambda: mpcrl_linear_mpc(gamma=0.0)),
    ("horizon", lambda: mpcrl_linear_mpc(horizon=np.inf)),
    ("horizon", lambda: paper_linear_mpc(horizon=0)),
    ("variant", lambda: paper_linear_mpc(variant=None)),
    ("mpc_options", lambda: paper_linear_mpc(bogus=1)),
    ("noise", lambda: paper_tree_mpc(noise=[])),
    ("noise", lambda: paper_tree_mpc(noise=[np.nan])),
    ("gamma", lambda: paper_tree_mpc(gamma=np.nan)),
]


@pytest.mark.parametrize(("name", "call"), BAD_INPUTS,
                         ids=[f"{n}-{i}" for i, (n, _) in enumerate(BAD_INPUTS)])
def test_bad_inputs_raise_lqmpc_errors_naming_the_argument(name, call):
    with pytest.raises(LqmpcError, match=name):
        call()


def test_relative_stationarity_judges_negligible_rows_against_the_problem_scale():
    """A row whose terms are all below ``DEN_FLOOR`` of the largest row's is not its own scale.

    Two rows: one of order one solved exactly, one with terms of 1e-15 and a residual of
    1e-17 (rounding of the problem). Without the floor the second row's relative residual
    is 1e-2 ("inaccurate"); with it, 5e-11. Both implementations agree.
    """
    P = np.diag([1.0, 1e-15])
    C = np.zeros((0, 2))
    q = np.array([-1.0, -1e-15 + 1e-17])
    z = np.array([1.0, 1.0])
    lo, hi, y = np.full(2, -np.inf), np.full(2, np.inf), np.zeros(2)
    args = (P, C, q, lo, hi, z, y, 2)
    rel, _ = kkt_kernels.kkt_relative_numpy(*args)
    assert rel == pytest.approx(1e-17 / (kkt_kernels.DEN_FLOOR * 2.0), rel=1e-6)
    assert kkt_kernels.kkt_relative(*args) == pytest.approx((rel, 0.0), rel=1e-12)
    q[1] = -1e-15 + 1e-9  # a residual of 1e-9 against a scale of 2: still refused
    assert kkt_kernels.kkt_relative(*args)[0] > 1e-6


def test_long_horizon_interior_point_is_accepted_at_its_first_attempt(monkeypatch):
    """``bench_scaling``'s random nx = 2 problem at N = 160 (γ = 0.95, A unstable): the tail's
    rows are 1e-12 of the problem's scale; the Riccati point (KKT residual 6e-15) was judged
    inaccurate there and every solve fell back to OSQP (33 ms instead of 2 ms). Now accepted
    first, and equal to Clarabel's solve of the same QP to 1e-7.
    """
    import scipy.linalg as sla

    from lqmpc import LinearMPC, Theta

    def refuse(*args, **kwargs):
        raise AssertionError("a fallback was taken")

    rng = np.random.default_rng(0)
    A = rng.standard_normal((2, 2))
    A *= 1.02 / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((2, 1))
    S_ = sla.solve_discrete_are(np.sqrt(0.95) * A, np.sqrt(0.95) * B, np.eye(2), 0.5 * np.eye(1))
    th = Theta.create(2, 1, A=A, B=B, H_l=sla.block_diag(np.eye(2), 0.5 * np.eye(1)), H_Vf=S_)
    kw = dict(gamma=0.95, u_lb=-np.ones(1), u_ub=np.ones(1), x_lb=-np.ones(2), x_ub=np.ones(2),
              w=10.0, form="sparse")
    mpc = LinearMPC(2, 1, 160, solver="riccati", **kw)
    ref = LinearMPC(2, 1, 160, solver="qpsolvers", **kw)
    monkeypatch.setattr(pipeline.SolvePipeline, "_fallback", refuse)
    for s in ([0.9, -0.4], [-1.2, 0.8], [0.3, 1.1]):
        sol = mpc.value(np.array(s), th)
        assert sol.success and "interior point" in sol.message
        assert sol.value == pytest.approx(ref.value(np.array(s), th).value, rel=1e-7, abs=1e-9)
