"""The eval's statistics on cases whose intervals and p-values are known by hand."""

from __future__ import annotations

import numpy as np
import pytest

from aircode_server.evaluation.metrics import average_precision, recall_at_k
from aircode_server.evaluation.stats import (
    _weighted_ap,
    paired_bootstrap_ap,
    paired_bootstrap_mean,
    paired_recall,
    retrieval_statistics,
    sign_test_p,
    wilson_interval,
)


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(5, 10)  # the textbook case: 0.2366 - 0.7634
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert lo == pytest.approx(0.7225, abs=1e-4) and hi == 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)
    # Wider at 99 % than at 95 %.
    assert wilson_interval(6, 15, 0.99)[0] < wilson_interval(6, 15)[0]
    with pytest.raises(ValueError, match="successes <= trials"):
        wilson_interval(3, 2)


def test_sign_test_by_hand():
    assert sign_test_p(0, 0) == 1.0
    assert sign_test_p(1, 1) == 1.0
    assert sign_test_p(5, 0) == pytest.approx(2 / 32)
    assert sign_test_p(0, 6) == pytest.approx(2 / 64)
    assert sign_test_p(8, 2) == pytest.approx(2 * (1 + 10 + 45) / 1024)  # 0.109
    assert sign_test_p(2, 8) == sign_test_p(8, 2)
    with pytest.raises(ValueError):
        sign_test_p(-1, 2)


def test_paired_recall_counts_discordant_queries():
    a = [1, 1, 3, 1, 7]
    b = [1, 2, 1, 4, 9]
    t = paired_recall(a, b, 1)
    assert t == {"only_reference": 2, "only_other": 1, "both": 1, "neither": 1, "p_value": 1.0}
    t5 = paired_recall(a, b, 5)
    assert (t5["only_reference"], t5["only_other"], t5["both"], t5["neither"]) == (0, 0, 4, 1)
    with pytest.raises(ValueError, match="same queries"):
        paired_recall([1, 2], [1], 1)


def test_retrieval_statistics_adds_hits_and_intervals():
    positives = np.eye(4, dtype=bool)
    good = recall_at_k(np.eye(4) + 0.1, positives)
    bad = recall_at_k(np.eye(4)[::-1].copy(), positives)
    methods = {"aircode": good, "meanpool": bad}
    st = retrieval_statistics(methods, (1, 5), "aircode")
    assert good["hits@1"] == 4 and bad["hits@1"] == 0 and good["hits@5"] == 4
    assert good["ci@1"][1] == 1.0 and bad["ci@1"][0] == 0.0
    assert st["paired"]["meanpool"]["1"]["only_reference"] == 4
    assert st["paired"]["meanpool"]["1"]["p_value"] == pytest.approx(2 / 16)
    # No reference among the methods: counts, no tests.
    assert retrieval_statistics({"meanpool": bad}, (1,), "aircode")["paired"] == {}


def _sorted(scores, labels):
    order = np.argsort(-scores, kind="mergesort")
    s = scores[order]
    last = np.r_[np.nonzero(np.diff(s))[0], s.size - 1]
    return labels[order].astype(float), last, order


def test_weighted_ap_is_average_precision_of_the_repeated_pairs():
    rng = np.random.default_rng(3)
    scores = rng.integers(0, 12, 60) / 12.0  # many ties
    labels = rng.random(60) < 0.3
    sl, last, order = _sorted(scores, labels)
    ones = np.ones((1, 60))
    assert _weighted_ap(sl, last, ones)[0] == pytest.approx(average_precision(scores, labels))
    w = rng.integers(0, 4, 60)
    repeated = average_precision(np.repeat(scores, w), np.repeat(labels, w))
    assert _weighted_ap(sl, last, w[order][None, :].astype(float))[0] == pytest.approx(repeated)


def test_bootstrap_separates_a_clear_winner_and_ties_identical_methods():
    rng = np.random.default_rng(0)
    blocks = np.repeat(np.arange(30), 20)
    labels = rng.random(blocks.size) < 0.2
    perfect = labels + 0.01 * rng.random(blocks.size)
    noise = rng.random(blocks.size)
    out = paired_bootstrap_ap({"aircode": perfect, "meanpool": noise, "same": perfect.copy()}, labels, blocks,
                              "aircode", resamples=300, seed=1)
    assert out["num_blocks"] == 30 and out["ap_ci"]["aircode"] == [1.0, 1.0]
    lo, hi = out["ap_ci"]["meanpool"]
    assert lo < average_precision(noise, labels) < hi
    assert out["vs_reference"]["meanpool"]["difference_ci"][0] > 0.5
    assert out["vs_reference"]["meanpool"]["share_reference_ahead"] == 1.0
    assert out["vs_reference"]["same"] == {"difference_ci": [0.0, 0.0], "share_reference_ahead": 0.0}
    again = paired_bootstrap_ap({"aircode": perfect, "meanpool": noise}, labels, blocks, "aircode",
                                resamples=300, seed=1)
    assert again["ap_ci"]["meanpool"] == out["ap_ci"]["meanpool"]  # seeded


def test_bootstrap_rejects_mismatched_inputs():
    with pytest.raises(ValueError, match="one entry per pair"):
        paired_bootstrap_ap({"a": np.zeros(3)}, np.zeros(4, bool), np.zeros(4), "a")
    with pytest.raises(ValueError, match="resamples"):
        paired_bootstrap_ap({"a": np.zeros(3)}, np.zeros(3, bool), np.zeros(3), "a", resamples=0)
    empty = paired_bootstrap_ap({"a": np.zeros(3)}, np.zeros(3, bool), np.zeros(3), "a")
    assert empty["ap_ci"] == {}


def test_paired_bootstrap_mean_on_hand_made_queries():
    ref = np.array([1.0, 1.0, 0.5, 0.5])
    ahead = ref - 0.25  # behind the reference by 0.25 on every query: every resample says so
    mixed = np.array([1.0, 1.0, 0.5, 1.0])  # ahead on one query, level on the rest
    out = paired_bootstrap_mean({"ref": ref, "behind": ahead, "mixed": mixed, "same": ref.copy()}, "ref",
                                resamples=2000, seed=3)
    assert out["num_queries"] == 4 and out["unit"] == "query"
    behind = out["vs_reference"]["behind"]
    assert behind["diff"] == pytest.approx(0.25) and behind["ci"] == pytest.approx([0.25, 0.25])
    assert behind["share_ahead"] == 1.0
    m = out["vs_reference"]["mixed"]
    assert m["diff"] == pytest.approx(-0.125)
    # The one query mixed wins is drawn in most resamples (1 - (3/4)^4 = 68 %), never is it behind.
    assert m["ci"][0] == pytest.approx(-0.375) and m["ci"][1] == pytest.approx(0.0)
    assert m["share_ahead"] == pytest.approx(0.5 * 0.75**4, abs=0.03)
    assert out["vs_reference"]["same"]["share_ahead"] == 0.5 and out["vs_reference"]["same"]["ci"] == [0.0, 0.0]
    lo, hi = out["ci"]["ref"]
    assert 0.5 <= lo <= ref.mean() <= hi <= 1.0
    # Paired: the same draws for every method, so a reproducible seed gives the same figures.
    again = paired_bootstrap_mean({"ref": ref, "behind": ahead, "mixed": mixed, "same": ref.copy()}, "ref",
                                  resamples=2000, seed=3)
    assert again == out
    with pytest.raises(ValueError, match="same queries"):
        paired_bootstrap_mean({"ref": ref, "short": ref[:3]}, "ref")
    with pytest.raises(ValueError, match="not among"):
        paired_bootstrap_mean({"ref": ref}, "other")
    assert paired_bootstrap_mean({"ref": np.zeros(0)}, "ref")["vs_reference"] == {}


def test_paired_bootstrap_mean_resamples_whole_blocks():
    """Two blocks of two queries: a resample holds block 0 twice, once or not at all, never one query of it."""
    ref, other = np.array([1.0, 1.0, 0.0, 0.0]), np.zeros(4)
    out = paired_bootstrap_mean({"ref": ref, "other": other}, "ref", resamples=4000, seed=1, blocks=[7, 7, 2, 2])
    assert out["unit"] == "block of queries" and out["num_blocks"] == 2 and out["num_queries"] == 4
    vs = out["vs_reference"]["other"]
    assert vs["diff"] == pytest.approx(0.5) and vs["ci"] == [0.0, 1.0]
    # diff is 1, 0.5 or 0 with chances 1/4, 1/2, 1/4: ahead in 3/4 of the resamples, tied in 1/4.
    assert vs["share_ahead"] == pytest.approx(0.875, abs=0.02)
    # Query by query, the same data looks surer: a resample without either 1 (a tie) has chance 1/16 only.
    single = paired_bootstrap_mean({"ref": ref, "other": other}, "ref", resamples=4000, seed=1)
    assert single["num_blocks"] == 4 and single["vs_reference"]["other"]["share_ahead"] == pytest.approx(31 / 32, abs=0.01)
    with pytest.raises(ValueError, match="one id per query"):
        paired_bootstrap_mean({"ref": ref}, "ref", blocks=[0, 1])
