"""Frame -> object descriptors: gray conversion, key-points once per frame, regions, one AirCode pass.

EncoderPipeline is what the server loads once in its lifespan and calls per request.
It never decodes image bytes: callers hand it a numpy image.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from .aircode import PRECISIONS, AirCode, AirCodeInference
from .colour import (
    check_colour_weight,
    colour_descriptor,
    fuse_colour,
    grey_world_gains,
    region_pixels,
)
from .errors import WeightsError
from .keypoints import KEYPOINT_DIMS, build_keypoint_extractor, extract_at_scale
from .regions import (
    BOX_KEYPOINT_OWNERSHIP,
    FRAME_POOLING_GRIDS,
    FRAME_SCALES,
    MAX_KEYPOINTS_PER_OBJECT,
    OBJECT_KEYPOINT_CONF,
    OBJECT_MAX_KEYPOINTS,
    OBJECT_SCALES,
    box_neighbours,
    check_frame_pooling,
    check_frame_scales,
    frame_encoding,
    frame_pooling_parts,
    kept_keypoints,
    normalize_positions,
    object_encoding,
    pool_descriptors,
    pool_with_extras,
    prepare_regions,
)
from .weights import default_weights_path, load_weights, weights_id_for

UNTRAINED_SEED = 0  # the random init used with allow_untrained=True, so its id is reproducible


@dataclass
class EncodedObject:
    region_index: int
    bbox: list[float]  # [x0, y0, x1, y1] clipped to the image
    num_keypoints: int  # key-points that went into the descriptor (after the per-object cap)
    label: str | None
    track_id: int | None
    descriptor: np.ndarray  # (2048,) float32, unit L2 norm


@dataclass
class SkippedRegion:
    region_index: int
    reason: str


@dataclass
class EncodedFrame:
    width: int
    height: int
    objects: list[EncodedObject] = field(default_factory=list)
    skipped: list[SkippedRegion] = field(default_factory=list)
    num_keypoints: int = 0  # key-points detected in the whole frame


def to_gray(image: Any) -> np.ndarray:
    """(H, W) or (H, W, 1) / (H, W, 3) RGB / (H, W, 4) RGBA uint8 -> (H, W) uint8."""
    if not isinstance(image, np.ndarray):
        raise TypeError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"image has dtype {image.dtype}, expected uint8")
    if image.ndim == 2:
        return np.ascontiguousarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        return np.ascontiguousarray(image[:, :, 0])
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGBA2GRAY)
    raise ValueError(f"image has shape {image.shape}, expected (H, W), (H, W, 3) RGB or (H, W, 4) RGBA")


class EncoderPipeline:
    """Loads the key-point extractor and AirCode weights; encodes frames and key-point sets.

    Args:
        keypoints: key-points backend, "sift" (shipped weights) or "superpoint".
        weights_path: AirCode weights file; None = the shipped file for ``keypoints``.
        superpoint_weights: superpoint_v1.pth-layout state dict (needed for "superpoint").
        max_keypoints_per_object: strongest key-points a region-less frame's set (and each of its
            pooling boxes) keeps (attention is O(n^2)).
        min_keypoints: objects with fewer key-points are skipped (the paper uses 5).
        num_threads: torch CPU threads (None = leave torch's setting alone).
        allow_untrained: with no weights file, use a seeded random init (trained=False)
            instead of raising. Its descriptors are nearly parallel: for tests and demos only.
        keypoint_conf: overrides of the extractor's default_conf (e.g. max_keypoints per frame).
        device: torch device for AirCode.
        precision: "fp32" (default; the exact maths of the trained model), "bf16" (per-node
            layers and attention in bfloat16: fastest on CPUs with AMX / AVX512-BF16) or "int8"
            (dynamically quantised Linear layers). Serving runs a fused inference copy of the
            model (``inference_model``, BatchNorm folded); ``model`` stays the plain AirCode.
        flush_denormal: flush float32 denormals to zero on the CPU (tiny attention weights
            otherwise hit the slow denormal path; values below 1e-38 change nothing we keep).
            A process-wide torch setting, so off by default; the server turns it on.
        frame_pooling: grids [(n, box size), ...] whose boxes pool a region-less frame's
            descriptor (regions.frame_pooling_sets); () = one set for the frame. Regions a
            client sends, a whole-image box included, are always encoded as one set each.
        frame_scales: image scales of a region-less frame (regions.FRAME_SCALES): key-points are
            detected again on the frame resized by each scale after the first (1), each scale's
            set gets the pooled frame descriptor, and the frame's descriptor is their normalised
            sum, whitened once. (1,) = the frame alone.
        object_scales: image scales of an object, a region a client sends (regions.OBJECT_SCALES):
            the key-points inside the region are cut again from those detected on the frame
            resized by each scale after the first, each scale's set is encoded, and the object's
            descriptor is their normalised sum (a scale where the region keeps fewer than
            ``min_keypoints`` is left out). (1,) = the region alone, as before stage 33.
        object_keypoint_conf: key-point conf overrides for a frame posted with regions (the
            key-points its regions are cut from, at every object scale; regions.OBJECT_KEYPOINT_CONF),
            None = the served ones for ``keypoints``; {} = ``keypoint_conf`` alone, as before
            stage 34. A frame posted without regions always uses ``keypoint_conf``.
        object_max_keypoints: strongest key-points an object (a region a client sends) keeps, at
            every object scale (regions.OBJECT_MAX_KEYPOINTS, as the weights were trained); None =
            that; ``max_keypoints_per_object`` (512) = the encoding before stage 35.
        box_ownership: box regions posted together share out the key-points where two of them
            partly overlap, each to the box it lies deeper in (regions.owned_keypoints; nested boxes,
            masks and polygons keep all theirs), at every object scale, before the cap
            (regions.BOX_KEYPOINT_OWNERSHIP); False = each box keeps every key-point inside it.
        object_colour: weight w in [0, 1) of an object's colour in its descriptor (colour.py: the
            region's rg-chromaticity histogram takes the descriptor's last 64 entries, and two objects
            score (1 - w) x their AirCode similarity + w x their colour's); 0 = AirCode alone, the
            default. Region-less frames are never coloured.
        object_colour_grey_world: the colour is taken after scaling the frame's channels to a gray
            mean (colour.grey_world_gains), which undoes a camera's white balance and moves with what
            the frame shows; only with ``object_colour``.
    """

    def __init__(
        self,
        keypoints: str = "sift",
        weights_path: str | Path | None = None,
        superpoint_weights: str | Path | None = None,
        max_keypoints_per_object: int = MAX_KEYPOINTS_PER_OBJECT,
        min_keypoints: int = 5,
        num_threads: int | None = None,
        *,
        allow_untrained: bool = False,
        keypoint_conf: dict[str, Any] | None = None,
        device: str = "cpu",
        precision: str = "fp32",
        flush_denormal: bool = False,
        frame_pooling: Any = FRAME_POOLING_GRIDS,
        frame_scales: Any = FRAME_SCALES,
        object_scales: Any = OBJECT_SCALES,
        object_keypoint_conf: dict[str, Any] | None = None,
        object_max_keypoints: int | None = None,
        box_ownership: bool = BOX_KEYPOINT_OWNERSHIP,
        object_colour: float = 0.0,
        object_colour_grey_world: bool = False,
    ):
        if keypoints not in KEYPOINT_DIMS:
            raise ValueError(f"unknown key-points backend {keypoints!r}; known: {sorted(KEYPOINT_DIMS)}")
        if min_keypoints < 1:
            raise ValueError(f"min_keypoints must be >= 1, got {min_keypoints}")
        object_max_keypoints = OBJECT_MAX_KEYPOINTS if object_max_keypoints is None else int(object_max_keypoints)
        for name, cap in (("max_keypoints_per_object", max_keypoints_per_object), ("object_max_keypoints", object_max_keypoints)):
            if cap < min_keypoints:
                raise ValueError(f"{name} ({cap}) must be >= min_keypoints ({min_keypoints})")
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; known: {list(PRECISIONS)}")
        if num_threads is not None:
            torch.set_num_threads(int(num_threads))
        if flush_denormal:
            torch.set_flush_denormal(True)
        self.frame_pooling = check_frame_pooling(frame_pooling)
        self.frame_scales = check_frame_scales(frame_scales)
        self.object_scales = check_frame_scales(object_scales, "object")
        self.precision = precision
        self.keypoints_name = keypoints
        self.max_keypoints_per_object = int(max_keypoints_per_object)
        self.object_max_keypoints = object_max_keypoints
        self.box_ownership = bool(box_ownership)
        self.object_colour = check_colour_weight(object_colour)
        self.object_colour_grey_world = bool(object_colour_grey_world) and self.object_colour > 0.0
        self.min_keypoints = int(min_keypoints)
        self.device = torch.device(device)

        extractor_conf = dict(keypoint_conf or {})
        if keypoints == "superpoint":
            extractor_conf.setdefault("weights_path", superpoint_weights)
            extractor_conf.setdefault("device", device)
        self.extractor = build_keypoint_extractor(keypoints, **extractor_conf)
        self.object_keypoint_conf: dict[str, Any] = dict(
            OBJECT_KEYPOINT_CONF.get(keypoints, {}) if object_keypoint_conf is None else object_keypoint_conf
        )
        # The regions' key-points (unknown keys fail here, as keypoint_conf's do).
        try:
            self.object_extractor = (
                build_keypoint_extractor(keypoints, **{**extractor_conf, **self.object_keypoint_conf})
                if self.object_keypoint_conf else self.extractor
            )
        except (TypeError, ValueError) as exc:
            raise ValueError(f"object_keypoint_conf (AIRCODE_OBJECT_KEYPOINT_CONF) {self.object_keypoint_conf}: {exc}") from None

        path = Path(weights_path) if weights_path is not None else default_weights_path(keypoints)
        if path.is_file() or weights_path is not None:
            model, info = load_weights(path, keypoints=keypoints)
            self.weights_id, self.trained, self.model_card = info.id, info.trained, info.model_card
            self.weights_path: Path | None = path
        elif allow_untrained:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(UNTRAINED_SEED)
                model = AirCode(descriptor_dim=KEYPOINT_DIMS[keypoints]).eval()
            self.weights_id = weights_id_for(model, keypoints=keypoints, trained=False)
            self.trained = False
            self.model_card = {"note": "random initialisation, never trained; descriptors are not discriminative"}
            self.weights_path = None
        else:
            raise WeightsError(
                f"no trained weights are shipped for key-points '{keypoints}' (expected {path}); "
                "train them (aircode_server.training) or pass allow_untrained=True for tests"
            )
        self.model = model.to(self.device).eval()
        self.descriptor_dim = int(self.model.output_dim)

    @property
    def model(self) -> AirCode:
        return self._model

    @model.setter
    def model(self, value: AirCode) -> None:
        # Callers swap models (the evaluation harness's random-init baseline does); the
        # inference copy must follow, so it is rebuilt on the next encode.
        self._model = value
        self._inference_model: AirCodeInference | None = None
        self._inference_key: tuple[int, ...] = ()

    @property
    def frame_encoder_version(self) -> str:
        """The encoder of a region-less frame's descriptor: the weights id plus its
        ``frame_encoding`` (scales, pooling), which the id alone does not say."""
        return f"{self.weights_id}+{frame_encoding(self.frame_scales, self.frame_pooling)}"

    @property
    def object_encoder_version(self) -> str:
        """The encoder of an object's (a sent region's) descriptor: the weights id, plus its
        ``object_encoding`` (image scales, key-point conf) when it is described otherwise than
        alone on the extractor's conf."""
        extra = object_encoding(self.object_scales, self.object_keypoint_conf, self.object_max_keypoints, self.box_ownership,
                                self.object_colour, self.object_colour_grey_world)
        return self.weights_id if extra is None else f"{self.weights_id}+{extra}"

    @property
    def inference_model(self) -> AirCodeInference:
        """The fused copy of ``model`` that encodes; rebuilt whenever ``model``'s tensors change."""
        # Tensor version counters move on every in-place write (load_state_dict, optimizer steps),
        # so a stale snapshot is never served. Reading them costs microseconds.
        key = tuple(t._version for t in self._model.state_dict(keep_vars=True).values())
        if self._inference_model is None or key != self._inference_key:
            self._inference_model = self._model.optimize_for_inference(self.precision)
            self._inference_key = key
        return self._inference_model

    def encode_sets(self, sets: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """[(positions (n_i, 2) normalised to [-1, 1], descriptors (n_i, N_p)), ...] -> (M, 2048) float32.

        All sets go through one batched forward pass; every set needs at least one key-point.
        """
        if len(sets) == 0:
            return np.zeros((0, self.descriptor_dim), np.float32)
        positions_list, descriptors_list, counts = [], [], []
        for i, (positions, descriptors) in enumerate(sets):
            positions = np.asarray(positions, np.float32)
            descriptors = np.asarray(descriptors, np.float32)
            n = positions.shape[0] if positions.ndim == 2 else -1
            if positions.ndim != 2 or positions.shape[1] != 2:
                raise ValueError(f"set {i}: positions have shape {positions.shape}, expected (n, 2)")
            if descriptors.shape != (n, self.model.descriptor_dim):
                raise ValueError(
                    f"set {i}: descriptors have shape {descriptors.shape}, expected ({n}, {self.model.descriptor_dim})"
                )
            if n == 0:
                raise ValueError(f"set {i} has no key-points; AirCode needs at least one per object")
            positions_list.append(positions)
            descriptors_list.append(descriptors)
            counts.append(n)
        with torch.inference_mode():
            # Packed (objects back to back), never padded: the inference model splits by counts.
            positions_all = torch.from_numpy(np.concatenate(positions_list)).to(self.device)
            descriptors_all = torch.from_numpy(np.concatenate(descriptors_list)).to(self.device)
            descriptor = self.inference_model.encode_packed(positions_all, descriptors_all, counts)
        return descriptor.float().cpu().numpy()

    def encode_objects(
        self,
        sets: list[tuple[np.ndarray, np.ndarray]],
        whole_frame: list[bool] | None = None,
        scale_sets: list[list[tuple[np.ndarray, np.ndarray]]] | None = None,
    ) -> np.ndarray:
        """Like ``encode_sets``, but the sets flagged in ``whole_frame`` (a region-less frame's
        kept key-points, positions normalised to the frame) get the pooled frame descriptor,
        whitened as whole frames when the weights carry a frame whitening.

        ``scale_sets[i]``: set i's key-point sets at its other image scales (``frame_scales`` or
        ``object_scales`` after the first; a scale with too few key-points left out); its
        descriptor is then the normalised sum of its descriptors at all its scales (a frame's
        each pooled as the frame is), before a frame's whitening."""
        flags = list(whole_frame or [False] * len(sets))
        if len(flags) != len(sets):
            raise ValueError(f"whole_frame has {len(flags)} flags for {len(sets)} sets")
        extra = list(scale_sets or [[] for _ in sets])
        if len(extra) != len(sets):
            raise ValueError(f"scale_sets has {len(extra)} entries for {len(sets)} sets")
        owners = [i for i, more in enumerate(extra) for _ in more]
        every = [*sets, *(s for more in extra for s in more)]
        parts, groups = frame_pooling_parts(every, flags + [flags[i] for i in owners], self.frame_pooling, self.min_keypoints)
        pooled = pool_descriptors(self.encode_sets(parts), groups)
        out = pool_with_extras(pooled[: len(sets)], pooled[len(sets) :], owners)
        frames = np.flatnonzero(np.asarray(flags, bool))
        if frames.size and self.model.frame_whitening_rank:
            # The weights' own whitening of whole frames (AirCode conf frame_whitening_rank), from
            # the inference copy, which holds its buffers as arrays already.
            out[frames] = self.inference_model.whiten_frames(out[frames])
        return out

    def frame_scale_sets(self, gray: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """A region-less frame's key-point sets at ``frame_scales`` after the first: detected on
        the resized frame, positions mapped back, cut and normalised as the frame itself is (the
        same in-frame test, the same cap on the strongest); a scale with fewer than
        ``min_keypoints`` is left out."""
        return self._sets_at_scales(gray, prepare_regions(None, *gray.shape)[:1], self.frame_scales, self.extractor,
                                    self.max_keypoints_per_object)[0]

    def object_scale_sets(
        self, gray: np.ndarray, specs: list[Any], others: list[list[list[float]]] | None = None,
    ) -> list[list[tuple[np.ndarray, np.ndarray]]]:
        """Each region's key-point sets at ``object_scales`` after the first (``object_extractor``'s
        key-points), cut as the region itself is (``others[i]``: the boxes region i shares out its
        overlaps with, ``box_ownership``); a scale where a region keeps fewer than ``min_keypoints``
        is left out of its sets."""
        return self._sets_at_scales(gray, specs, self.object_scales, self.object_extractor, self.object_max_keypoints, others)

    def _sets_at_scales(
        self, gray: np.ndarray, specs: list[Any], scales: tuple[float, ...], extractor: Any, cap: int,
        others: list[list[list[float]]] | None = None,
    ) -> list[list[tuple[np.ndarray, np.ndarray]]]:
        """Each of ``specs``' key-point sets at ``scales`` after the first: key-points detected once
        per scale on the resized frame, positions mapped back to its pixels, each region cut and
        normalised as at scale 1 (``_kept_keypoints``); fewer than ``min_keypoints`` -> left out."""
        out: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in specs]
        boxes = others if others is not None else [[] for _ in specs]
        for scale in scales[1:]:
            features = extract_at_scale(extractor, gray, scale)
            for sets, spec, near in zip(out, specs, boxes):
                inside = self._kept_keypoints(features, spec, cap, near)
                if inside.size >= self.min_keypoints:
                    sets.append((normalize_positions(features["keypoints"][inside], spec.bbox), features["descriptors"][inside]))
        return out

    def _kept_keypoints(
        self, features: dict[str, np.ndarray], spec: Any, cap: int, others: list[list[float]] | None = None,
    ) -> np.ndarray:
        """Indices of the key-points inside ``spec`` that a set keeps (regions.kept_keypoints): all of
        them, less those it shares out to ``others``, or the strongest ``cap`` when there are more."""
        return kept_keypoints(features, spec, cap, others, self.min_keypoints)

    def encode(self, image: np.ndarray, regions: list[Any] | None = None) -> EncodedFrame:
        """Encode the objects of one frame.

        image: (H, W) gray or (H, W, 3) RGB uint8. regions: wire Regions / dicts (see
        regions.py), None = the whole frame is one object (its descriptor pooled over boxes of the
        frame, see ``frame_pooling``). Regions that cannot be encoded are listed in ``skipped``
        with a reason; they never fail the frame.
        """
        gray = to_gray(image)
        height, width = gray.shape
        specs = prepare_regions(regions, height, width)
        # Regions are cut from the objects' key-points (object_keypoint_conf), a bare frame from its own.
        features = (self.extractor if regions is None else self.object_extractor)(gray)
        frame = EncodedFrame(width=int(width), height=int(height), num_keypoints=int(features["keypoints"].shape[0]))

        # The boxes each region shares out its overlaps with (none for a region-less frame).
        near = box_neighbours(specs) if regions is not None and self.box_ownership else [[] for _ in specs]
        pending = []
        sets = []
        for spec, others in zip(specs, near):
            if spec.skip_reason is not None:
                frame.skipped.append(SkippedRegion(spec.index, spec.skip_reason))
                continue
            inside = self._kept_keypoints(features, spec, self.max_keypoints_per_object if regions is None
                                          else self.object_max_keypoints, others)
            if inside.size < self.min_keypoints:
                frame.skipped.append(
                    SkippedRegion(
                        spec.index,
                        f"only {inside.size} key-points inside the region (minimum {self.min_keypoints})",
                    )
                )
                continue
            positions = normalize_positions(features["keypoints"][inside], spec.bbox)
            sets.append((positions, features["descriptors"][inside]))
            pending.append((spec, int(inside.size), others))

        scale_sets = None
        if regions is None and sets and len(self.frame_scales) > 1:
            scale_sets = [self.frame_scale_sets(gray)]
        elif regions is not None and sets and len(self.object_scales) > 1:
            scale_sets = self.object_scale_sets(gray, [spec for spec, _, _ in pending], [others for _, _, others in pending])
        descriptors = self.encode_objects(sets, [regions is None] * len(sets), scale_sets)
        if regions is not None and self.object_colour and len(descriptors):
            gains = grey_world_gains(image) if self.object_colour_grey_world else None
            colours = np.stack([colour_descriptor(image, region_pixels(spec.bbox, spec.mask, height, width), gains)
                                for spec, _, _ in pending])
            descriptors = fuse_colour(descriptors, colours, self.object_colour)
        for (spec, count, _), descriptor in zip(pending, descriptors):
            frame.objects.append(
                EncodedObject(
                    region_index=spec.index,
                    bbox=[float(v) for v in spec.bbox],
                    num_keypoints=count,
                    label=spec.label,
                    track_id=spec.track_id,
                    descriptor=descriptor.astype(np.float32),
                )
            )
        frame.skipped.sort(key=lambda s: s.region_index)
        return frame
