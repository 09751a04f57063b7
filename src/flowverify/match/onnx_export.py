"""FlowMatchNet and the detector as ONNX graphs, split where the code is split.

FlowMatchNet (:mod:`flowverify.match.flowmatchnet`) becomes four graphs and its verification
head a fifth; every batch dimension ``B`` is dynamic, every other one fixed at ``SIZE``:

========== ==================================================== =====================================
graph      inputs                                               outputs
========== ==================================================== =====================================
template   ``template [B x 3 x 256 x 256]`` normalised           ``f4, f8, f16`` encoder features and
           (:func:`~flowverify.match.backbone.normalise`),      the :class:`TemplateSide` fields
           ``mask [B x 1 x 256 x 256]`` in {0, 1}               ``t16, pre16, m16, t8, pre8, t4, pre4``
crop       ``crop [B x 3 x 256 x 256]`` normalised              ``f4, f8, f16`` and the
                                                                :class:`CropSide` fields
                                                                ``c16, cp16, c8, c4``
coarse     ``t16, pre16`` (B templates), ``c16, cp16`` (batch   ``xy16, conf16, z``
           1 or B)                                              (:meth:`FlowMatchNetModule.coarse`)
refine     ``t8, pre8, t4, pre4`` (B), ``c8, c4`` (1 or B),     ``xy8, conf8, xy4, conf4``
           ``xy16, z`` (B)                                      (:meth:`FlowMatchNetModule.refine`)
head       ``x [N x 186]`` head inputs                          ``logit [N]`` (the verification
                                                                head's per-point logit)
========== ==================================================== =====================================

The detector becomes one graph, ``encoder``: ``image [B x 3 x H x W]`` normalised (H, W
dynamic) -> ``f8 [B x 40 x H/8 x W/8]`` (the refiner's input) and ``f16 [B x 112 x H/16 x W/16]`` (:class:`flowverify.detect.features.Encoder`; the
heads stay in PyTorch).

:func:`export` writes the graphs and ``manifest.json``: the model, the weights' name and the
sha256 of every file they came from, the opset, each graph's file, inputs (shape, ``B``/``H``/
``W`` dynamic), outputs and sha256. ``key`` in the manifest hashes the weights and the source of
the modules that define the graphs, so a cache of exported graphs keyed by it is never stale.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from importlib import resources
from pathlib import Path

import torch
from torch import nn

from flowverify.formats.atomic import write_json_atomic
from flowverify.formats.outputs import staged_dir
from flowverify.match.backbone import pretrained_path
from flowverify.match.flowmatchnet import SIZE, TAP_S8, CropSide, TemplateSide
from flowverify.match.head import HEADS, head_for

OPSET = 17
MANIFEST = "manifest.json"
EXPORT_REVISION = 1  # bumped when what is exported changes without its modules' source changing
# the modules whose code the graphs are traced from (their text is part of the cache key)
SOURCES = {
    "flowmatchnet": ("flowmatchnet.py", "windows.py", "backbone.py", "head.py", "onnx_export.py"),
    "detector": ("backbone.py", "flowmatchnet.py", "windows.py", "onnx_export.py"),
}
TEMPLATE_FIELDS = ("t16", "pre16", "m16", "t8", "pre8", "t4", "pre4")
CROP_FIELDS = ("c16", "cp16", "c8", "c4")


def sha256_file(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def cache_key(model: str, weight_hashes: dict[str, str]) -> str:
    """sha256 over the weights' hashes, the defining modules' source, the opset and the torch
    version the graphs are traced with."""
    digest = hashlib.sha256(f"{model} {OPSET} {EXPORT_REVISION} {torch.__version__}".encode())
    for name in sorted(weight_hashes):
        digest.update(f"{name}={weight_hashes[name]}".encode())
    package = resources.files("flowverify.match")
    for source in SOURCES[model]:
        digest.update((package / source).read_bytes())
    return digest.hexdigest()


class _Template(nn.Module):
    def __init__(self, module):
        super().__init__()
        self.m = module

    def forward(self, template, mask):
        feats = self.m.encode(template)
        side = self.m.template_side(feats, mask)
        return (*feats, *(getattr(side, f) for f in TEMPLATE_FIELDS))


class _Crop(nn.Module):
    def __init__(self, module):
        super().__init__()
        self.m = module

    def forward(self, crop):
        feats = self.m.encode(crop)
        side = self.m.crop_side(feats)
        return (*feats, *(getattr(side, f) for f in CROP_FIELDS))


def _side(t16=None, pre16=None, m16=None, t8=None, pre8=None, t4=None, pre4=None):
    return TemplateSide(t16, pre16, m16, t8, pre8, t4, pre4)


class _Coarse(nn.Module):
    def __init__(self, module):
        super().__init__()
        self.m = module

    def forward(self, t16, pre16, c16, cp16):
        return self.m.coarse(_side(t16=t16, pre16=pre16), CropSide(c16, cp16, None, None))


class _Refine(nn.Module):
    def __init__(self, module):
        super().__init__()
        self.m = module

    def forward(self, t8, pre8, t4, pre4, c8, c4, xy16, z):
        ts = _side(t8=t8, pre8=pre8, t4=t4, pre4=pre4)
        (_, xy8, conf8), (_, xy4, conf4) = self.m.refine(ts, CropSide(None, None, c8, c4), xy16, z)
        return xy8, conf8, xy4, conf4


class _Head(nn.Module):
    def __init__(self, head):
        super().__init__()
        self.net = head.net

    def forward(self, x):
        return self.net(x)[..., 0]


def _flowmatch_examples(module) -> dict:
    """(wrapper, example inputs with their names and dynamic axes, output names) per graph."""
    b = 2  # an example batch other than 1, so that no batch size is baked in
    image = torch.randn(b, 3, SIZE, SIZE)
    mask = (torch.rand(b, 1, SIZE, SIZE) > 0.5).float()
    with torch.no_grad():
        t_out = _Template(module)(image, mask)
        c_out = _Crop(module)(image[:1])
        ts = dict(zip(TEMPLATE_FIELDS, t_out[3:], strict=True))
        cs = dict(zip(CROP_FIELDS, c_out[3:], strict=True))
        xy16, _, z = _Coarse(module)(ts["t16"], ts["pre16"], cs["c16"], cs["cp16"])
    feats = ("f4", "f8", "f16")
    return {
        "template": (
            _Template(module),
            {"template": image, "mask": mask},
            [*feats, *TEMPLATE_FIELDS],
        ),
        "crop": (_Crop(module), {"crop": image[:1]}, [*feats, *CROP_FIELDS]),
        "coarse": (
            _Coarse(module),
            {"t16": ts["t16"], "pre16": ts["pre16"], "c16": cs["c16"], "cp16": cs["cp16"]},
            ["xy16", "conf16", "z"],
        ),
        "refine": (
            _Refine(module),
            {
                **{k: ts[k] for k in ("t8", "pre8", "t4", "pre4")},
                **{k: cs[k] for k in ("c8", "c4")},
                "xy16": xy16,
                "z": z,
            },
            ["xy8", "conf8", "xy4", "conf4"],
        ),
    }


def _write_graph(out: Path, name: str, wrapper, inputs: dict, outputs: list, dynamic: dict) -> dict:
    path = out / f"{name}.onnx"
    with torch.no_grad():
        torch.onnx.export(
            wrapper.eval(),
            tuple(inputs.values()),
            str(path),
            input_names=list(inputs),
            output_names=outputs,
            dynamic_axes={**dynamic, **{o: {0: "B"} for o in outputs}},
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )
    shapes = {
        k: [dynamic.get(k, {}).get(i, d) for i, d in enumerate(v.shape)] for k, v in inputs.items()
    }
    return {"file": path.name, "inputs": shapes, "outputs": outputs, "sha256": sha256_file(path)}


def _flowmatch_graphs(net, out: Path) -> dict:
    graphs = {}
    for name, (wrapper, inputs, outputs) in _flowmatch_examples(net.module).items():
        # crop sides (c16, cp16, c8, c4) may be batch 1 against B templates: every input's
        # first dimension is its own dynamic axis
        dynamic = {k: {0: "B"} for k in inputs}
        graphs[name] = _write_graph(out, name, wrapper, inputs, outputs, dynamic)
    head = head_for(net.weights)
    if head is not None:
        x = torch.randn(5, head.dim)
        graphs["head"] = _write_graph(
            out, "head", _Head(head), {"x": x}, ["logit"], {"x": {0: "N"}}
        )
    return graphs


class _DetectorEncoder(nn.Module):
    def __init__(self, encoder):
        super().__init__()
        self.net = encoder.net

    def forward(self, image):
        return tuple(self.net.features(image, taps=(TAP_S8,)))


def _detector_graphs(encoder, out: Path) -> dict:
    image = torch.randn(1, 3, 320, 480)
    dynamic = {"image": {0: "B", 2: "H", 3: "W"}}
    path = out / "encoder.onnx"
    with torch.no_grad():
        torch.onnx.export(
            _DetectorEncoder(encoder).eval(),
            (image,),
            str(path),
            input_names=["image"],
            output_names=["f8", "f16"],
            dynamic_axes={
                **dynamic,
                "f8": {0: "B", 2: "h8", 3: "w8"},
                "f16": {0: "B", 2: "h", 3: "w"},
            },
            opset_version=OPSET,
            dynamo=False,
        )
    return {
        "encoder": {
            "file": path.name,
            "inputs": {"image": ["B", 3, "H", "W"]},
            "outputs": ["f8", "f16"],
            "sha256": sha256_file(path),
        }
    }


def weight_files(model: str, weights_name: str, weights_path: str | None) -> dict[str, str]:
    """``{file name: sha256}`` of every PyTorch weights file the model's graphs come from (the
    detector's encoder is the ImageNet EfficientNet-Lite0 checkpoint, and its fine-tuned blocks
    where the detector weights carry them)."""
    files = [pretrained_path()]
    if model == "flowmatchnet":
        files.append(weights_path)
        if weights_name in HEADS:
            files.append(str(resources.files("flowverify.match") / "weights" / HEADS[weights_name]))
    hashes = {Path(f).name: sha256_file(f) for f in files}
    if model == "detector" and "-tuned-" in weights_name:
        hashes["tuned blocks"] = weights_name  # their digest is in the name (detect.api)
    return hashes


def export(target, model: str, out: str | os.PathLike, weights_name: str, weights_path) -> dict:
    """Write ``target``'s graphs (a :class:`flowverify.match.api.FlowMatchNet` for ``model``
    "flowmatchnet", a :class:`flowverify.detect.features.Encoder` for "detector") and their
    manifest into the folder ``out``, replaced whole (:func:`staged_dir`); returns the
    manifest."""
    hashes = weight_files(model, weights_name, weights_path)
    with staged_dir(out) as tmp:
        with warnings.catch_warnings():  # the tracer's notes on shapes fixed in the graphs
            warnings.simplefilter("ignore")
            graphs = (_flowmatch_graphs if model == "flowmatchnet" else _detector_graphs)(
                target, tmp
            )
        manifest = {
            "model": model,
            "weights": weights_name,
            "weights_sha256": hashes,
            "opset": OPSET,
            "torch": torch.__version__,
            "key": cache_key(model, hashes),
            "graphs": graphs,
        }
        write_json_atomic(tmp / MANIFEST, manifest, indent=1)
    return manifest


def read_manifest(folder: str | os.PathLike) -> dict:
    path = Path(folder) / MANIFEST
    with open(path) as f:
        return json.load(f)
