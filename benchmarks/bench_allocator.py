"""The allocator settings (:mod:`flowverify.memory`) against glibc's defaults, in one run.

    python benchmarks/bench_allocator.py --bench demo/bench/synthetic-small [--rounds 3]

Runs ``benchmarks/bench_detect.py`` (the detector and the verifiers on the same images) in
fresh processes, alternating ``FLOWVERIFY_MALLOC=1`` (the default) and ``=0`` (glibc as it is)
``--rounds`` times, so the machine's drift falls on both alike; prints each step's median over
rounds of its per-image medians, the ratio, and the peak resident memory. Other arguments go
to ``bench_detect.py``.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

ROW = re.compile(r"^\| (.+?) \| (\d+) ms \|")
PEAK = re.compile(r"peak resident memory: (\d+) MB")
SETTINGS = {"tuned": "1", "glibc default": "0"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    args, rest = parser.parse_known_args()
    script = Path(__file__).with_name("bench_detect.py")
    ms: dict[str, dict[str, list[float]]] = {k: {} for k in SETTINGS}
    peak: dict[str, list[float]] = {k: [] for k in SETTINGS}
    for r in range(args.rounds):
        for name, value in SETTINGS.items():
            print(f"round {r + 1}/{args.rounds}: {name}", file=sys.stderr)
            out = subprocess.run(
                [sys.executable, str(script), *rest],
                env={**os.environ, "FLOWVERIFY_MALLOC": value},
                capture_output=True,
                text=True,
                check=True,
            ).stdout
            for line in out.splitlines():
                if m := ROW.match(line):
                    ms[name].setdefault(m.group(1), []).append(float(m.group(2)))
                elif m := PEAK.search(line):
                    peak[name].append(float(m.group(1)))
    print(f"median of {args.rounds} rounds (each: median per image), alternating settings")
    print("| step | tuned | glibc default | tuned / default |")
    print("|---|---|---|---|")
    for step, values in ms["tuned"].items():
        a, b = statistics.median(values), statistics.median(ms["glibc default"][step])
        print(f"| {step} | {a:.0f} ms | {b:.0f} ms | {a / b:.2f} |")
    a, b = max(peak["tuned"]), max(peak["glibc default"])
    print(f"| peak resident memory | {a:.0f} MB | {b:.0f} MB | {a / b:.2f} |")


if __name__ == "__main__":
    main()
