"""Execute every notebook in notebooks/ so that they cannot go stale (STYLE habit 12).

A notebook is stored without outputs; executed, it must raise nothing and show its figures
(the documentation renders the executed copies, see ``tests/test_docs.py``). A notebook whose
metadata ``lqmpc.requires`` names an optional package is skipped when that package is absent.
"""

from importlib.util import find_spec
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))


def missing_requirements(path: Path) -> list[str]:
    """Optional packages a notebook needs (``metadata.lqmpc.requires``) that are absent."""
    nb = nbformat.read(path, as_version=4)
    needs = nb.metadata.get("lqmpc", {}).get("requires", [])
    return [p for p in needs if find_spec(p) is None]


def test_notebooks_found():
    assert NOTEBOOKS, f"no notebooks found in {NOTEBOOK_DIR}"
    assert {"lqr_theory.ipynb", "linear_example.ipynb"} <= {p.name for p in NOTEBOOKS}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_has_no_committed_outputs(path):
    nb = nbformat.read(path, as_version=4)
    with_outputs = [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and c.outputs]
    assert not with_outputs, f"{path.name}: strip the outputs of cells {with_outputs}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes_and_shows_its_figures(path, executed_notebook):
    missing = missing_requirements(path)
    if missing:
        pytest.skip(f"{path.name} needs {', '.join(missing)}")
    nb = nbformat.read(executed_notebook(path), as_version=4)
    outputs = [out for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs]
    assert not [out for out in outputs if out.output_type == "error"]
    figures = [out for out in outputs if "image/png" in out.get("data", {})]
    assert figures, f"{path.name} shows no figure"
