"""One training step's forward + backward of the shipped AirCode in float32 and under bf16
autocast (what ``aircode-db train --precision`` picks), every module trained and all but the
position encoder frozen, same objects, same run. Prints the machine (and whether its CPU has
native bfloat16) and the seconds of each.

    python bench/train_precision.py                 # 24 objects of 20-128 key-points, 3 repeats
    python bench/train_precision.py --quick         # 4 objects, one repeat (smoke run)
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

import numpy as np
import torch
from _machine import machine_line
from aircode_server.encoder.aircode import AirCode, native_bf16
from aircode_server.encoder.weights import default_weights_path, load_weights

ALL_BUT_POSITIONS = ["layers", "graph_out", "location_1", "location_2", "content_1", "content_2", "output"]


def step_seconds(batch: dict, bf16: bool, frozen: list[str], repeats: int) -> float:
    model = load_weights(default_weights_path())[0].train()
    for name in frozen:  # as the trainer freezes: no gradient, eval-mode BatchNorm
        getattr(model, name).requires_grad_(False).eval()
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            descriptor = model(batch)["descriptor"].float()
        (descriptor @ descriptor.T).sum().backward()
        best = min(best, time.perf_counter() - started)
    return best


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--objects", type=int, default=24)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="4 objects, one repeat (smoke run)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON on stdout (the table goes to stderr)")
    args = parser.parse_args(argv)
    if args.quick:
        args.objects, args.repeats = 4, 1
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    sets = []
    for n in rng.integers(20, 128, size=args.objects):
        descriptors = np.abs(rng.normal(size=(n, 128))).astype(np.float32)
        descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
        sets.append((torch.from_numpy(rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)), torch.from_numpy(descriptors)))
    batch = AirCode.pad(sets)
    table = sys.stderr if args.json else sys.stdout
    out: dict = {"machine": machine_line(), "native_bf16": native_bf16(), "objects": args.objects, "quick": args.quick, "runs": {}}
    print(f"machine: {out['machine']}; native bf16: {out['native_bf16']}; {args.objects} objects, best of {args.repeats}", file=table)
    print("| modules trained | fp32 s/step | bf16 autocast s/step | bf16 / fp32 |\n|---|---:|---:|---:|", file=table)
    for name, frozen in (("all", []), ("position encoder only", ALL_BUT_POSITIONS)):
        fp32 = step_seconds(batch, False, frozen, args.repeats)
        bf16 = step_seconds(batch, True, frozen, args.repeats)
        out["runs"][name] = {"fp32": fp32, "bf16": bf16, "ratio": bf16 / fp32}
        print(f"| {name} | {fp32:.2f} | {bf16:.2f} | {bf16 / fp32:.2f}x |", file=table, flush=True)
    if args.json:
        print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
