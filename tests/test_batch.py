"""Batched evaluation (lqmpc.mpc.batch): equal to the loop over the single calls, independent
of the number of threads (bitwise), per-sample status with failing samples."""

from __future__ import annotations

import numpy as np
import pytest
from test_dpolicy import _random_problem

from lqmpc.examples import paper_linear_mpc
from lqmpc.exceptions import DimensionError, OptionError
from lqmpc.mpc import batch as MB
from lqmpc.mpc.theta import THETA_FIELDS


def _states(n, seed=0, nx=2, low=(-0.3, -1.2), high=(1.3, 1.2)):
    rng = np.random.default_rng(seed)
    return rng.uniform(low[:nx], high[:nx], size=(n, nx))


def _paper(learnable=None):
    mpc, th = paper_linear_mpc()
    if learnable is not None:
        th = th.replace(learnable=learnable)
    return mpc, th


def _same(a, b):
    return np.array_equal(a, b, equal_nan=True)


def _assert_bitwise(r1, r2):
    for name in ("value", "u0", "success", "n_weakly_active", "licq", "iterations",
                 "differentiable"):
        assert _same(getattr(r1, name), getattr(r2, name)), name
    assert r1.status == r2.status and r1.path == r2.path
    for name in ("grad", "sensitivity"):
        a, b = getattr(r1, name), getattr(r2, name)
        assert (a is None) == (b is None)
        if a is not None:
            assert _same(a, b), name


def _loop_V(mpc, th, S):
    sols = [mpc.value(s, th) for s in S]
    g = [mpc.grad_vector(x) if x.success and not x.n_weakly_active else None for x in sols]
    J = [mpc.policy_sensitivity(s, th, solution=x) if x.success and not x.n_weakly_active
         else None for s, x in zip(S, sols, strict=True)]
    return sols, g, J


@pytest.mark.parametrize("case", ["paper", "random-4x2"])
def test_value_batch_equals_the_loop_over_value(case):
    if case == "paper":
        mpc, th = _paper(tuple(THETA_FIELDS))
        S = _states(60)
    else:
        mpc, th, _ = _random_problem(2, nx=4, nu=2, N=10)
        S = _states(40, nx=4, low=(-1.5,) * 4, high=(1.5,) * 4)
    r = mpc.value_batch(S, th, grad=True, sensitivity=True)
    sols, g, J = _loop_V(mpc, th, S)
    assert r.kind == "V" and len(r) == S.shape[0]
    assert r.success.all() and all(x.success for x in sols)
    np.testing.assert_allclose(r.value, [x.value for x in sols], rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(r.u0, [x.u0 for x in sols], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(r.n_weakly_active, [x.n_weakly_active for x in sols])
    checked = 0
    for i in range(len(r)):
        if g[i] is None:
            assert not r.differentiable[i] and np.isnan(r.grad[i]).all()
            continue
        assert r.differentiable[i]
        np.testing.assert_allclose(r.grad[i], g[i], rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(r.sensitivity[i], J[i], rtol=1e-8, atol=1e-8)
        checked += 1
    assert checked >= len(r) // 2
    assert "compiled" in r.path
    # the wrappers are the same computation
    _assert_bitwise(mpc.policy_batch(S, th, threads=1),
                    mpc.value_batch(S, th, threads=2))
    np.testing.assert_array_equal(mpc.grad_theta_batch(S, th).grad, r.grad)
    np.testing.assert_array_equal(mpc.policy_sensitivity_batch(S, th).sensitivity,
                                  r.sensitivity)


def test_action_value_batch_equals_the_loop_and_flags_infeasible_actions():
    mpc, th = _paper()
    S = _states(30, seed=1)
    A = np.random.default_rng(2).uniform(-1.0, 1.0, (30, 1))
    A[[3, 17]] = [[1.5], [-2.0]]  # outside the hard input bounds: infeasible samples
    r = mpc.action_value_batch(S, A, th, grad=True)
    sols = [mpc.action_value(s, a, th) for s, a in zip(S, A, strict=True)]
    assert r.status[3] == r.status[17] == "infeasible" == sols[3].status
    assert not r.success[[3, 17]].any() and np.isnan(r.value[[3, 17]]).all()
    assert np.isnan(r.grad[[3, 17]]).all() and not r.differentiable[[3, 17]].any()
    ok = np.ones(30, bool)
    ok[[3, 17]] = False
    assert r.success[ok].all()
    np.testing.assert_allclose(r.value[ok], [sols[i].value for i in np.flatnonzero(ok)],
                               rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(r.u0[ok], A[ok], rtol=0, atol=1e-12)
    for i in np.flatnonzero(ok & (r.n_weakly_active == 0)):
        np.testing.assert_allclose(r.grad[i], mpc.grad_vector(sols[i]), rtol=1e-8, atol=1e-8)
    _assert_bitwise(r, mpc.action_value_batch(S, A, th, grad=True, threads=3))
    np.testing.assert_array_equal(mpc.grad_theta_batch(S, th, A=A).grad, r.grad)


@pytest.mark.parametrize("threads", [2, 3, 7])
def test_results_do_not_depend_on_the_number_of_threads(threads):
    mpc, th = _paper(tuple(THETA_FIELDS))
    S = _states(101, seed=4)
    one = mpc.value_batch(S, th, grad=True, sensitivity=True, threads=1)
    many = mpc.value_batch(S, th, grad=True, sensitivity=True, threads=threads)
    assert many.threads == threads
    _assert_bitwise(one, many)
    # and not on the batch around a sample: a batch of one, a reversed batch
    for i in (0, 50, 100):
        _assert_bitwise(_row(one, i), mpc.value_batch(S[i:i + 1], th, grad=True,
                                                      sensitivity=True, threads=threads))
    rev = mpc.value_batch(S[::-1], th, grad=True, sensitivity=True, threads=threads)
    assert _same(rev.value[::-1], one.value) and _same(rev.grad[::-1], one.grad)


def _row(r, i):
    """Row ``i`` of a batch as a batch of one (for the comparisons)."""
    def pick(x):
        return None if x is None else x[i:i + 1]
    return MB.BatchSolution(r.kind, r.S[i:i + 1], pick(r.A), r.value[i:i + 1], r.u0[i:i + 1],
                            r.success[i:i + 1], r.status[i:i + 1], r.n_weakly_active[i:i + 1],
                            r.licq[i:i + 1], r.iterations[i:i + 1], r.path[i:i + 1],
                            pick(r.grad), pick(r.sensitivity), r.differentiable[i:i + 1],
                            r.threads)


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning")
def test_a_failing_sample_gets_its_status_and_spoils_nothing():
    mpc, th = _paper()
    S = _states(12, seed=5)
    S[4] = [1e200, 0.0]  # the compiled solve fails, then every form of the pipeline
    r = mpc.value_batch(S, th, grad=True, sensitivity=True, threads=2)
    ref = mpc.clone().value(S[4], th, warm=False)
    assert not ref.success
    assert r.path[4] == "pipeline" and r.status[4] == ref.status and not r.success[4]
    assert np.isnan(r.value[4]) and np.isnan(r.u0[4]).all()
    assert np.isnan(r.grad[4]).all() and np.isnan(r.sensitivity[4]).all()
    keep = np.arange(12) != 4
    assert r.success[keep].all()
    _assert_bitwise(_row(r, 5), mpc.value_batch(S[5:6], th, grad=True, sensitivity=True))


def test_many_theta_equals_one_batch_per_theta():
    mpc, th = _paper()
    th2 = th.replace(b=[0.01, -0.02], x_lb=[0.05, 0.0])
    S = _states(20, seed=6)
    thetas = [th if i % 3 else th2 for i in range(20)]
    r = mpc.value_batch(S, thetas, grad=True, sensitivity=True, threads=2)
    for t in (th, th2):
        idx = np.array([i for i in range(20) if thetas[i] is t])
        sub = mpc.value_batch(S[idx], t, grad=True, sensitivity=True, threads=1)
        assert _same(r.value[idx], sub.value) and _same(r.grad[idx], sub.grad)
        assert _same(r.sensitivity[idx], sub.sensitivity)
        assert sub.differentiable.any() and _same(r.differentiable[idx], sub.differentiable)
    # a sequence of one θ object is the batch of that θ (solved in place, not gathered)
    _assert_bitwise(mpc.value_batch(S, [th] * 20, grad=True, sensitivity=True, threads=2),
                    mpc.value_batch(S, th, grad=True, sensitivity=True, threads=1))
    with pytest.raises(DimensionError, match="sequence of B = 20"):
        mpc.value_batch(S, thetas[:5])


@pytest.mark.parametrize("opts", [{"w2": 1.0}, {"prestabilize": True}, {"form": "sparse"}])
def test_outside_the_compiled_structure_the_batch_is_the_cold_pipeline(opts):
    """Every sample by ``value(s, θ, warm=False)``, in order: the same numbers, bitwise."""
    mpc, th = paper_linear_mpc(**opts)
    S = _states(8, seed=7)
    r = mpc.value_batch(S, th, grad=True, threads=2)
    assert set(r.path) == {"pipeline"}
    ref = mpc.clone()
    sols = [ref.value(s, th, warm=False) for s in S]
    np.testing.assert_array_equal(r.value, [x.value for x in sols])
    np.testing.assert_array_equal(r.u0, [x.u0 for x in sols])
    for i, x in enumerate(sols):
        if r.differentiable[i]:
            np.testing.assert_array_equal(r.grad[i], ref.grad_vector(x))


def test_without_numba_the_batch_is_the_cold_pipeline(monkeypatch):
    from lqmpc.kernels import batch as KB

    mpc, th = _paper()
    S = _states(6, seed=8)
    monkeypatch.setattr(KB, "HAVE_NUMBA", False)
    r = mpc.value_batch(S, th)
    assert set(r.path) == {"pipeline"}
    ref = mpc.clone()
    np.testing.assert_array_equal(r.value, [ref.value(s, th, warm=False).value for s in S])


def test_bad_batch_input_is_refused_by_name():
    mpc, th = _paper()
    with pytest.raises(DimensionError, match=r"S must have shape \(B, 2\)"):
        mpc.value_batch(np.zeros(2), th)
    with pytest.raises(DimensionError, match="S must be finite; row 1"):
        mpc.value_batch([[0.0, 0.0], [np.nan, 0.0]], th)
    with pytest.raises(DimensionError, match=r"A must have shape \(B, 1\)"):
        mpc.action_value_batch(np.zeros((3, 2)), np.zeros((3, 2)), th)
    with pytest.raises(DimensionError, match="as many rows as S"):
        mpc.action_value_batch(np.zeros((3, 2)), np.zeros((2, 1)), th)
    with pytest.raises(OptionError, match="threads"):
        mpc.value_batch(np.zeros((3, 2)), th, threads=0)
    empty = mpc.value_batch(np.zeros((0, 2)), th, grad=True)
    assert len(empty) == 0 and empty.grad.shape == (0, th.n_learnable)


def test_the_tree_batch_is_its_cold_pipeline():
    """TreeMPC inherits the batch methods; its QP is solved by its own pipeline."""
    from lqmpc.examples import paper_tree_mpc

    mpc, th = paper_tree_mpc()
    S = _states(3, seed=9)
    r = mpc.value_batch(S, th, grad=True)
    assert set(r.path) == {"pipeline"} and r.success.all()
    ref = mpc.clone()
    for i, s in enumerate(S):
        sol = ref.value(s, th, warm=False)
        assert r.value[i] == sol.value
        if r.differentiable[i]:
            np.testing.assert_array_equal(r.grad[i], ref.grad_vector(sol))


def test_cold_start_that_needs_more_repairs_stays_compiled():
    """A state outside the box whose cold guess needs more than the usual 4 repairs.

    The first attempt meets a dependent working set; the second, with as many repairs as
    iterations, solves it in the compiled chunk (it used to go to the serial pipeline).
    """
    from lqmpc.kernels.activeset import AS_OPTIMAL, AS_SINGULAR, solve_condensed_qp

    mpc, th = paper_linear_mpc()
    s = np.array([0.9316546325919581, 1.156387974892305])
    b, data = mpc.builder, mpc._data(th)
    vec = b.vectors(data, s, None)
    args = (data.P, data.C, vec.q, vec.lo_all, vec.hi_all, b.n_u, b.n_sigma)
    assert solve_condensed_qp(*args)[0] == AS_SINGULAR  # the premise: 4 repairs fail
    assert solve_condensed_qp(*args, n_repair=3 * b.n + 10)[0] == AS_OPTIMAL
    r = mpc.value_batch(np.array([s, [0.1, 0.2]]), th)
    assert r.path == ("compiled", "compiled") and r.success.all()
    ref = mpc.value(s, th, warm=False)
    assert r.value[0] == pytest.approx(ref.value, rel=1e-9, abs=1e-12)
    np.testing.assert_allclose(r.u0[0], ref.u0, atol=1e-8)


@pytest.mark.parametrize("k", [16, 17, 100, 256, 1001])
@pytest.mark.parametrize("threads", [2, 3, 7])
def test_ranges_cover_the_batch_in_order_large_first(k, threads):
    ranges = MB._ranges(k, threads)
    assert ranges[0][0] == 0 and ranges[-1][1] == k
    assert all(a[1] == b[0] for a, b in zip(ranges, ranges[1:], strict=False))
    sizes = [hi - lo for lo, hi in ranges]
    assert all(x >= MB._MIN_CHUNK for x in sizes[:-1]) and sizes[-1] >= 1
    assert sizes == sorted(sizes, reverse=True)
    assert sizes[0] <= -(-k // threads) or sizes[0] == MB._MIN_CHUNK
    assert len(ranges) <= 2 + threads * np.log2(k)


def _cvxpy_paper():
    """``benchmarks/cvxpy_paper.py`` (the cvxpy problems the benchmarks compare against)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "cvxpy_paper.py"
    spec = importlib.util.spec_from_file_location("cvxpy_paper", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_cvxpylayers_comparison_solves_the_batch_qp():
    """bench_batch's condensed QP in cvxpy (s the parameter) is the QP the batch solves."""
    import cvxpy as cp

    mpc, th = _paper()
    S = _states(4, seed=9)
    r = mpc.policy_batch(S, th)
    prob, s, z = _cvxpy_paper().cvxpy_condensed(mpc, th)
    for i in range(4):
        s.value = S[i]
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
        np.testing.assert_allclose(z.value[:mpc.nu], r.u0[i], atol=1e-7)
    # and through cvxpylayers' JAX layer (bench_batch's forward), where installed
    pytest.importorskip("jax")
    layers = pytest.importorskip("cvxpylayers.jax")
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    layer = layers.CvxpyLayer(prob, parameters=[s], variables=[z])
    (zz,) = layer(jnp.asarray(S), solver_args={"solve_method": "Clarabel"})
    np.testing.assert_allclose(np.asarray(zz)[:, :mpc.nu], r.u0, atol=1e-4)
