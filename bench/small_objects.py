"""Validation AP on small objects: the trainer's validation pairs with each view cut to a few key-points.

    python bench/small_objects.py                              # the shipped weights
    python bench/small_objects.py runs/s13/aircode_sift.pt runs/whiten15/aircode_sift.pt --cache-dir runs/.cache/keypoints
    python bench/small_objects.py --quick --json               # smoke run (CI)

Objects: the mask and the box pairs of the trainer's validation images (coco128 val2017 images
1-40 against their seeded warped views, as ``aircode-db train`` validates), each view then cut
to a seeded random 8-40 of its key-points (``views.subsample_keypoints``, the training option
``--subsample-keypoints``), as a small or far object is a few points. Never the evaluation sets.
Prints, per weights file, the AP of the pairs as they are and cut down.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for sub in ("server", "schemas"):
    if str(ROOT / sub) not in sys.path:
        sys.path.insert(0, str(ROOT / sub))

import numpy as np
import torch
from _datasets import VALIDATION  # bench/ is on sys.path when a script runs
from aircode_server.encoder.keypoints import build_keypoint_extractor
from aircode_server.encoder.weights import default_weights_path, load_weights
from aircode_server.training.data import load_datasets
from aircode_server.training.validate import build_validation_pairs, evaluate_model
from aircode_server.training.views import ObjectPair, subsample_keypoints


def cut_down(pairs: list[ObjectPair], sizes: list[int], seed: int) -> list[ObjectPair]:
    """Each view of each pair cut to a seeded random subset of ``sizes`` [low, high] key-points."""
    rng = np.random.default_rng(seed)
    conf = {"subsample_keypoints": sizes, "min_keypoints": 5}
    out = []
    for p in pairs:
        pa, da = subsample_keypoints(p.positions_a, p.descriptors_a, rng, conf)
        pb, db = subsample_keypoints(p.positions_b, p.descriptors_b, rng, conf)
        out.append(ObjectPair(p.image_index, p.object_index, pa, da, pb, db))
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="*", help="weights files (default: the shipped one)")
    parser.add_argument("--val-data", default=VALIDATION, help="validation images PATH[::SPLIT]")
    parser.add_argument("--max-images", type=int, default=40)
    parser.add_argument("--keypoints", type=int, nargs=2, default=[8, 40], metavar=("LOW", "HIGH"),
                        help="key-points kept per view, drawn log-uniformly")
    parser.add_argument("--seed", type=int, default=99)
    parser.add_argument("--cache-dir", default=None, help="key-point cache of the trainer (runs/.cache/keypoints)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="2 images (smoke run)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if not 5 <= args.keypoints[0] <= args.keypoints[1]:
        parser.error(f"--keypoints needs 5 <= LOW <= HIGH, got {args.keypoints}")
    torch.set_num_threads(args.threads)
    records = load_datasets([args.val_data], split="val")[: 2 if args.quick else args.max_images]
    extractor = build_keypoint_extractor("sift")
    sets = {}
    for kind, boxes in (("mask", False), ("box", True)):
        # The trainer's validation cut (its 128 key-point cap), then the small-object cut.
        pairs = build_validation_pairs(records, extractor, cache_dir=args.cache_dir,
                                       view_conf={"max_keypoints_per_object": 128}, boxes=boxes)
        sets[kind] = pairs
        sets[f"small_{kind}"] = cut_down(pairs, list(args.keypoints), args.seed)
    result = {"val_data": args.val_data, "images": len(records), "keypoints": list(args.keypoints),
              "objects": {k: len(v) for k, v in sets.items()}, "rows": []}
    for path in args.weights or [str(default_weights_path("sift"))]:
        model, info = load_weights(path, keypoints="sift")
        aps = {f"{k}_ap": evaluate_model(model, v)["ap"] for k, v in sets.items()}
        aps["small_mean_ap"] = float(np.mean([aps["small_mask_ap"], aps["small_box_ap"]]))
        result["rows"].append({"weights": str(path), "weights_id": info.id, **aps})
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"{result['objects']['mask']} mask / {result['objects']['box']} box pairs of {len(records)} validation "
              f"images ({args.val_data}); small = each view cut to {args.keypoints[0]}-{args.keypoints[1]} key-points")
        for r in result["rows"]:
            print(f"{r['weights_id']} ({r['weights']}): mask AP {r['mask_ap']:.4f}, box AP {r['box_ap']:.4f}; "
                  f"small mask AP {r['small_mask_ap']:.4f}, small box AP {r['small_box_ap']:.4f}, "
                  f"mean {r['small_mean_ap']:.4f}")
    return result


if __name__ == "__main__":
    main()
