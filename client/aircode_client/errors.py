"""Exceptions raised by the aircode-db client SDK.

Error tree::

    AirCodeError                      base of everything the SDK raises
    +-- AirCodeAPIError               the server answered with an HTTP error (4xx/5xx);
    |                                 carries .status, .code, .message, .details, .body (raw text)
    +-- AirCodeConnectionError        the server could not be reached (refused, DNS, reset)
        +-- AirCodeTimeout            the request timed out

``ValueError`` / ``TypeError`` are raised before any request for arguments the SDK
can check itself (e.g. an image that is neither a path, bytes nor a numpy array).
"""

from __future__ import annotations


class AirCodeError(Exception):
    """Base class of all aircode-db client errors."""


class AirCodeAPIError(AirCodeError):
    """The server answered with an error status and (normally) a JSON error body."""

    def __init__(self, status: int, code: str, message: str, *, body: str = "", details=None):
        super().__init__(f"{status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.details = details
        self.body = body


class AirCodeConnectionError(AirCodeError):
    """The server could not be reached."""


class AirCodeTimeout(AirCodeConnectionError):
    """The request did not finish within the client's timeout."""
