"""The kernel chapters' experiment script at a tiny budget: schema, determinism, resume."""
import json

import pytest

from milo_lite.experiments import kernel as kernel_exp
from milo_lite.experiments.pendulum import pendulum_loop

TINY = kernel_exp.KernelConfig(seeds=[0], milo=pendulum_loop(iterations=2, rollouts_per_iter=10), eval_every=1,
                               eval_episodes=3, n_o_grid=[250, 500],
                               calibration_draws=2, n_e_grid=[50], behaviour_grid=["random"], sweep_seeds=[0],
                               gp_n_offline=200, gp_hyper_points=80, gp_features=100)


@pytest.fixture
def script(data_script, monkeypatch):
    ks = data_script("kernel_experiments")
    monkeypatch.setattr(ks.kernel_exp, "config_for_preset", lambda preset: TINY)
    return ks


def test_script_writes_the_issue_schema_and_is_deterministic(script, tmp_path):
    outs = []
    for k in range(2):
        path = tmp_path / f"run{k}.json"
        assert script.main(["--preset", "smoke", "--out", str(path), "--no-progress"]) == 0
        outs.append(json.loads(path.read_text()))
    r = outs[0]
    for key in ("preset", "command", "seeds", "wall_time_s", "versions"):
        assert key in r
    for m in ("bc", "milo", "milo_no_penalty"):
        assert set(r["knr"][m]) >= {"mean", "std"}
    assert isinstance(r["knr"]["density_ratio_finite"], bool) and not r["knr"]["density_ratio_finite"]
    assert r["knr"]["relative_condition_number"] > 0
    assert 0 <= r["knr"]["calibration_violation_rate"] <= 1
    for m in ("bc", "milo_gp", "milo_knr"):
        assert set(r["gp"][m]) >= {"mean", "std"}
    assert len(r["gp"]["d_star"]) == len(r["gp"]["n_o"]) == len(r["gp"]["information_gain"]) == 2
    assert 0 <= r["gp"]["calibration_violation_rate"] <= 1
    # same seeds, same machine: the same numbers (wall time aside)
    for part in ("knr", "gp"):
        a, b = dict(outs[0][part]), dict(outs[1][part])
        assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_script_resumes_after_a_finished_section(script, tmp_path, monkeypatch):
    path = tmp_path / "r.json"
    calls = []
    real = kernel_exp.knr_sweeps

    def fail_after_knr(cfg, progress=None):
        calls.append("sweeps")
        raise KeyboardInterrupt
    monkeypatch.setattr(script.kernel_exp, "knr_sweeps", fail_after_knr)
    with pytest.raises(KeyboardInterrupt):
        script.main(["--preset", "smoke", "--out", str(path), "--no-progress"])
    partial = json.loads((tmp_path / "r.json.partial.json").read_text())
    assert list(partial["parts"]) == ["knr"]
    monkeypatch.setattr(script.kernel_exp, "knr_sweeps", real)
    monkeypatch.setattr(script.kernel_exp, "knr_experiments", lambda *a, **k: pytest.fail("finished section rerun"))
    assert script.main(["--preset", "smoke", "--out", str(path), "--no-progress"]) == 0
    r = json.loads(path.read_text())
    assert r["knr"]["bc"] == partial["parts"]["knr"]["bc"] and "sweeps" in r["knr"]
    assert not (tmp_path / "r.json.partial.json").exists()


def test_read_results_recomputes_every_seed_std_as_the_sample_std(tmp_path):
    """Files written before the ddof = 1 convention store numpy's default std; the reader gives the
    sample std from the stored per-seed values, everywhere in the tree, and leaves the rest alone."""
    import json
    import numpy as np
    from milo_lite.experiments import kernel as kernel_exp
    v = [1.0, 2.0, 4.0, 8.0]
    old = {"mean": float(np.mean(v)), "std": float(np.std(v)), "values": v}
    p = tmp_path / "cpu.json"
    p.write_text(json.dumps({"command": "x", "knr": {"milo": old, "sweeps": {"n_e": {"grid": [1, 2], "bc": [old, old]}}},
                             "gp": {"eigenvalues": v}}))
    r = kernel_exp.read_results(p)
    brute = (sum((x - np.mean(v)) ** 2 for x in v) / (len(v) - 1)) ** 0.5
    assert r["knr"]["milo"]["std"] == pytest.approx(brute) and r["knr"]["milo"]["std"] > old["std"]
    assert all(e["std"] == pytest.approx(brute) for e in r["knr"]["sweeps"]["n_e"]["bc"])
    assert r["knr"]["milo"]["mean"] == old["mean"] and r["gp"]["eigenvalues"] == v and r["command"] == "x"
    assert kernel_exp.mean_std([3.0])["std"] == 0.0


def test_stored_configs_read_back_old_and_new():
    """A config written by ``asdict`` and through JSON reads back equal (tuples and nested configs
    restored); the flat files written before the config held its MILO loop read back as the loop
    the runner built then: each committed cpu file is the cpu preset's config, whose loop holds the
    file's iterations, rollouts and lambda."""
    from dataclasses import asdict
    from pathlib import Path
    from milo_lite.experiments import pendulum as pendulum_exp
    from milo_lite.io import config_from_dict
    for preset in ("smoke", "cpu", "paper"):
        for cfg in (kernel_exp.config_for_preset(preset), pendulum_exp.config_for_preset(preset)):
            back = config_from_dict(type(cfg), json.loads(json.dumps(asdict(cfg))))
            assert back == cfg and isinstance(back.milo.npg, type(cfg.milo.npg))
    assert kernel_exp.stored_config(json.loads(json.dumps(asdict(TINY)))) == TINY
    root = Path(__file__).resolve().parents[1] / "results"
    for path in ("kernel/cpu.json", "offline_rl/pendulum_cpu.json", "penalty/cpu.json"):
        flat = json.loads((root / path).read_text())["config"]
        assert "milo" not in flat, path                   # written before: a legacy file
        cfg = kernel_exp.stored_config(flat)
        assert cfg == kernel_exp.config_for_preset("cpu"), path
        assert (cfg.milo.iterations, cfg.milo.rollouts_per_iter, cfg.milo.lambda_penalty) == (
            flat["iterations"], flat["rollouts_per_iter"], flat["lambda_penalty"])
    flat = json.loads((root / "penalty/ensemble_cpu.json").read_text())["config"]   # the pendulum ensemble's
    pcfg = pendulum_exp.stored_config(flat)
    assert pcfg == pendulum_exp.config_for_preset("cpu") and pcfg.fit.epochs == flat["ensemble_epochs"]
    assert kernel_exp.stored_config({"seeds": [0]}).milo == kernel_exp.KernelConfig().milo   # a missing key: the default
    with pytest.raises(ValueError, match=r"KernelConfig\.milo must be a MiloConfig as a dict, got None"):
        kernel_exp.stored_config({**asdict(TINY), "milo": None})
    with pytest.raises(ValueError, match="KernelConfig has no field 'iteration'"):
        kernel_exp.stored_config({**asdict(TINY), "iteration": 3})
    with pytest.raises(ValueError, match=r"KernelConfig\.milo: MiloConfig has no field 'n_iter'"):
        kernel_exp.stored_config({**asdict(TINY), "milo": {**asdict(TINY.milo), "n_iter": 3}})
