"""Readers for the evaluation datasets, in their source folder layouts.

Two kinds of dataset come out of here:

* ``MatchingDataset``: sequences of frames whose objects carry a track identity. Object
  matching pairs frame t with frame t+d of the same sequence; two objects are a positive
  pair when their identities are equal. Single-object datasets (DAVIS, OTB) are pooled by
  ``pool_single_object_sequences`` into one virtual sequence whose frame t holds frame t
  of every sequence, so that objects of other sequences are the negatives.
* ``RetrievalDataset``: database images, query images and, per query, the set of
  database images that show the same place (relocalization recall@k).

All boxes are ``(x0, y0, x1, y1)`` pixels clipped to the image; frame indices are 0-based.
"""

from __future__ import annotations

import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".pgm", ".ppm")  # PGM / PPM: camera and robotics sequences (e.g. ViSP's)

# A clipped box thinner than this (pixels) cannot hold the 5 key-points an object needs.
MIN_BOX_SIDE = 2.0


class DatasetError(ValueError):
    """A dataset folder or annotation file is missing or malformed."""


@dataclass(frozen=True)
class ObjectAnnotation:
    """One annotated object in one image."""

    image_path: Path
    identity: str  # positives share it; "<sequence>/<track id>" so sequences never collide
    bbox: tuple[float, float, float, float] | None  # None = take the mask's bounding box
    mask_path: Path | None = None  # binary mask image, non-zero = object (DAVIS)
    label: str | None = None


@dataclass
class MatchingSequence:
    name: str
    num_frames: int
    frames: dict[int, list[ObjectAnnotation]]  # 0-based frame index -> objects in it

    @property
    def identities(self) -> set[str]:
        return {o.identity for objs in self.frames.values() for o in objs}


@dataclass
class MatchingDataset:
    name: str
    sequences: list[MatchingSequence]
    notes: list[str] = field(default_factory=list)

    @property
    def num_objects(self) -> int:
        return sum(len(objs) for s in self.sequences for objs in s.frames.values())


@dataclass
class RetrievalDataset:
    name: str
    database: list[Path]
    queries: list[Path]
    positives: list[set[int]]  # per query: indices into database showing the same place
    exclude_self: bool = False  # leave-one-out: query i is database image i and never ranked
    notes: list[str] = field(default_factory=list)
    # per query: database indices never ranked, neither positive nor negative (None: none)
    ignore: list[set[int]] | None = None


# ---------------------------------------------------------------- helpers


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the image header, without decoding the pixels."""
    with Image.open(path) as img:
        return img.size


def list_images(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def clip_box(x0: float, y0: float, x1: float, y1: float, width: int, height: int) -> tuple[float, float, float, float] | None:
    """Clip to the image; None when what is left is thinner than MIN_BOX_SIDE."""
    cx0, cy0 = max(0.0, x0), max(0.0, y0)
    cx1, cy1 = min(float(width), x1), min(float(height), y1)
    if cx1 - cx0 < MIN_BOX_SIDE or cy1 - cy0 < MIN_BOX_SIDE:
        return None
    return (cx0, cy0, cx1, cy1)


def _split_numbers(line: str) -> list[str]:
    return [t for t in re.split(r"[,\s]+", line.strip()) if t]


# ---------------------------------------------------------------- MOT


def read_mot_gt(path: Path, width: int, height: int) -> dict[int, list[tuple[int, tuple[float, float, float, float]]]]:
    """Read a MOTChallenge ``gt.txt``: ``frame(1-based),track_id,left,top,w,h,flag,...``.

    Kept: rows with w > 0 and h > 0 whose box, clipped to the image, is at least
    MIN_BOX_SIDE wide and high, and whose 7th column is not 0 (MOT16+ marks rows to
    ignore with 0; MOT15 writes -1 there). Returns 0-based frame -> [(track_id, box)].
    """
    out: dict[int, list[tuple[int, tuple[float, float, float, float]]]] = defaultdict(list)
    text = Path(path).read_text()
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        cols = _split_numbers(line)
        if len(cols) < 6:
            raise DatasetError(f"{path}:{lineno}: expected at least 6 columns frame,id,left,top,w,h, got {len(cols)}")
        try:
            frame, track = int(float(cols[0])), int(float(cols[1]))
            left, top, w, h = (float(c) for c in cols[2:6])
            flag = float(cols[6]) if len(cols) > 6 else -1.0
        except ValueError as exc:
            raise DatasetError(f"{path}:{lineno}: not a number in {line!r}") from exc
        if flag == 0 or w <= 0 or h <= 0 or frame < 1:
            continue
        box = clip_box(left, top, left + w, top + h, width, height)
        if box is not None:
            out[frame - 1].append((track, box))
    return dict(out)


def load_mot_sequence(seq_dir: Path) -> MatchingSequence:
    """A MOT sequence folder: ``gt/gt.txt`` and ``img1/`` (or ``img/``); frame n = n-th image."""
    seq_dir = Path(seq_dir)
    gt = seq_dir / "gt" / "gt.txt"
    if not gt.is_file():
        raise DatasetError(f"{seq_dir} has no gt/gt.txt")
    image_dir = next((seq_dir / d for d in ("img1", "img") if (seq_dir / d).is_dir()), None)
    if image_dir is None:
        raise DatasetError(f"{seq_dir} has neither img1/ nor img/")
    images = list_images(image_dir)
    if not images:
        raise DatasetError(f"{image_dir} holds no images")
    width, height = image_size(images[0])
    rows = read_mot_gt(gt, width, height)
    frames = {
        t: [ObjectAnnotation(images[t], f"{seq_dir.name}/{track}", box, label="pedestrian") for track, box in objs]
        for t, objs in rows.items()
        if t < len(images)
    }
    return MatchingSequence(seq_dir.name, len(images), frames)


def _find_dirs_with(root: Path, relative: str, max_depth: int = 3) -> list[Path]:
    """Folders at most max_depth levels below root (root included) that contain `relative`."""
    found, level = [], [root]
    for _ in range(max_depth + 1):
        nxt = []
        for d in level:
            if (d / relative).exists():
                found.append(d)
            else:
                nxt.extend(sorted(p for p in d.iterdir() if p.is_dir()))
        level = nxt
    return sorted(found)


def load_mot(root: Path, name: str = "mot") -> MatchingDataset:
    """Every MOT sequence (folder with gt/gt.txt) at or below root."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"MOT root {root} is not a folder")
    seq_dirs = _find_dirs_with(root, "gt/gt.txt")
    if not seq_dirs:
        raise DatasetError(f"no MOT sequence (gt/gt.txt) found under {root}")
    return MatchingDataset(name, [load_mot_sequence(d) for d in seq_dirs])


# ---------------------------------------------------------------- OTB


def read_otb_rect(path: Path) -> np.ndarray:
    """OTB ``groundtruth_rect.txt``: one ``x,y,w,h`` per frame, comma or whitespace separated.

    Returns (N, 4) float64; a row that cannot be read becomes NaN (the frame has no box)
    so that row i stays frame i.
    """
    rows = []
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        cols = _split_numbers(line)
        try:
            vals = [float(c) for c in cols[:4]]
        except ValueError:
            vals = []
        rows.append(vals if len(vals) == 4 else [np.nan] * 4)
    if not rows:
        raise DatasetError(f"{path} holds no boxes")
    return np.asarray(rows, dtype=np.float64)


def load_otb_sequence(seq_dir: Path) -> MatchingSequence:
    """An OTB sequence: ``groundtruth_rect.txt`` and ``img/0001.jpg``..; row i = i-th image."""
    seq_dir = Path(seq_dir)
    rects = read_otb_rect(seq_dir / "groundtruth_rect.txt")
    image_dir = seq_dir / "img"
    if not image_dir.is_dir():
        raise DatasetError(f"{seq_dir} has no img/ folder")
    images = list_images(image_dir)
    if not images:
        raise DatasetError(f"{image_dir} holds no images")
    width, height = image_size(images[0])
    frames: dict[int, list[ObjectAnnotation]] = {}
    for t in range(min(len(images), len(rects))):
        x, y, w, h = rects[t]
        if not np.all(np.isfinite(rects[t])) or w <= 0 or h <= 0:
            continue  # OTB/VOT mark an absent target with zeros or NaN
        box = clip_box(x, y, x + w, y + h, width, height)
        if box is not None:
            frames[t] = [ObjectAnnotation(images[t], f"{seq_dir.name}/0", box)]
    return MatchingSequence(seq_dir.name, len(images), frames)


def load_otb(root: Path, name: str = "otb") -> MatchingDataset:
    """OTB sequences at or below root, pooled so that other sequences' targets are negatives."""
    root = Path(root)
    seq_dirs = _find_dirs_with(root, "groundtruth_rect.txt", max_depth=2)
    if not seq_dirs:
        raise DatasetError(f"no OTB sequence (groundtruth_rect.txt) found under {root}")
    return pool_single_object_sequences([load_otb_sequence(d) for d in seq_dirs], name)


# ---------------------------------------------------------------- KITTI tracking


def read_kitti_tracking_labels(
    path: Path, width: int | None = None, height: int | None = None, types: set[str] | None = None
) -> dict[int, list[tuple[int, str, tuple[float, float, float, float]]]]:
    """KITTI tracking ``label_02/<seq>.txt``: ``frame track_id type truncated occluded alpha x1 y1 x2 y2 ...``.

    DontCare rows (track_id -1) are dropped; ``types`` keeps only those classes (e.g.
    {"Car"}). Boxes are clipped when the image size is given. Returns 0-based frame ->
    [(track_id, type, box)].
    """
    out: dict[int, list[tuple[int, str, tuple[float, float, float, float]]]] = defaultdict(list)
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        cols = line.split()
        if not cols:
            continue
        if len(cols) < 10:
            raise DatasetError(f"{path}:{lineno}: expected at least 10 columns, got {len(cols)}")
        try:
            frame, track = int(cols[0]), int(cols[1])
            x0, y0, x1, y1 = (float(c) for c in cols[6:10])
        except ValueError as exc:
            raise DatasetError(f"{path}:{lineno}: not a number in {line!r}") from exc
        kind = cols[2]
        if track < 0 or kind == "DontCare" or (types is not None and kind not in types):
            continue
        if width is not None and height is not None:
            box = clip_box(x0, y0, x1, y1, width, height)
        else:
            box = (x0, y0, x1, y1) if x1 - x0 >= MIN_BOX_SIDE and y1 - y0 >= MIN_BOX_SIDE else None
        if box is not None:
            out[frame].append((track, kind, box))
    return dict(out)


def load_kitti_tracking(root: Path, name: str = "kitti", types: set[str] | None = None) -> MatchingDataset:
    """KITTI tracking: ``label_02/<seq>.txt`` with images ``image_02/<seq>/<frame:06d>.png``.

    ``root`` is the folder holding label_02/ and image_02/ (``training/``) or its parent.
    """
    root = Path(root)
    if not (root / "label_02").is_dir() and (root / "training" / "label_02").is_dir():
        root = root / "training"
    label_dir, image_root = root / "label_02", root / "image_02"
    if not label_dir.is_dir() or not image_root.is_dir():
        raise DatasetError(f"{root} needs label_02/ and image_02/ (KITTI tracking layout)")
    sequences = []
    for label_file in sorted(label_dir.glob("*.txt")):
        image_dir = image_root / label_file.stem
        if not image_dir.is_dir():
            raise DatasetError(f"{label_file} has no image folder {image_dir}")
        images = list_images(image_dir)
        by_frame = {int(p.stem): p for p in images if p.stem.isdigit()}
        if not by_frame:
            raise DatasetError(f"{image_dir} holds no numbered images")
        width, height = image_size(images[0])
        rows = read_kitti_tracking_labels(label_file, width, height, types)
        frames = {
            t: [ObjectAnnotation(by_frame[t], f"{label_file.stem}/{track}", box, label=kind) for track, kind, box in objs]
            for t, objs in rows.items()
            if t in by_frame
        }
        sequences.append(MatchingSequence(label_file.stem, max(by_frame) + 1, frames))
    if not sequences:
        raise DatasetError(f"no label files in {label_dir}")
    return MatchingDataset(name, sequences)


# ---------------------------------------------------------------- DAVIS


def load_davis(root: Path, name: str = "davis", resolution: str = "480p") -> MatchingDataset:
    """DAVIS-2016: ``JPEGImages/<res>/<seq>/00000.jpg`` with masks ``Annotations/<res>/<seq>/00000.png``.

    One object per sequence; its region is the mask (box = mask bounding rectangle,
    resolved when the mask is read). Frames whose mask is empty are dropped then.
    """
    root = Path(root)
    image_root, mask_root = root / "JPEGImages" / resolution, root / "Annotations" / resolution
    if not image_root.is_dir() or not mask_root.is_dir():
        raise DatasetError(f"{root} needs JPEGImages/{resolution}/ and Annotations/{resolution}/ (DAVIS layout)")
    sequences = []
    for seq_dir in sorted(p for p in image_root.iterdir() if p.is_dir()):
        images = list_images(seq_dir)
        frames = {}
        for t, img in enumerate(images):
            mask = mask_root / seq_dir.name / (img.stem + ".png")
            if mask.is_file():
                frames[t] = [ObjectAnnotation(img, f"{seq_dir.name}/0", None, mask_path=mask, label=seq_dir.name)]
        if frames:
            sequences.append(MatchingSequence(seq_dir.name, len(images), frames))
    if not sequences:
        raise DatasetError(f"no DAVIS sequences with masks under {root}")
    return pool_single_object_sequences(sequences, name)


def pool_single_object_sequences(sequences: list[MatchingSequence], name: str) -> MatchingDataset:
    """One virtual sequence whose frame t holds frame t of every sequence that has one.

    Pairing virtual frame t with t+d then gives, for each sequence A, one positive (A at
    t vs A at t+d) and negatives against every other sequence B at t+d (and B at t vs
    A at t+d): the paper's "other objects are negatives", for sets with one object per
    sequence. Sequences shorter than t+d simply drop out of that pair.
    """
    frames: dict[int, list[ObjectAnnotation]] = defaultdict(list)
    for seq in sequences:
        for t, objs in seq.frames.items():
            frames[t].extend(objs)
    num_frames = max((s.num_frames for s in sequences), default=0)
    pooled = MatchingSequence(f"{name}(pooled {len(sequences)} sequences)", num_frames, dict(frames))
    return MatchingDataset(
        name,
        [pooled],
        notes=[
            f"{name}: {len(sequences)} single-object sequences pooled; frame t of every sequence vs "
            "frame t+d of every sequence; same sequence = positive, other sequences = negatives"
        ],
    )


# ---------------------------------------------------------------- relocalization


def load_scannet_pairs(root: Path, name: str = "scannet") -> RetrievalDataset:
    """SuperGlue's ScanNet sample: database = first image of each pair, query = second.

    ``root`` holds ``scannet_sample_pairs_with_gt.txt`` and ``scannet_sample_images/``
    (or is the pairs file). Only the two names of each line are used, not the poses.
    """
    root = Path(root)
    pairs_file = root if root.is_file() else root / "scannet_sample_pairs_with_gt.txt"
    if not pairs_file.is_file():
        raise DatasetError(f"no scannet_sample_pairs_with_gt.txt at {root}")
    image_dir = pairs_file.parent / "scannet_sample_images"
    database, queries = [], []
    for lineno, line in enumerate(pairs_file.read_text().splitlines(), 1):
        cols = line.split()
        if not cols:
            continue
        if len(cols) < 2:
            raise DatasetError(f"{pairs_file}:{lineno}: expected two image names")
        a, b = image_dir / cols[0], image_dir / cols[1]
        for p in (a, b):
            if not p.is_file():
                raise DatasetError(f"{pairs_file}:{lineno}: image {p} is missing")
        database.append(a)
        queries.append(b)
    return RetrievalDataset(
        name,
        database,
        queries,
        [{i} for i in range(len(queries))],
        notes=[f"{name}: {len(queries)} queries; database = first image of each pair, query = the second"],
    )


_LANDMARK_RE = re.compile(r"^(.*?)_\d+_\d+$")


def landmark_of(path: Path) -> str:
    """PhotoTourism file names are ``<landmark>_<id>_<id>.jpg``."""
    m = _LANDMARK_RE.match(Path(path).stem)
    return m.group(1) if m else Path(path).stem


def load_phototourism(root: Path, name: str = "phototourism") -> RetrievalDataset:
    """Leave-one-out retrieval: every image queries all others; same landmark = positive."""
    root = Path(root)
    if (root / "phototourism_sample_images").is_dir():
        root = root / "phototourism_sample_images"
    if not root.is_dir():
        raise DatasetError(f"PhotoTourism folder {root} does not exist")
    images = list_images(root)
    if len(images) < 2:
        raise DatasetError(f"{root} needs at least two images")
    marks = [landmark_of(p) for p in images]
    positives = [{j for j in range(len(images)) if j != i and marks[j] == marks[i]} for i in range(len(images))]
    return RetrievalDataset(
        name,
        images,
        images,
        positives,
        exclude_self=True,
        notes=[
            f"{name}: {len(images)} images of {len(set(marks))} landmarks, leave-one-out; "
            "positives = other images of the same landmark (file-name prefix)"
        ],
    )


def load_sequence(
    root: Path,
    distractors: list[Path],
    *,
    max_gap: int = 3,
    min_gap: int = 1,
    max_frames: int | None = None,
    stride: int = 1,
    name: str = "sequence",
) -> RetrievalDataset:
    """Same-place retrieval along a camera's path (e.g. a TUM RGB-D sequence), among distractors.

    The frames of ``root``, in file-name order (TUM names are timestamps), each query every
    other frame and the ``distractors`` (images of other places). Frame j is a positive of
    frame i when ``min_gap <= |i - j| <= max_gap``; frames farther along the path may still show
    part of the same place, so they are ignored (never ranked), as are nearer ones (``min_gap`` >
    1 asks for views from farther apart only), and the distractors are the negatives. The
    database is the frames, then the distractors; queries are database rows ``0 .. len(frames)
    - 1`` (leave-one-out). ``stride``: every ``stride``-th frame only (a video at 30 Hz moves
    little between frames; the gaps count the frames kept); ``max_frames``: the first that many
    of those.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"sequence folder {root} does not exist")
    if not 1 <= min_gap <= max_gap:
        raise DatasetError(f"the gaps must satisfy 1 <= min_gap <= max_gap, got {min_gap} and {max_gap}")
    if stride < 1:
        raise DatasetError(f"stride must be >= 1, got {stride}")
    frames = list_images(root)[::stride][:max_frames]
    if len(frames) < 2:
        raise DatasetError(f"{root} needs at least two frames")
    distractors = [Path(p) for p in distractors]
    overlap = {p.resolve() for p in frames} & {p.resolve() for p in distractors}
    if overlap:
        raise DatasetError(f"{len(overlap)} distractor(s) are frames of the sequence, e.g. {min(overlap)}")
    if not distractors:
        raise DatasetError("a sequence needs distractors: without negatives nothing is ranked")
    n = len(frames)
    positives = [{j for j in range(n) if min_gap <= abs(i - j) <= max_gap} for i in range(n)]
    ignore = [{j for j in range(n) if j != i and j not in positives[i]} for i in range(n)]
    return RetrievalDataset(
        name,
        [*frames, *distractors],
        frames,
        positives,
        exclude_self=True,
        ignore=ignore,
        notes=[
            (f"{name}: {n} frames of {root.name}, leave-one-out; positives = frames {min_gap}-{max_gap} apart, "
             f"other frames ignored; negatives = {len(distractors)} distractor images")
        ],
    )


NEGATIVES = "negatives"  # the manifest name of the images that are nobody's positive


def read_view_groups(manifest: Path, root: Path | None = None) -> tuple[dict[str, list[Path]], list[Path]]:
    """A view-group manifest -> (groups, negatives).

    One line per group: its name, then its images (paths relative to ``root``, default the
    manifest's folder), the same place or thing photographed from other viewpoints or in other
    light; the name ``negatives`` lists images that are nobody's positive. Blank lines and ``#``
    comments are skipped. Every image must exist and appear once; a group needs two images.
    """
    groups, negatives, _ = read_view_group_manifests([(manifest, root)])
    return groups, negatives


def read_view_group_manifests(
    manifests: list[tuple[Path, Path | None]],
) -> tuple[dict[str, list[Path]], list[Path], dict[str, Path]]:
    """Several view-group manifests (each with its ``root``, as ``read_view_groups``) read as one ->
    (groups, negatives of them all, the manifest of each group). A group name and an image appear
    once across them all; each manifest lists at least one group."""
    groups: dict[str, list[Path]] = {}
    negatives: list[Path] = []
    source: dict[str, Path] = {}
    seen: dict[Path, str] = {}
    for manifest, root in manifests:
        manifest = Path(manifest)
        if not manifest.is_file():
            raise DatasetError(f"view-group manifest {manifest} does not exist")
        root = Path(root) if root is not None else manifest.parent
        own_groups, own_negatives = 0, False
        for number, line in enumerate(manifest.read_text().splitlines(), 1):
            words = line.split("#", 1)[0].split()
            if not words:
                continue
            name, files = words[0], words[1:]
            where = f"{manifest}:{number}"
            if name in groups or (name == NEGATIVES and own_negatives):
                also = f" (in {source[name]})" if name in source and source[name] != manifest else ""
                raise DatasetError(f"{where}: {name!r} is listed twice{also}")
            if name != NEGATIVES and len(files) < 2:
                raise DatasetError(f"{where}: group {name!r} needs at least two images, got {len(files)}")
            paths = []
            for file in files:
                path = root / file
                if not path.is_file():
                    raise DatasetError(f"{where}: image {path} does not exist")
                key = path.resolve()
                if key in seen:
                    raise DatasetError(f"{where}: {file} is already in {seen[key]!r}")
                seen[key] = name
                paths.append(path)
            if name == NEGATIVES:
                negatives += paths
                own_negatives = True
            else:
                groups[name], source[name] = paths, manifest
                own_groups += 1
        if not own_groups:
            raise DatasetError(f"{manifest} lists no view group")
    return groups, negatives, source


def load_view_groups(groups: dict[str, list[Path]], distractors: list[Path], name: str = "views") -> RetrievalDataset:
    """Same-place retrieval among groups of views: every view queries all other images (leave-one-out),
    the other views of its group are its positives, other groups' views and the ``distractors`` its
    negatives. The database is the views in group order, then the distractors."""
    views = [p for paths in groups.values() for p in paths]
    group_of = [g for g, paths in enumerate(groups.values()) for _ in paths]
    distractors = [Path(p) for p in distractors]
    overlap = {Path(p).resolve() for p in views} & {p.resolve() for p in distractors}
    if overlap:
        raise DatasetError(f"{len(overlap)} distractor(s) are views of a group, e.g. {min(overlap)}")
    if len(groups) < 2 and not distractors:
        raise DatasetError("one group and no distractors: without negatives nothing is ranked")
    n = len(views)
    positives = [{j for j in range(n) if j != i and group_of[j] == group_of[i]} for i in range(n)]
    return RetrievalDataset(
        name,
        [*views, *distractors],
        views,
        positives,
        exclude_self=True,
        notes=[(f"{name}: {n} views in {len(groups)} groups, leave-one-out; positives = the other views of the group; "
                f"negatives = other groups and {len(distractors)} distractor images")],
    )


# ---------------------------------------------------------------- resolving names

# Known dataset names -> (path relative to the data root, reader).
KNOWN_DATASETS = {
    "mot": ("mot_tud_pets/data", load_mot),
    "davis": ("davis2016", load_davis),
    "scannet": ("superglue_assets/assets", load_scannet_pairs),
    "phototourism": ("superglue_assets/assets/phototourism_sample_images", load_phototourism),
}
READERS = {
    "mot": load_mot,
    "davis": load_davis,
    "otb": load_otb,
    "kitti": load_kitti_tracking,
    "scannet": load_scannet_pairs,
    "phototourism": load_phototourism,
}


def detect_kind(path: Path) -> str:
    """Guess a dataset folder's kind from its layout."""
    path = Path(path)
    if path.is_file() and path.name.startswith("scannet"):
        return "scannet"
    if not path.is_dir():
        raise DatasetError(f"dataset path {path} does not exist")
    if (path / "scannet_sample_pairs_with_gt.txt").is_file():
        return "scannet"
    if (path / "JPEGImages").is_dir() and (path / "Annotations").is_dir():
        return "davis"
    if (path / "label_02").is_dir() or (path / "training" / "label_02").is_dir():
        return "kitti"
    if _find_dirs_with(path, "groundtruth_rect.txt", max_depth=2):
        return "otb"
    if _find_dirs_with(path, "gt/gt.txt"):
        return "mot"
    if "phototourism" in path.name or (path / "phototourism_sample_images").is_dir():
        return "phototourism"
    raise DatasetError(f"cannot tell what kind of dataset {path} is; write it as kind:path (kinds: {sorted(READERS)})")


def resolve_dataset(spec: str, data_root: Path) -> MatchingDataset | RetrievalDataset:
    """``mot`` / ``davis`` / ``scannet`` / ``phototourism`` (under data_root), ``kind:path`` or a path."""
    spec = spec.strip()
    if spec in KNOWN_DATASETS:
        rel, reader = KNOWN_DATASETS[spec]
        return reader(Path(data_root) / rel, name=spec)
    kind, sep, rest = spec.partition(":")
    if sep and kind in READERS:
        path = Path(rest)
        return READERS[kind](path, name=f"{kind}:{path.name}")
    path = Path(spec)
    kind = detect_kind(path)
    return READERS[kind](path, name=f"{kind}:{path.name}")
