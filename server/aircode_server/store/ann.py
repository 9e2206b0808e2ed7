"""Approximate indexes for large stores: IVF with 8-bit scalar-quantised codes, and
``auto`` (exact flat while small, IVF above a threshold, switched in the background).

Why IVF-SQ8 (``IndexIVFScalarQuantizer``, QT_8bit):
* memory: 2048 code bytes + 8 id bytes + ~50 direct-map bytes per object (~2.1 KB),
  against 8 KB for float32 flat; the float32 vectors stay in SQLite only, and the store
  re-ranks a short list with them (see ``Store.search``), so scores are exact cosines;
* accuracy: SQ8 keeps each dimension to 1/255 of its range, so the code order of the
  near neighbours is almost the exact order (PQ at this dimension loses far more and
  needs a long re-rank list);
* filters: faiss IVF takes an ``IDSelector`` inside the list scan, so map / robot /
  time filters cut the scan instead of a finished top-k. ``nprobe`` grows as the filter
  gets more selective (same number of allowed candidates scanned), up to all lists, which
  is then an exhaustive search over just the allowed objects.

Deletes mark a tombstone (O(1)); tombstoned ids are filtered inside the search and
compacted out of the lists in one pass once they exceed ``compact_fraction``.

Ids are SQLite object ids: dense, non-negative, never reused, so per-id state (live,
tombstoned) lives in bool arrays indexed by id.
"""

from __future__ import annotations

import io
import json
import logging
import math
import struct
import threading
from typing import ClassVar

import numpy as np

from .index import BaseIndex, FaissFlatIndex, _faiss, atomic_write

logger = logging.getLogger(__name__)


_QTYPES = {
    "SQ8": lambda: _faiss().ScalarQuantizer.QT_8bit_uniform,
    "SQ4": lambda: _faiss().ScalarQuantizer.QT_4bit_uniform,
    "SQfp16": lambda: _faiss().ScalarQuantizer.QT_fp16,
}


def _grow(arr: np.ndarray, size: int) -> np.ndarray:
    """``arr`` (bool) extended with False to at least ``size`` entries (amortised doubling)."""
    if arr.size >= size:
        return arr
    out = np.zeros(max(size, 2 * arr.size, 1024), dtype=arr.dtype)
    out[: arr.size] = arr
    return out


def _bitmap_selector(mask: np.ndarray):
    """faiss selector over ids for a bool mask (id i passes iff mask[i])."""
    faiss = _faiss()
    packed = np.packbits(mask, bitorder="little")
    sel = faiss.IDSelectorBitmap(int(mask.size), faiss.swig_ptr(packed))
    sel._keep_bits = packed  # the selector only points at the bytes
    return sel


def auto_nlist(n: int) -> int:
    """Lists for ``n`` vectors: ~sqrt(n) rounded to a power of two, in [1, 4096].

    Fewer lists than the textbook 4 sqrt(n): assigning a vector costs nlist * dim
    multiply-adds on every insert, and k-means training grows with nlist^2 * dim; at
    1M objects 1024 lists keep ~1000 codes per list.
    """
    if n < 64:
        return 1
    return int(min(4096, max(8, 2 ** round(math.log2(math.sqrt(n))))))


class IVFIndex(BaseIndex):
    """``IndexIVFScalarQuantizer`` (inner product) keyed by object id, with tombstones.

    Must be trained (``train(sample)``) before vectors are added; an untrained index
    trains itself on its first ``add`` batch (fine for tests, poor for a real store:
    the store trains it on a sample of all stored descriptors when it rebuilds).
    """

    kind = "ivf"
    file_suffix = ".ivf"
    exact = False
    @property
    def reconstruct_min_cos(self) -> float:  # type: ignore[override]
        """Least cosine between a code and its float32 vector (the store's spot check)."""
        return {"SQ8": 0.995, "SQ4": 0.9, "SQfp16": 0.9999}.get(str(self.conf["codes"]), 0.9)
    _MAGIC = b"AIRCODE-IVF-1\n"

    default_conf = {
        "nlist": 0,  # inverted lists; 0 = auto_nlist(expected size) at training time
        "nprobe": 16,  # lists scanned per query without filters (recall vs latency)
        "codes": "SQ8",  # scalar codes: SQ8 (1 byte/dim, 2 KB/object at 2048-d, one range), SQ4, SQfp16
        "train_points_per_list": 32,  # k-means sample size = nlist * this (capped by the data)
        "kmeans_niter": 10,  # k-means iterations for the coarse quantiser
        "exact_max": 20_000,  # a filter allowing at most this many objects scans all lists (exact over them)
        "compact_fraction": 0.05,  # compact when tombstones exceed this fraction of the codes
        "compact_min": 256,  # ...and at least this many (small indexes compact rarely)
        "centre": True,  # choose lists on mean-centred vectors (balanced lists for non-negative descriptors)
        "seed": 1234,  # k-means seed, so a rebuild on the same data gives the same lists
    }

    def __init__(self, dim: int, **conf):
        super().__init__(dim)
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            raise TypeError(f"unknown {type(self).__name__} options {sorted(unknown)}; known: {sorted(self.default_conf)}")
        self.conf = {**self.default_conf, **conf}
        self._ivf = None  # faiss index, created by train()
        self._live = np.zeros(0, dtype=bool)  # id -> searchable
        self._dead = np.zeros(0, dtype=bool)  # id -> still in the lists but deleted
        self._n_live = 0
        self._n_dead = 0
        self._live_sel = None  # cached selector over _live (rebuilt after a mutation)

    # -- training --------------------------------------------------------------------
    @property
    def is_trained(self) -> bool:
        return self._ivf is not None

    @property
    def nlist(self) -> int:
        return int(self._ivf.nlist) if self._ivf is not None else 0

    def train(self, sample, n_expected: int | None = None) -> None:
        """Train the coarse quantiser and the SQ ranges on ``sample`` (n, dim) float32.

        ``n_expected``: how many vectors the index will hold (sizes nlist when the conf
        says 0); defaults to the sample size.
        """
        faiss = _faiss()
        from .index import _as_vectors

        sample = _as_vectors(sample, self.dim, "training sample")
        if self._ivf is not None and self._ivf.ntotal:
            raise ValueError("index already holds vectors; build a new one to retrain")
        n = sample.shape[0]
        if n == 0:
            raise ValueError("cannot train on an empty sample")
        nlist = int(self.conf["nlist"]) or auto_nlist(max(n, int(n_expected or 0)))
        # k-means needs points per centroid; with a small sample use fewer lists.
        nlist = max(1, min(nlist, n // 8 if n >= 8 else 1))
        cap = nlist * int(self.conf["train_points_per_list"])
        if n > cap:
            rng = np.random.default_rng(int(self.conf["seed"]))
            sample = sample[np.sort(rng.choice(n, cap, replace=False))]
        codes = str(self.conf["codes"])
        if codes not in _QTYPES:
            raise ValueError(f"unknown codes {codes!r}; known: {sorted(_QTYPES)}")
        # Coarse quantiser: spherical k-means on mean-centred vectors; lists are chosen by
        # the cosine of the centred vector to the unit centroids (data and queries alike).
        # On raw non-negative descriptors every vector shares the mean direction, so a
        # few "mean" centroids attracted the weakly clustered vectors and were probed by
        # nearly every query (list imbalance 4.4; a query scanned 20x the expected
        # codes); L2 k-means on centred data made one junk list near 0 instead (34x).
        # Centring only changes which lists are probed: codes hold the raw vectors and
        # scores stay raw inner products.
        if self.conf["centre"]:
            mean = sample.mean(axis=0, dtype=np.float64).astype(np.float32)
        else:
            mean = np.zeros(self.dim, np.float32)
        kmeans = faiss.Kmeans(
            self.dim, nlist, niter=int(self.conf["kmeans_niter"]), seed=int(self.conf["seed"]),
            max_points_per_centroid=int(self.conf["train_points_per_list"]), min_points_per_centroid=1,
            verbose=False, spherical=True,
        )
        kmeans.train(np.ascontiguousarray(sample - mean))
        centring = faiss.CenteringTransform(self.dim)
        faiss.copy_array_to_vector(mean, centring.mean)
        centring.is_trained = True
        coarse = faiss.IndexFlatIP(self.dim)
        coarse.add(kmeans.centroids)
        quantizer = faiss.IndexPreTransform(centring, coarse)
        quantizer.own_fields = True
        centring.this.disown()
        coarse.this.disown()
        ivf = faiss.IndexIVFScalarQuantizer(
            quantizer, self.dim, nlist, _QTYPES[codes](), faiss.METRIC_INNER_PRODUCT, False
        )
        ivf.own_fields = True
        quantizer.this.disown()
        # Encode the vectors themselves, not residuals to the list centroid, with ONE
        # range for all dimensions: per-dimension ranges fitted on a sample clip the
        # rarer large values of sparse features (cosine to the float32 vector dropped to
        # 0.96 on a 1k sample); one shared range keeps it >= 0.999 and also suits signed
        # descriptors.
        ivf.by_residual = False
        ivf.train(sample)  # the quantiser is trained, so this fits the 8-bit range only
        # Hashtable direct map: reconstruct(id) for the store's spot check, and removal
        # by id list, without an array the size of the id range.
        ivf.set_direct_map_type(faiss.DirectMap.Hashtable)
        self._ivf = ivf
        logger.info("IVF trained: %d lists, %d training vectors", nlist, sample.shape[0])

    def wants_training(self, n_expected: int) -> bool:
        """True when the store should call ``train`` before bulk-adding ``n_expected``."""
        return self._ivf is None and n_expected > 0

    # -- bookkeeping -------------------------------------------------------------------
    def __len__(self) -> int:
        return self._n_live

    def ids(self) -> np.ndarray:
        return np.flatnonzero(self._live).astype(np.int64)

    def _contains(self, ids):
        inside = ids < self._live.size
        out = np.zeros(ids.size, dtype=bool)
        out[inside] = self._live[ids[inside]]
        return out

    def memory_bytes(self) -> int:
        """Estimate of the RAM this index holds (codes, ids, centroids, maps, masks)."""
        if self._ivf is None:
            return int(self._live.nbytes + self._dead.nbytes)
        ntotal = int(self._ivf.ntotal)
        code = int(self._ivf.code_size)
        # hashtable direct map: unordered_map<int64, int64> ~ 2 words + node + bucket
        return int(ntotal * (code + 8 + 48) + self.nlist * self.dim * 4 + self._live.nbytes + self._dead.nbytes)

    def _changed(self):
        self._live_sel = None

    # -- mutation -----------------------------------------------------------------------
    def _add(self, ids, vectors):
        if self._ivf is None:
            self.train(vectors)
        top = int(ids.max()) + 1
        self._live = _grow(self._live, top)
        self._dead = _grow(self._dead, top)
        revived = ids[self._dead[ids]]
        if revived.size:
            # A tombstoned id added again: drop its old code first (ids are unique in lists).
            self._ivf.remove_ids(_faiss().IDSelectorArray(revived))
            self._dead[revived] = False
            self._n_dead -= int(revived.size)
        self._ivf.add_with_ids(vectors, ids)
        self._live[ids] = True
        self._n_live += int(ids.size)
        self._changed()

    def _remove(self, ids):
        ids = ids[self._contains(ids)]
        if ids.size == 0:
            return 0
        self._live[ids] = False
        self._dead[ids] = True
        self._n_live -= int(ids.size)
        self._n_dead += int(ids.size)
        self._changed()
        if self._n_dead >= max(int(self.conf["compact_min"]), self.conf["compact_fraction"] * self._ivf.ntotal):
            self.compact()
        return int(ids.size)

    def compact(self) -> int:
        """Remove tombstoned codes from the lists (one pass); returns how many."""
        if self._ivf is None or self._n_dead == 0:
            return 0
        dead = np.flatnonzero(self._dead).astype(np.int64)
        n = int(self._ivf.remove_ids(_faiss().IDSelectorArray(dead)))
        self._dead[:] = False
        self._n_dead = 0
        logger.info("IVF compacted: %d tombstones removed, %d codes left", n, self._ivf.ntotal)
        return n

    @property
    def tombstones(self) -> int:
        return self._n_dead

    # -- search --------------------------------------------------------------------------
    supports_mask: ClassVar[bool] = True

    def _search(self, queries, k, allowed_ids, excluded_ids, allowed_mask=None):
        faiss = _faiss()
        m = queries.shape[0]
        if self._ivf is None or self._n_live == 0:
            return np.zeros((m, 0), np.float32), np.zeros((m, 0), np.int64)
        restricted = allowed_ids is not None or excluded_ids is not None or allowed_mask is not None
        if restricted:
            mask = self._live.copy()
            if allowed_mask is not None:
                n = min(mask.size, allowed_mask.size)
                mask[n:] = False
                mask[:n] &= allowed_mask[:n]
            if allowed_ids is not None:
                keep = np.zeros_like(mask)
                inside = allowed_ids[allowed_ids < mask.size]
                keep[inside] = True
                mask &= keep
            if excluded_ids is not None:
                inside = excluded_ids[excluded_ids < mask.size]
                mask[inside] = False
            n_allowed = int(np.count_nonzero(mask))
            if n_allowed == 0:
                return np.zeros((m, 0), np.float32), np.zeros((m, 0), np.int64)
            sel = _bitmap_selector(mask)
        else:
            n_allowed = self._n_live
            if self._n_dead:
                if self._live_sel is None:
                    self._live_sel = _bitmap_selector(self._live)
                sel = self._live_sel
            else:
                sel = None
        # Scan as many allowed candidates as an unfiltered search would: a filter that
        # keeps 1% of the objects probes 100x the lists (all lists at the limit, which
        # is an exact search over the allowed objects' codes).
        nprobe = int(self.conf["nprobe"])
        fraction = n_allowed / max(1, self._ivf.ntotal)
        if fraction < 1.0:
            if n_allowed <= int(self.conf["exact_max"]):
                nprobe = self.nlist  # few allowed: exhaustive over just their codes
            else:
                # The allowed neighbours of a query are farther than its unfiltered ones
                # (its near duplicates are often filtered out), so scan twice as many.
                nprobe = math.ceil(2 * nprobe / max(fraction, 1e-12))
        nprobe = int(min(self.nlist, max(1, nprobe)))
        params = faiss.SearchParametersIVF()
        params.nprobe = nprobe
        if sel is not None:
            params.sel = sel
        kk = min(int(k), n_allowed)
        scores, ids = self._ivf.search(queries, kk, params=params)
        return scores, ids

    def _reconstruct(self, ids):
        return self._ivf.reconstruct_batch(ids)

    # -- persistence -----------------------------------------------------------------------
    def _header(self) -> dict:
        return {"dim": self.dim, "conf": self.conf, "trained": self._ivf is not None}

    def write_to(self, fh) -> None:
        """Stream the index into an open binary file (no full in-memory copy)."""
        faiss = _faiss()
        header = json.dumps(self._header()).encode()
        fh.write(self._MAGIC)
        fh.write(struct.pack("<Q", len(header)))
        fh.write(header)
        buf = io.BytesIO()
        np.savez(buf, live=np.packbits(self._live, bitorder="little"), n=np.int64(self._live.size),
                 dead=np.packbits(self._dead, bitorder="little"))
        fh.write(struct.pack("<Q", buf.tell()))
        fh.write(buf.getvalue())
        if self._ivf is not None:
            writer = faiss.PyCallbackIOWriter(fh.write)
            faiss.write_index(self._ivf, writer)
            del writer

    @classmethod
    def read_from(cls, fh, **conf):
        faiss = _faiss()
        if fh.read(len(cls._MAGIC)) != cls._MAGIC:
            raise ValueError(f"not a {cls.__name__} file")
        (hlen,) = struct.unpack("<Q", fh.read(8))
        header = json.loads(fh.read(hlen))
        (alen,) = struct.unpack("<Q", fh.read(8))
        with np.load(io.BytesIO(fh.read(alen)), allow_pickle=False) as z:
            n = int(z["n"])
            live = np.unpackbits(z["live"], bitorder="little", count=n).astype(bool)
            dead = np.unpackbits(z["dead"], bitorder="little", count=n).astype(bool)
        # Search-time settings (nprobe, compaction) may be changed by the caller at
        # load; the structure (nlist, codes) is what the file holds.
        index = cls(int(header["dim"]), **{**header["conf"], **conf})
        index._live, index._dead = live, dead
        index._n_live, index._n_dead = int(live.sum()), int(dead.sum())
        if header["trained"]:
            reader = faiss.PyCallbackIOReader(fh.read)
            ivf = faiss.read_index(reader)
            del reader
            if not isinstance(ivf, faiss.IndexIVFScalarQuantizer) or ivf.d != index.dim:  # noqa: SIM114
                raise ValueError(f"IVF file holds {type(ivf).__name__} of dim {ivf.d}, expected dim {index.dim}")
            if ivf.ntotal != index._n_live + index._n_dead:
                raise ValueError(
                    f"corrupt IVF file: {ivf.ntotal} codes but {index._n_live} live + {index._n_dead} tombstoned ids"
                )
            index._ivf = ivf
        elif index._n_live:
            raise ValueError("corrupt IVF file: untrained but holds ids")
        return index

    def save(self, path) -> None:
        atomic_write(path, self.write_to)

    @classmethod
    def load(cls, path, **conf):
        with open(path, "rb") as fh:
            return cls.read_from(fh, **conf)

    def __repr__(self) -> str:
        return f"IVFIndex(dim={self.dim}, size={len(self)}, nlist={self.nlist}, tombstones={self._n_dead})"


class AutoIndex(BaseIndex):
    """Exact flat search while small; IVF-SQ8 once the index holds ``threshold`` vectors.

    Crossing the threshold starts a background thread that trains the IVF on a sample of
    the flat's (exact) vectors, then copies the flat into it while every new add / remove
    goes to both; the flat keeps answering until the copy is complete and the reference
    is swapped (a search holds whichever index it started on). ``background=False`` does
    the switch inside the ``add`` that crosses the threshold (tests, bulk rebuilds).
    """

    kind = "auto"
    file_suffix = ".auto"
    _MAGIC = b"AIRCODE-AUTO-1\n"

    default_conf = {
        "threshold": 100_000,  # switch to IVF at this many vectors
        "background": True,  # train + copy in a thread (flat answers meanwhile)
        "ivf": {},  # options for IVFIndex (nlist, nprobe, ...)
        "copy_batch": 20_000,  # vectors copied flat -> IVF per step of the background switch
    }

    def __init__(self, dim: int, **conf):
        super().__init__(dim)
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            raise TypeError(f"unknown AutoIndex options {sorted(unknown)}; known: {sorted(self.default_conf)}")
        self.conf = {**self.default_conf, **conf}
        self._active: BaseIndex = FaissFlatIndex(dim)
        self._mu = threading.Lock()  # add/remove vs the switch thread's reads and swap
        self._shadow: IVFIndex | None = None  # IVF being filled during a switch
        self._switching = False  # a synchronous switch is running (no re-entry)
        self._thread: threading.Thread | None = None
        self.switch_error: BaseException | None = None

    # -- which index answers ---------------------------------------------------------------
    @property
    def active_kind(self) -> str:
        return self._active.kind

    @property
    def exact(self) -> bool:  # type: ignore[override]
        return isinstance(self._active, FaissFlatIndex)

    @property
    def supports_mask(self) -> bool:  # type: ignore[override]
        return getattr(self._active, "supports_mask", False)

    @property
    def reconstruct_min_cos(self) -> float:
        return getattr(self._active, "reconstruct_min_cos", 1.0)

    @property
    def tombstones(self) -> int:  # type: ignore[override]
        return self._active.tombstones

    @property
    def switching(self) -> bool:  # type: ignore[override]
        return self._switching

    def memory_bytes(self) -> int:
        a = self._active
        if hasattr(a, "memory_bytes"):
            return a.memory_bytes()
        return len(a) * (self.dim * 4 + 8 + 40)

    def wants_training(self, n_expected: int) -> bool:
        return isinstance(self._active, FaissFlatIndex) and len(self._active) == 0 and n_expected >= self.conf["threshold"]

    def train(self, sample, n_expected: int | None = None) -> None:
        """Skip the flat stage: become an (empty) IVF trained on ``sample`` now."""
        if len(self._active):
            raise ValueError("AutoIndex.train is for an empty index (bulk rebuild)")
        ivf = IVFIndex(self.dim, **self.conf["ivf"])
        ivf.train(sample, n_expected)
        self._active = ivf

    def __len__(self) -> int:
        return len(self._active)

    def ids(self) -> np.ndarray:
        return self._active.ids()

    def _contains(self, ids):
        return self._active._contains(ids)

    # -- mutation ------------------------------------------------------------------------------
    def _add(self, ids, vectors):
        with self._mu:
            self._active._add(ids, vectors)
            if self._shadow is not None:
                self._shadow._add(ids, vectors)  # the IVF being filled stays in step
        self.maybe_switch()

    def _remove(self, ids):
        with self._mu:
            n = self._active._remove(ids)
            if self._shadow is not None:
                self._shadow._remove(ids[self._shadow._contains(ids)])
            return n

    # -- the switch ------------------------------------------------------------------------------
    def _training_sample(self, flat: FaissFlatIndex, ivf: IVFIndex, n_expected: int) -> np.ndarray:
        with self._mu:
            ids = np.sort(flat.ids())
        nlist = int(ivf.conf["nlist"]) or auto_nlist(n_expected)
        cap = nlist * int(ivf.conf["train_points_per_list"])
        rng = np.random.default_rng(int(ivf.conf["seed"]))
        pick = ids if ids.size <= cap else np.sort(rng.choice(ids, cap, replace=False))
        with self._mu:
            pick = pick[flat._contains(pick)]
            return flat._reconstruct(pick)

    def _switch(self) -> None:
        """Train an IVF on the flat's vectors, fill it, swap it in (flat answers until then).

        Once trained, the IVF becomes a shadow that every add / remove also reaches, so
        the copy of the older vectors converges however fast writes arrive.
        """
        flat = self._active
        ivf = IVFIndex(self.dim, **self.conf["ivf"])
        # Size the lists for growth: the store is expected to keep growing past the
        # threshold (10x), and retraining later means copying everything again.
        n_expected = 10 * len(flat)
        sample = self._training_sample(flat, ivf, n_expected)
        ivf.train(sample, n_expected=n_expected)
        del sample
        with self._mu:
            todo = np.sort(flat.ids())
            self._shadow = ivf
        step = int(self.conf["copy_batch"])
        for start in range(0, todo.size, step):
            with self._mu:
                chunk = todo[start : start + step]
                chunk = chunk[flat._contains(chunk) & ~ivf._contains(chunk)]
                if chunk.size:
                    # add under the lock: a remove of these ids must not slip in between
                    ivf._add(chunk, flat._reconstruct(chunk))
        with self._mu:
            if len(ivf) != len(flat):  # pragma: no cover - would be a bug in the bookkeeping
                raise RuntimeError(f"IVF copy out of step: {len(ivf)} vs {len(flat)} vectors")
            self._active = ivf
            self._shadow = None
        logger.info("auto index switched to IVF: %d vectors, %d lists", len(ivf), ivf.nlist)

    def _switch_in_background(self) -> None:
        try:
            self._switch()
        except BaseException as exc:  # keep serving from the flat; retried on the next add
            logger.exception("auto index: switch to IVF failed; staying on flat")
            self.switch_error = exc
            with self._mu:
                self._shadow = None
        finally:
            self._thread = None
            self._switching = False

    def maybe_switch(self) -> None:
        """Start the switch when a flat holds ``threshold`` vectors (after add, after load)."""
        with self._mu:
            due = (
                isinstance(self._active, FaissFlatIndex)
                and len(self._active) >= int(self.conf["threshold"])
                and self._thread is None
                and not self._switching
            )
            if not due:
                return
            self._switching = True
            if self.conf["background"]:
                self._thread = threading.Thread(target=self._switch_in_background, name="aircode-ivf-switch", daemon=True)
                self._thread.start()
                return
        try:
            self._switch()
        finally:
            self._switching = False

    def wait_for_switch(self, timeout: float | None = None) -> bool:
        """Block until a running background switch ends; True when none is running."""
        t = self._thread
        if t is not None:
            t.join(timeout)
        return self._thread is None

    # -- search / reconstruct ------------------------------------------------------------------
    def _search(self, queries, k, allowed_ids, excluded_ids, allowed_mask=None):
        active = self._active  # one read: a concurrent swap does not affect this search
        if getattr(active, "supports_mask", False):
            return active._search(queries, k, allowed_ids, excluded_ids, allowed_mask=allowed_mask)
        return active._search(queries, k, allowed_ids, excluded_ids)

    def _reconstruct(self, ids):
        return self._active._reconstruct(ids)

    # -- persistence ---------------------------------------------------------------------------
    def write_to(self, fh) -> None:
        with self._mu:
            active = self._active
            header = json.dumps({"dim": self.dim, "conf": self.conf, "active": active.kind}).encode()
            fh.write(self._MAGIC)
            fh.write(struct.pack("<Q", len(header)))
            fh.write(header)
            if isinstance(active, IVFIndex):
                active.write_to(fh)
            else:
                writer = _faiss().PyCallbackIOWriter(fh.write)
                _faiss().write_index(active._index, writer)
                del writer

    def save(self, path) -> None:
        atomic_write(path, self.write_to)

    @classmethod
    def load(cls, path, **conf):
        faiss = _faiss()
        with open(path, "rb") as fh:
            if fh.read(len(cls._MAGIC)) != cls._MAGIC:
                raise ValueError("not an AutoIndex file")
            (hlen,) = struct.unpack("<Q", fh.read(8))
            header = json.loads(fh.read(hlen))
            saved = header["conf"]
            index = cls(int(header["dim"]), **{**saved, **conf})
            if header["active"] == IVFIndex.kind:
                index._active = IVFIndex.read_from(fh, **conf.get("ivf", {}))
            else:
                reader = faiss.PyCallbackIOReader(fh.read)
                raw = faiss.read_index(reader)
                del reader
                if not isinstance(raw, faiss.IndexIDMap2):
                    raise ValueError(f"expected an IndexIDMap2 inside the auto file, got {type(raw).__name__}")
                index._active = FaissFlatIndex(int(raw.d), _index=raw)
        if index._active.dim != index.dim:
            raise ValueError(f"auto index file: inner dim {index._active.dim} != {index.dim}")
        return index

    def __repr__(self) -> str:
        return f"AutoIndex(dim={self.dim}, size={len(self)}, active={self._active!r})"
