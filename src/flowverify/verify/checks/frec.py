"""FRecall (paper §4.1, test 5): IoU of the box spanned by the pixels mapped inside the crop with
the detector's box."""

from __future__ import annotations

from flowverify.verify.checks.spec import DENSE, VerificationCheck, ViewInputs
from flowverify.verify.flow_scores import flow_recall


def score(inputs: ViewInputs) -> float:
    return flow_recall(inputs.matches.crop_xy, inputs.crop.shape[0], inputs.box_in_crop)


CHECK = VerificationCheck(
    name="FRec",
    score=score,
    needs=frozenset({DENSE}),
    cost=2,
    threshold=0.3,
    paper=True,
    grid=(0.0, 0.1, 0.2, 0.3, 0.5),
)
