"""Area under the ROC curve of scores for positives against negatives (ties count half)."""

from __future__ import annotations

import numpy as np
from scipy.stats import rankdata


def auroc(positive: np.ndarray, negative: np.ndarray) -> float:
    """Mann-Whitney estimate of P(score of a positive > score of a negative)."""
    pos, neg = np.asarray(positive, float), np.asarray(negative, float)
    if len(pos) == 0 or len(neg) == 0:
        raise ValueError("AUROC needs at least one positive and one negative")
    ranks = rankdata(np.r_[pos, neg])
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))
