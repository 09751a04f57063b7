"""Third stage of the detector: each kept box refitted from finer features.

The heads place boxes on the stride-16 grid, where an object 50-100 px long spans a handful of
cells: on real clutter many of their boxes overlap the object by an IoU of only 0.3-0.5 (LM-O;
docs/benchmarks.md "The detector on real clutter"). The refiner looks at each kept box again,
in a window ``CONTEXT`` times its size around it, sampled on a ``grid`` x ``grid`` lattice from

* the encoder's stride-8 features (block 4, 40 channels: edges and parts at twice the
  resolution), and
* three maps of the query object at stride 16: the best template-cell similarity and the best
  view similarity of :mod:`flowverify.detect.rescore` and the heads' objectness,

and predicts the box's corrections (centre shift in box sizes, log size ratios, R-CNN's
parameterisation) and the IoU of the box it was given with the object's box. It is trained on
the project's training scenes (``flowverify.detect.training.refine``), on the heads' own kept
boxes and on jittered true boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from flowverify.detect.model import STRIDE, best_similarity, reduced, template_cells
from flowverify.match.flowmatchnet import TAP_S8

STRIDE8 = 8
TAP = TAP_S8  # the EfficientNet-Lite0 block whose output is the stride-8 input (40 channels)
DELTA_STD = (0.1, 0.1, 0.2, 0.2)  # the corrections' scale: the network predicts them divided by it
PASSES = 2  # corrections applied in turn, each from the window of the box the last one gave (val)
MIN_WINDOW = 32.0  # px: the smallest window side, so that a tiny box still sees its surroundings


SCALES8 = (1, 2)  # the template scales (of TEMPLATE_SCALES: 96 and 48 px) matched at stride 8


@dataclass(frozen=True)
class RefineConfig:
    """Architecture settings (saved with the weights): ``c8`` the stride-8 feature channels it
    sees (0: none, only the object's maps), ``cond`` the object's stride-16 maps, ``cond8`` its
    stride-8 maps (the best template-cell similarity at stride 8, ``part_map8``)."""

    c8: int = 0
    cond: int = 3
    cond8: int = 1
    grid: int = 10
    context: float = 2.0
    hidden: int = 64


class BoxRefiner(nn.Module):
    def __init__(self, config: RefineConfig = RefineConfig()):
        super().__init__()
        self.config = config
        c, h = config.c8 + config.cond + config.cond8, config.hidden
        side = (config.grid + 1) // 2
        self.net = nn.Sequential(
            nn.Conv2d(c, 48, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(48, h, 3, stride=2, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(h, h, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Flatten(),
            nn.Linear(h * side * side, 128),
            nn.ReLU(inplace=True),
            nn.Linear(128, 5),  # 4 corrections, the given box's IoU logit
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.compute_dtype = torch.float32  # its layers' dtype (model.reduced; the Detector's)

    def forward(self, feat8: torch.Tensor, cond: torch.Tensor, boxes: torch.Tensor):
        """``feat8`` ``[c8 + cond8 x H8 x W8]`` (the scene's stride-8 features, then the
        object's stride-8 maps), ``cond`` ``[3 x H16 x W16]`` (one scene, one object), ``boxes``
        ``[N x 4]`` (x0 y0 x1 y1, pixels of the encoded scene) -> corrections ``[N x 4]``
        (divided by ``DELTA_STD``) and IoU logits ``[N]``."""
        if not len(boxes):
            return boxes.new_zeros(0, 4), boxes.new_zeros(0)
        x = torch.cat(
            [
                sample_windows(feat8, boxes, self.config, STRIDE8),
                sample_windows(cond, boxes, self.config, STRIDE),
            ],
            1,
        )
        with reduced(self.compute_dtype):
            out = self.net(x).float()
        return out[:, :4], out[:, 4]


def template_cells8(feats8: list[torch.Tensor], cells8: list[torch.Tensor]) -> torch.Tensor:
    """An object's unit masked stride-8 template cells ``[K x 40]`` of the scales ``SCALES8``
    (from :meth:`Encoder.templates` with ``stride8``)."""
    return template_cells(
        [feats8[i].float() for i in SCALES8], [cells8[i].float() for i in SCALES8]
    )[0]


def part_map8(unit8: torch.Tensor, cells8: torch.Tensor) -> torch.Tensor:
    """``[1 x H x W]``: each stride-8 cell's best similarity with a template cell, from unit
    stride-8 features ``[40 x H x W]``."""
    _, h, w = unit8.shape
    return best_similarity(cells8, unit8.flatten(1)).view(1, h, w)


def windows(boxes: torch.Tensor, context: float) -> torch.Tensor:
    """The windows ``[N x 4]`` around ``boxes``: ``context`` times their size, at least
    ``MIN_WINDOW`` px on a side, on the same centres."""
    c = (boxes[:, :2] + boxes[:, 2:]) / 2
    half = ((boxes[:, 2:] - boxes[:, :2]) * context).clamp_min(MIN_WINDOW) / 2
    return torch.cat([c - half, c + half], 1)


def sample_windows(
    maps: torch.Tensor, boxes: torch.Tensor, config: RefineConfig, stride: int
) -> torch.Tensor:
    """Bilinear samples ``[N x C x grid x grid]`` of ``maps`` ``[C x H x W]`` (cells of
    ``stride`` px) at the centres of a ``grid`` x ``grid`` lattice over each box's window
    (:func:`lattice`; zeros outside the scene)."""
    g = config.grid
    xs, ys = lattice(boxes, config)
    _, h, w = maps.shape
    gx = xs / (stride * w) * 2 - 1
    gy = ys / (stride * h) * 2 - 1
    grid = torch.stack(torch.broadcast_tensors(gx[:, None, :], gy[:, :, None]), -1)  # N g g 2
    out = F.grid_sample(
        maps[None], grid.reshape(1, -1, g, 2), align_corners=False, padding_mode="zeros"
    )
    return out[0].view(maps.shape[0], -1, g, g).transpose(0, 1)


def apply(boxes: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """``boxes`` ``[N x 4]`` corrected by ``deltas`` (divided by ``DELTA_STD``)."""
    d = deltas * deltas.new_tensor(DELTA_STD)
    size = boxes[:, 2:] - boxes[:, :2]
    c = (boxes[:, :2] + boxes[:, 2:]) / 2 + d[:, :2] * size
    half = size * torch.exp(d[:, 2:].clamp(-2.0, 2.0)) / 2
    return torch.cat([c - half, c + half], 1)


def targets(boxes: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """The corrections (divided by ``DELTA_STD``) that take ``boxes`` to ``truth`` (both
    ``[N x 4]``)."""
    size = (boxes[:, 2:] - boxes[:, :2]).clamp_min(1e-3)
    tsize = (truth[:, 2:] - truth[:, :2]).clamp_min(1e-3)
    dc = ((truth[:, :2] + truth[:, 2:]) - (boxes[:, :2] + boxes[:, 2:])) / 2 / size
    ds = torch.log(tsize / size)
    return torch.cat([dc, ds], 1) / boxes.new_tensor(DELTA_STD)


class PartMap8:
    """An object's :func:`part_map8` computed only where a window reads it: ``for_boxes``
    fills the cells that the bilinear samples of the given boxes' windows
    (:func:`sample_windows`) read and that are not filled yet, so the refiner sees the values
    of the whole map (to float rounding), at the cost of the cells it reads (a window more than
    ``grid`` cells wide reads only two of every few columns and rows)."""

    def __init__(self, unit8: torch.Tensor, cells8: torch.Tensor, config: RefineConfig):
        # the scene side in the template cells' dtype once, not per window
        self.unit, self.cells, self.config = unit8.flatten(1).to(cells8.dtype), cells8, config
        _, self.h, self.w = unit8.shape
        self.map = torch.zeros(1, self.h, self.w)
        self.done = torch.zeros(self.h, self.w, dtype=torch.bool)

    def for_boxes(self, boxes: torch.Tensor) -> torch.Tensor:
        xs, ys = lattice(boxes, self.config)
        need = torch.zeros(self.h, self.w, dtype=torch.bool)
        rows, cols = read_cells(ys, self.h), read_cells(xs, self.w)
        need[rows[:, :, None], cols[:, None, :]] = True
        todo = torch.nonzero((need & ~self.done).flatten())[:, 0]
        if len(todo):
            self.map.view(-1)[todo] = best_similarity(self.cells, self.unit[:, todo])
            self.done.view(-1)[todo] = True
        return self.map


def lattice(boxes: torch.Tensor, config: RefineConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The sample points of each box's window, ``xs`` and ``ys`` ``[N x grid]`` (pixels), as
    :func:`sample_windows` takes them."""
    win = windows(boxes, config.context)
    t = (torch.arange(config.grid, dtype=torch.float32, device=boxes.device) + 0.5) / config.grid
    xs = win[:, 0:1] + t[None] * (win[:, 2:3] - win[:, 0:1])
    ys = win[:, 1:2] + t[None] * (win[:, 3:4] - win[:, 1:2])
    return xs, ys


def read_cells(coords: torch.Tensor, size: int, eps: float = 1e-3) -> torch.Tensor:
    """``[N x 3 grid]``: the stride-8 cell indices (clipped to ``0..size-1``) whose values a
    bilinear sample at ``coords`` ``[N x grid]`` (pixels) reads: the two cells around it, and
    a third where it lies within ``eps`` of a cell centre, so that rounding cannot drop one."""
    u = coords / STRIDE8 - 0.5  # in cell units, cell centres at integers
    lo = torch.floor(u - eps)
    idx = torch.cat([lo, lo + 1, torch.floor(u + eps) + 1], 1)
    return idx.clamp(0, size - 1).long()


@torch.no_grad()
def refit(
    refiner: BoxRefiner,
    feat8,
    maps: torch.Tensor,
    boxes: np.ndarray,
    passes: int = PASSES,
) -> tuple[np.ndarray, np.ndarray]:
    """One object's ``boxes`` ``[N x 4]`` (pixels of the encoded scene) corrected by the
    refiner ``passes`` times (not clipped: the detector clips its boxes to the image last, as
    without one), and the refiner's IoU for each corrected box ``[N]`` (its fit, 0..1).
    ``feat8(boxes)``: the refiner's stride-8 input for windows around those boxes."""
    b = torch.from_numpy(np.ascontiguousarray(boxes, np.float32))
    for _ in range(passes):
        deltas, _ = refiner(feat8(b), maps, b)
        b = apply(b, deltas)
    _, logit = refiner(feat8(b), maps, b)
    return b.numpy(), torch.sigmoid(logit).numpy()
