"""The service layer: request models in, response models out.

Data flows one way: decoded image + metadata -> encoder -> store -> query -> response.
Routers stay thin and call these methods (from a threadpool: encoding is CPU work).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from aircode_schemas import (
    DescriptorBatchMeta,
    DescriptorsAdded,
    DescriptorSearchRequest,
    DescriptorSearchResult,
    FrameCreate,
    FrameCreated,
    FrameListQuery,
    FramePage,
    FramePublic,
    FrameSummary,
    MapDeleted,
    Match,
    MatchedPair,
    ObjectCreated,
    ObjectPublic,
    ObjectQueryResult,
    Pose,
    QueryObjectsRequest,
    QueryObjectsResult,
    RelocalizationCandidate,
    RelocalizeRequest,
    RelocalizeResult,
    SkippedRegion,
)
from aircode_server.config import FALLBACK_MIN_SCORE, Settings
from aircode_server.errors import Conflict, LimitExceeded, NotFound
from aircode_server.imageio import decode_image

log = logging.getLogger("aircode_server")


@dataclass
class AirCodeService:
    settings: Settings
    pipeline: Any
    store: Any
    # Called with the seconds each encoder pass took (observability wires a histogram).
    on_encode: Any = None

    @classmethod
    def open(cls, settings: Settings) -> AirCodeService:
        from aircode_server.encoder.aircode import resolve_precision
        from aircode_server.encoder.pipeline import EncoderPipeline
        from aircode_server.encoder.regions import FRAME_POOLING_GRIDS
        from aircode_server.store.store import Store

        pipeline = EncoderPipeline(
            keypoints=settings.keypoints,
            weights_path=settings.weights_path,
            superpoint_weights=settings.superpoint_weights,
            max_keypoints_per_object=settings.max_keypoints_per_object,
            min_keypoints=settings.min_keypoints,
            num_threads=settings.torch_threads,
            precision=resolve_precision(settings.encoder_precision),
            # Process-wide CPU state: right for the server process, so set here and not
            # by default in the library (it breaks e.g. hypothesis' float generation).
            flush_denormal=True,
            allow_untrained=settings.allow_untrained,
            frame_pooling=FRAME_POOLING_GRIDS if settings.frame_pooling else (),
            frame_scales=settings.frame_scales,
            object_scales=settings.object_scales,
            object_keypoint_conf=settings.object_keypoint_conf,
            object_max_keypoints=settings.object_max_keypoints,
            box_ownership=settings.box_keypoint_ownership,
            object_colour=settings.object_colour,
            object_colour_grey_world=settings.object_colour_grey_world,
        )
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        store = Store(settings.data_dir, dim=2048, **settings.store_options())
        return cls(settings, pipeline, store)

    # ---- properties reported by /healthz -------------------------------------------------
    @property
    def weights_id(self) -> str:
        return self.pipeline.weights_id

    @property
    def frame_encoder_version(self) -> str:
        return self.pipeline.frame_encoder_version

    @property
    def object_encoder_version(self) -> str:
        return self.pipeline.object_encoder_version

    @property
    def encoder_versions(self) -> tuple[str, str]:
        """The encoders whose descriptors this server's queries compare: its objects (described
        at its object scales) and its region-less frames (at its frame scales and pooling)."""
        return self.object_encoder_version, self.frame_encoder_version

    @property
    def keypoints_name(self) -> str:
        return self.pipeline.keypoints_name

    @property
    def model_card(self) -> dict | None:
        return self.pipeline.model_card

    @property
    def default_min_score(self) -> float:
        if self.settings.min_score is not None:
            return self.settings.min_score
        from aircode_server.encoder.colour import colour_threshold

        return colour_threshold(self.aircode_min_score, self.pipeline.object_colour)

    @property
    def aircode_min_score(self) -> float:
        """The default match threshold of AirCode alone: the card's validated one for these objects,
        else its scale-1 one, else FALLBACK_MIN_SCORE."""
        validated = self.object_scales_threshold
        if validated is not None:
            return validated
        card = self.pipeline.model_card or {}
        thr = card.get("threshold")
        return float(thr) if thr is not None else FALLBACK_MIN_SCORE

    @property
    def object_validation_cap(self) -> int | None:
        """The key-point cap per object at which the weights card's thresholds were validated (its
        training view's ``max_keypoints_per_object``, as the trainer and ``aircode-db object-scales``
        cut objects), None when the card does not say."""
        from aircode_server.encoder.weights import card_validation_cap

        return card_validation_cap(self.pipeline.model_card)

    @property
    def object_cap_validated(self) -> bool:
        """Whether this server cuts objects at the key-point cap the card's thresholds were validated at
        (or the card does not say at which)."""
        cap = self.object_validation_cap
        return cap is None or cap == self.pipeline.object_max_keypoints

    @property
    def object_scales_threshold(self) -> float | None:
        """The weights card's validated threshold for objects described as this server describes
        them (its object scales and key-point conf: ``aircode-db object-scales``; at the card's
        validation cap, ``object_validation_cap``), None for the region alone at scale 1 on the
        extractor's conf (the card's ``threshold``), when the card has none for them, or when this
        server cuts objects at another cap (AIRCODE_OBJECT_MAX_KEYPOINTS)."""
        from aircode_server.encoder.regions import object_encoding_key

        scales, conf = self.pipeline.object_scales, self.pipeline.object_keypoint_conf
        if (tuple(scales) == (1.0,) and not conf) or not self.object_cap_validated:
            return None
        thresholds = ((self.pipeline.model_card or {}).get("object_scales") or {}).get("thresholds") or {}
        thr = thresholds.get(object_encoding_key(scales, conf))
        return None if thr is None else float(thr)

    def objects_of_other_encoders(self, stats: dict | None = None) -> dict[str, int]:
        """Stored objects per encoder other than this server's (``encoder_versions``): other
        weights, objects described at other object scales, or region-less frames described at
        other frame scales or pooling. Bulk-imported
        rows without one count as this server's."""
        per_encoder = (stats or self.store.stats()).get("per_encoder", {})
        return {v: int(n) for v, n in per_encoder.items() if v and v not in self.encoder_versions}

    def stats(self) -> dict:
        return self.store.stats()

    def close(self) -> None:
        self.store.close()

    # ---- helpers ---------------------------------------------------------------------------
    def decode_image(self, data: bytes) -> np.ndarray:
        return decode_image(data, max_pixels=self.settings.max_image_pixels)

    def _check_regions(self, regions) -> None:
        if regions is not None and len(regions) > self.settings.max_regions:
            raise LimitExceeded(
                f"{len(regions)} regions is above the limit max_regions={self.settings.max_regions}",
                details={"limit": "max_regions", "value": self.settings.max_regions},
            )

    def _encode(self, image: np.ndarray, regions):
        self._check_regions(regions)
        started = time.perf_counter()
        encoded = self.pipeline.encode(image, regions)
        if self.on_encode is not None:
            self.on_encode(time.perf_counter() - started)
        return encoded

    def _filters(self, req, allowed_maps: tuple[str, ...] | None = None):
        from aircode_server.store.records import SearchFilters

        # allowed_maps: the maps the caller's API key may read (None = all); applied
        # inside the index search so a restricted key still gets k results. Only
        # descriptors of this server's encoders are searched (objects stored without an
        # id count as its own): others' cosines to a query mean nothing.
        return SearchFilters(
            encoder_versions=(*self.encoder_versions, ""),
            map_ids=None if allowed_maps is None else tuple(allowed_maps),
            map_id=req.map_id,
            robot_id=req.robot_id,
            exclude_frame_ids=tuple(req.exclude_frame_ids or ()),
            time_min=req.time_min,
            time_max=req.time_max,
        )

    @staticmethod
    def _pose(row) -> Pose | None:
        if row.pose is None:
            return None
        return Pose(position=list(row.pose.position), orientation=list(row.pose.orientation))

    @classmethod
    def _frame_fields(cls, row) -> dict:
        """A stored frame's own fields, as FramePublic and FrameSummary carry them."""
        return {"frame_id": row.frame_id, "robot_id": row.robot_id, "map_id": row.map_id, "timestamp": row.timestamp,
                "pose": cls._pose(row), "width": row.width, "height": row.height, "created_at": row.created_at}

    def _match(self, obj, score: float) -> Match:
        return Match(
            object_id=obj.object_id,
            frame_id=obj.frame_id,
            robot_id=obj.robot_id,
            map_id=obj.map_id,
            score=float(score),
            bbox=list(obj.bbox),
            label=obj.label,
            track_id=obj.track_id,
            pose=self._pose(obj),
            timestamp=obj.timestamp,
        )

    @staticmethod
    def _skipped(encoded) -> list[SkippedRegion]:
        return [SkippedRegion(region_index=s.region_index, reason=s.reason) for s in encoded.skipped]

    # ---- ingest -----------------------------------------------------------------------------
    def _frame_record(self, meta, width: int, height: int):
        from aircode_server.store.records import FrameRecord, PoseRecord

        pose = None
        if meta.pose is not None:
            pose = PoseRecord(tuple(meta.pose.position), tuple(meta.pose.orientation))
        return FrameRecord(
            robot_id=meta.robot_id,
            map_id=meta.map_id,
            timestamp=meta.timestamp if meta.timestamp is not None else time.time(),
            pose=pose,
            width=width,
            height=height,
        )

    def add_frame(self, image: np.ndarray, meta: FrameCreate) -> FrameCreated:
        from aircode_server.store.records import ObjectRecord

        encoded = self._encode(image, meta.regions)
        frame = self._frame_record(meta, encoded.width, encoded.height)
        objects = [
            ObjectRecord(
                region_index=o.region_index,
                bbox=tuple(float(v) for v in o.bbox),
                label=o.label,
                track_id=o.track_id,
                num_keypoints=o.num_keypoints,
                descriptor=o.descriptor,
                # A region-less frame's one descriptor is described as frames are (scales, pooling),
                # a region's as objects are (scales).
                encoder_version=self.object_encoder_version if meta.regions is not None else self.frame_encoder_version,
            )
            for o in encoded.objects
        ]
        frame_id, object_ids = self.store.add_frame(frame, objects)
        return _frame_created(frame_id, object_ids, objects, self._skipped(encoded))

    def add_descriptors(self, descriptors: np.ndarray, meta: DescriptorBatchMeta) -> DescriptorsAdded:
        from aircode_server.store.records import ObjectRecord

        if meta.encoder_version is not None and meta.encoder_version not in self.encoder_versions:
            raise Conflict(
                f"descriptors were made with encoder '{meta.encoder_version}' but this server stores "
                f"'{self.object_encoder_version}' (objects) and '{self.frame_encoder_version}' (region-less frames); "
                "descriptors of different encoders cannot be compared"
            )
        expected = sum(len(f.regions) for f in meta.frames)
        if descriptors.shape[0] != expected:
            raise LimitExceeded(
                f"metadata lists {expected} regions but the descriptors array has {descriptors.shape[0]} rows",
                code="shape_mismatch",
            )
        norms = np.linalg.norm(descriptors, axis=1)
        if np.any(norms < 1e-6):
            raise LimitExceeded("descriptor rows must be non-zero (they are L2-normalised)", code="invalid_descriptors")
        descriptors = descriptors / norms[:, None]
        batch, row = [], 0
        for f in meta.frames:
            if f.num_keypoints is not None and len(f.num_keypoints) != len(f.regions):
                raise LimitExceeded("num_keypoints must have one entry per region", code="shape_mismatch")
            self._check_regions(f.regions)
            objs = []
            for i, region in enumerate(f.regions):
                bbox = region.bbox if region.bbox is not None else _polygon_bbox(region.polygon)
                objs.append(
                    ObjectRecord(
                        region_index=i,
                        bbox=tuple(float(v) for v in bbox),
                        label=region.label,
                        track_id=region.track_id,
                        num_keypoints=int(f.num_keypoints[i]) if f.num_keypoints else 0,
                        descriptor=descriptors[row],
                        encoder_version=meta.encoder_version or self.object_encoder_version,
                    )
                )
                row += 1
            batch.append((self._frame_record(f, f.width, f.height), objs))
        results = self.store.add_frames(batch)
        return DescriptorsAdded(
            frames=[
                _frame_created(frame_id, object_ids, objs, [])
                for (frame_id, object_ids), (_, objs) in zip(results, batch)
            ]
        )

    # ---- read / delete ----------------------------------------------------------------------
    def get_frame(self, frame_id: int) -> FramePublic:
        # Ids beyond SQLite's 64-bit INTEGER cannot exist (and would overflow the driver).
        row = self.store.get_frame(frame_id) if _is_row_id(frame_id) else None
        if row is None:
            raise NotFound(f"frame {frame_id} does not exist")
        return FramePublic(
            **self._frame_fields(row),
            objects=[
                ObjectPublic(
                    object_id=o.object_id,
                    region_index=o.region_index,
                    bbox=list(o.bbox),
                    num_keypoints=o.num_keypoints,
                    label=o.label,
                    track_id=o.track_id,
                    encoder_version=o.encoder_version,
                )
                for o in row.objects
            ],
        )

    def list_frames(self, q: FrameListQuery, allowed_maps: tuple[str, ...] | None = None) -> FramePage:
        """A page of frames in id order (``allowed_maps``: the caller's readable maps, None = all)."""
        fields = q.model_dump(exclude={"limit"})
        # One row past the page says whether another page follows.
        rows = self.store.list_frames(**fields, limit=q.limit + 1, map_ids=allowed_maps)
        page = [
            FrameSummary(**self._frame_fields(r), num_objects=n) for r, n in rows[: q.limit]
        ]
        return FramePage(frames=page, next_after=page[-1].frame_id if len(rows) > q.limit else None)

    def delete_map(self, map_id: str) -> MapDeleted:
        deleted = self.store.delete_map(map_id)
        if deleted is None:
            raise NotFound(f"map '{map_id}' does not exist")
        return MapDeleted(map_id=map_id, frames_deleted=deleted[0], objects_deleted=deleted[1])

    def delete_frame(self, frame_id: int) -> None:
        if not _is_row_id(frame_id) or not self.store.delete_frame(frame_id):
            raise NotFound(f"frame {frame_id} does not exist")

    # ---- queries ----------------------------------------------------------------------------
    @staticmethod
    def _default_within(req, name: str, limit: int):
        # A field the client left out takes the schema default, which must not trip a
        # lower limit the operator configured: clamp it instead of answering 422.
        if name not in req.model_fields_set and getattr(req, name) > limit:
            return req.model_copy(update={name: limit})
        return req

    def _check_k(self, value: int, limit: int, name: str) -> None:
        if value > limit:
            raise LimitExceeded(f"{name}={value} is above the limit max_{name}={limit}", details={"limit": f"max_{name}", "value": limit})

    def _matches(self, hits_per_query, k: int, min_score: float) -> list[list[Match]]:
        from aircode_server.query.revisit import revisit_matches

        ranked = [revisit_matches(h, min_score=min_score, k=k) for h in hits_per_query]
        ids = sorted({h.object_id for hs in ranked for h in hs})
        rows = self.store.objects_by_id(ids) if ids else {}
        return [[self._match(rows[h.object_id], h.score) for h in hs if h.object_id in rows] for hs in ranked]

    def query_objects(
        self, image: np.ndarray, req: QueryObjectsRequest, allowed_maps: tuple[str, ...] | None = None
    ) -> QueryObjectsResult:
        req = self._default_within(req, "k", self.settings.max_k)
        self._check_k(req.k, self.settings.max_k, "k")
        encoded = self._encode(image, req.regions)
        min_score = req.min_score if req.min_score is not None else self.default_min_score
        results: list[ObjectQueryResult] = []
        if encoded.objects:
            queries = np.stack([o.descriptor for o in encoded.objects]).astype(np.float32)
            hits = self.store.search(queries, req.k, self._filters(req, allowed_maps))
            for obj, matches in zip(encoded.objects, self._matches(hits, req.k, min_score)):
                results.append(
                    ObjectQueryResult(
                        region_index=obj.region_index, bbox=list(obj.bbox), num_keypoints=obj.num_keypoints, matches=matches
                    )
                )
        return QueryObjectsResult(objects=results, skipped=self._skipped(encoded))

    def search_descriptors(
        self, descriptors: np.ndarray, req: DescriptorSearchRequest, allowed_maps: tuple[str, ...] | None = None
    ) -> DescriptorSearchResult:
        req = self._default_within(req, "k", self.settings.max_k)
        self._check_k(req.k, self.settings.max_k, "k")
        min_score = req.min_score if req.min_score is not None else self.default_min_score
        norms = np.linalg.norm(descriptors, axis=1, keepdims=True)
        queries = (descriptors / np.maximum(norms, 1e-12)).astype(np.float32)
        hits = self.store.search(queries, req.k, self._filters(req, allowed_maps))
        return DescriptorSearchResult(results=self._matches(hits, req.k, min_score))

    def relocalize(
        self, image: np.ndarray, req: RelocalizeRequest, allowed_maps: tuple[str, ...] | None = None
    ) -> RelocalizeResult:
        from aircode_server.query.relocalize import relocalize_frames

        req = self._default_within(req, "top_n", self.settings.max_top_n)
        self._check_k(req.top_n, self.settings.max_top_n, "top_n")
        encoded = self._encode(image, req.regions)
        if req.min_score is not None:
            min_score = req.min_score
        else:  # a region-less frame ranks the stored frames; objects keep their match threshold
            min_score = self.settings.frame_min_score if req.regions is None else self.default_min_score
        if not encoded.objects:
            return RelocalizeResult(candidates=[], skipped=self._skipped(encoded))
        queries = np.stack([o.descriptor for o in encoded.objects]).astype(np.float32)
        hits = self.store.search(queries, max(self.settings.relocalize_shortlist, req.top_n), self._filters(req, allowed_maps))
        ids = sorted({h.object_id for hs in hits for h in hs})
        rows = self.store.objects_by_id(ids) if ids else {}
        hits = [[h for h in hs if h.object_id in rows] for hs in hits]
        object_frame = {oid: r.frame_id for oid, r in rows.items()}
        region_indices = [o.region_index for o in encoded.objects]
        ranked = relocalize_frames(
            dict(zip(region_indices, hits)), object_frame, min_score=min_score, top_n=req.top_n
        )
        candidates = []
        for cand in ranked:
            frame = next(rows[p.object_id] for p in cand.pairs)
            candidates.append(
                RelocalizationCandidate(
                    frame_id=cand.frame_id,
                    score=float(cand.score),
                    robot_id=frame.robot_id,
                    map_id=frame.map_id,
                    pose=self._pose(frame),
                    timestamp=frame.timestamp,
                    pairs=[MatchedPair(region_index=p.region_index, object_id=p.object_id, score=float(p.score)) for p in cand.pairs],
                )
            )
        return RelocalizeResult(candidates=candidates, skipped=self._skipped(encoded))


_SQLITE_MAX_INT = 2**63 - 1


def _is_row_id(value: int) -> bool:
    return 0 < int(value) <= _SQLITE_MAX_INT


def _frame_created(frame_id: int, object_ids, objects, skipped) -> FrameCreated:
    return FrameCreated(
        frame_id=frame_id,
        objects=[
            ObjectCreated(
                object_id=oid,
                region_index=o.region_index,
                bbox=list(o.bbox),
                num_keypoints=o.num_keypoints,
                label=o.label,
                track_id=o.track_id,
            )
            for oid, o in zip(object_ids, objects)
        ],
        skipped=skipped,
    )


def _polygon_bbox(polygon) -> list[float]:
    xs = [p[0] for p in polygon]
    ys = [p[1] for p in polygon]
    return [min(xs), min(ys), max(xs), max(ys)]
