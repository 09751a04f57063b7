"""The enrolled objects in memory: :class:`EnrolledObject` and :func:`load_objects` (a template
list's images and masks read and checked), with the viewpoint subsets of ``--viewpoints``."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.templates import TemplateObject, load_templates
from flowverify.io import MIN_SIDE, read_image, read_mask


@dataclass
class EnrolledObject:
    """An object's template viewpoints in memory: RGB images and boolean masks; ``negative``:
    a distractor the user enrolled as "not this one" (a rival of the positive objects, never
    detected nor accepted)."""

    category_id: int
    name: str
    images: list[np.ndarray]
    masks: list[np.ndarray]
    negative: bool = False


def viewpoint_subset(available: int, wanted: int | None) -> list[int]:
    """Indices of ``wanted`` equally spaced viewpoints out of ``available`` (all when None or
    not fewer)."""
    if not wanted or wanted >= available:
        return list(range(available))
    return np.unique(
        np.round(np.linspace(0, available, wanted, endpoint=False)).astype(int)
    ).tolist()


def check_viewpoints(objects: list[TemplateObject], wanted: int | None, path: str) -> None:
    """Refuse ``--viewpoints`` outside 1 .. the fewest viewpoints an object of ``path`` has (the
    subset would silently be all of them, while the run records the number asked for)."""
    if wanted is None or not objects:
        return
    fewest = min(objects, key=lambda o: o.num_viewpoints)
    if not 1 <= wanted <= fewest.num_viewpoints:
        raise InputError(
            f"--viewpoints must be in 1..{fewest.num_viewpoints} (object {fewest.category_id} "
            f"has {fewest.num_viewpoints}), got {wanted}",
            path,
        )


def load_objects(
    objects: list[TemplateObject] | str | os.PathLike,
    root: str | os.PathLike | None = None,
    viewpoints: int | None = None,
) -> dict[int, EnrolledObject]:
    """Read every object's template images and masks (paths relative to ``root``); with
    ``viewpoints``, keep that many equally spaced viewpoints. ``objects`` is a template list
    read by :func:`flowverify.formats.load_templates`, or the path of one (``OBJECTS.json``, as
    ``enroll`` writes it), whose paths are then relative to its folder unless ``root`` is given."""
    if isinstance(objects, str | os.PathLike):
        root = Path(objects).parent if root is None else root
        objects = load_templates(objects)
    if root is None:
        raise InputError("load_objects: a template list needs the root its paths are relative to")
    out = {}
    for obj in objects:
        idx = viewpoint_subset(obj.num_viewpoints, viewpoints)
        images, masks = [], []
        for i in idx:
            images.append(read_image(Path(root) / obj.image_files[i]))
            m = read_mask(Path(root) / obj.mask_files[i])
            if m is None:
                raise InputError(
                    f"object {obj.category_id} ({obj.category_name}): cannot read mask",
                    str(Path(root) / obj.mask_files[i]),
                )
            if m.shape != images[-1].shape[:2] or not (m > 0).any():
                raise InputError(
                    f"object {obj.category_id}: mask is empty or not the size of its image",
                    obj.mask_files[i],
                )
            if min(m.shape[:2]) < MIN_SIDE:
                raise InputError(
                    f"object {obj.category_id}: template smaller than {MIN_SIDE} x {MIN_SIDE} pixels",
                    obj.image_files[i],
                )
            masks.append(m > 0)
        out[obj.category_id] = EnrolledObject(
            obj.category_id, obj.category_name, images, masks, obj.negative
        )
    return out
