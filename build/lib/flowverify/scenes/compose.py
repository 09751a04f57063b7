"""Scene composition shared by the benchmark families: paste object views into real photos.

Objects are pasted in order, so later ones occlude earlier ones; each object's visible mask is
what remains. Photometric changes: per object brightness, contrast and colour temperature; per
scene a lighting gradient, blur, noise and JPEG. All randomness comes from the caller's rng.
"""

from __future__ import annotations

import cv2
import numpy as np

from flowverify.formats.atomic import write_bytes_atomic, write_json_atomic

WIDTH, HEIGHT = 960, 540


def background(rng: np.random.Generator, paths: list[str]) -> np.ndarray:
    """A real photo, cropped and resized to 960 x 540 (RGB)."""
    img = cv2.imread(paths[int(rng.integers(len(paths)))], cv2.IMREAD_COLOR)
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    h, w = img.shape[:2]
    aspect = WIDTH / HEIGHT
    ch = int(min(h, w / aspect) * rng.uniform(0.6, 1.0))
    cw = int(ch * aspect)
    y, x = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    return cv2.resize(img[y : y + ch, x : x + cw], (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)


def object_photometric(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = rgb.astype(np.float32) / 255
    x = x * rng.uniform(0.7, 1.25) + rng.uniform(-0.06, 0.06)
    temperature = rng.normal(0, 0.06)
    x = x * np.array([1 + temperature, 1.0, 1 - temperature], np.float32)
    return (np.clip(x, 0, 1) * 255).astype(np.uint8)


def paste(
    scene: np.ndarray,
    owner: np.ndarray,
    index: int,
    rgb: np.ndarray,
    mask: np.ndarray,
    x: int,
    y: int,
) -> None:
    """Paste ``rgb`` where ``mask`` at top-left (x, y), clipped to the scene; ``owner`` records
    which object each pixel shows (index), so occlusion is exact."""
    h, w = mask.shape
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, WIDTH), min(y + h, HEIGHT)
    if x1 <= x0 or y1 <= y0:
        return
    m = mask[y0 - y : y1 - y, x0 - x : x1 - x]
    scene[y0:y1, x0:x1][m] = rgb[y0 - y : y1 - y, x0 - x : x1 - x][m]
    owner[y0:y1, x0:x1][m] = index


def gradient(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A scene-wide lighting gradient over ``x`` (float32)."""
    gx = np.linspace(-1, 1, WIDTH)[None, :, None] * rng.normal(0, 0.12)
    gy = np.linspace(-1, 1, HEIGHT)[:, None, None] * rng.normal(0, 0.12)
    return x * (1 + gx + gy)


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    _, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    return buf.tobytes()


def finish(scene: np.ndarray, rng: np.random.Generator) -> bytes:
    """Scene-wide lighting gradient, blur, noise; JPEG bytes."""
    x = gradient(scene.astype(np.float32), rng)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.5))
    x = x + rng.normal(0, rng.uniform(0, 5), x.shape)
    return encode_jpeg(np.clip(x, 0, 255).astype(np.uint8), int(rng.integers(60, 95)))


MIN_VISIBLE = 0.3


def visible_annotations(owner: np.ndarray, placed: list[dict]) -> list[dict]:
    """COCO annotations of the annotated pasted objects from the exact ownership map.

    ``placed[i]``: ``{"category_id", "annotated", "full_pixels", **extra}`` for the object pasted
    with index i; extra fields are copied. The box is the visible extent; objects less than
    ``MIN_VISIBLE`` visible, or shown from a view no template shows (``shifts`` with
    ``unseen_view``), are ``iscrowd`` (neither right nor wrong to detect).
    """
    anns = []
    for index, item in enumerate(placed):
        if not item["annotated"]:
            continue
        ys, xs = np.nonzero(owner == index)
        if len(xs) == 0:
            continue
        visible = len(xs) / item["full_pixels"]
        box = [
            float(xs.min()),
            float(ys.min()),
            float(xs.max() + 1 - xs.min()),
            float(ys.max() + 1 - ys.min()),
        ]
        extra = {
            k: v for k, v in item.items() if k not in ("category_id", "annotated", "full_pixels")
        }
        anns.append(
            {
                "category_id": item["category_id"],
                "bbox": box,
                "area": float(len(xs)),
                "iscrowd": int(visible < MIN_VISIBLE or "unseen_view" in item.get("shifts", {})),
                "visible_fraction": round(visible, 4),
                "occlusion": round(1 - visible, 4),
                **extra,
            }
        )
    return anns


def place(rng: np.random.Generator, mask: np.ndarray) -> tuple[int, int]:
    """Top-left corner for a pasted object: anywhere, up to a quarter of it past the border."""
    h, w = mask.shape
    return int(rng.integers(-w // 4, WIDTH - 3 * w // 4 + 1)), int(
        rng.integers(-h // 4, HEIGHT - 3 * h // 4 + 1)
    )


def scene_items(rng: np.random.Generator, catalogue: list, distractors: list) -> list[tuple]:
    """The objects of one scene in paste order: 1-6 of the split's catalogue (annotated) and 0-2
    distractors, as ``(object, annotated)``. A distractor is annotated when it belongs to the
    catalogue (the train split draws its distractors from itself): a detector trained on the
    scenes must never see an object that is present but unlabelled."""
    chosen = [
        catalogue[int(i)]
        for i in rng.choice(len(catalogue), int(rng.integers(1, 7)), replace=False)
    ]
    extra = [
        distractors[int(i)]
        for i in rng.choice(len(distractors), int(rng.integers(0, 3)), replace=False)
    ]
    items = [(o, True) for o in chosen] + [(o, o in catalogue) for o in extra]
    return [items[int(k)] for k in rng.permutation(len(items))]


def write_split(out, split: str, n: int, make_scene, categories: list[dict], progress=None) -> dict:
    """Write ``n`` scenes of a split (``make_scene(k) -> (jpeg bytes, annotations)``) and its
    COCO ground truth; return the split's summary."""
    images, anns = [], []
    for k in range(n):
        jpg, scene_anns = make_scene(k)
        name = f"{split}/images/{split}_{k:05d}.jpg"
        write_bytes_atomic(out / name, jpg)
        images.append(
            {"id": f"{split}_{k:05d}", "file_name": name, "width": WIDTH, "height": HEIGHT}
        )
        start = len(anns)
        anns += [
            {"id": start + j + 1, "image_id": images[-1]["id"], **a}
            for j, a in enumerate(scene_anns)
        ]
        if progress:
            progress(split, k + 1, n)
    write_json_atomic(
        out / f"{split}/gt.json", {"images": images, "annotations": anns, "categories": categories}
    )
    return {"scenes": len(images), "boxes": len(anns), "crowd": sum(a["iscrowd"] for a in anns)}


def write_splits(
    out, objs: list[dict], splits, n: int, make_scene, category, progress=None, only=None
) -> dict:
    """Every split's scenes and ground truth (or the splits in ``only``). ``make_scene(
    split_index, split, catalogue, distractors, k)`` makes scene k; distractors come from the
    train split; ``category(obj)`` is the COCO category entry of a catalogue object. Returns the
    summaries. Scene k of a split is the same whatever ``n`` and ``only`` are."""
    summary = {}
    for si, split in enumerate(splits):
        if only is not None and split not in only:
            continue
        catalogue = [o for o in objs if o["split"] == split]
        distractors = [o for o in objs if o["split"] == "train" and o not in catalogue] or catalogue

        def make(k, si=si, split=split, catalogue=catalogue, distractors=distractors):
            return make_scene(si, split, catalogue, distractors, k)

        stats = write_split(out, split, n, make, [category(o) for o in catalogue], progress)
        summary[split] = {
            "scenes": stats["scenes"],
            "objects": len(catalogue),
            "boxes": stats["boxes"],
            "crowd": stats["crowd"],
        }
    return summary
