"""Why a verifier wins or loses: pass rates per test, false positives by kind, the paper's claims."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowverify.evaluate.coco_eval import MatchFlags
from flowverify.evaluate.fp_kinds import count_kinds
from flowverify.formats.coco import Detections
from flowverify.formats.scores import ScoreTable


@dataclass(frozen=True)
class PassRate:
    """Share of true and of false positives that pass one test (None: there are none)."""

    threshold: float
    true_positives: float | None
    false_positives: float | None


@dataclass(frozen=True)
class FalsePositives:
    """False positives by kind among the confident detections, for the detector and each
    verifier (``counts[method][kind]``); ``confident_score`` is the cut (None: no detections)."""

    confident_score: float | None
    counts: dict[str, dict[str, int]]

    def to_json(self) -> dict:
        return {"confident_score": self.confident_score, **self.counts}


@dataclass(frozen=True)
class Claim:
    claim: str
    holds: bool
    numbers: list


def pass_rates(
    tables: dict[str, ScoreTable], thresholds: dict[str, float], flags: MatchFlags
) -> dict[str, PassRate]:
    """Per test: the share of true and false positives passing it (some viewpoint above its
    threshold). Where a verifier loses, this shows which test lets it down."""
    tp = flags.tp & flags.evaluated
    fp = flags.evaluated & ~flags.tp & ~flags.ignored
    rates = {}
    for name, value in thresholds.items():
        ok = (tables[name].values > value).any(axis=1)
        rates[name] = PassRate(
            value,
            float(ok[tp].mean()) if tp.any() else None,
            float(ok[fp].mean()) if fp.any() else None,
        )
    return rates


def false_positives(dets: Detections, kinds: list, passed: dict[str, np.ndarray]) -> FalsePositives:
    """False positives by kind among the detector's confident half (score >= its median) and
    how many of them each verifier lets through."""
    confident = dets.scores >= np.median(dets.scores) if len(dets) else np.zeros(0, bool)
    counts = {"Base detector": count_kinds(kinds, confident)}
    for label, ok in passed.items():
        counts[label] = count_kinds(kinds, confident & ok)
    return FalsePositives(float(np.median(dets.scores)) if len(dets) else None, counts)


def paper_claims(table1: dict, viewpoints: list) -> list[Claim]:
    """The paper's claims, checked on one family's Table 1 and viewpoint rows."""
    base, sift, flow = table1["Base detector"], table1["SIFTVerify"], table1["FlowVerify"]
    vp = viewpoints
    return [
        Claim(
            "FlowVerify max precision > SIFTVerify max precision > base max precision",
            bool(flow.max_precision > sift.max_precision > base.max_precision),
            [flow.max_precision, sift.max_precision, base.max_precision],
        ),
        Claim(
            "FlowVerify mAP >= base detector mAP",
            bool(flow.map >= base.map),
            [flow.map, base.map],
        ),
        Claim(
            "more viewpoints: higher mAP but slower",
            bool(
                len(vp) > 1
                and vp[-1].map >= vp[0].map
                and vp[-1].verify_seconds_per_detection > vp[0].verify_seconds_per_detection
            ),
            [(r.viewpoints, r.map, r.verify_seconds_per_detection) for r in vp],
        ),
    ]
