"""The compiled kernels agree with their numpy twins (same definitions, independent code)."""

import numpy as np
import pytest

from lqmpc.kernels import condense as KC
from lqmpc.kernels import kkt as KK
from lqmpc.kernels._numba import HAVE_NUMBA


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not importable; numpy path in use")
@pytest.mark.parametrize("seed", range(20))
def test_kkt_kernel_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    n, m, nb = 6, 5, 4
    M = rng.standard_normal((n, n))
    P = M @ M.T
    C = rng.standard_normal((m, n))
    q = rng.standard_normal(n)
    z = rng.standard_normal(n)
    zz = np.concatenate([z[:nb], C @ z])
    lo = zz - rng.uniform(0, 1, nb + m) * (rng.random(nb + m) < 0.6)
    hi = zz + rng.uniform(0, 1, nb + m) * (rng.random(nb + m) < 0.6)
    lo[rng.random(nb + m) < 0.2] = -np.inf
    hi[rng.random(nb + m) < 0.2] = np.inf
    eq = lo == hi
    y = rng.standard_normal(nb + m) * (rng.random(nb + m) < 0.5)
    a = KK.kkt_dense(P, C, q, lo, hi, eq, z, y, nb, 1e-8)
    b = KK.kkt_dense_numpy(P, C, q, lo, hi, eq, z, y, nb, 1e-8)
    assert a[1] == b[1]
    assert a[0] == pytest.approx(b[0], rel=1e-12, abs=1e-15)
    assert a[2] == pytest.approx(b[2], rel=1e-12, abs=1e-15)


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not importable; numpy path in use")
def test_stage0_kernel_matches_numpy():
    rng = np.random.default_rng(0)
    for _ in range(50):
        lo = np.array([0.0, -1.0, -np.inf])
        hi = np.array([1.0, np.inf, 2.0])
        s = rng.uniform(-2, 3, 3)
        s[rng.random(3) < 0.2] = 0.0  # exactly on a bound sometimes
        w = rng.uniform(1, 5, 3)
        w2 = rng.uniform(0, 1, 3) * (rng.random() < 0.5)
        a = KC.stage0(lo, hi, w, w2, s)
        b = KC.stage0_numpy(lo, hi, w, w2, s)
        for x, y in zip(a[:3], b[:3], strict=True):
            assert np.allclose(x, y, rtol=1e-14, atol=0)
        assert a[3] == pytest.approx(b[3], rel=1e-14)
        assert a[4] == b[4]


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not importable; numpy path in use")
@pytest.mark.parametrize("seed", range(12))
def test_condense_kernel_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    nx, nu, N = 1 + seed % 4, 1 + seed % 2, 1 + seed % 7
    A = rng.standard_normal((nx, nx))
    B = rng.standard_normal((nx, nu))
    H = rng.standard_normal((nx + nu, nx + nu))
    HV = rng.standard_normal((nx, nx))
    args = (A, B, rng.standard_normal(nx), H + H.T, rng.standard_normal(nx + nu),
            rng.standard_normal(nx + nu), HV + HV.T, rng.standard_normal(nx),
            0.9 ** np.arange(N + 1), rng.uniform(0.5, 1, N))
    for x, y in zip(KC.condense(*args), KC.condense_numpy(*args), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not importable; numpy path in use")
@pytest.mark.parametrize("prestabilize", [False, True])
def test_compiled_gradient_matches_structured_gradient(prestabilize, monkeypatch):
    import lqmpc.mpc.linear as mpc_module
    from lqmpc.examples import paper_linear_mpc
    from lqmpc.mpc import THETA_FIELDS

    rng = np.random.default_rng(7)
    for trial in range(20):
        mpc, th0 = paper_linear_mpc(prestabilize=prestabilize, horizon=1 + trial % 12,
                                    discount_f=trial % 2 == 0)
        th0 = th0.replace(learnable=tuple(THETA_FIELDS))
        th = th0.unflatten(th0.flatten() + 0.02 * rng.standard_normal(th0.n_learnable))
        s = rng.uniform([-0.3, -0.8], [1.2, 0.8])
        for sol in (mpc.value(s, th), mpc.action_value(s, rng.uniform(-1, 1, 1), th)):
            fast = mpc.grad_theta(sol, allow_subgradient=True).flatten()
            with monkeypatch.context() as m:
                m.setattr(mpc_module, "_grad_condensed", None)
                ref = mpc.grad_theta(sol, allow_subgradient=True).flatten()
            np.testing.assert_allclose(fast, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not importable; numpy path in use")
@pytest.mark.parametrize("seed", range(8))
def test_compiled_assembly_is_bitwise_the_numpy_assembly(seed, monkeypatch):
    """The one-kernel condensed QP equals the numpy assembly entry for entry (not just close:
    the learning runs are chaotic, so the numbers must not change by one rounding)."""
    import lqmpc.mpc.condensed as qp_module
    from lqmpc.examples import paper_linear_mpc
    from lqmpc.mpc import THETA_FIELDS

    rng = np.random.default_rng(seed)
    mpc, th0 = paper_linear_mpc(horizon=1 + seed, discount_f=seed % 2 == 0)
    th0 = th0.replace(learnable=tuple(THETA_FIELDS))
    th = th0.unflatten(th0.flatten() + 0.05 * rng.standard_normal(th0.n_learnable))
    b = mpc.builder
    fast = b.assemble(th)
    assert "cond" in fast.extra
    with monkeypatch.context() as m:
        m.setattr(qp_module, "_assemble_condensed", None)
        ref = b.assemble(th)
    for name in ("P", "C", "q0", "Qs", "l0", "u0", "Ls", "lb", "ub", "cs", "Css"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
    assert fast.c0 == ref.c0
    for key in ("M", "Gam", "Phi", "cvec", "Puu"):
        np.testing.assert_array_equal(fast.extra[key], ref.extra[key], err_msg=key)
    d = np.abs(np.diag(np.linalg.cholesky(ref.extra["Puu"])))
    assert fast.extra["cond"] == pytest.approx((d.max() / d.min()) ** 2, rel=1e-9)
    s = rng.uniform([-0.3, -0.8], [1.2, 0.8])
    for a in (None, rng.uniform(-1, 1, 1)):
        vf, vr = b.vectors(fast, s, a), b.vectors(ref, s, a)  # precomputed vs lazy maps
        for name in ("q", "lo_all", "hi_all", "eq_all"):
            np.testing.assert_array_equal(getattr(vf, name), getattr(vr, name), err_msg=name)
        assert vf.const == vr.const


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not importable; numpy path in use")
def test_compiled_assembly_flags_a_non_convex_reduced_hessian():
    from lqmpc import ParameterError
    from lqmpc.examples import paper_linear_mpc

    mpc, th = paper_linear_mpc()
    bad = th.replace(H_l=-np.eye(3))
    assert mpc.builder.assemble(bad).extra["cond"] == np.inf
    with pytest.raises(ParameterError, match="not positive definite"):
        mpc.value(np.zeros(2), bad)


@pytest.mark.parametrize("seed", range(6))
def test_kkt_kernels_refuse_non_finite_points(seed):
    """A NaN anywhere in the point (or an overflow in the data) is never a verified point."""
    rng = np.random.default_rng(seed)
    n, m, nb = 4, 3, 2
    M = rng.standard_normal((n, n))
    P, C, q = M @ M.T, rng.standard_normal((m, n)), rng.standard_normal(n)
    z, y = rng.standard_normal(n), np.zeros(nb + m)
    lo, hi = np.full(nb + m, -np.inf), np.full(nb + m, np.inf)
    eq = lo == hi
    bad_z = z.copy()
    bad_z[seed % n] = np.nan
    bad_q = q.copy()
    bad_q[seed % n] = np.inf
    for args in ((P, C, q, lo, hi, eq, bad_z, y), (P, C, bad_q, lo, hi, eq, z, y)):
        for fn in (KK.kkt_dense, KK.kkt_dense_numpy):
            res = fn(*args, nb, 1e-8)[0]
            assert res == np.inf, fn
