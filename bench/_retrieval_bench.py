"""Frame retrieval on a validation set, scored by every method with paired intervals: the
validation benches' shared core (bench/sequence_validation.py, bench/view_groups_validation.py).

A *band* is one labelling of the same queries and database (the sequence bench's gap bands, or the
one labelling of a set of view groups): the frames are encoded once per scale set and each band
ranks the same score matrix by its own labels.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from _datasets import DATASETS  # bench/ is on sys.path when a script runs
from aircode_server.encoder import EncoderPipeline
from aircode_server.encoder.regions import (
    FRAME_SCALES,
    keypoint_conf_key,
    parse_keypoint_conf,
    pool_over_scales,
    scale_key,
)
from aircode_server.evaluation.datasets import RetrievalDataset
from aircode_server.evaluation.harness import (
    FeatureCache,
    Method,
    aircode_encoder,
    default_cache_dir,
    meanpool_encoder,
    vlad_encoder,
)
from aircode_server.evaluation.metrics import mean_average_precision, recall_at_k
from aircode_server.evaluation.protocol import evaluate_retrieval, retrieval_masks
from aircode_server.evaluation.run import eval_vlad_codebook
from aircode_server.evaluation.stats import paired_bootstrap_mean
from aircode_server.evaluation.verification import (
    VerifyConf,
    count_inliers,
    verified_scores,
)
from frame_pooling_validation import parse_scales  # bench/ is on sys.path
from tqdm import tqdm

METHODS = ("aircode", "meanpool", "vlad")


def add_common_args(parser: argparse.ArgumentParser, *, quick_help: str, bootstrap_help: str) -> None:
    """The options both validation benches take: weights, scales, methods, cache, threads, quick, bootstrap, json."""
    parser.add_argument("--weights", type=Path, nargs="+", default=None,
                        help="AirCode weights, each its own rows (default: the shipped file)")
    parser.add_argument("--sums", type=parse_sum, nargs="+", default=[], metavar="A+B",
                        help="also score, per entry, the normalised sum of the descriptors of two or more weights files "
                        "(paths joined by '+'), each encoding the frame as served; rows 'aircode:sum(ID+ID)'")
    parser.add_argument("--frame-scales", type=parse_scales, nargs="+", default=[tuple(FRAME_SCALES)], metavar="S+S+...",
                        help="image scales of each frame, each set its own rows (default: the service's)")
    parser.add_argument("--methods", default="aircode,meanpool,vlad", help="comma list of aircode, meanpool, vlad")
    parser.add_argument("--keypoint-confs", type=parse_keypoint_conf, nargs="+", default=[{}], metavar="JSON",
                        help="SIFT settings of every method's key-points (overrides of the extractor's conf, "
                        "as AIRCODE_KEYPOINT_CONF), each its own rows, named after it; default {} (the extractor's own)")
    parser.add_argument("--cache-dir", type=Path, default=None, help="key-point cache (default: the eval's)")
    parser.add_argument("--verify", type=int, default=0, metavar="K",
                        help="also score every method with its top K database images per query re-ranked by the "
                        "RANSAC inliers of their key-point matches with the query (evaluation.verification); "
                        "rows 'METHOD+gvK' (default 0: none)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--bootstrap", type=int, default=1000, metavar="N", help=bootstrap_help)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--per-query", action="store_true",
                        help="also print each query's AP per method, for the queries some method does not rank perfectly")


def check_common_args(args: argparse.Namespace) -> list[str]:
    """The methods asked for; exits naming a bad --methods or --bootstrap."""
    if args.bootstrap < 0:
        raise SystemExit(f"--bootstrap must be >= 0, got {args.bootstrap}")
    if args.verify < 0:
        raise SystemExit(f"--verify must be >= 0, got {args.verify}")
    return parse_methods(args.methods)


@dataclass
class Variant:
    """One key-point conf's methods and their key-point cache; rows name its methods ``method kp=CONF``
    (regions.keypoint_conf_key; ``own`` for the extractor's own) when more than one conf is scored."""
    conf: dict
    features: FeatureCache
    methods: list[Method]


def parse_sum(text: str) -> tuple[Path, ...]:
    """'A+B[+...]' -> the weights paths whose descriptors a --sums row adds."""
    paths = tuple(Path(part) for part in text.split("+") if part)
    if len(paths) < 2:
        raise argparse.ArgumentTypeError(f"a sum needs two or more weights paths joined by '+', got {text!r}")
    return paths


def summed_encoder(encoders: list[Callable[[list], np.ndarray]]) -> Callable[[list], np.ndarray]:
    """The normalised sum of several encoders' unit descriptors of the same sets (regions.pool_over_scales,
    the sum a frame's image scales get)."""

    def encode(sets: list) -> np.ndarray:
        return pool_over_scales([e(sets) for e in encoders])

    return encode


def parse_methods(text: str) -> list[str]:
    wanted = [m.strip() for m in text.split(",") if m.strip()]
    unknown = set(wanted) - set(METHODS)
    if unknown or not wanted:
        raise SystemExit(f"--methods: unknown {sorted(unknown)}" if unknown else "--methods is empty")
    return wanted


def build_methods(weights: list | None, wanted: list[str], *, threads: int, max_keypoints: int, cache_dir=None,
                  quick: bool = False, progress: bool = True,
                  keypoint_confs: list[dict] | None = None,
                  sums: list[tuple[Path, ...]] | None = None) -> tuple[list[EncoderPipeline], list[Variant]]:
    """The AirCode pipelines (one per weights file; None: the shipped one) and, per key-point conf
    (default: the extractor's own), its key-point cache and methods: AirCode per file, then per entry of
    ``sums`` the normalised sum of its files' descriptors, mean-pooling and VLAD (the eval's codebook on
    that conf's key-points; 8 images with ``quick``)."""
    cache_dir = cache_dir or default_cache_dir()
    first: list[EncoderPipeline] = []  # the weights ids are the same for every conf
    variants: list[Variant] = []
    for conf in keypoint_confs or [{}]:
        pipelines = [EncoderPipeline(weights_path=w, keypoints="sift", num_threads=threads, max_keypoints_per_object=max_keypoints,
                                     keypoint_conf=conf) for w in (weights or [None])]
        features = FeatureCache(pipelines[0].extractor, cache_dir)
        methods: list[Method] = []
        if "aircode" in wanted:
            methods += [Method("aircode" if len(pipelines) == 1 else f"aircode:{p.weights_id}", aircode_encoder(p),
                               info={"weights_id": p.weights_id}) for p in pipelines]
            for paths in sums or []:
                summed = [EncoderPipeline(weights_path=w, keypoints="sift", num_threads=threads,
                                          max_keypoints_per_object=max_keypoints, keypoint_conf=conf) for w in paths]
                ids = [p.weights_id for p in summed]
                methods.append(Method(f"aircode:sum({'+'.join(ids)})", summed_encoder([aircode_encoder(p) for p in summed]),
                                      info={"weights_ids": ids}))
        if "meanpool" in wanted:
            methods.append(Method("meanpool", meanpool_encoder))
        if "vlad" in wanted:
            codebook = eval_vlad_codebook(DATASETS, features, cache_dir, max_images=8 if quick else None, progress=progress)
            methods.append(Method("vlad", vlad_encoder(codebook), info={"codebook": codebook.source}))
        first = first or pipelines
        variants.append(Variant(dict(conf), features, methods))
    return first, variants


@dataclass
class Band:
    dataset: RetrievalDataset
    fields: dict  # what each of its rows says of it, e.g. {"gaps": [1, 3]}
    # counted query indices -> their bootstrap blocks (queries that are not independent share a block)
    blocks: Callable[[np.ndarray], np.ndarray]
    info: dict = field(default_factory=dict)


def score_bands(bands: list[Band], variants: list[Variant], *, frame_scales: list[tuple[float, ...]],
                max_keypoints: int, bootstrap: int, seed: int, progress: bool, verify: int = 0) -> list[dict]:
    """One row per scale set, band, key-point conf and method: mAP, recall@1, recall@5; with more than
    one row per band and ``bootstrap`` > 0, every row after its band's first carries ``vs_first``: its
    mAP gain on the first row's with a 95 % interval from paired resamples of the band's blocks of
    queries (every conf ranks the same queries: one without a descriptor never matches).
    ``verify`` K > 0: every method also gets a row ``METHOD+gvK``, its top K per query re-ranked by
    geometric verification (evaluation.verification) on the scale-1 key-points of its conf; each band
    re-ranks its own shortlists (they leave out what the band ignores)."""
    rows = []
    verifier = Verifier(verify, progress) if verify else None
    for scales in frame_scales:
        matrices: dict[str, np.ndarray] = {}
        confs: dict[str, dict] = {}
        caches: dict[str, FeatureCache] = {}
        for variant in variants:
            found: dict[str, np.ndarray] = {}
            evaluate_retrieval(bands[0].dataset, variant.methods, variant.features, progress=progress,
                               max_keypoints=max_keypoints, frame_scales=scales, scores_out=found)
            label = keypoint_conf_key(variant.conf)
            for name, scores in found.items():
                key = f"{name} kp={label or 'own'}" if len(variants) > 1 else name
                matrices[key], confs[key], caches[key] = scores, variant.conf, variant.features
        for band in bands:
            positives, exclude = retrieval_masks(band.dataset)
            band_rows, aps, counted = [], {}, None
            ranked = dict(matrices)
            if verifier is not None:
                for name, scores in matrices.items():
                    ranked[f"{name}+gv{verify}"] = verifier.rerank(band.dataset, scores, caches[name], exclude)
                    confs[f"{name}+gv{verify}"] = confs[name]
            for name, scores in ranked.items():
                r = recall_at_k(scores, positives, (1, 5), exclude)
                m = mean_average_precision(scores, positives, exclude)
                aps[name], counted = m["aps"], np.asarray(m["query_indices"])  # the same queries for every method
                band_rows.append({"method": name, "keypoint_conf": confs[name], "frame_scales": list(scales), **band.fields, "mAP": m["mAP"],
                                  "recall@1": r["recall@1"], "recall@5": r["recall@5"], "queries": r["num_queries"],
                                  "query_aps": {Path(band.dataset.queries[q]).name: float(ap)
                                                for q, ap in zip(m["query_indices"], m["aps"])}})
            if bootstrap and len(aps) > 1:
                # The same queries for every method (the positives are the band's), so the draws are paired.
                first = band_rows[0]["method"]
                stats = paired_bootstrap_mean(aps, first, resamples=bootstrap, seed=seed, blocks=band.blocks(counted))
                for row in band_rows[1:]:
                    vs = stats["vs_reference"][row["method"]]
                    row["vs_first"] = {"method": first, "gain": 0.0 - vs["diff"], "ci": [0.0 - vs["ci"][1], 0.0 - vs["ci"][0]],
                                       "share_ahead": 1.0 - vs["share_ahead"], "resamples": bootstrap, **band.info}
            rows += band_rows
    return rows


class Verifier:
    """Re-ranks score matrices' shortlists by geometric verification (``--verify``); an image pair is
    matched once per key-point cache, whichever method or band shortlists it."""

    def __init__(self, top_k: int, progress: bool):
        self.top_k, self.progress, self.conf = top_k, progress, VerifyConf()
        self.counted: dict[tuple, int] = {}

    def rerank(self, dataset: RetrievalDataset, scores: np.ndarray, features: FeatureCache,
               exclude: np.ndarray | None) -> np.ndarray:
        def inliers(q: int, j: int) -> int:
            key = (id(features), dataset.queries[q], dataset.database[j])
            if key not in self.counted:
                self.counted[key] = count_inliers(features(key[1]), features(key[2]), self.conf)
                bar.update()
            return self.counted[key]

        with tqdm(desc=f"{dataset.name} verification", disable=not self.progress, leave=False) as bar:
            return verified_scores(scores, inliers, self.top_k, exclude)


def print_query_aps(rows: list[dict], *, band_cell: Callable[[dict], str]) -> None:
    """Each query's AP per method (``--per-query``), a table per band and scale set, the queries that
    some method does not rank perfectly only: which views a change wins or loses."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((band_cell(r), tuple(r["frame_scales"])), []).append(r)
    for (band, scales), group in groups.items():
        queries = [q for q in group[0]["query_aps"] if any(r["query_aps"].get(q, 1.0) < 1.0 for r in group)]
        print(f"\nper-query AP, {band}, image scales {'+'.join(scale_key(v) for v in scales)}: "
              f"{len(queries)} of {len(group[0]['query_aps'])} queries below 1 for some method")
        if queries:
            print(f"| query | {' | '.join(r['method'] for r in group)} |\n|---|{'---:|' * len(group)}")
            for q in queries:
                cells = " | ".join(f"{r['query_aps'][q]:.4f}" for r in group)
                print(f"| {q} | {cells} |")


def print_rows(rows: list[dict], *, band_title: str, band_cell: Callable[[dict], str], interval_note: str) -> None:
    """The rows as a markdown table (a band column titled ``band_title``), and how the intervals were drawn."""
    paired = any("vs_first" in r for r in rows)
    extra = (" | mAP gain on the first row of its band [95 % interval] | resamples ahead", "|---:|---:") if paired else ("", "")
    print(f"| method | image scales | {band_title} | mAP | R@1 | R@5{extra[0]} |\n|---|---|---:|---:|---:|---:{extra[1]}|")
    for r in rows:
        cells = ""
        if paired:
            vs = r.get("vs_first")
            cells = (f" | {vs['gain']:+.4f} [{vs['ci'][0]:+.4f}, {vs['ci'][1]:+.4f}] | {100 * vs['share_ahead']:.0f} %"
                     if vs else " | | ")
        print(f"| {r['method']} | {'+'.join(scale_key(v) for v in r['frame_scales'])} | {band_cell(r)} | "
              f"{r['mAP']:.4f} | {r['recall@1']:.4f} | {r['recall@5']:.4f}{cells} |")
    if paired:
        print(interval_note)
