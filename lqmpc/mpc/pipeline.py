r"""How a scheme turns a solve into a verified solution: attempts, acceptance, fallbacks.

:class:`SolvePipeline` is the solve loop shared by :class:`lqmpc.LinearMPC` and
:class:`lqmpc.TreeMPC` (both inherit it). A call to ``value``/``action_value``

1. solves the scheme's own QP with its persistent, warm-started backend (once more from
   scratch if the warm solve is not accepted), makes the point exact
   (``SolvePipeline._verified_point``) and runs the acceptance test of
   :mod:`lqmpc.mpc.verify` on it;
2. if that point is not accepted — or before it, when the condensed Hessian is
   ill-conditioned (condition number above :data:`COND_SWITCH`, typically an unstable
   model over a long horizon) — solves the same problem in other forms, each from scratch
   with the registry's default backend for the form and verified by the same test: the
   Ruiz-equilibrated QP (:mod:`lqmpc.mpc.scaling`, scaled before the backend and unscaled
   after, with the scheme's own backend), the prestabilised condensed form (nominal scheme,
   when θ's model is stabilisable), the sparse form (when the stage and terminal costs are
   convex) and its equilibrated version; a sparse scheme tries the condensed forms, whose
   variables (the inputs) do not see a scaling of the states;
3. reports the first accepted point, or a failed solution (``success=False``, NaN value and
   input) that names every attempt's reason, and drops the warm starts of that problem kind
   (every backend's workspace), so that a failed or non-finite solve cannot mislead the next.
   When the condensed Hessian is not even positive definite in floating point (condition
   number ≥ 1e15) and no other form solves the problem, it raises
   :class:`~lqmpc.exceptions.ParameterError` instead, as for an indefinite one.

A problem whose default QP is well conditioned and accepted (the paper's example at every
step of its learning runs) takes step 1 only, with the same numbers as before the
acceptance test existed.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..core.validation import all_finite, as_vector
from ..exceptions import ParameterError
from ..solvers import RawResult, make_backend, resolve_solver
from .general_diff import general_accept
from .kkt import backend_licq, interior_weak, kkt_check, refine
from .scaling import ruiz, scale_data, scale_vectors, unscale
from .verify import ACCEPT_FACTOR, accept, stage_data, theta_data

__all__ = ["SolvePipeline", "COND_SWITCH", "Attempt", "raised"]

Array = NDArray[np.float64]

#: Condition number of the condensed Hessian above which the condensed QP is solved last,
#: after the better-conditioned forms (prestabilised, sparse). The paper's example stays
#: below 20 over its learning runs; at 1e8 the condensing has lost half of the digits.
COND_SWITCH = 1e8

_F64 = np.dtype(np.float64)

#: Backend statuses whose point is worth verifying (the others are failed attempts).
_VERIFIABLE = ("optimal", "inaccurate", "max_iter")


class Attempt(NamedTuple):
    """One solve of the problem in one form, verified (see the module docstring).

    ``z`` is None when the backend returned no point worth verifying (``status`` says why).
    """

    s: Array
    theta: Any
    data: Any
    vec: Any
    raw: Any
    z: Array | None
    y: Array | None
    res: float
    n_weak: int
    quad: float
    licq: bool
    success: bool
    stage0: tuple
    builder: Any
    value: float
    label: str
    status: str
    reason: str
    p: Any = None


def same_fields(a: Any, b: Any, fields: tuple[str, ...]) -> bool:
    """Whether θ ``a`` and ``b`` hold the same numbers in ``fields`` (identity first)."""
    return a is b or (a is not None and all(
        x is y or np.array_equal(x, y)
        for x, y in ((a.values[k], b.values[k]) for k in fields)))


class SolvePipeline:
    """The solve loop of the linear schemes (see the module docstring).

    The host class provides ``builder``, ``form``, ``solver``, ``solver_options``, ``tol``,
    ``refine``, ``spec``, ``nu``, ``u_lb``, ``u_ub``, ``_data``, ``_backend``, ``_backends``,
    ``_failed`` and the hooks ``_layout``, ``_models``, ``_shared_slacks``, ``_qp_value``,
    ``_fallback_labels``, ``_fallback_builder`` and ``_make_solution``.
    """

    # ------------------------------------------------------------------ the loop
    def _solve(self, kind: str, s: Array, a: Array | None, theta: Any, warm: bool,
               p: Array | None = None):
        hot = self.__dict__.get("_hot")
        if hot:  # the common case in one method (:meth:`lqmpc.mpc.hot.HotPath.call`)
            sol = hot.call(self, kind, s, a, theta, warm, p)
            if sol is not None:
                return sol
        core = self._solve_core(kind, s, a, theta, warm, p)
        if not isinstance(core, Attempt):
            return core  # refused before any solve (a outside the input bounds)
        return self._make_solution(kind, a, core)

    def _solve_core(self, kind: str, s: Any, a: Array | None, theta: Any, warm: bool,
                    p: Array | None = None):
        """Validate, solve, verify and fall back; an accepted or failed :class:`Attempt`.

        Returns a failed solution instead when ``a`` lies outside the hard input bounds.
        ``p``: the per-solve parameter vector of a general scheme (None: zero).
        """
        if (type(s) is np.ndarray and s.dtype is _F64 and s.shape == (self.nx,)
                and all_finite(s)):
            s_arr = s.copy()  # fast path: already a finite float vector
        else:
            s_arr = as_vector(s, "s", self.nx, context=f"(nx={self.nx})")
        theta = self._check_theta(theta)
        data = self._data(theta)
        if a is not None and ((a < self.u_lb).any() or (a > self.u_ub).any()):
            return self._failed(kind, s_arr, a, theta, "infeasible",
                                "a lies outside the hard input bounds [u_lb, u_ub]")
        ill = self._ill_conditioned(data)
        first = None
        if not ill:
            hot = self.__dict__.get("_hot", False)
            if hot is False:
                hot = self.__dict__["_hot"] = self._hot_path()
            if hot is not None:
                first = hot.first(self, kind, s_arr, a, theta, data, warm, p)
        return self._solve_from(kind, s_arr, a, theta, data, ill, warm, p, first)

    def _hot_path(self) -> Any:
        """Return the scheme's hot path (:mod:`lqmpc.mpc.hot`); None: the default, none."""
        return None

    def _solve_from(self, kind: str, s_arr: Array, a: Array | None, theta: Any, data: Any,
                    ill: bool, warm: bool, p: Array | None = None,
                    first: Attempt | None = None):
        """:meth:`_solve_core` after the validation; ``first``: the first attempt, if made.

        The hot path (:mod:`lqmpc.mpc.hot`) makes the first attempt of a well-conditioned QP
        itself and continues here when it is not accepted.
        """
        tried: list[Attempt] = []
        if not ill:
            att = first if first is not None else self._attempt(
                kind, "", self.builder, data, self._backend(kind), s_arr, a, theta, warm, p=p)
            if att.success:
                return att
            tried.append(att)
            if warm and not getattr(self._backend(kind), "stateless", False):
                # a warm start can mislead a solver; retry once from scratch
                att = self._attempt(kind, "", self.builder, data, self._backend(kind), s_arr,
                                    a, theta, False, p=p)
                if att.success:
                    return att
            self._drop_warm(kind)
        for label in self._fallback_labels(ill):
            alt = self._fallback(label, theta)
            if alt is None:
                continue
            builder, adata, scaling, backend = alt(kind)
            att = self._attempt(kind, label, builder, adata, backend, s_arr, a, theta, False,
                                scaling, p=p)
            if att.success:
                return att
            self._backends.pop((label, kind), None)  # no workspace survives a failure
            tried.append(att)
        if ill:  # the ill-conditioned condensed QP itself, last
            att = self._attempt(kind, "", self.builder, data, self._backend(kind), s_arr, a,
                                theta, False, p=p)
            if att.success:
                return att
            tried.insert(0, att)
        self._drop_warm(kind)
        not_pd = data.extra.get("not_pd")
        if not_pd:  # as before the fallbacks existed: a θ the condensed form cannot take
            raise ParameterError(not_pd)
        first = tried[0]
        if getattr(self, "general", None) is not None and first.status != "infeasible" \
                and any(t.status == "infeasible" for t in tried):
            first = first._replace(status="infeasible")  # a backend proved it infeasible
        reasons = "; ".join(f"{t.label or self.form}: {t.reason}" for t in tried if t.reason)
        if ill:
            reasons = (f"the condensed Hessian is ill-conditioned "
                       f"(≈{data.extra['cond']:.1e}); {reasons}")
        return first._replace(success=False, reason=reasons)

    def _attempt(self, kind: str, label: str, builder: Any, data: Any, backend: Any,
                 s: Array, a: Array | None, theta: Any, warm: bool,
                 scaling: tuple | None = None, p: Array | None = None) -> Attempt:
        """Solve the QP ``data`` of ``builder`` with ``backend``, make it exact and verify it.

        ``scaling``: ``(Scaling, scaled data)``; the backend and the repair then work on the
        scaled QP, and the point is unscaled before the verification on ``data``.
        """
        vec = builder.vectors(data, s, a) if p is None else builder.vectors(data, s, a, p)
        st0 = builder.stage0(theta, s)
        sdata, svec = data, vec
        if scaling is not None:
            S, sdata = scaling
            svec = scale_vectors(vec, S)
        if not (finite_data(sdata) and (not label or (
                np.isfinite(svec.q).all() and _in_range(svec.lo_all)
                and _in_range(svec.hi_all)))):
            raw = RawResult(np.zeros(0), np.zeros(0), "failed", 0, 0.0,
                            "the QP data are not finite or out of range (θ or s too large)")
        else:
            try:
                raw = backend.solve(sdata, svec, warm)
            except Exception as exc:  # noqa: BLE001 - a solver that raises has failed
                raw = raised(exc)
        return self._finish(kind, label, builder, data, backend, s, a, theta, warm, vec, st0,
                            raw, scaling, p)

    def _finish(self, kind: str, label: str, builder: Any, data: Any, backend: Any, s: Array,
                a: Array | None, theta: Any, warm: bool, vec: Any, st0: tuple, raw: Any,
                scaling: tuple | None = None, p: Array | None = None) -> Attempt:
        """:meth:`_attempt` after the backend's solve ``raw`` of the vectors ``vec``."""
        sdata, svec = data, vec
        if scaling is not None:
            S, sdata = scaling
            svec = scale_vectors(vec, S)
        if raw.status not in _VERIFIABLE:
            return Attempt(s, theta, data, vec, raw, None, None, float("inf"), 0, float("nan"),
                           False, False, st0, builder, float("nan"), label, raw.status,
                           f"the backend returned {raw.status!r} ({raw.message})", p)
        try:
            raw, z, y, chk = self._verified_point(sdata, svec, backend, raw, warm, builder)
        except Exception as exc:  # noqa: BLE001 - a solver that raises has failed
            raw = RawResult(np.zeros(0), np.zeros(0), "failed", raw.iterations, raw.solve_time,
                            f"the backend raised {type(exc).__name__}: {exc}")
            return Attempt(s, theta, data, vec, raw, None, None, float("inf"), 0, float("nan"),
                           False, False, st0, builder, float("nan"), label, "failed",
                           raw.message, p)
        interior = not raw.exact and z is raw.z  # an interior point kept as it is
        if scaling is not None:
            z, y = unscale(z, y, S, svec.nb)
            chk = kkt_check(data, vec, builder, z, y, self.tol)
        if interior:
            # its degenerate rows (a kink of Vθ) are read from complementarity, not from the
            # bound test of an active-set point
            chk = (chk[0], max(chk[1], interior_weak(data, vec, builder, z, y)), chk[2])
        res, n_weak, quad = chk
        licq = True
        if n_weak:
            licq = backend_licq(backend, data, vec, builder, z, self.tol)
        value = self._qp_value(data, vec, quad, st0[3])
        success = res <= self.tol * ACCEPT_FACTOR
        reason = "" if success else f"KKT residual {res:.2g} above {self.tol * ACCEPT_FACTOR:.2g}"
        if success:
            if getattr(builder, "general", False):
                verdict = general_accept(builder, data, vec, z, y, value, theta, s, a, p,
                                         self.tol)
            else:
                verdict = self._accept(builder, data, vec, z, y, value, theta, s, a, st0[0])
            success = verdict.ok
            reason = verdict.reason
        return Attempt(s, theta, data, vec, raw, z, y, res, n_weak + st0[4], quad, licq,
                       success, st0, builder, value, label,
                       "optimal" if success else "inaccurate", reason, p)

    def _accept(self, builder, data, vec, z, y, value, theta, s, a, sigma0):
        """Run the acceptance test of :mod:`lqmpc.mpc.verify` on the point ``z, y``."""
        layout, stages, per_theta = self._verify_data(builder, data, theta)
        K = data.extra.get("K")
        return accept(data, vec, z, y, value, layout, builder.zero_gain if K is None else K,
                      sigma0, per_theta, stages, s, a, self.tol, self._shared_slacks())

    def _verify_data(self, builder: Any, data: Any, theta: Any) -> tuple:
        """``(layout, stages, per_theta)`` of the acceptance test (each built once, cached)."""
        layout = builder.__dict__.get("_verify_layout")
        if layout is None:
            layout = builder.__dict__["_verify_layout"] = builder.verify_layout()
        stages = self.__dict__.get("_stage_data")
        if stages is None:
            stages = self.__dict__["_stage_data"] = stage_data(self._layout())
        per_theta = data.extra.get("verify")
        if per_theta is None:
            per_theta = data.extra["verify"] = theta_data(self._layout(), theta,
                                                          self._models(theta, data))
        return layout, stages, per_theta

    def _ill_conditioned(self, data: Any) -> bool:
        """Whether the condensed Hessian's condition number is above :data:`COND_SWITCH`."""
        return self.builder.form == "condensed" and not data.extra.get("cond", 0.0) <= COND_SWITCH

    def _drop_warm(self, kind: str) -> None:
        """Forget every workspace (warm start) of problem ``kind`` after a failed solve."""
        for key in [k for k in self._backends if k == kind or (isinstance(k, tuple)
                                                               and k[1] == kind)]:
            del self._backends[key]

    # ------------------------------------------------------------------ fallbacks
    def _fallback(self, label: str, theta: Any):
        """``kind -> (builder, data, scaling, backend)`` for fallback ``label``, or None.

        None when the form does not apply to θ (the sparse form needs convex costs, the
        prestabilised one a stabilisable model and a positive definite reduced Hessian).
        """
        base, _, scaled = label.partition("+")
        if base == "ruiz":
            builder, data = self.builder, self._data(theta)
        else:
            got = self._fallback_data(base, theta)
            if got is None:
                return None
            builder, data = got
        scaling = None
        if scaled or base == "ruiz":
            scaling = data.extra.get("ruiz")
            if scaling is None:
                S = ruiz(data, builder.n_bounded)
                scaling = data.extra["ruiz"] = (S, scale_data(data, S))
        if base == "ruiz":  # the scheme's own QP, equilibrated: its own solver
            solver, options = self.solver, self.solver_options
        else:  # another form: the registry's default for it (the options only if the same)
            solver = resolve_solver("auto", builder.form)
            options = self.solver_options if solver == self.solver else {}

        def make(kind: str):
            key = (label, kind)
            backend = self._backends.get(key)
            if backend is None:
                backend = make_backend(solver, builder, options, kind == "Q")
                self._backends[key] = backend
            return builder, data, scaling, backend

        return make

    def _fallback_data(self, base: str, theta: Any):
        """``(builder, data)`` of fallback form ``base`` for θ (cached per θ), or None."""
        cache = self.__dict__.setdefault("_alt_cache", {})
        hit = cache.get(base)
        if hit is not None and same_fields(hit[0], theta, self._theta_fields):
            return hit[1]
        builder = self._fallback_builder(base)
        out = None
        if builder is not None:
            try:
                if base == "sparse" and not _convex(theta):
                    raise ParameterError("indefinite costs")
                data = builder.assemble(theta)
                if builder.form == "condensed":
                    L = np.linalg.cholesky(data.extra["Puu"])
                    d = np.abs(np.diag(L))
                    data.extra["cond"] = float((d.max() / d.min()) ** 2)
                out = (builder, data)
            except (ParameterError, np.linalg.LinAlgError, ValueError):
                out = None
        cache[base] = (theta, out)
        return out

    def _verified_point(self, data, vec, backend, raw, warm: bool, builder=None):
        """Make the backend's point an exact KKT point: ``(raw, z, y, (residual, n_weak, quad))``.

        Exact active-set points are checked; others (or a failed check) are re-solved on
        their repaired active set; OSQP then falls back to a tight re-solve and finally to
        an exact active-set solve of the same QP. ``builder``: the QP's (default the
        scheme's).
        """
        builder = self.builder if builder is None else builder
        z, y = raw.z, raw.y
        chk = kkt_check(data, vec, builder, z, y, self.tol)
        # an active-set backend's point is exact unless its check says otherwise; other
        # backends' iterates are only close to the active-set point, so always refine —
        # except an interior point whose residual is at rounding (``final_below``: Riccati)
        exact = raw.exact or chk[0] <= getattr(backend, "final_below", -1.0)
        if exact and chk[0] > 1e-11 and warm:
            # an active-set solve that is not exact was misled by its warm start (DAQP's
            # proximal iterations after a θ update): a cold solve is cheaper than a repair
            cold = backend.solve(data, vec, False)
            if cold.status == "optimal":
                chk_cold = kkt_check(data, vec, builder, cold.z, cold.y, self.tol)
                if chk_cold[0] < chk[0]:
                    raw, z, y, chk = cold, cold.z, cold.y, chk_cold
        if self.refine and (chk[0] > 1e-11 or not exact):
            # not exact: re-solve the KKT system on the identified (repaired) active set
            refined = refine(data, vec, builder, z, y, self.tol)
            if refined is not None:
                chk_r = kkt_check(data, vec, builder, *refined, self.tol)
                # an interior point accurate to rounding (the Riccati backend) is kept when
                # the active set read from it (degenerate, weakly active rows) is wrong: the
                # refined point's residual is above the tolerance and the interior point's
                if not (getattr(backend, "keep_if_better", False)
                        and chk_r[0] > max(chk[0], self.tol)):
                    (z, y), chk = refined, chk_r
            if chk[0] > self.tol and hasattr(backend, "solve_tight"):
                # the active set was not identified: solve to tight tolerances, refine again
                raw = backend.solve_tight(data, vec)
                z, y = raw.z, raw.y
                refined = refine(data, vec, builder, z, y, self.tol)
                if refined is not None:
                    z, y = refined
                chk = kkt_check(data, vec, builder, z, y, self.tol)
                if chk[0] > self.tol and builder.n <= 2000:
                    # last resort: an exact active-set solve of the same QP
                    raw = backend.solve_exact(data, vec)
                    if raw.status == "optimal":
                        z, y = raw.z, raw.y
                        refined = refine(data, vec, builder, z, y, self.tol)
                        if refined is not None:
                            z, y = refined
                        chk = kkt_check(data, vec, builder, z, y, self.tol)
        return raw, z, y, chk


def raised(exc: Exception) -> RawResult:
    """Return the failed result of a backend that raised ``exc``."""
    return RawResult(np.zeros(0), np.zeros(0), "failed", 0, 0.0,
                     f"the backend raised {type(exc).__name__}: {exc}")


def finite_data(data: Any) -> bool:
    """Whether the QP matrices are finite (checked once per data object)."""
    ok = data.extra.get("finite")
    if ok is None:
        P, C = data.P, data.C
        Pv = P.data if sp.issparse(P) else P
        Cv = C.data if sp.issparse(C) else C
        ok = data.extra["finite"] = bool(np.isfinite(Pv).all() and np.isfinite(Cv).all())
    return ok


def _in_range(bounds: Array) -> bool:
    """No NaN, and every finite bound below 1e30 in magnitude (what solvers take as ±inf)."""
    fin = np.isfinite(bounds)
    return not np.isnan(bounds).any() and bool((np.abs(bounds[fin]) < 1e30).all())


def _convex(theta: Any) -> bool:
    """Whether θ's stage and terminal Hessians are positive semidefinite (sparse form's need)."""
    for name in ("H_l", "H_Vf"):
        M = theta.values[name]
        lam = float(np.linalg.eigvalsh(M).min())
        if lam < -1e-10 * max(1.0, float(np.abs(M).max())):
            return False
    return True
