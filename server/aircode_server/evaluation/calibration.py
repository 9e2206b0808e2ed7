"""Choose operating thresholds on validation data, never on an evaluation set.

Validation pairs follow the training recipe's positives: each validation image (COCO
val2017 with instance masks) and a randomly warped view of it (homography + photometric
noise, seeded per image). A positive is the same object in both views; negatives are
the other objects of the same image pair, which mirrors the frame-pair protocol of the
evaluation (objects of frame t against objects of frame t+d). The threshold maximises
F1 of ``cosine > threshold`` over all these pairs.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .datasets import DatasetError, list_images
from .harness import FeatureCache, Method, ObjectSet, add_scales, encode_all, load_gray, object_set
from .metrics import average_precision, best_f1_threshold

warp_default_conf = {
    "rotation_deg": 25.0,  # max in-plane rotation either way
    "scale": (0.75, 1.25),  # zoom range about the image centre
    "translation": 0.08,  # max shift, fraction of the image size
    "perspective": 0.06,  # max extra corner jitter, fraction of the image size
    "contrast": (0.8, 1.2),  # gain range
    "brightness": 20.0,  # max offset in grey levels
    "noise_sigma": 4.0,  # max Gaussian noise sigma in grey levels
}


@dataclass
class ValidationImage:
    path: Path
    polygons: list[list[np.ndarray]]  # per object: its polygons, each (n, 2) float pixels


@dataclass
class ValidationSet:
    """Objects of every image (view A) and of its warped view (view B), row-aligned.

    ``groups[i]`` is the image that object pair i comes from; negatives pair objects of
    the same group only.
    """

    view_a: list[ObjectSet] = field(default_factory=list)
    view_b: list[ObjectSet] = field(default_factory=list)
    groups: list[int] = field(default_factory=list)
    source: str = ""
    num_images: int = 0


def _read_yolo_seg(label_file: Path, width: int, height: int) -> list[list[np.ndarray]]:
    objects = []
    for line in label_file.read_text().splitlines():
        vals = line.split()
        if len(vals) < 7:  # class + at least 3 vertices
            continue
        pts = np.asarray([float(v) for v in vals[1:]], np.float64)
        if pts.size % 2:
            continue
        objects.append([pts.reshape(-1, 2) * [width, height]])
    return objects


def _coco_images(json_path: Path, image_dir: Path) -> list[ValidationImage]:
    data = json.loads(json_path.read_text())
    polys: dict[int, list[list[np.ndarray]]] = {}
    for ann in data.get("annotations", []):
        seg = ann.get("segmentation")
        if ann.get("iscrowd") or not isinstance(seg, list):
            continue  # crowd RLE regions are many objects at once, not one identity
        parts = [np.asarray(p, np.float64).reshape(-1, 2) for p in seg if len(p) >= 6]
        if parts:
            polys.setdefault(ann["image_id"], []).append(parts)
    out = []
    for img in sorted(data.get("images", []), key=lambda r: r["file_name"]):
        path = image_dir / img["file_name"]
        if path.is_file() and polys.get(img["id"]):
            out.append(ValidationImage(path, polys[img["id"]]))
    return out


def load_validation_images(path: Path) -> list[ValidationImage]:
    """COCO-style validation images with instance polygons, from one of these layouts:

    * coco128 root or ``coco128/images/val2017`` (YOLO-seg labels in
      ``instance_segmentation/labels/val2017``),
    * coco_tiny root or ``coco_tiny/val2017`` (``annotations/instances_val2017.json``),
    * an ``instances_*.json`` file (images in ``../<split>/`` next to ``annotations/``).
    """
    path = Path(path)
    if path.is_file() and path.suffix == ".json":
        split = path.stem.replace("instances_", "")
        return _coco_images(path, path.parent.parent / split)
    if not path.is_dir():
        raise DatasetError(f"validation path {path} does not exist")
    if (path / "annotations" / "instances_val2017.json").is_file():
        return _coco_images(path / "annotations" / "instances_val2017.json", path / "val2017")
    if (path / "images" / "val2017").is_dir():
        path = path / "images" / "val2017"
    ann = path.parent / "annotations" / f"instances_{path.name}.json"
    if ann.is_file():
        return _coco_images(ann, path)
    labels = path.parent.parent / "instance_segmentation" / "labels" / path.name
    if labels.is_dir():
        out = []
        for img in list_images(path):
            lf = labels / f"{img.stem}.txt"
            if lf.is_file():
                from PIL import Image

                with Image.open(img) as im:
                    w, h = im.size
                objs = _read_yolo_seg(lf, w, h)
                if objs:
                    out.append(ValidationImage(img, objs))
        return out
    raise DatasetError(
        f"cannot find instance annotations for {path} (expected COCO instances_*.json or YOLO-seg labels)"
    )


def random_homography(width: int, height: int, rng: np.random.Generator, conf: dict) -> np.ndarray:
    """A 3x3 homography: similarity about the centre, shift, then corner jitter."""
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], np.float64)
    centre = np.array([width / 2, height / 2])
    angle = np.deg2rad(rng.uniform(-conf["rotation_deg"], conf["rotation_deg"]))
    scale = rng.uniform(*conf["scale"])
    rot = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    shift = rng.uniform(-conf["translation"], conf["translation"], 2) * [width, height]
    dst = (corners - centre) @ rot.T + centre + shift
    dst += rng.uniform(-conf["perspective"], conf["perspective"], (4, 2)) * [width, height]
    return cv2.getPerspectiveTransform(corners.astype(np.float32), dst.astype(np.float32))


def warp_view(gray: np.ndarray, rng: np.random.Generator, conf: dict) -> tuple[np.ndarray, np.ndarray]:
    """(warped + photometrically perturbed gray image, homography original -> warped)."""
    h, w = gray.shape
    H = random_homography(w, h, rng, conf)
    warped = cv2.warpPerspective(gray, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    img = warped.astype(np.float32) * rng.uniform(*conf["contrast"]) + rng.uniform(-conf["brightness"], conf["brightness"])
    img += rng.normal(0.0, rng.uniform(0.0, conf["noise_sigma"]), img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), H


def _polygon_mask(polys: list[np.ndarray], width: int, height: int) -> np.ndarray:
    canvas = np.zeros((height, width), np.uint8)
    cv2.fillPoly(canvas, [np.round(p).astype(np.int32) for p in polys], 1)
    return canvas.astype(bool)


def build_validation_set(
    path: Path,
    features: FeatureCache,
    *,
    max_images: int = 40,
    max_objects: int = 300,
    min_area: float = 32 * 32,
    seed: int = 0,
    min_keypoints: int = 5,
    max_keypoints: int = 512,
    progress: bool = True,
    object_scales: tuple[float, ...] = (1.0,),
    **warp_conf,
) -> ValidationSet:
    """Original/warped object pairs from validation images (see the module docstring).

    Objects smaller than ``min_area`` pixels, or with too few key-points in either view,
    are left out; images are taken in file order until ``max_images`` or
    ``max_objects`` is reached. ``object_scales`` after the first: both views of each object
    also get their sets at those image scales (harness.add_scales), as the evaluation's objects.
    """
    conf = {**warp_default_conf, **warp_conf}
    images = load_validation_images(path)
    if not images:
        raise DatasetError(f"no validation images with instances at {path}")
    out = ValidationSet(source=str(path))
    for gi, item in enumerate(tqdm(images[:max_images], desc="validation views", disable=not progress, leave=False)):
        if len(out.view_a) >= max_objects:
            break
        rng = np.random.default_rng([seed, gi])
        gray = load_gray(item.path)
        h, w = gray.shape
        warped, H = warp_view(gray, rng, conf)
        feats_a = features(item.path)
        warped_key = f"warped:{item.path}:{seed}:{gi}:{sorted(conf.items())}"
        feats_b = features.extract(warped, warped_key)
        out.num_images += 1
        for polys in item.polygons:
            mask = _polygon_mask(polys, w, h)
            if mask.sum() < min_area:
                continue
            mask_b = cv2.warpPerspective(mask.astype(np.uint8), H, (w, h), flags=cv2.INTER_NEAREST) > 0
            a = object_set(feats_a, {"mask": mask}, min_keypoints=min_keypoints, max_keypoints=max_keypoints)
            b = object_set(feats_b, {"mask": mask_b}, min_keypoints=min_keypoints, max_keypoints=max_keypoints)
            if isinstance(a, str) or isinstance(b, str):
                continue
            if len(object_scales) > 1:
                cuts = {"min_keypoints": min_keypoints, "max_keypoints": max_keypoints}
                add_scales(a, {"mask": mask}, lambda s, p=item.path: features(p, s), object_scales, **cuts)
                add_scales(b, {"mask": mask_b}, lambda s, g=warped, k=warped_key: features.extract(g, k, s), object_scales, **cuts)
            out.view_a.append(a)
            out.view_b.append(b)
            out.groups.append(gi)
    if not out.view_a:
        raise DatasetError(f"no validation object at {path} has enough key-points in both views")
    return out


def validation_scores(method: Method, val: ValidationSet) -> tuple[np.ndarray, np.ndarray]:
    """(scores, labels) of all object pairs within each image pair."""
    da, db = encode_all(method, val.view_a), encode_all(method, val.view_b)
    groups = np.asarray(val.groups)
    scores, labels = [], []
    for g in np.unique(groups):
        rows = np.flatnonzero(groups == g)
        s = da[rows] @ db[rows].T
        scores.append(s.reshape(-1))
        labels.append(np.eye(rows.size, dtype=bool).reshape(-1))
    return np.concatenate(scores), np.concatenate(labels)


def calibrate_threshold(method: Method | object, val_data: ValidationSet) -> dict:
    """F1-maximising threshold of ``cosine > threshold`` on validation pairs.

    ``method`` is a harness Method or an EncoderPipeline (anything with ``encode_sets``).
    Returns {"threshold", "f1", "precision", "recall", "ap", "num_pairs", "num_positives"}.
    """
    if not isinstance(method, Method):
        from .harness import aircode_encoder

        method = Method(getattr(method, "weights_id", "aircode"), aircode_encoder(method))
    scores, labels = validation_scores(method, val_data)
    best = best_f1_threshold(scores, labels)
    return {
        "threshold": best.threshold,
        "f1": best.f1,
        "precision": best.precision,
        "recall": best.recall,
        "ap": average_precision(scores, labels),
        "num_pairs": int(labels.size),
        "num_positives": int(labels.sum()),
        "source": val_data.source,
    }
