"""The mesh rasteriser and ``bench import-bop`` on a tiny BOP folder the tests make
(:mod:`bop_world`): masks against the known geometry, the COCO ground truth against the BOP
annotations, the templates through the project's own readers, and bad folders refused."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import bop_world

from flowverify.cli import main
from flowverify.errors import InputError
from flowverify.scenes.mesh import read_ply, render, visible_masks


@pytest.fixture(scope="module")
def bop(tmp_path_factory):
    return bop_world.make_bop(tmp_path_factory.mktemp("bop"))


def test_a_box_renders_where_its_corners_project(tmp_path):
    mesh = bop_world.box_mesh((20.0, 10.0, 5.0), (255, 0, 0))
    r = render(mesh, np.eye(3), (0.0, 0.0, 400.0), bop_world.K, bop_world.SIZE)
    # the front face (z = -5 mm, 395 mm away): x in 80 +- 20 * 260 / 395, y in 60 +- 10 * 260 / 395
    ys, xs = np.nonzero(r.mask)
    assert (
        abs(xs.min() - (80 - 20 * 260 / 395)) <= 1.0
        and abs(xs.max() - (80 + 20 * 260 / 395)) <= 1.0
    )
    assert (
        abs(ys.min() - (60 - 10 * 260 / 395)) <= 1.0
        and abs(ys.max() - (60 + 10 * 260 / 395)) <= 1.0
    )
    assert np.allclose(r.depth[r.mask], 395.0)  # the nearest face wins every pixel
    assert (r.rgb[r.mask] == (255, 0, 0)).all() and not r.rgb[~r.mask].any()
    behind = render(mesh, np.eye(3), (0.0, 0.0, -400.0), bop_world.K, bop_world.SIZE)
    assert not behind.mask.any()  # behind the camera: nothing drawn


def test_a_nearer_object_hides_a_farther_one():
    big, small = (
        bop_world.box_mesh((20.0, 20.0, 5.0), (255, 0, 0)),
        bop_world.box_mesh((10.0, 10.0, 5.0), (0, 0, 255)),
    )
    near = render(big, np.eye(3), (0.0, 0.0, 300.0), bop_world.K, bop_world.SIZE)
    far = render(small, np.eye(3), (0.0, 0.0, 500.0), bop_world.K, bop_world.SIZE)
    seen_near, seen_far = visible_masks([near, far])
    assert np.array_equal(seen_near, near.mask) and not seen_far.any()


def test_ascii_and_binary_ply_read_the_same(tmp_path):
    mesh = bop_world.box_mesh((3.0, 2.0, 1.0), (10, 20, 30))
    for binary in (False, True):
        path = tmp_path / f"m{int(binary)}.ply"
        bop_world.write_ply(path, mesh, binary)
        got = read_ply(path)
        assert np.allclose(got.vertices, mesh.vertices) and np.array_equal(got.faces, mesh.faces)
        assert np.array_equal(got.colours, mesh.colours)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("not a mesh", "not a PLY file"),
        (
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n",
            "vertex and face",
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
            "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
            "end_header\n0 0 0\n3 0 1 2\n",
            "a vertex that does not exist",
        ),
    ],
)
def test_a_bad_ply_is_refused_with_its_name(tmp_path, text, message):
    path = tmp_path / "bad.ply"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as err:
        read_ply(path)
    assert "bad.ply" in str(err.value)


def test_import_bop_writes_a_benchmark_every_command_reads(bop, tmp_path, capsys):
    from flowverify.formats.templates import load_templates
    from flowverify.verify.objects import load_objects

    scene, models = bop
    out = tmp_path / "bench"
    argv = ["bench", "import-bop", str(scene), "--models", str(models), "--out", str(out)]
    assert main([*argv, "--test-from", "8", "--enrol", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    # enrolled from the val frames (0, 3, 7): the first eligible one, never evaluated
    assert summary["enrolment_frames"] == {"1": [0], "2": [0]}
    val = json.loads((out / "val" / "gt.json").read_text())
    test = json.loads((out / "test" / "gt.json").read_text())
    assert [i["id"] for i in val["images"]] == [3, 7] and [i["id"] for i in test["images"]] == [
        10,
        12,
    ]
    info = json.loads((scene / "scene_gt_info.json").read_text())
    for gt in (val, test):
        for a in gt["annotations"]:
            row = info[str(a["image_id"])][a["category_id"] - 1]
            assert a["iscrowd"] == int(row["visib_fract"] < 0.1)
            if not a["iscrowd"]:
                assert a["bbox"] == row["bbox_visib"]
    # object 2, hidden behind object 1 in frame 7, is ignored there
    hidden = [a for a in val["annotations"] if a["image_id"] == 7 and a["category_id"] == 2]
    assert hidden[0]["iscrowd"] == 1
    # the templates: the project's readers take them, and each mask is the object's shape
    for split in ("val", "test"):
        objects = load_objects(load_templates(out / f"objects_{split}.json"), out)
        assert sorted(objects) == [1, 2]
    for obj in objects.values():
        rgb, mask = obj.images[0], obj.masks[0]
        colour = np.array(bop_world.OBJECTS[obj.category_id][1])
        on = np.abs(rgb.astype(int) - colour).sum(-1) < 60  # the object's own colour
        assert (mask & on).sum() / (mask | on).sum() > 0.85
    # its ground truth is COCO: the boxes themselves as detections are perfect
    dets = [
        {
            "image_id": a["image_id"],
            "category_id": a["category_id"],
            "bbox": a["bbox"],
            "score": 1.0,
        }
        for a in test["annotations"]
        if not a["iscrowd"]
    ]
    (tmp_path / "dets.json").write_text(json.dumps(dets))
    capsys.readouterr()
    assert (
        main(["evaluate", str(out / "test" / "gt.json"), str(tmp_path / "dets.json"), "--json"])
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert result["map"] == pytest.approx(1.0)


def test_import_bop_reads_mask_visib_where_the_set_has_it(bop, tmp_path):
    import shutil

    from flowverify.scenes.bop import import_bop

    scene, models = bop
    copy = tmp_path / "test" / "000001"
    shutil.copytree(scene, copy)
    (copy / "mask_visib").mkdir()
    for im in bop_world.FRAMES:
        for j in range(2):  # every pixel: not the box's rendered shape
            m = np.full((bop_world.SIZE[1], bop_world.SIZE[0]), 255, np.uint8)
            cv2.imwrite(str(copy / "mask_visib" / f"{im:06d}_{j:06d}.png"), m)
    import_bop(copy, models, tmp_path / "out", test_from=8, enrol=1)
    entry = json.loads((tmp_path / "out" / "objects_val.json").read_text())[0]
    mask = cv2.imread(str(tmp_path / "out" / entry["mask_files"][0]), cv2.IMREAD_GRAYSCALE) > 127
    assert mask.all()  # the given mask over the whole crop, not the box's shape and margin


def test_import_bop_refuses_a_broken_folder(bop, tmp_path, capsys):
    import shutil

    scene, models = bop
    copy = tmp_path / "test" / "000001"
    shutil.copytree(scene, copy)
    (copy / "scene_gt.json").unlink()
    argv = ["bench", "import-bop", str(copy), "--models", str(models), "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    assert "scene_gt.json" in capsys.readouterr().err
    shutil.copy(scene / "scene_gt.json", copy)
    assert main([*argv, "--enrol-frames", "1:0;2:99"]) == 2  # a frame the scene lacks
    assert "object 2: enrolment frames [99] are not in the scene" in capsys.readouterr().err
    assert main([*argv, "--enrol-frames", "1-0"]) == 2
    assert "--enrol-frames: expected OBJ:ID" in capsys.readouterr().err
