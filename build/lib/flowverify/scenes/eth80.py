"""Benchmark family ``eth80``: the 80 real ETH-80 instances pasted into real photos.

Objects: 8 categories x 10 instances (apple, car, cow, cup, dog, horse, pear, tomato), 41 views
each on the upper hemisphere, with masks. Instances of one category are look-alikes and many
have little texture: the hard real case.

* Splits by instance (one-shot): in every category the 1st-6th instance train, 7th-8th val,
  9th-10th test.
* Templates: 8 views equally spaced in azimuth on the 90-degree elevation ring (0, 45, ..., 315).
* Scenes: 960 x 540 real backgrounds (BSDS500, coco128), 1-6 objects of the split plus 0-2
  distractors from the *train* split (not annotated), each a non-template view, 40-400 px,
  occluding each other, with photometric changes, blur, noise and JPEG. Ground truth in COCO:
  the visible box, the visible fraction, the view; objects less than 30 % visible are marked
  ``iscrowd`` (matching them is neither right nor wrong).
* Shifted (``shift="realistic"``, :mod:`flowverify.scenes.shifts`): each object is enrolled from
  one real side view and four near copies of it (:func:`enrolment`); its scenes show the views
  within 36 degrees of that view (``COVERED``), or, as the separate ``unseen_view`` case, one
  more than 60 degrees from it (``UNSEEN``), with the shifts' rates and ranges.
"""

from __future__ import annotations

import glob
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from flowverify.errors import InputError
from flowverify.formats.atomic import write_json_atomic
from flowverify.scenes import shifts
from flowverify.scenes.compose import (
    HEIGHT,
    WIDTH,
    background,
    finish,
    object_photometric,
    paste,
    place,
    scene_items,
    visible_annotations,
    write_splits,
)

CATEGORIES = ("apple", "car", "cow", "cup", "dog", "horse", "pear", "tomato")
TEMPLATE_VIEWS = tuple(f"090-{a:03d}" for a in (0, 45, 90, 135, 180, 225, 270, 315))
SPLITS = {"train": range(1, 7), "val": range(7, 9), "test": range(9, 11)}
PRESETS = {"tiny": 8, "small": 100, "full": 2000}  # scenes per split (train gets the same)


def objects(root: str) -> list[dict]:
    """The 80 instances with ids 1..80, their split, and their view files. Instances are ranked
    by their number within a category (the car numbers have gaps): ranks 1-6 train, 7-8 val, 9-10 test."""
    out = []
    for ci, cat in enumerate(CATEGORIES):
        folders = [
            Path(p).name
            for p in glob.glob(os.path.join(root, f"{cat}*"))
            if Path(p).name[len(cat) :].isdigit()
        ]
        for rank, name in enumerate(sorted(folders, key=lambda n: int(n[len(cat) :])), start=1):
            views = sorted(
                Path(p).stem[len(name) + 1 :]
                for p in glob.glob(os.path.join(root, name, f"{name}-*.jpg"))
            )
            split = next(s for s, r in SPLITS.items() if rank in r)
            out.append(
                {
                    "id": ci * 10 + rank,
                    "name": name,
                    "category": cat,
                    "split": split,
                    "views": views,
                }
            )
    if len(out) != 80:
        raise InputError(f"expected 80 ETH-80 instances under {root}, found {len(out)}")
    return out


def _load_view(root: str, name: str, view: str) -> tuple[np.ndarray, np.ndarray]:
    img = cv2.cvtColor(
        cv2.imread(os.path.join(root, name, f"{name}-{view}.jpg")), cv2.COLOR_BGR2RGB
    )
    mask = (
        cv2.imread(
            os.path.join(root, name, "masks", f"{name}-{view}-map.png"), cv2.IMREAD_GRAYSCALE
        )
        > 127
    )
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    return img[y0:y1, x0:x1], mask[y0:y1, x0:x1]


def _template_views(root: str, o: dict, out: Path, entry: dict | None, seed: int):
    """``(files, masks, vp_names, extra entry fields)`` of one object's templates; ``entry``:
    its enrolment draws in the shifted family (:func:`enrolment`)."""
    if entry is None:
        files, masks = [], []
        for v in TEMPLATE_VIEWS:
            img = cv2.imread(os.path.join(root, o["name"], f"{o['name']}-{v}.jpg"))
            m = cv2.imread(
                os.path.join(root, o["name"], "masks", f"{o['name']}-{v}-map.png"),
                cv2.IMREAD_GRAYSCALE,
            )
            img[m <= 127] = 255
            f, mf = f"templates/{o['name']}-{v}.png", f"templates/{o['name']}-{v}-mask.png"
            cv2.imwrite(str(out / f), img)
            cv2.imwrite(str(out / mf), ((m > 127) * 255).astype(np.uint8))
            files.append(f)
            masks.append(mf)
        return files, masks, list(TEMPLATE_VIEWS), {}
    rng = np.random.default_rng([seed, 79, o["id"]])
    centre = entry["view"]
    photo = cv2.cvtColor(
        cv2.imread(os.path.join(root, o["name"], f"{o['name']}-{centre}.jpg")), cv2.COLOR_BGR2RGB
    )
    exact = (
        cv2.imread(
            os.path.join(root, o["name"], "masks", f"{o['name']}-{centre}-map.png"),
            cv2.IMREAD_GRAYSCALE,
        )
        > 127
    )
    files, masks, names = [], [], []
    for k in range(shifts.VIEWS):
        view, mask = (photo, exact) if k == 0 else shifts.near_copy(photo, exact, rng)
        rgb, mask = shifts.enrol_view(view, mask, entry, k, rng)
        f, mf = (
            f"templates/{o['name']}-{centre}-{k}.png",
            f"templates/{o['name']}-{centre}-{k}-mask.png",
        )
        cv2.imwrite(str(out / f), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / mf), mask.astype(np.uint8) * 255)
        files.append(f)
        masks.append(mf)
        names.append(f"{centre}-{k}")
    return files, masks, names, {"enrolment": entry}


def write_templates(
    root: str, out: Path, objs: list[dict], enrolled: dict | None = None, seed: int = 0
) -> None:
    """Template images (object on white) and masks, and one template list per split;
    ``enrolled``: ``{object id: its enrolment draws}`` in the shifted family."""
    (out / "templates").mkdir(parents=True, exist_ok=True)
    lists: dict[str, list] = {s: [] for s in SPLITS}
    for o in objs:
        entry = None if enrolled is None else enrolled[o["id"]]
        files, masks, names, extra = _template_views(root, o, out, entry, seed)
        lists[o["split"]].append(
            {
                "category_id": o["id"],
                "category_name": o["name"],
                "image_files": files,
                "mask_files": masks,
                "vp_names": names,
                "split": o["split"],
                **extra,
            }
        )
    for split, entries in lists.items():
        write_json_atomic(out / f"objects_{split}.json", entries, indent=1)


def _direction(view: str) -> np.ndarray:
    polar, azimuth = (np.deg2rad(int(v)) for v in view.split("-"))
    return np.array(
        [np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)]
    )


def _angle(a: str, b: str) -> float:
    return float(np.degrees(np.arccos(np.clip(_direction(a) @ _direction(b), -1, 1))))


COVERED, UNSEEN = 36.0, 60.0  # degrees from the enrolled view: a scene's view / an unseen one


def enrolment(seed: int, o: dict) -> dict:
    """An object's enrolment in the shifted family: its one enrolled view (``view``, a side
    view: polar angle >= 45) and its enrolment shifts (:func:`shifts.enrolment`)."""
    side = [v for v in o["views"] if int(v.split("-")[0]) >= 45]
    view = side[int(np.random.default_rng([seed, 78, o["id"]]).integers(len(side)))]
    return {"view": view, **shifts.enrolment(seed, o["id"])}


def scene_views(o: dict, centre: str, unseen: bool) -> list[str]:
    """The views a shifted scene may show: within ``COVERED`` degrees of the enrolled view (not
    itself), or with ``unseen`` more than ``UNSEEN`` degrees from it."""
    if unseen:
        return [v for v in o["views"] if _angle(v, centre) > UNSEEN]
    return [v for v in o["views"] if 0 < _angle(v, centre) <= COVERED]


def make_scene(
    rng: np.random.Generator,
    root: str,
    catalogue: list[dict],
    distractors: list[dict],
    backgrounds: list[str],
    enrolled: dict | None = None,
):
    """One scene; ``enrolled`` (``{object id: its enrolment entry}``) makes it a shifted one."""
    scene = background(rng, backgrounds)
    owner = np.full((HEIGHT, WIDTH), -1, np.int32)
    placed, boxes = [], []
    scene_shifts = shifts.draw(rng, "scene") if enrolled is not None else {}
    for o, annotated in scene_items(rng, catalogue, distractors):
        if enrolled is None:
            views = [v for v in o["views"] if v not in TEMPLATE_VIEWS]
            view = views[int(rng.integers(len(views)))]
            img, mask = _load_view(root, o["name"], view)
            img, mask = _resize(img, mask, float(np.exp(rng.uniform(np.log(40), np.log(400)))))
            x, y = place(rng, mask)
            extra = {}
        else:
            drawn = shifts.draw(rng, "object")
            entry = enrolled[o["id"]]
            views = scene_views(o, entry["view"], "unseen_view" in drawn)
            view = views[int(rng.integers(len(views)))]
            img, mask = _load_view(root, o["name"], view)
            img, mask = shifts.pose(img, mask, drawn, shifts.side(drawn, rng))
            x, y = shifts.place(rng, mask, drawn)
            extra = {"shifts": shifts.labels(scene_shifts, drawn, entry)}
        index = len(placed)
        paste(scene, owner, index, object_photometric(img, rng), mask, x, y)
        if enrolled is not None:
            box = (x, y, mask.shape[1], mask.shape[0])
            shifts.occlude(scene, owner, rng, drawn, box, backgrounds)
            boxes.append((drawn, box))
        elevation, azimuth = (int(v) for v in view.split("-"))
        placed.append(
            {
                "category_id": o["id"],
                "annotated": annotated,
                "full_pixels": int(mask.sum()),
                "pose": {"elevation": elevation, "azimuth": azimuth},
                "view": f"{o['name']}-{view}",
                **extra,
            }
        )
    anns = visible_annotations(owner, placed)
    if enrolled is None:
        return finish(scene, rng), anns
    shifts.shadows(scene, rng, boxes)
    return shifts.finish(scene, rng, scene_shifts), anns


def _resize(img: np.ndarray, mask: np.ndarray, size: float):
    s = size / max(mask.shape)
    img = cv2.resize(
        img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    )
    mask = (
        cv2.resize(
            mask.astype(np.uint8), (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST
        )
        > 0
    )
    return img, mask


def generate(
    root: str,
    backgrounds_by_split: dict[str, list[str]],
    out: str | os.PathLike,
    preset: str = "tiny",
    seed: int = 0,
    progress=None,
    splits: tuple[str, ...] | None = None,
    scenes: int | None = None,
    shift: str | None = None,
) -> dict:
    """Write the benchmark; return a summary. Same seed, same bytes. ``shift="realistic"``:
    the shifted variant (:mod:`flowverify.scenes.shifts`)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: {sorted(PRESETS)}")
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    objs = objects(root)
    enrolled = None if shift is None else {o["id"]: enrolment(seed, o) for o in objs}
    write_templates(root, out, objs, enrolled, seed)
    summary = {"family": "eth80", "preset": preset, "seed": seed, **shifts.summary_key(shift)}
    categories = [{"id": o["id"], "name": o["name"], "supercategory": o["category"]} for o in objs]
    by_id = {c["id"]: c for c in categories}

    def make(si, split, catalogue, distractors, k):
        rng = np.random.default_rng([seed, si, k])
        return make_scene(rng, root, catalogue, distractors, backgrounds_by_split[split], enrolled)

    summary["splits"] = write_splits(
        out,
        objs,
        SPLITS,
        scenes or PRESETS[preset],
        make,
        lambda o: by_id[o["id"]],
        progress,
        splits,
    )
    write_json_atomic(out / "summary.json", summary, indent=2)
    return summary


__all__ = ["generate"]
