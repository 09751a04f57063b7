"""Evaluation: COCO mAP and max precision, PR curves, threshold search and ablations."""

from flowverify.evaluate.coco_eval import (
    RECALL_THRESHOLDS,
    CocoEvaluator,
    EvalConfig,
    EvalResult,
    evaluate,
)

__all__ = ["RECALL_THRESHOLDS", "CocoEvaluator", "EvalConfig", "EvalResult", "evaluate"]
