"""The public face of FlowMatchNet: load shipped weights, match templates to crops.

``net = FlowMatchNet.from_pretrained()`` loads the weights shipped in the package (no network);
``net.match(template_rgb, template_mask, crop_rgb)`` gives a :class:`Matches`. For one crop and V
templates, ``net.prepare_template`` once per template (features cached) and then
``net.match_prepared(templates, crop_rgb)``: one encoder pass per crop.
``FlowMatchNet.from_pretrained(runtime="onnx")`` (or ``"openvino"``) runs the network's stages as
exported graphs on ONNX Runtime or OpenVINO, the same numbers to float rounding
(:mod:`flowverify.match.runtime`).

Images are ``[H x W x 3] uint8`` RGB (grayscale ``[H x W]`` is repeated to three channels; RGBA
drops its alpha, which becomes the mask when none is given). Coordinates are pixels of the
original images with pixel centres at +0.5.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from flowverify.errors import InputError
from flowverify.io import as_rgb, load_checkpoint, resolve_weights
from flowverify.match.backbone import normalise
from flowverify.match.flowmatchnet import (
    COARSE_FIELDS,
    REFINE_FIELDS,
    SIZE,
    CropSide,
    FlowMatchConfig,
    FlowMatchNetModule,
    TemplateSide,
)
from flowverify.match.head import head_for, head_inputs, template_colours
from flowverify.match.layout import HEAD_POINTS
from flowverify.match.matches import HeadPoints, Matches, rivals_refine_fewer
from flowverify.match.onnx_export import export
from flowverify.match.runtime import cached_export, resolve
from flowverify.match.stages import GraphHead, GraphStages, TorchStages
from flowverify.memory import tune_allocator

# The weights this package ships, by name (files beside this module, in weights/).
WEIGHTS = {
    "flowmatchnet-s1": "flowmatchnet_s1.pt",
    "flowmatchnet-s2": "flowmatchnet_s2.pt",
    "flowmatchnet-s2c": "flowmatchnet_s2c.pt",
}
DEFAULT_WEIGHTS = "flowmatchnet-s2c"
MIN_CROP = 8


@dataclass
class PreparedTemplate:
    """What a template's matches need of it, computed once: the decoders' template side, its
    stride-16 encoder features, its masked pixels in network coordinates."""

    side: TemplateSide  # batch 1 (FlowMatchNetModule.template_side)
    features16: torch.Tensor  # [1 x C x 16 x 16] (FRival's rival choice reads them)
    template_xy: np.ndarray  # [N x 2] original pixel centres
    grid: torch.Tensor  # [1 x 1 x N x 2] the same points in grid_sample's normalised frame
    sample: np.ndarray  # [n] indices of the points that carry feature products (HEAD_POINTS)
    head_grid: torch.Tensor  # [1 x 1 x n x 2] those points' part of ``grid``
    sample_features: list[torch.Tensor]  # the template side of those products, per level


def _square_transform(h: int, w: int) -> tuple[float, float, float]:
    """Scale and offsets that centre an h x w image in a SIZE x SIZE square (pad, then resize)."""
    side = max(h, w)
    s = SIZE / side
    return s, (side - w) / 2 * s, (side - h) / 2 * s


def _to_network(
    img: np.ndarray, s: float, ox: float, oy: float, interp: int, border=0
) -> np.ndarray:
    a = np.array([[s, 0, ox + 0.5 * s - 0.5], [0, s, oy + 0.5 * s - 0.5]])  # +0.5-centre convention
    return cv2.warpAffine(
        img, a, (SIZE, SIZE), flags=interp, borderMode=cv2.BORDER_CONSTANT, borderValue=border
    )


def _template_point_features(features: list, tg: torch.Tensor) -> list:
    """The template side of ``HeadPoints.features``: its encoder features at the sampled
    points (``tg``, their grid), unit length per level (``[C x n]`` each; computed once, at
    enrolment)."""
    return [
        F.normalize(
            F.grid_sample(t, tg, align_corners=False, padding_mode="border")[0, :, 0], dim=0
        )
        for t in features
    ]


def _point_features(templates: list, fc: list, xy: list, heads: list) -> list[np.ndarray]:
    """``HeadPoints.features`` of V templates (see :meth:`FlowMatchNet.match_prepared`):
    ``xy`` each template's predicted network-frame crop positions ``[N x 2]``, ``heads`` the
    rows of those that are the template's sampled points; the crop's features are sampled at
    every template's sampled points in one call per level, made unit length per point in one
    call, and multiplied by the templates' side (concatenated) in one."""
    cg = torch.cat([x[torch.from_numpy(i)] for i, x in zip(heads, xy, strict=True)])
    cg = (cg / SIZE * 2 - 1).view(1, 1, -1, 2)
    sizes = [len(t.sample) for t in templates]
    parts = []
    for level, c in enumerate(fc):
        b = F.grid_sample(c, cg, align_corners=False, padding_mode="zeros")[0, :, 0]
        side = torch.cat([t.sample_features[level] for t in templates], dim=1)
        # unit length per point (F.normalize over dim 0 of this strided view is twice as slow)
        unit = b / (b * b).sum(0, keepdim=True).sqrt().clamp_min(1e-12)
        parts.append((side * unit).t())
    every = torch.cat(parts, dim=1).numpy().astype(np.float32)
    return np.split(every, np.cumsum(sizes)[:-1])


def _sample_levels(maps: dict, grids: list) -> tuple[list, list]:
    """Each viewpoint's flow and confidence at its template points ``grids[i]``, read from its
    map in :meth:`FlowMatchNet._flow_maps` (each level's maps in one call)."""
    v = len(grids)
    xy, conf = [None] * v, [None] * v
    for stride in {m[0] for m in maps.values()}:
        group = [i for i in range(v) if maps[i][0] == stride]
        both = torch.cat([torch.cat([maps[i][1], maps[i][2]], 1) for i in group])
        for i, sampled in zip(group, _sample_maps(both, [grids[i] for i in group]), strict=True):
            xy[i], conf[i] = sampled[:, :2], sampled[:, 2]
    return xy, conf


def _sample_maps(maps: torch.Tensor, grids: list[torch.Tensor]) -> list[torch.Tensor]:
    """``maps [G x C x h x w]`` sampled at each one's points (``grids``, ``[1 x 1 x N_g x 2]``)
    in one call (points padded to the longest); ``[N_g x C]`` each."""
    longest = max(g.shape[2] for g in grids)
    grid = torch.cat([F.pad(g, (0, 0, 0, longest - g.shape[2])) for g in grids])
    out = F.grid_sample(maps, grid, align_corners=False, padding_mode="border")[:, :, 0]
    return [o[:, : g.shape[2]].t() for o, g in zip(out, grids, strict=True)]


def _network_crop(crop_rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """A crop resized to the network's input (and its height and width), refused when it is
    smaller than :data:`MIN_CROP`."""
    rgb, _ = as_rgb(crop_rgb, "crop")
    h, w = rgb.shape[:2]
    if h < MIN_CROP or w < MIN_CROP:
        raise InputError(f"crop is {h} x {w} pixels; at least {MIN_CROP} x {MIN_CROP} is needed")
    interp = cv2.INTER_AREA if max(h, w) > SIZE else cv2.INTER_LINEAR
    return cv2.resize(rgb, (SIZE, SIZE), interpolation=interp), (h, w)


def likeness(ts: TemplateSide, cs: CropSide) -> torch.Tensor:
    """``[V]`` how much each viewpoint looks like the crop, before any decoder: the mean over
    the template's mask of each stride-16 template cell's best correlation with a crop cell
    (the coarse level's all-pairs product, one matrix product for every viewpoint)."""
    best = torch.matmul(ts.t16, cs.c16).amax(dim=-1)  # [V x HWt]
    m = ts.m16.flatten(1)  # [V x HWt]
    return (best * m).sum(1) / m.sum(1).clamp_min(1e-6)


def _build(templates: list, fc: list, maps: dict, head_only: bool, scale) -> list[Matches]:
    """The :class:`Matches` of ``templates`` from their ``maps`` (:meth:`FlowMatchNet._flow_maps`,
    keyed by position) and the crop's encoder features ``fc``; ``scale`` takes network pixels
    to the crop's."""
    # the template points read: all, or those that carry feature products
    grids = [t.head_grid if head_only else t.grid for t in templates]
    heads = [np.arange(len(t.sample)) if head_only else t.sample for t in templates]
    xy, conf = _sample_levels(maps, grids)
    products = _point_features(templates, fc, xy, heads)
    result = []
    for i, t in enumerate(templates):
        crop_xy = (xy[i] * scale).numpy().astype(np.float32)
        prob = torch.sigmoid(conf[i]).numpy().astype(np.float32)
        point_features = np.concatenate([products[i], prob[heads[i], None]], axis=1)
        head = HeadPoints(heads[i], point_features)
        template_xy = t.template_xy[t.sample] if head_only else t.template_xy
        result.append(Matches(template_xy, crop_xy, prob, maps[i][0], head))
    return result


class FlowMatchNet:
    """Dense correspondences from template pixels to a detection crop (paper Appendix B)."""

    def __init__(
        self, module: FlowMatchNetModule, threads: int | None = None, weights: str = "custom"
    ):
        tune_allocator()  # (flowverify.memory: fewer page faults per match)
        self.module = module.eval()
        self.weights = weights  # the shipped name or the file the weights came from
        # where the network's stages run (flowverify.match.stages; from_pretrained's runtime=
        # puts them on exported graphs) and that runtime's name (flowverify.match.runtime)
        self.stages, self.runtime = TorchStages(self.module), "torch"
        # the last crop's network input, its encoder features and crop side: a crop matched again
        # (FRival matches the rivals' templates on the crop just matched) is not encoded again
        self._last_crop: tuple[np.ndarray, tuple] | None = None
        if threads:
            torch.set_num_threads(threads)

    @classmethod
    def from_pretrained(
        cls,
        weights: str | Path = DEFAULT_WEIGHTS,
        threads: int | None = None,
        runtime: str | None = None,
    ) -> FlowMatchNet:
        """Load shipped weights by name (``WEIGHTS``) or a user's file by path (``weights_only``);
        ``runtime``: "torch", "onnx" or "openvino" (None: :func:`flowverify.match.runtime.resolve`),
        the exported graphs built on first use and cached."""
        path = resolve_weights(weights, "flowverify.match", WEIGHTS, "FlowMatchNet")
        state = load_checkpoint(path)
        module = FlowMatchNetModule(FlowMatchConfig(**state["config"]))
        module.load_state_dict(state["model"])
        net = cls(module.for_inference(), threads, str(weights))
        runtime = resolve(runtime)
        if runtime != "torch":

            def build(folder):
                export(net, "flowmatchnet", folder, str(weights), path)

            folder = cached_export("flowmatchnet", build, str(weights), path)
            net.stages, net.runtime = GraphStages(folder, runtime), runtime
        return net

    def prepare_template(
        self, template_rgb: np.ndarray, template_mask: np.ndarray | None = None
    ) -> PreparedTemplate:
        """Encode a template once; the result is reused for every crop."""
        rgb, alpha = as_rgb(template_rgb, "template")
        mask = alpha if template_mask is None else np.asarray(template_mask)
        if mask is None:
            raise InputError("template has no mask: give template_mask or an RGBA image")
        if mask.ndim == 3:
            mask = mask[..., 0]
        if mask.shape != rgb.shape[:2]:
            raise InputError(
                f"template mask is {mask.shape[:2]}, the image {rgb.shape[:2]}: they must match"
            )
        mask = mask > (127 if mask.dtype == np.uint8 and mask.max() > 1 else 0)
        if not mask.any():
            raise InputError("template mask is empty")
        h, w = mask.shape
        s, ox, oy = _square_transform(h, w)
        t = _to_network(
            rgb, s, ox, oy, cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR, border=(255, 255, 255)
        )
        m = _to_network(mask.astype(np.uint8) * 255, s, ox, oy, cv2.INTER_LINEAR) > 127
        ys, xs = np.nonzero(mask)
        template_xy = np.stack([xs + 0.5, ys + 0.5], axis=1).astype(np.float32)
        with torch.inference_mode():
            mask_t = torch.from_numpy(m.astype(np.float32))[None, None]
            image = normalise(torch.from_numpy(t).permute(2, 0, 1)[None])
            feats, side = self.stages.template(image, mask_t)
        sample = np.unique(np.linspace(0, len(template_xy) - 1, HEAD_POINTS).round().astype(int))
        net_xy = torch.from_numpy(template_xy * s + np.array([ox, oy], dtype=np.float32))
        grid = (net_xy / SIZE * 2 - 1).view(1, 1, -1, 2)
        head_grid = grid[:, :, torch.from_numpy(sample)]
        sample_features = _template_point_features(feats, head_grid)
        return PreparedTemplate(
            side, feats[2], template_xy, grid, sample, head_grid, sample_features
        )

    def match_prepared(
        self,
        templates: list[PreparedTemplate],
        crop_rgb: np.ndarray,
        refine_top_k: int | None = None,
        head_only: bool = False,
        coarse: bool = False,
    ) -> list[Matches]:
        """Match one crop against V prepared templates in one batched pass.

        With ``refine_top_k``, every viewpoint gets the coarse (stride-16) level, and only the k
        whose coarse confidence over the mask is highest are refined to stride 4; the others keep
        the coarse flow (``Matches.stride == 16``). A viewpoint far from the object's pose rarely
        passes verification, so this trades little accuracy for most of the time.

        ``head_only``: the matches of the template points that carry feature products only
        (``PreparedTemplate.sample``, what the verification head reads; ``HeadPoints.sample``
        then indexes all of them): the same numbers at those points, without reading the maps
        at every other point.

        ``coarse``: a refined viewpoint's matches carry its coarse level too (``Matches.coarse``,
        the head's points only), what a comparison with coarse matches reads.
        """
        crop, (h, w) = _network_crop(crop_rgb)
        if not templates:
            return []
        scale = torch.tensor([w / SIZE, h / SIZE])
        with torch.inference_mode():
            fc, cs = self._crop_features(crop)
            maps, levels16 = self._flow_maps([t.side for t in templates], cs, refine_top_k)
            result = _build(templates, fc, maps, head_only, scale)
            refined = [i for i in maps if maps[i][0] != 16]
            if coarse and refined:
                chosen = [templates[i] for i in refined]
                found = _build(
                    chosen, fc, {j: levels16[i] for j, i in enumerate(refined)}, True, scale
                )
                for i, m in zip(refined, found, strict=True):
                    result[i] = replace(result[i], coarse=m)
        return result

    def most_like(self, templates: list[PreparedTemplate], crop_rgb: np.ndarray, k: int) -> list:
        """The indices of the ``k`` of ``templates`` most like the crop (:func:`likeness`,
        before any decoder; the crop's encoding is the one its match reuses), in order."""
        crop, _ = _network_crop(crop_rgb)
        with torch.inference_mode():
            _, cs = self._crop_features(crop)
            score = likeness(TemplateSide.cat([t.side for t in templates], ("t16", "m16")), cs)
        return sorted(torch.topk(score, min(max(1, k), len(templates))).indices.tolist())

    def _flow_maps(
        self, sides: list[TemplateSide], cs: CropSide, refine_top_k: int | None
    ) -> tuple[dict, dict]:
        """``({viewpoint: (stride, flow map, confidence map)}, the same of the coarse level)``
        of the viewpoints whose template sides are ``sides``: each one's coarse level, refined
        to stride 4 for all or (``refine_top_k``) the k most confident over the mask (each
        level batches only the fields it reads)."""
        v = len(sides)
        ts = TemplateSide.cat(sides, COARSE_FIELDS)
        xy16, conf16, z = self.stages.coarse(ts, cs)
        chosen = list(range(v))
        if refine_top_k is not None and refine_top_k < v:
            m16 = ts.m16
            score = (torch.sigmoid(conf16) * m16).sum((1, 2, 3)) / m16.sum((1, 2, 3)).clamp_min(
                1e-6
            )
            chosen = sorted(torch.topk(score, max(0, refine_top_k)).indices.tolist())
        levels16 = {i: (16, xy16[i : i + 1], conf16[i : i + 1]) for i in range(v)}
        maps = dict(levels16)
        if chosen:
            idx = torch.tensor(chosen)
            chosen_sides = TemplateSide.cat([sides[i] for i in chosen], REFINE_FIELDS)
            fine = self.stages.refine(chosen_sides, cs, xy16[idx], z[idx])
            _, xy4, conf4 = fine[-1]
            for j, i in enumerate(chosen):
                maps[i] = (4, xy4[j : j + 1], conf4[j : j + 1])
        return maps, levels16

    def _crop_features(self, crop: np.ndarray) -> tuple[list[torch.Tensor], CropSide]:
        """Encoder features of a network-frame crop and the decoders' crop side; the last
        crop's are reused when the same pixels come again (compared, not assumed: the same
        numbers as computing them anew)."""
        last = self._last_crop
        if last is not None and np.array_equal(last[0], crop):
            return last[1]
        features = self.stages.crop(normalise(torch.from_numpy(crop).permute(2, 0, 1)[None]))
        self._last_crop = (crop.copy(), features)
        return self._last_crop[1]

    def match(
        self, template_rgb: np.ndarray, template_mask: np.ndarray | None, crop_rgb: np.ndarray
    ) -> Matches:
        """Correspondences of one template (with its mask) in one crop."""
        return self.match_prepared([self.prepare_template(template_rgb, template_mask)], crop_rgb)[
            0
        ]


@dataclass
class FlowTemplate:
    """What :class:`FlowMatcher` caches of a template viewpoint: the network's preparation and
    the template's colours at the points that feed the verification head."""

    net: PreparedTemplate
    colours: np.ndarray  # [n x 3] (flowverify.match.head.template_colours)

    @property
    def template_xy(self) -> np.ndarray:
        """``[N x 2]`` float32: the template points every match maps (pixel centres)."""
        return self.net.template_xy


class FlowMatcher:
    """FlowMatchNet as a :class:`flowverify.match.matches.Matcher` (``refine_top_k``: see
    :meth:`FlowMatchNet.match_prepared`; ``rival_refine_top_k``: the same for the rivals'
    passes, None: ``refine_top_k``; ``rival_top_k``: a rival's pass matches only its k
    viewpoints most like the crop, None: all). Every :class:`Matches` carries
    :class:`~flowverify.match.matches.HeadPoints` with ``inputs`` and, when the weights have a
    verification head (:mod:`flowverify.match.head`), ``same``: each sampled point's probability
    of lying on the template's object. Where the rivals' passes refine fewer viewpoints than
    the object's, a refined viewpoint's matches carry their coarse level too
    (``Matches.coarse``), so that the two can be compared at the same level."""

    def __init__(
        self,
        net: FlowMatchNet,
        refine_top_k: int | None = None,
        rival_refine_top_k: int | None = None,
        rival_top_k: int | None = None,
    ):
        self.net, self.refine_top_k = net, refine_top_k
        self.rival_refine_top_k = refine_top_k if rival_refine_top_k is None else rival_refine_top_k
        self.rival_top_k = rival_top_k
        self.head = head_for(net.weights)
        if self.head is not None and net.runtime != "torch":
            self.head = GraphHead(net.stages.graphs["head"])

    @property
    def coarse_levels(self) -> bool:
        """Whether matches carry their coarse level: the rivals' passes refine fewer."""
        return rivals_refine_fewer(self.refine_top_k, self.rival_refine_top_k)

    def most_like(self, prepared: list[FlowTemplate], crop: np.ndarray, k: int) -> list[int]:
        """The indices of the ``k`` viewpoints most like the crop, before any decoder
        (:meth:`FlowMatchNet.most_like`)."""
        return self.net.most_like([p.net for p in prepared], crop, k)

    def prepare(self, template: np.ndarray, mask: np.ndarray) -> FlowTemplate:
        p = self.net.prepare_template(template, mask)
        rgb, _ = as_rgb(template, "template")
        return FlowTemplate(p, template_colours(rgb, p.template_xy, p.sample))

    def match(
        self,
        prepared: list[FlowTemplate],
        crop: np.ndarray,
        head_only: bool = False,
        rival: bool = False,
    ) -> list[Matches]:
        """``head_only``: only the points the verification head reads, with ``head_inputs``
        and ``same``, see :meth:`FlowMatchNet.match_prepared`. ``rival``: a rival's pass (its
        own ``rival_refine_top_k``; with ``rival_top_k``, of that many viewpoints only: the
        list is shorter, FRival asks for a rival's best viewpoint)."""
        k = self.rival_refine_top_k if rival else self.refine_top_k
        nets = [p.net for p in prepared]
        top = self.rival_top_k if rival else None
        if top is not None and top < len(prepared):
            keep = self.most_like(prepared, crop, top)
            prepared, nets = [prepared[i] for i in keep], [nets[i] for i in keep]
        matches = self.net.match_prepared(nets, crop, k, head_only, self.coarse_levels)
        rgb, _ = as_rgb(crop, "crop")
        # every viewpoint's points (and their coarse levels') in one colour lookup, one head call
        flat = [(p, m) for p, m in zip(prepared, matches, strict=True)]
        flat += [(p, m.coarse) for p, m in zip(prepared, matches, strict=True) if m.coarse]
        inputs = head_inputs([p.colours for p, _ in flat], rgb, [m for _, m in flat])
        same: list = [None] * len(inputs)
        if self.head is not None and inputs:
            found = self.head.point_probabilities(np.concatenate(inputs))
            same = np.split(found, np.cumsum([len(x) for x in inputs])[:-1])
        done = [
            replace(m, head=replace(m.head, inputs=x, same=s))
            for (_, m), x, s in zip(flat, inputs, same, strict=True)
        ]
        out, rest = done[: len(matches)], iter(done[len(matches) :])
        return [replace(m, coarse=next(rest)) if m.coarse else m for m in out]
