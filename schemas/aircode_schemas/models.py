"""Pydantic v2 wire models for the aircode-db HTTP API.

Conventions
-----------
* Poses are world-from-camera: ``position`` ``[x, y, z]`` in metres and a unit quaternion
  ``orientation`` ``[qx, qy, qz, qw]`` (ROS / TUM order).
* Boxes are ``[x0, y0, x1, y1]`` in pixels of the posted image, x to the right, y down.
* Timestamps are seconds (float), normally Unix time of the capture.
* Scores are cosine similarities of L2-normalised AirCode descriptors, in [-1, 1].
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

DESCRIPTOR_DIM = 2048

# Identifiers for maps and robots: short, URL- and log-safe.
IDENTIFIER_PATTERN = r"^[A-Za-z0-9_.:\-]+$"
IDENTIFIER_MAX_LENGTH = 128
Identifier = Annotated[
    str, Field(min_length=1, max_length=IDENTIFIER_MAX_LENGTH, pattern=IDENTIFIER_PATTERN)
]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Public(BaseModel):
    # Responses may gain fields in later versions; old clients must keep working.
    model_config = ConfigDict(extra="ignore")


def _check_finite(values: list[float], what: str) -> list[float]:
    for v in values:
        if not math.isfinite(v):
            raise ValueError(f"{what} must contain only finite numbers, got {values}")
    return values


class Pose(_Model):
    """World-from-camera pose."""

    position: list[float] = Field(..., min_length=3, max_length=3, description="[x, y, z] in metres")
    orientation: list[float] = Field(
        ..., min_length=4, max_length=4, description="unit quaternion [qx, qy, qz, qw]"
    )

    @field_validator("position")
    @classmethod
    def _finite_position(cls, v: list[float]) -> list[float]:
        return _check_finite(v, "pose.position")

    @field_validator("orientation")
    @classmethod
    def _unit_quaternion(cls, v: list[float]) -> list[float]:
        _check_finite(v, "pose.orientation")
        norm = math.sqrt(sum(x * x for x in v))
        # Robots send float32 quaternions; accept small drift and renormalise.
        if abs(norm - 1.0) > 1e-2:
            raise ValueError(f"pose.orientation must be a unit quaternion [qx, qy, qz, qw], its norm is {norm:.4g}")
        return [x / norm for x in v]


class Region(_Model):
    """An object region in the posted image: a box or a polygon (exactly one)."""

    bbox: list[float] | None = Field(
        None, min_length=4, max_length=4, description="[x0, y0, x1, y1] in pixels"
    )
    polygon: list[list[float]] | None = Field(
        None, min_length=3, description="[[x, y], ...] in pixels, at least 3 vertices"
    )
    label: str | None = Field(None, max_length=128)
    track_id: int | None = None

    @field_validator("bbox")
    @classmethod
    def _check_bbox(cls, v: list[float] | None) -> list[float] | None:
        if v is None:
            return v
        _check_finite(v, "bbox")
        if not (v[2] > v[0] and v[3] > v[1]):
            raise ValueError(f"bbox must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0, got {v}")
        return v

    @field_validator("polygon")
    @classmethod
    def _check_polygon(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        if v is None:
            return v
        for p in v:
            if len(p) != 2:
                raise ValueError(f"polygon vertices must be [x, y] pairs, got {p}")
            _check_finite(p, "polygon")
        return v

    @model_validator(mode="after")
    def _exactly_one(self) -> Region:
        if (self.bbox is None) == (self.polygon is None):
            raise ValueError("a region needs exactly one of 'bbox' or 'polygon'")
        return self


class FrameCreate(_Model):
    """The ``metadata`` part of ``POST /v1/frames``."""

    robot_id: Identifier
    map_id: Identifier = "default"
    timestamp: float | None = Field(None, description="capture time in seconds; server time if omitted")
    pose: Pose | None = None
    regions: list[Region] | None = Field(
        None, description="object regions; omitted or null = the whole frame is one region"
    )

    @field_validator("timestamp")
    @classmethod
    def _finite_timestamp(cls, v: float | None) -> float | None:
        if v is not None and not math.isfinite(v):
            raise ValueError("timestamp must be a finite number of seconds")
        return v


class _FrameFilters(_Model):
    map_id: Identifier | None = None
    robot_id: Identifier | None = None
    time_min: float | None = Field(None, description="only frames with timestamp >= time_min")
    time_max: float | None = Field(None, description="only frames with timestamp <= time_max")


class _QueryFilters(_FrameFilters):
    exclude_frame_ids: list[int] | None = None


class QueryObjectsRequest(_QueryFilters):
    """The ``metadata`` part of ``POST /v1/query/objects`` (revisit)."""

    regions: list[Region] | None = None
    k: int = Field(5, ge=1)
    min_score: float | None = Field(None, ge=-1.0, le=1.0, description="server default if omitted")


class RelocalizeRequest(_QueryFilters):
    """The ``metadata`` part of ``POST /v1/relocalize``."""

    regions: list[Region] | None = None
    top_n: int = Field(5, ge=1)
    min_score: float | None = Field(
        None,
        ge=-1.0,
        le=1.0,
        description="server default if omitted: the objects' match threshold when regions are sent, "
        "AIRCODE_FRAME_MIN_SCORE (-1: rank, no threshold) for a frame sent without regions",
    )


class ObjectCreated(_Public):
    object_id: int
    region_index: int
    bbox: list[float]
    num_keypoints: int
    label: str | None = None
    track_id: int | None = None


class SkippedRegion(_Public):
    region_index: int
    reason: str


class FrameCreated(_Public):
    frame_id: int
    objects: list[ObjectCreated]
    skipped: list[SkippedRegion]


class ObjectPublic(_Public):
    object_id: int
    region_index: int
    bbox: list[float]
    num_keypoints: int
    label: str | None = None
    track_id: int | None = None
    encoder_version: str


class _FrameFields(_Public):
    frame_id: int
    robot_id: str
    map_id: str
    timestamp: float
    pose: Pose | None = None
    width: int
    height: int
    created_at: float


class FramePublic(_FrameFields):
    objects: list[ObjectPublic]


class FrameListQuery(_FrameFilters):
    """The query of ``GET /v1/frames``: frames in id order, a page at a time."""

    after: int = Field(0, ge=0, le=2**63 - 1, description="only frames with a larger id: the previous page's next_after")
    limit: int = Field(100, ge=1, le=1000, description="most frames on the page")


class FrameSummary(_FrameFields):
    num_objects: int


class FramePage(_Public):
    frames: list[FrameSummary]
    # pass as ``after`` for the next page; None = this was the last page
    next_after: int | None = None


class MapDeleted(_Public):
    map_id: str
    frames_deleted: int
    objects_deleted: int


class Match(_Public):
    object_id: int
    frame_id: int
    robot_id: str
    map_id: str
    score: float
    bbox: list[float]
    label: str | None = None
    track_id: int | None = None
    pose: Pose | None = None
    timestamp: float


class ObjectQueryResult(_Public):
    region_index: int
    bbox: list[float]
    num_keypoints: int
    matches: list[Match]


class QueryObjectsResult(_Public):
    objects: list[ObjectQueryResult]
    skipped: list[SkippedRegion] = []


class MatchedPair(_Public):
    region_index: int
    object_id: int
    score: float


class RelocalizationCandidate(_Public):
    frame_id: int
    score: float
    robot_id: str
    map_id: str
    pose: Pose | None = None
    timestamp: float
    pairs: list[MatchedPair]


class RelocalizeResult(_Public):
    candidates: list[RelocalizationCandidate]
    skipped: list[SkippedRegion] = []


class DescriptorFrame(_Model):
    """One frame of a bulk descriptor upload; ``regions[i]`` belongs to descriptor row i of the frame."""

    robot_id: Identifier
    map_id: Identifier = "default"
    timestamp: float | None = None
    pose: Pose | None = None
    width: int = Field(0, ge=0)
    height: int = Field(0, ge=0)
    regions: list[Region] = Field(..., min_length=1, description="one region per descriptor row")
    num_keypoints: list[int] | None = None


class DescriptorBatchMeta(_Model):
    """The ``metadata`` part of ``POST /v1/descriptors``.

    The ``descriptors`` part is an ``.npy`` float32 array of shape (total regions, 2048);
    rows are taken in order, frame by frame.
    """

    frames: list[DescriptorFrame] = Field(..., min_length=1)
    encoder_version: str | None = Field(
        None, description="must be the server's object_encoder or its frame_encoder (/healthz) if given"
    )


class DescriptorsAdded(_Public):
    frames: list[FrameCreated]


class DescriptorSearchRequest(_QueryFilters):
    """The ``metadata`` part of ``POST /v1/descriptors/search``."""

    k: int = Field(5, ge=1)
    min_score: float | None = Field(None, ge=-1.0, le=1.0)


class DescriptorSearchResult(_Public):
    results: list[list[Match]]


class Health(_Public):
    status: Literal["ok"] = "ok"
    weights: str
    # the encoder_version of a frame posted without regions: ``weights`` plus how such frames
    # are described (image scales, pooling boxes; AIRCODE_FRAME_SCALES / AIRCODE_FRAME_POOLING)
    frame_encoder: str | None = None
    # the encoder_version of an object (a region a client sends): ``weights``, plus its image
    # scales (AIRCODE_OBJECT_SCALES) when objects are described at more than their own
    object_encoder: str | None = None
    # the default min_score of revisit queries and of relocalization with regions (AIRCODE_MIN_SCORE,
    # else the weights card's validated threshold for the served object scales), and of
    # relocalization without regions (AIRCODE_FRAME_MIN_SCORE; -1 = rank with no threshold)
    min_score: float | None = None
    frame_min_score: float | None = None
    keypoints: str
    objects: int
    model_card: dict | None = None
    # stored objects whose descriptors other encoders made (neither ``object_encoder`` nor
    # ``frame_encoder``): their scores against this server's queries mean nothing; re-ingest
    # their frames
    objects_other_encoders: int = 0


class IndexOpenStatus(_Public):
    """What the store did with the index file when it opened."""

    action: str  # created | loaded | repaired | rebuilt
    reason: str | None = None  # why it was repaired or rebuilt
    added: int = 0  # vectors added from SQLite
    removed: int = 0  # stale vectors dropped


class Stats(_Public):
    maps: int
    frames: int
    objects: int
    index_size: int
    index_type: str
    per_map: dict[str, dict[str, int]] = {}
    index_active: str | None = None  # the index answering now (flat | ivf)
    index_memory_bytes: int | None = None
    filter_memory_bytes: int | None = None
    index_switching: bool = False  # auto: an IVF is being trained in the background
    index_tombstones: int = 0  # deleted vectors not yet compacted away
    index_status: IndexOpenStatus | None = None
    per_encoder: dict[str, int] = {}  # objects per encoder (weights id) that made their descriptors


class ErrorDetail(_Public):
    code: str
    message: str
    details: list | dict | None = None


class ErrorBody(_Public):
    error: ErrorDetail
