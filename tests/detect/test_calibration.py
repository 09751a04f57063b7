"""The detector's scores calibrated per object over a batch: an object that scores high everywhere
no longer fills every image's top k, one object's boxes keep their order, and the scale of each
object's scores no longer matters."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flowverify.cli import main
from flowverify.detect.calibration import (
    MIN_IMAGES,
    calibrated_top_k,
    detector_cut,
    fit,
    logit,
)
from flowverify.errors import InputError


def _record(image: int, cat: int, score: float, x: float = 10.0) -> dict:
    return {"image_id": image, "category_id": cat, "bbox": [x, 10.0, 40.0, 40.0], "score": score}


def _batch(images: int = 20, seed: int = 0) -> tuple[list[dict], list[int]]:
    """Object 1 (a can that fires everywhere) has a wrong box in every image at 0.90-0.97;
    object 2 is in images 0..4 at 0.75-0.85 and has weak wrong boxes (0.05-0.2) elsewhere;
    object 3 has boxes in 3 images only."""
    rng = np.random.default_rng(seed)
    records = []
    for i in range(images):
        records.append(_record(i, 1, float(rng.uniform(0.90, 0.97))))
        records.append(_record(i, 1, float(rng.uniform(0.5, 0.8)), x=200))
        if i < 5:
            records.append(_record(i, 2, float(rng.uniform(0.75, 0.85)), x=100))
        records.append(_record(i, 2, float(rng.uniform(0.05, 0.2)), x=300))
        if i % 7 == 0:
            records.append(_record(i, 3, float(rng.uniform(0.3, 0.6)), x=400))
    return records, list(range(images))


def test_an_object_that_scores_high_everywhere_no_longer_fills_every_top_k():
    records, images = _batch()
    raw_top = {}
    for r in sorted(records, key=lambda r: -r["score"]):
        raw_top.setdefault(r["image_id"], r["category_id"])
    assert set(raw_top.values()) == {1}  # uncalibrated, every image's best box is the can's

    out, calibration = calibrated_top_k(records, images, top_k=1)
    top = {r["image_id"]: r["category_id"] for r in out}
    assert [top[i] for i in range(5)] == [2] * 5  # where object 2 is, its box comes first
    # where nothing is, every object's best box sits near its centre: no object owns them all
    assert calibration.images == 20 and set(calibration.centres) == {1, 2, 3}
    assert [r["id"] for r in out] == list(range(1, 21))


def test_one_objects_boxes_keep_their_order_and_scores_lie_in_0_1():
    records, images = _batch()
    out, _ = calibrated_top_k(records, images, top_k=100)
    assert len(out) == len(records)

    def order(recs, cat):
        mine = [r for r in recs if r["category_id"] == cat]
        return [(r["image_id"], r["bbox"][0]) for r in sorted(mine, key=lambda r: -r["score"])]

    for cat in (1, 2, 3):
        assert order(out, cat) == order(records, cat)
    assert all(0 < r["score"] < 1 for r in out)


def test_shifting_one_objects_logits_changes_nothing():
    records, images = _batch()
    shifted = [
        {**r, "score": float(1 / (1 + np.exp(-(logit(r["score"]) + 2.5))))}
        if r["category_id"] == 2
        else r
        for r in records
    ]
    a, _ = calibrated_top_k(records, images, top_k=3)
    b, _ = calibrated_top_k(shifted, images, top_k=3)
    assert [(r["image_id"], r["category_id"], r["bbox"]) for r in a] == [
        (r["image_id"], r["category_id"], r["bbox"]) for r in b
    ]
    np.testing.assert_allclose([r["score"] for r in a], [r["score"] for r in b], atol=1e-9)


def test_the_centre_is_the_median_image_counting_images_without_a_box_at_the_floor():
    records, images = _batch()
    calibration = fit(records, images)
    best_can = [
        max(r["score"] for r in records if r["image_id"] == i and r["category_id"] == 1)
        for i in images
    ]
    assert calibration.centres[1] == pytest.approx(float(np.median(logit(np.array(best_can)))))
    # object 3 has a box in 3 of 20 images: the median image has none, so its centre is its
    # lowest logit
    lowest = min(r["score"] for r in records if r["category_id"] == 3)
    assert calibration.centres[3] == pytest.approx(float(logit(np.array(lowest))))
    assert calibration(3, np.array([lowest]))[0] == pytest.approx(0.5)


def test_bad_batches_are_refused():
    records, images = _batch()
    with pytest.raises(InputError, match="8 images at least"):
        fit(records, images[: MIN_IMAGES - 1])
    with pytest.raises(InputError, match="not in the batch"):
        fit([*records, _record(99, 1, 0.5)], images)
    with pytest.raises(InputError, match="not in the calibration batch"):
        fit(records, images)(7, np.array([0.5]))


def test_the_detector_keeps_each_objects_top_k_when_calibrating():
    assert detector_cut(10, False) == {"top_k": 10}
    assert detector_cut(10, True) == {"top_k": None, "per_object": 10}
    assert detector_cut(500, True)["per_object"] == 50  # the detector never keeps more


@pytest.mark.slow
def test_detect_calibrate_on_the_tiny_split(tiny_eth80, tmp_path):
    objects = str(tiny_eth80 / "objects_test.json")
    coco = ["--coco", str(tiny_eth80 / "test" / "gt.json"), "--image-root", str(tiny_eth80)]
    raw, cal = tmp_path / "raw.json", tmp_path / "cal.json"
    assert main(["detect", "--objects", objects, *coco, "-o", str(raw), "--top-k", "1000"]) == 0
    args = ["detect", "--objects", objects, *coco, "-o", str(cal), "--top-k", "5"]
    assert main([*args, "--calibrate-scores"]) == 0
    raw_dets, cal_dets = json.loads(raw.read_text()), json.loads(cal.read_text())
    images = [
        im["id"] for im in json.loads((tiny_eth80 / "test" / "gt.json").read_text())["images"]
    ]
    expected, _ = calibrated_top_k(raw_dets, images, top_k=5)  # the whole batch, cut afterwards
    key = ["image_id", "category_id", "bbox", "id"]
    assert [[r[k] for k in key] for r in cal_dets] == [[r[k] for k in key] for r in expected]
    # the box features of 5 boxes and of 50 differ in float32's last bits
    np.testing.assert_allclose(
        [r["score"] for r in cal_dets], [r["score"] for r in expected], rtol=0, atol=1e-6
    )
    per_image: dict = {}
    for r in cal_dets:
        per_image[r["image_id"]] = per_image.get(r["image_id"], 0) + 1
    assert max(per_image.values()) == 5


def test_detect_calibrate_needs_enough_images(tiny_eth80, tmp_path, capsys):
    gt = json.loads((tiny_eth80 / "test" / "gt.json").read_text())
    few = tmp_path / "few.json"
    few.write_text(json.dumps({**gt, "images": gt["images"][:3]}))
    args = ["detect", "--objects", str(tiny_eth80 / "objects_test.json"), "--coco", str(few)]
    args += ["--image-root", str(tiny_eth80), "-o", str(tmp_path / "d.json"), "--calibrate-scores"]
    assert main(args) == 2
    assert "8 images at least" in capsys.readouterr().err
    assert not (tmp_path / "d.json").exists()
