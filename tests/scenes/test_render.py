"""The renderer's correspondences are exact: a surface point lands on the same surface point."""

import cv2
import numpy as np
import pytest

from flowverify.scenes.render import (
    View,
    box,
    correspondences,
    cylinder,
    face_homography,
    render,
    rotation,
    visible,
)

K = np.array([[600.0, 0, 128], [0, 600.0, 128], [0, 0, 1]])
YY, XX = np.mgrid[0:200, 0:400]
SMOOTH = np.dstack(
    [
        127 + 100 * np.sin(XX / 23.0),
        127 + 100 * np.cos(YY / 17.0),
        127 + 80 * np.sin((XX + YY) / 31.0),
    ]
).astype(np.uint8)
SHAPES = {"box": box(0.2, 0.3, 0.1, 400, 200), "can": cylinder(0.08, 0.25, 400, 200)}


def _views():
    return View(K, rotation(20, 20), np.array([0, 0, 1.0])), View(
        K, rotation(45, 30, 5), np.array([0.02, 0.01, 0.9])
    )


@pytest.mark.parametrize("shape", SHAPES)
def test_colour_is_preserved_along_the_flow(shape):
    faces = SHAPES[shape]
    va, vb = _views()
    a, oa = render(faces, SMOOTH, va, (256, 256), ambient=1.0)  # unshaded: colours must agree
    b, ob = render(faces, SMOOTH, vb, (256, 256), ambient=1.0)
    flow, valid = correspondences(faces, va, oa, vb, ob)
    interior = cv2.erode((oa >= 0).astype(np.uint8), np.ones((5, 5))).astype(bool) & valid
    ys, xs = np.nonzero(interior)
    p = (flow[ys, xs] - 0.5).astype(np.float32)
    sampled = cv2.remap(
        b.astype(np.float32), p[:, 0].reshape(-1, 1), p[:, 1].reshape(-1, 1), cv2.INTER_LINEAR
    ).reshape(-1, 3)
    assert interior.mean() > 0.1
    assert np.abs(a[ys, xs].astype(float) - sampled).mean() < 1.5


@pytest.mark.parametrize("shape", SHAPES)
def test_round_trip_is_the_identity(shape):
    faces = SHAPES[shape]
    va, vb = _views()
    _, oa = render(faces, SMOOTH, va, (256, 256))
    _, ob = render(faces, SMOOTH, vb, (256, 256))
    ab, valid = correspondences(faces, va, oa, vb, ob)
    ys, xs = np.nonzero(valid)
    for i, f in enumerate(faces):
        sel = oa[ys, xs] == i
        if not sel.any():
            continue
        back = cv2.perspectiveTransform(
            ab[ys[sel], xs[sel]].reshape(-1, 1, 2).astype(np.float64),
            face_homography(f, va) @ np.linalg.inv(face_homography(f, vb)),
        ).reshape(-1, 2)
        assert np.abs(back - np.c_[xs[sel] + 0.5, ys[sel] + 0.5]).max() < 1e-4


def test_culling_and_self_occlusion():
    faces = SHAPES["box"]
    front = View(K, rotation(0, 0), np.array([0, 0, 1.0]))
    assert sum(visible(f, front) for f in faces) == 1  # only the front face, seen head-on
    back = View(K, rotation(180, 0), np.array([0, 0, 1.0]))
    _, o_front = render(faces, SMOOTH, front, (256, 256))
    _, o_back = render(faces, SMOOTH, back, (256, 256))
    _, valid = correspondences(faces, front, o_front, back, o_back)
    assert (o_front >= 0).any() and not valid.any()  # the front face is hidden from behind
