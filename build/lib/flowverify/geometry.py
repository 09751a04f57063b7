"""Boxes: their conventions, conversions, IoU, non-maximum suppression and inside tests.

Conventions (say which, always):

* ``box_xywh`` ``[x, y, w, h]``: COCO, continuous image coordinates (the files, the evaluator).
* ``box_xyxy`` ``[x0, y0, x1, y1]``: continuous corners (the detector's heads, supervision).
* Points ``xy [N x 2]`` are pixel coordinates with pixel centres at +0.5.
* The *pixel* convention of the Faster R-CNN code TDID builds on (a box spans ``w + 1`` by
  ``h + 1`` pixels) is used only where the authors' published scores need it (SimObj).
"""

from __future__ import annotations

import numpy as np


def xywh_to_xyxy(boxes_xywh: np.ndarray) -> np.ndarray:
    """``[N x 4]`` corners from ``[N x 4]`` xywh boxes (same dtype)."""
    out = np.array(boxes_xywh, copy=True).reshape(-1, 4)
    out[:, 2:] += out[:, :2]
    return out


def xyxy_to_xywh(boxes_xyxy: np.ndarray) -> np.ndarray:
    """``[N x 4]`` xywh boxes from ``[N x 4]`` corners (same dtype)."""
    out = np.array(boxes_xyxy, copy=True).reshape(-1, 4)
    out[:, 2:] -= out[:, :2]
    return out


def inside(xy: np.ndarray, box_xywh) -> np.ndarray:
    """``[N] bool``: the points ``xy [N x 2]`` within the box, edges included."""
    x, y, w, h = box_xywh
    return (xy[:, 0] >= x) & (xy[:, 0] <= x + w) & (xy[:, 1] >= y) & (xy[:, 1] <= y + h)


def iou_xywh(a, b) -> float:
    """IoU of two xywh boxes (0 when the union is empty)."""
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = a[2] * a[3] + b[2] * b[3] - inter
    return float(inter / union) if union > 0 else 0.0


def iou_matrix_coco(dt: np.ndarray, gt: np.ndarray, crowd: np.ndarray) -> np.ndarray:
    """IoU ``[D x G]`` of xywh boxes as pycocotools computes it (crowd: divide by the det's area)."""
    dx1, dy1 = dt[:, 0:1], dt[:, 1:2]
    dx2, dy2 = dx1 + dt[:, 2:3], dy1 + dt[:, 3:4]
    gx1, gy1 = gt[None, :, 0], gt[None, :, 1]
    gx2, gy2 = gx1 + gt[None, :, 2], gy1 + gt[None, :, 3]
    iw = np.minimum(dx2, gx2) - np.maximum(dx1, gx1)
    ih = np.minimum(dy2, gy2) - np.maximum(dy1, gy1)
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    da = dt[:, 2:3] * dt[:, 3:4]
    ga = gt[None, :, 2] * gt[None, :, 3]
    union = np.where(crowd[None, :], da, da + ga - inter)
    return inter / union


def iou_matrix_pixel(boxes_xywh: np.ndarray) -> np.ndarray:
    """Pairwise IoU ``[N x N]`` of xywh boxes in the pixel convention (each box w+1 by h+1)."""
    x1, y1 = boxes_xywh[:, 0], boxes_xywh[:, 1]
    x2, y2 = x1 + boxes_xywh[:, 2], y1 + boxes_xywh[:, 3]
    iw = np.minimum(x2[:, None], x2[None]) - np.maximum(x1[:, None], x1[None]) + 1
    ih = np.minimum(y2[:, None], y2[None]) - np.maximum(y1[:, None], y1[None]) + 1
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    area = (boxes_xywh[:, 2] + 1) * (boxes_xywh[:, 3] + 1)
    return inter / (area[:, None] + area[None] - inter)


def nms(boxes_xyxy: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression (boxes ``[N x 4]`` xyxy), best first;
    ties keep the lower index."""
    boxes = boxes_xyxy
    order = np.lexsort((np.arange(len(scores)), -scores))
    area = (boxes[:, 2] - boxes[:, 0]).clip(0) * (boxes[:, 3] - boxes[:, 1]).clip(0)
    keep = []
    while len(order):
        i, rest = order[0], order[1:]
        keep.append(i)
        ix0 = np.maximum(boxes[i, 0], boxes[rest, 0])
        iy0 = np.maximum(boxes[i, 1], boxes[rest, 1])
        ix1 = np.minimum(boxes[i, 2], boxes[rest, 2])
        iy1 = np.minimum(boxes[i, 3], boxes[rest, 3])
        inter = (ix1 - ix0).clip(0) * (iy1 - iy0).clip(0)
        union = area[i] + area[rest] - inter
        overlap = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
        order = rest[overlap <= iou]
    return np.asarray(keep, dtype=int)


def stratified_subset(template_xy: np.ndarray, count: int) -> np.ndarray:
    """Sorted indices of at most ``count`` points spread evenly over ``template_xy [N x 2]``:
    the point nearest each cell centre of a square grid sized so about ``count`` cells are
    occupied (all points when there are no more than ``count``). Deterministic."""
    xy = np.asarray(template_xy, dtype=np.float64).reshape(-1, 2)
    n = len(xy)
    if n <= count:
        return np.arange(n)
    lo = xy.min(0)
    cell = np.sqrt(n / count)  # template pixels are one per pixel: n/cell^2 cells are occupied
    for attempt in range(20):  # boundary cells add to the count: grow the cell until it fits
        key = np.floor((xy - lo) / cell).astype(np.int64)
        cell_id = key[:, 0] * (int(key[:, 1].max()) + 1) + key[:, 1]
        occupied = np.zeros(int(cell_id.max()) + 1, bool)
        occupied[cell_id] = True  # (counted without sorting; the points are chosen once)
        if occupied.sum() <= count or attempt == 19:
            break
        cell *= 1.05
    centre = (key + 0.5) * cell + lo
    dist = ((xy - centre) ** 2).sum(1)
    order = np.lexsort((np.arange(n), dist, cell_id))
    first = order[np.r_[True, cell_id[order][1:] != cell_id[order][:-1]]]
    if len(first) <= count:
        return np.sort(first)
    return np.sort(first[np.linspace(0, len(first), count, endpoint=False).astype(int)])
