"""Helpers and fixtures of the service tests: photo objects, scenes, real server processes.

Not a conftest.py: a second module named ``conftest`` would shadow tests/conftest.py for the
tests that import from it. Test modules import the fixtures they use from here.

Servers are ``python -m flowverify serve`` processes on 127.0.0.1 and a free port, stopped by
the fixture that started them; their log is printed when a test fails to start one.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx")
pytest.importorskip("torch")
skimage_data = pytest.importorskip("skimage.data")

import httpx  # noqa: E402

API_KEY = "test-key-0123456789"
START_TIMEOUT_S = 240  # model loading on a busy 2-core machine


def object_photo(photo: str, angle: float, size: int = 160) -> tuple[np.ndarray, np.ndarray]:
    """A photo cut to an ellipse on white, rotated: RGB ``[size x size x 3]`` and a bool mask."""
    img = cv2.resize(getattr(skimage_data, photo)(), (size, size), interpolation=cv2.INTER_AREA)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, 2)
    mask = np.zeros((size, size), np.uint8)
    c = size // 2
    cv2.ellipse(mask, (c, c), (int(size * 0.4), int(size * 0.46)), 0, 0, 360, 255, -1)
    rot = cv2.getRotationMatrix2D((c, c), angle, 1.0)
    img = cv2.warpAffine(img, rot, (size, size), borderValue=(255, 255, 255))
    mask = cv2.warpAffine(mask, rot, (size, size)) > 127
    img[~mask] = 255
    return np.ascontiguousarray(img[..., :3]), mask


def scene(photo: str, angle: float, at: tuple[int, int], side: int = 130) -> np.ndarray:
    """A 400 x 300 gravel scene with ``photo`` pasted at ``at`` (x, y), ``side`` px."""
    img = cv2.resize(np.repeat(skimage_data.gravel()[..., None], 3, 2), (400, 300))
    obj, mask = object_photo(photo, angle, side)
    x, y = at
    region = img[y : y + side, x : x + side]
    region[mask] = obj[mask]
    return img


def png(rgb: np.ndarray) -> bytes:
    order = cv2.COLOR_RGBA2BGRA if rgb.ndim == 3 and rgb.shape[2] == 4 else cv2.COLOR_RGB2BGR
    return cv2.imencode(".png", cv2.cvtColor(rgb, order))[1].tobytes()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A running ``flowverify serve`` process."""

    def __init__(self, args: list[str], log: Path, env: dict | None = None):
        self.args, self.log, self.port = args, log, free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "flowverify", "serve", *args, "--port", str(self.port)]
        self.proc = subprocess.Popen(
            cmd,
            stdout=open(log, "ab"),
            stderr=subprocess.STDOUT,
            env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})},
        )

    def wait_ready(self, timeout: float = START_TIMEOUT_S) -> Server:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(
                    f"server exited with {self.proc.returncode}:\n{self.log.read_text()[-3000:]}"
                )
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.5)
        self.stop()
        pytest.fail(f"server not ready after {timeout} s:\n{self.log.read_text()[-3000:]}")

    def kill9(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.kill9()


@contextmanager
def running(args: list[str], log: Path, env: dict | None = None):
    server = Server(args, log, env)
    try:
        yield server.wait_ready()
    finally:
        server.stop()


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
