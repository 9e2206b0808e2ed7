"""AirCode training losses: matching (positive + hardest negative), sparse and dense location terms.

Notation: a batch holds n objects seen in two views; ``descriptors_a[i]`` and
``descriptors_b[i]`` are object i in the original and the warped view (L2-normalised,
so S = a . b is the cosine similarity). Every other object of the batch, in either view,
is a negative for object i.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

default_conf: dict[str, Any] = {
    "positive_margin": 1.0,  # positives are pushed up to this similarity: max(0, margin - S)
    "negative_margin": 0.2,  # negatives are pushed below this similarity: max(0, S - margin)
    "positive_weight": 0.5,  # weight of the positive term (AirCode config)
    "negative_weight": 1.0,  # weight of the hardest-negative term
    "negative_temperature": 0.0,  # 0: the paper's hardest negative; tau > 0: hinges weighted by softmax(S / tau)
    "sparse_weight": 0.1,  # weight of L_s (mean of L2-normalised location features)
    "dense_weight": 10.0,  # weight of L_d; note its floor: the term cannot reach 0 in 2048-d
    "dense_delta": 0.1,  # delta of L_d = max(0, delta - mean(normalize(sum_i x^L_i)))
}


def _check(name: str, tensor: torch.Tensor, ndim: int) -> None:
    if tensor.dim() != ndim:
        raise ValueError(f"{name} has shape {tuple(tensor.shape)}, expected {ndim} dimensions")


def matching_loss(
    descriptors_a: torch.Tensor,
    descriptors_b: torch.Tensor,
    *,
    positive_margin: float = 1.0,
    negative_margin: float = 0.2,
    negative_temperature: float = 0.0,
    not_negative: torch.Tensor | None = None,
    memory: torch.Tensor | None = None,
    memory_excluded: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """descriptors_a, descriptors_b: (n, D) L2-normalised, row i = the same object.

    Returns ``positive``: mean_i max(0, pm - S(a_i, b_i)); ``negative``: mean over all 2n
    descriptors of max(0, S_hardest - nm), where S_hardest is the largest similarity to any
    other object of the batch in either view (0 when n == 1: no negative exists);
    ``positive_score`` / ``negative_score``: detached means for logging.
    ``not_negative``: optional (n, n) bool, True where objects i and j are not negatives of
    each other in either view (a whole frame and the objects inside it).
    ``memory``: optional (m, D) L2-normalised descriptors of earlier batches (no gradient), extra
    negatives for the hardest-negative search (a cross-batch memory); ``memory_excluded``:
    (2n, m) bool, True where memory row j is not a negative of row i of [a; b] (the same image).
    ``negative_temperature``: 0 takes the single hardest negative (the paper); tau > 0 averages the
    hinges max(0, S_j - nm) of all negatives j (batch and memory) with weights softmax_j(S_j / tau),
    held fixed: never more than the hardest one's hinge, the near-hardest ones trained too (tau -> 0
    is the paper's).
    """
    _check("descriptors_a", descriptors_a, 2)
    if descriptors_b.shape != descriptors_a.shape:
        raise ValueError(f"descriptors_b has shape {tuple(descriptors_b.shape)}, expected {tuple(descriptors_a.shape)}")
    n = descriptors_a.shape[0]
    if n == 0:
        raise ValueError("matching_loss needs at least one object, got descriptors of shape (0, D)")
    if not negative_temperature >= 0.0:
        raise ValueError(f"negative_temperature must be >= 0 (0 = the hardest negative), got {negative_temperature}")
    if not_negative is not None and tuple(not_negative.shape) != (n, n):
        raise ValueError(f"not_negative has shape {tuple(not_negative.shape)}, expected {(n, n)}")
    positive_scores = (descriptors_a * descriptors_b).sum(dim=-1)
    positive = F.relu(positive_margin - positive_scores).mean()
    if n < 2:
        zero = descriptors_a.new_zeros(())
        return {
            "positive": positive,
            "negative": zero,
            "positive_score": positive_scores.mean().detach(),
            "negative_score": zero,
            "hardest_negative_score": zero,
        }
    both = torch.cat([descriptors_a, descriptors_b], dim=0)  # (2n, D)
    scores = both @ both.T  # (2n, 2n)
    object_id = torch.arange(n, device=both.device).repeat(2)
    same_object = object_id[:, None] == object_id[None, :]
    excluded = same_object
    if not_negative is not None:
        excluded = same_object | not_negative.to(device=both.device, dtype=torch.bool).repeat(2, 2)
    negative_scores = scores.masked_fill(excluded, float("-inf"))
    if memory is not None and memory.shape[0] > 0:
        if memory.dim() != 2 or memory.shape[1] != both.shape[1]:
            raise ValueError(f"memory has shape {tuple(memory.shape)}, expected (m, {both.shape[1]})")
        from_memory = both @ memory.detach().to(both.dtype).T  # (2n, m)
        if memory_excluded is not None:
            if tuple(memory_excluded.shape) != tuple(from_memory.shape):
                raise ValueError(f"memory_excluded has shape {tuple(memory_excluded.shape)}, expected {tuple(from_memory.shape)}")
            from_memory = from_memory.masked_fill(memory_excluded.to(device=both.device, dtype=torch.bool), float("-inf"))
        negative_scores = torch.cat([negative_scores, from_memory], dim=1)
    hardest = negative_scores.max(dim=1).values
    # An object whose every other object is excluded has no negative: it adds 0.
    none = torch.isinf(hardest)
    hardest = hardest.masked_fill(none, negative_margin)
    if negative_temperature > 0.0:
        # Each negative's hinge, weighted by softmax(S / tau) over the row's negatives (weights without gradient):
        # never above the hardest one's hinge, and the near-hardest negatives are pushed down too. An excluded
        # pair (S = -inf) has weight 0 and hinge 0; a row with no negative at all gets uniform weights (not
        # softmax's NaN) over hinges that are all 0, so it adds 0.
        weights = torch.softmax(negative_scores.masked_fill(none[:, None], 0.0).detach() / negative_temperature, dim=1)
        negative = (weights * F.relu(negative_scores - negative_margin)).sum(dim=1).mean()
    else:
        negative = F.relu(hardest - negative_margin).mean()
    off = scores[~excluded]
    return {
        "positive": positive,
        "negative": negative,
        "positive_score": positive_scores.mean().detach(),
        "negative_score": off.mean().detach(),
        "hardest_negative_score": hardest.mean().detach(),
    }


def sparse_loss(location: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L_s: mean over real key-points of mean(normalize_L2(x^L_i)); location (B, N, C), mask (B, N).

    For a non-negative unit vector the mean is its L1 norm / C: small when few entries are used.
    """
    _check("location", location, 3)
    if mask.shape != location.shape[:2]:
        raise ValueError(f"mask has shape {tuple(mask.shape)}, expected {tuple(location.shape[:2])}")
    real = location[mask.bool()]  # (M, C)
    if real.shape[0] == 0:
        raise ValueError("sparse_loss needs at least one real key-point")
    return F.normalize(real, p=2, dim=-1).mean()


def dense_loss(location: torch.Tensor, mask: torch.Tensor, delta: float = 0.1) -> torch.Tensor:
    """L_d: mean over objects of max(0, delta - mean(normalize_L2(sum_i x^L_i))).

    Rewards objects whose key-points together spread over many descriptor positions. In C
    dimensions the mean of a non-negative unit vector is at most 1/sqrt(C) (0.022 for 2048),
    so with delta = 0.1 the term never reaches zero: a constant push toward spreading.
    """
    _check("location", location, 3)
    if mask.shape != location.shape[:2]:
        raise ValueError(f"mask has shape {tuple(mask.shape)}, expected {tuple(location.shape[:2])}")
    pooled = (location * mask[..., None].to(location.dtype)).sum(dim=1)  # (B, C)
    return F.relu(delta - F.normalize(pooled, p=2, dim=-1).mean(dim=-1)).mean()


def aircode_loss(
    descriptors_a: torch.Tensor,
    descriptors_b: torch.Tensor,
    location: torch.Tensor,
    mask: torch.Tensor,
    conf: dict[str, Any] | None = None,
    not_negative: torch.Tensor | None = None,
    memory: torch.Tensor | None = None,
    memory_excluded: torch.Tensor | None = None,
    **kwargs: Any,
) -> dict[str, torch.Tensor]:
    """Weighted AirCode loss.

    descriptors_a, descriptors_b: (n, D) the same n objects in two views;
    location: (B, N, C) location features of every forward-pass row (both views), mask (B, N).
    memory / memory_excluded: extra negatives from earlier batches (see matching_loss).
    Returns ``total`` (differentiable) and the unweighted parts ``positive``, ``negative``,
    ``sparse``, ``dense`` plus score means for logging.
    """
    merged = {**default_conf, **(conf or {}), **kwargs}
    unknown = set(merged) - set(default_conf)
    if unknown:
        raise ValueError(f"unknown loss conf keys {sorted(unknown)}; known: {sorted(default_conf)}")
    parts = matching_loss(
        descriptors_a,
        descriptors_b,
        positive_margin=merged["positive_margin"],
        negative_margin=merged["negative_margin"],
        negative_temperature=merged["negative_temperature"],
        not_negative=not_negative,
        memory=memory,
        memory_excluded=memory_excluded,
    )
    parts["sparse"] = sparse_loss(location, mask)
    parts["dense"] = dense_loss(location, mask, delta=merged["dense_delta"])
    parts["total"] = (
        merged["positive_weight"] * parts["positive"]
        + merged["negative_weight"] * parts["negative"]
        + merged["sparse_weight"] * parts["sparse"]
        + merged["dense_weight"] * parts["dense"]
    )
    return parts
