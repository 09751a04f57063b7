"""The atheris target (atheris_readers.py), run for a fixed number of iterations from a seed
corpus of valid files; skipped where atheris is not installed (it needs a libFuzzer build)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from flowverify.cli import main

from fuzzcount import record
from hostile import eval_world, image_world

pytestmark = pytest.mark.slow  # a coverage-guided fuzz run

RUNS = int(os.environ.get("FLOWVERIFY_ATHERIS_RUNS", 3000))  # iterations: about 10 s here


def test_atheris_readers(tmp_path):
    pytest.importorskip("atheris")
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    (tmp_path / "ev").mkdir()
    (tmp_path / "img").mkdir()
    ev, world = eval_world(tmp_path / "ev"), image_world(tmp_path / "img")
    args = ["calibrate", "--gt", ev / "gt.json", "--dets", ev / "dets.json", "--score"]
    args += [f"{ev}/FPrec.json:0.5", "--target-precision", "0.3", "-o", ev / "T.json"]
    assert main([str(a) for a in args]) == 0
    for name in ("gt.json", "dets.json", "FPrec.json", "T.json"):
        (corpus / name).write_bytes((ev / name).read_bytes())
    for name in ("objects.json", "images.json", "scene.png", "obj1_0_mask.png"):
        (corpus / name).write_bytes((world / name).read_bytes())
    (corpus / "config.json").write_text(json.dumps({"thresholds": {"FColor": 0.6}}))
    script = Path(__file__).with_name("atheris_readers.py")
    cmd = [sys.executable, str(script), str(corpus), f"-runs={RUNS}", "-seed=1", "-max_len=8192"]
    cmd += ["-rss_limit_mb=2048", "-timeout=20", f"-artifact_prefix={tmp_path}/"]
    env = {**os.environ, "FLOWVERIFY_ATHERIS_SCRATCH": str(tmp_path)}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-3000:]
    done = re.search(r"Done (\d+) runs", log)
    assert done, log[-2000:]
    record("atheris readers (libFuzzer runs)", "no crash", int(done.group(1)))
