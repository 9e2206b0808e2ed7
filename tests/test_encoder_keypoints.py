"""Key-point extractors: RootSIFT on a real image, SuperPoint layout/loading, bad input."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from aircode_server.encoder.errors import WeightsError
from aircode_server.encoder.keypoints import ScaledExtractor, build_keypoint_extractor, extract_at_scale
from aircode_server.encoder.superpoint import SuperPoint, load_superpoint

COCO = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "coco128" / "images" / "train2017"
PUBLIC_SUPERPOINT_KEYS = [
    f"{name}.{kind}"
    for name in ["conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b",
                 "convPa", "convPb", "convDa", "convDb"]
    for kind in ["weight", "bias"]
]


def _real_gray() -> np.ndarray:
    path = COCO / "000000000009.jpg"
    if not path.is_file():
        pytest.skip(f"dataset image {path} not available")
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)


def test_sift_gives_rootsift_on_real_image():
    gray = _real_gray()
    extractor = build_keypoint_extractor("sift")
    assert extractor.name == "sift" and extractor.descriptor_dim == 128
    out = extractor(gray)
    n = out["keypoints"].shape[0]
    assert 100 < n <= 2048
    assert out["keypoints"].shape == (n, 2) and out["keypoints"].dtype == np.float32
    assert out["descriptors"].shape == (n, 128) and out["descriptors"].dtype == np.float32
    assert out["scores"].shape == (n,)
    assert np.all(out["descriptors"] >= 0)
    np.testing.assert_allclose(np.linalg.norm(out["descriptors"], axis=1), 1.0, atol=1e-5)
    assert np.all(np.diff(out["scores"]) <= 0), "rows come sorted by descending response"
    h, w = gray.shape
    assert np.all((out["keypoints"] >= -0.5) & (out["keypoints"] <= [w, h]))
    # RootSIFT is sqrt(L1-normalised SIFT): squaring gives back an L1-normalised histogram.
    np.testing.assert_allclose((out["descriptors"] ** 2).sum(axis=1), 1.0, atol=1e-5)


def test_sift_cap_keeps_strongest():
    gray = _real_gray()
    full = build_keypoint_extractor("sift", max_keypoints=-1)(gray)
    capped = build_keypoint_extractor("sift", max_keypoints=50)(gray)
    assert capped["keypoints"].shape == (50, 2)
    np.testing.assert_allclose(capped["scores"], np.sort(full["scores"])[::-1][:50])


def test_upright_sift_ignores_the_orientation_and_keeps_each_point_once():
    gray = _real_gray()
    oriented = build_keypoint_extractor("sift", max_keypoints=-1)
    upright = build_keypoint_extractor("sift", max_keypoints=-1, upright=True)
    # Only a setting away from its default enters conf: the default's caches and names are unchanged.
    assert "upright" not in oriented.conf and "upright" not in build_keypoint_extractor("sift", upright=False).conf
    assert upright.conf["upright"] is True
    a, b = oriented(gray), upright(gray)
    # OpenCV copies a point once per extra orientation; upright keeps one per place and scale.
    places = {tuple(p) for p in a["keypoints"].tolist()}
    assert b["keypoints"].shape[0] < a["keypoints"].shape[0]
    assert {tuple(p) for p in b["keypoints"].tolist()} == places
    assert np.all(np.diff(b["scores"]) <= 0)
    np.testing.assert_allclose(np.linalg.norm(b["descriptors"], axis=1), 1.0, atol=1e-5)
    # Turning the image by 90 degrees turns oriented SIFT's descriptors with it, not upright ones:
    # matched against the unturned image's, far fewer upright descriptors find their own point.
    turned = np.ascontiguousarray(np.rot90(gray))

    def own_matches(extractor) -> float:
        x, y = extractor(gray), extractor(turned)
        h = gray.shape[1] - 1  # np.rot90 (counter-clockwise): (x, y) -> (y, W - 1 - x)
        moved = np.stack([x["keypoints"][:, 1], h - x["keypoints"][:, 0]], axis=1)
        near = np.linalg.norm(moved[:, None] - y["keypoints"][None], axis=2) < 1.0
        best = (x["descriptors"] @ y["descriptors"].T).argmax(axis=1)
        has = near.any(axis=1)
        return float(near[np.arange(len(best)), best][has].mean())

    assert own_matches(oriented) > 0.5 > own_matches(upright)
    with pytest.raises(ValueError, match="upright must be a bool"):
        build_keypoint_extractor("sift", upright="yes")


def test_sift_on_blank_image_returns_empty_arrays():
    out = build_keypoint_extractor("sift")(np.full((64, 64), 127, np.uint8))
    assert out["keypoints"].shape == (0, 2) and out["descriptors"].shape == (0, 128)


@pytest.mark.parametrize(
    "image, message",
    [
        (np.zeros((32, 32, 3), np.uint8), r"shape \(32, 32, 3\), expected \(H, W\)"),
        (np.zeros((32, 32), np.float32), "dtype float32, expected uint8"),
        (np.zeros((4, 32), np.uint8), r"shape \(4, 32\), expected H and W >= 8"),
    ],
)
def test_bad_gray_images(image, message):
    with pytest.raises(ValueError, match=message):
        build_keypoint_extractor("sift")(image)


def test_unknown_backend_and_conf_key():
    with pytest.raises(ValueError, match="unknown key-points backend 'orb'"):
        build_keypoint_extractor("orb")
    with pytest.raises(ValueError, match=r"unknown sift conf keys \['nms'\].*'upright'"):
        build_keypoint_extractor("sift", nms=3)
    with pytest.raises(WeightsError, match="weights_path"):
        build_keypoint_extractor("superpoint")


def test_superpoint_has_public_state_dict_layout():
    state = SuperPoint().state_dict()
    assert sorted(state) == sorted(PUBLIC_SUPERPOINT_KEYS)
    assert tuple(state["convPb.weight"].shape) == (65, 256, 1, 1)
    assert tuple(state["convDb.weight"].shape) == (256, 256, 1, 1)
    assert tuple(state["conv1a.weight"].shape) == (64, 1, 3, 3)


def test_superpoint_extractor_loads_state_dict(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "superpoint_v1.pth"
    torch.save(SuperPoint().state_dict(), path)
    # Random weights give near-uniform probabilities (~1/65), so a threshold below that detects.
    extractor = build_keypoint_extractor("superpoint", weights_path=path, keypoint_threshold=0.001, max_keypoints=300)
    assert extractor.descriptor_dim == 256
    rng = np.random.default_rng(0)
    gray = rng.integers(0, 256, size=(100, 130), dtype=np.uint8)
    out = extractor(gray)
    n = out["keypoints"].shape[0]
    assert 0 < n <= 300
    assert out["descriptors"].shape == (n, 256) and out["scores"].shape == (n,)
    np.testing.assert_allclose(np.linalg.norm(out["descriptors"], axis=1), 1.0, atol=1e-5)
    assert np.all(np.diff(out["scores"]) <= 0)
    # Border removal: nothing within 4 px of the (cell-aligned) score-map border.
    assert out["keypoints"][:, 0].min() >= 4 and out["keypoints"][:, 1].min() >= 4
    assert out["keypoints"][:, 0].max() < 128 - 4 and out["keypoints"][:, 1].max() < 96 - 4
    # NMS radius 4: no two key-points closer than 4 px in both axes.
    kp = out["keypoints"]
    close = (np.abs(kp[:, None] - kp[None]) <= 4).all(-1)
    assert close.sum() == n


def test_superpoint_descriptor_sampling_hits_cell_centres():
    torch.manual_seed(0)
    model = SuperPoint().eval()
    descriptor_map = torch.nn.functional.normalize(torch.randn(256, 3, 4), dim=0)
    # Cell (row 1, col 2) has its centre at pixel (x = 8*2 + 3.5, y = 8*1 + 3.5).
    sampled = model.sample_descriptors(torch.tensor([[19.5, 11.5]]), descriptor_map)
    torch.testing.assert_close(sampled[0], descriptor_map[:, 1, 2])


def test_superpoint_rejects_wrong_layout(tmp_path):
    state = SuperPoint().state_dict()
    state["extra.weight"] = torch.zeros(1)
    del state["convDb.bias"]
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(WeightsError, match=r"missing keys \['convDb.bias'\], unexpected keys \['extra.weight'\]"):
        load_superpoint(path)
    with pytest.raises(WeightsError, match="does not exist"):
        load_superpoint(tmp_path / "nope.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    with pytest.raises(WeightsError, match="could not be read"):
        load_superpoint(tmp_path / "junk.pth")


def test_superpoint_bad_image_shape():
    with pytest.raises(ValueError, match=r"image has shape \(1, 3, 32, 32\), expected \(B, 1, H, W\)"):
        SuperPoint()({"image": torch.zeros(1, 3, 32, 32)})


def test_extract_at_scale_maps_keypoints_back_to_the_image():
    """A frame twice the size of a real image (each pixel a 2x2 block) resized by 0.5 is that
    image again, so its key-points are the image's, in the big frame's pixel centres."""
    small = _real_gray()
    big = np.repeat(np.repeat(small, 2, axis=0), 2, axis=1)
    sift = build_keypoint_extractor("sift", max_keypoints=300)
    direct = sift(small)
    scaled = extract_at_scale(sift, big, 0.5)
    np.testing.assert_allclose(scaled["keypoints"], (direct["keypoints"] + 0.5) * 2 - 0.5, atol=1e-4)
    np.testing.assert_array_equal(scaled["descriptors"], direct["descriptors"])
    np.testing.assert_array_equal(extract_at_scale(sift, small, 1.0)["keypoints"], direct["keypoints"])
    assert extract_at_scale(sift, small[:12, :12], 0.5)["keypoints"].shape == (0, 2)  # 6 px: too small
    with pytest.raises(ValueError, match="scale must lie"):
        extract_at_scale(sift, small, 1.5)
    wrapped = ScaledExtractor(sift, 0.5)
    assert wrapped.conf == {**sift.conf, "image_scale": 0.5} and ScaledExtractor(sift, 1.0).conf == sift.conf
    np.testing.assert_array_equal(wrapped(big)["keypoints"], scaled["keypoints"])


def test_a_tilted_scale_resizes_one_axis_and_maps_keypoints_back():
    """A frame twice as wide as a real image (each pixel a 1x2 block) tilted by (0.5, 1) is that image
    again: its key-points are the image's, x mapped back to the wide frame's pixel centres, y unchanged."""
    small = _real_gray()
    wide = np.repeat(small, 2, axis=1)
    sift = build_keypoint_extractor("sift", max_keypoints=300)
    direct = sift(small)
    tilted = extract_at_scale(sift, wide, (0.5, 1.0))
    np.testing.assert_allclose(tilted["keypoints"][:, 0], (direct["keypoints"][:, 0] + 0.5) * 2 - 0.5, atol=1e-4)
    np.testing.assert_allclose(tilted["keypoints"][:, 1], direct["keypoints"][:, 1], atol=1e-4)
    np.testing.assert_array_equal(tilted["descriptors"], direct["descriptors"])
    # (s, s) is the number s; (1, 1) the image itself.
    np.testing.assert_array_equal(extract_at_scale(sift, wide, (0.5, 0.5))["keypoints"], extract_at_scale(sift, wide, 0.5)["keypoints"])
    np.testing.assert_array_equal(extract_at_scale(sift, small, (1.0, 1.0))["keypoints"], direct["keypoints"])
    with pytest.raises(ValueError, match="scale must lie"):
        extract_at_scale(sift, small, (0.5, 1.5))
    with pytest.raises(ValueError, match="a pair"):
        extract_at_scale(sift, small, (0.5, 0.5, 0.5))
    wrapped = ScaledExtractor(sift, (0.5, 1.0))
    assert wrapped.conf == {**sift.conf, "image_scale": (0.5, 1.0)} and ScaledExtractor(sift, (0.5, 0.5)).scale == 0.5
    np.testing.assert_array_equal(wrapped(wide)["keypoints"], tilted["keypoints"])
