"""Same-place retrieval of whole frames along a real camera path: a validation of multi-view frames.

    python bench/sequence_validation.py                                  # served encoding and the baselines
    python bench/sequence_validation.py --frame-scales 1 1+0.71+0.5 1+0.71+0.5+0.35 --gaps 3 6-10 11-16
    python bench/sequence_validation.py --methods aircode --weights A/aircode_sift.pt B/aircode_sift.pt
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

import numpy as np
import torch
from _datasets import DATASETS, VALIDATION  # bench/ is on sys.path when a script runs
from _machine import machine_line
from aircode_server.encoder import EncoderPipeline
from aircode_server.encoder.regions import FRAME_SCALES
from aircode_server.evaluation.datasets import DatasetError, load_sequence
from aircode_server.evaluation.harness import (
    FeatureCache,
    Method,
    aircode_encoder,
    default_cache_dir,
    meanpool_encoder,
    vlad_encoder,
)
from aircode_server.evaluation.metrics import mean_average_precision, recall_at_k
from aircode_server.evaluation.protocol import evaluate_retrieval, retrieval_masks
from aircode_server.evaluation.run import build_parser, eval_vlad_codebook
from aircode_server.evaluation.stats import paired_bootstrap_mean
from aircode_server.training.data import load_datasets
from frame_pooling_validation import parse_scales  # bench/ is on sys.path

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
    parser.add_argument("--weights", type=Path, nargs="+", default=None,
                        help="AirCode weights, each its own rows (default: the shipped file)")
    parser.add_argument("--sequence", type=Path, default=SEQUENCE, help="folder of a camera path's frames, in name order")
    parser.add_argument("--distractors", default=VALIDATION,
                        help="images of other places, the negatives (a dataset spec as --val-data; default the "
                        "trainer's validation split, of which --max-distractors are used)")
    parser.add_argument("--max-distractors", type=int, default=40)
    parser.add_argument("--gaps", type=parse_gaps, nargs="+", default=[(1, 3)], metavar="G|LOW-HIGH",
                        help="positives: frames 1..G (or LOW..HIGH) apart, other frames ignored; each its own rows")
    parser.add_argument("--frame-scales", type=parse_scales, nargs="+", default=[tuple(FRAME_SCALES)], metavar="S+S+...",
                        help="image scales of each frame, each set its own rows (default: the service's)")
    parser.add_argument("--methods", default="aircode,meanpool,vlad", help="comma list of aircode, meanpool, vlad")
    parser.add_argument("--cache-dir", type=Path, default=None, help="key-point cache (default: the eval's)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="6 frames, 4 distractors, the frame alone, VLAD on 8 images")
    parser.add_argument("--bootstrap", type=int, default=1000, metavar="N",
                        help="resamples of the queries for each band's paired intervals of the first method's mAP minus "
                        "every other's (0: none)")
    parser.add_argument("--block", type=int, default=3, metavar="L",
                        help="the bootstrap resamples stretches of L consecutive frames, not single frames: neighbouring "
                        "frames of one path see the same things, so they are not independent queries (1: single frames)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    methods_wanted = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = set(methods_wanted) - {"aircode", "meanpool", "vlad"}
    if unknown or not methods_wanted:
        raise SystemExit(f"--methods: unknown {sorted(unknown)}" if unknown else "--methods is empty")
    if args.bootstrap < 0:
        raise SystemExit(f"--bootstrap must be >= 0, got {args.bootstrap}")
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
                                        max_frames=max_frames, name=args.sequence.name) for gaps in args.gaps}
    except DatasetError as exc:
        raise SystemExit(f"--sequence: {exc}") from None
    frames = next(iter(datasets.values())).queries
    weights = args.weights or [None]
    pipelines = [EncoderPipeline(weights_path=w, keypoints="sift", num_threads=args.threads,
                                 max_keypoints_per_object=eval_defaults.max_keypoints_per_object) for w in weights]
    cache_dir = args.cache_dir or default_cache_dir()
    features = FeatureCache(pipelines[0].extractor, cache_dir)
    methods: list[Method] = []
    if "aircode" in methods_wanted:
        methods += [Method("aircode" if len(pipelines) == 1 else f"aircode:{p.weights_id}", aircode_encoder(p),
                           info={"weights_id": p.weights_id}) for p in pipelines]
    if "meanpool" in methods_wanted:
        methods.append(Method("meanpool", meanpool_encoder))
    if "vlad" in methods_wanted:
        codebook = eval_vlad_codebook(DATASETS, features, cache_dir, max_images=8 if args.quick else None,
                                      progress=not args.json)
        methods.append(Method("vlad", vlad_encoder(codebook), info={"codebook": codebook.source}))
    rows = []
    for scales in args.frame_scales:
        # The frames are encoded once per scale set: every band ranks the same score matrix by its own labels.
        matrices: dict[str, np.ndarray] = {}
        evaluate_retrieval(next(iter(datasets.values())), methods, features, progress=not args.json,
                           max_keypoints=eval_defaults.max_keypoints_per_object, frame_scales=scales, scores_out=matrices)
        for (low, high), ds in datasets.items():
            positives, exclude = retrieval_masks(ds)
            band_rows, aps, counted = [], {}, None
            for name, scores in matrices.items():
                r = recall_at_k(scores, positives, (1, 5), exclude)
                m = mean_average_precision(scores, positives, exclude)
                aps[name], counted = m["aps"], np.asarray(m["query_indices"])  # the same queries for every method
                band_rows.append({"method": name, "frame_scales": list(scales), "gaps": [low, high], "mAP": m["mAP"],
                                  "recall@1": r["recall@1"], "recall@5": r["recall@5"], "queries": r["num_queries"]})
            if args.bootstrap and len(aps) > 1:
                # The same queries for every method (the positives are the band's), so the draws are paired.
                first = band_rows[0]["method"]
                # The counted queries are frames in path order: a block is a stretch of --block of them.
                stats = paired_bootstrap_mean(aps, first, resamples=args.bootstrap, seed=eval_defaults.seed,
                                              blocks=counted // args.block)
                for row in band_rows[1:]:
                    vs = stats["vs_reference"][row["method"]]
                    row["vs_first"] = {"method": first, "gain": 0.0 - vs["diff"], "ci": [0.0 - vs["ci"][1], 0.0 - vs["ci"][0]],
                                       "share_ahead": 1.0 - vs["share_ahead"], "resamples": args.bootstrap,
                                       "block": args.block}
            rows += band_rows
    bands = list(datasets)
    rows.sort(key=lambda r: bands.index(tuple(r["gaps"])))  # by band, as asked; stable within it
    result = {"machine": machine_line(), "sequence": str(args.sequence), "frames": len(frames),
              "distractors": len(distractors), "weights": [p.weights_id for p in pipelines], "rows": rows}
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"{result['machine']}\n{len(frames)} frames of {args.sequence.name} against each other and "
              f"{len(distractors)} distractors; weights {', '.join(result['weights'])}")
        paired = any("vs_first" in r for r in rows)
        extra = (" | mAP gain on the first row of its band [95 % interval] | resamples ahead", "|---:|---:") if paired else ("", "")
        print(f"| method | image scales | positives (gap) | mAP | R@1 | R@5{extra[0]} |\n|---|---|---:|---:|---:|---:{extra[1]}|")
        for r in rows:
            cells = ""
            if paired:
                vs = r.get("vs_first")
                cells = (f" | {vs['gain']:+.4f} [{vs['ci'][0]:+.4f}, {vs['ci'][1]:+.4f}] | {100 * vs['share_ahead']:.0f} %"
                         if vs else " | | ")
            print(f"| {r['method']} | {'+'.join(f'{v:g}' for v in r['frame_scales'])} | {r['gaps'][0]}-{r['gaps'][1]} | "
                  f"{r['mAP']:.4f} | {r['recall@1']:.4f} | {r['recall@5']:.4f}{cells} |")
        if paired:
            print(f"Intervals: {args.bootstrap} paired bootstrap resamples of the band's queries in stretches of "
                  f"{args.block} consecutive frames.")
    return result


if __name__ == "__main__":
    main()
