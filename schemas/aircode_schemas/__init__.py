"""Wire models shared by the aircode-db server and its client SDK.

Only pydantic and the standard library are imported here, so the client stays light.
Models come in families: ``*Create`` / request models that a client sends, and
``*Public`` / response models that the server returns. None of them is a database row.
"""

from aircode_schemas.models import (
    DESCRIPTOR_DIM,
    DescriptorBatchMeta,
    DescriptorFrame,
    DescriptorsAdded,
    DescriptorSearchRequest,
    DescriptorSearchResult,
    ErrorBody,
    ErrorDetail,
    FrameCreate,
    FrameCreated,
    FramePublic,
    Health,
    Match,
    MatchedPair,
    ObjectCreated,
    ObjectPublic,
    ObjectQueryResult,
    Pose,
    QueryObjectsRequest,
    QueryObjectsResult,
    Region,
    RelocalizationCandidate,
    RelocalizeRequest,
    RelocalizeResult,
    SkippedRegion,
    Stats,
)

__all__ = [
    "DESCRIPTOR_DIM",
    "DescriptorBatchMeta",
    "DescriptorFrame",
    "DescriptorsAdded",
    "DescriptorSearchRequest",
    "DescriptorSearchResult",
    "ErrorBody",
    "ErrorDetail",
    "FrameCreate",
    "FrameCreated",
    "FramePublic",
    "Health",
    "Match",
    "MatchedPair",
    "ObjectCreated",
    "ObjectPublic",
    "ObjectQueryResult",
    "Pose",
    "QueryObjectsRequest",
    "QueryObjectsResult",
    "Region",
    "RelocalizationCandidate",
    "RelocalizeRequest",
    "RelocalizeResult",
    "SkippedRegion",
    "Stats",
]
