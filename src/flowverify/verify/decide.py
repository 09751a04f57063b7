"""The pass rule with early exit (verdict mode) or in full (score mode), over any list of tests.

A detection passes when one template viewpoint passes every test (score strictly above its
threshold). Each :class:`Check` scores a list of viewpoints at once and has a cost rank.

* *Score mode* (``all_scores=True``): every check scores every viewpoint. Best viewpoint: the
  first passing one by index, else the one whose worst margin (score - threshold) is largest.
* *Verdict mode*: ``batch`` checks (cheap, vectorised over viewpoints) run first in cost order,
  each over every viewpoint still alive, dropping the viewpoints it fails; then the viewpoints
  left are visited in ``order`` and the other checks run one viewpoint at a time in cost order,
  skipping a viewpoint at its first failing check and stopping at the first viewpoint that
  passes them all. Best viewpoint: that one, else the one that got furthest (ties: the lowest
  index). Scores never computed are NaN.

Both modes give the same ``passed`` as long as a check's score of a viewpoint does not depend
on which other viewpoints it is asked about together (the checks' contract).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Check:
    """One test: ``score(viewpoints [k] int) -> [k] float``; passes when above ``threshold``."""

    name: str
    threshold: float
    cost: int  # rank: cheaper checks run first
    score: Callable[[np.ndarray], np.ndarray]
    batch: bool = True  # verdict mode scores all alive viewpoints in one call


@dataclass
class Decision:
    """``scores {check: [V] float}`` (NaN: not computed), the verdict, the best viewpoint, and
    the names of the checks the best viewpoint fails (those computed)."""

    scores: dict[str, np.ndarray]
    passed: bool
    best: int
    failed: list[str]


def decide(
    checks: Sequence[Check],
    viewpoints: int,
    order: Sequence[int] | Callable[[], Sequence[int]] | None = None,
    all_scores: bool = False,
) -> Decision:
    """Apply the pass rule over ``viewpoints`` viewpoints (see the module docs); ``order`` (or a
    function giving it, called only if some viewpoint survives the batch checks) is the order
    in which verdict mode visits viewpoints (default: by index)."""
    names = [c.name for c in checks]
    if len(set(names)) != len(names):
        raise ValueError(f"check names must be unique, got {names}")
    ranked = sorted(checks, key=lambda c: (not c.batch, c.cost))
    scores = {c.name: np.full(viewpoints, np.nan) for c in checks}
    if viewpoints == 0:
        return Decision(scores, False, -1, [])
    if all_scores:
        every = np.arange(viewpoints)
        for c in ranked:
            scores[c.name][:] = c.score(every)
        margins = np.stack([scores[c.name] - c.threshold for c in checks] or [every * 0.0], 1)
        passing = (margins > 0).all(1)
        best = int(np.flatnonzero(passing)[0]) if passing.any() else int(np.argmax(margins.min(1)))
        return Decision(scores, bool(passing.any()), best, _failed(checks, scores, best))
    alive = np.arange(viewpoints)
    reached = np.zeros(viewpoints, int)  # checks passed so far, per viewpoint
    for c in (c for c in ranked if c.batch):
        if not len(alive):
            break
        s = np.asarray(c.score(alive), dtype=np.float64)
        scores[c.name][alive] = s
        alive = alive[s > c.threshold]
        reached[alive] += 1
    if len(alive) and order is not None:
        visit = np.asarray(order() if callable(order) else order, dtype=int)
        if sorted(visit.tolist()) != list(range(viewpoints)):
            raise ValueError(f"order must be a permutation of the {viewpoints} viewpoints")
        position = np.empty(viewpoints, int)
        position[visit] = np.arange(viewpoints)
        alive = alive[np.argsort(position[alive], kind="stable")]
    lazy = [c for c in ranked if not c.batch]
    for i in alive:
        for c in lazy:
            s = float(np.asarray(c.score(np.array([i])))[0])
            scores[c.name][i] = s
            if not s > c.threshold:
                break
            reached[i] += 1
        else:
            return Decision(scores, True, int(i), [])
    best = int(np.argmax(reached))  # the furthest; ties: the lowest index
    return Decision(scores, False, best, _failed(checks, scores, best))


def _failed(checks: Sequence[Check], scores: dict[str, np.ndarray], best: int) -> list[str]:
    return [c.name for c in checks if scores[c.name][best] <= c.threshold]


class StageTimes(dict):
    """Seconds spent per stage, summed over calls (``with times("network"): ...``)."""

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self[stage] = self.get(stage, 0.0) + time.perf_counter() - t0

    def count(self, stage: str, n: int = 1) -> None:
        key = f"#{stage}"
        self[key] = self.get(key, 0) + n
