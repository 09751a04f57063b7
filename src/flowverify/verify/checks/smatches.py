"""SMatches (SIFTVerify, paper Appendix D): min(#matches / 300, 1), enough ratio-test (or mutual)
matches."""

from __future__ import annotations

from flowverify.verify.checks.spec import SPARSE, VerificationCheck, ViewInputs

MATCH_NORMALISER = 300


def score(inputs: ViewInputs) -> float:
    return min(len(inputs.matches.crop_xy) / MATCH_NORMALISER, 1.0)


CHECK = VerificationCheck(
    name="SMatches",
    score=score,
    needs=frozenset({SPARSE}),
    cost=1,
    threshold=0.1,
    paper=True,
    grid=tuple(round(0.05 * i, 2) for i in range(11)),
)
