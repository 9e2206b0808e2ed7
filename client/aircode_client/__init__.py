"""Python SDK for aircode-db, the shared object-landmark memory for robot fleets.

Light by design: needs httpx, pydantic and numpy only (no torch, faiss or fastapi).

    from aircode_client import Client
    with Client("http://127.0.0.1:8000") as db:
        db.add_frame("frame.jpg", robot_id="r1", regions=[{"bbox": [10, 20, 200, 240], "label": "chair"}])
        hits = db.query_objects("later.jpg", k=3)
"""

from aircode_client.client import AsyncClient, Client
from aircode_client.errors import AirCodeAPIError, AirCodeConnectionError, AirCodeError, AirCodeTimeout

__all__ = [
    "AirCodeAPIError",
    "AirCodeConnectionError",
    "AirCodeError",
    "AirCodeTimeout",
    "AsyncClient",
    "Client",
]
