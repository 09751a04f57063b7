"""Statistics of a generated benchmark, as Markdown: objects, scenes, boxes per scene, sizes and
the occlusion histogram, per split; for a shifted family each shift's stated and measured rate."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flowverify.scenes.shifts import SHIFTS


def shift_rates(root: str | Path, splits=("train", "val", "test")) -> dict[str, tuple[int, int]]:
    """``{shift: (units with it, units)}`` measured in a shifted benchmark's files (the splits
    that exist): scenes (with an annotation), annotations, or enrolled objects, by its unit."""
    root = Path(root)
    found = {s.name: [0, 0] for s in SHIFTS}
    for split in splits:
        objects_file = root / f"objects_{split}.json"
        enrolled = json.loads(objects_file.read_text()) if objects_file.exists() else []
        gt_file = root / split / "gt.json"
        anns = json.loads(gt_file.read_text())["annotations"] if gt_file.exists() else []
        first = {}
        for a in anns:
            first.setdefault(a["image_id"], a)
        units = {
            "scene": [a["shifts"] for a in first.values()],
            "object": [a["shifts"] for a in anns],
            "enrolled": [o["enrolment"] for o in enrolled],
        }
        for s in SHIFTS:
            found[s.name][0] += sum(s.name in u for u in units[s.unit])
            found[s.name][1] += len(units[s.unit])
    return {k: (v[0], v[1]) for k, v in found.items()}


def _shift_table(root: Path) -> list[str]:
    rates = shift_rates(root)
    lines = [
        "",
        "Shifts (`scenes/shifts.py`; unit: scene, pasted object, or enrolled object):",
        "",
        "| shift | group | unit | stated rate | measured | range |",
        "|---|---|---|---|---|---|",
    ]
    for s in SHIFTS:
        k, n = rates[s.name]
        measured = f"{k / n:.2f} ({k}/{n})" if n else "-"
        lines.append(f"| {s.name} | {s.group} | {s.unit} | {s.rate:.2f} | {measured} | {s.range} |")
    return lines


def bench_stats(root: str | Path) -> str:
    root = Path(root)
    lines = [
        "| split | objects | scenes | boxes | boxes per scene (mean, max) | box side px (median, 5-95 %) | crowd (< 30 % visible) |",
        "|---|---|---|---|---|---|---|",
    ]
    hist_rows = []
    edges = np.array([0, 0.1, 0.3, 0.5, 0.7, 1.0001])
    for split in ("train", "val", "test"):
        if not (root / split / "gt.json").exists():  # (bench generate --splits)
            continue
        gt = json.loads((root / split / "gt.json").read_text())
        objs = json.loads((root / f"objects_{split}.json").read_text())
        anns = gt["annotations"]
        per = np.bincount(
            [i for i, im in enumerate(gt["images"]) for a in anns if a["image_id"] == im["id"]],
            minlength=len(gt["images"]),
        )
        side = np.array([max(a["bbox"][2], a["bbox"][3]) for a in anns]) if anns else np.zeros(1)
        occ = np.array([a["occlusion"] for a in anns]) if anns else np.zeros(0)
        lines.append(
            f"| {split} | {len(objs)} | {len(gt['images'])} | {len(anns)} | {per.mean():.2f}, {per.max()} | "
            f"{np.median(side):.0f}, {np.percentile(side, 5):.0f}-{np.percentile(side, 95):.0f} | {sum(a['iscrowd'] for a in anns)} |"
        )
        counts, _ = np.histogram(occ, edges)
        hist_rows.append(f"| {split} | " + " | ".join(str(c) for c in counts) + " |")
    lines += [
        "",
        "Occlusion (share of the object hidden by other objects or the image border):",
        "",
        "| split | 0-10 % | 10-30 % | 30-50 % | 50-70 % | 70-100 % |",
        "|---|---|---|---|---|---|",
        *hist_rows,
    ]
    summary = root / "summary.json"
    if summary.exists() and json.loads(summary.read_text()).get("shift"):
        lines += _shift_table(root)
    return "\n".join(lines) + "\n"
