"""KNR, GP and coverage diagnostics against independent computations."""
import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats

from milo_lite.models.coverage import (calibration_violations, gaussian_l1, relative_condition_number, second_moment)
from milo_lite.models.gp import (GPModel, Kernel, RFFGP, beta_theory, effective_dimension, fit_hyperparameters, nystrom_eigenvalues)
from milo_lite.models.knr import KNRModel
from milo_lite.engine.milo import Milo, MiloConfig
from milo_lite.engine.npg import GaussianPolicy, NPGConfig, PGConfig, ValueFunction
from milo_lite.envs.pendulum import TASKS, Pendulum


def identity_features(s, a):
    return torch.cat([s, a], dim=-1)


def knr_data(n=300, seed=0, noise=0.1):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, 2, generator=g, dtype=torch.float64)
    a = torch.randn(n, 1, generator=g, dtype=torch.float64)
    W = torch.tensor([[0.9, 0.1, 0.3], [-0.2, 0.8, 0.5]], dtype=torch.float64)
    s2 = identity_features(s, a) @ W.T + noise * torch.randn(n, 2, generator=g, dtype=torch.float64)
    return s, a, s2, W


# KNR ----------------------------------------------------------------------------------
def test_ridge_equals_augmented_least_squares():
    s, a, s2, _ = knr_data()
    lam = 0.7
    m = KNRModel(identity_features, 2, 1, 3, noise_std=0.1, lam=lam).fit(s, a, s2)
    Phi = identity_features(s, a)
    A = torch.cat([Phi, math.sqrt(lam) * torch.eye(3, dtype=torch.float64)])
    B = torch.cat([s2, torch.zeros(3, 2, dtype=torch.float64)])
    W_ls = torch.linalg.lstsq(A, B).solution.T
    assert torch.allclose(m.W, W_ls, atol=1e-10)


def test_incremental_updates_are_exact():
    s, a, s2, _ = knr_data()
    batch = KNRModel(identity_features, 2, 1, 3, noise_std=0.1).fit(s, a, s2)
    inc = KNRModel(identity_features, 2, 1, 3, noise_std=0.1)
    inc.update(s[:1], a[:1], s2[:1])                      # rank one
    for i in range(1, 300, 37):                          # then uneven batches
        inc.update(s[i:i + 37], a[i:i + 37], s2[i:i + 37])
    assert inc.n == batch.n == 300
    assert torch.allclose(inc.W, batch.W, atol=1e-12)
    assert torch.allclose(inc.Sigma, batch.Sigma, atol=1e-9)
    refit = inc.fit(s[:100], a[:100], s2[:100])           # fit forgets, update adds
    assert refit.n == 100 and torch.allclose(refit.W, KNRModel(identity_features, 2, 1, 3, 0.1).fit(
        s[:100], a[:100], s2[:100]).W, atol=1e-12)


def test_knr_sigma_on_hand_checked_points():
    # phi = s (2-D, no action); data e1 and 2 e2 give Sigma_n = diag(1 + lam, 4 + lam) = diag(2, 5)
    feats = lambda s, a: s  # noqa: E731
    m = KNRModel(feats, 2, 1, 2, noise_std=0.5, lam=1.0, beta=3.0)
    m.fit(torch.tensor([[1.0, 0.0], [0.0, 2.0]]), torch.zeros(2, 1), torch.zeros(2, 2))
    pts = torch.tensor([[1.0, 1.0], [2.0, 0.0], [0.0, 0.0]])
    expected = torch.tensor([3 / 0.5 * math.sqrt(1 / 2 + 1 / 5), 3 / 0.5 * math.sqrt(4 / 2), 0.0])
    assert torch.allclose(m.sigma(pts, torch.zeros(3, 1)), expected, atol=1e-6)
    # Example 2's beta_n by hand: I_n = log(2 * 5) with lam = 1
    I_n = math.log(10.0)
    assert m.information_gain() == pytest.approx(I_n)
    want = math.sqrt(2 * 1.0 * 1.5**2 + 8 * 0.25 * (2 * math.log(5) + math.log(1 / 0.1) + I_n))
    assert m.beta_theory(w_norm=1.5, delta=0.1) == pytest.approx(want)


def test_knr_recovers_the_pendulum_and_is_calibrated_with_example_2_beta():
    env = Pendulum()
    g = torch.Generator().manual_seed(0)
    s = env.reset(2000, g)
    a = 2 * torch.rand(2000, 1, generator=g) - 1
    s2 = env.step(s, a, g)
    m = KNRModel(env.features, 2, 1, 4, env.cfg.noise_std, lam=1e-3,
                 w_norm=float(torch.linalg.matrix_norm(env.W_star, 2))).fit(s, a, s2)
    assert (m.W - env.W_star.double()).abs().max() < 5e-3
    # the exact L1 distance is never above min(sigma, 2), also at torques the data never used (|a| > 1)
    ts, ta = env.reset(5000, g), 4 * torch.rand(5000, 1, generator=g) - 2
    v = calibration_violations(m.predict_mean(ts, ta), env.mean_next(ts, ta), m.sigma(ts, ta), env.cfg.noise_std)
    assert not v.any()


def test_knr_errors_name_the_problem():
    with pytest.raises(ValueError, match="ridge lambda"):
        KNRModel(identity_features, 2, 1, 3, noise_std=0.1, lam=0.0)
    m = KNRModel(identity_features, 2, 1, 3, noise_std=0.1)
    with pytest.raises(ValueError, match="NaN"):
        m.fit(torch.full((4, 2), float("nan")), torch.zeros(4, 1), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="last dimension 1"):
        m.fit(torch.zeros(4, 2), torch.zeros(4, 3), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="features return dimension"):
        KNRModel(identity_features, 2, 1, 5, noise_std=0.1).fit(torch.zeros(4, 2), torch.zeros(4, 1),
                                                                torch.zeros(4, 2))


# GP ----------------------------------------------------------------------------------
def test_kernels_against_their_formulas():
    g = torch.Generator().manual_seed(1)
    x, y = torch.randn(5, 3, generator=g, dtype=torch.float64), torch.randn(4, 3, generator=g, dtype=torch.float64)
    ls = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    for kind in ("rbf", "matern32", "matern52"):
        K = Kernel(ls, 1.7, kind)(x, y)
        for i in range(5):
            for j in range(4):
                r = float(((x[i] - y[j]) / ls).norm())
                want = {"rbf": math.exp(-r * r / 2),
                        "matern32": (1 + math.sqrt(3) * r) * math.exp(-math.sqrt(3) * r),
                        "matern52": (1 + math.sqrt(5) * r + 5 * r * r / 3) * math.exp(-math.sqrt(5) * r)}[kind]
                assert float(K[i, j]) == pytest.approx(1.7 * want, rel=1e-10)


def gp_data(n=120, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 2, generator=g, dtype=torch.float64) * 4 - 2
    a = torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 - 1
    s2 = s + 0.3 * torch.sin(2 * s) * a + 0.05 * torch.randn(n, 2, generator=g, dtype=torch.float64)
    return s, a, s2


@pytest.mark.parametrize("kind", ["rbf", "matern52"])
def test_gp_posterior_against_a_dense_solve(kind):
    s, a, s2 = gp_data()
    kern = Kernel(torch.tensor([0.8, 0.8, 1.0]), 0.5, kind)
    gp = GPModel(kern, identity_features, 2, 1, noise_std=0.05, beta=2.0).fit(s, a, s2)
    X, Y = identity_features(s, a), s2 - s
    ts, ta, _ = gp_data(30, seed=5)
    Xs = identity_features(ts, ta)
    Kxx = kern(X, X) + 0.05**2 * torch.eye(len(X), dtype=torch.float64)
    Ks = kern(Xs, X)
    mean = Ks @ torch.linalg.solve(Kxx, Y)
    var = torch.diagonal(kern(Xs, Xs) - Ks @ torch.linalg.solve(Kxx, Ks.T))
    m, v = gp.posterior(ts, ta)
    assert torch.allclose(m, mean, atol=1e-8)
    assert torch.allclose(v, var, atol=1e-8)
    assert torch.allclose(gp.sigma(ts, ta).double(), 2.0 * var.sqrt() / 0.05, rtol=1e-5)
    assert torch.allclose(gp.sigma(ts, ta, form="paper_example").double(), 2.0 * var / 0.05, rtol=1e-5)
    # information gain log det(I + K / zeta^2) and the marginal likelihood (a Gaussian density of Y)
    assert gp.information_gain() == pytest.approx(float(torch.logdet(torch.eye(len(X), dtype=torch.float64)
                                                                     + kern(X, X) / 0.05**2)), rel=1e-7)
    lml = sum(stats.multivariate_normal(np.zeros(len(X)), Kxx.numpy()).logpdf(Y[:, k].numpy()) for k in range(2))
    assert gp.log_marginal_likelihood() == pytest.approx(lml, rel=1e-6)


def test_marginal_likelihood_fit_improves_the_evidence():
    s, a, s2 = gp_data(150)
    x, y = identity_features(s, a), s2 - s
    k0 = Kernel(torch.tensor([5.0, 5.0, 5.0]), 1.0)
    k1 = fit_hyperparameters(k0, x, y, noise_std=0.05)
    lml = [GPModel(k, identity_features, 2, 1, 0.05).fit(s, a, s2).log_marginal_likelihood() for k in (k0, k1)]
    assert lml[1] > lml[0] + 10


def test_scalable_gp_converges_to_the_exact_posterior():
    s, a, s2 = gp_data(200)
    kern = Kernel(torch.tensor([1.0, 1.0, 1.0]), 0.5)
    exact = GPModel(kern, identity_features, 2, 1, 0.05).fit(s, a, s2)
    ts, ta, _ = gp_data(50, seed=9)
    m0, v0 = exact.posterior(ts, ta)
    errs = []
    for D in (50, 3000):
        rf = RFFGP(kern, identity_features, 2, 1, 0.05, n_features=D,
                   generator=torch.Generator().manual_seed(0)).fit(s, a, s2)
        m1, _ = rf.posterior(ts, ta)
        errs.append(float((m1 - m0).abs().mean() / m0.abs().mean()))
    assert errs[1] < errs[0] / 3 and errs[1] < 0.1     # Monte-Carlo rate D^-1/2


def test_gp_errors_instead_of_nan():
    s = torch.zeros(5, 2, dtype=torch.float64)                  # five identical inputs
    a = torch.zeros(5, 1, dtype=torch.float64)
    gp = GPModel(Kernel(torch.ones(3), 1.0), identity_features, 2, 1, noise_std=1e-12)
    with pytest.raises(ValueError, match="not positive definite"):
        gp.fit(s, a, s)
    with pytest.raises(RuntimeError, match="no data"):
        GPModel(Kernel(torch.ones(3)), identity_features, 2, 1, 0.1).posterior(s, a)
    with pytest.raises(ValueError, match="lengthscales"):
        Kernel(torch.tensor([1.0, -1.0]))
    with pytest.raises(ValueError, match="3 lengthscales"):
        Kernel(torch.ones(3))(torch.zeros(2, 4), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="delta"):
        beta_theory(2, 100, 3.0, delta=1.5)


# effective dimension ---------------------------------------------------------------------
def test_effective_dimension_definition_by_hand():
    mu = torch.tensor([1.0, 0.1, 0.01, 0.001, 0.0])
    # n_o / zeta^2 = 100: j=1: B(2)*100 = 11.1 > 1; j=2: B(3)*100 = 1.1 <= 2 -> d* = 2
    assert effective_dimension(mu, 100, 1.0) == 2
    # n_o / zeta^2 = 1e4: j=2: 110 > 2; j=3: B(4)*1e4 = 10 > 3; j=4: B(5) = 0 -> 4
    assert effective_dimension(mu, 10_000, 1.0) == 4
    with pytest.raises(ValueError, match="non-negative"):
        effective_dimension(torch.tensor([1.0, float("nan")]), 10, 1.0)


def test_nystrom_d_star_matches_exact_eigendecomposition():
    # rho uniform on 40 points: the operator's eigenvalues are exactly those of K / 40
    g = torch.Generator().manual_seed(3)
    pts = torch.randn(40, 2, generator=g, dtype=torch.float64)
    kern = Kernel(torch.tensor([0.7, 0.7]))
    exact = torch.linalg.eigvalsh(kern(pts, pts) / 40).flip(0)
    draws = pts[torch.randint(40, (3000,), generator=g)]
    est = nystrom_eigenvalues(kern, draws)
    assert torch.allclose(est[:10], exact[:10], rtol=0.15, atol=1e-3)
    for n_o, z in ((10, 1.0), (200, 0.5), (1000, 0.1)):
        assert abs(effective_dimension(est, n_o, z) - effective_dimension(exact, n_o, z)) <= 1
    # a linear kernel (finite features): d* <= rank of Sigma_rho
    lin = pts[:, :1] @ torch.ones(1, 3, dtype=torch.float64)            # rank-one features
    eig = torch.linalg.eigvalsh(lin @ lin.T / 40).flip(0)
    assert effective_dimension(eig, 10**6, 0.01) <= 1


# relative condition number -------------------------------------------------------------
def test_relative_condition_number_against_direction_search():
    g = torch.Generator().manual_seed(0)
    Pe = torch.randn(200, 4, generator=g, dtype=torch.float64) * torch.tensor([1.0, 2.0, 0.5, 1.0],
                                                                              dtype=torch.float64)
    Pr = torch.randn(500, 4, generator=g, dtype=torch.float64)
    Se, Sr = second_moment(Pe), second_moment(Pr)
    c = relative_condition_number(Se, Sr)
    x = torch.randn(200_000, 4, generator=g, dtype=torch.float64)
    ratios = ((x @ Se) * x).sum(1) / ((x @ Sr) * x).sum(1)
    assert float(ratios.max()) <= c.value * (1 + 1e-9)
    assert float(ratios.max()) >= 0.97 * c.value
    d = c.direction
    assert float(d @ Se @ d / (d @ Sr @ d)) == pytest.approx(c.value, rel=1e-9)


def test_relative_condition_number_rank_deficient_and_tabular():
    Sr = torch.diag(torch.tensor([1.0, 2.0, 0.0], dtype=torch.float64))
    inside = torch.diag(torch.tensor([3.0, 1.0, 0.0], dtype=torch.float64))
    outside = torch.diag(torch.tensor([3.0, 1.0, 0.1], dtype=torch.float64))
    assert relative_condition_number(inside, Sr).value == pytest.approx(3.0)
    c = relative_condition_number(outside, Sr)
    assert math.isinf(c.value) and c.rank_rho == 2 and c.mass_outside > 0
    # one-hot features: C reduces to max d^pi_e(s, a) / rho(s, a) (paper, Section "KNRs")
    rho, de = np.array([0.5, 0.3, 0.2]), np.array([0.2, 0.2, 0.6])
    assert relative_condition_number(torch.tensor(np.diag(de)), torch.tensor(np.diag(rho))).value == \
        pytest.approx(3.0)
    with pytest.raises(ValueError, match="same size"):
        relative_condition_number(torch.eye(2), torch.eye(3))
    with pytest.raises(ValueError, match="zero"):
        relative_condition_number(torch.eye(2), torch.zeros(2, 2))


# calibration ---------------------------------------------------------------------------------
def test_gaussian_l1_against_numerical_integration():
    for d, z in ((0.0, 1.0), (0.3, 0.5), (2.0, 0.7), (10.0, 1.0)):
        want = integrate.quad(lambda t: abs(stats.norm.pdf(t, 0, z) - stats.norm.pdf(t, d, z)), -30, 40,
                              points=[d / 2], limit=200)[0]
        # in 2-D the L1 distance only depends on the distance between the means
        got = float(gaussian_l1(torch.tensor([[0.0, 0.0]]), torch.tensor([[d * 0.6, d * 0.8]]), z)[0])
        assert got == pytest.approx(want, abs=1e-7)


# the non-KNR pendulum and MILO with a calibrated model ------------------------------------------
def test_nonknr_pendulum_against_a_scalar_loop():
    cfg = TASKS["pendulum_nonknr"]
    env = Pendulum(cfg)
    g = torch.Generator().manual_seed(0)
    s, a = env.reset(20, g), 3 * torch.randn(20, 1, generator=g)
    out = env.mean_next(s, a)
    for i in range(20):
        th, thd, u = float(s[i, 0]), float(s[i, 1]), max(-2.0, min(2.0, float(a[i, 0])))
        gain = 1 - cfg.gain_dip * (1 - math.cos(th)) / 2
        acc = 15.0 * math.sin(th) + 3.0 * u * gain - cfg.drag * thd * abs(thd)
        thd2 = thd + 0.05 * acc
        assert float(out[i, 1]) == pytest.approx(thd2, abs=1e-5)
        assert float(out[i, 0]) == pytest.approx(th + 0.05 * thd2, abs=1e-5)
    assert not cfg.is_knr and TASKS["pendulum"].is_knr


def test_milo_runs_on_a_knr_model_with_its_sigma_as_penalty():
    env = Pendulum()
    g = torch.Generator().manual_seed(0)
    s = env.reset(500, g)
    a = torch.rand(500, 1, generator=g) * 2 - 1
    s2 = env.step(s, a, g)
    m = KNRModel(env.features, 2, 1, 4, env.cfg.noise_std, lam=1e-3, beta=0.05).fit(s, a, s2)
    pol = GaussianPolicy(2, 1, hidden=(8,), generator=torch.Generator().manual_seed(1))
    val = ValueFunction(2, hidden=(8,), generator=torch.Generator().manual_seed(2))
    cfg = MiloConfig(iterations=2, rollouts_per_iter=8, horizon=10, progress=False,
                     npg=NPGConfig(cg_iters=3), pg=PGConfig(value_epochs=1))
    run = Milo(m, {"s": s, "a": a}, {"s": s[:20], "a": a[:20]}, pol, val, cfg)
    hist = run.run()
    assert len(hist) == 2
    # the penalty of the loop is min(sigma, 2) / 2 of the model at the visited (s, a)
    pts, acts = s[:50], a[:50]
    assert torch.allclose(run.penalty(pts, acts), m.sigma(pts, acts).clamp(max=2) / 2)
    assert 0 < hist[0]["mean_penalty"] <= 1
