"""The rival cascade of ``absolute-2026`` (its ``cascade_below``) measured on val splits (and
reported on test splits), from
their stage folders (no network runs): for each level, the share of boxes whose rivals' passes
verify leaves out, and what ranking by the resulting probability gives against scoring every box.

    python benchmarks/cascade_sweep.py --split 'LM-O val' real/lmo/bench/val/gt.json real/lmo/val-top100 \
        [--split NAME GT STAGE ...] [--top-k 10] [--levels 0.05 0.02 0.01 0.005] [--json FILE]

A stage folder holds ``detections.json`` and ``flowmatchnet/`` (every check's score file, as
``flowverify bench lmo`` and ``flowverify demo`` write them). Each box's probability is the
shipped boxes' combiner's; where, with FRival at its bound (no rival at all), it is at most the
level, the box reports that bound (what ``verify`` gives it: :meth:`Absolute.on_tables`).
``--top-k`` keeps each photo's k highest-scored boxes (the speed issue's top 10).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from _harness import add_json_option, write_results
from flowverify.experiments.real_report import decided, load_split, measure
from flowverify.verify.decisions.absolute import Absolute, upper_probability


def top_k(split, k: int | None):
    """``split`` restricted to each photo's ``k`` highest-scored detections (None: all)."""
    if k is None:
        return split
    d = split.dets
    keep = []
    for image in dict.fromkeys(d.image_ids):
        idx = [i for i, m in enumerate(d.image_ids) if m == image]
        keep += sorted(idx, key=lambda i: -d.scores[i])[:k]
    keep = sorted(keep)
    best = {t: v[keep] for t, v in split.best.items()}
    return type(split)(split.gt, d.select(keep), {}, best)


def sweep(split, levels) -> list[dict]:
    model = Absolute.model("shipped")
    d = split.dets
    tables = {t: np.asarray(v, float)[:, None] for t, v in split.best.items()}
    _, p_up = upper_probability(model, tables, d.scores, d.image_ids, d.category_ids)
    rows = []
    for level in (None, *levels):
        p, rank = Absolute.on_tables(model, split.best, d, cascade_below=level)
        passed, _ = decided(split, p, model.min_probability)
        row = measure(split, "", rank, passed, p)
        skipped = 0.0 if level is None else float(np.mean(p_up <= level))
        rows.append(
            {
                "cascade_below": level,
                "skipped": skipped,
                "map50": row.map50,
                "max_precision": row.max_precision,
                "accepted": row.accepted,
                "accepted_right": row.accepted_right,
                "ece": row.ece,
                "passed": passed,
            }
        )
    base = rows[0]["passed"]
    for row in rows:
        row["verdicts_differ"] = int(np.sum(row.pop("passed") != base))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--split", nargs=3, action="append", required=True, metavar=("NAME", "GT", "STAGE")
    )
    parser.add_argument("--top-k", type=int, default=None)
    parser.add_argument("--levels", type=float, nargs="+", default=[0.05, 0.02, 0.01, 0.005])
    add_json_option(parser)
    args = parser.parse_args()
    results = {}
    print(
        "| split (boxes) | cascade_below | rival passes left out | mAP | max precision | accepted, right, ECE | verdicts differ |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, gt, stage in args.split:
        split = top_k(load_split(Path(gt), Path(stage)), args.top_k)
        rows = sweep(split, args.levels)
        results[name] = rows
        for r in rows:
            level = (
                "null (every box scored)"
                if r["cascade_below"] is None
                else f"{r['cascade_below']:g}"
            )
            right = "-" if r["accepted_right"] is None else f"{100 * r['accepted_right']:.1f} %"
            right += "" if r["ece"] is None else f", {r['ece']:.3f}"
            print(
                f"| {name} ({len(split.dets)}) | {level} | {100 * r['skipped']:.1f} % | {r['map50']:.4f} "
                f"| {r['max_precision']:.4f} | {r['accepted']}, {right} | {r['verdicts_differ']} |"
            )
    settings = {"splits": args.split, "top_k": args.top_k, "levels": args.levels}
    write_results("cascade_sweep", settings, results, args.json)


if __name__ == "__main__":
    main()
