"""FlowMatchNet's inference stages, the same interface on every runtime.

:class:`TorchStages` runs the module eagerly; :class:`GraphStages` runs its exported graphs
(:mod:`flowverify.match.onnx_export`) on ONNX Runtime or OpenVINO. Both take and give tensors:

* ``template(image, mask)``: normalised templates ``[B x 3 x 256 x 256]`` and masks ``[B x 1 x
  256 x 256]`` -> (encoder features ``[s4, s8, s16]``, :class:`TemplateSide`);
* ``crop(image)`` -> (encoder features, :class:`CropSide`);
* ``coarse(ts, cs)`` -> ``(xy16, conf16, hidden)``; ``refine(ts, cs, xy16, hidden)`` ->
  ``[(8, xy8, conf8), (4, xy4, conf4)]`` (:class:`FlowMatchNetModule`'s methods of those names).
"""

from __future__ import annotations

import numpy as np
import torch

from flowverify.match.flowmatchnet import CropSide, FlowMatchNetModule, TemplateSide
from flowverify.match.onnx_export import read_manifest
from flowverify.match.runtime import Graph


class TorchStages:
    def __init__(self, module: FlowMatchNetModule):
        self.module = module

    def template(self, image: torch.Tensor, mask: torch.Tensor) -> tuple[list, TemplateSide]:
        feats = self.module.encode(image)
        return feats, self.module.template_side(feats, mask)

    def crop(self, image: torch.Tensor) -> tuple[list, CropSide]:
        feats = self.module.encode(image)
        return feats, self.module.crop_side(feats)

    def coarse(self, ts: TemplateSide, cs: CropSide):
        return self.module.coarse(ts, cs)

    def refine(self, ts: TemplateSide, cs: CropSide, xy16, hidden) -> list:
        return self.module.refine(ts, cs, xy16, hidden)


class GraphStages:
    """The stages as exported graphs in ``folder`` (with its ``manifest.json``) on ``runtime``."""

    def __init__(self, folder, runtime: str):
        self.folder = folder
        manifest = read_manifest(folder)
        self.graphs = {
            name: Graph(f"{folder}/{g['file']}", runtime) for name, g in manifest["graphs"].items()
        }

    def template(self, image: torch.Tensor, mask: torch.Tensor) -> tuple[list, TemplateSide]:
        out = self.graphs["template"](image, mask)
        return out[:3], TemplateSide(*out[3:])

    def crop(self, image: torch.Tensor) -> tuple[list, CropSide]:
        out = self.graphs["crop"](image)
        return out[:3], CropSide(*out[3:])

    def coarse(self, ts: TemplateSide, cs: CropSide):
        return tuple(self.graphs["coarse"](ts.t16, ts.pre16, cs.c16, cs.cp16))

    def refine(self, ts: TemplateSide, cs: CropSide, xy16, hidden) -> list:
        xy8, conf8, xy4, conf4 = self.graphs["refine"](
            ts.t8, ts.pre8, ts.t4, ts.pre4, cs.c8, cs.c4, xy16, hidden
        )
        return [(8, xy8, conf8), (4, xy4, conf4)]


class GraphHead:
    """The verification head's exported graph with :class:`VerificationHead`'s
    ``point_probabilities``."""

    def __init__(self, graph: Graph):
        self.graph = graph

    def point_probabilities(self, inputs: np.ndarray) -> np.ndarray:
        """``[n x dim]`` head inputs -> ``[n]`` probability that each point is on the object."""
        return torch.sigmoid(self.graph(torch.from_numpy(inputs))[0]).numpy()
