import json

import cv2
import numpy as np
import pytest

from flowverify.cli import main
from flowverify.errors import InputError
from flowverify.formats.templates import load_templates
from flowverify.verify.enroll import extract_mask


def _photo(background=(235, 235, 235), noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    img = np.full((160, 200, 3), background, np.float64)
    img += rng.normal(0, noise, img.shape)
    truth = np.zeros((160, 200), bool)
    truth[40:120, 60:150] = True
    img[truth] = rng.uniform(20, 120, (truth.sum(), 3))  # a textured, darker object
    return np.clip(img, 0, 255).astype(np.uint8), truth


@pytest.mark.parametrize(("noise", "method"), [(1.0, "threshold"), (40.0, "grabcut")])
def test_extract_mask(noise, method):
    img, truth = _photo(noise=noise)
    mask, how = extract_mask(img)
    assert how == method
    iou = (mask & truth).sum() / (mask | truth).sum()
    assert iou > 0.85


def test_enroll_cli_alpha_maskfile_and_extracted(tmp_path, capsys):
    img, truth = _photo()
    bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    cv2.imwrite(str(tmp_path / "a.png"), np.dstack([bgr, truth.astype(np.uint8) * 255]))  # alpha
    cv2.imwrite(str(tmp_path / "b.png"), bgr)
    cv2.imwrite(str(tmp_path / "b_mask.png"), truth.astype(np.uint8) * 255)  # mask file
    cv2.imwrite(str(tmp_path / "c.png"), bgr)  # extracted
    out = tmp_path / "objects" / "objects.json"
    assert (
        main(
            [
                "enroll",
                "--out",
                str(out),
                "mug",
                str(tmp_path / "a.png"),
                str(tmp_path / "b.png"),
                str(tmp_path / "c.png"),
            ]
        )
        == 0
    )
    assert main(["enroll", "--out", str(out), "cup", str(tmp_path / "c.png")]) == 0
    objs = load_templates(out)
    assert [o.category_name for o in objs] == ["mug", "cup"] and [o.category_id for o in objs] == [
        1,
        2,
    ]
    entry = json.loads(out.read_text())[0]
    assert entry["mask_sources"] == ["alpha", "mask file", "threshold"]
    for m in entry["mask_files"]:
        assert cv2.imread(str(out.parent / m), cv2.IMREAD_GRAYSCALE).max() == 255
    assert main(["enroll", "--out", str(out), "bad", str(tmp_path / "missing.png")]) == 2
    assert "cannot read image" in capsys.readouterr().err


@pytest.mark.parametrize("suffix", ["_mask.png", "-mask.png"])  # ours, and the benchmark's
def test_enroll_reads_a_mask_file_of_either_naming(tmp_path, capsys, suffix):
    img, truth = _photo()
    cv2.imwrite(str(tmp_path / "v.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    given = np.zeros_like(truth)
    given[10:40, 12:50] = True  # not what extraction would cut: the file's own mask is used
    cv2.imwrite(str(tmp_path / f"v{suffix}"), given.astype(np.uint8) * 255)
    out = tmp_path / "objects.json"
    assert main(["enroll", "--out", str(out), "mug", str(tmp_path / "v.png")]) == 0
    assert "1 view;" in capsys.readouterr().out
    entry = json.loads(out.read_text())[0]
    assert entry["mask_sources"] == ["mask file"]
    kept = cv2.imread(str(out.parent / entry["mask_files"][0]), cv2.IMREAD_GRAYSCALE) > 127
    assert np.array_equal(kept, given)
    other = "-mask.png" if suffix == "_mask.png" else "_mask.png"
    cv2.imwrite(str(tmp_path / f"v{other}"), given.astype(np.uint8) * 255)
    assert (
        main(["enroll", "--out", str(tmp_path / "two.json"), "mug", str(tmp_path / "v.png")]) == 2
    )
    assert "two mask files" in capsys.readouterr().err


def test_load_objects_reads_an_enrolled_list_by_its_path(tmp_path):
    from flowverify.verify.enroll import enroll
    from flowverify.verify.objects import load_objects

    img, _ = _photo()
    cv2.imwrite(str(tmp_path / "p.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    out = tmp_path / "objects" / "objects.json"
    enroll(out, "mug", [str(tmp_path / "p.png")])
    by_path = load_objects(out)  # paths relative to the list's folder
    by_list = load_objects(load_templates(out), out.parent)
    assert list(by_path) == list(by_list) == [1] and by_path[1].name == "mug"
    assert np.array_equal(by_path[1].images[0], img) and np.array_equal(
        by_path[1].masks[0], by_list[1].masks[0]
    )
    with pytest.raises(InputError, match="root"):
        load_objects(load_templates(out))


def test_enroll_negative_round_trips_to_the_enrolled_objects(tmp_path, capsys):
    from flowverify.verify.objects import load_objects

    img, _ = _photo()
    cv2.imwrite(str(tmp_path / "p.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    out = tmp_path / "objects" / "objects.json"
    assert main(["enroll", "--out", str(out), "mug", str(tmp_path / "p.png")]) == 0
    args = ["enroll", "--out", str(out), "--negative", "other mug", str(tmp_path / "p.png")]
    assert main(args) == 0
    assert "negative (distractor) other mug" in capsys.readouterr().out
    entries = json.loads(out.read_text())
    assert "negative" not in entries[0] and entries[1]["negative"] is True
    assert [o.negative for o in load_templates(out)] == [False, True]
    assert [o.negative for o in load_objects(out).values()] == [False, True]
