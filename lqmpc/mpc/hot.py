r"""The thin hot path of ``value``/``action_value`` on the default structure.

On the scheme's default structure — the condensed QP without prestabilisation or general
terms, solved by DAQP (or by the opt-in ``solver="activeset"``,
:mod:`lqmpc.solvers.activeset_`, through the same two methods), with numba — a warm
``value``/``action_value`` call whose QP is set up in DAQP's workspace takes
:meth:`HotPath.first`: one compiled call for the QP vectors and the stage-0 step
(:func:`lqmpc.kernels.hot.hot_pre_nb`), DAQP's update and solve, one compiled call for every
number of the verification (:func:`lqmpc.kernels.hot.hot_post_nb`: the KKT check of
:func:`lqmpc.mpc.kkt.kkt_check`, on the nonzero entries of ``P`` and ``C``, and the
acceptance test of :func:`lqmpc.mpc.verify.accept`), judged with the same thresholds
(:func:`lqmpc.mpc.verify.judge`). It is the first attempt of
:meth:`lqmpc.mpc.pipeline.SolvePipeline._attempt`, computed by the same kernels in the same
order with the same calls to DAQP, so that **every number is the same bit for bit** (the
value, the primal and dual vectors, the status, the gradients; tested against the
step-by-step path on random states with active constraints and slacks).

A warm call with the θ of the last call is made whole by :meth:`HotBase.call` (from
:meth:`lqmpc.mpc.pipeline.SolvePipeline._solve`, shared with the general hot path): the
state's checks, the attempt (``HotPath._run``, the same as :meth:`HotPath.first`'s) and
the :class:`~lqmpc.mpc.solution.MPCSolution` of an accepted point built directly (the same
fields, values and types as :meth:`lqmpc.LinearMPC._make_solution`'s), without the
pipeline's layers; the acceptance test is :func:`passes` (the comparisons of
:func:`~lqmpc.mpc.verify.judge`; its reason only for a rejected point). A call it does not
take (a state that is not a finite float vector of the right shape, ``p`` on this
structure, a new θ, a backend without the QP) is declined before anything changes and goes
through the pipeline (which validates and raises as before); a rejected attempt continues in
the pipeline's fallbacks.

Whatever is not the common case goes the step-by-step way from where it stands: a cold or
first solve, a QP that DAQP must set up again (a new θ), an ill-conditioned QP, a state that
is not a finite float vector (validated there, with its error) and, after the solve, a
failed or non-finite DAQP solve or a point that is not exact to ``1e-11`` (the cold re-solve
and the refinement of :meth:`~lqmpc.mpc.pipeline.SolvePipeline._verified_point`) continue in
:meth:`~lqmpc.mpc.pipeline.SolvePipeline._finish` with the same objects; a point that is not
accepted continues in the fallbacks of
:meth:`~lqmpc.mpc.pipeline.SolvePipeline._solve_from`. The verification is the same test
(issue 14): a failed or inaccurate solve stays a status, never a number.

``mpc.__dict__["_hot"] = None`` switches the hot path off for one scheme (the step-by-step
path alone: the reference of the tests and of ``benchmarks/bench_hotpath.py``). The general
condensed structure (per-solve parameters ``p``) has its own, :mod:`lqmpc.mpc.hot_general`.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..kernels.hot import HAVE_NUMBA, hot_as_packed_nb, hot_post, hot_pre, pack
from ..kernels.hot_general import structure_ranges
from .kkt import backend_licq
from .pipeline import Attempt, finite_data, raised
from .qp import QPVectors
from .solution import _DEFAULTS, MPCSolution
from .verify import ACCEPT_FACTOR, SOFT_FACTOR, judge, no_action

__all__ = ["HotBase", "HotPath", "hot_path", "grad_args", "HOOKS", "passes"]

Array = NDArray[np.float64]

_F64 = np.dtype(np.float64)
_new = object.__new__

#: The KKT residual below which an active-set point is exact (no cold re-solve, no
#: refinement): :meth:`lqmpc.mpc.pipeline.SolvePipeline._verified_point`'s bound.
EXACT = 1e-11


#: The hooks of :class:`lqmpc.LinearMPC` the hot path computes inline (a subclass that
#: overrides one takes the step-by-step path).
HOOKS = ("_make_solution", "_qp_value", "_layout", "_models", "_shared_slacks", "_accept",
         "_finish", "_verify_data", "_check_theta", "_data")


def hot_path(mpc: Any, base: type) -> HotPath | None:
    """Return the scheme's :class:`HotPath`, or None where it does not apply (see the module).

    ``base``: the class whose :data:`HOOKS` the hot path inlines (``LinearMPC``).
    """
    from ..solvers.activeset_ import ActiveSetBackend
    from ..solvers.daqp_ import DaqpBackend
    from .condensed import CondensedBuilder

    b = mpc.builder
    if not all(getattr(type(mpc), h) is getattr(base, h) for h in HOOKS):
        return None
    if not (HAVE_NUMBA and type(b) is CondensedBuilder and b.prestab is None
            and mpc.general is None and mpc.solver in ("daqp", "activeset")):
        return None
    if type(mpc._backend("V")) not in (DaqpBackend, ActiveSetBackend):  # pragma: no cover
        return None
    return HotPath(mpc)


def grad_args(mpc: Any, data: Any, theta: Any) -> tuple:
    """Return the arguments of :func:`lqmpc.kernels.grad.grad_condensed` (cached per θ).

    ``((Phi, Gam, cvec, M, K), (rows' stages, states, n_σ), (H_l, h_l, f, H_Vf, h_Vf, γ^k,
    d_k), n_u, n_b, size of ∇θ)`` for :meth:`lqmpc.LinearMPC.grad_theta`.
    """
    b = mpc.builder
    ex = data.extra
    v = theta.values
    K = ex.get("K")
    args = ex["grad_args"] = (
        (ex["Phi"], ex["Gam"], ex["cvec"], ex["M"], mpc._no_gain if K is None else K),
        (b.row_stage, b.row_state, b.n_sigma),
        (v["H_l"], v["h_l"], v["f"], v["H_Vf"], v["h_Vf"], b.gpow, b.disc_f),
        b.n_u, b.n_bounded, int(mpc._field_offsets[1][-1]))
    return args


def passes(value: float, res: float, stat: float, gap: float, J: float, scale: float,
           dyn: float, inp: float, soft: float, tol: float) -> bool:
    """Whether a point passes the KKT bound and every test of :func:`lqmpc.mpc.verify.judge`.

    The same comparisons as ``res <= tol · ACCEPT_FACTOR and judge(...).ok`` (NaN fails
    each), without the verdict's object and its reason (which the caller asks ``judge``
    for when this is False).
    """
    thr = tol * ACCEPT_FACTOR
    big = scale + 1e-300
    return (res <= thr and math.isfinite(value) and math.isfinite(stat) and stat <= thr
            and dyn <= thr and inp <= thr and gap <= thr * big
            and soft <= SOFT_FACTOR * tol * big and abs(value - J) <= thr * big)


class HotBase:
    """What the hot paths share: the public call on the common case and its solution.

    A subclass sets ``builder``, ``nu``, ``solve`` (its backend's own solve), ``shape``,
    ``theta_ok``, ``key`` (its per-θ buffers' key in ``data.extra``) and ``_template``, and
    defines ``_ready`` (whether the per-scheme buffers exist), ``_run`` and ``solution``.
    """

    builder: Any
    nu: int
    solve: Any
    shape: tuple
    theta_ok: Any
    key: str
    _template: dict | None

    def call(self, mpc: Any, kind: str, s: Any, a: Array | None, theta: Any, warm: bool,
              p: Any = None) -> Any:
        """Make the whole public call on the common case: its :class:`~.solution.MPCSolution`.

        The common case is a finite float state of the right shape, the θ of the last call
        (already checked and assembled, its per-θ buffers packed, not ill-conditioned) and a
        backend that holds its QP (the conditions of the subclass's ``first``): the checks,
        the attempt and the solution of :meth:`lqmpc.mpc.pipeline.SolvePipeline._solve`
        without the layers between them. None where it is not the common case, before
        anything changes (the caller then takes the step-by-step way, which validates and
        raises as it always did); an attempt that is not accepted continues in the
        pipeline's fallbacks.
        """
        if (theta is not self.theta_ok or type(s) is not np.ndarray or s.dtype is not _F64
                or s.shape != self.shape):
            return None
        cache = mpc._cache
        data = cache.data
        if cache.theta is not theta or not self._ready(p):
            return None
        hit = data.extra.get(self.key)
        if hit is None or not math.isfinite(s.dot(s)):  # (an overflow: the step-by-step way)
            return None
        if a is not None and ((a < mpc.u_lb).any() or (a > mpc.u_ub).any()):
            return None
        backend = mpc._backends.get(kind)
        if backend is None or type(backend).solve is not self.solve \
                or not backend.ready(data, warm):
            return None
        s_arr = s.copy()
        out = self._run(mpc, kind, s_arr, a, theta, data, warm, backend, hit, p)
        if type(out) is not tuple:  # not accepted, or not exact: the pipeline from here
            return mpc._make_solution(kind, a, mpc._solve_from(
                kind, s_arr, a, theta, data, False, warm, p, out))
        return self.solution(mpc, kind, s_arr, a, theta, data, out, p)

    def make(self, mpc: Any, kind: str, s: Array, a: Array | None, theta: Any, data: Any,
             z: Array, y: Array, res: float, n_weak: int, licq: Any, value: float, iters: int,
             elapsed: float, recover: Any, mu_lb0: Array, mu_ub0: Array, p: Any) -> Any:
        """Return the accepted solution (the fields of ``LinearMPC._make_solution``)."""
        u0 = z[:self.nu].copy()
        K = data.extra.get("K")
        if K is not None:  # pragma: no cover - the hot paths' QPs are not prestabilised
            u0 -= K @ s
        sol = _new(MPCSolution)
        d = sol.__dict__
        d.update(self.template(mpc))
        d["kind"] = kind
        d["s"] = s
        d["a"] = a
        d["theta"] = theta
        d["value"] = value
        d["u0"] = u0
        d["iterations"] = iters
        d["solve_time"] = elapsed
        d["kkt_residual"] = float(res)
        d["n_weakly_active"] = n_weak
        d["licq"] = bool(licq)
        d["_pd"] = recover
        d["_z"] = z
        d["_y"] = y
        d["_aux"] = (data, mu_lb0, mu_ub0)
        d["p"] = p
        return sol

    def template(self, mpc: Any) -> dict:
        """Return the fields every accepted hot solution of the scheme shares (built once)."""
        t = self._template
        if t is None:
            t = self._template = dict(_DEFAULTS)
            t.update(status="optimal", success=True, message="", origin=mpc._origin(),
                     backend=mpc._backend_name(), form=self.builder.form)
        return t


class HotPath(HotBase):
    """The per-scheme constants of the hot path (see the module docstring)."""

    def __init__(self, mpc: Any) -> None:
        b = mpc.builder
        spec = mpc.spec
        self.builder = b
        self.nx, self.nu, self.n, self.nb = b.nx, b.nu, b.n, b.n_bounded
        self.mt = b.n_bounded + b.m
        self.cx0 = bool(spec.constrain_x0)
        c = np.ascontiguousarray
        self.w, self.w2 = c(spec.w, dtype=float), c(spec.w2, dtype=float)
        self.no_a = no_action(b.nu)
        self.K = b.zero_gain
        #: the backend is the compiled active-set solver: one call for the whole attempt
        self.fused = mpc.solver == "activeset"
        #: the backend's own solve, the one the hot path stands for
        self.solve = type(mpc._backend("V")).solve
        #: the packed per-scheme buffers ``(fs, os, si, d)`` (built with the first θ's)
        self.scheme: tuple | None = None
        #: the θ of the last :meth:`first` (checked by the pipeline): :meth:`HotBase.call` takes it
        self.theta_ok: Any = None
        self.shape = (b.nx,)
        self.key = "hot"
        self._template: dict | None = None

    def _ready(self, p: Any) -> bool:
        """No per-solve parameters (the step-by-step way refuses them) and the buffers exist."""
        return p is None and self.scheme is not None

    def per_theta(self, mpc: Any, data: Any, theta: Any) -> tuple:
        """Return the kernels' packed per-θ buffers ``(ft, ot, ti)`` (cached in ``data.extra``).

        ``ti``: the column ranges of the nonzero entries of ``P`` and ``C``
        (:func:`lqmpc.kernels.hot_general.structure_ranges`), which the KKT checks read.

        Also packs the per-scheme buffers the first time (:mod:`lqmpc.kernels.hot`).
        """
        ex = data.extra
        hit = ex.get("hot")
        if hit is None or self.scheme is None:
            lo, hi = self.builder.bounds_offsets(theta)
            layout, stages, (model, cost) = mpc._verify_data(self.builder, data, theta)
            if self.scheme is None:
                vmap, n_u, sig_k, sig_j, x_off = layout
                b = self.builder
                fs, os_ = pack([self.w, self.w2, self.K, *stages])
                si = np.concatenate([vmap.ravel(), sig_k, sig_j]).astype(np.int64)
                d = np.array([self.n, self.nx, self.nu, self.mt, b.m, b.N, n_u, x_off,
                              int(self.cx0), b.n_sigma], dtype=np.int64)
                self.scheme = (fs, os_, si, d)
            ft, ot = pack([data.q0, data.Qs, ex["LS_all"], ex["lo0"], ex["hi0"], [data.c0],
                           data.cs, ex["Css_half"], lo, hi, data.P, data.C, *model, *cost])
            ti = structure_ranges(data.P, data.C, self.builder.n_u)
            hit = ex["hot"] = (ft, ot, ti)
        return hit

    def solution(self, mpc: Any, kind: str, s: Array, a: Array | None, theta: Any, data: Any,
                 out: tuple, p: Any) -> Any:
        """Return the :class:`~lqmpc.mpc.solution.MPCSolution` of ``_run``'s numbers."""
        z, y, res, n_weak, licq, value, st, iters, elapsed = out[:9]
        builder = self.builder
        is_q = kind == "Q"

        def recover(z=z, y=y):  # LinearMPC._make_solution's
            pd = builder.recover(data, theta, s, z, y, is_q)
            pd.sigma[0] = st[0]
            pd.mu_lb[0] = st[1]
            pd.mu_ub[0] = st[2]
            return pd

        return self.make(mpc, kind, s, a, theta, data, z, y, res, n_weak, licq, value, iters,
                         elapsed, recover, st[1], st[2], p)

    def first(self, mpc: Any, kind: str, s: Array, a: Array | None, theta: Any, data: Any,
              warm: bool, p: Array | None = None):
        """Make the first attempt of a solve; None where the step-by-step path makes it.

        None is returned before anything changes (no backend call), so that the caller
        makes the same attempt the step-by-step way. ``p``: always None here (the default
        structure has no per-solve parameters; the general one has its own hot path,
        :mod:`lqmpc.mpc.hot_general`). ``theta`` has been checked: :meth:`HotBase.call`
        takes it from now on.
        """
        backend = mpc._backend(kind)
        if type(backend).solve is not self.solve or not backend.ready(data, warm):
            return None  # a replaced solve (a subclass, a test's fault injection) is obeyed
        hit = data.extra.get("hot")
        if hit is None or self.scheme is None:
            if "LS_all" not in data.extra or not finite_data(data):
                return None
            hit = self.per_theta(mpc, data, theta)
        self.theta_ok = theta
        out = self._run(mpc, kind, s, a, theta, data, warm, backend, hit)
        if type(out) is not tuple:
            return out
        z, y, res, n_weak, licq, value, st, iters, elapsed, vec, quad, cost0, weak0 = out
        raw = backend.result(z, y, 1, iters, elapsed, True, copy=False)
        vec = QPVectors(*vec, self.nb)
        return Attempt(s, theta, data, vec, raw, z, y, res, n_weak, quad, licq, True,
                       (st[0], st[1], st[2], cost0, weak0), self.builder, value, "", "optimal",
                       "", None)

    def _run(self, mpc: Any, kind: str, s: Array, a: Array | None, theta: Any, data: Any,
             warm: bool, backend: Any, hit: tuple, p: Any = None):
        """Make the attempt: an :class:`Attempt` not accepted (or not exact), or the numbers.

        The numbers of an accepted, exact point: ``(z, y, residual, n_weak, licq, value, st,
        iterations, seconds, (q, lo, hi, eq, const), quad, cost0, weak0)`` (``n_weak`` with
        stage 0's weakly active rows; ``st = [σ0; μlb0; μub0]``).
        """
        ft, ot, ti = hit
        fs, os_, si, d = self.scheme
        is_q = a is not None
        q = np.empty(self.n)
        lo = np.empty(self.mt)
        hi = np.empty(self.mt)
        st = np.empty((3, self.nx))
        aa = self.no_a if a is None else a
        eq = data.extra["eqQ" if is_q else "eqV"]
        tol = mpc.tol
        if self.fused:  # the active-set solver: vectors, solve and checks in one call
            z = np.zeros(self.n)
            y = np.zeros(self.mt)
            t0 = time.perf_counter()
            try:
                (const, cost0, weak0, code, iters, zfin, res, n_weak, quad, stat, gap, J,
                 scale, dyn, inp, soft) = hot_as_packed_nb(
                    s, aa, is_q, ft, ot, ti, fs, os_, si, d, eq, q, lo, hi, st, z, y, tol,
                    backend.cend, backend.fx, backend.pos, backend.max_iter, backend.n_repair,
                    backend.wf, backend.wo, backend.wi, backend.wio)
            except Exception as exc:  # noqa: BLE001 - pragma: no cover - a kernel that raises
                return self._stepwise(mpc, kind, s, a, theta, data, warm, backend, q, lo, hi,
                                      eq, st, 0.0, 0.0, 0, raised(exc))
            elapsed = time.perf_counter() - t0
            flag = backend.flag(code)
            if flag < 0 or not zfin or not res <= EXACT:
                raw = backend.result(z, y, flag, iters, elapsed, flag >= 0 and zfin,
                                     copy=False)
                return self._stepwise(mpc, kind, s, a, theta, data, warm, backend, q, lo, hi,
                                      eq, st, const, cost0, weak0, raw)
        else:
            const, cost0, weak0 = hot_pre(s, aa, is_q, ft, ot, fs, os_, si, d, q, lo, hi, st)
            try:
                x, lam, flag, iters, elapsed = backend.update_solve(q, lo, hi)
            except Exception as exc:  # noqa: BLE001 - a solver that raises has failed
                return self._stepwise(mpc, kind, s, a, theta, data, warm, backend, q, lo, hi,
                                      eq, st, const, cost0, weak0, raised(exc))
            if flag < 0:
                raw = backend.result(x, lam, flag, iters, elapsed, False)
                return self._stepwise(mpc, kind, s, a, theta, data, warm, backend, q, lo, hi,
                                      eq, st, const, cost0, weak0, raw)
            z = np.array(x, dtype=float)  # copies, as DaqpBackend.solve makes them
            y = np.array(lam, dtype=float)
            (zfin, res, n_weak, quad, stat, gap, J, scale, dyn, inp, soft) = hot_post(
                ft, ot, ti, fs, os_, si, d, q, lo, hi, eq, z, y, tol, s, st[0], aa)
            if not zfin or not res <= EXACT:  # the step-by-step path from here
                raw = backend.result(z, y, flag, iters, elapsed, zfin, copy=False)
                return self._stepwise(mpc, kind, s, a, theta, data, warm, backend, q, lo, hi,
                                      eq, st, const, cost0, weak0, raw)
        const = float(const)
        licq = True
        if n_weak:
            vec = QPVectors(q, lo, hi, eq, const, self.nb)
            licq = backend_licq(backend, data, vec, self.builder, z, tol)
        value = quad + const + cost0  # LinearMPC._qp_value
        iters = int(iters)
        if passes(value, res, stat, gap, J, scale, dyn, inp, soft, tol):
            return (z, y, res, n_weak + weak0, licq, value, st, iters, elapsed,
                    (q, lo, hi, eq, const), quad, float(cost0), int(weak0))
        thr = tol * ACCEPT_FACTOR
        reason = f"KKT residual {res:.2g} above {thr:.2g}"
        if res <= thr:
            reason = judge(value, stat, gap, (J, scale, dyn, inp, soft), tol).reason
        raw = backend.result(z, y, flag, iters, elapsed, True, copy=False)
        vec = QPVectors(q, lo, hi, eq, const, self.nb)
        st0 = (st[0], st[1], st[2], float(cost0), int(weak0))
        return Attempt(s, theta, data, vec, raw, z, y, res, n_weak + weak0, quad, licq,
                       False, st0, self.builder, value, "", "inaccurate", reason, None)

    def _stepwise(self, mpc: Any, kind: str, s: Array, a: Array | None, theta: Any, data: Any,
                  warm: bool, backend: Any, q: Array, lo: Array, hi: Array, eq: Array,
                  st: Array, const: float, cost0: float, weak0: int, raw: Any) -> Attempt:
        """Continue the attempt the step-by-step way after the solve ``raw`` (same objects)."""
        vec = QPVectors(q, lo, hi, eq, float(const), self.nb)
        st0 = (st[0], st[1], st[2], float(cost0), int(weak0))
        return mpc._finish(kind, "", self.builder, data, backend, s, a, theta, warm, vec, st0,
                           raw)
