"""Resumable, seeded, logged training of FlowMatchNet on the CPU.

``run_dir`` holds ``last.pt`` (model, optimiser, step; written atomically every ``ckpt_every``
steps), ``log.jsonl`` (one line per ``log_every`` steps, and one per validation) and
``config.json``. Re-running the same command resumes from ``last.pt``; the data are a pure
function of (seed, step), so an interrupted run continues with the batches it would have seen.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from flowverify.errors import InputError
from flowverify.io import load_checkpoint
from flowverify.match.backbone import normalise
from flowverify.match.flowmatchnet import Context, FlowMatchConfig, FlowMatchNetModule
from flowverify.match.training.loss import flow_loss, pck
from flowverify.progress import bar
from flowverify.runs import claim_run, cosine_lr, log_line, resume, save_checkpoint

FROZEN_BLOCKS = 5  # stem and blocks 0-4 (strides 2-8) keep their ImageNet weights


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run."""

    stage: int = 1
    steps: int = 4000
    batch: int = 8
    lr: float = 3e-4
    warmup: int = 100
    seed: int = 0
    threads: int = 2
    encoder: str = "efficientnet_lite0"
    context: bool = False  # FlowMatchConfig.context: dilated context blocks
    init: str | None = None  # weights to start from (stage 2 starts from stage 1)
    mix_stage1: float = 0.0  # stage 2: share of training pairs drawn from stage 1
    max_azimuth: float = 60.0  # stage 2: largest training viewpoint change (validation keeps 60)
    val_pairs: int = 48
    val_every: int = 250
    ckpt_every: int = 50
    log_every: int = 10


def to_batch(samples: list[dict]) -> dict[str, torch.Tensor]:
    """Stack numpy samples into network tensors (images normalised, masks float)."""
    t = torch.from_numpy(np.stack([s["template"] for s in samples])).permute(0, 3, 1, 2)
    c = torch.from_numpy(np.stack([s["crop"] for s in samples])).permute(0, 3, 1, 2)
    return {
        "template": normalise(t),
        "crop": normalise(c),
        "mask": torch.from_numpy(np.stack([s["mask"] for s in samples])).float().unsqueeze(1),
        "flow": torch.from_numpy(np.stack([s["flow"] for s in samples]))
        .permute(0, 3, 1, 2)
        .float(),
        "valid": torch.from_numpy(np.stack([s["valid"] for s in samples])).float().unsqueeze(1),
    }


def build_model(config: TrainConfig) -> FlowMatchNetModule:
    model = FlowMatchNetModule(FlowMatchConfig(encoder=config.encoder, context=config.context))
    if config.init:
        state = load_checkpoint(config.init)["model"]
        missing, unexpected = model.load_state_dict(state, strict=False)
        # Only new context blocks may be absent from the weights we start from (they start as
        # the identity); anything else is a mismatch.
        context_keys = {
            f"{name}.{key}"
            for name, module in model.named_modules()
            if isinstance(module, Context)
            for key in module.state_dict()
        }
        new = [k for k in missing if k not in context_keys]
        if new or unexpected:
            raise InputError(
                f"--init {config.init} does not fit: missing {new}, unexpected {unexpected}"
            )
    return model


def _frozen(model: FlowMatchNetModule) -> list[torch.nn.Module]:
    if model.config.encoder != "efficientnet_lite0":
        return []
    net = model.encoder.net
    return [net._conv_stem, net._bn0, *net._blocks[:FROZEN_BLOCKS]]


def _lr(config: TrainConfig, step: int) -> float:
    return cosine_lr(config.lr, config.warmup, config.steps, step)


def validate(model: FlowMatchNetModule, batches: list[dict]) -> dict:
    model.eval()
    sums: dict[str, float] = {}
    with torch.inference_mode():
        for b in batches:
            out = model(b["template"], b["mask"], b["crop"])
            for k, v in pck(out["flow"], b["flow"], b["valid"] * b["mask"]).items():
                sums[k] = sums.get(k, 0.0) + v / len(batches)
    model.train()
    _set_frozen_eval(model)
    return sums


def _set_frozen_eval(model: FlowMatchNetModule) -> None:
    # The encoder's batch norms keep their ImageNet statistics (batches of 8 are too small).
    for module in model.encoder.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.eval()


def _trainable(model: FlowMatchNetModule) -> list[torch.nn.Parameter]:
    """Freeze the ImageNet blocks (:data:`FROZEN_BLOCKS`); return the parameters left to train."""
    for module in _frozen(model):
        for p in module.parameters():
            p.requires_grad = False
    return [p for p in model.parameters() if p.requires_grad]


def _val_batches(config: TrainConfig, val_pairs) -> list[dict]:
    """The first ``config.val_pairs`` validation pairs, in batches of 8."""
    return [
        to_batch([val_pairs.sample(i) for i in range(j, min(j + 8, config.val_pairs))])
        for j in range(0, config.val_pairs, 8)
    ]


def _train_step(model, opt, params, config: TrainConfig, step: int, train_pairs):
    """One optimiser step on step ``step``'s batch; return its loss and loss figures."""
    batch = to_batch([train_pairs.sample(step * config.batch + i) for i in range(config.batch)])
    for group in opt.param_groups:
        group["lr"] = _lr(config, step)
    out = model(batch["template"], batch["mask"], batch["crop"])
    loss, stats = flow_loss(out["levels"], batch["flow"], batch["valid"] * batch["mask"])
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 5.0)
    opt.step()
    return loss, stats


def train(
    config: TrainConfig,
    run_dir: str | os.PathLike,
    train_pairs,
    val_pairs,
    stop_after: int | None = None,
) -> dict:
    """Train (or resume) until ``config.steps``, or pause after step ``stop_after`` (the
    schedule is unchanged, so resuming later gives the run that never paused); return the last
    validation figures."""
    run = Path(run_dir)
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    claim_run(run, asdict(config))
    model = build_model(config)
    params = _trainable(model)
    opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=1e-4)
    last = run / "last.pt"
    step, elapsed = resume(last, model, opt)
    model.train()
    _set_frozen_eval(model)
    val = _val_batches(config, val_pairs)
    log = open(run / "log.jsonl", "a")
    figures: dict = {}
    t_last = time.perf_counter()
    end = config.steps if stop_after is None else min(config.steps, stop_after)
    steps = bar(total=end, initial=min(step, end), desc="train-flow", unit="steps")
    while step < end:
        t0 = time.perf_counter()
        loss, stats = _train_step(model, opt, params, config, step, train_pairs)
        step += 1
        elapsed += time.perf_counter() - t0
        if step % config.log_every == 0:
            record = {
                "step": step,
                "loss": float(loss.detach()),
                **stats,
                "lr": _lr(config, step - 1),
                "sec_per_step": (time.perf_counter() - t_last) / config.log_every,
                "elapsed_s": elapsed,
            }
            log_line(log, record)
            t_last = time.perf_counter()
            steps.set_postfix_str(f"loss {float(loss.detach()):.3f}", refresh=False)
        steps.update(1)
        if step % config.val_every == 0 or step == config.steps:
            figures = validate(model, val)
            log_line(log, {"step": step, "val": figures, "elapsed_s": elapsed})
        if step % config.ckpt_every == 0 or step == end:
            save_checkpoint(last, model, opt, step, elapsed, asdict(config))
    steps.close()
    log.close()
    return figures or validate(model, val)
