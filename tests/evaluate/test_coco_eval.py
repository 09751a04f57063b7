import copy
import json

import numpy as np
import pytest

from flowverify.errors import InputError
from flowverify.evaluate import CocoEvaluator, EvalConfig
from flowverify.evaluate.reference import pycocotools_figures
from flowverify.evaluate.worlds import random_world
from flowverify.formats.coco import Detections, load_ground_truth


def _ours(tmp_path, gt_dict, dets, config):
    path = tmp_path / "gt.json"
    path.write_text(json.dumps(gt_dict))
    gt = load_ground_truth(path)
    return CocoEvaluator(gt, Detections.from_records(dets, "dets", gt), config).evaluate()


@pytest.mark.parametrize(
    ("seed", "string_ids", "config"),
    [
        (0, False, EvalConfig()),  # default protocol, int image ids
        (1, True, EvalConfig()),  # string image ids, as in the published W-RGBD files
        (2, False, EvalConfig(iou=0.7)),  # stricter IoU
        (3, True, EvalConfig(max_dets=5)),  # per-image cap binds often
        (4, False, EvalConfig(cat_ids=(3, 1))),  # a subset of classes, in a given order
        (5, True, EvalConfig(iou=0.3)),  # looser IoU: more double matches
        (6, False, EvalConfig()),
        (7, True, EvalConfig(max_dets=1)),
    ],
)
def test_matches_pycocotools(tmp_path, seed, string_ids, config):
    gt_dict, dets = random_world(seed, string_ids=string_ids)
    ref = pycocotools_figures(gt_dict, dets, config)
    ours = _ours(tmp_path, gt_dict, dets, config)
    assert ours.map == pytest.approx(ref["map"], abs=1e-9)
    assert ours.max_precision == pytest.approx(ref["max_precision"], abs=1e-9)
    assert sorted(ours.per_class) == sorted(ref["per_class"])
    for cat, ap in ref["per_class"].items():
        assert ours.per_class[cat]["ap"] == pytest.approx(ap, abs=1e-9)


def test_rescored_matches_pycocotools_on_rescored_file(tmp_path):
    # The prepared evaluator under new scores equals pycocotools on a file with those scores.
    gt_dict, dets = random_world(11, string_ids=True)
    path = tmp_path / "gt.json"
    path.write_text(json.dumps(gt_dict))
    gt = load_ground_truth(path)
    ev = CocoEvaluator(gt, Detections.from_records(dets, "dets", gt))
    rng = np.random.default_rng(0)
    for _ in range(3):
        new = np.round(rng.uniform(size=len(dets)), 1)  # coarse: many ties
        rescored = [dict(d, score=float(s)) for d, s in zip(dets, new, strict=True)]
        assert ev.evaluate(new).map == pytest.approx(
            pycocotools_figures(gt_dict, rescored)["map"], abs=1e-9
        )


def test_zero_annotation_id_quirk_is_reproduced(tmp_path):
    # pycocotools counts a match to annotation id 0 as a false positive; we agree and warn.
    gt_dict, dets = random_world(3)
    gt_dict["annotations"][0]["id"] = 0
    ref = pycocotools_figures(gt_dict, dets)
    with pytest.warns(UserWarning, match="id 0"):
        ours = _ours(tmp_path, gt_dict, dets, EvalConfig())
    assert ours.map == pytest.approx(ref["map"], abs=1e-9)


def test_inputs_not_mutated(tmp_path):
    gt_dict, dets = random_world(2)
    before_gt, before_dets = copy.deepcopy(gt_dict), copy.deepcopy(dets)
    _ours(tmp_path, gt_dict, dets, EvalConfig())
    pycocotools_figures(gt_dict, dets)
    assert gt_dict == before_gt and dets == before_dets


def test_perfect_detections_score_one(tmp_path):
    gt_dict, _ = random_world(5)
    dets = [
        {
            "image_id": a["image_id"],
            "category_id": a["category_id"],
            "bbox": a["bbox"],
            "score": 0.9,
        }
        for a in gt_dict["annotations"]
        if not a["iscrowd"]
    ]
    r = _ours(tmp_path, gt_dict, dets, EvalConfig())
    assert r.map == pytest.approx(1.0) and r.max_precision == pytest.approx(1.0)


def test_no_ground_truth_in_requested_classes_is_an_error(tmp_path):
    gt_dict, dets = random_world(0)
    with pytest.raises(InputError, match="none of the evaluated categories"):
        _ours(tmp_path, gt_dict, dets, EvalConfig(cat_ids=(4,)))  # class 4 has no ground truth


def test_unknown_category_requested_is_an_error(tmp_path):
    gt_dict, dets = random_world(0)
    with pytest.raises(InputError, match=r"category ids \[99\]"):
        _ours(tmp_path, gt_dict, dets, EvalConfig(cat_ids=(1, 99)))
