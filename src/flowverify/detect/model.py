"""The one-shot detector's network (TDID-style, anchor-free heads).

An ImageNet-pretrained EfficientNet-Lite0 (blocks 0..10, stride 16, the same truncation
as FlowMatchNet's encoder; in ``detector-s4`` blocks 8-10 fine-tuned with the heads) encodes
the scene once and every template viewpoint of every enrolled object once (at three scales:
192, 96 and 48 px, since an object may appear at any size). A shared 1x1 projection maps both to a matching space. For one query object and every
scene cell the head sees:

* ``part``: the best cosine similarity of the cell with any masked template cell of any view
  and scale (dense template-to-scene correlation, one matrix product);
* ``view_max`` / ``view_mean``: the cosine similarity of the cell with each view's masked
  average embedding, maximum and mean over views;
* the cell's projected features modulated (multiplied channel by channel) by the embedding of
  the view that matches it best (TDID's correlation of a pooled template with the scene).

A small convolutional tower turns these, together with the object-independent scene features,
into an objectness logit, a centred-ness logit and box distances (left, top, right, bottom) in
the FCOS parameterisation. The object-independent half of the first convolution is computed
once per image, so each further enrolled object costs only the match features and the tower.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from flowverify.detect import PRECISIONS
from flowverify.errors import InputError

STRIDE = 16
TEMPLATE_SCALES = (192, 96, 48)


@dataclass(frozen=True)
class DetectorConfig:
    """Architecture settings (saved with the weights)."""

    c_feat: int = 112
    dim: int = 96
    hidden: int = 96


@dataclass
class QueryFeatures:
    """One object's template side, projected: masked template cells ``[K x dim]`` (unit) and
    per-view embeddings ``[V x dim]`` (unit)."""

    cells: torch.Tensor
    views: torch.Tensor


class DetectorHead(nn.Module):
    def __init__(self, config: DetectorConfig = DetectorConfig()):
        super().__init__()
        self.config = config
        d, h = config.dim, config.hidden
        self.proj = nn.Conv2d(config.c_feat, d, 1)
        self.scene_in = nn.Conv2d(d, h, 3, padding=1)
        self.match_in = nn.Conv2d(d + 3, h, 3, padding=1, bias=False)
        self.tower = nn.Sequential(
            nn.ReLU(inplace=True), nn.Conv2d(h, h, 3, padding=1), nn.ReLU(inplace=True)
        )
        self.out = nn.Conv2d(h, 6, 3, padding=1)  # objectness, centred-ness, l t r b
        nn.init.constant_(self.out.bias[0], -4.0)  # focal-loss prior (most cells are background)
        # the dtype of the per-object convolutions (float32; the Detector sets its similarity
        # products' dtype, see ``reduced``)
        self.compute_dtype = torch.float32

    def project(self, feat: torch.Tensor) -> torch.Tensor:
        """Backbone features ``[B x C x H x W]`` -> matching features ``[B x dim x H x W]``."""
        return F.relu(self.proj(feat))

    def query(self, template_feats: list[torch.Tensor], template_masks: list[torch.Tensor]):
        """One object's :class:`QueryFeatures` from its template features per scale
        (``[V x C x h x w]``) and cell masks (``[V x h x w]`` fractions in 0..1)."""
        cells, views = template_cells([self.project(f) for f in template_feats], template_masks)
        return QueryFeatures(cells, views)

    def scene(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per image: unit matching features and the object-independent first-layer term."""
        p = self.project(feat)
        return F.normalize(p, dim=1), self.scene_in(p)

    def forward(self, unit: torch.Tensor, base: torch.Tensor, queries: list[QueryFeatures]):
        """Raw outputs ``[Q x 6 x H x W]`` of Q query objects over one scene (from
        :meth:`scene`, batch 1)."""
        _, d, h, w = unit.shape
        flat = unit.flatten(2)[0]  # d x HW
        # the scene side in the template cells' dtype once, not per query
        cast = flat.to(queries[0].cells.dtype) if queries else flat
        match = []
        for q in queries:
            part = best_similarity(q.cells, cast)
            view_sim = q.views @ flat  # V x HW
            best = view_sim.argmax(0)
            match.append(
                torch.cat(
                    [
                        flat * q.views[best].T,
                        part[None],
                        view_sim.amax(0, keepdim=True),
                        view_sim.mean(0, keepdim=True),
                    ]
                )
            )
        match = torch.stack(match).view(len(queries), d + 3, h, w)
        with reduced(self.compute_dtype):
            return self.out(self.tower(base + self.match_in(match))).float()


def best_similarity(rows: torch.Tensor, flat: torch.Tensor, chunk: int = 128) -> torch.Tensor:
    """``(rows @ flat).amax(0)`` (``[K x C]``, ``[C x N]`` -> ``[N]`` float32), a chunk of rows
    at a time: the same values, without the ``K x N`` product in memory (3.5 times faster at K =
    1,830, N = 8,160 on this machine). The products are taken in ``rows``' dtype: bfloat16
    template cells (:func:`similarity_dtype`) give each similarity within 2 x 2**-8."""
    flat = flat.to(rows.dtype)
    out = (rows[:chunk] @ flat).amax(0)
    for i in range(chunk, len(rows), chunk):
        out = torch.maximum(out, (rows[i : i + chunk] @ flat).amax(0))
    return out.float()


def reduced(dtype: torch.dtype):
    """A context that runs convolutions and linear layers in ``dtype`` (bfloat16: CPU autocast,
    about 1.8 times the float32 rate of the heads' convolutions on this machine; LM-O val mAP
    0.351 against 0.352, the model card), or as they are (float32)."""
    if dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast("cpu", dtype=dtype)


def similarity_dtype(precision: str = "auto") -> torch.dtype:
    """The dtype of the detector's template-to-scene similarity products: ``auto`` takes
    bfloat16 where the CPU's oneDNN multiplies it natively (AVX-512 or AMX; about 5 times the
    float32 rate on this machine), float32 elsewhere, where bfloat16 products are slower."""
    if precision not in PRECISIONS:
        raise InputError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        native = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
        fast = torch.backends.mkldnn.is_available() and native is not None and native()
        return torch.bfloat16 if fast else torch.float32
    return getattr(torch, precision)


def similarity_name(precision: str = "auto") -> str:
    """:func:`similarity_dtype`'s name, as stages record it: "bfloat16" or "float32"."""
    return str(similarity_dtype(precision)).removeprefix("torch.")


def template_cells(
    feats: list[torch.Tensor], masks: list[torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit masked template cells of every view and scale ``[K x C]`` (cells more than half
    covered by the mask; a view with none keeps its most covered cell) and unit per-view masked
    means of the first (largest) scale ``[V x C]``."""
    cells = []
    for feat, mask in zip(feats, masks, strict=True):
        keep = mask > 0.5
        empty = ~keep.flatten(1).any(1)
        if empty.any():
            keep = keep.flatten(1).clone()
            keep[empty, mask.flatten(1).argmax(1)[empty]] = True
            keep = keep.view_as(mask)
        cells.append(F.normalize(feat.permute(0, 2, 3, 1)[keep], dim=1))
    w = masks[0].unsqueeze(1)
    views = F.normalize((feats[0] * w).sum((2, 3)) / w.sum((2, 3)).clamp_min(1e-6), dim=1)
    return torch.cat(cells), views


def decode(raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw head outputs ``[B x 6 x H x W]`` -> scores ``[B x H x W]`` (geometric mean of
    objectness and centred-ness) and boxes ``[B x H x W x 4]`` (x0, y0, x1, y1, input pixels)."""
    h, w = raw.shape[2:]
    score = (torch.sigmoid(raw[:, 0]) * torch.sigmoid(raw[:, 1])).sqrt()
    dist = distances(raw)
    cx, cy = cell_centres(h, w, raw.device)
    boxes = torch.stack([cx - dist[:, 0], cy - dist[:, 1], cx + dist[:, 2], cy + dist[:, 3]], -1)
    return score, boxes


def distances(raw: torch.Tensor) -> torch.Tensor:
    """Box distances ``[B x 4 x H x W]`` in pixels from the raw outputs."""
    return torch.exp(raw[:, 2:6].clamp(max=6.0)) * STRIDE


def cell_centres(h: int, w: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates of the stride-16 cell centres, ``[H x W]`` each."""
    ys = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) * STRIDE
    xs = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) * STRIDE
    return torch.meshgrid(xs, ys, indexing="xy")
