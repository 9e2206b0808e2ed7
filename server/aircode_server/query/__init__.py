"""Revisit and relocalization as pure functions over search scores (no I/O, no torch)."""

from .relocalize import FrameCandidate, MatchedPair, relocalize_dense, relocalize_frames
from .revisit import revisit_matches

__all__ = ["FrameCandidate", "MatchedPair", "relocalize_dense", "relocalize_frames", "revisit_matches"]
