import numpy as np
import pytest

from flowverify.geometry import iou_xywh
from flowverify.verify.crop import CropError, square_crop
from flowverify.verify.flow_scores import flow_color, flow_precision, flow_recall


def test_square_crop_pads_and_records_the_frame():
    img = np.arange(100 * 120 * 3, dtype=np.uint8).reshape(100, 120, 3)
    crop, frame = square_crop(img, [100, 10, 40, 20])  # runs past the right edge
    assert crop.shape == (40, 40, 3) and frame.side == 40
    assert frame.box_in_crop == (0.0, 10.0, 40.0, 20.0)
    assert (crop[:, 20:] == 0).all()  # outside the image: black
    row = int(frame.y0) + 10  # crop row 10 is scene row y0 + 10
    assert np.array_equal(crop[10, :20], img[row, 100:120])
    for bad in ([0, 0, 0, 10], [500, 500, 10, 10], [np.nan, 0, 5, 5]):
        with pytest.raises(CropError):
            square_crop(img, bad)


def test_flow_color_identity_and_inverted():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (64, 64, 3)).astype(np.uint8)
    ys, xs = np.mgrid[8:56, 8:56]
    xy = np.c_[xs.ravel() + 0.5, ys.ravel() + 0.5].astype(np.float32)
    assert flow_color(img, img, xy, xy) == pytest.approx(1.0, abs=1e-6)
    assert flow_color(img, 255 - img, xy, xy) == pytest.approx(0.0, abs=1e-6)
    flat = np.full_like(img, 90)
    assert flow_color(flat, img, xy, xy) == 0.5  # constant colour: no evidence either way


def test_precision_and_recall():
    xy = np.array([[10, 10], [20, 20], [30, 30], [90, 90]], dtype=np.float32)
    assert flow_precision(xy, (5, 5, 30, 30)) == 0.75
    assert flow_recall(xy[:3], 100, (10, 10, 20, 20)) == pytest.approx(1.0)
    assert iou_xywh((0, 0, 10, 10), (5, 0, 10, 10)) == pytest.approx(50 / 150)


def test_flow_color_with_more_points_than_opencv_maps_allow():
    # 40,000 correspondences: more than remap's 32,767-pixel limit on one side
    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (256, 256, 3)).astype(np.uint8)
    ys, xs = np.mgrid[0:200, 0:200]
    xy = np.c_[xs.ravel() + 0.5, ys.ravel() + 0.5].astype(np.float32)
    assert flow_color(img, img, xy, xy) == pytest.approx(1.0, abs=1e-6)


def test_flow_color_from_enrolment_colours_equals_sampling():
    # FlowMatcher reads the template's pixels at enrolment (pixel centres): the same FColor
    rng = np.random.default_rng(2)
    img = rng.integers(0, 255, (64, 80, 3)).astype(np.uint8)
    crop = rng.integers(0, 255, (50, 50, 3)).astype(np.uint8)
    ys, xs = np.nonzero(rng.random((64, 80)) < 0.4)
    xy = np.c_[xs + 0.5, ys + 0.5].astype(np.float32)
    to = (xy * 0.7 + rng.normal(0, 2, xy.shape)).astype(np.float32)  # some fall outside
    got = flow_color(img, crop, xy, to, img[ys, xs])
    assert got == flow_color(img, crop, xy, to) and 0 < got < 1


def test_recall_is_the_iou_of_the_mapped_points_box_with_points_outside():
    rng = np.random.default_rng(3)
    xy = rng.uniform(-20, 120, (5000, 2)).astype(np.float32)  # some outside the 100-px crop
    ok = (xy >= 0).all(1) & (xy <= 100).all(1)
    lo, hi = xy[ok].min(0), xy[ok].max(0)
    box = (10.0, 15.0, 60.0, 50.0)
    want = iou_xywh((lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]), box)
    assert flow_recall(xy, 100, box) == want and 0 < want < 1
