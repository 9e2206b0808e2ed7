"""aircode-db whiten: learned whitening of the encoder's output, folded into its output layer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from aircode_server.cli import main
from aircode_server.encoder.aircode import AirCode, power_normalise
from aircode_server.encoder.keypoints import build_keypoint_extractor
from aircode_server.encoder.weights import load_weights, save_weights
from aircode_server.training.data import load_datasets
from aircode_server.training.train import whitened_start_warning
from aircode_server.training.validate import (
    build_validation_sets,
    revisit_metrics,
    score_validation,
)
from aircode_server.training.whiten import (
    discriminant_basis,
    fit_whitening,
    fold_whitening,
    output_features,
    pooled_input,
    reduce_whitening,
    with_position_scale,
)

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
COCO128 = DATASETS / "coco128"
TINY_MODEL = {"head_dim": 16, "num_heads": 2, "output_dim": 64, "descriptor_dim": 128}


def _model(seed: int) -> AirCode:
    torch.manual_seed(seed)
    model = AirCode(TINY_MODEL)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.05)
    return model.eval()


def _normalize(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_a_position_scale_reads_the_positions_times_it():
    torch.manual_seed(0)
    model = AirCode(TINY_MODEL).eval()  # PyTorch's initialisation: the output depends on its input
    rng = np.random.default_rng(0)
    sets = [(rng.uniform(-1, 1, (n, 2)).astype(np.float32), _normalize(rng.normal(size=(n, 128))).astype(np.float32))
            for n in (6, 11)]
    scaled_model = with_position_scale(model, 1.5)
    scaled = output_features(scaled_model, sets)
    np.testing.assert_allclose(scaled, output_features(model, [(1.5 * p, d) for p, d in sets]), rtol=1e-4, atol=1e-6)
    positions = torch.from_numpy(sets[1][0])
    with torch.no_grad():
        codes = scaled_model.position_encoder(positions)
        torch.testing.assert_close(codes, model.position_encoder(1.5 * positions))
        assert not torch.allclose(codes, model.position_encoder(positions), atol=1e-3)
    before = model.position_encoder[0].weight.clone()
    with_position_scale(model, 2.0)
    assert model.position_encoder[0].weight.equal(before)  # the input is left as it was
    with pytest.raises(ValueError, match="position scale"):
        with_position_scale(model, 0.0)


def test_fit_whitening_makes_the_pair_differences_white():
    rng = np.random.default_rng(0)
    mixing = rng.normal(size=(6, 6)) * np.array([10.0, 3.0, 1.0, 0.3, 0.1, 0.01])  # very anisotropic noise
    objects = rng.normal(size=(400, 6))
    a = objects + rng.normal(size=(400, 6)) @ mixing.T
    b = objects + rng.normal(size=(400, 6)) @ mixing.T
    projection, mean = fit_whitening(a, b, shrinkage=1e-13)
    np.testing.assert_allclose(projection, projection.T)
    diff = (a - b) @ projection
    np.testing.assert_allclose(diff.T @ diff / (2 * len(diff)), np.eye(6), atol=1e-6)
    np.testing.assert_allclose(mean, np.concatenate([a, b]).mean(axis=0))
    # More shrinkage: closer to a scaled identity (directions the pairs never moved along stay finite).
    strong, _ = fit_whitening(a, b, shrinkage=1e6)
    np.testing.assert_allclose(strong / strong[0, 0], np.eye(6), atol=1e-3)
    with pytest.raises(ValueError, match="shrinkage"):
        fit_whitening(a, b, shrinkage=0.0)
    with pytest.raises(ValueError, match="same shape"):
        fit_whitening(a, b[:-1], shrinkage=0.1)


def test_whitening_raises_ap_when_views_move_along_a_nuisance_direction():
    """Two views of an object differ mostly along 2 of 16 directions (as a warp or a moved
    background moves y): cosine ranks poorly; whitened on other objects, it ranks well."""
    rng = np.random.default_rng(1)

    def views(n: int) -> tuple[np.ndarray, np.ndarray]:
        objects = rng.normal(size=(n, 16))
        nuisance = np.zeros(16)
        nuisance[:2] = 6.0
        return (objects + rng.normal(size=(n, 16)) * nuisance + 0.1 * rng.normal(size=(n, 16)),
                objects + rng.normal(size=(n, 16)) * nuisance + 0.1 * rng.normal(size=(n, 16)))

    fit_a, fit_b = views(500)
    projection, mean = fit_whitening(fit_a, fit_b, shrinkage=0.01)
    a, b = views(200)  # other objects than the fitted ones
    plain = revisit_metrics(_normalize(a), _normalize(b))["ap"]
    whitened = revisit_metrics(_normalize((a - mean) @ projection), _normalize((b - mean) @ projection))["ap"]
    assert plain < 0.6 and whitened > 0.9, (plain, whitened)


def test_discriminant_reduction_drops_directions_where_objects_do_not_differ():
    """Objects differ along 4 of 64 directions; the other 60 carry only view noise, which
    whitening scales up as much as the noise along the 4. Keeping the 4 directions the basis
    ranks first lifts AP; keeping all 64 changes nothing."""
    rng = np.random.default_rng(3)

    def views(n: int) -> tuple[np.ndarray, np.ndarray]:
        objects = np.zeros((n, 64))
        objects[:, :4] = rng.normal(size=(n, 4))
        return objects + 0.3 * rng.normal(size=(n, 64)), objects + 0.3 * rng.normal(size=(n, 64))

    fit_a, fit_b = views(2000)
    projection, mean = fit_whitening(fit_a, fit_b, shrinkage=0.01)
    basis = discriminant_basis(fit_a, fit_b, projection, mean)
    np.testing.assert_allclose(basis.T @ basis, np.eye(64), atol=1e-8)
    # The first 4 columns span the 4 object directions (through P): nothing of them lies outside.
    top = projection @ basis[:, :4]
    assert np.abs(top[4:]).max() < 0.1 * np.abs(top[:4]).max()
    a, b = views(100)

    def ap(p: np.ndarray) -> float:
        return revisit_metrics(_normalize((a - mean) @ p.T), _normalize((b - mean) @ p.T))["ap"]

    reduced = reduce_whitening(projection, basis, 4)
    assert np.linalg.matrix_rank(reduced) == 4
    assert ap(reduced) > ap(projection) + 0.1, (ap(reduced), ap(projection))
    assert reduce_whitening(projection, basis, 64) is projection
    assert reduce_whitening(projection, basis, 99) is projection
    with pytest.raises(ValueError, match="dims"):
        reduce_whitening(projection, basis, 0)


def test_pooled_input_outputs_the_power_normalised_pooled_sum():
    model = _model(0)
    rng = np.random.default_rng(4)
    sets = [(rng.uniform(-1, 1, (n, 2)).astype(np.float32), rng.random((n, 128)).astype(np.float32)) for n in (5, 9, 30)]
    plain = output_features(pooled_input(model), sets)
    assert plain.min() >= 0  # sums of ReLU products
    captured = {}
    hook = model.output.register_forward_hook(lambda module, args, out: captured.setdefault("pooled", args[0]))
    with torch.no_grad():  # the training module's own forward (output_features runs the fused inference copy)
        model.eval()(AirCode.pad([(torch.from_numpy(p), torch.from_numpy(d)) for p, d in sets]))
    hook.remove()
    np.testing.assert_allclose(plain, captured["pooled"].double().numpy(), rtol=1e-5, atol=1e-6)
    powered = output_features(pooled_input(model, 0.5), sets)
    np.testing.assert_allclose(powered, power_normalise(torch.from_numpy(plain), 0.5).numpy(), rtol=1e-4, atol=1e-6)
    for name, value in model.state_dict().items():
        if not name.startswith("output."):
            assert pooled_input(model, 0.5).state_dict()[name].equal(value), name


def test_fold_whitening_gives_the_whitened_descriptor_and_leaves_the_rest():
    model = _model(0)
    rng = np.random.default_rng(2)
    sets = [(rng.uniform(-1, 1, (n, 2)).astype(np.float32), rng.random((n, 128)).astype(np.float32)) for n in (5, 9, 30)]
    y = output_features(model, sets)
    batch = AirCode.pad([(torch.from_numpy(p), torch.from_numpy(d)) for p, d in sets])
    with torch.no_grad():
        out = model(batch)
    np.testing.assert_allclose(out["descriptor"].numpy(), _normalize(y), atol=1e-5)  # D = normalize(output)
    root = rng.normal(size=(64, 64))
    projection = root @ root.T + 0.5 * np.eye(64)
    mean = rng.normal(size=64)
    folded = fold_whitening(model, projection, mean)
    with torch.no_grad():
        got = folded(batch)["descriptor"].numpy()
    np.testing.assert_allclose(got, _normalize((y - mean) @ projection), atol=1e-4)
    assert folded.output.weight.abs().max().item() == pytest.approx(model.output.weight.abs().max().item(), rel=1e-5)
    for name, value in model.state_dict().items():
        if not name.startswith("output."):
            assert folded.state_dict()[name].equal(value), name
    with torch.no_grad():
        again = model(batch)["descriptor"].numpy()
    np.testing.assert_allclose(again, out["descriptor"].numpy())  # the input model is untouched
    with pytest.raises(ValueError, match="do not fit"):
        fold_whitening(model, np.eye(32), np.zeros(32))


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_whiten_cli_writes_the_validation_chosen_whitening(tmp_path, capsys):
    view = {"max_keypoints_per_object": 32, "box_probability": 0.5}
    card = {"view": view, "training_stages": [{"steps": "0-10"}], "keypoint_conf": {"max_keypoints": 1024}}
    save_weights(tmp_path / "in.pt", _model(0), keypoints="sift", trained=True, model_card=card)
    common = ["--data", f"{COCO128}", "--max-images", "4", "--val-data", f"{COCO128}::val2017", "--val-max-images", "3",
              "--views-per-image", "1", "--shrinkage", "0.1", "1", "--cache-dir", str(tmp_path / "cache"), "--no-progress"]
    assert main(["whiten", str(tmp_path / "in.pt"), "--out", str(tmp_path / "w.pt"), *common]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    model, info = load_weights(tmp_path / "w.pt")
    assert info.trained and info.id == printed["weights_id"]
    side = json.loads((tmp_path / "w.json").read_text())
    white = side["whitening"]
    assert white["shrinkage"] == printed["shrinkage"] in (0.1, 1.0) and set(white["candidates"]) == {"0.1", "1"}
    assert white["candidates"][f"{printed['shrinkage']:g}"] == max(white["candidates"].values())
    assert white["view"] == view and white["num_train_images"] == 4 and white["num_pairs"] >= 2
    assert side["training_stages"][0] == {"steps": "0-10"} and len(side["training_stages"]) == 2
    assert "learned whitening" in side["training_stages"][1]["steps"]
    assert side["whitened_from"]["model_card"]["view"] == view and side["keypoint_conf"] == card["keypoint_conf"]
    # train --init-weights warns about fine-tuning this file's output layer, naming the input to start from.
    source, source_info = load_weights(tmp_path / "in.pt")
    warning = whitened_start_warning(info, [])
    assert warning and info.id in warning and source_info.id in warning
    assert whitened_start_warning(info, ["output"]) is None
    assert whitened_start_warning(source_info, []) is None
    for name, value in source.state_dict().items():
        if not name.startswith("output."):
            assert model.state_dict()[name].equal(value), name  # only W_o and b_o change
    assert not model.output.weight.equal(source.output.weight)
    # The figures and the threshold are the trainer's validation rule on the written file.
    records = load_datasets([f"{COCO128}::val2017"], split="val")[:3]
    sets = build_validation_sets(records, build_keypoint_extractor("sift"), cache_dir=tmp_path / "cache",
                                 view_conf={"max_keypoints_per_object": 32})
    expected = score_validation(model, *sets)
    assert side["validation_best"]["selection"] == pytest.approx(expected["selection"]) == pytest.approx(printed["selection"])
    assert side["threshold"] == pytest.approx(expected["threshold"])
    assert white["validation_input"]["selection"] == pytest.approx(score_validation(source, *sets)["selection"])
    # The whitened objects' threshold at the service's object scales, scored on the same images.
    assert set(side["object_scales"]["thresholds"]) == {"1", "1,0.71,0.5,0.35;contrast_threshold:0.02,max_keypoints:-1"}
    assert side["object_scales"]["thresholds"]["1"] == pytest.approx(side["threshold"], abs=1e-3)
    assert main(["whiten", str(tmp_path / "in.pt"), "--out", str(tmp_path / "again.pt"), *common]) == 0
    assert load_weights(tmp_path / "again.pt")[1].id == info.id  # seeded views: the same file again
    # Discriminant reduction: every (shrinkage, dims) pair is scored; all 64 dims is the plain whitening.
    assert main(["whiten", str(tmp_path / "in.pt"), "--out", str(tmp_path / "dims.pt"), *common,
                 "--dims", "8", "64", "500"]) == 0
    printed_dims = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    reduced = json.loads((tmp_path / "dims.json").read_text())["whitening"]
    assert set(reduced["candidates"]) == {"0.1/8", "0.1/64", "1/8", "1/64"} and reduced["dims_candidates"] == [8, 64]
    assert reduced["dims"] == printed_dims["dims"] in (8, 64)
    chosen = f"{printed_dims['shrinkage']:g}/{printed_dims['dims']}"
    assert reduced["candidates"][chosen] == max(reduced["candidates"].values()) == pytest.approx(printed_dims["selection"])
    for value in ("0.1", "1"):
        assert reduced["candidates"][f"{value}/64"] == pytest.approx(white["candidates"][value])
    if reduced["dims"] == 64:
        assert printed_dims["weights_id"] == info.id
    else:
        weight = load_weights(tmp_path / "dims.pt")[0].output.weight.detach().double().numpy()
        singular = np.linalg.svd(weight, compute_uv=False)  # rank 8, up to the float16 storage
        assert singular[8] < 0.01 * singular[7], singular[:10]
    # Whitening fitted on the pooled sum under each --pool-power (W_o replaced); validation picks it.
    assert main(["whiten", str(tmp_path / "in.pt"), "--out", str(tmp_path / "pow.pt"), *common,
                 "--pool-power", "0.5", "1"]) == 0
    printed_pow = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    powered = json.loads((tmp_path / "pow.json").read_text())
    assert set(powered["whitening"]["candidates"]) == {"0.5/0.1", "0.5/1", "1/0.1", "1/1"}
    assert powered["whitening"]["pool_power"] == printed_pow["pool_power"] in (0.5, 1.0)
    chosen = f"{printed_pow['pool_power']:g}/{printed_pow['shrinkage']:g}"
    assert powered["whitening"]["candidates"][chosen] == max(powered["whitening"]["candidates"].values())
    pow_model, pow_info = load_weights(tmp_path / "pow.pt")
    assert pow_model.pool_power == printed_pow["pool_power"] and pow_info.id == printed_pow["weights_id"]
    assert powered["model_conf"] == dict(pow_model.conf)
    assert score_validation(pow_model, *sets)["selection"] == pytest.approx(printed_pow["selection"])
    assert powered["whitening"]["validation_input"]["selection"] == pytest.approx(white["validation_input"]["selection"])
    # A signed power of the whitened output under each --output-power; validation picks it with the rest.
    assert main(["whiten", str(tmp_path / "in.pt"), "--out", str(tmp_path / "opow.pt"), *common,
                 "--pool-power", "0.5", "--output-power", "1", "0.5"]) == 0
    printed_opow = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    opow = json.loads((tmp_path / "opow.json").read_text())
    assert set(opow["whitening"]["candidates"]) == {"0.5/0.1/1", "0.5/0.1/0.5", "0.5/1/1", "0.5/1/0.5"}
    assert opow["whitening"]["output_power_candidates"] == [1.0, 0.5]
    for value in ("0.1", "1"):  # no power = the --pool-power file's candidate
        assert opow["whitening"]["candidates"][f"0.5/{value}/1"] == pytest.approx(powered["whitening"]["candidates"][f"0.5/{value}"])
    chosen = f"0.5/{printed_opow['shrinkage']:g}/{printed_opow['output_power']:g}"
    assert opow["whitening"]["candidates"][chosen] == max(opow["whitening"]["candidates"].values())
    opow_model, opow_info = load_weights(tmp_path / "opow.pt")
    assert opow_model.output_power == opow["whitening"]["output_power"] == printed_opow["output_power"]
    assert opow_info.id == printed_opow["weights_id"] and opow["model_conf"] == dict(opow_model.conf)
    assert score_validation(opow_model, *sets)["selection"] == pytest.approx(printed_opow["selection"])
    # The positions read under each --position-scale, whitened afresh under each; validation picks it.
    assert main(["whiten", str(tmp_path / "in.pt"), "--out", str(tmp_path / "pos.pt"), *common,
                 "--position-scale", "1", "2"]) == 0
    printed_pos = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    pos = json.loads((tmp_path / "pos.json").read_text())["whitening"]
    assert set(pos["candidates"]) == {"1/0.1", "1/1", "2/0.1", "2/1"} and pos["position_scale_candidates"] == [1.0, 2.0]
    for value in ("0.1", "1"):  # scale 1 = the plain whitening's candidates
        assert pos["candidates"][f"1/{value}"] == pytest.approx(white["candidates"][value])
    chosen = f"{printed_pos['position_scale']:g}/{printed_pos['shrinkage']:g}"
    assert pos["position_scale"] == printed_pos["position_scale"] and pos["candidates"][chosen] == max(pos["candidates"].values())
    pos_model = load_weights(tmp_path / "pos.pt")[0]
    np.testing.assert_allclose(pos_model.position_encoder[0].weight.detach().numpy(),
                               printed_pos["position_scale"] * source.position_encoder[0].weight.detach().numpy(), rtol=2e-3)
    assert score_validation(pos_model, *sets)["selection"] == pytest.approx(printed_pos["selection"])
    # Other key-point caps for the fitted views only: validation is cut as the input was validated.
    assert main(["whiten", str(tmp_path / "in.pt"), "--out", str(tmp_path / "caps.pt"), *common,
                 "--max-keypoints-per-object", "16", "--whole-frame-max-keypoints", "64"]) == 0
    caps = json.loads((tmp_path / "caps.json").read_text())
    assert caps["whitening"]["view"] == {**view, "max_keypoints_per_object": 16, "whole_frame_max_keypoints": 64}
    assert caps["whitening"]["validation_input"]["selection"] == pytest.approx(white["validation_input"]["selection"])
    # Small-object views for the fit only, likewise.
    assert main(["whiten", str(tmp_path / "in.pt"), "--out", str(tmp_path / "small.pt"), *common,
                 "--subsample-probability", "1", "--subsample-keypoints", "8", "12"]) == 0
    small = json.loads((tmp_path / "small.json").read_text())
    assert small["whitening"]["view"] == {**view, "subsample_probability": 1.0, "subsample_keypoints": [8, 12]}
    assert small["whitening"]["validation_input"]["selection"] == pytest.approx(white["validation_input"]["selection"])
    assert load_weights(tmp_path / "small.pt")[1].id != info.id  # other fitted pairs, another whitening
    # Bent views for the fit only, likewise; the card says how they were bent.
    assert main(["whiten", str(tmp_path / "in.pt"), "--out", str(tmp_path / "bent.pt"), *common,
                 "--deform-probability", "1", "--deform-grid", "3", "5"]) == 0
    bent = json.loads((tmp_path / "bent.json").read_text())
    assert bent["whitening"]["deformation"] == {"probability": 1.0, "grid": [3, 5]}
    assert "deformation" not in white
    assert bent["whitening"]["validation_input"]["selection"] == pytest.approx(white["validation_input"]["selection"])
    assert load_weights(tmp_path / "bent.pt")[1].id != info.id
    # A bent-trained input's views are bent again by default; --deform-probability 0 turns it off.
    save_weights(tmp_path / "in_bent.pt", _model(0), keypoints="sift", trained=True,
                 model_card={**card, "deformation": {"probability": 1.0, "grid": [3, 5], "amplitude": 0.07}})
    assert main(["whiten", str(tmp_path / "in_bent.pt"), "--out", str(tmp_path / "inherit.pt"), *common]) == 0
    inherit = json.loads((tmp_path / "inherit.json").read_text())["whitening"]
    assert inherit["deformation"] == {"probability": 1.0, "grid": [3, 5], "amplitude": 0.07}
    assert load_weights(tmp_path / "inherit.pt")[1].id == load_weights(tmp_path / "bent.pt")[1].id  # the same views
    assert main(["whiten", str(tmp_path / "in_bent.pt"), "--out", str(tmp_path / "unbent.pt"), *common,
                 "--deform-probability", "0"]) == 0
    assert "deformation" not in json.loads((tmp_path / "unbent.json").read_text())["whitening"]
    # --mirror-images: the 4 images kept and a mirrored copy of each (new key-point sets), fitted together.
    assert main(["whiten", str(tmp_path / "in.pt"), "--out", str(tmp_path / "mirror.pt"), *common, "--mirror-images"]) == 0
    mirrored = json.loads((tmp_path / "mirror.json").read_text())["whitening"]
    assert mirrored["num_train_images"] == 8 and mirrored["num_train_images_mirrored"] == 4
    assert white["num_train_images_mirrored"] == 0
    assert mirrored["num_pairs"] > white["num_pairs"]
    assert mirrored["validation_input"]["selection"] == pytest.approx(white["validation_input"]["selection"])
    assert load_weights(tmp_path / "mirror.pt")[1].id != info.id
    # --keypoint-conf: the fit's and its validation's key-points; the card keeps the input's training conf
    # and records the fit's.
    assert white["keypoint_conf"] == build_keypoint_extractor("sift").conf
    assert main(["whiten", str(tmp_path / "in.pt"), "--out", str(tmp_path / "weak.pt"), *common,
                 "--keypoint-conf", '{"contrast_threshold": 0.02, "max_keypoints": -1}']) == 0
    weak = json.loads((tmp_path / "weak.json").read_text())
    assert weak["whitening"]["keypoint_conf"] == {**build_keypoint_extractor("sift").conf, "contrast_threshold": 0.02,
                                                  "max_keypoints": -1}
    assert weak["keypoint_conf"] == card["keypoint_conf"]
    assert load_weights(tmp_path / "weak.pt")[1].id != info.id  # other key-points, another fit


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_whiten_cli_refuses_bad_requests(tmp_path, capsys):
    save_weights(tmp_path / "in.pt", _model(0), keypoints="sift", trained=True)
    save_weights(tmp_path / "raw.pt", _model(1), keypoints="sift", trained=False)
    (tmp_path / "junk.pt").write_bytes(b"not weights")
    powered = AirCode({**dict(_model(0).conf), "pool_power": 0.5})
    powered.load_state_dict(_model(0).state_dict())
    save_weights(tmp_path / "pow.pt", powered, keypoints="sift", trained=True)
    signed = AirCode({**dict(_model(0).conf), "output_power": 0.5})
    signed.load_state_dict(_model(0).state_dict())
    save_weights(tmp_path / "opow.pt", signed, keypoints="sift", trained=True)
    data = ["--data", f"{COCO128}", "--max-images", "2", "--val-data", f"{COCO128}::val2017", "--val-max-images", "2"]
    out = ["--out", str(tmp_path / "w.pt")]
    cases = [
        (["in.pt", "--out", str(tmp_path / "in.pt"), *data], "is the input"),
        (["raw.pt", *out, *data], "untrained"),
        (["junk.pt", *out, *data], "junk.pt"),
        (["in.pt", *out, *data, "--shrinkage", "0"], "--shrinkage"),
        (["in.pt", *out, *data, "--dims", "0"], "--dims"),
        (["in.pt", *out, *data, "--pool-power", "0"], "--pool-power"),
        (["in.pt", *out, *data, "--pool-power", "1.5"], "--pool-power"),
        (["pow.pt", *out, *data, "--pool-power", "0.5"], "pools plainly"),
        (["in.pt", *out, *data, "--output-power", "0"], "--output-power"),
        (["in.pt", *out, *data, "--output-power", "2"], "--output-power"),
        (["opow.pt", *out, *data], "has output_power 0.5"),
        (["in.pt", *out, *data, "--position-scale", "0"], "--position-scale"),
        (["in.pt", *out, *data, "--views-per-image", "0"], "--views-per-image"),
        (["in.pt", *out, *data, "--max-images", "0"], "--max-images"),
        (["in.pt", *out, *data, "--max-keypoints-per-object", "4"], "--max-keypoints-per-object"),
        (["in.pt", *out, *data, "--whole-frame-max-keypoints", "0"], "--whole-frame-max-keypoints"),
        (["in.pt", *out, *data, "--subsample-probability", "-1"], "--subsample-probability"),
        (["in.pt", *out, *data, "--subsample-keypoints", "3", "9"], "--subsample-keypoints"),
        (["in.pt", *out, *data, "--deform-grid", "0", "3"], "deformation grid"),
        (["in.pt", *out, *data, "--keypoint-conf", '{"nope": 1}'], "--keypoint-conf"),
        (["in.pt", *out, *data, "--keypoint-conf", "[1]"], "--keypoint-conf"),
    ]
    for argv, message in cases:
        if argv[0] in {"in.pt", "raw.pt", "junk.pt", "pow.pt", "opow.pt"}:
            argv = [str(tmp_path / argv[0]), *argv[1:]]
        with pytest.raises(SystemExit) as exc:
            main(["whiten", *argv])
        assert exc.value.code == 2 and message in capsys.readouterr().err, message
    assert main(["whiten", str(tmp_path / "in.pt"), *out, "--data", f"{COCO128}",
                 "--val-data", str(tmp_path / "missing")]) == 2
    assert not (tmp_path / "w.pt").exists()
