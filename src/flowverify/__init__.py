"""FlowVerify: precise object instance detection by verifying a detector's boxes against templates.

Pipeline packages: ``formats`` (files in and out), ``verify`` (tests, pass rule, re-ranking),
``evaluate`` (COCO figures, threshold search, ablation). Importing the package does not import
torch.
"""

__version__ = "0.1.0"
