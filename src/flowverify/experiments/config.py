"""What determines an experiment run (``flowverify demo`` / ``flowverify experiment``)."""

from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, field, fields

from flowverify.detect import DEFAULT_WEIGHTS, PRECISIONS
from flowverify.errors import InputError
from flowverify.formats.atomic import read_json
from flowverify.formats.schema import bool_value, int_value, real_value, str_value
from flowverify.scenes.family import FAMILIES
from flowverify.verify.checks import all_checks
from flowverify.verify.config import VerifyConfig
from flowverify.verify.probability import Combiner, feature_source
from flowverify.verify.registry import verifier_tests

PRESETS = ("tiny", "small", "full")
SHIFTS = (None, "realistic", "both")
# the shipped verification probability's features (verify/weights/probability.json)
COMBINER_FEATURES = Combiner.shipped().names


@dataclass(frozen=True)
class ExperimentConfig:
    """Every setting of a run; the defaults are the demo's.

    ``top_k``: detections per image handed to the verifiers (all three rows of Table 1 are
    measured on the same detections). ``flow_weights``: FlowMatchNet weights per family; one set
    for both, ``flowmatchnet-s2c`` (the best flow on real photos, and the weights the FSame head
    and the shipped thresholds belong to). ``grids``: the threshold grid of each test for
    ``tune`` on val (objective mAP); each check declares its own (:mod:`flowverify.verify.checks`)
    and a settings file's grids replace those of the tests it names. FlowVerify+ searches them by
    coordinate ascent. ``shift``: None, the families as they are; ``"realistic"``, their
    shifted variants (:mod:`flowverify.scenes.shifts`); ``"both"``, both (the demo's: the
    transfer tables then measure every choice on shifted and unshifted test splits).
    ``combiner_features``: the verification probability's features
    (:mod:`flowverify.verify.probability`), fitted on the val split of ``combiner_source``
    (a family's label: ``eth80-shifted`` is eth80's shifted variant) for ``OUT/probability.json``.
    ``detector_precision``: the detector's similarity products (``"auto"``: bfloat16 where the
    CPU multiplies it natively, so the detections, and every table after them, depend on the
    CPU; ``"float32"``: the same detections on every CPU).
    """

    preset: str = "small"
    shift: str | None = None
    families: tuple[str, ...] = FAMILIES
    seed: int = 0
    top_k: int = 10
    detector_weights: str = DEFAULT_WEIGHTS
    detector_precision: str = "auto"  # the detector's similarity products (Detector's precision)
    flow_weights: dict = field(
        default_factory=lambda: {"synthetic": "flowmatchnet-s2c", "eth80": "flowmatchnet-s2c"}
    )
    refine_top_k: int | None = field(default_factory=lambda: VerifyConfig.shipped().refine_top_k)
    rival_refine_top_k: int | None = None
    viewpoint_top_k: int | None = None
    rival_top_k: int | None = None
    viewpoints: tuple[int, ...] = (3, 6, 9, 12, 15)
    timing_detections: int = 24
    jobs: int = 2
    grids: dict = field(default_factory=lambda: {n: c.grid for n, c in all_checks().items()})
    panels: int = 4
    xfeat: bool = True  # add XFeatVerify when the optional extra is installed
    combiner_features: tuple[str, ...] = COMBINER_FEATURES
    combiner_source: str = "eth80-shifted"
    # the real photos' section: LM-O's test half at this many boxes per photo (None: left out)
    real_top_k: int | None = 10

    def __post_init__(self):
        self.validate()

    def validate(self, path: str | None = None) -> None:
        """Refuse settings of the wrong type or out of range, naming ``path`` (the settings
        file) when given."""
        if not isinstance(self.preset, str) or self.preset not in PRESETS:
            raise InputError(f"unknown preset {self.preset!r:.40}: {PRESETS}", path)
        families = self.families if isinstance(self.families, tuple) else ()
        bad = [f for f in families if not isinstance(f, str) or f not in FAMILIES]
        if bad or not families or len(set(families)) != len(families):
            raise InputError(
                f"families must be distinct, among {FAMILIES}, got {self.families!r:.60}", path
            )
        if self.shift not in SHIFTS:
            raise InputError(
                f"'shift' must be null, 'realistic' or 'both', got {self.shift!r:.40}", path
            )
        if not isinstance(self.combiner_features, tuple) or not self.combiner_features:
            raise InputError("'combiner_features' must be a non-empty list of features", path)
        for name in self.combiner_features:
            str_value(name, "each of 'combiner_features'", path)
            feature_source(name)
        str_value(self.combiner_source, "'combiner_source'", path)
        if self.real_top_k is not None:
            int_value(self.real_top_k, "'real_top_k'", path, lo=1, hi=1000)
        int_value(self.seed, "'seed'", path, lo=0, hi=2**32 - 1)
        int_value(self.top_k, "'top_k'", path, lo=1, hi=10_000)
        str_value(self.detector_weights, "'detector_weights'", path)
        if (
            not isinstance(self.detector_precision, str)
            or self.detector_precision not in PRECISIONS
        ):
            raise InputError(
                f"'detector_precision' must be one of {PRECISIONS}, "
                f"got {self.detector_precision!r:.40}",
                path,
            )
        if not isinstance(self.flow_weights, dict):
            raise InputError("'flow_weights' must be an object {family: weights}", path)
        for family, weights in self.flow_weights.items():
            str_value(weights, f"'flow_weights.{family}'", path)
        if self.refine_top_k is not None:
            int_value(self.refine_top_k, "'refine_top_k'", path, lo=1, hi=1024)
        if self.rival_refine_top_k is not None:
            int_value(self.rival_refine_top_k, "'rival_refine_top_k'", path, lo=0, hi=1024)
        for name in ("viewpoint_top_k", "rival_top_k"):
            if getattr(self, name) is not None:
                int_value(getattr(self, name), f"'{name}'", path, lo=1, hi=1024)
        if not isinstance(self.viewpoints, tuple) or not self.viewpoints:
            raise InputError("'viewpoints' must be a non-empty list of counts", path)
        for v in self.viewpoints:
            int_value(v, "each of 'viewpoints'", path, lo=1, hi=1024)
        int_value(self.timing_detections, "'timing_detections'", path, lo=1, hi=10**6)
        int_value(self.jobs, "'jobs'", path, lo=1, hi=256)
        int_value(self.panels, "'panels'", path, lo=0, hi=1000)
        bool_value(self.xfeat, "'xfeat'", path)
        if not isinstance(self.grids, dict):
            raise InputError("'grids' must be an object {test: [thresholds]}", path)
        for test, grid in self.grids.items():
            if test not in all_checks():
                raise InputError(
                    f"unknown test {test!r:.40} in 'grids'; known: {list(all_checks())}", path
                )
            if not isinstance(grid, list | tuple) or not grid:
                raise InputError(f"'grids.{test}' must be a non-empty list of thresholds", path)
            for value in grid:
                real_value(value, f"a threshold in 'grids.{test}'", path, lo=0.0, hi=1.0)

    def shifts(self) -> tuple[str | None, ...]:
        """The variants this run measures: unshifted (None) and / or ``"realistic"``."""
        return (None, "realistic") if self.shift == "both" else (self.shift,)

    def plus_grids(self) -> dict:
        """FlowVerify+'s grids: every FlowVerify test, the paper's and those beyond it."""
        return {t: self.grids[t] for t in verifier_tests("flowmatchnet") if t in self.grids}

    @classmethod
    def for_preset(cls, preset: str, **overrides) -> ExperimentConfig:
        """The demo's settings: ``tiny`` is the quick look (5 detections per image, 3 / 9 / 15
        viewpoints, a small timing sample), the others use the defaults."""
        if preset == "tiny":
            light = {"top_k": 5, "viewpoints": (3, 9, 15), "timing_detections": 8, "panels": 2}
            overrides = {**light, **overrides}
        return cls(preset=preset, **overrides)

    @classmethod
    def from_file(cls, path: str) -> ExperimentConfig:
        """A JSON object of settings over the defaults (unknown keys are refused)."""
        data = read_json(path)
        if not isinstance(data, dict):
            raise InputError("an experiment config must be a JSON object", path)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"unknown settings {unknown}; known: {sorted(known)}", path)
        if isinstance(data.get("grids"), dict):  # over the checks' own grids
            data["grids"] = {**cls().grids, **data["grids"]}
        for key in ("families", "viewpoints", "combiner_features"):
            if key in data:
                if not isinstance(data[key], list):
                    raise InputError(f"'{key}' must be a list, got {data[key]!r:.40}", path)
                data[key] = tuple(data[key])
        config = object.__new__(cls)  # checked with the file's name before it is built
        for f in fields(cls):
            default = f.default_factory() if f.default_factory is not MISSING else f.default
            object.__setattr__(config, f.name, data.get(f.name, default))
        config.validate(path)
        return cls(**data)

    def to_json(self) -> dict:
        return asdict(self)
