"""Training augmentations: homography warps keep masks and points consistent; noise keeps shapes."""

from __future__ import annotations

import numpy as np
import pytest

from aircode_server.training.augment import (
    apply_homography,
    augment_mask,
    check_deformation_conf,
    check_homography_conf,
    deform_image,
    deform_mask,
    deform_points,
    deformation_maps,
    mask_bbox,
    photometric,
    sample_deformation,
    sample_homography,
    tilt_homography,
    warp_image,
    warp_mask,
)


def _blob_mask(height: int = 120, width: int = 160) -> np.ndarray:
    yy, xx = np.mgrid[:height, :width]
    return ((xx - 70) ** 2 / 30**2 + (yy - 60) ** 2 / 22**2) <= 1.0


@pytest.mark.parametrize("seed", range(8))
def test_points_inside_a_mask_map_inside_the_warped_mask(seed):
    rng = np.random.default_rng(seed)
    mask = _blob_mask()
    homography = sample_homography(*mask.shape, rng)
    warped = warp_mask(mask, homography)
    # Interior points (3 px away from the border) so nearest-neighbour rounding cannot flip them.
    import cv2

    interior = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    ys, xs = np.nonzero(interior)
    points = np.stack([xs, ys], axis=1).astype(np.float64)
    mapped, valid = apply_homography(homography, points)
    h, w = mask.shape
    inside_image = valid & (mapped[:, 0] >= 0) & (mapped[:, 0] <= w - 1) & (mapped[:, 1] >= 0) & (mapped[:, 1] <= h - 1)
    cols = np.round(mapped[inside_image, 0]).astype(int)
    rows = np.round(mapped[inside_image, 1]).astype(int)
    assert inside_image.mean() > 0.3
    assert warped[rows, cols].mean() > 0.99
    # And the other way: the warped mask is (almost) all images of original mask pixels.
    wy, wx = np.nonzero(warped)
    back, _ = apply_homography(np.linalg.inv(homography), np.stack([wx, wy], axis=1))
    back_r = np.clip(np.round(back[:, 1]).astype(int), 0, h - 1)
    back_c = np.clip(np.round(back[:, 0]).astype(int), 0, w - 1)
    assert mask[back_r, back_c].mean() > 0.97


def test_image_and_mask_warps_agree():
    rng = np.random.default_rng(5)
    mask = _blob_mask()
    image = np.where(mask, 200, 20).astype(np.uint8)
    homography = sample_homography(*mask.shape, rng)
    warped_image = warp_image(image, homography)
    warped = warp_mask(mask, homography)
    assert warped_image[warped].mean() > 150  # the bright object lands where its mask lands
    assert warped.sum() > 0


@pytest.mark.parametrize("seed", range(10))
def test_homography_keeps_most_of_the_image_in_view(seed):
    rng = np.random.default_rng(seed)
    height, width = 240, 320
    homography = sample_homography(height, width, rng, {"min_visible": 0.6})
    ones = np.ones((height, width), bool)
    warped = warp_mask(ones, homography)
    # The visible fraction of the original image ~ the covered fraction of the output divided by
    # the area scale; check a generous lower bound on the covered part of the output.
    assert warped.mean() > 0.4
    assert not np.allclose(homography, np.eye(3))


def test_homography_fallback_is_identity_when_nothing_fits():
    rng = np.random.default_rng(0)
    homography = sample_homography(100, 100, rng, {"min_visible": 1.01, "max_tries": 3})
    assert np.allclose(homography, np.eye(3))
    with pytest.raises(ValueError, match="unknown augmentation conf"):
        sample_homography(100, 100, rng, {"bogus": 1})


def _axis_ratio(homography: np.ndarray) -> float:
    singular = np.linalg.svd(homography[:2, :2] / homography[2, 2], compute_uv=False)
    return float(singular[0] / singular[1])


def test_tilt_compresses_one_direction_about_the_centre():
    height, width = 240, 320
    tilt = tilt_homography(height, width, 2.0, np.pi / 2)  # along y: heights halve, widths stay
    centre = np.array([[(width - 1) / 2, (height - 1) / 2]])
    assert np.allclose(apply_homography(tilt, centre)[0], centre)
    (x0, y0), (x1, y1) = apply_homography(tilt, np.array([[10.0, 20.0], [110.0, 120.0]]))[0]
    assert np.isclose(x1 - x0, 100.0) and np.isclose(y1 - y0, 50.0)
    assert np.allclose(tilt_homography(height, width, 1.0, 0.7), np.eye(3))


def test_tilted_warps_foreshorten_more_and_keep_the_other_draws():
    height, width = 240, 320
    plain = [sample_homography(height, width, np.random.default_rng(s)) for s in range(40)]
    tilted = [sample_homography(height, width, np.random.default_rng(s), {"max_tilt": 2.0},
                                np.random.default_rng([s, 1])) for s in range(40)]
    assert np.median([_axis_ratio(h) for h in tilted]) > np.median([_axis_ratio(h) for h in plain]) + 0.1
    # With a stream of its own, a tilted draw is the untilted one times the tilt, and the caller's
    # generator is left where an untilted draw leaves it (the bends and noise after it are the same).
    rng_plain, rng_tilted, tilt_rng = np.random.default_rng(3), np.random.default_rng(3), np.random.default_rng(9)
    base = sample_homography(height, width, rng_plain)
    tilted_one = sample_homography(height, width, rng_tilted, {"max_tilt": 2.0}, tilt_rng)
    assert rng_plain.random() == rng_tilted.random()
    again = np.random.default_rng(9)
    log_tilt, angle = again.uniform(0.0, np.log(2.0)), again.uniform(0.0, np.pi)
    expected = tilt_homography(height, width, float(np.exp(log_tilt)), float(angle)) @ base
    assert np.allclose(tilted_one, expected / expected[2, 2])
    # max_tilt 1 draws nothing: the same warp as the built-in conf.
    assert np.allclose(sample_homography(height, width, np.random.default_rng(3), {"max_tilt": 1.0}), base)


@pytest.mark.parametrize("bad", [0.5, float("nan"), "2", True])
def test_homography_conf_refuses_a_bad_tilt_by_name(bad):
    with pytest.raises(ValueError, match="max_tilt"):
        check_homography_conf({"max_tilt": bad})
    with pytest.raises(ValueError, match="max_tilt"):
        sample_homography(100, 100, np.random.default_rng(0), {"max_tilt": bad})


def test_photometric_changes_pixels_but_keeps_shape_and_dtype():
    rng = np.random.default_rng(0)
    image = np.tile(np.linspace(0, 255, 160, dtype=np.uint8), (120, 1))
    out = photometric(image, rng, {"probability": 1.0})
    assert out.shape == image.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - image.astype(int)).mean() > 2
    untouched = photometric(image, rng, {"probability": 0.0})
    assert np.array_equal(untouched, image)
    with pytest.raises(ValueError, match=r"\(120, 160, 3\)"):
        photometric(np.zeros((120, 160, 3), np.uint8), rng)


def test_augment_mask_stays_near_the_object():
    rng = np.random.default_rng(0)
    mask = _blob_mask()
    changed = 0
    for _ in range(20):
        out = augment_mask(mask, rng, {"morph_probability": 1.0, "drop_probability": 1.0})
        assert out.shape == mask.shape and out.dtype == bool
        overlap = (out & mask).sum() / mask.sum()
        assert overlap > 0.4
        changed += int(not np.array_equal(out, mask))
    assert changed == 20
    assert np.array_equal(augment_mask(np.zeros((10, 10), bool), rng), np.zeros((10, 10), bool))


def test_mask_bbox():
    mask = np.zeros((10, 12), bool)
    mask[2:5, 3:9] = True
    assert mask_bbox(mask).tolist() == [3, 2, 8, 4]
    assert mask_bbox(np.zeros((4, 4), bool)) is None
    with pytest.raises(ValueError, match=r"\(2, 3, 4\)"):
        warp_mask(np.zeros((2, 3, 4), bool), np.eye(3))


def test_deformation_off_draws_nothing_and_changes_nothing():
    rng = np.random.default_rng(0)
    assert sample_deformation(120, 160, rng) is None  # default probability 0
    assert rng.random() == np.random.default_rng(0).random()  # no draw was taken
    image = np.arange(120 * 160, dtype=np.uint8).reshape(120, 160)
    assert deform_image(image, None) is image and deform_mask(_blob_mask(), None).sum() == _blob_mask().sum()


@pytest.mark.parametrize("seed", range(4))
def test_a_bend_moves_pixels_masks_and_points_alike(seed):
    rng = np.random.default_rng(seed)
    offsets = sample_deformation(120, 160, rng, {"probability": 1.0, "grid": [3, 6], "amplitude": 0.2})
    cells = offsets.shape[0] - 1
    assert 3 <= cells <= 6 and offsets.shape == (cells + 1, cells + 1, 2)
    assert 0 < np.abs(offsets).max() < 0.2 * 160 / cells * 6  # of the cell's size, not the image's
    mask = _blob_mask()
    image = np.where(mask, 200, 20).astype(np.uint8)
    bent, bent_mask = deform_image(image, offsets), deform_mask(mask, offsets)
    assert np.array_equal(deform_mask(mask, offsets, deformation_maps(offsets, *mask.shape)), bent_mask)
    assert bent.shape == image.shape and bent.dtype == image.dtype
    assert not np.array_equal(bent_mask, mask)  # really bent
    assert bent[bent_mask].mean() > 190  # the bright object lands where its bent mask lands
    assert abs(int(bent_mask.sum()) - int(mask.sum())) < 0.35 * mask.sum()
    # A point of the object's interior lands inside the bent mask.
    import cv2

    interior = cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    ys, xs = np.nonzero(interior)
    moved = deform_points(offsets, np.stack([xs, ys], axis=1), *mask.shape)
    rows = np.clip(np.rint(moved[:, 1]), 0, 119).astype(int)
    cols = np.clip(np.rint(moved[:, 0]), 0, 159).astype(int)
    assert bent_mask[rows, cols].mean() > 0.97


def test_deformation_conf_ranges_name_the_key():
    for bad, word in (({"probability": 1.5}, "probability"), ({"grid": [4, 2]}, "grid"), ({"amplitude": -1}, "amplitude")):
        with pytest.raises(ValueError, match=word):
            check_deformation_conf(bad)
    with pytest.raises(ValueError, match="unknown"):
        check_deformation_conf({"strength": 1})
