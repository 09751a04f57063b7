"""What every resumable training run shares: its folder's config check, resuming, the schedule."""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from flowverify.errors import InputError
from flowverify.formats.atomic import torch_save_atomic
from flowverify.io import load_checkpoint

RESUMABLE_CHANGES = ("threads",)  # settings a resumed run may change (speed, not the model)


def claim_run(run: Path, config: dict) -> None:
    """Create ``run`` and record ``config``; refuse a folder that holds another config."""
    run.mkdir(parents=True, exist_ok=True)
    path = run / "config.json"

    def key(c: dict) -> dict:
        return {k: v for k, v in c.items() if k not in RESUMABLE_CHANGES}

    if path.exists() and key(json.loads(path.read_text())) != key(config):
        raise InputError(f"{path} holds another configuration; use a new run folder")
    path.write_text(json.dumps(config, indent=2))


def resume(last: Path, model: torch.nn.Module, opt: torch.optim.Optimizer) -> tuple[int, float]:
    """Load ``last`` into model and optimiser when it exists; return (step, elapsed seconds)."""
    if not last.exists():
        return 0, 0.0
    state = load_checkpoint(last)
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    return int(state["step"]), float(state["elapsed"])


def save_checkpoint(
    last: Path,
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    step: int,
    elapsed: float,
    config: dict,
) -> None:
    """Write ``last`` atomically: what :func:`resume` reads back, and the run's config."""
    torch_save_atomic(
        {
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "step": step,
            "elapsed": elapsed,
            "config": config,
        },
        last,
    )


def log_line(log, record: dict) -> None:
    """Append ``record`` to a run's open ``log.jsonl`` as one JSON line, flushed."""
    log.write(json.dumps(record) + "\n")
    log.flush()


def cosine_lr(base: float, warmup: int, steps: int, step: int) -> float:
    """Linear warm-up, then cosine decay to 0 at ``steps``."""
    warm = min(1.0, (step + 1) / warmup)
    return base * warm * 0.5 * (1 + math.cos(math.pi * min(step, steps) / steps))


def run_steps(
    run: Path,
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    saved: dict,
    steps: int,
    lr_at,
    loss_at,
    log_every: int,
    ckpt_every: int,
    desc: str,
) -> dict:
    """The loop of a run whose folder :func:`claim_run` took: resume from ``run/last.pt``,
    then for each step set the learning rate ``lr_at(step)``, take ``loss_at(step)`` (the loss
    and its figures, floats), clip gradients at norm 5 and step; log the figures' means every
    ``log_every`` steps to ``run/log.jsonl`` and checkpoint every ``ckpt_every`` and at the
    end. Returns the last logged figures."""
    import time

    from flowverify.progress import bar

    last = run / "last.pt"
    step, elapsed = resume(last, model, opt)
    figures: dict = {}
    sums: dict[str, float] = {}
    t_last = time.perf_counter()
    shown = bar(total=steps, initial=step, desc=desc, unit="steps")
    with open(run / "log.jsonl", "a") as log:
        while step < steps:
            t0 = time.perf_counter()
            for group in opt.param_groups:
                group["lr"] = lr_at(step)
            loss, parts = loss_at(step)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            opt.step()
            step += 1
            elapsed += time.perf_counter() - t0
            for key, value in parts.items():
                sums[key] = sums.get(key, 0.0) + value
            if step % log_every == 0:
                figures = {k: v / log_every for k, v in sums.items()}
                record = {
                    "step": step,
                    **figures,
                    "lr": lr_at(step - 1),
                    "sec_per_step": (time.perf_counter() - t_last) / log_every,
                    "elapsed_s": elapsed,
                }
                log_line(log, record)
                sums, t_last = {}, time.perf_counter()
                first = next(iter(figures))
                shown.set_postfix_str(f"{first} {figures[first]:.3f}", refresh=False)
            shown.update(1)
            if step % ckpt_every == 0 or step == steps:
                save_checkpoint(last, model, opt, step, elapsed, saved)
    shown.close()
    return figures
