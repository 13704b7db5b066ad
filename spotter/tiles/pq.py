"""Product-quantised keypoint descriptors: one byte per sub-vector, with the tile's own codebook beside them.

A tile's descriptors are split into M sub-vectors, each replaced by the index of its nearest of 256 centroids
learned on that tile (faiss's ProductQuantizer, build side only). The device decodes the codes back into
vectors on load, so a dot product with a query descriptor is exactly the asymmetric distance of PQ
(query in full precision, database quantised) and the matchers stay unchanged.

'opqM' (schema 4) first rotates the descriptors with an orthogonal matrix learned on the tile (faiss's OPQMatrix,
optimised product quantisation: it balances the variance over the sub-vectors), quantises the rotated vectors,
and stores the rotation beside the centroids; the reader decodes, rotates back and L2-normalises, as every
extractor's descriptors are (`spotter.vision.features.selection`): PQ's centroids are means, so a decoded vector is
shorter than the unit vector it codes, and the matchers' cosine thresholds assume unit length.
"""

from __future__ import annotations

import re

import numpy as np

from spotter.errors import InputError, NotBuiltError

CENTROIDS = 256  # one byte per code
MIN_TRAINING = 4 * CENTROIDS  # fewer descriptors than this cannot learn 256 centroids per sub-vector
OPQ_ITERATIONS = 25  # alternations of rotation and PQ training (faiss's default 50 gains little on 64-D)
_DTYPE = re.compile(r"(o?)pq(\d+)")


def subvectors(dtype: str) -> int | None:
    """M of a 'pqM' or 'opqM' descriptor dtype (e.g. 'pq16' -> 16); None for any other dtype."""
    m = _DTYPE.fullmatch(dtype)
    return int(m.group(2)) if m else None


def rotated(dtype: str) -> bool:
    """Whether a descriptor dtype is an 'opqM' one (a learned rotation before PQ, unit-length decoding)."""
    m = _DTYPE.fullmatch(dtype)
    return bool(m and m.group(1))


def train_and_encode(
    desc: np.ndarray, m: int, rotate: bool = False, seed: int = 1234
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(codes [N, m] uint8, centroids [m, 256, D/m] float32, rotation [D, D] float32 or None) of descriptors
    [N, D], learned on them; with `rotate` the codes are of x @ rotation.T (OPQ), else of x."""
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
    rotation = None
    if rotate:
        opq = faiss.OPQMatrix(d, m)
        opq.niter = OPQ_ITERATIONS
        opq.train(x)
        rotation = faiss.vector_to_array(opq.A).reshape(d, d).astype(np.float32)
        x = np.ascontiguousarray(x @ rotation.T)
    pq = faiss.ProductQuantizer(d, m, 8)
    pq.cp.min_points_per_centroid = MIN_TRAINING // CENTROIDS  # faiss warns below 39 per centroid by default
    pq.cp.seed = seed
    pq.train(x)
    codes = pq.compute_codes(x)
    centroids = faiss.vector_to_array(pq.centroids).reshape(m, CENTROIDS, d // m)
    return codes.astype(np.uint8), centroids.astype(np.float32), rotation


def decode(codes: np.ndarray, centroids: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
    """Descriptors [N, D] float32 rebuilt from codes [N, m] and centroids [m, 256, D/m]; with a rotation (OPQ)
    rotated back (x = y @ rotation) and L2-normalised."""
    m = centroids.shape[0]
    parts = [centroids[j][codes[:, j]] for j in range(m)]
    out = np.concatenate(parts, axis=1) if parts else np.zeros((len(codes), 0), np.float32)
    if rotation is None:
        return out
    out = out @ np.asarray(rotation, np.float32)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.maximum(norm, np.float32(1e-12))
