"""One verification score per detection: the probability that it is right, combining the
detector's score with the checks' scores in units that do not depend on a benchmark's level.

**Why relative units.** A check's absolute level shifts between the enrolment photos and real
scenes (FSame is about 0.9 on an object's own photos and 0.2-0.3 on the same object in a
cluttered, shifted scene), and the detector's scores are not comparable across objects. What
transfers is how a detection's evidence compares with the evidence of the same image:

* ``"T"``: the raw score of check ``T`` (its best viewpoint), or ``"detector"``'s score;
* ``"T@scene"``: that score minus the median of the image's detections (every object; the
  scene's level: light, blur, clutter move every detection's score together);
* ``"T@object"``: that score minus the best of the same object's *other* detections in the image
  (an object is in one place: the right box should beat its object's other boxes); a detection
  that is its object's only one in the image compares with the scene's median instead.

A relative feature is 0 when the image has no other detection: one box alone carries only its
raw and FRival-style evidence (FRival is relative by construction: its own templates against
its look-alikes' on the same crop).

**The combiner** (:class:`Combiner`) is a logistic model over named features, standardised,
fitted by L2-regularised Newton iterations (:func:`fit`, deterministic). Its file
(``verify/weights/probability.json``) names the features, the weights, the data it was fitted on
and the operating point ``min_probability``: ``passed`` means the probability is above it.
Detections that cannot be verified get probability 0.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.atomic import read_json

DETECTOR = "detector"
SCENE, OBJECT = "scene", "object"
SHIPPED = "probability.json"  # in verify/weights/, with the command that made it
SHIPPED_NAME = "shipped"  # VerifyConfig.combiner's name of it


def feature_source(name: str) -> tuple[str, str | None]:
    """``"FSame@scene"`` -> ``("FSame", "scene")``; ``"FRival"`` -> ``("FRival", None)``."""
    source, _, relative = name.partition("@")
    if relative and relative not in (SCENE, OBJECT):
        raise InputError(f"feature {name!r}: the part after '@' must be {SCENE!r} or {OBJECT!r}")
    return source, relative or None


def needed_checks(features: Sequence[str]) -> tuple[str, ...]:
    """The checks (not the detector) whose scores ``features`` read, in first-use order."""
    out: list[str] = []
    for name in features:
        source = feature_source(name)[0]
        if source != DETECTOR and source not in out:
            out.append(source)
    return tuple(out)


def _relative(values: np.ndarray, image_ids, category_ids, how: str) -> np.ndarray:
    """``values`` minus their image's reference (see the module's docstring)."""
    out = np.zeros(len(values))
    groups: dict = {}
    for i, image in enumerate(image_ids):
        groups.setdefault(image, []).append(i)
    for members in groups.values():
        if len(members) < 2:
            continue  # (alone in its image: no reference, 0)
        idx = np.asarray(members)
        v = values[idx]
        cats = np.asarray([int(category_ids[i]) for i in members])
        for k, i in enumerate(members):
            others = np.delete(v, k)
            same = np.delete(cats, k) == cats[k]
            if how == OBJECT and same.any():
                out[i] = v[k] - others[same].max()
            else:
                out[i] = v[k] - np.median(others)
    return out


def features(
    names: Sequence[str],
    best: Mapping[str, np.ndarray],
    detector_scores: np.ndarray,
    image_ids: Sequence,
    category_ids: Sequence,
) -> np.ndarray:
    """``[N x F]`` feature matrix. ``best``: each check's score of every detection at its best
    viewpoint (``[N]``; NaN where it was not computed); ``detector_scores`` ``[N]``. A NaN source
    score gives NaN features for that detection (:meth:`Combiner.probability` gives it 0)."""
    n = len(detector_scores)
    out = np.empty((n, len(names)))
    for j, name in enumerate(names):
        source, how = feature_source(name)
        if source == DETECTOR:
            raw = np.asarray(detector_scores, dtype=np.float64)
        elif source in best:
            raw = np.asarray(best[source], dtype=np.float64)
        else:
            raise InputError(f"feature {name!r} reads {source}, which was not scored")
        if how is None:
            out[:, j] = raw
            continue
        known = ~np.isnan(raw)
        rel = np.full(n, np.nan)
        kept = np.flatnonzero(known)
        rel[kept] = _relative(
            raw[kept], [image_ids[i] for i in kept], [category_ids[i] for i in kept], how
        )
        out[:, j] = rel
    return out


def best_viewpoint_scores(tables: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``{check: [N]}`` the largest score over viewpoints (``[N x V]`` tables; NaN ignored, all
    NaN gives NaN)."""
    out = {}
    for name, values in tables.items():
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[1] == 0:
            out[name] = np.full(len(values), np.nan)
            continue
        filled = np.where(np.isnan(values), -np.inf, values).max(axis=1)
        out[name] = np.where(np.isinf(filled), np.nan, filled)
    return out


@dataclass(frozen=True)
class Combiner:
    """``p = sigmoid(bias + sum_j weight_j * (x_j - mean_j) / scale_j)`` over named features."""

    names: tuple[str, ...]
    weights: tuple[float, ...]
    bias: float
    mean: tuple[float, ...]
    scale: tuple[float, ...]
    min_probability: float = 0.5
    made_by: str = ""
    fitted_on: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        f = len(self.names)
        if not f or not all(len(x) == f for x in (self.weights, self.mean, self.scale)):
            raise InputError("a combiner needs as many weights, means and scales as features")
        for name in self.names:
            feature_source(name)
        if not 0.0 <= self.min_probability <= 1.0:
            raise InputError(f"min_probability must be in [0, 1], got {self.min_probability}")
        if not all(np.isfinite([*self.weights, self.bias, *self.mean, *self.scale])):
            raise InputError("a combiner's weights, bias, means and scales must be finite")
        if min(self.scale) <= 0:
            raise InputError("a combiner's scales must be positive")

    @property
    def checks(self) -> tuple[str, ...]:
        return needed_checks(self.names)

    def probability(self, x: np.ndarray) -> np.ndarray:
        """``[N]`` probabilities from an ``[N x F]`` feature matrix (a row with NaN: 0)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, len(self.names))
        z = (x - np.asarray(self.mean)) / np.asarray(self.scale)
        logit = self.bias + z @ np.asarray(self.weights)
        p = 1.0 / (1.0 + np.exp(-np.clip(logit, -50, 50)))
        return np.where(np.isnan(logit), 0.0, p)

    def contributions(self, x: np.ndarray) -> np.ndarray:
        """``[N x F]`` each feature's term of the logit, ``weight * (x - mean) / scale``: the most
        negative one is a refused detection's weakest evidence."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, len(self.names))
        return (x - np.asarray(self.mean)) / np.asarray(self.scale) * np.asarray(self.weights)

    def score(
        self,
        best: Mapping[str, np.ndarray],
        detector_scores: np.ndarray,
        image_ids: Sequence,
        category_ids: Sequence,
    ) -> np.ndarray:
        """``[N]`` probabilities of detections (:func:`features` then :meth:`probability`)."""
        x = features(self.names, best, detector_scores, image_ids, category_ids)
        return self.probability(x)

    def with_operating_point(self, min_probability: float | None) -> Combiner:
        """This combiner passing above ``min_probability`` (None: its own operating point)."""
        if min_probability is None:
            return self
        return replace(self, min_probability=float(min_probability))

    def to_json(self) -> dict:
        return {
            "features": list(self.names),
            "weights": list(self.weights),
            "bias": self.bias,
            "mean": list(self.mean),
            "scale": list(self.scale),
            "min_probability": self.min_probability,
            "made_by": self.made_by,
            "fitted_on": self.fitted_on,
        }

    @classmethod
    def from_json(cls, data: dict, path: str | None = None) -> Combiner:
        if not isinstance(data, dict):
            raise InputError("a combiner file must be a JSON object", path)
        try:
            return cls(
                names=tuple(data["features"]),
                weights=tuple(float(w) for w in data["weights"]),
                bias=float(data["bias"]),
                mean=tuple(float(m) for m in data["mean"]),
                scale=tuple(float(s) for s in data["scale"]),
                min_probability=float(data.get("min_probability", 0.5)),
                made_by=str(data.get("made_by", "")),
                fitted_on=dict(data.get("fitted_on", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"not a combiner file ({exc})", path) from None

    @classmethod
    def shipped(cls, file: str = SHIPPED) -> Combiner:
        """A shipped combiner (``verify/weights/FILE``, which says how it was made; default
        ``probability.json``, relative-2026's)."""
        path = resources.files("flowverify.verify") / "weights" / file
        return cls.from_json(read_json(str(path)), str(path))

    @property
    def relative(self) -> bool:
        """Whether a feature compares a detection with the other detections of its image."""
        return any(feature_source(n)[1] is not None for n in self.names)


def evidence_phrase(name: str) -> str:
    """What a low value of feature ``name`` says, for a refused box's reason."""
    source, how = feature_source(name)
    what = "the detector's score" if source == DETECTOR else source
    if how == SCENE:
        return f"{what} low for its photo"
    if how == OBJECT:
        return f"{what} low against its object's other boxes"
    return f"{what} low"


def fit(
    names: Sequence[str],
    x: np.ndarray,
    right: np.ndarray,
    l2: float = 1.0,
    iterations: int = 50,
    weight: np.ndarray | None = None,
    **info,
) -> Combiner:
    """Fit a :class:`Combiner` to ``x [N x F]`` and labels ``right [N] bool`` (rows with NaN are
    left out): standardise, then Newton steps on the L2-penalised log-likelihood (``l2`` on the
    standardised weights, not on the bias); ``weight [N]``: each row's weight in the likelihood
    (default 1). ``info``: ``min_probability``, ``made_by``, ``fitted_on``. Deterministic."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(right, dtype=np.float64)
    keep = ~np.isnan(x).any(axis=1)
    x, y = x[keep], y[keep]
    r = None if weight is None else np.asarray(weight, dtype=np.float64)[keep]
    if len(y) < 2 or y.min() == y.max():
        raise InputError("fitting a combiner needs right and wrong detections")
    if r is None:  # (the unweighted arithmetic as it always was: the same floats)
        mean, scale = x.mean(axis=0), x.std(axis=0)
    else:
        mean = np.average(x, axis=0, weights=r)
        scale = np.sqrt(np.average((x - mean) ** 2, axis=0, weights=r))
    scale = np.where(scale > 1e-9, scale, 1.0)
    z = np.c_[np.ones(len(y)), (x - mean) / scale]
    w = np.zeros(z.shape[1])
    penalty = np.r_[0.0, np.full(z.shape[1] - 1, l2)]
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(z @ w, -50, 50)))
        g = p - y if r is None else r * (p - y)
        h = p * (1 - p) if r is None else r * p * (1 - p)
        grad = z.T @ g + penalty * w
        hess = (z * h[:, None]).T @ z + np.diag(penalty + 1e-9)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return Combiner(
        tuple(names),
        tuple(float(v) for v in w[1:]),
        float(w[0]),
        tuple(float(v) for v in mean),
        tuple(float(v) for v in scale),
        **info,
    )
