"""Objects described at several image scales on validation, and aircode-db object-scales, which records their thresholds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from aircode_server.cli import main
from aircode_server.encoder.aircode import AirCode
from aircode_server.encoder.keypoints import ScaledExtractor, build_keypoint_extractor
from aircode_server.encoder.regions import OBJECT_KEYPOINT_CONF
from aircode_server.encoder.weights import load_weights, save_weights
from aircode_server.training.data import load_datasets
from aircode_server.training.validate import (
    build_validation_pairs,
    encode_pair_side,
    object_scale_rows,
    revisit_metrics,
    sum_objects_over_scales,
)
from aircode_server.training.views import ObjectPair

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
COCO128 = DATASETS / "coco128"
TINY_MODEL = {"head_dim": 16, "num_heads": 2, "output_dim": 64, "descriptor_dim": 128}


def _model(seed: int = 0) -> AirCode:
    torch.manual_seed(seed)
    return AirCode(TINY_MODEL).eval()


def _pair(image: int, obj: int) -> ObjectPair:
    empty = np.zeros((0, 2), np.float32)
    return ObjectPair(image, obj, empty, np.zeros((0, 128), np.float32), empty, np.zeros((0, 128), np.float32))


def test_objects_are_summed_over_the_scales_where_they_have_a_pair():
    rng = np.random.default_rng(0)

    def unit(n):
        x = rng.normal(size=(n, 8))
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    reference = [_pair(0, 0), _pair(0, 1), _pair(1, 0)]
    a1, b1 = unit(3), unit(3)
    # At the smaller scale object (0, 1) has no pair, and an object the reference lacks is ignored.
    smaller = [_pair(1, 0), _pair(0, 0), _pair(2, 5)]
    a2, b2 = unit(3), unit(3)
    a, b = sum_objects_over_scales(reference, [(reference, a1, b1), (smaller, a2, b2)])
    for got, first, second in ((a, a1, a2), (b, b1, b2)):
        want = np.stack([first[0] + second[1], first[1], first[2] + second[0]])
        np.testing.assert_allclose(got, want / np.linalg.norm(want, axis=1, keepdims=True), atol=1e-6)
    # One scale: the rows themselves.
    np.testing.assert_allclose(sum_objects_over_scales(reference, [(reference, a1, b1)])[0], a1, atol=1e-6)


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_object_scale_rows_score_the_validation_objects_at_each_rows_scales(tmp_path):
    records = load_datasets([f"{COCO128}::val2017"], split="val")[:3]
    extractor, model = build_keypoint_extractor("sift"), _model()
    view = {"max_keypoints_per_object": 32}
    rows = object_scale_rows(model, records, extractor, [(1.0,), (1.0, 0.5)], cache_dir=tmp_path, sets=["mask"],
                             view_conf=view)
    assert [r["object_scales"] for r in rows] == [[1.0], [1.0, 0.5]]
    # Scale 1 is the trainer's mask validation; the second row sums each object's scale-0.5 pair in.
    pairs = {s: [p for p in build_validation_pairs(records, ScaledExtractor(extractor, s), cache_dir=tmp_path, view_conf=view)
                 if p.object_index >= 0] for s in (1.0, 0.5)}
    sides = {s: (ps, encode_pair_side(model, ps, "a"), encode_pair_side(model, ps, "b")) for s, ps in pairs.items()}
    # (summed in float64 and renormalised like the rows: an untrained model's cosines nearly tie)
    alone = revisit_metrics(*sum_objects_over_scales(pairs[1.0], [sides[1.0]]))
    both = revisit_metrics(*sum_objects_over_scales(pairs[1.0], [sides[1.0], sides[0.5]]))
    assert rows[0]["ap"]["mask"] == pytest.approx(alone["ap"]) and rows[0]["threshold"]["mask"] == pytest.approx(alone["threshold"])
    assert rows[1]["ap"]["mask"] == pytest.approx(both["ap"]) and rows[1]["ap"]["mask"] != rows[0]["ap"]["mask"]
    assert rows[0]["num_objects"]["mask"] == len(pairs[1.0]) > 2 and rows[1]["mean"] == rows[1]["ap"]["mask"]
    with pytest.raises(ValueError, match="start at 1"):
        object_scale_rows(model, records, extractor, [(0.5,)], cache_dir=tmp_path)


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_object_scales_cli_records_each_candidates_threshold_on_the_card(tmp_path, capsys):
    card = {"view": {"max_keypoints_per_object": 32}, "threshold": 0.9}
    save_weights(tmp_path / "in.pt", _model(), keypoints="sift", trained=True, model_card=card)
    common = ["--val-data", f"{COCO128}::val2017", "--val-max-images", "3", "--cache-dir", str(tmp_path / "cache")]
    assert main(["object-scales", str(tmp_path / "in.pt"), "--out", str(tmp_path / "out.pt"), "--object-scales", "1+0.5", *common]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    model, info = load_weights(tmp_path / "out.pt")
    source, source_info = load_weights(tmp_path / "in.pt")
    side = json.loads((tmp_path / "out.json").read_text())
    assert info.id == source_info.id == printed["weights_id"] == side["weights_id"]  # the same tensors
    assert all(model.state_dict()[k].equal(v) for k, v in source.state_dict().items())
    entry = info.model_card["object_scales"]
    # Each candidate on the extractor's own conf and under the service's key-point conf of objects.
    served = "1,0.5;contrast_threshold:0.02,max_keypoints:-1"
    assert set(entry["thresholds"]) == {"1", "1,0.5", served} and entry["thresholds"] == printed["thresholds"]
    assert info.model_card["threshold"] == 0.9 and info.model_card["view"] == card["view"]  # the rest of the card stays
    records = load_datasets([f"{COCO128}::val2017"], split="val")[:3]
    # Boxes are cut as the service cuts boxes sent together (their overlaps shared out).
    assert entry["box_ownership"] is True
    view = {**card["view"], "box_keypoint_ownership": True}
    expected = object_scale_rows(source, records, build_keypoint_extractor("sift"), [(1.0,), (1.0, 0.5)],
                                 cache_dir=tmp_path / "cache", view_conf=view)
    expected += object_scale_rows(source, records, build_keypoint_extractor("sift", **OBJECT_KEYPOINT_CONF["sift"]),
                                  [(1.0, 0.5)], cache_dir=tmp_path / "cache", view_conf=view)
    assert entry["thresholds"]["1,0.5"] == pytest.approx(expected[1]["threshold"]["mask"])
    assert entry["thresholds"][served] == pytest.approx(expected[2]["threshold"]["mask"])
    assert [c["mean"] for c in entry["candidates"]] == pytest.approx([r["mean"] for r in expected])
    assert [c["key"] for c in entry["candidates"]] == ["1", "1,0.5", served]
    best = max(range(3), key=lambda i: expected[i]["mean"])
    assert entry["best"] == expected[best]["object_scales"] and entry["best_key"] == ["1", "1,0.5", served][best]
    # --keypoint-confs '{}': the extractor's own conf alone.
    assert main(["object-scales", str(tmp_path / "in.pt"), "--out", str(tmp_path / "own.pt"), "--object-scales", "1+0.5",
                 "--keypoint-confs", "{}", *common]) == 0
    assert set(load_weights(tmp_path / "own.pt")[1].model_card["object_scales"]["thresholds"]) == {"1", "1,0.5"}
    capsys.readouterr()
    # Bad input: a bad scale list or writing over the input exits 2 and writes nothing.
    for argv, message in ((["--object-scales", "0.5+1"], "object scales"), (["--object-scales", "1+2"], "object scales"),
                          (["--object-scales", "1+0.5", "--keypoint-confs", "[1]"], "JSON object"),
                          (["--object-scales", "1+0.5", "--keypoint-confs", '{"contrast": 1}'], "unknown sift conf keys")):
        with pytest.raises(SystemExit) as info_exit:
            main(["object-scales", str(tmp_path / "in.pt"), "--out", str(tmp_path / "bad.pt"), *argv, *common])
        assert info_exit.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["object-scales", str(tmp_path / "in.pt"), "--out", str(tmp_path / "in.pt"), "--object-scales", "1+0.5", *common])
    assert not (tmp_path / "bad.pt").exists()
