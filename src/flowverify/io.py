"""Images, weights and the shared data folder: where files and arrays enter the library.

Images inside the library are ``[H x W x 3] uint8`` RGB; masks are ``[H x W] bool``.
"""

from __future__ import annotations

import os
import re
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from flowverify.errors import InputError

MAX_PIXELS = 100_000_000  # an image above 100 MP is refused before it is decoded
MIN_SIDE = 16  # pixels: a smaller template or photo carries nothing to match


def image_size(path: str | os.PathLike) -> tuple[int, int] | None:
    """``(width, height)`` from the file's header without decoding it (Pillow reads only the
    header); None when Pillow does not know the format (OpenCV may still read it). A missing
    file raises InputError."""
    import warnings

    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                return int(im.width), int(im.height)
    except FileNotFoundError:
        raise InputError("cannot read image: file not found", str(path)) from None
    except IsADirectoryError:
        raise InputError("cannot read image: it is a folder", str(path)) from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError):
        return None
    except Image.DecompressionBombError:
        raise InputError(f"image larger than {MAX_PIXELS // 10**6} MP", str(path)) from None


def check_pixels(path: str | os.PathLike) -> tuple[int, int] | None:
    """The header's ``(width, height)``; refuse more than MAX_PIXELS before any decoding."""
    size = image_size(path)
    if size is not None and size[0] * size[1] > MAX_PIXELS:
        raise InputError(
            f"image is {size[0]} x {size[1]} pixels, above the limit of {MAX_PIXELS // 10**6} MP",
            str(path),
        )
    return size


# a marker inside entropy-coded data: 0xFF followed by neither a stuffed 0x00, nor RST0-7, nor fill
_JPEG_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")
JPEG_SOI = b"\xff\xd8\xff"


def jpeg_truncated(data: bytes) -> bool:
    """Whether JPEG bytes end before their end-of-image marker (EOI), found by walking the
    marker segments by their lengths and each scan's entropy-coded data to the next marker (an
    EXIF thumbnail's EOI inside a segment does not count).

    OpenCV decodes a truncated JPEG file without an error (libjpeg prints "Premature end of JPEG
    file" and fills the rest grey), so the cut must be found before decoding. Bytes after the
    EOI (some cameras append data) are allowed, as libjpeg allows them."""
    pos, n = 2, len(data)
    while pos < n:
        ff = data.find(b"\xff", pos)
        if ff < 0 or ff + 1 >= n:
            return True
        marker = data[ff + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos = ff + 1
        elif marker == 0xD9:  # EOI
            return False
        elif marker in (0x00, 0x01) or 0xD0 <= marker <= 0xD7:  # no length field
            pos = ff + 2
        elif ff + 4 > n:
            return True
        else:
            pos = ff + 2 + int.from_bytes(data[ff + 2 : ff + 4], "big")
            if marker == 0xDA:  # start of scan: entropy-coded data up to the next marker
                found = _JPEG_MARKER.search(data, pos)
                if found is None:
                    return True
                pos = found.start()
    return True


def _truncated_jpeg_file(path: str | os.PathLike) -> bool:
    """Whether the file is a JPEG cut before its end (other formats: False; their decoders
    refuse a cut file themselves)."""
    try:
        with open(path, "rb") as fh:
            if fh.read(3) != JPEG_SOI:
                return False
            return jpeg_truncated(JPEG_SOI + fh.read())
    except OSError:
        return False  # the decoder reports it


def read_image(path: str | os.PathLike) -> np.ndarray:
    """RGB ``uint8`` image; grayscale is repeated to three channels; unreadable, truncated or
    above MAX_PIXELS raises InputError (the size is read from the header before decoding)."""
    check_pixels(path)
    if _truncated_jpeg_file(path):
        raise InputError("cannot read image: truncated JPEG (no end-of-image marker)", str(path))
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise InputError("cannot read image", str(path))
    if img.shape[0] * img.shape[1] > MAX_PIXELS:  # a format Pillow does not know
        raise InputError(f"image above the limit of {MAX_PIXELS // 10**6} MP", str(path))
    return rgb_from_decoded(img)


def rgb_from_decoded(img: np.ndarray) -> np.ndarray:
    """RGB ``uint8`` from what OpenCV decoded with ``IMREAD_UNCHANGED`` (gray, BGR or BGRA, of
    any depth): gray repeated to three channels, alpha dropped, deeper than 8 bit scaled by its
    maximum. The one conversion of :func:`read_image` and of the service's uploads."""
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:  # gray with alpha, as some decoders give it
        img = cv2.cvtColor(np.ascontiguousarray(img[..., 0]), cv2.COLOR_GRAY2RGB)
    if img.dtype != np.uint8:
        img = (img / max(1, img.max()) * 255).astype(np.uint8)
    return img


def read_mask(path: str | os.PathLike) -> np.ndarray | None:
    """A mask file as ``[H x W] uint8`` gray (None when unreadable or truncated; the caller
    names the object; above MAX_PIXELS raises InputError)."""
    check_pixels(path)
    if _truncated_jpeg_file(path):
        return None
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)


def as_rgb(image: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Return ``(rgb uint8 [H x W x 3], alpha or None)`` from a gray, RGB or RGBA array (float
    images in [0, 1] are scaled to 255); refuse what cannot be an image."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise InputError(
            f"{what} must be H x W (gray), H x W x 3 (RGB) or H x W x 4 (RGBA), got shape {img.shape}"
        )
    if img.dtype != np.uint8:
        if np.issubdtype(img.dtype, np.floating) and np.nanmax(img) <= 1.0:
            img = img * 255.0
        img = np.clip(np.nan_to_num(img), 0, 255).astype(np.uint8)
    alpha = img[..., 3] if img.shape[2] == 4 else None
    return np.ascontiguousarray(img[..., :3]), alpha


def to_gray(rgb: np.ndarray) -> np.ndarray:
    """``[H x W] uint8`` gray from RGB (a gray image is returned as it is)."""
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb


def resolve_weights(weights: str | os.PathLike, package: str, shipped: dict[str, str], what: str):
    """The file of shipped weights by name (``shipped``: name -> file in ``package``/weights/)
    or a user's file by path; a missing file raises InputError."""
    if str(weights) in shipped:
        path = resources.files(package) / "weights" / shipped[str(weights)]
    else:
        path = Path(weights)
    if not Path(str(path)).is_file():
        raise InputError(f"{what} weights not found: {weights}", str(path))
    return str(path)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """The one checkpoint loader of the package: CPU, tensors only (``weights_only``)."""
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)


def shared_data_dir() -> str:
    """The shared data folder (``eth80/``, ``bsds500/``, ``coco128/``, ``lmo/``, ...):
    ``$FLOWVERIFY_SHARED_DATA``, else ``../shared/data`` beside the source checkout this module
    lies in (``src/flowverify/io.py``), else ``shared/data`` under the working directory's
    parent (an installed wheel has no checkout: run from a clone's folder, or set the variable)."""
    if "FLOWVERIFY_SHARED_DATA" in os.environ:
        return os.environ["FLOWVERIFY_SHARED_DATA"]
    here = Path(__file__).resolve()
    if here.parent.parent.name == "src" and (here.parents[2] / "pyproject.toml").exists():
        return str(here.parents[3] / "shared" / "data")  # a source checkout
    return str(Path.cwd().resolve().parent / "shared" / "data")
