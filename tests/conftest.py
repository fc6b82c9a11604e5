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
