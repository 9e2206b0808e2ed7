"""``aircode-db whiten-frames``: whole frames' own learned whitening, objects untouched.

The learned whitening folded into W_o (``aircode-db whiten``) is fitted on every kind of
positive pair at once, and objects outnumber whole frames about eight to one there. A region-
less frame (a relocalization query, a stored place) is pooled over its boxes as the service
serves it (encoder.regions.frame_pooling_sets), and the ways two views of one place differ
(another framing, a crop that shares a third of it) are its own. This fits a second whitening
on the final, pooled frame descriptors of whole-frame pairs of the training images only, each
described as the service describes it: the normalised sum of its pooled descriptors at the image
scales ``--frame-scales`` (default encoder.regions.FRAME_SCALES, the service's default), frames
that some scale cannot describe left out. ``--bent-seeds`` adds pairs whose warped view is also
bent by a smooth random displacement field (the trainer's bent validation objects' field): two
photos of a place differ by parallax as well, which moves its points locally as no homography does.
``--sequence-pairs DIR[:STRIDE]`` adds real pairs, as Radenovic et al. fit theirs on real matching
pairs: every STRIDE-th frame of a camera path (a folder of frames in name order, e.g.
bench/fetch_visp_sequences.sh's), frames kept ``--sequence-gaps LOW HIGH`` apart paired, each frame
described as the service describes a region-less frame (EncoderPipeline at ``--frame-scales``).

    C_S = sum over frame pairs (D_a - D_b)(D_a - D_b)^T / (2 n) = V diag(lambda) V^T
    D'  = normalize(P (D - mu)),  P = (C_S + s * mean(lambda) * I)^(-1/2)

and stores it in low rank: up to a positive scale P = I - V diag(c) V^T with c = 1 -
sqrt(f / (lambda + f)), f = s * mean(lambda), of which the ``--rank`` directions with the largest
lambda (the largest c) are kept as the buffers frame_basis / frame_shrink / frame_mean (AirCode
conf ``frame_whitening_rank``). The shrinkage s is chosen on the validation frames: each frame
against a seeded crop of its warped view under two crop ranges (50-100 % and 30-60 % of its
width and height, bench/frame_pooling_validation.py's), the mean over ``--val-seeds``. Gains
are measured against the unwhitened input, or against the frame whitening of ``--against`` (a
shipped file of the same tensors, applied to the same frames). A candidate must gain at least
``--min-gain`` frame AP on the mean of the two crops and lose no more than ``--max-loss`` under
either; the best mean gain wins. Nothing is written when none does (exit 1).

    aircode-db whiten-frames in.pt --out out.pt --data ../shared/datasets/coco128 \\
        --val-data ../shared/datasets/coco128::val2017 --val-max-images 40 --mirror-images \\
        --against server/aircode_server/weights/aircode_sift.pt
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..encoder.aircode import AirCode
from ..encoder.keypoints import ScaledExtractor, build_keypoint_extractor
from ..encoder.pipeline import EncoderPipeline
from ..encoder.regions import (
    FRAME_SCALES,
    MAX_KEYPOINTS_PER_OBJECT,
    check_frame_scales,
    pool_over_scales,
)
from ..encoder.weights import (
    WeightsError,
    as_stored,
    card_training_option,
    load_weights,
)
from .train import add_mirror_arg, gap_pairs, parse_sequence_pairs
from .validate import (
    average_precision,
    build_validation_pairs,
    build_validation_sets,
    encode_pair_side,
    score_validation,
    validation_card,
    validation_conf,
    validation_view,
    write_chosen_weights,
)
from .whiten import load_trained_input, training_and_validation_records

logger = logging.getLogger("aircode_server.training")

DEFAULT_SHRINKAGE = (0.1, 0.3, 1.0, 3.0, 10.0)
VALIDATION_CROPS = ((0.5, 1.0), (0.3, 0.6))


def fit_frame_whitening(a: np.ndarray, b: np.ndarray, shrinkage: float, rank: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mu, B, c) from whole-frame pairs (rows of ``a`` and ``b``, two views' descriptors):
    P = (C_S + shrinkage * mean eigenvalue * I)^(-1/2) scaled to I - B diag(c) B^T, the ``rank``
    eigenvectors of C_S with the largest eigenvalues kept (module docstring)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 2 or len(a) < 1:
        raise ValueError(f"need two (n, D) arrays of the same shape, got {a.shape} and {b.shape}")
    if not shrinkage > 0:
        raise ValueError(f"shrinkage must be > 0, got {shrinkage}")
    if not 1 <= rank <= a.shape[1]:
        raise ValueError(f"rank must lie in [1, {a.shape[1]}], got {rank}")
    diff = a - b
    eigenvalues, vectors = np.linalg.eigh(diff.T @ diff / (2 * len(diff)))
    eigenvalues = np.clip(eigenvalues, 0.0, None)[::-1]
    vectors = vectors[:, ::-1]
    floor = float(shrinkage) * max(float(eigenvalues.mean()), 1e-12)
    shrink = 1.0 - np.sqrt(floor / (eigenvalues[:rank] + floor))
    return np.concatenate([a, b]).mean(axis=0), np.ascontiguousarray(vectors[:, :rank]), shrink


def with_frame_whitening(model: AirCode, mean: np.ndarray, basis: np.ndarray, shrink: np.ndarray) -> AirCode:
    """A copy of ``model`` (same tensors) with this whole-frame whitening (conf frame_whitening_rank)."""
    copy = AirCode({**dict(model.conf), "frame_whitening_rank": int(basis.shape[1])})
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("frame_")}
    state.update(frame_mean=torch.from_numpy(np.asarray(mean, np.float32)),
                 frame_basis=torch.from_numpy(np.asarray(basis, np.float32)),
                 frame_shrink=torch.from_numpy(np.asarray(shrink, np.float32)))
    copy.load_state_dict(state)
    return copy.eval()


def frame_pairs(records, extractor, *, crop, seed: int, cache_dir, bent: bool = False) -> list:
    """Whole-frame pairs of ``records``: each frame against a seeded crop of its warped view,
    with ``bent`` also bent by a smooth random displacement field (validation's bent_deformation)."""
    return build_validation_pairs(records, extractor, cache_dir=cache_dir, frames=True, bent=bent,
                                  conf={"frame_crop": [float(v) for v in crop], "seed": int(seed),
                                        "frame_max_keypoints": MAX_KEYPOINTS_PER_OBJECT})


def frame_pair_sides(encoder, records, extractor, *, scales, crop, seed: int, cache_dir,
                     progress=None, bent: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Both views' unwhitened frame descriptors of ``records``' whole-frame pairs (frame_pairs),
    each the normalised sum of its pooled descriptors at the image ``scales``, as the service
    describes a region-less frame before its frame whitening. A frame with too few key-points at
    some scale drops out of that scale's pairs; the frames every scale describes are kept.
    ``progress``: a tqdm bar, advanced once per scale (key-points) and once per scale and side."""
    def step(value):
        if progress is not None:
            progress.update(1)
        return value

    by_scale = {v: step(frame_pairs(records, ScaledExtractor(extractor, v), crop=crop, seed=seed, cache_dir=cache_dir,
                                    bent=bent))
                for v in scales}
    common = set.intersection(*({p.image_index for p in ps} for ps in by_scale.values()))
    by_scale = [[p for p in ps if p.image_index in common] for ps in by_scale.values()]
    a, b = (pool_over_scales([step(encode_pair_side(encoder, ps, side, whiten=False)) for ps in by_scale]) for side in "ab")
    return a, b


def sequence_pair_sides(pipeline: EncoderPipeline, folder: Path, *, stride: int,
                        gaps: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Both sides of the real pairs of one camera path: every ``stride``-th frame of ``folder`` (name
    order) described by ``pipeline`` as the service describes a region-less frame (unwhitened when its
    weights have no frame whitening, as whiten-frames' input), and every two frames kept ``gaps[0]`` to
    ``gaps[1]`` apart paired (a frame without a descriptor drops out of its pairs)."""
    from ..evaluation.datasets import list_images  # the eval's image suffixes
    from ..evaluation.harness import load_gray

    frames = list_images(folder)[::stride]
    if len(frames) < 2:
        raise ValueError(f"{folder} has {len(frames)} frame(s) at stride {stride}; a camera path needs at least 2")
    described: dict[int, np.ndarray] = {}
    for i, path in enumerate(frames):
        objects = pipeline.encode(load_gray(path)).objects
        if objects:
            described[i] = objects[0].descriptor
    pairs = gap_pairs(list(described), gaps)
    if not pairs:
        raise ValueError(f"{folder}: no two described frames lie {gaps[0]}-{gaps[1]} frames apart at stride {stride}")
    return (np.stack([described[i] for i, _ in pairs]).astype(np.float32),
            np.stack([described[j] for _, j in pairs]).astype(np.float32))


def same_tensors(model: AirCode, other: AirCode) -> bool:
    """Whether two models differ at most in their frame whitening."""
    mine = {k: v for k, v in model.state_dict().items() if not k.startswith("frame_")}
    theirs = {k: v for k, v in other.state_dict().items() if not k.startswith("frame_")}
    return mine.keys() == theirs.keys() and all(theirs[k].shape == v.shape and torch.equal(theirs[k].float(), v.float())
                                                for k, v in mine.items())


def frame_ap(model, sides: list[tuple[np.ndarray, np.ndarray]]) -> float:
    """Mean over draws of the frame AP (all frame pairs between the two views) after the
    model's frame whitening; ``sides``: the unwhitened pooled descriptors of each draw."""
    aps = []
    for a, b in sides:
        wa, wb = model.whiten_frames(a), model.whiten_frames(b)
        aps.append(average_precision(wa @ wb.T, np.eye(len(a), dtype=bool)))
    return float(np.mean(aps))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="aircode-db whiten-frames",
        description="fit whole frames' own learned whitening on training frame pairs, the shrinkage chosen on validation frames",
    )
    p.add_argument("weights", type=Path, help="trained weights file (save_weights), without a frame whitening")
    p.add_argument("--out", type=Path, required=True, help="the weights with the frame whitening (+ .json model card beside it)")
    p.add_argument("--data", action="append", required=True, metavar="PATH[::SPLIT]",
                   help="training images (as aircode-db train --data); the validation images are held out by file name")
    p.add_argument("--val-data", action="append", required=True, metavar="PATH[::SPLIT]")
    p.add_argument("--val-max-images", type=int, default=None)
    p.add_argument("--max-images", type=int, default=None, help="first N training images (a quick run)")
    add_mirror_arg(p, "fit")
    p.add_argument("--seeds", type=int, nargs="+", default=[101, 102],
                   help="warp seeds of the training frame pairs, one pair per image and seed")
    p.add_argument("--bent-seeds", type=int, nargs="+", default=[],
                   help="warp seeds of more training frame pairs whose warped view is also bent (a smooth random "
                   "displacement field, as parallax moves a place's points between two photos; the trainer's bent "
                   "validation objects' field), one pair per image and seed (default: none)")
    p.add_argument("--sequence-pairs", type=parse_sequence_pairs, action="append", default=[], metavar="DIR[:STRIDE]",
                   help="real pairs too: frames of this camera path (every STRIDE-th, name order) --sequence-gaps apart; "
                   "repeat for more paths (never a validation or evaluation sequence)")
    p.add_argument("--sequence-gaps", type=int, nargs=2, default=[1, 16], metavar=("LOW", "HIGH"),
                   help="frames kept LOW to HIGH apart are a real pair")
    p.add_argument("--fit-crop", type=float, nargs=2, default=[0.3, 1.0], metavar=("LOW", "HIGH"),
                   help="the training pairs' warped crop, LOW-HIGH of the width and height (both validation ranges inside)")
    p.add_argument("--val-seeds", type=int, nargs="+", default=[1234, 1, 2], help="warp seeds of the validation frames")
    p.add_argument("--shrinkage", type=float, nargs="+", default=list(DEFAULT_SHRINKAGE))
    p.add_argument("--rank", type=int, default=256, help="whitened directions kept (the rest of P is the identity)")
    p.add_argument("--frame-scales", type=float, nargs="+", default=list(FRAME_SCALES), metavar="S",
                   help="image scales of each frame, 1 first (default: the service's, "
                   f"{' '.join(f'{v:g}' for v in FRAME_SCALES)}; 1 = the frame alone)")
    p.add_argument("--against", type=Path, default=None, metavar="WEIGHTS",
                   help="measure gains against this file's frame whitening (same tensors as the input, e.g. the "
                   "shipped file) instead of the unwhitened input")
    p.add_argument("--min-gain", type=float, default=0.005,
                   help="frame AP a candidate must gain on the mean of the two validation crops (default 0.005)")
    p.add_argument("--max-loss", type=float, default=0.001,
                   help="frame AP a candidate may lose under either validation crop (default 0.001)")
    p.add_argument("--cache-dir", type=Path, default=None, help="key-point cache shared with aircode-db train")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--no-progress", action="store_true")
    return p


def whiten_frames_main(argv: list[str] | None = None) -> int:
    """Entry point of ``aircode-db whiten-frames``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.out.resolve() == args.weights.resolve():
        parser.error(f"--out {args.out} is the input; write the new weights elsewhere")
    try:
        scales = check_frame_scales(args.frame_scales)
    except ValueError as exc:
        parser.error(f"--frame-scales: {exc}")
    if any(not s > 0 for s in args.shrinkage):
        parser.error(f"--shrinkage values must be > 0, got {args.shrinkage}")
    if not 0.0 <= args.fit_crop[0] <= args.fit_crop[1] <= 1.0 or args.fit_crop[0] == 0.0:
        parser.error(f"--fit-crop must satisfy 0 < LOW <= HIGH <= 1, got {args.fit_crop}")
    if not 1 <= args.sequence_gaps[0] <= args.sequence_gaps[1]:
        parser.error(f"--sequence-gaps must satisfy 1 <= LOW <= HIGH, got {args.sequence_gaps}")
    for folder, _ in args.sequence_pairs:
        if not folder.is_dir():
            parser.error(f"--sequence-pairs {folder}: no such folder")
    for flag in ("val_max_images", "max_images"):
        if getattr(args, flag) is not None and getattr(args, flag) < 2:
            parser.error(f"--{flag.replace('_', '-')} must be >= 2, got {getattr(args, flag)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    model, info = load_trained_input(parser, args.weights, "frame whitening", frame_whitening_ok=True)
    if not 1 <= args.rank <= model.output_dim:
        parser.error(f"--rank must lie in [1, {model.output_dim}], got {args.rank}")
    if model.frame_whitening_rank:
        parser.error(f"{args.weights} already whitens its whole frames; fit on the weights it was made from")
    against = None
    if args.against is not None:
        try:
            against, against_info = load_weights(args.against)
        except (OSError, WeightsError) as exc:
            parser.error(f"--against {args.against}: {exc}")
        if not against.frame_whitening_rank:
            parser.error(f"--against {args.against} does not whiten its whole frames; leave --against out to measure "
                         "gains against the unwhitened input")
        if not same_tensors(model, against) or against_info.keypoints != info.keypoints:
            parser.error(f"--against {args.against} is not {args.weights} with a frame whitening (other tensors or "
                         "key-points); gains against it would not be the whitening's")
    read = training_and_validation_records(args)
    if read is None:
        return 2
    records, val_records = read
    if len(records) < 2 or len(val_records) < 2:
        logger.error("need at least 2 training and 2 validation images, got %d and %d", len(records), len(val_records))
        return 2

    extractor = build_keypoint_extractor(info.keypoints)
    stored = as_stored(model)
    encoder = stored.optimize_for_inference("fp32")
    progress = not args.no_progress
    steps = 3 * len(scales)  # per seed: each scale's key-points, then its two sides' encoding
    fit_a, fit_b = [], []
    # The real pairs first: a camera path that cannot give pairs is named before the long part.
    real: list[dict] = []
    pipeline = (EncoderPipeline(keypoints=info.keypoints, weights_path=args.weights, num_threads=args.threads,
                                frame_scales=tuple(scales)) if args.sequence_pairs else None)
    for folder, stride in tqdm(args.sequence_pairs, desc="camera paths", disable=not progress):
        try:
            side_a, side_b = sequence_pair_sides(pipeline, folder, stride=stride, gaps=tuple(args.sequence_gaps))
        except ValueError as exc:
            logger.error("--sequence-pairs: %s", exc)
            return 2
        fit_a.append(side_a)
        fit_b.append(side_b)
        real.append({"path": str(folder), "stride": stride, "pairs": len(side_a)})
    num_real = sum(r["pairs"] for r in real)
    fits = [(seed, False) for seed in args.seeds] + [(seed, True) for seed in args.bent_seeds]
    num_bent = 0
    with tqdm(total=steps * len(fits), desc="training frame pairs", disable=not progress) as bar:
        sides_of = {"scales": scales, "cache_dir": args.cache_dir, "progress": bar}
        for seed, bent in fits:
            side_a, side_b = frame_pair_sides(encoder, records, extractor, crop=args.fit_crop, seed=seed, bent=bent,
                                              **sides_of)
            fit_a.append(side_a)
            fit_b.append(side_b)
            num_bent += len(side_a) if bent else 0
    a, b = np.concatenate(fit_a), np.concatenate(fit_b)
    logger.info("fitting on %d whole-frame pairs (%d of them bent, %d real from %d camera paths) of %d training images "
                "at image scales %s", len(a), num_bent, num_real, len(real), len(records), list(scales))
    val_sides: dict[tuple[float, float], list[tuple[np.ndarray, np.ndarray]]] = {}
    with tqdm(total=steps * len(args.val_seeds) * len(VALIDATION_CROPS), desc="validation frames", disable=not progress) as bar:
        sides_of = {"scales": scales, "cache_dir": args.cache_dir, "progress": bar}
        for crop in VALIDATION_CROPS:
            for seed in args.val_seeds:
                val_sides.setdefault(crop, []).append(
                    frame_pair_sides(encoder, val_records, extractor, crop=crop, seed=seed, **sides_of))
    reference = stored if against is None else as_stored(against)
    base = {f"{lo:g}-{hi:g}": frame_ap(reference, sides) for (lo, hi), sides in val_sides.items()}
    logger.info("%s %s: frame AP %s", "input" if against is None else "against", (info if against is None else against_info).id,
                base)

    candidates: dict[str, dict[str, float]] = {}
    chosen: tuple[float, float, AirCode] | None = None  # (mean gain, shrinkage, model)
    for value in dict.fromkeys(float(v) for v in args.shrinkage):
        candidate = as_stored(with_frame_whitening(model, *fit_frame_whitening(a, b, value, args.rank)))
        aps = {f"{lo:g}-{hi:g}": frame_ap(candidate, sides) for (lo, hi), sides in val_sides.items()}
        gains = {k: aps[k] - base[k] for k in aps}
        candidates[f"{value:g}"] = {**{f"frame_ap {k}": v for k, v in aps.items()}, **{f"gain {k}": v for k, v in gains.items()}}
        logger.info("shrinkage %g: frame AP %s (gains %s)", value, {k: round(v, 4) for k, v in aps.items()},
                    {k: round(v, 4) for k, v in gains.items()})
        mean_gain = float(np.mean(list(gains.values())))
        passes = mean_gain >= args.min_gain and min(gains.values()) >= -args.max_loss
        if passes and (chosen is None or (mean_gain, value) > chosen[:2]):
            chosen = (mean_gain, value, candidate)
    measured = "input_frame_ap" if against is None else "against_frame_ap"
    if chosen is None:
        logger.error("no shrinkage gained %.4f frame AP on the mean of the validation crops without losing more than "
                     "%.4f under either; nothing written", args.min_gain, args.max_loss)
        print(json.dumps({"written": False, measured: base, "candidates": candidates}))
        return 1
    _, shrinkage, best = chosen

    card_in = dict(info.model_card or {})
    sets = build_validation_sets(val_records, extractor, cache_dir=args.cache_dir,
                                 view_conf=validation_view(card_training_option(card_in, "view")))
    figures = score_validation(best, *sets)
    logger.info("chosen shrinkage %g: six-set validation selection %.4f", shrinkage, figures["selection"])
    stage = {
        "steps": f"0 (whole frames of {info.id} whitened on their own, objects untouched)",
        "note": f"aircode-db whiten-frames: P = (C_S + {shrinkage:g} * mean eigenvalue * I)^(-1/2) of the pooled frame "
        f"descriptors (image scales {'+'.join(f'{v:g}' for v in scales)}) of {len(a)} whole-frame pairs of "
        f"{len(records)} training images (crops {args.fit_crop[0]:g}-"
        f"{args.fit_crop[1]:g}, seeds {args.seeds}{f', bent seeds {args.bent_seeds}' if args.bent_seeds else ''})"
        f"{f' and {num_real} real pairs of {len(real)} camera paths' if real else ''}, "
        f"rank {args.rank}; shrinkage chosen on validation frames among "
        f"{list(candidates)}",
    }
    card = {
        **card_in,
        "model_conf": dict(best.conf),
        "exported": f"{info.id} with whole frames whitened on their own (shrinkage {shrinkage:g}, rank {args.rank}), "
        f"chosen on validation frames (frame AP {candidates[f'{shrinkage:g}']}; "
        f"{'input' if against is None else 'against ' + against_info.id} {base})",
        "frame_whitening": {
            "method": "D -> normalize((I - B diag(c) B^T)(D - mu)) for a region-less frame's pooled descriptor only: "
            "the learned whitening (C_S + s * mean eigenvalue * I)^(-1/2) of its frame-pair differences, up to scale, "
            "in its rank largest directions",
            "input": {"path": str(args.weights), "weights_id": info.id},
            "data": list(args.data),
            "num_train_images": len(records),
            "num_train_images_mirrored": sum(1 for r in records if r.mirrored),
            "num_pairs": len(a),
            "frame_scales": list(scales),
            "seeds": list(args.seeds),
            **({"bent_seeds": list(args.bent_seeds), "num_bent_pairs": num_bent,
                "bent_deformation": dict(validation_conf["bent_deformation"])} if args.bent_seeds else {}),
            **({"sequence_pairs": real, "sequence_gaps": list(args.sequence_gaps), "num_real_pairs": num_real}
               if real else {}),
            "fit_crop": [float(v) for v in args.fit_crop],
            "rank": int(args.rank),
            "shrinkage": shrinkage,
            "validation_crops": [list(c) for c in VALIDATION_CROPS],
            "validation_seeds": list(args.val_seeds),
            "min_gain": float(args.min_gain),
            "max_loss": float(args.max_loss),
            **({"input_frame_ap": base} if against is None else
               {"against": {"path": str(args.against), "weights_id": against_info.id}, "against_frame_ap": base}),
            "candidates": candidates,
        },
        **validation_card(args.val_data, len(val_records), sets, figures),
        "training_stages": [*(card_in.get("training_stages") or []), stage],
    }
    card.pop("weights_id", None)
    weights_id = write_chosen_weights(args.out, best, keypoints=info.keypoints, card=card)
    print(json.dumps({"written": True, "weights_id": weights_id, "shrinkage": shrinkage, "selection": figures["selection"],
                      "threshold": figures["threshold"], measured: base, "candidates": candidates}))
    return 0
