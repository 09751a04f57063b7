"""The engines without Ray: the choice of engine, the shard plan and merge, the work folder."""

import json
import sys

import numpy as np
import pytest

from flowverify.cli import main
from flowverify.engine import make_engine
from flowverify.engine.jobs import encode_verdict, merge_verify, verify_shards
from flowverify.engine.shards import ShardStore, default_work_dir, fingerprint
from flowverify.errors import InputError
from flowverify.evaluate.worlds import random_world
from flowverify.formats import Detections
from flowverify.verify.verdict import Verdict


def test_engine_ray_without_ray_is_one_line_naming_the_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails as when it is not installed
    args = ["verify", "--coco", "c.json", "--image-root", ".", "--dets", "d.json"]
    args += ["--objects", "o.json", "--out-dir", str(tmp_path / "out"), "--engine", "ray"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'pip install -c constraints.txt -e ".[ray]"' in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"address": "auto"}, "--ray-address need --engine ray"),  # Ray options on local
        ({"actors": 2, "shard_images": 3}, "--actors, --shard-images need"),
        ({"work_dir": "w"}, "--work-dir need"),
    ],
)
def test_ray_options_are_refused_with_the_local_engine(options, message):
    with pytest.raises(InputError, match=message):
        make_engine("local", **options)


def _verdict(i: int) -> Verdict:
    nan = float("nan")
    return Verdict(
        {"SimObj": [0.1 * i, nan], "FColor": [1 / 3, 2.0**-40]},
        i % 2,
        i % 3 == 0,
        [f"r{i}"],
        probability=None if i % 2 else 1 / (3 + i),  # a probability to the last bit, or none
    )


def test_a_verdict_crosses_the_shard_files_whole():
    import json

    from flowverify.engine.jobs import decode_verdict

    for i in range(4):
        v = _verdict(i)
        back = decode_verdict(json.loads(json.dumps(encode_verdict(v))))
        assert (back.passed, back.best_viewpoint, back.reasons) == (
            v.passed,
            v.best_viewpoint,
            v.reasons,
        )
        assert back.probability == v.probability
        assert json.dumps(back.scores) == json.dumps(v.scores)


def test_shards_cover_each_image_once_and_the_merge_restores_the_input_order():
    gt, records = random_world(3, n_images=9, string_ids=True)
    dets = Detections.from_records(records)
    paths = {img["id"]: f"{img['file_name']}" for img in gt["images"]}
    shards = verify_shards(dets, paths, 2)
    images = [img for s in shards for img, _, _ in s["images"]]
    assert len(images) == len(set(images)) == len(dets.by_image())
    assert all(len(s["images"]) <= 2 for s in shards)
    # a fake verifier's verdicts per shard, by input position: the merge puts them back
    results = []
    for s in shards:
        indices = [i for _, _, idx in s["images"] for i in idx]
        assert [r["id"] for r in s["dets"]] == [records[i]["id"] for i in indices]
        verdicts = [encode_verdict(_verdict(i)) for i in indices]
        results.append(
            {"indices": indices, "verdicts": json.loads(json.dumps(verdicts)), "skipped": []}
        )
    merged, skipped = merge_verify(len(dets), results)
    assert skipped == []
    for i, v in enumerate(merged):
        want = _verdict(i)
        assert v.passed == want.passed and v.best_viewpoint == want.best_viewpoint
        assert v.reasons == want.reasons
        assert np.array_equal(v.scores["SimObj"], want.scores["SimObj"], equal_nan=True)
        assert v.scores["FColor"] == want.scores["FColor"]  # floats exact through JSON


def test_a_missing_image_is_refused_before_any_shard():
    _, records = random_world(4, n_images=3)
    dets = Detections.from_records(records)
    with pytest.raises(InputError, match="not in the images file"):
        verify_shards(dets, {}, 4)


def test_work_folder_resumes_its_own_run_and_refuses_another(tmp_path):
    objects = tmp_path / "objects.json"
    objects.write_text("[]")
    key = fingerprint("verify", {"matcher": "sift"}, [str(objects)], [{"images": []}])
    work = default_work_dir(tmp_path / "out")
    assert work.name == "out.shards"
    store = ShardStore(work, "verify", key, 3)
    store.write(0, {"indices": [0]})
    store.write(2, {"indices": [2]})
    (work / "shard-00001.json").write_text('{"fingerprint": "')  # a torn file: computed again
    assert ShardStore(work, "verify", key, 3).done() == [0, 2]
    # the same options over other input bytes: another fingerprint, refused
    objects.write_text("[ ]")
    other = fingerprint("verify", {"matcher": "sift"}, [str(objects)], [{"images": []}])
    assert other != key
    with pytest.raises(InputError, match="shards of another run"):
        ShardStore(work, "verify", other, 3)
    store.remove()
    assert not work.exists()


def test_a_ray_address_that_does_not_answer_is_bad_input(tmp_path, capsys):
    pytest.importorskip("ray")
    import socket

    from flowverify.engine.jobs import VerifySpec

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    gt, records = random_world(5, n_images=2)
    engine = make_engine("ray", address=f"127.0.0.1:{port}", work_dir=tmp_path / "w")
    paths = {img["id"]: img["file_name"] for img in gt["images"]}
    with pytest.raises(InputError, match=r"no Ray cluster answers at 127\.0\.0\.1"):
        engine.verify(VerifySpec("objects.json"), Detections.from_records(records), paths)
    with pytest.raises(InputError, match="HOST:PORT"):
        make_engine("ray", address="nowhere", work_dir=tmp_path / "v").verify(
            VerifySpec("objects.json"), Detections.from_records(records), paths
        )
