"""Training views: cached key-points, re-detected warped views, object pairs from warped masks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from aircode_server.encoder.keypoints import build_keypoint_extractor
from aircode_server.encoder.regions import keypoints_in_region, prepare_regions
from aircode_server.training.augment import apply_homography
from aircode_server.training.data import ImageRecord, ObjectAnnotation, load_dataset, mirror_record
from aircode_server.training.views import (
    FeatureCache,
    WarpPool,
    WarpedView,
    neighbour_regions,
    object_pairs,
    occlude_box,
    random_regions,
    shift_box_context,
    subsample_keypoints,
    usable_objects,
)

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
COCO128 = DATASETS / "coco128"

pytestmark = pytest.mark.skipif(not COCO128.is_dir(), reason="shared datasets not present")


@pytest.fixture(scope="module")
def record():
    return next(r for r in load_dataset(COCO128, split="train") if r.path.name == "000000000009.jpg")


@pytest.fixture(scope="module")
def extractor():
    return build_keypoint_extractor("sift", max_keypoints=600)


class CountingExtractor:
    def __init__(self, inner):
        self.inner, self.calls = inner, 0
        self.name, self.conf, self.descriptor_dim = inner.name, inner.conf, inner.descriptor_dim

    def __call__(self, gray):
        self.calls += 1
        return self.inner(gray)


def test_feature_cache_reuses_disk_files(record, extractor, tmp_path):
    counting = CountingExtractor(extractor)
    first = FeatureCache(counting, tmp_path)(record)
    again = FeatureCache(counting, tmp_path)(record)  # a new process would see the same files
    assert counting.calls == 1
    for key in ("keypoints", "descriptors", "scores"):
        assert np.array_equal(first[key], again[key])
    assert first["descriptors"].shape == (len(first["keypoints"]), 128)


def test_a_mirrored_image_is_detected_afresh_and_cached_as_its_own_image(record, extractor, tmp_path):
    counting = CountingExtractor(extractor)
    original = FeatureCache(counting, tmp_path)(record)
    mirrored = FeatureCache(counting, tmp_path)(mirror_record(record))
    assert counting.calls == 2  # not the original's cache file
    assert len(list((tmp_path / "original").glob("*-mirrored-*.npz"))) == 1
    assert len(list((tmp_path / "original").glob("*.npz"))) == 2
    FeatureCache(counting, tmp_path)(mirror_record(record))
    assert counting.calls == 2  # the mirrored copy's own file is reused
    # Detected on the flipped pixels: most points come back at x -> width - 1 - x, and the
    # descriptors there differ (SIFT is not mirror-invariant), so it is a new key-point set.
    flipped = original["keypoints"].copy()
    flipped[:, 0] = record.width - 1 - flipped[:, 0]
    distances = np.linalg.norm(flipped[:, None, :] - mirrored["keypoints"][None, :, :], axis=-1)
    nearest = distances.argmin(axis=1)
    close = distances.min(axis=1) < 1.0
    assert close.mean() > 0.5
    similarity = (original["descriptors"][close] * mirrored["descriptors"][nearest[close]]).sum(axis=1)
    assert np.median(similarity) < 0.9
    # Its warped views are seeded by its own key: not the original's warps.
    view = WarpPool([record], extractor, seed=3).refresh(0, 0)
    mirrored_view = WarpPool([mirror_record(record)], extractor, seed=3).refresh(0, 0)
    assert not np.allclose(view.homography, mirrored_view.homography)


def test_warped_views_are_redetected_and_seeded(record, extractor, tmp_path):
    pool = WarpPool([record], extractor, views_per_image=2, seed=3, cache_dir=tmp_path)
    view = pool.refresh(0, 0)
    original = FeatureCache(extractor)(record)
    mapped, _ = apply_homography(view.homography, original["keypoints"])
    distances = np.linalg.norm(mapped[:, None, :] - view.features["keypoints"][None, :, :], axis=-1).min(axis=0)
    # Real detection on warped pixels: many points are repeated near the mapped originals,
    # but the set is not the mapped original set.
    assert (distances < 3.0).mean() > 0.2
    assert (distances > 0.5).mean() > 0.2
    same = WarpPool([record], extractor, views_per_image=2, seed=3).refresh(0, 0)
    assert np.allclose(same.homography, view.homography)
    other = pool.refresh(0, 0)  # next generation of the slot: a new warp
    assert other.generation == 1 and not np.allclose(other.homography, view.homography)
    assert pool.get(0, np.random.default_rng(0)).generation in (0, 1)


def test_a_tilted_pool_keeps_its_other_draws_and_its_own_cache(record, extractor, tmp_path):
    plain = WarpPool([record], extractor, seed=3, cache_dir=tmp_path).refresh(0, 0)
    pool = WarpPool([record], extractor, seed=3, cache_dir=tmp_path, homography_conf={"max_tilt": 2.0})
    tilted = pool.refresh(0, 0)
    assert pool.computed == 1 and pool.loaded == 0  # another conf: never the untilted view's cache entry
    assert not np.allclose(tilted.homography, plain.homography)
    # The tilt is drawn from a stream of its own: the view is the untilted warp, then compressed.
    tilt = tilted.homography @ np.linalg.inv(plain.homography)
    tilt = tilt / tilt[2, 2]
    assert np.allclose(tilt[2], [0.0, 0.0, 1.0], atol=1e-9)  # an affine map after the untilted warp
    singular = np.linalg.svd(tilt[:2, :2], compute_uv=False)
    assert np.isclose(singular[0], 1.0, atol=1e-6) and 1.0 <= 1.0 / singular[1] <= 2.0 + 1e-6
    again = WarpPool([record], extractor, seed=3, cache_dir=tmp_path, homography_conf={"max_tilt": 2.0})
    assert np.allclose(again.refresh(0, 0).homography, tilted.homography) and again.loaded == 1


def test_object_pairs_follow_the_warped_masks(record, extractor):
    features = FeatureCache(extractor)(record)
    image = usable_objects(record, features, {"max_keypoints_per_object": 64})
    assert image.object_indices, "image 9 has large objects"
    view = WarpPool([record], extractor, seed=1).refresh(0, 0)
    pairs = object_pairs(0, image, view, np.random.default_rng(0), {"max_keypoints_per_object": 64, "mask_augment": False})
    assert pairs
    for pair in pairs:
        assert 5 <= len(pair.positions_a) <= 64 and 5 <= len(pair.positions_b) <= 64
        assert pair.descriptors_a.shape == (len(pair.positions_a), 128)
        assert np.abs(pair.positions_a).max() <= 1.0 and np.abs(pair.positions_b).max() <= 1.0


def test_crowd_and_tiny_objects_are_ignored(record, extractor):
    features = FeatureCache(extractor)(record)
    square = np.array([[100, 100], [300, 100], [300, 300], [100, 300]], np.float32)
    tiny = np.array([[10, 10], [14, 10], [14, 14]], np.float32)
    synthetic = ImageRecord(
        path=record.path, width=record.width, height=record.height,
        objects=[ObjectAnnotation([square], 1), ObjectAnnotation([square], 1, iscrowd=True), ObjectAnnotation([tiny], 1)],
    )
    image = usable_objects(synthetic, features)
    assert image.object_indices == [0]


def test_background_worker_fills_and_refreshes_the_pool(record, extractor):
    import time

    pool = WarpPool([record], extractor, views_per_image=2, seed=0)
    pool.start()
    deadline = time.monotonic() + 60
    while pool.ready_count() < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert pool.ready_count() == 2
    pool.grant(1)  # one refresh beyond the fill
    while sum(pool.generations()[0]) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    pool.stop()
    assert sum(pool.generations()[0]) == 3
    assert pool._thread is None


def test_box_regions_take_the_background_keypoints_too(record, extractor):
    features = FeatureCache(extractor)(record)
    image = usable_objects(record, features, {"max_keypoints_per_object": 10_000})
    for mask_kp, box_kp in zip(image.keypoint_indices, image.box_keypoint_indices):
        assert set(mask_kp) <= set(box_kp)  # a box holds every key-point of its mask
    assert any(len(b) > len(m) for m, b in zip(image.keypoint_indices, image.box_keypoint_indices))
    view = WarpPool([record], extractor, seed=1).refresh(0, 0)
    conf = {"max_keypoints_per_object": 10_000, "mask_augment": False}
    masks = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "box_probability": 0.0})
    boxes = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "box_probability": 1.0})
    assert [p.object_index for p in masks] == [p.object_index for p in boxes]
    assert sum(len(p.positions_a) for p in boxes) > sum(len(p.positions_a) for p in masks)
    assert sum(len(p.positions_b) for p in boxes) > sum(len(p.positions_b) for p in masks)


def test_boxes_share_out_their_overlaps_only_when_asked(record, extractor):
    """box_keypoint_ownership cuts the boxed objects of each view as the service cuts boxes posted
    together (regions.owned_keypoints against the view's other objects' boxes); masks never."""
    from aircode_server.encoder.regions import owned_keypoints

    features = FeatureCache(extractor)(record)
    conf = {"max_keypoints_per_object": 10_000, "mask_augment": False}
    image = usable_objects(record, features, conf)
    view = WarpPool([record], extractor, seed=1).refresh(0, 0)
    boxes = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "box_probability": 1.0})
    owned = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "box_probability": 1.0, "box_keypoint_ownership": True})
    assert [p.object_index for p in owned] == [p.object_index for p in boxes]
    counts = [(len(o.positions_a), len(b.positions_a), len(o.positions_b), len(b.positions_b)) for o, b in zip(owned, boxes)]
    assert all(oa <= ba and ob <= bb for oa, ba, ob, bb in counts)
    assert any(oa < ba for oa, ba, _, _ in counts) and any(ob < bb for _, _, ob, bb in counts)
    # View a: exactly the key-points of the object's box that lie deeper in it than in any partly overlapping other box.
    k = next(i for i, (oa, ba, _, _) in enumerate(counts) if oa < ba)
    box = image.boxes[k]
    inside = keypoints_in_region(features["keypoints"], prepare_regions([{"bbox": box}], record.height, record.width)[0])
    expected = owned_keypoints(features["keypoints"], inside, box, [b for j, b in enumerate(image.boxes) if j != k], 5)
    assert len(owned[k].positions_a) == len(expected)
    masks = {"box_probability": 0.0, "box_keypoint_ownership": True}
    plain = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "box_probability": 0.0})
    for a, b in zip(object_pairs(0, image, view, np.random.default_rng(0), {**conf, **masks}), plain):
        assert np.array_equal(a.positions_a, b.positions_a) and np.array_equal(a.positions_b, b.positions_b)


def test_box_jitter_moves_only_the_warped_views_boxes_and_is_repeatable(record, extractor):
    features = FeatureCache(extractor)(record)
    conf = {"max_keypoints_per_object": 10_000, "mask_augment": False, "box_probability": 1.0}
    image = usable_objects(record, features, conf)
    view = WarpPool([record], extractor, seed=1).refresh(0, 0)
    exact = object_pairs(0, image, view, np.random.default_rng(0), conf)
    moved = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "box_jitter": 0.2})
    again = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "box_jitter": 0.2})
    assert [p.object_index for p in moved] == [p.object_index for p in exact]
    assert all(np.array_equal(m.positions_a, e.positions_a) for m, e in zip(moved, exact))  # the original view's boxes are exact
    assert any(len(m.positions_b) != len(e.positions_b) for m, e in zip(moved, exact))
    assert all(np.array_equal(m.positions_b, a.positions_b) for m, a in zip(moved, again))
    masks = {**conf, "box_probability": 0.0}
    for m, e in zip(object_pairs(0, image, view, np.random.default_rng(0), {**masks, "box_jitter": 0.2}),
                    object_pairs(0, image, view, np.random.default_rng(0), masks)):
        assert np.array_equal(m.positions_b, e.positions_b)  # masks are never jittered


def test_random_regions_are_new_objects_with_few_shared_keypoints(record, extractor):
    features = FeatureCache(extractor)(record)
    conf = {"max_keypoints_per_object": 10_000, "random_regions_per_image": 3, "random_region_min_keypoints": 8}
    image = usable_objects(record, features, conf)
    regions = random_regions(image, np.random.default_rng(0), conf)
    assert 1 <= len(regions) <= 3
    points = features["keypoints"]
    sets = [set(ids.tolist()) for ids in image.keypoint_indices]
    for inside, (x0, y0, x1, y1) in regions:
        assert inside.size >= 8
        assert np.all((points[inside, 0] >= x0) & (points[inside, 0] <= x1))
        assert np.all((points[inside, 1] >= y0) & (points[inside, 1] <= y1))
        ids = set(inside.tolist())
        for other in sets:
            assert len(ids & other) <= 0.2 * min(len(ids), len(other))
        sets.append(ids)
    # The pairs: instances first, then the random boxes as objects -1, -2, ... in both views.
    view = WarpPool([record], extractor, seed=1).refresh(0, 0)
    pairs = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "mask_augment": False})
    plain = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "random_regions_per_image": 0, "mask_augment": False})
    extra = [p.object_index for p in pairs if p.object_index < 0]
    assert extra and extra == list(range(-1, -len(extra) - 1, -1))
    assert [p.object_index for p in pairs if p.object_index >= 0] == [p.object_index for p in plain]
    for pair in pairs:
        assert np.abs(pair.positions_a).max() <= 1.0 + 1e-5 and np.abs(pair.positions_b).max() <= 1.0 + 1e-5
    assert random_regions(image, np.random.default_rng(0), {**conf, "random_regions_per_image": 0}) == []


def test_neighbour_regions_are_moved_copies_of_object_boxes_sharing_some_keypoints(record, extractor):
    features = FeatureCache(extractor)(record)
    conf = {"max_keypoints_per_object": 10_000, "neighbour_regions_per_image": 3, "random_region_min_keypoints": 8}
    image = usable_objects(record, features, conf)
    sources = [[100.0, 100.0, 220.0, 260.0], [300.0, 180.0, 420.0, 300.0]]  # this image's instances fill it
    points = features["keypoints"]
    taken = [np.flatnonzero((points[:, 0] >= x0) & (points[:, 0] <= x1) & (points[:, 1] >= y0) & (points[:, 1] <= y1))
             for x0, y0, x1, y1 in sources]
    regions = neighbour_regions(image, sources, taken, np.random.default_rng(0), conf)
    assert 1 <= len(regions) <= 3
    sets = [set(ids.tolist()) for ids in taken]
    sizes = {(round(x1 - x0, 3), round(y1 - y0, 3)) for x0, y0, x1, y1 in sources}
    for inside, (x0, y0, x1, y1) in regions:
        assert inside.size >= 8 and x0 >= 0 and y0 >= 0 and x1 <= record.width - 1 and y1 <= record.height - 1
        assert (round(x1 - x0, 3), round(y1 - y0, 3)) in sizes  # a source box's size, moved
        assert np.all((points[inside, 0] >= x0) & (points[inside, 0] <= x1))
        assert np.all((points[inside, 1] >= y0) & (points[inside, 1] <= y1))
        ids = set(inside.tolist())
        assert all(len(ids & other) <= 0.7 * min(len(ids), len(other)) for other in sets)
        sets.append(ids)
    # Moved by 30-70 % of the size, a box overlaps its source: some neighbour shares key-points.
    shared = [max(len(set(inside.tolist()) & other) for other in sets[: len(sources)]) for inside, _ in regions]
    assert max(shared) > 0
    # The pairs: instances, then random boxes, then the neighbours, numbered on from the random boxes.
    view = WarpPool([record], extractor, seed=1).refresh(0, 0)
    both = {**conf, "random_regions_per_image": 2, "random_region_width": [0.1, 0.2], "mask_augment": False}
    for seed in range(20):  # this image's instance boxes are large: not every draw finds room
        pairs = object_pairs(0, image, view, np.random.default_rng(seed), both)
        plain = object_pairs(0, image, view, np.random.default_rng(seed), {**both, "neighbour_regions_per_image": 0})
        extra = [p.object_index for p in pairs if p.object_index < 0]
        if len(extra) > len([p for p in plain if p.object_index < 0]):
            break
    else:
        pytest.fail("no neighbour box in 20 draws")
    assert extra == list(range(-1, -len(extra) - 1, -1))
    assert [p.object_index for p in pairs][: len(plain)] == [p.object_index for p in plain]
    assert neighbour_regions(image, sources, [], np.random.default_rng(0), {**conf, "neighbour_regions_per_image": 0}) == []
    assert neighbour_regions(image, [], [], np.random.default_rng(0), conf) == []


def test_validation_pairs_never_take_the_random_training_boxes(record, extractor, tmp_path):
    from aircode_server.training.validate import build_validation_pairs

    conf = {"max_keypoints_per_object": 128, "random_regions_per_image": 2, "random_region_min_keypoints": 8,
            "neighbour_regions_per_image": 2}
    pairs = build_validation_pairs([record], extractor, cache_dir=tmp_path, view_conf=conf)
    plain = build_validation_pairs([record], extractor, cache_dir=tmp_path,
                                   view_conf={**conf, "random_regions_per_image": 0, "neighbour_regions_per_image": 0})
    assert pairs and all(p.object_index >= 0 for p in pairs)
    assert [p.object_index for p in pairs] == [p.object_index for p in plain]


def test_frame_validation_pairs_are_whole_frames_cut_as_the_service_cuts_them(record, extractor, tmp_path):
    from aircode_server.evaluation.harness import object_set
    from aircode_server.training.validate import build_validation_pairs

    conf = {"max_keypoints_per_object": 64, "random_regions_per_image": 2}
    frames = build_validation_pairs([record, record], extractor, cache_dir=tmp_path, view_conf=conf, frames=True,
                                    conf={"frame_max_keypoints": 300})
    again = build_validation_pairs([record, record], extractor, cache_dir=tmp_path, view_conf=conf, frames=True,
                                   conf={"frame_max_keypoints": 300})
    assert [p.image_index for p in frames] == [0, 1] and all(p.whole_frame for p in frames)
    features = FeatureCache(extractor)(record)
    reference = object_set({**features, "height": record.height, "width": record.width}, None, max_keypoints=300)
    np.testing.assert_allclose(frames[0].positions_a, reference.positions, atol=1e-6)  # the frame's own cap, not 64
    for p, q in zip(frames, again):  # seeded: the same crops every time, so checkpoints compare
        np.testing.assert_array_equal(p.positions_b, q.positions_b)
    # A 50-100 % crop of the warped view by default: fewer key-points than the whole warped frame.
    whole = build_validation_pairs([record], extractor, cache_dir=tmp_path, view_conf=conf, frames=True,
                                   conf={"frame_max_keypoints": 10_000, "frame_crop": [1.0, 1.0]})
    cropped = build_validation_pairs([record], extractor, cache_dir=tmp_path, view_conf=conf, frames=True,
                                     conf={"frame_max_keypoints": 10_000})
    assert len(cropped[0].positions_b) < len(whole[0].positions_b)
    with pytest.raises(ValueError, match="not both"):
        build_validation_pairs([record], extractor, view_conf=conf, frames=True, boxes=True)


def test_whole_frame_pairs_cut_the_frame_as_relocalization_does(record, extractor):
    from aircode_server.evaluation.harness import object_set
    from aircode_server.training.views import WHOLE_FRAME_INDEX

    features = FeatureCache(extractor)(record)
    conf = {"max_keypoints_per_object": 96, "mask_augment": False}
    image = usable_objects(record, features, conf)
    view = WarpPool([record], extractor, seed=1).refresh(0, 0)
    plain = object_pairs(0, image, view, np.random.default_rng(0), conf)
    pairs = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "whole_frame_probability": 1.0})
    assert [p.object_index for p in pairs[:-1]] == [p.object_index for p in plain]
    assert not any(p.whole_frame for p in plain)
    frame = pairs[-1]
    assert frame.whole_frame and frame.object_index == WHOLE_FRAME_INDEX
    # The original view is exactly the set a region-less frame gives the eval and the service.
    reference = object_set({**features, "height": record.height, "width": record.width}, None, max_keypoints=96)
    np.testing.assert_allclose(frame.positions_a, reference.positions, atol=1e-6)
    np.testing.assert_allclose(frame.descriptors_a, reference.descriptors, atol=1e-6)
    assert len(frame.positions_b) == 96  # the warped view's strongest key-points, anywhere in the frame
    assert np.abs(frame.positions_b).max() <= 1.0 + 1e-5
    never = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "whole_frame_probability": 0.0})
    assert [p.object_index for p in never] == [p.object_index for p in plain]


def test_whole_frame_crops_cut_the_warped_view_to_a_part_of_the_frame(record, extractor):
    from aircode_server.training.views import whole_frame_pair

    features = FeatureCache(extractor)(record)
    conf = {"max_keypoints_per_object": 10_000, "whole_frame_crop": [0.5, 0.6]}
    image = usable_objects(record, features, conf)
    view = WarpPool([record], extractor, seed=1).refresh(0, 0)
    full = whole_frame_pair(0, image, view, {**conf, "whole_frame_crop": [1.0, 1.0]}, np.random.default_rng(0))
    crop = whole_frame_pair(0, image, view, conf, np.random.default_rng(0))
    np.testing.assert_array_equal(crop.positions_a, full.positions_a)  # the original view stays the whole frame
    assert len(crop.positions_b) < 0.7 * len(full.positions_b)  # about a third of the frame's area
    assert np.abs(crop.positions_b).max() <= 1.0 + 1e-5
    assert np.abs(crop.positions_b).max() > 0.8  # normalised by the crop, not by the frame


def test_whole_frame_crops_of_both_views_overlap(record, extractor):
    from aircode_server.training.views import whole_frame_pair

    features = FeatureCache(extractor)(record)
    conf = {"max_keypoints_per_object": 10_000, "whole_frame_crop": [0.5, 0.6], "whole_frame_crop_both": True}
    image = usable_objects(record, features, conf)
    view = WarpPool([record], extractor, seed=1).refresh(0, 0)
    full = whole_frame_pair(0, image, view, {**conf, "whole_frame_crop": [1.0, 1.0]}, np.random.default_rng(0))
    shared = []
    for seed in range(8):
        pair = whole_frame_pair(0, image, view, conf, np.random.default_rng(seed))
        assert len(pair.positions_a) < 0.7 * len(full.positions_a)  # the original view is cut too
        assert np.abs(pair.positions_a).max() > 0.8 and np.abs(pair.positions_b).max() > 0.8  # each by its crop
        # The crops share content: many warped-crop key-points have a near-twin descriptor in the other crop.
        a = pair.descriptors_a / np.linalg.norm(pair.descriptors_a, axis=1, keepdims=True)
        b = pair.descriptors_b / np.linalg.norm(pair.descriptors_b, axis=1, keepdims=True)
        shared.append(float(((b @ a.T).max(axis=1) > 0.9).mean()))
    assert min(shared) > 0.25  # measured 0.34-0.42
    one_sided = whole_frame_pair(0, image, view, {**conf, "whole_frame_crop_both": False}, np.random.default_rng(0))
    np.testing.assert_array_equal(one_sided.positions_a, full.positions_a)


def test_whole_frames_keep_their_own_key_point_cap(record, extractor):
    from aircode_server.training.views import whole_frame_pair

    features = FeatureCache(extractor)(record)
    conf = {"max_keypoints_per_object": 32}
    image = usable_objects(record, features, conf)
    view = WarpPool([record], extractor, seed=1).refresh(0, 0)
    objects_cap = whole_frame_pair(0, image, view, conf, np.random.default_rng(0))
    frames_cap = whole_frame_pair(0, image, view, {**conf, "whole_frame_max_keypoints": 96}, np.random.default_rng(0))
    assert len(objects_cap.positions_a) == len(objects_cap.positions_b) == 32  # None: the objects' cap
    assert len(frames_cap.positions_a) == len(frames_cap.positions_b) == 96
    # The strongest 32 are among the strongest 96: a larger cap adds weaker key-points.
    strong = {tuple(p) for p in np.round(frames_cap.positions_a, 5)}
    assert {tuple(p) for p in np.round(objects_cap.positions_a, 5)} <= strong
    pairs = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "whole_frame_probability": 1.0})
    assert all(len(p.positions_a) <= 32 for p in pairs if not p.whole_frame)  # objects keep theirs


def _grid_features(step: int = 4, size: int = 200) -> dict:
    """Key-points on a regular grid; each one's descriptor encodes its own position."""
    xs, ys = np.meshgrid(np.arange(0, size, step, dtype=np.float32), np.arange(0, size, step, dtype=np.float32))
    points = np.stack([xs.ravel(), ys.ravel()], axis=1)
    descriptors = np.zeros((len(points), 128), np.float32)
    descriptors[:, :2] = points
    return {"keypoints": points, "descriptors": descriptors, "scores": np.ones(len(points), np.float32)}


def _box(bbox, size=200):
    return prepare_regions([{"bbox": bbox}], size, size)[0]


def _mask(mask):
    return prepare_regions([{"mask": mask}], *mask.shape)[0]


def test_box_context_shift_keeps_the_object_and_moves_only_its_background():
    features = _grid_features()
    box = [80.0, 80.0, 120.0, 120.0]
    mask = np.zeros((200, 200), bool)
    mask[90:111, 90:111] = True  # the object: the box's centre

    def on_mask(xy):
        return mask[np.round(xy[:, 1]).astype(int), np.round(xy[:, 0]).astype(int)]

    for seed in range(6):
        moved = shift_box_context(features, _box(box), _mask(mask), np.random.default_rng(seed), (0.5, 1.0), limit=10_000)
        assert moved is not None
        xy, desc = moved
        assert np.array_equal(desc[:, :2][on_mask(xy)], xy[on_mask(xy)])  # object points stay where they are
        assert on_mask(xy).sum() == on_mask(features["keypoints"]).sum()  # all of them
        background, source = xy[~on_mask(xy)], desc[~on_mask(xy), :2]
        assert len(background) > 0 and (background >= 80).all() and (background <= 120).all()
        shift = source - background  # one displacement for the whole background, of 0.5-1 box sizes
        assert np.allclose(shift, shift[0])
        assert 0.5 * 40 - 1e-3 <= np.linalg.norm(shift[0]) <= 40 + 1e-3  # box 40 x 40 px
        assert not on_mask(source).any()  # the object's own points never come back as background


def test_box_context_shift_gives_up_when_no_displaced_box_fits_and_keeps_the_strongest():
    features = _grid_features()
    mask = np.zeros((200, 200), bool)
    mask[20:180, 20:180] = True
    assert shift_box_context(features, _box([0.0, 0.0, 199.0, 199.0]), _mask(mask), np.random.default_rng(0), (0.5, 1.0), 100) is None
    features["scores"] = features["descriptors"][:, 0].copy()  # stronger to the right
    xy, _ = shift_box_context(features, _box([80.0, 80.0, 120.0, 120.0]), _mask(mask), np.random.default_rng(0), (0.3, 0.3), 20)
    assert len(xy) == 20 and xy[:, 0].min() >= 116  # the 20 strongest (rightmost) object points


def test_object_pairs_move_box_backgrounds_only_when_asked(record, extractor):
    features = FeatureCache(extractor)(record)
    image = usable_objects(record, features, {"max_keypoints_per_object": 10_000})
    view = WarpPool([record], extractor, seed=1).refresh(0, 0)
    conf = {"max_keypoints_per_object": 10_000, "mask_augment": False, "box_probability": 1.0}
    plain = object_pairs(0, image, view, np.random.default_rng(0), conf)
    shifted = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "box_context_shift": 1.0})
    assert [p.object_index for p in plain] == [p.object_index for p in shifted]
    for a, b in zip(plain, shifted):
        assert np.array_equal(a.positions_a, b.positions_a)  # the original view is untouched
    changed = [not (len(a.positions_b) == len(b.positions_b) and np.array_equal(a.descriptors_b, b.descriptors_b))
               for a, b in zip(plain, shifted)]
    assert any(changed)


def test_occlude_box_replaces_one_rectangle_of_the_box_by_points_from_elsewhere():
    features = _grid_features()  # every descriptor holds its key-point's own position
    box = [80.0, 80.0, 120.0, 120.0]
    inside = keypoints_in_region(features["keypoints"], _box(box))
    points, descriptors = features["keypoints"][inside], features["descriptors"][inside]
    for seed in range(20):
        xy, desc = occlude_box(points, descriptors, box, features, np.random.default_rng(seed), (0.25, 0.6), 10_000,
                               height=200, width=200)
        source = desc[:, :2]
        stayed = np.all(source == xy, axis=1)  # the box's own points keep their place
        moved = ~stayed
        assert moved.any() and stayed.any()
        assert (xy >= 80).all() and (xy <= 120).all()  # everything lies in the box
        shift = source[moved] - xy[moved]  # the occluder: one displacement for all its points
        assert np.allclose(shift, shift[0])
        lo, hi = xy[moved].min(axis=0), xy[moved].max(axis=0)
        assert (hi - lo <= 0.6 * 40 + 1e-3).all()  # at most 0.6 of the box each way
        # No original point survives under the occluder, and its points come from outside the box
        # (at most a quarter of its source rectangle lies in it).
        under = np.all((xy[stayed] >= lo) & (xy[stayed] <= hi), axis=1)
        assert not under.any()
        in_box = np.all((source[moved] >= 80) & (source[moved] <= 120), axis=1)
        assert in_box.mean() <= 0.25 + 0.1


def test_occlude_box_caps_the_set_and_gives_up_when_no_source_lies_apart():
    features = _grid_features()
    whole = [0.0, 0.0, 199.0, 199.0]
    assert occlude_box(features["keypoints"], features["descriptors"], whole, features, np.random.default_rng(0),
                       (0.5, 0.5), 10_000, height=200, width=200) is None  # the box is the whole view
    box = [80.0, 80.0, 120.0, 120.0]
    xy, desc = occlude_box(features["keypoints"][:10], features["descriptors"][:10], box, features,
                           np.random.default_rng(0), (0.5, 0.5), 12, height=200, width=200)
    assert len(xy) == 12 and len(desc) == 12


def _objects_boxes_and_frame(record, extractor):
    """(conf, image, view, original features): every instance uncut, 2 random boxes and the whole frame."""
    features = FeatureCache(extractor)(record)
    conf = {"max_keypoints_per_object": 10_000, "mask_augment": False, "random_regions_per_image": 2,
            "random_region_min_keypoints": 8, "whole_frame_probability": 1.0}
    return conf, usable_objects(record, features, conf), WarpPool([record], extractor, seed=1).refresh(0, 0), features


def test_object_pairs_occlude_box_pairs_only_when_asked_never_masks_nor_frames(record, extractor, monkeypatch):
    # Whether an occluder finds a source apart from a large box depends on the detector's
    # key-points, which differ between CPUs; so a spy on occlude_box checks the hook itself:
    # called for every box pair and nothing else, and what it returns is the pair's view b.
    from aircode_server.training import views
    from aircode_server.training.views import WHOLE_FRAME_INDEX

    conf, image, view, _ = _objects_boxes_and_frame(record, extractor)
    calls = []

    def spy(*args, **kwargs):
        out = occlude_box(*args, **kwargs)
        calls.append(out)
        return out

    monkeypatch.setattr(views, "occlude_box", spy)

    def sizes(pairs):
        return [(p.object_index, len(p.positions_a), len(p.positions_b)) for p in pairs]

    plain = object_pairs(0, image, view, np.random.default_rng(0), conf)
    off = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "occlusion_probability": 0.0})
    assert sizes(plain) == sizes(off)  # off: no extra draw, the pairs of a run without the option
    assert not calls
    masks = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "box_probability": 0.0})
    occluded_masks = object_pairs(0, image, view, np.random.default_rng(0),
                                  {**conf, "box_probability": 0.0, "occlusion_probability": 1.0})
    assert len(calls) == sum(p.object_index < 0 and p.object_index != WHOLE_FRAME_INDEX for p in occluded_masks)
    for a, b in zip(masks, occluded_masks):  # masks and frames: never occluded
        if a.object_index >= 0 or a.object_index == WHOLE_FRAME_INDEX:
            assert np.array_equal(a.descriptors_b, b.descriptors_b)
    boxes = {**conf, "box_probability": 1.0}
    occluded = 0
    for seed in range(5):
        before = object_pairs(0, image, view, np.random.default_rng(seed), boxes)
        calls.clear()
        after = object_pairs(0, image, view, np.random.default_rng(seed), {**boxes, "occlusion_probability": 1.0})
        objects = [(a, b) for a, b in zip(before, after) if a.object_index != WHOLE_FRAME_INDEX]
        assert [a.object_index for a, _ in objects] == [b.object_index for _, b in objects]
        assert len(calls) == len(objects)  # one draw per box pair, none for the frame
        for (a, b), hidden in zip(objects, calls):
            assert np.array_equal(a.descriptors_a, b.descriptors_a)  # the original view is untouched
            assert np.abs(b.positions_b).max() <= 1.0 + 1e-5
            if hidden is not None and len(hidden[0]) >= views.view_conf["min_keypoints"]:
                assert np.array_equal(b.descriptors_b, hidden[1])  # the occluded set is view b
                occluded += not (len(a.descriptors_b) == len(b.descriptors_b)
                                 and np.array_equal(a.descriptors_b, b.descriptors_b))
            else:
                assert np.array_equal(a.descriptors_b, b.descriptors_b)  # gave up: the plain pair
    assert occluded > 0


def test_subsample_keypoints_keeps_a_random_subset_of_the_drawn_size():
    rng = np.random.default_rng(0)
    points = np.arange(200, dtype=np.float32).reshape(100, 2)
    descriptors = np.arange(100, dtype=np.float32)[:, None] * np.ones((1, 4), np.float32)
    conf = {"subsample_keypoints": [8, 40], "min_keypoints": 5}
    sizes = []
    for _ in range(200):
        kept_points, kept_descriptors = subsample_keypoints(points, descriptors, rng, conf)
        rows = kept_descriptors[:, 0].astype(int)
        assert np.array_equal(kept_points, points[rows])  # rows stay paired, in their order
        assert np.all(np.diff(rows) > 0)
        sizes.append(len(rows))
    assert min(sizes) >= 8 and max(sizes) <= 40
    assert np.median(sizes) < 24  # log-uniform: sqrt(8 * 40) = 17.9
    # A set already as small as the draw is returned whole; the size never drops below min_keypoints.
    few = subsample_keypoints(points[:6], descriptors[:6], rng, conf)
    assert np.array_equal(few[0], points[:6])
    tiny = subsample_keypoints(points, descriptors, rng, {"subsample_keypoints": [2, 2], "min_keypoints": 5})
    assert len(tiny[0]) == 5


def test_object_pairs_subsample_both_views_only_when_asked_and_never_whole_frames(record, extractor):
    from aircode_server.training.views import WHOLE_FRAME_INDEX

    conf, image, view, features = _objects_boxes_and_frame(record, extractor)
    plain = object_pairs(0, image, view, np.random.default_rng(0), conf)
    again = object_pairs(0, image, view, np.random.default_rng(0), {**conf, "subsample_probability": 0.0})
    # Off: no extra draw, so the pairs are those of a run without the option.
    assert [len(p.positions_b) for p in plain] == [len(p.positions_b) for p in again]
    small = object_pairs(0, image, view, np.random.default_rng(0),
                         {**conf, "subsample_probability": 1.0, "subsample_keypoints": [8, 12]})
    objects = [p for p in small if p.object_index != WHOLE_FRAME_INDEX]
    assert objects and all(len(p.positions_a) <= 12 and len(p.positions_b) <= 12 for p in objects)
    assert any(len(p.positions_a) > 12 for p in plain if p.object_index != WHOLE_FRAME_INDEX)
    frames = [p for p in small if p.object_index == WHOLE_FRAME_INDEX]
    assert frames and len(frames[0].positions_a) > 12  # a whole frame is never cut down
    for pair in objects:  # a subset of the view's key-points, positions still normalised to the box
        assert np.abs(pair.positions_a).max() <= 1.0 + 1e-5 and np.abs(pair.positions_b).max() <= 1.0 + 1e-5
    for rows, cut in ((view.features["descriptors"], objects[0].descriptors_b),
                      (features["descriptors"], objects[0].descriptors_a)):
        assert all(np.any(np.all(rows == row, axis=1)) for row in cut)


def test_validation_pairs_are_neither_subsampled_nor_occluded(record, extractor, tmp_path):
    from aircode_server.training.validate import build_validation_pairs

    conf = {"max_keypoints_per_object": 128}
    for boxes in (False, True):
        plain = build_validation_pairs([record], extractor, cache_dir=tmp_path, view_conf=conf, boxes=boxes)
        for option in ({"subsample_probability": 1.0, "subsample_keypoints": [8, 12]}, {"occlusion_probability": 1.0}):
            asked = build_validation_pairs([record], extractor, cache_dir=tmp_path, view_conf={**conf, **option}, boxes=boxes)
            assert plain and [p.descriptors_b.tolist() for p in plain] == [p.descriptors_b.tolist() for p in asked]


def test_bent_views_bend_their_masks_and_are_cached_with_the_bend(record, extractor, tmp_path):
    bend = {"probability": 1.0, "grid": [3, 3], "amplitude": 0.2}
    pool = WarpPool([record], extractor, seed=1, cache_dir=tmp_path, deformation_conf=bend)
    view = pool.refresh(0, 0)
    assert view.deformation is not None and view.deformation.shape == (4, 4, 2)
    again = WarpPool([record], extractor, seed=1, cache_dir=tmp_path, deformation_conf=bend).refresh(0, 0)
    assert np.array_equal(again.deformation, view.deformation)  # read back from the cache
    assert np.array_equal(again.features["keypoints"], view.features["keypoints"])
    plain = WarpPool([record], extractor, seed=1, cache_dir=tmp_path).refresh(0, 0)
    assert plain.deformation is None and np.allclose(plain.homography, view.homography)  # same warp, unbent
    assert not np.array_equal(plain.features["keypoints"], view.features["keypoints"])
    off = WarpPool([record], extractor, seed=1, deformation_conf={"probability": 0.0}).refresh(0, 0)
    assert off.deformation is None and np.array_equal(off.features["keypoints"], plain.features["keypoints"])
    # The pairs' warped masks are bent as the pixels are: the objects keep their key-points.
    features = FeatureCache(extractor)(record)
    conf = {"max_keypoints_per_object": 10_000, "mask_augment": False, "box_probability": 0.0}
    image = usable_objects(record, features, conf)
    pairs = object_pairs(0, image, view, np.random.default_rng(0), conf)
    unbent = object_pairs(0, image, WarpedView(view.homography, view.features), np.random.default_rng(0), conf)
    assert pairs
    assert sum(len(p.positions_b) for p in pairs) != sum(len(p.positions_b) for p in unbent)


def test_whole_frame_unbent_leaves_out_only_the_frames_of_bent_views(record, extractor):
    from aircode_server.training.views import WHOLE_FRAME_INDEX

    features = FeatureCache(extractor)(record)
    conf = {"max_keypoints_per_object": 128, "whole_frame_probability": 1.0, "whole_frame_unbent": True}
    image = usable_objects(record, features, conf)
    bent = WarpPool([record], extractor, seed=1, deformation_conf={"probability": 1.0}).refresh(0, 0)
    plain = WarpPool([record], extractor, seed=1).refresh(0, 0)
    assert bent.deformation is not None and plain.deformation is None
    bent_pairs = object_pairs(0, image, bent, np.random.default_rng(0), conf)
    plain_pairs = object_pairs(0, image, plain, np.random.default_rng(0), conf)
    assert bent_pairs and all(p.object_index != WHOLE_FRAME_INDEX for p in bent_pairs)  # objects still bend
    assert [p.object_index for p in plain_pairs].count(WHOLE_FRAME_INDEX) == 1  # an unbent view keeps its frame
    off = object_pairs(0, image, bent, np.random.default_rng(0), {**conf, "whole_frame_unbent": False})
    assert [p.object_index for p in off].count(WHOLE_FRAME_INDEX) == 1  # off: the bent frame trains
