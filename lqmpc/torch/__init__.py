"""PyTorch bridge: the linear MPC as a differentiable, batched layer (optional extra ``torch``).

``pip install "lqmpc[torch]"`` (a CPU build of PyTorch is enough: the solves run on the CPU).
:class:`MPCLayer` puts a :class:`lqmpc.LinearMPC` at the end of a network — a policy network
that outputs θ (or a reference entering θ), the MPC returning ``u0 = πθ(s)`` and ``Vθ(s)`` —
with an exact backward pass from the KKT system (:mod:`lqmpc.torch.layer`).
"""

from __future__ import annotations

from ..exceptions import MissingDependencyError

try:
    import torch as _torch  # noqa: F401
except ImportError as exc:  # pragma: no cover - depends on the installation
    raise MissingDependencyError(
        'lqmpc.torch needs PyTorch: pip install "lqmpc[torch]" (or pip install torch)'
    ) from exc

from .layer import MPCFunction, MPCLayer, MPCLayerOutput, Sensitivities, mpc_layer

__all__ = ["MPCLayer", "MPCLayerOutput", "MPCFunction", "Sensitivities", "mpc_layer"]
