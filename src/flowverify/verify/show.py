"""The paper's appendix figure for one detection: best-viewpoint template beside the crop, 20
random correspondence lines, ``score / threshold`` of each test and PASS or FAIL."""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np

from flowverify.errors import InputError
from flowverify.formats.atomic import write_bytes_atomic
from flowverify.formats.coco import Detections
from flowverify.io import read_image
from flowverify.verify.objects import EnrolledObject
from flowverify.verify.verdict import Verdict
from flowverify.verify.verifier import Verifier

PANEL = 256


def draw_verdict(
    obj: EnrolledObject, verdict: Verdict, thresholds: dict[str, float], title: str, seed: int = 0
) -> np.ndarray:
    """RGB panel ``[H x 512 x 3]`` for a verdict made with ``keep_matches=True``."""
    canvas = np.full((PANEL + 24 + 18 * (len(thresholds) + 1), 2 * PANEL, 3), 255, np.uint8)
    if verdict.best_viewpoint >= 0 and verdict.crop is not None:
        _draw_pair(canvas, obj.images[verdict.best_viewpoint], verdict, seed)
    verdict_text = "PASS" if verdict.passed else "FAIL"
    colour = (0, 140, 0) if verdict.passed else (200, 0, 0)
    _text(canvas, f"{title}  {verdict_text}", (4, 17), 0.5, colour)
    y = PANEL + 24 + 16
    for test, thr in thresholds.items():
        vals = verdict.scores.get(test, [])
        value = (
            vals[verdict.best_viewpoint] if vals and verdict.best_viewpoint >= 0 else float("nan")
        )
        colour = (0, 120, 0) if value > thr else (200, 0, 0)
        _text(canvas, f"{test}: {value:.3f} / {thr:g}", (4, y), 0.45, colour)
        y += 18
    if verdict.reasons and not verdict.passed:
        _text(canvas, "; ".join(verdict.reasons)[:80], (4, y), 0.38, (90, 90, 90))
    return canvas


def _draw_pair(canvas: np.ndarray, template: np.ndarray, verdict: Verdict, seed: int) -> None:
    """The best viewpoint's template and the crop side by side below the title, with up to 20
    of the correspondences (a seeded random choice, each in a random colour)."""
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


def _text(canvas: np.ndarray, text: str, origin: tuple, scale: float, colour: tuple) -> None:
    cv2.putText(canvas, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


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
) -> tuple[Path, list[str]]:
    """Verify the detections ``ids`` (their images' other detections as far as their verdicts
    depend on them: SimObj, one instance per image) and write one panel per detection, stacked,
    as a PNG; return its path and why each detection that could not be verified (its box
    outside or too small for its image) was left out. None drawable: InputError, nothing written."""
    panels, left_out = [], []
    for det_id, i in zip(ids, detection_rows(dets, ids), strict=True):
        obj = verifier.objects.get(int(dets.category_ids[i]))
        if obj is None:
            raise InputError(
                f"detection {det_id}: unknown object id {int(dets.category_ids[i])}", dets.path
            )
        same = [j for j, img in enumerate(dets.image_ids) if img == dets.image_ids[i]]
        image = read_image(image_paths[dets.image_ids[i]])
        verdict = verifier.verdict(image, dets.select(same), same.index(i))
        if not verdict.verified:
            left_out.append(f"detection {det_id}: {verdict.reasons[0]}")
            continue
        panels.append(draw_verdict(obj, verdict, verifier.thresholds, f"det {det_id}: {obj.name}"))
    if not panels:
        raise InputError(f"nothing to draw: {'; '.join(left_out)}", dets.path)
    width = max(p.shape[1] for p in panels)
    sheet = np.concatenate(
        [np.pad(p, ((0, 4), (0, width - p.shape[1]), (0, 0)), constant_values=255) for p in panels]
    )
    _, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return write_bytes_atomic(out, buf.tobytes()), left_out


ACCEPTED_RGB = (0, 160, 60)
REFUSED_RGB = (215, 40, 40)
PICTURE_SIDES = (800, 1280)  # pixels: the longer side of a drawn photo (labels stay legible)


def _dashed_rect(img: np.ndarray, p: tuple, q: tuple, colour, thickness: int, dash: int) -> None:
    """A rectangle of dashes ``dash`` pixels long (OpenCV draws solid lines only); corners
    outside the picture are moved to its edge."""
    h, w = img.shape[:2]
    (x0, x1), (y0, y1) = np.clip([p[0], q[0]], -1, w), np.clip([p[1], q[1]], -1, h)
    corners = np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)], float)
    for a, b in itertools.pairwise(corners):
        length = max(1.0, float(np.abs(b - a).max()))
        for s in np.arange(0.0, length, 2 * dash):
            u = a + (b - a) * (s / length)
            v = a + (b - a) * (min(s + dash, length) / length)
            cv2.line(
                img, tuple(u.astype(int)), tuple(v.astype(int)), colour, thickness, cv2.LINE_AA
            )


def _label(
    img: np.ndarray, text: str, corner: tuple, colour, scale: float, placed: list | None = None
) -> None:
    """``text`` in white on a band of ``colour`` above ``corner`` (below it at the top edge);
    ``placed``: the bands drawn so far ``(x0, y0, x1, y1)``, which this one is moved down to
    clear (and is added to)."""
    thick = max(1, round(scale * 2))
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    x = int(np.clip(corner[0], 0, max(0, img.shape[1] - w - 4)))
    y = corner[1] - 4 if corner[1] - h - base - 4 >= 0 else corner[1] + h + base + 4
    placed = [] if placed is None else placed
    for _ in range(len(placed)):  # each step clears one band; the bands are finite
        band = (x, y - h - base, x + w + 4, y + base // 2)
        hit = next((b for b in placed if _overlap(band, b)), None)
        if hit is None:
            break
        y = hit[3] + h + base + 1
    placed.append((x, y - h - base, x + w + 4, y + base // 2))
    cv2.rectangle(img, (x, y - h - base), (x + w + 4, y + base // 2), colour, -1)
    cv2.putText(
        img,
        text,
        (x + 2, y - base // 2),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        (255, 255, 255),
        thick,
        cv2.LINE_AA,
    )


def _overlap(a: tuple, b: tuple) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def evidence_label(record: dict) -> str:
    """What an accepted detection is shown with: its probability (when the verification
    probability decided) and the detector's score."""
    p = record.get("probability")
    detector = f"detector {record['detector_score']:.2f}"
    return detector if p is None else f"p {p:.2f}, {detector}"


def draw_found(
    image: np.ndarray, records: list[dict], names: dict, refused_shown: int
) -> np.ndarray:
    """RGB picture of one photo's verified detections (``verified.json`` records of that image;
    ``names``: ``{category_id: name}``), its longer side in :data:`PICTURE_SIDES`: the
    accepted in a solid green box labelled ``ACCEPTED <object> (p <probability>, detector
    <score>)`` (:func:`evidence_label`), the
    ``refused_shown`` refused of highest detector score in a dashed red box labelled
    ``REFUSED <object>: <first reason>``."""
    longest = max(image.shape[:2])
    scale = float(np.clip(longest, *PICTURE_SIDES)) / longest
    shrink = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    img = cv2.resize(image, None, fx=scale, fy=scale, interpolation=shrink)
    side = max(img.shape[:2])
    thick, font = max(2, side // 320), max(0.4, side / 1600)
    refused = sorted(
        (r for r in records if not r["passed"] and not r.get("duplicate")),
        key=lambda r: -r["detector_score"],
    )
    accepted = [r for r in records if r["passed"]]
    placed: list = []  # the labels' bands, so that none covers another
    for r in [*refused[:refused_shown], *accepted]:
        x, y, w, h = (v * scale for v in r["bbox"])
        p, q = (round(x), round(y)), (round(x + w), round(y + h))
        name = names.get(r["category_id"], str(r["category_id"]))
        if r["passed"]:
            cv2.rectangle(img, p, q, ACCEPTED_RGB, 2 * thick, cv2.LINE_AA)
            _label(img, f"ACCEPTED {name} ({evidence_label(r)})", p, ACCEPTED_RGB, font, placed)
        else:
            _dashed_rect(img, p, q, REFUSED_RGB, thick, 4 * thick)
            reason = r["failed_tests"][0] if r["failed_tests"] else "refused"
            _label(img, f"REFUSED {name}: {reason}"[:70], p, REFUSED_RGB, font * 0.8, placed)
    return img
