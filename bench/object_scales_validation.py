"""Validation AP of objects (regions) described at several image scales, as the service describes a whole frame.

    python bench/object_scales_validation.py --cache-dir runs/.cache/keypoints
    python bench/object_scales_validation.py --object-scales 1 1+0.71 1+0.71+0.5 1+0.71+0.5+0.35 --seeds 1234

The trainer's validation objects (coco128 val2017 images 1-40, ``validation_conf``: by mask, by box,
and both again against warped views that are also bent), each object against its warped view. A
row ``1+0.71+0.5`` detects the key-points again on both views resized by each scale
(``ScaledExtractor``), encodes each object's key-points inside its region at that scale as its own
set, and describes the object by the normalised sum over the scales where it has a pair
(``pool_over_scales``); ``1`` is the service's encoding of a region. The objects are those of scale
1 (the served pairs), matched across scales by image and instance index; one without a pair at a
smaller scale (too few key-points there) is described by the scales it has. The neighbour-box set
of the trainer is left out: its boxes are drawn against each scale's own key-points, so they are
not the same boxes at two scales. Prints each set's AP per row, the mean over the four sets, and
the gain over ``1`` on the same objects in the same run.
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
from _machine import machine_line
from aircode_server.encoder.keypoints import ScaledExtractor, build_keypoint_extractor
from aircode_server.encoder.regions import check_frame_scales
from aircode_server.encoder.weights import default_weights_path, load_weights
from aircode_server.training.data import load_datasets
from aircode_server.training.validate import build_validation_pairs, encode_pair_side, revisit_metrics

SETS = {"mask": {}, "box": {"boxes": True}, "bent": {"bent": True}, "bent_box": {"boxes": True, "bent": True}}


def parse_scales(text: str) -> tuple[float, ...]:
    try:
        return check_frame_scales([float(v) for v in text.split("+")])
    except ValueError as exc:
        raise SystemExit(f"bad --object-scales {text!r}: {exc}") from None


def sum_over_scales(reference: list, per_scale: dict[float, tuple[list, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Both sides' descriptors of the ``reference`` objects: each the normalised sum of its rows at every
    scale where it has a pair. ``per_scale[v] = (pairs, side a rows, side b rows)``."""
    keys = [(p.image_index, p.object_index) for p in reference]
    sums = [np.zeros((len(keys), next(iter(per_scale.values()))[1].shape[1]), np.float64) for _ in "ab"]
    where = {k: i for i, k in enumerate(keys)}
    for pairs, a, b in per_scale.values():
        for row, p in enumerate(pairs):
            i = where.get((p.image_index, p.object_index))
            if i is not None:
                sums[0][i] += a[row]
                sums[1][i] += b[row]
    return tuple((s / np.linalg.norm(s, axis=1, keepdims=True)).astype(np.float32) for s in sums)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default=None, help="AirCode weights (default: the shipped file)")
    parser.add_argument("--object-scales", nargs="+", default=["1", "1+0.71", "1+0.71+0.5", "1+0.71+0.5+0.35"],
                        metavar="S+S+...", help="image scales of each object, 1 first, each set its own row")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1234], help="warp seeds (1234 = the trainer's)")
    parser.add_argument("--val-data", default=VALIDATION)
    parser.add_argument("--max-images", type=int, default=40)
    parser.add_argument("--cache-dir", default=None, help="key-point cache of the trainer (runs/.cache/keypoints)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--sets", nargs="+", choices=sorted(SETS), default=list(SETS))
    parser.add_argument("--quick", action="store_true", help="3 images, two rows, the mask set")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.max_images, args.object_scales, args.sets = 3, ["1", "1+0.71"], ["mask"]
    torch.set_num_threads(args.threads)
    rows = {text: parse_scales(text) for text in args.object_scales}
    if "1" not in rows:
        rows = {"1": (1.0,), **rows}
    scales = sorted({v for ss in rows.values() for v in ss}, reverse=True)
    model, info = load_weights(args.weights or default_weights_path("sift"), keypoints="sift")
    encoder = model.optimize_for_inference("fp32")
    records = load_datasets([args.val_data], split="val")[: args.max_images]
    extractor = build_keypoint_extractor("sift")
    scores: dict[tuple[str, str], list[float]] = {(r, s): [] for r in rows for s in args.sets}
    counts: dict[str, list[int]] = {s: [] for s in args.sets}
    for seed in args.seeds:
        for name in args.sets:
            per_scale = {}
            for v in scales:
                pairs = build_validation_pairs(records, ScaledExtractor(extractor, v), cache_dir=args.cache_dir,
                                               conf={"seed": seed}, **SETS[name])
                pairs = [p for p in pairs if p.object_index >= 0]
                per_scale[v] = (pairs, encode_pair_side(encoder, pairs, "a"), encode_pair_side(encoder, pairs, "b"))
            reference = per_scale[1.0][0]
            counts[name].append(len(reference))
            for text, ss in rows.items():
                a, b = sum_over_scales(reference, {v: per_scale[v] for v in ss})
                scores[text, name].append(revisit_metrics(a, b)["ap"])
            print(f"seed {seed} {name}: {len(reference)} objects; " + ", ".join(
                f"{t} {scores[t, name][-1]:.4f}" for t in rows), file=sys.stderr, flush=True)
    table = []
    for text in rows:
        aps = {s: float(np.mean(scores[text, s])) for s in args.sets}
        mean = float(np.mean(list(aps.values())))
        base = float(np.mean([np.mean(scores["1", s]) for s in args.sets]))
        table.append({"object_scales": list(rows[text]), "ap": aps, "mean": mean, "gain": mean - base,
                      "gain_by_set": {s: aps[s] - float(np.mean(scores["1", s])) for s in args.sets}})
    result = {"weights_id": info.id, "machine": machine_line(), "images": len(records), "seeds": args.seeds,
              "objects": counts, "rows": table}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"# {result['machine']}; weights {info.id}; {len(records)} images, seeds {args.seeds}, objects {counts}")
        print("| object scales | " + " | ".join(args.sets) + " | mean | gain |")
        print("|---|" + "---:|" * (len(args.sets) + 2))
        for r in table:
            print(f"| {'+'.join(f'{v:g}' for v in r['object_scales'])} | "
                  + " | ".join(f"{r['ap'][s]:.4f} ({r['gain_by_set'][s]:+.4f})" for s in args.sets)
                  + f" | {r['mean']:.4f} | {r['gain']:+.4f} |")
    return result


if __name__ == "__main__":
    main()
