r"""Scenario-tree linear MPC: the scheme of section "Robust NMPC Using Scenario Trees".

The paper (``sec:Tree``) reads a scenario tree as a stochastic model with a discrete
distribution, ``P[ŝ₊ | s, a] = Σ_i W_i δ(ŝ₊ − f_i(s, a))``, ``W_i ≥ 0``, ``Σ W_i = 1``, and
makes the probabilities ``W_i`` learnable parameters next to the rest of θ. Here the
``N_s`` models are linear, ``f_i(x, u) = A_i x + B_i u + b_i``, each kept for the whole
horizon (one branching at stage 0), and the scheme is the expectation of the scenario costs

.. math::

    V_θ(s) = \min \sum_{i=1}^{N_s} W_i\, J_i(x^i, u^i, σ^i)
    \quad\text{s.t.}\quad x^i_{k+1} = A_i x^i_k + B_i u^i_k + b_i,\; x^i_0 = s,
    \quad u^i_k = u_k \;(k < N_r),

with ``J_i`` the cost of ``eq:param_nmpc:valuefunction`` (``V0``, ``λθ``, the stage, terminal
and slack costs) along scenario ``i``, the relaxed state bounds ``eq:Const:Relaxation`` and the
input bounds imposed in every scenario. Non-anticipativity shares the inputs
``u_0 … u_{N_r−1}`` (``robust_horizon = N_r``; at least ``u_0``, the applied input ``πθ(s)``).
Slacks are per scenario (the expected ℓ1 penalty, ``slacks="per_scenario"``) or shared by all
scenarios (``slacks="shared"``: one ``σ_k`` bounds the violation of every scenario, i.e. the
worst-case penalty). ``Qθ(s, a)`` adds ``u_0 = a`` (``eq:Input:Embedding``).

Parametrisation of the probabilities: **softmax of logits**, ``W = softmax(θ.logits)``. Any
update of the logits keeps ``W`` in the open simplex (``W_i > 0``, ``Σ W_i = 1``), so plain
gradient or Newton steps need no projection; ``W_i = 0`` is not representable (drop the
scenario instead). The softmax is invariant to a common shift of the logits, so the gradient
``∂/∂logits_j = W_j (J_j − Σ_i W_i J_i)`` sums to zero.

Scenario models are offsets of the shared model of θ: ``A_i = A + dA_i``, ``B_i = B + dB_i``,
``b_i = b + db_i`` (:data:`TREE_FIELDS`). Learning ``A, B, b`` moves all scenarios together
(as in the paper's θ); the spread ``dA, dB, db`` may be learned as well.

The QP keeps the structure of :mod:`lqmpc.qp`: both builders assemble the tree from the
nominal builder's per-scenario data (so one scenario gives the nominal QP number for number),
with variables ``[u_0..u_{N_r−1} (shared), u^1_{N_r..N−1}, …, u^{N_s}_{N_r..N−1}, σ, (x^1, …,
x^{N_s} in the sparse form)]``. The sparse form has a fixed sparsity pattern (OSQP value
updates, warm starts), the condensed form eliminates each scenario's states (DAQP).

Multipliers (``eq:NMPCQgradient``): every scenario keeps the sign conventions of
:class:`lqmpc.qp.Structured`; ``χ^i``, ``μ^i`` are the multipliers of scenario ``i``'s own
dynamics and bounds in the Lagrangian ``Σ_i W_i J_i + Σ_i χ^{iᵀ}(f_i − x^i_+) + …`` (they are
*not* divided by ``W_i``). The bound on a shared input or a shared slack is one constraint;
its multiplier is repeated in every scenario's record. The stage-0 bound multipliers (closed
form, ``x_0 = s``) are split as ``W_i μ_0``.

Learning the tree (measured)
----------------------------
``python benchmarks/bench_tree.py --learning --steps 20000 --seeds 1,2,3,4,5 --alphas 1e-5``
runs on-policy Q-learning (``eq:Qlearning:OnPolicy``, SGD) of the nominal scheme, of the tree
of :func:`paper_tree_mpc` (uniform ``W`` on ``e ∈ {−0.1, −0.05, 0}``) and of the same tree
with ``W = (0.02, 0.08, 0.9)`` (underestimates the noise), then runs the start and learned θ
greedily on the same evaluation noise (1000 steps; cost = mean stage cost, viol = steps with
``x₁ < 0``). Means over the 5 seeds:

=========================  ==============  ==================  =====================
scheme                     start           learned, no         learned, ε-greedy
                                           exploration         (``--epsilon 0.2``)
=========================  ==============  ==================  =====================
nominal                    1.732 (517)     0.0365 (1.4)        0.0369 (9.6)
tree, uniform W            0.0367 (0)      0.0388 (0)          **0.0310 (0)**
tree, misweighted W        0.0862 (57)     0.0329 (10.8)       0.0317 (0.2)
=========================  ==============  ==================  =====================

* **Exploration is what makes Q-learning improve the tree.** Without it ``a = πθ(s)`` at
  every step, so ``Qθ(s, a) = Vθ(s)`` and the TD error carries no information on how ``Q``
  depends on the action; Q-learning then fits ``Vθ`` along the closed loop, mostly through a
  more pessimistic ``b`` (first entry → −0.004), and the well-weighted tree drifts *up*:
  0.0367 → 0.0388 (+6 %, all 5 seeds); +1.5 % with the paper's α = 1e-6 over 5·10⁴ steps,
  +6 % with ``H_l, H_Vf`` learnable too, +43 % with the LSTD rule (α = 5e-3, 5000 steps),
  worse with DPG as well; learning only ``V0, x̲, x̄, f, W`` leaves it unchanged (1–3 seeds
  each). With ε-greedy exploration (``a = sat(πθ(s) + e)`` in 20 % of the
  steps, ``e ~ N(0, 0.3²)``; ``--epsilon 0.2 --explore-scale 0.3``) the learned tree is
  better than its start on 5 of 5 seeds (0.0367 → 0.0310, −15 %; per seed 0.0307, 0.0312,
  0.0315, 0.0314, 0.0301), better than the nominal scheme learned the same way on 5 of 5
  (0.0323 … 0.0428), and without violations (the nominal scheme: 0, 17, 1, 18, 12). It
  learns to be less conservative: the first entry of ``b`` rises by ≈ 0.016 and ``x̲₁`` falls
  by ≈ 0.007 (the misweighted tree moves the other way, ≈ −0.016 and +0.016). For scale: the
  tree with the *real* ``A, B`` reaches 0.029.
* The scenario probabilities barely move at these step sizes (``W`` changes by < 1e-4:
  ``∂Q/∂logits`` is small, the scenarios differ by ``b`` only); the misweighted tree
  improves through ``b``, ``B``, ``f`` and the bounds, not by re-learning ``W``.

Examples
--------
>>> from lqmpc.tree import paper_tree_mpc
>>> mpc, theta = paper_tree_mpc()
>>> theta.W
array([0.33333333, 0.33333333, 0.33333333])
>>> sol = mpc.value([0.1, 0.15], theta)
>>> sol.success, mpc.grad_theta(sol).flatten().shape == (theta.n_learnable,)
(True, True)
>>> bool(abs(theta.W @ mpc.scenario_costs(sol) - sol.value) < 1e-12)  # V = Σ W_i J_i
True
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from .core.validation import as_vector, check_choice
from .exceptions import DifferentiationError, DimensionError, OptionError, ParameterError
from .mpc import (
    LinearMPC,
    MPCSolution,
    _check_differentiable,
    _kkt_sensitivity,
    _to_sparse_pd,
)
from .qp import CondensedBuilder, QPData, SparseBuilder, Structured, _Common
from .theta import _SYMMETRIC, THETA_FIELDS, Theta, _check_field, _readonly, theta_shapes

__all__ = [
    "TREE_FIELDS",
    "SLACK_MODES",
    "softmax",
    "tree_shapes",
    "TreeTheta",
    "TreeStructured",
    "TreeMPC",
    "TreeSparseBuilder",
    "TreeCondensedBuilder",
    "paper_tree_mpc",
    "PAPER_TREE_NOISE",
]

Array = NDArray[np.float64]

#: θ fields of the scenario tree, in canonical order (after :data:`lqmpc.THETA_FIELDS`).
TREE_FIELDS: dict[str, str] = {
    "logits": "scenario logits; the probabilities are W = softmax(logits)",
    "dA": "per-scenario offset of A: A_i = A + dA[i]",
    "dB": "per-scenario offset of B: B_i = B + dB[i]",
    "db": "per-scenario offset of b: b_i = b + db[i]",
}
_ALL_FIELDS = (*THETA_FIELDS, *TREE_FIELDS)

#: Slack modes of :class:`TreeMPC`.
SLACK_MODES = ("per_scenario", "shared")

#: Noise levels e of the preset's scenarios ``b_i = b + [e_i, 0]`` (the plant's e ∈ [−0.1, 0]).
PAPER_TREE_NOISE = (-0.1, -0.05, 0.0)


def softmax(logits: ArrayLike) -> Array:
    """Return ``W = exp(l − max l) / Σ exp(l − max l)`` (the probabilities of the scenarios)."""
    lg = np.asarray(logits, dtype=float)
    e = np.exp(lg - lg.max())
    return e / e.sum()


def tree_shapes(nx: int, nu: int, n_scenarios: int) -> dict[str, tuple[int, ...]]:
    """Return the shape of every tree field for ``n_scenarios`` scenarios."""
    ns = n_scenarios
    return {"logits": (ns,), "dA": (ns, nx, nx), "dB": (ns, nx, nu), "db": (ns, nx)}


def _tree_learnable(learnable: Iterable[str]) -> tuple[str, ...]:
    if isinstance(learnable, str):
        learnable = (learnable,)
    names = tuple(learnable)
    unknown = set(names) - set(_ALL_FIELDS)
    if unknown:
        raise ParameterError(
            f"learnable names unknown θ field(s) {sorted(unknown)}; known: {list(_ALL_FIELDS)}"
        )
    return tuple(k for k in _ALL_FIELDS if k in names)


def _check_W(W: ArrayLike, ns: int | None) -> Array:
    """Validate probabilities (shape, sign, sum, strict positivity) and return them."""
    arr = np.asarray(W, dtype=float) if not np.isscalar(W) else np.array([float(W)])
    if arr.ndim != 1:
        raise DimensionError(f"W must be a vector of probabilities; got shape {arr.shape}")
    if ns is not None and arr.shape[0] != ns:
        raise DimensionError(
            f"W must have length {ns} (one probability per scenario); got {arr.shape[0]}"
        )
    if not np.all(np.isfinite(arr)):
        raise ParameterError("W must be finite; it contains NaN or inf")
    neg = np.flatnonzero(arr < 0)
    if neg.size:
        raise ParameterError(f"W must be ≥ 0; got W[{neg[0]}] = {arr[neg[0]]:g}")
    total = float(arr.sum())
    if abs(total - 1.0) > 1e-9:
        raise ParameterError(f"W must sum to 1; got sum {total:.12g}")
    zero = np.flatnonzero(arr == 0)
    if zero.size:
        raise ParameterError(
            f"W[{zero[0]}] = 0: the softmax parametrisation of W covers the open simplex "
            "(W > 0) only; remove that scenario instead"
        )
    return arr / total


def _check_tree_field(name: str, value: ArrayLike, shape: tuple[int, ...]) -> Array:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        meaning = {"logits": "(n_scenarios,)", "dA": "(n_scenarios, nx, nx)",
                   "dB": "(n_scenarios, nx, nu)", "db": "(n_scenarios, nx)"}[name]
        raise DimensionError(f"{name} must have shape {shape} {meaning}; got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"θ field {name} must be finite; it contains NaN or inf")
    return _readonly(arr)


def _infer_ns(n_scenarios: int | None, given: Mapping[str, Any]) -> int:
    """Return the number of scenarios: ``n_scenarios`` or the given fields' first axis."""
    found: dict[str, int] = {}
    for name, val in given.items():
        if val is None:
            continue
        arr = np.asarray(val, dtype=float)
        if arr.ndim == 0:
            raise DimensionError(f"{name} must have a leading scenario axis; got a scalar")
        found[name] = int(arr.shape[0])
    if n_scenarios is not None:
        if int(n_scenarios) != n_scenarios or n_scenarios < 1:
            raise ParameterError(f"n_scenarios must be a positive integer; got {n_scenarios!r}")
        ns = int(n_scenarios)
    elif found:
        ns = next(iter(found.values()))
    else:
        raise ParameterError("give n_scenarios, or one of W, logits, dA, dB, db")
    for name, k in found.items():
        if k != ns and name in ("W", "logits") and n_scenarios is not None:
            raise DimensionError(
                f"{name} must have length {ns} (one entry per scenario); got {k}"
            )
        if k != ns:
            what = "n_scenarios" if n_scenarios is not None else next(iter(found))
            raise DimensionError(
                f"{name} has {k} scenario(s) along its first axis; {what} says {ns}"
            )
    return ns


@dataclasses.dataclass(frozen=True, eq=False)
class TreeTheta(Theta):
    """θ of the scenario-tree scheme: every :class:`~lqmpc.Theta` field plus :data:`TREE_FIELDS`.

    A drop-in :class:`~lqmpc.Theta` (the learning agents only use ``flatten``/``unflatten``,
    ``labels``, ``n_learnable``): the learnable fields may include ``logits`` (the scenario
    probabilities ``W = softmax(logits)``) and the per-scenario model offsets ``dA``, ``dB``,
    ``db``. :meth:`flatten` concatenates the learnable fields in the canonical order of
    :data:`lqmpc.THETA_FIELDS` followed by :data:`TREE_FIELDS`.

    Examples
    --------
    >>> import numpy as np
    >>> th = TreeTheta.create(2, 1, W=[0.5, 0.5], db=[[-0.1, 0.0], [0.0, 0.0]],
    ...                       A=np.eye(2), learnable=("b", "logits"))
    >>> th.n_scenarios, th.W
    (2, array([0.5, 0.5]))
    >>> th.unflatten([0.0, 0.0, np.log(3.0), 0.0]).W
    array([0.75, 0.25])
    """

    def __post_init__(self) -> None:
        if set(self.values) != set(_ALL_FIELDS):
            raise ParameterError("TreeTheta.values must hold every field of THETA_FIELDS and "
                                 "TREE_FIELDS")
        ns = self.values["logits"].shape[0]
        for name, shape in tree_shapes(self.nx, self.nu, ns).items():
            if self.values[name].shape != shape:
                raise DimensionError(
                    f"θ field {name} must have shape {shape}; got {self.values[name].shape}"
                )
        object.__setattr__(self, "learnable", _tree_learnable(self.learnable))

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(  # type: ignore[override]
        cls,
        nx: int,
        nu: int,
        *,
        n_scenarios: int | None = None,
        W: ArrayLike | None = None,
        logits: ArrayLike | None = None,
        dA: ArrayLike | None = None,
        dB: ArrayLike | None = None,
        db: ArrayLike | None = None,
        learnable: Iterable[str] = (),
        **fields: ArrayLike,
    ) -> TreeTheta:
        """Create a tree θ; missing fields are zero, the default ``W`` is uniform.

        Parameters
        ----------
        nx, nu : int
            State and input dimensions.
        n_scenarios : int, optional
            ``N_s``; inferred from ``W``/``logits``/``dA``/``dB``/``db`` when omitted.
        W : array_like, optional
            Probabilities, shape ``(N_s,)``, ``W_i > 0``, ``Σ W_i = 1`` (stored as
            ``logits = log W``). Exclusive with ``logits``.
        logits : array_like, optional
            Logits, shape ``(N_s,)``.
        dA, dB, db : array_like, optional
            Scenario offsets, shapes ``(N_s, nx, nx)``, ``(N_s, nx, nu)``, ``(N_s, nx)``.
        learnable : iterable of str
            Learnable fields (from :data:`lqmpc.THETA_FIELDS` and :data:`TREE_FIELDS`).
        **fields
            The :class:`~lqmpc.Theta` fields (``A``, ``B``, ``H_l``, …).

        Raises
        ------
        DimensionError
            A field of the wrong shape, or scenario counts that disagree.
        ParameterError
            ``W`` negative, zero, not summing to 1, or given together with ``logits``.
        """
        base = Theta.create(nx, nu, **fields)
        return cls.from_theta(base, n_scenarios=n_scenarios, W=W, logits=logits, dA=dA,
                              dB=dB, db=db, learnable=learnable)

    @classmethod
    def from_theta(
        cls,
        theta: Theta,
        *,
        n_scenarios: int | None = None,
        W: ArrayLike | None = None,
        logits: ArrayLike | None = None,
        dA: ArrayLike | None = None,
        dB: ArrayLike | None = None,
        db: ArrayLike | None = None,
        learnable: Iterable[str] | None = None,
    ) -> TreeTheta:
        """Extend a nominal θ with scenarios (see :meth:`create` for the arguments).

        ``learnable`` defaults to ``theta.learnable`` (add ``"logits"`` to learn ``W``).
        """
        if not isinstance(theta, Theta):
            raise ParameterError(f"theta must be a lqmpc.Theta; got {type(theta).__name__}")
        if W is not None and logits is not None:
            raise ParameterError("give W or logits, not both")
        nx, nu = theta.nx, theta.nu
        ns = _infer_ns(n_scenarios, {"W": W, "logits": logits, "dA": dA, "dB": dB, "db": db})
        shapes = tree_shapes(nx, nu, ns)
        if logits is not None:
            lg = _check_tree_field("logits", np.atleast_1d(np.asarray(logits, float)),
                                   shapes["logits"])
        else:
            Wv = np.full(ns, 1.0 / ns) if W is None else _check_W(W, ns)
            lg = _readonly(np.log(Wv))
        values = {k: theta.values[k] for k in THETA_FIELDS}
        values["logits"] = lg
        for name, val in (("dA", dA), ("dB", dB), ("db", db)):
            values[name] = (_readonly(np.zeros(shapes[name])) if val is None
                            else _check_tree_field(name, val, shapes[name]))
        learn = theta.learnable if learnable is None else learnable
        return cls(nx, nu, values, _tree_learnable(learn))

    # ------------------------------------------------------------------ access
    @property
    def n_scenarios(self) -> int:
        """Number of scenarios ``N_s``."""
        return int(self.values["logits"].shape[0])

    @property
    def W(self) -> Array:  # noqa: N802 - the paper's symbol
        """Scenario probabilities ``softmax(logits)``."""
        return softmax(self.values["logits"])

    @property
    def base(self) -> Theta:
        """The nominal :class:`~lqmpc.Theta` (shared model, costs, bounds; its learnable part)."""
        vals = {k: self.values[k] for k in THETA_FIELDS}
        return Theta(self.nx, self.nu, vals, tuple(k for k in self.learnable
                                                   if k in THETA_FIELDS))

    def scenario_model(self, i: int) -> tuple[Array, Array, Array]:
        """``(A_i, B_i, b_i)`` of scenario ``i``."""
        v = self.values
        return v["A"] + v["dA"][i], v["B"] + v["dB"][i], v["b"] + v["db"][i]

    def scenario_theta(self, i: int) -> Theta:
        """Nominal θ of scenario ``i`` (the shared fields with the model ``(A_i, B_i, b_i)``)."""
        vals = {k: self.values[k] for k in THETA_FIELDS}
        vals["A"], vals["B"], vals["b"] = self.scenario_model(i)
        return Theta(self.nx, self.nu, vals, ())

    def __repr__(self) -> str:
        learn = ", ".join(
            f"{k}={np.array2string(self.values[k], precision=4)}" for k in self.learnable
        )
        w = np.array2string(self.W, precision=4)
        return (f"TreeTheta(nx={self.nx}, nu={self.nu}, n_scenarios={self.n_scenarios}, "
                f"W={w}, learnable: {learn})")

    def replace(  # type: ignore[override]
        self, *, learnable: Iterable[str] | None = None, W: ArrayLike | None = None,
        **fields: ArrayLike,
    ) -> TreeTheta:
        """Return a copy with some fields (tree fields, ``W``, ``learnable``) replaced."""
        unknown = set(fields) - set(_ALL_FIELDS)
        if unknown:
            raise ParameterError(f"unknown θ field(s) {sorted(unknown)}")
        if W is not None:
            if "logits" in fields:
                raise ParameterError("give W or logits, not both")
            fields["logits"] = np.log(_check_W(W, self.n_scenarios))
        shapes = theta_shapes(self.nx, self.nu)
        tshapes = tree_shapes(self.nx, self.nu, self.n_scenarios)
        values = dict(self.values)
        for name, val in fields.items():
            if name in TREE_FIELDS:
                values[name] = _check_tree_field(name, val, tshapes[name])
            else:
                values[name] = _check_field(name, val, shapes[name], self.nx, self.nu)
        learn = self.learnable if learnable is None else _tree_learnable(learnable)
        return TreeTheta(self.nx, self.nu, values, learn)

    def unflatten(self, vector: ArrayLike) -> TreeTheta:
        """Inverse of :meth:`flatten` (symmetric fields symmetrised, as in ``Theta``)."""
        vec = as_vector(vector, "vector", self.n_learnable, context="(Theta.n_learnable)")
        values = dict(self.values)
        i = 0
        for k in self.learnable:
            shape = self.values[k].shape
            n = self.values[k].size
            arr = vec[i : i + n].reshape(shape)
            if k in _SYMMETRIC:
                arr = 0.5 * (arr + arr.T)
            values[k] = _readonly(arr)
            i += n
        return TreeTheta(self.nx, self.nu, values, self.learnable)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python representation (lists), e.g. for JSON."""
        d = super().to_dict()
        d["n_scenarios"] = self.n_scenarios
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TreeTheta:
        """Inverse of :meth:`to_dict`."""
        vals = dict(data["values"])
        tree = {k: vals.pop(k) for k in TREE_FIELDS}
        return cls.create(int(data["nx"]), int(data["nu"]), learnable=data["learnable"],
                          **tree, **vals)

    def allclose(self, other: Theta, *, rtol: float = 1e-12, atol: float = 0.0) -> bool:
        """Whether every field (tree fields included) of ``other`` is close to this one's."""
        if not isinstance(other, TreeTheta) or other.n_scenarios != self.n_scenarios:
            return False
        return all(
            np.allclose(self.values[k], other.values[k], rtol=rtol, atol=atol)
            for k in _ALL_FIELDS
        )


# ====================================================================== structured solution


@dataclasses.dataclass
class TreeStructured:
    """Primal-dual solution of the tree: one :class:`lqmpc.qp.Structured` per scenario.

    Attributes
    ----------
    scenarios : tuple of Structured
        Scenario ``i``'s states, inputs (shared stages repeated), slacks and multipliers,
        in the conventions of :class:`~lqmpc.qp.Structured` (multipliers of the weighted
        tree Lagrangian, see the module docstring).
    W : ndarray, shape (N_s,)
        The probabilities the problem was solved with.
    robust_horizon : int
        Number of shared inputs ``N_r``.
    """

    scenarios: tuple[Structured, ...]
    W: Array
    robust_horizon: int

    def stack(self, name: str) -> Array:
        """Return field ``name`` of every scenario stacked on a leading axis (``(N_s, ...)``)."""
        return np.stack([getattr(sc, name) for sc in self.scenarios])

    def _mean(self, name: str) -> Array:
        return np.tensordot(self.W, self.stack(name), axes=1)

    @property
    def x(self) -> Array:
        """Expected predicted states ``Σ_i W_i x^i``, shape (N+1, nx)."""
        return self._mean("x")

    @property
    def u(self) -> Array:
        """Expected input plan ``Σ_i W_i u^i``, shape (N, nu) (the shared part is exact)."""
        return self._mean("u")

    @property
    def sigma(self) -> Array:
        """Expected slacks ``Σ_i W_i σ^i``, shape (N+1, nx)."""
        return self._mean("sigma")

    @property
    def zeta(self) -> Array:
        """Multiplier of ``u_0 = a`` (zero for Vθ)."""
        return self.scenarios[0].zeta


# ====================================================================== builders


class _TreeBuilder(_Common):
    """Bookkeeping shared by both tree builders.

    ``vmap[i]`` maps the variables of the nominal QP of scenario ``i`` to the tree's,
    ``rmap[i]`` its general rows. ``n_sigma_1`` is one scenario's number of slacks. The
    inherited ``vectors``/``stage0``/``bounds_offsets`` of :class:`lqmpc.qp._Common` apply
    unchanged (the first ``nu`` variables are the shared ``u_0``).
    """

    nominal: Any

    def _layout(self, mpc: TreeMPC, nominal) -> None:
        self.nominal = nominal
        nu, N = self.nu, self.N
        ns, Nr = mpc.n_scenarios, mpc.robust_horizon
        self.ns, self.Nr = ns, Nr
        self.shared_slacks = mpc.slacks == "shared"
        n1 = nominal.n_sigma
        self.n_sigma_1 = n1
        self.n_u = Nr * nu + ns * (N - Nr) * nu
        self.n_sigma = n1 if self.shared_slacks else ns * n1
        self.n_bounded = self.n_u + self.n_sigma
        groups = 1 if self.shared_slacks else ns
        self.w_lin = np.tile(nominal.w_lin, groups)
        self.w_quad = np.tile(nominal.w_quad, groups)
        tail = (N - Nr) * nu
        self.umap = []
        self.smap = []
        for i in range(ns):
            um = np.empty(N * nu, dtype=int)
            um[: Nr * nu] = np.arange(Nr * nu)
            um[Nr * nu :] = Nr * nu + i * tail + np.arange(tail)
            self.umap.append(um)
            off = 0 if self.shared_slacks else i * n1
            self.smap.append(self.n_u + off + np.arange(n1))

    def input_bounds(self) -> tuple[Array, Array]:
        """Return the bounds of the tree's input variables (shared, then the tails)."""
        k = self.n_u // self.nu
        return np.tile(self.mpc.u_lb, k), np.tile(self.mpc.u_ub, k)

    def _bounds(self) -> tuple[Array, Array]:
        lbu, ubu = self.input_bounds()
        lb = np.concatenate([lbu, np.zeros(self.n_sigma)])
        ub = np.concatenate([ubu, np.full(self.n_sigma, np.inf)])
        return lb, ub

    def scenario_data(self, theta: TreeTheta) -> list[QPData]:
        """Return the nominal QP data of every scenario (``θ`` with the scenario's model)."""
        return [self.nominal.assemble(theta.scenario_theta(i)) for i in range(self.ns)]

    def recover(self, data: QPData, theta: TreeTheta, s: Array, z: Array, y: Array,
                is_q: bool) -> TreeStructured:
        """Per-scenario primal-dual solutions from the tree QP's ``z`` and ``y``.

        Each scenario is recovered by the nominal builder from its slice of ``(z, y)``;
        the duals are divided by ``W_i`` first and the multipliers multiplied back, so that the
        condensed form's adjoint recursion (which uses the unweighted cost) gives the
        multipliers of the weighted Lagrangian.
        """
        W = data.extra["W"]
        nb = self.n_bounded
        yb, yg = y[:nb], y[nb:]
        scen_data = data.extra["scenarios"]
        out = []
        for i in range(self.ns):
            vm = self.vmap[i]
            zi = z[vm]
            nb1 = self.nominal.n_bounded
            yi = np.concatenate([yb[vm[:nb1]], yg[self.rmap[i]]]) / W[i]
            pd = self.nominal.recover(scen_data[i], theta.scenario_theta(i), s, zi, yi, is_q)
            for name in ("chi", "mu_lb", "mu_ub", "nu_lb", "nu_ub", "zeta", "mu_sigma"):
                setattr(pd, name, W[i] * getattr(pd, name))
            out.append(pd)
        return TreeStructured(tuple(out), W.copy(), self.Nr)


class TreeSparseBuilder(_TreeBuilder):
    """Sparse tree QP: every scenario's states kept, block structure, fixed sparsity pattern.

    Variables ``[u_shared, u^1_tail, …, u^{N_s}_tail, σ, x^1_{1..N}, …, x^{N_s}_{1..N}]``;
    general rows: the dynamics of every scenario (equalities), then the lower state-bound
    rows of every scenario, then the upper ones. ``P`` (upper triangle) and ``C`` are
    summed/stacked from the nominal :class:`lqmpc.qp.SparseBuilder` data of each scenario
    into a pattern fixed at construction (scenarios sharing ``u_k`` add into one block).
    """

    form = "sparse"

    def __init__(self, mpc: TreeMPC) -> None:
        super().__init__(mpc)
        nominal = SparseBuilder(mpc)
        self._layout(mpc, nominal)
        nx, N, ns, n1 = self.nx, self.N, self.ns, self.n_sigma_1
        self.ix0 = self.n_bounded
        self.n = self.n_bounded + ns * N * nx
        self.m = ns * N * nx + 2 * ns * n1
        self.vmap, self.rmap = [], []
        for i in range(ns):
            xm = self.ix0 + i * N * nx + np.arange(N * nx)
            self.vmap.append(np.concatenate([self.umap[i], self.smap[i], xm]))
            self.rmap.append(np.concatenate([
                i * N * nx + np.arange(N * nx),
                ns * N * nx + i * n1 + np.arange(n1),
                ns * N * nx + ns * n1 + i * n1 + np.arange(n1),
            ]))
        self._P_pat, self._P_slots = self._pattern(nominal._P_pattern, self.n, self.n,
                                                   upper=True)
        self._C_pat, self._C_slots = self._pattern(nominal._C_pattern, self.m, self.n,
                                                   upper=False)

    def _pattern(self, nom: sp.csc_matrix, nrows: int, ncols: int, upper: bool):
        """Tree CSC pattern of the lifted nominal patterns, and each scenario's slots."""
        r0 = nom.indices
        c0 = np.repeat(np.arange(nom.shape[1]), np.diff(nom.indptr))
        keys = []
        for i in range(self.ns):
            c = self.vmap[i][c0]
            r = self.vmap[i][r0] if upper else self.rmap[i][r0]
            if upper:
                r, c = np.minimum(r, c), np.maximum(r, c)
            keys.append(c.astype(np.int64) * nrows + r)
        uniq = np.unique(np.concatenate(keys))
        rows = (uniq % nrows).astype(np.int32)
        cols = uniq // nrows
        indptr = np.zeros(ncols + 1, dtype=np.int32)
        np.add.at(indptr, cols + 1, 1)
        indptr = np.cumsum(indptr).astype(np.int32)
        pat = sp.csc_matrix((np.zeros(uniq.size), rows, indptr), shape=(nrows, ncols))
        slots = [np.searchsorted(uniq, k) for k in keys]
        return pat, slots

    def assemble(self, theta: TreeTheta, W: Array | None = None) -> QPData:
        """Per-θ values (``W`` overrides ``theta.W``: the data are affine in ``W``)."""
        W = theta.W if W is None else np.asarray(W, dtype=float)
        scen = self.scenario_data(theta)
        nx, n, m = self.nx, self.n, self.m
        nnzP = self._P_pat.nnz
        Pdata = np.zeros(nnzP)
        Cdata = np.empty(self._C_pat.nnz)
        q0 = np.zeros(n)
        Qs = np.zeros((n, nx))
        l0 = np.empty(m)
        u0 = np.empty(m)
        Ls = np.empty((m, nx))
        c0 = 0.0
        cs = np.zeros(nx)
        Css = np.zeros((nx, nx))
        for i, d in enumerate(scen):
            Pdata += np.bincount(self._P_slots[i], weights=W[i] * d.P.data, minlength=nnzP)
            Cdata[self._C_slots[i]] = d.C.data
            vm, rm = self.vmap[i], self.rmap[i]
            np.add.at(q0, vm, W[i] * d.q0)
            np.add.at(Qs, vm, W[i] * d.Qs)
            l0[rm], u0[rm], Ls[rm] = d.l0, d.u0, d.Ls
            c0 += W[i] * d.c0
            cs += W[i] * d.cs
            Css += W[i] * d.Css
        P = sp.csc_matrix((Pdata, self._P_pat.indices, self._P_pat.indptr), shape=(n, n))
        C = sp.csc_matrix((Cdata, self._C_pat.indices, self._C_pat.indptr), shape=(m, n))
        lb, ub = self._bounds()
        return QPData(P, C, q0, Qs, l0, u0, Ls, lb, ub, float(c0), cs, Css,
                      {"W": W, "scenarios": scen})


class TreeCondensedBuilder(_TreeBuilder):
    """Condensed tree QP: each scenario's states eliminated, variables ``[u_shared, u_tails, σ]``.

    ``P = Σ_i W_i S_iᵀ P_i S_i`` with ``P_i`` the nominal condensed Hessian of scenario ``i``
    (:class:`lqmpc.qp.CondensedBuilder`) and ``S_i`` the selection of its inputs and slacks;
    the state-bound rows of the scenarios are stacked (lower rows of all scenarios, then
    upper). The reduced Hessian must be positive definite (checked by :class:`TreeMPC`).
    """

    form = "condensed"

    def __init__(self, mpc: TreeMPC) -> None:
        super().__init__(mpc)
        nominal = CondensedBuilder(mpc)
        self._layout(mpc, nominal)
        ns, n1 = self.ns, self.n_sigma_1
        self.n = self.n_bounded
        self.m = 2 * ns * n1
        self.vmap = [np.concatenate([self.umap[i], self.smap[i]]) for i in range(ns)]
        self.rmap = [np.concatenate([i * n1 + np.arange(n1), ns * n1 + i * n1 + np.arange(n1)])
                     for i in range(ns)]

    def assemble(self, theta: TreeTheta, W: Array | None = None) -> QPData:
        """Per-θ matrices (``W`` overrides ``theta.W``)."""
        W = theta.W if W is None else np.asarray(W, dtype=float)
        scen = self.scenario_data(theta)
        nx, n, m = self.nx, self.n, self.m
        P = np.zeros((n, n))
        C = np.zeros((m, n))
        q0 = np.zeros(n)
        Qs = np.zeros((n, nx))
        l0 = np.empty(m)
        u0 = np.empty(m)
        Ls = np.empty((m, nx))
        c0 = 0.0
        cs = np.zeros(nx)
        Css = np.zeros((nx, nx))
        for i, d in enumerate(scen):
            vm, rm = self.vmap[i], self.rmap[i]
            P[np.ix_(vm, vm)] += W[i] * d.P
            C[np.ix_(rm, vm)] = d.C
            q0[vm] += W[i] * d.q0
            Qs[vm] += W[i] * d.Qs
            l0[rm], u0[rm], Ls[rm] = d.l0, d.u0, d.Ls
            c0 += W[i] * d.c0
            cs += W[i] * d.cs
            Css += W[i] * d.Css
        lb, ub = self._bounds()
        Puu = P[: self.n_u, : self.n_u]
        return QPData(P, C, q0, Qs, l0, u0, Ls, lb, ub, float(c0), cs, Css,
                      {"W": W, "scenarios": scen, "Puu": Puu})


# ====================================================================== scheme


class TreeMPC(LinearMPC):
    """Scenario-tree linear MPC (``sec:Tree``), a drop-in :class:`~lqmpc.LinearMPC`.

    Solves ``min Σ_i W_i J_i`` over ``N_s`` scenario models with non-anticipative inputs (see
    the module docstring). ``value``, ``action_value``, ``policy``, ``grad_theta`` and
    ``policy_sensitivity`` behave as :class:`~lqmpc.LinearMPC`'s and return
    :class:`~lqmpc.MPCSolution` objects whose ``primal_dual`` is a :class:`TreeStructured`
    (``sol.x``/``sol.u`` are the expected trajectory and plan); θ must be a
    :class:`TreeTheta` with ``n_scenarios`` scenarios. With one scenario the QP is the
    nominal one, number for number.

    Parameters
    ----------
    nx, nu, horizon : int
        As for :class:`~lqmpc.LinearMPC`.
    n_scenarios : int
        Number of scenarios ``N_s ≥ 1`` (fixes the QP's structure).
    robust_horizon : int
        ``N_r`` in ``[1, horizon]``: the inputs ``u_0..u_{N_r−1}`` are shared by all scenarios
        (non-anticipativity); later inputs are per scenario. Default 1.
    slacks : {"per_scenario", "shared"}
        Per-scenario slacks (expected ℓ1 penalty) or one slack per stage for all scenarios
        (worst-case penalty).
    **options
        Every keyword option of :class:`~lqmpc.LinearMPC` except ``prestabilize``.
        ``form="auto"`` picks condensed when the tree has ``≤ 250`` input variables and
        ``≤ 400`` predicted states (from the timings of ``benchmarks/bench_tree.py``).
    """

    _theta_fields = _ALL_FIELDS


    def __init__(
        self,
        nx: int,
        nu: int,
        horizon: int,
        *,
        n_scenarios: int,
        robust_horizon: int = 1,
        slacks: str = "per_scenario",
        **options: Any,
    ) -> None:
        if options.get("prestabilize") not in (None, False):
            raise OptionError("TreeMPC does not support prestabilize (one gain per scenario "
                              "would break the shared inputs); use form='sparse' instead")
        if int(n_scenarios) != n_scenarios or n_scenarios < 1:
            raise ParameterError(f"n_scenarios must be a positive integer; got {n_scenarios!r}")
        if int(horizon) != horizon or horizon < 1:
            raise ParameterError(f"horizon must be a positive integer; got {horizon!r}")
        if (int(robust_horizon) != robust_horizon or not 1 <= robust_horizon <= horizon):
            raise ParameterError(
                f"robust_horizon must be an integer in [1, horizon={horizon}]; "
                f"got {robust_horizon!r}"
            )
        check_choice(slacks, "slacks", SLACK_MODES)
        self.n_scenarios = int(n_scenarios)
        self.robust_horizon = int(robust_horizon)
        self.slacks = slacks
        form = options.pop("form", "auto")
        if form == "auto":
            n_u = (self.robust_horizon + self.n_scenarios * (horizon - self.robust_horizon)) * nu
            # measured (benchmarks/bench_tree.py, N = 10): condensed/DAQP is 4-7x faster
            # than sparse/OSQP up to N_s = 8 (233 variables); the nominal rule (60) is too low
            small = n_u <= 250 and self.n_scenarios * horizon * nx <= 400
            form = "condensed" if small else "sparse"
        super().__init__(nx, nu, horizon, form=form, **options)
        self.nominal_builder = self.builder
        self.builder = (TreeCondensedBuilder(self) if self.form == "condensed"
                        else TreeSparseBuilder(self))
        self._sparse_tree: TreeSparseBuilder | None = None

    @classmethod
    def from_mpc(
        cls, mpc: LinearMPC, *, n_scenarios: int, robust_horizon: int = 1,
        slacks: str = "per_scenario", **overrides: Any,
    ) -> TreeMPC:
        """Build the tree version of a nominal scheme (same bounds, weights, flags, tolerances).

        ``form`` and ``solver`` default to ``"auto"`` (re-chosen for the tree's size);
        ``overrides`` replace any option.
        """
        if not isinstance(mpc, LinearMPC):
            raise ParameterError(f"mpc must be a LinearMPC; got {type(mpc).__name__}")
        if mpc.prestabilize is not None:
            raise OptionError("the nominal scheme is prestabilised; TreeMPC does not support it")
        opts: dict[str, Any] = dict(
            gamma=mpc.gamma, u_lb=mpc.u_lb, u_ub=mpc.u_ub, x_lb=mpc.x_lb, x_ub=mpc.x_ub,
            w=mpc.w, w_f=mpc.w_f, w2=mpc.w2, w2_f=mpc.w2_f, constrain_x0=mpc.constrain_x0,
            constrain_stages=mpc.constrain_stages, constrain_terminal=mpc.constrain_terminal,
            discount_f=mpc.discount_f, discount_slack=mpc.discount_slack, form="auto",
            solver="auto", solver_options=mpc.solver_options, tol=mpc.tol, refine=mpc.refine,
        )
        opts.update(overrides)
        return cls(mpc.nx, mpc.nu, mpc.horizon, n_scenarios=n_scenarios,
                   robust_horizon=robust_horizon, slacks=slacks, **opts)

    # ------------------------------------------------------------------ θ helpers
    def default_theta(  # type: ignore[override]
        self, *, learnable: tuple[str, ...] = (), **fields: ArrayLike
    ) -> TreeTheta:
        """Return a :class:`TreeTheta` for this scheme (zeros, uniform W, unless given)."""
        return TreeTheta.create(self.nx, self.nu, n_scenarios=self.n_scenarios,
                                learnable=learnable, **fields)

    def _check_theta(self, theta: Theta) -> TreeTheta:
        if not isinstance(theta, TreeTheta):
            raise ParameterError(
                f"theta must be a lqmpc.tree.TreeTheta; got {type(theta).__name__} "
                "(extend a nominal θ with TreeTheta.from_theta(theta, W=...))"
            )
        super()._check_theta(theta)
        if theta.n_scenarios != self.n_scenarios:
            raise DimensionError(
                f"theta has {theta.n_scenarios} scenario(s); this scheme has "
                f"n_scenarios={self.n_scenarios}"
            )
        return theta

    # ------------------------------------------------------------------ solving
    def _solve_once(self, kind: str, s: ArrayLike, a: Array | None, theta: TreeTheta,
                    warm: bool) -> MPCSolution:
        core = self._solve_core(kind, s, a, theta, warm)
        if isinstance(core, MPCSolution):
            return core
        s_arr, theta, data, vec, raw, z, y = (core.s, core.theta, core.data, core.vec,
                                              core.raw, core.z, core.y)
        res, n_weak, quad, licq, success = core.res, core.n_weak, core.quad, core.licq, \
            core.success
        sigma0, mu_lb0, mu_ub0, cost0, _ = core.stage0
        builder = self.builder
        W = data.extra["W"]
        value = quad + vec.const + float(W.sum()) * cost0
        is_q = kind == "Q"

        def recover(z=z, y=y):
            pd = builder.recover(data, theta, s_arr, z, y, is_q)
            for i, sc in enumerate(pd.scenarios):
                sc.sigma[0] = sigma0
                sc.mu_lb[0] = W[i] * mu_lb0
                sc.mu_ub[0] = W[i] * mu_ub0
            return pd

        if success:
            u0 = z[: self.nu].copy()
        else:
            u0 = np.full(self.nu, np.nan)
            value = float("nan")
        return MPCSolution(
            kind, s_arr, a, theta, float(value), u0, recover,
            "optimal" if success else "inaccurate", bool(success), raw.iterations,
            raw.solve_time, float(res), n_weak, bool(licq),
            self.solver if self.solver != "qpsolvers" else "qpsolvers:clarabel",
            self.form, raw.message, z, y,
        )

    def _failed(self, kind, s, a, theta, status, message, raw=None):
        N, nx, nu = self.horizon, self.nx, self.nu

        def nan(shape):
            return np.full(shape, np.nan)

        scen = tuple(
            Structured(nan((N + 1, nx)), nan((N, nu)), nan((N + 1, nx)), nan((N, nx)),
                       nan((N + 1, nx)), nan((N + 1, nx)), nan((N, nu)), nan((N, nu)),
                       nan(nu), nan((N + 1, nx)))
            for _ in range(self.n_scenarios)
        )
        pd = TreeStructured(scen, theta.W, self.robust_horizon)
        return MPCSolution(
            kind, s, a, theta, float("nan"), np.full(nu, np.nan), pd, status, False,
            raw.iterations if raw else 0, raw.solve_time if raw else 0.0, float("inf"), 0,
            False, self.solver, self.form, message,
        )

    # ------------------------------------------------------------------ gradients
    def scenario_costs(self, solution: MPCSolution) -> Array:
        """Cost ``J_i`` of every scenario at the solution: ``∂Vθ/∂W_i`` (``W`` unconstrained).

        ``Σ_i W_i J_i`` is the optimal value. ``J_i`` holds ``V0``, ``λθ(s)``, the stage,
        terminal and slack costs along scenario ``i`` (a shared slack counts in every
        scenario).
        """
        if not solution.success:
            raise DifferentiationError(
                f"cannot evaluate a failed solve (status {solution.status!r})"
            )
        th = solution.theta
        v = th.values
        pd = solution.primal_dual
        N, nx = self.horizon, self.nx
        g = self.builder.gpow
        df = self.builder.disc_f
        s = solution.s
        b = self.builder
        cost0 = b.stage0(th, s)[3]
        const = float(v["V0"] + 0.5 * s @ v["H_lam"] @ s + v["h_lam"] @ s + v["c_lam"])
        out = np.empty(self.n_scenarios)
        for i, sc in enumerate(pd.scenarios):
            z = np.hstack([sc.x[:N], sc.u])
            stage = 0.5 * np.einsum("ki,ij,kj->k", z, v["H_l"], z) + z @ v["h_l"] + v["c_l"]
            xN = sc.x[N]
            term = 0.5 * xN @ v["H_Vf"] @ xN + v["h_Vf"] @ xN + v["c_Vf"]
            sig = sc.sigma[b._ix_c].ravel()
            slack = b.nominal.w_lin @ sig + 0.5 * (b.nominal.w_quad * sig) @ sig
            out[i] = (const + g[:N] @ stage + df @ (z @ v["f"]) + g[N] * term + slack
                      + cost0)
        del nx
        return out

    def grad_theta(self, solution: MPCSolution, *, allow_subgradient: bool = False
                   ) -> TreeTheta:
        """∇θ Vθ(s) or ∇θ Qθ(s, a) = ∇θ ℒθ(s, y⋆) (``eq:NMPCVgradient``/``eq:NMPCQgradient``).

        The cost fields collect ``Σ_i W_i`` times the nominal terms along each scenario, the
        model fields ``Σ_i`` of the scenario's own multipliers (``∇_A = Σ_i Σ_k χ^i_{k+1}
        x^{iᵀ}_k``, ``∇_{dA_i} = Σ_k χ^i_{k+1} x^{iᵀ}_k``), the bound offsets ``Σ_i Σ_k μ^i_k``,
        and the logits ``W_j (J_j − Σ_i W_i J_i)`` with ``J`` from :meth:`scenario_costs`.

        Returns
        -------
        TreeTheta
            Same ``learnable`` as the solution's θ; ``.flatten()`` gives the learning vector.

        Raises
        ------
        DifferentiationError
            As :meth:`lqmpc.LinearMPC.grad_theta`.
        """
        _check_differentiable(solution, allow_subgradient)
        th = solution.theta
        pd = solution.primal_dual
        N, nx, nu, ns = self.horizon, self.nx, self.nu, self.n_scenarios
        g = self.builder.gpow
        df = self.builder.disc_f
        s = solution.s
        W = pd.W
        Wsum = float(W.sum())
        shapes = theta_shapes(nx, nu)
        grads: dict[str, Array] = {k: np.zeros(sh) for k, sh in shapes.items()}
        grads.update({
            "V0": np.asarray(Wsum), "H_lam": Wsum * 0.5 * np.outer(s, s),
            "h_lam": Wsum * s, "c_lam": np.asarray(Wsum),
            "c_l": np.asarray(Wsum * g[:N].sum()), "c_Vf": np.asarray(Wsum * g[N]),
        })
        tshapes = tree_shapes(nx, nu, ns)
        for k in ("dA", "dB", "db"):
            grads[k] = np.zeros(tshapes[k])
        for i, sc in enumerate(pd.scenarios):
            x, u, chi = sc.x, sc.u, sc.chi
            z = np.hstack([x[:N], u])
            gz = g[:N, None] * z
            grads["H_l"] += W[i] * 0.5 * (gz.T @ z)
            grads["h_l"] += W[i] * gz.sum(axis=0)
            grads["f"] += W[i] * (df @ z)
            grads["H_Vf"] += W[i] * 0.5 * g[N] * np.outer(x[N], x[N])
            grads["h_Vf"] += W[i] * g[N] * x[N]
            gA, gB, gb = chi.T @ x[:N], chi.T @ u, chi.sum(axis=0)
            grads["A"] += gA
            grads["B"] += gB
            grads["b"] += gb
            grads["dA"][i], grads["dB"][i], grads["db"][i] = gA, gB, gb
            grads["x_lb"] += sc.mu_lb.sum(axis=0)
            grads["x_ub"] -= sc.mu_ub.sum(axis=0)
        J = self.scenario_costs(solution)
        grads["logits"] = W * (J - W @ J)
        return TreeTheta(th.nx, th.nu, grads, th.learnable)

    def _sparse_tree_builder(self) -> TreeSparseBuilder:
        if self.form == "sparse":
            return self.builder  # type: ignore[return-value]
        if self._sparse_tree is None:
            self._sparse_tree = TreeSparseBuilder(self)
        return self._sparse_tree

    def _sensitivity(self, sol: MPCSolution) -> Array:
        """d(z_sparse)/dθ_learnable, shape (n_learnable, n_sparse), on the sparse tree QP.

        Used by :meth:`lqmpc.LinearMPC.policy_sensitivity` (``eq:dpolicy_dtheta``). The tree's
        data are affine along every θ coordinate and along ``W`` (not jointly: costs are
        ``W_i`` times cost fields), so the data Jacobian at θ is exact from unit steps; the
        logits enter through ``∂W_i/∂logit_j = W_i (δ_ij − W_j)``.
        """
        sb = self._sparse_tree_builder()
        th: TreeTheta = sol.theta
        data = self._data(th) if self.form == "sparse" else sb.assemble(th)
        vec = sb.vectors(data, sol.s, sol.a)
        is_q = sol.kind == "Q"
        if self.form == "sparse":
            z, y = np.asarray(sol._z), np.asarray(sol._y)
        else:
            z, y = self._to_sparse_tree_pd(sb, sol.primal_dual, is_q)
        # data Jacobian along the learnable coordinates (exact: affine along each)
        base = _flat(data)
        cols = []
        for name in th.learnable:
            if name == "logits":
                W = data.extra["W"]
                dW = []
                for i in range(self.n_scenarios):
                    Wp = W.copy()
                    Wp[i] += 1.0
                    dW.append(_flat(sb.assemble(th, W=Wp)) - base)
                jac = np.diag(W) - np.outer(W, W)  # ∂W_i/∂logit_j
                cols.append(np.column_stack(dW) @ jac)
                continue
            arr = th.values[name]
            for idx in np.ndindex(arr.shape):
                e = np.zeros(arr.shape)
                e[idx] = 1.0
                if name in _SYMMETRIC:
                    e = 0.5 * (e + e.T)
                vals = dict(th.values)
                vals[name] = arr + e
                th_e = TreeTheta(th.nx, th.nu, vals, ())
                cols.append((_flat(sb.assemble(th_e)) - base)[:, None])
        Dl = np.hstack(cols) if cols else np.zeros((base.size, 0))
        nP, nC, n, m, nx = data.P.nnz, data.C.nnz, sb.n, sb.m, self.nx
        offs = np.cumsum([0, nP, nC, n, n * nx, m, m, m * nx])
        return _kkt_sensitivity(sb, data, vec, z, y, sol.s, Dl, offs, self.tol)

    @staticmethod
    def _to_sparse_tree_pd(sb: TreeSparseBuilder, pd: TreeStructured, is_q: bool
                           ) -> tuple[Array, Array]:
        """Primal-dual vectors of the sparse tree QP from a structured tree solution."""
        nb1 = sb.nominal.n_bounded
        z = np.zeros(sb.n)
        y = np.zeros(sb.n_bounded + sb.m)
        for i, sc in enumerate(pd.scenarios):
            zi, yi = _to_sparse_pd(sb.nominal, sc, is_q)
            vm = sb.vmap[i]
            z[vm] = zi
            y[vm[:nb1]] = yi[:nb1]
            y[sb.n_bounded + sb.rmap[i]] = yi[nb1:]
        return z, y


def _flat(d: QPData) -> Array:
    """Every number of the sparse QP data (infinite bounds as 0), for the data Jacobian."""
    return np.concatenate([
        d.P.data, d.C.data, d.q0, d.Qs.ravel(),
        np.where(np.isfinite(d.l0), d.l0, 0.0), np.where(np.isfinite(d.u0), d.u0, 0.0),
        d.Ls.ravel(),
    ])


# ====================================================================== preset


def paper_tree_mpc(
    *,
    noise: ArrayLike = PAPER_TREE_NOISE,
    W: ArrayLike | None = None,
    robust_horizon: int = 1,
    slacks: str = "per_scenario",
    learnable: Iterable[str] | None = None,
    form: str = "auto",
    solver: str = "auto",
    solver_options: dict | None = None,
    **paper_options: Any,
) -> tuple[TreeMPC, TreeTheta]:
    """Build the paper's linear example (``eq:MPC:Example1``) with noise scenarios of ``b``.

    Scenario ``i`` has the model of :func:`lqmpc.examples.paper_linear_mpc` with
    ``b_i = b + [e_i, 0]`` (``db[i] = [e_i, 0]``), ``e = noise`` (default ``{−0.1, −0.05, 0}``,
    the support and mean of the plant's ``e ~ U[−0.1, 0]``), with uniform ``W`` by default.

    Parameters
    ----------
    noise : array_like
        The levels ``e_i`` (one scenario each).
    W : array_like, optional
        Initial probabilities (default uniform).
    robust_horizon, slacks
        See :class:`TreeMPC`.
    learnable : iterable of str, optional
        Default: the paper's θ (``V0, x̲, x̄, b, f, A, B``) and ``logits``.
    form, solver, solver_options
        Options of the tree scheme.
    **paper_options
        Passed to :func:`lqmpc.examples.paper_linear_mpc` (``horizon``, ``gamma``,
        ``variant`` and :class:`~lqmpc.LinearMPC` options such as ``constrain_x0``).

    Returns
    -------
    mpc : TreeMPC
    theta : TreeTheta
    """
    from .examples import PAPER_LEARNABLE, paper_linear_mpc

    e = as_vector(noise, "noise")
    learn = (*PAPER_LEARNABLE, "logits") if learnable is None else tuple(learnable)
    _tree_learnable(learn)
    base_learn = tuple(k for k in learn if k in THETA_FIELDS)
    nominal, theta = paper_linear_mpc(learnable=base_learn, **paper_options)
    mpc = TreeMPC.from_mpc(nominal, n_scenarios=e.size, robust_horizon=robust_horizon,
                           slacks=slacks, form=form, solver=solver,
                           solver_options=solver_options or {})
    db = np.zeros((e.size, nominal.nx))
    db[:, 0] = e
    ttheta = TreeTheta.from_theta(theta, W=W, n_scenarios=e.size, db=db, learnable=learn)
    return mpc, ttheta
