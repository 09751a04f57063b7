"""The shifted families (``bench generate --shift realistic``): every shift at its stated rate,
determinism, the same objects and splits, views the templates cover, labels in the ground truth."""

import json

import numpy as np
import pytest

from flowverify.errors import InputError
from flowverify.scenes import shifts
from flowverify.scenes.eth80 import COVERED, UNSEEN, _angle
from flowverify.scenes.stats import bench_stats, shift_rates

from conftest import shared_data_dir


def _within(k: int, n: int, rate: float, sigmas: float = 4.0) -> bool:
    return abs(k - n * rate) <= sigmas * np.sqrt(n * rate * (1 - rate)) + 1


@pytest.mark.parametrize("unit", ["scene", "object", "enrolled"])
def test_every_shift_is_drawn_at_its_stated_rate(unit):
    rng = np.random.default_rng(0)
    n = 4000
    drawn = [shifts.draw(rng, unit) for _ in range(n)]
    for s in (s for s in shifts.SHIFTS if s.unit == unit):
        k = sum(s.name in d for d in drawn)
        assert _within(k, n, s.rate), (s.name, k / n, s.rate)


def test_parameters_cover_the_stated_ranges():
    rng = np.random.default_rng(1)
    objects = [shifts.draw(rng, "object") for _ in range(3000)]
    scenes = [shifts.draw(rng, "scene") for _ in range(3000)]
    turns = np.array([d["rotation"] for d in objects if "rotation" in d])
    for quarter in (90, 180, 270):  # on its side, upside down, on its other side
        assert (np.abs(turns - quarter) <= 5).mean() > 0.15
    quality = [d["jpeg_low"] for d in scenes if "jpeg_low" in d]
    assert min(quality) == 40 and max(quality) == 60
    large = [d["large"] for d in objects if "large" in d]
    assert 0.4 <= min(large) and max(large) <= 0.6 and max(large) > 0.59
    gains = [d["exposure"][0] for d in scenes if "exposure" in d]
    assert min(gains) < 0.55 and max(gains) > 1.55


def test_an_unknown_shift_is_refused():
    with pytest.raises(InputError, match="unknown shift"):
        shifts.check("cartoon")


def test_pose_turns_and_scales_the_view():
    rgb = np.zeros((40, 100, 3), np.uint8)
    mask = np.ones((40, 100), bool)
    out_rgb, out_mask = shifts.pose(rgb, mask, {"rotation": 90.0}, 300)
    assert out_mask.shape[0] == 300 and abs(out_mask.shape[1] - 120) <= 6  # standing up
    assert out_rgb.shape[:2] == out_mask.shape


def _generate(out, family, extra=()):
    from flowverify.cli import main

    data = shared_data_dir()
    args = ["bench", "generate", "--family", family, "--preset", "tiny", "--shift", "realistic"]
    assert main([*args, "--out", str(out), "--data", str(data), *extra]) == 0


@pytest.fixture(scope="module")
def eth80(tmp_path_factory):
    if not (shared_data_dir() / "eth80").exists():
        pytest.skip("eth80 not found")
    out = tmp_path_factory.mktemp("shifted-eth80")
    for name in ("a", "b"):
        _generate(out / name, "eth80")
    return out


def test_shifted_eth80_is_byte_deterministic(eth80):
    for f in ("test/gt.json", "val/images/val_00003.jpg", "objects_val.json"):
        assert (eth80 / "a" / f).read_bytes() == (eth80 / "b" / f).read_bytes()
    objs = json.loads((eth80 / "a" / "objects_test.json").read_text())
    for f in objs[0]["image_files"] + objs[0]["mask_files"]:
        assert (eth80 / "a" / f).read_bytes() == (eth80 / "b" / f).read_bytes()


def test_shifted_eth80_keeps_the_objects_and_splits(eth80, tiny_eth80):
    for split in ("val", "test"):
        plain = json.loads((tiny_eth80 / f"objects_{split}.json").read_text())
        shifted = json.loads((eth80 / "a" / f"objects_{split}.json").read_text())
        assert [o["category_id"] for o in plain] == [o["category_id"] for o in shifted]
    ids = {
        s: {o["category_id"] for o in json.loads((eth80 / "a" / f"objects_{s}.json").read_text())}
        for s in ("val", "test")
    }
    assert not ids["val"] & ids["test"]


def test_shifted_eth80_enrols_five_views_and_shows_covered_ones(eth80):
    objs = {
        o["category_id"]: o
        for s in ("train", "val", "test")
        for o in json.loads((eth80 / "a" / f"objects_{s}.json").read_text())
    }
    assert {len(o["image_files"]) for o in objs.values()} == {shifts.VIEWS}
    unseen = 0
    for split in ("train", "val", "test"):
        for a in json.loads((eth80 / "a" / split / "gt.json").read_text())["annotations"]:
            centre = objs[a["category_id"]]["enrolment"]["view"]
            view = a["view"].split("-", 1)[1]
            if "unseen_view" in a["shifts"]:
                unseen += 1
                assert _angle(view, centre) > UNSEEN and a["iscrowd"] == 1  # not a target
            else:
                assert 0 < _angle(view, centre) <= COVERED
            # the enrolment's shifts of its object are in its labels
            for k in ("template_occluder", "rough_mask"):
                assert (k in a["shifts"]) == (k in objs[a["category_id"]]["enrolment"])
    assert unseen > 0


def test_stats_state_each_shift(eth80):
    text = bench_stats(eth80 / "a")
    for s in shifts.SHIFTS:
        assert f"| {s.name} | {s.group} | {s.unit} | {s.rate:.2f} |" in text


@pytest.mark.slow
@pytest.mark.parametrize("family", ["eth80", "synthetic"])
def test_every_shift_is_present_at_its_stated_rate(tmp_path, family):
    """Measured in generated ground truth (60 scenes of the val and test splits)."""
    if not (shared_data_dir() / "eth80").exists():
        pytest.skip("shared data not found")
    _generate(tmp_path / "b", family, ["--scenes", "60", "--splits", "val", "test"])
    for name, (k, n) in shift_rates(tmp_path / "b").items():
        assert n > 0 and _within(k, n, shifts.BY_NAME[name].rate), (name, k, n)


@pytest.mark.slow
def test_shifted_synthetic_is_byte_deterministic_and_covered(tmp_path):
    for name in ("a", "b"):
        _generate(tmp_path / name, "synthetic", ["--splits", "test"])
    for f in ("test/gt.json", "test/images/test_00004.jpg", "objects_test.json"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()
    objs = {
        o["category_id"]: o for o in json.loads((tmp_path / "a" / "objects_test.json").read_text())
    }
    for a in json.loads((tmp_path / "a" / "test" / "gt.json").read_text())["annotations"]:
        centre = objs[a["category_id"]]["enrolment"]["azimuth"]
        off = abs((a["pose"]["azimuth"] - centre + 180) % 360 - 180)
        assert off >= 120 if "unseen_view" in a["shifts"] else off <= 40.01
