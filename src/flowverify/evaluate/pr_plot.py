"""Precision-recall curves as a PNG (paper Figure 3 layout): one labelled curve per result."""

from __future__ import annotations

import io
import os
from pathlib import Path

from flowverify.evaluate.coco_eval import RECALL_THRESHOLDS, EvalResult
from flowverify.formats.atomic import write_bytes_atomic


def plot_pr_curves(
    results: list[tuple[str, EvalResult]], path: str | os.PathLike, title: str = ""
) -> Path:
    """Draw the class-averaged interpolated PR curve of each (label, result) and save it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.5), dpi=120)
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
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return write_bytes_atomic(path, buf.getvalue())
