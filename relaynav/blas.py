"""BLAS in the calling thread only, for the mid-sized products of matching and retrieval.

Products such as the descriptor distances of two images (800 x 24 x 800) or of an image
and the vocabulary (800 x 24 x 4096) are large enough for OpenBLAS to wake its worker
threads, which then busy-wait after the call and steal the CPU from the rest of the work
(OpenCV's threads, other processes; see :meth:`relaynav.features.Whitening.apply`).
Measured here on 2 shared cores: the vocabulary product takes 2.4 ms in one thread, 24 ms
with the threads. One thread also makes the products identical in every process.
"""

from __future__ import annotations

_STATE: dict = {"controller": None}


def one_blas_thread():
    """Context manager: BLAS calls inside run in the calling thread (threadpoolctl)."""
    if _STATE["controller"] is None:
        from threadpoolctl import ThreadpoolController

        _STATE["controller"] = ThreadpoolController()
    return _STATE["controller"].limit(limits=1, user_api="blas")
