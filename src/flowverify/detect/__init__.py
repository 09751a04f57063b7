"""The one-shot detector: :mod:`flowverify.detect.api` (``Detector``), its training, batches and
the adapter to supervision."""

# The shipped weights a user gets without --weights: detector-s3 (detector-s2's heads with the box
# refiner, which refits every kept box from the object's stride-8 template similarity) ranked
# better on LM-O val and on every family's val split (weights/MODEL_CARD.md).
DEFAULT_WEIGHTS = "detector-s3"
# The scene passes a user gets without --scales (fractions of the 960-px scene). One pass at 1.25
# times the size: the best measured on LM-O val within the detector's time budget (1.5 times
# detector-s2's one pass; 1.25 costs 1.40 times it since the refiner computes only the stride-8
# cells its samples read). Against 1.2 (the default before) on LM-O val it raised mAP 0.332 ->
# 0.352 and the instances found among a photo's best 100 from 60.1 % to 63.6 %, eth80,
# synthetic and synthetic-shifted val by 0.015, 0.004 and 0.014, and lowered eth80-shifted val
# by 0.007. 1.3 ranked lower on LM-O val (0.340) at 1.49 times; 1.5 higher at about 1.9 times;
# --scales 2 1 at 4.2 (benchmarks/detector_recall.py; the model card).
SCENE_SCALES = (1.25,)
PER_OBJECT = 50  # boxes the detector keeps per object and image after the object's NMS
# The dtypes of the template-to-scene similarity products (detect.model.similarity_dtype): auto,
# bfloat16 where the CPU multiplies it natively, gave LM-O val and every family's val split mAP
# within 0.001 and recall within 0.003 of float32's at 0.79 times the detector's time (the model
# card).
PRECISIONS = ("auto", "float32", "bfloat16")
