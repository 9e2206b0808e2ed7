"""Does colour carry identity that AirCode's gray key-points miss? A diagnostic on matching sequences.

Every input of aircode-db is gray: SIFT runs on the gray image, and the graph encoder sees RootSIFT
and positions only. This script scores, with the eval's own protocol (``evaluate_matching``: all object
pairs of frames d apart, labels from track ids, the served cut of every region), each method alone and
fused with a colour descriptor C of the same region:

    C = sqrt of the rg-chromaticity histogram (r = R/S, g = G/S, S = R+G+B; 8 x 8 bins; pixels with
        S >= 60 only) of the region's pixels (its mask where it has one, else its box), L2-normalised;
    fused = the service's AIRCODE_OBJECT_COLOUR encoding (encoder/colour.py): C takes the last 64
        entries, so a pair scores (1 - w) a + w C.C', a the AirCode similarity on the first 1,984.

Chromaticity drops intensity, so a shadow or a brighter frame changes it little; a hue change does.
Every method gets the same C, and a row per weight; the best-F1 threshold of each row is printed too
(its mean over the gaps).

    python bench/colour_cue.py --datasets mot:runs/tracks --weights-list 0.1 0.2 0.3 0.5
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np
from aircode_server.encoder.colour import fuse_colour

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine_line


def frame_number(path: Path) -> int:
    digits = re.findall(r"\d+", path.stem)
    if not digits:
        raise SystemExit(f"--white-balance needs numbered frames, got {path.name}")
    return int(digits[-1])


class ColourCut:
    """``evaluate_matching``'s ``cut`` with each object's C attached to its set (``colour``), as the
    eval's ``--object-colour`` takes it (protocol.ObjectColours).

    ``white_balance`` (red gain, blue gain): the colour of every odd-numbered frame (its file name's
    number) is taken from the frame with its red and blue channels scaled so, as another camera's
    white balance would; pairs at odd gaps then always join a shifted frame to an unshifted one.
    AirCode's gray key-points are never shifted: this isolates what such a shift does to C."""

    def __init__(self, white_balance: tuple[float, float] | None = None, grey_world: bool = False):
        from aircode_server.evaluation.protocol import ObjectColours

        self.white_balance = white_balance
        self.colours = ObjectColours(grey_world, self._load)

    def _load(self, path: Path) -> np.ndarray:
        from aircode_server.evaluation.protocol import read_rgb

        rgb = read_rgb(path)
        if self.white_balance is not None and frame_number(path) % 2 == 1:
            gains = np.array([self.white_balance[0], 1.0, self.white_balance[1]], np.float32)
            rgb = np.clip(rgb * gains, 0, 255).astype(np.uint8)
        return rgb

    def __call__(self, obj, features, **kwargs):
        from aircode_server.evaluation.harness import object_set
        from aircode_server.evaluation.protocol import region_of

        region = region_of(obj)  # what cut_annotation cuts, read once for the colour too
        got = object_set(features, region, **kwargs)
        if isinstance(got, str):
            return got
        got.colour = self.colours(obj, region, got.bbox)
        return got


def colour_encoder(sets) -> np.ndarray:
    return np.stack([s.colour for s in sets]).astype(np.float32)


def memoized(encode, memo: dict):
    """``encode``, computed once per list of sets (every fused row shares its method's rows)."""

    def run(sets) -> np.ndarray:
        key = (id(encode), id(sets))
        if key not in memo:
            memo[key] = np.asarray(encode(sets), np.float32)
        return memo[key]

    return run


def fused(encode, weight: float, memo: dict):
    """``encode``'s rows fused with C at ``weight`` as the service fuses them (colour.fuse_colour)."""

    def run(sets) -> np.ndarray:
        return fuse_colour(memoized(encode, memo)(sets), colour_encoder(sets), weight)

    return run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--datasets", required=True, help="as aircode-db eval's --datasets (matching sets only)")
    parser.add_argument("--data-root", type=Path, default=Path("../shared/datasets"))
    parser.add_argument("--weights", type=Path, default=None, help="AirCode weights (default: the shipped file)")
    parser.add_argument("--weights-list", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.5],
                        help="colour weights w in (0, 1) fused with each method")
    parser.add_argument("--gaps", default="1,3,5,10")
    parser.add_argument("--max-frames", type=int, default=0)
    parser.add_argument("--bootstrap", type=int, default=0)
    parser.add_argument("--white-balance", type=float, nargs=2, default=None, metavar=("RED", "BLUE"),
                        help="scale the red and blue channels of every odd-numbered frame by these gains before its "
                        "colour is taken (a stress test of another camera's white balance; use odd --gaps)")
    parser.add_argument("--grey-world", action="store_true",
                        help="scale each frame's channels to a gray mean before its colour is taken (colour.grey_world_gains)")
    parser.add_argument("--cache-dir", type=Path, default=None, help="key-point cache (default: the eval's)")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = parser.parse_args(argv)

    from aircode_server.encoder import EncoderPipeline
    from aircode_server.encoder.regions import OBJECT_MAX_KEYPOINTS, OBJECT_SCALES
    from aircode_server.evaluation.datasets import resolve_dataset
    from aircode_server.evaluation.harness import (
        FeatureCache,
        Method,
        aircode_encoder,
        default_cache_dir,
        meanpool_encoder,
    )
    from aircode_server.evaluation.protocol import evaluate_matching

    gaps = [int(g) for g in args.gaps.split(",")]
    pipeline = EncoderPipeline(weights_path=args.weights)
    features = FeatureCache(pipeline.object_extractor, args.cache_dir or default_cache_dir())
    memo: dict = {}
    bases = {"aircode": aircode_encoder(pipeline), "meanpool": meanpool_encoder}
    methods = [Method("colour", colour_encoder)]
    for name, encode in bases.items():
        methods.append(Method(name, memoized(encode, memo)))
        for w in args.weights_list:
            methods.append(Method(f"{name}+C{w:g}", fused(encode, w, memo)))

    print(machine_line(), flush=True)
    print(f"weights {pipeline.weights_id}; object encoder {pipeline.object_encoder_version}", flush=True)
    report = {"weights_id": pipeline.weights_id, "white_balance": args.white_balance, "grey_world": args.grey_world,
              "datasets": {}}
    for spec in args.datasets.split(","):
        ds = resolve_dataset(spec, args.data_root)
        t0 = time.perf_counter()
        res = evaluate_matching(
            ds, methods, features, gaps, max_frames=args.max_frames or None, seed=0,
            max_keypoints=OBJECT_MAX_KEYPOINTS, cut=ColourCut(args.white_balance, args.grey_world), bootstrap=args.bootstrap,
            object_scales=tuple(OBJECT_SCALES), box_ownership=pipeline.box_ownership,
        )
        memo.clear()
        table = {m.name: [res["gaps"][str(d)]["methods"][m.name]["ap"] for d in gaps] for m in methods}
        best = {m.name: [res["gaps"][str(d)]["methods"][m.name]["best_f1"]["threshold"] for d in gaps] for m in methods}
        report["datasets"][ds.name] = {"ap": table, "best_f1_threshold": best, "objects": res["objects_encoded"],
                                       "seconds": time.perf_counter() - t0}
        print(f"\n{ds.name}: {res['objects_encoded']} objects, AP % at d = {', '.join(map(str, gaps))}, then the mean;"
              " the best-F1 threshold's mean over d")
        for name, aps in table.items():
            print(f"  {name:16s} " + " ".join(f"{100 * a:6.1f}" for a in aps)
                  + f"   mean {100 * np.mean(aps):6.2f}   threshold {np.mean(best[name]):.4f}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
