import itertools
import json

import numpy as np
import pytest

from flowverify.certify.confidence import fit_logistic, reliability
from flowverify.certify.ltt import fixed_sequence
from flowverify.certify.rule import AcceptanceFamily, apply_rule
from flowverify.certify.validation import validate_splits
from flowverify.certify.workflow import calibrate_files, prepare
from flowverify.cli import main
from flowverify.evaluate.coco_eval import CocoEvaluator
from flowverify.evaluate.worlds import random_world
from flowverify.formats.coco import Detections, load_ground_truth
from flowverify.formats.scores import ScoreTable
from flowverify.verify import Criterion


def _world(tmp_path, seed=0, n_images=600, false_pass=0.7525):
    """A random world with a verifier that passes ~88 % of true and ~1 % of false detections."""
    gt_dict, records = random_world(seed, n_images=n_images)
    path = tmp_path / f"gt{seed}.json"
    path.write_text(json.dumps(gt_dict))
    gt = load_ground_truth(path)
    dets = Detections.from_records(records, "dets", gt)
    truth = CocoEvaluator(gt, dets).match().tp
    rng = np.random.default_rng(seed)
    shape = (len(dets), 3)
    values = np.where(
        truth[:, None], rng.uniform(0.5, 1.0, shape), rng.uniform(0.0, false_pass, shape)
    )
    return (
        gt,
        dets,
        [Criterion(ScoreTable("verifier", "verifier.json", values), 0.75)],
        gt_dict,
        records,
        values,
    )


def test_family_levels_are_nested_cuts():
    fam = AcceptanceFamily(cuts=(0.9, 0.5, 0.1), max_per_image=2)
    scores = np.array([0.95, 0.6, 0.2, 0.05, 0.6])
    passed = np.array([True, False, True, True, True])
    assert fam.entry_level(scores, passed).tolist() == [0, 4, 2, 3, 1]
    imgs = ["a"] * 5
    eligible = np.ones(5, bool)
    sets = [apply_rule(fam, k, imgs, scores, passed, eligible) for k in range(-1, fam.num_levels)]
    for small, big in itertools.pairwise(sets):
        assert not (small & ~big).any()  # nested
    assert max(s.sum() for s in sets) == 2  # the per-image cap holds


def test_tied_scores_enter_together_and_cap_breaks_ties_by_file_order():
    fam = AcceptanceFamily(cuts=(0.9, 0.5), max_per_image=2)
    scores = np.full(4, 0.7)  # all tied
    passed = np.ones(4, bool)
    assert fam.entry_level(scores, passed).tolist() == [1, 1, 1, 1]
    acc = apply_rule(fam, 1, ["a", "a", "a", "b"], scores, passed, np.ones(4, bool))
    assert acc.tolist() == [True, True, False, True]
    assert not apply_rule(fam, 0, ["a"] * 4, scores, passed, np.ones(4, bool)).any()


def test_calibrate_with_all_scores_tied(tmp_path):
    gt, dets, crit, *_ = _world(tmp_path, seed=3, n_images=300)
    tied = Detections.from_records([dict(r, score=0.5) for r in dets.records], "tied", gt)
    crit = [Criterion(c.table, c.threshold) for c in crit]
    cert, out = calibrate_files(
        prepare(gt, tied, crit), AcceptanceFamily(max_per_image=3), 0.8, 0.1
    )
    assert cert.certified and out["calibration"]["precision"] >= 0.8
    # with one score value only "verified" can separate: whatever level is certified accepts
    # verified detections only, and tied detections in one image are taken in file order
    data = prepare(gt, tied, crit)
    fam = AcceptanceFamily(max_per_image=3)
    acc = apply_rule(
        fam, out["rule"]["level"], tied.image_ids, tied.scores, data.passed, data.eligible
    )
    assert acc.any() and not (acc & ~data.passed).any()


def test_unreachable_target_is_reported(tmp_path):
    gt, dets, crit, *_ = _world(tmp_path, seed=1, n_images=300, false_pass=0.95)  # a weak verifier
    cert, out = calibrate_files(prepare(gt, dets, crit), AcceptanceFamily(), 0.99, 0.05)
    assert not cert.certified and out["rule"]["level"] == -1
    assert cert.text.startswith("Not certified")
    assert out["best_certifiable_precision"] is None or out["best_certifiable_precision"] < 0.99
    assert str(out["best_certifiable_precision"])[:4] in cert.text or "no precision" in cert.text


def test_certificate_holds_over_random_splits(tmp_path):
    # the guarantee, checked: realised test precision >= target in >= 1 - delta of the splits
    gt, dets, crit, *_ = _world(tmp_path, seed=2, n_images=1200)
    data = prepare(gt, dets, crit)
    r = validate_splits(
        data, AcceptanceFamily(max_per_image=3), 0.85, 0.1, "wsr", splits=40, seed=5
    )
    assert r["share_certified"] > 0.5  # the check is not vacuous
    assert r["share_holding"] >= 0.9
    assert 0 < r["mean_recall"] <= r["oracle_mean_recall"] + 0.05


def test_more_evidence_certifies_a_looser_rule(tmp_path):
    gt, dets, crit, *_ = _world(tmp_path, seed=4, n_images=1200)
    counts = prepare(gt, dets, crit).counts(AcceptanceFamily(max_per_image=3))
    rows = np.arange(len(counts.images))
    small = fixed_sequence(counts.subset(rows[:200]), 3, 0.85, 0.1).level
    large = fixed_sequence(counts, 3, 0.85, 0.1).level
    assert large >= small and large >= 0


def test_logistic_and_ece():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4000, 2))
    p = 1 / (1 + np.exp(-(0.5 + 2 * x[:, 0])))
    y = (rng.uniform(size=4000) < p).astype(float)
    model = fit_logistic(x, y, ["a", "b"])
    pred = model.predict(x)
    assert abs(model.weights[1]) < 0.15 * abs(model.weights[0])  # the useless feature stays small
    assert reliability(pred, y)["ece"] < 0.03
    assert reliability(np.full(4000, 0.9), y)["ece"] > 0.2  # a miscalibrated predictor is caught


def test_cli_calibrate_and_apply(tmp_path, capsys):
    *_, records, values = _world(tmp_path, seed=6, n_images=400)
    (tmp_path / "dets.json").write_text(json.dumps(records))
    (tmp_path / "verifier.json").write_text(
        json.dumps(
            [{"id": r["id"], "scores": v.tolist()} for r, v in zip(records, values, strict=True)]
        )
    )
    args = [
        "calibrate",
        "--gt",
        str(tmp_path / "gt6.json"),
        "--dets",
        str(tmp_path / "dets.json"),
        "--score",
        f"{tmp_path}/verifier.json:0.75",
        "--target-precision",
        "0.8",
        "--delta",
        "0.1",
        "--max-per-image",
        "3",
        "--reliability-plot",
        str(tmp_path / "rel.png"),
        "-o",
        str(tmp_path / "thr.json"),
    ]
    assert main(args) == 0
    thr = json.loads((tmp_path / "thr.json").read_text())
    assert thr["certified"] and "With probability at least 90%" in thr["certificate"]
    assert (tmp_path / "rel.png").exists()
    assert (
        main(
            [
                "apply",
                str(tmp_path / "thr.json"),
                "--dets",
                str(tmp_path / "dets.json"),
                "--score",
                str(tmp_path / "verifier.json"),
                "-o",
                str(tmp_path / "out.json"),
            ]
        )
        == 0
    )
    out = json.loads((tmp_path / "out.json").read_text())
    acc = [r for r in out if r["accepted"]]
    rest = [r for r in out if not r["accepted"]]
    assert acc and min(r["score"] for r in acc) > max(r["score"] for r in rest)
    assert all(0 <= r["p_correct"] <= 1 for r in out)
    # apply without the score file the thresholds name: one clear line, exit 2, nothing written
    assert (
        main(
            [
                "apply",
                str(tmp_path / "thr.json"),
                "--dets",
                str(tmp_path / "dets.json"),
                "-o",
                str(tmp_path / "o2.json"),
            ]
        )
        == 2
    )
    assert "score files for ['verifier']" in capsys.readouterr().err
    assert not (tmp_path / "o2.json").exists()


@pytest.mark.parametrize(("target", "delta"), [(1.0, 0.05), (0.9, 0.0)])
def test_bad_target_or_delta(tmp_path, target, delta):
    gt, dets, crit, *_ = _world(tmp_path, seed=7, n_images=50)
    with pytest.raises(ValueError, match="must be in"):
        calibrate_files(prepare(gt, dets, crit), AcceptanceFamily(), target, delta)
