import numpy as np
import pytest

from flowverify.certify.bounds import hb_pvalue, wsr_pvalue


@pytest.mark.parametrize("pvalue", [hb_pvalue, wsr_pvalue])
@pytest.mark.parametrize("kind", ["bernoulli", "uniform-ish"])
def test_valid_under_the_null(pvalue, kind):
    # losses with mean exactly alpha: a valid p-value rejects at most delta of the time
    rng = np.random.default_rng(0)
    alpha, delta, n, trials = 0.2, 0.1, 150, 400
    rejections = 0
    for t in range(trials):
        if kind == "bernoulli":
            x = (rng.uniform(size=n) < alpha).astype(float)
        else:
            x = rng.uniform(0, 2 * alpha, size=n)
        rejections += pvalue(x, alpha, delta, seed=t) <= delta
    # the bound on the rate is delta; allow binomial noise of the simulation (3 sd)
    assert rejections / trials <= delta + 3 * np.sqrt(delta * (1 - delta) / trials)


@pytest.mark.parametrize("pvalue", [hb_pvalue, wsr_pvalue])
def test_powerful_far_from_the_null(pvalue):
    x = np.full(300, 0.02)
    assert pvalue(x, 0.2, 0.05) < 1e-6
    assert pvalue(np.full(300, 0.3), 0.2, 0.05) > 0.5  # the null is true: no evidence
    assert pvalue(np.zeros(0), 0.2, 0.05) == 1.0  # no data, no certificate


def test_wsr_is_seeded():
    x = np.random.default_rng(1).uniform(0, 0.3, 200)
    assert wsr_pvalue(x, 0.2, 0.05, seed=3) == wsr_pvalue(x, 0.2, 0.05, seed=3)
