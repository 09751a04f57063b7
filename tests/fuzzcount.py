"""The fuzz suite's closing note: how many cases it generated, what they did, what it found.

Every fuzz test (tests/fuzz/) records each generated case in :data:`COUNTS`
(``record(target, outcome)``); workers of ``pytest -n`` write theirs to a folder keyed by the
controller's pid, and the controller (or a plain run) sums them and prints the note at the end
of the run. The two hooks are imported into tests/conftest.py, which registers them.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections import Counter
from pathlib import Path

COUNTS: Counter = Counter()
FAILED: list[str] = []  # fuzz tests that failed (seen by the controller under pytest -n)


def record(target: str, outcome: str, n: int = 1) -> None:
    """Count ``n`` generated cases of ``target`` with their ``outcome`` (refused, accepted...)."""
    COUNTS[f"{target}\t{outcome}"] += n


def _folder(config) -> Path:
    controller = os.getppid() if hasattr(config, "workerinput") else os.getpid()
    return Path(tempfile.gettempdir()) / f"flowverify-fuzz-{controller}"


def pytest_sessionfinish(session, exitstatus):
    if hasattr(session.config, "workerinput") and COUNTS:
        folder = _folder(session.config)
        folder.mkdir(exist_ok=True)
        worker = session.config.workerinput["workerid"]
        (folder / f"{worker}.json").write_text(json.dumps(dict(COUNTS)))


def pytest_runtest_logreport(report):
    if "fuzz/" in report.nodeid and report.failed and report.nodeid not in FAILED:
        FAILED.append(report.nodeid)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if hasattr(config, "workerinput"):  # a worker's summary goes nowhere; the controller sums
        return
    total = Counter(COUNTS)
    folder = _folder(config)
    if folder.is_dir():
        for f in folder.glob("*.json"):
            total.update(json.loads(f.read_text()))
            f.unlink()
        folder.rmdir()
    if not total:
        return
    by_target: dict[str, Counter] = {}
    for key, n in total.items():
        target, outcome = key.split("\t")
        by_target.setdefault(target, Counter())[outcome] += n
    cases = sum(total.values())
    write = terminalreporter.write_line
    write("")
    write(f"fuzz: {cases} generated cases over {len(by_target)} targets")
    for target in sorted(by_target):
        parts = ", ".join(f"{k} {v}" for k, v in sorted(by_target[target].items()))
        write(f"  {target}: {parts}")
    if FAILED:
        write(f"fuzz: found contract violations in {len(FAILED)} tests: {', '.join(FAILED)}")
    else:
        write("fuzz: found no crash, no traceback, no changed input, no partial output")
