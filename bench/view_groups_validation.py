"""Same-place retrieval of whole frames among groups of real views: a second validation of multi-view frames.

    bash bench/fetch_opencv_samples.sh                                   # once: OpenCV's sample images
    python bench/view_groups_validation.py                               # served encoding and the baselines
    python bench/view_groups_validation.py --methods aircode --weights A/aircode_sift.pt B/aircode_sift.pt
    python bench/view_groups_validation.py --manifest my_views.txt --root my_photos/
    bash bench/fetch_vismatch_views.sh                                   # once: vismatch's wide-baseline pairs
    python bench/view_groups_validation.py --manifest bench/opencv_views.txt --manifest bench/vismatch_views.txt

bench/sequence_validation.py scores one camera path around one desk. This bench scores other
places and other changes, with real photos that no evaluation uses: the groups of
``bench/opencv_views.txt`` (OpenCV's sample images, Debian's opencv-doc: the Oxford Graffiti and
Leuven pairs, aerial views, stereo pairs, a box alone and in a cluttered scene, optical-flow frames;
8 groups, 16 views). Each view queries all other images: the other views of its group are its
positives, other groups' views, the manifest's ``negatives`` and ``--max-distractors`` of the
trainer's validation images (coco128 val2017 images 1-40, held out of training) its negatives.
Every image is described as the service describes a frame posted without regions (its pooling
boxes, the ``--frame-scales``, the frame whitening); mean-pooling and VLAD (the eval's codebook)
get the same key-points at the same scales, as ``aircode-db eval`` gives them. Prints mAP,
recall@1 and recall@5 per method and scale set, and the machine; with more than one method, every
other method's mAP gain on the first row with a 95 % interval from ``--bootstrap`` paired resamples
of the groups (the views of one group are not independent queries) and the share of resamples
where it is ahead. Sixteen queries cannot rank close methods on their own: it is a second real-view
check beside the sequence bench, for a frame-side change that homographies alone would judge.

``--manifest`` repeated scores the groups of every manifest together (each view against all of them,
their negatives and the distractors), then each manifest's queries on their own (the same rankings):
``bench/vismatch_views.txt`` adds four wide-baseline groups (Sacre-Coeur near and far, Grand Central's
hall from its two ends, two 360 panoramas of a room, the Sistine ceiling and its Creation of Adam) and
three negatives from the example pairs of the vismatch wheel (``bench/fetch_vismatch_views.sh``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for sub in ("server", "schemas"):
    if str(ROOT / sub) not in sys.path:
        sys.path.insert(0, str(ROOT / sub))

import numpy as np
import torch
from _datasets import VALIDATION  # bench/ is on sys.path when a script runs
from _machine import machine_line
from _retrieval_bench import (
    Band,
    add_common_args,
    build_methods,
    check_common_args,
    print_query_aps,
    print_rows,
    score_bands,
)
from aircode_server.evaluation.datasets import (
    DatasetError,
    load_view_groups,
    read_view_group_manifests,
)
from aircode_server.evaluation.run import build_parser
from aircode_server.training.data import load_datasets

MANIFEST = Path(__file__).resolve().parent / "opencv_views.txt"
OPENCV_SAMPLES = Path.home() / ".cache" / "aircode-db" / "opencv-doc" / "usr" / "share" / "doc" / "opencv-doc" / "examples" / "data"
VISMATCH_MANIFEST = Path(__file__).resolve().parent / "vismatch_views.txt"
VISMATCH_ASSETS = Path.home() / ".cache" / "aircode-db" / "vismatch" / "assets"
# The folder each shipped manifest's images are unpacked to, and the script that unpacks them.
KNOWN_ROOTS = {MANIFEST: (OPENCV_SAMPLES, "bench/fetch_opencv_samples.sh"),
               VISMATCH_MANIFEST: (VISMATCH_ASSETS, "bench/fetch_vismatch_views.sh")}


def manifest_roots(manifests: list[Path], roots: list[Path]) -> list[tuple[Path, Path | None]]:
    """(manifest, root) per manifest: ``--root`` in order, else a shipped manifest's unpacked
    folder, else None (the manifest's folder). SystemExit naming a missing root."""
    if len(roots) > len(manifests):
        raise SystemExit(f"--root given {len(roots)} times for {len(manifests)} manifest(s): one per --manifest, in order")
    out = []
    for i, manifest in enumerate(manifests):
        known = KNOWN_ROOTS.get(manifest.resolve())
        root = roots[i] if i < len(roots) else (known[0] if known else None)
        hint = f" (run bash {known[1]} first)" if known and i >= len(roots) else ""
        if root is not None and not root.is_dir():
            raise SystemExit(f"--root: {root} does not exist{hint}")
        out.append((manifest, root))
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--manifest", type=Path, action="append", default=None,
                        help="the view groups: a line per group, its name then its images (default: bench/opencv_views.txt); "
                        "repeat it to score several manifests' groups together, then each manifest's queries alone")
    parser.add_argument("--root", type=Path, action="append", default=None,
                        help="folder a manifest's images are relative to, one per --manifest in order (default: where "
                        "bench/fetch_opencv_samples.sh and bench/fetch_vismatch_views.sh unpack them for the shipped "
                        "manifests, else the manifest's folder)")
    parser.add_argument("--distractors", default=VALIDATION,
                        help="more images of other places, negatives (a dataset spec as --val-data; default the "
                        "trainer's validation split, of which --max-distractors are used; 0 of them: none)")
    parser.add_argument("--max-distractors", type=int, default=40)
    add_common_args(parser, quick_help="4 distractors, the frame alone, VLAD on 8 images",
                    bootstrap_help="paired resamples of the groups for the intervals of every method's mAP gain (0: none)")
    args = parser.parse_args(argv)
    methods_wanted = check_common_args(args)
    if args.max_distractors < 0:
        raise SystemExit(f"--max-distractors must be >= 0, got {args.max_distractors}")
    manifests = manifest_roots(args.manifest or [MANIFEST], args.root or [])
    torch.set_num_threads(args.threads)
    eval_defaults = build_parser().parse_args([])
    if args.quick:
        args.max_distractors, args.frame_scales = min(args.max_distractors, 4), [(1.0,)]
    distractors = ([r.path for r in load_datasets([args.distractors], split="val")[: args.max_distractors]]
                   if args.max_distractors else [])
    try:  # a missing image, a one-view group, a group or image listed twice: named before the model loads
        groups, negatives, source = read_view_group_manifests(manifests)
        name = "+".join(m.stem for m, _ in manifests)
        dataset = load_view_groups(groups, [*negatives, *distractors], name=name)
    except DatasetError as exc:
        raise SystemExit(f"--manifest: {exc}") from None
    group_of = np.array([g for g, paths in enumerate(groups.values()) for _ in paths])
    pipelines, variants = build_methods(args.weights, methods_wanted, threads=args.threads,
                                        max_keypoints=eval_defaults.max_keypoints_per_object, cache_dir=args.cache_dir,
                                        quick=args.quick, progress=not args.json, keypoint_confs=args.keypoint_confs,
                                        sums=args.sums)
    # A bootstrap block is a group: its views see the same thing, so they are drawn together.
    bands = [Band(dataset, {"views": name}, lambda counted: group_of[counted], {"block": "group"})]
    if len(manifests) > 1:  # each manifest's queries alone, ranked as above (a query without positives is not counted)
        manifest_of = [source[g] for g, paths in groups.items() for _ in paths]
        for manifest, _ in manifests:
            positives = [pos if manifest_of[q] == manifest else set() for q, pos in enumerate(dataset.positives)]
            bands.append(Band(dataclasses.replace(dataset, positives=positives), {"views": manifest.stem},
                              lambda counted: group_of[counted], {"block": "group"}))
    rows = score_bands(bands, variants, frame_scales=args.frame_scales,
                       max_keypoints=eval_defaults.max_keypoints_per_object, bootstrap=args.bootstrap,
                       seed=eval_defaults.seed, progress=not args.json, verify=args.verify)
    result = {"machine": machine_line(), "manifests": [str(m) for m, _ in manifests], "groups": {g: [p.name for p in paths]
              for g, paths in groups.items()}, "views": len(dataset.queries), "negatives": len(negatives),
              "distractors": len(distractors), "weights": [p.weights_id for p in pipelines], "rows": rows}
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"{result['machine']}\n{result['views']} views in {len(groups)} groups of {name} against "
              f"each other, {len(negatives)} negatives and {len(distractors)} distractors; weights "
              f"{', '.join(result['weights'])}")
        print_rows(rows, band_title="views", band_cell=lambda r: r["views"],
                   interval_note=f"Intervals: {args.bootstrap} paired bootstrap resamples of the groups.")
        if args.per_query:
            print_query_aps(rows, band_cell=lambda r: r["views"])
    return result


if __name__ == "__main__":
    main()
