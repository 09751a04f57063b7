"""Theorem 1 of the paper, checked on random worlds that satisfy (or violate) its assumptions.

World: images are vectors over P pixels on a ring; the rigid maps T^R are the cyclic shifts (a
group of pixel permutations); d is the L-infinity distance (triangle inequality, permutation
invariance); c(I, D) = -min over shifts of d(shift(I), D), which changes by at most 2*gamma when
I moves by 2*gamma, so Assumption 2 holds for any delta > 2*gamma. A detection of object j is a
shift of one of j's templates plus noise of at most gamma (Assumption 1). The flow estimator is
adversarial: hypothesis picks any shift or any permutation.
"""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flowverify.verify.theoretical import theoretical_flow_verify

P = 12


def shift(k, image):
    return np.roll(image, k)


def apply(t, image):
    kind, value = t
    return np.roll(image, value) if kind == "shift" else image[np.asarray(value)]


def _perm_rigidity(perm):
    # share of pixels that the best shift maps as the permutation does
    perm = np.asarray(perm)
    return max(float(np.mean(perm == np.roll(np.arange(P), -k))) for k in range(P))


def d(a, b):
    return float(np.max(np.abs(a - b)))


def c(image, detection):
    return -min(d(shift(k, image), detection) for k in range(P))


flows = st.one_of(
    st.tuples(st.just("shift"), st.integers(0, P - 1)),
    st.tuples(st.just("perm"), st.permutations(list(range(P)))),
)


@st.composite
def worlds(draw):
    n_obj = draw(st.integers(2, 4))
    rng = np.random.default_rng(draw(st.integers(0, 10**6)))
    templates = {
        o: [rng.uniform(0, 1, P) for _ in range(draw(st.integers(1, 3)))] for o in range(n_obj)
    }
    gamma = draw(st.floats(0.01, 0.2))
    truth = draw(st.integers(0, n_obj - 1))
    base = templates[truth][draw(st.integers(0, len(templates[truth]) - 1))]
    detection = shift(draw(st.integers(0, P - 1)), base) + rng.uniform(-gamma, gamma, P)
    proposed = draw(st.sampled_from([o for o in range(n_obj) if o != truth]))
    # sometimes a look-alike: a wrong object's template is nearly the true one
    if draw(st.booleans()):
        templates[proposed][0] = shift(draw(st.integers(0, P - 1)), base) + rng.uniform(
            -gamma, gamma, P
        )
    return templates, detection, proposed, gamma


@settings(max_examples=300, deadline=None)
@given(world=worlds(), t_hat=flows, slack=st.floats(1e-6, 1.0))
def test_never_accepts_a_false_positive_under_the_assumptions(world, t_hat, slack):
    templates, detection, proposed, gamma = world
    delta = 2 * gamma + slack  # Assumption 2 holds for this c when delta > 2 * gamma
    accepted = theoretical_flow_verify(
        proposed,
        detection,
        templates,
        c=c,
        d=d,
        flow=lambda i, D: t_hat,
        apply=apply,
        r=_rig,
        gamma=gamma,
        delta=delta,
    )
    assert not accepted


def _rig(t):
    return 1.0 if t[0] == "shift" else _perm_rigidity(t[1])


def test_violating_assumption_2_lets_a_false_positive_through():
    # delta too small for this classifier: a look-alike template of the wrong object passes
    rng = np.random.default_rng(0)
    true_template = rng.uniform(0, 1, P)
    gamma = 0.1
    detection = shift(3, true_template) + rng.uniform(-gamma / 2, gamma / 2, P)
    lookalike = detection.copy()  # object 1 looks exactly like this view of object 0
    templates = {0: [true_template], 1: [lookalike]}
    parts = dict(c=c, d=d, flow=lambda i, D: ("shift", 0), apply=apply, r=_rig, gamma=gamma)
    assert theoretical_flow_verify(
        1, detection, templates, delta=0.0, **parts
    )  # Assumption 2 violated
    assert not theoretical_flow_verify(1, detection, templates, delta=2 * gamma + 1e-3, **parts)


def test_true_object_is_accepted_with_a_good_flow():
    rng = np.random.default_rng(1)
    templates = {0: [rng.uniform(0, 1, P)], 1: [rng.uniform(0, 1, P)]}
    gamma = 0.05
    detection = shift(5, templates[0][0]) + rng.uniform(-gamma, gamma, P)
    parts = dict(
        c=c, d=d, flow=lambda i, D: ("shift", 5), apply=apply, r=_rig, gamma=gamma, delta=0.11
    )
    assert theoretical_flow_verify(0, detection, templates, **parts)
