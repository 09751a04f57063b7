"""One experiment: for each benchmark family, detector -> SIFTVerify and FlowVerify on the val
and test splits, thresholds tuned on val (objective mAP, as in the paper), every figure on test.

Writes ``OUT/summary.json`` (every number, the resolved config, versions), ``OUT/report.md``
and the figures under ``OUT/figures``; the per-family detections and score files stay under
``OUT/<family>/<split>/`` (they feed ``flowverify evaluate / tune / rerank`` directly).
"""

from __future__ import annotations

import platform
import resource
import time
from pathlib import Path

import numpy as np

from flowverify.bench.family import look_alike_groups
from flowverify.evaluate import CocoEvaluator
from flowverify.evaluate.fp_kinds import count_kinds, fp_kinds
from flowverify.evaluate.pr_plot import plot_pr_curves
from flowverify.evaluate.search import Objective, ablation, evaluate_criteria, grid_search
from flowverify.experiments import stages
from flowverify.experiments.config import ExperimentConfig
from flowverify.experiments.report import write_report
from flowverify.formats.atomic import write_json_atomic
from flowverify.verify.registry import MATCHERS
from flowverify.verify.rerank import Criterion, passes
from flowverify.verify.verifier import viewpoint_subset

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


def _figures(result) -> dict:
    return {"map": result.map, "max_precision": result.max_precision}


def _criteria(tables: dict, thresholds: dict) -> list[Criterion]:
    return [Criterion(tables[name], thr) for name, thr in thresholds.items()]


def run_family(config: ExperimentConfig, family: str, out: Path, data: Path) -> dict:
    bench = stages.ensure_bench(family, config, out / "bench", data)
    res: dict = {"bench": str(bench)}
    splits: dict = {}
    for split in ("val", "test"):
        objects = stages.load_split_objects(bench, split)
        folder = out / family / split
        d = stages.detect_split(config, bench, split, folder, objects)
        d["objects"] = objects
        d["verify"] = {
            label: stages.verify_split(
                config, family, split, matcher, objects, d["dets"], bench, folder / matcher
            )
            for label, matcher in methods(config).items()
        }
        splits[split] = d
    val, test = splits["val"], splits["test"]
    ev_val = CocoEvaluator(val["gt"], val["dets"])
    ev_test = CocoEvaluator(test["gt"], test["dets"])

    # Tune every method's thresholds on val (objective mAP), apply them on test.
    thresholds, rows, curves = {}, {}, [("Base detector", ev_test.evaluate())]
    rows["Base detector"] = {**_figures(curves[0][1]), "seconds_per_image": test["seconds"]}
    for label in methods(config):
        tables = val["verify"][label]["tables"]
        names = list(tables)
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
            ev_test, _criteria(test["verify"][label]["tables"], thresholds[label])
        )
        curves.append((label, result))
        rows[label] = {
            **_figures(result),
            "val_map": best["map"],
            "seconds_per_image": test["seconds"] + test["verify"][label]["seconds"],
        }
    res["table1"] = rows
    res["thresholds"] = thresholds
    figures = out / "figures"
    plot_pr_curves(curves, figures / f"pr_{family}.png", f"{family} test split ({config.preset})")
    res["pr_figure"] = f"figures/pr_{family}.png"

    flags = ev_test.match()
    passed = {
        label: passes(_criteria(test["verify"][label]["tables"], thresholds[label]))
        for label in methods(config)
    }
    res["pass_rates"] = _pass_rates(test, thresholds, flags)
    kinds = fp_kinds(
        test["gt"], test["dets"], flags, look_alike_groups(bench / "objects_test.json")
    )
    res["false_positives"] = _fp_table(test["dets"], kinds, passed)
    res["ablation"] = [
        {"method": name, **_figures(r)}
        for name, r in ablation(
            ev_test,
            _criteria(test["verify"]["FlowVerify"]["tables"], thresholds["FlowVerify"]),
            jobs=config.jobs,
        )
    ]
    res["viewpoints"] = _viewpoint_tradeoff(config, family, bench, test, ev_test, thresholds)
    res["qualitative"] = _qualitative(config, family, bench, test, flags, passed, figures)
    res["claims"] = _claims(res)
    return res


def _pass_rates(test: dict, thresholds: dict, flags) -> dict:
    """Share of true and of false positives that pass each test (some viewpoint above its
    threshold), per method: where a verifier loses, this shows which test lets it down."""
    tp = flags.tp & flags.evaluated
    fp = flags.evaluated & ~flags.tp & ~flags.ignored
    out = {}
    for label, thr in thresholds.items():
        tables = test["verify"][label]["tables"]
        rates = {}
        for name, value in thr.items():
            ok = (tables[name].values > value).any(axis=1)
            rates[name] = {
                "threshold": value,
                "true_positives": float(ok[tp].mean()) if tp.any() else None,
                "false_positives": float(ok[fp].mean()) if fp.any() else None,
            }
        out[label] = rates
    return out


def _fp_table(dets, kinds: list, passed: dict) -> dict:
    """False positives by kind among the detector's confident half (score >= its median) and
    how many of them each verifier lets through."""
    confident = dets.scores >= np.median(dets.scores) if len(dets) else np.zeros(0, bool)
    table = {"Base detector": count_kinds(kinds, confident)}
    for label, ok in passed.items():
        table[label] = count_kinds(kinds, confident & ok)
    return {"confident_score": float(np.median(dets.scores)) if len(dets) else None, **table}


def _viewpoint_tradeoff(config, family, bench, test, ev_test, thresholds) -> list[dict]:
    """FlowVerify with fewer template viewpoints (paper Table 2): accuracy from the score
    columns of those viewpoints, time measured by re-verifying a sample of detections."""
    tables = test["verify"]["FlowVerify"]["tables"]
    available = max(t.num_viewpoints for t in tables.values())
    counts = sorted({min(v, available) for v in config.viewpoints})
    rng = np.random.default_rng(config.seed)
    n = len(test["dets"])
    sample = rng.choice(n, min(config.timing_detections, n), replace=False) if n else []
    dets_per_image = n / max(len(set(test["dets"].image_ids)), 1)
    rows = []
    for v in counts:
        idx = viewpoint_subset(available, v)
        sub = {k: stages.subset_table(t, idx) for k, t in tables.items()}
        result = evaluate_criteria(ev_test, _criteria(sub, thresholds["FlowVerify"]))
        per_det = _time_verify(config, family, bench, test, v, sample)
        rows.append(
            {
                "viewpoints": v,
                **_figures(result),
                "verify_seconds_per_detection": per_det,
                "seconds_per_image": test["seconds"] + per_det * dets_per_image,
            }
        )
    return rows


def _time_verify(config, family, bench, test, v, sample) -> float:
    import torch

    from flowverify.io import read_image

    torch.set_num_threads(config.jobs)
    objects = stages.load_split_objects(bench, "test", v)
    verifier = stages.make_verifier(config, family, "flowmatchnet", objects)
    dets = test["dets"]
    paths = {img["id"]: bench / img["file_name"] for img in test["gt"].dataset["images"]}
    jobs = [(read_image(paths[dets.image_ids[i]]), dets.select([i])) for i in sample]
    verifier.prepare({int(one.category_ids[0]) for _, one in jobs})  # cached per object
    t0 = time.perf_counter()
    for image, one in jobs:
        verifier.verify(image, one)
    return (time.perf_counter() - t0) / max(len(jobs), 1)


def _qualitative(config, family, bench, test, flags, passed, figures: Path) -> dict:
    """Panels of the paper's Figures 4-8 (FlowVerify's view of each detection)."""
    from flowverify.verify.batch import image_paths_from_coco
    from flowverify.verify.show import write_sheet

    dets = test["dets"]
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
    verifier = stages.make_verifier(
        config, family, "flowmatchnet", test["objects"], keep_matches=True
    )
    paths = image_paths_from_coco({"images": test["gt"].dataset["images"]}, bench)
    out = {}
    for name, mask in picks.items():
        ids = [str(dets.ids[i]) for i in order if mask[i]][: config.panels]
        entry = {"count": int(mask.sum()), "figure": None}
        if ids:
            path = figures / f"{family}_{name}.png"
            write_sheet(verifier, dets, paths, ids, path)
            entry["figure"] = f"figures/{path.name}"
        out[name] = entry
    return out


def _claims(res: dict) -> list[dict]:
    """The paper's claims, checked on this run's numbers."""
    t = res["table1"]
    base, sift, flow = t["Base detector"], t["SIFTVerify"], t["FlowVerify"]
    vp = res["viewpoints"]
    return [
        {
            "claim": "FlowVerify max precision > SIFTVerify max precision > base max precision",
            "holds": bool(flow["max_precision"] > sift["max_precision"] > base["max_precision"]),
            "numbers": [flow["max_precision"], sift["max_precision"], base["max_precision"]],
        },
        {
            "claim": "FlowVerify mAP >= base detector mAP",
            "holds": bool(flow["map"] >= base["map"]),
            "numbers": [flow["map"], base["map"]],
        },
        {
            "claim": "more viewpoints: higher mAP but slower",
            "holds": bool(
                len(vp) > 1
                and vp[-1]["map"] >= vp[0]["map"]
                and vp[-1]["verify_seconds_per_detection"] > vp[0]["verify_seconds_per_detection"]
            ),
            "numbers": [(r["viewpoints"], r["map"], r["verify_seconds_per_detection"]) for r in vp],
        },
    ]


def _versions() -> dict:
    import cv2
    import torch

    import flowverify

    return {
        "flowverify": flowverify.__version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "machine": platform.machine(),
    }


def peak_memory_mb() -> float:
    """Peak resident memory of this process and of its (forked) children, the larger, MB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024


def run_experiment(config: ExperimentConfig, out: str | Path, data: str | Path) -> dict:
    out, data = Path(out), Path(data)
    t0 = time.perf_counter()
    summary = {"config": config.to_json(), "families": {}}
    for family in config.families:
        summary["families"][family] = run_family(config, family, out, data)
    summary["wall_seconds"] = time.perf_counter() - t0
    summary["peak_memory_mb"] = peak_memory_mb()
    summary["versions"] = _versions()
    write_json_atomic(out / "summary.json", summary, indent=2)
    write_report(summary, out / "report.md")
    return summary
