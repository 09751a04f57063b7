"""FRival (beyond the paper): does the viewpoint explain the crop better than every viewpoint of
the object's rivals, the enrolled objects most like it (:mod:`flowverify.verify.rivals`)?

``R`` is the largest FSame over the rivals' viewpoints on the same crop (0 without rivals); FRival
of a viewpoint is :func:`flowverify.verify.rivals.rival_score` of its own FSame against ``R``.
Both sides are compared at the same level of the network: where the rivals' passes refine fewer
viewpoints than the object's (``rival_refine_top_k``), the matcher gives each refined viewpoint's
coarse level too (``Matches.coarse``) and every FSame here is read there.

Its upper bound (no rival explaining the crop at all, ``R = 0``) follows from the viewpoint's
FSame alone, where FRival reads FSame's own level (every rival pass refined as far as the
object's, the default): a decision may skip the rivals' passes where even that bound cannot lift
a box's probability (:mod:`flowverify.verify.decisions.absolute`)."""

from __future__ import annotations

from flowverify.verify.appearance import same_score
from flowverify.verify.checks.spec import HEAD, RIVALS, VerificationCheck, ViewInputs
from flowverify.verify.rivals import rival_score, rival_scores


def level_same(matches) -> float:
    """FSame of a viewpoint at the level FRival compares: its coarse level where it has one."""
    return same_score(matches if matches.coarse is None else matches.coarse)


def best_rival(inputs: ViewInputs) -> float:
    """``R``: the best FSame of the rivals' viewpoints on the crop, at least 0."""
    return max([0.0, *(level_same(m) for rival in inputs.rivals() for m in rival)])


def score(inputs: ViewInputs) -> float:
    return rival_score(level_same(inputs.matches), best_rival(inputs))


def many(inputs: list[ViewInputs]) -> list[float]:
    r = best_rival(inputs[0])  # (one crop: the same rivals for every viewpoint)
    return [rival_score(level_same(x.matches), r) for x in inputs]


def upper(scores):
    """The most FRival can be on each viewpoint: its score against no rival (``R = 0``)."""
    return rival_scores(scores["FSame"], 0.0)


CHECK = VerificationCheck(
    name="FRival",
    score=score,
    needs=frozenset({HEAD, RIVALS}),
    cost=9,
    grid=(0.45, 0.5, 0.55, 0.6),
    many=many,
    upper=upper,
    upper_reads=("FSame",),
)
