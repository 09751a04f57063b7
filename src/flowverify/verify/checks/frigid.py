"""FRigidity (paper §4.1, test 3): the share of correspondences a fundamental matrix explains
(RANSAC, :mod:`flowverify.verify.rigidity`). Its ``prepare`` hook chooses, at enrolment, the
stratified template points the guided RANSAC uses."""

from __future__ import annotations

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.schema import real_value
from flowverify.geometry import stratified_subset
from flowverify.verify.checks.spec import DENSE, VerificationCheck, ViewInputs
from flowverify.verify.rigidity import (
    GUIDED_ITERATIONS,
    GUIDED_POINTS,
    GUIDED_POOL,
    MAX_POINTS,
    METHODS,
    PAPER_ITERATIONS,
    SAMPLES,
    guided_ransac_batch,
    paper_failure_reason,
    paper_ransac_batch,
    rigidity,
)

DEFAULT_CONF = {
    "method": "plain",  # the robust estimator (rigidity.METHODS): the paper's plain 8-point RANSAC
    # "paper" (600 random points, 200 uniform 8-point draws) or "guided" (256 stratified points,
    # 32 confidence-guided draws, batched over viewpoints)
    "sample": "paper",
    "threshold_px": 2.0,  # the inlier distance, at 256-px crop resolution
}


def validate(conf, path: str | None = None) -> None:
    """``method`` in :data:`METHODS`, ``sample`` in :data:`SAMPLES`, ``threshold_px`` in
    (0, 256] crop pixels."""
    for key, allowed in (("method", METHODS), ("sample", SAMPLES)):
        if not isinstance(conf[key], str) or conf[key] not in allowed:
            raise InputError(f"unknown FRigid {key} {conf[key]!r:.40}: use {allowed}", path)
    real_value(conf["threshold_px"], "FRigid 'threshold_px'", path, lo=1e-6, hi=256)


def prepare(template: np.ndarray, view) -> np.ndarray:
    """``[N] bool`` over the matcher's template points: the guided RANSAC's stratified points."""
    subset = np.zeros(len(view.template_xy), bool)
    subset[stratified_subset(view.template_xy, GUIDED_POINTS)] = True
    return subset


def score(inputs: ViewInputs) -> tuple[float, str]:
    return many([inputs])[0]


def many(inputs: list[ViewInputs]) -> list[tuple[float, str]]:
    """FRigid of several viewpoints of one crop: its ``sample`` "paper" (the paper's RANSAC, one
    viewpoint at a time) or "guided" (:func:`guided_ransac_batch` over all of them with
    ``plain``). A viewpoint's score does not depend on the others in the call."""
    conf, crop, seed = inputs[0].conf, inputs[0].crop, inputs[0].seed
    method, sample = conf["method"], conf["sample"]
    matches = [x.matches for x in inputs]
    threshold = conf["threshold_px"] * crop.shape[0] / 256  # set at 256-px crops
    if sample == "guided" and method == "plain":
        # every viewpoint padded to GUIDED_POINTS, so its arithmetic is the same whichever
        # viewpoints share the pass (verdict and score mode agree exactly)
        k, size = len(matches), GUIDED_POINTS
        a, b = np.zeros((k, size, 2)), np.zeros((k, size, 2))
        weight, valid = np.zeros((k, size)), np.zeros((k, size), bool)
        for j, (x, m) in enumerate(zip(inputs, matches, strict=True)):
            chosen = x.prepared  # chosen at enrolment
            sub = (
                np.flatnonzero(chosen)
                if chosen is not None
                else stratified_subset(m.template_xy, size)
            )
            a[j, : len(sub)], b[j, : len(sub)] = m.template_xy[sub], m.crop_xy[sub]
            if m.confidence is not None:
                weight[j, : len(sub)] = m.confidence[sub]
            valid[j, : len(sub)] = True
        pool = GUIDED_POOL if all(m.confidence is not None for m in matches) else 1.0
        score, _, ok = guided_ransac_batch(
            a, b, valid, weight, threshold, GUIDED_ITERATIONS, seed, pool
        )
        return [
            (float(s), "" if o else "degenerate correspondences")
            for s, o in zip(score, ok, strict=True)
        ]
    if method == "plain":  # the paper's sample: all viewpoints in one call
        pairs = [(m.template_xy, m.crop_xy) for m in matches]
        score, ok, _ = paper_ransac_batch(pairs, threshold, PAPER_ITERATIONS, seed)
        return [
            (float(s), "" if o else paper_failure_reason(a, b, seed, MAX_POINTS))
            for s, o, (a, b) in zip(score, ok, pairs, strict=True)
        ]
    out = []
    for m in matches:
        guided = sample == "guided"
        rig = rigidity(
            m.template_xy,
            m.crop_xy,
            method,
            threshold,
            GUIDED_ITERATIONS if guided else PAPER_ITERATIONS,
            seed,
            GUIDED_POINTS if guided else MAX_POINTS,
            sample,
            m.confidence,
        )
        out.append((rig.score, rig.reason))
    return out


CHECK = VerificationCheck(
    name="FRigid",
    score=score,
    needs=frozenset({DENSE}),
    cost=10,
    threshold=0.9,
    paper=True,
    grid=(0.0, 0.2, 0.4, 0.5, 0.6, 0.7),
    batch=False,
    many=many,
    prepare=prepare,
    default_conf=DEFAULT_CONF,
    validate=validate,
)
