"""Shared fixtures: the authors' published W-RGBD files and small generated COCO worlds."""

from __future__ import annotations

from pathlib import Path

import pytest

from fuzzcount import (  # noqa: F401 (the fuzz suite's hooks)
    pytest_runtest_logreport,
    pytest_sessionfinish,
    pytest_terminal_summary,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session", autouse=True)
def _networks_on_torch():
    """The suite runs the networks on eager PyTorch (``$FLOWVERIFY_RUNTIME`` unless set: the
    detector's default is ONNX Runtime where installed); tests/match/test_runtime.py checks
    every runtime against it."""
    import os

    if os.environ.get("FLOWVERIFY_RUNTIME"):
        yield
        return
    os.environ["FLOWVERIFY_RUNTIME"] = "torch"
    yield
    del os.environ["FLOWVERIFY_RUNTIME"]


WRGBD_CATS = (1004, 1005, 1007, 1053, 1055, 1050, 1052, 1054, 1252)


def shared_data_dir() -> Path:
    """``$FLOWVERIFY_SHARED_DATA``, else ``../shared/data`` beside the repository."""
    from flowverify.io import shared_data_dir as default

    return Path(default())


@pytest.fixture(scope="session")
def wrgbd() -> Path:
    path = shared_data_dir() / "wrgbd-published"
    if not (path / "WRGBD_GT.json").exists():
        pytest.skip(f"published W-RGBD data not found at {path} (set FLOWVERIFY_SHARED_DATA)")
    return path


def generate_twice(tmp_path_factory, family: str, needs: str) -> Path:
    """Generate the tiny preset of a benchmark family twice (``a`` and ``b``, to compare bytes)."""
    from flowverify.cli import main

    data = shared_data_dir()
    if not (data / needs).exists():
        pytest.skip(f"{needs} not found under {data}")
    out = tmp_path_factory.mktemp(family)
    for name in ("a", "b"):
        args = [
            "bench",
            "generate",
            "--family",
            family,
            "--preset",
            "tiny",
            "--out",
            str(out / name),
            "--data",
            str(data),
        ]
        assert main(args) == 0
    return out


@pytest.fixture(scope="session")
def tiny_eth80(tmp_path_factory) -> Path:
    """The tiny eth80 benchmark's val and test splits, generated once per session."""
    from flowverify.cli import main

    data = shared_data_dir()
    if not (data / "eth80").exists():
        pytest.skip(f"eth80 not found under {data}")
    out = tmp_path_factory.mktemp("bench") / "eth80-tiny"
    args = ["bench", "generate", "--family", "eth80", "--preset", "tiny", "--out", str(out)]
    assert main([*args, "--data", str(data), "--splits", "val", "test"]) == 0
    return out


@pytest.fixture(scope="session")
def found(tmp_path_factory):
    """``find`` run once on :func:`worlds.verify_world`'s two objects and a folder of two photos
    of its scene (one named ``Scene 2.PNG``): ``(world, photos folder, output folder, exit
    code)``."""
    import shutil

    from flowverify.cli import main

    from worlds import verify_world

    world, _ = verify_world(tmp_path_factory.mktemp("found"))
    photos = world / "photos"
    photos.mkdir()
    shutil.copy(world / "scene.png", photos / "scene.png")
    shutil.copy(world / "scene.png", photos / "Scene 2.PNG")
    out = world / "out"
    code = main(["find", "--objects", str(world / "objects.json"), str(photos), "--out", str(out)])
    return world, photos, out, code
