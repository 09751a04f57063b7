"""The expensive stages of an experiment, each written to disk and reused when its settings
have not changed (so an interrupted run resumes): benchmark, detection, verification."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from flowverify.errors import InputError
from flowverify.evaluate import CocoEvaluator
from flowverify.evaluate.search import Problem
from flowverify.experiments.config import ExperimentConfig
from flowverify.formats import (
    Detections,
    GroundTruth,
    load_detections,
    load_ground_truth,
    load_templates,
)
from flowverify.formats.atomic import read_json, write_json_atomic
from flowverify.formats.scores import ScoreTable, load_scores, write_scores
from flowverify.progress import SplitBars
from flowverify.scenes import family as bench_family  # the module: a test may replace its names
from flowverify.verify import batch, verifier  # the modules: a test may stand in for their names
from flowverify.verify import objects as enrolled
from flowverify.verify.checks import SCORE_REVISION, all_checks
from flowverify.verify.checks.spec import RIVALS
from flowverify.verify.config import VerifyConfig
from flowverify.verify.registry import matcher_spec, verifier_tests

# the settings of the rivals' passes: a change of them scores only the checks that read those again
RIVAL_PASSES = ("rival_refine_top_k", "rival_top_k", "negative_rivals")


def only_rivals_differ(saved: dict, now: dict) -> bool:
    """Whether two stages' settings differ, and only in the rivals' passes (:data:`RIVAL_PASSES`)."""
    differ = {k for k in {*saved, *now} if saved.get(k) != now.get(k)}
    return bool(differ) and differ <= set(RIVAL_PASSES)


def rival_checks(tests) -> list[str]:
    """Those of ``tests`` that read the rivals' passes."""
    checks = all_checks()
    return [t for t in tests if RIVALS in checks[t].needs]


def score_checks(
    config: VerifyConfig, objects, names, dets, paths, folder: Path, jobs: int, weights=None
):
    """Score the FlowVerify checks ``names`` on every viewpoint of every detection with the
    matcher settings of ``config``, and write their score files into ``folder`` (the others
    untouched): the paper decision with only their thresholds, in verdict mode (every viewpoint
    of a batched check is scored)."""
    if not all(all_checks()[t].batch for t in names):
        raise InputError(f"{names}: a check scored a viewpoint at a time needs a new stage")
    rule = {t: (0.0 if t in names else None) for t in all_checks()}
    layer = {"decision": "paper", "thresholds": rule, "one_per_image": False}
    vconfig = VerifyConfig.from_dict(layer, config)
    v = verifier.Verifier(objects, "flowmatchnet", vconfig, weights=weights)
    verdicts, skipped = batch.verify_detections(v, dets, paths, jobs=jobs)
    if skipped:
        raise InputError(f"{len(skipped)} photos could not be verified: {skipped[:2]}")
    for t in names:
        write_scores(folder / f"{t}.json", dets, batch.score_matrix(verdicts, t))


@dataclass
class Verified:
    """One verifier's score tables on a split (by test name, aligned with the detections)."""

    tables: dict[str, ScoreTable]
    seconds: float  # per image


@dataclass
class Split:
    """A split's detections and what each verifier made of them (``verified`` by label)."""

    dets: Detections
    gt: GroundTruth
    seconds: float  # detection, per image
    objects: dict = field(default_factory=dict)
    verified: dict[str, Verified] = field(default_factory=dict)


def _fresh(stamp_path: Path, stamp: dict) -> bool:
    return stamp_path.exists() and read_json(stamp_path).get("stamp") == stamp


def family_label(family: str, shift: str | None) -> str:
    """A family variant's name in the report and its folder: ``eth80``, ``eth80-shifted``."""
    return family if shift is None else f"{family}-shifted"


def parse_label(label: str) -> tuple[str, str | None]:
    """``(family, shift)`` of a :func:`family_label`."""
    family, shifted, _ = label.partition("-shifted")
    return family, "realistic" if shifted else None


def bench_dir(family: str, config: ExperimentConfig, root: Path) -> Path:
    """Where :func:`ensure_bench` keeps the family's benchmark under ``root``."""
    return root / f"{family}-{config.preset}{'-' + config.shift if config.shift else ''}"


def ensure_bench(family: str, config: ExperimentConfig, root: Path, data: Path) -> Path:
    """The family's benchmark (val and test splits) under ``root``, generated when missing."""
    out = bench_dir(family, config, root)
    summary = out / "summary.json"
    want = {"family": family, "preset": config.preset, "seed": config.seed, "shift": config.shift}
    if summary.exists() and all(read_json(summary).get(k) == v for k, v in want.items()):
        if all((out / s / "gt.json").exists() for s in ("val", "test")):
            return out

    progress = SplitBars(f"benchmark {family}")
    bench_family.generate_family(
        family, data, out, config.preset, config.seed, progress, ("val", "test"), shift=config.shift
    )
    return out


def detector_record(
    scales: tuple | None = None, weights: str | None = None, precision: str = "auto"
) -> dict:
    """What a stage records of its detector: its scene passes, weights (None: defaults) and
    the dtype of its similarity products (``precision`` resolved on this machine)."""
    # lazy: the detector loads torch, too heavy for `flowverify --help`
    from flowverify.detect import DEFAULT_WEIGHTS, SCENE_SCALES
    from flowverify.detect.model import similarity_name

    return {
        "scales": list(scales or SCENE_SCALES),
        "weights": weights or DEFAULT_WEIGHTS,
        "similarity": similarity_name(precision),
    }


def detect_split(config: ExperimentConfig, bench: Path, split: str, out: Path, objects) -> Split:
    """Run the detector on a split (top_k per image)."""
    dets_path = out / "detections.json"
    stamp_path = out / "detect_timing.json"
    # the detector's scene passes, weights and similarity dtype, its top k and the benchmark
    record = detector_record(weights=config.detector_weights, precision=config.detector_precision)
    stamp = {**record, "top_k": config.top_k}
    stamp["bench"] = str(bench)
    gt_path = bench / split / "gt.json"
    if not _fresh(stamp_path, stamp):
        import torch

        from flowverify.detect.api import Detector
        from flowverify.detect.batch import detect_images

        torch.set_num_threads(config.jobs)
        detector = Detector.from_pretrained(
            config.detector_weights, top_k=config.top_k, precision=config.detector_precision
        )
        detector.enroll(objects)
        images = read_json(gt_path)["images"]
        print(f"detect {bench.name} {split}: {len(images)} images, {len(objects)} objects")
        records, skipped, sec = detect_images(detector, images, bench)
        if skipped:
            raise RuntimeError(f"detection skipped images: {skipped[:3]}")
        write_json_atomic(dets_path, records)
        write_json_atomic(stamp_path, {"stamp": stamp, "seconds_per_image": sec})
    gt = load_ground_truth(gt_path)
    seconds = read_json(stamp_path)["seconds_per_image"]
    return Split(load_detections(dets_path, gt), gt, seconds, objects)


def verify_split(
    config: ExperimentConfig,
    family: str,
    split: str,
    matcher: str,
    objects,
    dets,
    bench: Path,
    out: Path,
) -> Verified:
    """Verify every detection with one matcher (score files reused when fresh)."""
    # lazy: match.head loads torch, too heavy for `flowverify --help`
    from flowverify.match.head import head_for

    weights = _weights(config, family, matcher)
    has_head = weights is not None and head_for(weights) is not None
    tests = verifier_tests(matcher, has_head)
    stamp = {
        "tests": list(tests),
        "matcher": matcher,
        "weights": weights,
        "refine_top_k": config.refine_top_k,
        "rival_refine_top_k": config.rival_refine_top_k,
        # (named only when set: a stage scored before these settings existed stays fresh)
        **{k: getattr(config, k) for k in ("viewpoint_top_k", "rival_top_k") if getattr(config, k)},
        "detections": len(dets),
        "detections_sha256": detections_digest(dets),  # the same count of other boxes is stale
        "top_k": config.top_k,
        "revision": SCORE_REVISION,
    }
    stamp_path = out / "verify_timing.json"
    saved = read_json(stamp_path)["stamp"] if stamp_path.exists() else None
    paths = batch.image_paths_from_coco(
        {"images": read_json(bench / split / "gt.json")["images"]}, bench
    )
    if saved is not None and only_rivals_differ(saved, stamp) and matcher == "flowmatchnet":
        names = rival_checks(tests)  # (the seconds per image stay the whole stage's)
        print(f"verify {family} {split}: {names} of {len(dets)} detections again (rival passes)")
        score_checks(verify_config(config), objects, names, dets, paths, out, config.jobs, weights)
        write_json_atomic(out / "config.json", {"matcher": matcher, **stamp}, indent=2)
        write_json_atomic(stamp_path, {**read_json(stamp_path), "stamp": stamp})
    elif saved != stamp:
        verifier = make_verifier(config, family, matcher, objects)
        print(f"verify {family} {split} with {matcher}: {len(dets)} detections")
        t0 = time.perf_counter()
        verdicts, skipped = batch.verify_detections(verifier, dets, paths, jobs=config.jobs)
        wall = time.perf_counter() - t0
        if skipped:
            raise RuntimeError(f"verification skipped images: {skipped[:3]}")
        none_verified, note = batch.unverified_note(verdicts)
        if none_verified:  # its scores would be tuned and reported as if they were measured
            raise InputError(f"{family} {split}, {matcher}: {note}", str(bench / split))
        batch.write_outputs(out, dets, verdicts, tests, {"matcher": matcher, **stamp})
        images = len(set(dets.image_ids))
        write_json_atomic(
            stamp_path, {"stamp": stamp, "seconds_per_image": wall / max(images, 1), "wall": wall}
        )
    tables = {t: load_scores(out / f"{t}.json", dets, t) for t in tests}
    return Verified(tables, read_json(stamp_path)["seconds_per_image"])


def detections_digest(dets) -> str:
    """A digest of what verification reads of detections: per detection its image, object,
    box and score, in order."""
    import hashlib

    h = hashlib.sha256()
    h.update(repr([str(i) for i in dets.image_ids]).encode())
    for array in (dets.category_ids, dets.boxes_xywh, dets.scores):
        h.update(np.ascontiguousarray(np.asarray(array, np.float64)).tobytes())
    return h.hexdigest()[:16]


def _weights(config: ExperimentConfig, family: str, matcher: str) -> str | None:
    """The run's weights for a matcher with learned weights (``flow_weights`` per family)."""
    return config.flow_weights.get(family) if matcher_spec(matcher).default_weights else None


def verify_config(config: ExperimentConfig) -> VerifyConfig:
    """The matcher settings of an experiment's verification (it scores; nothing decides)."""
    return VerifyConfig(
        refine_top_k=config.refine_top_k,
        rival_refine_top_k=config.rival_refine_top_k,
        viewpoint_top_k=config.viewpoint_top_k,
        rival_top_k=config.rival_top_k,
        seed=config.seed,
    )


def make_verifier(config: ExperimentConfig, family: str, matcher: str, objects, **kwargs):
    weights = _weights(config, family, matcher)
    kwargs.setdefault("all_scores", True)  # score mode: tuning needs every score
    return verifier.Verifier(objects, matcher, verify_config(config), weights=weights, **kwargs)


def load_split_objects(bench: Path, split: str, viewpoints: int | None = None) -> dict:
    return enrolled.load_objects(load_templates(bench / f"objects_{split}.json"), bench, viewpoints)


def subset_table(table: ScoreTable, idx: list[int]) -> ScoreTable:
    """The table restricted to viewpoint columns ``idx`` (one-column tables broadcast)."""
    if table.num_viewpoints == 1:
        return table
    return ScoreTable(table.name, table.path, table.values[:, idx])


def demo_problem(config, out: Path, label: str, split: str):
    """A family's split (``label``: ``eth80``, ``eth80-shifted``, ...) from the stages of a
    demo run under ``out`` (``config``: its :class:`ExperimentConfig`), as a search
    :class:`~flowverify.evaluate.search.Problem` with one instance per image (FlowVerify+)."""
    family, shift = parse_label(label)
    config = replace(config, shift=shift)
    bench = bench_dir(family, config, out / "bench")
    objects = load_split_objects(bench, split)
    folder = out / label / split
    d = detect_split(config, bench, split, folder, objects)
    v = verify_split(
        config, family, split, "flowmatchnet", objects, d.dets, bench, folder / "flowmatchnet"
    )
    return Problem(CocoEvaluator(d.gt, d.dets), v.tables, unique=True)  # as FlowVerify+
