"""The object store (crash safety with a real process killed by SIGKILL) and upload decoding."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from serve_world import object_photo, png

from flowverify.errors import InputError
from flowverify.io import read_image
from flowverify.serve import images
from flowverify.serve.errors import ApiError
from flowverify.serve.images import decode_image
from flowverify.serve.store import ObjectStore


def _photos(n: int = 2):
    pairs = [object_photo("astronaut", a, 96) for a in range(0, 10 * n, 10)]
    return [p for p, _ in pairs], [m for _, m in pairs]


def test_add_load_remove_and_ids_are_never_reused(tmp_path):
    store = ObjectStore(tmp_path)
    imgs, masks = _photos()
    a = store.add("../../etc/passwd", imgs, masks, ["mask file"] * 2, taken={5})
    assert a["category_id"] == 6  # after the ids of --objects
    assert a["dir"].startswith("objects/") and ".." not in a["dir"]  # the name is only data
    obj = store.load(a)
    assert obj.name == "../../etc/passwd"
    assert all(np.array_equal(x, y) for x, y in zip(obj.images, imgs, strict=True))  # lossless
    assert all(np.array_equal(x, y) for x, y in zip(obj.masks, masks, strict=True))
    with pytest.raises(InputError, match="exists"):
        store.add("../../etc/passwd", imgs, masks, ["alpha"] * 2)
    assert store.remove(6) and not store.remove(6)
    assert not (tmp_path / a["dir"]).exists()
    b = store.add("mug", imgs, masks, ["alpha"] * 2)
    assert b["category_id"] == 7  # 6 was used once: never again
    with pytest.raises(InputError, match="taken or was used"):
        store.add("cup", imgs, masks, ["alpha"] * 2, category_id=6)
    assert [e["category_id"] for e in ObjectStore(tmp_path).entries()] == [7]  # reopened


def test_a_negative_stays_negative_when_the_store_is_reopened(tmp_path):
    store = ObjectStore(tmp_path)
    imgs, masks = _photos(1)
    mug = store.add("mug", imgs, masks, ["alpha"])
    other = store.add("other mug", imgs, masks, ["alpha"], negative=True)
    assert "negative" not in mug and other["negative"] is True  # an old entry has no field
    again = {e["category_name"]: e for e in ObjectStore(tmp_path).entries()}  # a restart
    assert not again["mug"].get("negative", False) and again["other mug"]["negative"]
    assert ObjectStore(tmp_path).load(again["other mug"]).negative
    assert not ObjectStore(tmp_path).load(again["mug"]).negative


@pytest.mark.parametrize(
    "field, value",
    [
        ("negative", "yes"),  # not a bool
        ("dir", "../outside"),  # a folder outside the store
        ("image_files", ["/etc/passwd"]),  # an absolute path
        ("mask_files", ["objects/" + "0" * 32 + "/../../x.png"]),  # climbing out
    ],
)
def test_a_tampered_index_cannot_point_outside_the_store(tmp_path, field, value):
    store = ObjectStore(tmp_path)
    store.add("mug", *_photos(1), ["alpha"])
    index = json.loads((tmp_path / "index.json").read_text())
    index["objects"][0][field] = value
    (tmp_path / "index.json").write_text(json.dumps(index))
    with pytest.raises(InputError, match="unsafe"):
        store.entries()


def test_opening_removes_orphans_of_interrupted_writes(tmp_path):
    store = ObjectStore(tmp_path)
    kept = store.add("mug", *_photos(1), ["alpha"])
    orphan = tmp_path / "objects" / ("f" * 32)
    orphan.mkdir()
    (orphan / "view_0.png").write_bytes(b"half")
    (tmp_path / ".index.json.abc.tmp").write_text("{")
    ObjectStore(tmp_path)
    assert not orphan.exists() and not list(tmp_path.glob(".index.json.*"))
    assert (tmp_path / kept["dir"]).is_dir()


CHILD = """
import sys
import numpy as np
from flowverify.serve.store import ObjectStore
store = ObjectStore(sys.argv[1])
rng = np.random.default_rng(0)
img = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)  # incompressible: slow to write
mask = np.ones((480, 640), bool)
for k in range(10_000):
    store.add(f"object {k}", [img] * 4, [mask] * 4, ["given"] * 4)
    print(k, flush=True)
"""


def test_kill_9_during_enrolment_leaves_the_old_or_the_new_state(tmp_path):
    """A process enrolling objects in a loop is killed at random moments, 12 times; each time
    the store reopens with every object it had confirmed, at most one more, all files intact."""
    rng = random.Random(0)
    confirmed: set[str] = set()
    interrupted = 0  # kills that landed inside an enrolment (its folder written, not indexed)
    for _ in range(12):
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True
        )
        for line in child.stdout:  # let it commit one, then kill at a random moment
            confirmed.add(f"object {line.split()[0]}")
            break
        time.sleep(rng.uniform(0.0, 0.4))
        child.send_signal(signal.SIGKILL)
        out, _ = child.communicate()
        confirmed |= {f"object {line.split()[0]}" for line in out.splitlines()}
        index = json.loads((tmp_path / "index.json").read_text())  # as the kill left it
        listed = {e["dir"].split("/")[1] for e in index["objects"]}
        interrupted += bool({p.name for p in (tmp_path / "objects").iterdir()} - listed)
        store = ObjectStore(tmp_path)  # opening collects what the kill left behind
        names = [e["category_name"] for e in store.entries()]
        assert confirmed <= set(names) and len(names) <= len(confirmed) + 1
        for e in store.entries():
            obj = store.load(e)  # every file of every indexed object reads
            assert len(obj.images) == 4 and obj.masks[0].all()
        live = {e["dir"].split("/")[1] for e in store.entries()}
        assert {p.name for p in (tmp_path / "objects").iterdir()} == live
        # every child starts again at "object 0": empty the store for the next round
        for e in store.entries():
            store.remove(e["category_id"])
        confirmed.clear()
    assert interrupted >= 3  # the test did kill mid-write (9 of 12 when it was written)
    assert ObjectStore(tmp_path).read()[0] > 12  # ids kept growing across all the kills


def test_decoding_matches_read_image(tmp_path):
    rgb, mask = object_photo("coffee", 7, 64)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    rgba = np.dstack([rgb, mask.astype(np.uint8) * 255])
    deep = (rgb.astype(np.uint16) * 200)[..., ::-1]  # 16-bit BGR as written to disk
    cases = {
        "rgb.png": png(rgb),
        "gray.png": png(gray[..., None].repeat(3, 2)),
        "rgba.png": png(rgba),
    }
    cases["deep.png"] = cv2.imencode(".png", deep)[1].tobytes()
    cases["photo.jpg"] = cv2.imencode(".jpg", rgb[..., ::-1])[1].tobytes()
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        assert np.array_equal(decode_image(data, 10**6), read_image(tmp_path / name)), name


def test_a_decompression_bomb_is_refused_before_decoding(monkeypatch):
    bomb = cv2.imencode(".png", np.zeros((6000, 6000), np.uint8))[1].tobytes()
    assert len(bomb) < 200_000  # 36 Mpx in a small upload

    def no_decoding(*args):
        raise AssertionError("the bomb was decoded")

    monkeypatch.setattr(images.cv2, "imdecode", no_decoding)
    with pytest.raises(ApiError) as err:
        decode_image(bomb, 25_000_000)
    assert err.value.status == 413 and "36000000 pixels" in err.value.message


@pytest.mark.parametrize(
    "data, status",
    [
        (b"", 400),  # empty
        (b"hello, world" * 10, 415),  # not an image
        (png(np.zeros((40, 40, 3), np.uint8))[:60], 400),  # a PNG cut short
        # a JPEG cut in its scan (OpenCV would decode the rest grey from a file)
        (cv2.imencode(".jpg", np.full((40, 40, 3), 90, np.uint8))[1].tobytes()[:-40], 400),
        (b"GIF89a" + bytes(100), 415),  # a format we do not take
    ],
)
def test_bad_bytes_are_refused_with_a_status(data, status):
    with pytest.raises(ApiError) as err:
        decode_image(data, 10**6)
    assert err.value.status == status
