"""Which features the verification probability combines: feature sets compared on val splits only.

    python benchmarks/studies/probability_features.py --experiment DEMO \\
        [--families eth80-shifted synthetic-shifted] [--l2 1 30]

For every feature set (``SETS``) and L2 weight, a combiner is fitted on each family's val split
(its held-out shift's images left out, :func:`flowverify.experiments.probability.choose`) and
measured on every family's val split: mAP ranked by the probability, and what passes above 0.5
(accepted, right among them, right ones accepted). The shipped set
(``flowverify.experiments.config.COMBINER_FEATURES``) is the one whose mAP, fitted on one shifted
val split and measured on the other, is highest summed over both directions, with features in
relative units preferred on a tie. ``DEMO`` is a ``flowverify demo --shift both`` folder (its
detections and FlowVerify score files); no test split is read.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from flowverify.evaluate import CocoEvaluator
from flowverify.experiments.probability import accepted_by, choose, evidence, measure
from flowverify.formats.coco import load_detections, load_ground_truth
from flowverify.formats.scores import load_scores

SETS = {
    "absolute": ("detector", "FSame", "FColor", "FRival"),
    "relative, with the scene": (
        "FRival",
        "FSame@object",
        "FSame@scene",
        "FColor@scene",
        "detector@object",
        "detector@scene",
    ),
    "FRival, FSame@object, detector@object": ("FRival", "FSame@object", "detector@object"),
    "... + FSame": ("FRival", "FSame@object", "detector@object", "FSame"),
    "... + FSame@scene (shipped)": ("FRival", "FSame@object", "FSame@scene", "detector@object"),
    "... + detector": ("FRival", "FSame@object", "detector@object", "detector"),
    "... + FColor@object": ("FRival", "FSame@object", "detector@object", "FColor@object"),
    "FSame, FRival, detector": ("FSame", "FRival", "detector"),
    "FSame, detector": ("FSame", "detector"),
}


def load_val(demo: Path, label: str):
    """A family's val split as :class:`~flowverify.experiments.probability.Evidence`."""
    summary = json.loads((demo / "summary.json").read_text())
    bench = Path(summary["families"][label]["bench"])
    gt = load_ground_truth(bench / "val" / "gt.json")
    folder = demo / label / "val"
    dets = load_detections(folder / "detections.json", gt)
    tables = {
        p.stem: load_scores(p, dets, p.stem)
        for p in sorted((folder / "flowmatchnet").glob("*.json"))
        if p.stem not in ("verified", "config", "verify_timing")
    }
    return evidence(label, CocoEvaluator(gt, dets), tables)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", type=Path, required=True, help="a demo --shift both folder")
    parser.add_argument("--families", nargs="+", default=["eth80-shifted", "synthetic-shifted"])
    parser.add_argument("--l2", type=float, nargs="+", default=[1.0])
    args = parser.parse_args()
    splits = {label: load_val(args.experiment, label) for label in args.families}
    pairs = [(a, b) for a in splits for b in splits]
    header = " | ".join(f"{a} → {b}" for a, b in pairs)
    print(f"| features | L2 | {header} | cross-family sum |")
    print("|---|---|" + "---|" * (len(pairs) + 1))
    for name, names in SETS.items():
        for l2 in args.l2:
            cells, cross = [], 0.0
            for a, b in pairs:
                model = choose(list(names), splits[a], l2=l2)
                row = measure(model, splits[b])
                p = model.probability(splits[b].x(model.names))
                ok = accepted_by(splits[b], p, model.min_probability)
                cells.append(
                    f"{row.map:.3f} ({ok.accepted}, {ok.precision or 0:.2f}, {ok.recall or 0:.2f})"
                )
                cross += row.map if a != b else 0.0
            print(f"| {name} | {l2:g} | " + " | ".join(cells) + f" | {cross:.3f} |")
    print(
        "\nmAP ranked by the probability (accepted above 0.5, right among them, right ones "
        "accepted); fitted on the left family's val split, measured on the right one's."
    )


if __name__ == "__main__":
    main()
