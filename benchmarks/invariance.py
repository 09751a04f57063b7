"""Invariance of a decision to the other boxes: each photo's top box per object judged alone and
among the photo's top 10, on LM-O's test half (``flowverify bench lmo``'s stages).

    python benchmarks/invariance.py --lmo real/lmo [--decision absolute-2026 relative-2026]
        [--run N]

From the stage's score tables (a check's score of a box does not depend on the other boxes:
only the decision reads them): for each decision, the share of identical verdicts (above its
operating point or not; a duplicate mark is de-duplication's, not the verdict's) and the median
and largest change of the probability. ``--run N``: the same through the verifier itself, on
the first N photos (every box verified again, alone and among the top 10).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from _harness import write_results
from flowverify.experiments.real_report import load_split
from flowverify.formats.templates import load_templates
from flowverify.io import read_image
from flowverify.verify.config import VerifyConfig
from flowverify.verify.decisions import decision_class
from flowverify.verify.objects import load_objects
from flowverify.verify.verifier import Verifier

TOP = 10


def pairs(dets) -> list[tuple[list[int], int]]:
    """``(the photo's top 10 rows, one of them)`` for each photo's top box per object."""
    out = []
    for rows in dets.by_image().values():
        top = sorted(rows, key=lambda i: -dets.scores[i])[:TOP]
        firsts: dict = {}
        for i in top:
            firsts.setdefault(int(dets.category_ids[i]), i)
        out += [(top, i) for i in firsts.values()]
    return out


def summary(alone: np.ndarray, among: np.ndarray, point: float) -> dict:
    change = np.abs(alone - among)
    return {
        "boxes": len(change),
        "identical_verdicts": float(np.mean((alone > point) == (among > point))),
        "median_change": float(np.median(change)),
        "largest_change": float(change.max()),
    }


def from_tables(split, name: str) -> dict:
    model = decision_class(name).model("shipped")
    d = split.dets
    alone, among = [], []
    for top, i in pairs(d):
        for rows, out in (([i], alone), (top, among)):
            p = model.score(
                {t: v[rows] for t, v in split.best.items()},
                d.scores[rows],
                [d.image_ids[j] for j in rows],
                d.category_ids[rows],
            )
            out.append(p[rows.index(i)])
    return summary(np.array(alone), np.array(among), model.min_probability)


def from_runs(split, name: str, bench: Path, photos: int) -> dict:
    objects = load_objects(load_templates(bench / "objects_test.json"), bench)
    config = VerifyConfig.from_dict({"decision": name}, VerifyConfig.shipped())
    verifier = Verifier(objects, "flowmatchnet", config)
    files = {img["id"]: bench / img["file_name"] for img in split.gt.dataset["images"]}
    d = split.dets
    chosen = sorted(set(d.image_ids), key=str)[:photos]
    alone, among = [], []
    for top, i in pairs(d):
        if d.image_ids[i] not in chosen:
            continue
        image = read_image(files[d.image_ids[i]])
        alone.append(verifier.verify(image, d.select([i]))[0].probability)
        among.append(verifier.verify(image, d.select(top))[top.index(i)].probability)
    point = verifier.decision.combiner.min_probability
    return summary(np.array(alone), np.array(among), point)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lmo", type=Path, required=True)
    parser.add_argument("--stage", default="test-top100")
    parser.add_argument("--decision", nargs="+", default=["absolute-2026", "relative-2026"])
    parser.add_argument("--run", type=int, default=0, help="also through the verifier, N photos")
    args = parser.parse_args()
    bench = args.lmo / "bench"
    split = load_split(bench / "test" / "gt.json", args.lmo / args.stage)
    results = {}
    print("| decision | how | boxes | identical verdicts | median change | largest change |")
    print("|---|---|---|---|---|---|")
    for name in args.decision:
        runs = {"score tables": from_tables(split, name)}
        if args.run:
            runs[f"verifier, {args.run} photos"] = from_runs(split, name, bench, args.run)
        for how, r in runs.items():
            print(
                f"| {name} | {how} | {r['boxes']} | {r['identical_verdicts']:.3f} | "
                f"{r['median_change']:.4f} | {r['largest_change']:.4f} |"
            )
        results[name] = runs
    write_results("invariance", vars(args), results)


if __name__ == "__main__":
    main()
