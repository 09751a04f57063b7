"""What every benchmark shares: warm-up and median timing, the runtime option, the machine's
description, and the results written as JSON beside each figure, with the settings that made
them (``benchmarks/results/NAME.json`` unless ``--json`` says otherwise).

A script imports this module as ``_harness`` (``python benchmarks/NAME.py`` puts this folder on
the path); no script imports another script or the tests.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

from flowverify.formats.atomic import write_json_atomic
from flowverify.match.runtime import RUNTIMES

RESULTS = Path(__file__).parent / "results"


def median_ms(seconds: list[float]) -> float:
    """The median of ``seconds``, in milliseconds."""
    return 1000 * statistics.median(seconds)


def timed(func, *args) -> tuple:
    """``(func(*args), wall seconds, this process's CPU seconds)``: on a shared machine the CPU
    time is the steadier figure (it leaves out the time other processes ran)."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = func(*args)
    return out, time.perf_counter() - t0, time.process_time() - c0


def repeat_ms(func, runs: int, warmup: int = 3) -> float:
    """The median wall time of ``runs`` calls of ``func()`` after ``warmup`` calls, in ms."""
    for _ in range(warmup):
        func()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        func()
        times.append(time.perf_counter() - t0)
    return median_ms(times)


def named_layer(text: str) -> tuple[str, dict]:
    """An argument ``NAME=JSON`` -> (name, a layer of verify settings over the shipped ones)."""
    name, sep, layer = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"{text!r}: give NAME=JSON")
    try:
        value = json.loads(layer or "{}")
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from exc
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"{text!r}: the layer must be a JSON object")
    return name, value


def compared(runtimes) -> list[str]:
    """``runtimes`` for a comparison: torch first (the baseline, always), then each other once."""
    return ["torch", *(r for r in dict.fromkeys(runtimes) if r != "torch")]


def add_runtime_option(parser, help: str, default=("torch",)) -> None:
    """A benchmark's ``--runtimes`` (several; torch is always measured, as the baseline)."""
    parser.add_argument(
        "--runtimes", nargs="+", default=default and list(default), choices=RUNTIMES, help=help
    )


def add_json_option(parser) -> None:
    parser.add_argument("--json", type=Path, help="write the results here (default: results/)")


def machine() -> dict:
    """The machine a figure was measured on: CPU, cores, Python, torch and its threads."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    out = {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version()}
    if "torch" in sys.modules:
        torch = sys.modules["torch"]
        out.update(torch=torch.__version__, torch_threads=torch.get_num_threads())
    return out


def write_results(name: str, settings: dict, results, path: Path | None = None) -> Path:
    """``{"benchmark", "command", "settings", "machine", "results"}`` as JSON at ``path``
    (default ``results/NAME.json``), written atomically; gives the path."""
    path = path or RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "benchmark": name,
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "settings": settings,
        "machine": machine(),
        "results": results,
    }
    write_json_atomic(path, json.loads(json.dumps(record, default=str)), indent=2)
    print(f"results: {path}", file=sys.stderr)
    return path
