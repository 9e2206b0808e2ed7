"""Reading a hit that is either a store ``Hit`` or an ``(object_id, score)`` pair."""

from __future__ import annotations

import math


def hit_pair(h) -> tuple[int, float]:
    if hasattr(h, "object_id") and hasattr(h, "score"):
        object_id, score = h.object_id, h.score
    else:
        try:
            object_id, score = h
        except (TypeError, ValueError):
            raise TypeError(f"a hit must have object_id and score, or be a pair, got {h!r}") from None
    score = float(score)
    if math.isnan(score):
        raise ValueError(f"hit for object {object_id} has a NaN score")
    return int(object_id), score
