"""The Ray engine on a private single-machine Ray (``ray.init``): byte-identical outputs,
a killed actor, an unreadable image.

What is compared: every file ``verify --out-dir`` writes (``verified.json``, ``config.json``, the
score files of ``--all-scores``), byte for byte, between ``--engine local --jobs 2`` (a fork pool,
one torch thread per worker) and ``--engine ray`` (actors with one torch thread each).
"""

import os
import signal
import tempfile

import pytest

ray = pytest.importorskip("ray")
pytest.importorskip("skimage")
pytest.importorskip("torch")

from flowverify.cli import main  # noqa: E402
from flowverify.engine.jobs import VerifySpec, encode_verdict  # noqa: E402
from flowverify.engine.ray_engine import RayEngine  # noqa: E402
from flowverify.formats import load_detections  # noqa: E402
from flowverify.formats.atomic import read_json  # noqa: E402
from flowverify.verify.batch import image_paths_from_coco, verify_detections  # noqa: E402

from worlds import verify_scenes, verify_world  # noqa: E402

pytestmark = pytest.mark.slow  # a Ray head and actors


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root, dets = verify_world(tmp_path_factory.mktemp("world"))
    images, detections = verify_scenes(root, dets, 5)
    return root, images, detections


@pytest.fixture(scope="module")
def local_ray():
    """A private Ray instance of 2 CPUs on 127.0.0.1, shut down after the module (its session
    folder under a short /tmp name: Ray's unix sockets must fit in 107 characters)."""
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        object_store_memory=100 * 2**20,
        _temp_dir=temp,
        _node_ip_address="127.0.0.1",
        logging_level="WARNING",
    )
    try:
        yield
    finally:
        ray.shutdown()


def _verify_args(root, images, dets, out, *extra):
    args = ["verify", "--coco", str(images), "--image-root", str(root), "--dets", str(dets)]
    return [*args, "--objects", str(root / "objects.json"), "--out-dir", str(out), *extra]


def _files(folder) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize(
    "extra",
    [
        ["--matcher", "flowmatchnet", "--all-scores"],  # every score of every test, floats
        ["--matcher", "sift"],  # verdict mode, the default
    ],
)
def test_ray_outputs_are_byte_identical_to_the_local_pool(
    scenes, local_ray, tmp_path, capsys, extra
):
    root, images, dets = scenes
    local, rayed = tmp_path / "local", tmp_path / "ray"
    assert main(_verify_args(root, images, dets, local, *extra, "--jobs", "2")) == 1
    local_err = capsys.readouterr().err
    args = _verify_args(root, images, dets, rayed, *extra, "--engine", "ray")
    assert main([*args, "--actors", "2", "--shard-images", "2"]) == 1  # the broken image
    ray_err = capsys.readouterr().err
    assert _files(rayed) == _files(local)
    names = set(_files(local))
    assert {"verified.json", "config.json"} <= names
    if "--all-scores" in extra:
        assert {"FColor.json", "FRigid.json", "SimObj.json"} <= names
    # the unreadable image is reported (and its detection failed) as by the local engine
    skipped = [line for line in local_err.splitlines() if line.startswith("skipped image")]
    assert skipped == ["skipped image 99: " + skipped[0].split(": ", 1)[1]]
    assert [line for line in ray_err.splitlines() if line.startswith("skipped image")] == skipped
    assert "computed 3 shards, resumed 0" in ray_err  # 6 images, 2 per shard
    assert not (tmp_path / "ray.shards").exists()  # the work folder goes once merged


def test_a_killed_actor_is_restarted_and_the_output_is_complete(scenes, local_ray, tmp_path):
    root, images, dets_file = scenes
    dets = load_detections(dets_file)
    paths = image_paths_from_coco(read_json(images), root)
    spec = VerifySpec(str(root / "objects.json"), "sift")
    killed = []

    def kill_first_worker(engine, shard, result):
        if not killed:  # the worker that delivered first still has a shard in flight
            killed.append(result["pid"])
            os.kill(result["pid"], signal.SIGKILL)

    engine = RayEngine(
        actors=2, shard_images=1, work_dir=tmp_path / "work", on_shard=kill_first_worker
    )
    verdicts, skipped = engine.verify(spec, dets, paths)
    assert len(killed) == 1
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)  # the process is gone
    assert killed[0] in engine.actor_pids
    # a restarted actor (a new process) computed the shards the dead one had
    assert engine.stats["result_pids"] - set(engine.actor_pids)
    assert engine.stats["computed"] == engine.stats["shards"] == 6
    want, want_skipped = verify_detections(spec.build(), dets, paths, jobs=2, progress=False)
    assert [encode_verdict(v) for v in verdicts] == [encode_verdict(v) for v in want]
    assert skipped == want_skipped and [img for img, _ in skipped] == [99]
    engine.finish()
    assert not (tmp_path / "work").exists()


def test_ray_detect_is_byte_identical_to_local(tiny_eth80, local_ray, tmp_path, capsys):
    """``detect``: the same results file (ids 1..N in image order) from both engines, with a
    corrupt image reported and skipped by both; the same torch threads (``--threads 1``)."""
    import json
    import shutil

    root = tmp_path / "bench"
    shutil.copytree(tiny_eth80, root, ignore=shutil.ignore_patterns("val"))
    gt = read_json(root / "test" / "gt.json")
    gt["images"] = gt["images"][:4]  # 4 images keep the test short; the 4th is made corrupt
    (root / "test" / "gt4.json").write_text(json.dumps(gt))
    (root / gt["images"][3]["file_name"]).write_bytes(b"broken")
    args = ["detect", "--objects", str(root / "objects_test.json"), "--top-k", "5"]
    args += ["--coco", str(root / "test" / "gt4.json"), "--image-root", str(root)]
    args += ["--threads", "1"]
    assert main([*args, "-o", str(tmp_path / "local.json")]) == 1
    local_err = capsys.readouterr().err
    ray_args = ["--engine", "ray", "--actors", "2", "--shard-images", "2"]
    assert main([*args, "-o", str(tmp_path / "ray.json"), *ray_args]) == 1
    ray_err = capsys.readouterr().err
    local = (tmp_path / "local.json").read_bytes()
    assert (tmp_path / "ray.json").read_bytes() == local
    records = read_json(tmp_path / "local.json")
    assert [r["id"] for r in records] == list(range(1, 3 * 5 + 1))  # 3 readable images
    skipped = [line for line in local_err.splitlines() if line.startswith("skipped image")]
    assert len(skipped) == 1 and gt["images"][3]["file_name"].split("/")[-1] in skipped[0]
    assert [line for line in ray_err.splitlines() if line.startswith("skipped image")] == skipped
    assert "computed 2 shards" in ray_err and not (tmp_path / "ray.json.shards").exists()
