"""Small boxes, more key-points: MOT matching AP when small boxes re-detect on an upscaled crop.

    python bench/small_box_keypoints.py                       # the shipped weights, settings 64:128 96:192
    python bench/small_box_keypoints.py --settings 64:128     # SHORT:TARGET pairs
    python bench/small_box_keypoints.py --quick               # smoke run: 6 frames per sequence, d = 1

A diagnostic of the MOT gap (PETS pedestrians are ~35 px wide and hold ~35 SIFT points; AirCode
trails VLAD there and leads it where objects hold more points). A box whose shorter side is
below SHORT px has its key-points detected again on its crop (8 px margin) scaled up so that the
shorter side reaches TARGET px (at most 4x), positions mapped back to the frame; other boxes keep
the frame's key-points. Every method sees the same key-points, as in ``aircode-db eval``: the
table says whether more points help AirCode more than the baselines.

It runs on an evaluation set, so it can only say whether the idea is worth building; a setting
to ship must be chosen on validation data (e.g. downscaled validation images), never here.
Prints AP (%) per gap and method for the frame's key-points and each setting, and the machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for sub in ("server", "schemas"):
    if str(ROOT / sub) not in sys.path:
        sys.path.insert(0, str(ROOT / sub))

import cv2
import numpy as np
from _datasets import DATASETS  # bench/ is on sys.path when a script runs
from _machine import machine_line
from aircode_server.encoder import EncoderPipeline
from aircode_server.evaluation.datasets import resolve_dataset
from aircode_server.evaluation.harness import (
    FeatureCache,
    Method,
    aircode_encoder,
    default_cache_dir,
    load_gray,
    meanpool_encoder,
    vlad_encoder,
)
from aircode_server.evaluation.protocol import cut_annotation, evaluate_matching
from aircode_server.evaluation.run import eval_vlad_codebook

MARGIN = 8  # px of context around the box in the crop
MAX_FACTOR = 4.0


def upscaled_cut(extractor, short_below: float, target: float, stats: dict):
    """A ``cut`` for evaluate_matching: small boxes re-detect on an upscaled crop."""
    last: dict = {}

    def cut(obj, feats, *, min_keypoints, max_keypoints):
        base = cut_annotation(obj, feats, min_keypoints=min_keypoints, max_keypoints=max_keypoints)
        x0, y0, x1, y1 = obj.bbox
        short = min(x1 - x0, y1 - y0)
        factor = min(MAX_FACTOR, target / short) if short > 0 else 0.0
        if obj.mask_path is not None or short >= short_below or factor <= 1.0:
            return base
        if last.get("path") != obj.image_path:
            last.update(path=obj.image_path, gray=load_gray(obj.image_path))
        gray = last["gray"]
        h, w = gray.shape
        cx0, cy0 = max(0, int(x0 - MARGIN)), max(0, int(y0 - MARGIN))
        cx1, cy1 = min(w, int(np.ceil(x1 + MARGIN))), min(h, int(np.ceil(y1 + MARGIN)))
        crop = cv2.resize(gray[cy0:cy1, cx0:cx1], None, fx=factor, fy=factor, interpolation=cv2.INTER_CUBIC)
        found = extractor(crop)
        dense = {
            "keypoints": (found["keypoints"] / factor + np.array([cx0, cy0], np.float32)).astype(np.float32),
            "descriptors": found["descriptors"], "scores": found["scores"], "width": w, "height": h,
        }
        got = cut_annotation(obj, dense, min_keypoints=min_keypoints, max_keypoints=max_keypoints)
        if isinstance(got, str):
            return base
        stats["boxes"] += 1
        stats["before"] += 0 if isinstance(base, str) else base.positions.shape[0]
        stats["after"] += got.positions.shape[0]
        return got

    return cut


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, default=None, help="AirCode weights (default: the shipped file)")
    parser.add_argument("--settings", nargs="*", default=["64:128", "96:192"], help="SHORT:TARGET pairs (px)")
    parser.add_argument("--data-root", type=Path, default=DATASETS)
    parser.add_argument("--cache-dir", type=Path, default=None, help="key-point cache (default: the eval's)")
    parser.add_argument("--quick", action="store_true", help="6 frames per sequence, d = 1 (smoke run)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON on stdout (the table goes to stderr)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = parser.parse_args(argv)
    settings = []
    for spec in args.settings:
        try:
            short, target = (float(v) for v in spec.split(":"))
        except ValueError:
            parser.error(f"--settings takes SHORT:TARGET pairs, got {spec!r}")
        settings.append((short, target))

    pipeline = EncoderPipeline(weights_path=args.weights, num_threads=args.threads)
    table = sys.stderr if args.json else sys.stdout

    def say(line: str) -> None:
        print(line, file=table, flush=True)

    features = FeatureCache(pipeline.extractor, args.cache_dir or default_cache_dir())
    # The eval's own VLAD defaults (codebook size, images, seed), so the VLAD row is the eval's.
    codebook = eval_vlad_codebook(args.data_root, features, args.cache_dir or default_cache_dir(), progress=False)
    methods = [
        Method("aircode", aircode_encoder(pipeline)), Method("meanpool", meanpool_encoder),
        Method("vlad", vlad_encoder(codebook)),
    ]
    dataset = resolve_dataset("mot", args.data_root)
    gaps = [1] if args.quick else [1, 3, 5, 10]
    runs = {"frame key-points": (cut_annotation, None)}
    for short, target in settings:
        stats = {"boxes": 0, "before": 0, "after": 0}
        runs[f"boxes < {short:g} px re-detected at {target:g} px"] = (
            upscaled_cut(pipeline.extractor, short, target, stats), stats)
    out: dict = {"weights_id": pipeline.weights_id, "machine": machine_line(), "gaps": gaps, "runs": {}}
    say(f"weights {pipeline.weights_id}; MOT ({', '.join(s.name for s in dataset.sequences)}); machine: {out['machine']}")
    say("| key-points | objects | pts/obj re-detected (before -> after) | method | " +
        " | ".join(f"AP d={d}" for d in gaps) + " |")
    say("|---|---|---|---|" + "---|" * len(gaps))
    for name, (cut, stats) in runs.items():
        t0 = time.perf_counter()
        res = evaluate_matching(dataset, methods, features, gaps, max_frames=6 if args.quick else None,
                                progress=False, cut=cut)
        pts = "-" if not stats or not stats["boxes"] else (
            f"{stats['boxes']} boxes: {stats['before'] / stats['boxes']:.0f} -> {stats['after'] / stats['boxes']:.0f}")
        aps = {m.name: [res["gaps"][str(d)]["methods"][m.name]["ap"] for d in gaps] for m in methods}
        for m in methods:
            say(f"| {name} | {res['objects_encoded']} | {pts} | {m.name} | " +
                " | ".join(f"{100 * a:.1f}" for a in aps[m.name]) + " |")
        out["runs"][name] = {"aps": aps, "stats": stats, "objects": res["objects_encoded"],
                             "seconds": time.perf_counter() - t0}
    if args.json:
        print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
