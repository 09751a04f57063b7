"""The one-shot detector: :mod:`flowverify.detect.api` (``Detector``), its training, batches and
the adapter to supervision."""

# The shipped weights a user gets without --weights (detector-s2, fine-tuned on shifted scenes,
# is opt-in: the README's figures are measured on detector-s1's detections; weights/MODEL_CARD.md).
DEFAULT_WEIGHTS = "detector-s1"
PER_OBJECT = 50  # boxes the detector keeps per object and image after the object's NMS
