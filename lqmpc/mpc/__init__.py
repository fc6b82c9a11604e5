"""The linear MPC scheme: θ, structure, QP builders, verification, sensitivities, the scheme.

Modules: :mod:`.theta` (θ), :mod:`.spec` (the structure the builders read), :mod:`.qp`
(canonical QP, dual convention, shared layout), :mod:`.condensed` and :mod:`.sparse` (the two
builders), :mod:`.kkt` (KKT residual and active-set refinement), :mod:`.verify` (the
acceptance test behind ``success=True``), :mod:`.scaling` (Ruiz equilibration),
:mod:`.pipeline` (solve, verify, fall back to better conditioned forms), :mod:`.sensitivity`
(``∂z/∂θ`` from the KKT system), :mod:`.solution` and :mod:`.linear` (the scheme).
"""

from .condensed import CondensedBuilder
from .linear import LinearMPC
from .qp import QPData, QPLayout, QPVectors, Structured
from .solution import MPCSolution
from .sparse import SparseBuilder
from .spec import MPCSpec, make_spec
from .theta import SYMMETRIC_FIELDS, THETA_FIELDS, Theta, theta_shapes

__all__ = [
    "LinearMPC",
    "MPCSolution",
    "MPCSpec",
    "make_spec",
    "Theta",
    "THETA_FIELDS",
    "SYMMETRIC_FIELDS",
    "theta_shapes",
    "QPData",
    "QPVectors",
    "QPLayout",
    "Structured",
    "CondensedBuilder",
    "SparseBuilder",
]
