"""How a verifier decides, by name: the one interface every decision implements.

A **decision** turns the checks' scores of an image's detections into verdicts. It is a class
with:

* ``name``: its name in a configuration's ``decision``;
* ``default_conf``: its own settings and their defaults (a configuration's
  ``decisions: {name: {...}}`` section overrides them key by key; an unknown key is an error);
  ``validate(conf, path)`` (optional classmethod) refuses a resolved section;
* ``reads_thresholds``: whether it decides by the configuration's ``thresholds``;
  ``gives_probability``: whether its verdicts carry the probability that the detection is right
  (its operating point is then its ``min_probability`` setting);
* ``__init__(config, tests)``: built for a :class:`flowverify.verify.config.VerifyConfig` and
  the tests the verifier's matcher scores (InputError when it needs a test they lack);
* ``thresholds``: ``{test: threshold}`` the verifier decides per viewpoint with early exit (the
  pass rule's; empty for a decision that reads scores only); ``reads``: the tests it needs
  scored on every viewpoint besides, and ``reads_for(box, shape)`` those of one box (a subset);
* ``decide(run) -> {index: Verdict}``: the verdicts of one image's detections
  (:class:`ImageRun` gives what it may read);
* ``bounded(box_xywh, shape, detector_score, scores) -> (test, ...)`` (optional): of the tests
  it reads that declare an upper bound (``VerificationCheck.upper``), those one box need not
  score, given the scores ``{test: [V]}`` of its others: no score of theirs could change its
  verdict (``absolute-2026``'s cascade). In verdict mode the verifier then reports their bounds
  and names them in ``Verdict.bounded``.

Built in: ``paper`` (:mod:`.paper`, the paper's pass rule) and ``relative-2026``
(:mod:`.relative`, the probability of relative evidence). **Plugins**: a package registers one
with an entry point in the group ``flowverify.decisions`` whose object is such a class.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.coco import Detections
from flowverify.formats.schema import settings_over
from flowverify.plugins import registry
from flowverify.verify.verdict import Verdict

ENTRY_POINTS = "flowverify.decisions"
BUILT_IN = ("paper", "relative", "absolute")  # modules, each defining DECISION


class ImageRun(Protocol):
    """What a decision reads of one image: its ``detections``, ``simobj [N]``, ``wanted`` (the
    one detection whose verdict is asked, or None for all), ``all_scores`` (score mode: every
    test of every viewpoint, for tuning), ``one_per_image``, ``width`` (the most viewpoints an
    enrolled object has), ``shape`` (the image's); ``verify(i)``, detection ``i`` scored (the decision's ``thresholds``
    with early exit, its ``reads`` on every viewpoint); ``unverified(i)``, a failing verdict
    without scores (a bad box's says why)."""

    detections: Detections
    simobj: np.ndarray
    wanted: int | None
    all_scores: bool
    one_per_image: bool
    width: int
    shape: tuple

    def verify(self, i: int) -> Verdict: ...

    def unverified(self, i: int) -> Verdict: ...


class Decision(Protocol):
    name: str
    default_conf: Mapping[str, Any]
    reads_thresholds: bool
    gives_probability: bool
    thresholds: Mapping[str, float]
    reads: tuple[str, ...]

    def reads_for(self, box_xywh, shape) -> tuple[str, ...]: ...

    def decide(self, run: ImageRun) -> dict[int, Verdict]: ...


class DecisionBase:
    """What the built-in decisions share: settings over ``default_conf``."""

    name = ""
    default_conf: Mapping[str, Any] = MappingProxyType({})
    reads_thresholds = False
    gives_probability = False

    @classmethod
    def validate(cls, conf: Mapping[str, Any], path: str | None = None) -> None:
        """Refuse a resolved settings section (none to refuse by default)."""

    def reads_for(self, box_xywh, shape) -> tuple[str, ...]:
        """The tests this decision reads of one box (``shape``: its image's): ``reads``."""
        return tuple(self.reads)

    @classmethod
    def settings(cls, overrides: Mapping | None = None, path: str | None = None):
        """``overrides`` over ``default_conf`` (frozen); unknown keys raise InputError."""
        conf = settings_over(cls.default_conf, overrides, f"decision {cls.name}", path)
        cls.validate(conf, path)
        return conf


@functools.cache
def all_decisions() -> dict[str, type]:
    """``{name: decision class}``: the built-in ones, then the plugins by name."""

    def accepts(cls) -> bool:
        return all(hasattr(cls, a) for a in ("name", "default_conf", "settings", "decide"))

    return registry(__name__, BUILT_IN, "DECISION", ENTRY_POINTS, accepts)


def decision_class(name: object, path: str | None = None) -> type:
    """The registered decision ``name``; anything else raises InputError naming the known ones."""
    known = all_decisions()
    if not isinstance(name, str) or name not in known:
        raise InputError(f"unknown decision {name!r:.40}: use {', '.join(known)}", path)
    return known[name]


def one_instance(cat: int, box, by: str = "higher-scored") -> str:
    """Why a detection is not accepted though another box of its object is (one per image)."""
    where = "x {:.0f}, y {:.0f}, w {:.0f}, h {:.0f}".format(*box)
    return f"one instance per image: object {cat} is accepted at a {by} box ({where})"
