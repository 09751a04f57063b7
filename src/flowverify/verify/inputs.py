"""What ``detect``, ``verify``, ``show`` and ``find`` check before any model is loaded: the scene
images and the objects the detections refer to (:func:`detect_templates`,
:func:`build_verifier`, which then builds the verifier).

Limits are derived from the inputs, not fixed: a box may extend past its image (a detector's
boxes often do), but a box whose side is more than :data:`MAX_BOX_FACTOR` times the image's
larger side would make a crop of that size (``[0, 0, 20000, 20000]`` on a 640 x 480 scene:
1.2 GB) for pixels that are almost all padding; it is refused with its detection named. Image
sizes come from the files' headers (no decoding), so an image above
:data:`flowverify.io.MAX_PIXELS` or one whose size differs from its COCO entry's ``width`` /
``height`` (its boxes would be read in the wrong frame) is refused before the work starts.
"""

from __future__ import annotations

import sys
from pathlib import Path

from flowverify.errors import InputError, entry_label
from flowverify.formats import load_templates
from flowverify.formats.coco import Detections, ImageEntry
from flowverify.formats.outputs import check_outputs
from flowverify.formats.templates import TemplateObject
from flowverify.io import check_pixels
from flowverify.verify import objects as enrolled  # modules: a test may stand in for names
from flowverify.verify import verifier
from flowverify.verify.crop import MAX_BOX_FACTOR


def scene_images(dets: Detections, index: dict[object, ImageEntry], coco_path: str) -> dict:
    """``{image_id: path}`` of the images the detections are on, checked (see module docs)."""
    by_image = dets.by_image()
    missing = [img for img in by_image if img not in index]
    if missing:
        shown = ", ".join(repr(m) for m in missing[:3])
        raise InputError(
            f"{len(missing)} image ids of the detections are not in {coco_path}, e.g. {shown}",
            dets.path,
        )
    paths = {}
    for image_id, rows in by_image.items():
        entry = index[image_id]
        size = check_pixels(entry.path)
        if size is not None and entry.width is not None and entry.height is not None:
            if size != (entry.width, entry.height):
                raise InputError(
                    f"image {image_id!r} is {size[0]} x {size[1]} pixels but {coco_path} says "
                    f"{entry.width} x {entry.height}: its boxes would be read in the wrong frame",
                    entry.path,
                )
        if size is None and entry.width is not None and entry.height is not None:
            size = (entry.width, entry.height)
        if size is not None:
            limit = MAX_BOX_FACTOR * max(size)
            for i in rows:
                w, h = dets.boxes_xywh[i, 2:]
                if max(w, h) > limit:
                    raise InputError(
                        f"box {dets.boxes_xywh[i].tolist()} is more than {MAX_BOX_FACTOR:g} times "
                        f"the {size[0]} x {size[1]} image {image_id!r}",
                        dets.path,
                        entry_label(i, dets.records[i]),
                    )
        paths[image_id] = entry.path
    return paths


def covered_objects(dets: Detections, objects: list[TemplateObject], objects_path: str) -> int:
    """How many detections are of an object without templates; refuse when none has one (the
    run would report "0 of N pass" for a list that does not match the detections)."""
    known = {o.category_id for o in objects}
    unknown = sum(1 for c in dets.category_ids.tolist() if c not in known)
    if len(dets) and unknown == len(dets):
        shown = sorted(set(dets.category_ids.tolist()))[:5]
        raise InputError(
            f"none of the {len(dets)} detections is of an object in this list (detected "
            f"categories {shown}, listed {sorted(known)[:5]})",
            objects_path,
        )
    return unknown


def detect_templates(
    objects_path: str, viewpoints: int | None, source, templates=None, **outputs
) -> list:
    """The templates of ``objects_path`` (``templates``: that list, already read) for detection,
    checked with the images of ``source`` (``outputs``: the keywords of :func:`check_outputs`)
    before any model is loaded."""
    templates = load_templates(objects_path) if templates is None else templates
    templates = [t for t in templates if not t.negative]
    if not templates:
        raise InputError(
            "the object list has no object to detect (negatives are not searched for): "
            "enroll at least one object",
            objects_path,
        )
    enrolled.check_viewpoints(templates, viewpoints, objects_path)
    check_outputs(inputs=[e.path for e in source.index.values()], **outputs)
    return templates


def build_verifier(
    dets,
    source,
    objects_path: str,
    config,
    matcher: str = "flowmatchnet",
    viewpoints: int | None = None,
    outputs=None,
    templates=None,
    objects=None,
    **verifier_options,
):
    """The image paths of ``dets`` (checked against ``source``, an
    :class:`~flowverify.formats.photos.ImageSource`) and the verifier of the objects in
    ``objects_path``; the template files are checked (``outputs``: the keywords of
    :func:`check_outputs`) before they are read and the matcher is loaded. ``templates`` and
    ``objects``: that list and its objects, already read (``find`` reads them once)."""
    templates = load_templates(objects_path) if templates is None else templates
    enrolled.check_viewpoints(templates, viewpoints, objects_path)
    unknown = covered_objects(dets, templates, objects_path)
    paths = scene_images(dets, source.index, source.label)
    root = Path(objects_path).parent
    template_files = [root / f for o in templates for f in (*o.image_files, *o.mask_files)]
    check_outputs(inputs=[*paths.values(), *template_files], **(outputs or {}))
    if unknown:
        print(
            f"warning: {unknown} of {len(dets)} detections are of objects not in {objects_path}; "
            "they fail verification (unknown object)",
            file=sys.stderr,
        )
    if objects is None:
        objects = enrolled.load_objects(templates, root, viewpoints)
    return paths, verifier.Verifier(objects, matcher, config, **verifier_options)
