"""The one-shot detector: :mod:`flowverify.detect.api` (``Detector``), its training, batches and
the adapter to supervision."""

# The shipped weights a user gets without --weights: detector-s3 (detector-s2's heads with the box
# refiner, which refits every kept box from the object's stride-8 template similarity) ranked
# better on LM-O val and on every family's val split (weights/MODEL_CARD.md).
# detector-s4 (its heads and the encoder's blocks 8-10 fine-tuned) ranks better on every val and
# test split, but on two of the tests' example scenes its best box is refused where detector-s3's
# is accepted (its refiner and re-scoring were fitted on the frozen encoder's maps and not
# refitted): opt-in (--weights detector-s4) until they are.
DEFAULT_WEIGHTS = "detector-s3"
# The scene passes a user gets without --scales (fractions of the 960-px scene). One pass at 1.25
# times the size, chosen on LM-O val among 1.0, 1.2, 1.25, 1.3 and 1.5: against 1.2 (the default
# before) it raised LM-O val mAP 0.332 -> 0.352 (paired bootstrap over its photos: 95 % interval
# +0.002 to +0.041) and the instances found among a photo's best 100 from 60.1 % to 63.6 %, the
# mean val mAP over LM-O and the four families 0.330 -> 0.340 (1.3: 0.343 on LM-O, 0.341 on the
# mean; 1.5 higher on LM-O, lower on every family). LM-O test does not confirm it (a tie). It
# costs 1.45 times detector-s2's one pass where the CPU multiplies bfloat16, 2.13 times without
# (benchmarks/detector_recall.py, detector_bootstrap.py, bench_detect.py; the model card).
SCENE_SCALES = (1.25,)
PER_OBJECT = 50  # boxes the detector keeps per object and image after the object's NMS
# The dtypes of the template-to-scene similarity products (detect.model.similarity_dtype): auto,
# bfloat16 where the CPU multiplies it natively, gave LM-O val and every family's val split mAP
# within 0.001 and recall within 0.003 of float32's at 0.79 times the detector's time (the model
# card).
PRECISIONS = ("auto", "float32", "bfloat16")
