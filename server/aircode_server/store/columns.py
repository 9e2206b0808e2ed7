"""In-memory filter columns: per object id, its frame, map, robot, timestamp and encoder.

A filtered search needs the set of allowed object ids. Asking SQLite for it costs a
query that returns up to every row (seconds at 1M objects), then sorting / hashing the
ids. These columns turn a filter into a bool mask over object ids with a few vectorised
comparisons (~1 ms per condition at 1M objects, 27 bytes per object), and the index
takes the mask as an ``IDSelectorBitmap``: no SQL, no id lists, no full vector scan.

Object ids are SQLite AUTOINCREMENT ids (dense, never reused), so arrays indexed by id
are compact. Columns are derived from SQLite at open and kept in step by the store
under its write lock; readers may see an id a moment before the index does, which is
harmless (the index only returns ids it holds).
"""

from __future__ import annotations

import sqlite3

import numpy as np

from .records import SearchFilters


def _batches(cur: sqlite3.Cursor, size: int = 65536):
    """A cursor's rows in lists of up to ``size``."""
    while rows := cur.fetchmany(size):
        yield rows


class FilterColumns:
    def __init__(self) -> None:
        self._cap = 0
        self.alive = np.zeros(0, dtype=bool)
        self.frame = np.zeros(0, dtype=np.int64)
        self.map = np.zeros(0, dtype=np.int32)
        self.robot = np.zeros(0, dtype=np.int32)
        self.ts = np.zeros(0, dtype=np.float64)
        # The weights id each descriptor was made with (a code into encoder_codes).
        self.encoder = np.zeros(0, dtype=np.int16)
        self.map_codes: dict[str, int] = {}
        self.robot_codes: dict[str, int] = {}
        self.encoder_codes: dict[str, int] = {}
        # Live objects per encoder code: a filter that every live object passes is
        # dropped, so a store of one weights id keeps its unfiltered search path.
        self.encoder_counts = np.zeros(0, dtype=np.int64)
        self.count = 0

    @property
    def nbytes(self) -> int:
        return int(
            self.alive.nbytes + self.frame.nbytes + self.map.nbytes + self.robot.nbytes + self.ts.nbytes
            + self.encoder.nbytes
        )

    def _reserve(self, size: int) -> None:
        if size <= self._cap:
            return
        cap = max(size, 2 * self._cap, 1024)

        def grown(a, fill):
            out = np.full(cap, fill, dtype=a.dtype)
            out[: a.size] = a
            return out

        # Build all new arrays first, then publish: a concurrent reader sees either the
        # old or the new arrays, each complete.
        alive, frame, map_, robot, ts, encoder = (
            grown(self.alive, False), grown(self.frame, -1), grown(self.map, -1),
            grown(self.robot, -1), grown(self.ts, np.nan), grown(self.encoder, -1),
        )
        self.frame, self.map, self.robot, self.ts, self.encoder = frame, map_, robot, ts, encoder
        self.alive = alive
        self._cap = cap

    def _code(self, table: dict[str, int], value: str) -> int:
        code = table.get(value)
        if code is None:
            code = table[value] = len(table)
        return code

    def _encoder_code(self, version: str) -> int:
        code = self._code(self.encoder_codes, version)
        if code >= np.iinfo(self.encoder.dtype).max:
            raise OverflowError(f"more than {code} distinct encoder versions in one store")
        if code >= self.encoder_counts.size:
            self.encoder_counts = np.concatenate(
                [self.encoder_counts, np.zeros(code + 1 - self.encoder_counts.size, np.int64)]
            )
        return code

    def _count_encoders(self, codes: np.ndarray, sign: int) -> None:
        if codes.size:
            counts = np.bincount(codes.astype(np.int64), minlength=self.encoder_counts.size)
            self.encoder_counts = self.encoder_counts + sign * counts

    def add(
        self, object_ids, frame_id: int, map_id: str, robot_id: str, timestamp: float, encoder_versions
    ) -> None:
        """``encoder_versions``: one weights id per object id."""
        ids = np.asarray(object_ids, dtype=np.int64)
        if ids.size == 0:
            return
        codes = np.fromiter((self._encoder_code(v) for v in encoder_versions), dtype=self.encoder.dtype)
        if codes.size != ids.size:
            raise ValueError(f"{codes.size} encoder versions for {ids.size} object ids")
        self._reserve(int(ids.max()) + 1)
        self.frame[ids] = frame_id
        self.map[ids] = self._code(self.map_codes, map_id)
        self.robot[ids] = self._code(self.robot_codes, robot_id)
        self.ts[ids] = timestamp
        self.encoder[ids] = codes
        self._count_encoders(codes, +1)
        self.alive[ids] = True
        self.count += int(ids.size)

    def remove(self, object_ids) -> None:
        ids = np.asarray(object_ids, dtype=np.int64)
        ids = ids[ids < self._cap]
        ids = ids[self.alive[ids]]
        self.alive[ids] = False
        self._count_encoders(self.encoder[ids], -1)
        self.count -= int(ids.size)

    def all_of_encoders(self, versions) -> bool:
        """True when every live object was made with one of ``versions``."""
        wanted = [self.encoder_codes[v] for v in versions if v in self.encoder_codes]
        return int(self.encoder_counts[wanted].sum()) == self.count

    def load(self, conn: sqlite3.Connection) -> None:
        """Fill from SQLite (the store's open)."""
        cur = conn.execute(
            "SELECT o.object_id, o.frame_id, f.map_id, f.robot_id, f.timestamp"
            " FROM objects o JOIN frames f ON f.frame_id = o.frame_id ORDER BY o.object_id"
        )
        for rows in _batches(cur):
            ids = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
            self._reserve(int(ids.max()) + 1)
            self.frame[ids] = np.fromiter((r[1] for r in rows), dtype=np.int64, count=len(rows))
            self.map[ids] = np.fromiter((self._code(self.map_codes, r[2]) for r in rows), dtype=np.int32, count=len(rows))
            self.robot[ids] = np.fromiter((self._code(self.robot_codes, r[3]) for r in rows), dtype=np.int32, count=len(rows))
            self.ts[ids] = np.fromiter((r[4] for r in rows), dtype=np.float64, count=len(rows))
            self.alive[ids] = True
            self.count += len(rows)
        # The encoder column sits after the descriptor blob: reading it per row would
        # read every descriptor. Its index (objects_encoder_version) holds it with the id.
        cur = conn.execute(
            "SELECT encoder_version, object_id FROM objects INDEXED BY objects_encoder_version"
        )
        for rows in _batches(cur):
            ids = np.fromiter((r[1] for r in rows), dtype=np.int64, count=len(rows))
            codes = np.fromiter((self._encoder_code(r[0]) for r in rows), dtype=self.encoder.dtype, count=len(rows))
            self.encoder[ids] = codes
            self._count_encoders(codes, +1)

    def mask(self, filters: SearchFilters, excluded_object_ids: np.ndarray | None = None) -> np.ndarray:
        """Bool mask over object ids that pass ``filters`` (map, map_ids, robot, time, encoder).

        ``excluded_object_ids`` (the objects of ``exclude_frame_ids``, looked up by the
        caller through the indexed frame_id column) are cleared from the mask.
        """
        alive = self.alive  # read once: a concurrent _reserve publishes a new array
        n = alive.size
        mask = alive.copy()
        if filters.map_id is not None:
            code = self.map_codes.get(filters.map_id)
            if code is None:
                return np.zeros(n, dtype=bool)
            mask &= self.map[:n] == code
        if filters.map_ids is not None:
            codes = [self.map_codes[m] for m in filters.map_ids if m in self.map_codes]
            if not codes:
                return np.zeros(n, dtype=bool)
            if len(codes) == 1:
                mask &= self.map[:n] == codes[0]
            else:
                mask &= np.isin(self.map[:n], np.asarray(codes, dtype=np.int32))
        if filters.robot_id is not None:
            code = self.robot_codes.get(filters.robot_id)
            if code is None:
                return np.zeros(n, dtype=bool)
            mask &= self.robot[:n] == code
        if filters.time_min is not None:
            mask &= self.ts[:n] >= float(filters.time_min)
        if filters.time_max is not None:
            mask &= self.ts[:n] <= float(filters.time_max)
        if filters.encoder_versions is not None and not self.all_of_encoders(filters.encoder_versions):
            codes = [self.encoder_codes[v] for v in filters.encoder_versions if v in self.encoder_codes]
            if not codes:
                return np.zeros(n, dtype=bool)
            mask &= np.isin(self.encoder[:n], np.asarray(codes, dtype=self.encoder.dtype))
        if excluded_object_ids is not None and excluded_object_ids.size:
            ex = excluded_object_ids[excluded_object_ids < n]
            mask[ex] = False
        return mask
