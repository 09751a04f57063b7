"""FSame: a verification head trained with wrong objects (beyond the paper's tests).

FlowMatchNet was trained on right pairs only, so its confidence says how sure the flow is, not
whether the template's object is in the crop at all (on the benchmark's val probes its mean
confidence does not separate a look-alike from the right object). This head does: a per-point
MLP on :attr:`flowverify.match.matches.HeadPoints.features` (the products of template and crop
encoder features at the point and its flow target, three strides, and the confidence) predicts
"this point landed on the same surface of the same object"; the viewpoint's score is the mean
probability over the points, in [0, 1]. Beside the network's features each point carries the
colours (CIE Lab) of the template at p and of the crop at flow(p), and their difference: the
encoder's features are built to match across colour changes, and a look-alike often differs
in colour only.

It is trained (:mod:`flowverify.verify.head_training`) on probes of the benchmark's *train*
splits labelled right (the true object's box) or wrong (a look-alike's template, another
object's, a background box, a shifted or partial box), with a multiple-instance objective: a
detection's score is its best viewpoint's, as in the pass rule. The weights belong to the
FlowMatchNet weights they were trained with (stored with them and checked on load).
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from flowverify.errors import InputError
from flowverify.formats.atomic import torch_save_atomic
from flowverify.io import load_checkpoint
from flowverify.match.layout import HEAD_DIM

HEADS = {"flowmatchnet-s2c": "head_s2c.pt"}  # FlowMatchNet weights -> their head


class VerificationHead(nn.Module):
    def __init__(self, dim: int = HEAD_DIM, hidden: int = 32):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.dim, self.hidden = dim, hidden

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[..., n, dim]`` point features -> ``[...]`` viewpoint score (mean probability)."""
        return torch.sigmoid(self.net(x)[..., 0]).mean(-1)

    def point_probabilities(self, inputs: np.ndarray) -> np.ndarray:
        """``[n x dim]`` head inputs -> ``[n]`` probability that each point is on the object."""
        with torch.inference_mode():
            return torch.sigmoid(self.net(torch.from_numpy(inputs))[..., 0]).numpy()

    def save(self, path: str | Path, flow_weights: str, meta: dict) -> None:
        torch_save_atomic(
            {
                "model": self.state_dict(),
                "dim": self.dim,
                "hidden": self.hidden,
                "flow_weights": flow_weights,
                "meta": json.loads(json.dumps(meta, default=float)),  # plain types only
            },
            path,
        )

    @classmethod
    def load(cls, path: str | Path) -> tuple[VerificationHead, dict]:
        state = load_checkpoint(path)
        head = cls(state["dim"], state["hidden"])
        head.load_state_dict(state["model"])
        return head.eval(), state


def _lab(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """CIE Lab (scaled to about [-1, 1]) of ``image`` bilinearly sampled at ``xy``."""
    maps = (np.asarray(xy, np.float32) - 0.5).reshape(1, -1, 2)
    rgb = cv2.remap(
        image, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    lab = cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB)[0]
    return lab / np.array([100.0, 50.0, 50.0], np.float32)


def template_colours(
    template: np.ndarray, template_xy: np.ndarray, sample: np.ndarray
) -> np.ndarray:
    """The template side of :func:`head_inputs` (computed once per template)."""
    return _lab(template, template_xy[sample])


def head_inputs(template_labs: list, crop: np.ndarray, matches: list) -> list[np.ndarray]:
    """``[n x HEAD_DIM]`` float32 per viewpoint: the point features of each of ``matches``
    (``Matches.head``) and the points' colours in its template (``template_labs``, each
    :func:`template_colours`) and in the crop (every viewpoint's points in one lookup)."""
    if not matches:
        return []
    xy = np.concatenate([m.crop_xy[m.head.sample] for m in matches])
    crop_lab = np.split(_lab(crop, xy), np.cumsum([len(m.head.sample) for m in matches])[:-1])
    return [
        np.concatenate([m.head.features, a, b, a - b], axis=1).astype(np.float32)
        for a, b, m in zip(template_labs, crop_lab, matches, strict=True)
    ]


def head_for(flow_weights: str) -> VerificationHead | None:
    """The shipped head trained with these FlowMatchNet weights (None when there is none)."""
    name = HEADS.get(str(flow_weights))
    if name is None:
        return None
    path = resources.files("flowverify.match") / "weights" / name
    if not Path(str(path)).exists():
        return None
    head, state = VerificationHead.load(str(path))
    if state["flow_weights"] != flow_weights:
        raise InputError(
            f"head {name} was trained with {state['flow_weights']}, not {flow_weights}"
        )
    return head
