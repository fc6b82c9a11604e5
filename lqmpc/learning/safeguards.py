r"""Safe learning: what an agent checks before a new θ is used, and how it explains a refusal.

Every update of every agent (:class:`~lqmpc.learning.Agent`) goes through the agent's
:class:`Safeguards`, in this order:

1. **Trust region** (``trust_region``, ``trust_absolute``): each entry of the step is
   clipped to ``|Δθ_i| ≤ max(relative·|θ_i|, absolute_i)`` (mpcrl's
   ``max_percentage_update`` with an absolute floor so that a zero entry can move).
2. **Bounds** (``bounds``): ``θ + Δθ`` is projected into per-entry bounds given by field
   (``"A"``) or entry label (``"A[0,1]"``).
3. **Finiteness and size**: a non-finite θ or one beyond ``max_abs_theta``.
4. **The model** (a θ with learnable ``A``/``B``, i.e. the linear and tree schemes):
   ``(A, B)`` must stay **stabilizable** (PBH test on the eigenvalues with ``|λ| ≥ 1``), the
   spectral radius of ``A`` must stay below ``max_spectral_radius`` and, for a condensed QP,
   the growth ``max_{k ≤ N} ‖A_cᵏ‖₂`` of the condensed model (``A_c = A + BK`` with a fixed
   prestabilising gain, else ``A``) below ``max_growth``: the condensed Hessian's condition
   number grows like its square, and past ``≈10⁷`` the QP cannot be trusted (the scheme
   rejects it as "not positive definite" at ``10¹⁵``).

A step that fails 3 or 4 is **backtracked** (halved up to ``backtracks`` times) and, if no
fraction passes, skipped (``on_reject="shrink"``, the default); ``"skip"`` skips it at once,
``"raise"`` raises :class:`SafeguardError`. If the scheme itself rejects a θ that passed
(e.g. an indefinite reduced Hessian), the agent reverts to the θ before the update and counts
it; every refusal is recorded as a :class:`SafeguardEvent` (``agent.safeguard_events``) that
names the field, the check, the value and the limit, and the counters count it
(``clipped_updates``, ``rejected_updates``). A :class:`SafeguardError` carries the same
facts as attributes and, raised inside :meth:`~lqmpc.learning.Agent.run`, the history.

Defaults, and where they act
----------------------------
``Safeguards()`` (every agent's default): no trust region and no bounds (they change the
steps, so they are opt-in for a rule you chose, and part of the *default rule* of an agent
built without one, see :func:`default_rule`), the model checks with ``max_spectral_radius =
max(1.5, 1.5·ρ(A₀))``, ``max_growth = max(10⁶, 100·growth(A₀))`` and ``on_reject="shrink"``.
On the paper's runs (the linear example's main job, the compiled loop, the evaporator) no
check ever fires, so their numbers are bitwise those of the code before the safeguards; a run
that used to stop with a ``DivergenceError`` for an unstable or ill-conditioned learned model
now backtracks its step instead. ``Safeguards.none()`` turns every check off except
finiteness and ``max_abs_theta``.

The rest of safe learning, and whether it is on by default:

* **the default rule** (:func:`lqmpc.learning.default_rule`: scale-free Adam steps, a
  decaying step size, a trust region) — used when an agent is built *without* a rule; a rule
  you pass is used as given (so the paper's ``sgd(1e-6)`` runs are unchanged);
* **trust region, bounds** — opt-in here (``Safeguards(trust_region=..., bounds=...)``) or as
  rules (:func:`~lqmpc.learning.rules.trust_region`, :func:`~lqmpc.learning.rules.bounds`);
* **line search** on the batch agents' updates (:class:`lqmpc.learning.LineSearch`) — opt-in
  (it spends plant steps on evaluations);
* **early stopping and rollback** to the best θ on held-out evaluations
  (:class:`lqmpc.learning.Evaluate`) — opt-in (a wrapper around ``run``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.params import ParamSet
from ..core.validation import check_choice
from ..exceptions import DivergenceError, ParameterError
from .rules import bound_vectors, trust_radius

__all__ = [
    "Safeguards",
    "SafeguardEvent",
    "SafeguardError",
    "ModelCheck",
    "check_model",
    "diagnose",
    "field_scales",
    "ON_REJECT",
]

Array = NDArray[np.float64]

#: What a step that fails a check becomes.
ON_REJECT = ("shrink", "skip", "raise")


class SafeguardEvent(NamedTuple):
    """One safeguard that acted: at which step, which check, on what, by how much, and what it did.

    Attributes
    ----------
    step : int
        Steps taken when it happened.
    check : str
        ``"trust_region"``, ``"bounds"``, ``"finite"``, ``"max_abs_theta"``,
        ``"stabilizable"``, ``"spectral_radius"``, ``"growth"`` or ``"scheme"``.
    label : str
        The θ field or entry concerned (e.g. ``"A"`` or ``"A[0,1]"``).
    value, limit : float
        What was measured and the bound it broke.
    action : str
        ``"clipped"``, ``"shrunk x0.25"``, ``"skipped"``, ``"reverted"`` or ``"raised"``.
    message : str
        The explanation in words.
    """

    step: int
    check: str
    label: str
    value: float
    limit: float
    action: str
    message: str


class SafeguardError(DivergenceError):
    """A θ was refused and the run stopped (``on_reject="raise"``, or nothing to revert to).

    Attributes
    ----------
    step, check, label, value, limit
        As in :class:`SafeguardEvent`.
    history : History or None
        The steps recorded before (set by :meth:`lqmpc.learning.Agent.run`).
    """

    def __init__(self, message: str, *, step: int, check: str, label: str, value: float,
                 limit: float) -> None:
        super().__init__(message)
        self.step, self.check, self.label = step, check, label
        self.value, self.limit = float(value), float(limit)
        self.history: Any = None


class ModelCheck(NamedTuple):
    """Result of :func:`check_model`: the first failed check (``ok`` True: none failed)."""

    ok: bool
    check: str
    value: float
    limit: float
    message: str


def _spectral_radius(A: Array) -> float:
    return float(np.abs(np.linalg.eigvals(A)).max(initial=0.0))


def _growth(Ac: Array, horizon: int, limit: float | None = None) -> Array:
    """``max_{1 ≤ k ≤ N} ‖A_cᵏ‖₂`` of a stack of matrices ``(m, n, n)`` (1 for ``N = 0``).

    With ``limit``, rows whose Frobenius bound (``‖·‖₂ ≤ ‖·‖_F``) stays below it are given
    that bound instead of the exact value (both below ``limit``: the verdict is the same).
    A stack of one matrix (the check of every Python-path step) takes a loop over 2-D
    arrays (:func:`_growth_one`): the same verdicts without the per-call cost of the
    stacked operations.
    """
    m = Ac.shape[0]
    if m == 1:
        return np.array([_growth_one(Ac[0], horizon, limit)])
    M = np.broadcast_to(np.eye(Ac.shape[-1]), Ac.shape).copy()
    gF = np.ones(m)
    pows = []
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(horizon):
            M = Ac @ M
            pows.append(M)
            f = np.sqrt(np.einsum("kij,kij->k", M, M))
            gF = np.maximum(gF, np.where(np.isfinite(f), f, np.inf))
    if limit is None:
        exact = np.arange(m)
    else:
        exact = np.flatnonzero(~(gF <= limit))
    if exact.size:
        g = np.ones(exact.size)
        with np.errstate(over="ignore", invalid="ignore"):
            for P in pows:
                Pk = P[exact]
                ok = np.isfinite(Pk).all(axis=(1, 2))
                n2 = np.full(exact.size, np.inf)
                if ok.any():
                    n2[ok] = np.linalg.norm(Pk[ok], 2, axis=(1, 2))
                g = np.maximum(g, n2)
        gF[exact] = g
    return gF


def _growth_one(Ac: Array, horizon: int, limit: float | None) -> float:
    """:func:`_growth` of one matrix ``(n, n)``.

    With ``limit``, the sub-multiplicative bound ``max(1, ‖A_c‖_F^N) ≥ ‖A_cᵏ‖₂`` is tried
    first: below ``limit`` it decides the verdict without forming a power.
    """
    if limit is not None and horizon > 0:
        nf = math.sqrt(float(np.vdot(Ac, Ac)))
        with np.errstate(over="ignore"):
            bound = max(1.0, nf ** horizon) if math.isfinite(nf) else math.inf
        if bound <= limit:
            return bound
    M = np.eye(Ac.shape[0])
    g = 1.0
    pows = []
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(horizon):
            M = Ac @ M
            pows.append(M)
            f = math.sqrt(float(np.vdot(M, M))) if np.isfinite(M).all() else math.inf
            g = max(g, f if math.isfinite(f) else math.inf)
        if limit is not None and g <= limit:
            return g
        g = 1.0
        for P in pows:
            g = max(g, float(np.linalg.norm(P, 2)) if np.isfinite(P).all() else math.inf)
    return g


def _stabilizability(A: Array, B: Array, lam: Array | None = None) -> Array:
    """Smallest ``σ_min([A − λI, B]) / max(1, ‖[A, B]‖)`` over the eigenvalues ``|λ| ≥ 1``.

    For a stack ``A (m, n, n)``, ``B (m, n, nu)``. Zero means an unstable mode that the input
    cannot reach (PBH test); ``inf`` where ``A`` is stable. ``σ_min²`` is the smallest
    eigenvalue of the Gram matrix ``(A − λI)(A − λI)ᴴ + BBᵀ`` (of the scaled pair). ``lam``:
    the eigenvalues of ``A`` if already computed.
    """
    m, n = A.shape[0], A.shape[1]
    lam = np.linalg.eigvals(A) if lam is None else lam
    if m == 1:  # one matrix (every Python-path step): the same verdicts with 2-D arrays
        return np.array([_stabilizability_one(A[0], B[0], lam[0])])
    AB = np.concatenate([A, B], axis=2)
    scale = np.maximum(1.0, np.sqrt(np.einsum("kij,kij->k", AB, AB)))  # ≥ ‖[A, B]‖₂
    worst = np.full(m, np.inf)
    eye = np.eye(n)
    for k in range(n):
        unstable = np.abs(lam[:, k]) >= 1.0 - 1e-12
        if not unstable.any():
            continue
        rows = np.flatnonzero(unstable)
        sc = scale[rows][:, None, None]
        Al = (A[rows] - lam[rows, k][:, None, None] * eye) / sc
        Bs = B[rows] / sc
        G = Al @ np.conj(np.swapaxes(Al, 1, 2)) + Bs @ np.swapaxes(Bs, 1, 2)
        smin = np.sqrt(np.maximum(np.linalg.eigvalsh(G)[:, 0], 0.0))
        worst[rows] = np.minimum(worst[rows], smin)
    return worst


def _stabilizability_one(A: Array, B: Array, lam: Array) -> float:
    """:func:`_stabilizability` of one pair ``A (n, n)``, ``B (n, nu)``."""
    AB = np.concatenate([A, B], axis=1)
    sc = max(1.0, math.sqrt(float(np.vdot(AB, AB))))
    Bs = B / sc
    BB = Bs @ Bs.T
    eye = np.eye(A.shape[0])
    worst = math.inf
    for lk in lam:
        if abs(lk) >= 1.0 - 1e-12:
            Al = (A - lk * eye) / sc
            G = Al @ np.conj(Al.T) + BB
            worst = min(worst, math.sqrt(max(float(np.linalg.eigvalsh(G)[0]), 0.0)))
    return worst


def _condensed_model(mpc: Any, A: Array, B: Array) -> tuple[Array | None, int]:
    """Return the matrices whose powers the condensed QP holds (None: not condensed, or LQR)."""
    if getattr(mpc, "form", None) != "condensed":
        return None, 0
    K = getattr(getattr(mpc, "spec", None), "prestabilize", None)
    if isinstance(K, str):  # "lqr": the gain of θ's own model keeps it stable
        return None, 0
    Ac = A if K is None else A - B @ np.asarray(K, dtype=float)
    return Ac, int(getattr(mpc, "horizon", 0))


def _verdicts(A: Array, B: Array, mpc: Any, rho_max: float | None, growth_max: float | None,
              stabilizable: bool, tol: float) -> tuple[Array, dict[str, Array], int]:
    """Which model check each matrix of a stack fails first (0: none; see :data:`_CHECKS`)."""
    m = A.shape[0]
    code = np.zeros(m, dtype=int)
    lam = np.linalg.eigvals(A)
    rho = np.abs(lam).max(axis=1)
    vals = {"spectral_radius": rho}
    if rho_max is not None:
        code[rho > rho_max] = 1
    if stabilizable:
        todo = np.flatnonzero(code == 0)
        pbh = np.full(m, np.inf)
        if todo.size:
            pbh[todo] = _stabilizability(A[todo], B[todo], lam[todo])
        code[(code == 0) & (pbh <= tol)] = 2
        vals["stabilizable"] = pbh
    Ac, N = _condensed_model(mpc, A, B)
    if growth_max is not None and Ac is not None:
        todo = np.flatnonzero(code == 0)
        growth = np.ones(m)
        if todo.size:
            growth[todo] = _growth(Ac[todo], N, growth_max)
        code[(code == 0) & (growth > growth_max)] = 3
        vals["growth"] = growth
    return code, vals, N


_CHECKS = ("", "spectral_radius", "stabilizable", "growth")


def _judge(A: Array, B: Array, mpc: Any, rho_max: float | None, growth_max: float | None,
           stabilizable: bool, tol: float) -> tuple[int | None, ModelCheck]:
    """Return the first matrix of a stack that fails a model check, and the check.

    ``(None, ok)`` if every one passes (see :func:`check_model`).
    """
    code, vals, N = _verdicts(A, B, mpc, rho_max, growth_max, stabilizable, tol)
    bad = np.flatnonzero(code)
    if not bad.size:
        return None, ModelCheck(True, "", 0.0, 0.0, "")
    i = int(bad[0])
    check = _CHECKS[code[i]]
    v = float(vals[check][i])
    if check == "spectral_radius":
        msg = (f"the learned A has spectral radius {v:.4g} > "
               f"max_spectral_radius={rho_max:.4g}")
        return i, ModelCheck(False, check, v, float(rho_max), msg)
    if check == "stabilizable":
        msg = ("the learned (A, B) is not stabilizable: an eigenvalue of A with |λ| ≥ 1 is "
               f"(nearly) unreachable by B (PBH margin {v:.3g} ≤ {tol:.1g})")
        return i, ModelCheck(False, check, v, tol, msg)
    msg = (f"the condensed model grows by max_k‖Aᵏ‖ = {v:.3g} > max_growth={growth_max:.3g} "
           f"over the horizon N={N}: the condensed Hessian becomes ill-conditioned (≈ growth²)")
    return i, ModelCheck(False, check, v, float(growth_max), msg)


def has_model(theta: ParamSet) -> bool:
    """Whether θ has a learnable linear model (``A`` or ``B`` among its learnable fields)."""
    return ("A" in theta.learnable or "B" in theta.learnable) and "A" in theta.values \
        and "B" in theta.values


def check_model(theta: ParamSet, mpc: Any, *, max_spectral_radius: float | None,
                max_growth: float | None, stabilizable: bool, tol: float = 1e-7) -> ModelCheck:
    """Check θ's model ``(A, B)``: stabilizable, spectral radius, growth of the condensed model.

    Parameters
    ----------
    theta : ParamSet
        A θ with fields ``A`` and ``B``.
    mpc : Scheme
        Its scheme (for the QP form, the prestabilising gain and the horizon).
    max_spectral_radius, max_growth : float or None
        Limits (None: not checked).
    stabilizable : bool
        Run the PBH test (``σ_min([A − λI, B]) > tol·max(1, ‖[A, B]‖)`` for ``|λ| ≥ 1``).
    tol : float
        Relative tolerance of the PBH test.

    Examples
    --------
    >>> import numpy as np
    >>> from lqmpc import Theta
    >>> th = Theta.create(2, 1, A=[[1.2, 0.0], [0.0, 0.5]], B=[[0.0], [1.0]], learnable=("A",))
    >>> check_model(th, None, max_spectral_radius=None, max_growth=None,
    ...             stabilizable=True).check
    'stabilizable'
    """
    A = np.asarray(theta.values["A"], dtype=float)[None]
    B = np.asarray(theta.values["B"], dtype=float)[None]
    return _judge(A, B, mpc, max_spectral_radius, max_growth, stabilizable, tol)[1]


def field_scales(theta: ParamSet) -> Array:
    """Per-entry magnitude of θ: the largest ``|value|`` of the entry's field (1 if it is zero).

    The scale of a step: a trust region's absolute floor, the factors of the default rule.
    """
    out = []
    for k, i, j, _, _, _ in theta.layout()[1]:
        m = float(np.abs(theta.values[k]).max(initial=0.0))
        m = m if np.isfinite(m) and m > 0 else 1.0
        out.extend([m] * (j - i))
    return np.array(out, dtype=float)


def _largest_changes(theta: ParamSet, reference: ParamSet, n: int = 3) -> str:
    v, r = theta.flatten(), reference.flatten()
    if v.shape != r.shape:
        return ""
    d = np.abs(v - r)
    labels = theta.labels()
    idx = np.argsort(-d)[:n]
    return ", ".join(f"{labels[i]} {r[i]:.4g} → {v[i]:.4g}" for i in idx if d[i] > 0)


def diagnose(theta: ParamSet, reference: ParamSet, mpc: Any) -> str:
    """Explain in words why a scheme may have rejected θ (the model, the Hessians, what moved).

    Parameters
    ----------
    theta : ParamSet
        The rejected θ.
    reference : ParamSet
        The θ the run started from.
    mpc : Scheme
        The scheme.
    """
    parts = []
    if "A" in theta.values and "B" in theta.values:
        A = np.asarray(theta.values["A"], float)
        A0 = np.asarray(reference.values["A"], float)
        rho, rho0 = _spectral_radius(A), _spectral_radius(A0)
        learn = [k for k in ("A", "B") if k in theta.learnable]
        line = f"spectral radius of A {rho:.4g} (initially {rho0:.4g})"
        Ac, N = _condensed_model(mpc, A, np.asarray(theta.values["B"], float))
        if Ac is not None:
            line += f", condensed growth max_k‖Aᵏ‖ = {_growth(Ac[None], N)[0]:.3g} over N={N}"
        parts.append(line + ("" if learn else " (A and B are not learned)"))
    hess = [k for k in ("H_l", "H_Vf", "H_lam") if k in theta.values]
    if hess:
        learned = [k for k in hess if k in theta.learnable]
        mins = ", ".join(f"{k} {float(np.linalg.eigvalsh(theta.values[k]).min()):.3g}"
                         for k in hess)
        parts.append(f"smallest eigenvalues {mins}; "
                     + (f"learned: {', '.join(learned)}" if learned else
                        "none of them is learned, so the cost itself did not become "
                        "non-convex: the model is the likely cause"))
    moved = _largest_changes(theta, reference)
    if moved:
        parts.append(f"largest changes since the start: {moved}")
    return "; ".join(parts)


@dataclasses.dataclass(frozen=True)
class Safeguards:
    """What an agent checks on each update (see the module docstring for the order and defaults).

    Parameters
    ----------
    trust_region : float or None
        Largest relative change of an entry per update (None: off).
    trust_absolute : float, array_like or None
        Absolute floor of the trust region per entry; None: ``trust_region`` times the
        entry's :func:`field_scales` at the start.
    bounds : mapping or None
        ``{field or label: (lower, upper)}`` (see :func:`lqmpc.learning.rules.bound_vectors`).
    stabilizable : bool
        Keep the learned ``(A, B)`` stabilizable.
    max_spectral_radius : float, "auto" or None
        Limit on ``ρ(A)``; ``"auto"``: ``max(1.5, 1.5·ρ(A₀))``.
    max_growth : float, "auto" or None
        Limit on the condensed model's growth; ``"auto"``: ``max(10⁶, 100·growth(A₀))``.
    backtracks : int
        Halvings of a refused step before it is skipped (``on_reject="shrink"``).
    on_reject : {"shrink", "skip", "raise"}
        What a refused step becomes.
    """

    trust_region: float | None = None
    trust_absolute: float | ArrayLike | None = None
    bounds: Mapping[str, tuple[float | None, float | None]] | None = None
    stabilizable: bool = True
    max_spectral_radius: float | str | None = "auto"
    max_growth: float | str | None = "auto"
    backtracks: int = 6
    on_reject: str = "shrink"

    def __post_init__(self) -> None:
        check_choice(self.on_reject, "on_reject", ON_REJECT)
        tr = self.trust_region
        if tr is not None and not (np.isfinite(tr) and tr > 0):
            raise ParameterError(f"trust_region must be > 0 or None; got {tr!r}")
        for name in ("max_spectral_radius", "max_growth"):
            v = getattr(self, name)
            if v is not None and v != "auto" and not (isinstance(v, (int, float))
                                                       and v > 0):
                raise ParameterError(f"{name} must be > 0, 'auto' or None; got {v!r}")
        b = self.backtracks
        if isinstance(b, bool) or not isinstance(b, int) or b < 0:
            raise ParameterError(f"backtracks must be an integer ≥ 0; got {b!r}")

    @classmethod
    def none(cls) -> Safeguards:
        """Only finiteness and ``max_abs_theta`` (the behaviour before safeguards existed)."""
        return cls(stabilizable=False, max_spectral_radius=None, max_growth=None,
                   backtracks=0, on_reject="raise")

    def replace(self, **changes: Any) -> Safeguards:
        """Return a copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def bind(self, theta: ParamSet, mpc: Any) -> BoundSafeguards:
        """Resolve ``"auto"`` limits, bounds and the trust radius for a run from ``theta``."""
        return BoundSafeguards(self, theta, mpc)


class BoundSafeguards:
    """:class:`Safeguards` resolved for one θ layout and scheme (see :meth:`Safeguards.bind`)."""

    def __init__(self, spec: Safeguards, theta: ParamSet, mpc: Any) -> None:
        self.spec = spec
        self.theta0 = theta
        self.mpc = mpc
        self.labels = theta.labels()
        n = theta.n_learnable
        self.lower = self.upper = None
        if spec.bounds:
            self.lower, self.upper = bound_vectors(theta, spec.bounds)
        self.absolute = None
        if spec.trust_region is not None:
            ab = spec.trust_absolute
            self.absolute = (spec.trust_region * field_scales(theta) if ab is None
                             else np.broadcast_to(np.asarray(ab, float), (n,)).copy())
        self.model = has_model(theta) and (spec.stabilizable or spec.max_spectral_radius
                                           is not None or spec.max_growth is not None)
        self.rho_max = self.growth_max = None
        if self.model:
            A = np.asarray(theta.values["A"], float)
            B = np.asarray(theta.values["B"], float)
            r = spec.max_spectral_radius
            self.rho_max = max(1.5, 1.5 * _spectral_radius(A)) if r == "auto" else r
            g = spec.max_growth
            Ac, N = _condensed_model(mpc, A, B)
            if g == "auto":
                g = max(1e6, 100.0 * float(_growth(Ac[None], N)[0])) if Ac is not None else None
            self.growth_max = g

    @property
    def shapes_step(self) -> bool:
        """Whether the trust region or bounds may change a step."""
        return self.absolute is not None or self.lower is not None

    def shape(self, vec: Array, step: Array) -> tuple[Array, list[tuple[str, int, float, float]]]:
        """Apply the trust region and the bounds to ``step``; return it and what acted."""
        acted: list[tuple[str, int, float, float]] = []
        if self.absolute is not None:
            r = trust_radius(vec, self.spec.trust_region, self.absolute)
            over = np.abs(step) > r
            if over.any():
                i = int(np.argmax(np.where(over, np.abs(step) / r, 0.0)))
                acted.append(("trust_region", i, float(abs(step[i])), float(r[i])))
                step = np.clip(step, -r, r)
        if self.lower is not None:
            new = vec + step
            cl = np.clip(new, self.lower, self.upper)
            if not np.array_equal(cl, new):
                i = int(np.argmax(np.abs(cl - new)))
                acted.append(("bounds", i, float(new[i]),
                              float(self.lower[i] if new[i] < self.lower[i] else self.upper[i])))
                step = cl - vec
        return step, acted

    def check(self, theta: ParamSet) -> ModelCheck:
        """Run the model checks on a candidate θ."""
        if not self.model:
            return ModelCheck(True, "", 0.0, 0.0, "")
        return check_model(theta, self.mpc, max_spectral_radius=self.rho_max,
                           max_growth=self.growth_max, stabilizable=self.spec.stabilizable)

    @property
    def active(self) -> bool:
        """Whether any check beyond finiteness and ``max_abs_theta`` is in force."""
        return self.model or self.shapes_step

    def _stacks(self, rows: Array) -> tuple[Array, Array]:
        """Return the ``A`` and ``B`` of every flat θ in ``rows``."""
        th = self.theta0
        out = {}
        for name in ("A", "B"):
            base = np.asarray(th.values[name], dtype=float)
            out[name] = np.broadcast_to(base, (rows.shape[0], *base.shape)).copy()
        for k, i, j, shape, _, mask in th.layout()[1]:
            if k in out:
                if mask is None:
                    out[k] = rows[:, i:j].reshape(rows.shape[0], *shape).copy()
                else:
                    out[k][:, mask] = rows[:, i:j]
        return out["A"], out["B"]

    def first_refused(self, start: Array, rows: Array) -> int | None:
        """Return the index of the first θ in ``rows`` that a safeguard would change or refuse.

        ``rows[k]`` is the flat θ after step ``k`` of a block that started at ``start`` (the
        compiled loop's output); None if every step passes unchanged.
        """
        if not self.active or rows.shape[0] == 0:
            return None
        prev = np.vstack([start[None], rows[:-1]])
        bad = np.zeros(rows.shape[0], dtype=bool)
        if self.absolute is not None:
            r = trust_radius(prev, self.spec.trust_region, self.absolute)
            bad |= (np.abs(rows - prev) > r).any(axis=1)
        if self.lower is not None:
            bad |= ((rows < self.lower) | (rows > self.upper)).any(axis=1)
        if self.model:
            A, B = self._stacks(rows)
            code = _verdicts(A, B, self.mpc, self.rho_max, self.growth_max,
                             self.spec.stabilizable, 1e-7)[0]
            bad |= code != 0
        hit = np.flatnonzero(bad)
        return int(hit[0]) if hit.size else None
