"""The shipped one-shot detector: end to end on the tiny benchmark, and its bad input."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from flowverify.cli import main
from flowverify.detect.api import WEIGHTS, Detector
from flowverify.errors import InputError
from flowverify.formats import load_templates
from flowverify.io import read_image
from flowverify.verify.objects import load_objects


@pytest.fixture(scope="module")
def detector(tiny_eth80):
    det = Detector.from_pretrained()
    det.enroll(load_objects(load_templates(tiny_eth80 / "objects_test.json"), tiny_eth80))
    return det


@pytest.mark.slow
def test_detect_then_evaluate_on_the_tiny_test_split(tiny_eth80, tmp_path, capsys):
    out = tmp_path / "dets.json"
    args = ["detect", "--objects", str(tiny_eth80 / "objects_test.json")]
    args += ["--coco", str(tiny_eth80 / "test" / "gt.json"), "--image-root", str(tiny_eth80)]
    assert main([*args, "-o", str(out), "--top-k", "20"]) == 0
    dets = json.loads(out.read_text())
    gt = json.loads((tiny_eth80 / "test" / "gt.json").read_text())
    cats = {c["id"] for c in gt["categories"]}
    assert len({d["id"] for d in dets}) == len(dets) > 0
    assert {d["category_id"] for d in dets} <= cats
    per_image: dict = {}
    for d in dets:
        per_image[d["image_id"]] = per_image.get(d["image_id"], 0) + 1
        x, y, w, h = d["bbox"]
        assert w >= 1 and h >= 1 and x >= 0 and y >= 0 and x + w <= 960 and y + h <= 540
    assert max(per_image.values()) <= 20
    capsys.readouterr()
    assert main(["evaluate", str(tiny_eth80 / "test" / "gt.json"), str(out), "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    # A detector that had learnt nothing scores ~0 here; the trained one is far above.
    assert figures["map"] > 0.2


def test_boxes_follow_the_image_when_it_is_resized(tiny_eth80, detector):
    image = read_image(tiny_eth80 / "test" / "images" / "test_00000.jpg")
    small = detector.detect(image).records[0]
    big_image = cv2.resize(image, (1920, 1080), interpolation=cv2.INTER_LINEAR)
    big = next(
        d for d in detector.detect(big_image).records if d["category_id"] == small["category_id"]
    )
    # The same box, up to the resampling of the image: IoU of the halved box with the original.
    (x, y, w, h), (u, v, p, q) = np.array(big["bbox"]) / 2, small["bbox"]
    inter = max(0.0, min(x + w, u + p) - max(x, u)) * max(0.0, min(y + h, v + q) - max(y, v))
    assert inter / (w * h + p * q - inter) > 0.9


def test_one_template_objects_and_unknown_ids(tiny_eth80):
    objects = load_objects(load_templates(tiny_eth80 / "objects_test.json"), tiny_eth80, 1)
    det = Detector.from_pretrained()
    det.enroll(objects)
    image = read_image(tiny_eth80 / "test" / "images" / "test_00001.jpg")
    assert len(det.detect(image))
    with pytest.raises(InputError, match="not enrolled"):
        det.detect(image, object_ids=[987654])
    with pytest.raises(InputError, match="at least 32 px"):
        det.detect(image[:20, :20])


def test_negatives_are_not_searched_for(tiny_eth80):
    from dataclasses import replace

    objects = load_objects(load_templates(tiny_eth80 / "objects_test.json"), tiny_eth80, 1)
    negative = sorted(objects)[0]
    objects[negative] = replace(objects[negative], negative=True)
    det = Detector.from_pretrained()
    det.enroll(objects)
    assert det.enrolled == sorted(objects)[1:]
    image = read_image(tiny_eth80 / "test" / "images" / "test_00001.jpg")
    found = det.detect(image)
    assert len(found) and negative not in found.category_ids.tolist()
    with pytest.raises(InputError, match="not enrolled"):
        det.detect(image, object_ids=[negative])


def test_nothing_enrolled_is_refused():
    with pytest.raises(InputError, match="no objects enrolled"):
        Detector.from_pretrained().detect(np.zeros((100, 100, 3), np.uint8))


def test_corrupt_image_is_reported_and_the_rest_detected(tiny_eth80, tmp_path, capsys):
    root = tmp_path / "bench"
    shutil.copytree(tiny_eth80, root)
    (root / "test" / "images" / "test_00002.jpg").write_bytes(b"not a jpeg")
    out = tmp_path / "dets.json"
    args = ["detect", "--objects", str(root / "objects_test.json")]
    args += ["--coco", str(root / "test" / "gt.json"), "--image-root", str(root)]
    assert main([*args, "-o", str(out)]) == 1
    assert "test_00002" in capsys.readouterr().err
    images = {d["image_id"] for d in json.loads(out.read_text())}
    assert "test_00002" not in images and len(images) == 7


def test_empty_object_list_exits_2(tiny_eth80, tmp_path, capsys):
    empty = tmp_path / "objects.json"
    empty.write_text("[]")
    args = ["detect", "--objects", str(empty), "--coco", str(tiny_eth80 / "test" / "gt.json")]
    assert main([*args, "--image-root", str(tiny_eth80), "-o", str(tmp_path / "d.json")]) == 2
    assert "empty" in capsys.readouterr().err
    assert not (tmp_path / "d.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("weights", sorted(WEIGHTS))
def test_every_shipped_detector_finds_the_objects_of_a_scene(tiny_eth80, weights):
    from flowverify.geometry import iou_xywh

    det = Detector.from_pretrained(weights, top_k=10)
    det.enroll(load_objects(load_templates(tiny_eth80 / "objects_test.json"), tiny_eth80))
    gt = json.loads((tiny_eth80 / "test" / "gt.json").read_text())
    image = gt["images"][0]
    boxes = [a for a in gt["annotations"] if a["image_id"] == image["id"] and not a["iscrowd"]]
    found = det.detect(read_image(tiny_eth80 / image["file_name"])).records
    right = [
        any(
            d["category_id"] == a["category_id"] and iou_xywh(d["bbox"], a["bbox"]) >= 0.5
            for d in found
        )
        for a in boxes
    ]
    # Among its 10 best, most of the scene's objects at their boxes (one untrained would find ~0).
    assert boxes and sum(right) >= len(boxes) / 2, (weights, right)


def test_bfloat16_arithmetic_gives_the_float32_detections_within_a_pixel(tiny_eth80):
    """bfloat16: the similarity products and the heads' and refiner's layers."""
    objects = load_objects(load_templates(tiny_eth80 / "objects_test.json"), tiny_eth80)
    gt = json.loads((tiny_eth80 / "test" / "gt.json").read_text())
    image = read_image(tiny_eth80 / gt["images"][0]["file_name"])
    found = {}
    for precision in ("float32", "bfloat16"):
        det = Detector.from_pretrained(top_k=10, precision=precision)
        assert det.head.compute_dtype == det.refiner.compute_dtype == getattr(torch, precision)
        det.enroll(objects)
        found[precision] = det.detect(image)
    exact, fast = found["float32"], found["bfloat16"]
    assert len(exact) == len(fast) > 0
    # every box clear of the cut (near-ties there may trade places) is found again, within a
    # pixel and 0.01 of its score
    clear = exact.scores > exact.scores[-1] + 0.01
    assert clear.sum() >= len(exact) // 2
    for i in np.flatnonzero(clear):
        same = fast.category_ids == exact.category_ids[i]
        near = np.abs(fast.boxes_xywh - exact.boxes_xywh[i]).max(1) < 1.0
        match = np.flatnonzero(same & near)
        assert len(match) and abs(fast.scores[match[0]] - exact.scores[i]) < 0.01
    with pytest.raises(InputError, match="precision"):
        Detector.from_pretrained(precision="half")
