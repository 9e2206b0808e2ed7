"""Cost of describing objects at several image scales: a frame posted with regions, at scale 1 vs at the object scales.

    python bench/object_scales.py              # table: ms per frame with its regions, scale 1 vs the service's
    python bench/object_scales.py --json       # the same as JSON
    python bench/object_scales.py --quick      # tiny smoke run (CI)

Frames are real: coco128 val2017 images with their annotated instances posted as polygon regions
(as a detector's masks would be, at most ``--max-regions`` per frame). Each repetition encodes
every frame through ``EncoderPipeline.encode`` (key-points, regions, AirCode: the whole request
minus decoding and the store) four times, in random order so all see the same load: at object
scale 1 on the extractor's own key-point conf (the encoding before stage 33), at the service's
object scales (encoder.regions.OBJECT_SCALES, stage 33), at those scales under the objects'
key-point conf (encoder.regions.OBJECT_KEYPOINT_CONF: more, weaker key-points, stage 34), each an
object's 512 strongest key-points, and as the service describes objects now, each its 128 strongest
(encoder.regions.OBJECT_MAX_KEYPOINTS, stage 35). Times are medians over frames and repetitions, a
ratio is the median of the ratios paired within a frame and repetition. The SIFT on the resized copies is the part of
the extra time that does not depend on how many objects the frame has.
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
from _datasets import VALIDATION
from _machine import machine_line
from aircode_server.encoder.keypoints import extract_at_scale
from aircode_server.encoder.pipeline import EncoderPipeline
from aircode_server.encoder.regions import MAX_KEYPOINTS_PER_OBJECT, OBJECT_SCALES
from aircode_server.training.data import load_datasets, read_record_gray
from tqdm import tqdm


def frames_with_regions(val_data: str, count: int, max_regions: int) -> list[tuple[np.ndarray, list[dict]]]:
    """(gray image, polygon regions) of the first ``count`` validation images with instances."""
    out = []
    for record in load_datasets([val_data], split="val"):
        regions = [{"polygon": obj.polygons[0].tolist()} for obj in record.objects
                   if not obj.iscrowd and obj.polygons and len(obj.polygons[0]) >= 3][:max_regions]
        if regions:
            out.append((read_record_gray(record), regions))
        if len(out) == count:
            break
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default=None, help="AirCode weights (default: the shipped file)")
    parser.add_argument("--val-data", default=VALIDATION)
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--max-regions", type=int, default=8, help="most regions per frame")
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "int8"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="2 frames, 1 rep (smoke run)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.frames, args.reps = 2, 1
    torch.set_num_threads(args.threads)
    frames = frames_with_regions(args.val_data, args.frames, args.max_regions)
    before = {"weights_path": args.weights, "precision": args.precision, "object_max_keypoints": MAX_KEYPOINTS_PER_OBJECT}
    variants = {
        "scale 1": EncoderPipeline(**before, object_scales=[1], object_keypoint_conf={}),
        "object scales": EncoderPipeline(**before, object_scales=OBJECT_SCALES, object_keypoint_conf={}),
        "stage 34": EncoderPipeline(**before),  # + OBJECT_KEYPOINT_CONF
        "served": EncoderPipeline(weights_path=args.weights, precision=args.precision),  # + OBJECT_MAX_KEYPOINTS
    }
    sift, object_sift = variants["served"].extractor, variants["served"].object_extractor
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {name: [] for name in variants}
    ratios, conf_ratios, served_ratios, sift_times, sift_extra, object_sift_times = [], [], [], [], [], []
    for gray, regions in frames:  # warm-up
        for pipeline in variants.values():
            pipeline.encode(gray, regions)
    for _ in tqdm(range(args.reps), desc="reps", disable=args.json):
        for gray, regions in frames:
            took = {}
            for name in rng.permutation(list(variants)):
                start = time.perf_counter()
                variants[name].encode(gray, regions)
                took[name] = time.perf_counter() - start
                times[name].append(took[name])
            ratios.append(took["object scales"] / took["scale 1"])
            conf_ratios.append(took["stage 34"] / took["object scales"])
            served_ratios.append(took["served"] / took["stage 34"])
            start = time.perf_counter()
            sift(gray)
            sift_times.append(time.perf_counter() - start)
            start = time.perf_counter()
            object_sift(gray)
            object_sift_times.append(time.perf_counter() - start)
            start = time.perf_counter()
            for scale in OBJECT_SCALES[1:]:
                extract_at_scale(sift, gray, scale)
            sift_extra.append(time.perf_counter() - start)
    result = {
        "machine": machine_line(),
        "weights_id": variants["scale 1"].weights_id,
        "precision": args.precision,
        "threads": args.threads,
        "frames": len(frames),
        "regions_per_frame": statistics.mean(len(r) for _, r in frames),
        "reps": args.reps,
        "object_scales": list(OBJECT_SCALES),
        "object_keypoint_conf": variants["served"].object_keypoint_conf,
        "object_max_keypoints": variants["served"].object_max_keypoints,
        "ms_per_frame": {name: 1000 * statistics.median(t) for name, t in times.items()},
        "ratio": statistics.median(ratios),
        "conf_vs_object_scales": statistics.median(conf_ratios),
        "served_vs_stage_34": statistics.median(served_ratios),
        "sift_ms": 1000 * statistics.median(sift_times),
        "object_sift_ms": 1000 * statistics.median(object_sift_times),
        "sift_other_scales_ms": 1000 * statistics.median(sift_extra),
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"# {result['machine']}; weights {result['weights_id']}; {result['precision']}, {args.threads} threads; "
              f"{len(frames)} frames, {result['regions_per_frame']:.1f} regions each, {args.reps} reps")
        scales = "+".join(f"{v:g}" for v in OBJECT_SCALES)
        conf = ", ".join(f"{k} {v}" for k, v in result["object_keypoint_conf"].items()) or "the extractor's"
        cap = result["object_max_keypoints"]
        print(f"| scale 1 ms/frame | at {scales} ms/frame | ratio | at {scales}, key-points: {conf} ms/frame | ratio to the "
              f"one before | the same, {cap} key-points per object (served) ms/frame | ratio to the one before | "
              "SIFT ms/frame | SIFT at the other scales ms/frame | SIFT under the objects' conf ms/frame |")
        print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        print(f"| {result['ms_per_frame']['scale 1']:.1f} | {result['ms_per_frame']['object scales']:.1f} | "
              f"{result['ratio']:.2f}x | {result['ms_per_frame']['stage 34']:.1f} | {result['conf_vs_object_scales']:.2f}x | "
              f"{result['ms_per_frame']['served']:.1f} | {result['served_vs_stage_34']:.2f}x | "
              f"{result['sift_ms']:.1f} | {result['sift_other_scales_ms']:.1f} | {result['object_sift_ms']:.1f} |")
    return result


if __name__ == "__main__":
    main()
