"""A small CPU renderer of textured convex objects with exact correspondences (no GPU, no GL).

Why this design: the objects the paper cares about (boxes, cans, bottles) are well approximated by
convex polyhedra with planar faces (a cylinder is a prism of narrow faces). Every face maps its
texture rectangle to the image by a homography under a pinhole camera, so OpenCV's
``warpPerspective`` renders it exactly, back-face culling resolves visibility for a convex body
without a z-buffer, and the same homographies give *exact* dense correspondences between any two
views: a pixel of view A lies on face f at texture point u = H_f,A^-1(x); its position in view B
is H_f,B(u), visible when face f faces the camera in B and owns that pixel.

Coordinates: object frame in metres, camera looking down +z, image pixels with centres at +0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Face:
    """A planar convex polygon: corners ``[K x 3]`` (object frame, K >= 4, ordered so that the
    outward normal is ``(c3 - c0) x (c1 - c0)``) and their texture coordinates ``uv [K x 2]``."""

    corners: np.ndarray
    uv: np.ndarray


def _rect(u0: float, v0: float, u1: float, v1: float) -> np.ndarray:
    return np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]], float)


def box(w: float, h: float, d: float, tex_w: int, tex_h: int) -> list[Face]:
    """A box centred at the origin; the texture is a cross-free strip: front | right | back | left
    over the width, top and bottom taken from the first and last 12 % of the height."""
    x, y, z = w / 2, h / 2, d / 2
    strip = [w, d, w, d]
    edges = np.cumsum([0, *strip]) / sum(strip) * tex_w
    v_top, v_bot = 0.12 * tex_h, 0.88 * tex_h
    sides = [
        [
            (-x, y, z),
            (x, y, z),
            (x, -y, z),
            (-x, -y, z),
        ],  # front (+z), corners: top-left, top-right, bottom-right, bottom-left
        [(x, y, z), (x, y, -z), (x, -y, -z), (x, -y, z)],  # right (+x)
        [(x, y, -z), (-x, y, -z), (-x, -y, -z), (x, -y, -z)],  # back (-z)
        [(-x, y, -z), (-x, y, z), (-x, -y, z), (-x, -y, -z)],  # left (-x)
    ]
    faces = [
        Face(np.array(c, float), _rect(edges[i], v_top, edges[i + 1], v_bot))
        for i, c in enumerate(sides)
    ]
    faces.append(
        Face(
            np.array([(-x, y, -z), (x, y, -z), (x, y, z), (-x, y, z)], float),
            _rect(edges[0], 0, edges[1], v_top),
        )
    )  # top
    faces.append(
        Face(
            np.array([(-x, -y, z), (x, -y, z), (x, -y, -z), (-x, -y, -z)], float),
            _rect(edges[0], v_bot, edges[1], tex_h),
        )
    )  # bottom
    return faces


def cylinder(radius: float, h: float, tex_w: int, tex_h: int, segments: int = 24) -> list[Face]:
    """A can: ``segments`` side faces wrapping the middle 84 % of the texture once around, and
    two polygonal caps textured from discs in the top and bottom 8 % bands."""
    faces = []
    a = np.linspace(0, 2 * np.pi, segments + 1)
    for i in range(segments):
        p0 = (radius * np.sin(a[i]), radius * np.cos(a[i]))
        p1 = (radius * np.sin(a[i + 1]), radius * np.cos(a[i + 1]))
        corners = np.array(
            [
                (p0[0], h / 2, p0[1]),
                (p1[0], h / 2, p1[1]),
                (p1[0], -h / 2, p1[1]),
                (p0[0], -h / 2, p0[1]),
            ]
        )
        faces.append(
            Face(
                corners,
                _rect(tex_w * i / segments, 0.08 * tex_h, tex_w * (i + 1) / segments, 0.92 * tex_h),
            )
        )
    band = 0.08 * tex_h
    ring = a[:-1]
    for y, v_c, order in ((h / 2, band / 2, -1), (-h / 2, tex_h - band / 2, 1)):
        ang = ring[::order]
        corners = np.stack([radius * np.sin(ang), np.full_like(ang, y), radius * np.cos(ang)], 1)
        uv = np.stack([band + band / 2 * np.sin(ang), v_c + band / 2 * np.cos(ang)], 1)
        faces.append(Face(corners, uv))
    return faces


def rotation(azimuth_deg: float, elevation_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Object-to-camera rotation: turn the object by azimuth about its vertical axis, then tilt the
    camera down by elevation, then roll."""
    az, el, ro = np.deg2rad([azimuth_deg, elevation_deg, roll_deg])
    ry = np.array([[np.cos(az), 0, np.sin(az)], [0, 1, 0], [-np.sin(az), 0, np.cos(az)]])
    rx = np.array([[1, 0, 0], [0, np.cos(el), -np.sin(el)], [0, np.sin(el), np.cos(el)]])
    rz = np.array([[np.cos(ro), -np.sin(ro), 0], [np.sin(ro), np.cos(ro), 0], [0, 0, 1]])
    flip = np.diag(
        [1.0, -1.0, -1.0]
    )  # object y up and +z towards the camera -> camera y down, z forward
    return rz @ flip @ rx @ ry


@dataclass(frozen=True)
class View:
    """Camera intrinsics ``k [3 x 3]`` and object pose (``r [3 x 3]``, ``t [3]``: object to camera)."""

    k: np.ndarray
    r: np.ndarray
    t: np.ndarray


def face_homography(face: Face, view: View) -> np.ndarray:
    """Homography from the face's texture rectangle to image pixels (+0.5 centre convention)."""
    pts = (view.r @ face.corners.T).T + view.t
    img = (view.k @ pts.T).T
    img = img[:, :2] / img[:, 2:]
    hom, _ = cv2.findHomography(face.uv.astype(np.float64), img.astype(np.float64), 0)
    return hom


def facing(face: Face, view: View) -> float:
    """Cosine between the face's outward normal and the direction to the camera."""
    c = (view.r @ face.corners.T).T + view.t
    normal = np.cross(c[3] - c[0], c[1] - c[0])
    to_camera = -c.mean(0)
    return float(
        np.dot(normal, to_camera) / (np.linalg.norm(normal) * np.linalg.norm(to_camera) + 1e-300)
    )


def visible(face: Face, view: View) -> bool:
    """Back-face culling: the face's outward normal points towards the camera."""
    return facing(face, view) > 1e-9


# A face seen this obliquely (about 84 degrees) covers slivers of pixels: its correspondences are
# exact but its colours are aliased, so they are not counted as visible in the other view.
MIN_FACING = 0.1


def _shift(d: float) -> np.ndarray:
    return np.array([[1, 0, d], [0, 1, d], [0, 0, 1]], float)


def render(
    faces: list[Face],
    texture: np.ndarray,
    view: View,
    size: tuple[int, int],
    light=(0.3, -0.5, -1.0),
    ambient: float = 0.45,
):
    """Render ``(rgb uint8 [H x W x 3], face_id int32 [H x W] (-1 background))`` with Lambert shading."""
    w, h = size
    rgb = np.zeros((h, w, 3), np.float32)
    owner = np.full((h, w), -1, np.int32)
    light = np.asarray(light, float) / np.linalg.norm(light)
    tex = texture.astype(np.float32)
    for i, f in enumerate(faces):
        if not visible(f, view):
            continue
        hom = face_homography(f, view)
        cv_h = _shift(-0.5) @ hom @ _shift(0.5)
        warped = cv2.warpPerspective(
            tex, cv_h, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        # the face's extent, filled in image space with sub-pixel vertices (exact edges)
        corners_img = cv2.perspectiveTransform(f.uv.reshape(-1, 1, 2), hom).reshape(-1, 2)
        cover_u8 = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(
            cover_u8, np.round((corners_img - 0.5) * 16).astype(np.int32), 1, cv2.LINE_8, 4
        )
        cover = cover_u8.astype(bool)
        c = (view.r @ f.corners.T).T
        n = np.cross(c[3] - c[0], c[1] - c[0])
        shade = ambient + (1 - ambient) * max(0.0, float(np.dot(n / np.linalg.norm(n), -light)))
        rgb[cover] = warped[cover] * shade
        owner[cover] = i
    return np.clip(rgb, 0, 255).astype(np.uint8), owner


def correspondences(
    faces: list[Face], view_a: View, owner_a: np.ndarray, view_b: View, owner_b: np.ndarray
):
    """Exact flow from view A to view B: ``(flow [H x W x 2], valid [H x W] bool)``; a pixel of A is
    valid when its surface point is on a face that owns that pixel in B (visible, not occluded)
    and that B sees at less than about 84 degrees from its normal (``MIN_FACING``)."""
    h, w = owner_a.shape
    flow = np.full((h, w, 2), np.nan, np.float32)
    valid = np.zeros((h, w), bool)
    ys, xs = np.mgrid[0:h, 0:w]
    pts = np.stack([xs + 0.5, ys + 0.5], -1).astype(np.float64)
    for i, f in enumerate(faces):
        sel = owner_a == i
        if not sel.any() or facing(f, view_b) < MIN_FACING:
            continue
        ha, hb = face_homography(f, view_a), face_homography(f, view_b)
        p = cv2.perspectiveTransform(pts[sel].reshape(-1, 1, 2), hb @ np.linalg.inv(ha)).reshape(
            -1, 2
        )
        flow[sel] = p
        hb_, wb_ = owner_b.shape
        xi, yi = np.floor(p[:, 0]).astype(int), np.floor(p[:, 1]).astype(int)
        inside = (xi >= 0) & (xi < wb_) & (yi >= 0) & (yi < hb_)
        ok = np.zeros(len(p), bool)
        ok[inside] = owner_b[yi[inside], xi[inside]] == i
        valid[sel] = ok
    return flow, valid


def revolution(
    profile: list[tuple[float, float]], tex_w: int, tex_h: int, segments: int = 24
) -> list[Face]:
    """A rounded product (jar, bottle body) as a solid of revolution: ``profile`` is
    ``[(y, radius), ...]`` from top to bottom; it must be concave in y for the body to be convex
    (a shoulder tapering to the top, no neck). Side bands share the texture's middle 84 %; caps
    as in :func:`cylinder`."""
    ys = np.array([p[0] for p in profile], float)
    rs = np.array([p[1] for p in profile], float)
    v = 0.08 * tex_h + (ys[0] - ys) / (ys[0] - ys[-1]) * 0.84 * tex_h
    a = np.linspace(0, 2 * np.pi, segments + 1)
    faces = []
    for k in range(len(ys) - 1):
        for i in range(segments):
            s0, c0, s1, c1 = np.sin(a[i]), np.cos(a[i]), np.sin(a[i + 1]), np.cos(a[i + 1])
            corners = np.array(
                [
                    (rs[k] * s0, ys[k], rs[k] * c0),
                    (rs[k] * s1, ys[k], rs[k] * c1),
                    (rs[k + 1] * s1, ys[k + 1], rs[k + 1] * c1),
                    (rs[k + 1] * s0, ys[k + 1], rs[k + 1] * c0),
                ]
            )
            u0, u1 = tex_w * i / segments, tex_w * (i + 1) / segments
            faces.append(
                Face(corners, np.array([[u0, v[k]], [u1, v[k]], [u1, v[k + 1]], [u0, v[k + 1]]]))
            )
    band = 0.08 * tex_h
    ring = a[:-1]
    for y, r, v_c, order in ((ys[0], rs[0], band / 2, -1), (ys[-1], rs[-1], tex_h - band / 2, 1)):
        ang = ring[::order]
        corners = np.stack([r * np.sin(ang), np.full_like(ang, y), r * np.cos(ang)], 1)
        uv = np.stack([band + band / 2 * np.sin(ang), v_c + band / 2 * np.cos(ang)], 1)
        faces.append(Face(corners, uv))
    return faces
