"""Revisit: "have I seen this object before?" as a pure function over search hits."""

from __future__ import annotations

from typing import Iterable, TypeVar

from ._hits import hit_pair

H = TypeVar("H")


def revisit_matches(hits: Iterable[H], min_score: float | None, k: int) -> list[H]:
    """Keep hits with ``score > min_score`` (None = keep all), best first, at most ``k``.

    ``hits``: objects with ``object_id`` and ``score`` attributes (store ``Hit``) or
    ``(object_id, score)`` pairs; they are returned unchanged. The threshold is strict,
    as in AirCode ("a match when similarity > threshold"). Equal scores are ordered by
    ascending object id so results do not depend on the index's internal order.
    """
    k = int(k)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    keyed = []
    for h in hits:
        object_id, score = hit_pair(h)
        if min_score is None or score > min_score:
            keyed.append((-score, object_id, h))
    keyed.sort(key=lambda t: (t[0], t[1]))
    return [h for _, _, h in keyed[:k]]
