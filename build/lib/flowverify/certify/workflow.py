"""Calibration data from files, the thresholds file, and applying it to new detections.

The thresholds file (written by ``flowverify calibrate``) holds everything ``apply`` needs: the
pass-rule criteria (by score-file name), the evaluated classes, the rule family and the
certified level, the p_correct model, and the certificate in words; its schema, and its reader,
are in :mod:`flowverify.certify.thresholds_file`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowverify.certify.confidence import ConfidenceModel, features, fit_logistic, reliability
from flowverify.certify.ltt import Certificate, LevelCounts, calibrate, level_counts
from flowverify.certify.rule import AcceptanceFamily, apply_rule
from flowverify.errors import InputError
from flowverify.evaluate.coco_eval import CocoEvaluator, EvalConfig
from flowverify.formats.coco import Detections, GroundTruth
from flowverify.formats.scores import ScoreTable
from flowverify.rule import Criterion, passes, rerank_scores


@dataclass
class CalibrationData:
    """Per-detection inputs of calibration: verification outcome, class filter and correctness."""

    dets: Detections
    criteria: list[Criterion]
    cat_ids: list[int]
    passed: np.ndarray
    eligible: np.ndarray
    tp: np.ndarray
    ignored: np.ndarray
    image_ids: list
    gt_per_image: dict

    def counts(self, family: AcceptanceFamily, images: list | None = None) -> LevelCounts:
        """Level counts over ``images`` (default: every ground-truth image)."""
        images = self.image_ids if images is None else images
        keep = set(images)
        rows = np.asarray([img in keep for img in self.dets.image_ids], dtype=bool)
        idx = np.flatnonzero(rows)
        return level_counts(
            family,
            list(images),
            [self.dets.image_ids[i] for i in idx],
            self.dets.scores[idx],
            self.passed[idx],
            self.eligible[idx],
            self.tp[idx],
            self.ignored[idx],
            self.gt_per_image,
        )

    def confidence_inputs(
        self, rows: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Features and labels of the evaluated, non-crowd detections (optionally of ``rows`` only)."""
        x = features(self.dets.scores, self.passed, [c.table.values for c in self.criteria])
        names = ["detector_score", "verified"] + [f"max_{c.name}" for c in self.criteria]
        m = self.eligible & ~self.ignored
        if rows is not None:
            m &= rows
        return x[m], self.tp[m].astype(float), names


def prepare(
    gt: GroundTruth, dets: Detections, criteria: list[Criterion], config: EvalConfig = EvalConfig()
) -> CalibrationData:
    """Match the detections in re-ranked order (the order in which rules accept them)."""
    evaluator = CocoEvaluator(gt, dets, config)
    passed = passes(criteria, len(dets))
    flags = evaluator.match(rerank_scores(dets.scores, passed))
    eligible = np.isin(dets.category_ids, evaluator.cat_ids)
    return CalibrationData(
        dets,
        criteria,
        list(evaluator.cat_ids),
        passed,
        eligible,
        flags.tp,
        flags.ignored,
        list(gt.image_ids),
        evaluator.gt_per_image(),
    )


def _rule_words(criteria: list[Criterion]) -> str:
    if not criteria:
        return ""
    tests = " and ".join(f"{c.name} > {c.threshold:g}" for c in criteria)
    return f" (verification: some viewpoint with {tests})"


def calibrate_files(
    data: CalibrationData,
    family: AcceptanceFamily,
    target: float,
    delta: float,
    bound: str = "wsr",
    starts: int = 8,
    seed: int = 0,
) -> tuple[Certificate, dict]:
    """Certify a rule on ``data`` and build the thresholds file's content."""
    cert = calibrate(
        data.counts(family), family, target, delta, bound, starts, seed, _rule_words(data.criteria)
    )
    x, y, names = data.confidence_inputs()
    model = fit_logistic(x, y, names)
    rel = reliability(model.predict(x), y)
    out = {
        "certified": cert.certified,
        "certificate": cert.text,
        "target_precision": target,
        "delta": delta,
        "bound": bound,
        "starts": starts,
        "seed": seed,
        "rule": dict(cert.rule, level=cert.level),
        "criteria": [
            {"name": c.name, "file": c.table.path, "threshold": c.threshold} for c in data.criteria
        ],
        "cat_ids": data.cat_ids,
        "family": {"cuts": list(family.cuts), "max_per_image": family.max_per_image},
        "calibration": cert.calibration,
        "best_certifiable_precision": cert.best_certifiable,
        "p_correct": dict(model.to_json(), calibration_ece=rel["ece"], reliability=rel["bins"]),
    }
    return cert, out


def apply_thresholds(
    thresholds: dict, dets: Detections, tables: dict[str, ScoreTable], path: str = ""
) -> list[dict]:
    """Results with ``accepted``, ``verified``, ``p_correct`` and ``detector_score`` per detection.

    Accepted detections rank first, then the re-ranked order (verified, then detector score).
    """
    try:
        names = [c["name"] for c in thresholds["criteria"]]
        crit = [Criterion(tables[c["name"]], float(c["threshold"])) for c in thresholds["criteria"]]
        family = AcceptanceFamily(
            tuple(thresholds["family"]["cuts"]), int(thresholds["family"]["max_per_image"])
        )
        level = int(thresholds["rule"]["level"]) if thresholds["certified"] else -1
        model = ConfidenceModel.from_json(thresholds["p_correct"])
        cat_ids = [int(c) for c in thresholds["cat_ids"]]
    except KeyError as exc:
        missing = sorted(set(names) - set(tables)) if "names" in locals() else []
        what = (
            f"score files for {missing} (give --score with these file names)"
            if missing
            else f"field {exc}"
        )
        raise InputError(f"thresholds file lacks {what}", path) from None
    passed = passes(crit, len(dets))
    eligible = np.isin(dets.category_ids, cat_ids)
    accepted = apply_rule(family, level, dets.image_ids, dets.scores, passed, eligible)
    x = features(dets.scores, passed, [c.table.values for c in crit])
    p_correct = model.predict(x)
    score = rerank_scores(rerank_scores(dets.scores, passed), accepted)
    original = [rec.get("detector_score", rec["score"]) for rec in dets.records]
    return dets.to_records(
        score=score,
        accepted=accepted.tolist(),
        verified=passed.tolist(),
        p_correct=p_correct.tolist(),
        detector_score=original,
    )
