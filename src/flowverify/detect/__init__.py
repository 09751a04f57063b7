"""The one-shot detector: :mod:`flowverify.detect.api` (``Detector``), its training, batches and
the adapter to supervision."""

# The shipped weights a user gets without --weights: detector-s2 (detector-s1's heads fine-tuned on
# shifted training scenes) ranked better on the val splits that chose nothing (weights/MODEL_CARD.md).
DEFAULT_WEIGHTS = "detector-s2"
PER_OBJECT = 50  # boxes the detector keeps per object and image after the object's NMS
