"""Training targets and losses of the detector heads (FCOS-style, one stride-16 level).

A cell is positive for a query object when its centre lies inside one of the object's boxes
and near the box centre (within max(1.5 cells, 20 % of the box side) on each axis); other cells
inside such a box, and cells inside a crowd box of the object, are ignored; every other cell is
background. A cell inside several boxes belongs to the smallest.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from flowverify.detect.model import STRIDE, cell_centres, distances

CENTRE_CELLS, CENTRE_SHARE = 1.5, 0.2


def targets(boxes: torch.Tensor, crowd: torch.Tensor, h: int, w: int) -> dict[str, torch.Tensor]:
    """``boxes`` ``[n x 4]`` and ``crowd`` ``[m x 4]`` (x0, y0, x1, y1, pixels of the window) ->
    ``label`` ``[h x w]`` (1 object, 0 background, -1 ignored), ``ltrb`` ``[h x w x 4]``,
    ``centredness`` ``[h x w]``."""
    cx, cy = cell_centres(h, w)
    label = torch.zeros(h, w)
    ltrb = torch.zeros(h, w, 4)
    for c in crowd:
        inside = (cx > c[0]) & (cx < c[2]) & (cy > c[1]) & (cy < c[3])
        label[inside] = -1
    if len(boxes):
        area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
        order = torch.argsort(area, descending=True)  # smaller boxes written last win
        for b in boxes[order]:
            d = torch.stack([cx - b[0], cy - b[1], b[2] - cx, b[3] - cy], -1)
            inside = d.amin(-1) > 0
            label[inside & (label == 0)] = -1
            mx, my = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
            rx = max(CENTRE_CELLS * STRIDE, CENTRE_SHARE * float(b[2] - b[0]))
            ry = max(CENTRE_CELLS * STRIDE, CENTRE_SHARE * float(b[3] - b[1]))
            near = inside & ((cx - mx).abs() <= rx) & ((cy - my).abs() <= ry)
            if not near.any() and inside.any():  # thin boxes: the cell nearest the centre
                dist = torch.where(inside, (cx - mx) ** 2 + (cy - my) ** 2, torch.inf)
                near = dist == dist.min()
            label[near] = 1
            ltrb[near] = d[near]
    lr, tb = ltrb[..., [0, 2]], ltrb[..., [1, 3]]
    centred = (
        lr.amin(-1) / lr.amax(-1).clamp_min(1e-6) * tb.amin(-1) / tb.amax(-1).clamp_min(1e-6)
    ).sqrt()
    return {"label": label, "ltrb": ltrb, "centredness": centred * (label == 1)}


def giou_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Generalised-IoU loss of ltrb distances ``[n x 4]`` measured from the same points."""
    pa = (pred[:, 0] + pred[:, 2]) * (pred[:, 1] + pred[:, 3])
    ta = (target[:, 0] + target[:, 2]) * (target[:, 1] + target[:, 3])
    iw = torch.minimum(pred[:, 0], target[:, 0]) + torch.minimum(pred[:, 2], target[:, 2])
    ih = torch.minimum(pred[:, 1], target[:, 1]) + torch.minimum(pred[:, 3], target[:, 3])
    inter = iw.clamp_min(0) * ih.clamp_min(0)
    union = pa + ta - inter
    cw = torch.maximum(pred[:, 0], target[:, 0]) + torch.maximum(pred[:, 2], target[:, 2])
    ch = torch.maximum(pred[:, 1], target[:, 1]) + torch.maximum(pred[:, 3], target[:, 3])
    enclose = cw * ch
    giou = inter / union.clamp_min(1e-6) - (enclose - union) / enclose.clamp_min(1e-6)
    return 1 - giou


def detection_loss(raw: torch.Tensor, t: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Sums (not means) of the focal, box and centred-ness losses of one map ``[6 x h x w]``,
    and the number of positive cells; the caller normalises by the batch's positives."""
    label = t["label"]
    keep = label >= 0
    pos = label == 1
    logit = raw[0][keep]
    y = pos[keep].float()
    p = torch.sigmoid(logit)
    ce = F.binary_cross_entropy_with_logits(logit, y, reduction="none")
    p_t = p * y + (1 - p) * (1 - y)
    alpha = 0.25 * y + 0.75 * (1 - y)
    focal = (alpha * (1 - p_t) ** 2 * ce).sum()
    n_pos = int(pos.sum())
    if n_pos == 0:
        zero = raw.sum() * 0
        return {"focal": focal, "box": zero, "centredness": zero, "positives": 0}
    weight = t["centredness"][pos]
    pred = distances(raw[None])[0].permute(1, 2, 0)[pos]
    box = (giou_loss(pred, t["ltrb"][pos]) * weight).sum() / weight.sum().clamp_min(1e-6) * n_pos
    ctr = F.binary_cross_entropy_with_logits(raw[1][pos], weight, reduction="sum")
    return {"focal": focal, "box": box, "centredness": ctr, "positives": n_pos}
