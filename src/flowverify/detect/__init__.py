"""The one-shot detector: :mod:`flowverify.detect.api` (``Detector``), its training, batches and
the adapter to supervision."""

# The shipped weights a user gets without --weights: detector-s3 (detector-s2's heads with the box
# refiner, which refits every kept box from the object's stride-8 template similarity) ranked
# better on LM-O val and on every family's val split (weights/MODEL_CARD.md).
DEFAULT_WEIGHTS = "detector-s3"
# The scene passes a user gets without --scales (fractions of the 960-px scene). One pass: the
# best measured within the detector's time budget (1.5 times one pass). The scene at twice its
# size and then at its size (--scales 2 1) ranked better on LM-O val (mAP 0.144 -> 0.258) and
# eth80, the same on synthetic and worse on both shifted splits, at 4.8 times the time
# (benchmarks/detector_recall.py; the model card).
SCENE_SCALES = (1.0,)
PER_OBJECT = 50  # boxes the detector keeps per object and image after the object's NMS
# The dtypes of the template-to-scene similarity products (detect.model.similarity_dtype): auto,
# bfloat16 where the CPU multiplies it natively, gave LM-O val and every family's val split mAP
# within 0.001 and recall within 0.003 of float32's at 0.79 times the detector's time (the model
# card).
PRECISIONS = ("auto", "float32", "bfloat16")
