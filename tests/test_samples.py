"""Demo/test scenes: YOLO class names become the regions' labels."""

from __future__ import annotations

from pathlib import Path

import pytest

from aircode_server.samples import load_photo_scenes, yolo_class_names

COCO128 = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "coco128"


def test_yolo_class_names_mapping_and_list_forms(tmp_path):
    mapping = tmp_path / "map.yaml"
    mapping.write_text("# c\npath: .\nnames:\n  1: person\n  3: 'car'  # comment\n  90: toothbrush\ntrain: x\n")
    assert yolo_class_names(mapping) == {1: "person", 3: "car", 90: "toothbrush"}
    listed = tmp_path / "list.yaml"
    listed.write_text("names:\n  - cat\n  - \"dog\"\nnc: 2\n")
    assert yolo_class_names(listed) == {0: "cat", 1: "dog"}
    assert yolo_class_names(tmp_path / "missing.yaml") == {}


def test_photo_scene_labels_are_class_names(tmp_path):
    root = tmp_path / "ds"
    (root / "images" / "val2017").mkdir(parents=True)
    labels = root / "instance_segmentation" / "labels" / "val2017"
    labels.mkdir(parents=True)
    (root / "instance_segmentation" / "config.yaml").write_text("names:\n  1: person\n  18: dog\n")
    import cv2
    import numpy as np

    cv2.imwrite(str(root / "images" / "val2017" / "a.jpg"), np.full((200, 300, 3), 128, np.uint8))
    square = lambda x0: f"{x0} 0.1 {x0 + 0.3} 0.1 {x0 + 0.3} 0.6 {x0} 0.6"  # noqa: E731
    (labels / "a.txt").write_text(f"18 {square(0.6)}\n1 {square(0.05)}\n7 {square(0.35)}\n")
    (scene,) = load_photo_scenes(root, 1, objects_per_frame=3, min_side=10)
    # Left to right; an id the config does not name falls back to "object".
    assert scene.labels == ["person", "object", "dog"]


@pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")
def test_coco128_photos_carry_coco_names():
    scenes = load_photo_scenes(COCO128, 4)
    names = set(yolo_class_names(COCO128 / "instance_segmentation" / "config.yaml").values())
    assert len(names) == 80
    assert all(label in names for scene in scenes for label in scene.labels)
