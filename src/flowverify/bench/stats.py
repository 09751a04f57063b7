"""Statistics of a generated benchmark, as Markdown: objects, scenes, boxes per scene, sizes and
the occlusion histogram, per split."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def bench_stats(root: str | Path) -> str:
    root = Path(root)
    lines = [
        "| split | objects | scenes | boxes | boxes per scene (mean, max) | box side px (median, 5-95 %) | crowd (< 30 % visible) |",
        "|---|---|---|---|---|---|---|",
    ]
    hist_rows = []
    edges = np.array([0, 0.1, 0.3, 0.5, 0.7, 1.0001])
    for split in ("train", "val", "test"):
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
    return "\n".join(lines) + "\n"
