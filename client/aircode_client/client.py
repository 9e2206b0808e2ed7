"""Synchronous and asynchronous clients for the aircode-db HTTP API.

Both share :class:`_ClientMethods`, which builds every request; the sync and async classes
only send them. Errors: see :mod:`aircode_client.errors`.
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence
from urllib.parse import quote

import httpx
import numpy as np

from aircode_client import _base
from aircode_client._base import PreparedRequest
from aircode_schemas import (
    DescriptorsAdded,
    DescriptorSearchResult,
    FrameCreated,
    FramePage,
    FramePublic,
    Health,
    MapDeleted,
    QueryObjectsResult,
    RelocalizeResult,
    Stats,
)


class _ClientMethods:
    """Request builders shared by Client and AsyncClient (one place for the API's shape)."""

    def _health(self) -> PreparedRequest:
        return PreparedRequest("GET", "/healthz", expected=Health)

    def _stats(self) -> PreparedRequest:
        return PreparedRequest("GET", "/v1/stats", expected=Stats)

    def _get_frame(self, frame_id: int) -> PreparedRequest:
        return PreparedRequest("GET", f"/v1/frames/{int(frame_id)}", expected=FramePublic)

    def _list_frames(self, *, map_id, robot_id, time_min, time_max, after, limit) -> PreparedRequest:
        params = {"map_id": map_id, "robot_id": robot_id, "time_min": time_min, "time_max": time_max,
                  "after": after, "limit": limit}
        return PreparedRequest("GET", "/v1/frames", params={k: v for k, v in params.items() if v is not None},
                               expected=FramePage)

    def _delete_map(self, map_id: str) -> PreparedRequest:
        return PreparedRequest("DELETE", f"/v1/maps/{quote(str(map_id), safe='')}", expected=MapDeleted)

    def _delete_frame(self, frame_id: int) -> PreparedRequest:
        return PreparedRequest("DELETE", f"/v1/frames/{int(frame_id)}", expected=None)

    def _add_frame(self, image, *, robot_id, map_id, pose, timestamp, regions) -> PreparedRequest:
        meta = {
            "robot_id": robot_id,
            "map_id": map_id,
            "pose": pose,
            "timestamp": timestamp,
            "regions": _base.regions_list(regions),
        }
        return _base.image_request("/v1/frames", image, meta, FrameCreated)

    def _query_objects(
        self, image, *, regions, k, min_score, map_id, robot_id, exclude_frame_ids, time_min, time_max
    ) -> PreparedRequest:
        meta = {
            "regions": _base.regions_list(regions),
            "k": k,
            "min_score": min_score,
            "map_id": map_id,
            "robot_id": robot_id,
            "exclude_frame_ids": _base.ids_list(exclude_frame_ids),
            "time_min": time_min,
            "time_max": time_max,
        }
        return _base.image_request("/v1/query/objects", image, meta, QueryObjectsResult)

    def _relocalize(
        self, image, *, regions, top_n, min_score, map_id, robot_id, exclude_frame_ids, time_min, time_max
    ) -> PreparedRequest:
        meta = {
            "regions": _base.regions_list(regions),
            "top_n": top_n,
            "min_score": min_score,
            "map_id": map_id,
            "robot_id": robot_id,
            "exclude_frame_ids": _base.ids_list(exclude_frame_ids),
            "time_min": time_min,
            "time_max": time_max,
        }
        return _base.image_request("/v1/relocalize", image, meta, RelocalizeResult)

    def _add_descriptors(self, descriptors: np.ndarray, frames: Sequence[Any], encoder_version) -> PreparedRequest:
        meta = {"frames": list(frames), "encoder_version": encoder_version}  # metadata_part dumps them
        files = {"descriptors": _base.npy_part(descriptors), "metadata": _base.metadata_part(meta)}
        return PreparedRequest("POST", "/v1/descriptors", files=files, expected=DescriptorsAdded)

    def _search_descriptors(
        self, descriptors, *, k, min_score, map_id, robot_id, exclude_frame_ids, time_min, time_max
    ) -> PreparedRequest:
        meta = {
            "k": k,
            "min_score": min_score,
            "map_id": map_id,
            "robot_id": robot_id,
            "exclude_frame_ids": _base.ids_list(exclude_frame_ids),
            "time_min": time_min,
            "time_max": time_max,
        }
        array = np.atleast_2d(np.asarray(descriptors, dtype=np.float32))
        files = {"descriptors": _base.npy_part(array), "metadata": _base.metadata_part(meta)}
        return PreparedRequest("POST", "/v1/descriptors/search", files=files, expected=DescriptorSearchResult)


class Client(_ClientMethods):
    """Blocking client. Use as a context manager or call :meth:`close`.

    >>> with Client("http://127.0.0.1:8000") as db:
    ...     created = db.add_frame("frame.jpg", robot_id="r1", pose={"position": [0, 0, 0], "orientation": [0, 0, 0, 1]})
    """

    def __init__(self, base_url: str = "http://127.0.0.1:8000", api_key: str | None = None, timeout: float = 30.0):
        self.base_url = base_url.rstrip("/")
        self._http = httpx.Client(base_url=self.base_url, headers=_base.headers(api_key), timeout=timeout)

    def _send(self, req: PreparedRequest):
        try:
            response = self._http.request(req.method, req.path, files=req.files, json=req.json_body, params=req.params)
        except httpx.HTTPError as exc:
            raise _base.transport_error(exc, self.base_url) from exc
        return _base.parse_response(response, req.expected)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def health(self) -> Health:
        return self._send(self._health())

    def stats(self) -> Stats:
        return self._send(self._stats())

    def get_frame(self, frame_id: int) -> FramePublic:
        return self._send(self._get_frame(frame_id))

    def list_frames(
        self,
        *,
        map_id: str | None = None,
        robot_id: str | None = None,
        time_min: float | None = None,
        time_max: float | None = None,
        after: int = 0,
        limit: int = 100,
    ) -> FramePage:
        """Frames in id order, ``limit`` at a time; pass ``next_after`` as ``after`` for the next page."""
        return self._send(self._list_frames(map_id=map_id, robot_id=robot_id, time_min=time_min, time_max=time_max,
                                            after=after, limit=limit))

    def delete_map(self, map_id: str) -> MapDeleted:
        """Delete a map with all its frames and objects (one transaction)."""
        return self._send(self._delete_map(map_id))

    def delete_frame(self, frame_id: int) -> None:
        self._send(self._delete_frame(frame_id))

    def add_frame(
        self,
        image: Any,
        *,
        robot_id: str,
        map_id: str = "default",
        pose: Any = None,
        timestamp: float | None = None,
        regions: Sequence[Any] | None = None,
    ) -> FrameCreated:
        return self._send(
            self._add_frame(image, robot_id=robot_id, map_id=map_id, pose=pose, timestamp=timestamp, regions=regions)
        )

    def query_objects(
        self,
        image: Any,
        *,
        regions: Sequence[Any] | None = None,
        k: int = 5,
        min_score: float | None = None,
        map_id: str | None = None,
        robot_id: str | None = None,
        exclude_frame_ids: Iterable[int] | None = None,
        time_min: float | None = None,
        time_max: float | None = None,
    ) -> QueryObjectsResult:
        return self._send(
            self._query_objects(
                image,
                regions=regions,
                k=k,
                min_score=min_score,
                map_id=map_id,
                robot_id=robot_id,
                exclude_frame_ids=exclude_frame_ids,
                time_min=time_min,
                time_max=time_max,
            )
        )

    def relocalize(
        self,
        image: Any,
        *,
        regions: Sequence[Any] | None = None,
        top_n: int = 5,
        min_score: float | None = None,
        map_id: str | None = None,
        robot_id: str | None = None,
        exclude_frame_ids: Iterable[int] | None = None,
        time_min: float | None = None,
        time_max: float | None = None,
    ) -> RelocalizeResult:
        return self._send(
            self._relocalize(
                image,
                regions=regions,
                top_n=top_n,
                min_score=min_score,
                map_id=map_id,
                robot_id=robot_id,
                exclude_frame_ids=exclude_frame_ids,
                time_min=time_min,
                time_max=time_max,
            )
        )

    def add_descriptors(
        self, descriptors: np.ndarray, frames: Sequence[Any], *, encoder_version: str | None = None
    ) -> DescriptorsAdded:
        return self._send(self._add_descriptors(descriptors, frames, encoder_version))

    def search_descriptors(
        self,
        descriptors: np.ndarray,
        *,
        k: int = 5,
        min_score: float | None = None,
        map_id: str | None = None,
        robot_id: str | None = None,
        exclude_frame_ids: Iterable[int] | None = None,
        time_min: float | None = None,
        time_max: float | None = None,
    ) -> DescriptorSearchResult:
        return self._send(
            self._search_descriptors(
                descriptors,
                k=k,
                min_score=min_score,
                map_id=map_id,
                robot_id=robot_id,
                exclude_frame_ids=exclude_frame_ids,
                time_min=time_min,
                time_max=time_max,
            )
        )


class AsyncClient(_ClientMethods):
    """Asyncio client with the same methods as :class:`Client` (each a coroutine)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", api_key: str | None = None, timeout: float = 30.0):
        self.base_url = base_url.rstrip("/")
        self._http = httpx.AsyncClient(base_url=self.base_url, headers=_base.headers(api_key), timeout=timeout)

    async def _send(self, req: PreparedRequest):
        try:
            response = await self._http.request(
                req.method, req.path, files=req.files, json=req.json_body, params=req.params
            )
        except httpx.HTTPError as exc:
            raise _base.transport_error(exc, self.base_url) from exc
        return _base.parse_response(response, req.expected)

    async def close(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def health(self) -> Health:
        return await self._send(self._health())

    async def stats(self) -> Stats:
        return await self._send(self._stats())

    async def get_frame(self, frame_id: int) -> FramePublic:
        return await self._send(self._get_frame(frame_id))

    async def list_frames(
        self,
        *,
        map_id: str | None = None,
        robot_id: str | None = None,
        time_min: float | None = None,
        time_max: float | None = None,
        after: int = 0,
        limit: int = 100,
    ) -> FramePage:
        """Frames in id order, ``limit`` at a time; pass ``next_after`` as ``after`` for the next page."""
        return await self._send(self._list_frames(map_id=map_id, robot_id=robot_id, time_min=time_min, time_max=time_max,
                                                  after=after, limit=limit))

    async def delete_map(self, map_id: str) -> MapDeleted:
        """Delete a map with all its frames and objects (one transaction)."""
        return await self._send(self._delete_map(map_id))

    async def delete_frame(self, frame_id: int) -> None:
        await self._send(self._delete_frame(frame_id))

    async def add_frame(
        self,
        image: Any,
        *,
        robot_id: str,
        map_id: str = "default",
        pose: Any = None,
        timestamp: float | None = None,
        regions: Sequence[Any] | None = None,
    ) -> FrameCreated:
        return await self._send(
            self._add_frame(image, robot_id=robot_id, map_id=map_id, pose=pose, timestamp=timestamp, regions=regions)
        )

    async def query_objects(
        self,
        image: Any,
        *,
        regions: Sequence[Any] | None = None,
        k: int = 5,
        min_score: float | None = None,
        map_id: str | None = None,
        robot_id: str | None = None,
        exclude_frame_ids: Iterable[int] | None = None,
        time_min: float | None = None,
        time_max: float | None = None,
    ) -> QueryObjectsResult:
        return await self._send(
            self._query_objects(
                image,
                regions=regions,
                k=k,
                min_score=min_score,
                map_id=map_id,
                robot_id=robot_id,
                exclude_frame_ids=exclude_frame_ids,
                time_min=time_min,
                time_max=time_max,
            )
        )

    async def relocalize(
        self,
        image: Any,
        *,
        regions: Sequence[Any] | None = None,
        top_n: int = 5,
        min_score: float | None = None,
        map_id: str | None = None,
        robot_id: str | None = None,
        exclude_frame_ids: Iterable[int] | None = None,
        time_min: float | None = None,
        time_max: float | None = None,
    ) -> RelocalizeResult:
        return await self._send(
            self._relocalize(
                image,
                regions=regions,
                top_n=top_n,
                min_score=min_score,
                map_id=map_id,
                robot_id=robot_id,
                exclude_frame_ids=exclude_frame_ids,
                time_min=time_min,
                time_max=time_max,
            )
        )

    async def add_descriptors(
        self, descriptors: np.ndarray, frames: Sequence[Any], *, encoder_version: str | None = None
    ) -> DescriptorsAdded:
        return await self._send(self._add_descriptors(descriptors, frames, encoder_version))

    async def search_descriptors(
        self,
        descriptors: np.ndarray,
        *,
        k: int = 5,
        min_score: float | None = None,
        map_id: str | None = None,
        robot_id: str | None = None,
        exclude_frame_ids: Iterable[int] | None = None,
        time_min: float | None = None,
        time_max: float | None = None,
    ) -> DescriptorSearchResult:
        return await self._send(
            self._search_descriptors(
                descriptors,
                k=k,
                min_score=min_score,
                map_id=map_id,
                robot_id=robot_id,
                exclude_frame_ids=exclude_frame_ids,
                time_min=time_min,
                time_max=time_max,
            )
        )
