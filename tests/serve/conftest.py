"""Fixtures of the service tests: a tiny world (two photo objects, scenes with one pasted in)
and a module-wide SIFTVerify server; the helpers live in serve_world.py."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from serve_world import API_KEY, object_photo, running, scene


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> Path:
    """``objects.json`` with two objects of three views (ids 1, 2) and scenes ``scene_*.png``."""
    root = tmp_path_factory.mktemp("serve_world")
    entries = []
    for cat, photo in ((1, "astronaut"), (2, "coffee")):
        files, masks = [], []
        for v, angle in enumerate((-15, 0, 15)):
            img, mask = object_photo(photo, angle)
            cv2.imwrite(str(root / f"{photo}_{v}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(root / f"{photo}_{v}_mask.png"), mask.astype(np.uint8) * 255)
            files.append(f"{photo}_{v}.png")
            masks.append(f"{photo}_{v}_mask.png")
        entries.append(
            {
                "category_id": cat,
                "category_name": photo,
                "image_files": files,
                "mask_files": masks,
                "vp_names": ["a", "b", "c"],
            }
        )
    (root / "objects.json").write_text(json.dumps(entries))
    layouts = [("astronaut", 5, (150, 90)), ("coffee", -5, (60, 120)), ("astronaut", 10, (230, 40))]
    for k, (photo, angle, at) in enumerate(layouts):
        cv2.imwrite(
            str(root / f"scene_{k}.png"), cv2.cvtColor(scene(photo, angle, at), cv2.COLOR_RGB2BGR)
        )
    return root


@pytest.fixture(scope="module")
def sift_server(world, tmp_path_factory):
    """SIFTVerify (fast, deterministic) with a store, an API key and small limits."""
    tmp = tmp_path_factory.mktemp("sift_server")
    args = [
        "--objects", str(world / "objects.json"),
        "--store", str(tmp / "store"),
        "--matcher", "sift",
        "--api-key", API_KEY,
        "--max-body-mb", "2",
        "--max-pixels", "1000000",
        "--max-photos", "4",
        "--threads", "2",
    ]  # fmt: skip
    with running(args, tmp / "server.log") as server:
        yield server
