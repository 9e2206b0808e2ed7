"""The eval's pictures of what each method matched (plots.plot_match_examples,
plot_relocalization_examples) and the choices behind them."""

from __future__ import annotations

import numpy as np
import pytest
from aircode_server.evaluation.plots import (
    best_matches,
    plot_match_examples,
    plot_relocalization_examples,
)
from aircode_server.evaluation.protocol import top_retrieved
from PIL import Image


def test_best_matches_draws_each_first_frame_object_to_its_most_similar_above_the_threshold():
    scores = [[0.9, 0.2, 0.95], [0.1, 0.4, 0.3], [0.5, 0.5, 0.1], []]
    # object 0 -> 2 (0.95); object 1's best (0.4) is under the threshold; object 2: a tie, the first one
    assert best_matches(scores, 0.45) == [(0, 2, 0.95), (2, 0, 0.5)]
    assert best_matches(scores, 0.99) == []


def test_top_retrieved_never_returns_an_excluded_image():
    scores = np.array([[0.9, 0.8, 0.1], [0.2, 0.7, 0.7]])
    positives = np.array([[False, True, False], [True, False, True]])
    exclude = np.array([[True, False, False], [False, False, False]])
    assert top_retrieved(scores, positives, exclude) == [
        {"index": 1, "score": 0.8, "correct": True},  # 0 is excluded (the query itself)
        {"index": 1, "score": 0.7, "correct": False},  # a tie goes to the lower index
    ]
    assert top_retrieved(scores, positives, np.ones_like(exclude)) == [None, None]


def test_pair_canvas_lays_out_one_camera_side_by_side_and_a_pooled_set_as_object_columns(tmp_path):
    from aircode_server.evaluation.plots import _pair_canvas

    a, b = (_image(tmp_path / f"{n}.png", col, (200, 100)) for n, col in (("a", "red"), ("b", "blue")))
    one = {"image": a, "objects": [{"bbox": [50, 20, 70, 60], "identity": "1", "image": a}]}
    two = {"image": b, "objects": [{"bbox": [60, 20, 80, 60], "identity": "1", "image": b}]}
    canvas, boxes, anchors = _pair_canvas(one, two, 100)
    # Both frames cut to the box round all objects (x 50-80, y 20-60, a quarter more each side: x 42-88,
    # y 10-70), 100 px high, side by side.
    assert canvas.shape[0] == 100 and len(boxes) == 2 and canvas.shape[1] == 2 * round(46 * 100 / 60)
    (xa, ya), (xb, yb) = anchors[0][0], anchors[1][0]
    assert xa < canvas.shape[1] / 2 < xb and ya == pytest.approx(50) and yb == pytest.approx(50)
    assert tuple(canvas[50, 5]) == (255, 0, 0) and tuple(canvas[50, -5]) == (0, 0, 255)
    pooled = {"image": a, "objects": [*one["objects"], {"bbox": [0, 0, 100, 50], "identity": "2", "image": b}]}
    canvas, boxes, anchors = _pair_canvas(pooled, two, 100)
    assert boxes == [] and canvas.shape[0] == 2 * 72 and [len(x) for x in anchors] == [2, 1]
    assert tuple(canvas[72 + 36, 60]) == (0, 0, 255)  # the second object cut from its own image
    # ... and, twice as wide as high, fitted to its cell's width (114 px) with its shape kept: 57 px high.
    column = np.flatnonzero((canvas[72:144, 60] == (0, 0, 255)).all(axis=1))
    assert len(column) == 57


def _image(path, colour, size=(64, 48)):
    Image.new("RGB", size, colour).save(path)
    return str(path)


def test_pictures_are_written_per_dataset(tmp_path):
    a, b, c = (_image(tmp_path / f"{n}.png", col) for n, col in (("a", "red"), ("b", "green"), ("c", "blue")))
    results = {
        "config": {"thresholds": {"aircode": {"threshold": 0.5}, "vlad": {"threshold": None}}},
        "matching": {
            "mot": {
                "gaps": {"10": {"methods": {"vlad": {"best_f1": {"threshold": 0.3}}}}},
                "example": {
                    "sequence": "PETS", "gap": 10,
                    "frames": [{"frame": 1, "image": a, "objects": [{"bbox": [1, 1, 20, 30], "identity": "p/1", "image": a},
                                                                     {"bbox": [30, 5, 60, 40], "identity": "p/2", "image": a}]},
                               {"frame": 11, "image": b, "objects": [{"bbox": [2, 2, 22, 33], "identity": "p/1", "image": b},
                                                                      {"bbox": [35, 5, 62, 44], "identity": "p/3", "image": b}]}],
                    "scores": {"aircode": [[0.8, 0.1], [0.2, 0.6]], "vlad": [[0.4, 0.1], [0.1, 0.2]]},
                },
            },
            "davis": {  # a pooled set: each object of a frame from its own video's image
                "gaps": {},
                "example": {
                    "sequence": "pooled", "gap": 10,
                    "frames": [{"frame": 1, "image": a, "objects": [{"bbox": [1, 1, 20, 30], "identity": "swan", "image": a},
                                                                     {"bbox": [0, 0, 64, 10], "identity": "car", "image": c}]},
                               {"frame": 11, "image": b, "objects": [{"bbox": [2, 2, 22, 33], "identity": "swan", "image": b},
                                                                      {"bbox": [5, 5, 30, 40], "identity": "car", "image": a}]}],
                    "scores": {"aircode": [[0.8, 0.1], [0.7, 0.2]]},
                },
            },
            "otb": {"gaps": {}},  # no example: no picture
        },
        "relocalization": {
            "scannet": {
                "images": {"queries": [a, b], "database": [b, c]},
                "methods": {"aircode": {"top1": [{"index": 0, "score": 0.9, "correct": True}, None]},
                            "vlad": {"top1": [{"index": 1, "score": 0.4, "correct": False},
                                              {"index": 0, "score": 0.3, "correct": True}]}},
            },
            "scannet grid 3x3": {"methods": {"aircode": {"recall@1": 0.5}}},  # no top 1: no picture
        },
    }
    matches = plot_match_examples(results, tmp_path / "out")
    reloc = plot_relocalization_examples(results, tmp_path / "out", max_queries=1)
    assert [p.name for p in matches] == ["matches_mot.jpg", "matches_davis.jpg"] and [p.name for p in reloc] == ["relocalization_scannet.jpg"]
    for p in (*matches, *reloc):
        with Image.open(p) as img:
            assert img.format == "JPEG" and img.width > 200
