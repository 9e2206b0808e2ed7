"""Same-place retrieval of whole frames along a real camera path: a validation of multi-view frames.

    python bench/sequence_validation.py                                  # served encoding and the baselines
    python bench/sequence_validation.py --frame-scales 1 1+0.71+0.5 1+0.71+0.5+0.35 --gaps 3 6-10 11-16
    python bench/sequence_validation.py --methods aircode --weights A/aircode_sift.pt B/aircode_sift.pt
    python bench/sequence_validation.py --methods aircode --keypoint-confs '{}' '{"contrast_threshold": 0.02}'
    python bench/sequence_validation.py --quick --json                   # smoke run (CI)

Every figure of the trainer's validation is a homography of one photo against itself; a place
seen again by a moving camera changes by parallax, occlusion, exposure and blur as well. This
bench scores that with real frames that no evaluation uses: the 17 frames of
``superglue_assets/assets/freiburg_sequence`` (TUM RGB-D fr3/long_office_household at ~1 Hz, a
camera walking around a desk; the dataset README lists them for demos, not evaluation). Each frame
queries the other frames and the 40 validation images of the trainer (coco128 val2017 images
1-40, held out of training: other places, the negatives); frames 1 to G apart (``--gaps G``), or
LOW to HIGH apart (``--gaps LOW-HIGH``: views from farther apart only), are its positives, other
frames are ignored (the same room, partly overlapping). Every frame is
described as the service describes a frame posted without regions (its pooling boxes, the
``--frame-scales``, the frame whitening); mean-pooling and VLAD (the eval's codebook, on coco128
train2017) get the same key-points at the same scales, as ``aircode-db eval`` gives them. Prints
mAP (each query's AP over its ranking, averaged), recall@1 and recall@5 per method, scale set and
gap, and the machine; with more than one method, each band's paired bootstrap over its queries
(``--bootstrap N`` resamples of stretches of ``--block`` consecutive frames, the same draws for
every method) gives every other method's mAP gain
on the band's first row with its 95 % interval and the share of resamples where it is ahead. With
one place and 17 queries it cannot rank close methods on its own (the intervals say how little):
it is a check that a frame-side change which helps homographies also helps real views.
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

import torch
from _datasets import DATASETS, VALIDATION  # bench/ is on sys.path when a script runs
from _machine import machine_line
from _retrieval_bench import (
    Band,
    add_common_args,
    build_methods,
    check_common_args,
    print_query_aps,
    print_rows,
    score_bands,
)
from aircode_server.evaluation.datasets import DatasetError, load_sequence
from aircode_server.evaluation.run import build_parser
from aircode_server.training.data import load_datasets

SEQUENCE = DATASETS / "superglue_assets" / "assets" / "freiburg_sequence"


def parse_gaps(text: str) -> tuple[int, int]:
    low, _, high = text.partition("-")
    try:
        gaps = (int(low), int(high)) if high else (1, int(low))
    except ValueError:
        raise SystemExit(f"bad --gaps {text!r}: write G or LOW-HIGH, e.g. 3 or 6-10") from None
    if not 1 <= gaps[0] <= gaps[1]:
        raise SystemExit(f"bad --gaps {text!r}: need 1 <= LOW <= HIGH")
    return gaps


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", type=Path, default=SEQUENCE, help="folder of a camera path's frames, in name order")
    parser.add_argument("--distractors", default=VALIDATION,
                        help="images of other places, the negatives (a dataset spec as --val-data; default the "
                        "trainer's validation split, of which --max-distractors are used)")
    parser.add_argument("--max-distractors", type=int, default=40)
    parser.add_argument("--stride", type=int, default=1, metavar="N",
                        help="every N-th frame of the folder only (a 30 Hz video moves little between frames); the gaps "
                        "count the frames kept")
    parser.add_argument("--gaps", type=parse_gaps, nargs="+", default=[(1, 3)], metavar="G|LOW-HIGH",
                        help="positives: frames 1..G (or LOW..HIGH) apart, other frames ignored; each its own rows")
    parser.add_argument("--block", type=int, default=3, metavar="L",
                        help="the bootstrap resamples stretches of L consecutive frames, not single frames: neighbouring "
                        "frames of one path see the same things, so they are not independent queries (1: single frames)")
    add_common_args(parser, quick_help="6 frames, 4 distractors, the frame alone, VLAD on 8 images",
                    bootstrap_help="resamples of the queries for each band's paired intervals of the first method's mAP "
                    "minus every other's (0: none)")
    args = parser.parse_args(argv)
    methods_wanted = check_common_args(args)
    if args.block < 1:
        raise SystemExit(f"--block must be >= 1, got {args.block}")
    torch.set_num_threads(args.threads)
    eval_defaults = build_parser().parse_args([])
    distractors = [r.path for r in load_datasets([args.distractors], split="val")[: args.max_distractors]]
    max_frames = None
    if args.quick:
        max_frames, distractors, args.frame_scales, args.gaps = 6, distractors[:4], [(1.0,)], [(1, 2)]
    try:  # a missing folder, too few frames, bad gaps: named before the model loads
        datasets = {gaps: load_sequence(args.sequence, distractors, min_gap=gaps[0], max_gap=gaps[1],
                                        max_frames=max_frames, stride=args.stride, name=args.sequence.name) for gaps in args.gaps}
    except DatasetError as exc:
        raise SystemExit(f"--sequence: {exc}") from None
    frames = next(iter(datasets.values())).queries
    pipelines, variants = build_methods(args.weights, methods_wanted, threads=args.threads,
                                        max_keypoints=eval_defaults.max_keypoints_per_object, cache_dir=args.cache_dir,
                                        quick=args.quick, progress=not args.json, keypoint_confs=args.keypoint_confs,
                                        sums=args.sums)
    # The counted queries are frames in path order: a bootstrap block is a stretch of --block of them.
    bands = [Band(ds, {"gaps": [low, high]}, lambda counted: counted // args.block, {"block": args.block})
             for (low, high), ds in datasets.items()]
    rows = score_bands(bands, variants, frame_scales=args.frame_scales,
                       max_keypoints=eval_defaults.max_keypoints_per_object, bootstrap=args.bootstrap,
                       seed=eval_defaults.seed, progress=not args.json, verify=args.verify)
    order = list(datasets)
    rows.sort(key=lambda r: order.index(tuple(r["gaps"])))  # by band, as asked; stable within it
    result = {"machine": machine_line(), "sequence": str(args.sequence), "stride": args.stride, "frames": len(frames),
              "distractors": len(distractors), "weights": [p.weights_id for p in pipelines], "rows": rows}
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        kept = f" (every {args.stride}-th frame)" if args.stride > 1 else ""
        print(f"{result['machine']}\n{len(frames)} frames{kept} of {args.sequence.name} against each other and "
              f"{len(distractors)} distractors; weights {', '.join(result['weights'])}")
        print_rows(rows, band_title="positives (gap)", band_cell=lambda r: f"{r['gaps'][0]}-{r['gaps'][1]}",
                   interval_note=f"Intervals: {args.bootstrap} paired bootstrap resamples of the band's queries in "
                   f"stretches of {args.block} consecutive frames.")
        if args.per_query:
            print_query_aps(rows, band_cell=lambda r: f"{r['gaps'][0]}-{r['gaps'][1]}")
    return result


if __name__ == "__main__":
    main()
