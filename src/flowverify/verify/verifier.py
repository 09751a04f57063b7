"""Verifying detections on images: FlowVerify (FlowMatchNet), SIFTVerify and XFeatVerify
(paper §4.1, Appendix D).

``Verifier(objects, matcher="flowmatchnet" | "sift" | "xfeat", config=...)``;
``verifier.verify(image, detections)`` takes the :class:`flowverify.formats.coco.Detections` of
one image and gives one :class:`Verdict` per detection: per-test scores per viewpoint, the best
viewpoint, the verdict and the reasons. A detection that cannot be verified (box outside the
image, unknown object, too few correspondences) gets ``passed=False`` and a reason, never an
exception. The checks, what they need and their default thresholds are declared in
:mod:`flowverify.verify.checks`; what each matcher provides in :mod:`flowverify.verify.registry`.
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path

import numpy as np

from flowverify.errors import InputError
from flowverify.formats.atomic import read_json
from flowverify.formats.coco import Detections
from flowverify.formats.schema import int_value, real_value, str_value
from flowverify.formats.templates import TemplateObject, load_templates
from flowverify.io import MIN_SIDE, read_image, read_mask
from flowverify.match.runtime import chosen
from flowverify.rule import Check, OnePerImage, best_first, decide
from flowverify.verify.checks import all_checks
from flowverify.verify.checks.spec import RIVALS
from flowverify.verify.context import EnrolledView, StageTimes, VerificationContext
from flowverify.verify.crop import CropError, check_box
from flowverify.verify.probability import SHIPPED_NAME, Combiner, best_viewpoint_scores
from flowverify.verify.registry import matcher_spec
from flowverify.verify.rigidity import METHODS, SAMPLES
from flowverify.verify.rivals import choose_rivals, descriptors
from flowverify.verify.simobj import SimObjConfig, simobj_scores

SHIPPED_CONFIG = "default_config.json"  # in verify/weights/, with the command that made it


@dataclass(frozen=True)
class VerifyConfig:
    """Threshold overrides by test name (pass: strictly above; ``None`` leaves a test out of the
    rule; the defaults are the paper's, declared by each check in :mod:`flowverify.verify.checks`,
    where the checks beyond the paper have none) and the methods' settings.

    ``VerifyConfig()`` is the paper's rule; :meth:`shipped` (what :class:`Verifier` and the CLI
    use when given none) the weights and thresholds tuned on the benchmark's val splits."""

    thresholds: dict[str, float | None] = field(default_factory=dict)
    simobj_iou: float = 0.5
    rigidity_method: str = "plain"
    rigidity_threshold_px: float = 2.0  # at 256-px crop resolution
    # FRigid's RANSAC (rigidity.py): "paper" (600 random points, 200 uniform 8-point draws) or
    # "guided" (256 stratified points, 32 confidence-guided draws, batched over viewpoints)
    rigidity_sample: str = "paper"
    refine_top_k: int | None = None
    # the rivals' passes (FRival's FSame of each rival viewpoint): how many of a rival's
    # viewpoints are refined; None: ``refine_top_k``; 0: none (their coarse level)
    rival_refine_top_k: int | None = None
    weights: str | None = None  # FlowMatchNet weights (name or file); None: the matcher's default
    seed: int = 0
    # of one object's passing detections in one image, only the detector's best stays passing
    # (rerank.one_per_image; beyond the paper, on in the shipped default)
    one_per_image: bool = False
    # the negative objects' share of the rivals (verify/rivals.py): 0, they compete with the
    # positive objects for each object's RIVALS places; n > 0, each object gets its RIVALS
    # rivals among the positive objects and its n most similar negatives besides
    negative_rivals: int = 0
    # the verification score (verify/probability.py): None, the pass rule of ``thresholds``
    # (score: the dense re-rank); "shipped" or a combiner file, the probability that a detection
    # is right (score), passed when above ``min_probability`` (None: the combiner's own
    # operating point), one instance per image by probability
    combiner: str | None = None
    min_probability: float | None = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self, path: str | None = None) -> None:
        """Refuse settings of the wrong type or out of range (one line naming ``path``, the
        settings file, when given): thresholds are null or numbers in [0, 1] (every score is),
        ``simobj_iou`` in (0, 1], ``rigidity_threshold_px`` in (0, 256] (crop pixels),
        ``refine_top_k`` null or 1..1024, ``rival_refine_top_k`` null or 0..1024, ``weights``
        null or a name, ``seed`` 0..2**32-1,
        ``one_per_image`` a boolean, ``negative_rivals`` 0..16, ``combiner`` null or a name,
        ``min_probability`` null or in [0, 1]."""
        if not isinstance(self.thresholds, dict):
            raise InputError("verify setting 'thresholds' must be an object {test: value}", path)
        known = all_checks()
        unknown = sorted(set(self.thresholds) - set(known))
        if unknown:
            raise InputError(f"unknown tests {unknown} in thresholds; known: {list(known)}", path)
        for test, value in self.thresholds.items():
            if value is not None:
                real_value(value, f"threshold of {test}", path, lo=0.0, hi=1.0)
        real_value(self.simobj_iou, "'simobj_iou'", path, lo=1e-9, hi=1.0)
        if not isinstance(self.rigidity_method, str) or self.rigidity_method not in METHODS:
            raise InputError(
                f"unknown rigidity_method {self.rigidity_method!r:.40}: use {METHODS}", path
            )
        if not isinstance(self.rigidity_sample, str) or self.rigidity_sample not in SAMPLES:
            raise InputError(
                f"unknown rigidity_sample {self.rigidity_sample!r:.40}: use {SAMPLES}", path
            )
        real_value(self.rigidity_threshold_px, "'rigidity_threshold_px'", path, lo=1e-6, hi=256)
        if self.refine_top_k is not None:
            int_value(self.refine_top_k, "'refine_top_k'", path, lo=1, hi=1024)
        if self.rival_refine_top_k is not None:
            int_value(self.rival_refine_top_k, "'rival_refine_top_k'", path, lo=0, hi=1024)
        if self.weights is not None:
            str_value(self.weights, "'weights'", path)
        int_value(self.seed, "'seed'", path, lo=0, hi=2**32 - 1)
        if not isinstance(self.one_per_image, bool):
            raise InputError("verify setting 'one_per_image' must be true or false", path)
        int_value(self.negative_rivals, "'negative_rivals'", path, lo=0, hi=16)
        if self.combiner is not None:
            str_value(self.combiner, "'combiner'", path)
        if self.min_probability is not None:
            real_value(self.min_probability, "'min_probability'", path, lo=0.0, hi=1.0)

    @classmethod
    def from_dict(
        cls, overrides: dict, base: VerifyConfig | None = None, path: str | None = None
    ) -> VerifyConfig:
        """Settings over ``base`` (default: the paper's); thresholds are merged by test, and
        settings that give ``thresholds`` but no ``combiner`` are a pass rule (the combiner
        off). ``path``: the settings file, named in errors."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise InputError(f"unknown verify settings {unknown}; known: {sorted(known)}", path)
        base = base or cls()
        overrides = dict(overrides)
        if "thresholds" in overrides:
            overrides.setdefault("combiner", None)
            if not isinstance(overrides["thresholds"], dict):
                raise InputError(
                    "verify setting 'thresholds' must be an object {test: value}", path
                )
            overrides["thresholds"] = {**base.thresholds, **overrides["thresholds"]}
        config = object.__new__(cls)  # checked with the file's name before it is built
        for f in fields(cls):
            object.__setattr__(config, f.name, overrides.get(f.name, getattr(base, f.name)))
        config.validate(path)
        return replace(base, **overrides)

    @classmethod
    def shipped(cls) -> VerifyConfig:
        """The default configuration: weights and thresholds tuned on the benchmark's val splits
        (``verify/weights/default_config.json``, which names the command that made it)."""
        path = resources.files("flowverify.verify") / "weights" / SHIPPED_CONFIG
        return cls.from_dict(read_json(str(path))["config"])

    @classmethod
    def named(cls, name: str | None) -> VerifyConfig:
        """``None`` or "default": :meth:`shipped`; "paper": the paper's rule; otherwise a JSON file
        of settings over the shipped ones."""
        if name in (None, "default"):
            return cls.shipped()
        if name == "paper":
            return cls()
        data = read_json(name)
        if not isinstance(data, dict):
            raise InputError("a verify config must be a JSON object of settings", name)
        return cls.from_dict(data, cls.shipped(), path=name)

    @classmethod
    def resolve(
        cls, name: str | None, weights: str | None = None, min_probability: float | None = None
    ) -> VerifyConfig:
        """The settings of the command-line options: ``--config`` (:meth:`named`), then
        ``--weights`` and ``--min-probability`` over them (the latter needs a combiner)."""
        config = cls.named(name)
        if weights:
            config = cls.from_dict({"weights": weights}, config)
        if min_probability is not None:
            if config.combiner is None:
                raise InputError(
                    "--min-probability needs a verification probability: these settings use "
                    "the pass rule of thresholds (set 'combiner' in --config, or use the default)"
                )
            config = cls.from_dict({"min_probability": min_probability}, config)
        return config

    def combiner_model(self):
        """The :class:`flowverify.verify.probability.Combiner` of ``combiner`` (None: the pass
        rule), at the operating point ``min_probability`` when set."""
        if self.combiner is None:
            return None
        if self.combiner == SHIPPED_NAME:
            model = Combiner.shipped()
        else:
            model = Combiner.from_json(read_json(self.combiner), self.combiner)
        return model.with_operating_point(self.min_probability)

    def threshold(self, test: str) -> float | None:
        value = self.thresholds.get(test, all_checks()[test].threshold)
        return None if value is None else float(value)


@dataclass
class Verdict:
    """One detection's verification: ``scores {test: [V floats]}``, best viewpoint, verdict, reasons."""

    scores: dict[str, list[float]]
    best_viewpoint: int
    passed: bool
    reasons: list[str] = field(default_factory=list)
    # with Verifier(keep_matches=True): the crop and the best viewpoint's correspondences
    crop: np.ndarray | None = None
    matches: tuple[np.ndarray, np.ndarray] | None = None
    # with a combiner (VerifyConfig.combiner): the probability that the detection is right
    probability: float | None = None

    @property
    def verified(self) -> bool:
        """Whether the tests could run (False: box outside or too small for its image, unknown
        object, unreadable image; the reason says which). Failing them is not this: "0 of N
        pass" among verified detections is a result, "none could be verified" is not."""
        return self.best_viewpoint >= 0 or any(len(row) for row in self.scores.values())


@dataclass
class EnrolledObject:
    """An object's template viewpoints in memory: RGB images and boolean masks; ``negative``:
    a distractor the user enrolled as "not this one" (a rival of the positive objects, never
    detected nor accepted)."""

    category_id: int
    name: str
    images: list[np.ndarray]
    masks: list[np.ndarray]
    negative: bool = False


def _one_instance(cat: int, box, by: str = "higher-scored") -> str:
    """Why a detection is not accepted though another box of its object is (one per image)."""
    where = "x {:.0f}, y {:.0f}, w {:.0f}, h {:.0f}".format(*box)
    return f"one instance per image: object {cat} is accepted at a {by} box ({where})"


def viewpoint_subset(available: int, wanted: int | None) -> list[int]:
    """Indices of ``wanted`` equally spaced viewpoints out of ``available`` (all when None or
    not fewer)."""
    if not wanted or wanted >= available:
        return list(range(available))
    return np.unique(
        np.round(np.linspace(0, available, wanted, endpoint=False)).astype(int)
    ).tolist()


def check_viewpoints(objects: list[TemplateObject], wanted: int | None, path: str) -> None:
    """Refuse ``--viewpoints`` outside 1 .. the fewest viewpoints an object of ``path`` has (the
    subset would silently be all of them, while the run records the number asked for)."""
    if wanted is None or not objects:
        return
    fewest = min(objects, key=lambda o: o.num_viewpoints)
    if not 1 <= wanted <= fewest.num_viewpoints:
        raise InputError(
            f"--viewpoints must be in 1..{fewest.num_viewpoints} (object {fewest.category_id} "
            f"has {fewest.num_viewpoints}), got {wanted}",
            path,
        )


def load_objects(
    objects: list[TemplateObject] | str | os.PathLike,
    root: str | os.PathLike | None = None,
    viewpoints: int | None = None,
) -> dict[int, EnrolledObject]:
    """Read every object's template images and masks (paths relative to ``root``); with
    ``viewpoints``, keep that many equally spaced viewpoints. ``objects`` is a template list
    read by :func:`flowverify.formats.load_templates`, or the path of one (``OBJECTS.json``, as
    ``enroll`` writes it), whose paths are then relative to its folder unless ``root`` is given."""
    if isinstance(objects, str | os.PathLike):
        root = Path(objects).parent if root is None else root
        objects = load_templates(objects)
    if root is None:
        raise InputError("load_objects: a template list needs the root its paths are relative to")
    out = {}
    for obj in objects:
        idx = viewpoint_subset(obj.num_viewpoints, viewpoints)
        images, masks = [], []
        for i in idx:
            images.append(read_image(Path(root) / obj.image_files[i]))
            m = read_mask(Path(root) / obj.mask_files[i])
            if m is None:
                raise InputError(
                    f"object {obj.category_id} ({obj.category_name}): cannot read mask",
                    str(Path(root) / obj.mask_files[i]),
                )
            if m.shape != images[-1].shape[:2] or not (m > 0).any():
                raise InputError(
                    f"object {obj.category_id}: mask is empty or not the size of its image",
                    obj.mask_files[i],
                )
            if min(m.shape[:2]) < MIN_SIDE:
                raise InputError(
                    f"object {obj.category_id}: template smaller than {MIN_SIDE} x {MIN_SIDE} pixels",
                    obj.image_files[i],
                )
            masks.append(m > 0)
        out[obj.category_id] = EnrolledObject(
            obj.category_id, obj.category_name, images, masks, obj.negative
        )
    return out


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
        """``config`` None: :meth:`VerifyConfig.shipped`; ``weights`` None: ``config.weights``,
        else the matcher's default; ``runtime``: where FlowMatchNet runs, "torch", "onnx" or
        "openvino" (None: :func:`flowverify.match.runtime.resolve`'s default).

        ``all_scores``: score mode, every test of every viewpoint (what tune, ablate and the
        experiment stages need); otherwise verdict mode, which stops once the pass rule is
        decided and computes only the tests with a threshold (same verdicts, see
        :mod:`flowverify.rule`; scores not computed are NaN in ``Verdict.scores``)."""
        spec = matcher_spec(matcher)
        if weights is not None and spec.default_weights is None:
            raise InputError(f"the {matcher} matcher takes no weights, got {weights!r}")
        config = VerifyConfig.shipped() if config is None else config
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
        for test in spec.checks(True):
            if test not in self.tests and config.threshold(test) is not None:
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
        """The decision of ``config``: the pass rule (:attr:`thresholds`, the tests with a
        threshold) or, with a combiner, its probability (:attr:`combiner`; no thresholds)."""
        self.config = config
        self.combiner = config.combiner_model()
        missing = [t for t in self.combiner.checks if t not in self.tests] if self.combiner else []
        if missing and config.combiner == SHIPPED_NAME and config.min_probability is None:
            # the shipped probability is FlowVerify's (with a head): other matchers and
            # weights keep the pass rule of thresholds
            self.combiner = None
        elif missing:
            raise InputError(
                f"the verification probability reads {missing}, which the {self.matcher} "
                f"matcher with these weights does not score (it scores {list(self.tests)})"
            )
        if self.combiner is not None:
            self.thresholds = {}
        else:
            self.thresholds = {t: x for t in self.tests if (x := config.threshold(t)) is not None}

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
        return self.combiner.checks if self.combiner is not None else tuple(self.thresholds)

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
        simobj = simobj_scores(detections, SimObjConfig(iou=self.config.simobj_iou))
        cats, boxes = detections.category_ids, detections.boxes_xywh
        scores = detections.scores
        if self.combiner is not None:  # (every detection: its features compare it with the rest)
            return self._probabilities(image, detections, simobj)
        unique = self.config.one_per_image
        # one instance per image (flowverify.rule.OnePerImage): best-scored first; once an object
        # is accepted in this image its other detections are not (score mode verifies them and
        # demotes them; verdict mode does not verify them at all: their scores stay NaN, as every
        # score verdict mode skips; the same verdicts)
        order = best_first(scores) if unique else range(len(cats))
        if wanted is not None and unique:  # what its verdict depends on: its object's best boxes
            same = [j for j in order if cats[j] == cats[wanted]]
            order = same[: same.index(wanted) + 1]
        elif wanted is not None:
            order = [wanted]
        verdicts: dict[int, Verdict] = {}
        first = OnePerImage()
        for i in order:
            cat = int(cats[i])
            holder = first.holder(cat) if unique else None
            taken = holder is not None
            if taken and wanted is not None and i != wanted:
                continue  # (its object is accepted already: only the wanted verdict matters)
            if taken and not self.all_scores:
                verdicts[i] = self._unverified(image, boxes[i].tolist(), cat)
                if verdicts[i].reasons:  # a bad box says so, as score mode's verdict does
                    continue
            else:
                verdicts[i] = self._verify_one(
                    image, boxes[i].tolist(), cat, float(simobj[i]), float(scores[i])
                )
            if taken and (verdicts[i].passed or not self.all_scores):
                verdicts[i].passed = False
                verdicts[i].reasons.append(_one_instance(cat, boxes[holder]))
            elif verdicts[i].passed and unique:
                first.claim(cat, int(i))
        return verdicts

    def _probabilities(self, image: np.ndarray, detections: Detections, simobj) -> dict:
        """Every detection's verdict by the combiner: its checks on every viewpoint, the
        probability from the image's detections together, passed above the operating point,
        one instance per image by probability (when ``one_per_image``)."""
        cats, boxes, scores = detections.category_ids, detections.boxes_xywh, detections.scores
        verdicts = [
            self._verify_one(image, boxes[i].tolist(), int(cats[i]), float(simobj[i]), score)
            for i, score in enumerate(scores.tolist())
        ]
        model = self.combiner
        width = max(len(v.images) for v in self.objects.values())
        tables = {
            t: np.array([(v.scores[t] + [np.nan] * width)[:width] for v in verdicts])
            for t in model.checks
        }
        best = best_viewpoint_scores(tables)
        p = model.score(best, scores, detections.image_ids, cats)
        first = OnePerImage()
        for i in np.lexsort((-scores, -p)):  # (by probability; ties: the detector's score)
            v = verdicts[i]
            v.probability = float(p[i]) if v.verified else 0.0
            if not v.verified:
                continue
            lead = tables[model.checks[0]][i] if model.checks else np.zeros(1)
            v.best_viewpoint = int(np.nanargmax(lead)) if np.isfinite(lead).any() else 0
            v.passed = bool(p[i] > model.min_probability)
            if not v.passed:
                v.reasons = [f"probability {p[i]:.3f} <= {model.min_probability:g}", *v.reasons]
            elif self.config.one_per_image and not first.claim(int(cats[i]), int(i)):
                v.passed = False
                holder = boxes[first.holder(int(cats[i]))]
                v.reasons.append(_one_instance(int(cats[i]), holder, "more probable"))
        return dict(enumerate(verdicts))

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
            )
        except CropError as exc:
            return Verdict(empty, -1, False, [str(exc)])
        v = len(ctx.views)

        def scorer(test: str):
            return lambda idx: ctx.score(self.checks[test], idx)

        checks = [
            Check(t, thr, self.checks[t].cost, scorer(t), self.checks[t].batch)
            for t, thr in self.thresholds.items()
        ]
        try:
            d = decide(checks, v, ctx.order, all_scores=self.all_scores)
            # the tests outside the rule: every one for tune / ablate, the combiner's for its
            # probability, none in verdict mode
            every, computed = np.arange(v), self._computed()
            extra = {
                t: scorer(t)(every) if t in computed else np.full(v, np.nan)
                for t in self.tests
                if t not in self.thresholds
            }
        except InputError as exc:
            return Verdict(empty, -1, False, [str(exc)])
        scores = {t: (d.scores[t] if t in d.scores else extra[t]).tolist() for t in self.tests}
        reasons = [f"{t} {scores[t][d.best]:.3f} <= {self.thresholds[t]:g}" for t in d.failed]
        if not d.passed and ctx.notes:
            reasons += ctx.notes[:3]
        if self.keep_matches:
            m = ctx.matched
            pair = (m[d.best].template_xy, m[d.best].crop_xy) if m else None
            return Verdict(scores, d.best, d.passed, reasons, ctx.crop, pair)
        return Verdict(scores, d.best, d.passed, reasons)
