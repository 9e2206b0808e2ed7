"""The evaluation harness: object sets equal the server's, and a tiny end-to-end run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from aircode_server.encoder import AirCode, EncoderPipeline, save_weights
from aircode_server.evaluation.harness import (
    FeatureCache,
    ObjectSet,
    add_scales,
    aircode_encoder,
    meanpool_encoder,
    object_set,
    random_init_pipeline,
)
from aircode_server.evaluation.run import eval_main, model_card_threshold

SHARED = Path(__file__).resolve().parents[2] / "shared" / "datasets"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="shared datasets not present")
TUD_FRAME = SHARED / "mot_tud_pets" / "data" / "TUD-Campus" / "img1" / "000001.jpg"


@pytest.fixture(scope="module")
def untrained():
    torch.set_num_threads(1)
    return EncoderPipeline(allow_untrained=True)


@needs_shared
def test_object_sets_match_pipeline_encode(untrained, tmp_path):
    """Eval descriptors are the ones the server would store for the same region, at its object
    scales (each region's sets at the other scales from the key-point cache at each scale)."""
    from PIL import Image

    rgb = np.asarray(Image.open(TUD_FRAME).convert("RGB"))
    regions = [{"bbox": [399, 182, 520, 411]}, {"bbox": [282, 201, 374, 385]}]
    served = untrained.encode(rgb, regions)
    assert len(untrained.object_scales) == 4
    # Regions are cut from the key-points of a frame posted with regions (object_keypoint_conf), as run.py's object features.
    assert untrained.object_extractor is not untrained.extractor
    # Each keeps its object_max_keypoints strongest (128), as run.py cuts objects.
    cap = untrained.object_max_keypoints
    features = FeatureCache(untrained.object_extractor, tmp_path / "cache")
    sets = [add_scales(object_set(features(TUD_FRAME), r, max_keypoints=cap), r, lambda s: features(TUD_FRAME, s),
                       untrained.object_scales, max_keypoints=cap) for r in regions]
    assert all(len(c.scales) == 3 for c in sets) and max(len(c.positions) for c in sets) == cap
    ours = aircode_encoder(untrained)(sets)
    np.testing.assert_allclose(ours, np.stack([o.descriptor for o in served.objects]), atol=1e-5)
    # At scale 1 alone, one set per region, as before.
    one = EncoderPipeline(allow_untrained=True, object_scales=[1])
    plain = aircode_encoder(one)([object_set(features(TUD_FRAME), r, max_keypoints=cap) for r in regions])
    np.testing.assert_allclose(plain, np.stack([o.descriptor for o in one.encode(rgb, regions).objects]), atol=1e-5)
    # Second call reads the disk cache and gives identical key-points.
    again = FeatureCache(untrained.object_extractor, tmp_path / "cache")(TUD_FRAME)
    np.testing.assert_array_equal(again["keypoints"], features(TUD_FRAME)["keypoints"])


@needs_shared
@needs_shared
def test_overlapping_boxes_share_out_their_key_points_as_the_pipeline(untrained, tmp_path):
    """With the frame's other boxes (protocol.frame_box_neighbours) the eval cuts two overlapping
    boxes as the server does (box_ownership), at every object scale; without them as each alone."""
    from aircode_server.encoder.regions import box_neighbours, prepare_regions
    from aircode_server.evaluation.datasets import ObjectAnnotation
    from aircode_server.evaluation.protocol import frame_box_neighbours
    from PIL import Image

    rgb = np.asarray(Image.open(TUD_FRAME).convert("RGB"))
    regions = [{"bbox": [399, 182, 520, 411]}, {"bbox": [330, 190, 450, 400]}]
    assert untrained.box_ownership
    served = untrained.encode(rgb, regions)
    cap = untrained.object_max_keypoints
    features = FeatureCache(untrained.object_extractor, tmp_path / "cache")
    height, width = rgb.shape[:2]
    near = box_neighbours(prepare_regions(regions, height, width))
    objs = [ObjectAnnotation(TUD_FRAME, f"tud/{i}", tuple(float(v) for v in r["bbox"])) for i, r in enumerate(regions)]
    davis = ObjectAnnotation(TUD_FRAME, "davis/0", None, mask_path=TUD_FRAME)  # a mask annotation takes no part
    assert frame_box_neighbours([*objs, davis], height, width)[2] == []
    assert frame_box_neighbours(objs, height, width) == near == [[[330.0, 190.0, 450.0, 400.0]], [[399.0, 182.0, 520.0, 411.0]]]
    sets = [add_scales(object_set(features(TUD_FRAME), r, max_keypoints=cap, others=o), r,
                       lambda s: features(TUD_FRAME, s), untrained.object_scales, max_keypoints=cap, others=o)
            for r, o in zip(regions, near)]
    np.testing.assert_allclose(aircode_encoder(untrained)(sets), np.stack([o.descriptor for o in served.objects]), atol=1e-5)
    every = 10**6  # uncapped, to count what each box keeps
    owned = [object_set(features(TUD_FRAME), r, max_keypoints=every, others=o) for r, o in zip(regions, near)]
    alone = [object_set(features(TUD_FRAME), r, max_keypoints=every) for r in regions]
    assert all(len(a.positions) < len(b.positions) for a, b in zip(owned, alone))


def test_whole_frames_at_their_image_scales_match_the_pipeline(tmp_path):
    """A whole frame with its other image scales (ObjectSet.scales, from the key-point cache at
    each scale) gets the server's multi-scale descriptor; the baselines sum over the same scales."""
    from PIL import Image

    pipeline = EncoderPipeline(allow_untrained=True)
    assert len(pipeline.frame_scales) == 4
    rgb = np.asarray(Image.open(TUD_FRAME).convert("RGB"))
    features = FeatureCache(pipeline.extractor, tmp_path / "cache")
    frame = object_set(features(TUD_FRAME), None)
    for scale in pipeline.frame_scales[1:]:
        at = features(TUD_FRAME, scale)
        assert (at["width"], at["height"]) == (features(TUD_FRAME)["width"], features(TUD_FRAME)["height"])
        other = object_set(at, None)
        frame.scales.append((other.positions, other.descriptors))
    np.testing.assert_allclose(aircode_encoder(pipeline)([frame])[0], pipeline.encode(rgb).objects[0].descriptor, atol=1e-5)
    # Each scale has its own disk entry; a new cache reads the same key-points back.
    again = FeatureCache(pipeline.extractor, tmp_path / "cache")(TUD_FRAME, 0.5)
    np.testing.assert_array_equal(again["keypoints"], features(TUD_FRAME, 0.5)["keypoints"])
    assert len(list((tmp_path / "cache").rglob("*.npz"))) == 4

    def unit(v):
        return v / np.linalg.norm(v)

    rows = [unit(frame.descriptors.mean(0))] + [unit(d.mean(0)) for _, d in frame.scales]
    np.testing.assert_allclose(meanpool_encoder([frame])[0], unit(np.sum(rows, axis=0)), atol=1e-5)
    plain = ObjectSet(frame.positions, frame.descriptors, frame.bbox, True)
    np.testing.assert_allclose(meanpool_encoder([plain])[0], rows[0], atol=1e-6)


def test_whole_frames_at_tilted_scales_match_the_pipeline(tmp_path):
    """A tilt (sx, sy) among a frame's scales: the key-point cache holds it as its own entry, and the
    harness's whole frame gets the server's descriptor at those scales."""
    from PIL import Image

    pipeline = EncoderPipeline(allow_untrained=True, frame_scales=[1, (0.5, 1.0), [1.0, 0.6]])
    assert pipeline.frame_scales == (1.0, (0.5, 1.0), (1.0, 0.6))
    rgb = np.asarray(Image.open(TUD_FRAME).convert("RGB"))
    features = FeatureCache(pipeline.extractor, tmp_path / "cache")
    frame = object_set(features(TUD_FRAME), None)
    for scale in pipeline.frame_scales[1:]:
        other = object_set(features(TUD_FRAME, scale), None)
        frame.scales.append((other.positions, other.descriptors))
    assert not np.array_equal(frame.scales[0][0], frame.scales[1][0])  # each tilt its own key-points
    np.testing.assert_allclose(aircode_encoder(pipeline)([frame])[0], pipeline.encode(rgb).objects[0].descriptor, atol=1e-5)
    assert len(list((tmp_path / "cache").rglob("*.npz"))) == 3
    assert pipeline.frame_encoder_version.endswith("+frames:scales=1,0.5x1,1x0.6;pool=2x2@0.7,3x3@0.4")


def test_object_set_skips_like_the_server():
    feats = {"keypoints": np.array([[5.0, 5.0], [6.0, 6.0]], np.float32),
             "descriptors": np.ones((2, 128), np.float32) / np.sqrt(128),
             "scores": np.ones(2, np.float32), "width": 64, "height": 64}
    assert "key-points" in object_set(feats, {"bbox": [0, 0, 20, 20]})
    assert "outside" in object_set(feats, {"bbox": [100, 100, 120, 120]})


def test_object_set_caps_to_strongest():
    rng = np.random.default_rng(0)
    n = 40
    feats = {"keypoints": rng.uniform(0, 50, (n, 2)).astype(np.float32),
             "descriptors": rng.random((n, 128)).astype(np.float32),
             "scores": np.arange(n, 0, -1).astype(np.float32), "width": 50, "height": 50}
    cut = object_set(feats, None, max_keypoints=10)
    np.testing.assert_array_equal(cut.descriptors, feats["descriptors"][:10])


def test_random_init_clone_is_seeded_and_untrained(untrained):
    clone = random_init_pipeline(untrained, seed=0)
    assert clone.trained is False and clone.extractor is untrained.extractor
    # Seeded: the same seed gives the same model, whatever weights the pipeline loaded.
    assert clone.weights_id == random_init_pipeline(untrained, seed=0).weights_id
    assert clone.weights_id.endswith("-untrained")
    if not untrained.trained:  # no shipped weights: seed 0 is the pipeline's own untrained seed
        assert clone.weights_id == untrained.weights_id
    other = random_init_pipeline(untrained, seed=1)
    assert other.weights_id != untrained.weights_id


def test_model_card_threshold_lookup():
    assert model_card_threshold({"threshold": 0.7}) == 0.7
    assert model_card_threshold({"validation": {"operating_threshold": 0.65}}) == 0.65
    assert model_card_threshold({"lr": 1e-4, "steps": 10}) is None
    assert model_card_threshold(None) is None


def test_card_threshold_holds_only_at_the_cap_the_card_validated():
    """The card's thresholds were chosen on objects cut at its training view's cap: an eval cutting
    objects otherwise gets none of them (and calibrates), as the service then holds none validated."""
    from aircode_server.evaluation.run import card_threshold_at

    card = {"threshold": 0.12, "view": {"max_keypoints_per_object": 128},
            "object_scales": {"thresholds": {"1,0.5": 0.19, "1,0.5;contrast_threshold:0.02": 0.17}}}
    assert card_threshold_at(card, (1.0, 0.5)) == card_threshold_at(card, (1.0, 0.5), None, 128) == 0.19
    assert card_threshold_at(card, (1.0, 0.5), {"contrast_threshold": 0.02}, 128) == 0.17
    assert card_threshold_at(card, (1.0,), {}, 128) == 0.12 and card_threshold_at(card, (1.0, 0.7), {}, 128) == 0.12
    assert card_threshold_at(card, (1.0, 0.5), None, 512) is None and card_threshold_at(card, (1.0,), {}, 512) is None
    # A card that does not say its cap (whitened from one that does: its own view is looked up).
    assert card_threshold_at({"threshold": 0.12}, (1.0,), {}, 512) == 0.12
    whitened = {"threshold": 0.13, "whitened_from": {"model_card": {"view": {"max_keypoints_per_object": 256}}}}
    assert card_threshold_at(whitened, (1.0,), {}, 256) == 0.13 and card_threshold_at(whitened, (1.0,), {}, 128) is None


@needs_shared
def test_end_to_end_tiny_run(tmp_path):
    torch.manual_seed(0)
    weights = tmp_path / "w.pt"
    save_weights(weights, AirCode(descriptor_dim=128).eval(), keypoints="sift",
                 model_card={"threshold": 0.5}, trained=True)
    out = tmp_path / "out"
    argv = [
        "--weights", str(weights), "--datasets", "mot,phototourism", "--data-root", str(SHARED),
        "--gaps", "1,3", "--max-frames", "5", "--out", str(out), "--methods", "aircode,meanpool,vlad",
        "--vlad-max-images", "3", "--vlad-words", "8", "--calibrate-max-images", "2",
        "--cache-dir", str(tmp_path / "cache"), "--no-progress", "--threads", "1", "--reloc-grid", "2",
    ]
    assert eval_main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["config"]["frame_scales"] == [1.0, 0.71, 0.5, 0.35]
    assert results["relocalization"]["phototourism"]["frame_scales"] == [1.0, 0.71, 0.5, 0.35]
    assert results["config"]["object_scales"] == results["matching"]["mot"]["object_scales"] == [1.0, 0.71, 0.5, 0.35]
    assert results["config"]["box_ownership"] is True  # MOT's boxes of a frame share out their overlaps, as served
    assert (out / "pr_curves.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "ap_by_gap.png").read_bytes()[:4] == b"\x89PNG"
    md = (out / "results.md").read_text()
    assert "## mot: object matching" in md and "VLAD" in md
    thresholds = results["config"]["thresholds"]
    assert thresholds["aircode"] == {"threshold": 0.5, "source": "weights model card"}
    assert "validation" in thresholds["vlad"]["source"]  # calibrated, not on the eval sets
    mot = results["matching"]["mot"]
    assert set(mot["gaps"]) == {"1", "3"}
    g1 = mot["gaps"]["1"]
    # 5-frame windows in two sequences: 4 frame pairs each at d=1.
    assert g1["num_frame_pairs"] == 8 and 0 < g1["num_positives"] < g1["num_pairs"]
    for m in ("aircode", "meanpool", "vlad"):
        r = g1["methods"][m]
        assert 0.0 <= r["ap"] <= 1.0 and "at_threshold" in r
    # PETS walks people side by side: some negative pairs' boxes overlap, reported apart.
    overlap = g1["overlapping_negatives"]
    assert overlap["iou"] == 0.2 and 0 < overlap["num_pairs"] <= g1["num_pairs"] - g1["num_positives"]
    assert all(0.0 <= overlap["ap_without"][m] <= 1.0 for m in ("aircode", "meanpool", "vlad"))
    assert "boxes overlap (IoU > 0.2" in md
    photo = results["relocalization"]["phototourism"]
    assert photo["num_queries"] == 13
    assert set(photo["methods"]["meanpool"]) >= {"recall@1", "recall@5"}
    grid = results["relocalization"]["phototourism grid 2x2"]  # the diagnostic beside the whole-frame protocol
    assert grid["num_queries"] == 13 and grid["grid"]["boxes_per_side"] == 2
    assert 13 < grid["grid"]["regions_encoded"] <= 13 * 5 and "phototourism grid 2x2 R@1" in md
    assert grid["object_scales"] == [1.0, 0.71, 0.5, 0.35]  # its boxes are regions, described as the service does
    # The statistics: AP intervals from the frame-pair bootstrap, recall intervals and sign tests.
    boot = g1["bootstrap"]
    assert boot["unit"] == "frame pair" and boot["num_blocks"] == 8 and boot["resamples"] == 1000
    for m in ("aircode", "meanpool", "vlad"):
        lo, hi = boot["ap_ci"][m]
        assert 0.0 <= lo <= hi <= 1.0
    assert set(boot["vs_reference"]) == {"meanpool", "vlad"}
    stats = photo["statistics"]
    assert stats["reference"] == "aircode" and set(stats["paired"]) == {"meanpool", "vlad"}
    for m in ("aircode", "meanpool", "vlad"):
        r = photo["methods"][m]
        assert r["hits@1"] == round(13 * r["recall@1"]) and r["ci@1"][0] <= r["recall@1"] <= r["ci@1"][1]
    t = stats["paired"]["vlad"]["1"]
    assert t["only_reference"] + t["only_other"] + t["both"] + t["neither"] == 13
    assert "paired bootstrap resamples of the frame pairs" in md and "exact two-sided sign test" in md
    assert f"({photo['methods']['vlad']['hits@1']}/13)" in md
    # mAP over the queries, with its paired bootstrap over the same queries.
    maps = stats["mAP"]
    assert maps["unit"] == "query" and maps["num_queries"] == len(photo["methods"]["vlad"]["aps"]) == 13
    for m in ("aircode", "meanpool", "vlad"):
        r = photo["methods"][m]
        assert r["mAP"] == pytest.approx(np.mean(r["aps"])) and maps["ci"][m][0] <= r["mAP"] <= maps["ci"][m][1]
    vs = maps["vs_reference"]["vlad"]
    assert vs["diff"] == pytest.approx(photo["methods"]["aircode"]["mAP"] - photo["methods"]["vlad"]["mAP"])
    assert "phototourism mAP" in md and "paired bootstrap resamples of the queries" in md
    assert any("subsampled" in n for n in results["notes"])
    # The match picture's pair: at the largest gap, the frame pair with the most objects on both sides,
    # every method's similarities between its two frames' objects as the gap's rows scored them.
    ex = mot["example"]
    first, second = ex["frames"]
    assert ex["gap"] == 3 and second["frame"] == first["frame"] + 3 and Path(first["image"]).is_file()
    for m in ("aircode", "meanpool", "vlad"):
        sims = np.asarray(ex["scores"][m])
        assert sims.shape == (len(first["objects"]), len(second["objects"])) and np.all(np.abs(sims) <= 1.0001)
    assert (out / "matches_mot.jpg").read_bytes()[:3] == b"\xff\xd8\xff"
    # The relocalization picture's first-ranked images: each method's top 1 per query, right iff it counts at R@1.
    for m in ("aircode", "meanpool", "vlad"):
        top = photo["methods"][m]["top1"]
        assert len(top) == 13 and sum(t["correct"] for t in top) == photo["methods"][m]["hits@1"]
    assert len(photo["images"]["queries"]) == 13 and "images" not in grid
    assert (out / "relocalization_phototourism.jpg").read_bytes()[:3] == b"\xff\xd8\xff"
    assert not (out / "relocalization_phototourism_grid_2x2.jpg").exists()  # no single first-ranked image there


@needs_shared
def test_overlapping_negatives_are_counted_within_one_video_only(tmp_path):
    # DAVIS pairs objects of different videos as negatives: their boxes share no scene, so
    # none of them counts as overlapping, however their boxes lie in the frame.
    out = tmp_path / "out"
    argv = ["--datasets", "davis", "--data-root", str(SHARED), "--gaps", "1", "--max-frames", "3", "--out", str(out),
            "--methods", "meanpool", "--calibrate", "none", "--cache-dir", str(tmp_path / "cache"), "--no-progress",
            "--threads", "1"]
    assert eval_main(argv) == 0
    g1 = json.loads((out / "results.json").read_text())["matching"]["davis"]["gaps"]["1"]
    assert g1["num_pairs"] > g1["num_positives"] > 0
    assert g1["overlapping_negatives"]["num_pairs"] == 0
    assert g1["overlapping_negatives"]["ap_without"]["meanpool"] == g1["methods"]["meanpool"]["ap"]
    assert "boxes overlap" not in (out / "results.md").read_text()


@needs_shared
def test_compare_weights_scores_another_file_in_the_same_run(tmp_path):
    """--compare-weights NAME=PATH: one more AirCode row (e.g. an ablation) on the same sets,
    with its own card's threshold; a copy of the main file scores exactly like it."""
    torch.manual_seed(0)
    main, other = tmp_path / "main.pt", tmp_path / "other.pt"
    model = AirCode(descriptor_dim=128).eval()
    save_weights(main, model, keypoints="sift", model_card={"threshold": 0.5}, trained=True)
    save_weights(other, model, keypoints="sift", model_card={"threshold": 0.25, "note": "same weights"}, trained=True)
    out = tmp_path / "out"
    argv = [
        "--weights", str(main), "--compare-weights", f"copy={other}", "--datasets", "mot", "--data-root", str(SHARED),
        "--gaps", "1", "--max-frames", "4", "--out", str(out), "--methods", "aircode,meanpool",
        "--calibrate", "none", "--cache-dir", str(tmp_path / "cache"), "--no-progress", "--threads", "1",
    ]
    assert eval_main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    g1 = results["matching"]["mot"]["gaps"]["1"]["methods"]
    assert list(g1) == ["aircode", "aircode:copy", "meanpool"]
    assert g1["aircode:copy"]["ap"] == g1["aircode"]["ap"]
    assert results["config"]["thresholds"]["aircode:copy"] == {"threshold": 0.25, "source": "weights model card"}
    assert results["config"]["compare_weights"]["copy"]["model_card"]["note"] == "same weights"
    assert "AirCode (copy)" in (out / "results.md").read_text()


@needs_shared
def test_precision_option_scores_with_the_servers_arithmetic(tmp_path):
    """--precision bf16 runs AirCode as the server does on a bf16 CPU and says so in the
    results; the default stays fp32."""
    torch.manual_seed(0)
    weights = tmp_path / "w.pt"
    save_weights(weights, AirCode(descriptor_dim=128).eval(), keypoints="sift", model_card={"threshold": 0.5}, trained=True)
    aps = {}
    for precision in (None, "bf16"):
        out = tmp_path / f"out-{precision}"
        argv = [
            "--weights", str(weights), "--datasets", "mot", "--data-root", str(SHARED), "--gaps", "1",
            "--max-frames", "4", "--out", str(out), "--methods", "aircode", "--calibrate", "none",
            "--cache-dir", str(tmp_path / "cache"), "--no-progress", "--threads", "1",
        ] + ([] if precision is None else ["--precision", precision])
        assert eval_main(argv) == 0
        results = json.loads((out / "results.json").read_text())
        shown = precision or "fp32"
        assert results["config"]["aircode_precision"] == shown
        assert f"AirCode arithmetic: {shown}" in (out / "results.md").read_text()
        aps[shown] = results["matching"]["mot"]["gaps"]["1"]["methods"]["aircode"]["ap"]
    assert 0.0 <= aps["bf16"] <= 1.0 and 0.0 <= aps["fp32"] <= 1.0


@pytest.mark.parametrize("spec, message", [
    ("nameonly", "NAME=PATH"), ("bad name=x.pt", "letters"), ("a=/no/such/file.pt", "no file"),
])
def test_compare_weights_refusals(tmp_path, capsys, spec, message):
    argv = ["--compare-weights", spec, "--datasets", "mot", "--data-root", str(tmp_path), "--out", str(tmp_path / "o")]
    assert eval_main(argv) == 2
    assert message in capsys.readouterr().err


def test_compare_weights_name_given_twice(tmp_path, capsys):
    w = tmp_path / "w.pt"
    w.write_bytes(b"x")
    argv = ["--compare-weights", f"a={w}", "--compare-weights", f"a={w}", "--out", str(tmp_path / "o")]
    assert eval_main(argv) == 2
    assert "twice" in capsys.readouterr().err


@needs_shared
def test_vlad_training_on_eval_images_is_refused(tmp_path, capsys):
    argv = [
        "--datasets", "mot", "--data-root", str(SHARED), "--methods", "vlad", "--out", str(tmp_path / "o"),
        "--vlad-train", str(SHARED / "mot_tud_pets" / "data" / "TUD-Campus" / "img1"),
        "--no-progress", "--no-cache", "--calibrate", "none",
    ]
    assert eval_main(argv) == 2
    assert "shares" in capsys.readouterr().err


def test_grid_boxes_tile_the_image():
    from aircode_server.evaluation.protocol import grid_boxes

    boxes = grid_boxes(100, 50, 3, 0.4)
    assert len(boxes) == 9
    assert np.allclose(boxes[0]["bbox"], [0, 0, 40, 20]) and np.allclose(boxes[4]["bbox"], [30, 15, 70, 35])
    assert np.allclose(boxes[8]["bbox"], [60, 30, 100, 50])
    assert grid_boxes(100, 50, 0, 0.4) == []
    assert np.allclose(grid_boxes(100, 50, 1, 0.5)[0]["bbox"], [25, 12.5, 75, 37.5])
    with pytest.raises(ValueError, match="size"):
        grid_boxes(100, 50, 2, 1.5)


def test_region_scores_rank_images_by_the_services_relocalization_rule():
    from aircode_server.evaluation.protocol import _region_scores

    # Images 0 and 1 are queries, 2 and 3 the database; one-hot region descriptors.
    e = np.eye(4, dtype=np.float32)
    enc = np.stack([e[0], e[1], e[2], e[0], e[1], e[3], e[2]])
    image_of = np.array([0, 0, 1, 2, 2, 3, 3])
    scores = _region_scores(enc, image_of, np.array([0, 1]), np.array([2, 3]), None)
    # query 0 (regions e0, e1): image 2 explains both (1 + 1), image 3 neither (0 + 0)
    # query 1 (region e2): image 2 scores 0, image 3 scores 1
    assert np.allclose(scores, [[2.0, 0.0], [0.0, 1.0]])
    # Leave-one-out exclusion: an excluded database image is never scored above a real score.
    excluded = _region_scores(enc, image_of, np.array([0, 1]), np.array([2, 3]), np.array([[True, False], [False, False]]))
    assert excluded[0, 0] < -1 and np.allclose(excluded[0, 1], 0.0) and np.allclose(excluded[1], [0.0, 1.0])


@needs_shared
def test_sequence_retrieval_never_ranks_ignored_frames(tmp_path):
    from aircode_server.evaluation.datasets import load_sequence
    from aircode_server.evaluation.harness import Method
    from aircode_server.evaluation.protocol import evaluate_retrieval

    distractors = sorted((SHARED / "coco128" / "images" / "val2017").glob("*.jpg"))[:2]
    ds = load_sequence(SHARED / "superglue_assets" / "assets" / "freiburg_sequence", distractors, max_gap=1, max_frames=4)
    assert len(ds.database) == 6 and len(ds.queries) == 4
    # One row per image (frames 0-3, then the two distractors): frame 2 repeats frame 0 exactly, so it
    # would outrank frame 0's positive (frame 1) were it ranked; it is 2 frames from 0, ignored.
    e = np.eye(6, dtype=np.float32)
    rows = np.stack([e[0], e[0] * 0.6 + e[1] * 0.8, e[0], e[3], e[4], e[5]])
    seen = []

    def encode(sets):
        seen.append(len(sets))
        return rows[: len(sets)]

    features = FeatureCache(EncoderPipeline(allow_untrained=True).extractor, tmp_path / "cache")
    res = evaluate_retrieval(ds, [Method("hand", encode)], features, progress=False)
    r = res["methods"]["hand"]
    assert seen == [6] and res["num_queries"] == 4
    # Query 0: its positive frame 1 (0.6) first; frames 2 and 3 ignored, the distractors 0 -> rank 1, AP 1
    # (were frame 2 ranked, its 1.0 would come first: rank 2). Query 1: positives 0 and 2 (0.6), frame 3
    # ignored -> AP 1. Query 2: positives 1 (0.6) and 3 (0, tied with both distractors) -> AP (1 + 2/4) / 2.
    # Query 3: positive 2 (0) tied with both distractors -> rank 3, AP 1/3.
    assert r["ranks"] == [1, 1, 1, 3]
    assert r["mAP"] == pytest.approx((1 + 1 + 0.75 + 1 / 3) / 4) and r["recall@1"] == 0.75
    # The score matrix it hands back scores other labels of the same images as a run on them does.
    from aircode_server.evaluation.protocol import retrieval_masks, retrieval_metrics

    matrices = {}
    evaluate_retrieval(ds, [Method("hand", encode)], features, progress=False, scores_out=matrices)
    wider = load_sequence(SHARED / "superglue_assets" / "assets" / "freiburg_sequence", distractors, min_gap=2,
                          max_gap=3, max_frames=4)
    positives, exclude = retrieval_masks(wider)
    again = retrieval_metrics(matrices["hand"], positives, (1, 5), exclude)
    direct = evaluate_retrieval(wider, [Method("hand", encode)], features, progress=False)["methods"]["hand"]
    assert again == {k: direct[k] for k in again} and again["ranks"] != r["ranks"]  # (direct adds intervals)
    assert len(ds.ignore[0]) == 2  # frames 2 and 3


def test_bad_arguments_exit_2(tmp_path, capsys):
    assert eval_main(["--reloc-grid", "-1", "--out", str(tmp_path)]) == 2
    assert "--reloc-grid" in capsys.readouterr().err
    assert eval_main(["--frame-scales", "0.5", "1", "--out", str(tmp_path)]) == 2
    assert "--frame-scales: frame scales [0.5, 1.0]: the first must be 1" in capsys.readouterr().err
    assert eval_main(["--frame-scales", "1", "0.5x1.5", "--out", str(tmp_path)]) == 2
    assert "tilts [sx, sy] in (0, 1]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        eval_main(["--frame-scales", "1", "0.5xhalf", "--out", str(tmp_path)])
    assert "not a scale or a tilt SXxSY: '0.5xhalf'" in capsys.readouterr().err
    assert eval_main(["--keypoint-conf", '{"nms": 3}', "--out", str(tmp_path)]) == 2
    assert "--keypoint-conf: unknown sift conf keys ['nms']" in capsys.readouterr().err
    assert eval_main(["--bootstrap", "-1", "--out", str(tmp_path)]) == 2
    assert "--bootstrap must be >= 0" in capsys.readouterr().err
    assert eval_main(["--gaps", "0,1", "--out", str(tmp_path)]) == 2
    assert "--gaps" in capsys.readouterr().err
    assert eval_main(["--methods", "netvlad", "--datasets", str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "netvlad" in capsys.readouterr().err
