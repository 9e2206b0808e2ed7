"""Whole-frame encoding cost of frame pooling: a region-less frame as one set vs pooled over its grids (vs at its image scales).

    python bench/frame_pooling.py              # table: ms per frame, single vs pooled, fp32 and bf16
    python bench/frame_pooling.py --json       # the same as JSON
    python bench/frame_pooling.py --quick      # tiny smoke run (CI)
    python bench/frame_pooling.py --frame-scales 1+0.71+0.5+0.35 1+0.71+0.5+0.35+0.5x1+1x0.5   # a frame post, end to end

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
from aircode_server.encoder.regions import (
    FRAME_POOLING_GRIDS,
    FRAME_SCALES,
    describe_frame_pooling,
    frame_pooling_sets,
    scale_key,
    scales_json,
)
from aircode_server.evaluation.harness import object_set
from _datasets import VALIDATION_IMAGES
from encoder import machine_info, vga_frames
from frame_pooling_validation import parse_scales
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
    parser.add_argument("--frame-scales", type=parse_scales, nargs="+", default=None, metavar="S+S+...",
                        help="instead of the tables above: a region-less frame's whole encoding (SIFT on the frame and at "
                        "every other scale, pooling, AirCode, whitening: EncoderPipeline.encode, as a frame post) per scale "
                        "set (tilts SXxSY too), in random order per frame and repetition; ratios on the first set")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.frames, args.reps, args.precisions = 2, 1, ["fp32"]
    torch.set_num_threads(args.threads)
    frames = vga_frames(args.images, args.frames)
    rng = np.random.default_rng(0)
    if args.frame_scales:
        return frame_posts(args, frames, rng)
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
    print_machine(result["machine"])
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


def print_machine(m: dict[str, Any]) -> None:
    print(f"machine: {m['cpu']}, {m['cores']} cores ({', '.join(m['isa'])}), torch {m['torch']}, {m['threads']} threads, "
          f"load average at start {m['load_average']}")


def frame_posts(args: argparse.Namespace, frames: list[np.ndarray], rng: np.random.Generator) -> dict[str, Any]:
    """ms per region-less frame, end to end, per --frame-scales set (fp32 or the first --precisions)."""
    names = ["+".join(scale_key(v) for v in ss) for ss in args.frame_scales]
    pipes = {n: EncoderPipeline(weights_path=args.weights, precision=args.precisions[0], allow_untrained=args.weights is None,
                                frame_scales=ss) for n, ss in zip(names, args.frame_scales)}
    images = [np.repeat(f[:, :, None], 3, axis=2) for f in frames]
    for pipe in pipes.values():
        pipe.encode(images[0])  # warm-up
    times: dict[str, list[float]] = {n: [] for n in names}
    ratios: dict[str, list[float]] = {n: [] for n in names[1:]}
    for _ in tqdm(range(args.reps), desc="reps", disable=args.json or args.quick, leave=False):
        for image in images:
            took = {}
            for name in rng.permutation(names).tolist():
                t0 = time.perf_counter()
                pipes[name].encode(image)
                took[name] = 1000 * (time.perf_counter() - t0)
                times[name].append(took[name])
            for name in names[1:]:
                ratios[name].append(took[name] / took[names[0]])
    result = {"machine": machine_info(args.threads), "weights": pipes[names[0]].weights_id, "precision": args.precisions[0],
              "frames": len(frames), "reps": args.reps,
              "rows": [{"frame_scales": scales_json(ss), "ms_per_frame": statistics.median(times[n]),
                        "vs_first": statistics.median(ratios[n]) if n in ratios else 1.0}
                       for n, ss in zip(names, args.frame_scales)]}
    if args.json:
        print(json.dumps(result, indent=1))
        return result
    print_machine(result["machine"])
    print(f"weights: {result['weights']}, {result['precision']}; {len(frames)} VGA frames of {args.images}, {args.reps} reps; "
          "a frame posted without regions, end to end (EncoderPipeline.encode)")
    print("\n| image scales | ms/frame | on the first (median of paired ratios) |\n|---|---:|---:|")
    for n, r in zip(names, result["rows"]):
        print(f"| {n} | {r['ms_per_frame']:.1f} | {r['vs_first']:.2f}x |")
    return result


if __name__ == "__main__":
    main()
