"""The compiled active-set solver of the condensed QP as a backend (opt-in, ``solver="activeset"``).

:mod:`lqmpc.kernels.activeset` is the warm-started active-set solver of the compiled
learning loop (:mod:`lqmpc.kernels.fused`) and of the batched evaluation: it solves the
condensed QP of :class:`lqmpc.mpc.condensed.CondensedBuilder` without prestabilisation and
without a quadratic slack weight as the piecewise-quadratic problem in the inputs, from the
working set of the previous solve, and returns an exact point of its final working set
(primal ``z`` and duals ``y`` in the convention of :mod:`lqmpc.mpc.qp`). On a general scheme
(:class:`lqmpc.mpc.general_condensed.GeneralCondensedBuilder`: hard and ℓ1-soft polytopic
rows, hard state bounds, terminal rows and equalities, rate bounds) it runs
:mod:`lqmpc.kernels.activeset_general` on the scheme's logical rows; quadratic slack weights
are refused there too (:class:`~lqmpc.exceptions.OptionError`). This adapter keeps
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
from ..kernels.activeset_general import (
    AS_HARD,
    HARD_WEIGHT,
    gas_default_pos,
    gas_groups_numpy,
    gas_solve,
)
from ..kernels.hot import HAVE_NUMBA, packed_workspace
from .base import RawResult, check_known

__all__ = ["ActiveSetBackend", "check_options", "known_options"]


def known_options() -> tuple[str, ...]:
    """Return the settings of the backend: ``max_iter``, ``n_repair`` and ``hard_weight``."""
    return ("max_iter", "n_repair", "hard_weight")


def check_options(options: object) -> dict:
    """Return ``options`` as a dict of the backend's settings (:func:`known_options`)."""
    out = check_known("activeset", options, known_options())
    for k, v in out.items():
        if k == "hard_weight":
            if not (isinstance(v, float | int | np.floating | np.integer)
                    and not isinstance(v, bool) and np.isfinite(v) and v >= 1):
                raise OptionError(f"solver_options['hard_weight'] must be a finite number "
                                  f"≥ 1; got {v!r}")
            continue
        if not (isinstance(v, int | np.integer) and not isinstance(v, bool) and v >= 1):
            raise OptionError(f"solver_options[{k!r}] must be an integer ≥ 1; got {v!r}")
    return out


def _check_general(builder) -> None:
    """Refuse a general scheme the solver does not take (the sparse form, ℓ2 slack weights)."""
    if builder.form != "condensed":
        raise OptionError("solver='activeset' solves the condensed QP; use form='condensed' "
                          "or solver='daqp'")
    if np.any(np.asarray(builder.w_quad) > 0) or np.any(np.asarray(builder.w_lin) <= 0):
        raise OptionError(
            "solver='activeset' takes ℓ1-soft rows only (a positive linear slack weight "
            "and no quadratic one: w2, w2_f, w2_c, w2_cf must be zero); use solver='daqp'")


def takes_general(builder) -> bool:
    """Return whether the solver takes the general scheme of ``builder``, compiled.

    What :func:`_check_general` refuses (the sparse form, ℓ2 slack weights) it does not take,
    nor anything without numba.
    """
    try:
        _check_general(builder)
    except OptionError:
        return False
    return HAVE_NUMBA


def _slack_structure(data, Nu: int, groups) -> bool:
    """Whether the general QP's slacks enter as the solver eliminates them.

    Each slack ``σ_j`` only in its own rows, with coefficient ``+1`` on the lower side and
    ``−1`` on the upper one, and not in ``P`` (a Ruiz-scaled QP is not of this form).
    """
    ia, ib, sig = groups
    P, C = np.asarray(data.P), np.asarray(data.C)
    if np.any(P[Nu:, :] != 0.0) or np.any(P[:, Nu:] != 0.0):
        return False
    want = np.zeros((C.shape[0], C.shape[1] - Nu))
    for a, b, j in zip(ia, ib, sig, strict=True):
        if j >= 0:
            if a >= 0:
                want[a, j] = 1.0
            if b >= 0:
                want[b, j] = -1.0
    return bool(np.array_equal(C[:, Nu:], want))


class ActiveSetBackend:
    """Persistent working set of the compiled active-set solver for one problem kind.

    ``options``: ``max_iter`` (default ``3n + 10``, ``n`` the number of QP variables),
    ``n_repair`` (repairs of the guessed working set before the primal active-set method,
    default 4), as in the compiled learning loop, and ``hard_weight`` (general scheme: the
    hard rows' exact-penalty slopes relative to the cost's scale, default ``1e6``; a solve
    that leaves a hard row violated is a failure, and the fallbacks take over).

    Raises
    ------
    OptionError
        The QP is not the condensed form without prestabilisation and without a quadratic
        slack weight (the structure the solver exploits; a general scheme: not condensed,
        or a soft row with a quadratic weight), or an unknown setting.
    """

    name = "activeset"
    #: the point solves its final working set exactly (Cholesky of the free block)
    exact_active_set = True

    def __init__(self, builder, options: dict, is_q: bool) -> None:
        self.general = bool(getattr(builder, "general", False))
        if self.general:
            _check_general(builder)
        elif (builder.form != "condensed" or getattr(builder, "prestab", None) is not None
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
        self.hard_weight = float(self.options.get("hard_weight", HARD_WEIGHT))
        # the rows the solver works on: the box scheme's slacks, or the general scheme's
        # logical rows (groups of its general rows, :func:`gas_groups_numpy`)
        self.groups = None
        n_rows = self.ns
        if self.general:
            sb = builder.sb
            self.groups = gas_groups_numpy(sb.q_rows, sb.q_side, sb.sig_of)
            ia, ib, _ = self.groups
            self.g_row = np.where(ia >= 0, ia, ib)
            n_rows = int(ia.size)
        self.n_rows = n_rows
        # the workspace in two buffers (views in ``ws``), so that the hot path passes it whole
        self.wf, self.wo, self.wi, self.wio, self.ws = packed_workspace(self.Nu, n_rows)
        self.cend = np.zeros(n_rows, np.int64)
        self.fx: np.ndarray | None = None
        self.pos: np.ndarray | None = None
        self._data_id: int | None = None
        self.P = self.C = None
        self._takes = True

    def _set_data(self, data) -> None:
        if self._data_id != id(data):
            self.P = np.ascontiguousarray(data.P, dtype=float)
            C = data.C if self.groups is None else data.C[self.g_row, : self.Nu]
            self.C = np.ascontiguousarray(C, dtype=float)
            row_ends(self.C, self.Nu, self.n_rows, self.cend)
            self._takes = self.groups is None or _slack_structure(data, self.Nu, self.groups)
            self.ws[-1][0] = -1  # the cached Cholesky factor belongs to the old P
            self._data_id = id(data)

    def solve(self, data, vec, warm: bool = True) -> RawResult:
        """Solve the QP ``data``/``vec`` from the last working set (cold: the default guess)."""
        if not self.ready(data, warm):
            self._set_data(data)
            self.fx = np.zeros(self.Nu, np.int64)
            self.pos = (default_pos(vec.lo_all, vec.hi_all, self.Nu, self.ns)
                        if self.groups is None else
                        gas_default_pos(vec.lo_all, vec.hi_all, self.Nu + self.ns,
                                        *self.groups[:2]))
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

        ``flag``: 1 optimal, −4 iteration limit, −3 a hard row violated (general scheme),
        −2 a dependent working set. ``z`` and ``y`` are in the layout of the builder's QP.
        """
        t0 = time.perf_counter()
        z = np.zeros(self.Nu + self.ns)
        if self.groups is not None:
            y = np.zeros(len(lo))
            if not self._takes:  # e.g. the Ruiz-scaled QP of a fallback: not this structure
                return z, y, -2, 0, time.perf_counter() - t0
            st, it = gas_solve(self.P, self.C, self.cend, q, lo, hi, self.Nu, self.ns,
                               *self.groups, self.fx, self.pos, self.max_iter, z, y,
                               self.n_repair, self.wf, self.wo, self.wi, self.wio,
                               self.hard_weight)
            return z, y, self.flag(st), int(it), time.perf_counter() - t0
        y = np.zeros(self.Nu + 3 * self.ns)
        st, it = as_solve_ws(self.P, self.C, self.cend, q, lo, hi, self.Nu, self.ns, self.fx,
                             self.pos, self.max_iter, z, y, self.n_repair, self.ws)
        return z, y, self.flag(st), int(it), time.perf_counter() - t0

    @staticmethod
    def flag(status: int) -> int:
        """Return the exit flag of a solver status: 1 optimal, −4 iteration limit, else < 0.

        −3: a hard row violated (:data:`~lqmpc.kernels.activeset_general.AS_HARD`); −2: a
        dependent working set.
        """
        if status == AS_OPTIMAL:
            return 1
        return -4 if status == AS_MAX_ITER else (-3 if status == AS_HARD else -2)

    def result(self, x, lam, flag: int, iterations: int, elapsed: float, ok: bool,
               copy: bool = True) -> RawResult:
        """Return the :class:`RawResult` of a solve; a failed one drops the working set."""
        if not ok:
            self.fx = None
            status = "max_iter" if flag == -4 else "failed"
            msg = {-4: "the active-set solver reached its iteration limit",
                   -3: "a hard row stays violated (infeasible hard rows, or a multiplier "
                       "beyond the solver's hard_weight)"}.get(
                flag, "the active-set solver met a dependent working set")
            return RawResult(np.asarray(x, float), np.asarray(lam, float), status,
                             int(iterations), elapsed, msg)
        if copy:
            x, lam = np.array(x, dtype=float), np.array(lam, dtype=float)
        return RawResult(x, lam, "optimal", int(iterations), elapsed, exact=True)
