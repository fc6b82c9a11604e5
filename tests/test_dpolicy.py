"""∇θπθ from the condensed KKT system (lqmpc.kernels.dpolicy) against the sparse reference,
central finite differences and its numpy twin."""

from __future__ import annotations

import numpy as np
import pytest

from lqmpc import LinearMPC, Theta
from lqmpc.examples import paper_linear_mpc
from lqmpc.exceptions import DifferentiationError
from lqmpc.kernels import dpolicy as KD
from lqmpc.kernels._numba import HAVE_NUMBA
from lqmpc.mpc.kkt import active_sets
from lqmpc.mpc.theta import THETA_FIELDS

ALL = tuple(THETA_FIELDS)


def _random_problem(seed, nx=3, nu=2, N=6, **opts):
    """A random scheme and θ (every field learnable), costs convex, some bounds finite."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((nx, nx))
    A *= 1.05 / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((nx, nu))
    R = rng.standard_normal((nx + nu, nx + nu))
    H = R @ R.T / (nx + nu) + 0.5 * np.eye(nx + nu)
    S = rng.standard_normal((nx, nx))
    x_ub = np.where(rng.random(nx) < 0.7, rng.uniform(0.2, 0.8, nx), np.inf)
    opts = {"gamma": 0.95, "constrain_terminal": True, "w": 20.0, **opts}
    mpc = LinearMPC(nx, nu, N, u_lb=-np.ones(nu), u_ub=np.ones(nu), x_lb=-x_ub, x_ub=x_ub,
                    form="condensed", **opts)
    th = Theta.create(nx, nu, A=A, B=B, b=0.05 * rng.standard_normal(nx), H_l=H,
                      h_l=0.1 * rng.standard_normal(nx + nu), f=0.1 * rng.standard_normal(nx + nu),
                      H_Vf=S @ S.T + np.eye(nx), h_Vf=0.1 * rng.standard_normal(nx),
                      x_lb=0.05 * rng.standard_normal(nx), x_ub=0.05 * rng.standard_normal(nx),
                      learnable=ALL)
    return mpc, th, rng


def _points(mpc, th, rng, n, scale=1.5):
    """Differentiable points (verified, no weakly active constraint) of Vθ."""
    out = []
    for _ in range(20 * n):
        s = rng.uniform(-scale, scale, mpc.nx)
        sol = mpc.value(s, th)
        if sol.success and not sol.n_weakly_active and sol.licq:
            out.append((s, sol))
        if len(out) == n:
            break
    assert len(out) == n
    return out


def _paper():
    mpc, th = paper_linear_mpc()
    return mpc, th.replace(learnable=ALL), np.random.default_rng(3)


CASES = {
    "paper": _paper,
    "random": lambda: _random_problem(0),
    "random-w2-discount-f": lambda: _random_problem(1, w2=3.0, discount_f=True,
                                                    constrain_x0=False),
    "random-4x2-N10": lambda: _random_problem(2, nx=4, nu=2, N=10),
    "random-1-input": lambda: _random_problem(4, nx=2, nu=1, N=8),
}


@pytest.mark.parametrize("case", list(CASES))
def test_condensed_sensitivity_equals_the_sparse_reference(case):
    mpc, th, rng = CASES[case]()
    active = 0
    for s, sol in _points(mpc, th, rng, 12):
        assert mpc._condensed_sensitivity(sol)
        new = mpc.policy_sensitivity(s, th, solution=sol)
        ref = mpc._policy_sensitivity_reference(s, th, solution=sol)
        assert new.shape == ref.shape == (th.n_learnable, mpc.nu)
        err = np.max(np.abs(new - ref)) / max(1.0, np.max(np.abs(ref)))
        assert err <= 1e-10, (case, s, err)
        active += int(np.count_nonzero(sol._y))
    assert active > 0  # some constraints were active at the points


def _fd_policy(mpc, s, th, h):
    v = th.flatten()
    out = np.empty((v.size, mpc.nu))
    for i in range(v.size):
        e = np.zeros_like(v)
        e[i] = h
        out[i] = (mpc.policy(s, th.unflatten(v + e)) - mpc.policy(s, th.unflatten(v - e))) / (
            2 * h)
    return out


@pytest.mark.parametrize("case", ["paper", "random", "random-w2-discount-f"])
def test_condensed_sensitivity_matches_central_differences(case):
    mpc, th, rng = CASES[case]()
    checked = 0
    for s, sol in _points(mpc, th, rng, 8):
        J = mpc.policy_sensitivity(s, th, solution=sol)
        fd = _fd_policy(mpc, s, th, 1e-6)
        fd2 = _fd_policy(mpc, s, th, 5e-7)
        if np.max(np.abs(fd - fd2)) > 1e-7 * max(1.0, np.max(np.abs(fd))):
            continue  # an active-set change within h: not a differentiable point
        err = np.max(np.abs(J - fd)) / max(1.0, np.max(np.abs(fd)))
        assert err <= 1e-6, (case, th.labels()[int(np.argmax(np.abs(J - fd).max(1)))], err)
        checked += 1
    assert checked >= 4


def _kernel_args(mpc, sol):
    b = mpc.builder
    data = sol._aux[0]
    ex = data.extra
    v = sol.theta.values
    vec = b.vectors(data, sol.s, None)
    act_b, act_g, weak = active_sets(vec, data, b, sol._z, sol._y, mpc.tol)
    tail = (ex["Phi"], ex["Gam"], ex["cvec"], ex["M"], b.row_stage, b.row_state, b.n_sigma,
            *(np.ascontiguousarray(v[k]) for k in ("H_l", "h_l", "f", "H_Vf", "h_Vf")),
            b.gpow, b.disc_f)
    return data, vec, act_b, act_g, weak, tail


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")
@pytest.mark.parametrize("case", ["paper", "random-w2-discount-f", "random-4x2-N10"])
def test_compiled_kernels_agree_with_their_numpy_twins(case):
    mpc, th, rng = CASES[case]()
    nth = mpc._field_offsets[1][-1]
    for s, sol in _points(mpc, th, rng, 6):
        data, vec, act_b, act_g, weak, tail = _kernel_args(mpc, sol)
        nb = mpc.builder.n_bounded
        ab = np.zeros(nb, bool)
        ag = np.zeros(act_g.size, bool)
        assert KD.active_nb(sol._z, sol._y, data.C, vec.lo_all, vec.hi_all, vec.eq_all, nb,
                            mpc.tol, ab, ag) == weak
        assert np.array_equal(ab, act_b) and np.array_equal(ag, act_g)
        out_nb = np.empty((mpc.nu, nth))
        out_np = np.empty((mpc.nu, nth))
        yg = sol._y[nb:]
        assert KD.dpolicy_nb(s, sol._z, yg, act_b, act_g, data.P, data.C, *tail,
                             out_nb) == KD.DP_OK
        assert KD.dpolicy_numpy(s, sol._z, yg, act_b, act_g, data.P, data.C, *tail,
                                out_np) == KD.DP_OK
        np.testing.assert_allclose(out_nb, out_np, rtol=0, atol=1e-12 * max(
            1.0, np.abs(out_np).max()))


def test_numpy_path_gives_the_compiled_numbers(monkeypatch):
    """Without the compiled point kernel the scheme uses the twins (same result)."""
    import lqmpc.mpc.linear as L

    mpc, th, rng = CASES["paper"]()
    pts = _points(mpc, th, rng, 4)
    fast = [mpc.policy_sensitivity(s, th, solution=sol) for s, sol in pts]
    monkeypatch.setattr(L, "_dpolicy_point", None)
    monkeypatch.setattr(L, "_dpolicy", KD.dpolicy_numpy)
    for (s, sol), J in zip(pts, fast, strict=True):
        np.testing.assert_allclose(mpc.policy_sensitivity(s, th, solution=sol), J, rtol=0,
                                   atol=1e-12)


def test_singular_active_set_is_refused(monkeypatch):
    """A singular reduced KKT matrix raises, as the sparse LU's failure does."""
    import lqmpc.mpc.linear as L

    mpc, th, rng = CASES["paper"]()
    (s, sol), = _points(mpc, th, rng, 1)
    monkeypatch.setattr(L, "_dpolicy_point", lambda *a: KD.DP_SINGULAR)
    monkeypatch.setattr(L, "_dpolicy", lambda *a: KD.DP_SINGULAR)
    with pytest.raises(DifferentiationError, match="singular"):
        mpc.policy_sensitivity(s, th, solution=sol)


def test_a_dependent_active_set_is_singular_in_both_twins():
    """Two identical active rows (LICQ fails): both kernels report DP_SINGULAR."""
    n = 2
    P = np.eye(n)
    C = np.array([[1.0, 1.0], [1.0, 1.0]])
    s = np.zeros(1)
    z = np.zeros(n)
    yg = np.array([-1.0, -1.0])
    act_b = np.array([False, False])
    act_g = np.array([True, True])
    M = np.eye(2)
    args = (s, z, yg, act_b, act_g, P, C, np.zeros((2, 1)), np.eye(2, 2), np.zeros(2), M,
            np.zeros(0, np.int64), np.zeros(0, np.int64), 0, np.eye(2), np.zeros(2),
            np.zeros(2), np.eye(1), np.zeros(1), np.ones(3), np.ones(2))
    out = np.empty((1, 21))
    assert KD.dpolicy_numpy(*args, out) == KD.DP_SINGULAR
    if HAVE_NUMBA:
        assert KD.dpolicy_nb(*args, out) == KD.DP_SINGULAR


def test_other_forms_use_the_reference():
    """Prestabilised and sparse schemes keep the sparse-form computation."""
    mpc, th = paper_linear_mpc(prestabilize=True)
    sol = mpc.value(np.array([0.3, -0.2]), th)
    assert not mpc._condensed_sensitivity(sol)
    sparse, _ = paper_linear_mpc(form="sparse")
    sol2 = sparse.value(np.array([0.3, -0.2]), th)
    assert not sparse._condensed_sensitivity(sol2)
    np.testing.assert_allclose(sparse.policy_sensitivity(sol2.s, th, solution=sol2),
                               mpc.policy_sensitivity(sol.s, th, solution=sol), atol=1e-7)


def test_weakly_active_points_are_refused_or_one_sided_as_before():
    """A state on its stage-0 bound is weakly active: refused, and with allow_subgradient
    the one-sided derivative equals the reference's."""
    mpc, th, _ = CASES["paper"]()
    s = np.array([0.0, 0.3])  # x_lb[0] = 0: the stage-0 bound holds with equality
    sol = mpc.value(s, th)
    assert sol.success and sol.n_weakly_active
    with pytest.raises(DifferentiationError, match="weakly active"):
        mpc.policy_sensitivity(s, th, solution=sol)
    with pytest.raises(DifferentiationError, match="weakly active"):
        mpc._policy_sensitivity_reference(s, th, solution=sol)
    new = mpc.policy_sensitivity(s, th, solution=sol, allow_subgradient=True)
    ref = mpc._policy_sensitivity_reference(s, th, solution=sol, allow_subgradient=True)
    np.testing.assert_allclose(new, ref, rtol=0, atol=1e-10 * max(1.0, np.abs(ref).max()))
