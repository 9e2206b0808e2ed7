"""How frame-pooling grids score on validation frames (how FRAME_POOLING_GRIDS was chosen).

    python bench/frame_pooling_validation.py                       # the configurations docs/TRAINING.md lists
    python bench/frame_pooling_validation.py --configs none 2x2@0.6+3x3@0.4 --seeds 1234
    python bench/frame_pooling_validation.py --quick --json        # smoke run (CI)
    python bench/frame_pooling_validation.py --configs 2x2@0.7+3x3@0.4 --frame-scales 1+0.71+0.5+0.35 \
        --keypoint-confs '{}' '{"contrast_threshold": 0.02}'   # other SIFT settings for frames
    python bench/frame_pooling_validation.py --frame-crop 0.3 0.6 --frame-max-keypoints 512 1024   # harder frames
    python bench/frame_pooling_validation.py --configs 2x2@0.7+3x3@0.4 --centre-sigma 1 0 1.5   # frames' centre weight
    python bench/frame_pooling_validation.py --configs 2x2@0.7+3x3@0.4 --frame-scales 1 1+0.71+0.5+0.35   # image scales
    python bench/frame_pooling_validation.py --configs 2x2@0.7+3x3@0.4 --frame-scales 1+0.71+0.5+0.35 \
        --scale-configs same none 2x2@0.7     # the other scales pooled more cheaply
    python bench/frame_pooling_validation.py --configs 2x2@0.7+3x3@0.4 --frame-scales 1+0.71+0.5+0.35 \
        --second-view-scale 1 0.7 0.5         # the warped view seen by lower-resolution cameras

Validation frames as ``aircode-db train`` builds them (coco128 val2017 images 1-40, each whole
frame against a seeded 50-100 % crop of its warped view, the strongest 512 key-points), one
draw of warps per seed; every configuration pools both sides with
``encoder.regions.frame_pooling_sets``. Prints whole-frame AP and recall@1 per configuration,
averaged over the seeds. A configuration is ``none`` or ``NxN@SIZE`` terms joined by ``+``.
``--centre-sigma`` re-encodes the frames with copies of the file under other centre weights
(AirCode conf ``centre_sigma``, 0 = none; every set here is a frame or one of its pooling boxes,
so this is a frame-only centre weight), each value its own rows. ``--frame-scales`` describes
each frame by the normalised sum of its pooled descriptors at those image scales (key-points
detected on the resized frame, keypoints.ScaledExtractor), then the file's frame whitening, as
the service does (encoder.regions.FRAME_SCALES); every row then scores the frames that have
enough key-points at all the scales asked for, so the rows compare the same frames.
``--scale-configs`` pools the scales other than 1 over other configurations (``same`` = the
row's own, as served), each its own rows: a frame pooled over fewer boxes at its smaller scales
costs fewer encoder sets. ``--second-view-scale`` detects the warped view's key-points on it
resized by each factor (at every frame scale, times it), as a camera of lower resolution sees the
place, each factor its own rows: how the frame descriptor holds across cameras.
``--keypoint-confs`` detects both views' key-points under other SIFT settings, each its own rows,
scored on the frames every conf describes.
"""

from __future__ import annotations

import argparse
import json
import sys
from itertools import product
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for sub in ("server", "schemas"):
    if str(ROOT / sub) not in sys.path:
        sys.path.insert(0, str(ROOT / sub))

import numpy as np
import torch
from _datasets import VALIDATION  # bench/ is on sys.path when a script runs
from aircode_server.encoder.aircode import MIN_CENTRE_SIGMA, valid_centre_sigma
from aircode_server.encoder.keypoints import ScaledExtractor, build_keypoint_extractor
from aircode_server.encoder.regions import (
    MAX_KEYPOINTS_PER_OBJECT,
    check_frame_pooling,
    check_frame_scales,
    keypoint_conf_key,
    parse_keypoint_conf,
    parse_scale,
    pool_over_scales,
    scale_key,
)
from aircode_server.encoder.weights import default_weights_path, load_weights
from aircode_server.training.data import load_datasets
from aircode_server.training.validate import (
    build_validation_pairs,
    encode_pair_side,
    revisit_metrics,
    validation_conf,
)
from aircode_server.training.whiten import with_centre_sigma

DEFAULT_CONFIGS = ["none", "2x2@0.6", "3x3@0.4", "2x2@0.6+3x3@0.4", "2x2@0.6+3x3@0.4+4x4@0.3",
                   "2x2@0.6+3x3@0.5", "2x2@0.7+3x3@0.4"]


def parse_config(text: str) -> tuple[tuple[int, float], ...]:
    if text == "none":
        return ()
    grids = []
    for term in text.split("+"):
        n, _, size = term.partition("@")
        a, _, b = n.partition("x")
        if not size or a != b:
            raise SystemExit(f"bad grid {term!r}: write NxN@SIZE, e.g. 3x3@0.4")
        grids.append((int(a), float(size)))
    return check_frame_pooling(grids)


def parse_scales(text: str) -> tuple:
    """'1+0.71+0.5' -> its scales; a token 'SXxSY' (e.g. 0.71x1) is a tilt (regions.check_frame_scales)."""
    try:
        return check_frame_scales([parse_scale(v) for v in text.split("+")])
    except ValueError as exc:
        raise SystemExit(f"bad --frame-scales {text!r}: {exc}") from None


def scaled(scale, factor: float):
    """An image scale (a number or a tilt pair) times the second view's camera factor."""
    return tuple(f * factor for f in scale) if isinstance(scale, tuple) else scale * factor


def grids_at(scale: float, grids: tuple, other_grids: tuple | None) -> tuple:
    """The pooling of a frame's set at ``scale``: the row's ``grids`` for the frame itself (1) and
    for --scale-configs 'same' (None), else the scale configuration's."""
    return grids if scale == 1.0 or other_grids is None else other_grids


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default=None, help="AirCode weights (default: the shipped file)")
    parser.add_argument("--configs", nargs="+", default=DEFAULT_CONFIGS)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1234, 1, 2], help="warp seeds (1234 = the trainer's)")
    parser.add_argument("--val-data", default=VALIDATION)
    parser.add_argument("--max-images", type=int, default=40)
    parser.add_argument("--cache-dir", default=None, help="key-point cache of the trainer (runs/.cache/keypoints)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--frame-crop", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                        help="the warped view's crop, LOW-HIGH of its width and height (default: the trainer's, "
                        "0.5 1); e.g. 0.3 0.6 for frames that share less, as two photos of a place from farther apart")
    parser.add_argument("--frame-max-keypoints", type=int, nargs="+", default=None, metavar="N",
                        help="strongest key-points kept per frame, each value its own rows (default: the service's 512)")
    parser.add_argument("--centre-sigma", type=float, nargs="+", default=None, metavar="SIGMA",
                        help="centre weights to encode the frames with, each value its own rows (default: the file's own)")
    parser.add_argument("--frame-scales", nargs="+", default=["1"], metavar="S+S+...",
                        help="image scales of each frame, 1 first, joined by '+', each set its own rows (default: 1, "
                        "the frame alone, as every figure before stage 32; the service's: 1+0.71+0.5+0.35)")
    parser.add_argument("--scale-configs", nargs="+", default=["same"], metavar="CONFIG",
                        help="pooling of the scales other than 1, each its own rows ('same' = the row's own, as served)")
    parser.add_argument("--second-view-scale", type=float, nargs="+", default=[1.0], metavar="F",
                        help="resolution of the warped view's camera: its key-points detected on it resized by F "
                        "(times each frame scale), each value its own rows (default 1: the same camera)")
    parser.add_argument("--keypoint-confs", type=parse_keypoint_conf, nargs="+", default=[{}], metavar="JSON",
                        help="SIFT settings of both views' key-points (overrides of the extractor's conf), each its own "
                        "rows; default {} (the extractor's own); every row scores the frames all of them describe")
    parser.add_argument("--sum-with", default=None, metavar="WEIGHTS",
                        help="a second weights file: every row's frame descriptor is then the normalised sum of the two "
                        "files' (each whitened by its own frame whitening), as the real-view benches' --sums")
    parser.add_argument("--quick", action="store_true", help="3 images, one seed, two configurations")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if not all(0.0 < f <= 1.0 for f in args.second_view_scale):
        raise SystemExit(f"--second-view-scale: each value must lie in (0, 1], got {args.second_view_scale}")
    if args.quick:
        args.max_images, args.seeds, args.configs = 3, [1234], ["none", "2x2@0.6+3x3@0.4"]
    torch.set_num_threads(args.threads)
    configs = {c: parse_config(c) for c in args.configs}
    scale_configs = {c: None if c == "same" else parse_config(c) for c in args.scale_configs}
    scale_sets = {text: parse_scales(text) for text in args.frame_scales}
    scales = list(dict.fromkeys(v for ss in scale_sets.values() for v in ss))  # numbers and tilts, in first-seen order
    model, info = load_weights(args.weights or default_weights_path("sift"), keypoints="sift")
    sigmas = args.centre_sigma or [model.centre_sigma]
    if not all(valid_centre_sigma(s) for s in sigmas):
        raise SystemExit(f"--centre-sigma: each value must be 0 or >= {MIN_CENTRE_SIGMA}, got {sigmas}")
    partner = load_weights(args.sum_with, keypoints="sift") if args.sum_with else None
    models = [model] + ([partner[0]] if partner else [])
    encoders = {s: [with_centre_sigma(m, s).optimize_for_inference("fp32") for m in models] for s in sigmas}
    records = load_datasets([args.val_data], split="val")[: args.max_images]
    extractors = {keypoint_conf_key(c) or "own": build_keypoint_extractor("sift", **c) for c in args.keypoint_confs}
    caps = args.frame_max_keypoints or [MAX_KEYPOINTS_PER_OBJECT]
    conf: dict = {} if args.frame_crop is None else {"frame_crop": [float(v) for v in args.frame_crop]}
    cameras = list(dict.fromkeys(args.second_view_scale))
    scores: dict[tuple[str, str, int, float, str, str, float], list[tuple[float, float]]] = {
        (kp, c, k, s, f, o, cam): [] for kp in extractors for k in caps for s in sigmas for c in configs for f in scale_sets
        for o in scale_configs for cam in cameras}
    frames_scored = []
    for seed in args.seeds:
        for cap in caps:
            # (scale, camera): side a at the scale; side b (the warped view) at the scale times the camera's
            # resolution. The same seed draws the same warps and crops whatever the extractor.
            every = {(kp, v, cam): build_validation_pairs(records, ScaledExtractor(extractor, scaled(v, cam)), cache_dir=args.cache_dir,
                                                          frames=True, conf={**conf, "seed": seed, "frame_max_keypoints": cap})
                     for kp, extractor in extractors.items() for v in scales for cam in {1.0, *cameras}}
            # Frames with too few key-points at a scale (or conf) drop out of its pairs: keep those all of them have.
            common = set.intersection(*({p.image_index for p in ps} for ps in every.values()))
            frames_scored.append(len(common))
            for kp, (sigma, encoder_list) in product(extractors, encoders.items()):
                pairs = {(v, cam): [p for p in ps if p.image_index in common] for (k, v, cam), ps in every.items() if k == kp}
                for name, grids in configs.items():
                    # Every pair is a whole frame, so each side is pooled over ``grids`` (at scales
                    # below 1 over each --scale-configs entry, ``grids`` for 'same').
                    sides = {}  # (file, side, scale, camera, its grids) -> the side of each pair, each encoded once
                    for (v, cam), ps in pairs.items():
                        for other_grids in scale_configs.values():
                            g = grids_at(v, grids, other_grids)
                            for side in "ab" if cam == 1.0 else "b":
                                for i, encoder in enumerate(encoder_list):
                                    if (i, side, v, cam, g) not in sides:
                                        sides[i, side, v, cam, g] = encode_pair_side(encoder, ps, side, grids=g, whiten=False)
                    for text, ss in scale_sets.items():
                        for other, other_grids in scale_configs.items():
                            for cam in cameras:
                                of = [(v, grids_at(v, grids, other_grids)) for v in ss]
                                each = []
                                for i, encoder in enumerate(encoder_list):
                                    ab = [pool_over_scales([sides[i, side, v, c, g] for v, g in of])
                                          for side, c in (("a", 1.0), ("b", cam))]
                                    if encoder.frame_whitening_rank:
                                        ab = [encoder.whiten_frames(x) for x in ab]  # once, after the sum, as the service
                                    each.append(ab)
                                ab = [pool_over_scales([e[k] for e in each]) for k in range(2)]  # one file: its own
                                r = revisit_metrics(*ab)
                                scores[kp, name, cap, sigma, text, other, cam].append((r["ap"], r["recall_at_1"]))
    crop = conf.get("frame_crop", validation_conf["frame_crop"])
    result = {"weights_id": info.id, **({"sum_with": partner[1].id} if partner else {}), "frames": len(records), "frames_scored": frames_scored, "seeds": args.seeds,
              "frame_crop": crop,
              "rows": [{"keypoint_conf": kp, "config": c, "frame_max_keypoints": k, "centre_sigma": sigma, "frame_scales": list(scale_sets[f]),
                        "scale_config": o, "second_view_scale": cam,
                        "frame_ap": float(np.mean([s[0] for s in v])),
                        "frame_recall_at_1": float(np.mean([s[1] for s in v]))} for (kp, c, k, sigma, f, o, cam), v in scores.items()]}
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"weights {info.id}; {len(records)} validation frames ({frames_scored} scored per seed) against "
              f"{crop[0]:g}-{crop[1]:g} crops of their warped views, seeds {args.seeds} (mean over seeds)")
        print("| key-point conf | pooling | key-points per frame | centre sigma | image scales | pooling below scale 1 | second view's "
              "resolution | frame AP | frame R@1 |\n|---|---|---:|---:|---|---|---:|---:|---:|")
        for r in result["rows"]:
            print(f"| {r['keypoint_conf']} | {r['config']} | {r['frame_max_keypoints']} | {r['centre_sigma']:g} | "
                  f"{'+'.join(scale_key(v) for v in r['frame_scales'])} | {r['scale_config']} | {r['second_view_scale']:g} | "
                  f"{r['frame_ap']:.4f} | "
                  f"{r['frame_recall_at_1']:.4f} |")
    return result


if __name__ == "__main__":
    main()
