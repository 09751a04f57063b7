"""The pass rule with early exit: verdict mode decides as score mode does, and skips work."""

import numpy as np
import pytest

from flowverify.rule import Check, decide


def _checks(table: np.ndarray, calls: list, thresholds=(0.5, 0.5, 0.5)):
    """Checks scoring a fixed ``[V x T]`` table; the last one is lazy (expensive)."""

    def scorer(t):
        def score(idx):
            calls.append((t, tuple(int(i) for i in idx)))
            return table[idx, t]

        return score

    n = table.shape[1]
    return [
        Check(f"t{t}", thresholds[t], cost=t, score=scorer(t), batch=t < n - 1) for t in range(n)
    ]


@pytest.mark.parametrize("seed", range(30))
def test_verdict_mode_decides_as_score_mode(seed):
    rng = np.random.default_rng(seed)
    table = rng.uniform(0, 1, (6, 3)) ** rng.uniform(0.3, 2)
    order = rng.permutation(6).tolist()
    full = decide(_checks(table, []), 6, all_scores=True)
    fast = decide(_checks(table, []), 6, order)
    assert fast.passed == full.passed == bool((table > 0.5).all(1).any())
    if fast.passed:
        assert (table[fast.best] > 0.5).all()
    assert np.array_equal(full.scores["t2"], table[:, 2])


def test_verdict_mode_stops_early_and_skips_failed_viewpoints():
    table = np.array([[0.9, 0.9, 0.1], [0.1, 0.9, 0.9], [0.9, 0.9, 0.9], [0.9, 0.9, 0.9]])
    calls: list = []
    d = decide(_checks(table, calls), 4, order=[0, 3, 2, 1])
    assert d.passed and d.best == 3
    # batch checks once over the alive viewpoints; the lazy one on 0 (fails), then 3 (passes)
    assert calls == [(0, (0, 1, 2, 3)), (1, (0, 2, 3)), (2, (0,)), (2, (3,))]
    assert np.isnan(d.scores["t2"][[1, 2]]).all()


def test_a_failing_cheap_check_skips_the_rest():
    table = np.array([[0.1, 0.9, 0.9], [0.2, 0.9, 0.9]])
    calls: list = []
    d = decide(_checks(table, calls), 2, order=lambda: pytest.fail("order is not needed"))
    assert not d.passed and calls == [(0, (0, 1))] and d.failed == ["t0"]


def test_bad_order_is_refused():
    with pytest.raises(ValueError, match="permutation"):
        decide(_checks(np.ones((3, 3)), []), 3, order=[0, 0, 1])
