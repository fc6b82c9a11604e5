"""The hot path of ``value``/``action_value`` (lqmpc.mpc.hot) is the step-by-step path, bit for bit.

Two copies of the paper's scheme see the same calls; one has the hot path switched off
(``mpc.__dict__["_hot"] = None``: the implementation before it, kept as the reference).
Every number of every solution must be equal (``np.array_equal``, no tolerance): the value,
u0, the QP's primal and dual vectors, the status and message, the structured multipliers,
∇θ and ∇θπθ — over random states with active input and state constraints, stage-0 and
later slacks, Qθ calls with actions inside and outside the bounds, θ updates (DAQP's
workspace then takes the step-by-step path), and forced failures (a DAQP iteration limit, a
tolerance no point passes). The kernels' numpy twins are checked against the compiled ones.
"""

import numpy as np
import pytest

from lqmpc.examples import paper_linear_mpc
from lqmpc.exceptions import LqmpcError
from lqmpc.kernels import hot as KH
from lqmpc.mpc import hot as MH

PD_FIELDS = ("x", "u", "sigma", "chi", "mu_lb", "mu_ub", "nu_lb", "nu_ub", "zeta", "mu_sigma")


def _pair(**options):
    hot, th = paper_linear_mpc(**options)
    ref, _ = paper_linear_mpc(**options)
    ref.__dict__["_hot"] = None
    return hot, ref, th


def _same(x, y):
    if x is None or y is None:
        return x is None and y is None
    return np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)


def _assert_same(a, b, grads=True):
    assert a.status == b.status and a.success == b.success and a.message == b.message
    assert _same(a.value, b.value) and _same(a.u0, b.u0)
    assert _same(a._z, b._z) and _same(a._y, b._y)
    assert a.kkt_residual == b.kkt_residual or (np.isinf(a.kkt_residual)
                                                and np.isinf(b.kkt_residual))
    assert a.n_weakly_active == b.n_weakly_active and a.licq == b.licq
    assert a.iterations == b.iterations and a.form == b.form and a.backend == b.backend
    for f in PD_FIELDS:
        assert _same(getattr(a.primal_dual, f), getattr(b.primal_dual, f)), f
    if a._aux is not None or b._aux is not None:
        assert _same(a._aux[1], b._aux[1]) and _same(a._aux[2], b._aux[2])


def check_post_twins(compiled, twin, args) -> None:
    """A verification kernel and its numpy twin: the same flags, the numbers to 1e-10."""
    r_nb, r_np = compiled(*args), twin(*args)
    assert r_nb[0] == r_np[0] and r_nb[2] == r_np[2]
    np.testing.assert_allclose(np.array(r_nb[1:], float), np.array(r_np[1:], float),
                               rtol=1e-10, atol=1e-13)


def count_first_attempts(monkeypatch, cls) -> dict[str, int]:
    """Count the first attempts a hot path ``cls`` made (``cls._run``, from ``cls.call`` or
    ``cls.first``) and those ``cls.first`` declined (left to the step-by-step path)."""
    count = {"hot": 0, "declined": 0}
    first, run = cls.first, cls._run

    def counting(self, *args, **kw):
        att = first(self, *args, **kw)
        if att is None:
            count["declined"] += 1
        return att

    def running(self, *args, **kw):
        count["hot"] += 1
        return run(self, *args, **kw)

    monkeypatch.setattr(cls, "first", counting)
    monkeypatch.setattr(cls, "_run", running)
    return count


@pytest.fixture
def taken(monkeypatch):
    """Count the first attempts the hot path made."""
    return count_first_attempts(monkeypatch, MH.HotPath)


def _states(rng, n):
    # the state box is x1 ∈ [0, 1], x2 ∈ [-1, 1]: a third of the states outside it
    return rng.uniform([-0.4, -1.4], [1.4, 1.4], size=(n, 2))


@pytest.mark.parametrize("solver", ["daqp", "activeset"])
def test_value_and_action_value_bitwise(taken, solver):
    hot, ref, th = _pair(solver=solver)
    rng = np.random.default_rng(7)
    S = _states(rng, 240)
    A = rng.uniform(-1.3, 1.3, size=(240, 1))
    n_slack = n_active_u = n_grad = 0
    for i, s in enumerate(S):
        if i % 3 == 2:
            a, b = hot.action_value(s, A[i], th), ref.action_value(s, A[i], th)
        else:
            a, b = hot.value(s, th), ref.value(s, th)
        _assert_same(a, b)
        if a.success:
            n_slack += bool(a.primal_dual.sigma.max() > 0)
            n_active_u += bool(np.any(np.abs(a.primal_dual.u) >= 1 - 1e-12))
            ga = hot.grad_theta(a, allow_subgradient=True).flatten()
            gb = ref.grad_theta(b, allow_subgradient=True).flatten()
            assert np.array_equal(ga, gb)
            n_grad += 1
            if a.kind == "V" and i % 9 == 0:
                pa = hot.policy_sensitivity(s, th, solution=a, allow_subgradient=True)
                pb = ref.policy_sensitivity(s, th, solution=b, allow_subgradient=True)
                assert np.array_equal(pa, pb)
    # the states exercise slacks and saturated inputs, and the hot path did the work
    assert n_slack > 50 and n_active_u > 20 and n_grad > 150
    assert taken["hot"] > 200


@pytest.mark.parametrize("solver", ["daqp", "activeset"])
def test_policy_bitwise_over_theta_updates(taken, solver):
    hot, ref, th = _pair(solver=solver)
    rng = np.random.default_rng(11)
    S = _states(rng, 120)
    for i, s in enumerate(S):
        if i % 20 == 0:  # a new θ: DAQP takes the new matrices the step-by-step way
            b = th.values["b"] + rng.normal(scale=0.01, size=2)
            th = th.replace(b=b, f=th.values["f"] + rng.normal(scale=0.05, size=3))
        assert np.array_equal(hot.policy(s, th), ref.policy(s, th))
        _assert_same(hot.value(s, th, warm=i % 7 != 3), ref.value(s, th, warm=i % 7 != 3))
    assert taken["hot"] > 150 and taken["declined"] >= 6  # θ updates (DAQP) and cold solves


@pytest.mark.parametrize("options", [dict(tol=1e-17), dict(solver_options={"iter_limit": 2})])
def test_failures_take_the_same_way(options):
    """An attempt that the verification (or DAQP) rejects continues the step-by-step way."""
    hot, ref, th = _pair(**options)
    rng = np.random.default_rng(3)
    other = 0
    for s in _states(rng, 40):
        a, b = hot.value(s, th), ref.value(s, th)
        _assert_same(a, b, grads=False)
        other += (not a.success) or "form" in a.message
    assert other >= 2  # failed, or solved in a fallback form


def check_replaced_solve_obeyed(taken, solve_once) -> None:
    """``solve_once()`` (a warm solve) with DAQP's solve replaced: declined, driven by it.

    The next call, with the solve restored, takes the hot path again.
    """
    from lqmpc.solvers.daqp_ import DaqpBackend

    solve_once()  # the first solve sets DAQP up (the step-by-step way)
    before = dict(taken)
    calls = []
    solve = DaqpBackend.solve

    def spy(self, data, vec, warm=True):
        calls.append(warm)
        return solve(self, data, vec, warm)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(DaqpBackend, "solve", spy)
        solve_once()
    assert calls == [True] and taken["declined"] == before["declined"] + 1
    solve_once()
    assert taken["hot"] == before["hot"] + 1


def test_a_replaced_solve_is_obeyed(taken):
    """A backend whose solve is replaced (a subclass, a fault injection) is driven by it."""
    mpc, th = paper_linear_mpc()
    s = np.array([0.5, 0.1])
    check_replaced_solve_obeyed(taken, lambda: mpc.value(s, th))


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning")
def test_bad_state_is_refused_the_same_way():
    hot, ref, th = _pair()
    for bad in (np.array([np.nan, 0.0]), np.array([np.inf, 0.0]), np.zeros(3)):
        with pytest.raises(LqmpcError) as e1:
            hot.value(bad, th)
        with pytest.raises(LqmpcError) as e2:
            ref.value(bad, th)
        assert str(e1.value) == str(e2.value)
    big = np.array([1e200, 0.0])  # finite: solved (and refused by the checks) the same way
    _assert_same(hot.value(big, th), ref.value(big, th), grads=False)


@pytest.mark.parametrize("solver", ["daqp", "activeset"])
def test_kernels_agree_with_their_numpy_twins(solver):
    mpc, th = paper_linear_mpc(solver=solver)
    rng = np.random.default_rng(5)
    mpc.value(np.array([0.5, 0.0]), th)
    hp = mpc._hot
    data = mpc._data(th)
    ft, ot, ti = hp.per_theta(mpc, data, th)
    fs, os_, si, d = hp.scheme
    for k, s in enumerate(_states(rng, 30)):
        is_q = k % 2 == 1
        a = rng.uniform(-1, 1, size=1) if is_q else hp.no_a
        outs = []
        for fn in (KH.hot_pre_packed_nb, KH.hot_pre_packed_numpy):
            q, lo, hi, st = np.empty(hp.n), np.empty(hp.mt), np.empty(hp.mt), np.empty((3, 2))
            r = fn(s, a, is_q, ft, ot, fs, os_, si, d, q, lo, hi, st)
            outs.append((q, lo, hi, st, np.array(r, dtype=float)))
        for x, y in zip(*outs, strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-14, atol=1e-14)
        q, lo, hi, st = outs[0][:4]
        eq = data.extra["eqQ" if is_q else "eqV"]
        sol = mpc.action_value(s, a, th) if is_q else mpc.value(s, th)
        if sol._z is None:
            continue
        args = (ft, ot, ti, fs, os_, si, d, q, lo, hi, eq, sol._z, sol._y, mpc.tol, s, st[0],
                a)
        check_post_twins(KH.hot_post_packed_nb, KH.hot_post_packed_numpy, args)


def test_packed_workspace_is_the_workspace():
    from lqmpc.kernels.activeset import as_workspace

    for Nu, ns in ((10, 18), (3, 0), (1, 2)):
        ref = as_workspace(Nu, ns)
        got = KH.packed_workspace(Nu, ns)[4]
        assert len(got) == len(ref)
        for x, y in zip(got, ref, strict=True):
            assert x.shape == y.shape and x.dtype == y.dtype and x.flags.c_contiguous
        assert np.array_equal(got[14], ref[14]) and got[18][0] == ref[18][0] == -1


def test_gradient_theta_fields_are_made_on_first_read():
    """grad_theta's θ holds the flat gradient; its fields, made when read, are the views."""
    import copy
    import pickle

    mpc, th = paper_linear_mpc()
    s = np.array([0.7, -0.2])
    sol = mpc.value(s, th)
    g = mpc.grad_theta(sol, allow_subgradient=True)
    assert "values" not in g.__dict__
    flat = g.flatten()  # read from the flat vector, no fields made
    assert "values" not in g.__dict__
    full = mpc._grad_all(sol)
    assert np.array_equal(flat, full[th.flat_index()])
    shapes, offs = mpc._field_offsets
    for i, (name, shape) in enumerate(shapes.items()):
        v = g.values[name]
        assert v.shape == shape and v.dtype == np.float64 and not v.flags.writeable
        assert np.array_equal(v, full[offs[i]:offs[i + 1]].reshape(shape))
    assert np.array_equal(g.flatten(), flat) and g.A is g.values["A"]
    assert np.array_equal(np.concatenate([g.values[k].ravel() for k in g.learnable]), flat)
    for other in (pickle.loads(pickle.dumps(mpc.grad_theta(sol, allow_subgradient=True))),
                  copy.deepcopy(mpc.grad_theta(sol, allow_subgradient=True))):
        assert np.array_equal(other.flatten(), flat)
        assert all(np.array_equal(other.values[k], g.values[k]) for k in shapes)
    with pytest.raises(AttributeError):
        _ = g.not_a_field


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning")
@pytest.mark.parametrize("solver", ["daqp", "activeset"])
def test_the_public_call_on_the_common_case(monkeypatch, solver):
    """``HotBase.call`` makes the warm calls, its solutions hold every field of the step-by-step
    ones (same values and types); what it does not take (a bad state, ``p``, an ``a`` outside
    the bounds, a new θ) goes the step-by-step way, with the same errors and results."""
    from lqmpc.exceptions import OptionError

    hot, ref, th = _pair(solver=solver)
    made = []
    call = MH.HotBase.call

    def counting(self, *args, **kw):
        sol = call(self, *args, **kw)
        made.append(sol is not None)
        return sol

    monkeypatch.setattr(MH.HotBase, "call", counting)
    rng = np.random.default_rng(9)
    scalars = ("kind", "value", "status", "success", "iterations", "kkt_residual",
               "n_weakly_active", "licq", "message", "backend", "form", "p")
    for k, s in enumerate(_states(rng, 40)):
        if k == 20:
            th = th.replace(b=th.values["b"] + 0.01)  # a new θ: set up the step-by-step way
        if k % 3 == 1:
            a = rng.uniform(-1, 1, 1)
            x, y = hot.action_value(s, a, th), ref.action_value(s, a, th)
        else:
            x, y = hot.value(s, th), ref.value(s, th)
        _assert_same(x, y)
        assert x.theta is th and x.origin == y.origin and _same(x.s, y.s) and _same(x.a, y.a)
        assert x.s is not s and set(x.__dict__) == set(y.__dict__)
        for f in scalars:
            assert type(getattr(x, f)) is type(getattr(y, f)), f
            assert getattr(x, f) == getattr(y, f) or x.value != x.value, f
    assert sum(made) > 30
    n = sum(made)
    s = np.array([0.5, 0.1])
    for bad in (np.array([np.nan, 0.0]), np.array([0.0, np.inf])):
        with pytest.raises(LqmpcError) as e1:
            hot.value(bad, th)
        with pytest.raises(LqmpcError) as e2:
            ref.value(bad, th)
        assert str(e1.value) == str(e2.value)
    with pytest.raises(OptionError):
        hot.value(s, th, p={"x_ref": [1.0, 0.0]})
    out = np.array([1.5])
    _assert_same(hot.action_value(s, out, th), ref.action_value(s, out, th))
    assert sum(made) == n  # none of these was the common case
    _assert_same(hot.value(s, th), ref.value(s, th))
    assert sum(made) == n + 1
