"""The practical engine against independent computations."""
import copy
import math
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

from milo_lite.engine import mmd
from milo_lite.engine.bc import BCConfig, behaviour_cloning
from milo_lite.engine.milo import Milo, MiloConfig
from milo_lite.models.ensemble import DynamicsEnsemble, EnsembleFitConfig, fit_ensemble
from milo_lite.engine.npg import (GaussianPolicy, NPGConfig, PGConfig, ValueFunction, conjugate_gradient, gae, npg_step)
from milo_lite.envs.pendulum import Pendulum, PendulumFeatures
from milo_lite.engine.penalties import EnsembleDiscrepancy, max_pairwise_discrepancy
from milo_lite.engine.rollouts import ModelEnv, rollout


def toy_transitions(n=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, 3, generator=g)
    a = torch.randn(n, 1, generator=g)
    return s, a, s + 0.1 * torch.sin(s) + 0.05 * a


def test_vectorised_ensemble_equals_separately_trained_members():
    s, a, s2 = toy_transitions()
    cfg = EnsembleFitConfig(epochs=6, batch_size=64, lr=1e-3, patience=2, bootstrap=True)
    ens = DynamicsEnsemble(3, 1, 3, hidden=(16, 16), member_seeds=[5, 6, 7])
    rep = fit_ensemble(ens, s, a, s2, cfg)
    for k, seed in enumerate([5, 6, 7]):
        one = DynamicsEnsemble(3, 1, 1, hidden=(16, 16), member_seeds=[seed])
        rep1 = fit_ensemble(one, s, a, s2, cfg)
        assert rep1.best_epoch[0] == rep.best_epoch[k]
        for p, q in zip(ens.parameters(), one.parameters()):
            assert torch.allclose(p[k], q[0], atol=1e-6)


def test_best_snapshot_is_a_copy_not_an_alias():
    s, a, s2 = toy_transitions()
    ens = DynamicsEnsemble(3, 1, 2, hidden=(16,))
    rep = fit_ensemble(ens, s, a, s2, EnsembleFitConfig(epochs=40, batch_size=32, lr=3e-2, patience=3))
    # the restored weights give exactly the best holdout error recorded, not the last epoch's
    from milo_lite.models.ensemble import holdout_mse
    n_hold = round(0.1 * len(s))
    hold = torch.randperm(len(s), generator=torch.Generator().manual_seed(0))[:n_hold]
    got = holdout_mse(ens, s[hold], a[hold], s2[hold])
    assert np.allclose(got, rep.best_holdout_mse, rtol=1e-5)
    last = [row["holdout_mse"] for row in rep.history][-1]
    assert any(abs(l - b) > 1e-7 for l, b in zip(last, rep.best_holdout_mse)) or len(rep.history) == 40


def test_master_weight_update_is_torch_adamw():
    """adamw_update (eager and compiled) against torch.optim.AdamW: a tensor with a bfloat16 gradient
    and working copy, and one with a float32 gradient and none (the output layer), in one call."""
    from milo_lite.models.precision import adamw_update, _fused_update
    g = torch.Generator().manual_seed(0)
    w0, u0 = torch.randn(3000, generator=g), torch.randn(500, generator=g)
    ref, ref_out = torch.nn.Parameter(w0.clone()), torch.nn.Parameter(u0.clone())
    opt = torch.optim.AdamW([ref, ref_out], lr=1e-2, weight_decay=0.1, foreach=False)
    lr, wd, (b1, b2), eps = 1e-2, 0.1, (0.9, 0.999), 1e-8
    states = {name: [[w0.clone(), u0.clone()], [torch.zeros(3000), torch.zeros(500)],
                     [torch.zeros(3000), torch.zeros(500)], [w0.bfloat16(), None]] for name in ("eager", "compiled")}
    if _fused_update() is None:
        pytest.skip("torch.compile cannot run on this machine (the library falls back to autocast)")
    for t in range(1, 8):
        grad16 = (torch.randn(3000, generator=g) * 10 ** torch.randint(-4, 2, (3000,), generator=g)).bfloat16()
        grad_out = torch.randn(500, generator=g) * 10 ** torch.randint(-4, 2, (500,), generator=g)
        ref.grad, ref_out.grad = grad16.float(), grad_out.clone()
        opt.step()
        scalars = [torch.tensor(lr / (1 - b1 ** t)), torch.tensor(math.sqrt(1 - b2 ** t)), torch.tensor(1 - lr * wd)]
        for name, fn in (("eager", adamw_update), ("compiled", _fused_update())):
            masters, m, v, works = states[name]
            fn(masters, [grad16, grad_out], m, v, works, *scalars, b1, b2, eps)
            assert torch.allclose(masters[0], ref.detach(), rtol=1e-5, atol=1e-7), (name, t)
            assert torch.allclose(masters[1], ref_out.detach(), rtol=1e-5, atol=1e-7), (name, t)
            assert torch.equal(works[0], masters[0].bfloat16())


@pytest.mark.parametrize("members", [1, 3])
def test_master_weight_training_matches_autocast_training(members):
    """Working copies + master weights compute what autocast + torch's fused AdamW compute."""
    from milo_lite.models.precision import MasterWeightAdamW, make_optimizer
    from milo_lite.models.ensemble import train_step
    x = torch.randn(members, 64, 4, generator=torch.Generator().manual_seed(1))
    y = torch.randn(members, 64, 3, generator=torch.Generator().manual_seed(2))
    active = torch.ones(members, dtype=torch.bool)
    ref = DynamicsEnsemble(3, 1, members, hidden=(32, 32))
    ours = copy.deepcopy(ref)
    opt_ref, opt_ours = make_optimizer(ref, 1e-3, 0.01), MasterWeightAdamW(ours, 1e-3, 0.01)
    for _ in range(6):
        l_ref = train_step(ref, opt_ref, x, y, active, torch.bfloat16)
        l_ours = train_step(ours, opt_ours, x, y, active, torch.bfloat16)
        assert torch.allclose(l_ours, l_ref, rtol=1e-3)
    for p, q in zip(ours.parameters(), ref.parameters()):
        assert torch.allclose(p, q, atol=1e-5)
    assert not torch.equal(ours.layers[1].weight, DynamicsEnsemble(3, 1, members, hidden=(32, 32)).layers[1].weight)


def test_a_failing_compile_falls_back_to_autocast(monkeypatch):
    """Where torch.compile cannot run, 'auto' keeps autocast + fused AdamW and 'on' runs the update eagerly."""
    from milo_lite.models import precision

    def no_compiler(fn, **kw):
        def fail(*args):
            raise RuntimeError("no C++ compiler")
        return fail
    monkeypatch.setattr(precision, "_FUSED_UPDATE", [])
    monkeypatch.setattr(torch, "compile", no_compiler)
    monkeypatch.setenv("MILO_BF16", "native")   # the fallback concerns native bf16 (emulated bf16 never compiles)
    big = DynamicsEnsemble(3, 1, 4, hidden=(1024, 1024))
    with pytest.warns(UserWarning, match="no C\\+\\+ compiler"):
        assert not precision.use_master_weights("auto", big, torch.bfloat16)
    assert precision.use_master_weights("on", big, torch.bfloat16)
    assert precision.MasterWeightAdamW(big, 1e-3).update is precision.adamw_update


def test_master_weight_setting():
    from milo_lite.models.precision import (MasterWeightAdamW, _fused_update, bf16_emulated, use_master_weights)
    from milo_lite.models.ensemble import holdout_mse, train_step
    small, big = DynamicsEnsemble(3, 1, 2, hidden=(16, 16)), DynamicsEnsemble(3, 1, 4, hidden=(1024, 1024))
    assert not use_master_weights("auto", small, torch.bfloat16)
    assert use_master_weights("auto", big, torch.bfloat16) == (   # the paper's size; emulated bf16 has no copies
        _fused_update() is not None and not bf16_emulated("cpu"))
    assert not use_master_weights("auto", big, torch.float32)       # master weights only serve bfloat16
    assert use_master_weights("on", small, torch.bfloat16) and not use_master_weights("off", big, torch.bfloat16)
    assert not use_master_weights("on", DynamicsEnsemble(3, 1, 2, hidden=()), torch.bfloat16)   # no hidden layer
    with pytest.raises(ValueError, match="master_weights must be"):
        use_master_weights("yes", small, torch.bfloat16)
    with pytest.raises(ValueError, match="trains its own model, in bfloat16"):
        train_step(small, MasterWeightAdamW(small, 1e-3), torch.zeros(2, 4, 4), torch.zeros(2, 4, 3),
                   torch.ones(2, dtype=torch.bool), torch.float32)
    # a whole fit with and without, members stopping early (patience 1) and the best snapshots restored
    s, a, s2 = toy_transitions()
    models, reports = [], []
    for mw in ("on", "off"):
        models.append(DynamicsEnsemble(3, 1, 2, hidden=(32, 32)))
        reports.append(fit_ensemble(models[-1], s, a, s2, EnsembleFitConfig(
            epochs=30, batch_size=32, lr=3e-2, patience=1, precision="bfloat16", master_weights=mw)))
    assert all(len(r.history) < 30 for r in reports)     # the members did stop
    assert reports[0].best_epoch == reports[1].best_epoch
    assert np.allclose(reports[0].best_holdout_mse, reports[1].best_holdout_mse, rtol=1e-3)
    for p, q in zip(models[0].parameters(), models[1].parameters()):
        assert torch.allclose(p, q, atol=1e-4)
    hold = torch.randperm(len(s), generator=torch.Generator().manual_seed(0))[:round(0.1 * len(s))]
    assert np.allclose(holdout_mse(models[0], s[hold], a[hold], s2[hold]), reports[0].best_holdout_mse, rtol=1e-5)


def test_discrepancy_matches_pair_loop():
    preds = torch.randn(5, 50, 4, generator=torch.Generator().manual_seed(1))
    brute = torch.zeros(50)
    for i in range(5):
        for j in range(i + 1, 5):
            brute = torch.maximum(brute, (preds[i] - preds[j]).norm(dim=-1))
    assert torch.allclose(max_pairwise_discrepancy(preds), brute, atol=1e-5)


def test_penalty_is_normalised_and_clipped():
    s, a, s2 = toy_transitions()
    ens = DynamicsEnsemble(3, 1, 3, hidden=(16,))
    fit_ensemble(ens, s, a, s2, EnsembleFitConfig(epochs=3, lr=1e-3))
    pen = EnsembleDiscrepancy.fit(ens, s, a)
    b = pen(s, a)
    assert b.max() <= 1.0 and torch.isclose(b.max(), torch.tensor(1.0))
    far = pen(s * 50, a * 50)
    assert (far <= 1.0).all() and far.mean() > b.mean()


def test_closed_form_discriminator_is_the_argmax_over_the_unit_ball():
    g = torch.Generator().manual_seed(2)
    rff = mmd.RandomFourierFeatures.create(3, 64, 1.0, g)
    phi_p, phi_e = rff(torch.randn(300, 3, generator=g) + 0.5), rff(torch.randn(200, 3, generator=g))
    gap = phi_p.mean(0) - phi_e.mean(0)
    w = mmd.discriminator(phi_p, phi_e)
    # numerical argmax: projected gradient ascent from random starts, and random unit vectors
    best = -1.0
    for start in range(5):
        v = torch.randn(64, generator=g)
        v = v / v.norm()
        for _ in range(200):
            v = v + 0.1 * gap
            v = v / v.norm().clamp(min=1.0)
        best = max(best, float(v @ gap))
    rand = torch.randn(20000, 64, generator=g)
    rand = rand / rand.norm(dim=1, keepdim=True)
    assert float(w @ gap) >= best - 1e-6 and float(w @ gap) >= float((rand @ gap).max())
    assert math.isclose(float(w @ gap), mmd.mmd(phi_p, phi_e), rel_tol=1e-5)


def test_gaussian_rff_converges_to_rbf_kernel():
    g = torch.Generator().manual_seed(3)
    x, y = torch.randn(40, 2, generator=g), torch.randn(40, 2, generator=g)
    exact = mmd.rbf_kernel(x, y, 1.3)
    errs = []
    for D in (64, 1024, 16384):
        rff = mmd.RandomFourierFeatures.create(2, D, 1.3, g)
        errs.append(float((rff(x) @ rff(y).T - exact).abs().max()))
    assert errs[0] > errs[1] > errs[2] and errs[2] < 0.05
    uni = mmd.RandomFourierFeatures.create(2, 16384, 1.3, g, kind="uniform")
    assert float((uni(x) @ uni(y).T - exact).abs().max()) > 0.1   # the authors' variant is another kernel


def test_conjugate_gradient_solves_spd_system():
    g = torch.Generator().manual_seed(4)
    M = torch.randn(20, 20, generator=g, dtype=torch.float64)
    A = M @ M.T + 0.5 * torch.eye(20, dtype=torch.float64)
    b = torch.randn(20, generator=g, dtype=torch.float64)
    x = conjugate_gradient(lambda v: A @ v, b, iters=60)
    assert torch.allclose(x, torch.linalg.solve(A, b), atol=1e-8)


def test_gae_matches_a_plain_loop():
    g = torch.Generator().manual_seed(5)
    r, v = torch.randn(2, 6, generator=g), torch.randn(2, 7, generator=g)
    dones = torch.zeros(2, 6)
    dones[1, 3] = 1
    mask = torch.ones(2, 6)
    mask[1, 4:] = 0
    adv, _ = gae(r, v, dones, mask, 0.9, 0.8)
    for b in range(2):
        T = int(mask[b].sum())
        for t in range(T):
            expect, coef = 0.0, 1.0
            for k in range(t, T):
                boot = 0.0 if dones[b, k] else v[b, k + 1]
                expect += coef * (r[b, k] + 0.9 * boot - v[b, k])
                if dones[b, k]:
                    break
                coef *= 0.9 * 0.8
            assert math.isclose(float(adv[b, t]), float(expect), rel_tol=1e-5, abs_tol=1e-6)


def test_trpo_step_respects_the_kl_bound():
    g = torch.Generator().manual_seed(6)
    pol = GaussianPolicy(3, 2, generator=g)
    obs, act, adv = torch.randn(500, 3, generator=g), torch.randn(500, 2, generator=g), torch.randn(500, generator=g)
    for max_kl in (1e-3, 1e-2, 5e-2):
        p = copy.deepcopy(pol)
        with torch.no_grad():
            mean0, ls0 = p.mean(obs), p.std_log()
        info = npg_step(p, obs, act, adv, NPGConfig(max_kl=max_kl, bc_coef=0.1), obs[:50], act[:50])
        with torch.no_grad():
            kl = float(p.kl_from(obs, mean0, ls0))
        assert info["accepted"] and kl <= max_kl + 1e-9 and math.isclose(kl, info["kl"], rel_tol=1e-4)


@pytest.mark.slow
def test_npg_on_true_pendulum_is_within_10_percent_of_cem_planner():
    from milo_lite.engine.npg import policy_update
    from planners import cem_mpc_returns   # the reference planner lives with the tests
    g = torch.Generator().manual_seed(0)
    env = Pendulum()
    pol = GaussianPolicy(2, 1, log_std_init=0.0, generator=g, features=PendulumFeatures())
    val = ValueFunction(2, hidden=(64, 64), features=PendulumFeatures(), generator=g)
    ncfg = NPGConfig(max_kl=0.02, bc_coef=0.0)
    pcfg = PGConfig(gamma=0.99, gae_lambda=0.95, value_epochs=5, value_lr=1e-3, value_batch=256)
    for _ in range(50):     # seeds 0-2 reach -167..-168 by 50 iterations (random policy: about -690)
        b = rollout(env, lambda s: pol.sample(s, g), env.reset(100, g), g)
        policy_update(pol, val, b, env.reward(b.s, b.a), ncfg, pcfg, generator=g)
    ge = torch.Generator().manual_seed(99)
    s0 = env.reset(60, ge)
    ev = rollout(env, lambda s: pol.mean(s), s0, torch.Generator().manual_seed(7))
    npg_ret = float(env.reward(ev.s, ev.a).sum(1).mean())
    cem_ret = float(cem_mpc_returns(env, s0, torch.Generator().manual_seed(7)).mean())
    assert npg_ret >= cem_ret - 0.1 * abs(cem_ret), (npg_ret, cem_ret)


def small_milo(out_dir, iterations, seed=0, terminated_fn=None, **cfg_kw):
    s, a, s2 = toy_transitions(300)
    ens = DynamicsEnsemble(3, 1, 2, hidden=(16,), member_seeds=[1, 2])
    fit_ensemble(ens, s, a, s2, EnsembleFitConfig(epochs=3, lr=1e-3))
    pol = GaussianPolicy(3, 1, generator=torch.Generator().manual_seed(seed))
    val = ValueFunction(3, hidden=(16,), generator=torch.Generator().manual_seed(seed + 1))
    cfg = MiloConfig(iterations=iterations, rollouts_per_iter=8, horizon=5, n_features=32, seed=seed,
                     checkpoint_every=2, progress=False, bc_warm_start=BCConfig(loss="mse", epochs=1),
                     npg=NPGConfig(max_kl=0.05, cg_iters=5), **cfg_kw)
    return Milo(ens, {"s": s, "a": a}, {"s": s[:40], "a": a[:40]}, pol, val, cfg, out_dir=out_dir,
                terminated_fn=terminated_fn)


def test_min_samples_rolls_out_until_the_step_budget():
    """With min_samples, batches of trajectories are added until the steps reach it (the authors'
    sampler); the first batch is the one a run without it draws, and concat pads with masked zeros."""
    ends_early = lambda s: s[:, 0].abs() > 0.3           # most toy trajectories end within a step or two
    one = small_milo(None, 1, terminated_fn=ends_early).sample()
    assert len(one.mask) == 8 and one.n_steps < 30     # one batch: 8 trajectories, far fewer than 8 x 5 steps
    filled = small_milo(None, 1, terminated_fn=ends_early, min_samples=60).sample()
    assert filled.n_steps >= 60 and len(filled.mask) > 8
    T = one.mask.shape[1]
    for x, y in ((filled.s, one.s), (filled.a, one.a), (filled.mask, one.mask), (filled.done, one.done),
                 (filled.extra["penalty"], one.extra["penalty"])):
        assert torch.equal(x[:8, :T], y)                   # the same random stream: the same first batch
    assert not filled.mask[:8, T:].any()                  # the first batch's rows, padded
    # concat: the longer batch first, so the shorter one is padded; its rows keep their values and
    # every padded entry, of every field, is zero
    from milo_lite.engine.rollouts import concat
    assert filled.mask.shape[1] > T
    both = concat([filled, one])
    n_f = len(filled.mask)
    assert both.mask.shape == (n_f + 8, filled.mask.shape[1]) and both.n_steps == one.n_steps + filled.n_steps
    assert both.horizon == one.horizon == 5
    for x, y in ((both.s, one.s), (both.a, one.a), (both.s_next, one.s_next), (both.mask, one.mask),
                 (both.done, one.done), (both.extra["penalty"], one.extra["penalty"])):
        assert torch.equal(x[n_f:, :T], y) and not x[n_f:, T:].any()
    assert torch.equal(both.s[:n_f], filled.s) and torch.equal(both.done[:n_f], filled.done)
    with pytest.raises(ValueError, match="min_samples"):
        small_milo(None, 1, min_samples=0)


def test_checkpoint_resume_reproduces_uninterrupted_run(tmp_path):
    full = small_milo(None, 6)
    full.run()
    part = small_milo(tmp_path / "run", 4)            # "killed" after 4 iterations
    part.run()
    resumed = small_milo(tmp_path / "run", 6)         # same command, longer budget: resumes at 4
    assert resumed.iteration == 4
    resumed.run()
    for p, q in zip(full.policy.parameters(), resumed.policy.parameters()):
        assert torch.equal(p, q)
    assert [r["mmd"] for r in full.history] == [r["mmd"] for r in resumed.history]
    assert (tmp_path / "run" / "history.csv").read_text().count("\n") == 7


def test_diverging_model_states_never_reach_the_policy_update():
    class Exploding:
        horizon = 6

        def step(self, s, a, g=None):
            out = s * 10.0
            out[0] = float("inf")            # row 0 diverges at once
            return out

        def terminated(self, s):
            return ~torch.isfinite(s).all(dim=-1)

    from milo_lite.engine.npg import policy_update
    b = rollout(Exploding(), lambda s: torch.zeros(len(s), 1), torch.ones(3, 3))
    assert torch.isfinite(b.s).all() and torch.isfinite(b.s_next).all()
    assert b.mask[0].tolist() == [1, 0, 0, 0, 0, 0] and b.done[0, 0] == 1
    pol, val = GaussianPolicy(3, 1), ValueFunction(3, hidden=(8,))
    info = policy_update(pol, val, b, torch.randn(b.mask.shape) * b.mask, NPGConfig(), PGConfig())
    assert math.isfinite(info["value_mse"]) and all(torch.isfinite(p).all() for p in val.parameters())


def test_model_rollouts_are_batched_and_follow_one_member():
    s, a, s2 = toy_transitions()
    ens = DynamicsEnsemble(3, 1, 3, hidden=(16,))
    fit_ensemble(ens, s, a, s2, EnsembleFitConfig(epochs=2, lr=1e-3))
    env = ModelEnv(ens, EnsembleDiscrepancy.fit(ens, s, a), horizon=4)
    g = torch.Generator().manual_seed(0)
    s0 = env.start(s[:10], g)
    acts = torch.zeros(10, 1)
    batch = rollout(env, lambda x: acts, s0, g)
    expect = ens.predict(s[:10], acts)[env.members, torch.arange(10)]
    assert torch.allclose(batch.s_next[:, 0], expect) and batch.extra["penalty"].shape == (10, 4)


def test_out_of_box_actions_step_the_model_as_their_clipped_version():
    """With action_clip the model, its penalty and MILO's cost see clamp(a), as the simulator would;
    the batch keeps the sampled action (its log-probability drives the policy gradient)."""
    s, a, s2 = toy_transitions()
    ens = DynamicsEnsemble(3, 1, 3, hidden=(16,))
    fit_ensemble(ens, s, a, s2, EnsembleFitConfig(epochs=2, lr=1e-3))
    pen = EnsembleDiscrepancy.fit(ens, s, a)
    wild = torch.linspace(-3, 3, 10)[:, None]                     # 6 of 10 outside [-1, 1]
    clipped = ModelEnv(ens, pen, horizon=1, action_clip=1.0)
    plain = ModelEnv(ens, pen, horizon=1)
    for env in (clipped, plain):
        env.start(s[:10], torch.Generator().manual_seed(0))       # the same members for both
    s_c, info_c = clipped.step(s[:10], wild)
    s_p, info_p = plain.step(s[:10], wild.clamp(-1, 1))
    assert torch.equal(s_c, s_p) and torch.equal(info_c["penalty"], info_p["penalty"])
    assert not torch.equal(plain.step(s[:10], wild)[0], s_p)      # without the clip the model sees 3
    batch = rollout(clipped, lambda x: wild, s[:10], torch.Generator().manual_seed(0))
    assert torch.equal(batch.a[:, 0], wild)
    # the cost's features read the clipped action
    cfg = MiloConfig(iterations=1, rollouts_per_iter=4, horizon=2, progress=False, action_clip=1.0,
                     bc_warm_start=BCConfig(epochs=0))
    m = Milo(ens, {"s": s, "a": a}, {"s": s[:20], "a": a[:20]}, GaussianPolicy(3, 1), ValueFunction(3, hidden=(8,)), cfg)
    seen = []
    m.cost_input = lambda x, u: seen.append(u) or torch.cat([x, u], -1)
    m.policy.sample = lambda x, g=None: torch.full((len(x), 1), 5.0)   # every action far outside
    m.step()
    assert float(seen[-1].abs().max()) == 1.0
    with pytest.raises(ValueError, match="action_clip"):
        ModelEnv(ens, pen, horizon=1, action_clip=-1.0)


@pytest.mark.parametrize("bad, match", [
    (dict(s=torch.randn(10, 4)), "last dimension 3"),
    (dict(a=torch.full((10, 1), float("nan"))), "NaN or infinite"),
    (dict(s=torch.zeros(0, 3), a=torch.zeros(0, 1), s2=torch.zeros(0, 3)), "empty"),
])
def test_bad_data_is_rejected(bad, match):
    s, a, s2 = toy_transitions(10)
    args = {"s": s, "a": a, "s2": s2} | bad
    with pytest.raises(ValueError, match=match):
        fit_ensemble(DynamicsEnsemble(3, 1, 2, hidden=(8,)), args["s"], args["a"], args["s2"],
                     EnsembleFitConfig(epochs=1))


def test_bad_hyperparameters_are_rejected():
    s, a, s2 = toy_transitions(20)
    with pytest.raises(ValueError, match="lr must be > 0"):
        fit_ensemble(DynamicsEnsemble(3, 1, 2, hidden=(8,)), s, a, s2, EnsembleFitConfig(lr=-1.0))
    with pytest.raises(ValueError, match="bandwidth must be > 0"):
        mmd.RandomFourierFeatures.create(3, 8, float("inf"), torch.Generator())
    with pytest.raises(ValueError, match="max_kl must be > 0"):
        npg_step(GaussianPolicy(3, 1), s, a, torch.zeros(20), NPGConfig(max_kl=0.0))
    with pytest.raises(ValueError, match="lambda_penalty"):
        mmd.milo_cost(torch.zeros(2), torch.zeros(2), 1.5)
    with pytest.raises(ValueError, match="BC actions must have last dimension 1"):
        behaviour_cloning(GaussianPolicy(3, 1), s, torch.zeros(20, 2))


def test_pendulum_is_exactly_a_knr():
    env = Pendulum()
    g = torch.Generator().manual_seed(0)
    s, a = env.reset(64, g), torch.randn(64, 1, generator=g) * 3
    c = env.cfg
    u = a[:, 0].clamp(-c.max_torque, c.max_torque)
    thdot = s[:, 1] + c.dt * (3 * c.g / (2 * c.l) * torch.sin(s[:, 0]) + 3 / (c.m * c.l**2) * u)
    expect = torch.stack([s[:, 0] + c.dt * thdot, thdot], dim=1)          # gymnasium's update, no speed clip
    assert torch.allclose(env.mean_next(s, a), expect, atol=1e-5)
    assert torch.allclose(env.mean_next(s, a), env.features(s, a) @ env.W_star.T)
    assert not env.terminated(s).any()


def test_datasets_are_deterministic_and_validated(tmp_path):
    import numpy as np
    from milo_lite.data.datasets import load_dataset, save_dataset
    from milo_lite.data.pendulum import make_datasets, new_policy
    env = Pendulum()
    e, b = new_policy(torch.Generator().manual_seed(0)), new_policy(torch.Generator().manual_seed(1))
    d1 = make_datasets(env, e, b, 500, n_expert_trajectories=3, seed=4)
    d2 = make_datasets(env, e, b, 500, n_expert_trajectories=3, seed=4)
    for k in ("s", "a", "s_next"):
        assert d1["offline"][k].tobytes() == d2["offline"][k].tobytes()
    p = save_dataset(tmp_path / "off", d1["offline"], {"seed": 4})
    back = load_dataset(p, "offline", 2, 1)
    assert np.array_equal(back["s"], d1["offline"]["s"]) and back["meta"]["seed"] == 4
    assert back["meta"]["n_transitions"] == 500
    # the sidecar vouches for the bytes: one flipped value is caught by the digest (MuJoCo's format)
    changed = {k: back[k].copy() for k in ("s", "a", "s_next")}
    changed["a"][3, 0] += 1.0
    np.savez(p, **changed)
    with pytest.raises(ValueError, match="'a' does not match the sha256"):
        load_dataset(p, "offline", 2, 1)
    assert load_dataset(p, "offline", 2, 1, check_digest=False)["a"][3, 0] == changed["a"][3, 0]
    with pytest.raises(ValueError, match="field 'a' has shape"):
        load_dataset(p, "offline", 2, 3)
    bad = dict(d1["offline"])
    bad["s"] = bad["s"].copy()
    bad["s"][0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        load_dataset(save_dataset(tmp_path / "bad", bad, {}), "offline", 2, 1)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_dataset(tmp_path / "missing", "offline", 2, 1)


KILL_SCRIPT = r'''
import os, signal, sys
sys.path.insert(0, {tests!r})
from test_engine import small_milo
m = small_milo({out!r}, 6)
m.eval_fn = lambda policy, it: os.kill(os.getpid(), signal.SIGKILL) if it == 5 else {{}}
m.run()
'''


def test_a_killed_run_resumes_to_the_uninterrupted_result(tmp_path):
    """SIGKILL in iteration 5 (after the checkpoint of iteration 4), then the same command again."""
    import subprocess
    import sys
    from pathlib import Path
    out = tmp_path / "killed"
    code = KILL_SCRIPT.format(tests=str(Path(__file__).parent), out=str(out))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True)
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]
    resumed = small_milo(out, 6)
    assert resumed.iteration == 4
    resumed.run()
    full = small_milo(None, 6)
    full.run()
    for p, q in zip(full.policy.parameters(), resumed.policy.parameters()):
        assert torch.equal(p, q)


def test_ensemble_save_load_roundtrip(tmp_path):
    from milo_lite.models.ensemble import load_ensemble, save_ensemble
    s, a, s2 = toy_transitions()
    ens = DynamicsEnsemble(3, 1, 2, hidden=(16,), member_seeds=[3, 4])
    fit_ensemble(ens, s, a, s2, EnsembleFitConfig(epochs=2, lr=1e-3))
    save_ensemble(ens, tmp_path / "ens.pt")
    back = load_ensemble(tmp_path / "ens.pt")
    assert torch.equal(back.predict(s, a), ens.predict(s, a)) and back.member_seeds == [3, 4]


def test_quantile_bandwidth_matches_all_pairs():
    g = torch.Generator().manual_seed(8)
    x = torch.randn(150, 3, generator=g)
    d = torch.cdist(x, x)
    all_pairs = d[torch.triu(torch.ones(150, 150, dtype=torch.bool), 1)]
    exact = float(torch.quantile(all_pairs, 0.2))
    est = mmd.quantile_bandwidth(x, 0.2, n_pairs=200_000, generator=g)
    assert abs(est - exact) < 0.02 * exact


def test_precision_follows_milo_precision_and_the_cpu(monkeypatch):
    """MILO_PRECISION overrides the hardware's choice; a CPU without AMX never defaults to bf16."""
    from milo_lite.models import precision
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True, raising=False)
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    monkeypatch.delenv("MILO_PRECISION", raising=False)
    assert precision.default_precision("cpu") == torch.bfloat16
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")            # oneDNN held below AMX: bf16 is slow
    assert precision.default_precision("cpu") == torch.float32
    monkeypatch.setenv("MILO_BF16", "native")                   # native bf16 there: warned
    with pytest.warns(RuntimeWarning, match="without AMX"):
        assert precision.resolve_precision("bfloat16", "cpu") == torch.bfloat16
    monkeypatch.delenv("MILO_BF16")                             # emulated: float32 speed, no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert precision.resolve_precision("bfloat16", "cpu") == torch.bfloat16
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA")
    monkeypatch.setenv("MILO_PRECISION", "float32")
    assert precision.default_precision("cpu") == precision.resolve_precision("auto", "cpu") == torch.float32
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    monkeypatch.setenv("MILO_PRECISION", "bfloat16")
    assert precision.default_precision("cpu") == torch.bfloat16
    monkeypatch.delenv("MILO_PRECISION")
    assert precision.default_precision("cpu") == torch.float32
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "DEFAULT")         # oneDNN's own name for no limit
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True, raising=False)
    assert precision.default_precision("cpu") == torch.bfloat16 and precision.fast_bf16_cpu()
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA")
    monkeypatch.setenv("MILO_PRECISION", "fp16")
    with pytest.raises(ValueError, match="MILO_PRECISION must be"):
        precision.default_precision("cpu")


def _bf16_reference(model, x):
    """The hidden layers as AMX computes them, in float64: bf16 operands, an exact-ish sum, one rounding."""
    r = lambda t: t.to(torch.bfloat16).double()
    h = x.double()
    for layer in model.layers[:-1]:
        h = torch.relu(r(torch.baddbmm(r(layer.bias), r(h), r(layer.weight))))
    return h


def test_bf16_emulation_is_bf16_operands_float32_sums_one_rounding(monkeypatch):
    """MILO_BF16 picks native or emulated bf16 layers; the emulated hidden activations equal a float64
    computation from bf16-rounded operands, rounded once per layer, up to one bf16 ulp where the
    float32 sum's order flips a rounding; on an AMX CPU they match native bf16 the same way."""
    from milo_lite.models import precision
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    monkeypatch.delenv("MILO_BF16", raising=False)
    assert precision.bf16_emulated("cpu") and precision.precision_name(torch.bfloat16, "cpu") == "bfloat16_emulated"
    assert not precision.bf16_emulated("cuda") and precision.precision_name(torch.float32, "cpu") == "float32"
    monkeypatch.setenv("MILO_BF16", "native")
    assert not precision.bf16_emulated("cpu") and precision.precision_name(torch.bfloat16, "cpu") == "bfloat16"
    monkeypatch.setenv("MILO_BF16", "sometimes")
    with pytest.raises(ValueError, match="MILO_BF16 must be"):
        precision.bf16_emulated("cpu")
    monkeypatch.undo()
    model = DynamicsEnsemble(11, 3, 3, hidden=(256, 256), member_seeds=[5, 6, 7])
    x = torch.randn(3, 200, 14, generator=torch.Generator().manual_seed(0))
    monkeypatch.setenv("MILO_BF16", "emulate")
    emulated = model.hidden_features(x, torch.bfloat16).double()
    ref = _bf16_reference(model, x)
    assert (emulated == ref).double().mean() > 0.999
    assert ((emulated - ref).abs() <= 2.0 ** -7 * ref.abs()).all()     # one bf16 ulp is <= 2^-7 of the value
    assert (emulated != model.hidden_features(x).double()).any()         # not float32 after all
    assert torch.equal(model(x, torch.bfloat16), model.layers[-1](emulated.float()))
    if precision.fast_bf16_cpu():              # the native arithmetic it stands in for
        monkeypatch.setenv("MILO_BF16", "native")
        native = model.hidden_features(x, torch.bfloat16).double()
        assert (native == emulated).double().mean() > 0.999
        assert ((native - emulated).abs() <= 2.0 ** -7 * emulated.abs()).all()


def test_bf16_emulated_training_follows_native_bf16(monkeypatch):
    """One emulated bf16 fit ends where the native one does (AMX machines), while float32 differs more."""
    from milo_lite.models import precision
    if not precision.fast_bf16_cpu():
        pytest.skip("needs native fast bf16 (AMX) to compare with")
    s, a, s2 = toy_transitions()
    fits = {}
    for mode in ("native", "emulate"):
        monkeypatch.setenv("MILO_BF16", mode)
        m = DynamicsEnsemble(3, 1, 2, hidden=(64, 64))
        fits[mode] = (m, fit_ensemble(m, s, a, s2, EnsembleFitConfig(
            epochs=5, batch_size=32, lr=1e-2, patience=50, precision="bfloat16", master_weights="off")))
    monkeypatch.delenv("MILO_BF16")
    m32 = DynamicsEnsemble(3, 1, 2, hidden=(64, 64))
    r32 = fit_ensemble(m32, s, a, s2, EnsembleFitConfig(epochs=5, batch_size=32, lr=1e-2, patience=50,
                                                         precision="float32"))
    nat, emu = (np.array(fits[k][1].best_holdout_mse) for k in ("native", "emulate"))
    gap_emu = np.abs(emu - nat).max()       # measured: 0 (bit-equal) on a Xeon with AMX
    gap_32 = np.abs(np.array(r32.best_holdout_mse) - nat).max()      # measured: about 1%
    assert gap_emu <= 2e-3 * nat.max() and gap_emu < gap_32


def test_a_known_cost_takes_the_discriminators_place_and_the_loop_minimises_it():
    """Offline RL through the same loop: the cost is (1 - lambda) c + lambda b with the known c, c
    sees the clipped action and the model's next state, and NPG steps lower E[c] in the model."""
    seen = []

    def constant(s, a, s2):
        seen.append((s, a, s2))
        return torch.full(a.shape[:-1], 0.25)
    s, a, s2 = toy_transitions(300)
    ens = DynamicsEnsemble(3, 1, 2, hidden=(16,), member_seeds=[1, 2])
    fit_ensemble(ens, s, a, s2, EnsembleFitConfig(epochs=3, lr=1e-3))

    def loop(cost_fn, **kw):
        cfg = MiloConfig(iterations=kw.pop("iterations", 1), rollouts_per_iter=16, horizon=5, n_features=32,
                         progress=False, bc_warm_start=BCConfig(epochs=0), npg=NPGConfig(max_kl=0.05, cg_iters=5, bc_coef=0.0),
                         expert_start_fraction=0.0, **kw)
        return Milo(ens, {"s": s, "a": a}, {"s": s[:40], "a": a[:40]}, GaussianPolicy(3, 1, generator=torch.Generator().manual_seed(0)),
                    ValueFunction(3, hidden=(16,)), cfg, known_cost_fn=cost_fn)
    row = loop(constant, lambda_penalty=0.3, action_clip=0.5).step()
    (s_seen, a_seen, s2_seen), = seen
    assert float(a_seen.abs().max()) <= 0.5                                   # the clipped action
    # the next state is the rollout's: the state of the following step (no termination here), moved
    assert torch.equal(s2_seen[:, :-1], s_seen[:, 1:]) and not torch.equal(s2_seen, s_seen)
    assert row["mean_cost"] == pytest.approx(0.7 * 0.25 + 0.3 * row["mean_penalty"], rel=1e-5)
    # the loop minimises a known quadratic cost of the action: the policy's mean action shrinks
    quad = lambda s_, a_, s2_: ((a_ - 0.8) ** 2).sum(-1)
    m = loop(quad, iterations=15, use_penalty=False)
    probe = s[:200]
    before = float(((m.policy.mean(probe).detach() - 0.8) ** 2).mean())
    m.run()
    assert float(((m.policy.mean(probe).detach() - 0.8) ** 2).mean()) < 0.5 * before
    with pytest.raises(ValueError, match="shape"):
        loop(lambda s_, a_, s2_: a_).step()                                   # (B, T, 1): not one cost per step
    with pytest.raises(ValueError, match="cost_clip"):
        loop(quad, cost_clip="authors")
    with pytest.raises(TypeError, match="known_cost_fn"):
        loop(3.0)


def test_milo_takes_a_penalty_object_and_defaults_to_the_models_own():
    """The default penalty is the ensemble's normalised disagreement: passing it explicitly gives the
    same run; any other b(s, a) is what the rollouts and the cost then see."""
    s, a, s2 = toy_transitions(300)
    ens = DynamicsEnsemble(3, 1, 2, hidden=(16,), member_seeds=[1, 2])
    fit_ensemble(ens, s, a, s2, EnsembleFitConfig(epochs=3, lr=1e-3))

    def loop(**kw):
        cfg = MiloConfig(iterations=2, rollouts_per_iter=8, horizon=4, n_features=32, progress=False,
                         bc_warm_start=BCConfig(epochs=0), npg=NPGConfig(max_kl=0.05, cg_iters=5))
        return Milo(ens, {"s": s, "a": a}, {"s": s[:40], "a": a[:40]},
                    GaussianPolicy(3, 1, generator=torch.Generator().manual_seed(0)),
                    ValueFunction(3, hidden=(8,), generator=torch.Generator().manual_seed(1)), cfg, **kw)
    default = loop().run()
    explicit = loop(penalty=EnsembleDiscrepancy.fit(ens, s, a)).run()
    assert json_rows(default) == json_rows(explicit)
    const = loop(penalty=lambda s_, a_: torch.full((len(s_),), 0.25)).run()
    assert all(r["mean_penalty"] == pytest.approx(0.25) for r in const)
    # a state-dependent b is evaluated on the rollout's own states, and the cost charges lambda * b
    seen_b, seen_c = [], []

    def pen(s_, a_):
        seen_b.append(s_.clone())
        return s_[:, 0] ** 2

    def zero_cost(s_, a_, s2_):
        seen_c.append(s_.clone())
        return torch.zeros(s_.shape[:-1])
    m = loop(penalty=pen, known_cost_fn=zero_cost)
    row = m.step()
    states = torch.stack(seen_b, 1)                      # (B, T, d): one call per step
    assert torch.equal(states, seen_c[0])
    b = (states[..., 0] ** 2).mean()
    assert row["mean_penalty"] == pytest.approx(float(b), rel=1e-5)
    assert row["mean_cost"] == pytest.approx(m.cfg.lambda_penalty * float(b), rel=1e-5)
    with pytest.raises(TypeError, match="penalty"):
        loop(penalty=0.25)


def json_rows(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


class _Interrupt(Exception):
    pass


@pytest.mark.parametrize("precision,master", [("float32", "off"), ("bfloat16", "on")])
def test_a_killed_ensemble_fit_resumes_from_its_checkpoint_bit_for_bit(tmp_path, precision, master):
    """Stopped after epoch 3 (an exception from the epoch log) and called again with the same
    checkpoint, the fit ends with exactly the weights, best epochs and history of an uninterrupted
    one, with torch's AdamW and with the master-weight AdamW."""
    s, a, s2 = toy_transitions()
    cfg = EnsembleFitConfig(epochs=10, batch_size=64, lr=0.3, patience=1, bootstrap=True, precision=precision,
                            master_weights=master)
    ref = DynamicsEnsemble(3, 1, 3, hidden=(16, 16), member_seeds=[5, 6, 7])
    rep_ref = fit_ensemble(ref, s, a, s2, cfg)

    def stop_at_3(row):
        if row["epoch"] == 3:
            raise _Interrupt
    ckpt = tmp_path / "fit.pt"
    first = DynamicsEnsemble(3, 1, 3, hidden=(16, 16), member_seeds=[5, 6, 7])
    with pytest.raises(_Interrupt):
        fit_ensemble(first, s, a, s2, cfg, log=stop_at_3, checkpoint=ckpt)
    assert ckpt.exists()
    again = DynamicsEnsemble(3, 1, 3, hidden=(16, 16), member_seeds=[5, 6, 7])   # a new process's model
    rep = fit_ensemble(again, s, a, s2, cfg, checkpoint=ckpt)
    assert rep.resumed_from_epoch == 3 and rep_ref.resumed_from_epoch == 0
    assert rep.best_epoch == rep_ref.best_epoch and rep.best_holdout_mse == rep_ref.best_holdout_mse
    assert rep.history == rep_ref.history
    # the checkpoint held a stopped member and a running one, and every member stopped before the end
    assert 0 < sum(rep_ref.history[2]["active"]) < 3 and len(rep_ref.history) < cfg.epochs
    for p, q in zip(again.state_dict().values(), ref.state_dict().values()):
        assert torch.equal(p, q)
    # the finished checkpoint resumes to the same end without training
    once_more = DynamicsEnsemble(3, 1, 3, hidden=(16, 16), member_seeds=[5, 6, 7])
    assert fit_ensemble(once_more, s, a, s2, cfg, checkpoint=ckpt).history == rep_ref.history
    for p, q in zip(once_more.state_dict().values(), ref.state_dict().values()):
        assert torch.equal(p, q)


def test_a_resumed_ensemble_fit_reports_the_time_of_every_segment(tmp_path):
    """The report's wall_s of a resumed fit adds the killed segment's time (kept in the checkpoint) to
    the resumed call's: the first segment sleeps 0.5 s after epochs 1 and 2, the second does not."""
    import time
    s, a, s2 = toy_transitions()
    cfg = EnsembleFitConfig(epochs=6, batch_size=64, patience=100)

    def slow_then_stop(row):
        if row["epoch"] == 3:
            raise _Interrupt
        time.sleep(0.5)
    ckpt = tmp_path / "fit.pt"
    with pytest.raises(_Interrupt):
        fit_ensemble(DynamicsEnsemble(3, 1, 2, hidden=(8,)), s, a, s2, cfg, log=slow_then_stop, checkpoint=ckpt)
    t0 = time.perf_counter()
    rep = fit_ensemble(DynamicsEnsemble(3, 1, 2, hidden=(8,)), s, a, s2, cfg, checkpoint=ckpt)
    second = time.perf_counter() - t0
    assert rep.resumed_from_epoch == 3
    assert rep.wall_s >= second + 1.0 - 0.05      # both sleeps of the first segment, and the second's own time


def test_an_ensemble_fit_checkpoint_of_another_fit_is_refused(tmp_path):
    from milo_lite.io import FileCheckError
    s, a, s2 = toy_transitions()
    ckpt = tmp_path / "fit.pt"
    cfg = EnsembleFitConfig(epochs=2, batch_size=64, lr=1e-3)
    fit_ensemble(DynamicsEnsemble(3, 1, 2, hidden=(8,)), s, a, s2, cfg, checkpoint=ckpt)
    for other, data in ((replace(cfg, lr=2e-3), (s, a, s2)), (cfg, (s, a, s2 + 1.0))):
        with pytest.raises(FileCheckError, match=f"{ckpt}.*another fit"):
            fit_ensemble(DynamicsEnsemble(3, 1, 2, hidden=(8,)), *data, other, checkpoint=ckpt)
    with pytest.raises(FileCheckError, match="another fit"):     # other member seeds
        fit_ensemble(DynamicsEnsemble(3, 1, 2, hidden=(8,), member_seeds=[3, 4]), s, a, s2, cfg, checkpoint=ckpt)
    ckpt.write_bytes(b"not a checkpoint")
    with pytest.raises(FileCheckError, match=f"{ckpt}"):
        fit_ensemble(DynamicsEnsemble(3, 1, 2, hidden=(8,)), s, a, s2, cfg, checkpoint=ckpt)
