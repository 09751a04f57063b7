"""FlowVerify: precise object instance detection by verifying a detector's boxes against templates.

Pipeline packages: ``formats`` (files in and out), ``match`` (FlowMatchNet and SIFT
correspondences), ``verify`` (tests, pass rule, re-ranking), ``evaluate`` (COCO figures,
threshold search, ablation), ``certify`` (certified precision). Importing the package does not
import torch; ``FlowMatchNet`` is loaded on first use.
"""

__version__ = "0.1.0"
__all__ = ["FlowMatchNet"]


def __getattr__(name: str):
    if name == "FlowMatchNet":
        from flowverify.match.api import FlowMatchNet

        return FlowMatchNet
    raise AttributeError(f"module 'flowverify' has no attribute {name!r}")
