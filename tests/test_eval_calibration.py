"""Validation readers (YOLO-seg, COCO JSON), seeded warps, and threshold calibration."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from aircode_server.encoder import build_keypoint_extractor
from aircode_server.evaluation.calibration import (
    build_validation_set,
    calibrate_threshold,
    load_validation_images,
    random_homography,
    warp_default_conf,
    warp_view,
)
from aircode_server.evaluation.datasets import DatasetError
from aircode_server.evaluation.harness import FeatureCache, Method, meanpool_encoder


def _textured(seed: int, size=(160, 120)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (size[1] // 8, size[0] // 8), dtype=np.uint8)
    img = cv2.resize(small, size, interpolation=cv2.INTER_NEAREST)
    return np.stack([img] * 3, axis=-1)


def _coco128_layout(root: Path, n_images: int = 2) -> None:
    img_dir = root / "images" / "val2017"
    lab_dir = root / "instance_segmentation" / "labels" / "val2017"
    img_dir.mkdir(parents=True)
    lab_dir.mkdir(parents=True)
    for i in range(n_images):
        Image.fromarray(_textured(i)).save(img_dir / f"{i:012d}.jpg", quality=95)
        # Two objects: left and right halves (normalised YOLO-seg polygons).
        (lab_dir / f"{i:012d}.txt").write_text(
            "1 0.05 0.1 0.45 0.1 0.45 0.9 0.05 0.9\n"
            "3 0.55 0.1 0.95 0.1 0.95 0.9 0.55 0.9\n"
        )


def test_yolo_seg_reader(tmp_path):
    _coco128_layout(tmp_path)
    for path in (tmp_path, tmp_path / "images" / "val2017"):
        images = load_validation_images(path)
        assert len(images) == 2
        left = images[0].polygons[0][0]
        np.testing.assert_allclose(left[0], [0.05 * 160, 0.1 * 120])


def test_coco_json_reader_skips_crowd(tmp_path):
    (tmp_path / "val2017").mkdir()
    (tmp_path / "annotations").mkdir()
    Image.fromarray(_textured(0)).save(tmp_path / "val2017" / "a.jpg")
    data = {
        "images": [{"id": 1, "file_name": "a.jpg", "width": 160, "height": 120}],
        "annotations": [
            {"id": 1, "image_id": 1, "iscrowd": 0, "segmentation": [[10, 10, 60, 10, 60, 60, 10, 60]]},
            {"id": 2, "image_id": 1, "iscrowd": 1, "segmentation": {"counts": [1, 2], "size": [120, 160]}},
        ],
    }
    (tmp_path / "annotations" / "instances_val2017.json").write_text(json.dumps(data))
    images = load_validation_images(tmp_path)
    assert len(images) == 1 and len(images[0].polygons) == 1
    assert load_validation_images(tmp_path / "annotations" / "instances_val2017.json")[0].path == images[0].path


def test_unknown_validation_layout(tmp_path):
    with pytest.raises(DatasetError, match="instance annotations"):
        load_validation_images(tmp_path)


def test_warp_is_seeded_and_moves_points_consistently():
    gray = _textured(3)[:, :, 0]
    a, Ha = warp_view(gray, np.random.default_rng(7), warp_default_conf)
    b, Hb = warp_view(gray, np.random.default_rng(7), warp_default_conf)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(Ha, Hb)
    H = random_homography(160, 120, np.random.default_rng(1), {**warp_default_conf, "perspective": 0.0})
    # A similarity about the centre plus a shift: the centre moves by the shift only.
    centre = H @ np.array([80.0, 60.0, 1.0])
    assert np.linalg.norm(centre[:2] / centre[2] - [80, 60]) <= np.hypot(0.08 * 160, 0.08 * 120) + 1e-6


def test_calibrate_threshold_on_synthetic_validation(tmp_path):
    _coco128_layout(tmp_path, n_images=3)
    features = FeatureCache(build_keypoint_extractor("sift"), None)
    val = build_validation_set(tmp_path, features, min_area=100, progress=False)
    assert len(val.view_a) == len(val.view_b) == len(val.groups) > 0
    result = calibrate_threshold(Method("meanpool", meanpool_encoder), val)
    assert -1.0 <= result["threshold"] <= 1.0
    assert result["num_positives"] == len(val.view_a)
    # Negatives only within one image pair: 2 objects per image -> n + n*(n-1) pairs per image.
    assert result["num_pairs"] == sum(np.bincount(val.groups) ** 2)
    assert 0.0 < result["f1"] <= 1.0
