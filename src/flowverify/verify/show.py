"""The paper's appendix figure for one detection: best-viewpoint template beside the crop, 20
random correspondence lines, ``score / threshold`` of each test and PASS or FAIL."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from flowverify.errors import InputError
from flowverify.formats.atomic import write_bytes_atomic
from flowverify.formats.coco import Detections
from flowverify.io import read_image
from flowverify.verify.verifier import EnrolledObject, Verdict, Verifier

PANEL = 256


def draw_verdict(
    obj: EnrolledObject, verdict: Verdict, thresholds: dict[str, float], title: str, seed: int = 0
) -> np.ndarray:
    """RGB panel ``[H x 512 x 3]`` for a verdict made with ``keep_matches=True``."""
    canvas = np.full((PANEL + 24 + 18 * (len(thresholds) + 1), 2 * PANEL, 3), 255, np.uint8)
    if verdict.best_viewpoint >= 0 and verdict.crop is not None:
        template = obj.images[verdict.best_viewpoint]
        ts = PANEL / max(template.shape[:2])
        cs = PANEL / max(verdict.crop.shape[:2])
        t_img = cv2.resize(template, None, fx=ts, fy=ts)
        c_img = cv2.resize(verdict.crop, None, fx=cs, fy=cs)
        canvas[24 : 24 + t_img.shape[0], : t_img.shape[1]] = t_img
        canvas[24 : 24 + c_img.shape[0], PANEL : PANEL + c_img.shape[1]] = c_img
        if verdict.matches is not None and len(verdict.matches[0]):
            a, b = verdict.matches
            rng = np.random.default_rng(seed)
            for k in rng.choice(len(a), min(20, len(a)), replace=False):
                p = (int(a[k, 0] * ts), int(a[k, 1] * ts) + 24)
                q = (int(b[k, 0] * cs) + PANEL, int(b[k, 1] * cs) + 24)
                colour = tuple(int(c) for c in rng.integers(0, 200, 3))
                cv2.line(canvas, p, q, colour, 1, cv2.LINE_AA)
                cv2.circle(canvas, q, 2, colour, -1)
    verdict_text = "PASS" if verdict.passed else "FAIL"
    cv2.putText(
        canvas,
        f"{title}  {verdict_text}",
        (4, 17),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        (0, 140, 0) if verdict.passed else (200, 0, 0),
        1,
        cv2.LINE_AA,
    )
    y = PANEL + 24 + 16
    for test, thr in thresholds.items():
        vals = verdict.scores.get(test, [])
        value = (
            vals[verdict.best_viewpoint] if vals and verdict.best_viewpoint >= 0 else float("nan")
        )
        ok = value > thr
        cv2.putText(
            canvas,
            f"{test}: {value:.3f} / {thr:g}",
            (4, y),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (0, 120, 0) if ok else (200, 0, 0),
            1,
            cv2.LINE_AA,
        )
        y += 18
    if verdict.reasons and not verdict.passed:
        cv2.putText(
            canvas,
            "; ".join(verdict.reasons)[:80],
            (4, y),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.38,
            (90, 90, 90),
            1,
            cv2.LINE_AA,
        )
    return canvas


def detection_rows(dets: Detections, ids: list[str]) -> list[int]:
    """The rows of the detections named on the command line (``"17"`` is id 17, or the string
    id "17" when no int id 17 exists); no id, or an unknown one, raises InputError."""
    if not ids:
        raise InputError("no detection ids given (e.g. --ids 3,17)", dets.path)
    rows = []
    for det_id in ids:
        key = det_id
        if det_id.lstrip("-").isdigit() and len(det_id) < 20 and int(det_id) in dets.index:
            key = int(det_id)
        if key not in dets.index:
            raise InputError(f"no detection with id {det_id!r}", dets.path)
        rows.append(dets.index[key])
    return rows


def write_sheet(
    verifier: Verifier, dets: Detections, image_paths: dict, ids: list[str], out
) -> Path:
    """Verify the detections ``ids`` (their images' other detections as far as their verdicts
    depend on them: SimObj, one instance per image) and write one panel per detection, stacked,
    as a PNG."""
    panels = []
    for det_id, i in zip(ids, detection_rows(dets, ids), strict=True):
        obj = verifier.objects.get(int(dets.category_ids[i]))
        if obj is None:
            raise InputError(
                f"detection {det_id}: unknown object id {int(dets.category_ids[i])}", dets.path
            )
        same = [j for j, img in enumerate(dets.image_ids) if img == dets.image_ids[i]]
        image = read_image(image_paths[dets.image_ids[i]])
        verdict = verifier.verdict(image, dets.select(same), same.index(i))
        panels.append(draw_verdict(obj, verdict, verifier.thresholds, f"det {det_id}: {obj.name}"))
    width = max(p.shape[1] for p in panels)
    sheet = np.concatenate(
        [np.pad(p, ((0, 4), (0, width - p.shape[1]), (0, 0)), constant_values=255) for p in panels]
    )
    _, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return write_bytes_atomic(out, buf.tobytes())
