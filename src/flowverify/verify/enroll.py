"""Enrollment: an object entry (published template-list schema) from a few photos.

Masks come, in this order, from the image's alpha channel, from a mask file given beside the
image (``<stem>_mask.png``), or are extracted: a plain-background threshold when the border of
the photo is nearly uniform, GrabCut otherwise. Extracted masks are saved next to the object
file for the user to inspect (``masks/<name>_<i>.png``), and the entry records how each was made.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from flowverify.errors import InputError
from flowverify.formats.atomic import read_json, write_json_atomic


def _largest_component(mask: np.ndarray) -> np.ndarray:
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), 8)
    if n <= 1:
        return mask.astype(bool)
    keep = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    out = (labels == keep).astype(np.uint8)
    # fill holes: flood the background from the border
    flood = out.copy()
    h, w = out.shape
    cv2.floodFill(flood, np.zeros((h + 2, w + 2), np.uint8), (0, 0), 1)
    return (out | (1 - flood)).astype(bool)


def extract_mask(rgb: np.ndarray, seed: int = 0) -> tuple[np.ndarray, str]:
    """Foreground mask of a product photo and the method used ("threshold" or "grabcut")."""
    h, w = rgb.shape[:2]
    b = max(2, min(h, w) // 20)
    border = np.concatenate(
        [
            rgb[:b].reshape(-1, 3),
            rgb[-b:].reshape(-1, 3),
            rgb[:, :b].reshape(-1, 3),
            rgb[:, -b:].reshape(-1, 3),
        ]
    ).astype(float)
    bg = np.median(border, axis=0)
    spread = np.percentile(np.linalg.norm(border - bg, axis=1), 95)
    if spread < 25:  # a plain background
        dist = np.linalg.norm(rgb.astype(float) - bg, axis=2)
        mask = cv2.morphologyEx(
            (dist > max(3 * spread, 30)).astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)
        )
        mask = _largest_component(mask)
        if mask.mean() > 0.01:
            return mask, "threshold"
    cv2.setRNGSeed(seed)
    gc = np.zeros((h, w), np.uint8)
    rect = (b, b, w - 2 * b, h - 2 * b)
    cv2.grabCut(
        cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
        gc,
        rect,
        np.zeros((1, 65)),
        np.zeros((1, 65)),
        5,
        cv2.GC_INIT_WITH_RECT,
    )
    mask = _largest_component(np.isin(gc, (cv2.GC_FGD, cv2.GC_PR_FGD)))
    return mask, "grabcut"


def enroll(
    out: str | os.PathLike, name: str, images: list[str], category_id: int | None = None
) -> dict:
    """Add (or replace) object ``name`` in the template list ``out``; return its entry."""
    out = Path(out)
    entries = read_json(out) if out.exists() else []
    if not isinstance(entries, list):
        raise InputError("not a template list", str(out))
    if not images:
        raise InputError("enroll needs at least one image")
    root = out.parent
    (root / "masks").mkdir(parents=True, exist_ok=True)
    files, masks, how = [], [], []
    for i, path in enumerate(images):
        raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise InputError("cannot read image", path)
        if raw.ndim == 2:
            raw = cv2.cvtColor(raw, cv2.COLOR_GRAY2BGR)
        side_mask = Path(path).with_name(Path(path).stem + "_mask.png")
        if raw.shape[2] == 4 and raw[..., 3].min() < 255:
            mask, method = raw[..., 3] > 127, "alpha"
        elif side_mask.exists():
            m = cv2.imread(str(side_mask), cv2.IMREAD_GRAYSCALE)
            if m is None or m.shape != raw.shape[:2]:
                raise InputError(
                    "mask file is unreadable or not the size of its image", str(side_mask)
                )
            mask, method = m > 127, "mask file"
        else:
            mask, method = extract_mask(cv2.cvtColor(raw[..., :3], cv2.COLOR_BGR2RGB))
        if not mask.any():
            raise InputError(f"no object found ({method})", path)
        mask_path = root / "masks" / f"{name}_{i}.png"
        cv2.imwrite(str(mask_path), mask.astype(np.uint8) * 255)
        files.append(os.path.relpath(Path(path).resolve(), root.resolve()))
        masks.append(os.path.relpath(mask_path, root))
        how.append(method)
    others = [e for e in entries if e.get("category_name") != name]
    cid = (
        category_id
        if category_id is not None
        else 1 + max([e["category_id"] for e in others] + [0])
    )
    if any(e["category_id"] == cid for e in others):
        raise InputError(f"category id {cid} is taken by another object", str(out))
    entry = {
        "category_id": cid,
        "category_name": name,
        "image_files": files,
        "mask_files": masks,
        "vp_names": [str(i) for i in range(len(files))],
        "mask_sources": how,
    }
    write_json_atomic(out, [*others, entry], indent=2)
    return entry


__all__ = ["enroll", "extract_mask"]
