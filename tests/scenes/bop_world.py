"""A tiny BOP scene folder made by the tests: two coloured boxes (PLY meshes) on a textured
background, seen in a few frames at known poses through a known camera, with BOP's
``scene_gt.json``, ``scene_gt_info.json`` and ``scene_camera.json``. No real photo is used."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from flowverify.scenes.mesh import Mesh, render, visible_masks

SIZE = (160, 120)  # width, height
K = np.array([[260.0, 0.0, 80.0], [0.0, 260.0, 60.0], [0.0, 0.0, 1.0]])
# object id -> (half sides in mm, colour RGB)
OBJECTS = {1: ((20.0, 14.0, 10.0), (200, 40, 40)), 2: ((12.0, 12.0, 12.0), (40, 60, 210))}
# per frame: object id -> (x, y, z) in mm, and a turn about the camera's y axis
FRAMES = {
    0: {1: (-25.0, 0.0, 400.0), 2: (30.0, 10.0, 420.0)},
    3: {1: (-20.0, -10.0, 380.0), 2: (35.0, 0.0, 400.0)},
    7: {1: (0.0, 5.0, 400.0), 2: (2.0, 5.0, 520.0)},  # object 2 almost hidden behind 1
    10: {1: (20.0, 0.0, 390.0), 2: (-30.0, 5.0, 410.0)},
    12: {1: (25.0, -5.0, 420.0), 2: (-25.0, -10.0, 380.0)},
}


def box_mesh(half: tuple, colour: tuple) -> Mesh:
    """A box centred at the origin, its 12 triangles wound outwards."""
    x, y, z = half
    v = np.array([[sx * x, sy * y, sz * z] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return Mesh(v.astype(float), np.array(faces), np.tile(np.array(colour, np.uint8), (8, 1)))


def write_ply(path: Path, mesh: Mesh, binary: bool = False) -> None:
    head = (
        f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\n"
        f"element vertex {len(mesh.vertices)}\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {len(mesh.faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    if not binary:
        rows = [
            f"{a} {b} {c} {r} {g} {bl}"
            for (a, b, c), (r, g, bl) in zip(mesh.vertices, mesh.colours, strict=True)
        ]
        rows += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
        path.write_text(head + "\n".join(rows) + "\n")
        return
    vert = np.dtype(
        [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")]
    )
    v = np.zeros(len(mesh.vertices), vert)
    v["x"], v["y"], v["z"] = mesh.vertices.T
    v["r"], v["g"], v["b"] = mesh.colours.T
    f = np.zeros(len(mesh.faces), np.dtype([("n", "u1"), ("i", "<i4", 3)]))
    f["n"], f["i"] = 3, mesh.faces
    path.write_bytes(head.encode() + v.tobytes() + f.tobytes())


def turn(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def make_bop(root: Path, scene_id: str = "000001") -> tuple[Path, Path]:
    """``(scene folder, models folder)`` of the tiny BOP set under ``root``."""
    models, scene = root / "models", root / "test" / scene_id
    models.mkdir(parents=True)
    (scene / "rgb").mkdir(parents=True)
    meshes = {o: box_mesh(half, colour) for o, (half, colour) in OBJECTS.items()}
    for o, mesh in meshes.items():
        write_ply(models / f"obj_{o:06d}.ply", mesh, binary=o == 2)
    rng = np.random.default_rng(0)
    gt, info, cams = {}, {}, {}
    for im, poses in FRAMES.items():
        rows, renders = [], []
        for o, t in poses.items():
            r = turn(0.3 * o + 0.1 * im)
            renders.append(render(meshes[o], r, t, K, SIZE))
            rows.append({"cam_R_m2c": r.ravel().tolist(), "cam_t_m2c": list(t), "obj_id": o})
        image = rng.integers(90, 160, (SIZE[1], SIZE[0], 3)).astype(np.uint8)
        vis = visible_masks(renders)
        for rend, mask in zip(renders, vis, strict=True):
            image[mask] = rend.rgb[mask]
        cv2.imwrite(str(scene / "rgb" / f"{im:06d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        gt[str(im)] = rows
        info[str(im)] = [_info(rend.mask, mask) for rend, mask in zip(renders, vis, strict=True)]
        cams[str(im)] = {"cam_K": K.ravel().tolist(), "depth_scale": 1.0}
    for name, data in (("scene_gt", gt), ("scene_gt_info", info), ("scene_camera", cams)):
        (scene / f"{name}.json").write_text(json.dumps(data))
    return scene, models


def _box(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return [-1, -1, -1, -1]
    return [
        int(xs.min()),
        int(ys.min()),
        int(xs.max() - xs.min() + 1),
        int(ys.max() - ys.min() + 1),
    ]


def _info(full: np.ndarray, visible: np.ndarray) -> dict:
    return {
        "bbox_obj": _box(full),
        "bbox_visib": _box(visible),
        "px_count_all": int(full.sum()),
        "px_count_visib": int(visible.sum()),
        "visib_fract": float(visible.sum() / max(full.sum(), 1)),
    }
