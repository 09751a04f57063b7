"""One detection under verification: :class:`VerificationContext` (its crop, its matches computed
on first need, the rivals' matches, the typed inputs of each check) and the scoring loop
(:meth:`VerificationContext.score`), which knows no check by name: it reads what each check
declares (:class:`flowverify.verify.checks.VerificationCheck`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from flowverify.match.matches import Matches
from flowverify.verify.checks import VerificationCheck, ViewInputs
from flowverify.verify.checks.spec import MATCHES, RIVALS
from flowverify.verify.crop import square_crop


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


@dataclass(frozen=True)
class EnrolledView:
    """One template viewpoint as enrolled: its image (RGB ``uint8``), the matcher's preparation
    (``matcher``) and what each check's ``prepare`` hook kept of it (``checks {name: data}``)."""

    image: np.ndarray
    matcher: Any
    checks: dict[str, Any]


class VerificationContext:
    """One detection's crop against one object's enrolled viewpoints.

    ``backend``: the matcher; ``views``: the object's :class:`EnrolledView` list; ``rival_views``:
    a function giving the views of each of the object's rivals (called only when a check needs
    rivals); ``config``: the verify settings; ``simobj`` / ``detector_score``: the detection's;
    ``head_points``: every check scored reads only the head's points (``"head"`` without
    ``"dense"``), so the matcher maps only those (``head_only``).
    Building it crops the image (:class:`flowverify.verify.crop.CropError` for a box that cannot
    be cropped). The matcher runs once, when the first check that needs matches is scored, and
    the rivals' passes once, when the first check that needs rivals is.
    """

    def __init__(
        self,
        image: np.ndarray,
        box_xywh,
        backend,
        views: list[EnrolledView],
        rival_views: Callable[[], list[list[EnrolledView]]],
        config,
        times: StageTimes,
        simobj: float = float("nan"),
        detector_score: float = float("nan"),
        head_points: bool = False,
    ):
        with times("crop"):
            self.crop, frame = square_crop(image, box_xywh)
        self.box = frame.box_in_crop
        self.backend, self.views, self.config, self.times = backend, views, config, times
        self._rival_views = rival_views
        self.simobj, self.detector_score = simobj, detector_score
        self.head_points = head_points
        self.notes: list[str] = []  # why viewpoints failed, for the reasons
        self._matches: list[Matches] | None = None
        self._rivals: list[list[Matches]] | None = None

    @property
    def matched(self) -> list[Matches | None] | None:
        """The viewpoints' matches if the matcher ran, else None."""
        return self._matches

    def matches(self) -> list[Matches | None]:
        """One :class:`Matches` per viewpoint; with ``config.viewpoint_top_k`` and a matcher
        that ranks viewpoints before matching (``most_like``), only those k are matched and
        the others are None (every check that needs matches scores them NaN: not matched)."""
        if self._matches is None:
            with self.times("network"):
                prepared = [v.matcher for v in self.views]
                chosen = list(range(len(prepared)))
                k, rank = self.config.viewpoint_top_k, getattr(self.backend, "most_like", None)
                if k is not None and k < len(prepared) and rank is not None:
                    chosen = rank(prepared, self.crop, k)
                found = self.backend.match(
                    [prepared[i] for i in chosen], self.crop, head_only=self.head_points
                )
                self._matches = [None] * len(prepared)
                for i, m in zip(chosen, found, strict=True):
                    self._matches[i] = m
        return self._matches

    def rivals(self) -> list[list[Matches]]:
        """The rivals' matches on this crop, one list per rival (only the points the verification
        head reads: what a check of the crop against a rival compares)."""
        if self._rivals is None:
            self._rivals = []
            for views in self._rival_views():
                with self.times("network"):
                    found = self.backend.match(
                        [v.matcher for v in views], self.crop, head_only=True, rival=True
                    )
                self._rivals.append(found)
        return self._rivals

    def inputs(self, check: VerificationCheck, i: int) -> ViewInputs:
        """What ``check`` reads of viewpoint ``i``: only what it needs is computed."""
        view = self.views[i]
        return ViewInputs(
            template=view.image,
            crop=self.crop,
            box_in_crop=self.box,
            conf=self.config.check_settings(check.name),
            seed=self.config.seed,
            matches=self.matches()[i] if check.needs & MATCHES else None,
            prepared=view.checks.get(check.name),
            rivals=self.rivals if RIVALS in check.needs else None,
            simobj=self.simobj,
            detector_score=self.detector_score,
        )

    def score(self, check: VerificationCheck, idx: np.ndarray) -> np.ndarray:
        """``check``'s scores of viewpoints ``idx`` (``[k]`` float). A viewpoint whose check
        raises a geometry error scores 0 with a note (a batch is never lost: on an error the
        viewpoints are scored one at a time); one that was not matched (:meth:`matches`) scores
        NaN in a check that needs matches."""
        if check.needs & MATCHES:
            matched = np.array([self.matches()[int(i)] is not None for i in idx], bool)
            if not matched.all():
                out = np.full(len(idx), np.nan)
                if matched.any():
                    out[matched] = self.score(check, np.asarray(idx)[matched])
                return out
        if RIVALS in check.needs:
            self.rivals()  # (their passes count as the network's time, not the check's)
        inputs = [self.inputs(check, int(i)) for i in idx]
        with self.times(check.name):
            self.times.count(check.name, len(idx))
            try:
                if check.many is not None and len(idx) > 1:
                    results = check.many(inputs)
                else:
                    results = [check.score(x) for x in inputs]
            except (cv2.error, ValueError, np.linalg.LinAlgError) as exc:
                if len(idx) > 1:
                    return np.concatenate([self.score(check, np.array([i])) for i in idx])
                self.notes.append(f"viewpoint {idx[0]}: {check.name} failed ({type(exc).__name__})")
                return np.zeros(1)
        out = np.zeros(len(idx))
        for j, (i, result) in enumerate(zip(idx, results, strict=True)):
            value, reason = result if isinstance(result, tuple) else (result, "")
            out[j] = value
            if reason:
                self.notes.append(f"viewpoint {i}: {reason}")
        return out

    def order(self) -> list[int]:
        """Verdict mode's visiting order: the most confident viewpoints first."""
        conf = [
            float(x.confidence.mean())
            if x is not None and x.confidence is not None and len(x)
            else (0.0 if x is not None else -1.0)
            for x in self.matches()
        ]
        return sorted(range(len(self.views)), key=lambda i: -conf[i])
