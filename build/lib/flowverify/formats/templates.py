"""Object template lists, in the schema of the authors' ``RGBD_N1_15vp.json``.

``[{"category_id": int, "category_name": str, "image_files": [V paths], "mask_files": [V paths],
"vp_names": [V str], "split": optional str, "negative": optional bool}, ...]``. Paths are
relative to a template root. A ``negative`` object (default false) is one the user says is "not
this one", a distractor: the verifier compares the positive objects against it (it can be their
rival), the detector does not search for it and a detection of it is never accepted.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from flowverify.errors import InputError, entry_label
from flowverify.formats.atomic import read_json
from flowverify.formats.coco import _is_int
from flowverify.formats.schema import int_value, str_value

MAX_VIEWPOINTS = 1024  # per object (a score file holds as many values per detection)


@dataclass(frozen=True)
class TemplateObject:
    """One enrolled object: V template viewpoints with their masks."""

    category_id: int
    category_name: str
    image_files: tuple[str, ...]
    mask_files: tuple[str, ...]
    vp_names: tuple[str, ...]
    split: str | None = None
    negative: bool = False  # a distractor: a rival of the positive objects, never detected

    @property
    def num_viewpoints(self) -> int:
        return len(self.image_files)


def load_templates(path: str | os.PathLike) -> list[TemplateObject]:
    """Read and validate a template list; category ids are unique and each object has V >= 1."""
    path = str(path)
    data = read_json(path)
    if not isinstance(data, list):
        raise InputError("a template list must be a JSON list of objects", path)
    objects: list[TemplateObject] = []
    seen: set[int] = set()
    for i, rec in enumerate(data):
        entry = entry_label(i, rec)
        keys = ("category_id", "category_name", "image_files", "mask_files", "vp_names")
        if not isinstance(rec, dict):
            raise InputError("expected an object", path, entry)
        missing = [k for k in keys if k not in rec]
        if missing:
            raise InputError(f"missing field(s) {', '.join(repr(k) for k in missing)}", path, entry)
        if not _is_int(rec["category_id"]) or rec["category_id"] in seen:
            raise InputError(
                f"'category_id' must be a unique int, got {rec['category_id']!r:.60}", path, entry
            )
        int_value(rec["category_id"], "'category_id'", path, entry)
        seen.add(rec["category_id"])
        str_value(rec["category_name"], "'category_name'", path, entry)
        if rec.get("split") is not None:
            str_value(rec["split"], "'split'", path, entry)
        if not isinstance(rec.get("negative", False), bool):
            raise InputError(
                f"'negative' must be true or false, got {rec['negative']!r:.40}", path, entry
            )
        lists = {k: rec[k] for k in ("image_files", "mask_files", "vp_names")}
        for key, value in lists.items():
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise InputError(f"'{key}' must be a list of strings", path, entry)
            if key != "vp_names" and not all(v.strip() and "\x00" not in v for v in value):
                raise InputError(f"'{key}' has an empty or invalid file name", path, entry)
        sizes = {k: len(v) for k, v in lists.items()}
        if sizes["image_files"] > MAX_VIEWPOINTS:
            raise InputError(
                f"{sizes['image_files']} viewpoints, above the limit of {MAX_VIEWPOINTS}",
                path,
                entry,
            )
        if len(set(sizes.values())) != 1 or sizes["image_files"] == 0:
            raise InputError(
                f"image_files, mask_files and vp_names must have the same length >= 1, got {sizes}",
                path,
                entry,
            )
        objects.append(
            TemplateObject(
                category_id=int(rec["category_id"]),
                category_name=str(rec["category_name"]),
                image_files=tuple(rec["image_files"]),
                mask_files=tuple(rec["mask_files"]),
                vp_names=tuple(rec["vp_names"]),
                split=rec.get("split"),
                negative=rec.get("negative", False),
            )
        )
    return objects
