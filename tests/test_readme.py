"""The README's quickstart, run verbatim: its code blocks marked ``<!-- quickstart -->`` are
extracted and executed on photos made from the built-in benchmark (three views of one product
on a plain background, as a phone would take them, and three of its scenes), so the quickstart
cannot go stale. The service's block is checked to parse, not served."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, shared_data_dir

BLOCK = re.compile(r"<!-- quickstart(?P<tag>: \w+)? -->\n```(?P<lang>\w+)\n(?P<code>.*?)```", re.S)
OBJECT = "axzensa_jar_2"  # a rendered product of the synthetic test split
VIEWS = (0, 5, 10)  # of its 15 template views: three sides
# the photos to search: two scenes that hold the object, one that does not
SCENES = {"kitchen": "test_00001", "desk": "test_00006", "shelf": "test_00002"}


def readme_blocks() -> list[tuple[str, str, str]]:
    """(tag, language, code) of every quickstart block, in the README's order."""
    text = (REPO / "README.md").read_text()
    return [(m["tag"] or "", m["lang"], m["code"]) for m in BLOCK.finditer(text)]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> tuple[Path, dict]:
    """``photos/mug_{0,1,2}.jpg`` and ``scenes/{kitchen,desk,shelf}.jpg`` in a folder, and the
    object's ground-truth box in each scene that holds it."""
    import cv2

    from flowverify.cli import main

    data = shared_data_dir()
    if not (data / "bsds500").exists():
        pytest.skip(f"bsds500 not found under {data}")
    bench = tmp_path_factory.mktemp("bench") / "synthetic-tiny"
    args = ["bench", "generate", "--family", "synthetic", "--preset", "tiny", "--out", str(bench)]
    assert main([*args, "--splits", "test", "--scenes", "7", "--data", str(data)]) == 0
    entry = next(
        e
        for e in json.loads((bench / "objects_test.json").read_text())
        if e["category_name"] == OBJECT
    )
    folder = tmp_path_factory.mktemp("quickstart")
    (folder / "photos").mkdir()
    (folder / "scenes").mkdir()
    for i, view in enumerate(VIEWS):
        rgb = cv2.imread(str(bench / entry["image_files"][view]))
        mask = cv2.imread(str(bench / entry["mask_files"][view]), cv2.IMREAD_GRAYSCALE) > 127
        photo = np.where(mask[..., None], rgb, np.array([235, 232, 228], np.uint8))  # a plain wall
        cv2.imwrite(str(folder / "photos" / f"mug_{i}.jpg"), photo, [cv2.IMWRITE_JPEG_QUALITY, 90])
    gt = json.loads((bench / "test" / "gt.json").read_text())
    truth = {}
    for name, image_id in SCENES.items():
        shutil.copy(
            bench / "test" / "images" / f"{image_id}.jpg", folder / "scenes" / f"{name}.jpg"
        )
        boxes = [
            a["bbox"]
            for a in gt["annotations"]
            if a["image_id"] == image_id and a["category_id"] == entry["category_id"]
        ]
        if boxes:
            truth[f"{name}.jpg"] = boxes[0]
    assert set(truth) == {"kitchen.jpg", "desk.jpg"}
    return folder, truth


def _iou(a, b) -> float:
    ax1, ay1, bx1, by1 = a[0] + a[2], a[1] + a[3], b[0] + b[2], b[1] + b[3]
    w = max(0.0, min(ax1, bx1) - max(a[0], b[0]))
    h = max(0.0, min(ay1, by1) - max(a[1], b[1]))
    return w * h / (a[2] * a[3] + b[2] * b[3] - w * h)


def _run(inputs, tmp_path, command: list[str]) -> subprocess.CompletedProcess:
    """Run in a copy of the inputs, with this interpreter's ``flowverify`` first on the PATH."""
    folder, _ = inputs
    work = tmp_path / "work"
    shutil.copytree(folder, work)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    done = subprocess.run(command, cwd=work, env=env, capture_output=True, text=True)
    assert done.returncode == 0, f"{command[0]} block failed:\n{done.stdout}\n{done.stderr}"
    return done


def test_the_readme_has_the_quickstart_blocks():
    langs = [(tag, lang) for tag, lang, _ in readme_blocks()]
    assert langs == [("", "bash"), ("", "python"), (": service", "bash")]
    python = readme_blocks()[1][2]
    assert len([line for line in python.splitlines() if line.strip()]) <= 10
    assert "from flowverify import" in python


@pytest.mark.slow
def test_the_quickstart_shell_block_finds_the_object(inputs, tmp_path):
    _, truth = inputs
    (_, _, code), *_ = readme_blocks()
    _run(inputs, tmp_path, ["bash", "-euo", "pipefail", "-c", code])
    found = tmp_path / "work" / "found"
    images = json.loads((found / "images.json").read_text())["images"]
    results = json.loads((found / "results.json").read_text())
    assert len(list((found / "pictures").iterdir())) == len(SCENES)
    assert "<img" in (found / "index.html").read_text()
    for name, box in truth.items():
        (image_id,) = [i["id"] for i in images if Path(i["file_name"]).name == name]
        passed = [r["bbox"] for r in results if r["image_id"] == image_id and r["passed"]]
        assert any(_iou(b, box) >= 0.5 for b in passed), f"the object is not found in {name}"


@pytest.mark.slow
def test_the_quickstart_python_block_finds_the_object(inputs, tmp_path):
    _, truth = inputs
    code = readme_blocks()[1][2]
    out = _run(inputs, tmp_path, [sys.executable, "-c", code]).stdout
    # one line per detection: "scenes/kitchen.jpg mug [x, y, w, h] 0.83 True []"
    found = re.findall(r"^scenes/(\S+) mug \[([^\]]+)\] ([0-9.e-]+) (True|False) ", out, re.M)
    assert {name for name, *_ in found} == {"kitchen.jpg", "desk.jpg"}
    assert all(0 <= float(p) <= 1 for *_, p, _ in found)
    assert all(float(p) > 0.5 for *_, p, ok in found if ok == "True")  # the operating point
    for name, box in truth.items():
        passed = [
            [float(v) for v in b.split(",")] for n, b, _, ok in found if n == name and ok == "True"
        ]
        assert any(_iou(b, box) >= 0.5 for b in passed), f"the object is not found in {name}"


def test_the_service_block_parses():
    from flowverify.cli import build_parser

    code = readme_blocks()[2][2]
    commands = [shlex.split(line) for line in code.splitlines() if line.startswith("flowverify ")]
    assert commands
    for words in commands:
        build_parser().parse_args(words[1:])  # a stale option is a usage error


def _table_rows(text: str) -> dict[str, list[str]]:
    """``{first cell: the other cells}`` of every Markdown table row (bold marks dropped)."""
    rows = {}
    for line in text.splitlines():
        if line.startswith("| ") and not line.startswith("|---"):
            cells = [c.strip().strip("*").strip() for c in line.strip().strip("|").split("|")]
            rows.setdefault(cells[0], cells[1:])
    return rows


def _report_rows(path: Path, section: str) -> dict[str, str]:
    """``{Table 1 method: "mAP / max precision"}`` of a family's section of a demo report."""
    text = path.read_text()
    part = re.split(r"(?m)^## ", text)
    body = next(p for p in part if p.splitlines()[0].strip() == section)
    rows = _table_rows(body.split("### AP per test object")[0])
    return {k: f"{v[0]} / {v[1]}" for k, v in rows.items() if len(v) >= 2 and k != "Method"}


def test_the_readme_results_are_the_committed_demo_report():
    """The README's benchmark tables are the rows of `flowverify demo --preset small`'s report,
    as committed in docs/demo (its first command shows what the README says)."""
    readme = (REPO / "README.md").read_text()
    demo = REPO / "docs" / "demo"
    tables = {
        "eth80": _report_rows(demo / "report_eth80.md", "eth80"),
        "synthetic": _report_rows(demo / "report_synthetic.md", "synthetic"),
        "eth80-shifted": _report_rows(demo / "report_transfer.md", "eth80-shifted"),
        "synthetic-shifted": _report_rows(demo / "report_transfer.md", "synthetic-shifted"),
    }
    results = readme.split("**On the built-in benchmark**")[1].split("On the authors'")[0]
    first, shifted = results.split("On the **shifted** test splits")
    checked = 0
    for text, families, skip in (
        (first, ("eth80", "synthetic"), 2),
        (shifted, ("eth80-shifted", "synthetic-shifted"), 0),
    ):
        for method, cells in _table_rows(text).items():
            name = method.split(" (")[0]
            if name == "method" or name not in tables[families[0]]:
                continue
            for family, cell in zip(families, cells[skip:], strict=True):
                assert cell == tables[family][name], f"{method}, {family}"
                checked += 1
    assert checked >= 12  # every row of both tables is one of the report's
