"""Small worlds and the refusal contract shared by the hostile-input tests and the fuzz suite.

The contract of a refused command (docs/robustness.md): exit status 2, exactly one line on
stderr starting ``flowverify: error:``, no traceback, every input byte-for-byte unchanged, and no
new file anywhere in the folders it could write to (no partial output, no temporary file).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from flowverify.evaluate.worlds import random_world


def snapshot(folder: Path) -> dict[str, str]:
    """``{relative path: sha256}`` of every file under ``folder`` (hidden ones too)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def assert_refused(main, argv: list[str], capsys, folder: Path, message: str | None = None) -> str:
    """Run ``main(argv)`` and check the refusal contract against ``folder`` (which holds every
    input and output of the call); return the error line."""
    before = snapshot(folder)
    rc = main([str(a) for a in argv])
    captured = capsys.readouterr()
    err = captured.err
    assert rc == 2, f"exit {rc}, stderr {err!r}"
    assert err.startswith("flowverify: error:"), err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert "Traceback" not in err + captured.out
    if message is not None:
        assert message in err, err
    after = snapshot(folder)
    assert after == before, f"files changed: {set(after.items()) ^ set(before.items())}"
    return err


def eval_world(folder: Path, score_file: str = "FPrec.json") -> Path:
    """GT, detections (string image ids, int detection ids) and a score file in ``folder``
    (the world of tests/test_cli.py)."""
    gt, dets = random_world(8, n_images=12, string_ids=True)
    (folder / "gt.json").write_text(json.dumps(gt))
    (folder / "dets.json").write_text(json.dumps(dets))
    scores = [{"id": d["id"], "scores": [((d["id"] * 37) % 100) / 100, 0.5]} for d in dets]
    (folder / score_file).write_text(json.dumps(scores))
    return folder


def _texture(shape, seed):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (shape[0] // 4, shape[1] // 4, 3), dtype=np.uint8)
    return cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


def image_world(folder: Path) -> Path:
    """Two objects of 2 viewpoints (48 x 48 templates with masks), one 96 x 64 scene, its COCO
    images file (with width and height), three detections and two photos to enrol (plain
    background, alpha): what verify, show, detect and enroll read, small enough that SIFT
    verifies it in well under a second."""
    objects = []
    for cat, seed in ((1, 1), (2, 2)):
        files, masks = [], []
        for v in range(2):
            name = f"obj{cat}_{v}"
            cv2.imwrite(str(folder / f"{name}.png"), _texture((48, 48), seed * 10 + v))
            mask = np.zeros((48, 48), np.uint8)
            mask[6:42, 6:42] = 255
            cv2.imwrite(str(folder / f"{name}_mask.png"), mask)
            files.append(f"{name}.png")
            masks.append(f"{name}_mask.png")
        objects.append(
            {
                "category_id": cat,
                "category_name": f"object{cat}",
                "image_files": files,
                "mask_files": masks,
                "vp_names": ["a", "b"],
            }
        )
    (folder / "objects.json").write_text(json.dumps(objects))
    cv2.imwrite(str(folder / "scene.png"), _texture((64, 96), 7))
    images = {"images": [{"id": 1, "file_name": "scene.png", "width": 96, "height": 64}]}
    (folder / "images.json").write_text(json.dumps(images))
    dets = [
        {"id": 0, "image_id": 1, "category_id": 1, "bbox": [10.0, 8.0, 40.0, 40.0], "score": 0.9},
        {"id": 1, "image_id": 1, "category_id": 2, "bbox": [50.0, 10.0, 30.0, 30.0], "score": 0.7},
        {"id": 2, "image_id": 1, "category_id": 1, "bbox": [40.0, 20.0, 30.0, 40.0], "score": 0.4},
    ]
    (folder / "dets.json").write_text(json.dumps(dets))
    photo = np.full((80, 100, 3), 235, np.uint8)  # a photo to enrol: an object on plain white
    photo[20:60, 25:75] = _texture((40, 50), 3)
    cv2.imwrite(str(folder / "photo.png"), photo)
    alpha = np.zeros((80, 100), np.uint8)
    alpha[20:60, 25:75] = 255
    cv2.imwrite(str(folder / "photo_rgba.png"), np.dstack([photo, alpha]))
    return folder


def verify_args(folder: Path, out_dir: Path | str | None = None, **files) -> list[str]:
    """``verify`` on the image world (SIFT, one process); ``files`` replace its inputs."""
    names = {"coco": "images.json", "dets": "dets.json", "objects": "objects.json", **files}
    args = ["verify", "--coco", folder / names["coco"], "--image-root", folder]
    args += ["--dets", folder / names["dets"], "--objects", folder / names["objects"]]
    args += ["--matcher", "sift", "--jobs", "1", "--out-dir", out_dir or folder / "out"]
    return [str(a) for a in args]
