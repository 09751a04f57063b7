"""FRival: is the detection more its own object than the enrolled object most like it?

Every other test asks whether the crop looks like the detection's object. A look-alike (a second
apple, the same cup in another colour, the next flavour of a product line) looks like it too,
and on ETH-80 no absolute score separates them well (FSame's AUROC 0.75). FRival asks the
relative question, the one a person asks: do the object's own templates explain the crop better
than those of its **rivals**, the enrolled objects that look most like it?

* Rivals are chosen at enrolment, from the templates alone (no labels, no detector): each
  viewpoint's descriptor is its stride-16 encoder features averaged over its mask, unit length;
  two objects' similarity is the largest cosine over pairs of their viewpoints; an object's
  rivals are the ``RIVALS`` others most similar to it (:func:`choose_rivals`).
* On a crop, the rivals' templates are matched too (one more network pass per rival, only
  when FRival is scored; ``VerifyConfig.rival_refine_top_k`` of each rival's viewpoints refined,
  by default as many as the object's), and ``R`` is the largest FSame over the rivals' viewpoints.
* FRival of a viewpoint = clip(0.5 + (FSame of the viewpoint - R) / 2, 0, 1): above 0.5 when
  the viewpoint explains the crop better than every rival viewpoint does. An object without a
  rival scores its FSame against R = 0.

**Negatives** (a distractor gallery): objects enrolled with ``"negative": true`` (``enroll
--negative``), the look-alikes the user says are "not this one", are candidates for the positive
objects' rivals and have none of their own; ``VerifyConfig.negative_rivals`` says whether they
compete with the positive objects for the ``RIVALS`` places (0) or each positive object gets
that many of its most similar negatives besides them.

It needs the verification head (FSame); with a single enrolled object it has no rival. The
verifier chooses the rivals (:meth:`flowverify.verify.verifier.Verifier.rivals`) and matches
their templates on the crop when a check needs them (``"rivals"``); the check itself is
:mod:`flowverify.verify.checks.frival`.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

RIVALS = 2  # rivals per object (the synthetic families have 3 members, ETH-80's categories 2)


def descriptors(templates: list) -> np.ndarray:
    """``[V x C]`` unit descriptors of an object's prepared viewpoints (:class:`FlowTemplate`)."""
    import torch
    from torch.nn import functional as F

    out = []
    for t in templates:
        f = t.net.features16[0]  # [C x h x w]
        m = t.net.side.m16[0, 0]  # the mask's share of each cell
        v = (f * m).sum((1, 2)) / m.sum().clamp_min(1e-6)
        out.append(F.normalize(v, dim=0))
    return torch.stack(out).numpy().astype(np.float64)


def choose_rivals(
    desc: dict[int, np.ndarray],
    k: int = RIVALS,
    of: Iterable[int] | None = None,
    among: Iterable[int] | None = None,
) -> dict[int, tuple[int, ...]]:
    """``{object: its k most similar other objects}`` (most similar first; ties by id) from
    :func:`descriptors` of every enrolled object: for the objects ``of`` (default: all), among
    the objects ``among`` (default: all)."""
    of = sorted(desc) if of is None else sorted(of)
    among = sorted(desc) if among is None else sorted(among)
    out = {}
    for a in of:
        sims = [(-float((desc[a] @ desc[b].T).max()), b) for b in among if b != a]
        out[a] = tuple(b for _, b in sorted(sims)[:k])
    return out


def rival_scores(own_same, rival_same) -> np.ndarray:
    """FRival of viewpoints whose FSame is ``own_same`` (an array) against the best rival's."""
    return np.clip(0.5 + (np.asarray(own_same, float) - rival_same) / 2, 0.0, 1.0)


def rival_score(own_same: float, rival_same: float) -> float:
    """FRival of a viewpoint whose FSame is ``own_same`` against the best rival's FSame."""
    return float(rival_scores(own_same, rival_same))
