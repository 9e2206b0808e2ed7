from __future__ import annotations

import pytest

from aircode_server.query import revisit_matches
from aircode_server.store import Hit


def test_threshold_k_and_order():
    hits = [Hit(5, 0.7), Hit(2, 0.95), Hit(9, 0.95), Hit(1, 0.5), Hit(3, 0.9)]
    out = revisit_matches(hits, min_score=0.6, k=3)
    # best first, equal scores by ascending object id
    assert out == [Hit(2, 0.95), Hit(9, 0.95), Hit(3, 0.9)]
    assert revisit_matches(hits, min_score=0.6, k=10) == [Hit(2, 0.95), Hit(9, 0.95), Hit(3, 0.9), Hit(5, 0.7)]


def test_threshold_is_strict_and_optional():
    hits = [(1, 0.8), (2, 0.8000001), (3, -0.2)]
    assert revisit_matches(hits, min_score=0.8, k=5) == [(2, 0.8000001)]
    assert revisit_matches(hits, min_score=None, k=5) == [(2, 0.8000001), (1, 0.8), (3, -0.2)]
    assert revisit_matches([], min_score=0.1, k=5) == []


def test_bad_input():
    with pytest.raises(ValueError, match="k must be"):
        revisit_matches([Hit(1, 0.5)], 0.0, 0)
    with pytest.raises(ValueError, match="NaN"):
        revisit_matches([Hit(1, float("nan"))], 0.0, 1)
    with pytest.raises(TypeError, match="object_id and score"):
        revisit_matches([object()], 0.0, 1)
