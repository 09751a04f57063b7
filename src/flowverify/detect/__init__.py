"""The one-shot detector: :mod:`flowverify.detect.api` (``Detector``), its training, batches and
the adapter to supervision."""

# The shipped weights a user gets without --weights: detector-s2, fine-tuned on shifted and
# unshifted training scenes (the detector's model card, weights/MODEL_CARD.md).
DEFAULT_WEIGHTS = "detector-s2"
