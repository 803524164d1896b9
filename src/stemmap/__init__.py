"""stemmap — stem maps from forest laser scans."""
import os as _os

# Many small linear-algebra calls run on 2 cores shared with other work: multi-threaded
# OpenBLAS makes them 10–50× slower under load. Users can still override this.
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_v, "1")

__version__ = "0.1.0"
