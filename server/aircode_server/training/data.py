"""Training data: instance-segmentation readers (COCO JSON, YOLO-seg) and object masks.

Every reader returns ``list[ImageRecord]``; an ``ImageRecord`` holds the image path, its
size and its ``ObjectAnnotation`` list (polygons in absolute pixels). Masks are rasterised
on demand with ``object_mask`` so that a 128-image set costs no memory up front.

Accepted ``--data`` forms (``load_dataset``):
  * a COCO-style root with ``coco_json/instances_<split>.json`` or
    ``annotations/instances_<split>.json`` and images in ``images/<split>/`` or ``<split>/``
    (coco128, coco_tiny, full COCO);
  * a COCO JSON file directly;
  * a YOLO-seg label folder (``.../labels/<split>/<id>.txt``, lines ``class x1 y1 x2 y2 ...``
    normalised to [0, 1]) whose images live in the matching ``images/<split>/`` folder,
    or a root holding ``instance_segmentation/labels/<split>/`` or ``labels/<split>/``.
A ``PATH::SPLIT`` suffix picks a split explicitly (e.g. ``coco128::val2017``).

``mirror_records`` adds left-right mirrored copies (``ImageRecord.mirrored``: the pixels are
flipped when read, ``read_record_gray``, and the polygons and RLE masks are flipped with them).
SIFT is not mirror-invariant, so a mirrored image is a new key-point set of the same objects:
more training images where there are few.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


class DatasetError(ValueError):
    """A --data path cannot be read as any supported dataset layout."""


@dataclass
class ObjectAnnotation:
    """One instance: polygons in absolute pixels ([(k,2) float32, ...]) or an uncompressed RLE."""

    polygons: list[np.ndarray]
    category_id: int
    iscrowd: bool = False
    area: float | None = None  # as annotated (COCO); None -> computed from the mask
    rle: dict | None = None  # COCO uncompressed RLE {"size": [h, w], "counts": [...]} (crowd)
    annotation_id: int | None = None


@dataclass
class ImageRecord:
    """One image of a dataset with its instances."""

    path: Path
    width: int
    height: int
    objects: list[ObjectAnnotation] = field(default_factory=list)
    image_id: str = ""
    # The image flipped left to right (mirror_record): read_record_gray flips its pixels, its
    # objects are already flipped. It is its own image for caches and seeds (key).
    mirrored: bool = False

    @property
    def key(self) -> str:
        """Stable identity used for caches and seeds (absolute path; ``#mirrored`` for a mirrored copy)."""
        return str(self.path.resolve()) + ("#mirrored" if self.mirrored else "")


# ----------------------------------------------------------------------------- masks


def decode_uncompressed_rle(rle: dict) -> np.ndarray:
    """COCO uncompressed RLE (column-major run lengths, starting with zeros) -> (H, W) bool."""
    height, width = (int(v) for v in rle["size"])
    counts = rle["counts"]
    if isinstance(counts, str):
        raise DatasetError("compressed (string) RLE is not supported; only uncompressed count lists")
    flat = np.zeros(height * width, dtype=bool)
    position = 0
    value = False
    for run in counts:
        run = int(run)
        if value:
            flat[position : position + run] = True
        position += run
        value = not value
    if position != height * width:
        raise DatasetError(f"RLE covers {position} pixels, expected {height * width} ({height}x{width})")
    return flat.reshape(width, height).T


def object_mask(obj: ObjectAnnotation, height: int, width: int) -> np.ndarray:
    """Rasterise one instance to an (H, W) bool mask."""
    if obj.rle is not None:
        mask = decode_uncompressed_rle(obj.rle)
        if mask.shape != (height, width):
            raise DatasetError(f"RLE mask has shape {mask.shape}, expected {(height, width)}")
        return mask
    canvas = np.zeros((height, width), dtype=np.uint8)
    polygons = [np.round(p).astype(np.int32).reshape(-1, 1, 2) for p in obj.polygons if len(p) >= 3]
    if polygons:
        # Several polygons of one COCO instance are parts of one object (occlusion splits it).
        cv2.fillPoly(canvas, polygons, 1)
    return canvas.astype(bool)


def encode_uncompressed_rle(mask: np.ndarray) -> dict:
    """(H, W) bool mask -> COCO uncompressed RLE (the inverse of decode_uncompressed_rle)."""
    height, width = mask.shape
    flat = np.asarray(mask, dtype=bool).T.reshape(-1)  # column-major
    changes = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], changes, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        counts = [0, *counts]  # the runs start with zeros
    return {"size": [int(height), int(width)], "counts": [int(c) for c in counts]}


def mirror_record(record: ImageRecord) -> ImageRecord:
    """The left-right mirror image of an (unmirrored) record: x -> width - 1 - x for every
    polygon point (object_mask fills pixel i around x = i, as OpenCV's key-points place it, so
    the mirrored polygon rasterises to the flipped mask), RLE masks flipped column for column."""
    if record.mirrored:
        raise ValueError(f"{record.path} is already a mirrored copy")
    last_column = float(record.width - 1)
    objects = []
    for obj in record.objects:
        polygons = [np.stack([last_column - p[:, 0], p[:, 1]], axis=1).astype(np.float32) for p in obj.polygons]
        rle = None
        if obj.rle is not None:
            rle = encode_uncompressed_rle(decode_uncompressed_rle(obj.rle)[:, ::-1])
        objects.append(replace(obj, polygons=polygons, rle=rle))
    return replace(record, objects=objects, mirrored=True)


def mirror_records(records: list[ImageRecord]) -> list[ImageRecord]:
    """The records followed by a mirrored copy of each that has none among them (the training
    images; never validation's)."""
    have = {r.key for r in records}
    copies = [mirror_record(r) for r in records if not r.mirrored]
    return [*records, *(c for c in copies if c.key not in have)]


def polygon_bbox(obj: ObjectAnnotation) -> np.ndarray:
    """[x0, y0, x1, y1] of all polygons (float32)."""
    points = np.concatenate([p.reshape(-1, 2) for p in obj.polygons], axis=0)
    return np.array([*points.min(axis=0), *points.max(axis=0)], dtype=np.float32)


# ----------------------------------------------------------------------------- COCO JSON


def _coco_polygons(segmentation) -> list[np.ndarray]:
    polygons = []
    for flat in segmentation:
        points = np.asarray(flat, dtype=np.float32).reshape(-1, 2)
        if len(points) >= 3:
            polygons.append(points)
    return polygons


def read_coco_json(json_path: str | Path, image_dir: str | Path | None = None) -> list[ImageRecord]:
    """Parse a COCO instances JSON; images are looked up in image_dir (default: guessed).

    Images whose file is missing are skipped (a subset like coco128 ships only some of them).
    """
    json_path = Path(json_path)
    with json_path.open() as handle:
        data = json.load(handle)
    for key in ("images", "annotations"):
        if key not in data:
            raise DatasetError(f"{json_path} is not a COCO instances file: no '{key}' key")
    image_dir = Path(image_dir) if image_dir is not None else _guess_coco_image_dir(json_path)
    by_image: dict[int, list[ObjectAnnotation]] = {}
    for ann in data["annotations"]:
        segmentation = ann.get("segmentation")
        polygons: list[np.ndarray] = []
        rle = None
        if isinstance(segmentation, list):
            polygons = _coco_polygons(segmentation)
        elif isinstance(segmentation, dict) and isinstance(segmentation.get("counts"), list):
            rle = segmentation
        if not polygons and rle is None:
            continue  # compressed RLE or empty: no usable mask for training
        by_image.setdefault(int(ann["image_id"]), []).append(
            ObjectAnnotation(
                polygons=polygons,
                category_id=int(ann.get("category_id", 0)),
                iscrowd=bool(ann.get("iscrowd", 0)),
                area=float(ann["area"]) if "area" in ann else None,
                rle=rle,
                annotation_id=int(ann["id"]) if "id" in ann else None,
            )
        )
    records = []
    for image in data["images"]:
        path = image_dir / image["file_name"]
        if not path.is_file():
            continue
        records.append(
            ImageRecord(
                path=path,
                width=int(image["width"]),
                height=int(image["height"]),
                objects=by_image.get(int(image["id"]), []),
                image_id=str(image["id"]),
            )
        )
    if not records:
        raise DatasetError(f"{json_path}: none of its {len(data['images'])} images exist in {image_dir}")
    return records


def _split_from_json_name(json_path: Path) -> str:
    stem = json_path.stem
    return stem.split("instances_", 1)[1] if stem.startswith("instances_") else stem


def _guess_coco_image_dir(json_path: Path) -> Path:
    split = _split_from_json_name(json_path)
    root = json_path.parent.parent
    for candidate in (root / "images" / split, root / split, json_path.parent / split, root / "images"):
        if candidate.is_dir():
            return candidate
    raise DatasetError(f"cannot find the image folder for {json_path}; tried images/{split}/ and {split}/ under {root}")


# ----------------------------------------------------------------------------- YOLO-seg


def parse_yolo_seg_line(line: str, width: int, height: int) -> ObjectAnnotation | None:
    """``class x1 y1 x2 y2 ...`` (normalised) -> ObjectAnnotation in pixels, None if unusable.

    Converters that merge a multi-part COCO polygon into one line return to each part's
    first vertex before jumping to the next part; such closed loops are split back into
    separate polygons so that the connecting jumps do not paint slivers.
    """
    values = line.split()
    if len(values) < 7:
        return None
    coords = np.asarray([float(v) for v in values[1:]], dtype=np.float32)
    if len(coords) % 2:
        raise DatasetError(f"YOLO-seg line has an odd number of coordinates: {line[:60]!r}")
    points = coords.reshape(-1, 2) * np.array([width, height], dtype=np.float32)
    polygons: list[np.ndarray] = []
    start = 0
    for i in range(1, len(points)):
        if i - start >= 3 and np.allclose(points[i], points[start], atol=1e-3):
            polygons.append(points[start : i + 1])
            start = i + 1
    if len(points) - start >= 3:
        polygons.append(points[start:])
    if not polygons:
        return None
    return ObjectAnnotation(polygons=polygons, category_id=int(float(values[0])))


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image  # header read only; cv2 would decode the whole image

    with Image.open(path) as image:
        return image.size


def _yolo_image_dir(label_dir: Path) -> Path:
    """labels/<split> -> the nearest ancestor's images/<split> (ultralytics convention)."""
    split = label_dir.name
    for ancestor in label_dir.parents:
        candidate = ancestor / "images" / split
        if candidate.is_dir():
            return candidate
    raise DatasetError(f"cannot find images/{split}/ above the YOLO-seg label folder {label_dir}")


def read_yolo_seg(label_dir: str | Path, image_dir: str | Path | None = None) -> list[ImageRecord]:
    """Parse a YOLO-seg label folder; images with a label file only (others have no labels)."""
    label_dir = Path(label_dir)
    image_dir = Path(image_dir) if image_dir is not None else _yolo_image_dir(label_dir)
    records = []
    for label_path in sorted(label_dir.glob("*.txt")):
        image_path = next(
            (image_dir / (label_path.stem + s) for s in IMAGE_SUFFIXES if (image_dir / (label_path.stem + s)).is_file()),
            None,
        )
        if image_path is None:
            continue
        width, height = _image_size(image_path)
        objects = []
        for line in label_path.read_text().splitlines():
            obj = parse_yolo_seg_line(line, width, height)
            if obj is not None:
                objects.append(obj)
        records.append(ImageRecord(path=image_path, width=width, height=height, objects=objects, image_id=label_path.stem))
    if not records:
        raise DatasetError(f"{label_dir}: no label file matches an image in {image_dir}")
    return records


# ----------------------------------------------------------------------------- discovery


def _split_matches(name: str, split: str) -> bool:
    return name == split or name.startswith(split)


def load_dataset(spec: str | Path, split: str = "train") -> list[ImageRecord]:
    """Read a dataset from a --data value (see the module docstring); split e.g. "train" / "val".

    ``PATH::SPLIT`` overrides split; a split matches a folder or file name by prefix
    ("val" matches "val2017").
    """
    text = str(spec)
    if "::" in text:
        text, split = text.rsplit("::", 1)
    path = Path(text)
    if not path.exists():
        raise DatasetError(f"dataset path {path} does not exist")
    if path.is_file():
        if path.suffix == ".json":
            return read_coco_json(path)
        raise DatasetError(f"{path}: a dataset file must be a COCO .json")
    if any(path.glob("*.txt")):
        return read_yolo_seg(path)
    for json_dir in (path / "coco_json", path / "annotations", path):
        if json_dir.is_dir():
            matches = sorted(
                p for p in json_dir.glob("instances_*.json") if _split_matches(_split_from_json_name(p), split)
            )
            if matches:
                return read_coco_json(matches[0])
    for labels_root in (path / "instance_segmentation" / "labels", path / "labels"):
        if labels_root.is_dir():
            matches = sorted(p for p in labels_root.iterdir() if p.is_dir() and _split_matches(p.name, split))
            if matches:
                return read_yolo_seg(matches[0])
    raise DatasetError(
        f"{path}: found no COCO instances_{split}*.json (in coco_json/, annotations/) and no YOLO-seg "
        f"labels/{split}*/ folder (in instance_segmentation/ or the root)"
    )


def load_datasets(specs: list[str], split: str = "train") -> list[ImageRecord]:
    """Concatenate several --data values."""
    records: list[ImageRecord] = []
    for spec in specs:
        records.extend(load_dataset(spec, split=split))
    return records


def read_gray(path: str | Path) -> np.ndarray:
    """Read an image as gray uint8."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise DatasetError(f"cannot read image {path}")
    return image


def read_record_gray(record: ImageRecord) -> np.ndarray:
    """A record's image as gray uint8, flipped left to right for a mirrored copy."""
    image = read_gray(record.path)
    return np.ascontiguousarray(image[:, ::-1]) if record.mirrored else image
