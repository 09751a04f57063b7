"""The refinement levels' window correlations (:class:`flowverify.match.flowmatchnet.Refine`).

Each template cell's feature is dotted with the crop's features bilinearly sampled in a window
of ``(2 radius + 1)^2`` points around its current estimate, whole cells apart (RAFT's local
correlation). The window's offsets are whole cells, so its samples share one pair of bilinear
weights: the products at the ``n x n`` cells around the window (``n = 2 radius + 2``) are
gathered, then interpolated. :func:`window_correlation` gathers the crop's cells from rows
prepared once per crop (:func:`window_rows`); :func:`lookup_correlation` gathers the products
from the all-pairs correlation, cheaper on small grids. Both give the numbers of sampling every
channel with ``grid_sample`` (zero padding), to float rounding.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F


def window_rows(c: torch.Tensor, radius: int) -> torch.Tensor:
    """The crop side of :func:`window_correlation`: of unit features ``c [B x C x h x w]``
    zero-padded by ``p = 2 radius + 3`` cells on each side, every run of ``n = 2 radius + 2``
    cells along a row, one row of the result per run's first cell: ``[B x (h + 2p + n - 1)(w +
    2p) x n C]``, the runs row by row, each cell's channels together. Computed once per crop."""
    n, p = 2 * radius + 2, 2 * radius + 3
    b, ch, _, w = c.shape
    wp = w + 2 * p
    padded = F.pad(c, (p, p + n - 1, p, p + n - 1)).permute(0, 2, 3, 1)  # B x rows x cols x C
    runs = torch.cat([padded[:, :, dx : dx + wp] for dx in range(n)], -1)
    return runs.reshape(b, -1, n * ch)


def _window_start(xy: torch.Tensor, h: int, w: int, radius: int, size: int):
    """Where each window's ``n x n`` cells start (``n = 2 radius + 2``; ``[B x 2 x H x W]``, whole
    numbers as floats, x then y, cells of an ``h x w`` grid over the ``size``-pixel crop) and the
    bilinear fractions the window's samples share, for positions ``xy`` (pixels). A position is
    clamped where its window lies wholly outside the grid (it reads zeros there either way); a
    NaN one reads zeros."""
    cells = xy.new_tensor([w, h]).view(1, 2, 1, 1)
    u = torch.nan_to_num(xy, nan=-float(size)) / size * cells - 0.5  # cell centres at integers
    u = torch.maximum(torch.minimum(u, cells + radius + 1), cells.new_tensor(-radius - 2.0))
    base = torch.floor(u)
    return base - radius, u - base


def _interpolate(d: torch.Tensor, frac: torch.Tensor) -> torch.Tensor:
    """The window's ``(2r+1)^2`` bilinear samples ``[B x K x H x W]`` (dy-major) from the
    products at its ``n x n`` cells ``d [B x H x W x n x n]`` and the fractions ``frac``."""
    b, h, w = d.shape[:3]
    fx, fy = frac[:, 0, :, :, None, None], frac[:, 1, :, :, None, None]
    top = d[..., :-1, :-1] + fx * (d[..., :-1, 1:] - d[..., :-1, :-1])
    bottom = d[..., 1:, :-1] + fx * (d[..., 1:, 1:] - d[..., 1:, :-1])
    corr = top + fy * (bottom - top)  # [B x H x W x 2r+1 x 2r+1]
    return corr.reshape(b, h, w, -1).permute(0, 3, 1, 2)


def window_correlation(
    t: torch.Tensor, rows: torch.Tensor, xy: torch.Tensor, radius: int, size: int
) -> torch.Tensor:
    """``[B x K x H x W]``, ``K = (2 radius + 1)^2``: each template cell's feature (``t [B x C x
    H x W]``, unit) dotted with the crop's features (of :func:`window_rows`, batch 1 or B, a
    grid of the same H x W cells over the ``size``-pixel crop) bilinearly sampled at ``xy [B x 2
    x H x W]`` (pixels) plus whole cells ``-radius..radius`` in x and y, dy-major, zero outside
    the crop (``grid_sample`` with zero padding; a NaN position reads zeros).

    The window's offsets are whole cells, so its samples share one pair of bilinear weights:
    each template cell gathers the ``n x n`` crop cells around its window (``n`` rows of
    ``rows``), dots them with its feature (one batched matrix product), and interpolates the
    ``n x n`` products to the window: the numbers of sampling every channel, to float rounding,
    in a fraction of its time on ONNX Runtime (docs/benchmarks.md, "FlowMatchNet's graphs
    operator by operator")."""
    b, ch, h, w = t.shape
    n, p = 2 * radius + 2, 2 * radius + 3
    wp = w + 2 * p
    start, frac = _window_start(xy, h, w, radius, size)
    start = (start + p).long()  # in the padded grid
    crop = torch.arange(b, device=xy.device) % rows.shape[0]  # each template's crop (1 or B)
    first = start[:, 1] * wp + start[:, 0] + (crop * rows.shape[1]).view(-1, 1, 1)
    idx = first.unsqueeze(-1) + torch.arange(n, device=xy.device) * wp  # [B x H x W x n]
    runs = rows.reshape(-1, rows.shape[-1])[idx.reshape(-1)]  # [BHWn x n C]
    cells = t.permute(0, 2, 3, 1).reshape(b * h * w, ch, 1)
    d = torch.matmul(runs.view(b * h * w, n * n, ch), cells).view(b, h, w, n, n)
    return _interpolate(d, frac)


def lookup_correlation(
    t: torch.Tensor, c: torch.Tensor, xy: torch.Tensor, radius: int, size: int
) -> torch.Tensor:
    """:func:`window_correlation`'s numbers from the crop's unit features ``c [B x C x H x W]``
    (batch 1 or B) as RAFT computes them: the all-pairs correlation (one matrix product), then
    each template cell's ``n x n`` window cells gathered from its row (zero outside the crop)
    and interpolated. Cheaper on small grids."""
    b, _, h, w = t.shape
    n = 2 * radius + 2
    corr = torch.matmul(t.flatten(2).transpose(1, 2), c.flatten(2))  # [B x HW x HW]
    start, frac = _window_start(xy, h, w, radius, size)
    steps = torch.arange(n, dtype=xy.dtype, device=xy.device)
    xs, ys = start[:, 0].unsqueeze(-1) + steps, start[:, 1].unsqueeze(-1) + steps  # [B x H x W x n]
    inside = ((ys >= 0) & (ys < h)).unsqueeze(-1) & ((xs >= 0) & (xs < w)).unsqueeze(-2)
    idx = ys.clamp(0, h - 1).unsqueeze(-1) * w + xs.clamp(0, w - 1).unsqueeze(-2)
    d = torch.gather(corr, 2, idx.long().view(b, h * w, n * n)).view(b, h, w, n, n)
    return _interpolate(d * inside, frac)
