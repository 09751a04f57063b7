"""Uploaded bytes to the library's image array, refusing bombs before they are decoded.

The header is read with Pillow (width and height, no pixel data); only when ``w * h`` is within
the limit are the bytes decoded, by OpenCV, and converted by
:func:`flowverify.io.rgb_from_decoded`, the conversion of :func:`flowverify.io.read_image` (so an
upload gives the same array as reading the same file from disk, and the same detections).
"""

from __future__ import annotations

import io
import warnings

import cv2
import numpy as np

from flowverify.io import jpeg_truncated, rgb_from_decoded
from flowverify.serve.errors import ApiError

FORMATS = ("PNG", "JPEG", "BMP", "TIFF", "WEBP", "PPM")


def image_size(data: bytes, what: str = "image") -> tuple[int, int, str]:
    """``(width, height, format)`` from the header alone; ApiError when it is not an image."""
    from PIL import Image, UnidentifiedImageError

    if not data:
        raise ApiError(400, "empty_image", f"{what} is empty (0 bytes)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the pixel limit is ours, checked below
            with Image.open(io.BytesIO(data)) as im:
                w, h, fmt = im.size[0], im.size[1], str(im.format)
    except Image.DecompressionBombError as exc:
        raise ApiError(413, "too_many_pixels", f"{what}: {exc}") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise ApiError(
            415, "not_an_image", f"{what} is not a readable image ({type(exc).__name__})"
        ) from None
    if fmt not in FORMATS:
        raise ApiError(415, "unsupported_format", f"{what} is {fmt}; send one of {FORMATS}")
    return w, h, fmt


def decode_image(data: bytes, max_pixels: int, what: str = "image") -> np.ndarray:
    """RGB ``uint8 [H x W x 3]``, as :func:`flowverify.io.read_image` reads the same file."""
    return rgb_from_decoded(_decode(data, max_pixels, what))


def decode_rgba(data: bytes, max_pixels: int, what: str = "image") -> np.ndarray:
    """RGB ``uint8 [H x W x 3]`` as :func:`decode_image`, or RGBA ``[H x W x 4]`` when the image
    has an alpha channel (scaled to 8 bit by its type's range)."""
    img = _decode(data, max_pixels, what)
    rgb = rgb_from_decoded(img)
    if img.ndim == 2 or img.shape[2] not in (2, 4):
        return rgb
    alpha = img[..., -1]
    if alpha.dtype != np.uint8:
        top = np.iinfo(alpha.dtype).max if alpha.dtype.kind in "ui" else max(1.0, alpha.max())
        alpha = (alpha.astype(np.float64) / top * 255).astype(np.uint8)
    return np.dstack([rgb, alpha])


def _decode(data: bytes, max_pixels: int, what: str) -> np.ndarray:
    """OpenCV's array of the bytes (``IMREAD_UNCHANGED``), once the header is within the limit."""
    w, h, fmt = image_size(data, what)
    if w * h > max_pixels:
        raise ApiError(
            413,
            "too_many_pixels",
            f"{what} is {w} x {h} = {w * h} pixels; the limit is {max_pixels}",
        )
    if fmt == "JPEG" and jpeg_truncated(data):  # (OpenCV may decode it partly)
        raise ApiError(400, "corrupt_image", f"{what}: the JPEG data is truncated")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0 or img.shape[0] * img.shape[1] > max_pixels:
        raise ApiError(400, "corrupt_image", f"{what}: the {fmt} data cannot be decoded")
    return img


def encode_png(rgb_or_rgba: np.ndarray) -> bytes:
    """PNG bytes of an RGB or RGBA ``uint8`` array (lossless, so a round trip is exact)."""
    order = cv2.COLOR_RGBA2BGRA if rgb_or_rgba.shape[-1] == 4 else cv2.COLOR_RGB2BGR
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb_or_rgba, order))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()
