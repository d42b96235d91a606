"""BLAS in the calling thread only, for the mid-sized products of matching and retrieval.

Products such as the descriptor distances of two images (800 x 24 x 800) or of an image
and the vocabulary (800 x 24 x 4096) are large enough for OpenBLAS to wake its worker
threads, which then busy-wait after the call and steal the CPU from the rest of the work
(OpenCV's threads, other processes; see :meth:`relaynav.features.Whitening.apply`).
Measured here on 2 shared cores: the vocabulary product takes 2.4 ms in one thread, 24 ms
with the threads.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager

_STATE: dict = {"controller": None, "depth": 0, "limit": None}
_LOCK = threading.Lock()


@contextmanager
def one_blas_thread():
    """Context manager: BLAS calls inside run in the calling thread (threadpoolctl).

    The limit is process-wide; nested or concurrent uses (several threads of a build or
    a query) share it: the first entry sets it, the last exit restores the default.
    """
    with _LOCK:
        if _STATE["depth"] == 0:
            if _STATE["controller"] is None:
                from threadpoolctl import ThreadpoolController

                _STATE["controller"] = ThreadpoolController()
            _STATE["limit"] = _STATE["controller"].limit(limits=1, user_api="blas")
        _STATE["depth"] += 1
    try:
        yield
    finally:
        with _LOCK:
            _STATE["depth"] -= 1
            if _STATE["depth"] == 0:
                _STATE["limit"].restore_original_limits()
                _STATE["limit"] = None
