"""The ``>>>`` examples in the docstrings run (docstrings carry runnable examples).

Every module of the package is collected; the modules listed in :data:`MUST_HAVE_EXAMPLES`
must carry at least one example.
"""

import doctest
import importlib
import pkgutil

import pytest

import lqmpc
from lqmpc.exceptions import MissingDependencyError

ALL_MODULES = sorted(
    m.name for m in pkgutil.walk_packages(lqmpc.__path__, "lqmpc.")
    if not m.name.endswith("__main__")
)

MUST_HAVE_EXAMPLES = [
    "lqmpc.mpc.theta",
    "lqmpc.envs",
    "lqmpc.lqr.riccati",
    "lqmpc.lqr.qfunction",
    "lqmpc.lqr.dissipativity",
    "lqmpc.lqr.case_study",
    "lqmpc.examples",
    "lqmpc.tree",
    "lqmpc.tree.theta",
    "lqmpc.learning.rules",
    "lqmpc.learning.exploration",
    "lqmpc.experiments.store",
    "lqmpc.nmpc.theta",
    "lqmpc.nmpc.scheme",
    "lqmpc.evaporator.model",
    "lqmpc.evaporator.steady",
    "lqmpc.learning.update",
]


@pytest.mark.parametrize("name", ALL_MODULES)
def test_docstring_examples(name):
    try:
        module = importlib.import_module(name)
    except MissingDependencyError as exc:  # an optional extra (torch, ray) not installed
        pytest.skip(str(exc))
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
    if name in MUST_HAVE_EXAMPLES:
        assert result.attempted > 0, f"{name} lost its examples"


def test_listed_modules_exist():
    missing = [m for m in MUST_HAVE_EXAMPLES if m not in ALL_MODULES]
    assert not missing
