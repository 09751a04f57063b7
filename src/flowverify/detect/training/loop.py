"""Resumable, seeded, logged training of the detector heads over cached features.

Each step draws ``batch`` training scenes (families in turn), a random window of ``crop``
cells from each, and ``queries`` query objects per scene: up to half present in the window,
the rest absent, half of those look-alikes of a present object (same family or category)
when there is one. The batch is a pure function of (seed, step), so a resumed run sees the
batches it would have seen. ``run_dir`` holds ``last.pt``, ``log.jsonl`` and ``config.json``.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flowverify.detect.api import weights_state
from flowverify.detect.features import run_blocks, tunable_blocks
from flowverify.detect.model import STRIDE, DetectorConfig, DetectorHead
from flowverify.detect.training.cache import Cache
from flowverify.detect.training.targets import detection_loss, targets
from flowverify.errors import InputError
from flowverify.runs import claim_run, cosine_lr, run_steps


@dataclass(frozen=True)
class DetectTrainConfig:
    """Everything that determines a training run."""

    steps: int = 3000
    batch: int = 8
    queries: int = 4
    crop: tuple[int, int] = (24, 40)  # cells (rows, columns): 384 x 640 px
    lr: float = 1e-3
    warmup: int = 100
    seed: int = 0
    threads: int = 2
    ckpt_every: int = 100
    log_every: int = 20
    init: str | None = None  # start from these detector weights (a name or a file), not at random
    tune_from: int | None = (
        None  # also fine-tune the encoder's blocks from this one on (None: frozen)
    )


def _lr(config: DetectTrainConfig, step: int) -> float:
    return cosine_lr(config.lr, config.warmup, config.steps, step)


class TunedHeads(nn.Module):
    """The heads and, beside them, the encoder's blocks from ``first`` on (the run's model when
    ``tune_from`` is set)."""

    def __init__(self, first: int):
        super().__init__()
        self.head = DetectorHead(DetectorConfig())
        self.blocks = tunable_blocks(first)
        # the cells a window's edge reaches into through the blocks' depthwise convolutions
        self.margin = sum(b._depthwise_conv.kernel_size[0] // 2 for b in self.blocks)

    def encode(self, feat: torch.Tensor) -> torch.Tensor:
        return run_blocks(self.blocks, feat)


def sample(
    cache: Cache, rng: np.random.Generator, config: DetectTrainConfig, margin: int = 0
) -> tuple[torch.Tensor, tuple[int, int], list[tuple]]:
    """One scene window and its queries: ``(feat, (dy, dx), [(query_id, boxes, crowd)])``. The
    features reach up to ``margin`` cells beyond the window (where the scene has them); the
    window starts ``(dy, dx)`` cells into them."""
    k = int(rng.integers(len(cache.boxes)))
    feat = cache.feats[k]
    _, h, w = feat.shape
    ch, cw = min(config.crop[0], h), min(config.crop[1], w)
    y0, x0 = int(rng.integers(h - ch + 1)), int(rng.integers(w - cw + 1))
    ya, xa = max(0, y0 - margin), max(0, x0 - margin)
    yb, xb = min(h, y0 + ch + margin), min(w, x0 + cw + margin)
    window = torch.from_numpy(feat[:, ya:yb, xa:xb].astype(np.float32))
    boxes = cache.boxes[k].copy()
    boxes[:, [1, 3]] -= x0 * STRIDE
    boxes[:, [2, 4]] -= y0 * STRIDE
    present = set(boxes[:, 0].astype(int).tolist())
    mx, my = (boxes[:, 1] + boxes[:, 3]) / 2, (boxes[:, 2] + boxes[:, 4]) / 2
    in_window = (mx > 0) & (mx < cw * STRIDE) & (my > 0) & (my < ch * STRIDE) & (boxes[:, 5] == 0)
    candidates = sorted(set(boxes[in_window, 0].astype(int).tolist()))
    n_pos = min(len(candidates), config.queries // 2)
    queries = [int(q) for q in rng.permutation(candidates)[:n_pos]]
    absent = [o for o in cache.object_ids if o not in present]
    while len(queries) < config.queries and absent:
        look_alikes = []
        if present and rng.random() < 0.5:
            anchor = sorted(present)[int(rng.integers(len(present)))]
            group = cache.templates[anchor]["group"]
            look_alikes = [o for o in cache.groups[group] if o in absent and o not in queries]
        pool = look_alikes or [o for o in absent if o not in queries]
        if not pool:
            break
        queries.append(int(pool[int(rng.integers(len(pool)))]))
    out = []
    for q in queries:
        mine = boxes[boxes[:, 0] == q]
        out.append(
            (
                q,
                torch.from_numpy(mine[mine[:, 5] == 0, 1:5]),
                torch.from_numpy(mine[mine[:, 5] == 1, 1:5]),
            )
        )
    return window, (y0 - ya, x0 - xa), out


def _template_tensors(caches: list[Cache]) -> list[dict]:
    """Per cache, ``{object id: (template features, template cells)}`` in float32."""
    return [
        {
            oid: (
                [f.float() for f in c.templates[oid]["feats"]],
                [m.float() for m in c.templates[oid]["cells"]],
            )
            for oid in c.object_ids
        }
        for c in caches
    ]


def _batch_losses(
    model: DetectorHead | TunedHeads,
    caches: list[Cache],
    templates: list[dict],
    config: DetectTrainConfig,
    step: int,
) -> tuple[dict, int]:
    """The summed loss terms of step ``step``'s batch and its number of positive cells."""
    rng = np.random.default_rng([config.seed, step])
    totals: dict = {"focal": 0.0, "box": 0.0, "centredness": 0.0}
    n_pos = 0
    query_cache: dict = {}
    tuned = isinstance(model, TunedHeads)
    head = model.head if tuned else model
    for i in range(config.batch):
        ci = (step * config.batch + i) % len(caches)
        window, (dy, dx), items = sample(caches[ci], rng, config, model.margin if tuned else 0)
        if not items:
            continue
        if tuned:
            ch, cw = min(config.crop[0], window.shape[1]), min(config.crop[1], window.shape[2])
            window = model.encode(window[None])[0, :, dy : dy + ch, dx : dx + cw]
        unit, base = head.scene(window[None])
        for q, _, _ in items:
            if (ci, q) not in query_cache:
                feats, cells = templates[ci][q]
                if tuned:
                    feats = [model.encode(f) for f in feats]
                query_cache[(ci, q)] = head.query(feats, cells)
        raws = head(unit, base, [query_cache[(ci, q)] for q, _, _ in items])
        for raw, (_, boxes, crowd) in zip(raws, items, strict=True):
            t = targets(boxes, crowd, raw.shape[1], raw.shape[2])
            parts = detection_loss(raw, t)
            n_pos += parts.pop("positives")
            for key, value in parts.items():
                totals[key] = totals[key] + value
    return totals, n_pos


def initial_weights(weights: str) -> dict:
    """The head's state from shipped detector weights (a name of ``WEIGHTS``) or a file written
    by ``export-detector``, to fine-tune from."""
    state = weights_state(weights)
    if DetectorConfig(**state["config"]) != DetectorConfig():
        raise InputError(f"detector weights {weights!r:.60} have another architecture")
    return state["model"]


def train(config: DetectTrainConfig, run_dir: str | os.PathLike, caches: list[Cache]) -> dict:
    """Train (or resume) until ``config.steps``; return the last logged figures."""
    run = Path(run_dir)
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    saved = asdict(config)
    saved["crop"] = list(saved["crop"])
    claim_run(run, saved)
    model = (
        DetectorHead(DetectorConfig()) if config.tune_from is None else TunedHeads(config.tune_from)
    )
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=1e-4)
    if not (run / "last.pt").exists() and config.init is not None:
        (model if config.tune_from is None else model.head).load_state_dict(
            initial_weights(config.init)
        )
    templates = _template_tensors(caches)

    def loss_at(step: int) -> tuple[torch.Tensor, dict]:
        totals, n_pos = _batch_losses(model, caches, templates, config, step)
        norm = max(n_pos, 1)
        loss = (totals["focal"] + totals["box"] + totals["centredness"]) / norm
        figures = {k: float(v.detach()) / norm for k, v in totals.items()}
        return loss, {**figures, "positives": n_pos}

    return run_steps(
        run,
        model,
        opt,
        saved,
        config.steps,
        lambda step: _lr(config, step),
        loss_at,
        config.log_every,
        config.ckpt_every,
        "train-detector",
    )
