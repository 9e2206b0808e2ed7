"""Vector indexes over L2-normalised object descriptors (inner product = cosine).

Every index keys vectors by the SQLite ``object_id`` (int64) and is *derived* data: the
store can always rebuild it from the descriptor BLOBs, so an index only has to be fast
and consistent with itself, never durable on its own.

Interface (shared by every kind, see ``BaseIndex``)::

    add(ids (n,) int64, vectors (n, dim) float32)
    remove(ids) -> number removed
    search(queries (m, dim), k, allowed_ids=None, excluded_ids=None)
        -> scores (m, k) float32 (-inf where empty), ids (m, k) int64 (-1 where empty)
    __len__, ids(), reconstruct(ids), save(path), load(path) (classmethod), kind, dim

Filtering happens *inside* the search (faiss ``IDSelector`` / a numpy mask), never by
cutting down a finished top-k, so ``k`` results come back whenever ``k`` vectors are
allowed. ``make_index(kind, dim)`` is the single factory; an approximate index
(HNSW, IVF-PQ + exact re-ranking) registers itself in ``INDEX_KINDS`` and the store
does not change.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import ClassVar

import numpy as np

EMPTY_ID = -1
EMPTY_SCORE = float("-inf")


def _faiss():
    # Imported on first use so that NumpyIndex (and tests of it) work without faiss.
    import faiss

    return faiss


def _as_ids(ids, what: str = "ids") -> np.ndarray:
    arr = np.asarray(ids)
    if arr.ndim != 1:
        raise ValueError(f"{what} must have shape (n,), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{what} must be integers, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.int64)


def _as_vectors(vectors, dim: int, what: str = "vectors") -> np.ndarray:
    arr = np.asarray(vectors)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{what} must have shape (n, {dim}), got {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} contain NaN or infinite values")
    return arr


def atomic_write(path: str | os.PathLike, write) -> None:
    """Write a file so that a crash leaves either the old or the new one; ``write(fh)``
    writes (or streams) the content.

    temp file in the same directory -> fsync -> os.replace -> fsync of the directory
    (the rename itself is only durable once the directory entry is flushed).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def atomic_write_bytes(path: str | os.PathLike, data: bytes | memoryview) -> None:
    """:func:`atomic_write` of a buffer already in memory."""
    atomic_write(path, lambda fh: fh.write(data))


def _fsync_dir(directory: Path) -> None:
    try:
        dir_fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


class BaseIndex:
    """Common argument checking; subclasses implement the ``_``-prefixed methods."""

    kind: ClassVar[str] = "base"
    # The store saves an index as data_dir / ("index" + file_suffix).
    file_suffix: ClassVar[str] = ".idx"
    # exact: scores are the float32 inner products (the store re-ranks otherwise).
    exact: ClassVar[bool] = True
    # _search takes allowed_mask itself (else BaseIndex turns the mask into ids).
    supports_mask: ClassVar[bool] = False
    # None: reconstruct() returns the stored float32 vector; a float: only a code whose
    # cosine to the stored vector is at least this (the store's spot check uses it).
    reconstruct_min_cos: ClassVar[float | None] = None
    # Deleted vectors still held (approximate kinds compact them later); exact kinds hold none.
    tombstones: ClassVar[int] = 0
    # True while an index is rebuilding itself in the background (AutoIndex's IVF switch).
    switching: ClassVar[bool] = False

    def __init__(self, dim: int):
        if int(dim) <= 0:
            raise ValueError(f"dim must be positive, got {dim}")
        self.dim = int(dim)

    # -- mutation -------------------------------------------------------------------
    def add(self, ids, vectors) -> None:
        ids = _as_ids(ids)
        vectors = _as_vectors(vectors, self.dim)
        if vectors.shape[0] != ids.shape[0]:
            raise ValueError(
                f"ids and vectors disagree: ids has shape {ids.shape}, vectors {vectors.shape}"
            )
        if ids.size == 0:
            return
        if (ids < 0).any():
            raise ValueError("ids must be non-negative (-1 marks an empty result slot)")
        if np.unique(ids).size != ids.size:
            raise ValueError("ids contain duplicates")
        present = self._contains(ids)
        if present.any():
            raise ValueError(f"ids already in the index: {ids[present][:10].tolist()}")
        self._add(ids, vectors)

    def remove(self, ids) -> int:
        ids = _as_ids(ids)
        if ids.size == 0:
            return 0
        return int(self._remove(np.unique(ids)))

    # -- queries --------------------------------------------------------------------
    def search(self, queries, k: int, allowed_ids=None, excluded_ids=None, allowed_mask=None):
        """Top-``k`` by inner product among the allowed vectors.

        ``allowed_ids``: only these ids may be returned (None = all); ``excluded_ids``:
        these may not (applied after ``allowed_ids``); ``allowed_mask``: bool array over
        ids, id i may be returned only if ``i < len(mask) and mask[i]`` (cheap for large
        allowed sets: no sorting or hashing of ids). Returns ``(scores, ids)`` both of
        shape (m, k); unused slots hold ``-inf`` / ``-1``. Rows are best first, equal
        scores in ascending id order where the backend allows it (numpy does; faiss
        flat does for exact ties in practice).
        """
        queries = _as_vectors(queries, self.dim, "queries")
        k = int(k)
        if k <= 0:
            raise ValueError(f"k must be >= 1, got {k}")
        m = queries.shape[0]
        scores = np.full((m, k), EMPTY_SCORE, dtype=np.float32)
        out_ids = np.full((m, k), EMPTY_ID, dtype=np.int64)
        if allowed_ids is not None:
            allowed_ids = np.unique(_as_ids(allowed_ids, "allowed_ids"))
            if allowed_ids.size == 0:
                return scores, out_ids
        if excluded_ids is not None:
            excluded_ids = np.unique(_as_ids(excluded_ids, "excluded_ids"))
            if allowed_ids is not None:
                allowed_ids = np.setdiff1d(allowed_ids, excluded_ids, assume_unique=True)
                excluded_ids = None
                if allowed_ids.size == 0:
                    return scores, out_ids
            elif excluded_ids.size == 0:
                excluded_ids = None
        if allowed_mask is not None:
            allowed_mask = np.asarray(allowed_mask)
            if allowed_mask.ndim != 1 or allowed_mask.dtype != bool:
                raise ValueError(f"allowed_mask must be a bool array of shape (n,), got {allowed_mask.dtype} {allowed_mask.shape}")
            if not self.supports_mask:
                mask_ids = np.flatnonzero(allowed_mask).astype(np.int64)
                if allowed_ids is not None:
                    allowed_ids = np.intersect1d(allowed_ids, mask_ids, assume_unique=True)
                else:
                    allowed_ids = mask_ids
                    if excluded_ids is not None:
                        allowed_ids = np.setdiff1d(allowed_ids, excluded_ids, assume_unique=True)
                        excluded_ids = None
                allowed_mask = None
                if allowed_ids.size == 0:
                    return scores, out_ids
            elif not allowed_mask.any():
                return scores, out_ids
        if m == 0 or len(self) == 0:
            return scores, out_ids
        if allowed_mask is not None:
            s, i = self._search(queries, k, allowed_ids, excluded_ids, allowed_mask=allowed_mask)
        else:
            s, i = self._search(queries, k, allowed_ids, excluded_ids)
        kk = s.shape[1]
        scores[:, :kk] = s
        out_ids[:, :kk] = i
        empty = out_ids < 0
        scores[empty] = EMPTY_SCORE
        out_ids[empty] = EMPTY_ID
        return scores, out_ids

    def reconstruct(self, ids) -> np.ndarray:
        """Stored vectors for ``ids`` (n, dim); raises KeyError for an unknown id."""
        ids = _as_ids(ids)
        if ids.size == 0:
            return np.zeros((0, self.dim), dtype=np.float32)
        missing = ~self._contains(ids)
        if missing.any():
            raise KeyError(f"ids not in the index: {ids[missing][:10].tolist()}")
        return self._reconstruct(ids)

    def __contains__(self, object_id) -> bool:
        return bool(self._contains(np.asarray([object_id], dtype=np.int64))[0])

    # -- persistence ----------------------------------------------------------------
    def save(self, path) -> None:
        atomic_write_bytes(path, self._serialize())

    @classmethod
    def load(cls, path):
        with open(path, "rb") as fh:
            data = fh.read()
        return cls._deserialize(data)

    # -- to implement ---------------------------------------------------------------
    def __len__(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def ids(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _contains(self, ids: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _add(self, ids, vectors):  # pragma: no cover - abstract
        raise NotImplementedError

    def _remove(self, ids) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def _search(self, queries, k, allowed_ids, excluded_ids):  # pragma: no cover
        raise NotImplementedError

    def _reconstruct(self, ids) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _serialize(self) -> bytes:  # pragma: no cover - abstract
        raise NotImplementedError

    @classmethod
    def _deserialize(cls, data: bytes):  # pragma: no cover - abstract
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(dim={self.dim}, size={len(self)})"


class NumpyIndex(BaseIndex):
    """Brute-force reference index: one matrix product per search.

    Kept behind the same interface as FAISS so tests can assert both return the same
    ids on seeded data, and so the store runs where faiss is not installed.
    """

    kind = "numpy"
    file_suffix = ".npidx"
    _MAGIC = b"AIRCODE-NPIDX-1\n"

    def __init__(self, dim: int):
        super().__init__(dim)
        self._ids = np.zeros((0,), dtype=np.int64)
        self._vectors = np.zeros((0, self.dim), dtype=np.float32)
        self._pos: dict[int, int] = {}

    def __len__(self) -> int:
        return int(self._ids.shape[0])

    def ids(self) -> np.ndarray:
        return self._ids.copy()

    def _contains(self, ids):
        pos = self._pos
        return np.fromiter((int(i) in pos for i in ids), dtype=bool, count=ids.size)

    def _reindex(self):
        self._pos = {int(i): p for p, i in enumerate(self._ids)}

    def _add(self, ids, vectors):
        start = len(self)
        self._ids = np.concatenate([self._ids, ids])
        self._vectors = np.concatenate([self._vectors, vectors])
        for p, i in enumerate(ids.tolist(), start=start):
            self._pos[i] = p

    def _remove(self, ids):
        drop = np.isin(self._ids, ids)
        n = int(drop.sum())
        if n:
            keep = ~drop
            self._ids = self._ids[keep]
            self._vectors = self._vectors[keep]
            self._reindex()
        return n

    supports_mask = True

    def _search(self, queries, k, allowed_ids, excluded_ids, allowed_mask=None):
        if allowed_ids is not None:
            mask = np.isin(self._ids, allowed_ids)
        else:
            mask = np.ones(len(self), dtype=bool)
        if allowed_mask is not None:
            inside = self._ids < allowed_mask.size
            mask &= inside
            mask[inside] &= allowed_mask[self._ids[inside]]
        if excluded_ids is not None:
            mask &= ~np.isin(self._ids, excluded_ids)
        cand = np.flatnonzero(mask)
        m = queries.shape[0]
        kk = min(k, cand.size)
        if kk == 0:
            return np.zeros((m, 0), np.float32), np.zeros((m, 0), np.int64)
        cand_ids = self._ids[cand]
        # Score against everything and pick columns: copying (m, n) scores is far cheaper
        # than gathering (n, dim) vectors when most of the index is allowed.
        if cand.size == len(self):
            sims = queries @ self._vectors.T
        elif cand.size * 4 > len(self):
            sims = (queries @ self._vectors.T)[:, cand]
        else:
            sims = queries @ self._vectors[cand].T  # (m, n_cand)
        out_s = np.empty((m, kk), np.float32)
        out_i = np.empty((m, kk), np.int64)
        for r in range(m):
            row = sims[r]
            if kk < row.size:
                # Partition first (O(n)), but keep every candidate tied with the k-th
                # score so the id tie-break below sees all of them.
                kth = np.partition(row, row.size - kk)[row.size - kk]
                sel = np.flatnonzero(row >= kth)
            else:
                sel = np.arange(row.size)
            # Score descending, then id ascending: ties are deterministic.
            order = sel[np.lexsort((cand_ids[sel], -row[sel]))][:kk]
            out_s[r] = row[order]
            out_i[r] = cand_ids[order]
        return out_s, out_i

    def _reconstruct(self, ids):
        return self._vectors[[self._pos[int(i)] for i in ids]].copy()

    def _serialize(self) -> bytes:
        import io

        buf = io.BytesIO()
        buf.write(self._MAGIC)
        np.savez(buf, dim=np.int64(self.dim), ids=self._ids, vectors=self._vectors)
        return buf.getvalue()

    @classmethod
    def _deserialize(cls, data: bytes):
        import io

        if not data.startswith(cls._MAGIC):
            raise ValueError("not a NumpyIndex file")
        with np.load(io.BytesIO(data[len(cls._MAGIC):]), allow_pickle=False) as z:
            index = cls(int(z["dim"]))
            ids, vectors = z["ids"], z["vectors"]
        if ids.ndim != 1 or vectors.shape != (ids.shape[0], index.dim):
            raise ValueError(
                f"corrupt NumpyIndex file: ids {ids.shape}, vectors {vectors.shape}, dim {index.dim}"
            )
        index.add(ids, vectors)
        return index


class FaissFlatIndex(BaseIndex):
    """Exact inner-product search: ``IndexIDMap2(IndexFlatIP(dim))``, ids = object ids.

    IDMap2 (not IDMap) so vectors can be reconstructed by id, which the store uses to
    spot-check a loaded index file against SQLite.
    """

    kind = "flat"
    file_suffix = ".faiss"

    def __init__(self, dim: int, _index=None):
        super().__init__(dim)
        faiss = _faiss()
        if _index is None:
            _index = faiss.IndexIDMap2(faiss.IndexFlatIP(self.dim))
        self._index = _index
        # A Python mirror of the id set: O(1) membership for duplicate checks without
        # copying faiss' id_map on every add.
        self._idset: set[int] = set(faiss.vector_to_array(_index.id_map).tolist())

    def __len__(self) -> int:
        return int(self._index.ntotal)

    def ids(self) -> np.ndarray:
        return _faiss().vector_to_array(self._index.id_map).astype(np.int64)

    def _contains(self, ids):
        s = self._idset
        return np.fromiter((int(i) in s for i in ids), dtype=bool, count=ids.size)

    def _add(self, ids, vectors):
        self._index.add_with_ids(vectors, ids)
        self._idset.update(ids.tolist())

    def _remove(self, ids):
        faiss = _faiss()
        present = ids[self._contains(ids)]
        if present.size == 0:
            return 0
        n = int(self._index.remove_ids(faiss.IDSelectorBatch(present)))
        self._idset.difference_update(present.tolist())
        return n

    supports_mask = True

    def _search(self, queries, k, allowed_ids, excluded_ids, allowed_mask=None):
        faiss = _faiss()
        params = None
        if allowed_mask is not None:
            mask = allowed_mask
            if allowed_ids is not None or excluded_ids is not None:
                mask = allowed_mask.copy()
            if allowed_ids is not None:
                keep = np.zeros_like(mask)
                keep[allowed_ids[allowed_ids < mask.size]] = True
                mask &= keep
            if excluded_ids is not None:
                mask[excluded_ids[excluded_ids < mask.size]] = False
            n_allowed = int(np.count_nonzero(mask))
            if n_allowed == 0:
                m = queries.shape[0]
                return np.zeros((m, 0), np.float32), np.zeros((m, 0), np.int64)
            packed = np.packbits(mask, bitorder="little")
            sel = faiss.IDSelectorBitmap(int(mask.size), faiss.swig_ptr(packed))
            params = faiss.SearchParameters(sel=sel)
            k = min(k, n_allowed)
            scores, ids = self._index.search(queries, min(k, len(self)), params=params)
            del packed  # kept alive until the search returned (the selector points at it)
            return scores, ids
        if allowed_ids is not None:
            # IDSelectorBatch copies the ids into a hash set, so the array may go away.
            params = faiss.SearchParameters(sel=faiss.IDSelectorBatch(allowed_ids))
            k = min(k, int(allowed_ids.size))
        elif excluded_ids is not None:
            inner = faiss.IDSelectorBatch(excluded_ids)
            sel = faiss.IDSelectorNot(inner)
            sel._keep_inner = inner  # the Not selector does not own its argument
            params = faiss.SearchParameters(sel=sel)
        k = min(k, len(self))
        scores, ids = self._index.search(queries, k, params=params)
        return scores, ids

    def _reconstruct(self, ids):
        return self._index.reconstruct_batch(ids)

    def _serialize(self) -> bytes:
        return _faiss().serialize_index(self._index).tobytes()

    @classmethod
    def _deserialize(cls, data: bytes):
        faiss = _faiss()
        # deserialize_index already returns the concrete (downcast) type and owns the C++
        # object; wrapping it again with downcast_index would drop that ownership.
        raw = faiss.deserialize_index(np.frombuffer(data, dtype=np.uint8))
        if not isinstance(raw, faiss.IndexIDMap2):
            raise ValueError(f"expected an IndexIDMap2 file, got {type(raw).__name__}")
        inner = faiss.downcast_index(raw.index)
        if not isinstance(inner, faiss.IndexFlatIP):
            raise ValueError(f"expected IndexFlatIP inside the id map, got {type(inner).__name__}")
        return cls(int(raw.d), _index=raw)


INDEX_KINDS: dict[str, type[BaseIndex]] = {
    NumpyIndex.kind: NumpyIndex,
    FaissFlatIndex.kind: FaissFlatIndex,
}

# The approximate kinds subclass BaseIndex, so they are imported after it exists.
from .ann import AutoIndex, IVFIndex  # noqa: E402

INDEX_KINDS[IVFIndex.kind] = IVFIndex
INDEX_KINDS[AutoIndex.kind] = AutoIndex


def make_index(kind: str, dim: int, **options) -> BaseIndex:
    """An empty index of ``kind`` (one of ``INDEX_KINDS``) for ``dim``-d vectors.

    ``options``: the kind's ``default_conf`` keys (only kinds that have one take any).
    """
    try:
        cls = INDEX_KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown index kind {kind!r}; known: {sorted(INDEX_KINDS)}") from None
    return cls(dim, **options) if options else cls(dim)


def load_index(kind: str, path, dim: int, **options) -> BaseIndex:
    """Load an index file written by ``save``; raises ValueError when kind or dim differ.

    ``options`` override the saved search-time settings of kinds that have a conf.
    """
    try:
        cls = INDEX_KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown index kind {kind!r}; known: {sorted(INDEX_KINDS)}") from None
    index = cls.load(path, **options) if options else cls.load(path)
    if index.dim != dim:
        raise ValueError(f"index file {path} has dim {index.dim}, expected {dim}")
    return index
