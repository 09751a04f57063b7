"""Verifying detections on images: FlowVerify (FlowMatchNet), SIFTVerify and XFeatVerify
(paper §4.1, Appendix D).

``Verifier(objects, matcher="flowmatchnet" | "sift" | "xfeat", config=...)``;
``verifier.verify(image, detections)`` takes the :class:`flowverify.formats.coco.Detections` of
one image and gives one :class:`Verdict` per detection: per-test scores per viewpoint, the best
viewpoint, the verdict and the reasons. A detection that cannot be verified (box outside the
image, unknown object, too few correspondences) gets ``passed=False`` and a reason, never an
exception. The verifier scores; its configuration's decision
(:mod:`flowverify.verify.decisions`) decides. The checks, what they need and their settings
are declared in :mod:`flowverify.verify.checks`; what each matcher provides in
:mod:`flowverify.verify.registry`; the settings in :mod:`flowverify.verify.config`.
"""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.coco import Detections
from flowverify.match.runtime import chosen
from flowverify.rule import Check, decide
from flowverify.verify.checks import all_checks
from flowverify.verify.checks.spec import DENSE, RIVALS, SPARSE
from flowverify.verify.config import VerifyConfig
from flowverify.verify.context import EnrolledView, StageTimes, VerificationContext
from flowverify.verify.crop import CropError, check_box
from flowverify.verify.decisions import Decision, decision_class
from flowverify.verify.objects import EnrolledObject, viewpoint_subset
from flowverify.verify.registry import matcher_spec
from flowverify.verify.rivals import choose_rivals, descriptors
from flowverify.verify.simobj import SimObjConfig, simobj_scores
from flowverify.verify.verdict import Verdict

__all__ = ["Verdict", "Verifier", "VerifyConfig"]


class Verifier:
    """A verifier over enrolled objects with one registered matcher; templates are prepared
    once per object and cached."""

    def __init__(
        self,
        objects: dict[int, EnrolledObject],
        matcher: str = "flowmatchnet",
        config: VerifyConfig | None = None,
        weights: str | None = None,
        keep_matches: bool = False,
        all_scores: bool = False,
        runtime: str | None = None,
    ):
        """``config`` None: :meth:`VerifyConfig.shipped` for this matcher; ``weights`` None: ``config.weights``,
        else the matcher's default; ``runtime``: where FlowMatchNet runs, "torch", "onnx" or
        "openvino" (None: :func:`flowverify.match.runtime.resolve`'s default).

        ``all_scores``: score mode, every test of every viewpoint (what tune, ablate and the
        experiment stages need); otherwise verdict mode, which stops once the pass rule is
        decided and computes only what the decision reads (same verdicts, see
        :mod:`flowverify.rule`; scores not computed are NaN in ``Verdict.scores``)."""
        spec = matcher_spec(matcher)
        if weights is not None and spec.default_weights is None:
            raise InputError(f"the {matcher} matcher takes no weights, got {weights!r}")
        config = VerifyConfig.shipped(matcher) if config is None else config
        self.objects, self.matcher, self.config = objects, matcher, config
        self.keep_matches, self.all_scores = keep_matches, all_scores
        self.times = StageTimes()  # seconds and calls per stage, summed over verify calls
        if spec.default_weights is not None:
            weights = weights or config.weights or spec.default_weights
        with chosen(runtime):
            self.backend = spec.make(config, weights)
        # the checks that need a verification head are scored only where the weights have one
        has_head = getattr(self.backend, "head", None) is not None
        self.tests = spec.checks(has_head)
        checks = all_checks()
        reads_thresholds = decision_class(config.decision).reads_thresholds
        for test in spec.checks(True):
            if reads_thresholds and test not in self.tests and config.threshold(test) is not None:
                raise InputError(
                    f"{test} has a threshold but the weights {weights!r} have no verification "
                    f"head: use weights with one (flowmatchnet-s2c) or leave {test} out (null)"
                )
        self.checks = {t: checks[t] for t in self.tests}
        self._hooks = {t: c.prepare for t, c in self.checks.items() if c.prepare is not None}
        self._set_rule(config)
        self._cache: dict[int, list[EnrolledView]] = {}
        # the rivals of each object: (the objects they were chosen among, {object: rivals})
        self._rivals: tuple[tuple, dict] = ((), {})

    def variant(self, config: VerifyConfig | None = None, all_scores: bool | None = None):
        """A verifier sharing this one's matcher and prepared templates with another rule or
        test setting (``config``; its matcher settings, weights and ``refine_top_k``, stay this
        one's) or mode (``all_scores``); its own :attr:`times`."""
        v = copy.copy(self)
        v.all_scores = self.all_scores if all_scores is None else all_scores
        v._set_rule(self.config if config is None else config)
        v.times = StageTimes()
        return v

    def _set_rule(self, config: VerifyConfig) -> None:
        """The decision of ``config`` (:mod:`flowverify.verify.decisions`), built for the tests
        this verifier's matcher scores."""
        self.config = config
        self.decision: Decision = decision_class(config.decision)(config, self.tests)

    @property
    def thresholds(self) -> dict[str, float]:
        """The tests the decision decides per viewpoint, with their thresholds (the pass rule's;
        empty for a decision that reads scores only)."""
        return dict(self.decision.thresholds)

    def _templates(self, cat: int) -> list[EnrolledView]:
        """The object's enrolled viewpoints: the matcher's preparation and each check's hook."""
        if cat not in self._cache:
            obj = self.objects[cat]
            views = []
            for image, mask in zip(obj.images, obj.masks, strict=True):
                view = self.backend.prepare(image, mask)
                kept = {t: hook(image, view) for t, hook in self._hooks.items()}
                views.append(EnrolledView(image, view, kept))
            self._cache[cat] = views
        return self._cache[cat]

    def prepare(self, category_ids) -> None:
        """Compute and cache the templates of these objects now (otherwise on first use), and
        the rivals when a check needs them (from every enrolled object's templates)."""
        for cat in self.to_prepare(category_ids):
            self._templates(cat)
        if self._scores_rivals():
            self.rivals()

    def _computed(self) -> tuple[str, ...]:
        """The tests this verifier scores: every one in score mode, else the rule's or the
        combiner's."""
        if self.all_scores:
            return tuple(self.tests)
        return (*self.decision.thresholds, *self.decision.reads)

    def _scores_rivals(self) -> bool:
        """Whether a check this verifier computes needs the rivals' matches."""
        return any(RIVALS in self.checks[t].needs for t in self._computed())

    def to_prepare(self, category_ids) -> list[int]:
        """The enrolled objects whose templates verifying detections of ``category_ids``
        prepares and that are not prepared yet: those objects, and every enrolled object when a
        check that needs rivals is computed (the rivals are chosen from all of them)."""
        if self._scores_rivals():
            wanted = set(self.objects)
        else:  # (a negative's detections are refused unverified)
            wanted = {c for c in map(int, category_ids) if not self._negative(c)}
        return sorted(c for c in wanted & set(self.objects) if c not in self._cache)

    def _negative(self, cat: int) -> bool:
        return cat in self.objects and self.objects[cat].negative

    def prepared(self, category_ids) -> dict[int, list]:
        """``{object: its prepared templates}`` (prepared now where they are not yet), to hand
        to another verifier of the same objects and matcher (:meth:`adopt`)."""
        return {int(c): self._templates(int(c)) for c in category_ids}

    def adopt(self, prepared: dict[int, list]) -> None:
        """Take templates :meth:`prepared` by a verifier of the same objects and matcher (e.g.
        in worker processes, each a share: ``flowverify.verify.batch``)."""
        self._cache.update({c: t for c, t in prepared.items() if c in self.objects})

    def rivals(self) -> dict[int, tuple[int, ...]]:
        """``{object: its rivals}``, the enrolled objects most like it (:mod:`rivals`), for
        every positive object; negatives are among the candidates (``config.negative_rivals``
        says how many places they take) and have no rivals of their own."""
        # chosen again when the enrolled objects change (serve) or a variant counts negatives
        # otherwise
        enrolled = frozenset((c, o.negative) for c, o in self.objects.items())
        key = (enrolled, self.config.negative_rivals)
        if self._rivals[0] != key:
            ids = sorted(self.objects)
            desc = {c: descriptors([v.matcher for v in self._templates(c)]) for c in ids}
            negative = [c for c in ids if self.objects[c].negative]
            positive = [c for c in ids if not self.objects[c].negative]
            extra = self.config.negative_rivals
            if not extra:
                chosen = choose_rivals(desc, of=positive)
            else:
                chosen = choose_rivals(desc, of=positive, among=positive)
                more = choose_rivals(desc, extra, of=positive, among=negative)
                chosen = {c: chosen[c] + more[c] for c in positive}
            self._rivals = (key, chosen)
        return self._rivals[1]

    def subset(self, viewpoints: int | None) -> Verifier:
        """This verifier on ``viewpoints`` equally spaced viewpoints of each object (as
        ``load_objects(..., viewpoints)`` picks them), sharing its matcher (the weights are
        loaded once) and the templates it has prepared."""
        sub = copy.copy(self)
        sub.objects, sub._cache = {}, {}  # (rivals, once chosen, are shared)
        for cat, obj in self.objects.items():
            idx = viewpoint_subset(len(obj.images), viewpoints)
            sub.objects[cat] = replace(
                obj, images=[obj.images[i] for i in idx], masks=[obj.masks[i] for i in idx]
            )
            if cat in self._cache:
                sub._cache[cat] = [self._cache[cat][i] for i in idx]
        return sub

    def verify(self, image: np.ndarray, detections: Detections) -> list[Verdict]:
        """Verify the detections of one image (RGB ``uint8``); one verdict per detection."""
        if not len(detections):
            return []
        found = self._verdicts(image, detections, None)
        return [found[i] for i in range(len(detections))]

    def verdict(self, image: np.ndarray, detections: Detections, i: int) -> Verdict:
        """``verify(image, detections)[i]``, computing only what it needs: SimObj from every
        detection, detection ``i`` itself, and under one instance per image its object's
        higher-scored detections, best first, until one passes (what ``show`` draws)."""
        if not 0 <= i < len(detections):
            raise InputError(f"no detection {i} among {len(detections)}")
        return self._verdicts(image, detections, i)[i]

    def _verdicts(self, image: np.ndarray, detections: Detections, wanted: int | None) -> dict:
        if len(set(detections.image_ids)) > 1:
            raise InputError("verify takes the detections of one image; use Detections.for_image")
        return self.decision.decide(_ImageRun(self, image, detections, wanted))

    def _unverified(self, image: np.ndarray, box_xywh: list, cat: int) -> Verdict:
        """A verdict mode's failing verdict without scores (NaN) for a detection it need not
        verify; a box that cannot be cropped gets :meth:`_verify_one`'s verdict."""
        try:
            check_box(image.shape, box_xywh)
        except CropError as exc:
            return Verdict({t: [] for t in self.tests}, -1, False, [str(exc)])
        unscored = {t: [float("nan")] * len(self.objects[cat].images) for t in self.tests}
        return Verdict(unscored, -1, False, [])

    def _rival_views(self, cat: int) -> list[list[EnrolledView]]:
        return [self._templates(r) for r in self.rivals().get(cat, ())]

    def _verify_one(
        self, image: np.ndarray, box_xywh: list, cat: int, simobj: float, score: float
    ) -> Verdict:
        empty = {t: [] for t in self.tests}
        if cat not in self.objects:
            return Verdict(empty, -1, False, [f"unknown object id {cat}"])
        if self.objects[cat].negative:
            return Verdict(empty, -1, False, [f"object {cat} is a negative (distractor) object"])
        thresholds = self.decision.thresholds
        # the tests outside the rule: every one for tune / ablate, the combiner's for its
        # probability, none in verdict mode
        computed = (
            self._computed()
            if self.all_scores
            else (*thresholds, *self.decision.reads_for(box_xywh, image.shape))
        )
        # where every test computed reads only the head's points, the matcher maps only those
        head_points = not self.keep_matches and not any(
            self.checks[t].needs & {DENSE, SPARSE} for t in computed
        )
        try:
            ctx = VerificationContext(
                image,
                box_xywh,
                self.backend,
                self._templates(cat),
                lambda: self._rival_views(cat),
                self.config,
                self.times,
                simobj,
                score,
                head_points,
            )
        except CropError as exc:
            return Verdict(empty, -1, False, [str(exc)])
        v = len(ctx.views)

        def scorer(test: str):
            return lambda idx: ctx.score(self.checks[test], idx)

        checks = [
            Check(t, thr, self.checks[t].cost, scorer(t), self.checks[t].batch)
            for t, thr in thresholds.items()
        ]
        try:
            d = decide(checks, v, ctx.order, all_scores=self.all_scores)
            wanted = [t for t in self.tests if t not in thresholds and t in computed]
            extra, bounded = self._scored(wanted, scorer, v, box_xywh, image.shape, score)
        except InputError as exc:
            return Verdict(empty, -1, False, [str(exc)])
        nan = np.full(v, np.nan)
        scores = {t: d.scores.get(t, extra.get(t, nan)).tolist() for t in self.tests}
        reasons = [f"{t} {scores[t][d.best]:.3f} <= {thresholds[t]:g}" for t in d.failed]
        if not d.passed and ctx.notes:
            reasons += ctx.notes[:3]
        if self.keep_matches:
            m = ctx.matched
            best = m[d.best] if m else None  # (None: a viewpoint not matched)
            pair = (best.template_xy, best.crop_xy) if best is not None else None
            return Verdict(scores, d.best, d.passed, reasons, ctx.crop, pair, bounded=bounded)
        return Verdict(scores, d.best, d.passed, reasons, bounded=bounded)

    def _scored(self, wanted, scorer, v: int, box_xywh, shape, score: float):
        """``({test: [V] scores}, bounded)`` of the tests ``wanted`` on every viewpoint. In verdict
        mode the tests with an upper bound come last, and those the decision says need not be
        scored (its ``bounded``: none could change the verdict) report their bounds instead."""
        every = np.arange(v)
        ask = getattr(self.decision, "bounded", None)
        later = [t for t in wanted if self.checks[t].upper is not None]
        if self.all_scores or ask is None:
            later = []
        out = {t: scorer(t)(every) for t in wanted if t not in later}
        bounded = tuple(ask(box_xywh, shape, score, out)) if later else ()
        for t in later:
            out[t] = self.checks[t].upper(out) if t in bounded else scorer(t)(every)
        return out, bounded


class _ImageRun:
    """What a decision reads of one image (:class:`flowverify.verify.decisions.ImageRun`)."""

    def __init__(self, verifier: Verifier, image, detections: Detections, wanted: int | None):
        iou = verifier.config.check_settings("SimObj")["iou"]
        self.simobj = simobj_scores(detections, SimObjConfig(iou=iou))
        self.detections, self.wanted = detections, wanted
        self.all_scores, self.one_per_image = verifier.all_scores, verifier.config.one_per_image
        self.width = max((len(o.images) for o in verifier.objects.values()), default=0)
        self._verifier, self._image = verifier, image
        self.shape = image.shape

    def verify(self, i: int) -> Verdict:
        d = self.detections
        box, cat = d.boxes_xywh[i].tolist(), int(d.category_ids[i])
        return self._verifier._verify_one(
            self._image, box, cat, float(self.simobj[i]), float(d.scores[i])
        )

    def unverified(self, i: int) -> Verdict:
        d = self.detections
        return self._verifier._unverified(
            self._image, d.boxes_xywh[i].tolist(), int(d.category_ids[i])
        )
