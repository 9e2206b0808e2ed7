"""A spatially balanced key-point cap for whole frames, on the frame validation (stage 30, not shipped).

    python bench/frame_keypoint_cut.py --cells 4 --cache-dir runs/.cache/keypoints --configs 2x2@0.7+3x3@0.4
    python bench/frame_keypoint_cut.py --cells 4 --frame-crop 0.3 0.6 ...   # harder frames
    python bench/frame_keypoint_cut.py --cells 4 --quick --json              # smoke run (CI)

The service keeps a region-less frame's strongest 512 key-points. This probe keeps 512 by rounds
over a CELLS x CELLS grid on the set's extent instead: each round takes every cell's
next-strongest key-point, stronger first within a round, until the cap. It swaps that cut into the
trainer's whole-frame cut (``training.views.whole_frame_pair``, both views; objects keep the
strongest-first cut) and runs ``frame_pooling_validation.py`` with the other arguments, so its rows
compare with that script's (``--cells 0`` = the served cut, the same figures). The JSON also
counts the frame sets the balanced cut changed (``frames_recut``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for sub in ("server", "schemas", "bench"):
    if str(ROOT / sub) not in sys.path:
        sys.path.insert(0, str(ROOT / sub))

import numpy as np
from aircode_server.training import validate, views

STRONGEST_FIRST = views._strongest  # the served cut, kept before main() swaps the module's


def balanced_cut(indices: np.ndarray, keypoints: np.ndarray, scores: np.ndarray, limit: int, cells: int) -> np.ndarray:
    """``limit`` of ``indices`` by rounds over a cells x cells grid on their extent (sorted indices)."""
    if cells <= 0 or indices.size <= limit:
        return STRONGEST_FIRST(indices, scores, limit)
    xy = keypoints[indices]
    lo, hi = xy.min(0), xy.max(0)
    cell = np.minimum(((xy - lo) / np.maximum(hi - lo, 1e-9) * cells).astype(int), cells - 1)
    cell_id = cell[:, 1] * cells + cell[:, 0]
    s = scores[indices]
    by_cell = np.lexsort((-s, cell_id))  # cell by cell, strongest first
    sorted_cell = cell_id[by_cell]
    starts = np.r_[0, np.flatnonzero(np.diff(sorted_cell)) + 1]
    rank = np.empty(indices.size, int)
    rank[by_cell] = np.arange(indices.size) - np.repeat(starts, np.diff(np.r_[starts, indices.size]))
    keep = np.lexsort((-s, rank))[:limit]  # round by round, stronger first within a round
    return np.sort(indices[keep])


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--cells", type=int, required=True, help="grid cells per side (0 = the served strongest-first cut)")
    args, rest = parser.parse_known_args(argv)
    keypoints_of: dict[int, np.ndarray] = {}  # id(scores) -> key-points, for the pair being cut
    recut = [0]
    strongest, whole_frame_pair = STRONGEST_FIRST, validate.whole_frame_pair

    def cut(indices, scores, limit):
        if id(scores) not in keypoints_of:
            return strongest(indices, scores, limit)
        out = balanced_cut(indices, keypoints_of[id(scores)], scores, limit, args.cells)
        recut[0] += int(not np.array_equal(out, strongest(indices, scores, limit)))
        return out

    def pair(image_index, image, view, conf, rng):
        keypoints_of.update({id(f["scores"]): f["keypoints"] for f in (image.features, view.features)})
        try:
            return whole_frame_pair(image_index, image, view, conf, rng)
        finally:
            keypoints_of.clear()

    as_json = "--json" in rest
    table = io.StringIO()
    views._strongest, validate.whole_frame_pair = cut, pair
    try:
        import frame_pooling_validation

        with contextlib.redirect_stdout(table):
            result = frame_pooling_validation.main([a for a in rest if a != "--json"])
    finally:
        views._strongest, validate.whole_frame_pair = strongest, whole_frame_pair
    result.update({"cells": args.cells, "frames_recut": recut[0]})
    if as_json:
        print(json.dumps(result, indent=1))
    else:
        print(table.getvalue(), end="")
        print(f"cut: {'strongest first' if args.cells <= 0 else f'balanced over {args.cells} x {args.cells} cells'}; "
              f"{recut[0]} frame sets cut differently from strongest-first")
    return result


if __name__ == "__main__":
    main()
