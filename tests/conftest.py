"""Test-session settings: one BLAS/OpenMP thread, as the study's workers use.

The suite runs in one process on 2 cores beside the subprocesses some tests start (study
workers, compilers); BLAS threads spinning against them cost time and change nothing else.
"""

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
