"""The ``>>>`` examples in the public docstrings run (docstrings carry runnable examples)."""

import doctest
import importlib

import pytest

MODULES = [
    "lqmpc.theta",
    "lqmpc.envs",
    "lqmpc.lqr",
    "lqmpc.lqr_report",
    "lqmpc.examples",
    "lqmpc.tree",
    "lqmpc.evaporator.model",
    "lqmpc.evaporator.steady",
    "lqmpc.nmpc.theta",
    "lqmpc.nmpc.scheme",
    "lqmpc.learning.rules",
    "lqmpc.learning.exploration",
    "lqmpc.learning.agents",
    "lqmpc.experiments.store",
    "lqmpc.sweep",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
