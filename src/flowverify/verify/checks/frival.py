"""FRival (beyond the paper): does the viewpoint explain the crop better than every viewpoint of
the object's rivals, the enrolled objects most like it (:mod:`flowverify.verify.rivals`)?

``R`` is the largest FSame over the rivals' viewpoints on the same crop (0 without rivals); FRival
of a viewpoint is :func:`flowverify.verify.rivals.rival_score` of its own FSame against ``R``.
Both sides are compared at the same level of the network: where the rivals' passes refine fewer
viewpoints than the object's (``rival_refine_top_k``), the matcher gives each refined viewpoint's
coarse level too (``Matches.coarse``) and every FSame here is read there."""

from __future__ import annotations

from flowverify.verify.appearance import same_score
from flowverify.verify.checks.spec import HEAD, RIVALS, VerificationCheck, ViewInputs
from flowverify.verify.rivals import rival_score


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


CHECK = VerificationCheck(
    name="FRival",
    score=score,
    needs=frozenset({HEAD, RIVALS}),
    cost=9,
    grid=(0.45, 0.5, 0.55, 0.6),
    many=many,
)
