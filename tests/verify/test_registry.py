"""The registries: every matcher feeds registered checks, thresholds resolve by check name, every
matcher is a Matcher."""

import pytest

from flowverify.errors import InputError
from flowverify.verify.checks import ViewInputs, all_checks, check, paper_checks
from flowverify.verify.config import VerifyConfig
from flowverify.verify.registry import MATCHERS, matcher_spec, verifier_tests


def test_every_matcher_feeds_registered_tests_with_a_score_function():
    for spec in MATCHERS.values():
        assert all(callable(all_checks()[t].score) for t in spec.checks())
    paper = ("SimObj", "FColor", "FRigid", "FPrec", "FRec")
    assert paper_checks() == (*paper, "SMatches", "SPrecision")
    assert verifier_tests("flowmatchnet") == (*paper, "FFeat", "FTex", "FSame", "FRival", "FFit")
    assert verifier_tests("sift") == ("SimObj", "SMatches", "SPrecision")
    # without a verification head, the checks that need one are not fed
    assert verifier_tests("flowmatchnet", has_head=False) == (*paper, "FFeat", "FTex")


def test_paper_defaults_and_overrides_by_test_name():
    defaults = {t: VerifyConfig().threshold(t) for t in verifier_tests("flowmatchnet")}
    assert defaults == {"SimObj": 0.0, "FColor": 0.5, "FRigid": 0.9, "FPrec": 0.9, "FRec": 0.3} | {
        "FFeat": None,  # beyond the paper: out of its rule
        "FTex": None,
        "FSame": None,
        "FRival": None,
        "FFit": None,
    }
    config = VerifyConfig.from_dict({"thresholds": {"FColor": 0.6}})
    assert config.threshold("FColor") == 0.6 and config.threshold("FRec") == 0.3


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"thresholds": {"FColour": 0.6}}, "unknown tests"),  # a misspelt test
        ({"color": 0.6}, "unknown verify settings"),  # not a setting
        ({"checks": {"FRigid": {"method": "lmeds"}}}, "unknown FRigid method"),
        ({"checks": {"FRigid": {"sample": "random"}}}, "unknown FRigid sample"),
        (
            {"checks": {"FRigid": {"samples": "paper"}}},
            r"unknown settings \['samples'\] of check FRigid",
        ),
        ({"checks": {"SimObj": {"iou": 1.5}}}, "SimObj 'iou'"),
        ({"checks": {"FColour": {}}}, "unknown tests"),
        ({"decision": "vote"}, "unknown decision 'vote'"),
        (
            {"decisions": {"relative-2026": {"min_probability": 2.0}}, "decision": "relative-2026"},
            "min_probability",
        ),
        (
            {"decisions": {"relative-2026": {"floor": 0.1}}, "decision": "relative-2026"},
            "unknown settings",
        ),
        # a conflict names both settings
        (
            {"decision": "relative-2026", "thresholds": {"FColor": 0.6}},
            "'thresholds' are given but 'decision'",
        ),
        (
            {"decisions": {"relative-2026": {"min_probability": 0.3}}},
            "'decisions.relative-2026' is given but 'decision' is 'paper'",
        ),
        ({"combiner": None, "decision": "relative-2026"}, "'combiner' asks for decision 'paper'"),
    ],
)
def test_bad_settings_are_refused(settings, message):
    with pytest.raises(InputError, match=message):
        VerifyConfig.from_dict(settings)


def test_unknown_matcher_is_refused():
    with pytest.raises(InputError, match="unknown matcher 'orb'"):
        matcher_spec("orb")


def test_frigid_uses_the_configured_ransac():
    import numpy as np

    from flowverify.match.matches import Matches

    assert VerifyConfig().check_settings("FRigid")["sample"] == "paper"  # the paper's RANSAC
    rng = np.random.default_rng(0)
    a = rng.uniform(10, 240, (2000, 2)).astype(np.float32)
    b = (a * 0.8 + 20).astype(np.float32)  # an affine motion: rigid
    b[:600] = rng.uniform(0, 256, (600, 2))  # 30 % outliers, less confident
    conf = np.r_[np.full(600, 0.2), np.full(1400, 0.9)].astype(np.float32)
    crop = np.zeros((256, 256, 3), np.uint8)
    m = Matches(a, b, conf)
    out = {}
    for sample in ("paper", "guided"):
        conf = VerifyConfig(checks={"FRigid": {"sample": sample}}).check_settings("FRigid")
        view = ViewInputs(None, crop, (0, 0, 256, 256), conf, matches=m)
        score, _ = check("FRigid").score(view)
        assert abs(score - 0.7) < 0.05
        out[sample] = score
        # batched or alone: the same score
        assert check("FRigid").many([view, view])[1][0] == score
    assert out["paper"] != out["guided"]  # different subsets: the option is used


def test_moved_names_still_import_with_a_deprecation_warning():
    from importlib import import_module

    import flowverify.rule

    # (flowverify.verify's own name ``rerank`` is the function: import the modules by path)
    rerank = import_module("flowverify.verify.rerank")
    decide = import_module("flowverify.verify.decide")

    with pytest.warns(DeprecationWarning, match="moved to flowverify.rule.rerank_scores"):
        assert rerank.rerank_scores is flowverify.rule.rerank_scores
    with pytest.warns(DeprecationWarning, match="flowverify.verify.context.StageTimes"):
        assert decide.StageTimes.__name__ == "StageTimes"
    with pytest.raises(AttributeError):
        rerank.no_such_name  # noqa: B018


def test_every_matcher_is_a_matcher():
    import inspect

    from flowverify.match.api import FlowMatcher
    from flowverify.match.baselines import SiftMatcher, XFeatMatcher
    from flowverify.match.matches import Matcher

    for cls in (FlowMatcher, SiftMatcher, XFeatMatcher):
        assert all(hasattr(cls, name) for name in ("prepare", "match"))
        params = inspect.signature(cls.match).parameters
        assert list(params)[:3] == ["self", "prepared", "crop"] and "head_only" in params
    assert isinstance(SiftMatcher(), Matcher)


def test_importing_a_moved_module_leaves_the_package_names_alone():
    from importlib import import_module

    import flowverify.verify

    import_module("flowverify.verify.rerank")
    assert callable(flowverify.verify.rerank)  # the function, not the deprecated module
