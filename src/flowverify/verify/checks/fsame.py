"""FSame (beyond the paper): the verification head's mean probability that the template's sampled
points landed on the template's object (:func:`flowverify.verify.appearance.same_score`)."""

from __future__ import annotations

from flowverify.verify.appearance import same_score
from flowverify.verify.checks.spec import HEAD, VerificationCheck, ViewInputs


def score(inputs: ViewInputs) -> float:
    return same_score(inputs.matches)


CHECK = VerificationCheck(
    name="FSame",
    score=score,
    needs=frozenset({HEAD}),
    cost=5,
    grid=(0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9),
)
