import numpy as np
import pytest

from flowverify.evaluate.auroc import auroc


@pytest.mark.parametrize(
    ("pos", "neg", "expected"),
    [
        ([0.9, 0.8], [0.1, 0.2], 1.0),  # perfectly separated
        ([0.1], [0.9], 0.0),  # reversed
        ([0.5, 0.5], [0.5], 0.5),  # all tied: a coin flip
        ([0.3, 0.6], [0.4], 0.5),  # one above, one below
    ],
)
def test_auroc(pos, neg, expected):
    assert auroc(np.array(pos), np.array(neg)) == pytest.approx(expected)


def test_auroc_needs_both_classes():
    with pytest.raises(ValueError):
        auroc(np.array([1.0]), np.array([]))
