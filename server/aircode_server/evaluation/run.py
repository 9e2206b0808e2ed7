"""``aircode-db eval``: AirCode vs baselines on the paper's protocols, on local datasets.

    aircode-db eval --out eval-results            # shipped weights, the four shared sets
    aircode-db eval --weights my.pt --datasets mot,otb:/data/OTB2013 --gaps 1,10

Writes ``results.json`` (everything, including PR curves), ``results.md`` (tables),
``pr_curves.png``, ``ap_by_gap.png`` (AP against d with 95 % intervals), ``matches_<set>.jpg`` (one frame pair
per matching set, each method's matches drawn) and ``relocalization_<set>.jpg`` (queries and each method's
first-ranked image) into ``--out``. Protocols: see protocol.py; thresholds: calibration.py.
The VLAD codebook is learned on ``--vlad-train`` (COCO train images), thresholds on
``--calibrate`` (COCO val images); both are checked to share no image with the
evaluation sets.
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np

from aircode_server.encoder.regions import parse_keypoint_conf, parse_scale

from .baselines import VladCodebook
from .calibration import build_validation_set, calibrate_threshold
from .datasets import (
    DatasetError,
    MatchingDataset,
    RetrievalDataset,
    list_images,
    resolve_dataset,
)
from .harness import (
    FeatureCache,
    Method,
    aircode_encoder,
    default_cache_dir,
    meanpool_encoder,
    random_init_pipeline,
    vlad_encoder,
)
from .plots import (
    markdown_report,
    plot_ap_by_gap,
    plot_match_examples,
    plot_pr_curves,
    plot_relocalization_examples,
)
from .protocol import evaluate_matching, evaluate_retrieval

ALL_METHODS = ("aircode", "aircode_random", "meanpool", "vlad")
METHOD_ALIASES = {"random": "aircode_random", "mean": "meanpool", "meanpool_rootsift": "meanpool"}
FALLBACK_THRESHOLD = 0.8
# Model-card keys, in order of preference, that may hold the trained operating threshold.
THRESHOLD_KEYS = ("threshold", "operating_threshold", "match_threshold", "min_score")


class EvalError(RuntimeError):
    """The evaluation cannot run as asked (bad arguments, missing data, leaked eval data)."""


def _image_scale(text: str):
    """'0.71' -> 0.71; 'SXxSY' -> a tilt (sx, sy) (encoder.regions.parse_scale)."""
    try:
        return parse_scale(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="aircode-db eval",
        description="Evaluate AirCode object descriptors against mean-pooled RootSIFT and VLAD "
        "(object matching AP/F1 over frame gaps, relocalization recall@k).",
    )
    p.add_argument("--weights", type=Path, default=None, help="AirCode weights file (default: the shipped one)")
    p.add_argument(
        "--compare-weights", action="append", default=[], metavar="NAME=PATH",
        help="another AirCode weights file scored in the same run on the same key-points, as method "
        "aircode:NAME (e.g. the no-sparsity ablation); its threshold comes from its own model card; repeatable",
    )
    p.add_argument("--keypoints", default="sift", help="key-points backend (sift | superpoint)")
    p.add_argument("--superpoint-weights", type=Path, default=None, help="superpoint_v1.pth for --keypoints superpoint")
    p.add_argument(
        "--datasets",
        default="mot,davis,scannet,phototourism",
        help="comma list of mot, davis, scannet, phototourism (under --data-root), kind:path "
        "(kinds: mot, davis, otb, kitti, scannet, phototourism) or plain paths",
    )
    p.add_argument("--data-root", type=Path, default=Path("../shared/datasets"), help="root of the named datasets")
    p.add_argument("--gaps", default="1,3,5,10", help="frame gaps d: frame t is paired with t+d (d-1 frames between)")
    p.add_argument("--out", type=Path, default=Path("eval-results"), help="output folder")
    p.add_argument("--methods", default=",".join(ALL_METHODS), help=f"comma list from {', '.join(ALL_METHODS)}")
    p.add_argument(
        "--vlad-train", type=Path, default=None,
        help="training images for the VLAD codebook (default: <data-root>/coco128/images/train2017); never an eval set",
    )
    p.add_argument("--vlad-words", type=int, default=64, help="VLAD codebook size")
    p.add_argument("--vlad-max-images", type=int, default=128, help="training images used for the codebook")
    p.add_argument("--threshold", type=float, default=None, help="AirCode operating threshold (overrides all else)")
    p.add_argument(
        "--calibrate", default=None,
        help="validation data for F1-maximising thresholds (coco128 root, coco_tiny root, an images/val2017 "
        "folder or instances_*.json); default <data-root>/coco128 val2017 for the baselines; 'none' to skip",
    )
    p.add_argument("--calibrate-max-images", type=int, default=40, help="validation images used")
    p.add_argument("--calibrate-max-objects", type=int, default=200, help="validation objects used")
    p.add_argument("--max-frames", type=int, default=0,
                   help="frames encoded per sequence: one seeded window of this many (0 = all annotated frames)")
    p.add_argument("--max-pairs", type=int, default=0, help="frame pairs per gap per sequence (0 = all in the window)")
    p.add_argument("--max-keypoints-per-object", type=int, default=512,
                   help="strongest key-points a whole frame (and each of its pooling boxes) keeps, as the service's "
                   "AIRCODE_MAX_KEYPOINTS_PER_OBJECT")
    p.add_argument("--object-max-keypoints", type=int, default=None, metavar="N",
                   help="strongest key-points an object (an annotated region, a grid box) keeps at every object scale, "
                   "as the service's AIRCODE_OBJECT_MAX_KEYPOINTS (default: the service's, encoder.regions."
                   "OBJECT_MAX_KEYPOINTS; 512 = the protocol before stage 35); every method gets the same key-points")
    p.add_argument("--no-box-ownership", action="store_true",
                   help="each annotated box (and grid box) keeps every key-point inside it, instead of sharing out the "
                   "overlaps of a frame's boxes as the service's AIRCODE_BOX_KEYPOINT_OWNERSHIP does (the protocol "
                   "before it); every method gets the same key-points")
    p.add_argument("--object-colour", type=float, default=0.0, metavar="W",
                   help="weight of an object's colour in every method's descriptors of the matching sets, as the "
                   "service's AIRCODE_OBJECT_COLOUR fuses it (encoder/colour.py), and in their thresholds (each mixed "
                   "with the colour threshold alike); 0 = none, the default. Whole frames and grid boxes stay uncoloured")
    p.add_argument("--object-colour-grey-world", action="store_true",
                   help="with --object-colour: take each frame's colour after grey-world balancing, as the service's "
                   "AIRCODE_OBJECT_COLOUR_GREY_WORLD")
    p.add_argument("--no-frame-pooling", action="store_true",
                   help="encode a region-less frame as one AirCode set, not pooled over its grids of boxes as the "
                   "service pools it (the protocol before frame pooling)")
    p.add_argument("--frame-scales", type=_image_scale, nargs="+", default=None, metavar="S",
                   help="image scales of a region-less frame, the first 1 (default: the service's, "
                   "encoder.regions.FRAME_SCALES; '1' = the frame alone; SXxSY, e.g. 0.5x1, a tilt: the frame resized "
                   "by SX across and SY down). Every method, baselines included, describes "
                   "a whole frame by the normalised sum of its descriptors over these scales, from the same key-points")
    p.add_argument("--object-scales", type=float, nargs="+", default=None, metavar="S",
                   help="image scales of an object (an annotated region), the first 1 (default: the service's, "
                   "encoder.regions.OBJECT_SCALES; '1' = the region alone, the protocol before stage 33). Every method, "
                   "baselines included, describes an object by the normalised sum of its descriptors over these scales, "
                   "from the same key-points")
    p.add_argument("--keypoint-conf", type=parse_keypoint_conf, default=None, metavar="JSON",
                   help="key-point conf overrides of a frame's key-points, e.g. '{\"upright\": true}' (default: none, the "
                   "extractor's own, as the service's); whole frames use it, objects --object-keypoint-conf on top of "
                   "it; every method gets the same key-points")
    p.add_argument("--object-keypoint-conf", type=parse_keypoint_conf, default=None, metavar="JSON",
                   help="key-point conf overrides of an object's key-points, as the service's AIRCODE_OBJECT_KEYPOINT_CONF "
                   "(default: the service's, encoder.regions.OBJECT_KEYPOINT_CONF; '{}' = the frames' conf, the protocol "
                   "before stage 34); every method gets the same key-points. Whole frames keep the frames' conf")
    p.add_argument("--min-keypoints", type=int, default=5, help="objects with fewer key-points are not encoded")
    p.add_argument("--seed", type=int, default=0, help="seed of every subsampling and warp")
    p.add_argument("--reloc-grid", type=int, default=0, metavar="N",
                   help="also score relocalization with every image as its whole frame + N x N boxes, ranked by the "
                   "service's relocalization rule (a diagnostic; 0 = off)")
    p.add_argument("--reloc-grid-box", type=float, default=0.4, metavar="F",
                   help="--reloc-grid box size as a fraction of the image's width and height")
    p.add_argument("--bootstrap", type=int, default=1000, metavar="N",
                   help="paired bootstrap resamples of the frame pairs behind every matching AP's 95%% interval, "
                   "and of the queries behind every relocalization mAP's (0 = none); relocalization recall always "
                   "gets Wilson intervals and exact sign tests")
    p.add_argument("--cache-dir", type=Path, default=None, help="key-point cache (default ~/.cache/aircode-db/eval)")
    p.add_argument("--no-cache", action="store_true", help="do not read or write the disk cache")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--batch-size", type=int, default=16, help="objects per AirCode forward pass")
    p.add_argument("--precision", choices=("fp32", "bf16", "int8", "auto"), default="fp32",
                   help="AirCode arithmetic: fp32 (default, the trained model's exact maths) or what the "
                   "server runs (auto = the server's AIRCODE_ENCODER_PRECISION default: bf16 where the CPU has it)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def _parse_methods(text: str) -> list[str]:
    out = []
    for raw in text.split(","):
        name = METHOD_ALIASES.get(raw.strip(), raw.strip())
        if not name:
            continue
        if name not in ALL_METHODS:
            raise EvalError(f"unknown method {raw!r}; known: {', '.join(ALL_METHODS)}")
        out.append(name)
    if not out:
        raise EvalError("--methods is empty")
    return list(dict.fromkeys(out))


def _parse_compare(specs: list[str]) -> dict[str, Path]:
    """``--compare-weights NAME=PATH`` values -> {NAME: PATH}, checked before any model loads."""
    out: dict[str, Path] = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        name = name.strip()
        if not sep or not name or not path.strip():
            raise EvalError(f"--compare-weights takes NAME=PATH, got {spec!r}")
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise EvalError(f"--compare-weights name {name!r}: use letters, digits, '_', '.' or '-'")
        if name in out:
            raise EvalError(f"--compare-weights name {name!r} is given twice")
        if not Path(path).is_file():
            raise EvalError(f"--compare-weights {name}: no file {path}")
        out[name] = Path(path)
    return out


def _parse_gaps(text: str) -> list[int]:
    try:
        gaps = sorted({int(g) for g in text.split(",") if g.strip()})
    except ValueError as exc:
        raise EvalError(f"--gaps must be comma-separated integers, got {text!r}") from exc
    if not gaps or gaps[0] < 1:
        raise EvalError(f"--gaps must be integers >= 1, got {text!r}")
    return gaps


def model_card_threshold(card: dict | None) -> float | None:
    """The operating threshold a model card states, looked up at the top and one level down."""
    if not card:
        return None
    scopes = [card] + [v for v in card.values() if isinstance(v, dict)]
    for scope in scopes:
        for key in THRESHOLD_KEYS:
            v = scope.get(key)
            if isinstance(v, (int, float)) and -1.0 <= float(v) <= 1.0:
                return float(v)
    return None


def card_threshold_at(
    card: dict | None, object_scales: tuple[float, ...], keypoint_conf: dict | None = None,
    max_keypoints: int | None = None,
) -> float | None:
    """The operating threshold a model card states for objects described at ``object_scales`` under
    ``keypoint_conf``: its validated one for them (``object_scales.thresholds``, aircode-db
    object-scales) when they are more than the region alone at scale 1 and it has one, else
    ``model_card_threshold``, as the service picks its default. None when ``max_keypoints`` (the
    objects' cut) is not the cap the card validated its thresholds at (its training view's), as the
    service then holds none of them validated: the eval calibrates instead."""
    from aircode_server.encoder.regions import object_encoding_key
    from aircode_server.encoder.weights import card_validation_cap

    validated_cap = card_validation_cap(card)
    if max_keypoints is not None and validated_cap is not None and validated_cap != int(max_keypoints):
        return None
    if card and (tuple(object_scales) != (1.0,) or keypoint_conf):
        thr = ((card.get("object_scales") or {}).get("thresholds") or {}).get(object_encoding_key(object_scales, keypoint_conf))
        if isinstance(thr, (int, float)):
            return float(thr)
    return model_card_threshold(card)


def _dataset_images(ds: MatchingDataset | RetrievalDataset) -> set[Path]:
    if isinstance(ds, RetrievalDataset):
        return {p.resolve() for p in [*ds.database, *ds.queries]}
    return {o.image_path.resolve() for s in ds.sequences for objs in s.frames.values() for o in objs}


def _check_disjoint(what: str, paths: list[Path], eval_images: set[Path]) -> None:
    leaked = sorted({p.resolve() for p in paths} & eval_images)
    if leaked:
        raise EvalError(f"{what} shares {len(leaked)} images with the evaluation sets (e.g. {leaked[0]}); use other data")


def train_vlad(
    images: list[Path], features: FeatureCache, num_words: int, seed: int, cache_dir: Path | None,
    per_image: int = 500, progress: bool = True,
) -> VladCodebook:
    """k-means codebook over key-point descriptors of training images (cached on disk)."""
    import hashlib

    from tqdm import tqdm

    key = hashlib.sha1(
        json.dumps([[str(p) for p in images], num_words, seed, per_image, features._tag]).encode()
    ).hexdigest()[:16]
    cached = cache_dir / f"vlad-{key}.npz" if cache_dir is not None else None
    if cached is not None and cached.is_file():
        return VladCodebook.load(cached)
    rng = np.random.default_rng(seed)
    chunks = []
    for p in tqdm(images, desc="VLAD training key-points", disable=not progress, leave=False):
        d = features(p)["descriptors"]
        if d.shape[0] > per_image:
            d = d[rng.choice(d.shape[0], per_image, replace=False)]
        chunks.append(d)
    data = np.concatenate(chunks) if chunks else np.zeros((0, 1), np.float32)
    source = f"{len(images)} images from {images[0].parent if images else '?'}, {data.shape[0]} descriptors"
    codebook = VladCodebook.train(data, source=source, num_words=num_words, seed=seed)
    if cached is not None:
        codebook.save(cached)
    return codebook


def default_vlad_train(data_root: Path) -> Path:
    """Where the eval learns its VLAD codebook unless ``--vlad-train`` says otherwise (never an eval set)."""
    return Path(data_root) / "coco128" / "images" / "train2017"


def eval_vlad_codebook(
    data_root: Path, features: FeatureCache, cache_dir: Path | None, *, max_images: int | None = None,
    progress: bool = True,
) -> VladCodebook:
    """The codebook ``aircode-db eval`` learns when given no VLAD options: its default images, words and seed.

    Benches that put a VLAD row beside the eval's call this, so their row is the eval's baseline (and shares
    its cache). ``max_images`` cuts the image list shorter (a quick run).
    """
    defaults = build_parser()
    limit = defaults.get_default("vlad_max_images") if max_images is None else min(max_images, defaults.get_default("vlad_max_images"))
    images = list_images(default_vlad_train(data_root))[:limit]
    return train_vlad(images, features, defaults.get_default("vlad_words"), defaults.get_default("seed"), cache_dir,
                      progress=progress)


def run_evaluation(args: argparse.Namespace) -> dict:
    """Everything behind eval_main except printing; returns the results dict it wrote."""
    t_start = time.perf_counter()
    timing: dict[str, float] = {}
    progress = not args.no_progress
    gaps = _parse_gaps(args.gaps)
    if args.bootstrap < 0:
        raise EvalError(f"--bootstrap must be >= 0, got {args.bootstrap}")
    from aircode_server.encoder.colour import check_colour_weight

    try:
        check_colour_weight(args.object_colour)
    except ValueError as exc:
        raise EvalError(f"--object-colour: {exc}") from exc
    from aircode_server.encoder.regions import (
        FRAME_SCALES,
        OBJECT_SCALES,
        check_frame_scales,
    )

    try:
        frame_scales = check_frame_scales(FRAME_SCALES if args.frame_scales is None else args.frame_scales)
    except ValueError as exc:
        raise EvalError(f"--frame-scales: {exc}") from exc
    try:
        object_scales = check_frame_scales(OBJECT_SCALES if args.object_scales is None else args.object_scales, "object")
    except ValueError as exc:
        raise EvalError(f"--object-scales: {exc}") from exc
    if args.reloc_grid < 0 or not 0.0 < args.reloc_grid_box <= 1.0:
        raise EvalError(f"--reloc-grid must be >= 0 and --reloc-grid-box in (0, 1], got {args.reloc_grid} and {args.reloc_grid_box}")
    methods_wanted = _parse_methods(args.methods)
    compare = _parse_compare(args.compare_weights)
    max_frames = args.max_frames or None
    max_pairs = args.max_pairs or None
    data_root = Path(args.data_root)
    notes: list[str] = []

    # Datasets first: a typo should fail in a second, not after the model loads.
    datasets = []
    for spec in [s for s in args.datasets.split(",") if s.strip()]:
        try:
            datasets.append(resolve_dataset(spec, data_root))
        except DatasetError as exc:
            raise EvalError(f"dataset {spec!r}: {exc}") from exc
    if not datasets:
        raise EvalError("--datasets is empty")
    eval_images: set[Path] = set()
    for ds in datasets:
        eval_images |= _dataset_images(ds)

    from aircode_server.encoder import EncoderPipeline, WeightsError
    from aircode_server.encoder.aircode import resolve_precision
    from aircode_server.encoder.regions import (
        FRAME_POOLING_GRIDS,
        OBJECT_MAX_KEYPOINTS,
        describe_frame_pooling,
    )

    t0 = time.perf_counter()
    pipeline = None
    object_cap = OBJECT_MAX_KEYPOINTS if args.object_max_keypoints is None else args.object_max_keypoints
    pipeline_conf = dict(
        keypoints=args.keypoints,
        superpoint_weights=args.superpoint_weights,
        keypoint_conf=args.keypoint_conf,
        max_keypoints_per_object=args.max_keypoints_per_object,
        min_keypoints=args.min_keypoints,
        num_threads=args.threads,
        frame_pooling=() if args.no_frame_pooling else FRAME_POOLING_GRIDS,
        frame_scales=frame_scales,
        object_scales=object_scales,
        object_keypoint_conf=args.object_keypoint_conf,
        object_max_keypoints=object_cap,
        box_ownership=not args.no_box_ownership,
        precision=resolve_precision(args.precision),
    )
    try:
        from aircode_server.encoder.keypoints import build_keypoint_extractor

        if args.keypoint_conf:  # a typo in a key fails here, in a second
            build_keypoint_extractor(args.keypoints, **args.keypoint_conf)
    except ValueError as exc:
        raise EvalError(f"--keypoint-conf: {exc}") from exc
    try:
        if args.object_keypoint_conf:
            build_keypoint_extractor(args.keypoints, **{**(args.keypoint_conf or {}), **args.object_keypoint_conf})
    except ValueError as exc:
        raise EvalError(f"--object-keypoint-conf: {exc}") from exc
    try:
        pipeline = EncoderPipeline(weights_path=args.weights, **pipeline_conf)
        if not pipeline.trained:
            notes.append(f"weights {pipeline.weights_id} are marked untrained")
    except WeightsError as exc:
        if args.weights is not None:
            raise EvalError(str(exc)) from exc
        notes.append(f"no trained weights available ({exc}); the 'AirCode (trained)' row is left out")
        methods_wanted = [m for m in methods_wanted if m != "aircode"]
        if not methods_wanted:
            raise EvalError(str(exc)) from exc
    if pipeline is not None:
        random_pipeline = random_init_pipeline(pipeline) if "aircode_random" in methods_wanted else None
        base = pipeline
    else:
        random_pipeline = EncoderPipeline(
            **pipeline_conf,
            allow_untrained=True,
        )
        base = random_pipeline
    compared = {}
    for name, path in compare.items():
        try:
            compared[name] = EncoderPipeline(weights_path=path, **pipeline_conf)
        except WeightsError as exc:
            raise EvalError(f"--compare-weights {name}: {exc}") from exc
    timing["load_model"] = time.perf_counter() - t0

    cache_dir = None if args.no_cache else Path(args.cache_dir or default_cache_dir())
    features = FeatureCache(base.extractor, cache_dir)
    # Objects (annotated regions, relocalization grid boxes) are cut from the key-points the service
    # detects on a frame posted with regions; whole frames from a frame's own.
    object_features = features if base.object_extractor is base.extractor else FeatureCache(base.object_extractor, cache_dir)

    methods: list[Method] = []
    if "aircode" in methods_wanted:
        methods.append(Method("aircode", aircode_encoder(pipeline, args.batch_size), info={"weights_id": pipeline.weights_id}))
    if "aircode_random" in methods_wanted:
        methods.append(
            Method("aircode_random", aircode_encoder(random_pipeline, args.batch_size), info={"weights_id": random_pipeline.weights_id})
        )
    for name, other in compared.items():
        methods.append(Method(f"aircode:{name}", aircode_encoder(other, args.batch_size),
                              info={"weights_id": other.weights_id, "weights_path": str(compare[name])}))
    if "meanpool" in methods_wanted:
        methods.append(Method("meanpool", meanpool_encoder))
    if "vlad" in methods_wanted:
        t0 = time.perf_counter()
        train_dir = Path(args.vlad_train) if args.vlad_train else default_vlad_train(data_root)
        if not train_dir.is_dir():
            raise EvalError(f"VLAD training folder {train_dir} does not exist (set --vlad-train)")
        train_images = list_images(train_dir)[: args.vlad_max_images]
        _check_disjoint("--vlad-train", train_images, eval_images)
        codebook = train_vlad(train_images, features, args.vlad_words, args.seed, cache_dir, progress=progress)
        methods.append(Method("vlad", vlad_encoder(codebook), info={"codebook": codebook.source, "words": codebook.num_words}))
        timing["vlad_codebook"] = time.perf_counter() - t0

    # Thresholds: --threshold > explicit --calibrate > model card > default calibration > fallback.
    calibrate_spec = args.calibrate
    explicit_calibration = calibrate_spec is not None and calibrate_spec.lower() != "none"
    if calibrate_spec is None:
        default_val = data_root / "coco128"
        calibrate_path = default_val if default_val.is_dir() else None
    else:
        calibrate_path = Path(calibrate_spec) if explicit_calibration else None
    object_conf = base.object_keypoint_conf
    card_thr = {f"aircode:{name}": card_threshold_at(other.model_card, object_scales, object_conf, object_cap)
                for name, other in compared.items()}
    card_thr["aircode"] = (card_threshold_at(pipeline.model_card, object_scales, object_conf, object_cap)
                           if pipeline is not None else None)
    to_calibrate = []
    for m in methods:
        has_card = m.name in card_thr  # a trained AirCode row: its weights' card may hold the threshold
        if m.name == "aircode" and args.threshold is not None:
            m.threshold, m.threshold_source = float(args.threshold), "--threshold"
        elif has_card and not explicit_calibration and card_thr[m.name] is not None:
            m.threshold, m.threshold_source = card_thr[m.name], "weights model card"
        elif calibrate_path is not None:
            to_calibrate.append(m)
        elif has_card:
            m.threshold, m.threshold_source = FALLBACK_THRESHOLD, "fallback default (no calibration data)"
    calibration = {}
    if to_calibrate:
        t0 = time.perf_counter()
        from .calibration import load_validation_images

        _check_disjoint("--calibrate", [v.path for v in load_validation_images(calibrate_path)], eval_images)
        val = build_validation_set(
            calibrate_path, object_features, max_images=args.calibrate_max_images, max_objects=args.calibrate_max_objects,
            seed=args.seed, min_keypoints=args.min_keypoints, max_keypoints=object_cap,
            progress=progress, object_scales=object_scales,
        )
        for m in to_calibrate:
            if progress:
                print(f"calibrating {m.name} on {len(val.view_a)} validation objects", flush=True)
            c = calibrate_threshold(m, val)
            calibration[m.name] = c
            m.threshold = c["threshold"]
            m.threshold_source = f"F1-max on validation {calibrate_path} ({val.num_images} images, {len(val.view_a)} objects, warped views)"
        timing["calibration"] = time.perf_counter() - t0
    if args.object_colour:
        from aircode_server.encoder.colour import colour_threshold

        for m in methods:
            if m.threshold is not None and m.threshold_source != "--threshold":
                m.threshold = colour_threshold(m.threshold, args.object_colour)
                m.threshold_source += f", mixed with the colour threshold at weight {args.object_colour:g}"

    results: dict = {
        "config": {
            "weights_id": pipeline.weights_id if pipeline is not None else None,
            "weights_path": str(getattr(pipeline, "weights_path", None)) if pipeline is not None else None,
            "trained": bool(pipeline.trained) if pipeline is not None else None,
            "model_card": pipeline.model_card if pipeline is not None else None,
            "random_init_weights_id": random_pipeline.weights_id if random_pipeline is not None else None,
            "compare_weights": {
                name: {"weights_id": other.weights_id, "weights_path": str(compare[name]), "model_card": other.model_card}
                for name, other in compared.items()
            },
            "keypoints": args.keypoints,
            "extractor_conf": getattr(base.extractor, "conf", {}),
            "object_keypoint_conf": dict(base.object_keypoint_conf),  # overrides for objects (regions)
            "gaps": gaps,
            "gap_meaning": "frame t paired with frame t+d (d-1 frames between them; d=1 = consecutive frames)",
            "datasets": [d.name for d in datasets],
            "max_frames": max_frames,
            "max_pairs": max_pairs,
            "max_keypoints_per_object": args.max_keypoints_per_object,  # whole frames
            "object_max_keypoints": object_cap,  # objects and grid boxes
            "box_ownership": pipeline_conf["box_ownership"],  # the boxes of a frame share out their overlaps
            "object_colour": args.object_colour,  # weight of an object's colour in the matching sets' descriptors
            "object_colour_grey_world": bool(args.object_colour_grey_world and args.object_colour),
            "aircode_frame_pooling": describe_frame_pooling(pipeline_conf["frame_pooling"]),
            "frame_scales": list(frame_scales),
            "object_scales": list(object_scales),
            "aircode_precision": pipeline_conf["precision"],
            "min_keypoints": args.min_keypoints,
            "seed": args.seed,
            "bootstrap_resamples": args.bootstrap,
            "thresholds": {m.name: {"threshold": m.threshold, "source": m.threshold_source} for m in methods},
            "methods": {m.name: m.info for m in methods},
            "python": platform.python_version(),
        },
        "calibration": calibration,
        "matching": {},
        "relocalization": {},
        "notes": notes,
    }

    for ds in datasets:
        t0 = time.perf_counter()
        if progress:
            print(f"evaluating {ds.name}", flush=True)
        if isinstance(ds, MatchingDataset):
            res = evaluate_matching(
                ds, methods, object_features, gaps, max_frames=max_frames, max_pairs=max_pairs, seed=args.seed,
                min_keypoints=args.min_keypoints, max_keypoints=object_cap, progress=progress,
                bootstrap=args.bootstrap, object_scales=object_scales, box_ownership=pipeline_conf["box_ownership"],
                object_colour=args.object_colour, object_colour_grey_world=args.object_colour_grey_world,
            )
            results["matching"][ds.name] = res
            cut = [s for s in res["sampling"] if s["frames_used"] < s["annotated_frames"]]
            if cut:
                notes.append(
                    f"{ds.name}: subsampled (seed {args.seed}) to one window of <= {max_frames} frames per sequence"
                    + (f" and <= {max_pairs} frame pairs per gap" if max_pairs else "")
                    + ": " + "; ".join(f"{s['sequence']} frames {s['first_frame']}-{s['last_frame']} of "
                                       f"{s['annotated_frames']}" for s in cut)
                )
        else:
            results["relocalization"][ds.name] = evaluate_retrieval(
                ds, methods, features, min_keypoints=args.min_keypoints,
                max_keypoints=args.max_keypoints_per_object, progress=progress, frame_scales=frame_scales,
                bootstrap=args.bootstrap, seed=args.seed,
            )
            if args.reloc_grid:
                # A diagnostic beside the whole-frame protocol: frames as region grids, ranked by the service's rule.
                results["relocalization"][f"{ds.name} grid {args.reloc_grid}x{args.reloc_grid}"] = evaluate_retrieval(
                    ds, methods, features, min_keypoints=args.min_keypoints,
                    max_keypoints=args.max_keypoints_per_object, progress=progress,
                    grid=args.reloc_grid, grid_box=args.reloc_grid_box, frame_scales=frame_scales,
                    object_scales=object_scales, bootstrap=args.bootstrap, seed=args.seed, object_features=object_features,
                    object_max_keypoints=object_cap, box_ownership=pipeline_conf["box_ownership"],
                )
        timing[f"eval {ds.name}"] = time.perf_counter() - t0
    timing["total"] = time.perf_counter() - t_start
    results["timing_s"] = timing
    caches = {id(c): c for c in (features, object_features)}.values()
    results["keypoint_cache"] = {"dir": str(cache_dir) if cache_dir else None, "hits": sum(c.hits for c in caches),
                                 "misses": sum(c.misses for c in caches)}

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=_json_default))
    (out / "results.md").write_text(markdown_report(results))
    plot_pr_curves(results, out / "pr_curves.png")
    plot_ap_by_gap(results, out / "ap_by_gap.png")
    plot_match_examples(results, out)
    plot_relocalization_examples(results, out)
    return results


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def eval_main(argv: list[str] | None = None) -> int:
    """Entry point of ``aircode-db eval``; returns the process exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        results = run_evaluation(args)
    except (EvalError, DatasetError) as exc:
        print(f"aircode-db eval: error: {exc}", file=sys.stderr)
        return 2
    print((Path(args.out) / "results.md").read_text())
    print(f"wrote {Path(args.out) / 'results.json'}, results.md, pr_curves.png, ap_by_gap.png, matches_*.jpg, "
          f"relocalization_*.jpg in {results['timing_s']['total']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(eval_main())
