"""VLAD over local descriptors (Jegou et al. 2010) with a per-region codebook: the default global descriptor.

describe(): hard-assign to the nearest centroid, sum residuals, intra-normalise each cluster block
(Arandjelovic & Zisserman 2013), signed square root, L2; then optionally PCA-whiten and L2 again.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spotter.errors import InputError

FORMAT_VERSION = 1
_ARRAYS = ("centroids", "pca_mean", "pca_components", "pca_scale")


def _rows_l2(x: np.ndarray) -> np.ndarray:
    """Each row scaled to unit L2 norm; zero rows stay zero (no NaN)."""
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.where(norm > 0, x / np.where(norm > 0, norm, 1.0), 0.0)


def _check_descriptors(descriptors: np.ndarray, dim: int | None = None) -> np.ndarray:
    d = np.asarray(descriptors)
    if d.ndim != 2 or (dim is not None and d.shape[1] != dim):
        want = f"[N, {dim}]" if dim is not None else "[N, D]"
        raise InputError(f"VLAD needs descriptors shaped {want}, got {d.shape}")
    if d.size and not np.all(np.isfinite(d)):
        raise InputError("VLAD descriptors contain NaN or infinite values")
    return d.astype(np.float32)


def _vlad(d: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Raw normalised VLAD [K*D] (float64) of descriptors d [N,D]: residual sums, intra-norm, signed sqrt, L2."""
    k, dim = centroids.shape
    c = centroids.astype(np.float64)
    x = d.astype(np.float64)
    if len(x) == 0:
        return np.zeros(k * dim)
    dist = (x * x).sum(1)[:, None] - 2.0 * x @ c.T + (c * c).sum(1)[None, :]
    assign = dist.argmin(axis=1)
    v = np.zeros((k, dim))
    np.add.at(v, assign, x - c[assign])
    v = _rows_l2(v)
    v = np.sign(v) * np.sqrt(np.abs(v))
    return _rows_l2(v.reshape(1, -1))[0]


@dataclass(frozen=True, eq=False)
class VladCodebook:
    """k-means centroids [K,D] and an optional PCA-whitening (mean [K*D], components [P,K*D], scale [P])."""

    centroids: np.ndarray
    pca_mean: np.ndarray | None = None
    pca_components: np.ndarray | None = None
    pca_scale: np.ndarray | None = None

    @property
    def k(self) -> int:
        """Number of clusters."""
        return int(self.centroids.shape[0])

    @property
    def descriptor_dim(self) -> int:
        """Dimension of the local descriptors this codebook aggregates."""
        return int(self.centroids.shape[1])

    @property
    def dim(self) -> int:
        """Dimension of the global vector: P with PCA, else K*D."""
        return int(self.pca_components.shape[0]) if self.pca_components is not None else self.k * self.descriptor_dim

    @property
    def id(self) -> str:
        """Stable 16-hex id: sha256 over every array's name, dtype, shape and bytes."""
        h = hashlib.sha256(f"vlad-v{FORMAT_VERSION}".encode())
        for name in _ARRAYS:
            arr = getattr(self, name)
            arr = np.zeros(0, np.float32) if arr is None else np.ascontiguousarray(arr)
            h.update(f"{name}:{arr.dtype.str}:{arr.shape}".encode())
            h.update(arr.tobytes())
        return h.hexdigest()[:16]

    @classmethod
    def train(
        cls,
        descriptors: np.ndarray,
        k: int,
        pca_dim: int | None = None,
        seed: int = 0,
        offsets: np.ndarray | None = None,
    ) -> VladCodebook:
        """k-means (scipy kmeans2, k-means++ init, seeded) on local descriptors [N,D]; PCA-whitening when pca_dim.

        PCA is learned on the VLAD vectors of the training images, so it needs `offsets` ([I+1] CSR row offsets
        of each image's descriptors). P = min(pca_dim, rank of those vectors): few images give fewer dimensions.
        """
        from scipy.cluster.vq import kmeans2

        d = _check_descriptors(descriptors)
        if int(k) < 1:
            raise InputError(f"VLAD needs at least 1 cluster, got k={k}")
        if len(d) < k:
            raise InputError(f"VLAD codebook with k={k} needs at least {k} descriptors, got {len(d)}")
        # scipy kmeans2 rather than a hand-written Lloyd loop: seeded k-means++ init, deterministic per seed
        centroids, _ = kmeans2(d.astype(np.float64), int(k), iter=25, minit="++", seed=int(seed))
        centroids = centroids.astype(np.float32)
        if pca_dim is None:
            return cls(centroids)
        if offsets is None:
            raise InputError("VLAD PCA is learned on per-image VLAD vectors: pass offsets (CSR rows per image)")
        off = np.asarray(offsets, dtype=np.int64)
        if off.ndim != 1 or len(off) < 2 or off[0] != 0 or off[-1] != len(d) or np.any(np.diff(off) < 0):
            raise InputError(f"offsets must be non-decreasing CSR offsets from 0 to {len(d)}")
        if int(pca_dim) < 1:
            raise InputError(f"pca_dim must be at least 1, got {pca_dim}")
        vlads = np.stack([_vlad(d[a:b], centroids) for a, b in zip(off[:-1], off[1:], strict=True)])
        mean = vlads.mean(axis=0)
        _, s, vt = np.linalg.svd(vlads - mean, full_matrices=False)
        rank = int(np.sum(s > 1e-6 * max(float(s[0]), 1e-30))) if len(s) else 0
        p = min(int(pca_dim), rank)
        if p < 1:
            raise InputError("VLAD PCA needs at least two distinct training images")
        eig = s[:p] ** 2 / max(len(vlads) - 1, 1)
        return cls(
            centroids,
            mean.astype(np.float32),
            vt[:p].astype(np.float32),
            (1.0 / np.sqrt(eig)).astype(np.float32),
        )

    def describe(self, descriptors: np.ndarray) -> np.ndarray:
        """Global vector [dim] float32, unit L2 norm; an empty descriptor set gives the zero vector."""
        d = _check_descriptors(descriptors, self.descriptor_dim)
        if len(d) == 0:
            return np.zeros(self.dim, np.float32)
        v = _vlad(d, self.centroids)
        if self.pca_components is not None:
            v = ((v - self.pca_mean) @ self.pca_components.T.astype(np.float64)) * self.pca_scale
            v = _rows_l2(v[None])[0]
        return v.astype(np.float32)

    def save(self, path: str | Path) -> Path:
        """Write the codebook as .npz (plain arrays, no pickle); returns the path written."""
        p = Path(path)
        if p.suffix != ".npz":
            p = p.with_suffix(".npz")
        p.write_bytes(self.to_bytes())
        return p

    def to_bytes(self) -> bytes:
        """The .npz file content, for storing the codebook inside a tile, catalog or bundle."""
        arrays = {name: getattr(self, name) for name in _ARRAYS if getattr(self, name) is not None}
        buf = io.BytesIO()
        np.savez(buf, format_version=np.array(FORMAT_VERSION), **arrays)
        return buf.getvalue()

    @classmethod
    def load(cls, path: str | Path) -> VladCodebook:
        """Read a codebook written by save(); InputError for a missing or malformed file."""
        p = Path(path)
        if not p.is_file():
            raise InputError(f"VLAD codebook not found: {p}")
        return cls._from_npz(p, str(p))

    @classmethod
    def from_bytes(cls, data: bytes) -> VladCodebook:
        """Read a codebook from to_bytes() output; InputError when malformed."""
        return cls._from_npz(io.BytesIO(data), "codebook bytes")

    @classmethod
    def _from_npz(cls, source: Path | io.BytesIO, p: str) -> VladCodebook:
        try:
            with np.load(source, allow_pickle=False) as z:
                data = {name: z[name] for name in z.files}
        except (OSError, ValueError) as exc:
            raise InputError(f"{p} is not a VLAD codebook (.npz): {exc}") from exc
        version = int(data.get("format_version", -1))
        if version != FORMAT_VERSION:
            raise InputError(f"{p}: unsupported VLAD codebook format {version} (expected {FORMAT_VERSION})")
        if "centroids" not in data or data["centroids"].ndim != 2:
            raise InputError(f"{p}: VLAD codebook has no [K, D] centroids")
        pca = [data.get(n) for n in _ARRAYS[1:]]
        if any(a is None for a in pca) and not all(a is None for a in pca):
            raise InputError(f"{p}: VLAD codebook has an incomplete PCA (needs pca_mean, pca_components, pca_scale)")
        return cls(data["centroids"], *pca)
