"""What an experiment finds, typed: one :class:`FamilyResult` per benchmark family and the
:class:`ExperimentResult` around them. ``to_json()`` gives ``summary.json``."""

from __future__ import annotations

import platform
from dataclasses import dataclass, fields, is_dataclass

import numpy as np

from flowverify import __version__
from flowverify.evaluate.analysis import Claim, FalsePositives, PassRate
from flowverify.evaluate.search import Accepted


@dataclass(frozen=True)
class MethodRow:
    """A row of Table 1 (test split); ``val_map``: the tuned setting's mAP on val (verifiers)."""

    map: float
    max_precision: float
    val_map: float | None = None
    seconds_per_image: float = 0.0


@dataclass(frozen=True)
class AblationRow:
    method: str
    map: float
    max_precision: float


@dataclass(frozen=True)
class ViewpointRow:
    """FlowVerify with fewer template viewpoints (paper Table 2)."""

    viewpoints: int
    map: float
    max_precision: float
    verify_seconds_per_detection: float
    seconds_per_image: float


@dataclass(frozen=True)
class Panel:
    """A sheet of qualitative examples: how many detections qualify, and the figure (or None)."""

    count: int
    figure: str | None


@dataclass(frozen=True)
class FamilyResult:
    bench: str
    table1: dict[str, MethodRow]
    thresholds: dict[str, dict[str, float]]  # tuned on val, per verifier and test
    pr_figure: str
    pass_rates: dict[str, dict[str, PassRate]]
    false_positives: FalsePositives
    ablation: dict[str, list[AblationRow]]  # per FlowVerify row: all tests, minus each one
    auroc: dict[str, dict[str, float]]  # "method/test" -> false-positive kind -> AUROC
    viewpoints: list[ViewpointRow]
    qualitative: dict[str, Panel]
    claims: list[Claim]
    per_object: dict[str, dict[str, float]] | None = None  # method -> object name -> AP on test


LOW_AP = 0.2  # an object the method as good as fails on (the report counts them)


def low_ap_share(aps: dict[str, float]) -> float:
    """The share of objects whose AP is below ``LOW_AP``."""
    return sum(v < LOW_AP for v in aps.values()) / max(len(aps), 1)


@dataclass(frozen=True)
class TransferRow:
    """FlowVerify+ thresholds tuned on one family's val split ("all": every family's together,
    the pass rule of OUT/default_config.json) and tested on one family's test split."""

    tuned_on: str
    tested_on: str
    map: float
    max_precision: float
    base_map: float
    base_max_precision: float
    out_of_box: Accepted  # the rule without re-ranking


@dataclass(frozen=True)
class Transfer:
    thresholds: dict[str, dict[str, float | None]]  # tuned on -> test -> threshold
    rows: list[TransferRow]


@dataclass(frozen=True)
class ProbabilityTransfer:
    """The verification probability chosen on each val split and measured on every test split
    (:mod:`flowverify.experiments.probability`); ``shipped``: the combiner chosen on
    ``source``, as written to ``OUT/probability.json``."""

    source: str
    shipped: dict
    rows: list  # [ProbabilityRow]


@dataclass(frozen=True)
class ExperimentResult:
    config: dict  # ExperimentConfig.to_json()
    families: dict[str, FamilyResult]
    transfer: Transfer
    wall_seconds: float
    peak_memory_mb: float
    versions: dict[str, str]
    probability: ProbabilityTransfer | None = None
    real: dict | None = None  # {"markdown": the real photos' section, "rows": its figures}

    def to_json(self) -> dict:
        return _json(self)


def _json(obj):
    if hasattr(obj, "to_json") and not isinstance(obj, ExperimentResult):
        return obj.to_json()
    if is_dataclass(obj):
        out = {f.name: _json(getattr(obj, f.name)) for f in fields(obj)}
        if isinstance(obj, MethodRow) and obj.val_map is None:
            del out["val_map"]  # the base detector is not tuned
        return out
    if isinstance(obj, dict):
        return {k: _json(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json(v) for v in obj]
    return obj


def run_versions(precision: str = "auto") -> dict:
    """``ExperimentResult.versions``: the software, the machine, and the dtype of the detector's
    similarity products that ``precision`` gives on this CPU (the one setting whose result
    depends on the CPU)."""
    import cv2
    import torch  # lazy: this module is loaded by `flowverify --help`

    from flowverify.detect.model import similarity_name

    return {
        "flowverify": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "machine": platform.machine(),
        "detector_similarity": similarity_name(precision),
    }
