"""Verify a whole results file: images in parallel (fork), one verdict per detection.

Unreadable images do not stop the run: their detections get the verdict "failed" with the
reason, and the image is listed in ``skipped``.
"""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path

import numpy as np

from flowverify import formats  # the package: a test may stand in for its names
from flowverify.errors import InputError
from flowverify.formats.coco import Detections
from flowverify.formats.outputs import staged_dir
from flowverify.io import read_image
from flowverify.progress import bar
from flowverify.rule import duplicate_ranked, rerank_scores
from flowverify.verify.verdict import Verdict
from flowverify.verify.verifier import Verifier

_STATE: dict = {}


def _prepare(category_ids: list[int]) -> dict:
    return _STATE["verifier"].prepared(category_ids)


def _prepare_shared(verifier: Verifier, dets: Detections, jobs: int) -> None:
    """Prepare the run's templates in ``jobs`` processes, each a share, and keep them in
    ``verifier``: the verifying processes, forked after, start with every template prepared
    once, instead of each preparing all of them (FRival's rivals are chosen from every enrolled
    object). Each template is prepared in a one-thread process, as it would be in the verifying
    processes: the same numbers."""
    todo = verifier.to_prepare(set(dets.category_ids.tolist()))
    shares = [todo[i::jobs] for i in range(jobs) if todo[i::jobs]]
    if len(shares) < 2:
        return
    with mp.get_context("fork").Pool(len(shares)) as pool:
        for prepared in pool.map(_prepare, shares, chunksize=1):
            verifier.adopt(prepared)


def _verify_image(job: tuple) -> tuple:
    image_id, path, indices = job
    verifier: Verifier = _STATE["verifier"]
    dets: Detections = _STATE["dets"]
    try:
        image = read_image(path)
    except InputError as exc:
        return image_id, indices, None, str(exc)
    return image_id, indices, verifier.verify(image, dets.select(indices)), ""


def verify_detections(
    verifier: Verifier, dets: Detections, image_paths: dict, jobs: int = 1, progress: bool = True
) -> tuple[list[Verdict], list[tuple]]:
    """Verdicts aligned with ``dets`` and the skipped images ``[(image_id, reason)]``."""
    by_image = dets.by_image()
    missing = [img for img in by_image if img not in image_paths]
    if missing:
        raise InputError(
            f"{len(missing)} detection image ids are not in the images file, e.g. {missing[:3]}"
        )
    work = [(img, str(image_paths[img]), idx) for img, idx in by_image.items()]
    verdicts: list = [None] * len(dets)
    skipped = []
    _STATE.update(verifier=verifier, dets=dets)
    try:
        if jobs > 1 and len(work) > 1:
            import torch
            from threadpoolctl import threadpool_limits

            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:  # one thread per process, torch's and NumPy's BLAS (the workers inherit it)
                with threadpool_limits(1, "blas"):
                    _prepare_shared(verifier, dets, jobs)
                    with mp.get_context("fork").Pool(jobs) as pool:
                        results = pool.imap(_verify_image, work, chunksize=1)
                        outputs = _collect(results, len(work), progress)
            finally:
                torch.set_num_threads(threads)
        else:
            outputs = _collect(map(_verify_image, work), len(work), progress)
    finally:
        _STATE.clear()
    for image_id, indices, image_verdicts, reason in outputs:
        if image_verdicts is None:
            skipped.append((image_id, reason))
            unseen = 0.0 if verifier.decision.gives_probability else None  # (its probability)
            image_verdicts = [Verdict({}, -1, False, [reason], probability=unseen) for _ in indices]
        for i, v in zip(indices, image_verdicts, strict=True):
            verdicts[i] = v
    return verdicts, skipped


def unverified_note(verdicts: list[Verdict]) -> tuple[bool, str]:
    """``(none verified, note)``: the note says how many detections could not be verified and
    why, with the first one's reason ("" when every detection was verified). A batch command
    writes the verdicts of the others, says so and exits non-zero."""
    bad = [v for v in verdicts if not v.verified]
    if not bad:
        return False, ""
    reason = next((v.reasons[0] for v in bad if v.reasons), "no reason given")
    if len(bad) == len(verdicts):
        return True, f"none of the {len(bad)} detections could be verified (e.g. {reason})"
    return False, f"{len(bad)} of {len(verdicts)} detections could not be verified (e.g. {reason})"


def _collect(results, total: int, progress: bool) -> list:
    return list(bar(results, total=total, desc="verify", unit="images", enabled=progress))


def score_matrix(verdicts: list[Verdict], test: str) -> np.ndarray:
    """``[N x Vmax]`` scores of one test; viewpoints an object lacks, and unverifiable detections, are 0."""
    width = max([len(v.scores.get(test, [])) for v in verdicts] + [1])
    out = np.zeros((len(verdicts), width))
    for i, v in enumerate(verdicts):
        row = v.scores.get(test, [])
        out[i, : len(row)] = row
    return out


def image_paths_from_coco(images_json: dict, root: str | Path) -> dict:
    """``{image_id: path}`` from a COCO file's ``images`` (``id``, ``file_name``)."""
    return {img["id"]: Path(root) / img["file_name"] for img in images_json.get("images", [])}


def write_outputs(
    out_dir: str | Path, dets: Detections, verdicts: list[Verdict], tests, settings: dict
) -> int:
    """Write one score file per test, ``verified.json`` (re-ranked results with ``passed``,
    ``best_viewpoint``, ``failed_tests``) and ``config.json``; return how many passed.

    The folder is written as a whole (:func:`flowverify.formats.outputs.staged_dir`): after a
    re-run it holds this run's files only (no score file of an earlier run's matcher), and an
    interrupted write leaves the previous folder as it was."""
    records = verified_records(dets, verdicts)
    with staged_dir(out_dir) as out:
        for test in tests:
            formats.write_scores(out / f"{test}.json", dets, score_matrix(verdicts, test))
        formats.write_json_atomic(out / "verified.json", records)
        formats.write_json_atomic(out / "config.json", settings, indent=2)
    return sum(r["passed"] for r in records)


def verification_scores(dets: Detections, verdicts: list[Verdict]) -> np.ndarray:
    """``[N]`` what the detections rank by after verification: each one's probability of being
    right when a combiner decided (a detection it never saw, on an unreadable image, gets 0),
    else the passed above the failed (:func:`~flowverify.rule.rerank_scores`)."""
    if any(v.probability is not None for v in verdicts):
        p = np.array([v.probability or 0.0 for v in verdicts], dtype=np.float64)
        return duplicate_ranked(p, [v.duplicate for v in verdicts])
    return rerank_scores(dets.scores, np.array([v.passed for v in verdicts], dtype=bool))


def verified_records(dets: Detections, verdicts: list[Verdict]) -> list[dict]:
    """``verified.json``'s records: the detections re-ranked (``score``:
    :func:`verification_scores`) with ``detector_score``, ``passed``, ``best_viewpoint``,
    ``failed_tests`` (the reasons of a failed verdict), ``probability`` (the verification
    probability; null when the pass rule of thresholds decided) and ``duplicate`` (another box
    of its object in its photo is more probable: it ranks after the boxes that are not)."""
    passed = np.array([v.passed for v in verdicts], dtype=bool)
    return dets.to_records(
        score=verification_scores(dets, verdicts),
        detector_score=[r.get("detector_score", r["score"]) for r in dets.records],
        passed=passed.tolist(),
        best_viewpoint=[v.best_viewpoint for v in verdicts],
        failed_tests=[v.reasons for v in verdicts],
        probability=[v.probability for v in verdicts],
        duplicate=[v.duplicate for v in verdicts],
    )


def verify_settings(verifier, matcher: str, viewpoints: int | None, all_scores: bool) -> dict:
    """The resolved settings a verify run writes beside its verdicts (``config.json``)."""
    return {
        "matcher": matcher,
        "viewpoints": viewpoints,
        **verifier.config.to_dict(),
        "thresholds": verifier.thresholds,
        "decision_settings": dict(verifier.config.decision_settings()),
        "all_scores": all_scores,
    }
