"""``absolute-2026``: the probability that a detection is right from its own evidence and the
enrolled gallery only, never from the other boxes the caller passed.

Its combiner (:mod:`flowverify.verify.probability`) reads raw features of the box itself: the
checks' best-viewpoint scores (FRival already compares the object's templates with its
look-alikes' on the same crop: the gallery is the reference) and the detector's score. No
feature is relative to the image's other detections (a combiner with one is refused), so a box
alone in its photo gets the probability it gets among a thousand, and adding or removing boxes
(its own shifted copies included) moves nothing. De-duplication is a separate step: with
``one_per_image``, a second passing box of an object is marked a duplicate of its most
probable one (its probability unchanged), never refused for its evidence.

**Boxes and claims.** A box that covers (nearly) its whole photo, at least :data:`CLAIM_COVER`
of its width and of its height, is a *claim* about the photo ("this photo shows X"): where the
object lies in it is not asked, so it is judged by the claims' combiner, which reads no box-fit
evidence (FFit, FRec, FPrec); every other box by the boxes' combiner.

Settings: ``combiner`` and ``claim_combiner``, "shipped" (``verify/weights/absolute.json`` and
``absolute_claims.json``, which name the data they were fitted on) or combiner files;
``min_probability``, null (each combiner's own operating point) or in [0, 1], for both.
"""

from __future__ import annotations

from types import MappingProxyType

from flowverify.errors import InputError
from flowverify.formats.schema import str_value
from flowverify.verify.decisions import ImageRun
from flowverify.verify.decisions.relative import Relative
from flowverify.verify.probability import SHIPPED_NAME, Combiner

ABSOLUTE, CLAIMS = "absolute.json", "absolute_claims.json"
CLAIM_COVER = 0.9  # of the photo's width and height: a box this large is a claim about it
BOX_FIT = ("FFit", "FRec", "FPrec")  # what a claim is not asked


class Absolute(Relative):
    name = "absolute-2026"
    shipped_file = ABSOLUTE
    marks_duplicates = True
    default_conf = MappingProxyType(
        {"combiner": SHIPPED_NAME, "claim_combiner": SHIPPED_NAME, "min_probability": None}
    )

    @classmethod
    def validate(cls, conf, path=None) -> None:
        super().validate(conf, path)
        str_value(conf["claim_combiner"], f"{cls.name} 'claim_combiner'", path)

    @classmethod
    def claim_model(cls, name: str) -> Combiner:
        """The claims' combiner ``name``: "shipped" (``absolute_claims.json``) or a file."""
        if name == SHIPPED_NAME:
            return Combiner.shipped(CLAIMS)
        return cls.model(name)

    @staticmethod
    def second_box(cat: int, holder) -> str:
        where = "x {:.0f}, y {:.0f}, w {:.0f}, h {:.0f}".format(*holder)
        return f"duplicate: object {cat} is accepted at a more probable box ({where})"

    def __init__(self, config, tests) -> None:
        super().__init__(config, tests)
        conf = config.decision_settings()
        claims = self.claim_model(conf["claim_combiner"])
        self.claims = claims.with_operating_point(conf["min_probability"])
        for model in (self.combiner, self.claims):
            if model.relative:
                raise InputError(
                    f"decision {self.name!r} reads no feature relative to the other "
                    f"detections; a combiner reads {list(model.names)}"
                )
        if set(BOX_FIT) & set(self.claims.names):
            raise InputError(f"the claims' combiner reads box fit {list(self.claims.names)}")
        missing = [t for t in self.claims.checks if t not in tests]
        if missing:
            raise InputError(f"decision {self.name!r} reads {missing}, which is not scored")
        self.reads = tuple(dict.fromkeys([*self.combiner.checks, *self.claims.checks]))

    def models(self, run: ImageRun) -> list[Combiner]:
        """The claims' combiner for a box over the whole photo, the boxes' for the others."""
        boxes = run.detections.boxes_xywh
        return [self.claims if is_claim(b, run.shape) else self.combiner for b in boxes]

    def reads_for(self, box_xywh, shape) -> tuple[str, ...]:
        """A claim's combiner's checks, or the boxes' (the other's are not computed)."""
        return (self.claims if is_claim(box_xywh, shape) else self.combiner).checks


def is_claim(box_xywh, shape) -> bool:
    """Whether a box covers its photo (of ``shape``) enough to be a claim about it."""
    h, w = shape[:2]
    return bool(box_xywh[2] >= CLAIM_COVER * w and box_xywh[3] >= CLAIM_COVER * h)


DECISION = Absolute
