"""Benchmark family ``synthetic``: rendered household products in real photos.

Catalogue (default 20 families x 3 members = 60 objects): a family shares a shape (a box of
given proportions, a can, or a jar: a rounded, convex solid of revolution) and its brand, logo,
layout and barcode; members differ in colours and product name: look-alikes. Splits are by
family (12 / 4 / 4 families = 36 / 12 / 12 objects), so look-alikes compete within a split and
test objects never appear in training. Templates: 15 views equally spaced in azimuth at 20
degrees elevation, 256 px on white, with masks. Scenes: as the eth80 family, with each object
rendered at a random azimuth, elevation (5-45 degrees), roll and light direction.
Shifted (``shift="realistic"``, :mod:`flowverify.scenes.shifts`): five templates 5 degrees apart
about one azimuth (``NARROW``), rendered on an enrolment photo and cut by its mask; scenes show the
object within 40 degrees of that azimuth, or, as the separate ``unseen_view`` case, 120-240
degrees from it, with the shifts' rates and ranges.
"""

from __future__ import annotations

import glob
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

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
from flowverify.scenes.render import (
    View,
    box,
    correspondences,
    cylinder,
    render,
    revolution,
    rotation,
)
from flowverify.scenes.textures import TEX_H, TEX_W, family_spec, texture

PRESETS = {"tiny": 8, "small": 100, "full": 2000}
SPLIT_FAMILIES = {"train": 12, "val": 4, "test": 4}
MEMBERS = 3
TEMPLATE_AZIMUTHS = tuple(range(0, 360, 24))
TEMPLATE_ELEVATION = 20


def _shape(kind: str, dims: tuple):
    if kind == "box":
        return box(*dims, TEX_W, TEX_H)
    if kind == "can":
        return cylinder(*dims, TEX_W, TEX_H)
    r, h = dims
    return revolution(
        [(h / 2, 0.45 * r), (h / 2 - 0.15 * h, 0.9 * r), (h / 2 - 0.3 * h, r), (-h / 2, r)],
        TEX_W,
        TEX_H,
    )


def catalogue(seed: int, photos: list[str]) -> list[dict]:
    """Objects with ids 1..60: family, split, shape and texture (generated on demand)."""
    rng = np.random.default_rng([seed, 99])
    objs = []
    f = 0
    for split, n in SPLIT_FAMILIES.items():
        for _ in range(n):
            kind = ("box", "can", "jar")[f % 3]
            if kind == "box":
                dims = (
                    float(rng.uniform(0.08, 0.2)),
                    float(rng.uniform(0.12, 0.3)),
                    float(rng.uniform(0.04, 0.12)),
                )
            else:
                dims = (float(rng.uniform(0.03, 0.07)), float(rng.uniform(0.1, 0.25)))
            spec = family_spec(rng)
            photo = photos[int(rng.integers(len(photos)))]
            for m in range(MEMBERS):
                objs.append(
                    {
                        "id": len(objs) + 1,
                        "name": f"{spec['brand'].lower()}_{kind}_{m}",
                        "family": f,
                        "split": split,
                        "kind": kind,
                        "dims": dims,
                        "spec": spec,
                        "member": m,
                        "photo": photo,
                    }
                )
            f += 1
    return objs


def _texture(o: dict) -> np.ndarray:
    img = cv2.imread(o["photo"], cv2.IMREAD_COLOR)
    return texture(o["spec"], o["member"], cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


def render_object(
    o: dict,
    tex: np.ndarray,
    azimuth: float,
    elevation: float,
    roll: float,
    size: int,
    light=(0.3, -0.5, -1.0),
):
    """``(rgb, mask)`` of the object filling about 80 % of a ``size`` x ``size`` canvas."""
    faces = _shape(o["kind"], o["dims"])
    extent = 2 * max(np.abs(f.corners).max() for f in faces) * 1.05
    fpx = 0.8 * size / extent * 1.0
    k = np.array([[fpx, 0, size / 2], [0, fpx, size / 2], [0, 0, 1.0]])
    rgb, owner = render(
        faces,
        tex,
        View(k, rotation(azimuth, elevation, roll), np.array([0, 0, 1.0])),
        (size, size),
        light,
    )
    return rgb, owner >= 0


def enrolment(seed: int, o: dict) -> dict:
    """An object's enrolment in the shifted family: the centre azimuth of its templates
    (``azimuth``) and its enrolment shifts (:func:`shifts.enrolment`)."""
    azimuth = round(float(np.random.default_rng([seed, 78, o["id"]]).uniform(0, 360)), 2)
    return {"azimuth": azimuth, **shifts.enrolment(seed, o["id"])}


NARROW = (-10, -5, 0, 5, 10)  # the shifted family's template azimuths about the centre


def _template_views(o: dict, tex: np.ndarray, entry: dict | None, photos: list[str], seed: int):
    """``[(file tag, viewpoint name, rgb on white, mask)]`` of one object's templates; ``entry``: its enrolment
    draws in the shifted family (:func:`enrolment`), rendered on one enrolment photo."""
    if entry is None:
        out = []
        for az in TEMPLATE_AZIMUTHS:
            rgb, mask = render_object(o, tex, az, TEMPLATE_ELEVATION, 0.0, 256)
            rgb[~mask] = 255
            out.append((f"{az:03d}", f"{az:03d}-{TEMPLATE_ELEVATION:02d}", rgb, mask))
        return out
    rng = np.random.default_rng([seed, 79, o["id"]])
    photo = background(rng, photos)
    photo = cv2.resize(photo[:, :HEIGHT], (256, 256), interpolation=cv2.INTER_AREA)
    out = []
    for k, d in enumerate(NARROW):
        az = (entry["azimuth"] + d) % 360
        rgb, mask = render_object(o, tex, az, TEMPLATE_ELEVATION, 0.0, 256)
        shown = photo.copy()
        shown[mask] = rgb[mask]
        rgb, mask = shifts.enrol_view(shown, mask, entry, k, rng)
        out.append((f"v{k}", f"{az:06.2f}-{TEMPLATE_ELEVATION:02d}", rgb, mask))
    return out


def write_templates(
    out: Path,
    objs: list[dict],
    textures: dict,
    splits: tuple[str, ...] | None = None,
    enrolled: dict | None = None,
    photos: list[str] | None = None,
    seed: int = 0,
) -> None:
    """Every object's template views and ``objects_{split}.json``, for the ``splits`` asked for
    (all when None): a split's files are the same whichever others are written. ``enrolled``:
    ``{object id: its enrolment draws}`` in the shifted family, ``photos`` its backgrounds."""
    (out / "templates").mkdir(parents=True, exist_ok=True)
    lists: dict[str, list] = {s: [] for s in SPLIT_FAMILIES if splits is None or s in splits}
    for o in objs:
        if o["split"] not in lists:
            continue
        entry = None if enrolled is None else enrolled[o["id"]]
        files, masks, names = [], [], []
        for tag, name, rgb, mask in _template_views(o, textures[o["id"]], entry, photos, seed):
            f, mf = f"templates/{o['name']}-{tag}.png", f"templates/{o['name']}-{tag}-mask.png"
            cv2.imwrite(str(out / f), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(out / mf), mask.astype(np.uint8) * 255)
            files.append(f)
            masks.append(mf)
            names.append(name)
        lists[o["split"]].append(
            {
                "category_id": o["id"],
                "category_name": o["name"],
                "image_files": files,
                "mask_files": masks,
                "vp_names": names,
                "split": o["split"],
                "family": o["family"],
                **({} if entry is None else {"enrolment": entry}),
            }
        )
    for split, entries in lists.items():
        write_json_atomic(out / f"objects_{split}.json", entries, indent=1)


def _scene_pose(rng: np.random.Generator, entry: dict | None, unseen: bool) -> tuple:
    """``(azimuth, elevation, roll)`` of an object in a scene: any azimuth (unshifted), within
    40 degrees of its templates' centre (shifted), or with ``unseen`` 120-240 degrees from it."""
    if entry is None:
        az = float(rng.uniform(0, 360))
    else:
        az = entry["azimuth"] + (
            180 + float(rng.uniform(-60, 60)) if unseen else float(rng.uniform(-40, 40))
        )
    return az % 360 if entry is not None else az, float(rng.uniform(5, 45)), float(rng.normal(0, 8))


def make_scene(
    rng: np.random.Generator,
    catalogue_objs: list[dict],
    distractors: list[dict],
    textures: dict,
    backgrounds: list[str],
    enrolled: dict | None = None,
):
    """One scene; ``enrolled`` (``{object id: its enrolment draws}``) makes it a shifted one."""
    scene = background(rng, backgrounds)
    owner = np.full((HEIGHT, WIDTH), -1, np.int32)
    placed, boxes = [], []
    scene_shifts = shifts.draw(rng, "scene") if enrolled is not None else {}
    for o, annotated in scene_items(rng, catalogue_objs, distractors):
        drawn = shifts.draw(rng, "object") if enrolled is not None else {}
        entry = None if enrolled is None else enrolled[o["id"]]
        az, el, roll = _scene_pose(rng, entry, "unseen_view" in drawn)
        if entry is None:
            size = int(np.exp(rng.uniform(np.log(50), np.log(480))))
        else:
            longest = shifts.side(drawn, rng)
            size = int(longest / 0.6) + 8  # the render fills at most about 80 % of its canvas
        light = (float(rng.normal(0.3, 0.5)), float(rng.uniform(-1, 0)), -1.0)
        rgb, mask = render_object(o, textures[o["id"]], az, el, roll, size, light)
        if entry is None:
            x, y = place(rng, mask)
        else:
            rgb, mask = shifts.pose(rgb, mask, drawn, longest)
            x, y = shifts.place(rng, mask, drawn)
        paste(scene, owner, len(placed), object_photometric(rgb, rng), mask, x, y)
        if entry is not None:
            box = (x, y, mask.shape[1], mask.shape[0])
            shifts.occlude(scene, owner, rng, drawn, box, backgrounds)
            boxes.append((drawn, box))
        placed.append(
            {
                "category_id": o["id"],
                "annotated": annotated,
                "full_pixels": int(mask.sum()),
                "pose": {
                    "azimuth": round(az, 2),
                    "elevation": round(el, 2),
                    "roll": round(roll, 2),
                },
                "family": o["family"],
                **({} if entry is None else {"shifts": shifts.labels(scene_shifts, drawn, entry)}),
            }
        )
    anns = visible_annotations(owner, placed)
    if enrolled is None:
        return finish(scene, rng), anns
    shifts.shadows(scene, rng, boxes)
    return shifts.finish(scene, rng, scene_shifts), anns


def generate(
    data: str | os.PathLike,
    out: str | os.PathLike,
    preset: str = "tiny",
    seed: int = 0,
    progress=None,
    splits: tuple[str, ...] | None = None,
    scenes: int | None = None,
    shift: str | None = None,
) -> dict:
    """Write the family; return a summary. Same seed, same bytes. ``shift="realistic"``: the
    shifted variant (:mod:`flowverify.scenes.shifts`)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: {sorted(PRESETS)}")
    data, out = Path(data), Path(out)
    bsds = data / "bsds500" / "images"
    photos = sorted(glob.glob(str(bsds / "train" / "*.jpg")))
    backgrounds = {
        "train": photos,
        "val": sorted(glob.glob(str(bsds / "val" / "*.jpg"))),
        "test": sorted(glob.glob(str(bsds / "test" / "*.jpg"))),
    }
    if out.exists():
        shutil.rmtree(out)
    objs = catalogue(seed, photos)
    textures = {o["id"]: _texture(o) for o in objs}
    enrolled = None if shift is None else {o["id"]: enrolment(seed, o) for o in objs}
    write_templates(out, objs, textures, splits, enrolled, photos, seed)
    summary = {"family": "synthetic", "preset": preset, "seed": seed, **shifts.summary_key(shift)}

    def make(si, split, catalogue_objs, distractors, k):
        rng = np.random.default_rng([seed, 10 + si, k])
        return make_scene(rng, catalogue_objs, distractors, textures, backgrounds[split], enrolled)

    def category(o):
        return {"id": o["id"], "name": o["name"], "supercategory": o["kind"]}

    summary["splits"] = write_splits(
        out, objs, SPLIT_FAMILIES, scenes or PRESETS[preset], make, category, progress, splits
    )
    write_json_atomic(out / "summary.json", summary, indent=2)
    return summary


def _view(
    o: dict,
    size: int,
    azimuth: float,
    elevation: float,
    roll: float,
    scale: float = 0.8,
    offset=(0.0, 0.0),
) -> tuple:
    faces = _shape(o["kind"], o["dims"])
    extent = 2 * max(np.abs(f.corners).max() for f in faces) * 1.05
    fpx = scale * size / extent
    k = np.array(
        [[fpx, 0, size / 2 + offset[0] * size], [0, fpx, size / 2 + offset[1] * size], [0, 0, 1.0]]
    )
    return faces, View(k, rotation(azimuth, elevation, roll), np.array([0, 0, 1.0]))


class SyntheticPairs:
    """FlowMatchNet training and evaluation pairs with *exact* flow: a template view of a
    catalogue object and a detector-like crop of the same object at another pose (azimuth within
    ``max_azimuth`` of the template's, elevation 5-45 degrees, roll), framed with jitter, pasted
    on a real photo, with lighting, an occluder at times, blur, noise and JPEG. ``sample(i)``
    depends only on (seed, split, i) and returns the keys of stage 1 plus ``azimuth_diff``."""

    def __init__(
        self,
        data: str | os.PathLike,
        split: str = "train",
        seed: int = 0,
        max_azimuth: float = 60.0,
    ):
        data = Path(data)
        photos = sorted(glob.glob(str(data / "bsds500" / "images" / "train" / "*.jpg")))
        self.backgrounds = sorted(
            glob.glob(
                str(
                    data / "bsds500" / "images" / ("train" if split == "train" else split) / "*.jpg"
                )
            )
        )
        self.objects = [o for o in catalogue(seed, photos) if o["split"] == split]
        self.textures: dict = {}
        self.split, self.seed, self.max_azimuth = split, seed, max_azimuth

    def _texture(self, o: dict) -> np.ndarray:
        if o["id"] not in self.textures:
            self.textures[o["id"]] = _texture(o)
        return self.textures[o["id"]]

    def sample(self, index: int) -> dict:
        rng = np.random.default_rng([self.seed, 50 + list(SPLIT_FAMILIES).index(self.split), index])
        o = self.objects[int(rng.integers(len(self.objects)))]
        tex = self._texture(o)
        t_az = float(rng.choice(TEMPLATE_AZIMUTHS))
        faces, tv = _view(o, 256, t_az, TEMPLATE_ELEVATION, 0.0)
        template, t_owner = render(faces, tex, tv, (256, 256))
        mask = t_owner >= 0
        template[~mask] = 255
        d_az = float(rng.uniform(-self.max_azimuth, self.max_azimuth))
        _, cv = _view(
            o,
            256,
            t_az + d_az,
            float(rng.uniform(5, 45)),
            float(rng.normal(0, 8)),
            scale=float(rng.uniform(0.6, 0.95)),
            offset=tuple(rng.normal(0, 0.05, 2)),
        )
        light = (float(rng.normal(0.3, 0.5)), float(rng.uniform(-1, 0)), -1.0)
        obj, c_owner = render(faces, tex, cv, (256, 256), light)
        crop = background(rng, self.backgrounds)
        crop = cv2.resize(crop[:HEIGHT, :HEIGHT], (256, 256), interpolation=cv2.INTER_AREA)
        shown = c_owner >= 0
        crop[shown] = object_photometric(obj, rng)[shown]
        occluded = np.zeros((256, 256), bool)
        if rng.random() < 0.3:
            cv2.circle(
                occ := np.zeros((256, 256), np.uint8),
                tuple(int(v) for v in rng.uniform(0, 256, 2)),
                int(rng.uniform(25, 70)),
                1,
                -1,
            )
            occluded = occ.astype(bool)
            crop[occluded] = np.asarray(rng.integers(0, 255, 3), np.uint8)
            c_owner = np.where(occluded, -1, c_owner)
        flow, valid = correspondences(faces, tv, t_owner, cv, c_owner)
        jpg = finish(np.pad(crop, ((0, HEIGHT - 256), (0, WIDTH - 256), (0, 0))), rng)
        crop = cv2.cvtColor(
            cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
        )[:256, :256]
        flow = np.nan_to_num(flow, nan=0.0)
        return {
            "template": template,
            "mask": mask.astype(np.uint8),
            "crop": crop,
            "flow": flow.astype(np.float32),
            "valid": valid & mask,
            "azimuth_diff": d_az,
            "rotation_deg": d_az,
        }
