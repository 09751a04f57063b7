"""Resumable, seeded, logged training of FlowMatchNet on the CPU.

``run_dir`` holds ``last.pt`` (model, optimiser, step; written atomically every ``ckpt_every``
steps), ``log.jsonl`` (one line per ``log_every`` steps, and one per validation) and
``config.json``. Re-running the same command resumes from ``last.pt``; the data are a pure
function of (seed, step), so an interrupted run continues with the batches it would have seen.

**Distillation** (``distil``: the teacher's weights; ``refine``: the student's refinement
decoders, :data:`flowverify.match.flowmatchnet.REFINE_DECODERS`): the student starts as the
teacher wherever their layers agree (the encoder, the coarse level, the refinement levels'
projections), trains only its refinement levels, on the teacher's encoder features, against
the true flow and the teacher's coordinates and confidences at strides 8 and 4
(:func:`flowverify.match.training.loss.distil_loss`).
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
from flowverify.match.training.loss import distil_loss, flow_loss, pck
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
    refine: str = "standard"  # FlowMatchConfig.refine: the refinement decoders
    distil: str | None = None  # the teacher's weights (a name or a file): distil its refinement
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


REFINEMENT = ("ref8.", "ref4.")  # what a distilled student trains
SHARED = ("ref8.proj.", "ref4.proj.")  # of those, what it starts with from its teacher


def build_model(config: TrainConfig) -> FlowMatchNetModule:
    arch = FlowMatchConfig(encoder=config.encoder, context=config.context, refine=config.refine)
    model = FlowMatchNetModule(arch)
    if config.distil and config.init:
        raise InputError("a distilled student starts from its teacher: give --distil or --init")
    if config.distil:
        teacher = load_teacher(config.distil)
        state = {
            k: v
            for k, v in teacher.state_dict().items()
            if not k.startswith(REFINEMENT) or k.startswith(SHARED)
        }
        missing, unexpected = model.load_state_dict(state, strict=False)
        outside = [k for k in [*missing, *unexpected] if not k.startswith(REFINEMENT)]
        if outside:
            raise InputError(
                f"the student differs from its teacher {config.distil} outside the refinement "
                f"levels ({outside[:3]}): give it the teacher's encoder and --context"
            )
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


def load_teacher(weights: str) -> FlowMatchNetModule:
    """The teacher's network (shipped weights by name or a file), unfolded, in eval mode."""
    from flowverify.io import resolve_weights
    from flowverify.match.api import WEIGHTS

    path = resolve_weights(weights, "flowverify.match", WEIGHTS, "FlowMatchNet")
    state = load_checkpoint(path)
    teacher = FlowMatchNetModule(FlowMatchConfig(**state["config"]))
    teacher.load_state_dict(state["model"])
    for p in teacher.parameters():
        p.requires_grad = False
    return teacher.eval()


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


def _trainable(model: FlowMatchNetModule, distil: bool = False) -> list[torch.nn.Parameter]:
    """Freeze the ImageNet blocks (:data:`FROZEN_BLOCKS`), and for a distilled student every
    layer but its refinement levels; return the parameters left to train."""
    for module in _frozen(model):
        for p in module.parameters():
            p.requires_grad = False
    if distil:
        for name, p in model.named_parameters():
            p.requires_grad = name.startswith(REFINEMENT)
    return [p for p in model.parameters() if p.requires_grad]


def _val_batches(config: TrainConfig, val_pairs) -> list[dict]:
    """The first ``config.val_pairs`` validation pairs, in batches of 8."""
    return [
        to_batch([val_pairs.sample(i) for i in range(j, min(j + 8, config.val_pairs))])
        for j in range(0, config.val_pairs, 8)
    ]


def _train_step(model, opt, params, config: TrainConfig, step: int, train_pairs, teacher=None):
    """One optimiser step on step ``step``'s batch; return its loss and loss figures."""
    batch = to_batch([train_pairs.sample(step * config.batch + i) for i in range(config.batch)])
    for group in opt.param_groups:
        group["lr"] = _lr(config, step)
    valid = batch["valid"] * batch["mask"]
    if teacher is None:
        out = model(batch["template"], batch["mask"], batch["crop"])
        loss, stats = flow_loss(out["levels"], batch["flow"], valid)
    else:  # (the student's encoder and coarse level are its teacher's: computed once)
        with torch.no_grad():
            ft, fc = teacher.encode(batch["template"]), teacher.encode(batch["crop"])
            taught = teacher.forward_features(ft, fc, batch["mask"], False)["levels"][1:]
        levels = model.forward_features(ft, fc, batch["mask"], False)["levels"][1:]
        loss, stats = flow_loss(levels, batch["flow"], valid)
        gap, more = distil_loss(levels, taught, batch["mask"])
        loss, stats = loss + gap, {**stats, **more}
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
    teacher = load_teacher(config.distil) if config.distil else None
    params = _trainable(model, teacher is not None)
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
        loss, stats = _train_step(model, opt, params, config, step, train_pairs, teacher)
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
