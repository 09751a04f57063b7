"""The layout of what FlowMatchNet gives the verification head, torch-free: how many template
points carry feature products, which columns hold which encoder level, and the widths of a
point's features and of the head's inputs. The network (:mod:`flowverify.match.api`), the head
(:mod:`flowverify.match.head`) and the checks (:mod:`flowverify.verify.checks`) read it here."""

from __future__ import annotations

HEAD_POINTS = 256  # template points that carry feature products (Matches.head)
FEATURE_CHANNELS = {4: (0, 24), 8: (24, 64), 16: (64, 176)}  # stride -> columns of those
FEATURE_DIM = 177  # the feature products and the point's confidence
COLOUR_DIM = 9  # Lab of the template, of the crop, their difference
HEAD_DIM = FEATURE_DIM + COLOUR_DIM
