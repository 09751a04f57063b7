"""TheoreticalFlowVerify (paper Appendix A, Algorithm 1), exactly as written.

The ingredients are given as functions, as in the paper:

* ``templates[i]``: the template images ``I_{i,m}`` of object ``i``;
* ``c(I, D)``: the similarity classifier; ``d(I1, I2)``: an image distance (triangle inequality,
  invariance to pixel permutations); ``F(I, D)``: any flow estimator, returning a 2-D mapping;
  ``apply(T, I)``: the image ``T(I)``; ``r(T)``: rigidity, 1 for a perfectly rigid mapping;
* ``gamma``, ``delta``: the constants of Assumptions 1 and 2.

Theorem 1: under Assumptions 1 and 2, ``theoretical_flow_verify(i, D, ...)`` is False whenever the
true object of ``D`` is not ``i``, whatever ``F`` returns.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any


def verify_match(
    i: Any,
    m: int,
    detection: Any,
    templates: Mapping[Any, Sequence[Any]],
    c: Callable,
    d: Callable,
    flow: Callable,
    apply: Callable,
    r: Callable,
    gamma: float,
    delta: float,
) -> bool:
    """``VerifyMatch(I_{i,m}, D)``: lines 1-15 of Algorithm 1."""
    template = templates[i][m]
    # Test 1: similar object comparison
    for j, others in templates.items():
        if j == i:
            continue
        for other in others:
            if c(template, detection) < c(other, detection) + delta:
                return False
    # Test 2: colour comparison
    t_hat = flow(template, detection)
    if d(apply(t_hat, template), detection) > gamma:
        return False
    # Test 3: flow rigidity
    return not r(t_hat) < 1


def theoretical_flow_verify(
    i: Any, detection: Any, templates: Mapping[Any, Sequence[Any]], **parts
) -> bool:
    """True when some template of object ``i`` passes :func:`verify_match` (lines 16-21)."""
    return any(verify_match(i, m, detection, templates, **parts) for m in range(len(templates[i])))
