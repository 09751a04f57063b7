"""The paper's Table 1 base-detector row on W-RGBD, from the authors' published files."""

import json

import pytest

from flowverify.evaluate import CocoEvaluator, EvalConfig
from flowverify.evaluate.reference import pycocotools_figures
from flowverify.formats import load_detections, load_ground_truth

from conftest import WRGBD_CATS


def test_table1_base_detector_row(wrgbd):
    gt = load_ground_truth(wrgbd / "WRGBD_GT.json")
    dets = load_detections(wrgbd / "TDID_RGBD_OUT_030.json", gt)
    result = CocoEvaluator(gt, dets, EvalConfig(cat_ids=WRGBD_CATS)).evaluate()
    assert round(result.map, 3) == 0.222
    assert round(result.max_precision, 3) == 0.587
    assert len(result.per_class) == 9


def test_agrees_with_pycocotools_on_published_files(wrgbd):
    gt_dict = json.loads((wrgbd / "WRGBD_GT.json").read_text())
    records = json.loads((wrgbd / "TDID_RGBD_OUT_030.json").read_text())
    config = EvalConfig(cat_ids=WRGBD_CATS)
    ref = pycocotools_figures(gt_dict, records, config)
    gt = load_ground_truth(wrgbd / "WRGBD_GT.json")
    ours = CocoEvaluator(
        gt, load_detections(wrgbd / "TDID_RGBD_OUT_030.json", gt), config
    ).evaluate()
    assert ours.map == pytest.approx(ref["map"], abs=1e-9)
    assert ours.max_precision == pytest.approx(ref["max_precision"], abs=1e-9)
