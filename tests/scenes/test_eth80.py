"""The eth80 benchmark family: determinism, one-shot splits, boxes, probes."""

import json

import cv2
import numpy as np
import pytest

from flowverify.scenes.eth80 import CATEGORIES, SPLITS, TEMPLATE_VIEWS
from flowverify.scenes.probes import make_probes

from conftest import generate_twice


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = generate_twice(tmp_path_factory, "eth80", "eth80")
    return out


def test_same_seed_same_bytes(bench):
    for f in ("test/gt.json", "val/images/val_00003.jpg", "objects_train.json"):
        assert (bench / "a" / f).read_bytes() == (bench / "b" / f).read_bytes()


def test_splits_are_disjoint_object_sets(bench):
    ids = {
        s: {o["category_id"] for o in json.loads((bench / "a" / f"objects_{s}.json").read_text())}
        for s in ("train", "val", "test")
    }
    for s, instances in SPLITS.items():  # every category's instances of the split
        assert len(ids[s]) == len(CATEGORIES) * len(instances)
    assert (
        not (ids["train"] & ids["val"])
        and not (ids["train"] & ids["test"])
        and not (ids["val"] & ids["test"])
    )
    for s in ids:
        gt = json.loads((bench / "a" / s / "gt.json").read_text())
        assert {a["category_id"] for a in gt["annotations"]} <= ids[
            s
        ]  # scenes annotate their split only


def test_templates_have_masks_and_boxes_are_inside(bench):
    objs = json.loads((bench / "a" / "objects_val.json").read_text())
    m = cv2.imread(str(bench / "a" / objs[0]["mask_files"][0]), cv2.IMREAD_GRAYSCALE)
    assert m is not None and m.max() == 255 and len(objs[0]["image_files"]) == len(TEMPLATE_VIEWS)
    gt = json.loads((bench / "a" / "val" / "gt.json").read_text())
    for a in gt["annotations"]:
        x, y, w, h = a["bbox"]
        assert 0 <= x and 0 <= y and x + w <= 960 and y + h <= 540 and w > 0 and h > 0
        assert 0 < a["visible_fraction"] <= 1 and a["iscrowd"] == int(a["visible_fraction"] < 0.3)


def test_probes_kinds():
    gt = {
        "images": [{"id": 1, "width": 960, "height": 540}],
        "annotations": [
            {"id": 1, "image_id": 1, "category_id": 1, "bbox": [10, 10, 100, 100], "iscrowd": 0}
        ],
    }
    probes = make_probes(gt, {1: "cup", 2: "cup", 3: "dog"}, seed=0)
    kinds = {p["probe"]: p["category_id"] for p in probes}
    assert (
        kinds["true"] == 1
        and kinds["lookalike"] == 2
        and kinds["other"] == 3
        and "background" in kinds
    )
    bg = next(p for p in probes if p["probe"] == "background")["bbox"]
    ix = max(0.0, min(bg[0] + bg[2], 110) - max(bg[0], 10))
    iy = max(0.0, min(bg[1] + bg[3], 110) - max(bg[1], 10))
    assert ix * iy / (bg[2] * bg[3] + 100 * 100 - ix * iy) < 0.1 and np.isfinite(bg).all()


def test_ground_truth_loads_with_unique_ids(bench):
    from flowverify.formats import load_ground_truth

    for split in ("train", "val", "test"):
        gt = load_ground_truth(bench / "a" / split / "gt.json")
        assert len(set(gt.ann_ids.tolist())) == len(gt.ann_ids) > 0
