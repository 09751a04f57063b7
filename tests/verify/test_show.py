"""The pictures of ``find``: accepted and refused detections drawn apart at a glance."""

from __future__ import annotations

import numpy as np
import pytest

from flowverify.verify.show import ACCEPTED_RGB, REFUSED_RGB, draw_found


def _record(box, passed, score=0.5, reasons=()):
    return {
        "bbox": box, "category_id": 1, "passed": passed, "detector_score": score,
        "failed_tests": list(reasons),
    }  # fmt: skip


def _near(img, colour, tol=40):
    return np.abs(img.astype(int) - np.array(colour)).sum(axis=2) < tol


@pytest.fixture
def grey():
    return np.full((400, 800, 3), 128, np.uint8)  # already 800 wide: drawn at scale 1


def test_accepted_is_a_solid_green_box_and_refused_a_dashed_red_one(grey):
    accepted = _record([100, 150, 200, 200], True, 0.9)
    refused = _record([500, 150, 200, 200], False, 0.8, ["FSame 0.300 <= 0.6"])
    img = draw_found(grey, [accepted, refused], {1: "mug"}, refused_shown=3)
    assert img.shape == grey.shape and (grey == 128).all()  # the photo itself is not drawn on
    left_edge = _near(img[200:300, 98:103], ACCEPTED_RGB).any(axis=1)
    assert left_edge.all()  # solid: every row of the edge
    right_edge = _near(img[200:300, 498:503], REFUSED_RGB).any(axis=1)
    assert 0.3 < right_edge.mean() < 0.8  # dashed: red with gaps
    assert not _near(img[200:300, 498:503], ACCEPTED_RGB).any()
    label = img[110:150, 100:400]  # the labels sit above the boxes
    assert _near(label, ACCEPTED_RGB).mean() > 0.2
    assert _near(img[110:150, 500:800], REFUSED_RGB).mean() > 0.2


def test_only_the_refused_of_highest_detector_score_are_drawn(grey):
    low = _record([50, 100, 100, 100], False, 0.1, ["FRival 0.1 <= 0.5"])
    high = _record([450, 100, 100, 100], False, 0.7, ["FRival 0.1 <= 0.5"])
    img = draw_found(grey, [low, high], {1: "mug"}, refused_shown=1)
    assert not _near(img[150:200, 45:55], REFUSED_RGB).any()
    assert _near(img[150:200, 445:455], REFUSED_RGB).any()
    assert not _near(draw_found(grey, [low, high], {}, 0), REFUSED_RGB).any()


@pytest.mark.parametrize(
    "shape, longest",
    [
        ((300, 400, 3), 800),  # small photos are drawn larger, for legible labels
        ((3000, 4000, 3), 1280),  # phone photos smaller
        ((1000, 600, 3), 1000),  # in between: as it is
    ],
)
def test_pictures_are_sized_for_a_page(shape, longest):
    img = draw_found(np.zeros(shape, np.uint8), [], {}, 3)
    assert max(img.shape[:2]) == longest
    assert img.shape[0] * shape[1] == pytest.approx(img.shape[1] * shape[0], rel=0.01)
