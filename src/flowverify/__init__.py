"""FlowVerify: precise object instance detection by verifying a detector's boxes against templates.

The names a user needs are importable from here (``from flowverify import Detector, Verifier,
enroll, load_objects, read_image``); each is imported from its module on first use, so
``import flowverify`` imports neither torch nor OpenCV. Pipeline packages: ``formats`` (files in
and out), ``detect`` (the one-shot detector), ``match`` (FlowMatchNet and SIFT correspondences),
``verify`` (tests, pass rule, re-ranking), ``evaluate`` (COCO figures, threshold search,
ablation), ``certify`` (certified precision).
"""

from importlib import import_module

__version__ = "0.1.0"

# public name -> the module that defines it
_LAZY = {
    "enroll": "flowverify.verify.enroll",
    "load_objects": "flowverify.verify.objects",
    "Verifier": "flowverify.verify.verifier",
    "VerifyConfig": "flowverify.verify.config",
    "Verdict": "flowverify.verify.verdict",
    "Detector": "flowverify.detect.api",
    "FlowMatchNet": "flowverify.match.api",
    "Detections": "flowverify.formats.coco",
    "load_detections": "flowverify.formats.coco",
    "load_ground_truth": "flowverify.formats.coco",
    "load_templates": "flowverify.formats.templates",
    "write_json_atomic": "flowverify.formats.atomic",
    "read_image": "flowverify.io",
    "InputError": "flowverify.errors",
}
__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(import_module(_LAZY[name]), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module 'flowverify' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])
