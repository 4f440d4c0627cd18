"""knitsim's Python side: builds the garment and orchestrates the frame."""
import os as _os

# numpy's BLAS single-threaded, set before numpy's first import: Taichi's
# kernels already use every core, and OpenBLAS threads spinning beside them
# turned a 14 us batch of 4x4 inverses (the proxy's bone moves, every frame)
# into 45-60 ms per frame at the median on 2 loaded cores (measured).
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
