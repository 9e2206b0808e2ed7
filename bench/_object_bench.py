"""What the two validation benches of objects share (object_scales_validation.py,
keypoint_conf_validation.py): their common options, and the weights, validation images and
validation view they read."""

from __future__ import annotations

import argparse
from typing import Any

import torch
from _datasets import VALIDATION
from aircode_server.encoder.weights import (
    card_training_option,
    default_weights_path,
    load_weights,
)
from aircode_server.training.data import load_datasets
from aircode_server.training.validate import OBJECT_SCALE_SETS, validation_view


def add_object_validation_args(parser: argparse.ArgumentParser) -> None:
    """--weights, --seeds, --val-data, --max-images, --cache-dir, --threads, --sets,
    --max-keypoints-per-object, --json."""
    parser.add_argument("--weights", default=None, help="AirCode weights (default: the shipped file)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1234], help="warp seeds (1234 = the trainer's)")
    parser.add_argument("--val-data", default=VALIDATION)
    parser.add_argument("--max-images", type=int, default=40)
    parser.add_argument("--cache-dir", default=None, help="key-point cache of the trainer (runs/.cache/keypoints)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--sets", nargs="+", choices=sorted(OBJECT_SCALE_SETS), default=list(OBJECT_SCALE_SETS))
    parser.add_argument("--max-keypoints-per-object", type=int, default=None, metavar="N",
                        help="key-points an object keeps, its strongest (default: the weights' training view's cap, "
                        "as the trainer validates; the service keeps Settings.max_keypoints_per_object)")
    parser.add_argument("--json", action="store_true")


def load_object_validation(args: argparse.Namespace) -> tuple[Any, Any, list, dict[str, Any]]:
    """Sets the threads; -> (the weights' fp32 inference model, their WeightsInfo, the first
    --max-images validation images, the view the trainer and its tools validate with: the weights'
    own key-point cap per object, or --max-keypoints-per-object)."""
    torch.set_num_threads(args.threads)
    if args.max_keypoints_per_object is not None and args.max_keypoints_per_object < 5:
        raise SystemExit(f"--max-keypoints-per-object must be >= 5, got {args.max_keypoints_per_object}")
    model, info = load_weights(args.weights or default_weights_path("sift"), keypoints="sift")
    records = load_datasets([args.val_data], split="val")[: args.max_images]
    view = validation_view(card_training_option(info.model_card, "view"))
    if args.max_keypoints_per_object is not None:
        view["max_keypoints_per_object"] = args.max_keypoints_per_object
    return model.optimize_for_inference("fp32"), info, records, view
