"""Product-quantised keypoint descriptors: one byte per sub-vector, with the tile's own codebook beside them.

A tile's descriptors are split into M sub-vectors, each replaced by the index of its nearest of 256 centroids
learned on that tile (faiss's ProductQuantizer, build side only). The device decodes the codes back into
vectors on load, so a dot product with a query descriptor is exactly the asymmetric distance of PQ
(query in full precision, database quantised) and the matchers stay unchanged.
"""

from __future__ import annotations

import re

import numpy as np

from spotter.errors import InputError, NotBuiltError

CENTROIDS = 256  # one byte per code
MIN_TRAINING = 4 * CENTROIDS  # fewer descriptors than this cannot learn 256 centroids per sub-vector
_DTYPE = re.compile(r"pq(\d+)")


def subvectors(dtype: str) -> int | None:
    """M of a 'pqM' descriptor dtype (e.g. 'pq16' -> 16); None for any other dtype."""
    m = _DTYPE.fullmatch(dtype)
    return int(m.group(1)) if m else None


def train_and_encode(desc: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(codes [N, m] uint8, centroids [m, 256, D/m] float32) of descriptors [N, D], learned on them."""
    try:
        import faiss
    except ImportError:
        raise NotBuiltError("pq descriptors need faiss to train: pip install 'spotter[pipeline]'") from None
    x = np.ascontiguousarray(desc, dtype=np.float32)
    n, d = x.shape
    if d % m:
        raise InputError(f"descriptor dtype pq{m}: {d}-D descriptors do not split into {m} sub-vectors")
    if n < MIN_TRAINING:
        raise InputError(f"descriptor dtype pq{m}: {n} descriptors are too few to train ({MIN_TRAINING} needed)")
    pq = faiss.ProductQuantizer(d, m, 8)
    pq.cp.min_points_per_centroid = MIN_TRAINING // CENTROIDS  # faiss warns below 39 per centroid by default
    pq.train(x)
    codes = pq.compute_codes(x)
    centroids = faiss.vector_to_array(pq.centroids).reshape(m, CENTROIDS, d // m)
    return codes.astype(np.uint8), centroids.astype(np.float32)


def decode(codes: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Descriptors [N, D] float32 rebuilt from codes [N, m] and centroids [m, 256, D/m]."""
    m = centroids.shape[0]
    parts = [centroids[j][codes[:, j]] for j in range(m)]
    return np.concatenate(parts, axis=1) if parts else np.zeros((len(codes), 0), np.float32)
