"""Suite-wide test configuration.

BLAS threads: the suite runs with ``pytest -n 2`` on 2-core machines; multi-threaded
OpenBLAS in each worker oversubscribes the cores (measured: SLSQP up to 100× slower).
The workers inherit these variables, set before they import numpy.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
