"""Keep the vision maths on one thread.

The trackers' matrix products are small ((N x 1024) by (1024 x 16)); a multi-threaded BLAS only
spins on them, and on a loaded 2-core board it made one IVT update 5x slower (measured: 38 ms
against 7 ms). :func:`single_thread` turns numpy's bundled OpenBLAS and OpenCV to one thread.
"""

from __future__ import annotations

import ctypes
import glob
import os

import cv2
import numpy as np


def single_thread() -> bool:
    """Limit OpenBLAS (numpy's bundled copy, found by its symbol) and OpenCV to one thread.

    Returns True when the BLAS limit could be set (False: an unknown BLAS; nothing is changed).
    """
    cv2.setNumThreads(1)
    libs_dir = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), "numpy.libs")
    for path in glob.glob(os.path.join(libs_dir, "*openblas*.so*")):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_",
                    "openblas_set_num_threads"):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(ctypes.c_int(1))
                return True
    return False
