"""The ``realistic`` shift of both benchmark families: scenes that differ from the enrolment photos
the way real ones do (``bench generate --shift realistic``).

The same objects and splits as the unshifted family; what changes is how each object is enrolled
and how it appears in the scenes. Always on:

* **Narrow enrolment.** Five templates within +-10 degrees of one view (synthetic: azimuths
  c-10 ... c+10 at 20 degrees elevation; eth80: one real view and four near copies of it, turned
  +-6 degrees in the image, scaled 0.93-1.07 and tilted slightly), all with one *enrolment look*
  per object (colour temperature +-0.08, exposure 0.85-1.15, blur sigma 0-0.8 px): the five nearly
  identical photos of another video.
* **Covered views.** A scene shows the object from a view its templates cover within about
  +-30 degrees (synthetic: azimuth c +- 40, elevation 5-45; eth80: the views within 36 degrees of
  the enrolled view, which is itself left out). A view no template shows is the separate case
  ``unseen_view`` below, marked ``iscrowd`` (not a target).
* **JPEG** at quality 40-90 for every scene.

Drawn at a rate (``SHIFTS``; unit: every scene, every pasted object, or every enrolled object),
each recorded in the ground truth: every annotation has ``"shifts": {name: parameter}`` with the
shifts of its scene, its own and its object's enrolment, so a report can measure each on its own.
``bench stats`` prints the table and the rate measured in the generated ground truth.
All randomness comes from the caller's generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from flowverify.errors import InputError
from flowverify.scenes.compose import HEIGHT, WIDTH, background, encode_jpeg, gradient, paste

NAME = "realistic"
VIEWS = 5  # templates per object
LARGE = (0.4, 0.6)  # a large object's longest side, as a share of the image height
OCCLUDER_INDEX = -2  # the owner-map value of an occluding blob (no object)


def check(shift: str | None) -> None:
    """Refuse an unknown shift name (None: the unshifted family)."""
    if shift is not None and shift != NAME:
        raise InputError(f"unknown shift {shift!r:.40}: use {NAME!r} or none")


def summary_key(shift: str | None) -> dict:
    """What a family's ``summary.json`` records of its shift (nothing when unshifted, so the
    unshifted family's bytes are as before)."""
    return {} if shift is None else {"shift": shift}


@dataclass(frozen=True)
class Shift:
    """One kind of shift: drawn for each ``unit`` (``scene``, ``object``: a pasted object,
    ``enrolled``: an enrolled object) with probability ``rate``; ``range`` says what it does."""

    name: str
    group: str
    unit: str
    rate: float
    range: str


SHIFTS = (
    Shift("white_balance", "photometric", "scene", 0.6, "red / blue gains 1 +- 0.12-0.30 (colour temperature), green tint +- 0.05"),
    Shift("exposure", "photometric", "scene", 0.6, "gain 0.5-0.8 or 1.25-1.6, then gamma 0.6-1.6"),
    Shift("defocus", "photometric", "scene", 0.3, "Gaussian blur, sigma 1.2-3 px"),
    Shift("motion_blur", "photometric", "scene", 0.2, "a line kernel of 7-17 px at any angle"),
    Shift("noise", "photometric", "scene", 0.5, "sensor noise: Gaussian sigma 4-12 plus shot noise"),
    Shift("jpeg_low", "photometric", "scene", 0.5, "JPEG quality 40-60 (otherwise 60-90)"),
    Shift("shadow", "photometric", "object", 0.3, "a soft-edged shadow over 30-70 % of its box, x0.35-0.65"),
    Shift("rotation", "geometric", "object", 0.4, "in the image plane: on its side or upside down (90, 180, 270 +- 5 deg) in 60 %, else 0-360 deg"),
    Shift("large", "geometric", "object", 0.25, "longest side 40-60 % of the image height (216-324 px); otherwise 40-216 px"),
    Shift("border", "geometric", "object", 0.2, "25-50 % of its width or height past the image border"),
    Shift("occluder", "geometric", "object", 0.25, "a photo-textured blob in front of 20-50 % of its box"),
    Shift("unseen_view", "view", "object", 0.15, "a view more than 60 deg from every template: iscrowd, not a target"),
    Shift("template_occluder", "enrolment", "enrolled", 0.3, "2 of its 5 templates with a blob over 10-25 % of the object, inside its mask"),
    Shift("rough_mask", "enrolment", "enrolled", 0.3, "a GrabCut-style mask, 3-12 px too large and ragged, showing the enrolment background"),
)  # fmt: skip
BY_NAME = {s.name: s for s in SHIFTS}


def draw(rng: np.random.Generator, unit: str) -> dict:
    """``{name: parameter}`` of the shifts of ``unit`` that fire this time, each at its rate.
    Every shift of the unit takes the same draws whether or not it fires."""
    out = {}
    for s in SHIFTS:
        if s.unit != unit:
            continue
        fires, u = rng.random() < s.rate, rng.random(4)
        if fires:
            out[s.name] = _parameter(s.name, u)
    return out


def _parameter(name: str, u: np.ndarray):
    """A shift's parameters from four uniform numbers (rounded: they are written to JSON)."""

    def span(x, lo, hi):
        return round(float(lo + x * (hi - lo)), 3)

    sign = 1.0 if u[1] < 0.5 else -1.0
    table = {
        "white_balance": lambda: [span(u[0], 0.12, 0.3) * sign, span(u[2], -0.05, 0.05)],
        "exposure": lambda: [
            span(u[0], 0.5, 0.8) if u[1] < 0.5 else span(u[0], 1.25, 1.6),
            span(u[2], 0.6, 1.6),
        ],
        "defocus": lambda: span(u[0], 1.2, 3.0),
        "motion_blur": lambda: [int(7 + u[0] * 10.999), span(u[1], 0, 180)],
        "noise": lambda: span(u[0], 4, 12),
        "jpeg_low": lambda: int(40 + u[0] * 20.999),
        "shadow": lambda: [span(u[0], 0.3, 0.7), span(u[1], 0, 360), span(u[2], 0.35, 0.65)],
        "rotation": lambda: (
            round(90.0 * (1 + int(u[1] / 0.6 * 2.999)) + span(u[2], -5, 5), 2)
            if u[1] < 0.6
            else span(u[0], 0, 360)
        ),
        "large": lambda: span(u[0], *LARGE),
        "border": lambda: [span(u[0], 0.25, 0.5), int(u[1] * 3.999)],
        "occluder": lambda: [span(u[0], 0.2, 0.5), span(u[1], 0, 1), span(u[2], 0, 1)],
        "unseen_view": lambda: True,
        "template_occluder": lambda: [span(u[0], 0.1, 0.25), span(u[1], 0, 1)],
        "rough_mask": lambda: int(3 + u[0] * 9.999),
    }
    return table[name]()


# --- enrolment ------------------------------------------------------------------------------


def enrolment(seed: int, object_id: int) -> dict:
    """An enrolled object's draws: its enrolment shifts and its look (``"look"``:
    ``[temperature, exposure, blur sigma]``), the same whichever split is written."""
    rng = np.random.default_rng([seed, 77, object_id])
    drawn = draw(rng, "enrolled")
    look = [round(float(rng.normal(0, 0.08)), 3), round(float(rng.uniform(0.85, 1.15)), 3)]
    drawn["look"] = [*look, round(float(rng.uniform(0, 0.8)), 3)]
    if "template_occluder" in drawn:  # which two of the five views
        drawn["template_occluder"].append(sorted(int(i) for i in rng.choice(VIEWS, 2, False)))
    return drawn


def enrol_view(
    photo: np.ndarray, mask: np.ndarray, drawn: dict, view: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A template ``(rgb on white, mask)`` from an enrolment photo (the object on its own
    background, RGB) and the object's exact mask, with its enrolment shifts and look."""
    rgb = photo.copy()
    if "template_occluder" in drawn and view in drawn["template_occluder"][2]:
        blob = _blob(rng, mask, drawn["template_occluder"][0])
        rgb[blob] = np.asarray(rng.integers(0, 255, 3), np.uint8)
    if "rough_mask" in drawn:
        mask = _rough(mask, drawn["rough_mask"], rng)
    temperature, exposure, sigma = drawn["look"]
    x = (
        rgb.astype(np.float32)
        * exposure
        * np.array([1 + temperature, 1, 1 - temperature], np.float32)
    )
    if sigma > 0.05:
        x = cv2.GaussianBlur(x, (0, 0), sigma)
    rgb = np.clip(x, 0, 255).astype(np.uint8)
    rgb[~mask] = 255
    return rgb, mask


def _blob(rng: np.random.Generator, mask: np.ndarray, share: float) -> np.ndarray:
    """An ellipse covering about ``share`` of the mask's box, centred on a point of the mask."""
    ys, xs = np.nonzero(mask)
    k = int(rng.integers(len(xs)))
    w, h = xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min()
    r = np.sqrt(share * w * h / np.pi)
    axes = (max(int(r * rng.uniform(0.7, 1.4)), 2), max(int(r * rng.uniform(0.7, 1.4)), 2))
    out = np.zeros(mask.shape, np.uint8)
    cv2.ellipse(out, (int(xs[k]), int(ys[k])), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    return out.astype(bool)


def _rough(mask: np.ndarray, px: int, rng: np.random.Generator) -> np.ndarray:
    """A GrabCut-like mask: grown by ``px`` with a ragged edge (random grow / shrink per 16 px
    cell along the boundary)."""
    m = mask.astype(np.uint8)
    grown = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1,) * 2))
    h, w = m.shape
    cells = rng.random(((h + 15) // 16, (w + 15) // 16))
    noise = cv2.resize(cells.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    eroded = cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    rough = np.where(noise > 0.35, grown, eroded)
    return rough.astype(bool) | (mask & (noise > 0.8))


def near_copy(
    photo: np.ndarray, mask: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A near copy of a view (``photo`` RGB, ``mask``): turned +-6 deg, scaled 0.93-1.07, shifted
    and tilted a little, as the next frame of a slow video."""
    h, w = mask.shape
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    a = cv2.getRotationMatrix2D((w / 2, h / 2), rng.uniform(-6, 6), rng.uniform(0.93, 1.07))
    dst = cv2.transform(src[None], a)[0] + rng.normal(0, 0.015 * w, (4, 2)).astype(np.float32)
    hom = cv2.getPerspectiveTransform(src, dst.astype(np.float32))
    out = cv2.warpPerspective(
        photo, hom, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    m = cv2.warpPerspective(mask.astype(np.uint8), hom, (w, h), flags=cv2.INTER_NEAREST) > 0
    return out, m


# --- one object in a scene --------------------------------------------------------------------


def side(drawn: dict, rng: np.random.Generator) -> int:
    """The object's longest side in the scene, px: large (``LARGE``) or log-uniform 40-216."""
    if "large" in drawn:
        return int(drawn["large"] * HEIGHT)
    return int(np.exp(rng.uniform(np.log(40), np.log(LARGE[0] * HEIGHT))))


def pose(
    rgb: np.ndarray, mask: np.ndarray, drawn: dict, longest: int
) -> tuple[np.ndarray, np.ndarray]:
    """The view turned in the image plane (``rotation``) and cut to its mask, longest side
    ``longest`` px."""
    if "rotation" in drawn:
        rgb, mask = _rotate(rgb, mask, float(drawn["rotation"]))
    ys, xs = np.nonzero(mask)
    rgb, mask = (
        rgb[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1],
        mask[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1],
    )
    s = longest / max(mask.shape)
    size = (max(round(mask.shape[1] * s), 1), max(round(mask.shape[0] * s), 1))
    rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    return rgb, cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0


def _rotate(rgb: np.ndarray, mask: np.ndarray, degrees: float):
    h, w = mask.shape
    m = cv2.getRotationMatrix2D((w / 2, h / 2), degrees, 1.0)
    c, s = abs(m[0, 0]), abs(m[0, 1])
    nw, nh = int(np.ceil(h * s + w * c)), int(np.ceil(h * c + w * s))
    m[0, 2] += nw / 2 - w / 2
    m[1, 2] += nh / 2 - h / 2
    out = cv2.warpAffine(rgb, m, (nw, nh), flags=cv2.INTER_LINEAR)
    return out, cv2.warpAffine(mask.astype(np.uint8), m, (nw, nh), flags=cv2.INTER_NEAREST) > 0


def place(rng: np.random.Generator, mask: np.ndarray, drawn: dict) -> tuple[int, int]:
    """Top-left corner: with ``border``, that share of the object past one image edge (left,
    top, right, bottom); otherwise inside the image where it fits."""
    h, w = mask.shape
    x = int(rng.integers(0, max(WIDTH - w, 0) + 1))
    y = int(rng.integers(0, max(HEIGHT - h, 0) + 1))
    if "border" in drawn:
        share, edge = drawn["border"]
        x = (-int(share * w), x, WIDTH - w + int(share * w), x)[edge]
        y = (y, -int(share * h), y, HEIGHT - h + int(share * h))[edge]
    return x, y


def occlude(
    scene: np.ndarray,
    owner: np.ndarray,
    rng: np.random.Generator,
    drawn: dict,
    box: tuple[int, int, int, int],
    photos: list[str],
) -> None:
    """With ``occluder``: a blob textured from another photo in front of part of the object
    whose box (x, y, w, h) was just pasted."""
    if "occluder" not in drawn:
        return
    share, fx, fy = drawn["occluder"]
    x, y, w, h = box
    r = np.sqrt(share * w * h / np.pi)
    ax = (max(int(r * rng.uniform(0.7, 1.4)), 3), max(int(r * rng.uniform(0.7, 1.4)), 3))
    blob = np.zeros((HEIGHT, WIDTH), np.uint8)
    centre = (int(x + fx * w), int(y + fy * h))
    cv2.ellipse(blob, centre, ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    paste(scene, owner, OCCLUDER_INDEX, background(rng, photos), blob.astype(bool), 0, 0)


def shadows(scene: np.ndarray, rng: np.random.Generator, boxes: list[tuple[dict, tuple]]) -> None:
    """Each ``shadow`` over its object: the part of its box beyond a line at its angle, covering
    that share of the box, darkened with a soft edge (in place)."""
    gain = np.ones((HEIGHT, WIDTH), np.float32)
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    for drawn, (x, y, w, h) in boxes:
        if "shadow" not in drawn:
            continue
        share, angle, dark = drawn["shadow"]
        d = np.deg2rad(angle)
        proj = (xs - x - w / 2) * np.cos(d) + (ys - y - h / 2) * np.sin(d)
        inside = (xs >= x) & (xs < x + w) & (ys >= y) & (ys < y + h)
        if not inside.any():
            continue
        cut = np.quantile(proj[inside], 1 - share)
        soft = np.clip((proj - cut) / max(0.05 * max(w, h), 2) + 0.5, 0, 1)
        soft *= np.clip(
            1.0
            - np.maximum(np.abs(xs - x - w / 2) - w / 2, np.abs(ys - y - h / 2) - h / 2)
            / max(0.1 * max(w, h), 2),
            0,
            1,
        )
        gain = np.minimum(gain, 1 - (1 - dark) * soft)
    scene[:] = np.clip(scene.astype(np.float32) * gain[..., None], 0, 255).astype(np.uint8)
    del rng  # (the shadows' draws are in their parameters)


def finish(scene: np.ndarray, rng: np.random.Generator, drawn: dict) -> bytes:
    """The scene's camera: lighting gradient, then its photometric shifts, JPEG bytes."""
    x = gradient(scene.astype(np.float32), rng)
    if "white_balance" in drawn:
        t, tint = drawn["white_balance"]
        x = x * np.array([1 + t, 1 + tint, 1 - t], np.float32)
    if "exposure" in drawn:
        g, gamma = drawn["exposure"]
        x = 255 * (np.clip(x * g, 0, 255) / 255) ** gamma
    if "defocus" in drawn:
        x = cv2.GaussianBlur(x, (0, 0), drawn["defocus"])
    if "motion_blur" in drawn:
        length, angle = drawn["motion_blur"]
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2] = 1
        rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), angle, 1.0)
        kernel = cv2.warpAffine(kernel, rot, (length, length))
        x = cv2.filter2D(x, -1, kernel / kernel.sum())
    if "noise" in drawn:
        sigma = drawn["noise"]
        shot = np.sqrt(np.clip(x, 0, 255) / 255) * sigma
        x = x + rng.normal(0, 1, x.shape).astype(np.float32) * np.hypot(sigma, shot)
    quality = drawn.get("jpeg_low") or int(rng.integers(60, 91))
    return encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), quality)


def labels(scene: dict, obj: dict, enrolled: dict) -> dict:
    """What an annotation records: every shift that applies to it, ``{name: parameter}``."""
    out = {**scene, **obj, **{k: v for k, v in enrolled.items() if k in BY_NAME}}
    return {k: out[k] for k in sorted(out)}
