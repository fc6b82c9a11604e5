"""The compiled active-set solver of the condensed QP as a backend (opt-in, ``solver="activeset"``).

:mod:`lqmpc.kernels.activeset` is the warm-started active-set solver of the compiled
learning loop (:mod:`lqmpc.kernels.fused`) and of the batched evaluation: it solves the
condensed QP of :class:`lqmpc.mpc.condensed.CondensedBuilder` without prestabilisation and
without a quadratic slack weight as the piecewise-quadratic problem in the inputs, from the
working set of the previous solve, and returns an exact point of its final working set
(primal ``z`` and duals ``y`` in the convention of :mod:`lqmpc.mpc.qp`). This adapter keeps
its working set and its workspace (whose Cholesky factor of the free block of ``P_uu`` is
reused while the free set and θ stay the same) between the solves of one problem kind.

It is opt-in: ``LinearMPC(..., solver="activeset")``; DAQP stays the default. Its points go
through the same verification as every backend's (:mod:`lqmpc.mpc.verify`); one that is
not accepted is re-solved cold, then by DAQP on the same QP and the other fallback forms
(:mod:`lqmpc.mpc.pipeline`).
"""

from __future__ import annotations

import time

import numpy as np

from ..exceptions import OptionError
from ..kernels.activeset import AS_MAX_ITER, AS_OPTIMAL, as_solve_ws, default_pos, row_ends
from ..kernels.hot import packed_workspace
from .base import RawResult, check_known

__all__ = ["ActiveSetBackend", "check_options", "known_options"]


def known_options() -> tuple[str, ...]:
    """Return the settings of the backend: ``max_iter`` and ``n_repair``."""
    return ("max_iter", "n_repair")


def check_options(options: object) -> dict:
    """Return ``options`` as a dict of the backend's settings (:func:`known_options`)."""
    out = check_known("activeset", options, known_options())
    for k, v in out.items():
        if not (isinstance(v, int | np.integer) and not isinstance(v, bool) and v >= 1):
            raise OptionError(f"solver_options[{k!r}] must be an integer ≥ 1; got {v!r}")
    return out


class ActiveSetBackend:
    """Persistent working set of the compiled active-set solver for one problem kind.

    ``options``: ``max_iter`` (default ``3n + 10``, ``n`` the number of QP variables) and
    ``n_repair`` (repairs of the guessed working set before the primal active-set method,
    default 4), as in the compiled learning loop.

    Raises
    ------
    OptionError
        The QP is not the condensed form without prestabilisation and without a quadratic
        slack weight (the structure the solver exploits), or an unknown setting.
    """

    name = "activeset"
    #: the point solves its final working set exactly (Cholesky of the free block)
    exact_active_set = True

    def __init__(self, builder, options: dict, is_q: bool) -> None:
        if (builder.form != "condensed" or getattr(builder, "prestab", None) is not None
                or getattr(builder, "has_w_quad", True) or builder.m != 2 * builder.n_sigma):
            raise OptionError(
                "solver='activeset' solves the condensed QP without prestabilisation, "
                "quadratic slack weights or general terms; use solver='daqp'")
        self.builder = builder
        self.options = check_options(options)
        self.is_q = is_q
        self.Nu, self.ns = int(builder.n_u), int(builder.n_sigma)
        n = self.Nu + self.ns
        self.max_iter = int(self.options.get("max_iter", 3 * n + 10))
        self.n_repair = int(self.options.get("n_repair", 4))
        # the workspace in two buffers (views in ``ws``), so that the hot path passes it whole
        self.wf, self.wo, self.wi, self.wio, self.ws = packed_workspace(self.Nu, self.ns)
        self.cend = np.zeros(self.ns, np.int64)
        self.fx: np.ndarray | None = None
        self.pos: np.ndarray | None = None
        self._data_id: int | None = None
        self.P = self.C = None

    def _set_data(self, data) -> None:
        if self._data_id != id(data):
            self.P = np.ascontiguousarray(data.P, dtype=float)
            self.C = np.ascontiguousarray(data.C, dtype=float)
            row_ends(self.C, self.Nu, self.ns, self.cend)
            self.ws[-1][0] = -1  # the cached Cholesky factor belongs to the old P
            self._data_id = id(data)

    def solve(self, data, vec, warm: bool = True) -> RawResult:
        """Solve the QP ``data``/``vec`` from the last working set (cold: the default guess)."""
        if not self.ready(data, warm):
            self._set_data(data)
            self.fx = np.zeros(self.Nu, np.int64)
            self.pos = default_pos(vec.lo_all, vec.hi_all, self.Nu, self.ns)
            self.ws[-1][0] = -1
        x, lam, flag, it, elapsed = self.update_solve(vec.q, vec.lo_all, vec.hi_all)
        return self.result(x, lam, flag, it, elapsed, flag >= 0 and bool(np.isfinite(x).all()),
                           copy=False)

    def ready(self, data, warm: bool) -> bool:
        """Whether a warm solve of ``data`` can start from the stored working set."""
        if not warm or self.fx is None:
            return False
        self._set_data(data)
        return True

    def update_solve(self, q, lo, hi):
        """Solve once (after :meth:`ready`): ``(z, y, flag, iterations, seconds)``.

        ``flag``: 1 optimal, −4 iteration limit, −2 a dependent working set.
        """
        t0 = time.perf_counter()
        z = np.zeros(self.Nu + self.ns)
        y = np.zeros(self.Nu + 3 * self.ns)
        st, it = as_solve_ws(self.P, self.C, self.cend, q, lo, hi, self.Nu, self.ns, self.fx,
                             self.pos, self.max_iter, z, y, self.n_repair, self.ws)
        return z, y, self.flag(st), int(it), time.perf_counter() - t0

    @staticmethod
    def flag(status: int) -> int:
        """Return the exit flag of a solver status: 1 optimal, −4 iteration limit, else −2."""
        return 1 if status == AS_OPTIMAL else (-4 if status == AS_MAX_ITER else -2)

    def result(self, x, lam, flag: int, iterations: int, elapsed: float, ok: bool,
               copy: bool = True) -> RawResult:
        """Return the :class:`RawResult` of a solve; a failed one drops the working set."""
        if not ok:
            self.fx = None
            status = "max_iter" if flag == -4 else "failed"
            msg = ("the active-set solver reached its iteration limit" if flag == -4 else
                   "the active-set solver met a dependent working set")
            return RawResult(np.asarray(x, float), np.asarray(lam, float), status,
                             int(iterations), elapsed, msg)
        if copy:
            x, lam = np.array(x, dtype=float), np.array(lam, dtype=float)
        return RawResult(x, lam, "optimal", int(iterations), elapsed, exact=True)
