"""Triangle meshes: an ASCII or binary PLY reader and a z-buffered CPU rasteriser (numpy and
OpenCV, no GL), for masks of real photos from a mesh and its pose (the BOP import) and for
templates rendered from a mesh.

**Coordinates.** The mesh in its own frame (BOP: millimetres); a pose ``R [3 x 3]``, ``t [3]``
maps it into the camera frame (``x_cam = R x + t``, camera looking down +z); ``K [3 x 3]`` the
pinhole intrinsics; image pixels with centres at +0.5 (OpenCV's convention in ``K``).

**Rasterising.** Every face in front of the camera is projected and filled (OpenCV's
``fillConvexPoly`` at 1/16-pixel precision, so that a face smaller than a pixel still marks the
pixel it falls in: the mask of a mesh of tiny faces has no holes). Visibility is a z-buffer at
face granularity: faces are drawn from the farthest to the nearest by their mean depth, so each
pixel keeps its nearest face (exact where faces do not interpenetrate, which a closed surface
mesh satisfies). The result holds each pixel's face index, depth and colour.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from flowverify.errors import InputError

SUBPIXEL_BITS = 4  # fillConvexPoly's fractional bits: 1/16 pixel
NEAR = 1e-6  # faces with a vertex nearer than this (the mesh's units) to the camera plane are not drawn


@dataclass(frozen=True)
class Mesh:
    """``vertices [V x 3] float64`` (the mesh's frame), ``faces [F x 3] int64`` (vertex
    indices), ``colours [V x 3] uint8`` RGB (grey where the file has none)."""

    vertices: np.ndarray
    faces: np.ndarray
    colours: np.ndarray

    @property
    def diameter(self) -> float:
        """The largest distance between two vertices of the bounding box's corners (an upper
        bound of the mesh's diameter, in its units)."""
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))


@dataclass(frozen=True)
class Render:
    """A rasterised view: ``face [H x W] int32`` (-1: background), ``depth [H x W] float32``
    (the camera frame's z of the pixel's face; inf: background), ``rgb [H x W x 3] uint8``."""

    face: np.ndarray
    depth: np.ndarray
    rgb: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.face >= 0


_PLY_TYPES = {
    "char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
    "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
    "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8",
}  # fmt: skip


def read_ply(path: str | Path) -> Mesh:
    """A triangle mesh from a PLY file (ASCII or binary little-endian; vertex ``x y z`` and
    optional ``red green blue``, faces as vertex-index lists of 3). InputError for anything
    else, naming the file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read mesh ({exc.strerror})", str(path)) from None
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InputError("not a PLY file", str(path))
    body_at = data.index(b"\n", end) + 1
    header = data[:end].decode("ascii", "replace").splitlines()
    fmt, elements = None, []
    for line in header:
        words = line.split()
        if not words:
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append([words[1], int(words[2]), []])
        elif words[0] == "property" and elements:
            elements[-1][2].append(words[1:])
    if fmt not in ("ascii", "binary_little_endian"):
        raise InputError(f"PLY format {fmt!r} is not read (ascii or binary_little_endian)", path)
    names = [e[0] for e in elements]
    if "vertex" not in names or "face" not in names:
        raise InputError("a PLY mesh needs vertex and face elements", str(path))
    try:
        reader = _read_ascii if fmt == "ascii" else _read_binary
        tables = reader(data[body_at:], elements)
    except (ValueError, IndexError, KeyError) as exc:
        raise InputError(f"malformed PLY body ({exc})", str(path)) from None
    vert = tables["vertex"]
    xyz = np.stack([vert["x"], vert["y"], vert["z"]], 1).astype(np.float64)
    if all(c in vert for c in ("red", "green", "blue")):
        rgb = np.stack([vert["red"], vert["green"], vert["blue"]], 1).astype(np.uint8)
    else:
        rgb = np.full((len(xyz), 3), 160, np.uint8)
    faces = tables["face"]
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError("only triangle faces are read", str(path))
    if len(faces) and (faces.min() < 0 or faces.max() >= len(xyz)):
        raise InputError("a face refers to a vertex that does not exist", str(path))
    if not np.isfinite(xyz).all():
        raise InputError("non-finite vertex coordinates", str(path))
    return Mesh(xyz, faces.astype(np.int64), rgb)


def _read_ascii(body: bytes, elements: list) -> dict:
    lines = body.decode("ascii", "replace").split("\n")
    at, out = 0, {}
    for name, count, props in elements:
        rows = lines[at : at + count]
        at += count
        if len(rows) < count:
            raise ValueError(f"{name}: {len(rows)} of {count} rows")
        if props and props[0][0] == "list":
            table = [row.split() for row in rows]
            out[name] = np.array([[int(v) for v in r[1 : 1 + int(r[0])]] for r in table])
        else:
            values = np.array([row.split()[: len(props)] for row in rows], dtype=np.float64)
            out[name] = {p[-1]: values[:, j] for j, p in enumerate(props)}
    return out


def _read_binary(body: bytes, elements: list) -> dict:
    at, out = 0, {}
    for name, count, props in elements:
        if props and props[0][0] == "list":
            count_t, index_t = _PLY_TYPES[props[0][1]], _PLY_TYPES[props[0][2]]
            row = np.dtype([("n", "<" + count_t), ("v", "<" + index_t, 3)])
            table = np.frombuffer(body, row, count, at)
            if count and not (table["n"] == 3).all():
                raise ValueError("only triangle faces are read")
            out[name] = table["v"].astype(np.int64)
            at += row.itemsize * count
        else:
            row = np.dtype([(p[-1], "<" + _PLY_TYPES[p[0]]) for p in props])
            table = np.frombuffer(body, row, count, at)
            out[name] = {p[-1]: table[p[-1]] for p in props}
            at += row.itemsize * count
    return out


def render(
    mesh: Mesh, rotation: np.ndarray, translation: np.ndarray, camera: np.ndarray, size: tuple
) -> Render:
    """Rasterise ``mesh`` at the pose (``rotation [3 x 3]``, ``translation [3]``, the mesh's
    units) through ``camera`` (``K [3 x 3]``) into an image of ``size`` ``(width, height)``."""
    w, h = int(size[0]), int(size[1])
    r = np.asarray(rotation, np.float64).reshape(3, 3)
    t = np.asarray(translation, np.float64).reshape(3)
    k = np.asarray(camera, np.float64).reshape(3, 3)
    cam = mesh.vertices @ r.T + t
    z = cam[:, 2]
    front = (z[mesh.faces] > NEAR).all(axis=1)
    faces = np.flatnonzero(front)
    px = cam @ k.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = px[:, :2] / px[:, 2:3]  # K in OpenCV's convention: pixel i's centre at i
    tri = uv[mesh.faces[faces]]
    inside = (
        (tri[..., 0].max(1) >= -1)
        & (tri[..., 0].min(1) <= w)
        & (tri[..., 1].max(1) >= -1)
        & (tri[..., 1].min(1) <= h)
    )
    faces, tri = faces[inside], tri[inside]
    depth = z[mesh.faces[faces]].mean(axis=1)
    order = np.argsort(-depth, kind="stable")  # far to near: the nearest is drawn last
    points = np.round(tri[order] * (1 << SUBPIXEL_BITS)).astype(np.int32)
    index = np.full((h, w), -1, np.int32)
    for j, poly in enumerate(points):
        cv2.fillConvexPoly(index, poly, int(j), cv2.LINE_8, SUBPIXEL_BITS)
    drawn = index >= 0
    face = np.full((h, w), -1, np.int32)
    face[drawn] = faces[order][index[drawn]]
    out_depth = np.full((h, w), np.inf, np.float32)
    out_depth[drawn] = depth[order][index[drawn]]
    rgb = np.zeros((h, w, 3), np.uint8)
    colours = mesh.colours[mesh.faces].mean(axis=1).round().astype(np.uint8)
    rgb[drawn] = colours[face[drawn]]
    return Render(face, out_depth, rgb)


def visible_masks(renders: list[Render]) -> list[np.ndarray]:
    """Each render's pixels not hidden by a nearer one of the others (objects of one scene
    rendered at their poses): ``[H x W] bool`` each."""
    if not renders:
        return []
    depth = np.stack([r.depth for r in renders])
    nearest = depth.argmin(axis=0)
    return [r.mask & (nearest == i) for i, r in enumerate(renders)]
