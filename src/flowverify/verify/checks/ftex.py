"""FTex (beyond the paper): local NCC of the gray template against the crop warped by the flow
(:func:`flowverify.verify.appearance.texture_score`)."""

from __future__ import annotations

from flowverify.verify.appearance import gray, texture_score
from flowverify.verify.checks.spec import DENSE, VerificationCheck, ViewInputs


def score(inputs: ViewInputs) -> float:
    m = inputs.matches
    return texture_score(inputs.template, inputs.crop, m.template_xy, m.crop_xy)


def many(inputs: list[ViewInputs]) -> list[float]:
    """FTex of several viewpoints of one crop (the crop's gray levels computed once)."""
    crop_gray = gray(inputs[0].crop)
    return [
        texture_score(x.template, x.crop, x.matches.template_xy, x.matches.crop_xy, crop_gray)
        for x in inputs
    ]


CHECK = VerificationCheck(
    name="FTex",
    score=score,
    needs=frozenset({DENSE}),
    cost=8,
    grid=(0.55, 0.6, 0.65, 0.7, 0.75, 0.8),
    batch=False,
    many=many,
)
