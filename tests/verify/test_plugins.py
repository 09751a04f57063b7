"""A verification check registered from outside the package, through the ``flowverify.checks``
entry point group, reaches every place a built-in check does: ``verify --jobs 2`` (worker
processes), the service (a real server process) and a tiny experiment (its grids, tables and
report), with its enrolment hook run and its threshold in the rule."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
sys.path.insert(0, str(Path(__file__).parents[1] / "serve"))  # the service tests' world and server
import serve_world
from serve_world import API_KEY, running

from flowverify.formats.coco import Detections

world = serve_world.world  # a fixture, for pytest

PLUGIN = '''
"""Two checks of a user's own: FKeys reads SIFT's matches and what its enrolment hook kept;
FConf reads only the detector's score, so every matcher feeds it."""
import numpy as np
from flowverify.verify.checks import VerificationCheck

def keypoints(template, view):  # at enrolment: the template's keypoint count
    return max(len(view[0]), 1)

def keys(inputs):  # the share of the template's keypoints matched in the crop
    return float(np.clip(len(inputs.matches.crop_xy) / inputs.prepared, 0.0, 1.0))

def conf(inputs):
    return float(inputs.detector_score) ** 2

FKEYS = VerificationCheck(
    name="FKeys", score=keys, needs=frozenset({"sparse"}), cost=3,
    grid=(0.0, 0.05),
    prepare=keypoints,
)
FCONF = VerificationCheck(
    name="FConf", score=conf, needs=frozenset(), cost=0,
    grid=(0.0, 0.3),
)
'''

BOXES = [
    {"bbox": [150.0, 90.0, 130.0, 130.0], "category_id": 1, "score": 0.9},  # the astronaut
    {"bbox": [150.0, 90.0, 130.0, 130.0], "category_id": 2, "score": 0.5},  # another object's
    {"bbox": [10.0, 10.0, 100.0, 90.0], "category_id": 1, "score": 0.7},  # gravel
]


@pytest.fixture(scope="module")
def plugin(tmp_path_factory) -> Path:
    """A folder holding the plugin module and its distribution's entry points (what ``pip
    install`` of a package declaring them writes); on ``PYTHONPATH`` a process sees it."""
    root = tmp_path_factory.mktemp("plugin")
    (root / "my_checks.py").write_text(PLUGIN)
    info = root / "my_checks-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-checks\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[flowverify.checks]\nFKeys = my_checks:FKEYS\nFConf = my_checks:FCONF\n"
    )
    return root


@pytest.fixture
def registered(plugin, monkeypatch):
    """The plugin visible in this process too (the registry is read once: cleared around)."""
    from flowverify.verify.checks import all_checks

    monkeypatch.syspath_prepend(str(plugin))
    all_checks.cache_clear()
    yield
    all_checks.cache_clear()


def _env(plugin: Path) -> dict:
    path = os.pathsep.join([str(plugin), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path}


def _rule(folder: Path) -> Path:
    rule = folder / "rule.json"
    # FKeys almost never passes (every template keypoint matched), FConf at a detector score of 0.71
    rule.write_text(json.dumps({"thresholds": {"FKeys": 0.999, "FConf": 0.5}}))
    return rule


def test_the_registry_reads_the_plugin(registered):
    from flowverify.verify.checks import all_checks, check
    from flowverify.verify.registry import verifier_tests

    assert list(all_checks())[-2:] == ["FConf", "FKeys"]  # after the built-in ones, by name
    assert verifier_tests("sift") == ("SimObj", "SMatches", "SPrecision", "FConf", "FKeys")
    assert "FConf" in verifier_tests("flowmatchnet") and "FKeys" not in verifier_tests(
        "flowmatchnet"
    )
    assert check("FKeys").prepare is not None


@pytest.mark.slow
def test_verify_with_two_processes_scores_and_applies_the_plugin(
    plugin, registered, world, tmp_path
):
    from flowverify.formats import load_scores, load_templates
    from flowverify.io import read_image
    from flowverify.verify.config import VerifyConfig
    from flowverify.verify.objects import load_objects
    from flowverify.verify.verifier import Verifier

    images = [{"id": k, "file_name": f"scene_{k}.png", "width": 400, "height": 300} for k in (0, 1)]
    (tmp_path / "images.json").write_text(json.dumps({"images": images}))
    dets = [dict(b, image_id=k) for k in (0, 1) for b in BOXES]
    (tmp_path / "dets.json").write_text(json.dumps(dets))
    rule = _rule(tmp_path)
    args = [
        sys.executable, "-m", "flowverify", "verify", "--coco", str(tmp_path / "images.json"),
        "--image-root", str(world), "--dets", str(tmp_path / "dets.json"),
        "--objects", str(world / "objects.json"), "--out-dir", str(tmp_path / "out"),
        "--matcher", "sift", "--config", str(rule), "--jobs", "2", "--all-scores",
    ]  # fmt: skip
    subprocess.run(args, check=True, env=_env(plugin), capture_output=True)
    out = tmp_path / "out"
    verified = json.loads((out / "verified.json").read_text())
    detections = Detections.from_records(dets)
    keys = load_scores(out / "FKeys.json", detections, "FKeys").values
    # the same verdicts and plugin scores as this process's verifier with the plugin
    objects = load_objects(load_templates(world / "objects.json"), world)
    config = VerifyConfig.from_dict(json.loads(rule.read_text()), VerifyConfig.shipped("sift"))
    verifier = Verifier(objects, "sift", config, all_scores=True)
    expected = []
    for k in (0, 1):
        image = read_image(world / f"scene_{k}.png")
        expected += verifier.verify(image, Detections.from_records(dets[3 * k : 3 * k + 3]))
    assert [r["passed"] for r in verified] == [v.passed for v in expected]
    mine = np.array([v.scores["FKeys"] for v in expected])
    assert np.allclose(keys, mine)
    assert np.all((mine >= 0) & (mine <= 1)) and mine.max() > 0  # the hook's count is read
    # the rule holds the plugin's thresholds: the astronaut's box fails FKeys alone, the gravel
    # box FConf (0.7 ** 2 = 0.49 <= 0.5)
    assert [v.scores["FConf"][0] for v in expected[:3]] == pytest.approx([0.81, 0.25, 0.49])
    reasons = [" ".join(r["failed_tests"]) for r in verified]
    assert reasons[0].startswith("FKeys") and "FConf 0.490 <= 0.5" in reasons[2]


@pytest.mark.slow
def test_the_service_scores_the_plugin(plugin, registered, world, tmp_path):
    from flowverify.client import Client
    from flowverify.formats import load_templates
    from flowverify.io import read_image
    from flowverify.verify.config import VerifyConfig
    from flowverify.verify.objects import load_objects
    from flowverify.verify.verifier import Verifier

    rule = _rule(tmp_path)
    args = [
        "--objects", str(world / "objects.json"), "--matcher", "sift", "--config", str(rule),
        "--api-key", API_KEY, "--threads", "1",
    ]  # fmt: skip
    image = read_image(world / "scene_0.png")
    with running(args, tmp_path / "server.log", env=_env(plugin)) as server:
        with Client(server.url, api_key=API_KEY) as client:
            remote = sorted(client.verify(image, BOXES).records, key=lambda r: r["id"])
    objects = load_objects(load_templates(world / "objects.json"), world)
    config = VerifyConfig.from_dict(json.loads(rule.read_text()), VerifyConfig.shipped("sift"))
    boxes = Detections.from_records([dict(b, image_id=0) for b in BOXES])
    mine = Verifier(objects, "sift", config).verify(image, boxes)
    assert [r["passed"] for r in remote] == [v.passed for v in mine]
    for r, v in zip(remote, mine, strict=True):
        assert set(r["scores"]) >= {"FKeys", "FConf"}
        got = [np.nan if x is None else x for x in r["scores"]["FKeys"]]
        assert got == pytest.approx(v.scores["FKeys"], nan_ok=True)


@pytest.mark.slow
def test_a_tiny_experiment_tunes_reports_and_scores_the_plugin(plugin, tiny_eth80, tmp_path):
    from conftest import shared_data_dir

    (tmp_path / "bench").mkdir()
    (tmp_path / "bench" / "eth80-tiny").symlink_to(tiny_eth80)
    settings = {
        "preset": "tiny", "families": ["eth80"], "top_k": 2, "viewpoints": [2],
        "timing_detections": 2, "panels": 0, "xfeat": False, "real_top_k": None,
    }  # fmt: skip
    config = tmp_path / "config.json"
    config.write_text(json.dumps(settings))
    args = [sys.executable, "-m", "flowverify", "experiment", "--config", str(config)]
    args += ["--out", str(tmp_path), "--data", str(shared_data_dir())]
    subprocess.run(args, check=True, env=_env(plugin), capture_output=True)
    fam = json.loads((tmp_path / "summary.json").read_text())["families"]["eth80"]
    # FlowVerify+'s search is given its grid (it may leave it out of the rule it picks); the
    # paper's rows keep the paper's tests
    from flowverify.experiments.config import ExperimentConfig

    with_plugin = subprocess.run(
        [sys.executable, "-c", "from flowverify.experiments.config import ExperimentConfig as E;"
         "print(sorted(E().plus_grids()))"],
        check=True, env=_env(plugin), capture_output=True, text=True,
    ).stdout  # fmt: skip
    assert "FConf" in with_plugin and "FConf" not in ExperimentConfig().plus_grids()
    assert "FConf" not in fam["thresholds"]["FlowVerify"]
    assert not {"FConf", "FKeys"} & set(fam["thresholds"]["SIFTVerify"])
    assert "SIFTVerify/FKeys" in fam["auroc"] and "FlowVerify/FConf" in fam["auroc"]
    assert "FFit, FConf; one instance per image" in (tmp_path / "report.md").read_text()
    for name in ("FConf", "FKeys"):
        assert (tmp_path / "eth80" / "test" / "sift" / f"{name}.json").exists()
