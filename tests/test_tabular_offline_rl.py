"""Offline RL with a known cost on the random MDPs: the planner against brute force over every
deterministic policy, the missing mass as the model says, the bound's formula, a cell's summary."""
import itertools

import numpy as np
import pytest

from milo_lite.tabular import offline_rl as orl
from milo_lite.tabular import random_mdps as random_mdps
from milo_lite.tabular.model import EmpiricalModel, penalty


def value(P, cost, d0, pi):
    """V^pi from d0 by forward occupancies (a sub-stochastic P loses mass)."""
    d, v = d0.copy(), 0.0
    for t in range(len(pi)):
        sa = d[:, None] * pi[t]
        v += float((sa * cost).sum())
        d = np.einsum("sa,sap->p", sa, P)
    return v


def all_deterministic(H, S, A):
    for acts in itertools.product(range(A), repeat=H * S):
        pi = np.zeros((H, S, A))
        for k, a in enumerate(acts):
            pi[k // S, k % S, a] = 1.0
        yield pi


def test_plan_is_the_best_deterministic_policy_for_any_cost_and_a_leaking_kernel():
    rng = np.random.default_rng(0)
    S, A, H = 3, 2, 3
    P = rng.dirichlet(np.ones(S), size=(S, A)) * rng.uniform(0.5, 1.0, size=(S, A, 1))   # sub-stochastic
    cost = rng.uniform(0, 5, size=(S, A))          # beyond [0, 1], as c + b is
    d0 = rng.dirichlet(np.ones(S))
    best = min(value(P, cost, d0, pi) for pi in all_deterministic(H, S, A))
    assert value(P, cost, d0, random_mdps.plan(P, cost, H)) == pytest.approx(best, abs=1e-12)


def test_offline_rl_policy_plans_with_c_plus_b_and_charges_halt_its_worst():
    rng = np.random.default_rng(1)
    w = random_mdps.random_world(rng, n_good=2, n_bad=1, A=2, H=3)
    mdp = w.mdp
    counts = np.zeros((mdp.S, mdp.A, mdp.S))
    counts[0, 0] = [5, 3, 1]          # some pairs tried, the rest untried
    counts[1, 1] = [2, 0, 7]
    model = EmpiricalModel(counts, 1.0)
    sigma = model.sigma(0.1)
    b = penalty(sigma, mdp.H)
    d0 = mdp.d0
    for scale in (0.0, 1.0):
        pi = orl.offline_rl_policy(mdp, model, sigma, random_mdps.Variant("leave", scale))
        best = min(value(model.P_hat, mdp.cost + scale * b, d0, p) for p in all_deterministic(mdp.H, mdp.S, mdp.A))
        assert value(model.P_hat, mdp.cost + scale * b, d0, pi) == pytest.approx(best, abs=1e-12)
        # halt: the missing mass moves to a state that costs 1 + scale * 2H at every later step
        Ph = np.zeros((mdp.S + 1, mdp.A, mdp.S + 1))
        Ph[:mdp.S, :, :mdp.S], Ph[:mdp.S, :, mdp.S], Ph[mdp.S, :, mdp.S] = model.P_hat, model.missing_mass, 1.0
        ch = np.vstack([mdp.cost + scale * b, np.full((1, mdp.A), 1 + scale * 2 * mdp.H)])
        d0h = np.append(d0, 0.0)
        pih = orl.offline_rl_policy(mdp, model, sigma, random_mdps.Variant("halt", scale))
        full = np.concatenate([pih, np.full((mdp.H, 1, mdp.A), 1.0 / mdp.A)], axis=1)
        best = min(value(Ph, ch, d0h, p) for p in all_deterministic(mdp.H, mdp.S + 1, mdp.A))
        assert value(Ph, ch, d0h, full) == pytest.approx(best, abs=1e-12)


def test_the_bound_is_the_theorems_formula():
    d = np.array([[0.5, 0.0], [0.25, 0.25]])
    sigma = np.array([[0.2, 9.0], [2.0, 0.4]])
    H = 4
    assert orl.rl_bound(d, sigma, H) == pytest.approx((6 * 16 + 8) * (0.5 * 0.2 + 0.25 * 1.0 + 0.25 * 0.4))
    with pytest.raises(ValueError, match="same shape"):
        orl.rl_bound(d, sigma[:1], H)


def test_a_cell_summarises_its_per_mdp_numbers():
    cfg = random_mdps.MapConfig(n_mdps=3, n_good=5, n_bad=2, A=3, H=6, n_o=3000, n_e=20)
    c = orl.cell(cfg)
    runs = [orl.one_mdp(cfg, s) for s in range(3)]
    for v in orl.RL_VARIANTS:
        x = np.array([r["rl"][v.name] for r in runs])
        assert c["methods"][f"rl, {v.name}"]["per_mdp"] == x.tolist()
        assert c["methods"][f"rl, {v.name}"]["mean"] == pytest.approx(x.mean())
        assert (x >= -1e-9).all()                        # pi* is optimal: nothing beats it
    gain = np.array([r["rl"]["leave, b x 0"] - r["rl"]["leave, b x 1"] for r in runs])
    assert c["penalty_gain"]["leave"]["mean"] == pytest.approx(gain.mean())
    assert c["under_bound"] == sum(r["rl"]["leave, b x 1"] <= r["bound"] + 1e-9 for r in runs)
    assert c["vacuous_share"] == pytest.approx(np.mean([r["bound"] >= cfg.H for r in runs]))


def test_the_coverage_experiments_expert_data_and_scores():
    """suboptimal_expert is the best deterministic policy for the noisy cost (brute force) and no
    better than pi* for the true one; covering puts w on the covered policy's occupancy and nothing
    on the other policy's own pairs; coverage_mdp's scores are V^pi - V^{pi*} of its policies."""
    rng = np.random.default_rng(3)
    w = random_mdps.random_world(rng, n_good=2, n_bad=1, A=2, H=2)
    mdp = w.mdp
    noisy_rng = np.random.default_rng(8)
    pi_e = orl.suboptimal_expert(mdp, noisy_rng, 0.5)
    noisy = mdp.cost + 0.5 * np.random.default_rng(8).random(mdp.cost.shape)
    best = min(value(mdp.P, noisy, mdp.d0, pi) for pi in all_deterministic(mdp.H, mdp.S, mdp.A))
    assert value(mdp.P, noisy, mdp.d0, pi_e) == pytest.approx(best, abs=1e-12)
    assert value(mdp.P, mdp.cost, mdp.d0, pi_e) >= value(mdp.P, mdp.cost, mdp.d0, w.expert) - 1e-12
    with pytest.raises(ValueError, match="noise"):
        orl.suboptimal_expert(mdp, rng, 0.0)

    cfg = random_mdps.MapConfig(n_mdps=2, n_o=5_000)
    big = random_mdps.random_world(np.random.default_rng(1), **{k: getattr(cfg, k) for k in random_mdps.WORLD_KNOBS})
    other = orl.suboptimal_expert(big.mdp, np.random.default_rng(2), 0.5)
    from milo_lite.tabular.mdp import average_occupancy, concentrability
    d_c, d_a = average_occupancy(big.mdp, big.expert), average_occupancy(big.mdp, other)
    rho = orl.covering(big.mdp, big.expert, other, np.random.default_rng(4), weight=0.5, other_share=0.25)
    assert rho.sum() == pytest.approx(1.0) and (rho >= 0).all()
    assert concentrability(d_c, rho) == pytest.approx(2.0)
    only_avoid = (d_a > 1e-12) & (d_c <= 1e-12)
    assert only_avoid.any() and (rho[only_avoid] == 0).all() and concentrability(d_a, rho) == np.inf
    spread = (rho - 0.5 * d_c)[d_c <= 1e-12]
    assert np.isclose(spread.sum(), 0.5) and len(np.unique(spread[spread > 0].round(15))) == 1   # uniform over its pairs

    r = orl.coverage_mdp(cfg, 0)
    assert r == orl.coverage_mdp(cfg, 0)                                                   # same seed, same numbers
    assert r["expert"] >= -1e-12 and all(r[d]["rl_no_penalty"] >= -1e-12 for d in orl.COVERAGE_DATA)
    assert r["covers_pi_e"]["C_pie"] == pytest.approx(2.0) and r["covers_pi_e"]["C_pistar"] == np.inf
    out = orl.coverage_cell(cfg)
    assert out["covers_pi_star"]["rl"]["per_mdp"][0] == pytest.approx(r["covers_pi_star"]["rl"])
