"""Progress: a tqdm bar on a terminal, whole lines in a log, nothing with --quiet."""

from __future__ import annotations

import io
import sys

import pytest

from flowverify import progress
from flowverify.cli import main


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(autouse=True)
def _loud():
    yield
    progress.set_quiet(False)


def test_a_log_gets_whole_lines(monkeypatch):
    log = io.StringIO()  # not a terminal
    monkeypatch.setattr(sys, "stderr", log)
    for _ in progress.bar(range(3), desc="verify", unit="images"):
        pass
    lines = log.getvalue().split("\n")
    assert "\r" not in log.getvalue() and lines[-1] == ""
    assert lines[0].startswith("verify: 0/3 images") and lines[-2].startswith("verify: 3/3 images")
    log.seek(0), log.truncate()
    counted = progress.bar(total=2, desc="detect", unit="images")
    counted.update(2)
    counted.refresh()  # a redraw of the same count (tqdm's monitor thread, the closing refresh)
    counted.close()
    assert [line.split(" [")[0] for line in log.getvalue().splitlines()] == [
        "detect: 0/2 images",
        "detect: 2/2 images",
    ]


def test_a_terminal_gets_a_bar(monkeypatch):
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    for _ in progress.bar(range(3), desc="verify", unit="images"):
        pass
    text = terminal.getvalue()
    assert text.count("\r") >= 2 and "verify: 100%" in text and "3/3" in text


@pytest.mark.parametrize("where", ["before", "after"])
def test_quiet_silences_every_bar(monkeypatch, where):
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    progress.set_quiet(True)
    for _ in progress.bar(range(3), desc="verify"):
        pass
    assert terminal.getvalue() == ""
    # the option, before or after the command, sets it for the run
    args = ["bench", "stats", "/nonexistent"]
    main(["--quiet", *args] if where == "before" else [*args, "--quiet"])
    assert progress.is_quiet()
    main(args)
    assert not progress.is_quiet()


def test_bench_generate_logs_lines_or_nothing(tmp_path, capsys):
    args = ["bench", "generate", "--family", "synthetic", "--preset", "tiny"]
    args += ["--splits", "val", "--scenes", "2"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err and "generate val: 2/2 scenes" in err.splitlines()[-1]
    assert main(["--quiet", *args, "--out", str(tmp_path / "b")]) == 0
    assert capsys.readouterr().err == ""
