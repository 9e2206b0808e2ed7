"""aircode-db scale-positions: the key-point positions a trained encoder reads, scaled, the scale chosen on validation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from aircode_server.cli import main
from aircode_server.encoder.aircode import AirCode
from aircode_server.encoder.keypoints import build_keypoint_extractor
from aircode_server.encoder.regions import OBJECT_KEYPOINT_CONF
from aircode_server.encoder.weights import load_weights, save_weights
from aircode_server.training.data import load_datasets
from aircode_server.training.validate import build_validation_sets, object_scales_card, score_validation

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
COCO128 = DATASETS / "coco128"
TINY_MODEL = {"head_dim": 16, "num_heads": 2, "output_dim": 64, "descriptor_dim": 128}


def _model(seed: int) -> AirCode:
    torch.manual_seed(seed)
    return AirCode(TINY_MODEL).eval()


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_scale_positions_cli_writes_the_best_scale_with_its_validation_figures(tmp_path, capsys):
    card = {"view": {"max_keypoints_per_object": 32}, "training_stages": [{"steps": "0-10"}], "threshold": 0.9}
    save_weights(tmp_path / "in.pt", _model(0), keypoints="sift", trained=True, model_card=card)
    common = ["--val-data", f"{COCO128}::val2017", "--val-max-images", "3", "--cache-dir", str(tmp_path / "cache")]
    assert main(["scale-positions", str(tmp_path / "in.pt"), "--out", str(tmp_path / "out.pt"), "--scale", "1", "3", *common]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    model, info = load_weights(tmp_path / "out.pt")
    side = json.loads((tmp_path / "out.json").read_text())
    assert info.trained and info.id == printed["weights_id"] == side["weights_id"]
    assert set(side["position_scale"]["candidates"]) == {"1", "3"} and side["position_scale"]["scale"] == printed["position_scale"]
    assert side["position_scale"]["candidates"][f"{printed['position_scale']:g}"] == max(side["position_scale"]["candidates"].values())
    source = load_weights(tmp_path / "in.pt")[0]
    for name, value in source.state_dict().items():
        if name == "position_encoder.0.weight":
            np.testing.assert_allclose(model.state_dict()[name].numpy(), printed["position_scale"] * value.numpy(), rtol=2e-3)
        else:
            assert model.state_dict()[name].equal(value), name  # nothing else changes
    # The figures and the threshold are the trainer's validation rule on the written file.
    records = load_datasets([f"{COCO128}::val2017"], split="val")[:3]
    sets = build_validation_sets(records, build_keypoint_extractor("sift"), cache_dir=tmp_path / "cache",
                                 view_conf={"max_keypoints_per_object": 32})
    expected = score_validation(model, *sets)
    assert side["validation_best"]["selection"] == pytest.approx(expected["selection"]) == pytest.approx(printed["selection"])
    assert side["threshold"] == pytest.approx(expected["threshold"]) and side["threshold"] != 0.9
    assert side["position_scale"]["candidates"]["1"] == pytest.approx(score_validation(source, *sets)["selection"])
    assert side["training_stages"][0] == {"steps": "0-10"} and "read times" in side["training_stages"][1]["steps"]
    assert side["view"] == card["view"] and side["num_val_bent"] == len(sets.bent_masks) > 0
    # Scale 1 alone writes the input's tensors again, with the figures of this validation.
    assert main(["scale-positions", str(tmp_path / "in.pt"), "--out", str(tmp_path / "one.pt"), "--scale", "1", *common]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["position_scale"] == 1.0
    assert load_weights(tmp_path / "one.pt")[0].position_encoder[0].weight.equal(source.position_encoder[0].weight)


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_scale_positions_scores_the_object_scales_again_for_its_new_tensors(tmp_path, capsys):
    """The input's card holds object_scales thresholds of its own tensors; the rescaled file's
    card holds those of its own, or none with --object-scales 1 (then the card's threshold is the
    service's default)."""
    stale = {"thresholds": {"1": 0.5, "1,0.5": 0.42}, "best": [1.0, 0.5]}
    card = {"view": {"max_keypoints_per_object": 32}, "threshold": 0.9, "object_scales": stale}
    save_weights(tmp_path / "in.pt", _model(0), keypoints="sift", trained=True, model_card=card)
    common = ["--val-data", f"{COCO128}::val2017", "--val-max-images", "3", "--cache-dir", str(tmp_path / "cache")]
    assert main(["scale-positions", str(tmp_path / "in.pt"), "--out", str(tmp_path / "out.pt"), "--scale", "3",
                 "--object-scales", "1+0.5", *common]) == 0
    model, info = load_weights(tmp_path / "out.pt")
    entry = info.model_card["object_scales"]
    records = load_datasets([f"{COCO128}::val2017"], split="val")[:3]
    expected = object_scales_card(model.optimize_for_inference("fp32"), records, build_keypoint_extractor("sift"), [(1.0, 0.5)],
                                  keypoint_confs=[OBJECT_KEYPOINT_CONF["sift"]], val_data=[f"{COCO128}::val2017"],
                                  view_conf=card["view"], cache_dir=tmp_path / "cache")
    assert set(entry["thresholds"]) == {"1", "1,0.5;contrast_threshold:0.02,max_keypoints:-1"}  # as the service describes them
    assert entry["thresholds"] == pytest.approx(expected["thresholds"]) and entry["thresholds"] != stale["thresholds"]
    assert entry["thresholds"]["1"] == pytest.approx(info.model_card["threshold"], abs=1e-3)
    capsys.readouterr()
    assert main(["scale-positions", str(tmp_path / "in.pt"), "--out", str(tmp_path / "one.pt"), "--scale", "3",
                 "--object-scales", "1", "--object-keypoint-conf", "{}", *common]) == 0
    assert "object_scales" not in load_weights(tmp_path / "one.pt")[1].model_card


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_scale_positions_cli_also_chooses_a_centre_weight_for_the_pooling(tmp_path, capsys):
    save_weights(tmp_path / "in.pt", _model(0), keypoints="sift", trained=True, model_card={"training_stages": []})
    common = ["--val-data", f"{COCO128}::val2017", "--val-max-images", "3", "--cache-dir", str(tmp_path / "cache")]
    assert main(["scale-positions", str(tmp_path / "in.pt"), "--out", str(tmp_path / "out.pt"), "--scale", "1", "2",
                 "--centre-sigma", "0", "0.5", *common]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    side = json.loads((tmp_path / "out.json").read_text())
    grid = side["position_scale"]["candidates"]
    assert set(grid) == {"1/sigma 0", "1/sigma 0.5", "2/sigma 0", "2/sigma 0.5"}
    chosen = f"{printed['position_scale']:g}/sigma {printed['centre_sigma']:g}"
    assert grid[chosen] == max(grid.values()) == pytest.approx(side["validation_best"]["selection"])
    model, _ = load_weights(tmp_path / "out.pt")
    assert model.centre_sigma == printed["centre_sigma"] == side["centre_sigma"]["sigma"]
    assert side["centre_sigma"]["candidates"] == [0.0, 0.5] and side["centre_sigma"]["input_sigma"] == 0.0
    # Each candidate is the trainer's validation rule on that variant: sigma 0.5 at scale 1 is the
    # input's tensors pooled with the centre weight.
    records = load_datasets([f"{COCO128}::val2017"], split="val")[:3]
    sets = build_validation_sets(records, build_keypoint_extractor("sift"), cache_dir=tmp_path / "cache")
    source = load_weights(tmp_path / "in.pt")[0]
    weighted = AirCode({**dict(source.conf), "centre_sigma": 0.5}).eval()
    weighted.load_state_dict(source.state_dict())
    assert grid["1/sigma 0.5"] == pytest.approx(score_validation(weighted, *sets)["selection"])
    assert grid["1/sigma 0"] == pytest.approx(score_validation(source, *sets)["selection"])
    assert "centre weight sigma" in side["training_stages"][-1]["steps"]
    # One value: that weight is written, with the input's tensors.
    assert main(["scale-positions", str(tmp_path / "in.pt"), "--out", str(tmp_path / "half.pt"), "--scale", "1",
                 "--centre-sigma", "0.5", *common]) == 0
    half, half_info = load_weights(tmp_path / "half.pt")
    assert half.centre_sigma == 0.5 and half_info.id != load_weights(tmp_path / "in.pt")[1].id
    assert all(half.state_dict()[k].equal(v) for k, v in source.state_dict().items())


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_scale_positions_cli_refuses_what_it_cannot_scale(tmp_path, capsys):
    save_weights(tmp_path / "in.pt", _model(0), keypoints="sift", trained=True)
    save_weights(tmp_path / "raw.pt", _model(1), keypoints="sift", trained=False)
    (tmp_path / "junk.pt").write_bytes(b"not weights")
    val = ["--val-data", f"{COCO128}::val2017", "--val-max-images", "2"]
    cases = [
        (["in.pt", "--out", str(tmp_path / "in.pt"), "--scale", "2"], "is the input"),
        (["in.pt", "--out", str(tmp_path / "o.pt"), "--scale", "0"], "--scale"),
        (["in.pt", "--out", str(tmp_path / "o.pt"), "--scale", "1", "--centre-sigma", "0.1"], "--centre-sigma"),
        (["in.pt", "--out", str(tmp_path / "o.pt"), "--scale", "2", "--val-max-images", "0"], "--val-max-images"),
        (["raw.pt", "--out", str(tmp_path / "o.pt"), "--scale", "2"], "untrained"),
        (["junk.pt", "--out", str(tmp_path / "o.pt"), "--scale", "2"], "junk.pt"),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit) as exc:
            main(["scale-positions", str(tmp_path / argv[0]), *val, *argv[1:]])
        assert exc.value.code == 2 and message in capsys.readouterr().err, message
    assert main(["scale-positions", str(tmp_path / "in.pt"), "--out", str(tmp_path / "o.pt"), "--scale", "2",
                 "--val-data", str(tmp_path / "missing")]) == 2
    assert not (tmp_path / "o.pt").exists()
