"""Regions: box clipping, polygon masks, outside-image skips, whole-frame default, position normalisation."""

from __future__ import annotations

import numpy as np
import pytest
from aircode_schemas.models import Region
from aircode_server.encoder.regions import (
    FRAME_POOLING_GRIDS,
    FRAME_SCALES,
    OUTSIDE_IMAGE,
    frame_encoding,
    keypoints_in_region,
    normalize_positions,
    owned_keypoints,
    prepare_regions,
)


def test_none_is_one_whole_frame_region():
    (spec,) = prepare_regions(None, 48, 64)
    assert spec.index == 0 and spec.bbox == [0.0, 0.0, 64.0, 48.0] and spec.mask is None
    assert spec.skip_reason is None
    assert prepare_regions([], 48, 64) == []


def test_bbox_is_clipped_to_image():
    (spec,) = prepare_regions([{"bbox": [-10, 5, 80, 60], "label": "chair", "track_id": 3}], 48, 64)
    assert spec.bbox == [0.0, 5.0, 64.0, 48.0]
    assert spec.label == "chair" and spec.track_id == 3 and spec.skip_reason is None


def test_wire_region_models_are_accepted():
    specs = prepare_regions([Region(bbox=[1, 2, 10, 20]), Region(polygon=[[0, 0], [10, 0], [0, 10]], label="x")], 48, 64)
    assert specs[0].bbox == [1.0, 2.0, 10.0, 20.0]
    assert specs[1].mask is not None and specs[1].label == "x"


def test_regions_outside_the_image_are_skipped_not_raised():
    specs = prepare_regions(
        [{"bbox": [70, 0, 90, 10]}, {"polygon": [[-30, -30], [-10, -30], [-10, -10]]}, {"bbox": [0, 0, 5, 5]}], 48, 64
    )
    assert [s.skip_reason for s in specs] == [OUTSIDE_IMAGE, OUTSIDE_IMAGE, None]
    assert [s.index for s in specs] == [0, 1, 2]
    assert keypoints_in_region(np.array([[1.0, 1.0]]), specs[0]).size == 0


def test_polygon_mask_selects_keypoints_inside_triangle():
    # Right triangle with the right angle at the origin: inside means x + y < 40.
    (spec,) = prepare_regions([{"polygon": [[0, 0], [40, 0], [0, 40]]}], 48, 64)
    assert spec.mask.shape == (48, 64) and spec.mask.dtype == bool
    assert spec.bbox == [0.0, 0.0, 40.0, 40.0]
    keypoints = np.array([[5, 5], [30, 2], [30, 30], [2, 35], [39, 39], [50, 10]], np.float32)
    inside = keypoints_in_region(keypoints, spec)
    assert inside.tolist() == [0, 1, 3]
    # The box alone would also take (30, 30) and (39, 39): the mask is what excludes them.
    (box,) = prepare_regions([{"bbox": spec.bbox}], 48, 64)
    assert keypoints_in_region(keypoints, box).tolist() == [0, 1, 2, 3, 4]


def test_explicit_mask_regions():
    mask = np.zeros((48, 64), bool)
    mask[10:20, 30:40] = True
    (spec, empty) = prepare_regions([{"mask": mask}, {"mask": np.zeros((48, 64), bool)}], 48, 64)
    assert spec.bbox == [29.5, 9.5, 39.5, 19.5]
    assert keypoints_in_region(np.array([[35.0, 15.0], [25.0, 15.0]]), spec).tolist() == [0]
    assert empty.skip_reason is not None
    with pytest.raises(ValueError, match=r"mask has shape \(10, 10\), expected \(48, 64\)"):
        prepare_regions([{"mask": np.zeros((10, 10), bool)}], 48, 64)


def test_bad_regions_raise_with_reason():
    with pytest.raises(ValueError, match="exactly one of 'bbox', 'polygon' or 'mask'"):
        prepare_regions([{"label": "nothing"}], 48, 64)
    with pytest.raises(ValueError, match="x1 > x0"):
        prepare_regions([{"bbox": [10, 10, 5, 20]}], 48, 64)
    with pytest.raises(ValueError, match=r"keypoints have shape \(3,\), expected \(N, 2\)"):
        keypoints_in_region(np.zeros(3), prepare_regions(None, 48, 64)[0])


def test_normalize_positions_maps_box_to_unit_square():
    bbox = [10.0, 20.0, 30.0, 60.0]
    keypoints = np.array([[10, 20], [30, 60], [20, 40], [25, 30]], np.float32)
    out = normalize_positions(keypoints, bbox)
    np.testing.assert_allclose(out, [[-1, -1], [1, 1], [0, 0], [0.5, -0.5]], atol=1e-6)
    assert out.dtype == np.float32
    # Points a little outside (mask rounding) are clipped, never beyond [-1, 1].
    assert np.abs(normalize_positions(np.array([[0.0, 100.0]]), bbox)).max() == 1.0


def test_the_settings_default_key_point_cap_is_the_encoders():
    # config.py repeats the number as a literal (loading settings must not import torch).
    from aircode_server.config import Settings
    from aircode_server.encoder.regions import MAX_KEYPOINTS_PER_OBJECT
    from aircode_server.training.validate import validation_conf

    assert Settings.model_fields["max_keypoints_per_object"].default == MAX_KEYPOINTS_PER_OBJECT
    from aircode_server.encoder.regions import FRAME_SCALES

    assert tuple(Settings.model_fields["frame_scales"].default) == FRAME_SCALES
    from aircode_server.encoder.regions import OBJECT_SCALES

    assert tuple(Settings.model_fields["object_scales"].default) == OBJECT_SCALES
    from aircode_server.encoder.regions import BOX_KEYPOINT_OWNERSHIP

    assert Settings.model_fields["box_keypoint_ownership"].default is BOX_KEYPOINT_OWNERSHIP
    assert validation_conf["frame_max_keypoints"] == MAX_KEYPOINTS_PER_OBJECT  # frames validate as the service cuts them
    from aircode_server.encoder.regions import OBJECT_MAX_KEYPOINTS
    from aircode_server.encoder.weights import (
        card_training_option,
        default_weights_path,
        load_weights,
    )

    assert Settings.model_fields["object_max_keypoints"].default == OBJECT_MAX_KEYPOINTS
    # Objects are served cut as the shipped weights were trained and validated (their card's thresholds hold there).
    _, info = load_weights(default_weights_path("sift"), keypoints="sift")
    assert card_training_option(info.model_card, "view")["max_keypoints_per_object"] == OBJECT_MAX_KEYPOINTS


def test_frame_pooling_sets_cut_the_grid_boxes_and_renormalise():
    from aircode_server.encoder.regions import frame_pooling_sets

    # A 5 x 5 lattice of key-points over the frame, [-1, 1] in both axes, descriptor = its index.
    xs = np.linspace(-1, 1, 5, dtype=np.float32)
    positions = np.stack(np.meshgrid(xs, xs), axis=-1).reshape(-1, 2)
    descriptors = np.arange(25, dtype=np.float32)[:, None]
    sets = frame_pooling_sets(positions, descriptors, ((2, 0.6),), min_keypoints=1)
    assert len(sets) == 5
    np.testing.assert_array_equal(sets[0][0], positions)  # the frame itself first
    # Top-left box: centre (-0.4, -0.4), half-size 0.6 -> x, y in [-1, 0.2]: columns/rows 0-2.
    top_left_pos, top_left_desc = sets[1]
    assert sorted(top_left_desc[:, 0].astype(int).tolist()) == [0, 1, 2, 5, 6, 7, 10, 11, 12]
    assert top_left_pos.min() >= -1.0 and top_left_pos.max() <= 1.0
    np.testing.assert_allclose(top_left_pos[top_left_desc[:, 0] == 0][0], [-1.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(top_left_pos[top_left_desc[:, 0] == 12][0], [0.4 / 0.6, 0.4 / 0.6], atol=1e-6)
    # Row by row: the second box is the top-right one.
    assert sorted(sets[2][1][:, 0].astype(int).tolist()) == [2, 3, 4, 7, 8, 9, 12, 13, 14]
    # A box with fewer than min_keypoints is left out; no grids = the frame alone.
    sparse = frame_pooling_sets(positions[:3], descriptors[:3], ((2, 0.6),), min_keypoints=2)
    assert len(sparse) == 2  # only the top-left box holds 2+ of the three top-row points
    assert len(frame_pooling_sets(positions, descriptors, ())) == 1
    one = frame_pooling_sets(positions, descriptors, ((1, 1.0),), min_keypoints=1)
    np.testing.assert_allclose(one[1][0], positions, atol=1e-6)  # one full-size box: the frame again


def test_pool_descriptors_sums_groups_and_keeps_singletons():
    from aircode_server.encoder.regions import pool_descriptors

    rows = np.array([[1, 0], [0, 1], [0.6, 0.8], [1, 0]], np.float32)
    out = pool_descriptors(rows, [2, 1, 1])
    np.testing.assert_allclose(out[0], [2 ** -0.5, 2 ** -0.5], atol=1e-6)
    np.testing.assert_array_equal(out[1], rows[2])
    np.testing.assert_array_equal(out[2], rows[3])
    assert pool_descriptors(np.zeros((0, 2), np.float32), []).shape == (0, 2)


def test_describe_frame_pooling():
    from aircode_server.encoder.regions import (
        FRAME_POOLING_GRIDS,
        describe_frame_pooling,
    )

    assert "2x2 boxes of 0.7 and 3x3 boxes of 0.4" in describe_frame_pooling(FRAME_POOLING_GRIDS)
    assert "no pooling" in describe_frame_pooling(())


def test_pool_with_extras_sums_each_row_with_its_own_extras():
    from aircode_server.encoder.regions import pool_with_extras

    rows = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], np.float32)
    extras = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], np.float32)
    out = pool_with_extras(rows, extras, [2, 0, 2])  # row 0 + extra 1; row 1 alone; row 2 + extras 0 and 2
    s2, s3 = 1 / np.sqrt(2), 1 / np.sqrt(3)
    np.testing.assert_allclose(out, [[s2, 0, s2], [0, 1, 0], [s3, s3, s3]], atol=1e-6)
    np.testing.assert_array_equal(pool_with_extras(rows, extras[:0], []), rows)


def test_pool_over_scales_sums_each_frame_over_its_scales():
    from aircode_server.encoder.regions import pool_over_scales

    one = np.array([[1.0, 0.0], [0.0, 1.0]], np.float32)
    half = np.array([[0.0, 1.0], [0.0, 1.0]], np.float32)
    s2 = 1 / np.sqrt(2)
    np.testing.assert_allclose(pool_over_scales([one, half]), [[s2, s2], [0, 1]], atol=1e-6)
    np.testing.assert_allclose(pool_over_scales([one, half, half]), [[1 / np.sqrt(5), 2 / np.sqrt(5)], [0, 1]], atol=1e-6)
    np.testing.assert_array_equal(pool_over_scales([one]), one)


def test_frame_encoding_names_scales_and_pooling():
    assert frame_encoding(FRAME_SCALES, FRAME_POOLING_GRIDS) == "frames:scales=1,0.71,0.5,0.35;pool=2x2@0.7,3x3@0.4"
    from aircode_server.encoder.regions import object_encoding, object_scales_key

    assert object_encoding((1.0,)) is None  # the bare weights id names objects at scale 1
    assert object_encoding((1.0, 0.71, 0.5)) == "objects:scales=1,0.71,0.5"
    assert object_encoding((1.0,), box_ownership=True) == "objects:boxes=owned"
    assert object_encoding((1.0, 0.5), None, 128, True) == "objects:scales=1,0.5;cap=128;boxes=owned"
    assert object_scales_key([1, 0.5]) == "1,0.5"
    # Tilts (sx, sy): the image resized by sx across and sy down; named SXxSY, written [sx, sy] in JSON.
    from aircode_server.encoder.regions import check_frame_scales, scales_json

    tilted = check_frame_scales([1, 0.5, (0.71, 1), [1, 0.71]])
    assert tilted == (1.0, 0.5, (0.71, 1.0), (1.0, 0.71))
    assert object_scales_key(tilted) == "1,0.5,0.71x1,1x0.71" and scales_json(tilted) == [1.0, 0.5, [0.71, 1.0], [1.0, 0.71]]
    assert frame_encoding(tilted, FRAME_POOLING_GRIDS) == "frames:scales=1,0.5,0.71x1,1x0.71;pool=2x2@0.7,3x3@0.4"
    assert check_frame_scales([1, (0.5, 0.5)]) == (1.0, 0.5)  # equal factors are the number
    for bad, message in [([1, 0.5, (0.5, 0.5)], "distinct"), ([1, (1, 1)], "distinct"), ([1, (0.5, 1.2)], "tilts"),
                         ([1, (0.5,)], "a pair"), ([(0.5, 1)], "the first must be 1")]:
        with pytest.raises(ValueError, match=message):
            check_frame_scales(bad)
    from aircode_server.encoder.regions import keypoint_conf_key, object_encoding_key

    conf = {"max_keypoints": -1, "contrast_threshold": 0.02}
    assert object_encoding((1.0,), conf) == "objects:keypoints=contrast_threshold:0.02,max_keypoints:-1"
    assert object_encoding((1.0, 0.5), conf) == "objects:scales=1,0.5;keypoints=contrast_threshold:0.02,max_keypoints:-1"
    assert object_encoding((1.0,), {}) is None and keypoint_conf_key({}) == "" and keypoint_conf_key({"root_sift": True}) == "root_sift:True"
    assert object_encoding_key((1.0, 0.5), conf) == "1,0.5;contrast_threshold:0.02,max_keypoints:-1"
    assert object_encoding_key((1.0, 0.5), {}) == object_encoding_key((1.0, 0.5)) == "1,0.5"  # stage 33's keys
    assert frame_encoding((1.0,), ()) == "frames:scales=1;pool=none"
    assert frame_encoding((1.0, 0.5), ((2, 0.6),)) != frame_encoding((1.0, 0.5), ((2, 0.7),))


def test_owned_keypoints_splits_the_overlap_of_side_by_side_boxes():
    # Two 40-wide boxes overlapping on x in [30, 40]: a point goes to the box it lies deeper in.
    left, right = [0.0, 0.0, 40.0, 40.0], [30.0, 0.0, 70.0, 40.0]
    points = np.array([[20, 20], [32, 20], [38, 20], [35, 20], [60, 20]], np.float32)
    in_left = keypoints_in_region(points, prepare_regions([{"bbox": left}], 100, 100)[0])
    in_right = keypoints_in_region(points, prepare_regions([{"bbox": right}], 100, 100)[0])
    assert in_left.tolist() == [0, 1, 2, 3] and in_right.tolist() == [1, 2, 3, 4]
    # x = 32: 0.6 deep in left (|32-20|/20), 0.9 in right (|32-50|/20) -> left; x = 38 -> right;
    # x = 35 lies 0.75 deep in both: a tie stays in both.
    assert owned_keypoints(points, in_left, left, [right]).tolist() == [0, 1, 3]
    assert owned_keypoints(points, in_right, right, [left]).tolist() == [2, 3, 4]
    # Without other boxes nothing changes; points outside the other box are never taken.
    assert owned_keypoints(points, in_left, left, []).tolist() == in_left.tolist()
    assert owned_keypoints(points, in_left, left, [[80.0, 80.0, 99.0, 99.0]]).tolist() == in_left.tolist()


def test_owned_keypoints_keeps_nested_boxes_whole_and_never_starves_a_box():
    person, bag = [0.0, 0.0, 40.0, 80.0], [15.0, 30.0, 25.0, 50.0]
    points = np.array([[20, 40], [16, 31], [5, 5], [35, 40]], np.float32)
    in_person = np.arange(4)
    # The bag lies inside the person: both keep everything, even where the other is deeper.
    assert owned_keypoints(points, in_person, person, [bag]).tolist() == [0, 1, 2, 3]
    assert owned_keypoints(points, np.array([0, 1]), bag, [person]).tolist() == [0, 1]
    # A box that would keep fewer than min_keypoints keeps all its own.
    right = [10.0, 0.0, 50.0, 80.0]
    assert owned_keypoints(points, in_person, person, [right]).tolist() == [0, 1, 2]  # (35, 40) lies deeper in right
    assert owned_keypoints(points, in_person, person, [right], min_keypoints=4).tolist() == [0, 1, 2, 3]
    assert owned_keypoints(points, np.zeros(0, np.int64), person, [right]).size == 0
