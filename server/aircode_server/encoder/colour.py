"""An object's colour, fused into its AirCode descriptor (opt-in: AIRCODE_OBJECT_COLOUR).

AirCode sees gray key-points only (SIFT on the gray image, RootSIFT descriptors and positions), so two
people in differently coloured clothes that walk alike can look the same to it. An object's colour
descriptor C is the square root of the rg-chromaticity histogram (r = R / S, g = G / S, S = R + G + B;
COLOUR_BINS x COLOUR_BINS bins) of its region's pixels (its mask or polygon where it has one, else its
box) that are bright enough for a stable chromaticity (S >= MIN_INTENSITY_SUM), L2-normalised; a
region with no such pixel, or a gray frame, gets the flat histogram. Chromaticity drops intensity, so
a shadow or a brighter frame changes it little; a camera's white balance, or another light's hue, does.

With weight w the stored descriptor keeps its length (the store's dim):

    D = [sqrt(1 - w) * normalize(A[:dim - COLOUR_DIM]),  sqrt(w) * C]

so two objects score (1 - w) a + w c, a their AirCode similarity on the first dim - COLOUR_DIM entries
of A (the whitened output weighs every entry alike, and 64 of 2,048 is 3 % of it), c their colour's
(the Bhattacharyya coefficient of the two histograms).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

COLOUR_BINS = 8
COLOUR_DIM = COLOUR_BINS * COLOUR_BINS
MIN_INTENSITY_SUM = 60  # R + G + B below this: too dark for a stable chromaticity


# The match threshold of the colour descriptors alone: the best-F1 threshold of C on the real tracks of
# OpenCV's vtest.avi (bench/pseudo_tracks.py, validation, not an eval set; its mean over d = 1, 3, 5, 10;
# bench/colour_cue.py, README "Colour"; 0.9785 with grey-world balancing, so one constant serves both).
# The default min_score with colour weight w is (1 - w) x AirCode's + w x this (colour_threshold).
COLOUR_THRESHOLD = 0.9778


def colour_threshold(aircode_threshold: float, weight: float) -> float:
    """The match threshold of descriptors fused at ``weight``: the two thresholds mixed as the scores are."""
    weight = check_colour_weight(weight)
    return (1.0 - weight) * float(aircode_threshold) + weight * COLOUR_THRESHOLD


def check_colour_weight(weight: float) -> float:
    """``weight`` as a float in [0, 1); raise ValueError otherwise (1 would drop AirCode)."""
    try:
        value = float(weight)
    except (TypeError, ValueError):
        raise ValueError(f"colour weight must be a number in [0, 1), got {weight!r}") from None
    if not (math.isfinite(value) and 0.0 <= value < 1.0):
        raise ValueError(f"colour weight must lie in [0, 1), got {weight!r}")
    return value


def flat_colour() -> np.ndarray:
    return np.full(COLOUR_DIM, 1.0 / math.sqrt(COLOUR_DIM), np.float32)


def grey_world_gains(rgb: np.ndarray) -> np.ndarray | None:
    """Per-channel gains that make the frame's mean colour gray (grey-world colour constancy): the
    mean of the three channel means over each channel's mean. A camera's white balance scales the
    channels, and these gains undo it; None for a gray image."""
    if rgb.ndim != 3 or rgb.shape[2] < 3:
        return None
    means = np.maximum(rgb[..., :3].mean(axis=(0, 1), dtype=np.float64), 1.0)  # no float copy of the frame
    return (means.mean() / means).astype(np.float32)


def colour_descriptor(rgb: np.ndarray, inside: Any, gains: np.ndarray | None = None) -> np.ndarray:
    """C of the pixels of ``rgb`` ((H, W, 3) uint8, RGB order) that ``inside`` selects (region_pixels:
    an (H, W) bool mask or a box's (rows, cols) slices), each channel first scaled by ``gains``
    (grey_world_gains of the frame) when given; a gray image ((H, W)) or a region with no pixel
    bright enough gets the flat histogram."""
    if rgb.ndim != 3 or rgb.shape[2] < 3:
        return flat_colour()
    pixels = rgb[..., :3][inside].reshape(-1, 3).astype(np.float32)
    if gains is not None:
        pixels *= np.asarray(gains, np.float32)
    total = pixels.sum(axis=1)
    bright = total >= MIN_INTENSITY_SUM
    if not bright.any():
        return flat_colour()
    pixels, total = pixels[bright], total[bright]
    r = np.minimum((pixels[:, 0] / total * COLOUR_BINS).astype(np.int64), COLOUR_BINS - 1)
    g = np.minimum((pixels[:, 1] / total * COLOUR_BINS).astype(np.int64), COLOUR_BINS - 1)
    counts = np.bincount(r * COLOUR_BINS + g, minlength=COLOUR_DIM).astype(np.float64)
    return np.sqrt(counts / counts.sum()).astype(np.float32)


def region_pixels(bbox: list[float], mask: np.ndarray | None, height: int, width: int) -> np.ndarray | tuple[slice, slice]:
    """A region's pixels, as an index into an (H, W) image: its (H, W) bool mask, else the (rows, cols)
    slices of the pixels whose centres lie in its box (no frame-sized mask per box)."""
    if mask is not None:
        return np.asarray(mask, bool)
    x0, y0, x1, y1 = bbox
    # Pixel (r, c) has its centre at (c, r) and covers [c - 0.5, c + 0.5].
    cols = slice(max(0, math.ceil(x0 - 0.5)), min(width, math.floor(x1 - 0.5) + 1))
    rows = slice(max(0, math.ceil(y0 - 0.5)), min(height, math.floor(y1 - 0.5) + 1))
    return rows, cols


def fuse_colour(descriptors: np.ndarray, colours: np.ndarray, weight: float) -> np.ndarray:
    """(M, dim) unit AirCode rows and (M, COLOUR_DIM) unit colour rows -> (M, dim) unit rows,
    the module's D; weight 0 returns ``descriptors`` unchanged."""
    weight = check_colour_weight(weight)
    descriptors = np.asarray(descriptors, np.float32)
    if weight == 0.0 or descriptors.shape[0] == 0:
        return descriptors
    dim = descriptors.shape[1]
    if dim <= COLOUR_DIM:
        raise ValueError(f"descriptors of {dim} values leave no room for {COLOUR_DIM} colour entries")
    colours = np.asarray(colours, np.float32)
    if colours.shape != (descriptors.shape[0], COLOUR_DIM):
        raise ValueError(f"colours have shape {colours.shape}, expected ({descriptors.shape[0]}, {COLOUR_DIM})")
    head = descriptors[:, : dim - COLOUR_DIM]
    head = head / np.maximum(np.linalg.norm(head, axis=1, keepdims=True), 1e-12)
    out = np.empty_like(descriptors)
    out[:, : dim - COLOUR_DIM] = math.sqrt(1.0 - weight) * head
    out[:, dim - COLOUR_DIM :] = math.sqrt(weight) * colours
    return out
