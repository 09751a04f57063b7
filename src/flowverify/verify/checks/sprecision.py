"""SPrecision (SIFTVerify, paper Appendix D): the share of matched crop keypoints inside the
detector's box (the same share as FPrec)."""

from __future__ import annotations

from flowverify.verify.checks.fprec import score
from flowverify.verify.checks.spec import SPARSE, VerificationCheck

CHECK = VerificationCheck(
    name="SPrecision",
    score=score,
    needs=frozenset({SPARSE}),
    cost=2,
    threshold=0.9,
    paper=True,
    grid=tuple(round(0.1 * i, 1) for i in range(11)),
)
