"""One entry point for both benchmark families, and what the rest of the package asks of a
generated benchmark's objects."""

from __future__ import annotations

import glob
import os
import re
from pathlib import Path

from flowverify.errors import InputError
from flowverify.formats.atomic import read_json
from flowverify.scenes import eth80, shifts, synthetic

FAMILIES = ("synthetic", "eth80")


def generate_family(
    family: str,
    data: str | os.PathLike,
    out: str | os.PathLike,
    preset: str = "tiny",
    seed: int = 0,
    progress=None,
    splits: tuple[str, ...] | None = None,
    scenes: int | None = None,
    shift: str | None = None,
) -> dict:
    """Generate a family from the shared data folder (``eth80/``, ``bsds500/``, ``coco128/``);
    ``shift="realistic"``: its shifted variant (:mod:`flowverify.scenes.shifts`)."""
    shifts.check(shift)
    data = Path(data)
    bsds = data / "bsds500" / "images"
    if not bsds.exists():
        raise InputError(f"BSDS500 not found under {data}")
    if family == "synthetic":
        return synthetic.generate(data, out, preset, seed, progress, splits, scenes, shift)
    if family != "eth80":
        raise InputError(f"unknown benchmark family {family!r}: {FAMILIES}")
    if not (data / "eth80").exists():
        raise InputError(f"ETH-80 not found under {data}")
    coco_val = glob.glob(str(data / "coco128" / "images" / "val2017" / "*.jpg"))
    backgrounds = {
        "train": sorted(glob.glob(str(bsds / "train" / "*.jpg"))),
        "val": sorted(glob.glob(str(bsds / "val" / "*.jpg"))),
        "test": sorted(glob.glob(str(bsds / "test" / "*.jpg")) + coco_val),
    }
    return eth80.generate(
        str(data / "eth80"), backgrounds, out, preset, seed, progress, splits, scenes, shift
    )


def look_alike_group(entry: dict) -> str:
    """Look-alike group of a benchmark object: its family (synthetic) or category (eth80)."""
    if "family" in entry:
        return f"family{entry['family']}"
    return re.sub(r"\d+$", "", entry["category_name"])


def look_alike_groups(objects_file: str | os.PathLike) -> dict[int, str]:
    """``{category_id: group}`` of a benchmark's ``objects_{split}.json``."""
    return {o["category_id"]: look_alike_group(o) for o in read_json(objects_file)}
