"""Shared machinery of the evaluation: key-points cached per image, object key-point
sets cut exactly as the server cuts them, and the descriptor methods compared.

Every method sees the same key-point sets: AirCode (trained weights and a random init),
mean-pooled RootSIFT and VLAD differ only in how they aggregate them.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from PIL import Image

from aircode_server.encoder import normalize_positions, prepare_regions
from aircode_server.encoder.regions import MAX_KEYPOINTS_PER_OBJECT, kept_keypoints, pool_with_extras
from aircode_server.encoder.keypoints import extract_at_scale
from aircode_server.encoder.pipeline import to_gray

from .baselines import VladCodebook, mean_pool_sets, vlad_sets


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "aircode-db" / "eval"


def load_gray(path: Path) -> np.ndarray:
    """Decode like the server does (PIL -> RGB -> the pipeline's gray conversion)."""
    with Image.open(path) as img:
        return to_gray(np.asarray(img.convert("RGB")))


class FeatureCache:
    """Key-points of each image, computed once: in memory for this run, on disk across runs.

    The disk key hashes the image's path, size and mtime with the extractor's name and
    conf, so a changed image or extractor setting never reuses stale key-points.
    ``__call__(path)`` -> {"keypoints": (N,2), "descriptors": (N,D), "scores": (N,),
    "width": int, "height": int}. ``extract(gray, key)`` does the same for an in-memory
    image (e.g. a warped validation view), cached in memory under ``key`` only.
    """

    def __init__(self, extractor: Any, cache_dir: Path | None = None, memory_limit: int = 256):
        self.extractor = extractor
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.memory: dict[str, dict] = {}
        # An image is ~1 MB of key-points (2048 x 128 float32) and the protocols visit each
        # image in one stretch, so a small FIFO suffices and bounds memory to ~limit MB.
        self.memory_limit = memory_limit
        conf = getattr(extractor, "conf", {})
        self._tag = hashlib.sha1(
            json.dumps({"name": extractor.name, "conf": conf}, sort_keys=True, default=str).encode()
        ).hexdigest()[:10]
        self.hits = 0
        self.misses = 0

    def _disk_path(self, path: Path, scale: float = 1.0) -> Path | None:
        if self.cache_dir is None:
            return None
        stat = path.stat()
        at = "" if scale == 1.0 else f"|scale {scale!r}"
        key = hashlib.sha1(f"{path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}{at}".encode()).hexdigest()[:20]
        return self.cache_dir / f"keypoints-{self.extractor.name}-{self._tag}" / f"{key}.npz"

    def _remember(self, key: str, value: dict) -> dict:
        if len(self.memory) >= self.memory_limit:
            self.memory.pop(next(iter(self.memory)))
        self.memory[key] = value
        return value

    def __call__(self, path: Path, scale: float = 1.0) -> dict:
        """The image's key-points; ``scale`` < 1: those of the image resized by it, positions in
        the image's pixels (keypoints.extract_at_scale), width and height the image's."""
        path = Path(path)
        key = str(path) if scale == 1.0 else f"{path}@{scale!r}"
        if key in self.memory:
            self.hits += 1
            return self.memory[key]
        disk = self._disk_path(path, scale)
        if disk is not None and disk.is_file():
            try:
                with np.load(disk) as data:
                    value = {k: data[k] for k in ("keypoints", "descriptors", "scores")}
                    value["width"], value["height"] = int(data["width"]), int(data["height"])
                self.hits += 1
                return self._remember(key, value)
            except (OSError, KeyError, ValueError):
                pass  # a torn cache file is recomputed below
        self.misses += 1
        gray = load_gray(path)
        value = self._extract(gray, scale)
        if disk is not None:
            disk.parent.mkdir(parents=True, exist_ok=True)
            tmp = disk.with_name(disk.stem + f".{os.getpid()}.tmp.npz")
            np.savez(tmp, **value)
            tmp.replace(disk)
        return self._remember(key, value)

    def extract(self, gray: np.ndarray, key: str, scale: float = 1.0) -> dict:
        """``gray``'s key-points (``scale`` < 1: of it resized by it, as ``__call__``), in memory under ``key``."""
        key = key if scale == 1.0 else f"{key}@{scale!r}"
        if key in self.memory:
            return self.memory[key]
        return self._remember(key, self._extract(gray, scale))

    def _extract(self, gray: np.ndarray, scale: float = 1.0) -> dict:
        out = extract_at_scale(self.extractor, gray, scale)
        return {
            "keypoints": out["keypoints"],
            "descriptors": out["descriptors"],
            "scores": out["scores"],
            "width": int(gray.shape[1]),
            "height": int(gray.shape[0]),
        }


@dataclass
class ObjectSet:
    """The key-points of one object, as AirCode's forward pass takes them."""

    positions: np.ndarray  # (n, 2) float32 in [-1, 1], origin = box centre
    descriptors: np.ndarray  # (n, D) float32 key-point descriptors
    bbox: list[float]
    whole_frame: bool = False  # a region-less frame: AirCode pools its descriptor (EncoderPipeline.frame_pooling)
    # Its sets at its other image scales (EncoderPipeline.frame_scale_sets for a whole frame,
    # object_scale_sets for a region; add_scales): every method describes it by the normalised sum
    # of its descriptors of all scales.
    scales: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)


def object_set(
    features: dict,
    region: dict | None,
    *,
    min_keypoints: int = 5,
    max_keypoints: int = MAX_KEYPOINTS_PER_OBJECT,
    others: list[list[float]] | None = None,
) -> ObjectSet | str:
    """Cut one region's key-points as EncoderPipeline.encode does, or return why not.

    ``region``: a region dict for prepare_regions (bbox / polygon / mask), None = whole
    frame. Same clipping, same in-region test, same cap on the strongest key-points.
    ``others``: the boxes of the frame's other box regions, which a box region shares out its
    overlaps with (regions.owned_keypoints, the service's box_ownership; regions.box_neighbours).
    """
    spec = prepare_regions(None if region is None else [region], features["height"], features["width"])[0]
    if spec.skip_reason is not None:
        return spec.skip_reason
    boxed = region is not None and spec.mask is None  # only box regions share out their overlaps
    inside = kept_keypoints(features, spec, max_keypoints, others if boxed else None, min_keypoints)
    if inside.size < min_keypoints:
        return f"only {inside.size} key-points inside the region (minimum {min_keypoints})"
    positions = normalize_positions(features["keypoints"][inside], spec.bbox)
    return ObjectSet(positions, np.asarray(features["descriptors"][inside], np.float32), list(spec.bbox), region is None)


def add_scales(
    cut: ObjectSet,
    region: dict | None,
    features_at: Callable[[float], dict],
    scales: tuple[float, ...],
    *,
    min_keypoints: int = 5,
    max_keypoints: int = MAX_KEYPOINTS_PER_OBJECT,
    others: list[list[float]] | None = None,
) -> ObjectSet:
    """``cut`` (``region``'s set at scale 1; None = the whole frame) with its sets at ``scales``
    after the first in ``cut.scales``: the same region cut from ``features_at(scale)``, the image's
    key-points detected on it resized by the scale, as EncoderPipeline cuts a frame's or an object's
    other scales (sharing out its overlaps with ``others`` as at scale 1); a scale where the region
    keeps fewer than ``min_keypoints`` is left out."""
    for scale in scales[1:]:
        other = object_set(features_at(scale), region, min_keypoints=min_keypoints, max_keypoints=max_keypoints,
                           others=others)
        if not isinstance(other, str):
            cut.scales.append((other.positions, other.descriptors))
    return cut


# ---------------------------------------------------------------- methods


@dataclass
class Method:
    """A way to turn key-point sets into unit-norm descriptors, plus its operating threshold."""

    name: str
    encode: Callable[[list[ObjectSet]], np.ndarray]  # [ObjectSet] -> (M, D) float32, unit rows
    threshold: float | None = None
    threshold_source: str = "none"
    info: dict = field(default_factory=dict)


def aircode_encoder(pipeline: Any, batch_size: int = 16) -> Callable[[list[ObjectSet]], np.ndarray]:
    """Batched AirCode forward passes via ``pipeline.encode_objects`` (whole frames pooled as the
    server pools them).

    Sets are sorted by size before batching so that padding (and the O(n^2) attention
    over it) stays small; the output keeps the input order.
    """

    def encode(sets: list[ObjectSet]) -> np.ndarray:
        if not sets:
            return np.zeros((0, int(pipeline.descriptor_dim)), np.float32)
        order = np.argsort([s.positions.shape[0] for s in sets], kind="stable")
        out = np.zeros((len(sets), int(pipeline.descriptor_dim)), np.float32)
        for start in range(0, len(order), batch_size):
            idx = order[start : start + batch_size]
            out[idx] = pipeline.encode_objects(
                [(sets[i].positions, sets[i].descriptors) for i in idx],
                [sets[i].whole_frame for i in idx],
                [sets[i].scales for i in idx],
            )
        return out

    return encode


def sum_over_scales(sets: list[ObjectSet], describe: Callable[[list[np.ndarray]], np.ndarray]) -> np.ndarray:
    """``describe`` (key-point descriptor sets -> unit rows) of each set; a set with ``scales``
    gets the normalised sum of its rows over all its scales, as AirCode describes such a frame or object."""
    out = np.asarray(describe([s.descriptors for s in sets]), np.float32)
    owners = [i for i, s in enumerate(sets) for _ in s.scales]
    if not owners:
        return out
    return pool_with_extras(out, np.asarray(describe([d for s in sets for _, d in s.scales]), np.float32), owners)


def meanpool_encoder(sets: list[ObjectSet]) -> np.ndarray:
    return sum_over_scales(sets, mean_pool_sets)


def vlad_encoder(codebook: VladCodebook) -> Callable[[list[ObjectSet]], np.ndarray]:
    def encode(sets: list[ObjectSet]) -> np.ndarray:
        return sum_over_scales(sets, lambda descriptors: vlad_sets(descriptors, codebook))

    return encode


def random_init_pipeline(pipeline: Any, seed: int = 0) -> Any:
    """A copy of ``pipeline`` (same extractor and caps) with a seeded, untrained AirCode.

    The reference row of the tables: what training adds. torch is imported here only,
    lazily, because the model must be built with a fixed seed.
    """
    import copy

    import torch

    from aircode_server.encoder import AirCode
    from aircode_server.encoder.weights import weights_id_for

    conf = dict(getattr(pipeline.model, "conf", {}) or {})
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = AirCode(conf).eval() if conf else AirCode(descriptor_dim=int(pipeline.model.descriptor_dim)).eval()
    clone = copy.copy(pipeline)
    clone.model = model.to(pipeline.device)
    clone.trained = False
    clone.weights_id = weights_id_for(model, keypoints=pipeline.keypoints_name, trained=False)
    clone.model_card = {"note": f"random initialisation (seed {seed}), never trained"}
    return clone


def encode_all(method: Method, sets: list[ObjectSet]) -> np.ndarray:
    """Run a method and check it kept its promise of one unit-norm row per set."""
    out = np.asarray(method.encode(sets), np.float32)
    if out.ndim != 2 or out.shape[0] != len(sets):
        raise ValueError(f"method {method.name} returned shape {out.shape}, expected ({len(sets)}, D)")
    if len(sets):
        norms = np.linalg.norm(out, axis=1)
        if not np.allclose(norms, 1.0, atol=1e-3):
            raise ValueError(f"method {method.name} returned rows with norms {norms.min():.4g}..{norms.max():.4g}, expected 1")
    return out
