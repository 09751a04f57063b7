"""Certified precision: acceptance rules whose precision is guaranteed at a stated confidence.

``rule`` defines the family of acceptance rules and their per-image outcomes, ``bounds`` the
p-values for a bounded mean, ``ltt`` Learn-then-Test calibration over the family, ``confidence``
a fitted probability of being correct with its calibration error.
"""

from flowverify.certify.ltt import Certificate, calibrate
from flowverify.certify.rule import AcceptanceFamily, apply_rule

__all__ = ["AcceptanceFamily", "Certificate", "apply_rule", "calibrate"]
