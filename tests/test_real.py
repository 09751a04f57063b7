"""The real-photo evaluations, end to end, on data the tests make: ``bench lmo`` on a tiny BOP
folder (:mod:`scenes.bop_world`) and ``bench dreambooth`` on a few DreamBooth-like subjects
(sample photos pasted on a texture, a class table with look-alikes and a pet)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from flowverify.detect import DEFAULT_WEIGHTS, SCENE_SCALES

pytest.importorskip("torch")
skimage_data = pytest.importorskip("skimage.data")
sys.path.insert(0, str(Path(__file__).parent / "scenes"))
import bop_world  # noqa: E402

from flowverify.cli import main  # noqa: E402
from flowverify.detect.model import similarity_name  # noqa: E402

SUBJECTS = {"mug_a": "mug", "mug_b": "mug", "toy": "toy", "pup": "dog"}  # the dog: a pet
PHOTOS = {"mug_a": "coffee", "mug_b": "coffee", "toy": "astronaut", "pup": "chelsea"}


def _dreambooth(root: Path) -> Path:
    folder = root / "dreambooth"
    rng = np.random.default_rng(0)
    background = cv2.resize(np.repeat(skimage_data.gravel()[..., None], 3, 2), (320, 240))
    for subject, photo in PHOTOS.items():
        (folder / subject).mkdir(parents=True)
        obj = cv2.resize(getattr(skimage_data, photo)(), (120, 120))
        if subject == "mug_b":  # a look-alike: the same photo, tinted
            obj = np.clip(obj * np.array([0.8, 1.0, 1.2]), 0, 255).astype(np.uint8)
        for i in range(4):
            img = background.copy()
            x, y = rng.integers(10, 190), rng.integers(10, 110)
            img[y : y + 120, x : x + 120] = obj
            cv2.imwrite(
                str(folder / subject / f"{i:02d}.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            )
    rows = "\n".join(f"{s},{c}" for s, c in SUBJECTS.items())
    (folder / "prompts_and_classes.txt").write_text(f"Classes\n\nsubject_name,class\n{rows}\n")
    return root


def test_bench_dreambooth_claims_each_subject_against_its_look_alikes(tmp_path, capsys):
    data = _dreambooth(tmp_path / "data")
    out = tmp_path / "out"
    assert main(["bench", "dreambooth", "--data", str(data), "--out", str(out)]) == 0
    claims = json.loads((out / "claims.json").read_text())
    kinds = [(c["subject"], c["kind"]) for c in claims]
    # the pet is out; 1 right claim each (4 photos, 3 enrolled), the other mug, one other class
    assert sorted(kinds) == sorted(
        [(s, "same") for s in ("mug_a", "mug_b", "toy")]
        + [("mug_a", "look-alike"), ("mug_b", "look-alike")]
        + [(s, "other-class") for s in ("mug_a", "mug_b", "toy")]
    )
    assert all(c["right"] == (c["kind"] == "same") for c in claims)
    report = (out / "report.md").read_text()
    assert "| relative-2026 (at 0.5) |" in report and "| absolute-2026 (at" in report
    assert report == capsys.readouterr().out


def test_bench_lmo_on_a_tiny_bop_folder(tmp_path, monkeypatch, capsys):
    from flowverify.experiments import real

    data = tmp_path / "data"
    bop_world.make_bop(data / "lmo", "000002")
    monkeypatch.setattr(real, "LMO_TEST_FROM", 8)  # its frames 10 and 12 are the test half
    out = tmp_path / "out"
    argv = ["bench", "lmo", "--data", str(data), "--out", str(out), "--top-k", "3"]
    assert main([*argv, "--splits", "test"]) == 0
    report = (out / "report-top3.md").read_text()
    assert report == capsys.readouterr().out
    rows = {line.split(" | ")[0].lstrip("| "): line for line in report.splitlines()[4:]}
    assert set(rows) >= {"the detector", "relative-2026", "absolute-2026", "a perfect verifier"}
    ap = {m: float(line.split(" | ")[1]) for m, line in rows.items()}
    assert all(ap["a perfect verifier"] >= v for v in ap.values())
    scores = json.loads((out / "test-top3" / "flowmatchnet" / "FSame.json").read_text())
    assert len(scores) == len(json.loads((out / "test-top3" / "detections.json").read_text()))
    # a re-run reuses every stage: the same report
    assert main([*argv, "--splits", "test"]) == 0
    assert capsys.readouterr().out == report
    # a stage scored with other rival settings scores only the checks that read the rivals
    # again (the same numbers under the shipped ones); other settings of the object's own
    # pass are refused
    stage = out / "test-top3" / "flowmatchnet"
    settings = json.loads((stage / "config.json").read_text())
    frival, fsame = (stage / "FRival.json").read_text(), (stage / "FSame.json").stat().st_mtime_ns
    (stage / "config.json").write_text(json.dumps({**settings, "rival_top_k": 2}))
    (stage / "FRival.json").write_text("[]")  # what a stale file would hold: not read
    assert main([*argv, "--splits", "test"]) == 0
    assert capsys.readouterr().out == report
    assert (stage / "FRival.json").read_text() == frival
    assert (stage / "FSame.json").stat().st_mtime_ns == fsame
    assert json.loads((stage / "config.json").read_text()) == settings
    (stage / "config.json").write_text(json.dumps({**settings, "refine_top_k": 1}))
    assert main([*argv, "--splits", "test"]) == 2
    assert "object's pass" in capsys.readouterr().err
    (stage / "config.json").write_text(json.dumps(settings))
    # the stage records the detector's scene passes, weights and similarity dtype, and refuses
    # other ones
    auto = similarity_name()
    record = json.loads((out / "test-top3" / "detector.json").read_text())
    assert record == {"scales": list(SCENE_SCALES), "weights": DEFAULT_WEIGHTS, "similarity": auto}
    other_dtype = "float32" if auto == "bfloat16" else "bfloat16"
    assert main([*argv, "--splits", "test", "--precision", other_dtype]) == 2
    assert "use another --out" in capsys.readouterr().err
    assert main([*argv, "--splits", "test", "--scales", "2", "1"]) == 2
    assert "use another --out" in capsys.readouterr().err
    assert main([*argv, "--splits", "test", "--weights", "detector-s2"]) == 2
    assert "use another --out" in capsys.readouterr().err
    other = tmp_path / "other"
    argv2 = ["bench", "lmo", "--data", str(data), "--out", str(other), "--top-k", "3"]
    assert main([*argv2, "--splits", "test", "--scales", "2", "1"]) == 0
    record = json.loads((other / "test-top3" / "detector.json").read_text())
    assert record == {"scales": [2.0, 1.0], "weights": DEFAULT_WEIGHTS, "similarity": auto}
    # a stage recorded before the weights (and the dtype) were is detector-s2's, in float32
    (out / "test-top3" / "detector.json").write_text(json.dumps({"scales": [1.0]}))
    assert main([*argv, "--splits", "test"]) == 2
    s2 = ["--splits", "test", "--weights", "detector-s2", "--precision", "float32", "--scales", "1"]
    assert main([*argv, *s2]) == 0


def test_box_and_presence_labels_judge_each_box_on_its_own(tmp_path):
    from flowverify.experiments.real_report import box_labels, presence_labels
    from flowverify.formats.coco import Detections, load_ground_truth

    anns = [
        {
            "id": 1,
            "image_id": 1,
            "category_id": 1,
            "bbox": [10, 10, 20, 20],
            "area": 400,
            "iscrowd": 0,
        },
        {
            "id": 2,
            "image_id": 1,
            "category_id": 1,
            "bbox": [60, 60, 20, 20],
            "area": 400,
            "iscrowd": 1,
        },
    ]
    images = [{"id": 1, "width": 100, "height": 100, "file_name": "a.jpg"}]
    (tmp_path / "gt.json").write_text(
        json.dumps({"images": images, "annotations": anns, "categories": [{"id": 1, "name": "o"}]})
    )
    gt = load_ground_truth(tmp_path / "gt.json")
    boxes = [
        [10, 10, 20, 20],  # on the instance: right either way
        [11, 11, 20, 20],  # a shifted copy of it: right too (not a duplicate here)
        [0, 0, 60, 60],  # the instance inside a loose box: a claim is right, a box is not
        [60, 60, 20, 20],  # only on the ignored instance: unknown
        [40, 80, 10, 10],  # on nothing: wrong
    ]
    dets = Detections.from_records(
        [{"image_id": 1, "category_id": 1, "bbox": b, "score": 0.5} for b in boxes]
    )
    right, known = box_labels(gt, dets)
    assert right.tolist() == [True, True, False, False, False]
    assert known.tolist() == [True, True, True, False, True]
    right, known = presence_labels(gt, dets)
    assert right.tolist() == [True, True, True, False, False]
    assert known.tolist() == [True, True, True, False, True]


def test_equal_mass_ece_is_zero_when_calibrated_and_counts_the_gap():
    from flowverify.experiments.real_report import equal_mass_ece

    p = np.repeat([0.1, 0.9], 150)
    every_tenth = np.arange(150) % 10 == 0
    right = np.r_[every_tenth, ~every_tenth]  # 10 % and 90 % right, spread through each
    assert equal_mass_ece(p, right) == pytest.approx(0.0, abs=1e-12)
    alternating = np.arange(300) % 2 == 0  # half right in every bin
    assert equal_mass_ece(np.full(300, 0.9), alternating) == pytest.approx(0.4)


def test_duplicates_rank_after_their_object_best_box():
    from flowverify.rule import DUPLICATE_RANK, dedup_ranked, duplicates

    images, cats = ["a", "a", "a", "b"], [1, 1, 2, 1]
    p = np.array([0.6, 0.8, 0.3, 0.2])
    assert duplicates(images, cats, p).tolist() == [True, False, False, False]
    assert dedup_ranked(images, cats, p).tolist() == [0.6 * DUPLICATE_RANK, 0.8, 0.3, 0.2]
