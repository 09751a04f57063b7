"""Precision-recall curves as a PNG (paper Figure 3 layout): one labelled curve per result."""

from __future__ import annotations

import os
from pathlib import Path

from flowverify.evaluate.coco_eval import RECALL_THRESHOLDS, EvalResult
from flowverify.plotting import new_figure, save_png


def plot_pr_curves(
    results: list[tuple[str, EvalResult]], path: str | os.PathLike, title: str = ""
) -> Path:
    """Draw the class-averaged interpolated PR curve of each (label, result) and save it."""
    fig, ax = new_figure((5.5, 4.5))
    for label, result in results:
        ax.plot(
            RECALL_THRESHOLDS,
            result.curve,
            label=f"{label} (mAP {result.map:.3f}, max P {result.max_precision:.3f})",
        )
    ax.set_xlabel("recall")
    ax.set_ylabel("precision (interpolated, class-averaged)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    return save_png(fig, path, title, legend_loc="upper right")
