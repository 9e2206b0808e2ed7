"""Training loop: a tiny run lowers the loss, resume continues exactly, the CLI exports weights."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from aircode_server.encoder.aircode import AirCode
from aircode_server.encoder.keypoints import build_keypoint_extractor
from aircode_server.encoder.regions import OBJECT_KEYPOINT_CONF, OBJECT_SCALES
from aircode_server.encoder.weights import load_weights
from aircode_server.training.data import ImageRecord, load_dataset, load_datasets
from aircode_server.training.losses import aircode_loss
from aircode_server.training.train import (
    Trainer,
    build_parser,
    conf_from_args,
    hold_out_validation,
    train_main,
)
from aircode_server.training.validate import (
    average_precision,
    build_validation_pairs,
    build_validation_sets,
    encode_sets,
    object_scales_card,
    revisit_metrics,
)
from aircode_server.training.views import WHOLE_FRAME_INDEX
from conftest import camera_path
from PIL import Image

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
COCO128 = DATASETS / "coco128"

pytestmark = pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")

TINY_MODEL = {"head_dim": 16, "num_heads": 2, "output_dim": 64}
# Images of coco128 train with several large objects, so a 3-image batch has negatives.
TINY_IMAGES = ["000000000009.jpg", "000000000025.jpg", "000000000030.jpg", "000000000034.jpg"]


@pytest.fixture(scope="module")
def records():
    by_name = {r.path.name: r for r in load_dataset(COCO128, split="train")}
    return [by_name[name] for name in TINY_IMAGES]


@pytest.fixture(scope="module")
def extractor():
    return build_keypoint_extractor("sift", max_keypoints=400)


def _conf(**overrides):
    conf = {
        "batch_images": 3,
        "steps": 20,
        "lr": 1e-4,
        "warp_worker": False,  # synchronous views: the run is reproducible
        "refresh_per_step": 0,
        "views_per_image": 1,
        "val_every": 0,
        "checkpoint_every": 0,
        "model": TINY_MODEL,
        "view": {"max_keypoints_per_object": 32, "max_objects_per_image": 4},
        # Export records no object_scales (the region alone, the extractor's conf): the CLI test checks them.
        "object_scales": [1.0],
        "object_keypoint_conf": {},
    }
    conf.update(overrides)
    return conf


def _batch_loss(trainer: Trainer, pairs) -> float:
    sets = [(torch.from_numpy(p.positions_a), torch.from_numpy(p.descriptors_a)) for p in pairs]
    sets += [(torch.from_numpy(p.positions_b), torch.from_numpy(p.descriptors_b)) for p in pairs]
    batch = AirCode.pad(sets)
    trainer.model.eval()
    with torch.no_grad():
        out = trainer.model(batch)
        n = len(pairs)
        parts = aircode_loss(out["descriptor"][:n], out["descriptor"][n:], out["location"], batch["mask"], trainer.loss_conf)
    return float(parts["positive"] * 0.5 + parts["negative"])


def test_tiny_training_run_lowers_the_loss(records, extractor, tmp_path):
    torch.set_num_threads(1)
    trainer = Trainer(records, extractor=extractor, conf=_conf(), cache_dir=tmp_path / "cache")
    fixed = trainer.sample_batch()
    assert len(fixed) >= 4
    before = _batch_loss(trainer, fixed)
    summary = trainer.fit(progress=False)
    stale = _batch_loss(trainer, fixed)
    trainer.recalibrate_batchnorm()  # what validation and export do before eval-mode use
    after = _batch_loss(trainer, fixed)
    assert summary["steps"] == 20
    assert after < 0.5 * before, (before, after)
    # Eval mode with the running averages of training lags the weights; re-estimated
    # statistics must not be worse.
    assert after <= stale + 1e-6
    first = np.mean([h["total"] for h in trainer.history[:5]])
    last = np.mean([h["total"] for h in trainer.history[-5:]])
    assert last < first
    # One padded forward pass per step: both views of every object are rows of one batch.
    assert all(h["objects"] >= 2 for h in trainer.history)


def test_resume_continues_like_an_uninterrupted_run(records, extractor, tmp_path):
    torch.set_num_threads(1)
    cache = tmp_path / "cache"
    straight = Trainer(records, extractor=extractor, conf=_conf(steps=4), cache_dir=cache)
    straight.fit(progress=False)

    first = Trainer(records, extractor=extractor, conf=_conf(steps=2), cache_dir=cache, out_dir=tmp_path / "run")
    first.fit(progress=False)
    assert (tmp_path / "run" / "checkpoint_last.pt").is_file()
    resumed = Trainer(records, extractor=extractor, conf=_conf(steps=4), cache_dir=cache, out_dir=tmp_path / "run")
    resumed.load_checkpoint(tmp_path / "run" / "checkpoint_last.pt")
    assert resumed.step == 2
    resumed.fit(progress=False)
    assert resumed.step == 4
    for (name, a), b in zip(straight.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.allclose(a.float(), b.float(), atol=1e-5), name
    assert [h["total"] for h in resumed.history] == pytest.approx([h["total"] for h in straight.history], rel=1e-4)


def test_resume_refuses_another_model_conf(records, extractor, tmp_path):
    trainer = Trainer(records[:2], extractor=extractor, conf=_conf(steps=1), cache_dir=tmp_path / "c", out_dir=tmp_path / "run")
    trainer.fit(progress=False)
    other = Trainer(records[:2], extractor=extractor, conf=_conf(model={**TINY_MODEL, "head_dim": 8}), cache_dir=tmp_path / "c")
    with pytest.raises(ValueError, match="model conf"):
        other.load_checkpoint(tmp_path / "run" / "checkpoint_last.pt")


def test_resume_refuses_another_keypoint_conf(records, extractor, tmp_path):
    trainer = Trainer(records[:2], extractor=extractor, conf=_conf(steps=1), cache_dir=tmp_path / "c", out_dir=tmp_path / "run")
    trainer.fit(progress=False)
    weaker = build_keypoint_extractor("sift", **{**extractor.conf, "contrast_threshold": 0.02})
    other = Trainer(records[:2], extractor=weaker, conf=_conf(steps=2), cache_dir=tmp_path / "c")
    with pytest.raises(ValueError, match="key-point conf"):
        other.load_checkpoint(tmp_path / "run" / "checkpoint_last.pt")
    same = Trainer(records[:2], extractor=extractor, conf=_conf(steps=2), cache_dir=tmp_path / "c")
    same.load_checkpoint(tmp_path / "run" / "checkpoint_last.pt")
    assert same.step == 1


def _tiny_coco(root: Path, split: str, names: list[str]) -> Path:
    """A COCO-layout folder (annotations/instances_<split>.json + images/<split>/) over real coco128 files."""
    raw = json.loads((COCO128 / "coco_json" / "instances_train2017.json").read_text())
    images = [i for i in raw["images"] if i["file_name"] in names]
    ids = {i["id"] for i in images}
    subset = {**raw, "images": images, "annotations": [a for a in raw["annotations"] if a["image_id"] in ids]}
    (root / "annotations").mkdir(parents=True, exist_ok=True)
    (root / "annotations" / f"instances_{split}.json").write_text(json.dumps(subset))
    (root / "images" / split).mkdir(parents=True, exist_ok=True)
    for name in names:
        (root / "images" / split / name).symlink_to(COCO128 / "images" / "train2017" / name)
    return root


def test_cli_trains_validates_and_exports(tmp_path):
    torch.set_num_threads(1)
    data = _tiny_coco(tmp_path / "tiny", "train2017", TINY_IMAGES[:3])
    _tiny_coco(tmp_path / "tiny", "val2017", [TINY_IMAGES[3], "000000000036.jpg"])
    export = tmp_path / "weights" / "aircode_sift.pt"
    code = train_main(
        [
            "--data", str(data), "--val-data", str(data), "--steps", "3", "--batch-images", "3",
            "--out", str(tmp_path / "runs" / "cli"), "--export", str(export), "--no-warp-worker",
            "--refresh-per-step", "1", "--views-per-image", "1", "--val-every", "2", "--threads", "1",
            "--model-conf", json.dumps(TINY_MODEL), "--max-keypoints-per-object", "32", "--no-progress", "--export-last",
        ]
    )
    assert code == 0
    model, info = load_weights(export, keypoints="sift")
    assert info.trained and model.conf["head_dim"] == 16
    card = json.loads(export.with_suffix(".json").read_text())
    assert card["weights_id"] == info.id and card["exported"] == "last"
    assert info.model_card["steps"] == 3  # the card also travels inside the weights file
    assert card["steps"] == 3 and card["keypoints"] == "sift" and card["seed"] == 0
    assert card["data"] == [str(data)]
    assert card["validation_initial"]["step"] == 0 and card["validation_final"]["step"] == 3
    assert 0.0 <= card["validation_best"]["ap"] <= 1.0
    assert card["losses_last_20"]["total"] > 0
    history = [json.loads(line) for line in (tmp_path / "runs" / "cli" / "history.jsonl").read_text().splitlines()]
    assert [h["step"] for h in history if h["type"] == "step"] == [1, 2, 3]
    assert [h["step"] for h in history if h["type"] == "validation"] == [0, 2, 3]
    with Image.open(tmp_path / "runs" / "cli" / "training_curves.png") as curves:  # drawn from that history
        assert curves.format == "PNG" and curves.width > 1000
    # The card records the exported objects' threshold at the service's object scales, as
    # aircode-db object-scales would for the same file and validation images.
    entry = card["object_scales"]
    assert set(entry["thresholds"]) == {"1", "1,0.71,0.5,0.35;contrast_threshold:0.02,max_keypoints:-1"} and entry["val_data"] == [str(data)]
    # Scale 1 is the trainer's own mask validation, there of the float32 weights, here of the float16 file.
    assert entry["thresholds"]["1"] == pytest.approx(card["threshold"], abs=1e-3)
    val_records = load_datasets([str(data)], split="val")
    expected = object_scales_card(load_weights(export)[0].optimize_for_inference("fp32"), val_records,
                                  build_keypoint_extractor("sift"), [OBJECT_SCALES], val_data=[str(data)],
                                  keypoint_confs=[OBJECT_KEYPOINT_CONF["sift"]],
                                  view_conf={"max_keypoints_per_object": 32})
    assert entry["thresholds"] == pytest.approx(expected["thresholds"]) and entry["best"] == expected["best"]
    assert entry["num_val_images"] == card["num_val_images"] == len(val_records)
    # --resume with nothing to resume from is a usage error, not a crash.
    assert train_main(["--data", str(data), "--resume", "--out", str(tmp_path / "empty")]) == 2
    # --object-scales 1 --object-keypoint-conf {}: the region alone on the extractor's conf, nothing recorded.
    again = tmp_path / "weights" / "one_scale.pt"
    assert train_main(["--data", str(data), "--val-data", str(data), "--steps", "1", "--batch-images", "3", "--no-warp-worker",
                       "--views-per-image", "1", "--threads", "1", "--model-conf", json.dumps(TINY_MODEL),
                       "--max-keypoints-per-object", "32", "--no-progress", "--export", str(again), "--object-scales", "1",
                       "--object-keypoint-conf", "{}"]) == 0
    assert "object_scales" not in json.loads(again.with_suffix(".json").read_text())
    # --keypoint-conf: the views are detected with it (here the served objects' SIFT conf) and the card says so.
    served = tmp_path / "weights" / "served_keypoints.pt"
    argv = ["--data", str(data), "--val-data", str(data), "--steps", "1", "--batch-images", "3", "--no-warp-worker",
            "--views-per-image", "1", "--threads", "1", "--model-conf", json.dumps(TINY_MODEL),
            "--max-keypoints-per-object", "32", "--no-progress", "--object-scales", "1", "--object-keypoint-conf", "{}"]
    assert train_main([*argv, "--export", str(served), "--keypoint-conf", json.dumps(OBJECT_KEYPOINT_CONF["sift"])]) == 0
    conf = json.loads(served.with_suffix(".json").read_text())["keypoint_conf"]
    assert conf == {**build_keypoint_extractor("sift").conf, **OBJECT_KEYPOINT_CONF["sift"]}
    # A key the extractor does not know is refused before anything trains.
    assert train_main([*argv, "--export", str(tmp_path / "weights" / "bad.pt"), "--keypoint-conf", '{"nope": 1}']) == 2
    assert not (tmp_path / "weights" / "bad.pt").exists()


def test_average_precision_and_revisit_metrics():
    assert average_precision(np.array([0.9, 0.8, 0.1]), np.array([1, 1, 0])) == pytest.approx(1.0)
    # Ranking: neg, pos, neg, pos -> precision 1/2 and 2/4.
    assert average_precision(np.array([0.9, 0.8, 0.7, 0.6]), np.array([0, 1, 0, 1])) == pytest.approx(0.5)
    a = np.eye(3, 8, dtype=np.float32)
    metrics = revisit_metrics(a, a.copy())
    assert metrics["ap"] == pytest.approx(1.0) and metrics["recall_at_1"] == 1.0
    assert metrics["positive_mean"] == pytest.approx(1.0) and metrics["negative_mean"] == pytest.approx(0.0)
    collapsed = np.ones((3, 8), np.float32) / np.sqrt(8)
    assert revisit_metrics(collapsed, collapsed)["negative_mean"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match=r"\(3, 8\)"):
        revisit_metrics(a, a[:2])


def test_validation_pools_whole_frames_as_the_service_does():
    """A whole-frame pair is scored with the pooled frame descriptor (frame_pooling_sets), an
    object pair with its one set; validation_conf['frame_pooling'] = () turns pooling off."""
    from aircode_server.encoder.regions import (
        FRAME_POOLING_GRIDS,
        frame_pooling_sets,
        pool_descriptors,
    )
    from aircode_server.training import validate
    from aircode_server.training.validate import encode_pair_side, encode_sets
    from aircode_server.training.views import ObjectPair

    torch.manual_seed(0)
    model = AirCode().eval()
    rng = np.random.default_rng(0)

    def cloud(n):
        return rng.uniform(-1, 1, (n, 2)).astype(np.float32), rng.random((n, 128)).astype(np.float32)

    frame = ObjectPair(0, WHOLE_FRAME_INDEX, *cloud(300), *cloud(280))
    obj = ObjectPair(1, 0, *cloud(60), *cloud(50))
    assert frame.whole_frame and not obj.whole_frame
    got = encode_pair_side(model, [frame, obj], "a")
    parts = frame_pooling_sets(frame.positions_a, frame.descriptors_a, FRAME_POOLING_GRIDS)
    assert len(parts) == 14
    expected = pool_descriptors(encode_sets(model, parts + [(obj.positions_a, obj.descriptors_a)]), [14, 1])
    np.testing.assert_allclose(got, expected, atol=1e-6)
    single = encode_sets(model, [(frame.positions_a, frame.descriptors_a)])[0]
    assert float(got[0] @ single) < 0.99999
    saved = validate.validation_conf["frame_pooling"]
    try:
        validate.validation_conf["frame_pooling"] = ()
        np.testing.assert_allclose(encode_pair_side(model, [frame], "a")[0], single, atol=1e-6)
    finally:
        validate.validation_conf["frame_pooling"] = saved


def test_best_f1_threshold_separates_scores():
    from aircode_server.training.validate import best_f1

    f1, threshold = best_f1(np.array([0.9, 0.8, 0.3, 0.2]), np.array([1, 1, 0, 0]))
    assert f1 == pytest.approx(1.0) and 0.3 < threshold < 0.8
    f1, threshold = best_f1(np.array([0.9, 0.8, 0.7]), np.array([1, 0, 1]))
    # Either cut below 0.9 (P=1, R=1/2, F1=2/3) or below 0.7 (P=2/3, R=1, F1=0.8).
    assert f1 == pytest.approx(0.8) and threshold < 0.7


def _recording_evaluate(aps, seen):
    """A stand-in for validate.evaluate_model: the next AP of ``aps``, threshold 0.1 x the call
    number, and a copy of each scored model's weights appended to ``seen``."""

    def fake_evaluate(model, pairs, batch_objects=64):
        seen.append({k: v.clone() for k, v in model.state_dict().items()})
        return {"ap": next(aps), "threshold": 0.1 * len(seen), "positive_mean": 0.0, "negative_mean": 0.0, "recall_at_1": 0.0}

    return fake_evaluate


def test_best_validation_weights_are_kept_and_exported(records, extractor, tmp_path, monkeypatch):
    import aircode_server.training.validate as validate_module

    aps = iter([0.1, 0.5, 0.3])  # step 0, step 2, step 4: the best is step 2
    snapshots = {}

    def fake_evaluate(model, pairs, batch_objects=64):
        snapshots[trainer.step] = {k: v.clone() for k, v in model.state_dict().items()}
        return {"ap": next(aps), "threshold": 0.5, "positive_mean": 0.0, "negative_mean": 0.0, "recall_at_1": 0.0}

    monkeypatch.setattr(validate_module, "evaluate_model", fake_evaluate)
    trainer = Trainer(records[:3], extractor=extractor, val_records=records, conf=_conf(steps=4, val_every=2, validation={"box_regions": False, "frame_regions": False, "bent_regions": False}),
                      cache_dir=tmp_path / "c", out_dir=tmp_path / "run")
    summary = trainer.fit(progress=False)
    assert [v["step"] for v in trainer.validations] == [0, 2, 4]
    assert summary["validation_best"]["step"] == 2
    assert (tmp_path / "run" / "checkpoint_best.pt").is_file()
    weights_id, card_path = trainer.export(tmp_path / "w.pt", summary=summary)
    model, info = load_weights(tmp_path / "w.pt", keypoints="sift")
    assert info.model_card["exported"].startswith("best") and info.model_card["threshold"] == 0.5
    for name, tensor in model.state_dict().items():
        if tensor.is_floating_point() and "running" not in name:
            assert torch.allclose(tensor, snapshots[2][name].half().float(), atol=1e-3), name
    # --export-last: the last weights, and the card's figures and threshold are theirs (step 4).
    trainer.validations[-1]["threshold"] = 0.7
    trainer.export(tmp_path / "last.pt", summary=summary, use_best=False)
    model, info = load_weights(tmp_path / "last.pt", keypoints="sift")
    card = info.model_card
    assert card["exported"] == "last" and card["validation_best"]["step"] == 4 and card["threshold"] == 0.7
    assert card["validation_best_checkpoint"]["step"] == 2
    for name, tensor in model.state_dict().items():
        if tensor.is_floating_point() and "running" not in name:
            assert torch.allclose(tensor, snapshots[4][name].half().float(), atol=1e-3), name


@pytest.mark.parametrize("keep_best_file", [True, False])
def test_a_resumed_run_whose_best_is_its_start_exports_weights_its_card_describes(
    records, extractor, tmp_path, monkeypatch, keep_best_file
):
    import aircode_server.training.validate as validate_module

    aps = iter([0.9, 0.5, 0.4, 0.3])  # steps 0 (best: a fine-tune's start), 2; resumed: 2 again, 4 (last)
    seen = []

    monkeypatch.setattr(validate_module, "evaluate_model", _recording_evaluate(aps, seen))
    conf = _conf(steps=2, val_every=2, checkpoint_every=2, validation={"box_regions": False, "frame_regions": False, "bent_regions": False})
    first = Trainer(records[:3], extractor=extractor, val_records=records, conf=conf, cache_dir=tmp_path / "c", out_dir=tmp_path / "run")
    first.fit(progress=False)
    assert first.best["step"] == 0 and (tmp_path / "run" / "checkpoint_best.pt").is_file()
    if not keep_best_file:  # a run dir from before step-0 bests were kept
        (tmp_path / "run" / "checkpoint_best.pt").unlink()
    resumed = Trainer(records[:3], extractor=extractor, val_records=records, conf={**conf, "steps": 4},
                      cache_dir=tmp_path / "c", out_dir=tmp_path / "run")
    resumed.load_checkpoint(tmp_path / "run" / "checkpoint_last.pt")
    summary = resumed.fit(progress=False)
    resumed.export(tmp_path / "w.pt", summary=summary)
    model, info = load_weights(tmp_path / "w.pt", keypoints="sift")
    card = info.model_card
    expected = seen[0] if keep_best_file else seen[-1]
    if keep_best_file:
        assert card["exported"] == "best validation AP (step 0)" and card["threshold"] == pytest.approx(0.1)
    else:
        assert card["exported"].startswith("last (step 4") and card["validation_best"]["step"] == 4
        assert card["threshold"] == pytest.approx(0.1 * len(seen)) and card["validation_best_checkpoint"]["step"] == 0
    for name, tensor in model.state_dict().items():
        if tensor.is_floating_point() and "running" not in name:
            assert torch.allclose(tensor, expected[name].half().float(), atol=1e-3), name


def test_time_budget_stops_cleanly_and_exports_untrained(records, extractor, tmp_path):
    trainer = Trainer(records[:2], extractor=extractor, conf=_conf(steps=50, max_minutes=0.001), cache_dir=tmp_path / "c",
                      out_dir=tmp_path / "run")
    summary = trainer.fit(progress=False)
    assert summary["stopped_by"] == "time" and summary["steps"] < 50
    assert (tmp_path / "run" / "checkpoint_last.pt").is_file()
    _, card_path = trainer.export(tmp_path / "w.pt", summary=summary)
    _, info = load_weights(tmp_path / "w.pt")
    assert info.trained == (summary["steps"] > 0)
    assert json.loads(card_path.read_text())["stopped_by"] == "time"


def test_cosine_schedule_runs_by_global_step(records, extractor, tmp_path):
    trainer = Trainer(
        records, extractor=extractor, conf=_conf(steps=100, lr=1e-3, lr_schedule="cosine", lr_min=1e-5),
        cache_dir=tmp_path / "cache",
    )
    assert trainer.learning_rate(0) == pytest.approx(1e-3)
    assert trainer.learning_rate(50) == pytest.approx((1e-3 + 1e-5) / 2)
    assert trainer.learning_rate(100) == pytest.approx(1e-5)
    assert trainer.learning_rate(25) > trainer.learning_rate(26)  # monotone decay
    trainer.step = 50
    trainer.train_step()  # the optimiser gets the learning rate of the step it takes
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(trainer.learning_rate(50))
    restart = Trainer(
        records, extractor=extractor,
        conf=_conf(steps=300, lr=1e-3, lr_schedule="cosine", lr_min=1e-5, lr_cycle_start=100),
        cache_dir=tmp_path / "cache",
    )  # a warm restart for a resumed run: the curve starts over at step 100
    assert restart.learning_rate(100) == pytest.approx(1e-3)
    assert restart.learning_rate(200) == pytest.approx((1e-3 + 1e-5) / 2)
    assert restart.learning_rate(300) == pytest.approx(1e-5)
    constant = Trainer(records, extractor=extractor, conf=_conf(lr=3e-4), cache_dir=tmp_path / "cache")
    assert constant.learning_rate(0) == constant.learning_rate(10**6) == pytest.approx(3e-4)
    with pytest.raises(ValueError, match="lr_schedule"):
        Trainer(records, extractor=extractor, conf=_conf(lr_schedule="linear"), cache_dir=tmp_path / "cache")
    with pytest.raises(ValueError, match="precision"):
        Trainer(records, extractor=extractor, conf=_conf(precision="fp16"), cache_dir=tmp_path / "cache")


def test_bf16_autocast_training_lowers_the_loss(records, extractor, tmp_path):
    torch.set_num_threads(1)
    trainer = Trainer(records, extractor=extractor, conf=_conf(precision="bf16"), cache_dir=tmp_path / "cache")
    assert trainer.autocast
    fixed = trainer.sample_batch()
    before = _batch_loss(trainer, fixed)
    trainer.fit(progress=False)
    trainer.recalibrate_batchnorm()
    after = _batch_loss(trainer, fixed)
    assert after < 0.6 * before, (before, after)
    # The weights stay float32 (autocast casts per op), so export and serving are unchanged.
    assert all(p.dtype == torch.float32 for p in trainer.model.parameters())


def test_resume_drops_a_best_measured_on_another_validation_set(records, extractor, tmp_path):
    kw = dict(extractor=extractor, conf=_conf(steps=1), cache_dir=tmp_path / "c")
    first = Trainer(records[:2], val_records=records[2:4], out_dir=tmp_path / "run", **kw)
    first.fit(progress=False)
    assert first.best is not None
    same = Trainer(records[:2], val_records=records[2:4], **kw)
    same.load_checkpoint(tmp_path / "run" / "checkpoint_last.pt")
    assert same.best == first.best
    other = Trainer(records[:2], val_records=records[3:4], **kw)
    assert other.validation_signature() != first.validation_signature()
    other.load_checkpoint(tmp_path / "run" / "checkpoint_last.pt")
    assert other.best is None


def test_cli_mirror_images_trains_on_a_mirrored_copy_of_each_training_image_but_never_of_validation(tmp_path, monkeypatch):
    import aircode_server.training.train as train_module

    torch.set_num_threads(1)
    data = _tiny_coco(tmp_path / "tiny", "train2017", TINY_IMAGES[:3])
    _tiny_coco(tmp_path / "tiny", "val2017", [TINY_IMAGES[3], "000000000036.jpg"])
    seen = {}

    class Recording(train_module.Trainer):
        def __init__(self, records, **kwargs):
            seen["records"] = list(records)
            super().__init__(records, **kwargs)

    monkeypatch.setattr(train_module, "Trainer", Recording)
    export = tmp_path / "mirrored.pt"
    code = train_main([
        "--data", str(data), "--data", f"{data}::val2017", "--val-data", str(data), "--val-max-images", "1",
        "--mirror-images", "--steps", "1", "--batch-images", "3", "--no-warp-worker", "--refresh-per-step", "1",
        "--views-per-image", "1", "--val-every", "0", "--threads", "1", "--model-conf", json.dumps(TINY_MODEL),
        "--max-keypoints-per-object", "32", "--no-progress", "--export-last", "--export", str(export),
        "--cache-dir", str(tmp_path / "cache"),
    ])
    assert code == 0
    names = sorted((r.path.name, r.mirrored) for r in seen["records"])
    trained = [*TINY_IMAGES[:3], "000000000036.jpg"]  # the rest of the val split trains, TINY_IMAGES[3] validates
    assert names == sorted((name, mirrored) for name in trained for mirrored in (False, True))
    card = json.loads(export.with_suffix(".json").read_text())
    assert card["num_train_images"] == 8 and card["num_train_images_mirrored"] == 4
    assert list((tmp_path / "cache" / "original").glob("*-mirrored-*.npz"))


def test_validation_images_are_held_out_of_training_and_the_rest_of_their_split_trains():
    def rec(folder, name):
        return ImageRecord(path=Path(folder) / name, width=64, height=48)

    train = [rec("coco128/train2017", "a.jpg"), rec("coco_tiny/val2017", "v2.jpg"), rec("coco_tiny/val2017", "x.jpg")]
    val_split = [rec("coco128/val2017", n) for n in ("v1.jpg", "v2.jpg", "v3.jpg", "v4.jpg")]
    # The rest of a validation split joins training; only the sampled images are held out.
    kept, val = hold_out_validation(train + val_split, val_split, max_images=2)
    assert [r.path.name for r in val] == ["v1.jpg", "v2.jpg"]
    # v2.jpg is held out under any folder (the same COCO image in coco_tiny).
    assert [str(r.path) for r in kept] == ["coco128/train2017/a.jpg", "coco_tiny/val2017/x.jpg", "coco128/val2017/v3.jpg", "coco128/val2017/v4.jpg"]
    kept, val = hold_out_validation(train, val_split, max_images=None)
    assert len(val) == 4 and [r.path.name for r in kept] == ["a.jpg", "x.jpg"]


def _one_step_fine_tune_args(tmp_path: Path) -> list[str]:
    """train options for a 1-step run on 3 tiny training images (2 validation images); add --init-weights."""
    torch.set_num_threads(1)
    data = _tiny_coco(tmp_path / "tiny", "train2017", TINY_IMAGES[:3])
    _tiny_coco(tmp_path / "tiny", "val2017", [TINY_IMAGES[3], "000000000036.jpg"])
    return ["--data", str(data), "--val-data", str(data), "--steps", "1", "--batch-images", "3", "--no-warp-worker",
            "--refresh-per-step", "1", "--views-per-image", "1", "--val-every", "1", "--threads", "1",
            "--max-keypoints-per-object", "32", "--no-progress"]


def test_cli_fine_tune_keeps_its_starts_powers_unless_model_conf_sets_them(tmp_path):
    from aircode_server.encoder.weights import save_weights

    common = [*_one_step_fine_tune_args(tmp_path), "--export-last", "--init-weights", str(tmp_path / "start.pt")]
    start = AirCode({**TINY_MODEL, "descriptor_dim": 128, "pool_power": 0.5, "output_power": 0.6})
    save_weights(tmp_path / "start.pt", start, keypoints="sift", trained=True)
    # --model-conf gives the shapes only: the start's powers carry over.
    assert train_main([*common, "--model-conf", json.dumps(TINY_MODEL), "--export", str(tmp_path / "kept.pt")]) == 0
    kept, _ = load_weights(tmp_path / "kept.pt")
    assert kept.pool_power == 0.5 and kept.output_power == 0.6
    # A power --model-conf sets wins: the same tensors fine-tune under the plain sum.
    assert train_main([*common, "--model-conf", json.dumps({**TINY_MODEL, "pool_power": 1.0}),
                       "--export", str(tmp_path / "plain.pt")]) == 0
    plain, _ = load_weights(tmp_path / "plain.pt")
    assert plain.pool_power == 1.0 and "pool_power" not in plain.conf and plain.output_power == 0.6
    # Shapes must still agree.
    assert train_main([*common, "--model-conf", json.dumps({**TINY_MODEL, "output_dim": 32}),
                       "--export", str(tmp_path / "other.pt")]) == 2


def test_cli_warns_when_the_start_is_a_whitened_file_and_its_output_trains(tmp_path, caplog):
    import logging

    from aircode_server.encoder.weights import save_weights

    common = [*_one_step_fine_tune_args(tmp_path), "--model-conf", json.dumps(TINY_MODEL)]
    start = AirCode({**TINY_MODEL, "descriptor_dim": 128})
    save_weights(tmp_path / "plain.pt", start, keypoints="sift", trained=True)
    card = {"whitening": {"shrinkage": 0.03}, "whitened_from": {"weights_id": "aircode-sift128-0123456789ab"}}
    save_weights(tmp_path / "white.pt", start, keypoints="sift", trained=True, model_card=card)
    runs = {"plain": ["--init-weights", str(tmp_path / "plain.pt")],
            "white": ["--init-weights", str(tmp_path / "white.pt")],
            "frozen": ["--init-weights", str(tmp_path / "white.pt"), "--freeze", "output"]}
    warned = {}
    for name, options in runs.items():
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="aircode_server"):
            assert train_main([*common, *options, "--out", str(tmp_path / name)]) == 0
        warned[name] = [r.getMessage() for r in caplog.records if "is a whitened file" in r.getMessage()]
    assert not warned["plain"] and not warned["frozen"]
    assert len(warned["white"]) == 1 and "aircode-sift128-0123456789ab" in warned["white"][0]


def test_cli_refuses_a_run_whose_every_training_image_is_a_validation_image(tmp_path):
    data = _tiny_coco(tmp_path / "tiny", "val2017", TINY_IMAGES[:2])
    code = train_main(["--data", f"{data}::val2017", "--val-data", str(data), "--steps", "1", "--no-progress"])
    assert code == 2


@pytest.mark.parametrize("mean_ap", [0.7, 0.4])
def test_export_mean_ships_the_mean_of_best_and_last_only_when_validation_prefers_it(records, extractor, tmp_path, monkeypatch, mean_ap):
    import aircode_server.training.validate as validate_module

    aps = iter([0.1, 0.5, 0.3, mean_ap])  # steps 0, 2 (best), 4 (last), then the mean of 2 and 4
    seen = []

    monkeypatch.setattr(validate_module, "evaluate_model", _recording_evaluate(aps, seen))
    trainer = Trainer(records[:3], extractor=extractor, val_records=records, conf=_conf(steps=4, val_every=2, validation={"box_regions": False, "frame_regions": False, "bent_regions": False}),
                      cache_dir=tmp_path / "c", out_dir=tmp_path / "run")
    summary = trainer.fit(progress=False)
    trainer.export(tmp_path / "w.pt", summary=summary, try_mean=True)
    model, info = load_weights(tmp_path / "w.pt", keypoints="sift")
    card = info.model_card
    assert len(seen) == 4 and card["mean_candidate"]["ap"] == mean_ap and card["mean_candidate"]["step"] == "mean of steps 2 and 4"
    best, last = seen[1], seen[2]
    if mean_ap > 0.5:
        assert card["exported"].startswith("mean") and card["validation_best"]["ap"] == mean_ap
        assert card["threshold"] == pytest.approx(0.4) and card["validation_best_checkpoint"]["step"] == 2
        expected = {k: (best[k] + last[k]) / 2 for k in best if best[k].is_floating_point()}
    else:
        assert card["exported"].startswith("best") and card["validation_best"]["step"] == 2 and card["threshold"] == pytest.approx(0.2)
        expected = {k: best[k] for k in best if best[k].is_floating_point()}
    for name, tensor in model.state_dict().items():
        if name in expected:
            assert torch.allclose(tensor, expected[name].half().float(), atol=1e-3), name


@pytest.mark.parametrize("average_ap", [0.9, 0.2])
def test_weight_averaging_ships_the_average_of_the_validated_steps_only_when_validation_prefers_it(
    records, extractor, tmp_path, monkeypatch, average_ap
):
    import aircode_server.training.validate as validate_module

    aps = iter([0.1, 0.3, 0.5, 0.4, average_ap])  # steps 0, 2, 4 (best), 6 (last), then the average of 2, 4, 6
    seen = []

    monkeypatch.setattr(validate_module, "evaluate_model", _recording_evaluate(aps, seen))
    conf = _conf(steps=6, val_every=2, average_from=2, validation={"box_regions": False, "frame_regions": False, "bent_regions": False})
    trainer = Trainer(records[:3], extractor=extractor, val_records=records, conf=conf, cache_dir=tmp_path / "c", out_dir=tmp_path / "run")
    summary = trainer.fit(progress=False)
    assert trainer.average["steps"] == [2, 4, 6]
    trainer.export(tmp_path / "w.pt", summary=summary)
    model, info = load_weights(tmp_path / "w.pt", keypoints="sift")
    card = info.model_card
    assert len(seen) == 5 and card["average_from"] == 2
    assert card["average_candidate"]["ap"] == average_ap and card["average_candidate"]["step"] == "average of the 3 validated steps 2-6"
    validated = seen[1:4]  # the weights each validation scored, BatchNorm statistics included
    if average_ap > 0.5:
        assert card["exported"].startswith("equal-weight average") and card["validation_best"]["ap"] == average_ap
        assert card["threshold"] == pytest.approx(0.5) and card["validation_best_checkpoint"]["step"] == 4
        expected = {k: sum(s[k] for s in validated) / 3 for k in validated[0] if validated[0][k].is_floating_point()}
    else:
        assert card["exported"].startswith("best") and card["validation_best"]["step"] == 4
        expected = {k: validated[1][k] for k in validated[1] if validated[1][k].is_floating_point()}
    for name, tensor in model.state_dict().items():
        if name in expected:
            assert torch.allclose(tensor, expected[name].half().float(), atol=1e-3), name


def test_weight_average_survives_resume(records, extractor, tmp_path):
    conf = dict(steps=4, val_every=2, checkpoint_every=2, average_from=2, validation={"box_regions": False, "frame_regions": False, "bent_regions": False})
    straight = Trainer(records[:3], extractor=extractor, val_records=records[:2], conf=_conf(**conf), cache_dir=tmp_path / "c")
    straight.fit(progress=False)
    first = Trainer(records[:3], extractor=extractor, val_records=records[:2], conf=_conf(**{**conf, "steps": 2}),
                    cache_dir=tmp_path / "c", out_dir=tmp_path / "run")
    first.fit(progress=False)
    resumed = Trainer(records[:3], extractor=extractor, val_records=records[:2], conf=_conf(**conf),
                      cache_dir=tmp_path / "c", out_dir=tmp_path / "run")
    resumed.load_checkpoint(tmp_path / "run" / "checkpoint_last.pt")
    assert resumed.average["steps"] == [2]
    resumed.fit(progress=False)
    assert resumed.average["steps"] == straight.average["steps"] == [2, 4]
    for name, tensor in straight.average["state"].items():
        assert torch.allclose(resumed.average["state"][name].float(), tensor.float(), atol=1e-5), name


def test_negative_memory_keeps_earlier_steps_as_negatives_but_never_the_same_image(records, extractor, tmp_path, monkeypatch):
    import aircode_server.training.train as train_module

    seen = []
    real_loss = train_module.aircode_loss

    def spy(*args, memory=None, memory_excluded=None, **kwargs):
        seen.append((memory, memory_excluded))
        return real_loss(*args, memory=memory, memory_excluded=memory_excluded, **kwargs)

    monkeypatch.setattr(train_module, "aircode_loss", spy)
    trainer = Trainer(records, extractor=extractor, conf=_conf(steps=4, batch_images=2, negative_memory=2), cache_dir=tmp_path / "c")
    images = []
    for _ in range(4):
        trainer.train_step()
        images.append(trainer._memory[-1][1])
    assert seen[0] == (None, None)  # the first step has no memory yet
    for step in range(1, 4):
        memory, excluded = seen[step]
        kept = torch.cat(images[max(0, step - 2):step])  # the last two steps' rows, oldest first
        assert memory.shape[0] == kept.shape[0] and not memory.requires_grad
        assert torch.equal(excluded, images[step][:, None] == kept[None, :])
    assert len(trainer._memory) == 2


# Two coco128 train images with a usable person (category 1) and nothing else in common, beside the
# tiny images (no category shared with them or with each other).
PERSON_IMAGES = ["000000000036.jpg", "000000000322.jpg"]


def test_category_images_counts_an_image_and_its_mirror_once():
    from aircode_server.training.data import ObjectAnnotation
    from aircode_server.training.train import category_images
    from aircode_server.training.views import ImageObjects

    def image(name, categories, usable, mirrored=False):
        objects = [ObjectAnnotation(polygons=[], category_id=c) for c in categories]
        record = ImageRecord(path=Path("/data") / name, width=10, height=10, objects=objects, mirrored=mirrored)
        return ImageObjects(record=record, features={}, object_indices=usable)

    images = [
        image("a.jpg", [1, 2], [0, 1]),
        image("a.jpg", [1, 2], [0, 1], mirrored=True),  # a's mirror: the same source image
        image("b.jpg", [1, 3], [0]),  # its category 3 object is not usable: no member of 3
        image("c.jpg", [2, 2, 3], [0, 1, 2]),  # two objects of 2: the image counts once
    ]
    assert category_images(images, 2) == {1: [0, 1, 2], 2: [0, 1, 3]}
    assert category_images(images, 3) == {}
    assert category_images(images, 1) == {1: [0, 1, 2], 2: [0, 1, 3], 3: [3]}


def test_class_batches_draw_one_category_and_resume_draws_as_an_uninterrupted_run(records, extractor, tmp_path):
    torch.set_num_threads(1)
    by_name = {r.path.name: r for r in load_dataset(COCO128, split="train")}
    data = records + [by_name[name] for name in PERSON_IMAGES]
    people = {len(records), len(records) + 1}
    conf = _conf(steps=4, batch_images=2, class_batches=1.0, class_batch_min_images=2, checkpoint_every=2)
    trainer = Trainer(data, extractor=extractor, conf=conf, cache_dir=tmp_path / "c")
    assert trainer.class_images == {1: sorted(people)}  # the only category of two images
    assert all(set(trainer._class_batch_images()) == people for _ in range(5))
    for _ in range(3):  # (a warped view may lose an object's key-points: its pairs may be fewer)
        assert {p.image_index for p in trainer.sample_batch()} <= people
    assert trainer._cursor == 0  # the epoch order untouched
    # At 0.5 some batches are the category's and some random ones (seeded, a stream of their own).
    half = Trainer(data, extractor=extractor, conf={**conf, "class_batches": 0.5}, cache_dir=tmp_path / "c")
    kinds = []
    for _ in range(12):
        kinds.append(bool(half._class_batch_images()))
    assert 0 < sum(kinds) < 12
    # Resume: the class stream continues where the checkpoint left it.
    out = tmp_path / "run"
    first = Trainer(data, extractor=extractor, conf={**conf, "class_batches": 0.5, "steps": 2}, out_dir=out,
                    cache_dir=tmp_path / "c")
    first.fit(progress=False)
    whole = Trainer(data, extractor=extractor, conf={**conf, "class_batches": 0.5}, cache_dir=tmp_path / "c")
    for _ in range(2):
        whole.train_step()
    resumed = Trainer(data, extractor=extractor, conf={**conf, "class_batches": 0.5}, cache_dir=tmp_path / "c")
    resumed.load_checkpoint(out / "checkpoint_last.pt")
    assert resumed.class_rng.bit_generator.state == whole.class_rng.bit_generator.state
    summary = trainer.fit(progress=False)
    assert summary["steps"] == 4 and all(np.isfinite(h["total"]) for h in trainer.history)
    card = trainer.model_card(summary, exported="t")
    assert card["class_batches"] == {"probability": 1.0, "min_images": 2, "categories": 1}
    plain = Trainer(records, extractor=extractor, conf=_conf(steps=1), cache_dir=tmp_path / "c")
    assert "class_batches" not in plain.model_card(summary, exported="t")
    with pytest.raises(ValueError, match="needs a category with at least 2"):
        Trainer(records, extractor=extractor, conf=_conf(class_batches=0.5, class_batch_min_images=2), cache_dir=tmp_path / "c")
    with pytest.raises(ValueError, match=r"class_batches must lie in \[0, 1\]"):
        Trainer(records, extractor=extractor, conf=_conf(class_batches=1.5), cache_dir=tmp_path / "c")
    assert conf_from_args(build_parser().parse_args(["--data", "x", "--class-batches", "0.5"]))["class_batches"] == 0.5
    assert conf_from_args(build_parser().parse_args(["--data", "x"]))["class_batches"] == 0.0


def test_whole_frames_train_without_their_own_objects_as_negatives(records, extractor, tmp_path):
    from aircode_server.training.train import not_negatives

    torch.set_num_threads(1)
    view = {"max_keypoints_per_object": 32, "max_objects_per_image": 4, "whole_frame_probability": 1.0}
    trainer = Trainer(records, extractor=extractor, conf=_conf(steps=3, view=view), cache_dir=tmp_path / "cache")
    pairs = trainer.sample_batch()
    frames = [i for i, p in enumerate(pairs) if p.whole_frame]
    assert len(frames) == len({p.image_index for p in pairs})  # one frame per batch image
    mark = not_negatives(pairs)
    for i, p in enumerate(pairs):
        for j, q in enumerate(pairs):
            assert bool(mark[i, j]) == (p.image_index == q.image_index and (p.whole_frame or q.whole_frame))
    assert not_negatives([p for p in pairs if not p.whole_frame]) is None
    summary = trainer.fit(progress=False)
    assert summary["steps"] == 3 and all(np.isfinite(h["total"]) for h in trainer.history)


def test_pool_descriptor_rows_is_the_served_pooling_and_passes_gradients():
    from aircode_server.encoder.regions import pool_descriptors
    from aircode_server.training.train import pool_descriptor_rows

    rows = torch.nn.functional.normalize(torch.randn(7, 16, dtype=torch.float64), dim=-1).requires_grad_(True)
    groups = [1, 3, 1, 2]
    pooled = pool_descriptor_rows(rows, groups)
    want = pool_descriptors(rows.detach().float().numpy(), groups)
    assert pooled.shape == (4, 16) and np.allclose(pooled.detach().numpy(), want, atol=1e-6)
    assert torch.allclose(pooled[0], rows[0]) and torch.allclose(pooled[3], rows[5:7].sum(0) / rows[5:7].sum(0).norm())
    pooled[1].sum().backward()
    assert rows.grad[1:4].abs().sum() > 0 and rows.grad[[0, 4, 5, 6]].abs().sum() == 0
    assert pool_descriptor_rows(rows, None) is rows
    with pytest.raises(ValueError, match="do not partition"):
        pool_descriptor_rows(rows, [3, 3])


def test_frame_pooling_trains_whole_frames_with_their_served_descriptor(records, extractor, tmp_path, monkeypatch):
    """--frame-pooling: the loss sees each whole frame's pooled descriptor (frame_pooling_sets,
    normalised sum), objects their own; the card says so; off, every pair is one set per view."""
    from aircode_server.encoder.regions import (
        FRAME_POOLING_GRIDS,
        frame_pooling_sets,
        pool_descriptors,
    )
    from aircode_server.training import train as train_module

    torch.set_num_threads(1)
    view = {"max_keypoints_per_object": 32, "max_objects_per_image": 4, "whole_frame_probability": 1.0}
    trainer = Trainer(records[:2], extractor=extractor, conf=_conf(steps=2, view=view, frame_pooling=True),
                      cache_dir=tmp_path / "cache")
    seen = []
    real_loss = train_module.aircode_loss

    def spy(a, b, *args, **kwargs):
        seen.append((a.detach().clone(), b.detach().clone()))
        return real_loss(a, b, *args, **kwargs)

    monkeypatch.setattr(train_module, "aircode_loss", spy)
    sampled = []
    real_sample = trainer.sample_batch
    monkeypatch.setattr(trainer, "sample_batch", lambda: sampled.append(real_sample()) or sampled[-1])
    state = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.train_step()
    pairs, (got_a, got_b) = sampled[0], seen[0]
    assert any(p.whole_frame for p in pairs) and got_a.shape[0] == len(pairs)
    # The same maths by hand, from the step's starting weights in train mode (batch statistics).
    model = AirCode(TINY_MODEL)
    model.load_state_dict(state)
    model.train()
    for side, got in (("a", got_a), ("b", got_b)):
        parts, groups = [], []
        for p in pairs:
            pos, desc = getattr(p, f"positions_{side}"), getattr(p, f"descriptors_{side}")
            pieces = frame_pooling_sets(pos, desc, FRAME_POOLING_GRIDS) if p.whole_frame else [(pos, desc)]
            parts.extend(pieces)
            groups.append(len(pieces))
        assert max(groups) > 1  # some frame was split into its pooling boxes
        other = [(q.positions_b, q.descriptors_b) if side == "a" else (q.positions_a, q.descriptors_a) for q in pairs]
        other_parts = [x for q, o in zip(pairs, other)
                       for x in (frame_pooling_sets(*o, FRAME_POOLING_GRIDS) if q.whole_frame else [o])]
        both = parts + other_parts if side == "a" else other_parts + parts
        with torch.no_grad():
            out = model(AirCode.pad([(torch.from_numpy(x), torch.from_numpy(y)) for x, y in both]))["descriptor"].numpy()
        mine = out[: len(parts)] if side == "a" else out[len(other_parts):]
        assert np.allclose(pool_descriptors(mine, groups), got.numpy(), atol=1e-5)
    summary = trainer.fit(progress=False)
    assert all(np.isfinite(h["total"]) for h in trainer.history)
    packed = []
    real_pack = trainer._pack
    monkeypatch.setattr(trainer, "_pack", lambda ps: packed.append(real_pack(ps)) or packed[-1])
    trainer.recalibrate_batchnorm(1)  # the calibration batches are pooled as the steps are
    assert packed and all(groups is not None and max(groups) > 1 for _, groups in packed)
    assert "2x2 boxes of 0.7" in trainer.model_card(summary, exported="t")["frame_pooling"]
    plain = Trainer(records[:2], extractor=extractor, conf=_conf(steps=1, view=view), cache_dir=tmp_path / "cache")
    batch, groups = plain._pack(pairs)
    assert groups is None and batch["mask"].shape[0] == 2 * len(pairs)
    assert "frame_pooling" not in plain.model_card(summary, exported="t")
    assert conf_from_args(build_parser().parse_args(["--data", "x", "--frame-pooling"]))["frame_pooling"] is True
    assert conf_from_args(build_parser().parse_args(["--data", "x"]))["frame_pooling"] is False


def test_subsample_options_reach_the_view_conf_and_are_off_by_default():
    conf = conf_from_args(build_parser().parse_args(["--data", "x", "--subsample-probability", "0.3",
                                                     "--subsample-keypoints", "8", "40"]))
    assert conf["view"]["subsample_probability"] == 0.3 and conf["view"]["subsample_keypoints"] == [8, 40]
    plain = conf_from_args(build_parser().parse_args(["--data", "x"]))
    assert "subsample_probability" not in plain["view"] and "subsample_keypoints" not in plain["view"]


def test_occlusion_options_reach_the_view_conf_are_off_by_default_and_are_checked(capsys):
    conf = conf_from_args(build_parser().parse_args(["--data", "x", "--occlusion-probability", "0.5",
                                                     "--occlusion-size", "0.25", "0.6"]))
    assert conf["view"]["occlusion_probability"] == 0.5 and conf["view"]["occlusion_size"] == [0.25, 0.6]
    plain = conf_from_args(build_parser().parse_args(["--data", "x"]))
    assert "occlusion_probability" not in plain["view"] and "occlusion_size" not in plain["view"]
    for bad in (["--occlusion-probability", "1.5"], ["--occlusion-size", "0.6", "0.3"], ["--occlusion-size", "0", "0.5"]):
        with pytest.raises(SystemExit) as exc:
            train_main(["--data", "x", *bad])
        assert exc.value.code == 2
        assert "--occlusion-" in capsys.readouterr().err


def test_bent_views_train_and_the_card_says_how_they_were_bent(records, extractor, tmp_path):
    torch.set_num_threads(1)
    bend = {"probability": 1.0, "grid": [2, 4]}
    trainer = Trainer(records[:2], extractor=extractor, conf=_conf(steps=2, deformation=bend), cache_dir=tmp_path / "c")
    assert trainer.pool.deformation_conf == {"probability": 1.0, "grid": [2, 4], "amplitude": 0.07}
    summary = trainer.fit(progress=False)
    assert summary["steps"] == 2 and all(np.isfinite(h["total"]) for h in trainer.history)
    ready = [v for slots in trainer.pool._slots for v in slots if v is not None]
    assert ready and all(v.deformation is not None for v in ready)  # probability 1: every view bent
    assert trainer.model_card(summary, exported="t")["deformation"] == trainer.pool.deformation_conf
    plain = Trainer(records[:2], extractor=extractor, conf=_conf(steps=1), cache_dir=tmp_path / "c")
    assert plain.pool.deformation_conf is None and "deformation" not in plain.model_card(summary, exported="t")


def test_tilted_views_train_and_the_card_names_the_tilt(records, extractor, tmp_path):
    torch.set_num_threads(1)
    conf = conf_from_args(build_parser().parse_args(["--data", "x", "--max-tilt", "2"]))
    assert conf["homography"] == {"max_tilt": 2.0}
    assert conf_from_args(build_parser().parse_args(["--data", "x"]))["homography"] is None
    trainer = Trainer(records[:2], extractor=extractor, conf=_conf(steps=2, homography=conf["homography"]),
                      cache_dir=tmp_path / "c")
    summary = trainer.fit(progress=False)
    assert summary["steps"] == 2 and all(np.isfinite(h["total"]) for h in trainer.history)
    assert trainer.model_card(summary, exported="t")["homography"] == {"max_tilt": 2.0}
    plain = Trainer(records[:2], extractor=extractor, conf=_conf(steps=1), cache_dir=tmp_path / "c")
    assert "homography" not in plain.model_card(summary, exported="t")


def test_deform_options_reach_the_pool_and_are_off_by_default():
    conf = conf_from_args(build_parser().parse_args(["--data", "x", "--deform-probability", "0.5",
                                                     "--deform-grid", "2", "4", "--deform-amplitude", "0.1"]))
    assert conf["deformation"] == {"probability": 0.5, "grid": [2, 4], "amplitude": 0.1}
    assert conf_from_args(build_parser().parse_args(["--data", "x"]))["deformation"] is None


def test_frozen_modules_keep_their_weights_while_the_rest_trains(records, extractor, tmp_path):
    torch.set_num_threads(1)
    trainer = Trainer(records, extractor=extractor, conf=_conf(steps=3, frozen=["output", "position_encoder"]),
                      cache_dir=tmp_path / "cache")
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    optimised = {id(p) for group in trainer.optimizer.param_groups for p in group["params"]}
    for name, param in trainer.model.named_parameters():
        frozen = name.startswith(("output.", "position_encoder."))
        assert (id(param) in optimised) is not frozen and param.requires_grad is not frozen, name
    summary = trainer.fit(progress=False)
    after = trainer.model.state_dict()
    for name, value in before.items():
        if name.startswith(("output.", "position_encoder.")):
            assert torch.equal(after[name], value), name  # not even weight decay moves them
    assert not torch.equal(after["content_2.weight"], before["content_2.weight"])
    assert trainer.model_card(summary, exported="last")["frozen"] == ["output", "position_encoder"]
    assert "frozen" not in Trainer(records, extractor=extractor, conf=_conf(steps=1), cache_dir=tmp_path / "cache").model_card(
        summary, exported="last")  # earlier cards keep their bytes
    with pytest.raises(ValueError, match="unknown AirCode modules"):
        Trainer(records, extractor=extractor, conf=_conf(frozen=["whitening"]), cache_dir=tmp_path / "cache")
    conf = conf_from_args(build_parser().parse_args(["--data", "x", "--freeze", "output", "--negative-margin", "0.05"]))
    assert conf["frozen"] == ["output"] and conf["loss"] == {"negative_margin": 0.05}


def test_freeze_batchnorm_keeps_every_running_statistic_while_the_weights_train(records, extractor, tmp_path):
    torch.set_num_threads(1)
    trainer = Trainer(records, extractor=extractor, conf=_conf(steps=3, val_every=2, freeze_batchnorm=True),
                      val_records=records[:2], cache_dir=tmp_path / "cache")
    stats = ("running_mean", "running_var", "num_batches_tracked")
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    summary = trainer.fit(progress=False)  # validates at steps 2 and 3: no recalibration either
    after = trainer.model.state_dict()
    for name, value in before.items():
        if name.endswith(stats):
            assert torch.equal(after[name], value), name
    assert not torch.equal(after["position_encoder.0.weight"], before["position_encoder.0.weight"])
    assert trainer.model_card(summary, exported="last")["freeze_batchnorm"] is True
    # Without it the statistics move, and the card says nothing (earlier cards keep their bytes).
    plain = Trainer(records, extractor=extractor, conf=_conf(steps=1), cache_dir=tmp_path / "cache")
    plain_before = plain.model.state_dict()["position_encoder.1.running_mean"].clone()
    plain_summary = plain.fit(progress=False)
    assert not torch.equal(plain.model.state_dict()["position_encoder.1.running_mean"], plain_before)
    assert "freeze_batchnorm" not in plain.model_card(plain_summary, exported="last")
    assert conf_from_args(build_parser().parse_args(["--data", "x", "--freeze-batchnorm"]))["freeze_batchnorm"] is True
    assert conf_from_args(build_parser().parse_args(["--data", "x"]))["freeze_batchnorm"] is False


@pytest.mark.parametrize(
    "options, message",
    [
        (["--whole-frame-probability", "1.5"], "--whole-frame-probability"),
        (["--box-probability", "-0.1"], "--box-probability"),
        (["--random-region-width", "0.5", "0.2"], "--random-region-width"),
        (["--whole-frame-crop", "0", "1"], "--whole-frame-crop"),
        (["--whole-frame-max-keypoints", "0"], "--whole-frame-max-keypoints"),
        (["--lr-warmup", "-1"], "--lr-warmup"),
        (["--init-weights", "{tmp}/missing.pt"], "missing.pt is not a file"),
        (["--init-weights", "{tmp}/w.pt", "--resume", "--out", "{tmp}"], "--resume"),
        (["--average-from", "0", "--val-data", str(COCO128)], "--average-from must be"),
        (["--average-from", "10"], "it needs --val-data"),
        (["--negative-memory", "-1"], "--negative-memory"),
        (["--freeze", "whitening"], "--freeze whitening: not an AirCode module"),
        (["--negative-margin", "1.5"], "--negative-margin is a cosine similarity"),
        (["--box-context-shift", "2"], "--box-context-shift"),
        (["--box-context-shift-range", "0.8", "0.2"], "--box-context-shift-range"),
        (["--whole-frame-crop-both"], "--whole-frame-crop-both"),
        (["--whole-frame-crop-both", "--whole-frame-crop", "1", "1"], "give LOW < 1"),
        (["--whole-frame-unbent"], "--whole-frame-unbent"),
        (["--frame-pooling"], "give --whole-frame-probability P > 0"),
        (["--whole-frame-unbent", "--deform-probability", "0"], "give --deform-probability P > 0"),
        (["--subsample-probability", "1.2"], "--subsample-probability"),
        (["--subsample-keypoints", "4", "40"], "--subsample-keypoints needs 5 <= LOW <= HIGH"),
        (["--subsample-keypoints", "30", "10"], "--subsample-keypoints needs 5 <= LOW <= HIGH"),
        (["--deform-probability", "2"], "deformation probability"),
        (["--deform-grid", "5", "2"], "deformation grid"),
        (["--deform-amplitude", "-0.1"], "deformation amplitude"),
        (["--sequence-pairs", "{tmp}/nowhere"], "nowhere: no such folder"),
        (["--sequence-pairs", "{tmp}:0"], "stride must be >= 1"),
        (["--sequence-gaps", "3", "2"], "--sequence-gaps must satisfy"),
        (["--sequence-probability", "1.5"], "--sequence-probability"),
        (["--max-tilt", "0.5"], "--max-tilt: homography max_tilt must be a number >= 1"),
        (["--max-tilt", "nan"], "--max-tilt: homography max_tilt must be a number >= 1"),
        (["--class-batches", "1.5"], "--class-batches must lie in [0, 1]"),
    ],
)
def test_cli_refuses_options_it_cannot_use(options, message, tmp_path, capsys):
    (tmp_path / "w.pt").write_bytes(b"x")
    with pytest.raises(SystemExit) as exc:
        train_main(["--data", str(COCO128), *[o.format(tmp=tmp_path) for o in options]])
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_init_weights_fine_tunes_from_a_weights_file(records, extractor, tmp_path):
    from aircode_server.encoder.weights import save_weights

    torch.set_num_threads(1)
    source = AirCode({**TINY_MODEL, "descriptor_dim": 128})
    with torch.no_grad():
        for p in source.parameters():
            p.normal_(0.0, 0.05)
    path = tmp_path / "start.pt"
    stages = [{"steps": "0-100"}, {"steps": "0 (learned whitening)"}]
    weights_id = save_weights(path, source, keypoints="sift", trained=True,  # stored as float16
                              model_card={"exported": "a whitened mean", "training_stages": stages})
    stored, _ = load_weights(path)
    trainer = Trainer(records, extractor=extractor, conf=_conf(steps=2, lr_warmup=10), cache_dir=tmp_path / "cache")
    random_init = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.load_initial_weights(path)
    for name, value in stored.state_dict().items():
        torch.testing.assert_close(trainer.model.state_dict()[name], value)  # the file's weights, not the random init
    assert not torch.equal(trainer.model.state_dict()["output.weight"], random_init["output.weight"])
    assert trainer.model.training and trainer.step == 0
    assert trainer.initialized_from == {"path": str(path), "weights_id": weights_id, "trained": True,
                                        "exported": "a whitened mean", "training_stages": stages}  # its lineage
    # The warm-up raises lr linearly over the first steps of the new optimizer.
    assert trainer.learning_rate(0) == pytest.approx(1e-5)
    assert trainer.learning_rate(4) == pytest.approx(5e-5)
    assert trainer.learning_rate(9) == trainer.learning_rate(500) == pytest.approx(1e-4)
    summary = trainer.fit(progress=False)
    assert summary["steps"] == 2
    card = trainer.model_card(summary, exported="last")
    assert card["initialized_from"]["weights_id"] == weights_id and card["lr_warmup"] == 10
    trainer.out_dir = tmp_path / "run"
    resumed = Trainer(records, extractor=extractor, conf=_conf(steps=2), cache_dir=tmp_path / "cache")
    resumed.load_checkpoint(trainer.save_checkpoint(tmp_path / "run" / "checkpoint_last.pt"))
    assert resumed.initialized_from == trainer.initialized_from  # a resumed fine-tune still names its start
    # When validation prefers the start (step 0), the export is those trained weights, marked trained.
    trainer.best = {"step": 0, "selection": 1.0}
    trainer.best_state = {k: v.clone() for k, v in stored.state_dict().items()}
    trainer.export(tmp_path / "kept.pt", summary=summary)
    kept, kept_info = load_weights(tmp_path / "kept.pt")
    assert kept_info.trained and kept_info.id == weights_id  # the start's weights, byte for byte
    other = AirCode({**TINY_MODEL, "output_dim": 32, "descriptor_dim": 128})
    save_weights(tmp_path / "other.pt", other, keypoints="sift", trained=True)
    with pytest.raises(ValueError, match="model conf"):
        trainer.load_initial_weights(tmp_path / "other.pt")



def test_selection_is_the_mean_ap_over_masks_boxes_whole_frames_bent_objects_and_neighbour_boxes(
        records, extractor, tmp_path, monkeypatch):
    import aircode_server.training.validate as validate_module

    trainer = Trainer(records[:3], extractor=extractor, val_records=records, conf=_conf(steps=1), cache_dir=tmp_path / "c")
    assert trainer.val_pairs and trainer.val_box_pairs
    assert len(trainer.val_frame_pairs) == len(records) and all(p.whole_frame for p in trainer.val_frame_pairs)
    # The bent sets: the same objects (by mask, then by box), their warped views bent as well.
    assert [(p.image_index, p.object_index) for p in trainer.val_bent_pairs] == [(p.image_index, p.object_index) for p in trainer.val_pairs]
    assert [(p.image_index, p.object_index) for p in trainer.val_bent_box_pairs] == [
        (p.image_index, p.object_index) for p in trainer.val_box_pairs]
    assert all(np.array_equal(p.positions_a, q.positions_a) for p, q in zip(trainer.val_pairs, trainer.val_bent_pairs))
    assert any(len(p.positions_b) != len(q.positions_b) or not np.array_equal(p.positions_b, q.positions_b)
               for p, q in zip(trainer.val_pairs, trainer.val_bent_pairs))
    # The neighbour set: every box of the box set, then boxes beside them (their own objects, negatives
    # of the box they were moved from) that share key-points with it.
    boxes = [(p.image_index, p.object_index) for p in trainer.val_box_pairs]
    assert [(p.image_index, p.object_index) for p in trainer.val_neighbour_box_pairs if p.object_index >= 0] == boxes
    neighbours = [p for p in trainer.val_neighbour_box_pairs if p.object_index < 0]
    assert neighbours and all(p.object_index > WHOLE_FRAME_INDEX for p in neighbours)

    def shares_keypoints(neighbour):
        rows = {tuple(r) for r in neighbour.descriptors_a.round(5).tolist()}
        return any(rows & {tuple(r) for r in p.descriptors_a.round(5).tolist()}
                   for p in trainer.val_box_pairs if p.image_index == neighbour.image_index)

    assert any(shares_keypoints(n) for n in neighbours)
    by_set = {id(trainer.val_pairs): 0.9, id(trainer.val_box_pairs): 0.6, id(trainer.val_frame_pairs): 0.3,
              id(trainer.val_bent_pairs): 0.8, id(trainer.val_bent_box_pairs): 0.4, id(trainer.val_neighbour_box_pairs): 0.6}

    def fake_evaluate(model, pairs, batch_objects=64):
        return {"ap": by_set[id(pairs)], "threshold": 0.5, "recall_at_1": 1.0, "num_objects": len(pairs)}

    monkeypatch.setattr(validate_module, "evaluate_model", fake_evaluate)
    figures = trainer.score(trainer.model)
    assert figures["box_ap"] == 0.6 and figures["frame_ap"] == 0.3 and figures["frame_num_objects"] == len(records)
    assert figures["bent_ap"] == 0.8 and figures["bent_box_ap"] == 0.4 and figures["neighbour_box_ap"] == 0.6
    assert figures["selection"] == pytest.approx(0.6)
    only_objects = Trainer(records[:3], extractor=extractor, val_records=records, cache_dir=tmp_path / "c",
                           conf=_conf(steps=1, validation={"frame_regions": False, "bent_regions": False,
                                                           "neighbour_regions": False}))
    assert only_objects.val_frame_pairs == [] and only_objects.val_bent_pairs == only_objects.val_bent_box_pairs == []
    assert only_objects.val_neighbour_box_pairs == []
    assert only_objects.validation_signature() != trainer.validation_signature()  # frames change the validation set
    by_set = {id(only_objects.val_pairs): 0.9, id(only_objects.val_box_pairs): 0.6}
    assert only_objects.score(only_objects.model)["selection"] == pytest.approx(0.75)
    card = trainer.model_card(trainer.summary(), exported="last")
    assert card["num_val_frames"] == len(records) and "frame_ap" in card["validation_protocol"]
    assert card["num_val_bent"] == len(trainer.val_bent_pairs) and "bent_ap" in card["validation_protocol"]
    assert card["num_val_neighbours"] == len(trainer.val_neighbour_box_pairs) and "neighbour_box_ap" in card["validation_protocol"]


def test_validation_sets_read_shared_views_and_encode_as_the_eval_model_does(records, extractor):
    """The six sets built together (key-points and warped views computed once) are the sets
    built one by one, and encode_sets (the fused copy) gives the eval-mode forward's output."""
    together = build_validation_sets(records, extractor)
    alone = [build_validation_pairs(records, extractor), build_validation_pairs(records, extractor, boxes=True),
             build_validation_pairs(records, extractor, frames=True), build_validation_pairs(records, extractor, bent=True),
             build_validation_pairs(records, extractor, boxes=True, bent=True),
             build_validation_pairs(records, extractor, neighbours=True)]
    assert len(alone) == len(together._fields)
    for name, built, single in zip(together._fields, together, alone):
        assert len(built) == len(single) > 0, name
        for a, b in zip(built, single):
            for field in ("positions_a", "descriptors_a", "positions_b", "descriptors_b"):
                assert np.array_equal(getattr(a, field), getattr(b, field)), (name, field)
    torch.manual_seed(0)
    model = AirCode({**TINY_MODEL, "descriptor_dim": 128})
    model.train()
    sets = [(p.positions_a, p.descriptors_a) for p in together.masks]
    for key in ("descriptor", "output"):
        model.eval()
        with torch.no_grad():
            reference = model(AirCode.pad([(torch.from_numpy(p), torch.from_numpy(d)) for p, d in sets]))[key].numpy()
        model.train()
        got = encode_sets(model, sets, batch_objects=3, key=key)
        np.testing.assert_allclose(got, reference, atol=1e-5 * max(1.0, float(np.abs(reference).max())))
        assert model.training  # left as it was
        # A given inference copy is used as it is (evaluate_model builds one for both sides).
        assert np.array_equal(encode_sets(model.optimize_for_inference("fp32"), sets, batch_objects=3, key=key), got)


def test_negative_temperature_trains_and_the_card_records_it(records, extractor, tmp_path, capsys):
    torch.set_num_threads(1)
    trainer = Trainer(records[:2], extractor=extractor, conf=_conf(steps=2, loss={"negative_temperature": 0.05}),
                      cache_dir=tmp_path / "c")
    summary = trainer.fit(progress=False)
    assert summary["steps"] == 2 and all(np.isfinite(h["total"]) for h in trainer.history)
    assert trainer.model_card(summary, exported="last")["loss"]["negative_temperature"] == 0.05
    conf = conf_from_args(build_parser().parse_args(["--data", "x", "--negative-temperature", "0.03"]))
    assert conf["loss"] == {"negative_temperature": 0.03}
    assert conf_from_args(build_parser().parse_args(["--data", "x"]))["loss"] == {}
    with pytest.raises(SystemExit) as exc:
        train_main(["--data", "x", "--negative-temperature", "-0.1"])
    assert exc.value.code == 2
    assert "--negative-temperature" in capsys.readouterr().err


def test_camera_path_frames_train_as_whole_frame_pairs_of_their_own_place(records, extractor, tmp_path):
    """--sequence-pairs: each step, each camera path gives at most one pair of its real frames, cut as
    a whole frame is, under a negative index of its own (never a training image's, so the memory and
    the frame bookkeeping never take two frames of one place for negatives); the warped batches are
    those of the run without paths, the run resumes exactly, and the card names the paths."""
    from aircode_server.training.data import read_record_gray

    torch.set_num_threads(1)
    frames = camera_path(tmp_path / "path", 6, step=16, size=(400, 300))
    camera_path(tmp_path / "other", 3, step=16, size=(400, 300))
    conf = _conf(steps=3, sequence_pairs=[[str(tmp_path / "path"), 2], [str(tmp_path / "other"), 1]],
                 sequence_gaps=[1, 2], sequence_probability=1.0)
    trainer = Trainer(records, extractor=extractor, conf=conf, cache_dir=tmp_path / "cache")
    path, other = trainer.sequences
    assert [len(path.frames), path.pairs] == [3, [(0, 1), (0, 2), (1, 2)]]  # frames 0, 2, 4 of 6
    assert other.pairs == [(0, 1), (0, 2), (1, 2)]
    plain = Trainer(records, extractor=extractor, conf=_conf(steps=3), cache_dir=tmp_path / "cache")
    for _ in range(2):
        pairs, warped = trainer.sample_batch(), plain.sample_batch()
        real = [p for p in pairs if p.image_index < 0]
        assert sorted(p.image_index for p in real) == [-2, -1] and all(p.whole_frame for p in real)
        assert len(pairs) - 2 == len(warped)
        for p, q in zip(pairs, warped):  # the warped pairs are the plain run's
            assert (p.image_index, p.object_index) == (q.image_index, q.object_index)
            np.testing.assert_array_equal(p.descriptors_b, q.descriptors_b)
    # A pair is two frames as the service cuts a region-less frame: every key-point up to the cap.
    detected = extractor(read_record_gray(ImageRecord(path=frames[0], width=400, height=300)))
    positions, descriptors = trainer.sequences[0].frames[0]
    assert len(positions) == len(descriptors) == min(32, len(detected["keypoints"]))
    assert np.abs(positions).max() <= 1.0 + 1e-6
    cuts = [d.tobytes() for path in trainer.sequences for _, d in path.frames]
    assert all(p.descriptors_a.tobytes() in cuts and p.descriptors_b.tobytes() in cuts for p in real)
    run = tmp_path / "run"
    straight = Trainer(records, extractor=extractor, conf={**conf, "steps": 4}, cache_dir=tmp_path / "cache")
    straight.fit(progress=False)
    first = Trainer(records, extractor=extractor, conf={**conf, "steps": 2}, cache_dir=tmp_path / "cache", out_dir=run)
    first.fit(progress=False)
    resumed = Trainer(records, extractor=extractor, conf={**conf, "steps": 4}, cache_dir=tmp_path / "cache", out_dir=run)
    resumed.load_checkpoint(run / "checkpoint_last.pt")
    resumed.fit(progress=False)
    assert [h["objects"] for h in resumed.history] == [h["objects"] for h in straight.history]
    assert [h["total"] for h in resumed.history] == pytest.approx([h["total"] for h in straight.history], rel=1e-4)
    card = resumed.model_card(resumed.summary(), exported="last")
    assert card["sequence_pairs"] == [{"path": str(tmp_path / "path"), "stride": 2, "frames": 3, "pairs": 3},
                                      {"path": str(tmp_path / "other"), "stride": 1, "frames": 3, "pairs": 3}]
    assert "sequence_pairs" not in plain.model_card(plain.summary(), exported="last")


def test_cli_trains_on_camera_paths_and_names_a_path_that_gives_no_pair(tmp_path, caplog):
    camera_path(tmp_path / "path", 3, step=16, size=(400, 300))
    args = [*_one_step_fine_tune_args(tmp_path), "--model-conf", json.dumps(TINY_MODEL), "--cache-dir", str(tmp_path / "cache"),
            "--object-scales", "1", "--object-keypoint-conf", "{}"]
    assert train_main([*args, "--sequence-pairs", str(tmp_path / "path"), "--sequence-gaps", "1", "1",
                       "--export", str(tmp_path / "w.pt")]) == 0
    card = json.loads((tmp_path / "w.json").read_text())
    assert card["sequence_pairs"] == [{"path": str(tmp_path / "path"), "stride": 1, "frames": 3, "pairs": 2}]
    assert card["sequence_gaps"] == [1, 1] and card["sequence_probability"] == 0.5
    assert train_main([*args, "--sequence-pairs", f"{tmp_path / 'path'}:3"]) == 2  # one frame kept: no pair
    assert "camera path" in caplog.text and "gives no pair" in caplog.text


def test_cli_class_batches_train_and_name_data_without_a_category_to_draw(tmp_path, caplog):
    args = [*_one_step_fine_tune_args(tmp_path), "--model-conf", json.dumps(TINY_MODEL), "--cache-dir", str(tmp_path / "cache"),
            "--object-scales", "1", "--object-keypoint-conf", "{}", "--class-batches", "0.5"]
    # The tiny run's few images share no category with >= 4 images: named, exit 2, nothing trained.
    assert train_main(args) == 2
    assert "--class-batches: class_batches needs a category with at least 4" in caplog.text
