"""The pair sources of FlowMatchNet's training and evaluation, from the shared data folder.

Stage 1: real photos (``coco128``, ``bsds500``) under random homographies; stage 2: the
synthetic benchmark's objects under 3-D viewpoint change, optionally mixed with stage-1 pairs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from flowverify.errors import InputError
from flowverify.match.flow_eval import AZIMUTH_BINS, AZIMUTH_TARGET, BINS
from flowverify.match.training.mix import MixedPairs
from flowverify.match.training.stage1_data import Stage1Pairs
from flowverify.scenes.synthetic import SyntheticPairs


def stage1_pairs(data: str | os.PathLike, split: str, seed: int):
    data = Path(data)
    return Stage1Pairs(str(data / "coco128"), str(data / "bsds500"), split, seed)


def training_pairs(
    stage: int, data: str | os.PathLike, seed: int, max_azimuth: float, mix_stage1: float
) -> tuple:
    """``(train, val)`` pair sources of a training stage."""
    if stage == 1:
        return stage1_pairs(data, "train", seed), stage1_pairs(data, "val", seed)

    train = SyntheticPairs(Path(data), "train", seed, max_azimuth=max_azimuth)
    val = SyntheticPairs(Path(data), "val", seed)
    if mix_stage1 > 0:
        train = MixedPairs(train, stage1_pairs(data, "train", seed), mix_stage1, seed)
    return train, val


@dataclass(frozen=True)
class EvalPairs:
    """Pairs with exact flow for ``flow-eval``, and how to bin and title them."""

    pairs: object
    key: str  # the sample field the bins apply to
    bins: tuple
    extra: tuple  # ranges reported besides the bins (may span several)
    what: str
    title: str


def eval_pairs(source: str, split: str, data: str | os.PathLike, seed: int) -> EvalPairs:
    """The synthetic benchmark's ``split`` objects, or the stage-1 validation pairs."""
    if source == "synthetic":
        return EvalPairs(
            SyntheticPairs(Path(data), split, seed=seed),
            "azimuth_diff",
            AZIMUTH_BINS,
            (AZIMUTH_TARGET,),
            "azimuth difference",
            f"built-in benchmark, synthetic family, {split} objects (3-D viewpoint change)",
        )
    if split != "test":
        raise InputError(
            "--split applies to --source synthetic; stage-1 pairs are always its val pairs"
        )
    return EvalPairs(
        stage1_pairs(data, "val", seed),
        "rotation_deg",
        BINS,
        (),
        "in-plane rotation",
        "stage-1 validation pairs (real photos, random homographies)",
    )
