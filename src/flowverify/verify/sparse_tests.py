"""The SIFTVerify tests on one viewpoint's sparse matches (paper Appendix D); also XFeatVerify's.

* SMatches = min(#matches / 300, 1): enough ratio-test (or mutual) matches.
* SPrecision = share of matched crop keypoints inside the detector's box.
"""

from __future__ import annotations

from flowverify.verify.flow_tests import flow_precision

MATCH_NORMALISER = 300


def smatches(template, crop, matches, box_in_crop, config) -> float:
    return min(len(matches.crop_xy) / MATCH_NORMALISER, 1.0)


def sprecision(template, crop, matches, box_in_crop, config) -> float:
    return flow_precision(matches.crop_xy, box_in_crop)  # the same share as FPrec
