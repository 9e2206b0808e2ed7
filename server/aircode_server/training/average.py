"""``aircode-db average-weights``: the element-wise mean of AirCode weights files ("model soup").

Fine-tunes of one start that end in the same basin average into weights that often score
higher than each (Wortsman et al. 2022); the shipped default is such a mean. This command
makes one reproducible: every floating tensor (BatchNorm statistics too) is the float32 mean
of the inputs', integer counters their floor mean. With ``--val-data`` each input and the
mean are scored by the trainer's validation rule (validate.score_validation) and the mean's
best-F1 mask threshold becomes its card's ``threshold`` (the service's default
``min_score``); the card names the inputs with their figures.

    aircode-db average-weights a.pt b.pt --out mean.pt --val-data ../shared/datasets/coco128::val2017 --val-max-images 40
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

import torch

from ..encoder.aircode import AirCode
from ..encoder.keypoints import build_keypoint_extractor
from ..encoder.weights import (
    WeightsError,
    as_stored,
    card_training_option,
    load_weights,
)
from .data import DatasetError, load_datasets
from .train import MODEL_DESCRIPTION
from .validate import (
    add_object_scales_arg,
    build_validation_sets,
    record_object_scales,
    score_validation,
    validation_card,
    write_chosen_weights,
)

logger = logging.getLogger("aircode_server.training")


def shared_options(cards: list[dict[str, Any]], key: str) -> tuple[dict[str, Any], list[str]]:
    """The options under ``key`` (a card's training ``view`` or ``deformation``) that every card
    gives the same value, and the names of those they do not (left out)."""
    dicts = [dict(c.get(key) or {}) for c in cards]
    names = sorted(set().union(*dicts)) if dicts else []
    shared = {n: dicts[0][n] for n in names if all(n in d and d[n] == dicts[0][n] for d in dicts)}
    return shared, [n for n in names if n not in shared]


def average_states(models: list[AirCode]) -> dict[str, torch.Tensor]:
    """Element-wise mean of the models' state dicts: floating tensors summed in float32 in
    input order and divided (cast back to their dtype), integer ones (BatchNorm's
    num_batches_tracked) by floor division. Deterministic: the same inputs in the same order
    give the same bytes, so the same weights id."""
    if not models:
        raise ValueError("average_states needs at least one model")
    states = [m.state_dict() for m in models]
    keys = list(states[0])
    for i, state in enumerate(states[1:], start=1):
        if list(state) != keys or any(state[k].shape != states[0][k].shape for k in keys):
            raise ValueError(f"model {i} has other parameters than model 0 (another architecture)")
    mean: dict[str, torch.Tensor] = {}
    for k in keys:
        first = states[0][k]
        if first.is_floating_point():
            total = first.float()
            for state in states[1:]:
                total = total + state[k].float()  # from the first tensor, not 0: -0.0 stays -0.0
            mean[k] = (total / len(states)).to(first.dtype)
        else:
            mean[k] = torch.stack([s[k] for s in states]).sum(dim=0) // len(states)
    return mean


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="aircode-db average-weights",
        description="element-wise mean of AirCode weights files, scored on validation data",
    )
    p.add_argument("inputs", nargs="+", type=Path, help="weights files (save_weights), the same architecture and key-points")
    p.add_argument("--out", type=Path, required=True, help="the mean's weights file (+ .json model card beside it)")
    p.add_argument("--val-data", action="append", required=True, metavar="PATH[::SPLIT]",
                   help="validation images (as aircode-db train --val-data); the threshold comes from them")
    p.add_argument("--val-max-images", type=int, default=None)
    p.add_argument("--max-keypoints-per-object", type=int, default=None,
                   help="validation key-point cap per object (default: the inputs' cards' training view, else 256)")
    p.add_argument("--cache-dir", type=Path, default=None, help="key-point cache shared with aircode-db train")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    add_object_scales_arg(p, "the mean's")
    return p


def average_main(argv: list[str] | None = None) -> int:
    """Entry point of ``aircode-db average-weights``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if len(args.inputs) < 2:
        parser.error("give at least two weights files to average")
    if args.out.resolve() in {p.resolve() for p in args.inputs}:
        parser.error(f"--out {args.out} is one of the inputs; write the mean elsewhere")
    if args.threads:
        torch.set_num_threads(args.threads)
    models, infos = [], []
    for path in args.inputs:
        try:
            model, info = load_weights(path)
        except (OSError, WeightsError) as exc:
            parser.error(f"{path}: {exc}")
        models.append(model)
        infos.append(info)
    keypoints = {i.keypoints for i in infos}
    if len(keypoints) > 1:
        parser.error(f"the inputs were trained for different key-points {sorted(keypoints)}")
    if any(m.frame_whitening_rank for m in models):
        parser.error("an input whitens its whole frames on their own (aircode-db whiten-frames); average the weights "
                     "they were made from and refit the frames on the mean")
    if any(dict(m.conf) != dict(models[0].conf) for m in models):
        parser.error("the inputs have different model confs (architectures); only like weights average")
    if not all(i.trained for i in infos):
        parser.error("an input is marked untrained; averaging it in would ship random weights")
    try:
        val_records = load_datasets(args.val_data, split="val")
    except DatasetError as exc:
        logger.error("%s", exc)
        return 2
    if args.val_max_images is not None:
        val_records = val_records[: int(args.val_max_images)]

    # Each input's training options (a whitened file's are those of the weights it was whitened from).
    cards = [{**(i.model_card or {}), **{k: card_training_option(i.model_card, k) for k in ("view", "deformation")}}
             for i in infos]
    # The one training view option validation takes: the key-point cap per object.
    caps = {int(c["view"]["max_keypoints_per_object"]) for c in cards if "max_keypoints_per_object" in c["view"]}
    view: dict[str, Any] = {}
    if args.max_keypoints_per_object is not None:
        view["max_keypoints_per_object"] = args.max_keypoints_per_object
    elif len(caps) > 1:
        parser.error(f"the inputs' cards validated at different key-point caps {sorted(caps)}; "
                     "give --max-keypoints-per-object")
    elif caps:
        view["max_keypoints_per_object"] = caps.pop()
    extractor = build_keypoint_extractor(infos[0].keypoints)
    sets = build_validation_sets(val_records, extractor, cache_dir=args.cache_dir, view_conf=view)
    if len(sets[0]) < 2:
        logger.error("the validation data gave %d object pairs; need at least 2", len(sets[0]))
        return 2

    inputs = []
    for path, model, info in zip(args.inputs, models, infos):
        figures = score_validation(model, *sets)
        logger.info("%s (%s): validation selection %.4f", path, info.id, figures["selection"])
        inputs.append({"path": str(path), "weights_id": info.id, "validation": figures})
    mean = AirCode(dict(models[0].conf))
    mean.load_state_dict(average_states(models))
    mean = as_stored(mean)  # score what ships: the weights as the file stores them (float16)
    figures = score_validation(mean, *sets)
    best = max(inputs, key=lambda i: i["validation"]["selection"])
    logger.info("mean: validation selection %.4f (best input %.4f)", figures["selection"], best["validation"]["selection"])

    # The card's view is the training views the inputs share (aircode-db whiten fits its views
    # with them), with the cap validation used; options the inputs differ on are left out.
    training_view, differing = shared_options(cards, "view")
    deformation, bend_differs = shared_options(cards, "deformation")
    if differing or bend_differs:
        logger.warning("the inputs were trained with different %s; the card leaves them out (defaults)",
                       ", ".join([*differing, *(f"deformation.{n}" for n in bend_differs)]))
    training_view.update(view)
    stages: list[Any] = []
    for card in cards:
        for stage in card.get("training_stages") or []:
            if stage not in stages:
                stages.append(stage)
    card = {
        "model": MODEL_DESCRIPTION,
        "keypoints": infos[0].keypoints,
        "model_conf": dict(models[0].conf),
        "exported": "element-wise mean (BatchNorm statistics too) of " + ", ".join(i.id for i in infos),
        "averaged_from": inputs,
        "view": training_view,
        **({"deformation": deformation} if deformation and not bend_differs else {}),
        **validation_card(args.val_data, len(val_records), sets, figures),
    }
    if "keypoint_conf" in cards[0]:
        card["keypoint_conf"] = cards[0]["keypoint_conf"]
    if stages:
        card["training_stages"] = stages
    record_object_scales(card, mean, val_records, extractor, args.object_scales, val_data=args.val_data,
                         keypoint_conf=args.object_keypoint_conf,
                         cache_dir=args.cache_dir, view_conf=view)
    weights_id = write_chosen_weights(args.out, mean, keypoints=infos[0].keypoints, card=card)
    print(json.dumps({"weights_id": weights_id, "selection": figures["selection"], "threshold": figures["threshold"],
                      "inputs": {i["weights_id"]: i["validation"]["selection"] for i in inputs}}))
    return 0
