"""What a pass rule gives on the demo's detections: mAP, max precision, and what it accepts.

    python benchmarks/rule_report.py [--out demo] [--rule default] [--rule paper] [--rule FILE]
        [--families eth80 synthetic] [--splits val test] [--config CFG] [--lmo real/lmo]

For each rule (``default``: the shipped settings, whose verification probability decides;
``paper``: the paper's; ``pass-rule``: the shipped pass rule of thresholds; a file: a verify
config over the shipped one, as ``flowverify verify --config FILE`` reads it)
and each family (``eth80``, ``synthetic``, ``eth80-shifted``, ``synthetic-shifted``)
and split whose stages exist under ``--out`` (the demo's, or ``flowverify experiment --config
CFG``'s with ``--config CFG``), from
FlowVerify's score files: mAP and max precision after re-ranking, the detections that pass, the
share of them that are right and the share of the right ones that pass
(:func:`flowverify.evaluate.search.accepted`); a rule with ``one_per_image`` (the shipped one)
keeps one instance per image, as ``flowverify verify`` does.

For the probability, *ECE* is its expected calibration error on the split, and a row ``SPLIT
(motion_blur only)`` gives what it accepts on the images of the shift held out of its fit.

With ``--lmo DIR`` (``flowverify bench lmo --out DIR``'s stages) it also prints, for each
LM-O stage there (``val-topK``, ``test-topK``), the real photos' table of
:func:`flowverify.experiments.real_report.methods`: the detector, the shipped pass rule, every
decision that gives a probability, and a perfect verifier.

The last rows, ``ceiling``, are what a perfect verifier would give on the same detections:
every right one (a true positive of the evaluator's matching under the detector's ranking)
passes, every other fails. No rule can exceed its mAP; below 1 it is the detector's recall
within its top k that limits.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from flowverify.evaluate.search import accepted, evaluate_criteria
from flowverify.experiments import stages
from flowverify.experiments.config import ExperimentConfig
from flowverify.experiments.probability import HELD_OUT, evidence, measure
from flowverify.rule import Criterion, rerank_scores
from flowverify.verify.checks import all_checks
from flowverify.verify.config import VerifyConfig
from flowverify.verify.decisions import decision_class


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo"))
    parser.add_argument("--rule", action="append", help="default, paper or a verify config file")
    parser.add_argument("--families", nargs="*", default=["eth80", "synthetic"])
    parser.add_argument("--splits", nargs="*", default=["val", "test"])
    parser.add_argument(
        "--config", help="the experiment's settings file, when --out was not made by the demo"
    )
    parser.add_argument("--lmo", type=Path, help="flowverify bench lmo's --out: its tables too")
    args = parser.parse_args()
    if args.lmo:
        _lmo(args.lmo)
    if args.config:
        config = ExperimentConfig.from_file(args.config)
    else:
        config = ExperimentConfig.for_preset("small")
    problems = {
        (f, s): stages.demo_problem(config, args.out, f, s)
        for f in args.families
        for s in args.splits
    }
    print("| rule | split | mAP | max precision | accepted | right | right accepted | ECE |")
    print("|---|---|---|---|---|---|---|---|")
    for name in args.rule or ["default"]:
        rule = VerifyConfig.named(name)
        decision = decision_class(rule.decision)
        # a decision that gives a probability is measured by it; the pass rule by its thresholds
        model = decision(rule, tuple(all_checks())).combiner if decision.gives_probability else None
        for (family, split), p in problems.items():
            if model is not None:  # the verification probability decides, as verify does
                ev = evidence(family, p.evaluator, p.tables)
                row = measure(model, ev)
                r, a, ece = row, row.accepted, f"{row.ece:.3f}"
                if ev.held.any():
                    held = measure(model, ev, held_only=True)
                    print(
                        f"| {name} | {family} {split} ({HELD_OUT} only) | - | - | "
                        f"{held.accepted.accepted} | {_share(held.accepted.precision)} | "
                        f"{_share(held.accepted.recall)} | {held.ece:.3f} |"
                    )
            else:
                thr = {t: v for t in p.tables if (v := rule.threshold(t)) is not None}
                criteria = [Criterion(p.tables[t], v) for t, v in thr.items()]
                one = rule.one_per_image  # one instance per image, as verify applies it
                r = evaluate_criteria(p.evaluator, criteria, one)
                a = accepted(p.evaluator, criteria, one)
                ece = "-"
            print(
                f"| {name} | {family} {split} | {r.map:.3f} | {r.max_precision:.3f} | "
                f"{a.accepted} | {_share(a.precision)} | {_share(a.recall)} | {ece} |"
            )
    for (family, split), p in problems.items():
        right = p.evaluator.match().tp
        r = p.evaluator.evaluate(rerank_scores(p.evaluator.dets.scores, right))
        print(
            f"| ceiling | {family} {split} | {r.map:.3f} | {r.max_precision:.3f} | "
            f"{int(right.sum())} | 1.000 | 1.000 | - |"
        )


def _lmo(folder: Path) -> None:
    from flowverify.experiments.real import LMO_NAMES
    from flowverify.experiments.real_report import load_split, markdown, methods
    from flowverify.verify.decisions.absolute import Absolute

    for stage in sorted(p for p in folder.glob("*-top*") if p.is_dir()):
        split = stage.name.split("-")[0]
        data = load_split(folder / "bench" / split / "gt.json", stage)
        print(f"LM-O {stage.name}:\n")
        print(markdown(methods(data, {"absolute-2026": Absolute}), LMO_NAMES))


def _share(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


if __name__ == "__main__":
    main()
