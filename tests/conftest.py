import numpy as np
import pytest

from milo_lite.tabular import TabularMDP


def random_mdp(rng, S=3, A=2, H=3, sparse=False) -> TabularMDP:
    P = rng.random((S, A, S)) ** 3
    if sparse:
        P *= rng.random((S, A, S)) < 0.6
        P[..., 0] += 1e-3
    P /= P.sum(-1, keepdims=True)
    d0 = rng.random(S)
    return TabularMDP(P, rng.random((S, A)), d0 / d0.sum(), H)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
