"""Does the certificate hold? Repeated random calibration/test splits by image.

For each split the rule is certified on the calibration images and its precision measured on
the test images. The guarantee says the realised precision is >= target in at least a 1 - delta
share of splits (up to the test set's own sampling noise). The oracle is the loosest rule whose
precision on the *test* images reaches the target: the recall a perfect calibrator would keep.
"""

from __future__ import annotations

import numpy as np

from flowverify.certify.confidence import fit_logistic, reliability
from flowverify.certify.ltt import fixed_sequence
from flowverify.certify.rule import AcceptanceFamily
from flowverify.certify.workflow import CalibrationData


def validate_splits(
    data: CalibrationData,
    family: AcceptanceFamily,
    target: float,
    delta: float,
    bound: str = "wsr",
    splits: int = 200,
    calibration_fraction: float = 0.5,
    starts: int = 8,
    seed: int = 0,
) -> dict:
    """Run ``splits`` random splits; return the share that holds, mean recall kept and the oracle's,
    and the test-split calibration error of p_correct fitted on each calibration split."""
    rng = np.random.default_rng(seed)
    counts = data.counts(family)
    n = len(counts.images)
    n_cal = round(calibration_fraction * n)
    det_row = {img: i for i, img in enumerate(counts.images)}
    det_image = np.asarray([det_row[img] for img in data.dets.image_ids])
    held, recalls, oracle, certified, precisions, eces = 0, [], [], 0, [], []
    for s in range(splits):
        perm = rng.permutation(n)
        cal, test = counts.subset(perm[:n_cal]), counts.subset(perm[n_cal:])
        level = fixed_sequence(
            cal, family.max_per_image, target, delta, bound, starts, seed + s
        ).level
        in_cal = np.isin(det_image, perm[:n_cal])
        x_cal, y_cal, names = data.confidence_inputs(in_cal)
        x_test, y_test, _ = data.confidence_inputs(~in_cal)
        eces.append(reliability(fit_logistic(x_cal, y_cal, names).predict(x_test), y_test)["ece"])
        precision, recall, _ = test.precision_recall(level)
        held += precision >= target
        certified += level >= 0
        recalls.append(recall)
        if level >= 0:
            precisions.append(precision)
        ok = [k for k in range(test.accepted.shape[1]) if test.precision_recall(k)[0] >= target]
        oracle.append(test.precision_recall(max(ok))[1] if ok else 0.0)
    return {
        "target_precision": target,
        "delta": delta,
        "bound": bound,
        "splits": splits,
        "calibration_images": n_cal,
        "test_images": n - n_cal,
        "share_holding": held / splits,
        "share_certified": certified / splits,
        # over the splits that certified something (an empty acceptance has precision 1 by convention)
        "mean_test_precision": float(np.mean(precisions)) if precisions else float("nan"),
        "mean_recall": float(np.mean(recalls)),
        "oracle_mean_recall": float(np.mean(oracle)),
        "p_correct_test_ece": float(np.mean(eces)),
    }
