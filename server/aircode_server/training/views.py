"""Training views: cached key-points of the original images, a pool of warped views, object pairs.

* ``FeatureCache`` keeps the key-point output of every original image in ``cache_dir`` as
  one npz per (file, extractor conf), so a rerun skips the detection.
* ``WarpPool`` holds ``views_per_image`` warped views per image: the image is warped by a
  random homography with photometric noise and the key-points are re-detected on the warped
  pixels (not warped from the original, which would hide the detector's repeatability
  errors from the model). Views are refreshed generation by generation, either by a
  background thread (OpenCV releases the GIL, so SIFT overlaps the torch step) or
  synchronously via ``refresh``; each (image, slot, generation) view is seeded and cached
  on disk, so reruns see the same sequence.
* ``object_pairs`` turns one image + one warped view into per-object key-point sets for
  both views, using the warped (and noise-augmented) instance masks for the warped view.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..encoder.regions import (
    RegionSpec,
    keypoints_in_region,
    kept_keypoints,
    normalize_positions,
    owned_keypoints,
    prepare_regions,
)
from .augment import (
    apply_homography,
    augment_mask,
    check_deformation_conf,
    check_homography_conf,
    deform_image,
    deform_mask,
    deformation_maps,
    deform_points,
    photometric,
    sample_deformation,
    sample_homography,
    warp_image,
    warp_mask,
)
from .data import ImageRecord, object_mask, read_record_gray

Features = dict[str, np.ndarray]
logger = logging.getLogger("aircode_server.training")

view_conf: dict[str, Any] = {
    "min_keypoints": 5,  # objects with fewer key-points in either view are dropped (paper: 5)
    "max_keypoints_per_object": 256,  # strongest key-points kept per object (attention is O(n^2))
    "min_area": 1024.0,  # instances below this pixel area are ignored (COCO "small": 32 x 32)
    "skip_crowd": True,  # COCO crowd regions are groups of objects, not one object
    "max_objects_per_image": 8,  # random subset per step; bounds the cost of crowded images
    "mask_augment": True,  # erode / dilate / drop blocks on the warped-view masks
    # Chance that an object is given by its box in both views instead of its mask, as when a
    # robot sends detector boxes: the box adds background key-points the model must tolerate.
    "box_probability": 0.0,
    # Chance that an annotated object given by its box has the background of its warped-view
    # box replaced: the key-points off its (warped) mask are taken from the same box moved by
    # box_context_shift_range of its size in a random direction (and moved back), the ones
    # that would lie under the object dropped. A tracked object moves across the scene, so
    # the background its detector box holds changes between frames while the object does not.
    "box_context_shift": 0.0,
    "box_context_shift_range": [0.25, 1.0],
    # Random boxes of each image used as extra objects ("pseudo-objects"): the same box in both
    # views is a positive, like an instance. The annotated instances of ~200 images are few
    # enough for the model to memorise; a fresh random box each step is a new key-point set
    # every time. Boxes that share many key-points with an instance or another box are redrawn.
    "random_regions_per_image": 0,
    "random_region_min_keypoints": 16,  # fewer key-points than this in the original view: redraw
    "random_region_max_overlap": 0.2,  # max shared key-points / the smaller set, vs each other object
    "random_region_width": [0.1, 0.45],  # box width as a fraction of the image width
    "random_region_aspect": [0.5, 3.0],  # height / width, drawn log-uniformly (pedestrians ~2-3)
    # Neighbour boxes as extra objects: up to this many per image, each a copy of an object's
    # box (an instance's or a random box's) moved by neighbour_region_shift of its size in a
    # random direction, so it shares part of that object's key-points and is its negative.
    # Detector boxes of people walking side by side overlap: on MOT about half of the negative
    # pairs are such boxes, and random boxes (random_region_max_overlap) never train them.
    "neighbour_regions_per_image": 0,
    "neighbour_region_shift": [0.3, 0.7],
    "neighbour_region_max_overlap": 0.7,  # max shared key-points / the smaller set, vs every object
    # Boxed objects of one view cut as the service cuts the boxes posted together
    # (regions.owned_keypoints): a key-point in two partly overlapping boxes goes to the one it
    # lies deeper in. The other boxes are the view's other objects (the warped view's unaugmented).
    "box_keypoint_ownership": False,
    # A detector's box misses its object a little, and differently in every frame: each edge of a
    # boxed object's warped-view box moved by up to this fraction of the box's size (drawn per image,
    # view and object from their own generator, so the pairs' other draws stay the same). 0 = the
    # warped mask's exact box.
    "box_jitter": 0.0,
    # Chance that an image also trains as one whole-frame object (all its key-points, the
    # strongest whole_frame_max_keypoints, positions normalised by the full frame; the warped
    # view may be cropped, below), the region relocalization queries send. The frame holds the
    # image's other objects, so they are not its negatives (ObjectPair.whole_frame, the loss's
    # not_negative).
    "whole_frame_probability": 0.0,
    # The warped view of a whole frame is a random crop of it, [low, high] of the width and of
    # the height, normalised by the crop: another photo of a place frames it differently and
    # shares only part of its content. [1, 1] = the full warped frame.
    "whole_frame_crop": [1.0, 1.0],
    # Crop the original view too (the same size range): two photos of a place each hold some
    # of it the other does not. The warped crop is centred within whole_frame_crop_offset of
    # its size from where the original crop's centre maps to (they overlap), kept in the frame.
    "whole_frame_crop_both": False,
    "whole_frame_crop_offset": 0.25,
    # Strongest key-points kept per whole frame; None = max_keypoints_per_object. The service
    # and the relocalization eval cut a region-less frame at 512; objects train at fewer.
    "whole_frame_max_keypoints": None,
    # A bent view (augment.deformation_conf) trains no whole-frame pair: objects deform between
    # frames, a place does not, and bent frames cost whole-frame validation most. With bend
    # probability P, a share 1 - P of the frames still trains, never bent.
    "whole_frame_unbent": False,
    # Chance that an object pair (an instance or a random box, never a whole frame) is cut down
    # to a small object: each view keeps a random subset of its key-points, its size drawn
    # log-uniformly from subsample_keypoints on its own. A small or far object (a pedestrian
    # 35 px wide holds ~35 SIFT points) is a few points, and two frames of it share only some
    # of them; the training instances (min_area 32 x 32, random boxes >= 16 points) rarely are.
    "subsample_probability": 0.0,
    "subsample_keypoints": [8, 40],
    # Chance that a pair given by a box (an instance's box or a random or neighbour box, never
    # a mask nor a whole frame) has something pass in front of part of its warped view: a
    # rectangle of occlusion_size [low, high] of the box's width and of its height (each drawn
    # on its own), placed at random inside the box, loses its key-points and takes those of a
    # same-size rectangle elsewhere in the view, moved onto it (occlude_box). People walking
    # past each other, a cart in front of a shelf: a detector box keeps its extent while part
    # of what it holds is another thing; a mask would cut the occluder out instead.
    "occlusion_probability": 0.0,
    "occlusion_size": [0.25, 0.6],
}


WHOLE_FRAME_INDEX = -1_000_000  # ObjectPair.object_index of a whole-frame pair (random boxes are -1, -2, ...)


def _merge(defaults: dict[str, Any], conf: dict[str, Any] | None) -> dict[str, Any]:
    conf = conf or {}
    unknown = set(conf) - set(defaults)
    if unknown:
        raise ValueError(f"unknown conf keys {sorted(unknown)}; known: {sorted(defaults)}")
    return {**defaults, **conf}


def _stable_hash(*parts: Any) -> str:
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def _file_stamp(path: Path) -> list:
    stat = path.stat()
    return [str(path.resolve()), stat.st_size, stat.st_mtime_ns]


def _record_stamp(record: ImageRecord) -> list:
    """What the key-points of a record's pixels depend on: its file, and whether it is mirrored
    (an unmirrored record's stamp is its file's, so caches written before mirroring still hold)."""
    return [*_file_stamp(record.path), *(["mirrored"] if record.mirrored else [])]


def _cache_stem(record: ImageRecord) -> str:
    return record.path.stem + ("-mirrored" if record.mirrored else "")


def extractor_signature(extractor: Any) -> list:
    """What makes two extractors give the same key-points: name + conf."""
    return [getattr(extractor, "name", type(extractor).__name__), getattr(extractor, "conf", {})]


def _save_features(path: Path, features: Features, **extra: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{threading.get_ident()}.tmp.npz")
    np.savez(
        tmp,
        keypoints=features["keypoints"].astype(np.float32),
        # float16 halves the cache; RootSIFT entries lie in [0, 1] where it keeps ~3 digits.
        descriptors=features["descriptors"].astype(np.float16),
        scores=features["scores"].astype(np.float32),
        **extra,
    )
    tmp.replace(path)


def _load_features(path: Path) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path) as data:
            out = {k: data[k] for k in data.files}
    except (OSError, ValueError, KeyError, EOFError, zlib.error):
        return None  # a partial or corrupt cache file: recompute it
    out["descriptors"] = out["descriptors"].astype(np.float32)
    return out


class FeatureCache:
    """Key-points of original images, memoised in memory and (when cache_dir is set) on disk."""

    def __init__(self, extractor: Callable[[np.ndarray], Features], cache_dir: str | Path | None = None):
        self.extractor = extractor
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self._memory: dict[str, Features] = {}
        self.hits = 0
        self.misses = 0

    def __call__(self, record: ImageRecord) -> Features:
        if record.key in self._memory:
            return self._memory[record.key]
        path = None
        features = None
        if self.cache_dir is not None:
            name = _stable_hash("original", _record_stamp(record), extractor_signature(self.extractor))
            path = self.cache_dir / "original" / f"{_cache_stem(record)}-{name}.npz"
            if path.is_file():
                features = _load_features(path)
        if features is None:
            self.misses += 1
            features = self.extractor(read_record_gray(record))
            if path is not None:
                _save_features(path, features)
            # Same precision whether or not it came from disk, so runs do not depend on the cache.
            features = {**features, "descriptors": features["descriptors"].astype(np.float16).astype(np.float32)}
        else:
            self.hits += 1
        features = {k: features[k] for k in ("keypoints", "descriptors", "scores")}
        self._memory[record.key] = features
        return features


@dataclass
class WarpedView:
    """One warped view of an image: homography original -> warped and the re-detected key-points."""

    homography: np.ndarray  # (3, 3) float64
    features: Features
    generation: int = 0
    slot: int = 0
    # augment.sample_deformation's control offsets of a bend after the homography (None = none):
    # the view's pixels are deform_image(warp_image(image, H)), its masks bent the same way.
    deformation: np.ndarray | None = None


def make_warped_view(
    gray: np.ndarray,
    extractor: Callable[[np.ndarray], Features],
    rng: np.random.Generator,
    homography_conf: dict[str, Any] | None = None,
    photometric_conf: dict[str, Any] | None = None,
    deformation_conf: dict[str, Any] | None = None,
    tilt_rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, Features, np.ndarray, np.ndarray | None]:
    """Warp (+ a bend, with ``deformation_conf``) + photometric noise, then detect key-points on
    the new pixels -> (H, features, image, the bend's offsets or None). ``tilt_rng``: where a
    tilted conf (``max_tilt`` > 1) draws its tilt (augment.sample_homography)."""
    height, width = gray.shape
    homography = sample_homography(height, width, rng, homography_conf, tilt_rng)
    deformation = sample_deformation(height, width, rng, deformation_conf)
    warped = photometric(deform_image(warp_image(gray, homography), deformation), rng, photometric_conf)
    return homography, extractor(warped), warped, deformation


class WarpPool:
    """Pool of ``views_per_image`` warped views per image, refreshed generation by generation."""

    def __init__(
        self,
        records: list[ImageRecord],
        extractor: Callable[[np.ndarray], Features],
        *,
        views_per_image: int = 4,
        seed: int = 0,
        cache_dir: str | Path | None = None,
        homography_conf: dict[str, Any] | None = None,
        photometric_conf: dict[str, Any] | None = None,
        deformation_conf: dict[str, Any] | None = None,
    ):
        if views_per_image < 1:
            raise ValueError(f"views_per_image must be >= 1, got {views_per_image}")
        self.records = records
        self.extractor = extractor
        self.views_per_image = int(views_per_image)
        self.seed = int(seed)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.homography_conf = homography_conf
        # A tilted conf draws its tilts from a stream of their own, so its other draws stay an untilted pool's.
        self._tilted = check_homography_conf(homography_conf)["max_tilt"] > 1.0
        self.photometric_conf = photometric_conf
        # None when off, so an unbent pool keeps the cache names (and views) it had before bends.
        bend = check_deformation_conf(deformation_conf)
        self.deformation_conf = bend if bend["probability"] > 0 else None
        self._slots: list[list[WarpedView | None]] = [[None] * self.views_per_image for _ in records]
        self._next_generation: list[list[int]] = [[0] * self.views_per_image for _ in records]
        self._lock = threading.Lock()
        self._credits = threading.Semaphore(0)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.computed = 0
        self.loaded = 0

    # -- one view
    def _view_seed(self, index: int, slot: int, generation: int) -> np.random.SeedSequence:
        image_hash = int(_stable_hash(self.records[index].key), 16) % (2**32)
        return np.random.SeedSequence([self.seed, image_hash, slot, generation])

    def _compute(self, index: int, slot: int, generation: int) -> WarpedView:
        record = self.records[index]
        path = None
        if self.cache_dir is not None:
            stamp = [
                "warped",
                _record_stamp(record),
                extractor_signature(self.extractor),
                self.homography_conf,
                self.photometric_conf,
                self.seed,
                slot,
                generation,
            ]
            if self.deformation_conf is not None:
                stamp.append(self.deformation_conf)
            name = _stable_hash(*stamp)
            path = self.cache_dir / "warped" / f"{_cache_stem(record)}-{name}.npz"
            if path.is_file():
                cached = _load_features(path)
                if cached is not None and "homography" in cached:
                    self.loaded += 1
                    features = {k: cached[k] for k in ("keypoints", "descriptors", "scores")}
                    bend = cached["deformation"].astype(np.float32) if cached.get("deformation") is not None else None
                    return WarpedView(cached["homography"].astype(np.float64), features, generation, slot, bend)
        seed = self._view_seed(index, slot, generation)
        rng = np.random.default_rng(seed)
        tilt_rng = np.random.default_rng(np.random.SeedSequence(seed.entropy, spawn_key=(1,))) if self._tilted else None
        homography, features, _, bend = make_warped_view(
            read_record_gray(record), self.extractor, rng, self.homography_conf, self.photometric_conf,
            self.deformation_conf, tilt_rng,
        )
        if path is not None:
            _save_features(path, features, homography=homography, **({"deformation": bend} if bend is not None else {}))
        features = {**features, "descriptors": features["descriptors"].astype(np.float16).astype(np.float32)}
        self.computed += 1
        return WarpedView(homography, features, generation, slot, bend)

    def refresh(self, index: int, slot: int | None = None) -> WarpedView:
        """Compute the next generation of one slot (the least recently refreshed one by default)."""
        with self._lock:
            generations = self._next_generation[index]
            if slot is None:
                slot = int(np.argmin(generations))
            generation = generations[slot]
            generations[slot] += 1
        view = self._compute(index, slot, generation)
        with self._lock:
            current = self._slots[index][slot]
            if current is None or current.generation < view.generation:
                self._slots[index][slot] = view
        return view

    def restore(self, generations: list[list[int]]) -> None:
        """Continue a saved pool: slots hold generation g - 1 again (reloaded lazily by ``get``)."""
        if len(generations) != len(self.records) or any(len(g) != self.views_per_image for g in generations):
            raise ValueError(
                f"saved pool has {len(generations)} images x {len(generations[0]) if generations else 0} views, "
                f"expected {len(self.records)} x {self.views_per_image}"
            )
        with self._lock:
            self._next_generation = [list(map(int, g)) for g in generations]
            self._slots = [[None] * self.views_per_image for _ in self.records]

    def _reload_current(self, index: int) -> None:
        with self._lock:
            missing = [
                (slot, generation - 1)
                for slot, generation in enumerate(self._next_generation[index])
                if generation > 0 and self._slots[index][slot] is None
            ]
        for slot, generation in missing:
            view = self._compute(index, slot, generation)
            with self._lock:
                if self._slots[index][slot] is None:
                    self._slots[index][slot] = view

    def get(self, index: int, rng: np.random.Generator) -> WarpedView:
        """A random ready view of image ``index``; computes the first one if none is ready."""
        self._reload_current(index)
        with self._lock:
            ready = [v for v in self._slots[index] if v is not None]
        if not ready:
            return self.refresh(index)
        return ready[int(rng.integers(len(ready)))]

    def generations(self) -> list[list[int]]:
        """Next generation per (image, slot): what ``restore`` needs to continue the pool."""
        with self._lock:
            return [list(g) for g in self._next_generation]

    def ready_count(self) -> int:
        with self._lock:
            return sum(v is not None for slots in self._slots for v in slots)

    # -- background refresh
    def fill(self, indices: list[int] | None = None) -> None:
        """Synchronously compute every empty slot (generation 0)."""
        for index in indices if indices is not None else range(len(self.records)):
            for slot in range(self.views_per_image):
                if self._slots[index][slot] is None:
                    self.refresh(index, slot)

    def grant(self, count: int) -> None:
        """Allow the background worker ``count`` more refreshes beyond the initial fill.

        Rate-limiting keeps the worker from taking a whole core away from the training step
        (and from other users of the machine) once the pool is full.
        """
        for _ in range(max(int(count), 0)):
            self._credits.release()

    def start(self, order_seed: int = 0) -> None:
        """Start the worker: fill all empty slots, then refresh one view per granted credit."""
        if self._thread is not None:
            return

        def work() -> None:
            try:
                fill_then_refresh()
            except Exception:  # the main thread computes missing views itself; say why it has to
                logger.exception("warped-view worker stopped")

        def fill_then_refresh() -> None:
            order = np.random.default_rng(order_seed).permutation(len(self.records))
            for index in order:
                for slot in range(self.views_per_image):
                    if self._stop.is_set():
                        return
                    with self._lock:
                        empty = self._slots[index][slot] is None and self._next_generation[index][slot] == 0
                    if empty:
                        self.refresh(int(index), slot)
            cursor = 0
            while not self._stop.is_set():
                if not self._credits.acquire(timeout=0.2):
                    continue
                self.refresh(int(order[cursor % len(order)]))
                cursor += 1

        self._thread = threading.Thread(target=work, name="aircode-warp-pool", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
            self._thread = None


# ----------------------------------------------------------------------------- objects


@dataclass
class ImageObjects:
    """Usable objects of one training image in its original view."""

    record: ImageRecord
    features: Features
    object_indices: list[int] = field(default_factory=list)  # into record.objects
    keypoint_indices: list[np.ndarray] = field(default_factory=list)  # per usable object, into features
    boxes: list[list[float]] = field(default_factory=list)
    box_keypoint_indices: list[np.ndarray] = field(default_factory=list)  # inside the object's box


@dataclass
class ObjectPair:
    """One object in both views: key-point sets ready for AirCode (positions normalised)."""

    image_index: int
    object_index: int
    positions_a: np.ndarray  # (n_a, 2) original view
    descriptors_a: np.ndarray  # (n_a, N_p)
    positions_b: np.ndarray  # (n_b, 2) warped view
    descriptors_b: np.ndarray  # (n_b, N_p)

    @property
    def whole_frame(self) -> bool:
        """The whole image (whole_frame_pair): it contains the image's other objects."""
        return self.object_index == WHOLE_FRAME_INDEX


def _mask_region(mask: np.ndarray):
    height, width = mask.shape
    return prepare_regions([{"mask": mask}], height, width)[0]


def _box_region(bbox: list[float], height: int, width: int):
    return prepare_regions([{"bbox": list(bbox)}], height, width)[0]


def _jittered(box: list[float], offsets: np.ndarray, height: int, width: int) -> list[float]:
    """``box`` with its edges x0, y0, x1, y1 moved by ``offsets`` (fractions of its width and height),
    kept inside the image and at least a pixel wide and high."""
    x0, y0, x1, y1 = (float(v) for v in box)
    w, h = x1 - x0, y1 - y0
    x0, x1 = x0 + offsets[0] * w, x1 + offsets[2] * w
    y0, y1 = y0 + offsets[1] * h, y1 + offsets[3] * h
    x0, y0 = min(max(x0, 0.0), width - 1.0), min(max(y0, 0.0), height - 1.0)
    return [x0, y0, min(max(x1, x0 + 1.0), float(width)), min(max(y1, y0 + 1.0), float(height))]


def _strongest(indices: np.ndarray, scores: np.ndarray, limit: int) -> np.ndarray:
    if indices.size <= limit:
        return indices
    order = np.argsort(-scores[indices], kind="stable")[:limit]
    return np.sort(indices[order])


def usable_objects(record: ImageRecord, features: Features, conf: dict[str, Any] | None = None) -> ImageObjects:
    """Objects of an image that can be encoded in the original view (not crowd, not tiny, >= min key-points)."""
    conf = _merge(view_conf, conf)
    out = ImageObjects(record=record, features=features)
    for index, obj in enumerate(record.objects):
        if obj.iscrowd and conf["skip_crowd"]:
            continue
        mask = object_mask(obj, record.height, record.width)
        area = float(mask.sum())
        if area < conf["min_area"]:
            continue
        spec = _mask_region(mask)
        if spec.skip_reason is not None:
            continue
        inside = keypoints_in_region(features["keypoints"], spec)
        if inside.size < conf["min_keypoints"]:
            continue
        out.object_indices.append(index)
        out.keypoint_indices.append(_strongest(inside, features["scores"], int(conf["max_keypoints_per_object"])))
        out.boxes.append(list(spec.bbox))
        in_box = keypoints_in_region(features["keypoints"], _box_region(spec.bbox, record.height, record.width))
        out.box_keypoint_indices.append(_strongest(in_box, features["scores"], int(conf["max_keypoints_per_object"])))
    return out


def random_regions(image: ImageObjects, rng: np.random.Generator, conf: dict[str, Any] | None = None) -> list[tuple[np.ndarray, list[float]]]:
    """Random boxes in the original view of ``image`` -> [(key-point indices, box), ...].

    Each box has at least ``random_region_min_keypoints`` key-points and shares at most
    ``random_region_max_overlap`` of the smaller key-point set with every usable instance
    (its mask key-points) and every box drawn before it, so no two objects of a batch are
    nearly the same key-points. Gives fewer than asked when the image has no room.
    """
    conf = _merge(view_conf, conf)
    count = int(conf["random_regions_per_image"])
    if count <= 0:
        return []
    record, features = image.record, image.features
    height, width = record.height, record.width
    taken = [set(ids.tolist()) for ids in image.keypoint_indices]
    low_w, high_w = (float(v) for v in conf["random_region_width"])
    low_a, high_a = (np.log(float(v)) for v in conf["random_region_aspect"])
    limit = int(conf["max_keypoints_per_object"])
    share = float(conf["random_region_max_overlap"])
    out: list[tuple[np.ndarray, list[float]]] = []
    for _ in range(6 * count):
        if len(out) >= count:
            break
        box_w = width * rng.uniform(low_w, high_w)
        box_h = min(box_w * float(np.exp(rng.uniform(low_a, high_a))), 0.9 * height)
        x0 = rng.uniform(0.0, max(width - box_w, 0.0))
        y0 = rng.uniform(0.0, max(height - box_h, 0.0))
        kept = _take_box([x0, y0, x0 + box_w, y0 + box_h], features, height, width, taken, share, limit,
                         int(conf["random_region_min_keypoints"]))
        if kept is not None:
            out.append(kept)
    return out


def _take_box(
    box: list[float],
    features: Features,
    height: int,
    width: int,
    taken: list[set[int]],
    share: float,
    limit: int,
    min_keypoints: int,
) -> tuple[np.ndarray, list[float]] | None:
    """(the strongest ``limit`` key-point indices inside ``box``, its clipped bbox), or None when
    the box is unusable, holds fewer than ``min_keypoints`` key-points, or shares more than
    ``share`` of the smaller set with one of ``taken``; a taken box joins ``taken``."""
    spec = _box_region(box, height, width)
    if spec.skip_reason is not None:
        return None
    inside = keypoints_in_region(features["keypoints"], spec)
    if inside.size < min_keypoints:
        return None
    inside = _strongest(inside, features["scores"], limit)
    ids = set(inside.tolist())
    if any(len(ids & other) > share * min(len(ids), len(other)) for other in taken):
        return None
    taken.append(ids)
    return inside, list(spec.bbox)


def neighbour_regions(
    image: ImageObjects,
    sources: list[list[float]],
    taken: list[np.ndarray],
    rng: np.random.Generator,
    conf: dict[str, Any] | None = None,
) -> list[tuple[np.ndarray, list[float]]]:
    """Boxes beside the ``sources`` boxes of ``image`` (original view) -> [(key-point
    indices, box), ...], at most ``neighbour_regions_per_image``: each the same size as a
    source box (taken in a random order), moved by a random fraction
    ``neighbour_region_shift`` of its width and height along a random direction, inside the
    image, with at least ``random_region_min_keypoints`` key-points, and sharing at most
    ``neighbour_region_max_overlap`` of the smaller set with each of ``taken`` (the objects'
    key-point indices) and with the boxes drawn before it."""
    conf = _merge(view_conf, conf)
    count = int(conf["neighbour_regions_per_image"])
    if count <= 0 or not sources:
        return []
    record, features = image.record, image.features
    height, width = record.height, record.width
    low, high = (float(v) for v in conf["neighbour_region_shift"])
    limit = int(conf["max_keypoints_per_object"])
    share = float(conf["neighbour_region_max_overlap"])
    sets = [set(np.asarray(ids).tolist()) for ids in taken]
    out: list[tuple[np.ndarray, list[float]]] = []
    order = rng.permutation(len(sources))
    for attempt in range(4 * count):
        if len(out) >= count:
            break
        x0, y0, x1, y1 = (float(v) for v in sources[order[attempt % len(order)]])
        angle = rng.uniform(0.0, 2.0 * np.pi)
        shift = rng.uniform(low, high)
        dx, dy = shift * (x1 - x0) * np.cos(angle), shift * (y1 - y0) * np.sin(angle)
        box = [x0 + dx, y0 + dy, x1 + dx, y1 + dy]
        if box[0] < 0 or box[1] < 0 or box[2] > width - 1 or box[3] > height - 1:
            continue
        kept = _take_box(box, features, height, width, sets, share, limit, int(conf["random_region_min_keypoints"]))
        if kept is not None:
            out.append(kept)
    return out


def _box_mask(box: list[float], height: int, width: int) -> np.ndarray:
    """Boolean (H, W) mask of the pixels whose centres lie in ``box`` (what a box region selects)."""
    cols = np.arange(width)
    rows = np.arange(height)
    x0, y0, x1, y1 = box
    return ((rows >= y0) & (rows <= y1))[:, None] & ((cols >= x0) & (cols <= x1))[None, :]


def object_pairs(
    image_index: int,
    image: ImageObjects,
    view: WarpedView,
    rng: np.random.Generator,
    conf: dict[str, Any] | None = None,
    mask_conf: dict[str, Any] | None = None,
) -> list[ObjectPair]:
    """Pairs for the usable objects of ``image`` that keep >= min_keypoints in the warped view,
    then for ``random_regions_per_image`` random boxes (object_index -1, -2, ...) and
    ``neighbour_regions_per_image`` neighbour boxes (the next negative indices), then, with
    ``whole_frame_probability``, the whole frame (object_index WHOLE_FRAME_INDEX)."""
    conf = _merge(view_conf, conf)
    record = image.record
    count = len(image.object_indices)
    chosen = np.arange(count)
    limit = conf["max_objects_per_image"]
    if limit is not None and count > limit:
        chosen = np.sort(rng.choice(count, size=int(limit), replace=False))
    # (object index, original-view mask, mask key-points, box key-points, box) per candidate
    candidates = [
        (
            int(image.object_indices[k]),
            object_mask(record.objects[image.object_indices[k]], record.height, record.width),
            image.keypoint_indices[k],
            image.box_keypoint_indices[k],
            image.boxes[k],
        )
        for k in chosen
    ]
    for j, (inside, box) in enumerate(random_regions(image, rng, conf)):
        candidates.append((-(j + 1), _box_mask(box, record.height, record.width), inside, inside, box))
    if int(conf["neighbour_regions_per_image"]) > 0:
        sources = [list(c[4]) for c in candidates]
        taken = [c[3] for c in candidates]
        for inside, box in neighbour_regions(image, sources, taken, rng, conf):
            candidates.append((-(len(candidates) - len(chosen) + 1), _box_mask(box, record.height, record.width),
                               inside, inside, box))
    pairs = []
    features_a, features_b = image.features, view.features
    bend = view.deformation
    maps = deformation_maps(bend, record.height, record.width) if bend is not None else None  # once per view
    owning = bool(conf["box_keypoint_ownership"])
    jitter = float(conf["box_jitter"])
    if jitter > 0:
        key = zlib.crc32(np.ascontiguousarray(view.homography, np.float64).tobytes())
        # Keyed by the object (instance index; random and neighbour boxes by their negative index), so
        # another key-point conf, which may find other objects usable, moves each box the same way.
        offsets = [np.random.default_rng([key, image_index, c[0] % 2**32]).uniform(-jitter, jitter, 4) for c in candidates]
    if owning:
        boxes_a = [list(c[4]) for c in candidates]
        boxes_b = [_mask_region(deform_mask(warp_mask(c[1], view.homography), bend, maps)) for c in candidates]
        boxes_b = [None if b.skip_reason is not None else list(b.bbox) for b in boxes_b]
        if jitter > 0:
            boxes_b = [None if b is None else _jittered(b, offsets[j], record.height, record.width) for j, b in enumerate(boxes_b)]
    for position, (object_index, mask, mask_keypoints, box_keypoints, box_a) in enumerate(candidates):
        warped = deform_mask(warp_mask(mask, view.homography), bend, maps)
        if conf["mask_augment"]:
            warped = augment_mask(warped, rng, mask_conf)
        spec = mask_spec = _mask_region(warped)
        if spec.skip_reason is not None:
            continue
        use_box = conf["box_probability"] > 0 and rng.random() < conf["box_probability"]
        if use_box:
            box_b = spec.bbox if jitter <= 0 else _jittered(spec.bbox, offsets[position], *warped.shape)
            spec = _box_region(box_b, *warped.shape)
            if spec.skip_reason is not None:
                continue
        inside_b = keypoints_in_region(features_b["keypoints"], spec)
        if inside_b.size < conf["min_keypoints"]:
            continue
        limit = int(conf["max_keypoints_per_object"])
        boxed = use_box or object_index < 0  # random and neighbour boxes are boxes in both views
        if owning and boxed:
            others_b = [b for j, b in enumerate(boxes_b) if j != position and b is not None]
            inside_b = owned_keypoints(features_b["keypoints"], inside_b, spec.bbox, others_b, conf["min_keypoints"])
        points_b, descriptors_b = None, None
        if use_box and object_index >= 0 and conf["box_context_shift"] > 0 and rng.random() < conf["box_context_shift"]:
            moved = shift_box_context(features_b, spec, mask_spec, rng, conf["box_context_shift_range"], limit)
            if moved is not None and moved[0].shape[0] >= conf["min_keypoints"]:
                points_b, descriptors_b = moved
        if points_b is None:
            inside_b = _strongest(inside_b, features_b["scores"], limit)
            points_b, descriptors_b = features_b["keypoints"][inside_b], features_b["descriptors"][inside_b]
        if boxed and conf["occlusion_probability"] > 0 and rng.random() < conf["occlusion_probability"]:
            hidden = occlude_box(points_b, descriptors_b, spec.bbox, features_b, rng, conf["occlusion_size"], limit,
                                 height=record.height, width=record.width)
            if hidden is not None and hidden[0].shape[0] >= conf["min_keypoints"]:
                points_b, descriptors_b = hidden
        inside_a = box_keypoints if use_box else mask_keypoints
        if owning and boxed:
            others_a = [b for j, b in enumerate(boxes_a) if j != position]
            inside_a = kept_keypoints(features_a, _box_region(box_a, record.height, record.width), limit, others_a,
                                      conf["min_keypoints"])
        points_a, descriptors_a = features_a["keypoints"][inside_a], features_a["descriptors"][inside_a]
        if conf["subsample_probability"] > 0 and rng.random() < conf["subsample_probability"]:
            points_a, descriptors_a = subsample_keypoints(points_a, descriptors_a, rng, conf)
            points_b, descriptors_b = subsample_keypoints(points_b, descriptors_b, rng, conf)
        pairs.append(
            ObjectPair(
                image_index=image_index,
                object_index=object_index,
                positions_a=normalize_positions(points_a, box_a),
                descriptors_a=descriptors_a,
                positions_b=normalize_positions(points_b, spec.bbox),
                descriptors_b=descriptors_b,
            )
        )
    if conf["whole_frame_probability"] > 0 and rng.random() < conf["whole_frame_probability"]:
        if not (conf["whole_frame_unbent"] and view.deformation is not None):
            frame = whole_frame_pair(image_index, image, view, conf, rng)
            if frame is not None:
                pairs.append(frame)
    return pairs


def subsample_keypoints(
    points: np.ndarray, descriptors: np.ndarray, rng: np.random.Generator, conf: dict[str, Any]
) -> tuple[np.ndarray, np.ndarray]:
    """A random subset of one view's key-points (rows of ``points`` and ``descriptors``, order
    kept): its size drawn log-uniformly from ``conf["subsample_keypoints"]`` [low, high], never
    below ``min_keypoints``; a set already that small is returned whole."""
    low, high = (float(v) for v in conf["subsample_keypoints"])
    size = max(int(round(np.exp(rng.uniform(np.log(low), np.log(high))))), int(conf["min_keypoints"]))
    if points.shape[0] <= size:
        return points, descriptors
    keep = np.sort(rng.choice(points.shape[0], size=size, replace=False))
    return points[keep], descriptors[keep]


def occlude_box(
    points: np.ndarray,
    descriptors: np.ndarray,
    box: list[float],
    features: Features,
    rng: np.random.Generator,
    size_range: tuple[float, float] | list[float],
    limit: int,
    *,
    height: int,
    width: int,
    tries: int = 4,
    max_source_overlap: float = 0.25,
) -> tuple[np.ndarray, np.ndarray] | None:
    """One view's key-points of a box (pixel [x, y] ``points``, ``descriptors``) with an
    occluder in front of part of it: (points, descriptors).

    The occluder is a rectangle of a fraction in ``size_range`` of the box's width and of its
    height (drawn on their own), placed uniformly inside ``box``. The key-points under it are
    dropped and replaced by the view's key-points (``features``, the whole ``height`` x
    ``width`` view) inside a same-size source rectangle drawn uniformly in the view, of which
    at most ``max_source_overlap`` lies in the box, moved by the offset between the two (a
    source without key-points is a textureless occluder). Over ``limit`` key-points, a
    random subset of ``limit`` is kept in order. None when no source within ``tries`` is
    apart enough from the box."""
    x0, y0, x1, y1 = (float(v) for v in box)
    low, high = (float(v) for v in size_range)
    occ_w, occ_h = rng.uniform(low, high) * (x1 - x0), rng.uniform(low, high) * (y1 - y0)
    occ_x, occ_y = rng.uniform(x0, x1 - occ_w), rng.uniform(y0, y1 - occ_h)
    all_points = features["keypoints"]

    def inside(xy: np.ndarray, left: float, top: float) -> np.ndarray:
        return ((xy[:, 0] >= left) & (xy[:, 0] <= left + occ_w) & (xy[:, 1] >= top) & (xy[:, 1] <= top + occ_h))

    for _ in range(tries):
        src_x = rng.uniform(0.0, max(width - 1 - occ_w, 0.0))
        src_y = rng.uniform(0.0, max(height - 1 - occ_h, 0.0))
        overlap_w = max(0.0, min(src_x + occ_w, x1) - max(src_x, x0))
        overlap_h = max(0.0, min(src_y + occ_h, y1) - max(src_y, y0))
        if overlap_w * overlap_h > max_source_overlap * occ_w * occ_h:
            continue
        source = np.flatnonzero(inside(all_points, src_x, src_y))
        kept = ~inside(points, occ_x, occ_y)
        xy = np.concatenate([points[kept], all_points[source] + np.array([occ_x - src_x, occ_y - src_y], np.float32)])
        desc = np.concatenate([descriptors[kept], features["descriptors"][source]])
        if xy.shape[0] > limit:
            keep = np.sort(rng.choice(xy.shape[0], size=limit, replace=False))
            xy, desc = xy[keep], desc[keep]
        return xy.astype(np.float32), desc
    return None


def shift_box_context(
    features: Features,
    box: RegionSpec,
    mask: RegionSpec,
    rng: np.random.Generator,
    shift_range: tuple[float, float] | list[float],
    limit: int,
    tries: int = 4,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The key-points of the ``box`` region with its background moved: (pixel [x, y] (n, 2),
    descriptors).

    The object's key-points (in ``box`` and in the ``mask`` region) stay. The background ones
    come from the box displaced by a fraction in ``shift_range`` of its width and height along
    a random direction, moved back by the displacement; those that land on the mask are
    dropped (the object hides them), and so are the object's own (on the mask where they
    are). Region membership is ``keypoints_in_region``'s, as everywhere else. The strongest
    ``limit`` of the union are kept. None when no displaced box within ``tries`` lies inside
    the image."""
    points, scores = features["keypoints"], features["scores"]
    height, width = mask.mask.shape
    x0, y0, x1, y1 = (float(v) for v in box.bbox)
    box_w, box_h = x1 - x0, y1 - y0
    on_object = keypoints_in_region(points, mask)
    obj = np.intersect1d(on_object, keypoints_in_region(points, box))
    low, high = (float(v) for v in shift_range)
    for _ in range(tries):
        angle = rng.uniform(0.0, 2.0 * np.pi)
        magnitude = rng.uniform(low, high)
        dx, dy = magnitude * box_w * np.cos(angle), magnitude * box_h * np.sin(angle)
        if not (0.0 <= x0 + dx and x1 + dx <= width - 1 and 0.0 <= y0 + dy and y1 + dy <= height - 1):
            continue
        moved = points - np.array([dx, dy], dtype=points.dtype)
        # Background only: not under the object where it lands, nor the object's own points.
        hidden = np.union1d(keypoints_in_region(moved, mask), on_object)
        background = np.setdiff1d(keypoints_in_region(moved, box), hidden)
        keep = np.concatenate([obj, background])
        xy = np.concatenate([points[obj], moved[background]])
        if keep.size > limit:
            order = np.argsort(-scores[keep], kind="stable")[:limit]
            keep, xy = keep[order], xy[order]
        return xy.astype(np.float32), features["descriptors"][keep]
    return None


def whole_frame_pair(
    image_index: int,
    image: ImageObjects,
    view: WarpedView,
    conf: dict[str, Any] | None,
    rng: np.random.Generator,
) -> ObjectPair | None:
    """The whole image as one object in both views, cut as a frame without regions is
    (EncoderPipeline.encode, the relocalization eval): every key-point, the strongest
    ``whole_frame_max_keypoints`` (else ``max_keypoints_per_object``), positions normalised
    by the full frame. In the warped view, a random crop of ``whole_frame_crop`` of the
    frame (drawn with ``rng``) takes the frame's place; with ``whole_frame_crop_both`` the
    original view is cropped too and the warped crop overlaps it. None when either view has
    fewer than ``min_keypoints``."""
    conf = _merge(view_conf, conf)
    limit = int(conf["whole_frame_max_keypoints"] or conf["max_keypoints_per_object"])
    height, width = image.record.height, image.record.width
    # A warped view keeps the original's size (warp_image), so one frame box serves both.
    spec = prepare_regions(None, height, width)[0]
    specs = [spec, spec]
    low, high = (float(v) for v in conf["whole_frame_crop"])
    if low < 1.0:
        crop_w, crop_h = width * rng.uniform(low, high), height * rng.uniform(low, high)
        x0, y0 = rng.uniform(0.0, width - crop_w), rng.uniform(0.0, height - crop_h)
        if conf["whole_frame_crop_both"]:
            specs[0] = _box_region([x0, y0, x0 + crop_w, y0 + crop_h], height, width)
            if specs[0].skip_reason is not None:
                return None
            mapped, _ = apply_homography(view.homography, np.array([[x0 + crop_w / 2, y0 + crop_h / 2]]))
            cx, cy = (float(v) for v in deform_points(view.deformation, mapped, height, width)[0])
            crop_w, crop_h = width * rng.uniform(low, high), height * rng.uniform(low, high)
            offset = float(conf["whole_frame_crop_offset"])
            cx += rng.uniform(-offset, offset) * crop_w
            cy += rng.uniform(-offset, offset) * crop_h
            x0 = float(np.clip(cx - crop_w / 2, 0.0, width - crop_w))
            y0 = float(np.clip(cy - crop_h / 2, 0.0, height - crop_h))
        specs[1] = _box_region([x0, y0, x0 + crop_w, y0 + crop_h], height, width)
        if specs[1].skip_reason is not None:
            return None
    cut = [_cut_frame(features, spec, limit, int(conf["min_keypoints"]))
           for features, spec in zip((image.features, view.features), specs)]
    if cut[0] is None or cut[1] is None:
        return None
    (positions_a, descriptors_a), (positions_b, descriptors_b) = cut
    return ObjectPair(image_index, WHOLE_FRAME_INDEX, positions_a, descriptors_a, positions_b, descriptors_b)


def _cut_frame(features: Features, spec, limit: int, min_keypoints: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The key-points of ``features`` inside ``spec``, the strongest ``limit``, positions normalised
    by its box (as EncoderPipeline cuts a region); None when fewer than ``min_keypoints``."""
    inside = keypoints_in_region(features["keypoints"], spec)
    if inside.size < min_keypoints:
        return None
    inside = _strongest(inside, features["scores"], limit)
    return normalize_positions(features["keypoints"][inside], spec.bbox), features["descriptors"][inside]


def whole_frame_cut(features: Features, height: int, width: int,
                    conf: dict[str, Any] | None) -> tuple[np.ndarray, np.ndarray] | None:
    """A real frame (e.g. of a camera path) cut as whole_frame_pair cuts an uncropped frame: every
    key-point, the strongest ``whole_frame_max_keypoints`` (else ``max_keypoints_per_object``),
    positions normalised by the full frame; None when it has fewer than ``min_keypoints``."""
    conf = _merge(view_conf, conf)
    limit = int(conf["whole_frame_max_keypoints"] or conf["max_keypoints_per_object"])
    return _cut_frame(features, prepare_regions(None, height, width)[0], limit, int(conf["min_keypoints"]))
