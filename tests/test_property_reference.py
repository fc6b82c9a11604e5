r"""No ``success=True`` that is wrong: random schemes against an independent Clarabel solve.

Property (issue 14): for random linear MPC schemes — states rescaled by ``diag(d)`` with
``d_j`` from 1e-6 to 1e6, horizons up to 100, unstable models — every solve that
:class:`lqmpc.LinearMPC` reports as successful has the value and first input of the optimum,
as an interior-point solve (cvxpy + Clarabel) of the scheme *written from its definition*
(the module docstring of :mod:`lqmpc.mpc.linear`, ``eq:param_nmpc:valuefunction``) says. The
reference never sees lqmpc's QP builders.

The reference solves the well-scaled *base* problem; lqmpc solves its image under the change
of state coordinates ``x' = D x`` (``A' = DAD⁻¹``, ``B' = DB``, costs and slack weights
transformed so that the problem is the same: its value and its inputs are invariant). So the
reference stays reliable while lqmpc sees the badly scaled data. Failures (``success=False``)
are allowed: the scheme must solve the problem exactly or say it could not (a failed status, or
an :class:`~lqmpc.exceptions.LqmpcError` such as a reduced Hessian that is not positive
definite in floating point).

Tolerances: a success is wrong when its value differs from the reference by more than 1e-3
of the sum of the absolute values of the cost terms at the reference optimum, or its ``u0``
by more than ``1e-3 (1 + |u0|)``. lqmpc promises 5e-4 (an active-set solver meets the soft
bounds to its primal tolerance, see :mod:`lqmpc.mpc.verify`), Clarabel about 1e-8: a 0.2 %
error is flagged.

``LQMPC_HYPOTHESIS_EXAMPLES`` sets the number of examples (default 200);
``LQMPC_HYPOTHESIS_STATS`` names a JSON file that receives the counts (examples, solves,
successes, failures, reference failures, wrong successes).
"""

from __future__ import annotations

import json
import os
import time
import warnings

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference_qp import reference

from lqmpc import LinearMPC, Theta
from lqmpc.exceptions import LqmpcError

EXAMPLES = int(os.environ.get("LQMPC_HYPOTHESIS_EXAMPLES", "200"))
STATS_PATH = os.environ.get("LQMPC_HYPOTHESIS_STATS")
STATS = {"examples": 0, "solves": 0, "successes": 0, "failures": 0, "raised": 0,
         "reference_failed": 0, "wrong_successes": 0, "fallback_successes": 0, "slowest_s": 0.0,
         "slowest_case": ""}
RTOL_VALUE = 1e-3
RTOL_U0 = 1e-3


# ---------------------------------------------------------------------- random problems
def base_problem(rng, nx, nu, N, rho):
    """A well-scaled random scheme (the definition's data) with spectral radius ``rho``.

    The stage and terminal costs are positive definite (eigenvalues ≥ 0.1), so that the
    optimum is bounded and the interior-point reference is reliable (with a singular state
    cost, free inputs and linear terms, values of −5e5 with 1e-3 reference errors occur).
    """
    nz = nx + nu
    M = rng.normal(size=(nx, nx))
    A = rho * M / max(np.abs(np.linalg.eigvals(M)).max(), 1e-9)
    G = rng.normal(size=(nz, nz))
    H_l = 0.3 * G @ G.T / nz  # positive definite costs: a bounded, well-posed optimum
    H_l[:nx, :nx] += rng.uniform(0.1, 1.0) * np.eye(nx)
    H_l[nx:, nx:] += rng.uniform(0.1, 1.0) * np.eye(nu)
    F = rng.normal(size=(nx, nx))
    H_Vf = 0.3 * F @ F.T + rng.uniform(0.1, 2.0) * np.eye(nx)
    L = rng.normal(size=(nx, nx))
    fin_x = rng.random(nx) < 0.6
    x_lb = np.where(fin_x & (rng.random(nx) < 0.8), -rng.uniform(0.2, 2.0, nx), -np.inf)
    x_ub = np.where(fin_x & (rng.random(nx) < 0.8), rng.uniform(0.2, 2.0, nx), np.inf)
    fin_u = rng.random(nu) < 0.7
    umax = rng.uniform(0.3, 3.0, nu)
    w = 10 ** rng.uniform(0.0, 2.5, nx)
    w2 = np.where(rng.random(nx) < 0.3, rng.uniform(0.1, 10.0, nx), 0.0)
    discount_f = bool(rng.random() < 0.5)
    # an undiscounted f against costs discounted by γ^k over a long horizon makes the
    # optimum huge (x ~ f / γ^k): ill-posed for the reference, so f is then zero
    use_f = rng.random() < 0.5 and (discount_f or N <= 12)
    return {
        "nx": nx, "nu": nu, "N": N, "gamma": float(rng.uniform(0.7, 1.0)),
        "A": A, "B": rng.normal(size=(nx, nu)),
        "b": 0.1 * rng.normal(size=nx) if rng.random() < 0.5 else np.zeros(nx),
        "u_lb": np.where(fin_u, -umax, -np.inf), "u_ub": np.where(fin_u, umax, np.inf),
        "x_lb": x_lb, "x_ub": x_ub,
        "dx_lb": 0.05 * rng.normal(size=nx), "dx_ub": 0.05 * rng.normal(size=nx),
        "w": w, "w_f": w * rng.uniform(0.5, 2.0), "w2": w2, "w2_f": w2.copy(),
        "constrain_x0": bool(rng.random() < 0.5), "constrain_stages": bool(rng.random() < 0.8),
        "constrain_terminal": bool(rng.random() < 0.5), "discount_f": discount_f,
        "discount_slack": bool(rng.random() < 0.7),
        "V0": float(rng.normal()), "H_lam": 0.1 * L @ L.T, "h_lam": 0.1 * rng.normal(size=nx),
        "c_lam": float(0.1 * rng.normal()), "H_l": H_l, "h_l": 0.1 * rng.normal(size=nz),
        "c_l": float(0.1 * rng.normal()),
        "f": 0.1 * rng.normal(size=nz) if use_f else np.zeros(nz),
        "H_Vf": H_Vf, "h_Vf": 0.1 * rng.normal(size=nx), "c_Vf": float(0.1 * rng.normal()),
    }


def scaled_scheme(P, d, form, solver="auto"):
    """lqmpc's scheme and θ for the base problem ``P`` in the states ``x' = diag(d) x``."""
    nx, nu = P["nx"], P["nu"]
    D, Di = np.diag(d), np.diag(1.0 / d)
    T = np.block([[Di, np.zeros((nx, nu))], [np.zeros((nu, nx)), np.eye(nu)]])  # z = T z'
    sym = lambda M: 0.5 * (M + M.T)  # noqa: E731
    mpc = LinearMPC(
        nx, nu, P["N"], gamma=P["gamma"], u_lb=P["u_lb"], u_ub=P["u_ub"],
        x_lb=d * P["x_lb"], x_ub=d * P["x_ub"], w=P["w"] / d, w_f=P["w_f"] / d,
        w2=P["w2"] / d**2, w2_f=P["w2_f"] / d**2, constrain_x0=P["constrain_x0"],
        constrain_stages=P["constrain_stages"], constrain_terminal=P["constrain_terminal"],
        discount_f=P["discount_f"], discount_slack=P["discount_slack"], form=form,
        solver=solver,
    )
    theta = Theta.create(
        nx, nu, A=D @ P["A"] @ Di, B=D @ P["B"], b=d * P["b"], H_l=sym(T.T @ P["H_l"] @ T),
        h_l=T.T @ P["h_l"], c_l=P["c_l"], f=T.T @ P["f"], H_Vf=sym(Di @ P["H_Vf"] @ Di),
        h_Vf=P["h_Vf"] / d, c_Vf=P["c_Vf"], V0=P["V0"], H_lam=sym(Di @ P["H_lam"] @ Di),
        h_lam=P["h_lam"] / d, c_lam=P["c_lam"], x_lb=d * P["dx_lb"], x_ub=d * P["dx_ub"],
    )
    return mpc, theta


@st.composite
def cases(draw):
    """A random base problem's sizes, its state scaling, the form, the solver and a seed."""
    nx = draw(st.integers(1, 3))
    nu = draw(st.integers(1, 2))
    N = draw(st.one_of(st.integers(1, 12), st.integers(13, 100)))
    rho = draw(st.floats(0.3, 1.35))
    logd = draw(st.lists(st.floats(-6.0, 6.0), min_size=nx, max_size=nx))
    form = draw(st.sampled_from(["auto", "condensed", "sparse"]))
    solver = draw(st.sampled_from(["auto", "auto", "auto", "osqp", "qpsolvers"]))
    seed = draw(st.integers(0, 2**32 - 1))
    return nx, nu, N, rho, np.array(logd), form, solver, seed


def _record(P, mpc, theta, s, a, d):
    STATS["solves"] += 1
    try:
        sol = (mpc.value(d * s, theta) if a is None else mpc.action_value(d * s, a, theta))
    except LqmpcError:  # e.g. a reduced Hessian not positive definite in floating point
        STATS["failures"] += 1
        STATS["raised"] += 1
        return
    if not sol.success:
        STATS["failures"] += 1
        return
    STATS["successes"] += 1
    if sol.message and "form" in sol.message:
        STATS["fallback_successes"] += 1
    status, value, u0, scale = reference(P, s, a)
    if status != "optimal":
        STATS["reference_failed"] += 1
        return
    bad_v = abs(sol.value - value) > RTOL_VALUE * scale
    bad_u = a is None and np.any(np.abs(sol.u0 - u0) > RTOL_U0 * (1.0 + np.abs(u0)))
    if bad_v or bad_u:
        STATS["wrong_successes"] += 1
    assert not bad_v, (f"wrong success: value {sol.value!r} vs reference {value!r} "
                       f"(scale {scale:.3g}); {sol.message}")
    assert not bad_u, f"wrong success: u0 {sol.u0} vs reference {u0}; {sol.message}"


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(cases())
def test_every_success_matches_an_independent_clarabel_solve(case):
    nx, nu, N, rho, logd, form, solver, seed = case
    rng = np.random.default_rng(seed)
    P = base_problem(rng, nx, nu, N, rho)
    d = 10.0**logd
    mpc, theta = scaled_scheme(P, d, form, solver)
    s = 0.7 * rng.normal(size=nx)
    lo = np.where(np.isfinite(P["u_lb"]), P["u_lb"], -2.0)
    hi = np.where(np.isfinite(P["u_ub"]), P["u_ub"], 2.0)
    a = rng.uniform(lo, hi)
    STATS["examples"] += 1
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ill-conditioned Hessians, solver notices
            _record(P, mpc, theta, s, None, d)
            _record(P, mpc, theta, s, a, d)
    finally:
        elapsed = time.perf_counter() - t0
        if elapsed > STATS["slowest_s"]:
            STATS["slowest_s"] = elapsed
            STATS["slowest_case"] = repr(case)
        if STATS_PATH:
            with open(STATS_PATH, "w") as fh:
                json.dump(STATS, fh)
