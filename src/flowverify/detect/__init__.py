"""The one-shot detector: :mod:`flowverify.detect.api` (``Detector``), its training, batches and
the adapter to supervision."""

# The shipped weights a user gets without --weights: detector-s3 (detector-s2's heads with the box
# refiner, which refits every kept box from the object's stride-8 template similarity) ranked
# better on LM-O val and on every family's val split (weights/MODEL_CARD.md).
DEFAULT_WEIGHTS = "detector-s3"
# The scene passes a user gets without --scales (fractions of the 960-px scene). One pass at 1.2
# times the size: the best measured within the detector's time budget (1.5 times detector-s2's
# one pass; 1.2 costs 1.29 times the pass at 1.0). On LM-O val it raised mAP 0.284 -> 0.332 and
# the instances found among a photo's best 100 from 54.2 % to 60.1 %, eth80 and synthetic val
# by 0.012 and 0.004, and lowered both shifted val splits (by 0.010 and 0.027): the real photos
# decided. 1.25 and 1.5 ranked higher on LM-O val at 1.44 and 1.90 times the time; --scales 2 1
# at 4.2 (benchmarks/detector_recall.py; the model card).
SCENE_SCALES = (1.2,)
PER_OBJECT = 50  # boxes the detector keeps per object and image after the object's NMS
# The dtypes of the template-to-scene similarity products (detect.model.similarity_dtype): auto,
# bfloat16 where the CPU multiplies it natively, gave LM-O val and every family's val split mAP
# within 0.001 and recall within 0.003 of float32's at 0.79 times the detector's time (the model
# card).
PRECISIONS = ("auto", "float32", "bfloat16")
