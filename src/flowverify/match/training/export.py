"""Turn a training checkpoint into shipped weights: the model and its config, nothing else."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from flowverify.io import load_checkpoint
from flowverify.match.flowmatchnet import FlowMatchConfig


def export_weights(checkpoint: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Write ``{"model", "config", "meta"}`` (float32) atomically; return the path."""
    state = load_checkpoint(checkpoint)
    train_cfg = state["config"]
    config = FlowMatchConfig(
        encoder=train_cfg["encoder"],
        context=bool(train_cfg.get("context", False)),
        refine=train_cfg.get("refine", "standard"),
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    meta = {
        "stage": train_cfg["stage"],
        "steps": int(state["step"]),
        "train_seconds": float(state["elapsed"]),
        "batch": train_cfg["batch"],
        "seed": train_cfg["seed"],
        **({"distilled_from": train_cfg["distil"]} if train_cfg.get("distil") else {}),
    }
    torch.save({"model": state["model"], "config": config.__dict__, "meta": meta}, tmp)
    os.replace(tmp, out)
    return out
