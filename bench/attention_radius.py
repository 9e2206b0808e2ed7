"""Write copies of a weights file whose graph attention is local: the candidates of the local-attention round.

    python bench/attention_radius.py --radii 0.25 0.5 1.0 --out runs/s54
    python bench/attention_radius.py --ks 16 64 --out runs/s54          # each key-point's k nearest
    python bench/sequence_validation.py --methods aircode --gaps 3 6-10 11-16 \\
        --weights server/aircode_server/weights/aircode_sift.pt runs/s54/r0.5/aircode_sift.pt

Each copy keeps every tensor and sets the AirCode conf ``attention_radius`` r: in each graph
attention layer a key-point attends only to the key-points within r of it in its region's
normalised [-1, 1] positions (itself always), where the paper's layer attends to all of them
(r >= 2 sqrt 2 is the same); ``--ks`` instead sets ``attention_k`` k: each key-point attends to
its k nearest key-points (itself included). The copy gets its own weights id, so the validation benches
(``--weights``) score it beside the shipped file; it applies to every set the file encodes,
whole frames and objects alike. docs/TRAINING.md, "After stage 35, seventh round", has the
rule and the figures. Writes OUT/r{R}/aircode_sift.pt (OUT/k{K}/aircode_sift.pt for --ks) and prints
one JSON line per candidate.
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

from aircode_server.encoder.aircode import valid_attention_k, valid_attention_radius
from aircode_server.encoder.weights import (
    default_weights_path,
    load_weights,
    save_weights,
)
from aircode_server.training.whiten import with_attention_radius


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, default=default_weights_path("sift"), help="input weights (default: the shipped file)")
    parser.add_argument("--radii", type=float, nargs="+", default=[], metavar="R")
    parser.add_argument("--ks", type=int, nargs="+", default=[], metavar="K")
    parser.add_argument("--out", type=Path, required=True, help="folder; each candidate is OUT/r{R}/ or OUT/k{K}/aircode_sift.pt")
    args = parser.parse_args(argv)
    if not args.radii and not args.ks:
        parser.error("give --radii or --ks")
    if not all(r > 0 and valid_attention_radius(r) for r in args.radii):
        parser.error(f"--radii must be finite and > 0, got {args.radii}")
    if not all(k >= 1 and valid_attention_k(k) for k in args.ks):
        parser.error(f"--ks must be whole numbers >= 1, got {args.ks}")
    model, info = load_weights(args.weights)
    rows = []
    candidates = [("radius", r, f"r{r:g}", with_attention_radius(model, r)) for r in args.radii]
    candidates += [("k", k, f"k{k}", with_attention_radius(model, 0.0, k)) for k in args.ks]
    for what, value, name, copy in candidates:
        card = {**info.model_card, "attention_radius": {what: value, "from": info.id}}
        path = args.out / name / "aircode_sift.pt"
        weights_id = save_weights(path, copy, keypoints=info.keypoints, model_card=card, trained=info.trained)
        rows.append({what: value, "weights_id": weights_id, "path": str(path), "from": info.id})
        print(json.dumps(rows[-1]))
    return rows


if __name__ == "__main__":
    main()
