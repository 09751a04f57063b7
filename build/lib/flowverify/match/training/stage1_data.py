"""Stage-1 training pairs (paper Appendix C): real objects under random warps, exact flow.

An object is cut out of a real photo: a COCO instance by its polygon (``coco128``), or a random
blob of a BSDS500 photo. Its template is the object on a plain background, 256 x 256, with its
mask. The crop is the object warped by a random homography (rotation, anisotropic scale, shear,
perspective) framed like a detector's box (jittered, truncated at times), pasted on another real
photo, with an occluder at times and photometric changes (brightness, contrast, colour, gamma,
blur, noise, JPEG). The flow is exact: the homography applied to each template pixel centre.

Conventions: pixel centres at +0.5; ``flow [256 x 256 x 2]`` holds the crop position (x, y) of
each template pixel; ``valid`` marks template pixels on the object, inside the crop and not
occluded. Every sample is a pure function of (seed, index).
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass

import cv2
import numpy as np

from flowverify.errors import InputError

SIZE = 256


def _read_rgb(path: str) -> np.ndarray:
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot read image {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _polygons(line: str) -> list[np.ndarray]:
    """YOLO polygon line ``class x1 y1 x2 y2 ...`` (normalised) -> closed sub-polygons."""
    vals = np.asarray(line.split()[1:], dtype=np.float64).reshape(-1, 2)
    out, start = [], 0
    for i in range(1, len(vals)):
        if i - start >= 3 and np.allclose(vals[i], vals[start]):
            out.append(vals[start : i + 1])
            start = i + 1
    if len(vals) - start >= 3:
        out.append(vals[start:])
    return out


@dataclass(frozen=True)
class ObjectSource:
    """A COCO instance (polygons, normalised) or, with ``polygons=None``, a BSDS photo."""

    image: str
    polygons: tuple | None


def find_sources(
    coco_root: str, bsds_root: str, split: str
) -> tuple[list[ObjectSource], list[str]]:
    """Objects and background photos of a split: train uses coco128 train2017 and BSDS
    train + test, val uses coco128 val2017 and BSDS val (disjoint images)."""
    coco_split = "train2017" if split == "train" else "val2017"
    bsds_splits = ("train", "test") if split == "train" else ("val",)
    objects: list[ObjectSource] = []
    for label in sorted(
        glob.glob(os.path.join(coco_root, "instance_segmentation", "labels", coco_split, "*.txt"))
    ):
        image = os.path.join(coco_root, "images", coco_split, os.path.basename(label)[:-4] + ".jpg")
        with open(label) as fh:
            for line in fh:
                polys = _polygons(line)
                if not polys:
                    continue
                pts = np.concatenate(polys)
                w, h = np.ptp(pts[:, 0]), np.ptp(pts[:, 1])
                if w * h >= 0.03 and min(w, h) >= 0.08:  # big enough to be a template
                    objects.append(ObjectSource(image, tuple(polys)))
    photos = []
    for s in bsds_splits:
        photos += sorted(glob.glob(os.path.join(bsds_root, "images", s, "*.jpg")))
    objects += [ObjectSource(p, None) for p in photos]
    backgrounds = photos + sorted(glob.glob(os.path.join(coco_root, "images", coco_split, "*.jpg")))
    if not objects or not backgrounds:
        raise InputError(f"no stage-1 images under {coco_root} and {bsds_root}")
    return objects, backgrounds


def _blob_mask(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A random star-shaped blob covering 15-60 % of an h x w image."""
    cx, cy = rng.uniform(0.35, 0.65) * w, rng.uniform(0.35, 0.65) * h
    n = int(rng.integers(5, 12))
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = rng.uniform(0.25, 0.45, n) * min(h, w)
    pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [cv2.convexHull(pts)], 1)
    return mask


def make_template(src: ObjectSource, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Template ``[256 x 256 x 3] uint8`` on a plain background, and its mask ``[256 x 256] uint8``."""
    img = _read_rgb(src.image)
    h, w = img.shape[:2]
    if src.polygons is None:
        mask = _blob_mask(rng, h, w)
    else:
        mask = np.zeros((h, w), np.uint8)
        cv2.fillPoly(mask, [np.round(p * [w, h]).astype(np.int32) for p in src.polygons], 1)
    ys, xs = np.nonzero(mask)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(x1 - x0, y1 - y0) * 1.1
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    s = SIZE / side
    a = np.array([[s, 0, SIZE / 2 - s * cx], [0, s, SIZE / 2 - s * cy]], dtype=np.float64)
    tmpl = cv2.warpAffine(
        img,
        _cv_affine(a),
        (SIZE, SIZE),
        flags=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )
    m = cv2.warpAffine(mask * 255, _cv_affine(a), (SIZE, SIZE), flags=cv2.INTER_LINEAR) > 127
    background = np.full(3, rng.integers(200, 256), np.uint8)
    tmpl = np.where(m[..., None], tmpl, background).astype(np.uint8)
    return tmpl, m.astype(np.uint8)


def _cv_affine(a: np.ndarray) -> np.ndarray:
    """Affine map in the +0.5 pixel-centre convention -> OpenCV's integer-centre convention."""
    h = np.vstack([a, [0, 0, 1]])
    return (_shift(-0.5) @ h @ _shift(0.5))[:2]


def _shift(d: float) -> np.ndarray:
    return np.array([[1, 0, d], [0, 1, d], [0, 0, 1]], dtype=np.float64)


def cv_homography(h: np.ndarray) -> np.ndarray:
    """Homography in the +0.5 convention -> OpenCV's integer-centre convention."""
    return _shift(-0.5) @ h @ _shift(0.5)


def random_homography(rng: np.random.Generator, mask: np.ndarray, hard: float = 1.0) -> np.ndarray:
    """A homography taking the template object into a detector-like 256-px crop."""
    ys, xs = np.nonzero(mask)
    cx, cy = (xs.min() + xs.max() + 1) / 2, (ys.min() + ys.max() + 1) / 2
    obj = max(xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min())
    theta = np.deg2rad(np.clip(rng.normal(0, 20 * hard), -50, 50))
    scale = rng.uniform(0.55, 0.95) * SIZE / obj
    aspect = np.exp(rng.normal(0, 0.12 * hard))
    shear = rng.normal(0, 0.1 * hard)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    lin = rot @ np.array([[aspect, shear], [0, 1 / aspect]]) * scale
    jitter = rng.normal(0, 0.06, 2) * SIZE  # the detector's box is off-centre
    t = np.array([SIZE / 2, SIZE / 2]) + jitter - lin @ np.array([cx, cy])
    affine = np.vstack([np.c_[lin, t], [0, 0, 1]])
    # perspective: move the four corners of the template a little, after the affine map
    corners = np.array([[0, 0], [SIZE, 0], [SIZE, SIZE], [0, SIZE]], dtype=np.float64)
    warped = cv2.perspectiveTransform(corners[None], affine)[0]
    moved = warped + rng.normal(0, 0.04 * hard * SIZE * scale * obj / SIZE, (4, 2))
    return cv2.getPerspectiveTransform(corners.astype(np.float32), moved.astype(np.float32)).astype(
        np.float64
    )


def apply_homography(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map ``[... x 2]`` points by ``h`` (projective division)."""
    p = pts @ h[:2, :2].T + h[:2, 2]
    z = pts @ h[2, :2] + h[2, 2]
    return p / z[..., None]


def _background(rng: np.random.Generator, paths: list[str]) -> np.ndarray:
    img = _read_rgb(paths[int(rng.integers(len(paths)))])
    h, w = img.shape[:2]
    side = int(rng.uniform(0.4, 1.0) * min(h, w))
    y, x = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    return cv2.resize(img[y : y + side, x : x + side], (SIZE, SIZE), interpolation=cv2.INTER_AREA)


def photometric(img: np.ndarray, rng: np.random.Generator, hard: float = 1.0) -> np.ndarray:
    """Brightness, contrast, colour temperature, gamma, blur, noise and JPEG, seeded."""
    x = img.astype(np.float32) / 255
    x = x * rng.uniform(1 - 0.35 * hard, 1 + 0.35 * hard) + rng.uniform(-0.1, 0.1) * hard
    x = x * (1 + rng.normal(0, 0.08 * hard, 3)).astype(np.float32)  # colour cast
    x = np.clip(x, 0, 1) ** np.exp(rng.normal(0, 0.2 * hard))
    out = (np.clip(x, 0, 1) * 255).astype(np.uint8)
    if rng.random() < 0.4 * hard:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.3, 1.6))
    if rng.random() < 0.5:
        noise = rng.normal(0, rng.uniform(1, 6), out.shape)
        out = np.clip(out + noise, 0, 255).astype(np.uint8)
    if rng.random() < 0.5:
        _, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 95))])
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return out


class Stage1Pairs:
    """Deterministic stage-1 samples: ``pairs.sample(i)`` depends only on (seed, split, i)."""

    def __init__(
        self, coco_root: str, bsds_root: str, split: str = "train", seed: int = 0, hard: float = 1.0
    ):
        self.objects, self.backgrounds = find_sources(coco_root, bsds_root, split)
        self.seed, self.split, self.hard = seed, split, hard

    def sample(self, index: int) -> dict:
        rng = np.random.default_rng([self.seed, 0 if self.split == "train" else 1, index])
        src = self.objects[int(rng.integers(len(self.objects)))]
        template, mask = make_template(src, rng)
        h = random_homography(rng, mask, self.hard)
        crop = _background(rng, self.backgrounds)
        obj = cv2.warpPerspective(
            photometric(template, rng, self.hard),
            cv_homography(h),
            (SIZE, SIZE),
            flags=cv2.INTER_LINEAR,
        )
        alpha = cv2.warpPerspective(
            mask.astype(np.float32), cv_homography(h), (SIZE, SIZE), flags=cv2.INTER_LINEAR
        )
        occluded = np.zeros((SIZE, SIZE), bool)
        if rng.random() < 0.35:
            occ = _background(rng, self.backgrounds)
            occ_mask = np.zeros((SIZE, SIZE), np.uint8)
            r = rng.uniform(0.15, 0.35) * SIZE
            c = rng.uniform(0, SIZE, 2)
            cv2.ellipse(
                occ_mask,
                (int(c[0]), int(c[1])),
                (int(r), int(r * rng.uniform(0.5, 1.5))),
                float(rng.uniform(0, 180)),
                0,
                360,
                1,
                -1,
            )
            occluded = occ_mask.astype(bool)
        crop = (alpha[..., None] * obj + (1 - alpha[..., None]) * crop).astype(np.uint8)
        if occluded.any():
            crop = np.where(occluded[..., None], occ, crop)
        crop = photometric(crop, rng, 0.5 * self.hard)
        grid = np.stack(
            np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5, indexing="xy"), -1
        )
        flow = apply_homography(h, grid).astype(np.float32)
        inside = (
            (flow[..., 0] >= 0)
            & (flow[..., 0] < SIZE)
            & (flow[..., 1] >= 0)
            & (flow[..., 1] < SIZE)
        )
        xi = np.clip(flow[..., 0].astype(int), 0, SIZE - 1)
        yi = np.clip(flow[..., 1].astype(int), 0, SIZE - 1)
        valid = mask.astype(bool) & inside & ~occluded[yi, xi]
        rotation = float(np.degrees(np.arctan2(h[1, 0] - h[0, 1], h[0, 0] + h[1, 1])))
        return {
            "template": template,
            "mask": mask,
            "crop": crop,
            "flow": flow,
            "valid": valid,
            "rotation_deg": rotation,
        }
