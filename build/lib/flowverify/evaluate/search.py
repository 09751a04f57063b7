"""Threshold grid search (``tune``) and ablation (``ablate``) over precomputed score files.

Producing scores and scoring them are separate: the verification scores are computed once and
written as score files; here every setting re-ranks the same detections and re-evaluates them
with one prepared :class:`CocoEvaluator`. Settings are spread over processes (fork), each of
which inherits the prepared evaluator.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from flowverify.errors import InputError
from flowverify.evaluate.coco_eval import CocoEvaluator, EvalResult
from flowverify.formats.scores import ScoreTable
from flowverify.formats.tables import csv_text
from flowverify.progress import bar
from flowverify.rule import (
    Criterion,
    common_viewpoints,
    one_per_image,
    passes,
    rerank_scores,
)

DEFAULT_GRID = tuple(round(0.1 * i, 1) for i in range(11))


@dataclass(frozen=True)
class Accepted:
    """What a user sees of a pass rule before any re-ranking, among the verified detections
    (the detector's top k): how many pass, the share of them that are right (matched to a
    ground-truth box under the detector's ranking), and the share of the right ones that pass."""

    accepted: int
    precision: float | None
    recall: float | None


def rule_passes(
    evaluator: CocoEvaluator, criteria: list[Criterion], unique: bool = False
) -> np.ndarray:
    """``[N] bool`` of the pass rule ``criteria`` (none: every detection passes) on the
    evaluator's detections; ``unique``: one instance per image (:func:`one_per_image`)."""
    dets = evaluator.dets
    ok = passes(criteria, len(dets))
    return one_per_image(ok, dets.image_ids, dets.category_ids, dets.scores) if unique else ok


def accepted(
    evaluator: CocoEvaluator, criteria: list[Criterion] | np.ndarray, unique: bool = False
) -> Accepted:
    """:class:`Accepted` of the pass rule ``criteria`` (``unique``: see :func:`rule_passes`),
    or of the verdicts ``[N] bool`` themselves."""
    flags = evaluator.match()
    right = flags.tp & flags.evaluated
    if isinstance(criteria, np.ndarray):
        ok = criteria.astype(bool)
    else:
        ok = rule_passes(evaluator, criteria, unique)
    n, hits, total = int(ok.sum()), int((ok & right).sum()), int(right.sum())
    return Accepted(n, hits / n if n else None, hits / total if total else None)


@dataclass(frozen=True)
class Objective:
    """What ``tune`` maximises: ``map``, ``max_precision``, ``precision@R`` (precision at recall
    R) or ``accepted@P``: the share of the right detections that pass the rule, subject to at
    least P of the passing ones being right (what "verified means correct" asks of a default;
    a rule below P scores its precision minus 1, so every rule that reaches P ranks above it)."""

    kind: str
    recall: float | None = None
    precision: float | None = None

    @classmethod
    def parse(cls, text: str) -> Objective:
        if text in ("map", "max_precision"):
            return cls(text)
        for prefix, kind, key in (
            ("precision@", "precision_at_recall", "recall"),
            ("accepted@", "accepted", "precision"),
        ):
            if text.startswith(prefix):
                try:
                    value = float(text.split("@", 1)[1])
                except ValueError:
                    value = -1.0
                if 0.0 <= value <= 1.0:
                    return cls(kind, **{key: value})
        raise InputError(
            f"unknown objective {text!r}: use map, max_precision, precision@R or accepted@P "
            "with R, P in [0, 1]"
        )

    @property
    def label(self) -> str:
        if self.kind == "precision_at_recall":
            return f"precision@{self.recall:g}"
        if self.kind == "accepted":
            return f"accepted@{self.precision:g}"
        return self.kind

    def value(
        self,
        result: EvalResult,
        evaluator: CocoEvaluator | None = None,
        criteria: list[Criterion] | None = None,
        unique: bool = False,
    ) -> float:
        """The objective of one pass rule: ``result`` its re-ranked evaluation; ``accepted@P``
        also needs the ``evaluator`` and the rule's ``criteria`` (and ``unique``, as the rule)."""
        if self.kind == "map":
            return result.map
        if self.kind == "max_precision":
            return result.max_precision
        if self.kind == "precision_at_recall":
            return result.precision_at_recall(self.recall)
        if evaluator is None or criteria is None:
            raise ValueError("the accepted@P objective needs the evaluator and the criteria")
        a = accepted(evaluator, criteria, unique)
        if a.precision is None or a.recall is None:
            return -1.0
        return a.recall if a.precision >= self.precision else a.precision - 1.0


def evaluate_criteria(
    evaluator: CocoEvaluator, criteria: list[Criterion], unique: bool = False
) -> EvalResult:
    """Re-rank by the pass rule of ``criteria`` and evaluate (no criteria: the base detector;
    ``unique``: one instance per image, see :func:`rule_passes`)."""
    scores = evaluator.dets.scores
    if not criteria:
        return evaluator.evaluate(scores)
    return evaluator.evaluate(rerank_scores(scores, rule_passes(evaluator, criteria, unique)))


_STATE: dict = {}


def _run_settings(chunk: list[tuple[float, ...]]) -> list[tuple[float, float, float]]:
    evaluator, tables, objective = _STATE["evaluator"], _STATE["tables"], _STATE["objective"]
    out = []
    for thresholds in chunk:
        criteria = [Criterion(t, th) for t, th in zip(tables, thresholds, strict=True)]
        r = evaluate_criteria(evaluator, criteria)
        out.append((r.map, r.max_precision, objective.value(r, evaluator, criteria)))
    return out


def _parallel(settings: list, jobs: int, func, desc: str) -> list:
    """Run ``func`` over chunks of ``settings`` on ``jobs`` forked processes, in order (a
    progress bar ``desc`` over the chunks)."""
    if jobs <= 1 or len(settings) < 2:
        return func(settings)
    size = max(1, -(-len(settings) // (jobs * 4)))
    chunks = [settings[i : i + size] for i in range(0, len(settings), size)]
    with mp.get_context("fork").Pool(jobs) as pool:
        parts = list(bar(pool.imap(func, chunks), total=len(chunks), desc=desc, unit="chunks"))
    return [row for part in parts for row in part]


def default_jobs() -> int:
    """Number of CPU cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@dataclass
class GridResult:
    """Every setting of the grid with its figures, and the best one (first in grid order on ties)."""

    names: list[str]
    rows: list[dict]
    best: dict
    base: EvalResult
    objective: Objective
    grids: list[tuple[float, ...]]

    def csv(self) -> str:
        """Every setting: thresholds, mAP, max precision, objective."""
        header = [*self.names, "map", "max_precision", "objective"]
        return csv_text(header, [[row[k] for k in header] for row in self.rows])

    def summary(self, tables: list[ScoreTable], evaluator: CocoEvaluator, inputs: dict) -> dict:
        """The best setting, the base detector and the resolved configuration (``inputs``: the
        files searched), as ``tune`` writes it."""
        best = self.best
        return {
            "objective": self.objective.label,
            "best": {
                "thresholds": {t.name: {"file": t.path, "threshold": best[t.name]} for t in tables},
                "map": best["map"],
                "max_precision": best["max_precision"],
                "objective": best["objective"],
                "rerank_args": [f"--score {t.path}:{best[t.name]:g}" for t in tables],
            },
            "base_detector": {"map": self.base.map, "max_precision": self.base.max_precision},
            "config": {
                **inputs,
                "cat_ids": list(evaluator.cat_ids),
                "iou": evaluator.config.iou,
                "max_dets": evaluator.config.max_dets,
                "grid": {n: list(g) for n, g in zip(self.names, self.grids, strict=True)},
                "settings": len(self.rows),
            },
        }

    def line(self) -> str:
        """One line: the best setting against the base detector."""
        best = self.best
        thr = ", ".join(f"{n} > {best[n]:g}" for n in self.names)
        return (
            f"best {self.objective.label} = {best['objective']:.4f} at {thr} (mAP "
            f"{best['map']:.4f}, max precision {best['max_precision']:.4f}); base detector mAP "
            f"{self.base.map:.4f}, max precision {self.base.max_precision:.4f}; "
            f"{len(self.rows)} settings"
        )


def grid_search(
    evaluator: CocoEvaluator,
    tables: list[ScoreTable],
    grids: Sequence[Sequence[float]],
    objective: Objective,
    jobs: int | None = None,
) -> GridResult:
    """Evaluate the pass rule at every combination of ``grids`` (one grid per table)."""
    if len(tables) != len(grids) or not tables:
        raise ValueError("give one threshold grid per score table, and at least one table")
    common_viewpoints(tables)
    names = [t.name for t in tables]
    if len(set(names)) != len(names):
        raise ValueError(f"score tables need distinct names, got {names}")
    settings = list(itertools.product(*[tuple(float(v) for v in g) for g in grids]))
    _STATE.update(evaluator=evaluator, tables=tables, objective=objective)
    try:
        figures = _parallel(settings, jobs or default_jobs(), _run_settings, "grid search")
    finally:
        _STATE.clear()
    rows = []
    for thresholds, (m, mp_, value) in zip(settings, figures, strict=True):
        row = dict(zip(names, thresholds, strict=True))
        row.update(map=m, max_precision=mp_, objective=value)
        rows.append(row)
    best_index = int(np.argmax([r["objective"] for r in rows]))
    grids = [tuple(g) for g in grids]
    return GridResult(names, rows, rows[best_index], evaluator.evaluate(), objective, grids)


def _run_ablation(chunk: list[list[int]]) -> list[EvalResult]:
    evaluator, criteria, unique = _STATE["evaluator"], _STATE["criteria"], _STATE["unique"]
    return [evaluate_criteria(evaluator, [criteria[i] for i in keep], unique) for keep in chunk]


def ablation(
    evaluator: CocoEvaluator,
    criteria: list[Criterion],
    jobs: int | None = None,
    unique: bool = False,
) -> list[tuple[str, EvalResult]]:
    """Rows of the paper's ablation table: base detector, all tests, and all tests minus each one
    (``unique``: every rule keeps one instance per image, see :func:`rule_passes`)."""
    n = len(criteria)
    settings = [[], list(range(n))] + [[j for j in range(n) if j != i] for i in range(n)]
    labels = ["Base detector", "All tests"] + [f"All tests - {c.name}" for c in criteria]
    _STATE.update(evaluator=evaluator, criteria=criteria, unique=unique)
    try:
        results = _parallel(settings, jobs or default_jobs(), _run_ablation, "ablation")
    finally:
        _STATE.clear()
    return list(zip(labels, results, strict=True))


def ablation_table(rows: list[tuple[str, EvalResult]]) -> tuple[list[str], list[list]]:
    """``(header, body)`` of the ablation table."""
    return ["Method", "mAP", "max Precision"], [[n, r.map, r.max_precision] for n, r in rows]


@dataclass(frozen=True)
class Problem:
    """One data set to tune on: its prepared evaluator and score tables by test name;
    ``unique``: the rules tuned keep one instance per image (:func:`rule_passes`)."""

    evaluator: CocoEvaluator
    tables: dict[str, ScoreTable]
    unique: bool = False


def coordinate_search(
    problems: Sequence[Problem],
    grids: dict[str, Sequence[float]],
    objective: Objective,
    passes_max: int = 4,
) -> dict:
    """Thresholds for many tests at once, where a full grid is too large: coordinate ascent.

    Starting with every test out of the rule (None), each pass sweeps one test at a time over
    ``None`` and its grid, keeping the others, and takes the value with the best objective
    (averaged over ``problems``: tuning on several data sets at once); ties keep the current
    value, then the earlier one. Stops after a pass without change. Deterministic. Returns
    ``{"thresholds": {test: value or None}, "objective": float, "per_problem": [float],
    "evaluations": int}``.
    """
    names = list(grids)
    current: dict[str, float | None] = dict.fromkeys(names)
    cache: dict[tuple, tuple[float, list[float]]] = {}

    def score(setting: dict) -> tuple[float, list[float]]:
        key = tuple(setting[n] for n in names)
        if key not in cache:
            values = []
            for p in problems:
                criteria = [
                    Criterion(p.tables[n], float(v)) for n, v in setting.items() if v is not None
                ]
                r = evaluate_criteria(p.evaluator, criteria, p.unique)
                values.append(objective.value(r, p.evaluator, criteria, p.unique))
            cache[key] = (float(np.mean(values)), values)
        return cache[key]

    best, per = score(current)
    for _ in range(passes_max):
        changed = False
        for name in names:
            for value in (None, *grids[name]):
                trial = {**current, name: None if value is None else float(value)}
                s, parts = score(trial)
                if s > best + 1e-12:
                    best, per, current, changed = s, parts, trial, True
        if not changed:
            break
    return {"thresholds": current, "objective": best, "per_problem": per, "evaluations": len(cache)}
