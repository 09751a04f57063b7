"""``flowverify find`` and the ``--images`` option of detect, verify and show."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from flowverify.cli import main
from flowverify.formats.atomic import read_json
from flowverify.found import picture_name


def test_find_writes_results_the_image_list_pictures_and_a_page(found):
    _, photos, out, code = found
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "config.json", "images.json", "index.html", "pictures", "results.json"
    ]  # fmt: skip
    images = read_json(out / "images.json")
    assert images["image_root"] == str(photos)
    assert [(i["id"], i["file_name"]) for i in images["images"]] == [
        (1, "Scene 2.PNG"), (2, "scene.png")
    ]  # fmt: skip
    results = read_json(out / "results.json")
    assert results and {r["image_id"] for r in results} == {1, 2}
    for r in results:  # the fields verify writes in verified.json
        assert {"passed", "failed_tests", "detector_score", "best_viewpoint", "score"} <= set(r)
        assert r["passed"] or r["failed_tests"]  # a refused detection says why
    accepted = [(r["image_id"], r["category_id"]) for r in results if r["passed"]]
    # the astronaut pasted in the scene is found in both photos; the coffee cup nowhere
    assert {1, 2} == {img for img, cat in accepted if cat == 1}
    assert not [cat for _, cat in accepted if cat == 2]
    for img in images["images"]:
        picture = cv2.imread(str(out / picture_name(img)))
        assert picture is not None and max(picture.shape[:2]) == 800  # 480 x 360, drawn larger
    assert len(list((out / "pictures").iterdir())) == 2
    page = (out / "index.html").read_text()
    assert "http" not in page and "//" not in page.replace("<!DOCTYPE html>", "")  # offline
    found_astronaut = sum(1 for _, cat in accepted if cat == 1)
    # (a duplicate of an accepted box is neither found nor refused)
    refused = sum(
        1 for r in results if r["category_id"] == 1 and not r["passed"] and not r["duplicate"]
    )
    row = f"<tr><td>astronaut</td><td>{found_astronaut}</td><td>{refused}</td><td>2</td></tr>"
    assert row in page
    config = read_json(out / "config.json")
    assert config["detect"]["top_k"] == 100 and config["verify"]["matcher"] == "flowmatchnet"


def test_detect_and_verify_take_the_photos_and_agree_with_find(found, tmp_path):
    world, photos, out, _ = found
    objects = str(world / "objects.json")
    dets = tmp_path / "dets.json"
    assert (
        main(["--quiet", "detect", "--objects", objects, "--images", str(photos), "-o", str(dets)])
        == 0
    )
    results = read_json(out / "results.json")
    key = ("id", "image_id", "category_id", "bbox", "score")
    assert [[d[k] for k in key] for d in read_json(dets)] == [
        [r["id"], r["image_id"], r["category_id"], r["bbox"], r["detector_score"]] for r in results
    ]
    # verify on find's image list, its root read from the file (no --image-root)
    args = ["verify", "--coco", str(out / "images.json"), "--dets", str(dets)]
    assert main([*args, "--objects", objects, "--out-dir", str(tmp_path / "v"), "-q"]) == 0
    verified = read_json(tmp_path / "v" / "verified.json")
    assert [v["passed"] for v in verified] == [r["passed"] for r in results]
    assert [v["failed_tests"] for v in verified] == [r["failed_tests"] for r in results]


def test_show_takes_the_photos(found, tmp_path, capsys):
    world, photos, out, _ = found
    args = ["show", "--images", str(photos), "--dets", str(out / "results.json")]
    args += [
        "--objects",
        str(world / "objects.json"),
        "--ids",
        "999999",
        "-o",
        str(tmp_path / "s.png"),
    ]
    assert main(args) == 2  # the photos and the detections read; the id is not among them
    assert "no detection with id '999999'" in capsys.readouterr().err


def test_find_reports_an_unreadable_photo_and_finishes_the_rest(tmp_path, capsys):
    from worlds import verify_world

    world, _ = verify_world(tmp_path)
    photos = world / "photos"
    photos.mkdir()
    shutil.copy(world / "scene.png", photos / "scene.png")
    shutil.copy(world / "broken.png", photos / "broken.jpg")
    out = tmp_path / "out"
    args = ["find", "--objects", str(world / "objects.json"), str(photos), "--out", str(out)]
    assert main([*args, "--top-k", "2"]) == 1
    err = capsys.readouterr().err
    assert "skipped image 1: " in err and "broken.jpg: cannot read image" in err
    assert [p.name for p in (out / "pictures").iterdir()] == ["0002-scene.jpg"]
    assert {r["image_id"] for r in read_json(out / "results.json")} == {2}
    assert len(read_json(out / "results.json")) == 2  # --top-k
    assert "broken.jpg: " in (out / "index.html").read_text()


def _write(path, data) -> str:
    path.write_text(json.dumps(data))
    return str(path)


@pytest.mark.parametrize(
    "images, message",
    [
        # --image-root belongs to --coco
        (["--images", "PHOTOS", "--image-root", "PHOTOS"], "--image-root goes with --coco"),
        # a COCO file without 'image_root' needs the option
        (["--coco", "COCO"], "--coco needs --image-root"),
        # one or the other
        (["--coco", "COCO", "--images", "PHOTOS"], "not allowed with argument"),
        # a folder without photos
        (["--images", "EMPTY"], "no photos"),
    ],
)
@pytest.mark.parametrize("command", ["detect", "verify", "show"])
def test_image_options_are_refused_in_one_line(tmp_path, capsys, command, images, message):
    (tmp_path / "photos").mkdir()
    cv2.imwrite(str(tmp_path / "photos" / "a.png"), np.full((20, 20, 3), 255, np.uint8))
    (tmp_path / "empty").mkdir()
    paths = {
        "PHOTOS": str(tmp_path / "photos"),
        "EMPTY": str(tmp_path / "empty"),
        "COCO": _write(tmp_path / "coco.json", {"images": [{"id": 1, "file_name": "a.png"}]}),
    }
    objects = _write(tmp_path / "objects.json", [])
    dets = _write(tmp_path / "dets.json", [])
    args = [command, *(paths.get(a, a) for a in images), "--objects", objects]
    args += {
        "detect": ["-o", str(tmp_path / "d.json")],
        "verify": ["--dets", dets, "--out-dir", str(tmp_path / "v")],
        "show": ["--dets", dets, "--ids", "1", "-o", str(tmp_path / "s.png")],
    }[command]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_find_refuses_an_output_folder_it_would_clobber(found, tmp_path, capsys):
    world, photos, _, _ = found
    (tmp_path / "mine.txt").write_text("someone's file")
    objects = str(world / "objects.json")
    assert main(["find", "--objects", objects, str(photos), "--out", str(tmp_path)]) == 2
    assert "holds files this command does not write" in capsys.readouterr().err
    assert main(["find", "--objects", objects, str(photos), "--out", str(world)]) == 2
    assert "lies in this output folder" in capsys.readouterr().err


@pytest.mark.slow
def test_find_calibrates_the_scores_as_detect_does(found, tmp_path, capsys):
    world, photos, _, _ = found
    objects = str(world / "objects.json")
    few = ["find", "--objects", objects, str(photos), "--calibrate-scores"]
    assert main([*few, "--out", str(tmp_path / "few")]) == 2  # 2 photos: refused, nothing written
    assert "8 images at least" in capsys.readouterr().err
    assert not (tmp_path / "few").exists()
    many = tmp_path / "photos"
    many.mkdir()
    for i in range(8):
        shutil.copy(photos / "scene.png", many / f"scene_{i}.png")
    out, dets = tmp_path / "out", tmp_path / "dets.json"
    args = ["--objects", objects, "--calibrate-scores"]
    assert main(["-q", "find", *args, str(many), "--out", str(out), "--top-k", "5"]) == 0
    assert (
        main(["-q", "detect", *args, "--images", str(many), "-o", str(dets), "--top-k", "5"]) == 0
    )
    results, records = read_json(out / "results.json"), read_json(dets)
    assert len(records) == 8 * 5
    key = ("id", "image_id", "category_id", "bbox", "score")
    assert [[d[k] for k in key] for d in records] == [
        [r["id"], r["image_id"], r["category_id"], r["bbox"], r["detector_score"]] for r in results
    ]
    assert read_json(out / "config.json")["detect"]["calibrate_scores"] is True
