"""Session-wide test defaults, set before any test module imports numpy or torch.

One BLAS/OpenMP thread per process on this 2-core machine (scripts/test sets the same; this covers
a bare `pytest`). Rendering is left to the code: highway-env 1.12 draws black frames under
SDL_VIDEODRIVER=dummy, so nothing here forces a video driver.
"""

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
