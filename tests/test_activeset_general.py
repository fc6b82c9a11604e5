r"""``solver="activeset"`` on the general scheme (lqmpc.kernels.activeset_general) against DAQP.

Random general problems (the generator of :mod:`test_general_oracle`: nx 1–6, nu 1–3, N up
to 20; polytopic stage rows hard and soft, terminal rows and equalities, rate penalties and
bounds, per-stage and hard state bounds, references, a preview and ``u_{−1}`` through ``p``)
with the quadratic slack weights set to zero (the solver takes ℓ1-soft rows only), each
evaluated at a short sequence of states (warm starts) and one ``Qθ``: ``V``, ``Q``, ``u0`` and
the multipliers-based ``∇θV`` (:meth:`LinearMPC.grad_vector`) of ``solver="activeset"``
agree with ``solver="daqp"`` on the same scheme to ``1e-8`` (relative to ``1 + |V|``, to the
gradient's largest entry); both are exact points of their final working sets, so they agree
to rounding where the multipliers are unique (points without weakly active constraints
and with LICQ; elsewhere only V and u0 are compared). One problem in three is also solved by
cvxpy + Clarabel from the scheme's definition (:mod:`reference_general`, ``1e-7``).
Infeasible hard rows give a status (``infeasible``, from the DAQP fallback), never a
number; the compiled kernel's setup and mapping agree with their numpy twins.
"""

import numpy as np
import pytest
from reference_general import reference_general
from test_general_oracle import _theta, random_case

from lqmpc import LinearMPC, OptionError
from lqmpc.kernels._numba import HAVE_NUMBA

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="solver='activeset' needs numba")

N_PROBLEMS = 110


def _l1_case(rng, i):
    """A random general problem with ℓ1-soft rows only (no quadratic slack weight)."""
    kw, P, th, s, p = random_case(rng, i)
    for key in ("w2", "w2_c", "w2_cf"):
        if key in kw:
            kw[key] = np.zeros_like(kw[key])
    P["w2"] = P["w2_f"] = np.zeros(P["nx"])
    P["w2_c"], P["w2_cf"] = np.zeros_like(P["w2_c"]), np.zeros_like(P["w2_cf"])
    return kw, P, th, s, p


def _pair(P, kw, **extra):
    act = LinearMPC(P["nx"], P["nu"], P["N"], form="condensed", solver="activeset", **kw,
                    **extra)
    ref = LinearMPC(P["nx"], P["nu"], P["N"], form="condensed", solver="daqp", **kw)
    return act, ref


def _agree(a, b, mpc_a, mpc_b, stats):
    assert a.success == b.success, (a.status, b.status, a.message[:200])
    if not a.success:
        return
    tol = 1e-8 * (1 + abs(b.value))
    assert abs(a.value - b.value) <= tol
    assert np.abs(a.u0 - b.u0).max() <= 1e-8 * (1 + np.abs(b.u0).max())
    stats["own"] += a.backend == "activeset"
    stats["solves"] += 1
    stats["iters"] += a.iterations if a.backend == "activeset" else 0
    if a.n_weakly_active or b.n_weakly_active or not (a.licq and b.licq):
        stats["degenerate"] += 1
        return
    ga, gb = mpc_a.grad_vector(a), mpc_b.grad_vector(b)
    scale = max(1.0, float(np.abs(gb).max(initial=0.0)))
    assert np.abs(ga - gb).max(initial=0.0) <= 1e-8 * scale
    stats["grad"] += 1


def test_general_activeset_matches_daqp_and_clarabel():
    rng = np.random.default_rng(15)
    stats = dict.fromkeys(("own", "solves", "iters", "degenerate", "grad", "ref", "hard"), 0)
    for i in range(N_PROBLEMS):
        kw, P, th, s, p = _l1_case(rng, i)
        act, ref = _pair(P, kw)
        theta = _theta(act, th, rng)
        if i % 3 == 0:
            st, Vref, uref = reference_general(P, th, s, p)
            sol = act.value(s, theta, p=p)
            assert st == "optimal" and sol.success
            assert abs(sol.value - Vref) <= 1e-7 * (1 + abs(Vref))
            assert np.abs(sol.u0 - uref).max() <= 1e-7 * (1 + np.abs(uref).max())
            stats["ref"] += 1
        # a short sequence of nearby states and references: warm starts, repairs
        for k in range(4):
            sk = s + 0.05 * k * rng.standard_normal(P["nx"])
            pk = dict(p, x_ref=p["x_ref"] + 0.05 * k * rng.standard_normal(p["x_ref"].shape))
            a, b = act.value(sk, theta, p=pk), ref.value(sk, theta, p=pk)
            _agree(a, b, act, ref, stats)
            if a.success:
                R = act._sparse_reference().rows
                hard = ~R.soft & (np.abs(a.primal_dual.rows) > 1e-9)
                stats["hard"] += bool(np.any(hard))
        a0 = np.clip(a.u0 + 0.05 * rng.standard_normal(P["nu"]), P["u_lb"][0], P["u_ub"][0]) \
            if a.success else np.zeros(P["nu"])
        _agree(act.action_value(s, a0, theta, p=p), ref.action_value(s, a0, theta, p=p),
               act, ref, stats)
    print(stats)
    assert stats["solves"] >= 0.95 * 5 * N_PROBLEMS
    assert stats["own"] >= 0.9 * stats["solves"]  # the fallbacks are rare
    assert stats["grad"] >= 0.5 * stats["solves"]
    assert stats["hard"] >= 0.1 * stats["solves"]  # active hard rows are exercised


def test_the_default_of_a_general_condensed_scheme():
    """``solver="auto"``: the compiled solver where it takes the rows, DAQP elsewhere.

    The default picks ``"activeset"`` for a general condensed scheme with ℓ1-soft (hard,
    equality) rows only and no ``solver_options``, and agrees with ``solver="daqp"`` to
    ``1e-9`` (V, u0, ∇θV at non-degenerate points) on the oracle's problems; ℓ2 slack
    weights, given options, the sparse form and every box-only scheme keep DAQP.
    """
    rng = np.random.default_rng(4)
    n = n_grad = 0
    for i in range(24):
        kw, P, th, s, p = _l1_case(rng, i)
        auto = LinearMPC(P["nx"], P["nu"], P["N"], form="condensed", **kw)
        ref = LinearMPC(P["nx"], P["nu"], P["N"], form="condensed", solver="daqp", **kw)
        assert auto.solver == "activeset" and auto.solver_options == {}
        theta = _theta(auto, th, rng)
        for k in range(3):
            sk = s + 0.05 * k * rng.standard_normal(P["nx"])
            a, b = auto.value(sk, theta, p=p), ref.value(sk, theta, p=p)
            assert a.success == b.success
            if not a.success:
                continue
            n += 1
            assert abs(a.value - b.value) <= 1e-9 * (1 + abs(b.value))
            assert np.abs(a.u0 - b.u0).max() <= 1e-9 * (1 + np.abs(b.u0).max())
            if a.n_weakly_active or b.n_weakly_active or not (a.licq and b.licq):
                continue
            ga, gb = auto.grad_vector(a), ref.grad_vector(b)
            assert np.abs(ga - gb).max() <= 1e-9 * max(1.0, float(np.abs(gb).max()))
            n_grad += 1
    assert n >= 60 and n_grad >= 30
    kw = dict(u_lb=[-1.0], u_ub=[1.0], C=[[1.0, 0.0]], D=[[0.5]], e=[1.0])
    assert LinearMPC(2, 1, 5, **kw).solver == "activeset"
    assert LinearMPC(2, 1, 5, solver="daqp", **kw).solver == "daqp"
    assert LinearMPC(2, 1, 5, w2_c=[1.0], **kw).solver == "daqp"  # an ℓ2 row weight
    assert LinearMPC(2, 1, 5, solver_options={"iter_limit": 50}, **kw).solver == "daqp"
    assert LinearMPC(2, 1, 5, form="sparse", **kw).solver != "activeset"
    assert LinearMPC(2, 1, 5, u_lb=[-1.0], u_ub=[1.0]).solver == "daqp"  # box-only


def _chain():
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    return A, B


def test_terminal_equality_and_infeasible_hard_rows():
    A, B = _chain()
    kw = dict(u_lb=[-1.0], u_ub=[1.0], C_eq=np.eye(2), e_eq=np.zeros(2), R_du=0.1 * np.eye(1),
              du_lb=[-0.5], du_ub=[0.5])
    act = LinearMPC(2, 1, 8, solver="activeset", **kw)
    ref = LinearMPC(2, 1, 8, solver="daqp", **kw)
    th = act.default_theta(A=A, B=B)
    stats = dict.fromkeys(("own", "solves", "iters", "degenerate", "grad"), 0)
    for s in ([0.1, 0.0], [0.05, -0.1], [-0.08, 0.05]):
        a, b = act.value(np.array(s), th), ref.value(np.array(s), th)
        _agree(a, b, act, ref, stats)
        assert a.success and a.backend == "activeset"
        np.testing.assert_allclose(a.x[-1], 0.0, atol=1e-10)
    # the terminal equality out of reach of the bounded inputs: a status, not a number
    for mpc in (act, ref):
        sol = mpc.value(np.array([5.0, 0.0]), th)
        assert not sol.success and sol.status == "infeasible"
        assert not np.isfinite(sol.value)
    # contradictory hard rows (x₂ ≤ −0.5 and x₂ ≥ −0.4): a status
    C = np.array([[0.0, 1.0], [0.0, -1.0]])
    bad = LinearMPC(2, 1, 4, solver="activeset", C=C, D=np.zeros((2, 1)), e=[-0.5, 0.4],
                    R_du=0.1 * np.eye(1))
    sol = bad.value(np.zeros(2), bad.default_theta(A=A, B=B))
    assert not sol.success and sol.status == "infeasible"
    # a hard state box crossed by θ's offsets (lo > hi on one row): before any iteration
    hb = LinearMPC(2, 1, 4, solver="activeset", x_lb=[-1.0, -0.1], x_ub=[1.0, 0.1],
                   x_hard=[False, True], R_du=0.1 * np.eye(1))
    th = hb.default_theta(A=A, B=B, x_lb=np.array([0.0, 0.5]))
    sol = hb.value(np.zeros(2), th)
    assert not sol.success and sol.status == "infeasible"


def test_small_hard_weight_falls_back_to_daqp():
    A, B = _chain()
    kw = dict(u_lb=[-1.0], u_ub=[1.0], C_eq=np.eye(2), e_eq=np.zeros(2))
    act = LinearMPC(2, 1, 8, solver="activeset", solver_options={"hard_weight": 1.0}, **kw)
    ref = LinearMPC(2, 1, 8, **kw)
    th = act.default_theta(A=A, B=B, H_l=np.diag([100.0, 100.0, 1.0]))
    s = np.array([0.02, 0.0])
    a, b = act.value(s, th), ref.value(s, th)
    assert b.success and a.success and abs(a.value - b.value) <= 1e-8 * (1 + abs(b.value))
    # the penalty was too small for the QP's multipliers: a fallback (its Ruiz-scaled QP,
    # whose multipliers are smaller, or DAQP) solved it
    assert "solved in" in a.message
    plain = LinearMPC(2, 1, 8, solver="activeset", **kw).value(s, th)  # default hard_weight
    assert plain.backend == "activeset" and "solved in" not in plain.message
    assert abs(plain.value - b.value) <= 1e-8 * (1 + abs(b.value))


def test_refused_structures():
    A, B = _chain()
    with pytest.raises(OptionError, match="ℓ1-soft"):
        LinearMPC(2, 1, 4, solver="activeset", R_du=np.eye(1), x_lb=[-1, -1], x_ub=[1, 1],
                  w2=1.0)
    with pytest.raises(OptionError, match="activeset"):
        LinearMPC(2, 1, 4, solver="activeset", form="sparse", R_du=np.eye(1))
    with pytest.raises(OptionError, match="hard_weight"):
        LinearMPC(2, 1, 4, solver="activeset", R_du=np.eye(1),
                  solver_options={"hard_weight": 0.5})


def test_kernel_matches_numpy_twin():
    from lqmpc.kernels.activeset import as_workspace
    from lqmpc.kernels.activeset_general import gas_solve_nb, gas_solve_numpy

    rng = np.random.default_rng(3)
    n_cmp = 0
    for i in range(40):
        kw, P, th, s, p = _l1_case(rng, i)
        act, _ = _pair(P, kw)
        theta = _theta(act, th, rng)
        sol = act.value(s, theta, p=p)  # builds the backend and its data
        be = act._backend("V")
        data = act._data(theta)
        be._set_data(data)
        for k in range(3):
            sk = s + 0.1 * k * rng.standard_normal(P["nx"])
            vec = act.builder.vectors(data, sk, None, act._p(p))
            warm = k < 2 and be.pos is not None
            guess_fx = be.fx.copy() if warm and be.fx is not None else rng.integers(-1, 2, be.Nu)
            guess_pos = be.pos.copy() if warm else rng.integers(0, 3, be.n_rows)
            out = []
            for fn in (gas_solve_nb, gas_solve_numpy):
                fx = np.array(guess_fx, np.int64)
                pos = np.array(guess_pos, np.int64)
                z = np.full(be.Nu + be.ns, np.nan)
                y = np.full(vec.lo_all.size, np.nan)
                st, it = fn(be.P, be.C, be.cend, vec.q, vec.lo_all, vec.hi_all, be.Nu, be.ns,
                            *be.groups, fx, pos, be.max_iter, z, y, be.n_repair,
                            as_workspace(be.Nu, be.n_rows), 1e6)
                out.append((st, it, fx, pos, z, y))
            (s1, i1, f1, p1, z1, y1), (s2, i2, f2, p2, z2, y2) = out
            assert (s1, i1) == (s2, i2)
            np.testing.assert_array_equal(f1, f2)
            np.testing.assert_array_equal(p1, p2)
            if s1 == 0:
                np.testing.assert_allclose(z1, z2, rtol=0, atol=1e-13)
                np.testing.assert_allclose(y1, y2, rtol=0, atol=1e-12)
                n_cmp += 1
        assert sol.success
    assert n_cmp >= 60


def _jumps(n_problems, n_states, seed):
    """Large state and reference jumps (cold-ish warm starts), Qθ at random inputs."""
    rng = np.random.default_rng(seed)
    stats = dict.fromkeys(("own", "solves", "iters", "degenerate", "grad"), 0)
    for i in range(n_problems):
        kw, P, th, s, p = _l1_case(rng, i)
        act, ref = _pair(P, kw)
        theta = _theta(act, th, rng)
        for k in range(n_states):
            sk = s + rng.uniform(0, 1.5) * rng.standard_normal(P["nx"])
            pk = dict(p, x_ref=p["x_ref"] + 0.3 * rng.standard_normal(p["x_ref"].shape),
                      u_prev=p["u_prev"] + 0.3 * rng.standard_normal(P["nu"]))
            if k % 4 == 3:  # some of these are infeasible: both say so
                a0 = rng.uniform(-1.2, 1.2, P["nu"])
                _agree(act.action_value(sk, a0, theta, p=pk),
                       ref.action_value(sk, a0, theta, p=pk), act, ref, stats)
            else:
                _agree(act.value(sk, theta, p=pk), ref.value(sk, theta, p=pk), act, ref, stats)
    print(stats)
    assert stats["own"] >= 0.95 * stats["solves"]
    return stats


def test_general_activeset_jumps():
    _jumps(12, 8, 1)


@pytest.mark.slow
def test_general_activeset_jumps_many():
    _jumps(200, 15, 7)
