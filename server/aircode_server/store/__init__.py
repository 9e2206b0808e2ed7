"""Object store: SQLite rows (source of truth) + a derived vector index. No torch here."""

from .index import INDEX_KINDS, BaseIndex, FaissFlatIndex, NumpyIndex, load_index, make_index
from .records import (
    FrameRecord,
    FrameRow,
    Hit,
    ObjectRecord,
    ObjectRow,
    PoseRecord,
    SearchFilters,
    StoreError,
    StoreSchemaError,
    StoreValidationError,
)
from .store import Store

__all__ = [
    "INDEX_KINDS",
    "BaseIndex",
    "FaissFlatIndex",
    "NumpyIndex",
    "load_index",
    "make_index",
    "FrameRecord",
    "FrameRow",
    "Hit",
    "ObjectRecord",
    "ObjectRow",
    "PoseRecord",
    "SearchFilters",
    "Store",
    "StoreError",
    "StoreSchemaError",
    "StoreValidationError",
]
