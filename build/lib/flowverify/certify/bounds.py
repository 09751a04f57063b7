"""p-values for H0: E[L] > alpha, from n i.i.d. losses L in [0, 1] (one per image).

* ``hb``: Hoeffding–Bentkus (Bates et al. 2021; Angelopoulos et al. 2021, LTT): the minimum of the
  Hoeffding bound in its Kullback–Leibler form and Bentkus' bound ``e * P(Binom(n, alpha) <= ceil(n
  * mean))``, which is an exact binomial tail inflated by e to cover any [0, 1] loss.
* ``wsr``: the Waudby-Smith–Ramdas betting bound (as in LTT, Proposition 5): a capital process
  that bets against the null with predictable, variance-adapted stakes; by Ville's inequality
  ``1 / max capital`` is a valid p-value. It adapts to small variance, which the losses of a
  precision rule have, so it certifies much looser rules than ``hb`` (measured in docs/benchmarks.md).

Both are valid for any [0, 1] loss and any n; neither needs the losses to be Bernoulli.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import binom


def _kl_bernoulli(a: float, b: float) -> float:
    a = min(max(a, 1e-15), 1 - 1e-15)
    return a * math.log(a / b) + (1 - a) * math.log((1 - a) / (1 - b))


def hb_pvalue(losses: np.ndarray, alpha: float, delta: float = 0.0, seed: int = 0) -> float:
    """Hoeffding–Bentkus p-value (``delta`` and ``seed`` are unused; same signature as WSR)."""
    n = len(losses)
    if n == 0:
        return 1.0
    mean = float(np.mean(losses))
    hoeffding = math.exp(-n * _kl_bernoulli(min(mean, alpha), alpha))
    bentkus = math.e * float(binom.cdf(math.ceil(n * mean - 1e-9), n, alpha))
    return min(1.0, hoeffding, bentkus)


def wsr_pvalue(losses: np.ndarray, alpha: float, delta: float, seed: int = 0) -> float:
    """Waudby-Smith–Ramdas p-value; the images are taken in a seeded random order."""
    n = len(losses)
    if n == 0:
        return 1.0
    x = np.asarray(losses, dtype=np.float64)[np.random.default_rng(seed).permutation(n)]
    i = np.arange(1, n + 1)
    mu = (0.5 + np.cumsum(x)) / (1 + i)
    var = (0.25 + np.cumsum((x - mu) ** 2)) / (1 + i)
    var_prev = np.r_[0.25, var[:-1]]  # predictable: uses the losses before step i only
    nu = np.minimum(1.0, np.sqrt(2 * math.log(1 / delta) / (n * var_prev)))
    log_capital = np.cumsum(np.log1p(-nu * (x - alpha)))
    return float(min(1.0, math.exp(-max(0.0, log_capital.max()))))


PVALUES = {"hb": hb_pvalue, "wsr": wsr_pvalue}
