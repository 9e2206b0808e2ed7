"""Whole-frame encoding cost of frame pooling: a region-less frame as one set vs pooled over its grids (vs at its image scales).

    python bench/frame_pooling.py              # table: ms per frame, single vs pooled, fp32 and bf16
    python bench/frame_pooling.py --json       # the same as JSON
    python bench/frame_pooling.py --quick      # tiny smoke run (CI)

Frames are real: COCO val2017 images resized to VGA (640 x 480), RootSIFT key-points detected
once (their time is printed beside, as the part of a frame post that does not change), and
once more on the frame resized by each of the service's other image scales
(``EncoderPipeline.frame_scale_sets``, encoder.regions.FRAME_SCALES; that SIFT time is printed
too). Each repetition encodes every frame through ``EncoderPipeline.encode_objects`` three ways
(one set, pooled, pooled at every scale, as the service encodes a region-less frame), in random
order, so all see the same load; times are medians, the ratios are the medians of the ratios
paired within a frame and repetition.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see bench/encoder.py
for sub in ("server", "schemas", "bench"):
    if str(ROOT / sub) not in sys.path:
        sys.path.insert(0, str(ROOT / sub))

import numpy as np
import torch
from aircode_server.encoder.pipeline import EncoderPipeline
from aircode_server.encoder.regions import FRAME_POOLING_GRIDS, FRAME_SCALES, describe_frame_pooling, frame_pooling_sets
from aircode_server.evaluation.harness import object_set
from _datasets import VALIDATION_IMAGES
from encoder import machine_info, vga_frames
from tqdm import tqdm


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default=None, help="AirCode weights (default: the shipped file)")
    parser.add_argument("--images", type=Path, default=VALIDATION_IMAGES)
    parser.add_argument("--frames", type=int, default=16, help="VGA frames")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="2 frames, 1 rep, fp32 (smoke run)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.frames, args.reps, args.precisions = 2, 1, ["fp32"]
    torch.set_num_threads(args.threads)
    frames = vga_frames(args.images, args.frames)
    rng = np.random.default_rng(0)
    result: dict[str, Any] = {
        "machine": machine_info(args.threads),
        "config": {"frames": len(frames), "reps": args.reps, "grids": [list(g) for g in FRAME_POOLING_GRIDS],
                   "pooling": describe_frame_pooling(FRAME_POOLING_GRIDS), "frame_scales": list(FRAME_SCALES),
                   "quick": args.quick},
        "rows": [],
    }
    for precision in args.precisions:
        pipe = EncoderPipeline(weights_path=args.weights, precision=precision, allow_untrained=args.weights is None)
        result["weights"] = pipe.weights_id
        t0 = time.perf_counter()
        features = [pipe.extractor(f) for f in frames]
        keypoint_ms = 1000 * (time.perf_counter() - t0) / len(frames)
        # A region-less frame's kept key-points, cut as the server cuts them (harness.object_set).
        cuts = [object_set({**f, "height": g.shape[0], "width": g.shape[1]}, None) for f, g in zip(features, frames)]
        sets = [(c.positions, c.descriptors) for c in cuts]
        parts = [len(frame_pooling_sets(*s, FRAME_POOLING_GRIDS)) for s in sets]
        t0 = time.perf_counter()
        scale_sets = [pipe.frame_scale_sets(f) for f in frames]  # SIFT again on each resized frame
        scale_keypoint_ms = 1000 * (time.perf_counter() - t0) / len(frames)
        ways = {"single": ([False], None), "pooled": ([True], None)}
        pipe.encode_objects(sets[:1], [True], [scale_sets[0]])  # warm-up
        pipe.encode_objects(sets[:1], [False])
        times: dict[str, list[float]] = {"single": [], "pooled": [], "scaled": []}
        ratios: dict[str, list[float]] = {"pooled": [], "scaled": []}
        for _ in tqdm(range(args.reps), desc=f"{precision} reps", disable=args.json or args.quick, leave=False):
            for s, more in zip(sets, scale_sets):
                ways["scaled"] = ([True], [more])
                took = {}
                for way in rng.permutation(list(times)).tolist():
                    flags, extra = ways[way]
                    t0 = time.perf_counter()
                    pipe.encode_objects([s], flags, extra)
                    took[way] = 1000 * (time.perf_counter() - t0)
                    times[way].append(took[way])
                ratios["pooled"].append(took["pooled"] / took["single"])
                ratios["scaled"].append(took["scaled"] / took["pooled"])
        result["rows"].append({
            "precision": precision,
            "keypoints_per_frame_set": int(np.median([s[0].shape[0] for s in sets])),
            "sets_per_pooled_frame": float(np.median(parts)),
            "single_ms_per_frame": statistics.median(times["single"]),
            "pooled_ms_per_frame": statistics.median(times["pooled"]),
            "pooled_vs_single": statistics.median(ratios["pooled"]),
            "scaled_ms_per_frame": statistics.median(times["scaled"]),
            "scaled_vs_pooled": statistics.median(ratios["scaled"]),
            "keypoints_ms_per_frame": keypoint_ms,
            "scale_keypoints_ms_per_frame": scale_keypoint_ms,
        })
    if args.json:
        print(json.dumps(result, indent=1))
        return result
    m = result["machine"]
    print(f"machine: {m['cpu']}, {m['cores']} cores ({', '.join(m['isa'])}), torch {m['torch']}, {m['threads']} threads, "
          f"load average at start {m['load_average']}")
    print(f"weights: {result['weights']}; {len(frames)} VGA frames of {args.images}, {args.reps} reps; pooling: {result['config']['pooling']}")
    print()
    scales = "+".join(f"{v:g}" for v in FRAME_SCALES)
    print(f"| precision | key-points per frame | sets per pooled frame | one set ms/frame | pooled ms/frame | pooled / one set "
          f"| pooled at {scales} ms/frame | at scales / pooled | SIFT ms/frame | SIFT at the other scales ms/frame |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in result["rows"]:
        print(f"| {r['precision']} | {r['keypoints_per_frame_set']} | {r['sets_per_pooled_frame']:.0f} | {r['single_ms_per_frame']:.1f} | "
              f"{r['pooled_ms_per_frame']:.1f} | {r['pooled_vs_single']:.2f}x | {r['scaled_ms_per_frame']:.1f} | "
              f"{r['scaled_vs_pooled']:.2f}x | {r['keypoints_ms_per_frame']:.1f} | {r['scale_keypoints_ms_per_frame']:.1f} |")
    return result


if __name__ == "__main__":
    main()
