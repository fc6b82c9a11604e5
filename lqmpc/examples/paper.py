"""Ready-made schemes: the paper's linear example (``eq:MPC:Example1``) and its scenario tree.

The real process of the example is :class:`lqmpc.envs.PaperLinearSystem`.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterable
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike

from ..core.validation import as_vector, check_choice, check_gamma
from ..exceptions import OptionError, ParameterError
from ..mpc import THETA_FIELDS, LinearMPC, Theta
from ..mpc.spec import positive_int
from ..tree import TREE_FIELDS, TreeMPC, TreeTheta

__all__ = [
    "paper_linear_mpc",
    "mpcrl_linear_mpc",
    "paper_tree_mpc",
    "PAPER_TREE_NOISE",
    "PAPER_A0",
    "PAPER_B0",
    "PAPER_LEARNABLE",
    "PAPER_W",
    "MPCRL_X_UB0",
]

#: Initial (wrong) model of the paper's linear example.
PAPER_A0 = np.array([[1.0, 0.25], [0.0, 1.0]])
PAPER_B0 = np.array([[0.0312], [0.25]])
#: θ = (V0, x̲, x̄, b, f, A, B) of the paper.
PAPER_LEARNABLE = ("V0", "x_lb", "x_ub", "b", "f", "A", "B")
#: ℓ1 weight w of the state-bound slacks.
PAPER_W = np.array([1e2, 1e2])
#: Initial upper-bound offset x̄ of mpcrl's example (the paper starts from zero).
MPCRL_X_UB0 = np.array([1.0, 0.0])
#: Noise levels e of the tree preset's scenarios ``b_i = b + [e_i, 0]`` (the plant's
#: e ∈ [−0.1, 0]).
PAPER_TREE_NOISE = (-0.1, -0.05, 0.0)


def _check_preset(horizon: Any, gamma: Any, mpc_options: dict) -> tuple[int, float]:
    """Check a preset's ``horizon``, ``gamma`` and :class:`LinearMPC` options before any use.

    Raises
    ------
    ParameterError
        ``horizon`` not a positive integer, ``gamma`` outside (0, 1] (NaN included).
    OptionError
        An option :class:`LinearMPC` does not take.
    """
    horizon = positive_int(horizon, "horizon")
    gamma = check_gamma(gamma)
    known = [p for p in inspect.signature(LinearMPC.__init__).parameters
             if p not in ("self", "nx", "nu", "horizon")]
    unknown = sorted(set(mpc_options) - set(known))
    if unknown:
        raise OptionError(
            f"mpc_options: unknown LinearMPC option(s) {unknown}; known: {', '.join(known)}")
    return horizon, gamma


def _discounted_riccati(A, B, Q, R, gamma):
    """Stabilizing solution of the discounted DARE (scipy on the √γ-scaled pair)."""
    g = np.sqrt(gamma)
    return sla.solve_discrete_are(g * A, g * B, Q, R)


def paper_linear_mpc(
    *,
    horizon: int = 10,
    gamma: float = 0.9,
    variant: str = "paper",
    learnable: tuple[str, ...] = PAPER_LEARNABLE,
    **mpc_options,
) -> tuple[LinearMPC, Theta]:
    """Build the MPC scheme of the paper's linear example (``eq:MPC:Example1``) and its θ.

    As written in the paper::

        min  V0 + γ^N/2 x_Nᵀ S_N x_N + Σ_k fᵀ[x_k; u_k]
             + Σ_k ½ γ^k (‖x_k‖² + ½‖u_k‖² + wᵀ s_k)
        s.t. x_{k+1} = A x_k + B u_k + b,
             [0; −1] + x̲ − s_k ≤ x_k ≤ [1; 1] + x̄ + s_k,   −1 ≤ u_k ≤ 1,   x_0 = s

    with ``w = [100, 100]``, ``γ = 0.9``, ``N = 10`` and ``S_N`` the Riccati matrix of the
    LQR locally equivalent to the MPC (discounted DARE of the initial model with weights
    ``I`` and ``½ I``). Choices where the paper is ambiguous, per ``variant``:

    ``"paper"`` (default)
        Literal reading: the ½ multiplies the slack term as well (ℓ1 weight ``½w = 50``
        in the MPC), ``f`` is not discounted, the bounds apply to ``x_0..x_{N-1}`` (the
        sum's range; no terminal constraint).
    ``"mpcrl"``
        The formulation of mpcrl's example of the same problem, exactly: see
        :func:`mpcrl_linear_mpc` (this call returns its result).

    Parameters
    ----------
    horizon, gamma : int, float
        Horizon and discount (paper: 10 and 0.9).
    variant : {"paper", "mpcrl"}
        See above.
    learnable : tuple of str
        Learnable θ fields (paper: V0, x̲, x̄, b, f, A, B).
    **mpc_options
        Passed to :class:`LinearMPC` (e.g. ``form``, ``solver``).

    Returns
    -------
    mpc : LinearMPC
    theta : Theta
        Initial parameters: the model of the paper, ``H_l = diag(1, 1, ½)``,
        ``H_Vf = S_N``, everything else zero.
    """
    if not isinstance(variant, str):
        raise OptionError(f"variant must be 'paper' or 'mpcrl'; got {variant!r}")
    check_choice(variant, "variant", ("paper", "mpcrl"))
    horizon, gamma = _check_preset(horizon, gamma, mpc_options)
    if variant == "mpcrl":
        return mpcrl_linear_mpc(
            horizon=horizon, gamma=gamma, learnable=learnable, **mpc_options
        )
    w = PAPER_W
    Hl = np.diag([1.0, 1.0, 0.5])
    S = _discounted_riccati(PAPER_A0, PAPER_B0, Hl[:2, :2], Hl[2:, 2:], gamma)
    opts = dict(w=0.5 * w, constrain_terminal=False)
    opts.update(mpc_options)
    mpc = LinearMPC(
        2, 1, horizon, gamma=gamma, u_lb=[-1.0], u_ub=[1.0], x_lb=[0.0, -1.0],
        x_ub=[1.0, 1.0], **opts,
    )
    theta = Theta.create(2, 1, A=PAPER_A0, B=PAPER_B0, H_l=Hl, H_Vf=S, learnable=learnable)
    return mpc, theta


def mpcrl_linear_mpc(
    *,
    horizon: int = 10,
    gamma: float = 0.9,
    learnable: tuple[str, ...] = PAPER_LEARNABLE,
    **mpc_options,
) -> tuple[LinearMPC, Theta]:
    """Build the formulation of mpcrl's example of the same problem (its Q-learning example).

    mpcrl (``examples/gradient-based-onpolicy/q_learning.py``) solves::

        min  V0 + x_Nᵀ S x_N + Σ_{k=0}^{N-1} fᵀ[x_k; u_k]
             + ½ Σ_{k=0}^{N-1} γ^k (‖x_k‖² + ½‖u_k‖² + wᵀ σ_{k+1})
        s.t. x_{k+1} = A x_k + B u_k + b,   x_0 = s,   −1 ≤ u_k ≤ 1,
             [0; −1] + x̲ − σ_k ≤ x_k ≤ [1; 1] + x̄ + σ_k,  σ_k ≥ 0,   k = 1..N

    which differs from ``eq:MPC:Example1`` in that the terminal cost has no ``γ^N``, the
    slack of stage ``k`` is weighted ``½γ^(k−1)w`` (shifted discount), the bounds apply to
    ``x_1..x_N`` (not to ``x_0``, but to the terminal state), ``S`` is the *undiscounted* DARE
    solution of the initial model with weights ``½I`` and ``¼I`` (fixed), and ``x̄`` starts
    at ``[1, 0]``. In :class:`LinearMPC` terms (stage slack weight ``γ^k w``, terminal
    ``γ^N (Vf + w_fᵀσ_N)``): ``constrain_x0=False``, ``constrain_terminal=True``,
    ``w = w_f = ½w/γ`` and ``H_Vf = 2S/γ^N``. ``Q`` keeps the bounds on ``u0`` (mpcrl removes
    them), which changes nothing: ``u0 = a`` is imposed as an equality.

    Parameters
    ----------
    horizon, gamma : int, float
        Horizon and discount (mpcrl: 10 and 0.9).
    learnable : tuple of str
        Learnable θ fields (mpcrl: V0, x̲, x̄, b, f, A, B).
    **mpc_options
        Passed to :class:`LinearMPC`.

    Returns
    -------
    mpc : LinearMPC
    theta : Theta
        mpcrl's initial parameters.

    Examples
    --------
    >>> from lqmpc.examples import mpcrl_linear_mpc
    >>> mpc, theta = mpcrl_linear_mpc()
    >>> theta.x_ub
    array([1., 0.])
    """
    horizon, gamma = _check_preset(horizon, gamma, mpc_options)
    S = sla.solve_discrete_are(PAPER_A0, PAPER_B0, 0.5 * np.eye(2), 0.25 * np.eye(1))
    w_shift = 0.5 * PAPER_W / gamma
    opts = dict(
        w=w_shift, w_f=w_shift, discount_slack=True, constrain_x0=False,
        constrain_stages=True, constrain_terminal=True, discount_f=False,
    )
    opts.update(mpc_options)
    mpc = LinearMPC(
        2, 1, horizon, gamma=gamma, u_lb=[-1.0], u_ub=[1.0], x_lb=[0.0, -1.0],
        x_ub=[1.0, 1.0], **opts,
    )
    Hl = np.diag([1.0, 1.0, 0.5])
    H_Vf = 2.0 * S / gamma**horizon
    theta = Theta.create(
        2, 1, A=PAPER_A0, B=PAPER_B0, H_l=Hl, H_Vf=0.5 * (H_Vf + H_Vf.T), x_ub=MPCRL_X_UB0,
        learnable=learnable,
    )
    return mpc, theta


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
        See :class:`lqmpc.TreeMPC`.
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
        The scheme.
    theta : TreeTheta
        Its initial θ.
    """
    e = as_vector(noise, "noise")
    if e.size == 0:
        raise ParameterError("noise must hold at least one level (one scenario each); got none")
    if isinstance(learnable, str):
        learnable = (learnable,)
    learn = (*PAPER_LEARNABLE, "logits") if learnable is None else tuple(learnable)
    unknown = [k for k in learn if k not in THETA_FIELDS and k not in TREE_FIELDS]
    if unknown:
        raise ParameterError(
            f"learnable names unknown θ field(s) {unknown}; known: "
            f"{[*THETA_FIELDS, *TREE_FIELDS]}"
        )
    base_learn = tuple(k for k in learn if k in THETA_FIELDS)
    nominal, theta = paper_linear_mpc(learnable=base_learn, **paper_options)
    mpc = TreeMPC.from_mpc(nominal, n_scenarios=e.size, robust_horizon=robust_horizon,
                           slacks=slacks, form=form, solver=solver,
                           solver_options=solver_options or {})
    db = np.zeros((e.size, nominal.nx))
    db[:, 0] = e
    ttheta = TreeTheta.from_theta(theta, W=W, n_scenarios=e.size, db=db, learnable=learn)
    return mpc, ttheta
