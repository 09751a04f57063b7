"""Every command on adversarial files and option values, in-process (``main``), against the
refusal contract: exit 2 with one ``flowverify: error:`` line and no traceback, inputs unchanged
(sha256 before and after), nothing new in the folder (no partial output, no temporary file).

A case that is still valid runs (exit 0 or 1: its inputs must be unchanged too). The commands that
load neural models (``verify``, ``show``, ``detect``) have their model loading replaced by a
sentinel that ends the case as "reached the work": every check they make before it is fuzzed,
nothing of the models is.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flowverify.cli import main

from fuzz_strategies import malformed_image, malformed_json
from fuzzcount import record
from hostile import eval_world, image_world, snapshot

# bounded for CI (the suite's time); FLOWVERIFY_FUZZ_EXAMPLES=2000 for a longer hunt
FUZZ = settings(
    max_examples=int(os.environ.get("FLOWVERIFY_FUZZ_EXAMPLES", 60)),
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.function_scoped_fixture,
    ],
)


class ReachedWork(Exception):
    """Raised where a command would load a model: its inputs passed every check."""


def _reached(*args, **kwargs):
    raise ReachedWork


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    """Bytes of every valid input file: ``{"ev": {name: bytes}, "img": {name: bytes}}``."""
    ev = eval_world(tmp_path_factory.mktemp("ev"))
    args = ["calibrate", "--gt", ev / "gt.json", "--dets", ev / "dets.json", "--score"]
    args += [f"{ev}/FPrec.json:0.5", "--target-precision", "0.3", "-o", ev / "T.json"]
    assert main([str(a) for a in args]) == 0
    img = image_world(tmp_path_factory.mktemp("img"))
    (img / "config.json").write_text(json.dumps({"thresholds": {"SMatches": 0.1}}))
    read = lambda folder: {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}  # noqa: E731
    return {"ev": read(ev), "img": read(img)}


@pytest.fixture
def no_models(monkeypatch):
    from flowverify.detect.api import Detector
    from flowverify.verify import verifier

    monkeypatch.setattr(verifier, "Verifier", _reached)
    monkeypatch.setattr(Detector, "from_pretrained", _reached)


def run_case(
    target: str, files: dict[str, bytes], argv: list[str], capsys, updates: tuple = ()
) -> str:
    """Write ``files`` to a fresh folder, run ``argv`` (``{d}`` is the folder) and check the
    contract; return the outcome. ``updates``: inputs the command legitimately rewrites when it
    succeeds (enroll's template list); a refusal must leave them unchanged too."""
    folder = Path(tempfile.mkdtemp(prefix="flowverify-fuzz-cli-"))
    try:
        for name, blob in files.items():
            (folder / name).write_bytes(blob)
        before = snapshot(folder)
        capsys.readouterr()
        try:
            rc = main([a.format(d=folder) for a in argv])
        except ReachedWork:
            rc = None
        out = capsys.readouterr()
        assert "Traceback" not in out.err + out.out
        after = snapshot(folder)
        for name, digest in before.items():
            if not (name in updates and rc in (0, 1)):
                assert after.get(name) == digest, f"input {name} changed"
        assert not [n for n in after if n.endswith(".tmp") or "/.tmp" in n], after
        if rc is None:
            outcome = "reached the work"
        elif rc == 2:
            assert out.err.startswith("flowverify: error:"), out.err
            assert out.err.count("\n") == 1, out.err
            assert after == before, "a refused command wrote something"
            outcome = "refused"
        else:
            assert rc in (0, 1), rc
            outcome = f"ran (exit {rc})"
        record(target, outcome)
        return outcome
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _slot(data, world: dict[str, bytes], names: list[str]) -> dict[str, bytes]:
    """``world`` with one of ``names`` replaced by an adversarial variant."""
    name = data.draw(st.sampled_from(names), label="file")
    files = dict(world)
    if name.endswith(".png"):
        files[name] = malformed_image(data, world[name])
    else:
        files[name] = malformed_json(data, json.loads(world[name]))
    return files


EVAL_COMMANDS = {
    "evaluate": (["evaluate", "{d}/gt.json", "{d}/dets.json", "--pr-plot", "{d}/pr.png"],
                 ["gt.json", "dets.json"]),
    "simobj": (["simobj", "{d}/dets.json", "--viewpoints", "3", "-o", "{d}/s.json"],
               ["dets.json"]),
    "rerank": (["rerank", "{d}/dets.json", "--score", "{d}/FPrec.json:0.5", "-o", "{d}/r.json"],
               ["dets.json", "FPrec.json"]),
    "tune": (["tune", "{d}/gt.json", "{d}/dets.json", "--score", "{d}/FPrec.json", "--grid",
              "0,0.5", "--jobs", "1", "--csv", "{d}/g.csv", "-o", "{d}/b.json"],
             ["gt.json", "dets.json", "FPrec.json"]),
    "ablate": (["ablate", "{d}/gt.json", "{d}/dets.json", "--score", "{d}/FPrec.json:0.5",
                "--jobs", "1", "--md", "{d}/a.md"], ["gt.json", "dets.json", "FPrec.json"]),
    "calibrate": (["calibrate", "--gt", "{d}/gt.json", "--dets", "{d}/dets.json", "--score",
                   "{d}/FPrec.json:0.5", "--target-precision", "0.3", "-o", "{d}/t.json"],
                  ["gt.json", "dets.json", "FPrec.json"]),
    "apply": (["apply", "{d}/T.json", "--dets", "{d}/dets.json", "--score", "{d}/FPrec.json",
               "-o", "{d}/a.json"], ["T.json", "T.json", "dets.json", "FPrec.json"]),
}  # fmt: skip


@pytest.mark.parametrize("command", sorted(EVAL_COMMANDS))
@FUZZ
@given(data=st.data())
def test_evaluation_commands_on_malformed_files(worlds, capsys, command, data):
    argv, names = EVAL_COMMANDS[command]
    run_case(command, _slot(data, worlds["ev"], names), argv, capsys)


VERIFY = [
    "--coco",
    "{d}/images.json",
    "--image-root",
    "{d}",
    "--dets",
    "{d}/dets.json",
    "--objects",
    "{d}/objects.json",
    "--matcher",
    "sift",
    "--config",
    "{d}/config.json",
]
IMAGE_COMMANDS = {
    "verify": (["verify", *VERIFY, "--jobs", "1", "--out-dir", "{d}/out"],
               ["images.json", "dets.json", "objects.json", "config.json", "scene.png",
                "obj1_0.png", "obj1_0_mask.png"]),
    "show": (["show", *VERIFY, "--ids", "0,1", "-o", "{d}/show.png"],
             ["images.json", "dets.json", "objects.json", "config.json", "scene.png"]),
    "detect": (["detect", "--objects", "{d}/objects.json", "--coco", "{d}/images.json",
                "--image-root", "{d}", "-o", "{d}/d.json"],
               ["images.json", "objects.json", "obj2_1.png", "obj2_1_mask.png"]),
    "enroll": (["enroll", "--out", "{d}/objects.json", "new", "{d}/photo.png",
                "{d}/photo_rgba.png"], ["objects.json", "photo.png", "photo_rgba.png"]),
}  # fmt: skip


@pytest.mark.parametrize("command", sorted(IMAGE_COMMANDS))
@FUZZ
@given(data=st.data())
def test_image_commands_on_malformed_files(worlds, capsys, no_models, command, data):
    argv, names = IMAGE_COMMANDS[command]
    updates = ("objects.json",) if command == "enroll" else ()
    run_case(command, _slot(data, worlds["img"], names), argv, capsys, updates)


TRICKY = st.one_of(
    st.sampled_from(["0", "-1", "1", "2", "nan", "inf", "-inf", "1e400", "", " ", "1.5", "0x10",
                     "１", "9" * 30, "-0", "1,2", "true", "None"]),
    st.integers(-(10**12), 10**12).map(str),
    st.floats().map(str),
)  # fmt: skip
OPTIONS = [
    ("simobj", ["simobj", "{d}/dets.json", "-o", "{d}/s.json"], ["--viewpoints", "--iou"]),
    ("evaluate", ["evaluate", "{d}/gt.json", "{d}/dets.json"], ["--iou", "--max-dets", "--cat-ids"]),
    ("calibrate", ["calibrate", "--gt", "{d}/gt.json", "--dets", "{d}/dets.json", "-o",
                   "{d}/t.json"], ["--target-precision", "--delta", "--max-per-image", "--cuts",
                                   "--starts", "--seed"]),
    ("rerank", ["rerank", "{d}/dets.json", "-o", "{d}/r.json"], ["--score {d}/FPrec.json:"]),
]  # fmt: skip


@pytest.mark.parametrize("case", OPTIONS, ids=[c[0] for c in OPTIONS])
@FUZZ
@given(data=st.data())
def test_option_values(worlds, capsys, case, data):
    command, argv, options = case
    option = data.draw(st.sampled_from(options), label="option")
    value = data.draw(TRICKY, label="value")
    if option.endswith(":"):  # a threshold glued to its file
        extra = [option.split()[0], option.split()[1] + value]
    else:
        extra = [option, value]
    run_case(f"{command} options", worlds["ev"], [*argv, *extra], capsys)
