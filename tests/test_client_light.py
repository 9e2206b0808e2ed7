"""The SDK must stay light: no torch, faiss or fastapi in a robot's process."""

import inspect
import json
import subprocess
import sys

import numpy as np
import pytest

from aircode_client import AsyncClient, Client
from aircode_client._base import encode_image


def test_import_does_not_pull_heavy_packages():
    code = (
        "import sys, json, aircode_client, aircode_schemas;"
        "print(json.dumps([m for m in ('torch', 'faiss', 'fastapi', 'cv2', 'aircode_server') if m in sys.modules]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout.strip()) == []


def _public_methods(cls):
    return {
        name: inspect.signature(fn)
        for name, fn in inspect.getmembers(cls, inspect.isfunction)
        if not name.startswith("_")
    }


def test_sync_and_async_clients_have_the_same_methods():
    sync, asyn = _public_methods(Client), _public_methods(AsyncClient)
    assert set(sync) == set(asyn)
    for name in sync:
        assert sync[name] == asyn[name], name
        assert inspect.iscoroutinefunction(getattr(AsyncClient, name)), name


@pytest.mark.parametrize("shape", [(31, 17, 3), (20, 9)])
def test_numpy_images_are_sent_as_lossless_png(shape):
    from PIL import Image
    import io

    rng = np.random.default_rng(0)
    array = rng.integers(0, 255, shape, dtype=np.uint8)
    name, data, ctype = encode_image(array)
    assert ctype == "image/png"
    back = np.asarray(Image.open(io.BytesIO(data)))
    np.testing.assert_array_equal(back, array)


def test_bad_image_arguments_fail_before_any_request():
    with pytest.raises(TypeError, match="path, encoded bytes or a numpy array"):
        encode_image(12)
    with pytest.raises(ValueError, match="uint8"):
        encode_image(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        encode_image(np.zeros((4, 4, 4), np.uint8))


def test_connection_error_is_mapped():
    from aircode_client import AirCodeConnectionError

    with Client("http://127.0.0.1:9", timeout=2) as db:
        with pytest.raises(AirCodeConnectionError, match="could not reach"):
            db.health()
