"""Matplotlib figures without a screen, saved as PNG atomically (matplotlib imported lazily)."""

from __future__ import annotations

import io
import os
from pathlib import Path

from flowverify.formats.atomic import write_bytes_atomic


def new_figure(size: tuple[float, float]):
    """Return ``(fig, ax)`` from the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=size, dpi=120)


def save_png(fig, path: str | os.PathLike, title: str = "", legend_loc: str = "best") -> Path:
    """Finish the figure's single axes (grid, legend, title), write it as a PNG and close it."""
    import matplotlib.pyplot as plt

    ax = fig.axes[0]
    ax.grid(alpha=0.3)
    ax.legend(loc=legend_loc, fontsize=7)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return write_bytes_atomic(path, buf.getvalue())
