"""Resumable, seeded, logged training of the box refiner (:mod:`flowverify.detect.refine`).

The encoder and the heads are frozen, so the training data are computed once
(:func:`build_shards`): for every training scene its stride-8 features and, for each query
object (the objects present and ``absent`` others, half of them look-alikes), the object's maps
and the boxes the heads keep, exactly as :meth:`Detector.kept_boxes` gives them at run time.
Shards of ``SHARD`` scenes; an interrupted build resumes at the first missing shard.

Each step draws ``batch`` (scene, query) items (a pure function of seed and step, so a resumed
run sees the batches it would have seen) and from each up to ``kept`` of the heads' boxes and
``jitter`` true boxes moved at random. A box that overlaps a true box of its object by IoU
``MATCH`` or more learns the corrections to the best one (smooth L1); every box learns its IoU
with the object's best box (binary cross-entropy on the IoU; 0 where the object is absent).
``run_dir`` holds ``last.pt``, ``log.jsonl`` and ``config.json``.
"""

from __future__ import annotations

import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from flowverify.detect.api import Detector
from flowverify.detect.features import resize_scene
from flowverify.detect.refine import (
    BoxRefiner,
    RefineConfig,
    part_map8,
    targets,
    template_cells8,
)
from flowverify.detect.training.cache import truth_boxes
from flowverify.errors import InputError
from flowverify.formats.atomic import read_json, torch_save_atomic
from flowverify.io import load_checkpoint, read_image
from flowverify.runs import claim_run, cosine_lr, run_steps
from flowverify.scenes.family import look_alike_group
from flowverify.verify.objects import load_objects

SHARD = 100
MATCH = 0.3  # boxes at least this close to a true box learn the corrections to it


def build_shards(
    bench: str | Path,
    out: str | Path,
    detector: Detector,
    split: str = "train",
    absent: int = 2,
    seed: int = 0,
    progress: bool = True,
) -> list[Path]:
    """Write ``out/shard_NNN.pt`` for a benchmark split (see the module docstring)."""
    from flowverify.formats import load_templates

    bench, out = Path(bench), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    listed = bench / f"objects_{split}.json"
    objects = load_objects(load_templates(listed), listed.parent)
    detector.enroll(objects)
    cells8 = {}
    for cat, obj in objects.items():
        _, _, f8, c8 = detector.encoder.templates(obj.images, obj.masks, stride8=True)
        cells8[int(cat)] = template_cells8(f8, c8)
    groups = {int(o["category_id"]): look_alike_group(o) for o in read_json(listed)}
    ids = sorted(groups)
    gt = read_json(bench / split / "gt.json")
    images = gt["images"]
    truth = truth_boxes(gt)
    paths = []
    for s0 in range(0, len(images), SHARD):
        path = out / f"shard_{s0 // SHARD:03d}.pt"
        paths.append(path)
        if path.exists():
            continue
        rng = np.random.default_rng([seed, s0])
        feats8, items = [], []
        for k, img in enumerate(images[s0 : s0 + SHARD]):
            rgb, scale = resize_scene(read_image(bench / img["file_name"]))
            if scale != 1.0:
                raise InputError("training scenes must be 960 px wide")
            f8, f16 = detector.encoder.both(rgb)
            feats8.append(f8[0].half())
            unit8 = F.normalize(feats8[-1].float(), dim=0)  # as stored
            boxes = np.asarray(truth[img["id"]], np.float32).reshape(-1, 6)
            present = sorted(set(boxes[:, 0].astype(int).tolist()))
            look = sorted(
                {o for o in ids if groups[o] in {groups[p] for p in present}} - set(present)
            )
            others = sorted(set(ids) - set(present) - set(look))
            pick = rng.permutation(look)[: absent // 2].tolist()
            pick += rng.permutation(others)[: absent - len(pick)].tolist()
            for cat, kept, _, maps in detector.kept_boxes(f16, present + [int(q) for q in pick]):
                mine = boxes[boxes[:, 0] == cat]
                items.append(
                    {
                        "scene": k,
                        "query": cat,
                        "maps": maps.half(),
                        "maps8": part_map8(unit8, cells8[cat]).half(),
                        "boxes": torch.from_numpy(kept),
                        "truth": torch.from_numpy(mine[mine[:, 5] == 0, 1:5].copy()),
                    }
                )
        torch_save_atomic({"feats8": torch.stack(feats8), "items": items}, path)
        if progress:
            print(
                f"refine data {bench.name}: {min(s0 + SHARD, len(images))}/{len(images)}",
                file=sys.stderr,
            )
    return paths


@dataclass(frozen=True)
class RefineTrainConfig:
    """Everything that determines a training run."""

    steps: int = 3000
    c8: int = 0  # the refiner's inputs (RefineConfig): the scene's stride-8 channels
    cond8: int = 1  # and the object's stride-8 template similarity (1: seen)
    context: float = 2.0  # the window around a box, times its size (RefineConfig)
    batch: int = 32
    kept: int = 12
    jitter: int = 6
    jitter_shift: float = 0.15  # the jittered true boxes' spread (jittered)
    jitter_scale: float = 0.25
    lr: float = 1e-3
    warmup: int = 100
    seed: int = 0
    threads: int = 2
    ckpt_every: int = 100
    log_every: int = 20


class Shards:
    """Built shards in memory: stride-8 features per scene and the (scene, query) items."""

    def __init__(self, paths: list[Path]):
        self.feats8, self.items = [], []
        for p in paths:
            state = load_checkpoint(p)
            base = len(self.feats8)
            self.feats8 += list(state["feats8"])
            for item in state["items"]:
                self.items.append({**item, "scene": base + item["scene"]})
        if not self.items:
            raise InputError("no training items in the refiner's shards")


def iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise IoU ``[N x M]`` of x0 y0 x1 y1 boxes."""
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp_min(0).prod(-1)
    area = lambda x: (x[:, 2:] - x[:, :2]).clamp_min(0).prod(-1)  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None] - inter).clamp_min(1e-6)


def jittered(
    truth: torch.Tensor,
    n: int,
    rng: np.random.Generator,
    shift: float = 0.15,
    scale: float = 0.25,
) -> torch.Tensor:
    """``n`` boxes near random true boxes: centres moved by about ``shift`` of the size (the
    normal's sigma), sides scaled by about exp(``scale``)."""
    if not len(truth) or n == 0:
        return truth.new_zeros(0, 4)
    pick = truth[torch.from_numpy(rng.integers(len(truth), size=n))]
    size = pick[:, 2:] - pick[:, :2]
    c = (pick[:, :2] + pick[:, 2:]) / 2 + torch.from_numpy(
        rng.normal(0, shift, (n, 2))
    ).float() * size
    half = size * torch.exp(torch.from_numpy(rng.normal(0, scale, (n, 2))).float()) / 2
    return torch.cat([c - half, c + half], 1)


def step_loss(
    refiner: BoxRefiner, shards: Shards, config: RefineTrainConfig, step: int
) -> tuple[torch.Tensor, dict]:
    """The loss of step ``step``'s batch and its figures."""
    rng = np.random.default_rng([config.seed, step])
    reg, fit, n_reg, n_all = torch.zeros(()), torch.zeros(()), 0, 0
    for idx in rng.integers(len(shards.items), size=config.batch):
        item = shards.items[int(idx)]
        kept = item["boxes"]
        kept = kept[torch.from_numpy(rng.permutation(len(kept))[: config.kept])]
        boxes = torch.cat(
            [
                kept,
                jittered(
                    item["truth"], config.jitter, rng, config.jitter_shift, config.jitter_scale
                ),
            ]
        )
        boxes = boxes[(boxes[:, 2:] - boxes[:, :2]).amin(1) >= 2]
        if not len(boxes):
            continue
        parts = [shards.feats8[item["scene"]].float()] if config.c8 else []
        if config.cond8:
            parts.append(item["maps8"].float())
        deltas, logit = refiner(torch.cat(parts), item["maps"].float(), boxes)
        if len(item["truth"]):
            overlap = iou(boxes, item["truth"])
            best, which = overlap.max(1)
        else:
            best, which = boxes.new_zeros(len(boxes)), None
        fit = fit + F.binary_cross_entropy_with_logits(logit, best, reduction="sum")
        n_all += len(boxes)
        pos = best >= MATCH
        if pos.any():
            t = targets(boxes[pos], item["truth"][which[pos]])
            reg = reg + F.smooth_l1_loss(deltas[pos], t, reduction="sum", beta=1.0)
            n_reg += int(pos.sum())
    loss = reg / max(n_reg, 1) + fit / max(n_all, 1)
    if not n_all:  # no box in the batch (boxes under 2 px only): a step with a zero loss
        loss = loss + sum(p.sum() * 0 for p in refiner.parameters())
    reg, fit = reg.detach(), fit.detach()
    figures = {
        "regression": float(reg) / max(n_reg, 1),
        "iou_bce": float(fit) / max(n_all, 1),
        "matched": n_reg,
        "boxes": n_all,
    }
    return loss, figures


def train(config: RefineTrainConfig, run_dir: str | os.PathLike, shards: Shards) -> dict:
    """Train (or resume) until ``config.steps``; return the last logged figures."""
    run = Path(run_dir)
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    saved = asdict(config)
    claim_run(run, saved)
    refiner = BoxRefiner(refine_config(config))
    opt = torch.optim.AdamW(refiner.parameters(), lr=config.lr, weight_decay=1e-4)
    return run_steps(
        run,
        refiner,
        opt,
        saved,
        config.steps,
        lambda step: cosine_lr(config.lr, config.warmup, config.steps, step),
        lambda step: step_loss(refiner, shards, config, step),
        config.log_every,
        config.ckpt_every,
        "train-refiner",
    )


def refine_config(config: RefineTrainConfig) -> RefineConfig:
    """The architecture a training run trains."""
    return RefineConfig(c8=config.c8, cond8=config.cond8, context=config.context)


def refine_state(checkpoint: str | os.PathLike) -> dict:
    """The refiner's part of shipped detector weights (``{"config", "model", "meta"}``) from a
    training checkpoint."""
    state = load_checkpoint(checkpoint)
    fields = RefineTrainConfig.__dataclass_fields__
    saved = RefineTrainConfig(**{k: v for k, v in state["config"].items() if k in fields})
    return {
        "config": asdict(refine_config(saved)),
        "model": {k: v.float() for k, v in state["model"].items()},
        "meta": {"steps": int(state["step"]), "train_seconds": float(state["elapsed"])},
    }
