"""Smoke run of bench/encoder.py (the full benchmark is not run in CI)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
IMAGES = ROOT.parent / "shared" / "datasets" / "coco128" / "images" / "val2017"  # ../shared beside the checkout


def run_quick(script: str, *extra: str) -> dict:
    """``bench/<script> --quick --json --threads 1 [extra]`` -> its JSON; skipped without the dataset images."""
    if not any(IMAGES.glob("*.jpg")):
        pytest.skip(f"no dataset images in {IMAGES}")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / script), "--quick", "--json", "--threads", "1", *extra],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout)


def test_bench_encoder_quick_json():
    result = run_quick("encoder.py")
    assert set(result) >= {"machine", "weights", "config", "encoder", "keypoints", "targets"}
    assert set(result["machine"]) >= {"cpu", "cores", "torch", "threads"}
    assert result["machine"]["threads"] == 1 and result["config"]["quick"] is True
    variants = {row["variant"] for row in result["encoder"]}
    # The shipped file pools with a centre weight: the same copy without it runs beside, what it costs.
    assert variants == {"baseline", "fp32", "bf16", "int8", "fp32 plain pool"}
    # One frame of equal-size objects and one of mixed sizes (the ragged attention path).
    assert [row["keypoints"] for row in result["encoder"]] == [16] * 5 + ["mixed 8-16"] * 5
    for row in result["encoder"]:
        assert row["objects"] == 2 and row["reps"] == 2
        for key in ("one_by_one_ms_per_object", "batched_ms_per_object", "batched_ms_per_frame", "batch_speedup", "batched_cpu_ms_per_object"):
            assert row[key] > 0, (row["variant"], key)
        # The benchmark's own accuracy column must show the fused fp32 path is the same model.
        if row["variant"] in ("baseline", "fp32"):
            assert row["cosine_min"] > 0.99999
        assert 0.9 < row["cosine_min"] <= 1.0 + 1e-5
    assert set(result["keypoints"]) == {"sift", "superpoint (random weights)"}
    for timing in result["keypoints"].values():
        assert timing["ms_per_frame"] > 0 and timing["keypoints_per_frame"] > 0


def test_bench_frame_pooling_quick_json():
    result = run_quick("frame_pooling.py")
    assert set(result["machine"]) >= {"cpu", "cores", "torch", "threads"} and result["config"]["quick"] is True
    (row,) = result["rows"]
    assert row["precision"] == "fp32" and row["keypoints_per_frame_set"] == 512 and row["sets_per_pooled_frame"] > 1
    assert row["single_ms_per_frame"] > 0 and row["pooled_ms_per_frame"] > 0 and row["pooled_vs_single"] > 1
    # At the service's image scales: more sets still, and SIFT on the resized frames.
    assert result["config"]["frame_scales"] == [1.0, 0.71, 0.5, 0.35]
    assert row["scaled_ms_per_frame"] > 0 and row["scaled_vs_pooled"] > 1 and row["scale_keypoints_ms_per_frame"] > 0


def test_bench_frame_pooling_times_whole_frame_posts_per_scale_set_with_tilts():
    result = run_quick("frame_pooling.py", "--frame-scales", "1", "1+0.5x1+1x0.5")
    assert [r["frame_scales"] for r in result["rows"]] == [[1.0], [1.0, [0.5, 1.0], [1.0, 0.5]]]
    first, tilted = result["rows"]
    assert first["vs_first"] == 1.0 and first["ms_per_frame"] > 0
    assert tilted["ms_per_frame"] > 0 and tilted["vs_first"] > 1  # two more SIFT passes and sets to encode


def test_bench_object_scales_quick_json():
    result = run_quick("object_scales.py")
    assert result["object_scales"] == [1.0, 0.71, 0.5, 0.35] and result["frames"] == 2 and result["regions_per_frame"] >= 1
    assert 0 < result["ms_per_frame"]["scale 1"] and 0 < result["ms_per_frame"]["object scales"]
    assert result["ratio"] > 0 and result["sift_ms"] > 0 and result["sift_other_scales_ms"] > 0
    # As the service describes objects now: under the objects' key-point conf too.
    assert result["object_keypoint_conf"] == {"contrast_threshold": 0.02, "max_keypoints": -1}
    assert result["ms_per_frame"]["stage 34"] > 0 and result["conf_vs_object_scales"] > 0 and result["object_sift_ms"] > 0
    # ... and each object cut at its 128 strongest key-points (stage 35).
    assert result["object_max_keypoints"] == 128 and result["ms_per_frame"]["served"] > 0 and result["served_vs_stage_34"] > 0


def test_bench_keypoint_conf_validation_quick_json():
    """Each SIFT conf is scored on the extractor's own conf's objects; a conf that cannot describe them all is refused."""
    result = run_quick("keypoint_conf_validation.py")  # the candidate: the served objects' conf
    own, weaker = result["rows"]
    assert weaker["conf"] == '{"contrast_threshold": 0.02, "max_keypoints": -1}'
    assert result["images"] == 3 and own["conf"] == "own" and own["gain"] == 0.0
    assert 0.0 <= weaker["ap"]["mask"] <= 1.0 and weaker["gain"] == pytest.approx(weaker["ap"]["mask"] - own["ap"]["mask"])
    assert weaker["coverage"]["mask"] >= own["coverage"]["mask"] == result["objects"]["mask"] > 2
    assert result["max_keypoints_per_object"] == 128  # the weights' training view's cap, as the trainer validates
    capped = run_quick("keypoint_conf_validation.py", "--max-keypoints-per-object", "6")
    assert capped["max_keypoints_per_object"] == 6 and capped["objects"] == result["objects"]
    assert capped["rows"][0]["ap"]["mask"] != own["ap"]["mask"]  # 6 of an object's key-points describe it otherwise
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "keypoint_conf_validation.py"), "--quick", "--threads", "1",
                           "--confs", '{"max_keypoints": 20}'], capture_output=True, text=True, timeout=300, cwd=ROOT, check=False)
    assert proc.returncode != 0 and "cannot describe" in proc.stderr
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "keypoint_conf_validation.py"), "--quick",
                           "--confs", '{"contrast": 1}'], capture_output=True, text=True, timeout=300, cwd=ROOT, check=False)
    assert proc.returncode == 2 and "unknown sift conf keys" in proc.stderr


def test_bench_object_scales_validation_quick_json():
    result = run_quick("object_scales_validation.py")
    assert result["images"] == 3 and result["seeds"] == [1234]
    one, two = result["rows"]
    assert one["object_scales"] == [1.0] and two["object_scales"] == [1.0, 0.71] and one["gain"] == 0.0
    assert 0.0 <= two["ap"]["mask"] <= 1.0 and two["gain"] == pytest.approx(two["ap"]["mask"] - one["ap"]["mask"])
    assert set(two["threshold"]) == {"mask"} and result["objects"]["mask"] > 2


def test_bench_sequence_validation_quick_json():
    result = run_quick("sequence_validation.py")
    assert result["frames"] == 6 and result["distractors"] == 4 and "cores" in result["machine"]
    assert {r["method"] for r in result["rows"]} == {"aircode", "meanpool", "vlad"}
    for r in result["rows"]:
        assert r["gaps"] == [1, 2] and r["frame_scales"] == [1.0] and r["queries"] == 6
        assert 0.0 < r["mAP"] <= 1.0 and 0.0 <= r["recall@1"] <= r["recall@5"] <= 1.0
        assert len(r["query_aps"]) == 6 and np.mean(list(r["query_aps"].values())) == pytest.approx(r["mAP"])
    # Paired intervals against the band's first row (aircode), for every other method.
    first, *others = result["rows"]
    assert "vs_first" not in first and first["method"] == "aircode"
    for r in others:
        vs = r["vs_first"]
        assert vs["method"] == "aircode" and vs["gain"] == pytest.approx(r["mAP"] - first["mAP"]) and vs["block"] == 3
        assert vs["ci"][0] <= vs["gain"] <= vs["ci"][1] and 0.0 <= vs["share_ahead"] <= 1.0


def test_bench_sequence_validation_strides_and_prints_each_querys_ap():
    """--stride keeps every N-th frame (the JSON says which); --per-query prints each query's AP per
    method for the queries some method misses, under the summary table."""
    result = run_quick("sequence_validation.py", "--methods", "aircode,meanpool", "--stride", "2")
    assert result["stride"] == 2 and result["frames"] == 6
    names = list(result["rows"][0]["query_aps"])
    plain = run_quick("sequence_validation.py", "--methods", "aircode,meanpool")
    every = list(plain["rows"][0]["query_aps"])
    assert names[:3] == [n for n in every if n in names][:3] and names[1] not in every[:2]  # frames 0, 2, 4, ...
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "sequence_validation.py"), "--quick", "--threads", "1",
                           "--methods", "aircode,meanpool", "--per-query", "--bootstrap", "0"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "per-query AP, 1-2" in proc.stdout
    missed = {q for r in plain["rows"] for q, ap in r["query_aps"].items() if ap < 1.0}
    assert all(q in proc.stdout for q in missed)
    bad = subprocess.run([sys.executable, str(ROOT / "bench" / "sequence_validation.py"), "--stride", "0"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)
    assert bad.returncode != 0 and "stride" in bad.stderr


def test_bench_sequence_validation_scores_key_point_confs_side_by_side():
    """--keypoint-confs: each SIFT conf its own rows, named after it, paired against the first; the
    extractor's own ({}) is the default run's."""
    result = run_quick("sequence_validation.py", "--methods", "aircode", "--keypoint-confs", "{}",
                       '{"contrast_threshold": 0.02}')
    own, weaker = result["rows"]
    assert own["method"] == "aircode kp=own" and own["keypoint_conf"] == {}
    assert weaker["method"] == "aircode kp=contrast_threshold:0.02" and weaker["keypoint_conf"] == {"contrast_threshold": 0.02}
    assert weaker["vs_first"]["gain"] == pytest.approx(weaker["mAP"] - own["mAP"]) and weaker["queries"] == own["queries"]
    (default,) = run_quick("sequence_validation.py", "--methods", "aircode")["rows"]
    assert default["method"] == "aircode" and default["mAP"] == own["mAP"] and default["recall@1"] == own["recall@1"]


def test_bench_sequence_validation_scores_the_sum_of_two_weights_files(tmp_path):
    """--sums A+B: a row for the normalised sum of two files' frame descriptors; the shipped file
    summed with itself ranks as the shipped file alone."""
    from aircode_server.encoder.weights import default_weights_path

    shipped = str(default_weights_path("sift"))
    result = run_quick("sequence_validation.py", "--methods", "aircode", "--sums", f"{shipped}+{shipped}")
    alone, doubled = result["rows"]
    assert alone["method"] == "aircode" and doubled["method"].startswith("aircode:sum(aircode-sift128-")
    assert doubled["mAP"] == pytest.approx(alone["mAP"]) and doubled["recall@1"] == alone["recall@1"]
    bad = subprocess.run([sys.executable, str(ROOT / "bench" / "sequence_validation.py"), "--sums", shipped],
                         capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)
    assert bad.returncode == 2 and "a sum needs two or more weights paths" in bad.stderr


def test_bench_sequence_validation_verifies_each_methods_shortlist():
    """--verify K: a row METHOD+gvK per method whose top K are re-ranked among themselves by
    geometric verification, so its recall@K and beyond are the method's own."""
    result = run_quick("sequence_validation.py", "--methods", "meanpool", "--verify", "2")
    plain, verified = result["rows"]
    assert plain["method"] == "meanpool" and verified["method"] == "meanpool+gv2"
    assert verified["queries"] == plain["queries"] and verified["recall@5"] == plain["recall@5"]
    assert 0.0 < verified["mAP"] <= 1.0 and verified["vs_first"]["gain"] == pytest.approx(verified["mAP"] - plain["mAP"])
    bad = subprocess.run([sys.executable, str(ROOT / "bench" / "sequence_validation.py"), "--verify", "-1"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)
    assert bad.returncode != 0 and "--verify must be >= 0" in bad.stderr


def test_bench_sequence_validation_names_a_bad_key_point_conf():
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "sequence_validation.py"), "--keypoint-confs", "[0.02]"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)
    assert proc.returncode == 2 and "--keypoint-confs" in proc.stderr and "JSON object" in proc.stderr


def test_bench_view_groups_validation_quick_json(tmp_path):
    """The second real-view bench on a manifest of its own (the OpenCV samples are not in CI): any photos
    will do for the shape of its rows and its group-paired intervals."""
    photos = sorted(IMAGES.glob("*.jpg"))[-5:]  # the last of the split: never among the first-4 distractors
    if len(photos) < 5:
        pytest.skip(f"no dataset images in {IMAGES}")
    manifest = tmp_path / "views.txt"
    manifest.write_text(f"one {photos[0].name} {photos[1].name}\ntwo {photos[2].name} {photos[3].name}\n"
                        f"negatives {photos[4].name}\n")
    result = run_quick("view_groups_validation.py", "--manifest", str(manifest), "--root", str(IMAGES),
                       "--methods", "aircode,meanpool")
    assert result["views"] == 4 and result["negatives"] == 1 and result["distractors"] == 4
    assert result["groups"] == {"one": [photos[0].name, photos[1].name], "two": [photos[2].name, photos[3].name]}
    first, second = result["rows"]
    assert first["method"] == "aircode" and second["method"] == "meanpool" and first["queries"] == 4
    assert 0.0 < first["mAP"] <= 1.0 and 0.0 <= first["recall@1"] <= first["recall@5"] <= 1.0
    vs = second["vs_first"]
    assert vs["block"] == "group" and vs["gain"] == pytest.approx(second["mAP"] - first["mAP"])
    assert vs["ci"][0] <= vs["gain"] <= vs["ci"][1]


def test_bench_view_groups_validation_scores_two_manifests_together_then_each(tmp_path):
    """Two manifests (other folders): their groups ranked together, then each manifest's queries alone from the
    same rankings; a group or an image in both is refused by name before any model loads."""
    photos = sorted(IMAGES.glob("*.jpg"))[-7:]
    if len(photos) < 7:
        pytest.skip(f"no dataset images in {IMAGES}")
    other = tmp_path / "other"
    other.mkdir()
    for p in photos[4:]:
        (other / p.name).write_bytes(p.read_bytes())
    first_manifest, second_manifest = tmp_path / "a_views.txt", tmp_path / "b_views.txt"
    first_manifest.write_text(f"one {photos[0].name} {photos[1].name}\ntwo {photos[2].name} {photos[3].name}\n")
    second_manifest.write_text(f"three {photos[4].name} {photos[5].name}\nnegatives {photos[6].name}\n")
    result = run_quick("view_groups_validation.py", "--manifest", str(first_manifest), "--root", str(IMAGES),
                       "--manifest", str(second_manifest), "--root", str(other), "--methods", "aircode")
    assert result["views"] == 6 and result["negatives"] == 1 and set(result["groups"]) == {"one", "two", "three"}
    both, alone_a, alone_b = result["rows"]
    assert (both["views"], alone_a["views"], alone_b["views"]) == ("a_views+b_views", "a_views", "b_views")
    assert (both["queries"], alone_a["queries"], alone_b["queries"]) == (6, 4, 2)
    assert set(alone_b["query_aps"]) == {photos[4].name, photos[5].name}
    # The same rankings: the whole set's AP of each query is its manifest's.
    for q, ap in {**alone_a["query_aps"], **alone_b["query_aps"]}.items():
        assert both["query_aps"][q] == pytest.approx(ap)
    assert both["mAP"] == pytest.approx((4 * alone_a["mAP"] + 2 * alone_b["mAP"]) / 6)
    second_manifest.write_text(f"one {photos[4].name} {photos[5].name}\n")
    third_manifest = tmp_path / "c_views.txt"
    third_manifest.write_text(f"four {photos[1].name} {photos[0].name}\n")
    for extra, message in ((["--manifest", str(second_manifest), "--root", str(other)], "'one' is listed twice (in "),
                           (["--manifest", str(third_manifest), "--root", str(IMAGES)], "is already in 'one'"),
                           (["--root", str(other)], "--root given 2 times for 1 manifest")):
        proc = subprocess.run([sys.executable, str(ROOT / "bench" / "view_groups_validation.py"), "--quick",
                               "--manifest", str(first_manifest), "--root", str(IMAGES), *extra],
                              capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr


def test_bench_sparsity_quick_json():
    (row,) = run_quick("sparsity.py")["rows"]
    assert row["of"] == 2048 and 0 < row["nonzero_per_keypoint"] <= 2048 and 0 < row["fraction_used_per_object"] <= 1
    assert row["objects"] > 0 and row["weights_id"].startswith("aircode-sift128-")


def test_bench_frame_pooling_validation_quick_json():
    result = run_quick("frame_pooling_validation.py")
    assert result["seeds"] == [1234] and result["frames"] == 3
    assert [r["config"] for r in result["rows"]] == ["none", "2x2@0.6+3x3@0.4"]
    assert all(0.0 <= r["frame_ap"] <= 1.0 and 0.0 <= r["frame_recall_at_1"] <= 1.0 for r in result["rows"])
    assert result["frame_crop"] == [0.5, 1.0] and {r["frame_max_keypoints"] for r in result["rows"]} == {512}


def test_bench_frame_pooling_validation_takes_harder_crops_and_key_point_caps():
    result = run_quick("frame_pooling_validation.py", "--frame-crop", "0.3", "0.6", "--frame-max-keypoints", "64", "512")
    assert result["frame_crop"] == [0.3, 0.6]
    assert [(r["config"], r["frame_max_keypoints"]) for r in result["rows"]] == [
        ("none", 64), ("2x2@0.6+3x3@0.4", 64), ("none", 512), ("2x2@0.6+3x3@0.4", 512)]
    # 64 key-points per frame is a different (smaller) set than 512, so its scores are its own.
    assert all(0.0 <= r["frame_ap"] <= 1.0 for r in result["rows"])


def test_bench_frame_pooling_validation_takes_tilted_frame_scales():
    rows = run_quick("frame_pooling_validation.py", "--frame-scales", "1", "1+0.5x1")["rows"]
    assert sorted({str(r["frame_scales"]) for r in rows}) == ["[1.0, [0.5, 1.0]]", "[1.0]"]
    assert all(0.0 <= r["frame_ap"] <= 1.0 for r in rows)


def test_bench_frame_pooling_validation_takes_key_point_confs():
    """--keypoint-confs: each SIFT conf its own rows on the frames every conf describes; the
    extractor's own ({}) gives the default run's figures."""
    rows = run_quick("frame_pooling_validation.py", "--keypoint-confs", "{}", '{"contrast_threshold": 0.02}')["rows"]
    assert [(r["keypoint_conf"], r["config"]) for r in rows] == [
        ("own", "none"), ("own", "2x2@0.6+3x3@0.4"), ("contrast_threshold:0.02", "none"),
        ("contrast_threshold:0.02", "2x2@0.6+3x3@0.4")]
    default = run_quick("frame_pooling_validation.py")["rows"]
    assert [r["keypoint_conf"] for r in default] == ["own", "own"] and rows[:2] == default
    assert all(0.0 <= r["frame_ap"] <= 1.0 for r in rows)


def test_bench_frame_pooling_validation_takes_frame_centre_weights():
    """--centre-sigma gives each weight its own rows; the file's own (1) is the default run's."""
    result = run_quick("frame_pooling_validation.py", "--centre-sigma", "1", "0")
    rows = result["rows"]
    assert [(r["config"], r["centre_sigma"]) for r in rows] == [
        ("none", 1.0), ("2x2@0.6+3x3@0.4", 1.0), ("none", 0.0), ("2x2@0.6+3x3@0.4", 0.0)]
    default = run_quick("frame_pooling_validation.py")["rows"]
    assert [r["centre_sigma"] for r in default] == [1.0, 1.0]
    assert rows[:2] == default
    assert all(0.0 <= r["frame_ap"] <= 1.0 for r in rows)


def test_bench_frame_pooling_validation_sums_two_weights_files(tmp_path):
    """--sum-with: every row's frames are the normalised sum of two files' descriptors; a file
    summed with itself scores as the file alone, and the second file is named in the result."""
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "attention_radius.py"), "--radii", "0.5", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    from aircode_server.encoder.weights import default_weights_path

    alone = run_quick("frame_pooling_validation.py")
    doubled = run_quick("frame_pooling_validation.py", "--sum-with", str(default_weights_path("sift")))
    local = run_quick("frame_pooling_validation.py", "--sum-with", str(tmp_path / "r0.5" / "aircode_sift.pt"))
    assert doubled["sum_with"] == alone["weights_id"] and local["sum_with"] != alone["weights_id"]
    for a, b, c in zip(alone["rows"], doubled["rows"], local["rows"], strict=True):
        assert b["frame_ap"] == pytest.approx(a["frame_ap"], abs=1e-6)
        assert 0.0 <= c["frame_ap"] <= 1.0 and c["config"] == a["config"]


def test_bench_frame_pooling_validation_takes_image_scales():
    """--frame-scales gives each set of image scales its own rows, scored on the frames all its
    scales can describe; the frame alone (1) is the default run's."""
    result = run_quick("frame_pooling_validation.py", "--frame-scales", "1", "1+0.5")
    rows = result["rows"]
    assert [(r["config"], r["frame_scales"]) for r in rows] == [
        ("none", [1.0]), ("none", [1.0, 0.5]), ("2x2@0.6+3x3@0.4", [1.0]), ("2x2@0.6+3x3@0.4", [1.0, 0.5])]
    assert all(0.0 <= r["frame_ap"] <= 1.0 for r in rows)
    default = run_quick("frame_pooling_validation.py")
    assert [r["frame_scales"] for r in default["rows"]] == [[1.0], [1.0]]
    if result["frames_scored"] == default["frames_scored"]:
        assert [rows[0], rows[2]] == default["rows"]


def test_bench_frame_pooling_validation_pools_the_smaller_scales_apart():
    """--scale-configs pools the scales below 1 over their own configuration, each its own rows;
    'same' is the row's own pooling (the --frame-scales rows), and for the unpooled row the two agree."""
    scales = ("--frame-scales", "1+0.5")
    result = run_quick("frame_pooling_validation.py", *scales, "--scale-configs", "same", "none")
    rows = {(r["config"], r["scale_config"]): r for r in result["rows"]}
    assert list(rows) == [("none", "same"), ("none", "none"), ("2x2@0.6+3x3@0.4", "same"), ("2x2@0.6+3x3@0.4", "none")]
    assert all(r["frame_scales"] == [1.0, 0.5] and 0.0 <= r["frame_ap"] <= 1.0 for r in rows.values())
    same = {k: v for k, v in rows[("none", "same")].items() if k != "scale_config"}
    assert same == {k: v for k, v in rows[("none", "none")].items() if k != "scale_config"}
    served = run_quick("frame_pooling_validation.py", *scales)["rows"]
    assert [r["scale_config"] for r in served] == ["same", "same"] and served[1] == rows[("2x2@0.6+3x3@0.4", "same")]


def test_bench_frame_pooling_validation_sees_the_warped_view_through_other_cameras():
    """--second-view-scale gives each camera resolution its own rows; the same camera (1) is the
    default run's rows, and a resolution outside (0, 1] is refused."""
    scales = ("--frame-scales", "1+0.5")
    result = run_quick("frame_pooling_validation.py", *scales, "--second-view-scale", "1", "0.5")
    rows = result["rows"]
    assert [(r["config"], r["second_view_scale"]) for r in rows] == [
        ("none", 1.0), ("none", 0.5), ("2x2@0.6+3x3@0.4", 1.0), ("2x2@0.6+3x3@0.4", 0.5)]
    assert all(0.0 <= r["frame_ap"] <= 1.0 for r in rows)
    default = run_quick("frame_pooling_validation.py", *scales)
    assert [r["second_view_scale"] for r in default["rows"]] == [1.0, 1.0]
    if result["frames_scored"] == default["frames_scored"]:
        assert [rows[0], rows[2]] == default["rows"]
    if any(IMAGES.glob("*.jpg")):
        proc = subprocess.run([sys.executable, str(ROOT / "bench" / "frame_pooling_validation.py"), "--quick",
                               "--second-view-scale", "1.5"], capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert proc.returncode != 0 and "--second-view-scale" in proc.stderr


def test_bench_frame_pooling_validation_rejects_a_bad_centre_weight():
    if not any(IMAGES.glob("*.jpg")):
        pytest.skip(f"no dataset images in {IMAGES}")
    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "frame_pooling_validation.py"), "--quick", "--centre-sigma", "0.1"],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode != 0 and "--centre-sigma" in proc.stderr


def test_bench_small_objects_quick_json():
    result = run_quick("small_objects.py")
    (row,) = result["rows"]
    assert result["keypoints"] == [8, 40] and result["objects"]["small_mask"] == result["objects"]["mask"] > 0
    for key in ("mask_ap", "box_ap", "small_mask_ap", "small_box_ap", "small_mean_ap"):
        assert 0.0 <= row[key] <= 1.0, key


def test_bench_small_box_keypoints_quick_json():
    """Re-detecting small boxes' key-points on an upscaled crop gives them more points; the
    frame's key-points row is the eval's own cut."""
    result = run_quick("small_box_keypoints.py")
    assert result["gaps"] == [1] and next(iter(result["runs"])) == "frame key-points"
    base, *upscaled = result["runs"].values()
    assert base["stats"] is None and len(upscaled) == 2
    for run in upscaled:
        stats = run["stats"]
        assert run["objects"] == base["objects"] > 0 and stats["boxes"] > 0
        assert stats["after"] > stats["before"], "upscaled crops must find more key-points"
        assert all(0.0 <= ap[0] <= 1.0 for ap in run["aps"].values())


def test_bench_validation_speed_quick_json():
    """The fused copy scores validation as the plain eval-mode forward did (same selection)."""
    result = run_quick("validation_speed.py")
    assert result["quick"] is True and result["images"] == 3 and result["weights_id"].startswith("aircode-sift128-")
    assert result["sets"]["masks"] > 0 and result["sets"]["bent_masks"] > 0
    assert result["fused"]["selection"] == pytest.approx(result["plain"]["selection"], abs=1e-6)
    assert result["plain"]["seconds"] > 0 and result["fused"]["seconds"] > 0 and result["speedup"] > 0


def test_bench_train_precision_quick_json():
    """Both precisions time a training step of the shipped model, all modules and positions only."""
    result = run_quick("train_precision.py")
    assert result["quick"] is True and result["objects"] == 4 and isinstance(result["native_bf16"], bool)
    assert set(result["runs"]) == {"all", "position encoder only"}
    for run in result["runs"].values():
        assert run["fp32"] > 0 and run["bf16"] > 0 and run["ratio"] == pytest.approx(run["bf16"] / run["fp32"])


def test_bench_frame_keypoint_cut_quick_json():
    """The balanced cut swaps in for the frames only and changes their sets; 0 cells is the served cut."""
    balanced = run_quick("frame_keypoint_cut.py", "--cells", "4")
    served = run_quick("frame_keypoint_cut.py", "--cells", "0")
    assert balanced["cells"] == 4 and balanced["frames"] == 3 and balanced["frames_recut"] > 0
    assert served["frames_recut"] == 0
    assert [r["config"] for r in balanced["rows"]] == [r["config"] for r in served["rows"]] == ["none", "2x2@0.6+3x3@0.4"]
    assert served["rows"] == run_quick("frame_pooling_validation.py")["rows"]


def test_balanced_cut_takes_every_cell_before_a_second_round():
    sys.path.insert(0, str(ROOT / "bench"))
    from frame_keypoint_cut import balanced_cut

    # 2 x 2 cells: cell (0, 0) holds the 6 strongest key-points, the other three cells one weak one each.
    keypoints = np.array([[0.1, 0.1]] * 6 + [[0.9, 0.1], [0.1, 0.9], [0.9, 0.9]], np.float32)
    scores = np.array([9, 8, 7, 6, 5, 4, 0.3, 0.2, 0.1], np.float32)
    indices = np.arange(9)
    assert balanced_cut(indices, keypoints, scores, 5, 2).tolist() == [0, 1, 6, 7, 8]  # 1 per cell, then the next strongest
    assert balanced_cut(indices, keypoints, scores, 5, 0).tolist() == [0, 1, 2, 3, 4]  # strongest first
    assert balanced_cut(indices, keypoints, scores, 20, 2).tolist() == indices.tolist()  # under the cap: all


def test_bench_attention_radius_writes_local_attention_copies_of_the_weights(tmp_path):
    import torch
    from aircode_server.encoder.weights import default_weights_path, load_weights

    proc = subprocess.run([sys.executable, str(ROOT / "bench" / "attention_radius.py"), "--radii", "0.5", "1", "--ks", "8",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    *rows, nearest = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [row["radius"] for row in rows] == [0.5, 1.0] and nearest["k"] == 8
    assert load_weights(nearest["path"])[0].attention_k == 8  # each key-point's 8 nearest

    shipped, info = load_weights(default_weights_path("sift"))
    for row in rows:
        model, copy = load_weights(row["path"])
        assert copy.id == row["weights_id"] != info.id and row["from"] == info.id  # its own id: benches score both
        assert model.attention_radius == row["radius"] and copy.model_card["attention_radius"]["radius"] == row["radius"]
        assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), shipped.state_dict().values()))
    bad = subprocess.run([sys.executable, str(ROOT / "bench" / "attention_radius.py"), "--radii", "0",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)
    assert bad.returncode == 2 and "--radii must be finite and > 0" in bad.stderr
