"""Object regions of a frame: clip boxes, rasterise polygons, pick the key-points inside.

A region is a wire ``Region`` (pydantic) or a dict with exactly one of
    bbox:    [x0, y0, x1, y1] pixels
    polygon: [[x, y], ...] pixels (>= 3 vertices)
    mask:    (H, W) bool array of the frame size (for evaluation / training with masks)
and optional ``label`` and ``track_id``. Pixel centres are at integer coordinates, so the
image covers [0, W] x [0, H] as a box and pixel (r, c) holds the point (c, r).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .keypoints import canonical_scale

# Strongest key-points the service encodes per region, a region-less frame included (attention
# is O(n^2)); config.Settings repeats it as a literal so that loading settings imports no torch.
MAX_KEYPOINTS_PER_OBJECT = 512

# Regional pooling of a region-less frame (as R-MAC pools CNN regions, Tolias et al. 2016): the
# frame's key-point set and its subsets in n x n grids of boxes are encoded alone, and the frame's
# descriptor is the normalised sum. A place seen from elsewhere shares parts of the frame, not all
# of it, and a part's descriptor survives what the rest of the frame changes. (n, box size as a
# fraction of the frame's width and height); chosen on validation frames against crops of their
# warped views of 0.5-1 and of 0.3-0.6 of their size (bench/frame_pooling_validation.py, docs/TRAINING.md).
FRAME_POOLING_GRIDS: tuple[tuple[int, float], ...] = ((2, 0.7), (3, 0.4))

# Image scales of a region-less frame (Radenovic et al.'s multi-scale descriptor): key-points are
# detected again on the frame resized by each scale (positions mapped back to its pixels), each
# scale's set gets the pooled frame descriptor, and the frame's descriptor is the normalised sum
# over scales. A place seen nearer or farther shows its parts at another size; SIFT on a smaller
# image keeps the coarse structure a zoomed view shares. The first scale is the frame itself.
# Chosen on validation frames (stage 32: 1, 0.71, 0.5 gained +0.003 / +0.083 frame AP under the
# 0.5-1 / 0.3-0.6 crops against the frame alone, and 0.35 after them +0.001 / +0.010 more;
# bench/frame_pooling_validation.py --frame-scales, docs/TRAINING.md).
FRAME_SCALES: tuple[float, ...] = (1.0, 0.71, 0.5, 0.35)

# Image scales of an object (a region a client sends), as of a region-less frame: its key-points
# inside the region are cut again from the frame's key-points detected on the frame resized by each
# scale, each scale's set is encoded on its own, and the object's descriptor is the normalised sum
# over the scales where it keeps at least min_keypoints (the first scale decides whether it has a
# descriptor at all). A tracked object seen nearer or farther, or blurred by motion, keeps its
# coarse structure at the smaller scales. Chosen on the trainer's validation objects (stage 33:
# mean AP of masks, boxes and both bent 0.885 at scale 1, +0.033 with 0.71, +0.041 with 0.5 too and
# +0.043 with 0.35 as well; bench/object_scales_validation.py, docs/TRAINING.md). (1,) = the region
# alone, the encoding before stage 33 and the one the bare weights id names.
OBJECT_SCALES: tuple[float, ...] = (1.0, 0.71, 0.5, 0.35)

# Key-point options of an object (a frame posted with regions), per backend: overrides of the
# extractor's conf for the key-points regions are cut from, at every object scale. A frame posted
# without regions keeps the extractor's own conf. SIFT: weaker key-points too (contrast threshold
# 0.02, OpenCV's default 0.04) and no cap on their number per frame (2048 otherwise), so a small or
# weakly textured object has more key-points to describe it, and fewer objects are too poor to
# describe at all; a well textured one keeps its max_keypoints_per_object strongest, the same as
# before. Chosen on the trainer's validation objects at the four object scales (stage 34: mean AP of
# masks, boxes and both bent 0.9375 -> 0.9461 over seeds 1234, 1, 2, every set gaining; the cap
# alone +0.0002; bench/keypoint_conf_validation.py, docs/TRAINING.md). {} = the extractor's conf,
# the encoding before stage 34.
OBJECT_KEYPOINT_CONF: dict[str, dict[str, Any]] = {"sift": {"contrast_threshold": 0.02, "max_keypoints": -1}}

# Strongest key-points an object (a region a client sends) keeps, at every object scale: as many as
# the weights were trained and validated with (the training view's max_keypoints_per_object, 128),
# not the 512 a region-less frame keeps. A large object's 128 strongest describe it better than its
# 512 strongest do for weights that never saw such sets, and cost a sixteenth of the attention.
# Chosen on the trainer's validation objects at the served scales and key-points (stage 35: mean AP
# of masks, boxes and both bent 0.9318 at 512 -> 0.9412 at 256 -> 0.9461 at 128 over seeds 1234, 1,
# 2, every set gaining; bench/keypoint_conf_validation.py --max-keypoints-per-object,
# docs/TRAINING.md). MAX_KEYPOINTS_PER_OBJECT = the encoding before stage 35.
OBJECT_MAX_KEYPOINTS = 128
# Whether the box regions of one frame share out the key-points where two of them partly overlap
# (owned_keypoints: each goes to the box it lies deeper in), as the service describes them. Two people
# side by side have overlapping detector boxes, and each box otherwise describes its neighbour's half
# of the overlap too. Chosen on the trainer's validation objects at the served scales and key-points
# (docs/TRAINING.md, "After stage 35, fourth round"; bench/keypoint_conf_validation.py --box-ownership).
BOX_KEYPOINT_OWNERSHIP = True

OUTSIDE_IMAGE = "region lies outside the image"
EMPTY_MASK = "region mask covers no pixel of the image"


@dataclass
class RegionSpec:
    index: int  # position of the region in the request (0 for the whole-frame default)
    bbox: list[float]  # [x0, y0, x1, y1] clipped to the image
    mask: np.ndarray | None  # (H, W) bool, None for box-only regions
    label: str | None = None
    track_id: int | None = None
    skip_reason: str | None = None  # set when the region cannot be encoded at all


def _get(region: Any, key: str) -> Any:
    if isinstance(region, dict):
        return region.get(key)
    return getattr(region, key, None)


def _clip_box(box: list[float], height: int, width: int) -> list[float]:
    x0, y0, x1, y1 = (float(v) for v in box)
    return [min(max(x0, 0.0), width), min(max(y0, 0.0), height), min(max(x1, 0.0), width), min(max(y1, 0.0), height)]


def _mask_box(mask: np.ndarray) -> list[float] | None:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return None
    # Pixel (r, c) covers [c - 0.5, c + 0.5]; clip so the box stays inside [0, W] x [0, H].
    h, w = mask.shape
    return _clip_box([cols[0] - 0.5, rows[0] - 0.5, cols[-1] + 0.5, rows[-1] + 0.5], h, w)


def _polygon_mask(polygon: Any, height: int, width: int) -> np.ndarray:
    points = np.asarray(polygon, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or points.shape[0] < 3:
        raise ValueError(f"polygon has shape {points.shape}, expected (n >= 3, 2)")
    shift = 4  # sub-pixel vertices: OpenCV takes fixed-point coordinates with 4 fractional bits
    fixed = np.round(points * (1 << shift)).astype(np.int32)
    canvas = np.zeros((height, width), np.uint8)
    cv2.fillPoly(canvas, [fixed], 1, lineType=cv2.LINE_8, shift=shift)
    return canvas.astype(bool)


def prepare_regions(regions: list[Any] | None, height: int, width: int) -> list[RegionSpec]:
    """Turn request regions into RegionSpecs for an (height, width) frame.

    None means "the whole frame is one object" (index 0); an empty list means no objects.
    Regions that cannot be encoded come back with ``skip_reason`` set instead of raising,
    so one bad region does not fail the frame.
    """
    height, width = int(height), int(width)
    if height <= 0 or width <= 0:
        raise ValueError(f"frame size must be positive, got height={height}, width={width}")
    if regions is None:
        return [RegionSpec(index=0, bbox=[0.0, 0.0, float(width), float(height)], mask=None)]
    specs = []
    for index, region in enumerate(regions):
        bbox, polygon, mask = _get(region, "bbox"), _get(region, "polygon"), _get(region, "mask")
        given = sum(v is not None for v in (bbox, polygon, mask))
        if given != 1:
            raise ValueError(f"region {index} needs exactly one of 'bbox', 'polygon' or 'mask', got {given}")
        spec = RegionSpec(index=index, bbox=[0.0, 0.0, 0.0, 0.0], mask=None,
                          label=_get(region, "label"), track_id=_get(region, "track_id"))
        if bbox is not None:
            if len(bbox) != 4:
                raise ValueError(f"region {index} bbox has {len(bbox)} values, expected 4 [x0, y0, x1, y1]")
            if not (bbox[2] > bbox[0] and bbox[3] > bbox[1]):
                raise ValueError(f"region {index} bbox must have x1 > x0 and y1 > y0, got {list(bbox)}")
            spec.bbox = _clip_box(bbox, height, width)
            if not (spec.bbox[2] > spec.bbox[0] and spec.bbox[3] > spec.bbox[1]):
                spec.skip_reason = OUTSIDE_IMAGE
        else:
            if polygon is not None:
                spec.mask = _polygon_mask(polygon, height, width)
                reason = OUTSIDE_IMAGE
            else:
                mask = np.asarray(mask)
                if mask.shape != (height, width):
                    raise ValueError(f"region {index} mask has shape {mask.shape}, expected ({height}, {width})")
                spec.mask = mask.astype(bool)
                reason = EMPTY_MASK
            box = _mask_box(spec.mask)
            if box is None:
                spec.skip_reason = reason
            elif polygon is not None:
                # The vertices bound the object more exactly than the rasterised pixels do.
                points = np.asarray(polygon, dtype=np.float64)
                spec.bbox = _clip_box([*points.min(axis=0), *points.max(axis=0)], height, width)
            else:
                spec.bbox = box
        specs.append(spec)
    return specs


def keypoints_in_region(keypoints: np.ndarray, spec: RegionSpec) -> np.ndarray:
    """Indices (int64, ascending) of the (N, 2) [x, y] key-points that lie inside the region."""
    keypoints = np.asarray(keypoints)
    if keypoints.ndim != 2 or keypoints.shape[1] != 2:
        raise ValueError(f"keypoints have shape {keypoints.shape}, expected (N, 2)")
    if spec.skip_reason is not None or keypoints.shape[0] == 0:
        return np.zeros((0,), np.int64)
    x, y = keypoints[:, 0], keypoints[:, 1]
    x0, y0, x1, y1 = spec.bbox
    inside = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    if spec.mask is not None:
        h, w = spec.mask.shape
        cols = np.clip(np.round(x).astype(np.int64), 0, w - 1)
        rows = np.clip(np.round(y).astype(np.int64), 0, h - 1)
        inside &= spec.mask[rows, cols]
    return np.flatnonzero(inside).astype(np.int64)


def _centrality(points: np.ndarray, bbox: list[float]) -> np.ndarray:
    """max(|dx| / half-width, |dy| / half-height) of (n, 2) pixel points: 0 at the box centre, 1 on its edge."""
    x0, y0, x1, y1 = (float(v) for v in bbox)
    half = np.maximum(np.array([(x1 - x0) / 2, (y1 - y0) / 2]), 0.5)
    return np.abs((np.asarray(points, np.float64) - [(x0 + x1) / 2, (y0 + y1) / 2]) / half).max(axis=1)


def _contains(outer: list[float], inner: list[float]) -> bool:
    return outer[0] <= inner[0] and outer[1] <= inner[1] and outer[2] >= inner[2] and outer[3] >= inner[3]


def owned_keypoints(
    keypoints: np.ndarray, inside: np.ndarray, bbox: list[float], others: list[list[float]], min_keypoints: int = 1,
) -> np.ndarray:
    """``inside`` (indices into the (N, 2) ``keypoints`` of a box region ``bbox``) less those that lie
    more centrally in one of ``others``, the boxes posted with it, that partly overlap it.

    Two boxes of one frame that partly overlap (people side by side) would otherwise both describe
    the key-points of the overlap; each such key-point goes to the box it lies deeper in (the smaller
    max(|dx| / half-width, |dy| / half-height)), a tie to both. A box nested in the other, or holding
    it, shares everything: a bag on a person keeps its key-points, and so does the person. A box
    left with fewer than ``min_keypoints`` keeps all of ``inside``: sharing never makes a region
    too poor to describe."""
    inside = np.asarray(inside, np.int64)
    if inside.size == 0:
        return inside
    points = np.asarray(keypoints)[inside]
    depth = _centrality(points, bbox)
    keep = np.ones(inside.size, bool)
    for other in others:
        if _contains(bbox, other) or _contains(other, bbox):
            continue
        keep &= ~(_centrality(points, other) < depth)
    return inside[keep] if int(keep.sum()) >= min_keypoints else inside


def kept_keypoints(
    features: dict[str, np.ndarray], spec: RegionSpec, cap: int, others: list[list[float]] | None = None,
    min_keypoints: int = 1,
) -> np.ndarray:
    """Indices of an extractor's key-points (``features``, rows by descending score) that a region's
    set keeps: those inside ``spec``, less those it shares out to ``others`` (owned_keypoints, with
    ``min_keypoints``), then the strongest ``cap`` (in index order) when there are more."""
    inside = keypoints_in_region(features["keypoints"], spec)
    if others:
        inside = owned_keypoints(features["keypoints"], inside, spec.bbox, others, min_keypoints)
    if inside.size > cap:
        strongest = np.argsort(-features["scores"][inside], kind="stable")[:cap]
        inside = np.sort(inside[strongest])
    return inside


def box_neighbours(specs: list[RegionSpec], boxed: list[bool] | None = None) -> list[list[list[float]]]:
    """For each of ``specs`` (the regions of one frame) the boxes of the other box regions posted with
    it, owned_keypoints' ``others``; [] for a mask or polygon region, which keeps every key-point
    inside it and takes none from a box, and for a region that cannot be described. ``boxed``: which
    regions are boxes (default: those without a mask)."""
    boxed = [s.mask is None for s in specs] if boxed is None else list(boxed)
    usable = [b and s.skip_reason is None for s, b in zip(specs, boxed)]
    boxes = [(i, list(s.bbox)) for i, s in enumerate(specs) if usable[i]]
    return [[b for j, b in boxes if j != i] if usable[i] else [] for i in range(len(specs))]


def normalize_positions(keypoints: np.ndarray, bbox: list[float]) -> np.ndarray:
    """(n, 2) pixel [x, y] -> (n, 2) float32 in [-1, 1], origin at the box centre, per-axis half-size = 1."""
    keypoints = np.asarray(keypoints, dtype=np.float32)
    if keypoints.ndim != 2 or keypoints.shape[1] != 2:
        raise ValueError(f"keypoints have shape {keypoints.shape}, expected (n, 2)")
    x0, y0, x1, y1 = (float(v) for v in bbox)
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2], np.float32)
    # A degenerate (one-pixel) box would divide by ~0; half a pixel is the finest real extent.
    half = np.maximum(np.array([(x1 - x0) / 2, (y1 - y0) / 2], np.float32), 0.5)
    return np.clip((keypoints - centre) / half, -1.0, 1.0).astype(np.float32)


def check_frame_pooling(grids: Any) -> tuple[tuple[int, float], ...]:
    """Validate frame-pooling grids [(n >= 1, size in (0, 1]), ...] -> a tuple of tuples."""
    out = []
    for item in grids or ():
        n, size = item
        if int(n) != n or int(n) < 1 or not 0.0 < float(size) <= 1.0:
            raise ValueError(f"frame pooling grid {item!r}: need (n >= 1, box size in (0, 1])")
        out.append((int(n), float(size)))
    return tuple(out)


def check_frame_scales(scales: Any, what: str = "frame") -> tuple[Any, ...]:
    """Validate image scales of a region-less frame (or, ``what`` "object", of a region) -> a
    tuple: 1 first (the image itself), then distinct values in (0, 1) or tilts (sx, sy) with both in
    (0, 1] and not both 1 (the image resized by sx across and sy down); () or (1,) = the image alone."""
    out = tuple(canonical_scale(v) for v in (scales or (1.0,)))
    if out[0] != 1.0:
        raise ValueError(f"{what} scales {scales_json(out)}: the first must be 1 (the image itself)")

    def valid(v: Any) -> bool:
        if isinstance(v, tuple):
            return all(0.0 < f <= 1.0 for f in v)
        return 0.0 < v < 1.0

    if any(not valid(v) for v in out[1:]) or len(set(out)) != len(out):
        raise ValueError(f"{what} scales {scales_json(out)}: after the first, need distinct values in (0, 1) or tilts [sx, sy] in (0, 1]")
    return out


def scale_key(v: Any) -> str:
    """One image scale as written in keys and on the command line: ``0.71``, a tilt ``0.71x1``."""
    return "x".join(f"{float(f):g}" for f in v) if isinstance(v, tuple) else f"{float(v):g}"


def parse_scale(text: str) -> Any:
    """A command line's image scale: ``0.71`` -> 0.71, a tilt ``SXxSY`` (``0.5x1``) -> (0.5, 1.0); else ValueError."""
    try:
        return canonical_scale(tuple(float(f) for f in text.split("x")) if "x" in text else float(text))
    except ValueError:
        raise ValueError(f"not a scale or a tilt SXxSY: {text!r}") from None


def scales_json(scales: Any) -> list:
    """Image scales as JSON writes them: numbers, a tilt as [sx, sy]."""
    return [list(v) if isinstance(v, tuple) else v for v in (canonical_scale(v) for v in scales)]


def object_scales_key(scales: Any) -> str:
    """Image scales in a few characters, ``1,0.71,0.5`` (a tilt ``0.71x1``): how stored encodings and model cards name them."""
    return ",".join(scale_key(canonical_scale(v)) for v in scales)


def keypoint_conf_key(conf: dict[str, Any] | None) -> str:
    """Key-point conf overrides in a few characters, ``contrast_threshold:0.02,max_keypoints:-1``
    (sorted by name): how stored encodings and model cards name them; "" for none."""

    def value(v: Any) -> str:
        return f"{v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)

    return ",".join(f"{k}:{value(v)}" for k, v in sorted((conf or {}).items()))


def parse_keypoint_conf(text: str) -> dict[str, Any]:
    """A command line's key-point conf overrides, ``'{"contrast_threshold": 0.02}'`` -> a dict (a
    JSON object; its keys are checked where an extractor is built), else an argparse error."""
    import argparse
    import json

    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"need a JSON object of key-point conf keys, got {text}")
    return value


def object_encoding_key(scales: Any, keypoint_conf: dict[str, Any] | None = None) -> str:
    """An object encoding's key on a model card's ``object_scales`` thresholds: its image scales,
    ``1,0.71,0.5``, then ``;`` and its key-point conf overrides when it has any."""
    extra = keypoint_conf_key(keypoint_conf)
    return object_scales_key(scales) + (f";{extra}" if extra else "")


def object_encoding(
    scales: tuple[float, ...], keypoint_conf: dict[str, Any] | None = None, max_keypoints: int = MAX_KEYPOINTS_PER_OBJECT,
    box_ownership: bool = False, colour: float = 0.0, colour_grey_world: bool = False,
) -> str | None:
    """How an object (a sent region) is described beyond the weights:
    ``objects:scales=1,0.71;keypoints=contrast_threshold:0.02,max_keypoints:-1;cap=128;boxes=owned;colour=0.3``
    (each part only when it differs from the region alone at scale 1 on the extractor's conf, cut at
    MAX_KEYPOINTS_PER_OBJECT key-points, boxes not sharing out their overlaps, no colour; a colour taken
    after grey-world balancing reads ``colour=0.3,grey-world``), or None for that plain encoding, which
    the bare weights id has always named."""
    parts = [] if tuple(scales) == (1.0,) else [f"scales={object_scales_key(scales)}"]
    if keypoint_conf:
        parts.append(f"keypoints={keypoint_conf_key(keypoint_conf)}")
    if int(max_keypoints) != MAX_KEYPOINTS_PER_OBJECT:
        parts.append(f"cap={int(max_keypoints)}")
    if box_ownership:
        parts.append("boxes=owned")
    if colour:
        parts.append(f"colour={float(colour):g}" + (",grey-world" if colour_grey_world else ""))
    return f"objects:{';'.join(parts)}" if parts else None


def frame_encoding(scales: tuple[float, ...], grids: tuple[tuple[int, float], ...]) -> str:
    """How a region-less frame is described, in a few characters: its image scales and pooling
    boxes, e.g. ``frames:scales=1,0.71;pool=2x2@0.7,3x3@0.4``. The weights id does not say it
    (the same file serves other AIRCODE_FRAME_SCALES / AIRCODE_FRAME_POOLING), so the store keeps
    it beside the id of a frame's descriptor."""
    pool = ",".join(f"{n}x{n}@{size:g}" for n, size in grids) or "none"
    return f"frames:scales={object_scales_key(scales)};pool={pool}"


def describe_frame_pooling(grids: tuple[tuple[int, float], ...]) -> str:
    """Words for model cards: how a whole frame's descriptor is made from ``grids``."""
    if not grids:
        return "one set per frame, no pooling"
    boxes = " and ".join(f"{n}x{n} boxes of {size:g}" for n, size in grids)
    return f"the normalised sum over the frame and its {boxes} of its width and height"


def frame_pooling_sets(
    positions: np.ndarray,
    descriptors: np.ndarray,
    grids: tuple[tuple[int, float], ...] = FRAME_POOLING_GRIDS,
    min_keypoints: int = 5,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The key-point sets whose unit descriptors sum to a whole frame's pooled descriptor.

    ``positions`` (n, 2) are the frame's kept key-points normalised to the frame ([-1, 1]), as
    ``normalize_positions`` gives them for the full-frame box. Returns the frame's own set first,
    then for each (g, size) of ``grids`` the g x g boxes ``size`` of the frame's width and height
    (centres evenly spaced, outer boxes touching the borders, row by row), each with the frame's
    key-points inside it, positions renormalised to the box. Boxes holding fewer than
    ``min_keypoints`` are left out; ``grids`` empty = the frame alone (no pooling).
    """
    positions = np.asarray(positions, np.float32)
    descriptors = np.asarray(descriptors)
    sets = [(positions, descriptors)]
    for g, size in grids:
        centres = np.linspace(-1.0 + size, 1.0 - size, g) if g > 1 else np.zeros(1)
        for cy in centres:
            for cx in centres:
                inside = (np.abs(positions[:, 0] - cx) <= size) & (np.abs(positions[:, 1] - cy) <= size)
                if int(inside.sum()) < min_keypoints:
                    continue
                local = np.clip((positions[inside] - np.array([cx, cy], np.float32)) / np.float32(size), -1.0, 1.0)
                sets.append((local.astype(np.float32), descriptors[inside]))
    return sets


def frame_pooling_parts(
    sets: list[tuple[np.ndarray, np.ndarray]],
    whole_frame: list[bool],
    grids: tuple[tuple[int, float], ...] = FRAME_POOLING_GRIDS,
    min_keypoints: int = 5,
) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[int]]:
    """Expand the sets flagged as whole frames into their ``frame_pooling_sets`` -> (parts to
    encode, parts per input set); ``pool_descriptors`` of the parts' descriptors by those counts
    gives one descriptor per input set. No grids = every set as it is."""
    if len(whole_frame) != len(sets):
        raise ValueError(f"whole_frame has {len(whole_frame)} flags for {len(sets)} sets")
    parts, groups = [], []
    for (positions, descriptors), frame in zip(sets, whole_frame):
        pieces = frame_pooling_sets(positions, descriptors, grids, min_keypoints) if frame and grids else [(positions, descriptors)]
        parts.extend(pieces)
        groups.append(len(pieces))
    return parts, groups


def pool_descriptors(descriptors: np.ndarray, groups: list[int]) -> np.ndarray:
    """(M, D) unit descriptors of consecutive groups of ``groups[i]`` rows -> (len(groups), D):
    each group's normalised sum (a group of one row is that row)."""
    out = np.zeros((len(groups), descriptors.shape[1]), np.float32)
    start = 0
    for i, count in enumerate(groups):
        if count == 1:
            out[i] = descriptors[start]
        else:
            total = descriptors[start : start + count].sum(axis=0, dtype=np.float64)
            out[i] = total / max(float(np.linalg.norm(total)), 1e-12)
        start += count
    return out


def pool_with_extras(rows: np.ndarray, extras: np.ndarray, owners: list[int]) -> np.ndarray:
    """(n, D) unit rows and (m, D) unit extras, extra j belonging to row ``owners[j]`` -> (n, D):
    each row's normalised sum with its extras (``pool_descriptors``; a row without any as it is).
    A frame's descriptors at its other image scales are its extras."""
    if not len(owners):
        return np.asarray(rows, np.float32)
    owner_of = np.concatenate([np.arange(len(rows)), np.asarray(owners, int)])
    order = np.argsort(owner_of, kind="stable")  # each row, then its extras
    counts = np.bincount(owner_of, minlength=len(rows))
    return pool_descriptors(np.concatenate([rows, extras])[order], counts.tolist())


def pool_over_scales(per_scale: list[np.ndarray]) -> np.ndarray:
    """[(n, D) unit rows, one array per image scale, row i the same frame in each] -> (n, D):
    each frame's normalised sum over its scales (``pool_with_extras``, the first array the rows)."""
    rows, *others = per_scale
    extras = np.concatenate(others) if others else np.asarray(rows)[:0]
    return pool_with_extras(rows, extras, np.tile(np.arange(len(rows)), len(others)).tolist())
