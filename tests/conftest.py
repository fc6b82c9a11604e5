"""Suite-wide test configuration.

BLAS threads: the suite runs with ``pytest -n 2`` on 2-core machines; multi-threaded
OpenBLAS in each worker oversubscribes the cores (measured: SLSQP's small dense subproblems
up to 100× slower). The environment variables reach the workers before they import numpy;
threadpoolctl limits libraries already loaded in this process too.
"""

import os

import pytest

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


@pytest.fixture(scope="session", autouse=True)
def _single_threaded_blas():
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.fixture(scope="session")
def executed_notebook(tmp_path_factory):
    """Return ``run(path)``: the path of ``path`` executed once in this test session.

    The executed copies live in a folder that every pytest-xdist worker of the session sees,
    behind one file lock per notebook, so that the notebook tests and the documentation build
    (which renders these copies) execute each notebook once between them.
    """
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    cache = root / "executed-notebooks"
    cache.mkdir(exist_ok=True)

    def run(path):
        out = cache / path.name
        with FileLock(str(out) + ".lock"):
            if not out.exists():
                nb = nbformat.read(path, as_version=4)
                client = nbclient.NotebookClient(
                    nb, timeout=600, kernel_name="python3",
                    resources={"metadata": {"path": str(path.parent)}})
                client.execute()
                tmp = out.with_suffix(".partial")
                nbformat.write(nb, tmp)
                os.replace(tmp, out)
        return out

    return run
