"""Second stage of the detector: re-score each kept box by how much its content looks like the
query object, from the frozen encoder's features (no projection).

For a box and an object, with unit-normalised backbone features:

* ``part``: the mean over the box's cells of each cell's best cosine similarity with any masked
  template cell (any view, any scale);
* ``view``: the mean over the box's cells of the best similarity with a view's masked mean;
* ``roi``: the best similarity of the box's mean feature with a view's masked mean.

The final score is a logistic function of these and the head's logit, fitted on the training
scenes' detections (``fit``): the head finds object-like boxes well but tells instances apart
poorly, and a box-level comparison tells them apart better (measured on val; see the model card).
Box means use integral images, so any number of boxes costs the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from flowverify.detect.calibration import logit
from flowverify.detect.model import STRIDE, best_similarity, template_cells

FEATURES = ("head_logit", "part", "view", "roi")


@dataclass
class RawQuery:
    """An object's unit template cells ``[K x C]`` and view means ``[V x C]`` (backbone space)."""

    cells: torch.Tensor
    views: torch.Tensor


def raw_query(feats: list[torch.Tensor], cells: list[torch.Tensor]) -> RawQuery:
    """An object's :class:`RawQuery` from its template features and cell masks per scale."""
    return RawQuery(*template_cells([f.float() for f in feats], [m.float() for m in cells]))


def integral_image(x: torch.Tensor) -> np.ndarray:
    """``[..., H, W]`` -> zero-padded integral image ``[..., H+1, W+1]`` (float64)."""
    a = x.double().cumsum(-1).cumsum(-2).numpy()
    pad = [(0, 0)] * (a.ndim - 2) + [(1, 0), (1, 0)]
    return np.pad(a, pad)


def _cells(boxes: np.ndarray, h: int, w: int) -> tuple[np.ndarray, ...]:
    """Cell ranges ``[i0, i1) x [j0, j1)`` whose centres lie in each box (at least one cell)."""
    j0 = np.clip(np.ceil(boxes[:, 0] / STRIDE - 0.5), 0, w - 1).astype(int)
    i0 = np.clip(np.ceil(boxes[:, 1] / STRIDE - 0.5), 0, h - 1).astype(int)
    j1 = np.clip(np.floor(boxes[:, 2] / STRIDE - 0.5) + 1, j0 + 1, w).astype(int)
    i1 = np.clip(np.floor(boxes[:, 3] / STRIDE - 0.5) + 1, i0 + 1, h).astype(int)
    return i0, i1, j0, j1


def similarity_maps(unit: torch.Tensor, query: RawQuery) -> torch.Tensor:
    """``[2 x H x W]``: each cell's best similarity with a template cell (part) and with a
    view's masked mean (view), from unit features ``[C x H x W]``."""
    _, h, w = unit.shape
    flat = unit.flatten(1)
    part = best_similarity(query.cells, flat).view(h, w)
    view = best_similarity(query.views, flat).view(h, w)
    return torch.stack([part, view])


def box_features(
    sims: torch.Tensor, feat_integral: np.ndarray, query: RawQuery, boxes: np.ndarray
) -> np.ndarray:
    """``[N x 3]`` (part, view, roi) of boxes ``[N x 4]`` (x0 y0 x1 y1, pixels of the encoded
    image) for one object; ``sims`` its :func:`similarity_maps`, ``feat_integral`` the
    integral image of the raw features ``[C x H+1 x W+1]``."""
    _, h, w = sims.shape
    maps = integral_image(sims)
    i0, i1, j0, j1 = _cells(boxes, h, w)
    area = ((i1 - i0) * (j1 - j0)).astype(np.float64)

    def box_sum(a):
        return a[..., i1, j1] - a[..., i0, j1] - a[..., i1, j0] + a[..., i0, j0]

    means = box_sum(maps) / area  # [2 x N]
    roi = F.normalize(torch.from_numpy(box_sum(feat_integral).T / area[:, None]).float(), dim=1)
    roi_sim = (roi @ query.views.T).amax(1).numpy()
    return np.stack([means[0], means[1], roi_sim], 1)


@dataclass
class Rescorer:
    """``score = sigmoid(weights . [head_logit, part, view, roi] + bias)``."""

    weights: np.ndarray
    bias: float

    def __call__(self, head_score: np.ndarray, feats: np.ndarray) -> np.ndarray:
        x = np.concatenate([logit(head_score)[:, None], feats], 1)
        return 1 / (1 + np.exp(-(x @ self.weights + self.bias)))

    def to_json(self) -> dict:
        return {"features": list(FEATURES), "weights": self.weights.tolist(), "bias": self.bias}

    @classmethod
    def from_json(cls, d: dict) -> Rescorer:
        if list(d["features"]) != list(FEATURES):
            raise ValueError(f"rescorer features {d['features']} are not {FEATURES}")
        return cls(np.asarray(d["weights"], np.float64), float(d["bias"]))


def fit(x: np.ndarray, y: np.ndarray, l2: float = 1e-3) -> Rescorer:
    """Logistic regression of labels ``y`` on ``x`` ``[N x 4]`` (features in FEATURES order)."""
    xt = torch.from_numpy(x).double()
    yt = torch.from_numpy(y.astype(np.float64))
    mean, std = xt.mean(0), xt.std(0).clamp_min(1e-6)
    z = (xt - mean) / std
    w = torch.zeros(x.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=200, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = F.binary_cross_entropy_with_logits(z @ w + b, yt) + l2 * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        weights = (w / std).numpy()
        bias = float(b - (w * mean / std).sum())
    return Rescorer(weights, bias)
