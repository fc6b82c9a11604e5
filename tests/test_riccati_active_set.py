"""The exact active-set phase of the Riccati backend (issue 16, long horizons).

References: the condensed form with DAQP (an exact active-set solve of the same scheme) and
the numpy twin of every kernel.
"""

from __future__ import annotations

import numpy as np
import pytest

from lqmpc.examples import paper_linear_mpc
from lqmpc.kernels import riccati as K
from lqmpc.kernels import riccati_as as KA
from lqmpc.mpc.kkt import kkt_check

#: paper-example states whose optimum at N = 20 has state equalities (a slack with both of
#: its rows active), some with active input bounds too
STATES = ([0.03242225, -0.06808291], [1.10910139, 0.6652883], [-0.02600341, -0.60297391])


def _problem(N: int, s):
    mpc, th = paper_linear_mpc(horizon=N, form="sparse", solver="riccati")
    be = mpc._backend("V")
    b = mpc.builder
    data = mpc._data(th)
    st = be._stages(data)
    vec = b.vectors(data, np.asarray(s, float), None)
    return mpc, be, b, data, st, vec, be._problem(st, vec)


def _ipm_point(be, b, args):
    out = be._outputs(b.N, b.nx, b.nu)
    status, _ = K.riccati_ipm(*args, 100, 1e-11, *out)
    assert status == K.RIC_OPTIMAL
    return out


def _run(kernel, args, b, out, identify, max_repairs, ws=None):
    o = [a.copy() for a in out]
    if ws is None:
        wu = np.zeros((b.N, b.nu), np.int64)
        wx = np.zeros((b.N + 1, b.nx, 3), np.int64)
    else:
        wu, wx = (w.copy() for w in ws)
    status, rep = kernel(*args, wu, wx, identify, max_repairs, *o)
    return status, rep, o, wu, wx


@pytest.mark.skipif(KA.active_set_nb is None, reason="numba is not installed")
@pytest.mark.parametrize("s", STATES)
def test_numba_active_set_agrees_with_numpy_twin(s):
    _, be, b, _, _, _, args = _problem(20, s)
    out = _ipm_point(be, b, args)
    # from the interior point, and from the slacks at zero only (the repairs)
    ws0 = (np.zeros((b.N, b.nu), np.int64), np.zeros((b.N + 1, b.nx, 3), np.int64))
    ws0[1][:, :, 2] = 1
    n_eq = []
    for identify, max_repairs in ((True, 20), (False, 30)):
        ref = _run(KA.active_set_numpy, args, b, out, identify, max_repairs, ws0)
        got = _run(KA.active_set_nb, args, b, out, identify, max_repairs, ws0)
        assert ref[0] == got[0] and ref[1] == got[1]
        for a, c in zip(ref[2], got[2], strict=True):
            np.testing.assert_allclose(c, a, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(ref[3], got[3])
        np.testing.assert_array_equal(ref[4], got[4])
        n_eq.append(int((ref[4].sum(axis=2) == 2).sum()))
    assert ref[1] > 0 and n_eq[0] >= 1  # repairs and state equalities were exercised


@pytest.mark.parametrize("s", STATES)
def test_absorbed_state_equalities_agree_with_their_schur_complement(s, monkeypatch):
    """The equalities imposed on the inputs before them, or by their Schur complement."""
    _, be, b, data, st, vec, args = _problem(20, s)
    out = _ipm_point(be, b, args)
    ref = _run(KA.active_set_numpy, args, b, out, True, 20)
    assert ref[0] == K.RIC_OPTIMAL
    monkeypatch.setattr(KA, "_lq_eq", lambda *a: False)  # the numpy twin reads the module
    schur = _run(KA.active_set_numpy, args, b, out, True, 20)
    assert schur[0] == K.RIC_OPTIMAL
    for a, c in zip(ref[2], schur[2], strict=True):
        np.testing.assert_allclose(c, a, rtol=1e-8, atol=1e-10)
    for o in (ref, schur):  # exact: the KKT residual of the QP at rounding
        raw = be._result(data, vec, st, o[2], o[0], o[1], 0.0, "", True)
        assert kkt_check(data, vec, b, raw.z, raw.y, 1e-8)[0] < 1e-11


@pytest.mark.parametrize("N", [20, 30])
def test_exact_points_match_the_condensed_form(N):
    ric, th = paper_linear_mpc(horizon=N, form="sparse", solver="riccati")
    cond, _ = paper_linear_mpc(horizon=N, form="condensed")
    rng = np.random.default_rng(N)
    n_exact = 0
    for s in [*STATES, *np.column_stack([rng.uniform(-0.2, 1.2, 6), rng.uniform(-1, 1, 6)])]:
        r, c = ric.value(s, th), cond.value(s, th)
        assert r.success and c.success
        assert r.value == pytest.approx(c.value, rel=1e-9, abs=1e-10)
        np.testing.assert_allclose(r.u0, c.u0, atol=1e-8)
        n_exact += "active set" in r.message
    assert n_exact >= 6  # the active-set phase, not the pipeline's refinement, made them exact


def test_warm_start_from_the_last_working_set_gives_the_cold_point():
    mpc, th = paper_linear_mpc(horizon=30, form="sparse", solver="riccati")
    b = mpc.builder
    data = mpc._data(th)
    be = mpc._backend("V")
    s0 = np.array([0.5, -0.2])
    be.solve(data, b.vectors(data, s0, None), warm=False)
    vec = b.vectors(data, s0 + [1e-3, -1e-3], None)
    warm = be.solve(data, vec, warm=True)
    assert warm.exact and "last working set" in warm.message
    cold = be.solve(data, vec, warm=False)
    assert cold.exact and "interior point" in cold.message
    np.testing.assert_allclose(warm.z, cold.z, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(warm.y, cold.y, rtol=1e-9, atol=1e-11)


def test_active_set_phase_can_be_switched_off():
    mpc, th = paper_linear_mpc(horizon=20, form="sparse", solver="riccati",
                               solver_options={"max_repairs": 0, "warm_repairs": 0})
    b = mpc.builder
    data = mpc._data(th)
    raw = mpc._backend("V").solve(data, b.vectors(data, np.array(STATES[0]), None))
    assert not raw.exact and "active set" not in raw.message
    sol = mpc.value(STATES[0], th)  # the pipeline refines the interior point, as before
    ref, _ = paper_linear_mpc(horizon=20, form="condensed")
    assert sol.success and sol.value == pytest.approx(ref.value(STATES[0], th).value, abs=1e-9)


def test_interior_point_at_rounding_is_final_without_refinement(monkeypatch):
    """N = 80: the active-set phase is not exact; the interior point (residual ≤ 1e-11) is kept.

    Reference: the same scheme with the pipeline's active-set refinement (``final_below``
    switched off), as before; the condensed form (DAQP) is unreliable at this length.
    """
    import lqmpc.mpc.pipeline as pl

    calls = []
    real = pl.refine

    def counted(*args, **kw):
        calls.append(1)
        return real(*args, **kw)

    monkeypatch.setattr(pl, "refine", counted)
    mpc, th = paper_linear_mpc(horizon=80, form="sparse", solver="riccati")
    old, _ = paper_linear_mpc(horizon=80, form="sparse", solver="riccati")
    old._backend("V").final_below = -1.0  # the refinement path
    rng = np.random.default_rng(1)
    for s in np.column_stack([rng.uniform(-0.2, 1.2, 4), rng.uniform(-1, 1, 4)]):
        n0 = len(calls)
        sol = mpc.value(s, th)
        assert sol.success and len(calls) == n0  # taken as it is
        data = mpc._data(th)
        vec = mpc.builder.vectors(data, s, None)
        assert kkt_check(data, vec, mpc.builder, sol._z, sol._y, mpc.tol)[0] <= 1e-11
        assert sol.kkt_residual <= 1e-11
        ref = old.value(s, th)
        assert ref.success and len(calls) > n0  # the old path refines
        assert sol.value == pytest.approx(ref.value, rel=1e-9, abs=1e-10)
        np.testing.assert_allclose(sol.u0, ref.u0, atol=1e-8)
        # the refinement reads weakly active rows off the degenerate tail (a worse point):
        # the interior point has no more of them
        assert sol.n_weakly_active <= ref.n_weakly_active
        assert sol.kkt_residual <= ref.kkt_residual
        assert np.isfinite(mpc.grad_theta(sol, allow_subgradient=True).flatten()).all()


def _licq_reference(b, data, st, atu, atx):
    """The rank test of the rows ``atu``/``atx`` on the QP's own matrices (dense)."""
    nb, n = b.n_bounded, b.n
    at = np.zeros(nb + data.C.shape[0], bool)
    at[: b.n_u] = atu.ravel()
    at[b.n_u : nb] = atx[st["ks"], st["cs"], 2]
    for side in (0, 1):
        at[nb + st["rows_at"][side]] = atx[:, :, side][st["has"][side]]
    at[nb : nb + b.N * b.nx] = True  # the dynamics
    J = np.vstack([np.eye(nb, n), data.C.toarray()])[at]
    return bool(np.linalg.matrix_rank(J) == J.shape[0])


@pytest.mark.parametrize("seed", range(3))
def test_stagewise_licq_agrees_with_the_rank_test(seed):
    mpc, th = paper_linear_mpc(horizon=8, form="sparse", solver="riccati")
    b = mpc.builder
    data = mpc._data(th)
    st = mpc._backend("V")._stages(data)
    rng = np.random.default_rng(seed)
    decided = {0: 0, 1: 0}
    for _ in range(40):
        atu = rng.random((b.N, b.nu)) < 0.3
        atx = (rng.random((b.N + 1, b.nx, 3)) < rng.choice([0.1, 0.3, 0.5])) & st["sig"][..., None]
        atx[:, :, :2] &= np.stack(st["has"], axis=-1)
        args = (st["A"], st["B"], atu, atx, st["sig"], st["axl"], st["asl"], st["axu"],
                st["asu"])
        got = KA.licq_numpy(*args)
        if KA.licq_nb is not None:
            assert int(KA.licq_nb(*args)) == got
        if got >= 0:
            decided[got] += 1
            assert bool(got) == _licq_reference(b, data, st, atu, atx)
    assert decided[0] and decided[1]  # both verdicts were exercised


def _fd_value(mpc, s, th, i, h):
    """``(V(θ + h eᵢ) − V(θ))/h`` and ``(V(θ) − V(θ − h eᵢ))/h``: the one-sided slopes."""
    v = th.flatten()
    e = np.zeros_like(v)
    e[i] = h
    vp, v0, vm = (mpc.value(s, th.unflatten(w)).value for w in (v + e, v, v - e))
    return (vp - v0) / h, (v0 - vm) / h


def test_interior_point_at_a_kink_is_flagged_and_refused():
    """N = 80, s = (0.3, −0.2): the tail runs along the bound x ≥ 0 with zero multipliers.

    The interior point kept at rounding has slacks ≈ 1e-4 and multipliers ≈ 4e-7 there
    (both of order √μ): degenerate rows the bound test alone missed (it counted 0, so a
    strict ``grad_theta`` returned a subgradient). The kink is real — Vθ's one-sided slopes
    in ``f[0]`` differ — so the strict derivative must refuse.
    """
    from lqmpc.exceptions import DifferentiationError

    mpc, th = paper_linear_mpc(horizon=80, form="sparse", solver="riccati")
    s = np.array([0.3, -0.2])
    sol = mpc.value(s, th)
    assert sol.success and sol.n_weakly_active > 0
    with pytest.raises(DifferentiationError, match="weakly active"):
        mpc.grad_theta(sol)
    i = th.labels().index("f[0]")
    right, left = _fd_value(mpc, s, th, i, 1e-5)
    assert abs(right - left) > 1e-2  # not differentiable: the refusal is right


def test_interior_points_away_from_kinks_give_the_finite_difference_gradient():
    """N = 80 with the lower state bound moved off the origin (x ≥ −0.1): no kink in the tail.

    The interior points are not flagged (no over-flagging by :func:`interior_weak`) and the
    strict ``grad_theta`` equals central finite differences of Vθ to 1e-5 relative.
    """
    mpc, th = paper_linear_mpc(horizon=80, form="sparse", solver="riccati")
    th = th.replace(x_lb=np.array([-0.1, -0.1]))
    rng = np.random.default_rng(80)
    checked = 0
    for s in rng.uniform(-0.3, 0.5, (6, 2)):
        sol = mpc.value(s, th)
        assert sol.success
        if sol.n_weakly_active:
            continue
        g = mpc.grad_vector(sol)
        v = th.flatten()
        fd = np.empty_like(v)
        for i in range(v.size):
            e = np.zeros_like(v)
            e[i] = 1e-6
            fd[i] = (mpc.value(s, th.unflatten(v + e)).value
                     - mpc.value(s, th.unflatten(v - e)).value) / 2e-6
        assert np.abs(g - fd).max() <= 1e-5 * max(1.0, np.abs(fd).max())
        checked += 1
    assert checked >= 4


def test_interior_point_at_a_kink_is_flagged_through_the_scaled_fallback():
    """The "ruiz" attempt unscales its point and checks it again: the kink still counts."""
    from lqmpc.mpc.kkt import interior_weak

    mpc, th = paper_linear_mpc(horizon=80, form="sparse", solver="riccati")
    s = np.array([0.3, -0.2])
    builder, adata, scaling, backend = mpc._fallback("ruiz", th)("V")
    att = mpc._attempt("V", "ruiz", builder, adata, backend, s, None, th, False, scaling)
    assert att.success
    vec = builder.vectors(adata, s, None)
    assert att.n_weak >= interior_weak(adata, vec, builder, att.z, att.y) > 0
