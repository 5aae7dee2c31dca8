"""P_hat, sigma and the penalty against hand-computed cases."""
import numpy as np
import pytest

from milo_lite.tabular import EmpiricalModel, l1_model_error, penalty, transition_counts
from milo_lite.tabular import experiments as tabular_exp


def test_counts_and_p_hat_by_hand():
    # S=2, A=1: from state 0 we saw 0->0 once, 0->1 three times; state 1 never.
    N = transition_counts(2, 1, [0, 0, 0, 0], [0, 0, 0, 0], [0, 1, 1, 1])
    assert N.tolist() == [[[1, 3]], [[0, 0]]]
    m = EmpiricalModel(N, lam=1.0)
    assert np.allclose(m.P_hat[0, 0], [1 / 5, 3 / 5])
    assert np.allclose(m.P_hat[1, 0], [0, 0])
    assert np.allclose(m.missing_mass, [[1 / 5], [1.0]])
    assert np.allclose(m.P_hat.sum(-1) + m.missing_mass, 1.0)


def test_sigma_by_hand():
    m = EmpiricalModel(np.array([[[1, 3]], [[0, 0]]]), lam=1.0)
    S, A, delta = 2, 1, 0.1
    log_term = S * np.log(2) + np.log(2 * S * A / delta)
    # N(0,0) = 4, N(1,0) = 0, lambda = 1
    assert np.isclose(m.sigma(delta, "paper")[0, 0], np.sqrt(log_term / (2 * 5)) + 1 / 5)
    assert np.isclose(m.sigma(delta, "paper")[1, 0], np.sqrt(log_term / 2) + 1.0)
    assert np.isclose(m.sigma(delta, "hoeffding")[0, 0], np.sqrt(2 * log_term / 5) + 1 / 5)
    assert np.array_equal(m.sigma(delta), m.sigma(delta, "hoeffding"))      # the calibrated default
    assert np.allclose(penalty(np.array([0.5, 3.0]), H=4), [2.0, 8.0])


def test_l1_error_includes_missing_mass():
    m = EmpiricalModel(np.array([[[1, 3]], [[0, 0]]]), lam=1.0)
    P = np.array([[[0.25, 0.75]], [[0.5, 0.5]]])
    assert np.allclose(l1_model_error(m, P), [[abs(0.2 - 0.25) + abs(0.6 - 0.75)], [1.0]])


def test_hoeffding_sigma_is_calibrated_and_papers_is_not():
    """Assumption 2 with delta = 0.1: violated in at most ~delta of draws by the corrected sigma."""
    cfg = tabular_exp.TabularConfig(seeds=list(range(30)))
    cal = tabular_exp.calibration(cfg, n_os=(2_000, 200_000))
    assert max(cal["hoeffding"]["any_violation_rate"]) <= cfg.delta
    assert min(cal["paper"]["any_violation_rate"]) > 0.5


@pytest.mark.parametrize("counts, lam, match", [
    (np.zeros((2, 1, 3)), 1.0, "shape"),
    (-np.ones((2, 1, 2)), 1.0, "non-negative"),
    (np.full((2, 1, 2), 0.5), 1.0, "integers"),
    (np.ones((2, 1, 2)), 0.0, "lambda must be > 0"),
])
def test_malformed_model_is_rejected(counts, lam, match):
    with pytest.raises(ValueError, match=match):
        EmpiricalModel(counts, lam)


def test_malformed_transitions_and_delta_are_rejected():
    with pytest.raises(ValueError, match="one length"):
        transition_counts(2, 1, [0, 1], [0], [0, 1])
    with pytest.raises(ValueError, match=r"s' must hold integers in \[0, 2\)"):
        transition_counts(2, 1, [0], [0], [2])
    with pytest.raises(ValueError, match="delta"):
        EmpiricalModel(np.ones((2, 1, 2)), 1.0).sigma(1.5)
