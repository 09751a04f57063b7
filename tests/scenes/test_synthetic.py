"""The synthetic family: determinism, splits by look-alike family, templates and boxes."""

import json

import pytest

from flowverify.scenes.synthetic import MEMBERS, SPLIT_FAMILIES, TEMPLATE_AZIMUTHS

from conftest import generate_twice, shared_data_dir


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = generate_twice(tmp_path_factory, "synthetic", "bsds500")
    return out / "a", out / "b"


def test_same_seed_same_bytes(bench):
    a, b = bench
    for f in (
        "test/gt.json",
        "val/images/val_00002.jpg",
        "objects_val.json",
        "templates/"
        + json.loads((a / "objects_val.json").read_text())[0]["image_files"][3].split("/")[-1],
    ):
        assert (a / f).read_bytes() == (b / f).read_bytes()


def test_catalogue_and_splits(bench):
    a, _ = bench
    splits = {
        s: json.loads((a / f"objects_{s}.json").read_text()) for s in ("train", "val", "test")
    }
    assert sum(len(v) for v in splits.values()) == MEMBERS * sum(SPLIT_FAMILIES.values())
    families = {s: {o["family"] for o in v} for s, v in splits.items()}
    assert (
        not (families["train"] & families["val"])
        and not (families["train"] & families["test"])
        and not (families["val"] & families["test"])
    )
    for entries in splits.values():  # every family has look-alike members in its own split
        counts = {}
        for o in entries:
            counts[o["family"]] = counts.get(o["family"], 0) + 1
        assert min(counts.values()) >= 2
        views = len(TEMPLATE_AZIMUTHS)
        assert all(len(o["image_files"]) == views == len(o["mask_files"]) for o in entries)
    gt = json.loads((a / "val" / "gt.json").read_text())
    ids = {o["category_id"] for o in splits["val"]}
    assert gt["annotations"] and {x["category_id"] for x in gt["annotations"]} <= ids
    for x in gt["annotations"]:
        bx, by, bw, bh = x["bbox"]
        assert bw > 0 and bh > 0 and bx >= 0 and by >= 0 and bx + bw <= 960 and by + bh <= 540
        assert 5 <= x["pose"]["elevation"] <= 45


def test_training_pairs_have_exact_flow():
    from flowverify.scenes.synthetic import SyntheticPairs

    data = shared_data_dir()
    if not (data / "bsds500").exists():
        pytest.skip("BSDS500 not found")
    pairs = SyntheticPairs(data, "val", seed=0)
    a, b = pairs.sample(3), pairs.sample(3)
    assert all((a[k] == b[k]).all() for k in ("template", "crop", "flow", "valid"))  # seeded
    for i in range(3):
        s = pairs.sample(i)
        assert s["template"].shape == s["crop"].shape == (256, 256, 3)
        assert s["valid"].any() and not (s["valid"] & (s["mask"] == 0)).any()
        f = s["flow"][s["valid"]]
        assert (f >= 0).all() and (f < 256).all()  # visible points land inside the crop
        assert abs(s["azimuth_diff"]) <= 60


def test_ground_truth_loads_with_unique_ids(bench):
    from flowverify.formats import load_ground_truth

    for split in ("train", "val", "test"):
        gt = load_ground_truth(bench[0] / split / "gt.json")  # refuses duplicate annotation ids
        assert len(set(gt.ann_ids.tolist())) == len(gt.ann_ids) > 0


def test_one_split_writes_its_own_files_only_and_the_same_bytes(bench, tmp_path):
    from flowverify.cli import main

    a, _ = bench
    out = tmp_path / "val-only"
    args = ["bench", "generate", "--family", "synthetic", "--preset", "tiny", "--out", str(out)]
    assert main([*args, "--data", str(shared_data_dir()), "--splits", "val", "--scenes", "1"]) == 0
    assert not (out / "objects_train.json").exists() and not (out / "objects_test.json").exists()
    assert (out / "objects_val.json").read_bytes() == (a / "objects_val.json").read_bytes()
    files = [
        f for o in json.loads((out / "objects_val.json").read_text()) for f in o["image_files"]
    ]
    assert sorted(p.name for p in (out / "templates").glob("*-???.png")) == sorted(
        f.split("/")[-1] for f in files
    )
    for f in files[:3] + files[-3:]:
        assert (out / f).read_bytes() == (a / f).read_bytes()
