"""One Vθ evaluation of a general scheme with a new reference vs the box-only scheme.

Issue 15's speed target: on a 4-state, 2-input, ``N = 10`` problem (the two-mass spring
chain in physical coordinates ``x = (p₁, v₁, p₂, v₂)``, ``dt = 0.1``) with 4 polytopic rows
(the coupling ``|p₂ − p₁| ≤ 0.3`` and ``|u₁ + u₂| ≤ 1.5``, hard) and an input-rate penalty, one
``mpc.value(s, θ, p=...)`` with a *new* reference each call should cost at most 1.5× the
box-only evaluation of the same problem (the default scheme: soft state boxes, hard input
boxes; condensed + DAQP) and at most 40 µs.

Both schemes take their hot path (a warm call whose QP the backend holds): the box-only one
:mod:`lqmpc.mpc.hot`, the general one :mod:`lqmpc.mpc.hot_general` — the vectors of the new
``p`` and ``s`` in one compiled call, the backend's update and solve, every number of the
verification in one compiled call (the same numbers, bit for bit, as the step-by-step path,
which ``mpc.__dict__["_hot"] = None`` restores). The general scheme's default backend
(``solver="auto"``) is the compiled active-set solver of
:mod:`lqmpc.kernels.activeset_general` (its rows are ℓ1-soft and hard); the box-only one's
is DAQP.

The general scheme is also timed with ``solver="activeset"`` named (the default's backend),
with its iterations per solve and the share of its solves that a fallback (DAQP, or its
Ruiz-scaled QP) had to take over, with ``solver="daqp"``, and the raw solver calls of the
two backends on the same QP vectors (DAQP's update + solve, the active-set solve:
``update_solve`` of the backends, warm).

Both schemes are evaluated side by side, interleaved on the same closed-loop state sequence
in one process (the machine is shared and noisy); medians per repeat, the best repeat is
reported, with the load average. Also timed: the general scheme with an unchanged ``p``
and the vector update alone (``builder.vectors``: what a new ``p`` costs).

Usage::

    python benchmarks/bench_general.py [--states 400] [--repeat 5] [--out benchmarks/results]

Writes ``bench_general.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import scipy.linalg as sla

from lqmpc import LinearMPC

N = 10
BOUND = np.array([1.0, 1.0, 1.0, 1.0])


def chain(k: float = 1.0, c: float = 0.1, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """The two-mass chain ``x = (p₁, v₁, p₂, v₂)``, ZOH-discretised."""
    Ac = np.array([[0, 1, 0, 0], [-2 * k, -c, k, 0], [0, 0, 0, 1], [k, 0, -k, -c]], float)
    Bc = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], float)
    M = np.zeros((6, 6))
    M[:4, :4], M[:4, 4:] = Ac, Bc
    E = sla.expm(M * dt)
    return E[:4, :4], E[:4, 4:]


def schemes():
    A, B = chain()
    common = dict(gamma=0.95, u_lb=[-1, -1], u_ub=[1, 1], x_lb=-BOUND, x_ub=BOUND, w=50.0)
    box = LinearMPC(4, 2, N, **common)
    C = np.array([[-1, 0, 1, 0], [1, 0, -1, 0], [0, 0, 0, 0], [0, 0, 0, 0]], float)
    D = np.array([[0, 0], [0, 0], [1, 1], [-1, -1]], float)
    e = np.array([0.3, 0.3, 1.5, 1.5])
    gen = LinearMPC(4, 2, N, C=C, D=D, e=e, R_du=0.1 * np.eye(2), **common)
    gen_as = LinearMPC(4, 2, N, C=C, D=D, e=e, R_du=0.1 * np.eye(2), solver="activeset",
                       **common)
    gen_daqp = LinearMPC(4, 2, N, C=C, D=D, e=e, R_du=0.1 * np.eye(2), solver="daqp",
                         **common)
    H = 2 * np.diag([1.0, 0.1, 1.0, 0.1, 0.1, 0.1])
    Hf = 10 * np.eye(4)
    th_box = box.default_theta(A=A, B=B, H_l=H, H_Vf=Hf)
    th_gen = gen.default_theta(A=A, B=B, H_l=H, H_Vf=Hf)
    return box, th_box, gen, th_gen, A, B, gen_as, gen_daqp


def reference(k: int) -> np.ndarray:
    """A time-varying reference for p₁ and p₂ over the horizon (stages k..k+N)."""
    t = 0.1 * (k + np.arange(N + 1))
    r = np.zeros((N + 1, 4))
    r[:, 0] = 0.5 * np.sin(0.5 * t)
    r[:, 2] = 0.5 * np.sin(0.5 * t) + 0.05
    return r


def closed_loop(n: int, seed: int):
    box, th_box, gen, th_gen, A, B, *_ = schemes()
    rng = np.random.default_rng(seed)
    s = np.array([0.3, 0.0, 0.2, 0.0])
    u = np.zeros(2)
    states, ps = [], []
    for k in range(n):
        p = {"x_ref": reference(k), "u_prev": u.copy()}
        states.append(s.copy())
        ps.append(p)
        sol = gen.value(s, th_gen, p=p)
        u = sol.u0 if sol.success else np.zeros(2)
        s = A @ s + B @ u + 0.01 * rng.standard_normal(4)
    return states, ps


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    states, ps = closed_loop(args.states, 0)
    box, th_box, gen, th_gen, _, _, gen_as, gen_daqp = schemes()
    pvecs = [gen._p(p) for p in ps]
    data = gen_daqp._data(th_gen)
    data_as = gen_as._data(th_gen)
    raw_d, raw_a = gen_daqp._backend("V"), gen_as._backend("V")
    best = None
    for _ in range(args.repeat):
        t_box, t_gen, t_same, t_vec, t_as, t_d, r_d, r_a = [], [], [], [], [], [], [], []
        fails = fails_as = fallback_as = iters_as = iters_raw = 0
        for s, p, pv in zip(states, ps, pvecs, strict=True):
            t_box.append(timed(lambda s=s: box.value(s, th_box)))
            t_gen.append(timed(lambda s=s, p=p: gen.value(s, th_gen, p=p)))
            t_as.append(timed(lambda s=s, p=p: gen_as.value(s, th_gen, p=p)))
            t_d.append(timed(lambda s=s, p=p: gen_daqp.value(s, th_gen, p=p)))
            t_same.append(timed(lambda s=s, p=p: gen.value(s, th_gen, p=p)))
            t_vec.append(timed(lambda s=s, pv=pv: gen.builder.vectors(data, s, None, pv)))
            fails += not gen.value(s, th_gen, p=p).success
            sol = gen_as.value(s, th_gen, p=p)
            fails_as += not sol.success
            own = sol.success and sol.backend == "activeset" and "solved in" not in sol.message
            fallback_as += not own
            iters_as += sol.iterations if own else 0
            # the raw solver calls on the same vectors (each backend warm from its last solve)
            vec = gen.builder.vectors(data, s, None, pv)
            if raw_d.ready(data, True):
                r_d.append(timed(lambda v=vec: raw_d.update_solve(v.q, v.lo_all, v.hi_all)))
            if raw_a.ready(data_as, True):
                t0 = time.perf_counter()
                out = raw_a.update_solve(vec.q, vec.lo_all, vec.hi_all)
                r_a.append(time.perf_counter() - t0)
                iters_raw += out[3]
        med = {k: 1e6 * float(np.median(v)) for k, v in
               (("box_us", t_box), ("general_new_p_us", t_gen), ("general_same_p_us", t_same),
                ("vectors_us", t_vec), ("general_activeset_us", t_as),
                ("general_daqp_us", t_d),
                ("raw_daqp_us", r_d or [np.nan]), ("raw_activeset_us", r_a or [np.nan]))}
        med["ratio"] = med["general_new_p_us"] / med["box_us"]
        med["ratio_activeset"] = med["general_activeset_us"] / med["box_us"]
        med["p90_general_us"] = 1e6 * float(np.percentile(t_gen, 90))
        med["failed"] = fails
        med["failed_activeset"] = fails_as
        med["fallback_share_activeset"] = fallback_as / len(states)
        med["iterations_activeset"] = iters_as / max(1, len(states) - fallback_as)
        med["iterations_raw_activeset"] = iters_raw / max(1, len(r_a))
        if best is None or med["general_new_p_us"] < best["general_new_p_us"]:
            best = med
    out = {"states": args.states, "repeat": args.repeat, "N": N, "nx": 4, "nu": 2,
           "rows": 4, "results": best, "loadavg": os.getloadavg(),
           "default_solver": gen.solver,
           "machine": platform.processor() or platform.machine(),
           "python": platform.python_version(),
           "targets": {"ratio": 1.5, "general_us": 40.0}}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_general.json").write_text(json.dumps(out, indent=2))
    r = best
    print(f"{'evaluation':44s} {'median µs':>10s}")
    print(f"{'box-only V (default scheme)':44s} {r['box_us']:10.1f}")
    print(f"{'general V, new ref. (default: ' + gen.solver + ')':44s} "
          f"{r['general_new_p_us']:10.1f}")
    print(f"{'general V, same p':44s} {r['general_same_p_us']:10.1f}")
    print(f"{'vector update of a new p alone':44s} {r['vectors_us']:10.1f}")
    print(f"{'general V, new reference, solver=activeset':44s} "
          f"{r['general_activeset_us']:10.1f}")
    print(f"{'general V, new reference, solver=daqp':44s} {r['general_daqp_us']:10.1f}")
    print(f"{'raw DAQP update + solve (general QP)':44s} {r['raw_daqp_us']:10.1f}")
    print(f"{'raw active-set solve (general QP)':44s} {r['raw_activeset_us']:10.1f}")
    print(f"activeset: {r['iterations_activeset']:.2f} iterations per solve "
          f"({r['iterations_raw_activeset']:.2f} in the raw calls), fallback share "
          f"{r['fallback_share_activeset']:.3f}, failed {r['failed_activeset']}; "
          f"ratio activeset/box = {r['ratio_activeset']:.2f}")
    print(f"ratio general/box = {r['ratio']:.2f} (target ≤ 1.5), failed solves {r['failed']}, "
          f"load {out['loadavg'][0]:.2f}")
    return out


if __name__ == "__main__":
    main()
