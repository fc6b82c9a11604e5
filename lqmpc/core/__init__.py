"""The base layer: the parameter-set base, the scheme protocols and the input checks."""

from .params import ParamSet, parse_learnable, readonly
from .scheme import (
    Scheme,
    SchemeKey,
    SchemeMixin,
    Solution,
    SolutionBase,
    check_differentiable,
    check_point,
    is_usable,
)

__all__ = [
    "ParamSet",
    "parse_learnable",
    "readonly",
    "Scheme",
    "SchemeKey",
    "SchemeMixin",
    "Solution",
    "SolutionBase",
    "check_differentiable",
    "check_point",
    "is_usable",
]
