"""A distractor gallery for an eth80 benchmark: its split's objects plus, as negatives, the
train-split instances its scenes paste as unannotated distractors.

    python benchmarks/studies/eth80_negatives.py --bench B [--split test] [--data ../shared/data]
        [--preset small] [--seed 0] -o B/objects_test_negatives.json

Which instances a split's scenes hold as distractors is not in its ground truth (they are not
annotated), so the scenes are generated again (same preset, seed and split: the same scenes,
checked against ``B``'s ground truth) with the generator's choice of each scene's objects
recorded. The negatives' templates are the benchmark's own template views of those instances
(``B/objects_train.json``, written for every split), never the scenes' crops. The list is
written beside ``B``'s lists, so its paths resolve as theirs do.
"""

from __future__ import annotations

import argparse
import tempfile
from collections import Counter
from pathlib import Path

import flowverify.scenes.eth80 as eth80
from flowverify.cli import main
from flowverify.errors import InputError
from flowverify.formats.atomic import read_json, write_json_atomic


def distractors(data: str, preset: str, seed: int, split: str, bench: Path) -> Counter:
    """``{instance id: times pasted}`` of the unannotated distractors of ``split``'s scenes."""
    seen: Counter = Counter()
    chosen = eth80.scene_items

    def recording(rng, catalogue, pool):
        items = chosen(rng, catalogue, pool)
        seen.update(o["id"] for o, annotated in items if not annotated)
        return items

    eth80.scene_items = recording
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "b"
            args = ["bench", "generate", "--family", "eth80", "--preset", preset]
            args += ["--seed", str(seed), "--out", str(out), "--splits", split, "--data", data]
            if main([*args, "-q"]) != 0:
                raise InputError("generating the scenes again failed", data)
            if read_json(out / split / "gt.json") != read_json(bench / split / "gt.json"):
                raise InputError(
                    f"not the {preset} preset's {split} scenes of seed {seed}", str(bench)
                )
    finally:
        eth80.scene_items = chosen
    return seen


def main_() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bench", required=True, type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("-o", "--output", required=True, type=Path)
    args = ap.parse_args()
    seen = distractors(args.data, args.preset, args.seed, args.split, args.bench)
    positives = read_json(args.bench / f"objects_{args.split}.json")
    negatives = [
        {**e, "negative": True}
        for e in read_json(args.bench / "objects_train.json")
        if e["category_id"] in seen
    ]
    write_json_atomic(args.output, positives + negatives, indent=1)
    print(
        f"{len(positives)} objects and {len(negatives)} negatives ({sum(seen.values())} "
        f"distractors pasted in the {args.split} scenes); wrote {args.output}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main_())
