"""Plain dataclasses the store takes and returns, and their validation.

These are not wire models: the API layer converts ``aircode_schemas`` models to and
from them, so the database layout and the HTTP contract can change independently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np


class StoreError(Exception):
    """Base class of errors raised by the store."""


class StoreValidationError(StoreError, ValueError):
    """A record handed to the store is malformed; nothing was written."""


class StoreSchemaError(StoreError):
    """The database file cannot be used by this version (newer schema, other dim)."""


@dataclass(frozen=True)
class PoseRecord:
    """World-from-camera pose: position [x, y, z] metres, unit quaternion [qx, qy, qz, qw]."""

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]

    def as_columns(self) -> tuple[float, ...]:
        return (*self.position, *self.orientation)


@dataclass
class FrameRecord:
    """A frame to insert. ``timestamp`` None -> the store uses its clock at insert time."""

    robot_id: str
    map_id: str = "default"
    timestamp: float | None = None
    pose: PoseRecord | None = None
    width: int = 0
    height: int = 0


@dataclass
class ObjectRecord:
    """An encoded object to insert; ``descriptor`` is (dim,) float32, L2-normalised."""

    region_index: int
    bbox: Sequence[float]
    descriptor: np.ndarray
    num_keypoints: int = 0
    label: str | None = None
    track_id: int | None = None
    encoder_version: str = ""


@dataclass
class ObjectRow:
    """A stored object joined with the fields of its frame (no descriptor)."""

    object_id: int
    frame_id: int
    region_index: int
    bbox: tuple[float, float, float, float]
    num_keypoints: int
    label: str | None
    track_id: int | None
    encoder_version: str
    robot_id: str
    map_id: str
    timestamp: float
    pose: PoseRecord | None


@dataclass
class FrameRow:
    frame_id: int
    robot_id: str
    map_id: str
    timestamp: float
    pose: PoseRecord | None
    width: int
    height: int
    created_at: float
    objects: list[ObjectRow] = field(default_factory=list)


@dataclass(frozen=True)
class Hit:
    """One search result: a stored object and its cosine similarity to the query."""

    object_id: int
    score: float


@dataclass
class SearchFilters:
    """Restrictions applied inside the index search (not to a finished top-k).

    ``time_min`` / ``time_max`` are inclusive bounds on the frame timestamp.
    """

    map_id: str | None = None
    robot_id: str | None = None
    exclude_frame_ids: Sequence[int] | None = None
    time_min: float | None = None
    time_max: float | None = None
    # Maps the caller's API key may read (None = all). Empty tuple = nothing matches.
    map_ids: tuple[str, ...] | None = None
    # Weights ids whose descriptors may be returned (None = any). Descriptors of other
    # weights live in another space: their cosines to a query mean nothing.
    encoder_versions: tuple[str, ...] | None = None

    def is_empty(self) -> bool:
        return (
            self.map_id is None
            and self.map_ids is None
            and self.robot_id is None
            and not self.exclude_frame_ids
            and self.time_min is None
            and self.time_max is None
            and self.encoder_versions is None
        )


def _finite(values, what: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError) as exc:
        raise StoreValidationError(f"{what} must be numbers, got {values!r}") from exc
    if not all(math.isfinite(v) for v in out):
        raise StoreValidationError(f"{what} must be finite, got {out}")
    return out


def validate_frame(frame: FrameRecord) -> None:
    if not isinstance(frame, FrameRecord):
        raise StoreValidationError(f"expected FrameRecord, got {type(frame).__name__}")
    for name in ("robot_id", "map_id"):
        value = getattr(frame, name)
        if not isinstance(value, str) or not value:
            raise StoreValidationError(f"frame.{name} must be a non-empty string, got {value!r}")
    if frame.timestamp is not None:
        _finite([frame.timestamp], "frame.timestamp")
    for name in ("width", "height"):
        value = getattr(frame, name)
        if not isinstance(value, (int, np.integer)) or value < 0:
            raise StoreValidationError(f"frame.{name} must be an integer >= 0, got {value!r}")
    if frame.pose is not None:
        pose = frame.pose
        if not isinstance(pose, PoseRecord):
            raise StoreValidationError(f"frame.pose must be a PoseRecord, got {type(pose).__name__}")
        if len(pose.position) != 3 or len(pose.orientation) != 4:
            raise StoreValidationError(
                f"pose must have 3 position and 4 orientation values, got "
                f"{len(pose.position)} and {len(pose.orientation)}"
            )
        _finite(pose.position, "pose.position")
        _finite(pose.orientation, "pose.orientation")


def _check_values(obj: ObjectRecord, desc: np.ndarray, unit_norm_tol: float | None) -> None:
    if not np.isfinite(desc).all():
        raise StoreValidationError(f"object (region {obj.region_index}) descriptor has NaN/inf values")
    if unit_norm_tol is not None:
        norm = float(np.linalg.norm(desc.astype(np.float64)))
        # Scores are inner products read as cosines; a non-unit vector would silently
        # outrank everything (or nothing), so refuse it rather than store it.
        if abs(norm - 1.0) > unit_norm_tol:
            raise StoreValidationError(
                f"object (region {obj.region_index}) descriptor must be L2-normalised, its norm is {norm:.4g}"
            )


def validate_descriptors(objects: Sequence[ObjectRecord], descs: np.ndarray, unit_norm_tol: float | None) -> None:
    """The finite / unit-norm checks of ``validate_object`` for a stacked (n, dim) batch.

    One vectorised pass; on a failure the first bad object is re-checked alone so the
    error names it exactly as ``validate_object`` would.
    """
    if descs.shape[0] == 0:
        return
    bad = ~np.isfinite(descs).all(axis=1)
    if unit_norm_tol is not None:
        with np.errstate(invalid="ignore", over="ignore"):
            norms = np.sqrt(np.einsum("ij,ij->i", descs, descs, dtype=np.float64))
        bad |= ~(np.abs(norms - 1.0) <= unit_norm_tol)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        _check_values(objects[first], descs[first], unit_norm_tol)


def validate_object(
    obj: ObjectRecord, dim: int, unit_norm_tol: float | None, check_values: bool = True
) -> np.ndarray:
    """Check ``obj`` and return its descriptor as contiguous float32 (dim,).

    ``check_values=False`` skips the finite / unit-norm checks of the descriptor, for
    callers that run them on a whole batch at once (``validate_descriptors``).
    """
    if not isinstance(obj, ObjectRecord):
        raise StoreValidationError(f"expected ObjectRecord, got {type(obj).__name__}")
    desc = np.asarray(obj.descriptor)
    if desc.shape != (dim,):
        raise StoreValidationError(
            f"object (region {obj.region_index}) descriptor has shape {desc.shape}, expected ({dim},)"
        )
    if not (np.issubdtype(desc.dtype, np.floating) or np.issubdtype(desc.dtype, np.integer)):
        raise StoreValidationError(f"descriptor dtype must be numeric, got {desc.dtype}")
    desc = np.ascontiguousarray(desc, dtype=np.float32)
    if check_values:
        _check_values(obj, desc, unit_norm_tol)
    bbox = _finite(obj.bbox, "object.bbox")
    if len(bbox) != 4:
        raise StoreValidationError(f"object.bbox must have 4 values [x0, y0, x1, y1], got {len(bbox)}")
    if not isinstance(obj.region_index, (int, np.integer)) or obj.region_index < 0:
        raise StoreValidationError(f"object.region_index must be an integer >= 0, got {obj.region_index!r}")
    if not isinstance(obj.num_keypoints, (int, np.integer)) or obj.num_keypoints < 0:
        raise StoreValidationError(f"object.num_keypoints must be an integer >= 0, got {obj.num_keypoints!r}")
    if obj.label is not None and not isinstance(obj.label, str):
        raise StoreValidationError(f"object.label must be a string or None, got {type(obj.label).__name__}")
    if obj.track_id is not None and not isinstance(obj.track_id, (int, np.integer)):
        raise StoreValidationError(f"object.track_id must be an integer or None, got {obj.track_id!r}")
    if not isinstance(obj.encoder_version, str):
        raise StoreValidationError(
            f"object.encoder_version must be a string, got {type(obj.encoder_version).__name__}"
        )
    return desc
