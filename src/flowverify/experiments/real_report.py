"""What is measured on the real photos, from the stages :mod:`flowverify.experiments.real` wrote
(no network runs here): for the detector alone, each decision and a perfect verifier over the
same boxes.

* mAP at IoU 0.5 (the paper's AP) and COCO's AP@[.5:.95], max precision, per-object AP;
* what is accepted: how many boxes, the share of them right, and the share of the *found*
  instances (those with a box of their object at IoU >= 0.5 among the top k) accepted;
* ``probability``'s ECE over 15 equal-mass bins, and its AUROC of right against wrong.

A box is **right** when its IoU with a (non-ignored) instance of its object in its photo is at
least 0.5, whatever the other boxes are (:func:`box_labels`); a box only on an ignored
(``iscrowd``) instance is left out of ECE and AUROC.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowverify.evaluate import CocoEvaluator
from flowverify.evaluate.auroc import auroc
from flowverify.evaluate.coco_eval import EvalConfig
from flowverify.evaluate.search import rule_passes
from flowverify.formats.atomic import read_json
from flowverify.formats.coco import Detections, GroundTruth, load_detections, load_ground_truth
from flowverify.formats.scores import load_scores
from flowverify.geometry import iou_matrix_coco
from flowverify.rule import Criterion, one_per_image, rerank_scores
from flowverify.verify.checks import all_checks
from flowverify.verify.config import VerifyConfig
from flowverify.verify.decisions.relative import Relative
from flowverify.verify.probability import best_viewpoint_scores

ECE_BINS = 15
COCO_IOUS = tuple(np.round(np.arange(0.5, 0.96, 0.05), 2))


@dataclass
class Split:
    """One split's detections, ground truth and best-viewpoint scores ``{check: [N]}``."""

    gt: GroundTruth
    dets: Detections
    tables: dict  # {check: ScoreTable} per viewpoint
    best: dict[str, np.ndarray]

    @property
    def evaluator(self) -> CocoEvaluator:
        return CocoEvaluator(self.gt, self.dets)


def load_split(gt_path: Path, stage: Path) -> Split:
    """A split from its ground truth and a stage folder (``detections.json``, ``flowmatchnet/``)."""
    dets = load_detections(str(stage / "detections.json"))
    tables = {}
    for name in all_checks():
        path = stage / "flowmatchnet" / f"{name}.json"
        if path.exists():
            tables[name] = load_scores(path, dets, name)
    best = best_viewpoint_scores({n: t.values for n, t in tables.items()})
    return Split(load_ground_truth(gt_path), dets, tables, best)


def _labels(gt: GroundTruth, dets: Detections, overlap) -> tuple[np.ndarray, np.ndarray]:
    """``(right, known)``: right when ``overlap(box [1 x 4], instances [K x 4]) -> [K]`` is at
    least 0.5 for a non-ignored instance of the box's object in its image; known unless that
    holds only of ignored (``iscrowd``) instances."""
    by_key: dict = {}
    for a in gt.dataset["annotations"]:
        by_key.setdefault((a["image_id"], a["category_id"]), []).append(a)
    right = np.zeros(len(dets), bool)
    known = np.ones(len(dets), bool)
    for i in range(len(dets)):
        anns = by_key.get((dets.image_ids[i], int(dets.category_ids[i])), [])
        if not anns:
            continue
        boxes = np.array([a["bbox"] for a in anns], float)
        crowd = np.array([a.get("iscrowd", 0) for a in anns], bool)
        value = overlap(dets.boxes_xywh[i : i + 1], boxes)
        right[i] = bool((value[~crowd] >= 0.5).any())
        known[i] = right[i] or not (value[crowd] >= 0.5).any()
    return right, known


def box_labels(gt: GroundTruth, dets: Detections) -> tuple[np.ndarray, np.ndarray]:
    """``(right, known)`` per detection: right, IoU >= 0.5 with an instance of its object in its
    image; known, not only on ignored instances (a box neither right nor on an ignored one is
    wrong and known)."""
    return _labels(
        gt, dets, lambda box, boxes: iou_matrix_coco(box, boxes, np.zeros(len(boxes), bool))[0]
    )


def presence_labels(gt: GroundTruth, dets: Detections) -> tuple[np.ndarray, np.ndarray]:
    """``(right, known)`` of a box taken as a claim, "the object is in this box": right when at
    least half of a (non-ignored) instance of its object lies inside it, however loose the box;
    known unless that holds only of an ignored instance."""
    # the instance's share inside the box: IoU's crowd form, with the roles swapped
    return _labels(gt, dets, lambda box, boxes: iou_matrix_coco(boxes, box, np.ones(1, bool))[:, 0])


def equal_mass_ece(p: np.ndarray, right: np.ndarray, bins: int = ECE_BINS) -> float | None:
    """Expected calibration error over ``bins`` bins of equal count (sorted by ``p``)."""
    if not len(p):
        return None
    order = np.argsort(p, kind="stable")
    err = 0.0
    for chunk in np.array_split(order, min(bins, len(p))):
        err += len(chunk) / len(p) * abs(p[chunk].mean() - right[chunk].mean())
    return float(err)


def found_instances(gt: GroundTruth, dets: Detections) -> dict:
    """``{annotation id: [detection rows at IoU >= 0.5 of its object]}`` of the non-ignored
    instances that have at least one such box (the *found* ones)."""
    rows: dict = {}
    for i in range(len(dets)):
        rows.setdefault((dets.image_ids[i], int(dets.category_ids[i])), []).append(i)
    out = {}
    for a in gt.dataset["annotations"]:
        if a.get("iscrowd", 0):
            continue
        cand = rows.get((a["image_id"], a["category_id"]), [])
        if not cand:
            continue
        box = np.array([a["bbox"]], float)
        iou = iou_matrix_coco(dets.boxes_xywh[cand], box, np.zeros(1, bool))[:, 0]
        hits = [c for c, v in zip(cand, iou, strict=True) if v >= 0.5]
        if hits:
            out[a["id"]] = hits
    return out


@dataclass(frozen=True)
class Row:
    """One method's figures on one split."""

    method: str
    map50: float
    map_coco: float
    max_precision: float
    per_object: dict
    accepted: int | None = None
    accepted_right: float | None = None
    found_accepted: float | None = None
    ece: float | None = None
    auroc: float | None = None


def measure(split: Split, method: str, score: np.ndarray, passed=None, probability=None) -> Row:
    """The figures of ranking ``split``'s detections by ``score``; ``passed`` (bool [N]) what
    the method accepts; ``probability`` ([N]) what it says of each box."""
    ev = split.evaluator
    r = ev.evaluate(score)
    coco = np.mean(
        [
            CocoEvaluator(split.gt, split.dets, EvalConfig(iou=t)).evaluate(score).map
            for t in COCO_IOUS
        ]
    )
    per_object = {int(c): round(v["ap"], 3) for c, v in r.per_class.items()}
    row = {"method": method, "map50": r.map, "map_coco": float(coco)}
    row.update(max_precision=r.max_precision, per_object=per_object)
    right, known = box_labels(split.gt, split.dets)
    if passed is not None:
        n = int(passed.sum())
        found = found_instances(split.gt, split.dets)
        taken = sum(any(passed[i] for i in hits) for hits in found.values())
        row.update(
            accepted=n,
            accepted_right=float(right[passed].mean()) if n else None,
            found_accepted=taken / len(found) if found else None,
        )
    if probability is not None:
        p = np.asarray(probability, float)[known]
        y = right[known]
        row.update(ece=equal_mass_ece(p, y))
        if y.any() and (~y).any():
            row.update(auroc=auroc(p[y], p[~y]))
    return Row(**row)


def ceiling(split: Split) -> Row:
    """A perfect verifier over the same boxes: the evaluator's matched ones first."""
    tp = split.evaluator.match().tp
    return measure(split, "a perfect verifier", rerank_scores(split.dets.scores, tp), tp)


def decided(split: Split, p: np.ndarray, min_probability: float, unique: bool = True):
    """``(passed, probability)`` of a probability at its operating point (one per image)."""
    d = split.dets
    passed = p > min_probability
    if unique:
        passed = one_per_image(passed, d.image_ids, d.category_ids, p)
    return passed, p


def methods(split: Split, extra: dict | None = None) -> list[Row]:
    """The detector, the shipped pass rule, today's ``relative-2026`` probability, the
    decisions of ``extra`` (``{label: decision class}``, each with its shipped combiner, one per
    image at its operating point, duplicates ranked after the others where it marks them) and
    a perfect verifier, on ``split``."""

    d = split.dets
    rows = [measure(split, "the detector", d.scores)]
    rule = VerifyConfig.shipped_pass_rule()
    thr = {t: v for t in split.tables if (v := rule.threshold(t)) is not None}
    criteria = [Criterion(split.tables[t], v) for t, v in thr.items()]
    ok = rule_passes(split.evaluator, criteria, rule.one_per_image)
    rows.append(measure(split, "pass rule (--config pass-rule)", rerank_scores(d.scores, ok), ok))
    for label, decision in {"relative-2026": Relative, **(extra or {})}.items():
        model = decision.model("shipped")
        p, rank = decision.on_tables(model, split.best, d)
        passed, _ = decided(split, p, model.min_probability)
        rows.append(measure(split, label, rank, passed, p))
    rows.append(ceiling(split))
    return rows


def markdown(rows: list[Row], names: dict | None = None) -> str:
    """The rows as a Markdown table (per-object AP in one cell, by object name)."""
    names = names or {}
    head = (
        "| method | AP@0.5 | AP@[.5:.95] | max precision | accepted | right | found accepted "
        "| ECE | AUROC | AP per object |\n|---|---|---|---|---|---|---|---|---|---|\n"
    )

    def f(v):
        return "-" if v is None else f"{v:.3f}"

    lines = []
    for r in rows:
        per = ", ".join(f"{names.get(c, c)} {v:.2f}" for c, v in r.per_object.items())
        acc = "-" if r.accepted is None else str(r.accepted)
        lines.append(
            f"| {r.method} | {f(r.map50)} | {f(r.map_coco)} | {f(r.max_precision)} | {acc} | "
            f"{f(r.accepted_right)} | {f(r.found_accepted)} | {f(r.ece)} | {f(r.auroc)} | {per} |"
        )
    return head + "\n".join(lines) + "\n"


def claims_markdown(out: Path, extra: dict | None = None) -> str:
    """The DreamBooth claims' report (:func:`flowverify.experiments.real.run_dreambooth`'s
    ``out``): per decision, what it accepts (precision, recall), its AUROC over all claims and
    against the look-alikes only, and the counts. Each claim is judged alone."""

    claims = read_json(str(out / "claims.json"))
    dets = load_detections(str(out / "detections.json"))
    tables = {}
    for name in all_checks():
        path = out / "flowmatchnet" / f"{name}.json"
        if path.exists():
            tables[name] = load_scores(path, dets, name).values
    best = best_viewpoint_scores(tables)
    right = np.array([c["right"] for c in claims], bool)
    alike = np.array([c["kind"] == "look-alike" for c in claims], bool)
    alone = list(range(len(claims)))  # each claim its own image: nothing to compare it with
    counts = {k: sum(c["kind"] == k for c in claims) for k in ("same", "look-alike", "other-class")}
    lines = [
        f"DreamBooth claims: {len(claims)} ({counts['same']} right, {counts['look-alike']} "
        f"look-alike, {counts['other-class']} of another class), the box the whole photo.\n",
        "| decision | accepted | precision | recall | AUROC | AUROC vs look-alikes | highest p |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, decision in {"relative-2026": Relative, **(extra or {})}.items():
        # a whole-photo box is a claim: the decision's claims combiner where it has one
        claims = getattr(decision, "claim_model", decision.model)
        model = claims("shipped")
        p = model.score(best, dets.scores, alone, dets.category_ids)
        passed = p > model.min_probability
        n, hits = int(passed.sum()), int((passed & right).sum())
        precision = f"{hits / n:.3f}" if n else "-"
        lines.append(
            f"| {label} (at {model.min_probability:g}) | {n} | {precision} | "
            f"{hits / right.sum():.3f} | {auroc(p[right], p[~right]):.3f} | "
            f"{auroc(p[right], p[alike]):.3f} | {p.max():.3f} |"
        )
    return "\n".join(lines) + "\n"
