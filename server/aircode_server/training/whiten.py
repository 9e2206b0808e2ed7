"""``aircode-db whiten``: learned whitening of a trained encoder, folded into its output layer.

The descriptor is D = normalize(y) with y = W_o * sum_i (x^L_i * x^C_i) + b_o. Cosine
similarity weighs every direction of y alike, also those along which the same object moves
between two views (warp, crop, noise, a moved background). Learned whitening (Mikolajczyk &
Matas, ICCV 2007; Radenovic et al., TPAMI 2018) scales those directions down:

    C_S = sum over positive pairs (y_a - y_b)(y_a - y_b)^T / (2 n),   P = (C_S + s * mean_eig(C_S) * I)^(-1/2)
    D' = normalize(P (y - mu)),   mu = the mean y of the fitted views

with the shrinkage s chosen on validation. P (y - mu) = (P W_o) sum + P (b_o - mu), so the
whitened encoder is the same AirCode network with a new W_o and b_o: the architecture, the
sparsity of x^L and the service's code are unchanged.

Two options are chosen on validation with s: ``--pool-power`` fits P on the pooled sum itself
raised to a power (W_o replaced, conf ``pool_power``), and ``--output-power`` takes the signed
power sign(y') |y'|^a of the whitened output y' before normalisation (conf ``output_power``):
whitening gives the weak directions as much weight as the strong ones, and the power damps the
few large entries that would otherwise dominate a cosine (Jegou & Chum, ECCV 2012).

The positive pairs are views of the training images made as the input was trained (the view
options in its model card: homography warps, photometric and mask noise, boxes, moved box
backgrounds, random boxes, whole-frame crops), never of the validation images. The output's
card keeps the input's training stages, adds this one, and takes its threshold (the service's
``min_score``) from validation like aircode-db train does.

    aircode-db whiten weights.pt --data ../shared/datasets/coco128 --val-data ../shared/datasets/coco128::val2017 \\
        --val-max-images 40 --out whitened.pt
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ..encoder.aircode import AirCode, power_normalise
from ..encoder.keypoints import build_keypoint_extractor
from ..encoder.regions import parse_keypoint_conf
from ..encoder.weights import (
    WeightsError,
    as_stored,
    card_training_option,
    load_weights,
)
from .augment import check_deformation_conf
from .data import DatasetError, ImageRecord, load_datasets, mirror_records
from .train import (
    MODEL_DESCRIPTION,
    add_deformation_args,
    add_mirror_arg,
    add_subsample_args,
    check_deformation_args,
    check_subsample_args,
    deformation_from_args,
    hold_out_validation,
)
from .validate import (
    add_object_scales_arg,
    build_validation_sets,
    encode_sets,
    record_object_scales,
    score_validation,
    validation_card,
    validation_view,
    write_chosen_weights,
)
from .views import FeatureCache, ObjectPair, WarpPool, object_pairs, usable_objects

logger = logging.getLogger("aircode_server.training")

DEFAULT_SHRINKAGE = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0)


def output_features(model: AirCode, sets: list[tuple[np.ndarray, np.ndarray]], batch_objects: int = 64) -> np.ndarray:
    """[(positions (n,2), descriptors (n,Dp))] -> (M, output_dim) float64 outputs y (D before
    normalisation), in eval mode, no grad."""
    return encode_sets(model, sets, batch_objects, key="output").astype(np.float64)


def fit_whitening(a: np.ndarray, b: np.ndarray, shrinkage: float) -> tuple[np.ndarray, np.ndarray]:
    """(P, mu) from positive pairs (rows of ``a`` and ``b``, the outputs y of two views of one
    object): P = (C_S + shrinkage * mean eigenvalue * I)^(-1/2) with C_S the covariance of the
    pair differences, mu the mean of all rows. P is symmetric, so y -> P (y - mu)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 2 or len(a) < 1:
        raise ValueError(f"need two (n, D) arrays of the same shape, got {a.shape} and {b.shape}")
    if not shrinkage > 0:
        raise ValueError(f"shrinkage must be > 0 (it keeps P finite where pairs never vary), got {shrinkage}")
    diff = a - b
    within = diff.T @ diff / (2 * len(diff))
    eigenvalues, vectors = np.linalg.eigh(within)
    eigenvalues = np.clip(eigenvalues, 0.0, None)
    floor = float(shrinkage) * max(float(eigenvalues.mean()), 1e-12)
    projection = (vectors * (eigenvalues + floor) ** -0.5) @ vectors.T
    return projection, np.concatenate([a, b]).mean(axis=0)


def discriminant_basis(a: np.ndarray, b: np.ndarray, projection: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """(D, D) orthonormal columns, the eigenvectors of the covariance of the whitened rows
    P (y - mu) of ``a`` and ``b``, largest eigenvalue first. After P the views of one object
    vary alike in every direction, so a direction's variance ranks how much the objects
    differ along it (the second step of Radenovic et al.'s learned whitening, as in LDA)."""
    rows = np.concatenate([np.asarray(a, np.float64), np.asarray(b, np.float64)]) - mean
    whitened = rows @ projection  # P is symmetric
    _, vectors = np.linalg.eigh(whitened.T @ whitened / len(whitened))
    return np.ascontiguousarray(vectors[:, ::-1])


def reduce_whitening(projection: np.ndarray, basis: np.ndarray, dims: int) -> np.ndarray:
    """U_k U_k^T P with U_k the first ``dims`` columns of ``basis`` (discriminant_basis): the
    whitened output projected onto the k directions along which objects differ most, the
    D - k others (where views of one object differ as much as two objects do) dropped. The
    descriptor keeps its D entries; cosines are those of the k-d projection. dims >= D: P."""
    if dims < 1:
        raise ValueError(f"dims must be >= 1, got {dims}")
    if dims >= len(projection):
        return projection
    kept = basis[:, :dims]
    return kept @ (kept.T @ projection)


def _copy(model: AirCode, **conf: Any) -> AirCode:
    """A new AirCode with ``model``'s tensors and its conf changed by ``conf`` (a power: the
    tensors stay valid)."""
    copy = AirCode({**dict(model.conf), **conf})
    copy.load_state_dict(model.state_dict())
    return copy


def fold_whitening(model: AirCode, projection: np.ndarray, mean: np.ndarray) -> AirCode:
    """A copy of ``model`` whose output is P (y - mu) up to a positive scale (so the same
    descriptor D'): W_o <- P W_o / c, b_o <- P (b_o - mu) / c, with c keeping the largest
    |W_o| entry as it was (float16 storage stays in range)."""
    weight = model.output.weight.detach().double().cpu().numpy()
    bias = model.output.bias.detach().double().cpu().numpy()
    if projection.shape != (len(bias), len(bias)) or mean.shape != bias.shape:
        raise ValueError(f"projection {projection.shape} / mean {mean.shape} do not fit the output size {len(bias)}")
    new_weight = projection @ weight
    new_bias = projection @ (bias - mean)
    scale = np.abs(new_weight).max() / max(np.abs(weight).max(), 1e-12)
    copy = _copy(model)
    with torch.no_grad():
        copy.output.weight.copy_(torch.from_numpy(new_weight / scale))
        copy.output.bias.copy_(torch.from_numpy(new_bias / scale))
    return copy.eval()


def pooled_input(model: AirCode, pool_power: float = 1.0) -> AirCode:
    """A copy of ``model`` whose output is its pooled sum, power-normalised by ``pool_power``:
    W_o = I, b_o = 0. Whitening fitted on that output and folded in gives W_o = P / c, so the
    trained W_o drops out (with no shrinkage, whitening W_o s + b_o gives the same cosines as
    whitening s itself, W_o being invertible), and a power can come before it."""
    copy = _copy(model, pool_power=float(pool_power))
    with torch.no_grad():
        copy.output.weight.copy_(torch.eye(copy.output_dim))
        copy.output.bias.zero_()
    return copy.eval()


def with_output_power(model: AirCode, output_power: float) -> AirCode:
    """A copy of ``model`` (same tensors) whose descriptor takes the signed power ``output_power``
    of its output before normalisation (AirCode conf ``output_power``)."""
    return _copy(model, output_power=float(output_power)).eval()


def with_centre_sigma(model: AirCode, sigma: float) -> AirCode:
    """A copy of ``model`` (same tensors) that pools its key-points with the centre weight
    ``sigma`` (AirCode conf ``centre_sigma``; 0 = none)."""
    return _copy(model, centre_sigma=float(sigma)).eval()


def with_attention_radius(model: AirCode, radius: float, k: int = 0) -> AirCode:
    """A copy of ``model`` (same tensors) whose graph attention is local: each key-point attends
    to those within ``radius`` of it (AirCode conf ``attention_radius``; 0 = any distance) and
    among its ``k`` nearest (``attention_k``; 0 = all of its object's)."""
    return _copy(model, attention_radius=float(radius), attention_k=float(k)).eval()


def with_position_scale(model: AirCode, scale: float) -> AirCode:
    """A copy of ``model`` whose position encoder reads its key-point positions times ``scale``
    (its first layer's weight times ``scale``): the same positions give codes that differ more
    (``scale`` > 1) or less from place to place. A tensor change, so the weights id changes."""
    if not scale > 0:
        raise ValueError(f"position scale must be > 0, got {scale}")
    copy = _copy(model)
    with torch.no_grad():
        copy.position_encoder[0].weight.mul_(float(scale))
    return copy.eval()


def load_trained_input(
    parser: argparse.ArgumentParser, path: Path, doing: str, *, frame_whitening_ok: bool = False
) -> tuple[AirCode, Any]:
    """The trained weights a tool changes, (model, WeightsInfo); exits 2 through ``parser`` when
    ``path`` is unreadable or marked untrained (``doing`` them would ship random weights), or
    when it whitens its whole frames on their own (aircode-db whiten-frames, fitted on the very
    descriptors the tool changes) unless ``frame_whitening_ok``."""
    try:
        model, info = load_weights(path)
    except (OSError, WeightsError) as exc:
        parser.error(f"{path}: {exc}")
    if not info.trained:
        parser.error(f"{path} is marked untrained; {doing} random weights gives nothing to ship")
    if model.frame_whitening_rank and not frame_whitening_ok:
        source = (info.model_card.get("frame_whitening") or {}).get("input", {}).get("path", "the weights it was made from")
        parser.error(f"{path} whitens its whole frames on their own (aircode-db whiten-frames), fitted on the "
                     f"descriptors {doing} would change; start from {source} and refit the frames after")
    return model, info


def training_and_validation_records(args: argparse.Namespace) -> tuple[list[ImageRecord], list[ImageRecord]] | None:
    """The training and validation images of ``--data`` / ``--val-data``: the first
    ``--val-max-images`` validation images held out of training by file name, then the first
    ``--max-images`` training images, then their mirrors with ``--mirror-images``; None (logged)
    when a dataset cannot be read."""
    try:
        records = load_datasets(args.data, split="train")
        val_records = load_datasets(args.val_data, split="val")
    except DatasetError as exc:
        logger.error("%s", exc)
        return None
    records, val_records = hold_out_validation(records, val_records, args.val_max_images)
    if args.max_images is not None:
        records = records[: args.max_images]
    if args.mirror_images:
        records = mirror_records(records)  # of the --max-images kept
    return records, val_records


def add_validation_args(p: argparse.ArgumentParser) -> None:
    """The validation options of a tool that scores a weights file on validation alone
    (scale-positions, object-scales): --val-data, --val-max-images, --cache-dir and --threads."""
    p.add_argument("--val-data", action="append", required=True, metavar="PATH[::SPLIT]",
                   help="validation images (as aircode-db train --val-data)")
    p.add_argument("--val-max-images", type=int, default=None)
    p.add_argument("--cache-dir", type=Path, default=None, help="key-point cache shared with aircode-db train")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def validation_records(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[ImageRecord] | None:
    """The first ``--val-max-images`` images of ``--val-data`` (add_validation_args); exits 2
    through ``parser`` when --val-max-images is below 1, None (logged) when a dataset cannot be read.
    Also sets ``--threads``."""
    if args.val_max_images is not None and args.val_max_images < 1:
        parser.error(f"--val-max-images must be >= 1, got {args.val_max_images}")
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        records = load_datasets(args.val_data, split="val")
    except DatasetError as exc:
        logger.error("%s", exc)
        return None
    return records if args.val_max_images is None else records[: args.val_max_images]


def training_pairs(
    records: list[ImageRecord],
    extractor: Callable[[np.ndarray], dict[str, np.ndarray]],
    view_conf: dict[str, Any],
    *,
    views_per_image: int,
    seed: int,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    deformation_conf: dict[str, Any] | None = None,
) -> list[ObjectPair]:
    """Positive pairs as the trainer makes them (views.object_pairs with ``view_conf``):
    ``views_per_image`` seeded warped views of each image with a usable object, bent as
    ``deformation_conf`` says (augment.deformation_conf; None = no bends)."""
    features = FeatureCache(extractor, cache_dir)
    images = [usable_objects(r, features(r), view_conf) for r in records]
    images = [image for image in images if image.object_indices]
    if not images:
        return []
    pool = WarpPool([image.record for image in images], extractor, views_per_image=views_per_image, seed=seed,
                    cache_dir=cache_dir, deformation_conf=deformation_conf)
    pairs: list[ObjectPair] = []
    for index, image in enumerate(tqdm(images, desc="whitening views", disable=not progress)):
        for slot in range(views_per_image):
            view = pool.refresh(index, slot)
            pairs.extend(object_pairs(index, image, view, np.random.default_rng([seed, index, slot]), view_conf))
    return pairs


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="aircode-db whiten",
        description="learned whitening of a trained encoder's output, fitted on training images, "
        "shrinkage chosen on validation, folded into the output layer",
    )
    p.add_argument("weights", type=Path, help="trained weights file (save_weights)")
    p.add_argument("--out", type=Path, required=True, help="the whitened weights file (+ .json model card beside it)")
    p.add_argument("--data", action="append", required=True, metavar="PATH[::SPLIT]",
                   help="training images the whitening is fitted on (as aircode-db train --data)")
    p.add_argument("--val-data", action="append", required=True, metavar="PATH[::SPLIT]",
                   help="validation images (as aircode-db train --val-data): they choose the shrinkage and the threshold, "
                   "and are left out of --data")
    p.add_argument("--max-images", type=int, default=None, help="fit on the first N training images only")
    p.add_argument("--val-max-images", type=int, default=None)
    p.add_argument("--views-per-image", type=int, default=3, help="warped views per training image")
    p.add_argument("--keypoint-conf", type=parse_keypoint_conf, default={}, metavar="JSON",
                   help="key-point conf overrides of the fitting and validation views, as aircode-db train "
                   "--keypoint-conf (default {}: the extractor's own); a warning says when they differ from the "
                   "input card's keypoint_conf")
    p.add_argument("--shrinkage", type=float, nargs="+", default=list(DEFAULT_SHRINKAGE),
                   help="candidate shrinkages (times the mean eigenvalue); validation picks one")
    p.add_argument("--dims", type=int, nargs="+", default=None, metavar="K",
                   help="candidate numbers of whitened directions to keep, those along which the training objects "
                   "differ most (discriminant_basis); validation picks one with the shrinkage (default: all, "
                   "no reduction)")
    p.add_argument("--pool-power", type=float, nargs="+", default=None, metavar="P",
                   help="fit the whitening on the pooled sum itself, each entry raised to the power P (the input's W_o "
                   "replaced: see pooled_input); validation picks P with the shrinkage (default: whiten the input's "
                   "output, W_o kept)")
    p.add_argument("--output-power", type=float, nargs="+", default=None, metavar="A",
                   help="candidate signed powers of the whitened output before normalisation, y -> sign(y) |y|^A "
                   "(AirCode conf output_power); validation picks A with the rest (default: none, A = 1)")
    p.add_argument("--position-scale", type=float, nargs="+", default=None, metavar="S",
                   help="candidate scales of the key-point positions the position encoder reads (its first layer's "
                   "weight times S, see with_position_scale); each is whitened afresh and validation picks S with "
                   "the rest (default: none, S = 1)")
    p.add_argument("--max-keypoints-per-object", type=int, default=None,
                   help="key-point cap per object of the fitted views (default: the input's training view)")
    p.add_argument("--whole-frame-max-keypoints", type=int, default=None,
                   help="key-point cap per whole frame of the fitted views (default: the input's training view)")
    add_subsample_args(p, "a fitted object pair", "the input's training view")
    add_deformation_args(p, "a fitted view", "as the input's training bent its views")
    p.add_argument("--seed", type=int, default=0, help="seed of the training views")
    p.add_argument("--cache-dir", type=Path, default=None, help="key-point cache shared with aircode-db train")
    add_mirror_arg(p, "fit the whitening")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    add_object_scales_arg(p, "the whitened")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def whiten_main(argv: list[str] | None = None) -> int:
    """Entry point of ``aircode-db whiten``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.out.resolve() == args.weights.resolve():
        parser.error(f"--out {args.out} is the input; write the whitened weights elsewhere")
    if args.max_images is not None and args.max_images < 1:
        parser.error(f"--max-images must be >= 1, got {args.max_images}")
    for flag in ("max_keypoints_per_object", "whole_frame_max_keypoints"):
        if getattr(args, flag) is not None and getattr(args, flag) < 5:
            parser.error(f"--{flag.replace('_', '-')} must be >= 5 (objects need 5 key-points), got {getattr(args, flag)}")
    check_subsample_args(parser, args)
    check_deformation_args(parser, args)
    if args.views_per_image < 1:
        parser.error(f"--views-per-image must be >= 1, got {args.views_per_image}")
    if any(not s > 0 for s in args.shrinkage):
        parser.error(f"--shrinkage values must be > 0, got {args.shrinkage}")
    if args.dims is not None and any(k < 1 for k in args.dims):
        parser.error(f"--dims values must be >= 1, got {args.dims}")
    if args.pool_power is not None and any(not 0.0 < v <= 1.0 for v in args.pool_power):
        parser.error(f"--pool-power values must lie in (0, 1], got {args.pool_power}")
    if args.output_power is not None and any(not 0.0 < v <= 1.0 for v in args.output_power):
        parser.error(f"--output-power values must lie in (0, 1], got {args.output_power}")
    if args.position_scale is not None and any(not v > 0 for v in args.position_scale):
        parser.error(f"--position-scale values must be > 0, got {args.position_scale}")
    if args.threads:
        torch.set_num_threads(args.threads)
    model, info = load_trained_input(parser, args.weights, "whitening")
    if args.pool_power is not None and model.pool_power != 1.0:
        parser.error(f"--pool-power refits the pooling of an input that pools plainly; {args.weights} has pool_power {model.pool_power:g}")
    if model.output_power != 1.0:
        # A new whitening changes the output the power acts on: its power is chosen afresh (--output-power).
        parser.error(f"{args.weights} has output_power {model.output_power:g}; whiten the weights it was made from")
    read = training_and_validation_records(args)
    if read is None:
        return 2
    records, val_records = read

    card_in = dict(info.model_card or {})
    view = card_training_option(card_in, "view")  # the views the input was trained on
    val_view = validation_view(view)
    for key in ("max_keypoints_per_object", "whole_frame_max_keypoints"):
        if getattr(args, key) is not None:
            view[key] = int(getattr(args, key))  # the fit only; validation stays as the input was validated
    if args.subsample_probability is not None:
        view["subsample_probability"] = float(args.subsample_probability)
    if args.subsample_keypoints is not None:
        view["subsample_keypoints"] = [int(v) for v in args.subsample_keypoints]
    bend = {**card_training_option(card_in, "deformation"), **(deformation_from_args(args) or {})} or None
    if bend is not None and not check_deformation_conf(bend)["probability"] > 0:
        bend = None  # --deform-probability 0: no bends
    try:
        extractor = build_keypoint_extractor(info.keypoints, **args.keypoint_conf)
    except (TypeError, ValueError) as exc:
        parser.error(f"--keypoint-conf {json.dumps(args.keypoint_conf)}: {exc}")
    trained_on = card_in.get("keypoint_conf")
    if isinstance(trained_on, dict) and trained_on != dict(extractor.conf):
        logger.warning("%s was trained on key-points %s; this fit detects with %s (--keypoint-conf)",
                       args.weights, json.dumps(trained_on, sort_keys=True), json.dumps(dict(extractor.conf), sort_keys=True))
    sets = build_validation_sets(val_records, extractor, cache_dir=args.cache_dir, view_conf=val_view)
    if len(sets[0]) < 2:
        logger.error("the validation data gave %d object pairs; need at least 2", len(sets[0]))
        return 2
    pairs = training_pairs(records, extractor, view, views_per_image=args.views_per_image, seed=args.seed,
                           cache_dir=args.cache_dir, progress=not args.no_progress, deformation_conf=bend)
    if len(pairs) < 2:
        logger.error("the training data gave %d object pairs; need at least 2", len(pairs))
        return 2
    # The fitted output: the input's (W_o kept), or its pooled sum under each --pool-power, with
    # the positions under each --position-scale.
    powers = [None] if args.pool_power is None else list(dict.fromkeys(float(v) for v in args.pool_power))
    scales = [1.0] if args.position_scale is None else list(dict.fromkeys(float(v) for v in args.position_scale))
    stored_input = as_stored(model)
    logger.info("fitting on %d positive pairs of %d training images", len(pairs), len(records))

    base = score_validation(stored_input, *sets)
    logger.info("input %s: validation selection %.4f", info.id, base["selection"])
    full = int(model.output.bias.shape[0])
    dims_candidates = sorted({min(int(k), full) for k in args.dims}) if args.dims else [full]
    output_powers = [1.0] if args.output_power is None else list(dict.fromkeys(float(v) for v in args.output_power))
    # "shrinkage" -> validation selection; "shrinkage/dims" with --dims; "pool_power/..." with
    # --pool-power; ".../output_power" with --output-power; "position_scale/..." with --position-scale
    candidates: dict[str, float] = {}
    # (selection, shrinkage, dims, pool power, output power, -|log position scale|, position scale, model, figures)
    chosen: tuple[float, float, int, float, float, float, float, AirCode, dict[str, Any]] | None = None
    candidate_label = "/".join([*(["position scale"] if args.position_scale else []), *(["pool power"] if args.pool_power else []),
                                "shrinkage", *(["dims"] if args.dims else []), *(["output power"] if args.output_power else [])])
    for scale, power in itertools.product(scales, powers):
        scaled = model if scale == 1.0 else with_position_scale(model, scale)
        if power == powers[0]:  # the pooled sum (or the output) under this scale, for every power
            fitted = as_stored(scaled if powers == [None] else pooled_input(scaled))
            a_in = output_features(fitted, [(p.positions_a, p.descriptors_a) for p in pairs])
            b_in = output_features(fitted, [(p.positions_b, p.descriptors_b) for p in pairs])
        start = scaled if power is None else pooled_input(scaled, power)
        a = a_in if power is None else power_normalise(torch.from_numpy(a_in), power).numpy()
        b = b_in if power is None else power_normalise(torch.from_numpy(b_in), power).numpy()
        for value in args.shrinkage:
            projection, mean = fit_whitening(a, b, value)
            basis = discriminant_basis(a, b, projection, mean) if min(dims_candidates) < full else None
            for dims in dims_candidates:
                reduced = projection if basis is None else reduce_whitening(projection, basis, dims)
                folded = as_stored(fold_whitening(start, reduced, mean))
                for output_power in output_powers:
                    whitened = folded if output_power == 1.0 else with_output_power(folded, output_power)
                    scored = score_validation(whitened, *sets)
                    key = "/".join([*([f"{scale:g}"] if args.position_scale else []),
                                    *([f"{power:g}"] if power is not None else []), f"{value:g}",
                                    *([str(dims)] if args.dims else []), *([f"{output_power:g}"] if args.output_power else [])])
                    logger.info("%s %s: validation selection %.4f", candidate_label, key, scored["selection"])
                    candidates[key] = scored["selection"]
                    # Only the best so far is kept (each is a full model); ties go to the stronger
                    # shrinkage, then to more directions, then to the milder powers, then to the
                    # scale nearest 1.
                    rank = (scored["selection"], value, dims, 1.0 if power is None else power, output_power, -abs(math.log(scale)))
                    if chosen is None or rank > chosen[:6]:
                        chosen = (*rank, scale, whitened, scored)
    assert chosen is not None  # argparse's nargs="+" gives at least one shrinkage
    _, shrinkage, dims, pool_power, output_power, _, position_scale, best, figures = chosen
    reduction = f", the {dims} of {full} whitened directions along which objects differ most" if dims < full else ""
    if args.pool_power is not None:
        reduction += f"; fitted on the pooled sum to the power {pool_power:g} (W_o replaced)"
    if args.output_power is not None:
        reduction += f"; whitened output to the signed power {output_power:g}"
    if args.position_scale is not None:
        reduction += f"; key-point positions read times {position_scale:g}"
    if figures["selection"] <= base["selection"]:
        logger.warning("no whitening beat the input on validation (%.4f <= %.4f); writing the best anyway",
                       figures["selection"], base["selection"])

    stage = {
        "steps": f"0 (learned whitening of {info.id}, folded into W_o and b_o)",
        "note": (
            f"aircode-db whiten: P = (C_S + {shrinkage:g} * mean eigenvalue * I)^(-1/2) of the pair differences of "
            f"{len(pairs)} positive pairs{reduction} ({args.views_per_image} views of {len(records)} training images, the input's "
            f"training views); {'position scale, ' if args.position_scale else ''}{'pool power, ' if args.pool_power else ''}shrinkage{', dims' if args.dims else ''}"
            f"{', output power' if args.output_power else ''} chosen on validation among "
            f"{str(scales) + ' x ' if args.position_scale else ''}{str(powers) + ' x ' if args.pool_power else ''}{list(args.shrinkage)}{' x ' + str(dims_candidates) if args.dims else ''}"
            f"{' x ' + str(output_powers) if args.output_power else ''} "
            f"(selection {figures['selection']:.4f} vs {base['selection']:.4f} for the input)"
        ),
    }
    card = {
        "model": MODEL_DESCRIPTION,
        "keypoints": info.keypoints,
        "model_conf": dict(best.conf),
        "exported": f"learned whitening of {info.id} (shrinkage {shrinkage:g}{reduction}), folded into the output layer; "
        f"chosen on validation (selection {figures['selection']:.4f} vs {base['selection']:.4f})",
        # The input's own card (its training run) stays readable, without the stages listed below.
        "whitened_from": {"path": str(args.weights), "weights_id": info.id,
                          "model_card": {k: v for k, v in card_in.items() if k != "training_stages"}},
        "whitening": {
            "method": "learned whitening of the output before normalisation (Radenovic et al. 2018): "
            "P = (C_S + shrinkage * mean eigenvalue * I)^(-1/2), y -> P (y - mu)",
            "data": list(args.data),
            "num_train_images": len(records),
            "num_train_images_mirrored": sum(1 for r in records if r.mirrored),  # of num_train_images (--mirror-images)
            "num_pairs": len(pairs),
            "views_per_image": args.views_per_image,
            "seed": args.seed,
            "view": view,
            **({"deformation": bend} if bend is not None else {}),  # absent = no bends
            "shrinkage": shrinkage,
            **({"dims": dims, "dims_candidates": dims_candidates,
                "reduction": "P <- U_k U_k^T P, U_k the top-k eigenvectors of the covariance of the whitened "
                "training outputs (the directions along which objects differ most)"} if args.dims else {}),
            **({"pool_power": pool_power, "pool_power_candidates": powers,
                "fitted_on": "the pooled sum to the power pool_power (W_o replaced by P / c); candidates keyed "
                "pool_power/shrinkage" + ("/dims" if args.dims else "") + ("/output_power" if args.output_power else "")}
               if args.pool_power else {}),
            **({"output_power": output_power, "output_power_candidates": output_powers,
                "output_power_method": "y -> sign(y) |y|^output_power after the whitening, before normalisation "
                "(Jegou & Chum 2012; AirCode conf output_power)"} if args.output_power else {}),
            **({"position_scale": position_scale, "position_scale_candidates": scales,
                "position_scale_method": "the position encoder's first layer weight times position_scale "
                "(positions read times it), whitened afresh under each; candidates keyed position_scale/..."}
               if args.position_scale else {}),
            "candidates": candidates,
            "validation_input": base,
        },
        **validation_card(args.val_data, len(val_records), sets, figures),
        "training_stages": [*(card_in.get("training_stages") or []), stage],
    }
    if "keypoint_conf" in card_in:
        card["keypoint_conf"] = card_in["keypoint_conf"]
    card["whitening"]["keypoint_conf"] = dict(extractor.conf)  # the key-points the fit and its validation saw
    record_object_scales(card, best, val_records, extractor, args.object_scales, val_data=args.val_data,
                         keypoint_conf=args.object_keypoint_conf,
                         cache_dir=args.cache_dir, view_conf=val_view)
    weights_id = write_chosen_weights(args.out, best, keypoints=info.keypoints, card=card)
    print(json.dumps({"weights_id": weights_id, "shrinkage": shrinkage, **({"dims": dims} if args.dims else {}),
                      **({"pool_power": pool_power} if args.pool_power else {}),
                      **({"output_power": output_power} if args.output_power else {}),
                      **({"position_scale": position_scale} if args.position_scale else {}),
                      "selection": figures["selection"],
                      "input_selection": base["selection"], "threshold": figures["threshold"]}))
    return 0
