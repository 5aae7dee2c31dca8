"""The penalty in practice: the share of lambda b in MILO's objective, the kernel chapters' runs
with their penalty kept, and the script at a tiny budget."""
import json

import pytest
import torch

from milo_lite.engine import mmd
from milo_lite.engine.penalties import loop_penalty_terms, penalty_share
from milo_lite.experiments import kernel as kernel_exp
from milo_lite.experiments.pendulum import pendulum_loop
from milo_lite.utils import torch_threads

TINY = kernel_exp.KernelConfig(seeds=[0], milo=pendulum_loop(iterations=2, rollouts_per_iter=8), eval_every=1,
                               eval_episodes=3, gp_n_offline=150, gp_hyper_points=60)


def test_with_a_unit_norm_w_the_imitation_term_is_the_mmd():
    """E_pi[f] - E_e[f] with the maximising unit-norm w equals the logged MMD, which is why the
    share compares lambda b with (1 - lambda) MMD."""
    g = torch.Generator().manual_seed(0)
    phi_pi, phi_e = torch.randn(300, 16, generator=g) + 0.3, torch.randn(200, 16, generator=g)
    w = mmd.discriminator(phi_pi, phi_e, normalize=True)
    gap = float((phi_pi @ w).mean() - (phi_e @ w).mean())
    assert gap == pytest.approx(mmd.mmd(phi_pi, phi_e), rel=1e-5)
    assert gap == pytest.approx(float((phi_pi.mean(0) - phi_e.mean(0)).norm()), rel=1e-5)


def test_the_share_by_hand():
    assert penalty_share(0.5, 1.0, 1.0) == 0.5
    assert penalty_share(0.25, 0.3, -0.2) == pytest.approx(0.075 / (0.075 + 0.15))
    assert penalty_share(0.0, 5.0, 1.0) == 0.0 and penalty_share(0.5, 0.0, 0.0) == 0.0
    hist = [{"mean_penalty": b, "mmd": m, "mean_cost": 9.0} for b, m in ((9.0, 9.0), (0.2, 0.1), (0.4, 0.3))]
    t = loop_penalty_terms(hist, 0.5, last=2)             # the first row is left out
    assert (t["b"], t["mmd"], t["iterations"]) == (pytest.approx(0.3), pytest.approx(0.2), 2)
    assert t["share"] == pytest.approx(0.15 / (0.15 + 0.1))
    with pytest.raises(ValueError, match="lambda"):
        loop_penalty_terms(hist, 1.0)
    with pytest.raises(ValueError, match="empty"):
        loop_penalty_terms([], 0.5)
    with pytest.raises(ValueError, match="arm"):
        kernel_exp._penalty_seed(TINY, 0, "milo")


def _run_script(sc, out) -> dict:
    """Run a study script at its patched tiny config; its result file, whose provenance is checked."""
    assert sc.main(["--preset", "smoke", "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    r = json.loads(out.read_text())
    for key in ("preset", "command", "seeds", "wall_time_s", "config", "cpu", "versions"):
        assert key in r, key
    return r


def test_the_script_keeps_the_kernel_chapters_runs_and_their_penalty(data_script, monkeypatch, tmp_path):
    """The KNR arm is the KNR chapter's MILO run and the GP arm the GP chapter's, to the last bit;
    without b the GP run differs; the file holds what a result file must."""
    sc = data_script("penalty_in_practice")
    monkeypatch.setattr(sc.kernel_exp, "config_for_preset", lambda preset: TINY)
    out = tmp_path / "p.json"
    r = _run_script(sc, out)
    p = r["penalty"]
    with torch_threads(1):   # as the script's jobs
        knr = kernel_exp._knr_seed(TINY, 0, "milo")["milo"]["final"]
        gp = kernel_exp._gp_seed(TINY, 0, "milo_gp")["milo_gp"]["final"]
    assert p["knr"]["values"] == [knr] and p["gp"]["values"] == [gp]
    assert p["gp_no_penalty"]["values"] != p["gp"]["values"]
    for arm in kernel_exp.PENALTY_ARMS:
        assert 0 < p[arm]["share"]["mean"] < 1 and p[arm]["lambda"] == TINY.milo.lambda_penalty
    assert not (tmp_path / "p.json.partial.json").exists()


def test_the_tabular_share_splits_milos_optimal_objective():
    """E_d[b] / (E_d[b] + IPM) at the LP optimum: times the objective (eq. (1), by milo_objective) it
    gives back E_d[b] computed from the occupancy; the LP without b has a larger IPM term."""
    import numpy as np
    from milo_lite.tabular import experiments as tabular_exp
    from milo_lite.tabular.mdp import occupancy
    from milo_lite.tabular.milo import milo_objective
    cfg = tabular_exp.config_for_preset("smoke")
    shares = tabular_exp.penalty_shares(cfg, seeds=[0, 1])
    for seed, share in zip([0, 1], shares):
        pb = tabular_exp.make_problem(seed, n_good=cfg.pc_n_good, H=cfg.pc_H, n_e=cfg.pc_n_e, n_o=cfg.pc_n_o, lam=cfg.lam,
                                      delta=cfg.delta, detour=True, p_expert=cfg.pc_p_expert, sigma_form=cfg.sigma_form)
        pi = tabular_exp.fit_policy(pb, "milo")
        obj = milo_objective(pb.model_mdp, pi, pb.b, pb.d_e)
        e_b = float((occupancy(pb.model_mdp, pi).mean(axis=0) * pb.b).sum())
        assert 0 < share < 1 and share * obj == pytest.approx(e_b, rel=1e-9)
        free = tabular_exp.fit_policy(pb, "milo_no_penalty")
        ipm_free = milo_objective(pb.model_mdp, free, np.zeros_like(pb.b), pb.d_e)
        assert ipm_free <= obj - e_b + 1e-9      # without b the LP matches d_e at least as closely


def test_the_ensemble_row_keeps_the_practical_chapters_milo_run(data_script, monkeypatch, tmp_path):
    """The ensemble arm's final return and curve are the practical chapter's MILO run with b, to the
    last bit; its share is lambda b / ((1 - lambda) mmd + lambda b) of its own logged terms; the file
    holds what a result file must."""
    from milo_lite.experiments import pendulum as pendulum_exp
    tiny = pendulum_exp.PendulumMiloConfig(seeds=[0], n_offline=600, n_expert=50, ensemble_hidden=(16, 16),
                                           fit=pendulum_exp.pendulum_fit(epochs=2), eval_every=1,
                                           milo=pendulum_exp.pendulum_loop(iterations=2, rollouts_per_iter=6),
                                           eval_episodes=2)
    sc = data_script("penalty_ensemble")
    monkeypatch.setattr(sc.pendulum_exp, "config_for_preset", lambda preset: tiny)
    r = _run_script(sc, tmp_path / "e.json")
    e = r["penalty"]["ensemble"]
    with torch_threads(1):   # as the script's jobs
        chapter = pendulum_exp._seed_runs(tiny, 0, "milo")
    assert json.dumps(e["curves"][0]) == json.dumps(chapter["milo"]) and e["values"] == [chapter["milo"][-1]]
    b, f, lam = e["b"]["mean"], e["mmd"]["mean"], e["lambda"]
    assert lam == tiny.milo.lambda_penalty and 0 < e["share"]["mean"] < 1
    assert e["share"]["mean"] == pytest.approx(penalty_share(lam, b, f))
    assert set(r["penalty"]["references"]["ensemble"]) == {"expert", "behaviour"}
