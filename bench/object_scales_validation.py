"""Validation AP of objects (regions) described at several image scales, as the service describes a whole frame.

    python bench/object_scales_validation.py --cache-dir runs/.cache/keypoints
    python bench/object_scales_validation.py --object-scales 1 1+0.71 1+0.71+0.5 1+0.71+0.5+0.35 --seeds 1234

The trainer's validation objects (coco128 val2017 images 1-40, ``validation_conf``, with the weights'
own key-point cap per object as the trainer and its tools validate: by mask, by box, and both again
against warped views that are also bent), each object against its warped view; ``aircode-db
object-scales`` scores the same rows and records their thresholds on the model card. A
row ``1+0.71+0.5`` detects the key-points again on both views resized by each scale
(``ScaledExtractor``), encodes each object's key-points inside its region at that scale as its own
set, and describes the object by the normalised sum over the scales where it has a pair
(``pool_over_scales``); ``1`` is the service's encoding of a region before stage 33. All on the
extractor's own key-points, as before stage 34 (bench/keypoint_conf_validation.py scores the objects'
key-point conf the service now cuts regions from). The objects are those of scale
1 (the served pairs), matched across scales by image and instance index; one without a pair at a
smaller scale (too few key-points there) is described by the scales it has. The neighbour-box set
of the trainer is left out: its boxes are drawn against each scale's own key-points, so they are
not the same boxes at two scales. Prints each set's AP per row, the mean over the four sets, the
gain over ``1`` on the same objects in the same run, and each set's best-F1 threshold (the mask
set's is the service's default ``min_score`` for the encoding).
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

from _machine import machine_line
from _object_bench import add_object_validation_args, load_object_validation
from aircode_server.encoder.keypoints import build_keypoint_extractor
from aircode_server.encoder.regions import object_scales_key
from aircode_server.training.validate import object_scale_rows, parse_object_scales


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_object_validation_args(parser)
    parser.add_argument("--object-scales", type=parse_object_scales, nargs="+",
                        default=[(1.0,), (1.0, 0.71), (1.0, 0.71, 0.5), (1.0, 0.71, 0.5, 0.35)],
                        metavar="S+S+...", help="image scales of each object, 1 first, each set its own row")
    parser.add_argument("--quick", action="store_true", help="3 images, two rows, the mask set")
    args = parser.parse_args(argv)
    if args.quick:
        args.max_images, args.object_scales, args.sets = 3, [(1.0,), (1.0, 0.71)], ["mask"]
    rows = {object_scales_key(ss): ss for ss in args.object_scales}
    if "1" not in rows:  # scale 1, the served encoding before stage 33, is always scored
        rows = {"1": (1.0,), **rows}
    model, info, records, view_conf = load_object_validation(args)

    def report(seed: int, name: str, scored: dict) -> None:
        print(f"seed {seed} {name}: " + ", ".join(f"{'+'.join(f'{v:g}' for v in r)} {m['ap']:.4f}" for r, m in scored.items()),
              file=sys.stderr, flush=True)

    table = object_scale_rows(model, records, build_keypoint_extractor("sift"), list(rows.values()), cache_dir=args.cache_dir,
                              seeds=args.seeds, sets=args.sets, on_set=report, view_conf=view_conf)
    base = table[list(rows).index("1")]
    for r in table:
        r["gain"] = r["mean"] - base["mean"]
        r["gain_by_set"] = {s: r["ap"][s] - base["ap"][s] for s in args.sets}
    counts = table[0]["num_objects"]
    result = {"weights_id": info.id, "machine": machine_line(), "images": len(records), "seeds": args.seeds,
              "max_keypoints_per_object": view_conf.get("max_keypoints_per_object"),
              "objects": counts, "rows": table}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"# {result['machine']}; weights {info.id}; {len(records)} images, seeds {args.seeds}, objects {counts} cut at "
              f"{result['max_keypoints_per_object']} key-points")
        print("| object scales | " + " | ".join(args.sets) + " | mean | gain |")
        print("|---|" + "---:|" * (len(args.sets) + 2))
        for r in table:
            print(f"| {'+'.join(f'{v:g}' for v in r['object_scales'])} | "
                  + " | ".join(f"{r['ap'][s]:.4f} ({r['gain_by_set'][s]:+.4f})" for s in args.sets)
                  + f" | {r['mean']:.4f} | {r['gain']:+.4f} |")
        print("\nbest-F1 thresholds (match = score > threshold; the service's min_score is the mask one):")
        for r in table:
            print(f"  {'+'.join(f'{v:g}' for v in r['object_scales'])}: "
                  + ", ".join(f"{s} {r['threshold'][s]:.4f}" for s in args.sets))
    return result


if __name__ == "__main__":
    main()
