import itertools
import json

import numpy as np
import pytest

from flowverify.evaluate import CocoEvaluator
from flowverify.evaluate.search import (
    Objective,
    ablation,
    accepted,
    evaluate_criteria,
    grid_search,
)
from flowverify.evaluate.worlds import random_world
from flowverify.formats.coco import Detections, load_ground_truth
from flowverify.formats.scores import ScoreTable
from flowverify.rule import rerank_scores
from flowverify.verify import Criterion


@pytest.fixture
def world(tmp_path):
    gt_dict, dets = random_world(21, n_images=15)
    path = tmp_path / "gt.json"
    path.write_text(json.dumps(gt_dict))
    gt = load_ground_truth(path)
    d = Detections.from_records(dets, "dets", gt)
    rng = np.random.default_rng(0)
    tables = [ScoreTable(n, f"{n}.json", rng.uniform(size=(len(d), 3))) for n in ("a", "b")]
    return CocoEvaluator(gt, d), tables


@pytest.mark.parametrize("objective", ["map", "max_precision", "precision@0.5", "accepted@0.6"])
@pytest.mark.parametrize("jobs", [1, 2])
def test_grid_search_finds_the_brute_force_best(world, objective, jobs):
    evaluator, tables = world
    grids = [(0.0, 0.3, 0.6), (0.2, 0.8)]
    obj = Objective.parse(objective)
    result = grid_search(evaluator, tables, grids, obj, jobs=jobs)
    assert len(result.rows) == 6
    brute = []
    for t in itertools.product(*grids):
        r = evaluate_criteria(
            evaluator, [Criterion(tab, th) for tab, th in zip(tables, t, strict=True)]
        )
        criteria = [Criterion(tab, th) for tab, th in zip(tables, t, strict=True)]
        brute.append((obj.value(r, evaluator, criteria), t))
    best_value = max(v for v, _ in brute)
    first_best = next(t for v, t in brute if v == best_value)
    assert result.best["objective"] == best_value
    assert (result.best["a"], result.best["b"]) == first_best


def test_ablation_rows(world):
    evaluator, tables = world
    rows = ablation(evaluator, [Criterion(tables[0], 0.5), Criterion(tables[1], 0.5)], jobs=2)
    assert [label for label, _ in rows] == [
        "Base detector",
        "All tests",
        "All tests - a",
        "All tests - b",
    ]
    assert rows[0][1].map == evaluator.evaluate().map
    only_b = evaluate_criteria(evaluator, [Criterion(tables[1], 0.5)])
    assert rows[2][1].map == only_b.map


def test_accepted_counts_what_passes_and_the_objective_prefers_reaching_the_precision(world):
    evaluator, _ = world
    flags = evaluator.match()
    right = flags.tp & flags.evaluated
    # a rule that passes exactly the right detections, and one that passes everything
    oracle = ScoreTable("oracle", "oracle.json", right[:, None].astype(float))
    perfect = accepted(evaluator, [Criterion(oracle, 0.5)])
    assert (perfect.accepted, perfect.precision, perfect.recall) == (int(right.sum()), 1.0, 1.0)
    every = accepted(evaluator, [])
    assert every.accepted == len(right) and every.precision == pytest.approx(right.mean())
    obj = Objective.parse("accepted@0.9")
    assert obj.label == "accepted@0.9" and every.precision < 0.9
    base = evaluate_criteria(evaluator, [])
    assert obj.value(base, evaluator, []) == pytest.approx(every.precision - 1)  # below P
    assert obj.value(base, evaluator, [Criterion(oracle, 0.5)]) == 1.0
    with pytest.raises(ValueError, match="needs the evaluator"):
        obj.value(base)


@pytest.mark.parametrize("text", ["precision@1.5", "recall", "precision@x", "accepted@2"])
def test_bad_objective(text):
    with pytest.raises(ValueError, match="unknown objective"):
        Objective.parse(text)


def test_one_instance_per_image_in_accepted_and_evaluation(world):
    from flowverify.rule import one_per_image

    evaluator, tables = world
    d = evaluator.dets
    crit = [Criterion(tables[0], 0.3)]
    plain, one = accepted(evaluator, crit), accepted(evaluator, crit, unique=True)
    ok = (tables[0].values > 0.3).any(axis=1)
    kept = one_per_image(ok, d.image_ids, d.category_ids, d.scores)
    assert one.accepted == int(kept.sum()) < plain.accepted == int(ok.sum())
    want = evaluator.evaluate(rerank_scores(d.scores, kept))
    assert evaluate_criteria(evaluator, crit, unique=True).map == want.map
    rows = ablation(evaluator, crit, jobs=1, unique=True)
    assert rows[1][1].map == want.map
