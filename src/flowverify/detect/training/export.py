"""Turn a detector training checkpoint into shipped weights: the heads, their config and the
fitted box re-scoring."""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

from flowverify.detect.api import Detector, weights_state
from flowverify.detect.model import DetectorConfig, DetectorHead
from flowverify.detect.training.rescore_fit import fit_rescorer
from flowverify.formats.atomic import torch_save_atomic
from flowverify.io import load_checkpoint


def export_detector(
    checkpoint: str | os.PathLike,
    out: str | os.PathLike,
    caches: list | None = None,
    base: str | os.PathLike | None = None,
) -> tuple[Path, dict]:
    """Write ``{"model", "config", "rescore", "meta"}`` (float32; and ``"encoder"``, the tuned
    blocks, from a run with ``tune_from``) atomically; with training ``caches``, fit the
    re-scoring on them first. With ``base`` (detector weights, a name or a file), its re-scoring
    (unless refitted) and box refiner are kept. Returns the path and the meta."""
    state = load_checkpoint(checkpoint)
    cfg = state["config"]
    model = {k: v.float() for k, v in state["model"].items()}
    encoder = None
    if cfg.get("tune_from") is not None:
        blocks = {k.removeprefix("blocks."): v for k, v in model.items() if k.startswith("blocks.")}
        encoder = {"first": int(cfg["tune_from"]), "model": blocks}
        model = {k.removeprefix("head."): v for k, v in model.items() if k.startswith("head.")}
    meta = {
        "steps": int(state["step"]),
        "train_seconds": float(state["elapsed"]),
        "batch": cfg["batch"],
        "queries": cfg["queries"],
        "seed": cfg["seed"],
    }
    shipped = {} if base is None else dict(weights_state(base))
    rescore = shipped.get("rescore")
    if caches:
        head = DetectorHead(DetectorConfig())
        head.load_state_dict(model)
        detector = Detector(head, runtime="torch", tuned_encoder=encoder)
        rescorer, stats = fit_rescorer(detector, caches, seed=cfg["seed"])
        rescore = rescorer.to_json()
        meta["rescore_fit"] = stats
    if base is not None:
        meta["base"] = str(base)
    state = {"model": model, "config": asdict(DetectorConfig()), "rescore": rescore, "meta": meta}
    if shipped.get("refine"):
        state["refine"] = shipped["refine"]
    if encoder is not None:
        state["encoder"] = encoder
    return torch_save_atomic(state, out), meta


def export_refiner(
    checkpoint: str | os.PathLike, weights: str | os.PathLike, out: str | os.PathLike
) -> tuple[Path, dict]:
    """Write detector ``weights`` (a shipped name or a file) with the box refiner of a
    ``train-refiner`` checkpoint added, atomically. Returns the path and the refiner's meta."""
    from flowverify.detect.training.refine import refine_state

    state = dict(weights_state(weights))
    refine = refine_state(checkpoint)
    refine["meta"]["base"] = str(weights)
    state["refine"] = refine
    return torch_save_atomic(state, out), refine["meta"]
