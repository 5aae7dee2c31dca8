"""The MILO objective, the LP and the game against enumeration and each other; BC against counts."""
import itertools

import numpy as np
import pytest
from conftest import random_mdp

from milo_lite.tabular import (EmpiricalModel, average_occupancy, behaviour_cloning, best_response, deterministic_policy, empirical_distribution, milo_objective, occupancy, penalty, sample_expert_data, sample_offline_counts, solve_game, solve_lp, theorem1_bound, uniform_policy)


def tiny_problem(rng, S=3, A=2, H=3, n_o=60, n_e=15):
    mdp = random_mdp(rng, S, A, H, sparse=True)
    rho = rng.random((S, A)) * (rng.random((S, A)) < 0.8)
    rho /= rho.sum()
    model = EmpiricalModel(sample_offline_counts(mdp, rho, n_o, rng), lam=1.0)
    s, a = sample_expert_data(mdp, uniform_policy(H, S, A) * 0 + rng.dirichlet(np.ones(A), (H, S)), n_e, rng)
    return mdp, model.as_mdp(mdp), penalty(model.sigma(0.1), H), empirical_distribution(S, A, s, a)


def all_deterministic_policies(H, S, A):
    for acts in itertools.product(range(A), repeat=H * S):
        yield deterministic_policy(np.array(acts).reshape(H, S), A)


def test_inner_max_matches_enumeration_over_indicator_functions(rng):
    mdp, mm, b, d_e = tiny_problem(rng, S=2, A=2, H=3)
    pi = rng.dirichlet(np.ones(2), (3, 2))
    d = average_occupancy(mm, pi)
    brute = max((d * (f + b)).sum() - (d_e * f).sum()
                for f in (np.array(bits, float).reshape(2, 2) for bits in itertools.product((0, 1), repeat=4)))
    assert np.isclose(milo_objective(mm, pi, b, d_e), brute)
    f = best_response(d, d_e)
    assert np.isclose((d * (f + b)).sum() - (d_e * f).sum(), brute)


@pytest.mark.parametrize("seed", range(4))
def test_lp_optimum_is_below_every_deterministic_policy_and_attained(seed):
    rng = np.random.default_rng(seed)
    mdp, mm, b, d_e = tiny_problem(rng, S=3, A=2, H=3)
    lp = solve_lp(mm, b, d_e)
    det = [milo_objective(mm, pi, b, d_e) for pi in all_deterministic_policies(3, 3, 2)]
    assert lp.objective <= min(det) + 1e-9
    # the returned policy realises the LP's occupancy and its value
    assert np.isclose(milo_objective(mm, lp.policy, b, d_e), lp.objective, atol=1e-8)
    assert np.allclose(occupancy(mm, lp.policy), lp.occupancy, atol=1e-8)
    # random stochastic policies never beat it either
    for _ in range(50):
        pi = rng.dirichlet(np.ones(2), (3, 3))
        assert milo_objective(mm, pi, b, d_e) >= lp.objective - 1e-9


def test_lp_without_penalty_can_beat_deterministic_policies(rng):
    """With b = 0 the optimum may need a stochastic policy (matching d_e exactly): LP <= enumeration."""
    mdp, mm, b, d_e = tiny_problem(rng, S=2, A=2, H=2)
    lp = solve_lp(mm, np.zeros_like(b), d_e)
    det = min(milo_objective(mm, pi, 0 * b, d_e) for pi in all_deterministic_policies(2, 2, 2))
    assert lp.objective <= det + 1e-9


@pytest.mark.parametrize("seed", range(6))
def test_game_converges_to_lp_optimum(seed):
    rng = np.random.default_rng(10 + seed)
    _, mm, b, d_e = tiny_problem(rng, S=4, A=3, H=4, n_o=400, n_e=30)
    lp = solve_lp(mm, b, d_e)
    game = solve_game(mm, b, d_e, iters=1000)
    assert game.objective >= lp.objective - 1e-9
    assert game.objective - lp.objective < 1e-3
    assert np.isclose(milo_objective(mm, game.policy, b, d_e), game.objective)
    hist = game.history["best"]
    assert np.all(np.diff(hist) <= 0) and hist[0] - lp.objective > 10 * (hist[-1] - lp.objective)


def test_behaviour_cloning_against_counts():
    s = np.array([0, 0, 0, 2, 2])
    a = np.array([1, 1, 0, 2, 2])
    pi = behaviour_cloning(3, 3, 2, s, a)
    assert pi.shape == (2, 3, 3)
    assert np.allclose(pi[0, 0], [1 / 3, 2 / 3, 0])
    assert np.allclose(pi[1, 1], [1 / 3] * 3)          # unseen state: uniform
    assert np.allclose(pi[0, 2], [0, 0, 1])


def test_theorem1_bound_by_hand():
    d = np.array([[0.5, 0.5]])
    sigma = np.array([[0.1, 3.0]])
    r = theorem1_bound(d, sigma, H=2, n_e=8, delta=0.1, log_F=np.log(4))
    assert np.isclose(r["err_o"], 8 * 4 * (0.05 + 0.5))
    assert np.isclose(r["err_e"], 4 * np.sqrt(np.log(80) / 16))
    assert np.isclose(r["bound"], r["err_o"] + r["err_e"])


def test_malformed_milo_inputs_are_rejected(rng):
    _, mm, b, d_e = tiny_problem(rng)
    with pytest.raises(ValueError, match="d_e must have shape"):
        solve_lp(mm, b, d_e[:2])
    with pytest.raises(ValueError, match="non-empty"):
        empirical_distribution(3, 2, [], [])
    with pytest.raises(ValueError, match=r"lie in \[0,3\) x \[0,2\)"):
        empirical_distribution(3, 2, [0, 5], [0, 1])
    with pytest.raises(ValueError, match="iters"):
        solve_game(mm, b, d_e, iters=0)
