"""SimObj, the similar-object test (paper §4.1, test 1), as a check: its score is the detection's
SimObj over the other detections of its image (:mod:`flowverify.verify.simobj`), the same for
every viewpoint; it needs no matcher pass."""

from __future__ import annotations

from flowverify.formats.schema import real_value
from flowverify.verify.checks.spec import DETECTIONS, VerificationCheck, ViewInputs

# ``iou``: the overlap above which a higher-scored detection of another object counts
DEFAULT_CONF = {"iou": 0.5}


def validate(conf, path: str | None = None) -> None:
    real_value(conf["iou"], "SimObj 'iou'", path, lo=1e-9, hi=1.0)


def score(inputs: ViewInputs) -> float:
    return inputs.simobj


CHECK = VerificationCheck(
    name="SimObj",
    score=score,
    needs=frozenset({DETECTIONS}),
    cost=0,
    threshold=0.0,
    paper=True,
    grid=(0.0, 0.25, 0.5),
    default_conf=DEFAULT_CONF,
    validate=validate,
)
