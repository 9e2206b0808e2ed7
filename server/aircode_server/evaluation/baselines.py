"""Baseline object descriptors on the same key-points AirCode gets.

* Mean pooling: the L2-normalised mean of an object's key-point descriptors (RootSIFT for
  the "sift" backend). The simplest order-invariant aggregate; what AirCode must beat.
* VLAD (Jegou et al. 2010, with the normalisation of Arandjelovic & Zisserman 2013):
  hard-assign every descriptor to a k-means word, sum the residuals per word,
  L2-normalise each word's block (intra-normalisation), signed square root (power
  normalisation), L2-normalise the whole. The codebook is learned on training images
  only (never on an evaluation set), with a seeded numpy k-means.

Both are pure numpy, so they run wherever the evaluation runs.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def _l2_normalize(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=axis, keepdims=True), 1e-12)


def _check_descriptors(descriptors: np.ndarray, dim: int | None, what: str) -> np.ndarray:
    d = np.asarray(descriptors, dtype=np.float32)
    if d.ndim != 2 or (dim is not None and d.shape[1] != dim):
        expected = f"(n, {dim})" if dim is not None else "(n, D)"
        raise ValueError(f"{what} has shape {d.shape}, expected {expected}")
    if d.shape[0] == 0:
        raise ValueError(f"{what} is empty; an object needs at least one key-point descriptor")
    return d


def mean_pool(descriptors: np.ndarray) -> np.ndarray:
    """(n, D) key-point descriptors -> (D,) unit-norm mean."""
    d = _check_descriptors(descriptors, None, "descriptors")
    return _l2_normalize(d.mean(axis=0)).astype(np.float32)


def mean_pool_sets(sets: list[np.ndarray]) -> np.ndarray:
    """[(n_i, D), ...] -> (M, D) float32."""
    if not sets:
        return np.zeros((0, 0), np.float32)
    return np.stack([mean_pool(s) for s in sets]).astype(np.float32)


# ---------------------------------------------------------------- k-means


kmeans_default_conf = {
    "num_words": 64,  # codebook size k; 64 x 128-d RootSIFT = 8192-d VLAD
    "iterations": 25,  # Lloyd iterations; the codebook barely moves after ~20 on SIFT
    "seed": 0,  # fixes k-means++ init and sampling, so a codebook is reproducible
    "max_samples": 60000,  # descriptors used to fit; more adds time, not quality
}


def _sq_distances(x: np.ndarray, centers: np.ndarray) -> np.ndarray:
    d = (x * x).sum(1)[:, None] - 2.0 * x @ centers.T + (centers * centers).sum(1)[None, :]
    return np.maximum(d, 0.0)


def kmeans(x: np.ndarray, **conf) -> np.ndarray:
    """Seeded k-means++ + Lloyd on (n, D) float data -> (k, D) float32 centres.

    Empty clusters are re-seeded at the points farthest from their centres, so k words
    always come back (n must be >= k).
    """
    conf = {**kmeans_default_conf, **conf}
    unknown = set(conf) - set(kmeans_default_conf)
    if unknown:
        raise ValueError(f"unknown kmeans conf keys {sorted(unknown)}; known: {sorted(kmeans_default_conf)}")
    x = _check_descriptors(x, None, "k-means data").astype(np.float64)
    k = int(conf["num_words"])
    rng = np.random.default_rng(conf["seed"])
    if x.shape[0] > conf["max_samples"]:
        x = x[rng.choice(x.shape[0], conf["max_samples"], replace=False)]
    if x.shape[0] < k:
        raise ValueError(f"k-means needs at least num_words={k} descriptors, got {x.shape[0]}")
    # k-means++ seeding: spread initial words over the data.
    centers = np.empty((k, x.shape[1]))
    centers[0] = x[rng.integers(x.shape[0])]
    closest = _sq_distances(x, centers[:1])[:, 0]
    for i in range(1, k):
        total = closest.sum()
        idx = rng.choice(x.shape[0], p=closest / total) if total > 0 else rng.integers(x.shape[0])
        centers[i] = x[idx]
        closest = np.minimum(closest, _sq_distances(x, centers[i : i + 1])[:, 0])
    for _ in range(int(conf["iterations"])):
        dist = _sq_distances(x, centers)
        assign = dist.argmin(1)
        counts = np.bincount(assign, minlength=k)
        sums = np.zeros_like(centers)
        np.add.at(sums, assign, x)
        empty = np.flatnonzero(counts == 0)
        nonempty = counts > 0
        centers[nonempty] = sums[nonempty] / counts[nonempty, None]
        if empty.size:
            far = np.argsort(-dist[np.arange(x.shape[0]), assign])[: empty.size]
            centers[empty] = x[far]
    return centers.astype(np.float32)


# ---------------------------------------------------------------- VLAD


@dataclass
class VladCodebook:
    centers: np.ndarray  # (k, D) float32 visual words
    source: str = ""  # what it was trained on, for the results file

    @property
    def num_words(self) -> int:
        return int(self.centers.shape[0])

    @property
    def dim(self) -> int:
        return int(self.centers.shape[0] * self.centers.shape[1])

    def save(self, path: Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, centers=self.centers, source=np.array(json.dumps(self.source)))

    @classmethod
    def load(cls, path: Path) -> VladCodebook:
        with np.load(Path(path)) as data:
            return cls(data["centers"].astype(np.float32), json.loads(str(data["source"])))

    @classmethod
    def train(cls, descriptors: np.ndarray, source: str = "", **conf) -> VladCodebook:
        return cls(kmeans(descriptors, **conf), source)


def vlad(descriptors: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """(n, D) descriptors, (k, D) words -> (k*D,) intra- + power- + L2-normalised VLAD."""
    centers = np.asarray(centers, np.float32)
    if centers.ndim != 2:
        raise ValueError(f"centers have shape {centers.shape}, expected (k, D)")
    d = _check_descriptors(descriptors, centers.shape[1], "descriptors")
    assign = _sq_distances(d.astype(np.float64), centers.astype(np.float64)).argmin(1)
    residuals = np.zeros(centers.shape, np.float64)
    np.add.at(residuals, assign, d - centers[assign])
    # Intra-normalisation: a word hit by many similar key-points (bursts) must not dominate.
    residuals = _l2_normalize(residuals, axis=1) * (np.linalg.norm(residuals, axis=1, keepdims=True) > 0)
    flat = residuals.reshape(-1)
    flat = np.sign(flat) * np.sqrt(np.abs(flat))
    return _l2_normalize(flat).astype(np.float32)


def vlad_sets(sets: list[np.ndarray], codebook: VladCodebook) -> np.ndarray:
    """[(n_i, D), ...] -> (M, k*D) float32."""
    if not sets:
        return np.zeros((0, codebook.dim), np.float32)
    return np.stack([vlad(s, codebook.centers) for s in sets]).astype(np.float32)
