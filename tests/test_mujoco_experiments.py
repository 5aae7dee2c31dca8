"""MILO and the baselines on MuJoCo at a tiny budget: evaluation against a plain simulator loop,
bit-identical reruns of reproduce.py, the summary's statistics, ValueDICE's mixture term."""
import json
import math
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("milo_lite.envs.mujoco", exc_type=ImportError)
from milo_lite.envs import mujoco as envs  # noqa: E402
from milo_lite.experiments import mujoco as mujoco_exp  # noqa: E402
from milo_lite.models.ensemble import DynamicsEnsemble  # noqa: E402
from milo_lite.engine.npg import ValueFunction  # noqa: E402
from milo_lite.baselines.valuedice import log_mixture_mean_exp  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_evaluate_matches_a_plain_simulator_loop():
    cfg = mujoco_exp.config_for("Hopper", "smoke")
    pol = mujoco_exp.new_policy("Hopper", cfg, seed=3)
    with torch.no_grad():
        pol.net[-1].bias.fill_(0.4)   # a policy that does something
    got = mujoco_exp.evaluate("Hopper", pol, 3, seed=11)
    env = envs.make("Hopper")
    for i in range(3):
        o, _ = env.reset(seed=11 + i)
        ret, done = 0.0, False
        while not done:
            with torch.no_grad():
                a = pol.mean(torch.as_tensor(o, dtype=torch.float32)[None])[0].numpy()
            o, r, term, trunc, _ = env.step(np.clip(a, -1, 1))
            ret, done = ret + r, term or trunc
        assert got["returns"][i] == pytest.approx(ret, rel=1e-12)


def test_log_mixture_mean_exp():
    g = torch.Generator().manual_seed(0)
    d1, d2 = 5 * torch.randn(40, generator=g, dtype=torch.float64), 5 * torch.randn(60, generator=g, dtype=torch.float64)
    for alpha in (0.0, 0.1, 0.7):
        direct = math.log((1 - alpha) * d1.exp().mean() + alpha * d2.exp().mean())
        assert float(log_mixture_mean_exp(d1, d2, alpha)) == pytest.approx(direct, rel=1e-12)
    big = torch.full((5,), 1000.0, dtype=torch.float64)    # no overflow
    assert float(log_mixture_mean_exp(big, big, 0.5)) == pytest.approx(1000.0)
    with pytest.raises(ValueError, match="alpha"):
        log_mixture_mean_exp(d1, d2, 1.0)


def strip_wall(x):
    if isinstance(x, dict):
        return {k: strip_wall(v) for k, v in x.items() if "wall" not in k}
    if isinstance(x, list):
        return [strip_wall(v) for v in x]
    return x


@pytest.mark.parametrize("method", mujoco_exp.METHODS)
def test_reproduce_run_is_bit_identical_on_rerun(method, fake_hopper_data, tmp_path):
    res = tmp_path / "results"
    cmd = [sys.executable, "data_scripts/reproduce.py", "run", "--task", "Hopper", "--method", method,
           "--seed", "1", "--preset", "smoke", "--results", str(res), "--data-dir", str(fake_hopper_data),
           "--no-progress", "--threads", "1"]
    out = res / "Hopper" / "smoke" / f"{method}_seed1.json"
    runs = []
    for _ in range(2):
        shutil.rmtree(res, ignore_errors=True)       # no checkpoint or cached ensemble to lean on
        subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True)
        runs.append(json.loads(out.read_text()))
    assert strip_wall(runs[0]) == strip_wall(runs[1])
    r = runs[0]
    assert r["command"].startswith("python data_scripts/reproduce.py run") and r["versions"]["mujoco"]
    # the data it read, by the digests in the files' own sidecars
    for name in ("expert_pool", f"offline_{r['offline']}"):
        side = json.loads((fake_hopper_data / "Hopper" / "smoke" / f"{name}.json").read_text())
        assert r["data_sha256"][name] == side["sha256"]
    f = r["final"]
    assert len(f["returns"]) == 10 and f["return_mean"] == pytest.approx(np.mean(f["returns"]))
    assert f["normalized"] == pytest.approx(f["return_mean"] / r["expert_return"])
    if method.startswith("milo"):
        assert len(r["curve"]) == r["config"]["iterations"]
        assert {"mmd", "mean_penalty", "return_mean", "wall_s"} <= set(r["curve"][-1])
    # the stored final policy is the one that earned the reported returns, and the caller's
    # thread count is left as it was
    n_threads = torch.get_num_threads()
    assert mujoco_exp.reevaluate_result(out)["returns"] == f["returns"]
    assert torch.get_num_threads() == n_threads


def test_variant_configs_and_folders(fake_hopper_data, tmp_path):
    cfg, v = mujoco_exp.variant_config("Hopper", "smoke")
    assert v == "main" and cfg == mujoco_exp.config_for("Hopper", "smoke")
    assert mujoco_exp.variant_config("Hopper", "smoke", offline="behaviour_25")[1] == "main"      # Hopper's main level
    cfg, v = mujoco_exp.variant_config("HalfCheetah", "cpu", offline="random")
    assert v == "offline_random" and cfg.offline == "random"
    cfg, v = mujoco_exp.variant_config("Walker2d", "cpu", expert_trajectories=1)
    assert v == "expert_traj1" and cfg.expert_trajectories == 1
    assert mujoco_exp.variant_config("Walker2d", "cpu", n_expert=2000)[1] == "expert_pairs2000"
    cfg, v = mujoco_exp.variant_config("Hopper", "cpu", max_kl=0.01)
    assert v == "max_kl0.01" and cfg.npg.max_kl == 0.01
    assert mujoco_exp.variant_config("Hopper", "cpu", max_kl=mujoco_exp.config_for("Hopper", "cpu").npg.max_kl)[1] == "main"
    cfg, v = mujoco_exp.variant_config("Walker2d", "cpu", ensemble_epochs=40, fill_samples=True)
    assert v == "ensemble_epochs40_fill_samples" and cfg.fill_samples and not mujoco_exp.config_for("Walker2d", "cpu").fill_samples
    assert mujoco_exp.config_for("Hopper", "paper").fill_samples and mujoco_exp.variant_config("Hopper", "paper", fill_samples=True)[1] == "main"
    cfg, v = mujoco_exp.variant_config("Walker2d", "cpu", ensemble_epochs=40)
    assert v == "ensemble_epochs40" and cfg.fit.epochs == 40
    assert mujoco_exp.variant_config("Walker2d", "cpu", ensemble_epochs=mujoco_exp.config_for("Walker2d", "cpu").fit.epochs)[1] == "main"
    with pytest.raises(ValueError, match="ensemble_epochs"):
        mujoco_exp.variant_config("Walker2d", "cpu", ensemble_epochs=0)
    cfg, v = mujoco_exp.variant_config("Walker2d", "cpu", ensemble_epochs=40, iterations=300, samples_per_iter=40_000)
    assert v == "ensemble_epochs40_iterations300_samples40000"
    assert (cfg.fit.epochs, cfg.iterations, cfg.samples_per_iter) == (40, 300, 40_000)
    base = mujoco_exp.config_for("Walker2d", "cpu")
    assert mujoco_exp.variant_config("Walker2d", "cpu", iterations=base.iterations,
                                     samples_per_iter=base.samples_per_iter) == (base, "main")
    with pytest.raises(ValueError, match="iterations"):
        mujoco_exp.variant_config("Walker2d", "cpu", iterations=0)
    with pytest.raises(ValueError, match="samples_per_iter"):
        mujoco_exp.variant_config("Walker2d", "cpu", samples_per_iter=-5)
    cfg, v = mujoco_exp.variant_config("Walker2d", "cpu", clip_actions=True, state_norm="expert", rff_kind="uniform")
    assert v == "clip_actions_state_norm_expert_rff_uniform"
    assert (cfg.clip_actions, cfg.state_norm, cfg.rff_kind) == (True, "expert", "uniform")
    assert mujoco_exp.variant_config("Walker2d", "cpu", state_norm="fixed", rff_kind="gaussian") == (base, "main")
    with pytest.raises(ValueError, match="state_norm"):
        mujoco_exp.variant_config("Walker2d", "cpu", state_norm="huge")
    with pytest.raises(ValueError, match="rff_kind"):
        mujoco_exp.variant_config("Walker2d", "cpu", rff_kind="laplace")
    es = torch.tensor([[3.0, 4.0], [0.0, -6.0], [1.0, 1.0]])          # norms 5, 6, 1.41
    assert mujoco_exp.state_norm_bound(cfg, es) == 12.0 and mujoco_exp.state_norm_bound(base, es) == 1e3
    cfg, v = mujoco_exp.variant_config("Walker2d", "cpu", lambda_penalty=1e-3)
    assert v == "lambda0.001" and cfg.lambda_penalty == 1e-3
    assert mujoco_exp.variant_config("Walker2d", "cpu", lambda_penalty=1e-7) == mujoco_exp.variant_config("Walker2d", "cpu")
    with pytest.raises(ValueError, match="lambda_penalty"):
        mujoco_exp.variant_config("Hopper", "cpu", lambda_penalty=1.5)
    with pytest.raises(ValueError, match="offline"):
        mujoco_exp.variant_config("Hopper", "cpu", offline="behaviour_99")
    assert mujoco_exp.paper_score("HalfCheetah", "milo", "offline_random") == 0.01
    assert mujoco_exp.paper_score("Hopper", "milo", "offline_b50") is None and mujoco_exp.paper_score("Hopper", "bc_expert") is None
    # Figure 2's reading; Ant's from Table 3's main-data column; none for Humanoid, which the paper's
    # text counts as not solved there
    assert mujoco_exp.paper_score("Walker2d", "milo") == 0.72 and mujoco_exp.paper_score("Humanoid", "milo") is None
    assert mujoco_exp.paper_score("Ant", "milo") == mujoco_exp.PAPER_COVERAGE["Ant"][0] == 1.02
    # a variant run lands in its folder and uses the data it names
    res = tmp_path / "results"
    subprocess.run([sys.executable, "data_scripts/reproduce.py", "run", "--task", "Hopper", "--method", "bc_offline_expert",
                    "--seed", "0", "--preset", "smoke", "--results", str(res), "--data-dir", str(fake_hopper_data),
                    "--no-progress", "--threads", "1", "--offline", "random", "--expert-trajectories", "1"],
                   cwd=ROOT, check=True, capture_output=True)
    r = json.loads((res / "Hopper" / "smoke" / "offline_random_expert_traj1" / "bc_offline_expert_seed0.json").read_text())
    from milo_lite.data import mujoco as mujoco_data
    pool = mujoco_data.load(fake_hopper_data / "Hopper" / "smoke" / "expert_pool", "Hopper")
    lengths = [e.stop - e.start for e in mujoco_data.episodes(pool)]
    assert r["offline"] == "random" and r["n_offline"] == 300 and r["n_expert_pairs"] in lengths


def test_summary_statistics(fake_hopper_data, tmp_path):
    res = tmp_path / "results"
    for seed in (0, 1):
        subprocess.run([sys.executable, "data_scripts/reproduce.py", "run", "--task", "Hopper", "--method",
                        "bc_expert", "--seed", str(seed), "--preset", "smoke", "--results", str(res),
                        "--data-dir", str(fake_hopper_data), "--no-progress", "--threads", "1"],
                       cwd=ROOT, check=True, capture_output=True)
    subprocess.run([sys.executable, "data_scripts/reproduce.py", "summary", "--task", "Hopper", "--preset", "smoke",
                    "--results", str(res)], cwd=ROOT, check=True, capture_output=True)
    folder = res / "Hopper" / "smoke"
    s = json.loads((folder / "summary.json").read_text())["methods"]["bc_expert"]
    sc = [json.loads((folder / f"bc_expert_seed{k}.json").read_text())["final"]["normalized"] for k in (0, 1)]
    assert s["seeds"] == [0, 1]
    assert s["normalized_mean"] == pytest.approx(np.mean(sc)) and s["normalized_std"] == pytest.approx(np.std(sc, ddof=1))
    assert s["late_half_mean"] == pytest.approx(np.mean(sc))    # no curve: the final score itself
    # a tagged rerun of seed 0 lands in its own folder, names it in its command, and has its own summary
    tagged = [sys.executable, "data_scripts/reproduce.py", "run", "--task", "Hopper", "--method", "bc_expert", "--seed",
              "0", "--preset", "smoke", "--results", str(res), "--data-dir", str(fake_hopper_data), "--no-progress",
              "--threads", "1", "--tag", "rerun"]
    subprocess.run(tagged, cwd=ROOT, check=True, capture_output=True)
    again = json.loads((folder / "rerun" / "bc_expert_seed0.json").read_text())
    assert "--tag rerun" in again["command"]
    first = json.loads((folder / "bc_expert_seed0.json").read_text())
    assert strip_wall({**again, "command": None}) == strip_wall({**first, "command": None})
    subprocess.run([sys.executable, "data_scripts/reproduce.py", "summary", "--task", "Hopper", "--preset", "smoke",
                    "--results", str(res), "--tag", "rerun"], cwd=ROOT, check=True, capture_output=True)
    assert json.loads((folder / "rerun" / "summary.json").read_text())["methods"]["bc_expert"]["seeds"] == [0]
    bad = subprocess.run(tagged[:-1] + ["../x"], cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode != 0 and "--tag" in bad.stderr


def test_late_half_fall_rate_and_paired_difference_by_hand():
    def run(seed, final, evals, expert=200.0):
        curve = []
        for k, r in enumerate(evals):      # evaluations every other row, NaN in between
            curve += [{"return_mean": float("nan")}, {"return_mean": r * expert}]
        return {"seed": seed, "expert_return": expert, "curve": curve,
                "final": {"normalized": final, "normalized_random": final, "return_mean": final * expert}}
    a = [run(0, 0.9, [0.1, 0.2, 0.05, 0.8, 0.9]), run(1, 0.5, [0.3, 0.1, 0.6, 0.1])]
    b = [run(1, 0.2, [0.1, 0.2]), run(2, 0.7, [0.7, 0.7]), run(0, 0.6, [0.2, 0.4])]
    # second halves: [0.05, 0.8, 0.9] and [0.6, 0.1]
    assert mujoco_exp.late_half(a[0]) == pytest.approx({"late_half_mean": (0.05 + 0.8 + 0.9) / 3, "fall_rate": 1 / 3})
    assert mujoco_exp.late_half(a[1]) == pytest.approx({"late_half_mean": 0.35, "fall_rate": 0.5})
    d = mujoco_exp.paired_difference(a, b)
    assert d["seeds"] == [0, 1] and d["differences"] == pytest.approx([0.3, 0.3])
    assert d["mean"] == pytest.approx(0.3) and d["se"] == pytest.approx(0.0, abs=1e-12)
    s = mujoco_exp.summarize({"milo": a, "milo_no_penalty": b})
    assert s["methods"]["milo"]["normalized_std"] == pytest.approx(np.std([0.9, 0.5], ddof=1))
    assert s["methods"]["milo"]["fall_rate"] == pytest.approx((1 / 3 + 0.5) / 2)
    assert s["paired"]["milo - milo_no_penalty"]["n"] == 2
    assert mujoco_exp.summarize({"milo": a[:1]})["methods"]["milo"]["normalized_std"] is None   # one seed: no spread
    assert mujoco_exp.paired_difference(a[:1], b[1:2]) is None


def test_valuedice_imitates_on_a_static_task():
    """s' = s: the occupancy is the state distribution times pi, so ValueDICE must recover the
    expert's action rule (a wrong sign anywhere in the saddle point would not)."""
    from milo_lite.engine.npg import GaussianPolicy
    from milo_lite.baselines.valuedice import ValueDiceConfig, valuedice
    g = torch.Generator().manual_seed(0)
    s = torch.rand(2000, 2, generator=g) * 2 - 1
    rule = lambda x: 0.6 * x[:, :1] - 0.3   # noqa: E731
    expert = {"s": s[:300], "a": rule(s[:300]), "s_next": s[:300].clone()}
    offline = {"s": s, "a": torch.rand(2000, 1, generator=g) * 2 - 1, "s_next": s.clone()}
    pol = GaussianPolicy(2, 1, (32, 32), generator=torch.Generator().manual_seed(1))
    test = torch.rand(500, 2, generator=g) * 2 - 1
    with torch.no_grad():
        err0 = float(((pol.mean(test) - rule(test)) ** 2).mean())
    valuedice(pol, expert, offline, ValueDiceConfig(iterations=800, actor_lr=1e-3, nu_hidden=(64, 64)), g)
    with torch.no_grad():
        err = float(((pol.mean(test) - rule(test)) ** 2).mean())
    assert err < 0.05 * err0, (err0, err)


def test_a_variant_reuses_the_seeds_ensemble(fake_hopper_data, tmp_path):
    """--max-kl changes only the policy step: the variant loads the main run's cached ensemble."""
    res = tmp_path / "results"
    base = [sys.executable, "data_scripts/reproduce.py", "run", "--task", "Hopper", "--method", "milo", "--seed", "0",
            "--preset", "smoke", "--results", str(res), "--data-dir", str(fake_hopper_data), "--no-progress",
            "--threads", "1"]
    subprocess.run(base, cwd=ROOT, check=True, capture_output=True)
    cache = mujoco_exp.ensemble_cache_dir(res, "Hopper", "smoke")
    before = sorted(p.name for p in cache.glob("ensemble_*"))
    subprocess.run(base + ["--max-kl", "0.02"], cwd=ROOT, check=True, capture_output=True)
    assert sorted(p.name for p in cache.glob("ensemble_*")) == before and len(before) == 4   # .pt, .json, .fit.json, .pt.lock
    a = json.loads((res / "Hopper" / "smoke" / "milo_seed0.json").read_text())
    b = json.loads((res / "Hopper" / "smoke" / "max_kl0.02" / "milo_seed0.json").read_text())
    assert a["ensemble_fit"] == b["ensemble_fit"] and b["config"]["npg"]["max_kl"] == 0.02
    assert a["config"]["npg"]["max_kl"] != 0.02
    # a fit that trains as before EnsembleFitConfig.master_weights existed keeps the key it had then
    assert "master_weights" not in a["ensemble_fit"]["key"]["fit"] and "epochs" in a["ensemble_fit"]["key"]["fit"]


def test_authors_rollout_variant_and_penalty_scale(fake_hopper_data, tmp_path):
    """The authors' rollout rules run as a variant beside the main run, on the seed's one cached
    ensemble; penalty_scale.py rebuilds that run's loop and measures its cost's two terms."""
    res = tmp_path / "results"
    base = [sys.executable, "data_scripts/reproduce.py", "run", "--task", "Hopper", "--method", "milo", "--seed", "0",
            "--preset", "smoke", "--results", str(res), "--data-dir", str(fake_hopper_data), "--no-progress",
            "--threads", "1"]
    faithful = ["--clip-actions", "--state-norm", "expert", "--rff", "uniform"]
    subprocess.run(base, cwd=ROOT, check=True, capture_output=True)
    subprocess.run(base + faithful, cwd=ROOT, check=True, capture_output=True)
    folder = res / "Hopper" / "smoke" / "clip_actions_state_norm_expert_rff_uniform"
    a, b = (json.loads(f.read_text()) for f in (res / "Hopper" / "smoke" / "milo_seed0.json", folder / "milo_seed0.json"))
    assert a["ensemble_fit"] == b["ensemble_fit"]
    assert (b["config"]["clip_actions"], b["config"]["state_norm"], b["config"]["rff_kind"]) == (True, "expert", "uniform")
    assert a["curve"] != b["curve"]
    scale = [sys.executable, "data_scripts/penalty_scale.py", "--task", "Hopper", "--seed", "0", "--preset", "smoke",
             "--results", str(res), "--data-dir", str(fake_hopper_data)]
    subprocess.run(scale + faithful, cwd=ROOT, check=True, capture_output=True)
    d = json.loads((folder / "diagnostics" / "penalty_scale_milo_seed0.json").read_text())
    assert set(d["terms"]) == {"gaussian", "uniform"} and d["run_rff_kind"] == "uniform"
    lam = d["lambda_penalty"]
    assert lam == mujoco_exp.PAPER_LAMBDA["Hopper"]
    for t in d["terms"].values():
        assert -1 <= t["f_clamped_mean"] <= 0 <= t["b_mean"] <= 1
        assert t["lambda_b"] == pytest.approx(lam * t["b_mean"])
        ipm = abs((1 - lam) * t["f_clamped_mean"])
        assert t["penalty_share"] == pytest.approx(t["lambda_b"] / (ipm + t["lambda_b"]))
    # the same rollouts and the same bandwidth (the expert's distances) for both kinds: only the frequencies differ
    g, u = d["terms"]["gaussian"], d["terms"]["uniform"]
    assert g["b_mean"] == u["b_mean"] and g["bandwidth"] == u["bandwidth"] and g["f_mean"] != u["f_mean"]


def test_the_run_hands_its_rollout_rules_to_the_loop(fake_hopper_data, monkeypatch):
    """milo_config / milo_loop pass clip_actions, state_norm and rff_kind on; MILO_PRECISION=float32
    on a bf16 machine gives the ensemble another cache key (never a model fitted in the other precision)."""
    cfg, _ = mujoco_exp.variant_config("Hopper", "smoke", clip_actions=True, state_norm="expert", rff_kind="uniform")
    mcfg = mujoco_exp.milo_config("Hopper", cfg, 0, True)
    assert mcfg.action_clip == 1.0 and mcfg.rff_kind == "uniform" and mcfg.seed == 10_000
    assert mujoco_exp.milo_config("Hopper", mujoco_exp.config_for("Hopper", "smoke"), 0, True).action_clip is None
    prep = mujoco_exp.prepare("Hopper", cfg, 0, "smoke", fake_hopper_data, need_model=False)
    prep.ensemble = DynamicsEnsemble(12, 3, 2, hidden=(8,))
    loop = mujoco_exp.milo_loop(prep, cfg, mcfg, mujoco_exp.new_policy("Hopper", cfg, 0), ValueFunction(12, hidden=(8,)))
    assert loop.env.action_clip == 1.0 and loop.rff.kind == "uniform"
    assert loop.env.max_state_norm == pytest.approx(2 * float(prep.expert["s"].norm(dim=-1).max()))
    monkeypatch.delenv("MILO_PRECISION", raising=False)
    plain = json.loads(mujoco_exp.prepare("Hopper", cfg, 0, "smoke", fake_hopper_data, need_model=False).key)["fit"]
    monkeypatch.setenv("MILO_PRECISION", "float32")
    forced = json.loads(mujoco_exp.prepare("Hopper", cfg, 0, "smoke", fake_hopper_data, need_model=False).key)["fit"]
    assert "resolved_precision" not in plain and forced == {**plain, "resolved_precision": "float32"}
    # bf16 forced on a CPU without AMX is emulated: a key of its own, never a native bf16 model's
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    monkeypatch.setenv("MILO_PRECISION", "bfloat16")
    emulated = json.loads(mujoco_exp.prepare("Hopper", cfg, 0, "smoke", fake_hopper_data, need_model=False).key)["fit"]
    assert emulated == {**plain, "resolved_precision": "bfloat16_emulated"}


def test_a_finished_run_extends_to_more_iterations_as_one_longer_run(fake_hopper_data, tmp_path):
    """Raising only the iteration count resumes the finished run; the result equals a run that
    had the longer budget from the start. Any other change of configuration is refused."""
    from dataclasses import replace
    cfg = mujoco_exp.config_for("Hopper", "smoke")
    short, long_ = replace(cfg, iterations=3), replace(cfg, iterations=6)
    kw = dict(data_dir=fake_hopper_data, preset="smoke")
    mujoco_exp.run("Hopper", "milo", 0, cfg=short, scratch=tmp_path / "a", **kw)
    extended = mujoco_exp.run("Hopper", "milo", 0, cfg=long_, scratch=tmp_path / "a", **kw)
    straight = mujoco_exp.run("Hopper", "milo", 0, cfg=long_, scratch=tmp_path / "b", **kw)
    assert extended["resumed_from_iteration"] == 3 and straight["resumed_from_iteration"] == 0
    for k in ("curve", "final"):
        assert json.dumps(strip_wall(extended[k])) == json.dumps(strip_wall(straight[k]))   # NaN-safe
    assert [r["iteration"] for r in extended["curve"]] == list(range(1, 7))
    with pytest.raises(ValueError, match="more iterations"):
        mujoco_exp.run("Hopper", "milo", 0, cfg=short, scratch=tmp_path / "a", **kw)
    with pytest.raises(ValueError, match="another configuration"):
        mujoco_exp.run("Hopper", "milo", 0, cfg=replace(long_, bc_epochs=7, lambda_penalty=1.0), scratch=tmp_path / "a", **kw)


def test_every_committed_config_reads_back_as_the_config_it_was():
    """stored_config reads each committed MuJoCo result's config, flat (written before ReproConfig
    held its fit) or nested: the flat ensemble_epochs and ensemble_lr become the fit's, every other
    stored value is the config's; each preset's config survives the JSON round trip; a config with
    both forms, or a key no field has, is refused by name."""
    from dataclasses import asdict
    files = [f for f in (ROOT / "results").glob("*/*/**/*_seed*.json")
             if "scratch" not in f.parts and "diagnostics" not in f.parts]
    assert len(files) > 200
    for f in files:
        stored = json.loads(f.read_text())["config"]
        cfg = mujoco_exp.stored_config(stored)
        back = json.loads(json.dumps(asdict(cfg)))
        if "fit" not in stored:
            assert (cfg.fit.epochs, cfg.fit.lr) == (stored["ensemble_epochs"], stored["ensemble_lr"]), f
            stored = {k: v for k, v in stored.items() if k not in mujoco_exp.LEGACY_FIT_FIELDS}
        assert all(back[k] == v for k, v in stored.items() if k != "fit"), f
    for task in ("Hopper", "Walker2d", "Humanoid"):
        for preset in ("smoke", "cpu", "paper"):
            cfg = mujoco_exp.config_for(task, preset)
            assert mujoco_exp.stored_config(json.loads(json.dumps(asdict(cfg)))) == cfg
    cfg = asdict(mujoco_exp.config_for("Hopper", "cpu"))
    with pytest.raises(ValueError, match="both 'fit' and the flat"):
        mujoco_exp.stored_config({**cfg, "ensemble_epochs": 3})
    with pytest.raises(ValueError, match="ReproConfig has no field 'ensemble_width'"):
        mujoco_exp.stored_config({**cfg, "ensemble_width": 3})


def test_resumable_lets_only_the_iteration_count_grow_and_new_fields_keep_their_defaults():
    from dataclasses import asdict
    key = lambda cfg, **kw: json.loads(json.dumps({"data": {"n": 5}, "config": asdict(cfg), **kw}))
    cfg = mujoco_exp.config_for("Hopper", "cpu")
    old = key(cfg)
    assert mujoco_exp.resumable(old, key(cfg)) and mujoco_exp.resumable(old, key(replace(cfg, iterations=cfg.iterations + 1)))
    assert not mujoco_exp.resumable(old, key(replace(cfg, iterations=cfg.iterations - 1)))
    assert not mujoco_exp.resumable(old, key(replace(cfg, eval_every=3)))
    assert not mujoco_exp.resumable(old, {**key(cfg), "data": {"n": 6}})
    del old["config"]["initial_start_fraction"]          # a checkpoint written before the field existed
    assert mujoco_exp.resumable(old, key(cfg)) and not mujoco_exp.resumable(old, key(replace(cfg, initial_start_fraction=0.5)))
    flat = key(cfg)                                       # a checkpoint written before the config held its fit
    fit = flat["config"].pop("fit")
    flat["config"] |= {"ensemble_epochs": fit["epochs"], "ensemble_lr": fit["lr"]}
    assert mujoco_exp.resumable(flat, key(cfg))
    assert not mujoco_exp.resumable(flat, key(replace(cfg, fit=replace(cfg.fit, epochs=fit["epochs"] + 1))))
    assert not mujoco_exp.resumable({**flat, "config": {**flat["config"], "gone": 1}}, key(cfg))   # a field no longer there


def test_model_exploitation_diagnostic_follows_the_simulator_and_each_member(fake_hopper_data, tmp_path):
    res = tmp_path / "results"
    base = ["--task", "Hopper", "--seed", "0", "--preset", "smoke", "--results", str(res), "--data-dir", str(fake_hopper_data)]
    subprocess.run([sys.executable, "data_scripts/reproduce.py", "run", "--method", "milo", "--no-progress", "--threads", "1"]
                   + base, cwd=ROOT, check=True, capture_output=True)
    subprocess.run([sys.executable, "data_scripts/model_exploitation.py", "--resets", "2"] + base, cwd=ROOT, check=True,
                   capture_output=True)
    d = json.loads((res / "Hopper" / "smoke" / "diagnostics" / "milo_seed0.json").read_text())
    pol = mujoco_exp.load_result_policy(res / "Hopper" / "smoke" / "milo_seed0.json")
    act = mujoco_exp.mean_action_fn(pol, "Hopper")
    env = envs.make("Hopper")
    for r in d["resets"]:      # the real episode is the simulator's own, from the same reset
        o, _ = env.reset(seed=r["reset_seed"])
        n, done = 0, False
        while not done:
            o, _, term, trunc, _ = env.step(act(o))
            n, done = n + 1, term or trunc
        assert r["real_steps"] == n
    first = d["first_reset"]
    assert len(first["member_obs"]) == 4 and all(m[0] == first["real_obs"][0] for m in first["member_obs"])
    # a member's model episode ends where the task's termination function first fires on it
    term = envs.termination_fn("Hopper")
    for m, steps in zip(first["member_obs"], d["resets"][0]["model_steps"]):
        done = term(torch.as_tensor(m[1:], dtype=torch.float32)).tolist()
        assert len(m) - 1 == steps and (steps == envs.get_task("Hopper").horizon or done.index(True) == steps - 1)


def test_reset_starts_draw_from_the_offline_episodes_first_states(fake_hopper_data):
    from milo_lite.data import mujoco as mujoco_data
    from milo_lite.engine.milo import Milo, MiloConfig
    cfg, v = mujoco_exp.variant_config("Hopper", "smoke", reset_starts=0.8)
    assert v == "reset_starts0.8" and cfg.initial_start_fraction == 0.8
    with pytest.raises(ValueError, match="reset_starts"):
        mujoco_exp.variant_config("Hopper", "smoke", reset_starts=0.9)
    prep = mujoco_exp.prepare("Hopper", cfg, 0, "smoke", fake_hopper_data)
    off = mujoco_data.load(fake_hopper_data / "Hopper" / "smoke" / "offline_behaviour_25", "Hopper")
    firsts = off["s"][[e.start for e in mujoco_data.episodes(off)]]
    assert np.array_equal(prep.offline["initial_s"].numpy(), firsts)
    assert np.allclose(firsts[:, 0], 0)             # a reset's displacement is zero
    mcfg = MiloConfig(iterations=1, rollouts_per_iter=50, horizon=5, initial_start_fraction=0.8, progress=False)
    m = Milo(prep.ensemble, prep.offline, prep.expert, mujoco_exp.new_policy("Hopper", cfg, 0),
             __import__("milo_lite.engine.npg", fromlist=["ValueFunction"]).ValueFunction(12, (8,)), mcfg,
             initial_states=prep.offline["initial_s"])
    s0 = m.start_states(50).numpy()
    is_first = (s0[:, None, :] == firsts[None]).all(-1).any(1)
    is_expert = (s0[:, None, :] == prep.expert["s"].numpy()[None]).all(-1).any(1)
    assert is_expert[:10].all() and is_first[10:].all()       # 10 expert starts, then 40 resets
    with pytest.raises(ValueError, match="initial_states"):
        Milo(prep.ensemble, prep.offline, prep.expert, mujoco_exp.new_policy("Hopper", cfg, 0),
             __import__("milo_lite.engine.npg", fromlist=["ValueFunction"]).ValueFunction(12, (8,)), mcfg)


def test_loop_departure_variants():
    base = mujoco_exp.config_for("Hopper", "cpu")
    assert base.npg.line_search and base.npg.cg_damping == 1e-4
    cfg, v = mujoco_exp.variant_config("Hopper", "cpu", clip_actions=True, plain_step=True)
    assert v == "plain_step_clip_actions" and not cfg.npg.line_search and cfg.npg.max_kl == base.npg.max_kl / 2
    cfg, v = mujoco_exp.variant_config("Hopper", "cpu", clip_actions=True, cg_damping=1e-5)
    assert v == "cg_damping1e-05_clip_actions" and cfg.npg.cg_damping == 1e-5 and cfg.npg.line_search
    assert mujoco_exp.variant_config("Hopper", "cpu", cg_damping=1e-4) == (base, "main")
    with pytest.raises(ValueError, match="cg_damping"):
        mujoco_exp.variant_config("Hopper", "cpu", cg_damping=-1.0)


def test_every_committed_run_file_sits_in_the_folder_its_command_names():
    """reproduce.py's options, parsed from each committed result file's command into mujoco_exp.Variant,
    name the folder the file is in."""
    import importlib.util
    import shlex
    spec = importlib.util.spec_from_file_location("reproduce", ROOT / "data_scripts" / "reproduce.py")
    reproduce = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(reproduce)
    files = [f for f in (ROOT / "results").glob("*/cpu/**/*_seed*.json")
             if "scratch" not in f.parts and "diagnostics" not in f.parts]
    assert len(files) > 200
    for f in files:
        r = json.loads(f.read_text())
        argv = shlex.split(r["command"])
        assert argv[:3] == ["python", "data_scripts/reproduce.py", "run"], f
        a = reproduce.build_parser().parse_args(argv[2:])
        _, variant = reproduce.variant_of(a, a.task, "cpu")
        assert reproduce.result_folder(a, a.task, "cpu", variant).resolve() == f.parent.resolve(), f


def test_a_variant_field_without_help_or_with_an_unknown_type_is_refused(monkeypatch):
    """reproduce.py builds one option per mujoco_exp.Variant field; a field it cannot turn into one is named."""
    import argparse
    import importlib.util
    from dataclasses import dataclass
    spec = importlib.util.spec_from_file_location("reproduce", ROOT / "data_scripts" / "reproduce.py")
    reproduce = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(reproduce)

    @dataclass(frozen=True, kw_only=True)
    class NoHelp:
        depth: int = 1

    @dataclass(frozen=True, kw_only=True)
    class OddType:
        widths: "tuple | None" = None
        """Hidden widths."""

    for cls, match in ((NoHelp, "depth has no docstring"), (OddType, "widths has type 'tuple | None'")):
        monkeypatch.setattr(reproduce.mujoco_exp, "Variant", cls)
        with pytest.raises(TypeError, match=match):
            reproduce.add_variant_arguments(argparse.ArgumentParser())


def test_offline_rl_charges_the_simulators_reward_and_no_expert_data_reaches_its_policy(fake_hopper_data, monkeypatch):
    """The rl methods: c = -r / r_ref with r the reward the simulator recorded in the offline file and
    r_ref its 0.99 quantile; the loop's reward is -((1 - lambda) c + lambda b) with lambda 1/2, no BC
    term, every rollout starts at an offline state; and the expert pairs do not change the policy
    (imitation's do, so the comparison can fail)."""
    from milo_lite.engine import milo as milo_mod
    cfg = replace(mujoco_exp.config_for("Hopper", "smoke"), state_norm="expert", iterations=2)
    prep = mujoco_exp.prepare("Hopper", cfg, 0, "smoke", fake_hopper_data)
    off = np.load(fake_hopper_data / "Hopper" / "smoke" / f"offline_{prep.offline_level}.npz")
    n = len(prep.offline["s"])
    cost, r_ref = mujoco_exp.known_cost("Hopper", prep.offline)
    assert r_ref > 0 and r_ref == pytest.approx(np.quantile(off["r"][:n], mujoco_exp.RL_REWARD_QUANTILE), rel=1e-5)
    c = cost(prep.offline["s"], prep.offline["a"], prep.offline["s_next"])
    np.testing.assert_allclose(c.numpy(), -off["r"][:n] / r_ref, rtol=1e-4, atol=1e-5)

    seen, real = [], milo_mod.policy_update
    monkeypatch.setattr(milo_mod, "policy_update", lambda p, v, batch, reward, npg, *rest: (
        seen.append((batch, reward.clone(), npg.bc_coef)), real(p, v, batch, reward, npg, *rest))[1])

    def final_policy(method, expert):
        p = replace(prep, expert=expert, expert_bc={k: expert[k] for k in ("s", "a")})
        rl = mujoco_exp.is_rl(method)
        mcfg = mujoco_exp.milo_config("Hopper", cfg, 0, True, rl=rl)
        pol = mujoco_exp.new_policy("Hopper", cfg, 0)
        val = ValueFunction(12, hidden=(8,), generator=torch.Generator().manual_seed(1))
        loop = mujoco_exp.milo_loop(p, cfg, mcfg, pol, val, known_cost_fn=cost if rl else None)
        loop.run()
        return torch.cat([q.detach().flatten() for q in pol.parameters()]), loop

    pol_rl, loop = final_policy("rl", prep.expert)
    assert loop.cfg.lambda_penalty == mujoco_exp.RL_LAMBDA == 0.5 and loop.cfg.cost_clip == "none"
    # a variant's lambda (--lambda-penalty) reaches offline RL as it reaches MILO, not the default
    for method in ("rl", "milo"):
        assert mujoco_exp.milo_config("Hopper", replace(cfg, lambda_penalty=0.1), 0, True, rl=mujoco_exp.is_rl(method)).lambda_penalty == 0.1
    assert loop.env.max_state_norm == pytest.approx(2 * float(prep.offline["s"].norm(dim=-1).max()))
    batch, reward, bc_coef = seen[0]
    m = batch.mask.bool()
    expect = -(0.5 * cost(batch.s, batch.a, batch.s_next) + 0.5 * batch.extra["penalty"])
    assert bc_coef == 0.0
    torch.testing.assert_close(reward[m], expect[m])
    starts = batch.s[:, 0]
    assert (starts[:, None, :] == prep.offline["s"][None]).all(-1).any(1).all()
    # other expert pairs of the same size: the same offline RL policy, another MILO policy
    g = torch.Generator().manual_seed(5)
    other = {k: v[torch.randperm(len(v), generator=g)] + 0.3 for k, v in prep.expert.items()}
    assert torch.equal(final_policy("rl", other)[0], pol_rl)
    assert not torch.equal(final_policy("milo", other)[0], final_policy("milo", prep.expert)[0])


def test_the_known_cost_clipped_to_the_data_is_the_data_s_cost_and_no_lower(fake_hopper_data):
    """--known-cost-range data: on the offline transitions the cost unchanged, its bounds the min and
    max of c there; a predicted state beyond the data (velocities scaled up) pays no more than the
    data's best; the run records the range; an imitation method refuses the option."""
    cfg, variant = mujoco_exp.variant_config("Hopper", "smoke", known_cost_range="data")
    assert variant == "known_cost_range_data" and cfg.known_cost_range == "data"
    assert mujoco_exp.variant_config("Hopper", "smoke", known_cost_range="none") == (mujoco_exp.config_for("Hopper", "smoke"), "main")
    with pytest.raises(ValueError, match="known_cost_range"):
        mujoco_exp.variant_config("Hopper", "smoke", known_cost_range="wide")
    prep = mujoco_exp.prepare("Hopper", replace(cfg, iterations=2), 0, "smoke", fake_hopper_data)
    s, a, s2 = prep.offline["s"], prep.offline["a"], prep.offline["s_next"]
    raw, r_ref = mujoco_exp.known_cost("Hopper", prep.offline)
    clipped, r_ref2 = mujoco_exp.known_cost("Hopper", prep.offline, cost_range="data")
    assert r_ref2 == r_ref and raw.range is None
    c = raw(s, a, s2)
    assert clipped.range == pytest.approx((float(c.min()), float(c.max())), rel=1e-5)
    torch.testing.assert_close(clipped(s, a, s2), c)
    far = s2 * 30.0                                   # a model that runs off: rewards the data never shows
    c_far = raw(s, a, far)
    lo, hi = clipped.range
    assert (c_far < lo).any() and (c_far > hi).any()  # so the clip below has work to do
    torch.testing.assert_close(clipped(s, a, far), c_far.clamp(lo, hi))
    out = mujoco_exp.run_milo(prep, replace(cfg, iterations=2, eval_episodes=1), 0, "rl")
    assert out["known_cost"]["range"] == [lo, hi]
    with pytest.raises(ValueError, match="known_cost_range"):
        mujoco_exp.run("Hopper", "milo", 0, "smoke", data_dir=fake_hopper_data, cfg=cfg)
    with pytest.raises(ValueError, match="known_cost_range"):           # the loop itself, called directly
        mujoco_exp.run_milo(prep, replace(cfg, iterations=2, eval_episodes=1), 0, "milo_no_penalty")


def test_offline_rl_summary_pairs_each_penalty_ablation():
    def r(m, seed, score):
        return {"seed": seed, "method": m, "expert_return": 1.0, "curve": [],
                "final": {"normalized": score, "normalized_random": score, "return_mean": score}}
    res = {"rl": [r("rl", 0, 0.5), r("rl", 1, 0.7)], "rl_no_penalty": [r("rl_no_penalty", 0, 0.2), r("rl_no_penalty", 1, 0.6)],
           "milo": [r("milo", 0, 0.9)]}
    out = mujoco_exp.summarize(res)
    assert set(out["paired"]) == {"rl - rl_no_penalty"}
    assert out["paired"]["rl - rl_no_penalty"]["differences"] == pytest.approx([0.3, 0.1])
