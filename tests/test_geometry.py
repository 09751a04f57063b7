"""Box geometry against answers worked out by hand."""

import numpy as np
import pytest

from flowverify.geometry import (
    inside,
    iou_matrix_coco,
    iou_matrix_pixel,
    iou_xywh,
    xywh_to_xyxy,
    xyxy_to_xywh,
)


@pytest.mark.parametrize(
    ("a", "b", "iou"),
    [
        ((0, 0, 10, 10), (5, 0, 10, 10), 50 / 150),  # half overlap
        ((0, 0, 10, 10), (0, 0, 10, 10), 1.0),  # the same box
        ((0, 0, 10, 10), (10, 0, 10, 10), 0.0),  # touching edges
        ((0, 0, 10, 10), (2, 2, 5, 5), 25 / 100),  # nested
    ],
)
def test_iou_xywh(a, b, iou):
    assert iou_xywh(a, b) == pytest.approx(iou)
    got = iou_matrix_coco(np.array([a], float), np.array([b], float), np.zeros(1, bool))
    assert got[0, 0] == pytest.approx(iou)


def test_crowd_divides_by_the_detection_area_and_pixel_convention_adds_one():
    dt, gt = np.array([[0.0, 0, 10, 10]]), np.array([[5.0, 0, 100, 100]])
    assert iou_matrix_coco(dt, gt, np.array([True]))[0, 0] == pytest.approx(50 / 100)
    boxes = np.array([[0.0, 0, 9, 9], [5, 0, 9, 9]])  # 10 x 10 pixels each, 5 x 10 shared
    assert iou_matrix_pixel(boxes)[0, 1] == pytest.approx(50 / 150)


def test_conversions_and_inside():
    xywh = np.array([[1.0, 2, 3, 4]])
    np.testing.assert_array_equal(xywh_to_xyxy(xywh), [[1, 2, 4, 6]])
    np.testing.assert_array_equal(xyxy_to_xywh(xywh_to_xyxy(xywh)), xywh)
    pts = np.array([[1.0, 2], [4, 6], [4.01, 6], [0.99, 3]])
    assert inside(pts, (1, 2, 3, 4)).tolist() == [True, True, False, False]  # edges count
