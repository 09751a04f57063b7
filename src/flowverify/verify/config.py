"""The verify settings: :class:`VerifyConfig`, with one explicit order of precedence.

A configuration names its **decision** (:mod:`flowverify.verify.decisions`: ``"paper"``, the
paper's pass rule over ``thresholds``; ``"relative-2026"``, the probability of relative
evidence), each decision's own settings (``decisions: {name: {...}}``), each check's own
settings (``checks: {name: {...}}``, over the check's ``default_conf``), the matcher's settings
(``weights``, ``refine_top_k``, ``rival_refine_top_k``, ``seed``) and the verifier's
(``one_per_image``, ``negative_rivals``).

**Precedence.** Settings are layers, each merged over the one below: the paper's
(``VerifyConfig()``) or the shipped ones (:meth:`VerifyConfig.shipped`), then a settings file
(``--config``), then the command-line options (``--weights``, ``--min-probability``).
``thresholds``, ``checks`` and ``decisions`` merge key by key; every other setting replaces.
Nothing is dropped silently: a layer that gives ``thresholds`` while the decision does not read
them, or settings of a decision other than the chosen one, is an error naming both settings.

**Deprecated flat keys** (read with a DeprecationWarning): ``simobj_iou`` (now
``checks.SimObj.iou``), ``rigidity_method``, ``rigidity_sample``, ``rigidity_threshold_px`` (now
``checks.FRigid.method``, ``.sample``, ``.threshold_px``), ``combiner`` (null: ``decision:
"paper"``; a name: ``decision: "relative-2026"`` with ``decisions.relative-2026.combiner``) and
``min_probability`` (now ``decisions.relative-2026.min_probability``).
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from types import MappingProxyType

from flowverify.errors import InputError
from flowverify.formats.atomic import read_json
from flowverify.formats.schema import int_value, real_value, str_value
from flowverify.match.matches import rivals_refine_fewer
from flowverify.verify.checks import all_checks
from flowverify.verify.decisions import decision_class

SHIPPED_CONFIG = "default_config.json"  # in verify/weights/, with the command that made it
OPERATING_POINT = "min_probability"  # the setting of a decision that gives a probability
MERGED = ("thresholds", "checks", "decisions")  # merged key by key; the others replace
# deprecated flat keys of the checks' settings: key -> (check, its setting)
FLAT_CHECK_KEYS = {
    "simobj_iou": ("SimObj", "iou"),
    "rigidity_method": ("FRigid", "method"),
    "rigidity_sample": ("FRigid", "sample"),
    "rigidity_threshold_px": ("FRigid", "threshold_px"),
}
RELATIVE = "relative-2026"


@dataclass(frozen=True)
class VerifyConfig:
    """Every verify setting (see the module's docs). ``VerifyConfig()`` is the paper's rule;
    :meth:`shipped` (what :class:`flowverify.verify.verifier.Verifier` and the commands use
    when given none) the measured default.

    ``thresholds``: the pass rule's threshold overrides by test (pass: strictly above; ``None``
    leaves a test out; unnamed tests keep their check's paper threshold, the checks beyond the
    paper have none); read by decisions that decide by thresholds (``paper``).
    ``refine_top_k``: how many of an object's viewpoints are refined to stride 4;
    ``rival_refine_top_k``: the same for the rivals' passes (None: ``refine_top_k``; 0: none;
    fewer than ``refine_top_k``: FRival compares both sides at the coarse level);
    ``viewpoint_top_k``: how many of the object's viewpoints are matched on a crop, those most
    like it before any decoder (:meth:`flowverify.match.api.FlowMatchNet.most_like`; the others
    score NaN, not matched; None: all; a matcher that cannot rank them matches all);
    ``rival_top_k``: the same for each rival's viewpoints;
    ``weights``: FlowMatchNet weights (None: the matcher's default); ``one_per_image``: of one
    object's accepted boxes in one image only the best stays accepted; ``negative_rivals``: 0,
    the negative objects compete with the positive ones for each object's rival places; n > 0,
    each object also gets its n most similar negatives (:mod:`flowverify.verify.rivals`).
    """

    decision: str = "paper"
    thresholds: dict[str, float | None] = field(default_factory=dict)
    decisions: dict[str, dict] = field(default_factory=dict)
    checks: dict[str, dict] = field(default_factory=dict)
    refine_top_k: int | None = None
    rival_refine_top_k: int | None = None
    viewpoint_top_k: int | None = None
    rival_top_k: int | None = None
    weights: str | None = None
    seed: int = 0
    one_per_image: bool = False
    negative_rivals: int = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self, path: str | None = None) -> None:
        """Refuse settings of the wrong type or out of range, in one line naming ``path`` (the
        settings file) when given; resolves and keeps each check's and the decision's settings."""
        decision_class(self.decision, path)
        for name in MERGED:
            if not isinstance(getattr(self, name), dict):
                raise InputError(f"verify setting {name!r} must be an object {{name: ...}}", path)
        known = all_checks()
        for section, what in ((self.thresholds, "thresholds"), (self.checks, "checks")):
            unknown = sorted(set(section) - set(known))
            if unknown:
                raise InputError(f"unknown tests {unknown} in {what}; known: {list(known)}", path)
        for test, value in self.thresholds.items():
            if value is not None:
                real_value(value, f"threshold of {test}", path, lo=0.0, hi=1.0)
        for name, section in self.checks.items():
            if not isinstance(section, dict):
                raise InputError(f"checks.{name} must be an object of settings", path)
        settings = {name: c.settings(self.checks.get(name), path) for name, c in known.items()}
        object.__setattr__(self, "_check_settings", MappingProxyType(settings))
        for name, section in self.decisions.items():
            decision_class(name, path)
            if not isinstance(section, dict):
                raise InputError(f"decisions.{name} must be an object of settings", path)
        cls = decision_class(self.decision)
        object.__setattr__(
            self, "_decision_settings", cls.settings(self.decisions.get(self.decision), path)
        )
        if self.refine_top_k is not None:
            int_value(self.refine_top_k, "'refine_top_k'", path, lo=1, hi=1024)
        if self.rival_refine_top_k is not None:
            int_value(self.rival_refine_top_k, "'rival_refine_top_k'", path, lo=0, hi=1024)
        for name in ("viewpoint_top_k", "rival_top_k"):
            if getattr(self, name) is not None:
                int_value(getattr(self, name), f"'{name}'", path, lo=1, hi=1024)
        if self.weights is not None:
            str_value(self.weights, "'weights'", path)
        int_value(self.seed, "'seed'", path, lo=0, hi=2**32 - 1)
        if not isinstance(self.one_per_image, bool):
            raise InputError("verify setting 'one_per_image' must be true or false", path)
        int_value(self.negative_rivals, "'negative_rivals'", path, lo=0, hi=16)

    @property
    def rivals_coarse(self) -> bool:
        """Whether FRival compares the object and its rivals at the coarse level (the rivals'
        passes refine fewer viewpoints, ``rival_refine_top_k``)."""
        return rivals_refine_fewer(self.refine_top_k, self.rival_refine_top_k)

    def check_settings(self, name: str) -> MappingProxyType:
        """Check ``name``'s settings: its ``default_conf`` with ``checks[name]`` over it."""
        return self._check_settings[name]

    def decision_settings(self) -> MappingProxyType:
        """The chosen decision's settings: its ``default_conf`` with ``decisions[decision]``."""
        return self._decision_settings

    def threshold(self, test: str) -> float | None:
        value = self.thresholds.get(test, all_checks()[test].threshold)
        return None if value is None else float(value)

    def to_dict(self) -> dict:
        """The settings as ``from_dict`` reads them back (the same configuration): thresholds
        only where the decision reads them, the chosen decision's settings only."""
        out = asdict(self)
        if not decision_class(self.decision).reads_thresholds:
            out.pop("thresholds")
        section = self.decisions.get(self.decision)
        out["decisions"] = {self.decision: dict(section)} if section else {}
        return out

    @classmethod
    def from_dict(
        cls, overrides: dict, base: VerifyConfig | None = None, path: str | None = None
    ) -> VerifyConfig:
        """The settings ``overrides`` (a layer, see the module's docs) over ``base`` (default:
        the paper's); ``path``: the settings file, named in errors."""
        if not isinstance(overrides, dict):
            raise InputError("verify settings must be a JSON object of settings", path)
        layer = _modern(overrides, path)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(layer) - known)
        if unknown:
            raise InputError(f"unknown verify settings {unknown}; known: {sorted(known)}", path)
        base = base or cls()
        values = {f.name: getattr(base, f.name) for f in fields(cls)}
        for name, value in layer.items():
            if name in MERGED and isinstance(value, dict):
                merged = dict(values[name])
                for key, sub in value.items():
                    nested = name != "thresholds" and isinstance(sub, dict)
                    merged[key] = {**merged.get(key, {}), **sub} if nested else sub
                value = merged
            values[name] = value
        try:
            config = cls(**values)
        except InputError as exc:
            raise InputError(exc.problem, path or exc.path, exc.entry) from None
        _refuse_conflicts(layer, config.decision, "decision" in layer, path)
        return config

    @classmethod
    def shipped(cls, matcher: str | None = None) -> VerifyConfig:
        """The default configuration (``verify/weights/default_config.json``, which names the
        command that made it) for ``matcher`` (None: FlowMatchNet): its ``config``; for the
        matchers it lists in ``pass_rule_matchers`` (those that do not score what the shipped
        decision reads), its ``pass_rule`` over that."""
        data = _shipped_file()
        config = cls.from_dict(data["config"])
        if matcher in data.get("pass_rule_matchers", ()):
            config = cls.from_dict(data["pass_rule"], config)
        return config

    @classmethod
    def shipped_pass_rule(cls) -> VerifyConfig:
        """The shipped configuration deciding by its pass rule (the ``pass_rule`` layer: the
        thresholds tuned with it), what the reports compare the shipped decision with."""
        data = _shipped_file()
        return cls.from_dict(data["pass_rule"], cls.from_dict(data["config"]))

    @classmethod
    def named(cls, name: str | None, matcher: str | None = None) -> VerifyConfig:
        """``None`` or "default": :meth:`shipped`; "paper": the paper's rule; "pass-rule":
        :meth:`shipped_pass_rule`; otherwise a JSON file of settings over the shipped ones (for
        ``matcher``)."""
        if name in (None, "default"):
            return cls.shipped(matcher)
        if name == "paper":
            return cls()
        if name == "pass-rule":
            return cls.shipped_pass_rule()
        data = read_json(name)
        if not isinstance(data, dict):
            raise InputError("a verify config must be a JSON object of settings", name)
        return cls.from_dict(data, cls.shipped(matcher), path=name)

    @classmethod
    def resolve(
        cls,
        name: str | None,
        weights: str | None = None,
        min_probability: float | None = None,
        matcher: str | None = None,
    ) -> VerifyConfig:
        """The settings of the command-line options: ``--config`` (:meth:`named`), then
        ``--weights`` and ``--min-probability`` over them (the latter needs a decision that gives
        a probability)."""
        config = cls.named(name, matcher)
        if weights:
            config = cls.from_dict({"weights": weights}, config)
        if min_probability is not None:
            config = config.at_operating_point(min_probability, "--min-probability")
        return config

    def at_operating_point(self, min_probability: float, what: str = "min_probability"):
        """These settings accepting above ``min_probability``; InputError when the decision
        gives no probability (``what`` names the option in the message)."""
        if OPERATING_POINT not in decision_class(self.decision).default_conf:
            raise InputError(
                f"{what} needs a decision that gives a probability: these settings decide by "
                f'{self.decision!r} (set "decision": "{RELATIVE}" in --config, or use the '
                "default)"
            )
        layer = {"decisions": {self.decision: {OPERATING_POINT: min_probability}}}
        return VerifyConfig.from_dict(layer, self)


def _shipped_file() -> dict:
    path = resources.files("flowverify.verify") / "weights" / SHIPPED_CONFIG
    return read_json(str(path))


def _modern(overrides: dict, path: str | None) -> dict:
    """``overrides`` with the deprecated flat keys moved to their sections (a warning each)."""
    layer = dict(overrides)
    old = [k for k in (*FLAT_CHECK_KEYS, "combiner", "min_probability") if k in layer]
    if not old:
        return layer
    where = f" in {path}" if path else ""
    for key in old:
        value = layer.pop(key)
        if key in FLAT_CHECK_KEYS:
            check, setting = FLAT_CHECK_KEYS[key]
            new = f"checks.{check}.{setting}"
            checks = dict(layer.get("checks") or {})
            checks[check] = {**checks.get(check, {}), setting: value}
            layer["checks"] = checks
        elif key == "combiner" and value is None:
            new = '"decision": "paper" (or --config pass-rule, the shipped thresholds)'
            _set_decision(layer, "paper", key, path)
        else:
            new = f"decisions.{RELATIVE}.{key}"
            if key == "combiner":
                _set_decision(layer, RELATIVE, key, path)
            decisions = dict(layer.get("decisions") or {})
            decisions[RELATIVE] = {**decisions.get(RELATIVE, {}), key: value}
            layer["decisions"] = decisions
        warnings.warn(
            f"verify setting {key!r}{where} is deprecated: use {new}", DeprecationWarning, 3
        )
    return layer


def _set_decision(layer: dict, decision: str, key: str, path: str | None) -> None:
    if "decision" in layer and layer["decision"] != decision:
        raise InputError(
            f"'{key}' asks for decision {decision!r} but 'decision' is {layer['decision']!r}", path
        )
    layer["decision"] = decision


def _refuse_conflicts(layer: dict, decision: str, named: bool, path: str | None) -> None:
    """A layer's settings that the decision would not read: an error naming both."""
    source = "this layer" if named else "the settings below it"
    if layer.get("thresholds") and not decision_class(decision).reads_thresholds:
        raise InputError(
            f"'thresholds' are given but 'decision' is {decision!r} (from {source}), which does "
            'not read them: add "decision": "paper" to decide by them, or leave them out',
            path,
        )
    for other in layer.get("decisions") or {}:
        if other != decision:
            raise InputError(
                f"'decisions.{other}' is given but 'decision' is {decision!r} (from {source}): "
                f'add "decision": "{other}", or leave its settings out',
                path,
            )
