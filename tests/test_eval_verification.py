"""Geometric verification of a relocalization shortlist (evaluation.verification)."""

from __future__ import annotations

import numpy as np
import pytest
from aircode_server.evaluation.verification import (
    VerifyConf,
    count_inliers,
    ratio_matches,
    verified_scores,
)


def _camera_views(n: int = 300, seed: int = 0, noise_px: float = 0.3):
    """One cloud of 3-D points (a non-planar scene) seen by two cameras ~1 m apart, each point
    with one random descriptor: the key-points of two views of one place."""
    rng = np.random.default_rng(seed)
    points = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 9, n)])
    k = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])

    def project(rotation_y: float, centre: np.ndarray) -> np.ndarray:
        c, s = np.cos(rotation_y), np.sin(rotation_y)
        r = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        cam = (points - centre) @ r  # world -> camera (r is world-from-camera)
        uv = cam @ k.T
        return uv[:, :2] / uv[:, 2:] + rng.normal(0, noise_px, (n, 2))

    desc = rng.normal(size=(n, 128)).astype(np.float32)
    a = {"keypoints": project(0.0, np.zeros(3)), "descriptors": desc, "width": 640, "height": 480}
    noisy = desc + rng.normal(0, 0.05, desc.shape).astype(np.float32)  # the same key-points, described again
    b = {"keypoints": project(0.15, np.array([1.0, 0.0, 0.2])), "descriptors": noisy, "width": 640, "height": 480}
    return a, b


def test_ratio_matches_keeps_only_distinct_nearest_neighbours():
    query = np.array([[0.0, 0.0], [5.0, 5.0], [10.0, 0.0]], np.float32)
    candidate = np.array([[0.1, 0.0], [5.0, 5.1], [5.1, 5.0], [20.0, 20.0]], np.float32)
    # Point 0: nearest candidate 0 at 0.1, next at ~7.1 -> kept. Point 1: two candidates at 0.1 (ratio 1,
    # ambiguous) -> dropped. Point 2: ~7.07 and ~7.14 (ratio 0.99) -> dropped.
    assert ratio_matches(query, candidate, 0.8).tolist() == [[0, 0]]
    assert ratio_matches(query, candidate, 1.0).tolist() == [[0, 0], [2, 2]]  # 1 is a tie, not strictly closer
    assert ratio_matches(query, candidate[:1], 0.8).shape == (0, 2)  # one candidate: no second neighbour
    assert ratio_matches(query[:0], candidate, 0.8).shape == (0, 2)


def test_two_views_of_one_place_have_many_inliers_unrelated_views_few():
    a, b = _camera_views()
    same = count_inliers(a, b)
    assert same >= 250  # of 300 true correspondences with 0.3 px noise
    rng = np.random.default_rng(1)
    other = {"keypoints": rng.uniform(0, 640, (300, 2)), "descriptors": rng.normal(size=(300, 128)).astype(np.float32),
             "width": 640, "height": 480}
    assert count_inliers(a, other) < 20
    # Matches alone are not enough: the same descriptors at scrambled positions fit no one geometry.
    scrambled = dict(b, keypoints=rng.permutation(b["keypoints"]))
    assert count_inliers(a, scrambled) < 0.3 * same


def test_too_few_matches_fit_no_geometry():
    a, b = _camera_views(n=7)
    assert count_inliers(a, b) == 0
    assert count_inliers(a, b, VerifyConf(min_matches=8)) == 0


def test_verified_scores_reranks_the_shortlist_only():
    scores = np.array([[0.9, 0.8, 0.7, 0.6, 0.5],
                       [0.1, 0.2, 0.3, 0.4, 0.5]])
    inliers = {(0, 0): 3, (0, 1): 40, (0, 2): 3, (1, 4): 0, (1, 3): 12, (1, 2): 0}
    out = verified_scores(scores, lambda q, j: inliers[(q, j)], top_k=3)
    # query 0: 1 (40 inliers), then 0 and 2 (3 each, by their score), then 3, 4 as they were
    assert list(np.argsort(-out[0], kind="stable")) == [1, 0, 2, 3, 4]
    assert list(np.argsort(-out[1], kind="stable")) == [3, 4, 2, 1, 0]
    # unverified entries keep their scores
    assert out[0, 3] == scores[0, 3] and out[1, 0] == scores[1, 0]


def test_verified_scores_never_takes_an_excluded_image():
    scores = np.array([[0.9, 0.8, 0.7]])
    exclude = np.array([[True, False, False]])
    asked = []

    def count(q, j):
        asked.append(j)
        return {1: 5, 2: 9}[j]

    out = verified_scores(scores, count, top_k=2, exclude=exclude)
    assert asked == [1, 2]
    assert out[0, 2] > out[0, 1] > out[0, 0]  # 2 has more inliers; 0 (excluded) is left as it was
    assert out[0, 0] == 0.9


@pytest.mark.parametrize("kwargs", [{"ratio": 0.0}, {"ratio": 1.5}, {"threshold": 0.0}, {"confidence": 1.0},
                                    {"min_matches": 7}])
def test_bad_conf_is_refused_by_name(kwargs):
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        VerifyConf(**kwargs)


def test_bad_top_k_is_refused():
    with pytest.raises(ValueError, match="top_k"):
        verified_scores(np.zeros((1, 2)), lambda q, j: 0, top_k=0)
