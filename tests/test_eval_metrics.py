"""Metrics on hand-made cases whose precision / recall / F1 / AP are computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from aircode_server.evaluation.metrics import (
    average_precision,
    best_f1_threshold,
    downsample_curve,
    precision_recall_curve,
    precision_recall_f1,
    mean_average_precision,
    recall_at_k,
)


def test_perfect_ranking_has_ap_one():
    scores = np.array([0.9, 0.8, 0.3, 0.1])
    labels = np.array([1, 1, 0, 0])
    assert average_precision(scores, labels) == pytest.approx(1.0)


def test_reversed_ranking_ap_by_hand():
    # Positives at ranks 3 and 4: AP = 0.5 * 1/3 + 0.5 * 2/4.
    scores = np.array([0.9, 0.8, 0.3, 0.1])
    labels = np.array([0, 0, 1, 1])
    assert average_precision(scores, labels) == pytest.approx(0.5 / 3 + 0.5 * 0.5)


def test_mixed_case_by_hand():
    # Ranked labels 1 0 1 0: P@1 = 1 (R=.5), P@3 = 2/3 (R=1) -> AP = .5*1 + .5*2/3.
    # Given out of rank order on purpose: the metric must sort.
    scores = np.array([0.7, 0.9, 0.6, 0.8])
    labels = np.array([1, 1, 0, 0])
    assert average_precision(scores, labels) == pytest.approx(0.5 + 0.5 * 2 / 3)
    m = precision_recall_f1(scores, labels, threshold=0.65)  # accepts 0.9, 0.8, 0.7
    assert (m.true_positives, m.false_positives, m.false_negatives) == (2, 1, 0)
    assert m.precision == pytest.approx(2 / 3)
    assert m.recall == pytest.approx(1.0)
    assert m.f1 == pytest.approx(2 * (2 / 3) / (2 / 3 + 1))


def test_threshold_is_strict():
    m = precision_recall_f1(np.array([0.8, 0.8]), np.array([1, 0]), threshold=0.8)
    assert m.true_positives == 0 and m.false_positives == 0
    assert m.precision == 0.0 and m.recall == 0.0 and m.f1 == 0.0


def test_ties_form_one_curve_point():
    # A tie between a positive and a negative cannot be split by any threshold.
    precision, recall, thresholds = precision_recall_curve(np.array([0.5, 0.5, 0.2]), np.array([1, 0, 1]))
    np.testing.assert_allclose(thresholds, [0.5, 0.2])
    np.testing.assert_allclose(precision, [0.5, 2 / 3])
    np.testing.assert_allclose(recall, [0.5, 1.0])
    assert average_precision(np.array([0.5, 0.5, 0.2]), np.array([1, 0, 1])) == pytest.approx(0.5 * 0.5 + 0.5 * 2 / 3)


def test_no_positives_gives_zero_not_nan():
    assert average_precision(np.array([0.3, 0.2]), np.array([0, 0])) == 0.0
    m = precision_recall_f1(np.array([0.3]), np.array([0]), 0.1)
    assert m.precision == 0.0 and m.recall == 0.0


def test_best_f1_threshold_separates_and_generalises():
    scores = np.array([0.95, 0.9, 0.7, 0.4, 0.3])
    labels = np.array([1, 1, 0, 1, 0])
    best = best_f1_threshold(scores, labels)
    # Accept the top four (P=3/4, R=1, F1=6/7) beats the top two (P=1, R=2/3, F1=0.8).
    assert best.f1 == pytest.approx(6 / 7)
    assert 0.3 < best.threshold < 0.4  # halfway to the next lower score, not on a sample
    assert best.threshold == pytest.approx(0.35)


def test_shape_mismatch_names_shapes():
    with pytest.raises(ValueError, match=r"\(3,\).*\(2,\)"):
        average_precision(np.zeros(3), np.zeros(2))


def test_recall_at_k_with_exclusion_and_ties():
    scores = np.array(
        [
            [1.0, 0.9, 0.1],  # self excluded; the positive (col 1) is then rank 1
            [0.2, 1.0, 0.5],  # self excluded; positive col 0 ranks after col 2 -> rank 2
            [0.5, 0.5, 1.0],  # no positive -> left out
        ]
    )
    positives = np.array([[0, 1, 0], [1, 0, 0], [0, 0, 0]], bool)
    res = recall_at_k(scores, positives, (1, 2), exclude_mask=np.eye(3, dtype=bool))
    assert res["ranks"] == [1, 2]
    assert res["recall@1"] == pytest.approx(0.5)
    assert res["recall@2"] == pytest.approx(1.0)
    assert res["queries_without_positive"] == 1
    # A positive tied with a negative counts as ranked after it.
    tie = recall_at_k(np.array([[0.5, 0.5]]), np.array([[True, False]]), (1,))
    assert tie["ranks"] == [2]


def test_mean_average_precision_by_hand():
    scores = np.array(
        [
            [9.0, 0.9, 0.8, 0.7, 0.6],  # self excluded; ranked: pos, neg, pos, neg -> AP (1 + 2/3) / 2
            [0.1, 9.0, 0.9, 0.8, 0.95],  # self excluded, col 4 ignored; ranked: neg, pos -> AP 1/2
            [0.5, 0.5, 9.0, 0.2, 0.1],  # no positive -> left out
        ]
    )
    positives = np.array([[0, 1, 0, 1, 0], [0, 0, 0, 1, 1], [0, 0, 0, 0, 0]], bool)
    exclude = np.zeros((3, 5), bool)
    exclude[[0, 1, 2], [0, 1, 2]] = True
    exclude[1, 4] = True  # a positive that is ignored is neither positive nor negative
    res = mean_average_precision(scores, positives, exclude)
    assert res["aps"] == pytest.approx([(1 + 2 / 3) / 2, 1 / 2])
    assert res["mAP"] == pytest.approx(((1 + 2 / 3) / 2 + 1 / 2) / 2)
    assert res["num_queries"] == 2 and res["queries_without_positive"] == 1
    assert res["query_indices"] == [0, 1]  # the rows of its APs; row 2 has no positive
    # Without the exclusions the query's own score 9.0 ranks first as a negative.
    assert mean_average_precision(scores[:1], positives[:1])["mAP"] == pytest.approx((1 / 2 + 2 / 4) / 2)
    with pytest.raises(ValueError, match="exclude_mask"):
        mean_average_precision(scores, positives, exclude[:2])


def test_downsample_curve_keeps_ends():
    p = np.linspace(1, 0, 1000)
    r = np.linspace(0, 1, 1000)
    c = downsample_curve(p, r, max_points=50)
    assert len(c["precision"]) <= 51
    assert c["recall"][0] == 0.0 and c["recall"][-1] == 1.0


def test_box_iou_on_hand_made_boxes():
    from aircode_server.evaluation.protocol import box_iou

    a = [[0, 0, 10, 10], [0, 0, 10, 20]]
    b = [[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30], [2, 2, 2, 2]]
    got = box_iou(a, b)
    expected = np.array([[1.0, 50 / 150, 0.0, 0.0], [0.5, 50 / 250, 0.0, 0.0]])
    np.testing.assert_allclose(got, expected)
    assert box_iou(np.zeros((0, 4)), b).shape == (0, 4)
