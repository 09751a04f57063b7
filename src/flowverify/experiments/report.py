"""``report.md`` from an experiment's result (every number is also in ``summary.json``)."""

from __future__ import annotations

from pathlib import Path

from flowverify.experiments.probability import HELD_OUT, OPERATING_POINT
from flowverify.experiments.results import (
    LOW_AP,
    ExperimentResult,
    FamilyResult,
    ProbabilityTransfer,
    Transfer,
    low_ap_share,
)
from flowverify.formats.atomic import write_text_atomic
from flowverify.formats.tables import markdown_table
from flowverify.verify.checks import paper_checks
from flowverify.verify.registry import verifier_tests


def table1(fam: FamilyResult) -> str:
    rows = [
        [name, r.map, r.max_precision, f"{r.seconds_per_image * 1000:.0f} ms"]
        for name, r in fam.table1.items()
    ]
    return markdown_table(["Method", "mAP", "max Precision", "time per image"], rows)


def per_object_table(per_object: dict[str, dict[str, float]]) -> str:
    """Each test object's AP per method, and the share of objects below ``LOW_AP``."""
    methods = list(per_object)
    names = list(per_object[methods[0]])
    rows = [[n, *[per_object[m][n] for m in methods]] for n in names]
    rows.append(
        [f"share of objects with AP < {LOW_AP:g}", *[low_ap_share(per_object[m]) for m in methods]]
    )
    return "\n### AP per test object\n\n" + markdown_table(["object", *methods], rows)


def _family(name: str, fam: FamilyResult, config: dict) -> str:
    """One family's section: Table 1 and its thresholds, Tables 2 and 3, the analyses, the
    examples and the paper's claims."""
    out = [f"## {name}\n", f"Benchmark `{fam.bench}`, test split; thresholds tuned on val.\n"]
    in_paper = paper_checks()
    beyond = ", ".join(t for t in verifier_tests("flowmatchnet") if t not in in_paper)
    out.append(
        "### Table 1: base detector, SIFTVerify, XFeatVerify, FlowVerify (the paper's five "
        f"tests), FlowVerify+ (with {beyond}; one instance per image)\n"
    )
    out.append(table1(fam))
    thr = "; ".join(
        f"{label}: " + ", ".join(f"{k} > {v:g}" for k, v in t.items())
        for label, t in fam.thresholds.items()
    )
    out.append(f"\nThresholds (tuned on val, objective mAP): {thr}.\n")
    out.append(f"\n![PR curves]({fam.pr_figure})\n")
    if fam.per_object:
        out.append(per_object_table(fam.per_object))
    out += _tables23(fam, config)
    out += _analyses(fam)
    out += _examples(fam)
    return "".join(out)


def _tables23(fam: FamilyResult, config: dict) -> list[str]:
    out = []
    out.append("\n### Table 2: template viewpoints (FlowVerify)\n")
    out.append(
        markdown_table(
            ["viewpoints", "mAP", "max Precision", "verify per detection", "time per image"],
            [
                [
                    r.viewpoints,
                    r.map,
                    r.max_precision,
                    f"{r.verify_seconds_per_detection * 1000:.0f} ms",
                    f"{r.seconds_per_image * 1000:.0f} ms",
                ]
                for r in fam.viewpoints
            ],
        )
    )
    out.append(
        f"\nTime per detection measured by re-verifying {config['timing_detections']} test "
        "detections in one process with FlowVerify's rule above in verdict mode (the default of "
        "`verify`); time per image = detector + that x detections per image.\n"
    )
    out.append("\n### Table 3: ablation (FlowVerify and FlowVerify+ minus each test)\n")
    out.append(
        markdown_table(
            ["Method", "mAP", "max Precision"],
            [
                [f"{label}: {r.method}", r.map, r.max_precision]
                for label, rows in fam.ablation.items()
                for r in rows
            ],
        )
    )
    return out


def _analyses(fam: FamilyResult) -> list[str]:
    out = []
    kinds = sorted({k for row in fam.auroc.values() for k in row})
    out.append(
        "\n### Per-test AUROC on test: the detector's true positives against each kind of its "
        "false positives (each test's best viewpoint)\n"
    )
    out.append(
        markdown_table(
            ["verifier/test", *kinds],
            [[name, *[row.get(k) for k in kinds]] for name, row in fam.auroc.items()],
        )
    )
    fps = fam.false_positives
    kinds = list(fps.counts["Base detector"])
    out.append(
        "\n### False positives among the confident half of the detections "
        f"(detector score >= {fps.confident_score:.3f}), and how many each verifier passes\n"
    )
    out.append(
        markdown_table(["", *kinds], [[m, *[c[k] for k in kinds]] for m, c in fps.counts.items()])
    )
    out.append("\n### Pass rates per test (true positives / false positives)\n")
    rows = []
    for label, rates in fam.pass_rates.items():
        for test, r in rates.items():
            rows.append([label, test, r.threshold, r.true_positives, r.false_positives])
    out.append(markdown_table(["method", "test", "threshold", "TP pass", "FP pass"], rows))
    return out


def _examples(fam: FamilyResult) -> list[str]:
    out = []
    out.append("\n### Examples\n")
    for key, q in fam.qualitative.items():
        title = key.replace("_", " ")
        if q.figure:
            out.append(f"\n**{title}** ({q.count} in the test split)\n\n![{title}]({q.figure})\n")
        else:
            out.append(f"\n**{title}**: none in the test split.\n")
    out.append("\n### The paper's claims on this run\n")
    for c in fam.claims:
        verdict = "holds" if c.holds else "**does not hold**"
        out.append(f"- {c.claim}: {verdict} ({c.numbers})\n")
    return out


def write_report(result: ExperimentResult, path: str | Path) -> Path:
    config = result.config
    head = [
        f"# FlowVerify experiment report (preset `{config['preset']}`"
        f"{', shift `' + config['shift'] + '`' if config.get('shift') else ''})\n\n",
        f"Wall time {result.wall_seconds / 60:.1f} min, peak resident memory "
        f"{result.peak_memory_mb:.0f} MB; versions {result.versions}.\n\n",
        "Every number below is in `summary.json`, with the resolved configuration.\n\n",
    ]
    body = [_family(name, fam, config) for name, fam in result.families.items()]
    body.append(transfer_table(result.transfer))
    if result.probability is not None:
        body.append(probability_table(result.probability))
    if result.real is not None:
        body.append(result.real["markdown"])
    return write_text_atomic(path, "".join(head) + "\n".join(body))


def probability_table(tr: ProbabilityTransfer) -> str:
    """The verification probability, chosen on one val split -> measured on each test split."""
    out = [
        "## The verification probability: chosen on one val split, measured on every test split"
        "\n\n",
        "A logistic combiner of relative evidence (`flowverify.verify.probability`) is fitted on "
        f"one val split without its `{HELD_OUT}` images; a detection passes when its probability "
        f"is above {OPERATING_POINT:g}. *mAP*: "
        "ranked by the probability; *rule mAP*: the shipped pass rule's re-ranking; *accepted: "
        "right / right: accepted* at the operating point, and the rule's; *ECE*: expected "
        f"calibration error. Rows marked `{HELD_OUT} only` are the images of the shift that no "
        "choice saw.\n\n",
    ]
    if tr.shipped:
        feats = ", ".join(f"`{n}`" for n in tr.shipped["features"])
        out.append(
            f"Written to `probability.json` (chosen on {tr.source}): {feats}; operating point "
            f"{tr.shipped['min_probability']:g}.\n\n"
        )
    header = [
        "chosen on",
        "measured on",
        "mAP",
        "max Precision",
        "base mAP",
        "rule mAP",
        "accepted",
        "accepted: right",
        "right: accepted",
        "rule: right",
        "rule: accepted",
        "ECE",
    ]
    rows = [
        [
            r.chosen_on,
            r.measured_on,
            r.map,
            r.max_precision,
            r.base_map,
            r.rule_map,
            r.accepted.accepted,
            r.accepted.precision,
            r.accepted.recall,
            r.rule_accepted.precision if r.rule_accepted else None,
            r.rule_accepted.recall if r.rule_accepted else None,
            r.ece,
        ]
        for r in tr.rows
    ]
    out.append(markdown_table(header, rows))
    return "".join(out)


def transfer_table(tr: Transfer) -> str:
    out = [
        "## Thresholds that transfer: FlowVerify+ tuned on one family's val split (or on all "
        "together: the pass rule of OUT/default_config.json), tested on each family's test split\n\n"
    ]
    for source, thr in tr.thresholds.items():
        rule = ", ".join(f"{k} > {v:g}" for k, v in thr.items() if v is not None)
        out.append(f"- tuned on {source}: {rule}\n")
    header = [
        "tuned on",
        "tested on",
        "mAP",
        "max Precision",
        "base mAP",
        "base max Precision",
        "accepted",
        "accepted: right",
        "right: accepted",
    ]
    rows = [
        [
            r.tuned_on,
            r.tested_on,
            r.map,
            r.max_precision,
            r.base_map,
            r.base_max_precision,
            r.out_of_box.accepted,
            r.out_of_box.precision,
            r.out_of_box.recall,
        ]
        for r in tr.rows
    ]
    out.append("\n" + markdown_table(header, rows))
    out.append(
        "\n*accepted*: detections (the detector's top k per image) that pass; *accepted: right*: "
        "the share of them that are true positives; *right: accepted*: the share of the true "
        "positives that pass.\n"
    )
    return "".join(out)


def console_summary(result: ExperimentResult, out: str | Path) -> str:
    """What ``demo`` and ``experiment`` print: Table 1 per family, wall time and memory."""
    text = "".join(
        f"\n{family} (test split)\n{table1(fam)}" for family, fam in result.families.items()
    )
    return text + (
        f"\nwall time {result.wall_seconds / 60:.1f} min, peak memory "
        f"{result.peak_memory_mb:.0f} MB; report: {Path(out) / 'report.md'}\n"
    )
