"""Relocalization: rank stored frames by how well they explain a query frame's objects.

AirCode's semantic relocalization (no geometric verification): the similarity of a
stored frame F to the query is

    S(F) = sum over query objects q of  max_{o in F} sim(q, o),

where a query object only contributes when that best similarity is above ``min_score``
(strict ">", as in the paper; 0.95 in the authors' KITTI setup). Frames with no
contributing object are not candidates.

Two forms that must agree (tests check it):
* ``relocalize_frames``: over per-object shortlists (top-k hits from the index), what the
  server runs; exact whenever every object above ``min_score`` is in the shortlists;
* ``relocalize_dense``: over a full (Q, M) score matrix with an exclusion mask, in the
  manner of hloc's ``pairs_from_retrieval``.

Ranking: score descending, ties by ascending frame_id; within a frame, a query object's
best object is the highest score, ties by ascending object_id.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping, NamedTuple

import numpy as np

from ._hits import hit_pair


class MatchedPair(NamedTuple):
    region_index: int  # which query object
    object_id: int  # its best stored object in the candidate frame
    score: float


@dataclass
class FrameCandidate:
    frame_id: int
    score: float
    pairs: list[MatchedPair] = field(default_factory=list)  # by region_index


def _rank(cands: list[FrameCandidate], top_n: int) -> list[FrameCandidate]:
    cands.sort(key=lambda c: (-c.score, c.frame_id))
    return cands[:top_n]


def _check_top_n(top_n) -> int:
    top_n = int(top_n)
    if top_n < 1:
        raise ValueError(f"top_n must be >= 1, got {top_n}")
    return top_n


def relocalize_frames(
    hits_per_query_object: Mapping[int, Iterable] | Iterable[tuple[int, Iterable]],
    object_frame: Mapping[int, int],
    min_score: float | None,
    top_n: int,
) -> list[FrameCandidate]:
    """Frame candidates from per-query-object hit lists.

    ``hits_per_query_object``: ``{region_index: hits}`` or ``[(region_index, hits), ...]``;
    a hit is a store ``Hit`` or an ``(object_id, score)`` pair. ``object_frame`` maps
    object_id -> frame_id; hits on ids absent from it (e.g. deleted) are ignored.
    ``min_score`` None counts every similarity. Returns at most ``top_n`` candidates.
    """
    top_n = _check_top_n(top_n)
    items = hits_per_query_object.items() if isinstance(hits_per_query_object, Mapping) else hits_per_query_object
    # best[frame_id][region_index] = (score, object_id)
    best: dict[int, dict[int, tuple[float, int]]] = {}
    seen_regions: set[int] = set()
    for region_index, hits in items:
        region_index = int(region_index)
        if region_index in seen_regions:
            raise ValueError(f"region_index {region_index} given twice")
        seen_regions.add(region_index)
        for h in hits:
            object_id, score = hit_pair(h)
            if min_score is not None and not score > min_score:
                continue
            frame_id = object_frame.get(object_id)
            if frame_id is None:
                continue
            per_frame = best.setdefault(int(frame_id), {})
            cur = per_frame.get(region_index)
            if cur is None or score > cur[0] or (score == cur[0] and object_id < cur[1]):
                per_frame[region_index] = (score, object_id)
    cands = []
    for frame_id, per_frame in best.items():
        pairs = [MatchedPair(r, oid, s) for r, (s, oid) in sorted(per_frame.items())]
        # fsum: the total does not depend on summation order, so equal evidence gives
        # exactly equal scores and the frame_id tie-break applies.
        cands.append(FrameCandidate(frame_id, math.fsum(p.score for p in pairs), pairs))
    return _rank(cands, top_n)


def relocalize_dense(
    scores: np.ndarray,
    object_frame_ids: np.ndarray,
    min_score: float | None,
    top_n: int,
    exclude: np.ndarray | None = None,
    region_indices: np.ndarray | None = None,
    object_ids: np.ndarray | None = None,
) -> list[FrameCandidate]:
    """Frame candidates from a dense similarity matrix.

    ``scores``: (Q, M) similarities of Q query objects to M stored objects;
    ``object_frame_ids``: (M,) frame of each stored object; ``exclude``: (M,) or (Q, M)
    bool, True = may not match (e.g. frames too close in time); ``region_indices``: (Q,)
    (default 0..Q-1); ``object_ids``: (M,) (default 0..M-1).
    """
    top_n = _check_top_n(top_n)
    s = np.array(scores, dtype=np.float64)
    if s.ndim != 2:
        raise ValueError(f"scores must have shape (Q, M), got {s.shape}")
    q, m = s.shape
    frame_of = np.asarray(object_frame_ids, dtype=np.int64)
    if frame_of.shape != (m,):
        raise ValueError(f"object_frame_ids must have shape ({m},), got {frame_of.shape}")
    regions = np.arange(q) if region_indices is None else np.asarray(region_indices, dtype=np.int64)
    if regions.shape != (q,):
        raise ValueError(f"region_indices must have shape ({q},), got {regions.shape}")
    if np.unique(regions).size != q:
        raise ValueError("region_indices contain duplicates")
    oids = np.arange(m) if object_ids is None else np.asarray(object_ids, dtype=np.int64)
    if oids.shape != (m,):
        raise ValueError(f"object_ids must have shape ({m},), got {oids.shape}")
    if np.isnan(s).any():
        raise ValueError("scores contain NaN")
    if q == 0 or m == 0:
        return []
    if exclude is not None:
        ex = np.asarray(exclude, dtype=bool)
        if ex.shape not in ((m,), (q, m)):
            raise ValueError(f"exclude must have shape ({m},) or ({q}, {m}), got {ex.shape}")
        s[np.broadcast_to(ex, s.shape)] = -np.inf
    if min_score is not None:
        s[~(s > min_score)] = -np.inf

    # Group stored objects by frame and take the per-frame maximum for each query object.
    order = np.argsort(frame_of, kind="stable")
    frames, starts = np.unique(frame_of[order], return_index=True)
    best = np.maximum.reduceat(s[:, order], starts, axis=1)  # (Q, F)
    valid = np.isfinite(best)
    has = valid.any(axis=0)
    frame_idx = np.flatnonzero(has)
    cands = []
    for f in frame_idx:
        members = order[starts[f] : (starts[f + 1] if f + 1 < starts.size else m)]
        pairs = []
        for qi in np.flatnonzero(valid[:, f]):
            tied = members[s[qi, members] == best[qi, f]]
            j = tied[np.argmin(oids[tied])]
            pairs.append(MatchedPair(int(regions[qi]), int(oids[j]), float(s[qi, j])))
        pairs.sort(key=lambda p: p.region_index)
        cands.append(FrameCandidate(int(frames[f]), math.fsum(p.score for p in pairs), pairs))
    return _rank(cands, top_n)
