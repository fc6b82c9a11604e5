"""The opt-in backend ``solver="activeset"`` (lqmpc.solvers.activeset_) against DAQP and Clarabel.

Both backends return exact points of their final working sets, verified by the same test,
so on the paper's example the value, u0 and (at points without weakly active constraints,
where the multipliers are unique) the primal and dual vectors agree to rounding: 1e-9
absolute (values and multipliers are O(1–100), observed spread ~1e-12). Against the
scheme's definition solved by cvxpy + Clarabel (tests/reference_qp.py, an interior point
method with its default tolerances ~1e-8), the value agrees to 1e-6 of the cost's scale.
"""

import numpy as np
import pytest
from reference_qp import problem_of, reference

from lqmpc import LinearMPC, OptionError
from lqmpc.examples import paper_linear_mpc


def _states(rng, n):
    return rng.uniform([-0.4, -1.4], [1.4, 1.4], size=(n, 2))


def test_registered_and_opt_in():
    mpc, _ = paper_linear_mpc()
    assert mpc.solver == "daqp"  # not the default
    act, _ = paper_linear_mpc(solver="activeset")
    assert act.solver == "activeset"
    with pytest.raises(OptionError, match="activeset"):
        paper_linear_mpc(solver="activeset", form="sparse")
    with pytest.raises(OptionError, match="quadratic slack"):
        paper_linear_mpc(solver="activeset", w2=1.0)
    with pytest.raises(OptionError, match="unknown activeset setting"):
        paper_linear_mpc(solver="activeset", solver_options={"eps": 1.0})
    with pytest.raises(OptionError, match="integer"):
        paper_linear_mpc(solver="activeset", solver_options={"max_iter": 0})


def test_agrees_with_daqp():
    act, th = paper_linear_mpc(solver="activeset")
    ref, _ = paper_linear_mpc()
    rng = np.random.default_rng(21)
    S = _states(rng, 150)
    A = rng.uniform(-1.0, 1.0, size=(150, 1))
    n_exact = n_slack = 0
    for i, s in enumerate(S):
        if i % 10 == 0:  # θ updates: the working set is kept, the factor rebuilt
            th = th.replace(b=th.values["b"] + rng.normal(scale=0.01, size=2))
        if i % 3 == 2:
            a, b = act.action_value(s, A[i], th), ref.action_value(s, A[i], th)
        else:
            a, b = act.value(s, th), ref.value(s, th)
        assert a.success and b.success and a.backend == "activeset"
        assert abs(a.value - b.value) <= 1e-9 and np.allclose(a.u0, b.u0, rtol=0, atol=1e-9)
        if a.n_weakly_active == 0 and b.n_weakly_active == 0:
            np.testing.assert_allclose(a._z, b._z, rtol=0, atol=1e-9)
            np.testing.assert_allclose(a._y, b._y, rtol=0, atol=1e-9)
            ga = act.grad_theta(a).flatten()
            gb = ref.grad_theta(b).flatten()
            np.testing.assert_allclose(ga, gb, rtol=1e-9, atol=1e-9)
            n_exact += 1
            n_slack += bool(a.primal_dual.sigma.max() > 0)
        if a.kind == "V" and i % 2 == 0:
            assert np.allclose(act.policy(s, th), ref.policy(s, th), rtol=0, atol=1e-9)
    assert n_exact > 120 and n_slack > 40


def test_agrees_with_clarabel():
    act, th = paper_linear_mpc(solver="activeset")
    P = problem_of(act, th)
    rng = np.random.default_rng(4)
    for s in _states(rng, 25):
        sol = act.value(s, th)
        status, value, u0, scale = reference(P, s)
        assert status == "optimal" and sol.success
        assert abs(sol.value - value) <= 1e-6 * max(1.0, scale)
        assert np.allclose(sol.u0, u0, atol=1e-5)


def test_failure_is_a_status_and_falls_back():
    """An iteration limit of 1 makes hard states fail in the backend; DAQP then solves them."""
    act, th = paper_linear_mpc(solver="activeset", solver_options={"max_iter": 1,
                                                                    "n_repair": 1})
    ref, _ = paper_linear_mpc()
    rng = np.random.default_rng(8)
    fell_back = 0
    for s in _states(rng, 30):
        sol = act.value(s, th, warm=False)
        good = ref.value(s, th)
        assert sol.success
        assert abs(sol.value - good.value) <= 1e-9
        fell_back += "form" in sol.message
    assert fell_back > 0


def test_scheme_without_the_structure_is_refused():
    with pytest.raises(OptionError):
        LinearMPC(2, 1, 5, form="condensed", solver="activeset", prestabilize=np.zeros((1, 2)))
