r"""Economic NMPC as the function approximator: SQP on sparse OSQP QPs, exact gradients.

:class:`NonlinearMPC` is the ENMPC scheme of section "Evaporation Process"
(``eq:param_nmpc:valuefunction`` with a nonlinear model, ``eq:Const:Relaxation`` for the
state bounds, ``eq:Input:Embedding`` for Qθ), with parameters :class:`NMPCTheta` (the
paper's ``θ = (H_λ, h_λ, c_λ, H_Vf, h_Vf, c_Vf, H_l, h_l, c_l, c_f, x_l, x_u)``), and
:func:`economic_tuning` is the economic-based initial θ the paper starts from.

One module per concept:

* :mod:`~lqmpc.nmpc.theta` — :class:`NMPCTheta` (a :class:`~lqmpc.core.params.ParamSet`);
* :mod:`~lqmpc.nmpc.solution` — :class:`NMPCSolution` (a
  :class:`~lqmpc.core.scheme.SolutionBase`) and the warm-start records;
* :mod:`~lqmpc.nmpc.model` — the :class:`DiscreteModel` protocol;
* :mod:`~lqmpc.nmpc.layout` — the fixed sparsity pattern of the SQP subproblem;
* :mod:`~lqmpc.nmpc.qp` — the SQP subproblem: linearisation, convexified exact Hessian,
  KKT test, active-set and OSQP solves;
* :mod:`~lqmpc.nmpc.sqp` — the SQP iteration with its ℓ1-merit line search;
* :mod:`~lqmpc.nmpc.sensitivity` — ``∇θVθ``/``∇θQθ`` (``eq:NMPCVgradient``,
  ``eq:NMPCQgradient``), ``∇θπθ`` (``eq:dpolicy_dtheta``), LICQ and the KKT inertia;
* :mod:`~lqmpc.nmpc.scheme` — :class:`NonlinearMPC`, options, warm starts, public API;
* :mod:`~lqmpc.nmpc.tuning` — :func:`economic_tuning`.

The compiled kernels are in :mod:`lqmpc.kernels.nmpc`.
"""

from .model import DiscreteModel
from .scheme import NonlinearMPC
from .solution import NMPCSolution
from .theta import NMPC_THETA_FIELDS, NMPCTheta, nmpc_theta_shapes
from .tuning import TuningResult, economic_tuning

__all__ = [
    "NMPC_THETA_FIELDS",
    "nmpc_theta_shapes",
    "NMPCTheta",
    "DiscreteModel",
    "NMPCSolution",
    "NonlinearMPC",
    "TuningResult",
    "economic_tuning",
]
