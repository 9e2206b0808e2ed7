"""Training data readers on the real coco128 / coco_tiny files: COCO JSON and YOLO-seg."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from aircode_server.training.data import (
    DatasetError,
    decode_uncompressed_rle,
    encode_uncompressed_rle,
    load_dataset,
    mirror_record,
    mirror_records,
    object_mask,
    parse_yolo_seg_line,
    read_coco_json,
    read_gray,
    read_record_gray,
    read_yolo_seg,
)

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
COCO128 = DATASETS / "coco128"
COCO_TINY = DATASETS / "coco_tiny"

needs_datasets = pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")


@settings(max_examples=60, deadline=None)
@given(arrays(bool, st.tuples(st.integers(1, 9), st.integers(1, 9))))
def test_uncompressed_rle_encodes_what_it_decodes(mask):
    rle = encode_uncompressed_rle(mask)
    assert rle["size"] == list(mask.shape) and sum(rle["counts"]) == mask.size
    assert all(c > 0 for c in rle["counts"][1:])  # only the first run (zeros) may be empty
    assert (decode_uncompressed_rle(rle) == mask).all()


@needs_datasets
def test_a_mirrored_record_is_the_flipped_image_with_its_flipped_objects():
    records = read_coco_json(COCO128 / "coco_json" / "instances_train2017.json")
    record = next(r for r in records if r.path.name == "000000000009.jpg")
    mirrored = mirror_record(record)
    assert mirrored.mirrored and not record.mirrored and mirrored.path == record.path
    assert mirrored.key != record.key  # its own image for caches and seeds
    assert (read_record_gray(mirrored) == read_gray(record.path)[:, ::-1]).all()
    assert (read_record_gray(record) == read_gray(record.path)).all()
    assert len(mirrored.objects) == len(record.objects)
    for obj, flipped in zip(record.objects, mirrored.objects):
        expected = object_mask(obj, record.height, record.width)[:, ::-1]
        mask = object_mask(flipped, record.height, record.width)
        assert (mask & expected).sum() / (mask | expected).sum() > 0.97  # polygons: equal up to rounding
        assert flipped.category_id == obj.category_id and flipped.area == obj.area
    # A crowd RLE flips exactly.
    record, obj = next((r, o) for r in records for o in r.objects if o.rle is not None)
    flipped = mirror_record(record).objects[record.objects.index(obj)]
    assert (object_mask(flipped, record.height, record.width) == object_mask(obj, record.height, record.width)[:, ::-1]).all()
    with pytest.raises(ValueError, match="already"):
        mirror_record(mirror_record(record))


@needs_datasets
def test_mirror_records_appends_one_copy_of_each_and_leaves_the_originals():
    records = read_coco_json(COCO128 / "coco_json" / "instances_train2017.json")[:5]
    both = mirror_records(records)
    assert all(a is b for a, b in zip(both, records)) and [r.mirrored for r in both] == [False] * 5 + [True] * 5
    assert [r.path for r in both[5:]] == [r.path for r in records]
    assert len({r.key for r in both}) == 10
    again = mirror_records(both)  # each original has its copy already; a copy is not mirrored again
    assert [r.key for r in again] == [r.key for r in both]


@needs_datasets
def test_coco_json_polygons_rasterise_to_the_annotated_area():
    records = read_coco_json(COCO128 / "coco_json" / "instances_train2017.json")
    assert len(records) == 128
    assert sum(len(r.objects) for r in records) == 939
    record = next(r for r in records if r.path.name == "000000000009.jpg")
    assert (record.width, record.height) == (640, 480)
    raw = json.loads((COCO128 / "coco_json" / "instances_train2017.json").read_text())
    expected = [a for a in raw["annotations"] if a["image_id"] == 9]
    assert len(record.objects) == len(expected)
    for obj, ann in zip(record.objects, expected):
        assert obj.category_id == ann["category_id"]
        mask = object_mask(obj, record.height, record.width)
        assert mask.shape == (480, 640) and mask.dtype == bool
        # Rasterised polygon area vs COCO's polygon area: equal up to the boundary pixels.
        assert abs(mask.sum() - ann["area"]) <= 0.15 * ann["area"] + 60


@needs_datasets
def test_coco_crowd_rle_decodes():
    records = read_coco_json(COCO128 / "coco_json" / "instances_train2017.json")
    crowd = [(r, o) for r in records for o in r.objects if o.iscrowd]
    assert len(crowd) == 10
    record, obj = crowd[0]
    mask = object_mask(obj, record.height, record.width)
    assert abs(mask.sum() - obj.area) <= 0.1 * obj.area


def test_uncompressed_rle_is_column_major():
    rle = {"size": [2, 3], "counts": [1, 2, 3]}  # column-major: one 0, two 1s, three 0s
    mask = decode_uncompressed_rle(rle)
    assert mask.tolist() == [[False, True, False], [True, False, False]]
    with pytest.raises(DatasetError, match="expected 6"):
        decode_uncompressed_rle({"size": [2, 3], "counts": [1, 2]})


@needs_datasets
def test_yolo_seg_file_parses_to_pixel_polygons():
    label_dir = COCO128 / "instance_segmentation" / "labels" / "train2017"
    records = read_yolo_seg(label_dir)
    assert len(records) == 100
    record = next(r for r in records if r.image_id == "000000000009")
    lines = (label_dir / "000000000009.txt").read_text().splitlines()
    assert len(record.objects) == len(lines)
    first = lines[0].split()
    obj = record.objects[0]
    assert obj.category_id == int(first[0])
    assert obj.polygons[0][0] == pytest.approx([float(first[1]) * 640, float(first[2]) * 480], abs=1e-3)
    # The same image in COCO JSON: the YOLO-seg masks cover the same total pixels (same instances).
    coco = next(r for r in read_coco_json(COCO128 / "coco_json" / "instances_train2017.json") if r.path.name == "000000000009.jpg")
    union_yolo = np.any([object_mask(o, 480, 640) for o in record.objects], axis=0)
    union_coco = np.any([object_mask(o, 480, 640) for o in coco.objects if not o.iscrowd], axis=0)
    iou = (union_yolo & union_coco).sum() / (union_yolo | union_coco).sum()
    assert iou > 0.9


def test_yolo_seg_line_splits_merged_parts():
    # Two closed triangles merged on one line, as converters write multi-part polygons.
    line = "3 0.1 0.1 0.3 0.1 0.2 0.3 0.1 0.1 0.6 0.6 0.9 0.6 0.8 0.9 0.6 0.6"
    obj = parse_yolo_seg_line(line, 100, 100)
    assert obj.category_id == 3
    assert len(obj.polygons) == 2
    mask = object_mask(obj, 100, 100)
    assert not mask[45, 45]  # the jump between the parts is not painted
    assert mask[15, 20] and mask[70, 75]
    assert parse_yolo_seg_line("1 0.1 0.1", 10, 10) is None
    with pytest.raises(DatasetError, match="odd"):
        parse_yolo_seg_line("1 0.1 0.1 0.2 0.2 0.3 0.3 0.4", 10, 10)


@needs_datasets
@pytest.mark.parametrize(
    "spec, split, count, folder",
    [
        (COCO128, "train", 128, "train2017"),
        (f"{COCO128}::val2017", "train", 100, "val2017"),  # no val JSON: falls back to YOLO-seg labels
        (COCO128 / "instance_segmentation" / "labels" / "val2017", "train", 100, "val2017"),
        (COCO_TINY, "train", 80, "train2017"),
        (COCO_TINY, "val", 80, "val2017"),
        (COCO_TINY / "annotations" / "instances_val2017.json", "train", 80, "val2017"),
    ],
)
def test_load_dataset_layouts(spec, split, count, folder):
    records = load_dataset(spec, split=split)
    assert len(records) == count
    assert all(r.path.parent.name == folder and r.path.is_file() for r in records)


def test_load_dataset_errors_name_the_path(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    with pytest.raises(DatasetError, match="found no COCO"):
        load_dataset(tmp_path)
    bad = tmp_path / "x.json"
    bad.write_text(json.dumps({"images": []}))
    with pytest.raises(DatasetError, match="no 'annotations'"):
        read_coco_json(bad)
