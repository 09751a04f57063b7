"""Stage 2 with a share of stage-1 pairs, so that learning rendered products does not make
the network forget real photos."""

from __future__ import annotations

import numpy as np

from flowverify.errors import InputError


class MixedPairs:
    """``sample(i)`` is ``other.sample(i)`` for a seeded ``share`` of the indices, else
    ``main.sample(i)``; deterministic in (seed, i)."""

    def __init__(self, main, other, share: float, seed: int = 0):
        if not 0.0 <= share <= 1.0:
            raise InputError(f"share must be in [0, 1], got {share}")
        self.main, self.other, self.share, self.seed = main, other, share, seed

    def sample(self, index: int) -> dict:
        pick = np.random.default_rng([self.seed, 7, index]).random() < self.share
        sample = (self.other if pick else self.main).sample(index)
        keys = ("template", "crop", "mask", "flow", "valid")
        return {k: sample[k] for k in keys}
