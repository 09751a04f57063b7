"""FColor (paper §4.1, test 2): (NCC + 1) / 2 of the template's colours against the crop's at the
mapped positions (:func:`flowverify.verify.flow_scores.flow_color`). Its ``prepare`` hook reads
the template's pixels at the matcher's template points once, at enrolment."""

from __future__ import annotations

import numpy as np

from flowverify.io import as_rgb
from flowverify.verify.checks.spec import DENSE, VerificationCheck, ViewInputs
from flowverify.verify.flow_scores import flow_color


def prepare(template: np.ndarray, view) -> np.ndarray:
    """``[N x 3] uint8``: the template's pixels at ``view.template_xy`` (pixel centres: the
    values bilinear sampling gives)."""
    rgb, _ = as_rgb(template, "template")
    cols, rows = (view.template_xy - 0.5).astype(int).T
    return rgb[rows, cols]


def score(inputs: ViewInputs) -> float:
    m = inputs.matches
    return flow_color(inputs.template, inputs.crop, m.template_xy, m.crop_xy, inputs.prepared)


CHECK = VerificationCheck(
    name="FColor",
    score=score,
    needs=frozenset({DENSE}),
    cost=3,
    threshold=0.5,
    paper=True,
    grid=(0.0, 0.2, 0.4, 0.6, 0.8),
    prepare=prepare,
)
