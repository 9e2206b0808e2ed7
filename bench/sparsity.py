"""Sparsity of AirCode's location features x^L on held-out objects (the paper: 700-800 of 2048 non-zero).

    python bench/sparsity.py                                   # the shipped weights
    python bench/sparsity.py runs/abl_with/aircode_sift.pt runs/abl_without/aircode_sift.pt
    python bench/sparsity.py --quick --json                    # smoke run (CI)

Objects: the masks of the trainer's validation images (coco128 val2017 images 1-40, original
views, as ``aircode-db train`` cuts them). Per weights file it prints the mean number of
non-zero entries of a key-point's location feature and the mean fraction of the 2048 entries
that at least one key-point of an object uses.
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
from aircode_server.encoder.aircode import AirCode
from aircode_server.encoder.keypoints import build_keypoint_extractor
from aircode_server.encoder.weights import default_weights_path, load_weights
from aircode_server.training.data import load_datasets
from aircode_server.training.validate import build_validation_pairs


def location_sparsity(model: AirCode, sets: list[tuple[np.ndarray, np.ndarray]], batch: int = 32) -> dict[str, float]:
    nonzero, used = [], []
    model.eval()
    with torch.no_grad():
        for start in range(0, len(sets), batch):
            data = AirCode.pad([(torch.from_numpy(p), torch.from_numpy(d)) for p, d in sets[start : start + batch]])
            location = model(data)["location"]
            for b in range(location.shape[0]):
                x = location[b][data["mask"][b]] > 0
                nonzero.append(float(x.sum(dim=1).float().mean()))
                used.append(float(x.any(dim=0).float().mean()))
    return {"nonzero_per_keypoint": float(np.mean(nonzero)), "of": int(model.output_dim),
            "fraction_used_per_object": float(np.mean(used)), "objects": len(sets)}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="*", help="weights files (default: the shipped one)")
    parser.add_argument("--val-data", default=VALIDATION, help="validation images PATH[::SPLIT]")
    parser.add_argument("--max-images", type=int, default=40)
    parser.add_argument("--cache-dir", default=None, help="key-point cache of the trainer (runs/.cache/keypoints)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="2 images (smoke run)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    records = load_datasets([args.val_data], split="val")[: 2 if args.quick else args.max_images]
    pairs = build_validation_pairs(records, build_keypoint_extractor("sift"), cache_dir=args.cache_dir)
    sets = [(p.positions_a, p.descriptors_a) for p in pairs]
    result = {"val_data": args.val_data, "images": len(records), "rows": []}
    for path in args.weights or [str(default_weights_path("sift"))]:
        model, info = load_weights(path, keypoints="sift")
        result["rows"].append({"weights": str(path), "weights_id": info.id, **location_sparsity(model, sets)})
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"{len(sets)} objects of {len(records)} validation images ({args.val_data})")
        for r in result["rows"]:
            print(f"{r['weights_id']} ({r['weights']}): {r['nonzero_per_keypoint']:.0f} of {r['of']} location entries "
                  f"non-zero per key-point; {r['fraction_used_per_object']:.3f} of the entries used per object")
    return result


if __name__ == "__main__":
    main()
