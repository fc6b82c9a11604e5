r"""The thin hot path of ``value``/``action_value`` on the general condensed structure.

The general scheme (:mod:`lqmpc.mpc.general`: stage rows, terminal sets, rates, references,
previews — per-solve parameters ``p``) in its condensed form
(:class:`~lqmpc.mpc.general_condensed.GeneralCondensedBuilder`), solved by DAQP (or by the
opt-in ``solver="activeset"``, through the same methods) with numba:
a warm ``value``/``action_value`` call whose QP is set up in the backend's workspace takes
:meth:`GeneralHotPath.first`, the counterpart of the default structure's
:meth:`lqmpc.mpc.hot.HotPath.first`: one compiled call for the QP vectors of a new ``p``
(and ``s``, ``a``; :func:`lqmpc.kernels.hot_general.gen_pre_nb`), the backend's
``update_solve``, one compiled call for every number of the verification
(:func:`lqmpc.kernels.hot_general.gen_post_nb`: the KKT check of
:func:`lqmpc.mpc.kkt.kkt_check` and the numbers of
:func:`lqmpc.mpc.general_diff.general_accept`), judged with the same thresholds
(:func:`lqmpc.mpc.general_diff.general_judge`). It is the first attempt of
:meth:`lqmpc.mpc.pipeline.SolvePipeline._attempt`, computed by the same operations and
kernels in the same order with the same calls to the backend, so that **every number is the
same bit for bit** (the value, the primal and dual vectors, the status, the gradients;
tested against the step-by-step path on random general problems).

With ``solver="activeset"`` (the default where that solver takes the scheme's rows) the
vectors, the solve and the checks are one compiled call
(:func:`lqmpc.kernels.hot_general.gen_as_packed_nb`: the same kernels in the same order).
Otherwise the backend is driven through its generic methods ``ready``, ``update_solve`` and
``result`` (those of :class:`~lqmpc.solvers.daqp_.DaqpBackend` and
:class:`~lqmpc.solvers.activeset_.ActiveSetBackend`), so that another backend with the same
protocol can be admitted by adding its name to :data:`SOLVERS`.

Whatever is not the common case goes the step-by-step way from where it stands, as on the
default structure: a cold or first solve, a QP the backend must set up again (a new θ), an
ill-conditioned QP, a state that is not a finite float vector (validated there) and, after
the solve, a failed or non-finite solve or a point that is not exact to ``1e-11`` (the
default hot path's bound) continue in :meth:`~lqmpc.mpc.pipeline.SolvePipeline._finish` with
the same objects; a point that is not accepted continues in the fallbacks of
:meth:`~lqmpc.mpc.pipeline.SolvePipeline._solve_from` (a failed or inaccurate solve stays a
status, never a number). ``mpc.__dict__["_hot"] = None`` switches it off for one scheme.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..kernels.hot import pack
from ..kernels.hot_general import (
    HAVE_NUMBA,
    gen_as_packed_nb,
    gen_post,
    gen_pre,
    structure_ranges,
)
from .general_condensed import GeneralCondensedBuilder
from .general_diff import ROUNDING_FLOOR, check_data, general_judge
from .hot import EXACT, HOOKS, HotBase, passes
from .kkt import backend_licq
from .pipeline import Attempt, finite_data, raised
from .qp import QPVectors
from .verify import ACCEPT_FACTOR, no_action

__all__ = ["GeneralHotPath", "general_hot_path", "SOLVERS"]

Array = NDArray[np.float64]

#: The solvers whose backends the general hot path drives (``ready``/``update_solve``/
#: ``result``, the protocol of :class:`~lqmpc.solvers.daqp_.DaqpBackend` and of
#: :class:`~lqmpc.solvers.activeset_.ActiveSetBackend`).
SOLVERS = ("daqp", "activeset")


def general_hot_path(mpc: Any, base: type) -> GeneralHotPath | None:
    """Return the general scheme's :class:`GeneralHotPath`, or None where it does not apply.

    ``base``: the class whose :data:`~lqmpc.mpc.hot.HOOKS` the hot path inlines
    (``LinearMPC``); a subclass that overrides one takes the step-by-step path.
    """
    if not all(getattr(type(mpc), h) is getattr(base, h) for h in HOOKS):
        return None
    if not (HAVE_NUMBA and type(mpc.builder) is GeneralCondensedBuilder
            and mpc.solver in SOLVERS):
        return None
    backend = mpc._backend("V")
    if not all(callable(getattr(backend, k, None)) for k in ("ready", "update_solve", "result")):
        return None  # pragma: no cover - the solvers of SOLVERS have them
    return GeneralHotPath(mpc)


class GeneralHotPath(HotBase):
    """The per-scheme constants of the general hot path (see the module docstring)."""

    def __init__(self, mpc: Any) -> None:
        b = mpc.builder
        sb = b.sb
        self.builder = b
        self.n, self.nu, self.nb = b.n, b.nu, b.n_bounded
        self.mt = b.n_bounded + b.m
        self.no_a = no_action(b.nu)
        self.zero_p = b._zero_p()
        #: the backend's own solve, the one the hot path stands for
        self.solve = type(mpc._backend("V")).solve
        #: the backend is the compiled active-set solver: one call for the whole attempt
        #: (:func:`lqmpc.kernels.hot_general.gen_as_packed_nb`) where it takes the QP
        self.fused = mpc.solver == "activeset"
        self.stage0 = b.stage0(None, None)  # no closed-form stage 0: zeros, read-only
        po = [sb.xi_off[k] - b.nx for k in ("d", "x_ref", "u_ref", "u_prev")]
        self.scheme = (*pack(list(sb.check_stages)),
                       np.array([b.n, b.nx, b.nu, b.m, b.N, b.n_xi, *po], dtype=np.int64))
        #: the θ of the last :meth:`first` (checked by the pipeline): ``call`` takes it
        self.theta_ok: Any = None
        self.shape = (b.nx,)
        self.key = "hot_general"
        self._template: dict | None = None

    def per_theta(self, data: Any, theta: Any) -> tuple:
        """Return the kernels' packed per-θ buffers ``(ft, ot, ti)`` (cached in ``data.extra``)."""
        ex = data.extra
        LSc, cols = ex["LS_cols"]
        model, cost = check_data(data, theta)
        ft, ot = pack([data.q0, data.Qs, LSc, ex["lo0"], ex["hi0"], [data.c0], data.cs,
                       data.Css, data.P, data.C, *model, *cost])
        ti = np.concatenate([np.asarray(cols, dtype=np.int64),
                             structure_ranges(data.P, data.C, self.builder.n_u)])
        hit = ex["hot_general"] = (ft, ot, ti)
        return hit

    def _ready(self, p: Any) -> bool:
        """Return True (the per-scheme buffers are built with the path; ``p`` is validated)."""
        return True

    def first(self, mpc: Any, kind: str, s: Array, a: Array | None, theta: Any, data: Any,
              warm: bool, p: Array | None = None):
        """Make the first attempt of a solve; None where the step-by-step path makes it.

        None is returned before anything changes (no backend call), so that the caller
        makes the same attempt the step-by-step way. ``theta`` has been checked:
        :meth:`~lqmpc.mpc.hot.HotBase.call` takes it from now on.
        """
        backend = mpc._backend(kind)
        if type(backend).solve is not self.solve or not backend.ready(data, warm):
            return None  # a replaced solve (a subclass, a test's fault injection) is obeyed
        hit = data.extra.get("hot_general")
        if hit is None:
            if "LS_cols" not in data.extra or not finite_data(data):
                return None
            hit = self.per_theta(data, theta)
        self.theta_ok = theta
        out = self._run(mpc, kind, s, a, theta, data, warm, backend, hit, p)
        if type(out) is not tuple:
            return out
        z, y, res, n_weak, licq, value, _st, iters, elapsed, vec, quad = out
        raw = backend.result(z, y, 1, iters, elapsed, True, copy=False)
        return Attempt(s, theta, data, vec, raw, z, y, res, n_weak, quad, licq, True,
                       self.stage0, self.builder, value, "", "optimal", "", p)

    def solution(self, mpc: Any, kind: str, s: Array, a: Array | None, theta: Any, data: Any,
                 out: tuple, p: Any) -> Any:
        """Return the :class:`~lqmpc.mpc.solution.MPCSolution` of ``_run``'s numbers."""
        z, y, res, n_weak, licq, value, _st, iters, elapsed = out[:9]
        builder = self.builder
        is_q = kind == "Q"

        def recover(z=z, y=y):  # LinearMPC._make_solution's
            return builder.recover(data, theta, s, z, y, is_q, p)

        st = self.stage0
        return self.make(mpc, kind, s, a, theta, data, z, y, res, n_weak, licq, value, iters,
                         elapsed, recover, st[1], st[2], p)

    def _run(self, mpc: Any, kind: str, s: Array, a: Array | None, theta: Any, data: Any,
             warm: bool, backend: Any, hit: tuple, p: Any = None):
        """Make the attempt: an :class:`Attempt` not accepted (or not exact), or the numbers.

        The numbers of an accepted, exact point: ``(z, y, residual, n_weak, licq, value,
        None, iterations, seconds, vectors, quad)`` (the box path's ``st`` slot is None: no
        closed-form stage 0 here).
        """
        ft, ot, ti = hit
        fs, os_, d = self.scheme
        is_q = a is not None
        pv = self.zero_p if p is None else p
        aa = self.no_a if a is None else np.ascontiguousarray(a, dtype=float)
        q = np.empty(self.n)
        lo = np.empty(self.mt)
        hi = np.empty(self.mt)
        eq = data.extra["eqQ" if is_q else "eqV"]
        tol = mpc.tol
        if self.fused and backend._takes:  # the vectors, the solve, the checks: one call
            z = np.zeros(self.n)
            y = np.zeros(self.mt)
            t0 = time.perf_counter()
            ia, ib, sig = backend.groups
            try:
                (const, code, iters, zfin, res, n_weak, quad, stat, gap, J, scale, dyn,
                 inp) = gen_as_packed_nb(
                    s, pv, aa, is_q, ft, ot, ti, fs, os_, d, q, lo, hi, eq, z, y, tol,
                    backend.P, backend.C, backend.cend, backend.Nu, backend.ns, ia, ib, sig,
                    backend.fx, backend.pos, backend.max_iter, backend.n_repair, backend.wf,
                    backend.wo, backend.wi, backend.wio, backend.hard_weight)
            except Exception as exc:  # noqa: BLE001 - pragma: no cover - a kernel that raises
                vec = QPVectors(q, lo, hi, eq, 0.0, self.nb)
                return self._stepwise(mpc, kind, s, a, theta, data, warm, backend, vec, p,
                                      raised(exc))
            elapsed = time.perf_counter() - t0
            const = float(const)
            vec = QPVectors(q, lo, hi, eq, const, self.nb)
            flag = backend.flag(code)
            iters = int(iters)
            if flag < 0:
                raw = backend.result(z, y, flag, iters, elapsed, False)
                return self._stepwise(mpc, kind, s, a, theta, data, warm, backend, vec, p, raw)
        else:
            const = float(gen_pre(s, pv, aa, is_q, ft, ot, ti, fs, os_, d, q, lo, hi))
            vec = QPVectors(q, lo, hi, eq, const, self.nb)
            try:
                x, lam, flag, iters, elapsed = backend.update_solve(q, lo, hi)
            except Exception as exc:  # noqa: BLE001 - a solver that raises has failed
                return self._stepwise(mpc, kind, s, a, theta, data, warm, backend, vec, p,
                                      raised(exc))
            if flag < 0:
                raw = backend.result(x, lam, flag, iters, elapsed, False)
                return self._stepwise(mpc, kind, s, a, theta, data, warm, backend, vec, p,
                                      raw)
            z = np.array(x, dtype=float)  # copies, as DaqpBackend.solve makes them
            y = np.array(lam, dtype=float)
            zfin, res, n_weak, quad, stat, gap, J, scale, dyn, inp = gen_post(
                ft, ot, ti, fs, os_, d, q, lo, hi, eq, z, y, tol, s, pv, aa)
        if not zfin or not res <= EXACT:  # the step-by-step path from here
            raw = backend.result(z, y, flag, iters, elapsed, zfin, copy=False)
            return self._stepwise(mpc, kind, s, a, theta, data, warm, backend, vec, p, raw)
        builder = self.builder
        licq = True
        if n_weak:
            licq = backend_licq(backend, data, vec, builder, z, tol)
        value = quad + const + self.stage0[3]  # LinearMPC._qp_value
        iters = int(iters)
        n_all = n_weak + self.stage0[4]
        if math.isfinite(J) and passes(
                value, res, stat, gap, J,
                max(scale, ROUNDING_FLOOR * (abs(const) + abs(value - const))), dyn, inp, 0.0,
                tol):  # general_judge's tests
            return z, y, res, n_all, licq, value, None, iters, elapsed, vec, quad
        thr = tol * ACCEPT_FACTOR
        reason = f"KKT residual {res:.2g} above {thr:.2g}"
        if res <= thr:
            reason = general_judge(value, stat, gap, (J, scale, dyn, inp), tol, const).reason
        raw = backend.result(z, y, flag, iters, elapsed, True, copy=False)
        return Attempt(s, theta, data, vec, raw, z, y, res, n_all, quad, licq, False,
                       self.stage0, builder, value, "", "inaccurate", reason, p)

    def _stepwise(self, mpc: Any, kind: str, s: Array, a: Array | None, theta: Any, data: Any,
                  warm: bool, backend: Any, vec: QPVectors, p: Array | None,
                  raw: Any) -> Attempt:
        """Continue the attempt the step-by-step way after the solve ``raw`` (same objects)."""
        return mpc._finish(kind, "", self.builder, data, backend, s, a, theta, warm, vec,
                           self.stage0, raw, None, p)
