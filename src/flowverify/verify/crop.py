"""Detection crops as the paper takes them: the box padded to a square around its centre."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CropFrame:
    """Where a crop lies in the scene: top-left ``(x0, y0)`` and ``side`` (scene pixels).

    ``box_in_crop`` is the detector's box ``[x, y, w, h]`` in crop pixels (pixel centres at +0.5).
    The crop may extend past the image; those pixels are black.
    """

    x0: float
    y0: float
    side: float
    box_in_crop: tuple[float, float, float, float]


MAX_BOX_FACTOR = 4.0  # a box side above this many image sides is not cropped (see verify.inputs)
MIN_BOX_SIDE = 8  # pixels on a box's longer side: FlowMatchNet's smallest crop, for every matcher


class CropError(ValueError):
    """A detection that cannot be cropped (the reason is the message)."""


def check_box(image_shape: tuple, box_xywh) -> None:
    """Raise :class:`CropError` when ``box_xywh`` cannot be cropped from an image of
    ``image_shape`` (what :func:`square_crop` refuses, without copying any pixels)."""
    x, y, w, h = (float(v) for v in box_xywh)
    if not (np.isfinite([x, y, w, h]).all() and w > 0 and h > 0):
        raise CropError(f"box {list(box_xywh)} has zero area or non-finite values")
    if max(w, h) < MIN_BOX_SIDE:  # a crop of a few pixels carries no evidence to verify
        raise CropError(
            f"box {list(box_xywh)} is {w:g} x {h:g} pixels: at least {MIN_BOX_SIDE} on its "
            "longer side are needed"
        )
    ih, iw = image_shape[:2]
    if x >= iw or y >= ih or x + w <= 0 or y + h <= 0:
        raise CropError(f"box {list(box_xywh)} lies outside the {iw} x {ih} image")
    if max(w, h) > MAX_BOX_FACTOR * max(iw, ih):  # the crop would be mostly padding, and huge
        raise CropError(
            f"box {list(box_xywh)} is more than {MAX_BOX_FACTOR:g} times the {iw} x {ih} image"
        )


def square_crop(image: np.ndarray, box_xywh) -> tuple[np.ndarray, CropFrame]:
    """Crop ``image`` around ``box_xywh`` padded to a square (side = max(w, h))."""
    check_box(image.shape, box_xywh)
    x, y, w, h = (float(v) for v in box_xywh)
    ih, iw = image.shape[:2]
    side = max(w, h)
    x0, y0 = x + w / 2 - side / 2, y + h / 2 - side / 2
    xi0, yi0 = int(np.floor(x0)), int(np.floor(y0))
    n = int(np.ceil(side))
    out = np.zeros((n, n, 3), dtype=image.dtype)
    sx0, sy0 = max(xi0, 0), max(yi0, 0)
    sx1, sy1 = min(xi0 + n, iw), min(yi0 + n, ih)
    out[sy0 - yi0 : sy1 - yi0, sx0 - xi0 : sx1 - xi0] = image[sy0:sy1, sx0:sx1]
    return out, CropFrame(float(xi0), float(yi0), float(n), (x - xi0, y - yi0, w, h))
