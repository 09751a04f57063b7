"""FPrecision (paper §4.1, test 4): the share of template pixels mapped inside the detector's box."""

from __future__ import annotations

from flowverify.verify.checks.spec import DENSE, VerificationCheck, ViewInputs
from flowverify.verify.flow_scores import flow_precision


def score(inputs: ViewInputs) -> float:
    return flow_precision(inputs.matches.crop_xy, inputs.box_in_crop)


CHECK = VerificationCheck(
    name="FPrec",
    score=score,
    needs=frozenset({DENSE}),
    cost=1,
    threshold=0.9,
    paper=True,
    grid=(0.0, 0.2, 0.4, 0.6, 0.8),
)
