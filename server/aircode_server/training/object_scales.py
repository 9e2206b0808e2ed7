"""``aircode-db object-scales``: score describing objects at several image scales on validation,
and record each candidate's match threshold on the weights' model card.

The service describes an object (a region a client sends) at ``AIRCODE_OBJECT_SCALES``
(encoder.regions.OBJECT_SCALES): the region's key-points are cut again from those detected on the
frame resized by each scale, each scale's set is encoded, and the descriptor is their normalised
sum. The tensors do not change, so neither does the weights id, but the scores do: an object's
best-F1 threshold at four scales is not its threshold at one. This tool scores each
``--object-scales`` candidate on the trainer's validation objects (by mask, by box, and both
against bent views: validate.object_scale_rows) and writes the weights again with the card's
``object_scales``: every candidate's figures and thresholds, so that a server that describes
objects at one of them takes its default ``min_score`` from there (the best-F1 mask threshold on
validation, as the card's ``threshold`` is for scale 1). Each candidate is scored under each
``--keypoint-confs`` (the objects' key-point conf overrides, ``AIRCODE_OBJECT_KEYPOINT_CONF``;
default: the extractor's own and the service's, encoder.regions.OBJECT_KEYPOINT_CONF), its
thresholds keyed ``scales[;key-point conf]`` (regions.object_encoding_key). It ranks the candidates
by their mean AP and says which it would serve; the served defaults stay in the code.

    aircode-db object-scales in.pt --out out.pt --object-scales 1 1+0.71 1+0.71+0.5 1+0.71+0.5+0.35 \\
        --val-data ../shared/datasets/coco128::val2017 --val-max-images 40
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from ..encoder.keypoints import build_keypoint_extractor
from ..encoder.regions import (
    OBJECT_KEYPOINT_CONF,
    object_scales_key,
    parse_keypoint_conf,
)
from ..encoder.weights import card_training_option
from .validate import (
    object_scales_card,
    parse_object_scales,
    validation_view,
    write_chosen_weights,
)
from .whiten import add_validation_args, load_trained_input, validation_records

logger = logging.getLogger("aircode_server.training")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="aircode-db object-scales",
        description="score objects described at several image scales on validation, and record each candidate's "
        "match threshold on the weights' model card",
    )
    p.add_argument("weights", type=Path, help="trained weights file (save_weights)")
    p.add_argument("--out", type=Path, required=True, help="the weights with the card's object_scales (+ .json beside it)")
    p.add_argument("--object-scales", type=parse_object_scales, nargs="+", required=True, metavar="S+S+...",
                   help="candidate image scales, 1 first, joined by '+' (scale 1 alone is always scored)")
    p.add_argument("--keypoint-confs", type=parse_keypoint_conf, nargs="+", default=None, metavar="JSON",
                   help="the objects' key-point conf overrides each candidate is scored under, as the service's "
                   "AIRCODE_OBJECT_KEYPOINT_CONF ({} = the extractor's own conf; default: {} and the service's served "
                   "overrides for the weights' backend)")
    add_validation_args(p)
    return p


def object_scales_main(argv: list[str] | None = None) -> int:
    """Entry point of ``aircode-db object-scales``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.out.resolve() == args.weights.resolve():
        parser.error(f"--out {args.out} is the input; write the weights with their new card elsewhere")
    records = validation_records(parser, args)
    model, info = load_trained_input(parser, args.weights, "describing objects at other scales with", frame_whitening_ok=True)
    if records is None:
        return 2
    card_in = dict(info.model_card or {})
    extractor = build_keypoint_extractor(info.keypoints)
    confs = [{}, OBJECT_KEYPOINT_CONF.get(info.keypoints, {})] if args.keypoint_confs is None else args.keypoint_confs
    for conf in confs:
        try:
            build_keypoint_extractor(info.keypoints, **{**extractor.conf, **conf})
        except ValueError as exc:
            parser.error(f"--keypoint-confs {json.dumps(conf)}: {exc}")

    def report(seed: int, name: str, scored: dict) -> None:
        logger.info("%s objects: %s", name, ", ".join(f"{object_scales_key(r)} AP {m['ap']:.4f}" for r, m in scored.items()))

    try:
        entry = object_scales_card(model.optimize_for_inference("fp32"), records, extractor, args.object_scales,
                                   keypoint_confs=confs, val_data=args.val_data, cache_dir=args.cache_dir, on_set=report,
                                   view_conf=validation_view(card_training_option(card_in, "view")),
                                   input_weights={"path": str(args.weights), "weights_id": info.id})
    except ValueError as exc:  # fewer than 2 objects in a set
        logger.error("the validation data cannot score object scales: %s", exc)
        return 2
    card = {**card_in, "object_scales": entry}
    card.pop("weights_id", None)
    weights_id = write_chosen_weights(args.out, model, keypoints=info.keypoints, card=card)
    if weights_id != info.id:  # the tensors are the input's; only the card is new
        raise RuntimeError(f"wrote {weights_id}, expected the input's id {info.id}")
    print(json.dumps({"weights_id": weights_id, "best": entry["best"], "best_key": entry["best_key"],
                      "thresholds": entry["thresholds"], "mean_ap": {r["key"]: r["mean"] for r in entry["candidates"]}}))
    return 0
