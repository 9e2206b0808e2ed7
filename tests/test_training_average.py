"""aircode-db average-weights: the element-wise mean of weights files, scored on validation."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
import torch
from aircode_server.cli import main
from aircode_server.encoder.aircode import AirCode
from aircode_server.encoder.weights import load_weights, save_weights
from aircode_server.training.average import average_states
from aircode_server.training.data import load_datasets
from aircode_server.training.validate import build_validation_sets, score_validation

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
COCO128 = DATASETS / "coco128"
TINY_MODEL = {"head_dim": 16, "num_heads": 2, "output_dim": 64, "descriptor_dim": 128}


def _model(seed: int, conf: dict | None = None) -> AirCode:
    torch.manual_seed(seed)
    model = AirCode(conf or TINY_MODEL)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.05)
        for name, buffer in model.named_buffers():
            if name.endswith("num_batches_tracked"):
                buffer.fill_(10 + seed)
    return model.eval()


def test_average_states_is_the_element_wise_mean():
    a, b, c = _model(0), _model(1), _model(2)
    with torch.no_grad():
        next(a.parameters()).view(-1)[0] = -0.0
        next(b.parameters()).view(-1)[0] = -0.0
    mean = average_states([a, b, c])
    for name, value in a.state_dict().items():
        others = (b.state_dict()[name], c.state_dict()[name])
        if value.is_floating_point():
            torch.testing.assert_close(mean[name], (value + others[0] + others[1]) / 3)
        else:
            assert mean[name].item() == (10 + 11 + 12) // 3  # integer counters: floor mean
    first = next(iter(a.state_dict()))
    two = average_states([a, b])[first].view(-1)[0]
    assert two.item() == 0.0 and torch.signbit(two)  # -0.0 of both stays -0.0 (the weights id is over bytes)
    assert average_states([a])[first].equal(a.state_dict()[first])
    with pytest.raises(ValueError, match="another architecture"):
        average_states([a, _model(0, {**TINY_MODEL, "output_dim": 32})])
    with pytest.raises(ValueError):
        average_states([])


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_average_weights_cli_writes_the_mean_with_its_validation_figures(tmp_path, capsys, caplog):
    caplog.set_level(logging.INFO)
    a, b = _model(0), _model(1)
    view = {"max_keypoints_per_object": 32, "whole_frame_probability": 1.0}
    bend = {"probability": 0.5, "grid": [3, 8], "amplitude": 0.07}
    card = {"view": {**view, "box_probability": 0.4}, "deformation": bend, "training_stages": [{"steps": "0-10"}]}
    save_weights(tmp_path / "a.pt", a, keypoints="sift", trained=True, model_card=card)
    # b is a whitened file: its training options are in the card of the weights it was whitened from.
    trained_b = {"view": {**view, "box_probability": 0.3}, "deformation": bend}
    save_weights(tmp_path / "b.pt", b, keypoints="sift", trained=True,
                 model_card={"whitened_from": {"model_card": trained_b}, "training_stages": [{"steps": "10-20"}]})
    inputs = ["average-weights", str(tmp_path / "a.pt"), str(tmp_path / "b.pt")]
    val = ["--val-data", f"{COCO128}::val2017", "--val-max-images", "3", "--cache-dir", str(tmp_path / "cache")]
    assert main([*inputs, "--out", str(tmp_path / "m.pt"), *val]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    model, info = load_weights(tmp_path / "m.pt")
    assert info.trained and info.id == printed["weights_id"]
    for name, value in a.state_dict().items():
        if value.is_floating_point() and not name.endswith(("running_mean", "running_var")):
            # the inputs are stored as float16; the mean of what was stored, stored as float16 again
            stored = (load_weights(tmp_path / "a.pt")[0].state_dict()[name] + load_weights(tmp_path / "b.pt")[0].state_dict()[name]) / 2
            torch.testing.assert_close(model.state_dict()[name], stored.half().float())
    side = json.loads((tmp_path / "m.json").read_text())
    assert side["weights_id"] == info.id and info.model_card["threshold"] == side["threshold"]
    assert [i["path"] for i in side["averaged_from"]] == [str(tmp_path / "a.pt"), str(tmp_path / "b.pt")]
    assert side["training_stages"] == [{"steps": "0-10"}, {"steps": "10-20"}]
    # The training views the inputs share, which whiten fits with; box_probability differs, so it is left out.
    assert side["view"] == view and side["deformation"] == bend
    # The figures are the trainer's validation rule on the same images.
    records = load_datasets([f"{COCO128}::val2017"], split="val")[:3]
    from aircode_server.encoder.keypoints import build_keypoint_extractor

    sets = build_validation_sets(records, build_keypoint_extractor("sift"), cache_dir=tmp_path / "cache",
                                 view_conf={"max_keypoints_per_object": 32})
    expected = score_validation(model, *sets)
    assert side["validation_best"]["selection"] == pytest.approx(expected["selection"])
    assert side["threshold"] == pytest.approx(expected["threshold"])
    # The mean's threshold at the service's object scales, scored on the same images.
    assert set(side["object_scales"]["thresholds"]) == {"1", "1,0.71,0.5,0.35;contrast_threshold:0.02,max_keypoints:-1"}
    assert side["object_scales"]["thresholds"]["1"] == pytest.approx(side["threshold"], abs=1e-3)
    # The log names the served encoding's figure first, then the region alone on the extractor's own key-points.
    served_key = "1,0.71,0.5,0.35;contrast_threshold:0.02,max_keypoints:-1"
    means = {c["key"]: c["mean"] for c in side["object_scales"]["candidates"]}
    line = next(r.getMessage() for r in caplog.records if r.getMessage().startswith("objects described as"))
    assert line.startswith(f"objects described as {served_key}: validation mean AP {means[served_key]:.4f} (")
    assert f"1: {means['1']:.4f})" in line
    assert printed["inputs"][side["averaged_from"][0]["weights_id"]] == pytest.approx(
        score_validation(load_weights(tmp_path / "a.pt")[0], *sets)["selection"])
    assert main([*inputs, "--out", str(tmp_path / "again.pt"), *val]) == 0
    assert load_weights(tmp_path / "again.pt")[1].id == info.id  # deterministic: same inputs, same id


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_average_weights_cli_refuses_what_it_cannot_average(tmp_path, capsys):
    save_weights(tmp_path / "a.pt", _model(0), keypoints="sift", trained=True)
    save_weights(tmp_path / "b.pt", _model(1), keypoints="sift", trained=True)
    save_weights(tmp_path / "raw.pt", _model(2), keypoints="sift", trained=False)
    save_weights(tmp_path / "wide.pt", _model(3, {**TINY_MODEL, "output_dim": 32}), keypoints="sift", trained=True)
    (tmp_path / "junk.pt").write_bytes(b"not weights")
    val = ["--val-data", f"{COCO128}::val2017", "--val-max-images", "2"]
    cases = [
        (["a.pt"], "at least two"),
        (["a.pt", "b.pt"], "is one of the inputs"),  # --out a.pt below
        (["a.pt", "raw.pt"], "untrained"),
        (["a.pt", "wide.pt"], "different model confs"),
        (["a.pt", "junk.pt"], "junk.pt"),
    ]
    for inputs, message in cases:
        out = tmp_path / ("a.pt" if message == "is one of the inputs" else "m.pt")
        with pytest.raises(SystemExit) as exc:
            main(["average-weights", *[str(tmp_path / i) for i in inputs], "--out", str(out), *val])
        assert exc.value.code == 2 and message in capsys.readouterr().err, message
    assert not (tmp_path / "m.pt").exists()
    assert main(["average-weights", str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--out", str(tmp_path / "m.pt"),
                 "--val-data", str(tmp_path / "missing")]) == 2
    assert not (tmp_path / "m.pt").exists()


def test_shared_options_keep_what_every_card_agrees_on():
    from aircode_server.training.average import shared_options

    cards = [{"view": {"a": 1, "b": [0.5, 1.0], "c": True}, "deformation": {"probability": 0.5}},
             {"view": {"a": 1, "b": [0.5, 1.0], "c": False}}]
    assert shared_options(cards, "view") == ({"a": 1, "b": [0.5, 1.0]}, ["c"])
    assert shared_options(cards, "deformation") == ({}, ["probability"])  # one input unbent: no shared bend
    assert shared_options([{}, {}], "view") == ({}, [])
