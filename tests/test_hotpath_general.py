"""The general hot path (lqmpc.mpc.hot_general) is the step-by-step general path, bit for bit.

Two copies of each random general scheme (condensed + DAQP, and the opt-in
``solver="activeset"`` on ℓ1-soft problems: polytopic stage rows hard and
soft, terminal rows and equalities, rate penalties and bounds, per-stage and hard state
bounds — the problems of :mod:`test_general_oracle`) see the same calls; one has the hot
path switched off (``mpc.__dict__["_hot"] = None``: the step-by-step path, the reference).
Every number of every solution must be equal (``np.array_equal``, no tolerance): the
value, u0, the QP's primal and dual vectors, the status and message, the sparse point and
the multipliers of every logical row, ∇θ and ∇θπθ — over new states and new per-solve
parameters ``p`` (references, previews, ``u_{−1}``) each call, Vθ and Qθ, θ updates and cold
solves (the step-by-step way), and forced failures (a tolerance no point passes, a DAQP
iteration limit, a backend that raises or returns a wrong point): a failed or inaccurate
point goes to the fallbacks and stays a status. The kernels' numpy twins are checked
against the compiled ones.
"""

import numpy as np
import pytest
from test_general_oracle import random_case
from test_hotpath import (
    check_post_twins,
    check_replaced_solve_obeyed,
    count_first_attempts,
)

from lqmpc import LinearMPC
from lqmpc.kernels import hot_general as KG
from lqmpc.mpc import hot_general as MG

PD_FIELDS = ("x", "u", "sigma", "chi", "mu_lb", "mu_ub", "nu_lb", "nu_ub", "zeta", "mu_sigma",
             "rows", "zs", "ys")


def _same(x, y):
    if x is None or y is None:
        return x is None and y is None
    return np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)


def _assert_same(a, b):
    assert a.status == b.status and a.success == b.success and a.message == b.message
    assert _same(a.value, b.value) and _same(a.u0, b.u0)
    assert _same(a._z, b._z) and _same(a._y, b._y) and _same(a.p, b.p)
    assert a.kkt_residual == b.kkt_residual or (np.isinf(a.kkt_residual)
                                                and np.isinf(b.kkt_residual))
    assert a.n_weakly_active == b.n_weakly_active and a.licq == b.licq
    assert a.iterations == b.iterations and a.form == b.form and a.backend == b.backend
    if a._z is not None:
        for f in PD_FIELDS:
            assert _same(getattr(a.primal_dual, f), getattr(b.primal_dual, f)), f


@pytest.fixture
def taken(monkeypatch):
    """Count the first attempts the general hot path made."""
    return count_first_attempts(monkeypatch, MG.GeneralHotPath)


def _pair(i, rng, **options):
    # DAQP unless told: the default of a general scheme whose rows the compiled active-set
    # solver takes is that solver ("auto"), the tests of DAQP's hot path name it
    options.setdefault("solver", "daqp")
    kw, P, th, s, p = random_case(rng, i)
    if options.get("solver") == "activeset":  # ℓ1-soft rows only
        kw.update({k: 0.0 * np.asarray(kw[k]) for k in ("w2", "w2_c", "w2_cf") if k in kw})
    kw.update(options)
    hot = LinearMPC(P["nx"], P["nu"], P["N"], form="condensed", **kw)
    ref = LinearMPC(P["nx"], P["nu"], P["N"], form="condensed", **kw)
    ref.__dict__["_hot"] = None
    th = {k: v for k, v in th.items() if k not in ("e", "e_f") or np.size(v)}
    learn = tuple(k for k in ("A", "b", "h_l", "H_l", "x_ub", "e", "e_f") if k in th)
    theta = hot.default_theta(**th, learnable=learn)
    return hot, ref, theta, P, s, p


def _moves(rng, P, s, p, n):
    """``n`` states and per-solve parameters near the problem's own (mostly feasible)."""
    for _ in range(n):
        q = {k: v + 0.05 * rng.standard_normal(np.shape(v)) for k, v in p.items()}
        yield s + 0.1 * rng.standard_normal(s.size), q


def _stats(sol, builder):
    """``(soft slack > 0, an active hard row, an active soft row)`` of a solution."""
    R = builder.rows
    act = np.abs(sol.primal_dual.rows) > 1e-9
    sig = sol._z[builder.n_u:builder.n_bounded]
    hard = ~R.soft & (np.array(R.kind) != "eq")
    return bool(np.any(sig > 1e-9)), bool(np.any(act & hard)), bool(np.any(act & R.soft))


@pytest.mark.parametrize("solver", ["daqp", "activeset", "auto"])
def test_general_value_and_action_value_bitwise(taken, solver):
    rng = np.random.default_rng(21)
    n_slack = n_hard = n_soft = n_q = n_grad = n_sens = n_rate = 0
    for i in range(16):
        hot, ref, th, P, s0, p0 = _pair(i, rng, solver=solver)
        n_rate += bool(np.any(P["R_du"]))
        for k, (s, p) in enumerate(_moves(rng, P, s0, p0, 12)):
            if k % 3 == 2:
                a = np.clip(rng.uniform(-1.1, 1.1, P["nu"]), P["u_lb"][0] - 0.05, P["u_ub"][0])
                x, y = hot.action_value(s, a, th, p=p), ref.action_value(s, a, th, p=p)
                n_q += x.success
            else:
                x, y = hot.value(s, th, p=p), ref.value(s, th, p=p)
            _assert_same(x, y)
            if not x.success:
                continue
            sl, hd, sf = _stats(x, hot.builder)
            n_slack, n_hard, n_soft = n_slack + sl, n_hard + hd, n_soft + sf
            assert np.array_equal(hot.grad_vector(x, allow_subgradient=True),
                                  ref.grad_vector(y, allow_subgradient=True))
            n_grad += 1
            if x.kind == "V" and k % 4 == 0:
                pa = hot.policy_sensitivity(s, th, solution=x, allow_subgradient=True, p=p)
                pb = ref.policy_sensitivity(s, th, solution=y, allow_subgradient=True, p=p)
                assert np.array_equal(pa, pb)
                n_sens += 1
        # without p (zero parameters) the same
        _assert_same(hot.value(s0, th), ref.value(s0, th))
    # the problems exercise slacks, active hard and soft rows, rates, Qθ; the hot path worked
    assert n_slack > 20 and n_hard > 20 and n_soft > 20 and n_rate > 5
    assert n_q > 20 and n_grad > 100 and n_sens > 10
    assert taken["hot"] > 150


def test_general_bench_problem_bitwise(taken):
    """The benchmark's chain (4 polytopic rows, a rate penalty, a moving reference)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_general as bg

    states, ps = bg.closed_loop(40, 0)
    _, _, hot, th, *_ = bg.schemes()
    _, _, ref, *_ = bg.schemes()
    ref.__dict__["_hot"] = None
    for i, (s, p) in enumerate(zip(states, ps, strict=True)):
        if i % 4 == 3:
            a = np.array([0.3, -0.2])
            _assert_same(hot.action_value(s, a, th, p=p), ref.action_value(s, a, th, p=p))
        else:
            _assert_same(hot.value(s, th, p=p), ref.value(s, th, p=p))
    assert taken["hot"] >= 35


def test_general_theta_updates_and_cold_solves(taken):
    rng = np.random.default_rng(5)
    hot, ref, th, P, s0, p0 = _pair(3, rng)
    for i, (s, p) in enumerate(_moves(rng, P, s0, p0, 60)):
        if i % 15 == 0:  # a new θ: DAQP takes the new matrices the step-by-step way
            th = th.replace(b=th.values["b"] + rng.normal(scale=0.01, size=P["nx"]))
        warm = i % 7 != 3
        _assert_same(hot.value(s, th, p=p, warm=warm), ref.value(s, th, p=p, warm=warm))
    assert taken["hot"] > 40 and taken["declined"] >= 8


@pytest.mark.parametrize("options", [dict(tol=1e-20), dict(solver_options={"iter_limit": 2})])
def test_general_failures_take_the_same_way(taken, options):
    """An attempt that the verification (or DAQP) rejects continues the step-by-step way.

    ``tol=1e-20``: every point is rejected; each is solved first at the default tolerance
    (which sets DAQP up warm), so that the rejected first attempt is the hot path's.
    """
    rng = np.random.default_rng(8)
    other = 0
    tol = options.pop("tol", None)
    for i in (1, 2, 4):
        hot, ref, th, P, s0, p0 = _pair(i, rng, **options)
        for s, p in _moves(rng, P, s0, p0, 8):
            if tol is not None:
                _assert_same(hot.value(s, th, p=p), ref.value(s, th, p=p))
                hot.tol = ref.tol = tol
            a, b = hot.value(s, th, p=p), ref.value(s, th, p=p)
            _assert_same(a, b)
            other += (not a.success) or "form" in a.message
            if not a.success:
                assert np.isnan(a.value) and a.status in ("inaccurate", "max_iter", "failed",
                                                          "infeasible")
            if tol is not None:
                hot.tol = ref.tol = 1e-8
                assert not a.success and a.status == "inaccurate"
    assert other >= 4  # failed, or solved in a fallback form
    if tol is not None:
        assert taken["hot"] >= 24  # the hot path made every rejected first attempt


@pytest.mark.parametrize("fault", ["raise", "wrong", "flag"])
def test_a_faulty_backend_point_stays_a_status(taken, fault):
    """A backend that raises, fails or returns a wrong point: never a number from it."""
    rng = np.random.default_rng(13)
    hot, ref, th, P, s0, p0 = _pair(2, rng)
    hot.value(s0, th, p=p0)  # set DAQP up (the step-by-step way)
    backend = hot._backend("V")
    update_solve = type(backend).update_solve
    calls = []

    def faulty(self, q, lo, hi):
        calls.append(1)
        x, lam, flag, it, el = update_solve(self, q, lo, hi)
        if fault == "raise":
            raise RuntimeError("injected")
        if fault == "flag":
            return x, lam, -4, it, el
        return np.asarray(x) + 0.5, lam, flag, it, el

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(type(backend), "update_solve", faulty)
        for s, p in _moves(rng, P, s0, p0, 6):
            got, want = hot.value(s, th, p=p), ref.value(s, th, p=p)
            assert got.success == want.success
            if got.success:  # solved again (cold or in a fallback form): the true optimum
                assert abs(got.value - want.value) <= 1e-9 * (1 + abs(want.value))
                assert got.kkt_residual <= 1e-9
            else:
                assert np.isnan(got.value) and got.status == want.status
    assert calls and taken["hot"] >= len(calls)


def test_a_replaced_solve_is_obeyed(taken):
    """A backend whose solve is replaced (a subclass, a fault injection) is driven by it."""
    rng = np.random.default_rng(2)
    hot, _, th, _, s, p = _pair(1, rng)
    check_replaced_solve_obeyed(taken, lambda: hot.value(s, th, p=p))


def test_where_the_general_hot_path_applies():
    kw = dict(u_lb=-1, u_ub=1, C=[[1.0, 0.0]], D=[[0.5]], e=[1.0])
    assert isinstance(LinearMPC(2, 1, 5, **kw)._hot_path(), MG.GeneralHotPath)
    assert isinstance(LinearMPC(2, 1, 5, solver="activeset", **kw)._hot_path(),
                      MG.GeneralHotPath)
    assert LinearMPC(2, 1, 5, form="sparse", **kw)._hot_path() is None
    assert LinearMPC(2, 1, 5, solver="osqp", **kw)._hot_path() is None

    class Sub(LinearMPC):
        def _finish(self, *args, **kw):  # an overridden hook: the step-by-step path
            return super()._finish(*args, **kw)

    assert Sub(2, 1, 5, **kw)._hot_path() is None


def test_general_kernels_agree_with_their_numpy_twins():
    rng = np.random.default_rng(17)
    for i in range(6):
        hot, _, th, P, s0, p0 = _pair(i, rng)
        hot.value(s0, th, p=p0)
        hp = hot._hot
        data = hot._data(th)
        ft, ot, ti = hp.per_theta(data, th)
        fs, os_, d = hp.scheme
        for k, (s, p) in enumerate(_moves(rng, P, s0, p0, 6)):
            pv = hot._p(p)
            is_q = k % 2 == 1
            a = rng.uniform(-0.5, 0.5, P["nu"]) if is_q else hp.no_a
            outs = []
            for fn in (KG.gen_pre_packed_nb, KG.gen_pre_packed_numpy):
                q, lo, hi = np.empty(hp.n), np.empty(hp.mt), np.empty(hp.mt)
                c = fn(s, pv, a, is_q, ft, ot, ti, fs, os_, d, q, lo, hi)
                outs.append((q, lo, hi, np.array([c])))
            for x, y in zip(*outs, strict=True):
                np.testing.assert_allclose(x, y, rtol=1e-13, atol=1e-13)
            q, lo, hi = outs[0][:3]
            sol = hot.action_value(s, a, th, p=p) if is_q else hot.value(s, th, p=p)
            if sol._z is None:
                continue
            eq = data.extra["eqQ" if is_q else "eqV"]
            args = (ft, ot, ti, fs, os_, d, q, lo, hi, eq, sol._z, sol._y, hot.tol, s, pv, a)
            check_post_twins(KG.gen_post_packed_nb, KG.gen_post_packed_numpy, args)


def test_fused_general_kernel_agrees_with_its_numpy_twin():
    """``gen_as_packed_nb`` (vectors, active-set solve, checks) and its numpy twin, from the
    same working set: the same status and iterations, the points and numbers to 1e-9."""
    import copy

    rng = np.random.default_rng(23)
    n = 0
    for i in range(6):
        hot, _, th, P, s0, p0 = _pair(i, rng, solver="activeset")
        hot.value(s0, th, p=p0)
        hp, be = hot._hot, hot._backend("V")
        data = hot._data(th)
        ft, ot, ti = hp.per_theta(data, th)
        fs, os_, d = hp.scheme
        for k, (s, p) in enumerate(_moves(rng, P, s0, p0, 4)):
            pv = hot._p(p)
            is_q = k % 2 == 1
            a = rng.uniform(-0.5, 0.5, P["nu"]) if is_q else hp.no_a
            eq = data.extra["eqQ" if is_q else "eqV"]
            if not be.ready(data, True):
                hot.value(s, th, p=p)
                continue
            outs = []
            for fn in (KG.gen_as_packed_nb, KG.gen_as_packed_numpy):
                fx, pos, wf, wi = (copy.copy(x) for x in (be.fx, be.pos, be.wf, be.wi))
                q, lo, hi = np.empty(hp.n), np.empty(hp.mt), np.empty(hp.mt)
                z, y = np.zeros(hp.n), np.zeros(hp.mt)
                r = fn(s, pv, a, is_q, ft, ot, ti, fs, os_, d, q, lo, hi, eq, z, y, hot.tol,
                       be.P, be.C, be.cend, be.Nu, be.ns, *be.groups, fx, pos, be.max_iter,
                       be.n_repair, wf, be.wo, wi, be.wio, be.hard_weight)
                outs.append((r, z, y, q, lo, hi))
            (r1, *v1), (r2, *v2) = outs
            assert r1[1:3] == r2[1:3] and r1[3] == r2[3] and r1[5] == r2[5]
            np.testing.assert_allclose(np.array(r1, float), np.array(r2, float), rtol=1e-9,
                                       atol=1e-12)
            for x, y in zip(v1, v2, strict=True):
                np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12)
            n += r1[1] == 0
            hot.value(s, th, p=p)  # the scheme's own solve moves the working set on
    assert n >= 12


def test_structure_ranges_cover_the_nonzeros_and_change_no_sum():
    from lqmpc.kernels.kkt import (
        full_ranges,
        kkt_ranges,
        kkt_relative_nb,
        kkt_relative_numpy,
        kkt_relative_ranges,
    )

    rng = np.random.default_rng(4)
    for n_u, ns, m in ((5, 7, 9), (4, 0, 3), (3, 2, 0), (6, 6, 12)):
        n = n_u + ns
        P = rng.standard_normal((n, n)) * (rng.random((n, n)) < 0.4)
        C = rng.standard_normal((m, n)) * (rng.random((m, n)) < 0.3)
        C[:1] = 0.0  # a row without entries
        r = KG.structure_ranges(P, C, n_u)
        p_lo, p_hi, c1, d1, c2, d2 = np.split(r, np.cumsum([n, n, m, m, m]))
        for i in range(n):
            assert not np.any(np.delete(P[i], np.arange(p_lo[i], p_hi[i])))
        for k in range(m):
            keep = np.r_[np.arange(c1[k], d1[k]), np.arange(c2[k], d2[k])]
            assert d1[k] <= n_u <= c2[k] or c2[k] == d2[k]
            assert not np.any(np.delete(C[k], keep))
        q = rng.standard_normal(n)
        z = rng.standard_normal(n)
        y = rng.standard_normal(n + m) * (rng.random(n + m) < 0.5)
        lo, hi = -np.abs(rng.standard_normal(n + m)), np.abs(rng.standard_normal(n + m))
        eq = np.zeros(n + m, bool)
        work = np.empty(2 * n + m)
        full = kkt_ranges(P, C, q, lo, hi, eq, z, y, n, 1e-8, *full_ranges(n, m))
        ranged = kkt_ranges(P, C, q, lo, hi, eq, z, y, n, 1e-8, p_lo, p_hi, c1, d1, c2, d2,
                            work)
        assert full == ranged
        rel = kkt_relative_nb(P, C, q, lo, hi, z, y, n)
        assert kkt_relative_ranges(P, C, q, lo, hi, z, y, n, p_lo, p_hi, c1, d1, c2, d2) == rel
        np.testing.assert_allclose(rel, kkt_relative_numpy(P, C, q, lo, hi, z, y, n),
                                   rtol=1e-12, atol=1e-15)
