"""railopt: drive-by monitoring of railway track and bridges from bogie accelerations."""

import os as _os

# The analysis solves many small dense problems (GCV eigendecompositions, Newmark steps):
# multithreaded BLAS makes them several times slower on small machines, and the batch
# work is parallelised by process where it pays. Users may still override these.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
