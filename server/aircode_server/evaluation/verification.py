"""Geometric verification of a relocalization shortlist (retrieval then local matching, as hloc
does): each query's top-k database images are re-ranked by how many of their key-point matches
with the query one epipolar geometry explains.

Matches: nearest neighbours of the query's key-point descriptors among the candidate's (L2),
kept by Lowe's ratio test; the geometry: a fundamental matrix fitted by RANSAC
(``cv2.findFundamentalMat``), whose inliers are the score. A fundamental matrix, not a
homography, because a place seen from two positions is not a plane.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class VerifyConf:
    """How a shortlist is verified; the defaults are the ones fixed before they were first scored."""

    ratio: float = 0.8  # Lowe's ratio test
    threshold: float = 0.004  # RANSAC distance, a share of the larger side of the two images (>= 1 px)
    confidence: float = 0.999
    min_matches: int = 8  # fewer ratio-test matches: no geometry is fitted, 0 inliers

    def __post_init__(self) -> None:
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"verification ratio must lie in (0, 1], got {self.ratio}")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"verification threshold must lie in (0, 1), got {self.threshold}")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"verification confidence must lie in (0, 1), got {self.confidence}")
        if self.min_matches < 8:
            raise ValueError(f"verification min_matches must be >= 8 (a fundamental matrix needs 8), got {self.min_matches}")


def ratio_matches(query: np.ndarray, candidate: np.ndarray, ratio: float) -> np.ndarray:
    """(n, D) and (m, D) key-point descriptors -> (k, 2) index pairs (query, candidate) whose nearest
    neighbour is closer than ``ratio`` times the second nearest (none when m < 2)."""
    if len(query) == 0 or len(candidate) < 2:
        return np.zeros((0, 2), int)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(np.asarray(query, np.float32), np.asarray(candidate, np.float32), k=2)
    pairs = [(m.queryIdx, m.trainIdx) for m, n in (p for p in knn if len(p) == 2) if m.distance < ratio * n.distance]
    return np.asarray(pairs, int).reshape(-1, 2)


def count_inliers(query: dict, candidate: dict, conf: VerifyConf = VerifyConf()) -> int:
    """Key-point matches between two images that one fundamental matrix explains. ``query`` and
    ``candidate``: {"keypoints": (N, 2) pixels, "descriptors": (N, D), "width", "height"}, as
    harness.FeatureCache gives them."""
    pairs = ratio_matches(query["descriptors"], candidate["descriptors"], conf.ratio)
    if len(pairs) < conf.min_matches:
        return 0
    side = max(query["width"], query["height"], candidate["width"], candidate["height"])
    pts_q = np.asarray(query["keypoints"], np.float64)[pairs[:, 0]]
    pts_c = np.asarray(candidate["keypoints"], np.float64)[pairs[:, 1]]
    _, mask = cv2.findFundamentalMat(pts_q, pts_c, cv2.FM_RANSAC, max(1.0, conf.threshold * side), conf.confidence)
    return 0 if mask is None else int(mask.ravel().astype(bool).sum())


def verified_scores(scores: np.ndarray, inliers: Callable[[int, int], int], top_k: int,
                    exclude: np.ndarray | None = None) -> np.ndarray:
    """(Q, DB) retrieval scores -> the same ranking with each query's top ``top_k`` database images
    (never an excluded one) re-ranked by ``inliers(q, j)`` (e.g. ``count_inliers`` of query q and
    database image j), ties by their score; they stay above every other image, whose order is kept."""
    if top_k < 1:
        raise ValueError(f"top_k must be >= 1, got {top_k}")
    scores = np.asarray(scores, np.float64)
    out = scores.copy()
    if scores.size == 0:
        return out
    lowest, highest = float(scores.min()), float(scores.max())
    span = highest - lowest + 1.0
    for q in range(scores.shape[0]):
        row = scores[q].copy()
        if exclude is not None:
            row[exclude[q]] = -np.inf
        for j in np.argsort(-row, kind="stable")[:top_k]:
            if np.isfinite(row[j]):
                # Above anything unverified, one span per inlier, then by the score (under one span).
                out[q, j] = highest + span * (1 + inliers(q, int(j))) + (scores[q, j] - lowest) / span
    return out
