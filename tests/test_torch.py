"""lqmpc.torch: the MPC layer's exact gradients against finite differences (gradcheck)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from lqmpc.examples import paper_linear_mpc  # noqa: E402
from lqmpc.torch import MPCLayer, Sensitivities  # noqa: E402

N_POINTS = 50


def _points(theta, n, seed=0):
    """Random (s, θ): states over the constrained region and beyond, θ near the paper's."""
    rng = np.random.default_rng(seed)
    s = rng.uniform([-0.3, -1.2], [1.2, 1.2], size=(n, 2))
    th = theta.flatten() + 0.05 * rng.standard_normal((n, theta.n_learnable))
    return s, th


@pytest.fixture(scope="module")
def scheme():
    return paper_linear_mpc()


def test_gradcheck_on_50_random_points(scheme):
    mpc, theta = scheme
    layer = MPCLayer(mpc, theta)
    s_all, th_all = _points(theta, N_POINTS)
    weak = 0
    for s_np, th_np in zip(s_all, th_all, strict=True):
        s = torch.tensor(s_np[None], dtype=torch.float64, requires_grad=True)
        th = torch.tensor(th_np, dtype=torch.float64, requires_grad=True)
        out = layer(s, th)
        assert bool(out.success.all()), out.status
        weak += int(out.n_weakly_active.sum())

        def f(s, th):
            o = layer(s, th)
            return o.u0, o.value

        # the solves are exact to ≈ 1e-12 (a re-solve after a perturbation moves u0 by about
        # that much), so central differences with eps = 1e-5 carry ≈ 1e-7 of noise
        assert torch.autograd.gradcheck(f, (s, th), eps=1e-5, atol=1e-5, rtol=1e-5)
    assert weak == 0  # random points are almost surely not on an active-set boundary


def test_theta_gradient_is_the_policy_sensitivity(scheme):
    mpc, theta = scheme
    layer = MPCLayer(mpc, theta)
    s_all, th_all = _points(theta, 8, seed=1)
    s = torch.tensor(s_all, requires_grad=True)
    th = torch.tensor(th_all, requires_grad=True)
    out = layer(s, th)
    for j in range(mpc.nu):
        g_th, g_s = torch.autograd.grad(out.u0[:, j].sum(), (th, s), retain_graph=True)
        for i in range(len(s_all)):
            J = mpc.policy_sensitivity(s_all[i], theta.unflatten(th_all[i]))
            np.testing.assert_allclose(g_th[i].numpy(), J[:, j], rtol=1e-9, atol=1e-12)
    # the value's θ-gradient is ∇θℒ (grad_vector)
    g_th = torch.autograd.grad(out.value.sum(), th)[0]
    for i in range(len(s_all)):
        sol = mpc.value(s_all[i], theta.unflatten(th_all[i]))
        np.testing.assert_allclose(g_th[i].numpy(), mpc.grad_vector(sol), rtol=1e-9,
                                   atol=1e-12)


def test_shared_theta_gradient_sums_the_rows(scheme):
    mpc, theta = scheme
    layer = MPCLayer(mpc, theta, learn_theta=True)
    s_all, _ = _points(theta, 6, seed=2)
    out = layer(torch.tensor(s_all))
    out.u0.sum().backward()
    expect = sum(mpc.policy_sensitivity(s, theta)[:, 0] for s in s_all)
    np.testing.assert_allclose(layer.theta_vector.grad.numpy(), expect, rtol=1e-9, atol=1e-12)


def test_batched_forward_equals_a_loop_over_value():
    """Same scheme state, same order of warm-started solves: the same numbers, bitwise."""
    mpc, theta = paper_linear_mpc()
    ref, _ = paper_linear_mpc()
    s_all, _ = _points(theta, 32, seed=3)
    out = MPCLayer(mpc, theta)(torch.tensor(s_all))
    for i, s in enumerate(s_all):
        sol = ref.value(s, theta)
        assert np.array_equal(out.u0[i].numpy(), sol.u0)
        assert out.value[i].item() == sol.value


def test_failed_rows_are_flagged_and_get_zero_gradient(scheme):
    mpc, theta = scheme
    layer = MPCLayer(mpc, theta)
    s_all, th_all = _points(theta, 3, seed=4)
    th_all[1, 0] = np.nan  # not a valid θ
    s = torch.tensor(s_all, requires_grad=True)
    th = torch.tensor(th_all, requires_grad=True)
    out = layer(s, th)
    assert out.success.tolist() == [True, False, True]
    assert out.status[1].startswith("invalid theta")
    assert torch.isnan(out.u0[1]).all() and torch.isnan(out.value[1])
    mask = out.success
    (out.u0[mask].sum() + out.value[mask].sum()).backward()
    assert torch.all(s.grad[1] == 0) and torch.all(th.grad[1] == 0)
    assert torch.all(torch.isfinite(s.grad)) and s.grad[0].abs().sum() > 0


def test_sparse_form_and_float32(scheme):
    _, theta = scheme
    mpc, theta = paper_linear_mpc(form="sparse")
    layer = MPCLayer(mpc, theta)
    s_all, th_all = _points(theta, 3, seed=5)
    s = torch.tensor(s_all, requires_grad=True)
    th = torch.tensor(th_all, requires_grad=True)

    def f(s, th):
        o = layer(s, th)
        return o.u0, o.value

    assert torch.autograd.gradcheck(f, (s, th), eps=1e-6, atol=1e-5, rtol=1e-4)
    out32 = layer(torch.tensor(s_all, dtype=torch.float32))
    assert out32.u0.dtype == torch.float32


def test_value_state_gradient_with_the_stage0_bound_active(scheme):
    """∂V/∂s includes the closed-form multipliers of the stage-0 bounds (x₁ < 0 here)."""
    mpc, theta = scheme
    sens = Sensitivities(mpc)
    s = np.array([-0.2, 0.3])
    sol = mpc.value(s, theta)
    assert sol.primal_dual.mu_lb[0, 0] > 0  # the bound x₁ ≥ 0 is violated at x₀ = s
    _, dVds = sens.value(sol)
    h = 1e-6
    fd = [(mpc.value(s + h * e, theta).value - mpc.value(s - h * e, theta).value) / (2 * h)
          for e in np.eye(2)]
    np.testing.assert_allclose(dVds, fd, rtol=1e-6, atol=1e-8)
