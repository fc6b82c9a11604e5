"""The documentation builds with warnings as errors, offline, and shows the notebooks' figures.

The notebooks are rendered from the copies executed in this test session (the
``executed_notebook`` fixture, shared with ``tests/test_notebooks.py``), not executed again.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

for _mod in ("sphinx", "myst_nb", "numpydoc", "pydata_sphinx_theme"):
    pytest.importorskip(_mod)

from test_notebooks import NOTEBOOKS, missing_requirements  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
GENERATED = ("_build", "api", "notebooks", "_generated")


def test_docs_build_without_warnings(tmp_path, executed_notebook):
    executed = tmp_path / "executed"
    executed.mkdir()
    shown = []
    for nb in NOTEBOOKS:
        if not missing_requirements(nb):
            shutil.copy(executed_notebook(nb), executed / nb.name)
            shown.append(nb.stem)
    src = tmp_path / "docs"
    shutil.copytree(ROOT / "docs", src, ignore=shutil.ignore_patterns(*GENERATED))
    env = {**os.environ, "LQMPC_DOCS_ROOT": str(ROOT), "LQMPC_DOCS_NOTEBOOKS": str(executed),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    html = tmp_path / "html"
    proc = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", str(src),
         str(html), "-d", str(tmp_path / "doctrees")],
        capture_output=True, text=True, env=env, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-6000:]
    # every public module has its page; the guide, the benchmarks and the changelog exist
    for page in ("index", "guide/method", "guide/scaling", "benchmarks", "changelog",
                 "api/index", "api/lqmpc.mpc.linear", "api/lqmpc.experiments.progress"):
        assert (html / f"{page}.html").exists(), page
    assert "eq:param_nmpc:valuefunction" in (html / "guide/method.html").read_text()
    assert "bench_learning.py" in (html / "benchmarks.html").read_text()
    # the rendered notebooks contain their figures
    assert {"lqr_theory", "linear_example"} <= set(shown)
    for stem in shown:
        text = (html / "notebooks" / f"{stem}.html").read_text()
        images = re.findall(r'<img[^>]+src="([^"]+\.png)"', text)
        assert images, f"{stem}: no figure in the rendered page"
        for src_png in images:
            assert (html / "notebooks" / src_png).resolve().is_file(), src_png
