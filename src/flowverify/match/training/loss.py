"""Multi-scale masked end-point-error loss (paper Appendix C) and the confidence target."""

from __future__ import annotations

import torch
from torch.nn import functional as F

LEVEL_WEIGHTS = {16: 0.5, 8: 0.75, 4: 1.0}
CONF_THRESHOLD_PX = 3.0  # the confidence head predicts "end-point error below 3 px"
CONF_WEIGHT = 0.1


def pool_targets(
    flow: torch.Tensor, valid: torch.Tensor, stride: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground truth at a level: flow averaged over each stride x stride cell's valid pixels, and
    the cells more than half valid. ``flow [B x 2 x H x W]``, ``valid [B x 1 x H x W]``."""
    v = F.avg_pool2d(valid, stride)
    f = F.avg_pool2d(flow * valid, stride) / v.clamp_min(1e-6)
    return f, v > 0.5


def flow_loss(levels: list, flow: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """Weighted sum over levels of the masked mean EPE, plus the confidence BCE at each level."""
    total = flow.new_zeros(())
    stats = {}
    for stride, pred, conf in levels:
        gt, ok = pool_targets(flow, valid, stride)
        epe = (pred - gt).norm(dim=1, keepdim=True)
        n = ok.sum().clamp_min(1)
        level_epe = (epe * ok).sum() / n
        target = (epe.detach() < CONF_THRESHOLD_PX * max(1, stride // 4)).float()
        bce = (F.binary_cross_entropy_with_logits(conf, target, reduction="none") * ok).sum() / n
        total = total + LEVEL_WEIGHTS[stride] * level_epe + CONF_WEIGHT * bce
        stats[f"epe{stride}"] = float(level_epe.detach())
        stats[f"bce{stride}"] = float(bce.detach())
    return total, stats


def pck(pred: torch.Tensor, flow: torch.Tensor, valid: torch.Tensor) -> dict:
    """EPE and PCK@1/3/5 px over valid template pixels, at full resolution."""
    epe = (pred - flow).norm(dim=1)[valid[:, 0] > 0.5]
    if epe.numel() == 0:
        return {
            "epe": float("nan"),
            "pck1": float("nan"),
            "pck3": float("nan"),
            "pck5": float("nan"),
        }
    return {
        "epe": float(epe.mean()),
        **{f"pck{t}": float((epe < t).float().mean()) for t in (1, 3, 5)},
    }


def distil_loss(levels: list, teacher: list, mask: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """A student's levels against its teacher's, over the template's mask: the mean distance
    between their coordinates and the BCE of the student's confidence against the teacher's
    probability, weighted as :func:`flow_loss` weighs the levels. ``mask [B x 1 x H x W]``."""
    total = mask.new_zeros(())
    stats = {}
    for (stride, pred, conf), (_, t_pred, t_conf) in zip(levels, teacher, strict=True):
        ok = F.avg_pool2d(mask, stride) > 0.5
        n = ok.sum().clamp_min(1)
        gap = ((pred - t_pred).norm(dim=1, keepdim=True) * ok).sum() / n
        target = torch.sigmoid(t_conf)
        bce = (F.binary_cross_entropy_with_logits(conf, target, reduction="none") * ok).sum() / n
        total = total + LEVEL_WEIGHTS[stride] * gap + CONF_WEIGHT * bce
        stats[f"gap{stride}"] = float(gap.detach())
    return total, stats
