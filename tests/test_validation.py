import numpy as np
import pytest

from lqmpc import DimensionError, LqmpcError, OptionError, ParameterError
from lqmpc.core.validation import (
    as_matrix,
    as_scalar,
    as_vector,
    check_choice,
    check_gamma,
    check_psd,
)


def test_matrix_shape_message_names_argument():
    with pytest.raises(DimensionError, match=r"B must have shape \(2, 1\) to match A"):
        as_matrix(np.ones((1, 2)), "B", (2, 1), context="to match A (2, 2)")


def test_errors_are_value_errors_and_lqmpc_errors():
    with pytest.raises(ValueError):
        as_vector([1.0, np.nan], "s")
    with pytest.raises(LqmpcError):
        as_vector([1.0, np.inf], "s")


def test_vector_length_and_scalar():
    assert as_vector(3.0, "x", 1).shape == (1,)
    assert as_vector(np.ones((3, 1)), "x", 3).shape == (3,)
    with pytest.raises(DimensionError, match="x must have length 2"):
        as_vector([1, 2, 3], "x", 2)
    with pytest.raises(DimensionError, match="gamma must be a scalar"):
        as_scalar([1, 2], "gamma")


def test_symmetric_and_psd():
    with pytest.raises(ParameterError, match="Q must be symmetric"):
        as_matrix([[1, 2], [0, 1]], "Q", symmetric=True)
    with pytest.raises(ParameterError, match="R must be positive definite"):
        check_psd(np.diag([1.0, 0.0]), "R", strict=True)
    assert check_psd(np.eye(2), "R", strict=True) == pytest.approx(1.0)


@pytest.mark.parametrize("gamma", [0.0, -0.1, 1.5, np.nan])
def test_gamma_range(gamma):
    with pytest.raises(ParameterError, match="gamma"):
        check_gamma(gamma)


def test_unknown_choice():
    with pytest.raises(OptionError, match="unknown solver 'foo'"):
        check_choice("foo", "solver", ("osqp", "daqp"))
