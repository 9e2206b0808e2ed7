"""Key-point extractors: one call per frame, gray uint8 image in, key-points + descriptors out.

Every extractor is called as ``extractor(gray)`` with ``gray`` a (H, W) uint8 array and returns
    keypoints:   (N, 2) float32 [x, y] pixels (pixel centres at integer coordinates)
    descriptors: (N, descriptor_dim) float32, L2-normalised rows
    scores:      (N,) float32, larger = stronger; rows are sorted by descending score
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from .errors import WeightsError

# Descriptor size of each backend; AirCode's N_p and the weights' compatibility check use it.
KEYPOINT_DIMS: dict[str, int] = {"sift": 128, "superpoint": 256}


class KeypointExtractor(Protocol):
    name: str
    descriptor_dim: int
    default_conf: dict[str, Any]
    conf: dict[str, Any]

    def __call__(self, gray: np.ndarray) -> dict[str, np.ndarray]: ...


def check_gray(gray: Any) -> np.ndarray:
    """Raise on anything but a (H, W) uint8 array; return it contiguous."""
    if not isinstance(gray, np.ndarray):
        raise TypeError(f"gray image must be a numpy array, got {type(gray).__name__}")
    if gray.ndim != 2:
        raise ValueError(f"gray image has shape {gray.shape}, expected (H, W)")
    if gray.dtype != np.uint8:
        raise ValueError(f"gray image has dtype {gray.dtype}, expected uint8")
    if gray.shape[0] < 8 or gray.shape[1] < 8:
        raise ValueError(f"gray image has shape {gray.shape}, expected H and W >= 8")
    return np.ascontiguousarray(gray)


def _merge_conf(default: dict[str, Any], conf: dict[str, Any], who: str, optional: dict[str, Any] | None = None) -> dict[str, Any]:
    unknown = set(conf) - set(default)
    if unknown:
        raise ValueError(f"unknown {who} conf keys {sorted(unknown)}; known: {sorted({**default, **(optional or {})})}")
    return {**default, **conf}


def _empty(dim: int) -> dict[str, np.ndarray]:
    return {
        "keypoints": np.zeros((0, 2), np.float32),
        "descriptors": np.zeros((0, dim), np.float32),
        "scores": np.zeros((0,), np.float32),
    }


class SiftExtractor:
    """OpenCV SIFT with RootSIFT descriptors (Arandjelovic & Zisserman 2012).

    RootSIFT = sqrt of the L1-normalised SIFT vector, so rows are non-negative with unit L2
    norm and their inner product is the Hellinger kernel, which matches SIFT better than L2.
    """

    name = "sift"
    descriptor_dim = KEYPOINT_DIMS["sift"]
    default_conf: dict[str, Any] = {
        "max_keypoints": 2048,  # strongest key-points (by detector response) kept per frame
        "contrast_threshold": 0.04,  # OpenCV default; lower finds more, weaker key-points
        "edge_threshold": 10.0,  # OpenCV default; rejects edge-like responses
        "sigma": 1.6,  # OpenCV default; Gaussian at octave 0
        "n_octave_layers": 3,  # OpenCV default
        "root_sift": True,  # False = plain L2-normalised SIFT (not what the weights are trained on)
    }
    # Settings taken besides default_conf, in ``conf`` only when set away from their default (so the
    # key-point caches and encoder names of the default conf stay what they were).
    optional_conf: dict[str, Any] = {
        # True = upright SIFT: every key-point's orientation 0 (the image's up is the world's up, a
        # gravity-aligned camera), the copies OpenCV makes of a point for its other orientations kept
        # once; descriptors are then not rotation invariant.
        "upright": False,
    }

    def __init__(self, **conf: Any):
        optional = {k: conf.pop(k) for k in list(conf) if k in self.optional_conf}
        self.conf = _merge_conf(self.default_conf, conf, "sift", self.optional_conf)
        for key, value in optional.items():
            if not isinstance(value, type(self.optional_conf[key])):
                raise ValueError(f"sift conf {key} must be a {type(self.optional_conf[key]).__name__}, got {value!r}")
            if value != self.optional_conf[key]:
                self.conf[key] = value
        # nfeatures=0: OpenCV's own cap can keep extra duplicate-orientation points; we cap below.
        self._sift = cv2.SIFT_create(
            nfeatures=0,
            nOctaveLayers=int(self.conf["n_octave_layers"]),
            contrastThreshold=float(self.conf["contrast_threshold"]),
            edgeThreshold=float(self.conf["edge_threshold"]),
            sigma=float(self.conf["sigma"]),
        )

    def __call__(self, gray: np.ndarray) -> dict[str, np.ndarray]:
        gray = check_gray(gray)
        if self.conf.get("upright"):
            cv_keypoints, descriptors = self._upright(gray)
        else:
            cv_keypoints, descriptors = self._sift.detectAndCompute(gray, None)
        if descriptors is None or len(cv_keypoints) == 0:
            return _empty(self.descriptor_dim)
        keypoints = np.array([k.pt for k in cv_keypoints], dtype=np.float32).reshape(-1, 2)
        scores = np.array([k.response for k in cv_keypoints], dtype=np.float32)
        # Stable sort: equal responses keep OpenCV's order, so results are reproducible.
        order = np.argsort(-scores, kind="stable")
        limit = int(self.conf["max_keypoints"])
        if limit >= 0:
            order = order[:limit]
        keypoints, scores = keypoints[order], scores[order]
        descriptors = descriptors[order].astype(np.float32)
        if self.conf["root_sift"]:
            descriptors /= np.maximum(descriptors.sum(axis=1, keepdims=True), 1e-12)
            descriptors = np.sqrt(descriptors)
        else:
            descriptors /= np.maximum(np.linalg.norm(descriptors, axis=1, keepdims=True), 1e-12)
        return {"keypoints": keypoints, "descriptors": descriptors.astype(np.float32), "scores": scores}

    def _upright(self, gray: np.ndarray) -> tuple[list, np.ndarray | None]:
        """Upright SIFT: the detector's key-points at orientation 0, one per place and scale."""
        seen: set[tuple] = set()
        upright = []
        for k in self._sift.detect(gray, None):
            place = (k.pt, k.size, k.octave)
            if place not in seen:  # the other orientations of a point are copies of it
                seen.add(place)
                upright.append(cv2.KeyPoint(k.pt[0], k.pt[1], k.size, 0.0, k.response, k.octave, k.class_id))
        if not upright:
            return [], None
        return self._sift.compute(gray, upright)


class SuperPointExtractor:
    """SuperPoint (our implementation) on CPU or GPU; needs a superpoint_v1.pth-layout state dict."""

    name = "superpoint"
    descriptor_dim = KEYPOINT_DIMS["superpoint"]
    default_conf: dict[str, Any] = {
        "weights_path": None,  # required: state dict with the superpoint_v1.pth key names
        "max_keypoints": 2048,  # strongest key-points (by detector probability) kept per frame
        "keypoint_threshold": 0.005,  # minimum detector probability
        "nms_radius": 4,  # pixels
        "remove_borders": 4,  # pixels
        "device": "cpu",  # torch device for the network
    }

    def __init__(self, **conf: Any):
        import torch

        from .superpoint import load_superpoint

        self.conf = _merge_conf(self.default_conf, conf, "superpoint")
        if self.conf["weights_path"] is None:
            raise WeightsError(
                "the 'superpoint' key-points need conf weights_path (a superpoint_v1.pth-layout state dict); "
                "none ships with aircode-db"
            )
        # A str (not Path) keeps conf JSON-serialisable for model cards and feature-cache keys.
        self.conf["weights_path"] = str(self.conf["weights_path"])
        self._torch = torch
        self.device = torch.device(self.conf["device"])
        self.model = load_superpoint(
            Path(self.conf["weights_path"]),
            max_keypoints=int(self.conf["max_keypoints"]),
            keypoint_threshold=float(self.conf["keypoint_threshold"]),
            nms_radius=int(self.conf["nms_radius"]),
            remove_borders=int(self.conf["remove_borders"]),
        ).to(self.device)
        if self.model.conf["descriptor_dim"] != self.descriptor_dim:
            raise ValueError(
                f"SuperPoint weights give {self.model.conf['descriptor_dim']}-d descriptors, expected {self.descriptor_dim}"
            )

    def __call__(self, gray: np.ndarray) -> dict[str, np.ndarray]:
        gray = check_gray(gray)
        torch = self._torch
        image = torch.from_numpy(gray).to(self.device, torch.float32).div_(255.0)[None, None]
        with torch.inference_mode():
            out = self.model({"image": image})
        keypoints = out["keypoints"][0].cpu().numpy().astype(np.float32)
        scores = out["scores"][0].cpu().numpy().astype(np.float32)
        descriptors = out["descriptors"][0].cpu().numpy().astype(np.float32)
        order = np.argsort(-scores, kind="stable")
        return {"keypoints": keypoints[order], "descriptors": descriptors[order], "scores": scores[order]}


def scale_factors(scale: Any) -> tuple[float, float]:
    """An image scale -> its (x, y) factors: a number s scales both sides (s, s); a pair (sx, sy)
    is a tilt, the image foreshortened along one axis as a view from the side foreshortens a place
    (affine simulation, as ASIFT)."""
    if isinstance(scale, (tuple, list)):
        if len(scale) != 2:
            raise ValueError(f"a tilted scale is a pair (sx, sy), got {scale!r}")
        return float(scale[0]), float(scale[1])
    return float(scale), float(scale)


def _factors_in_range(scale: Any) -> tuple[float, float]:
    """``scale``'s factors (scale_factors), each in (0, 1]; else ValueError."""
    sx, sy = scale_factors(scale)
    if not (0.0 < sx <= 1.0 and 0.0 < sy <= 1.0):
        raise ValueError(f"scale must lie in (0, 1], got {scale}")
    return sx, sy


def canonical_scale(scale: Any) -> Any:
    """An image scale as one value: a float, or a tilt (sx, sy) as a tuple of floats when its factors differ."""
    sx, sy = scale_factors(scale)
    return sx if sx == sy else (sx, sy)


def extract_at_scale(extractor: KeypointExtractor, gray: np.ndarray, scale: Any) -> dict[str, np.ndarray]:
    """The extractor's key-points of ``gray`` resized by ``scale`` (area interpolation), their
    positions mapped back to ``gray``'s pixels; scale 1 = ``extractor(gray)``; a pair (sx, sy)
    resizes the width by sx and the height by sy (scale_factors). Descriptors and scores are the
    resized image's. An image that would shrink below 8 pixels a side has none."""
    sx, sy = _factors_in_range(scale)
    if sx == sy == 1.0:
        return extractor(gray)
    gray = check_gray(gray)
    height, width = gray.shape
    size = (max(1, round(width * sx)), max(1, round(height * sy)))
    if min(size) < 8:
        return _empty(int(extractor.descriptor_dim))
    out = extractor(cv2.resize(gray, size, interpolation=cv2.INTER_AREA))
    keypoints = np.asarray(out["keypoints"], np.float32).copy()
    # Pixel centres: x_small + 0.5 = (x + 0.5) * size / width.
    keypoints[:, 0] = (keypoints[:, 0] + 0.5) * (width / size[0]) - 0.5
    keypoints[:, 1] = (keypoints[:, 1] + 0.5) * (height / size[1]) - 0.5
    return {**out, "keypoints": keypoints}


class ScaledExtractor:
    """An extractor that detects on the image resized by ``scale`` (extract_at_scale), with the
    scale in its ``conf`` so that key-point caches keyed by name and conf keep scales apart."""

    def __init__(self, base: KeypointExtractor, scale: Any):
        _factors_in_range(scale)
        self.base, self.scale = base, canonical_scale(scale)
        self.name, self.descriptor_dim = base.name, base.descriptor_dim
        self.default_conf = base.default_conf
        self.conf = dict(base.conf) if self.scale == 1.0 else {**base.conf, "image_scale": self.scale}

    def __call__(self, gray: np.ndarray) -> dict[str, np.ndarray]:
        return extract_at_scale(self.base, gray, self.scale)


_EXTRACTORS = {"sift": SiftExtractor, "superpoint": SuperPointExtractor}


def build_keypoint_extractor(name: str = "sift", **conf: Any) -> KeypointExtractor:
    """Build the named extractor ("sift" or "superpoint") with conf overriding its default_conf."""
    try:
        cls = _EXTRACTORS[name]
    except KeyError:
        raise ValueError(f"unknown key-points backend {name!r}; known: {sorted(_EXTRACTORS)}") from None
    return cls(**conf)
