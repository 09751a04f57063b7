"""Feature cache for training the detector's heads: the encoder is frozen, so every training
scene and template is encoded once. Shards of 100 scenes; an interrupted run resumes at the
first missing shard."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from flowverify.detect.features import Encoder, resize_scene
from flowverify.errors import InputError
from flowverify.formats.atomic import read_json, write_json_atomic
from flowverify.io import load_checkpoint, read_image
from flowverify.scenes.family import look_alike_group

SHARD = 100


def truth_boxes(gt: dict) -> dict:
    """``{image id: [[category, x0, y0, x1, y1, crowd], ...]}`` of a COCO ground truth."""
    boxes: dict = {img["id"]: [] for img in gt["images"]}
    for a in gt["annotations"]:
        x, y, w, h = a["bbox"]
        boxes[a["image_id"]].append([a["category_id"], x, y, x + w, y + h, a.get("iscrowd", 0)])
    return boxes


def build(
    bench: str | Path,
    out: str | Path,
    split: str = "train",
    progress: bool = True,
    first: int | None = None,
) -> Path:
    """Encode a benchmark split's scenes and templates into ``out``; return ``out``. With
    ``first``, the features are the input of the encoder's block ``first`` (a run that
    fine-tunes the blocks from there), not its last block's output."""
    bench, out = Path(bench), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    enc = Encoder() if first is None else Encoder(blocks=first)
    gt = read_json(bench / split / "gt.json")
    images = gt["images"]
    boxes = truth_boxes(gt)
    objects = read_json(bench / f"objects_{split}.json")
    if not (out / "templates.pt").exists():
        templates = {}
        for o in objects:
            ims = [read_image(bench / f) for f in o["image_files"]]
            masks = [read_image(bench / f)[..., 0] > 0 for f in o["mask_files"]]
            feats, cells = enc.templates(ims, masks)
            templates[o["category_id"]] = {
                "feats": [f.half() for f in feats],
                "cells": cells,
                "group": look_alike_group(o),
            }
        torch.save(templates, out / "templates.pt")
    for s0 in range(0, len(images), SHARD):
        path = out / f"scenes_{s0 // SHARD:03d}.npy"
        if path.exists():
            continue
        feats = []
        for img in images[s0 : s0 + SHARD]:
            rgb, scale = resize_scene(read_image(bench / img["file_name"]))
            if scale != 1.0:
                raise InputError("training scenes must be 960 px wide")
            feats.append(enc(rgb)[0].half().numpy())
        tmp = path.with_suffix(".tmp.npy")
        np.save(tmp, np.stack(feats))
        tmp.replace(path)
        if progress:
            print(
                f"cache {bench.name}: {min(s0 + SHARD, len(images))}/{len(images)}", file=sys.stderr
            )
    write_json_atomic(
        out / "scenes.json", {"boxes": [boxes[img["id"]] for img in images], "shard": SHARD}
    )
    return out


class Cache:
    """A built cache in memory: scene features, boxes, template features, groups."""

    def __init__(self, root: str | Path):
        root = Path(root)
        meta = read_json(root / "scenes.json")
        self.boxes = [np.asarray(b, np.float32).reshape(-1, 6) for b in meta["boxes"]]
        shards = sorted(root.glob("scenes_[0-9][0-9][0-9].npy"))
        self.feats = np.concatenate([np.load(p) for p in shards])
        if len(self.feats) != len(self.boxes):
            raise InputError(f"{root}: {len(self.feats)} cached scenes for {len(self.boxes)} boxes")
        self.templates = load_checkpoint(root / "templates.pt")
        self.object_ids = sorted(self.templates)
        groups: dict = {}
        for oid in self.object_ids:
            groups.setdefault(self.templates[oid]["group"], []).append(oid)
        self.groups = groups


def run_caches(
    run: str | Path, benches: list[str | Path] | None = None, first: int | None = None
) -> list[Cache]:
    """The feature caches of a training run (``RUN/cache/<bench name>``; with ``first``, the
    input of the encoder's block ``first``, ``RUN/cache-from<first>/<bench name>``): with
    ``benches``, built where missing; without, the ones already there."""
    root = Path(run) / ("cache" if first is None else f"cache-from{first}")
    if benches is None:
        return [Cache(p.parent) for p in sorted(root.glob("*/scenes.json"))]
    caches = []
    for bench in benches:
        folder = root / Path(bench).name
        if not (folder / "scenes.json").exists():
            build(bench, folder, first=first)
        caches.append(Cache(folder))
    return caches
