"""One thread per process for the numerical libraries of a command: set before they are imported.

The project's matrices are small (a follower's 7×22 map, GP minibatches of b ≤ 256, a
conditioning set of ≤ 512 points), where BLAS and OpenMP threads only synchronise and spin;
and its commands run one process per core (``--jobs``, the test workers), so every extra
thread competes with another process. Measured on the 2-core machine, ``make train``
(the nine shipped experiments, ``--jobs 2``): 5 min 13 s and 10 min of CPU with the
libraries' default threads, 2 min 44 s and 5 min 13 s with one each; one process with one
thread took 4 min 27 s. (With ``--jobs 2``, exp1_knowledge_sharing_dynamic, 24 s alone,
took 2 min 42 s beside exp3_openacc_onefile.) Results agree to rounding: another thread
count sums BLAS products in another order.

A variable the user has set is kept.
"""
from __future__ import annotations

import os

#: The thread-count variables of OpenMP (torch's intra-op pool), OpenBLAS (numpy, scipy) and MKL.
VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def one_thread_each() -> None:
    """Set every variable of :data:`VARIABLES` the environment does not set to 1 (before numpy or torch import:
    they read it once, at import; child processes inherit it)."""
    for name in VARIABLES:
        os.environ.setdefault(name, "1")
