"""Validation AP of objects whose key-points come from another SIFT configuration (more per frame, weaker ones).

    python bench/keypoint_conf_validation.py --cache-dir runs/.cache/keypoints \\
        --confs '{"max_keypoints": 4096}' '{"max_keypoints": -1}' '{"max_keypoints": -1, "contrast_threshold": 0.02}'

On the extractor's own conf a frame keeps its strongest SIFT key-points (``max_keypoints``, 2048) and
a region takes those inside it, its ``max_keypoints_per_object`` strongest. A small or weakly textured
object in a textured frame then gets few key-points, or fewer than 5 and is skipped. (Since stage 34
the service cuts regions from encoder.regions.OBJECT_KEYPOINT_CONF's key-points instead, chosen with
this bench.) Each ``--confs`` candidate
(SiftExtractor conf overrides) detects the key-points of the trainer's validation images and their
warped views again; the objects are described as the service describes a region, at
``--object-scales`` (the served 1+0.71+0.5+0.35: each scale's key-points detected on the resized view
under the same conf, the normalised sum over scales). Every candidate is scored on **the same objects**
as the extractor's own conf, row ``own`` (those usable under it, matched by image and instance index),
by mask, by box and both against bent views, over ``--seeds``; it prints each set's AP, the mean, the
gain over ``own`` in the same run, and how many objects each conf can describe at all (its coverage).
Without ``--confs`` the candidate is the served OBJECT_KEYPOINT_CONF. ``--box-ownership`` scores each
candidate again with the boxes of each view sharing out their overlaps (row ``CONF+own``: the served
cut since regions.BOX_KEYPOINT_OWNERSHIP; masks are cut as before). ``--box-jitter F`` moves each edge
of every box of the warped views by up to F of its size, as a detector's boxes miss their objects.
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
from _machine import machine_line
from _object_bench import add_object_validation_args, load_object_validation
from aircode_server.encoder.keypoints import build_keypoint_extractor
from aircode_server.encoder.regions import (
    OBJECT_KEYPOINT_CONF,
    OBJECT_SCALES,
    object_scales_key,
)
from aircode_server.training.validate import (
    SharedViews,
    object_scale_sides,
    parse_object_scales,
    revisit_metrics,
    sum_objects_over_scales,
)
from tqdm import tqdm


def describe(model, records, extractor, scales, *, seed, name, view_conf, cache_dir, views):
    """{(image, object): (view-a row, view-b row)} of one set, the objects described at ``scales``."""
    per_scale = object_scale_sides(model, records, extractor, scales, name, seed=seed, views=views,
                                   cache_dir=cache_dir, view_conf=view_conf)
    reference = per_scale[scales[0]][0]
    a, b = sum_objects_over_scales(reference, [per_scale[v] for v in scales])
    return {(p.image_index, p.object_index): (a[i], b[i]) for i, p in enumerate(reference)}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_object_validation_args(parser)
    parser.add_argument("--confs", nargs="+", default=[json.dumps(OBJECT_KEYPOINT_CONF["sift"])], metavar="JSON",
                        help="candidate SIFT conf overrides, e.g. '{\"max_keypoints\": -1}' (default: the served objects'; "
                        "the extractor's own conf, row 'own', is always scored)")
    parser.add_argument("--object-scales", type=parse_object_scales, default=OBJECT_SCALES, metavar="S+S+...")
    parser.add_argument("--box-ownership", action="store_true",
                        help="also score each candidate with the key-points of partly overlapping boxes shared out "
                        "(regions.owned_keypoints; row 'CONF+own'); masks are unchanged")
    parser.add_argument("--box-jitter", type=float, default=0.0, metavar="F",
                        help="move each edge of every box of the warped view by up to F of its size, as a detector's "
                        "box misses its object (views' box_jitter; every row; 0 = the exact boxes)")
    parser.add_argument("--quick", action="store_true", help="3 images, scales 1+0.71, the mask set")
    args = parser.parse_args(argv)
    try:
        confs = {"own": {}, **{text: json.loads(text) for text in args.confs}}
        extractors = {label: build_keypoint_extractor("sift", **conf) for label, conf in confs.items()}
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        parser.error(f"--confs: {exc}")
    if args.quick:
        args.max_images, args.object_scales, args.sets = 3, (1.0, 0.71), ["mask"]
    inference, info, records, view_conf = load_object_validation(args)
    if not 0.0 <= args.box_jitter < 0.5:
        parser.error(f"--box-jitter must lie in [0, 0.5), got {args.box_jitter}")
    if args.box_jitter:
        view_conf = {**view_conf, "box_jitter": args.box_jitter}
    # Each row: (its extractor's conf label, its view); the ownership rows share their conf's key-points.
    rows_of = {c: (c, view_conf) for c in confs}
    if args.box_ownership:
        rows_of.update({f"{c}+own": (c, {**view_conf, "box_keypoint_ownership": True}) for c in confs if c != "own"})

    found: dict[tuple[str, str], list[dict[str, float]]] = {(c, s): [] for c in rows_of for s in args.sets}
    coverage: dict[tuple[str, str], int] = {}
    features = {(c, v): {} for c in confs for v in args.object_scales}  # key-points once per conf and scale
    bar = tqdm(total=len(args.seeds) * len(args.sets) * len(rows_of), desc="sets", file=sys.stderr)
    for seed in args.seeds:
        shared = {}
        for c in confs:
            shared[c] = {(v, bent): SharedViews() for v in args.object_scales for bent in (False, True)}
            for (v, _), views in shared[c].items():
                views.features = features[c, v]
        for name in args.sets:
            rows = {}
            for c, (label, view) in rows_of.items():
                rows[c] = describe(inference, records, extractors[label], args.object_scales, seed=seed, name=name,
                                   view_conf=view, cache_dir=args.cache_dir, views=shared[label])
                coverage[c, name] = len(rows[c])
                bar.update(1)
            keys = list(rows["own"])  # the own conf's objects, in its order
            for c in rows_of:
                missing = [k for k in keys if k not in rows[c]]
                if missing:
                    raise SystemExit(f"conf {c} cannot describe {len(missing)} of the own conf's objects ({name}), e.g. {missing[0]}")
                a = np.stack([rows[c][k][0] for k in keys])
                b = np.stack([rows[c][k][1] for k in keys])
                found[c, name].append(revisit_metrics(a, b))
            print(f"seed {seed} {name}: " + ", ".join(f"{c} {found[c, name][-1]['ap']:.4f}" for c in rows_of),
                  file=sys.stderr, flush=True)
    bar.close()
    table = []
    for c in rows_of:
        ap = {s: float(np.mean([m["ap"] for m in found[c, s]])) for s in args.sets}
        table.append({"conf": c, "ap": ap, "mean": float(np.mean(list(ap.values()))),
                      "threshold": {s: float(np.mean([m["threshold"] for m in found[c, s]])) for s in args.sets},
                      "coverage": {s: coverage[c, s] for s in args.sets}})
    base = table[0]
    for r in table:
        r["gain"] = r["mean"] - base["mean"]
        r["gain_by_set"] = {s: r["ap"][s] - base["ap"][s] for s in args.sets}
    result = {"weights_id": info.id, "machine": machine_line(), "images": len(records), "seeds": args.seeds,
              "max_keypoints_per_object": view_conf.get("max_keypoints_per_object"),
              "object_scales": list(args.object_scales), "box_jitter": args.box_jitter, "objects": base["coverage"],
              "rows": table}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"# {result['machine']}; weights {info.id}; {len(records)} images, seeds {args.seeds}, "
              f"objects at scales {object_scales_key(args.object_scales)} cut at {result['max_keypoints_per_object']} key-points, "
              f"the own conf's objects {base['coverage']}" + (f", boxes jittered by {args.box_jitter:g}" if args.box_jitter else ""))
        print("| SIFT conf | " + " | ".join(args.sets) + " | mean | gain | objects it describes |")
        print("|---|" + "---:|" * (len(args.sets) + 3))
        for r in table:
            print(f"| {r['conf']} | " + " | ".join(f"{r['ap'][s]:.4f} ({r['gain_by_set'][s]:+.4f})" for s in args.sets)
                  + f" | {r['mean']:.4f} | {r['gain']:+.4f} | "
                  + ", ".join(f"{s} {r['coverage'][s]}" for s in args.sets) + " |")
        print("\nbest-F1 thresholds (match = score > threshold; the mask one is the service's min_score):")
        for r in table:
            print(f"  {r['conf']}: " + ", ".join(f"{s} {r['threshold'][s]:.4f}" for s in args.sets))
    return result


if __name__ == "__main__":
    main()
