"""One experiment: for each benchmark family, detector -> SIFTVerify and FlowVerify on the val
and test splits, thresholds tuned on val (objective mAP, as in the paper), every figure on test.

Writes ``OUT/summary.json`` (every number, the resolved config, versions), ``OUT/report.md``
and the figures under ``OUT/figures``; the per-family detections and score files stay under
``OUT/<family>/<split>/`` (they feed ``flowverify evaluate / tune / rerank`` directly).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from flowverify import memory
from flowverify.errors import InputError
from flowverify.evaluate import CocoEvaluator
from flowverify.evaluate.analysis import false_positives, paper_claims, pass_rates
from flowverify.evaluate.auroc import auroc
from flowverify.evaluate.fp_kinds import fp_kinds
from flowverify.evaluate.pr_plot import plot_pr_curves
from flowverify.evaluate.search import (
    Accepted,
    Objective,
    Problem,
    ablation,
    accepted,
    coordinate_search,
    evaluate_criteria,
    grid_search,
    rule_passes,
)
from flowverify.experiments import probability, stages
from flowverify.experiments.config import ExperimentConfig
from flowverify.experiments.real import real_section
from flowverify.experiments.report import write_report
from flowverify.experiments.results import (
    AblationRow,
    ExperimentResult,
    FamilyResult,
    MethodRow,
    Panel,
    ProbabilityTransfer,
    Transfer,
    TransferRow,
    ViewpointRow,
    run_versions,
)
from flowverify.formats.atomic import write_json_atomic
from flowverify.io import read_image
from flowverify.rule import Criterion, rerank_scores
from flowverify.scenes.family import look_alike_groups
from flowverify.verify.batch import image_paths_from_coco
from flowverify.verify.checks import paper_checks
from flowverify.verify.checks.spec import HEAD
from flowverify.verify.config import VerifyConfig
from flowverify.verify.decisions.absolute import Absolute
from flowverify.verify.objects import viewpoint_subset
from flowverify.verify.probability import SHIPPED_NAME
from flowverify.verify.registry import MATCHERS
from flowverify.verify.show import write_sheet

VERIFIERS = ("sift", "xfeat", "flowmatchnet")  # the report's order


def methods(config: ExperimentConfig) -> dict[str, str]:
    """``{label: matcher}`` of this run's verifiers: a matcher that needs an optional extra
    only with ``config.xfeat`` and the extra installed."""
    specs = {name: MATCHERS[name] for name in VERIFIERS}
    return {
        s.label: name
        for name, s in specs.items()
        if s.extra is None or (config.xfeat and s.available())
    }


def _criteria(tables: dict, thresholds: dict) -> list[Criterion]:
    return [Criterion(tables[name], thr) for name, thr in thresholds.items()]


PLUS = "FlowVerify+"  # FlowVerify with the tests beyond the paper, on FlowVerify's scores
PLUS_UNIQUE = True  # FlowVerify+ keeps one instance per image (rerank.one_per_image), as shipped


def _unique(label: str) -> bool:
    """Whether a Table 1 row's rule keeps one instance per image (FlowVerify+ only)."""
    return PLUS_UNIQUE and label == PLUS


def _tables(split: stages.Split, label: str) -> dict:
    """The score tables a Table 1 row reads (FlowVerify+ reads FlowVerify's verification)."""
    return split.verified["FlowVerify" if label == PLUS else label].tables


def run_family(
    config: ExperimentConfig, family: str, out: Path, data: Path
) -> tuple[FamilyResult, dict]:
    """The family's result, and what the cross-family tuning needs (evaluators and tables): its
    stages in order, :func:`_detect_and_verify`, :func:`_table1`, :func:`_plus`, then the
    analyses of the test split (:func:`_analyses`)."""
    label = stages.family_label(family, config.shift)
    bench = stages.ensure_bench(family, config, out / "bench", data)
    val, test = (_detect_and_verify(config, family, bench, out, s) for s in ("val", "test"))
    ev_val, ev_test = CocoEvaluator(val.gt, val.dets), CocoEvaluator(test.gt, test.dets)
    thresholds, rows, curves = _table1(config, label, ev_val, ev_test, val, test)
    _plus(config, ev_val, ev_test, val, test, thresholds, rows, curves)
    tables = _tables(test, PLUS)
    shipped, _ = _shipped_rule(ev_test, tables)
    rows.update(probability.shipped_rows(ev_test, tables, shipped, rows[PLUS].seconds_per_image))
    figures = out / "figures"
    plot_pr_curves(curves, figures / f"pr_{label}.png", f"{label} test split ({config.preset})")
    result = _analyses(config, family, bench, test, ev_test, thresholds, rows, curves, figures)
    return result, {
        "val": ev_val,
        "test": ev_test,
        "val_tables": _tables(val, PLUS),
        "test_tables": _tables(test, PLUS),
    }


def _detect_and_verify(
    config: ExperimentConfig, family: str, bench: Path, out: Path, split: str
) -> stages.Split:
    """One split's detections and every verifier's scores of them (stages reused when fresh)."""
    objects = stages.load_split_objects(bench, split)
    folder = out / stages.family_label(family, config.shift) / split
    d = stages.detect_split(config, bench, split, folder, objects)
    d.verified = {
        label: stages.verify_split(
            config, family, split, matcher, objects, d.dets, bench, folder / matcher
        )
        for label, matcher in methods(config).items()
    }
    return d


def _table1(config: ExperimentConfig, family: str, ev_val, ev_test, val, test):
    """The base detector's row and each verifier's, the paper's tests with thresholds tuned on
    val (objective mAP) and applied on test: ``(thresholds, rows, PR curves)``."""
    base = ev_test.evaluate()
    thresholds, curves = {}, [("Base detector", base)]
    rows = {"Base detector": MethodRow(base.map, base.max_precision, None, test.seconds)}
    paper = paper_checks()
    for label in methods(config):
        tables = val.verified[label].tables
        names = [n for n in tables if n in paper]  # the paper's rows: its tests
        print(f"tune {family} {label}: {np.prod([len(config.grids[n]) for n in names])} settings")
        best = grid_search(
            ev_val,
            [tables[n] for n in names],
            [config.grids[n] for n in names],
            Objective("map"),
            jobs=config.jobs,
        ).best
        thresholds[label] = {n: best[n] for n in names}
        result = evaluate_criteria(
            ev_test, _criteria(test.verified[label].tables, thresholds[label])
        )
        curves.append((label, result))
        seconds = test.seconds + test.verified[label].seconds
        rows[label] = MethodRow(result.map, result.max_precision, best["map"], seconds)
    return thresholds, rows, curves


def _plus(config: ExperimentConfig, ev_val, ev_test, val, test, thresholds, rows, curves) -> None:
    """FlowVerify+'s row: every check, the paper's and those beyond it, tuned on val by
    coordinate search (added to ``thresholds``, ``rows`` and ``curves``)."""
    plus = coordinate_search(
        [Problem(ev_val, _tables(val, PLUS), unique=PLUS_UNIQUE)],
        config.plus_grids(),
        Objective("map"),
    )
    thresholds[PLUS] = {k: v for k, v in plus["thresholds"].items() if v is not None}
    result = evaluate_criteria(
        ev_test, _criteria(_tables(test, PLUS), thresholds[PLUS]), unique=PLUS_UNIQUE
    )
    curves.append((PLUS, result))
    seconds = rows["FlowVerify"].seconds_per_image
    rows[PLUS] = MethodRow(result.map, result.max_precision, plus["objective"], seconds)


def _analyses(
    config: ExperimentConfig,
    family,
    bench: Path,
    test,
    ev_test,
    thresholds,
    rows,
    curves,
    figures: Path,
) -> FamilyResult:
    """The test split's pass rates, false positives by kind, ablations, AUROC, the viewpoint
    trade-off, the qualitative panels, the paper's claims and each object's AP, with Table 1's
    rows."""
    flags = ev_test.match()
    passed = {
        label: rule_passes(ev_test, _criteria(_tables(test, label), thr), _unique(label))
        for label, thr in thresholds.items()
    }
    rates = {
        label: pass_rates(_tables(test, label), thr, flags) for label, thr in thresholds.items()
    }
    kinds = fp_kinds(test.gt, test.dets, flags, look_alike_groups(bench / "objects_test.json"))
    ablated = {
        label: [
            AblationRow(name, r.map, r.max_precision)
            for name, r in ablation(
                ev_test,
                _criteria(_tables(test, label), thresholds[label]),
                jobs=config.jobs,
                unique=_unique(label),
            )
        ]
        for label in ("FlowVerify", PLUS)
    }
    # one verifier of the test objects (weights, templates and rivals prepared once) for the
    # viewpoint trade-off's timing (a verdict-mode variant) and the qualitative panels
    verifier = stages.make_verifier(config, family, "flowmatchnet", test.objects)
    viewpoints = _viewpoint_tradeoff(config, verifier, bench, test, ev_test, thresholds)
    return FamilyResult(
        bench=str(bench),
        table1=rows,
        thresholds=thresholds,
        pr_figure=f"figures/pr_{stages.family_label(family, config.shift)}.png",
        pass_rates=rates,
        false_positives=false_positives(test.dets, kinds, passed),
        ablation=ablated,
        auroc=_test_auroc(test, flags, kinds),
        viewpoints=viewpoints,
        qualitative=_qualitative(config, verifier, family, bench, test, flags, passed, figures),
        claims=paper_claims(rows, viewpoints),
        per_object=_per_object(curves, test.gt.category_names),
    )


def _per_object(curves: list, names: dict[int, str]) -> dict[str, dict[str, float]]:
    """Every method's AP per test object (by name), from its evaluation on test."""
    return {
        label: {names.get(c, str(c)): float(row["ap"]) for c, row in sorted(r.per_class.items())}
        for label, r in curves
    }


def _test_auroc(test: stages.Split, flags, kinds: list) -> dict[str, dict[str, float]]:
    """Per test (best viewpoint): AUROC of the detector's true positives against each kind of
    its false positives on the test split, for every verifier's tests."""
    tp = flags.tp & flags.evaluated
    out = {}
    for label, verified in test.verified.items():
        for name, table in verified.tables.items():
            best = table.values.max(axis=1)
            row = {}
            for kind in sorted({k for k in kinds if k}):
                neg = np.array([k == kind for k in kinds])
                if tp.any() and neg.any():
                    row[kind] = auroc(best[tp], best[neg])
            out[f"{label}/{name}"] = row
    return out


def _out_of_box(evaluator: CocoEvaluator, tables: dict, thresholds: dict) -> Accepted:
    return accepted(evaluator, _criteria(tables, thresholds), unique=PLUS_UNIQUE)


def _transfer(config: ExperimentConfig, tuning: dict, out: Path) -> Transfer:
    """FlowVerify+ thresholds tuned on the val splits of every family together (the shipped
    default, written to ``OUT/default_config.json``) and on each family's alone, each tested on
    every family's test split."""
    problems = {
        f: Problem(t["val"], t["val_tables"], unique=PLUS_UNIQUE) for f, t in tuning.items()
    }
    grids = config.plus_grids()
    tuned = {"all": coordinate_search(list(problems.values()), grids, Objective("map"))}
    if len(problems) > 1:
        for family, problem in problems.items():
            tuned[family] = coordinate_search([problem], grids, Objective("map"))
    rows = []
    for source, found in tuned.items():
        thr = {k: v for k, v in found["thresholds"].items() if v is not None}
        for target, t in tuning.items():
            r = evaluate_criteria(t["test"], _criteria(t["test_tables"], thr), unique=PLUS_UNIQUE)
            base = t["test"].evaluate()
            box = _out_of_box(t["test"], t["test_tables"], thr)
            rows.append(
                TransferRow(
                    source, target, r.map, r.max_precision, base.map, base.max_precision, box
                )
            )
    write_json_atomic(
        out / "default_config.json",
        _shipped(config, tuned["all"]["thresholds"], list(problems)),
        indent=2,
    )
    return Transfer({k: v["thresholds"] for k, v in tuned.items()}, rows)


def _probability(config: ExperimentConfig, tuning: dict, out: Path) -> ProbabilityTransfer:
    """The verification probability chosen on each family's val split (its combiner fitted and
    its operating point chosen there, the held-out shift's images left out), measured on every
    test split and, on the shifted ones, on the held-out shift's images alone; the one chosen on
    ``config.combiner_source`` is written to ``OUT/probability.json`` (what ships as
    ``verify/weights/probability.json``)."""
    names = list(config.combiner_features)
    val = {k: probability.evidence(k, t["val"], t["val_tables"]) for k, t in tuning.items()}
    test = {k: probability.evidence(k, t["test"], t["test_tables"]) for k, t in tuning.items()}
    rule = {k: _shipped_rule(t["test"], t["test_tables"]) for k, t in tuning.items()}
    source = config.combiner_source if config.combiner_source in val else next(iter(val))
    rows, chosen = [], {}
    for label, ev in val.items():
        try:
            model = probability.choose(names, ev)
        except InputError as exc:  # (a tiny split without right or without wrong detections)
            print(f"no verification probability fitted on {label} val: {exc}")
            continue
        chosen[label] = model
        for target, tev in test.items():
            rows.append(probability.measure(model, tev, rule[target]))
            if tev.held.any():
                rows.append(probability.measure(model, tev, rule[target], held_only=True))
    if source not in chosen:
        return ProbabilityTransfer(source, {}, rows)
    shipped = chosen[source]
    made_by = (
        f"flowverify demo --preset {config.preset} --shift {config.shift or 'none'}: a logistic "
        f"combiner of {', '.join(names)} fitted on the {source} val split without its "
        f"{probability.HELD_OUT} images; operating point {probability.OPERATING_POINT:g} "
        "(OUT/probability.json, copied here)"
    )
    shipped = replace(shipped, made_by=made_by)
    write_json_atomic(out / "probability.json", shipped.to_json(), indent=2)
    return ProbabilityTransfer(source, shipped.to_json(), rows)


def _shipped_rule(evaluator: CocoEvaluator, tables: dict):
    """``(passed, re-ranked scores)`` of the shipped pass rule (thresholds, one per image) on a
    split's score tables, for comparison with the probability."""
    config = VerifyConfig.shipped_pass_rule()
    thresholds = {t: x for t in tables if (x := config.threshold(t)) is not None}
    passed = rule_passes(evaluator, _criteria(tables, thresholds), config.one_per_image)
    return passed, rerank_scores(evaluator.dets.scores, passed)


def _shipped(config: ExperimentConfig, thresholds: dict, tuned_on) -> dict:
    """The verify settings file shipped as the default (``verify/weights/default_config.json``):
    the verification probability, and the pass rule's thresholds tuned on ``tuned_on``."""
    weights = sorted(set(config.flow_weights.values()))
    return {
        "config": {
            "decision": Absolute.name,
            "weights": weights[0] if len(weights) == 1 else None,
            "refine_top_k": config.refine_top_k,
            "rival_refine_top_k": config.rival_refine_top_k,
            "viewpoint_top_k": config.viewpoint_top_k,
            "rival_top_k": config.rival_top_k,
            "one_per_image": PLUS_UNIQUE,
            "decisions": {
                Absolute.name: {"combiner": SHIPPED_NAME, "claim_combiner": SHIPPED_NAME}
            },
        },
        "pass_rule": {"decision": "paper", "thresholds": thresholds},
        "pass_rule_matchers": [m for m, s in MATCHERS.items() if HEAD not in s.provides],
        "made_by": (
            f"flowverify demo --preset {config.preset}: {Absolute.name} decides (its combiners: "
            "benchmarks/fit_absolute.py on the val halves); the pass rule's thresholds are "
            f"FlowVerify+'s, tuned on the val splits of every family together "
            f"({', '.join(tuned_on)}; objective mAP, coordinate search), and decide for the "
            "matchers that do not score what the probability reads"
        ),
    }


def _viewpoint_tradeoff(config, verifier, bench, test, ev_test, thresholds) -> list[ViewpointRow]:
    """FlowVerify with fewer template viewpoints (paper Table 2): accuracy from the score
    columns of those viewpoints, time measured by re-verifying a sample of detections with
    FlowVerify's own rule (the paper's tests, thresholds tuned on val) in verdict mode, what
    ``verify --config`` with that rule costs; score mode would also time FlowVerify+'s tests
    and FRival's rival passes."""
    rule = thresholds["FlowVerify"]
    # the paper's tests (a test outside the rule: None)
    in_paper = paper_checks()
    paper = {t: rule.get(t) for t in verifier.tests if t in in_paper}
    timed = VerifyConfig.from_dict({"thresholds": paper}, verifier.config)
    verifier = verifier.variant(timed, all_scores=False)
    tables = test.verified["FlowVerify"].tables
    available = max(t.num_viewpoints for t in tables.values())
    counts = sorted({min(v, available) for v in config.viewpoints})
    rng = np.random.default_rng(config.seed)
    n = len(test.dets)
    sample = rng.choice(n, min(config.timing_detections, n), replace=False) if n else []
    dets_per_image = n / max(len(set(test.dets.image_ids)), 1)
    jobs = _timing_jobs(verifier, bench, test, sample)
    rows = []
    for v in counts:
        idx = viewpoint_subset(available, v)
        sub = {k: stages.subset_table(t, idx) for k, t in tables.items()}
        result = evaluate_criteria(ev_test, _criteria(sub, thresholds["FlowVerify"]))
        per_det = _time_verify(config, verifier.subset(v), jobs)
        seconds = test.seconds + per_det * dets_per_image
        rows.append(ViewpointRow(v, result.map, result.max_precision, per_det, seconds))
    return rows


def _timing_jobs(verifier, bench, test, sample) -> list:
    """The timing sample's ``(image, one detection)`` pairs, read once, with every viewpoint's
    templates of their objects (and FRival's rivals, when ``verifier``'s rule has FRival)
    prepared, outside the timing."""
    dets = test.dets
    paths = {img["id"]: bench / img["file_name"] for img in test.gt.dataset["images"]}
    jobs = [(read_image(paths[dets.image_ids[i]]), dets.select([i])) for i in sample]
    verifier.prepare({int(one.category_ids[0]) for _, one in jobs})
    return jobs


def _time_verify(config, sub, jobs) -> float:
    """Seconds per detection of ``sub`` (a :meth:`Verifier.subset` of the prepared verifier:
    its templates are shared, not prepared again) on the timing jobs."""
    import torch

    torch.set_num_threads(config.jobs)
    t0 = time.perf_counter()
    for image, one in jobs:
        sub.verify(image, one)
    return (time.perf_counter() - t0) / max(len(jobs), 1)


def _qualitative(
    config, verifier, family, bench, test, flags, passed, figures: Path
) -> dict[str, Panel]:
    """Panels of the paper's Figures 4-8 (FlowVerify's view of each detection)."""
    dets = test.dets
    tp = flags.tp & flags.evaluated
    fp = flags.evaluated & ~flags.tp & ~flags.ignored
    flow, sift = passed["FlowVerify"], passed["SIFTVerify"]
    order = np.argsort(-dets.scores, kind="stable")
    picks = {
        "false_positives_rejected": fp & ~flow,
        "true_positives_kept": tp & flow,
        "sift_failures_flowverify_handles": (tp & flow & ~sift) | (fp & ~flow & sift),
        "flowverify_failures": (fp & flow) | (tp & ~flow),
    }
    verifier = verifier.variant()
    verifier.keep_matches = True
    paths = image_paths_from_coco({"images": test.gt.dataset["images"]}, bench)
    out = {}
    for name, mask in picks.items():
        ids = [str(dets.ids[i]) for i in order if mask[i]][: config.panels]
        figure = None
        if ids:
            path = figures / f"{stages.family_label(family, config.shift)}_{name}.png"
            write_sheet(verifier, dets, paths, ids, path)
            figure = f"figures/{path.name}"
        out[name] = Panel(int(mask.sum()), figure)
    return out


def run_experiment(config: ExperimentConfig, out: str | Path, data: str | Path) -> ExperimentResult:
    """Run every family; write ``summary.json`` and ``report.md`` under ``out``."""
    out, data = Path(out), Path(data)
    t0 = time.perf_counter()
    families, tuning = {}, {}
    for shift in config.shifts():
        variant = replace(config, shift=shift)
        for family in config.families:
            label = stages.family_label(family, shift)
            families[label], tuning[label] = run_family(variant, family, out, data)
    transfer = _transfer(config, tuning, out)
    probability = _probability(config, tuning, out)
    real = real_section(config.real_top_k, config.jobs, out, data, config.detector_precision)
    wall = time.perf_counter() - t0
    result = ExperimentResult(
        config.to_json(),
        families,
        transfer,
        wall,
        memory.peak_mb(),
        run_versions(config.detector_precision),
        probability,
        real,
    )
    write_json_atomic(out / "summary.json", result.to_json(), indent=2)
    write_report(result, out / "report.md")
    return result
