"""FRival (beyond the paper): does the viewpoint explain the crop better than every viewpoint of
the object's rivals, the enrolled objects most like it (:mod:`flowverify.verify.rivals`)?

``R`` is the largest FSame over the rivals' viewpoints on the same crop (0 without rivals); FRival
of a viewpoint is :func:`flowverify.verify.rivals.rival_score` of its own FSame against ``R``."""

from __future__ import annotations

from flowverify.verify.appearance import same_score
from flowverify.verify.checks.spec import DENSE, HEAD, RIVALS, VerificationCheck, ViewInputs
from flowverify.verify.rivals import rival_score


def best_rival(inputs: ViewInputs) -> float:
    """``R``: the best FSame of the rivals' viewpoints on the crop, at least 0."""
    return max([0.0, *(same_score(m) for rival in inputs.rivals() for m in rival)])


def score(inputs: ViewInputs) -> float:
    return rival_score(same_score(inputs.matches), best_rival(inputs))


def many(inputs: list[ViewInputs]) -> list[float]:
    r = best_rival(inputs[0])  # (one crop: the same rivals for every viewpoint)
    return [rival_score(same_score(x.matches), r) for x in inputs]


CHECK = VerificationCheck(
    name="FRival",
    score=score,
    needs=frozenset({DENSE, HEAD, RIVALS}),
    cost=9,
    grid=(0.45, 0.5, 0.55, 0.6),
    many=many,
)
