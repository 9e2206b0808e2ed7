"""Matching and retrieval metrics as pure functions of scores and labels.

Conventions (the paper's): a pair of objects is predicted to match when its cosine
similarity is strictly greater than the threshold. Undefined ratios (no predicted
positives, no true positives in the set) are reported as 0.0, never NaN, so that tables
and JSON stay numeric; the number of positives is always reported next to them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _as_scores_labels(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    labels = np.asarray(labels).reshape(-1)
    if scores.shape != labels.shape:
        raise ValueError(f"scores has shape {scores.shape}, labels has shape {labels.shape}; expected equal shapes")
    if not np.all(np.isfinite(scores)):
        raise ValueError("scores must be finite")
    return scores, labels.astype(bool)


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den > 0 else 0.0


@dataclass(frozen=True)
class ThresholdMetrics:
    threshold: float
    precision: float
    recall: float
    f1: float
    true_positives: int
    false_positives: int
    false_negatives: int

    def as_dict(self) -> dict:
        return {
            "threshold": self.threshold,
            "precision": self.precision,
            "recall": self.recall,
            "f1": self.f1,
            "tp": self.true_positives,
            "fp": self.false_positives,
            "fn": self.false_negatives,
        }


def precision_recall_f1(scores: np.ndarray, labels: np.ndarray, threshold: float) -> ThresholdMetrics:
    """Precision, recall and F1 of the decision ``score > threshold``."""
    scores, labels = _as_scores_labels(scores, labels)
    predicted = scores > threshold
    tp = int(np.count_nonzero(predicted & labels))
    fp = int(np.count_nonzero(predicted & ~labels))
    fn = int(np.count_nonzero(~predicted & labels))
    precision = _ratio(tp, tp + fp)
    recall = _ratio(tp, tp + fn)
    f1 = _ratio(2 * precision * recall, precision + recall)
    return ThresholdMetrics(float(threshold), precision, recall, f1, tp, fp, fn)


def precision_recall_curve(
    scores: np.ndarray, labels: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PR curve over every distinct score, highest first.

    Returns ``(precision, recall, thresholds)``, each (K,) for K distinct scores; point k
    is the decision ``score >= thresholds[k]``. Tied scores form one point, because no
    threshold can separate them.
    """
    scores, labels = _as_scores_labels(scores, labels)
    if scores.size == 0:
        empty = np.zeros(0, dtype=np.float64)
        return empty, empty, empty
    order = np.argsort(-scores, kind="mergesort")
    sorted_scores = scores[order]
    sorted_labels = labels[order]
    tp = np.cumsum(sorted_labels)
    fp = np.cumsum(~sorted_labels)
    # Last index of every run of tied scores.
    last_of_run = np.r_[np.nonzero(np.diff(sorted_scores))[0], sorted_scores.size - 1]
    tp, fp = tp[last_of_run].astype(np.float64), fp[last_of_run].astype(np.float64)
    num_pos = float(labels.sum())
    precision = tp / (tp + fp)
    recall = tp / num_pos if num_pos > 0 else np.zeros_like(tp)
    return precision, recall, sorted_scores[last_of_run]


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the PR curve as the step sum ``sum_k (R_k - R_{k-1}) P_k``.

    This is the non-interpolated average precision (as scikit-learn computes it): it
    does not draw straight lines between PR points, which would overstate the area.
    0.0 when there are no positives.
    """
    precision, recall, _ = precision_recall_curve(scores, labels)
    if recall.size == 0 or recall[-1] == 0:
        return 0.0
    recall_steps = np.diff(np.r_[0.0, recall])
    return float(np.sum(recall_steps * precision))


def best_f1_threshold(scores: np.ndarray, labels: np.ndarray) -> ThresholdMetrics:
    """The threshold that maximises F1 of ``score > threshold``.

    The returned threshold lies halfway between the lowest accepted score and the next
    lower distinct score, so it generalises to unseen scores rather than sitting exactly
    on a training value. Use it on validation data only.
    """
    scores, labels = _as_scores_labels(scores, labels)
    if scores.size == 0 or not labels.any():
        return precision_recall_f1(scores, labels, 1.0)
    precision, recall, thresholds = precision_recall_curve(scores, labels)
    f1 = np.where(precision + recall > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-12), 0.0)
    k = int(np.argmax(f1))
    lower = thresholds[k + 1] if k + 1 < thresholds.size else thresholds[k] - 1e-3
    threshold = 0.5 * (thresholds[k] + lower)
    return precision_recall_f1(scores, labels, threshold)


def downsample_curve(precision: np.ndarray, recall: np.ndarray, max_points: int = 200) -> dict:
    """A PR curve small enough for results.json, keeping its first and last points."""
    n = precision.size
    if n <= max_points:
        keep = np.arange(n)
    else:
        keep = np.unique(np.r_[np.linspace(0, n - 1, max_points).round().astype(int), n - 1])
    return {
        "precision": [round(float(v), 5) for v in precision[keep]],
        "recall": [round(float(v), 5) for v in recall[keep]],
    }


def _retrieval_inputs(
    score_matrix: np.ndarray, positive_mask: np.ndarray, exclude_mask: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked (Q, M) scores (float64), positives and exclusions (bool; none excluded when None)."""
    scores = np.asarray(score_matrix, dtype=np.float64)
    positives = np.asarray(positive_mask, dtype=bool)
    if scores.ndim != 2 or positives.shape != scores.shape:
        raise ValueError(
            f"score_matrix has shape {scores.shape}, positive_mask has shape {positives.shape}; "
            "expected two equal (Q, M) shapes"
        )
    if exclude_mask is None:
        return scores, positives, np.zeros(scores.shape, bool)
    exclude = np.asarray(exclude_mask, dtype=bool)
    if exclude.shape != scores.shape:
        raise ValueError(f"exclude_mask has shape {exclude.shape}, expected {scores.shape}")
    return scores, positives, exclude


def recall_at_k(
    score_matrix: np.ndarray,
    positive_mask: np.ndarray,
    ks: tuple[int, ...] = (1, 5),
    exclude_mask: np.ndarray | None = None,
) -> dict:
    """Retrieval recall@k: the share of queries with a positive among their top-k results.

    ``score_matrix`` (Q, M) query-to-database scores, ``positive_mask`` (Q, M) bool,
    ``exclude_mask`` (Q, M) bool entries that are never ranked (e.g. the query itself in
    leave-one-out). Queries without any (non-excluded) positive are left out and counted.
    Returns ``{"recall@k": float, ..., "num_queries": int, "queries_without_positive": int,
    "ranks": [first positive rank per counted query, 1-based]}``.
    """
    scores, positives, exclude = _retrieval_inputs(score_matrix, positive_mask, exclude_mask)
    scores = np.where(exclude, -np.inf, scores)
    positives = positives & ~exclude
    ranks: list[int] = []
    skipped = 0
    for q in range(scores.shape[0]):
        if not positives[q].any():
            skipped += 1
            continue
        # Ties count against the query: a positive tied with a negative ranks after it.
        best_positive = scores[q][positives[q]].max()
        rank = int(np.count_nonzero(scores[q] > best_positive) + np.count_nonzero(
            (scores[q] == best_positive) & ~positives[q]
        )) + 1
        ranks.append(rank)
    result: dict = {}
    arr = np.asarray(ranks)
    for k in ks:
        result[f"recall@{k}"] = float(np.mean(arr <= k)) if arr.size else 0.0
    result["num_queries"] = int(arr.size)
    result["queries_without_positive"] = skipped
    result["ranks"] = ranks
    return result


def mean_average_precision(
    score_matrix: np.ndarray,
    positive_mask: np.ndarray,
    exclude_mask: np.ndarray | None = None,
) -> dict:
    """Retrieval mean average precision: each query's AP over its ranked database, averaged.

    The same inputs as ``recall_at_k``: excluded entries are never ranked, and queries without a
    (non-excluded) positive are left out and counted. A query's AP is ``average_precision`` of its
    row, so ties count as that function counts them. Returns ``{"mAP": float, "num_queries": int,
    "queries_without_positive": int, "aps": [AP per counted query], "query_indices": [its row]}``.
    """
    scores, positives, exclude = _retrieval_inputs(score_matrix, positive_mask, exclude_mask)
    keep = ~exclude
    aps: list[float] = []
    counted: list[int] = []
    skipped = 0
    for q in range(scores.shape[0]):
        labels = positives[q][keep[q]]
        if not labels.any():
            skipped += 1
            continue
        aps.append(average_precision(scores[q][keep[q]], labels))
        counted.append(q)
    return {"mAP": float(np.mean(aps)) if aps else 0.0, "num_queries": len(aps),
            "queries_without_positive": skipped, "aps": aps, "query_indices": counted}
