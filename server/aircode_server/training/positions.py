"""``aircode-db scale-positions``: read a trained encoder's key-point positions at another scale
(and, with ``--centre-sigma``, weight its pooling by where they lie in the box).

The position encoder maps a key-point's position in its object's box ([-1, 1] per axis) to a
16-d code; its first layer is linear, so a scale s on the positions is a scale s on that
layer's weight (``whiten.with_position_scale``). s > 1 makes the codes of two places in the box
differ more, s < 1 less. Each ``--scale`` is scored by the trainer's validation rule
(validate.score_validation) and the best one is written, with its best-F1 mask threshold as its
card's ``threshold`` (the service's default ``min_score``); nothing else changes.

``--centre-sigma`` adds a grid of centre weights (AirCode conf ``centre_sigma``: each key-point
enters the pooled sum weighted by exp(-|p|^2 / (2 sigma^2)), 0 = none), scored with every
scale; without it the input's weighting stays.

    aircode-db scale-positions in.pt --out out.pt --scale 1 1.25 1.5 \\
        --val-data ../shared/datasets/coco128::val2017 --val-max-images 40
    aircode-db scale-positions in.pt --out out.pt --scale 1 --centre-sigma 0 1.2 1 0.8 \\
        --val-data ../shared/datasets/coco128::val2017 --val-max-images 40
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path
from typing import Any

from ..encoder.aircode import MIN_CENTRE_SIGMA, valid_centre_sigma
from ..encoder.keypoints import build_keypoint_extractor
from ..encoder.weights import as_stored, card_training_option
from .validate import (
    add_object_scales_arg,
    build_validation_sets,
    record_object_scales,
    score_validation,
    validation_card,
    validation_view,
    write_chosen_weights,
)
from .whiten import (
    add_validation_args,
    load_trained_input,
    validation_records,
    with_centre_sigma,
    with_position_scale,
)

logger = logging.getLogger("aircode_server.training")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="aircode-db scale-positions",
        description="scale the key-point positions a trained encoder reads (its position encoder's first layer), "
        "the scale chosen on validation",
    )
    p.add_argument("weights", type=Path, help="trained weights file (save_weights)")
    p.add_argument("--out", type=Path, required=True, help="the rescaled weights file (+ .json model card beside it)")
    p.add_argument("--scale", type=float, nargs="+", required=True, metavar="S",
                   help="candidate scales (> 0; 1 = the input as it is); validation picks one")
    p.add_argument("--centre-sigma", type=float, nargs="+", default=None, metavar="SIGMA",
                   help="also candidate centre weights of the pooling (AirCode conf centre_sigma: key-points weighted "
                   f"by exp(-|p|^2 / (2 sigma^2)), p in the box's [-1, 1]; 0 = none, else >= {MIN_CENTRE_SIGMA}), "
                   "each scored with every scale (default: the input's)")
    add_validation_args(p)
    add_object_scales_arg(p, "the rescaled")
    return p


def scale_positions_main(argv: list[str] | None = None) -> int:
    """Entry point of ``aircode-db scale-positions``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.out.resolve() == args.weights.resolve():
        parser.error(f"--out {args.out} is the input; write the rescaled weights elsewhere")
    if any(not s > 0 for s in args.scale):
        parser.error(f"--scale values must be > 0, got {args.scale}")
    if args.centre_sigma is not None and not all(valid_centre_sigma(v) for v in args.centre_sigma):
        parser.error(f"--centre-sigma values must be 0 (none) or finite and >= {MIN_CENTRE_SIGMA}, got {args.centre_sigma}")
    val_records = validation_records(parser, args)
    model, info = load_trained_input(parser, args.weights, "rescaling")
    if val_records is None:
        return 2
    card_in = dict(info.model_card or {})
    extractor = build_keypoint_extractor(info.keypoints)
    sets = build_validation_sets(val_records, extractor, cache_dir=args.cache_dir,
                                 view_conf=validation_view(card_training_option(card_in, "view")))
    if len(sets.masks) < 2:
        logger.error("the validation data gave %d object pairs; need at least 2", len(sets.masks))
        return 2

    candidates: dict[str, float] = {}
    # (selection, -|log s|, sigma kept, s, sigma, model, figures)
    chosen: tuple[float, float, bool, float, float, Any, dict[str, Any]] | None = None
    sigmas = [model.centre_sigma] if args.centre_sigma is None else list(dict.fromkeys(float(v) for v in args.centre_sigma))
    for scale in dict.fromkeys(float(v) for v in args.scale):
        rescaled = with_position_scale(model, scale)
        for sigma in sigmas:
            variant = rescaled if sigma == model.centre_sigma else with_centre_sigma(rescaled, sigma)
            scaled = as_stored(variant)  # score what ships: float16 storage
            figures = score_validation(scaled, *sets)
            label = f"{scale:g}" if args.centre_sigma is None else f"{scale:g}/sigma {sigma:g}"
            logger.info("position scale %s: validation selection %.4f", label, figures["selection"])
            candidates[label] = figures["selection"]
            # ties go to the scale nearest 1, then to the input's centre weight
            rank = (figures["selection"], -abs(math.log(scale)), sigma == model.centre_sigma)
            if chosen is None or rank > chosen[:3]:
                chosen = (*rank, scale, sigma, scaled, figures)
    assert chosen is not None  # argparse's nargs="+" gives at least one scale
    _, _, _, scale, sigma, best, figures = chosen
    weighting = f", pooled with centre weight sigma {sigma:g}" if args.centre_sigma is not None else ""
    as_is = "1" if args.centre_sigma is None else f"1/sigma {model.centre_sigma:g}"

    stage = {
        "steps": f"0 (positions of {info.id} read times {scale:g}{weighting})",
        "note": f"aircode-db scale-positions: the position encoder's first layer weight times {scale:g}{weighting}, "
        f"chosen on validation among {list(candidates)} (selection {figures['selection']:.4f}; "
        f"{candidates.get(as_is, float('nan')):.4f} as it was)",
    }
    card = {
        **card_in,
        "model_conf": dict(best.conf),
        "exported": f"{info.id} with its key-point positions read times {scale:g} (the position encoder's first layer "
        f"weight times it){weighting}, chosen on validation (selection {figures['selection']:.4f})",
        "position_scale": {
            "scale": scale,
            "candidates": candidates,
            "input": {"path": str(args.weights), "weights_id": info.id},
            "method": "the position encoder's first linear layer weight times scale: the positions ([-1, 1] in the "
            "object's box) are read times scale",
        },
        **({"centre_sigma": {
            "sigma": sigma,
            "candidates": sigmas,
            "input_sigma": model.centre_sigma,
            "method": "each key-point's x^L * x^C enters the pooled sum weighted by exp(-|p|^2 / (2 sigma^2)), p its "
            "position in the box ([-1, 1] per axis), the weights rescaled to sum to the set's count; 0 = none",
        }} if args.centre_sigma is not None else {}),
        **validation_card(args.val_data, len(val_records), sets, figures),
        "training_stages": [*(card_in.get("training_stages") or []), stage],
    }
    card.pop("weights_id", None)
    # The input's card may carry object_scales thresholds of its own tensors: scored again for these.
    record_object_scales(card, best, val_records, extractor, args.object_scales, val_data=args.val_data,
                         keypoint_conf=args.object_keypoint_conf,
                         cache_dir=args.cache_dir, view_conf=card_training_option(card_in, "view"))
    weights_id = write_chosen_weights(args.out, best, keypoints=info.keypoints, card=card)
    print(json.dumps({"weights_id": weights_id, "position_scale": scale, "centre_sigma": sigma, "selection": figures["selection"],
                      "threshold": figures["threshold"], "candidates": candidates}))
    return 0
