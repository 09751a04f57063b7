"""``p_correct``: a fitted probability that a detection is correct, and its calibration error.

Logistic regression (L2-regularised, Newton/IRLS in numpy) on standardised features: the detector
score, whether the detection passes verification, and each test's best score over viewpoints.
Fitted on the calibration split's evaluated, non-crowd detections; the label is "true positive".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowverify.errors import InputError
from flowverify.plotting import new_figure, save_png


def features(scores: np.ndarray, passed: np.ndarray, tables: list[np.ndarray]) -> np.ndarray:
    """Feature matrix ``[N x (2 + T)]``: detector score, verified, best score of each ``[N x V]`` table."""
    cols = [np.asarray(scores, float), np.asarray(passed, float)]
    cols += [np.asarray(t, float).max(axis=1) for t in tables]
    return np.stack(cols, axis=1)


@dataclass(frozen=True)
class ConfidenceModel:
    """Logistic model: ``p = sigmoid(bias + sum(w * (x - mean) / std))``."""

    names: tuple[str, ...]
    mean: tuple[float, ...]
    std: tuple[float, ...]
    weights: tuple[float, ...]
    bias: float

    def predict(self, x: np.ndarray) -> np.ndarray:
        z = (x - np.asarray(self.mean)) / np.asarray(self.std)
        return 1.0 / (1.0 + np.exp(-(z @ np.asarray(self.weights) + self.bias)))

    def to_json(self) -> dict:
        return {
            "kind": "logistic",
            "features": list(self.names),
            "mean": list(self.mean),
            "std": list(self.std),
            "weights": list(self.weights),
            "bias": self.bias,
        }

    @classmethod
    def from_json(cls, obj: dict) -> ConfidenceModel:
        return cls(
            tuple(obj["features"]),
            tuple(obj["mean"]),
            tuple(obj["std"]),
            tuple(obj["weights"]),
            float(obj["bias"]),
        )


def fit_logistic(
    x: np.ndarray, y: np.ndarray, names: list[str], l2: float = 1e-3, iters: int = 100
) -> ConfidenceModel:
    """Fit the model by Newton's method; constant features get weight 0."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if len(y) == 0:
        raise InputError("no detections to fit p_correct on")
    mean, std = x.mean(axis=0), x.std(axis=0)
    std = np.where(std > 1e-12, std, 1.0)
    z = np.c_[np.ones(len(y)), (x - mean) / std]
    w = np.zeros(z.shape[1])
    reg = np.r_[0.0, np.full(z.shape[1] - 1, l2 * len(y))]
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-(z @ w)))
        grad = z.T @ (y - p) - reg * w
        hess = (z * (p * (1 - p))[:, None]).T @ z + np.diag(reg) + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(hess, grad)
        w += step
        if np.abs(step).max() < 1e-10:
            break
    return ConfidenceModel(
        tuple(names), tuple(mean.tolist()), tuple(std.tolist()), tuple(w[1:].tolist()), float(w[0])
    )


def reliability(p: np.ndarray, y: np.ndarray, bins: int = 10) -> dict:
    """Expected calibration error over ``bins`` equal-width bins, and the per-bin table."""
    p, y = np.asarray(p, float), np.asarray(y, float)
    edges = np.linspace(0, 1, bins + 1)
    which = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    rows, ece = [], 0.0
    for b in range(bins):
        m = which == b
        if not m.any():
            continue
        conf, acc = float(p[m].mean()), float(y[m].mean())
        ece += m.mean() * abs(acc - conf)
        rows.append(
            {
                "bin": [float(edges[b]), float(edges[b + 1])],
                "count": int(m.sum()),
                "confidence": conf,
                "accuracy": acc,
            }
        )
    return {"ece": float(ece), "bins": rows, "count": len(p)}


def plot_reliability(table: dict, path, title: str = "") -> None:
    """Reliability diagram (accuracy against confidence per bin) as a PNG, written atomically."""
    fig, ax = new_figure((4.5, 4.5))
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect")
    conf = [r["confidence"] for r in table["bins"]]
    acc = [r["accuracy"] for r in table["bins"]]
    ax.plot(conf, acc, "o-", label=f"p_correct (ECE {table['ece']:.3f})")
    ax.set_xlabel("predicted probability of being correct")
    ax.set_ylabel("fraction correct")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    save_png(fig, path, title, legend_loc="upper left")
