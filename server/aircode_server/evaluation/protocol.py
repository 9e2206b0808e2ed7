"""The paper's two protocols, over the datasets of datasets.py and the methods of harness.py.

Object matching ("frame pairs d-1 frames apart", AIRCODE.md): we read it as d-1 frames
*between* the two, i.e. frame t is paired with frame t+d; d = 1 means consecutive
frames. Every object of frame t is paired with every object of frame t+d; the pair is
positive iff both carry the same track identity. Objects with fewer than min_keypoints
key-points are not encoded (as in the paper) and drop out of all pairs; their count is
reported.

Relocalization: every query image's whole-frame descriptor is ranked against the
database images' whole-frame descriptors; recall@k = share of queries with a correct
database image among the top k. With ``grid`` > 0 (a diagnostic, not the default protocol)
every image is instead its whole frame plus a grid x grid of boxes, and database images are
ranked by the service's relocalization rule (``query.relocalize.relocalize_dense`` with no
threshold: the sum over query regions of the best similarity to the image's regions).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..encoder.colour import check_colour_weight, colour_descriptor, fuse_colour, grey_world_gains, region_pixels
from ..encoder.regions import box_neighbours, prepare_regions, scales_json
from ..query.relocalize import relocalize_dense
from .datasets import MatchingDataset, MatchingSequence, ObjectAnnotation, RetrievalDataset
from .harness import FeatureCache, Method, ObjectSet, add_scales, encode_all, object_set
from .metrics import (
    average_precision,
    best_f1_threshold,
    downsample_curve,
    mean_average_precision,
    precision_recall_curve,
    precision_recall_f1,
    recall_at_k,
)
from .stats import paired_bootstrap_ap, paired_bootstrap_mean, retrieval_statistics

# The method the statistics compare every other one against.
REFERENCE_METHOD = "aircode"


def select_frames(
    sequence: MatchingSequence,
    gaps: list[int],
    max_frames: int | None,
    max_pairs: int | None,
    seed: int,
) -> tuple[list[int], dict[int, list[int]]]:
    """Choose which frames to encode and which anchors t to pair with t+d, per gap.

    With no bound every annotated frame is used. ``max_frames`` bounds the frames encoded:
    we take one contiguous window of that many frames (anchors inside it pair with
    frames inside it), because a window of W frames gives about W - d pairs for every
    gap d from W encodings, where scattered anchors would need ~len(gaps)+1 frames each.
    The window start is drawn with ``seed`` among the starts whose window holds at least
    90% of the most objects any window holds (so a pooled set is not cut to the few
    long sequences). ``max_pairs`` then keeps a seeded random subset of anchors per gap.
    Returns (frames to encode, {gap: anchors}).
    """
    rng = np.random.default_rng(seed)
    annotated = sorted(t for t, objs in sequence.frames.items() if objs)
    if max_frames is not None and max_frames < 2:
        raise ValueError(f"max_frames must be >= 2 to form a pair, got {max_frames}")
    if max_frames is not None and annotated and annotated[-1] - annotated[0] + 1 > max_frames:
        counts = np.zeros(annotated[-1] + 1, np.int64)
        for t in annotated:
            counts[t] = len(sequence.frames[t])
        window = np.convolve(counts, np.ones(max_frames, np.int64), mode="valid")  # window starting at s
        good = np.flatnonzero(window >= 0.9 * window.max())
        start = int(rng.choice(good))
        frames = [t for t in annotated if start <= t < start + max_frames]
    else:
        frames = annotated
    present = set(frames)
    anchors: dict[int, list[int]] = {}
    for d in gaps:
        cand = [t for t in frames if t + d in present]
        if max_pairs is not None and len(cand) > max_pairs:
            cand = sorted(rng.choice(cand, max_pairs, replace=False).tolist())
        anchors[d] = cand
    used = sorted({t for a in anchors.values() for t in a} | {t + d for d, a in anchors.items() for t in a})
    return used, anchors


def region_of(obj: ObjectAnnotation) -> dict:
    """The region dict prepare_regions takes for an annotation (mask when there is one)."""
    if obj.mask_path is not None:
        from PIL import Image

        with Image.open(obj.mask_path) as m:
            mask = np.asarray(m.convert("L")) > 0
        return {"mask": mask, "label": obj.label}
    return {"bbox": list(obj.bbox), "label": obj.label}


def cut_annotation(
    obj: ObjectAnnotation, features: dict, *, min_keypoints: int, max_keypoints: int, others: list | None = None,
) -> ObjectSet | str:
    """An annotation's key-point set from its frame's key-points, as the server cuts a region
    (``evaluate_matching``'s default ``cut``; a diagnostic may pass another). ``others``: the
    boxes its box shares out overlaps with (``frame_box_neighbours``)."""
    return object_set(features, region_of(obj), min_keypoints=min_keypoints, max_keypoints=max_keypoints, others=others)


def read_rgb(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


class ObjectColours:
    """Annotations' colour descriptors (encoder/colour.py), each its region at its box in its frame's
    RGB image (``load``: path -> (H, W, 3) uint8, default read_rgb), balanced to a gray mean with
    ``grey_world``; the last frame and its gains are kept for its next objects."""

    def __init__(self, grey_world: bool = False, load: Callable[[Path], np.ndarray] = read_rgb):
        self.grey_world, self.load = grey_world, load
        self._path: Path | None = None
        self._rgb: np.ndarray | None = None
        self._gains: np.ndarray | None = None

    def __call__(self, obj: ObjectAnnotation, region: dict, bbox: list[float]) -> np.ndarray:
        path = Path(obj.image_path)
        if path != self._path:
            self._rgb = self.load(path)
            self._gains = grey_world_gains(self._rgb) if self.grey_world else None
            self._path = path
        return colour_descriptor(self._rgb, region_pixels(bbox, region.get("mask"), *self._rgb.shape[:2]), self._gains)


def frame_box_neighbours(objs: list[ObjectAnnotation], height: int, width: int) -> list[list[list[float]]]:
    """For each annotation of one frame the boxes of the frame's other box annotations, as the
    service shares out the overlaps of the boxes posted together (regions.box_neighbours); [] for
    an annotation given by its mask."""
    boxed = [o.mask_path is None and o.bbox is not None for o in objs]
    # A mask annotation takes part as a non-box (its stand-in box is never read).
    specs = prepare_regions([{"bbox": list(o.bbox) if b else [0, 0, 1, 1]} for o, b in zip(objs, boxed)], height, width)
    return box_neighbours(specs, boxed)


OVERLAP_IOU = 0.2  # negative pairs whose boxes overlap more than this are counted apart (see box_iou)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, 4) x (m, 4) boxes [x0, y0, x1, y1] (pixels) -> (n, m) intersection over union.

    Two objects of two frames of one video whose boxes overlap share key-points of the
    overlap (people walking side by side); ``evaluate_matching`` reports how many negative
    pairs do and the AP without them, so that a user sees how much of a method's loss is
    there."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    width = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    height = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = width * height
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def _method_metrics(scores: np.ndarray, labels: np.ndarray, method: Method) -> dict:
    precision, recall, _ = precision_recall_curve(scores, labels)
    out = {
        "ap": average_precision(scores, labels),
        "best_f1": best_f1_threshold(scores, labels).as_dict(),  # oracle: threshold picked on the test pairs
        "curve": downsample_curve(precision, recall),
        "mean_score_positive": float(scores[labels].mean()) if labels.any() else None,
        "mean_score_negative": float(scores[~labels].mean()) if (~labels).any() else None,
    }
    if method.threshold is not None:
        out["at_threshold"] = precision_recall_f1(scores, labels, method.threshold).as_dict()
    return out


def _match_example(example: tuple, dataset: MatchingDataset, sets: list[ObjectSet], identities: np.ndarray,
                   descriptors: dict[str, np.ndarray]) -> dict:
    """The frame pair of a match picture (plots.plot_match_examples): its images, each object's box and
    identity, and every method's (objects of the first frame, objects of the second) similarities."""
    _, si, t, d, a, b = example
    seq = dataset.sequences[si]

    def side(frame: int, rows: list[int]) -> dict:
        # A pooled sequence's frame holds objects of several videos (DAVIS): each object names its image.
        image_of = {str(o.identity): str(o.image_path) for o in seq.frames[frame]}
        objects = [{"bbox": [float(v) for v in sets[i].bbox], "identity": str(identities[i]),
                    "image": image_of[str(identities[i])]} for i in rows]
        return {"frame": int(frame), "image": objects[0]["image"], "objects": objects}

    return {"sequence": seq.name, "gap": int(d), "frames": [side(t, a), side(t + d, b)],
            "scores": {name: (desc[a] @ desc[b].T).round(4).tolist() for name, desc in descriptors.items()}}


def evaluate_matching(
    dataset: MatchingDataset,
    methods: list[Method],
    features: FeatureCache,
    gaps: list[int],
    *,
    max_frames: int | None = None,
    max_pairs: int | None = None,
    seed: int = 0,
    min_keypoints: int = 5,
    max_keypoints: int = 512,
    progress: bool = True,
    cut: Callable[..., ObjectSet | str] = cut_annotation,
    bootstrap: int = 1000,
    object_scales: tuple[float, ...] = (1.0,),
    box_ownership: bool = False,
    object_colour: float = 0.0,
    object_colour_grey_world: bool = False,
) -> dict:
    """Object matching over frame pairs (t, t+d); see the module docstring.

    ``object_colour`` w > 0: every method's rows are fused with each object's colour at weight w, as
    the service's AIRCODE_OBJECT_COLOUR fuses an object's (encoder/colour.py: its region's pixels in
    the frame's RGB image; ``object_colour_grey_world``: after grey-world balancing, as
    AIRCODE_OBJECT_COLOUR_GREY_WORLD).

    ``box_ownership``: the boxes of one frame share out their overlaps as the service's
    (EncoderPipeline.box_ownership; ``cut`` gets ``others``), every method alike.

    ``object_scales`` after the first: each object also gets its region's key-point sets cut from
    the frame's key-points detected on it resized by them (harness.add_scales, as
    EncoderPipeline.object_scale_sets cuts them), and every method describes it by the normalised
    sum over its scales; the objects are those with enough key-points at scale 1.

    ``cut(obj, frame_features, min_keypoints=, max_keypoints=)`` gives an annotation's
    key-point set or why it has none (default ``cut_annotation``). ``bootstrap`` > 0: that many
    paired resamples of the frame pairs give every AP an interval (``stats.paired_bootstrap_ap``,
    seeded with ``seed``; the comparisons are against REFERENCE_METHOD).

    Returns {"gaps": {str(d): {"num_frame_pairs", "num_pairs", "num_positives",
    "methods": {name: {"ap", "at_threshold"?, "best_f1", "curve", ...}}, "bootstrap"?,
    "overlapping_negatives": {"iou", "num_pairs", "ap_without": {name: AP}}}},
    "objects_encoded", "objects_skipped", "skip_reasons", "frames_used", "sampling"}.
    """
    entries: list[tuple[int, int, str]] = []  # (sequence index, frame, identity) per encoded object
    folders: list[str] = []  # the image's folder per encoded object: one video (a DAVIS frame holds 12)
    sets: list[ObjectSet] = []
    index: dict[tuple[int, int], list[int]] = {}  # (sequence, frame) -> rows of entries
    anchors_per_seq: list[dict[int, list[int]]] = []
    skip_reasons: dict[str, int] = {}
    colours: list[np.ndarray] = []  # per encoded object, with object_colour
    colour_of = ObjectColours(object_colour_grey_world)
    check_colour_weight(object_colour)
    frames_used = 0
    skipped = 0
    sampling = []
    for si, seq in enumerate(dataset.sequences):
        frames, anchors = select_frames(seq, gaps, max_frames, max_pairs, seed + si)
        anchors_per_seq.append(anchors)
        frames_used += len(frames)
        sampling.append(
            {
                "sequence": seq.name,
                "annotated_frames": sum(1 for o in seq.frames.values() if o),
                "frames_used": len(frames),
                "first_frame": frames[0] if frames else None,
                "last_frame": frames[-1] if frames else None,
            }
        )
        for t in tqdm(frames, desc=f"{dataset.name}/{seq.name[:20]} key-points", disable=not progress, leave=False):
            rows = []
            near = None
            for k, obj in enumerate(seq.frames[t]):
                feats = features(obj.image_path)
                extra = {}
                if box_ownership:
                    if near is None:
                        near = frame_box_neighbours(seq.frames[t], feats["height"], feats["width"])
                    extra = {"others": near[k]}
                got = cut(obj, feats, min_keypoints=min_keypoints, max_keypoints=max_keypoints, **extra)
                if isinstance(got, str):
                    skipped += 1
                    reason = f"fewer than {min_keypoints} key-points" if got.startswith("only") else got
                    skip_reasons[reason] = skip_reasons.get(reason, 0) + 1
                    continue
                region = region_of(obj) if len(object_scales) > 1 or object_colour else None  # a mask is read once
                if len(object_scales) > 1:
                    add_scales(got, region, lambda s, p=obj.image_path: features(p, s), object_scales,
                               min_keypoints=min_keypoints, max_keypoints=max_keypoints, **extra)
                if object_colour:
                    colours.append(colour_of(obj, region, got.bbox))
                rows.append(len(sets))
                entries.append((si, t, obj.identity))
                folders.append(str(Path(obj.image_path).parent))
                sets.append(got)
            index[(si, t)] = rows

    descriptors = {}
    for method in methods:
        if progress:
            print(f"  {dataset.name}: encoding {len(sets)} objects with {method.name}", flush=True)
        descriptors[method.name] = encode_all(method, sets)
        if object_colour:
            descriptors[method.name] = fuse_colour(descriptors[method.name], np.stack(colours), object_colour)

    identities = np.array([e[2] for e in entries], dtype=object)
    folder_of = np.array(folders, dtype=object)
    result_gaps = {}
    example = None  # the frame pair drawn in the match picture: at the largest gap, the most objects on both sides
    for d in gaps:
        blocks = {m.name: [] for m in methods}
        labels = []
        overlaps = []  # box IoU of each pair of objects of one video; 0 across videos
        block_sequence = []
        block_frame_pair = []  # the frame pair of every object pair (the bootstrap's unit)
        frame_pairs = 0
        for si, anchors in enumerate(anchors_per_seq):
            for t in anchors[d]:
                a, b = index.get((si, t), []), index.get((si, t + d), [])
                if not a or not b:
                    continue
                frame_pairs += 1
                if d == max(gaps) and (example is None or min(len(a), len(b)) > example[0]):
                    example = (min(len(a), len(b)), si, t, d, a, b)
                labels.append((identities[a][:, None] == identities[b][None, :]).reshape(-1))
                same_video = folder_of[a][:, None] == folder_of[b][None, :]
                iou = box_iou([sets[i].bbox for i in a], [sets[j].bbox for j in b])
                overlaps.append(np.where(same_video, iou, 0.0).reshape(-1))
                block_sequence.append(np.full(len(a) * len(b), si))
                block_frame_pair.append(np.full(len(a) * len(b), frame_pairs))
                for m in methods:
                    desc = descriptors[m.name]
                    blocks[m.name].append((desc[a] @ desc[b].T).reshape(-1))
        lab = np.concatenate(labels) if labels else np.zeros(0, bool)
        all_scores = {m.name: np.concatenate(blocks[m.name]) if blocks[m.name] else np.zeros(0) for m in methods}
        per_method = {m.name: _method_metrics(all_scores[m.name], lab, m) for m in methods}
        overlapping = (~lab) & ((np.concatenate(overlaps) if overlaps else np.zeros(0)) > OVERLAP_IOU)
        result_gaps[str(d)] = {
            "num_frame_pairs": frame_pairs,
            "num_pairs": int(lab.size),
            "num_positives": int(lab.sum()),
            "methods": per_method,
            "overlapping_negatives": {
                "iou": OVERLAP_IOU,
                "num_pairs": int(overlapping.sum()),
                "ap_without": {
                    m.name: average_precision(all_scores[m.name][~overlapping], lab[~overlapping])
                    if blocks[m.name] else None
                    for m in methods
                },
            },
        }
        if bootstrap > 0 and lab.any():
            result_gaps[str(d)]["bootstrap"] = paired_bootstrap_ap(
                {m.name: all_scores[m.name] for m in methods}, lab, np.concatenate(block_frame_pair),
                REFERENCE_METHOD, resamples=bootstrap, seed=seed,
            )
        if len(dataset.sequences) > 1:
            # Pooled numbers hide a sequence where a method fails; keep per-sequence AP too.
            seq_of = np.concatenate(block_sequence) if block_sequence else np.zeros(0, int)
            result_gaps[str(d)]["per_sequence"] = {
                seq.name: {
                    "num_pairs": int((seq_of == si).sum()),
                    "num_positives": int(lab[seq_of == si].sum()),
                    "ap": {m.name: average_precision(all_scores[m.name][seq_of == si], lab[seq_of == si]) for m in methods},
                }
                for si, seq in enumerate(dataset.sequences)
            }
    return {
        "kind": "matching",
        **({"example": _match_example(example, dataset, sets, identities, descriptors)} if example else {}),
        **({"object_scales": scales_json(object_scales)} if len(object_scales) > 1 else {}),
        **({"object_colour": float(object_colour), "object_colour_grey_world": bool(object_colour_grey_world)}
           if object_colour else {}),
        "gaps": result_gaps,
        "objects_encoded": len(sets),
        "objects_skipped": skipped,
        "skip_reasons": skip_reasons,
        "frames_used": frames_used,
        "sampling": sampling,
        "notes": list(dataset.notes),
    }


def evaluate_retrieval(
    dataset: RetrievalDataset,
    methods: list[Method],
    features: FeatureCache,
    *,
    ks: tuple[int, ...] = (1, 5),
    min_keypoints: int = 5,
    max_keypoints: int = 512,
    progress: bool = True,
    grid: int = 0,
    grid_box: float = 0.4,
    frame_scales: tuple[float, ...] = (1.0,),
    object_scales: tuple[float, ...] = (1.0,),
    scores_out: dict[str, np.ndarray] | None = None,
    bootstrap: int = 1000,
    seed: int = 0,
    object_features: FeatureCache | None = None,
    object_max_keypoints: int | None = None,
    box_ownership: bool = False,
) -> dict:
    """Whole-frame relocalization recall@k; images with too few key-points never match.

    ``bootstrap`` > 0: that many paired resamples of the queries give every method's mAP a 95 %
    interval, and the reference's mAP minus each other's its interval (``statistics["mAP"]``,
    ``stats.paired_bootstrap_mean``); recall@k gets Wilson intervals and sign tests either way.

    ``scores_out``: filled with each method's (queries, database) score matrix, so that a caller
    can score other labels of the same images (``retrieval_masks``, ``retrieval_metrics``)
    without encoding them again.

    ``frame_scales`` after the first: each whole frame also gets its key-point sets detected on
    the image resized by them (ObjectSet.scales, as EncoderPipeline.frame_scale_sets cuts them),
    and every method describes it by the normalised sum over its scales. ``object_scales``: the
    same for each grid box, a region the service describes at its object scales.

    ``grid`` > 0: regions = the whole frame + grid x grid boxes of ``grid_box`` of the image's
    width and height (centres evenly spaced, boxes inside the image), scored by the service's
    relocalization rule (see the module docstring). The grid boxes, regions, are cut from
    ``object_features`` (the service's key-points of a frame posted with regions; None = ``features``),
    the whole frame from ``features``, and each keeps its ``object_max_keypoints`` strongest (the
    service's cap for regions; None = ``max_keypoints``, the whole frame's); with ``box_ownership`` the
    grid boxes share out their overlaps as the service's boxes posted together do (the whole frame,
    holding them all, keeps every key-point)."""
    paths = list(dict.fromkeys([*dataset.database, *dataset.queries]))
    row = {p: i for i, p in enumerate(paths)}
    sets: list[ObjectSet] = []
    valid: list[int] = []  # the image of each set
    for i, p in enumerate(tqdm(paths, desc=f"{dataset.name} key-points", disable=not progress, leave=False)):
        feats = features(p)
        boxes = grid_boxes(feats["width"], feats["height"], grid, grid_box)
        near = (box_neighbours(prepare_regions(boxes, feats["height"], feats["width"])) if box_ownership
                else [[] for _ in boxes])
        for region, others in zip([None, *boxes], [[], *near]):
            source = features if region is None or object_features is None else object_features
            cap = max_keypoints if region is None or object_max_keypoints is None else object_max_keypoints
            cut = object_set(feats if source is features else source(p), region, min_keypoints=min_keypoints,
                             max_keypoints=cap, others=others)
            if not isinstance(cut, str):
                add_scales(cut, region, lambda s, p=p, source=source: source(p, s),
                           frame_scales if region is None else object_scales,
                           min_keypoints=min_keypoints, max_keypoints=cap, others=others)
                valid.append(i)
                sets.append(cut)
    db_rows = np.array([row[p] for p in dataset.database])
    q_rows = np.array([row[p] for p in dataset.queries])
    positives, exclude = retrieval_masks(dataset)
    out = {"kind": "retrieval", "num_database": len(db_rows), "num_queries": len(q_rows),
           "images_without_descriptor": len(paths) - len(set(valid)), "notes": list(dataset.notes), "methods": {}}
    if len(frame_scales) > 1:
        out["frame_scales"] = scales_json(frame_scales)
    if grid > 0 and len(object_scales) > 1:
        out["object_scales"] = scales_json(object_scales)
    if grid > 0:
        out["grid"] = {"boxes_per_side": int(grid), "box_size": float(grid_box), "regions_encoded": len(sets)}
    for m in methods:
        enc = encode_all(m, sets)
        if grid > 0:
            scores = _region_scores(enc, np.asarray(valid), q_rows, db_rows, exclude)
            out["methods"][m.name] = retrieval_metrics(scores, positives, ks, exclude)
            if scores_out is not None:
                scores_out[m.name] = scores
            continue
        full = np.zeros((len(paths), enc.shape[1] if enc.size else 1), np.float32)
        full[valid] = enc
        # An image without a descriptor scores -2 against everything: below any cosine.
        scores = full[q_rows] @ full[db_rows].T
        missing = np.ones(len(paths), bool)
        missing[valid] = False
        scores[missing[q_rows], :] = -2.0
        scores[:, missing[db_rows]] = -2.0
        out["methods"][m.name] = retrieval_metrics(scores, positives, ks, exclude)
        out["methods"][m.name]["top1"] = top_retrieved(scores, positives, exclude)
        if scores_out is not None:
            scores_out[m.name] = scores
    if grid <= 0:  # the images the relocalization picture (plots.plot_relocalization_examples) shows
        out["images"] = {"queries": [str(p) for p in dataset.queries], "database": [str(p) for p in dataset.database]}
    # Hit counts, Wilson intervals and the paired sign tests against the reference.
    out["statistics"] = retrieval_statistics(out["methods"], ks, REFERENCE_METHOD)
    if bootstrap > 0 and REFERENCE_METHOD in out["methods"] and len(out["methods"]) > 1:
        out["statistics"]["mAP"] = paired_bootstrap_mean({name: r["aps"] for name, r in out["methods"].items()},
                                                         REFERENCE_METHOD, resamples=bootstrap, seed=seed)
    return out


def top_retrieved(scores: np.ndarray, positives: np.ndarray, exclude: np.ndarray | None) -> list[dict]:
    """Per query its first-ranked database image: {"index", "score", "correct"} (ties by the lower
    index; an excluded image is never first; None for a query with nothing to rank)."""
    ranked = np.asarray(scores, np.float64).copy()
    if exclude is not None:
        ranked[exclude] = -np.inf
    out = []
    for q, row in enumerate(ranked):
        j = int(np.argmax(row)) if row.size else -1
        out.append(None if j < 0 or not np.isfinite(row[j]) else
                   {"index": j, "score": round(float(row[j]), 4), "correct": bool(positives[q, j])})
    return out


def retrieval_masks(dataset: RetrievalDataset) -> tuple[np.ndarray, np.ndarray | None]:
    """(queries, database) bool masks of ``dataset``: its positives, and the entries never ranked
    (the query itself in leave-one-out, and ``ignore``; None when there are none)."""
    shape = (len(dataset.queries), len(dataset.database))
    positives = np.zeros(shape, bool)
    for qi, pos in enumerate(dataset.positives):
        positives[qi, sorted(pos)] = True
    exclude = np.eye(*shape, dtype=bool) if dataset.exclude_self else None
    if dataset.ignore is not None:
        exclude = np.zeros(shape, bool) if exclude is None else exclude
        for qi, skip in enumerate(dataset.ignore):
            exclude[qi, sorted(skip)] = True
    return positives, exclude


def retrieval_metrics(scores: np.ndarray, positives: np.ndarray, ks: tuple[int, ...], exclude: np.ndarray | None) -> dict:
    """recall@k with the first-positive ranks, and the mean average precision over the queries
    (``aps``: each counted query's AP, in query order, the unit of the mAP bootstrap)."""
    res = recall_at_k(scores, positives, ks, exclude)
    m = mean_average_precision(scores, positives, exclude)
    res["mAP"], res["aps"] = m["mAP"], [float(v) for v in m["aps"]]
    return res


def grid_boxes(width: int, height: int, grid: int, size: float) -> list[dict]:
    """grid x grid bbox regions, each ``size`` of the image's width and height, centres evenly
    spaced so the outer boxes touch the borders (row by row); [] for grid 0."""
    if grid <= 0:
        return []
    if not 0.0 < size <= 1.0:
        raise ValueError(f"grid box size must lie in (0, 1], got {size}")
    centres = np.linspace(size / 2, 1 - size / 2, grid) if grid > 1 else np.array([0.5])
    return [
        {"bbox": [(cx - size / 2) * width, (cy - size / 2) * height, (cx + size / 2) * width, (cy + size / 2) * height]}
        for cy in centres
        for cx in centres
    ]


def _region_scores(enc: np.ndarray, image_of: np.ndarray, q_rows: np.ndarray, db_rows: np.ndarray,
                   exclude: np.ndarray | None) -> np.ndarray:
    """(Q, DB) image scores from region descriptors by the service's relocalization rule with
    no threshold. A database image that is no candidate (no region, or excluded) gets a score
    below any sum of similarities, so it never ranks above a real one."""
    scores = np.full((len(q_rows), len(db_rows)), -2.0 * (1 + len(enc)))
    db_of_image = {int(img): j for j, img in enumerate(db_rows)}
    stored = np.array([db_of_image.get(int(img), -1) for img in image_of])
    stored_rows = np.flatnonzero(stored >= 0)
    for qi, img in enumerate(q_rows):
        query = np.flatnonzero(image_of == img)
        if not query.size or not stored_rows.size:
            continue
        block = enc[query] @ enc[stored_rows].T
        skip = None if exclude is None else exclude[qi][stored[stored_rows]]  # (M,): per stored region
        for cand in relocalize_dense(block, stored[stored_rows], None, len(db_rows), exclude=skip):
            scores[qi, cand.frame_id] = cand.score
    return scores
