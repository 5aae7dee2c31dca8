"""MDP evaluation and sampling against Monte-Carlo rollouts and brute-force sums."""
import itertools

import numpy as np
import pytest
from conftest import random_mdp

from milo_lite.tabular import (TabularMDP, average_occupancy, behaviour_distribution, concentrability, evaluate, occupancy, q_values, sample_expert_data, sample_offline_counts, sample_offline_data, uniform_policy)


def rollout(mdp, pi, n, rng):
    """Plain Monte-Carlo: n episodes, returns visit counts per (t, s, a) and total costs."""
    counts = np.zeros((mdp.H, mdp.S, mdp.A))
    costs = np.zeros(n)
    for i in range(n):
        s = rng.choice(mdp.S, p=mdp.d0)
        for t in range(mdp.H):
            a = rng.choice(mdp.A, p=pi[t, s])
            counts[t, s, a] += 1
            costs[i] += mdp.cost[s, a]
            s = rng.choice(mdp.S, p=mdp.P[s, a])
    return counts / n, costs


def random_policy(rng, H, S, A):
    pi = rng.random((H, S, A))
    return pi / pi.sum(-1, keepdims=True)


def test_occupancy_and_value_match_monte_carlo(rng):
    mdp = random_mdp(rng, S=3, A=2, H=4)
    pi = random_policy(rng, 4, 3, 2)
    d = occupancy(mdp, pi)
    mc, costs = rollout(mdp, pi, 20000, rng)
    assert np.allclose(d.sum(axis=(1, 2)), 1.0)
    # standard error of a frequency is at most 0.5/sqrt(n) = 0.0035
    assert np.max(np.abs(d - mc)) < 0.015
    assert abs(evaluate(mdp, pi) - costs.mean()) < 4 * costs.std() / np.sqrt(len(costs))
    assert np.isclose(evaluate(mdp, pi), mdp.H * (average_occupancy(mdp, pi) * mdp.cost).sum())


def test_q_values_match_brute_force_sum_over_trajectories(rng):
    mdp = random_mdp(rng, S=2, A=2, H=3)
    pi = random_policy(rng, 3, 2, 2)
    total = 0.0
    for traj in itertools.product(range(2), repeat=2 * 3 + 0):
        s_seq, a_seq = traj[0::2], traj[1::2]
        p = mdp.d0[s_seq[0]]
        cost = 0.0
        for t in range(3):
            p *= pi[t, s_seq[t], a_seq[t]]
            cost += mdp.cost[s_seq[t], a_seq[t]]
            if t < 2:
                p *= mdp.P[s_seq[t], a_seq[t], s_seq[t + 1]]
        total += p * cost
    assert np.isclose(evaluate(mdp, pi), total)
    Q, V = q_values(mdp, pi)
    assert np.allclose(V[0], (pi[0] * Q[0]).sum(-1)) and np.allclose(V[-1], 0)


def test_substochastic_kernel_loses_mass():
    P = np.zeros((2, 1, 2))
    P[0, 0, 1] = 0.5
    P[1, 0, 1] = 1.0
    mdp = TabularMDP(P, np.ones((2, 1)), np.array([1.0, 0.0]), 3, substochastic=True)
    d = occupancy(mdp, np.ones((2, 1)))
    assert np.allclose(d.sum(axis=(1, 2)), [1.0, 0.5, 0.5])
    assert np.isclose(evaluate(mdp, np.ones((2, 1))), 2.0)


def test_expert_and_offline_samples_follow_their_distributions(rng):
    mdp = random_mdp(rng, S=3, A=2, H=3)
    pi = random_policy(rng, 3, 3, 2)
    s, a = sample_expert_data(mdp, pi, 40000, rng)
    freq = np.zeros((3, 2))
    np.add.at(freq, (s, a), 1)
    assert np.max(np.abs(freq / 40000 - average_occupancy(mdp, pi))) < 0.01
    rho = behaviour_distribution(mdp, [pi, uniform_policy(3, 3, 2)], [0.3, 0.7])
    s, a, s2 = sample_offline_data(mdp, rho, 60000, rng)
    N = np.zeros((3, 2, 3))
    np.add.at(N, (s, a, s2), 1)
    expected = 60000 * rho[..., None] * mdp.P
    assert np.max(np.abs(N - expected) / np.sqrt(expected + 1)) < 5
    Nc = sample_offline_counts(mdp, rho, 60000, rng)
    assert Nc.sum() == 60000 and np.max(np.abs(Nc - expected) / np.sqrt(expected + 1)) < 5


def test_concentrability():
    d = np.array([[0.5, 0.0], [0.25, 0.25]])
    rho = np.array([[0.25, 0.25], [0.25, 0.25]])
    assert concentrability(d, rho) == 2.0
    assert concentrability(d, np.array([[1.0, 0.0], [0.0, 0.0]])) == float("inf")


@pytest.mark.parametrize("kwargs, match", [
    (dict(P=np.ones((2, 2, 3)) / 3), "shape"),
    (dict(P=np.full((2, 1, 2), 0.4)), "sum to 1"),
    (dict(cost=np.ones((2, 2))), "cost must have shape"),
    (dict(cost=np.full((2, 1), 1.5)), r"\[0, 1\]"),
    (dict(d0=np.array([0.7, 0.7])), "d0 must sum to 1"),
    (dict(H=0), "H must be an integer >= 1"),
    (dict(H=2.5), "H must be an integer >= 1"),
])
def test_malformed_mdp_is_rejected(kwargs, match):
    args = dict(P=np.full((2, 1, 2), 0.5), cost=np.zeros((2, 1)), d0=np.array([0.5, 0.5]), H=2)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        TabularMDP(**args)


def test_malformed_policy_is_rejected(rng):
    mdp = random_mdp(rng)
    with pytest.raises(ValueError, match="policy must have shape"):
        occupancy(mdp, np.ones((5, 2)) / 2)
    with pytest.raises(ValueError, match="probability vectors"):
        occupancy(mdp, np.ones((3, 2)))
