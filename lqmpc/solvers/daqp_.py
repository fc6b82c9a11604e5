"""DAQP adapter: a persistent dual active-set solver for the small dense condensed QPs.

DAQP (Arnström, Bemporad, Axehill) keeps its workspace between solves; a new state only
updates ``f`` and the bounds, and the active set of the previous solve is the warm start.
The ℓ1 slacks make the Hessian singular in the slack directions, so DAQP's proximal-point
regularisation is switched on (``eps_prox``) unless a quadratic slack weight makes the
Hessian positive definite. Active-set solutions are exact: the final working set is
solved by an LDLᵀ factorisation, so primal and dual are accurate to rounding.
"""

from __future__ import annotations

import time

import numpy as np

from ..exceptions import MissingDependencyError
from .base import RawResult, check_known

_INF = 1e30
_EQUALITY = 5


def known_options() -> tuple[str, ...]:
    """Return the settings DAQP knows (the keys of ``daqp.Model().settings``), sorted."""
    import daqp

    return tuple(sorted(daqp.Model().settings))



def check_options(options: object) -> dict:
    """Return ``options`` as a dict: DAQP's settings (the keys of ``daqp.Model().settings``)."""
    return check_known("daqp", options, known_options())

class DaqpBackend:
    """Persistent :class:`daqp.Model` for one problem kind (Vθ or Qθ).

    ``options`` are DAQP settings (``primal_tol``, ``iter_limit``, ``eps_prox``, …: the keys of
    ``daqp.Model().settings``); an unknown key raises :class:`~lqmpc.exceptions.OptionError`
    naming the known ones.
    """

    name = "daqp"
    #: DAQP's point solves its final working set exactly (LDLᵀ), up to rounding
    exact_active_set = True

    def __init__(self, builder, options: dict, is_q: bool) -> None:
        try:
            import daqp
        except ImportError as exc:  # pragma: no cover
            raise MissingDependencyError("the daqp backend needs `pip install daqp`") from exc
        if builder.form != "condensed":
            from ..exceptions import OptionError

            raise OptionError("the daqp backend needs form='condensed' (a dense QP)")
        self._daqp = daqp
        self.builder = builder
        self.options = check_options(options)
        self.is_q = is_q
        self.model = None
        self._data_id = None
        singular = builder.n_sigma > 0 and np.any(builder.w_quad <= 0)
        self.settings = {"eps_prox": -1.0 if singular else 0.0, "iter_limit": 1000}
        self.settings.update(self.options)

    def solve(self, data, vec, warm: bool = True) -> RawResult:
        """Solve the QP ``data``/``vec``; only changed numbers are sent to DAQP."""
        bu = vec.hi_all
        bl = vec.lo_all
        t0 = time.perf_counter()
        if self.model is None or not warm:
            self.model = self._daqp.Model()
            sense = np.zeros(bu.size, dtype=np.int32)
            if self.is_q:
                sense[: self.builder.nu] = _EQUALITY
            self._sense = sense
            self.model.settings = self.settings
            flag, _ = self.model.setup(data.P, vec.q, data.C, bu, bl, sense)
            self._data_id = id(data)
            if flag < 0:
                self.model = None  # a failed setup leaves no usable workspace
                return self._fail(flag, t0)
        elif self._data_id != id(data):
            if data.C.shape[0]:
                self.model.update(H=data.P, f=vec.q, A=data.C, bupper=bu, blower=bl)
            else:  # DAQP cannot update an empty constraint matrix
                self.model.update(H=data.P, f=vec.q, bupper=bu, blower=bl)
            self._data_id = id(data)
        else:
            self.model.update(f=vec.q, bupper=bu, blower=bl)
        x, _fval, flag, info = self.model.solve()
        elapsed = time.perf_counter() - t0
        return self.result(x, info["lam"], flag, info["iterations"], elapsed,
                           flag >= 0 and bool(np.isfinite(x).all()))

    def ready(self, data, warm: bool) -> bool:
        """Whether :meth:`update_solve` applies: a warm solve of the QP ``data`` set up last."""
        return warm and self.model is not None and self._data_id == id(data)

    def update_solve(self, q, lo, hi):
        """:meth:`solve`'s warm branch on the arrays: ``(x, lam, exitflag, iterations, seconds)``.

        Only when :meth:`ready`; the caller checks the point and builds the result with
        :meth:`result` (the same calls to DAQP as :meth:`solve`, in the same order).
        """
        t0 = time.perf_counter()
        self.model.update(f=q, bupper=hi, blower=lo)
        x, _fval, flag, info = self.model.solve()
        return x, info["lam"], flag, info["iterations"], time.perf_counter() - t0

    def result(self, x, lam, flag: int, iterations: int, elapsed: float,
               ok: bool, copy: bool = True) -> RawResult:
        """Return the :class:`RawResult` of a solve (copies of ``x`` and ``lam`` if ``copy``).

        ``ok``: the exit flag is not negative and ``x`` finite; otherwise the workspace is
        dropped, so that a failed or non-finite solve leaves no warm start behind.
        """
        if not ok:
            self.model = None
            return RawResult(
                np.asarray(x, float), np.asarray(lam, float), _status(flag),
                int(iterations), elapsed, f"DAQP exitflag {flag}",
            )
        if copy:
            x, lam = np.array(x, dtype=float), np.array(lam, dtype=float)
        return RawResult(x, lam, "optimal", int(iterations), elapsed, exact=True)

    def _fail(self, flag: int, t0: float) -> RawResult:
        n = self.builder.n
        m = self.builder.n_bounded + self.builder.m
        return RawResult(np.full(n, np.nan), np.full(m, np.nan), _status(flag), 0,
                         time.perf_counter() - t0, f"DAQP setup exitflag {flag}")


def _status(flag: int) -> str:
    # DAQP exit flags: 1 optimal, 2 soft optimal, -1 primal infeasible, -2 cycling,
    # -3 unbounded, -4 iteration limit, -5 non-convex, -6 initial point infeasible
    return {-1: "infeasible", -3: "unbounded", -4: "max_iter", -5: "nonconvex"}.get(
        flag, "failed"
    )
