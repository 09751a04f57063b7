"""FRigidity (paper §4.1, test 3): the share of correspondences a fundamental matrix explains
(RANSAC, :mod:`flowverify.verify.rigidity`). Its ``prepare`` hook chooses, at enrolment, the
stratified template points the guided RANSAC uses."""

from __future__ import annotations

import numpy as np

from flowverify.geometry import stratified_subset
from flowverify.verify.checks.spec import DENSE, VerificationCheck, ViewInputs
from flowverify.verify.rigidity import (
    GUIDED_ITERATIONS,
    GUIDED_POINTS,
    GUIDED_POOL,
    MAX_POINTS,
    PAPER_ITERATIONS,
    guided_ransac_batch,
    paper_failure_reason,
    paper_ransac_batch,
    rigidity,
)


def prepare(template: np.ndarray, view) -> np.ndarray:
    """``[N] bool`` over the matcher's template points: the guided RANSAC's stratified points."""
    subset = np.zeros(len(view.template_xy), bool)
    subset[stratified_subset(view.template_xy, GUIDED_POINTS)] = True
    return subset


def score(inputs: ViewInputs) -> tuple[float, str]:
    return many([inputs])[0]


def many(inputs: list[ViewInputs]) -> list[tuple[float, str]]:
    """FRigid of several viewpoints of one crop: ``config.rigidity_sample`` "paper" (the paper's
    RANSAC, one viewpoint at a time) or "guided" (:func:`guided_ransac_batch` over all of them
    with ``plain``). A viewpoint's score does not depend on the others in the call."""
    config, crop = inputs[0].config, inputs[0].crop
    matches = [x.matches for x in inputs]
    threshold = config.rigidity_threshold_px * crop.shape[0] / 256  # set at 256-px crops
    if config.rigidity_sample == "guided" and config.rigidity_method == "plain":
        # every viewpoint padded to GUIDED_POINTS, so its arithmetic is the same whichever
        # viewpoints share the pass (verdict and score mode agree exactly)
        k, size = len(matches), GUIDED_POINTS
        a, b = np.zeros((k, size, 2)), np.zeros((k, size, 2))
        conf, valid = np.zeros((k, size)), np.zeros((k, size), bool)
        for j, (x, m) in enumerate(zip(inputs, matches, strict=True)):
            chosen = x.prepared  # chosen at enrolment
            sub = (
                np.flatnonzero(chosen)
                if chosen is not None
                else stratified_subset(m.template_xy, size)
            )
            a[j, : len(sub)], b[j, : len(sub)] = m.template_xy[sub], m.crop_xy[sub]
            if m.confidence is not None:
                conf[j, : len(sub)] = m.confidence[sub]
            valid[j, : len(sub)] = True
        pool = GUIDED_POOL if all(m.confidence is not None for m in matches) else 1.0
        score, _, ok = guided_ransac_batch(
            a, b, valid, conf, threshold, GUIDED_ITERATIONS, config.seed, pool
        )
        return [
            (float(s), "" if o else "degenerate correspondences")
            for s, o in zip(score, ok, strict=True)
        ]
    if config.rigidity_method == "plain":  # the paper's sample: all viewpoints in one call
        pairs = [(m.template_xy, m.crop_xy) for m in matches]
        score, ok, _ = paper_ransac_batch(pairs, threshold, PAPER_ITERATIONS, config.seed)
        return [
            (float(s), "" if o else paper_failure_reason(a, b, config.seed, MAX_POINTS))
            for s, o, (a, b) in zip(score, ok, pairs, strict=True)
        ]
    out = []
    for m in matches:
        guided = config.rigidity_sample == "guided"
        rig = rigidity(
            m.template_xy,
            m.crop_xy,
            config.rigidity_method,
            threshold,
            GUIDED_ITERATIONS if guided else PAPER_ITERATIONS,
            config.seed,
            GUIDED_POINTS if guided else MAX_POINTS,
            config.rigidity_sample,
            m.confidence,
        )
        out.append((rig.score, rig.reason))
    return out


CHECK = VerificationCheck(
    name="FRigid",
    score=score,
    needs=frozenset({DENSE}),
    cost=10,
    summary="a fundamental matrix explains the correspondences (RANSAC inlier share)",
    threshold=0.9,
    paper=True,
    grid=(0.0, 0.2, 0.4, 0.5, 0.6, 0.7),
    batch=False,
    many=many,
    prepare=prepare,
)
