"""Decode uploaded images safely: JPEG or PNG only, size-checked before decoding."""

from __future__ import annotations

import io
import warnings

import numpy as np
from PIL import Image, UnidentifiedImageError

from aircode_server.errors import BadImage, PayloadTooLarge

ALLOWED_FORMATS = {"JPEG", "PNG"}
# The key-point extractors refuse smaller images (encoder/keypoints.py check_gray); saying
# so here makes a 1x1 upload a 422 instead of an encoder ValueError (a 500).
MIN_IMAGE_SIDE = 8


def decode_image(data: bytes, *, max_pixels: int) -> np.ndarray:
    """Return an H x W x 3 RGB uint8 array, or raise a 4xx error that says what is wrong."""
    if not data:
        raise BadImage("the 'image' part is empty")
    try:
        with warnings.catch_warnings():
            # Pillow warns (and later raises) on bombs; we check the size ourselves first.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
            fmt = img.format
            if fmt not in ALLOWED_FORMATS:
                raise BadImage(f"the 'image' part must be JPEG or PNG, got {fmt or 'an unknown format'}")
            w, h = img.size
            if w <= 0 or h <= 0:
                raise BadImage(f"image has no pixels ({w}x{h})")
            if w < MIN_IMAGE_SIDE or h < MIN_IMAGE_SIDE:
                raise BadImage(
                    f"image is {w}x{h}; the encoder needs at least {MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE} pixels",
                    details={"limit": "min_image_side", "value": MIN_IMAGE_SIDE},
                )
            if w * h > max_pixels:
                raise PayloadTooLarge(
                    f"image is {w}x{h} = {w * h} pixels, above the limit max_image_pixels={max_pixels}",
                    details={"limit": "max_image_pixels", "value": max_pixels},
                )
            img.load()
            rgb = np.asarray(img.convert("RGB"))
    except (BadImage, PayloadTooLarge):
        raise
    except Image.DecompressionBombError as exc:
        # Pillow refuses headers above ~179 M pixels in Image.open, before we see the size.
        raise PayloadTooLarge(
            f"image header claims more pixels than the limit max_image_pixels={max_pixels} ({exc})",
            details={"limit": "max_image_pixels", "value": max_pixels},
        ) from exc
    except UnidentifiedImageError as exc:
        raise BadImage("the 'image' part is not a JPEG or PNG image") from exc
    except (OSError, SyntaxError, ValueError) as exc:
        raise BadImage(f"the image could not be decoded (truncated or corrupt): {exc}") from exc
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise BadImage(f"decoded image has unsupported layout {rgb.shape} {rgb.dtype}")
    return np.ascontiguousarray(rgb)
