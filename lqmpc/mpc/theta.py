"""The named parameter set θ of the linear MPC scheme.

:class:`Theta` is a frozen, validated record of every parameter the scheme of
``eq:param_nmpc:valuefunction`` can learn for a linear model. Which entries are learnable
is part of the record (``learnable``: whole fields, index strings such as ``"A[0,1]"``, or
boolean masks); :meth:`Theta.flatten` and :meth:`Theta.unflatten` are the one explicit,
invertible map between θ and the flat vector a learning rule updates (see
:class:`lqmpc.core.params.ParamSet`).
"""

from __future__ import annotations

from typing import ClassVar

from ..core.params import ParamSet

__all__ = ["Theta", "THETA_FIELDS", "SYMMETRIC_FIELDS", "theta_shapes"]

#: Every field of θ in canonical order, with a one-line meaning.
THETA_FIELDS: dict[str, str] = {
    "V0": "constant cost V0",
    "H_lam": "Hessian of the initial cost λθ(x0) = ½x0ᵀH x0 + hᵀx0 + c",
    "h_lam": "gradient of the initial cost λθ",
    "c_lam": "constant of the initial cost λθ",
    "H_l": "Hessian of the stage cost lθ(x,u) = ½zᵀHz + hᵀz + c, z = [x; u]",
    "h_l": "gradient of the stage cost lθ",
    "c_l": "constant of the stage cost lθ",
    "f": "linear stage term fᵀ[x; u] (undiscounted by default, as in eq:MPC:Example1)",
    "H_Vf": "Hessian of the terminal cost Vfθ(x) = ½xᵀHx + hᵀx + c",
    "h_Vf": "gradient of the terminal cost Vfθ",
    "c_Vf": "constant of the terminal cost Vfθ",
    "A": "model state matrix in x₊ = A x + B u + b",
    "B": "model input matrix",
    "b": "model offset (the paper's c_f)",
    "x_lb": "offset x̲ of the state lower bound (learnable tightening/loosening)",
    "x_ub": "offset x̄ of the state upper bound",
}

#: The symmetric matrix fields (``unflatten`` symmetrises them).
SYMMETRIC_FIELDS = frozenset({"H_lam", "H_l", "H_Vf"})


def theta_shapes(nx: int, nu: int) -> dict[str, tuple[int, ...]]:
    """Return the shape of every θ field for ``nx`` states and ``nu`` inputs."""
    nz = nx + nu
    return {
        "V0": (),
        "H_lam": (nx, nx),
        "h_lam": (nx,),
        "c_lam": (),
        "H_l": (nz, nz),
        "h_l": (nz,),
        "c_l": (),
        "f": (nz,),
        "H_Vf": (nx, nx),
        "h_Vf": (nx,),
        "c_Vf": (),
        "A": (nx, nx),
        "B": (nx, nu),
        "b": (nx,),
        "x_lb": (nx,),
        "x_ub": (nx,),
    }


class Theta(ParamSet):
    """Parameters θ of the linear MPC scheme (frozen; arrays are read-only).

    Build one with :meth:`Theta.create`, which fills unspecified fields with zeros
    (Hessians included) and validates shapes and finiteness. Symmetric fields
    (``H_lam``, ``H_l``, ``H_Vf``) must be symmetric. The raw constructor
    ``Theta(nx, nu, values, learnable)`` validates every field too.

    Parameters
    ----------
    nx, nu : int
        State and input dimensions.
    values : dict of str to ndarray
        One array per field of :data:`THETA_FIELDS`.
    learnable : iterable of str or mapping
        The entries a learning rule updates: field names, index strings (``"A[0,1]"``) or
        ``{field: True | boolean mask}``. :meth:`flatten` concatenates exactly these
        (canonical order, row-major), :meth:`unflatten` is its inverse.

    Examples
    --------
    >>> import numpy as np
    >>> th = Theta.create(2, 1, A=np.eye(2), B=[[0.0], [1.0]], learnable=("V0", "b"))
    >>> th.flatten()
    array([0., 0., 0.])
    >>> th.unflatten([1.0, 0.1, 0.2])["b"]
    array([0.1, 0.2])
    >>> Theta.create(2, 1, A=np.eye(2), learnable=("A[0,1]", "b")).labels()
    ['A[0,1]', 'b[0]', 'b[1]']
    """

    FIELDS: ClassVar[dict[str, str]] = THETA_FIELDS
    SYMMETRIC: ClassVar[frozenset[str]] = SYMMETRIC_FIELDS

    @classmethod
    def shapes_for(cls, nx: int, nu: int) -> dict[str, tuple[int, ...]]:
        """Shape of every field (see :func:`theta_shapes`)."""
        return theta_shapes(nx, nu)
