"""Augmentations of the AirCode training recipe: homography warp, photometric noise, mask noise.

The warped view of a training image is ``warp_image(photometric(image))`` with a random
homography from ``sample_homography``; its instance masks are ``augment_mask(warp_mask(mask))``.
Optionally (``deformation_conf``, off by default) the warped view is also bent by a smooth random
displacement field (``sample_deformation``), the same field moving its pixels and its masks.
Homographies map original pixel coordinates (x, y) to warped ones, OpenCV convention, with
pixel centres at integer coordinates (what ``cv2.warpPerspective`` uses).
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

homography_conf: dict[str, Any] = {
    "scale_range": (0.75, 1.25),  # isotropic zoom about the image centre (view distance change)
    "max_rotation_deg": 25.0,  # in-plane camera roll
    "perspective": 0.15,  # max corner displacement for the perspective part, fraction of min(H, W)
    "max_translation": 0.12,  # max shift per axis, fraction of the image size
    # Foreshortening (ASIFT's tilt; 1 = off, no random draw): the view is also compressed by a tilt t
    # drawn log-uniformly from [1, max_tilt] along a uniformly drawn direction, about the image centre,
    # as a plane seen obliquely is shortened along one axis (t = 1 / cos of the viewing angle).
    "max_tilt": 1.0,
    "min_visible": 0.6,  # fraction of the original image that must stay inside the warped view
    "max_tries": 50,  # rejection-sampling tries, shrinking the magnitudes after each failure
}

photometric_conf: dict[str, Any] = {
    "brightness": 0.2,  # max additive brightness change, fraction of 255
    "contrast": 0.3,  # contrast factor drawn from [1 - c, 1 + c] around the image mean
    "gaussian_noise": 8.0,  # max std of additive Gaussian noise, grey levels
    "speckle_noise": 0.05,  # max std of multiplicative (speckle) noise
    "shade_strength": (-0.5, 0.7),  # additive shade transparency range (negative = brighten)
    "shade_ellipses": 12,  # max ellipses making up the shade pattern
    "motion_blur": 7,  # max motion-blur kernel length in pixels (odd)
    "probability": 0.5,  # each effect is applied independently with this probability
}

# A non-rigid bend on top of the homography (off by default, probability 0): a smooth random
# displacement field, as a walking person's limbs or a deforming object move between frames while
# a homography moves a plane. Its (g + 1) x (g + 1) control offsets (g drawn per view from
# ``grid``) are normal with std ``amplitude`` times a control cell's size, upsampled bicubically.
deformation_conf: dict[str, Any] = {
    "probability": 0.0,  # chance a warped view is bent (0 = off, no random draw)
    "grid": (3, 8),  # control cells per side, drawn uniformly per view (few = broad bends, many = local)
    "amplitude": 0.07,  # offset std as a fraction of a control cell's width / height
}

mask_conf: dict[str, Any] = {
    "morph_probability": 0.5,  # chance to erode or dilate (a loose / tight segmentation)
    "max_morph_kernel": 9,  # largest (odd) structuring element size in pixels
    "drop_probability": 0.4,  # chance to zero random blocks (a segmentation with holes)
    "max_blocks": 3,  # most dropped blocks per mask
    "block_fraction": (0.1, 0.3),  # block side as a fraction of the mask's box side
}


def _merge(defaults: dict[str, Any], conf: dict[str, Any] | None) -> dict[str, Any]:
    conf = conf or {}
    unknown = set(conf) - set(defaults)
    if unknown:
        raise ValueError(f"unknown augmentation conf keys {sorted(unknown)}; known: {sorted(defaults)}")
    return {**defaults, **conf}


# ----------------------------------------------------------------------------- homography


def _visible_fraction(homography: np.ndarray, height: int, width: int, grid: int = 24) -> float:
    """Fraction of a grid over the original image that lands inside the warped image."""
    xs = (np.arange(grid) + 0.5) * width / grid - 0.5
    ys = (np.arange(grid) + 0.5) * height / grid - 0.5
    points = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    mapped, valid = apply_homography(homography, points)
    inside = valid & (mapped[:, 0] >= 0) & (mapped[:, 0] <= width - 1) & (mapped[:, 1] >= 0) & (mapped[:, 1] <= height - 1)
    return float(inside.mean())


def _compose(height: int, width: int, rng: np.random.Generator, conf: dict[str, Any], magnitude: float) -> np.ndarray:
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    # Perspective: move the four corners independently, then fit the homography to them.
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], dtype=np.float32)
    shift = conf["perspective"] * magnitude * min(height, width)
    moved = corners + rng.uniform(-shift, shift, size=(4, 2)).astype(np.float32)
    perspective = cv2.getPerspectiveTransform(corners, moved).astype(np.float64)

    low, high = conf["scale_range"]
    log_scale = rng.uniform(math.log(low), math.log(high)) * magnitude
    scale = math.exp(log_scale)
    angle = math.radians(rng.uniform(-1.0, 1.0) * conf["max_rotation_deg"] * magnitude)
    cos, sin = math.cos(angle) * scale, math.sin(angle) * scale
    similarity = np.array(
        [[cos, -sin, cx - cos * cx + sin * cy], [sin, cos, cy - sin * cx - cos * cy], [0.0, 0.0, 1.0]]
    )
    tx, ty = rng.uniform(-1.0, 1.0, size=2) * conf["max_translation"] * magnitude * np.array([width, height])
    translation = np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])
    homography = translation @ similarity @ perspective
    return homography / homography[2, 2]


def tilt_homography(height: int, width: int, tilt: float, angle: float) -> np.ndarray:
    """(3, 3) affine map compressing the image by ``tilt`` (>= 1) along the direction ``angle``
    (radians from the x axis) about its centre: R(angle) diag(1 / tilt, 1) R(-angle)."""
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    cos, sin = math.cos(angle), math.sin(angle)
    rotation = np.array([[cos, -sin], [sin, cos]])
    linear = rotation @ np.diag([1.0 / float(tilt), 1.0]) @ rotation.T
    centre = np.array([cx, cy])
    out = np.eye(3)
    out[:2, :2] = linear
    out[:2, 2] = centre - linear @ centre
    return out


def check_homography_conf(conf: dict[str, Any] | None) -> dict[str, Any]:
    """The merged homography conf; ValueError naming a bad ``max_tilt``."""
    merged = _merge(homography_conf, conf)
    tilt = merged["max_tilt"]
    if isinstance(tilt, bool) or not isinstance(tilt, (int, float)) or not math.isfinite(tilt) or tilt < 1.0:
        raise ValueError(f"homography max_tilt must be a number >= 1 (1 = no tilt), got {tilt!r}")
    return merged


def sample_homography(
    height: int, width: int, rng: np.random.Generator, conf: dict[str, Any] | None = None,
    tilt_rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Random (3, 3) float64 homography original -> warped that keeps most of the image in view.

    Draws perspective + rotation + scale + translation; rejects draws that fold the image
    (a corner behind the camera) or keep less than ``min_visible`` of it, shrinking the
    magnitudes by 10% per failure; falls back to the identity. With ``max_tilt`` > 1 the view is
    then foreshortened (``tilt_homography``); its tilt and direction are drawn once, from
    ``tilt_rng`` when given (so the other draws are those of an untilted conf), and the tilt
    shrinks with the other magnitudes.
    """
    conf = check_homography_conf(conf)
    log_tilt = angle = 0.0
    if conf["max_tilt"] > 1.0:
        source = rng if tilt_rng is None else tilt_rng
        log_tilt = float(source.uniform(0.0, math.log(conf["max_tilt"])))
        angle = float(source.uniform(0.0, math.pi))
    magnitude = 1.0
    for _ in range(int(conf["max_tries"])):
        homography = _compose(height, width, rng, conf, magnitude)
        if log_tilt > 0.0:
            homography = tilt_homography(height, width, math.exp(log_tilt * magnitude), angle) @ homography  # affine: H[2] kept
        corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], dtype=np.float64)
        _, valid = apply_homography(homography, corners)
        if valid.all() and _visible_fraction(homography, height, width) >= conf["min_visible"]:
            return homography
        magnitude *= 0.9
    return np.eye(3)


def apply_homography(homography: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map (n, 2) [x, y] points; returns (mapped (n, 2) float64, valid (n,) bool: in front)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    homogeneous = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ homography.T
    w = homogeneous[:, 2]
    valid = w > 1e-8
    mapped = homogeneous[:, :2] / np.where(valid, w, 1.0)[:, None]
    return mapped, valid


def warp_image(image: np.ndarray, homography: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
    """Warp an image to the view of ``homography``; size (width, height) defaults to the input's."""
    height, width = image.shape[:2]
    size = size or (width, height)
    return cv2.warpPerspective(image, homography, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def warp_mask(mask: np.ndarray, homography: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
    """Warp an (H, W) bool mask with nearest-neighbour sampling -> (H', W') bool."""
    if mask.ndim != 2:
        raise ValueError(f"mask has shape {mask.shape}, expected (H, W)")
    height, width = mask.shape
    size = size or (width, height)
    warped = cv2.warpPerspective(mask.astype(np.uint8), homography, size, flags=cv2.INTER_NEAREST, borderValue=0)
    return warped.astype(bool)


# ----------------------------------------------------------------------------- deformation


def check_deformation_conf(conf: dict[str, Any] | None) -> dict[str, Any]:
    """``deformation_conf`` merged with ``conf``, ranges checked (ValueError naming the key)."""
    conf = _merge(deformation_conf, conf)
    if not 0.0 <= float(conf["probability"]) <= 1.0:
        raise ValueError(f"deformation probability must lie in [0, 1], got {conf['probability']}")
    low, high = (int(v) for v in conf["grid"])
    if not 1 <= low <= high:
        raise ValueError(f"deformation grid needs 1 <= low <= high, got {list(conf['grid'])}")
    if not float(conf["amplitude"]) >= 0.0:
        raise ValueError(f"deformation amplitude must be >= 0, got {conf['amplitude']}")
    return conf


def sample_deformation(
    height: int, width: int, rng: np.random.Generator, conf: dict[str, Any] | None = None
) -> np.ndarray | None:
    """Random control offsets ((g + 1, g + 1, 2) float32 pixels, [dx, dy]) of a bend, or None
    (drawn with ``probability``; probability 0 draws nothing from ``rng``)."""
    conf = check_deformation_conf(conf)
    if not conf["probability"] > 0 or rng.random() >= conf["probability"]:
        return None
    low, high = (int(v) for v in conf["grid"])
    cells = int(rng.integers(low, high + 1))
    scale = float(conf["amplitude"]) * np.array([width / cells, height / cells])
    return (rng.standard_normal((cells + 1, cells + 1, 2)) * scale).astype(np.float32)


def _displacement(offsets: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 2) [dx, dy] of a bend at every pixel: its control offsets upsampled bicubically."""
    return cv2.resize(np.asarray(offsets, np.float32), (width, height), interpolation=cv2.INTER_CUBIC)


def deformation_maps(offsets: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Backward maps of a bend: output pixel (x, y) samples its input at (map_x, map_y).
    Computing them costs ~20x a mask's remap: compute once per view, pass to ``deform_mask``."""
    field = _displacement(offsets, height, width)
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    return xs + field[..., 0], ys + field[..., 1]


def deform_image(image: np.ndarray, offsets: np.ndarray | None) -> np.ndarray:
    """Bend an image by ``sample_deformation``'s offsets (None = unchanged); size kept."""
    if offsets is None:
        return image
    map_x, map_y = deformation_maps(offsets, *image.shape[:2])
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def deform_mask(
    mask: np.ndarray, offsets: np.ndarray | None, maps: tuple[np.ndarray, np.ndarray] | None = None
) -> np.ndarray:
    """Bend an (H, W) bool mask as ``deform_image`` bends its image (nearest neighbour);
    ``maps`` = ``deformation_maps(offsets, H, W)`` when the caller has them already."""
    if offsets is None:
        return mask
    map_x, map_y = maps if maps is not None else deformation_maps(offsets, *mask.shape)
    return cv2.remap(mask.astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST, borderValue=0).astype(bool)


def deform_points(offsets: np.ndarray | None, points: np.ndarray, height: int, width: int) -> np.ndarray:
    """Where (n, 2) [x, y] points of the unbent image land in the bent one: the p with
    p + field(p) = point, by fixed-point iteration (the field is smooth and small)."""
    points = np.asarray(points, np.float64).reshape(-1, 2)
    if offsets is None:
        return points
    field = _displacement(offsets, height, width)
    moved = points.copy()
    for _ in range(5):
        cols = np.clip(np.rint(moved[:, 0]), 0, width - 1).astype(int)
        rows = np.clip(np.rint(moved[:, 1]), 0, height - 1).astype(int)
        moved = points - field[rows, cols]
    return moved


# ----------------------------------------------------------------------------- photometric


def _shade(image: np.ndarray, rng: np.random.Generator, conf: dict[str, Any]) -> np.ndarray:
    height, width = image.shape
    pattern = np.zeros((height, width), dtype=np.uint8)
    for _ in range(int(rng.integers(1, conf["shade_ellipses"] + 1))):
        axes = (int(rng.integers(width // 20 + 1, width // 3 + 2)), int(rng.integers(height // 20 + 1, height // 3 + 2)))
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        cv2.ellipse(pattern, centre, axes, float(rng.uniform(0, 180)), 0, 360, 255, -1)
    kernel = int(rng.integers(width // 8, width // 3 + 1)) | 1
    blurred = cv2.GaussianBlur(pattern.astype(np.float32) / 255.0, (kernel, kernel), 0)
    transparency = rng.uniform(*conf["shade_strength"])
    return image * (1.0 - transparency * blurred)


def _motion_blur(image: np.ndarray, rng: np.random.Generator, conf: dict[str, Any]) -> np.ndarray:
    length = int(rng.integers(1, max(conf["motion_blur"] // 2, 1) + 1)) * 2 + 1
    kernel = np.zeros((length, length), dtype=np.float32)
    kernel[length // 2, :] = 1.0
    rotation = cv2.getRotationMatrix2D(((length - 1) / 2.0, (length - 1) / 2.0), float(rng.uniform(0, 180)), 1.0)
    kernel = cv2.warpAffine(kernel, rotation, (length, length))
    kernel /= max(float(kernel.sum()), 1e-6)
    return cv2.filter2D(image, -1, kernel)


def photometric(image: np.ndarray, rng: np.random.Generator, conf: dict[str, Any] | None = None) -> np.ndarray:
    """Brightness, contrast, Gaussian + speckle noise, shade and motion blur on a gray uint8 image."""
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"photometric expects a gray (H, W) uint8 image, got shape {image.shape} dtype {image.dtype}")
    conf = _merge(photometric_conf, conf)
    p = conf["probability"]
    out = image.astype(np.float32)
    if rng.random() < p:
        out = out + rng.uniform(-1.0, 1.0) * conf["brightness"] * 255.0
    if rng.random() < p:
        mean = float(out.mean())
        out = (out - mean) * rng.uniform(1.0 - conf["contrast"], 1.0 + conf["contrast"]) + mean
    if rng.random() < p:
        out = _shade(out, rng, conf)
    if rng.random() < p:
        out = _motion_blur(out, rng, conf)
    if rng.random() < p:
        out = out + rng.normal(0.0, rng.uniform(0.0, conf["gaussian_noise"]), size=out.shape).astype(np.float32)
    if rng.random() < p:
        out = out * (1.0 + rng.normal(0.0, rng.uniform(0.0, conf["speckle_noise"]), size=out.shape).astype(np.float32))
    return np.clip(out, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- masks


def mask_bbox(mask: np.ndarray) -> np.ndarray | None:
    """Tight [x0, y0, x1, y1] float32 box of a bool mask (pixel centres), None when empty."""
    ys = np.flatnonzero(mask.any(axis=1))
    if len(ys) == 0:
        return None
    xs = np.flatnonzero(mask.any(axis=0))
    return np.array([xs[0], ys[0], xs[-1], ys[-1]], dtype=np.float32)


def augment_mask(mask: np.ndarray, rng: np.random.Generator, conf: dict[str, Any] | None = None) -> np.ndarray:
    """Mimic a bad segmentation: erode or dilate, then zero a few random blocks."""
    conf = _merge(mask_conf, conf)
    box = mask_bbox(mask)
    if box is None:
        return mask
    out = mask.astype(np.uint8)
    if rng.random() < conf["morph_probability"]:
        size = int(rng.integers(1, max(conf["max_morph_kernel"] // 2, 1) + 1)) * 2 + 1
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
        out = cv2.erode(out, kernel) if rng.random() < 0.5 else cv2.dilate(out, kernel)
    if rng.random() < conf["drop_probability"]:
        x0, y0, x1, y1 = box
        box_w, box_h = x1 - x0 + 1, y1 - y0 + 1
        for _ in range(int(rng.integers(1, conf["max_blocks"] + 1))):
            bw = max(int(box_w * rng.uniform(*conf["block_fraction"])), 1)
            bh = max(int(box_h * rng.uniform(*conf["block_fraction"])), 1)
            bx = int(rng.uniform(x0, max(x1 - bw + 1, x0 + 1)))
            by = int(rng.uniform(y0, max(y1 - bh + 1, y0 + 1)))
            out[by : by + bh, bx : bx + bw] = 0
    return out.astype(bool)
