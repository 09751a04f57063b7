import json
import math

import numpy as np
import pytest

from flowverify.errors import InputError
from flowverify.formats import (
    load_detections,
    load_ground_truth,
    load_scores,
    load_templates,
    write_json_atomic,
    write_scores,
)

GT = {
    "images": [{"id": "a"}, {"id": "b"}],
    "annotations": [
        {"id": 1, "image_id": "a", "category_id": 7, "bbox": [0, 0, 10, 10], "area": 100}
    ],
    "categories": [{"id": 7, "name": "mug"}],
}
DET = {"id": 5, "image_id": "a", "category_id": 7, "bbox": [1, 1, 9, 9], "score": 0.5}


def _write(tmp_path, name, obj):
    path = tmp_path / name
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return path


def _gt(tmp_path):
    return load_ground_truth(_write(tmp_path, "gt.json", GT))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"bbox": [0, 0, 0, 5]}, "width and height must be > 0"),  # empty box
        ({"bbox": [0, 0, -3, 5]}, "width and height must be > 0"),  # negative size
        ({"bbox": [0, 0, 5]}, r"\[x, y, w, h\]"),  # three numbers
        ({"score": "high"}, "'score' must be a finite number"),  # not a number
        ({"image_id": "zzz"}, "image_id 'zzz' is not in the ground truth"),  # unknown image
        ({"category_id": 99}, "category_id 99 is unknown"),  # unknown category
        ({"category_id": 7.5}, "'category_id' must be an int"),  # float category
    ],
)
def test_bad_detection_named(tmp_path, change, message):
    path = _write(tmp_path, "dets.json", [DET, dict(DET, id=6, **change)])
    with pytest.raises(InputError, match=message) as err:
        load_detections(path, _gt(tmp_path))
    assert str(path) in str(err.value) and "entry 1 (id=6)" in str(err.value)


def test_nan_score_and_nan_box_refused(tmp_path):
    # JSON has no NaN, but Python's json writes it; the reader refuses the constant outright.
    path = tmp_path / "dets.json"
    path.write_text(json.dumps([dict(DET, score=math.nan)]))
    with pytest.raises(InputError, match="NaN is not valid JSON"):
        load_detections(path)


def test_missing_field_named(tmp_path):
    path = _write(
        tmp_path, "dets.json", [{"id": 1, "image_id": "a", "bbox": [0, 0, 1, 1], "score": 1.0}]
    )
    with pytest.raises(InputError, match=r"missing field.*'category_id'"):
        load_detections(path)


def test_malformed_json_names_line(tmp_path):
    path = _write(tmp_path, "dets.json", '[{"id": 1,\n "image_id": }]')
    with pytest.raises(InputError, match="malformed JSON at line 2"):
        load_detections(path)


def test_ids_all_or_none(tmp_path):
    no_ids = [{k: v for k, v in DET.items() if k != "id"}] * 2
    dets = load_detections(_write(tmp_path, "a.json", no_ids))
    assert dets.ids == [0, 1] and dets.ids_assigned
    with pytest.raises(InputError, match="1 of 2 detections have an 'id'"):
        load_detections(_write(tmp_path, "b.json", [DET, no_ids[0]]))
    with pytest.raises(InputError, match="duplicate detection id 5"):
        load_detections(_write(tmp_path, "c.json", [DET, DET]))


def test_extra_fields_preserved_and_input_untouched(tmp_path):

    rec = dict(DET, correct=None, gt_bbox=[1, 2, 3, 4])
    dets = load_detections(_write(tmp_path, "d.json", [rec]))
    out = dets.to_records(score=np.array([0.25]))
    assert out[0]["gt_bbox"] == [1, 2, 3, 4] and out[0]["score"] == 0.25
    assert dets.records[0]["score"] == 0.5  # the loaded record is not changed


def test_ground_truth_errors(tmp_path):
    bad = dict(GT, annotations=[dict(GT["annotations"][0], image_id="nope")])
    with pytest.raises(InputError, match="annotations entry 0 \\(id=1\\): unknown image_id 'nope'"):
        load_ground_truth(_write(tmp_path, "gt.json", bad))
    with pytest.raises(InputError, match="missing list 'annotations'"):
        load_ground_truth(_write(tmp_path, "gt2.json", {"images": []}))


@pytest.mark.parametrize(
    ("entries", "message"),
    [
        (
            [{"id": 5, "scores": [0.1, 0.2]}, {"id": 6, "scores": [0.3]}],
            "inconsistent V",
        ),  # V changes
        (
            [{"id": 5, "scores": [0.1]}, {"id": 99, "scores": [0.3]}],
            "unknown detection id 99",
        ),  # stray id
        ([{"id": 5, "scores": [0.1]}], "misses 1 of 2 detections"),  # a detection without scores
        ([{"id": 5, "scores": []}, {"id": 6, "scores": []}], "non-empty list"),  # empty scores
        ([{"id": 5, "scores": [0.1]}, {"id": 5, "scores": [0.1]}], "duplicate entry"),  # twice
        ([{"id": 5}], "needs 'id' and 'scores'"),  # missing field
    ],
)
def test_bad_score_file(tmp_path, entries, message):
    dets = load_detections(_write(tmp_path, "d.json", [DET, dict(DET, id=6)]))
    with pytest.raises(InputError, match=message):
        load_scores(_write(tmp_path, "s.json", entries), dets)


def test_scores_round_trip_in_detection_order(tmp_path):
    dets = load_detections(_write(tmp_path, "d.json", [DET, dict(DET, id=6)]))
    values = np.array([[0.1, 0.2], [0.3, 0.4]])
    path = tmp_path / "s.json"
    write_scores(path, dets, values)
    # shuffle the file: alignment is by id, not position
    path.write_text(json.dumps(json.loads(path.read_text())[::-1]))
    table = load_scores(path, dets)
    assert np.array_equal(table.values, values) and table.name == "s"


TEMPLATE_ENTRY = {
    "category_id": 1,
    "category_name": "mug",
    "image_files": ["a.png"],
    "mask_files": ["a_m.png"],
    "vp_names": ["0"],
}


def test_templates(tmp_path):
    obj = dict(TEMPLATE_ENTRY)
    objs = load_templates(_write(tmp_path, "t.json", [obj]))
    assert objs[0].num_viewpoints == 1
    with pytest.raises(InputError, match="same length"):
        load_templates(_write(tmp_path, "t2.json", [dict(obj, mask_files=[])]))
    with pytest.raises(InputError, match="unique int"):
        load_templates(_write(tmp_path, "t3.json", [obj, obj]))


@pytest.mark.parametrize(
    "extra, negative",
    [
        ({}, False),  # a list written before negatives existed reads as positive objects
        ({"negative": False}, False),
        ({"negative": True}, True),  # a distractor the user enrolled as "not this one"
        ({"negative": "yes"}, None),  # not a bool: refused
        ({"negative": 1}, None),  # an int is not a bool either
        ({"negative": None}, None),
    ],
)
def test_templates_negative_flag(tmp_path, extra, negative):
    obj = {**TEMPLATE_ENTRY, **extra}
    path = _write(tmp_path, "t.json", [obj])
    if negative is None:
        with pytest.raises(InputError, match="'negative' must be true or false"):
            load_templates(path)
    else:
        assert load_templates(path)[0].negative is negative


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    path = tmp_path / "out.json"
    write_json_atomic(path, {"ok": 1})
    with pytest.raises(ValueError, match="non-finite"):
        write_json_atomic(path, {"bad": [1.0, math.nan]})
    assert json.loads(path.read_text()) == {"ok": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]  # no temporary left behind
