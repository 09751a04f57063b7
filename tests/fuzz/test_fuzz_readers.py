"""Every reader on adversarial files: it returns a validated object or raises InputError, never
anything else; what it returns satisfies the format's invariants."""

from __future__ import annotations

import atexit
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flowverify.errors import InputError

from fuzz_strategies import malformed_image, malformed_json
from fuzzcount import record
from hostile import eval_world, image_world

# bounded for CI (the suite's time); FLOWVERIFY_FUZZ_EXAMPLES=2000 for a longer hunt
FUZZ = settings(
    max_examples=int(os.environ.get("FLOWVERIFY_FUZZ_EXAMPLES", 150)),
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    """The parsed valid documents every case starts from, and the image world's folder."""
    ev = eval_world(tmp_path_factory.mktemp("ev"))
    world = image_world(tmp_path_factory.mktemp("world"))
    docs = {name: json.loads((ev / f"{name}.json").read_text()) for name in ("gt", "dets")}
    docs["scores"] = json.loads((ev / "FPrec.json").read_text())
    docs["objects"] = json.loads((world / "objects.json").read_text())
    docs["images"] = json.loads((world / "images.json").read_text())
    docs["config"] = {"thresholds": {"FColor": 0.6, "FSame": None}, "refine_top_k": 3}
    docs["thresholds"] = _calibrated(ev)
    return docs, world


def _calibrated(ev: Path) -> dict:
    """A thresholds file from calibrate on the eval world, made certified at level 3 (the
    world certifies nothing; a certified file reaches the rule's checks)."""
    from flowverify.cli import main

    args = ["calibrate", "--gt", ev / "gt.json", "--dets", ev / "dets.json", "--score"]
    args += [f"{ev}/FPrec.json:0.5", "--target-precision", "0.3", "-o", ev / "T.json"]
    assert main([str(a) for a in args]) == 0
    t = json.loads((ev / "T.json").read_text())
    cuts = t["family"]["cuts"]
    t["certified"], t["best_certifiable_precision"] = True, 0.3
    t["rule"] = {
        "verified_only": True,
        "min_detector_score": cuts[3],
        "max_per_image": 10,
        "level": 3,
    }
    return t


SCRATCH = Path(tempfile.mkdtemp(prefix="flowverify-fuzz-readers-"))
atexit.register(shutil.rmtree, SCRATCH, True)


def _case(blob: bytes, name: str = "case.json") -> Path:
    """The case's bytes in the scratch folder (one file per name, overwritten by each case)."""
    (SCRATCH / name).write_bytes(blob)
    return SCRATCH / name


def _outcome(target: str, read) -> object:
    """What ``read()`` returns, or None when it refuses with InputError (anything else fails)."""
    try:
        value = read()
    except InputError:
        record(target, "refused")
        return None
    record(target, "accepted")
    return value


def _boxes_bounded(boxes_xywh: np.ndarray) -> None:
    """Boxes with w, h > 0 whose corners lie within MAX_COORD (so areas are finite)."""
    from flowverify.formats.coco import MAX_COORD

    xyxy = np.hstack([boxes_xywh[:, :2], boxes_xywh[:, :2] + boxes_xywh[:, 2:]])
    assert (boxes_xywh[:, 2:] > 0).all() and (np.abs(xyxy) <= MAX_COORD).all()
    assert np.isfinite(boxes_xywh[:, 2] * boxes_xywh[:, 3]).all()


@FUZZ
@given(st.data())
def test_ground_truth_reader(valid, data):
    from flowverify.formats import load_ground_truth

    gt = _outcome(
        "read ground truth", lambda: load_ground_truth(_case(malformed_json(data, valid[0]["gt"])))
    )
    if gt is not None:
        _boxes_bounded(gt.ann_boxes_xywh)
        assert np.isfinite(gt.ann_area).all() and (gt.ann_area >= 0).all()
        assert len({type(i) for i in gt.image_ids}) <= 1  # one id type per file
        assert len(set(gt.image_ids)) == len(gt.image_ids)


@FUZZ
@given(st.data())
def test_detections_reader(valid, data):
    from flowverify.formats import load_detections

    blob = malformed_json(data, valid[0]["dets"])
    dets = _outcome("read detections", lambda: load_detections(_case(blob)))
    if dets is not None:
        assert np.isfinite(dets.scores).all()
        _boxes_bounded(dets.boxes_xywh)
        assert len({type(i) for i in dets.ids}) <= 1 and len(set(dets.ids)) == len(dets)
        assert len({type(i) for i in dets.image_ids}) <= 1


@FUZZ
@given(st.data())
def test_score_file_reader(valid, data):
    from flowverify.formats import Detections, load_scores

    dets = Detections.from_records(valid[0]["dets"])
    blob = malformed_json(data, valid[0]["scores"])
    table = _outcome("read score file", lambda: load_scores(_case(blob), dets))
    if table is not None:
        assert table.values.shape[0] == len(dets) and np.isfinite(table.values).all()


@FUZZ
@given(st.data())
def test_template_list_reader(valid, data):
    from flowverify.formats import load_templates

    blob = malformed_json(data, valid[0]["objects"])
    objects = _outcome("read template list", lambda: load_templates(_case(blob)))
    for obj in objects or []:
        assert obj.num_viewpoints >= 1 and obj.category_name.strip()


@FUZZ
@given(st.data())
def test_coco_images_reader(valid, data):
    from flowverify.formats.coco import load_image_index

    blob = malformed_json(data, valid[0]["images"])
    index = _outcome("read COCO images", lambda: load_image_index(_case(blob), valid[1]))
    for entry in (index or {}).values():
        assert isinstance(entry.path, str)


@FUZZ
@given(st.data())
def test_verify_config_reader(valid, data):
    from flowverify.verify.config import VerifyConfig

    blob = malformed_json(data, valid[0]["config"])
    config = _outcome("read verify config", lambda: VerifyConfig.named(str(_case(blob))))
    if config is not None:
        for value in config.thresholds.values():
            assert value is None or (isinstance(value, float | int) and math.isfinite(value))


@FUZZ
@given(st.data())
def test_image_reader(valid, data):
    from flowverify.io import read_image

    good = cv2.imencode(".png", np.full((24, 32, 3), 120, np.uint8))[1].tobytes()
    name = data.draw(st.sampled_from(["x.png", "x.jpg", "x.tif"]), label="name")
    img = _outcome("read image", lambda: read_image(_case(malformed_image(data, good), name)))
    if img is not None:
        assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3


@FUZZ
@given(st.data())
def test_a_cut_jpeg_is_never_read(data):
    """A JPEG cut anywhere before its end-of-image marker is refused, never decoded in part."""
    import io

    from PIL import Image

    from flowverify.io import read_image

    rng = np.random.default_rng(data.draw(st.integers(0, 3), label="texture"))
    pixels = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    buf = io.BytesIO()
    progressive = data.draw(st.booleans(), label="progressive")
    Image.fromarray(pixels).save(buf, "JPEG", quality=85, progressive=progressive)
    whole = buf.getvalue()
    cut = whole[: data.draw(st.integers(3, len(whole) - 1), label="cut at")]
    with pytest.raises(InputError):
        read_image(_case(cut, "cut.jpg"))
    record("read a cut JPEG", "refused")


@FUZZ
@given(st.data())
def test_thresholds_file_reader(valid, data):
    from flowverify.certify.thresholds_file import load_thresholds
    from flowverify.certify.workflow import apply_thresholds
    from flowverify.formats import Detections, load_scores

    blob = malformed_json(data, valid[0]["thresholds"])
    t = _outcome("read thresholds file", lambda: load_thresholds(str(_case(blob))))
    if t is None:
        return
    assert isinstance(t["certified"], bool) and len(t["cat_ids"]) >= 1
    for key in ("target_precision", "delta"):
        assert key not in t or 0 < t[key] < 1
    level, cuts = t["rule"]["level"], t["family"]["cuts"]
    assert (0 <= level < 2 * len(cuts)) if t["certified"] else level == -1
    dets = Detections.from_records(valid[0]["dets"])
    scores = _case(json.dumps(valid[0]["scores"]).encode(), "FPrec.json")
    try:  # what apply does with it: mark detections, or refuse (a criterion without its file)
        records = apply_thresholds(t, dets, {"FPrec": load_scores(scores, dets)}, "t.json")
    except InputError:
        return
    assert len(records) == len(dets)
    assert t["certified"] or not any(r["accepted"] for r in records)
