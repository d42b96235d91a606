"""Whitening for the Mahalanobis comparison of invariant vectors.

The Mahalanobis distance ``sqrt((a - b)^T S^-1 (a - b))``, with ``S`` the covariance of
the difference between vectors of corresponding points (Schmid & Mohr 1997), is the plain
Euclidean distance between ``W a`` and ``W b`` when ``W^T W = S^-1``. We use
``W = D^-1/2 P^T`` with ``S = P D P^T`` (eigen-decomposition), so any L2 index (cKDTree,
faiss) serves directly. Stored as plain arrays (``to_arrays`` / ``from_arrays``), never
pickled.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from relaynav.errors import InputError

#: The default whitening shipped with the package (made by
#: ``python -m relaynav.features.make_whitening``; see that module for how).
DEFAULT_WHITENING_PATH = Path(__file__).with_name("default_whitening.json")

#: Largest ``m * n * k`` of a matrix product that OpenBLAS runs single-threaded
#: (it threads above 65536 * GEMM_MULTITHREAD_THRESHOLD = 4 * 65536; we stay well below).
_BLAS_SERIAL_MNK = 65536


@dataclass(frozen=True, eq=False)
class Whitening:
    """Affine map ``v -> W (v - mean)`` of (d,) invariant vectors.

    Attributes
    ----------
    mean : ndarray, shape (d,)
        Subtracted first (does not change distances; keeps whitened values centred).
    W : ndarray, shape (d, d)
        Whitening matrix, ``W^T W = S^-1`` for the difference covariance ``S``.
    """

    mean: np.ndarray
    W: np.ndarray

    def __post_init__(self) -> None:
        mean = np.asarray(self.mean, dtype=np.float64).reshape(-1)
        W = np.asarray(self.W, dtype=np.float64)
        if W.ndim != 2 or W.shape[0] != W.shape[1] or W.shape[0] != mean.size:
            raise InputError(f"Whitening needs W (d, d) and mean (d,), got W {W.shape}, mean {mean.shape}")
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(mean))):
            raise InputError("Whitening has non-finite entries")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "W", W)
        object.__setattr__(self, "_WT", np.ascontiguousarray(W.T))

    @property
    def dim(self) -> int:
        """Dimension d of the vectors."""
        return self.W.shape[0]

    def apply(self, vectors: np.ndarray) -> np.ndarray:
        """(n, d) vectors -> (n, d) float32 whitened vectors ``(v - mean) W^T``.

        The product is taken in row blocks of at most ``_BLAS_SERIAL_MNK / d**2`` rows, each
        small enough for BLAS to run it in the calling thread. One big ``(n, d) @ (d, d)``
        makes OpenBLAS wake its worker threads, which then busy-wait for a while after
        the call; on a machine with few cores (or shared with other jobs) they steal the
        CPU from the rest of the extraction (OpenCV's threads, numpy): this product alone
        measured ~6 ms per 640x480 image instead of ~0.05 ms, and the whole extraction
        ran about 2x slower under load.
        """
        v = np.asarray(vectors, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != self.dim:
            raise InputError(f"expected (n, {self.dim}) vectors, got shape {v.shape}")
        centred = v - self.mean
        out = np.empty(v.shape, dtype=np.float32)
        step = max(1, _BLAS_SERIAL_MNK // max(1, self.dim * self.dim))
        for i in range(0, v.shape[0], step):
            np.matmul(centred[i:i + step], self._WT, out=out[i:i + step], casting="same_kind")
        return out

    def to_arrays(self) -> dict[str, np.ndarray]:
        """``{"mean": (d,), "W": (d, d)}`` float64 arrays (for ``np.savez`` or a database)."""
        return {"mean": self.mean.copy(), "W": self.W.copy()}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "Whitening":
        """Inverse of :meth:`to_arrays` (also accepts an ``np.load`` result)."""
        try:
            return cls(mean=np.asarray(arrays["mean"]), W=np.asarray(arrays["W"]))
        except KeyError as exc:
            raise InputError(f"Whitening arrays need keys 'mean' and 'W', missing {exc}") from None

    @classmethod
    def identity(cls, dim: int) -> "Whitening":
        """No whitening (Euclidean distance on the raw vectors)."""
        return cls(mean=np.zeros(dim), W=np.eye(dim))

    def save_json(self, path: str | Path, **metadata: object) -> None:
        """Write ``{"mean": [...], "W": [[...]], **metadata}`` as JSON."""
        doc = {**metadata, "mean": self.mean.tolist(), "W": self.W.tolist()}
        Path(path).write_text(json.dumps(doc, indent=1) + "\n")

    @classmethod
    def load_json(cls, path: str | Path) -> "Whitening":
        """Read a file written by :meth:`save_json`."""
        doc = json.loads(Path(path).read_text())
        return cls.from_arrays({"mean": np.array(doc["mean"]), "W": np.array(doc["W"])})


def estimate_whitening(vectors: np.ndarray, differences: np.ndarray,
                       min_eigenvalue_ratio: float = 1e-6) -> Whitening:
    """Whitening from the covariance of differences between corresponding vectors.

    Parameters
    ----------
    vectors : array-like, shape (m, d)
        Sample of vectors (only their mean is used).
    differences : array-like, shape (k, d)
        ``v_a - v_b`` for corresponding points ``a``, ``b`` (k > d).
    min_eigenvalue_ratio : float
        Eigenvalues below this fraction of the largest are clamped (keeps W finite).

    Returns
    -------
    Whitening
        ``W = D^-1/2 P^T`` with ``cov(differences) = P D P^T`` (the differences are taken
        as zero-mean: ``S = E[dd^T]``).
    """
    diffs = np.asarray(differences, dtype=np.float64)
    vecs = np.asarray(vectors, dtype=np.float64)
    if diffs.ndim != 2 or diffs.shape[0] <= diffs.shape[1]:
        raise InputError(f"need (k, d) differences with k > d, got shape {diffs.shape}")
    S = diffs.T @ diffs / diffs.shape[0]
    evals, P = np.linalg.eigh(S)
    evals = np.maximum(evals, evals.max() * min_eigenvalue_ratio)
    W = (P / np.sqrt(evals)).T
    return Whitening(mean=vecs.mean(axis=0), W=W)


@lru_cache(maxsize=1)
def default_whitening() -> Whitening:
    """The shipped whitening for the default :class:`~relaynav.features.FeatureConfig`."""
    if not DEFAULT_WHITENING_PATH.exists():
        raise InputError(f"default whitening file missing: {DEFAULT_WHITENING_PATH}")
    return Whitening.load_json(DEFAULT_WHITENING_PATH)
