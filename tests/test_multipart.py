"""The server's multipart reader: parts by name, large binary parts intact, broken bodies -> 4xx errors."""

from __future__ import annotations

import os

import httpx
import pytest

from aircode_server.api.deps import parse_multipart
from aircode_server.errors import BadMetadata


def _encode(files: dict) -> tuple[bytes, str]:
    request = httpx.Request("POST", "http://x/", files=files)
    return request.read(), request.headers["content-type"]


def test_parts_come_back_byte_for_byte_also_above_the_spool_size():
    blob = os.urandom(3 * 1024 * 1024 + 17)  # above starlette's 1 MB spool threshold
    body, ctype = _encode({"descriptors": ("d.npy", blob, "application/octet-stream"), "metadata": (None, b'{"k": 3}')})
    parts = parse_multipart(body, ctype)
    assert set(parts) == {"descriptors", "metadata"}
    assert parts["descriptors"] == blob
    assert parts["metadata"] == b'{"k": 3}'


def test_a_part_that_contains_boundary_like_bytes_is_kept_whole():
    body, ctype = _encode({"image": ("a.bin", b"\r\n--not-the-boundary\r\n" * 100, "application/octet-stream")})
    assert parse_multipart(body, ctype)["image"] == b"\r\n--not-the-boundary\r\n" * 100


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda body, ctype: (body, "multipart/form-data"), "no boundary"),
        (lambda body, ctype: (body[: len(body) // 2], ctype), "ends before the closing boundary"),
        (lambda body, ctype: (body.replace(b"Content-Disposition", b"X-Other"), ctype), "no Content-Disposition"),
        (lambda body, ctype: (body.replace(b'name="b"', b'name="a"'), ctype), "more than once"),
    ],
)
def test_broken_bodies_are_bad_metadata(mutate, message):
    body, ctype = _encode({"a": (None, b"1"), "b": (None, b"2")})
    body, ctype = mutate(body, ctype)
    with pytest.raises(BadMetadata, match=message) as info:
        parse_multipart(body, ctype)
    assert info.value.code == "invalid_multipart"


def test_too_many_parts_is_rejected():
    body, ctype = _encode({f"p{i}": (None, b"x") for i in range(5)})
    assert len(parse_multipart(body, ctype, max_parts=5)) == 5
    with pytest.raises(BadMetadata, match="more than 4 parts"):
        parse_multipart(body, ctype, max_parts=4)
