"""FlowMatchNet (paper Appendix B): dense template-to-crop correspondences.

Input: a template ``[B x 3 x 256 x 256]`` with its mask ``[B x 1 x 256 x 256]`` and a detection crop
``[B x 3 x 256 x 256]``. Output: for every template pixel the *absolute* position in the crop,
``[B x 2 x 256 x 256]`` float, crop pixels with pixel centres at +0.5, and a confidence logit
``[B x 1 x 256 x 256]`` (beyond the paper: where the network believes its flow is within 3 px).

Architecture (coarse to fine, FlowNetC-style, every level with CoordConv channels):

1. A siamese encoder: EfficientNet-Lite0, ImageNet-pretrained, truncated after block 10 (stride
   16, 112 channels); its stride-8 and stride-4 activations are kept for refinement.
2. Stride 16: the *full all-pairs correlation* of template and crop features, one matrix product
   ``[B x HW x HW]`` (never a ``B x C x HW x HW`` tensor). Each template cell sees its whole
   correlation row as channels (FlowNetC), plus the soft-argmax of that row; a decoder predicts
   absolute crop coordinates as a correction of the soft-argmax.
3. Strides 8 and 4: the coordinates are upsampled, crop features are sampled in a (2r+1)^2 window
   around them (local correlation), and a decoder predicts a residual and the confidence.
4. Optionally (``FlowMatchConfig.context``, beyond the paper), each level's decoder ends in a
   residual stack of dilated convolutions (:class:`Context`) whose receptive field spans the
   object: most remaining errors lie inside textureless regions, where only far-away texture and
   the outline say where a pixel went.

What the decoders take from the template alone (its projected features, its mask, and their
share of each decoder's first convolution: a convolution is linear, so the convolution of the
concatenated input is the sum of those of its parts) is :class:`TemplateSide`, computed once per
template; what they take from the crop alone is :class:`CropSide`, computed once per crop. A
prepared template reuses its side for every crop (the same numbers up to float rounding as
computing everything per pair).

The paper's encoder (three convolutions) is :class:`ConvEncoder`, for the comparison.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import nn
from torch.nn import functional as F

from flowverify.errors import InputError
from flowverify.io import load_checkpoint
from flowverify.match.backbone import EfficientNetLite0, pretrained_path
from flowverify.match.windows import lookup_correlation, window_correlation, window_rows

SIZE = 256  # network input size (template and crop)
TAP_S4, TAP_S8, LAST_S16 = 2, 4, 10  # EfficientNet-Lite0 block indices
LOOKUP_MAX_CELLS = 32 * 32  # levels up to this size use the all-pairs lookup (see Refine)


def lookup(h: int, w: int) -> bool:
    """Whether a refinement level of ``h x w`` cells looks its windows up in the all-pairs
    correlation (:class:`Refine`)."""
    return h * w <= LOOKUP_MAX_CELLS


# the refinement decoders by name: (stride-8 widths, stride-4 widths, context blocks there when
# FlowMatchConfig.context); "light" is distilled from "standard" (``train-flow --distil``)
REFINE_DECODERS = {"standard": ((64, 32), (24,), True), "light": ((32,), (16,), False)}


@dataclass(frozen=True)
class FlowMatchConfig:
    """Architecture settings (saved with the weights)."""

    encoder: str = "efficientnet_lite0"  # or "conv3" (the paper's three-conv encoder)
    dim16: int = 64
    dim8: int = 32
    dim4: int = 16
    radius8: int = 3
    radius4: int = 2
    context: bool = False  # dilated context blocks at every level (see Context)
    refine: str = "standard"  # the refinement decoders (REFINE_DECODERS)

    def __post_init__(self) -> None:
        if self.refine not in REFINE_DECODERS:
            known = ", ".join(REFINE_DECODERS)
            raise InputError(f"unknown refinement decoder {self.refine!r}: use {known}")


def coord_grid(b: int, h: int, w: int, stride: float, device=None) -> torch.Tensor:
    """Pixel-centre coordinates ``[B x 2 x H x W]`` (x, y) in input pixels of a stride-``stride`` grid."""
    ys = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) * stride
    xs = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) * stride
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy]).unsqueeze(0).expand(b, -1, -1, -1)


def coord_channels(x: torch.Tensor) -> torch.Tensor:
    """CoordConv: append normalised x, y in [-1, 1] to ``x``."""
    b, _, h, w = x.shape
    g = coord_grid(b, h, w, 1.0, x.device)
    g = g / torch.tensor([w, h], device=x.device, dtype=x.dtype).view(1, 2, 1, 1) * 2 - 1
    return torch.cat([x, g], dim=1)


def project(proj: nn.Module, f: torch.Tensor) -> torch.Tensor:
    """L2-normalised projection of CoordConv features."""
    return F.normalize(proj(coord_channels(f)), dim=1)


def conv_part(conv: nn.Conv2d, x: torch.Tensor, channels: list[int], bias: bool) -> torch.Tensor:
    """``conv`` applied to ``x``, which holds only the input channels ``channels`` of it (the
    convolutions of the parts of a split input, one of them with the bias, sum to the whole)."""
    weight = conv.weight[:, channels]
    return F.conv2d(x, weight, conv.bias if bias else None, conv.stride, conv.padding)


def _size(x: torch.Tensor) -> tuple[int, int]:
    """``x``'s height and width as plain integers (fixed in an exported graph, where the
    adaptive pooling needs them constant)."""
    return int(x.shape[-2]), int(x.shape[-1])


def _split(total: int, template: list[int]) -> tuple[list[int], list[int]]:
    """A decoder input's channels: (the template's, the others) in input order."""
    own = set(template)
    return template, [c for c in range(total) if c not in own]


COARSE_FIELDS = ("t16", "pre16", "m16")  # what the coarse level reads of a TemplateSide
REFINE_FIELDS = ("t8", "pre8", "t4", "pre4")  # what refinement reads


@dataclass
class TemplateSide:
    """What the decoders take from ``B`` templates alone (:meth:`FlowMatchNetModule.template_side`).

    ``t16 [B x HW x D]``: unit projected stride-16 features times the correlation temperature;
    ``pre16 [B x 96 x h x w]``: the coarse decoder's first convolution over the template's
    channels (its projection, the cell coordinates, the mask), bias included; ``m16 [B x 1 x h x
    w]``: the mask's share of each stride-16 cell; ``t8, pre8, t4, pre4``: the same for the
    refinement levels (:meth:`Refine.template_side`)."""

    t16: torch.Tensor
    pre16: torch.Tensor
    m16: torch.Tensor
    t8: torch.Tensor
    pre8: torch.Tensor
    t4: torch.Tensor
    pre4: torch.Tensor

    @classmethod
    def cat(cls, sides: list[TemplateSide], only: tuple[str, ...] | None = None) -> TemplateSide:
        """The sides of several templates as one batch; ``only``: just those fields (the
        others None: the coarse level reads :data:`COARSE_FIELDS`, refinement the rest)."""
        return cls(
            *(
                torch.cat([getattr(s, f.name) for s in sides])
                if only is None or f.name in only
                else None
                for f in fields(cls)
            )
        )


@dataclass
class CropSide:
    """What the decoders take from crops alone (:meth:`FlowMatchNetModule.crop_side`), batch 1
    (one crop for every template) or B: ``c16 [B x D x HW]`` unit projected stride-16 features,
    ``cp16 [B x D x 96]`` their product with the correlation projection's weights, ``c8``,
    ``c4`` the refinement levels' (:meth:`Refine.crop_side`: the unit projected stride-8
    features ``[B x D8 x 32 x 32]``, the stride-4 ones' runs ``[B x P x n D4]``)."""

    c16: torch.Tensor
    cp16: torch.Tensor
    c8: torch.Tensor
    c4: torch.Tensor


def conv_block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.LeakyReLU(0.1, inplace=True))


class Context(nn.Module):
    """A residual stack of dilated 3x3 convolutions on a decoder's hidden state: it lets a cell
    in a textureless region see the object's textured parts and outline far away. The last
    convolution starts at zero, so adding it to trained weights leaves their output unchanged."""

    def __init__(self, width: int, dilations: tuple[int, ...]):
        super().__init__()
        layers = []
        for d in dilations:
            layers += [nn.Conv2d(width, width, 3, padding=d, dilation=d), nn.LeakyReLU(0.1, True)]
        self.body = nn.Sequential(*layers)
        self.out = nn.Conv2d(width, width, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return z + self.out(self.body(z))


def context(enabled: bool, width: int, dilations: tuple[int, ...]) -> nn.Module:
    return Context(width, dilations) if enabled else nn.Identity()


class ConvEncoder(nn.Module):
    """The paper's encoder: three strided convolutions (trained from scratch), same taps."""

    def __init__(self):
        super().__init__()
        self.s4 = nn.Sequential(
            conv_block(3, 32),
            nn.Conv2d(32, 24, 3, 2, 1),
            nn.ReLU(),
            nn.Conv2d(24, 24, 3, 2, 1),
            nn.ReLU(),
        )
        self.s8 = nn.Sequential(nn.Conv2d(24, 40, 3, 2, 1), nn.ReLU(), conv_block(40, 40))
        self.s16 = nn.Sequential(nn.Conv2d(40, 112, 3, 2, 1), nn.ReLU(), conv_block(112, 112))
        self.channels = (24, 40, 112)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        f4 = self.s4(x)
        f8 = self.s8(f4)
        return [f4, f8, self.s16(f8)]


class LiteEncoder(nn.Module):
    """EfficientNet-Lite0 blocks 0..10; returns stride 4, 8 and 16 features."""

    def __init__(self):
        super().__init__()
        # The ImageNet checkpoint gives the shapes and the initial weights; FlowMatchNet's own
        # weights are loaded over it.
        self.net = EfficientNetLite0(
            load_checkpoint(pretrained_path()), num_blocks=LAST_S16 + 1, head=False
        )
        self.channels = (
            self.net.channels[TAP_S4],
            self.net.channels[TAP_S8],
            self.net.channels[LAST_S16],
        )

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return self.net.features(x, taps=(TAP_S4, TAP_S8))


class Refine(nn.Module):
    """One refinement level: local correlation around the current estimate, residual decoder.

    The local correlation is the dot product of each template cell's feature with the crop's
    features bilinearly sampled in a (2r+1)^2 window. Bilinear sampling is linear, so on small
    grids it is computed as RAFT does: all-pairs correlation (a matrix product), then the window
    looked up in it (:func:`lookup_correlation`); on larger grids from the crop's cells gathered
    in runs (:func:`window_correlation`); the same numbers either way (:meth:`crop_side` says
    which a level's crop side holds)."""

    def __init__(
        self,
        c_feat: int,
        dim: int,
        radius: int,
        hidden_in: int,
        widths: tuple[int, ...],
        ctx: nn.Module,
    ):
        super().__init__()
        self.proj = nn.Conv2d(c_feat + 2, dim, 1)
        self.squeeze = nn.Conv2d(hidden_in, widths[-1], 1)
        self.radius = radius
        c = (2 * radius + 1) ** 2 + dim + 2 + 1 + widths[-1]
        layers = []
        for width in widths:
            layers.append(conv_block(c, width))
            c = width
        self.decoder = nn.Sequential(*layers)
        self.context = ctx
        self.head = nn.Conv2d(c, 3, 3, padding=1)
        # the decoder's input: [window correlation, template features, xy, mask, hidden]
        k = (2 * radius + 1) ** 2
        self._channels = _split(k + dim + 3 + widths[-1], [*range(k, k + dim), k + dim + 2])

    def template_side(self, ft: torch.Tensor, mask: torch.Tensor) -> tuple:
        """(unit projected template features, the first decoder convolution over them and the
        mask's share of each cell, bias included) for features ``ft`` and a full-size mask."""
        t = project(self.proj, ft)
        m = F.adaptive_avg_pool2d(mask, _size(ft))
        return t, conv_part(self.decoder[0][0], torch.cat([t, m], 1), self._channels[0], True)

    def crop_side(self, f: torch.Tensor) -> torch.Tensor:
        """The crop's side of this level from its encoder features ``f``: the unit projected
        features where the level looks its windows up in the all-pairs correlation, else their
        runs (:func:`window_rows`)."""
        c = project(self.proj, f)
        return c if lookup(*_size(c)) else window_rows(c, self.radius)

    def forward(self, t, pre, c, xy, hidden, stride):
        """One level: template side ``t``, ``pre`` (:meth:`template_side`), the crop's side
        ``c`` (:meth:`crop_side`, batch 1 or B), the coordinates ``xy`` upsampled from the level
        below and its decoder's ``hidden`` state -> (xy, confidence logit, hidden)."""
        h, w = t.shape[-2:]
        r = self.radius
        correlation = lookup_correlation if lookup(h, w) else window_correlation
        corr = correlation(t, c, xy, r, SIZE)
        hidden = self.squeeze(
            F.interpolate(hidden, size=(h, w), mode="bilinear", align_corners=False)
        )
        first, act = self.decoder[0]
        x = torch.cat([corr, xy / SIZE * 2 - 1, hidden], 1)
        x = self.decoder[1:](act(conv_part(first, x, self._channels[1], False) + pre))
        z = self.context(x)
        out = self.head(z)
        return xy + out[:, :2] * stride, out[:, 2:3], z


class FlowMatchNetModule(nn.Module):
    """The network (see the module docstring); :class:`flowverify.FlowMatchNet` wraps it for use."""

    def __init__(self, config: FlowMatchConfig = FlowMatchConfig()):
        super().__init__()
        self.config = config
        self.encoder = LiteEncoder() if config.encoder == "efficientnet_lite0" else ConvEncoder()
        c4, c8, c16 = self.encoder.channels
        d = config.dim16
        self.proj16 = nn.Conv2d(c16 + 2, d, 1)
        self.temperature = nn.Parameter(torch.tensor(10.0))
        n16 = (SIZE // 16) ** 2
        self.corr_proj = nn.Conv2d(n16, 96, 1)
        self.dec16 = nn.Sequential(
            conv_block(96 + d + 2 + 2 + 1, 96),
            conv_block(96, 64),
            context(config.context, 64, (2, 4, 8)),
        )
        self.head16 = nn.Conv2d(64, 3, 3, padding=1)
        # the coarse decoder's input: [correlation (96), template features (d), soft-argmax (2),
        # cell coordinates (2), mask (1)]
        self._channels16 = _split(
            96 + d + 5, [*range(96, 96 + d), 96 + d + 2, 96 + d + 3, 96 + d + 4]
        )
        w8, w4, ctx = REFINE_DECODERS[config.refine]
        ctx8 = context(config.context and ctx, w8[-1], (2, 4, 8))
        ctx4 = context(config.context and ctx, w4[-1], (2, 4, 8))
        self.ref8 = Refine(c8, config.dim8, config.radius8, hidden_in=64, widths=w8, ctx=ctx8)
        self.ref4 = Refine(c4, config.dim4, config.radius4, hidden_in=w8[-1], widths=w4, ctx=ctx4)

    def for_inference(self) -> FlowMatchNetModule:
        """In eval mode with the encoder's batch norms folded into its convolutions (the same
        flow up to float rounding, the encoder a quarter faster on a CPU); no longer trainable.
        Returns ``self``."""
        if isinstance(self.encoder, LiteEncoder):
            self.encoder.net.fold_batchnorm()
        return self.eval()

    def encode(self, rgb: torch.Tensor) -> list[torch.Tensor]:
        """Encoder features ``[s4, s8, s16]`` of normalised images (cache these for templates)."""
        return self.encoder(rgb)

    def template_side(self, ft: list[torch.Tensor], mask: torch.Tensor) -> TemplateSide:
        """What the decoders take from templates alone (encoder features ``ft``, masks
        ``[B x 1 x 256 x 256]``); cache it with a template."""
        t4, t8, t16 = ft
        t = project(self.proj16, t16)
        m16 = F.adaptive_avg_pool2d(mask, _size(t16))
        x = torch.cat([t, coord_channels(m16)[:, 1:], m16], 1)
        pre16 = conv_part(self.dec16[0][0], x, self._channels16[0], True)
        scaled = (t.flatten(2) * self.temperature).transpose(1, 2)  # [B x HW x D]
        return TemplateSide(
            scaled,
            pre16,
            m16,
            *self.ref8.template_side(t8, mask),
            *self.ref4.template_side(t4, mask),
        )

    def crop_side(self, fc: list[torch.Tensor]) -> CropSide:
        """What the decoders take from crops alone (encoder features ``fc``)."""
        c = project(self.proj16, fc[2]).flatten(2)  # [B x D x HW]
        cp = torch.matmul(c, self.corr_proj.weight[:, :, 0, 0].t())  # [B x D x 96]
        return CropSide(c, cp, self.ref8.crop_side(fc[1]), self.ref4.crop_side(fc[0]))

    def coarse(self, ts: TemplateSide, cs: CropSide):
        """Stride-16 level: all-pairs correlation and its decoder -> (xy16, conf16, hidden)."""
        b, _, h, w = ts.pre16.shape
        corr = torch.matmul(ts.t16, cs.c16)  # [B x HWt x HWc], the temperature in t16
        prob = corr.softmax(dim=-1)
        centres = coord_grid(1, h, w, SIZE / h, corr.device).flatten(2)[0].t()  # [HWc x 2]
        soft = (prob @ centres).transpose(1, 2).reshape(b, 2, h, w)  # expected crop position
        # the 1x1 projection of the correlation's crop-cell channels, through the crop side:
        # P(t^T c) = t^T (c P^T)
        projected = torch.matmul(ts.t16, cs.cp16).transpose(1, 2).reshape(b, -1, h, w)
        projected = projected + self.corr_proj.bias.view(1, -1, 1, 1)
        first, act = self.dec16[0]
        x = torch.cat([projected, soft / SIZE * 2 - 1], 1)
        z = self.dec16[1:](act(conv_part(first, x, self._channels16[1], False) + ts.pre16))
        out = self.head16(z)
        return soft + out[:, :2] * 16, out[:, 2:3], z

    def refine(self, ts: TemplateSide, cs: CropSide, xy16, z) -> list:
        """Strides 8 and 4 from the coarse estimate -> [(8, xy8, conf8), (4, xy4, conf4)]."""
        xy8 = F.interpolate(xy16, scale_factor=2, mode="bilinear", align_corners=False)
        xy8, conf8, z8 = self.ref8(ts.t8, ts.pre8, cs.c8, xy8, z, 8)
        xy4 = F.interpolate(xy8, scale_factor=2, mode="bilinear", align_corners=False)
        xy4, conf4, _ = self.ref4(ts.t4, ts.pre4, cs.c4, xy4, z8, 4)
        return [(8, xy8, conf8), (4, xy4, conf4)]

    def forward_features(
        self,
        ft: list[torch.Tensor],
        fc: list[torch.Tensor],
        mask: torch.Tensor,
        full_resolution: bool = True,
    ) -> dict:
        """Flow from cached features; ``mask`` ``[B x 1 x 256 x 256]`` in {0, 1}.

        Returns ``{"levels": [(stride, flow, conf) for strides 16, 8, 4]}`` and, with
        ``full_resolution``, ``"flow" [B x 2 x 256 x 256]`` and ``"conf" [B x 1 x 256 x 256]``
        logits (bilinear from stride 4; inference samples the stride-4 maps at its points).
        """
        ts, cs = self.template_side(ft, mask), self.crop_side(fc)
        xy16, conf16, z = self.coarse(ts, cs)
        levels = [(16, xy16, conf16), *self.refine(ts, cs, xy16, z)]
        if not full_resolution:
            return {"levels": levels}
        _, xy4, conf4 = levels[-1]
        flow = F.interpolate(xy4, size=(SIZE, SIZE), mode="bilinear", align_corners=False)
        conf = F.interpolate(conf4, size=(SIZE, SIZE), mode="bilinear", align_corners=False)
        return {"flow": flow, "conf": conf, "levels": levels}

    def forward(self, template: torch.Tensor, mask: torch.Tensor, crop: torch.Tensor) -> dict:
        return self.forward_features(self.encode(template), self.encode(crop), mask)
