from __future__ import annotations

import numpy as np
import pytest

from aircode_server.query import MatchedPair, relocalize_dense, relocalize_frames
from aircode_server.store import Hit


def hand_case():
    """Two query objects (regions 0, 1), three stored frames (10, 20, 30), six objects.

    frame 10: objects 1, 2   frame 20: objects 3, 4   frame 30: objects 5, 6
    sims q0: o1 .96 o2 .97 o3 .99 o4 .50 o5 .98 o6 .10
    sims q1: o1 .40 o2 .99 o3 .30 o4 .20 o5 .97 o6 .96
    With min_score .95:
      frame 10 = best(q0)=.97 (o2) + best(q1)=.99 (o2) = 1.96
      frame 20 = .99 (o3) + nothing                     = 0.99
      frame 30 = .98 (o5) + .97 (o5)                     = 1.95
    """
    scores = np.array([[0.96, 0.97, 0.99, 0.50, 0.98, 0.10],
                       [0.40, 0.99, 0.30, 0.20, 0.97, 0.96]])
    object_ids = np.array([1, 2, 3, 4, 5, 6])
    frame_of = np.array([10, 10, 20, 20, 30, 30])
    return scores, object_ids, frame_of


def shortlists(scores, object_ids, k, region_indices=None):
    regions = range(scores.shape[0]) if region_indices is None else region_indices
    out = {}
    for r, row in zip(regions, scores):
        order = np.argsort(-row, kind="stable")[:k]
        out[int(r)] = [Hit(int(object_ids[j]), float(row[j])) for j in order]
    return out


def test_hand_made_case_shortlist():
    scores, object_ids, frame_of = hand_case()
    object_frame = dict(zip(object_ids.tolist(), frame_of.tolist()))
    cands = relocalize_frames(shortlists(scores, object_ids, 6), object_frame, min_score=0.95, top_n=5)
    assert [c.frame_id for c in cands] == [10, 30, 20]
    assert [c.score for c in cands] == pytest.approx([1.96, 1.95, 0.99])
    assert cands[0].pairs == [MatchedPair(0, 2, 0.97), MatchedPair(1, 2, 0.99)]
    assert cands[1].pairs == [MatchedPair(0, 5, 0.98), MatchedPair(1, 5, 0.97)]
    assert cands[2].pairs == [MatchedPair(0, 3, 0.99)]
    assert [c.frame_id for c in relocalize_frames(shortlists(scores, object_ids, 6), object_frame, 0.95, 2)] == [10, 30]
    # A higher threshold drops weak evidence: frame 10 keeps only q1 (.99), frame 20 q0 (.99).
    top = relocalize_frames(shortlists(scores, object_ids, 6), object_frame, 0.985, 5)
    assert [(c.frame_id, round(c.score, 6)) for c in top] == [(10, 0.99), (20, 0.99)]


def test_hand_made_case_dense_and_exclusion():
    scores, object_ids, frame_of = hand_case()
    cands = relocalize_dense(scores, frame_of, 0.95, 5, object_ids=object_ids)
    assert [c.frame_id for c in cands] == [10, 30, 20]
    assert [c.score for c in cands] == pytest.approx([1.96, 1.95, 0.99])
    # Excluding frame 10 (e.g. too close in time) promotes frame 30.
    cands = relocalize_dense(scores, frame_of, 0.95, 5, exclude=frame_of == 10, object_ids=object_ids)
    assert [c.frame_id for c in cands] == [30, 20]
    # Per-query exclusion: object 2 may not match query 1 only.
    ex = np.zeros(scores.shape, bool)
    ex[1, 1] = True
    cands = relocalize_dense(scores, frame_of, 0.95, 5, exclude=ex, object_ids=object_ids)
    assert [c.frame_id for c in cands] == [30, 20, 10]
    assert cands[2].pairs == [MatchedPair(0, 2, 0.97)]


def test_ties_are_broken_by_frame_id_then_object_id():
    hits = {0: [Hit(7, 0.9), Hit(3, 0.9), Hit(8, 0.9)], 4: [(3, 0.5), (8, 0.5)]}
    object_frame = {7: 2, 3: 1, 8: 2}
    cands = relocalize_frames(hits, object_frame, 0.0, 5)
    # Both frames score 1.4; frame 1 first. In frame 2, q0 ties o7/o8 -> o7.
    assert [(c.frame_id, c.score) for c in cands] == [(1, pytest.approx(1.4)), (2, pytest.approx(1.4))]
    assert cands[1].pairs == [MatchedPair(0, 7, 0.9), MatchedPair(4, 8, 0.5)]
    # Reordering the input changes nothing.
    rev = relocalize_frames([(4, hits[4][::-1]), (0, hits[0][::-1])], object_frame, 0.0, 5)
    assert rev == cands


def test_unknown_objects_and_bad_input():
    cands = relocalize_frames({0: [Hit(1, 0.99), Hit(2, 0.98)]}, {2: 5}, 0.5, 3)
    assert [(c.frame_id, c.pairs) for c in cands] == [(5, [MatchedPair(0, 2, 0.98)])]
    assert relocalize_frames({}, {}, 0.5, 3) == []
    with pytest.raises(ValueError, match="top_n"):
        relocalize_frames({}, {}, 0.5, 0)
    with pytest.raises(ValueError, match="twice"):
        relocalize_frames([(0, []), (0, [])], {}, 0.5, 1)
    with pytest.raises(ValueError, match=r"object_frame_ids must have shape \(3,\), got \(2,\)"):
        relocalize_dense(np.zeros((2, 3)), np.zeros(2), 0.5, 1)
    with pytest.raises(ValueError, match=r"exclude must have shape"):
        relocalize_dense(np.zeros((2, 3)), np.zeros(3), 0.5, 1, exclude=np.zeros(2, bool))
    assert relocalize_dense(np.zeros((0, 3)), np.zeros(3), 0.5, 1) == []


@pytest.mark.parametrize("seed", range(5))
def test_shortlist_agrees_with_dense(seed):
    rng = np.random.default_rng(seed)
    q, m, n_frames = 6, 120, 25
    x = rng.standard_normal((q + m, 16)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    scores = (x[:q] @ x[q:].T).astype(np.float32).astype(np.float64)
    frame_of = rng.integers(100, 100 + n_frames, size=m)
    object_ids = rng.choice(10_000, size=m, replace=False)
    regions = np.array([3, 0, 7, 1, 2, 9])
    min_score = 0.3
    dense = relocalize_dense(scores, frame_of, min_score, 10, region_indices=regions, object_ids=object_ids)
    object_frame = dict(zip(object_ids.tolist(), frame_of.tolist()))
    # Full shortlists: exactly the dense answer.
    full = relocalize_frames(shortlists(scores, object_ids, m, regions), object_frame, min_score, 10)
    assert [(c.frame_id, c.pairs) for c in full] == [(c.frame_id, c.pairs) for c in dense]
    assert [c.score for c in full] == pytest.approx([c.score for c in dense])
    # Shortlists holding every object above the threshold are enough.
    k = int((scores > min_score).sum(axis=1).max())
    short = relocalize_frames(shortlists(scores, object_ids, k, regions), object_frame, min_score, 10)
    assert [(c.frame_id, c.pairs) for c in short] == [(c.frame_id, c.pairs) for c in dense]
    # Exclusion mask == dropping those objects from the shortlist input.
    excluded_frames = set(rng.choice(np.unique(frame_of), 5, replace=False).tolist())
    ex = np.isin(frame_of, list(excluded_frames))
    dense_ex = relocalize_dense(scores, frame_of, min_score, 10, exclude=ex, region_indices=regions, object_ids=object_ids)
    sl = shortlists(scores, object_ids, m, regions)
    sl = {r: [h for h in hs if object_frame[h.object_id] not in excluded_frames] for r, hs in sl.items()}
    short_ex = relocalize_frames(sl, object_frame, min_score, 10)
    assert [(c.frame_id, c.pairs) for c in short_ex] == [(c.frame_id, c.pairs) for c in dense_ex]
    assert not excluded_frames & {c.frame_id for c in dense_ex}
    # And the dense scores follow the definition directly.
    for c in dense:
        members = frame_of == c.frame_id
        best = scores[:, members].max(axis=1)
        assert c.score == pytest.approx(best[best > min_score].sum())
