"""How sure a difference between two methods is, on the eval's small sets.

Relocalization has 13-15 queries per set, so one query moves recall@1 by 7 points:
``wilson_interval`` gives each recall its 95 % interval and ``paired_recall`` the exact
two-sided sign (McNemar) test on the queries one method finds and the other does not.

Object matching pools a few thousand object pairs from ~100 frame pairs, and the pairs of
one frame pair are not independent (the same objects, the same light), so
``paired_bootstrap_ap`` resamples whole frame pairs with replacement, scores every method on
the same resamples, and reports each AP's percentile interval, the interval of the
reference's AP minus another's, and the share of resamples where the reference is ahead.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

CONFIDENCE = 0.95


def wilson_interval(successes: int, trials: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) for no trials."""
    if not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials, got {successes} of {trials}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    if trials == 0:
        return 0.0, 1.0
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # At 0 or all successes the bound is exactly 0 or 1 (the sum is off by rounding).
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return lo, hi


def sign_test_p(wins: int, losses: int) -> float:
    """Exact two-sided sign test: the chance of a split at least this uneven when each
    discordant case is a fair coin (McNemar's exact test). 1.0 with no discordant case."""
    if wins < 0 or losses < 0:
        raise ValueError(f"counts must be >= 0, got {wins} and {losses}")
    n = wins + losses
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(wins, losses) + 1))
    return min(1.0, 2.0 * tail / 2.0**n)


def paired_recall(ranks_a: list[int], ranks_b: list[int], k: int) -> dict:
    """Per-query comparison of two methods' first-positive ranks at recall@k."""
    a, b = np.asarray(ranks_a), np.asarray(ranks_b)
    if a.shape != b.shape:
        raise ValueError(f"the two methods ranked {a.size} and {b.size} queries; need the same queries")
    hit_a, hit_b = a <= k, b <= k
    wins, losses = int((hit_a & ~hit_b).sum()), int((~hit_a & hit_b).sum())
    return {
        "only_reference": wins,
        "only_other": losses,
        "both": int((hit_a & hit_b).sum()),
        "neither": int((~hit_a & ~hit_b).sum()),
        "p_value": sign_test_p(wins, losses),
    }


def paired_bootstrap_mean(
    values: dict[str, np.ndarray],
    reference: str,
    *,
    resamples: int = 1000,
    seed: int = 0,
    confidence: float = CONFIDENCE,
    blocks: np.ndarray | None = None,
) -> dict:
    """Bootstrap of a mean over queries (e.g. mAP from each query's AP): every resample draws as
    many queries as there are, with replacement, the same draw for every method, so differences are
    paired. ``blocks`` (one id per query) resamples whole blocks instead, each query weighted by its
    block's count, for queries that are not independent (neighbouring frames of one camera path).
    Returns each mean's percentile interval (``ci``) and, for every method but ``reference``, the
    reference's mean minus its own (``diff``), that difference's interval and the share of
    resamples where the reference is ahead (``share_ahead``; a tie counts half)."""
    arrays = {name: np.asarray(v, np.float64) for name, v in values.items()}
    if reference not in arrays:
        raise ValueError(f"reference {reference!r} is not among the methods {sorted(arrays)}")
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    n = arrays[reference].size
    if any(v.shape != (n,) for v in arrays.values()):
        raise ValueError(f"every method needs one value per query, the same queries: got shapes "
                         f"{ {k: v.shape for k, v in arrays.items()} }")
    block_of = np.arange(n) if blocks is None else np.unique(np.asarray(blocks), return_inverse=True)[1].reshape(-1)
    if block_of.shape != (n,):
        raise ValueError(f"blocks needs one id per query ({n}), got {np.shape(blocks)}")
    num_blocks = int(block_of.max()) + 1 if n else 0
    out: dict = {"unit": "query" if blocks is None else "block of queries", "num_queries": n, "num_blocks": num_blocks,
                 "resamples": resamples, "seed": seed, "confidence": confidence, "reference": reference, "ci": {},
                 "vs_reference": {}}
    if n == 0:
        return out
    counts = np.random.default_rng(seed).multinomial(num_blocks, np.full(num_blocks, 1.0 / num_blocks), size=resamples)
    weights = counts[:, block_of].astype(np.float64)
    weights /= weights.sum(axis=1, keepdims=True)
    means = {name: weights @ v for name, v in arrays.items()}
    lo_q, hi_q = 100 * (1 - confidence) / 2, 100 * (1 + confidence) / 2
    for name, m in means.items():
        out["ci"][name] = [float(np.percentile(m, lo_q)), float(np.percentile(m, hi_q))]
    for name, m in means.items():
        if name == reference:
            continue
        delta = means[reference] - m
        out["vs_reference"][name] = {
            "diff": float(arrays[reference].mean() - arrays[name].mean()),
            "ci": [float(np.percentile(delta, lo_q)), float(np.percentile(delta, hi_q))],
            "share_ahead": float(np.mean(delta > 1e-12) + 0.5 * np.mean(np.abs(delta) <= 1e-12)),
        }
    return out


def retrieval_statistics(methods: dict[str, dict], ks: tuple[int, ...], reference: str | None,
                         confidence: float = CONFIDENCE) -> dict:
    """Hit counts and Wilson intervals per method and k (added to each ``recall_at_k`` result
    in place), and the paired tests of ``reference`` against every other method."""
    for res in methods.values():
        ranks = np.asarray(res["ranks"])
        for k in ks:
            hits = int((ranks <= k).sum())
            res[f"hits@{k}"] = hits
            res[f"ci@{k}"] = list(wilson_interval(hits, int(ranks.size), confidence))
    out: dict = {"confidence": confidence, "reference": reference, "paired": {}}
    if reference in methods:
        for name, res in methods.items():
            if name != reference:
                out["paired"][name] = {
                    str(k): paired_recall(methods[reference]["ranks"], res["ranks"], k) for k in ks
                }
    return out


def _weighted_ap(sorted_labels: np.ndarray, last_of_run: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """AP (metrics.average_precision's step sum, ties as one point) of each row of ``weights``,
    (R, N) multiplicities of the N pairs already sorted by score."""
    tp = np.cumsum(weights * sorted_labels, axis=1)[:, last_of_run]
    seen = np.cumsum(weights, axis=1)[:, last_of_run]
    num_pos = tp[:, -1:]
    precision = np.divide(tp, seen, out=np.zeros_like(tp), where=seen > 0)
    recall = np.divide(tp, num_pos, out=np.zeros_like(tp), where=num_pos > 0)
    steps = np.diff(recall, axis=1, prepend=0.0)
    return (steps * precision).sum(axis=1)


def paired_bootstrap_ap(
    scores: dict[str, np.ndarray],
    labels: np.ndarray,
    blocks: np.ndarray,
    reference: str | None,
    *,
    resamples: int = 1000,
    seed: int = 0,
    confidence: float = CONFIDENCE,
    chunk: int = 100,
) -> dict:
    """Block bootstrap of AP: ``blocks`` (N,) gives each pair's frame pair; every resample
    draws as many frame pairs as there are, with replacement, and weights each pair by its
    frame pair's count. All methods see the same resamples, so differences are paired."""
    labels = np.asarray(labels, bool)
    blocks = np.asarray(blocks)
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    if labels.shape != blocks.shape or any(np.shape(s) != labels.shape for s in scores.values()):
        raise ValueError("scores, labels and blocks must have one entry per pair")
    _, block_of = np.unique(blocks, return_inverse=True)
    num_blocks = int(block_of.max()) + 1 if block_of.size else 0
    lo_q, hi_q = 100 * (1 - confidence) / 2, 100 * (1 + confidence) / 2
    out: dict = {"unit": "frame pair", "num_blocks": num_blocks, "resamples": resamples, "seed": seed,
                 "confidence": confidence, "reference": reference, "ap_ci": {}, "vs_reference": {}}
    if num_blocks == 0 or not labels.any():
        return out
    rng = np.random.default_rng(seed)
    counts = rng.multinomial(num_blocks, np.full(num_blocks, 1.0 / num_blocks), size=resamples).astype(np.float64)
    aps: dict[str, np.ndarray] = {}
    for name, s in scores.items():
        s = np.asarray(s, np.float64)
        order = np.argsort(-s, kind="mergesort")
        sorted_scores = s[order]
        last_of_run = np.r_[np.nonzero(np.diff(sorted_scores))[0], sorted_scores.size - 1]
        sorted_labels = labels[order].astype(np.float64)
        sorted_block = block_of[order]
        aps[name] = np.concatenate([
            _weighted_ap(sorted_labels, last_of_run, counts[i:i + chunk][:, sorted_block])
            for i in range(0, resamples, chunk)
        ])
        out["ap_ci"][name] = [float(np.percentile(aps[name], lo_q)), float(np.percentile(aps[name], hi_q))]
    if reference in aps:
        for name, ap in aps.items():
            if name == reference:
                continue
            diff = aps[reference] - ap
            out["vs_reference"][name] = {
                "difference_ci": [float(np.percentile(diff, lo_q)), float(np.percentile(diff, hi_q))],
                "share_reference_ahead": float(np.mean(diff > 0)),
            }
    return out
