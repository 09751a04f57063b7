"""The detector's encoder: scene and template features (shared by training and use); the
ImageNet blocks, and the last ones fine-tuned where detector weights carry them."""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from flowverify.detect.model import STRIDE, TEMPLATE_SCALES
from flowverify.detect.refine import TAP
from flowverify.errors import InputError
from flowverify.match.backbone import EfficientNetLite0, normalise
from flowverify.match.flowmatchnet import LAST_S16
from flowverify.memory import tune_allocator

SCENE_LONG_SIDE = 960  # the training scenes' size; other images are resized to it


class Encoder:
    """EfficientNet-Lite0 (ImageNet weights, not trained here) to stride 16, in PyTorch or (``graph``, a
    :class:`flowverify.match.runtime.Graph` of :mod:`flowverify.match.onnx_export`'s detector
    encoder) on ONNX Runtime or OpenVINO. ``tuned``: the last blocks fine-tuned
    (:func:`load_tuned`'s ``{"first", "model"}``, from detector weights); ``blocks``: run only
    the stem and the first ``blocks`` blocks (the input of a fine-tuning run's first block)."""

    def __init__(self, graph=None, tuned: dict | None = None, blocks: int = LAST_S16 + 1):
        tune_allocator()  # (flowverify.memory: page faults cost a quarter of a scene's time)
        # frozen: batch norms folded into the convolutions (the same features, a quarter faster)
        self.net = EfficientNetLite0.pretrained(num_blocks=blocks, head=False)
        self.net.fold_batchnorm()
        self.tuned = tuned
        if tuned is not None:
            load_tuned(self.net, tuned)
        self.graph = graph

    @torch.no_grad()
    def __call__(self, rgb: np.ndarray | torch.Tensor) -> torch.Tensor:
        """``[H x W x 3]`` uint8 (or ``[B x 3 x H x W]``) -> features ``[B x 112 x H/16 x W/16]``."""
        if isinstance(rgb, np.ndarray):
            rgb = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None]
        if self.graph is not None:
            return self.graph(normalise(rgb))[-1]
        return self.net.features(normalise(rgb))[-1]

    @torch.no_grad()
    def rest(self, feat: torch.Tensor) -> torch.Tensor:
        """The tuned blocks run on their input (a fine-tuning run's cached features) ->
        ``[B x 112 x h x w]``; without tuned blocks, ``feat`` as it is."""
        if self.tuned is None:
            return feat
        return run_blocks(self.net._blocks[int(self.tuned["first"]) :], feat)

    @torch.no_grad()
    def both(self, rgb: np.ndarray | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[H x W x 3]`` uint8 (or ``[B x 3 x H x W]``) -> the stride-8 features ``[B x 40 x
        H/8 x W/8]`` (block ``flowverify.detect.refine.TAP``) and the stride-16 ones ``[B x 112
        x H/16 x W/16]``."""
        if isinstance(rgb, np.ndarray):
            rgb = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None]
        x = normalise(rgb)
        if self.graph is not None:
            f8, f16 = self.graph(x)
            return f8, f16
        f8, f16 = self.net.features(x, taps=(TAP,))
        return f8, f16

    def templates(
        self, images: list[np.ndarray], masks: list[np.ndarray], stride8: bool = False
    ) -> tuple[list[torch.Tensor], ...]:
        """Template features and cell masks per scale (``TEMPLATE_SCALES``): each view is cut to
        its mask's bounding square, resized, and masked to white outside the object. With
        ``stride8``, also the stride-8 features and cell masks per scale (the refiner's)."""
        feats, cells, feats8, cells8 = [], [], [], []
        squares = [_square(i, m) for i, m in zip(images, masks, strict=True)]
        for size in TEMPLATE_SCALES:
            batch = []
            mask_batch = []
            for img, mask in squares:
                im = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
                mk = cv2.resize(mask.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
                im = np.where(mk[..., None] > 0.5, im, 255).astype(np.uint8)
                batch.append(torch.from_numpy(im).permute(2, 0, 1))
                mask_batch.append(torch.from_numpy(mk))
            mk = torch.stack(mask_batch)[:, None]
            if stride8:
                f8, f16 = self.both(torch.stack(batch))
                feats8.append(f8)
                cells8.append(F.avg_pool2d(mk, STRIDE // 2)[:, 0])
            else:
                f16 = self(torch.stack(batch))
            feats.append(f16)
            cells.append(F.avg_pool2d(mk, STRIDE)[:, 0])
        return (feats, cells, feats8, cells8) if stride8 else (feats, cells)


def tunable_blocks(first: int) -> torch.nn.ModuleList:
    """The ImageNet encoder's blocks ``first`` .. ``LAST_S16`` with their batch norms folded
    (convolutions with biases, nothing left whose statistics train mode would change), to
    fine-tune."""
    if not 0 < first <= LAST_S16:
        raise InputError(f"the first tuned block must lie in 1..{LAST_S16}, got {first}")
    net = EfficientNetLite0.pretrained(num_blocks=LAST_S16 + 1, head=False).fold_batchnorm()
    blocks = torch.nn.ModuleList(net._blocks[first:])
    for p in blocks.parameters():
        p.requires_grad_(True)
    return blocks.train()


def run_blocks(blocks, feat: torch.Tensor) -> torch.Tensor:
    """``feat`` through ``blocks`` in turn (the encoder's tuned blocks, in use and in training)."""
    for block in blocks:
        feat = block(feat)
    return feat


def load_tuned(net: EfficientNetLite0, tuned: dict) -> None:
    """Replace ``net``'s (folded) blocks from ``tuned["first"]`` on by ``tuned["model"]``, the
    state of :func:`tunable_blocks`' module list."""
    first = int(tuned["first"])
    if first + _count(tuned["model"]) != len(net._blocks):
        raise InputError(
            f"tuned encoder blocks {first}.. do not fit an encoder of {len(net._blocks)} blocks"
        )
    torch.nn.ModuleList(net._blocks[first:]).load_state_dict(tuned["model"])


def _count(state: dict) -> int:
    return 1 + max(int(k.split(".", 1)[0]) for k in state)


def _square(image: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The smallest square around the mask (padded with white / background)."""
    ys, xs = np.nonzero(mask)
    cx, cy = (xs.min() + xs.max() + 1) / 2, (ys.min() + ys.max() + 1) / 2
    side = max(xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min(), 16) * 1.05
    x0, y0 = round(float(cx - side / 2)), round(float(cy - side / 2))
    s = round(float(side))
    h, w = mask.shape
    pad = max(0, -x0, -y0, x0 + s - w, y0 + s - h)
    img = cv2.copyMakeBorder(image, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=(255, 255, 255))
    msk = np.pad(mask, pad)
    return img[y0 + pad : y0 + pad + s, x0 + pad : x0 + pad + s], msk[
        y0 + pad : y0 + pad + s, x0 + pad : x0 + pad + s
    ]


def resize_scene(rgb: np.ndarray, long_side: int = SCENE_LONG_SIDE) -> tuple[np.ndarray, float]:
    """The image resized so its longer side is ``long_side``; returns it and the scale."""
    h, w = rgb.shape[:2]
    s = long_side / max(h, w)
    if abs(s - 1) < 1e-6:
        return rgb, 1.0
    size = (max(1, round(w * s)), max(1, round(h * s)))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    return cv2.resize(rgb, size, interpolation=interp), s
