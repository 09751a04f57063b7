"""A small verify world for tests: real photo objects pasted into a real background
(scikit-image's sample photos), with the template list, images file and detections.

Shared by the verifier's tests and the engines' tests.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from skimage import data as skimage_data


def _object(photo, angle):
    img = cv2.resize(getattr(skimage_data, photo)(), (200, 200), interpolation=cv2.INTER_AREA)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, 2)
    mask = np.zeros((200, 200), np.uint8)
    cv2.ellipse(mask, (100, 100), (80, 92), 0, 0, 360, 255, -1)
    rot = cv2.getRotationMatrix2D((100, 100), angle, 1.0)
    img = cv2.warpAffine(img, rot, (200, 200), borderValue=(255, 255, 255))
    mask = cv2.warpAffine(mask, rot, (200, 200))
    img[mask == 0] = 255
    return img, mask


def verify_world(root: Path):
    """Two objects (3 viewpoints each), a scene with one of them pasted in, an unreadable image
    and six detections (true, wrong object, background, outside, unknown object, unreadable
    image) in ``root``; gives ``(root, detection records)``."""
    objects = []
    for cat, photo in ((1, "astronaut"), (2, "coffee")):
        files, masks = [], []
        for v, angle in enumerate((-15, 0, 15)):
            img, mask = _object(photo, angle)
            cv2.imwrite(str(root / f"{photo}_{v}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(root / f"{photo}_{v}_mask.png"), mask)
            files.append(f"{photo}_{v}.png")
            masks.append(f"{photo}_{v}_mask.png")
        objects.append(
            {
                "category_id": cat,
                "category_name": photo,
                "image_files": files,
                "mask_files": masks,
                "vp_names": ["a", "b", "c"],
            }
        )
    (root / "objects.json").write_text(json.dumps(objects))
    scene = cv2.resize(np.repeat(skimage_data.gravel()[..., None], 3, 2), (480, 360))
    obj, mask = _object("astronaut", 5)
    obj = cv2.resize(obj, (150, 150))
    mask = cv2.resize(mask, (150, 150)) > 127
    region = scene[100:250, 200:350]
    region[mask] = obj[mask]
    cv2.imwrite(str(root / "scene.png"), cv2.cvtColor(scene, cv2.COLOR_RGB2BGR))
    (root / "broken.png").write_bytes(b"not an image")
    images = {
        "images": [{"id": "s", "file_name": "scene.png"}, {"id": "b", "file_name": "broken.png"}]
    }
    (root / "images.json").write_text(json.dumps(images))
    box = [207.0, 104.0, 136.0, 143.0]  # the pasted object's visible extent
    dets = [
        {"id": 0, "image_id": "s", "category_id": 1, "bbox": box, "score": 0.6},  # true
        {"id": 1, "image_id": "s", "category_id": 2, "bbox": box, "score": 0.4},  # wrong object
        {
            "id": 2,
            "image_id": "s",
            "category_id": 1,
            "bbox": [10, 200, 120, 120],
            "score": 0.8,
        },  # background
        {
            "id": 3,
            "image_id": "s",
            "category_id": 1,
            "bbox": [900, 900, 50, 50],
            "score": 0.5,
        },  # outside
        {"id": 4, "image_id": "s", "category_id": 7, "bbox": box, "score": 0.5},  # unknown object
        {"id": 5, "image_id": "b", "category_id": 1, "bbox": box, "score": 0.5},  # unreadable image
    ]
    (root / "dets.json").write_text(json.dumps(dets))
    return root, dets


def verify_scenes(root: Path, dets: list, n: int, seed: int = 0) -> tuple[Path, Path]:
    """``n`` images of :func:`verify_world`'s scene (ids 100, 101, ...) and its unreadable image
    (id 99) between them, with the scene's five detections on each (boxes shifted by the image's index,
    so that the images' verdicts differ) in a shuffled order: the input order is not the image
    order, which a sharded engine must restore. Gives the images and detections files."""
    rng = np.random.default_rng(seed)
    images = [{"id": 100 + k, "file_name": "scene.png"} for k in range(n)]
    images.insert(n // 2, {"id": 99, "file_name": "broken.png"})  # ids of one type per file
    records = []
    for k in range(n):
        for d in dets[:5]:
            x, y, w, h = d["bbox"]
            box = [x + 2 * k, y - k, w, h] if x < 500 else [x, y, w, h]
            records.append(dict(d, image_id=100 + k, bbox=box))
    records.append(dict(dets[5], image_id=99))
    records = [records[i] for i in rng.permutation(len(records))]
    for i, r in enumerate(records):
        r["id"] = 1000 + i
    (root / f"images_{n}.json").write_text(json.dumps({"images": images}))
    (root / f"dets_{n}.json").write_text(json.dumps(records))
    return root / f"images_{n}.json", root / f"dets_{n}.json"
