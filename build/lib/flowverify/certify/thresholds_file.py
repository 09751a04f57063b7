"""The thresholds file's schema: what ``flowverify calibrate`` writes and ``apply`` reads.

Every field is checked for type and range, the fields that restate one another must agree, and
unknown keys are refused, so a tampered file is refused with one line instead of being applied
with detections marked "certified" (``"certified": "false"``, a string, is not false; neither is
a target precision of 0, which any rule meets, or an empty list of classes, which accepts
nothing). The ranges are those ``calibrate`` accepts on its command line.
"""

from __future__ import annotations

import itertools

from flowverify.errors import InputError
from flowverify.formats.atomic import read_json
from flowverify.formats.schema import (
    bool_value,
    int_value,
    is_real,
    known_keys,
    list_value,
    real_value,
    str_value,
)

THRESHOLDS_KEYS = (
    "certified",
    "certificate",
    "target_precision",
    "delta",
    "bound",
    "starts",
    "seed",
    "rule",
    "criteria",
    "cat_ids",
    "family",
    "calibration",
    "best_certifiable_precision",
    "p_correct",
    "config",
)
BOUNDS = ("wsr", "hb")  # calibrate --bound
MAX_PER_IMAGE = 10**9


def load_thresholds(path: str) -> dict:
    """The thresholds file at ``path``, validated (see the module docstring)."""
    data = read_json(path)
    if not isinstance(data, dict) or "criteria" not in data:
        raise InputError("not a thresholds file written by 'flowverify calibrate'", path)
    required = ("certified", "rule", "criteria", "cat_ids", "family", "p_correct")
    optional = tuple(k for k in THRESHOLDS_KEYS if k not in required)
    known_keys(data, "the thresholds file", path, required, optional)
    certified = bool_value(data["certified"], "'certified'", path)
    names = _criteria(data["criteria"], path)
    cuts, max_per_image = _family(data["family"], path)
    _rule(data["rule"], certified, cuts, max_per_image, path)
    ids = list_value(data["cat_ids"], "'cat_ids'", path, min_len=1)
    for k, c in enumerate(ids):
        int_value(c, f"'cat_ids[{k}]'", path)
    if len(set(ids)) != len(ids):
        raise InputError(f"'cat_ids' repeat: {ids!r:.80}", path)
    _calibration_settings(data, len(cuts), path)
    _p_correct(data["p_correct"], names, path)
    return data


def unit_open(value, what: str, path: str) -> float:
    """``value`` as a number in the open interval (0, 1), or InputError."""
    v = real_value(value, what, path, lo=0.0, hi=1.0)
    if v in (0.0, 1.0):
        raise InputError(f"{what} must be in (0, 1), got {value!r}", path)
    return v


def _criteria(criteria, path: str) -> list[str]:
    names = []
    for i, c in enumerate(list_value(criteria, "'criteria'", path)):
        entry = f"criteria {i}"
        known_keys(c, "a criterion", path, ("name", "threshold"), ("file",), entry)
        names.append(str_value(c["name"], "'name'", path, entry))
        real_value(c["threshold"], "'threshold'", path, entry)
        if "file" in c:
            str_value(c["file"], "'file'", path, entry)
    if len(set(names)) != len(names):
        raise InputError(f"criteria names repeat: {names}", path)
    return names


def _family(family, path: str) -> tuple[list[float], int]:
    family = known_keys(family, "'family'", path, ("cuts", "max_per_image"))
    cuts = list_value(family["cuts"], "'family.cuts'", path, min_len=1)
    for k, cut in enumerate(cuts):
        real_value(cut, f"'family.cuts[{k}]'", path)
    if any(b >= a for a, b in itertools.pairwise(cuts)):
        raise InputError("'family.cuts' must be strictly decreasing", path)
    limit = int_value(
        family["max_per_image"], "'family.max_per_image'", path, lo=1, hi=MAX_PER_IMAGE
    )
    return cuts, limit


def _rule(rule, certified: bool, cuts: list[float], max_per_image: int, path: str) -> None:
    """The certified level, and the words of its rule, which restate the family's (an edit
    of one without the other is refused)."""
    keys = ("verified_only", "min_detector_score", "max_per_image")
    rule = known_keys(rule, "'rule'", path, ("level",), keys)
    n = len(cuts)
    if certified:
        level = int_value(rule["level"], "'rule.level'", path, lo=0, hi=2 * n - 1)
        expected = {"verified_only": level < n, "min_detector_score": cuts[level % n]}
    else:
        level = int_value(rule["level"], "'rule.level'", path, lo=-1, hi=-1)
        expected = {"verified_only": True, "min_detector_score": None}
    expected["max_per_image"] = max_per_image
    for key in keys:
        if key in rule and not _same(rule[key], expected[key]):
            raise InputError(
                f"'rule.{key}' is {rule[key]!r:.40} where the family and level give "
                f"{expected[key]!r}",
                path,
            )


def _same(value, expected) -> bool:
    """``value == expected`` for JSON values of the same kind (``1`` is not ``true``, nor
    ``"0.5"`` 0.5)."""
    if expected is None or isinstance(expected, bool):
        return value is expected
    return is_real(value) and value == expected


def _calibration_settings(data: dict, num_cuts: int, path: str) -> None:
    """The optional fields that record how the file was calibrated, in calibrate's ranges."""
    if "certificate" in data:
        str_value(data["certificate"], "'certificate'", path)
    for key in ("target_precision", "delta"):
        if key in data:
            unit_open(data[key], f"'{key}'", path)
    if data.get("best_certifiable_precision") is not None:
        unit_open(data["best_certifiable_precision"], "'best_certifiable_precision'", path)
    if "bound" in data and data["bound"] not in BOUNDS:
        raise InputError(f"'bound' must be one of {list(BOUNDS)}, got {data['bound']!r:.40}", path)
    if "starts" in data:
        int_value(data["starts"], "'starts'", path, lo=1, hi=2 * num_cuts)
    if "seed" in data:
        int_value(data["seed"], "'seed'", path, lo=0, hi=2**32 - 1)
    if "calibration" in data:
        counts = ("images", "ground_truth", "accepted")
        cal = known_keys(
            data["calibration"], "'calibration'", path, (), (*counts, "precision", "recall")
        )
        for key in counts:
            if key in cal:
                int_value(cal[key], f"'calibration.{key}'", path, lo=0)
        for key in ("precision", "recall"):
            if key in cal:
                real_value(cal[key], f"'calibration.{key}'", path, lo=0.0, hi=1.0)
    if "config" in data:
        config = known_keys(data["config"], "'config'", path, (), ("gt", "dets", "iou", "max_dets"))
        for key in ("gt", "dets"):
            if key in config:
                str_value(config[key], f"'config.{key}'", path)
        if "iou" in config and real_value(config["iou"], "'config.iou'", path, lo=0.0, hi=1.0) == 0:
            raise InputError("'config.iou' must be in (0, 1], got 0", path)
        if "max_dets" in config:
            int_value(config["max_dets"], "'config.max_dets'", path, lo=1)


def _p_correct(model, names: list[str], path: str) -> None:
    known_keys(
        model,
        "'p_correct'",
        path,
        ("features", "mean", "std", "weights", "bias"),
        ("kind", "calibration_ece", "reliability"),
    )
    if model.get("kind", "logistic") != "logistic":
        raise InputError(f"'p_correct.kind' must be 'logistic', got {model['kind']!r:.40}", path)
    expected = ["detector_score", "verified"] + [f"max_{n}" for n in names]
    if model["features"] != expected:
        raise InputError(
            f"'p_correct.features' must be {expected} (from the criteria), got "
            f"{model['features']!r:.80}",
            path,
        )
    for key in ("mean", "std", "weights"):
        values = list_value(model[key], f"'p_correct.{key}'", path)
        if len(values) != len(expected):
            raise InputError(f"'p_correct.{key}' needs {len(expected)} values", path)
        for k, v in enumerate(values):
            real_value(v, f"'p_correct.{key}[{k}]'", path, lo=1e-12 if key == "std" else -1e12)
    real_value(model["bias"], "'p_correct.bias'", path, lo=-1e12, hi=1e12)
