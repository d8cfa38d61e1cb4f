"""mocap7: seven 6-DoF magnetic trackers to full-body character animation.

The library (no click in it). Data flows one way:

    bytes -> log (.m7) -> sensor streams -> cleaned streams -> calibration
          -> motion on a character -> file (BVH / glTF)
"""
__version__ = "0.1.0"

import os as _os
import sys as _sys

# The solve's matrix products are tiny (quaternion products are 4 x 4): threads
# of numpy's BLAS buy nothing there and would compete with the solve's own
# worker processes for the cores. Unless the caller already loaded numpy or
# chose a number, BLAS runs on one thread.
if "numpy" not in _sys.modules:
    _os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
