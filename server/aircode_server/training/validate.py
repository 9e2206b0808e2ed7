"""Held-out validation for training: revisit average precision between original and warped views.

Each validation image gets fixed, seeded warped views (same homography, photometric and
mask noise every time), so the numbers of two checkpoints are comparable. All objects of
all validation images are compared: S = A B^T with A the original-view descriptors and B
the warped-view ones; the pair (i, j) is positive when i == j (the same object).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import time
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np
import torch

from ..encoder.aircode import AirCode, AirCodeInference
from ..encoder.regions import (
    FRAME_POOLING_GRIDS,
    MAX_KEYPOINTS_PER_OBJECT,
    OBJECT_SCALES,
    check_frame_scales,
    describe_frame_pooling,
    frame_pooling_parts,
    pool_descriptors,
)
from ..encoder.weights import as_stored, save_weights
from .data import ImageRecord
from .views import (
    FeatureCache,
    ObjectPair,
    WarpPool,
    object_pairs,
    usable_objects,
    whole_frame_pair,
)

logger = logging.getLogger("aircode_server.training")

validation_conf: dict[str, Any] = {
    "seed": 1234,  # fixes the validation warps; keep it apart from the training seed
    "views_per_image": 1,  # warped views per validation image
    "max_images": None,  # cap on validation images (None = all), first ones in file order
    "batch_objects": 64,  # key-point sets per forward pass when encoding
    "mask_augment": True,  # noisy warped-view masks, as a detector would give
    "box_regions": True,  # also measure with every object given by its box (box_ap), as detectors send
    # Also measure whole frames (frame_ap), the region a relocalization query sends: each image
    # against a seeded random crop of frame_crop of its warped view (another photo of the place),
    # cut as the service cuts a region-less frame (its strongest frame_max_keypoints).
    "frame_regions": True,
    "frame_max_keypoints": MAX_KEYPOINTS_PER_OBJECT,
    "frame_crop": [0.5, 1.0],
    # Whole frames are scored pooled over these grids of boxes, as the service encodes a
    # region-less frame (EncoderPipeline.frame_pooling); () = one set per frame.
    "frame_pooling": FRAME_POOLING_GRIDS,
    # Also measure the objects against warped views that are bent as well (bent_ap by mask,
    # bent_box_ap by box): a smooth random displacement field on top of the homography
    # (augment.deformation_conf, here on every view), as a walking person or a deforming object
    # moves between two frames of a track, which a homography cannot show. Whole frames are not
    # bent: a place does not deform between two visits.
    "bent_regions": True,
    "bent_deformation": {"probability": 1.0},
    # Also measure the boxes beside their neighbours (neighbour_box_ap): every object by its box
    # and up to neighbour_boxes_per_image boxes of an object's size moved by 30-70 % of it, sharing
    # up to 70 % of their key-points with any object (the training neighbour boxes,
    # views.neighbour_regions), each its own object in both views, so a box and its neighbour are
    # a negative pair that shares key-points, as the detector boxes of two people side by side.
    "neighbour_regions": True,
    "neighbour_boxes_per_image": 3,
}


class ValidationSets(NamedTuple):
    """The validation pairs by kind of region; ``score_validation(model, *sets)`` scores them."""

    masks: list[ObjectPair]
    boxes: list[ObjectPair]
    frames: list[ObjectPair]
    bent_masks: list[ObjectPair]
    bent_boxes: list[ObjectPair]
    neighbour_boxes: list[ObjectPair]


class SharedViews:
    """The key-points and the fixed warped views (generation 0 of each slot) of validation
    images, computed once and handed to every set built from them: the mask, box, frame and
    neighbour-box sets read the same views, as do the bent masks and the bent boxes."""

    def __init__(self) -> None:
        self.features: dict[int, Any] = {}
        self.views: dict[tuple[int, int], Any] = {}


def build_validation_pairs(
    records: list[ImageRecord],
    extractor: Callable[[np.ndarray], dict[str, np.ndarray]],
    *,
    cache_dir: str | Path | None = None,
    view_conf: dict[str, Any] | None = None,
    conf: dict[str, Any] | None = None,
    boxes: bool = False,
    frames: bool = False,
    bent: bool = False,
    neighbours: bool = False,
    shared: SharedViews | None = None,
) -> list[ObjectPair]:
    """Object pairs (original view, fixed warped view) of every usable validation object.

    boxes=True gives every object by its box (in both views) instead of its mask; the warps
    and noise are the same, so the two sets differ only in the region type. frames=True
    gives one whole-frame pair per image instead (views.whole_frame_pair with the
    ``frame_max_keypoints`` and ``frame_crop`` of ``conf``), also for images without objects.
    bent=True bends the warped views as well (``conf["bent_deformation"]``); the trainer's validation
    bends objects only (a place does not deform between two visits), and frames=True with bent=True
    is for fitting (``aircode-db whiten-frames --bent-seeds``: parallax moves a place's points locally).
    neighbours=True gives every object by its box followed by up to ``neighbour_boxes_per_image``
    neighbour boxes per image (views.neighbour_regions; object_index -1, -2, ...), unbent.
    ``shared`` (build_validation_sets) reuses the key-points and views of an earlier call with
    the same records, conf and ``bent``: the same pairs, computed once.
    """
    if boxes and frames:
        raise ValueError("give boxes=True or frames=True, not both")
    if neighbours and (frames or bent):
        raise ValueError("neighbour boxes are validated unbent and beside objects; give neighbours=True alone or with boxes=True")
    conf = {**validation_conf, **(conf or {})}
    if conf["max_images"] is not None:
        records = records[: int(conf["max_images"])]
    view_conf = {
        **(view_conf or {}),
        "max_objects_per_image": None,
        "mask_augment": bool(conf["mask_augment"]),
        "box_probability": 1.0 if boxes or neighbours else 0.0,
        # Only the annotated instances, as they are: random or neighbour training boxes, whole frames, moved box
        # backgrounds, key-point subsampling, occluders or two-sided frame crops would change the set
        # with a training option and make validation figures of two runs incomparable.
        "random_regions_per_image": 0,
        "neighbour_regions_per_image": int(conf["neighbour_boxes_per_image"]) if neighbours else 0,
        "box_context_shift": 0.0,
        "subsample_probability": 0.0,
        "occlusion_probability": 0.0,
        "whole_frame_probability": 0.0,
        "whole_frame_max_keypoints": int(conf["frame_max_keypoints"]),
        "whole_frame_crop": [float(v) for v in conf["frame_crop"]],
        "whole_frame_crop_both": False,
    }
    features = FeatureCache(extractor, cache_dir)
    pool = WarpPool(records, extractor, views_per_image=int(conf["views_per_image"]), seed=int(conf["seed"]), cache_dir=cache_dir,
                    deformation_conf=dict(conf["bent_deformation"]) if bent else None)
    shared = shared if shared is not None else SharedViews()
    pairs: list[ObjectPair] = []
    for index, record in enumerate(records):
        if index not in shared.features:
            shared.features[index] = features(record)
        image = usable_objects(record, shared.features[index], view_conf)
        if not image.object_indices and not frames:
            continue
        for slot in range(int(conf["views_per_image"])):
            if (index, slot) not in shared.views:
                shared.views[(index, slot)] = pool.refresh(index, slot)  # generation 0: every build's view
            view = shared.views[(index, slot)]
            rng = np.random.default_rng([int(conf["seed"]), index, slot])
            if frames:
                frame = whole_frame_pair(index, image, view, view_conf, rng)
                pairs.extend([frame] if frame is not None else [])
            else:
                pairs.extend(object_pairs(index, image, view, rng, view_conf))
    return pairs


def build_validation_sets(
    records: list[ImageRecord],
    extractor: Callable[[np.ndarray], dict[str, np.ndarray]],
    *,
    cache_dir: str | Path | None = None,
    view_conf: dict[str, Any] | None = None,
    conf: dict[str, Any] | None = None,
) -> ValidationSets:
    """The mask, box, whole-frame, bent-mask, bent-box and neighbour-box pairs of the validation
    images; all but the masks empty where ``conf`` turns them off (``box_regions``,
    ``frame_regions``, ``bent_regions``: bent boxes need both, ``neighbour_regions``: neighbour
    boxes need boxes) or when there are fewer than 2 mask pairs (no validation)."""
    full = {**validation_conf, **(conf or {})}
    # Each set is built as build_validation_pairs builds it alone; the unbent sets share their
    # key-points and views, as do the two bent ones (their originals are the unbent ones').
    unbent_views, bent_views = SharedViews(), SharedViews()
    bent_views.features = unbent_views.features
    build = {"cache_dir": cache_dir, "view_conf": view_conf, "conf": conf}
    pairs = build_validation_pairs(records, extractor, shared=unbent_views, **build)
    if len(pairs) < 2:
        return ValidationSets(pairs, [], [], [], [], [])
    boxes = build_validation_pairs(records, extractor, boxes=True, shared=unbent_views, **build) if full["box_regions"] else []
    frames = build_validation_pairs(records, extractor, frames=True, shared=unbent_views, **build) if full["frame_regions"] else []
    bent = build_validation_pairs(records, extractor, bent=True, shared=bent_views, **build) if full["bent_regions"] else []
    bent_boxes = (build_validation_pairs(records, extractor, boxes=True, bent=True, shared=bent_views, **build)
                  if full["bent_regions"] and full["box_regions"] else [])
    neighbour_boxes = (build_validation_pairs(records, extractor, neighbours=True, shared=unbent_views, **build)
                       if full["neighbour_regions"] and full["box_regions"] else [])
    return ValidationSets(pairs, boxes, frames, bent, bent_boxes, neighbour_boxes)


def score_validation(
    model: AirCode,
    pairs: list[ObjectPair],
    box_pairs: Sequence[ObjectPair] = (),
    frame_pairs: Sequence[ObjectPair] = (),
    bent_pairs: Sequence[ObjectPair] = (),
    bent_box_pairs: Sequence[ObjectPair] = (),
    neighbour_box_pairs: Sequence[ObjectPair] = (),
    batch_objects: int = 64,
) -> dict[str, Any]:
    """Validation figures of ``model`` as it is: the mask pairs' metrics, ``box_*``,
    ``frame_*``, ``bent_*``, ``bent_box_*`` and ``neighbour_box_*`` ones, and ``selection``,
    the mean AP over the kinds of region the server receives (masks, boxes, whole frames;
    objects also bent, boxes also beside overlapping neighbours), so weights are picked for all
    of them."""
    metrics: dict[str, Any] = evaluate_model(model, pairs, batch_objects)
    aps = [metrics["ap"]]
    kinds = (("box", box_pairs), ("frame", frame_pairs), ("bent", bent_pairs), ("bent_box", bent_box_pairs),
             ("neighbour_box", neighbour_box_pairs))
    for kind, extra_pairs in kinds:
        if len(extra_pairs) >= 2:
            extra = evaluate_model(model, extra_pairs, batch_objects)
            kept = ("ap", "best_f1", "threshold", "recall_at_1", "num_objects")
            metrics.update({f"{kind}_{k}": v for k, v in extra.items() if k in kept})
            aps.append(metrics[f"{kind}_ap"])
    metrics["selection"] = float(np.mean(aps))
    return metrics


def write_chosen_weights(out: Path, model: AirCode, *, keypoints: str, card: dict[str, Any]) -> str:
    """Save trained weights chosen on validation outside the trainer (average-weights, whiten,
    scale-positions) with ``card``, and the card with its weights id as JSON beside them
    (``out`` with .json); returns the weights id."""
    weights_id = save_weights(out, model, keypoints=keypoints, model_card=card, trained=True)
    out.with_suffix(".json").write_text(json.dumps({"weights_id": weights_id, **card}, indent=2, default=float) + "\n")
    logger.info("wrote %s (%s)", out, weights_id)
    return weights_id


def validation_protocol() -> str:
    """Words for model cards: what the validation figures measure."""
    return (
        "revisit AP over all object pairs between each validation image and a fixed seeded warped view "
        f"(seed {validation_conf['seed']}; homography + photometric + mask noise); positive = same object; "
        "objects by mask (ap), by box (box_ap), by mask and by box against the warped view bent as well "
        "(bent_ap, bent_box_ap, when num_val_bent > 0: a smooth random displacement field, as a deforming "
        "object moves), by box beside up to "
        f"{validation_conf['neighbour_boxes_per_image']} moved boxes per image that share key-points with them "
        "(neighbour_box_ap, when num_val_neighbours > 0: two people side by side) and whole frames against a seeded crop of the warped view (frame_ap, when "
        "num_val_frames > 0; a frame's descriptor is "
        f"{describe_frame_pooling(tuple(validation_conf['frame_pooling']))}, as served); "
        "selection = the mean of these APs"
    )


def validation_card(val_data: Sequence[str], num_images: int, sets: ValidationSets, figures: dict[str, Any]) -> dict[str, Any]:
    """Model-card keys of weights chosen on validation outside the trainer (average-weights,
    whiten): the data, the set sizes, ``figures`` (score_validation of the written weights) with
    their thresholds (the service's default ``min_score`` is ``threshold``), the protocol, and
    when and where it ran."""
    return {
        "val_data": list(val_data),
        "num_val_images": int(num_images),
        "num_val_objects": len(sets[0]),
        "num_val_frames": len(sets.frames),
        "num_val_bent": len(sets.bent_masks),
        "num_val_neighbours": len(sets.neighbour_boxes),
        "threshold": figures["threshold"],  # best-F1 mask threshold on validation: the service's min_score
        "box_threshold": figures.get("box_threshold"),
        "validation_best": figures,
        "validation_protocol": "aircode-db train's: " + validation_protocol(),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "host": {"python": platform.python_version(), "torch": str(torch.__version__), "threads": torch.get_num_threads()},
    }


def encode_sets(
    model: AirCode | AirCodeInference, sets: list[tuple[np.ndarray, np.ndarray]], batch_objects: int = 64,
    key: str = "descriptor",
) -> np.ndarray:
    """[(positions (n,2), descriptors (n,Dp))] -> (M, output_dim) float32, the eval-mode maths, no grad.

    Runs the fused float32 inference copy (``AirCode.optimize_for_inference("fp32")``: BatchNorm
    folded, no padding; the same maths as ``model.eval()`` within float32 rounding, faster on
    the CPU: ``bench/validation_speed.py``), built afresh from the model's current weights and
    statistics, ``model`` left as it was; an inference copy given instead is used as it is
    (evaluate_model builds one for both sides). ``key``: the descriptor D, or its ``output``
    before the output power and the normalisation (whiten.py fits on that)."""
    if not sets:
        return np.zeros((0, model.output_dim), np.float32)
    inference = model if isinstance(model, AirCodeInference) else model.optimize_for_inference("fp32")
    device = next(model.parameters()).device
    out = []
    with torch.no_grad():
        for start in range(0, len(sets), batch_objects):
            chunk = sets[start : start + batch_objects]
            positions = torch.from_numpy(np.concatenate([p for p, _ in chunk])).to(device)
            descriptors = torch.from_numpy(np.concatenate([d for _, d in chunk])).to(device)
            counts = [len(p) for p, _ in chunk]
            out.append(inference.encode_packed(positions, descriptors, counts, key=key).float().cpu().numpy())
    return np.concatenate(out, axis=0)


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the precision-recall curve as mean precision at each positive (ranked by score)."""
    scores = np.asarray(scores, dtype=np.float64).ravel()
    labels = np.asarray(labels, dtype=bool).ravel()
    if scores.shape != labels.shape:
        raise ValueError(f"labels have shape {labels.shape}, expected {scores.shape}")
    positives = int(labels.sum())
    if positives == 0:
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    hits = labels[order]
    precision = np.cumsum(hits) / np.arange(1, len(hits) + 1)
    return float(precision[hits].sum() / positives)


def best_f1(scores: np.ndarray, labels: np.ndarray) -> tuple[float, float]:
    """(best F1, its threshold) for the rule "match when score > threshold"."""
    scores = np.asarray(scores, dtype=np.float64).ravel()
    labels = np.asarray(labels, dtype=bool).ravel()
    positives = int(labels.sum())
    if positives == 0:
        return float("nan"), float("nan")
    order = np.argsort(-scores, kind="stable")
    sorted_scores, hits = scores[order], labels[order]
    tp = np.cumsum(hits)
    predicted = np.arange(1, len(hits) + 1)
    # Only cut between distinct scores: a threshold cannot split tied pairs.
    last_of_tie = np.append(sorted_scores[1:] != sorted_scores[:-1], True)
    f1 = np.where(last_of_tie, 2 * tp / (predicted + positives), -1.0)
    best = int(np.argmax(f1))
    following = sorted_scores[best + 1] if best + 1 < len(sorted_scores) else sorted_scores[best] - 1e-3
    return float(f1[best]), float((sorted_scores[best] + following) / 2)


def revisit_metrics(descriptors_a: np.ndarray, descriptors_b: np.ndarray) -> dict[str, float]:
    """Metrics over all object pairs between view A (rows) and view B (columns); row i == column i."""
    if descriptors_a.shape != descriptors_b.shape or descriptors_a.ndim != 2:
        raise ValueError(f"descriptors_b has shape {descriptors_b.shape}, expected {descriptors_a.shape} (n, D)")
    n = descriptors_a.shape[0]
    if n < 2:
        raise ValueError(f"revisit metrics need at least 2 objects, got {n}")
    scores = descriptors_a @ descriptors_b.T
    labels = np.eye(n, dtype=bool)
    negatives = scores[~labels]
    f1, threshold = best_f1(scores, labels)
    return {
        "ap": average_precision(scores, labels),
        "best_f1": f1,
        "threshold": threshold,  # best-F1 operating point on this set (match = score > threshold)
        "positive_mean": float(np.diag(scores).mean()),
        "negative_mean": float(negatives.mean()),
        "negative_p99": float(np.quantile(negatives, 0.99)),
        "recall_at_1": float((scores.argmax(axis=1) == np.arange(n)).mean()),
        "num_objects": int(n),
    }


def evaluate_model(model: AirCode | AirCodeInference, pairs: list[ObjectPair], batch_objects: int = 64) -> dict[str, float]:
    """Revisit metrics of a model over validation pairs; whole frames pooled as the service pools
    them (``validation_conf["frame_pooling"]``). Both sides read one fused inference copy."""
    encoder = model if isinstance(model, AirCodeInference) else model.optimize_for_inference("fp32")
    a = encode_pair_side(encoder, pairs, "a", batch_objects)
    b = encode_pair_side(encoder, pairs, "b", batch_objects)
    return revisit_metrics(a, b)


def encode_pair_side(
    model: AirCode | AirCodeInference, pairs: Sequence[ObjectPair], side: str, batch_objects: int = 64, grids: Sequence | None = None,
    whiten: bool = True,
) -> np.ndarray:
    """Descriptors of view ``side`` ("a" or "b") of each pair: one set per object, the pooled
    frame descriptor (encoder.regions.frame_pooling_sets) for a whole-frame pair, pooled over
    ``grids`` (default ``validation_conf["frame_pooling"]``) and whitened by the model's frame
    whitening when it has one (AirCode.whiten_frames), as the service encodes a whole frame.
    ``whiten`` False: frames pooled but not whitened (to sum a frame's image scales first)."""
    grids = tuple(validation_conf["frame_pooling"] if grids is None else grids)
    sets = [(getattr(p, f"positions_{side}"), getattr(p, f"descriptors_{side}")) for p in pairs]
    flags = [p.whole_frame for p in pairs]
    parts, groups = frame_pooling_parts(sets, flags, grids)
    out = pool_descriptors(encode_sets(model, parts, batch_objects), groups)
    frames = np.flatnonzero(np.asarray(flags, bool))
    if whiten and frames.size and getattr(model, "frame_whitening_rank", 0):
        out[frames] = model.whiten_frames(out[frames])  # as the service encodes a whole frame
    return out


def mean_descriptor_baseline(pairs: list[ObjectPair]) -> dict[str, float]:
    """Same metrics for the L2-normalised mean key-point descriptor (a training-free reference)."""

    def pool(descriptors: list[np.ndarray]) -> np.ndarray:
        means = np.stack([d.mean(axis=0) for d in descriptors])
        return means / np.maximum(np.linalg.norm(means, axis=1, keepdims=True), 1e-12)

    return revisit_metrics(pool([p.descriptors_a for p in pairs]), pool([p.descriptors_b for p in pairs]))


# The instance sets an object-scale row is scored on: build_validation_pairs options of each. The
# neighbour boxes are left out: their boxes are drawn against each scale's own key-points, so they
# are not the same boxes at two scales.
OBJECT_SCALE_SETS: dict[str, dict[str, bool]] = {
    "mask": {}, "box": {"boxes": True}, "bent": {"bent": True}, "bent_box": {"boxes": True, "bent": True},
}


def sum_objects_over_scales(
    reference: Sequence[ObjectPair], per_scale: Sequence[tuple[Sequence[ObjectPair], np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray]:
    """Both views' descriptors of the ``reference`` objects, each the normalised sum of its rows
    at every scale where it has a pair (objects matched by image and object index).
    ``per_scale``: (pairs, view-a rows, view-b rows) per image scale, unit rows."""
    where = {(p.image_index, p.object_index): i for i, p in enumerate(reference)}
    dim = per_scale[0][1].shape[1]
    sums = np.zeros((2, len(reference), dim), np.float64)
    for pairs, a, b in per_scale:
        for row, p in enumerate(pairs):
            i = where.get((p.image_index, p.object_index))
            if i is not None:
                sums[0, i] += a[row]
                sums[1, i] += b[row]
    sums /= np.maximum(np.linalg.norm(sums, axis=2, keepdims=True), 1e-12)
    return sums[0].astype(np.float32), sums[1].astype(np.float32)


def object_scale_sides(
    model: AirCode | AirCodeInference,
    records: list[ImageRecord],
    extractor: Any,
    scales: Sequence[float],
    name: str,
    *,
    seed: int,
    views: dict[tuple[float, bool], SharedViews],
    cache_dir: str | Path | None = None,
    view_conf: dict[str, Any] | None = None,
) -> dict[float, tuple[list[ObjectPair], np.ndarray, np.ndarray]]:
    """The validation objects of set ``name`` (OBJECT_SCALE_SETS) at each image scale: {scale:
    (pairs, view-a rows, view-b rows)}, key-points detected on both views resized by the scale
    (keypoints.ScaledExtractor), the views of ``seed`` shared through ``views[scale, bent]``;
    sum_objects_over_scales sums them into the objects' descriptors."""
    from ..encoder.keypoints import ScaledExtractor

    options = OBJECT_SCALE_SETS[name]
    out = {}
    for v in scales:
        pairs = build_validation_pairs(records, ScaledExtractor(extractor, v), cache_dir=cache_dir, view_conf=view_conf,
                                       conf={"seed": int(seed)}, shared=views[v, bool(options.get("bent"))], **options)
        pairs = [p for p in pairs if p.object_index >= 0]
        out[v] = (pairs, encode_pair_side(model, pairs, "a"), encode_pair_side(model, pairs, "b"))
    return out


def object_scale_rows(
    model: AirCode | AirCodeInference,
    records: list[ImageRecord],
    extractor: Any,
    rows: Sequence[tuple[float, ...]],
    *,
    cache_dir: str | Path | None = None,
    seeds: Sequence[int] = (validation_conf["seed"],),
    sets: Sequence[str] = tuple(OBJECT_SCALE_SETS),
    view_conf: dict[str, Any] | None = None,
    on_set: Callable[[int, str, dict[tuple[float, ...], dict[str, float]]], None] | None = None,
) -> list[dict[str, Any]]:
    """The validation objects described at each row's image scales (as EncoderPipeline's
    ``object_scales`` describes a region): key-points detected again on both views resized by each
    scale (keypoints.ScaledExtractor), each object's set at each scale encoded, and its descriptor
    the normalised sum over the scales where it has a pair. The objects are those of scale 1 (the
    pairs the trainer validates); one without a pair at a smaller scale has the scales it has.

    Returns one dict per row: ``object_scales``, per-set ``ap``, ``threshold`` (best-F1, match =
    score > threshold; the mask one is the service's default ``min_score`` for that encoding) and
    ``recall_at_1``, each the mean over ``seeds``; ``mean`` (of the sets' APs) and ``num_objects``
    per set. ``on_set(seed, set name, {row: metrics})`` reports each set as it is scored."""
    rows = [tuple(float(v) for v in r) for r in rows]
    if any(not r or r[0] != 1.0 for r in rows):
        raise ValueError(f"every row's image scales must start at 1, got {rows}")
    scales = sorted({v for r in rows for v in r}, reverse=True)
    found: dict[tuple[tuple[float, ...], str], list[dict[str, float]]] = {(r, s): [] for r in rows for s in sets}
    counts: dict[str, int] = {}
    # Each scale's key-points are computed once for every seed and set, and its views once per seed
    # for the unbent sets and once for the bent ones, as build_validation_sets shares them: the same pairs.
    features: dict[float, dict[int, Any]] = {v: {} for v in scales}
    for seed in seeds:
        views = {(v, bent): SharedViews() for v in scales for bent in (False, True)}
        for (v, _), shared in views.items():
            shared.features = features[v]
        for name in sets:
            per_scale = object_scale_sides(model, records, extractor, scales, name, seed=seed, views=views,
                                           cache_dir=cache_dir, view_conf=view_conf)
            reference = per_scale[1.0][0]
            counts[name] = len(reference)
            scored = {}
            for r in rows:
                scored[r] = revisit_metrics(*sum_objects_over_scales(reference, [per_scale[v] for v in r]))
                found[r, name].append(scored[r])
            if on_set is not None:
                on_set(int(seed), name, scored)
    out = []
    for r in rows:
        row: dict[str, Any] = {"object_scales": list(r)}
        for key in ("ap", "threshold", "recall_at_1"):
            row[key] = {s: float(np.mean([m[key] for m in found[r, s]])) for s in sets}
        row["mean"] = float(np.mean(list(row["ap"].values())))
        row["num_objects"] = dict(counts)
        out.append(row)
    return out


def object_scales_card(
    model: AirCode | AirCodeInference,
    records: list[ImageRecord],
    extractor: Any,
    candidates: Sequence[Sequence[float]],
    *,
    val_data: Sequence[str],
    keypoint_confs: Sequence[dict[str, Any]] = ({},),
    cache_dir: str | Path | None = None,
    view_conf: dict[str, Any] | None = None,
    input_weights: dict[str, Any] | None = None,
    on_set: Callable[[int, str, dict[tuple[float, ...], dict[str, float]]], None] | None = None,
) -> dict[str, Any]:
    """A model card's ``object_scales`` entry: every ``candidates`` (each a tuple of image scales,
    1 first) under every ``keypoint_confs`` (the extractor's conf overrides for the objects'
    key-points, as the service's ``object_keypoint_conf``; {} = its own) scored on the validation
    objects by object_scale_rows, with each one's best-F1 mask threshold under ``thresholds``,
    keyed by regions.object_encoding_key (the service's default ``min_score`` for objects described
    so: AirCodeService.object_scales_threshold). Scale 1 on the extractor's own conf, the card's
    ``threshold``, is always scored, and each candidate's ``gain`` is over it (under another
    key-point conf on the objects that conf can describe, which may be more). ``best`` (its
    scales) and ``best_key`` name the candidate with the highest mean AP, ties to fewer scales.
    Written by ``aircode-db object-scales`` and by every tool that writes new object tensors
    (train, average-weights, whiten, scale-positions), so that the file serves the service's
    objects with a threshold validated for them. The boxes of each view are cut as the service cuts
    boxes sent together (regions.BOX_KEYPOINT_OWNERSHIP, ``box_ownership``). Raises ValueError when a
    set has fewer than 2 objects."""
    from ..encoder.keypoints import build_keypoint_extractor
    from ..encoder.regions import BOX_KEYPOINT_OWNERSHIP, keypoint_conf_key, object_encoding_key

    view_conf = {**(view_conf or {}), "box_keypoint_ownership": BOX_KEYPOINT_OWNERSHIP}
    scales_in = [tuple(float(v) for v in c) for c in candidates]
    requested = {keypoint_conf_key(c): dict(c) for c in keypoint_confs}
    rows: list[dict[str, Any]] = []
    for name, conf in {"": {}, **requested}.items():
        # The extractor's own conf: scale 1 always, the candidates when it is asked for.
        wanted = list(dict.fromkeys([*([(1.0,)] if not name else []), *(scales_in if name in requested else [])]))
        if not wanted:
            continue
        objects = build_keypoint_extractor(extractor.name, **{**extractor.conf, **conf}) if conf else extractor
        for r in object_scale_rows(model, records, objects, wanted, cache_dir=cache_dir, on_set=on_set, view_conf=view_conf):
            rows.append({**r, "keypoint_conf": conf, "key": object_encoding_key(r["object_scales"], conf)})
    best = max(rows, key=lambda r: (r["mean"], -len(r["object_scales"]), -len(r["keypoint_conf"])))
    base = rows[0]  # scale 1 on the extractor's own conf
    entry: dict[str, Any] = {
        "thresholds": {r["key"]: r["threshold"]["mask"] for r in rows},
        "candidates": [{**r, "gain": r["mean"] - base["mean"]} for r in rows],
        "best": best["object_scales"],
        "best_key": best["key"],
        "sets": list(OBJECT_SCALE_SETS),
        "protocol": f"aircode-db train's validation objects (seed {validation_conf['seed']}) by mask, by box, and both "
        "against the warped view bent as well; each object's key-points detected again (under the candidate's "
        "key-point conf) on both views resized by each scale, its descriptor the normalised sum over the scales where "
        "it has a pair; thresholds are best-F1 (match = score > threshold), keyed scales[;key-point conf]"
        + ("; the boxes of a view share out their overlaps, as the service's boxes sent together" if BOX_KEYPOINT_OWNERSHIP else ""),
        "box_ownership": BOX_KEYPOINT_OWNERSHIP,
        "val_data": list(val_data),
        "num_val_images": len(records),
    }
    if input_weights is not None:
        entry["input"] = dict(input_weights)
    return entry


def validation_view(view: dict[str, Any]) -> dict[str, Any]:
    """The one training view option a tool validates a file with: its key-point cap per object
    (as average-weights validates)."""
    return {k: view[k] for k in ("max_keypoints_per_object",) if k in view}


def parse_object_scales(text: str) -> tuple[float, ...]:
    """``1+0.71+0.5`` -> (1.0, 0.71, 0.5), checked as EncoderPipeline checks ``object_scales``."""
    try:
        return check_frame_scales([float(v) for v in text.split("+")], "object")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_object_scales_arg(p: argparse.ArgumentParser, what: str) -> None:
    """``--object-scales`` and ``--object-keypoint-conf`` of a tool that writes new object tensors
    (record_object_scales)."""
    from ..encoder.regions import (
        OBJECT_KEYPOINT_CONF,
        keypoint_conf_key,
        object_scales_key,
        parse_keypoint_conf,
    )

    p.add_argument("--object-scales", type=parse_object_scales, default=OBJECT_SCALES, metavar="S+S+...",
                   help=f"also score {what} objects described at these image scales on validation and record their "
                   "match threshold on the card's object_scales, which a server describing objects so takes as its "
                   f"default min_score (default: the service's AIRCODE_OBJECT_SCALES, {object_scales_key(OBJECT_SCALES)}; "
                   "1 with --object-keypoint-conf {} = the region alone, nothing recorded)")
    p.add_argument("--object-keypoint-conf", type=parse_keypoint_conf, default=None, metavar="JSON",
                   help="the objects' key-point conf overrides for that score (default: the service's "
                   f"AIRCODE_OBJECT_KEYPOINT_CONF, for SIFT {keypoint_conf_key(OBJECT_KEYPOINT_CONF['sift'])}; {{}} = none)")


def record_object_scales(
    card: dict[str, Any],
    model: AirCode,
    records: list[ImageRecord],
    extractor: Any,
    scales: Sequence[float],
    *,
    val_data: Sequence[str],
    keypoint_conf: dict[str, Any] | None = None,
    cache_dir: str | Path | None = None,
    view_conf: dict[str, Any] | None = None,
) -> None:
    """Set ``card["object_scales"]`` for a file whose object tensors are new (trained, averaged,
    whitened, positions rescaled): object_scales_card of ``scales`` under ``keypoint_conf`` (None =
    the service's regions.OBJECT_KEYPOINT_CONF for the extractor's backend) against scale 1, scored
    on what the file stores (as_stored: float16). The input's entry, if the card was copied from
    it, is dropped: its thresholds belong to other tensors. Nothing is recorded for the region
    alone at scale 1 on the extractor's conf or without validation records (the card's
    ``threshold`` is then the service's default), nor when a set has too few objects (logged)."""
    from ..encoder.regions import OBJECT_KEYPOINT_CONF, object_encoding_key

    card.pop("object_scales", None)
    scales = tuple(float(v) for v in scales)
    conf = dict(OBJECT_KEYPOINT_CONF.get(extractor.name, {}) if keypoint_conf is None else keypoint_conf)
    if (scales == (1.0,) and not conf) or not records:
        return
    key = object_encoding_key(scales, conf)
    started = time.perf_counter()
    try:
        card["object_scales"] = object_scales_card(as_stored(model).optimize_for_inference("fp32"), records, extractor,
                                                   [scales], keypoint_confs=[conf], val_data=val_data, cache_dir=cache_dir,
                                                   view_conf=validation_view(view_conf or {}))
    except ValueError as exc:
        logger.warning("no match threshold recorded for objects described as %s: %s", key, exc)
        return
    entry = card["object_scales"]
    means = {r["key"]: r["mean"] for r in entry["candidates"]}
    base = entry["candidates"][0]  # scale 1 on the extractor's own conf, scored first
    logger.info("objects described as %s: validation mean AP %.4f (the region alone on the extractor's own "
                "key-points, %s: %.4f), threshold %.4f (%.0f s)", key, means[key], base["key"], base["mean"],
                entry["thresholds"][key], time.perf_counter() - started)
