"""What a verification check is: :class:`VerificationCheck`, and what it reads: :class:`ViewInputs`.

A check scores one template viewpoint against one detection crop and returns a score in [0, 1]
(higher passes: strictly above the threshold), or ``(score, reason)`` when it can say why it
failed. It declares everything the verifier, the experiment and the reports need to know of it;
nothing outside its module names it (:mod:`flowverify.verify.checks` lists the built-in modules
and reads plugins from the ``flowverify.checks`` entry point group).

**Needs** (``VerificationCheck.needs``) say what a check reads; the verifier computes only what
the checks it scores need, and a matcher feeds the checks whose needs it provides
(:attr:`flowverify.verify.registry.MatcherSpec.provides`):

* ``"detections"``: the other detections of the image and their scores (``ViewInputs.simobj``,
  ``detector_score``); the verifier provides them, no network pass;
* ``"dense"``: a dense matcher's correspondences of every masked template point
  (``ViewInputs.matches``); ``"sparse"``: a keypoint matcher's;
* ``"head"``: the verification head's per-point probabilities (``Matches.head.same``) at the
  template points it samples (``Matches.head.sample``); a check that needs ``"head"`` and
  neither ``"dense"`` nor ``"sparse"`` reads only those points, and where every check scored
  is such, the matcher maps only them (the same numbers there, a fraction of the work);
* ``"rivals"``: the matches of the enrolled objects most like the detection's object on the same
  crop (``ViewInputs.rivals()``, one list of :class:`Matches` per rival; one more pass each, by
  the verifier, with the same matcher).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from flowverify.formats.schema import settings_over
from flowverify.match.matches import Matches

DETECTIONS, DENSE, SPARSE, HEAD, RIVALS = "detections", "dense", "sparse", "head", "rivals"
NEEDS = (DETECTIONS, DENSE, SPARSE, HEAD, RIVALS)
MATCHES = frozenset({DENSE, SPARSE, HEAD})  # the needs that a matcher's pass answers


@dataclass(frozen=True)
class ViewInputs:
    """What a check reads of one template viewpoint against one crop.

    ``template``: the viewpoint's RGB ``uint8`` image; ``crop``: the detection's square crop,
    RGB ``uint8``; ``box_in_crop``: the detector's box in crop pixels ``[x, y, w, h]``;
    ``conf``: the check's own settings (its ``default_conf`` with the configuration's
    ``checks: {name: {...}}`` section over it); ``seed``: the verification's seed; ``matches``: the
    viewpoint's :class:`Matches` (None for a check that needs no matcher); ``prepared``: what the
    check's own ``prepare`` hook kept of this viewpoint at enrolment (None without a hook);
    ``rivals()``: the rivals' matches on this crop, a list per rival (only for ``"rivals"``);
    ``simobj`` and ``detector_score``: the detection's SimObj score and the detector's score.
    """

    template: np.ndarray
    crop: np.ndarray
    box_in_crop: Sequence[float]
    conf: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    seed: int = 0
    matches: Matches | None = None
    prepared: Any = None
    rivals: Callable[[], list[list[Matches]]] | None = None
    simobj: float = float("nan")
    detector_score: float = float("nan")


Score = float | tuple[float, str]


@dataclass(frozen=True)
class VerificationCheck:
    """One verification check, self-described.

    ``name``: its name in rules, score files and reports; ``score(ViewInputs) -> Score``;
    ``needs``: see the module docs; ``cost``: its rank in verdict mode (cheaper first,
    :mod:`flowverify.rule`); ``batch``: verdict mode scores it over every viewpoint still alive
    at once (the costly ones are scored a viewpoint at a time, stopping at the first that
    passes); ``many(list[ViewInputs]) -> [Score]`` (optional): several viewpoints of one crop in
    one call, each what ``score`` gives alone; ``threshold``: its threshold in the paper's rule
    (None: outside it unless a configuration gives one); ``paper``: one of the paper's tests (the
    paper's rows use only those); ``grid``: the thresholds the experiment's tuning tries;
    ``prepare(template_rgb, matcher_view) -> data`` (optional): run once per viewpoint at
    enrolment, its result handed back in ``ViewInputs.prepared``; ``default_conf``: its own
    settings and their defaults (frozen), which a configuration's ``checks: {name: {...}}``
    section overrides key by key (an unknown key is an error); ``validate(conf, path)``
    (optional): refuses a resolved section with an :class:`InputError` naming the setting;
    ``upper(scores) -> [... x V]`` (optional): the most the check can score on each viewpoint
    given other checks' scores of them (``scores {check: [... x V] array}``, the checks it names
    in ``upper_reads``), without its costly part: a decision may report it in place of scoring
    the check where no score could change the verdict (``cascade_below`` of
    :mod:`flowverify.verify.decisions.absolute`).
    """

    name: str
    score: Callable[[ViewInputs], Score]
    needs: frozenset[str]
    cost: int
    threshold: float | None = None
    paper: bool = False
    grid: tuple[float, ...] = field(default=(0.0, 0.25, 0.5, 0.75))
    batch: bool = True
    many: Callable[[list[ViewInputs]], list[Score]] | None = None
    prepare: Callable[[np.ndarray, Any], Any] | None = None
    default_conf: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    validate: Callable[[Mapping[str, Any], str | None], None] | None = None
    upper: Callable[[Mapping[str, np.ndarray]], np.ndarray] | None = None
    upper_reads: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        unknown = set(self.needs) - set(NEEDS)
        if unknown:
            raise ValueError(f"check {self.name}: unknown needs {sorted(unknown)}; known: {NEEDS}")
        if not self.grid or any(not 0.0 <= g <= 1.0 for g in self.grid):
            raise ValueError(f"check {self.name}: its grid must be thresholds in [0, 1]")
        object.__setattr__(self, "default_conf", MappingProxyType(dict(self.default_conf)))

    def settings(self, overrides: Mapping[str, Any] | None = None, path: str | None = None):
        """This check's settings: ``overrides`` over :attr:`default_conf` (frozen); an unknown
        key, or a value its ``validate`` refuses, raises InputError naming ``path``."""
        conf = settings_over(self.default_conf, overrides, f"check {self.name}", path)
        if self.validate is not None:
            self.validate(conf, path)
        return conf

    def fed_by(self, provided: frozenset[str] | set[str]) -> bool:
        """Whether a matcher that provides ``provided`` feeds this check (the verifier itself
        provides the image's detections and the rivals' passes, with the same matcher)."""
        return set(self.needs) <= set(provided) | {DETECTIONS, RIVALS}
