"""SimObj, the similar-object test (paper §4.1, test 1), as a check: its score is the detection's
SimObj over the other detections of its image (:mod:`flowverify.verify.simobj`), the same for
every viewpoint; it needs no matcher pass."""

from __future__ import annotations

from flowverify.verify.checks.spec import DETECTIONS, VerificationCheck, ViewInputs


def score(inputs: ViewInputs) -> float:
    return inputs.simobj


CHECK = VerificationCheck(
    name="SimObj",
    score=score,
    needs=frozenset({DETECTIONS}),
    cost=0,
    summary="no higher-scored detection of another object overlaps the box",
    threshold=0.0,
    paper=True,
    grid=(0.0, 0.25, 0.5),
)
