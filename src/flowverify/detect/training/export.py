"""Turn a detector training checkpoint into shipped weights: the heads and their config."""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

from flowverify.detect.model import DetectorConfig
from flowverify.formats.atomic import torch_save_atomic
from flowverify.match.backbone import load_checkpoint


def export_detector(checkpoint: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Write ``{"model", "config", "meta"}`` (float32) atomically; return the path."""
    state = load_checkpoint(checkpoint)
    cfg = state["config"]
    meta = {
        "steps": int(state["step"]),
        "train_seconds": float(state["elapsed"]),
        "batch": cfg["batch"],
        "queries": cfg["queries"],
        "seed": cfg["seed"],
    }
    model = {k: v.float() for k, v in state["model"].items()}
    return torch_save_atomic(
        {"model": model, "config": asdict(DetectorConfig()), "meta": meta}, out
    )
