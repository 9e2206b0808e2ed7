"""Six-set validation of the shipped weights: the fused float32 inference copy (what
``validate.encode_sets`` runs) against the plain ``AirCode.eval()`` forward it replaced, same
sets, same run. Prints the machine, the seconds of each and the selection of each.

    python bench/validation_speed.py            # coco128 val2017 images 1-40, as train / whiten validate
    python bench/validation_speed.py --quick    # smoke run: 3 images, one repeat
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import contextmanager, nullcontext
from pathlib import Path
from unittest import mock

ROOT = Path(__file__).resolve().parents[1]
for sub in ("server", "schemas"):
    if str(ROOT / sub) not in sys.path:
        sys.path.insert(0, str(ROOT / sub))

import numpy as np
import torch
from _datasets import VALIDATION  # bench/ is on sys.path when a script runs
from _machine import machine_line
from aircode_server.encoder.aircode import AirCode
from aircode_server.encoder.keypoints import build_keypoint_extractor
from aircode_server.encoder.weights import (
    card_training_option,
    default_weights_path,
    load_weights,
)
from aircode_server.training import validate
from aircode_server.training.data import load_datasets
from aircode_server.training.validate import validation_view


def plain_encode_sets(model: AirCode, sets, batch_objects: int = 64, key: str = "descriptor") -> np.ndarray:
    """The padded ``AirCode.eval()`` forward, as validation encoded before the fused copy."""
    was_training = model.training
    model.eval()
    out = []
    try:
        with torch.no_grad():
            for start in range(0, len(sets), batch_objects):
                chunk = [(torch.from_numpy(p), torch.from_numpy(d)) for p, d in sets[start : start + batch_objects]]
                out.append(model(AirCode.pad(chunk))[key].float().numpy())
    finally:
        model.train(was_training)
    return np.concatenate(out, axis=0)


@contextmanager
def plain_path():
    """Validation as it ran before the fused copy: no copy is built, every encoding is plain."""
    with mock.patch.object(AirCode, "optimize_for_inference", lambda self, precision="fp32": self), \
            mock.patch.object(validate, "encode_sets", plain_encode_sets):
        yield


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default=VALIDATION)
    parser.add_argument("--images", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cache-dir", default=None, help="key-point cache (default: none, computed afresh)")
    parser.add_argument("--quick", action="store_true", help="3 images, one repeat (smoke run)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON on stdout (the summary goes to stderr)")
    args = parser.parse_args(argv)
    if args.quick:
        args.images, args.repeats = 3, 1
    torch.set_num_threads(args.threads)
    model, info = load_weights(default_weights_path())
    records = load_datasets([args.data], split="val")[: args.images]
    started = time.perf_counter()
    sets = validate.build_validation_sets(records, build_keypoint_extractor(info.keypoints), cache_dir=args.cache_dir,
                                          view_conf=validation_view(card_training_option(info.model_card, "view")))
    build_seconds = time.perf_counter() - started
    result: dict = {"machine": machine_line(), "weights_id": info.id, "images": len(records), "quick": args.quick,
                    "sets": {name: len(pairs) for name, pairs in sets._asdict().items()}, "build_seconds": build_seconds}
    seconds: dict[str, list[float]] = {"plain": [], "fused": []}
    for _ in range(args.repeats):  # interleaved, so a slower moment of the machine hits both
        for name in ("plain", "fused"):
            with plain_path() if name == "plain" else nullcontext():
                started = time.perf_counter()
                figures = validate.score_validation(model, *sets)
                seconds[name].append(time.perf_counter() - started)
            result[name] = {"seconds": min(seconds[name]), "all_seconds": seconds[name], "selection": figures["selection"]}
    result["speedup"] = result["plain"]["seconds"] / result["fused"]["seconds"]
    print(f"machine: {result['machine']}", file=sys.stderr if args.json else sys.stdout)
    line = (f"{len(records)} images, {sum(result['sets'].values())} pairs (built in {build_seconds:.1f} s); "
            f"plain AirCode.eval() {result['plain']['seconds']:.1f} s, fused copy {result['fused']['seconds']:.1f} s "
            f"({result['speedup']:.2f}x); selection {result['plain']['selection']:.5f} / {result['fused']['selection']:.5f}")
    print(line, file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
