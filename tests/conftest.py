"""Suite-wide settings.

Under pytest-xdist (``make test`` runs one worker per core) each worker is one process on one core, so torch and
OpenMP get one thread there (subprocesses the tests start inherit it): two workers each spinning two OpenMP threads on
two cores run slower than one worker alone.
"""

import os

if os.environ.get("PYTEST_XDIST_WORKER"):
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    import torch

    torch.set_num_threads(1)
