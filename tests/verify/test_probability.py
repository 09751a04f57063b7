"""The verification probability: relative features, the combiner's fit and file, its use."""

import json

import numpy as np
import pytest

from flowverify.errors import InputError
from flowverify.verify.probability import (
    Combiner,
    best_viewpoint_scores,
    feature_source,
    features,
    fit,
    needed_checks,
)


def test_feature_names_say_what_they_read():
    assert feature_source("FSame@scene") == ("FSame", "scene")
    assert feature_source("detector") == ("detector", None)
    assert needed_checks(["detector", "FSame@object", "FRival", "FSame"]) == ("FSame", "FRival")
    with pytest.raises(InputError, match="after '@'"):
        feature_source("FSame@image")


def test_relative_features_compare_a_detection_with_its_image():
    # image a: object 1 twice and object 2 once; image b: one detection alone
    best = {"FSame": np.array([0.3, 0.1, 0.2, 0.9])}
    images, cats = ["a", "a", "a", "b"], [1, 1, 2, 1]
    det = np.array([0.5, 0.4, 0.6, 0.7])
    x = features(
        ["FSame", "FSame@scene", "FSame@object", "detector@object"], best, det, images, cats
    )
    np.testing.assert_allclose(x[:, 0], best["FSame"])
    # the scene: minus the median of the image's other detections
    np.testing.assert_allclose(x[:3, 1], [0.3 - 0.15, 0.1 - 0.25, 0.2 - 0.2])
    # the object: minus its object's best other box; object 2, alone of its object: the scene
    np.testing.assert_allclose(x[:3, 2], [0.3 - 0.1, 0.1 - 0.3, 0.2 - 0.2])
    np.testing.assert_allclose(x[:2, 3], [0.5 - 0.4, 0.4 - 0.5])
    # alone in its image: no reference, 0
    assert x[3, 1] == 0 and x[3, 2] == 0


def test_a_level_shift_of_the_whole_image_leaves_relative_features_as_they_are():
    rng = np.random.default_rng(0)
    same = rng.random(12)
    images, cats = [i // 4 for i in range(12)], [i % 3 for i in range(12)]
    det = rng.random(12)
    names = ["FSame@scene", "FSame@object"]
    here = features(names, {"FSame": same}, det, images, cats)
    shifted = features(names, {"FSame": same * 0 + same - 0.6}, det, images, cats)
    np.testing.assert_allclose(here, shifted, atol=1e-12)


def test_unscored_detections_get_probability_zero():
    best = {"FSame": np.array([0.8, np.nan])}
    model = Combiner(("FSame", "FSame@scene"), (2.0, 1.0), 0.0, (0.5, 0.0), (0.2, 0.1))
    p = model.score(best, np.array([0.9, 0.9]), ["a", "a"], [1, 2])
    assert p[0] > 0.5 and p[1] == 0.0


def test_best_viewpoint_scores_ignore_uncomputed_viewpoints():
    best = best_viewpoint_scores({"T": np.array([[0.1, np.nan, 0.4], [np.nan] * 3])})["T"]
    assert best[0] == 0.4 and np.isnan(best[1])


def test_fit_separates_and_is_deterministic():
    rng = np.random.default_rng(1)
    right = rng.random(400) < 0.3
    x = np.c_[right + rng.normal(0, 0.5, 400), rng.normal(0, 1, 400)]
    x[3, 0] = np.nan  # left out of the fit
    a = fit(["FSame", "FColor"], x, right, min_probability=0.7)
    b = fit(["FSame", "FColor"], x, right, min_probability=0.7)
    assert a == b
    assert a.weights[0] > 1.0 and abs(a.weights[1]) < 0.3
    p = a.probability(x)
    assert p[3] == 0.0
    kept = ~np.isnan(x).any(axis=1)
    # calibrated on its own data: the mean probability is the share of right ones
    assert abs(p[kept].mean() - right[kept].mean()) < 0.01
    with pytest.raises(InputError, match="right and wrong"):
        fit(["FSame"], x[:, :1], np.zeros(400, bool))


def test_combiner_file_round_trip_and_errors(tmp_path):
    model = Combiner(("FRival", "detector@object"), (1.5, 0.5), -1.0, (0.5, 0.0), (0.1, 0.2))
    again = Combiner.from_json(json.loads(json.dumps(model.to_json())))
    assert again == model
    assert again.with_operating_point(0.9).min_probability == 0.9
    with pytest.raises(InputError, match="not a combiner"):
        Combiner.from_json({"features": ["FSame"]}, "x.json")
    with pytest.raises(InputError, match="as many"):
        Combiner(("FSame",), (1.0, 2.0), 0.0, (0.0,), (1.0,))
    with pytest.raises(InputError, match="positive"):
        Combiner(("FSame",), (1.0,), 0.0, (0.0,), (0.0,))
    with pytest.raises(InputError, match="min_probability"):
        Combiner(("FSame",), (1.0,), 0.0, (0.0,), (1.0,), min_probability=1.5)


def test_the_shipped_combiner_reads_checks_that_flowverify_scores():
    from flowverify.verify.registry import verifier_tests

    model = Combiner.shipped()
    assert set(model.checks) <= set(verifier_tests("flowmatchnet", True))
    assert 0 < model.min_probability < 1
    assert model.made_by and model.fitted_on


def test_min_probability_needs_a_combiner():
    from flowverify.verify.config import VerifyConfig

    with pytest.raises(InputError, match="needs a decision that gives a probability"):
        VerifyConfig.resolve("paper", min_probability=0.5)
    config = VerifyConfig.resolve(None, min_probability=0.25)
    assert config.decision == "absolute-2026"
    assert config.decision_settings()["min_probability"] == 0.25
