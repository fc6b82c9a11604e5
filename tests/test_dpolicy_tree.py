"""∇θπθ of the scenario tree from its condensed KKT system (lqmpc.kernels.dpolicy_tree).

References: the sparse tree QP's KKT system (the previous implementation, kept as
``TreeMPC._policy_sensitivity_reference``), central finite differences of the policy, and
the kernel's numpy twin.
"""

from __future__ import annotations

import numpy as np
import pytest

from lqmpc import DifferentiationError
from lqmpc.examples import paper_tree_mpc
from lqmpc.kernels import dpolicy_tree as KT
from lqmpc.kernels._numba import HAVE_NUMBA
from lqmpc.mpc.kkt import active_sets
from lqmpc.mpc.theta import THETA_FIELDS
from lqmpc.tree.theta import TREE_FIELDS

#: Every θ field of the tree learnable (the cost matrices, the model offsets, the logits).
FULL = (*THETA_FIELDS, *TREE_FIELDS)
#: States where some soft state constraint is active with a positive slack while u0 is free
#: (found once on these trees), and one interior state.
STATES = ([-0.249, 0.615], [1.274, -0.995], [-0.101, 0.467], [-0.139, 0.741], [1.261, -0.806],
          [0.3, -0.2])
#: (noise levels → N_s scenarios, probabilities, slack mode, robust horizon)
TREES = {
    "Ns1": ([0.0], [1.0], "per_scenario", 1),
    "Ns2-shared-Nr2": ([-0.1, 0.0], [0.7, 0.3], "shared", 2),
    "Ns3": ([-0.1, -0.05, 0.0], [0.5, 0.3, 0.2], "per_scenario", 1),
    "Ns3-Nr2": ([-0.1, -0.05, 0.0], [0.2, 0.3, 0.5], "per_scenario", 2),
}


def _tree(case, learnable=FULL):
    noise, W, slacks, nr = TREES[case]
    mpc, th = paper_tree_mpc(noise=noise, slacks=slacks, robust_horizon=nr,
                             learnable=learnable)
    assert mpc.form == "condensed"
    return mpc, th.replace(W=W)


def _points(mpc, th):
    """Differentiable Vθ points of STATES and how many have a positive slack."""
    out, with_slack = [], 0
    for s in STATES:
        sol = mpc.value(s, th)
        if sol.success and not sol.n_weakly_active and sol.licq:
            out.append((np.asarray(s, float), sol))
            sig = max(float(np.max(sc.sigma[1:])) for sc in sol.primal_dual.scenarios)
            free = np.all((sol.u0 > mpc.u_lb + 1e-6) & (sol.u0 < mpc.u_ub - 1e-6))
            with_slack += bool(sig > 1e-6 and free)
    return out, with_slack


def _fd_policy(mpc, s, th, h=1e-6):
    vec = th.flatten()
    rows = []
    for j in range(vec.size):
        e = vec.copy()
        e[j] += h
        up = mpc.value(s, th.unflatten(e), warm=False).u0
        e[j] -= 2 * h
        dn = mpc.value(s, th.unflatten(e), warm=False).u0
        rows.append((up - dn) / (2 * h))
    return np.array(rows)


@pytest.mark.parametrize("case", list(TREES))
def test_condensed_tree_sensitivity_matches_sparse_reference_and_differences(case):
    mpc, th = _tree(case)
    pts, with_slack = _points(mpc, th)
    assert len(pts) >= 3 and with_slack >= 2
    for s, sol in pts:
        assert mpc._condensed_sensitivity(sol)
        J = mpc.policy_sensitivity(s, th, solution=sol)
        assert J.shape == (th.n_learnable, mpc.nu)
        ref = mpc._policy_sensitivity_reference(s, th, solution=sol)
        scale = max(1.0, float(np.abs(ref).max()))
        np.testing.assert_allclose(J, ref, rtol=0, atol=1e-10 * scale)
        fd = _fd_policy(mpc, s, th)
        # the policy is affine in θ on a fixed active set along each coordinate only up to
        # O(h²) curvature; 1e-6 covers it and the rounding of (u(θ+h) − u(θ−h))/2h
        np.testing.assert_allclose(J, fd, rtol=0, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_sensitivity_follows_theta_and_learnable_sets():
    """The per-θ stacked maps follow θ (a new θ, a sub-learnable set) as the reference."""
    mpc, th = _tree("Ns3")
    sub = th.replace(learnable=["f", "logits", "db"])
    moved = th.replace(b=th.values["b"] + 0.01, logits=[0.1, -0.2, 0.3])
    for theta in (th, sub, moved, th):
        for s in STATES[2:4]:
            sol = mpc.value(s, theta)
            np.testing.assert_allclose(
                mpc.policy_sensitivity(s, theta, solution=sol),
                mpc._policy_sensitivity_reference(s, theta, solution=sol), rtol=0, atol=1e-10)
    assert mpc.policy_sensitivity(STATES[2], sub).shape == (sub.n_learnable, 1)


def test_weakly_active_points_are_refused_or_one_sided_as_before():
    """On the stage-0 bound the point is weakly active: refused (both paths), and with
    allow_subgradient the one-sided derivative equals the reference's."""
    for case in ("Ns1", "Ns3"):
        mpc, th = _tree(case)
        s = np.array([0.0, 0.3])  # x_lb[0] = 0 holds with equality at stage 0
        sol = mpc.value(s, th)
        assert sol.success and sol.n_weakly_active
        with pytest.raises(DifferentiationError, match="weakly active"):
            mpc.policy_sensitivity(s, th, solution=sol)
        with pytest.raises(DifferentiationError, match="weakly active"):
            mpc._policy_sensitivity_reference(s, th, solution=sol)
        new = mpc.policy_sensitivity(s, th, solution=sol, allow_subgradient=True)
        ref = mpc._policy_sensitivity_reference(s, th, solution=sol, allow_subgradient=True)
        assert np.abs(ref).max() > 1.0
        np.testing.assert_allclose(new, ref, rtol=0, atol=1e-10 * np.abs(ref).max())


def _kernel_args(mpc, sol):
    b = mpc.builder
    data = mpc._data(sol.theta)
    vec = b.vectors(data, sol.s, None)
    act_b, act_g, _ = active_sets(vec, data, b, sol._z, sol._y, mpc.tol)
    nom = b.nominal
    v = sol.theta.values
    tail = (*mpc._dpolicy_tree_maps(data), nom.row_stage, nom.row_state, nom.n_sigma,
            *(np.ascontiguousarray(v[k]) for k in ("H_l", "h_l", "f", "H_Vf", "h_Vf")),
            nom.gpow, nom.disc_f)
    return data, act_b, act_g, tail


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")
@pytest.mark.parametrize("case", ["Ns1", "Ns2-shared-Nr2", "Ns3"])
def test_compiled_kernel_agrees_with_its_numpy_twin(case):
    mpc, th = _tree(case)
    nth = KT.tree_theta_size(mpc.nx, mpc.nu, mpc.n_scenarios)[1]
    pts, _ = _points(mpc, th)
    for s, sol in pts:
        data, act_b, act_g, tail = _kernel_args(mpc, sol)
        yg = sol._y[mpc.builder.n_bounded:]
        out_nb = np.empty((mpc.nu, nth))
        out_np = np.empty((mpc.nu, nth))
        assert KT.dpolicy_tree_nb(s, sol._z, yg, act_b, act_g, data.P, data.C, *tail,
                                  out_nb) == KT.DP_OK
        assert KT.dpolicy_tree_numpy(s, sol._z, yg, act_b, act_g, data.P, data.C, *tail,
                                     out_np) == KT.DP_OK
        np.testing.assert_allclose(out_nb, out_np, rtol=0,
                                   atol=1e-12 * max(1.0, np.abs(out_np).max()))


def test_numpy_path_gives_the_compiled_numbers(monkeypatch):
    """Without the compiled point kernel the tree uses the twins (same result)."""
    import lqmpc.tree.scheme as TS

    mpc, th = _tree("Ns3")
    pts, _ = _points(mpc, th)
    fast = [mpc.policy_sensitivity(s, th, solution=sol) for s, sol in pts]
    monkeypatch.setattr(TS, "_dpolicy_tree_point", None)
    monkeypatch.setattr(TS, "_dpolicy_tree", KT.dpolicy_tree_numpy)
    for (s, sol), J in zip(pts, fast, strict=True):
        np.testing.assert_allclose(mpc.policy_sensitivity(s, th, solution=sol), J, rtol=0,
                                   atol=1e-12 * max(1.0, np.abs(J).max()))


def test_a_dependent_active_set_is_singular_in_both_twins():
    """Two identical active rows (LICQ fails): both kernels report DP_SINGULAR."""
    mpc, th = _tree("Ns2-shared-Nr2")
    s, sol = _points(mpc, th)[0][0]
    data, act_b, act_g, tail = _kernel_args(mpc, sol)
    C = data.C.copy()
    C[1] = C[0]  # a duplicated row, both active
    act_g = act_g.copy()
    act_g[:2] = True
    yg = sol._y[mpc.builder.n_bounded:]
    out = np.empty((mpc.nu, KT.tree_theta_size(mpc.nx, mpc.nu, mpc.n_scenarios)[1]))
    assert KT.dpolicy_tree_numpy(s, sol._z, yg, act_b, act_g, data.P, C, *tail,
                                 out) == KT.DP_SINGULAR
    if HAVE_NUMBA:
        assert KT.dpolicy_tree_nb(s, sol._z, yg, act_b, act_g, data.P, C, *tail,
                                  out) == KT.DP_SINGULAR


def test_singular_active_set_is_refused(monkeypatch):
    import lqmpc.tree.scheme as TS

    mpc, th = _tree("Ns3")
    s, sol = _points(mpc, th)[0][0]
    monkeypatch.setattr(TS, "_dpolicy_tree_point", lambda *a: KT.DP_SINGULAR)
    with pytest.raises(DifferentiationError, match="singular"):
        mpc.policy_sensitivity(s, th, solution=sol)


def test_sparse_form_keeps_the_sparse_path():
    """A sparse-form tree differentiates through the sparse KKT system; same numbers."""
    mpc, th = _tree("Ns3")
    sparse, _ = paper_tree_mpc(noise=TREES["Ns3"][0], learnable=FULL, form="sparse")
    s = np.asarray(STATES[2])
    sol = mpc.value(s, th)
    sol_sp = sparse.value(s, th)
    assert not sparse._condensed_sensitivity(sol_sp)
    np.testing.assert_allclose(sparse.policy_sensitivity(s, th, solution=sol_sp),
                               mpc.policy_sensitivity(s, th, solution=sol), rtol=0, atol=1e-7)
